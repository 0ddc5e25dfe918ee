"""Tree extraction on synthetic scans cast with the project's ray caster (known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from mapreview.config import FrontendConfig
from mapreview.frontend.features import extract_trees, extract_trees_batch, preprocess
from mapreview.sim.laser import raycast_circles, raycast_segments
from mapreview.types import LaserGeometry

GEOM = LaserGeometry(-np.radians(135), np.radians(0.25), 1081, 0.1, 30.0)
TREES = np.array([[3.0, 1.0], [5.0, -2.0], [7.5, 4.0], [-2.0, 6.0], [2.5, -4.5], [9.0, -1.0], [0.5, -2.5]])
RADII = np.array([0.15, 0.3, 0.12, 0.4, 0.2, 0.25, 0.08])


def _scan(origin=(0.0, 0.0), yaw=0.0, trees=TREES, radii=RADII, noise=0.0, seed=0):
    r = raycast_circles(np.asarray(origin, float), yaw, GEOM.angles_rad, trees, radii, 30.0)
    return r + np.random.default_rng(seed).normal(0.0, noise, r.shape)


def _nearest(f, truth):
    d = np.linalg.norm(f.xy_m[:, None] - truth[None], axis=-1)
    return d.min(0), d.argmin(0)


def test_known_trees_centres_within_2cm_noise_free_and_noisy():
    for noise, seed in [(0.0, 0), (0.01, 1), (0.01, 2)]:
        f = extract_trees(_scan(noise=noise, seed=seed), GEOM)
        err, idx = _nearest(f, TREES)
        assert len(f) == len(TREES), (noise, f.xy_m)
        assert np.all(err < 0.02), (noise, err)
        assert np.all(np.abs(f.radius_m[idx] - RADII) < 0.03)
        # the covariance is a real 2x2 covariance of a plausible size
        assert np.all(np.linalg.eigvalsh(f.cov_xy) > 0)
        assert np.all(np.sqrt(f.cov_xy[:, 0, 0] + f.cov_xy[:, 1, 1]) < 0.1)


def test_walls_are_not_trees_and_trees_beside_walls_are():
    # a room: walls all around, two stems inside
    p0 = np.array([[-6.0, -5.0], [8.0, -5.0], [8.0, 7.0], [-6.0, 7.0]])
    p1 = np.roll(p0, -1, axis=0)
    walls = raycast_segments(np.zeros(2), 0.0, GEOM.angles_rad, p0, p1, 30.0)
    trees = raycast_circles(np.zeros(2), 0.0, GEOM.angles_rad, TREES[:2], RADII[:2], 30.0)
    f = extract_trees(np.minimum(walls, trees), GEOM)
    err, _ = _nearest(f, TREES[:2])
    assert len(f) == 2 and np.all(err < 0.02)
    assert len(extract_trees(walls, GEOM)) == 0


def test_partly_hidden_stem_is_rejected_or_unbiased():
    # a stem half hidden behind a nearer one: it must not come out with a shifted centre
    trees = np.array([[3.0, 0.35], [6.0, 0.0]])
    radii = np.array([0.2, 0.3])
    f = extract_trees(_scan(trees=trees, radii=radii), GEOM)
    d = np.linalg.norm(f.xy_m - trees[1], axis=1)
    assert np.all((d < 0.03) | (d > 0.5))
    assert np.min(np.linalg.norm(f.xy_m - trees[0], axis=1)) < 0.02


def test_invalid_ranges_spikes_and_limits():
    r = _scan(noise=0.005)
    r2 = r.copy()
    rng = np.random.default_rng(3)
    bad = rng.choice(GEOM.n_beams, 150, replace=False)
    r2[bad[:50]] = np.nan
    r2[bad[50:100]] = -np.inf
    r2[bad[100:]] = 0.05  # below the sensor's minimum
    f = extract_trees(r2, GEOM)
    err, _ = _nearest(f, TREES)
    assert np.sum(err < 0.03) >= len(TREES) - 2  # a few stems lose too many beams, none is biased
    # a lone spike in the middle of a trunk neither splits it nor survives preprocessing
    hit = np.flatnonzero(np.isfinite(r) & (np.abs(np.degrees(GEOM.angles_rad) + 21.8) < 0.5))
    r3 = r.copy()
    r3[hit[len(hit) // 2]] = 12.0
    clean = preprocess(r3, GEOM, FrontendConfig())
    assert np.isnan(clean[hit[len(hit) // 2]])
    err3, _ = _nearest(extract_trees(r3, GEOM), TREES)
    assert err3[1] < 0.02
    # all invalid: nothing, no error
    assert len(extract_trees(np.full(GEOM.n_beams, np.inf), GEOM)) == 0


def test_ground_strikes_are_masked():
    r = _scan()
    ground = np.full(GEOM.n_beams, np.inf)
    ground[:200] = 4.0  # these beams point down and reach the ground at 4 m
    r_g = r.copy()
    r_g[:200] = 4.0 + np.random.default_rng(0).normal(0, 0.01, 200)
    clean = preprocess(r_g, GEOM, FrontendConfig(), ground_range_m=ground)
    assert np.all(np.isnan(clean[:200]))
    assert np.isfinite(clean[200:]).sum() == np.isfinite(r[200:]).sum()


def test_batch_equals_single_and_beam_count_is_checked():
    scans = np.stack([_scan(origin=(0.1 * k, 0.0), noise=0.01, seed=k) for k in range(4)])
    batch = extract_trees_batch(scans, GEOM)
    for k in range(4):
        one = extract_trees(scans[k], GEOM)
        assert np.allclose(one.xy_m, batch[k].xy_m)
    with pytest.raises(ValueError, match="beams"):
        extract_trees(np.ones(10), GEOM)
