"""Compiled inner loops of the front-end (numba, ``cache=True``).

Where a loop's work per call is small (a scan's 1000 points, a few hundred clusters) NumPy's
and Open3D's fixed cost per call is what remains of the time; these kernels do the same
arithmetic in one compiled pass. The first call of a process loads the compiled code from
numba's cache (``__pycache__``), or compiles it once when there is none.

:func:`icp_point_to_line` is the planar form of Open3D's ``registration_icp`` with
``TransformationEstimationPointToPlane`` (the same correspondences, normal equations, update
and convergence test; see the function), on a uniform grid instead of a KD-tree for the
nearest neighbour within the correspondence distance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_MAX_CELLS = 1 << 20


@njit(cache=True)
def _grid(tgt: np.ndarray, cell: float):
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


@njit(cache=True)
def _correspond(src, tgt, x, lo0, lo1, cell, nx, ny, start, order, max_d, moved, pair):
    """Nearest target point within ``max_d`` of every source point moved by ``x`` (written to
    ``moved``): the pairs (source, target) in ``pair``, their count and squared distances' sum."""
    c, s = math.cos(x[2]), math.sin(x[2])
    d2max = max_d * max_d
    n = 0
    err2 = 0.0
    for i in range(src.shape[0]):
        px = c * src[i, 0] - s * src[i, 1] + x[0]
        py = s * src[i, 0] + c * src[i, 1] + x[1]
        moved[i, 0] = px
        moved[i, 1] = py
        gx = int(math.floor((px - lo0) / cell))
        gy = int(math.floor((py - lo1) / cell))
        best, bj = d2max, -1
        for ix in range(max(gx - 1, 0), min(gx + 2, nx)):
            for iy in range(max(gy - 1, 0), min(gy + 2, ny)):
                k = ix * ny + iy
                for q in range(start[k], start[k + 1]):
                    j = order[q]
                    dx = tgt[j, 0] - px
                    dy = tgt[j, 1] - py
                    d2 = dx * dx + dy * dy
                    if d2 < best or (d2 == best and bj >= 0 and j < bj):
                        best, bj = d2, j
        if bj >= 0:
            pair[n, 0] = i
            pair[n, 1] = bj
            n += 1
            err2 += best
    return n, err2


@njit(cache=True)
def icp_point_to_line(src, tgt, tgt_normal, x0, max_d, max_iter, rel_fitness, rel_rmse, step_tol):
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
    moved = np.empty((n_src, 2))
    pair = np.empty((n_src, 2), np.int64)
    x = x0.copy()
    n, err2 = _correspond(src, tgt, x, lo0, lo1, cell, nx, ny, start, order, max_d, moved, pair)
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
        n, err2 = _correspond(src, tgt, x, lo0, lo1, cell, nx, ny, start, order, max_d, moved, pair)
        fit = n / n_src
        rmse = math.sqrt(err2 / n) if n > 0 else 0.0
        if abs(fit0 - fit) < rel_fitness and abs(rmse0 - rmse) < rel_rmse:
            break
        if max(abs(dx), abs(dy), abs(dyaw)) < step_tol:
            break
    x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
    return x, pair[:n].copy(), rmse
