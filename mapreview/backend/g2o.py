"""Pose graphs in g2o's text format, so that graphs from other tools can be reviewed and ours read
by g2o, GTSAM (``readG2o``), evo or others.

Lines written and read::

    VERTEX_SE2    id x y theta
    VERTEX_XY     id x y                                    (tree landmarks)
    EDGE_SE2      i j dx dy dtheta  I11 I12 I13 I22 I23 I33  (upper triangle of the information)
    EDGE_SE2_XY   i l dx dy  I11 I12 I22                      (tree seen from pose i, body frame)

Pose vertices are numbered ``0..K-1`` and landmarks ``K..K+L-1`` (g2o has one id space).

**Odometry or loop.** g2o does not mark loop closures, so the rule is positional: after pose
ids are sorted, the first ``EDGE_SE2`` between a pose and the *next* pose is odometry; every other
``EDGE_SE2`` (non-consecutive poses, or a second edge between neighbours) is a loop candidate,
reviewable like a detected one. ``i > j`` edges are inverted so candidates always have ``i < j``.

Extras that g2o has no line for go into comment lines at the end of the file (g2o skips them;
GTSAM's ``readG2o`` stops at the first comment, which is why they come last; it also skips
``EDGE_SE2_XY``, so GTSAM reads our poses, odometry and loops but not the tree observations)::

    # MAPREVIEW_STAMP id stamp_ns z_m
    # MAPREVIEW_LANDMARK id radius_m
    # MAPREVIEW_LOOP i j inliers rmse_m injected     (evidence of the loop edges i→j, in order)
    # MAPREVIEW_TIE i j a b      (loop i→j matched landmark vertices a and b: one stem twice)

Without stamps, keyframes get 0.1 s steps (10 Hz) from 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapreview.backend.loops import odom_disagreement
from mapreview.errors import ExportError, LogError
from mapreview.geometry import inverse, relative
from mapreview.types import LoopCandidate, PoseGraph, Solution

DEFAULT_STEP_NS = 100_000_000


def _upper(info: np.ndarray) -> list[float]:
    n = info.shape[0]
    return [float(info[r, c]) for r in range(n) for c in range(r, n)]


def _fmt(values) -> str:
    return " ".join(f"{v:.17g}" for v in values)


def write_g2o(path: str | Path, graph: PoseGraph, solution: Solution | None = None) -> None:
    """Write ``graph`` (vertices at ``solution``'s estimate when given, else the initial one)."""
    path = Path(path)
    poses = graph.initial if solution is None else solution.poses
    lms = graph.landmark_xy if solution is None else solution.landmark_xy
    k = graph.n_poses
    lines: list[str] = []
    extras = ["# mapreview pose graph (see mapreview.backend.g2o for the conventions)"]
    for n in range(k):
        lines.append(f"VERTEX_SE2 {n} {_fmt(poses[n])}")
        extras.append(f"# MAPREVIEW_STAMP {n} {int(graph.stamp_ns[n])} {float(graph.z_m[n]):.17g}")
    for n in range(len(lms)):
        lines.append(f"VERTEX_XY {k + n} {_fmt(lms[n])}")
        extras.append(f"# MAPREVIEW_LANDMARK {k + n} {float(graph.landmark_radius_m[n]):.17g}")
    for i, j, rel, cov in zip(
        graph.odom_from, graph.odom_to, graph.odom_rel, graph.odom_cov, strict=True
    ):
        lines.append(f"EDGE_SE2 {int(i)} {int(j)} {_fmt(rel)} {_fmt(_upper(np.linalg.inv(cov)))}")
    for lp in graph.loops:
        lines.append(
            f"EDGE_SE2 {lp.i} {lp.j} {_fmt(lp.rel_pose)} {_fmt(_upper(np.linalg.inv(lp.cov)))}"
        )
        extras.append(
            f"# MAPREVIEW_LOOP {lp.i} {lp.j} {lp.inliers} {float(lp.rmse_m):.17g} {int(lp.injected)}"
        )
    for i, j, a, b in np.asarray(graph.loop_landmark_ties, dtype=np.int64).reshape(-1, 4):
        extras.append(f"# MAPREVIEW_TIE {int(i)} {int(j)} {k + int(a)} {k + int(b)}")
    for p, lm, xy, cov in zip(
        graph.obs_pose, graph.obs_landmark, graph.obs_xy, graph.obs_cov, strict=True
    ):
        lines.append(
            f"EDGE_SE2_XY {int(p)} {k + int(lm)} {_fmt(xy)} {_fmt(_upper(np.linalg.inv(cov)))}"
        )
    # the extras go last: GTSAM's readG2o stops reading edges at the first comment line
    lines += extras
    try:
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise ExportError(f"{path}: cannot write the g2o file ({exc.strerror})") from exc


@dataclass
class _Edge:
    line: int
    a: int
    b: int
    meas: np.ndarray
    cov: np.ndarray
    evidence: tuple | None = None


def read_g2o(path: str | Path) -> PoseGraph:
    """Read a 2D g2o file into a :class:`PoseGraph` (see the module docstring for the rules).

    Raises :class:`~mapreview.errors.LogError` naming the file and line for malformed input.
    Unknown tags are errors too, except 3D ones, which get a specific message.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise LogError(
            path, f"cannot read the g2o file ({exc.strerror})", "check the path"
        ) from exc

    def fail(n: int, problem: str, remedy: str = "") -> LogError:
        return LogError(path, f"line {n}: {problem}", remedy or "fix or remove the line")

    def numbers(n: int, fields: list[str], count: int, tag: str) -> np.ndarray:
        if len(fields) != count:
            raise fail(n, f"{tag} needs {count} numbers, found {len(fields)}")
        try:
            vals = np.array([float(f) for f in fields])
        except ValueError as exc:
            raise fail(n, f"{tag}: not a number ({exc})") from exc
        if not np.isfinite(vals).all():
            raise fail(n, f"{tag}: non-finite value")
        return vals

    def info_to_cov(n: int, upper: np.ndarray, dim: int) -> np.ndarray:
        info = np.zeros((dim, dim))
        info[np.triu_indices(dim)] = upper
        info = info + np.triu(info, 1).T
        try:
            np.linalg.cholesky(info)
        except np.linalg.LinAlgError as exc:
            raise fail(n, "information matrix is not positive definite") from exc
        return np.linalg.inv(info)

    poses: dict[int, np.ndarray] = {}
    points: dict[int, np.ndarray] = {}
    stamps: dict[int, tuple[int, float]] = {}
    radii: dict[int, float] = {}
    edges: list[_Edge] = []
    obs: list[_Edge] = []
    evidence: list[tuple] = []
    ties: list[tuple[int, int, int, int, int]] = []  # (line, i, j, a, b) in file ids
    for n, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        if fields[0].startswith("#"):
            tag = fields[1] if len(fields) > 1 else ""
            try:
                if tag == "MAPREVIEW_STAMP":
                    stamps[int(fields[2])] = (int(fields[3]), float(fields[4]))
                elif tag == "MAPREVIEW_LANDMARK":
                    radii[int(fields[2])] = float(fields[3])
                elif tag == "MAPREVIEW_TIE":
                    ties.append((n, *(int(x) for x in fields[2:6])))
                    if len(fields) < 6:
                        raise IndexError(tag)
                elif tag == "MAPREVIEW_LOOP":
                    evidence.append(
                        (
                            int(fields[2]),
                            int(fields[3]),
                            int(fields[4]),
                            float(fields[5]),
                            bool(int(fields[6])),
                        )
                    )
            except (IndexError, ValueError) as exc:
                raise fail(n, f"malformed {tag} comment") from exc
            continue
        tag, rest = fields[0], fields[1:]
        if tag in ("VERTEX_SE2", "VERTEX_XY"):
            if not rest:
                raise fail(n, f"{tag} without an id")
            try:
                vid = int(rest[0])
            except ValueError as exc:
                raise fail(n, f"{tag}: id {rest[0]!r} is not an integer") from exc
            if vid in poses or vid in points:
                raise fail(n, f"vertex id {vid} defined twice")
            vals = numbers(n, rest[1:], 3 if tag == "VERTEX_SE2" else 2, tag)
            (poses if tag == "VERTEX_SE2" else points)[vid] = vals
        elif tag in ("EDGE_SE2", "EDGE_SE2_XY"):
            dim = 3 if tag == "EDGE_SE2" else 2
            n_info = dim * (dim + 1) // 2
            if len(rest) != 2 + dim + n_info:
                raise fail(n, f"{tag} needs {2 + dim + n_info} fields, found {len(rest)}")
            try:
                a, b = int(rest[0]), int(rest[1])
            except ValueError as exc:
                raise fail(n, f"{tag}: vertex ids must be integers") from exc
            vals = numbers(n, rest[2:], dim + n_info, tag)
            edge = _Edge(n, a, b, vals[:dim], info_to_cov(n, vals[dim:], dim))
            if tag == "EDGE_SE2":
                edges.append(edge)
            else:
                obs.append(edge)
        elif tag in ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"):
            raise fail(n, f"{tag} is a 3D element", "mapreview reviews planar (SE2) graphs only")
        elif tag in ("FIX", "PARAMS_SE2OFFSET"):
            continue  # gauge and sensor-offset lines carry nothing the review needs
        else:
            raise fail(
                n, f"unknown tag {tag!r}", "expected VERTEX_SE2, VERTEX_XY, EDGE_SE2 or EDGE_SE2_XY"
            )
    if not poses:
        raise LogError(
            path, "no VERTEX_SE2 line: not a 2D pose graph", "export the graph in g2o SE2 format"
        )

    pose_ids = sorted(poses)
    index = {vid: k for k, vid in enumerate(pose_ids)}
    lm_ids = sorted(points)
    lm_index = {vid: k for k, vid in enumerate(lm_ids)}
    initial = np.array([poses[v] for v in pose_ids])

    odom: dict[int, _Edge] = {}
    loop_edges: list[_Edge] = []
    pending = list(evidence)
    for e in edges:
        for v in (e.a, e.b):
            if v not in index:
                raise fail(e.line, f"EDGE_SE2 refers to pose vertex {v}, which is not defined")
        a, b = index[e.a], index[e.b]
        if a == b:
            raise fail(e.line, "EDGE_SE2 from a pose to itself")
        if a > b:  # keep i < j: invert the measurement (and its covariance, by the adjoint)
            meas = inverse(e.meas)
            e = _Edge(e.line, e.b, e.a, meas, _invert_cov(e.meas, e.cov), e.evidence)
            a, b = b, a
        if b == a + 1 and a not in odom:
            odom[a] = e
        else:
            # evidence lines are written in loop order with the file's vertex ids
            if pending and pending[0][:2] == (e.a, e.b):
                e.evidence = pending.pop(0)
            loop_edges.append(e)
    o_from = np.array(sorted(odom), dtype=np.int64)
    stamp_ns = np.array(
        [stamps.get(v, (k * DEFAULT_STEP_NS, 0.0))[0] for k, v in enumerate(pose_ids)],
        dtype=np.int64,
    )
    z_m = np.array([stamps.get(v, (0, 0.0))[1] for v in pose_ids], dtype=float)
    loops = []
    for cid, e in enumerate(loop_edges):
        i, j = index[e.a], index[e.b]
        ev = e.evidence if e.evidence is not None and e.evidence[:2] == (e.a, e.b) else None
        loops.append(
            LoopCandidate(
                id=cid,
                i=i,
                j=j,
                stamp_i_ns=int(stamp_ns[i]),
                stamp_j_ns=int(stamp_ns[j]),
                rel_pose=np.asarray(e.meas, float),
                cov=e.cov,
                matches=np.zeros((0, 2), dtype=np.int64),
                inliers=ev[2] if ev else 0,
                rmse_m=ev[3] if ev else float("nan"),
                odom_disagreement=odom_disagreement(e.meas, relative(initial[i], initial[j])),
                injected=ev[4] if ev else False,
            )
        )
    obs_pose, obs_lm = [], []
    for e in obs:
        if e.a not in index:
            raise fail(e.line, f"EDGE_SE2_XY refers to pose vertex {e.a}, which is not defined")
        if e.b not in lm_index:
            raise fail(
                e.line, f"EDGE_SE2_XY refers to landmark vertex {e.b}, which is not a VERTEX_XY"
            )
        obs_pose.append(index[e.a])
        obs_lm.append(lm_index[e.b])
    tie_rows = []
    for line, i, j, a, b in ties:
        if i not in index or j not in index or a not in lm_index or b not in lm_index:
            raise fail(line, "MAPREVIEW_TIE refers to a vertex that is not defined")
        tie_rows.append((index[i], index[j], lm_index[a], lm_index[b]))
    return PoseGraph(
        stamp_ns=stamp_ns,
        initial=initial,
        z_m=z_m,
        odom_from=o_from,
        odom_to=o_from + 1,
        odom_rel=np.array([odom[a].meas for a in o_from]).reshape(-1, 3),
        odom_cov=np.array([odom[a].cov for a in o_from]).reshape(-1, 3, 3),
        landmark_xy=np.array([points[v] for v in lm_ids]).reshape(-1, 2),
        landmark_radius_m=np.array([radii.get(v, float("nan")) for v in lm_ids], dtype=float),
        obs_pose=np.array(obs_pose, dtype=np.int64),
        obs_landmark=np.array(obs_lm, dtype=np.int64),
        obs_xy=np.array([e.meas for e in obs]).reshape(-1, 2),
        obs_cov=np.array([e.cov for e in obs]).reshape(-1, 2, 2),
        loops=tuple(loops),
        loop_landmark_ties=np.array(tie_rows, dtype=np.int64).reshape(-1, 4),
    )


def _invert_cov(meas: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance of ``meas⁻¹`` given that of ``meas`` (right-perturbation convention):
    ``(T Exp(ξ))⁻¹ = T⁻¹ Exp(-Ad_T ξ)``, so the covariance maps by the adjoint of ``T``."""
    c, s = np.cos(meas[2]), np.sin(meas[2])
    ad = np.array([[c, -s, meas[1]], [s, c, -meas[0]], [0.0, 0.0, 1.0]])
    return ad @ cov @ ad.T
