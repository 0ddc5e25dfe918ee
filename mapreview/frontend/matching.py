"""Feature-based scan matching: association of tree centres and the closed-form rigid transform.

The closed form follows Lu & Milios (paper ref. [14]): with paired points the least-squares
rotation and translation have an exact solution; we use its weighted SVD-free 2D form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MatchResult:
    """Result of matching features of scan B against scan (or map) A.

    ``rel_pose`` ``(3,)`` is the pose of B's frame in A's frame (``x_A = R x_B + t``), ``cov``
    ``(3, 3)`` its covariance (x, y, yaw), ``matches`` ``(P, 2)`` index pairs ``(a, b)`` of the
    inliers, ``rmse_m`` the inliers' residual after alignment; ``ok`` false when too few pairs.
    """

    rel_pose: np.ndarray
    cov: np.ndarray
    matches: np.ndarray
    inliers: int
    rmse_m: float
    ok: bool


def rigid_transform_2d(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Closed-form least-squares pose ``(x, y, yaw)`` with ``dst ≈ R(yaw) src + t``.

    ``src``, ``dst`` ``(N, 2)`` paired points, ``N ≥ 2`` (or one pair when only translation is
    wanted, returning yaw 0); ``weights`` ``(N,)`` non-negative.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    # Maximise sum w (b · R a): yaw = atan2(sum w (a × b), sum w (a · b))
    cross = np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = np.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    yaw = np.arctan2(cross, dot) if len(src) > 1 else 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    t = md - np.array([c * ms[0] - s * ms[1], s * ms[0] + c * ms[1]])
    return np.array([t[0], t[1], yaw])
