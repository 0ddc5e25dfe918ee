"""The six real logs of ``shared/data/real`` (see its README): a Flight with the README's
counts, or the clear error it describes. Also ``mapreview info`` on a real log."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapreview import cli
from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.logs import open_flight
from mapreview.logs.report import format_info, info_dict


def test_datmo_parallel(real_data: Path) -> None:
    f = open_flight(real_data / "datmo_parallel.bag")
    assert f.scan.topic == "/scan" and f.scan.msg_type == "sensor_msgs/msg/LaserScan"
    assert f.scan.ranges_m.shape == (219, 360) and f.scan.ranges_m.dtype == np.float32
    g = f.scan.geometry
    assert np.degrees(g.angle_increment_rad) == pytest.approx(1.0, abs=0.01)
    assert (g.range_min_m, g.range_max_m) == pytest.approx((0.15, 8.0))
    assert f.duration_s == pytest.approx(17.0, abs=0.3)
    assert f.imu is not None and f.imu.topic == "/imu/data"
    assert f.report.stats["streams"]["/imu/data"]["rate_hz"] == pytest.approx(83.5, abs=0.5)
    # ground truth: the ego car's motion capture, not the other car's
    assert f.truth is not None and f.truth.topic == "/ego_pose"
    assert f.truth.msg_type == "geometry_msgs/msg/PoseStamped" and f.truth.frame_id == "map"
    path_m = np.linalg.norm(np.diff(f.truth.position_m[:, :2], axis=0), axis=1).sum()
    assert path_m == pytest.approx(15.7, abs=0.3)
    roles = {s.topic: s.role for s in f.streams}
    assert roles["/red_pose"] == "" and roles["/rc_inputs"] == ""  # custom barc type: listed, not fatal
    types = {s.topic: s.msg_type for s in f.streams}
    assert types["/wheel_speeds"] == "barc/msg/Encoder"
    assert f.report.skipped_messages == 0
    assert 0.3 < f.report.stats["invalid_range_share"] < 0.8  # an arena: many beams see nothing within 8 m


def test_datmo_intersection(real_data: Path) -> None:
    f = open_flight(real_data / "datmo_intersection.bag")
    assert f.scan.ranges_m.shape == (85, 360)
    assert f.duration_s == pytest.approx(6.5, abs=0.2)
    assert f.imu is not None and len(f.imu) == 651
    assert {s.msg_type for s in f.streams} >= {"barc/msg/Encoder", "barc/msg/ECU"}


def test_cartographer_multiecho(real_data: Path) -> None:
    path = real_data / "cartographer_backpack_2d_tiny.bag"
    f = open_flight(path, LogsConfig(laser_in_body=[0.1007, 0.0, 0.0558, 0.0]))
    assert f.scan.msg_type == "sensor_msgs/msg/MultiEchoLaserScan"
    assert f.scan.ranges_m.shape == (222, 1079)
    g = f.scan.geometry
    assert np.degrees(g.angle_increment_rad) == pytest.approx(0.25, abs=0.001)
    assert g.angle_min_rad == pytest.approx(-2.35, abs=0.01)
    assert (g.range_min_m, g.range_max_m) == pytest.approx((0.023, 60.0))
    assert f.duration_s == pytest.approx(6.3, abs=0.1)
    assert f.report.stats["streams"]["imu"]["rate_hz"] == pytest.approx(200.0, rel=0.02)
    np.testing.assert_allclose(f.T_body_laser.translation_m, [0.1007, 0.0, 0.0558])
    assert f.truth is None
    # some beams have two or three echoes: the echo choice changes those ranges only
    last = open_flight(path, LogsConfig(echo="last"))
    differ = f.scan.ranges_m != last.scan.ranges_m
    assert 0 < differ.mean() < 0.2
    assert np.all(last.scan.ranges_m[differ] > f.scan.ranges_m[differ])  # later echoes are farther


def test_scan_tools_demo(real_data: Path) -> None:
    f = open_flight(real_data / "scan_tools_demo.bag")
    assert f.scan.ranges_m.shape == (360, 681)
    g = f.scan.geometry
    assert np.degrees(g.angle_increment_rad) == pytest.approx(0.352, abs=0.001)
    assert g.angle_min_rad == pytest.approx(-2.086, abs=0.002)
    assert g.range_max_m == pytest.approx(5.6)
    assert f.imu is None and f.truth is None
    assert f.report.stats["streams"]["/scan"]["rate_hz"] == pytest.approx(10.0, rel=0.05)


def test_corrupt_index_is_a_clear_error(real_data: Path) -> None:
    path = real_data / "bad_scan_tools_demo_corrupt_index.bag"
    with pytest.raises(LogError) as err:
        open_flight(path)
    assert err.value.path == path
    assert "damaged" in err.value.problem and "reindex" in err.value.remedy
    assert err.value.__cause__ is not None


def test_legacy_rosrecord_is_unsupported(real_data: Path) -> None:
    path = real_data / "bad_scan_tools_sparsifier_rosrecord_v1.2.bag"
    with pytest.raises(LogError) as err:
        open_flight(path)
    assert err.value.path == path
    assert "unsupported" in err.value.problem and "V1.2" in err.value.problem
    assert err.value.remedy


def test_info_text_and_json(real_data: Path) -> None:
    f = open_flight(real_data / "datmo_parallel.bag")
    text = format_info(f)
    for needle in ("/scan", "/imu/data", "/ego_pose", "beams 360", "Validation", "barc/msg/ECU"):
        assert needle in text
    d = info_dict(f)
    json.dumps(d)  # serialisable
    assert d["laser"]["beams"] == 360 and d["laser"]["scans"] == 219
    assert {s["topic"]: s["role"] for s in d["streams"]}["/ego_pose"] == "truth"


def test_cli_info(real_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = real_data / "cartographer_backpack_2d_tiny.bag"
    assert cli.main(["info", str(log)]) == 0
    out = capsys.readouterr().out
    assert "horizontal_laser_2d" in out and "MultiEchoLaserScan" in out and "beams 1079" in out
    assert cli.main(["info", "--json", "--echo", "last", str(log)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["laser"]["beams"] == 1079 and d["imu"]["count"] == 1243


def test_cli_bad_log_exit_code_without_traceback(real_data: Path) -> None:
    bad = real_data / "bad_scan_tools_sparsifier_rosrecord_v1.2.bag"
    proc = subprocess.run([sys.executable, "-m", "mapreview.cli", "info", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert str(bad) in proc.stderr and "unsupported" in proc.stderr


@pytest.mark.parametrize("echo", ["first", "strongest", "last"])
def test_multiecho_fast_path_matches_full_deserialization(real_data: Path, echo: str) -> None:
    from rosbags.highlevel import AnyReader

    from mapreview.logs import decode

    with AnyReader([real_data / "cartographer_backpack_2d_tiny.bag"]) as reader:
        conns = [c for c in reader.connections if c.topic == "horizontal_laser_2d"]
        for k, (conn, _t, raw) in enumerate(reader.messages(conns)):
            if k % 20:
                continue
            fast = decode.multiecho(raw, "ros1", echo)
            slow = decode.scan_from_object(reader.deserialize(raw, conn.msgtype), True, echo)
            np.testing.assert_array_equal(fast.ranges, slow.ranges)
            np.testing.assert_array_equal(fast.intensities, slow.intensities)
            assert fast.header == slow.header and fast.angle_min == pytest.approx(slow.angle_min)
