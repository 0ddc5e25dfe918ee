"""Sensor models against known geometry: gravity at rest, ground strikes, mixed pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapreview.sim import frames
from mapreview.sim.laser import Scene
from mapreview.sim.sensors import GROUND_LABEL, ImuModel, LaserModel, specific_force_flu
from mapreview.sim.world import Ground, Movers, World


def _world(centres, radii, ground=None) -> World:
    centres = np.asarray(centres, float).reshape(-1, 2)
    radii = np.asarray(radii, float)
    none = np.zeros((0, 2))
    return World(
        scenario="test", bounds=np.array([-50.0, -50.0, 50.0, 50.0]), trees_xy=centres, tree_radius_m=radii,
        seg_p0=none, seg_p1=none, pillars_xy=none, blobs=[], blob_bands_m=none, blob_kind=[],
        ground=ground or Ground(), movers=Movers(none, none, np.zeros(0), np.zeros(4)),
        scene=Scene(centres, radii),
    )


def test_imu_at_rest_reads_gravity_up():
    R = np.repeat(np.eye(3)[None], 2000, axis=0)
    f = specific_force_flu(R, np.zeros((2000, 3)))
    np.testing.assert_allclose(f, np.tile([0.0, 0.0, 9.81], (2000, 1)))
    model = ImuModel()
    meas = model.measure(np.arange(2000) * 0.02, R, np.zeros((2000, 3)), f, np.random.default_rng(0))
    mean = meas["specific_force"].mean(axis=0)
    assert mean[2] == pytest.approx(9.81, abs=4 * model.accel_bias_mps2)
    assert np.all(np.abs(mean[:2]) < 4 * model.accel_bias_mps2)
    assert np.all(np.abs(meas["angular_velocity"].mean(axis=0)) < 4 * model.gyro_bias_radps)


def test_imu_tilted_at_rest_sees_gravity_in_body_axes():
    # Pitched nose-up 10 deg (NED theta > 0): body x points partly up, so it reads +g sin(10°).
    R = frames.rotation_enu_flu(np.array([0.0]), np.array([math.radians(10)]), np.array([0.0]))
    f = specific_force_flu(R, np.zeros((1, 3)))[0]
    np.testing.assert_allclose(f, [9.81 * math.sin(math.radians(10)), 0.0, 9.81 * math.cos(math.radians(10))], atol=1e-12)


def test_laser_hits_known_tree_at_analytic_range():
    laser = LaserModel()
    world = _world([[12.0, 0.0]], [0.25])
    r, label = laser.ideal(world, np.array([0.0, 0.0, 1.5]), np.eye(3), 0.0)
    centre = laser.n_beams // 2  # angle 0
    assert laser.angles_rad[centre] == pytest.approx(0.0, abs=1e-12)
    assert r[centre] == pytest.approx(11.75, abs=1e-9)
    assert label[centre] == 0
    assert np.isinf(r[np.abs(laser.angles_rad) > 0.05]).all()


def test_tilted_scan_plane_strikes_flat_ground_at_the_analytic_range():
    # Nose down 4 deg at 1.5 m: a beam at angle a goes down by sin(4°) cos(a) per metre.
    laser = LaserModel()
    pitch = math.radians(4.0)
    R = frames.rotation_enu_flu(np.array([0.0]), np.array([-pitch]), np.array([math.pi / 2]))[0]
    r, label = laser.ideal(_world(np.zeros((0, 2)), []), np.array([0.0, 0.0, 1.5]), R, 0.0)
    a = laser.angles_rad
    expected = 1.5 / (math.sin(pitch) * np.cos(a))
    hit = np.isfinite(expected) & (expected > 0) & (expected <= laser.range_max_m)
    np.testing.assert_allclose(r[hit], expected[hit], rtol=1e-9)
    assert (label[hit] == GROUND_LABEL).all()
    assert np.isinf(r[~hit]).all()  # the rear beams point up into the sky


def test_sloped_ground_shortens_the_uphill_beams():
    # Level flight at 1.5 m over ground rising 8 deg towards +x: forward beams strike it.
    laser = LaserModel()
    ground = Ground(slope_xy=np.array([math.tan(math.radians(8.0)), 0.0]))
    r, label = laser.ideal(_world(np.zeros((0, 2)), [], ground), np.array([0.0, 0.0, 1.5]), np.eye(3), 0.0)
    centre = laser.n_beams // 2
    assert r[centre] == pytest.approx(1.5 / math.tan(math.radians(8.0)), rel=0.01)
    assert label[centre] == GROUND_LABEL
    assert np.isinf(r[0]) and np.isinf(r[-1])  # beams at +-135 deg point downhill


def test_mixed_pixels_fall_between_stem_and_background():
    laser = LaserModel(noise_m=0.0, dropout_prob=0.0, mixed_pixel_prob=1.0)
    world = _world([[5.0, 0.0], [20.0, 0.0]], [0.3, 3.0])
    ideal, label = laser.ideal(world, np.zeros(3), np.eye(3), 0.0)
    meas = laser.measure(ideal, label, world.scene.n_circles, np.random.default_rng(1))
    changed = np.flatnonzero(np.abs(meas - ideal) > 1e-3)
    assert changed.size == 2  # one edge beam on each side of the front stem
    for i in changed:
        assert label[i] == 0
        assert ideal[i] < meas[i] < 17.0 + 1e-6
    assert meas.dtype == np.float32


def test_dropouts_are_positive_infinity():
    laser = LaserModel(dropout_prob=0.5)
    world = _world([[40.0, 0.0]], [30.0])  # a large round wall 10 m ahead
    ideal, label = laser.ideal(world, np.zeros(3), np.eye(3), 0.0)
    meas = laser.measure(ideal, label, 1, np.random.default_rng(2))
    finite_ideal = np.isfinite(ideal)
    assert finite_ideal.sum() > 100
    dropped = finite_ideal & ~np.isfinite(meas)
    assert dropped.sum() > 0.3 * finite_ideal.sum()
    assert np.all(meas[dropped] == np.inf)
