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


def match_features(
    a_xy: np.ndarray,
    b_xy: np.ndarray,
    *,
    prior: np.ndarray | None = None,
    prior_cov: np.ndarray | None = None,
    a_cov: np.ndarray | None = None,
    b_cov: np.ndarray | None = None,
    gate_m: float = 0.6,
    consistency_m: float = 0.2,
    min_inliers: int = 3,
    sigma_m: float = 0.02,
    iterations: int = 1,
) -> MatchResult:
    """Match features ``b_xy`` ``(Nb, 2)`` of scan B against ``a_xy`` ``(Na, 2)`` of scan (or
    local map) A and solve the pose of B in A.

    1. **Gated association** under ``prior`` ``(3,)`` (pose of B in A; identity when None):
       each predicted ``b`` takes its nearest ``a`` within ``gate_m``, mutually nearest only.
    2. **Closed-form solve** (:func:`rigid_transform_2d`, each pair weighted by the inverse of
       its variance).
    3. **Rejection of wrong pairs** when a pair's residual exceeds ``consistency_m``: a rigid
       motion keeps distances, so pairs whose distances to the other pairs disagree between A
       and B by more than ``consistency_m`` are dropped (greedy maximum consistent set) and the
       rest solved again; then ``iterations`` rounds of re-association under the solution.
    4. **Covariance**: the inverse of the Gauss-Newton information ``sum J^T J / s_i`` with
       ``J = [I | dR/dyaw b]`` and ``s_i`` the pair's variance (``a_cov`` and ``b_cov`` as
       ``(N, 2, 2)`` covariances, reduced to their mean eigenvalue, or ``(N,)`` variances;
       default ``sigma_m²``), inflated by the residual's chi² per degree of freedom when the
       fit is worse than the variances say.

    ``prior_cov`` ``(3, 3)``: when given, the prior is also a measurement (e.g. the IMU's heading
    change, tight on yaw and loose on x, y), fused with the match by information weighting.
    """
    a_xy = np.asarray(a_xy, float).reshape(-1, 2)
    b_xy = np.asarray(b_xy, float).reshape(-1, 2)
    pose = np.zeros(3) if prior is None else np.asarray(prior, float).copy()
    need = max(min_inliers, 2)
    if len(a_xy) < need or len(b_xy) < need:
        return _failed(pose)
    var_a = _variances(a_cov, len(a_xy), sigma_m)
    var_b = _variances(b_cov, len(b_xy), 0.0 if a_cov is not None else sigma_m)
    pairs = None
    for _ in range(iterations + 1):
        new = _associate(a_xy, b_xy, pose, gate_m)
        if len(new) < need:
            break
        if pairs is not None and np.array_equal(new, pairs):
            break
        w = 1.0 / (var_a[new[:, 0]] + var_b[new[:, 1]])
        trial = rigid_transform_2d(b_xy[new[:, 1]], a_xy[new[:, 0]], w)
        if _max_residual(a_xy[new[:, 0]], b_xy[new[:, 1]], trial) > consistency_m:
            # some pair disagrees with the others: keep the largest mutually consistent set
            new = new[_consistent(a_xy[new[:, 0]], b_xy[new[:, 1]], consistency_m)]
            if len(new) < need:
                break
            w = 1.0 / (var_a[new[:, 0]] + var_b[new[:, 1]])
            trial = rigid_transform_2d(b_xy[new[:, 1]], a_xy[new[:, 0]], w)
        pairs, pose = new, trial
    if pairs is None:
        return _failed(pose)
    w = 1.0 / (var_a[pairs[:, 0]] + var_b[pairs[:, 1]])
    a_in, b_in = a_xy[pairs[:, 0]], b_xy[pairs[:, 1]]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rbx, rby = c * b_in[:, 0] - s * b_in[:, 1], s * b_in[:, 0] + c * b_in[:, 1]
    ex, ey = rbx + pose[0] - a_in[:, 0], rby + pose[1] - a_in[:, 1]
    # information of (x, y, yaw): J_i = [[1, 0, -rby], [0, 1, rbx]] weighted by w_i
    sw, swx, swy = w.sum(), (w * rbx).sum(), (w * rby).sum()
    info = np.array([[sw, 0.0, -swy], [0.0, sw, swx], [-swy, swx, (w * (rbx * rbx + rby * rby)).sum()]])
    chi2 = float((w * (ex * ex + ey * ey)).sum())
    dof = max(2 * len(pairs) - 3, 1)
    info = info / max(1.0, chi2 / dof)
    if prior_cov is not None and prior is not None:
        # Information-weighted fusion of the match with the prior (one Gauss-Newton step of
        # the joint problem; it is nearly linear at this scale).
        p_info = np.linalg.inv(np.asarray(prior_cov, float))
        d_prior = np.asarray(prior, float) - pose
        d_prior[2] = (d_prior[2] + np.pi) % (2 * np.pi) - np.pi
        info = info + p_info
        cov = _inv3(info)
        pose = pose + cov @ (p_info @ d_prior)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        ex = c * b_in[:, 0] - s * b_in[:, 1] + pose[0] - a_in[:, 0]
        ey = s * b_in[:, 0] + c * b_in[:, 1] + pose[1] - a_in[:, 1]
    else:
        cov = _inv3(info)
    rmse = float(np.sqrt(np.mean(ex * ex + ey * ey)))
    return MatchResult(pose, cov, pairs, len(pairs), rmse, True)


def _failed(pose: np.ndarray) -> MatchResult:
    return MatchResult(pose.copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)


def _max_residual(a: np.ndarray, b: np.ndarray, pose: np.ndarray) -> float:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    ex = c * b[:, 0] - s * b[:, 1] + pose[0] - a[:, 0]
    ey = s * b[:, 0] + c * b[:, 1] + pose[1] - a[:, 1]
    return float(np.sqrt((ex * ex + ey * ey).max()))


def _inv3(m: np.ndarray) -> np.ndarray:
    try:
        out = np.linalg.inv(m)
    except np.linalg.LinAlgError:
        out = np.linalg.pinv(m)
    return 0.5 * (out + out.T)


def _variances(cov, n: int, sigma_m: float) -> np.ndarray:
    """Per-point isotropic variance ``(n,)`` from ``(n, 2, 2)`` covariances or ``(n,)``."""
    if cov is None:
        return np.full(n, sigma_m**2)
    cov = np.asarray(cov, float)
    if cov.ndim == 3:
        return 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    return cov.reshape(n)


def _associate(a_xy: np.ndarray, b_xy: np.ndarray, pose: np.ndarray, gate: float) -> np.ndarray:
    """Mutually nearest pairs ``(P, 2)`` (a index, b index) within ``gate`` after moving b by
    ``pose``. Brute force: feature sets are small (tens), so a distance matrix beats a tree."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    px = c * b_xy[:, 0] - s * b_xy[:, 1] + pose[0]
    py = s * b_xy[:, 0] + c * b_xy[:, 1] + pose[1]
    d2 = (px[:, None] - a_xy[None, :, 0]) ** 2 + (py[:, None] - a_xy[None, :, 1]) ** 2
    ia = d2.argmin(1)
    ib = d2.argmin(0)
    b_idx = np.arange(len(b_xy))
    ok = (d2[b_idx, ia] <= gate * gate) & (ib[ia] == b_idx)
    return np.column_stack([ia[ok], b_idx[ok]])


def _consistent(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Mask of the largest (greedy) set of pairs whose mutual distances agree within ``tol``."""
    n = len(a)
    if n <= 1:
        return np.ones(n, bool)
    da = np.sqrt(((a[:, None] - a[None]) ** 2).sum(-1))
    db = np.sqrt(((b[:, None] - b[None]) ** 2).sum(-1))
    ok = np.abs(da - db) <= tol
    if ok.all():
        return np.ones(n, bool)
    degree = ok.sum(1)
    chosen = np.zeros(n, bool)
    for i in np.argsort(-degree, kind="stable"):
        if ok[i, chosen].all():
            chosen[i] = True
    return chosen


class LocalTreeMap:
    """Trees seen in the recent scans, world frame: the reference the current scan's features
    are matched against (steadier than the previous scan alone: a tree missed in one scan is
    still there, and averaged centres are less noisy).

    ``xy`` ``(L, 2)``, ``var`` ``(L,)`` isotropic variance of the centre (m²), ``radius``
    ``(L,)``, ``n_obs`` ``(L,)``, ``last_seen`` ``(L,)`` scan index. Trees unseen for
    ``horizon_scans`` are forgotten.
    """

    def __init__(self, *, horizon_scans: int, gate_m: float, var_floor_m2: float = 1e-4) -> None:
        self.horizon = horizon_scans
        self.gate = gate_m
        self.floor = var_floor_m2
        self.xy = np.zeros((0, 2))
        self.var = np.zeros(0)
        self.radius = np.zeros(0)
        self.n_obs = np.zeros(0, int)
        self.last_seen = np.zeros(0, int)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def update(
        self,
        pose: np.ndarray,
        xy_body: np.ndarray,
        var: np.ndarray,
        radius: np.ndarray,
        matches: np.ndarray,
        scan_index: int,
    ) -> None:
        """Add the features ``(F, 2)`` (variances ``(F,)``) seen from world ``pose`` ``(3,)``;
        ``matches`` ``(P, 2)`` pairs (map index, feature index) are fused into their trees, the
        others become new trees unless one already lies within the gate."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        world = xy_body @ np.array([[c, s], [-s, c]]) + pose[:2]
        fresh = np.ones(len(world), bool)
        if len(matches):
            im, jf = matches[:, 0], matches[:, 1]
            # inverse-variance fusion; the floor keeps the map able to follow (pose errors are
            # correlated between scans, so the map must not become over-confident)
            wm, wf = 1.0 / self.var[im], 1.0 / var[jf]
            self.xy[im] = (wm[:, None] * self.xy[im] + wf[:, None] * world[jf]) / (wm + wf)[:, None]
            self.var[im] = 1.0 / (wm + wf) + self.floor
            self.radius[im] += (radius[jf] - self.radius[im]) / (np.minimum(self.n_obs[im], 50) + 1)
            self.n_obs[im] += 1
            self.last_seen[im] = scan_index
            fresh[jf] = False
        if fresh.any() and len(self):
            idx = np.flatnonzero(fresh)
            d2 = ((world[idx, None] - self.xy[None]) ** 2).sum(-1).min(1)
            fresh[idx[d2 < self.gate**2]] = False
        if fresh.any():
            k = int(fresh.sum())
            self.xy = np.vstack([self.xy, world[fresh]])
            self.var = np.concatenate([self.var, var[fresh] + self.floor])
            self.radius = np.concatenate([self.radius, radius[fresh]])
            self.n_obs = np.concatenate([self.n_obs, np.ones(k, int)])
            self.last_seen = np.concatenate([self.last_seen, np.full(k, scan_index)])
        if len(self) and self.last_seen.min() < scan_index - self.horizon:
            keep = self.last_seen >= scan_index - self.horizon
            self.xy, self.var, self.radius = self.xy[keep], self.var[keep], self.radius[keep]
            self.n_obs, self.last_seen = self.n_obs[keep], self.last_seen[keep]
