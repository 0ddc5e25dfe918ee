"""Map quality and map-step speed on a simulated forest flight.

Simulates a forest flight (``mapreview.sim``), runs the pipeline (front-end, windowed and global
GraphSLAM), then for every trajectory builds the map layers and prints the quality figures with
their ratio to the front-end map's (the baseline measured in the same run; < 1 is better), the
inventory's errors against the true trees, and the time of each map step against the
projection's. Writes all exports, ``bench/results/maps.json`` and a screenshot of the HTML
report (``bench/results/maps_report.png``, headless Chromium).

    .venv/bin/python -m bench.bench_maps [--duration 120] [--seed 1] [--no-browser]
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from mapreview.config import Config
from mapreview.maps import build_layers, export_maps, occupancy_grid, project_scans, tree_inventory
from mapreview.maps.project import clean_cloud

RESULTS = Path(__file__).resolve().parent / "results"
FIGURES = [
    "contour_spread_m",
    "contour_spread_p90_m",
    "duplicate_stems",
    "revisit_nn_m",
    "point_entropy_bits",
    "hit_cells",
]
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def screenshot(html: Path, png: Path) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(html.as_uri())
        page.screenshot(path=str(png), full_page=True)
        browser.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-browser", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from mapreview.pipeline import run
    from mapreview.sim import simulate

    RESULTS.mkdir(parents=True, exist_ok=True)
    config = Config().with_overrides("sim", duration_s=args.duration, seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "forest.mcap"
        _, t_sim = _timed(simulate, config.sim, log_path)
        res, t_pipe = _timed(run, [log_path], config, use_cache=False)
    flight, fe, graph = res.flight, res.frontend, res.graph
    print(
        f"simulated {args.duration:.0f} s forest flight (seed {args.seed}) in {t_sim:.1f} s; pipeline {t_pipe:.1f} s"
    )
    print(
        f"{len(fe)} keyframes, {len(graph.landmark_xy)} landmarks, {len(graph.loops)} loop candidates, {len(flight.truth_trees or [])} true trees"
    )

    layers = {
        k: build_layers(flight, fe, graph, s, config.maps, trajectory=k)
        for k, s in res.solutions.items()
    }
    base = layers["frontend"].quality
    print("\nquality without ground truth (ratio to the front-end map; < 1 is better)")
    print(f"{'figure':24s}" + "".join(f"{k:>20s}" for k in layers))
    for key in FIGURES:
        cells = []
        for lay in layers.values():
            v = lay.quality[key]
            ratio = v / base[key] if base[key] else float("nan")
            cells.append(f"{v:10.4g} ({ratio:5.2f})")
        print(f"{key:24s}" + "".join(f"{c:>20s}" for c in cells))
    print("\nagainst ground truth")
    for k, lay in layers.items():
        tr, trees = lay.truth.get("trajectory", {}), lay.truth.get("trees", {})
        print(
            f"{k:9s} ATE {tr.get('ate_rmse_m', np.nan):.3f} m | true trees detected {trees.get('detected')}/{trees.get('true')}, "
            f"{trees.get('matched')} of {trees.get('mapped')} landmarks inside a true stem, "
            f"position RMSE {trees.get('position_rmse_m', np.nan):.3f} m (median {trees.get('position_median_m', np.nan):.3f}), "
            f"diameter MAE {100 * trees.get('diameter_mae_m', np.nan):.1f} cm, bias {100 * trees.get('diameter_bias_m', np.nan):+.1f} cm"
        )

    # speed of each step on the global trajectory, against the projection
    sol = res.solutions["global"]
    cloud, t_proj = _timed(project_scans, flight, fe, sol.poses, trajectory="global")
    _, t_clean = _timed(clean_cloud, cloud, config.maps)
    _, t_inv = _timed(tree_inventory, graph, sol, cloud, config=config.maps)
    _, t_grid = _timed(occupancy_grid, flight, fe, sol.poses, config.maps)
    print(f"\nmap steps on {len(cloud)} points (time, ratio to the projection):")
    for name, t in [
        ("project_scans", t_proj),
        ("downsample+outliers", t_clean),
        ("tree_inventory", t_inv),
        ("occupancy_grid", t_grid),
    ]:
        print(f"  {name:22s} {t * 1e3:8.1f} ms ({t / t_proj:6.1f}x)")

    out = RESULTS / "maps_export"
    files, t_exp = _timed(
        export_maps,
        out,
        flight=flight,
        frontend=fe,
        graph=graph,
        solutions=res.solutions,
        formats="all",
        config=config,
        layers=layers,
    )
    print(f"\nexported {len(files)} files to {out} in {t_exp:.1f} s")
    summary = {
        "duration_s": args.duration,
        "seed": args.seed,
        "keyframes": len(fe),
        "landmarks": len(graph.landmark_xy),
        "quality": {k: {f: lay.quality[f] for f in FIGURES} for k, lay in layers.items()},
        "truth": {k: lay.truth for k, lay in layers.items()},
        "timings_s": {
            "project": t_proj,
            "clean": t_clean,
            "inventory": t_inv,
            "grid": t_grid,
            "export_all": t_exp,
        },
    }
    (RESULTS / "maps.json").write_text(json.dumps(summary, indent=1, default=float))
    if not args.no_browser:
        screenshot(out / "report.html", RESULTS / "maps_report.png")
        print(f"screenshot: {RESULTS / 'maps_report.png'}")


if __name__ == "__main__":
    main()
