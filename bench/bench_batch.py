"""A campaign on Dask: 8 simulated flights on 1 and 2 workers against ``process`` alone.

Baseline: :func:`mapreview.pipeline.process` on each flight one after the other in this process
(after one untimed warm-up flight; same outputs as the batch, ``report.html`` included, no
cache). Then :func:`mapreview.batch.run_batch` on a LocalCluster of 1 and of 2 worker processes
(no cache, fresh folders), timed from the call to the summary written, cluster start included.
Prints the speed-up of 2 workers over 1 (goal: near 2x on a 2-core machine) against the
ceiling the machine allows in the same run (the CPU two busy loops obtain together over what one
obtains: other jobs on a shared machine take cores), and the overhead
per flight of the batch on 1 worker over ``process`` alone, and for each run how many flights
ran at once (sum of task times / wall) and how many cores' worth of CPU the tasks obtained
(their CPU time / wall: below the worker count when other jobs hold the cores). Writes bench/results/bench_batch.json.

    .venv/bin/python -m bench.bench_batch [--flights 8] [--duration 25]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from mapreview.batch import BATCH_FORMATS, run_batch
from mapreview.config import Config, SimConfig
from mapreview.pipeline import process
from mapreview.sim import simulate

ROOT = Path(__file__).resolve().parents[1]


def _spin(seconds: float) -> float:
    """Cores' worth of CPU one busy loop obtains (CPU time / wall)."""
    t0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        pass
    return (time.process_time() - c0) / (time.perf_counter() - t0)


def cpu_ceiling(seconds: float = 6.0) -> tuple[float, float]:
    """The CPU the machine gives 1 and 2 busy processes at once, right now: the speed-up two
    workers can reach on it is at most their ratio (2 on an idle 2-core machine)."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        one = pool.submit(_spin, seconds).result()
        two = sum(pool.map(_spin, [seconds, seconds]))
    return one, two


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=8)
    ap.add_argument("--duration", type=float, default=25.0, help="seconds per simulated flight")
    args = ap.parse_args()
    config = Config()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        logs_dir = tmp / "logs"
        logs_dir.mkdir()
        logs = []
        for seed in range(1, args.flights + 2):  # one more for the warm-up
            path = logs_dir / f"flight{seed:02d}.mcap"
            simulate(SimConfig(seed=seed, duration_s=args.duration, laser_beams=361, area_m=[40.0, 30.0]), path)
            logs.append(path)
        warm, logs = logs[0], logs[1:]
        (logs_dir / "warm").mkdir()
        warm.rename(logs_dir / "warm" / warm.name)
        process([logs_dir / "warm" / warm.name], config, out_dir=tmp / "warm", use_cache=False, formats=BATCH_FORMATS)

        t0, c0 = time.perf_counter(), time.process_time()
        for log in logs:
            process([log], config, out_dir=tmp / "serial" / log.stem, use_cache=False, formats=BATCH_FORMATS)
        serial, serial_cpu = time.perf_counter() - t0, time.process_time() - c0

        one, two = cpu_ceiling()
        runs = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            result = run_batch(logs, tmp / f"batch{workers}", config, workers=workers, use_cache=False)
            wall = time.perf_counter() - t0
            assert len(result.done) == len(logs), result.summary()
            runs[workers] = {"wall_s": wall, "task_s": sum(r["time_s"] for r in result.rows), "cpu_s": sum(r["cpu_s"] for r in result.rows)}

    n = len(logs)
    speedup = runs[1]["wall_s"] / runs[2]["wall_s"]
    overhead = (runs[1]["wall_s"] - serial) / n
    task_overhead = (runs[1]["task_s"] - serial) / n
    print(f"{n} simulated flights of {args.duration:.0f} s, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    print("| run | wall s | per flight s | flights running at once | CPU cores obtained |")
    print("| --- | ---: | ---: | ---: | ---: |")
    print(f"| process alone, one after the other | {serial:.1f} | {serial / n:.2f} | 1 | {serial_cpu / serial:.2f} |")
    for w, r in runs.items():
        print(f"| batch, LocalCluster, {w} worker(s) | {r['wall_s']:.1f} | {r['wall_s'] / n:.2f} | "
              f"{r['task_s'] / r['wall_s']:.2f} | {r['cpu_s'] / r['wall_s']:.2f} |")
    ceiling = two / one
    print(f"speed-up 2 workers / 1 worker: {speedup:.2f}x (goal: near 2x); the machine's ceiling in this run: "
          f"1 busy loop gets {one:.2f} cores, 2 get {two:.2f}, so at most {ceiling:.2f}x ({speedup / ceiling:.0%} of it reached)")
    print(f"overhead per flight, batch on 1 worker vs process alone: {overhead:+.2f} s wall "
          f"(cluster start included), {task_overhead:+.2f} s inside the tasks")
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_batch.json").write_text(json.dumps({
        "flights": n, "duration_s": args.duration, "serial_s": serial, "serial_cpu_s": serial_cpu, "runs": runs, "speedup": speedup,
        "overhead_per_flight_s": overhead, "task_overhead_per_flight_s": task_overhead,
        "load": os.getloadavg()[0], "cpu_one_loop": one, "cpu_two_loops": two, "ceiling": ceiling,
    }, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
