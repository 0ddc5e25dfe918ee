"""Open one log file of any supported container and iterate its raw messages.

A :class:`Source` hides the container (ROS1 bag, ROS2 bag folder or lone ``.db3``, bare
``.mcap``) behind one interface: the list of :class:`Channel` (topic, normalized type, wire
encoding) and an iterator of ``(channel_id, log_time_ns, raw_bytes)``. Messages stay raw bytes so
that the reader decodes only what it needs, with its fast paths; :meth:`Source.deserialize`
builds a full message object (rosbags typestore) when a fast path does not apply.

Every library exception is turned into a :class:`~mapreview.errors.LogError` here, at the
boundary, and raised ``from`` the cause.
"""

from __future__ import annotations

import logging
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapreview.errors import LogError
from mapreview.logs.carmen import sniff

log = logging.getLogger(__name__)

ROS1_MAGIC = b"#ROSBAG V2.0"
ROSRECORD_MAGIC = b"#ROSRECORD"
ROSBAG_MAGIC = b"#ROSBAG V"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

# resource bounds: a chunk that would decompress to more than this is refused as damaged (a
# "zip bomb" of a few KB must not take gigabytes), and a stored message definition longer than
# this (bytes, or field lines) is not parsed — its topic is listed, not decoded
MAX_CHUNK_BYTES = 256 << 20
# ROS2 bags compressed with zstd (per file or per message): a file or message that would expand
# more than MAX_COMPRESSION_RATIO times its compressed size, beyond MAX_CHUNK_BYTES, is refused
# (sensor logs compress 2-10x; a "bomb" thousands of times)
MAX_COMPRESSION_RATIO = 100
MAX_DEFINITION_BYTES = 256 << 10
MAX_DEFINITION_FIELDS = 2000
SUPPORTED = ("ROS1 .bag (V2.0), ROS2 bag folders (sqlite3 or mcap storage), .db3 or .mcap files, "
             "CARMEN logs (.log, .clf, plain or .gz)")


def normalize_type(name: str) -> str:
    """``sensor_msgs/LaserScan`` (ROS1) and ``sensor_msgs/msg/LaserScan`` (ROS2) -> the latter."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


@dataclass(frozen=True)
class Channel:
    """One topic of one file: ``encoding`` is ``"cdr"`` (ROS2) or ``"ros1"``."""

    id: int
    topic: str
    msgtype: str
    encoding: str
    count: int  # -1 when the container does not say
    decodable: bool = True


def detect_kind(path: Path) -> str:
    """``"bag1"``, ``"rosbag2"`` (folder), ``"db3"``, ``"mcap"`` or ``"carmen"`` (text, plain or
    gzip, recognised by content); raises LogError otherwise."""
    if not path.exists():
        raise LogError(path, "no such file or folder", "check the path of the log")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "rosbag2"
        raise LogError(
            path,
            "folder without metadata.yaml, so it is not a ROS2 bag",
            "pass the bag folder that holds metadata.yaml, or the .db3/.mcap file itself",
        )
    if not path.is_file():  # opening a FIFO would wait for a writer for ever
        raise LogError(path, "not a regular file (a FIFO, socket or device)", "pass the log file itself")
    try:
        with path.open("rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise LogError(path, f"cannot read the file ({exc.strerror})", "check its permissions") from exc
    if not head:
        raise LogError(path, "the file is empty", "record the flight again or pick another file")
    if head.startswith(ROS1_MAGIC):
        return "bag1"
    if head.startswith(ROSRECORD_MAGIC) or head.startswith(ROSBAG_MAGIC):
        version = head.split(b"\n", 1)[0].decode("ascii", "replace")
        raise LogError(
            path,
            f"unsupported legacy bag format ({version!r}); only '#ROSBAG V2.0' bags can be read",
            "convert it with a ROS1 install: `rosbag fix` / `rosbag reindex` into a V2.0 bag",
        )
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    if sniff(path, head):
        return "carmen"
    raise LogError(
        path,
        f"not a recognised log format (starts with {head[:16]!r})",
        f"supported: {SUPPORTED}",
    )


class Source:
    """Base of the container readers; use as a context manager.

    ``notes`` collects ``(kind, message)`` findings made while reading (for the report)."""

    path: Path
    channels: list[Channel]
    size_bytes: int
    notes: list[tuple[str, str]]

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    def messages(self, channel_ids: set[int] | None = None) -> Generator[tuple[int, int, bytes | None], None, None]:
        """``(channel id, log time ns, raw bytes)`` in log order; ``None`` for a record that is damaged."""
        raise NotImplementedError

    def deserialize(self, raw: bytes, channel: Channel) -> Any:
        raise NotImplementedError

    @property
    def total_count(self) -> int:
        return sum(max(c.count, 0) for c in self.channels)

    def damaged(self, exc: BaseException, where: str = "while reading") -> LogError:
        return LogError(
            self.path,
            f"the file is truncated or damaged {where} ({type(exc).__name__}: {exc})",
            "copy the log again from the vehicle; for MCAP try `mcap recover`, for ROS1 `rosbag reindex`",
        )


def _size_of(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _zstd() -> Any:
    """The zstd module rosbags itself uses (the standard library's from Python 3.14)."""
    try:
        from compression import zstd  # type: ignore[import-not-found]
    except ImportError:
        from backports import zstd
    return zstd


def _zstd_limit(compressed_bytes: int) -> int:
    return max(MAX_CHUNK_BYTES, MAX_COMPRESSION_RATIO * compressed_bytes)


def _check_file_compression(folder: Path) -> None:
    """Refuse a ROS2 bag folder compressed per file (zstd) whose files would expand beyond
    :func:`_zstd_limit`, before rosbags decompresses them to a temporary folder. Each file is
    decompressed once as a stream and counted, never held."""
    meta = folder / "metadata.yaml" if folder.is_dir() else None
    if meta is None or not meta.is_file():
        return
    import yaml

    zstd = _zstd()
    try:
        info = (yaml.safe_load(meta.read_text(errors="replace")) or {}).get("rosbag2_bagfile_information", {})
    except yaml.YAMLError:
        return  # rosbags reports a damaged metadata.yaml with its own words
    if str(info.get("compression_mode", "")).lower() != "file":
        return
    for rel in info.get("relative_file_paths", []) or []:
        f = folder / str(rel)
        if not f.is_file():
            continue
        limit, total = _zstd_limit(f.stat().st_size), 0
        try:
            with f.open("rb") as raw, zstd.open(raw, "rb") as stream:
                while block := stream.read(1 << 20):
                    total += len(block)
                    if total > limit:
                        raise LogError(
                            f,
                            f"this zstd-compressed file expands to more than {limit >> 20} MiB, "
                            f"{MAX_COMPRESSION_RATIO}x its size: a damaged file or a decompression bomb",
                            "copy the log again from the vehicle; if it is genuine, write an uncompressed "
                            "copy with `ros2 bag convert` and open that",
                        )
        except zstd.ZstdError as exc:
            raise LogError(f, f"its zstd compression is damaged ({exc})",
                           "copy the log again from the vehicle") from exc


def _decompress_bounded(decompressor: Any, data: bytes) -> bytes:
    """A ROS1 chunk's bytes, refusing more than MAX_CHUNK_BYTES (ValueError: a damaged chunk)."""
    import bz2

    import lz4.frame

    name = getattr(decompressor, "__module__", "") or ""
    if "bz2" in name:
        out = bz2.BZ2Decompressor().decompress(data, max_length=MAX_CHUNK_BYTES + 1)
    elif "lz4" in name:
        out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=MAX_CHUNK_BYTES + 1)
    else:
        out = decompressor(data)
    if len(out) > MAX_CHUNK_BYTES:
        raise ValueError(f"decompresses to more than the {MAX_CHUNK_BYTES >> 20} MiB a chunk may hold")
    return out


class _Typestore:
    """A rosbags typestore built from the definitions stored in the log, plus a default store
    for the types whose definitions are absent. Channels whose definition cannot be parsed are
    marked undecodable (listed, never fatal)."""

    def __init__(self, ros1: bool, definitions: dict[str, tuple[str, str]]) -> None:
        from rosbags.typesys import Stores, get_typestore
        from rosbags.typesys.idl import get_types_from_idl
        from rosbags.typesys.msg import get_types_from_msg

        self.failed: set[str] = set()
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        parsed: dict[str, Any] = {}
        for msgtype, (fmt, text) in definitions.items():
            if not text or msgtype in self.store.fielddefs:
                continue  # standard types keep the store's definition; parsing them is the slow part
            fields = sum(1 for line in text.splitlines() if line.strip() and not line.lstrip().startswith(("#", "MSG:", "=")))
            if len(text) > MAX_DEFINITION_BYTES or fields > MAX_DEFINITION_FIELDS:
                log.warning("the stored definition of %s is too large to parse (%d bytes, %d field lines; "
                            "at most %d and %d)", msgtype, len(text), fields, MAX_DEFINITION_BYTES, MAX_DEFINITION_FIELDS)
                self.failed.add(msgtype)
                continue
            try:
                if fmt == "idl":
                    sep = "=" * 80 + "\n"
                    if text.startswith(f"{sep}IDL: "):
                        for part in text.split(sep)[1:]:
                            parsed.update(get_types_from_idl(part.split("\n", 1)[1]))
                    else:
                        parsed.update(get_types_from_idl(text))
                else:
                    parsed.update(get_types_from_msg(text, msgtype))
            except Exception as exc:  # the typesys parser raises several kinds
                log.warning("cannot parse the stored definition of %s: %.200s", msgtype, exc)
                self.failed.add(msgtype)
        if "tf2_msgs/msg/TFMessage" not in self.store.fielddefs and "tf2_msgs/msg/TFMessage" not in parsed:
            # the Noetic store lacks it; same layout in ROS1 and ROS2
            parsed.update(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        new = {k: v for k, v in parsed.items() if k not in self.store.fielddefs}
        if new:
            try:
                self.store.register(new)
            except Exception:
                # register one by one so that one bad definition does not hide the others
                for name, desc in new.items():
                    try:
                        self.store.register({name: desc})
                    except Exception as exc:
                        log.warning("cannot register the stored definition of %s: %.200s", name, exc)
                        self.failed.add(name)

    def knows(self, msgtype: str) -> bool:
        """True when ``msgtype`` and every type it uses are defined."""
        from rosbags.interfaces import Nodetype

        todo, seen = [msgtype], set()
        while todo:
            name = todo.pop()
            if name in seen:
                continue
            seen.add(name)
            if name in self.failed or name not in self.store.fielddefs:
                return False
            for _fname, desc in self.store.fielddefs[name][1]:
                match desc:
                    case (Nodetype.NAME, str(nested)):  # a nested message
                        todo.append(nested)
                    case (Nodetype.ARRAY | Nodetype.SEQUENCE, ((Nodetype.NAME, str(nested)), _)):  # of messages
                        todo.append(nested)
        return True


class RosbagsSource(Source):
    """ROS1 bags, ROS2 bag folders and lone ``.db3``/``.mcap`` files via rosbags' readers."""

    def __init__(self, path: Path, kind: str) -> None:
        self.path = path
        self.size_bytes = _size_of(path)
        self.notes = []
        self.ros1 = kind == "bag1"
        try:
            if self.ros1:
                from rosbags.rosbag1 import Reader as Reader1

                self.reader: Any = Reader1(path)
            else:
                from rosbags.rosbag2 import Reader as Reader2

                self.reader = Reader2(path)
                _check_file_compression(path)
            self.reader.open()
        except LogError:
            raise
        except Exception as exc:  # rosbags raises ReaderError, AssertionError, struct.error ...
            raise LogError(
                path,
                f"cannot open the {'ROS1 bag' if self.ros1 else 'ROS2 bag'}: its index or "
                f"metadata is damaged ({type(exc).__name__}: {' '.join(str(exc).split()) or 'inconsistent record'})",
                "copy the log again; `rosbag reindex` can rebuild a ROS1 bag's index" if self.ros1 else
                "copy the log again; a .db3 must be the database of a ROS2 bag (messages, topics tables), "
                "and its folder's metadata.yaml must be intact",
            ) from exc
        try:
            conns = list(self.reader.connections)
            defs: dict[str, tuple[str, str]] = {}
            for c in conns:
                fmt = getattr(getattr(c.msgdef, "format", None), "name", "MSG").lower()
                data = getattr(c.msgdef, "data", "") or ""
                if data and c.msgtype not in defs:
                    defs[c.msgtype] = ("idl" if fmt == "idl" else "msg", data)
            self.types = _Typestore(self.ros1, defs)
            self._conns = {}
            self.channels = []
            for i, c in enumerate(conns):
                self._conns[i] = c
                self.channels.append(
                    Channel(
                        id=i,
                        topic=c.topic,
                        msgtype=normalize_type(c.msgtype),
                        encoding="ros1" if self.ros1 else "cdr",
                        count=int(c.msgcount),
                        decodable=self.types.knows(c.msgtype),
                    )
                )
            self._id_of = {id(c): i for i, c in self._conns.items()}
        except Exception as exc:
            self.close()
            raise self.damaged(exc, "in its connection records") from exc

    def _bounded_message_mode(self, connections: list[Any]) -> Iterator[tuple[Any, int, bytes | None]]:
        """rosbags' ``Reader.messages`` for a bag compressed per message, with each message's
        zstd expansion bounded by :func:`_zstd_limit`: a message beyond it is lost (``None``)
        and noted as damage, like a damaged chunk."""
        zstd = _zstd()
        for storage in self.reader.storage.storages:
            connmap = {x.id: y for x in storage.connections for y in connections
                       if y.topic == x.topic and y.msgtype == x.msgtype}
            wanted = [x for x in storage.connections if x.id in connmap]
            if not wanted:
                continue
            for sconn, stamp, data in storage.messages(wanted, None, None):
                limit = _zstd_limit(len(data))
                out = zstd.ZstdDecompressor().decompress(data, max_length=limit + 1)
                if len(out) > limit:
                    self.notes.append(("damaged_chunk", f"a message of {sconn.topic} at {stamp} ns expands to "
                                       f"more than {limit >> 20} MiB, {MAX_COMPRESSION_RATIO}x its compressed "
                                       "size (a decompression bomb?); 1 message lost"))
                    yield connmap[sconn.id], stamp, None
                    continue
                yield connmap[sconn.id], stamp, out

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:  # closing a half-opened reader must not hide the real error
            pass

    def messages(self, channel_ids: set[int] | None = None) -> Generator[tuple[int, int, bytes | None], None, None]:
        ids = sorted(self._conns) if channel_ids is None else sorted(channel_ids)
        if not ids:
            return
        if self.ros1 and hasattr(self.reader, "indexes") and hasattr(self.reader, "chunks"):
            yield from self._bag1_messages(ids)
            return
        conns = [self._conns[i] for i in ids]
        messages = self.reader.messages
        if not self.ros1 and self.reader.compression_mode == "message" and hasattr(
                getattr(self.reader, "storage", None), "storages"):
            messages = self._bounded_message_mode
        try:
            for conn, stamp, raw in messages(connections=conns):
                yield self._id_of[id(conn)], int(stamp), raw
        except LogError:
            raise
        except Exception as exc:
            raise self.damaged(exc) from exc

    def _bag1_messages(self, ids: list[int]) -> Iterator[tuple[int, int, bytes | None]]:
        """ROS1 messages in file order, one chunk at a time, so that a damaged chunk or record
        costs only its own messages: those are yielded with ``raw=None`` (counted as skipped)."""
        from io import BytesIO

        from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

        r = self.reader
        by_conn = {self._conns[i].id: i for i in ids}
        entries = sorted(
            (e.chunk_pos, e.offset, e.time, cid) for conn_id, cid in by_conn.items() for e in r.indexes.get(conn_id, [])
        )
        i = 0
        while i < len(entries):
            pos = entries[i][0]
            j = i
            while j < len(entries) and entries[j][0] == pos:
                j += 1
            try:
                head = r.chunks[pos]
                r.bio.seek(head.datapos)
                chunk = BytesIO(_decompress_bounded(head.decompressor, read_bytes(r.bio, head.datasize)))
            except Exception as exc:  # a damaged chunk: all of its messages are lost
                log.warning("%s: damaged chunk at byte %d (%s); %d message(s) skipped", self.path, pos, exc, j - i)
                self.notes.append(("damaged_chunk", f"chunk at byte {pos} is damaged ({exc}); {j - i} message(s) lost"))
                for _pos, _off, t, cid in entries[i:j]:
                    yield cid, int(t), None
                i = j
                continue
            for _pos, off, t, cid in entries[i:j]:
                try:
                    chunk.seek(off)
                    while True:
                        header = Header.read(chunk)
                        op = header.get_uint8("op")
                        if op != RecordType.CONNECTION:
                            break
                        chunk.seek(read_uint32(chunk), 1)
                    if op != RecordType.MSGDATA:
                        raise ValueError("not a message record")
                    raw = read_bytes(chunk, read_uint32(chunk))
                except Exception:
                    raw = None
                yield cid, int(t), raw
            i = j

    def deserialize(self, raw: bytes, channel: Channel) -> Any:
        name = self._conns[channel.id].msgtype
        if self.ros1:
            return self.types.store.deserialize_ros1(raw, name)
        return self.types.store.deserialize_cdr(raw, name)


class McapSource(Source):
    """A bare ``.mcap`` file (ROS2 CDR or ROS1 message encoding) via ``mcap.reader``."""

    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self.size_bytes = _size_of(path)
        self.notes = []
        self._file = path.open("rb")
        try:
            self.reader = make_reader(self._file, validate_crcs=True)
            summary = self.reader.get_summary()
        except Exception as exc:
            self._file.close()
            raise self.damaged(exc, "in its summary section") from exc
        self._summary = None
        if summary is None:
            # no summary (e.g. a recording that was cut): read channels from a linear scan
            try:
                schemas, channels, counts = self._scan()
            except Exception as exc:
                self._file.close()
                raise self.damaged(exc) from exc
        else:
            schemas, channels = summary.schemas, summary.channels
            self._summary = summary
            stats = summary.statistics
            counts = dict(stats.channel_message_counts) if stats is not None else {}
        self._build(schemas, channels, counts)

    def _scan(self) -> tuple[dict[int, Any], dict[int, Any], dict[int, int]]:
        from mcap.records import Channel as McapChannel
        from mcap.records import Message, Schema
        from mcap.stream_reader import StreamReader

        self._file.seek(0)
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        counts: dict[int, int] = {}
        for rec in StreamReader(self._file, skip_magic=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, McapChannel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
        return schemas, channels, counts

    def _build(self, schemas: dict[int, Any], channels: dict[int, Any], counts: dict[int, int]) -> None:
        encodings = {ch.message_encoding for ch in channels.values()}
        self.ros1 = "ros1" in encodings and "cdr" not in encodings
        defs: dict[str, tuple[str, str]] = {}
        for ch in channels.values():
            sc = schemas.get(ch.schema_id)
            if sc is None or not sc.data:
                continue
            fmt = "idl" if sc.encoding == "ros2idl" else "msg"
            defs.setdefault(normalize_type(sc.name), (fmt, sc.data.decode("utf-8", "replace")))
        self.types = _Typestore(self.ros1, defs)
        self.channels = []
        self._names: dict[int, str] = {}
        self._topics: dict[int, str] = {}
        for cid, ch in sorted(channels.items()):
            sc = schemas.get(ch.schema_id)
            name = normalize_type(sc.name) if sc is not None and sc.name else ""
            enc = "ros1" if ch.message_encoding == "ros1" else "cdr"
            ok = ch.message_encoding in ("ros1", "cdr") and bool(name) and self.types.knows(name)
            self._names[cid] = name
            self._topics[cid] = ch.topic
            self.channels.append(
                Channel(cid, ch.topic, name, enc, int(counts.get(cid, -1)), ok)
            )
        self._by_id = {c.id: c for c in self.channels}

    def close(self) -> None:
        self._file.close()

    def messages(self, channel_ids: set[int] | None = None) -> Generator[tuple[int, int, bytes | None], None, None]:
        topics = None
        if channel_ids is not None:
            topics = sorted({self._topics[i] for i in channel_ids})
            if not topics:
                return
        if self._summary is not None and self._summary.chunk_indexes:
            yield from self._chunked(channel_ids)
            return
        try:
            for _schema, channel, message in self.reader.iter_messages(topics=topics, log_time_order=False):
                if channel_ids is None or channel.id in channel_ids:
                    yield channel.id, int(message.log_time), message.data
        except LogError:
            raise
        except Exception as exc:
            raise self.damaged(exc) from exc

    def _chunked(self, channel_ids: set[int] | None) -> Iterator[tuple[int, int, bytes | None]]:
        """Messages chunk by chunk (file order, CRCs checked): a damaged chunk — unreadable, or
        failing its CRC — costs only its own messages, yielded with ``raw=None`` per its message
        index (counted as skipped)."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        assert self._summary is not None
        for ci in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            listed = set(ci.message_index_offsets)
            if channel_ids is not None and listed and not listed & channel_ids:
                continue
            try:
                self._file.seek(ci.chunk_start_offset + 1 + 8)
                chunk = Chunk.read(ReadDataStream(self._file))
                if chunk.uncompressed_size > MAX_CHUNK_BYTES:
                    raise ValueError(f"declares {chunk.uncompressed_size} bytes uncompressed, more than "
                                     f"the {MAX_CHUNK_BYTES >> 20} MiB a chunk may hold")
                # a chunk failing its CRC is not decoded: its values cannot be trusted, and a
                # flipped byte in a float is a plausible-looking value no later check can catch
                records = breakup_chunk(chunk, validate_crc=True)
            except Exception as exc:
                lost = self._index_counts(ci)
                log.warning("%s: damaged chunk at byte %d (%s); %d message(s) skipped", self.path,
                            ci.chunk_start_offset, exc, sum(lost.values()))
                self.notes.append(("damaged_chunk", f"chunk at byte {ci.chunk_start_offset} is damaged ({exc}); "
                                   f"{sum(lost.values())} message(s) lost"))
                for cid, n in lost.items():
                    if channel_ids is None or cid in channel_ids:
                        for _ in range(n):
                            yield cid, 0, None
                continue
            for rec in records:
                if isinstance(rec, Message) and (channel_ids is None or rec.channel_id in channel_ids):
                    if rec.channel_id in self._topics:
                        yield rec.channel_id, int(rec.log_time), rec.data

    def _index_counts(self, ci: Any) -> dict[int, int]:
        """Messages per channel of a chunk, from its message index records (16 bytes per entry)."""
        import struct

        out: dict[int, int] = {}
        for cid, off in ci.message_index_offsets.items():
            try:
                self._file.seek(off)
                head = self._file.read(1 + 8 + 2 + 4)
                _op, _len, _cid, nbytes = struct.unpack("<BQHI", head)
                out[cid] = nbytes // 16
            except Exception:
                out[cid] = 1  # the index is damaged too: count at least one lost message
        return out

    def deserialize(self, raw: bytes, channel: Channel) -> Any:
        name = self._names[channel.id]
        if channel.encoding == "ros1":
            return self.types.store.deserialize_ros1(raw, name)
        return self.types.store.deserialize_cdr(raw, name)


def open_source(path: Path) -> Source:
    """Open one log file or ROS2 bag folder; raises LogError naming the file when it cannot."""
    kind = detect_kind(path)
    if kind == "carmen":
        raise LogError(path, "a CARMEN log is read as a whole, not as a message source",
                       "open it with mapreview.logs.open_flight")
    if kind == "mcap":
        return McapSource(path)
    if kind == "db3" and (path.parent / "metadata.yaml").is_file():
        # a .db3 inside its bag folder: read the folder, which knows compression and QoS
        path = path.parent
        kind = "rosbag2"
    return RosbagsSource(path, kind)
