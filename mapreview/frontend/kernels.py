"""Compiled inner loops of the front-end (numba, ``cache=True``).

Where a loop's work per call is small (a scan's 1000 points, a few hundred clusters) NumPy's
and Open3D's fixed cost per call is what remains of the time; these kernels do the same
arithmetic in one compiled pass. The first call of a process loads the compiled code from
numba's cache (``__pycache__``), or compiles it once when there is none. numba itself is
imported then, not with this module (:func:`mapreview.lazy.lazy_njit`). Division follows
NumPy's rules (``error_model="numpy"``: inf and NaN, no exception), as the code they replace.

:func:`icp_point_to_line` is the planar form of Open3D's ``registration_icp`` with
``TransformationEstimationPointToPlane`` (the same correspondences, normal equations, update
and convergence test; see the function), on a uniform grid instead of a KD-tree for the
nearest neighbour within the correspondence distance.
"""

from __future__ import annotations

import math

import numpy as np

from mapreview.lazy import lazy_njit

_MAX_CELLS = 1 << 20


@lazy_njit(cache=True, error_model="numpy")
def _grid(tgt: np.ndarray, cell: float) -> tuple[float, float, float, int, int, np.ndarray, np.ndarray]:
    """Target points ``(M, 2)`` binned in square cells of at least ``cell`` metres: the
    origin, the cell size, the grid shape, each cell's first index into ``order`` and
    ``order`` itself (point indices sorted by cell)."""
    m = tgt.shape[0]
    lo0, lo1, hi0, hi1 = tgt[0, 0], tgt[0, 1], tgt[0, 0], tgt[0, 1]
    for i in range(1, m):
        lo0 = min(lo0, tgt[i, 0])
        lo1 = min(lo1, tgt[i, 1])
        hi0 = max(hi0, tgt[i, 0])
        hi1 = max(hi1, tgt[i, 1])
    # a wide cloud with a short correspondence distance: larger cells (never smaller than
    # the distance, so the 3x3 neighbourhood still holds every candidate)
    while ((hi0 - lo0) / cell + 1.0) * ((hi1 - lo1) / cell + 1.0) > _MAX_CELLS:
        cell *= 2.0
    nx = int((hi0 - lo0) / cell) + 1
    ny = int((hi1 - lo1) / cell) + 1
    key = np.empty(m, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(m):
        k = int((tgt[i, 0] - lo0) / cell) * ny + int((tgt[i, 1] - lo1) / cell)
        key[i] = k
        start[k + 1] += 1
    for k in range(nx * ny):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    order = np.empty(m, np.int64)
    for i in range(m):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return lo0, lo1, cell, nx, ny, start, order


@lazy_njit(cache=True, error_model="numpy")
def _correspond(
    src: np.ndarray, tgt: np.ndarray, x: np.ndarray, lo0: float, lo1: float, cell: float, nx: int, ny: int,
    start: np.ndarray, order: np.ndarray, sx_: np.ndarray, sy_: np.ndarray, max_d: float, moved: np.ndarray,
    pair: np.ndarray,
) -> tuple[int, float]:
    """Nearest target point within ``max_d`` of every source point moved by ``x`` (written to
    ``moved``; the smallest index of equally near ones): the pairs (source, target) in
    ``pair``, their count and squared distances' sum. ``sx_``, ``sy_`` are the target
    coordinates in ``order`` (cell by cell, read contiguously); the point's own cell is searched
    first and a neighbouring cell is skipped when even its nearest edge is farther than the best
    so far."""
    c, s = math.cos(x[2]), math.sin(x[2])
    d2max = max_d * max_d
    n = 0
    err2 = 0.0
    for i in range(src.shape[0]):
        px = c * src[i, 0] - s * src[i, 1] + x[0]
        py = s * src[i, 0] + c * src[i, 1] + x[1]
        moved[i, 0] = px
        moved[i, 1] = py
        fx = (px - lo0) / cell
        fy = (py - lo1) / cell
        if not (fx > -1.0 and fy > -1.0 and fx < nx + 1.0 and fy < ny + 1.0):
            continue  # no cell within reach (and no NaN)
        gx = int(math.floor(fx))
        gy = int(math.floor(fy))
        best, bj = d2max, -1
        for step in range(10):
            if step == 0:
                ix, iy = gx, gy
            else:
                q9 = step - 1
                ix, iy = gx - 1 + q9 // 3, gy - 1 + q9 % 3
                if ix == gx and iy == gy:
                    continue
            if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
                continue
            if step > 0:
                # squared distance from the point to the cell's rectangle
                ex = lo0 + ix * cell - px if ix > gx else (px - (lo0 + (ix + 1) * cell) if ix < gx else 0.0)
                ey = lo1 + iy * cell - py if iy > gy else (py - (lo1 + (iy + 1) * cell) if iy < gy else 0.0)
                if ex * ex + ey * ey > best:
                    continue
            k = ix * ny + iy
            for q in range(start[k], start[k + 1]):
                dx = sx_[q] - px
                dy = sy_[q] - py
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best, bj = d2, order[q]
                elif d2 == best and bj >= 0 and order[q] < bj:
                    bj = order[q]
        if bj >= 0:
            pair[n, 0] = i
            pair[n, 1] = bj
            n += 1
            err2 += best
    return n, err2


@lazy_njit(cache=True, error_model="numpy")
def icp_point_to_line(
    src: np.ndarray, tgt: np.ndarray, tgt_normal: np.ndarray, x0: np.ndarray, max_d: float, max_iter: int,
    rel_fitness: float, rel_rmse: float, step_tol: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose ``(3,)`` of the source points ``(N, 2)`` in the target's frame (``x_t = R x_s +
    t``) by point-to-line ICP from ``x0``, the correspondences ``(K, 2)`` (source, target) at
    the final pose and their RMSE (point-to-point distances).

    As Open3D's ``registration_icp`` with point-to-plane estimation on points in z = 0: each
    iteration pairs every moved source point with its nearest target point within ``max_d``,
    solves the Gauss-Newton system of the residuals ``(p - q) · n_q`` in (yaw, x, y) (the
    out-of-plane rows are zero), and applies the update on the left; it stops after
    ``max_iter`` iterations, or when fitness (pairs / N) and RMSE change by less than
    ``rel_fitness`` and ``rel_rmse``, or when the update moves less than ``step_tol`` (metres
    and radians: Gauss-Newton on unchanged pairs has converged)."""
    n_src = src.shape[0]
    lo0, lo1, cell, nx, ny, start, order = _grid(tgt, max_d)
    sx_ = np.empty(order.shape[0])
    sy_ = np.empty(order.shape[0])
    for q in range(order.shape[0]):
        sx_[q], sy_[q] = tgt[order[q], 0], tgt[order[q], 1]
    moved = np.empty((n_src, 2))
    pair = np.empty((n_src, 2), np.int64)
    x = x0.copy()
    n, err2 = _correspond(src, tgt, x, lo0, lo1, cell, nx, ny, start, order, sx_, sy_, max_d, moved, pair)
    fit = n / n_src
    rmse = math.sqrt(err2 / n) if n > 0 else 0.0
    for _ in range(max_iter):
        # J = [p × n (z part), n_x, n_y] per pair, order (yaw, x, y)
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        b0 = b1 = b2 = 0.0
        for k in range(n):
            i, j = pair[k, 0], pair[k, 1]
            px, py = moved[i, 0], moved[i, 1]
            nxv, nyv = tgt_normal[j, 0], tgt_normal[j, 1]
            r = (px - tgt[j, 0]) * nxv + (py - tgt[j, 1]) * nyv
            j0 = px * nyv - py * nxv
            a00 += j0 * j0
            a01 += j0 * nxv
            a02 += j0 * nyv
            a11 += nxv * nxv
            a12 += nxv * nyv
            a22 += nyv * nyv
            b0 += j0 * r
            b1 += nxv * r
            b2 += nyv * r
        # solve A d = -b (3x3, symmetric) by cofactors
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        if not (abs(det) > 1e-300) or n == 0:
            break
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        dyaw = -(c00 * b0 + c01 * b1 + c02 * b2) / det
        dx = -(c01 * b0 + c11 * b1 + c12 * b2) / det
        dy = -(c02 * b0 + c12 * b1 + c22 * b2) / det
        cu, su = math.cos(dyaw), math.sin(dyaw)
        x = np.array([cu * x[0] - su * x[1] + dx, su * x[0] + cu * x[1] + dy, x[2] + dyaw])
        fit0, rmse0 = fit, rmse
        n, err2 = _correspond(src, tgt, x, lo0, lo1, cell, nx, ny, start, order, sx_, sy_, max_d, moved, pair)
        fit = n / n_src
        rmse = math.sqrt(err2 / n) if n > 0 else 0.0
        if abs(fit0 - fit) < rel_fitness and abs(rmse0 - rmse) < rel_rmse:
            break
        if max(abs(dx), abs(dy), abs(dyaw)) < step_tol:
            break
    x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
    return x, pair[:n].copy(), rmse


# ---- feature matching (mapreview.frontend.matching.match_features) ------------------------


@lazy_njit(cache=True, error_model="numpy")
def _rigid(
    a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray, n: int, var_a: np.ndarray, var_b: np.ndarray
) -> tuple[float, float, float, float]:
    """Weighted closed-form 2D rigid transform of the pairs ``b[ib[:n]] → a[ia[:n]]``
    (``len ≥ 2``, weights ``1 / (var_a + var_b)``) and the largest residual under it
    (``matching._rigid_c``)."""
    ws = 0.0
    for k in range(n):
        ws += 1.0 / (var_a[ia[k]] + var_b[ib[k]])
    msx = msy = mdx = mdy = 0.0
    for k in range(n):
        wn = (1.0 / (var_a[ia[k]] + var_b[ib[k]])) / ws
        msx += wn * b[ib[k], 0]
        msy += wn * b[ib[k], 1]
        mdx += wn * a[ia[k], 0]
        mdy += wn * a[ia[k], 1]
    cr = ci = 0.0
    for k in range(n):
        wn = (1.0 / (var_a[ia[k]] + var_b[ib[k]])) / ws
        ax, ay = b[ib[k], 0] - msx, b[ib[k], 1] - msy
        bx, by = a[ia[k], 0] - mdx, a[ia[k], 1] - mdy
        # conj(s) d = (s · d) + i (s × d)
        cr += wn * (ax * bx + ay * by)
        ci += wn * (ax * by - ay * bx)
    yaw = math.atan2(ci, cr)
    c, s = math.cos(yaw), math.sin(yaw)
    tx = mdx - (c * msx - s * msy)
    ty = mdy - (s * msx + c * msy)
    resid = 0.0
    for k in range(n):
        sx, sy = b[ib[k], 0], b[ib[k], 1]
        ex = c * sx - s * sy + tx - a[ia[k], 0]
        ey = s * sx + c * sy + ty - a[ia[k], 1]
        resid = max(resid, math.hypot(ex, ey))
    return tx, ty, yaw, resid


@lazy_njit(cache=True, error_model="numpy")
def _associate(a: np.ndarray, b: np.ndarray, px: float, py: float, pyaw: float, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Mutually nearest pairs within ``gate`` after moving ``b`` by the pose (``_associate_c``;
    nearest by squared distance, the first of equals as ``argmin``)."""
    na, nb = a.shape[0], b.shape[0]
    c, s = math.cos(pyaw), math.sin(pyaw)
    d = np.empty((nb, na))
    near_a = np.empty(nb, np.int64)
    for j in range(nb):
        qx = c * b[j, 0] - s * b[j, 1] + px
        qy = s * b[j, 0] + c * b[j, 1] + py
        k = 0
        for i in range(na):
            ex, ey = qx - a[i, 0], qy - a[i, 1]
            v = ex * ex + ey * ey
            d[j, i] = v
            if v < d[j, k]:
                k = i
        near_a[j] = k
    ia = np.empty(nb, np.int64)
    ib = np.empty(nb, np.int64)
    n = 0
    for j in range(nb):
        k = near_a[j]
        if math.sqrt(d[j, k]) > gate:
            continue
        # mutual: no b before j as near to a_k, none after nearer
        mutual = True
        for jj in range(nb):
            if d[jj, k] < d[j, k] or (jj < j and d[jj, k] == d[j, k]):
                mutual = False
                break
        if mutual:
            ia[n] = k
            ib[n] = j
            n += 1
    return ia[:n], ib[:n]


@lazy_njit(cache=True, error_model="numpy")
def _consistent(a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray, n: int, tol: float) -> int:
    """Keep (compacted in ``ia``, ``ib``; the new count returned) the greedy largest set of
    pairs whose mutual distances agree within ``tol`` (``_consistent_c``: pairs by decreasing
    degree, stable, each kept when it agrees with all kept so far)."""
    if n <= 1:
        return n
    ok = np.empty((n, n), np.bool_)
    deg = np.zeros(n, np.int64)
    all_ok = True
    for i in range(n):
        for j in range(n):
            da = math.hypot(a[ia[i], 0] - a[ia[j], 0], a[ia[i], 1] - a[ia[j], 1])
            db = math.hypot(b[ib[i], 0] - b[ib[j], 0], b[ib[i], 1] - b[ib[j], 1])
            v = abs(da - db) <= tol
            ok[i, j] = v
            if v:
                deg[i] += 1
            else:
                all_ok = False
    if all_ok:
        return n
    # order by decreasing degree, stable (insertion sort: tens of pairs)
    order = np.arange(n)
    for q in range(1, n):
        v = order[q]
        p = q - 1
        while p >= 0 and deg[order[p]] < deg[v]:
            order[p + 1] = order[p]
            p -= 1
        order[p + 1] = v
    keep = np.zeros(n, np.bool_)
    for q in range(n):
        i = order[q]
        good = True
        for j in range(n):
            if keep[j] and not ok[i, j]:
                good = False
                break
        if good:
            keep[i] = True
    m = 0
    for i in range(n):
        if keep[i]:
            ia[m], ib[m] = ia[i], ib[i]
            m += 1
    return m


@lazy_njit(cache=True, error_model="numpy")
def _inv3(m: np.ndarray) -> tuple[bool, np.ndarray]:
    """Inverse of a 3x3 matrix by its adjugate (``matching._inv3_list``'s arithmetic); false
    when singular."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    g, h, i = m[2, 0], m[2, 1], m[2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    out = np.zeros((3, 3))
    if det == 0.0 or not math.isfinite(det):
        return False, out
    r = 1.0 / det
    out[0, 0], out[0, 1], out[0, 2] = A * r, (c * h - b * i) * r, (b * f - c * e) * r
    out[1, 0], out[1, 1], out[1, 2] = B * r, (a * i - c * g) * r, (c * d - a * f) * r
    out[2, 0], out[2, 1], out[2, 2] = C * r, (b * g - a * h) * r, (a * e - b * d) * r
    return True, out


@lazy_njit(cache=True, error_model="numpy")
def _vec3(a: float, b: float, c: float) -> np.ndarray:
    out = np.empty(3)
    out[0], out[1], out[2] = a, b, c
    return out


@lazy_njit(cache=True, error_model="numpy")
def _match_rounds(
    a: np.ndarray, b: np.ndarray, var_a: np.ndarray, var_b: np.ndarray, pose0: np.ndarray, gate: float,
    consistency: float, need: int, iterations: int,
) -> tuple[bool, np.ndarray, np.ndarray, float, float, float]:
    """The association, solve and rejection rounds of :func:`match_trees`: whether a round
    succeeded, its pairs (a indices, b indices) and pose (the prior when none did)."""
    px, py, pyaw = pose0[0], pose0[1], pose0[2]
    have = False
    best_a = np.empty(0, np.int64)
    best_b = np.empty(0, np.int64)
    key_a = np.empty(0, np.int64)
    key_b = np.empty(0, np.int64)
    for _ in range(iterations + 1):
        ia, ib = _associate(a, b, px, py, pyaw, gate)
        n = ia.shape[0]
        if n < need:
            break
        # the association unchanged since the last round: done
        if have and n == key_a.shape[0]:
            same = True
            for k in range(n):
                if ia[k] != key_a[k] or ib[k] != key_b[k]:
                    same = False
                    break
            if same:
                break
        key_a, key_b = ia.copy(), ib.copy()
        tx, ty, tyaw, resid = _rigid(a, b, ia, ib, n, var_a, var_b)
        if resid > consistency:
            n = _consistent(a, b, ia, ib, n, consistency)
            if n < need:
                break
            tx, ty, tyaw, resid = _rigid(a, b, ia, ib, n, var_a, var_b)
        best_a, best_b = ia[:n], ib[:n]
        have = True
        px, py, pyaw = tx, ty, tyaw
    return have, best_a, best_b, px, py, pyaw


@lazy_njit(cache=True, error_model="numpy")
def _match_information(
    a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray, var_a: np.ndarray, var_b: np.ndarray, px: float,
    py: float, pyaw: float,
) -> np.ndarray:
    """The Gauss-Newton information ``(3, 3)`` of the pose ``(px, py, pyaw)`` from the pairs,
    inflated by the residual's chi² per degree of freedom when above 1."""
    n = ia.shape[0]
    c, s = math.cos(pyaw), math.sin(pyaw)
    sw = swx = swy = swr = chi2 = 0.0
    for k in range(n):
        wk = 1.0 / (var_a[ia[k]] + var_b[ib[k]])
        rbx = c * b[ib[k], 0] - s * b[ib[k], 1]
        rby = s * b[ib[k], 0] + c * b[ib[k], 1]
        ex, ey = rbx + px - a[ia[k], 0], rby + py - a[ia[k], 1]
        sw += wk
        swx += wk * rbx
        swy += wk * rby
        swr += wk * (rbx * rbx + rby * rby)
        chi2 += wk * (ex * ex + ey * ey)
    dof = max(2 * n - 3, 1)
    scale = 1.0 / max(1.0, chi2 / dof)
    info = np.empty((3, 3))
    info[0, 0], info[0, 1], info[0, 2] = sw * scale, 0.0, -swy * scale
    info[1, 0], info[1, 1], info[1, 2] = 0.0, sw * scale, swx * scale
    info[2, 0], info[2, 1], info[2, 2] = -swy * scale, swx * scale, swr * scale
    return info


@lazy_njit(cache=True, error_model="numpy")
def _fuse_prior(
    pose0: np.ndarray, p_info: np.ndarray, cov: np.ndarray, px: float, py: float, pyaw: float
) -> tuple[float, float, float]:
    """The pose after one Gauss-Newton step towards the prior ``pose0`` with its information
    ``p_info`` (``cov``: the inverse of the fused information)."""
    d0, d1 = pose0[0] - px, pose0[1] - py
    d2 = (pose0[2] - pyaw + math.pi) % (2 * math.pi) - math.pi
    g0 = p_info[0, 0] * d0 + p_info[0, 1] * d1 + p_info[0, 2] * d2
    g1 = p_info[1, 0] * d0 + p_info[1, 1] * d1 + p_info[1, 2] * d2
    g2 = p_info[2, 0] * d0 + p_info[2, 1] * d1 + p_info[2, 2] * d2
    qx = px + (cov[0, 0] * g0 + cov[0, 1] * g1 + cov[0, 2] * g2)
    qy = py + (cov[1, 0] * g0 + cov[1, 1] * g1 + cov[1, 2] * g2)
    qyaw = pyaw + (cov[2, 0] * g0 + cov[2, 1] * g1 + cov[2, 2] * g2)
    return qx, qy, qyaw


@lazy_njit(cache=True, error_model="numpy")
def match_trees(
    a: np.ndarray, b: np.ndarray, var_a: np.ndarray, var_b: np.ndarray, pose0: np.ndarray, gate: float,
    consistency: float, need: int, iterations: int, fuse: bool, p_info: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, float]:
    """The association, solve and rejection rounds of ``matching.match_features`` and its
    covariance (with the prior's information ``p_info`` fused when ``fuse``): ``status`` (0
    failed, 1 ok, 2 a singular information matrix, left to the caller), the pose, its
    covariance, the pairs ``(P, 2)`` (a, b) and the RMSE."""
    have, ia, ib, px, py, pyaw = _match_rounds(a, b, var_a, var_b, pose0, gate, consistency, need, iterations)
    if not have:
        return 0, _vec3(px, py, pyaw), np.zeros((3, 3)), np.zeros((0, 2), np.int64), np.nan
    n = ia.shape[0]
    info = _match_information(a, b, ia, ib, var_a, var_b, px, py, pyaw)
    if fuse:
        for i in range(3):
            for j in range(3):
                info[i, j] += p_info[i, j]
    pairs = np.empty((n, 2), np.int64)
    for k in range(n):  # (a column assignment costs numba seconds to compile)
        pairs[k, 0], pairs[k, 1] = ia[k], ib[k]
    ok, cov = _inv3(info)
    if not ok:
        return 2, _vec3(px, py, pyaw), cov, pairs, np.nan
    if fuse:
        px, py, pyaw = _fuse_prior(pose0, p_info, cov, px, py, pyaw)
    c, s = math.cos(pyaw), math.sin(pyaw)
    e2 = 0.0
    for k in range(n):
        ex = c * b[ib[k], 0] - s * b[ib[k], 1] + px - a[ia[k], 0]
        ey = s * b[ib[k], 0] + c * b[ib[k], 1] + py - a[ia[k], 1]
        e2 += ex * ex + ey * ey
    sym = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            sym[i, j] = 0.5 * (cov[i, j] + cov[j, i])
    return 1, _vec3(px, py, pyaw), sym, pairs, math.sqrt(e2 / n)


@lazy_njit(cache=True, error_model="numpy")
def tree_map_update(
    z: np.ndarray, var: np.ndarray, radius: np.ndarray, n_obs: np.ndarray, last: np.ndarray, n: int, pose: np.ndarray,
    xy_body: np.ndarray, fvar: np.ndarray, fradius: np.ndarray, matches: np.ndarray, scan_index: int, gate: float,
    floor: float, horizon: int,
) -> int:
    """``matching.LocalTreeMap.update`` on its storage arrays (capacity for ``n + F`` trees):
    the matched trees fused, the others added unless a tree lies within ``gate``, trees unseen
    for ``horizon`` scans dropped; returns the new count."""
    f = xy_body.shape[0]
    rot = complex(math.cos(pose[2]), math.sin(pose[2]))
    t = complex(pose[0], pose[1])
    world = np.empty(f, np.complex128)
    for j in range(f):
        world[j] = complex(xy_body[j, 0], xy_body[j, 1]) * rot + t
    fresh = np.ones(f, np.bool_)
    for q in range(matches.shape[0]):
        im, jf = matches[q, 0], matches[q, 1]
        wm, wf = 1.0 / var[im], 1.0 / fvar[jf]
        zi = z[im]
        s = wm + wf
        z[im] = complex((wm * zi.real + wf * world[jf].real) / s, (wm * zi.imag + wf * world[jf].imag) / s)
        var[im] = 1.0 / s + floor
        radius[im] += (fradius[jf] - radius[im]) / (min(n_obs[im], 50) + 1)
        n_obs[im] += 1
        last[im] = scan_index
        fresh[jf] = False
    if n > 0:
        for j in range(f):
            if fresh[j]:
                dmin = np.inf
                for i in range(n):
                    dmin = min(dmin, abs(world[j] - z[i]))
                if dmin < gate:
                    fresh[j] = False
    m = n
    for j in range(f):
        if fresh[j]:
            z[m] = world[j]
            var[m] = fvar[j] + floor
            radius[m] = fradius[j]
            n_obs[m] = 1
            last[m] = scan_index
            m += 1
    if m > 0:
        oldest = last[0]
        for i in range(1, m):
            oldest = min(oldest, last[i])
        if oldest < scan_index - horizon:
            k = 0
            for i in range(m):
                if last[i] >= scan_index - horizon:
                    z[k], var[k], radius[k], n_obs[k], last[k] = z[i], var[i], radius[i], n_obs[i], last[i]
                    k += 1
            m = k
    return m


# ---- tree extraction (mapreview.frontend.features) -----------------------------------------


@lazy_njit(cache=True, error_model="numpy")
def segment_beams(
    r2: np.ndarray, cos_a: np.ndarray, sin_a: np.ndarray, jump_base: float, jump_factor: float, angle_step: float,
    max_gap: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``features._segment`` in one pass over the beams of ``r2`` ``(N, B)`` (NaN = invalid):
    the valid beams' scan, beam, range and laser-frame x, y, the clusters' first and last
    index into them and whether a cluster's end is occluded. The jump threshold is
    ``jump_base + jump_factor * range * angle_step``."""
    n_scans, n_beams = r2.shape
    m = 0
    for k in range(n_scans):
        for b in range(n_beams):
            if math.isfinite(r2[k, b]):
                m += 1
    scan = np.empty(m, np.int64)
    beam = np.empty(m, np.int64)
    r = np.empty(m)
    x = np.empty(m)
    y = np.empty(m)
    start = np.empty(m, np.int64)
    n_cl = 0
    i = 0
    for k in range(n_scans):
        for b in range(n_beams):
            v = r2[k, b]
            if not math.isfinite(v):
                continue
            scan[i], beam[i], r[i] = k, b, v
            x[i], y[i] = v * cos_a[b], v * sin_a[b]
            new = True
            if i > 0:
                dx, dy = x[i] - x[i - 1], y[i] - y[i - 1]
                tau = jump_base + jump_factor * min(v, r[i - 1]) * angle_step
                if scan[i - 1] == k and b - beam[i - 1] <= max_gap + 1 and dx * dx + dy * dy <= tau * tau:
                    new = False
            if new:
                start[n_cl] = i
                n_cl += 1
            i += 1
    start = start[:n_cl].copy()
    end = np.empty(n_cl, np.int64)
    occluded = np.zeros(n_cl, np.bool_)
    for c in range(n_cl):
        e = start[c + 1] - 1 if c + 1 < n_cl else m - 1
        end[c] = e
        s = start[c]
        occ = beam[s] == 0 or beam[e] == n_beams - 1
        if s - 1 >= 0 and scan[s - 1] == scan[s] and beam[s] - beam[s - 1] <= max_gap + 2 and r[s - 1] < r[s]:
            occ = True
        if e + 1 < m and scan[e + 1] == scan[e] and beam[e + 1] - beam[e] <= max_gap + 2 and r[e + 1] < r[e]:
            occ = True
        occluded[c] = occ
    return scan, beam, r, x, y, start, end, occluded


@lazy_njit(cache=True, error_model="numpy")
def _gn(px: np.ndarray, py: np.ndarray, cx: float, cy: float, rad: float) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """Gauss-Newton system of ``sum (|p - c| - r)²`` (``features._gn_system`` for one
    cluster): J^T J's six entries, J^T r and the sum of squared residuals."""
    s_xx = s_yy = s_xy = s_x = s_y = 0.0
    r_x = r_y = r_1 = rr = 0.0
    for q in range(px.shape[0]):
        dx, dy = px[q] - cx, py[q] - cy
        d = max(math.sqrt(dx * dx + dy * dy), 1e-12)
        ux, uy = dx / d, dy / d
        res = d - rad
        s_xx += ux * ux
        s_yy += uy * uy
        s_xy += ux * uy
        s_x += ux
        s_y += uy
        r_x += ux * res
        r_y += uy * res
        r_1 += res
        rr += res * res
    return s_xx, s_xy, s_x, s_yy, s_y, float(px.shape[0]), -r_x, -r_y, -r_1, rr


@lazy_njit(cache=True, error_model="numpy")
def _adj_sym3(a: float, b: float, c: float, d: float, e: float, f: float) -> tuple[float, float, float, float, float, float, float]:
    """``features._inv_sym3`` for one matrix [[a, b, c], [b, d, e], [c, e, f]]: the adjugate's
    entries (A, B, C, D, E, F) and 1 / det."""
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    inv_det = 1.0 / det
    return A, B, C, D, E, F, inv_det


@lazy_njit(cache=True, error_model="numpy")
def _kasa(px: np.ndarray, py: np.ndarray, max_radius: float) -> tuple[float, float, float, bool]:
    """Kasa algebraic fit of one cluster on centred points: centre, radius and whether the
    circle is plausible (``features._kasa_fit``)."""
    n = px.shape[0]
    sx = sy = 0.0
    for q in range(n):
        sx += px[q]
        sy += py[q]
    mx, my = sx / n, sy / n
    suu = svv = suv = suz = svz = sz = 0.0
    for q in range(n):
        u, v = px[q] - mx, py[q] - my
        z = u * u + v * v
        suu += u * u
        svv += v * v
        suv += u * v
        suz += u * z
        svz += v * z
        sz += z
    det = suu * svv - suv * suv
    d_ = -(svv * suz - suv * svz) / det
    e_ = -(suu * svz - suv * suz) / det
    f_ = -sz / n
    kx, ky = mx - d_ / 2, my - e_ / 2
    krad = math.sqrt(max((d_ * d_ + e_ * e_) / 4 - f_, 0.0))
    plausible = math.isfinite(kx) and math.isfinite(ky) and krad <= 1.5 * max_radius
    return kx, ky, krad, plausible


@lazy_njit(cache=True, error_model="numpy")
def _geometric(
    px: np.ndarray, py: np.ndarray, pr: np.ndarray, kx: float, ky: float, krad: float, min_radius: float,
    max_radius: float, max_rms: float, sig2_floor: float,
) -> tuple[bool, float, float, float, float, float, float]:
    """Geometric fit of one cluster from its algebraic circle (``features._geometric_fit``):
    accepted, centre, radius and the centre's covariance entries c00, c01, c11 (no floor)."""
    n = px.shape[0]
    gx, gy, gr = kx, ky, max(krad, 1e-3)
    for _ in range(2):
        a, b, cc, d, ee, f, j0, j1, j2, _rr = _gn(px, py, gx, gy, gr)
        A, B, C, D, E, F, inv_det = _adj_sym3(a, b, cc, d, ee, f)
        m00, m01, m02 = A * inv_det, B * inv_det, C * inv_det
        m10, m11, m12 = B * inv_det, D * inv_det, E * inv_det
        m20, m21, m22 = C * inv_det, E * inv_det, F * inv_det
        st0 = -(m00 * j0 + m01 * j1 + m02 * j2)
        st1 = -(m10 * j0 + m11 * j1 + m12 * j2)
        st2 = -(m20 * j0 + m21 * j1 + m22 * j2)
        gx, gy, gr = gx + st0, gy + st1, abs(gr + st2)
    a, b, cc, d, ee, f, j0, j1, j2, rr = _gn(px, py, gx, gy, gr)
    rms_geo = math.sqrt(rr / n)
    sig2 = max(rms_geo * rms_geo * n / max(n - 3, 1), sig2_floor)
    A, B, C, D, E, F, inv_det = _adj_sym3(a, b, cc, d, ee, f)
    c00, c01, c11 = sig2 * (A * inv_det), sig2 * (B * inv_det), sig2 * (D * inv_det)
    v = c00 + c11
    sd = math.nan if v != v else math.sqrt(v if v > 0.0 else 0.0)
    spr = 0.0
    for q in range(n):
        spr += pr[q]
    ok = (math.isfinite(gr) and gr >= min_radius and gr <= max_radius and rms_geo <= max_rms
          and math.hypot(gx, gy) > spr / n and sd < 0.5 * gr)
    return ok, gx, gy, gr, c00, c01, c11


@lazy_njit(cache=True, error_model="numpy")
def _constrained(
    px: np.ndarray, py: np.ndarray, pr: np.ndarray, th0: float, th1: float, dth: float, min_radius: float,
    max_radius: float, max_rms: float, sig2_floor: float,
) -> tuple[bool, float, float, float, float, float, float]:
    """Constrained fit of one silhouette seen from bearing ``th0`` to ``th1``
    (``features._constrained_fit``): accepted, centre, radius and the centre's covariance
    entries c00, c01, c11 (no floor)."""
    n = px.shape[0]
    phi = 0.5 * (th0 + th1)
    beta = 0.5 * (abs(th1 - th0) + dth)
    rho_min = pr[0]
    for q in range(1, n):
        rho_min = min(rho_min, pr[q])
    sb = math.sin(min(beta, 1.2))
    rt = min(max(rho_min * sb / (1.0 - sb), min_radius), max_radius)
    ux, uy = math.cos(phi), math.sin(phi)
    sd_ = 0.0
    for q in range(n):
        along = px[q] * ux + py[q] * uy
        across = -px[q] * uy + py[q] * ux
        sd_ += along + math.sqrt(max(rt * rt - across * across, 0.0))
    dist = sd_ / n
    qx, qy = dist * ux, dist * uy
    s2 = 0.0
    for q in range(n):
        res_c = math.hypot(px[q] - qx, py[q] - qy) - rt
        s2 += res_c * res_c
    rms_c = math.sqrt(s2 / n)
    if not rms_c <= max_rms:
        return False, qx, qy, rt, 0.0, 0.0, 0.0
    s_al2 = (rho_min * dth / 2) ** 2 + max(rms_c * rms_c, sig2_floor) / n
    s_ac2 = (dist * dth) ** 2 / 12 + sig2_floor / n
    c00 = s_al2 * ux * ux + s_ac2 * uy * uy
    c11 = s_al2 * uy * uy + s_ac2 * ux * ux
    return True, qx, qy, rt, c00, (s_al2 - s_ac2) * ux * uy, c11


@lazy_njit(cache=True, error_model="numpy")
def fit_clusters(
    x: np.ndarray, y: np.ndarray, r: np.ndarray, beam: np.ndarray, start: np.ndarray, end: np.ndarray,
    occluded: np.ndarray, angles: np.ndarray, min_points: int, max_points: int, min_radius: float, max_radius: float,
    max_rms: float, sigma: float, dth: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``features._fit_clusters`` cluster by cluster: the validated stems' first point index
    (for their scan), centre ``(K, 2)``, radius, covariance ``(K, 2, 2)`` (with the range
    noise floor), point count and beam span."""
    n_cl = start.shape[0]
    out_first = np.empty(n_cl, np.int64)
    out_xy = np.empty((n_cl, 2))
    out_rad = np.empty(n_cl)
    out_cov = np.empty((n_cl, 2, 2))
    out_n = np.empty(n_cl, np.int32)
    out_span = np.empty((n_cl, 2), np.int32)
    sig2_floor = sigma * sigma
    floor = sig2_floor / 4
    k_out = 0
    for c in range(n_cl):
        s, e = start[c], end[c]
        n = e - s + 1
        width = math.hypot(x[e] - x[s], y[e] - y[s])
        if not (n >= min_points and n <= max_points and width <= 2.2 * max_radius):
            continue
        px, py, pr = x[s:e + 1], y[s:e + 1], r[s:e + 1]
        kx, ky, krad, plausible = _kasa(px, py, max_radius)
        ok = False
        cx = cy = rad = c00 = c01 = c11 = 0.0
        if n >= 8 and plausible:
            ok, cx, cy, rad, c00, c01, c11 = _geometric(px, py, pr, kx, ky, krad, min_radius, max_radius, max_rms,
                                                        sig2_floor)
        if not ok:
            if occluded[c]:
                continue
            ok, cx, cy, rad, c00, c01, c11 = _constrained(px, py, pr, angles[beam[s]], angles[beam[e]], dth,
                                                          min_radius, max_radius, max_rms, sig2_floor)
            if not ok:
                continue
        out_xy[k_out, 0], out_xy[k_out, 1], out_rad[k_out] = cx, cy, rad
        out_cov[k_out, 0, 0], out_cov[k_out, 0, 1] = c00 + floor, c01
        out_cov[k_out, 1, 0], out_cov[k_out, 1, 1] = c01, c11 + floor
        out_first[k_out] = s
        out_n[k_out] = n
        out_span[k_out, 0], out_span[k_out, 1] = beam[s], beam[e]
        k_out += 1
    return (out_first[:k_out].copy(), out_xy[:k_out].copy(), out_rad[:k_out].copy(), out_cov[:k_out].copy(),
            out_n[:k_out].copy(), out_span[:k_out].copy())


# ---- the velocity filter (mapreview.frontend.kalman.VelocityKF) ----------------------------
# Explicit loops over the (at most 9x9) matrices: numba compiles them in a fraction of the
# time its BLAS/LAPACK bindings take.


@lazy_njit(cache=True, error_model="numpy")
def _mul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    n, m, q = A.shape[0], A.shape[1], B.shape[1]
    out = np.zeros((n, q))
    for i in range(n):
        for k in range(m):
            a = A[i, k]
            if a != 0.0:
                for j in range(q):
                    out[i, j] += a * B[k, j]
    return out


@lazy_njit(cache=True, error_model="numpy")
def _mul_t(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B.T``."""
    n, m, q = A.shape[0], A.shape[1], B.shape[0]
    out = np.zeros((n, q))
    for i in range(n):
        for j in range(q):
            acc = 0.0
            for k in range(m):
                acc += A[i, k] * B[j, k]
            out[i, j] = acc
    return out


@lazy_njit(cache=True, error_model="numpy")
def kf_propagate(
    P: np.ndarray, dt: float, R_wb: np.ndarray, use_R: bool, E_pv: np.ndarray, eye: np.ndarray, Q3: np.ndarray,
    Q2: np.ndarray, Q1: np.ndarray,
) -> np.ndarray:
    """``VelocityKF._propagate_cov``: ``F P Fᵀ + Q(dt)`` with the bias coupling through
    ``R_wb`` when ``use_R``."""
    n = P.shape[0]
    F = eye + dt * E_pv
    if use_R:
        for i in range(3):
            for j in range(3):
                F[i, 6 + j] = (-0.5 * dt * dt) * R_wb[i, j]
                F[3 + i, 6 + j] = -dt * R_wb[i, j]
    out = _mul_t(_mul(F, P), F)
    c3, c2 = dt**3 / 3, dt**2 / 2
    for i in range(n):
        for j in range(n):
            out[i, j] += c3 * Q3[i, j] + c2 * Q2[i, j] + dt * Q1[i, j]
    return out


@lazy_njit(cache=True, error_model="numpy")
def kf_update_rows(
    x: np.ndarray, P: np.ndarray, rows: np.ndarray, y: np.ndarray, R: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, float]:
    """``VelocityKF._update_rows``: the measurement update of the (at most three) state entries
    ``rows``, Joseph form; ``ok`` (false when the innovation covariance is singular: left to
    the caller), the new state, covariance and the innovation's squared Mahalanobis norm."""
    n, m = P.shape[0], rows.shape[0]
    innov = np.empty(m)
    PHt = np.empty((n, m))
    for j in range(m):
        innov[j] = y[j] - x[rows[j]]
        for i in range(n):
            PHt[i, j] = P[i, rows[j]]
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            S[i, j] = PHt[rows[i], j] + R[i, j]
    Si = np.empty((m, m))
    if m == 1:
        Si[0, 0] = 1.0 / S[0, 0]
    elif m == 2:
        a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a * d - b * c
        if det == 0.0:
            return False, x, P, 0.0
        Si[0, 0], Si[0, 1], Si[1, 0], Si[1, 1] = d / det, -b / det, -c / det, a / det
    else:
        a, b, c = S[0, 0], S[0, 1], S[0, 2]
        d, e, f = S[1, 0], S[1, 1], S[1, 2]
        g, h, i_ = S[2, 0], S[2, 1], S[2, 2]
        A, B, C = e * i_ - f * h, f * g - d * i_, d * h - e * g
        det = a * A + b * B + c * C
        if det == 0.0:
            return False, x, P, 0.0
        Si[0, 0], Si[0, 1], Si[0, 2] = A / det, (c * h - b * i_) / det, (b * f - c * e) / det
        Si[1, 0], Si[1, 1], Si[1, 2] = B / det, (a * i_ - c * g) / det, (c * d - a * f) / det
        Si[2, 0], Si[2, 1], Si[2, 2] = C / det, (b * g - a * h) / det, (a * e - b * d) / det
    K = _mul(PHt, Si)
    x_new = x.copy()
    for i in range(n):
        for j in range(m):
            x_new[i] += K[i, j] * innov[j]
    # I - K H: H selects the rows, so K H has K's columns at those state entries
    IKH = np.zeros((n, n))
    for i in range(n):
        IKH[i, i] = 1.0
        for j in range(m):
            IKH[i, rows[j]] -= K[i, j]
    P_new = _mul_t(_mul(IKH, P), IKH) + _mul_t(_mul(K, R), K)
    d2 = 0.0
    for i in range(m):
        for j in range(m):
            d2 += innov[i] * Si[i, j] * innov[j]
    return True, x_new, P_new, d2
