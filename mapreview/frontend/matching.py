"""Feature-based scan matching: association of tree centres and the closed-form rigid transform.

The closed form follows Lu & Milios (paper ref. [14]): with paired points the least-squares
rotation and translation have an exact solution; we use its weighted SVD-free 2D form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapreview.frontend import kernels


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

    The rounds run compiled (:func:`mapreview.frontend.kernels.match_trees`, the arithmetic of
    :func:`match_features_reference`, which stays as the reference and the fallback for a
    singular information matrix).
    """
    a, b = _points(a_xy), _points(b_xy)
    pose0 = np.zeros(3) if prior is None else np.asarray(prior, dtype=float).reshape(3)
    need = max(min_inliers, 2)
    if len(a) < need or len(b) < need:
        return _failed(pose0)
    var_a = np.ascontiguousarray(_variances(a_cov, len(a), sigma_m), dtype=float)
    var_b = np.ascontiguousarray(_variances(b_cov, len(b), 0.0 if a_cov is not None else sigma_m), dtype=float)
    fuse = prior_cov is not None and prior is not None
    p_info = _ZERO3 if prior_cov is None or prior is None else _prior_information(prior_cov)
    status, pose, cov, pairs, rmse = kernels.match_trees(
        a, b, var_a, var_b, pose0, float(gate_m), float(consistency_m), need, int(iterations), fuse, p_info
    )
    if status == 0:
        return _failed(pose)
    if status == 2:
        return match_features_reference(
            a_xy, b_xy, prior=prior, prior_cov=prior_cov, a_cov=a_cov, b_cov=b_cov, gate_m=gate_m,
            consistency_m=consistency_m, min_inliers=min_inliers, sigma_m=sigma_m, iterations=iterations,
        )
    return MatchResult(pose, cov, pairs, len(pairs), float(rmse), True)


_ZERO3 = np.zeros((3, 3))
_P_INFO: dict[bytes, np.ndarray] = {}


def _points(xy: np.ndarray) -> np.ndarray:
    """``(N, 2)`` C-contiguous float64 (no copy when it already is)."""
    if isinstance(xy, np.ndarray) and xy.dtype == np.float64 and xy.ndim == 2 and xy.flags.c_contiguous:
        return xy
    return np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)


def _prior_information(prior_cov: np.ndarray) -> np.ndarray:
    """The inverse of a prior covariance ``(3, 3)`` (the front-end passes the same one for every
    scan: kept by value)."""
    c = np.asarray(prior_cov, float)
    key = c.tobytes()
    out = _P_INFO.get(key)
    if out is None:
        if len(_P_INFO) > 64:
            _P_INFO.clear()
        out = _P_INFO[key] = np.array(_inv3_list(c.tolist()))
    return out


def match_features_reference(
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
    """:func:`match_features` in NumPy (the reference of the compiled rounds)."""
    # Points as complex numbers x + iy: a rotation is one multiplication, a distance one abs,
    # so a scan costs a few dozen array operations on these small sets.
    az = _as_complex(a_xy)
    bz = _as_complex(b_xy)
    pose = (0.0, 0.0, 0.0) if prior is None else tuple(np.asarray(prior, float).tolist())
    need = max(min_inliers, 2)
    if len(az) < need or len(bz) < need:
        return _failed(np.array(pose))
    var_a = _variances(a_cov, len(az), sigma_m)
    var_b = _variances(b_cov, len(bz), 0.0 if a_cov is not None else sigma_m)
    pairs = pairs_key = None
    for _ in range(iterations + 1):
        ia, ib = _associate_c(az, bz, pose, gate_m)
        if len(ia) < need:
            break
        key = ia.tobytes() + ib.tobytes()  # the pairs, to see whether re-association changed them
        if pairs is not None and key == pairs_key:
            break
        pairs_key = key
        w = 1.0 / (var_a[ia] + var_b[ib])
        pa, pb = az[ia], bz[ib]
        trial, resid = _rigid_c(pb, pa, w)
        if resid > consistency_m:
            # some pair disagrees with the others: keep the largest mutually consistent set
            keep = _consistent_c(pa, pb, consistency_m)
            ia, ib = ia[keep], ib[keep]
            if len(ia) < need:
                break
            w = 1.0 / (var_a[ia] + var_b[ib])
            trial, _ = _rigid_c(bz[ib], az[ia], w)
        pairs, pose = (ia, ib), trial
    if pairs is None:
        return _failed(np.array(pose))
    ia, ib = pairs
    w = 1.0 / (var_a[ia] + var_b[ib])
    a_in, b_in = az[ia], bz[ib]
    rb = b_in * complex(math.cos(pose[2]), math.sin(pose[2]))
    err = rb + complex(pose[0], pose[1]) - a_in
    rbx, rby = rb.real, rb.imag
    # information of (x, y, yaw): J_i = [[1, 0, -rby], [0, 1, rbx]] weighted by w_i
    sw, swx, swy = float(w.sum()), float(w @ rbx), float(w @ rby)
    swr = float(w @ (rbx * rbx + rby * rby))
    chi2 = float(w @ (err.real**2 + err.imag**2))
    dof = max(2 * len(ia) - 3, 1)
    scale = 1.0 / max(1.0, chi2 / dof)
    info = [[sw * scale, 0.0, -swy * scale], [0.0, sw * scale, swx * scale], [-swy * scale, swx * scale, swr * scale]]
    if prior_cov is not None and prior is not None:
        # Information-weighted fusion of the match with the prior (one Gauss-Newton step of
        # the joint problem; it is nearly linear at this scale).
        p_info = _inv3_list(np.asarray(prior_cov, float).tolist())
        pr = np.asarray(prior, float).tolist()
        d_prior = [pr[0] - pose[0], pr[1] - pose[1], (pr[2] - pose[2] + math.pi) % (2 * math.pi) - math.pi]
        info = [[info[i][j] + p_info[i][j] for j in range(3)] for i in range(3)]
        cov_l = _inv3_list(info)
        g = [sum(p_info[i][j] * d_prior[j] for j in range(3)) for i in range(3)]
        pose = tuple(pose[i] + sum(cov_l[i][j] * g[j] for j in range(3)) for i in range(3))
        err = b_in * complex(math.cos(pose[2]), math.sin(pose[2])) + complex(pose[0], pose[1]) - a_in
    else:
        cov_l = _inv3_list(info)
    cov = np.array(cov_l)
    cov = 0.5 * (cov + cov.T)
    rmse = math.sqrt(np.vdot(err, err).real / len(err))
    return MatchResult(np.array(pose), cov, np.column_stack([ia, ib]), len(ia), rmse, True)


def _as_complex(xy: np.ndarray) -> np.ndarray:
    """``(N, 2)`` points → ``(N,)`` complex ``x + iy`` (a view when the array allows it)."""
    xy = np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)
    return xy.view(np.complex128).reshape(-1)


def _rigid_c(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[tuple[float, float, float], float]:
    """:func:`rigid_transform_2d` on complex points (``len ≥ 2``), and the largest residual
    of the pairs under the solution."""
    wn = w / w.sum()
    # weighted means on the (n, 2) real views (a real @ complex product would cast wn)
    msx, msy = (wn @ src.view(float).reshape(-1, 2)).tolist()
    mdx, mdy = (wn @ dst.view(float).reshape(-1, 2)).tolist()
    ms, md = complex(msx, msy), complex(mdx, mdy)
    # sum w conj(a) b = sum w (a · b) + i sum w (a × b)
    cd = complex(wn @ (np.conj(src - ms) * (dst - md)))
    yaw = math.atan2(cd.imag, cd.real)
    rot = complex(math.cos(yaw), math.sin(yaw))
    t = md - rot * ms
    resid = float(np.abs(src * rot + t - dst).max())
    return (t.real, t.imag, yaw), resid


def _associate_c(az: np.ndarray, bz: np.ndarray, pose: tuple[float, float, float], gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Mutually nearest pairs (a indices, b indices) within ``gate`` after moving b by ``pose``.
    Brute force: feature sets are small (tens), so a distance matrix beats a tree."""
    pz = bz * complex(math.cos(pose[2]), math.sin(pose[2])) + complex(pose[0], pose[1])
    d = np.abs(pz[:, None] - az)
    ia = d.argmin(1)
    b_idx = np.arange(len(bz))
    ok = (d.min(1) <= gate) & (d.argmin(0)[ia] == b_idx)
    return ia[ok], b_idx[ok]


def _consistent_c(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Mask of the largest (greedy) set of pairs whose mutual distances agree within ``tol``
    (complex points ``(n,)``)."""
    n = len(a)
    if n <= 1:
        return np.ones(n, bool)
    ok = np.abs(np.abs(a[:, None] - a[None]) - np.abs(b[:, None] - b[None])) <= tol
    return _greedy_consistent(ok)


def _inv3_list(m: list[Any]) -> list[Any]:
    """Inverse of a 3x3 matrix given as nested lists (adjugate; pseudo-inverse when singular)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if det == 0.0 or not math.isfinite(det):
        return np.linalg.pinv(np.array(m, float)).tolist()
    r = 1.0 / det
    return [
        [A * r, (c * h - b * i) * r, (b * f - c * e) * r],
        [B * r, (a * i - c * g) * r, (c * d - a * f) * r],
        [C * r, (b * g - a * h) * r, (a * e - b * d) * r],
    ]


def _failed(pose: np.ndarray) -> MatchResult:
    return MatchResult(pose.copy(), np.diag([1e6, 1e6, 1e3]), np.zeros((0, 2), int), 0, np.nan, False)


def _variances(cov: np.ndarray | None, n: int, sigma_m: float) -> np.ndarray:
    """Per-point isotropic variance ``(n,)`` from ``(n, 2, 2)`` covariances or ``(n,)``."""
    if cov is None:
        return np.full(n, sigma_m**2)
    cov = np.asarray(cov, float)
    if cov.ndim == 3:
        return 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    return cov.reshape(n)


def _greedy_consistent(ok: np.ndarray) -> np.ndarray:
    """Greedy maximum consistent set from the pairwise agreement matrix ``ok`` ``(n, n)``:
    pairs in order of decreasing degree, each kept when it agrees with all kept so far. The
    sets are Python integers used as bitsets (the loop runs over pairs, tens of them)."""
    n = len(ok)
    if ok.all():
        return np.ones(n, bool)
    order = np.argsort(-ok.sum(1), kind="stable").tolist()
    # bit j of bad[i]: pair i disagrees with pair j
    packed = np.packbits(~ok, axis=1, bitorder="little")
    raw, wb = packed.tobytes(), packed.shape[1]
    bad = [int.from_bytes(raw[i * wb : (i + 1) * wb], "little") for i in range(n)]
    chosen = 0
    for i in order:
        if not bad[i] & chosen:
            chosen |= 1 << i
    return np.array([(chosen >> i) & 1 for i in range(n)], dtype=bool)


class LocalTreeMap:
    """Trees seen in the recent scans, world frame: the reference the current scan's features
    are matched against (steadier than the previous scan alone: a tree missed in one scan is
    still there, and averaged centres are less noisy).

    ``xy`` ``(L, 2)``, ``var`` ``(L,)`` isotropic variance of the centre (m²), ``radius``
    ``(L,)``, ``n_obs`` ``(L,)``, ``last_seen`` ``(L,)`` scan index. Trees unseen for
    ``horizon_scans`` are forgotten.

    Storage: arrays with spare capacity (the map changes by a few trees per scan, so it is
    updated in place instead of re-allocated), centres as complex numbers ``x + iy``; the
    attributes above are views of the ``L`` trees in use.
    """

    _z: np.ndarray
    _var: np.ndarray
    _radius: np.ndarray
    _n_obs: np.ndarray
    _last: np.ndarray

    def __init__(self, *, horizon_scans: int, gate_m: float, var_floor_m2: float = 1e-4) -> None:
        self.horizon = horizon_scans
        self.gate = gate_m
        self.floor = var_floor_m2
        self._n = 0
        self._alloc(64)

    def _alloc(self, cap: int) -> None:
        n = self._n
        old = None if n == 0 else (self._z[:n], self._var[:n], self._radius[:n], self._n_obs[:n], self._last[:n])
        self._z = np.zeros(cap, complex)
        self._var = np.zeros(cap)
        self._radius = np.zeros(cap)
        self._n_obs = np.zeros(cap, int)
        self._last = np.zeros(cap, int)
        if old is not None:
            self._z[:n], self._var[:n], self._radius[:n], self._n_obs[:n], self._last[:n] = old

    def __len__(self) -> int:
        return self._n

    @property
    def z(self) -> np.ndarray:
        """Centres ``(L,)`` as complex ``x + iy`` (world, m)."""
        return self._z[: self._n]

    @property
    def xy(self) -> np.ndarray:
        return self._z[: self._n].view(float).reshape(-1, 2)

    @property
    def var(self) -> np.ndarray:
        return self._var[: self._n]

    @property
    def radius(self) -> np.ndarray:
        return self._radius[: self._n]

    @property
    def n_obs(self) -> np.ndarray:
        return self._n_obs[: self._n]

    @property
    def last_seen(self) -> np.ndarray:
        return self._last[: self._n]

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
        others become new trees unless one already lies within the gate (compiled:
        :func:`mapreview.frontend.kernels.tree_map_update`)."""
        f = len(xy_body)
        if self._n + f > len(self._z):
            self._alloc(2 * (self._n + f))
        self._n = int(kernels.tree_map_update(
            self._z, self._var, self._radius, self._n_obs, self._last, self._n, np.asarray(pose, float),
            np.ascontiguousarray(xy_body, dtype=float).reshape(-1, 2), np.ascontiguousarray(var, dtype=float),
            np.ascontiguousarray(radius, dtype=float), np.ascontiguousarray(matches, dtype=np.int64).reshape(-1, 2),
            int(scan_index), float(self.gate), float(self.floor), int(self.horizon),
        ))

    def update_reference(
        self,
        pose: np.ndarray,
        xy_body: np.ndarray,
        var: np.ndarray,
        radius: np.ndarray,
        matches: np.ndarray,
        scan_index: int,
    ) -> None:
        """:meth:`update` in NumPy (the reference of the compiled one)."""
        n = self._n
        yaw = float(pose[2])
        world = _as_complex(xy_body) * complex(math.cos(yaw), math.sin(yaw)) + complex(float(pose[0]), float(pose[1]))
        fresh = np.ones(len(world), bool)
        if len(matches):
            im, jf = matches[:, 0], matches[:, 1]
            # inverse-variance fusion; the floor keeps the map able to follow (pose errors are
            # correlated between scans, so the map must not become over-confident)
            wm, wf = 1.0 / self._var[im], 1.0 / var[jf]
            self._z[im] = (wm * self._z[im] + wf * world[jf]) / (wm + wf)
            self._var[im] = 1.0 / (wm + wf) + self.floor
            self._radius[im] += (radius[jf] - self._radius[im]) / (np.minimum(self._n_obs[im], 50) + 1)
            self._n_obs[im] += 1
            self._last[im] = scan_index
            fresh[jf] = False
        if n and fresh.any():
            idx = np.flatnonzero(fresh)
            d = np.abs(world[idx, None] - self._z[None, :n]).min(1)
            fresh[idx[d < self.gate]] = False
        k = int(np.count_nonzero(fresh))
        if k:
            if n + k > len(self._z):
                self._alloc(2 * (n + k))
            self._z[n : n + k] = world[fresh]
            self._var[n : n + k] = var[fresh] + self.floor
            self._radius[n : n + k] = radius[fresh]
            self._n_obs[n : n + k] = 1
            self._last[n : n + k] = scan_index
            n = self._n = n + k
        if n and self._last[:n].min() < scan_index - self.horizon:
            keep = np.flatnonzero(self._last[:n] >= scan_index - self.horizon)
            m = len(keep)
            for arr in (self._z, self._var, self._radius, self._n_obs, self._last):
                arr[:m] = arr[keep]
            self._n = m
