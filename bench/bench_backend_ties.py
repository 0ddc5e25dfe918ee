"""Loop landmark ties and window speed on a recorded forest log (default: the 120 s sample).

    .venv/bin/python -m bench.bench_backend_ties [LOG] [--no-maps]

Runs read → front-end once (cached under ``bench/results/``), then for the back-end with and
without ``loop_landmark_ties`` (the baseline, same run): graph, window and global solve times,
duplicate stems (``mapreview.maps`` quality) and tree RMSE against the log's truth, on the
global solution and on one where every loop is rejected. Results go to
``bench/results/bench_backend_ties.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pickle
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"


def say(text: str) -> None:
    print(text, flush=True)


def _frontend(log: Path, config):
    from mapreview.frontend import run_frontend
    from mapreview.logs import open_flight

    flight = open_flight([log], config.logs)
    digest = hashlib.sha1(
        (str(log.resolve()) + str(log.stat().st_mtime) + repr(config.frontend)).encode()
    ).hexdigest()[:12]
    cache = RESULTS / f"ties_frontend_{digest}.pkl"
    if cache.exists():
        return flight, pickle.loads(cache.read_bytes())
    t0 = time.perf_counter()
    fe = run_frontend(flight, config.frontend)
    say(f"  front-end {time.perf_counter() - t0:.1f} s")
    RESULTS.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps(fe))
    return flight, fe


def _maps(flight, fe, graph, sol, config) -> dict:
    from mapreview.maps import build_layers

    layers = build_layers(flight, fe, graph, sol, config.maps, trajectory="global", with_grid=False)
    trees = layers.truth.get("trees", {})
    return {
        "duplicate_stems": layers.quality["duplicate_stems"],
        "coincident_landmarks": layers.quality["coincident_landmarks"],
        "tree_rmse_m": trees.get("position_rmse_m", float("nan")),
        "tree_one_to_one_rmse_m": trees.get("one_to_one_rmse_m", float("nan")),
        "ate_rmse_m": layers.truth.get("trajectory", {}).get("ate_rmse_m", float("nan"))
        if isinstance(layers.truth.get("trajectory"), dict)
        else float("nan"),
    }


def run_variant(name: str, flight, fe, backend, config, with_maps: bool) -> dict:
    from mapreview.backend import build_graph
    from mapreview.backend.solver import GlobalSolver, solve_window
    from mapreview.types import Decision

    t0 = time.perf_counter()
    graph = build_graph(fe, backend)
    t_graph = time.perf_counter() - t0
    t0 = time.perf_counter()
    window = solve_window(graph, backend)
    t_window = time.perf_counter() - t0
    solver = GlobalSolver(graph, backend)
    t0 = time.perf_counter()
    glob = solver.solve()
    t_global = time.perf_counter() - t0
    t0 = time.perf_counter()
    rejected = solver.solve({lp.id: Decision.REJECTED for lp in graph.loops})
    t_reject = time.perf_counter() - t0
    from mapreview.backend.graph import landmark_groups

    pairs = graph.loop_landmark_ties
    out = {
        "keyframes": graph.n_poses,
        "landmarks": len(graph.landmark_xy),
        "loops": len(graph.loops),
        "kept_loops": int(sum(w > 0.5 for w in glob.loop_weight)),
        "tie_pairs": int(len(pairs)),
        "stems_after_grouping": int(len(set(landmark_groups(graph, glob.loop_weight).tolist()))),
        "time_s": {"graph": t_graph, "window": t_window, "global": t_global, "reject_all": t_reject},
    }
    if with_maps:
        cfg = dataclasses.replace(config, backend=backend)
        out["global"] = _maps(flight, fe, graph, glob, cfg)
        out["window"] = _maps(flight, fe, graph, window, cfg)
        out["all_rejected"] = _maps(flight, fe, graph, rejected, cfg)
    say(f"  [{name}] {graph.n_poses} keyframes, {len(graph.landmark_xy)} landmarks, "
        f"{len(graph.loops)} loops ({out['kept_loops']} kept), {out['tie_pairs']} tied pairs, "
        f"{out['stems_after_grouping']} landmark groups")
    t = out["time_s"]
    say(f"    times: graph {t['graph']:.2f} s, window {t['window']:.2f} s, global {t['global']:.2f} s, "
        f"re-solve with all loops rejected {t['reject_all']:.2f} s")
    for kind in ("window", "global", "all_rejected"):
        if kind in out:
            m = out[kind]
            say(f"    {kind:12s} duplicate stems {m['duplicate_stems']:4d} (coincident {m['coincident_landmarks']:4d}), "
                f"tree RMSE {m['tree_rmse_m'] * 100:6.2f} cm (one-to-one {m['tree_one_to_one_rmse_m'] * 100:6.2f} cm)")
    return out


def window_batches(fe, config, batches: list[int], flight) -> int:
    """solve_window per ``window_batch`` (the first is the baseline): time, ATE and the largest
    pose difference to the baseline."""
    from mapreview.backend import build_graph
    from mapreview.backend.solver import solve_window
    from mapreview.geometry import interpolate_poses, trajectory_errors

    graph = build_graph(fe, config.backend)
    truth = interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, graph.stamp_ns)
    base = None
    out = {}
    for b in batches:
        cfg = dataclasses.replace(config.backend, window_batch=b)
        t0 = time.perf_counter()
        sol = solve_window(graph, cfg)
        dt = time.perf_counter() - t0
        ate = trajectory_errors(sol.poses, truth)["ate_rmse_m"]
        if base is None:
            base = (sol, dt)
        diff = float(abs(sol.poses[:, :2] - base[0].poses[:, :2]).max())
        out[b] = {"time_s": dt, "ate_rmse_m": ate, "max_xy_diff_m": diff}
        say(f"  window_batch {b:3d}: {dt:6.2f} s ({base[1] / dt:4.1f}x), ATE {ate * 100:.3f} cm, "
            f"max xy difference to batch {batches[0]}: {diff * 100:.2f} cm")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "bench_backend_window.json").write_text(json.dumps(out, indent=2))
    return 0


def main() -> int:
    from mapreview.config import Config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", default=str(ROOT / "sample_logs" / "forest_loop.mcap"))
    ap.add_argument("--no-maps", action="store_true", help="timings only")
    ap.add_argument("--only", default="baseline,ties")
    ap.add_argument(
        "--window-batches", default="", help="e.g. 1,5: time solve_window per batch size only"
    )
    args = ap.parse_args()
    config = Config()
    say(f"log {args.log}")
    flight, fe = _frontend(Path(args.log), config)
    if args.window_batches:
        return window_batches(fe, config, [int(b) for b in args.window_batches.split(",")], flight)
    fields = {f.name for f in dataclasses.fields(config.backend)}
    variants = {}
    if "loop_landmark_ties" in fields:
        variants["baseline"] = dataclasses.replace(config.backend, loop_landmark_ties=False)
        variants["ties"] = dataclasses.replace(config.backend, loop_landmark_ties=True)
    else:
        variants["baseline"] = config.backend
    results = {}
    for name, backend in variants.items():
        if name in args.only.split(","):
            results[name] = run_variant(name, flight, fe, backend, config, not args.no_maps)
    if "baseline" in results and "ties" in results and not args.no_maps:
        b, t = results["baseline"]["global"], results["ties"]["global"]
        say(f"  duplicate stems {b['duplicate_stems']} -> {t['duplicate_stems']}, tree RMSE "
            f"{b['tree_rmse_m'] * 100:.2f} -> {t['tree_rmse_m'] * 100:.2f} cm")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "bench_backend_ties.json").write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
