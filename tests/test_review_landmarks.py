"""Landmark decisions flow like loop decisions: saved in the review store at once, into the
solver's next solve, undone and redone in one history with the loops, restored on restart."""

from __future__ import annotations

import sqlite3
from dataclasses import replace

import numpy as np
import pytest
from synthetic.graphs import corridor_graph

from mapreview.backend.landmarks import MOVING, RESTORED, REVIEWER
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig, Config
from mapreview.review.session import ReviewSession
from mapreview.review.store import (
    SCHEMA_VERSION,
    ReviewStore,
    is_landmark_key,
    landmark_key,
    landmark_stamps,
)
from mapreview.types import Decision


def test_landmark_keys_never_clash_with_loop_keys():
    key = landmark_key(1_700_000_000_000_000_000, 1_700_000_005_000_000_000)
    assert is_landmark_key(key) and not is_landmark_key((0, 10))
    assert landmark_stamps(key) == (1_700_000_000_000_000_000, 1_700_000_005_000_000_000)
    assert landmark_key(0, 0) != (0, 0)


def test_restore_and_reject_landmarks_persist_and_re_optimize(tmp_path):
    graph, truth, mover, _ = corridor_graph(1, mover_speed_mps=0.8, stem_step_m=5.0)
    db = tmp_path / "review.sqlite"
    store = ReviewStore(db)
    session = ReviewSession(graph, GlobalSolver(graph, BackendConfig()), store, background=False)
    first = session.solution
    assert first.landmark_reason[mover] == MOVING
    session.restore_landmark(mover, comment="it is a pole")
    assert session.landmark_decision(mover) is Decision.ACCEPTED
    sol = session.solution
    assert sol.landmark_status[mover] == "kept" and sol.landmark_reason[mover] == RESTORED
    session.reject_landmark(0)
    assert session.solution.landmark_reason[0] == REVIEWER
    hist = session.history()
    assert [session.landmark_of_event(e) for e in hist] == [mover, 0]
    assert hist[0].comment == "it is a pole"
    # undo covers landmark decisions too
    session.undo()
    assert session.landmark_decision(0) is Decision.UNDECIDED
    # back to the tests (with the restored mover dragging the poses they may leave it out)
    assert session.solution.landmark_reason[0] != REVIEWER
    assert store.check() == []
    session.close()
    store.close()

    # a restart on the same database restores the review
    store2 = ReviewStore(db)
    again = ReviewSession(graph, GlobalSolver(graph, BackendConfig()), store2, background=False)
    assert again.landmark_decisions == {mover: Decision.ACCEPTED}
    assert again.decisions == {}
    assert again.solution.landmark_reason[mover] == RESTORED
    again.reset_landmark(mover)
    assert again.solution.landmark_reason[mover] == MOVING
    again.close()
    store2.close()


@pytest.fixture(scope="module")
def forest_run(forest_log, tmp_path_factory):
    """The sample forest flight through the pipeline, and its two landmarks whose first and
    last observations have the same stamps (306 landmarks, one such pair)."""
    from mapreview.pipeline import run

    r = run([forest_log], Config(), cache_dir=tmp_path_factory.mktemp("cache"))
    g = r.graph
    stamps = np.asarray(g.stamp_ns, dtype=np.int64)[g.obs_pose]
    spans: dict[tuple[int, int], list[int]] = {}
    for k in range(len(g.landmark_xy)):
        st = stamps[g.obs_landmark == k]
        spans.setdefault((int(st.min()), int(st.max())), []).append(k)
    pairs = [ids for ids in spans.values() if len(ids) > 1]
    assert len(pairs) == 1 and len(pairs[0]) == 2, pairs
    return r, tuple(pairs[0])


def _forest_session(r, graph, db) -> ReviewSession:
    return ReviewSession(graph, GlobalSolver(graph, Config().backend), ReviewStore(db), background=False)


def test_landmarks_with_the_same_stamps_keep_their_own_decision(forest_run, tmp_path):
    r, (a, b) = forest_run
    db = tmp_path / "review.sqlite"
    s = _forest_session(r, r.graph, db)
    s.reject_landmark(b)
    assert s.landmark_decisions == {b: Decision.REJECTED}
    s.store.close()

    # a restart: the landmark rejected is still the one rejected, not its twin
    s = _forest_session(r, r.graph, db)
    assert s.landmark_decisions == {b: Decision.REJECTED}
    sol = s.solution
    assert sol.landmark_reason[b] == REVIEWER and sol.landmark_reason[a] != REVIEWER
    s.restore_landmark(a)
    assert s.landmark_decisions == {a: Decision.ACCEPTED, b: Decision.REJECTED}
    assert [s.landmark_of_event(e) for e in s.history()] == [b, a]
    assert s.store.check() == [] and s.unmatched == []
    s.store.close()

    # a re-run that numbers the landmarks otherwise gets both decisions back
    g = r.graph
    perm = np.random.default_rng(0).permutation(len(g.landmark_xy))  # old index -> new index
    inv = np.argsort(perm)
    rerun = replace(g, landmark_xy=g.landmark_xy[inv], landmark_radius_m=g.landmark_radius_m[inv], obs_landmark=perm[g.obs_landmark])
    s = _forest_session(r, rerun, db)
    assert s.landmark_decisions == {int(perm[a]): Decision.ACCEPTED, int(perm[b]): Decision.REJECTED}
    s.store.close()


def test_a_store_of_schema_1_still_loads(forest_run, tmp_path):
    """Schema 1 keyed a landmark's decision by its first and last stamps only: such rows still
    apply (ambiguous only between landmarks with the same stamps) and keep being written."""
    r, (a, b) = forest_run
    g = r.graph
    stamps = np.asarray(g.stamp_ns, dtype=np.int64)[g.obs_pose]
    key = {k: landmark_key(int(stamps[g.obs_landmark == k].min()), int(stamps[g.obs_landmark == k].max())) for k in (0, a)}
    db = tmp_path / "review.sqlite"
    with ReviewStore(db) as store:
        store.decide(key[0], Decision.REJECTED)
        store.decide(key[a], Decision.REJECTED)
    with sqlite3.connect(db) as raw:
        raw.execute("UPDATE meta SET value='1' WHERE key='schema'")
    s = _forest_session(r, g, db)
    assert s.store.meta()["schema"] == str(SCHEMA_VERSION)
    assert s.landmark_decisions[0] is Decision.REJECTED
    twin = next(k for k, d in s.landmark_decisions.items() if k != 0)
    assert twin in (a, b) and len(s.landmark_decisions) == 2
    # a decision on a landmark of an old row is written to that row
    s.restore_landmark(0)
    assert s.landmark_decisions[0] is Decision.ACCEPTED
    assert s.store.decisions()[key[0]].decision is Decision.ACCEPTED and s.store.landmark_refs() == {}
    s.store.close()
