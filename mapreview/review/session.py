"""The review session: decisions on loop closures, undo/redo, history and re-optimization.

A :class:`ReviewSession` ties one pose graph and its solver to a :class:`ReviewStore`. Every
decision is written to the store first (the acknowledgement), then the in-memory state follows
and the graph is re-optimized with the solver's warm start on a worker thread, so the caller
(a GUI callback) returns at once. Listeners registered with :meth:`ReviewSession.on_change`
hear about new decisions and new solutions; the web app redraws from them, so every browser
shows the same state. All public methods are thread-safe.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from mapreview.backend.graph import odometry_fallback
from mapreview.backend.loops import odom_disagreement
from mapreview.errors import MapReviewError, ReviewError
from mapreview.geometry import relative
from mapreview.review.store import (
    LandmarkRef,
    ManualLoop,
    ReviewEvent,
    ReviewStore,
    StampKey,
    StampSpan,
    StoredDecision,
    is_landmark_key,
    is_link_key,
    is_loop_key,
    is_odometry_key,
    landmark_spans,
    match_keys,
    odometry_spans,
)
from mapreview.types import Decision, LoopCandidate, PoseGraph, Solution

log = logging.getLogger(__name__)

Listener = Callable[[str], None]
#: how far (m) a landmark of a re-run may lie from where a stored decision, merge or split saw it
LINK_GATE_M = 2.0


class Solver(Protocol):
    """What the session needs of a solver: a (warm-started) solve under given decisions,
    keyed by loop-candidate id (and by landmark index for tree landmarks, passed only when the
    reviewer made some), the loop closures the reviewer adds, and replacements of the odometry
    edges the reviewer rejected. :class:`mapreview.backend.solver.GlobalSolver` is one. (The
    session still checks for the last two, as a solver handed in untyped may lack them.)"""

    def solve(
        self, decisions: Mapping[int, Decision], landmark_decisions: Mapping[int, Decision] | None = None
    ) -> Solution: ...

    def add_loop(self, loop: LoopCandidate) -> None: ...

    def set_odometry_overrides(self, overrides: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> None: ...

    # A solver that keeps tree landmarks may also have ``set_landmark_links``: it is told the
    # reviewer's merges and splits before each solve (checked with ``hasattr``).


@dataclass(frozen=True)
class Suspicion:
    """Why a loop closure is worth a look: ``score`` grows with suspicion."""

    loop_id: int
    score: float
    weight: float
    residual: float
    disagreement_m: float
    disagreement_rad: float


def suspicion(loops: tuple[LoopCandidate, ...], solution: Solution | None) -> list[Suspicion]:
    """Loop closures sorted most suspicious first.

    The score adds the robust kernel's down-weighting ``1 - w`` (twice: a closure the solver
    already distrusts comes first), the squashed whitened residual ``r / (1 + r)`` and the
    squashed disagreement with odometry ``d / (1 + d)`` with ``d = |dxy| + 5 m/rad · |dyaw|``.
    Without a solution only the odometry disagreement counts."""
    out = []
    for idx, loop in enumerate(loops):
        w = float(solution.loop_weight[idx]) if solution is not None and len(solution.loop_weight) > idx else 1.0
        r = float(solution.loop_residual[idx]) if solution is not None and len(solution.loop_residual) > idx else 0.0
        w = w if np.isfinite(w) else 0.0
        r = r if np.isfinite(r) else 0.0
        dis = np.asarray(loop.odom_disagreement, float)
        dm = float(np.hypot(dis[0], dis[1]))
        dr = float(abs(dis[2]))
        d = dm + 5.0 * dr
        score = 2.0 * (1.0 - w) + r / (1.0 + r) + d / (1.0 + d)
        out.append(Suspicion(loop.id, score, w, r, dm, dr))
    out.sort(key=lambda s: (-s.score, s.loop_id))
    return out


def _landmark_spans(graph: PoseGraph) -> Sequence[StampSpan]:
    """Each landmark as a stamp span (first and last observation), keyed as the store keeps it."""
    n = len(graph.landmark_xy)
    if n == 0:
        return []
    stamps = np.asarray(graph.stamp_ns, dtype=np.int64)[np.asarray(graph.obs_pose, dtype=np.int64)]
    lm = np.asarray(graph.obs_landmark, dtype=np.int64)
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, -1, dtype=np.int64)
    np.minimum.at(first, lm, stamps)
    np.maximum.at(last, lm, stamps)
    first = np.where(last >= 0, first, 0)
    last = np.maximum(last, 0)
    return landmark_spans(first.tolist(), last.tolist())


class ReviewSession:
    """Review of one pose graph, persisted in ``store``.

    ``graph.loops`` are the candidates under review; ``solver`` re-optimizes under the
    decisions; ``solution`` is the state to show before the first re-optimization finishes
    (e.g. the pipeline's global solution). Stored decisions are matched to the candidates by
    keyframe stamps within ``tolerance_ns`` (a review made on a run with other settings applies
    here). With ``background=False`` re-optimization runs inside the calling thread (tests,
    benchmarks, batch use).
    """

    def __init__(
        self,
        graph: PoseGraph,
        solver: Solver,
        store: ReviewStore,
        *,
        solution: Solution | None = None,
        tolerance_ns: int = 50_000_000,
        background: bool = True,
    ) -> None:
        self.graph = graph
        self.loops = tuple(graph.loops)
        self.store = store
        self._solver = solver
        self._tolerance_ns = int(tolerance_ns)
        self._background = background
        self._by_id = {loop.id: idx for idx, loop in enumerate(self.loops)}
        if len(self._by_id) != len(self.loops):
            raise ReviewError("loop candidates have duplicate ids; the pose graph is malformed")
        self._lock = threading.RLock()
        self._solve_lock = threading.Lock()  # one solve at a time; solvers keep warm-start state
        self._cond = threading.Condition(self._lock)
        self._listeners: list[Listener] = []
        self._decisions: dict[int, Decision] = {}
        self._landmark_decisions: dict[int, Decision] = {}
        self._landmark_key_of: dict[int, StampKey] = {}
        self._landmark_of: dict[StampKey, int] = {}
        self._spans = _landmark_spans(graph)
        st = np.asarray(graph.stamp_ns, dtype=np.int64)
        self._odom_spans = odometry_spans(st[np.asarray(graph.odom_from, dtype=np.int64)].tolist(), st[np.asarray(graph.odom_to, dtype=np.int64)].tolist())
        self._odom_decisions: dict[int, Decision] = {}
        self._odom_key_of: dict[int, StampKey] = {}
        self._odom_of: dict[StampKey, int] = {}
        # the reviewer's merges and splits of trees: per stored link its landmarks of this
        # run (the one merged or split off first), its decision, and what they add up to
        self._link_rows: dict[StampKey, tuple[int, ...]] = {}
        self._link_decisions: dict[StampKey, Decision] = {}
        self._links: dict[tuple[int, int], Decision] = {}
        self.manual: dict[int, ManualLoop] = {}  # loop id -> the reviewer's loop closure
        self._key_of: dict[int, StampKey] = {}
        self._loop_of: dict[StampKey, int] = {}
        self.unmatched: list[StampKey] = []
        self._decision_version = 0
        self._solved_version = -1
        self._solving_version = -1
        self._solution = solution
        self._previous: Solution | None = None
        self.last_error: str | None = None
        self.last_solve_s: float = float("nan")
        self._closed = False
        for m in store.manual_loops():
            self._attach_manual(m)
        self._refresh()
        self._worker: threading.Thread | None = None
        if background:
            self._worker = threading.Thread(target=self._run_worker, name="review-reoptimize", daemon=True)
            self._worker.start()
        # The restored decisions (possibly none) define the state to show: solve once.
        self._request()

    # ---------------------------------------------------------------------------- state
    @property
    def decisions(self) -> dict[int, Decision]:
        """``{loop id: decision}`` for the loops with an accepted/rejected decision."""
        with self._lock:
            return dict(self._decisions)

    @property
    def landmark_decisions(self) -> dict[int, Decision]:
        """``{landmark index: decision}``: accepted restores a landmark the tests left out,
        rejected leaves a landmark out (see ``GlobalSolver.solve``)."""
        with self._lock:
            return dict(self._landmark_decisions)

    def landmark_decision(self, landmark: int) -> Decision:
        with self._lock:
            return self._landmark_decisions.get(int(landmark), Decision.UNDECIDED)

    def landmark_of_event(self, event: ReviewEvent) -> int | None:
        """The landmark an event is about (None for a loop closure's event)."""
        with self._lock:
            return self._landmark_of.get(event.key)

    def decide_landmark(self, landmark: int, decision: Decision | str, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Record a decision on tree landmark ``landmark``: accepted (restore it), rejected
        (leave it out) or undecided (back to the tests); committed when this returns. Stored
        by the landmark's stamps and initial position, so a restart or a re-run applies it to
        this landmark even when another has the same first and last stamps. Repeating the
        current decision without a comment is a no-op (``None``), as for loops."""
        decision = Decision(decision)
        landmark = int(landmark)
        if not 0 <= landmark < len(self._spans):
            raise ReviewError(f"no tree landmark {landmark}; the graph has {len(self._spans)}")

        def write() -> ReviewEvent | None:
            key = self._landmark_key_of.get(landmark)
            if key is not None:  # the row it matched (by stamps and position, or of schema 1)
                return self.store.decide(key, decision, comment=comment, client=client, skip_same=not comment)
            return self.store.decide_landmark(self._landmark_ref(landmark), decision, comment=comment, client=client, skip_same=not comment)

        return self._record(write)

    def restore_landmark(self, landmark: int, **kw: str) -> ReviewEvent | None:
        return self.decide_landmark(landmark, Decision.ACCEPTED, **kw)

    def reject_landmark(self, landmark: int, **kw: str) -> ReviewEvent | None:
        return self.decide_landmark(landmark, Decision.REJECTED, **kw)

    def reset_landmark(self, landmark: int, **kw: str) -> ReviewEvent | None:
        return self.decide_landmark(landmark, Decision.UNDECIDED, **kw)

    # ---------------------------------------------------------------------------- tree links
    @property
    def landmark_links(self) -> dict[tuple[int, int], Decision]:
        """``{(a, b): decision}`` (``a < b``, landmark indices): the reviewer's merges
        (accepted: one tree) and splits (rejected: two) pair by pair, the newest decision on a
        pair winning (see :meth:`merge_landmarks`, :meth:`split_landmark`)."""
        with self._lock:
            return dict(self._links)

    def link_rows(self) -> list[tuple[tuple[int, ...], Decision]]:
        """The merges and splits in force, oldest first: ``(landmarks, decision)``, the
        landmark merged or split off first."""
        with self._lock:
            return [(self._link_rows[k], d) for k, d in self._link_decisions.items()]

    def link_of_event(self, event: ReviewEvent) -> tuple[int, ...] | None:
        """The landmarks of a merge's or split's event (None for other events, or when they
        are not all landmarks of this run)."""
        with self._lock:
            return self._link_rows.get(event.key) if is_link_key(event.key) else None

    def _landmark_ref(self, landmark: int) -> LandmarkRef:
        span = self._spans[landmark]
        key = self._landmark_key_of.get(landmark)
        if key is None or not is_landmark_key(key):  # a row of schema 1 gives its stamps
            key = (span.stamp_i_ns, span.stamp_j_ns)
        x, y = (float(v) for v in np.asarray(self.graph.landmark_xy, dtype=float)[landmark])
        return (key[0], key[1], x, y)

    def _match_refs(self, members: Sequence[LandmarkRef]) -> tuple[int, ...] | None:
        """This run's landmarks of a stored row of landmarks (a link, or one landmark's
        decision): per member the landmark whose first and last observations are within the
        tolerance of its stamps and whose initial position is nearest its own (within
        :data:`LINK_GATE_M`); None unless every member has one."""
        out: list[int] = []
        xy = np.asarray(self.graph.landmark_xy, dtype=float).reshape(-1, 2)
        for ki, kj, x, y in members:
            best, best_d = -1, LINK_GATE_M
            for sp in self._spans:
                if max(abs(sp.stamp_i_ns - ki), abs(sp.stamp_j_ns - kj)) <= self._tolerance_ns and sp.id not in out:
                    d = float(np.hypot(xy[sp.id, 0] - x, xy[sp.id, 1] - y))
                    if d <= best_d:
                        best, best_d = sp.id, d
            if best < 0:
                return None
            out.append(best)
        return tuple(out)

    def decide_link(self, landmark: int, others: Sequence[int], decision: Decision | str, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Record that tree landmark ``landmark`` is one tree with ``others`` (accepted: a
        merge) or not (rejected: a split; undecided: back to the loops' ties). Stored by the
        landmarks' stamps, so a re-run applies it; a repeated decision is a no-op (``None``)."""
        decision = Decision(decision)
        x = int(landmark)
        rest = sorted({int(o) for o in others} - {x})
        n = len(self._spans)
        if not rest or not all(0 <= i < n for i in [x, *rest]):
            raise ReviewError(f"a merge or split needs two or more different tree landmarks in 0..{n - 1}, got {x} and {list(others)}")
        members = (x, *rest)

        def write() -> ReviewEvent | None:
            key = next((k for k, m in self._link_rows.items() if m == members), None)
            if key is not None:
                return self.store.decide(key, decision, comment=comment, client=client, skip_same=not comment)
            return self.store.link_landmarks([self._landmark_ref(i) for i in members], decision, comment=comment, client=client, skip_same=not comment)

        return self._record(write)

    def merge_landmarks(self, tree_a: Sequence[int], tree_b: Sequence[int], *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Merge two trees (their landmarks ``tree_a`` and ``tree_b``) into one. A split that
        keeps them apart is taken back (the newest one between them, decided again as
        accepted); otherwise their landmarks with the most observations are linked."""
        a, b = {int(i) for i in tree_a}, {int(i) for i in tree_b}
        if not a or not b or a & b:
            raise ReviewError(f"merging needs two different trees, got landmarks {sorted(a)} and {sorted(b)}")
        split = next((m for m, d in reversed(self.link_rows()) if d is Decision.REJECTED and set(m) <= a | b and set(m) & a and set(m) & b), None)
        if split is not None:
            return self.decide_link(split[0], split[1:], Decision.ACCEPTED, comment=comment, client=client)
        n_obs = np.bincount(np.asarray(self.graph.obs_landmark, dtype=np.int64), minlength=len(self._spans))
        rep_a = max(sorted(a), key=lambda i: int(n_obs[i]))
        rep_b = max(sorted(b), key=lambda i: int(n_obs[i]))
        return self.decide_link(rep_a, [rep_b], Decision.ACCEPTED, comment=comment, client=client)

    def split_landmark(self, landmark: int, tree: Sequence[int], *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Separate tree landmark ``landmark`` from the other landmarks of its tree (``tree``,
        as the inventory pooled them: by a kept loop's ties or a merge): they stay apart
        whatever the loops tie."""
        return self.decide_link(int(landmark), [int(i) for i in tree if int(i) != int(landmark)], Decision.REJECTED, comment=comment, client=client)

    # ---------------------------------------------------------------------------- odometry
    @property
    def odometry_decisions(self) -> dict[int, Decision]:
        """``{odometry edge index: decision}``: a rejected edge is replaced in the solve by a
        constant-velocity prediction with a wide covariance
        (:func:`mapreview.backend.graph.odometry_fallback`)."""
        with self._lock:
            return dict(self._odom_decisions)

    def odometry_decision(self, edge: int) -> Decision:
        with self._lock:
            return self._odom_decisions.get(int(edge), Decision.UNDECIDED)

    def odometry_of_event(self, event: ReviewEvent) -> int | None:
        """The odometry edge an event is about (None for other events)."""
        with self._lock:
            return self._odom_of.get(event.key) if is_odometry_key(event.key) else None

    def decide_odometry(self, edge: int, decision: Decision | str, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Record a decision on odometry edge ``edge`` (keyframe ``edge`` → ``edge + 1``):
        rejected replaces it in the solve by the constant-velocity stand-in; accepted or
        undecided keeps the front-end's edge. A repeated decision is a no-op (``None``)."""
        decision = Decision(decision)
        edge = int(edge)
        if not 0 <= edge < len(self._odom_spans):
            raise ReviewError(f"no odometry edge {edge}; the graph has {len(self._odom_spans)}")
        def key() -> tuple[int, int]:
            sp = self._odom_spans[edge]
            return self._odom_key_of.get(edge, (sp.stamp_i_ns, sp.stamp_j_ns))

        return self._record_key(key, decision, comment, client)

    # ---------------------------------------------------------------------------- added loops
    def add_loop(self, i: int, j: int, rel_pose: np.ndarray, cov: np.ndarray, *, inliers: int = 0, rmse_m: float = float("nan"), method: str = "", comment: str = "", client: str = "") -> tuple[int, ReviewEvent | None]:
        """Add the loop closure keyframe ``i`` ↔ ``j`` the detector missed (``rel_pose`` the
        pose of ``j`` in ``i``'s frame, ``cov`` its covariance) as an accepted decision:
        persisted with its alignment, undoable (undo takes it out of the graph), restored on
        restart. Returns ``(loop id, event)``; the event is None when that loop was added and
        accepted already. A pair that is a detected loop closure is refused (accept that one)."""
        i, j = sorted((int(i), int(j)))
        n = self.graph.n_poses
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ReviewError(f"a loop closure needs two different keyframes in 0..{n - 1}, got {i} and {j}")
        if not hasattr(self._solver, "add_loop"):
            raise ReviewError("this solver cannot take a loop closure added by hand")
        rel = tuple(float(v) for v in np.ravel(rel_pose))
        if len(rel) != 3:
            raise ReviewError(f"a loop closure's pose is (x, y, yaw), got {len(rel)} values")
        stamps = np.asarray(self.graph.stamp_ns, dtype=np.int64)
        key = (int(stamps[i]), int(stamps[j]))
        # the solver's graph changes: not during a solve (solve lock first, as the worker)
        with self._solve_lock, self._lock:
            for lp in self.loops:
                if (lp.i, lp.j) == (i, j) and lp.id not in self.manual:
                    raise ReviewError(f"keyframes {i} and {j} are loop closure #{lp.id} already: accept that one")
            m = ManualLoop(key[0], key[1], rel, tuple(tuple(float(v) for v in row) for row in np.asarray(cov, float)),
                           int(inliers), float(rmse_m), str(method), time.time(), client)
            event = self.store.add_manual_loop(m, comment=comment)
            existing = next((lid for lid, x in self.manual.items() if x.key == key), None)
            loop_id = existing if existing is not None else self._attach_manual(m)
            assert loop_id is not None  # its stamps are keyframes of this graph
            self._refresh()
        if event is not None:
            self._announce()
        return loop_id, event

    def _attach_manual(self, m: ManualLoop) -> int | None:
        """Put a stored manual loop into the graph and the solver (None: no keyframes of
        this run at its stamps)."""
        stamps = np.asarray(self.graph.stamp_ns, dtype=np.int64)
        idx = []
        for st in m.key:
            k = int(np.argmin(np.abs(stamps - st))) if len(stamps) else -1
            if k < 0 or abs(int(stamps[k]) - st) > self._tolerance_ns:
                return None
            idx.append(k)
        i, j = idx
        rel = np.asarray(m.rel_pose, dtype=float)
        loop_id = max((lp.id for lp in self.loops), default=-1) + 1
        lp = LoopCandidate(
            id=loop_id, i=i, j=j, stamp_i_ns=int(stamps[i]), stamp_j_ns=int(stamps[j]), rel_pose=rel,
            cov=np.asarray(m.cov, dtype=float), matches=np.zeros((0, 2), dtype=np.int64), inliers=int(m.inliers),
            rmse_m=float(m.rmse_m), odom_disagreement=odom_disagreement(rel, relative(self.graph.initial[i], self.graph.initial[j])),
        )
        self._solver.add_loop(lp)
        self.loops = self.loops + (lp,)
        self._by_id[loop_id] = len(self.loops) - 1
        self.graph = replace(self.graph, loops=self.loops)
        self.manual[loop_id] = m
        return loop_id

    def is_manual(self, loop_id: int) -> bool:
        return int(loop_id) in self.manual

    def decision(self, loop_id: int) -> Decision:
        with self._lock:
            return self._decisions.get(loop_id, Decision.UNDECIDED)

    @property
    def solution(self) -> Solution | None:
        """The latest optimized state (of the newest decisions solved so far)."""
        with self._lock:
            return self._solution

    @property
    def previous_solution(self) -> Solution | None:
        """The state before the latest re-optimization, to show what a decision changed."""
        with self._lock:
            return self._previous

    @property
    def up_to_date(self) -> bool:
        """True when :attr:`solution` reflects the current decisions."""
        with self._lock:
            return self._solved_version == self._decision_version

    @property
    def decision_version(self) -> int:
        with self._lock:
            return self._decision_version

    def loop(self, loop_id: int) -> LoopCandidate:
        try:
            return self.loops[self._by_id[loop_id]]
        except KeyError:
            raise ReviewError(f"no loop closure with id {loop_id}; known ids: {sorted(self._by_id)[:20]}") from None

    def index(self, loop_id: int) -> int:
        """Position of a loop id in ``graph.loops`` (and in the solution's per-loop arrays)."""
        self.loop(loop_id)
        return self._by_id[loop_id]

    def suspicion(self) -> list[Suspicion]:
        return suspicion(self.loops, self.solution)

    def history(self, limit: int | None = None) -> list[ReviewEvent]:
        return self.store.history(limit)

    def loop_of_event(self, event: ReviewEvent) -> int | None:
        with self._lock:
            return self._loop_of.get(event.key)

    def can_undo(self) -> bool:
        return self.store.can_undo()

    def can_redo(self) -> bool:
        return self.store.can_redo()

    def on_change(self, listener: Listener) -> None:
        """Call ``listener(kind)`` after a change: ``"decision"`` (decisions changed, from any
        client), ``"solution"`` (a new optimized state) or ``"error"`` (see :attr:`last_error`).
        Listeners run on the thread that caused the change; they must not block."""
        with self._lock:
            self._listeners.append(listener)

    # ---------------------------------------------------------------------------- decisions
    def decide(self, loop_id: int, decision: Decision | str, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Record ``decision`` on a loop closure; returns once the store has committed it.

        Repeating the loop's current decision without a comment is a no-op: no event, no
        re-optimization, ``None``."""
        decision = Decision(decision)

        def key() -> tuple[int, int]:
            k = self._key_of.get(loop_id)
            if k is None:
                loop = self.loop(loop_id)
                k = (int(loop.stamp_i_ns), int(loop.stamp_j_ns))
            return k

        return self._record_key(key, decision, comment, client)

    def _record_key(self, key: Callable[[], tuple[int, int]], decision: Decision, comment: str, client: str) -> ReviewEvent | None:
        """:meth:`_record` of a decision on the store key ``key()`` (taken under the lock)."""
        return self._record(lambda: self.store.decide(key(), decision, comment=comment, client=client, skip_same=not comment))

    def _record(self, write: Callable[[], ReviewEvent | None]) -> ReviewEvent | None:
        """Commit one decision (``write``, the store's call) under the session lock, then
        refresh the solution and tell the listeners; a repeat without a comment is ``None``."""
        with self._lock:
            event = write()
            if event is None:
                return None
            self._refresh()
        self._announce()
        return event

    def accept(self, loop_id: int, **kw: str) -> ReviewEvent | None:
        return self.decide(loop_id, Decision.ACCEPTED, **kw)

    def reject(self, loop_id: int, **kw: str) -> ReviewEvent | None:
        return self.decide(loop_id, Decision.REJECTED, **kw)

    def reset(self, loop_id: int, **kw: str) -> ReviewEvent | None:
        return self.decide(loop_id, Decision.UNDECIDED, **kw)

    def undo(self, *, client: str = "") -> ReviewEvent | None:
        """Revert the newest decision (of any client); ``None`` when there is nothing to undo."""
        with self._lock:
            event = self.store.undo(client=client)
            if event is not None:
                self._refresh()
        if event is not None:
            self._announce()
        return event

    def redo(self, *, client: str = "") -> ReviewEvent | None:
        with self._lock:
            event = self.store.redo(client=client)
            if event is not None:
                self._refresh()
        if event is not None:
            self._announce()
        return event

    def _announce(self) -> None:
        # Outside the lock: listeners may take GUI locks of their own.
        self._notify("decision")
        self._request()

    def _refresh(self) -> None:
        """Re-read the decisions from the store (another process may share it) and match
        their stamp keys to this run's candidates."""
        every = self.store.decisions()
        stored = {k: v for k, v in every.items() if is_loop_key(k)}
        lm_stored = {k: v for k, v in every.items() if is_landmark_key(k)}
        od_stored = {k: v for k, v in every.items() if is_odometry_key(k)}
        od_matched = match_keys(od_stored, self._odom_spans, tolerance_ns=self._tolerance_ns) if od_stored else {}
        od_decisions = {e: od_stored[k].decision for k, e in od_matched.items() if od_stored[k].decision is not Decision.UNDECIDED}
        # Each loop is reviewed under the key it matched, so a review carried over from
        # another run keeps writing the same rows.
        matched = match_keys(stored, self.loops, tolerance_ns=self._tolerance_ns)
        decisions = {lid: stored[k].decision for k, lid in matched.items() if stored[k].decision is not Decision.UNDECIDED}
        lm_refs = self.store.landmark_refs()
        lm_matched = self._match_landmarks(lm_refs, lm_stored)
        lm_key_of = {i: k for k, i in sorted(lm_matched.items(), key=lambda ki: every[ki[0]].seq if ki[0] in every else -1)}
        lm_decisions = {i: every[k].decision for i, k in lm_key_of.items() if k in every and every[k].decision is not Decision.UNDECIDED}
        # merges and splits: a row applies when all its landmarks are of this run
        link_rows: dict[StampKey, tuple[int, ...]] = {}
        link_unmatched: list[StampKey] = []
        for k, refs in self.store.landmark_links().items():
            found = self._match_refs(refs)
            if found is not None:
                link_rows[k] = found
            elif k in every:
                link_unmatched.append(k)
        link_decisions = {k: every[k].decision for k in sorted(link_rows, key=lambda k: every[k].seq if k in every else -1)
                          if k in every and every[k].decision is not Decision.UNDECIDED}
        links: dict[tuple[int, int], Decision] = {}
        for k, d in link_decisions.items():  # in the order decided: the newest word on a pair wins
            x, *rest = link_rows[k]
            for o in rest:
                links[(min(x, o), max(x, o))] = d
        with self._lock:
            changed = decisions != self._decisions or lm_decisions != self._landmark_decisions or od_decisions != self._odom_decisions or links != self._links
            self._link_rows, self._link_decisions, self._links = link_rows, link_decisions, links
            self._decisions = decisions
            self._odom_decisions = od_decisions
            self._odom_key_of = {e: k for k, e in od_matched.items()}
            self._odom_of = dict(od_matched)
            for sp in self._odom_spans:
                self._odom_of.setdefault((sp.stamp_i_ns, sp.stamp_j_ns), sp.id)
            self._landmark_decisions = lm_decisions
            self._landmark_key_of = lm_key_of
            self._landmark_of = dict(lm_matched)
            for lm_sp in self._spans:
                self._landmark_of.setdefault((lm_sp.stamp_i_ns, lm_sp.stamp_j_ns), lm_sp.id)
            self._key_of = {lid: k for k, lid in matched.items()}
            self._loop_of = dict(matched)
            for loop in self.loops:
                self._loop_of.setdefault((int(loop.stamp_i_ns), int(loop.stamp_j_ns)), loop.id)
            self.unmatched = [k for k in stored if k not in matched] + [k for k in [*lm_stored, *lm_refs] if k in every and k not in lm_matched] + [k for k in od_stored if k not in od_matched] + link_unmatched
            if changed:
                self._decision_version += 1

    def _match_landmarks(self, refs: Mapping[StampKey, LandmarkRef], old: Mapping[StampKey, StoredDecision]) -> dict[StampKey, int]:
        """``{store key: landmark}`` of the stored landmark decisions: the rows of one
        landmark by stamps and position (``refs``, matched by :meth:`_match_refs`), then the
        rows of schema 1 (``old``, by stamps only) among the landmarks no such row decides."""
        out: dict[StampKey, int] = {}
        for k, ref in refs.items():
            found = self._match_refs((ref,))
            if found is not None:
                out[k] = found[0]
        taken = set(out.values())
        return out | match_keys(old, [sp for sp in self._spans if sp.id not in taken], tolerance_ns=self._tolerance_ns)

    # ---------------------------------------------------------------------------- optimization
    def _request(self) -> None:
        if self._background:
            with self._cond:
                self._cond.notify_all()
        else:
            self._solve_once()

    def reoptimize(self) -> Solution | None:
        """Solve now, in this thread, if the solution is behind the decisions."""
        self._solve_once()
        return self.solution

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Block until the solution reflects the current decisions (or ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._solved_version != self._decision_version:
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    def _solve_once(self) -> bool:
        with self._solve_lock:
            with self._lock:
                version = self._decision_version
                if version == self._solved_version:
                    return False
                decisions = dict(self._decisions)
                # a loop the reviewer added is in the graph only while accepted
                for lid in self.manual:
                    if decisions.get(lid) is not Decision.ACCEPTED:
                        decisions[lid] = Decision.REJECTED
                lm_decisions = dict(self._landmark_decisions)
                od_rejected = sorted(e for e, d in self._odom_decisions.items() if d is Decision.REJECTED)
                links = dict(self._links)
                self._solving_version = version
            t0 = time.perf_counter()
            try:
                if hasattr(self._solver, "set_odometry_overrides"):
                    self._solver.set_odometry_overrides(odometry_fallback(self.graph, od_rejected))
                if hasattr(self._solver, "set_landmark_links"):
                    self._solver.set_landmark_links(links)
                if lm_decisions:
                    solution = self._solver.solve(decisions, landmark_decisions=lm_decisions)
                else:
                    solution = self._solver.solve(decisions)
            except MapReviewError as exc:
                log.warning("re-optimization failed: %s", exc)
                with self._cond:
                    self.last_error = str(exc)
                    self._solved_version = version  # the failure is this version's answer
                    self._solving_version = -1
                    self._cond.notify_all()
                self._notify("error")
                return False
            dt = time.perf_counter() - t0
            with self._cond:
                self._previous, self._solution = self._solution, solution
                self._solved_version = version
                self._solving_version = -1
                self.last_solve_s = dt
                self.last_error = None
                self._cond.notify_all()
        log.debug("re-optimized %d decisions in %.3f s", len(decisions), dt)
        self._notify("solution")
        return True

    def _run_worker(self) -> None:
        while True:
            with self._cond:
                while not self._closed and self._solved_version == self._decision_version:
                    self._cond.wait()
                if self._closed:
                    return
            try:
                self._solve_once()
            except Exception:  # keep the worker alive: the page shows the error
                log.exception("re-optimization crashed")
                with self._cond:
                    self.last_error = "re-optimization crashed; see the server log"
                    self._solved_version = self._decision_version
                    self._cond.notify_all()
                self._notify("error")

    def _notify(self, kind: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(kind)
            except Exception:  # a broken view must not break the review
                log.exception("review listener failed on %s", kind)

    def close(self) -> None:
        """Stop the worker thread (the store stays open; its owner closes it)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=10.0)
