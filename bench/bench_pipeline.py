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
memory is the child's maximum RSS. Writes ``bench/results/pipeline.json``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_pipeline [--only forest] [--skip-sim]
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
import json, resource, sys, time
from pathlib import Path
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
    if stage == "global" and fraction >= 1.0:
        marks["global"]["maps"] = dict(in_maps)
maps.build_layers = timed_build
pipeline.build_layers = timed_build  # the name the global stage calls (imported from maps)
config = Config().checked()
out.mkdir(parents=True, exist_ok=True)
result = pipeline.run(log, config, progress=progress, use_cache=False, cache_dir=out / ".cache")
marks["write"] = {"start": clock()}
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
}))
"""


def run_one(name: str, log: Path, workdir: Path) -> dict:
    env = {**os.environ, **ONE_CORE, "PYTHONPATH": str(ROOT)}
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="names of the logs to run (forest, sim300, datmo, cartographer, scan_tools)")
    ap.add_argument("--skip-sim", action="store_true", help="skip the 300 s simulated flight")
    args = ap.parse_args()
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
            records[name] = run_one(name, path, work)
            c = records[name]["cpu"]
            print(f"{name}: {c['total_s']:.1f} s CPU, {c['x_real_time']:.1f}× real time, maps {100 * c['maps_share']:.0f} %", flush=True)
    load_end = f"{os.getloadavg()[0]:.1f}"
    loads = f"{load}–{load_end}"
    print()
    print(table(records, "cpu", loads))
    print()
    print(table(records, "wall", loads))
    print("\ngoals: ≥ 20× real time (sample log, 300 s flight), ≥ 10× (real logs); maps ≤ 10 % of the total")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "pipeline.json").write_text(json.dumps({"load": loads, "logs": records}, indent=2))


if __name__ == "__main__":
    main()
