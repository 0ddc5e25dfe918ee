"""g2o reading speed: ``mapreview.backend.g2o.read_g2o`` against GTSAM's ``readG2o`` (C++) on the
same file, in the same run. Target: at least one third of GTSAM's speed (ratio = GTSAM's time /
ours; best CPU time of ``--repeat`` runs or more each).

Files: GTSAM's shipped 2D graphs (``gtsam.findExampleDataFile``) and generated ones (a random
walk with loop closures, with and without its vertices). GTSAM reads TORO's ``EDGE2`` lines in
g2o's information order and refuses the files whose ``EDGE2`` lines carry TORO's order
(``w100.graph``, ``w10000.graph``, ``example.graph``); those are compared on a g2o-order copy
(``→g2o``), and our time on the TORO original is listed too. Usage::

    .venv/bin/python bench/bench_g2o.py [--repeat 5] [--poses 100000] [--json bench/results/g2o.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

from mapreview.backend.g2o import read_g2o

SHIPPED = [
    "w100.graph",
    "w100_30.g2o",
    "noisyToyGraph.txt",
    "pose2example.txt",
    "example.graph",
    "cityTrees_reduced_1k.g2o",
    "victoriaPark_reduced_1k.g2o",
    "w10000.graph",
    "w20000.txt",
]
TARGET = 1.0 / 3.0


def best(fn, repeat: int, min_total_s: float = 0.5) -> float:
    """Best CPU time (this process, all threads) of at least ``repeat`` runs, repeated until
    ``min_total_s`` has passed: on a shared machine CPU time is steadier than wall time, and
    the small files get timed often enough."""
    times: list[float] = []
    while len(times) < repeat or sum(times) < min_total_s:
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def toro_to_g2o(src: Path, dst: Path) -> None:
    """Copy a TORO file with g2o tags and g2o's information order (EDGE2's I11 I12 I22 I33 I13
    I23 → I11 I12 I13 I22 I23 I33); lines GTSAM's 2D reader skips are left out."""
    out = []
    for line in src.read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "VERTEX2":
            out.append("VERTEX_SE2 " + " ".join(f[1:]))
        elif f[0] == "EDGE2":
            v = f[6:]
            out.append("EDGE_SE2 " + " ".join(f[1:6] + [v[0], v[1], v[4], v[2], v[5], v[3]]))
    dst.write_text("\n".join(out) + "\n")


def generated(path: Path, n: int, vertices: bool, seed: int = 0) -> None:
    """A random walk of ``n`` poses, odometry between neighbours and a loop from every tenth
    pose to one 50–500 poses earlier (both with g2o's information order)."""
    rng = np.random.default_rng(seed)
    step = np.column_stack(
        [rng.uniform(0.5, 1.5, n - 1), rng.normal(0, 0.05, n - 1), rng.normal(0, 0.1, n - 1)]
    )
    yaw = np.concatenate([[0.0], np.cumsum(step[:, 2])])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    xy = np.vstack(
        [
            [0.0, 0.0],
            np.cumsum(
                np.column_stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]]),
                0,
            ),
        ]
    )
    info = "100 0 0 100 0 1000"
    lines = []
    if vertices:
        lines += [
            f"VERTEX_SE2 {k} {x:.6f} {y:.6f} {t:.6f}"
            for k, (x, y, t) in enumerate(zip(xy[:, 0], xy[:, 1], yaw, strict=True))
        ]
    lines += [
        f"EDGE_SE2 {k} {k + 1} {dx:.6f} {dy:.6f} {dt:.6f} {info}"
        for k, (dx, dy, dt) in enumerate(step)
    ]
    for j in range(500, n, 10):
        i = j - int(rng.integers(50, 500))
        ci, si = np.cos(yaw[i]), np.sin(yaw[i])
        d = xy[j] - xy[i]
        rel = (
            ci * d[0] + si * d[1],
            -si * d[0] + ci * d[1],
            (yaw[j] - yaw[i] + np.pi) % (2 * np.pi) - np.pi,
        )
        lines.append(f"EDGE_SE2 {i} {j} {rel[0]:.6f} {rel[1]:.6f} {rel[2]:.6f} {info}")
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--poses", type=int, default=100_000, help="poses of the generated graphs")
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "g2o.json")
    args = ap.parse_args()
    data = Path(gtsam.findExampleDataFile("w10000")).parent
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases: list[tuple[str, Path, Path | None]] = []  # (name, file both read, TORO original)
        for name in SHIPPED:
            src = data / name
            if not src.exists():
                continue
            try:
                gtsam.readG2o(str(src), False)
                cases.append((name, src, None))
            except RuntimeError:  # TORO's information order: GTSAM refuses it
                conv = tmp / (src.stem + "_g2o.g2o")
                toro_to_g2o(src, conv)
                cases.append((name + " →g2o", conv, src))
        for vertices in (True, False):
            p = tmp / f"walk_{args.poses}_{'vertices' if vertices else 'edges'}.g2o"
            generated(p, args.poses, vertices)
            cases.append(
                (
                    f"generated {args.poses} poses, {'with vertices' if vertices else 'edges only'}",
                    p,
                    None,
                )
            )
        print(
            f"{'file':<48} {'MB':>6} {'poses':>7} {'edges':>7} {'GTSAM s':>8} {'ours s':>8} {'ratio':>6}  TORO original s"
        )
        for name, path, toro in cases:
            g, values = gtsam.readG2o(str(path), False)
            graph = read_g2o(path)
            t_gtsam = best(lambda p=path: gtsam.readG2o(str(p), False), args.repeat)
            t_ours = best(lambda p=path: read_g2o(p), args.repeat)
            t_toro = best(lambda p=toro: read_g2o(p), args.repeat) if toro else None
            ratio = t_gtsam / t_ours
            n_edges = len(graph.odom_rel) + len(graph.loops)
            row = {
                "file": name,
                "mb": path.stat().st_size / 1e6,
                "poses": graph.n_poses,
                "edges": n_edges,
                "gtsam_factors": int(g.size()),
                "gtsam_s": t_gtsam,
                "ours_s": t_ours,
                "ratio": ratio,
                "ours_toro_original_s": t_toro,
                "notes": list(graph.notes),
            }
            rows.append(row)
            extra = f"{t_toro:.4f}" if t_toro is not None else ""
            print(
                f"{name:<48} {row['mb']:>6.2f} {graph.n_poses:>7} {n_edges:>7} {t_gtsam:>8.4f} "
                f"{t_ours:>8.4f} {ratio:>5.2f}×  {extra}"
            )
    big = [r for r in rows if r["mb"] >= 0.05]
    worst = min(r["ratio"] for r in big)
    print(
        f"\nworst ratio on files of 50 kB and more: {worst:.2f}× (target ≥ {TARGET:.2f}×: {'met' if worst >= TARGET else 'NOT MET'})"
    )
    small = [r for r in rows if r["mb"] < 0.05]
    if small:
        print(
            f"worst ratio on the small files: {min(r['ratio'] for r in small):.2f}× (fixed Python overhead of a few hundred µs)"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"target": TARGET, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
