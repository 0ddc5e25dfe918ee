"""Known-answer tests of the GTSAM back-end: square loop, zero residual, frame invariance,
robust loops under review decisions, warm start, window, marginals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic.graphs import (
    false_loops,
    synthetic_flight,
    synthetic_pose_graph,
    transformed,
)

from mapreview.backend import build_graph
from mapreview.backend.graph import with_loops
from mapreview.backend.solver import GlobalSolver, frontend_solution, solve_window
from mapreview.config import BackendConfig
from mapreview.errors import ConfigError, SolverError
from mapreview.geometry import compose, inverse, relative, trajectory_errors, wrap_angle
from mapreview.types import Decision, LoopCandidate, LoopStatus, PoseGraph


def _chain_graph(initial, odom, loops=()) -> PoseGraph:
    k = len(initial)
    cov = np.diag([0.2**2, 0.2**2, 0.1**2])
    return PoseGraph(
        stamp_ns=np.arange(k, dtype=np.int64) * 10**9,
        initial=np.asarray(initial, float),
        z_m=np.zeros(k),
        odom_from=np.arange(k - 1),
        odom_to=np.arange(1, k),
        odom_rel=np.asarray(odom, float),
        odom_cov=np.tile(cov, (k - 1, 1, 1)),
        landmark_xy=np.zeros((0, 2)),
        landmark_radius_m=np.zeros(0),
        obs_pose=np.zeros(0, dtype=np.int64),
        obs_landmark=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
        obs_cov=np.zeros((0, 2, 2)),
        loops=tuple(loops),
    )


def _loop(cid, i, j, rel, cov=None, injected=False, initial=None) -> LoopCandidate:
    rel = np.asarray(rel, float)
    prior = relative(initial[i], initial[j]) if initial is not None else rel
    return LoopCandidate(
        id=cid,
        i=i,
        j=j,
        stamp_i_ns=i * 10**9,
        stamp_j_ns=j * 10**9,
        rel_pose=rel,
        cov=np.diag([0.2**2, 0.2**2, 0.1**2]) if cov is None else cov,
        matches=np.zeros((0, 2), dtype=np.int64),
        inliers=8,
        rmse_m=0.05,
        odom_disagreement=rel - prior,
        injected=injected,
    )


def test_five_pose_square_loop_solved_to_1e4():
    # GTSAM's Pose2SLAMExample: a square with a loop from x5 back to x2, noisy initial guess
    initial = [
        [0.5, 0.0, 0.2],
        [2.3, 0.1, -0.2],
        [4.1, 0.1, np.pi / 2],
        [4.0, 2.0, np.pi],
        [2.1, 2.1, -np.pi / 2],
    ]
    odom = [[2, 0, 0], [2, 0, np.pi / 2], [2, 0, np.pi / 2], [2, 0, np.pi / 2]]
    initial[0] = [0.0, 0.0, 0.0]  # the gauge: our prior holds the first pose at its initial value
    z52 = np.array([2.0, 0.0, np.pi / 2])  # x2 seen from x5
    loop = _loop(0, 1, 4, inverse(z52))
    graph = _chain_graph(initial, odom, [loop])
    for decisions in (None, {0: Decision.ACCEPTED}):
        sol = GlobalSolver(graph, BackendConfig()).solve(decisions)
        expected = np.array(
            [[0, 0, 0], [2, 0, 0], [4, 0, np.pi / 2], [4, 2, np.pi], [2, 2, -np.pi / 2]]
        )
        d = sol.poses - expected
        d[:, 2] = wrap_angle(d[:, 2])
        assert np.abs(d).max() < 1e-4
        assert sol.loop_weight[0] == 1.0
        assert sol.loop_status[0] in (LoopStatus.KEPT, LoopStatus.ACCEPTED)


def test_noise_free_odometry_and_correct_loop_give_zero_residual():
    graph, truth = synthetic_pose_graph(600, odom_sigma=(0, 0, 0), loop_sigma=(0, 0, 0))
    # the generator's covariances are zero here: give them a scale, the measurements stay exact
    graph = dataclasses.replace(
        graph,
        odom_cov=np.tile(np.diag([1e-4, 1e-4, 1e-6]), (graph.n_poses - 1, 1, 1)),
        loops=tuple(dataclasses.replace(lp, cov=np.diag([1e-3, 1e-3, 1e-4])) for lp in graph.loops),
    )
    assert len(graph.loops) > 0
    sol = GlobalSolver(graph).solve()
    assert sol.final_error < 1e-12
    assert np.abs(sol.loop_residual).max() < 1e-6
    assert np.abs(sol.odom_residual).max() < 1e-6
    assert np.abs(sol.poses[:, :2] - truth[:, :2]).max() < 1e-6
    assert all(s is LoopStatus.KEPT for s in sol.loop_status)


@pytest.fixture(scope="module")
def flight():
    return synthetic_flight(1, n_keyframes=200, duration_s=150.0)


@pytest.fixture(scope="module")
def graph(flight):
    return build_graph(flight.frontend, BackendConfig())


def test_global_removes_drift_and_trees_are_accurate(flight, graph):
    assert len(graph.loops) >= 10
    sol = GlobalSolver(graph).solve()
    fe = trajectory_errors(flight.frontend.poses, flight.truth)["ate_rmse_m"]
    gl = trajectory_errors(sol.poses, flight.truth)["ate_rmse_m"]
    assert gl < fe / 5
    # trees: each landmark against the nearest true tree, in the truth's frame
    d = np.linalg.norm(sol.landmark_xy[:, None] - flight.trees_xy[None], axis=2).min(1)
    assert np.sqrt(np.mean(d**2)) < 0.05


def test_transformed_graph_gives_transformed_solution(graph):
    T = np.array([12.0, -7.0, 0.9])
    a = GlobalSolver(graph).solve()
    b = GlobalSolver(transformed(graph, T)).solve()
    moved = compose(T, a.poses)
    d = moved - b.poses
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-4
    lm = (
        a.landmark_xy @ np.array([[np.cos(T[2]), np.sin(T[2])], [-np.sin(T[2]), np.cos(T[2])]])
        + T[:2]
    )
    assert np.abs(lm - b.landmark_xy).max() < 1e-4
    np.testing.assert_array_equal(a.loop_weight, b.loop_weight)


@pytest.fixture(scope="module")
def graph_with_false(graph):
    fake = false_loops(graph, 0.2, np.random.default_rng(3))
    return with_loops(graph, graph.loops + fake), {lp.id for lp in fake}


@pytest.mark.parametrize("robust", ["dcs", "gnc", "pcm"])
def test_injected_false_loops_are_dropped(graph_with_false, robust):
    g, fake = graph_with_false
    sol = GlobalSolver(g, BackendConfig(robust=robust)).solve()
    status = {lp.id: s for lp, s in zip(g.loops, sol.loop_status, strict=True)}
    assert all(status[c] is LoopStatus.DROPPED for c in fake)
    true_kept = [status[lp.id] is LoopStatus.KEPT for lp in g.loops if lp.id not in fake]
    assert np.mean(true_kept) >= 0.95


def test_decisions_override_the_robust_classifier(graph_with_false):
    g, fake = graph_with_false
    solver = GlobalSolver(g)
    base = solver.solve()
    false_id = min(fake)
    c_false = next(c for c, lp in enumerate(g.loops) if lp.id == false_id)
    true_id = next(lp.id for lp in g.loops if lp.id not in fake)
    c_true = next(c for c, lp in enumerate(g.loops) if lp.id == true_id)
    assert base.loop_status[c_false] is LoopStatus.DROPPED
    forced = solver.solve({false_id: Decision.ACCEPTED})
    assert forced.loop_status[c_false] is LoopStatus.ACCEPTED and forced.loop_weight[c_false] == 1.0
    # the accepted false loop pulls the trajectory: its residual falls, the poses move
    assert forced.loop_residual[c_false] < base.loop_residual[c_false]
    assert np.abs(forced.poses[:, :2] - base.poses[:, :2]).max() > 0.05
    out = solver.solve({true_id: Decision.REJECTED})
    assert out.loop_status[c_true] is LoopStatus.REJECTED and out.loop_weight[c_true] == 0.0
    # rejected means absent: the same as a graph without it
    without = with_loops(g, tuple(lp for lp in g.loops if lp.id != true_id))
    ref = GlobalSolver(without).solve()
    d = ref.poses - out.poses
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-4


def test_warm_start_after_a_decision_equals_cold_solve(graph_with_false):
    g, fake = graph_with_false
    true_id = next(lp.id for lp in g.loops if lp.id not in fake)
    decisions = {true_id: Decision.REJECTED, min(fake): Decision.REJECTED}
    warm = GlobalSolver(g)
    warm.solve()
    w = warm.solve(decisions)
    c = GlobalSolver(g).solve(decisions)
    d = w.poses - c.poses
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-5
    np.testing.assert_array_equal(w.loop_weight, c.loop_weight)
    assert w.final_error == pytest.approx(c.final_error, rel=1e-6, abs=1e-9)


def test_unknown_decision_and_bad_robust_option_raise(graph):
    with pytest.raises(SolverError, match="unknown loop closure id"):
        GlobalSolver(graph).solve({10_000: Decision.ACCEPTED})
    with pytest.raises(ConfigError, match="robust"):
        GlobalSolver(graph, BackendConfig(robust="magic"))


def test_marginal_covariance_is_positive_and_grows_away_from_the_gauge(graph):
    solver = GlobalSolver(graph)
    solver.solve()
    c0 = solver.marginal_covariance(0)
    cm = solver.marginal_covariance(graph.n_poses // 2)
    assert c0.shape == (3, 3) and cm.shape == (3, 3)
    assert np.all(np.linalg.eigvalsh(cm) > 0)
    assert np.trace(cm) > np.trace(c0)
    with pytest.raises(SolverError):
        solver.marginal_covariance(graph.n_poses)


@pytest.mark.parametrize("smoother", ["incremental", "batch"])
def test_window_is_between_frontend_and_global(flight, graph, smoother):
    cfg = BackendConfig(window_smoother=smoother)
    win = solve_window(graph, cfg)
    assert win.kind == "window" and win.poses.shape == graph.initial.shape
    fe = trajectory_errors(frontend_solution(graph).poses, flight.truth)["ate_rmse_m"]
    wi = trajectory_errors(win.poses, flight.truth)["ate_rmse_m"]
    assert wi < fe
    # the first pose is the gauge
    assert np.abs(win.poses[0] - graph.initial[0]).max() < 1e-3


def test_window_without_landmarks_follows_odometry(graph):
    win = solve_window(graph, BackendConfig(use_landmarks=False))
    # odometry alone, no loops inside the window: the smoother reproduces dead reckoning
    d = win.poses - graph.initial
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-3


def test_frontend_solution_is_the_initial_guess(graph):
    sol = frontend_solution(graph)
    np.testing.assert_array_equal(sol.poses, graph.initial)
    assert sol.kind == "frontend" and len(sol.loop_residual) == len(graph.loops)
    assert all(s is LoopStatus.DROPPED for s in sol.loop_status)


def test_window_in_batches_matches_one_update_per_keyframe(flight, graph):
    one = solve_window(graph, BackendConfig(window_batch=1))
    five = solve_window(graph, BackendConfig(window_batch=5))
    fe = trajectory_errors(graph.initial, flight.truth)["ate_rmse_m"]
    a = trajectory_errors(one.poses, flight.truth)["ate_rmse_m"]
    b = trajectory_errors(five.poses, flight.truth)["ate_rmse_m"]
    assert b < fe and a < fe
    # the same estimator: a pose leaves the window with at most 4 keyframes less of the future
    assert abs(a - b) < 0.1 * a
    assert np.abs(one.poses[:, :2] - five.poses[:, :2]).max() < 0.05
