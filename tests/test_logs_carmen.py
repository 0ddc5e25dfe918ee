"""CARMEN logs: hand-made small logs round-trip through ``open_flight`` (FLASER, ROBOTLASER1,
plain and gzip, PARAM geometry and offset, corrected or raw poses), damage is skipped with line
numbers or refused, other message types are listed; ``mapreview info`` reads the shared logs."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from synthetic.carmen import flaser_log, flaser_ranges, write_text_log

from mapreview import cli
from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.logs import open_flight
from mapreview.logs.carmen import carmen_angle_increment
from mapreview.logs.sources import detect_kind

SHARED = ["intel-corrected.log.gz", "aces-corrected.log.gz", "freiburg-101-corrected.log.gz"]










@pytest.mark.parametrize("name", ["run-corrected.log", "run-corrected.clf.gz", "odd_name.dat"])
def test_flaser_round_trip(tmp_path: Path, name: str) -> None:
    text, poses = flaser_log(params=("robot_frontlaser_offset 0.12", "robot_front_laser_max 80.99"))
    p = write_text_log(tmp_path / name, text)
    assert detect_kind(p) == "carmen"  # by content, whatever the name
    f = open_flight(p)
    assert len(f.scan) == 6 and f.scan.ranges_m.shape == (6, 180)
    g = f.scan.geometry
    assert g.angle_min_rad == pytest.approx(-math.pi / 2) and g.angle_increment_rad == pytest.approx(math.radians(1))
    assert g.range_max_m == pytest.approx(80.99)
    assert np.isposinf(f.scan.ranges_m[:, 5]).all()  # 81.91 m: no return
    np.testing.assert_allclose(f.scan.ranges_m[2, :5], flaser_ranges(180, 2)[:5], atol=1e-5)
    np.testing.assert_array_equal(f.scan.stamp_ns, (np.round((10.0 + 2.5 * np.arange(6)) * 1e9)).astype(np.int64))
    np.testing.assert_allclose(f.T_body_laser.translation_m, [0.12, 0.0, 0.0])
    roles = {s.topic: s.role for s in f.streams}
    assert roles["FLASER"] == "scan" and roles["ODOM"] == "odometry" and roles["NEFF"] == ""
    assert roles["PARAM"] == ""
    if "corrected" in name:
        # odometry equal to the laser poses in a corrected log: the poses are the reference,
        # the odometry is that same reference
        assert f.truth is not None and roles["FLASER.pose"] == "truth"
        np.testing.assert_allclose(f.truth.poses2d, poses, atol=1e-6)
        assert f.odometry_is_reference
    else:
        assert f.truth is None and not f.odometry_is_reference
    assert f.odometry is not None and len(f.odometry) == 6


def test_raw_odometry_beside_corrected_poses(tmp_path: Path) -> None:
    """Laser poses that differ from their odom fields: the poses are corrected (reference) and
    the odometry is raw wheel odometry the front-end may use, whatever the file name."""
    text, poses = flaser_log(odom_offset=0.3)
    f = open_flight(write_text_log(tmp_path / "raw.log", text))
    assert f.truth is not None and not f.odometry_is_reference
    np.testing.assert_allclose(f.odometry.poses2d[:, 0], poses[:, 0] + 0.3, atol=1e-6)
    # the configuration can say otherwise
    g = open_flight(tmp_path / "raw.log", LogsConfig(carmen_poses="odometry"))
    assert g.truth is None


def test_geometry_from_params_and_beam_counts(tmp_path: Path) -> None:
    assert carmen_angle_increment(360) == pytest.approx(math.radians(0.5))
    assert carmen_angle_increment(401) == pytest.approx(math.radians(0.25))
    assert carmen_angle_increment(91) == pytest.approx(math.pi / 90)
    text, _ = flaser_log(beams=360)
    assert open_flight(write_text_log(tmp_path / "a.log", text)).scan.geometry.angle_increment_rad == pytest.approx(math.radians(0.5))
    text, _ = flaser_log(beams=100, params=("laser_front_laser_fov 100", "laser_front_laser_resolution 1.0"))
    g = open_flight(write_text_log(tmp_path / "b.log", text)).scan.geometry
    assert g.angle_min_rad == pytest.approx(-math.radians(50)) and g.angle_increment_rad == pytest.approx(math.radians(1))


def test_robotlaser1(tmp_path: Path) -> None:
    n = 5
    lines = []
    for k in range(n):
        x, y, th = 1.0 * k, 0.0, 0.2 * k
        # the laser 0.2 m ahead of the robot centre
        lx, ly = x + 0.2 * math.cos(th), y + 0.2 * math.sin(th)
        rs = " ".join(["1.5"] * 181)
        rem = " ".join(["7"] * 181)
        t = 100.0 + k
        lines.append(f"ROBOTLASER1 0 -1.5708 3.14159 0.0174533 50.0 0.01 0 181 {rs} 181 {rem} "
                     f"{lx} {ly} {th} {x} {y} {th} 0.5 0.1 0.3 0.2 0 {t} host {t}")
    f = open_flight(write_text_log(tmp_path / "rl.gz", "\n".join(lines) + "\n"))
    g = f.scan.geometry
    assert g.n_beams == 181 and g.range_max_m == 50.0 and g.angle_min_rad == pytest.approx(-1.5708)
    assert f.scan.intensities is not None and f.scan.intensities.shape == (5, 181)
    np.testing.assert_allclose(f.T_body_laser.translation_m[:2], [0.2, 0.0], atol=1e-9)
    assert f.truth is None and f.odometry is not None  # raw name, no odom fields: the poses are odometry


def test_damaged_lines_are_skipped_with_line_numbers(tmp_path: Path) -> None:
    text, _ = flaser_log(n=8)
    lines = text.splitlines()
    bad = next(i for i, line in enumerate(lines) if line.startswith("FLASER"))
    lines[bad] = lines[bad][: len(lines[bad]) // 2]  # cut short
    lines.append("SYNC 123.0 host 123.0")
    lines.append("TRUEPOS 1 2 3 1 2 3 130.0 host 130.0")
    f = open_flight(write_text_log(tmp_path / "d-corrected.log", "\n".join(lines) + "\n"))
    assert len(f.scan) == 7
    issue = next(i for i in f.report.issues if i.kind == "damaged_lines")
    assert issue.stream == "FLASER" and f"d-corrected.log:{bad + 1}" in issue.message
    assert f.report.skipped_messages == 1
    roles = {s.topic: s.role for s in f.streams}
    assert roles["SYNC"] == "" and roles["TRUEPOS"] == ""
    assert next(s for s in f.streams if s.topic == "TRUEPOS").first_ns == 130_000_000_000


def test_not_carmen_or_nothing_usable(tmp_path: Path) -> None:
    # mostly malformed lines: refused, naming the first bad line
    p = write_text_log(tmp_path / "bad.log", "FLASER 3 1 2\nFLASER x\nODOM 1 2\nFLASER 180 1 2 3\n")
    with pytest.raises(LogError) as err:
        open_flight(p)
    assert err.value.path == p and "line 1" in err.value.problem and err.value.remedy
    # readable, but no laser at all
    p = write_text_log(tmp_path / "odom.log", "ODOM 0 0 0 0 0 0 1.0 h 1.0\nODOM 0 0 0 0 0 0 2.0 h 2.0\n")
    with pytest.raises(LogError) as err:
        open_flight(p)
    assert "no laser lines" in err.value.problem and "ODOM (2)" in err.value.problem
    # plain text that is not CARMEN is not recognised
    p = write_text_log(tmp_path / "notes.log", "hello world\n")
    with pytest.raises(LogError) as err:
        open_flight(p)
    assert "not a recognised log format" in err.value.problem and "CARMEN" in err.value.remedy


def test_truncated_gzip_keeps_the_lines_before(tmp_path: Path) -> None:
    text, _ = flaser_log(n=40)
    full = gzip.compress(text.encode())
    p = tmp_path / "cut.log.gz"
    p.write_bytes(full[: int(len(full) * 0.7)])
    f = open_flight(p)
    assert 0 < len(f.scan) < 40
    assert any(i.kind == "truncated" for i in f.report.issues)


@pytest.mark.parametrize("name", SHARED)
def test_info_on_shared_logs(real_data: Path, name: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = real_data / "carmen" / name
    if not path.is_file():
        pytest.skip(f"{path} absent")
    assert cli.main(["info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    topics = {s["topic"]: s["role"] for s in d["streams"]}
    # every message type of the file is listed
    words = set()
    with gzip.open(path, "rt") as fh:
        for line in fh:
            w = line.split(None, 1)[0] if line.strip() else "#"
            if not w.startswith("#"):
                words.add(w)
    assert words <= set(topics)
    assert topics["FLASER"] == "scan" and topics["ODOM"] == "odometry" and topics["FLASER.pose"] == "truth"
    assert d["odometry"]["is_reference"] is True
    assert d["laser"]["beams"] in (180, 360) and d["truth"]["path_length_m"] > 100
    assert cli.main(["info", str(path)]) == 0
    assert "FLASER" in capsys.readouterr().out
