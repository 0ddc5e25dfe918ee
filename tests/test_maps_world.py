"""The simulated forest of :mod:`synthetic.maps` itself, and the projection of its scans."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.maps import LASER_Z, World, make_world

from mapreview.maps.project import project_scans


@pytest.fixture(scope="module")
def world() -> World:
    return make_world()


# ------------------------------------------------------------------------------------------
def test_scans_hit_the_true_trees(world: World) -> None:
    finite = np.isfinite(world.flight.scan.ranges_m)
    assert 0.05 < finite.mean() < 0.9  # the forest is neither empty nor a wall
    assert world.graph.obs_pose.size > 5 * len(world.frontend)
    assert len(world.graph.landmark_xy) > len(world.tree_xy)  # laps split the landmarks


def test_projection_on_truth_draws_the_true_circles(world: World) -> None:
    cloud = project_scans(world.flight, world.frontend, world.truth_poses, trajectory="truth")
    r = world.flight.scan.ranges_m
    with np.errstate(invalid="ignore"):
        assert len(cloud) == int((np.isfinite(r) & (r >= 0.1) & (r < 30.0)).sum())
    d = np.hypot(cloud.xyz_m[:, None, 0] - world.tree_xy[None, :, 0], cloud.xyz_m[:, None, 1] - world.tree_xy[None, :, 1])
    residual = np.min(np.abs(d - world.tree_r), axis=1)
    assert np.sqrt(np.mean(residual**2)) < 0.02  # the scan noise, 1 cm, and float32 rounding
    np.testing.assert_allclose(cloud.xyz_m[:, 2], 1.5 + LASER_Z, atol=1e-5)
    assert set(np.unique(cloud.keyframe)) <= set(range(len(world.frontend)))
    np.testing.assert_array_equal(cloud.stamp_ns, world.frontend.stamp_ns[cloud.keyframe])


def test_projection_honours_the_laser_mount(world: World) -> None:
    from dataclasses import replace

    no_tf = replace(world.flight, T_body_laser=None)
    cloud = project_scans(no_tf, world.frontend, world.truth_poses, trajectory="truth")
    d = np.hypot(cloud.xyz_m[:, None, 0] - world.tree_xy[None, :, 0], cloud.xyz_m[:, None, 1] - world.tree_xy[None, :, 1])
    residual = np.min(np.abs(d - world.tree_r), axis=1)
    # ignoring the 10 cm lever arm smears the contours
    assert np.sqrt(np.mean(residual**2)) > 0.04


def test_projection_rejects_a_foreign_trajectory(world: World) -> None:
    from mapreview.errors import ExportError

    with pytest.raises(ExportError, match="one \\(x, y, yaw\\) per front-end keyframe"):
        project_scans(world.flight, world.frontend, world.truth_poses[:-3], trajectory="x")
