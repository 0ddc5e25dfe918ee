"""Analytic 2D ray casting for the simulated laser scanner.

All functions work in one plane (the world's x-y plane, ENU) and are vectorised over beams and
objects with NumPy; there is no Python loop per beam. A beam ``b`` leaves ``origin_xy`` in the
direction ``yaw_rad + angles_rad[b]`` (counter-clockwise from the world x axis, radians).
Ranges are metres; a beam that hits nothing within ``max_range_m`` reads ``+inf`` (REP-117).

Objects:

* circles (tree stems, poles): ``centres_xy`` ``(K, 2)``, ``radii_m`` ``(K,)``;
* line segments (walls, sides of square pillars): ``p0`` ``(M, 2)``, ``p1`` ``(M, 2)``;
* polygons (branch clusters, bushes): a list of ``(V_i, 2)`` vertex rings, closed implicitly.

:class:`Scene` holds a fixed set of objects with a SciPy KD-tree over the circles so that a scan
only looks at the circles within range.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from mapreview.geometry import wrap_angle
from mapreview.lazy import lazy_module

if TYPE_CHECKING:
    from scipy import spatial
else:
    spatial = lazy_module("scipy.spatial")

_TWO_PI = 2.0 * np.pi
_EDGE_RAD = 1e-9  # widen angular windows a hair so beams exactly on an edge are kept


def _candidate_pairs(beam_angles: np.ndarray, lo: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All ``(beam, object)`` pairs whose beam angle lies in the object's angular window
    ``[lo, lo + width]`` (world angles, rad). Sort + binary search: the work grows with the
    number of pairs, not beams x objects."""
    wrapped = wrap_angle(beam_angles)
    order = np.argsort(wrapped, kind="stable")
    sa = wrapped[order]
    lo = wrap_angle(lo - _EDGE_RAD)
    hi = lo + width + 2.0 * _EDGE_RAD
    full = width >= np.pi * 2.0 - 1e-12
    # A window crossing +pi is split in two: [lo, pi) and [-pi, hi - 2 pi].
    starts = [np.searchsorted(sa, lo, "left"), np.searchsorted(sa, np.full_like(lo, -np.pi), "left")]
    ends = [np.searchsorted(sa, np.minimum(hi, np.pi), "right"), np.searchsorted(sa, hi - _TWO_PI, "right")]
    starts[0] = np.where(full, 0, starts[0])
    ends[0] = np.where(full, sa.size, ends[0])
    ends[1] = np.where(full | (hi <= np.pi), starts[1], ends[1])
    beams, objs = [], []
    for st, en in zip(starts, ends, strict=False):
        n = np.maximum(en - st, 0)
        total = int(n.sum())
        if not total:
            continue
        obj = np.repeat(np.arange(lo.size), n)
        first = np.repeat(np.cumsum(n) - n, n)
        pos = np.repeat(st, n) + (np.arange(total) - first)
        beams.append(order[pos])
        objs.append(obj)
    if not beams:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(beams), np.concatenate(objs)


def _nearest_per_beam(
    n_beams: int, beam: np.ndarray, obj: np.ndarray, t: np.ndarray, max_range_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Reduce pair distances to the nearest per beam: ``(ranges (B,), object index (B,))``."""
    best = np.full(n_beams, np.inf)
    idx = np.full(n_beams, -1, dtype=np.int64)
    keep = np.isfinite(t) & (t <= max_range_m)
    beam, obj, t = beam[keep], obj[keep], t[keep]
    if t.size:
        # lexsort: by beam, then distance, then object index (ties resolve deterministically)
        order = np.lexsort((obj, t, beam))
        b_sorted = beam[order]
        first = np.r_[True, b_sorted[1:] != b_sorted[:-1]]
        sel = order[first]
        best[beam[sel]] = t[sel]
        idx[beam[sel]] = obj[sel]
    return best, idx


def _band_ok(
    t: np.ndarray,
    beam: np.ndarray,
    obj: np.ndarray,
    z_bands_m: np.ndarray | None,
    beam_z0_m: float,
    beam_dz_per_m: np.ndarray | None,
) -> np.ndarray:
    """Pairs whose hit height ``beam_z0_m + t * beam_dz_per_m[beam]`` lies in the object's band."""
    if z_bands_m is None:
        return np.ones(t.shape, bool)
    bands = np.asarray(z_bands_m, dtype=np.float64).reshape(-1, 2)[obj]
    slope = 0.0 if beam_dz_per_m is None else np.asarray(beam_dz_per_m, float)[beam]
    z = beam_z0_m + np.where(np.isfinite(t), t, 0.0) * slope
    return (z >= bands[:, 0]) & (z <= bands[:, 1])


def raycast_circles(
    origin_xy: np.ndarray,
    yaw_rad: float,
    angles_rad: np.ndarray,
    centres_xy: np.ndarray,
    radii_m: np.ndarray,
    max_range_m: float,
    *,
    return_index: bool = False,
    z_bands_m: np.ndarray | None = None,
    beam_z0_m: float = 0.0,
    beam_dz_per_m: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Range of each beam to the nearest circle.

    ``origin_xy`` ``(2,)`` m, ``yaw_rad`` heading of the scanner's x axis in the world,
    ``angles_rad`` ``(B,)`` beam angles in the scanner frame, ``centres_xy`` ``(K, 2)`` m,
    ``radii_m`` ``(K,)`` m. Returns ``(B,)`` float64 ranges, ``+inf`` where no circle is hit
    within ``max_range_m``; a beam starting inside a circle reads 0. With ``return_index`` also
    the ``(B,)`` index of the circle hit (-1 for none).

    The ray ``o + t d`` (unit ``d``) meets the circle ``|p - c| = r`` at
    ``t = d·f ± sqrt((d·f)² - |f|² + r²)`` with ``f = c - o``; the smaller non-negative root wins.
    Only circles within range (bounding test) and beams inside each circle's angular window
    ``atan2(f) ± asin(r/|f|)`` are evaluated.

    Height bands (for objects that do not span every height): with ``z_bands_m`` ``(K, 2)``
    ``[z_low, z_high]`` m per object, a hit at horizontal distance ``t`` counts only if the beam's
    height there, ``beam_z0_m + t * beam_dz_per_m[b]``, lies inside the band (a tilted scan plane
    passes over bushes and under branches).
    """
    o = np.asarray(origin_xy, dtype=np.float64).reshape(2)
    angles = float(yaw_rad) + np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    n_beams = angles.size
    centres = np.asarray(centres_xy, dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    beam = obj = np.zeros(0, np.int64)
    t = np.zeros(0)
    if centres.shape[0] and n_beams:
        f = centres - o
        dist = np.hypot(f[:, 0], f[:, 1])
        near = np.flatnonzero(dist - radii <= max_range_m)  # bounding test
        inside = dist[near] <= radii[near]
        half = np.where(inside, np.pi, np.arcsin(np.clip(radii[near] / np.maximum(dist[near], 1e-300), 0.0, 1.0)))
        lo = np.arctan2(f[near, 1], f[near, 0]) - half
        beam, k = _candidate_pairs(angles, lo, 2.0 * half)
        obj = near[k]
        d = np.column_stack([np.cos(angles[beam]), np.sin(angles[beam])])
        fk = f[obj]
        b = np.einsum("ij,ij->i", d, fk)
        disc = b * b - dist[obj] ** 2 + radii[obj] ** 2
        t = b - np.sqrt(np.maximum(disc, 0.0))
        t = np.where(inside[k], 0.0, t)
        ok = (disc >= 0.0) & (t >= 0.0) & _band_ok(t, beam, obj, z_bands_m, beam_z0_m, beam_dz_per_m)
        t = np.where(ok, t, np.inf)
    best, best_idx = _nearest_per_beam(n_beams, beam, obj, t, max_range_m)
    return (best, best_idx) if return_index else best


def raycast_segments(
    origin_xy: np.ndarray,
    yaw_rad: float,
    angles_rad: np.ndarray,
    p0_xy: np.ndarray,
    p1_xy: np.ndarray,
    max_range_m: float,
    *,
    return_index: bool = False,
    z_bands_m: np.ndarray | None = None,
    beam_z0_m: float = 0.0,
    beam_dz_per_m: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Range of each beam to the nearest line segment ``p0_xy[m]``–``p1_xy[m]`` (``(M, 2)`` m).

    Same conventions as :func:`raycast_circles`. Solves ``o + t d = p0 + u e`` with
    ``e = p1 - p0``: ``t = (q × e) / (d × e)``, ``u = (q × d) / (d × e)``, ``q = p0 - o``; a hit
    needs ``t ≥ 0`` and ``0 ≤ u ≤ 1``. Beams parallel to a segment do not hit it. Segments are
    vertical faces; ``z_bands_m`` ``(M, 2)`` limits their height as in :func:`raycast_circles`.
    Only segments within range and beams inside the angle each segment subtends are evaluated.
    """
    o = np.asarray(origin_xy, dtype=np.float64).reshape(2)
    angles = float(yaw_rad) + np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    n_beams = angles.size
    p0 = np.asarray(p0_xy, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(p1_xy, dtype=np.float64).reshape(-1, 2)
    beam = obj = np.zeros(0, np.int64)
    t = np.zeros(0)
    if p0.shape[0] and n_beams:
        e = p1 - p0
        q = p0 - o
        # Bounding test: distance from the origin to the segment must be within range.
        u0 = np.clip(-np.einsum("ij,ij->i", q, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0, 1)
        nearest = q + u0[:, None] * e
        near = np.flatnonzero(np.hypot(nearest[:, 0], nearest[:, 1]) <= max_range_m)
        a0 = np.arctan2(q[near, 1], q[near, 0])
        a1 = np.arctan2(q[near, 1] + e[near, 1], q[near, 0] + e[near, 0])
        span = wrap_angle(a1 - a0)
        # A segment seen from outside its line subtends less than pi; through the origin: all.
        on_line = np.abs(q[near, 0] * e[near, 1] - q[near, 1] * e[near, 0]) < 1e-12
        lo = np.where(span >= 0.0, a0, a1)
        width = np.where(on_line, _TWO_PI, np.abs(span))
        beam, k = _candidate_pairs(angles, lo, width)
        obj = near[k]
        d = np.column_stack([np.cos(angles[beam]), np.sin(angles[beam])])
        ek, qk = e[obj], q[obj]
        denom = d[:, 0] * ek[:, 1] - d[:, 1] * ek[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qk[:, 0] * ek[:, 1] - qk[:, 1] * ek[:, 0]) / denom
            u = (qk[:, 0] * d[:, 1] - qk[:, 1] * d[:, 0]) / denom
        ok = (np.abs(denom) > 1e-12) & (t >= 0.0) & (u >= -1e-12) & (u <= 1.0 + 1e-12)
        ok &= _band_ok(t, beam, obj, z_bands_m, beam_z0_m, beam_dz_per_m)
        t = np.where(ok, t, np.inf)
    best, best_idx = _nearest_per_beam(n_beams, beam, obj, t, max_range_m)
    return (best, best_idx) if return_index else best


def polygons_to_segments(polygons: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges of closed vertex rings: ``(p0 (M, 2), p1 (M, 2), polygon_index (M,))``."""
    p0s, p1s, owners = [], [], []
    for i, ring in enumerate(polygons):
        ring = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
        if ring.shape[0] < 2:
            continue
        p0s.append(ring)
        p1s.append(np.roll(ring, -1, axis=0))
        owners.append(np.full(ring.shape[0], i, dtype=np.int64))
    if not p0s:
        empty = np.zeros((0, 2))
        return empty, empty.copy(), np.zeros(0, dtype=np.int64)
    return np.concatenate(p0s), np.concatenate(p1s), np.concatenate(owners)


def raycast_polygons(
    origin_xy: np.ndarray,
    yaw_rad: float,
    angles_rad: np.ndarray,
    polygons: Sequence[np.ndarray],
    max_range_m: float,
    *,
    return_index: bool = False,
    z_bands_m: np.ndarray | None = None,
    beam_z0_m: float = 0.0,
    beam_dz_per_m: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Range of each beam to the nearest polygon edge; ``polygons`` is a list of ``(V_i, 2)``
    vertex rings in metres (vertical prisms, optionally limited to ``z_bands_m`` ``(P, 2)``).
    Same conventions as :func:`raycast_circles`; the index returned is the polygon's."""
    p0, p1, owner = polygons_to_segments(polygons)
    bands = None if z_bands_m is None else np.asarray(z_bands_m, float).reshape(-1, 2)[owner]
    ranges, seg = raycast_segments(
        origin_xy, yaw_rad, angles_rad, p0, p1, max_range_m, return_index=True,
        z_bands_m=bands, beam_z0_m=beam_z0_m, beam_dz_per_m=beam_dz_per_m,
    )
    if not return_index:
        return ranges
    return ranges, np.where(seg >= 0, owner[np.maximum(seg, 0)], -1) if owner.size else seg


class Scene:
    """A fixed 2D world of circles, segments and polygons (vertical prisms), cast together.

    ``cast`` returns the nearest hit over all objects and a label per beam: circle ``i`` as
    ``i``, segment ``m`` as ``n_circles + m``, polygon ``p`` as ``n_circles + n_segments + p``,
    extra (moving) circle ``j`` after those; -1 for no hit. Each kind may carry height bands
    ``(n, 2)`` (``None``: every height). A KD-tree over the circle centres limits each scan to
    the circles within range.
    """

    def __init__(
        self,
        centres_xy: np.ndarray | None = None,
        radii_m: np.ndarray | None = None,
        segments: tuple[np.ndarray, np.ndarray] | None = None,
        polygons: Sequence[np.ndarray] = (),
        *,
        circle_bands_m: np.ndarray | None = None,
        segment_bands_m: np.ndarray | None = None,
        polygon_bands_m: np.ndarray | None = None,
    ) -> None:
        self.centres_xy = np.zeros((0, 2)) if centres_xy is None else np.asarray(centres_xy, float).reshape(-1, 2)
        self.radii_m = np.zeros(0) if radii_m is None else np.asarray(radii_m, float).reshape(-1)
        if segments is None:
            self.seg_p0, self.seg_p1 = np.zeros((0, 2)), np.zeros((0, 2))
        else:
            self.seg_p0 = np.asarray(segments[0], float).reshape(-1, 2)
            self.seg_p1 = np.asarray(segments[1], float).reshape(-1, 2)
        self.polygons = [np.asarray(p, float).reshape(-1, 2) for p in polygons]
        self.circle_bands_m = circle_bands_m
        self.segment_bands_m = segment_bands_m
        self.polygon_bands_m = polygon_bands_m
        self._poly_p0, self._poly_p1, self._poly_owner = polygons_to_segments(self.polygons)
        self._poly_seg_bands = (
            None if polygon_bands_m is None else np.asarray(polygon_bands_m, float).reshape(-1, 2)[self._poly_owner]
        )
        self._tree = spatial.cKDTree(self.centres_xy) if len(self.centres_xy) else None
        self._max_radius = float(self.radii_m.max()) if self.radii_m.size else 0.0

    @property
    def n_circles(self) -> int:
        return int(self.centres_xy.shape[0])

    @property
    def n_segments(self) -> int:
        return int(self.seg_p0.shape[0])

    @property
    def n_fixed(self) -> int:
        """Number of fixed objects; labels at or above this are extra (moving) circles."""
        return self.n_circles + self.n_segments + len(self.polygons)

    def cast(
        self,
        origin_xy: np.ndarray,
        yaw_rad: float,
        angles_rad: np.ndarray,
        max_range_m: float,
        *,
        beam_z0_m: float = 0.0,
        beam_dz_per_m: np.ndarray | None = None,
        extra_circles: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(ranges (B,) m, label (B,))`` for one scan; ``extra_circles`` are moving objects
        ``(centres (J, 2), radii (J,))`` spanning every height."""
        o = np.asarray(origin_xy, float).reshape(2)
        n_beams = np.asarray(angles_rad).shape[0]
        best = np.full(n_beams, np.inf)
        label = np.full(n_beams, -1, dtype=np.int64)

        def merge(r: np.ndarray, i: np.ndarray, offset: int) -> None:
            better = r < best
            best[better] = r[better]
            label[better] = i[better] + offset

        if self._tree is not None:
            near = np.asarray(self._tree.query_ball_point(o, max_range_m + self._max_radius), dtype=np.int64)
            near.sort()  # deterministic order: ties resolve the same way every run
            if near.size:
                bands = None if self.circle_bands_m is None else np.asarray(self.circle_bands_m)[near]
                r, i = raycast_circles(
                    o, yaw_rad, angles_rad, self.centres_xy[near], self.radii_m[near], max_range_m,
                    return_index=True, z_bands_m=bands, beam_z0_m=beam_z0_m, beam_dz_per_m=beam_dz_per_m,
                )
                merge(r, np.where(i >= 0, near[np.maximum(i, 0)], -1), 0)
        if self.n_segments:
            r, i = raycast_segments(
                o, yaw_rad, angles_rad, self.seg_p0, self.seg_p1, max_range_m,
                return_index=True, z_bands_m=self.segment_bands_m, beam_z0_m=beam_z0_m, beam_dz_per_m=beam_dz_per_m,
            )
            merge(r, i, self.n_circles)
        if self._poly_p0.shape[0]:
            r, i = raycast_segments(
                o, yaw_rad, angles_rad, self._poly_p0, self._poly_p1, max_range_m,
                return_index=True, z_bands_m=self._poly_seg_bands, beam_z0_m=beam_z0_m, beam_dz_per_m=beam_dz_per_m,
            )
            merge(r, np.where(i >= 0, self._poly_owner[np.maximum(i, 0)], -1), self.n_circles + self.n_segments)
        if extra_circles is not None and len(extra_circles[0]):
            r, i = raycast_circles(o, yaw_rad, angles_rad, extra_circles[0], extra_circles[1], max_range_m, return_index=True)
            merge(r, i, self.n_fixed)
        return best, label
