"""The classic 2D laser datasets (CARMEN logs): front-end and global GraphSLAM against the
logs' reference poses, beside plain Open3D ICP odometry computed in the same run.

Logs: ``intel``, ``aces`` and ``freiburg-101`` ``-corrected.log.gz`` (``shared/data/real/carmen``;
180 or 360 beams, one scan every 2–3.4 s, about 1 m and 10–35° apart). The reference is the
corrected robot pose of the laser lines (``Flight.truth``); the logs' odometry is that same
reference and is used by nothing here.

Methods:
* ``icp-scan-to-scan`` — Open3D point-to-line ICP between consecutive scans from the
  constant-velocity prediction, 0.5 m correspondence distance, no search, no local map, no trees
  (the front-end's dense path forced on every scan with ``icp_search=off``);
* ``frontend`` — the front-end as configured by default (on these logs: ICP from several initial
  guesses against a submap of the last scans, scored where the scan sees the submap, with
  point-to-line covariances, see ``mapreview.frontend.submap.register_submap``);
* ``global`` — the global GraphSLAM solution of ``mapreview.pipeline.run`` on that front-end
  (scan-verified loops in ``backend.scan_loop_rounds`` rounds, classified by
  ``backend.scan_loop_robust``), after the never-worse rule (``fallback`` says when it took over);
* ``global-raw`` — the same graph solved again without the never-worse rule;
* ``global-dcs`` — the same graph under ``backend.robust`` (DCS, the forest logs' classifier).

Errors (``mapreview.geometry.trajectory_errors`` at the keyframe stamps): ATE = SE(2)-aligned
position RMSE; RPE = mean translation error over 10 m of path, % of 10 m (the drift); yaw RMSE.
Goals: global ATE ≤ front-end ATE on every log; global drift ≤ 1 % of distance.

Run: ``.venv/bin/python -m bench.bench_carmen [--logs intel aces freiburg-101]``; writes
``bench/results/bench_carmen.json`` (``bench_carmen-<logs>.json`` for a subset).
"""

from __future__ import annotations

import os

# one OpenMP thread: Open3D's ICP sums its correspondences in parallel, so that its result (and
# the front-end, which chains 300-900 of them) is not bit-for-bit repeatable between runs with
# several threads; the figures here are of one thread (set OMP_NUM_THREADS to override)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from mapreview import geometry as geo  # noqa: E402
from mapreview.backend.solver import GlobalSolver  # noqa: E402
from mapreview.config import Config, FrontendConfig  # noqa: E402
from mapreview.frontend import run_frontend  # noqa: E402
from mapreview.logs import open_flight  # noqa: E402
from mapreview.maps.metrics import truth_at  # noqa: E402
from mapreview.pipeline import run, solver_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
LOGS = ["intel", "aces", "freiburg-101"]


def plain_icp_config() -> FrontendConfig:
    return FrontendConfig(min_trees_for_features=10**6, icp_keyframe_m=0.0, icp_keyframe_deg=0.0,
                          icp_max_distance_m=0.5, icp_voxel_m=0.0, icp_search="off", wheel_odometry="off")


def errors(flight, stamp_ns: np.ndarray, poses: np.ndarray) -> dict:
    ref = truth_at(flight, stamp_ns)
    e = geo.trajectory_errors(poses, ref)
    return {"ate_m": e["ate_rmse_m"], "rpe_pct": 100 * e["rpe_per_10m"], "yaw_rmse_deg": e["yaw_rmse_deg"],
            "path_m": e["path_length_m"]}


def bench_log(name: str) -> dict:
    path = REAL / "carmen" / f"{name}-corrected.log.gz"
    flight = open_flight(path)
    out = {"log": path.name, "scans": len(flight.scan), "duration_s": flight.duration_s}
    t0 = time.perf_counter()
    icp = run_frontend(dataclasses.replace(flight, odometry=None), plain_icp_config())
    out["icp-scan-to-scan"] = errors(flight, icp.stamp_ns, icp.poses) | {"time_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    res = run([path], Config(), use_cache=False)
    total = time.perf_counter() - t0
    fe = res.frontend
    out["frontend"] = errors(flight, fe.stamp_ns, fe.poses) | {
        "time_s": res.timings_s.get("frontend", float("nan")),
        "matchers": {m: int(np.sum(fe.matcher == m)) for m in np.unique(fe.matcher)},
    }
    out["global"] = errors(flight, res.graph.stamp_ns, res.solutions["global"].poses) | {
        "time_s": total, "loops": len(res.graph.loops),
        "loops_kept": int(np.sum(res.solutions["global"].loop_weight > 0.5)) if len(res.graph.loops) else 0,
        "fallback": res.trust.get("fallback"),
    }
    # the raw global solution (before the never-worse rule) and the same graph under the
    # classifier of the forest logs (backend.robust, DCS), in the same run
    cfg = solver_config(res.frontend, res.config)
    for label, bcfg in (("global-raw", cfg), ("global-dcs", replace(cfg, robust=res.config.backend.robust))):
        t0 = time.perf_counter()
        sol = GlobalSolver(res.graph, bcfg).solve()
        out[label] = errors(flight, res.graph.stamp_ns, sol.poses) | {
            "time_s": time.perf_counter() - t0, "loops": len(res.graph.loops),
            "loops_kept": int(np.sum(sol.loop_weight > 0.5)) if len(res.graph.loops) else 0,
            "robust": bcfg.robust,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", nargs="+", default=LOGS, choices=LOGS)
    args = ap.parse_args()
    rows = [bench_log(n) for n in args.logs]
    print(f"{'log':<32} {'method':<18} {'ATE m':>8} {'RPE %/10m':>10} {'yaw °':>7} {'time s':>7}")
    for r in rows:
        for m in ("icp-scan-to-scan", "frontend", "global", "global-raw", "global-dcs"):
            e = r[m]
            print(f"{r['log']:<32} {m:<18} {e['ate_m']:8.3f} {e['rpe_pct']:10.2f} {e['yaw_rmse_deg']:7.2f} {e['time_s']:7.1f}")
        g, f, p = r["global"], r["frontend"], r["icp-scan-to-scan"]
        print(f"  path {g['path_m']:.0f} m; frontend/icp ATE {f['ate_m'] / p['ate_m']:.2f}x; "
              f"global <= frontend: {'met' if g['ate_m'] <= f['ate_m'] + 1e-9 else 'NOT MET'}; "
              f"global drift <= 1 %: {'met' if g['rpe_pct'] <= 1.0 else 'NOT MET'}; matchers {f['matchers']}; "
              f"loops {g['loops']} ({g['loops_kept']} kept; DCS keeps {r['global-dcs']['loops_kept']}); "
              f"never-worse fall-back: {g['fallback']}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "bench_carmen.json" if args.logs == LOGS else f"bench_carmen-{'-'.join(args.logs)}.json"
    (RESULTS / name).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
