"""Whole ``mapreview process``, cold, on one core: per-stage seconds, × real time, maps share.

Runs ``process`` with the cache off (``--no-cache``: every stage computed) in a fresh Python
process per log, ``OMP_NUM_THREADS=1`` (and the other thread pools at one), on:

* ``sample_logs/forest_loop.mcap`` (120 s);
* a 300 s sparse-forest flight simulated into a temporary folder (``mapreview.sim``,
  150 stems/ha, seed 3);
* the real logs in ``$MAPREVIEW_REAL_DATA`` (default ``../shared/data/real``):
  ``datmo_parallel``, ``cartographer_backpack_2d_tiny``, ``scan_tools_demo``, ``datmo_intersection``
  (skipped when absent).

The child runs the command itself (``mapreview.cli.console``'s ``main`` and exit), so the
**whole process** — interpreter start, imports, the stages, writing, exit — is what "process"
and its × real time measure (the child's CPU time from ``os.wait4``; the goal is on it). The
package's bytecode is compiled first (``compileall``), as an installed copy has it: with
``PYTHONDONTWRITEBYTECODE`` set, every run would otherwise compile the package's ~80 modules
again (about 0.5 s); numba's cache is taken as warm (after an edit of a kernels file, run the
bench once first: the first process compiles every kernel). Per stage it records the wall time and the CPU time of the process (the
CPU time is what the one-core figure means on a busy machine; both are printed); their sum is
"stages". The maps time is the map building inside the global stage (the never-worse check
builds the front-end and global maps) plus the write stage; the baseline it is compared with is
the SLAM part of the same run (read, front-end, graph, window and the global solve): ``maps /
SLAM`` and ``maps / total``. Peak memory is the child's maximum RSS. ``--rss`` also samples
the child's RSS every 5 ms and prints, per stage, the RSS at its start and its peak (with the
anonymous and file-backed parts at the peak: library code pages are file-backed);
``--imports`` prints the RSS after importing each library ``process`` loads, one by one, in a
fresh process. Writes
``bench/results/pipeline.json``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_pipeline [--only forest] [--skip-sim] [--rss] [--imports]
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
REAL = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
if not REAL.is_dir():
    REAL = Path("/work/shared/data/real")
STAGES = ("read", "frontend", "graph", "window", "global", "write")
ONE_CORE = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}

# The child: run `mapreview process LOG --out DIR --no-cache` as the console script does, timing
# each stage (wall and CPU) from the command's progress bar (replaced by a clock) and the map
# building inside the global stage from a wrapper; its whole CPU time is measured by the parent.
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
from mapreview import cli, pipeline

log, out = sys.argv[1], sys.argv[2]
clock = lambda: (time.perf_counter(), time.process_time())
marks, in_maps, held = {}, {"wall": 0.0, "cpu": 0.0}, {}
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
class StageClock:  # stands for the command's progress bar
    def __call__(self, stage, fraction):
        progress(stage, fraction)
    def close(self):
        marks["write"]["end"] = clock()
run = pipeline.run
def kept_run(*a, **k):
    held["result"] = run(*a, **k)
    return held["result"]
maps.build_layers = pipeline.build_layers = timed_build  # the pipeline holds its own name
pipeline._ProgressBar = StageClock
pipeline.run = kept_run
main = cli.main
def timed_main(argv=None):
    code = main(argv)
    if code:
        return code
    result = held["result"]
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
    }), flush=True)
    return code
cli.main = timed_main
sys.argv = ["mapreview", "process", log, "--out", out, "--no-cache"]
cli.console()  # the console script: main, then exit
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
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as stdout, tempfile.TemporaryFile("w+") as stderr:
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(log), str(out)], env=env, stdout=stdout, stderr=stderr, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        stdout.seek(0)
        stderr.seek(0)
        text, errors = stdout.read(), stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"{name}: process failed\n{errors[-3000:]}")
    rec = json.loads(text.strip().splitlines()[-1])
    rec["log"] = str(log)
    rec["process"] = {"cpu": usage.ru_utime + usage.ru_stime, "wall": wall}
    for clock in ("wall", "cpu"):
        st = {k: v[clock] for k, v in rec["stages"].items()}
        total = sum(st.get(s, 0.0) for s in STAGES)
        maps_s = rec["global_maps"][clock] + st.get("write", 0.0)
        slam = total - maps_s
        whole = rec["process"][clock]
        rec[clock] = {
            "process_s": whole,
            "x_real_time": rec["duration_s"] / whole if whole else float("nan"),
            "total_s": total,
            "x_real_time_stages": rec["duration_s"] / total if total else float("nan"),
            "maps_s": maps_s,
            "slam_s": slam,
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
        f"| log ({clock} time; load {load}) | flight | scans × beams | process | × real time | stages | "
        + " | ".join(STAGES)
        + " | maps (in global + write) | maps share | maps / SLAM | peak RSS |"
    )
    rows = [head, "| --- | ---: | ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in STAGES) + " | ---: | ---: | ---: | ---: |"]
    for name, r in records.items():
        c = r[clock]
        st = {k: v[clock] for k, v in r["stages"].items()}
        rows.append(
            f"| {name} | {r['duration_s']:.0f} s | {r['scans']} × {r['beams']} | {c['process_s']:.2f} s | "
            f"{c['x_real_time']:.1f}× | {c['total_s']:.2f} s | " + " | ".join(f"{st.get(s, 0.0):.2f}" for s in STAGES)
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
    ap.add_argument("--only", nargs="*", help="names of the logs to run (forest, sim300, datmo, cartographer, scan_tools, intersection)")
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
    compileall.compile_dir(ROOT / "mapreview", quiet=1)  # the bytecode an installed copy has
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        work = Path(tmp)
        logs: dict[str, Path] = {"forest": ROOT / "sample_logs" / "forest_loop.mcap"}
        want = set(args.only or ["forest", "sim300", "datmo", "cartographer", "scan_tools", "intersection"])
        if "sim300" in want and not args.skip_sim:
            logs["sim300"] = simulate_300(work)
        for name, file in (("datmo", "datmo_parallel.bag"), ("cartographer", "cartographer_backpack_2d_tiny.bag"), ("scan_tools", "scan_tools_demo.bag"),
                           ("intersection", "datmo_intersection.bag")):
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
            print(f"{name}: process {c['process_s']:.2f} s CPU, {c['x_real_time']:.1f}× real time (stages {c['total_s']:.2f} s), maps {100 * c['maps_share']:.0f} %", flush=True)
    load_end = f"{os.getloadavg()[0]:.1f}"
    loads = f"{load}–{load_end}"
    print()
    print(table(records, "cpu", loads))
    print()
    print(table(records, "wall", loads))
    if args.rss:
        print()
        print(rss_table(records))
    print("\ngoals (on the whole process): ≥ 20× real time (sample log, 300 s flight), ≥ 10× (real logs); maps ≤ 10 % of the stages")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "pipeline.json").write_text(json.dumps({"load": loads, "logs": records}, indent=2))


if __name__ == "__main__":
    main()
