"""The front-end driver: a Flight in, a FrontEnd out (paper §IV-B, Fig. 4).

Per scan, in order:

1. predict — the Kalman filter runs through the IMU samples since the last scan (eq. 11); the
   IMU's heading change is the rotation prior and the filter's velocity the translation prior;
2. register — the scan's trees are matched against a local map of recent trees and the pose
   is solved in closed form; the match is trusted when it fits within ``max_match_rmse_m`` (or
   2.5 times that with at least twice ``min_trees_for_features`` consistent trees). Otherwise
   dense ICP takes over, against a reference scan kept while the motion since it is small;
   with an IMU, an ICP step far outside the inertial prediction (``icp_gate_chi2``) is refused
   for a bounded number of scans. With neither, the prediction stands. Each step records which
   :class:`Matcher` produced it. On sparse logs (``frontend.icp_search``) ICP starts from
   several initial guesses against a local map of the last scans (:func:`icp.register_search`);
3. correct — the scan-matching velocity and the height update the filter (eq. 12), behind an
   innovation gate when the IMU informs the prediction;
4. map — the local tree map takes in the scan's trees.

Wheel odometry (a ground robot's ``Flight.odometry``, ``frontend.wheel_odometry``): when it is
used (:func:`wheel_steps`), its relative motion between the two scans, in the body frame,
replaces the constant-velocity prediction of step 1 as the initial guess of the registration
and, when nothing registers, as the step itself (covariance ``wheel_odometry_sigma``). The
filter's velocity state still comes from the registered motion (eq. 12): the odometry informs
the prediction only, so an odometry that slips does not bias the corrected velocity. Odometry
that is the log's reference (a corrected log) is never used.

Tree extraction runs once over all scans (one vectorised pass) before the loop.

Poses are those of the BODY frame (``T_body_laser`` is applied to features and points), in a
world frame whose origin and heading are the first keyframe's. A keyframe's (x, y, yaw) is the
scan-matching pose; its z is the filter's height.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from mapreview import geometry as geo
from mapreview.config import FrontendConfig
from mapreview.errors import ConfigError, LogError
from mapreview.frontend import icp, submap
from mapreview.frontend.features import preprocess, trees_from_clean
from mapreview.frontend.kalman import GRAVITY_ENU, VelocityKF
from mapreview.frontend.matching import LocalTreeMap, MatchResult, match_features
from mapreview.types import Flight, FrontEnd, ImuStream, Matcher, StaticTransform, TreeFeatures

log = logging.getLogger(__name__)

_FAR = 1e4  # variance used for "unknown" translation in priors


@dataclass(frozen=True)
class ImuTrack:
    """IMU samples prepared for the filter, body frame.

    ``stamp_ns`` ``(M,)``; ``specific_force_b`` ``(M, 3)`` FLU; ``R_level_body`` ``(M, 3, 3)``
    the tilt (roll, pitch) as a rotation from body to the heading-aligned level frame;
    ``heading_rad`` ``(M,)`` unwrapped heading of the body in the IMU's own world frame (from
    the orientation when the IMU gives one, otherwise integrated gyro).
    """

    stamp_ns: np.ndarray
    specific_force_b: np.ndarray
    R_level_body: np.ndarray
    heading_rad: np.ndarray
    from_orientation: bool

    def heading_at(self, stamp_ns: np.ndarray) -> np.ndarray:
        t = (np.asarray(stamp_ns) - self.stamp_ns[0]).astype(float)
        return np.interp(t, (self.stamp_ns - self.stamp_ns[0]).astype(float), self.heading_rad)


def prepare_imu(imu: ImuStream, T_body_imu: StaticTransform | None) -> ImuTrack | None:
    """Rotate the IMU into the body frame and split its attitude into heading and tilt."""
    from scipy.spatial.transform import Rotation

    if imu is None or len(imu) < 2:
        return None
    R_bi = _rotation(T_body_imu)
    f_b = imu.specific_force_mps2 @ R_bi.T
    w_b = imu.angular_velocity_radps @ R_bi.T
    q = imu.orientation_xyzw
    ok_q = np.isfinite(q).all(axis=1) & (np.linalg.norm(np.nan_to_num(q), axis=1) > 0.5)
    if ok_q.mean() > 0.9:
        idx = np.flatnonzero(ok_q)
        # fill the few missing rows with the nearest valid orientation
        fill = idx[np.clip(np.searchsorted(idx, np.arange(len(q))), 0, len(idx) - 1)]
        R_wb = Rotation.from_quat(q[fill]).as_matrix() @ R_bi.T
        from_q = True
    else:
        R_wb = _integrate_gyro(imu.stamp_ns, w_b, f_b)
        from_q = False
    heading = np.unwrap(np.arctan2(R_wb[:, 1, 0], R_wb[:, 0, 0]))
    R_lb = np.einsum("nij,njk->nik", _rz(-heading), R_wb)
    return ImuTrack(imu.stamp_ns.astype(np.int64), f_b, R_lb, heading, from_q)


def _integrate_gyro(stamp_ns: np.ndarray, w_b: np.ndarray, f_b: np.ndarray) -> np.ndarray:
    """Attitude ``(M, 3, 3)`` from gyro integration, levelled at the start by the mean specific
    force of the first samples and pulled weakly towards the accelerometer's gravity direction
    (a complementary filter: the gyro for fast motion, gravity against tilt drift)."""
    from scipy.spatial.transform import Rotation

    n0 = max(1, min(len(f_b), 20))
    g = f_b[:n0].mean(0)
    roll, pitch = np.arctan2(g[1], g[2]), np.arctan2(-g[0], np.hypot(g[1], g[2]))
    R = Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_matrix()
    dt = np.diff(stamp_ns).astype(float) * 1e-9
    steps = Rotation.from_rotvec(w_b[:-1] * np.clip(dt, 0, 0.1)[:, None]).as_matrix()
    out = np.empty((len(stamp_ns), 3, 3))
    out[0] = R
    gain = 0.02
    for i in range(len(dt)):
        R = R @ steps[i]
        f = f_b[i + 1]
        nf = np.linalg.norm(f)
        if 0.8 * 9.81 < nf < 1.2 * 9.81:
            # tilt correction: rotate so that the measured up-vector approaches world up
            up_meas = R @ (f / nf)
            axis = np.cross(up_meas, [0.0, 0.0, 1.0])
            R = Rotation.from_rotvec(gain * axis).as_matrix() @ R
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        out[i + 1] = R
    return out


def _rz(yaw: np.ndarray) -> np.ndarray:
    yaw = np.asarray(yaw, float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = 1.0
    return out


def _rotation(tf: StaticTransform | None) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if tf is None:
        return np.eye(3)
    return Rotation.from_quat(np.asarray(tf.rotation_xyzw, float)).as_matrix()


def laser_pose2d(tf: StaticTransform | None) -> np.ndarray:
    """``(x, y, yaw)`` of the laser in the body frame (its planar part)."""
    if tf is None:
        return np.zeros(3)
    t = np.asarray(tf.translation_m, float)
    return np.array([t[0], t[1], float(geo.yaw_from_quat(np.asarray(tf.rotation_xyzw, float)))])


def features_to_body(f: TreeFeatures, laser_pose: np.ndarray) -> TreeFeatures:
    """Laser-frame features → body frame with the laser's planar pose ``(3,)``."""
    if not len(f) or not np.any(laser_pose):
        return f
    R = geo.rot2(laser_pose[2])
    return TreeFeatures(
        xy_m=f.xy_m @ R.T + laser_pose[:2],
        radius_m=f.radius_m,
        cov_xy=R @ f.cov_xy @ R.T,
        n_points=f.n_points,
        beam_span=f.beam_span,
    )


def ground_ranges(
    angles_rad: np.ndarray,
    laser_tf: StaticTransform | None,
    R_level_body: np.ndarray,
    height_m: np.ndarray,
) -> np.ndarray:
    """Range ``(N, B)`` at which each beam meets flat ground, for N scans with tilts
    ``(N, 3, 3)`` and heights ``(N,)`` of the body above ground; ``+inf`` above the horizon."""
    R_bl = _rotation(laser_tf)
    t_bl = np.zeros(3) if laser_tf is None else np.asarray(laser_tf.translation_m, float)
    M = R_level_body @ R_bl  # laser → level frame; only the vertical component matters
    dz = M[:, 2, 0, None] * np.cos(angles_rad)[None] + M[:, 2, 1, None] * np.sin(angles_rad)[None]
    h = height_m + (R_level_body @ t_bl)[:, 2]
    with np.errstate(divide="ignore"):
        return np.where(dz < -1e-3, h[:, None] / -dz, np.inf)


@dataclass(frozen=True)
class ImuSpans:
    """The IMU samples between consecutive scans, prepared for the whole log at once.

    Scan k (k ≥ 1) owns the segments ``off[k-1]:off[k]``: with an IMU input in (t_{k-1}, t_k]
    (``here[k-1]``) these are the ZOH intervals ``[t_{k-1}, s_j], [s_j, s_{j+1}], …, [s_m, t_k]``
    (``s`` the IMU stamps inside), each holding the input of the last sample at or before its
    start; otherwise one empty segment ending at t_k. Per segment: ``t_end_ns`` ``(S,)``,
    ``dt_s`` ``(S,)`` (0 where the interval is empty or reversed), ``G`` ``(S, 3, 3)`` the IMU's
    own attitude (its heading and tilt) and ``Gf`` ``(S, 3)`` its specific force rotated by it.
    Per scan interval (index k-1): the sums of :meth:`VelocityKF.predict_span` in the IMU's
    world frame (``sum_dt_a``, ``sum_dt_R``, ``sum_w_a``, ``sum_w_R``), the mean attitude
    ``R_mean`` and the total ``total_s``; the front-end's world differs from the IMU's by a
    rotation about z, applied per scan.
    """

    here: np.ndarray
    off: np.ndarray
    scan_of: np.ndarray
    t_end_ns: np.ndarray
    dt_s: np.ndarray
    G: np.ndarray
    Gf: np.ndarray
    total_s: np.ndarray
    sum_dt_a: np.ndarray
    sum_dt_R: np.ndarray
    sum_w_a: np.ndarray
    sum_w_R: np.ndarray
    R_mean: np.ndarray


def imu_spans(imu: ImuTrack, stamps: np.ndarray) -> ImuSpans:
    """Segments and per-interval sums for scan stamps ``(N,)`` int64 ns (see :class:`ImuSpans`)."""
    ts = imu.stamp_ns
    m = len(ts)
    j = np.searchsorted(ts, stamps, side="right")
    j0, j1 = j[:-1], j[1:]
    # an IMU gap (dropout, or the IMU stream ended): no stale input is held over it, the
    # constant-velocity model bridges it
    here = (j1 > j0) | ((j0 > 0) & (stamps[1:] - ts[np.maximum(j0 - 1, 0)] < 200_000_000))
    nseg = np.where(here, j1 - j0 + 1, 1)
    off = np.concatenate([[0], np.cumsum(nseg)])
    first = off[:-1]
    scan_of = np.repeat(np.arange(1, len(stamps)), nseg)
    pos = np.arange(off[-1]) - np.repeat(first, nseg)
    src = np.repeat(j0 - 1, nseg) + pos
    idx = np.clip(src, 0, m - 1)
    last = pos == np.repeat(nseg - 1, nseg)
    t_end = np.where(last, stamps[scan_of], ts[np.clip(src + 1, 0, m - 1)])
    t_begin = np.empty_like(t_end)
    t_begin[1:] = t_end[:-1]
    t_begin[first] = stamps[:-1]
    dt = (t_end - t_begin).astype(float) * 1e-9
    keep = (dt > 0) & here[scan_of - 1]
    dt = np.where(keep, dt, 0.0)
    R_imu = np.einsum("nij,njk->nik", _rz(imu.heading_rad), imu.R_level_body)
    G = R_imu[idx]
    Gf = np.einsum("nij,nj->ni", G, imu.specific_force_b[idx])
    total = np.add.reduceat(dt, first)
    # time at the end of each segment since its interval's start, for the double integral
    ce = np.cumsum(dt)
    e = ce - np.repeat(ce[first] - dt[first], nseg)
    w = dt * (np.repeat(total, nseg) - e + 0.5 * dt)
    n_keep = np.add.reduceat(keep.astype(float), first)
    R_mean = np.add.reduceat(G * keep[:, None, None], first) / np.maximum(n_keep, 1.0)[:, None, None]
    return ImuSpans(
        here=here,
        off=off,
        scan_of=scan_of,
        t_end_ns=t_end.astype(np.int64),
        dt_s=dt,
        G=G,
        Gf=Gf,
        total_s=total,
        sum_dt_a=np.add.reduceat(Gf * dt[:, None], first),
        sum_dt_R=np.add.reduceat(G * dt[:, None, None], first),
        sum_w_a=np.add.reduceat(Gf * w[:, None], first),
        sum_w_R=np.add.reduceat(G * w[:, None, None], first),
        R_mean=R_mean,
    )


def _states_from_spans(sp: ImuSpans, delta: np.ndarray, x_start: np.ndarray, x_post: np.ndarray) -> np.ndarray:
    """The filter's (p, v) ``(S, 6)`` at the end of every segment, after the loop: each
    interval's mean integrated sample by sample from its start state ``x_start[k-1]`` (p, v and
    the bias) under the heading offset ``delta[k-1]``; the last row of each interval is the
    filter's corrected state ``x_post[k-1]``."""
    k = sp.scan_of - 1
    f = sp.Gf
    if x_start.shape[1] > 6:
        f = f - np.einsum("nij,nj->ni", sp.G, x_start[k, 6:9])
    c, s = np.cos(delta[k]), np.sin(delta[k])
    a = np.column_stack([c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1], f[:, 2]]) + GRAVITY_ENU
    dt = sp.dt_s[:, None]
    a = np.where(dt > 0, a, 0.0)
    first, nseg = sp.off[:-1], np.diff(sp.off)
    av = a * dt
    cv = np.cumsum(av, axis=0)
    v = x_start[k, 3:6] + cv - np.repeat(cv[first] - av[first], nseg, axis=0)
    dp = (v - av) * dt + 0.5 * a * dt * dt
    cp = np.cumsum(dp, axis=0)
    p = x_start[k, :3] + cp - np.repeat(cp[first] - dp[first], nseg, axis=0)
    out = np.hstack([p, v])
    out[sp.off[1:] - 1] = x_post
    return out


# --------------------------------------------------------------------------------------------


def run_frontend(flight: Flight, config: FrontendConfig | None = None) -> FrontEnd:
    """The laser-odometry front-end over a whole flight (see the module docstring).

    Returns a :class:`FrontEnd` with one keyframe every ``config.keyframe_every`` scans.
    Raises :class:`LogError` when the flight has fewer than two scans.
    """
    return LaserOdometry(flight, config).run()


@dataclass(frozen=True)
class Prediction:
    """Scan k's prediction (step 1): the filter's view of the motion since scan k-1.

    ``prev`` the pose of scan k-1, ``cos_yaw``/``sin_yaw`` of its heading and ``R_prev`` its
    rotation; ``rel`` the predicted step in its frame and ``pose`` the predicted world pose,
    ``sigma_m`` the step's translation uncertainty and ``gate_m`` the feature-association gate;
    ``imu_here`` whether IMU samples informed it and ``a_mean_xy`` the interval's mean world
    acceleration (zero without them).
    """

    dt: float
    prev: np.ndarray
    cos_yaw: float
    sin_yaw: float
    R_prev: np.ndarray
    rel: np.ndarray
    pose: np.ndarray
    sigma_m: float
    gate_m: float
    imu_here: bool
    a_mean_xy: tuple[float, float]


class LaserOdometry:
    """The front-end as a sequence of steps over one flight (the module docstring's order).

    :meth:`run` does it all: :meth:`preprocess` and :meth:`extract` once over every scan
    (vectorised), then :meth:`register_scan` per scan — :meth:`predict`, :meth:`match` against
    the local tree map, :meth:`icp_fallback` when the trees do not register (else the prediction
    stands, :meth:`bridge`), :meth:`correct` the filter, :meth:`update_map` — and
    :meth:`result` gathers the keyframes into a :class:`FrontEnd`. The per-scan arrays are
    indexed by scan; every step writes scan k's row.
    """

    def __init__(self, flight: Flight, config: FrontendConfig | None = None) -> None:
        self.t_start = time.perf_counter()
        self.cfg = cfg = config or FrontendConfig()
        self.timings = {"preprocess_s": 0.0, "features_s": 0.0, "matching_s": 0.0, "icp_s": 0.0, "kalman_s": 0.0}
        scan = flight.scan
        path = flight.paths[0] if flight.paths else None
        if len(scan) < 2:
            raise LogError(path, f"the scan stream {scan.topic!r} holds {len(scan)} scan(s); the front-end needs at least two", "choose a log (or logs.scan_topic) with a laser stream")
        self.flight = flight
        self.ranges_m = scan.ranges_m
        self.geom = scan.geometry
        self.stamps = stamps = scan.stamp_ns.astype(np.int64)
        self.n = len(scan)
        self.laser = laser_pose2d(flight.T_body_laser)
        self.imu = prepare_imu(flight.imu, flight.T_body_imu) if flight.imu is not None else None
        self.heights = _height_at(flight, stamps)
        self.use_heading = cfg.use_imu_heading and self.imu is not None
        self.search = _use_search(cfg, stamps)
        self.wheel_rel = wheel_steps(flight, cfg, stamps)
        self.wheel_sig = [float(x) for x in cfg.wheel_odometry_sigma]
        self.map_scans = max(int(cfg.icp_map_scans), 1)
        self.search_yaw = math.radians(cfg.icp_search_yaw_deg)
        self.eye2_v = cfg.min_velocity_sigma_mps**2 * np.eye(2)
        self.prior_cov = (
            np.diag([_FAR, _FAR, cfg.imu_yaw_sigma_rad**2]) if self.use_heading and cfg.imu_yaw_sigma_rad > 0 else None
        )

    def run(self) -> FrontEnd:
        """All steps over the flight (see the class docstring)."""
        self.preprocess()
        self.extract()
        self.start()
        for k in range(1, self.n):
            self.register_scan(k)
        return self.result()

    # ---- over all scans at once ----------------------------------------------------------

    def preprocess(self) -> None:
        """Clean every scan's ranges (:func:`features.preprocess`); with an IMU and a height,
        beams that strike flat ground are removed."""
        t0 = time.perf_counter()
        imu, heights = self.imu, self.heights
        ground = None
        if imu is not None and heights is not None:
            near = np.clip(np.searchsorted(imu.stamp_ns, self.stamps), 0, len(imu.stamp_ns) - 1)
            ground = ground_ranges(self.geom.angles_rad, self.flight.T_body_laser, imu.R_level_body[near], np.nan_to_num(heights, nan=np.inf))
        self.clean = preprocess(self.ranges_m, self.geom, self.cfg, ground_range_m=ground)
        self.timings["preprocess_s"] = time.perf_counter() - t0

    def extract(self) -> None:
        """Trees of every scan, in the body frame, and their mean position variance."""
        t1 = time.perf_counter()
        self.feats = trees_from_clean(self.clean, self.geom, self.cfg, laser_pose=self.laser)
        self.fvar = [0.5 * (f.cov_xy[:, 0, 0] + f.cov_xy[:, 1, 1]) for f in self.feats]
        self.timings["features_s"] = time.perf_counter() - t1

    def start(self) -> None:
        """The filter, the local map (holding scan 0's trees) and the per-scan outputs."""
        cfg, imu, heights, n, stamps = self.cfg, self.imu, self.heights, self.n, self.stamps
        psi = imu.heading_at(stamps) if imu is not None else None
        z0 = float(heights[0]) if heights is not None and np.isfinite(heights[0]) else 0.0
        self.kf = kf = VelocityKF(
            accel_sigma_mps2=cfg.accel_sigma_mps2 if imu is not None else cfg.cv_accel_sigma_mps2,
            bias_walk_mps2=cfg.accel_bias_walk_mps2 if imu is not None else 0.0,
            p0=np.array([0.0, 0.0, z0]),
            v0=np.zeros(3),
        )
        self.tmap = LocalTreeMap(horizon_scans=cfg.local_map_scans, gate_m=cfg.gate_m)
        self.poses = np.zeros((n, 3))
        self.rel = np.zeros((n, 3))
        self.rel_cov = np.zeros((n, 3, 3))
        self.matcher = np.empty(n, dtype=object)
        self.inliers = np.zeros(n, dtype=np.int32)
        self.resid = np.full(n, np.nan)
        self.z = np.zeros(n)
        self.z[0] = z0
        self.matcher[0] = Matcher.FIRST.value
        self.tmap.update(self.poses[0], self.feats[0].xy_m, self.fvar[0], self.feats[0].radius_m, np.zeros((0, 2), int), 0)
        self.x0 = kf.x[:6].copy()
        self.spans = spans = imu_spans(imu, stamps) if imu is not None else None
        self.delta = np.zeros(n - 1)  # heading of the front-end's world minus the IMU's, per interval
        self.x_start = np.zeros((n - 1, len(kf.x)))  # filter state at the start of each interval
        self.x_post = np.zeros((n - 1, 6))  # (p, v) after the correction at each scan
        self.clouds: dict[int, icp.ScanCloud] = {}
        self.icp_ref: int | None = None
        self.gated = 0
        self.icp_rejected = 0
        self.last_rel = np.zeros(3)
        # per-scan invariants as Python scalars (element access on arrays costs more than the maths)
        self.dt_all: list[float] = (np.diff(stamps) * 1e-9).tolist()
        self.here: list[bool] = [False] * (n - 1) if spans is None else spans.here.tolist()
        self.span_total: list[float] = [] if spans is None else spans.total_s.tolist()
        self.span_sums = np.zeros((0, 3, 11)) if spans is None else np.concatenate(
            [spans.sum_dt_a[:, :, None], spans.sum_dt_R, spans.sum_w_a[:, :, None], spans.sum_w_R, spans.R_mean], axis=2
        )
        self.psi_l: list[float] | None = psi.tolist() if psi is not None else None
        self.h_l: list[float] | None = heights.tolist() if heights is not None else None

    # ---- per scan ------------------------------------------------------------------------

    def register_scan(self, k: int) -> None:
        """Steps 1-4 for scan k: predict, register (trees, else ICP, else the prediction),
        correct the filter, update the local map."""
        p = self.predict(k)
        res = self.match(k, p)
        matches = res.matches if res is not None else np.zeros((0, 2), int)
        if res is None and self.cfg.dense_fallback:
            res = self.icp_fallback(k, p)
        if res is None:
            self.bridge(k, p)
        self.rel[k] = _relative(p.prev, self.poses[k])
        self.last_rel = self.rel[k]
        if res is not None:
            self.inliers[k], self.resid[k] = res.inliers, res.rmse_m
        self.correct(k, p, res)
        self.update_map(k, matches)

    def predict(self, k: int) -> Prediction:
        """Step 1 (eq. 11): the filter through the IMU samples of (t_{k-1}, t_k], one
        closed-form step over the interval's sums prepared for the whole log (see
        :class:`ImuSpans`); then the registration's prior — rotation from the IMU heading
        change, translation from the filter's velocity (or the wheel odometry's step)."""
        cfg, kf = self.cfg, self.kf
        tk0 = time.perf_counter()
        dt = self.dt_all[k - 1]
        prev = self.poses[k - 1]
        prev_yaw = float(prev[2])
        a_mean_xy = (0.0, 0.0)
        imu_here = self.here[k - 1]
        if imu_here:
            assert self.psi_l is not None
            # world attitude: the IMU's tilt under the front-end's heading, which moves with the
            # IMU's heading change since the last scan: R_wb = Rz(delta) R_imu
            d = prev_yaw - self.psi_l[k - 1]
            self.delta[k - 1] = d
            self.x_start[k - 1] = kf.x
            c, s = math.cos(d), math.sin(d)
            # all of the interval's sums rotated at once: (3, 11) = [Σdt a | Σdt R | Σw a | Σw R | R̄]
            m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ self.span_sums[k - 1]
            kf.predict_span(self.span_total[k - 1], m[:, 0], m[:, 1:4], m[:, 4], m[:, 5:8], m[:, 8:11])
            if dt > 0:
                # the interval's mean world acceleration (gravity removed): its velocity change
                a_mean_xy = ((kf.x[3] - self.x_start[k - 1, 3]) / dt, (kf.x[4] - self.x_start[k - 1, 4]) / dt)
        else:
            self.x_start[k - 1] = kf.x
            kf.predict(dt)
        self.timings["kalman_s"] += time.perf_counter() - tk0

        # priors: rotation from the IMU heading change, translation from the filter's velocity
        if self.use_heading:
            assert self.psi_l is not None
            d_yaw = self.psi_l[k] - self.psi_l[k - 1]
        else:
            d_yaw = float(self.last_rel[2])
        cy, sy = math.cos(prev_yaw), math.sin(prev_yaw)
        R_prev = np.array([[cy, -sy], [sy, cy]])
        vx, vy = float(kf.x[3]), float(kf.x[4])
        prior_rel = np.array([(cy * vx + sy * vy) * dt, (-sy * vx + cy * vy) * dt, d_yaw])
        sig_t = math.sqrt(max(float(kf.P[3, 3]), float(kf.P[4, 4]))) * dt + 0.05
        if self.wheel_rel is not None:
            # wheel odometry: its relative motion between the two scans is the prediction
            prior_rel = self.wheel_rel[k - 1]
            sig_t = self.wheel_sig[0]
        elif self.search and self.imu is None:
            # sparse logs are usually kept by distance travelled (a scan per metre or per turn),
            # whatever the time between them: the last step, not velocity x time, is the
            # prediction, and the search window bounds its uncertainty (a long gap would
            # otherwise extrapolate the velocity over tens of seconds)
            prior_rel = _sparse_prediction(self.rel, k, cfg.icp_search_step_history)
            sig_t = cfg.icp_search_window_m
        return Prediction(
            dt=dt, prev=prev, cos_yaw=cy, sin_yaw=sy, R_prev=R_prev, rel=prior_rel,
            pose=_compose(prev, prior_rel), sigma_m=sig_t, gate_m=max(cfg.gate_m, 3.0 * sig_t),
            imu_here=imu_here, a_mean_xy=a_mean_xy,
        )

    def match(self, k: int, p: Prediction) -> MatchResult | None:
        """Step 2, trees: scan k's trees against the local map. A match that fits well, or
        fits fairly with many trees (a large mutually consistent set is hard to get by
        chance), sets scan k's pose; otherwise None."""
        cfg = self.cfg
        tm0 = time.perf_counter()
        res: MatchResult | None = None
        f = self.feats[k]
        min_trees = cfg.min_trees_for_features
        if len(f) >= min_trees and len(self.tmap) >= min_trees:
            res = match_features(
                self.tmap.xy, f.xy_m, prior=p.pose, prior_cov=self.prior_cov, a_cov=self.tmap.var, b_cov=self.fvar[k],
                gate_m=p.gate_m, consistency_m=cfg.consistency_m, min_inliers=cfg.min_trees_for_features,
                sigma_m=cfg.range_sigma_m,
            )
        self.timings["matching_s"] += time.perf_counter() - tm0
        good = res is not None and res.ok and (
            res.rmse_m <= cfg.max_match_rmse_m
            or (res.inliers >= 2 * cfg.min_trees_for_features and res.rmse_m <= 2.5 * cfg.max_match_rmse_m)
        )
        if not good or res is None:
            return None
        cy, sy = p.cos_yaw, p.sin_yaw
        self.poses[k] = res.rel_pose
        J = np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])  # world → previous body
        self.rel_cov[k] = J @ res.cov @ J.T
        self.matcher[k] = Matcher.FEATURES.value
        self.icp_ref = None
        return res

    def _cloud(self, i: int) -> icp.ScanCloud:
        """Scan i's ICP cloud, made once and kept while it is a reference."""
        if i not in self.clouds:
            self.clouds[i] = icp.make_cloud(icp.scan_points(self.clean[i], self.geom.angles_rad, self.laser), voxel_m=self.cfg.icp_voxel_m)
        return self.clouds[i]

    def icp_fallback(self, k: int, p: Prediction) -> MatchResult | None:
        """Step 2, dense: ICP against a reference scan kept while the motion since it is small
        (the errors of consecutive scan-to-scan steps would add up), else the previous one; on
        sparse logs a search from several initial guesses against the last scans' local map.
        With an IMU, a step far outside the inertial prediction is refused for a bounded
        number of scans. Sets scan k's pose and returns the registration, or None."""
        cfg, poses, prev, pred = self.cfg, self.poses, p.prev, p.pose
        search, map_scans, clouds = self.search, self.map_scans, self.clouds
        res: MatchResult | None = None
        ti0 = time.perf_counter()
        if search:
            # sparse scans: several initial guesses against the last scans' local map,
            # in the frame of the previous scan
            ref = k - 1
            for i in range(max(k - map_scans, 0), k + 1):
                self._cloud(i)
            target = icp.merge_clouds([clouds[i] for i in range(max(k - map_scans, 0), k)],
                                      [_relative(poses[ref], poses[i]) for i in range(max(k - map_scans, 0), k)],
                                      voxel_m=cfg.icp_voxel_m)
            res = submap.register_submap(
                target, clouds[k], priors=[_relative(poses[ref], pred), np.zeros(3)],
                distances_m=list(cfg.icp_search_distances_m), iterations=cfg.icp_iterations,
                sigma_m=cfg.range_sigma_m, window_m=cfg.icp_search_window_m, yaw_window_rad=self.search_yaw,
                yaw_step_rad=math.radians(cfg.icp_search_yaw_step_deg), grid_m=cfg.icp_search_grid_m,
                n_best=cfg.icp_search_candidates, effective_points=cfg.icp_search_effective_points,
                prior_cost=(cfg.icp_search_prior_cost[0], cfg.icp_search_prior_cost[1]), degenerate_ratio=cfg.icp_search_degenerate_ratio,
            )
        for ref in ([] if search else dict.fromkeys([k - 1 if self.icp_ref is None else self.icp_ref, k - 1])):
            for i in (ref, k):
                self._cloud(i)
            res = icp.register(
                clouds[ref], clouds[k], prior=_relative(poses[ref], pred),
                max_distance_m=cfg.icp_max_distance_m, iterations=cfg.icp_iterations, sigma_m=cfg.range_sigma_m,
                effective_points=cfg.icp_effective_points,
            )
            if res.ok:
                break
        assert res is not None
        self.timings["icp_s"] += time.perf_counter() - ti0
        d2 = 0.0
        if res.ok:
            step = _relative(prev, _compose(poses[ref], res.rel_pose))
            if p.imu_here:
                # how far ICP lands from the inertial prediction, in its uncertainty
                s_yaw2 = cfg.imu_yaw_sigma_rad**2 if self.use_heading else 0.05**2
                p_cov = np.zeros((3, 3))
                p_cov[:2, :2] = p.R_prev.T @ self.kf.P[3:5, 3:5] @ p.R_prev * p.dt * p.dt + 1e-4 * np.eye(2)
                p_cov[2, 2] = max(s_yaw2, 1e-8)
                d = step - p.rel
                d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
                d2 = float(d @ np.linalg.solve(res.cov + p_cov, d))
        out: MatchResult | None = res
        if res.ok and cfg.icp_gate_chi2 > 0 and d2 > cfg.icp_gate_chi2 and self.icp_rejected < cfg.icp_gate_max_scans:
            # ICP contradicts the inertial prediction (a local minimum among sparse
            # stems, ground strikes): the prediction bridges, for a bounded time
            out = None
            self.icp_rejected += 1
            self.icp_ref = None
        elif res.ok:
            self.icp_rejected = 0
            poses[k] = _compose(prev, step)
            self.rel_cov[k] = res.cov
            self.matcher[k] = Matcher.ICP.value
            moved = np.hypot(*res.rel_pose[:2]) > cfg.icp_keyframe_m or abs(res.rel_pose[2]) > np.radians(cfg.icp_keyframe_deg)
            self.icp_ref = k if moved or res.inliers < 0.5 * len(clouds[k]) or search else ref
        else:
            out = None
            self.icp_ref = None
        keep = range(k - map_scans + 1, k + 1) if search else (self.icp_ref, k)
        for i in [i for i in clouds if i not in keep]:
            del clouds[i]
        return out

    def bridge(self, k: int, p: Prediction) -> None:
        """Nothing registered: the prediction stands, with its own uncertainty."""
        cfg = self.cfg
        self.poses[k] = p.pose
        s_yaw = cfg.imu_yaw_sigma_rad if self.use_heading else 0.05
        self.rel_cov[k] = np.diag([p.sigma_m**2, p.sigma_m**2, max(s_yaw, 1e-3) ** 2])
        if self.wheel_rel is not None:
            self.rel_cov[k] = np.diag(np.square(self.wheel_sig))
        self.matcher[k] = Matcher.PREDICTION.value

    def correct(self, k: int, p: Prediction, res: MatchResult | None) -> None:
        """Step 3 (eq. 12): the scan-matching velocity (world frame) and the height update the
        filter, behind an innovation gate when the IMU informs the prediction."""
        cfg, kf, dt = self.cfg, self.kf, p.dt
        tk0 = time.perf_counter()
        v_xy = cov_v = None
        if res is not None and dt > 0:
            # the displacement gives the mean velocity over the interval; the IMU's mean
            # acceleration moves it to the end of the interval, where the filter stands
            cy, sy = p.cos_yaw, p.sin_yaw
            rx, ry = float(self.rel[k, 0]), float(self.rel[k, 1])
            v_xy = np.array([
                (cy * rx - sy * ry) / dt + 0.5 * dt * p.a_mean_xy[0],
                (sy * rx + cy * ry) / dt + 0.5 * dt * p.a_mean_xy[1],
            ])
            cov_v = p.R_prev @ self.rel_cov[k, :2, :2] @ p.R_prev.T / dt**2 + self.eye2_v
            # innovation gate (with an IMU the prediction is informed): a registration that
            # disagrees grossly with the inertial prediction is kept out of the filter, for a
            # few scans at most so that a diverged filter is still pulled back
            ix, iy = float(v_xy[0] - kf.x[3]), float(v_xy[1] - kf.x[4])
            (s00, s01), (s10, s11) = (kf.P[3:5, 3:5] + cov_v).tolist()
            det = s00 * s11 - s01 * s10
            d2 = (s11 * ix * ix - (s01 + s10) * ix * iy + s00 * iy * iy) / det if det != 0.0 else math.inf
            if p.imu_here and cfg.velocity_gate_chi2 > 0 and d2 > cfg.velocity_gate_chi2 and self.gated < 3:
                v_xy = cov_v = None
                self.gated += 1
            else:
                self.gated = 0
        h_l = self.h_l
        zk = None if h_l is None or not math.isfinite(h_l[k]) else h_l[k]
        kf.update_eq12(zk, v_xy, cov_v, cfg.height_sigma_m)
        if zk is None and self.imu is not None:
            kf.update_velocity_z(0.0, 0.3)  # no height sensor: keep the integrated z bounded
        self.z[k] = kf.position[2]
        self.x_post[k - 1] = kf.x[:6]
        self.timings["kalman_s"] += time.perf_counter() - tk0

    def update_map(self, k: int, matches: np.ndarray) -> None:
        """Step 4: the local tree map takes in scan k's trees (``matches`` those it matched)."""
        tm0 = time.perf_counter()
        f = self.feats[k]
        self.tmap.update(self.poses[k], f.xy_m, self.fvar[k], f.radius_m, matches, k)
        self.timings["matching_s"] += time.perf_counter() - tm0

    # ---- the result ----------------------------------------------------------------------

    def result(self) -> FrontEnd:
        """The keyframes (every ``keyframe_every``-th scan and the last) and the filter's
        states at the IMU rate."""
        stamps, timings, matcher = self.stamps, self.timings, self.matcher
        kf_idx, kposes, krel, kcov, kmatch, kinl, kres, kz, kfeats = _keyframes(
            self.cfg, stamps, self.poses, self.rel, self.rel_cov, matcher, self.inliers, self.resid, self.z, self.feats
        )
        if self.spans is not None:
            st = np.concatenate([stamps[:1], self.spans.t_end_ns])
            sx = np.vstack([self.x0, _states_from_spans(self.spans, self.delta, self.x_start, self.x_post)])
        else:
            st, sx = stamps.copy(), np.vstack([self.x0, self.x_post])
        timings["total_s"] = time.perf_counter() - self.t_start
        counts = {m.value: int(np.sum(matcher == m.value)) for m in Matcher}
        log.info("front-end: %d scans, %d keyframes, matchers %s, %.3f s", self.n, len(kf_idx), counts, timings["total_s"])
        return FrontEnd(
            stamp_ns=stamps[kf_idx],
            scan_index=kf_idx,
            poses=kposes,
            z_m=kz,
            features=kfeats,
            odom_rel=krel,
            odom_cov=kcov,
            matcher=kmatch,
            inliers=kinl,
            residual_m=kres,
            state_stamp_ns=st.astype(np.int64),
            state=sx,
            timings_s=timings,
        )


def wheel_steps(flight: Flight, cfg: FrontendConfig, stamps: np.ndarray) -> np.ndarray | None:
    """``(N-1, 3)`` body-frame motion between consecutive scans from the wheel odometry
    (``Flight.odometry`` interpolated at the scan stamps), or None when it is not used.

    ``frontend.wheel_odometry``: ``auto`` uses it when the log has odometry and no IMU, unless
    the odometry is the log's reference itself (``Flight.odometry_is_reference``, a corrected
    log: using it would score the reference against itself); ``on`` uses it whenever the log has
    it (and refuses a reference); ``off`` never."""
    mode = cfg.wheel_odometry
    if mode not in ("auto", "on", "off"):
        raise ConfigError(f"frontend.wheel_odometry is {mode!r}; use auto, on or off")
    odo = flight.odometry
    if mode == "off" or odo is None or len(odo) < 2:
        return None
    if flight.odometry_is_reference:
        if mode == "on":
            raise ConfigError(
                f"frontend.wheel_odometry is on, but the odometry {odo.topic!r} of this log is its reference "
                "trajectory (a corrected log), not wheel odometry; use auto or off")
        return None
    if mode == "auto" and flight.imu is not None:
        return None
    order = np.argsort(odo.stamp_ns, kind="stable")
    t, p = odo.stamp_ns[order], odo.poses2d[order]
    last = np.append(t[1:] != t[:-1], True)  # of duplicated stamps keep the last
    t, p = t[last], p[last]
    if len(t) < 2:
        return None
    at = geo.interpolate_poses(t, p, np.clip(stamps, t[0], t[-1]))
    return geo.relative(at[:-1], at[1:])


def _sparse_prediction(rel: np.ndarray, k: int, history: int) -> np.ndarray:
    """The predicted step ``(3,)`` to scan ``k`` on a sparse log without IMU or wheel odometry:
    the last step ``rel[k-1]``, its translation stretched to the median length of the last
    ``history`` steps when it is shorter (0: the last step as it is). A log kept by distance
    moves about as far at every scan; a short step (a turn, or a corridor step that came out
    short) predicted as the next would hold the following steps short as well, the search's
    cost of straying from the prediction pulling them to it."""
    last = rel[k - 1].copy()
    if history <= 0 or k < 2:
        return last
    recent = rel[max(k - history, 1):k, :2]
    typical = float(np.median(np.hypot(recent[:, 0], recent[:, 1])))
    length = math.hypot(last[0], last[1])
    if length >= typical:
        return last
    heading = (last[0] / length, last[1] / length) if length > 0.05 else (1.0, 0.0)
    last[0], last[1] = typical * heading[0], typical * heading[1]
    return last


def _use_search(cfg: FrontendConfig, stamps: np.ndarray) -> bool:
    """Whether the ICP fallback searches several initial guesses (``frontend.icp_search``):
    ``auto`` does when the log's median scan period exceeds ``icp_search_period_s``."""
    if cfg.icp_search not in ("auto", "on", "off"):
        raise ConfigError(f"frontend.icp_search is {cfg.icp_search!r}; use auto, on or off")
    if cfg.icp_search != "auto":
        return cfg.icp_search == "on"
    d = np.diff(stamps)
    d = d[d > 0]
    return bool(d.size) and float(np.median(d)) * 1e-9 > cfg.icp_search_period_s


def _height_at(flight: Flight, stamps: np.ndarray) -> np.ndarray | None:
    """Height ``(N,)`` at the scan stamps, interpolated; NaN where no sample is within 0.5 s."""
    h = flight.height
    if h is None or len(h) == 0:
        return None
    t = h.stamp_ns.astype(np.int64)
    out = np.interp((stamps - t[0]).astype(float), (t - t[0]).astype(float), h.height_m.astype(float))
    i = np.searchsorted(t, stamps)
    gap = np.minimum(np.abs(stamps - t[np.clip(i, 0, len(t) - 1)]), np.abs(stamps - t[np.clip(i - 1, 0, len(t) - 1)]))
    out[gap > 500_000_000] = np.nan
    return out


_MATCHER_RANK = {Matcher.FIRST.value: 0, Matcher.FEATURES.value: 1, Matcher.ICP.value: 2, Matcher.PREDICTION.value: 3}


def _keyframes(
    cfg: FrontendConfig, stamps: np.ndarray, poses: np.ndarray, rel: np.ndarray, rel_cov: np.ndarray, matcher: np.ndarray,
    inliers: np.ndarray, resid: np.ndarray, z: np.ndarray, feats: list[TreeFeatures],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[TreeFeatures, ...]]:
    """Keep every ``keyframe_every``-th scan (and the last); compound the edges between them."""
    n = len(stamps)
    every = max(int(cfg.keyframe_every), 1)
    idx = np.arange(0, n, every)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    if every == 1:
        # one keyframe per scan: the edges are the steps themselves (a ⊕ b with a = 0)
        krel = rel[1:].copy()
        krel[:, 2] = np.mod(krel[:, 2] + math.pi, 2 * math.pi) - math.pi
        return (
            idx.astype(np.int64),
            poses.copy(),
            krel,
            rel_cov[1:].copy(),
            np.asarray(matcher, dtype=object).astype(str),
            inliers.astype(np.int32),
            resid.astype(float),
            z.copy(),
            tuple(feats),
        )
    krel, kcov = [], []
    kmatch = [matcher[idx[0]]]
    kinl, kres = [inliers[idx[0]]], [resid[idx[0]]]
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        r_acc, c_acc = np.zeros(3), np.zeros((3, 3))
        for s in range(a + 1, b + 1):
            r_acc, c_acc = compound(r_acc, c_acc, rel[s], rel_cov[s])
        krel.append(r_acc)
        kcov.append(c_acc)
        steps = range(a + 1, b + 1)
        kmatch.append(max((matcher[s] for s in steps), key=_MATCHER_RANK.__getitem__))
        kinl.append(min(inliers[s] for s in steps))
        kres.append(max(resid[s] for s in steps))
    return (
        idx.astype(np.int64),
        poses[idx].copy(),
        np.array(krel).reshape(-1, 3),
        np.array(kcov).reshape(-1, 3, 3),
        np.array(kmatch, dtype=object).astype(str),
        np.array(kinl, dtype=np.int32),
        np.array(kres, dtype=float),
        z[idx].copy(),
        tuple(feats[i] for i in idx),
    )


def compound(a: np.ndarray, cov_a: np.ndarray, b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a ⊕ b`` with first-order covariance (independent ``a``, ``b``; Pose2 convention)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    ja = np.array([[1.0, 0.0, -s * b[0] - c * b[1]], [0.0, 1.0, c * b[0] - s * b[1]], [0.0, 0.0, 1.0]])
    jb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return _compose(a, b), ja @ cov_a @ ja.T + jb @ cov_b @ jb.T


# Scalar SE(2) helpers for the per-scan loop: the same maths as mapreview.geometry on one pose,
# without the array machinery that dominates the cost at this size.

def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    yaw = (a[2] + b[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], yaw])


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    yaw = (b[2] - a[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, yaw])
