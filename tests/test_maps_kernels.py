"""The maps' fast paths against the versions they replace: the compiled ray casting of the
occupancy grid (OpenCV lines), the stems' circle refit (SciPy's public ``least_squares``)."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.maps import make_world, with_poses

from mapreview.config import MapsConfig
from mapreview.maps import occupancy_grid, project_scans, tree_inventory, trees
from mapreview.maps.kernels import cast_rays
from mapreview.maps.occupancy import _beams, grid_counts_reference
from mapreview.maps.trees import fit_circle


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


@pytest.mark.parametrize("seed", range(4))
def test_circle_refit_is_scipys_least_squares_exactly(seed: int) -> None:
    """Arcs with noise, branch-like outliers and a poor start: the same circle, covariance and
    residual, to the last bit, as the public ``least_squares`` call."""
    rng = np.random.default_rng(seed)
    close = 0
    for _ in range(25):
        r = rng.uniform(0.05, 0.5)
        c = rng.uniform(-20, 20, 2)
        a = rng.uniform(0, 2 * np.pi) + np.linspace(0, rng.uniform(0.3, 3.0), int(rng.integers(5, 80)))
        pts = c + r * np.column_stack([np.cos(a), np.sin(a)]) + rng.normal(0, 0.01, (a.size, 2))
        pts[: a.size // 6] += rng.uniform(-0.3, 0.3, (a.size // 6, 2))
        start = c + rng.normal(0, 0.1, 2)
        r0 = r * rng.uniform(0.5, 1.5)
        got, ref = fit_circle(pts, start, r0), fit_circle(pts, start, r0, reference=True)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
        assert got[2] == ref[2] or (np.isnan(got[2]) and np.isnan(ref[2]))
        close += bool(np.hypot(*(got[0][:2] - c)) < 0.05)
    assert close >= 5, close  # and they are fits (short arcs with outliers may be off)


def test_tree_inventory_is_the_same_with_the_public_least_squares(monkeypatch: pytest.MonkeyPatch) -> None:
    world = make_world(seed=5)
    frontend, sol = with_poses(world, world.truth_poses, "truth")
    cloud = project_scans(world.flight, frontend, sol.poses, trajectory="truth")
    fast = tree_inventory(world.graph, sol, cloud)
    monkeypatch.setattr(trees, "_trf_no_bounds", None)
    public = tree_inventory(world.graph, sol, cloud)
    assert np.isfinite(fast.contour_spread_m).sum() > 3  # stems were refitted
    for field in ("xy_m", "radius_m", "radius_std_m", "xy_cov", "n_obs", "contour_spread_m"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(public, field))
