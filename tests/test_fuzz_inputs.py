"""Hostile and careless inputs, bounded (fixed seeds): the only outcomes are a Flight or one
MapReviewError line — never another exception — and ``process`` never writes NaN.

The reader's own fuzz over synthetic logs of every container lives in test_logs_bad.py; this
file adds the real bag (truncations and byte flips), a simulated MCAP re-chunked with and
without CRCs (so that flips reach the values), special files, absurd values in every stream,
every configuration key with wrong types, and ``process`` on damaged logs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest
from synthetic.logs import TOPICS, make_messages, mutate, write_log

from mapreview import cli
from mapreview.config import Config, SimConfig
from mapreview.errors import ConfigError, MapReviewError
from mapreview.logs import open_flight
from mapreview.logs.report import format_info, info_dict
from mapreview.types import Flight

HOUR_NS = 3_600_000_000_000


class _Hang(Exception):
    pass


def _alarm(_sig, _frame):
    raise _Hang()


def _check_flight(f: Flight, span_limit_s: float | None) -> None:
    """What reaches the stages: finite values, a timeline without far-off stamps."""
    assert isinstance(f, Flight) and len(f.scan) >= 2
    assert np.all(np.diff(f.scan.stamp_ns) >= 0)
    if span_limit_s is not None:
        assert (f.scan.stamp_ns[-1] - f.scan.stamp_ns[0]) * 1e-9 <= span_limit_s
    if f.imu is not None:
        assert np.isfinite(f.imu.specific_force_mps2).all() and np.isfinite(f.imu.angular_velocity_radps).all()
    if f.height is not None:
        assert np.isfinite(f.height.height_m).all()
    for p in (f.truth, f.reference):
        if p is not None:
            assert np.isfinite(p.position_m).all() and np.isfinite(p.orientation_xyzw).all()
    if f.truth_trees is not None:
        assert np.isfinite(f.truth_trees.xy_m).all() and np.isfinite(f.truth_trees.radius_m).all()
    json.dumps(info_dict(f), allow_nan=False)
    format_info(f)


def _outcome(fn, what: str, span_limit_s: float | None = None) -> str:
    """``"flight"`` or ``"error"``; anything else (another exception, a hang, a multi-line
    message, a Flight with non-finite values) fails the test."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(30)
    try:
        f = fn()
        _check_flight(f, span_limit_s)
        return "flight"
    except MapReviewError as exc:
        text = str(exc)
        assert text and "\n" not in text, f"{what}: the error is not one line: {text!r}"
        return "error"
    except _Hang:
        pytest.fail(f"{what}: did not finish in 30 s")
    except Exception as exc:  # anything else is a bug
        pytest.fail(f"{what}: {type(exc).__name__}: {exc}")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _fuzz(good: bytes, target: Path, seeds: range, span_limit_s: float) -> dict[str, int]:
    out = {"flight": 0, "error": 0}
    for seed in seeds:
        target.write_bytes(mutate(good, seed))
        out[_outcome(lambda: open_flight(target), f"{target.name} seed {seed}", span_limit_s)] += 1
    return out


# ------------------------------------------------------------------------------------------
# logs: a real bag, a simulated MCAP, special files
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_mcap(tmp_path_factory) -> Path:
    """A short simulated forest flight (25 s, 361 beams)."""
    from mapreview.sim import simulate

    out = tmp_path_factory.mktemp("fuzz_sim") / "short.mcap"
    simulate(SimConfig(seed=3, duration_s=25.0, laser_beams=361, area_m=[40.0, 30.0]), out)
    return out


def _rechunk(src: Path, dst: Path, *, crcs: bool) -> Path:
    """``src`` rewritten uncompressed in 64 KiB chunks; without CRCs a flipped byte is a changed
    value that only the validation can catch."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with src.open("rb") as fi, dst.open("wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo, chunk_size=64 << 10, compression=CompressionType.NONE, enable_crcs=crcs)
        w.start(profile="ros2", library="tests")
        schemas: dict[int, int] = {}
        chans: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in chans:
                chans[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                       schemas.get(channel.schema_id, 0))
            w.add_message(chans[channel.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time)
        w.finish()
    return dst


def test_fuzz_real_bag(real_data: Path, tmp_path: Path) -> None:
    good = (real_data / "datmo_parallel.bag").read_bytes()
    span = open_flight(real_data / "datmo_parallel.bag").duration_s
    out = _fuzz(good, tmp_path / "fuzz.bag", range(60), span + 120.0)
    assert sum(out.values()) == 60 and out["error"] > 0 and out["flight"] > 0


@pytest.mark.parametrize("crcs", [True, False], ids=["crc", "no_crc"])
def test_fuzz_simulated_mcap(short_mcap: Path, tmp_path: Path, crcs: bool) -> None:
    src = _rechunk(short_mcap, tmp_path / "chunked.mcap", crcs=crcs)
    span = open_flight(src).duration_s
    out = _fuzz(src.read_bytes(), tmp_path / "fuzz.mcap", range(100, 140), span + 120.0)
    assert sum(out.values()) == 40 and out["error"] > 0 and out["flight"] > 0


def test_crc_damaged_chunk_is_skipped_not_decoded(short_mcap: Path, tmp_path: Path) -> None:
    src = _rechunk(short_mcap, tmp_path / "chunked.mcap", crcs=True)
    whole = open_flight(src)
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0x40  # inside a chunk's records
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    f = open_flight(bad)
    notes = [i for i in f.report.issues if i.kind == "damaged_chunk"]
    assert len(notes) == 1 and "crc" in notes[0].message.lower()
    assert 0 < f.report.skipped_messages < 0.5 * sum(s.count for s in whole.streams)
    # whatever was read is exactly what was written
    keep = np.isin(whole.scan.stamp_ns, f.scan.stamp_ns)
    assert keep.sum() == len(f.scan)
    np.testing.assert_array_equal(f.scan.ranges_m, whole.scan.ranges_m[keep])


def _foreign_sqlite(path: Path) -> Path:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE people (name TEXT, age INTEGER)")
    con.execute("INSERT INTO people VALUES ('ada', 36)")
    con.commit()
    con.close()
    return path


def test_special_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("a flight log? no\n" * 10)
    fifo = tmp_path / "pipe.bag"
    os.mkfifo(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    cases = {
        empty: "empty",
        text: "not a recognised log format",
        fifo: "not a regular file",
        folder: "metadata.yaml",
        _foreign_sqlite(tmp_path / "people.db3"): "database of a ROS2 bag",
        Path("/dev/null"): "not a regular file",
    }
    for path, words in cases.items():
        assert _outcome(lambda p=path: open_flight(p), str(path)) == "error"
        with pytest.raises(MapReviewError, match=re.escape(words)):
            open_flight(path)
    # the configuration file too: a FIFO is refused, not waited on
    with pytest.raises(ConfigError, match="not a regular file"):
        Config.load(fifo)


# ------------------------------------------------------------------------------------------
# absurd values in every stream
# ------------------------------------------------------------------------------------------


def _absurd_rows():
    rows, exp = make_messages(seed=4, n_scans=30, beams=181)
    out = []
    k = {"scan": 0, "imu": 0, "height": 0, "truth": 0}
    role = {TOPICS[r]: r for r in k}
    for topic, ty, d, t in rows:
        r = role.get(topic)
        if r is not None:
            i = k[r]
            k[r] += 1
            d = json.loads(json.dumps(d, default=lambda a: a.tolist()))  # a deep copy
            if r == "scan" and i == 11:
                d["header"]["stamp"]["sec"] += 52_560  # 14.6 h off
            if r == "scan" and i == 12:
                d["ranges"][:5] = [-1e30, 1e30, float("nan"), 0.0, -0.0]
            if r == "scan" and i == 13:
                d["range_max"] = float("nan")  # a damaged geometry: the scan is skipped
            if r == "scan" and i == 14:
                d["angle_increment"] = 1.0  # 180 beams a radian apart
            if r == "imu" and i in (40, 41):
                d["linear_acceleration"]["x"] = 1e308 if i == 40 else float("nan")
            if r == "imu" and i == 42:
                d["angular_velocity"]["z"] = float("inf")
            if r == "imu" and i == 43:
                d["orientation"] = {"x": 1e30, "y": 0.0, "z": 0.0, "w": 1.0}
            if r == "height" and i in (5, 6):
                d["range"] = float("nan") if i == 5 else 1e30
            if r == "truth" and i in (7, 8, 9):
                pos = d["pose"]["pose"]["position"]
                pos["x"] = {7: float("nan"), 8: 1e308, 9: 5e4}[i]
        out.append((topic, ty, d, t))
    for j, (topic, ty, d, t) in enumerate(out):
        if topic == TOPICS["trees"]:
            d = json.loads(json.dumps(d))
            d["markers"][2]["scale"]["x"] = float("nan")
            out[j] = (topic, ty, d, t)
    return out, exp


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_absurd_values_are_findings_and_dropped(tmp_path: Path, fmt: str) -> None:
    rows, exp = _absurd_rows()
    path = write_log(tmp_path / f"absurd.{fmt}", fmt, rows)
    f = open_flight(path)
    _check_flight(f, span_limit_s=10.0)
    found = {(i.stream, i.kind): i.count for i in f.report.issues}
    assert found[(TOPICS["scan"], "stamp_outlier")] == 1
    assert found[(TOPICS["imu"], "imu_absurd")] == 3
    assert found[(TOPICS["imu"], "imu_orientation_invalid")] == 1
    assert found[(TOPICS["height"], "height_absurd")] == 2
    assert found[(TOPICS["truth"], "pose_absurd")] == 3
    assert found[("truth_trees", "tree_absurd")] == 1
    # the 14.6 h stamp is dropped, not reported as a gap; the scans of damaged geometry are
    # skipped and counted; the other scans are kept as written
    assert found[(TOPICS["scan"], "damaged")] == 2 and f.report.skipped_messages == 2
    assert len(f.scan) == 27 and (TOPICS["scan"], "gap") not in found
    keep = [i for i in range(30) if i not in (11, 13, 14)]
    np.testing.assert_array_equal(f.scan.stamp_ns, exp["scan_stamps"][keep])
    assert len(f.imu) == len(exp["imu_stamps"]) - 3 and np.isnan(f.imu.orientation_xyzw).any()
    assert len(f.truth) == 60 - 3 and len(f.height) == 60 - 2 and len(f.truth_trees) == 6
    # the absurd ranges stay (the front-end masks them) and are counted as invalid
    assert found[(TOPICS["scan"], "invalid_ranges")] > 0


def test_nothing_usable_is_refused(tmp_path: Path) -> None:
    rows, _ = make_messages(seed=5, n_scans=3, beams=91)
    bad, k = [], 0
    for topic, ty, d, t in rows:
        if topic == TOPICS["scan"]:
            if k in (1, 2):
                shift = 52_560 if k == 1 else -52_560
                d = dict(d, header=dict(d["header"], stamp={"sec": d["header"]["stamp"]["sec"] + shift, "nanosec": 0}))
            k += 1
        bad.append((topic, ty, d, t))
    # two of the three scans are 14.6 h off (either way): no pair of scans is left
    path = write_log(tmp_path / "two.bag", "bag", bad)
    assert _outcome(lambda: open_flight(path), "two scans") == "error"
    with pytest.raises(MapReviewError, match="fewer than 2 usable scans"):
        open_flight(path)


# ------------------------------------------------------------------------------------------
# every configuration key with wrong types
# ------------------------------------------------------------------------------------------

WRONG = ["four", [1, 2], {"a": 1}, True, 2.5, -1, 0, float("nan"), float("inf"), -1e300, 10**30, None]


def _kind(default):
    if isinstance(default, bool):
        return bool
    if isinstance(default, (int, float, str, list)):
        return type(default)
    return None  # optional: several types


def test_every_config_key_with_wrong_values() -> None:
    refused = accepted = 0
    for section in dataclasses.fields(Config):
        for f in dataclasses.fields(section.default_factory()):
            default = getattr(section.default_factory(), f.name)
            key = f"{section.name}.{f.name}"
            for value in WRONG:
                try:
                    c = Config.from_dict({section.name: {f.name: value}})
                except ConfigError as exc:
                    text = str(exc)
                    assert key in text and "\n" not in text, text
                    refused += 1
                    continue
                except Exception as exc:
                    pytest.fail(f"{key} = {value!r}: {type(exc).__name__}: {exc}")
                accepted += 1
                got = getattr(getattr(c, section.name), f.name)
                kind = _kind(default)
                if isinstance(value, float) and not math.isfinite(value):
                    pytest.fail(f"{key} accepted {value!r}")
                if kind is bool:
                    assert value is None or got is value, f"{key} accepted {value!r} as {got!r}"
                elif kind is int:
                    assert value is None or (type(value) is int), f"{key} accepted {value!r}"
                elif kind is float:
                    assert value is None or (type(value) in (int, float)), f"{key} accepted {value!r}"
                elif kind is str:
                    assert value is None or isinstance(value, str), f"{key} accepted {value!r}"
                elif kind is list:
                    assert value is None or isinstance(value, list), f"{key} accepted {value!r}"
                # what was accepted survives a dump and a load unchanged
                assert Config.from_dict(c.to_dict()) == c
    assert refused > 10 * accepted


def test_cli_refuses_a_bad_config_before_running(tmp_path: Path, capsys, sample_logs: Path) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("backend:\n  window_s: .nan\n")
    out = tmp_path / "out"
    assert cli.main(["process", str(sample_logs / "forest_loop.mcap"), "--config", str(cfg), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "backend.window_s" in err and "finite" in err
    assert not out.exists()
    # the command-line options go through the same checks
    assert cli.main(["info", str(sample_logs / "forest_loop.mcap"), "--scan-topic", ""]) == 1
    assert "logs.scan_topic" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["file", "below_file", "proc", "sys"])
def test_process_refuses_an_unwritable_out_first(tmp_path: Path, capsys, sample_logs: Path, where: str) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = {"file": afile, "below_file": afile / "sub", "proc": Path("/proc/mapreview_out"),
           "sys": Path("/sys/kernel")}[where]
    if where == "sys" and not Path("/sys/kernel").is_dir():
        pytest.skip("no /sys/kernel here")
    assert cli.main(["process", str(sample_logs / "forest_loop.mcap"), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(out) in err and "--out" in err
    assert "read" not in err  # refused before the pipeline ran


# ------------------------------------------------------------------------------------------
# process on damaged logs: no NaN in any output
# ------------------------------------------------------------------------------------------


def _assert_no_nan(out: Path) -> None:
    import open3d as o3d

    token = re.compile(r"(?<![A-Za-z_])(nan|inf|infinity)(?![A-Za-z_])", re.IGNORECASE)
    checked = 0
    for path in sorted(out.iterdir()):
        if path.is_dir():
            continue
        if path.suffix == ".ply":
            pts = np.asarray(o3d.io.read_point_cloud(str(path)).points)
            assert len(pts) and np.isfinite(pts).all(), path
        elif path.suffix in (".tum", ".csv", ".g2o", ".json", ".yaml", ".txt"):
            text = path.read_text()
            if path.suffix == ".json":
                json.loads(text, parse_constant=lambda c, name=path.name: pytest.fail(f"{name}: {c}"))
                text = re.sub(r'"message": "[^"]*"', "", text)  # findings quote the log ("NaN 0")
            bad = token.search(text)
            assert bad is None, f"{path.name}: {bad.group(0) if bad else ''}"
        checked += 1
    assert checked >= 8


def _edit_bag(src: Path, dst: Path, edits: dict[tuple[str, int], callable]) -> Path:
    """Copy a ROS1 bag, replacing the raw bytes of chosen messages ``(topic, index)``."""
    from rosbags.rosbag1 import Reader, Writer

    count: dict[str, int] = {}
    with Reader(src) as r, Writer(dst) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                        callerid=c.ext.callerid, latching=c.ext.latching) for c in r.connections}
        for c, t, raw in r.messages():
            k = count.get(c.topic, 0)
            count[c.topic] = k + 1
            fn = edits.get((c.topic, k))
            w.write(conns[c.id], t, fn(raw) if fn else raw)
    return dst


def _header_end(raw: bytes) -> int:
    (n,) = struct.unpack_from("<I", raw, 12)  # seq, sec, nsec, then the frame id
    return 16 + n


def _set_f64(offset_after_header: int, value: float):
    def edit(raw: bytes) -> bytes:
        at = _header_end(raw) + offset_after_header
        return raw[:at] + struct.pack("<d", value) + raw[at + 8:]
    return edit


def _shift_sec(seconds: int):
    def edit(raw: bytes) -> bytes:
        (sec,) = struct.unpack_from("<I", raw, 4)
        return raw[:4] + struct.pack("<I", (sec + seconds) % 2**32) + raw[8:]
    return edit


def test_process_damaged_real_bag_writes_no_nan(real_data: Path, tmp_path: Path) -> None:
    # the defects of one flipped byte each: a scan 14.6 h off, a NaN and a 1e308 ground-truth
    # position, an IMU sample of 1e308 m/s^2 (Imu: orientation, its covariance, angular
    # velocity, its covariance, then the linear acceleration)
    bag = _edit_bag(real_data / "datmo_parallel.bag", tmp_path / "damaged.bag", {
        ("/scan", 100): _shift_sec(52_560),
        ("/ego_pose", 500): _set_f64(0, float("nan")),
        ("/ego_pose", 900): _set_f64(8, 1e308),
        ("/imu/data", 300): _set_f64(8 * (4 + 9 + 3 + 9), 1e308),
    })
    f = open_flight(bag)
    kinds = {i.kind for i in f.report.issues}
    assert {"stamp_outlier", "pose_absurd", "imu_absurd"} <= kinds
    assert cli.main(["process", str(bag), "--out", str(tmp_path / "out")]) == 0
    _assert_no_nan(tmp_path / "out")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["validation"]["issues"]


def test_process_flipped_simulated_mcap_writes_no_nan(short_mcap: Path, tmp_path: Path) -> None:
    # no CRCs: the flips reach the values; 40 flipped bytes in the second half of the file
    src = _rechunk(short_mcap, tmp_path / "nocrc.mcap", crcs=False)
    data = bytearray(src.read_bytes())
    rng = np.random.default_rng(7)
    for pos in rng.integers(len(data) // 2, len(data) - 4096, 40):
        data[pos] ^= int(rng.integers(1, 256))
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    code = cli.main(["process", str(bad), "--out", str(tmp_path / "out")])
    if code == 0:
        _assert_no_nan(tmp_path / "out")
    else:  # refused with one clear line is allowed too, but must not be what happens here
        pytest.fail("process refused a log with 40 flipped bytes")


def test_process_across_a_lost_chunk_with_a_short_window(short_mcap: Path, tmp_path: Path) -> None:
    # a chunk failing its CRC leaves a gap in every stream; with a window shorter than the gap
    # and than the keyframe spacing, the smoother must still give every keyframe its estimate
    # (it used to marginalize poses in the update that added them: IndexError 'x0')
    src = _rechunk(short_mcap, tmp_path / "crc.mcap", crcs=True)
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0x40
    bad = tmp_path / "lost_chunk.mcap"
    bad.write_bytes(bytes(data))
    f = open_flight(bad)
    steps = np.diff(f.scan.stamp_ns) * 1e-9
    window_s = 0.5 * float(np.median(steps))
    assert steps.max() > 4 * window_s
    cfg = tmp_path / "short_window.yaml"
    cfg.write_text(f"backend:\n  window_s: {window_s:.4f}\n")
    assert cli.main(["process", str(bad), "--config", str(cfg), "--out", str(tmp_path / "out")]) == 0
    _assert_no_nan(tmp_path / "out")
    window = np.loadtxt(tmp_path / "out" / "trajectory_window.tum")
    frontend = np.loadtxt(tmp_path / "out" / "trajectory_frontend.tum")
    assert window.shape == frontend.shape


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_decompression_bomb_chunk_is_refused(tmp_path: Path, monkeypatch, compression: str) -> None:
    # a chunk holding 8 MiB of zeros (a few hundred bytes compressed) against a 1 MiB bound:
    # refused as damaged after decompressing at most the bound; the other chunks are read
    from rosbags.rosbag1 import Writer
    from synthetic.logs import _obj, _store

    import mapreview.logs.sources as sources

    monkeypatch.setattr(sources, "MAX_CHUNK_BYTES", 1 << 20)
    rows, exp = make_messages(seed=6, n_scans=30, beams=181)
    store = _store(True)
    p = tmp_path / f"bomb_{compression}.bag"
    w = Writer(p)
    w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    w.chunk_threshold = 16_000
    with w:
        conns = {}
        blob = w.add_connection("/blob", "my_pkg/msg/Blob", msgdef="uint8[] data\n", md5sum="0" * 32)
        for k, (topic, ty, d, t) in enumerate(rows):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, ty, typestore=store)
            w.write(conns[topic], t, store.serialize_ros1(_obj(store, ty, d), ty))
            if k == len(rows) // 2:
                n = 8 << 20
                w.write(blob, t, struct.pack("<I", n) + bytes(n))
    assert p.stat().st_size < 2 << 20
    f = open_flight(p)
    notes = [i for i in f.report.issues if i.kind == "damaged_chunk"]
    assert len(notes) == 1 and "MiB a chunk may hold" in notes[0].message
    assert 0 < len(exp["scan_stamps"]) - len(f.scan) <= 6


@pytest.mark.parametrize("mode", ["file", "message"])
def test_ros2_zstd_bomb_is_refused(tmp_path: Path, monkeypatch, mode: str) -> None:
    # a ROS2 bag folder compressed with zstd holding one scan of 8 MiB of zeros (a few KB
    # compressed) against a 1 MiB bound: per file, the folder is refused before rosbags
    # decompresses it; per message, that one scan is lost and noted, the others are read
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from synthetic.logs import _obj, _store

    import mapreview.logs.sources as sources

    monkeypatch.setattr(sources, "MAX_CHUNK_BYTES", 1 << 20)
    rows, exp = make_messages(seed=7, n_scans=30, beams=181)

    def bag(path: Path, bomb: bool) -> Path:
        store = _store(False)
        w = Writer(path, version=9)
        w.set_compression(CompressionMode[mode.upper()], CompressionFormat.ZSTD)
        with w:
            conns = {}
            for k, (topic, ty, d, t) in enumerate(rows):
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, ty, typestore=store)
                if bomb and ty.endswith("LaserScan") and k > len(rows) // 2:
                    d = {**d, "ranges": np.zeros(2 << 20, np.float32), "intensities": np.zeros(0, np.float32)}
                    bomb = False
                w.write(conns[topic], t, store.serialize_cdr(_obj(store, ty, d), ty))
        return path

    good = open_flight(bag(tmp_path / "good", bomb=False))
    assert len(good.scan) == len(exp["scan_stamps"])
    bad = bag(tmp_path / "bomb", bomb=True)
    assert sum(p.stat().st_size for p in bad.rglob("*") if p.is_file()) < 1 << 20
    if mode == "file":
        with pytest.raises(MapReviewError, match="decompression bomb") as err:
            open_flight(bad)
        assert "bomb.db3.zstd" in str(err.value) and "ros2 bag convert" in str(err.value)
    else:
        f = open_flight(bad)
        notes = [i for i in f.report.issues if i.kind == "damaged_chunk"]
        assert len(notes) == 1 and "decompression bomb" in notes[0].message
        assert len(f.scan) == len(exp["scan_stamps"]) - 1
