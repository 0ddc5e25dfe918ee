"""Landmarks earn their place: a moving object and a wrong association are left out of the
global solve with their reason, the observation noise is calibrated from the data, and the
reviewer's landmark decisions override the tests."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.graphs import corridor_graph

from mapreview.backend.landmarks import (
    INCONSISTENT,
    MOVING,
    RESIDUAL,
    RESTORED,
    REVIEWER,
    observation_sigma,
    residual_scale,
    screen_landmarks,
)
from mapreview.backend.solver import GlobalSolver, solve_window
from mapreview.config import BackendConfig
from mapreview.geometry import trajectory_errors
from mapreview.types import Decision


def _ate(poses, truth) -> float:
    return trajectory_errors(poses, truth)["ate_rmse_m"]


def test_a_moving_landmark_is_left_out_and_the_trajectory_stays_right():
    # few stems (as in a room), so that the mover alone could drag the trajectory
    graph, truth, mover, _ = corridor_graph(1, mover_speed_mps=0.8, stem_step_m=5.0)
    screen = screen_landmarks(graph, BackendConfig())
    assert screen.reason[mover] == MOVING
    assert screen.speed_mps[mover] == pytest.approx(0.8, abs=0.15)
    static = np.arange(len(graph.landmark_xy)) != mover
    assert np.all(screen.reason[static] == "")
    sol = GlobalSolver(graph, BackendConfig()).solve()
    assert sol.landmark_status[mover] == "rejected" and sol.landmark_reason[mover] == MOVING
    assert np.isnan(sol.landmark_cost[mover]) and np.all(np.isfinite(sol.landmark_cost[static]))
    gated = _ate(sol.poses, truth)
    ungated = _ate(GlobalSolver(graph, BackendConfig(landmark_gating=False)).solve().poses, truth)
    frontend = _ate(graph.initial, truth)
    print(f"corridor with a mover: front-end {frontend:.3f} m, gated {gated:.3f} m, ungated {ungated:.3f} m")
    assert gated < frontend and gated < 0.5 * ungated
    # the window replay leaves it out too
    window = solve_window(graph, BackendConfig())
    assert window.landmark_status[mover] == "rejected"
    assert _ate(window.poses, truth) < _ate(solve_window(graph, BackendConfig(landmark_gating=False)).poses, truth)


def test_a_wrong_association_fails_its_chi_square_after_the_solve():
    graph, truth, _, jumper = corridor_graph(2, jump_m=0.06)
    screen = screen_landmarks(graph, BackendConfig())
    assert screen.reason[jumper] != MOVING  # a jump, not a motion: the screen may let it pass
    sol = GlobalSolver(graph, BackendConfig()).solve()
    assert sol.landmark_status[jumper] == "rejected"
    assert sol.landmark_reason[jumper] in (RESIDUAL, INCONSISTENT)
    kept = sol.landmark_status == "kept"
    assert kept.sum() >= len(kept) - 2  # the good stems stay
    assert _ate(sol.poses, truth) <= _ate(graph.initial, truth)


def test_observation_noise_is_calibrated_from_the_residuals():
    # observations claim 1 cm but carry 4 cm: the robust scale of the residuals says so
    graph, truth, _, _ = corridor_graph(3, obs_sigma_m=0.04, claimed_sigma_m=0.01)
    assert observation_sigma(graph, 0.01) == pytest.approx(0.04, rel=0.3)
    sol = GlobalSolver(graph, BackendConfig()).solve()
    assert sol.landmark_noise_scale == pytest.approx(4.0, rel=0.35)
    # with the calibrated noise the good stems pass their chi-square test
    assert np.mean(sol.landmark_status == "kept") >= 0.9
    fixed = GlobalSolver(graph, BackendConfig(landmark_calibrate_noise=False)).solve()
    assert fixed.landmark_noise_scale == 1.0
    assert np.mean(fixed.landmark_status == "kept") < np.mean(sol.landmark_status == "kept")
    # right covariances: no inflation
    good, _, _, _ = corridor_graph(3)
    assert GlobalSolver(good, BackendConfig()).solve().landmark_noise_scale == 1.0


def test_residual_scale_of_whitened_residuals():
    rng = np.random.default_rng(0)
    r2 = (rng.normal(size=(20000, 2)) ** 2).sum(1)
    assert residual_scale(r2) == pytest.approx(1.0, abs=0.03)
    assert residual_scale(9.0 * r2) == pytest.approx(3.0, abs=0.1)
    # robust: a tenth of gross outliers barely moves it
    r2[:2000] = 1e4
    assert residual_scale(r2) < 1.2


def test_landmark_decisions_override_the_tests():
    graph, truth, mover, _ = corridor_graph(1, mover_speed_mps=0.8)
    solver = GlobalSolver(graph, BackendConfig())
    base = solver.solve()
    good = 0
    assert base.landmark_status[good] == "kept"
    restored = solver.solve(landmark_decisions={mover: Decision.ACCEPTED, good: Decision.REJECTED})
    assert restored.landmark_status[mover] == "kept" and restored.landmark_reason[mover] == RESTORED
    assert restored.landmark_status[good] == "rejected" and restored.landmark_reason[good] == REVIEWER
    # the restored mover drags the trajectory again
    assert _ate(restored.poses, truth) > _ate(base.poses, truth)
    back = solver.solve(landmark_decisions={mover: Decision.UNDECIDED})
    np.testing.assert_allclose(back.poses, base.poses, atol=1e-6)
    assert back.landmark_reason[mover] == MOVING
