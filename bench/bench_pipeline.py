"""Whole ``mapreview process``, cold, on one core: per-stage seconds, × real time, maps share.

Runs ``process`` with the cache off (``--no-cache``: every stage computed) in a fresh Python
process per log, ``OMP_NUM_THREADS=1`` (and the other thread pools at one), on:

* ``sample_logs/forest_loop.mcap`` (120 s);
* a 300 s sparse-forest flight simulated into a temporary folder (``mapreview.sim``,
  150 stems/ha, seed 3);
* the real logs in ``$MAPREVIEW_REAL_DATA`` (default ``../shared/data/real``):
  ``datmo_parallel``, ``cartographer_backpack_2d_tiny``, ``scan_tools_demo`` (skipped when absent).

Per stage it records the wall time and the CPU time of the process (the CPU time is what the
one-core figure means on a busy machine; both are printed). The maps time is the map building
inside the global stage (the never-worse check builds the front-end and global maps) plus the
write stage; the baseline it is compared with is the SLAM part of the same run (read,
front-end, graph, window and the global solve): ``maps / SLAM`` and ``maps / total``. Peak
memory is the child's maximum RSS. ``--rss`` also samples the child's RSS every 5 ms and
prints, per stage, the RSS at its start and its peak (with the anonymous and file-backed
parts at the peak: library code pages are file-backed); ``--imports`` prints the RSS after
importing each library ``process`` loads, one by one, in a fresh process. Writes
``bench/results/pipeline.json``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_pipeline [--only forest] [--skip-sim] [--rss] [--imports]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
if not REAL.is_dir():
    REAL = Path("/work/shared/data/real")
STAGES = ("read", "frontend", "graph", "window", "global", "write")
ONE_CORE = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}

# The child: run the pipeline as `process` does, timing each stage (wall and CPU) from the
# progress callback and the map building inside the global stage from a wrapper.
CHILD = r"""
import json, os, resource, sys, threading, time
from pathlib import Path

def rss_mb():
    # resident, anonymous and file-backed pages (statm: resident, shared)
    with open("/proc/self/statm") as f:
        _, res, shared = (int(v) for v in f.read().split()[:3])
    page = os.sysconf("SC_PAGE_SIZE") / 2**20
    return res * page, (res - shared) * page
now_stage, rss_stages = ["imports"], {}
def sample():
    while True:
        r, anon = rss_mb()
        st = rss_stages.setdefault(now_stage[0], {"start": r, "peak": r, "anon_at_peak": anon})
        if r > st["peak"]:
            st.update(peak=r, anon_at_peak=anon)
        time.sleep(0.005)
if os.environ.get("BENCH_RSS") == "1":
    threading.Thread(target=sample, daemon=True).start()
import mapreview.maps as maps
from mapreview import pipeline
from mapreview.config import Config

log, out = sys.argv[1], Path(sys.argv[2])
clock = lambda: (time.perf_counter(), time.process_time())
marks, in_maps = {}, {"wall": 0.0, "cpu": 0.0}
build = maps.build_layers
def timed_build(*a, **k):
    w0, c0 = clock()
    try:
        return build(*a, **k)
    finally:
        w1, c1 = clock()
        in_maps["wall"] += w1 - w0
        in_maps["cpu"] += c1 - c0
def progress(stage, fraction):
    m = marks.setdefault(stage, {})
    if fraction >= 1.0:
        m["end"] = clock()
    else:
        m.setdefault("start", clock())
        now_stage[0] = stage
    if stage == "global" and fraction >= 1.0:
        marks["global"]["maps"] = dict(in_maps)
maps.build_layers = timed_build
config = Config().checked()
out.mkdir(parents=True, exist_ok=True)
result = pipeline.run(log, config, progress=progress, use_cache=False, cache_dir=out / ".cache")
marks["write"] = {"start": clock()}
now_stage[0] = "write"
pipeline.write_outputs(result, out)
marks["write"]["end"] = clock()
stages = {}
for name, m in marks.items():
    if "start" in m and "end" in m:
        stages[name] = {"wall": m["end"][0] - m["start"][0], "cpu": m["end"][1] - m["start"][1]}
print(json.dumps({
    "duration_s": result.flight.duration_s,
    "scans": len(result.flight.scan),
    "keyframes": len(result.frontend),
    "beams": int(result.flight.scan.ranges_m.shape[1]),
    "stages": stages,
    "global_maps": marks.get("global", {}).get("maps", {"wall": 0.0, "cpu": 0.0}),
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    "rss_stages_mb": dict(rss_stages),
}))
"""

# The import baseline: RSS after each library that `process` loads, imported one by one.
IMPORTS = r"""
import importlib, json, os
page = os.sysconf("SC_PAGE_SIZE") / 2**20
def rss():
    with open("/proc/self/statm") as f:
        _, res, shared = (int(v) for v in f.read().split()[:3])
    return {"rss": res * page, "anon": (res - shared) * page}
rows = [("python", rss())]
for name in ("numpy", "scipy.spatial", "scipy.stats", "scipy.optimize", "numba", "gtsam", "open3d", "cv2", "mapreview.pipeline"):
    importlib.import_module(name)
    rows.append((name, rss()))
print(json.dumps(rows))
"""


def run_one(name: str, log: Path, workdir: Path, rss: bool = False) -> dict:
    env = {**os.environ, **ONE_CORE, "PYTHONPATH": str(ROOT), "BENCH_RSS": "1" if rss else "0"}
    out = workdir / f"out_{name}"
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(log), str(out)], env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise SystemExit(f"{name}: process failed\n{proc.stderr[-3000:]}")
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    rec["log"] = str(log)
    for clock in ("wall", "cpu"):
        st = {k: v[clock] for k, v in rec["stages"].items()}
        total = sum(st.get(s, 0.0) for s in STAGES)
        maps_s = rec["global_maps"][clock] + st.get("write", 0.0)
        slam = total - maps_s
        rec[clock] = {
            "total_s": total,
            "maps_s": maps_s,
            "slam_s": slam,
            "x_real_time": rec["duration_s"] / total if total else float("nan"),
            "maps_share": maps_s / total if total else float("nan"),
            "maps_over_slam": maps_s / slam if slam else float("nan"),
        }
    return rec


def simulate_300(workdir: Path) -> Path:
    from mapreview.config import SimConfig
    from mapreview.sim import simulate

    path = workdir / "sparse_300s.mcap"
    simulate(SimConfig(seed=3, duration_s=300.0, tree_density_per_ha=150.0), path)
    return path


def table(records: dict[str, dict], clock: str, load: str) -> str:
    head = (
        f"| log ({clock} time; load {load}) | flight | scans × beams | total | × real time | "
        + " | ".join(STAGES)
        + " | maps (in global + write) | maps share | maps / SLAM | peak RSS |"
    )
    rows = [head, "| --- | ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in STAGES) + " | ---: | ---: | ---: | ---: |"]
    for name, r in records.items():
        c = r[clock]
        st = {k: v[clock] for k, v in r["stages"].items()}
        rows.append(
            f"| {name} | {r['duration_s']:.0f} s | {r['scans']} × {r['beams']} | {c['total_s']:.1f} s | "
            f"{c['x_real_time']:.1f}× | " + " | ".join(f"{st.get(s, 0.0):.2f}" for s in STAGES)
            + f" | {c['maps_s']:.2f} | {100 * c['maps_share']:.0f} % | {c['maps_over_slam']:.2f} | {r['peak_rss_mb']:.0f} MB |"
        )
    return "\n".join(rows)


def import_baseline() -> list[tuple[str, dict[str, float]]]:
    env = {**os.environ, **ONE_CORE, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", IMPORTS], env=env, capture_output=True, text=True, check=True)
    return [(n, r) for n, r in json.loads(proc.stdout.strip().splitlines()[-1])]


def rss_table(records: dict[str, dict]) -> str:
    rows = ["| log | stage | RSS at start | peak (anonymous + file-backed) |", "| --- | --- | ---: | ---: |"]
    for name, r in records.items():
        for stage, st in r.get("rss_stages_mb", {}).items():
            anon = st["anon_at_peak"]
            rows.append(f"| {name} | {stage} | {st['start']:.0f} MB | {st['peak']:.0f} MB ({anon:.0f} + {st['peak'] - anon:.0f}) |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="names of the logs to run (forest, sim300, datmo, cartographer, scan_tools)")
    ap.add_argument("--skip-sim", action="store_true", help="skip the 300 s simulated flight")
    ap.add_argument("--rss", action="store_true", help="sample the RSS per stage (every 5 ms)")
    ap.add_argument("--imports", action="store_true", help="print the RSS after importing each library (and run only the --only logs)")
    args = ap.parse_args()
    if args.imports:
        prev = 0.0
        for lib, r in import_baseline():
            print(f"{lib:20s} RSS {r['rss']:6.0f} MB (+{r['rss'] - prev:4.0f}), anonymous {r['anon']:6.0f} MB")
            prev = r["rss"]
        if args.only is None:
            return
    load = f"{os.getloadavg()[0]:.1f}"
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        work = Path(tmp)
        logs: dict[str, Path] = {"forest": ROOT / "sample_logs" / "forest_loop.mcap"}
        want = set(args.only or ["forest", "sim300", "datmo", "cartographer", "scan_tools"])
        if "sim300" in want and not args.skip_sim:
            logs["sim300"] = simulate_300(work)
        for name, file in (("datmo", "datmo_parallel.bag"), ("cartographer", "cartographer_backpack_2d_tiny.bag"), ("scan_tools", "scan_tools_demo.bag")):
            if (REAL / file).is_file():
                logs[name] = REAL / file
            elif name in want:
                print(f"{name}: {REAL / file} absent, skipped")
        records = {}
        for name, path in logs.items():
            if name not in want:
                continue
            records[name] = run_one(name, path, work, rss=args.rss)
            c = records[name]["cpu"]
            print(f"{name}: {c['total_s']:.1f} s CPU, {c['x_real_time']:.1f}× real time, maps {100 * c['maps_share']:.0f} %", flush=True)
    load_end = f"{os.getloadavg()[0]:.1f}"
    loads = f"{load}–{load_end}"
    print()
    print(table(records, "cpu", loads))
    print()
    print(table(records, "wall", loads))
    if args.rss:
        print()
        print(rss_table(records))
    print("\ngoals: ≥ 20× real time (sample log, 300 s flight), ≥ 10× (real logs); maps ≤ 10 % of the total")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "pipeline.json").write_text(json.dumps({"load": loads, "logs": records}, indent=2))


if __name__ == "__main__":
    main()
