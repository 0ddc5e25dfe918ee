"""Simulator benchmarks (issue 3): ray-casting speed against a dense baseline, simulation speed
(real-time factor), log size per minute and the tracking error against the paper's Fig. 8.

    .venv/bin/python -m bench.bench_sim            # all sections
    .venv/bin/python -m bench.bench_sim --quick    # shorter flights

Baselines are measured in the same run: the dense cast evaluates every beam against every object
(B x K broadcasting, the textbook vectorisation); the sparse cast (``mapreview.sim.laser``) only
evaluates beams inside each object's angular window. Results go to
``bench/results/bench_sim.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from mapreview.config import SimConfig
from mapreview.sim import simulate
from mapreview.sim.laser import Scene

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def dense_circles(o, angles, centres, radii, max_range):
    """Baseline: all beams x all circles at once."""
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    f = centres - o
    b = d @ f.T
    disc = b * b - np.einsum("ij,ij->i", f, f)[None] + radii[None] ** 2
    t = b - np.sqrt(np.maximum(disc, 0))
    t = np.where((disc >= 0) & (t >= 0), t, np.inf)
    r = t.min(axis=1)
    r[r > max_range] = np.inf
    return r


def bench_raycast(n_trees: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    side = np.sqrt(n_trees / 0.04)  # 400 trees per hectare
    centres = rng.uniform(-side / 2, side / 2, (n_trees, 2))
    radii = rng.uniform(0.05, 0.5, n_trees)
    angles = np.linspace(-3 * np.pi / 4, 3 * np.pi / 4, 1081)
    scene = Scene(centres, radii)
    t = time.perf_counter()
    for _ in range(repeats):
        r_dense = dense_circles(np.zeros(2), angles, centres, radii, 30.0)
    dense = (time.perf_counter() - t) / repeats
    t = time.perf_counter()
    for _ in range(repeats):
        r_sparse, _ = scene.cast(np.zeros(2), 0.0, angles, 30.0)
    sparse = (time.perf_counter() - t) / repeats
    assert np.allclose(r_dense, r_sparse, equal_nan=True)
    return {
        "trees": n_trees,
        "dense_ms": dense * 1e3,
        "sparse_ms": sparse * 1e3,
        "speedup": dense / sparse,
    }


def bench_flight(scenario: str, duration: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{scenario}.mcap"
        t = time.perf_counter()
        res = simulate(SimConfig(scenario=scenario, duration_s=duration, seed=1), out)
        wall = time.perf_counter() - t
    return {
        "scenario": scenario,
        "duration_s": duration,
        "wall_s": wall,
        "real_time_factor": duration / wall,
        "mb_per_min": res.size_bytes / 1e6 / (duration / 60.0),
        "tracking": res.tracking,
        "paper_fig8_m": {"x": 0.2, "y": 0.5},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    results: dict = {"raycast": [], "flights": []}
    print("ray casting, 1081 beams (ms per scan):")
    for n in (100, 1000, 5000):
        r = bench_raycast(n, 5 if args.quick else 20)
        results["raycast"].append(r)
        print(
            f"  {n:5d} trees: dense {r['dense_ms']:7.2f}  sparse {r['sparse_ms']:6.2f}  x{r['speedup']:.1f}"
        )
    dur = 40.0 if args.quick else 120.0
    print("flights:")
    for scenario in ("forest", "indoor"):
        f = bench_flight(scenario, dur)
        results["flights"].append(f)
        tr = f["tracking"]
        print(
            f"  {scenario:6s} {dur:.0f} s: {f['wall_s']:.1f} s wall (x{f['real_time_factor']:.1f} real time), "
            f"{f['mb_per_min']:.2f} MB/min; tracking x rms {tr['rms_x_m']:.2f} max {tr['max_x_m']:.2f}, "
            f"y rms {tr['rms_y_m']:.2f} max {tr['max_y_m']:.2f} m (paper: 0.2 / 0.5 m)"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_sim.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
