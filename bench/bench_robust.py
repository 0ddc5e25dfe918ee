"""Robust loop-closure classification on public 2D graphs, scored by the protocol of
/work/shared/notes/robust-loop-closure-protocol.md against GTSAM in the same run.

Graphs: GTSAM's shipped w10000 (Olson's city10000, TORO, rewritten as g2o and read by
``read_g2o``), its first 2000 poses, w100, and a generated 3500-pose Manhattan-like world with
known truth. Per graph: the clean graph (ours vs plain ``LevenbergMarquardtOptimizer``), then
Vertigo false loops at 10 %, 20 %, 50 % of the true loops over several seeds (ours vs
``GncLMOptimizer`` with the prior and odometry as known inliers, default loss and schedule).

Columns: false kept, true dropped, precision, recall, ATE to the reference (the set's truth, or
the clean graph's LM optimum), objective on the clean graph's Gaussian factors, wall time
including reading the file — and the ratios to the baseline.

    python -m bench.bench_robust [--quick] [--full] [--seeds N] [--ratios 0.1,0.5] [--counts 100]
                                 [--graphs a,b] [--gnc-cap S]

By default w10000 runs clean only and its first 2000 poses at 10 % with one seed (see LIMITS);
``--full`` runs them at every ratio and count with one seed (ours takes minutes per case on
the whole w10000). ``--counts``: cases with exactly that many false loops. GTSAM's GNC runs in
a subprocess stopped after ``--gnc-cap`` seconds (then reported as not finished: on the whole
w10000 with thousands of false loops it needs hours).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from bench.robust_graphs import (
    ate,
    gtsam_data_file,
    manhattan_g2o,
    toro_to_g2o,
    vertigo_false_loops,
)
from mapreview.backend.g2o import read_g2o, write_g2o
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig

RESULTS = Path(__file__).resolve().parent / "results"
# cases of the big graphs by default (GTSAM's GNC takes ~7 min on w10000's first 2000 poses with
# 10 % false loops, and hours on the whole graph): (ratios, seeds); --ratios/--seeds override
LIMITS = {"w10000_2k": ([0.1], 1), "w10000": ([], 1)}
FULL_SEEDS = {"w10000_2k": 1, "w10000": 1}  # seeds of the big graphs with --full


def _pose(p) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def gtsam_problem(graph):
    """Prior + odometry + loops as plain Gaussian factors, the file's initial values; returns
    (factor graph, values, number of known inliers = prior + odometry)."""
    fg = gtsam.NonlinearFactorGraph()
    fg.add(
        gtsam.PriorFactorPose2(
            X(0), _pose(graph.initial[0]), gtsam.noiseModel.Diagonal.Sigmas([1e-4, 1e-4, 1e-5])
        )
    )
    for i, j, r, c in zip(graph.odom_from, graph.odom_to, graph.odom_rel, graph.odom_cov, strict=True):
        fg.add(gtsam.BetweenFactorPose2(X(int(i)), X(int(j)), _pose(r), gtsam.noiseModel.Gaussian.Covariance(c)))
    n_known = fg.size()
    for lp in graph.loops:
        fg.add(
            gtsam.BetweenFactorPose2(
                X(lp.i), X(lp.j), _pose(lp.rel_pose), gtsam.noiseModel.Gaussian.Covariance(lp.cov)
            )
        )
    v = gtsam.Values()
    for k, p in enumerate(graph.initial):
        v.insert(X(k), _pose(p))
    return fg, v, n_known


def poses_of(values, n: int) -> np.ndarray:
    return np.array([[values.atPose2(X(k)).x(), values.atPose2(X(k)).y(), values.atPose2(X(k)).theta()] for k in range(n)])


def values_of(poses) -> gtsam.Values:
    v = gtsam.Values()
    for k, p in enumerate(poses):
        v.insert(X(k), _pose(p))
    return v


def run_lm(path: Path):
    t0 = time.perf_counter()
    graph = read_g2o(path)
    fg, v, _ = gtsam_problem(graph)
    out = gtsam.LevenbergMarquardtOptimizer(fg, v, gtsam.LevenbergMarquardtParams()).optimize()
    return poses_of(out, graph.n_poses), time.perf_counter() - t0, np.ones(len(graph.loops), bool)


def run_gnc(path: Path):
    t0 = time.perf_counter()
    graph = read_g2o(path)
    fg, v, n_known = gtsam_problem(graph)
    params = gtsam.GncLMParams()
    params.setKnownInliers(list(range(n_known)))
    opt = gtsam.GncLMOptimizer(fg, v, params)
    out = opt.optimize()
    w = np.asarray(opt.getWeights())[n_known:]
    return poses_of(out, graph.n_poses), time.perf_counter() - t0, w > 0.5


def run_gnc_capped(path: Path, cap_s: float):
    """:func:`run_gnc` in a subprocess stopped after ``cap_s`` seconds: (poses, time, kept) or
    None when it did not finish."""
    out = path.with_suffix(".gnc.npz")
    try:
        subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--gnc-worker", str(path), str(out)],
            timeout=cap_s, check=True,
        )
    except subprocess.TimeoutExpired:
        return None
    d = np.load(out)
    return d["poses"], float(d["time_s"]), d["kept"]


def run_ours(path: Path, config: BackendConfig):
    t0 = time.perf_counter()
    graph = read_g2o(path)
    sol = GlobalSolver(graph, config).solve()
    return sol.poses, time.perf_counter() - t0, sol.loop_weight > 0.5


def score(kept, injected, poses, ref, clean_fg, t):
    true = ~injected
    fk = int(np.sum(kept & injected))
    td = int(np.sum(~kept & true))
    tk = int(np.sum(kept & true))
    return {
        "false_kept": fk,
        "true_dropped": td,
        "precision": tk / max(tk + fk, 1),
        "recall": tk / max(int(true.sum()), 1),
        "ate_m": ate(poses, ref),
        "objective": float(clean_fg.error(values_of(poses))),
        "time_s": t,
    }


def prepare(name: str, tmp: Path):
    """(g2o path, reference poses or None for 'clean LM optimum') of a graph, or None."""
    if name == "manhattan3500":
        p = tmp / "manhattan3500.g2o"
        truth = manhattan_g2o(p, 3500, seed=1)
        return p, truth
    src_name, cap = {
        "w10000": ("w10000.graph", None),
        "w10000_2k": ("w10000.graph", 2000),
        "w100": ("w100.graph", None),
    }[name]
    src = gtsam_data_file(src_name)
    if src is None:
        return None
    p = tmp / f"{name}.g2o"
    toro_to_g2o(src, p, cap)
    return p, None


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--gnc-worker":
        poses, t, kept = run_gnc(Path(sys.argv[2]))
        np.savez(sys.argv[3], poses=poses, time_s=t, kept=kept)
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="w100 at 10 %% and 50 %%, the Manhattan world at 10 %%, one seed")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--graphs", default="w100,manhattan3500,w10000_2k,w10000")
    ap.add_argument("--ratios", default="0.1,0.2,0.5")
    ap.add_argument("--counts", default="", help="cases with exactly these numbers of false loops, e.g. 100")
    ap.add_argument("--full", action="store_true", help="the big graphs at every ratio and count too (one seed)")
    ap.add_argument("--gnc-cap", type=float, default=600.0, help="seconds after which GNC is stopped")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--out", default="", help="JSON file name in bench/results/")
    args = ap.parse_args()
    graphs = args.graphs.split(",")
    explicit = any(a.startswith(("--ratios", "--seeds", "--counts")) for a in sys.argv[1:])
    ratios = [float(r) for r in args.ratios.split(",") if r]
    counts = [int(c) for c in args.counts.split(",") if c]
    seeds = args.seeds
    if args.quick:
        graphs, ratios, seeds = ["w100", "manhattan3500"], [0.1, 0.5], 1
        explicit = False
        LIMITS["manhattan3500"] = ([0.1], 1)
    config = BackendConfig()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_robust_"))
    hdr = (
        f"{'graph':14} {'case':10} {'who':5} {'fk':>5} {'td':>5} {'prec':>6} {'rec':>6} "
        f"{'ATE m':>9} {'objective':>12} {'time s':>8}"
    )
    print(hdr)
    for name in graphs:
        prep = prepare(name, tmp)
        if prep is None:
            print(f"{name}: not shipped with this GTSAM, skipped")
            continue
        path, truth = prep
        clean = read_g2o(path)
        clean_fg, _, _ = gtsam_problem(clean)
        lm_poses, lm_t, _ = run_lm(path)
        ref = truth if truth is not None else lm_poses
        n_true = len(clean.loops)
        g_ratios, g_seeds, g_counts = ratios, seeds, counts
        if args.full and name in FULL_SEEDS:
            g_seeds = FULL_SEEDS[name]
        elif not explicit and name in LIMITS:
            (g_ratios, g_seeds), g_counts = LIMITS[name], []
        cases = [("clean", None, 0)] + [
            (f"{int(r * 100)}%", int(round(r * n_true)), s) for r in g_ratios for s in range(g_seeds)
        ] + [(f"n{c}", c, s) for c in g_counts for s in range(g_seeds)]
        for case, ratio, seed in cases:
            if ratio is None:
                p = path
                injected = np.zeros(n_true, bool)
            else:
                rng = np.random.default_rng(1000 + seed)
                false = vertigo_false_loops(clean, ratio, rng)
                g = replace(clean, loops=clean.loops + false)
                p = tmp / f"{name}_{case}_{seed}.g2o"
                write_g2o(p, g)
                injected = np.array([lp.injected for lp in g.loops])
            if ratio is None:
                base = score(np.ones(n_true, bool), injected, lm_poses, ref, clean_fg, lm_t)
                who_base = "LM"
            elif not args.no_baseline:
                who_base = "GNC"
                got = run_gnc_capped(p, args.gnc_cap)
                if got is None:
                    base = None
                    print(f"{name:14} {case + '/' + str(seed):10} GNC   not finished in {args.gnc_cap:.0f} s", flush=True)
                else:
                    bp, bt, bk = got
                    base = score(bk, injected, bp, ref, clean_fg, bt)
            else:
                base = None
                who_base = None
            op, ot, ok = run_ours(p, config)
            ours = score(ok, injected, op, ref, clean_fg, ot)
            row = {"graph": name, "case": case, "seed": seed, "n_true": n_true, "ours": ours, "baseline": base,
                   "baseline_kind": who_base if base else None,
                   "baseline_cap_s": args.gnc_cap if (ratio is not None and base is None and not args.no_baseline) else None}
            if base:
                row["ratio"] = {
                    # against a reference that is the baseline's own optimum the ratio is moot
                    "ate": ours["ate_m"] / base["ate_m"] if base["ate_m"] > 1e-6 else None,
                    "objective": ours["objective"] / max(base["objective"], 1e-12),
                    "time": ours["time_s"] / max(base["time_s"], 1e-12),
                }
            rows.append(row)
            for who, s in (("ours", ours), (who_base, base)):
                if s is None:
                    continue
                print(
                    f"{name:14} {case + ('/' + str(seed) if ratio else ''):10} {who:5} {s['false_kept']:5d} "
                    f"{s['true_dropped']:5d} {s['precision']:6.3f} {s['recall']:6.3f} {s['ate_m']:9.4f} "
                    f"{s['objective']:12.5g} {s['time_s']:8.2f}"
                )
            if base:
                r = row["ratio"]
                a = "-" if r["ate"] is None else f"{r['ate']:.2f}x"
                print(f"{'':14} {'':10} ratio ATE {a}  objective {r['objective']:.4f}x  time {r['time']:.2f}x", flush=True)
            RESULTS.mkdir(exist_ok=True)
            out = RESULTS / (args.out or ("robust_quick.json" if args.quick else "robust.json"))
            out.write_text(json.dumps(rows, indent=1))  # after every case: a long run keeps what it measured
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
