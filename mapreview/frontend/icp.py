"""Dense scan-to-scan registration, the fallback when a scan holds too few trees (walls, rooms).

Open3D's ICP, point-to-line: the 2D points are put in the plane z = 0 with normals estimated
in 2D from neighbouring beams, so Open3D's point-to-plane objective becomes point-to-line.
The out-of-plane motions are unobservable there; Open3D's solver leaves them at zero and the
result is projected back to SE(2) anyway.

:func:`register_search` is for sparse logs (a scan every few seconds, a metre and tens of
degrees apart: the classic CARMEN datasets), where ICP from one initial guess falls into the
wrong minimum: ICP runs from several initial guesses (the prediction and no motion, each turned
by a set of yaw offsets) at a coarse correspondence distance, every result is scored by the
share of source points that find a target point within the finest distance, and the best few
are refined coarse to fine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapreview.frontend.matching import MatchResult


@dataclass(frozen=True)
class ScanCloud:
    """A scan prepared for registration: ``xy`` ``(N, 2)`` body-frame points and the Open3D
    cloud built from them (with 2D normals)."""

    xy: np.ndarray
    cloud: object  # open3d.geometry.PointCloud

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
    import open3d as o3d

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
    pts = np.asarray(pcd.points)[:, :2]
    return ScanCloud(xy=pts, cloud=pcd)


def merge_clouds(clouds: list[ScanCloud], poses: list[np.ndarray], *, voxel_m: float) -> ScanCloud:
    """One cloud of several scans, each moved by its pose ``(3,)`` (points and normals)."""
    import open3d as o3d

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
    return ScanCloud(xy=np.asarray(pcd.points)[:, :2], cloud=pcd)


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
    than it holds."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    fail = MatchResult(np.asarray(prior, float).copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < min_points or len(source) < min_points:
        return fail
    init = _se2_to_mat(prior)
    est = reg.TransformationEstimationPointToPlane() if point_to_line else reg.TransformationEstimationPointToPoint()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations)
    res = reg.registration_icp(source.cloud, target.cloud, max_distance_m, init, est, crit)
    corr = np.asarray(res.correspondence_set)
    if len(corr) < min_points or not np.isfinite(res.inlier_rmse):
        return fail
    t = np.asarray(res.transformation)
    pose = np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])])
    info6 = np.asarray(
        reg.get_information_matrix_from_point_clouds(source.cloud, target.cloud, max_distance_m, t)
    )
    # Open3D orders the 6 DoF as (rx, ry, rz, tx, ty, tz): take (tx, ty, rz).
    sel = [3, 4, 2]
    info = info6[np.ix_(sel, sel)]
    scale = max(sigma_m, float(res.inlier_rmse)) ** 2
    cov = np.linalg.pinv(info) * scale
    if effective_points > 0:
        cov = cov * max(1.0, len(corr) / effective_points)
    return MatchResult(pose, 0.5 * (cov + cov.T), corr.astype(int), int(len(corr)), float(res.inlier_rmse), True)


def register_search(
    target: ScanCloud,
    source: ScanCloud,
    *,
    priors: list[np.ndarray],
    yaw_offsets_rad: list[float],
    distances_m: list[float],
    iterations: int,
    sigma_m: float,
    accept_fitness: float = 0.9,
    refine: int = 3,
    prior_cost: tuple[float, float] = (0.0, 0.0),
    min_points: int = 20,
    effective_points: int = 0,
) -> MatchResult:
    """Like :func:`register`, from several initial guesses (see the module docstring).

    A result is scored by its overlap (the share of source and target points within the finest
    distance of the other cloud) less ``prior_cost`` ``(per metre, per radian)`` of its distance
    from ``priors[0]``.

    Every prior of ``priors`` is tried as is, then turned by ``±yaw_offsets_rad``; ICP from each
    at ``distances_m[0]``; a result whose fitness at ``distances_m[-1]`` reaches
    ``accept_fitness`` ends the search early. The ``refine`` best are refined through
    ``distances_m`` and the final one is :func:`register` at ``distances_m[-1]`` (its
    covariance). ``inliers``/``rmse_m`` are the final registration's."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    fail = MatchResult(np.asarray(priors[0], float).copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)
    if len(target) < min_points or len(source) < min_points:
        return fail
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations)
    fine = distances_m[-1]

    inv = np.linalg.inv
    n_src, n_tgt = len(source), len(target)

    p0 = np.asarray(priors[0], float)

    def score(t: np.ndarray) -> tuple[float, float]:
        # overlap both ways (a wrong turn in a symmetric room matches fewer map points), less
        # a small cost of straying from the first prior (a corridor slides along itself)
        ev = reg.evaluate_registration(source.cloud, target.cloud, fine, t)
        back = reg.evaluate_registration(target.cloud, source.cloud, fine, inv(t))
        both = (len(ev.correspondence_set) + len(back.correspondence_set)) / (n_src + n_tgt)
        dyaw = abs((np.arctan2(t[1, 0], t[0, 0]) - p0[2] + np.pi) % (2 * np.pi) - np.pi)
        cost = prior_cost[0] * float(np.hypot(t[0, 3] - p0[0], t[1, 3] - p0[1])) + prior_cost[1] * dyaw
        return float(both) - cost, -float(ev.inlier_rmse)

    inits = []
    for p in priors:
        p = np.asarray(p, float)
        if any(np.hypot(*(p[:2] - q[:2])) < 0.1 and abs((p[2] - q[2] + np.pi) % (2 * np.pi) - np.pi) < 0.05 for q in inits):
            continue
        inits.append(p)
    hyps = [p + np.array([0.0, 0.0, d]) for p in inits for d in [0.0] + [s * a for a in yaw_offsets_rad for s in (1, -1)]]
    scored = []
    for h in hyps:
        r = reg.registration_icp(source.cloud, target.cloud, distances_m[0], _se2_to_mat(h), est, crit)
        t = _planar(np.asarray(r.transformation))
        sc = score(t)
        scored.append((sc, t))
        if sc[0] >= accept_fitness:
            break
    scored.sort(key=lambda x: x[0], reverse=True)
    best_sc, best_t = scored[0]
    for _, t in scored[:refine]:
        for d in distances_m[1:]:
            r = reg.registration_icp(source.cloud, target.cloud, d, t, est, crit)
            t = _planar(np.asarray(r.transformation))
        sc = score(t)
        if sc > best_sc:
            best_sc, best_t = sc, t
    pose = np.array([best_t[0, 3], best_t[1, 3], np.arctan2(best_t[1, 0], best_t[0, 0])])
    return register(target, source, prior=pose, max_distance_m=fine, iterations=iterations, sigma_m=sigma_m,
                    min_points=min_points, effective_points=effective_points)


def _planar(t: np.ndarray) -> np.ndarray:
    """The SE(2) part of a 4x4 transform, as a 4x4 transform."""
    return _se2_to_mat(np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])]))


def _se2_to_mat(pose: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = pose[:2]
    return m
