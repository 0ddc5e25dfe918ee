"""The log validator: what is wrong with the streams of a flight, as a ValidationReport.

Checks, per role stream: gaps (a step longer than ``gap_factor`` x the median period), header
stamps out of order (within each file, in recording order) or duplicated, clock mismatch between
header stamps and log time, and skipped damaged messages; for the laser the share of invalid
ranges (NaN, +-inf, outside [range_min, range_max]); for the IMU saturated samples.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.types import (
    Flight,
    HeightSource,
    ImuStream,
    PoseStream,
    ScanStream,
    Severity,
    TreeMap,
    ValidationIssue,
    ValidationReport,
)

# above these shares the invalid ranges are a warning rather than information
INVALID_WARN_SHARE = 0.5


@dataclass(frozen=True)
class StreamRecord:
    """One role stream in recording order: ``stamp_ns`` (timeline), ``log_ns`` (receive time)
    and ``file_idx`` are ``(N,)``; ``skipped`` damaged messages."""

    topic: str
    msg_type: str
    role: str
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    file_idx: np.ndarray
    skipped: int = 0


def _timing(rec: StreamRecord, cfg: LogsConfig, issues: list[ValidationIssue], stats: dict[str, Any]) -> None:
    s = rec.stamp_ns
    st: dict[str, Any] = {"count": int(s.size), "role": rec.role, "skipped": int(rec.skipped)}
    stats["streams"][rec.topic] = st
    if rec.skipped:
        issues.append(ValidationIssue(Severity.WARNING, rec.topic, "damaged",
                                      f"{rec.skipped} damaged message(s) skipped", rec.skipped))
    if s.size < 2:
        return
    # out of order: a stamp earlier than its predecessor in the same file, in recording order
    same_file = rec.file_idx[1:] == rec.file_idx[:-1]
    back = int(np.count_nonzero((np.diff(s) < 0) & same_file))
    if back:
        issues.append(ValidationIssue(Severity.WARNING, rec.topic, "out_of_order",
                                      f"{back} stamp(s) earlier than the previous message (sorted on read)", back))
    srt = np.sort(s)
    d = np.diff(srt)
    dup = int(np.count_nonzero(d == 0))
    if dup:
        issues.append(ValidationIssue(Severity.WARNING, rec.topic, "duplicate",
                                      f"{dup} duplicated stamp(s)", dup))
    pos = d[d > 0]
    if pos.size:
        med = float(np.median(pos))
        gaps = d > cfg.gap_factor * med
        n_gaps = int(np.count_nonzero(gaps))
        st.update(median_period_s=med * 1e-9, rate_hz=1e9 / med, max_step_s=float(d.max()) * 1e-9)
        if n_gaps:
            issues.append(ValidationIssue(
                Severity.WARNING, rec.topic, "gap",
                f"{n_gaps} gap(s) longer than {cfg.gap_factor:g} x the median period {med * 1e-9:.4f} s "
                f"(longest {float(d.max()) * 1e-9:.3f} s)", n_gaps))
        st["gaps"] = n_gaps
    off = (rec.stamp_ns - rec.log_ns) * 1e-9
    st["clock_offset_median_s"] = float(np.median(off))
    bad = int(np.count_nonzero(np.abs(off) > cfg.clock_mismatch_s))
    if bad:
        issues.append(ValidationIssue(
            Severity.WARNING, rec.topic, "clock_mismatch",
            f"{bad} message(s) whose header stamp differs from log time by more than {cfg.clock_mismatch_s:g} s "
            f"(median offset {np.median(off):+.3f} s)", bad))


def _ranges(scan: ScanStream, issues: list[ValidationIssue], stats: dict[str, Any]) -> None:
    r = scan.ranges_m
    total = r.size
    if total == 0:
        return
    nan = np.isnan(r)
    inf = np.isinf(r)
    g = scan.geometry
    with np.errstate(invalid="ignore"):
        out = ~nan & ~inf & ((r < g.range_min_m) | (r > g.range_max_m))
    n_nan, n_inf, n_out = int(nan.sum()), int(inf.sum()), int(out.sum())
    share = (n_nan + n_inf + n_out) / total
    stats.update(
        invalid_range_share=share,
        nan_range_share=n_nan / total,
        inf_range_share=n_inf / total,
        out_of_limits_range_share=n_out / total,
    )
    if n_nan + n_inf + n_out:
        sev = Severity.WARNING if share > INVALID_WARN_SHARE else Severity.INFO
        issues.append(ValidationIssue(
            sev, scan.topic, "invalid_ranges",
            f"{100 * share:.1f}% of ranges invalid (NaN {n_nan}, ±inf i.e. no return {n_inf}, outside "
            f"[{g.range_min_m:g}, {g.range_max_m:g}] m {n_out})", n_nan + n_inf + n_out))


def _saturation(imu: ImuStream, cfg: LogsConfig, issues: list[ValidationIssue], stats: dict[str, Any]) -> None:
    a = np.abs(imu.specific_force_mps2) >= cfg.accel_saturation_mps2
    w = np.abs(imu.angular_velocity_radps) >= cfg.gyro_saturation_radps
    na, nw = int(a.any(axis=1).sum()), int(w.any(axis=1).sum())
    stats.update(imu_accel_saturated=na, imu_gyro_saturated=nw)
    if na:
        issues.append(ValidationIssue(Severity.WARNING, imu.topic, "imu_saturation",
                                      f"{na} sample(s) with specific force at or above {cfg.accel_saturation_mps2:g} m/s^2", na))
    if nw:
        issues.append(ValidationIssue(Severity.WARNING, imu.topic, "imu_saturation",
                                      f"{nw} sample(s) with angular rate at or above {cfg.gyro_saturation_radps:g} rad/s", nw))
    nonfinite = int((~np.isfinite(imu.specific_force_mps2).all(axis=1) | ~np.isfinite(imu.angular_velocity_radps).all(axis=1)).sum())
    if nonfinite:
        issues.append(ValidationIssue(Severity.WARNING, imu.topic, "imu_nonfinite",
                                      f"{nonfinite} sample(s) with NaN or inf values", nonfinite))


def validate(records: list[StreamRecord], scan: ScanStream, imu: ImuStream | None, cfg: LogsConfig,
             issues: list[ValidationIssue] | None = None, fast_fail: dict[str, int] | None = None,
             extra_skipped: int = 0) -> ValidationReport:
    """Check the role streams of a flight; ``issues`` found while building are kept first;
    ``extra_skipped`` counts damaged messages of the other topics."""
    out = list(issues or [])
    stats: dict[str, Any] = {"streams": {}}
    for rec in records:
        _timing(rec, cfg, out, stats)
    _ranges(scan, out, stats)
    if imu is not None and len(imu):
        _saturation(imu, cfg, out, stats)
    if fast_fail:
        stats["slow_path_messages"] = dict(fast_fail)
    skipped = sum(r.skipped for r in records) + extra_skipped
    return ValidationReport(issues=tuple(out), stats=stats, skipped_messages=int(skipped))


# ------------------------------------------------------------------------------------------
# dropping what no sensor measured: damage (a flipped byte), not data
# ------------------------------------------------------------------------------------------

# IMU samples beyond this factor of the saturation limits cannot come from the sensor
ABSURD_IMU_FACTOR = 4.0
MAX_POSITION_M = 1e6  # ground-truth / reference positions farther from the origin
POSITION_JUMP_M = 100.0  # ... or this far from the running median of their neighbours
MAX_HEIGHT_M = 1e4
MAX_TREE_RADIUS_M = 10.0
QUAT_NORM_TOL = 0.1  # |‖q‖ - 1| beyond this: not an orientation
# a header stamp whose offset to the log time differs from its neighbours' by more than this
STAMP_JUMP_S = 5.0
# a few samples (at most ISLAND_MAX_SHARE of the stream, or 3) separated from the rest of
# their stream by more than ISLAND_GAP_S and 1000 median periods
ISLAND_GAP_S = 60.0
ISLAND_MAX_SHARE = 0.01
NEIGHBOURS = 101  # running-median window (samples)


def _stamp_outliers(rec: StreamRecord, n: int) -> np.ndarray:
    """``(n,)`` in timeline (sorted) order: stamps far from their neighbours'."""
    if rec.stamp_ns.size != n or n < 3:
        return np.zeros(n, bool)
    order = np.argsort(rec.stamp_ns, kind="stable")
    bad = np.zeros(n, bool)
    off = rec.stamp_ns.astype(np.float64) - rec.log_ns.astype(np.float64)  # float: no int64 wrap
    if np.any(off != 0):
        from scipy.ndimage import median_filter

        for f in np.unique(rec.file_idx):  # each file of a flight may have its recorder's clock
            idx = np.flatnonzero(rec.file_idx == f)
            if idx.size >= 3:
                size = min(NEIGHBOURS, idx.size if idx.size % 2 else idx.size - 1)
                local = median_filter(off[idx], size=size, mode="mirror")
                bad[idx] = np.abs(off[idx] - local) > STAMP_JUMP_S * 1e9
    bad = bad[order]
    s = rec.stamp_ns[order].astype(np.float64)
    idx = np.flatnonzero(~bad)
    if idx.size >= 3:
        d = np.diff(s[idx])
        pos = d[d > 0]
        period = float(np.median(pos)) if pos.size else 0.0
        cut = np.flatnonzero(d > max(ISLAND_GAP_S * 1e9, 1000.0 * period))
        if cut.size:
            bounds = np.concatenate([[0], cut + 1, [idx.size]])
            sizes = np.diff(bounds)
            small = max(3, int(ISLAND_MAX_SHARE * n))
            main = int(np.argmax(sizes))
            for k in range(sizes.size):
                if k != main and sizes[k] <= small < sizes[main] // 2:
                    bad[idx[bounds[k]:bounds[k + 1]]] = True
    return bad


def _finding(issues: list[ValidationIssue], stream: str, kind: str, n: int, what: str) -> None:
    if n:
        issues.append(ValidationIssue(Severity.WARNING, stream, kind, f"{n} {what} dropped", n))


def _pose_values_bad(p: PoseStream) -> np.ndarray:
    pos, q = np.asarray(p.position_m, float), np.asarray(p.orientation_xyzw, float)
    with np.errstate(invalid="ignore", over="ignore"):
        bad = ~np.isfinite(pos).all(axis=1) | (np.abs(pos) > MAX_POSITION_M).any(axis=1)
        qn = np.linalg.norm(np.nan_to_num(q, nan=0.0, posinf=1e300, neginf=1e300), axis=1)
        q_bad = ~np.isfinite(q).all(axis=1) | (np.abs(qn - 1.0) > QUAT_NORM_TOL)
        if q_bad.mean() < 0.1:  # a stream with orientations: a broken one is damage
            bad |= q_bad
        good = np.flatnonzero(~bad)
        if good.size >= 5:
            from scipy.ndimage import median_filter

            med = median_filter(pos[good], size=(5, 1), mode="nearest")
            jump = np.linalg.norm(pos[good] - med, axis=1) > POSITION_JUMP_M
            bad[good[jump]] = True
    return bad


def _take(obj: Any, keep: np.ndarray, fields: tuple[str, ...]) -> Any:
    return dataclasses.replace(obj, **{f: getattr(obj, f)[keep] for f in fields})


def sanitize(flight: Flight, records: list[StreamRecord], cfg: LogsConfig,
             issues: list[ValidationIssue]) -> tuple[Flight, list[StreamRecord]]:
    """Drop the samples that no sensor measured — non-finite or absurd values (IMU beyond
    ``ABSURD_IMU_FACTOR`` x its saturation limits, positions beyond ``MAX_POSITION_M`` or jumping
    ``POSITION_JUMP_M`` off their neighbours, broken quaternions), header stamps far from their
    neighbours — before they reach the front-end and the solvers. Each kind is a finding in
    ``issues``; ``records`` lose the same samples so that the timing checks see the clean
    streams. Raises LogError when no usable laser scans remain."""
    c = _Cleaning(flight, records, cfg, issues)
    c.scan()
    c.imu()
    c.height()
    c.poses()
    c.trees()
    return c.result()


class _Cleaning:
    """One :func:`sanitize` run: each stream's method adds its findings to ``issues``, its
    cleaned stream to ``changes`` and the samples it keeps to ``keep_rec`` (for the records)."""

    def __init__(self, flight: Flight, records: list[StreamRecord], cfg: LogsConfig, issues: list[ValidationIssue]) -> None:
        self.flight, self.records, self.cfg, self.issues = flight, records, cfg, issues
        self.by_topic = {r.topic: r for r in records}
        self.keep_rec: dict[str, np.ndarray] = {}
        self.changes: dict[str, Any] = {}

    def stamps_bad(self, topic: str, n: int) -> np.ndarray:
        rec = self.by_topic.get(topic)
        return _stamp_outliers(rec, n) if rec is not None else np.zeros(n, bool)

    def note_keep(self, topic: str, keep: np.ndarray) -> None:
        """The stream's kept samples (in stamp order) as a mask over its record (log order)."""
        rec = self.by_topic.get(topic)
        if rec is not None and rec.stamp_ns.size == keep.size and not keep.all():
            order = np.argsort(rec.stamp_ns, kind="stable")
            k = np.empty_like(keep)
            k[order] = keep
            self.keep_rec[topic] = k

    def scan(self) -> None:
        """Scans with outlying stamps; a LogError when fewer than two remain."""
        flight, issues = self.flight, self.issues
        scan = flight.scan
        nan = np.isnan(scan.ranges_m)
        if nan.any() and scan.ranges_m.flags.writeable:
            scan.ranges_m[nan] = np.nan  # flipped bits can make signalling NaNs, which warn when cast
        bad_t = self.stamps_bad(scan.topic, len(scan))
        _finding(issues, scan.topic, "stamp_outlier", int(bad_t.sum()), "scan(s) whose stamp is far from their neighbours'")
        if bad_t.any():
            keep = ~bad_t
            self.changes["scan"] = _take(scan, keep, ("stamp_ns", "ranges_m") + (("intensities",) if scan.intensities is not None else ()))
            self.note_keep(scan.topic, keep)
        if len(self.changes.get("scan", scan)) < 2:
            where = flight.paths[0] if len(flight.paths) == 1 else None
            raise LogError(where, f"the laser topic {scan.topic} has fewer than 2 usable scans after dropping damaged ones",
                           "check the recording, or pick another laser topic with --scan-topic")

    def imu(self) -> None:
        """IMU samples that are non-finite or absurd or have outlying stamps; a few broken
        orientations become unknown."""
        imu, cfg, issues, changes = self.flight.imu, self.cfg, self.issues, self.changes
        if imu is None or not len(imu):
            return
        f, w = imu.specific_force_mps2, imu.angular_velocity_radps
        with np.errstate(invalid="ignore"):
            bad_v = (~np.isfinite(f).all(axis=1) | ~np.isfinite(w).all(axis=1)
                     | (np.abs(f) > ABSURD_IMU_FACTOR * cfg.accel_saturation_mps2).any(axis=1)
                     | (np.abs(w) > ABSURD_IMU_FACTOR * cfg.gyro_saturation_radps).any(axis=1))
        bad_t = self.stamps_bad(imu.topic, len(imu)) & ~bad_v
        _finding(issues, imu.topic, "imu_absurd", int(bad_v.sum()),
                 f"IMU sample(s) with NaN, inf or values beyond {ABSURD_IMU_FACTOR:g} x the saturation limits")
        _finding(issues, imu.topic, "stamp_outlier", int(bad_t.sum()), "IMU sample(s) whose stamp is far from their neighbours'")
        q = imu.orientation_xyzw
        with np.errstate(over="ignore", invalid="ignore"):
            qn = np.linalg.norm(np.nan_to_num(q, nan=1.0, posinf=1e300, neginf=1e300), axis=1)
        q_bad = np.isfinite(q).all(axis=1) & (np.abs(qn - 1.0) > QUAT_NORM_TOL)
        if q_bad.any() and q_bad.mean() < 0.1:  # a few broken orientations: unknown there
            q = q.copy()
            q[q_bad] = np.nan
            n_q = int(q_bad.sum())
            issues.append(ValidationIssue(Severity.WARNING, imu.topic, "imu_orientation_invalid",
                                          f"{n_q} IMU orientation(s) that are no unit quaternion treated as missing", n_q))
            imu = dataclasses.replace(imu, orientation_xyzw=q)
            changes["imu"] = imu
        keep = ~(bad_v | bad_t)
        if not keep.all():
            changes["imu"] = _take(imu, keep, ("stamp_ns", "orientation_xyzw", "angular_velocity_radps", "specific_force_mps2"))
            self.note_keep(imu.topic, keep)
            if not keep.any():
                changes["imu"] = None
                _finding(issues, imu.topic, "imu_unusable", 1, "IMU stream (no usable sample left)")

    def height(self) -> None:
        """Height samples that are NaN or absurd or have outlying stamps (a range sensor's ±inf
        is no return: dropped, noted)."""
        height, issues = self.flight.height, self.issues
        if height is None or not len(height):
            return
        h = np.asarray(height.height_m, float)
        with np.errstate(invalid="ignore"):
            bad_v = ~np.isfinite(h) | (np.abs(h) > MAX_HEIGHT_M)
        bad_t = self.stamps_bad(height.topic, len(height)) & ~bad_v
        n_inf = int(np.count_nonzero(np.isinf(h))) if height.source == HeightSource.RANGE else 0
        if n_inf:  # REP-117: a range sensor's ±inf is "no return", not damage
            issues.append(ValidationIssue(Severity.INFO, height.topic, "height_no_return",
                                          f"{n_inf} height sample(s) without a return dropped", n_inf))
        _finding(issues, height.topic, "height_absurd", int(bad_v.sum()) - n_inf,
                 f"height sample(s) that are NaN or beyond {MAX_HEIGHT_M:g} m")
        _finding(issues, height.topic, "stamp_outlier", int(bad_t.sum()), "height sample(s) whose stamp is far from their neighbours'")
        keep = ~(bad_v | bad_t)
        if not keep.all():
            self.changes["height"] = _take(height, keep, ("stamp_ns", "height_m")) if keep.any() else None
            self.note_keep(height.topic, keep)

    def poses(self) -> None:
        """Truth and reference poses that are absurd (and truth poses with outlying stamps)."""
        for role in ("truth", "reference"):
            p = getattr(self.flight, role)
            if p is None or not len(p):
                continue
            bad_v = _pose_values_bad(p)
            bad_t = (self.stamps_bad(p.topic, len(p)) if role == "truth" else np.zeros(len(p), bool)) & ~bad_v
            _finding(self.issues, p.topic, "pose_absurd", int(bad_v.sum()),
                     f"{role} pose(s) with NaN, inf, positions beyond {MAX_POSITION_M:g} m or "
                     f"{POSITION_JUMP_M:g} m off their neighbours, or broken quaternions")
            _finding(self.issues, p.topic, "stamp_outlier", int(bad_t.sum()), f"{role} pose(s) whose stamp is far from their neighbours'")
            keep = ~(bad_v | bad_t)
            if not keep.all():
                self.changes[role] = _take(p, keep, ("stamp_ns", "position_m", "orientation_xyzw")) if keep.sum() >= 2 else None
                if role == "truth":
                    self.note_keep(p.topic, keep)

    def trees(self) -> None:
        """Ground-truth trees with a non-finite or absurd position or radius."""
        trees = self.flight.truth_trees
        if trees is None or not len(trees):
            return
        xy, r = np.asarray(trees.xy_m, float), np.asarray(trees.radius_m, float)
        with np.errstate(invalid="ignore"):
            keep = (np.isfinite(xy).all(axis=1) & (np.abs(xy) <= MAX_POSITION_M).all(axis=1)
                    & np.isfinite(r) & (r > 0) & (r <= MAX_TREE_RADIUS_M))
        _finding(self.issues, "truth_trees", "tree_absurd", int((~keep).sum()),
                 "ground-truth tree(s) with NaN, inf or absurd position or radius")
        if not keep.all():
            self.changes["truth_trees"] = TreeMap(xy[keep], r[keep]) if keep.any() else None

    def result(self) -> tuple[Flight, list[StreamRecord]]:
        records = self.records
        if self.keep_rec:
            records = [dataclasses.replace(r, stamp_ns=r.stamp_ns[k], log_ns=r.log_ns[k], file_idx=r.file_idx[k])
                       if (k := self.keep_rec.get(r.topic)) is not None else r for r in records]
        return (dataclasses.replace(self.flight, **self.changes) if self.changes else self.flight), records
