"""Scan-to-submap registration for sparse logs (a scan every few seconds, a metre and tens of
degrees apart: the classic CARMEN datasets), with a covariance that knows corridors.

:func:`register_submap` proposes initial guesses as :func:`mapreview.frontend.icp.register_search`
does (the priors and the peaks of a correlative search), refines each by Open3D's
point-to-line ICP through shrinking correspondence distances and keeps the one that overlaps
the submap best. The overlap is counted both ways, but the submap's points count only where
the scan could have seen them: inside the scan's field of view (its bearings and its range)
at the hypothesis. A forward-looking 180° laser sees nothing of the submap behind it, so
counting all the submap's points pulls every step backwards — in a corridor the match that
overlaps the submap most is the one that has not moved (on ``aces`` runs of 5–15 one-metre
steps came out ~0 m that way).

:func:`line_covariance`: the covariance of the result from the point-to-line information of
ICP's final correspondences (each residual is the distance along the target's normal), scaled
by the fit's residual variance and by ``correspondences / effective_points`` (neighbouring
points' errors are correlated), with a weak prior (``prior_sigma``) so that the unobservable
direction of a corridor keeps a large but finite variance. Open3D's own information matrix is
point-to-point: it sees the translation along a corridor as well as across it, which makes
the steps overconfident where they are weakest. The covariance is returned in GTSAM's Pose2
convention (a perturbation on the right, in the source's frame), as ``FrontEnd.odom_cov``
and the loop candidates hold it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from mapreview.frontend import icp
from mapreview.frontend.matching import MatchResult
from mapreview.lazy import import_open3d, lazy_module

if TYPE_CHECKING:
    from scipy import spatial
else:
    spatial = lazy_module("scipy.spatial")

#: the failure result's covariance: the edge says nothing
_FAIL_COV = np.diag([1e6, 1e6, 1e3])


def line_information(target: icp.ScanCloud, source: icp.ScanCloud, pose: np.ndarray, matches: np.ndarray) -> np.ndarray:
    """``(3, 3)`` point-to-line information (unit noise) of the correspondences ``matches``
    ``(M, 2)`` (source index, target index) at ``pose`` (the source's frame in the target's),
    rows/cols ``(x, y, yaw)`` of a left perturbation in the target's frame."""
    corr = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    normals = smooth_normals(target.xy, corr[:, 1])
    p = source.xy[corr[:, 0]]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    q = np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]]) + pose[:2]
    jac = np.column_stack([normals, normals[:, 1] * q[:, 0] - normals[:, 0] * q[:, 1]])
    return jac.T @ jac


def smooth_normals(xy: np.ndarray, idx: np.ndarray, k: int = 8) -> np.ndarray:
    """``(len(idx), 2)`` unit normals at the points ``xy[idx]`` from the principal axes of their
    ``k`` nearest neighbours in ``xy``. The clouds' normals come from the two neighbouring
    beams: their range noise tilts them by a few degrees, and summed over hundreds of points
    along a corridor those tilts would claim an information along it that the walls do not
    hold."""
    if len(xy) < 3 or len(idx) == 0:
        return np.tile([1.0, 0.0], (len(idx), 1))
    _, nb = spatial.cKDTree(xy).query(xy[idx], k=min(k, len(xy)))
    pts = xy[nb]  # (M, k, 2)
    d = pts - pts.mean(axis=1, keepdims=True)
    c = np.einsum("mki,mkj->mij", d, d)
    _, v = np.linalg.eigh(c)
    return v[:, :, 0]  # the eigenvector of the smallest eigenvalue


def ad_inverse(pose: np.ndarray) -> np.ndarray:
    """``(3, 3)`` adjoint of ``pose⁻¹`` in Pose2's ``(x, y, yaw)`` tangent: a left perturbation
    ``exp(η) T`` equals ``T exp(Ad(T⁻¹) η)``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ix, iy = -(c * pose[0] + s * pose[1]), s * pose[0] - c * pose[1]  # translation of pose⁻¹
    ci, si = c, -s
    return np.array([[ci, -si, iy], [si, ci, -ix], [0.0, 0.0, 1.0]])


def line_covariance(
    target: icp.ScanCloud,
    source: icp.ScanCloud,
    res: MatchResult,
    *,
    sigma_m: float,
    effective_points: int,
    prior_sigma: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """``(3, 3)`` covariance of ``res.rel_pose`` (see the module docstring): the point-to-line
    information of ``res.matches`` over ``max(sigma_m, res.rmse_m)²``, times
    ``effective_points / correspondences`` when fewer, plus a prior of ``prior_sigma`` (m, rad)
    per axis; in GTSAM's Pose2 convention (right perturbation)."""
    n = len(np.asarray(res.matches).reshape(-1, 2))
    info = line_information(target, source, res.rel_pose, res.matches)
    info = info / max(sigma_m, float(res.rmse_m)) ** 2
    if effective_points > 0 and n > effective_points:
        info = info * (effective_points / n)
    info = info + np.diag([prior_sigma[0] ** -2, prior_sigma[0] ** -2, prior_sigma[1] ** -2])
    ad = ad_inverse(res.rel_pose)
    cov = ad @ np.linalg.inv(info) @ ad.T
    return 0.5 * (cov + cov.T)


def visible_overlap(
    target_xy: np.ndarray,
    target_tree: spatial.cKDTree,
    source_xy: np.ndarray,
    pose: np.ndarray,
    dist: float,
    view: tuple[float, float, float],
) -> float:
    """Overlap of the source moved by ``pose`` with the target: the share of the source's
    points with a target point within ``dist``, plus the share of the target's points inside
    the source's view ``(min bearing, max bearing, max range)`` (seen from the source's origin)
    with a source point within ``dist``, over both counts."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    moved = source_xy @ np.array([[c, s], [-s, c]]) + pose[:2]
    d_src, _ = target_tree.query(moved, distance_upper_bound=dist)
    hit_src = int(np.sum(np.isfinite(d_src)))
    # the target in the source's frame: its points inside the view
    rel = target_xy - pose[:2]
    local = rel @ np.array([[c, -s], [s, c]])
    r = np.hypot(local[:, 0], local[:, 1])
    b = np.arctan2(local[:, 1], local[:, 0])
    lo, hi, reach = view
    seen = target_xy[(r <= reach) & (b >= lo) & (b <= hi)]
    hit_tgt = 0
    if len(seen):
        d_tgt, _ = spatial.cKDTree(moved).query(seen, distance_upper_bound=dist)
        hit_tgt = int(np.sum(np.isfinite(d_tgt)))
    return (hit_src + hit_tgt) / max(len(source_xy) + len(seen), 1)


def scan_view(xy: np.ndarray, margin_rad: float = 0.05) -> tuple[float, float, float]:
    """``(min bearing, max bearing, max range)`` of a scan's points ``(N, 2)`` seen from its
    frame's origin (the body; the laser sits near it), widened by ``margin_rad``. A scan whose
    bearings span more than ~300° sees all round: ``(-π, π, range)``."""
    if len(xy) == 0:
        return (-math.pi, math.pi, 0.0)
    b = np.arctan2(xy[:, 1], xy[:, 0])
    r = float(np.max(np.hypot(xy[:, 0], xy[:, 1])))
    lo, hi = float(b.min()), float(b.max())
    if hi - lo > math.radians(300):
        return (-math.pi, math.pi, r)
    return (lo - margin_rad, hi + margin_rad, r)


def register_submap(
    target: icp.ScanCloud,
    source: icp.ScanCloud,
    *,
    priors: list[np.ndarray],
    distances_m: list[float],
    iterations: int,
    sigma_m: float,
    window_m: float,
    yaw_window_rad: float,
    yaw_step_rad: float,
    grid_m: float,
    n_best: int,
    prior_cost: tuple[float, float] = (0.0, 0.0),
    degenerate_ratio: float = 0.0,
    min_points: int = 20,
    effective_points: int = 0,
) -> MatchResult:
    """Pose ``(3,)`` of the source scan's frame in the target's (a submap) from several initial
    guesses (see the module docstring): the ``priors`` and the ``n_best`` peaks of
    :func:`mapreview.frontend.icp.correlative_candidates`. ICP runs from each through
    ``distances_m`` (coarse to fine; every guess at the first, the two best through the
    rest); a result is scored by :func:`visible_overlap` at ``distances_m[-1]`` less
    ``prior_cost`` ``(per metre, per radian)`` of its distance from ``priors[0]``. The best is
    refined by :func:`mapreview.frontend.icp.register` (inliers, RMSE) and its covariance is
    :func:`line_covariance`. When the translation's variance along one direction exceeds
    ``degenerate_ratio`` times the other's (a corridor), the translation along it is
    ``priors[0]``'s (0 disables); the covariance keeps that direction's large variance."""
    o3d = import_open3d()

    reg = o3d.pipelines.registration
    p0 = np.asarray(priors[0], float)
    fail = MatchResult(p0.copy(), _FAIL_COV.copy(), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < min_points or len(source) < min_points:
        return fail
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations)
    fine = distances_m[-1]
    tree = spatial.cKDTree(target.xy)
    view = scan_view(source.xy)

    def as_pose(t: np.ndarray) -> np.ndarray:
        return np.array([t[0, 3], t[1, 3], math.atan2(t[1, 0], t[0, 0])])

    def score(t: np.ndarray) -> float:
        p = as_pose(t)
        dyaw = abs((p[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi)
        cost = prior_cost[0] * float(np.hypot(p[0] - p0[0], p[1] - p0[1])) + prior_cost[1] * dyaw
        return visible_overlap(target.xy, tree, source.xy, p, fine, view) - cost

    def run_icp(t: np.ndarray, d: float) -> np.ndarray:
        return icp._planar(np.asarray(reg.registration_icp(source.cloud, target.cloud, d, t, est, crit).transformation))

    hyps = [np.asarray(p, float) for p in priors]
    hyps += icp.correlative_candidates(target.xy, source.xy, window_m=window_m, yaw_window_rad=yaw_window_rad,
                                       yaw_step_rad=yaw_step_rad, grid_m=grid_m, n_best=n_best)
    first = sorted(((score(t), i, t) for i, t in enumerate(run_icp(icp._se2_to_mat(h), distances_m[0]) for h in hyps)),
                   key=lambda x: x[:2], reverse=True)
    best_sc, _, best_t = first[0]
    for _, _, t in first[:2]:
        for d in distances_m[1:]:
            t = run_icp(t, d)
        sc = score(t)
        if sc > best_sc:
            best_sc, best_t = sc, t
    res = icp.register(target, source, prior=as_pose(best_t), max_distance_m=fine, iterations=iterations,
                       sigma_m=sigma_m, min_points=min_points)
    if not res.ok:
        return res
    cov = line_covariance(target, source, res, sigma_m=sigma_m, effective_points=effective_points)
    res = dataclasses.replace(res, cov=cov)
    if degenerate_ratio > 0:
        res = _prior_along_corridor(target, source, res, p0, degenerate_ratio)
    return res


def _prior_along_corridor(
    target: icp.ScanCloud, source: icp.ScanCloud, res: MatchResult, prior: np.ndarray, degenerate_ratio: float
) -> MatchResult:
    """Along a corridor the scans do not see the translation: there the prior's stands. When
    the translation's variance along one direction exceeds ``degenerate_ratio`` times the
    other's (in the target's frame, where the translation is estimated), ``res``'s translation
    along it is replaced by ``prior``'s."""
    info = line_information(target, source, res.rel_pose, res.matches)
    w, v = np.linalg.eigh(np.linalg.inv(info + np.eye(3) * 1e-6)[:2, :2])
    if w[1] > degenerate_ratio * max(w[0], 1e-12):
        u = v[:, 1]
        t = res.rel_pose[:2] + u * float(u @ (prior[:2] - res.rel_pose[:2]))
        res = dataclasses.replace(res, rel_pose=np.array([t[0], t[1], res.rel_pose[2]]))
    return res
