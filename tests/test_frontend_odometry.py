"""The front-end driver on a synthetic forest flight (ground truth) and on the real logs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic.frontend import laser_imu_flight

from mapreview import geometry as geo
from mapreview.config import FrontendConfig, LogsConfig
from mapreview.errors import LogError
from mapreview.frontend import run_frontend
from mapreview.types import Matcher


@pytest.fixture(scope="module")
def forest():
    return laser_imu_flight(duration_s=20.0, laser_x_m=0.15)


def _errors(fe, flight):
    ref = geo.interpolate_poses(flight.truth.stamp_ns, flight.truth.poses2d, fe.stamp_ns)
    return geo.trajectory_errors(fe.poses, ref), ref


def test_forest_flight_drifts_less_than_1_percent_and_fills_the_contract(forest):
    fe = run_frontend(forest)
    err, ref = _errors(fe, forest)
    n = len(forest.scan)
    assert len(fe) == n and np.array_equal(fe.scan_index, np.arange(n))
    assert fe.matcher[0] == Matcher.FIRST.value
    assert np.mean(fe.matcher[1:] == Matcher.FEATURES.value) > 0.95
    assert err["final_drift_m"] < 0.01 * err["path_length_m"]
    assert err["ate_rmse_m"] < 0.05 and err["yaw_rmse_deg"] < 0.5
    # odometry edges chain the keyframe poses (GTSAM Pose2 between convention)
    assert fe.odom_rel.shape == (n - 1, 3) and fe.odom_cov.shape == (n - 1, 3, 3)
    assert np.allclose(geo.compose(fe.poses[:-1], fe.odom_rel), fe.poses[1:], atol=1e-9)
    assert np.all(np.linalg.eigvalsh(fe.odom_cov) > 0)
    # the relative motions agree with the truth's, within a few standard deviations
    d = fe.odom_rel - geo.relative(ref[:-1], ref[1:])
    d[:, 2] = geo.wrap_angle(d[:, 2])
    m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(fe.odom_cov), d)
    assert np.median(m2) < 3 * 3.0
    # features are in the BODY frame: mapped with the true pose they land on true trees
    trees = forest.truth_trees.xy_m
    k = n // 2
    world = geo.transform_points(ref[k], fe.features[k].xy_m)
    dist = np.linalg.norm(world[:, None] - trees[None], axis=-1).min(1)
    assert len(world) >= 5 and np.median(dist) < 0.03
    # KF state at the IMU rate, its z from the height sensor, its velocity near the truth
    assert len(fe.state_stamp_ns) >= len(forest.imu) - 2 and fe.state.shape[1] == 6
    assert np.all(np.diff(fe.state_stamp_ns) >= 0)
    assert np.allclose(fe.z_m, 1.5, atol=0.1)
    speed = np.linalg.norm(fe.state[-50:, 3:5], axis=1)
    true_speed = np.linalg.norm(np.diff(ref[-6:, :2], axis=0), axis=1) / 0.1
    assert abs(np.median(speed) - np.median(true_speed)) < 0.1
    assert set(fe.timings_s) >= {"features_s", "matching_s", "kalman_s", "total_s"}


def test_without_imu_and_without_heading_prior(forest):
    no_imu = dataclasses.replace(forest, imu=None)
    fe = run_frontend(no_imu)
    err, _ = _errors(fe, no_imu)
    assert err["final_drift_m"] < 0.01 * err["path_length_m"]
    assert len(fe.state_stamp_ns) == len(forest.scan)  # constant-velocity model at the scan rate
    fe2 = run_frontend(forest, FrontendConfig(use_imu_heading=False))
    assert _errors(fe2, forest)[0]["final_drift_m"] < 0.01 * err["path_length_m"]


def test_imu_dropout_is_bridged(forest):
    imu = forest.imu
    half = len(imu) // 2
    cut = dataclasses.replace(
        imu,
        stamp_ns=imu.stamp_ns[:half],
        orientation_xyzw=imu.orientation_xyzw[:half],
        angular_velocity_radps=imu.angular_velocity_radps[:half],
        specific_force_mps2=imu.specific_force_mps2[:half],
    )
    fl = dataclasses.replace(forest, imu=cut)
    fe = run_frontend(fl)
    err, _ = _errors(fe, fl)
    assert err["final_drift_m"] < 0.01 * err["path_length_m"]
    # no stale acceleration integrated over the gap: the filter's speed stays sensible
    assert np.all(np.linalg.norm(fe.state[:, 3:5], axis=1) < 3.0)


def test_keyframe_policy_compounds_edges(forest):
    fe = run_frontend(forest, FrontendConfig(keyframe_every=4))
    n = len(forest.scan)
    assert len(fe) == len(range(0, n, 4)) + (0 if (n - 1) % 4 == 0 else 1)
    assert fe.scan_index[-1] == n - 1
    assert np.allclose(geo.compose(fe.poses[:-1], fe.odom_rel), fe.poses[1:], atol=1e-9)
    assert len(fe.features) == len(fe)


def test_dense_fallback_when_trees_are_too_few(forest):
    fe = run_frontend(forest, FrontendConfig(min_trees_for_features=1000))
    assert np.all(fe.matcher[1:] == Matcher.ICP.value)
    err, _ = _errors(fe, forest)
    assert err["ate_rmse_m"] < 0.3
    fe = run_frontend(forest, FrontendConfig(min_trees_for_features=1000, dense_fallback=False))
    assert np.all(fe.matcher[1:] == Matcher.PREDICTION.value)


def test_a_single_scan_is_a_clear_error(forest):
    one = dataclasses.replace(forest, scan=dataclasses.replace(forest.scan, stamp_ns=forest.scan.stamp_ns[:1], ranges_m=forest.scan.ranges_m[:1]))
    with pytest.raises(LogError, match="at least two"):
        run_frontend(one)


# ---- real logs ------------------------------------------------------------------------------


def test_datmo_against_motion_capture(real_data):
    from mapreview.logs import open_flight

    # the laser sits 0.12 m behind the tracked ego point (README of the data)
    fl = open_flight(real_data / "datmo_parallel.bag", LogsConfig(laser_in_body=[-0.12, 0.0, 0.0, 0.0]))
    fe = run_frontend(fl)
    assert len(fe) == len(fl.scan) == 219
    err, _ = _errors(fe, fl)
    # measured: ATE 0.22 m, 4.4 % per 10 m, yaw 1.4° on a 15.7 m indoor path with a moving car
    assert err["ate_rmse_m"] < 0.3
    assert err["rpe_per_10m"] < 0.08
    assert err["yaw_rmse_deg"] < 4.0
    assert np.mean(fe.matcher[1:] == Matcher.ICP.value) > 0.8  # a room, few "trees"


@pytest.mark.parametrize("name", ["scan_tools_demo.bag", "cartographer_backpack_2d_tiny.bag"])
def test_other_real_logs_run_with_a_plausible_path(real_data, name):
    from mapreview.logs import open_flight

    fl = open_flight(real_data / name)
    fe = run_frontend(fl)
    assert len(fe) == len(fl.scan)
    assert np.all(np.isfinite(fe.poses)) and np.all(np.isfinite(fe.odom_cov))
    step = np.linalg.norm(fe.odom_rel[:, :2], axis=1)
    dt = np.diff(fe.stamp_ns) * 1e-9
    assert np.percentile(step / dt, 99) < 3.0  # a walking robot or a backpack, not a jumping one
    assert np.mean(fe.matcher[1:] == Matcher.PREDICTION.value) < 0.05


def test_simulated_forest_log_through_the_reader(tmp_path_factory):
    """The project's simulator (clutter, ground strikes, gusts, real sensor models) written to
    MCAP and read back: the front-end stays under 1 % drift and finds the true stems."""
    from mapreview.config import SimConfig
    from mapreview.logs import open_flight
    from mapreview.sim.simulate import simulate

    path = tmp_path_factory.mktemp("sim") / "forest.mcap"
    simulate(SimConfig(seed=5, duration_s=40.0), path)
    fl = open_flight(path)
    fe = run_frontend(fl)
    err, ref = _errors(fe, fl)
    assert err["path_length_m"] > 20.0
    assert err["rpe_per_10m"] < 0.01 and err["final_drift_m"] < 0.01 * err["path_length_m"]
    assert np.mean(fe.matcher[1:] == Matcher.FEATURES.value) > 0.9
    k = len(fe) // 2
    world = geo.transform_points(ref[k], fe.features[k].xy_m)
    d = np.linalg.norm(world[:, None] - fl.truth_trees.xy_m[None], axis=-1).min(1)
    assert np.median(d) < 0.05
