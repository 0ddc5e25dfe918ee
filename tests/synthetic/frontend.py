"""A small synthetic forest flight for the front-end's tests and benchmark, built directly from
``mapreview.types`` with the project's ray caster: trees, a smooth level flight, a 270° laser,
an IMU (specific force, gyro, orientation) and a height sensor, all with ground truth.
``laser_imu_flight`` builds it (distinct from :func:`synthetic.graphs.synthetic_flight`,
which builds stage values for the back-end).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapreview import geometry as geo
from mapreview.sim.laser import raycast_circles
from mapreview.types import (
    Flight,
    HeightSource,
    HeightStream,
    ImuStream,
    LaserGeometry,
    PoseStream,
    ScanStream,
    StaticTransform,
    TreeMap,
)

G = 9.80665


def forest(seed: int, area=(60.0, 40.0), density_per_ha=400.0, spacing_m=2.5, radius=(0.08, 0.4)):
    """Trees ``(K, 2)`` centres and ``(K,)`` radii, Poisson-disc-like by rejection."""
    rng = np.random.default_rng(seed)
    want = int(density_per_ha * area[0] * area[1] / 1e4)
    pts: list[np.ndarray] = []
    for cand in rng.uniform([0, 0], area, size=(want * 20, 2)):
        if len(pts) >= want:
            break
        if not pts or np.min(np.linalg.norm(np.asarray(pts) - cand, axis=1)) >= spacing_m:
            pts.append(cand)
    xy = np.asarray(pts)
    return xy, rng.uniform(*radius, size=len(xy))


def trajectory(t: np.ndarray, centre=(30.0, 20.0), size=(18.0, 10.0), period_s=120.0):
    """A figure-eight (lemniscate-like) path: positions ``(N, 2)``, velocity, acceleration
    (world ENU) and the heading along the path."""
    w = 2 * np.pi / period_s
    cx, cy = centre
    ax, ay = size
    x, y = cx + ax * np.sin(w * t), cy + ay * np.sin(2 * w * t)
    vx, vy = ax * w * np.cos(w * t), 2 * ay * w * np.cos(2 * w * t)
    accx, accy = -ax * w * w * np.sin(w * t), -4 * ay * w * w * np.sin(2 * w * t)
    yaw = np.unwrap(np.arctan2(vy, vx))
    yaw_rate = (vx * accy - vy * accx) / (vx * vx + vy * vy)
    return np.column_stack([x, y]), np.column_stack([vx, vy]), np.column_stack([accx, accy]), yaw, yaw_rate


def laser_imu_flight(
    *,
    duration_s: float = 30.0,
    seed: int = 0,
    scan_hz: float = 10.0,
    imu_hz: float = 50.0,
    n_beams: int = 1081,
    fov_deg: float = 270.0,
    range_noise_m: float = 0.01,
    accel_noise_mps2: float = 0.05,
    gyro_noise_radps: float = 0.002,
    accel_bias_mps2=(0.05, -0.03, 0.0),
    height_m: float = 1.5,
    imu: bool = True,
    laser_x_m: float = 0.0,
) -> Flight:
    """A level flight through a synthetic forest with ground truth (see the module doc)."""
    rng = np.random.default_rng(seed + 1)
    trees, radii = forest(seed)
    t0 = 1_700_000_000_000_000_000
    ts = np.arange(0.0, duration_s, 1.0 / scan_hz)
    pos, _, _, yaw, _ = trajectory(ts)
    # keep trees off the path (the vehicle flies between stems)
    fine = trajectory(np.linspace(0, 120.0, 2400))[0]
    clear = np.min(np.linalg.norm(trees[:, None] - fine[None], axis=-1), axis=1) > 1.2
    trees, radii = trees[clear], radii[clear]
    geom = LaserGeometry(
        angle_min_rad=-np.radians(fov_deg) / 2,
        angle_increment_rad=np.radians(fov_deg) / (n_beams - 1),
        n_beams=n_beams,
        range_min_m=0.1,
        range_max_m=30.0,
        frame_id="laser",
    )
    ranges = np.empty((len(ts), n_beams), np.float32)
    for k in range(len(ts)):
        c, s = np.cos(yaw[k]), np.sin(yaw[k])
        origin = pos[k] + laser_x_m * np.array([c, s])
        r = raycast_circles(origin, yaw[k], geom.angles_rad, trees, radii, 30.0)
        ranges[k] = r + rng.normal(0, range_noise_m, n_beams)
    stamps = (t0 + ts * 1e9).astype(np.int64)
    scan = ScanStream("/scan", "sensor_msgs/msg/LaserScan", stamps, ranges, geom)
    ti = np.arange(0.0, duration_s, 1.0 / imu_hz)
    _, _, acc, yaw_i, rate_i = trajectory(ti)
    a_body = np.einsum("nij,nj->ni", geo.rot2(-yaw_i), acc)
    f = np.column_stack([a_body, np.full(len(ti), G)]) + np.asarray(accel_bias_mps2)
    f += rng.normal(0, accel_noise_mps2, f.shape)
    gyro = np.column_stack([np.zeros((len(ti), 2)), rate_i + rng.normal(0, gyro_noise_radps, len(ti))])
    # the IMU's own world frame has another heading origin than ours
    q = geo.quat_from_yaw(yaw_i + 0.7 + np.cumsum(rng.normal(0, gyro_noise_radps / np.sqrt(imu_hz), len(ti))))
    imu_stream = ImuStream("/imu", (t0 + ti * 1e9).astype(np.int64), q, gyro, f) if imu else None
    th = np.arange(0.0, duration_s, 1.0 / 20.0)
    height = HeightStream(
        "/height", "sensor_msgs/msg/Range", HeightSource.RANGE, (t0 + th * 1e9).astype(np.int64),
        height_m + rng.normal(0, 0.02, len(th)),
    )
    tt = np.arange(0.0, duration_s, 1.0 / 50.0)
    ptt, _, _, ytt, _ = trajectory(tt)
    truth = PoseStream(
        "/truth", "geometry_msgs/msg/PoseStamped", (t0 + tt * 1e9).astype(np.int64),
        np.column_stack([ptt, np.full(len(tt), height_m)]), geo.quat_from_yaw(ytt), "map",
    )
    T_bl = StaticTransform("base_link", "laser", np.array([laser_x_m, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    return Flight(
        paths=(Path("synthetic-forest"),), scan=scan, imu=imu_stream, height=height, truth=truth,
        truth_trees=TreeMap(trees, radii), T_body_laser=T_bl,
    )


# --------------------------------------------------------------------------------------------
