"""Data association of tree features across keyframes into landmarks.

Trees are tracked on the front-end's poses: a keyframe's features, put in the world frame with
its pose, join the active track whose last observed position is nearest (one-to-one, optimal
assignment, gated by ``landmark_gate_m``). A track is compared with its *last* observation, not
its mean, so the slow drift of the odometry does not break it; tracks unseen for longer than
``landmark_track_s`` end, so that a revisit after drift makes a new landmark — recognizing a
revisit is the loop detector's job, where a wrong association can still be reviewed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from mapreview.backend.covariance import sanitize_covariance
from mapreview.config import BackendConfig
from mapreview.geometry import rot2, transform_points
from mapreview.types import FrontEnd


@dataclass(frozen=True)
class LandmarkTracks:
    """Tree landmarks and their observations.

    ``xy_m`` ``(L, 2)`` initial world positions (mean of the observations on the front-end's
    poses), ``radius_m`` ``(L,)`` median radius; observations ``obs_pose`` ``(O,)`` keyframe,
    ``obs_landmark`` ``(O,)``, ``obs_xy`` ``(O, 2)`` body frame (FLU), ``obs_cov`` ``(O, 2, 2)``;
    ``obs_feature`` ``(O,)`` index of the feature within its keyframe.
    """

    xy_m: np.ndarray
    radius_m: np.ndarray
    obs_pose: np.ndarray
    obs_landmark: np.ndarray
    obs_xy: np.ndarray
    obs_cov: np.ndarray
    obs_feature: np.ndarray


def associate_landmarks(frontend: FrontEnd, config: BackendConfig) -> LandmarkTracks:
    """Track the keyframes' tree features into landmarks (see the module docstring)."""
    gate = float(config.landmark_gate_m)
    track_ns = int(config.landmark_track_s * 1e9)
    last_xy: list[np.ndarray] = []  # per track: world position at its last observation
    last_ns: list[int] = []
    obs: list[tuple[int, int, int]] = []  # (keyframe, track, feature)
    active: list[int] = []
    for k, feats in enumerate(frontend.features):
        t = int(frontend.stamp_ns[k])
        active = [m for m in active if t - last_ns[m] <= track_ns]
        if len(feats) == 0:
            continue
        world = transform_points(frontend.poses[k], feats.xy_m)
        assigned = np.full(len(feats), -1)
        if active:
            tracks_xy = np.array([last_xy[m] for m in active])
            d = np.linalg.norm(world[:, None, :] - tracks_xy[None, :, :], axis=2)
            # gated optimal one-to-one assignment: pairs beyond the gate cost more than any
            # in-gate pair so that the solver never trades a valid pair for them
            cost = np.where(d <= gate, d, 1e6)
            rows, cols = linear_sum_assignment(cost)
            ok = d[rows, cols] <= gate
            assigned[rows[ok]] = np.asarray(active)[cols[ok]]
        for f in range(len(feats)):
            m = int(assigned[f])
            if m < 0:
                m = len(last_xy)
                last_xy.append(world[f])
                last_ns.append(t)
                active.append(m)
            else:
                last_xy[m] = world[f]
                last_ns[m] = t
            obs.append((k, m, f))

    if not obs:
        return _empty()
    ob = np.array(obs, dtype=np.int64)
    counts = np.bincount(ob[:, 1], minlength=len(last_xy))
    keep_track = counts >= max(int(config.landmark_min_obs), 1)
    renumber = np.cumsum(keep_track) - 1
    ob = ob[keep_track[ob[:, 1]]]
    if len(ob) == 0:
        return _empty()
    n_lm = int(keep_track.sum())
    obs_xy = np.array([frontend.features[k].xy_m[f] for k, _, f in ob], dtype=float)
    obs_cov = np.array([frontend.features[k].cov_xy[f] for k, _, f in ob], dtype=float)
    radius = np.array([frontend.features[k].radius_m[f] for k, _, f in ob], dtype=float)
    obs_cov = sanitize_covariance(obs_cov, floor=float(config.landmark_sigma_floor_m) ** 2)
    lm = renumber[ob[:, 1]]
    poses = np.asarray(frontend.poses, float)[ob[:, 0]]
    world = np.einsum("nij,nj->ni", rot2(poses[:, 2]), obs_xy) + poses[:, :2]
    xy = np.zeros((n_lm, 2))
    np.add.at(xy, lm, world)
    xy /= np.bincount(lm, minlength=n_lm)[:, None]
    rad = np.array([np.median(radius[lm == i]) for i in range(n_lm)])
    return LandmarkTracks(
        xy_m=xy,
        radius_m=rad,
        obs_pose=ob[:, 0].copy(),
        obs_landmark=lm.astype(np.int64),
        obs_xy=obs_xy,
        obs_cov=obs_cov,
        obs_feature=ob[:, 2].copy(),
    )


def _empty() -> LandmarkTracks:
    return LandmarkTracks(
        xy_m=np.zeros((0, 2)),
        radius_m=np.zeros(0),
        obs_pose=np.zeros(0, dtype=np.int64),
        obs_landmark=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
        obs_cov=np.zeros((0, 2, 2)),
        obs_feature=np.zeros(0, dtype=np.int64),
    )
