"""Occupancy grid (map_server convention) and the Open3D point-cloud steps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic.maps import World, make_world

from mapreview.config import MapsConfig
from mapreview.errors import ExportError
from mapreview.maps import (
    downsample,
    occupancy,
    occupancy_grid,
    project,
    project_scans,
    remove_outliers,
)
from mapreview.maps.occupancy import FREE, OCCUPIED, UNKNOWN, hit_cell_count
from mapreview.maps.project import downsample_reference
from mapreview.types import MapCloud


@pytest.fixture(scope="module")
def world() -> World:
    return make_world(seed=5)


@pytest.fixture(scope="module")
def grid(world: World):
    return occupancy_grid(world.flight, world.frontend, world.truth_poses, MapsConfig(grid_resolution_m=0.1))


def test_grid_marks_the_flight_path_free_and_the_stems_occupied(world: World, grid) -> None:
    assert grid.image.dtype == np.uint8
    assert set(np.unique(grid.image)) <= {FREE, OCCUPIED, UNKNOWN}
    r, c = grid.world_to_cell(world.truth_poses[:, :2])
    assert np.mean(grid.image[r, c] == FREE) > 0.95
    # the point of each stem that faces the path centre is seen from many keyframes
    toward = -world.tree_xy / np.linalg.norm(world.tree_xy, axis=1, keepdims=True)
    front = world.tree_xy + toward * (world.tree_r[:, None] - 0.03)
    r, c = grid.world_to_cell(front)
    assert np.mean(grid.image[r, c] == OCCUPIED) > 0.8
    # stem interiors are never crossed by a beam
    r, c = grid.world_to_cell(world.tree_xy[world.tree_r > 0.25])
    assert np.all(grid.image[r, c] != FREE)


def test_grid_layout_follows_map_server(world: World, grid) -> None:
    h, w = grid.image.shape
    x, y = grid.cell_centres()
    assert x.shape == (w,) and y.shape == (h,)
    assert y[0] > y[-1]  # row 0 is the top of the map
    np.testing.assert_allclose(x[0] - grid.resolution_m / 2, grid.origin_xy[0])
    np.testing.assert_allclose(y[-1] - grid.resolution_m / 2, grid.origin_xy[1])
    r, c = grid.world_to_cell(np.column_stack([x[[3, 17]], y[[5, 11]]]))
    np.testing.assert_array_equal(r, [5, 11])
    np.testing.assert_array_equal(c, [3, 17])
    meta = grid.yaml_dict("map.pgm")
    assert meta["origin"][:2] == pytest.approx(list(grid.origin_xy)) and meta["negate"] == 0
    # what map_server would compute from the PGM value agrees with the log-odds
    p_read = (255 - grid.image.astype(float)) / 255
    p = grid.probability
    seen = grid.hits + grid.passes > 0
    assert np.all(p[p_read > meta["occupied_thresh"]] > meta["occupied_thresh"])
    assert np.all(p[(p_read < meta["free_thresh"]) & seen] < meta["free_thresh"])


def test_no_return_beams_clear_space(world: World) -> None:
    cfg = MapsConfig(grid_resolution_m=0.2)
    full = occupancy_grid(world.flight, world.frontend, world.truth_poses, cfg)
    short = occupancy_grid(world.flight, world.frontend, world.truth_poses, replace(cfg, grid_free_range_m=2.0))
    assert np.count_nonzero(full.image == FREE) > 1.5 * np.count_nonzero(short.image == FREE)
    np.testing.assert_array_equal(full.hits, short.hits)


def test_grid_rejects_a_bad_resolution(world: World) -> None:
    with pytest.raises(ExportError, match="grid_resolution_m"):
        occupancy_grid(world.flight, world.frontend, world.truth_poses, MapsConfig(grid_resolution_m=0))


def test_downsample_keeps_real_attributes(world: World) -> None:
    cloud = project_scans(world.flight, world.frontend, world.truth_poses, trajectory="truth")
    down = downsample(cloud, 0.05)
    assert 0 < len(down) < len(cloud) / 3
    # every kept keyframe/stamp pair is one of the source's
    pairs = set(zip(cloud.keyframe.tolist(), cloud.stamp_ns.tolist(), strict=True))
    assert set(zip(down.keyframe.tolist(), down.stamp_ns.tolist(), strict=True)) <= pairs
    # one point per 5 cm voxel
    cells = np.floor((down.xyz_m - cloud.xyz_m.min(0)) / 0.05).astype(int)  # Open3D's voxel grid starts at the min bound
    assert np.unique(cells, axis=0).shape[0] >= 0.9 * len(down)


@pytest.mark.parametrize("method", ["statistical", "radius"])
def test_outlier_removal_drops_isolated_points(world: World, method: str) -> None:
    cloud = project_scans(world.flight, world.frontend, world.truth_poses, trajectory="truth")
    rng = np.random.default_rng(0)
    stray = np.column_stack([rng.uniform(-40, 40, (50, 2)) + 60, np.full(50, 1.5)]).astype(np.float32)
    noisy = MapCloud(
        trajectory="truth",
        xyz_m=np.vstack([cloud.xyz_m, stray]),
        stamp_ns=np.concatenate([cloud.stamp_ns, np.zeros(50, np.int64)]),
        keyframe=np.concatenate([cloud.keyframe, np.full(50, -1, np.int32)]),
    )
    kept = remove_outliers(noisy, method=method, neighbors=8, std_ratio=2.0, radius_m=0.3)
    assert np.count_nonzero(kept.keyframe == -1) <= 2
    assert len(kept) > 0.85 * len(cloud)
    with pytest.raises(ExportError, match="outlier method"):
        remove_outliers(noisy, method="median")


def test_downsample_is_open3ds_voxel_trace_point_for_point(world: World) -> None:
    """The NumPy sums with Open3D's voxel order give what ``voxel_down_sample_and_trace`` gives:
    the same centroids to the bit, in the same order, with the same source points."""
    cloud = project_scans(world.flight, world.frontend, world.truth_poses, trajectory="truth")
    for voxel in (0.05, 0.13, 0.5):
        got, ref = downsample(cloud, voxel), downsample_reference(cloud, voxel)
        assert len(got) == len(ref) > 0
        for name in ("xyz_m", "stamp_ns", "keyframe"):
            a, b = getattr(got, name), getattr(ref, name)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (voxel, name)


def test_blocks_of_keyframes_give_the_one_pass_products(world: World, monkeypatch: pytest.MonkeyPatch) -> None:
    """The projection and the grid, made block by block of keyframes, are those of one block."""
    config = MapsConfig(grid_resolution_m=0.1)
    args = (world.flight, world.frontend, world.truth_poses)
    products = []
    for block in (7, 100_000):
        monkeypatch.setattr(occupancy, "GRID_BLOCK", block)
        monkeypatch.setattr(project, "PROJECT_BLOCK", block)
        cloud = project_scans(*args, trajectory="truth")
        grid = occupancy_grid(*args, config)
        products.append([cloud.xyz_m, cloud.stamp_ns, cloud.keyframe, grid.image, grid.log_odds, grid.hits, grid.passes])
        products[-1].append(np.array([hit_cell_count(*args, config)]))
    assert len(world.frontend) > 7
    for a, b in zip(*products, strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
