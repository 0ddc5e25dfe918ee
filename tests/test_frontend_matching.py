"""Feature-based scan matching: association, outlier rejection, closed form, covariance."""

from __future__ import annotations

import numpy as np

from mapreview import geometry as geo
from mapreview.frontend.matching import LocalTreeMap, match_features, rigid_transform_2d


def _trees(n=15, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-12, -12], [12, 12], size=(n, 2))


def test_known_rigid_motion_recovered_to_1mm_and_001deg():
    a = _trees()
    truth = np.array([0.42, -0.17, np.radians(7.3)])
    # b is what the moved scanner sees: a expressed in the frame of ``truth``
    b = geo.transform_points(geo.inverse(truth), a)
    perm = np.random.default_rng(1).permutation(len(b))
    b = b[perm]
    m = match_features(a, b, prior=np.array([0.3, -0.1, np.radians(6.0)]))
    assert m.ok and m.inliers == len(a)
    assert np.all(np.abs(m.rel_pose[:2] - truth[:2]) < 1e-3)
    assert abs(np.degrees(m.rel_pose[2] - truth[2])) < 0.01
    assert np.all(perm[m.matches[:, 1]] == m.matches[:, 0])


def test_wrong_pairs_are_rejected_and_extra_trees_ignored():
    a = _trees(12, seed=2)
    truth = np.array([-0.3, 0.25, np.radians(-4.0)])
    b = geo.transform_points(geo.inverse(truth), a)
    b[3] += [0.35, 0.0]  # a bad detection that still falls inside the gate
    b = np.vstack([b, [[30.0, 30.0], [-25.0, 4.0]]])  # trees A never saw
    m = match_features(a, b, prior=truth + [0.1, -0.1, 0.01], gate_m=0.6, consistency_m=0.15)
    assert m.ok
    assert 3 not in m.matches[:, 1]
    assert np.all(np.abs(m.rel_pose[:2] - truth[:2]) < 1e-3)
    assert abs(np.degrees(m.rel_pose[2] - truth[2])) < 0.01


def test_too_few_pairs_fail_cleanly():
    a = _trees(2)
    m = match_features(a, a, prior=np.zeros(3), min_inliers=3)
    assert not m.ok and m.inliers == 0
    m = match_features(_trees(5), _trees(5, seed=9) + 100.0, prior=np.zeros(3))
    assert not m.ok


def test_covariance_matches_the_scatter_of_noisy_solutions():
    rng = np.random.default_rng(4)
    a = _trees(8, seed=5)
    truth = np.array([0.5, 0.1, 0.05])
    sigma = 0.02
    sols = []
    covs = []
    for _ in range(300):
        b = geo.transform_points(geo.inverse(truth), a) + rng.normal(0, sigma, a.shape)
        m = match_features(a + rng.normal(0, sigma, a.shape), b, prior=truth, sigma_m=sigma)
        sols.append(m.rel_pose)
        covs.append(m.cov)
    emp = np.cov(np.asarray(sols).T)
    pred = np.mean(covs, axis=0)
    ratio = np.diag(emp) / np.diag(pred)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_tight_prior_pulls_yaw_and_is_reflected_in_covariance():
    a = _trees(4, seed=6)
    truth = np.array([0.2, 0.0, 0.02])
    b = geo.transform_points(geo.inverse(truth), a) + np.random.default_rng(7).normal(0, 0.03, a.shape)
    free = match_features(a, b, prior=truth, sigma_m=0.03)
    fused = match_features(a, b, prior=truth, prior_cov=np.diag([1e4, 1e4, 1e-8]), sigma_m=0.03)
    assert abs(fused.rel_pose[2] - truth[2]) < 1e-3
    assert fused.cov[2, 2] < free.cov[2, 2]


def test_rigid_transform_weights():
    src = _trees(6, seed=8)
    truth = np.array([1.0, 2.0, 0.3])
    dst = geo.transform_points(truth, src)
    dst_bad = dst.copy()
    dst_bad[0] += 5.0
    w = np.ones(6)
    w[0] = 0.0
    assert np.allclose(rigid_transform_2d(src, dst_bad, w), truth)


def test_local_map_fuses_adds_and_forgets():
    m = LocalTreeMap(horizon_scans=3, gate_m=0.5, var_floor_m2=0.0)
    xy = np.array([[1.0, 0.0], [0.0, 2.0]])
    var = np.full(2, 1e-4)
    m.update(np.zeros(3), xy, var, np.array([0.1, 0.2]), np.zeros((0, 2), int), 0)
    assert len(m) == 2
    # seen again from a moved pose, slightly off: fused (pulled halfway), not duplicated
    pose = np.array([1.0, 0.0, np.pi / 2])
    body = geo.transform_points(geo.inverse(pose), xy + [0.02, 0.0])
    m.update(pose, body, var, np.array([0.1, 0.2]), np.array([[0, 0], [1, 1]]), 1)
    assert len(m) == 2 and np.allclose(m.xy, xy + [0.01, 0.0], atol=1e-9)
    # a new tree, unmatched but within the gate of an existing one, is not added twice
    m.update(np.zeros(3), np.array([[1.2, 0.0], [5.0, 5.0]]), var, np.array([0.1, 0.3]), np.zeros((0, 2), int), 2)
    assert len(m) == 3
    for k in range(3, 7):
        i = int(np.argmin(np.linalg.norm(m.xy - [5.0, 5.0], axis=1)))
        m.update(np.zeros(3), np.array([[5.0, 5.0]]), var[:1], np.array([0.3]), np.array([[i, 0]]), k)
    assert len(m) == 1 and m.n_obs[0] == 5
