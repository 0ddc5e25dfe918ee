"""Sensor models: 2D laser scanner, IMU, height (range finder or barometer). All REP-103.

Laser (modelled on the paper's 30 m / 270° / 0.25° scanner): each beam is a 3D ray in the
tilted scan plane of the laser (the vehicle's roll and pitch tilt it). Stems, walls and pillars
span every height; branch clusters and bushes only their height band; the ground is found by
marching along the ray. Then the effects of a real scanner: mixed pixels at the edges of stems
(a range between the stem and what is behind it), Gaussian range noise, random dropouts
(+inf, REP-117), +inf beyond the maximum range and −inf below the minimum.

IMU: orientation ``R_enu_flu`` with a slowly drifting yaw (a magnetometer-free AHRS), angular
velocity and specific force in the body (FLU) frame with constant biases and white noise; at
rest the accelerometer reads +9.81 m/s² on z.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapreview.lazy import lazy_module
from mapreview.sim.world import World

if TYPE_CHECKING:
    from scipy.spatial import transform
else:
    transform = lazy_module("scipy.spatial.transform")

GROUND_LABEL = -2


@dataclass(frozen=True)
class LaserModel:
    """Beam geometry and error model; angles in the laser frame (x forward, CCW)."""

    n_beams: int = 1081
    fov_rad: float = float(np.deg2rad(270.0))
    range_max_m: float = 30.0
    range_min_m: float = 0.1
    noise_m: float = 0.01
    dropout_prob: float = 0.002
    mixed_pixel_prob: float = 0.3
    mixed_pixel_jump_m: float = 0.3
    ground_step_m: float = 1.0  # smooth terrain: linear interpolation between steps is mm-exact

    @property
    def angle_min_rad(self) -> float:
        return -self.fov_rad / 2.0

    @property
    def angle_increment_rad(self) -> float:
        return self.fov_rad / (self.n_beams - 1)

    @property
    def angles_rad(self) -> np.ndarray:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.n_beams)

    def ideal(
        self,
        world: World,
        origin_enu: np.ndarray,
        R_enu_laser: np.ndarray,
        t_s: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free ``(ranges (B,) m, label (B,))`` from a laser at ``origin_enu`` ``(3,)``
        with orientation ``R_enu_laser`` ``(3, 3)``; label is the scene object, ``-2`` ground,
        ``-1`` nothing."""
        a = self.angles_rad
        d = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)]) @ R_enu_laser.T  # (B, 3) world
        hn = np.hypot(d[:, 0], d[:, 1])
        hn = np.maximum(hn, 1e-9)
        horiz = np.arctan2(d[:, 1], d[:, 0])
        extra = None
        if len(world.movers):
            extra = (world.movers.at(t_s), world.movers.radius_m)
        r_h, label = world.scene.cast(
            origin_enu[:2], 0.0, horiz, self.range_max_m,
            beam_z0_m=float(origin_enu[2]), beam_dz_per_m=d[:, 2] / hn, extra_circles=extra,
        )
        r = r_h / hn  # horizontal distance -> distance along the tilted ray
        r_g = self._ground(world, origin_enu, d)
        ground = r_g < r
        r = np.where(ground, r_g, r)
        label = np.where(ground, GROUND_LABEL, label)
        far = r > self.range_max_m
        r[far] = np.inf
        label[far] = -1
        return r, label

    def _ground(self, world: World, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Distance along each ray to the first ground crossing (+inf if none within range)."""
        t = np.arange(self.ground_step_m, self.range_max_m + self.ground_step_m, self.ground_step_m)
        if world.ground.is_flat:
            with np.errstate(divide="ignore", invalid="ignore"):
                tg = -o[2] / d[:, 2]
            return np.where((d[:, 2] < 0) & (tg > 0), tg, np.inf)
        x = o[0] + t[None, :] * d[:, :1]
        y = o[1] + t[None, :] * d[:, 1:2]
        z = o[2] + t[None, :] * d[:, 2:3]
        gap = z - world.ground.height(x, y)  # (B, T) ray height above the ground
        below = gap <= 0.0
        hit = below.any(axis=1)
        k = np.argmax(below, axis=1)
        out = np.full(d.shape[0], np.inf)
        rows = np.flatnonzero(hit & (k > 0))
        if rows.size:
            k1 = k[rows]
            gap1 = gap[rows, k1]  # <= 0
            gap0 = gap[rows, k1 - 1]  # > 0
            frac = gap0 / np.maximum(gap0 - gap1, 1e-12)
            out[rows] = t[k1 - 1] + frac * self.ground_step_m
        out[hit & (k == 0)] = self.ground_step_m * 0.5
        return out

    def measure(
        self, ranges: np.ndarray, label: np.ndarray, n_circles: int, rng: np.random.Generator
    ) -> np.ndarray:
        """Apply mixed pixels, noise, dropouts and REP-117 limits; ``(B,)`` float32."""
        r = ranges.copy()
        # Mixed pixels: at a depth jump off a stem edge the footprint sees both surfaces.
        nb = r[1:], r[:-1]
        fin = np.isfinite(nb[0]) & np.isfinite(nb[1])
        with np.errstate(invalid="ignore"):
            jump = fin & (np.abs(nb[0] - nb[1]) > self.mixed_pixel_jump_m)
        near_is_right = nb[0] < nb[1]  # beam i+1 is the near one
        near_idx = np.where(near_is_right, np.arange(1, r.size), np.arange(r.size - 1))
        far_idx = np.where(near_is_right, np.arange(r.size - 1), np.arange(1, r.size))
        # ...only where the two beams see different objects (not a grazing view of one stem).
        edge = jump & (label[near_idx] >= 0) & (label[near_idx] < n_circles) & (label[near_idx] != label[far_idx])
        draw = rng.random(edge.size)
        w = rng.uniform(0.15, 0.85, edge.size)
        sel = edge & (draw < self.mixed_pixel_prob)
        r[near_idx[sel]] = ranges[near_idx[sel]] + w[sel] * (ranges[far_idx[sel]] - ranges[near_idx[sel]])
        noise = rng.normal(0.0, self.noise_m, r.size)
        drop = rng.random(r.size) < self.dropout_prob
        r = r + noise
        r[drop] = np.inf
        r[np.isfinite(r) & (r > self.range_max_m)] = np.inf
        r[np.isfinite(r) & (r < self.range_min_m)] = -np.inf
        return r.astype(np.float32)


@dataclass(frozen=True)
class ImuModel:
    """Noise, bias and drift of a small MEMS IMU with attitude estimation (SI units)."""

    gyro_noise_radps: float = 0.003
    gyro_bias_radps: float = 0.004
    accel_noise_mps2: float = 0.04
    accel_bias_mps2: float = 0.06
    attitude_noise_rad: float = 0.002
    yaw_drift_radps: float = float(np.deg2rad(0.5) / 60.0)  # about half a degree per minute
    yaw_walk_rad_sqrt_s: float = 0.0005

    def measure(
        self,
        t_s: np.ndarray,
        R_enu_flu: np.ndarray,
        omega_flu: np.ndarray,
        f_flu: np.ndarray,
        rng: np.random.Generator,
    ) -> dict[str, np.ndarray]:
        """Measured ``orientation_xyzw`` ``(N, 4)``, ``angular_velocity`` ``(N, 3)`` rad/s,
        ``specific_force`` ``(N, 3)`` m/s² from the true values at times ``t_s`` ``(N,)``."""
        n = t_s.size
        dt = np.diff(t_s, prepend=t_s[:1])
        sign = 1.0 if rng.random() < 0.5 else -1.0
        yaw_err = sign * self.yaw_drift_radps * (t_s - t_s[0]) + np.cumsum(
            rng.normal(0.0, 1.0, n) * self.yaw_walk_rad_sqrt_s * np.sqrt(dt)
        )
        tilt_err = rng.normal(0.0, self.attitude_noise_rad, (n, 2))
        # Errors applied in the world frame: the yaw error turns about world z.
        err = transform.Rotation.from_euler("ZYX", np.column_stack([yaw_err, tilt_err[:, 1], tilt_err[:, 0]]))
        q = (err * transform.Rotation.from_matrix(R_enu_flu)).as_quat()
        q = np.where(q[:, 3:4] < 0.0, -q, q)
        g_bias = rng.normal(0.0, self.gyro_bias_radps, 3)
        a_bias = rng.normal(0.0, self.accel_bias_mps2, 3)
        gyro = omega_flu + g_bias + rng.normal(0.0, self.gyro_noise_radps, (n, 3))
        accel = f_flu + a_bias + rng.normal(0.0, self.accel_noise_mps2, (n, 3))
        return {"orientation_xyzw": q, "angular_velocity": gyro, "specific_force": accel}


def specific_force_flu(R_enu_flu: np.ndarray, acc_enu: np.ndarray, gravity_mps2: float = 9.81) -> np.ndarray:
    """``(N, 3)`` body specific force ``R_enu_flu^T (a − g)``, g = (0, 0, −9.81) ENU: at rest
    it reads (0, 0, +9.81)."""
    f_world = acc_enu + np.array([0.0, 0.0, gravity_mps2])
    return np.einsum("nji,nj->ni", R_enu_flu, f_world)


def pressure_pa(altitude_m: np.ndarray, sea_level_pa: float = 101_325.0) -> np.ndarray:
    """International standard atmosphere pressure at ``altitude_m`` (troposphere)."""
    return sea_level_pa * (1.0 - 2.25577e-5 * altitude_m) ** 5.25588
