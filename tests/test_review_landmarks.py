"""Landmark decisions flow like loop decisions: saved in the review store at once, into the
solver's next solve, undone and redone in one history with the loops, restored on restart."""

from __future__ import annotations

from synthetic.graphs import corridor_graph

from mapreview.backend.landmarks import MOVING, RESTORED, REVIEWER
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig
from mapreview.review.session import ReviewSession
from mapreview.review.store import ReviewStore, is_landmark_key, landmark_key, landmark_stamps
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
