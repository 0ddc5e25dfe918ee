"""Logs with several lasers (front and rear, horizontal and vertical): ``open_flight`` picks one
by the documented rule and says which and why, ``--scan-topic`` picks another, and
``mapreview info`` describes every stream instead of refusing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from synthetic.logs import TOPICS, make_messages, write_log

from mapreview import cli
from mapreview.config import Config, LogsConfig
from mapreview.errors import LogError
from mapreview.logs import open_flight

FRONT = TOPICS["scan"]  # "/lidar/front_2d"


def _with_second_laser(rows, topic: str, frame: str, every: int = 1, first_frame: str | None = None):
    """``rows`` plus a copy of the laser's messages (every ``every``-th) on ``topic`` in ``frame``;
    ``first_frame`` renames the frame of the original laser."""
    out, extra = [], []
    k = 0
    for t, ty, d, stamp in rows:
        if t == FRONT:
            if first_frame:
                d = dict(d, header=dict(d["header"], frame_id=first_frame))
            if k % every == 0:
                extra.append((topic, ty, dict(d, header=dict(d["header"], frame_id=frame)), stamp + 1000))
            k += 1
        out.append((t, ty, d, stamp))
    return sorted(out + extra, key=lambda r: r[3])


def _add_static(rows, child: str, quat_xyzw):
    """Add a base_link -> ``child`` transform to the /tf_static message."""
    out = []
    for t, ty, d, stamp in rows:
        if t == "/tf_static":
            tr = {"header": d["transforms"][0]["header"], "child_frame_id": child,
                  "transform": {"translation": {"x": -0.2, "y": 0.0, "z": 0.1},
                                "rotation": dict(zip("xyzw", map(float, quat_xyzw), strict=True))}}
            d = {"transforms": [*d["transforms"], tr]}
        out.append((t, ty, d, stamp))
    return out


PITCH_90 = (0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4))  # scan plane vertical
LEVEL = (0.0, 0.0, np.sin(0.4), np.cos(0.4))  # a yaw only: the plane stays level
UPSIDE_DOWN = (1.0, 0.0, 0.0, 0.0)  # rolled 180°: still level


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_front_and_rear_names_decide(tmp_path: Path, fmt: str) -> None:
    rows, exp = make_messages(seed=2, n_scans=6)
    rows = _with_second_laser(rows, "/lidar/rear_2d", "laser_rear")
    path = write_log(tmp_path / f"two.{fmt}", fmt, rows)
    f = open_flight(path)
    assert f.scan.topic == FRONT and len(f.scan) == 6
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"])
    c = f.scan_choice
    assert c is not None and c.topic == FRONT and c.rule == "name"
    assert c.candidates == (FRONT, "/lidar/rear_2d")
    assert "/lidar/rear_2d looks vertical/rear/tilted" in c.reason and "--scan-topic /lidar/rear_2d" in c.reason
    (issue,) = [i for i in f.report.issues if i.kind == "scan_choice"]
    assert issue.severity.value == "info" and issue.message == c.reason
    # the other laser on request
    g = open_flight(path, LogsConfig(scan_topic="/lidar/rear_2d"))
    assert g.scan.topic == "/lidar/rear_2d" and g.scan.geometry.frame_id == "laser_rear"
    assert g.scan_choice.rule == "configured" and g.scan_choice.candidates[0] == "/lidar/rear_2d"
    with pytest.raises(LogError, match="not in the log"):
        open_flight(path, LogsConfig(scan_topic="/nope"))


def test_tf_static_mounting_decides_when_names_do_not(tmp_path: Path) -> None:
    # neutral names; the vertical laser has more messages, but /tf_static says it stands upright
    rows, _ = make_messages(seed=3, n_scans=8)
    rows = _with_second_laser(rows, "/laser_b", "laser_b", every=2, first_frame="laser_a")
    rows = [(("/laser_a" if t == FRONT else t), ty, d, s) for t, ty, d, s in rows]
    rows = _add_static(_add_static(rows, "laser_a", PITCH_90), "laser_b", UPSIDE_DOWN)
    path = write_log(tmp_path / "mounting.bag", "bag", rows)
    f = open_flight(path)
    assert f.scan.topic == "/laser_b" and len(f.scan) == 4
    assert f.scan_choice.rule == "mounting"
    assert "0° from level" in f.scan_choice.reason and "/laser_a 90° from level" in f.scan_choice.reason
    # the laser offset comes from /tf_static for the chosen laser
    np.testing.assert_allclose(f.T_body_laser.translation_m, [-0.2, 0.0, 0.1])
    # with both level, the count decides
    rows2 = _add_static(_add_static([r for r in rows if r[0] != "/tf_static"] + [
        (t, ty, {"transforms": d["transforms"][:2]}, s) for t, ty, d, s in rows if t == "/tf_static"
    ], "laser_a", LEVEL), "laser_b", LEVEL)
    path2 = write_log(tmp_path / "level.bag", "bag", sorted(rows2, key=lambda r: r[3]))
    f2 = open_flight(path2)
    assert f2.scan.topic == "/laser_a" and f2.scan_choice.rule == "messages"
    assert "most messages (8; /laser_b 4)" in f2.scan_choice.reason


def test_counts_then_order(tmp_path: Path) -> None:
    rows, _ = make_messages(seed=4, n_scans=4)
    rows = [(("/laser_z" if t == FRONT else t), ty, d, s) for t, ty, d, s in rows]
    rows = [r for r in rows if r[0] != "/tf_static"]
    same = [(t, ty, d, s + 1000) for t, ty, d, s in rows if t == "/laser_z"]
    path = write_log(tmp_path / "alike.bag", "bag", sorted(rows + [("/laser_y", *r[1:]) for r in same],
                                                            key=lambda r: r[3]))
    f = open_flight(path)
    assert f.scan.topic == "/laser_y" and f.scan_choice.rule == "order"


def _info(capsys, *args: str) -> tuple[int, str, str]:
    rc = cli.main(["info", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_info_describes_both_lasers_and_the_option(tmp_path: Path, capsys) -> None:
    rows, _ = make_messages(seed=5, n_scans=6)
    rows = _with_second_laser(rows, "/lidar/rear_2d", "laser_rear")
    path = write_log(tmp_path / "two.bag", "bag", rows)
    rc, out, _ = _info(capsys, str(path))
    assert rc == 0
    table = {line.split()[0]: line for line in out.splitlines() if line.startswith("  /")}
    assert table[FRONT].rstrip().endswith("scan (used)")
    assert table["/lidar/rear_2d"].rstrip().endswith("laser, not used")
    assert f"{FRONT} is used, its name looks horizontal/front" in out
    assert "--scan-topic /lidar/rear_2d" in out
    rc, out, _ = _info(capsys, str(path), "--json")
    d = json.loads(out)
    assert d["scan_choice"]["topic"] == FRONT and d["scan_choice"]["options"] == ["--scan-topic /lidar/rear_2d"]
    assert {s["topic"] for s in d["streams"] if s["unused_laser"]} == {"/lidar/rear_2d"}
    rc, out, _ = _info(capsys, str(path), "--scan-topic", "/lidar/rear_2d")
    assert rc == 0 and "/lidar/rear_2d is used, given by --scan-topic" in out


def test_info_reports_a_role_it_cannot_settle_and_open_flight_refuses_it(tmp_path: Path, capsys) -> None:
    rows, _ = make_messages(seed=6, n_scans=5)
    imu2 = [("/sensors/imu_backup", ty, d, s + 1000) for t, ty, d, s in rows if t == TOPICS["imu"]]
    path = write_log(tmp_path / "two_imus.bag", "bag", sorted(rows + imu2, key=lambda r: r[3]))
    with pytest.raises(LogError, match="several imu topics.*--imu-topic"):
        open_flight(path)
    rc, out, _ = _info(capsys, str(path))
    assert rc == 0
    assert "/sensors/imu_backup" in out and TOPICS["imu"] in out
    assert "several imu topics, none used" in out and "--imu-topic" in out
    f = open_flight(path, LogsConfig(imu_topic="/sensors/imu_backup"))
    assert f.imu.topic == "/sensors/imu_backup"


def _two_laser_copy(src: Path, dst: Path, n_scans: int) -> None:
    """The first ``n_scans`` scans of a real ROS1 bag, with every scan also on ``/scan_rear``."""
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(src) as reader, Writer(dst) as writer:
        conns, seen = {}, 0
        for conn, t, raw in reader.messages():
            if conn.topic == "/scan":
                seen += 1
                if seen > n_scans:
                    break
            for topic in (conn.topic, "/scan_rear") if conn.topic == "/scan" else (conn.topic,):
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, conn.msgtype, typestore=store)
                writer.write(conns[topic], t + (1000 if topic == "/scan_rear" else 0), raw)


def test_process_uses_the_default_laser_and_says_so(real_data: Path, tmp_path: Path) -> None:
    from mapreview.pipeline import process

    path = tmp_path / "two_lasers.bag"
    _two_laser_copy(real_data / "scan_tools_demo.bag", path, n_scans=80)
    result = process(path, Config(), out_dir=tmp_path / "out", use_cache=False)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["scan_choice"]["topic"] == "/scan" and report["scan_choice"]["rule"] == "name"
    assert any(i["kind"] == "scan_choice" for i in report["validation"]["issues"])
    assert "laser: 2 laser topics (/scan, /scan_rear): /scan is used" in result.summary()
    other = Config().with_overrides("logs", scan_topic="/scan_rear")
    process(path, other, out_dir=tmp_path / "rear", use_cache=False)
    report = json.loads((tmp_path / "rear" / "report.json").read_text())
    assert report["scan_choice"]["topic"] == "/scan_rear" and report["scan_choice"]["rule"] == "configured"


@pytest.mark.parametrize(
    "name",
    ["datmo_parallel.bag", "datmo_intersection.bag", "cartographer_backpack_2d_tiny.bag", "scan_tools_demo.bag"],
)
def test_info_on_every_real_log_lists_every_stream(real_data: Path, capsys, name: str) -> None:
    from rosbags.rosbag1 import Reader

    with Reader(real_data / name) as r:
        topics = {c.topic for c in r.connections}
    rc, out, _ = _info(capsys, str(real_data / name))
    assert rc == 0
    listed = {line.split()[0] for line in out.split("Streams:")[1].split("\n\n")[0].splitlines()[2:]}
    assert listed == topics


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("bad_scan_tools_demo_corrupt_index.bag", "index or metadata is damaged"),
        ("bad_scan_tools_sparsifier_rosrecord_v1.2.bag", "unsupported legacy bag format"),
    ],
)
def test_info_on_the_broken_real_logs_is_a_clear_error(real_data: Path, capsys, name: str, says: str) -> None:
    rc, out, err = _info(capsys, str(real_data / name))
    assert rc == 1 and out == ""
    assert says in err and str(real_data / name) in err and " — " in err
