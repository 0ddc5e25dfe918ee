"""The map's points near the trees, compiled (numba, ``cache=True``) on a grid of buckets.

The tree gates and the contour spreads ask which of a map's ~10^6 points lie within a radius of
each of a few hundred circles: :func:`points_in_balls` answers what SciPy's
``cKDTree.query_ball_point`` does (the squared distance ``dx * dx + dy * dy`` in float64
compared with ``r * r``, as SciPy computes it; indices ascending per circle), as flat arrays
instead of ~10^6 Python integers in lists. A k-nearest-neighbour search on the same buckets was
slower than SciPy's KD-tree on maps this unevenly dense, so the revisit distance keeps the tree.
"""

from __future__ import annotations

import numpy as np

from mapreview.geometry import column_bounds
from mapreview.lazy import lazy_njit

_MARGIN_M = 1e-6  # slack on the cells of a ball (the cell of a point is a rounded division)


@lazy_njit(cache=True, error_model="numpy")
def _ball_cells(
    centres: np.ndarray, radii: np.ndarray, lo_x: float, lo_y: float, cell: float, nx: int, ny: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The balls overlapping each cell (row-major ``cy * nx + cx``): ``start`` ``(nx*ny+1,)``
    and the ball indices cell by cell, ascending within a cell."""
    n_balls = centres.shape[0]
    box = np.empty((n_balls, 4), np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for b in range(n_balls):
        # a little wider than the ball: a point on the rounded edge of a cell is still found
        reach = radii[b] + _MARGIN_M
        box[b, 0] = max(int(np.floor((centres[b, 0] - reach - lo_x) / cell)), 0)
        box[b, 1] = min(int(np.floor((centres[b, 0] + reach - lo_x) / cell)), nx - 1)
        box[b, 2] = max(int(np.floor((centres[b, 1] - reach - lo_y) / cell)), 0)
        box[b, 3] = min(int(np.floor((centres[b, 1] + reach - lo_y) / cell)), ny - 1)
        for cy in range(box[b, 2], box[b, 3] + 1):
            for cx in range(box[b, 0], box[b, 1] + 1):
                start[cy * nx + cx + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    balls = np.empty(start[-1], np.int64)
    for b in range(n_balls):
        for cy in range(box[b, 2], box[b, 3] + 1):
            for cx in range(box[b, 0], box[b, 1] + 1):
                balls[fill[cy * nx + cx]] = b
                fill[cy * nx + cx] += 1
    return start, balls


@lazy_njit(cache=True, error_model="numpy")
def _balls(
    xy: np.ndarray, centres: np.ndarray, radii: np.ndarray, lo_x: float, lo_y: float, cell: float, nx: int, ny: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``indptr`` ``(L+1,)`` and ``indices``: the points with ``dx² + dy² <= r²`` of each ball,
    ascending (the points are visited in order, twice: to count, then to place them)."""
    n_balls = centres.shape[0]
    start, balls = _ball_cells(centres, radii, lo_x, lo_y, cell, nx, ny)
    indptr = np.zeros(n_balls + 1, np.int64)
    fill = np.zeros(n_balls, np.int64)
    indices = np.empty(0, np.int64)
    for placing in range(2):
        for i in range(xy.shape[0]):
            gx = np.floor((xy[i, 0] - lo_x) / cell)
            gy = np.floor((xy[i, 1] - lo_y) / cell)
            if not (0 <= gx < nx and 0 <= gy < ny):
                continue  # no ball reaches there
            c = int(gy) * nx + int(gx)
            for t in range(start[c], start[c + 1]):
                b = balls[t]
                dx = xy[i, 0] - centres[b, 0]
                dy = xy[i, 1] - centres[b, 1]
                if dx * dx + dy * dy <= radii[b] * radii[b]:
                    if placing:
                        indices[fill[b]] = i
                        fill[b] += 1
                    else:
                        indptr[b + 1] += 1
        if not placing:
            for b in range(n_balls):
                indptr[b + 1] += indptr[b]
            fill[:] = indptr[:-1]
            indices = np.empty(indptr[-1], np.int64)
    return indptr, indices


def points_in_balls(xy: np.ndarray, centres: np.ndarray, radii: np.ndarray, *, cell_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The points of ``xy`` ``(N, 2)`` within ``radii`` ``(L,)`` of ``centres`` ``(L, 2)``
    (``dx² + dy² <= r²``): ``indptr`` ``(L+1,)`` and ``indices``, ball ``b``'s ascending at
    ``indices[indptr[b]:indptr[b + 1]]`` — what ``cKDTree(xy).query_ball_point(centres,
    r=radii)`` lists (a NaN radius holds no point, an infinite one all; centres must be finite).
    ``cell_m`` the size of the cells the balls are sorted into (default the median radius;
    larger when the balls spread over more than 4 × 10^6 such cells)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    centres = np.ascontiguousarray(np.asarray(centres, np.float64).reshape(-1, 2))
    radii = np.abs(np.broadcast_to(np.asarray(radii, np.float64), (centres.shape[0],)))  # SciPy squares r
    if not np.isfinite(centres).all():
        raise ValueError("points_in_balls: the centres must be finite")
    finite = np.isfinite(radii)
    if len(xy) == 0 or not finite.any():
        counts = np.where(radii == np.inf, len(xy), 0)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return indptr, np.tile(np.arange(len(xy), dtype=np.int64), int(np.count_nonzero(counts)))
    if not finite.all():  # the finite balls searched, the others filled in
        sub_ptr, sub_idx = points_in_balls(xy, centres[finite], radii[finite], cell_m=cell_m)
        parts = [np.arange(len(xy), dtype=np.int64) if r == np.inf else np.zeros(0, np.int64) for r in radii]
        for j, b in enumerate(np.flatnonzero(finite)):
            parts[b] = sub_idx[sub_ptr[j] : sub_ptr[j + 1]]
        return np.concatenate([[0], np.cumsum([p.size for p in parts])]).astype(np.int64), np.concatenate(parts)
    radii = np.ascontiguousarray(radii)
    lo, hi = column_bounds(centres - radii[:, None])[0], column_bounds(centres + radii[:, None])[1]
    span = np.maximum(hi - lo, 0.0) + 2 * _MARGIN_M
    cell = max(float(cell_m) if cell_m is not None else float(np.median(radii)), float(np.sqrt(span[0] * span[1] / 4e6)), 1e-3)
    lo = lo - _MARGIN_M
    nx, ny = (int(v) for v in np.floor(span / cell).astype(np.int64) + 1)
    indptr, indices = _balls(xy, centres, radii, float(lo[0]), float(lo[1]), cell, nx, ny)
    return indptr, indices
