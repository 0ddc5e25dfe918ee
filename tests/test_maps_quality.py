"""Tree inventory and map-quality figures on the simulated forest of ``synthetic.maps``."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic.maps import World, corrupt, make_world, with_poses

from mapreview.config import MapsConfig
from mapreview.maps import (
    map_quality,
    occupancy_grid,
    project_scans,
    support_points,
    tree_inventory,
    truth_errors,
)

CFG = MapsConfig()
FIGURES = ["contour_spread_m", "duplicate_stems", "revisit_nn_m", "point_entropy_bits", "hit_cells"]


@pytest.fixture(scope="module")
def world() -> World:
    return make_world(seed=3)


def assess(world: World, poses: np.ndarray, kind: str) -> tuple[dict, dict]:
    fe, sol = with_poses(world, poses, kind)
    cloud = project_scans(world.flight, fe, poses, trajectory=kind)
    inv = tree_inventory(world.graph, sol, cloud, config=CFG)
    grid = occupancy_grid(world.flight, fe, poses, CFG)
    return map_quality(cloud, inv, grid=grid, config=CFG), truth_errors(world.flight, fe, world.graph, sol, inventory=inv)


def test_inventory_on_the_true_trajectory_matches_the_true_trees(world: World) -> None:
    fe, sol = with_poses(world, world.truth_poses, "truth")
    cloud = project_scans(world.flight, fe, world.truth_poses, trajectory="truth")
    inv = tree_inventory(world.graph, sol, cloud, config=CFG)
    tree = world.graph.landmark_xy  # landmark l belongs to the tree at this position
    owner = np.argmin(np.hypot(*(tree[:, None, :] - world.tree_xy[None]).transpose(2, 0, 1)), axis=1)
    pos_err = np.hypot(*(inv.xy_m - world.tree_xy[owner]).T)
    diam_err = 2 * (inv.radius_m - world.tree_r[owner])
    assert np.isfinite(inv.contour_spread_m).all()  # every landmark refitted
    assert np.sqrt(np.mean(pos_err**2)) < 0.01
    assert np.max(np.abs(diam_err)) < 0.03
    # the stated uncertainty is honest: errors within 4 sigma
    assert np.all(np.abs(diam_err) < 4 * 2 * inv.radius_std_m + 0.005)
    np.testing.assert_array_equal(inv.n_obs, np.bincount(world.graph.obs_landmark))
    # the contour spread is the laser's 1 cm noise
    assert 0.005 < np.median(inv.contour_spread_m) < 0.015


def test_support_points_come_from_observing_keyframes_only(world: World) -> None:
    fe, sol = with_poses(world, world.truth_poses, "truth")
    cloud = project_scans(world.flight, fe, world.truth_poses, trajectory="truth")
    support = support_points(cloud, world.graph, sol.landmark_xy, world.graph.landmark_radius_m, gate_m=0.3)
    for lm in range(0, len(support), 5):
        observers = world.graph.obs_pose[world.graph.obs_landmark == lm]
        assert support[lm].size > 0
        assert set(cloud.keyframe[support[lm]]) <= set(observers)
        # one landmark per lap: its support lies in that lap only
        assert len(set(world.lap[cloud.keyframe[support[lm]]])) == 1


def test_inventory_without_a_cloud_uses_the_observations(world: World) -> None:
    _, sol = with_poses(world, world.truth_poses, "truth")
    inv = tree_inventory(world.graph, sol, None)
    np.testing.assert_allclose(inv.xy_m, sol.landmark_xy)
    np.testing.assert_allclose(inv.radius_m, world.graph.landmark_radius_m)
    assert np.isnan(inv.contour_spread_m).all() and np.isnan(inv.radius_std_m).all()
    many = inv.n_obs >= 2
    std = np.sqrt(inv.xy_cov[many][:, [0, 1], [0, 1]])
    # 2 cm observation noise over n observations
    assert np.all(std < 0.03) and np.all(std > 0.02 / np.sqrt(inv.n_obs[many])[:, None] / 3)


@pytest.mark.parametrize("level", [1.0, 2.0])
def test_every_quality_figure_gets_worse_when_the_trajectory_drifts(world: World, level: float) -> None:
    good, _ = assess(world, world.truth_poses, "truth")
    bad, _ = assess(world, corrupt(world.truth_poses, seed=7, trans_m=0.03 * level, yaw_rad=0.004 * level), "drift")
    for key in FIGURES:
        assert bad[key] > good[key], key
    assert good["duplicate_stems"] == 0
    # the lap-split landmarks of each tree coincide on the true trajectory
    assert good["coincident_landmarks"] == len(world.tree_xy)


def test_figures_grow_with_the_drift(world: World) -> None:
    small, _ = assess(world, corrupt(world.truth_poses, seed=7, trans_m=0.01, yaw_rad=0.001), "small")
    large, _ = assess(world, corrupt(world.truth_poses, seed=7, trans_m=0.05, yaw_rad=0.006), "large")
    for key in ["contour_spread_m", "revisit_nn_m", "point_entropy_bits", "hit_cells"]:
        assert large[key] > small[key], key


def test_truth_errors(world: World) -> None:
    _, good = assess(world, world.truth_poses, "truth")
    _, bad = assess(world, corrupt(world.truth_poses, seed=7), "drift")
    assert good["trajectory"]["ate_rmse_m"] < 1e-9
    assert good["trees"]["detected"] == len(world.tree_xy)
    assert good["trees"]["matched"] == len(world.graph.landmark_xy) and good["trees"]["not_trees"] == 0
    assert good["trees"]["position_rmse_m"] < 0.01 and good["trees"]["diameter_mae_m"] < 0.01
    assert bad["trajectory"]["ate_rmse_m"] > 0.1
    assert bad["trees"]["position_rmse_m"] > 10 * good["trees"]["position_rmse_m"]
    assert bad["tree_rmse_m"] == bad["trees"]["position_rmse_m"]


def test_truth_errors_are_empty_without_truth(world: World) -> None:
    fe, sol = with_poses(world, world.truth_poses, "truth")
    assert truth_errors(replace(world.flight, truth=None), fe, world.graph, sol) == {}
    no_trees = truth_errors(replace(world.flight, truth_trees=None), fe, world.graph, sol)
    assert "trajectory" in no_trees and "trees" not in no_trees
