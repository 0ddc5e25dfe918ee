"""SE(2) helpers and trajectory errors on known answers."""

from __future__ import annotations

import numpy as np

from mapreview import geometry as g
from mapreview.frontend.matching import rigid_transform_2d


def test_compose_inverse_relative_round_trip():
    rng = np.random.default_rng(1)
    a = rng.uniform(-5, 5, (50, 3))
    b = rng.uniform(-5, 5, (50, 3))
    b[:, 2] = g.wrap_angle(b[:, 2])
    assert np.allclose(g.relative(a, g.compose(a, b)), b)
    assert np.allclose(g.compose(a, g.inverse(a)), 0.0, atol=1e-12)


def test_transform_points_matches_compose():
    pose = np.array([1.0, -2.0, 0.7])
    pts = np.array([[1.0, 0.0], [0.0, 2.0]])
    as_poses = g.compose(pose, np.column_stack([pts, np.zeros(2)]))
    assert np.allclose(g.transform_points(pose, pts), as_poses[:, :2])


def test_quaternion_yaw_round_trip():
    yaw = np.linspace(-3.1, 3.1, 21)
    assert np.allclose(g.yaw_from_quat(g.quat_from_yaw(yaw)), yaw)


def test_rigid_transform_recovers_known_motion():
    rng = np.random.default_rng(2)
    src = rng.uniform(-20, 20, (12, 2))
    truth = np.array([0.8, -1.3, np.radians(17.0)])
    got = rigid_transform_2d(src, g.transform_points(truth, src))
    assert np.allclose(got, truth, atol=1e-9)


def test_trajectory_errors_are_zero_for_a_rigidly_moved_copy_and_grow_with_drift():
    t = np.linspace(0, 2 * np.pi, 400)
    ref = np.column_stack([10 * np.cos(t), 10 * np.sin(t), g.wrap_angle(t + np.pi / 2)])
    moved = g.compose(np.array([3.0, -4.0, 0.5]), ref)
    assert g.trajectory_errors(moved, ref)["ate_rmse_m"] < 1e-9
    drift = ref.copy()
    drift[:, 0] += np.linspace(0, 2.0, len(ref))
    e = g.trajectory_errors(drift, ref)
    assert e["ate_rmse_m"] > 0.1
    assert e["rpe_per_10m"] > 0.0
    assert abs(e["path_length_m"] - 2 * np.pi * 10) < 0.1


def test_interpolate_poses_across_the_yaw_wrap():
    stamps = np.array([0, 10], dtype=np.int64)
    poses = np.array([[0.0, 0.0, np.pi - 0.1], [2.0, 0.0, -np.pi + 0.1]])
    mid = g.interpolate_poses(stamps, poses, np.array([5]))
    assert np.allclose(mid[0, :2], [1.0, 0.0])
    assert abs(abs(mid[0, 2]) - np.pi) < 1e-9
