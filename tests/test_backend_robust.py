"""The DCS loop classifier on a real shipped graph (GTSAM's w100, Olson's small city world):
Vertigo false loops are dropped and the solution stays at the clean one; a clean graph costs
one LM and reaches LM's objective."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from bench.robust_graphs import ate, gtsam_data_file, toro_to_g2o, vertigo_false_loops
from mapreview.backend.g2o import read_g2o
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig


@pytest.fixture(scope="module")
def w100(tmp_path_factory):
    src = gtsam_data_file("w100.graph")
    if src is None:
        pytest.skip("GTSAM's wheel ships no w100.graph here")
    path = tmp_path_factory.mktemp("w100") / "w100.g2o"
    toro_to_g2o(src, path)
    return read_g2o(path)


def _gaussian_problem(graph):
    fg = gtsam.NonlinearFactorGraph()
    fg.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*graph.initial[0]), gtsam.noiseModel.Diagonal.Sigmas([1e-4, 1e-4, 1e-5])))
    edges = [(i, j, r, c) for i, j, r, c in zip(graph.odom_from, graph.odom_to, graph.odom_rel, graph.odom_cov, strict=True)]
    edges += [(lp.i, lp.j, lp.rel_pose, lp.cov) for lp in graph.loops]
    for i, j, r, c in edges:
        fg.add(gtsam.BetweenFactorPose2(X(int(i)), X(int(j)), gtsam.Pose2(*r), gtsam.noiseModel.Gaussian.Covariance(c)))
    v = gtsam.Values()
    for k, p in enumerate(graph.initial):
        v.insert(X(k), gtsam.Pose2(*p))
    return fg, v


def _values(poses):
    v = gtsam.Values()
    for k, p in enumerate(poses):
        v.insert(X(k), gtsam.Pose2(*p))
    return v


@pytest.fixture(scope="module")
def clean_lm(w100):
    fg, v = _gaussian_problem(w100)
    out = gtsam.LevenbergMarquardtOptimizer(fg, v, gtsam.LevenbergMarquardtParams()).optimize()
    poses = np.array([[out.atPose2(X(k)).x(), out.atPose2(X(k)).y(), out.atPose2(X(k)).theta()] for k in range(w100.n_poses)])
    return fg, poses


def test_clean_graph_keeps_every_loop_at_lm_objective(w100, clean_lm):
    fg, lm_poses = clean_lm
    sol = GlobalSolver(w100, BackendConfig()).solve()
    assert np.all(sol.loop_weight == 1.0)
    ours = fg.error(_values(sol.poses))
    lm = fg.error(_values(lm_poses))
    assert ours <= 1.01 * lm
    assert ate(sol.poses, lm_poses) < 1e-3


@pytest.mark.parametrize(("ratio", "seed"), [(0.1, 0), (0.2, 1), (0.5, 2)])
def test_vertigo_false_loops_are_dropped(w100, clean_lm, ratio, seed):
    _, lm_poses = clean_lm
    false = vertigo_false_loops(w100, int(round(ratio * len(w100.loops))), np.random.default_rng(seed))
    g = replace(w100, loops=w100.loops + false)
    injected = np.array([lp.injected for lp in g.loops])
    sol = GlobalSolver(g, BackendConfig()).solve()
    kept = sol.loop_weight > 0.5
    true_kept = int(np.sum(kept & ~injected))
    precision = true_kept / max(int(kept.sum()), 1)
    recall = true_kept / int((~injected).sum())
    assert precision >= 0.99
    assert recall >= 0.9
    # the poses stay near the clean optimum: within 30 cm RMS on a world of 1 m steps (a false
    # loop that the graph can nearly satisfy may be kept: 0.24 m for the 20 % case)
    assert ate(sol.poses, lm_poses) < 0.3


def test_clean_city_subgraph_reaches_lm_objective(tmp_path):
    """The first 1000 poses of w10000 (Olson's city10000; 3000 loops with nominal identity
    information): nothing to reject, every loop kept, LM's objective."""
    src = gtsam_data_file("w10000.graph")
    if src is None:
        pytest.skip("GTSAM's wheel ships no w10000.graph here")
    path = tmp_path / "w1000.g2o"
    toro_to_g2o(src, path, max_poses=1000)
    graph = read_g2o(path)
    fg, v = _gaussian_problem(graph)
    lm = fg.error(gtsam.LevenbergMarquardtOptimizer(fg, v, gtsam.LevenbergMarquardtParams()).optimize())
    sol = GlobalSolver(graph, BackendConfig()).solve()
    assert np.all(sol.loop_weight == 1.0)
    assert fg.error(_values(sol.poses)) <= 1.01 * lm


@pytest.mark.parametrize(("ratio", "seed"), [(0.2, 1), (0.5, 2)])
def test_sequential_classifier_drops_false_loops(w100, clean_lm, ratio, seed):
    """The time-ordered DCS classifier (the one for graphs with many candidates), forced on
    w100 in two chunks of 50 poses: the false loops are dropped, every true one kept."""
    _, lm_poses = clean_lm
    false = vertigo_false_loops(w100, int(round(ratio * len(w100.loops))), np.random.default_rng(seed))
    g = replace(w100, loops=w100.loops + false)
    injected = np.array([lp.injected for lp in g.loops])
    config = BackendConfig(robust_sequential_min_loops=1, robust_sequential_chunk=50)
    sol = GlobalSolver(g, config).solve()
    kept = sol.loop_weight > 0.5
    assert int(np.sum(kept & injected)) <= 1  # one false loop of 20 % seed 1 fits the truth
    assert int(np.sum(~kept & ~injected)) == 0
    assert ate(sol.poses, lm_poses) < 0.3


def test_sequential_classifier_keeps_a_clean_graph(w100, clean_lm):
    """On a clean graph the time-ordered classifier ends in the nothing-to-reject check: every
    loop kept, LM's objective."""
    fg, lm_poses = clean_lm
    config = BackendConfig(robust_sequential_min_loops=1, robust_sequential_chunk=50)
    sol = GlobalSolver(w100, config).solve()
    assert np.all(sol.loop_weight == 1.0)
    assert fg.error(_values(sol.poses)) <= 1.01 * fg.error(_values(lm_poses))


def test_correct_information_is_not_tightened(tmp_path):
    """A generated Manhattan world (correct information, known truth) with 10 % Vertigo false
    loops: the noise-scale estimate stays at the nominal information, so no true loop is
    dropped (the median residual alone, which ignores what the optimum absorbs, tightened the
    test and dropped ~1.7 % of them), and no false loop is kept."""
    from robust_graphs import manhattan_g2o

    path = tmp_path / "manhattan.g2o"
    truth = manhattan_g2o(path, 1200, seed=3)
    clean = read_g2o(path)
    false = vertigo_false_loops(clean, int(round(0.1 * len(clean.loops))), np.random.default_rng(0))
    g = replace(clean, loops=clean.loops + false)
    injected = np.array([lp.injected for lp in g.loops])
    sol = GlobalSolver(g, BackendConfig()).solve()
    kept = sol.loop_weight > 0.5
    assert len(clean.loops) >= 50  # enough candidates for the noise-scale estimate
    assert int(np.sum(kept & injected)) == 0
    assert int(np.sum(~kept & ~injected)) <= 0.005 * len(clean.loops)
    clean_sol = GlobalSolver(clean, BackendConfig()).solve()
    assert ate(sol.poses, truth) <= 1.05 * ate(clean_sol.poses, truth)
