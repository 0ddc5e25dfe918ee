"""The compiled inner loops of the front-end (mapreview.frontend.kernels) against the NumPy
versions they replace, kept as references: tree extraction, feature matching, the local tree
map and the filter's covariance maths give the same results on the same inputs."""

from __future__ import annotations

import numpy as np
import pytest

from mapreview import geometry as geo
from mapreview.config import FrontendConfig
from mapreview.frontend import features, kernels
from mapreview.frontend.kalman import VelocityKF
from mapreview.frontend.matching import LocalTreeMap, match_features, match_features_reference
from mapreview.types import LaserGeometry


def _forest_scans(n_scans: int, seed: int) -> tuple[np.ndarray, LaserGeometry]:
    """Ranges ``(n_scans, 1081)`` of a laser among random stems, with noise, dropouts and a wall."""
    rng = np.random.default_rng(seed)
    geom = LaserGeometry(angle_min_rad=-np.radians(135), angle_increment_rad=np.radians(0.25), n_beams=1081,
                         range_min_m=0.1, range_max_m=30.0)
    ang = geom.angles_rad
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    out = np.full((n_scans, len(ang)), np.inf)
    for k in range(n_scans):
        c = rng.uniform(-20, 20, (60, 2))
        r = rng.uniform(0.05, 0.5, 60)
        best = np.full(len(ang), np.inf)
        for (cx, cy), rr in zip(c, r, strict=True):
            b = -(d @ np.array([cx, cy]))
            disc = b * b - (cx * cx + cy * cy - rr * rr)
            t = -b - np.sqrt(np.maximum(disc, 0))
            best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
        with np.errstate(divide="ignore"):
            wall = np.where(d[:, 0] > 0.1, 18.0 / d[:, 0], np.inf)
        best = np.minimum(best, wall) + rng.normal(0, 0.01, len(ang))
        best[rng.random(len(ang)) < 0.02] = np.nan
        out[k] = best
    return out, geom


@pytest.mark.parametrize("seed", [0, 1])
def test_tree_extraction_matches_the_numpy_reference(seed):
    ranges, geom = _forest_scans(20, seed)
    cfg = FrontendConfig()
    clean = features.preprocess(ranges, geom, cfg)
    got, ref = features._fit_compiled(clean, geom, cfg), features._fit_reference(clean, geom, cfg)
    assert len(ref["xy"]) > 100  # stems were found, by both
    np.testing.assert_array_equal(got["scan"], ref["scan"])
    np.testing.assert_array_equal(got["span"], ref["span"])
    np.testing.assert_array_equal(got["n_points"], ref["n_points"])
    for k in ("xy", "radius", "cov"):
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-9, atol=1e-12)


def test_tree_extraction_of_nothing():
    geom = LaserGeometry(angle_min_rad=-1.0, angle_increment_rad=0.01, n_beams=201, range_min_m=0.1, range_max_m=30.0)
    cfg = FrontendConfig()
    clean = np.full((3, 201), np.nan)
    got, ref = features._fit_compiled(clean, geom, cfg), features._fit_reference(clean, geom, cfg)
    assert len(got["xy"]) == len(ref["xy"]) == 0
    assert [len(f) for f in features.trees_from_clean(clean, geom, cfg)] == [0, 0, 0]


@pytest.mark.parametrize("seed", range(6))
def test_feature_matching_matches_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-12, 12, (25, 2))
    truth = np.array([0.4, -0.2, 0.08])
    b = geo.transform_points(geo.inverse(truth), a[:18]) + rng.normal(0, 0.02, (18, 2))
    b[:3] += rng.uniform(-0.4, 0.4, (3, 2))  # wrong detections inside the gate: the rejection path
    b = np.vstack([b, rng.uniform(-15, 15, (4, 2))])
    var_a, var_b = rng.uniform(1e-4, 4e-3, len(a)), rng.uniform(1e-4, 4e-3, len(b))
    for kw in (dict(), dict(prior_cov=np.diag([1e4, 1e4, 1e-4])), dict(iterations=3, consistency_m=0.1)):
        args = dict(prior=truth + [0.1, -0.05, 0.01], a_cov=var_a, b_cov=var_b, gate_m=0.8, **kw)
        got, ref = match_features(a, b, **args), match_features_reference(a, b, **args)
        assert got.ok and ref.ok
        np.testing.assert_array_equal(got.matches, ref.matches)
        np.testing.assert_allclose(got.rel_pose, ref.rel_pose, atol=1e-12)
        np.testing.assert_allclose(got.cov, ref.cov, rtol=1e-9, atol=1e-15)
        assert abs(got.rmse_m - ref.rmse_m) < 1e-12
    # too few pairs within the gate: both fail, at the prior
    far = match_features(a, b + 5.0, prior=truth, gate_m=0.3)
    assert not far.ok and not match_features_reference(a, b + 5.0, prior=truth, gate_m=0.3).ok
    np.testing.assert_array_equal(far.rel_pose, truth)


def test_local_tree_map_update_matches_the_numpy_reference():
    rng = np.random.default_rng(4)
    trees = rng.uniform(-20, 20, (80, 2))
    fast, ref = (LocalTreeMap(horizon_scans=5, gate_m=0.6) for _ in range(2))
    pose = np.zeros(3)
    for k in range(40):
        pose = pose + [0.3, 0.05, 0.01]
        body = geo.transform_points(geo.inverse(pose), trees)
        seen = np.flatnonzero(np.linalg.norm(body, axis=1) < 12)
        xy = body[seen] + rng.normal(0, 0.02, (len(seen), 2))
        var, radius = rng.uniform(1e-4, 1e-3, len(seen)), rng.uniform(0.1, 0.4, len(seen))
        # match against the map as it stands: nearest map tree within 0.3 m
        if len(ref):
            w = geo.transform_points(pose, xy)
            d = np.linalg.norm(w[:, None] - ref.xy[None], axis=-1)
            j = np.flatnonzero(d.min(1) < 0.3)
            matches = np.column_stack([d[j].argmin(1), j]) if len(j) else np.zeros((0, 2), int)
            _, first = np.unique(matches[:, 0], return_index=True)
            matches = matches[np.sort(first)]
        else:
            matches = np.zeros((0, 2), int)
        fast.update(pose, xy, var, radius, matches, k)
        ref.update_reference(pose, xy, var, radius, matches, k)
        assert len(fast) == len(ref) > 0
        np.testing.assert_allclose(fast.xy, ref.xy, atol=1e-12)
        np.testing.assert_allclose(fast.var, ref.var, rtol=1e-12)
        np.testing.assert_allclose(fast.radius, ref.radius, rtol=1e-12)
        np.testing.assert_array_equal(fast.n_obs, ref.n_obs)
        np.testing.assert_array_equal(fast.last_seen, ref.last_seen)


def test_filter_kernels_match_the_numpy_formulas():
    kf = VelocityKF(accel_sigma_mps2=0.5, bias_walk_mps2=0.01, p0=np.zeros(3), v0=np.zeros(3))
    rng = np.random.default_rng(2)
    a = rng.normal(size=(9, 9))
    P = a @ a.T + np.eye(9)
    R_wb = np.array([[np.cos(0.3), -np.sin(0.3), 0.0], [np.sin(0.3), np.cos(0.3), 0.0], [0.0, 0.0, 1.0]])
    dt = 0.1
    Q3, Q2, Q1 = kf._Q
    F = np.eye(9) + dt * kf._E_pv
    F[0:3, 6:9], F[3:6, 6:9] = (-0.5 * dt * dt) * R_wb, -dt * R_wb
    want = F @ P @ F.T + (dt**3 / 3) * Q3 + (dt**2 / 2) * Q2 + dt * Q1
    got = kernels.kf_propagate(P, dt, R_wb, True, kf._E_pv, kf._eye, Q3, Q2, Q1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    # the row-selecting update against the full-H Kalman update
    x = rng.normal(size=9)
    rows = np.array([2, 3, 4])
    H = np.eye(9)[rows]
    y, R = rng.normal(size=3), np.diag([0.01, 0.04, 0.04])
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(9) - K @ H
    ok, x_new, P_new, d2 = kernels.kf_update_rows(x, P, rows, y, R)
    assert ok
    np.testing.assert_allclose(x_new, x + K @ (y - H @ x), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_new, IKH @ P @ IKH.T + K @ R @ K.T, rtol=1e-10, atol=1e-12)
    assert abs(d2 - (y - H @ x) @ np.linalg.solve(S, y - H @ x)) < 1e-9
