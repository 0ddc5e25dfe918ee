"""SE(2) helpers on arrays of poses ``(..., 3)`` = ``(x, y, yaw)``, trajectory errors, and the column-wise bounds of point arrays.

Every stage composes, inverts and compares planar poses; this is the one place that does it.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rot2(yaw: np.ndarray | float) -> np.ndarray:
    """``(..., 2, 2)`` rotation matrices."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b``: pose b given in the frame of a, expressed in a's parent frame."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


def inverse(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], -1)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a⁻¹ ⊕ b``: pose b in the frame of pose a."""
    return compose(inverse(a), b)


def transform_points(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` in the frame of ``pose`` ``(3,)`` → parent frame ``(N, 2)``."""
    pose = np.asarray(pose, float)
    R = rot2(pose[2])
    return np.asarray(pts, float) @ R.T + pose[:2]


def yaw_from_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Yaw (rotation about z, ZYX convention) of quaternions ``(..., 4)`` ``(x, y, z, w)``."""
    x, y, z, w = np.moveaxis(np.asarray(q_xyzw, float), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """``(..., 4)`` quaternions ``(x, y, z, w)`` of a rotation about z."""
    yaw = np.asarray(yaw, float)
    zeros = np.zeros_like(yaw)
    return np.stack([zeros, zeros, np.sin(yaw / 2), np.cos(yaw / 2)], -1)


def align_se2(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The rigid transform ``(3,)`` that best maps ``est[:, :2]`` onto ``ref[:, :2]``
    (least squares, no scale; Umeyama/Kabsch in 2D). Apply with :func:`compose`."""
    p, q = np.asarray(est, float)[:, :2], np.asarray(ref, float)[:, :2]
    mp, mq = p.mean(0), q.mean(0)
    h = (p - mp).T @ (q - mq)
    yaw = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    t = mq - rot2(yaw) @ mp
    return np.array([t[0], t[1], yaw])


def interpolate_poses(stamp_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``(N, 3)`` poses at ``query_ns`` (yaw unwrapped first)."""
    t = (np.asarray(stamp_ns) - stamp_ns[0]).astype(float)
    tq = (np.asarray(query_ns) - stamp_ns[0]).astype(float)
    yaw = np.unwrap(poses[:, 2])
    out = np.column_stack([np.interp(tq, t, poses[:, 0]), np.interp(tq, t, poses[:, 1]), np.interp(tq, t, yaw)])
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def trajectory_errors(est: np.ndarray, ref: np.ndarray, *, segment_m: float = 10.0) -> dict[str, float]:
    """Errors of ``est`` against ``ref`` (both ``(N, 3)``, same stamps).

    ``ate_rmse_m``: RMSE of positions after SE(2) alignment; ``yaw_rmse_deg`` after alignment;
    ``rpe_per_10m``: mean translational error of relative motions over ``segment_m`` of path,
    as a fraction of ``segment_m`` (the KITTI-style drift); ``path_length_m`` of ``ref``.
    """
    est, ref = np.asarray(est, float), np.asarray(ref, float)
    aligned = compose(align_se2(est, ref), est)
    d = aligned[:, :2] - ref[:, :2]
    ate = float(np.sqrt(np.mean(np.sum(d * d, 1))))
    yaw_rmse = float(np.degrees(np.sqrt(np.mean(wrap_angle(aligned[:, 2] - ref[:, 2]) ** 2))))
    step = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(step)])
    errs = []
    j = 0
    for i in range(len(ref)):
        while j < len(ref) and dist[j] - dist[i] < segment_m:
            j += 1
        if j >= len(ref):
            break
        de = relative(est[i], est[j])
        dr = relative(ref[i], ref[j])
        errs.append(np.linalg.norm(de[:2] - dr[:2]) / (dist[j] - dist[i]))
    return {
        "ate_rmse_m": ate,
        "yaw_rmse_deg": yaw_rmse,
        "rpe_per_10m": float(np.mean(errs)) if errs else float("nan"),
        "path_length_m": float(dist[-1]),
        "final_drift_m": float(np.linalg.norm(d[-1])) if len(d) else float("nan"),
    }


def column_bounds(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``xy.min(0), xy.max(0)`` of ``(N, 2)`` points, column by column: the same values (NumPy's
    reduction along the first axis of a two-column array is ~30 times slower)."""
    return np.array([xy[:, 0].min(), xy[:, 1].min()]), np.array([xy[:, 0].max(), xy[:, 1].max()])
