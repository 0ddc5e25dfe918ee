"""The log validator: what is wrong with the streams of a flight, as a ValidationReport.

Checks, per role stream: gaps (a step longer than ``gap_factor`` x the median period), header
stamps out of order (within each file, in recording order) or duplicated, clock mismatch between
header stamps and log time, and skipped damaged messages; for the laser the share of invalid
ranges (NaN, +-inf, outside [range_min, range_max]); for the IMU saturated samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapreview.config import LogsConfig
from mapreview.types import ImuStream, ScanStream, Severity, ValidationIssue, ValidationReport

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


def _timing(rec: StreamRecord, cfg: LogsConfig, issues: list[ValidationIssue], stats: dict) -> None:
    s = rec.stamp_ns
    st: dict = {"count": int(s.size), "role": rec.role, "skipped": int(rec.skipped)}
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


def _ranges(scan: ScanStream, issues: list[ValidationIssue], stats: dict) -> None:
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


def _saturation(imu: ImuStream, cfg: LogsConfig, issues: list[ValidationIssue], stats: dict) -> None:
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
    stats: dict = {"streams": {}}
    for rec in records:
        _timing(rec, cfg, out, stats)
    _ranges(scan, out, stats)
    if imu is not None and len(imu):
        _saturation(imu, cfg, out, stats)
    if fast_fail:
        stats["slow_path_messages"] = dict(fast_fail)
    skipped = sum(r.skipped for r in records) + extra_skipped
    return ValidationReport(issues=tuple(out), stats=stats, skipped_messages=int(skipped))
