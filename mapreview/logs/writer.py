"""Write flight logs in the formats real flights use.

* ``.mcap`` with ROS 2 CDR messages (``ros2`` profile, ``ros2msg`` schemas), zstd, lz4 or
  uncompressed chunks — messages serialised by the rosbags typestore (ROS 2 Humble types), the
  container written by the ``mcap`` library;
* ROS 1 ``.bag`` (V2.0) through rosbags' ROS 1 writer (Noetic types), lz4, bz2 or uncompressed
  chunks.

Messages are built from plain values with :meth:`LogWriter.msg`, which fills every field the
caller leaves out with its default, so the same call works for ROS 1 and ROS 2 definitions
(``std_msgs/Header.seq``, the ROS 2 only fields of ``visualization_msgs/Marker``...).
Nested messages may be given as dicts; numeric arrays as anything ``numpy.asarray`` accepts.

The output depends only on what is written: no wall-clock time or host name goes in, so the
same messages give the same bytes.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from mapreview.errors import LogError

log = logging.getLogger(__name__)

FORMATS = ("mcap", "bag")

_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}

# rosbag2's QoS profile strings; /tf_static is latched (transient local) as in a live system.
_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: {durability}\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)
_LATCHED = {"/tf_static", "/ground_truth/trees", "/reference/path"}


def format_for(path: str | Path, fmt: str | None = None) -> str:
    """The container for ``path``: ``fmt`` when given, else from the suffix (``.bag`` → bag)."""
    if fmt is None:
        fmt = "bag" if Path(path).suffix == ".bag" else "mcap"
    if fmt not in FORMATS:
        raise LogError(path, f"unknown log format {fmt!r}", f"use one of {', '.join(FORMATS)}")
    return fmt


class LogWriter:
    """Context manager that records messages into one log file.

    ``LogWriter(path, fmt="mcap"|"bag", compression="zstd"|"lz4"|"bz2"|"none")``; then
    ``add(topic, msgtype, message, stamp_ns)`` with messages from :meth:`msg`. Message types are
    ROS 2 style names (``sensor_msgs/msg/LaserScan``) for both formats. Log times are int64 ns.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fmt: str | None = None,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
    ) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.format = format_for(self.path, fmt)
        self.compression = compression
        self.chunk_size = chunk_size
        self.ros_version = 2 if self.format == "mcap" else 1
        self.typestore = get_typestore(Stores.ROS2_HUMBLE if self.ros_version == 2 else Stores.ROS1_NOETIC)
        if "tf2_msgs/msg/TFMessage" not in self.typestore.types:
            # rosbags' Noetic store lacks tf2_msgs; its definition is one line.
            from rosbags.typesys import get_types_from_msg

            self.typestore.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self._channels: dict[str, Any] = {}
        self._schemas: dict[str, int] = {}
        self._writer: Any = None
        self._stream: Any = None
        self.count = 0

    # ---------------------------------------------------------------------------------------
    def __enter__(self) -> LogWriter:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.path.exists():
                self.path.unlink()  # both writers refuse to overwrite; a re-run replaces the log
            if self.format == "mcap":
                self._open_mcap()
            else:
                self._open_bag()
        except OSError as exc:
            raise LogError(self.path, f"cannot create the log ({exc.strerror})", "choose a writable output path") from exc
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _open_mcap(self) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if self.compression not in kinds:
            raise LogError(self.path, f"MCAP cannot use compression {self.compression!r}", "use zstd, lz4 or none")
        self._stream = open(self.path, "wb")  # noqa: SIM115 — closed in close()
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=kinds[self.compression])
        # A fixed library string keeps the bytes independent of installed versions' banners.
        self._writer.start(profile="ros2", library="mapreview")

    def _open_bag(self) -> None:
        from rosbags.rosbag1 import Writer

        writer = Writer(self.path)
        comp = self.compression
        if comp == "zstd":
            log.warning("ROS 1 bags have no zstd chunks; writing lz4 instead")
            comp = "lz4"
        kinds = {"lz4": Writer.CompressionFormat.LZ4, "bz2": Writer.CompressionFormat.BZ2}
        if comp in kinds:
            writer.set_compression(kinds[comp])
        elif comp != "none":
            raise LogError(self.path, f"ROS 1 bags cannot use compression {comp!r}", "use lz4, bz2 or none")
        writer.chunk_threshold = self.chunk_size
        writer.open()
        self._writer = writer

    def close(self) -> None:
        if self._writer is None:
            return
        if self.format == "mcap":
            self._writer.finish()
            self._stream.close()
        else:
            self._writer.close()
        self._writer = None

    # ---------------------------------------------------------------------------------------
    def _channel(self, topic: str, msgtype: str) -> Any:
        if topic in self._channels:
            return self._channels[topic]
        if self.format == "mcap":
            if msgtype not in self._schemas:
                text, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._writer.register_schema(msgtype, "ros2msg", text.encode())
            qos = _QOS.format(durability=1 if topic in _LATCHED else 2)
            chan = self._writer.register_channel(
                topic, "cdr", self._schemas[msgtype], metadata={"offered_qos_profiles": qos}
            )
        else:
            latching = 1 if topic in _LATCHED else 0
            chan = self._writer.add_connection(topic, msgtype, typestore=self.typestore, latching=latching)
        self._channels[topic] = chan
        return chan

    def add(self, topic: str, msgtype: str, message: Any, stamp_ns: int) -> None:
        """Record ``message`` (of ROS 2 style ``msgtype``) on ``topic`` at log time ``stamp_ns``."""
        chan = self._channel(topic, msgtype)
        t = int(stamp_ns)
        if self.format == "mcap":
            data = self.typestore.serialize_cdr(message, msgtype)
            self._writer.add_message(chan, log_time=t, data=bytes(data), publish_time=t)
        else:
            self._writer.write(chan, t, self.typestore.serialize_ros1(message, msgtype))
        self.count += 1

    # ---------------------------------------------------------------------------------------
    def msg(self, msgtype: str, **fields: Any) -> Any:
        """A message of ``msgtype`` from keyword values; missing fields get their defaults.

        Nested messages may be dicts; ``header`` may be ``(stamp_ns, frame_id)``; a
        ``builtin_interfaces/Time`` may be an int of nanoseconds.
        """
        return self._build(msgtype, fields)

    def _build(self, msgtype: str, values: Any) -> Any:
        if msgtype == "builtin_interfaces/msg/Time" and isinstance(values, (int, np.integer)):
            sec, nsec = divmod(int(values), 1_000_000_000)
            values = {"sec": sec, "nanosec": nsec}
        elif msgtype == "std_msgs/msg/Header" and isinstance(values, tuple):
            values = {"stamp": values[0], "frame_id": values[1]}
        cls = self.typestore.types[msgtype]
        _, fielddefs = self.typestore.fielddefs[msgtype]
        unknown = set(values) - {name for name, _ in fielddefs}
        if unknown:
            raise TypeError(f"{msgtype} has no field(s) {sorted(unknown)}")
        kwargs = {name: self._value(desc, values.get(name)) for name, desc in fielddefs}
        return cls(**kwargs)

    def _value(self, desc: tuple[Any, Any], value: Any) -> Any:
        kind, detail = desc
        kind = int(kind)
        if kind == 1:  # base type
            typ = detail[0]
            if value is not None:
                return value
            if typ == "string":
                return ""
            if typ == "bool":
                return False
            return 0.0 if typ.startswith("float") else 0
        if kind == 2:  # nested message
            if value is not None and not isinstance(value, (dict, tuple, int, np.integer)):
                return value
            return self._build(detail, {} if value is None else value)
        # array (3) or sequence (4)
        sub, length = detail
        sub_kind, sub_detail = int(sub[0]), sub[1]
        if sub_kind == 1 and sub_detail[0] in _NUMPY:
            dtype = _NUMPY[sub_detail[0]]
            if value is None:
                return np.zeros(length if kind == 3 else 0, dtype=dtype)
            return np.ascontiguousarray(value, dtype=dtype)
        if value is None:
            return [self._value(sub, None) for _ in range(length)] if kind == 3 else []
        return [self._value(sub, v) for v in value]
