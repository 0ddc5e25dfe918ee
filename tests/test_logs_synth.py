"""Round trips: small logs written in tmp_path by rosbags' and mcap's own writers (the
helpers in :mod:`synthetic.logs`), with non-default topic names, read back by open_flight
with equal content."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic.logs import TOPICS, _hdr, make_messages, write_log

from mapreview.config import LogsConfig
from mapreview.errors import LogError
from mapreview.logs import open_flight
from mapreview.types import HeightSource

FORMATS = {"bag": "flight.bag", "db3": "flight_db3", "ros2mcap": "flight_mcapdir", "mcap": "flight.mcap",
           "mcap_ros1": "flight_ros1.mcap"}


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_round_trip_equal_content(tmp_path: Path, fmt: str) -> None:
    rows, exp = make_messages(seed=3)
    path = write_log(tmp_path / FORMATS[fmt], fmt, rows)
    f = open_flight(path)

    assert f.scan.topic == TOPICS["scan"]
    np.testing.assert_array_equal(f.scan.stamp_ns, exp["scan_stamps"])
    assert f.scan.ranges_m.dtype == np.float32 and f.scan.ranges_m.shape == exp["ranges"].shape
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"])  # NaN == NaN here
    g = f.scan.geometry
    assert g.n_beams == 541 and g.frame_id == "laser_front"
    assert np.degrees(g.fov_rad) == pytest.approx(270.0, abs=1e-3)
    assert (g.range_min_m, g.range_max_m) == pytest.approx((0.1, 30.0))

    assert f.imu is not None and f.imu.topic == TOPICS["imu"]
    np.testing.assert_array_equal(f.imu.stamp_ns, exp["imu_stamps"])
    np.testing.assert_allclose(f.imu.angular_velocity_radps, exp["gyro"])
    np.testing.assert_allclose(f.imu.specific_force_mps2, exp["accel"])
    np.testing.assert_allclose(f.imu.orientation_xyzw, exp["quat"])

    assert f.height is not None and f.height.source is HeightSource.RANGE
    assert f.height.height_m[0] == pytest.approx(1.5)
    assert f.truth is not None and f.truth.topic == TOPICS["truth"]
    np.testing.assert_allclose(f.truth.position_m[:, 0], exp["truth_x"])
    assert f.truth_trees is not None
    np.testing.assert_allclose(f.truth_trees.xy_m, exp["trees_xy"])
    np.testing.assert_allclose(f.truth_trees.radius_m, exp["trees_r"])
    assert f.reference is not None and len(f.reference) == 5

    # /tf_static: laser 0.2 m ahead, yawed by 0.1 rad; IMU 1 cm to the left
    assert f.T_body_laser.parent == "base_link" and f.T_body_laser.child == "laser_front"
    np.testing.assert_allclose(f.T_body_laser.translation_m, [0.2, 0.0, 0.05])
    np.testing.assert_allclose(f.T_body_imu.translation_m, [0.0, 0.01, 0.0])

    roles = {s.topic: s.role for s in f.streams}
    assert roles[TOPICS["trees"]] == "truth_trees" and roles[TOPICS["reference"]] == "reference"
    assert roles["/tf_static"] == "tf"
    assert f.report.skipped_messages == 0
    assert "slow_path_messages" not in f.report.stats  # scans and IMU went through the numpy decoders
    assert f.size_bytes > 0
    # the synthetic scans carry 20 inf and 3 NaN per scan at random (possibly repeated) beams
    share = f.report.stats["invalid_range_share"]
    assert 0 < share <= 23 / 541 + 1e-9


def test_lone_db3_file_reads(tmp_path: Path) -> None:
    rows, exp = make_messages(seed=1, n_scans=5)
    folder = write_log(tmp_path / "bagdir", "db3", rows)
    db3 = next(folder.glob("*.db3"))
    f = open_flight(db3)
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"])
    # moved out of its folder, without metadata.yaml
    alone = tmp_path / "alone.db3"
    db3.rename(alone)
    g = open_flight(alone)
    np.testing.assert_array_equal(g.scan.ranges_m, exp["ranges"])


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
@pytest.mark.parametrize("echo", ["first", "strongest", "last"])
def test_multiecho_echo_choice(tmp_path: Path, fmt: str, echo: str) -> None:
    rows, exp = make_messages(seed=5, n_scans=4, beams=101, multiecho=True)
    path = write_log(tmp_path / FORMATS[fmt], fmt, rows)
    f = open_flight(path, LogsConfig(echo=echo))
    want = exp["ranges"] if echo == "first" else exp["second"]
    np.testing.assert_array_equal(f.scan.ranges_m, want.astype(np.float32))
    assert f.scan.msg_type == "sensor_msgs/msg/MultiEchoLaserScan"


def test_two_files_of_one_flight_are_merged(tmp_path: Path) -> None:
    rows, exp = make_messages(seed=7, n_scans=20)
    half = exp["scan_stamps"][10]
    first = [r for r in rows if r[3] < half]
    second = [r for r in rows if r[3] >= half]
    a = write_log(tmp_path / "part1.bag", "bag", first)
    b = write_log(tmp_path / "part2.mcap", "mcap", second)
    f = open_flight([b, a])  # given out of order, mixed containers
    np.testing.assert_array_equal(f.scan.stamp_ns, exp["scan_stamps"])
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"])
    np.testing.assert_array_equal(f.imu.stamp_ns, exp["imu_stamps"])
    assert f.paths == (b, a)
    assert f.size_bytes == a.stat().st_size + b.stat().st_size
    assert not [i for i in f.report.issues if i.kind in ("out_of_order", "duplicate", "gap")]


def test_several_scan_topics_default_and_choice(tmp_path: Path) -> None:
    # the rule itself is tested in test_logs_lasers.py
    rows, _ = make_messages(seed=2, n_scans=5)
    extra = [("/lidar/rear_2d", ty, d, t) for topic, ty, d, t in rows if topic == TOPICS["scan"]]
    path = write_log(tmp_path / "two.bag", "bag", rows + extra)
    f = open_flight(path)
    assert f.scan.topic == TOPICS["scan"] and "--scan-topic /lidar/rear_2d" in f.scan_choice.reason
    f = open_flight(path, LogsConfig(scan_topic="/lidar/rear_2d"))
    assert f.scan.topic == "/lidar/rear_2d" and len(f.scan) == 5
    with pytest.raises(LogError, match="not in the log"):
        open_flight(path, LogsConfig(scan_topic="/nope"))


def test_validation_finds_gaps_duplicates_and_clock_mismatch(tmp_path: Path) -> None:
    rows, exp = make_messages(seed=4, n_scans=30)
    scan_rows = [r for r in rows if r[0] == TOPICS["scan"]]
    drop = {id(r) for r in scan_rows[10:14]}  # a 0.5 s hole in the laser stream
    rows = [r for r in rows if id(r) not in drop]
    dup = scan_rows[20]
    rows.append((dup[0], dup[1], dup[2], dup[3] + 1000))  # the same scan twice
    late = scan_rows[25]
    rows = [r if r is not late else (r[0], r[1], r[2], r[3] + 2_000_000_000) for r in rows]  # 2 s late
    rows.sort(key=lambda r: r[3])
    f = open_flight(write_log(tmp_path / "v.bag", "bag", rows))
    kinds = {(i.kind, i.stream): i for i in f.report.issues}
    assert kinds[("gap", TOPICS["scan"])].count == 1
    assert kinds[("duplicate", TOPICS["scan"])].count == 1
    assert kinds[("clock_mismatch", TOPICS["scan"])].count == 1
    assert ("out_of_order", TOPICS["scan"]) in kinds  # the late scan is recorded after later ones
    assert len(f.scan) == 30 - 4 + 1
    assert np.all(np.diff(f.scan.stamp_ns) >= 0)


def test_imu_without_orientation_and_saturation(tmp_path: Path) -> None:
    rows, _ = make_messages(seed=6, n_scans=5)
    out = []
    for topic, ty, d, t in rows:
        if topic == TOPICS["imu"]:
            d = dict(d, orientation_covariance=[-1.0] + [0.0] * 8)
            if t % 7 == 0:
                d["linear_acceleration"] = {"x": 200.0, "y": 0.0, "z": 9.8}
        out.append((topic, ty, d, t))
    f = open_flight(write_log(tmp_path / "i.mcap", "mcap", out))
    assert not f.imu.has_orientation and np.isnan(f.imu.orientation_xyzw).all()
    n_sat = sum(1 for topic, _, _, t in rows if topic == TOPICS["imu"] and t % 7 == 0)
    sat = [i for i in f.report.issues if i.kind == "imu_saturation"]
    assert n_sat > 0 and sat and sat[0].count == n_sat
    assert f.report.stats["imu_accel_saturated"] == n_sat


def test_pressure_height_and_pose_height(tmp_path: Path) -> None:
    rows, _ = make_messages(seed=8, n_scans=10)
    rows = [r for r in rows if r[0] != TOPICS["height"]]
    p0 = 101_000.0
    for k in range(40):
        t = rows[0][3] + k * 50_000_000
        # pressure for an altitude of 0 for the first 10 samples, then 10 m higher
        alt = 0.0 if k < 10 else 10.0
        p = p0 * (1 - alt / 44330.77) ** (1 / 0.190263)
        rows.append(("/baro", "sensor_msgs/msg/FluidPressure", {"header": _hdr(t, "baro"), "fluid_pressure": p}, t))
    rows.sort(key=lambda r: r[3])
    path = write_log(tmp_path / "p.bag", "bag", rows)
    f = open_flight(path)
    assert f.height.source is HeightSource.PRESSURE and len(f.height) == 40
    np.testing.assert_allclose(f.height.height_m[:10], 0.0, atol=1e-6)
    np.testing.assert_allclose(f.height.height_m[10:], 10.0, atol=1e-3)
    g = open_flight(path, LogsConfig(height_topic=TOPICS["truth"]))
    assert g.height.source is HeightSource.POSE and np.allclose(g.height.height_m, 1.5)


def test_config_offsets_when_no_tf_static(tmp_path: Path) -> None:
    rows, _ = make_messages(seed=9, n_scans=5)
    rows = [r for r in rows if r[0] != "/tf_static"]
    path = write_log(tmp_path / "n.bag", "bag", rows)
    f = open_flight(path)
    np.testing.assert_allclose(f.T_body_laser.translation_m, 0.0)
    assert any(i.kind == "no_offset" for i in f.report.issues)
    g = open_flight(path, LogsConfig(laser_in_body=[0.1, 0.0, 0.05, 0.0]))
    np.testing.assert_allclose(g.T_body_laser.translation_m, [0.1, 0.0, 0.05])
    assert g.T_body_laser.child == "laser_front"


@pytest.mark.parametrize("kind", ["tf", "transform", "posecov"])
def test_truth_from_tf_and_other_pose_types(tmp_path: Path, kind: str) -> None:
    rows, _ = make_messages(seed=12, n_scans=5)
    rows = [r for r in rows if r[0] != TOPICS["truth"]]
    t0 = rows[0][3]
    for k in range(20):
        t = t0 + k * 50_000_000
        tr = {"header": _hdr(t, "map"), "child_frame_id": "base_link",
              "transform": {"translation": {"x": 0.2 * k, "y": 1.0, "z": 2.0}, "rotation": {"w": 1.0}}}
        if kind == "tf":
            # a /tf with the body pose and another frame that is not the body
            other = {"header": _hdr(t, "base_link"), "child_frame_id": "rotor",
                     "transform": {"translation": {"x": 9.0}, "rotation": {"w": 1.0}}}
            rows.append(("/tf", "tf2_msgs/msg/TFMessage", {"transforms": [other, tr]}, t))
            rows.append(("/tf", "tf2_msgs/msg/TFMessage", {"transforms": [other]}, t + 1000))
        elif kind == "transform":
            rows.append(("/vicon/drone", "geometry_msgs/msg/TransformStamped", tr, t))
        else:
            rows.append(("/gt/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", {
                "header": _hdr(t, "map"),
                "pose": {"pose": {"position": {"x": 0.2 * k, "y": 1.0, "z": 2.0}, "orientation": {"w": 1.0}}},
            }, t))
    rows.sort(key=lambda r: r[3])
    f = open_flight(write_log(tmp_path / "t.bag", "bag", rows))
    assert f.truth is not None and len(f.truth) == 20 and f.truth.frame_id == "map"
    np.testing.assert_allclose(f.truth.position_m[:, 0], 0.2 * np.arange(20))
    np.testing.assert_allclose(f.truth.poses2d[:, 2], 0.0)
    counts = {s.topic: s.count for s in f.streams}
    assert counts.get("/tf", 40) == 40  # every /tf message is listed, not only the body samples


def test_beam_count_change_is_resampled_and_reported(tmp_path: Path) -> None:
    rows, exp = make_messages(seed=13, n_scans=6, beams=181)
    out, k = [], 0
    for topic, ty, d, t in rows:
        if topic == TOPICS["scan"]:
            if k == 3:  # one scan with twice the angular resolution
                d = dict(d, ranges=np.repeat(d["ranges"], 2)[:361], intensities=np.zeros(361, np.float32),
                         angle_increment=d["angle_increment"] / 2)
            k += 1
        out.append((topic, ty, d, t))
    f = open_flight(write_log(tmp_path / "b.mcap", "mcap", out))
    assert f.scan.ranges_m.shape == (6, 181)
    issue = [i for i in f.report.issues if i.kind == "beam_count_change"]
    assert issue and issue[0].count == 1
    # nearest-beam resampling of the doubled scan gives back the original beams
    np.testing.assert_array_equal(f.scan.ranges_m[3], exp["ranges"][3])


def test_log_time_timeline_and_multi_file_errors(tmp_path: Path) -> None:
    rows, exp = make_messages(seed=14, n_scans=5)
    path = write_log(tmp_path / "h.bag", "bag", rows)
    f = open_flight(path, LogsConfig(use_header_stamps=False))
    # the synthetic scans are logged 2 ms after their header stamp
    np.testing.assert_array_equal(f.scan.stamp_ns, exp["scan_stamps"] + 2_000_000)
    other = write_log(tmp_path / "imu_only.mcap", "mcap", [r for r in rows if r[0] == TOPICS["imu"]])
    with pytest.raises(LogError) as err:
        open_flight([other, other.with_name("missing.bag")])
    assert "missing.bag" in str(err.value)
    with pytest.raises(LogError) as err:
        open_flight([other, other])
    assert str(other) in str(err.value) and "no laser stream" in str(err.value)
