"""Landmarks earn their place: a moving object and a wrong association are left out of the
global solve with their reason, the observation noise is calibrated from the data, and the
reviewer's landmark decisions override the tests."""

from __future__ import annotations

import numpy as np
import pytest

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
from mapreview.geometry import compose, inverse, relative, trajectory_errors, transform_points
from mapreview.types import Decision, PoseGraph

DT_S = 0.1
ODOM_SIGMA = np.array([0.01, 0.01, 0.002])
OBS_SIGMA_M = 0.01


def _corridor(
    seed: int = 0,
    *,
    mover_speed_mps: float | None = None,
    jump_m: float = 0.0,
    obs_sigma_m: float = OBS_SIGMA_M,
    claimed_sigma_m: float = OBS_SIGMA_M,
    stem_step_m: float = 1.5,
    k: int = 150,
):
    """A 15 m straight flight at 1 m/s past two rows of stems; drifting odometry. Optionally a
    mover that goes alongside the vehicle (tracked as a landmark, like the car of the datmo
    logs), and a landmark whose second half of observations is of a stem ``jump_m`` away (a
    wrong association). Observations carry ``obs_sigma_m`` noise but claim ``claimed_sigma_m``.
    Returns (graph, truth poses, landmark index of the mover, of the jumper)."""
    rng = np.random.default_rng(seed)
    t = np.arange(k) * DT_S
    truth = np.column_stack([t * 1.0, 0.2 * np.sin(0.3 * t), 0.05 * np.sin(0.2 * t)])
    rel = np.array([relative(truth[i], truth[i + 1]) for i in range(k - 1)])
    odom = rel + rng.normal(0.0, 1.0, rel.shape) * ODOM_SIGMA + np.array([0.0, 0.0, 0.0015])
    fe = [truth[0]]
    for r in odom:
        fe.append(compose(fe[-1], r))
    fe = np.array(fe)
    stems = [np.array([x, y]) for x in np.arange(0.0, 16.0, stem_step_m) for y in (-3.0, 3.0)]
    obs_pose, obs_lm, obs_xy = [], [], []

    def observe(kf: int, lm: int, world_xy: np.ndarray) -> None:
        body = transform_points(inverse(truth[kf]), world_xy[None])[0]
        if np.hypot(*body) < 6.0:
            obs_pose.append(kf)
            obs_lm.append(lm)
            obs_xy.append(body + rng.normal(0.0, obs_sigma_m, 2))

    for kf in range(k):
        for lm, p in enumerate(stems):
            observe(kf, lm, p)
    n = len(stems)
    mover = jumper = None
    if mover_speed_mps is not None:
        mover = n
        n += 1
        for kf in range(k):
            observe(kf, mover, np.array([1.5 + mover_speed_mps * t[kf], 1.2]))
    if jump_m:
        jumper = n
        n += 1
        seen = [kf for kf in range(k) if abs(truth[kf, 0] - 7.0) < 4.0]
        for kf in seen:
            second = kf >= seen[len(seen) // 2]
            observe(kf, jumper, np.array([7.0 + (jump_m if second else 0.0), -1.5]))
    obs_pose, obs_lm, obs_xy = np.array(obs_pose), np.array(obs_lm), np.array(obs_xy)
    # initial landmark positions: mean of the observations on the front-end poses
    world = np.array([transform_points(fe[p], xy[None])[0] for p, xy in zip(obs_pose, obs_xy, strict=True)])
    lm_xy = np.array([world[obs_lm == i].mean(0) for i in range(n)])
    graph = PoseGraph(
        stamp_ns=(t * 1e9).astype(np.int64),
        initial=fe,
        z_m=np.zeros(k),
        odom_from=np.arange(k - 1),
        odom_to=np.arange(1, k),
        odom_rel=odom,
        odom_cov=np.tile(np.diag(ODOM_SIGMA**2), (k - 1, 1, 1)),
        landmark_xy=lm_xy,
        landmark_radius_m=np.full(n, 0.2),
        obs_pose=obs_pose,
        obs_landmark=obs_lm,
        obs_xy=obs_xy,
        obs_cov=np.tile(np.eye(2) * claimed_sigma_m**2, (len(obs_pose), 1, 1)),
    )
    return graph, truth, mover, jumper


def _ate(poses, truth) -> float:
    return trajectory_errors(poses, truth)["ate_rmse_m"]


def test_a_moving_landmark_is_left_out_and_the_trajectory_stays_right():
    # few stems (as in a room), so that the mover alone could drag the trajectory
    graph, truth, mover, _ = _corridor(1, mover_speed_mps=0.8, stem_step_m=5.0)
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
    graph, truth, _, jumper = _corridor(2, jump_m=0.06)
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
    graph, truth, _, _ = _corridor(3, obs_sigma_m=0.04, claimed_sigma_m=0.01)
    assert observation_sigma(graph, 0.01) == pytest.approx(0.04, rel=0.3)
    sol = GlobalSolver(graph, BackendConfig()).solve()
    assert sol.landmark_noise_scale == pytest.approx(4.0, rel=0.35)
    # with the calibrated noise the good stems pass their chi-square test
    assert np.mean(sol.landmark_status == "kept") >= 0.9
    fixed = GlobalSolver(graph, BackendConfig(landmark_calibrate_noise=False)).solve()
    assert fixed.landmark_noise_scale == 1.0
    assert np.mean(fixed.landmark_status == "kept") < np.mean(sol.landmark_status == "kept")
    # right covariances: no inflation
    good, _, _, _ = _corridor(3)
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
    graph, truth, mover, _ = _corridor(1, mover_speed_mps=0.8)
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
