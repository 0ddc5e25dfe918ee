"""`mapreview process` writes the output contract of DESIGN.md, caches its stages and states
how far the result is from ground truth when the log carries it."""

from __future__ import annotations

import csv
import json

import numpy as np
import open3d as o3d
import pytest
import yaml
from contract import CONTRACT

from mapreview import cli
from mapreview.config import Config
from mapreview.pipeline import process, run
from mapreview.types import Decision

REAL_LOGS = ["datmo_parallel.bag", "scan_tools_demo.bag", "cartographer_backpack_2d_tiny.bag"]


def _check_contract(out, n_keyframes: int) -> dict:
    for name in CONTRACT:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for kind in ("frontend", "window", "global"):
        tum = np.loadtxt(out / f"trajectory_{kind}.tum")
        assert tum.shape == (n_keyframes, 8)
        assert np.all(np.diff(tum[:, 0]) > 0)
        assert np.allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)
    with open(out / "trees.csv") as f:
        header = next(csv.reader(f))
    assert header[:5] == ["id", "x", "y", "radius", "n_obs"]
    with open(out / "loop_closures.csv") as f:
        header = next(csv.reader(f))
    assert header[:10] == ["id", "from_t", "to_t", "dx", "dy", "dyaw", "inliers", "rmse", "gnc_weight", "status"]
    cloud = o3d.io.read_point_cloud(str(out / "map.ply"))
    assert len(cloud.points) > 100
    meta = yaml.safe_load((out / "map.yaml").read_text())
    assert meta["image"] == "map.pgm" and meta["resolution"] > 0 and len(meta["origin"]) == 3
    assert "VERTEX_SE2" in (out / "graph.g2o").read_text()[:10000]
    assert Config.load(out / "config.yaml") == Config()
    return json.loads((out / "report.json").read_text())


@pytest.mark.parametrize("name", REAL_LOGS)
def test_process_real_logs_writes_the_contract(real_data, tmp_path, name):
    result = process(real_data / name, Config(), out_dir=tmp_path / "out", use_cache=False)
    report = _check_contract(tmp_path / "out", result.report["counts"]["keyframes"])
    assert set(report["timings_s"]) >= {"read", "frontend", "graph", "window", "global", "write"}
    assert set(report["quality"]) == {"frontend", "window", "global"}
    if name == "datmo_parallel.bag":  # motion-capture ground truth: the report says how far
        ate = report["truth"]["global"]["trajectory"]["ate_rmse_m"]
        assert 0.0 < ate < 5.0
    else:
        assert "truth" not in report


def test_second_run_comes_from_the_cache(real_data, tmp_path):
    cache = tmp_path / "cache"
    first = run(real_data / "datmo_parallel.bag", Config(), cache_dir=cache)
    assert not any(first.cached.values())
    second = run(real_data / "datmo_parallel.bag", Config(), cache_dir=cache)
    assert all(second.cached.values())
    assert np.array_equal(first.solutions["global"].poses, second.solutions["global"].poses)
    # other back-end settings reuse the front-end, and recompute the graph
    other = Config().with_overrides("backend", window_s=3.0)
    third = run(real_data / "datmo_parallel.bag", other, cache_dir=cache)
    assert third.cached["read"] and third.cached["frontend"] and not third.cached["graph"]


def test_a_review_resolves_the_same_whether_or_not_the_cache_existed(sample_logs, tmp_path):
    """The solver a review re-optimizes with is the same after a cold run as after a cached
    one: a re-solve (the reviewed trajectory and tree map of `serve` and `export`) gives the
    same bits. It once stayed warm from the cold run's global solve, ~1e-6 m off the other."""
    log, cache = sample_logs / "forest_loop.mcap", tmp_path / "cache"
    cold = run(log, Config(), use_cache=False, cache_dir=cache)
    warm = run(log, Config(), cache_dir=cache)
    assert all(warm.cached.values())
    loop = cold.graph.loops[0].id
    for decisions in ({}, {loop: Decision.REJECTED}):
        a, b = cold.solver.solve(decisions), warm.solver.solve(decisions)
        assert np.array_equal(a.poses, b.poses) and np.array_equal(a.landmark_xy, b.landmark_xy)


def test_damaged_cache_entries_are_recomputed(real_data, tmp_path):
    cache = tmp_path / "cache"
    run(real_data / "scan_tools_demo.bag", Config(), cache_dir=cache)
    for entry in cache.rglob("*.pkl"):
        entry.write_bytes(b"not a pickle")
    again = run(real_data / "scan_tools_demo.bag", Config(), cache_dir=cache)
    assert not any(again.cached.values())


def test_cli_process_bad_log_is_one_clear_error(real_data, tmp_path, capsys):
    code = cli.main(["process", str(real_data / "bad_scan_tools_sparsifier_rosrecord_v1.2.bag"), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1
    assert "bad_scan_tools_sparsifier_rosrecord_v1.2.bag" in err and "Traceback" not in err


def test_maps_of_the_pipeline_solutions_are_cached(real_data, tmp_path):
    out = tmp_path / "out"
    process(real_data / "scan_tools_demo.bag", Config(), out_dir=out)
    cached_maps = sorted(p.name.split("-")[1] for p in (out / ".cache").rglob("maps-*.pkl"))
    assert cached_maps == ["frontend", "global", "window"]
    first = (out / "trees.csv").read_text()
    process(real_data / "scan_tools_demo.bag", Config(), out_dir=out)
    assert (out / "trees.csv").read_text() == first


@pytest.mark.parametrize("name", ["forest_loop.mcap", "indoor.mcap"])
def test_process_sample_logs_corrects_the_frontend(sample_logs, tmp_path, name):
    """The bundled simulated flights carry ground truth: the report states the errors, and the
    global optimization (loop closures kept) beats the front-end's trajectory and tree map."""
    result = process(sample_logs / name, Config(), out_dir=tmp_path / "out")
    report = _check_contract(tmp_path / "out", result.report["counts"]["keyframes"])
    counts = report["counts"]
    assert counts["loop_candidates"] > 0 and counts["loops_kept"] >= 0.9 * counts["loop_candidates"]
    truth = report["truth"]
    ate = {k: truth[k]["trajectory"]["ate_rmse_m"] for k in ("frontend", "window", "global")}
    assert ate["global"] < ate["frontend"] and ate["global"] < 0.05
    assert truth["global"]["tree_rmse_m"] < truth["frontend"]["tree_rmse_m"]
    assert truth["global"]["tree_rmse_m"] < 0.05
    # a good flight: the never-worse rule stays quiet and nothing falls back
    assert report["warnings"] == [] and report["trust"]["fallback"] is None
    assert not report["trust"]["verdicts"][0]["worse_than_frontend"]
    assert "WARNING" not in result.summary()
