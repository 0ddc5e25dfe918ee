"""Analytic ray casting: known geometry gives known ranges."""

from __future__ import annotations

import numpy as np

from mapreview.sim.laser import Scene, raycast_circles, raycast_polygons, raycast_segments


def test_ray_at_known_tree_gives_analytic_range():
    # Tree of radius 0.3 m centred 10 m ahead along a heading of 30 degrees.
    yaw = np.deg2rad(30.0)
    origin = np.array([1.0, -2.0])
    centre = origin + 10.0 * np.array([np.cos(yaw), np.sin(yaw)])
    ranges = raycast_circles(origin, yaw, np.array([0.0]), centre[None], np.array([0.3]), 30.0)
    assert ranges.shape == (1,)
    assert abs(ranges[0] - 9.7) < 1e-12


def test_offset_beam_matches_chord_formula():
    # Beam at angle a hits a circle of radius r at distance D: t = D cos a - sqrt(r^2 - D^2 sin^2 a)
    D, r = 8.0, 0.5
    a = np.linspace(-0.1, 0.1, 81)
    ranges = raycast_circles(np.zeros(2), 0.0, a, np.array([[D, 0.0]]), np.array([r]), 30.0)
    s = D * np.sin(a)
    expected = np.where(np.abs(s) <= r, D * np.cos(a) - np.sqrt(np.clip(r**2 - s**2, 0, None)), np.inf)
    np.testing.assert_allclose(ranges, expected, rtol=0, atol=1e-9)
    assert np.isinf(ranges).any() and np.isfinite(ranges).any()


def test_nearest_of_several_circles_and_max_range():
    centres = np.array([[5.0, 0.0], [3.0, 0.0], [40.0, 0.0], [0.0, -4.0]])
    radii = np.array([0.2, 0.1, 1.0, 0.5])
    angles = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi])
    r, idx = raycast_circles(np.zeros(2), 0.0, angles, centres, radii, 30.0, return_index=True)
    np.testing.assert_allclose(r[[0, 2]], [2.9, 3.5])
    assert np.isinf(r[1]) and np.isinf(r[3])
    assert list(idx) == [1, -1, 3, -1]


def test_segments_and_polygons():
    # A wall at x = 4 from y=-10..10: range along angle a is 4 / cos(a).
    a = np.linspace(-1.0, 1.0, 11)
    r = raycast_segments(np.zeros(2), 0.0, a, np.array([[4.0, -10.0]]), np.array([[4.0, 10.0]]), 30.0)
    np.testing.assert_allclose(r, 4.0 / np.cos(a))
    square = np.array([[2.0, -1.0], [4.0, -1.0], [4.0, 1.0], [2.0, 1.0]])
    rp = raycast_polygons(np.zeros(2), 0.0, np.array([0.0, np.pi]), [square], 30.0)
    assert rp[0] == 2.0 and np.isinf(rp[1])


def test_scene_combines_objects_and_matches_direct_cast():
    rng = np.random.default_rng(3)
    centres = rng.uniform(-20, 20, size=(200, 2))
    radii = rng.uniform(0.05, 0.5, size=200)
    angles = np.linspace(-3 * np.pi / 4, 3 * np.pi / 4, 1081)
    scene = Scene(centres, radii, segments=(np.array([[-25.0, 25.0]]), np.array([[25.0, 25.0]])))
    r_scene, _ = scene.cast(np.array([0.3, 0.1]), 0.7, angles, 30.0)
    r_direct = np.minimum(
        raycast_circles(np.array([0.3, 0.1]), 0.7, angles, centres, radii, 30.0),
        raycast_segments(np.array([0.3, 0.1]), 0.7, angles, np.array([[-25.0, 25.0]]), np.array([[25.0, 25.0]]), 30.0),
    )
    np.testing.assert_array_equal(r_scene, r_direct)


def test_height_bands_let_a_tilted_beam_pass_over_a_bush():
    # Bush 0..1 m high, 5 m ahead; the beam starts at 1.5 m and descends 0.05 m per metre:
    # at the bush it is at 1.25 m (passes over), at 12 m (a stem) it is at 0.9 m.
    square = np.array([[5.0, -0.5], [6.0, -0.5], [6.0, 0.5], [5.0, 0.5]])
    bands = np.array([[0.0, 1.0]])
    slope = np.array([-0.05])
    r = raycast_polygons(np.zeros(2), 0.0, np.zeros(1), [square], 30.0, z_bands_m=bands, beam_z0_m=1.5, beam_dz_per_m=slope)
    assert np.isinf(r[0])
    r_steep = raycast_polygons(np.zeros(2), 0.0, np.zeros(1), [square], 30.0, z_bands_m=bands, beam_z0_m=1.5, beam_dz_per_m=np.array([-0.2]))
    assert r_steep[0] == 5.0
    scene = Scene(np.array([[12.0, 0.0]]), np.array([0.2]), polygons=[square], polygon_bands_m=bands)
    rs, label = scene.cast(np.zeros(2), 0.0, np.zeros(1), 30.0, beam_z0_m=1.5, beam_dz_per_m=slope)
    assert abs(rs[0] - 11.8) < 1e-12 and label[0] == 0


def _brute_force(origin, angles, centres, radii, p0, p1, max_range):
    """One beam at a time, straight from the geometry (the reference for the vectorised cast)."""
    out = np.full(angles.size, np.inf)
    for b, a in enumerate(angles):
        d = np.array([np.cos(a), np.sin(a)])
        for c, r in zip(centres, radii, strict=False):
            f = c - origin
            proj = d @ f
            disc = proj**2 - f @ f + r**2
            if disc >= 0 and proj - np.sqrt(disc) >= 0:
                out[b] = min(out[b], proj - np.sqrt(disc))
        for s0, s1 in zip(p0, p1, strict=False):
            m = np.column_stack([d, s0 - s1])
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, u = np.linalg.solve(m, s0 - origin)
            if t >= 0 and 0 <= u <= 1:
                out[b] = min(out[b], t)
    out[out > max_range] = np.inf
    return out


def test_vectorised_cast_matches_brute_force_all_around():
    rng = np.random.default_rng(11)
    centres = rng.uniform(-15, 15, size=(40, 2))
    radii = rng.uniform(0.05, 0.5, size=40)
    p0 = rng.uniform(-15, 15, size=(10, 2))
    p1 = p0 + rng.uniform(-3, 3, size=(10, 2))
    origin = np.array([0.2, -0.4])
    # Full circle of beams, including the wrap at +-pi.
    angles = np.linspace(-np.pi, np.pi, 721)
    r_c = raycast_circles(origin, 2.5, angles, centres, radii, 12.0)
    r_s = raycast_segments(origin, 2.5, angles, p0, p1, 12.0)
    expected = _brute_force(origin, angles + 2.5, centres, radii, p0, p1, 12.0)
    np.testing.assert_allclose(np.minimum(r_c, r_s), expected, atol=1e-9)
    assert np.isfinite(expected).sum() > 50
