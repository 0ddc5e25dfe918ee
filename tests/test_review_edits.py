"""Review edits beyond loop decisions, on synthetic pose graphs with truth: a loop closure the
detector missed added by hand (persisted, undoable, restored on restart, re-optimized) and a bad
odometry edge rejected (replaced by a constant-velocity stand-in)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic.graphs import synthetic_pose_graph

from mapreview.backend.graph import odometry_fallback
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig
from mapreview.errors import ReviewError
from mapreview.geometry import relative
from mapreview.review.session import ReviewSession
from mapreview.review.store import ReviewStore
from mapreview.types import Decision


def _ate(poses: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((poses[:, :2] - truth[:, :2]) ** 2, axis=1))))


@pytest.fixture
def drifting():
    """A lawn-mower flight with odometry drift and no loop closures at all, and the one loop
    the detector 'missed': the last keyframe against the first row's keyframe below it."""
    graph, truth = synthetic_pose_graph(300, seed=4, odom_sigma=(0.03, 0.03, 0.004))
    graph = replace(graph, loops=())
    j = 259
    d = np.hypot(*(truth[:j, :2] - truth[j, :2]).T)
    d[j - 50:] = np.inf
    i = int(np.argmin(d))
    return graph, truth, i, j


def _session(graph, path, **kw):
    store = ReviewStore(path)
    return store, ReviewSession(graph, GlobalSolver(graph, BackendConfig(use_landmarks=False)), store, background=False, **kw)


def test_an_added_loop_is_persisted_undoable_and_closes_the_drift(drifting, tmp_path):
    graph, truth, i, j = drifting
    db = tmp_path / "review.sqlite"
    store, s = _session(graph, db)
    before = _ate(s.solution.poses, truth)
    rel = relative(truth[i], truth[j])
    loop_id, ev = s.add_loop(j, i, rel, np.diag([0.05, 0.05, 0.01]) ** 2, inliers=7, rmse_m=0.03, method="features", client="a")
    assert ev is not None and ev.decision is Decision.ACCEPTED and s.is_manual(loop_id)
    assert (s.loop(loop_id).i, s.loop(loop_id).j) == (i, j)
    after = _ate(s.solution.poses, truth)
    k = s.index(loop_id)
    err_j0 = float(np.hypot(*(relative(s.previous_solution.poses[i], s.previous_solution.poses[j]) - rel)[:2]))
    err_j = float(np.hypot(*(relative(s.solution.poses[i], s.solution.poses[j]) - rel)[:2]))
    print(f"ATE to truth: no loops {before:.3f} m, with the added loop {after:.3f} m; keyframes {i}-{j} off by {err_j0:.3f} -> {err_j:.3f} m; loop residual {s.solution.loop_residual[k]:.2f}")
    assert after < 0.8 * before and err_j < 0.3 * err_j0
    assert s.solution.loop_status[k] == "accepted"
    # adding it again records nothing
    assert s.add_loop(i, j, rel, np.eye(3))[1] is None
    # undo takes it out of the graph: the solution is the one without it
    s.undo(client="a")
    assert s.decision(loop_id) is Decision.UNDECIDED
    assert _ate(s.solution.poses, truth) == pytest.approx(before, rel=1e-3)
    s.redo(client="a")
    assert _ate(s.solution.poses, truth) == pytest.approx(after, rel=1e-3)
    assert store.check() == []
    s.close()
    store.close()
    # restart: the loop, its alignment and its decision are restored
    store2, s2 = _session(graph, db)
    (lid2,) = s2.manual
    assert s2.decision(lid2) is Decision.ACCEPTED and (s2.loop(lid2).i, s2.loop(lid2).j) == (i, j)
    np.testing.assert_allclose(s2.loop(lid2).rel_pose, rel)
    assert _ate(s2.solution.poses, truth) == pytest.approx(after, rel=1e-3)
    # a detected loop closure's keyframes are refused
    with pytest.raises(ReviewError):
        s2.add_loop(3, 3, rel, np.eye(3))
    s2.close()
    store2.close()


def test_a_rejected_odometry_edge_is_replaced_by_the_constant_velocity_stand_in(tmp_path):
    graph, truth = synthetic_pose_graph(200, seed=2)
    bad = 57
    rel = graph.odom_rel.copy()
    rel[bad] += [2.0, -1.5, 0.6]  # a wrong scan match with an optimistic covariance
    graph = replace(graph, odom_rel=rel)
    store, s = _session(graph, tmp_path / "r.sqlite")
    sol0 = s.solution
    # the robust solver drops the true loops across the bad edge
    crossing = [k for k, lp in enumerate(graph.loops) if lp.i <= bad < lp.j]
    assert crossing and all(sol0.loop_status[k] == "undecided-dropped" for k in crossing)
    before = _ate(sol0.poses, truth)
    ev = s.decide_odometry(bad, Decision.REJECTED, client="a")
    assert ev is not None and s.odometry_decision(bad) is Decision.REJECTED
    assert s.decide_odometry(bad, Decision.REJECTED) is None  # repeated: no event
    after = _ate(s.solution.poses, truth)
    print(f"ATE to truth: with the bad edge {before:.3f} m, edge rejected {after:.3f} m")
    assert after < 0.3 * before
    assert all(s.solution.loop_status[k] == "undecided-kept" for k in range(len(graph.loops)))
    assert int(np.argmax(s.solution.odom_residual)) == bad
    # the stand-in is the neighbours' motion, not the bad measurement
    (stand_in, cov), = odometry_fallback(graph, [bad]).values()
    np.testing.assert_allclose(stand_in, graph.odom_rel[bad + 1], atol=0.1)
    assert np.all(np.sqrt(np.diag(cov)) >= 0.2)
    # the residual of the rejected edge is still reported against its measurement
    assert s.solution.odom_residual[bad] > 10
    s.undo()
    assert _ate(s.solution.poses, truth) == pytest.approx(before, rel=1e-3)
    s.redo()
    s.close()
    store.close()
    store2, s2 = _session(graph, tmp_path / "r.sqlite")
    assert s2.odometry_decisions == {bad: Decision.REJECTED}
    assert _ate(s2.solution.poses, truth) == pytest.approx(after, rel=1e-3)
    s2.close()
    store2.close()
