"""The compiled ray casting of the occupancy grid against the OpenCV version it replaces."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.maps import make_world

from mapreview.config import MapsConfig
from mapreview.maps import occupancy_grid
from mapreview.maps.kernels import cast_rays
from mapreview.maps.occupancy import _beams, grid_counts_reference


@pytest.mark.parametrize("seed", range(6))
def test_ray_casting_matches_opencv_lines_with_clipping(seed: int) -> None:
    """Lines in every direction, end points (and lasers) outside the grid, repeated hits."""
    rng = np.random.default_rng(seed)
    for _ in range(40):
        w, h = (int(v) for v in rng.integers(3, 90, 2))
        k, n_beams = int(rng.integers(1, 6)), int(rng.integers(1, 50))
        inside = rng.random() < 0.5
        span = (0, 0) if inside else (-15, 15)
        origin = np.column_stack([rng.integers(span[0], w + span[1], k), rng.integers(span[0], h + span[1], k)]).astype(np.int64)
        ends = origin[:, None, :] + rng.integers(-150, 150, (k, n_beams, 2))
        reaches = rng.random((k, n_beams)) < 0.8
        n_hit = rng.integers(0, 25, k)
        hc = np.column_stack([rng.integers(0, w, n_hit.sum()), rng.integers(0, h, n_hit.sum())]).astype(np.int64)
        bounds = np.concatenate([[0], np.cumsum(n_hit)]).astype(np.int64)
        hits, passes = cast_rays(origin, ends, reaches, hc, bounds, w, h)
        ref_hits, ref_passes = grid_counts_reference(origin, ends, reaches, hc, bounds, w, h)
        np.testing.assert_array_equal(hits, ref_hits)
        np.testing.assert_array_equal(passes, ref_passes)
        assert passes.sum() > 0 or not reaches.any() or not inside


def test_grid_of_a_flight_matches_the_opencv_reference() -> None:
    world = make_world(seed=5)
    config = MapsConfig(grid_resolution_m=0.1, grid_free_range_m=6.0)
    grid = occupancy_grid(world.flight, world.frontend, world.truth_poses, config)
    b = _beams(world.flight, world.frontend, world.truth_poses, config)
    ang = b["angles"][None, :] + b["laser_pose"][:, 2:3]
    ends = b["laser_pose"][:, None, :2] + b["reach"][..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    cells_ends = np.floor((ends - b["lo"]) / b["res"]).astype(np.int64)
    origin = np.floor((b["laser_pose"][:, :2] - b["lo"]) / b["res"]).astype(np.int64)
    k_idx, _ = np.nonzero(b["hit"])
    bounds = np.searchsorted(k_idx, np.arange(b["poses"].shape[0] + 1))
    hits, passes = grid_counts_reference(origin, cells_ends, b["reach"] > 0, b["hc"], bounds, b["w"], b["h"])
    assert passes.sum() > 0 and hits.sum() > 0
    np.testing.assert_array_equal(grid.hits, np.flipud(hits))
    np.testing.assert_array_equal(grid.passes, np.flipud(passes))
