"""The scan-matching fallback (dense ICP) per scan: the current method against the baseline,
in the same run, on the real logs.

Methods:
* ``open3d`` (baseline) — :func:`mapreview.frontend.icp.register` as it was: Open3D's
  ``registration_icp`` (point-to-plane on the planar cloud) and
  ``get_information_matrix_from_point_clouds`` on the scans' Open3D clouds;
* ``compiled`` — :func:`mapreview.frontend.icp.register` now: the same iteration compiled
  (``mapreview.frontend.kernels.icp_point_to_line``), its information matrix in closed form.

Both run the whole front-end (``run_frontend``, default configuration) on each log; the per-scan
cost is the CPU time of every ``icp.make_cloud`` and ``icp.register`` call divided by the scans
ICP registered, and ``register`` alone per call is printed too. The process is pinned to one core (``--core``)
and times are CPU time (``time.process_time()``), best of ``--repeat``.

Accuracy: ATE (SE(2)-aligned position RMSE, ``mapreview.geometry.trajectory_errors``) against
the motion-capture truth of the datmo logs; on logs without truth, the largest position and
yaw difference between the two methods' trajectories.

Cold start: a fresh process's import and first call of the compiled kernel, with numba's cache
in place (the normal case) and with an empty cache (the one-off compile).

Target (issue 15): ≤ 1.5 ms per scan on the 1079-beam MultiEcho log, at least the baseline's
accuracy. Run: ``.venv/bin/python -m bench.bench_icp [--repeat 3] [--core 0]``. Writes
``bench/results/bench_icp.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mapreview import geometry as geo
from mapreview.config import LogsConfig
from mapreview.frontend import icp, run_frontend
from mapreview.frontend.matching import MatchResult
from mapreview.logs import open_flight

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))  # as tests/conftest.py
TARGET_MS = 1.5


def register_open3d(target, source, *, prior, max_distance_m, iterations, sigma_m, point_to_line=True,
                    min_points=20, effective_points=0) -> MatchResult:
    """The baseline: ``icp.register`` before the compiled kernel (Open3D end to end)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    fail = MatchResult(np.asarray(prior, float).copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < min_points or len(source) < min_points:
        return fail
    init = icp._se2_to_mat(prior)
    est = reg.TransformationEstimationPointToPlane() if point_to_line else reg.TransformationEstimationPointToPoint()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations)
    res = reg.registration_icp(source.cloud, target.cloud, max_distance_m, init, est, crit)
    corr = np.asarray(res.correspondence_set)
    if len(corr) < min_points or not np.isfinite(res.inlier_rmse):
        return fail
    t = np.asarray(res.transformation)
    pose = np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])])
    info6 = np.asarray(reg.get_information_matrix_from_point_clouds(source.cloud, target.cloud, max_distance_m, t))
    sel = [3, 4, 2]
    info = info6[np.ix_(sel, sel)]
    scale = max(sigma_m, float(res.inlier_rmse)) ** 2
    cov = np.linalg.inv(info + np.eye(3) * scale) * scale
    if effective_points > 0:
        cov = cov * max(1.0, len(corr) / effective_points)
    return MatchResult(pose, 0.5 * (cov + cov.T), corr.astype(int), int(len(corr)), float(res.inlier_rmse), True)


def _run(flight, method: str, repeat: int) -> dict:
    """The front-end with ``icp.register`` of ``method``: CPU time of its ICP stage (every
    ``make_cloud`` and ``register`` call; best of ``repeat``) and the result."""
    reg_now, cloud_now = icp.register, icp.make_cloud
    fn = register_open3d if method == "open3d" else reg_now
    calls: list[tuple] = []
    clouds = [0.0, 0.0]  # CPU, wall

    def timed(*a, **kw):
        c0, w0 = time.process_time(), time.perf_counter()
        r = fn(*a, **kw)
        calls.append((time.process_time() - c0, a, kw, r, time.perf_counter() - w0))
        return r

    def timed_cloud(*a, **kw):
        c0, w0 = time.process_time(), time.perf_counter()
        r = cloud_now(*a, **kw)
        clouds[0] += time.process_time() - c0
        clouds[1] += time.perf_counter() - w0
        return r

    best = None
    icp.register, icp.make_cloud = timed, timed_cloud
    try:
        for _ in range(repeat):
            calls.clear()
            clouds[0] = clouds[1] = 0.0
            c0 = time.process_time()
            fe = run_frontend(flight)
            cpu = time.process_time() - c0
            reg_s = float(sum(c[0] for c in calls))
            row = dict(
                fe=fe,
                total_cpu_s=cpu,
                icp_cpu_s=reg_s + clouds[0],
                icp_wall_s=float(sum(c[4] for c in calls)) + clouds[1],
                icp_scans=int(np.sum(fe.matcher == "icp")),
                register_calls=len(calls),
                register_s=reg_s,
                pairs=[(c[1], c[2], c[3]) for c in calls],
            )
            if best is None or row["icp_cpu_s"] < best["icp_cpu_s"]:
                best = row
    finally:
        icp.register, icp.make_cloud = reg_now, cloud_now
    return best


def _cold_start() -> dict:
    """Seconds of a fresh process's import + first kernel call, numba cache warm and empty."""
    code = (
        "import time; t0 = time.perf_counter(); import numpy as np; "
        "from mapreview.frontend.kernels import icp_point_to_line; "
        "a = np.random.default_rng(0).random((200, 2)); n = np.tile([1.0, 0.0], (200, 1)); "
        "icp_point_to_line(a, a, n, np.zeros(3), 0.3, 5, 1e-7, 1e-7, 1e-9); "
        "print(time.perf_counter() - t0)"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = {}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)  # fill the cache
    out["warm_cache_s"] = float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                               capture_output=True, text=True).stdout)
    with tempfile.TemporaryDirectory() as d:
        out["empty_cache_s"] = float(subprocess.run([sys.executable, "-c", code], env=dict(env, NUMBA_CACHE_DIR=d),
                                                    check=True, capture_output=True, text=True).stdout)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--core", type=int, default=0, help="the one CPU core to run on (-1: no pinning)")
    args = ap.parse_args()
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    RESULTS.mkdir(parents=True, exist_ok=True)
    import open3d  # noqa: F401  (import once, outside the timings)

    from mapreview.frontend.kernels import icp_point_to_line

    a = np.random.default_rng(0).random((50, 2))
    icp_point_to_line(a, a, np.tile([1.0, 0.0], (50, 1)), np.zeros(3), 0.3, 2, 1e-7, 1e-7, 1e-9)  # load once

    datmo = LogsConfig(laser_in_body=[-0.12, 0.0, 0.0, 0.0])  # the data's README
    logs = [
        ("datmo_parallel.bag", datmo),
        ("datmo_intersection.bag", datmo),
        ("cartographer_backpack_2d_tiny.bag", None),
        ("scan_tools_demo.bag", None),
    ]
    rows = []
    for name, lc in logs:
        path = REAL / name
        if not path.exists():
            print(f"{name}: absent from {REAL}, skipped")
            continue
        flight = open_flight(path, lc) if lc is not None else open_flight(path)
        runs = {m: _run(flight, m, args.repeat) for m in ("open3d", "compiled")}
        row = dict(log=name, n_beams=int(flight.scan.geometry.n_beams), scans=len(flight.scan))
        for m, r in runs.items():
            fe = r["fe"]
            row[m] = dict(
                icp_scans=r["icp_scans"],
                ms_per_scan=1e3 * r["icp_cpu_s"] / max(r["icp_scans"], 1),
                wall_ms_per_scan=1e3 * r["icp_wall_s"] / max(r["icp_scans"], 1),
                register_ms=1e3 * r["register_s"] / max(r["register_calls"], 1),
                frontend_cpu_s=r["total_cpu_s"],
            )
            if flight.truth is not None:
                ref = geo.interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, fe.stamp_ns)
                err = geo.trajectory_errors(fe.poses, ref)
                row[m].update(ate_m=err["ate_rmse_m"], yaw_rmse_deg=err["yaw_rmse_deg"])
        pa, pb = runs["open3d"]["fe"].poses, runs["compiled"]["fe"].poses
        row["max_position_diff_m"] = float(np.max(np.linalg.norm(pa[:, :2] - pb[:, :2], axis=1)))
        row["max_yaw_diff_rad"] = float(np.max(np.abs(geo.wrap_angle(pa[:, 2] - pb[:, 2]))))
        # the same registrations (the baseline's inputs) through both: the pose difference
        d = [np.abs(register_open3d(*a, **kw).rel_pose - icp.register(*a, **kw).rel_pose).max()
             for a, kw, _ in runs["open3d"]["pairs"]]
        row["same_input_max_pose_diff"] = float(max(d)) if d else 0.0
        rows.append(row)
    cold = _cold_start()

    print(f"ICP fallback per scan, CPU time on one core (core {args.core}), best of {args.repeat}")
    print("| log | beams | ICP scans | open3d ms/scan | compiled ms/scan | speed-up | wall ms/scan open3d → compiled "
          "| register ms open3d → compiled | ATE m open3d → compiled | max pose diff m / rad | same-input diff |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- | --- | --- | --- | ---: |")
    for r in rows:
        o, c = r["open3d"], r["compiled"]
        ate = f"{o['ate_m']:.4f} → {c['ate_m']:.4f}" if "ate_m" in o else "no truth"
        print(f"| {r['log']} | {r['n_beams']} | {c['icp_scans']} | {o['ms_per_scan']:.2f} | {c['ms_per_scan']:.2f} | "
              f"{o['ms_per_scan'] / c['ms_per_scan']:.1f}x | {o['wall_ms_per_scan']:.2f} → {c['wall_ms_per_scan']:.2f} | "
              f"{o['register_ms']:.2f} → {c['register_ms']:.2f} | {ate} | "
              f"{r['max_position_diff_m']:.1e} / {r['max_yaw_diff_rad']:.1e} | {r['same_input_max_pose_diff']:.1e} |")
    print(f"cold start of the kernel (fresh process, import + first call): {cold['warm_cache_s']:.2f} s with numba's "
          f"cache, {cold['empty_cache_s']:.2f} s compiling from an empty cache")
    wide = [r for r in rows if r["n_beams"] >= 1000]
    if wide:
        worst = max(r["compiled"]["ms_per_scan"] for r in wide)
        acc = all(r["compiled"].get("ate_m", 0) <= r["open3d"].get("ate_m", 0) + 1e-6 for r in rows)
        print(f"target ≤ {TARGET_MS} ms per scan on ≥1000-beam logs: {worst:.2f} ms "
              f"({'met' if worst <= TARGET_MS else 'NOT met'}); accuracy at least the baseline's: {'yes' if acc else 'NO'}")
    (RESULTS / "bench_icp.json").write_text(json.dumps(dict(rows=rows, cold_start=cold), indent=1))


if __name__ == "__main__":
    main()
