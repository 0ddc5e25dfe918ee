"""Pose graphs built directly: ``corridor_graph`` drives along a corridor of stems (optionally a
moving one or a wrong association) for the landmark-screening tests."""

from __future__ import annotations

import numpy as np

from mapreview.geometry import compose, inverse, relative, transform_points
from mapreview.types import PoseGraph

DT_S = 0.1
ODOM_SIGMA = np.array([0.01, 0.01, 0.002])
OBS_SIGMA_M = 0.01


def corridor_graph(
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
