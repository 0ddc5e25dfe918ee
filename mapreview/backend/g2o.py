"""Pose graphs in g2o's text format, so that graphs from other tools can be reviewed and ours read
by g2o, GTSAM (``readG2o``), evo or others.

Lines written and read::

    VERTEX_SE2    id x y theta
    VERTEX_XY     id x y                                    (tree landmarks)
    EDGE_SE2      i j dx dy dtheta  I11 I12 I13 I22 I23 I33  (upper triangle of the information)
    EDGE_SE2_XY   i l dx dy  I11 I12 I22                      (tree seen from pose i, body frame)

Pose vertices are numbered ``0..K-1`` and landmarks ``K..K+L-1`` (g2o has one id space).

Also read: TORO's older lines (``VERTEX2`` as ``VERTEX_SE2``; ``EDGE2 i j dx dy dtheta I11 I12
I22 I33 I13 I23``, TORO's information order — GTSAM's ``load2D`` with ``NoiseFormatTORO`` reads
them the same way; files whose ``EDGE2`` information is singular in TORO's order but positive
definite in g2o's, such as GTSAM's ``w20000.txt``, are read in g2o's order and the graph's
``notes`` say so). ``EQUIV``, ``BR``, ``LANDMARK`` and ``LANDMARK2`` lines are skipped with a
note; ``FIX`` and ``PARAMS_SE2OFFSET`` silently.

**Files with edges only** (SE-Sync's and Vertigo's data are published that way): the poses are
the ids the edges name, and the initial estimate is composed from pose 0 (at the origin) along
the odometry chain when every pose has its edge to the next, else along a spanning tree of the
edges that takes every odometry edge and as few loop edges as bridge the gaps (each
unconnected part starting at the origin). Landmarks without ``VERTEX_XY`` lines start where their
first ``EDGE_SE2_XY`` puts them. ``PoseGraph.notes`` says which was done (it is also logged).
GTSAM's ``readG2o`` composes such files edge by edge in file order; on a whole chain both give
the same poses.

**Speed.** Each tag's lines are parsed in one NumPy call; only when that fails are the lines
checked one by one, so the error still names the line (``bench/bench_g2o.py``).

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

import logging
import math
import warnings
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapreview.errors import ExportError, LogError
from mapreview.geometry import inverse, relative, wrap_angle
from mapreview.types import LoopCandidate, PoseGraph, Solution

log = logging.getLogger(__name__)

DEFAULT_STEP_NS = 100_000_000


def _upper(info: np.ndarray) -> list[float]:
    n = info.shape[0]
    return [float(info[r, c]) for r in range(n) for c in range(r, n)]


def _upper_all(cov: np.ndarray, n: int) -> list[list[float]]:
    """:func:`_upper` of the inverse of every ``(n, n)`` covariance, inverted in one call."""
    cov = np.asarray(cov, dtype=float).reshape(-1, n, n)
    if cov.shape[0] == 0:
        return []
    r, c = np.triu_indices(n)
    return np.linalg.inv(cov)[:, r, c].tolist()


def _fmt(values: Iterable[float]) -> str:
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
    for i, j, rel, info in zip(
        graph.odom_from, graph.odom_to, np.asarray(graph.odom_rel).tolist(), _upper_all(graph.odom_cov, 3), strict=True
    ):
        lines.append(f"EDGE_SE2 {int(i)} {int(j)} {_fmt(rel)} {_fmt(info)}")
    for lp in graph.loops:
        lines.append(
            f"EDGE_SE2 {lp.i} {lp.j} {_fmt(lp.rel_pose)} {_fmt(_upper(np.linalg.inv(lp.cov)))}"
        )
        extras.append(
            f"# MAPREVIEW_LOOP {lp.i} {lp.j} {lp.inliers} {float(lp.rmse_m):.17g} {int(lp.injected)}"
        )
    for i, j, a, b in np.asarray(graph.loop_landmark_ties, dtype=np.int64).reshape(-1, 4):
        extras.append(f"# MAPREVIEW_TIE {int(i)} {int(j)} {k + int(a)} {k + int(b)}")
    for p, lm, xy, info in zip(
        np.asarray(graph.obs_pose).tolist(), np.asarray(graph.obs_landmark).tolist(), np.asarray(graph.obs_xy).tolist(), _upper_all(graph.obs_cov, 2), strict=True
    ):
        lines.append(f"EDGE_SE2_XY {int(p)} {k + int(lm)} {_fmt(xy)} {_fmt(info)}")
    # the extras go last: GTSAM's readG2o stops reading edges at the first comment line
    lines += extras
    try:
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise ExportError(f"{path}: cannot write the g2o file ({exc.strerror})") from exc


# --------------------------------------------------------------------------------------------
# reading

# fields after the tag: ids first, then numbers
_WIDTH = {
    "VERTEX_SE2": (1, 3),
    "VERTEX2": (1, 3),
    "VERTEX_XY": (1, 2),
    "EDGE_SE2": (2, 9),
    "EDGE2": (2, 9),
    "EDGE_SE2_XY": (2, 5),
}
_3D_TAGS = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "VERTEX3", "EDGE3")
_IGNORED_TAGS = ("FIX", "PARAMS_SE2OFFSET")  # gauge and sensor offsets: nothing the review needs
# lines skipped with a note (GTSAM skips EQUIV and LANDMARK2 too; it reads BR and LANDMARK as
# bearing-range factors, which mapreview's graphs have no place for)
_NOT_READ_TAGS = {
    "EQUIV": "TORO vertex equivalences",
    "BR": "bearing-range landmark observations",
    "LANDMARK": "landmark observations",
    "LANDMARK2": "landmark observations",
}
# TORO's EDGE2 information order (inf_ff inf_fs inf_ss inf_rr inf_fr inf_sr) as indices into
# g2o's (I11 I12 I13 I22 I23 I33): g2o[k] = toro[_TORO_TO_G2O[k]]
_KNOWN_TAGS = frozenset([*_WIDTH, *_3D_TAGS, *_IGNORED_TAGS, *_NOT_READ_TAGS])
_TORO_TO_G2O = np.array([0, 1, 4, 2, 5, 3])
_NO_MATCHES = np.zeros((0, 2), dtype=np.int64)


class _Rows:
    """The 0-based line numbers of one tag's lines, found on first use (by error messages)."""

    def __init__(self, reader: _Reader, tag: str, n: int) -> None:
        self.reader, self.tag, self.n = reader, tag, n

    def __len__(self) -> int:
        return self.n

    def all(self) -> np.ndarray:
        return self.reader.rows_of(self.tag)

    def __getitem__(self, k: Any) -> Any:
        return self.all()[k]


class _Reader:
    """One g2o/TORO file as lines with their tags; each tag's numbers are parsed in one go."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.text = text
        self.lines = text.splitlines()
        heads = [line.partition(" ")[0] for line in self.lines]
        known = _KNOWN_TAGS
        # lines with leading blanks or tabs (and blank lines) are normalised to "TAG f f f"
        for n, head in enumerate(heads):
            if head not in known and not head.startswith("#"):
                self.lines[n] = " ".join(self.lines[n].split())
                heads[n] = self.lines[n].partition(" ")[0]
        self.heads = ["#" if h.startswith("#") else h for h in heads] if "#" in text else heads
        self.counts = Counter(self.heads)
        self.counts.pop("", None)
        self.notes: list[str] = []

    def rows_of(self, tag: str) -> np.ndarray:
        """0-based numbers of the lines of ``tag``."""
        return np.array([n for n, h in enumerate(self.heads) if h == tag], dtype=np.int64)

    def fail(self, row: int, problem: str, remedy: str = "") -> LogError:
        """Error at 0-based line ``row``."""
        return LogError(self.path, f"line {row + 1}: {problem}", remedy or "fix or remove the line")

    def note(self, text: str) -> None:
        log.info("%s: %s", self.path, text)
        self.notes.append(text)

    def table(self, tag: str) -> tuple[_Rows, np.ndarray, np.ndarray]:
        """The lines of ``tag``: ``(rows, ids (N, n_ids) int64, numbers (N, n_num))``.

        Parsed in one pass over the joined lines; when that fails, the lines are checked one by
        one to name the bad one."""
        n_ids, n_num = _WIDTH[tag]
        n = self.counts.get(tag, 0)
        rows = _Rows(self, tag, n)
        width = n_ids + n_num
        if n == 0:
            return rows, np.zeros((0, n_ids), np.int64), np.zeros((0, n_num))
        k = len(tag)
        body = "\n".join(
            [line[k:] for line, h in zip(self.lines, self.heads, strict=True) if h == tag]
        )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                vals = np.fromstring(body, sep=" ")
        except (ValueError, DeprecationWarning):
            vals = None
        if vals is None or vals.size != n * width:
            vals = self._check_lines(tag, rows.all())
        vals = vals.reshape(-1, width)
        ids_f = vals[:, :n_ids]
        ids = ids_f.astype(np.int64)
        if not (ids == ids_f).all():
            vals = self._check_lines(tag, rows.all()).reshape(-1, width)  # names the line
            ids = vals[:, :n_ids].astype(np.int64)
        nums = vals[:, n_ids:]
        bad = ~np.isfinite(nums).all(axis=1)
        if bad.any():
            raise self.fail(int(rows[np.argmax(bad)]), f"{tag}: non-finite value")
        return rows, ids, nums

    def _check_lines(self, tag: str, rows: np.ndarray) -> np.ndarray:
        """Parse ``tag``'s lines one by one, raising at the first malformed one."""
        n_ids, n_num = _WIDTH[tag]
        out = []
        for r in rows.tolist():
            rest = self.lines[r].split()[1:]
            if n_ids == 1:  # vertices: the id, then the numbers
                if not rest:
                    raise self.fail(r, f"{tag} without an id")
                try:
                    int(rest[0])
                except ValueError as exc:
                    raise self.fail(r, f"{tag}: id {rest[0]!r} is not an integer") from exc
                if len(rest) != 1 + n_num:
                    raise self.fail(r, f"{tag} needs {n_num} numbers, found {len(rest) - 1}")
            else:
                if len(rest) != n_ids + n_num:
                    raise self.fail(r, f"{tag} needs {n_ids + n_num} fields, found {len(rest)}")
                try:
                    [int(f) for f in rest[:n_ids]]
                except ValueError as exc:
                    raise self.fail(r, f"{tag}: vertex ids must be integers") from exc
            try:
                nums = [float(f) for f in rest[n_ids:]]
            except ValueError as exc:
                raise self.fail(r, f"{tag}: not a number ({exc})") from exc
            out.append([float(int(f)) for f in rest[:n_ids]] + nums)
        return np.array(out, dtype=float)


def _positive_definite(upper: np.ndarray, dim: int) -> np.ndarray:
    """Per row of ``upper`` (g2o's upper-triangle order): is the matrix positive definite
    (Sylvester's criterion on the leading minors)."""
    if dim == 2:
        a, b, d = upper.T
        return (a > 0) & (a * d - b * b > 0)
    a, b, c, d, e, f = upper.T
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return (a > 0) & (m2 > 0) & (det > 0)


def _covariances(upper: np.ndarray, dim: int) -> np.ndarray:
    """``(N, dim, dim)`` inverses of the positive definite information matrices given by their
    upper triangles (closed form by the adjugate: several times faster than ``np.linalg.inv``
    on a stack of small matrices)."""
    out = np.empty((len(upper), dim, dim))
    if dim == 2:
        a, b, d = upper.T
        det = a * d - b * b
        out[:, 0, 0], out[:, 1, 1] = d / det, a / det
        out[:, 0, 1] = out[:, 1, 0] = -b / det
        return out
    a, b, c, d, e, f = upper.T
    m00, m01, m02 = d * f - e * e, c * e - b * f, b * e - c * d
    m11, m12, m22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * m00 + b * m01 + c * m02
    for (i, j), m in zip(
        ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), (m00, m01, m02, m11, m12, m22), strict=True
    ):
        out[:, i, j] = out[:, j, i] = m / det
    return out


def read_g2o(path: str | Path) -> PoseGraph:
    """Read a 2D g2o (or TORO) file into a :class:`PoseGraph` (see the module docstring).

    Files that carry only edges get their initial poses composed from the edges, and the
    returned graph's ``notes`` say how (also logged). Raises :class:`~mapreview.errors.LogError`
    naming the file and line for malformed input. Unknown tags are errors too, except 3D ones,
    which get a specific message.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not a text file"
        raise LogError(path, f"cannot read the g2o file ({reason})", "check the path") from exc
    rd = _Reader(path, text)
    _check_tags(rd)
    pv_ids, pv_xyt, lv_ids, lv_xy = _vertices(rd)
    e = _pose_edges(rd)
    o_rows, o_ids, o_nums = rd.table("EDGE_SE2_XY")
    bad = ~_positive_definite(o_nums[:, 2:], 2)
    if bad.any():
        raise rd.fail(int(o_rows[np.argmax(bad)]), "information matrix is not positive definite")

    # ---- which ids are poses
    has_vertices = len(pv_ids) > 0
    initial: np.ndarray | None
    if has_vertices:
        sort = np.argsort(pv_ids, kind="stable")
        pose_ids = pv_ids[sort]
        initial = pv_xyt[sort]
    else:
        pose_ids = np.unique(np.concatenate([e.ends.ravel(), o_ids[:, 0]]))
        if pose_ids.size == 0:
            raise LogError(
                path,
                "no VERTEX_SE2 or EDGE_SE2 line: not a 2D pose graph",
                "export the graph in g2o SE2 format",
            )
        initial = None
    lm_ids = np.sort(lv_ids)
    ia, ib, odom, loop_e = _order_pose_edges(rd, e, pose_ids, lm_ids, has_vertices)
    k_poses = len(pose_ids)
    if initial is None:
        initial = _initial_from_edges(rd, k_poses, ia, ib, e.meas, odom)
    op, ol, lm_ids, lm_xy = _landmarks(rd, o_rows, o_ids, o_nums, pose_ids, lv_ids, lv_xy, lm_ids, initial)

    # ---- mapreview's comment extras
    stamps, radii, evidence, ties = _extras(rd)
    stamp_ns, z_m, lm_radius = _stamps_and_radii(stamps, radii, pose_ids, lm_ids)
    loops = _loops(e, ia, ib, loop_e, initial, stamp_ns, evidence)
    tie_rows = _ties(rd, ties, pose_ids, lm_ids)
    return PoseGraph(
        stamp_ns=stamp_ns,
        initial=np.ascontiguousarray(initial, dtype=float),
        z_m=z_m,
        odom_from=ia[odom].astype(np.int64),
        odom_to=ib[odom].astype(np.int64),
        odom_rel=e.meas[odom].reshape(-1, 3),
        odom_cov=e.cov[odom].reshape(-1, 3, 3),
        landmark_xy=np.asarray(lm_xy, float).reshape(-1, 2),
        landmark_radius_m=lm_radius,
        obs_pose=np.asarray(op, dtype=np.int64),
        obs_landmark=np.asarray(ol, dtype=np.int64),
        obs_xy=o_nums[:, :2].reshape(-1, 2),
        obs_cov=_covariances(o_nums[:, 2:], 2).reshape(-1, 2, 2),
        loops=loops,
        loop_landmark_ties=np.array(tie_rows, dtype=np.int64).reshape(-1, 4),
        notes=tuple(rd.notes),
    )


def _lookup(ids: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of ``ids`` in the sorted ``table``, and which are there."""
    if len(table) == 0:
        return np.zeros(ids.shape, np.int64), np.zeros(ids.shape, bool)
    k = np.minimum(np.searchsorted(table, ids), len(table) - 1)
    return k, table[k] == ids


def _stamps_and_radii(
    stamps: list[tuple[int, int, float]], radii: list[tuple[int, float]], pose_ids: np.ndarray, lm_ids: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pose its stamp (``DEFAULT_STEP_NS`` apart when the file has none) and height, per
    landmark its radius (NaN when unknown), from mapreview's comments."""
    k_poses = len(pose_ids)
    stamp_ns = np.arange(k_poses, dtype=np.int64) * DEFAULT_STEP_NS
    z_m = np.zeros(k_poses)
    if stamps:
        sid = np.array([s[0] for s in stamps], dtype=np.int64)
        k, found = _lookup(sid, pose_ids)
        stamp_ns[k[found]] = np.array([s[1] for s in stamps], dtype=np.int64)[found]
        z_m[k[found]] = np.array([s[2] for s in stamps], dtype=float)[found]
    lm_radius = np.full(len(lm_ids), float("nan"))
    if radii:
        rid = np.array([s[0] for s in radii], dtype=np.int64)
        k, found = _lookup(rid, lm_ids)
        lm_radius[k[found]] = np.array([s[1] for s in radii], dtype=float)[found]
    return stamp_ns, z_m, lm_radius


def _ties(rd: _Reader, ties: list[tuple[int, int, int, int, int]], pose_ids: np.ndarray, lm_ids: np.ndarray) -> list[tuple[int, int, int, int]]:
    """mapreview's loop-landmark ties as (pose, pose, landmark, landmark) indices."""
    tie_rows = []
    for line, i, j, a, b in ties:
        (ki, kj), fp = _lookup(np.array([i, j]), pose_ids)
        (ka, kb), fl = _lookup(np.array([a, b]), lm_ids)
        if not (fp.all() and fl.all()):
            raise rd.fail(line, "MAPREVIEW_TIE refers to a vertex that is not defined")
        tie_rows.append((int(ki), int(kj), int(ka), int(kb)))
    return tie_rows


def _check_tags(rd: _Reader) -> None:
    """3D and unknown tags are errors; the tags that are not read get a note."""
    for tag in rd.counts:
        if tag in _3D_TAGS:
            raise rd.fail(
                int(rd.rows_of(tag)[0]),
                f"{tag} is a 3D element",
                "mapreview reviews planar (SE2) graphs only",
            )
    unknown = [
        int(rd.rows_of(tag)[0])
        for tag in rd.counts
        if not (tag == "#" or tag in _WIDTH or tag in _IGNORED_TAGS or tag in _NOT_READ_TAGS)
    ]
    if unknown:
        row = min(unknown)
        raise rd.fail(
            row,
            f"unknown tag {rd.lines[row].split()[0]!r}",
            "expected VERTEX_SE2, VERTEX_XY, EDGE_SE2 or EDGE_SE2_XY (or TORO's VERTEX2, EDGE2)",
        )
    for tag, what in _NOT_READ_TAGS.items():
        if tag in rd.counts:
            rd.note(f"{rd.counts[tag]} {tag} lines ({what}) are not read")


def _vertices(rd: _Reader) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pose vertices (ids, (x, y, θ)) and landmark vertices (ids, (x, y)); an id defined twice
    is an error at its second line."""
    vids, vnums = [], []
    for tag in ("VERTEX_SE2", "VERTEX2"):
        _, i, x = rd.table(tag)
        vids.append(i[:, 0])
        vnums.append(x)
    pv_ids, pv_xyt = np.concatenate(vids), np.concatenate(vnums)
    _, lv_ids, lv_xy = rd.table("VERTEX_XY")
    lv_ids = lv_ids[:, 0]
    all_ids = np.concatenate([pv_ids, lv_ids])
    if len(np.unique(all_ids)) < len(all_ids):  # name the first repeated definition
        all_rows = np.concatenate([rd.rows_of(t) for t in ("VERTEX_SE2", "VERTEX2", "VERTEX_XY")])
        by_line = np.argsort(all_rows, kind="stable")
        _, first = np.unique(all_ids[by_line], return_index=True)
        if len(first) < len(all_ids):
            dup = np.ones(len(all_ids), bool)
            dup[first] = False
            k = by_line[np.argmax(dup)]
            raise rd.fail(int(all_rows[k]), f"vertex id {int(all_ids[k])} defined twice")
    return pv_ids, pv_xyt, lv_ids, lv_xy


@dataclass
class _PoseEdges:
    """The pose edges (g2o's EDGE_SE2 and TORO's EDGE2) in file order: line ``rows``, ``tags``,
    vertex ids ``ends`` ``(E, 2)``, measurements ``meas`` ``(E, 3)``, covariances ``cov``
    ``(E, 3, 3)``."""

    rows: Any
    tags: np.ndarray
    ends: np.ndarray
    meas: np.ndarray
    cov: np.ndarray


def _pose_edges(rd: _Reader) -> _PoseEdges:
    """Both kinds of pose edge, their information checked positive definite (TORO's order, or
    g2o's when a file writes EDGE2 lines in it)."""
    e_rows, e_ids, e_nums = rd.table("EDGE_SE2")
    t_rows, t_ids, t_nums = rd.table("EDGE2")
    e_info = e_nums[:, 3:]
    bad = ~_positive_definite(e_info, 3)
    if bad.any():
        raise rd.fail(int(e_rows[np.argmax(bad)]), "information matrix is not positive definite")
    t_info = t_nums[:, 3:][:, _TORO_TO_G2O]
    bad = ~_positive_definite(t_info, 3)
    if bad.any():
        if _positive_definite(t_nums[:, 3:], 3).all():
            t_info = t_nums[:, 3:]
            rd.note(
                "the EDGE2 lines carry their information in g2o's order (I11 I12 I13 I22 I23 "
                "I33), not TORO's (I11 I12 I22 I33 I13 I23): read in g2o's order"
            )
        else:
            raise rd.fail(
                int(t_rows[np.argmax(bad)]),
                "information matrix is not positive definite "
                "(EDGE2 is TORO's order: I11 I12 I22 I33 I13 I23)",
            )
    rows: Any
    if len(e_rows) and len(t_rows):  # both kinds: their file order needs the line numbers
        rows = np.concatenate([e_rows.all(), t_rows.all()])
        order = np.argsort(rows, kind="stable")
        rows = rows[order]
    else:
        order = np.arange(len(e_rows) + len(t_rows))
        rows = e_rows if len(e_rows) else t_rows
    return _PoseEdges(
        rows=rows,
        tags=np.where(order < len(e_rows), "EDGE_SE2", "EDGE2"),
        ends=np.concatenate([e_ids, t_ids])[order],
        meas=np.concatenate([e_nums[:, :3], t_nums[:, :3]])[order],
        cov=_covariances(np.concatenate([e_info, t_info])[order], 3),
    )


def _order_pose_edges(
    rd: _Reader, e: _PoseEdges, pose_ids: np.ndarray, lm_ids: np.ndarray, has_vertices: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pose indices ``(ia, ib)`` of every edge with ``ia < ib`` (an edge written the other
    way is inverted in ``e``), the odometry edges (the first between a pose and the next) and
    the loops (every other edge). Edges to undefined poses, to landmarks or from a pose to
    itself are errors."""
    rows, tags = e.rows, e.tags
    idx, found = _lookup(e.ends, pose_ids)
    if not found.all():
        r = int(np.argmax(~found.all(axis=1)))
        v = int(e.ends[r][np.argmax(~found[r])])
        what = "which is a VERTEX_XY" if v in set(lm_ids.tolist()) else "which is not defined"
        raise rd.fail(int(rows[r]), f"{tags[r]} refers to pose vertex {v}, {what}")
    if len(lm_ids) and not has_vertices:
        clash = np.isin(e.ends, lm_ids).any(axis=1)
        if clash.any():
            r = int(np.argmax(clash))
            raise rd.fail(
                int(rows[r]), f"{tags[r]} refers to vertex {e.ends[r].tolist()}, a VERTEX_XY"
            )
    ia, ib = idx[:, 0], idx[:, 1]
    same = ia == ib
    if same.any():
        r = int(np.argmax(same))
        raise rd.fail(int(rows[r]), f"{tags[r]} from a pose to itself")
    # keep i < j: invert the measurement (and its covariance, by the adjoint)
    flip = ia > ib
    if flip.any():
        e.cov[flip] = _invert_cov(e.meas[flip], e.cov[flip])
        e.meas[flip] = inverse(e.meas[flip])
        ia, ib = np.where(flip, ib, ia), np.where(flip, ia, ib)
        e.ends = np.where(flip[:, None], e.ends[:, ::-1], e.ends)
    # the first edge between a pose and the next one is odometry, every other edge a loop
    consec = np.flatnonzero(ib == ia + 1)
    _, first = np.unique(ia[consec], return_index=True)
    odom = consec[first]  # sorted by ia
    is_loop = np.ones(len(ia), bool)
    is_loop[odom] = False
    return ia, ib, odom, np.flatnonzero(is_loop)


def _landmarks(
    rd: _Reader, o_rows: Any, o_ids: np.ndarray, o_nums: np.ndarray, pose_ids: np.ndarray, lv_ids: np.ndarray,
    lv_xy: np.ndarray, lm_ids: np.ndarray, initial: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The observations' pose and landmark indices, the landmark ids and their positions
    (the VERTEX_XY lines', else where each landmark's first observation puts it)."""
    if not len(o_ids):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), lm_ids, lv_xy[np.argsort(lv_ids, kind="stable")]
    op, found = _lookup(o_ids[:, 0], pose_ids)
    if not found.all():
        r = int(np.argmax(~found))
        raise rd.fail(
            int(o_rows[r]),
            f"EDGE_SE2_XY refers to pose vertex {int(o_ids[r, 0])}, which is not defined",
        )
    if len(lv_ids):
        ol, found = _lookup(o_ids[:, 1], lm_ids)
        if not found.all():
            r = int(np.argmax(~found))
            raise rd.fail(
                int(o_rows[r]),
                f"EDGE_SE2_XY refers to landmark vertex {int(o_ids[r, 1])}, "
                "which is not a VERTEX_XY",
            )
        return op, ol, lm_ids, lv_xy[np.argsort(lv_ids, kind="stable")]
    clash = np.isin(o_ids[:, 1], pose_ids)
    if clash.any():
        r = int(np.argmax(clash))
        raise rd.fail(
            int(o_rows[r]),
            f"EDGE_SE2_XY refers to landmark vertex {int(o_ids[r, 1])}, which is a pose",
        )
    lm_ids, first, ol = np.unique(o_ids[:, 1], return_index=True, return_inverse=True)
    lm_xy = _to_world(initial[op[first]], o_nums[first, :2])
    rd.note(
        f"the file has no VERTEX_XY lines: the {len(lm_ids)} landmarks start where "
        "their first observation puts them"
    )
    return op, ol, lm_ids, lm_xy


def _loops(
    e: _PoseEdges, ia: np.ndarray, ib: np.ndarray, loop_e: np.ndarray, initial: np.ndarray, stamp_ns: np.ndarray,
    evidence: list[tuple[Any, ...]],
) -> tuple[LoopCandidate, ...]:
    """The loop edges as candidates, with the evidence mapreview wrote for them (in loop
    order, with the file's vertex ids) and their disagreement with the initial poses."""
    ends, meas, cov = e.ends, e.meas, e.cov
    ev_of: dict[int, tuple[Any, ...]] = {}
    if evidence:
        pending = 0
        for k in loop_e.tolist():
            if pending < len(evidence) and evidence[pending][:2] == (
                int(ends[k, 0]),
                int(ends[k, 1]),
            ):
                ev_of[k] = evidence[pending]
                pending += 1
    li, lj = ia[loop_e], ib[loop_e]
    disagreement = meas[loop_e] - relative(initial[li], initial[lj])
    disagreement[:, 2] = wrap_angle(disagreement[:, 2])
    st = stamp_ns.tolist()
    nan = float("nan")
    # one comprehension over row views made in bulk: files such as w10000 have 54k loops
    rows = zip(li.tolist(), lj.tolist(), list(meas[loop_e]), list(cov[loop_e]), list(disagreement),
               strict=True)  # fmt: skip
    if ev_of:
        none = (0, 0, 0, nan, False)
        evs = [ev_of.get(k, none) for k in loop_e.tolist()]
        return tuple(
            LoopCandidate(cid, i, j, st[i], st[j], rel, c, _NO_MATCHES, v[2], v[3], dis, v[4])
            for cid, ((i, j, rel, c, dis), v) in enumerate(zip(rows, evs, strict=True))
        )  # fmt: skip
    return tuple(
        LoopCandidate(cid, i, j, st[i], st[j], rel, c, _NO_MATCHES, 0, nan, dis, False)
        for cid, (i, j, rel, c, dis) in enumerate(rows)
    )  # fmt: skip


def _to_world(poses: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``(N, 2)`` body-frame points ``xy`` seen from ``poses`` ``(N, 3)``, in the world."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack(
        [poses[:, 0] + c * xy[:, 0] - s * xy[:, 1], poses[:, 1] + s * xy[:, 0] + c * xy[:, 1]], -1
    )


def _initial_from_edges(
    rd: _Reader, k: int, ia: np.ndarray, ib: np.ndarray, meas: np.ndarray, odom: np.ndarray
) -> np.ndarray:
    """Initial poses of a file without vertices: the odometry chain composed from pose 0 when
    it is whole, else a spanning tree of the edges that takes every odometry edge and as few
    loop edges as bridge the gaps, composed outwards from the first pose of each part."""
    if len(odom) == k - 1:
        rel = meas[odom]  # odom is sorted by its first pose: rel[n] goes from pose n to n + 1
        yaw = np.concatenate([[0.0], np.cumsum(rel[:, 2])])
        c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
        step = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], -1)
        xy = np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])
        rd.note(
            f"the file has no VERTEX_SE2 lines: the initial poses are the odometry chain "
            f"composed from pose 0 ({k} poses)"
        )
        return np.column_stack([xy, wrap_angle(yaw)])

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

    # one link per pair of poses, odometry (weight 1) before loops (weight 2)
    weight = np.full(len(ia), 2.0)
    weight[odom] = 1.0
    key = ia.astype(np.int64) * k + ib
    order = np.lexsort((weight, key))
    uniq = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    tree = minimum_spanning_tree(
        coo_matrix((weight[uniq], (ia[uniq], ib[uniq])), shape=(k, k)).tocsr()
    )
    # a virtual root (index k) joined to the first pose of every part gives one BFS
    edges = tree.tocoo()
    labels = _components(k, edges.row, edges.col)
    _, roots = np.unique(labels, return_index=True)
    rows = np.concatenate([edges.row, np.full(len(roots), k)])
    cols = np.concatenate([edges.col, roots])
    full = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(k + 1, k + 1)).tocsr()
    bfs, pred = breadth_first_order(full, k, directed=False, return_predecessors=True)
    # the measurement from each pose's parent to it
    child = bfs[1:]
    parent = pred[child]
    inner = parent != k
    lo, hi = np.minimum(parent, child), np.maximum(parent, child)
    sorted_keys = key[uniq]
    pos = np.searchsorted(sorted_keys, lo * k + hi)
    edge = uniq[np.minimum(pos, len(uniq) - 1)]
    rel = np.zeros((len(child), 3))
    rel[inner] = meas[edge[inner]]
    backwards = inner & (ia[edge] != parent)
    rel[backwards] = inverse(rel[backwards])
    poses = np.zeros((k, 3))
    x, y, t = poses[:, 0].tolist(), poses[:, 1].tolist(), poses[:, 2].tolist()
    for c_, p_, (dx, dy, dt), ok in zip(
        child.tolist(), parent.tolist(), rel.tolist(), inner.tolist(), strict=True
    ):
        if ok:
            cs, sn = math.cos(t[p_]), math.sin(t[p_])
            x[c_] = x[p_] + cs * dx - sn * dy
            y[c_] = y[p_] + sn * dx + cs * dy
            t[c_] = t[p_] + dt
    n_bridges = int(np.sum(edges.data == 2.0))
    gaps = k - 1 - len(odom)
    text = (
        f"the file has no VERTEX_SE2 lines and its odometry chain has {gaps} gaps: the initial "
        f"poses are composed along a spanning tree of the edges (every odometry edge, "
        f"{n_bridges} loop edges bridging the gaps)"
    )
    if len(roots) > 1:
        text += (
            f"; the graph falls apart into {len(roots)} unconnected parts, each starting at the "
            "origin (its solution is not unique)"
        )
    rd.note(text)
    return np.column_stack([x, y, wrap_angle(np.array(t))])


def _components(k: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(k, k))
    return connected_components(graph, directed=False)[1]


def _extras(
    rd: _Reader,
) -> tuple[list[tuple[int, int, float]], list[tuple[int, float]], list[tuple[int, int, int, float, bool]], list[tuple[int, int, int, int, int]]]:
    """mapreview's trailing ``# MAPREVIEW_*`` comments: stamps ``(id, stamp_ns, z)``, radii
    ``(id, r)``, loop evidence ``(i, j, inliers, rmse, injected)`` and ties
    ``(row, i, j, a, b)``."""
    stamps: list[tuple[int, int, float]] = []
    radii: list[tuple[int, float]] = []
    evidence: list[tuple[int, int, int, float, bool]] = []
    ties: list[tuple[int, int, int, int, int]] = []
    if "#" not in rd.counts:
        return stamps, radii, evidence, ties
    for n, (line, head) in enumerate(zip(rd.lines, rd.heads, strict=True)):
        if head != "#" or "MAPREVIEW_" not in line:
            continue
        fields = line.replace("#", " ", 1).split()
        tag, args = fields[0], fields[1:]
        try:
            if tag == "MAPREVIEW_STAMP":
                stamps.append((int(args[0]), int(args[1]), float(args[2])))
            elif tag == "MAPREVIEW_LANDMARK":
                radii.append((int(args[0]), float(args[1])))
            elif tag == "MAPREVIEW_TIE":
                ties.append((n, int(args[0]), int(args[1]), int(args[2]), int(args[3])))
            elif tag == "MAPREVIEW_LOOP":
                evidence.append(
                    (int(args[0]), int(args[1]), int(args[2]), float(args[3]), bool(int(args[4])))
                )
        except (IndexError, ValueError) as exc:
            raise rd.fail(n, f"malformed {tag} comment") from exc
    return stamps, radii, evidence, ties


def _invert_cov(meas: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariances ``(N, 3, 3)`` of ``meas⁻¹`` given those of ``meas`` ``(N, 3)`` (right-
    perturbation convention): ``(T Exp(ξ))⁻¹ = T⁻¹ Exp(-Ad_T ξ)``, so each covariance maps by
    the adjoint of its ``T``."""
    c, s = np.cos(meas[:, 2]), np.sin(meas[:, 2])
    ad = np.zeros((len(meas), 3, 3))
    ad[:, 0, 0], ad[:, 0, 1], ad[:, 0, 2] = c, -s, meas[:, 1]
    ad[:, 1, 0], ad[:, 1, 1], ad[:, 1, 2] = s, c, -meas[:, 0]
    ad[:, 2, 2] = 1.0
    return ad @ cov @ np.transpose(ad, (0, 2, 1))
