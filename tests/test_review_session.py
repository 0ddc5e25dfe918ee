"""The review session on a synthetic pose graph with the real GTSAM solver: decisions,
undo/redo, restart, re-applying a review to a re-run, concurrent clients."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from synthetic.graphs import false_loops, synthetic_pose_graph

from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig
from mapreview.errors import ReviewError
from mapreview.review.session import ReviewSession
from mapreview.review.store import ReviewStore
from mapreview.types import Decision, LoopStatus


@pytest.fixture(scope="module")
def graph():
    g, _truth = synthetic_pose_graph(240, seed=3)
    bad = false_loops(g, 0.3, np.random.default_rng(1))
    return dataclasses.replace(g, loops=tuple(g.loops) + tuple(bad))


def _session(graph, path, **kw):
    return ReviewSession(graph, GlobalSolver(graph, BackendConfig()), ReviewStore(path), **kw)


def test_decisions_reoptimize_undo_redo(graph, tmp_path):
    s = _session(graph, tmp_path / "r.sqlite", background=False)
    base = s.solution.poses.copy()
    false_loop = next(lp for lp in graph.loops if lp.injected)
    assert s.solution.loop_status[s.index(false_loop.id)] == LoopStatus.DROPPED
    heard = []
    s.on_change(heard.append)
    s.accept(false_loop.id, comment="forcing a wrong closure in")
    assert s.decision(false_loop.id) is Decision.ACCEPTED
    assert s.solution.loop_status[s.index(false_loop.id)] == LoopStatus.ACCEPTED
    assert s.up_to_date
    assert np.abs(s.solution.poses[:, :2] - base[:, :2]).max() > 0.05  # a wrong constraint bends the map
    assert heard[:2] == ["decision", "solution"]
    bent = s.solution.poses.copy()
    s.undo()
    assert s.decisions == {}
    assert s.solution.loop_status[s.index(false_loop.id)] != LoopStatus.ACCEPTED
    assert np.abs(s.solution.poses[:, :2] - bent[:, :2]).max() > 0.05
    s.redo()
    assert s.decision(false_loop.id) is Decision.ACCEPTED
    assert s.history()[0].comment == "forcing a wrong closure in"
    with pytest.raises(ReviewError, match="no loop closure"):
        s.accept(10_000)
    s.close()


def test_repeated_decision_adds_no_event_and_no_solve(graph, tmp_path):
    s = _session(graph, tmp_path / "r.sqlite", background=False)
    loop = graph.loops[0]
    assert s.reset(loop.id) is None  # undecided already
    assert s.reject(loop.id) is not None
    heard: list[str] = []
    s.on_change(heard.append)
    n, version, solution = len(s.history()), s.decision_version, s.solution
    assert s.reject(loop.id) is None
    assert len(s.history()) == n and s.decision_version == version and s.solution is solution and heard == []
    assert s.can_undo()  # the redo stack and undo history are untouched
    ev = s.reject(loop.id, comment="second look: still wrong")  # a comment is kept
    assert ev is not None and ev.comment.startswith("second look") and len(s.history()) == n + 1
    s.close()


def test_restart_restores_decisions_and_state(graph, tmp_path):
    path = tmp_path / "r.sqlite"
    s = _session(graph, path, background=False)
    fake = [lp for lp in graph.loops if lp.injected][:2]
    real = next(lp for lp in graph.loops if not lp.injected)
    s.accept(fake[0].id)
    s.reject(real.id)
    s.reject(fake[1].id)
    before = s.solution.poses.copy()
    s.close()
    s.store.close()
    s2 = _session(graph, path, background=True)
    assert s2.wait_idle(60)
    assert s2.decisions == {fake[0].id: Decision.ACCEPTED, real.id: Decision.REJECTED, fake[1].id: Decision.REJECTED}
    # The restored state is the solve of the restored decisions ...
    cold = GlobalSolver(graph, BackendConfig()).solve(s2.decisions)
    assert np.abs(s2.solution.poses - cold.poses).max() < 1e-6
    # ... and matches what was shown before the restart up to the solver's warm/cold gap.
    assert np.abs(s2.solution.poses[:, :2] - before[:, :2]).max() < 0.2
    s2.close()


def test_review_reapplies_to_a_rerun_with_shifted_stamps(graph, tmp_path):
    path = tmp_path / "r.sqlite"
    s = _session(graph, path, background=False)
    target = graph.loops[3]
    s.reject(target.id)
    s.close()
    s.store.close()
    # A re-run with other settings: other candidate ids and order, stamps moved by 20 ms.
    shifted = tuple(
        dataclasses.replace(lp, id=100 + k, stamp_i_ns=lp.stamp_i_ns + 20_000_000, stamp_j_ns=lp.stamp_j_ns - 20_000_000)
        for k, lp in enumerate(reversed(graph.loops))
    )
    rerun = dataclasses.replace(graph, loops=shifted)
    s2 = _session(rerun, path, background=False, tolerance_ns=50_000_000)
    new_id = 100 + list(reversed(graph.loops)).index(target)
    assert s2.decisions == {new_id: Decision.REJECTED}
    # Deciding again on the re-run keeps writing the original row.
    s2.accept(new_id)
    assert set(s2.store.decisions()) == {(target.stamp_i_ns, target.stamp_j_ns)}
    s2.close()


def test_ten_clients_hundred_decisions_consistent(graph, tmp_path):
    s = _session(graph, tmp_path / "r.sqlite", background=True)
    ids = [lp.id for lp in graph.loops]
    errors = []
    written = []  # events acknowledged by the store (undo/redo with nothing to do write none)

    def client(c: int) -> None:
        rng = np.random.default_rng(c)
        try:
            for k in range(100):
                op = rng.integers(0, 10)
                if op == 0:
                    ev = s.undo(client=f"c{c}")
                elif op == 1:
                    ev = s.redo(client=f"c{c}")
                else:
                    ev = s.decide(int(rng.choice(ids)), [Decision.ACCEPTED, Decision.REJECTED, Decision.UNDECIDED][k % 3], client=f"c{c}")
                if ev is not None:
                    written.append(ev.seq)
        except Exception as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(c,)) for c in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    assert len(written) > 500  # a repeated decision writes nothing
    assert sorted(written) == [e.seq for e in s.history()]
    assert s.store.check() == []
    stored = {k: v.decision for k, v in s.store.decisions().items() if v.decision is not Decision.UNDECIDED}
    by_key = {(lp.stamp_i_ns, lp.stamp_j_ns): lp.id for lp in graph.loops}
    assert s.decisions == {by_key[k]: d for k, d in stored.items()}
    assert s.wait_idle(60)
    # The shown state is the solve of the final decisions.
    status = s.solution.loop_status
    for lid, d in s.decisions.items():
        assert status[s.index(lid)] == (LoopStatus.ACCEPTED if d is Decision.ACCEPTED else LoopStatus.REJECTED)
    s.close()
