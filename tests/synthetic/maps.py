"""A small simulated forest flight built directly as stage values, for the maps tests.

Trees are known circles, the trajectory a known double loop through them; scans come from the
simulator's analytic ray caster. The "graph" holds one landmark per tree and lap (a front-end
that did not close the loop), and a solution places landmarks at the mean of their
observations on its poses, as a solver would. ``corrupt`` adds odometry drift to poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapreview.geometry import compose, quat_from_yaw, relative, rot2
from mapreview.sim.laser import raycast_circles
from mapreview.types import (
    Flight,
    FrontEnd,
    LaserGeometry,
    LoopCandidate,
    LoopStatus,
    Matcher,
    PoseGraph,
    PoseStream,
    ScanStream,
    Solution,
    StaticTransform,
    TreeFeatures,
    TreeMap,
)

T0_NS = 1_700_000_000_000_000_000
LASER_IN_BODY = np.array([0.10, 0.0, 0.0])  # x, y, yaw of the laser in the body frame
LASER_Z = 0.05


@dataclass(frozen=True)
class World:
    flight: Flight
    frontend: FrontEnd
    graph: PoseGraph
    truth_poses: np.ndarray
    tree_xy: np.ndarray
    tree_r: np.ndarray
    lap: np.ndarray  # (K,) 0 or 1


def make_trees(rng: np.random.Generator, n: int = 22) -> tuple[np.ndarray, np.ndarray]:
    """Trees in a 36 x 24 m plot, at least 3 m apart, kept 1.5 m off the flight path."""
    xy: list[np.ndarray] = []
    while len(xy) < n:
        p = rng.uniform([-18, -12], [18, 12])
        # the path is an ellipse with semi-axes 12 x 7 m
        on_path = abs(np.hypot(p[0] / 12, p[1] / 7) - 1) < 0.25
        if on_path or any(np.hypot(*(p - q)) < 3.0 for q in xy):
            continue
        xy.append(p)
    return np.array(xy), rng.uniform(0.12, 0.4, n)


def make_trajectory(k: int = 160, laps: float = 2.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi * laps, k, endpoint=False)
    x, y = 12 * np.cos(t), 7 * np.sin(t)
    yaw = np.arctan2(7 * np.cos(t), -12 * np.sin(t))
    return np.column_stack([x, y, yaw])


def corrupt(poses: np.ndarray, *, seed: int = 1, trans_m: float = 0.03, yaw_rad: float = 0.004) -> np.ndarray:
    """Poses re-chained from their relative motions with noise added to each step (drift)."""
    rng = np.random.default_rng(seed)
    rel = relative(poses[:-1], poses[1:])
    rel = rel + rng.normal(0, [trans_m, trans_m, yaw_rad], rel.shape) + [0, 0, yaw_rad / 2]
    out = [poses[0]]
    for r in rel:
        out.append(compose(out[-1], r))
    return np.array(out)


def make_world(seed: int = 0, *, k: int = 160, beams: int = 541, noise_m: float = 0.01) -> World:
    rng = np.random.default_rng(seed)
    tree_xy, tree_r = make_trees(rng)
    poses = make_trajectory(k)
    stamps = T0_NS + np.arange(k, dtype=np.int64) * 250_000_000
    geo = LaserGeometry(
        angle_min_rad=-np.radians(135), angle_increment_rad=np.radians(270) / (beams - 1),
        n_beams=beams, range_min_m=0.1, range_max_m=30.0, frame_id="laser",
    )
    laser = compose(poses, LASER_IN_BODY)
    ranges = np.empty((k, beams), np.float32)
    hit_tree = np.empty((k, beams), np.int64)
    for i in range(k):
        r, idx = raycast_circles(laser[i, :2], laser[i, 2], geo.angles_rad, tree_xy, tree_r, geo.range_max_m, return_index=True)
        ranges[i] = r + np.where(np.isfinite(r), rng.normal(0, noise_m, beams), 0)
        hit_tree[i] = idx
    ranges[:, ::97] = np.nan  # a few erroneous beams (REP-117)
    lap = (np.arange(k) >= k // 2).astype(int)

    # Observations: trees hit by at least 4 beams, centre in the body frame with 2 cm noise.
    obs_pose, obs_tree, obs_xy = [], [], []
    features = []
    for i in range(k):
        seen = [t for t in np.unique(hit_tree[i]) if t >= 0 and np.sum(hit_tree[i] == t) >= 4]
        body = (tree_xy[seen] - poses[i, :2]) @ rot2(poses[i, 2]) + rng.normal(0, 0.02, (len(seen), 2))
        obs_pose += [i] * len(seen)
        obs_tree += seen
        obs_xy.append(body)
        features.append(TreeFeatures(
            xy_m=body, radius_m=tree_r[seen], cov_xy=np.tile(np.eye(2) * 4e-4, (len(seen), 1, 1)),
            n_points=np.full(len(seen), 4, np.int32), beam_span=np.zeros((len(seen), 2), np.int32),
        ))
    obs_pose = np.array(obs_pose, np.int64)
    obs_tree = np.array(obs_tree, np.int64)
    obs_xy = np.vstack(obs_xy)
    # one landmark per (tree, lap): the loop is not closed in the graph's data association
    key = obs_tree * 2 + lap[obs_pose]
    uniq, obs_landmark = np.unique(key, return_inverse=True)
    lm_tree = uniq // 2

    flight = Flight(
        paths=(Path("simulated-maps-world"),),
        scan=ScanStream(topic="/scan", msg_type="sensor_msgs/msg/LaserScan", stamp_ns=stamps, ranges_m=ranges, geometry=geo),
        truth=PoseStream(
            topic="/truth", msg_type="geometry_msgs/msg/PoseStamped", stamp_ns=stamps,
            position_m=np.column_stack([poses[:, :2], np.full(k, 1.5)]), orientation_xyzw=quat_from_yaw(poses[:, 2]),
            frame_id="map",
        ),
        truth_trees=TreeMap(xy_m=tree_xy, radius_m=tree_r),
        T_body_laser=StaticTransform(
            parent="base_link", child="laser", translation_m=np.array([LASER_IN_BODY[0], LASER_IN_BODY[1], LASER_Z]),
            rotation_xyzw=quat_from_yaw(LASER_IN_BODY[2]),
        ),
    )
    rel = relative(poses[:-1], poses[1:])
    frontend = FrontEnd(
        stamp_ns=stamps, scan_index=np.arange(k), poses=poses, z_m=np.full(k, 1.5), features=tuple(features),
        odom_rel=rel, odom_cov=np.tile(np.diag([1e-3, 1e-3, 1e-4]), (k - 1, 1, 1)),
        matcher=np.array([Matcher.FIRST.value] + [Matcher.FEATURES.value] * (k - 1)),
        inliers=np.full(k, 5), residual_m=np.full(k, 0.01),
        state_stamp_ns=stamps, state=np.zeros((k, 6)),
    )
    loop = LoopCandidate(
        id=0, i=5, j=5 + k // 2, stamp_i_ns=int(stamps[5]), stamp_j_ns=int(stamps[5 + k // 2]),
        rel_pose=relative(poses[5], poses[5 + k // 2]), cov=np.diag([1e-3, 1e-3, 1e-4]),
        matches=np.zeros((6, 2), np.int64), inliers=6, rmse_m=0.03, odom_disagreement=np.array([0.4, -0.2, 0.01]),
    )
    graph = PoseGraph(
        stamp_ns=stamps, initial=poses, z_m=np.full(k, 1.5),
        odom_from=np.arange(k - 1), odom_to=np.arange(1, k), odom_rel=rel, odom_cov=frontend.odom_cov,
        landmark_xy=tree_xy[lm_tree], landmark_radius_m=tree_r[lm_tree],
        obs_pose=obs_pose, obs_landmark=obs_landmark, obs_xy=obs_xy,
        obs_cov=np.tile(np.eye(2) * 4e-4, (obs_pose.size, 1, 1)), loops=(loop,),
    )
    return World(flight, frontend, graph, poses, tree_xy, tree_r, lap)


def with_poses(world: World, poses: np.ndarray, kind: str) -> tuple[FrontEnd, Solution]:
    """A front-end whose keyframes sit on ``poses`` and the solution of the graph on them
    (landmarks at the mean of their observations)."""
    from dataclasses import replace

    g = world.graph
    p = poses[g.obs_pose]
    world_obs = np.einsum("oij,oj->oi", rot2(p[:, 2]), g.obs_xy) + p[:, :2]
    n = g.landmark_xy.shape[0]
    cnt = np.bincount(g.obs_landmark, minlength=n)
    lm = np.column_stack([np.bincount(g.obs_landmark, world_obs[:, i], minlength=n) for i in range(2)]) / cnt[:, None]
    sol = Solution(
        kind=kind, poses=poses, landmark_xy=lm, loop_weight=np.ones(1), loop_status=np.array([LoopStatus.ACCEPTED.value]),
        loop_residual=np.zeros(1), odom_residual=np.zeros(len(poses) - 1),
    )
    return replace(world.frontend, poses=poses), sol
