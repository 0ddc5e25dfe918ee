"""Scans projected on a trajectory: the map as a point cloud, and its Open3D clean-up.

The map of a flight is every keyframe's scan placed on one trajectory (paper §V-C: "projecting
all the scan measurement on the post-optimized trajectory"). Whether the map is consistent
depends only on the trajectory, so the same scans projected on the front-end, windowed, global
or reviewed poses are directly comparable.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d

from mapreview.config import MapsConfig
from mapreview.errors import ExportError
from mapreview.geometry import rot2, yaw_from_quat
from mapreview.lazy import import_open3d
from mapreview.types import Flight, FrontEnd, MapCloud

log = logging.getLogger(__name__)


def laser_in_body(flight: Flight) -> tuple[np.ndarray, float]:
    """``(x, y, yaw)`` of the laser in the body frame and its height above the body origin (m).

    Only the planar part of ``T_body_laser`` is used: the scan plane is assumed level with the
    body's x-y plane (the paper's 2D laser); roll/pitch of the mount are ignored.
    """
    tf = flight.T_body_laser
    if tf is None:
        return np.zeros(3), 0.0
    t = np.asarray(tf.translation_m, float).reshape(3)
    yaw = float(yaw_from_quat(np.asarray(tf.rotation_xyzw, float).reshape(4)))
    return np.array([t[0], t[1], yaw]), float(t[2])


def scan_points_body(flight: Flight, frontend: FrontEnd) -> tuple[np.ndarray, np.ndarray]:
    """The keyframes' valid scan returns in the body frame (FLU).

    Returns ``points`` ``(K, B, 2)`` metres (NaN where the beam has no valid return) and
    ``valid`` ``(K, B)`` bool. Valid: finite and within ``[range_min_m, range_max_m)``;
    REP-117 ``+inf``/``-inf``/NaN and readings at the maximum range are not points.
    """
    idx = _scan_index(flight, frontend)
    return _points_body(flight, idx)


def _scan_index(flight: Flight, frontend: FrontEnd) -> np.ndarray:
    idx = np.asarray(frontend.scan_index, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= len(flight.scan)):
        raise ExportError(
            f"keyframe scan_index out of range (0..{len(flight.scan) - 1}): the front-end result "
            "does not belong to this flight — re-run the front-end on it"
        )
    return idx


def _ranges(flight: Flight, idx: np.ndarray) -> np.ndarray:
    """The ranges of the scans ``idx``, float64 (a copy of these scans only, not of the whole log)."""
    return np.asarray(flight.scan.ranges_m)[idx].astype(np.float64, copy=False)


def _valid(flight: Flight, idx: np.ndarray, ranges: np.ndarray | None = None) -> np.ndarray:
    """``(k, B)`` the beams of the scans ``idx`` with a return: finite and within
    ``[range_min_m, range_max_m)``."""
    geo = flight.scan.geometry
    ranges = _ranges(flight, idx) if ranges is None else ranges
    with np.errstate(invalid="ignore"):
        return np.isfinite(ranges) & (ranges >= geo.range_min_m) & (ranges < geo.range_max_m)


def _points_body(flight: Flight, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`scan_points_body` of the scans ``idx``."""
    geo = flight.scan.geometry
    ranges = _ranges(flight, idx)
    valid = _valid(flight, idx, ranges)
    ang = geo.angles_rad
    r = np.where(valid, ranges, np.nan)
    pts_laser = np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1)  # (K, B, 2)
    T_bl, _ = laser_in_body(flight)
    pts_body = pts_laser @ rot2(T_bl[2]).T + T_bl[:2]
    return pts_body, valid


# keyframes per block of project_scans
PROJECT_BLOCK = 256


def _check_poses(frontend: FrontEnd, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] != len(frontend):
        raise ExportError(
            f"trajectory has shape {poses.shape}, expected ({len(frontend)}, 3): one (x, y, yaw) "
            "per front-end keyframe — pass the poses of a Solution of this flight's graph"
        )
    return poses


def project_scans(
    flight: Flight,
    frontend: FrontEnd,
    poses: np.ndarray,
    *,
    trajectory: str,
    config: MapsConfig | None = None,
) -> MapCloud:
    """Every keyframe's scan placed on ``poses`` ``(K, 3)`` world ``(x, y, yaw)``.

    Point ``b`` of keyframe ``k`` is ``T_world_body[k] · T_body_laser · (r cos a, r sin a)``;
    its z is the keyframe's height ``frontend.z_m[k]`` plus the laser's height on the body,
    its stamp the keyframe's ``stamp_ns`` and its ``keyframe`` the index ``k``.
    ``config`` is accepted for symmetry with the other map steps (no option applies yet).
    """
    del config
    poses = _check_poses(frontend, poses)
    idx = _scan_index(flight, frontend)
    _, z_laser = laser_in_body(flight)
    # in blocks of keyframes: the (k, B, 2) temporaries stay small; every step works per
    # keyframe (or per point), so the points are those of one pass over all keyframes. The
    # outputs are filled in place (their size is the number of valid returns, counted first).
    blocks = range(0, len(poses), PROJECT_BLOCK)
    n_valid = [int(np.count_nonzero(_valid(flight, idx[k0 : k0 + PROJECT_BLOCK]))) for k0 in blocks]
    n = sum(n_valid)
    xyz = np.empty((n, 3), np.float32)
    kf = np.empty(n, np.int32)
    stamp = np.empty(n, np.int64)
    z_m = np.asarray(frontend.z_m, dtype=np.float64)
    stamp_kf = np.asarray(frontend.stamp_ns, dtype=np.int64)
    at = 0
    for k0, count in zip(blocks, n_valid, strict=True):
        k1 = min(k0 + PROJECT_BLOCK, len(poses))
        pts_body, valid = _points_body(flight, idx[k0:k1])
        kf_block, _ = np.nonzero(valid)
        # only the valid returns are placed (the same products and sums as one einsum over all beams)
        p = pts_body[valid]
        del pts_body, valid
        R = rot2(poses[k0:k1, 2])[kf_block]  # (n, 2, 2)
        pose = poses[k0 + kf_block]
        out = xyz[at : at + count]
        out[:, 0] = R[:, 0, 0] * p[:, 0] + R[:, 0, 1] * p[:, 1] + pose[:, 0]  # float64, then float32
        out[:, 1] = R[:, 1, 0] * p[:, 0] + R[:, 1, 1] * p[:, 1] + pose[:, 1]
        del R, p, pose
        kf_block += k0
        out[:, 2] = z_m[kf_block] + z_laser
        kf[at : at + count] = kf_block
        stamp[at : at + count] = stamp_kf[kf_block]
        at += count
    log.debug("projected %d points from %d keyframes on %s", xyz.shape[0], len(frontend), trajectory)
    return MapCloud(trajectory=trajectory, xyz_m=xyz, stamp_ns=stamp, keyframe=kf)


def spatial_order(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """The indices of points ``(N, 2+)`` sorted by the ``cell_m`` cell of their x-y (row by row
    of cells, in index order within a cell): an order in which nearby points come together."""
    cell = np.floor(np.asarray(xyz)[:, :2].astype(np.float64) / cell_m).astype(np.int64)
    return np.lexsort((cell[:, 0], cell[:, 1]))


def _subset(cloud: MapCloud, index: np.ndarray) -> MapCloud:
    index = np.asarray(index, dtype=np.int64)
    return MapCloud(
        trajectory=cloud.trajectory,
        xyz_m=cloud.xyz_m[index],
        stamp_ns=cloud.stamp_ns[index],
        keyframe=cloud.keyframe[index],
    )


def _o3d_cloud(cloud: MapCloud) -> o3d.geometry.PointCloud:
    o3d = import_open3d()

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz_m.astype(np.float64)))


def downsample(cloud: MapCloud, voxel_m: float) -> MapCloud:
    """Voxel-grid downsampling; one point per occupied voxel of edge ``voxel_m`` (m), the
    voxels counted from the cloud's min bound.

    The point is the voxel's centroid; its stamp and keyframe are those of the voxel's last
    source point, so the attributes stay real values. The result is Open3D's
    ``voxel_down_sample_and_trace`` on the cloud's bounds (:func:`downsample_reference`),
    point for point and in its order, without the per-voxel Python lists of its trace (which
    made a ~300 MB peak for a map of 10^6 points; this takes about half): the centroids are
    NumPy's sums in the source order (Open3D's additions), and the order is that of Open3D's
    voxel map, given by Open3D's ``voxel_down_sample`` of one point per voxel inserted in the
    order of the voxels' first points (the same keys into the same map, in the same order).
    """
    if voxel_m <= 0 or len(cloud) == 0:
        return cloud
    xyz = cloud.xyz_m
    lo = xyz.min(0).astype(np.float64)  # Open3D's min bound of the float64 points
    vid, n = _voxel_ids(xyz, lo, float(voxel_m))
    if vid is None:  # more voxels than one int64 numbers
        return downsample_reference(cloud, voxel_m)
    uid, first, inv = np.unique(vid, return_index=True, return_inverse=True)
    del vid
    at = _open3d_voxel_order(uid, first, n, lo, float(voxel_m))
    if at is None:
        return downsample_reference(cloud, voxel_m)
    del first
    count = np.bincount(inv)
    centroid = np.empty((len(uid), 3))
    for c in range(3):  # the sums in the source order, in float64, as Open3D adds the points
        centroid[:, c] = np.bincount(inv, weights=xyz[:, c].astype(np.float64), minlength=len(uid))
    centroid /= count[:, None]
    last = np.argsort(inv, kind="stable")[np.cumsum(count) - 1]  # the last source point of each voxel
    del inv, count
    return MapCloud(
        trajectory=cloud.trajectory,
        xyz_m=centroid[at].astype(np.float32),
        stamp_ns=cloud.stamp_ns[last[at]],
        keyframe=cloud.keyframe[last[at]],
    )


def _voxel_ids(
    xyz: np.ndarray, lo: np.ndarray, voxel_m: float, n: list[int] | None = None
) -> tuple[np.ndarray | None, list[int]]:
    """One int64 per point numbering its voxel ``floor((p - lo) / voxel_m)`` (Open3D's voxel
    index, in float64) as ``(ix · ny + iy) · nz + iz``, and ``n`` ``[nx, ny, nz]`` (by default
    the keys' extent); None when the numbers would not fit."""
    keys = []
    for c in range(3):
        ref = xyz[:, c].astype(np.float64)
        ref -= lo[c]
        ref /= voxel_m
        keys.append(np.floor(ref, out=ref).astype(np.int64))
        del ref
    n = [int(k.max()) + 1 for k in keys] if n is None else n
    if float(n[0]) * n[1] * n[2] >= 2.0**62:
        return None, n
    vid = keys[0]
    vid *= n[1]
    vid += keys[1]
    vid *= n[2]
    vid += keys[2]
    return vid, n


def _open3d_voxel_order(
    uid: np.ndarray, first: np.ndarray, n: list[int], lo: np.ndarray, voxel_m: float
) -> np.ndarray | None:
    """Index into the sorted voxel numbers ``uid`` of each voxel in the order Open3D's voxel map
    gives them: the voxels' centres, in the order of their first source points ``first``,
    through Open3D's ``voxel_down_sample`` (whose grid starts half a voxel below the centres'
    min bound, so its voxel keys are the same). None if Open3D gave other voxels back."""
    import open3d as o3d

    u = uid[np.argsort(first)]
    centres = np.empty((len(u), 3))
    centres[:, 2] = u % n[2]
    u //= n[2]
    centres[:, 1] = u % n[1]
    u //= n[1]
    centres[:, 0] = u
    del u
    centres += 0.5
    centres *= voxel_m
    centres += lo
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
    del centres
    out = np.asarray(pcd.voxel_down_sample(voxel_m).points)  # the centres, in the map's order
    del pcd
    vid, _ = _voxel_ids(out, lo, voxel_m, n)
    if vid is None or len(vid) != len(uid):
        return None
    at = np.searchsorted(uid, vid)
    if not np.array_equal(uid[np.minimum(at, len(uid) - 1)], vid):
        return None
    return at


def downsample_reference(cloud: MapCloud, voxel_m: float) -> MapCloud:
    """:func:`downsample` by Open3D's ``voxel_down_sample_and_trace`` (kept as the reference it
    is tested against)."""
    if voxel_m <= 0 or len(cloud) == 0:
        return cloud
    pcd = _o3d_cloud(cloud)
    down, cubic_id, traces = pcd.voxel_down_sample_and_trace(
        float(voxel_m), pcd.get_min_bound(), pcd.get_max_bound(), False
    )
    # cubic_id (M, 8) holds source indices of each voxel, -1 padded: the largest is its last point
    first = np.asarray(cubic_id).max(axis=1).astype(np.int64)
    for v in np.flatnonzero(first < 0):  # not expected; the full trace always has one
        first[v] = min(traces[v])
    return MapCloud(
        trajectory=cloud.trajectory,
        xyz_m=np.asarray(down.points, dtype=np.float32),
        stamp_ns=cloud.stamp_ns[first],
        keyframe=cloud.keyframe[first],
    )


def remove_outliers(
    cloud: MapCloud,
    *,
    method: str = "statistical",
    neighbors: int = 16,
    std_ratio: float = 2.0,
    radius_m: float = 0.3,
) -> MapCloud:
    """Open3D outlier removal: ``"statistical"`` (mean distance to ``neighbors`` nearest points
    beyond ``std_ratio`` standard deviations), ``"radius"`` (fewer than ``neighbors`` points
    within ``radius_m``), or ``"none"``."""
    if method == "none" or len(cloud) <= neighbors:
        return cloud
    # Open3D searches each point's neighbours in the order of the points: sorted by metre
    # cells, neighbouring searches walk the same branches of its KD-tree (the downsampled
    # points come in hash order; ~2.5 times faster). The neighbours, so each point's mean
    # distance, are the same; the kept points are taken back to their own order.
    order = spatial_order(cloud.xyz_m, 1.0)
    pcd = _o3d_cloud(_subset(cloud, order))
    if method == "statistical":
        _, keep = pcd.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    elif method == "radius":
        _, keep = pcd.remove_radius_outlier(nb_points=int(neighbors), radius=float(radius_m))
    else:
        raise ExportError(f"unknown outlier method {method!r}; use 'statistical', 'radius' or 'none'")
    return _subset(cloud, np.sort(order[np.asarray(keep, dtype=np.int64)]))


def clean_cloud(cloud: MapCloud, config: MapsConfig) -> MapCloud:
    """Downsampling then outlier removal, with the options of ``config``."""
    out = downsample(cloud, config.voxel_m)
    return remove_outliers(
        out,
        method=config.outlier_method,
        neighbors=config.outlier_neighbors,
        std_ratio=config.outlier_std,
        radius_m=config.outlier_radius_m,
    )
