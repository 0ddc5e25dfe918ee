"""The maps' fast paths against the versions they replace: the compiled ray casting of the
occupancy grid (OpenCV lines), the stems' compiled circle refit (SciPy's public
``least_squares``)."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.maps import make_world, with_poses

from mapreview.config import Config, MapsConfig
from mapreview.maps import occupancy_grid, project_scans, tree_inventory, trees
from mapreview.maps.kernels import cast_rays
from mapreview.maps.occupancy import _beams, grid_counts_reference
from mapreview.maps.trees import fit_circle, fit_circle_reference, fit_circles
from mapreview.pipeline import run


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


def _arc(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """A noisy arc with branch-like outliers and a poor start: points, start centre and radius,
    true centre."""
    r = rng.uniform(0.05, 0.5)
    c = rng.uniform(-20, 20, 2)
    a = rng.uniform(0, 2 * np.pi) + np.linspace(0, rng.uniform(0.3, 3.0), int(rng.integers(5, 200)))
    pts = c + r * np.column_stack([np.cos(a), np.sin(a)]) + rng.normal(0, 0.01, (a.size, 2))
    pts[: a.size // 6] += rng.uniform(-0.3, 0.3, (a.size // 6, 2))
    return pts, c + rng.normal(0, 0.1, 2), r * rng.uniform(0.5, 1.5), c


@pytest.mark.parametrize("seed", range(4))
def test_circle_refit_is_scipys_least_squares(seed: int) -> None:
    """The compiled trust-region loop against the public ``least_squares``: the same circle,
    covariance and residual, bit for bit for most arcs; the others differ by rounding (NumPy's
    vectorized ``log1p`` and ``pow`` are not the C library's) amplified by a short arc's
    ill-conditioning: at most 3e-9 m measured on 1000 arcs. Fits that run away (radius of
    kilometres: the inventory rejects them) may stop elsewhere and are not compared."""
    rng = np.random.default_rng(seed)
    close = exact = compared = 0
    for _ in range(50):
        pts, start, r0, c = _arc(rng)
        got, ref = fit_circle(pts, start, r0), fit_circle_reference(pts, start, r0)
        if ref[0][2] > 5.0:
            continue
        compared += 1
        np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=1e-8)
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-5, atol=0)
        assert abs(got[2] - ref[2]) <= 1e-9 or (np.isnan(got[2]) and np.isnan(ref[2]))
        exact += bool(np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]))
        close += bool(np.hypot(*(got[0][:2] - c)) < 0.05)
    assert compared >= 40 and exact >= 0.9 * compared, (compared, exact)
    assert close >= 10, close  # and they are fits (short arcs with outliers may be off)


def test_batched_circle_refits_are_the_single_ones() -> None:
    rng = np.random.default_rng(7)
    arcs = [_arc(rng) for _ in range(30)]
    xy = np.concatenate([a[0] for a in arcs])
    bounds = np.concatenate([[0], np.cumsum([len(a[0]) for a in arcs])])
    x, cov, rms = fit_circles(xy, bounds, np.array([a[1] for a in arcs]), np.array([a[2] for a in arcs]))
    for k, (pts, start, r0, _) in enumerate(arcs):
        one = fit_circle(pts, start, r0)
        np.testing.assert_array_equal(x[k], one[0])
        np.testing.assert_array_equal(cov[k], one[1])
        np.testing.assert_array_equal(rms[k], one[2])
    with pytest.raises(ValueError):
        fit_circles(xy, np.array([0, 0, len(xy)]), np.zeros((2, 2)), np.ones(2))


def _inventories(monkeypatch: pytest.MonkeyPatch, graph, sol, cloud) -> tuple:
    fast = tree_inventory(graph, sol, cloud)
    with monkeypatch.context() as m:
        m.setattr(trees, "fit_circles", trees.fit_circles_reference)
        ref = tree_inventory(graph, sol, cloud)
    return fast, ref


def _assert_same_inventory(fast, ref, *, exact_share: float) -> None:
    assert np.isfinite(fast.contour_spread_m).sum() > 3  # stems were refitted
    np.testing.assert_array_equal(np.isnan(fast.contour_spread_m), np.isnan(ref.contour_spread_m))
    np.testing.assert_array_equal(fast.n_obs, ref.n_obs)
    np.testing.assert_allclose(fast.xy_m, ref.xy_m, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.radius_m, ref.radius_m, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.radius_std_m, ref.radius_std_m, rtol=1e-5, atol=0)
    np.testing.assert_allclose(fast.xy_cov, ref.xy_cov, rtol=1e-5, atol=0)
    np.testing.assert_allclose(fast.contour_spread_m, ref.contour_spread_m, rtol=0, atol=1e-10)
    same = np.all(fast.xy_m == ref.xy_m, axis=1) & (fast.radius_m == ref.radius_m)
    assert same.mean() >= exact_share, same.mean()


def test_tree_inventory_is_the_same_with_the_public_least_squares(monkeypatch: pytest.MonkeyPatch) -> None:
    world = make_world(seed=5)
    frontend, sol = with_poses(world, world.truth_poses, "truth")
    cloud = project_scans(world.flight, frontend, sol.poses, trajectory="truth")
    _assert_same_inventory(*_inventories(monkeypatch, world.graph, sol, cloud), exact_share=0.95)


@pytest.fixture(scope="module")
def forest_result(forest_log, tmp_path_factory):
    return run(forest_log, Config(), cache_dir=tmp_path_factory.mktemp("stems") / ".cache")


@pytest.mark.parametrize("kind", ["frontend", "window", "global"])
def test_sample_log_inventory_is_the_same_with_the_public_least_squares(
    forest_result, kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """~300 stems a map: measured, all bit-identical but one stem of the window map (1.4e-9 m)."""
    r = forest_result
    sol = r.solutions[kind]
    cloud = project_scans(r.flight, r.frontend, sol.poses, trajectory=kind)
    fast, ref = _inventories(monkeypatch, r.graph, sol, cloud)
    assert len(fast) > 200
    _assert_same_inventory(fast, ref, exact_share=0.99)
