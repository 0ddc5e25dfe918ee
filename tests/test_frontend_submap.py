"""Scan-to-submap registration for sparse logs (mapreview.frontend.submap): a forward-looking
scan in a corridor registers at its true step, not at "no motion", and the covariance is
large along a corridor and small across it, in GTSAM's Pose2 convention."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mapreview import geometry as geo
from mapreview.frontend import icp, submap


def corridor(rng: np.random.Generator) -> np.ndarray:
    """Ordered points of a 2 m wide corridor along x with door recesses at irregular spacing on
    both sides and a closed end far ahead, metres."""
    pts = []
    xs = np.arange(-12.0, 14.0, 0.04)
    for y, sgn, doors in ((1.0, 1, (-9.0, -5.5, -1.7, 2.1, 4.4, 8.9)), (-1.0, -1, (-7.2, -3.1, 0.6, 5.8, 10.2))):
        door = np.zeros(len(xs), bool)
        for d in doors:
            door |= (xs >= d) & (xs < d + 0.9)
        pts.append(np.column_stack([xs, np.where(door, y + sgn * 0.3, y)]))
    pts.append(np.column_stack([np.full(50, 14.0), np.linspace(-1, 1, 50)]))
    xy = np.vstack(pts)
    return xy + rng.normal(0, 0.005, xy.shape)


def forward_scan(world: np.ndarray, pose: np.ndarray, reach: float = 8.0) -> np.ndarray:
    """What a 180° laser with 1° beams at ``pose`` sees of the world's points (x forward,
    within ``reach``; per beam the nearest point, so recesses are occluded), in its frame, in
    beam order."""
    local = geo.transform_points(geo.inverse(pose), world)
    r = np.hypot(local[:, 0], local[:, 1])
    keep = (local[:, 0] > 0.05) & (r < reach)
    local, r = local[keep], r[keep]
    beam = np.round(np.degrees(np.arctan2(local[:, 1], local[:, 0]))).astype(int)
    order = np.lexsort((r, beam))
    first = np.r_[True, beam[order][1:] != beam[order][:-1]]
    return local[order][first]


def _submap(world, rng, poses):
    """Clouds of scans at ``poses`` merged in the frame of the last one, and its own cloud."""
    clouds = [icp.make_cloud(forward_scan(world, p) + rng.normal(0, 0.005, (1, 2)), voxel_m=0.05) for p in poses]
    ref = poses[-1]
    return icp.merge_clouds(clouds, [geo.relative(ref, p) for p in poses], voxel_m=0.05)


def test_corridor_step_is_found_not_zero() -> None:
    rng = np.random.default_rng(3)
    world = corridor(rng)
    poses = [np.array([x, 0.0, 0.0]) for x in (-3.0, -2.0, -1.0, 0.0)]
    target = _submap(world, rng, poses[:-1] + [poses[-1]])
    step = np.array([1.0, 0.05, np.radians(4.0)])
    source = icp.make_cloud(forward_scan(world, step), voxel_m=0.05)
    # the submap holds 4 m of corridor behind the scan, which a forward-looking laser cannot
    # see: counted, they would favour the hypotheses that have not moved
    tree = cKDTree(target.xy)
    view = submap.scan_view(source.xy)
    at_step = submap.visible_overlap(target.xy, tree, source.xy, step, 0.15, view)
    moved = geo.transform_points(step, source.xy)
    all_tgt = np.isfinite(cKDTree(moved).query(target.xy, distance_upper_bound=0.15)[0]).mean()
    assert at_step > 0.9 and all_tgt < 0.8, (at_step, all_tgt)
    zero = np.array([0.0, 0.0, step[2]])
    assert at_step > submap.visible_overlap(target.xy, tree, source.xy, zero, 0.15, view) + 0.05
    # the prediction says "no motion" (the last step was stuck): the search still finds the step
    res = submap.register_submap(
        target, source, priors=[np.zeros(3), np.zeros(3)], distances_m=[0.3, 0.15], iterations=30, sigma_m=0.01,
        window_m=1.6, yaw_window_rad=math.radians(30), yaw_step_rad=math.radians(2), grid_m=0.1, n_best=6,
        prior_cost=(0.1, 0.1), effective_points=20,
    )
    assert res.ok
    # along the corridor only the door edges inform the step: it moved, within its claimed
    # uncertainty (Pose2 convention: the error on the right, in the scan's frame)
    err = geo.relative(step, res.rel_pose)
    assert np.hypot(*err[:2]) < 0.2, res.rel_pose
    assert abs(geo.wrap_angle(err[2])) < np.radians(1.0)
    assert float(err @ np.linalg.solve(res.cov, err)) < 16.0, (err, np.sqrt(np.diag(res.cov)))


def test_line_covariance_sees_the_corridor() -> None:
    rng = np.random.default_rng(4)
    # plain walls, no doors, no end: the translation along x is unobservable
    xs = np.arange(-6.0, 6.0, 0.04)
    walls = np.vstack([np.column_stack([xs, np.full_like(xs, 1.0)]), np.column_stack([xs, np.full_like(xs, -1.0)])])
    walls = walls + rng.normal(0, 0.005, walls.shape)
    target = icp.make_cloud(walls, voxel_m=0.05)
    yaw = np.radians(60.0)  # the scan turned: the covariance must be expressed in its frame
    pose = np.array([0.3, 0.0, yaw])
    source = icp.make_cloud(geo.transform_points(geo.inverse(pose), walls), voxel_m=0.05)
    res = icp.register(target, source, prior=pose, max_distance_m=0.15, iterations=30, sigma_m=0.01)
    assert res.ok
    cov = submap.line_covariance(target, source, res, sigma_m=0.01, effective_points=20)
    # in the source's frame the corridor runs along (cos(-60°), sin(-60°)): large there
    along = np.array([math.cos(-yaw), math.sin(-yaw)])
    across = np.array([-along[1], along[0]])
    var_along, var_across = along @ cov[:2, :2] @ along, across @ cov[:2, :2] @ across
    assert var_along > 0.01 and var_along > 100 * var_across  # only the normals' noise informs it
    assert var_across < 1e-3
    # Open3D's point-to-point information claims the translation along the corridor as well
    assert along @ res.cov[:2, :2] @ along < 1e-3


def test_ad_inverse_moves_a_left_perturbation_to_the_right() -> None:
    pose = np.array([1.2, -0.4, 0.7])
    eta = np.array([1e-4, -2e-4, 3e-4])
    left = geo.compose(eta, pose)  # exp(eta) ∘ pose to first order
    right = geo.compose(pose, submap.ad_inverse(pose) @ eta)
    np.testing.assert_allclose(left, right, atol=1e-7)


def test_sparse_prediction_keeps_the_typical_step() -> None:
    from mapreview.frontend.odometry import _sparse_prediction

    rel = np.zeros((8, 3))
    rel[1:6] = [1.0, 0.0, 0.0]
    rel[6] = [0.2, 0.1, 0.5]  # a short step (a turn, or a corridor step that came out short)
    pred = _sparse_prediction(rel, 7, 5)
    # its direction and turn, the typical length of the recent steps
    assert np.hypot(*pred[:2]) == pytest.approx(1.0)
    assert math.atan2(pred[1], pred[0]) == pytest.approx(math.atan2(0.1, 0.2))
    assert pred[2] == pytest.approx(0.5)
    np.testing.assert_array_equal(_sparse_prediction(rel, 7, 0), rel[6])  # 0: the last step
    rel[6] = [1.5, 0.0, 0.1]  # a longer step is predicted as it is
    np.testing.assert_array_equal(_sparse_prediction(rel, 7, 5), rel[6])
