"""The one place where the paper's NED frames become ROS REP-103 frames.

The vehicle model and controllers (paper §III) work in NED: world x north, y east, z down;
body x forward, y right, z down (FRD); Euler angles roll φ, pitch θ, yaw ψ (ZYX, ψ clockwise
from north seen from above). Everything the simulator records, and its world, is REP-103: world
ENU (x east, y north, z up), body FLU (x forward, y left, z up).

* world vectors: ``(n, e, d) → (e, n, −d)``; body vectors: ``(f, r, d) → (f, −r, −d)``;
* ``R_enu_flu = P_w · R_ned_frd · P_b`` with the two permutation/sign matrices below;
* hence ENU yaw = π/2 − ψ, and roll about x is kept while pitch changes sign.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mapreview.lazy import lazy_module

if TYPE_CHECKING:
    from scipy.spatial import transform
else:
    transform = lazy_module("scipy.spatial.transform")

P_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED -> ENU (own inverse)
P_BODY = np.diag([1.0, -1.0, -1.0])  # FRD -> FLU (own inverse)


def world_ned_to_enu(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` world vectors NED → ENU (also ENU → NED: the map is its own inverse)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def body_frd_to_flu(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` body vectors FRD → FLU (and back)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def yaw_ned_to_enu(psi: np.ndarray | float) -> np.ndarray | float:
    """NED heading ψ (from north, clockwise) → ENU yaw (from east, counter-clockwise)."""
    return np.pi / 2.0 - psi


def rotation_ned_frd(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` ``R_ned_frd`` from ZYX Euler angles (rad)."""
    return transform.Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()


def rotation_enu_flu(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` ``R_enu_flu`` from the paper's NED Euler angles (rad)."""
    return P_WORLD @ rotation_ned_frd(roll, pitch, yaw) @ P_BODY


def quat_enu_flu(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``(N, 4)`` quaternions ``(x, y, z, w)`` of ``R_enu_flu`` (w ≥ 0 for a stable sign)."""
    q = transform.Rotation.from_matrix(rotation_enu_flu(roll, pitch, yaw)).as_quat()
    return np.where(q[:, 3:4] < 0.0, -q, q)
