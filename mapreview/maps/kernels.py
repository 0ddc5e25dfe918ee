"""Compiled inner loop of the occupancy grid (numba, ``cache=True``).

:func:`cast_rays` does what the OpenCV reference in :mod:`mapreview.maps.occupancy` does with
one ``cv2.polylines`` call and one mask per scan (and NumPy's ``unique`` for the hits), in one
pass over all scans: the same 8-connected
lines (OpenCV's ``LineIterator``: drawn from the left end point, the same error term and the same
clipping to the grid as ``clipLine``), each scan counted at most once per cell and not in the
cells it hits. Without a mask per scan and the Python loop around it, the cost is the cells the
rays cross. Compiled at the first call (numba imported then: :func:`mapreview.lazy.lazy_njit`).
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
        p16 = np.zeros((h, w), np.int16)
        cast_into(origin, ends, reaches, hit_cells, hit_bounds, w, h, hits, p16, np.full((h, w), -1, np.int16))
        return hits, p16.astype(np.int32)
    passes = np.zeros((h, w), np.int32)
    cast_into(origin, ends, reaches, hit_cells, hit_bounds, w, h, hits, passes, np.full((h, w), -1, np.int32))
    return hits, passes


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
    passes: np.ndarray,
    seen: np.ndarray,
) -> None:
    """:func:`cast_rays` into ``hits``, ``passes`` and ``seen`` (the last scan that crossed or
    hit each cell, -1 at first), whose integer type holds the number of scans: the counts are
    added to, so the scans can be cast in blocks (``seen`` filled with -1 before each block)."""
    n_scans, n_beams = reaches.shape
    for k in range(n_scans):
        for i in range(hit_bounds[k], hit_bounds[k + 1]):
            c, r = hit_cells[i, 0], hit_cells[i, 1]
            if 0 <= c < w and 0 <= r < h and seen[r, c] != k:
                seen[r, c] = k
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
                    if seen[y, x] != k:
                        seen[y, x] = k
                        passes[y, x] += 1
                    if err < 0:
                        err += plus
                        x += 1
                    err += minus
                    y += sy
            else:
                for _ in range(dx + 1):
                    if seen[y, x] != k:
                        seen[y, x] = k
                        passes[y, x] += 1
                    if err < 0:
                        err += plus
                        y += sy
                    err += minus
                    x += 1
