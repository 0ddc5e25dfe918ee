"""Loop landmark ties: a stem seen on two passes is held as one by an accepted (or kept) loop,
and is free again when the reviewer rejects the loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic.graphs import synthetic_flight

from mapreview.backend import build_graph
from mapreview.backend.g2o import read_g2o, write_g2o
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig
from mapreview.types import Decision, LoopStatus


@pytest.fixture(scope="module")
def graph():
    # 1.5 laps: the second half-lap flies over the first one's trees with a drifted estimate
    f = synthetic_flight(1, n_keyframes=200, duration_s=150.0, odom_bias=(0.0, 0.01, 0.003))
    return build_graph(f.frontend, BackendConfig())


def _separation(graph, sol) -> np.ndarray:
    t = graph.loop_landmark_ties
    return np.linalg.norm(sol.landmark_xy[t[:, 2]] - sol.landmark_xy[t[:, 3]], axis=1)


def test_ties_come_from_the_loops_matched_trees(graph) -> None:
    ties = graph.loop_landmark_ties
    assert ties.shape[1] == 4 and len(ties) > 0
    pairs = {(lp.i, lp.j) for lp in graph.loops}
    assert all((int(i), int(j)) in pairs for i, j, _, _ in ties)
    assert (ties[:, 2] != ties[:, 3]).all()
    # the two landmarks of a tie are observed at the loop's two keyframes
    obs = set(zip(graph.obs_pose.tolist(), graph.obs_landmark.tolist(), strict=True))
    assert all((int(i), int(a)) in obs and (int(j), int(b)) in obs for i, j, a, b in ties)


def test_tied_landmarks_coincide_and_rejecting_frees_them(graph) -> None:
    solver = GlobalSolver(graph, BackendConfig())
    kept = solver.solve()
    assert all(s is LoopStatus.KEPT for s in kept.loop_status)
    sep_kept = _separation(graph, kept)
    # one stem: well inside the maps' "same circle" test (5 cm)
    assert sep_kept.max() < 0.02

    # without ties the same loops leave the two passes' landmarks further apart
    free = GlobalSolver(graph, BackendConfig(loop_landmark_ties=False)).solve()
    assert np.median(_separation(graph, free)) > 2 * np.median(sep_kept)

    # rejecting every loop removes its ties: the warm re-solve reaches the same optimum as a
    # solver that never had ties (both minimise the odometry and observations only)
    reject = {lp.id: Decision.REJECTED for lp in graph.loops}
    rejected = solver.solve(reject)
    assert all(s is LoopStatus.REJECTED for s in rejected.loop_status)
    plain = GlobalSolver(graph, BackendConfig(loop_landmark_ties=False)).solve(reject)
    assert rejected.final_error == pytest.approx(plain.final_error, rel=1e-3)
    assert np.median(_separation(graph, rejected)) > 2 * np.median(sep_kept)

    # accepting one loop again ties exactly its pairs
    lp = graph.loops[0]
    one = solver.solve({**reject, lp.id: Decision.ACCEPTED})
    mine = (graph.loop_landmark_ties[:, 0] == lp.i) & (graph.loop_landmark_ties[:, 1] == lp.j)
    assert mine.any()
    assert _separation(graph, one)[mine].max() < 0.02


def test_ties_survive_g2o(graph, tmp_path) -> None:
    path = tmp_path / "g.g2o"
    write_g2o(path, graph)
    back = read_g2o(path)
    np.testing.assert_array_equal(back.loop_landmark_ties, graph.loop_landmark_ties)
    assert "# MAPREVIEW_TIE" in path.read_text()


def test_ties_off_builds_none(graph) -> None:
    f = synthetic_flight(1, n_keyframes=200, duration_s=150.0, odom_bias=(0.0, 0.01, 0.003))
    g = build_graph(f.frontend, dataclasses.replace(BackendConfig(), loop_landmark_ties=False))
    assert len(g.loop_landmark_ties) == 0 and len(g.loops) == len(graph.loops)


def test_landmark_groups_follow_the_loops_in_the_solution(graph) -> None:
    from mapreview.backend.graph import landmark_groups

    n = len(graph.landmark_xy)
    solver = GlobalSolver(graph, BackendConfig())
    kept = solver.solve()
    groups = landmark_groups(graph, kept.loop_weight)
    assert groups.shape == (n,) and (groups <= np.arange(n)).all()
    t = graph.loop_landmark_ties
    assert (groups[t[:, 2]] == groups[t[:, 3]]).all()
    assert len(np.unique(groups)) < n
    # members of a group are one stem in the solution
    for g in np.unique(groups):
        xy = kept.landmark_xy[groups == g]
        assert np.linalg.norm(xy - xy.mean(0), axis=1).max() < 0.02
    # no loop in: every landmark is its own group
    none = landmark_groups(graph, np.zeros(len(graph.loops)))
    np.testing.assert_array_equal(none, np.arange(n))
