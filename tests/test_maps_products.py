"""Each map product is made once per trajectory and is the same as when every step is run
eagerly on its own (the way the maps were built before the products became lazy): same raw
cloud, same trees, same quality figures, same cleaned cloud and the same occupancy grid."""

from __future__ import annotations

import filecmp
import json
import pickle

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mapreview.config import Config
from mapreview.maps import (
    build_layers,
    clean_cloud,
    map_quality,
    occupancy_grid,
    project_scans,
    tree_inventory,
)
from mapreview.maps.metrics import point_entropy, revisit_nn
from mapreview.pipeline import process, run


@pytest.fixture(scope="module")
def processed(sample_logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("products")
    process(sample_logs / "forest_loop.mcap", Config(), out_dir=out, use_cache=False)
    return out


@pytest.fixture(scope="module")
def result(sample_logs, processed):
    return run(sample_logs / "forest_loop.mcap", Config().checked(), cache_dir=processed / ".cache")


def _eager(result, kind: str) -> dict:
    """Every product of one trajectory, each step run on its own."""
    cfg = result.config.maps
    sol = result.solutions[kind]
    raw = project_scans(result.flight, result.frontend, sol.poses, trajectory=kind, config=cfg)
    inventory = tree_inventory(result.graph, sol, raw, config=cfg)
    grid = occupancy_grid(result.flight, result.frontend, sol.poses, cfg, trajectory=kind)
    return {
        "raw": raw,
        "inventory": inventory,
        "grid": grid,
        "cloud": clean_cloud(raw, cfg),
        "quality": map_quality(raw, inventory, grid=grid, config=cfg),
    }


def _same_inventory(a, b) -> None:
    np.testing.assert_array_equal(a.xy_m, b.xy_m)
    np.testing.assert_array_equal(a.radius_m, b.radius_m)
    np.testing.assert_array_equal(a.n_obs, b.n_obs)
    np.testing.assert_array_equal(a.contour_spread_m, b.contour_spread_m)
    np.testing.assert_array_equal(a.xy_cov, b.xy_cov)


@pytest.mark.parametrize("kind", ["frontend", "window", "global"])
def test_lazy_layers_equal_the_eager_steps(result, kind: str) -> None:
    layers = result.layers()[kind]
    ref = _eager(result, kind)
    np.testing.assert_array_equal(layers.raw.xyz_m, ref["raw"].xyz_m)
    _same_inventory(layers.inventory, ref["inventory"])
    assert json.dumps(layers.quality, sort_keys=True) == json.dumps(ref["quality"], sort_keys=True)
    assert layers.quality["hit_cells"] == int(np.count_nonzero(ref["grid"].hits)) > 0
    np.testing.assert_array_equal(layers.grid.image, ref["grid"].image)
    np.testing.assert_array_equal(layers.grid.hits, ref["grid"].hits)
    np.testing.assert_array_equal(layers.grid.passes, ref["grid"].passes)
    np.testing.assert_array_equal(layers.grid.origin_xy, ref["grid"].origin_xy)
    np.testing.assert_array_equal(layers.cloud.xyz_m, ref["cloud"].xyz_m)
    np.testing.assert_array_equal(layers.cloud.keyframe, ref["cloud"].keyframe)


def test_the_exported_trajectory_products_are_cached_after_the_write(sample_logs, processed) -> None:
    # process wrote map.ply and map.pgm of the global map: its cleaned cloud and grid were
    # computed then and cached again; the other trajectories' were never needed
    fresh = run(sample_logs / "forest_loop.mcap", Config().checked(), cache_dir=processed / ".cache")
    assert all(fresh.cached.values())
    layers = fresh.layers()
    assert layers["global"].computed == {"cloud", "grid"}
    assert layers["window"].computed == layers["frontend"].computed == frozenset()


def test_pickled_layers_cast_their_grid_once_attached(result) -> None:
    sol = result.solutions["window"]
    fresh = build_layers(result.flight, result.frontend, result.graph, sol, result.config.maps, trajectory="window")
    back = pickle.loads(pickle.dumps(fresh))
    assert back.computed == frozenset() and back.quality == fresh.quality
    with pytest.raises(RuntimeError):
        _ = back.grid
    back.attach(result.flight, result.frontend, sol.poses)
    np.testing.assert_array_equal(back.grid.image, fresh.grid.image)
    assert back.grid is back.grid  # computed once


def test_point_entropy_counts_cells_like_unique_rows(result) -> None:
    raw = result.layers()["global"].raw
    cells = np.floor(raw.xyz_m[:, :2].astype(np.float64) / 0.1).astype(np.int64)
    _, counts = np.unique(cells, axis=0, return_counts=True)
    p = counts / counts.sum()
    assert point_entropy(raw, 0.1) == float(-(p * np.log2(p)).sum())


def test_revisit_distance_is_one_query_of_48_neighbours(result) -> None:
    """Asking 8 neighbours first and 48 only where needed gives the one-query figure exactly."""
    raw = result.layers()["frontend"].raw
    xy = raw.xyz_m[:, :2].astype(np.float64)
    q = np.random.default_rng(0).choice(len(raw), size=20_000, replace=False)
    dist, nbr = cKDTree(xy).query(xy[q], k=48)
    other = np.abs(raw.stamp_ns[nbr] - raw.stamp_ns[q][:, None]) >= 10_000_000_000
    has = other.any(axis=1)
    assert 0.5 < has.mean() < 1.0  # some samples need more than 8 neighbours, some have none
    one = float(np.mean(dist[np.arange(q.size), np.argmax(other, axis=1)][has]))
    assert revisit_nn(raw) == one == result.layers()["frontend"].quality["revisit_nn_m"]
    # the first 8 s of the flight: no two scans 10 s apart, no figure
    first = raw.stamp_ns < raw.stamp_ns.min() + 8_000_000_000
    short = type(raw)(trajectory="frontend", xyz_m=raw.xyz_m[first], stamp_ns=raw.stamp_ns[first], keyframe=raw.keyframe[first])
    assert len(short) > 1000 and np.isnan(revisit_nn(short))
    assert revisit_nn(short, min_gap_s=4.0) > 0


def test_a_warm_process_writes_the_same_files(sample_logs, processed, tmp_path) -> None:
    out = tmp_path / "warm"
    out.mkdir()
    (out / ".cache").symlink_to(processed / ".cache", target_is_directory=True)
    warm = process(sample_logs / "forest_loop.mcap", Config(), out_dir=out)
    assert all(warm.report["cached"].values())
    for name in ("map.ply", "map.pgm", "map.yaml", "trees.csv", "trajectory_global.tum", "graph.g2o", "loop_closures.csv"):
        assert filecmp.cmp(processed / name, out / name, shallow=False), name
    a, b = (json.loads((d / "report.json").read_text()) for d in (processed, out))
    for key in ("counts", "quality", "trust", "truth", "warnings"):
        assert a.get(key) == b.get(key), key
