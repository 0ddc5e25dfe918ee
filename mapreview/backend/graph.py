"""Building the pose graph from the front-end's result: pure data, no optimizer.

Nodes are the keyframes (``Pose2`` with the height carried alongside), odometry edges keep the
front-end's covariances, tree landmarks come from associating the keyframes' tree features
(:mod:`mapreview.backend.landmarks`) and loop candidates from :func:`detect_loops`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from mapreview.backend.covariance import sanitize_covariance
from mapreview.backend.landmarks import LandmarkTracks, associate_landmarks
from mapreview.backend.loops import detect_loops
from mapreview.backend.scanloops import detect_scan_loops
from mapreview.config import BackendConfig
from mapreview.errors import SolverError
from mapreview.types import Decision, FrontEnd, LoopCandidate, PoseGraph

log = logging.getLogger(__name__)


def build_graph(
    frontend: FrontEnd,
    config: BackendConfig | None = None,
    *,
    scans: Sequence[np.ndarray] | None = None,
) -> PoseGraph:
    """The pose graph of one flight.

    Nodes: one per keyframe, initial pose ``frontend.poses`` (world ENU, ``(K, 3)``) and height
    ``frontend.z_m``. Odometry: keyframe ``k`` → ``k+1`` with ``frontend.odom_rel`` and its
    covariance. Landmarks (when ``config.use_landmarks``): trees tracked across keyframes, each
    observation a body-frame position with its covariance. Loops: verified candidates of
    :func:`mapreview.backend.loops.detect_loops`, each with its evidence; with ``scans`` (one
    ``(N, 2)`` array of body-frame scan points per keyframe, e.g. from
    :func:`mapreview.maps.project.scan_points_body`) also the scan-verified ones of
    :func:`mapreview.backend.scanloops.detect_scan_loops` for the query keyframes that closed
    no tree loop (their ``matches`` are empty).
    """
    config = config or BackendConfig()
    k = len(frontend)
    if k == 0:
        raise SolverError("the front-end produced no keyframes: nothing to optimize")
    if frontend.odom_rel.shape != (k - 1, 3) or frontend.odom_cov.shape != (k - 1, 3, 3):
        raise SolverError(
            f"front-end odometry has shape {frontend.odom_rel.shape}/{frontend.odom_cov.shape} "
            f"for {k} keyframes; expected ({k - 1}, 3)/({k - 1}, 3, 3)"
        )
    idx = np.arange(k - 1)
    if config.use_landmarks:
        lm = associate_landmarks(frontend, config)
    else:
        lm = None
    loops = detect_loops(frontend, config)
    if scans is not None:
        found = {lp.j for lp in loops}
        more = detect_scan_loops(frontend, scans, config, skip=found, first_id=len(loops))
        loops = tuple(sorted(loops + more, key=lambda lp: (lp.j, lp.i)))
        loops = tuple(replace(lp, id=n) for n, lp in enumerate(loops))
    graph = PoseGraph(
        stamp_ns=np.asarray(frontend.stamp_ns, dtype=np.int64).copy(),
        initial=np.asarray(frontend.poses, dtype=float).copy(),
        z_m=np.asarray(frontend.z_m, dtype=float).copy(),
        odom_from=idx.copy(),
        odom_to=idx + 1,
        odom_rel=np.asarray(frontend.odom_rel, dtype=float).copy(),
        odom_cov=sanitize_covariance(frontend.odom_cov),
        landmark_xy=lm.xy_m if lm else np.zeros((0, 2)),
        landmark_radius_m=lm.radius_m if lm else np.zeros(0),
        obs_pose=lm.obs_pose if lm else np.zeros(0, dtype=np.int64),
        obs_landmark=lm.obs_landmark if lm else np.zeros(0, dtype=np.int64),
        obs_xy=lm.obs_xy if lm else np.zeros((0, 2)),
        obs_cov=lm.obs_cov if lm else np.zeros((0, 2, 2)),
        loops=loops,
        loop_landmark_ties=loop_landmark_ties(lm, loops) if lm and config.loop_landmark_ties
        else np.zeros((0, 4), dtype=np.int64),
    )
    log.info(
        "graph: %d poses, %d landmarks (%d observations), %d loop candidates, %d landmark ties",
        graph.n_poses,
        len(graph.landmark_xy),
        len(graph.obs_pose),
        len(graph.loops),
        len(graph.loop_landmark_ties),
    )
    return graph


def loop_landmark_ties(lm: LandmarkTracks, loops: tuple[LoopCandidate, ...]) -> np.ndarray:
    """``(T, 4)`` rows ``(i, j, a, b)``: loop ``i``–``j`` matched feature ``fi`` of keyframe
    ``i`` with ``fj`` of ``j`` (``LoopCandidate.matches``), and those observations belong to
    landmarks ``a != b`` — one stem that the tracker made into two landmarks on two passes.
    Matches whose feature joined no landmark (a track too short) tie nothing."""
    owner = {
        (int(k), int(f)): int(m)
        for k, f, m in zip(lm.obs_pose, lm.obs_feature, lm.obs_landmark, strict=True)
    }
    rows: set[tuple[int, int, int, int]] = set()
    for lp in loops:
        for fi, fj in np.asarray(lp.matches, dtype=np.int64).reshape(-1, 2):
            a, b = owner.get((lp.i, int(fi))), owner.get((lp.j, int(fj)))
            if a is not None and b is not None and a != b:
                rows.add((lp.i, lp.j, a, b))
    if not rows:
        return np.zeros((0, 4), dtype=np.int64)
    return np.array(sorted(rows), dtype=np.int64)


def with_loops(graph: PoseGraph, loops: tuple[Any, ...]) -> PoseGraph:
    """A copy of ``graph`` with another set of loop candidates (e.g. injected ones)."""
    from dataclasses import replace

    return replace(graph, loops=tuple(loops))


#: the reviewer's word on two landmarks, ``(a, b)`` with ``a < b``: accepted = one stem
#: (merged), rejected = two stems (split apart)
LandmarkLinks = Mapping[tuple[int, int], Decision]


def stem_labels(n: int, ties: Iterable[tuple[int, int]], links: LandmarkLinks | None = None) -> np.ndarray:
    """``(n,)`` stem of each of ``n`` landmarks, numbered by their smallest landmark index.

    The reviewer's merges (``links`` accepted) join their two landmarks whatever else says;
    then each tie ``(a, b)`` (two landmarks of one stem on two passes, of a loop in the solve)
    joins theirs unless the joined stem would hold the two landmarks of a split (``links``
    rejected) — so a split keeps its landmark apart from the other one's whole stem, however
    many ties lead there. Ties are taken in sorted order."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    merged = sorted((min(a, b), max(a, b)) for (a, b), d in (links or {}).items() if Decision(d) is Decision.ACCEPTED)
    apart = [(int(a), int(b)) for (a, b), d in (links or {}).items() if Decision(d) is Decision.REJECTED]
    for a, b in merged:
        if 0 <= a < n and 0 <= b < n:
            parent[find(b)] = find(a)
    for a, b in sorted((min(int(x), int(y)), max(int(x), int(y))) for x, y in ties):
        if not (0 <= a < n and 0 <= b < n):
            continue
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        if any({find(x), find(y)} == {ra, rb} for x, y in apart if 0 <= x < n and 0 <= y < n):
            continue
        parent[rb] = ra
    root = np.array([find(i) for i in range(n)], dtype=np.int64)
    first = np.full(n, n, dtype=np.int64)
    np.minimum.at(first, root, np.arange(n))
    return first[root] if n else np.zeros(0, dtype=np.int64)


def landmark_groups(graph: PoseGraph, loop_weight: np.ndarray, links: LandmarkLinks | None = None) -> np.ndarray:
    """``(L,)`` group of each landmark: landmarks tied by a loop that is in the solution
    (``loop_weight`` ``(C,)`` > 0.5, in ``graph.loops`` order, e.g. ``Solution.loop_weight``)
    share a group, and so do those the reviewer merged; a split keeps its two landmarks in
    two groups (:func:`stem_labels`). Groups are numbered by their smallest landmark index;
    untied landmarks are their own. This is one stem per group, for inventories that should
    list a tree once."""
    n = len(graph.landmark_xy)
    ties = np.asarray(graph.loop_landmark_ties, dtype=np.int64).reshape(-1, 4)
    weight = np.asarray(loop_weight, dtype=float).reshape(-1)
    if weight.shape[0] != len(graph.loops):
        raise SolverError(
            f"{weight.shape[0]} loop weights for {len(graph.loops)} loop candidates"
        )
    active = {(lp.i, lp.j) for lp, w in zip(graph.loops, weight, strict=True) if w > 0.5}
    keep = np.array([(int(i), int(j)) in active for i, j in ties[:, :2]], dtype=bool)
    ties = ties[keep] if len(ties) else ties
    return stem_labels(n, [(int(a), int(b)) for a, b in ties[:, 2:4]], links)


#: standard deviations of a rejected odometry edge's stand-in: this much plus the predicted
#: motion itself (x, y in metres, yaw in radians), so the stand-in keeps the graph connected
#: while any other evidence (landmarks, loops) outweighs it
ODOM_FALLBACK_SIGMAS = (0.5, 0.5, 0.2)


def odometry_fallback(graph: PoseGraph, edges: Iterable[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{edge: (rel, cov)}``: for each rejected odometry edge the constant-velocity
    prediction — the rates of the nearest edges before and after it that are not rejected
    (their mean), times this edge's duration — with a wide covariance
    (:data:`ODOM_FALLBACK_SIGMAS` plus the predicted motion). No motion when no edge is left."""
    rejected = {int(e) for e in edges}
    n = len(graph.odom_rel)
    stamps = np.asarray(graph.stamp_ns, dtype=np.int64)
    dt = np.maximum((stamps[np.asarray(graph.odom_to)] - stamps[np.asarray(graph.odom_from)]) * 1e-9, 1e-6)
    rates = np.asarray(graph.odom_rel, dtype=float) / dt[:, None]
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for e in sorted(rejected):
        if not 0 <= e < n:
            raise SolverError(f"odometry edge {e} out of range 0..{n - 1}")
        near = [k for k in (_nearest(e, -1, n, rejected), _nearest(e, 1, n, rejected)) if k is not None]
        rel = rates[near].mean(axis=0) * dt[e] if near else np.zeros(3)
        sig = np.asarray(ODOM_FALLBACK_SIGMAS, dtype=float) + np.abs(rel)
        out[e] = (rel, np.diag(sig**2))
    return out


def _nearest(e: int, step: int, n: int, rejected: set[int]) -> int | None:
    k = e + step
    while 0 <= k < n:
        if k not in rejected:
            return k
        k += step
    return None
