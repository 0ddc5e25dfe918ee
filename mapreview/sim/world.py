"""Simulated worlds (ENU, metres, origin at the take-off point).

* forest (paper §V): tree stems as circles of random radius placed by dart throwing with a
  minimum spacing (Poisson-disc-like) and kept clear of the flight path; plus what makes real
  forests hard (§V-C): clusters of thick branches at flight height (non-circular blobs that
  exist only in a height band), bushes (low blobs that a tilted scan plane strikes or passes
  over), sloped and undulating ground, and optionally people or animals walking (moving
  circles);
* indoor (paper Fig. 9): the room's walls, square concrete pillars and cylindrical poles as
  synthetic trees, on a flat floor.

Every random draw comes from the generator passed in, so a seed fixes the world.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mapreview.config import SimConfig
from mapreview.lazy import lazy_module
from mapreview.sim.laser import Scene

if TYPE_CHECKING:
    from scipy import spatial
else:
    spatial = lazy_module("scipy.spatial")


@dataclass(frozen=True)
class Ground:
    """Terrain height ``z = slope · (x, y) + A·(sin(k₁·p + φ₁) + sin(k₂·p + φ₂))/2 − z(0, 0)``.

    ``slope_xy`` ``(2,)`` dimensionless gradient; ``waves_k`` ``(2, 2)`` wave vectors 1/m;
    ``phases`` ``(2,)`` rad; ``amplitude_m``. Zero at the take-off point."""

    slope_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    amplitude_m: float = 0.0
    waves_k: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    phases: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def _raw(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h = self.slope_xy[0] * x + self.slope_xy[1] * y
        if self.amplitude_m:
            k = self.waves_k
            h = h + 0.5 * self.amplitude_m * (
                np.sin(k[0, 0] * x + k[0, 1] * y + self.phases[0]) + np.sin(k[1, 0] * x + k[1, 1] * y + self.phases[1])
            )
        return h

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (m, ENU z) at ``x``, ``y`` (any broadcastable shapes)."""
        return self._raw(np.asarray(x, float), np.asarray(y, float)) - self._raw(np.zeros(1), np.zeros(1))[0]

    @property
    def is_flat(self) -> bool:
        return not self.amplitude_m and not np.any(self.slope_xy)


@dataclass(frozen=True)
class Movers:
    """Moving circles bouncing inside ``bounds`` ``[xmin, ymin, xmax, ymax]``: start ``xy0``
    ``(J, 2)``, velocity ``vel`` ``(J, 2)`` m/s, ``radius_m`` ``(J,)``."""

    xy0: np.ndarray
    vel: np.ndarray
    radius_m: np.ndarray
    bounds: np.ndarray

    def __len__(self) -> int:
        return int(self.xy0.shape[0])

    def at(self, t_s: float) -> np.ndarray:
        """``(J, 2)`` centres at time ``t_s`` (reflecting at the bounds: a triangle wave)."""
        lo, hi = self.bounds[:2], self.bounds[2:]
        span = hi - lo
        u = np.mod(self.xy0 - lo + self.vel * t_s, 2.0 * span)
        return lo + np.where(u > span, 2.0 * span - u, u)


@dataclass(frozen=True)
class World:
    """Everything the laser can see. ``trees_xy`` ``(K, 2)`` and ``tree_radius_m`` ``(K,)`` are
    the ground-truth stems (forest trees or indoor poles); ``segments`` are walls and pillar
    faces; ``blobs`` are branch clusters and bushes with height bands ``blob_bands_m``
    ``(P, 2)`` (ENU z) and kinds ``blob_kind`` (``"branches"`` or ``"bush"``)."""

    scenario: str
    bounds: np.ndarray  # [xmin, ymin, xmax, ymax] of the generated area
    trees_xy: np.ndarray
    tree_radius_m: np.ndarray
    seg_p0: np.ndarray
    seg_p1: np.ndarray
    pillars_xy: np.ndarray
    blobs: list[np.ndarray]
    blob_bands_m: np.ndarray
    blob_kind: list[str]
    ground: Ground
    movers: Movers
    scene: Scene

    @property
    def n_trees(self) -> int:
        return int(self.trees_xy.shape[0])

    def counts(self) -> dict[str, int]:
        return {
            "trees": self.n_trees,
            "branch_clusters": sum(k == "branches" for k in self.blob_kind),
            "bushes": sum(k == "bush" for k in self.blob_kind),
            "pillars": int(self.pillars_xy.shape[0]),
            "wall_and_pillar_faces": int(self.seg_p0.shape[0]),
            "moving_objects": len(self.movers),
        }


def _blob(rng: np.random.Generator, centre: np.ndarray, size_m: float) -> np.ndarray:
    """A star-shaped irregular polygon ``(V, 2)`` of mean radius ``size_m`` (counter-clockwise)."""
    n = int(rng.integers(8, 15))
    ang = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
    rad = size_m * rng.uniform(0.45, 1.0, n)
    return centre + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])


def _dart_throw(
    rng: np.random.Generator,
    n_target: int,
    bounds: np.ndarray,
    min_spacing_m: float,
    radius_range: tuple[float, float],
    path_tree: spatial.cKDTree | None,
    clearance_m: float,
    radius_sampler: Callable[[int], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Random circles with centre spacing ≥ ``min_spacing_m`` (and ≥ the radii sum + 0.2 m),
    surface ≥ ``clearance_m`` from the path; tries a fixed number of candidates (deterministic)."""
    xy: list[np.ndarray] = []
    rad: list[float] = []
    tries = max(50 * n_target, 200)
    cand = rng.uniform(bounds[:2], bounds[2:], size=(tries, 2))
    cand_r = radius_sampler(tries)
    if path_tree is not None:
        d_path, _ = path_tree.query(cand)
        ok_path = d_path - cand_r >= clearance_m
    else:
        ok_path = np.ones(tries, bool)
    for c, r, ok in zip(cand, cand_r, ok_path, strict=False):
        if len(xy) >= n_target:
            break
        if not ok:
            continue
        if xy:
            arr = np.asarray(xy)
            d = np.hypot(*(arr - c).T)
            if np.any(d < np.maximum(min_spacing_m, np.asarray(rad) + r + 0.2)):
                continue
        xy.append(c)
        rad.append(float(r))
    return np.asarray(xy).reshape(-1, 2), np.asarray(rad, dtype=np.float64)


def make_ground(cfg: SimConfig, rng: np.random.Generator) -> Ground:
    """Terrain from ``SimConfig`` (slope direction and wave directions drawn from ``rng``)."""
    slope_dir = rng.uniform(0.0, 2.0 * np.pi)
    slope = math.tan(math.radians(cfg.ground_slope_deg)) * np.array([math.cos(slope_dir), math.sin(slope_dir)])
    dirs = rng.uniform(0.0, 2.0 * np.pi, 2)
    k = 2.0 * np.pi / max(cfg.ground_wavelength_m, 1e-3) * rng.uniform(0.7, 1.3, 2)
    waves = np.column_stack([k * np.cos(dirs), k * np.sin(dirs)])
    return Ground(slope, float(cfg.ground_amplitude_m), waves, rng.uniform(0.0, 2.0 * np.pi, 2))


def _movers(cfg: SimConfig, rng: np.random.Generator, bounds: np.ndarray) -> Movers:
    n = int(cfg.moving_objects)
    speed = rng.uniform(0.4, 1.2, n)
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    return Movers(
        xy0=rng.uniform(bounds[:2], bounds[2:], size=(n, 2)),
        vel=np.column_stack([speed * np.cos(heading), speed * np.sin(heading)]),
        radius_m=rng.uniform(0.2, 0.3, n),
        bounds=bounds.copy(),
    )


def make_forest(cfg: SimConfig, rng: np.random.Generator, path_xy: np.ndarray, ground: Ground) -> World:
    """A forest around ``path_xy`` ``(N, 2)`` (the reference path, kept clear of obstacles)."""
    w, h = float(cfg.area_m[0]), float(cfg.area_m[1])
    bounds = np.array([-w / 2, -h / 2, w / 2, h / 2])
    path_tree = spatial.cKDTree(path_xy)
    r_lo, r_hi = float(cfg.tree_radius_m[0]), float(cfg.tree_radius_m[1])

    def radii(n: int) -> np.ndarray:  # most stems are thin, a few are thick
        return r_lo + (r_hi - r_lo) * rng.beta(1.3, 3.5, n)

    n_trees = int(round(cfg.tree_density_per_ha * w * h / 10_000.0))
    trees_xy, trees_r = _dart_throw(rng, n_trees, bounds, cfg.tree_min_spacing_m, (r_lo, r_hi), path_tree, 1.0, radii)

    clutter = float(np.clip(cfg.clutter, 0.0, 1.0))
    blobs: list[np.ndarray] = []
    bands: list[tuple[float, float]] = []
    kinds: list[str] = []
    # Branch clusters: blobs beside a stem, in a band around the flight height.
    for i in rng.permutation(len(trees_xy))[: int(round(clutter * 0.4 * len(trees_xy)))]:
        size = rng.uniform(0.25, 0.7)
        ang = rng.uniform(0.0, 2.0 * np.pi)
        centre = trees_xy[i] + (trees_r[i] + size * 0.8) * np.array([math.cos(ang), math.sin(ang)])
        poly = _blob(rng, centre, size)
        if np.min(path_tree.query(poly)[0]) < 0.8:
            continue  # the planner's corridor is free of branches
        z0 = float(ground.height(centre[0], centre[1]))
        lo = z0 + cfg.flight_height_m - rng.uniform(0.2, 0.6)
        hi = z0 + cfg.flight_height_m + rng.uniform(0.3, 1.0)
        blobs.append(poly)
        bands.append((lo, hi))
        kinds.append("branches")
    # Bushes: low blobs on the ground, some reaching the scan plane.
    n_bush = int(round(clutter * 0.6 * len(trees_xy)))
    bush_xy = rng.uniform(bounds[:2], bounds[2:], size=(n_bush, 2))
    for c in bush_xy:
        size = rng.uniform(0.3, 1.1)
        poly = _blob(rng, c, size)
        if np.min(path_tree.query(poly)[0]) < 0.8:
            continue
        if len(trees_xy) and np.hypot(*(trees_xy - c).T).min() < size + trees_r.max():
            continue
        z0 = float(ground.height(c[0], c[1]))
        blobs.append(poly)
        bands.append((z0 - 1.0, z0 + rng.uniform(0.4, 1.9)))
        kinds.append("bush")
    scene = Scene(
        trees_xy,
        trees_r,
        polygons=blobs,
        polygon_bands_m=np.asarray(bands, float).reshape(-1, 2),
    )
    return World(
        scenario="forest",
        bounds=bounds,
        trees_xy=trees_xy,
        tree_radius_m=trees_r,
        seg_p0=np.zeros((0, 2)),
        seg_p1=np.zeros((0, 2)),
        pillars_xy=np.zeros((0, 2)),
        blobs=blobs,
        blob_bands_m=np.asarray(bands, float).reshape(-1, 2),
        blob_kind=kinds,
        ground=ground,
        movers=_movers(cfg, rng, bounds),
        scene=scene,
    )


def make_indoor(cfg: SimConfig, rng: np.random.Generator, path_xy: np.ndarray) -> World:
    """A room ``cfg.room_m`` around the take-off point with walls, square pillars and poles."""
    w, h = float(cfg.room_m[0]), float(cfg.room_m[1])
    bounds = np.array([-w / 2, -h / 2, w / 2, h / 2])
    path_tree = spatial.cKDTree(path_xy)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    walls_p0, walls_p1 = corners, np.roll(corners, -1, axis=0)
    # Pillars on a regular structural grid, where the path leaves room for them.
    half = cfg.pillar_size_m / 2.0
    grid = np.array([[x, y] for x in np.linspace(-w / 2, w / 2, 7)[1:-1] for y in np.linspace(-h / 2, h / 2, 5)[1:-1]])
    pillars = [c for c in grid if path_tree.query(c)[0] > half * math.sqrt(2.0) + 0.8]
    pillars_xy = np.asarray(pillars).reshape(-1, 2)
    sq = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    p0 = [walls_p0] + [c + sq for c in pillars_xy]
    p1 = [walls_p1] + [c + np.roll(sq, -1, axis=0) for c in pillars_xy]
    seg_p0, seg_p1 = np.vstack(p0), np.vstack(p1)

    inner = bounds + np.array([0.5, 0.5, -0.5, -0.5])
    r = float(cfg.pole_radius_m)
    xy, rad = _dart_throw(
        rng, int(cfg.indoor_poles), inner, max(cfg.tree_min_spacing_m, 1.0), (r, r), path_tree, 0.8,
        lambda n: np.full(n, r),
    )
    if len(pillars_xy) and len(xy):  # keep poles off the pillars
        keep = spatial.cKDTree(pillars_xy).query(xy)[0] > half * math.sqrt(2.0) + r + 0.3
        xy, rad = xy[keep], rad[keep]
    scene = Scene(xy, rad, segments=(seg_p0, seg_p1))
    return World(
        scenario="indoor",
        bounds=bounds,
        trees_xy=xy,
        tree_radius_m=rad,
        seg_p0=seg_p0,
        seg_p1=seg_p1,
        pillars_xy=pillars_xy,
        blobs=[],
        blob_bands_m=np.zeros((0, 2)),
        blob_kind=[],
        ground=Ground(),
        movers=_movers(cfg, rng, bounds + np.array([1.0, 1.0, -1.0, -1.0])),
        scene=scene,
    )
