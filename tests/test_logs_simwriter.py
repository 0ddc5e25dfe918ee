"""Logs in the simulator's layout, written by ``mapreview.logs.writer.LogWriter`` (the writer the
simulator uses), read back with every stream found; and the progress bar."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapreview.logs import open_flight
from mapreview.logs.report import format_info
from mapreview.types import HeightSource

T0 = 1_000_000_000_000


def _write(path: Path, height: str) -> dict:
    from mapreview.logs.writer import LogWriter

    rng = np.random.default_rng(1)
    ranges = rng.uniform(1.0, 30.0, (12, 1081)).astype(np.float32)
    with LogWriter(path) as w:
        m = w.msg
        tf = [m("geometry_msgs/msg/TransformStamped", header=(T0, "base_link"), child_frame_id=c,
                transform={"translation": {"x": x, "z": z}, "rotation": {"w": 1.0}})
              for c, x, z in (("laser", 0.1, 0.05), ("imu_link", 0.0, 0.0), ("range_link", 0.0, -0.05))]
        w.add("/tf_static", "tf2_msgs/msg/TFMessage", m("tf2_msgs/msg/TFMessage", transforms=tf), T0)
        trees = [m("visualization_msgs/msg/Marker", header=(T0, "map"), id=i, type=3, action=0,
                   pose={"position": {"x": float(i), "y": 2.0 * i}, "orientation": {"w": 1.0}},
                   scale={"x": 0.3, "y": 0.3, "z": 3.0}) for i in range(5)]
        w.add("/ground_truth/trees", "visualization_msgs/msg/MarkerArray",
              m("visualization_msgs/msg/MarkerArray", markers=trees), T0)
        poses = [m("geometry_msgs/msg/PoseStamped", header=(T0 + i * 10**9, "map"),
                   pose={"position": {"x": float(i)}, "orientation": {"w": 1.0}}) for i in range(4)]
        w.add("/reference/path", "nav_msgs/msg/Path", m("nav_msgs/msg/Path", header=(T0, "map"), poses=poses), T0)
        for k in range(60):
            t = T0 + k * 20_000_000
            w.add("/imu/data", "sensor_msgs/msg/Imu", m("sensor_msgs/msg/Imu", header=(t, "imu_link"),
                  orientation={"w": 1.0}, linear_acceleration={"z": 9.81}), t)
            w.add("/ground_truth/odom", "nav_msgs/msg/Odometry", m("nav_msgs/msg/Odometry", header=(t, "map"),
                  child_frame_id="base_link", pose={"pose": {"position": {"x": 0.01 * k, "z": 1.5},
                                                             "orientation": {"w": 1.0}}}), t)
            if k % 3 == 0:
                if height == "range":
                    w.add("/height", "sensor_msgs/msg/Range", m("sensor_msgs/msg/Range", header=(t, "range_link"),
                          min_range=0.1, max_range=20.0, range=1.5), t)
                else:
                    w.add("/pressure", "sensor_msgs/msg/FluidPressure",
                          m("sensor_msgs/msg/FluidPressure", header=(t, "baro"), fluid_pressure=101325.0 - k), t)
            if k % 5 == 0:
                w.add("/scan", "sensor_msgs/msg/LaserScan", m(
                    "sensor_msgs/msg/LaserScan", header=(t, "laser"), angle_min=-2.356, angle_max=2.356,
                    angle_increment=np.deg2rad(0.25), scan_time=0.1, range_min=0.1, range_max=30.0,
                    ranges=ranges[k // 5]), t)
    return {"ranges": ranges}


@pytest.mark.parametrize("name,height", [("sim.mcap", "range"), ("sim.bag", "pressure")])
def test_simulator_layout_all_streams(tmp_path: Path, name: str, height: str) -> None:
    exp = _write(tmp_path / name, height)
    f = open_flight(tmp_path / name)
    np.testing.assert_array_equal(f.scan.ranges_m, exp["ranges"])
    assert len(f.imu) == 60 and len(f.truth) == 60 and f.truth.topic == "/ground_truth/odom"
    assert len(f.height) == 20
    if height == "range":
        assert f.height.source is HeightSource.RANGE and np.allclose(f.height.height_m, 1.5)
    else:
        # pressure falls by 3 Pa per sample: altitude rises by about 0.083 m per Pa near sea level,
        # relative to the median of the first samples
        h = f.height.height_m
        assert f.height.source is HeightSource.PRESSURE
        assert np.median(h[:10]) == pytest.approx(0.0, abs=0.01)
        assert np.all(np.diff(h) > 0)
        assert h[-1] - h[0] == pytest.approx(57 * 0.0832, rel=0.05)
    assert len(f.truth_trees) == 5 and np.allclose(f.truth_trees.radius_m, 0.15)
    assert len(f.reference) == 4
    np.testing.assert_allclose(f.T_body_laser.translation_m, [0.1, 0.0, 0.05])
    assert f.T_body_imu.child == "imu_link"
    roles = {s.topic: s.role for s in f.streams}
    assert roles == {"/scan": "scan", "/imu/data": "imu", f"/{'height' if height == 'range' else 'pressure'}":
                     "height", "/ground_truth/odom": "truth", "/ground_truth/trees": "truth_trees",
                     "/reference/path": "reference", "/tf_static": "tf"}
    assert "no_offset" not in {i.kind for i in f.report.issues}
    assert "Trees:      5 ground-truth trees" in format_info(f)


def test_progress_bar_goes_to_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write(tmp_path / "p.mcap", "range")
    open_flight(tmp_path / "p.mcap", progress=True)
    captured = capsys.readouterr()
    assert "reading log" in captured.err and captured.out == ""
    open_flight(tmp_path / "p.mcap")
    assert capsys.readouterr().err == ""
