"""Dense scan-to-scan registration, the fallback when a scan holds too few trees (walls, rooms).

ICP, point-to-line: the 2D points are put in the plane z = 0 with normals estimated in 2D from
neighbouring beams, so Open3D's point-to-plane objective becomes point-to-line. The
out-of-plane motions are unobservable there; Open3D's solver leaves them at zero and the
result is projected back to SE(2) anyway. :func:`register` runs that same iteration in its
planar form, compiled (:func:`mapreview.frontend.kernels.icp_point_to_line`: Open3D's
correspondences, normal equations, update and convergence test, poses equal to Open3D's to
1e-9), because Open3D's fixed cost per call (its KD-tree, the search structures, a second
correspondence pass for the information matrix) was most of the time on a 1000-point scan;
the clouds themselves (voxel down-sampling, merging) stay Open3D's.

:func:`register_search` is for sparse logs (a scan every few seconds, a metre and tens of
degrees apart: the classic CARMEN datasets), where ICP from one initial guess falls into the
wrong minimum (and a wide correspondence distance biases it): a correlative search over a grid
of yaws and translations on a likelihood field of the target proposes the initial guesses, ICP
refines each (and the prediction) with short correspondence distances, and the result that
overlaps the target best wins.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapreview.frontend import kernels
from mapreview.frontend.matching import MatchResult
from mapreview.lazy import import_open3d

if TYPE_CHECKING:
    import open3d as o3d


@dataclass(frozen=True)
class ScanCloud:
    """A scan prepared for registration: ``xy`` ``(N, 2)`` body-frame points and the Open3D
    cloud built from them (with 2D normals); ``normals`` ``(N, 2)`` the cloud's normals in the
    plane (taken from the cloud when not given)."""

    xy: np.ndarray
    cloud: o3d.geometry.PointCloud
    normals: np.ndarray | None = None

    def normals2d(self) -> np.ndarray:
        """``(N, 2)`` C-contiguous planar normals."""
        if self.normals is not None:
            return self.normals
        return np.ascontiguousarray(np.asarray(self.cloud.normals)[:, :2])

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def scan_points(ranges_m: np.ndarray, angles_rad: np.ndarray, laser_pose: np.ndarray) -> np.ndarray:
    """Valid ranges (NaN = invalid) ``(B,)`` → ``(N, 2)`` points in the frame of ``laser_pose``'s
    parent (the body), in beam order."""
    ok = np.isfinite(ranges_m)
    r = ranges_m[ok]
    c, s = np.cos(laser_pose[2]), np.sin(laser_pose[2])
    lx, ly = r * np.cos(angles_rad[ok]), r * np.sin(angles_rad[ok])
    return np.column_stack([laser_pose[0] + c * lx - s * ly, laser_pose[1] + s * lx + c * ly])


def make_cloud(xy: np.ndarray, *, voxel_m: float) -> ScanCloud:
    """An Open3D cloud of ordered scan points ``(N, 2)`` with normals from the neighbouring
    beams (the perpendicular of the local tangent)."""
    o3d = import_open3d()

    xy = np.asarray(xy, float)
    if len(xy) >= 3:
        tangent = np.empty_like(xy)
        tangent[1:-1] = xy[2:] - xy[:-2]
        tangent[0], tangent[-1] = xy[1] - xy[0], xy[-1] - xy[-2]
        norm = np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.maximum(norm, 1e-9)
    else:
        normal = np.tile([1.0, 0.0], (len(xy), 1))
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.column_stack([xy, np.zeros(len(xy))]))
    pcd.normals = o3d.utility.Vector3dVector(np.column_stack([normal, np.zeros(len(xy))]))
    if voxel_m > 0 and len(xy):
        pcd = pcd.voxel_down_sample(voxel_m)
    pts = np.ascontiguousarray(np.asarray(pcd.points)[:, :2])
    return ScanCloud(xy=pts, cloud=pcd, normals=np.ascontiguousarray(np.asarray(pcd.normals)[:, :2]))


def merge_clouds(clouds: list[ScanCloud], poses: list[np.ndarray], *, voxel_m: float) -> ScanCloud:
    """One cloud of several scans, each moved by its pose ``(3,)`` (points and normals)."""
    o3d = import_open3d()

    pts, nrm = [], []
    for c, p in zip(clouds, poses, strict=True):
        R = np.array([[np.cos(p[2]), -np.sin(p[2])], [np.sin(p[2]), np.cos(p[2])]])
        pts.append(np.asarray(c.cloud.points)[:, :2] @ R.T + p[:2])
        nrm.append(np.asarray(c.cloud.normals)[:, :2] @ R.T)
    xy, n = np.vstack(pts), np.vstack(nrm)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.column_stack([xy, np.zeros(len(xy))]))
    pcd.normals = o3d.utility.Vector3dVector(np.column_stack([n, np.zeros(len(xy))]))
    if voxel_m > 0 and len(xy):
        pcd = pcd.voxel_down_sample(voxel_m)
    return ScanCloud(xy=np.ascontiguousarray(np.asarray(pcd.points)[:, :2]), cloud=pcd,
                     normals=np.ascontiguousarray(np.asarray(pcd.normals)[:, :2]))


def register(
    target: ScanCloud,
    source: ScanCloud,
    *,
    prior: np.ndarray,
    max_distance_m: float,
    iterations: int,
    sigma_m: float,
    point_to_line: bool = True,
    min_points: int = 20,
    effective_points: int = 0,
) -> MatchResult:
    """Pose ``(3,)`` of the source scan's frame in the target's (``x_target = R x_source + t``)
    by ICP from ``prior``; ``cov`` from Open3D's information matrix of the final
    correspondences (rows/cols of x, y, yaw), scaled by ``sigma_m²`` and the fit's RMSE, and
    by ``correspondences / effective_points`` when positive: neighbouring points' errors are
    correlated (surface texture, beam footprint), so a scan is worth fewer independent points
    than it holds.

    Point-to-line runs compiled (see the module docstring); its information matrix is Open3D's
    ``get_information_matrix_from_point_clouds`` (point-to-point, of the target points of the
    final correspondences) in closed form. ``point_to_line=False`` is Open3D's point-to-point
    ICP."""
    fail = MatchResult(np.asarray(prior, float).copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < max(min_points, 1) or len(source) < max(min_points, 1):
        return fail
    if point_to_line:
        pose, corr, rmse = kernels.icp_point_to_line(
            source.xy, target.xy, target.normals2d(), np.asarray(prior, float), float(max_distance_m),
            int(iterations), _REL_FITNESS, _REL_RMSE, _STEP_TOL,
        )
        if len(corr) < min_points or not np.isfinite(rmse):
            return fail
        # Open3D's information matrix at z = 0, rows/cols (x, y, yaw): per target point q of a
        # correspondence the Jacobian rows [1, 0, -q_y] and [0, 1, q_x]
        q = target.xy[corr[:, 1]]
        sx, sy = float(q[:, 0].sum()), float(q[:, 1].sum())
        m = float(len(q))
        info = np.array([[m, 0.0, -sy], [0.0, m, sx], [-sy, sx, float(np.einsum("ij,ij->", q, q))]])
    else:
        pose, corr, rmse, info = _register_open3d(target, source, prior, max_distance_m, iterations)
        if len(corr) < min_points or not np.isfinite(rmse):
            return fail
    scale = max(sigma_m, float(rmse)) ** 2
    # along a corridor the information is (nearly) singular: a weak prior of 1 m / 1 rad keeps
    # the unobservable direction's variance large but finite (a pseudo-inverse would make it 0)
    cov = np.linalg.inv(info + np.eye(3) * scale) * scale
    if effective_points > 0:
        cov = cov * max(1.0, len(corr) / effective_points)
    return MatchResult(pose, 0.5 * (cov + cov.T), corr.astype(int), int(len(corr)), float(rmse), True)


# Open3D's convergence test as the front-end has always used it (relative change of fitness
# and RMSE), and an update below 1e-9 m / rad ends the iteration too (it has converged)
_REL_FITNESS = 1e-7
_REL_RMSE = 1e-7
_STEP_TOL = 1e-9


def _register_open3d(
    target: ScanCloud, source: ScanCloud, prior: np.ndarray, max_distance_m: float, iterations: int
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Open3D's point-to-point ICP: pose, correspondences, RMSE and information (x, y, yaw)."""
    o3d = import_open3d()

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPoint()
    crit = reg.ICPConvergenceCriteria(relative_fitness=_REL_FITNESS, relative_rmse=_REL_RMSE, max_iteration=iterations)
    res = reg.registration_icp(source.cloud, target.cloud, max_distance_m, _se2_to_mat(prior), est, crit)
    t = np.asarray(res.transformation)
    pose = np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])])
    info6 = np.asarray(reg.get_information_matrix_from_point_clouds(source.cloud, target.cloud, max_distance_m, t))
    # Open3D orders the 6 DoF as (rx, ry, rz, tx, ty, tz): take (tx, ty, rz).
    sel = [3, 4, 2]
    return pose, np.asarray(res.correspondence_set), float(res.inlier_rmse), info6[np.ix_(sel, sel)]


def correlative_candidates(
    target_xy: np.ndarray,
    source_xy: np.ndarray,
    *,
    window_m: float,
    yaw_window_rad: float,
    yaw_step_rad: float,
    grid_m: float,
    n_best: int,
) -> list[np.ndarray]:
    """The ``n_best`` poses ``(3,)`` of the source in the target's frame that put most source
    points near target points, over a grid of yaws within ``±yaw_window_rad`` and translations
    within ``±window_m`` (steps ``yaw_step_rad``, ``grid_m``): a correlative search on a
    likelihood field of the target (SciPy distance transform), the coarse stage that ICP
    cannot do from a far initial guess. Peaks closer than two cells and two yaw steps to a
    better one are skipped."""
    from scipy.ndimage import distance_transform_edt

    if len(target_xy) == 0 or len(source_xy) == 0:
        return []
    lo = target_xy.min(0) - window_m - 2 * grid_m
    hi = target_xy.max(0) + window_m + 2 * grid_m
    shape = np.ceil((hi - lo) / grid_m).astype(int) + 1
    occ = np.ones(shape, bool)
    ij = np.floor((target_xy - lo) / grid_m).astype(int)
    occ[ij[:, 0], ij[:, 1]] = False
    d = distance_transform_edt(occ) * grid_m
    field = np.exp(-0.5 * (d / grid_m) ** 2)
    steps = np.arange(-window_m, window_m + 1e-9, grid_m)
    off = np.round(steps / grid_m).astype(int)
    yaws = np.arange(-yaw_window_rad, yaw_window_rad + 1e-9, yaw_step_rad)
    if len(source_xy) > 120:  # an even subset is enough for the coarse stage
        source_xy = source_xy[np.linspace(0, len(source_xy) - 1, 120).astype(int)]
    scores = np.empty((len(yaws), len(off), len(off)))
    for a, yaw in enumerate(yaws):
        c, s = np.cos(yaw), np.sin(yaw)
        p = source_xy @ np.array([[c, s], [-s, c]])
        q = np.floor((p - lo) / grid_m + 0.5).astype(int)
        ix = np.clip(q[:, 0, None] + off[None, :], 0, shape[0] - 1)  # (P, T)
        iy = np.clip(q[:, 1, None] + off[None, :], 0, shape[1] - 1)
        scores[a] = field[ix[:, :, None], iy[:, None, :]].sum(0)
    out: list[np.ndarray] = []
    taken: list[tuple[int, int, int]] = []
    for flat in np.argsort(scores, axis=None)[::-1]:
        a, u, v = np.unravel_index(flat, scores.shape)
        if any(abs(a - a2) <= 2 and abs(u - u2) <= 2 and abs(v - v2) <= 2 for a2, u2, v2 in taken):
            continue
        taken.append((a, u, v))
        out.append(np.array([steps[u], steps[v], yaws[a]]))
        if len(out) >= n_best:
            break
    return out


def register_search(
    target: ScanCloud,
    source: ScanCloud,
    *,
    priors: list[np.ndarray],
    distances_m: list[float],
    iterations: int,
    sigma_m: float,
    window_m: float = 1.6,
    yaw_window_rad: float = 1.2,
    yaw_step_rad: float = 0.035,
    grid_m: float = 0.1,
    n_best: int = 6,
    prior_cost: tuple[float, float] = (0.0, 0.0),
    degenerate_ratio: float = 0.0,
    min_points: int = 20,
    effective_points: int = 0,
) -> MatchResult:
    """Like :func:`register`, from several initial guesses (see the module docstring): the
    ``priors`` and the ``n_best`` peaks of :func:`correlative_candidates`. ICP runs from each
    through ``distances_m`` (coarse to fine); a result is scored by its overlap (the share of
    source and target points within ``distances_m[-1]`` of the other cloud) less ``prior_cost``
    ``(per metre, per radian)`` of its distance from ``priors[0]``; the best is
    :func:`register` at ``distances_m[-1]`` (its covariance, inliers and RMSE). When the
    translation's variance along one direction exceeds ``degenerate_ratio`` times the other's (a
    corridor), the translation along it is ``priors[0]``'s (0 disables)."""
    o3d = import_open3d()

    reg = o3d.pipelines.registration
    fail = MatchResult(np.asarray(priors[0], float).copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < min_points or len(source) < min_points:
        return fail
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations)
    fine = distances_m[-1]
    n_src, n_tgt = len(source), len(target)
    p0 = np.asarray(priors[0], float)

    def score(t: np.ndarray) -> tuple[float, float]:
        # overlap both ways (a wrong turn in a symmetric room matches fewer map points), less
        # a small cost of straying from the first prior
        ev = reg.evaluate_registration(source.cloud, target.cloud, fine, t)
        back = reg.evaluate_registration(target.cloud, source.cloud, fine, np.linalg.inv(t))
        both = (len(ev.correspondence_set) + len(back.correspondence_set)) / (n_src + n_tgt)
        dyaw = abs((np.arctan2(t[1, 0], t[0, 0]) - p0[2] + np.pi) % (2 * np.pi) - np.pi)
        cost = prior_cost[0] * float(np.hypot(t[0, 3] - p0[0], t[1, 3] - p0[1])) + prior_cost[1] * dyaw
        return float(both) - cost, -float(ev.inlier_rmse)

    hyps = [np.asarray(p, float) for p in priors]
    hyps += correlative_candidates(target.xy, source.xy, window_m=window_m, yaw_window_rad=yaw_window_rad,
                                   yaw_step_rad=yaw_step_rad, grid_m=grid_m, n_best=n_best)
    def icp(t: np.ndarray, d: float) -> np.ndarray:
        return _planar(np.asarray(reg.registration_icp(source.cloud, target.cloud, d, t, est, crit).transformation))

    # every guess at the first distance; the two best through the finer ones
    first = sorted(((score(t), i, t) for i, t in enumerate(icp(_se2_to_mat(h), distances_m[0]) for h in hyps)),
                   key=lambda x: x[:2], reverse=True)
    best_sc, _, best_t = first[0]
    for _, _, t in first[:2]:
        for d in distances_m[1:]:
            t = icp(t, d)
        sc = score(t)
        if sc > best_sc:
            best_sc, best_t = sc, t
    pose = np.array([best_t[0, 3], best_t[1, 3], np.arctan2(best_t[1, 0], best_t[0, 0])])
    res = register(target, source, prior=pose, max_distance_m=fine, iterations=iterations, sigma_m=sigma_m,
                   min_points=min_points, effective_points=effective_points)
    if res.ok and degenerate_ratio > 0:
        # along a corridor the scans do not see the translation: there the prior's stands
        w, v = np.linalg.eigh(res.cov[:2, :2])
        if w[1] > degenerate_ratio * max(w[0], 1e-12):
            u = v[:, 1]
            t = res.rel_pose[:2] + u * float(u @ (p0[:2] - res.rel_pose[:2]))
            res = dataclasses.replace(res, rel_pose=np.array([t[0], t[1], res.rel_pose[2]]))
    return res


def _planar(t: np.ndarray) -> np.ndarray:
    """The SE(2) part of a 4x4 transform, as a 4x4 transform."""
    return _se2_to_mat(np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])]))


def _se2_to_mat(pose: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = pose[:2]
    return m
