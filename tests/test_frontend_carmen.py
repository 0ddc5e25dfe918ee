"""The front-end on CARMEN logs: wheel odometry as the motion prior (never the reference of a
corrected log), ICP from several initial guesses on sparse scans, and ``process`` on the
smallest shared log writes the output contract with global ≤ front-end ≪ plain ICP, the global
drift corrected by scan-verified loops to within 1 % of distance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from contract import CONTRACT
from synthetic.carmen import flaser_log, write_text_log
from synthetic.scans import room_walls

from mapreview import geometry as geo
from mapreview.config import Config, FrontendConfig
from mapreview.errors import ConfigError
from mapreview.frontend import run_frontend
from mapreview.frontend.odometry import wheel_steps
from mapreview.logs import open_flight
from mapreview.maps.metrics import truth_at
from mapreview.pipeline import process

FREIBURG = "freiburg-101-corrected.log.gz"
# prediction only (no ICP, no trees), so the steps show which prior was used
PREDICT_ONLY = dict(dense_fallback=False, min_trees_for_features=10**6)


def test_wheel_odometry_is_the_prior(tmp_path: Path) -> None:
    text, poses = flaser_log(n=8, odom_offset=0.3)  # raw odometry beside corrected poses
    flight = open_flight(write_text_log(tmp_path / "raw.log", text))
    assert not flight.odometry_is_reference
    steps = wheel_steps(flight, FrontendConfig(), flight.scan.stamp_ns)
    true = geo.relative(poses[:-1], poses[1:])
    # the ODOM lines are 0.1 s before each scan: interpolated between them, close to the truth
    np.testing.assert_allclose(steps[1:], true[1:], atol=0.06)
    on = run_frontend(flight, FrontendConfig(wheel_odometry="auto", **PREDICT_ONLY))
    np.testing.assert_allclose(on.odom_rel, steps, atol=1e-9)
    off = run_frontend(flight, FrontendConfig(wheel_odometry="off", **PREDICT_ONLY))
    assert np.abs(off.odom_rel - steps).max() > 0.1  # constant velocity from rest: not the odometry


def test_reference_odometry_is_never_used(tmp_path: Path) -> None:
    text, _ = flaser_log(n=8)
    flight = open_flight(write_text_log(tmp_path / "run-corrected.log", text))
    assert flight.odometry_is_reference
    assert wheel_steps(flight, FrontendConfig(wheel_odometry="auto"), flight.scan.stamp_ns) is None
    with pytest.raises(ConfigError, match="reference"):
        run_frontend(flight, FrontendConfig(wheel_odometry="on", **PREDICT_ONLY))
    auto = run_frontend(flight, FrontendConfig(**PREDICT_ONLY))
    off = run_frontend(flight, FrontendConfig(wheel_odometry="off", **PREDICT_ONLY))
    np.testing.assert_array_equal(auto.poses, off.poses)


def _ate(flight, fe) -> float:
    return geo.trajectory_errors(fe.poses, truth_at(flight, fe.stamp_ns))["ate_rmse_m"]


@pytest.fixture(scope="module")
def freiburg(real_data: Path) -> Path:
    p = real_data / "carmen" / FREIBURG
    if not p.is_file():
        pytest.skip(f"{p} absent")
    return p


def test_process_freiburg(freiburg: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    out = tmp_path_factory.mktemp("freiburg")
    result = process([freiburg], Config(), out_dir=out, use_cache=False)
    for name in CONTRACT:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    report = result.report
    n = report["counts"]["keyframes"]
    assert n == 292
    for kind in ("frontend", "window", "global"):
        assert np.loadtxt(out / f"trajectory_{kind}.tum").shape == (n, 8)
    assert json.loads((out / "report.json").read_text())["counts"]["keyframes"] == n
    truth = report["truth"]
    fe_ate = truth["frontend"]["trajectory"]["ate_rmse_m"]
    gl_ate = truth["global"]["trajectory"]["ate_rmse_m"]
    assert gl_ate <= fe_ate + 1e-6
    # a room and corridor log: loops verified by scan matching (no trees matched), kept by the
    # classifier, and they remove drift the tree loops alone left
    counts = report["counts"]
    assert counts["scan_loop_candidates"] >= 1 and counts["scan_loops_kept"] >= 1, counts
    assert gl_ate < 0.8 * fe_ate, (gl_ate, fe_ate)
    # the goal: the global drift within 1 % of distance
    assert truth["global"]["trajectory"]["rpe_per_10m"] <= 0.01, truth["global"]["trajectory"]
    rows = (out / "loop_closures.csv").read_text().splitlines()
    assert len(rows) == 1 + counts["loop_candidates"]
    # plain Open3D scan-to-scan ICP on the same log, same run: the front-end is far better
    flight = open_flight(freiburg)
    plain = run_frontend(flight, FrontendConfig(min_trees_for_features=10**6, icp_keyframe_m=0.0, icp_keyframe_deg=0.0,
                                                icp_max_distance_m=0.5, icp_voxel_m=0.0, icp_search="off"))
    plain_ate = _ate(flight, plain)
    assert fe_ate < 0.5 and fe_ate < 0.01 * plain_ate, (fe_ate, plain_ate)




def test_register_search_finds_large_motion() -> None:
    from mapreview.frontend import icp

    rng = np.random.default_rng(0)
    world = room_walls(rng)
    motion = np.array([1.0, -0.3, np.radians(50.0)])  # the source's pose in the target's frame
    source_xy = geo.transform_points(geo.inverse(motion), world) + rng.normal(0, 0.005, world.shape)
    target, source = icp.make_cloud(world, voxel_m=0.05), icp.make_cloud(source_xy, voxel_m=0.05)
    plain = icp.register(target, source, prior=np.zeros(3), max_distance_m=0.5, iterations=30, sigma_m=0.01)
    found = icp.register_search(target, source, priors=[np.zeros(3)], distances_m=[0.3, 0.15], iterations=30,
                                sigma_m=0.01, prior_cost=(0.1, 0.1))
    err = lambda r: (np.hypot(*(r.rel_pose[:2] - motion[:2])), abs(geo.wrap_angle(r.rel_pose[2] - motion[2])))  # noqa: E731
    assert found.ok and err(found)[0] < 0.03 and err(found)[1] < np.radians(1.0)
    assert not plain.ok or err(plain)[0] > 0.3 or err(plain)[1] > np.radians(10)  # one guess is not enough
