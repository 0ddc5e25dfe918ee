"""Compiled inner loops of the maps (numba, ``cache=True``): the occupancy grid's ray casting and
the stems' robust circle refit.

:func:`cast_rays` does what the OpenCV reference in :mod:`mapreview.maps.occupancy` does with
one ``cv2.polylines`` call and one mask per scan (and NumPy's ``unique`` for the hits), in one
pass over all scans: the same 8-connected
lines (OpenCV's ``LineIterator``: drawn from the left end point, the same error term and the same
clipping to the grid as ``clipLine``), each scan counted at most once per cell and not in the
cells it hits. Without a mask per scan and the Python loop around it, the cost is the cells the
rays cross.

:func:`fit_circles` runs SciPy's ``least_squares(method="trf", loss="cauchy")`` (its
``trf_no_bounds`` loop, :func:`trf_circle`) over all stems of a map in one call, operation for
operation: NumPy's pairwise sums, the BLAS ``ddot``/``dgemv`` and LAPACK ``gesdd`` calls NumPy and
SciPy make (numba binds SciPy's), so most fits agree with SciPy's to the last bit; only NumPy's
vectorized ``log1p`` and ``pow``, which differ from the C library's in the last bit for a few
per cent of arguments, are not reproduced. Compiled at the first call (numba imported then:
:func:`mapreview.lazy.lazy_njit`).
"""

from __future__ import annotations

import numpy as np

from mapreview.lazy import lazy_njit


@lazy_njit(cache=True, error_model="numpy")
def _clip_line(w: int, h: int, x1: int, y1: int, x2: int, y2: int) -> tuple[bool, int, int, int, int]:
    """OpenCV's ``clipLine`` on a ``w × h`` image: the segment's end points moved onto the image
    border (integer arithmetic as OpenCV's, truncating toward zero), and whether any is left."""
    right = w - 1
    bottom = h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += int(float(a - y1) * (x2 - x1) / (y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += int(float(a - y2) * (x2 - x1) / (y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += int(float(a - x1) * (y2 - y1) / (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += int(float(a - x2) * (y2 - y1) / (x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@lazy_njit(cache=True, error_model="numpy")
def cast_rays(
    origin: np.ndarray,
    ends: np.ndarray,
    reaches: np.ndarray,
    hit_cells: np.ndarray,
    hit_bounds: np.ndarray,
    w: int,
    h: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``(hits, passes)``: ``(h, w)`` int32 number of scans that hit each cell and of scans whose
    rays cross it (y-up raster, ``[row, col]``).

    ``origin`` ``(K, 2)`` col, row of each scan's laser; ``ends`` ``(K, B, 2)`` col, row of the
    last free cell of each beam, used where ``reaches`` ``(K, B)``; ``hit_cells`` ``(N, 2)`` col,
    row of the returns, those of scan ``k`` at ``hit_bounds[k]:hit_bounds[k + 1]``: a scan does
    not count in a cell it hits. Each ray is the 8-connected line of ``cv2.line`` from the laser
    to its end, both included, clipped to the grid.
    """
    hits = np.zeros((h, w), np.int32)
    n_scans, n_beams = reaches.shape
    if n_scans < 32767:  # half the memory traffic
        s16 = np.zeros((h, w, 2), np.int16)
        s16[:, :, 0] = -1
        cast_into(origin, ends, reaches, hit_cells, hit_bounds, w, h, hits, s16)
        return hits, s16[:, :, 1].astype(np.int32)
    s32 = np.zeros((h, w, 2), np.int32)
    s32[:, :, 0] = -1
    cast_into(origin, ends, reaches, hit_cells, hit_bounds, w, h, hits, s32)
    return hits, np.ascontiguousarray(s32[:, :, 1])


@lazy_njit(cache=True, error_model="numpy")
def cast_into(
    origin: np.ndarray,
    ends: np.ndarray,
    reaches: np.ndarray,
    hit_cells: np.ndarray,
    hit_bounds: np.ndarray,
    w: int,
    h: int,
    hits: np.ndarray,
    state: np.ndarray,
) -> None:
    """:func:`cast_rays` into ``hits`` and ``state`` ``(h, w, 2)``: per cell the last scan that
    crossed or hit it (-1 at first) and the number of scans whose rays crossed it, side by side
    (one memory access a cell), in an integer type that holds the number of scans. The counts
    are added to, so the scans can be cast in blocks (``state[:, :, 0]`` set to -1 before each)."""
    n_scans, n_beams = reaches.shape
    for k in range(n_scans):
        for i in range(hit_bounds[k], hit_bounds[k + 1]):
            c, r = hit_cells[i, 0], hit_cells[i, 1]
            if 0 <= c < w and 0 <= r < h and state[r, c, 0] != k:
                state[r, c, 0] = k
                hits[r, c] += 1
        for b in range(n_beams):
            if not reaches[k, b]:
                continue
            x1, y1 = origin[k, 0], origin[k, 1]
            x2, y2 = ends[k, b, 0], ends[k, b, 1]
            if not (0 <= x1 < w and 0 <= x2 < w and 0 <= y1 < h and 0 <= y2 < h):
                ok, x1, y1, x2, y2 = _clip_line(w, h, x1, y1, x2, y2)
                if not ok:
                    continue
            # LineIterator(connectivity 8, left to right)
            if x2 < x1:
                x1, y1, x2, y2 = x2, y2, x1, y1
            dx = x2 - x1
            dy = y2 - y1
            sy = 1
            if dy < 0:
                dy = -dy
                sy = -1
            vert = dy > dx
            if vert:
                dx, dy = dy, dx
            err = dx - (dy + dy)
            plus = dx + dx
            minus = -(dy + dy)
            x, y = x1, y1
            if vert:  # one step in y per cell, in x where the error term says
                for _ in range(dx + 1):
                    if state[y, x, 0] != k:
                        state[y, x, 0] = k
                        state[y, x, 1] += 1
                    if err < 0:
                        err += plus
                        x += 1
                    err += minus
                    y += sy
            else:
                for _ in range(dx + 1):
                    if state[y, x, 0] != k:
                        state[y, x, 0] = k
                        state[y, x, 1] += 1
                    if err < 0:
                        err += plus
                        y += sy
                    err += minus
                    x += 1


# --- the stems' robust circle refit: SciPy's least_squares(method="trf", loss="cauchy") ------

_EPS = float(np.finfo(np.float64).eps)
_TOL = 1e-8  # least_squares' ftol, xtol and gtol


@lazy_njit(cache=True, error_model="numpy")
def _sum(a: np.ndarray) -> float:
    """``np.sum`` of a contiguous 1-D array: NumPy's pairwise summation (8 accumulators in
    blocks of up to 128, halves above), so sums agree to the last bit."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[0], a[1], a[2], a[3]
        r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
        i = 8
        while i < n - n % 8:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _sum(a[:n2]) + _sum(a[n2:])


@lazy_njit(cache=True, error_model="numpy")
def _norm(v: np.ndarray) -> float:
    """``numpy.linalg.norm`` of a vector (BLAS ``ddot``, as NumPy's)."""
    return np.sqrt(np.dot(v, v))


@lazy_njit(cache=True, error_model="numpy")
def _circle_residual(px: np.ndarray, py: np.ndarray, x: np.ndarray, f: np.ndarray, d: np.ndarray) -> None:
    """``f`` ← signed distances of the points to the circle ``x = (cx, cy, r)``, ``d`` ← the
    distances to its centre."""
    for i in range(px.shape[0]):
        d[i] = np.hypot(px[i] - x[0], py[i] - x[1])
        f[i] = d[i] - x[2]


@lazy_njit(cache=True, error_model="numpy")
def _scaled_jacobian(
    px: np.ndarray, py: np.ndarray, x: np.ndarray, d: np.ndarray, fs: float, f: np.ndarray, J: np.ndarray
) -> None:
    """``J`` ← the residuals' Jacobian at ``x`` (``d`` the distances to the centre), then
    SciPy's Cauchy ``loss_function(f)`` and ``scale_for_robust_loss_function``: ``J`` and the
    residuals ``f`` scaled in place."""
    fs2 = fs * fs
    for i in range(px.shape[0]):
        di = max(d[i], 1e-9)
        z = (f[i] / fs) ** 2
        t = 1.0 + z
        rho1 = 1.0 / t
        rho2 = (-1.0 / (t * t)) / fs2
        js = rho1 + 2.0 * rho2 * (f[i] * f[i])
        if js < _EPS:
            js = _EPS
        js = np.sqrt(js)
        f[i] *= rho1 / js
        J[i, 0] = ((x[0] - px[i]) / di) * js
        J[i, 1] = ((x[1] - py[i]) / di) * js
        J[i, 2] = -1.0 * js


@lazy_njit(cache=True, error_model="numpy")
def _cauchy_cost(f: np.ndarray, fs: float, rho0: np.ndarray, scaled: bool) -> float:
    """SciPy's Cauchy cost ``0.5 Σ ρ``: as ``loss_function(f)`` sums it when ``scaled`` (the
    first), else as ``loss_function(f, cost_only=True)``."""
    fs2 = fs * fs
    for i in range(f.shape[0]):
        rho0[i] = np.log1p((f[i] / fs) ** 2)
        if scaled:
            rho0[i] *= fs2
    if scaled:
        return 0.5 * _sum(rho0)
    return 0.5 * fs**2 * _sum(rho0)


@lazy_njit(cache=True, error_model="numpy")
def _gradient(J: np.ndarray, f: np.ndarray, g: np.ndarray) -> None:
    """``g`` ← ``Jᵀ f`` (BLAS ``dgemv``, as NumPy's)."""
    g[:] = np.dot(J.T, f)


@lazy_njit(cache=True, error_model="numpy")
def _phi(alpha: float, suf: np.ndarray, s: np.ndarray, delta: float) -> tuple[float, float]:
    """SciPy's ``phi_and_derivative`` of ``solve_lsq_trust_region``."""
    k = s.shape[0]
    q = np.empty(k)
    acc = 0.0
    for i in range(k):
        denom = s[i] ** 2 + alpha
        q[i] = suf[i] / denom
        acc += suf[i] ** 2 / denom**3.0
    p_norm = _norm(q)
    return p_norm - delta, -acc / p_norm


@lazy_njit(cache=True, error_model="numpy")
def _trust_step(
    m: int, uf: np.ndarray, s: np.ndarray, V: np.ndarray, delta: float, alpha: float, p: np.ndarray
) -> float:
    """SciPy's ``solve_lsq_trust_region`` (exact, from one SVD; ``rtol=0.01``, 10 iterations):
    ``p`` ← the step, returns the Levenberg-Marquardt parameter."""
    n, k = V.shape
    suf = s * uf
    full_rank = m >= n and s[k - 1] > _EPS * m * s[0]
    if full_rank:
        p[:] = -np.dot(V, uf / s)
        if _norm(p) <= delta:
            return 0.0
    alpha_upper = _norm(suf) / delta
    alpha_lower = 0.0
    if full_rank:
        phi, phi_prime = _phi(0.0, suf, s, delta)
        alpha_lower = -phi / phi_prime
    if not full_rank and alpha == 0:
        alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
    for _ in range(10):
        if alpha < alpha_lower or alpha > alpha_upper:
            alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
        phi, phi_prime = _phi(alpha, suf, s, delta)
        if phi < 0:
            alpha_upper = alpha
        ratio = phi / phi_prime
        alpha_lower = max(alpha_lower, alpha - ratio)
        alpha -= (phi + delta) * ratio / delta
        if np.abs(phi) < 0.01 * delta:
            break
    p[:] = -np.dot(V, suf / (s**2 + alpha))
    p *= delta / _norm(p)
    return alpha


@lazy_njit(cache=True, error_model="numpy")
def _quadratic(J: np.ndarray, g: np.ndarray, step: np.ndarray) -> float:
    """SciPy's ``evaluate_quadratic``: ``0.5 |J step|² + gᵀ step``."""
    js = np.dot(J, step)
    return 0.5 * np.dot(js, js) + np.dot(step, g)


@lazy_njit(cache=True, error_model="numpy")
def _termination(dF: float, F: float, dx_norm: float, x_norm: float, ratio: float) -> int:
    """SciPy's ``check_termination`` (0 for none)."""
    ftol = dF < _TOL * F and ratio > 0.25
    xtol = dx_norm < _TOL * (_TOL + x_norm)
    if ftol and xtol:
        return 4
    if ftol:
        return 2
    if xtol:
        return 3
    return 0


@lazy_njit(cache=True, error_model="numpy")
def trf_circle(px: np.ndarray, py: np.ndarray, x0: np.ndarray, fs: float, f: np.ndarray, J: np.ndarray) -> int:
    """SciPy's ``trf_no_bounds`` for the circle residuals with the Cauchy loss of scale ``fs``
    and ``least_squares``' defaults (tolerances 1e-8, unit ``x_scale``, exact trust-region
    solver, at most 100 evaluations a variable): the same steps, radii and stopping rules.
    ``x0`` ← the solution, ``f`` ← its residuals, ``J`` ← its Jacobian as SciPy returns it
    (scaled by the loss); returns SciPy's status (0 when the evaluations ran out)."""
    m = px.shape[0]
    x = x0.copy()
    rho0 = np.empty(m)
    d = np.empty(m)
    _circle_residual(px, py, x, f, d)
    cost = _cauchy_cost(f, fs, rho0, True)
    fw = f.copy()  # the loss-scaled residuals; f keeps the true ones
    _scaled_jacobian(px, py, x, d, fs, fw, J)
    g = np.empty(3)
    _gradient(J, fw, g)
    delta = _norm(x)
    if delta == 0:
        delta = 1.0
    nfev = 1
    alpha = 0.0
    status = 0
    x_new = np.empty(3)
    f_new = np.empty(m)
    d_new = np.empty(m)
    step = np.empty(3)
    while True:
        if np.max(np.abs(g)) < _TOL:
            status = 1
        if status != 0 or nfev == 300:
            break
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
        V = Vt.T
        uf = np.dot(U.T, fw)
        actual = -1.0
        cost_new = cost
        while actual <= 0 and nfev < 300:
            alpha = _trust_step(m, uf, s, V, delta, alpha, step)
            predicted = -_quadratic(J, g, step)
            for j in range(3):
                x_new[j] = x[j] + step[j]
            _circle_residual(px, py, x_new, f_new, d_new)
            nfev += 1
            step_norm = _norm(step)
            if not np.all(np.isfinite(f_new)):
                delta = 0.25 * step_norm
                continue
            cost_new = _cauchy_cost(f_new, fs, rho0, False)
            actual = cost - cost_new
            # update_tr_radius
            if predicted > 0:
                ratio = actual / predicted
            elif predicted == 0 and actual == 0:
                ratio = 1.0
            else:
                ratio = 0.0
            delta_new = delta
            if ratio < 0.25:
                delta_new = 0.25 * step_norm
            elif ratio > 0.75 and step_norm > 0.95 * delta:
                delta_new = 2.0 * delta
            status = _termination(actual, cost, step_norm, _norm(x), ratio)
            if status != 0:
                break
            alpha *= delta / delta_new
            delta = delta_new
        if actual > 0:
            x[:] = x_new
            f[:] = f_new
            fw[:] = f_new
            d[:] = d_new
            cost = cost_new
            _scaled_jacobian(px, py, x, d, fs, fw, J)
            _gradient(J, fw, g)
    x0[:] = x
    return status


@lazy_njit(cache=True, error_model="numpy")
def fit_circles(
    xy: np.ndarray, bounds: np.ndarray, start: np.ndarray, fs: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`trf_circle` for every circle: the points of circle ``k`` are
    ``xy[bounds[k]:bounds[k + 1]]`` ``(N, 2)``, its start ``start[k]`` ``(cx, cy, r)``.
    Returns ``(x, f, J, status)``: ``(K, 3)`` solutions, ``(N,)`` residuals, ``(N, 3)``
    loss-scaled Jacobians and ``(K,)`` SciPy statuses."""
    n_circles = start.shape[0]
    x = start.astype(np.float64).copy()
    f = np.empty(xy.shape[0])
    J = np.empty((xy.shape[0], 3))
    status = np.zeros(n_circles, np.int64)
    px = np.ascontiguousarray(xy[:, 0]).astype(np.float64)
    py = np.ascontiguousarray(xy[:, 1]).astype(np.float64)
    for k in range(n_circles):
        a, b = bounds[k], bounds[k + 1]
        status[k] = trf_circle(px[a:b], py[a:b], x[k], fs, f[a:b], J[a:b])
    return x, f, J, status


@lazy_njit(cache=True, error_model="numpy")
def circle_inliers(res: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per circle of :func:`fit_circles`, the points within 3 robust sigmas of it (the residuals'
    median absolute deviation, at least 1 mm): ``(N,)`` mask, ``(K,)`` residual variance
    ``Σ r² / max(n - 3, 1)`` and ``(K,)`` RMS residual (NaN without points) over them, as the
    NumPy expressions give them bit for bit (BLAS ``ddot``, pairwise sums, the same medians)."""
    n_circles = bounds.shape[0] - 1
    inl = np.zeros(res.shape[0], np.bool_)
    s2 = np.empty(n_circles)
    rms = np.empty(n_circles)
    for k in range(n_circles):
        r = res[bounds[k] : bounds[k + 1]]
        sigma = max(1.4826 * np.median(np.abs(r - np.median(r))), 1e-3)
        n_in = 0
        for i in range(r.shape[0]):
            if np.abs(r[i]) <= 3 * sigma:
                inl[bounds[k] + i] = True
                n_in += 1
        r_in = np.empty(n_in)
        j = 0
        for i in range(r.shape[0]):
            if inl[bounds[k] + i]:
                r_in[j] = r[i]
                j += 1
        s2[k] = np.dot(r_in, r_in) / max(n_in - 3, 1)
        rms[k] = np.sqrt(_sum(r_in * r_in) / n_in) if n_in else np.nan
    return inl, s2, rms
