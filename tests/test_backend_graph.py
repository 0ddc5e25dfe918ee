"""Graph building on a simulated flight with known trees: association, loop evidence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic.graphs import synthetic_flight

from mapreview.backend import build_graph, detect_loops
from mapreview.backend.landmarks import associate_landmarks
from mapreview.backend.loops import verify_loop
from mapreview.config import BackendConfig
from mapreview.errors import SolverError
from mapreview.geometry import relative, wrap_angle
from mapreview.types import TreeFeatures


@pytest.fixture(scope="module")
def flight():
    return synthetic_flight(2, n_keyframes=200, duration_s=150.0)


def test_graph_shapes_and_odometry_covariances(flight):
    g = build_graph(flight.frontend, BackendConfig())
    k = len(flight.frontend)
    assert g.n_poses == k and g.initial.shape == (k, 3) and g.z_m.shape == (k,)
    np.testing.assert_array_equal(g.odom_to - g.odom_from, np.ones(k - 1))
    np.testing.assert_allclose(g.odom_cov, flight.frontend.odom_cov)
    assert len(g.obs_pose) == len(g.obs_landmark) == len(g.obs_xy) == len(g.obs_cov)
    assert g.obs_landmark.max() == len(g.landmark_xy) - 1


def test_landmark_association_is_pure(flight):
    tracks = associate_landmarks(flight.frontend, BackendConfig())
    true_tree = np.array(
        [
            flight.feature_tree[k][f]
            for k, f in zip(tracks.obs_pose, tracks.obs_feature, strict=True)
        ]
    )
    # every landmark's observations come from one true tree
    impure = 0
    for lm in range(len(tracks.xy_m)):
        trees = true_tree[tracks.obs_landmark == lm]
        impure += int(np.sum(trees != np.bincount(trees).argmax()))
    assert impure / len(true_tree) < 0.01
    assert len(tracks.xy_m) >= 0.5 * len(flight.trees_xy)


def test_loops_have_true_relative_poses_and_evidence(flight):
    cfg = BackendConfig()
    loops = detect_loops(flight.frontend, cfg)
    assert len(loops) >= 10
    for lp in loops:
        assert lp.i < lp.j
        assert (lp.stamp_j_ns - lp.stamp_i_ns) >= cfg.loop_min_separation_s * 1e9
        truth = relative(flight.truth[lp.i], flight.truth[lp.j])
        assert np.linalg.norm(lp.rel_pose[:2] - truth[:2]) < 0.1
        assert abs(wrap_angle(lp.rel_pose[2] - truth[2])) < np.radians(1)
        # the matched features are the same trees
        ti = flight.feature_tree[lp.i][lp.matches[:, 0]]
        tj = flight.feature_tree[lp.j][lp.matches[:, 1]]
        assert np.mean(ti == tj) >= 0.9 and lp.inliers == len(lp.matches)
        assert lp.rmse_m <= cfg.loop_max_rmse_m
        assert np.all(np.linalg.eigvalsh(lp.cov) > 0)
        prior = relative(flight.frontend.poses[lp.i], flight.frontend.poses[lp.j])
        np.testing.assert_allclose(lp.odom_disagreement[:2], lp.rel_pose[:2] - prior[:2])


def test_loop_search_respects_radius_and_separation(flight):
    none = detect_loops(flight.frontend, BackendConfig(loop_min_separation_s=1e6))
    assert none == ()
    tight = detect_loops(flight.frontend, BackendConfig(loop_search_radius_m=0.5))
    for lp in tight:
        assert (
            np.linalg.norm(flight.frontend.poses[lp.i, :2] - flight.frontend.poses[lp.j, :2]) <= 0.5
        )


def test_verification_rejects_a_different_forest(flight):
    cfg = BackendConfig()
    fi = flight.frontend.features[10]
    rng = np.random.default_rng(5)
    # a forest of the same density elsewhere: same count, random positions and radii
    other = TreeFeatures(
        xy_m=rng.uniform(-15, 15, (len(fi), 2)),
        radius_m=rng.uniform(0.05, 0.4, len(fi)),
        cov_xy=fi.cov_xy,
        n_points=fi.n_points,
        beam_span=fi.beam_span,
    )
    res = verify_loop(fi, other, np.zeros(3), cfg, rng)
    assert not res.ok
    same = verify_loop(fi, fi, np.zeros(3), cfg, rng)
    assert same.ok and np.abs(same.rel_pose).max() < 1e-9


def test_landmarks_can_be_switched_off(flight):
    g = build_graph(flight.frontend, BackendConfig(use_landmarks=False))
    assert len(g.landmark_xy) == 0 and len(g.obs_pose) == 0


def test_bad_frontend_raises(flight):
    fe = dataclasses.replace(flight.frontend, odom_rel=flight.frontend.odom_rel[:-1])
    with pytest.raises(SolverError, match="odometry"):
        build_graph(fe)
