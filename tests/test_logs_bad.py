"""Bad input gives one clear LogError (file, problem, remedy); damaged messages are skipped and
counted; a fuzzed log either reads or raises LogError, never anything else."""

from __future__ import annotations

import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from synthetic.logs import TOPICS, make_messages, mutate, write_log

from mapreview.errors import LogError
from mapreview.logs import open_flight
from mapreview.types import Flight


def _err(path: Path) -> LogError:
    with pytest.raises(LogError) as err:
        open_flight(path)
    e = err.value
    assert e.problem and e.remedy, "every LogError says the problem and what to do"
    return e


def test_missing_file(tmp_path: Path) -> None:
    e = _err(tmp_path / "nope.bag")
    assert e.path == tmp_path / "nope.bag" and "no such file" in e.problem


def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "empty.mcap"
    p.write_bytes(b"")
    assert "empty" in _err(p).problem


def test_not_a_log(tmp_path: Path) -> None:
    p = tmp_path / "notes.bag"
    p.write_text("just some text\n")
    e = _err(p)
    assert "not a recognised log format" in e.problem and ".mcap" in e.remedy


def test_folder_without_metadata(tmp_path: Path) -> None:
    assert "metadata.yaml" in _err(tmp_path).problem


def test_log_without_messages(tmp_path: Path) -> None:
    rows, _ = make_messages(n_scans=1)
    p = write_log(tmp_path / "none.bag", "bag", [])
    assert "no messages" in _err(p).problem
    assert rows  # the helper itself makes messages; the log above has none


def test_log_without_laser(tmp_path: Path) -> None:
    rows, _ = make_messages(n_scans=3)
    p = write_log(tmp_path / "nolaser.mcap", "mcap", [r for r in rows if r[0] != TOPICS["scan"]])
    e = _err(p)
    assert "no laser stream" in e.problem and TOPICS["imu"] in e.problem


@pytest.mark.parametrize("fmt,name", [("bag", "t.bag"), ("mcap", "t.mcap")])
def test_truncated_file(tmp_path: Path, fmt: str, name: str) -> None:
    rows, _ = make_messages(n_scans=10)
    p = write_log(tmp_path / name, fmt, rows)
    data = p.read_bytes()
    cut = tmp_path / f"cut_{name}"
    cut.write_bytes(data[: len(data) // 2])
    e = _err(cut)
    assert e.path == cut and ("damaged" in e.problem or "truncated" in e.problem)
    assert e.__cause__ is not None


def test_damaged_messages_are_skipped_and_counted(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from synthetic.logs import _obj, _store

    rows, exp = make_messages(n_scans=12)
    store = _store(True)
    p = tmp_path / "damaged.bag"
    broken = {3, 7}
    k = 0
    with Writer(p) as w:
        conns = {}
        for topic, ty, d, t in rows:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, ty, typestore=store)
            raw = store.serialize_ros1(_obj(store, ty, d), ty)
            if topic == TOPICS["scan"]:
                if k in broken:
                    raw = raw[:40]  # cut inside the ranges array
                k += 1
            w.write(conns[topic], t, raw)
    f = open_flight(p)
    assert len(f.scan) == 10 and f.report.skipped_messages == 2
    keep = [i for i in range(12) if i not in broken]
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"][keep])
    issue = [i for i in f.report.issues if i.kind == "damaged"]
    assert issue and issue[0].count == 2 and issue[0].stream == TOPICS["scan"]


def test_unknown_custom_type_is_listed_not_fatal(tmp_path: Path) -> None:
    from mcap.writer import Writer

    rows, _ = make_messages(n_scans=3)
    p = write_log(tmp_path / "base.mcap", "mcap", rows)
    # a second file with a custom type whose schema is given, and one whose schema is garbage
    q = tmp_path / "custom.mcap"
    with q.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="tests")
        s1 = w.register_schema("my_pkg/msg/Wind", "ros2msg", b"float64 speed_mps\nfloat64 direction_rad\n")
        s2 = w.register_schema("my_pkg/msg/Broken", "ros2msg", b"this is not ::: a definition\n")
        c1 = w.register_channel("/weather/wind", "cdr", s1)
        c2 = w.register_channel("/weird", "cdr", s2)
        for i in range(4):
            w.add_message(c1, log_time=rows[0][3] + i, data=b"\x00\x01\x00\x00" + b"\x00" * 16, publish_time=0)
            w.add_message(c2, log_time=rows[0][3] + i, data=b"\x00\x01\x00\x00", publish_time=0)
        w.finish()
    f = open_flight([p, q])
    st = {s.topic: s for s in f.streams}
    assert st["/weather/wind"].role == "" and st["/weather/wind"].msg_type == "my_pkg/msg/Wind"
    assert st["/weird"].count == 4 and st["/weird"].role == ""
    assert any(i.kind == "unknown_type" and i.stream == "/weird" for i in f.report.issues)


# ------------------------------------------------------------------------------------------
# fuzz: truncate and flip bytes; the only outcomes allowed are a Flight or a LogError
# ------------------------------------------------------------------------------------------


class _Hang(Exception):
    pass


def _alarm(_sig, _frame):
    raise _Hang()


def _fuzz(good: bytes, target: Path, seeds: range) -> dict[str, int]:
    outcomes = {"flight": 0, "logerror": 0}
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        for seed in seeds:
            target.write_bytes(mutate(good, seed))
            signal.alarm(20)
            try:
                result = open_flight(target)
                assert isinstance(result, Flight)
                outcomes["flight"] += 1
            except LogError as exc:
                assert exc.problem and exc.path == target
                outcomes["logerror"] += 1
            except _Hang:
                pytest.fail(f"seed {seed}: open_flight did not finish in 20 s")
            except Exception as exc:  # anything else is a bug
                pytest.fail(f"seed {seed}: {type(exc).__name__}: {exc}")
            finally:
                signal.alarm(0)
    finally:
        signal.signal(signal.SIGALRM, old)
    return outcomes


@pytest.mark.parametrize("fmt,name", [("bag", "f.bag"), ("mcap", "f.mcap"), ("db3", "f.db3")])
def test_fuzz_synthetic(tmp_path: Path, fmt: str, name: str) -> None:
    rows, _ = make_messages(seed=11, n_scans=8, beams=181)
    made = write_log(tmp_path / ("dir" if fmt == "db3" else name), fmt, rows)
    src = next(made.glob("*.db3")) if fmt == "db3" else made
    out = _fuzz(src.read_bytes(), tmp_path / f"fuzz_{name}", range(80))
    assert sum(out.values()) == 80
    assert out["logerror"] > 0  # truncations must be caught


def test_fuzz_real_log(real_data: Path, tmp_path: Path) -> None:
    good = (real_data / "scan_tools_demo.bag").read_bytes()
    out = _fuzz(good, tmp_path / "fuzz_real.bag", range(40))
    assert sum(out.values()) == 40 and out["logerror"] > 0


def test_fuzz_copy_is_readable(real_data: Path, tmp_path: Path) -> None:
    # the fuzz harness itself: an untouched copy reads as a Flight
    shutil.copy(real_data / "scan_tools_demo.bag", tmp_path / "copy.bag")
    assert len(open_flight(tmp_path / "copy.bag").scan) == 360


def test_damaged_chunk_costs_only_its_messages(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Reader, Writer
    from synthetic.logs import _obj, _store

    rows, exp = make_messages(n_scans=30, beams=361)
    store = _store(True)
    p = tmp_path / "chunks.bag"
    w = Writer(p)
    w.set_compression(Writer.CompressionFormat.BZ2)  # bz2 has a CRC: damage is always detected
    w.chunk_threshold = 20_000  # many small chunks
    with w:
        conns = {}
        for topic, ty, d, t in rows:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, ty, typestore=store)
            w.write(conns[topic], t, store.serialize_ros1(_obj(store, ty, d), ty))
    with Reader(p) as r:
        chunks = sorted(r.chunks.items())
        assert len(chunks) > 5
        pos, head = chunks[len(chunks) // 2]
    data = bytearray(p.read_bytes())
    data[head.datapos + head.datasize // 2] ^= 0xFF
    p.write_bytes(bytes(data))

    f = open_flight(p)
    assert 0 < f.report.skipped_messages < len(rows) // 3
    assert any(i.kind == "damaged_chunk" for i in f.report.issues)
    lost = 30 - len(f.scan)
    assert lost <= 5
    # the scans that remain are exactly the written ones
    keep = np.isin(exp["scan_stamps"], f.scan.stamp_ns)
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"][keep])
