"""Front-end accuracy and speed against three baselines run in the same script.

Logs: simulated forest flights (``mapreview.sim.simulate``, 1081 beams at 10 Hz, IMU 50 Hz,
ground truth) and the real log with motion-capture ground truth (datmo_parallel.bag).

Methods:
* ``frontend``           — the front-end as configured by default;
* ``frontend-no-imu-yaw``— the same without the IMU heading prior (``use_imu_heading=False``);
* ``icp-scan-to-scan``   — Open3D point-to-line ICP between consecutive scans (all points,
                           0.5 m correspondence distance), no IMU, no trees
                           (the front-end's dense path forced on every scan, reference = previous
                           scan, constant-velocity prior);
* ``imu-dead-reckoning`` — the IMU alone: heading from its orientation, specific force rotated
                           and gravity removed, integrated twice from the true initial velocity.

Errors (``mapreview.geometry.trajectory_errors``, keyframe stamps): ATE = SE(2)-aligned
position RMSE; RPE = mean translation error over 10 m of path as % of 10 m; final drift as % of
the distance travelled.

Throughput: log duration / processing time of ``run_frontend``, best of ``--repeat``. The
process is pinned to ONE core (``--core``, default 0; ``os.sched_setaffinity``) and the
primary figure is the ratio on CPU time (``time.process_time()``: the machine is shared, so
wall time also counts time spent waiting for the core); the wall-clock ratio is printed beside
it. Target (issue 4): at least 500x on CPU time on a 1081-beam, 10 Hz log.

Run: ``.venv/bin/python -m bench.bench_frontend [--seeds 0 1] [--duration 120] [--repeat 3]
[--core 0] [--no-stress] [--speed-only]`` (stress flights: 2.5 m/s, and a sparse forest of
80 stems/ha; ``--speed-only``: the front-end's throughput on the logs, no baselines).
Writes ``bench/results/bench_frontend.json``.

Cold start: the inner loops are compiled with numba (``mapreview.frontend.kernels``,
``cache=True``). A fresh process runs the front-end on the sample log twice; the first run's
extra time over the second is the cost of loading the compiled code from numba's cache, and,
with an empty cache (``NUMBA_CACHE_DIR`` a new directory), of compiling it once; the peak RSS before and after shows
the memory numba and LLVM take.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from mapreview import geometry as geo
from mapreview.config import FrontendConfig, LogsConfig, SimConfig
from mapreview.frontend import run_frontend
from mapreview.frontend.kalman import GRAVITY_ENU
from mapreview.frontend.odometry import prepare_imu
from mapreview.logs import open_flight
from mapreview.types import Flight

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")  # as tests/conftest.py


def imu_dead_reckoning(flight: Flight, query_ns: np.ndarray) -> np.ndarray:
    """Poses ``(N, 3)`` at ``query_ns`` from the IMU alone (the truth gives only the start)."""
    imu = prepare_imu(flight.imu, flight.T_body_imu)
    t = (imu.stamp_ns - imu.stamp_ns[0]) * 1e-9
    truth0 = geo.interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, imu.stamp_ns[:2])
    yaw = imu.heading_rad - imu.heading_rad[0] + truth0[0, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((len(t), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    a = np.einsum("nij,njk,nk->ni", rz, imu.R_level_body, imu.specific_force_b) + GRAVITY_ENU
    tt = (flight.truth.stamp_ns - imu.stamp_ns[0]) * 1e-9
    v0 = np.array(
        [np.interp(t[0], tt, np.gradient(flight.truth.position_m[:, i], tt)) for i in range(2)]
    )
    dt = np.diff(t, prepend=t[0])
    v = v0 + np.cumsum(a[:, :2] * dt[:, None], axis=0)
    p = truth0[0, :2] + np.cumsum(v * dt[:, None], axis=0)
    poses = np.column_stack([p, yaw])
    return geo.interpolate_poses(imu.stamp_ns, poses, query_ns)


def tree_errors(fe, ref: np.ndarray, flight: Flight) -> dict:
    """Feature quality against the simulator's true trees: every feature of every keyframe is
    put in the world with the TRUE pose and compared with the nearest true stem."""
    if flight.truth_trees is None or not len(flight.truth_trees):
        return {}
    trees, radii = flight.truth_trees.xy_m, flight.truth_trees.radius_m
    d_all, r_all = [], []
    for k, f in enumerate(fe.features):
        if not len(f):
            continue
        w = geo.transform_points(ref[k], f.xy_m)
        d = np.linalg.norm(w[:, None] - trees[None], axis=-1)
        j = d.argmin(1)
        d_all.append(d[np.arange(len(w)), j])
        r_all.append(f.radius_m - radii[j])
    d, r = np.concatenate(d_all), np.concatenate(r_all)
    true = d < 0.3
    return dict(
        features_per_scan=float(np.mean([len(f) for f in fe.features])),
        tree_false_share=float(1 - true.mean()),
        tree_centre_err_median_m=float(np.median(d[true])),
        tree_centre_err_p95_m=float(np.percentile(d[true], 95)),
        tree_radius_err_median_m=float(np.median(np.abs(r[true]))),
    )


def methods(flight: Flight) -> dict:
    icp_only = FrontendConfig(
        min_trees_for_features=10**6,
        icp_keyframe_m=0.0,
        icp_keyframe_deg=0.0,
        use_imu_heading=False,
        icp_max_distance_m=0.5,
        icp_voxel_m=0.0,
    )
    return {
        "frontend": lambda: run_frontend(flight, FrontendConfig()),
        "frontend-no-imu-yaw": lambda: run_frontend(flight, FrontendConfig(use_imu_heading=False)),
        "icp-scan-to-scan": lambda: run_frontend(dataclasses.replace(flight, imu=None), icp_only),
        "imu-dead-reckoning": None,
    }


def evaluate(name: str, flight: Flight, repeat: int, speed_only: bool = False) -> list[dict]:
    rows = []
    for method, fn in methods(flight).items():
        if speed_only and method != "frontend":
            continue
        if fn is None:
            if flight.imu is None:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            stamps = flight.scan.stamp_ns
            poses = imu_dead_reckoning(flight, stamps)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            matchers = {}
        else:
            wall = cpu = np.inf
            for _ in range(repeat if method == "frontend" else 1):
                t0, c0 = time.perf_counter(), time.process_time()
                fe = fn()
                wall = min(wall, time.perf_counter() - t0)
                cpu = min(cpu, time.process_time() - c0)
            stamps, poses = fe.stamp_ns, fe.poses
            matchers = {m: int(np.sum(fe.matcher == m)) for m in sorted(set(fe.matcher))}
        ref = geo.interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, stamps)
        err = geo.trajectory_errors(poses, ref)
        tree_err = tree_errors(fe, ref, flight) if fn is not None and method == "frontend" else {}
        rows.append(
            dict(
                log=name,
                method=method,
                ate_m=err["ate_rmse_m"],
                rpe_pct=100 * err["rpe_per_10m"],
                drift_pct=100 * err["final_drift_m"] / err["path_length_m"],
                yaw_deg=err["yaw_rmse_deg"],
                path_m=err["path_length_m"],
                duration_s=flight.duration_s,
                n_beams=int(flight.scan.geometry.n_beams),
                scan_rate_hz=float((len(flight.scan) - 1) / max(flight.duration_s, 1e-9)),
                realtime_x=flight.duration_s / wall,
                realtime_cpu_x=flight.duration_s / cpu,
                matchers=matchers,
                **tree_err,
            )
        )
    return rows


_COLD = """
import resource, sys, time
rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
t0 = time.perf_counter()
from mapreview.frontend import run_frontend
from mapreview.logs import open_flight
fl = open_flight(sys.argv[1])
t1 = time.perf_counter()
m1 = rss()
run_frontend(fl)
t2 = time.perf_counter()
run_frontend(fl)
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, m1, rss())
"""


def cold_start(log: Path) -> dict:
    """Seconds of a fresh process: import + open, the first and the second front-end run, with
    numba's cache in place and with an empty one."""
    import subprocess
    import sys
    import tempfile

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = {}
    subprocess.run([sys.executable, "-c", _COLD, str(log)], env=env, check=True, capture_output=True)  # fill the cache
    for name, extra in (("cache", {}), ("empty_cache", None)):
        with tempfile.TemporaryDirectory() as d:
            e = env if extra is not None else dict(env, NUMBA_CACHE_DIR=d)
            run = subprocess.run([sys.executable, "-c", _COLD, str(log)], env=e, check=True, capture_output=True, text=True)
        imp, first, second, m0, m1 = (float(v) for v in run.stdout.split()[-5:])
        out[name] = dict(import_open_s=imp, first_run_s=first, second_run_s=second, extra_s=first - second,
                         peak_rss_before_mb=m0, peak_rss_after_mb=m1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-stress", action="store_true", help="skip the fast and the sparse flights")
    ap.add_argument("--core", type=int, default=0, help="the one CPU core to run on (-1: no pinning)")
    ap.add_argument("--speed-only", action="store_true", help="only the front-end's throughput")
    args = ap.parse_args()
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    RESULTS.mkdir(parents=True, exist_ok=True)
    import open3d  # noqa: F401  (import once, outside the timings)

    from mapreview.sim.simulate import simulate

    logs: list[tuple[str, Flight]] = []
    variants = [
        (f"sim forest seed {seed}", SimConfig(seed=seed, duration_s=args.duration))
        for seed in args.seeds
    ]
    if not args.no_stress:
        # harder flights: 2.5 m/s, and a sparse forest (80 stems/ha, ~5 trees in view)
        variants += [
            ("sim forest fast 2.5 m/s", SimConfig(seed=3, duration_s=90.0, speed_mps=2.5)),
            ("sim sparse 80/ha", SimConfig(seed=3, duration_s=90.0, tree_density_per_ha=80.0)),
        ]
    for name, sc in variants:
        path = (
            RESULTS
            / f"frontend_{sc.seed}_{int(sc.duration_s)}s_{sc.speed_mps}mps_{int(sc.tree_density_per_ha)}ha.mcap"
        )
        if not path.exists():
            simulate(sc, path)
        logs.append((name, open_flight(path)))
    sample = ROOT / "sample_logs" / "forest_loop.mcap"
    if sample.exists():
        logs.append(("sample forest_loop.mcap", open_flight(sample)))
    datmo = REAL / "datmo_parallel.bag"
    if datmo.exists():
        # the laser sits 0.12 m behind the tracked ego point (the data's README)
        logs.append(
            (
                "datmo_parallel (real)",
                open_flight(datmo, LogsConfig(laser_in_body=[-0.12, 0.0, 0.0, 0.0])),
            )
        )
    rows = []
    for name, flight in logs:
        rows += evaluate(name, flight, args.repeat, args.speed_only)
    core = f"core {args.core}" if args.core >= 0 else "unpinned"
    print(f"throughput = log duration / processing time, best of {args.repeat}, one process on {core}")
    print(
        "| log | method | ATE m | RPE % per 10 m | final drift % | yaw RMSE ° | × real time, CPU time (one core) | × real time, wall | steps by matcher |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        speed = (
            "— | —"
            if r["method"] == "imu-dead-reckoning"
            else f"{r['realtime_cpu_x']:.0f} | {r['realtime_x']:.0f}"
        )
        m = ", ".join(f"{k} {v}" for k, v in r["matchers"].items())
        print(
            f"| {r['log']} | {r['method']} | {r['ate_m']:.3f} | {r['rpe_pct']:.2f} | {r['drift_pct']:.2f} | "
            f"{r['yaw_deg']:.2f} | {speed} | {m} |"
        )
    print()
    for r in rows:
        if "tree_centre_err_median_m" in r:
            print(
                f"{r['log']}: {r['features_per_scan']:.1f} trees per scan, {100 * r['tree_false_share']:.1f} % not on a "
                f"true stem; centre error median {100 * r['tree_centre_err_median_m']:.1f} cm, 95th percentile "
                f"{100 * r['tree_centre_err_p95_m']:.1f} cm; radius error median {100 * r['tree_radius_err_median_m']:.1f} cm"
            )
    # the target is stated for 1081-beam, 10 Hz logs
    fe_rows = [
        r
        for r in rows
        if r["method"] == "frontend" and r["n_beams"] >= 1081 and 9.0 <= r["scan_rate_hz"] <= 11.0
    ]
    if fe_rows:
        worst = min(fe_rows, key=lambda r: r["realtime_cpu_x"])
        print(
            f"front-end throughput on 1081-beam 10 Hz logs, CPU time on one core: "
            f"{worst['realtime_cpu_x']:.0f}x to {max(r['realtime_cpu_x'] for r in fe_rows):.0f}x real time "
            f"(target 500x: {'met' if worst['realtime_cpu_x'] >= 500 else 'NOT met'}; slowest: {worst['log']})"
        )
    for name, _ in logs if not args.speed_only else []:
        sub = {r["method"]: r for r in rows if r["log"] == name}
        fe = sub["frontend"]
        ratios = {k: v["ate_m"] / fe["ate_m"] for k, v in sub.items() if k != "frontend"}
        print(
            f"{name}: baseline ATE / front-end ATE: "
            + ", ".join(f"{k} {v:.1f}x" for k, v in ratios.items())
        )
    cold = cold_start(sample) if sample.exists() else {}
    for name, c in cold.items():
        print(
            f"cold start ({'numba cache in place' if name == 'cache' else 'empty numba cache: compiling'}): "
            f"import + open {c['import_open_s']:.2f} s, first front-end run {c['first_run_s']:.2f} s, "
            f"second {c['second_run_s']:.2f} s: {c['extra_s']:.2f} s once per process; peak RSS "
            f"{c['peak_rss_before_mb']:.0f} MB before the front-end, {c['peak_rss_after_mb']:.0f} MB after"
        )
    (RESULTS / "bench_frontend.json").write_text(json.dumps(dict(rows=rows, cold_start=cold), indent=1))


if __name__ == "__main__":
    main()
