"""Fast decoders for the bulky messages, straight from the wire bytes with numpy.

``LaserScan``, ``MultiEchoLaserScan`` and ``Imu`` have a fixed layout after their header, so
their arrays are read with ``np.frombuffer`` at the right offset instead of building a message
object (and, for MultiEcho, one Python object per beam). Both wire encodings are handled:
ROS1 (little-endian, packed) and ROS2 CDR (4-byte encapsulation header giving the byte order,
fields aligned to their size relative to the end of that header).

Each decoder checks that the layout accounts for every byte of the message and raises
:class:`FastPathError` otherwise; the reader then falls back to full deserialization, so a
message type with a non-standard definition is still read correctly (only slower).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np


class FastPathError(ValueError):
    """The bytes do not have the standard layout; use full deserialization."""


@dataclass
class Header:
    stamp_ns: int
    frame_id: str


# a scan's geometry in ScanMsg's order: angle_min, angle_max, angle_increment, time_increment,
# scan_time, range_min, range_max
_Geometry = tuple[float, float, float, float, float, float, float]


def _geometry(v: tuple[Any, ...] | list[float]) -> _Geometry:
    """The 7 floats of a scan's geometry as one tuple of that length (for ``ScanMsg(h, *geo, ...)``)."""
    a, b, c, d, e, f, g = v
    return a, b, c, d, e, f, g


@dataclass
class ScanMsg:
    """One decoded scan: 7 floats of geometry and the ``(n,)`` float32 arrays."""

    header: Header
    angle_min: float
    angle_max: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray | None


class _Wire:
    """A cursor over one message body with the encoding's alignment rule."""

    __slots__ = ("buf", "pos", "cdr", "end")

    def __init__(self, raw: bytes | memoryview, encoding: str) -> None:
        self.cdr = encoding == "cdr"
        if self.cdr:
            if len(raw) < 4:
                raise FastPathError("shorter than the CDR header")
            # byte 1 of the encapsulation header: 0 big endian, 1 little endian
            self.end = "<" if raw[1] & 1 else ">"
            self.buf = memoryview(raw)[4:]
        else:
            self.end = "<"
            self.buf = memoryview(raw)
        self.pos = 0

    def align(self, n: int) -> None:
        if self.cdr:
            self.pos = (self.pos + n - 1) // n * n

    def unpack(self, fmt: str, size: int, align: int) -> tuple[Any, ...]:
        self.align(align)
        if self.pos + size > len(self.buf):
            raise FastPathError("message ends early")
        out = struct.unpack_from(self.end + fmt, self.buf, self.pos)
        self.pos += size
        return out

    def string(self) -> str:
        (n,) = self.unpack("I", 4, 4)
        if self.pos + n > len(self.buf):
            raise FastPathError("string runs past the end")
        data = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        if self.cdr:
            data = data.rstrip(b"\x00")  # CDR strings carry their NUL
        return data.decode("utf-8", "replace")

    def header(self) -> Header:
        if self.cdr:
            sec, nsec = self.unpack("iI", 8, 4)
        else:
            _seq, sec, nsec = self.unpack("III", 12, 4)
        return Header(int(sec) * 1_000_000_000 + int(nsec), self.string())

    def array(self, dtype: str, itemsize: int, count: int | None = None) -> np.ndarray:
        if count is None:
            (count,) = self.unpack("I", 4, 4)
        self.align(itemsize)
        nbytes = count * itemsize
        if self.pos + nbytes > len(self.buf):
            raise FastPathError("array runs past the end")
        out = np.frombuffer(self.buf, dtype=np.dtype(self.end + dtype), count=count, offset=self.pos)
        self.pos += nbytes
        return out

    def finish(self) -> None:
        # CDR writers may pad the end to a multiple of 4 (or 8) bytes; nothing else may remain
        rest = len(self.buf) - self.pos
        if rest < 0 or rest > (7 if self.cdr else 0):
            raise FastPathError(f"{rest} bytes left over")


def laserscan(raw: bytes | memoryview, encoding: str) -> ScanMsg:
    """Decode ``sensor_msgs/LaserScan`` bytes."""
    w = _Wire(raw, encoding)
    header = w.header()
    geo = _geometry(w.unpack("7f", 28, 4))
    ranges = w.array("f4", 4)
    intens = w.array("f4", 4)
    w.finish()
    return ScanMsg(header, *geo, ranges.astype(np.float32, copy=False), intens if intens.size else None)


def _echo_lists(words: np.ndarray, pos: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Parse ``LaserEcho[]`` in a uint32 word view: returns per-beam ``counts``, ``starts`` (word
    index of each beam's first echo) and the word index after the list."""
    if pos >= words.size:
        raise FastPathError("echo list past the end")
    n = int(words[pos])
    pos += 1
    if n > words.size - pos:  # every beam takes at least one word
        raise FastPathError("echo list longer than the message")
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), pos
    if pos >= words.size:
        raise FastPathError("echo list past the end")
    k = int(words[pos])
    stride = k + 1
    # common case: every beam has the same number of echoes -> one strided check
    if pos + n * stride <= words.size and np.all(words[pos : pos + n * stride : stride] == k):
        starts = pos + 1 + stride * np.arange(n, dtype=np.int64)
        return np.full(n, k, np.int64), starts, pos + n * stride
    # beams of varying echo counts: beam i+1 starts at p + 1 + words[p] (p: start of beam i).
    # Follow that chain for n beams by pointer doubling (log2(n) numpy gathers, no Python loop
    # per beam); index ``size`` is a sentinel for "past the end".
    size = words.size
    nxt = np.minimum(np.arange(1, size + 2, dtype=np.int64) + np.append(words, 0).astype(np.int64), size)
    heads = np.array([pos], np.int64)
    jump = nxt
    while heads.size < n:
        heads = np.concatenate([heads, jump[heads]])
        jump = jump[jump]
    heads = heads[:n]
    if heads[-1] >= size:
        raise FastPathError("echo list past the end")
    counts = words[heads].astype(np.int64)
    end = int(heads[-1] + 1 + counts[-1])
    if end > size:
        raise FastPathError("echo list past the end")
    return counts, heads + 1, end


def _pick(values: np.ndarray, counts: np.ndarray, starts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``values[starts + idx]`` where a beam has echoes, +inf (no return, REP-117) where not."""
    out = np.full(counts.size, np.inf, np.float32)
    has = counts > 0
    out[has] = values[starts[has] + idx[has]]
    return out


def multiecho(raw: bytes | memoryview, encoding: str, echo: str) -> ScanMsg:
    """Decode ``sensor_msgs/MultiEchoLaserScan`` bytes, keeping one echo per beam.

    ``echo``: ``"first"``, ``"last"`` or ``"strongest"`` (highest intensity; first when the scan
    has no intensities)."""
    w = _Wire(raw, encoding)
    header = w.header()
    geo = _geometry(w.unpack("7f", 28, 4))
    w.align(4)
    body = w.buf[w.pos :]
    nwords = len(body) // 4
    words = np.frombuffer(body, dtype=np.dtype(w.end + "u4"), count=nwords)
    floats = words.view(np.dtype(w.end + "f4"))
    rc, rs, pos = _echo_lists(words, 0)
    ic, is_, pos = _echo_lists(words, pos)
    rest = len(body) - 4 * pos
    if rest < 0 or rest > (7 if w.cdr else 0):
        raise FastPathError(f"{rest} bytes left over")
    have_int = ic.size == rc.size and np.array_equal(ic, rc) and ic.size > 0
    zero = np.zeros(rc.size, np.int64)
    if echo == "first":
        idx = zero
    elif echo == "last":
        idx = np.maximum(rc - 1, 0)
    elif echo == "strongest" and have_int:
        idx = _argmax_segments(floats, ic, is_)
    else:
        idx = zero
    ranges = _pick(floats, rc, rs, idx)
    intens = _pick(floats, ic, is_, idx).astype(np.float32) if have_int else None
    if intens is not None:
        intens[rc == 0] = np.nan
    return ScanMsg(header, *geo, ranges, intens)


def _argmax_segments(values: np.ndarray, counts: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per beam, the index (within the beam) of its largest value; 0 for empty beams."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(counts.size, np.int64)
    beam = np.repeat(np.arange(counts.size), counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    vals = values[np.repeat(starts, counts) + within].astype(np.float64)
    vals = np.where(np.isnan(vals), -np.inf, vals)
    order = np.lexsort((-vals, beam))  # by beam, then descending value
    first = np.searchsorted(beam[order], np.arange(counts.size))
    idx = np.zeros(counts.size, np.int64)
    has = counts > 0
    idx[has] = within[order[first[has]]]
    return idx


@dataclass
class ImuMsg:
    header: Header
    values: tuple[float, ...] | np.ndarray  # 37 float64: q(4) cov(9) gyro(3) cov(9) accel(3) cov(9)


_IMU_LE = struct.Struct("<37d")
_IMU_BE = struct.Struct(">37d")


def imu(raw: bytes | memoryview, encoding: str) -> ImuMsg:
    """Decode ``sensor_msgs/Imu`` bytes into its 37 float64.

    The most frequent message of a log, so its fixed layout is read with two ``struct`` calls
    rather than the generic cursor."""
    n_raw = len(raw)
    try:
        if encoding == "cdr":
            be = not raw[1] & 1
            sec, nsec, n = struct.unpack_from(">iII" if be else "<iII", raw, 4)
            end = 16 + n
            off = 4 + ((end - 4 + 7) // 8) * 8  # doubles align to 8 after the 4-byte CDR header
            frame = bytes(raw[16:end]).rstrip(b"\x00")
            rest = n_raw - off - 296
            if not 0 <= rest <= 7:
                raise FastPathError("Imu of unexpected size")
            values = (_IMU_BE if be else _IMU_LE).unpack_from(raw, off)
        else:
            _seq, sec, nsec, n = struct.unpack_from("<IIII", raw, 0)
            off = 16 + n
            frame = bytes(raw[16:off])
            if n_raw != off + 296:
                raise FastPathError("Imu of unexpected size")
            values = _IMU_LE.unpack_from(raw, off)
    except struct.error as exc:
        raise FastPathError(str(exc)) from None
    return ImuMsg(Header(int(sec) * 1_000_000_000 + int(nsec), frame.decode("utf-8", "replace")), values)


def header_of(msg: object) -> Header:
    """The header of a deserialized (rosbags) message."""
    h = msg.header  # type: ignore[attr-defined]
    return Header(int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec), str(h.frame_id))


def scan_from_object(msg: object, multi: bool, echo: str) -> ScanMsg:
    """The slow path: a deserialized LaserScan / MultiEchoLaserScan object."""
    m = msg
    geo = _geometry([float(getattr(m, k)) for k in ("angle_min", "angle_max", "angle_increment", "time_increment", "scan_time", "range_min", "range_max")])
    if not multi:
        r = np.asarray(m.ranges, np.float32)  # type: ignore[attr-defined]
        i = np.asarray(m.intensities, np.float32)  # type: ignore[attr-defined]
        return ScanMsg(header_of(m), *geo, r, i if i.size else None)
    echoes = [np.asarray(e.echoes, np.float32) for e in m.ranges]  # type: ignore[attr-defined]
    inten = [np.asarray(e.echoes, np.float32) for e in m.intensities]  # type: ignore[attr-defined]
    counts = np.array([e.size for e in echoes], np.int64)
    flat = np.concatenate(echoes) if echoes else np.zeros(0, np.float32)
    starts = np.cumsum(counts) - counts
    have_int = len(inten) == len(echoes) and all(a.size == b.size for a, b in zip(inten, echoes, strict=True))
    iflat = np.concatenate(inten) if have_int and inten else np.zeros(0, np.float32)
    if echo == "last":
        idx = np.maximum(counts - 1, 0)
    elif echo == "strongest" and have_int and iflat.size:
        idx = _argmax_segments(iflat, counts, starts)
    else:
        idx = np.zeros(counts.size, np.int64)
    ranges = _pick(flat, counts, starts, idx)
    intens = _pick(iflat, counts, starts, idx) if have_int and iflat.size else None
    if intens is not None:
        intens[counts == 0] = np.nan
    return ScanMsg(header_of(m), *geo, ranges, intens)


# pose-carrying messages: (has a child_frame_id string, bytes after the 7 pose doubles)
POSE_LAYOUTS = {
    "geometry_msgs/msg/PoseStamped": (False, 0),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (False, 36 * 8),
    "geometry_msgs/msg/TransformStamped": (True, 0),
    "nav_msgs/msg/Odometry": (True, (36 + 6 + 36) * 8),  # pose covariance, twist, its covariance
}


def pose(raw: bytes | memoryview, encoding: str, msgtype: str) -> tuple[Header, tuple[float, ...]]:
    """Header and the 7 doubles ``(x, y, z, qx, qy, qz, qw)`` of a pose-carrying message."""
    has_child, tail = POSE_LAYOUTS[msgtype]
    w = _Wire(raw, encoding)
    header = w.header()
    if has_child:
        w.string()
    values = w.unpack("7d", 56, 8)
    w.align(8)
    w.pos += tail  # only doubles follow, so no padding inside
    w.finish()
    return header, values


def range_(raw: bytes | memoryview, encoding: str) -> tuple[Header, float, float, float]:
    """``sensor_msgs/Range``: header, ``(min_range, max_range, range)``."""
    w = _Wire(raw, encoding)
    header = w.header()
    w.unpack("B", 1, 1)  # radiation_type
    _fov, rmin, rmax, r = w.unpack("4f", 16, 4)
    w.finish()
    return header, rmin, rmax, r


def fluid_pressure(raw: bytes | memoryview, encoding: str) -> tuple[Header, float]:
    """``sensor_msgs/FluidPressure``: header and the pressure in Pa."""
    w = _Wire(raw, encoding)
    header = w.header()
    p, _var = w.unpack("2d", 16, 8)
    w.finish()
    return header, p
