"""The review database: every decision on a loop closure, persisted at once in SQLite.

One file (``<out_dir>/review.sqlite`` by default) holds the history of a review:

* ``events`` — append-only log of what the reviewers did: ``decide`` (a decision on one loop
  closure), ``undo`` and ``redo`` (which reference the ``decide`` event they revert or
  re-apply). Each row has the wall-clock time, the client and an optional comment.
* ``decisions`` — the current decision per loop closure, a materialised fold of ``events``
  kept in the same transaction, so readers never see one without the other.
* ``meta`` — schema version and which log(s) the review belongs to.

Loop closures are keyed by their keyframes' stamps ``(stamp_i_ns, stamp_j_ns)``, not by the
candidate's index, so a review can be re-applied to a re-run of the pipeline with other
settings (see :func:`match_decisions`). An odometry edge is keyed by its two keyframes'
stamps, the second negated (:func:`odometry_key`). A loop closure the reviewer added by hand
keeps its alignment in ``manual_loops`` (same stamp key); its decisions are those of any loop
closure (accepted when added; undo takes it out of the graph). Tree landmarks share the tables
and the history, so that undo/redo cover every kind of decision in one order. A tree landmark
is named by the stamps of its first and last observation, stored negated
(:func:`landmark_key`; log stamps are never negative), and its initial position
(:data:`LandmarkRef`: several landmarks of one flight can share their first and last stamps).
A decision on one landmark (:meth:`ReviewStore.decide_landmark`: accepted = restored,
rejected = left out) and a merge or a split of landmarks (:meth:`ReviewStore.link_landmarks`:
accepted = one tree, rejected = apart) are a row of ``landmark_links`` — its landmarks: the
one decided, or the one merged or split off first, then the other side — whose decisions are
keyed by the row's id (:func:`link_key`: first negative, second not). Schema 1 keyed a
landmark's own decisions by its landmark key alone; such rows are still read and written
(matched by stamps, so ambiguous between landmarks with the same stamps).

Durability: WAL journal with ``synchronous=FULL`` and one ``BEGIN IMMEDIATE`` transaction per
event, so SQLite has fsync'd an event before :meth:`ReviewStore.decide` returns — a decision
the app shows as saved survives a crash or ``SIGKILL`` of the server. Several threads and
processes may write the same file; SQLite's locking serialises them.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from mapreview.errors import ReviewError
from mapreview.types import Decision, LoopCandidate

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
StampKey = tuple[int, int]
#: a tree landmark as ``landmark_links`` stores it: its landmark key (:func:`landmark_key`)
#: and its initial position (x, y in metres, the front-end's frame)
LandmarkRef = tuple[int, int, float, float]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    time_s REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('decide', 'undo', 'redo')),
    stamp_i_ns INTEGER NOT NULL,
    stamp_j_ns INTEGER NOT NULL,
    decision TEXT NOT NULL,
    previous TEXT NOT NULL,
    comment TEXT NOT NULL DEFAULT '',
    client TEXT NOT NULL DEFAULT '',
    target INTEGER,
    -- for 'decide' events: 'done', 'undone' (on the redo stack) or 'discarded'
    state TEXT NOT NULL DEFAULT 'done'
);
CREATE INDEX IF NOT EXISTS events_state ON events (kind, state, seq);
CREATE TABLE IF NOT EXISTS decisions (
    stamp_i_ns INTEGER NOT NULL,
    stamp_j_ns INTEGER NOT NULL,
    decision TEXT NOT NULL,
    comment TEXT NOT NULL DEFAULT '',
    time_s REAL NOT NULL,
    seq INTEGER NOT NULL,
    PRIMARY KEY (stamp_i_ns, stamp_j_ns)
);
CREATE TABLE IF NOT EXISTS manual_loops (
    stamp_i_ns INTEGER NOT NULL,
    stamp_j_ns INTEGER NOT NULL,
    rel TEXT NOT NULL,
    cov TEXT NOT NULL,
    inliers INTEGER NOT NULL DEFAULT 0,
    rmse_m REAL,
    method TEXT NOT NULL DEFAULT '',
    time_s REAL NOT NULL,
    client TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (stamp_i_ns, stamp_j_ns)
);
CREATE TABLE IF NOT EXISTS landmark_links (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    -- JSON [[i, j, x, y], ...]: landmark keys and initial positions (mm): the one landmark
    -- decided, or the one merged or split off first
    members TEXT NOT NULL UNIQUE,
    time_s REAL NOT NULL,
    client TEXT NOT NULL DEFAULT ''
);
"""


@dataclass(frozen=True)
class ReviewEvent:
    """One row of the history. ``decision`` is what the loop closure became, ``previous`` what
    it was before; ``target`` is the ``decide`` event an ``undo``/``redo`` refers to."""

    seq: int
    time_s: float
    kind: str
    stamp_i_ns: int
    stamp_j_ns: int
    decision: Decision
    previous: Decision
    comment: str = ""
    client: str = ""
    target: int | None = None
    state: str = "done"

    @property
    def key(self) -> StampKey:
        return (self.stamp_i_ns, self.stamp_j_ns)


@dataclass(frozen=True)
class ManualLoop:
    """A loop closure the reviewer added: the pose of keyframe ``j`` in ``i``'s frame with its
    covariance, and how it was found (``method``: "features", "icp" or "guess")."""

    stamp_i_ns: int
    stamp_j_ns: int
    rel_pose: tuple[float, float, float]
    cov: tuple[tuple[float, ...], ...]
    inliers: int
    rmse_m: float
    method: str
    time_s: float
    client: str = ""

    @property
    def key(self) -> StampKey:
        return (self.stamp_i_ns, self.stamp_j_ns)


@dataclass(frozen=True)
class StoredDecision:
    """The current decision on one loop closure, with when and why it was made."""

    stamp_i_ns: int
    stamp_j_ns: int
    decision: Decision
    comment: str
    time_s: float
    seq: int

    @property
    def key(self) -> StampKey:
        return (self.stamp_i_ns, self.stamp_j_ns)


class ReviewStore:
    """A review database file; safe to share between threads (one connection per thread) and
    between processes (SQLite locking).

    ``path`` is created with its parent folder when missing. ``log_names`` (the log files'
    names) are recorded on creation; reopening with other names logs a warning, since stamps
    may still match a re-recorded or re-processed log.
    """

    def __init__(self, path: str | Path, *, log_names: Sequence[str] = (), timeout_s: float = 30.0):
        self.path = Path(path)
        self._timeout_s = timeout_s
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._all_lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ReviewError(f"{self.path}: cannot create the review database's folder ({exc.strerror}) — choose another --review-db") from exc
        with self._transaction() as db:
            version = db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if version is None:
                db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
                db.execute("INSERT INTO meta VALUES ('created_s', ?)", (repr(time.time()),))
                db.execute("INSERT INTO meta VALUES ('logs', ?)", ("\n".join(log_names),))
            else:
                if int(version[0]) == 1:
                    # schema 2 has the same tables; it adds rows a version reading 1 would
                    # misread (landmark decisions with positions, see :meth:`decide_landmark`)
                    db.execute("UPDATE meta SET value=? WHERE key='schema'", (str(SCHEMA_VERSION),))
                    log.info("%s: review database migrated from schema 1 to %d", self.path, SCHEMA_VERSION)
                elif int(version[0]) != SCHEMA_VERSION:
                    raise ReviewError(f"{self.path}: review database schema {version[0]}, this version reads {SCHEMA_VERSION} — use a new --review-db")
                stored = db.execute("SELECT value FROM meta WHERE key='logs'").fetchone()
                if log_names and stored and stored[0] and stored[0].split("\n") != list(log_names):
                    log.warning("%s was recorded for %s, now opened for %s; decisions are matched by stamps", self.path, stored[0].replace("\n", ", "), ", ".join(log_names))

    # ---------------------------------------------------------------------------- connections
    def _connect(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is not None:
            return db
        try:
            db = sqlite3.connect(self.path, timeout=self._timeout_s, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            # FULL: the WAL is fsync'd at every commit, so an acknowledged event is on disk.
            db.execute("PRAGMA synchronous=FULL")
            db.execute(f"PRAGMA busy_timeout={int(self._timeout_s * 1000)}")
            db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise ReviewError(f"{self.path}: not a usable review database ({exc}) — move it away or choose another --review-db") from exc
        self._local.db = db
        with self._all_lock:
            self._all.append(db)
        return db

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        db = self._connect()
        try:
            # IMMEDIATE takes the write lock up front: the read of the current state and the
            # write of the event cannot interleave with another writer's.
            db.execute("BEGIN IMMEDIATE")
        except sqlite3.DatabaseError as exc:
            raise ReviewError(f"{self.path}: cannot write the review database ({exc})") from exc
        try:
            yield db
        except BaseException:
            db.execute("ROLLBACK")
            raise
        else:
            db.execute("COMMIT")

    def close(self) -> None:
        with self._all_lock:
            for db in self._all:
                try:
                    db.close()
                except sqlite3.Error:  # a connection of a finished thread
                    pass
            self._all.clear()
        self._local = threading.local()

    def __enter__(self) -> ReviewStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------- writing
    def decide(self, key: StampKey, decision: Decision | str, *, comment: str = "", client: str = "", skip_same: bool = False) -> ReviewEvent | None:
        """Record a decision on the loop closure ``key`` = ``(stamp_i_ns, stamp_j_ns)``.

        Committed (and fsync'd) when this returns. Clears the redo stack. With ``skip_same``,
        a decision equal to the current one writes nothing and returns ``None`` (checked in
        the same transaction, so concurrent writers agree)."""
        decision = Decision(decision)
        with self._transaction() as db:
            return self._decide(db, key, decision, comment, client, skip_same)

    def _decide(self, db: sqlite3.Connection, key: StampKey, decision: Decision, comment: str, client: str, skip_same: bool) -> ReviewEvent | None:
        si, sj = int(key[0]), int(key[1])
        now = time.time()
        previous = self._current(db, (si, sj))
        if skip_same and previous is decision:
            return None
        db.execute("UPDATE events SET state='discarded' WHERE kind='decide' AND state='undone'")
        cur = db.execute(
            "INSERT INTO events (time_s, kind, stamp_i_ns, stamp_j_ns, decision, previous, comment, client, target, state)"
            " VALUES (?, 'decide', ?, ?, ?, ?, ?, ?, NULL, 'done')",
            (now, si, sj, decision.value, previous.value, comment, client),
        )
        seq = int(cur.lastrowid or 0)
        self._set(db, (si, sj), decision, comment, now, seq)
        return ReviewEvent(seq, now, "decide", si, sj, decision, previous, comment, client)

    def add_manual_loop(self, loop: ManualLoop, *, comment: str = "") -> ReviewEvent | None:
        """Record a loop closure the reviewer added and accept it, in one transaction (one
        event, undoable). Adding a key that is already stored keeps its first alignment and
        only accepts it again (``None`` when it is accepted already)."""
        with self._transaction() as db:
            db.execute(
                "INSERT OR IGNORE INTO manual_loops VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(loop.stamp_i_ns), int(loop.stamp_j_ns), json.dumps([float(v) for v in loop.rel_pose]),
                 json.dumps([[float(v) for v in row] for row in loop.cov]), int(loop.inliers),
                 float(loop.rmse_m) if loop.rmse_m == loop.rmse_m else None, str(loop.method), float(loop.time_s), str(loop.client)),
            )
            return self._decide(db, loop.key, Decision.ACCEPTED, comment, loop.client, True)

    def manual_loops(self) -> list[ManualLoop]:
        """The loop closures the reviewer added, oldest first (whatever their decision now)."""
        rows = self._connect().execute(
            "SELECT stamp_i_ns, stamp_j_ns, rel, cov, inliers, rmse_m, method, time_s, client FROM manual_loops ORDER BY time_s, stamp_i_ns"
        ).fetchall()
        return [
            ManualLoop(r[0], r[1], tuple(json.loads(r[2])), tuple(tuple(x) for x in json.loads(r[3])), int(r[4]),
                       float("nan") if r[5] is None else float(r[5]), r[6], float(r[7]), r[8])
            for r in rows
        ]

    def link_landmarks(self, members: Sequence[LandmarkRef], decision: Decision | str, *, comment: str = "", client: str = "", skip_same: bool = False) -> ReviewEvent | None:
        """Record a decision on a link of tree landmarks (``members``: the landmark merged or
        split off first, then those of the other side): accepted = one tree, rejected =
        apart. The row is made once (the same members reuse it) and the decision is one event
        of the history, in one transaction."""
        if len(members) < 2:
            raise ReviewError(f"a landmark link needs two or more landmarks, got {list(members)}")
        return self._decide_row(members, Decision(decision), comment, client, skip_same)

    def decide_landmark(self, landmark: LandmarkRef, decision: Decision | str, *, comment: str = "", client: str = "", skip_same: bool = False) -> ReviewEvent | None:
        """Record a decision on one tree landmark (accepted = restored, rejected = left out)
        by its landmark key and initial position: a row of ``landmark_links`` with that one
        member, so that landmarks with the same first and last stamps keep their own."""
        return self._decide_row([landmark], Decision(decision), comment, client, skip_same)

    def _decide_row(self, members: Sequence[LandmarkRef], decision: Decision, comment: str, client: str, skip_same: bool) -> ReviewEvent | None:
        if not all(is_landmark_key((m[0], m[1])) for m in members):
            raise ReviewError(f"not landmark keys: {list(members)}")
        text = json.dumps([[int(m[0]), int(m[1]), round(float(m[2]) * 1000), round(float(m[3]) * 1000)] for m in members])
        with self._transaction() as db:
            row = db.execute("SELECT id FROM landmark_links WHERE members=?", (text,)).fetchone()
            if row is None:
                if skip_same and decision is Decision.UNDECIDED:
                    return None  # nothing to reset: no row either
                row = (db.execute("INSERT INTO landmark_links (members, time_s, client) VALUES (?, ?, ?)", (text, time.time(), client)).lastrowid,)
            return self._decide(db, link_key(int(row[0])), decision, comment, client, skip_same)

    def _landmark_rows(self) -> dict[StampKey, tuple[LandmarkRef, ...]]:
        rows = self._connect().execute("SELECT id, members FROM landmark_links ORDER BY id").fetchall()
        return {link_key(int(r[0])): tuple((int(a), int(b), x / 1000, y / 1000) for a, b, x, y in json.loads(r[1])) for r in rows}

    def landmark_links(self) -> dict[StampKey, tuple[LandmarkRef, ...]]:
        """``{event key: members}`` of every landmark link ever recorded (see
        :meth:`link_landmarks`; its current decision is in :meth:`decisions`)."""
        return {k: m for k, m in self._landmark_rows().items() if len(m) > 1}

    def landmark_refs(self) -> dict[StampKey, LandmarkRef]:
        """``{event key: landmark}`` of every landmark decided by :meth:`decide_landmark`
        (its current decision is in :meth:`decisions`)."""
        return {k: m[0] for k, m in self._landmark_rows().items() if len(m) == 1}

    def undo(self, *, client: str = "") -> ReviewEvent | None:
        """Revert the latest decision that is not undone; ``None`` when there is none."""
        return self._undo_redo("undo", client)

    def redo(self, *, client: str = "") -> ReviewEvent | None:
        """Re-apply the latest undone decision; ``None`` when nothing is undone."""
        return self._undo_redo("redo", client)

    def _undo_redo(self, kind: str, client: str) -> ReviewEvent | None:
        now = time.time()
        with self._transaction() as db:
            # The done events all precede the undone ones (a new decision discards the redo
            # stack), so undo takes the newest done event and redo the oldest undone one.
            if kind == "undo":
                row = db.execute("SELECT seq, stamp_i_ns, stamp_j_ns, decision, previous, comment FROM events WHERE kind='decide' AND state='done' ORDER BY seq DESC LIMIT 1").fetchone()
            else:
                row = db.execute("SELECT seq, stamp_i_ns, stamp_j_ns, decision, previous, comment FROM events WHERE kind='decide' AND state='undone' ORDER BY seq ASC LIMIT 1").fetchone()
            if row is None:
                return None
            target, si, sj, decided, before, comment = row
            new = Decision(before if kind == "undo" else decided)
            previous = self._current(db, (si, sj))
            cur = db.execute(
                "INSERT INTO events (time_s, kind, stamp_i_ns, stamp_j_ns, decision, previous, comment, client, target, state)"
                " VALUES (?, ?, ?, ?, ?, ?, '', ?, ?, 'done')",
                (now, kind, si, sj, new.value, previous.value, client, target),
            )
            db.execute("UPDATE events SET state=? WHERE seq=?", ("undone" if kind == "undo" else "done", target))
            seq = int(cur.lastrowid or 0)
            self._set(db, (si, sj), new, comment if kind == "redo" else "", now, seq)
        return ReviewEvent(seq, now, kind, si, sj, new, previous, "", client, target)

    @staticmethod
    def _current(db: sqlite3.Connection, key: StampKey) -> Decision:
        row = db.execute("SELECT decision FROM decisions WHERE stamp_i_ns=? AND stamp_j_ns=?", key).fetchone()
        return Decision(row[0]) if row else Decision.UNDECIDED

    @staticmethod
    def _set(db: sqlite3.Connection, key: StampKey, decision: Decision, comment: str, now: float, seq: int) -> None:
        db.execute(
            "INSERT INTO decisions VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (stamp_i_ns, stamp_j_ns) DO UPDATE SET"
            " decision=excluded.decision, comment=excluded.comment, time_s=excluded.time_s, seq=excluded.seq",
            (key[0], key[1], decision.value, comment, now, seq),
        )

    # ---------------------------------------------------------------------------- reading
    def decisions(self) -> dict[StampKey, StoredDecision]:
        """The current decision per loop closure (undecided ones included when reset)."""
        rows = self._connect().execute("SELECT stamp_i_ns, stamp_j_ns, decision, comment, time_s, seq FROM decisions ORDER BY seq").fetchall()
        return {(r[0], r[1]): StoredDecision(r[0], r[1], Decision(r[2]), r[3], r[4], r[5]) for r in rows}

    def history(self, limit: int | None = None) -> list[ReviewEvent]:
        """Events, oldest first (the newest ``limit`` when given)."""
        sql = "SELECT seq, time_s, kind, stamp_i_ns, stamp_j_ns, decision, previous, comment, client, target, state FROM events ORDER BY seq DESC"
        args: tuple[Any, ...] = ()
        if limit is not None:
            sql += " LIMIT ?"
            args = (int(limit),)
        rows = self._connect().execute(sql, args).fetchall()
        return [ReviewEvent(r[0], r[1], r[2], r[3], r[4], Decision(r[5]), Decision(r[6]), r[7], r[8], r[9], r[10]) for r in reversed(rows)]

    def can_undo(self) -> bool:
        return self._connect().execute("SELECT 1 FROM events WHERE kind='decide' AND state='done' LIMIT 1").fetchone() is not None

    def can_redo(self) -> bool:
        return self._connect().execute("SELECT 1 FROM events WHERE kind='decide' AND state='undone' LIMIT 1").fetchone() is not None

    def meta(self) -> dict[str, str]:
        return dict(self._connect().execute("SELECT key, value FROM meta").fetchall())

    def replay(self) -> dict[StampKey, Decision]:
        """The decisions obtained by folding the event log from the start; equals
        :meth:`decisions` in a consistent database (see :meth:`check`)."""
        state: dict[StampKey, Decision] = {}
        for ev in self.history():
            state[ev.key] = ev.decision
        return state

    def check(self) -> list[str]:
        """Consistency problems of the database (empty when consistent): the decisions table
        must equal the fold of the events, every event's ``previous`` must be the state
        before it, and undo/redo must reference decide events."""
        problems: list[str] = []
        state: dict[StampKey, Decision] = {}
        events = self.history()
        seqs = {ev.seq: ev for ev in events}
        for ev in events:
            before = state.get(ev.key, Decision.UNDECIDED)
            if ev.previous is not before:
                problems.append(f"event {ev.seq}: previous={ev.previous.value} but the state was {before.value}")
            if ev.kind != "decide" and (ev.target not in seqs or seqs[ev.target].kind != "decide"):
                problems.append(f"event {ev.seq}: {ev.kind} of {ev.target}, which is not a decision")
            state[ev.key] = ev.decision
        table = {k: v.decision for k, v in self.decisions().items()}
        if table != state:
            diff = sorted(set(table.items()) ^ set(state.items()))
            problems.append(f"decisions table differs from the event log at {diff[:5]}")
        return problems


def landmark_key(first_ns: int, last_ns: int) -> StampKey:
    """The store key of a landmark observed from ``first_ns`` to ``last_ns``."""
    return (-1 - int(first_ns), -1 - int(last_ns))


def is_landmark_key(key: StampKey) -> bool:
    return int(key[0]) < 0 and int(key[1]) < 0


def link_key(link_id: int) -> StampKey:
    """The event key of landmark link ``link_id`` (a row of ``landmark_links``): first
    negative, second not — no loop's, landmark's or odometry edge's key."""
    return (-1 - int(link_id), int(link_id))


def is_link_key(key: StampKey) -> bool:
    return int(key[0]) < 0 <= int(key[1])


def odometry_key(stamp_from_ns: int, stamp_to_ns: int) -> StampKey:
    """The store key of the odometry edge between keyframes stamped ``stamp_from_ns`` and
    ``stamp_to_ns`` (the second negated: neither a loop's nor a landmark's key)."""
    return (int(stamp_from_ns), -1 - int(stamp_to_ns))


def is_odometry_key(key: StampKey) -> bool:
    return int(key[0]) >= 0 and int(key[1]) < 0


def is_loop_key(key: StampKey) -> bool:
    return int(key[0]) >= 0 and int(key[1]) >= 0


def landmark_stamps(key: StampKey) -> StampKey:
    """The ``(first_ns, last_ns)`` of a landmark key (the inverse of :func:`landmark_key`)."""
    return (-1 - int(key[0]), -1 - int(key[1]))


class StampSpan(Protocol):
    """What :func:`match_keys` matches stamp keys to: an id and two stamps (a loop candidate,
    a landmark's observations, an odometry edge)."""

    @property
    def id(self) -> int: ...

    @property
    def stamp_i_ns(self) -> int: ...

    @property
    def stamp_j_ns(self) -> int: ...


@dataclass(frozen=True)
class _Span:
    """A landmark as something :func:`match_keys` matches: its observation stamps, its index."""

    id: int
    stamp_i_ns: int
    stamp_j_ns: int


def odometry_spans(stamps_from_ns: Sequence[int], stamps_to_ns: Sequence[int]) -> list[_Span]:
    """Odometry edge ``e`` from ``stamps_from_ns[e]`` to ``stamps_to_ns[e]``, keyed as stored."""
    return [_Span(e, *odometry_key(a, b)) for e, (a, b) in enumerate(zip(stamps_from_ns, stamps_to_ns, strict=True))]


def landmark_spans(first_ns: Sequence[int], last_ns: Sequence[int]) -> list[_Span]:
    """Landmark ``k`` observed from ``first_ns[k]`` to ``last_ns[k]``, keyed as stored."""
    return [
        _Span(k, *landmark_key(a, b)) for k, (a, b) in enumerate(zip(first_ns, last_ns, strict=True))
    ]


def match_keys(keys: Iterable[StampKey], loops: Sequence[StampSpan], *, tolerance_ns: int) -> dict[StampKey, int]:
    """One-to-one matching of stamp keys to loop candidates: ``{key: loop.id}``.

    A key matches a candidate whose ``stamp_i_ns`` and ``stamp_j_ns`` are both within
    ``tolerance_ns`` of it; pairs are taken nearest first (by the larger of the two
    differences), each key and each candidate at most once. Keys without a match are absent.
    """
    pairs = []
    for key in keys:
        for loop in loops:
            d = max(abs(int(loop.stamp_i_ns) - int(key[0])), abs(int(loop.stamp_j_ns) - int(key[1])))
            if d <= tolerance_ns:
                pairs.append((d, (int(key[0]), int(key[1])), loop.id))
    pairs.sort()
    out: dict[StampKey, int] = {}
    used: set[int] = set()
    for _, key, loop_id in pairs:
        if key in out or loop_id in used:
            continue
        out[key] = loop_id
        used.add(loop_id)
    return out


def match_decisions(
    stored: Mapping[StampKey, Decision] | Iterable[StoredDecision],
    loops: Sequence[LoopCandidate],
    *,
    tolerance_ns: int,
) -> tuple[dict[int, Decision], list[StampKey]]:
    """Map stored decisions (keyed by keyframe stamps) onto the loop candidates of a run
    (see :func:`match_keys`). Returns ``{loop.id: decision}`` for the matched accepted or
    rejected keys, and the keys that matched no candidate."""
    if isinstance(stored, Mapping):
        items = {(int(k[0]), int(k[1])): Decision(v) for k, v in stored.items()}
    else:
        items = {d.key: d.decision for d in stored}
    matched = match_keys(items, loops, tolerance_ns=tolerance_ns)
    out = {loop_id: items[key] for key, loop_id in matched.items() if items[key] is not Decision.UNDECIDED}
    return out, [k for k in items if k not in matched]
