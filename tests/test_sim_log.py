"""Simulated logs: deterministic bytes, readable by rosbags / mcap / open_flight, truth consistent."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from mapreview.config import SimConfig
from mapreview.errors import ConfigError, LogError
from mapreview.pipeline import log_estimator
from mapreview.sim import simulate

SHORT = 16.0  # s: take-off, a short figure-eight, hover

EXPECTED_TYPES = {
    "/scan": "sensor_msgs/msg/LaserScan",
    "/imu/data": "sensor_msgs/msg/Imu",
    "/height": "sensor_msgs/msg/Range",
    "/ground_truth/odom": "nav_msgs/msg/Odometry",
    "/ground_truth/trees": "visualization_msgs/msg/MarkerArray",
    "/reference/path": "nav_msgs/msg/Path",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}


@pytest.fixture(scope="module")
def forest(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "forest.mcap"
    cfg = SimConfig(duration_s=SHORT, seed=7, moving_objects=2, clutter=0.6)
    return simulate(cfg, out, report_dir=out.parent / "report")


def test_same_seed_same_bytes_other_seed_other_bytes(forest, tmp_path):
    again = simulate(forest.config, tmp_path / "again.mcap")
    assert again.path.read_bytes() == forest.path.read_bytes()
    other = simulate(dataclasses.replace(forest.config, seed=8), tmp_path / "other.mcap")
    assert other.path.read_bytes() != forest.path.read_bytes()
    assert not np.array_equal(other.world.trees_xy, forest.world.trees_xy)


def test_rosbags_anyreader_reads_every_topic_with_stamps_equal_log_time(forest):
    from rosbags.highlevel import AnyReader

    with AnyReader([forest.path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == EXPECTED_TYPES
        n = 0
        for conn, t_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf_static":
                frames = {tf.child_frame_id: tf for tf in msg.transforms}
                assert set(frames) >= {"laser", "imu_link"}
                tr = frames["laser"].transform.translation
                assert (tr.x, tr.y, tr.z) == pytest.approx((0.10, 0.0, 0.05))
                continue
            if conn.topic == "/ground_truth/trees":
                assert len(msg.markers) == forest.world.n_trees
                mk = msg.markers[0]
                assert mk.type == 3  # CYLINDER
                assert mk.scale.x == pytest.approx(2 * forest.world.tree_radius_m[0])
                assert (mk.pose.position.x, mk.pose.position.y) == pytest.approx(tuple(forest.world.trees_xy[0]))
                assert mk.header.frame_id == "map" and mk.header.stamp.sec * 10**9 + mk.header.stamp.nanosec == t_ns
                n += 1
                continue
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == t_ns
            if conn.topic == "/scan":
                assert msg.header.frame_id == "laser"
                assert len(msg.ranges) == 1081
                assert msg.angle_increment == pytest.approx(np.deg2rad(0.25))
                assert msg.range_max == 30.0
            n += 1
    assert n == sum(forest.topics.values()) - 1


def test_mcap_library_reads_every_message(forest):
    from mcap_ros2.reader import read_ros2_messages

    counts: dict[str, int] = {}
    for m in read_ros2_messages(str(forest.path)):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    assert counts == forest.topics


def test_open_flight_finds_every_stream(forest):
    from mapreview.logs import reader

    flight = reader.open_flight(forest.path)
    assert len(flight.scan) == forest.topics["/scan"]
    assert flight.imu is not None and len(flight.imu) == forest.topics["/imu/data"]
    assert flight.height is not None and flight.height.source.value == "range"
    assert flight.truth is not None and len(flight.truth) == forest.topics["/ground_truth/odom"]
    assert flight.truth_trees is not None
    np.testing.assert_allclose(flight.truth_trees.xy_m, forest.world.trees_xy)
    np.testing.assert_allclose(flight.truth_trees.radius_m, forest.world.tree_radius_m)
    assert flight.reference is not None and len(flight.reference) > 10
    np.testing.assert_allclose(flight.T_body_laser.translation_m, [0.10, 0.0, 0.05])
    np.testing.assert_allclose(flight.truth.position_m, forest.position_m)


def test_flight_physics_in_the_log(forest):
    from mapreview.logs import reader

    flight = reader.open_flight(forest.path)
    # At rest before take-off the accelerometer reads gravity up (FLU).
    rest = (flight.imu.stamp_ns - flight.imu.stamp_ns[0]) < 0.3e9
    f = flight.imu.specific_force_mps2[rest].mean(axis=0)
    assert f[2] == pytest.approx(9.81, abs=0.25) and np.hypot(f[0], f[1]) < 0.25
    # It takes off to the flight height above the terrain, and the range finder agrees.
    z = flight.truth.position_m[:, 2]
    assert z[0] == pytest.approx(forest.config.gear_height_m, abs=1e-9)  # on its landing gear
    assert flight.height.height_m[len(flight.height) // 2] == pytest.approx(1.5, abs=0.3)
    # The loop: the flight ends near where it started (the figure-eight's crossing).
    xy = flight.truth.position_m[:, :2]
    assert np.hypot(*xy[-1]) < 1.0 and np.hypot(*xy.T).max() > 0.6
    # The laser sees stems: many finite returns, some of them at the true trees.
    assert np.isfinite(flight.scan.ranges_m).mean() > 0.1
    assert forest.tracking["max_x_m"] < 1.0 and forest.tracking["max_y_m"] < 1.0


def test_tracking_report_written(forest):
    png, js = forest.report_files
    assert png.suffix == ".png" and png.stat().st_size > 10_000
    data = json.loads(js.read_text())
    assert data["tracking"] == pytest.approx(forest.tracking)
    assert "tracking error" in forest.summary()


def test_indoor_bag_pressure_is_deterministic_and_readable(tmp_path):
    from rosbags.highlevel import AnyReader

    cfg = SimConfig(scenario="indoor", duration_s=SHORT, format="bag", compression="lz4", height_sensor="pressure", seed=3)
    a = simulate(cfg, tmp_path / "a.bag")
    b = simulate(cfg, tmp_path / "b.bag")
    assert a.path.read_bytes() == b.path.read_bytes()
    assert a.world.n_trees > 3 and a.world.counts()["wall_and_pillar_faces"] >= 4
    with AnyReader([a.path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    expected = {**EXPECTED_TYPES, "/pressure": "sensor_msgs/msg/FluidPressure"}
    del expected["/height"]
    assert types == expected
    from mapreview.logs import reader as logs_reader

    flight = logs_reader.open_flight(a.path)
    assert flight.height is not None and flight.height.source.value == "pressure"
    # Indoors the walls bound every view: most beams return.
    assert np.isfinite(flight.scan.ranges_m).mean() > 0.9


def test_frontend_feedback_flies_on_the_front_end_estimate(forest, tmp_path):
    cfg = dataclasses.replace(forest.config, controller_feedback="frontend")
    r = simulate(cfg, tmp_path / "fb.mcap", estimator=log_estimator())
    # Two passes: the front-end estimates a truth-fed flight, its errors feed the second one.
    assert "front-end's estimate" in r.feedback_note
    assert r.world.n_trees == forest.world.n_trees  # same world, other flight
    assert not np.allclose(r.position_m, forest.position_m)
    assert r.topics == forest.topics


def test_model_feedback_flies_on_a_drifting_estimate(tmp_path):
    from mcap.reader import make_reader

    cfg = SimConfig(duration_s=SHORT, controller_feedback="model", laser_beams=181, laser_rate_hz=40.0, compression="lz4")
    r = simulate(cfg, tmp_path / "model.mcap")
    assert "model" in r.feedback_note
    assert r.tracking["max_x_m"] < 2.0  # still flies the loop
    assert r.topics["/scan"] == int(SHORT * 40) + 1
    with open(r.path, "rb") as f:
        stats = make_reader(f).get_summary()
    assert {c.compression for c in stats.chunk_indexes} == {"lz4"}


def test_bad_options_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="scenario"):
        simulate(SimConfig(scenario="desert"), tmp_path / "x.mcap")
    with pytest.raises(ConfigError, match="file name says bag"):
        simulate(SimConfig(duration_s=SHORT), tmp_path / "x.bag")
    with pytest.raises(ConfigError, match="laser_rate_hz"):
        simulate(SimConfig(duration_s=SHORT, laser_rate_hz=7.0), tmp_path / "x.mcap")
    (tmp_path / "a_file").write_text("")
    with pytest.raises(LogError, match="a_file"):
        simulate(SimConfig(duration_s=SHORT), tmp_path / "a_file" / "x.mcap")


@pytest.mark.parametrize("name", ["forest_loop.mcap", "indoor.mcap"])
def test_sample_logs_are_complete(sample_logs: Path, name):
    path = sample_logs / name
    if not path.exists():
        pytest.skip(f"{path} not generated yet")
    from mapreview.logs import reader

    assert path.stat().st_size < 10_000_000
    flight = reader.open_flight(path)
    for stream in ("imu", "height", "truth", "truth_trees", "reference", "T_body_laser"):
        assert getattr(flight, stream) is not None, stream
    assert len(flight.scan) > 100
    xy = flight.truth.position_m[:, :2]
    # A loop: the end comes back within a metre of the start after flying away.
    assert np.hypot(*(xy - xy[0]).T).max() > 3.0 and np.hypot(*(xy[-1] - xy[0])) < 1.0


def test_scan_points_land_on_true_stems_only_with_the_laser_offset(forest):
    """End-to-end frames check: truth pose (map ← base_link) ∘ tf_static (base_link ← laser)
    puts the recorded returns on the recorded tree surfaces."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from mapreview.logs import reader

    flight = reader.open_flight(forest.path)
    idx = np.searchsorted(flight.truth.stamp_ns, flight.scan.stamp_ns)
    assert np.array_equal(flight.truth.stamp_ns[idx], flight.scan.stamp_ns)
    angles = flight.scan.geometry.angles_rad
    trees = cKDTree(flight.truth_trees.xy_m)

    def on_stems(offset: np.ndarray) -> float:
        hits = []
        for i in range(0, len(flight.scan), 5):
            r = flight.scan.ranges_m[i].astype(float)
            ok = np.isfinite(r)
            pts = np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok]), np.zeros(ok.sum())])
            R = Rotation.from_quat(flight.truth.orientation_xyzw[idx[i]])
            world = flight.truth.position_m[idx[i]] + R.apply(pts + offset)
            d, j = trees.query(world[:, :2])
            hits.append(np.abs(d - flight.truth_trees.radius_m[j]) < 0.04)  # noise is 1 cm
        return float(np.concatenate(hits).mean())

    with_offset = on_stems(flight.T_body_laser.translation_m)
    without = on_stems(np.zeros(3))
    # The rest of the returns are ground, bushes, branch clusters and people (clutter 0.6).
    assert with_offset > 0.15
    assert with_offset > 3.0 * without


def test_frontend_feedback_without_an_estimator_is_refused_before_flying(tmp_path):
    cfg = SimConfig(duration_s=SHORT, controller_feedback="frontend")
    with pytest.raises(ConfigError, match="estimator"):
        simulate(cfg, tmp_path / "none.mcap")
    assert not (tmp_path / "none.mcap").exists()
