"""Window and global solves against GTSAM's own smoother and Levenberg–Marquardt on the same factors.

For each log the pose graph is built as ``process`` builds it (``open_flight``, ``run_frontend``,
``pipeline.loop_graph``), then, in the same run and on one core:

* **window**: ours is :func:`mapreview.backend.solver.solve_window` (the replay, its factor
  building, the estimates taken as poses leave the window, the residuals). The baseline is
  GTSAM's own fixed-lag smoother (the same class and parameters ``solve_window`` uses:
  ``IncrementalFixedLagSmoother`` or ``BatchFixedLagSmoother``) handed exactly the factor
  graphs, initial values and timestamps of our updates (recorded in a first run), update after
  update, and its final estimate.
* **global**: ours is a cold ``GlobalSolver(graph, pipeline.solver_config(...)).solve()`` (the
  robust loop classification, the landmark gating and its re-solves, the residuals). The
  baseline is one ``gtsam.LevenbergMarquardtOptimizer`` with the same parameters on the final
  graph of our solve (``GlobalSolver._last_graph``) from the same initial values. Ours runs
  several LMs by design (the nothing-to-reject check, the solve, the gating re-solves), so
  the time ours spends inside GTSAM's optimizers is reported too: ``ours - in GTSAM`` is our
  own Python overhead.

Each is timed best of ``--repeat`` runs (CPU time of the process); then ours is run once under
cProfile and its top 20 by cumulative time printed. The poses of ours and of the baseline are
compared (window: identical updates, so equal; global: the baseline optimizes our final graph
from the front-end start, so it lands at the same optimum within the LM tolerance).

Logs: ``sample_logs/forest_loop.mcap`` (120 s), a 300 s sparse-forest flight simulated into a
temporary folder (``mapreview.sim``, 150 stems/ha, seed 3, as ``bench_pipeline``), and
``$MAPREVIEW_REAL_DATA/datmo_parallel.bag`` (skipped when absent). Writes
``bench/results/solve.json``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_solve [--only forest sim300 datmo] [--graphs DIR]

``--graphs DIR`` keeps the built graphs in DIR (pickles) and reuses them in later runs.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import pstats  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gtsam  # noqa: E402
import numpy as np  # noqa: E402

from mapreview import pipeline  # noqa: E402
from mapreview.backend import solver as solver_mod  # noqa: E402
from mapreview.config import BackendConfig, Config, SimConfig  # noqa: E402
from mapreview.frontend import run_frontend  # noqa: E402
from mapreview.logs import open_flight  # noqa: E402
from mapreview.types import PoseGraph  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
if not REAL.is_dir():
    REAL = Path("/work/shared/data/real")
GOAL = 1.10  # ours / GTSAM's


def say(text: str = "") -> None:
    print(text, flush=True)


# --------------------------------------------------------------------------------------------
# inputs


def build_graph(log: Path) -> tuple[PoseGraph, BackendConfig, BackendConfig]:
    """The pose graph of ``log`` as ``process`` builds it, the window's and the global
    solver's back-end settings."""
    config = Config().checked()
    flight = open_flight([log], config.logs)
    frontend = run_frontend(flight, config.frontend)
    graph = pipeline.loop_graph(flight, frontend, config)
    return graph, config.backend, pipeline.solver_config(frontend, config)


def graph_of(name: str, log: Callable[[], Path], keep: Path | None) -> tuple[PoseGraph, BackendConfig, BackendConfig]:
    if keep is not None and (keep / f"{name}.pkl").is_file():
        with (keep / f"{name}.pkl").open("rb") as fh:
            out: tuple[PoseGraph, BackendConfig, BackendConfig] = pickle.load(fh)
        return out
    out = build_graph(log())
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        with (keep / f"{name}.pkl").open("wb") as fh:
            pickle.dump(out, fh)
    return out


# --------------------------------------------------------------------------------------------
# timing and profiles


def best_cpu(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """The smallest CPU time of ``repeat`` calls of ``fn`` and the last call's value."""
    best, value = float("inf"), None
    for _ in range(repeat):
        t0 = time.process_time()
        value = fn()
        best = min(best, time.process_time() - t0)
    return best, value


def profile(fn: Callable[[], Any], top: int = 20) -> tuple[str, float]:
    """cProfile of one call (CPU time): the top ``top`` lines by cumulative time, and the
    seconds spent inside GTSAM's optimizers and smoothers (their ``optimize`` and ``update``
    calls)."""
    prof = cProfile.Profile(time.process_time)  # CPU time: the machine may be busy
    prof.enable()
    fn()
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf)
    stats.sort_stats("cumulative").print_stats(top)
    in_gtsam = 0.0
    for (file, _line, func), (_cc, _nc, tt, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        if file == "~" and func in ("<built-in method gtsam.gtsam.optimize>", "<built-in method gtsam.gtsam.update>"):
            in_gtsam += tt
    text = buf.getvalue()
    lines = text.splitlines()
    start = next((n for n, s in enumerate(lines) if s.strip().startswith("ncalls")), 0)
    return "\n".join(lines[start:]), in_gtsam


# --------------------------------------------------------------------------------------------
# window


class Recorder:
    """A fixed-lag smoother that records every update (copies of its factors, values and
    timestamps) and passes it on."""

    def __init__(self, smoother: Any) -> None:
        self.smoother = smoother
        self.updates: list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float]]] = []

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: Any) -> Any:
        f = gtsam.NonlinearFactorGraph()
        f.push_back(factors)
        self.updates.append((f, gtsam.Values(values), dict(stamps)))
        return self.smoother.update(factors, values, stamps)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.smoother, name)


def record_window(graph: PoseGraph, config: BackendConfig) -> list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float]]]:
    """The updates ``solve_window`` hands its smoother."""
    make = solver_mod._window_smoother
    recorders: list[Recorder] = []

    def recording(cfg: BackendConfig) -> Any:
        recorders.append(Recorder(make(cfg)))
        return recorders[-1]

    solver_mod._window_smoother = recording  # type: ignore[assignment]
    try:
        solver_mod.solve_window(graph, config)
    finally:
        solver_mod._window_smoother = make  # type: ignore[assignment]
    return recorders[0].updates


def gtsam_window(updates: list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float]]], config: BackendConfig) -> gtsam.Values:
    """GTSAM's fixed-lag smoother fed ``updates`` one after the other; its final estimate."""
    smoother = solver_mod._window_smoother(config)
    for f, v, stamps in updates:
        smoother.update(f, v, stamps)
    return smoother.calculateEstimate()


def bench_window(graph: PoseGraph, config: BackendConfig, repeat: int) -> dict[str, Any]:
    updates = record_window(graph, config)
    ours_s, sol = best_cpu(lambda: solver_mod.solve_window(graph, config), repeat)
    base_s, est = best_cpu(lambda: gtsam_window(updates, config), repeat)
    prof, in_gtsam = profile(lambda: solver_mod.solve_window(graph, config))
    # the poses still in the smoother at the end: ours took exactly these estimates
    keys = [k for k in range(graph.n_poses) if est.exists(gtsam.symbol("x", k))]
    last = np.array([[est.atPose2(gtsam.symbol("x", k)).x(), est.atPose2(gtsam.symbol("x", k)).y()] for k in keys])
    diff = float(np.abs(last - sol.poses[keys, :2]).max()) if keys else 0.0
    return {
        "ours_s": ours_s,
        "gtsam_s": base_s,
        "ratio": ours_s / base_s,
        "updates": len(updates),
        "ours_in_gtsam_s_profiled": in_gtsam,
        "max_pose_diff_m": diff,
        "profile": prof,
    }


# --------------------------------------------------------------------------------------------
# global


def record_global(graph: PoseGraph, config: BackendConfig) -> list[tuple[str, Any, gtsam.Values, Any, float]]:
    """The optimizer calls of a cold global solve: (kind, graph, initial values, params,
    GNC's inlier probability), copies of what ``GlobalSolver`` hands GTSAM."""
    calls: list[tuple[str, Any, gtsam.Values, Any, float]] = []
    lm, gnc = solver_mod._optimize_lm, solver_mod._optimize_gnc

    def copy(g: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
        out = gtsam.NonlinearFactorGraph()
        out.push_back(g)
        return out

    def rec_lm(g: Any, initial: Any, cfg: Any, params: Any = None) -> Any:
        calls.append(("lm", copy(g), gtsam.Values(initial), params or solver_mod._lm_params(cfg), 0.0))
        return lm(g, initial, cfg, params)

    def rec_gnc(g: Any, initial: Any, params: Any, p: float) -> Any:
        calls.append(("gnc", copy(g), gtsam.Values(initial), params, p))
        return gnc(g, initial, params, p)

    solver_mod._optimize_lm, solver_mod._optimize_gnc = rec_lm, rec_gnc  # type: ignore[assignment]
    try:
        solver_mod.GlobalSolver(graph, config).solve()
    finally:
        solver_mod._optimize_lm, solver_mod._optimize_gnc = lm, gnc  # type: ignore[assignment]
    return calls


def replay_global(calls: list[tuple[str, Any, gtsam.Values, Any, float]]) -> gtsam.Values:
    """Every recorded optimizer call in plain GTSAM, one after the other; the last result."""
    out = gtsam.Values()
    for kind, g, initial, params, p in calls:
        if kind == "lm":
            out = gtsam.LevenbergMarquardtOptimizer(g, initial, params).optimize()
        else:
            opt = gtsam.GncLMOptimizer(g, initial, params)
            opt.setInlierCostThresholdsAtProbability(p)
            out = opt.optimize()
    return out


def bench_global(graph: PoseGraph, config: BackendConfig, repeat: int) -> dict[str, Any]:
    solvers: list[solver_mod.GlobalSolver] = []

    def ours() -> Any:
        solvers.append(solver_mod.GlobalSolver(graph, config))
        return solvers[-1].solve()

    ours_s, sol = best_cpu(ours, repeat)
    s = solvers[-1]
    final_graph = s._last_graph
    # the front-end start on the variables of the final graph (the landmarks in the solve)
    initial = s.factors.values(graph.initial, graph.landmark_xy)
    params = solver_mod._lm_params(config)

    def baseline() -> gtsam.Values:
        return gtsam.LevenbergMarquardtOptimizer(final_graph, initial, params).optimize()

    base_s, est = best_cpu(baseline, repeat)
    calls = record_global(graph, config)
    same_s, _ = best_cpu(lambda: replay_global(calls), repeat)
    prof, in_gtsam = profile(ours)
    poses = np.asarray(gtsam.utilities.extractPose2(est), dtype=float).reshape(-1, 3)
    diff = float(np.abs(poses[:, :2] - sol.poses[:, :2]).max())
    return {
        "ours_s": ours_s,
        "gtsam_s": base_s,
        "ratio": ours_s / base_s,
        "gtsam_same_calls_s": same_s,
        "optimizer_calls": [(c[0], int(c[1].size()), int(c[2].size())) for c in calls],
        "ratio_same_calls": ours_s / same_s,
        "ours_in_gtsam_s_profiled": in_gtsam,
        "ours_iterations": int(sol.iterations),
        "loops": len(graph.loops),
        "loops_kept": int(np.sum(sol.loop_weight > 0.5)),
        "max_pose_diff_m": diff,
        "profile": prof,
    }


# --------------------------------------------------------------------------------------------


def simulate_300(workdir: Path) -> Path:
    from mapreview.sim import simulate

    path = workdir / "sparse_300s.mcap"
    simulate(SimConfig(seed=3, duration_s=300.0, tree_density_per_ha=150.0), path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--only", nargs="*", help="logs to run: forest, sim300, datmo")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs of each solve (best taken)")
    ap.add_argument("--graphs", type=Path, help="keep the built graphs here and reuse them")
    ap.add_argument("--no-profile-print", action="store_true", help="do not print the profiles")
    args = ap.parse_args()
    want = args.only or ["forest", "sim300", "datmo"]
    load = f"{os.getloadavg()[0]:.1f}"
    records: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench_solve_") as tmp:
        logs: dict[str, Callable[[], Path]] = {
            "forest": lambda: ROOT / "sample_logs" / "forest_loop.mcap",
            "sim300": lambda: simulate_300(Path(tmp)),
            "datmo": lambda: REAL / "datmo_parallel.bag",
        }
        for name in want:
            if name == "datmo" and not (REAL / "datmo_parallel.bag").is_file():
                say(f"datmo: {REAL / 'datmo_parallel.bag'} absent, skipped")
                continue
            graph, window_cfg, global_cfg = graph_of(name, logs[name], args.graphs)
            say(f"{name}: {graph.n_poses} poses, {len(graph.obs_pose)} tree observations, {len(graph.loops)} loop candidates")
            rec = {
                "poses": graph.n_poses,
                "observations": len(graph.obs_pose),
                "loops": len(graph.loops),
                "window": bench_window(graph, window_cfg, args.repeat),
                "global": bench_global(graph, global_cfg, args.repeat),
            }
            records[name] = rec
            for kind in ("window", "global"):
                r = rec[kind]
                say(
                    f"  {kind}: ours {r['ours_s']:.3f} s, GTSAM {r['gtsam_s']:.3f} s, ours / GTSAM {r['ratio']:.2f} "
                    f"(in GTSAM while profiled {r['ours_in_gtsam_s_profiled']:.3f} s), poses differ ≤ {r['max_pose_diff_m']:.2e} m"
                    + (f"; GTSAM on the same {len(r['optimizer_calls'])} optimizer calls {r['gtsam_same_calls_s']:.3f} s" if kind == "global" else "")
                )
                if not args.no_profile_print:
                    say(f"\n  cProfile of our {kind} solve on {name} (top 20, cumulative):\n{r['profile']}")
    say(
        "\n| log | solve | ours (CPU s) | GTSAM, same calls (CPU s) | ours / same calls "
        f"(goal ≤ {GOAL:.2f}) | in GTSAM while profiled | global: one LM on the final graph (CPU s) | ours / one LM |"
    )
    say("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, rec in records.items():
        for kind in ("window", "global"):
            r = rec[kind]
            same = r.get("gtsam_same_calls_s", r["gtsam_s"])
            ratio = r["ours_s"] / same
            mark = "" if ratio <= GOAL else " **not met**"
            one = f"{r['gtsam_s']:.3f} | {r['ratio']:.2f}" if kind == "global" else "– | –"
            say(
                f"| {name} | {kind} | {r['ours_s']:.3f} | {same:.3f} | {ratio:.2f}{mark} | "
                f"{r['ours_in_gtsam_s_profiled']:.3f} | {one} |"
            )
    say(f"(load {load}–{os.getloadavg()[0]:.1f})")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "solve.json").write_text(json.dumps({"load": load, "logs": records}, indent=2))


if __name__ == "__main__":
    main()
