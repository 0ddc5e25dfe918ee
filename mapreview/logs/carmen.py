"""CARMEN logs (the classic 2D laser datasets: Intel, ACES, Freiburg 101 …) into a :class:`Flight`.

A CARMEN log is text, one message a line, fields separated by spaces, plain or gzip-compressed
(``.log``, ``.clf``, ``.log.gz``, ``.clf.gz``; recognised by content, whatever the name):

    FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp
    RLASER …same as FLASER, the rear laser…
    ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode
                n r_1 … r_n n_rem rem_1 … rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta
                tv rv forward_safety side_safety turn_axis ipc_timestamp hostname logger_timestamp
    ODOM x y theta tv rv accel ipc_timestamp hostname logger_timestamp
    PARAM name value ipc_timestamp hostname logger_timestamp
    # comment

Roles. The laser (``FLASER``, else ``ROBOTLASER1``, else ``RLASER``; ``logs.scan_topic`` picks
another) is the scan stream; the others are listed with no role, like every other message type
(``NEFF``, ``SYNC``, ``TRUEPOS`` …). Wheel odometry, the ``odometry`` role, comes from the
``ODOM`` lines (or, without them, from the odom fields of the laser lines). The robot pose of the
laser lines is the reference (``truth`` role, used for scoring) when it is a *corrected* pose:

* the laser lines' pose differs from their odom fields → the pose was corrected by a SLAM
  system and the odom fields are raw wheel odometry (usable by the front-end);
* they are equal (or the lines have no odom fields, ``ROBOTLASER1``) → the file is either a
  corrected log (both were overwritten by the SLAM output) or a raw log (both are raw odometry).
  The file name decides: ``corrected`` in it (as in the Radish ``*-corrected.log`` files) makes
  the pose the reference and marks the odometry ``Flight.odometry_is_reference`` (it is the
  same SLAM output: the front-end must not use it and scoring never does); otherwise the poses
  are wheel odometry and there is no reference. ``logs.carmen_poses`` (``auto``, ``reference``,
  ``odometry``) overrides the rule.

Geometry. ``FLASER``/``RLASER`` lines do not carry it; CARMEN's own convention is followed: the
scan starts at -90° (``-fov/2``), the field of view is 180°, and the step is 1° for 180 or 181
beams, 0.5° for 360/361, 0.25° for 400/401 (the last beam of the even counts is left out by the
sensor), else ``fov / (n - 1)``. ``PARAM laser_front_laser_resolution`` (degrees) and
``laser_front_laser_fov`` (degrees) override it (``laser_rear_…`` for the rear laser).
``ROBOTLASER1`` lines carry their own. Maximum range: ``PARAM robot_front_laser_max`` when
given, else 80 m (CARMEN's default for these lines); a reading at or beyond it is a SICK
no-return (81.83/81.91 m) and becomes ``+inf`` (REP-117); a reading ≤ 0 is erroneous (NaN).
The laser offset ``PARAM robot_frontlaser_offset`` (metres forward) gives ``T_body_laser``;
``ROBOTLASER1`` gives it from its laser and robot poses.

Time: the ``ipc_timestamp`` (seconds) → ``int64`` nanoseconds; the logger timestamp is the
"log time" the validator compares it with.

Damage follows the bag readers: a malformed line of a known type is skipped and counted (a
``damaged`` validation issue naming its line numbers); a file in which most lines of known types
are malformed, or in which no laser line is readable, is a :class:`LogError` naming the file, the
first bad line, the problem and the remedy. A truncated ``.gz`` keeps the lines read before the
damage and reports it.
"""

from __future__ import annotations

import dataclasses
import gzip
import logging
import math
import re
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.geometry import quat_from_yaw
from mapreview.logs import frames
from mapreview.logs.validate import StreamRecord, sanitize, validate
from mapreview.types import (
    Flight,
    LaserGeometry,
    PoseStream,
    ScanStream,
    Severity,
    StaticTransform,
    StreamInfo,
    ValidationIssue,
)

log = logging.getLogger(__name__)

GZIP_MAGIC = b"\x1f\x8b"
KEYWORDS = ("FLASER", "RLASER", "ROBOTLASER1", "ROBOTLASER2", "ODOM", "PARAM", "RAWLASER1", "TRUEPOS", "SYNC", "NEFF")
LASERS = ("FLASER", "ROBOTLASER1", "RLASER")  # preference order for the scan role
DEFAULT_MAX_RANGE_M = 80.0  # CARMEN readlog's maximum_range for FLASER/RLASER lines
MSG_PREFIX = "carmen/"
# above this share of malformed lines (of known types) the file is refused rather than repaired
MAX_DAMAGED_SHARE = 0.5
MAX_LISTED_LINES = 5


def _is_carmen_text(text: str) -> bool:
    """True when the first meaningful line looks like a CARMEN message or comment."""
    for line in text.splitlines():
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            return True
        word = s.split(None, 1)[0]
        return word in KEYWORDS
    return False


def sniff(path: Path, head: bytes) -> bool:
    """Whether a file whose first bytes are ``head`` is a CARMEN log (plain or gzip)."""
    if head.startswith(GZIP_MAGIC):
        try:
            with gzip.open(path, "rb") as f:
                head = f.read(4096)
        except (OSError, EOFError, zlib.error):
            return False
    if b"\x00" in head:
        return False
    return _is_carmen_text(head.decode("latin-1"))


def carmen_angle_increment(n: int, fov_rad: float = math.pi) -> float:
    """CARMEN's step between beams for ``n`` readings over ``fov_rad`` (see the module
    docstring): 1° for 180/181 beams, 0.5° for 360/361, 0.25° for 400/401, else fov/(n-1)."""
    if n in (180, 181):
        return math.pi / 180.0
    if n in (360, 361):
        return math.pi / 360.0
    if n in (400, 401):
        return math.pi / 720.0
    return fov_rad / max(n - 1, 1)


# ------------------------------------------------------------------------------------------
# parsing
# ------------------------------------------------------------------------------------------


@dataclass
class _Laser:
    """The lines of one laser message type."""

    name: str
    stamp_ns: list[int] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)
    file_idx: list[int] = field(default_factory=list)
    ranges: list[np.ndarray] = field(default_factory=list)
    remissions: list[np.ndarray | None] = field(default_factory=list)
    pose: list[tuple[float, float, float]] = field(default_factory=list)
    odom: list[tuple[float, float, float]] = field(default_factory=list)  # FLASER/RLASER only
    laser_pose: list[tuple[float, float, float]] = field(default_factory=list)  # ROBOTLASER1 only
    config: list[tuple[float, float, float, float]] = field(default_factory=list)  # start, fov, res, max


@dataclass
class _Parsed:
    lasers: dict[str, _Laser] = field(default_factory=dict)
    odom_stamp_ns: list[int] = field(default_factory=list)
    odom_log_ns: list[int] = field(default_factory=list)
    odom_file_idx: list[int] = field(default_factory=list)
    odom_pose: list[tuple[float, float, float]] = field(default_factory=list)
    params: dict[str, str] = field(default_factory=dict)
    # every message type: count and the stamps of the lines that carry one
    counts: dict[str, int] = field(default_factory=dict)
    stamps: dict[str, list[int]] = field(default_factory=dict)
    damaged: dict[str, list[tuple[Path, int, str]]] = field(default_factory=dict)
    known_lines: int = 0
    notes: list[tuple[str, str]] = field(default_factory=list)


def _ns(s: str) -> int:
    t = float(s)
    if not math.isfinite(t) or t < 0 or t > 9.2e9:
        raise ValueError(f"timestamp {s!r} out of range")
    return int(round(t * 1e9))


def _tail_time(f: list[str]) -> tuple[int, int]:
    """``(ipc_ns, logger_ns)`` from a line's ``ipc_timestamp hostname logger_timestamp`` tail."""
    return _ns(f[-3]), _ns(f[-1])


def _floats(words: list[str]) -> np.ndarray:
    return np.array(words, dtype=float)


def _parse_laser(f: list[str], kind: str, acc: _Laser, si: int) -> None:
    if kind in ("FLASER", "RLASER"):
        n = int(f[1])
        if n <= 0 or len(f) != n + 11:
            raise ValueError(f"{kind} with {n} readings needs {n + 11} fields, the line has {len(f)}")
        r = _floats(f[2:2 + n])
        v = _floats(f[2 + n:8 + n])
        ipc, lg = _tail_time(f)
        acc.pose.append((v[0], v[1], v[2]))
        acc.odom.append((v[3], v[4], v[5]))
        acc.config.append((math.nan, math.nan, math.nan, math.nan))
        rem = None
    else:  # ROBOTLASER1
        head = _floats(f[2:7])  # start_angle fov angular_res max_range accuracy
        n = int(f[8])
        if n <= 0 or len(f) < 9 + n + 1:
            raise ValueError(f"ROBOTLASER1 with {n} readings is cut short ({len(f)} fields)")
        r = _floats(f[9:9 + n])
        m = int(f[9 + n])
        rest = f[10 + n + m:]
        if m < 0 or len(rest) != 14:
            raise ValueError(f"ROBOTLASER1 with {n} readings and {m} remissions needs {24 + n + m} fields, "
                             f"the line has {len(f)}")
        rem = _floats(f[10 + n:10 + n + m]) if m == n else None
        v = _floats(rest[:6])
        ipc, lg = _tail_time(f)
        acc.laser_pose.append((v[0], v[1], v[2]))
        acc.pose.append((v[3], v[4], v[5]))
        acc.config.append((head[0], head[1], head[2], head[3]))
    if not np.all(np.isfinite(v)):
        raise ValueError("pose fields are not finite")
    acc.ranges.append(r)
    acc.remissions.append(rem)
    acc.stamp_ns.append(ipc)
    acc.log_ns.append(lg)
    acc.file_idx.append(si)


def _lines(path: Path, notes: list[tuple[str, str]]) -> Iterator[str]:
    """The lines of a plain or gzip file; a truncated gzip ends with a note, not an error."""
    with path.open("rb") as raw:
        gz = raw.read(2) == GZIP_MAGIC
    opener = gzip.open if gz else open
    try:
        with opener(path, "rt", encoding="latin-1", newline=None) as f:
            yield from f
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        notes.append(("truncated", f"the compressed file ends early ({type(exc).__name__}: {exc}); "
                                   "the lines before the damage are used"))
        log.warning("%s: truncated gzip (%s); the lines before the damage are used", path, exc)


def _parse_file(path: Path, si: int, out: _Parsed) -> None:
    try:
        for lineno, line in enumerate(_lines(path, out.notes), start=1):
            f = line.split()
            if not f or f[0].startswith("#"):
                continue
            kind = f[0]
            out.counts[kind] = out.counts.get(kind, 0) + 1
            try:
                if kind in LASERS:
                    out.known_lines += 1
                    _parse_laser(f, kind, out.lasers.setdefault(kind, _Laser(kind)), si)
                    out.stamps.setdefault(kind, []).append(out.lasers[kind].stamp_ns[-1])
                elif kind == "ODOM":
                    out.known_lines += 1
                    if len(f) != 10:
                        raise ValueError(f"ODOM needs 10 fields, the line has {len(f)}")
                    v = _floats(f[1:4])
                    if not np.all(np.isfinite(v)):
                        raise ValueError("pose fields are not finite")
                    ipc, lg = _tail_time(f)
                    out.odom_pose.append((v[0], v[1], v[2]))
                    out.odom_stamp_ns.append(ipc)
                    out.odom_log_ns.append(lg)
                    out.odom_file_idx.append(si)
                    out.stamps.setdefault(kind, []).append(ipc)
                elif kind == "PARAM":
                    out.known_lines += 1
                    if len(f) < 3:
                        raise ValueError("PARAM needs a name and a value")
                    out.params[f[1]] = f[2]
                else:
                    # another message type: listed; its time when the usual tail is there
                    if len(f) >= 4 and not _number(f[-2]) and _number(f[-3]):
                        out.stamps.setdefault(kind, []).append(_ns(f[-3]))
            except (ValueError, IndexError) as exc:
                out.counts[kind] -= 1
                out.damaged.setdefault(kind, []).append((path, lineno, str(exc)))
    except OSError as exc:
        raise LogError(path, f"cannot read the file ({exc})", "check the path and its permissions") from exc


_NUM = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _number(s: str) -> bool:
    return bool(_NUM.match(s))


# ------------------------------------------------------------------------------------------
# building the Flight
# ------------------------------------------------------------------------------------------


def _param_float(params: dict[str, str], name: str) -> float | None:
    v = params.get(name)
    try:
        x = float(v) if v is not None else None
    except ValueError:
        return None
    return x if x is not None and math.isfinite(x) else None


def _geometry(acc: _Laser, params: dict[str, str], n: int) -> LaserGeometry:
    frame = "rear_laser" if acc.name == "RLASER" else "laser"
    if acc.name == "ROBOTLASER1":
        start, fov, res, rmax = acc.config[0]
        if not (math.isfinite(res) and res > 0):
            res = fov / max(n - 1, 1)
        rmax = rmax if math.isfinite(rmax) and rmax > 0 else DEFAULT_MAX_RANGE_M
        return LaserGeometry(float(start), float(res), n, 0.0, float(rmax), frame)
    side = "rear" if acc.name == "RLASER" else "front"
    fov_deg = _param_float(params, f"laser_{side}_laser_fov")
    fov = math.radians(fov_deg) if fov_deg and fov_deg > 0 else math.pi
    res_deg = _param_float(params, f"laser_{side}_laser_resolution")
    res = math.radians(res_deg) if res_deg and res_deg > 0 else carmen_angle_increment(n, fov)
    rmax = _param_float(params, f"robot_{side}_laser_max") or DEFAULT_MAX_RANGE_M
    return LaserGeometry(-fov / 2.0, res, n, 0.0, float(rmax), frame)


def _pose_stream(topic: str, stamp_ns: np.ndarray, poses: np.ndarray, frame: str = "world") -> PoseStream:
    pos = np.column_stack([poses[:, 0], poses[:, 1], np.zeros(len(poses))])
    return PoseStream(topic, MSG_PREFIX + topic, stamp_ns.astype(np.int64), pos, quat_from_yaw(poses[:, 2]), frame)


def read_carmen(paths: Sequence[Path], config: LogsConfig | None = None) -> Flight:
    """Read one or several CARMEN log files of one run into a :class:`Flight` (see the module
    docstring for roles, geometry and damage). Raises :class:`LogError` naming the file."""
    cfg = config or LogsConfig()
    plist = [Path(p) for p in paths]
    mode = getattr(cfg, "carmen_poses", "auto") or "auto"
    if mode not in ("auto", "reference", "odometry"):
        raise LogError(None, f"unknown logs.carmen_poses {mode!r}", "use auto, reference or odometry")
    parsed = _Parsed()
    for si, p in enumerate(plist):
        _parse_file(p, si, parsed)
    n_damaged = _check_damage(parsed)
    issues: list[ValidationIssue] = []
    scan_name = _scan_laser(parsed, cfg, plist[0] if len(plist) == 1 else None)
    acc = parsed.lasers[scan_name]
    scan, order = _scan_stream(acc, scan_name, parsed.params, issues)
    pose = np.asarray(acc.pose, float)[order]
    truth, odom_stream, odometry_is_reference = _pose_streams(acc, order, pose, parsed, scan, plist, mode, issues)
    T_laser = _laser_offset(cfg, scan, acc, order, pose, parsed.params, issues)
    streams, records = _streams_and_records(parsed, acc, scan_name, truth, odom_stream, plist, issues)
    flight = Flight(
        paths=tuple(plist), scan=scan, truth=truth, odometry=odom_stream, odometry_is_reference=odometry_is_reference,
        T_body_laser=T_laser, streams=tuple(streams),
        size_bytes=int(sum(p.stat().st_size for p in plist)),
    )
    flight, records = sanitize(flight, records, cfg, issues)  # damage never reaches the stages
    report = validate(records, flight.scan, None, cfg, issues, None, extra_skipped=n_damaged)
    return dataclasses.replace(flight, report=report)


def _first(damaged: list[tuple[Path, int, str]]) -> tuple[Path, int, str]:
    return min(damaged, key=lambda d: (str(d[0]), d[1]))


def _check_damage(parsed: _Parsed) -> int:
    """The number of malformed lines; a LogError when they are more than ``MAX_DAMAGED_SHARE``
    of the known lines (the file is not a CARMEN log)."""
    bad = [d for v in parsed.damaged.values() for d in v]
    if parsed.known_lines and len(bad) > MAX_DAMAGED_SHARE * parsed.known_lines:
        p, ln, why = _first(bad)
        raise LogError(p, f"{len(bad)} of {parsed.known_lines} CARMEN lines are malformed (first at line {ln}: {why})",
                       "this does not read as a CARMEN log; check that the file is one and was copied whole")
    return len(bad)


def _scan_laser(parsed: _Parsed, cfg: LogsConfig, where: Path | None) -> str:
    """The laser message type that is the scan: ``logs.scan_topic``, else the first of
    :data:`LASERS` the log holds readable lines of."""
    lasers = {k: v for k, v in parsed.lasers.items() if v.ranges}
    if cfg.scan_topic:
        if cfg.scan_topic not in lasers:
            have = ", ".join(f"{k} ({len(v.ranges)} lines)" for k, v in lasers.items()) or "none"
            raise LogError(where, f"the scan topic {cfg.scan_topic!r} given by --scan-topic / logs.scan_topic is not "
                           "a laser message type of this log", f"pick one of: {have}")
        return cfg.scan_topic
    scan_name = next((k for k in LASERS if k in lasers), None)
    if scan_name is not None:
        return scan_name
    bad_lasers = [d for k in LASERS for d in parsed.damaged.get(k, [])]
    if bad_lasers:
        p, ln, why = _first(bad_lasers)
        raise LogError(p, f"no readable laser line: every laser line is malformed (first at line {ln}: {why})",
                       "check the recording; laser lines are FLASER, RLASER or ROBOTLASER1")
    listed = ", ".join(f"{k} ({c})" for k, c in parsed.counts.items()) or "no messages"
    raise LogError(where, f"no laser lines (FLASER, RLASER or ROBOTLASER1) in the CARMEN log; it holds {listed}",
                   "give the log that holds the laser")


def _scan_stream(acc: _Laser, scan_name: str, params: dict[str, str], issues: list[ValidationIssue]) -> tuple[ScanStream, np.ndarray]:
    """The scans in time order (``order`` into the parsed lines): scans of another beam count
    resampled to the first one's, no-returns as ``+inf``, non-positive ranges as NaN."""
    order = np.argsort(np.asarray(acc.stamp_ns, np.int64), kind="stable")
    n0 = int(acc.ranges[order[0]].size)
    geom = _geometry(acc, params, n0)
    ranges = np.empty((len(order), n0), np.float32)
    changed = 0
    for row, i in enumerate(order):
        r = acc.ranges[i]
        if r.size != n0:
            changed += 1
            r = r[np.rint(np.linspace(0, r.size - 1, n0)).astype(np.int64)]
        ranges[row] = r
    if changed:
        issues.append(ValidationIssue(Severity.WARNING, scan_name, "beam_count_change",
                                      f"{changed} scan(s) have a beam count other than {n0}; resampled to {n0}", changed))
    with np.errstate(invalid="ignore"):
        ranges[ranges >= geom.range_max_m] = np.inf  # SICK no-return (81.83 / 81.91 m)
        ranges[~(ranges > 0)] = np.nan
    rem = None
    if acc.remissions and all(x is not None and x.size == n0 for x in acc.remissions):
        rem = np.asarray([acc.remissions[i] for i in order], np.float32)
    stamps = np.asarray(acc.stamp_ns, np.int64)[order]
    scan = ScanStream(topic=scan_name, msg_type=MSG_PREFIX + scan_name, stamp_ns=stamps, ranges_m=ranges,
                      geometry=geom, intensities=rem)
    return scan, order


def _pose_streams(
    acc: _Laser, order: np.ndarray, pose: np.ndarray, parsed: _Parsed, scan: ScanStream, plist: list[Path], mode: str,
    issues: list[ValidationIssue],
) -> tuple[PoseStream | None, PoseStream | None, bool]:
    """(truth, odometry, odometry_is_reference): the laser lines' poses are the reference of a
    corrected log (``logs.carmen_poses``), the ODOM lines (else the laser lines' odometry) the
    odometry."""
    scan_name, stamps = scan.topic, scan.stamp_ns
    lodom = np.asarray(acc.odom, float)[order] if acc.odom else None
    corrected_name = any("corrected" in p.name.lower() for p in plist)
    differs = lodom is not None and bool(np.any(np.abs(pose - lodom) > 1e-6))
    odom_stream: PoseStream | None
    if parsed.odom_pose:
        oo = np.argsort(np.asarray(parsed.odom_stamp_ns, np.int64), kind="stable")
        odom_stream = _pose_stream("ODOM", np.asarray(parsed.odom_stamp_ns, np.int64)[oo],
                                   np.asarray(parsed.odom_pose, float)[oo], "odom")
    elif lodom is not None:
        odom_stream = _pose_stream(f"{scan_name}.odom", stamps, lodom, "odom")
    else:
        odom_stream = None
    if mode == "reference" or (mode == "auto" and (differs or corrected_name)):
        truth = _pose_stream(f"{scan_name}.pose", stamps, pose)
        # the odometry is the reference itself unless the laser lines show it differs
        odometry_is_reference = not differs
    else:
        truth = None
        odometry_is_reference = False
        if odom_stream is None:
            odom_stream = _pose_stream(f"{scan_name}.pose", stamps, pose, "odom")
    if odometry_is_reference and odom_stream is not None:
        issues.append(ValidationIssue(
            Severity.INFO, odom_stream.topic, "odometry_is_reference",
            "the odometry equals the corrected reference poses (a corrected log): listed, not used by the "
            "front-end, never used for scoring"))
    return truth, odom_stream, odometry_is_reference


def _laser_offset(
    cfg: LogsConfig, scan: ScanStream, acc: _Laser, order: np.ndarray, pose: np.ndarray, params: dict[str, str],
    issues: list[ValidationIssue],
) -> StaticTransform:
    """The laser in the body frame: ``logs.laser_in_body``, else the laser lines' own laser
    pose against the robot's, else the PARAM offsets."""
    body = cfg.body_frame or "base_link"
    frame_id, scan_name = scan.geometry.frame_id, scan.topic
    if cfg.laser_in_body is not None:
        try:
            return frames.from_xyz_yaw(body, frame_id, cfg.laser_in_body)
        except ValueError as exc:
            raise LogError(None, f"config logs.laser_in_body is invalid: {exc}", "give [x, y, z, yaw_rad]") from exc
    if acc.laser_pose:
        lp, rp = np.asarray(acc.laser_pose[order[0]]), pose[0]
        c, s = math.cos(rp[2]), math.sin(rp[2])
        dx, dy = lp[0] - rp[0], lp[1] - rp[1]
        yaw = (lp[2] - rp[2] + math.pi) % (2 * math.pi) - math.pi
        return frames.from_xyz_yaw(body, frame_id, [c * dx + s * dy, -s * dx + c * dy, 0.0, yaw])
    # the front laser sits robot_frontlaser_offset ahead of the centre; the rear one looks
    # backwards, robot_rearlaser_offset behind it
    rear = scan_name == "RLASER"
    side = "rear" if rear else "front"
    off = _param_float(params, f"robot_{side}laser_offset")
    if off is None:
        issues.append(ValidationIssue(Severity.INFO, scan_name, "no_offset",
                                      f"no PARAM robot_{side}laser_offset in the log (or logs.laser_in_body); "
                                      "the laser is assumed at the body origin"))
    x = -(off or 0.0) if rear else (off or 0.0)
    return frames.from_xyz_yaw(body, frame_id, [x, 0.0, 0.0, math.pi if rear else 0.0])


def _streams_and_records(
    parsed: _Parsed, acc: _Laser, scan_name: str, truth: PoseStream | None, odom_stream: PoseStream | None,
    plist: list[Path], issues: list[ValidationIssue],
) -> tuple[list[StreamInfo], list[StreamRecord]]:
    """What the log holds (one StreamInfo per message type, and the derived pose streams), the
    records validation reads, and the damaged lines and notes as issues."""
    roles = {scan_name: "scan"}
    if odom_stream is not None and odom_stream.topic == "ODOM":
        roles["ODOM"] = "odometry"
    streams: list[StreamInfo] = []
    for kind, count in parsed.counts.items():
        st = np.asarray(parsed.stamps.get(kind, []), np.int64)
        streams.append(_info(kind, count, st, roles.get(kind, "")))
    for ps, role in ((truth, "truth"), (odom_stream, "odometry")):
        if ps is not None and ps.topic not in parsed.counts:
            streams.append(_info(ps.topic, len(ps), ps.stamp_ns, role, ps.msg_type))
    records = [StreamRecord(scan_name, MSG_PREFIX + scan_name, "scan", np.asarray(acc.stamp_ns, np.int64),
                            np.asarray(acc.log_ns, np.int64), np.asarray(acc.file_idx, np.int64))]
    if parsed.odom_pose:
        records.append(StreamRecord("ODOM", MSG_PREFIX + "ODOM", "odometry", np.asarray(parsed.odom_stamp_ns, np.int64),
                                    np.asarray(parsed.odom_log_ns, np.int64), np.asarray(parsed.odom_file_idx, np.int64)))
    # damaged lines are reported once, with their line numbers (not again per stream)
    for kind, bad in parsed.damaged.items():
        lines = ", ".join(f"{p.name}:{ln}" for p, ln, _ in bad[:MAX_LISTED_LINES]) + (" …" if len(bad) > MAX_LISTED_LINES else "")
        issues.append(ValidationIssue(Severity.WARNING, kind, "damaged_lines",
                                      f"{len(bad)} malformed line(s) skipped (line {lines}; first: {bad[0][2]})", len(bad)))
    for kind, text in parsed.notes:
        issues.append(ValidationIssue(Severity.WARNING, plist[0].name, kind, text))
    return streams, records


def _info(topic: str, count: int, stamps: np.ndarray, role: str, msg_type: str | None = None) -> StreamInfo:
    stamps = stamps[stamps > 0] if stamps.size else stamps
    first = int(stamps.min()) if stamps.size else 0
    last = int(stamps.max()) if stamps.size else 0
    rate = (stamps.size - 1) / ((last - first) * 1e-9) if stamps.size > 1 and last > first else 0.0
    return StreamInfo(topic, msg_type or MSG_PREFIX + topic, int(count), float(rate), first, last, role)
