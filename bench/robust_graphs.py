"""Public 2D pose graphs for the robust back-end benchmark and its tests, and the Vertigo
false-loop protocol (/work/shared/notes/robust-loop-closure-protocol.md).

* :func:`toro_to_g2o` — GTSAM's shipped TORO graphs (``w10000.graph``, ``w100.graph``: Olson's
  city10000 and its small sibling) rewritten as g2o, so that they are read by
  :func:`mapreview.backend.g2o.read_g2o`; optionally only the first ``max_poses`` poses (the
  induced subgraph: a real graph of any size);
* :func:`manhattan_g2o` — a Manhattan-like grid world (M3500's construction: unit steps on a
  lattice, turns at the nodes, loops where the walk revisits a node) with its true poses;
* :func:`vertigo_false_loops` — random false loops as in Sünderhauf and Protzel's Vertigo.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapreview.geometry import compose, relative, wrap_angle
from mapreview.types import LoopCandidate, PoseGraph
from tests.synthetic.graphs import injected_loop


def gtsam_data_file(name: str) -> Path | None:
    """A file shipped in GTSAM's wheel (``gtsam/Data``), or None when it is absent."""
    try:
        import gtsam
    except ImportError:
        return None
    p = Path(gtsam.__file__).parent / "Data" / name
    return p if p.is_file() else None


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def toro_to_g2o(src: str | Path, dst: str | Path, max_poses: int | None = None) -> int:
    """Rewrite the TORO file ``src`` (``VERTEX2 id x y θ``, ``EDGE2 a b dx dy dθ`` + the
    information in TORO's order I11 I12 I22 I33 I13 I23; ``EQUIV`` lines ignored) as a g2o file
    ``dst`` (information in g2o's order I11 I12 I13 I22 I23 I33). With ``max_poses``: the poses
    ``0..max_poses-1`` and the edges among them. Returns the number of poses written."""
    verts: list[str] = []
    edges: list[str] = []
    for line in Path(src).read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "VERTEX2":
            if max_poses is None or int(f[1]) < max_poses:
                verts.append(f"VERTEX_SE2 {f[1]} {_fmt(f[2:5])}")
        elif f[0] == "EDGE2":
            a, b = int(f[1]), int(f[2])
            if max_poses is not None and max(a, b) >= max_poses:
                continue
            i11, i12, i22, i33, i13, i23 = (float(x) for x in f[6:12])
            edges.append(f"EDGE_SE2 {a} {b} {_fmt(f[3:6])} {_fmt([i11, i12, i13, i22, i23, i33])}")
    Path(dst).write_text("\n".join(verts + edges) + "\n")
    return len(verts)


def manhattan_g2o(
    dst: str | Path,
    n_poses: int = 3500,
    seed: int = 0,
    *,
    size: int = 30,
    turn_p: float = 0.3,
    loop_p: float = 0.5,
    min_gap: int = 10,
    sigmas=(0.05, 0.05, 0.01),
) -> np.ndarray:
    """Write a Manhattan-like world as a g2o file: a walk of unit steps on a ``size`` × ``size``
    lattice that turns by ±90° at a node with probability ``turn_p`` (and at the border), a loop
    edge to an earlier visit of the same node (at least ``min_gap`` poses back) with probability
    ``loop_p``; odometry and loops noisy with ``sigmas`` (information = their inverse squares),
    initial poses by dead reckoning. Returns the true poses ``(n_poses, 3)``."""
    rng = np.random.default_rng(seed)
    sig = np.asarray(sigmas, dtype=float)
    info = np.diag(1.0 / sig**2)
    upper = [info[0, 0], 0.0, 0.0, info[1, 1], 0.0, info[2, 2]]
    heads = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    pos = np.array([size // 2, size // 2])
    h = 0
    truth = np.zeros((n_poses, 3))
    visits: dict[tuple[int, int], list[int]] = {}
    for k in range(n_poses):
        truth[k] = [pos[0], pos[1], wrap_angle(h * np.pi / 2)]
        visits.setdefault((int(pos[0]), int(pos[1])), []).append(k)
        if rng.random() < turn_p:
            h = (h + (1 if rng.random() < 0.5 else -1)) % 4
        nxt = pos + heads[h]
        while not (0 <= nxt[0] < size and 0 <= nxt[1] < size):
            h = (h + (1 if rng.random() < 0.5 else -1)) % 4
            nxt = pos + heads[h]
        pos = nxt
    lines = []
    odom = np.zeros((n_poses - 1, 3))
    for k in range(n_poses - 1):
        z = relative(truth[k], truth[k + 1]) + rng.normal(0.0, sig)
        z[2] = wrap_angle(z[2])
        odom[k] = z
        lines.append(f"EDGE_SE2 {k} {k + 1} {_fmt(z)} {_fmt(upper)}")
    for k in range(n_poses):
        earlier = [i for i in visits[(int(truth[k, 0]), int(truth[k, 1]))] if i <= k - min_gap]
        if earlier and rng.random() < loop_p:
            i = int(earlier[-1])
            z = relative(truth[i], truth[k]) + rng.normal(0.0, sig)
            z[2] = wrap_angle(z[2])
            lines.append(f"EDGE_SE2 {i} {k} {_fmt(z)} {_fmt(upper)}")
    init = np.zeros((n_poses, 3))
    for k in range(n_poses - 1):
        init[k + 1] = compose(init[k], odom[k])
    verts = [f"VERTEX_SE2 {k} {_fmt(p)}" for k, p in enumerate(init)]
    Path(dst).write_text("\n".join(verts + lines) + "\n")
    return truth


def vertigo_false_loops(graph: PoseGraph, n: int, rng: np.random.Generator) -> tuple:
    """``n`` false loops by the Vertigo protocol: random pose pairs ``j - i >= 2`` (no pair
    twice, none that already has an edge), measurement uniform in [-10, 10] m and [-π, π), the
    information of the graph's first true loop. Marked ``injected``."""
    taken = {(lp.i, lp.j) for lp in graph.loops}
    cov = np.array(graph.loops[0].cov, dtype=float)
    start = max((lp.id for lp in graph.loops), default=-1) + 1
    k = graph.n_poses
    out: list[LoopCandidate] = []
    while len(out) < n:
        i, j = sorted(int(v) for v in rng.integers(0, k, size=2))
        if j - i < 2 or (i, j) in taken:
            continue
        taken.add((i, j))
        rel = np.array(
            [rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-np.pi, np.pi)]
        )
        out.append(
            injected_loop(graph, start + len(out), i, j, rel, cov, inliers=0, rmse_m=float("nan"),
                          disagreement=rel - relative(graph.initial[i], graph.initial[j]))
        )
    return tuple(out)


def ate(est: np.ndarray, ref: np.ndarray) -> float:
    """RMS position error after the best rigid SE(2) alignment of ``est`` onto ``ref``."""
    from mapreview.geometry import align_se2

    t = align_se2(est, ref)
    p = compose(np.broadcast_to(t, est.shape), est)
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - ref[:, :2]) ** 2, axis=1))))
