"""Tree inventory: per stem the circle at flight height, refitted to the map's points.

A stem is one landmark, or the landmarks of one tree seen on two passes and tied by a loop
closure the solution keeps (:func:`mapreview.backend.graph.landmark_groups`); they are merged
into one row, so an inventory lists each tree once.

A landmark's supporting contour points are the projected scan points that (a) come from a
keyframe that observed the landmark and (b) lie within ``tree_gate_m`` of its circle. The circle
``|p - c| = r`` is refitted to them by geometric least squares (SciPy); the covariance of
``(cx, cy, r)`` is ``s² (JᵀJ)⁻¹`` with ``s²`` the residual variance (see :func:`fit_circle`
for the robust loss). The diameter at flight
height (the forester's DBH proxy) is ``2 r``.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview.backend.graph import landmark_groups
from mapreview.config import MapsConfig
from mapreview.geometry import rot2
from mapreview.lazy import lazy_module
from mapreview.maps.neighbours import points_in_balls
from mapreview.types import MapCloud, PoseGraph, Solution, TreeInventory

if TYPE_CHECKING:
    from scipy import optimize
else:
    optimize = lazy_module("scipy.optimize")

log = logging.getLogger(__name__)

# SciPy's trust-region loop itself and its loss (see _trf_cauchy); private, so looked up
# defensively at the first fit (SciPy's optimize loads then, not with this module): without
# them (None) the public least_squares runs
_UNSET: Any = object()
_construct_loss: Any = _UNSET
_trf_no_bounds: Any = _UNSET


def _private(module: str, name: str) -> Any:
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):  # pragma: no cover - another SciPy layout
        return None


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
    """Per landmark, the indices into ``cloud`` of its supporting contour points (see module),
    ascending.

    ``centres_xy`` ``(L, 2)`` and ``radii_m`` ``(L,)`` are the circles to gate around. The
    points within ``r + gate_m`` of a centre come from :func:`~mapreview.maps.neighbours.points_in_balls`
    (what SciPy's ``query_ball_point`` lists); then those of the landmark's observing keyframes
    within ``gate_m`` of its circle are kept, for all landmarks at once.
    """
    centres_xy = np.asarray(centres_xy, float).reshape(-1, 2)
    radii_m = np.asarray(radii_m, float).reshape(-1)
    n = centres_xy.shape[0]
    if len(cloud) == 0 or n == 0:
        return [np.zeros(0, np.int64) for _ in range(n)]
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    indptr, idx = points_in_balls(xy, centres_xy, radii_m + gate_m)
    lm = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
    # observed by the point's keyframe: its (landmark, keyframe) pair among the observations'
    kf = cloud.keyframe[idx].astype(np.int64)
    obs_lm, obs_kf = np.asarray(graph.obs_landmark, np.int64), np.asarray(graph.obs_pose, np.int64)
    stride = int(max(kf.max(initial=0), obs_kf.max(initial=0))) + 1
    pairs = np.unique(obs_lm * stride + obs_kf)
    key = lm * stride + kf
    at = np.minimum(np.searchsorted(pairs, key), max(pairs.size - 1, 0))
    keep = pairs[at] == key if pairs.size else np.zeros(key.size, bool)
    idx, lm = idx[keep], lm[keep]
    d = np.hypot(*(xy[idx] - centres_xy[lm]).T)
    keep = np.abs(d - radii_m[lm]) <= gate_m
    idx, lm = idx[keep], lm[keep]
    bounds = np.searchsorted(lm, np.arange(n + 1))
    return [idx[bounds[i] : bounds[i + 1]] for i in range(n)]


def _trf_cauchy(
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable[[np.ndarray], np.ndarray],
    start: np.ndarray,
    scale_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``least_squares(residual, start, jac=jacobian, loss="cauchy", f_scale=scale_m,
    method="trf")``: the same trust-region iterations (SciPy's own ``trf_no_bounds`` and loss,
    with its defaults), without the argument checks and function wrappers around them, which
    cost a stem's refit about as much as the iterations. Returns ``x``, ``fun`` and ``jac``."""
    global _construct_loss, _trf_no_bounds
    if _construct_loss is _UNSET:
        _construct_loss = _private("scipy.optimize._lsq.least_squares", "construct_loss_function")
    if _trf_no_bounds is _UNSET:
        _trf_no_bounds = _private("scipy.optimize._lsq.trf", "trf_no_bounds")
    if _trf_no_bounds is not None and _construct_loss is not None:
        f0 = residual(start)
        try:
            sol = _trf_no_bounds(
                residual, jacobian, start.astype(float), f0, jacobian(start), 1e-8, 1e-8, 1e-8, None,
                np.ones(start.size), _construct_loss(f0.size, "cauchy", scale_m), "exact", {}, 0,
            )
            return np.asarray(sol.x), np.asarray(sol.fun), np.asarray(sol.jac)
        except TypeError:  # another SciPy whose private signature differs: the public call from now on
            log.debug("SciPy's trf_no_bounds has another signature; using least_squares", exc_info=True)
            _trf_no_bounds = None
    sol = optimize.least_squares(residual, start, jac=jacobian, loss="cauchy", f_scale=scale_m, method="trf")
    return np.asarray(sol.x), np.asarray(sol.fun), np.asarray(sol.jac)


def fit_circle(
    xy: np.ndarray, centre0: np.ndarray, radius0: float, *, scale_m: float = 0.02, reference: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust geometric circle through points ``(N, 2)``: Cauchy loss of scale ``scale_m`` on
    the distances to the circle (branches, mixed pixels and a neighbour's returns inside the
    gate must not pull it), then the covariance from the points within 3 robust sigmas.

    Returns ``(cx, cy, r)``, its ``(3, 3)`` covariance and the RMS residual of those points (m).
    ``reference`` fits with SciPy's public ``least_squares`` (what :func:`_trf_cauchy` is
    tested against).
    """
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
    if reference:
        sol = optimize.least_squares(residual, start, jac=jacobian, loss="cauchy", f_scale=scale_m, method="trf")
        # scipy-stubs type jac as dense, sparse or a LinearOperator; a dense jac callable gives dense
        x, res, jac = sol.x, sol.fun, np.asarray(sol.jac)
    else:
        x, res, jac = _trf_cauchy(residual, jacobian, start, scale_m)
    sigma = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-3)
    inl = np.abs(res) <= 3 * sigma
    J, r_in = jac[inl], res[inl]
    dof = max(int(inl.sum()) - 3, 1)
    s2 = float(r_in @ r_in) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    return x, cov, float(np.sqrt(np.mean(r_in * r_in))) if r_in.size else float("nan")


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
        support = support_points(cloud, graph, centres, radii, gate_m=config.tree_gate_m)
        pts_all = cloud.xyz_m[:, :2].astype(np.float64)
        refitted = 0
        for k, lms in enumerate(members):
            idx = np.unique(np.concatenate([support[lm] for lm in lms]))
            if idx.size < config.tree_min_points:
                continue
            p, cov, rms = fit_circle(pts_all[idx], start_xy[k], start_r[k])
            moved = np.hypot(*(p[:2] - start_xy[k]))
            limit = float(np.max(radii[lms])) + config.tree_gate_m
            if not (0 < p[2] <= limit and moved <= limit):
                continue  # the arc is too short to pin the circle down: keep the graph's
            xy[k], radius[k] = p[:2], p[2]
            xy_cov[k] = cov[:2, :2]
            radius_std[k] = np.sqrt(max(cov[2, 2], 0.0))
            spread[k] = rms
            refitted += 1
        log.debug("refitted %d of %d tree circles (%d landmarks) to the %s map", refitted, m, n, cloud.trajectory)

    return TreeInventory(
        xy_m=xy,
        radius_m=radius,
        radius_std_m=radius_std,
        xy_cov=xy_cov,
        n_obs=n_obs,
        contour_spread_m=spread,
        landmark_ids=tuple(members),
    )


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
