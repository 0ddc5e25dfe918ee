"""Tree inventory: per landmark the stem circle at flight height, refitted to the map's points.

A landmark's supporting contour points are the projected scan points that (a) come from a
keyframe that observed the landmark and (b) lie within ``tree_gate_m`` of its circle. The circle
``|p - c| = r`` is refitted to them by geometric least squares (SciPy); the covariance of
``(cx, cy, r)`` is ``s² (JᵀJ)⁻¹`` with ``s²`` the residual variance (see :func:`fit_circle`
for the robust loss). The diameter at flight
height (the forester's DBH proxy) is ``2 r``.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from mapreview.config import MapsConfig
from mapreview.geometry import rot2
from mapreview.types import MapCloud, PoseGraph, Solution, TreeInventory

log = logging.getLogger(__name__)


def observations_world(graph: PoseGraph, solution: Solution) -> np.ndarray:
    """``(O, 2)`` world positions of the landmark observations on the solution's poses."""
    if graph.obs_pose.size == 0:
        return np.zeros((0, 2))
    p = np.asarray(solution.poses, float)[np.asarray(graph.obs_pose, np.int64)]
    return np.einsum("oij,oj->oi", rot2(p[:, 2]), np.asarray(graph.obs_xy, float)) + p[:, :2]


def support_points(
    cloud: MapCloud,
    graph: PoseGraph,
    centres_xy: np.ndarray,
    radii_m: np.ndarray,
    *,
    gate_m: float,
) -> list[np.ndarray]:
    """Per landmark, the indices into ``cloud`` of its supporting contour points (see module).

    ``centres_xy`` ``(L, 2)`` and ``radii_m`` ``(L,)`` are the circles to gate around.
    """
    n = centres_xy.shape[0]
    if len(cloud) == 0 or n == 0:
        return [np.zeros(0, np.int64) for _ in range(n)]
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    tree = cKDTree(xy)
    near = tree.query_ball_point(centres_xy, r=radii_m + gate_m)
    order = np.argsort(graph.obs_landmark, kind="stable")
    bounds = np.searchsorted(graph.obs_landmark[order], np.arange(n + 1))
    out = []
    for lm in range(n):
        idx = np.asarray(near[lm], np.int64)
        observers = np.asarray(graph.obs_pose, np.int64)[order[bounds[lm] : bounds[lm + 1]]]
        if idx.size:
            idx = idx[np.isin(cloud.keyframe[idx], observers)]
        if idx.size:
            d = np.hypot(*(xy[idx] - centres_xy[lm]).T)
            idx = np.sort(idx[np.abs(d - radii_m[lm]) <= gate_m])
        out.append(idx)
    return out


def fit_circle(
    xy: np.ndarray, centre0: np.ndarray, radius0: float, *, scale_m: float = 0.02
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust geometric circle through points ``(N, 2)``: Cauchy loss of scale ``scale_m`` on
    the distances to the circle (branches, mixed pixels and a neighbour's returns inside the
    gate must not pull it), then the covariance from the points within 3 robust sigmas.

    Returns ``(cx, cy, r)``, its ``(3, 3)`` covariance and the RMS residual of those points (m).
    """
    xy = np.asarray(xy, float)

    def residual(p: np.ndarray) -> np.ndarray:
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    def jacobian(p: np.ndarray) -> np.ndarray:
        d = np.maximum(np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]), 1e-9)
        return np.column_stack([(p[0] - xy[:, 0]) / d, (p[1] - xy[:, 1]) / d, -np.ones(len(xy))])

    start = np.array([centre0[0], centre0[1], max(radius0, 1e-3)])
    sol = least_squares(residual, start, jac=jacobian, loss="cauchy", f_scale=scale_m, method="trf")
    res = sol.fun
    sigma = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-3)
    inl = np.abs(res) <= 3 * sigma
    J, r_in = sol.jac[inl], res[inl]
    dof = max(int(inl.sum()) - 3, 1)
    s2 = float(r_in @ r_in) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    return sol.x, cov, float(np.sqrt(np.mean(r_in * r_in))) if r_in.size else float("nan")


def tree_inventory(
    graph: PoseGraph,
    solution: Solution,
    cloud: MapCloud | None = None,
    *,
    config: MapsConfig | None = None,
) -> TreeInventory:
    """One row per landmark of ``graph``, in the world frame of ``solution``.

    With ``cloud`` (projected on ``solution``'s poses), centre and radius are refitted to the
    landmark's supporting contour points; a landmark with fewer than ``tree_min_points`` of them,
    or whose refit leaves the gate, keeps the solution's centre and the graph's radius. Without
    a cloud, the centre is the solution's, the radius the graph's, ``radius_std_m`` and
    ``contour_spread_m`` are NaN, and ``xy_cov`` is the standard error of the observations.
    """
    config = config or MapsConfig()
    centres = np.asarray(solution.landmark_xy, float).reshape(-1, 2)
    radii = np.asarray(graph.landmark_radius_m, float).reshape(-1)
    n = centres.shape[0]
    n_obs = np.bincount(np.asarray(graph.obs_landmark, np.int64), minlength=n)[:n].astype(np.int32)

    xy = centres.copy()
    radius = radii.copy()
    radius_std = np.full(n, np.nan)
    spread = np.full(n, np.nan)
    xy_cov = _observation_cov(graph, solution, n)

    if cloud is not None and len(cloud):
        support = support_points(cloud, graph, centres, radii, gate_m=config.tree_gate_m)
        pts_all = cloud.xyz_m[:, :2].astype(np.float64)
        refitted = 0
        for lm, idx in enumerate(support):
            if idx.size < config.tree_min_points:
                continue
            p, cov, rms = fit_circle(pts_all[idx], centres[lm], radii[lm])
            moved = np.hypot(*(p[:2] - centres[lm]))
            if not (0 < p[2] <= radii[lm] + config.tree_gate_m and moved <= radii[lm] + config.tree_gate_m):
                continue  # the arc is too short to pin the circle down: keep the graph's
            xy[lm], radius[lm] = p[:2], p[2]
            xy_cov[lm] = cov[:2, :2]
            radius_std[lm] = np.sqrt(max(cov[2, 2], 0.0))
            spread[lm] = rms
            refitted += 1
        log.debug("refitted %d of %d tree circles to the %s map", refitted, n, cloud.trajectory)

    return TreeInventory(
        xy_m=xy,
        radius_m=radius,
        radius_std_m=radius_std,
        xy_cov=xy_cov,
        n_obs=n_obs,
        contour_spread_m=spread,
    )


def _observation_cov(graph: PoseGraph, solution: Solution, n: int) -> np.ndarray:
    """``(L, 2, 2)`` standard error of each landmark's mean observed position (NaN if < 2)."""
    cov = np.full((n, 2, 2), np.nan)
    if graph.obs_pose.size == 0:
        return cov
    world = observations_world(graph, solution)
    lm = np.asarray(graph.obs_landmark, np.int64)
    cnt = np.bincount(lm, minlength=n)[:n].astype(float)
    mean = np.stack([np.bincount(lm, world[:, i], minlength=n)[:n] for i in range(2)], -1)
    mean = mean / np.maximum(cnt, 1)[:, None]
    d = world - mean[lm]
    outer = d[:, :, None] * d[:, None, :]
    s = np.stack([np.bincount(lm, outer[:, i, j], minlength=n)[:n] for i in range(2) for j in range(2)], -1)
    ok = cnt >= 2
    cov[ok] = (s[ok] / (cnt[ok, None] - 1) / cnt[ok, None]).reshape(-1, 2, 2)
    return cov
