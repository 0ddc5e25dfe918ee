"""Aligning two keyframes the reviewer picked, for a loop closure the detector missed.

The back-end's own verification comes first (:func:`mapreview.backend.loops.verify_loop`: RANSAC
over pairs of trees gated by the guess's heading, closed-form refit); when the trees do not
match (too few, a room, a guess too far off), the front-end's dense registration
(:func:`mapreview.frontend.icp.register`, Open3D point-to-line ICP) runs from the guess,
coarse to fine. No new matcher: this module only chooses between the two and reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapreview.backend.loops import odom_disagreement, verify_loop
from mapreview.config import BackendConfig, FrontendConfig
from mapreview.frontend import icp
from mapreview.frontend.matching import MatchResult
from mapreview.types import TreeFeatures

#: ICP passes from the guess: correspondence distances (m), the last one the front-end's
ICP_COARSE_TO_FINE_M = (2.0, 1.0)


@dataclass(frozen=True)
class Alignment:
    """The pose of keyframe ``j`` in ``i``'s frame found from ``guess``: ``method`` is
    "features" (trees matched), "icp" (scans registered) or "" (nothing fits: ``match.ok``
    false). ``moved_m`` / ``moved_deg``: how far the result is from the guess."""

    i: int
    j: int
    guess: np.ndarray
    match: MatchResult
    method: str
    moved_m: float
    moved_deg: float

    @property
    def ok(self) -> bool:
        return bool(self.match.ok)

    def summary(self) -> str:
        m = self.match
        if not m.ok:
            return "no alignment: the trees do not match and ICP did not converge from the guess"
        what = f"{m.inliers} matched trees" if self.method == "features" else f"{m.inliers} ICP correspondences"
        return f"{self.method}: {what}, RMSE {m.rmse_m:.3f} m, {self.moved_m:.2f} m / {self.moved_deg:.1f}° from the guess"


def align_keyframes(
    i: int,
    j: int,
    guess: np.ndarray,
    features_i: TreeFeatures,
    features_j: TreeFeatures,
    scan_i: np.ndarray,
    scan_j: np.ndarray,
    backend: BackendConfig,
    frontend: FrontendConfig,
) -> Alignment:
    """Align keyframe ``j`` to ``i`` from ``guess`` ``(3,)`` (pose of j in i, e.g. from the
    current solution or the reviewer's drag); ``scan_*`` ``(B, 2)`` body-frame points (NaN
    where no return). Trees first (with the loop detector's thresholds), then ICP."""
    guess = np.asarray(guess, dtype=float)
    m = verify_loop(features_i, features_j, guess, backend, np.random.default_rng(backend.loop_seed))
    method = "features" if m.ok else ""
    if not m.ok:
        a = np.asarray(scan_i, float)
        b = np.asarray(scan_j, float)
        a, b = a[np.isfinite(a).all(1)], b[np.isfinite(b).all(1)]
        ca, cb = icp.make_cloud(a, voxel_m=frontend.icp_voxel_m), icp.make_cloud(b, voxel_m=frontend.icp_voxel_m)
        pose = guess
        res = None
        for dist in (*ICP_COARSE_TO_FINE_M, frontend.icp_max_distance_m):
            res = icp.register(ca, cb, prior=pose, max_distance_m=float(dist), iterations=frontend.icp_iterations,
                               sigma_m=frontend.range_sigma_m, effective_points=frontend.icp_effective_points)
            if not res.ok:
                break
            pose = res.rel_pose
        if res is not None and res.ok and res.rmse_m <= max(backend.loop_max_rmse_m, frontend.icp_max_distance_m / 2):
            m, method = res, "icp"
        elif res is not None:
            m = MatchResult(res.rel_pose, res.cov, res.matches, res.inliers, res.rmse_m, False)
    d = odom_disagreement(m.rel_pose, guess)
    return Alignment(int(i), int(j), guess, m, method, float(np.hypot(d[0], d[1])), float(np.degrees(abs(d[2]))))
