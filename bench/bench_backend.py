"""Back-end benchmarks (issue 5): accuracy on a simulated forest flight with a loop, robustness to
injected false loops, GTSAM's Victoria Park dataset, and scaling.

    .venv/bin/python -m bench.bench_backend                # all sections
    .venv/bin/python -m bench.bench_backend --only a,b     # some sections
    .venv/bin/python -m bench.bench_backend --max-scale 10000

Every figure is printed with the baseline measured in the same run; results go to
``bench/results/bench_backend.json`` and the Fig. 6(b)–(d) reproduction to
``bench/results/backend_fig6.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def say(text: str) -> None:
    print(text, flush=True)


# --------------------------------------------------------------------------------------------
# (a) simulated forest flight with a loop, through the real pipeline


def _tree_errors(
    landmarks: np.ndarray,
    trees: np.ndarray,
    n_obs: np.ndarray,
    gate_m: float = 0.5,
    well_seen: int = 30,
    radius_m: np.ndarray | None = None,
) -> dict:
    """Landmarks (already in the truth frame) against the true stems: RMSE of those within
    ``gate_m`` of a stem (the rest are clutter the front-end took for trees: branch clusters,
    bushes), the same for landmarks with at least ``well_seen`` observations, and counts.
    ``rmse_in_stem_m`` uses the maps' rule instead (``mapreview.maps.metrics.truth_errors``):
    a landmark counts when its centre lies inside the stem (or within 0.1 m of a thinner one's
    centre) — a branch cluster 0.4 m beside a thin stem is within 0.5 m but not the stem."""
    d = np.linalg.norm(landmarks[:, None] - trees[None], axis=2)
    nearest = d.min(1)
    tree_of = d.argmin(1)
    ok = nearest <= gate_m
    well = ok & (n_obs >= well_seen)
    inside = (
        nearest <= np.maximum(radius_m[tree_of], 0.1) if radius_m is not None else ok
    )
    return {
        "rmse_in_stem_m": float(np.sqrt(np.mean(nearest[inside] ** 2)))
        if inside.any()
        else float("nan"),
        "landmarks_in_stems": int(inside.sum()),
        "rmse_m": float(np.sqrt(np.mean(nearest[ok] ** 2))) if ok.any() else float("nan"),
        "median_m": float(np.median(nearest[ok])) if ok.any() else float("nan"),
        "rmse_well_seen_m": float(np.sqrt(np.mean(nearest[well] ** 2)))
        if well.any()
        else float("nan"),
        "landmarks_well_seen": int(well.sum()),
        "landmarks_on_trees": int(ok.sum()),
        "landmarks_off_trees": int((~ok).sum()),
        "distinct_trees": int(len(np.unique(tree_of[ok]))),
        "true_trees": int(len(trees)),
    }


def _simulated_flight(sim_overrides: dict, frontend_overrides: dict, tmp: Path):
    from mapreview.config import Config
    from mapreview.frontend import run_frontend
    from mapreview.logs import open_flight
    from mapreview.sim import simulate

    cfg = (
        Config()
        .with_overrides("sim", **sim_overrides)
        .with_overrides("frontend", **frontend_overrides)
    )
    path = tmp / f"sim_{abs(hash(json.dumps(sim_overrides, sort_keys=True))) % 10**8}.mcap"
    t0 = time.perf_counter()
    simulate(cfg.sim, path)
    t_sim = time.perf_counter() - t0
    flight = open_flight([path], cfg.logs)
    t0 = time.perf_counter()
    fe = run_frontend(flight, cfg.frontend)
    return flight, fe, t_sim, time.perf_counter() - t0


def _evaluate(
    name: str,
    fe,
    truth: np.ndarray,
    trees: np.ndarray,
    figure: Path | None,
    tree_radius_m: np.ndarray | None = None,
) -> dict:
    from mapreview.backend import build_graph
    from mapreview.backend.solver import GlobalSolver, frontend_solution, solve_window
    from mapreview.config import BackendConfig
    from mapreview.geometry import (
        align_se2,
        relative,
        trajectory_errors,
        transform_points,
        wrap_angle,
    )

    cfg = BackendConfig()
    t0 = time.perf_counter()
    graph = build_graph(fe, cfg)
    t_graph = time.perf_counter() - t0
    sols = {"frontend": frontend_solution(graph)}
    t0 = time.perf_counter()
    sols["window"] = solve_window(graph, cfg)
    t_window = time.perf_counter() - t0
    t0 = time.perf_counter()
    sols["global"] = GlobalSolver(graph, cfg).solve()
    t_global = time.perf_counter() - t0
    # baseline of the same run: loops constrain poses only (no landmark ties)
    sols["no ties"] = GlobalSolver(graph, dataclasses.replace(cfg, loop_landmark_ties=False)).solve()
    out = {
        "keyframes": graph.n_poses,
        "landmarks": len(graph.landmark_xy),
        "loops": len(graph.loops),
    }
    # loop candidates against the truth
    wrong = [
        lp.id
        for lp in graph.loops
        if np.linalg.norm(lp.rel_pose[:2] - relative(truth[lp.i], truth[lp.j])[:2]) > 0.3
        or abs(wrap_angle(lp.rel_pose[2] - relative(truth[lp.i], truth[lp.j])[2])) > np.radians(2)
    ]
    out["loops_wrong_vs_truth"] = len(wrong)
    for kind, sol in sols.items():
        err = trajectory_errors(sol.poses, truth)
        T = align_se2(sol.poses, truth)
        n_obs = np.bincount(graph.obs_landmark, minlength=len(graph.landmark_xy))
        trees_err = (
            _tree_errors(transform_points(T, sol.landmark_xy), trees, n_obs, radius_m=tree_radius_m)
            if len(sol.landmark_xy)
            else {}
        )
        out[kind] = {
            "ate_rmse_m": err["ate_rmse_m"],
            "yaw_rmse_deg": err["yaw_rmse_deg"],
            "final_drift_m": err["final_drift_m"],
            "trees": trees_err,
        }
    out["time_s"] = {"graph": t_graph, "window": t_window, "global": t_global}
    ratio = out["frontend"]["ate_rmse_m"] / out["global"]["ate_rmse_m"]
    out["ate_ratio_frontend_over_global"] = ratio
    say(
        f"  [{name}] {graph.n_poses} keyframes, {len(graph.landmark_xy)} landmarks, {len(graph.loops)} loop candidates ({len(wrong)} wrong vs truth)"
    )
    for kind in sols:
        o = out[kind]
        tr = o["trees"]
        say(
            f"    {kind:8s} ATE {o['ate_rmse_m'] * 100:7.2f} cm  yaw {o['yaw_rmse_deg']:.3f} deg  "
            f"trees RMSE {tr.get('rmse_m', float('nan')) * 100:6.2f} cm, median "
            f"{tr.get('median_m', float('nan')) * 100:5.2f} cm ({tr.get('landmarks_on_trees', 0)} on stems, "
            f"{tr.get('landmarks_off_trees', 0)} clutter); seen >= 30 times: "
            f"{tr.get('rmse_well_seen_m', float('nan')) * 100:5.2f} cm ({tr.get('landmarks_well_seen', 0)}); "
            f"inside a stem: {tr.get('rmse_in_stem_m', float('nan')) * 100:5.2f} cm ({tr.get('landmarks_in_stems', 0)})"
        )
    say(
        f"    front-end ATE / global ATE = {ratio:.2f}x (target >= 5x)   "
        f"times: graph {t_graph:.2f} s, window {t_window:.2f} s, global {t_global:.2f} s"
    )
    if figure is not None:
        _fig6(figure, graph.stamp_ns, truth, {k: v for k, v in sols.items() if k != "no ties"}, title=name)
        say(f"    figure: {figure}")
    return out


def _fig6(path: Path, stamp_ns, truth, sols, title: str) -> None:
    """The paper's Fig. 6(b)-(d): x, y and heading differences to the truth, initial vs
    optimized (and the window), each trajectory SE(2)-aligned to the truth first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mapreview.geometry import align_se2, compose, wrap_angle

    t = (np.asarray(stamp_ns) - stamp_ns[0]) * 1e-9
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    style = {
        "frontend": ("tab:green", "initial (front-end)"),
        "window": ("tab:orange", "window"),
        "global": ("tab:red", "optimized (global)"),
    }
    for kind, sol in sols.items():
        p = compose(align_se2(sol.poses, truth), sol.poses)
        d = p - truth
        d[:, 2] = np.degrees(wrap_angle(d[:, 2]))
        c, label = style[kind]
        for ax, q in zip(axes, range(3), strict=True):
            ax.plot(t, d[:, q] * (100 if q < 2 else 1), color=c, label=label, lw=1)
    for ax, lab, sub in zip(
        axes,
        ["x difference (cm)", "y difference (cm)", "heading difference (deg)"],
        "bcd",
        strict=True,
    ):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.set_title(f"({sub})", loc="left", fontsize=9)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"Position and heading difference to ground truth\n{title}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _paper_style_frontend(
    fe, truth: np.ndarray, rng: np.random.Generator, sigma=(0.01, 0.01, 0.003)
):
    """Paper §V-A: "we add Gaussian noise to the ground truth trajectory and treat it as the
    initial trajectory estimation" — here to each step of the true motion (a random walk, i.e.
    drift), with the real front-end's tree features kept and the noise's covariance reported."""
    from mapreview.geometry import compose, relative, wrap_angle

    sig = np.asarray(sigma)
    rel = relative(truth[:-1], truth[1:]) + rng.normal(0, 1, (len(truth) - 1, 3)) * sig
    rel[:, 2] = wrap_angle(rel[:, 2])
    poses = np.zeros_like(truth)
    poses[0] = truth[0]
    for k in range(1, len(truth)):
        poses[k] = compose(poses[k - 1], rel[k - 1])
    return dataclasses.replace(
        fe, poses=poses, odom_rel=rel, odom_cov=np.tile(np.diag(sig**2), (len(rel), 1, 1))
    )


def section_a(results: dict, tmp: Path):
    from mapreview.geometry import interpolate_poses

    say("\n(a) simulated forest flight with a loop (mapreview.sim -> logs -> frontend -> backend)")
    runs = {}
    keep = None
    for name, sim_o, fe_o in [
        ("default sim, seed 0", {}, {}),
        (
            "hard: 240 s, 12 m laser, more clutter, no IMU heading",
            {"duration_s": 240.0, "laser_range_m": 12.0, "clutter": 0.6, "seed": 1},
            {"use_imu_heading": False},
        ),
    ]:
        flight, fe, t_sim, t_fe = _simulated_flight(sim_o, fe_o, tmp)
        truth = interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, fe.stamp_ns)
        trees = flight.truth_trees.xy_m
        radii = flight.truth_trees.radius_m
        say(f"  simulated in {t_sim:.1f} s, front-end {t_fe:.1f} s")
        fig = RESULTS / ("backend_fig6.png" if not runs else "backend_fig6_hard.png")
        runs[name] = _evaluate(name, fe, truth, trees, fig, radii)
        if keep is None:
            keep = (fe, truth, trees, radii)
    fe, truth, trees, radii = keep
    name = "paper V-A: real features, Gaussian-noise initial trajectory"
    pfe = _paper_style_frontend(fe, truth, np.random.default_rng(0))
    runs[name] = _evaluate(name, pfe, truth, trees, RESULTS / "backend_fig6_paper.png", radii)
    results["a"] = runs
    return pfe, truth


# --------------------------------------------------------------------------------------------
# (b) injected false loops


def section_b(results: dict, fe, truth: np.ndarray):
    from mapreview.backend import build_graph
    from mapreview.backend.graph import with_loops
    from mapreview.backend.solver import GlobalSolver
    from mapreview.config import BackendConfig
    from mapreview.geometry import trajectory_errors
    from mapreview.types import LoopStatus
    from tests.synthetic.graphs import false_loops

    say(
        "\n(b) 20% false loop candidates injected (plausible: near on the estimate, 1.5-5 m / <20 deg off)"
    )
    graph = build_graph(fe, BackendConfig())
    out = {}
    for seed in (0, 1, 2):
        fake = false_loops(graph, 0.2, np.random.default_rng(seed))
        g = with_loops(graph, graph.loops + fake)
        fake_ids = {lp.id for lp in fake}
        for robust in ("dcs", "gnc", "pcm", "none"):
            t0 = time.perf_counter()
            sol = GlobalSolver(g, BackendConfig(robust=robust)).solve()
            dt = time.perf_counter() - t0
            kept = np.array([s is LoopStatus.KEPT for s in sol.loop_status])
            is_fake = np.array([lp.id in fake_ids for lp in g.loops])
            r = {
                "true": int((~is_fake).sum()),
                "false": int(is_fake.sum()),
                "false_surviving": int((kept & is_fake).sum()),
                "true_kept_share": float(kept[~is_fake].mean())
                if (~is_fake).any()
                else float("nan"),
                "ate_m": trajectory_errors(sol.poses, truth)["ate_rmse_m"],
                "time_s": dt,
            }
            out[f"seed{seed}_{robust}"] = r
            say(
                f"  seed {seed} {robust:4s}: {r['false']} false, {r['false_surviving']} survive; "
                f"{r['true_kept_share'] * 100:5.1f}% of {r['true']} true kept; ATE {r['ate_m'] * 100:.2f} cm; {dt:.2f} s"
            )
    results["b"] = out


# --------------------------------------------------------------------------------------------
# (c) Victoria Park


def section_c(results: dict):
    import gtsam

    from bench.bench_backend_common import victoria_park_graph
    from mapreview.backend.solver import GlobalSolver
    from mapreview.config import BackendConfig

    say("\n(c) GTSAM's Victoria Park (real data)")
    path = gtsam.findExampleDataFile("victoria_park.txt")
    graph, initial = gtsam.load2D(path)
    prior = gtsam.PriorFactorPose2(
        0, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas([1e-4, 1e-4, 1e-5])
    )
    graph.add(prior)
    n_poses = sum(1 for k in initial.keys() if gtsam.Symbol(k).chr() != ord("l"))
    say(
        f"  {n_poses} poses, {initial.size() - n_poses} landmarks, {graph.size()} factors; "
        f"dead-reckoning error {graph.error(initial):.4g}"
    )
    out = {}

    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
    v = opt.optimize()
    out["lm_dead_reckoning"] = {
        "error": graph.error(v),
        "time_s": time.perf_counter() - t0,
        "iterations": int(opt.iterations()),
    }
    say(
        f"  LM from dead reckoning (gtsam): error {out['lm_dead_reckoning']['error']:.4g} "
        f"in {out['lm_dead_reckoning']['time_s']:.1f} s"
    )

    # iSAM2 over the sequence: factors grouped by the newest pose they touch
    t0 = time.perf_counter()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    groups: dict[int, list] = {}
    for n in range(graph.size()):
        f = graph.at(n)
        poses = [k for k in f.keys() if gtsam.Symbol(k).chr() != ord("l")]
        groups.setdefault(max(poses), []).append(f)
    known: set[int] = set()
    for k in sorted(groups):
        fg = gtsam.NonlinearFactorGraph()
        nv = gtsam.Values()
        for f in groups[k]:
            fg.add(f)
            if isinstance(f, gtsam.BetweenFactorPose2) and k not in known and not nv.exists(k):
                nv.insert(k, isam.calculateEstimatePose2(f.keys()[0]).compose(f.measured()))
            if isinstance(f, gtsam.PriorFactorPose2) and not nv.exists(k):
                nv.insert(k, f.prior())
        pose = nv.atPose2(k) if nv.exists(k) else isam.calculateEstimatePose2(k)
        for f in groups[k]:
            if isinstance(f, gtsam.BearingRangeFactor2D):
                lk = f.keys()[1]
                if lk not in known and not nv.exists(lk):
                    m = f.measured()
                    b, r = m.bearing().theta(), m.range()
                    nv.insert(lk, pose.transformFrom(gtsam.Point2(r * np.cos(b), r * np.sin(b))))
        isam.update(fg, nv)
        known.update(nv.keys())
    est = isam.calculateEstimate()
    out["isam2"] = {"error": graph.error(est), "time_s": time.perf_counter() - t0}
    say(
        f"  iSAM2 over the sequence (gtsam):  error {out['isam2']['error']:.4g} in {out['isam2']['time_s']:.1f} s"
    )

    t0 = time.perf_counter()
    pg = victoria_park_graph(path)
    solver = GlobalSolver(pg, BackendConfig(global_init="sequential", robust="none"))
    sol = solver.solve()
    dt = time.perf_counter() - t0
    # the same values on GTSAM's own graph, to be sure the errors compare
    ids = sorted(k for k in initial.keys() if gtsam.Symbol(k).chr() != ord("l"))
    lms = sorted(k for k in initial.keys() if gtsam.Symbol(k).chr() == ord("l"))
    vals = gtsam.Values()
    for n, k in enumerate(ids):
        vals.insert(k, gtsam.Pose2(*sol.poses[n]))
    for n, k in enumerate(lms):
        vals.insert(k, gtsam.Point2(*sol.landmark_xy[n]))
    out["mapreview_sequential"] = {
        "error": graph.error(vals),
        "own_error": sol.final_error,
        "time_s": dt,
        "iterations": sol.iterations,
    }
    o = out["mapreview_sequential"]
    say(
        f"  mapreview GlobalSolver, sequential init + LM: error {o['error']:.4g} (on GTSAM's graph) "
        f"in {dt:.1f} s (incl. reading)"
    )
    say(
        f"  -> error {o['error'] / out['isam2']['error']:.2f}x iSAM2's, time {dt / out['isam2']['time_s']:.2f}x; "
        f"error {o['error'] / out['lm_dead_reckoning']['error']:.3f}x plain LM's"
    )
    results["c"] = out


# --------------------------------------------------------------------------------------------
# (d) scaling, one size per process so that peak RSS belongs to that size


def _vm_hwm_mb() -> float:
    """Peak resident set of this process (VmHWM; unlike ru_maxrss it starts afresh at exec,
    so it is not the parent's peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _scale_one(n: int, decision: bool) -> dict:
    import tracemalloc

    from mapreview.backend.solver import GlobalSolver
    from mapreview.config import BackendConfig
    from mapreview.geometry import trajectory_errors
    from mapreview.types import Decision
    from tests.synthetic.graphs import synthetic_pose_graph

    rss0 = _vm_hwm_mb()
    graph, truth = synthetic_pose_graph(n, odom_sigma=(0.01, 0.01, 0.0005))
    out = {"keyframes": n, "loops": len(graph.loops)}
    tracemalloc.start()
    t0 = time.perf_counter()
    solver = GlobalSolver(graph, BackendConfig())
    out["build_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = solver.solve()
    out["solve_s"] = time.perf_counter() - t0
    out["python_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    out["peak_rss_mb"] = _vm_hwm_mb()
    out["rss_before_mb"] = rss0
    out["ate_m"] = trajectory_errors(sol.poses, truth)["ate_rmse_m"]
    out["ate_dead_reckoning_m"] = trajectory_errors(graph.initial, truth)["ate_rmse_m"]
    out["kept_share"] = float(np.mean(sol.loop_weight)) if len(sol.loop_weight) else float("nan")
    t0 = time.perf_counter()
    GlobalSolver(graph, BackendConfig(robust="none")).solve()
    out["plain_lm_s"] = time.perf_counter() - t0
    if decision:
        mid = graph.loops[len(graph.loops) // 2].id
        t0 = time.perf_counter()
        solver.solve({mid: Decision.REJECTED})
        out["redecide_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        solver.solve({mid: Decision.REJECTED, graph.loops[1].id: Decision.ACCEPTED})
        out["redecide2_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        GlobalSolver(graph, BackendConfig()).solve({mid: Decision.REJECTED})
        out["cold_after_decision_s"] = time.perf_counter() - t0
    return out


def section_d(results: dict, max_scale: int):
    say(
        "\n(d) scaling of the global optimization (synthetic lawn-mower graphs, a loop every 20 keyframes)"
    )
    out = {}
    for n in (1000, 10000, 100000):
        if n > max_scale:
            say(f"  {n}: skipped (--max-scale {max_scale})")
            continue
        cmd = [sys.executable, "-m", "bench.bench_backend", "--scale-one", str(n)] + (
            ["--decision"] if n == 10000 else []
        )
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent)
        if proc.returncode != 0:
            say(f"  {n}: failed: {proc.stderr[-800:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        out[str(n)] = r
        line = (
            f"  {n:6d} keyframes, {r['loops']} loops: build {r['build_s']:.2f} s, GNC solve {r['solve_s']:.2f} s "
            f"(plain LM {r['plain_lm_s']:.2f} s), peak RSS {r['peak_rss_mb']:.0f} MB "
            f"({r['peak_rss_mb'] - r['rss_before_mb']:.0f} MB above the imports) "
            f"(python heap peak {r['python_peak_mb']:.0f} MB); ATE {r['ate_m'] * 100:.1f} cm "
            f"vs dead reckoning {r['ate_dead_reckoning_m']:.2f} m"
        )
        say(line)
        if "redecide_s" in r:
            say(
                f"         one decision (reject a loop) warm: {r['redecide_s'] * 1000:.0f} ms, second decision "
                f"{r['redecide2_s'] * 1000:.0f} ms; cold solve with it {r['cold_after_decision_s']:.2f} s "
                f"-> {r['cold_after_decision_s'] / r['redecide_s']:.1f}x faster warm"
            )
        say(f"         (wall {time.perf_counter() - t0:.1f} s)")
    results["d"] = out


# --------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="a,b,c,d")
    ap.add_argument("--max-scale", type=int, default=100000)
    ap.add_argument("--scale-one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--decision", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.scale_one:
        print(json.dumps(_scale_one(args.scale_one, args.decision)))
        return 0
    import logging

    logging.basicConfig(level=logging.WARNING)
    only = set(args.only.split(","))
    results: dict = {}
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pfe = truth = None
        if "a" in only or "b" in only:
            pfe, truth = section_a(results, Path(tmp)) if "a" in only else (None, None)
        if "b" in only:
            if pfe is None:
                from mapreview.geometry import interpolate_poses

                flight, fe, _, _ = _simulated_flight({}, {}, Path(tmp))
                truth = interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, fe.stamp_ns)
                pfe = _paper_style_frontend(fe, truth, np.random.default_rng(0))
            section_b(results, pfe, truth)
    if "c" in only:
        section_c(results)
    if "d" in only:
        section_d(results, args.max_scale)
    (RESULTS / "bench_backend.json").write_text(json.dumps(results, indent=2, default=float))
    say(f"\nresults: {RESULTS / 'bench_backend.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
