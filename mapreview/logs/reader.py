"""``open_flight``: read one flight (one or several log files) into a :class:`Flight`.

Streams are found by message type, whatever their topic names (see ``ROLE_TYPES``); the
configuration picks a topic when a role has several. Messages are read once, in file order;
the bulky ones (scans, IMU) are decoded from their bytes with numpy (:mod:`.decode`), the others
through the rosbags typestore. A message that cannot be decoded is skipped and counted; a
container that cannot be opened or read is a :class:`LogError`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.logs import decode, frames
from mapreview.logs.carmen import read_carmen
from mapreview.logs.sources import Channel, Source, detect_kind, open_source
from mapreview.logs.validate import StreamRecord, sanitize, validate
from mapreview.types import (
    Flight,
    HeightSource,
    HeightStream,
    ImuStream,
    LaserGeometry,
    PoseStream,
    ScanChoice,
    ScanStream,
    Severity,
    StaticTransform,
    StreamInfo,
    TreeMap,
    ValidationIssue,
)

log = logging.getLogger(__name__)

LASERSCAN = "sensor_msgs/msg/LaserScan"
MULTIECHO = "sensor_msgs/msg/MultiEchoLaserScan"
IMU = "sensor_msgs/msg/Imu"
RANGE = "sensor_msgs/msg/Range"
PRESSURE = "sensor_msgs/msg/FluidPressure"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM = "geometry_msgs/msg/TransformStamped"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
MARKERS = "visualization_msgs/msg/MarkerArray"
PATH = "nav_msgs/msg/Path"

POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV, TRANSFORM)
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "scan": (LASERSCAN, MULTIECHO),
    "imu": (IMU,),
    "height": (RANGE, PRESSURE),
    "truth": POSE_TYPES,
    "truth_trees": (MARKERS,),
    "reference": (PATH,),
}
OPTION = {
    "scan": ("--scan-topic", "logs.scan_topic"),
    "imu": ("--imu-topic", "logs.imu_topic"),
    "height": ("--height-topic", "logs.height_topic"),
    "truth": ("--truth-topic", "logs.truth_topic"),
}
# name hints that rank ground-truth candidates (a log often also has estimates or other agents)
TRUTH_HINTS = (("ground_truth", 3), ("groundtruth", 3), ("truth", 3), ("/gt", 3), ("mocap", 2),
               ("vicon", 2), ("optitrack", 2), ("ego", 2))
# the default laser when a log has several (README "Reading a flight log"): words of the topic
# name that say horizontal/front against vertical/rear/tilted, then the mounting from
# /tf_static (a scan plane tilted more than LEVEL_TILT_DEG from level loses), then the count
LEVEL_WORDS = frozenset({"horizontal", "horiz", "front", "scan", "base"})
TILTED_WORDS = frozenset({"vertical", "vert", "rear", "back", "tilt", "tilted", "up", "down"})
LEVEL_TILT_DEG = 45.0
INT64_END = 2**63
CYLINDER = 3  # visualization_msgs/Marker.CYLINDER
MARKER_ADD = 0
G0_STD = 9.80665
# International barometric formula (troposphere): h = T0/L * (1 - (p/p0)^(R*L/(g*M)))
BARO_SCALE_M = 44330.77
BARO_EXPONENT = 0.190263
BARO_REF_SAMPLES = 10


@dataclass
class _Topic:
    """A topic across the files of a flight."""

    name: str
    msgtype: str
    count: int
    channels: list[tuple[int, Channel]] = field(default_factory=list)  # (source index, channel)
    count_unknown: bool = False

    @property
    def decodable(self) -> bool:
        return any(c.decodable for _, c in self.channels)


@dataclass
class _Acc:
    """What is collected for one topic while reading."""

    role: str
    log_ns: list[int] = field(default_factory=list)
    stamp_ns: list[int] = field(default_factory=list)
    file_idx: list[int] = field(default_factory=list)
    items: list[Any] = field(default_factory=list)
    skipped: int = 0
    fast_fail: int = 0
    frame_id: str = ""
    last: Any = None
    sample_log_ns: list[int] = field(default_factory=list)  # truth from /tf: log time per sample
    sample_file_idx: list[int] = field(default_factory=list)


def _as_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        return [Path(paths)]
    out = [Path(p) for p in paths]
    if not out:
        raise LogError(None, "no log file given", "pass at least one .bag, .mcap, .db3 or ROS2 bag folder")
    return out


def open_flight(
    paths: str | Path | Sequence[str | Path],
    config: LogsConfig | None = None,
    *,
    progress: bool = False,
    lenient: bool = False,
) -> Flight:
    """Read the log file(s) of one flight into a :class:`Flight` on one timeline.

    ``paths``: one path or several files of the same flight (their streams are merged and
    sorted by time). ``progress`` shows a tqdm bar on stderr. Raises :class:`LogError` (naming
    the file, the problem and what to do) for anything that cannot be read.

    A log with several laser topics gets one by the rule of :func:`_choose_scan`
    (``Flight.scan_choice`` says which and why). Several IMU, height or ground-truth topics that
    no rule settles are an error naming the option to choose one, unless ``lenient`` (for
    describing a log, ``mapreview info``): then the role is left empty and the report says
    which option to pass.
    """
    cfg = config or LogsConfig()
    if cfg.echo not in ("first", "strongest", "last"):
        raise LogError(None, f"unknown echo choice {cfg.echo!r}", "use first, strongest or last (--echo)")
    plist = _as_paths(paths)
    kinds = [detect_kind(p) for p in plist]
    if "carmen" in kinds:
        if any(k != "carmen" for k in kinds):
            raise _flight_error(plist, "CARMEN logs cannot be merged with bag or MCAP files",
                                "open the CARMEN log on its own")
        return read_carmen(plist, cfg)
    sources: list[Source] = []
    try:
        for p in plist:
            sources.append(open_source(p))
        topics = _inventory(sources)
        if not any(t.count != 0 or t.count_unknown for t in topics.values()):
            raise _flight_error(plist, "the log holds no messages", "record the flight again or pick another file")
        plan, scan_choice, plan_issues = _plan(topics, cfg, plist, sources, lenient)
        accs = _read(sources, topics, plan, cfg, progress)
    finally:
        for s in sources:
            s.close()
    flight = _build(plist, sources, topics, plan, accs, cfg, scan_choice, plan_issues)
    return dataclasses.replace(flight, scan_choice=scan_choice) if scan_choice is not None else flight


# ------------------------------------------------------------------------------------------
# which topic plays which role
# ------------------------------------------------------------------------------------------


def _inventory(sources: list[Source]) -> dict[str, _Topic]:
    topics: dict[str, _Topic] = {}
    for si, src in enumerate(sources):
        for ch in src.channels:
            t = topics.get(ch.topic)
            if t is None:
                t = topics[ch.topic] = _Topic(ch.topic, ch.msgtype, 0)
            if ch.msgtype != t.msgtype:
                log.warning("%s: topic %s has type %s here but %s elsewhere; ignored in this file",
                            src.path, ch.topic, ch.msgtype, t.msgtype)
                continue
            t.channels.append((si, ch))
            if ch.count >= 0:
                t.count += ch.count
            else:
                t.count_unknown = True  # e.g. an MCAP without statistics
    return topics


def _choices(cands: list[_Topic]) -> str:
    return ", ".join(f"{t.name} ({t.msgtype.split('/')[-1]}, {t.count} msgs)" for t in cands)


def _flight_error(paths: list[Path], problem: str, remedy: str) -> LogError:
    """A LogError about the whole flight: names its file, or all of its files."""
    if len(paths) == 1:
        return LogError(paths[0], problem, remedy)
    return LogError(None, f"{', '.join(str(p) for p in paths)}: {problem}", remedy)


def _plan(topics: dict[str, _Topic], cfg: LogsConfig, paths: list[Path], sources: list[Source] | None = None,
          lenient: bool = False) -> tuple[dict[str, str], ScanChoice | None, list[ValidationIssue]]:
    """topic name -> role ("scan", "imu", "height", "height_pose", "truth", "truth_tf",
    "truth_trees", "reference", "tf_static"); how the laser was chosen when there are several;
    the roles left empty because ``lenient`` (as issues)."""
    p = _Planner(topics, cfg, paths, lenient)
    scan_choice = p.scan(sources or [])
    p.sensors()
    p.truth()
    p.extras()
    return p.plan, scan_choice, p.issues


class _Planner:
    """One :func:`_plan`: each step assigns roles to topics in ``plan``."""

    def __init__(self, topics: dict[str, _Topic], cfg: LogsConfig, paths: list[Path], lenient: bool) -> None:
        self.topics, self.cfg, self.paths, self.lenient = topics, cfg, paths, lenient
        self.plan: dict[str, str] = {}
        self.issues: list[ValidationIssue] = []
        self.by_type: dict[str, list[_Topic]] = {}
        for t in topics.values():
            self.by_type.setdefault(t.msgtype, []).append(t)

    def cands(self, role: str) -> list[_Topic]:
        return [t for ty in ROLE_TYPES[role] for t in self.by_type.get(ty, []) if t.decodable]

    def configured(self, role: str, name: str | None, allowed: tuple[str, ...]) -> _Topic | None:
        """The topic the config names for ``role`` (None when it names none); an error when it
        is not in the log or not of an ``allowed`` type."""
        if not name:
            return None
        t = self.topics.get(name)
        flag, key = OPTION[role]
        if t is None:
            listed = _choices(self.cands(role)) or "none"
            raise _flight_error(self.paths, f"the {role} topic {name!r} given by {flag} / {key} is not in the log",
                                f"pick one of: {listed}")
        if t.msgtype not in allowed:
            raise _flight_error(self.paths, f"topic {name!r} is a {t.msgtype}, not a {role} type ({', '.join(allowed)})",
                                f"pick another topic with {flag} / {key}")
        return t

    def single(self, role: str, name: str | None) -> _Topic | None:
        """The configured topic, else the only candidate; several are an error (a warning and
        none when lenient)."""
        allowed = ROLE_TYPES[role] + (POSE_TYPES if role == "height" else ())
        chosen = self.configured(role, name, allowed)
        if chosen is not None:
            return chosen
        c = self.cands(role)
        if len(c) > 1:
            flag, key = OPTION[role]
            if self.lenient:
                self.issues.append(ValidationIssue(Severity.WARNING, role, "several_topics",
                                                   f"several {role} topics, none used: {_choices(c)}; "
                                                   f"choose one with {flag} TOPIC"))
                return None
            raise _flight_error(self.paths, f"several {role} topics: {_choices(c)}",
                                f"choose one with {flag} TOPIC (or `{key}` in the config file)")
        return c[0] if c else None

    def scan(self, sources: list[Source]) -> ScanChoice | None:
        """The laser: configured, the only one, or chosen among several (:func:`_choose_scan`)."""
        lasers = self.cands("scan")
        scan = self.configured("scan", self.cfg.scan_topic, ROLE_TYPES["scan"])
        scan_choice = None
        if len(lasers) > 1:
            scan, scan_choice = _choose_scan(lasers, scan, self.cfg, sources)
            log.info("%s", scan_choice.reason)
        elif scan is None and lasers:
            scan = lasers[0]
        if scan is None:
            listed = ", ".join(f"{t.name} ({t.msgtype})" for t in self.topics.values()) or "no topics"
            raise _flight_error(self.paths, f"no laser stream (LaserScan or MultiEchoLaserScan) in the log; it holds {listed}",
                                "record the laser, or give the file that holds it together with this one")
        self.plan[scan.name] = "scan"
        return scan_choice

    def sensors(self) -> None:
        """The IMU and the height (a height sensor, or a pose topic's z)."""
        for role in ("imu", "height"):
            t = self.single(role, getattr(self.cfg, f"{role}_topic"))
            if t is not None:
                self.plan[t.name] = "height_pose" if role == "height" and t.msgtype in POSE_TYPES else role

    def truth(self) -> None:
        """The ground truth: configured, the only pose topic left, the one whose name says so
        best (:data:`TRUTH_HINTS`), else a ``/tf`` that carries the body frame; and tf_static."""
        plan = self.plan
        truth = self.configured("truth", self.cfg.truth_topic, POSE_TYPES + (TFMESSAGE,))
        if truth is None:
            c = [t for t in self.cands("truth") if t.name not in plan]
            if len(c) > 1:
                def score(t: _Topic) -> int:
                    name = t.name.lower()
                    return max((s for hint, s in TRUTH_HINTS if hint in name), default=0)

                best = max(score(t) for t in c)
                top = [t for t in c if score(t) == best]
                if best == 0 or len(top) > 1:
                    if not self.lenient:
                        raise _flight_error(self.paths, f"several ground-truth pose topics: {_choices(c)}",
                                            "choose one with --truth-topic TOPIC (or `logs.truth_topic` in the config file)")
                    self.issues.append(ValidationIssue(Severity.WARNING, "truth", "several_topics",
                                                       f"several ground-truth pose topics, none used: {_choices(c)}; "
                                                       "choose one with --truth-topic TOPIC"))
                else:
                    truth = top[0]
            elif c:
                truth = c[0]
        if truth is not None:
            plan[truth.name] = "truth_tf" if truth.msgtype == TFMESSAGE else "truth"
        for t in self.by_type.get(TFMESSAGE, []):
            if "tf_static" in t.name:
                plan[t.name] = "tf_static"
            elif truth is None and t.name.rstrip("/").endswith("tf"):
                plan[t.name] = "truth_tf"  # kept only if it carries the body frame
                truth = t

    def extras(self) -> None:
        """The ground-truth trees and the reference path, when one topic (or one whose name
        says so) is there."""
        for role, hint in (("truth_trees", "tree"), ("reference", "reference")):
            c = self.cands(role)
            hinted = [t for t in c if hint in t.name.lower()]
            pick = hinted if hinted else c
            if len(pick) == 1:
                self.plan[pick[0].name] = role
            elif len(pick) > 1:
                log.info("several %s candidates (%s); none used", role, _choices(pick))


def _name_rank(name: str) -> int:
    """+1 for a topic name that looks like a level or front laser, -1 for one that looks
    vertical, rear or tilted (this wins when both appear, as in ``/scan_rear``), 0 else."""
    words = set(re.split(r"[^a-z]+", name.lower()))
    if words & TILTED_WORDS:
        return -1
    return 1 if words & LEVEL_WORDS else 0


def _choose_scan(lasers: list[_Topic], configured: _Topic | None, cfg: LogsConfig,
                 sources: list[Source]) -> tuple[_Topic, ScanChoice]:
    """The laser of a log with several, by this rule: the configured topic (``--scan-topic``);
    else a name that looks horizontal/front (``horizontal``, ``front``, ``scan``,
    ``base_scan``) over one that looks vertical/rear/tilted (``vertical``, ``rear``, ``back``,
    ``tilt``, ``up``, ``down``); else the mounting from ``/tf_static``: a scan plane within
    ``LEVEL_TILT_DEG`` of level over an unknown one over a tilted one; else the most messages;
    else the first name in alphabetical order."""
    names = sorted(t.name for t in lasers)
    chosen: _Topic | None = None
    rule: str | None = None
    why: str | None = None
    if configured is not None:
        chosen, rule, why = configured, "configured", "given by --scan-topic / logs.scan_topic"
    else:
        pool = sorted(lasers, key=lambda t: t.name)
        ranks = {t.name: _name_rank(t.name) for t in pool}
        best = max(ranks.values())
        top = [t for t in pool if ranks[t.name] == best]
        if len(top) == 1:
            looks = {1: "looks horizontal/front", 0: "says neither horizontal nor vertical",
                     -1: "looks vertical/rear/tilted"}
            others = "; ".join(f"{t.name} {looks[ranks[t.name]]}" for t in pool if t is not top[0])
            chosen, rule, why = top[0], "name", f"its name {looks[best]} ({others})"
        else:
            pool = top
            tilts = _laser_tilts(pool, cfg, sources)

            def level(t: _Topic) -> int:
                tilt = tilts.get(t.name)
                return 1 if tilt is None else (0 if tilt <= LEVEL_TILT_DEG else 2)

            def said(t: _Topic) -> str:
                tilt = tilts.get(t.name)
                return "no mounting known" if tilt is None else f"{tilt:.0f}° from level"

            best = min(level(t) for t in pool)
            top = [t for t in pool if level(t) == best]
            if len(top) == 1 and len(pool) > 1:
                others = "; ".join(f"{t.name} {said(t)}" for t in pool if t is not top[0])
                chosen, rule = top[0], "mounting"
                why = f"/tf_static puts its scan plane {said(top[0])} ({others}; above {LEVEL_TILT_DEG:.0f}° loses)"
            else:
                pool = top
                most = max(t.count for t in pool)
                top = [t for t in pool if t.count == most]
                if len(top) == 1:
                    others = "; ".join(f"{t.name} {t.count}" for t in pool if t is not top[0])
                    chosen, rule, why = top[0], "messages", f"it has the most messages ({most}; {others})"
                else:
                    chosen, rule = top[0], "order"
                    why = "names, mounting and message counts do not tell them apart: the first name is used"
    assert chosen is not None and rule is not None  # every branch above chooses
    rest = [n for n in names if n != chosen.name]
    reason = (f"{len(lasers)} laser topics ({', '.join(names)}): {chosen.name} is used, {why}; "
              f"pass --scan-topic {rest[0] if rest else 'TOPIC'} to use another")
    return chosen, ScanChoice(chosen.name, rule, reason, (chosen.name, *rest))


def _statics_of(o: Any) -> list[StaticTransform]:
    """The transforms of a deserialized ``tf2_msgs/TFMessage``."""
    return [
        StaticTransform(tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"),
                        np.array([tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z]),
                        np.array([tr.transform.rotation.x, tr.transform.rotation.y, tr.transform.rotation.z,
                                  tr.transform.rotation.w]))
        for tr in o.transforms
    ]


def _laser_tilts(pool: list[_Topic], cfg: LogsConfig, sources: list[Source]) -> dict[str, float | None]:
    """Per laser topic: the angle (degrees) between its scan plane and the body's level plane, from
    ``/tf_static`` and the frame of its first message; ``None`` when unknown. Reads the first
    message of each laser and the ``/tf_static`` messages only."""
    frame_of: dict[str, str] = {}
    statics: list[StaticTransform] = []
    for si, src in enumerate(sources):
        want = {ch.id: (t, ch) for t in pool for s_i, ch in t.channels if s_i == si and ch.decodable}
        static = {c.id: c for c in src.channels if c.msgtype == TFMESSAGE and "tf_static" in c.topic and c.decodable}
        for ids in (want, static):
            if not ids:
                continue
            gen = src.messages(set(ids))
            try:
                for cid, _log_ns, raw in gen:
                    if raw is None:
                        continue
                    try:
                        if ids is static:
                            statics.extend(_statics_of(src.deserialize(raw, static[cid])))
                        elif want[cid][0].name not in frame_of:
                            t, ch = want[cid]
                            frame_of[t.name] = _scan_frame(src, ch, raw, cfg)
                    except Exception as exc:  # a damaged message: the main pass counts it
                        log.debug("%s: skipped a damaged message while choosing the laser: %s", src.path, exc)
                    if ids is want and len(frame_of) == len(pool):
                        break
            finally:
                gen.close()
    tree = frames.TfTree(statics) if statics else None
    out: dict[str, float | None] = {}
    for t in pool:
        frame = frame_of.get(t.name, "")
        tr = tree.lookup(tree.body_frame(cfg.body_frame, frame), frame) if tree is not None and frame else None
        if tr is None:
            out[t.name] = None
            continue
        x, y, _, _ = (float(v) for v in tr.rotation_xyzw)
        r22 = 1.0 - 2.0 * (x * x + y * y)  # z of the laser's axis in the body frame
        out[t.name] = math.degrees(math.acos(min(1.0, abs(r22))))
    return out


def _scan_frame(src: Source, ch: Channel, raw: bytes, cfg: LogsConfig) -> str:
    try:
        m = decode.multiecho(raw, ch.encoding, cfg.echo) if ch.msgtype == MULTIECHO else decode.laserscan(raw, ch.encoding)
    except decode.FastPathError:
        m = decode.scan_from_object(src.deserialize(raw, ch), ch.msgtype == MULTIECHO, cfg.echo)
    return m.header.frame_id.lstrip("/")


# ------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------


def _stamp(h: decode.Header, log_ns: int, cfg: LogsConfig) -> int:
    return h.stamp_ns if cfg.use_header_stamps and h.stamp_ns > 0 else log_ns


def _read(sources: list[Source], topics: dict[str, _Topic], plan: dict[str, str], cfg: LogsConfig,
          progress: bool) -> dict[str, _Acc]:
    from tqdm import tqdm

    accs = {name: _Acc(plan.get(name, "")) for name in topics}
    total = sum(s.total_count for s in sources)
    bar = tqdm(total=total or None, disable=not progress, file=sys.stderr, unit="msg", desc="reading log",
               mininterval=0.5, leave=False)
    try:
        for si, src in enumerate(sources):
            chans = {c.id: c for c in src.channels}
            accs_by_id = {c.id: accs[c.topic] for c in src.channels if c.topic in accs
                          and any(ch is c for _, ch in topics[c.topic].channels)}
            tick = 0
            for cid, log_ns, raw in src.messages(set(accs_by_id)):
                acc = accs_by_id.get(cid)
                if acc is None:
                    continue
                if raw is None or not 0 <= log_ns < INT64_END:  # lost in a damaged chunk, or a damaged time
                    acc.skipped += 1
                    continue
                acc.log_ns.append(log_ns)
                acc.file_idx.append(si)
                if acc.role:
                    try:
                        _handle(acc, src, chans[cid], log_ns, raw, cfg)
                    except Exception as exc:  # a damaged message: skip it and count it
                        acc.skipped += 1
                        acc.log_ns.pop()
                        acc.file_idx.pop()
                        log.debug("%s: skipped a damaged %s message: %s", src.path, chans[cid].topic, exc)
                tick += 1
                if tick == 256:
                    bar.update(tick)
                    tick = 0
            bar.update(tick)
    finally:
        bar.close()
    return accs


def _handle(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    """Decode one message of a role topic into ``acc`` (raises on a damaged message). Each role
    has its decoder below: the fast path on the raw bytes, else the deserialized message."""
    handler = _HANDLERS.get(acc.role)
    if handler is not None:
        handler(acc, src, ch, log_ns, raw, cfg)


def _push(acc: _Acc, header: Any, value: Any, log_ns: int, cfg: LogsConfig) -> None:
    acc.stamp_ns.append(_stamp(header, log_ns, cfg))
    acc.items.append(value)
    acc.frame_id = acc.frame_id or header.frame_id


def _handle_scan(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    ty = ch.msgtype
    try:
        if ty == MULTIECHO:
            m = decode.multiecho(raw, ch.encoding, cfg.echo)
        else:
            m = decode.laserscan(raw, ch.encoding)
    except decode.FastPathError:
        acc.fast_fail += 1
        m = decode.scan_from_object(src.deserialize(raw, ch), ty == MULTIECHO, cfg.echo)
    _check_scan(m)
    _push(acc, m.header, m, log_ns, cfg)


def _handle_imu(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    try:
        im = decode.imu(raw, ch.encoding)
        h, v = im.header, im.values
    except decode.FastPathError:
        acc.fast_fail += 1
        o = src.deserialize(raw, ch)
        h = decode.header_of(o)
        v = np.concatenate([
            [o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w],
            np.asarray(o.orientation_covariance, float),
            [o.angular_velocity.x, o.angular_velocity.y, o.angular_velocity.z],
            np.asarray(o.angular_velocity_covariance, float),
            [o.linear_acceleration.x, o.linear_acceleration.y, o.linear_acceleration.z],
            np.asarray(o.linear_acceleration_covariance, float),
        ])
        if v.shape != (37,):
            raise ValueError("Imu covariance arrays of the wrong size") from None
    _push(acc, h, v, log_ns, cfg)


def _handle_height(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    ty = ch.msgtype
    try:
        if ty == RANGE:
            h, rmin, rmax, r = decode.range_(raw, ch.encoding)
        else:
            h, p = decode.fluid_pressure(raw, ch.encoding)
    except decode.FastPathError:
        acc.fast_fail += 1
        o = src.deserialize(raw, ch)
        h = decode.header_of(o)
        if ty == RANGE:
            rmin, rmax, r = float(o.min_range), float(o.max_range), float(o.range)
        else:
            p = float(o.fluid_pressure)
    value = (r if rmin <= r <= rmax else np.nan) if ty == RANGE else p
    _push(acc, h, value, log_ns, cfg)


def _handle_pose(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    ty = ch.msgtype
    try:
        h, values = decode.pose(raw, ch.encoding, ty)
    except decode.FastPathError:
        acc.fast_fail += 1
        o = src.deserialize(raw, ch)
        h = decode.header_of(o)
        pos, q = _pose_of(o, ty)
        values = (*pos, *q)
    _push(acc, h, values, log_ns, cfg)


def _handle_truth_tf(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    o = src.deserialize(raw, ch)
    for tr in o.transforms:
        if tr.child_frame_id.lstrip("/") in _body_names(cfg):
            h = decode.header_of(tr)
            pos, q = _pose_of(tr, TRANSFORM)
            _push(acc, h, (*pos, *q), log_ns, cfg)
            # /tf also carries other frames: keep the log time of the body samples apart
            acc.sample_log_ns.append(log_ns)
            acc.sample_file_idx.append(acc.file_idx[-1])
            break


def _handle_tf_static(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    acc.items.extend(_statics_of(src.deserialize(raw, ch)))


def _handle_truth_trees(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    o = src.deserialize(raw, ch)
    acc.last = [(m.pose.position.x, m.pose.position.y, m.scale.x / 2.0) for m in o.markers
                if m.type == CYLINDER and m.action == MARKER_ADD]


def _handle_reference(acc: _Acc, src: Source, ch: Channel, log_ns: int, raw: bytes, cfg: LogsConfig) -> None:
    o = src.deserialize(raw, ch)
    rows, stamps = [], []
    for ps in o.poses:
        pos, q = _pose_of(ps, POSE_STAMPED)
        rows.append(np.concatenate([pos, q]))
        stamps.append(decode.header_of(ps).stamp_ns)
    acc.last = (np.asarray(stamps, np.int64), np.asarray(rows, float).reshape(-1, 7), o.header.frame_id)


_HANDLERS: dict[str, Callable[[_Acc, Source, Channel, int, bytes, LogsConfig], None]] = {
    "scan": _handle_scan,
    "imu": _handle_imu,
    "height": _handle_height,
    "truth": _handle_pose,
    "height_pose": _handle_pose,
    "truth_tf": _handle_truth_tf,
    "tf_static": _handle_tf_static,
    "truth_trees": _handle_truth_trees,
    "reference": _handle_reference,
}


def _body_names(cfg: LogsConfig) -> tuple[str, ...]:
    return (cfg.body_frame,) if cfg.body_frame else frames.BODY_NAMES


def _pose_of(o: Any, ty: str) -> tuple[np.ndarray, np.ndarray]:
    if ty == ODOMETRY or ty == POSE_COV:
        p = o.pose.pose
        t, r = p.position, p.orientation
    elif ty == TRANSFORM:
        t, r = o.transform.translation, o.transform.rotation
    else:
        t, r = o.pose.position, o.pose.orientation
    return np.array([t.x, t.y, t.z], float), np.array([r.x, r.y, r.z, r.w], float)


def _check_scan(m: decode.ScanMsg) -> None:
    n = m.ranges.size
    if n == 0:
        raise ValueError("scan without ranges")
    if not (np.isfinite(m.angle_increment) and np.isfinite(m.angle_min)) or m.angle_increment == 0:
        raise ValueError("scan with invalid angles")
    if abs(m.angle_min) > 2 * np.pi + 0.1 or abs(m.angle_increment) * (n - 1) > 2 * np.pi + 0.1:
        raise ValueError("scan whose beams span more than a full turn")
    if not (m.range_min >= 0 and m.range_max > m.range_min):  # NaN fails too; +inf is allowed
        raise ValueError("scan with invalid range limits")


# ------------------------------------------------------------------------------------------
# building the Flight
# ------------------------------------------------------------------------------------------


def _order(acc: _Acc) -> np.ndarray:
    return np.argsort(np.asarray(acc.stamp_ns, np.int64), kind="stable")


def _record(name: str, ty: str, acc: _Acc) -> StreamRecord:
    return StreamRecord(
        topic=name,
        msg_type=ty,
        role=acc.role,
        stamp_ns=np.asarray(acc.stamp_ns, np.int64),
        log_ns=np.asarray(acc.sample_log_ns if acc.role == "truth_tf" else acc.log_ns, np.int64),
        file_idx=np.asarray(acc.sample_file_idx if acc.role == "truth_tf" else acc.file_idx, np.int64),
        skipped=acc.skipped,
    )


def _build_scan(name: str, ty: str, acc: _Acc, issues: list[ValidationIssue]) -> ScanStream:
    if not acc.items:
        what = f"has {acc.skipped} damaged message(s) and none readable" if acc.skipped else "has no messages"
        raise LogError(None, f"the laser topic {name} {what}",
                       "check the recording, or pick another laser topic with --scan-topic")
    order = _order(acc)
    first = acc.items[order[0]]
    n0 = first.ranges.size
    geometry = LaserGeometry(
        angle_min_rad=float(first.angle_min),
        angle_increment_rad=float(first.angle_increment),
        n_beams=int(n0),
        range_min_m=float(first.range_min),
        range_max_m=float(first.range_max),
        frame_id=first.header.frame_id.lstrip("/"),
        scan_time_s=float(first.scan_time),
    )
    ranges = np.empty((len(order), n0), np.float32)
    have_int = all(acc.items[i].intensities is not None and acc.items[i].intensities.size == acc.items[i].ranges.size
                   for i in order)
    intens = np.empty((len(order), n0), np.float32) if have_int else None
    changed = 0
    for row, i in enumerate(order):
        m = acc.items[i]
        r = m.ranges
        if r.size != n0:
            # resample by nearest beam onto the first geometry (the validator reports it)
            changed += 1
            idx = np.rint(np.linspace(0, r.size - 1, n0)).astype(np.int64)
            ranges[row] = r[idx]
            if intens is not None:
                intens[row] = m.intensities[idx]
        else:
            ranges[row] = r
            if intens is not None:
                intens[row] = m.intensities
    if changed:
        issues.append(ValidationIssue(Severity.WARNING, name, "beam_count_change",
                                      f"{changed} scan(s) have a beam count other than {n0}; resampled to {n0}", changed))
    stamps = np.asarray(acc.stamp_ns, np.int64)[order]
    return ScanStream(topic=name, msg_type=ty, stamp_ns=stamps, ranges_m=ranges, geometry=geometry, intensities=intens)


def _build_imu(name: str, acc: _Acc) -> ImuStream | None:
    if not acc.items:
        return None
    order = _order(acc)
    v = np.asarray(acc.items, float)[order]
    q = v[:, 0:4].copy()
    q[v[:, 4] == -1.0] = np.nan  # orientation_covariance[0] == -1: no orientation estimate
    return ImuStream(topic=name, stamp_ns=np.asarray(acc.stamp_ns, np.int64)[order], orientation_xyzw=q,
                     angular_velocity_radps=v[:, 13:16].copy(), specific_force_mps2=v[:, 25:28].copy(),
                     frame_id=acc.frame_id.lstrip("/"))


def _build_height(name: str, ty: str, acc: _Acc, cfg: LogsConfig) -> HeightStream | None:
    if not acc.items:
        return None
    order = _order(acc)
    stamps = np.asarray(acc.stamp_ns, np.int64)[order]
    if acc.role == "height_pose":
        h = np.asarray(acc.items, float)[order][:, 2]
        return HeightStream(name, ty, HeightSource.POSE, stamps, h)
    vals = np.asarray(acc.items, float)[order]
    if ty == RANGE:
        return HeightStream(name, ty, HeightSource.RANGE, stamps, vals)
    ok = vals[np.isfinite(vals) & (vals > 0)]
    p0 = cfg.sea_level_pressure_pa or (float(np.median(ok[:BARO_REF_SAMPLES])) if ok.size else np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = BARO_SCALE_M * (1.0 - np.power(vals / p0, BARO_EXPONENT))
    return HeightStream(name, ty, HeightSource.PRESSURE, stamps, h)


def _build_pose(name: str, ty: str, acc: _Acc) -> PoseStream | None:
    if not acc.items:
        return None
    order = _order(acc)
    v = np.asarray(acc.items, float)[order]
    return PoseStream(name, ty, np.asarray(acc.stamp_ns, np.int64)[order], v[:, :3].copy(), v[:, 3:7].copy(),
                      acc.frame_id.lstrip("/"))


def _sensor_transform(tree: frames.TfTree | None, cfg: LogsConfig, sensor_frame: str, offset: list[float] | None,
                      what: str, issues: list[ValidationIssue], topic: str) -> StaticTransform:
    if tree is not None and sensor_frame:
        body = tree.body_frame(cfg.body_frame, sensor_frame)
        t = tree.lookup(body, sensor_frame)
        if t is not None:
            return t
    body = cfg.body_frame or "base_link"
    if offset is not None:
        try:
            return frames.from_xyz_yaw(body, sensor_frame, offset)
        except ValueError as exc:
            raise LogError(None, f"config logs.{what}_in_body is invalid: {exc}", "give [x, y, z, yaw_rad]") from exc
    issues.append(ValidationIssue(Severity.INFO, topic, "no_offset",
                                  f"no {what} offset in /tf_static or config (logs.{what}_in_body); identity assumed"))
    return frames.identity(body, sensor_frame)


def _build(paths: list[Path], sources: list[Source], topics: dict[str, _Topic], plan: dict[str, str],
           accs: dict[str, _Acc], cfg: LogsConfig, scan_choice: ScanChoice | None = None,
           plan_issues: Sequence[ValidationIssue] = ()) -> Flight:
    issues: list[ValidationIssue] = list(plan_issues)
    if scan_choice is not None:
        issues.append(ValidationIssue(Severity.INFO, scan_choice.topic, "scan_choice", scan_choice.reason))
    by_role: dict[str, str] = {}
    for name, role in plan.items():
        by_role.setdefault(role, name)
    scan_name = by_role["scan"]
    try:
        scan = _build_scan(scan_name, topics[scan_name].msgtype, accs[scan_name], issues)
    except LogError as exc:
        raise _flight_error(paths, exc.problem, exc.remedy) from None
    imu = _build_imu(by_role["imu"], accs[by_role["imu"]]) if "imu" in by_role else None
    hname = by_role.get("height") or by_role.get("height_pose")
    height = _build_height(hname, topics[hname].msgtype, accs[hname], cfg) if hname else None
    tname = by_role.get("truth") or by_role.get("truth_tf")
    truth = _build_pose(tname, topics[tname].msgtype, accs[tname]) if tname else None
    if tname and truth is None and plan[tname] == "truth_tf":
        accs[tname].role = ""  # a /tf without the body frame: not ground truth
        plan.pop(tname)
    trees = None
    if "truth_trees" in by_role and accs[by_role["truth_trees"]].last:
        a = np.asarray(accs[by_role["truth_trees"]].last, float)
        trees = TreeMap(a[:, :2].copy(), a[:, 2].copy())
    reference = None
    if "reference" in by_role and accs[by_role["reference"]].last is not None:
        st, rows, frame = accs[by_role["reference"]].last
        if len(rows):
            reference = PoseStream(by_role["reference"], PATH, st, rows[:, :3].copy(), rows[:, 3:7].copy(), frame)

    tree = None
    if "tf_static" in by_role:
        statics = [t for n, r in plan.items() if r == "tf_static" for t in accs[n].items]
        tree = frames.TfTree(statics) if statics else None
    T_laser = _sensor_transform(tree, cfg, scan.geometry.frame_id, cfg.laser_in_body, "laser", issues, scan_name)
    T_imu = (_sensor_transform(tree, cfg, imu.frame_id, cfg.imu_in_body, "imu", issues, imu.topic)
             if imu is not None else None)

    streams = []
    for name, t in topics.items():
        acc = accs[name]
        ln = np.asarray(acc.log_ns, np.int64)
        count = int(ln.size)
        first = int(ln.min()) if ln.size else 0
        last = int(ln.max()) if ln.size else 0
        rate = (count - 1) / ((last - first) * 1e-9) if count > 1 and last > first else 0.0
        role = plan.get(name, "")
        role = {"height_pose": "height", "truth_tf": "truth", "tf_static": "tf"}.get(role, role)
        streams.append(StreamInfo(name, t.msgtype, count, float(rate), first, last, role))
        if not t.decodable:
            issues.append(ValidationIssue(Severity.INFO, name, "unknown_type",
                                          f"type {t.msgtype or '(none)'} has no usable definition; listed only"))

    records = [_record(n, topics[n].msgtype, accs[n]) for n, r in plan.items()
               if r in ("scan", "imu", "height", "height_pose", "truth", "truth_tf")]
    fast_fail = {n: accs[n].fast_fail for n in plan if accs[n].fast_fail}
    in_records = {r.topic for r in records}
    other_skipped = 0
    for name, acc in accs.items():
        if acc.skipped and name not in in_records:
            other_skipped += acc.skipped
            issues.append(ValidationIssue(Severity.WARNING, name, "damaged",
                                          f"{acc.skipped} damaged message(s) skipped", acc.skipped))
    for src in sources:
        for kind, text in src.notes:
            issues.append(ValidationIssue(Severity.WARNING, src.path.name, kind, text))
    size = sum(s.size_bytes for s in sources)
    flight = Flight(
        paths=tuple(paths), scan=scan, imu=imu, height=height, truth=truth, truth_trees=trees,
        reference=reference, T_body_laser=T_laser, T_body_imu=T_imu, streams=tuple(streams),
        size_bytes=int(size),
    )
    flight, records = sanitize(flight, records, cfg, issues)  # damage never reaches the stages
    report = validate(records, flight.scan, flight.imu, cfg, issues, fast_fail, extra_skipped=other_skipped)
    return dataclasses.replace(flight, report=report)
