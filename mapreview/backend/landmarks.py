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
from typing import TYPE_CHECKING

import numpy as np

from mapreview.backend import chi2
from mapreview.backend.covariance import sanitize_covariance
from mapreview.config import BackendConfig
from mapreview.geometry import rot2, transform_points
from mapreview.lazy import lazy_module
from mapreview.types import FrontEnd, PoseGraph

if TYPE_CHECKING:
    from scipy import optimize
else:
    optimize = lazy_module("scipy.optimize")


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
            rows, cols = optimize.linear_sum_assignment(cost)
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


# --------------------------------------------------------------------------------------------
# which landmarks earn their place in the solve

#: a landmark's status in a :class:`~mapreview.types.Solution` (``landmark_status``)
KEPT = "kept"
REJECTED = "rejected"
#: why a landmark is out (``landmark_reason``; "" when kept)
MOVING = "moving"  # its positions on the front-end poses move consistently over time
INCONSISTENT = "inconsistent"  # not one static point within the odometry's drift
RESIDUAL = "residual"  # its observation residuals fail the chi-square test after a solve
REVIEWER = "reviewer"  # rejected by the reviewer
FALLBACK = "fallback"  # the global map was worse than the front-end's with the landmarks in
RESTORED = "restored"  # kept because the reviewer restored it (status "kept")


@dataclass(frozen=True)
class LandmarkScreen:
    """The tests of :func:`screen_landmarks`, per landmark ``(L,)``: ``reason`` ("" when it
    passes, else :data:`MOVING` or :data:`INCONSISTENT`), ``static_ratio`` its static-point
    chi-square over the threshold (> 1 fails), ``speed_mps`` the fitted speed over the ground,
    ``span_s`` the time between its first and last observation; ``sigma_m`` the observation
    std calibrated from the data (consecutive observations of one landmark)."""

    reason: np.ndarray
    static_ratio: np.ndarray
    speed_mps: np.ndarray
    span_s: np.ndarray
    sigma_m: float

    @property
    def kept(self) -> np.ndarray:
        return self.reason == ""


def observation_sigma(graph: PoseGraph, floor_m: float) -> float:
    """Observation std (m) calibrated from the data: a robust scale (median absolute value,
    per axis) of the second difference ``w[k+1] - 2 w[k] + w[k-1]`` of a landmark's world
    positions on the front-end poses over three consecutive keyframes — odometry drift is
    negligible there and an object moving at constant speed cancels out (``/ sqrt 6``: three
    observations' noise). At least ``floor_m``; ``floor_m`` when there are no such triples."""
    lm, k = np.asarray(graph.obs_landmark), np.asarray(graph.obs_pose)
    if lm.size < 3:
        return float(floor_m)
    order = np.lexsort((k, lm))
    lm, k = lm[order], k[order]
    world = _world(graph, graph.initial)[order]
    triple = (lm[2:] == lm[:-2]) & (k[1:-1] - k[:-2] == 1) & (k[2:] - k[1:-1] == 1)
    if not triple.any():
        return float(floor_m)
    d = (world[2:] - 2.0 * world[1:-1] + world[:-2])[triple].ravel()
    sigma = 1.4826 * float(np.median(np.abs(d))) / np.sqrt(6.0)
    return max(sigma, float(floor_m))


def screen_landmarks(graph: PoseGraph, config: BackendConfig) -> LandmarkScreen:
    """Test every landmark on the front-end (odometry) poses, before any solve.

    Each observation is put in the world with its keyframe's front-end pose. Its variance is
    that of the observation (its covariance, at least :func:`observation_sigma` squared) plus the
    odometry's drift between its keyframe and the landmark's middle keyframe (the summed
    odometry covariances: translation, and heading times the lever arm — range plus distance
    travelled). Then

    * static: the weighted mean fits with chi-square ``chi2`` (``2(m-1)`` dof) below
      ``landmark_screen_margin`` times the ``landmark_screen_probability`` quantile, else
      :data:`INCONSISTENT` (the margin: this drift model is rough, the finer test comes after
      the solve);
    * moving: not a static point (chi-square above the quantile), a constant-velocity fit
      explains significantly more (likelihood-ratio test, 2 dof, same quantile), a speed of at least ``landmark_moving_speed_mps`` and a travel of at
      least ``landmark_moving_min_m``: :data:`MOVING` (people, vehicles).
    """
    n_lm = len(graph.landmark_xy)
    reason = np.full(n_lm, "", dtype=object)
    ratio = np.zeros(n_lm)
    speed = np.zeros(n_lm)
    span = np.zeros(n_lm)
    sigma = observation_sigma(graph, float(config.landmark_sigma_floor_m))
    if n_lm == 0:
        return LandmarkScreen(reason, ratio, speed, span, sigma)

    poses = np.asarray(graph.initial, float)
    ct, cy = _drift_variance(graph, len(poses))
    world = _world(graph, poses)
    obs_var = np.maximum(0.5 * np.trace(np.asarray(graph.obs_cov, float), axis1=1, axis2=2), sigma**2)
    rng_m = np.hypot(*np.asarray(graph.obs_xy, float).T)
    t_s = (np.asarray(graph.stamp_ns, np.int64) - int(graph.stamp_ns[0])) * 1e-9
    p_test = float(config.landmark_screen_probability)
    lr_limit = float(chi2.ppf(p_test, 2))
    order = np.argsort(graph.obs_landmark, kind="stable")
    bounds = np.searchsorted(np.asarray(graph.obs_landmark)[order], np.arange(n_lm + 1))
    # the static test's quantile for every landmark's 2(m - 1) dof, in one call
    quantile = chi2.ppf(p_test, 2 * np.maximum(np.diff(bounds) - 1, 1))
    for lm in range(n_lm):
        idx = order[bounds[lm] : bounds[lm + 1]]
        m = idx.size
        if m < 2:
            continue
        k = np.asarray(graph.obs_pose)[idx]
        ref = int(k[m // 2])
        lever = rng_m[idx] + np.hypot(*(poses[k, :2] - poses[ref, :2]).T)
        var = obs_var[idx] + np.abs(ct[k] - ct[ref]) + np.abs(cy[k] - cy[ref]) * lever**2
        w = 1.0 / var
        xy = world[idx]
        mu = (w[:, None] * xy).sum(0) / w.sum()
        chi_static = float((w * ((xy - mu) ** 2).sum(1)).sum())
        ratio[lm] = chi_static / float(quantile[lm])
        tt = t_s[k]
        span[lm] = float(tt[-1] - tt[0]) if m else 0.0
        moving = False
        if m >= 4 and span[lm] > 0:
            tc = tt - (w * tt).sum() / w.sum()
            sw = float((w * tc * tc).sum())
            if sw > 0:
                vel = (w[:, None] * tc[:, None] * (xy - mu)).sum(0) / sw
                fit = mu + tc[:, None] * vel
                chi_lin = float((w * ((xy - fit) ** 2).sum(1)).sum())
                speed[lm] = float(np.hypot(*vel))
                moving = (
                    ratio[lm] > 1.0
                    and chi_static - chi_lin > lr_limit
                    and speed[lm] >= float(config.landmark_moving_speed_mps)
                    and speed[lm] * span[lm] >= float(config.landmark_moving_min_m)
                )
        if moving:
            reason[lm] = MOVING
        elif ratio[lm] > float(config.landmark_screen_margin):
            reason[lm] = INCONSISTENT
    return LandmarkScreen(reason, ratio, speed, span, sigma)


def _drift_variance(graph: PoseGraph, k_all: int) -> tuple[np.ndarray, np.ndarray]:
    """The odometry's summed variance up to each keyframe: translation (mean of x and y) and
    heading, ``(K,)`` each; their differences between two keyframes are the drift between them."""
    if not len(graph.odom_cov):
        return np.zeros(k_all), np.zeros(k_all)
    cov = np.asarray(graph.odom_cov, float)
    to = np.asarray(graph.odom_to, np.int64)
    step_t = np.zeros(k_all)
    step_y = np.zeros(k_all)
    step_t[to] = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    step_y[to] = cov[:, 2, 2]
    return np.cumsum(step_t), np.cumsum(step_y)


def residual_scale(chi2_per_obs: np.ndarray) -> float:
    """Robust scale of 2-dof whitened residuals: ``sqrt(median(r²) / median of chi²(2))`` —
    1 when the observation covariances are right, above 1 when they are optimistic."""
    r2 = np.asarray(chi2_per_obs, float)
    r2 = r2[np.isfinite(r2)]
    if r2.size == 0:
        return 1.0
    return float(np.sqrt(np.median(r2) / (2.0 * np.log(2.0))))


def _world(graph: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """``(O, 2)`` every observation in the world with ``poses`` of its keyframe."""
    p = np.asarray(poses, float)[np.asarray(graph.obs_pose, np.int64)]
    return np.einsum("nij,nj->ni", rot2(p[:, 2]), np.asarray(graph.obs_xy, float)) + p[:, :2]
