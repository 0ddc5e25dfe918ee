"""Tree stems as features of a planar laser scan (paper §IV-B, "feature extraction").

Three steps, as in the paper, each vectorised over all beams (and over many scans at once):

1. **Preprocessing**: invalid ranges (NaN, ±inf, outside the sensor's and the configured
   limits) are dropped, isolated spikes (a beam far from both neighbours that agree with each
   other) are removed, and beams that reach their predicted ground hit are masked.
2. **Segmentation** by the jump distance between consecutive valid beams; the threshold grows
   with range (``jump_base_m + jump_beam_factor * range * angle_increment``) because the spacing
   of neighbouring beams on one surface grows with range.
3. **Extraction**: clusters are validated as stems by number of points, width (chord), the
   circularity of a circle fit and occlusion at their ends; the centre and radius come from a
   geometric circle fit when the arc supports it, otherwise from a constrained fit that uses
   what the sensor sees of a stem: the silhouette's angular extent gives the radius and the
   bearing, and the near-side points give the distance of the centre behind them.

All positions here are in the LASER frame (x forward, y left, metres); the driver converts to
the body frame with ``T_body_laser``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, TypedDict

import numpy as np

from mapreview.config import FrontendConfig
from mapreview.frontend import kernels
from mapreview.types import LaserGeometry, TreeFeatures

_EMPTY_I = np.zeros(0, dtype=np.int64)


class _Fit(TypedDict):
    """The trees of many scans, concatenated in scan order: ``scan`` ``(T,)`` the scan of each,
    ``xy`` ``(T, 2)``, ``radius`` ``(T,)``, ``cov`` ``(T, 2, 2)``, ``n_points`` ``(T,)``,
    ``span`` ``(T, 2)`` first and last beam."""

    scan: np.ndarray
    xy: np.ndarray
    radius: np.ndarray
    cov: np.ndarray
    n_points: np.ndarray
    span: np.ndarray


class _Segments(TypedDict):
    """The valid beams of many scans, flattened (``scan``, ``beam``, range ``r``, laser-frame
    ``x``, ``y``), and their clusters: ``start``, ``end`` indices into them, ``occluded``."""

    scan: np.ndarray
    beam: np.ndarray
    r: np.ndarray
    x: np.ndarray
    y: np.ndarray
    start: np.ndarray
    end: np.ndarray
    occluded: np.ndarray


def preprocess(
    ranges_m: np.ndarray,
    geometry: LaserGeometry,
    config: FrontendConfig,
    *,
    ground_range_m: np.ndarray | None = None,
) -> np.ndarray:
    """Ranges ``(N, B)`` (or ``(B,)``) → the same shape, float64, NaN where a beam is unusable.

    ``ground_range_m`` ``(N, B)`` or ``(B,)``: range at which each beam would hit the ground
    (``+inf`` when it points above the horizon); beams at or beyond that range less
    ``config.ground_margin_m`` are ground strikes and masked.
    """
    r = np.array(ranges_m, dtype=np.float64, copy=True)
    lo = max(geometry.range_min_m, config.min_range_m)
    hi = min(geometry.range_max_m if geometry.range_max_m > 0 else np.inf, config.max_range_m)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(r) | (r < lo) | (r > hi)
        if ground_range_m is not None:
            bad |= r >= np.asarray(ground_range_m, float) - config.ground_margin_m
    r[bad] = np.nan
    # Isolated outliers: far from both neighbours while the neighbours agree (a spike on a
    # surface). Comparisons with NaN are false, so edges and gaps are left alone.
    # The first and last beam have one neighbour only and are never spikes.
    if r.shape[-1] < 3:
        return r
    tau = _jump_threshold(r[..., 1:-1], geometry, config)
    d = np.abs(np.diff(r, axis=-1))  # |r_b+1 - r_b|
    with np.errstate(invalid="ignore"):
        spike = (d[..., :-1] > tau) & (d[..., 1:] > tau) & (np.abs(r[..., 2:] - r[..., :-2]) < tau)
    r[..., 1:-1][spike] = np.nan
    return r


def _jump_threshold(r: np.ndarray, geometry: LaserGeometry, config: FrontendConfig) -> np.ndarray:
    return config.jump_base_m + config.jump_beam_factor * r * abs(geometry.angle_increment_rad)


def extract_trees(
    ranges_m: np.ndarray,
    geometry: LaserGeometry,
    config: FrontendConfig | None = None,
    *,
    ground_range_m: np.ndarray | None = None,
) -> TreeFeatures:
    """Trees of one scan: ``ranges_m`` ``(B,)`` → :class:`TreeFeatures` in the laser frame."""
    g = None if ground_range_m is None else np.asarray(ground_range_m, float)[None]
    return extract_trees_batch(np.asarray(ranges_m)[None, :], geometry, config, ground_range_m=g)[0]


def extract_trees_batch(
    ranges_m: np.ndarray,
    geometry: LaserGeometry,
    config: FrontendConfig | None = None,
    *,
    ground_range_m: np.ndarray | None = None,
) -> list[TreeFeatures]:
    """Trees of many scans at once: ``ranges_m`` ``(N, B)`` → N :class:`TreeFeatures` (laser
    frame). One pass of array operations over all N·B beams; no loop per beam or per scan."""
    cfg = config or FrontendConfig()
    rr = np.atleast_2d(np.asarray(ranges_m))
    n_scans, n_beams = rr.shape
    if n_beams != geometry.n_beams:
        raise ValueError(f"ranges have {n_beams} beams, geometry says {geometry.n_beams}")
    if ground_range_m is not None:
        ground_range_m = np.broadcast_to(np.asarray(ground_range_m, float), rr.shape)
    r2 = preprocess(rr, geometry, cfg, ground_range_m=ground_range_m)
    return trees_from_clean(r2, geometry, cfg)


def trees_from_clean(
    r2: np.ndarray, geometry: LaserGeometry, config: FrontendConfig, *, laser_pose: np.ndarray | None = None
) -> list[TreeFeatures]:
    """Segmentation and extraction on preprocessed ranges ``(N, B)`` (NaN = invalid), as
    :func:`preprocess` returns them → N :class:`TreeFeatures`, in the laser frame or, with
    ``laser_pose`` ``(3,)`` (the laser's planar pose in the body), in the body frame."""
    fit = _fit_compiled(r2, geometry, config)
    if laser_pose is not None and np.any(laser_pose):
        c, s = np.cos(laser_pose[2]), np.sin(laser_pose[2])
        rot = np.array([[c, -s], [s, c]])
        fit["xy"] = fit["xy"] @ rot.T + np.asarray(laser_pose[:2], float)
        fit["cov"] = rot @ fit["cov"] @ rot.T
    return _split_by_scan(fit, r2.shape[0])


def _fit_compiled(r2: np.ndarray, geometry: LaserGeometry, cfg: FrontendConfig) -> _Fit:
    """Segmentation and extraction compiled (:func:`mapreview.frontend.kernels.segment_beams`,
    :func:`~mapreview.frontend.kernels.fit_clusters`): the arithmetic of :func:`_segment` and
    :func:`_fit_clusters`, which stay as their reference, in one pass over the beams and one
    over the clusters instead of array operations whose fixed cost per call dominated."""
    ang = np.ascontiguousarray(geometry.angles_rad, dtype=np.float64)
    dth = abs(float(geometry.angle_increment_rad))
    scan, beam, r, x, y, start, end, occluded = kernels.segment_beams(
        np.ascontiguousarray(r2, dtype=np.float64), np.cos(ang), np.sin(ang), float(cfg.jump_base_m),
        float(cfg.jump_beam_factor), dth, int(cfg.max_gap_beams),
    )
    first, xy, radius, cov, n_points, span = kernels.fit_clusters(
        x, y, r, beam, start, end, occluded, ang, int(cfg.min_points), int(cfg.max_points), float(cfg.min_radius_m),
        float(cfg.max_radius_m), float(cfg.max_circle_rms_m), float(cfg.range_sigma_m), dth,
    )
    return _Fit(scan=scan[first], xy=xy, radius=radius, cov=cov, n_points=n_points, span=span)


def _fit_reference(r2: np.ndarray, geometry: LaserGeometry, cfg: FrontendConfig) -> _Fit:
    """:func:`_fit_compiled` in NumPy, vectorised over all beams (the reference)."""
    return _fit_clusters(_segment(r2, geometry, cfg), geometry, cfg)


# --------------------------------------------------------------------------------------------
# segmentation
# --------------------------------------------------------------------------------------------


def _segment(r2: np.ndarray, geometry: LaserGeometry, cfg: FrontendConfig) -> _Segments:
    """Cluster the valid beams of ``r2`` ``(N, B)`` (NaN = invalid) by jump distance."""
    angles = geometry.angles_rad
    n_scans, n_beams = r2.shape
    # boolean compress of flat arrays (cheaper than 2-D fancy indexing); the beam's sine and
    # cosine come from the geometry instead of being evaluated per point
    valid = np.isfinite(r2).ravel()
    r = r2.ravel()[valid]
    beam = np.tile(np.arange(n_beams, dtype=np.int64), n_scans)[valid]
    scan = np.repeat(np.arange(n_scans, dtype=np.int64), n_beams)[valid]
    x, y = r * np.cos(angles)[beam], r * np.sin(angles)[beam]
    m = r.shape[0]
    new = np.ones(m, dtype=bool)
    if m > 1:
        dx, dy = x[1:] - x[:-1], y[1:] - y[:-1]
        tau = _jump_threshold(np.minimum(r[1:], r[:-1]), geometry, cfg)
        gap = beam[1:] - beam[:-1]
        # jump distance within the threshold (compared squared: tau > 0)
        same = (scan[1:] == scan[:-1]) & (gap <= cfg.max_gap_beams + 1) & (dx * dx + dy * dy <= tau * tau)
        new[1:] = ~same
    start = np.flatnonzero(new)
    end = np.append(start[1:], m) - 1 if m else start.copy()
    if m == 0:
        return _Segments(scan=scan, beam=beam, r=r, x=x, y=y, start=start, end=end, occluded=np.zeros(0, bool))
    # Occlusion at the ends: the neighbouring valid return, if adjacent in the same scan, is
    # nearer than the cluster's end point, so part of the stem may be hidden behind it. The edge
    # of the field of view hides as much.
    before = start - 1
    after = end + 1
    occl_l = beam[start] == 0
    occl_r = beam[end] == geometry.n_beams - 1
    ok = before >= 0
    bi = before[ok]
    adj = (scan[bi] == scan[start[ok]]) & (beam[start[ok]] - beam[bi] <= cfg.max_gap_beams + 2)
    occl_l[ok] |= adj & (r[bi] < r[start[ok]])
    ok = after < m
    ai = after[ok]
    adj = (scan[ai] == scan[end[ok]]) & (beam[ai] - beam[end[ok]] <= cfg.max_gap_beams + 2)
    occl_r[ok] |= adj & (r[ai] < r[end[ok]])
    return _Segments(
        scan=scan, beam=beam, r=r, x=x, y=y, start=start, end=end, occluded=occl_l | occl_r
    )


# --------------------------------------------------------------------------------------------
# validation and circle fits
# --------------------------------------------------------------------------------------------


class _Members:
    """The points of a set of clusters, concatenated cluster after cluster, with per-cluster
    sums (``np.add.reduceat``) and per-point broadcasts (``np.repeat``)."""

    def __init__(self, px: np.ndarray, py: np.ndarray, pr: np.ndarray, n: np.ndarray) -> None:
        self.px, self.py, self.pr, self.n = px, py, pr, n
        self.off = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)

    def sum(self, v: np.ndarray) -> np.ndarray:
        return np.add.reduceat(v, self.off)

    def rep(self, v: np.ndarray) -> np.ndarray:
        return np.repeat(v, self.n)

    def subset(self, mask: np.ndarray) -> _Members:
        pm = np.repeat(mask, self.n)
        return _Members(self.px[pm], self.py[pm], self.pr[pm], self.n[mask])


class _Circles(NamedTuple):
    """Circle fits of ``m`` clusters: which were accepted, centres, radii, covariances ``(m, 2, 2)``."""

    ok: np.ndarray
    x: np.ndarray
    y: np.ndarray
    radius: np.ndarray
    cov: np.ndarray


def _fit_clusters(c: _Segments, geometry: LaserGeometry, cfg: FrontendConfig) -> _Fit:
    """Validation and circle fits of the clusters of :func:`_segment` (the NumPy reference of
    :func:`mapreview.frontend.kernels.fit_clusters`): size and width checks, an algebraic fit of
    every candidate, a geometric fit where it is plausible, a constrained fit of the other,
    unoccluded silhouettes."""
    start, end = c["start"], c["end"]
    x, y, r, beam = c["x"], c["y"], c["r"], c["beam"]
    n = end - start + 1
    width = np.hypot(x[end] - x[start], y[end] - y[start])
    keep = (n >= cfg.min_points) & (n <= cfg.max_points) & (width <= 2.2 * cfg.max_radius_m)
    start, end, n, occluded = start[keep], end[keep], n[keep], c["occluded"][keep]
    if start.size == 0:
        return _no_fit()
    off = np.concatenate([[0], np.cumsum(n)[:-1]])
    idx = np.repeat(start - off, n) + np.arange(n.sum())
    pts = _Members(x[idx], y[idx], r[idx], n)
    kasa = _kasa_fit(pts, cfg)
    geo = _geometric_fit(pts, kasa, cfg)
    con = _constrained_fit(pts, beam[start], beam[end], ~geo.ok & ~occluded, geometry, cfg)
    use = geo.ok | con.ok
    g = geo.ok[use]
    floor = (cfg.range_sigma_m**2 / 4) * np.eye(2)
    return _Fit(
        scan=c["scan"][start[use]],
        xy=np.column_stack([np.where(g, geo.x[use], con.x[use]), np.where(g, geo.y[use], con.y[use])]),
        radius=np.where(g, geo.radius[use], con.radius[use]),
        cov=np.where(g[:, None, None], geo.cov[use], con.cov[use]) + floor,
        n_points=n[use].astype(np.int32),
        span=np.column_stack([beam[start[use]], beam[end[use]]]).astype(np.int32),
    )


def _kasa_fit(pts: _Members, cfg: FrontendConfig) -> _Circles:
    """Kasa algebraic fit on centred points, for all clusters (cheap): minimise
    sum (u²+v² + D u + E v + F)², with sum u = sum v = 0 after centring. ``ok``: the circle is
    plausible (finite, radius at most 1.5 ``max_radius_m``); no covariance (zeros)."""
    n = pts.n
    mx, my = pts.sum(pts.px) / n, pts.sum(pts.py) / n
    u, v = pts.px - pts.rep(mx), pts.py - pts.rep(my)
    z = u * u + v * v
    suu, svv, suv = pts.sum(u * u), pts.sum(v * v), pts.sum(u * v)
    suz, svz = pts.sum(u * z), pts.sum(v * z)
    det = suu * svv - suv * suv
    with np.errstate(divide="ignore", invalid="ignore"):
        d_ = -(svv * suz - suv * svz) / det
        e_ = -(suu * svz - suv * suz) / det
        f_ = -pts.sum(z) / n
        kx, ky = mx - d_ / 2, my - e_ / 2
        krad = np.sqrt(np.maximum((d_ * d_ + e_ * e_) / 4 - f_, 0.0))
        plausible = np.isfinite(kx) & np.isfinite(ky) & (krad <= 1.5 * cfg.max_radius_m)
    return _Circles(plausible, kx, ky, krad, np.zeros((len(n), 2, 2)))


def _geometric_fit(pts: _Members, kasa: _Circles, cfg: FrontendConfig) -> _Circles:
    """Geometric fit (Gauss-Newton on sum (|p - c| - r)², from the algebraic circle) of the
    clusters with enough points whose algebraic circle is plausible; walls (huge radius) never
    get here. The others keep the algebraic circle, not accepted."""
    n = pts.n
    m = len(n)
    geo_ok = np.zeros(m, bool)
    cx, cy, rad = kasa.x.copy(), kasa.y.copy(), kasa.radius.copy()
    cov_geo = np.zeros((m, 2, 2))
    sel_mask = (n >= 8) & kasa.ok
    sel = np.flatnonzero(sel_mask)
    if sel.size:
        g = pts.subset(sel_mask)
        gx, gy, gr = kasa.x[sel], kasa.y[sel], np.maximum(kasa.radius[sel], 1e-3)
        for _ in range(2):
            jtj, jtr, res = _gn_system(g.px, g.py, gx, gy, gr, g.sum, g.rep, g.n)
            step = -np.einsum("nij,nj->ni", _inv_sym3(jtj), jtr)
            gx, gy, gr = gx + step[:, 0], gy + step[:, 1], np.abs(gr + step[:, 2])
        jtj, _, res = _gn_system(g.px, g.py, gx, gy, gr, g.sum, g.rep, g.n)
        rms_geo = np.sqrt(g.sum(res * res) / g.n)
        sig2 = np.maximum(rms_geo**2 * g.n / np.maximum(g.n - 3, 1), cfg.range_sigma_m**2)
        with np.errstate(invalid="ignore"):
            cg = sig2[:, None, None] * _inv_sym3(jtj)[:, :2, :2]
            sd = np.sqrt(np.clip(cg[:, 0, 0] + cg[:, 1, 1], 0, None))
            ok = (
                np.isfinite(gr)
                & (gr >= cfg.min_radius_m)
                & (gr <= cfg.max_radius_m)
                & (rms_geo <= cfg.max_circle_rms_m)
                & (np.hypot(gx, gy) > g.sum(g.pr) / g.n)  # the centre lies behind the near side
                & (sd < 0.5 * gr)
            )
        geo_ok[sel] = ok
        cx[sel], cy[sel], rad[sel], cov_geo[sel] = gx, gy, gr, cg
    return _Circles(geo_ok, cx, cy, rad, cov_geo)


def _constrained_fit(
    pts: _Members, beam0: np.ndarray, beam1: np.ndarray, con_mask: np.ndarray, geometry: LaserGeometry,
    cfg: FrontendConfig,
) -> _Circles:
    """Constrained fit of the clusters in ``con_mask`` (first and last beams ``beam0``,
    ``beam1``): bearing = middle of the angular extent, radius from the tangent geometry
    sin(beta) = r / (rho_min + r), distance of the centre from the near-side points. Accepted
    when the residual's RMS is within ``max_circle_rms_m``; zeros elsewhere."""
    m = len(pts.n)
    con = np.flatnonzero(con_mask)
    use_c = np.zeros(m, bool)
    ccx, ccy, rad_t = np.zeros(m), np.zeros(m), np.zeros(m)
    cov_c = np.zeros((m, 2, 2))
    if con.size:
        h = pts.subset(con_mask)
        dth = abs(geometry.angle_increment_rad)
        th0 = geometry.angles_rad[beam0[con]]
        th1 = geometry.angles_rad[beam1[con]]
        phi = 0.5 * (th0 + th1)
        beta = 0.5 * (np.abs(th1 - th0) + dth)
        rho_min = np.minimum.reduceat(h.pr, h.off)
        sb = np.sin(np.minimum(beta, 1.2))
        rt = np.clip(rho_min * sb / (1.0 - sb), cfg.min_radius_m, cfg.max_radius_m)
        ux, uy = np.cos(phi), np.sin(phi)
        along = h.px * h.rep(ux) + h.py * h.rep(uy)
        across = -h.px * h.rep(uy) + h.py * h.rep(ux)
        dist = h.sum(along + np.sqrt(np.maximum(h.rep(rt) ** 2 - across**2, 0.0))) / h.n
        qx, qy = dist * ux, dist * uy
        res_c = np.hypot(h.px - h.rep(qx), h.py - h.rep(qy)) - h.rep(rt)
        rms_c = np.sqrt(h.sum(res_c * res_c) / h.n)
        use_c[con] = rms_c <= cfg.max_circle_rms_m
        # Covariance: along the bearing the radius uncertainty (beam quantisation of the
        # silhouette, about rho * dth / 2) and the range noise; across it the bearing's.
        s_al2 = (rho_min * dth / 2) ** 2 + np.maximum(rms_c**2, cfg.range_sigma_m**2) / h.n
        s_ac2 = (dist * dth) ** 2 / 12 + cfg.range_sigma_m**2 / h.n
        cc = np.empty((con.size, 2, 2))
        cc[:, 0, 0] = s_al2 * ux * ux + s_ac2 * uy * uy
        cc[:, 1, 1] = s_al2 * uy * uy + s_ac2 * ux * ux
        cc[:, 0, 1] = cc[:, 1, 0] = (s_al2 - s_ac2) * ux * uy
        ccx[con], ccy[con], rad_t[con], cov_c[con] = qx, qy, rt, cc
    return _Circles(use_c, ccx, ccy, rad_t, cov_c)


def _gn_system(
    px: np.ndarray, py: np.ndarray, cx: np.ndarray, cy: np.ndarray, rad: np.ndarray,
    csum: Callable[[np.ndarray], np.ndarray], rep: Callable[[np.ndarray], np.ndarray], n: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dx, dy = px - rep(cx), py - rep(cy)
    # sqrt of the sum of squares: np.hypot's overflow care is not needed at these ranges
    d = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-12)
    ux, uy = dx / d, dy / d
    res = d - rep(rad)
    m = len(n)
    jtj = np.empty((m, 3, 3))
    jtj[:, 0, 0] = csum(ux * ux)
    jtj[:, 1, 1] = csum(uy * uy)
    jtj[:, 0, 1] = jtj[:, 1, 0] = csum(ux * uy)
    jtj[:, 0, 2] = jtj[:, 2, 0] = csum(ux)
    jtj[:, 1, 2] = jtj[:, 2, 1] = csum(uy)
    jtj[:, 2, 2] = n
    # J rows are (-ux, -uy, -1): J^T J has the signs cancelled, J^T r carries them.
    jtr = -np.column_stack([csum(ux * res), csum(uy * res), csum(res)])
    return jtj, jtr, res


def _inv_sym3(m: np.ndarray) -> np.ndarray:
    """Inverses of symmetric 3x3 matrices ``(n, 3, 3)`` by the adjugate (much faster than
    ``np.linalg`` on many tiny matrices); singular ones give non-finite entries."""
    a, b, c = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    d, e, f = m[:, 1, 1], m[:, 1, 2], m[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / (a * A + b * B + c * C)
    out = np.empty_like(m)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = A, B, C
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = B, D, E
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = C, E, F
    return out * inv_det[:, None, None]


def _no_fit() -> _Fit:
    return _Fit(
        scan=_EMPTY_I,
        xy=np.zeros((0, 2)),
        radius=np.zeros(0),
        cov=np.zeros((0, 2, 2)),
        n_points=np.zeros(0, np.int32),
        span=np.zeros((0, 2), np.int32),
    )


def _split_by_scan(fit: _Fit, n_scans: int) -> list[TreeFeatures]:
    bounds = np.searchsorted(fit["scan"], np.arange(n_scans + 1))
    out = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if a == b:
            out.append(TreeFeatures.empty())
            continue
        out.append(
            TreeFeatures(
                xy_m=fit["xy"][a:b],
                radius_m=fit["radius"][a:b],
                cov_xy=fit["cov"][a:b],
                n_points=fit["n_points"][a:b],
                beam_span=fit["span"][a:b],
            )
        )
    return out
