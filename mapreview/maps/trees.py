"""Tree inventory: per stem the circle at flight height, refitted to the map's points.

A stem is one landmark, or the landmarks of one tree seen on two passes and tied by a loop
closure the solution keeps (:func:`mapreview.backend.graph.landmark_groups`); they are merged
into one row, so an inventory lists each tree once.

A landmark's supporting contour points are the projected scan points that (a) come from a
keyframe that observed the landmark and (b) lie within ``tree_gate_m`` of its circle. The circle
``|p - c| = r`` is refitted to them by robust geometric least squares (SciPy's ``least_squares``,
compiled: :mod:`mapreview.maps.kernels`, all stems of a map in one call); the covariance of
``(cx, cy, r)`` is ``s² (JᵀJ)⁻¹`` with ``s²`` the residual variance (see :func:`fit_circle`
for the robust loss). The diameter at flight
height (the forester's DBH proxy) is ``2 r``.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from mapreview.backend.graph import landmark_groups
from mapreview.config import MapsConfig
from mapreview.geometry import rot2
from mapreview.lazy import lazy_module
from mapreview.maps import kernels
from mapreview.types import MapCloud, PoseGraph, Solution, TreeInventory

if TYPE_CHECKING:
    from scipy import optimize, spatial
else:
    optimize = lazy_module("scipy.optimize")
    spatial = lazy_module("scipy.spatial")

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
    kdtree: spatial.cKDTree | None = None,
) -> list[np.ndarray]:
    """Per landmark, the indices into ``cloud`` of its supporting contour points (see module).

    ``centres_xy`` ``(L, 2)`` and ``radii_m`` ``(L,)`` are the circles to gate around;
    ``kdtree`` may pass the ``cKDTree`` of the cloud's x-y already built.
    """
    n = centres_xy.shape[0]
    if len(cloud) == 0 or n == 0:
        return [np.zeros(0, np.int64) for _ in range(n)]
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    tree = kdtree if kdtree is not None else spatial.cKDTree(xy)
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
    The fit is SciPy's ``least_squares(method="trf", loss="cauchy")`` compiled
    (:func:`mapreview.maps.kernels.trf_circle`); :func:`fit_circle_reference` is SciPy's call.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    centre = np.asarray(centre0, float)[None, :2]
    x, cov, rms = fit_circles(xy, np.array([0, xy.shape[0]]), centre, np.array([radius0], float), scale_m=scale_m)
    return x[0], cov[0], float(rms[0])


def fit_circles(
    xy: np.ndarray, bounds: np.ndarray, centres0: np.ndarray, radii0: np.ndarray, *, scale_m: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fit_circle` of many circles in one compiled call: circle ``k`` through the points
    ``xy[bounds[k]:bounds[k + 1]]``, from ``centres0[k]``, ``radii0[k]``. Returns ``(K, 3)``
    circles, ``(K, 3, 3)`` covariances and ``(K,)`` RMS residuals."""
    start = np.column_stack([np.asarray(centres0, float).reshape(-1, 2), np.maximum(np.asarray(radii0, float), 1e-3)])
    bounds = np.ascontiguousarray(bounds, np.int64)
    if bounds.shape != (start.shape[0] + 1,) or np.any(np.diff(bounds) < 1):
        raise ValueError("fit_circles needs one point or more per circle, bounds[k]:bounds[k + 1]")
    x, res, jac, _ = kernels.fit_circles(np.ascontiguousarray(xy, np.float64), bounds, start, float(scale_m))
    inl, s2, rms = kernels.circle_inliers(res, bounds)
    jtj = np.empty((start.shape[0], 3, 3))
    for k in range(start.shape[0]):
        J = jac[bounds[k] : bounds[k + 1]][inl[bounds[k] : bounds[k + 1]]]
        jtj[k] = J.T @ J
    return x, s2[:, None, None] * _inverse(jtj), rms


def _inverse(a: np.ndarray) -> np.ndarray:
    """``(K, 3, 3)`` inverses of ``a``, NaN for the singular ones."""
    try:
        return np.linalg.inv(a)
    except np.linalg.LinAlgError:
        out = np.full(a.shape, np.nan)
        for k in range(a.shape[0]):
            try:
                out[k] = np.linalg.inv(a[k])
            except np.linalg.LinAlgError:
                pass
        return out


def fit_circle_reference(
    xy: np.ndarray, centre0: np.ndarray, radius0: float, *, scale_m: float = 0.02
) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`fit_circle` with SciPy's public ``least_squares`` (what the compiled fit is
    tested against)."""
    xy = np.asarray(xy, float)
    px, py = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])

    def residual(p: np.ndarray) -> np.ndarray:
        return np.hypot(px - p[0], py - p[1]) - p[2]

    def jacobian(p: np.ndarray) -> np.ndarray:
        ex, ey = p[0] - px, p[1] - py
        d = np.maximum(np.hypot(ex, ey), 1e-9)
        J = np.empty((px.size, 3))
        J[:, 0] = ex / d
        J[:, 1] = ey / d
        J[:, 2] = -1.0
        return J

    start = np.array([centre0[0], centre0[1], max(radius0, 1e-3)])
    sol = optimize.least_squares(residual, start, jac=jacobian, loss="cauchy", f_scale=scale_m, method="trf")
    # scipy-stubs type jac as dense, sparse or a LinearOperator; a dense jac callable gives dense
    cov, rms = _circle_covariance(sol.fun, np.asarray(sol.jac))
    return sol.x, cov, rms


def fit_circles_reference(
    xy: np.ndarray, bounds: np.ndarray, centres0: np.ndarray, radii0: np.ndarray, *, scale_m: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fit_circles` with :func:`fit_circle_reference`, one circle after the other."""
    n = np.asarray(radii0).shape[0]
    fits = [fit_circle_reference(xy[bounds[k] : bounds[k + 1]], centres0[k], float(radii0[k]), scale_m=scale_m) for k in range(n)]
    if not fits:
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0)
    return np.array([f[0] for f in fits]), np.array([f[1] for f in fits]), np.array([f[2] for f in fits])


def _circle_covariance(res: np.ndarray, jac: np.ndarray) -> tuple[np.ndarray, float]:
    """``s² (JᵀJ)⁻¹`` and the RMS residual of the points within 3 robust sigmas of a robust fit
    with residuals ``res`` and (loss-scaled) Jacobian ``jac``."""
    sigma = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-3)
    inl = np.abs(res) <= 3 * sigma
    J, r_in = jac[inl], res[inl]
    dof = max(int(inl.sum()) - 3, 1)
    s2 = float(r_in @ r_in) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    return cov, float(np.sqrt(np.mean(r_in * r_in))) if r_in.size else float("nan")


def stem_groups(graph: PoseGraph, solution: Solution) -> np.ndarray:
    """``(L,)`` stem of each landmark: the solver's (``Solution.landmark_stem``: the loop ties
    in its solve and the reviewer's merges and splits) when it says, else
    :func:`mapreview.backend.graph.landmark_groups` — landmarks tied by a loop that
    ``solution`` keeps share one. Without usable loop weights (none, or not one per loop
    candidate) every landmark is its own stem."""
    n = np.asarray(graph.landmark_xy).reshape(-1, 2).shape[0]
    stem = np.asarray(solution.landmark_stem, dtype=np.int64).reshape(-1)
    if stem.shape[0] == n and n:
        return stem
    weight = np.asarray(solution.loop_weight, float).reshape(-1)
    if len(graph.loop_landmark_ties) == 0 or weight.shape[0] != len(graph.loops):
        return np.arange(n, dtype=np.int64)
    return landmark_groups(graph, weight)


def tree_inventory(
    graph: PoseGraph,
    solution: Solution,
    cloud: MapCloud | None = None,
    *,
    config: MapsConfig | None = None,
    kdtree: spatial.cKDTree | None = None,
) -> TreeInventory:
    """One row per stem, in the world frame of ``solution``; ``landmark_ids`` maps each row to
    the graph's landmarks it merges (landmarks tied by a loop the solution keeps, see
    :func:`stem_groups`), rows ordered by their smallest landmark index.

    With ``cloud`` (projected on ``solution``'s poses), centre and radius are refitted to the
    pooled supporting contour points of the stem's landmarks; a stem with fewer than
    ``tree_min_points`` of them, or whose refit leaves the gate, keeps the ``n_obs``-weighted
    mean of its landmarks' solution centres and graph radii. Without a cloud, centre and radius
    are those means, ``radius_std_m`` and ``contour_spread_m`` are NaN, and ``xy_cov`` is the
    standard error of the stem's pooled observations. ``n_obs`` is summed over the landmarks.
    """
    config = config or MapsConfig()
    centres = np.asarray(solution.landmark_xy, float).reshape(-1, 2)
    radii = np.asarray(graph.landmark_radius_m, float).reshape(-1)
    n = centres.shape[0]
    lm_obs = np.bincount(np.asarray(graph.obs_landmark, np.int64), minlength=n)[:n]

    stems, row_of = np.unique(stem_groups(graph, solution)[:n], return_inverse=True)
    m = stems.shape[0]
    members = [np.flatnonzero(row_of == k).astype(np.int64) for k in range(m)]
    n_obs = np.bincount(row_of, lm_obs, minlength=m).astype(np.int32)
    # a landmark never observed still counts once, so its own centre is kept
    w = np.maximum(lm_obs, 1).astype(float)
    wsum = np.bincount(row_of, w, minlength=m)
    # weighted counts are floats (numpy's stubs type bincount as integer whatever the weights)
    xy: np.ndarray = np.stack([np.bincount(row_of, w * centres[:, i], minlength=m) for i in range(2)], -1)
    xy = xy / wsum[:, None] if m else np.zeros((0, 2))
    radius = np.bincount(row_of, w * radii, minlength=m) / wsum if m else np.zeros(0)
    start_xy, start_r = xy.copy(), radius.copy()
    radius_std = np.full(m, np.nan)
    spread = np.full(m, np.nan)
    xy_cov = _observation_cov(graph, solution, m, row_of)

    if cloud is not None and len(cloud):
        rows, p, cov, rms = _refit_stems(cloud, graph, centres, radii, members, start_xy, start_r, config, kdtree)
        xy[rows], radius[rows] = p[:, :2], p[:, 2]
        xy_cov[rows] = cov[:, :2, :2]
        radius_std[rows] = np.sqrt(np.maximum(cov[:, 2, 2], 0.0))
        spread[rows] = rms
        log.debug("refitted %d of %d tree circles (%d landmarks) to the %s map", rows.size, m, n, cloud.trajectory)

    return TreeInventory(
        xy_m=xy,
        radius_m=radius,
        radius_std_m=radius_std,
        xy_cov=xy_cov,
        n_obs=n_obs,
        contour_spread_m=spread,
        landmark_ids=tuple(members),
    )


def _refit_stems(
    cloud: MapCloud,
    graph: PoseGraph,
    centres: np.ndarray,
    radii: np.ndarray,
    members: list[np.ndarray],
    start_xy: np.ndarray,
    start_r: np.ndarray,
    config: MapsConfig,
    kdtree: spatial.cKDTree | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The stems' circles refitted to their pooled support (:func:`tree_inventory`), all in one
    :func:`fit_circles` call, gated around the landmarks' ``centres`` and graph ``radii``:
    ``(rows, circles, covariances, RMS residuals)`` of the stems whose refit is kept."""
    support = support_points(cloud, graph, centres, radii, gate_m=config.tree_gate_m, kdtree=kdtree)
    # one landmark's support is sorted and unique already
    pooled = [support[lms[0]] if lms.size == 1 else np.unique(np.concatenate([support[lm] for lm in lms])) for lms in members]
    fit = np.flatnonzero([idx.size >= config.tree_min_points for idx in pooled]).astype(np.int64)
    bounds = np.concatenate([[0], np.cumsum([pooled[k].size for k in fit])]).astype(np.int64)
    pts_all = cloud.xyz_m[:, :2].astype(np.float64)
    pts = pts_all[np.concatenate([pooled[k] for k in fit])] if fit.size else np.zeros((0, 2))
    p, cov, rms = fit_circles(pts, bounds, start_xy[fit], start_r[fit])
    moved = np.hypot(*(p[:, :2] - start_xy[fit]).T)
    limit = np.array([np.max(radii[members[k]]) for k in fit]) + config.tree_gate_m
    # an arc too short to pin the circle down leaves the gate: the stem keeps the graph's
    keep = (p[:, 2] > 0) & (p[:, 2] <= limit) & (moved <= limit)
    return fit[keep], p[keep], cov[keep], rms[keep]


def _observation_cov(graph: PoseGraph, solution: Solution, n: int, row_of: np.ndarray) -> np.ndarray:
    """``(n, 2, 2)`` standard error of each row's mean observed position (NaN if < 2), the
    observations of landmark ``l`` pooled into row ``row_of[l]``."""
    cov = np.full((n, 2, 2), np.nan)
    if graph.obs_pose.size == 0:
        return cov
    world = observations_world(graph, solution)
    lm = np.asarray(row_of, np.int64)[np.asarray(graph.obs_landmark, np.int64)]
    cnt = np.bincount(lm, minlength=n)[:n].astype(float)
    mean = np.stack([np.bincount(lm, world[:, i], minlength=n)[:n] for i in range(2)], -1)
    mean = mean / np.maximum(cnt, 1)[:, None]
    d = world - mean[lm]
    outer = d[:, :, None] * d[:, None, :]
    s = np.stack([np.bincount(lm, outer[:, i, j], minlength=n)[:n] for i in range(2) for j in range(2)], -1)
    ok = cnt >= 2
    cov[ok] = (s[ok] / (cnt[ok, None] - 1) / cnt[ok, None]).reshape(-1, 2, 2)
    return cov
