"""``simulate``: build a world, fly the paper's quadrotor through it, record a real-format log.

Steps: reference path (a figure-eight through the take-off point, so the flight revisits it:
loop closures exist) → world around it (obstacles kept off the path) → closed-loop flight
(:mod:`mapreview.sim.flight`) → sensors sampled from the flown trajectory → messages written
in time order (:class:`mapreview.logs.writer.LogWriter`) → tracking report (paper Fig. 8).

Independent random streams (world, gusts, estimate, each sensor) are spawned from the seed, so
one seed fixes the world and the log byte for byte, and changing one sensor's noise does not
move the trees.

Topics (REP-103; header stamps equal log times):

| topic | type | rate |
| --- | --- | --- |
| ``/scan`` | sensor_msgs/LaserScan, frame ``laser`` | ``laser_rate_hz`` |
| ``/imu/data`` | sensor_msgs/Imu, frame ``imu_link`` | ``imu_rate_hz`` |
| ``/height`` or ``/pressure`` | sensor_msgs/Range (frame ``range_link``) or FluidPressure | ``height_rate_hz`` |
| ``/ground_truth/odom`` | nav_msgs/Odometry ``map`` → ``base_link`` | ``truth_rate_hz`` |
| ``/ground_truth/trees`` | visualization_msgs/MarkerArray, one CYLINDER per tree | once |
| ``/reference/path`` | nav_msgs/Path, the reference trajectory (5 Hz poses) | once |
| ``/tf_static`` | tf2_msgs/TFMessage: base_link → laser, imu_link, range_link or pressure_link | once |
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapreview.config import SimConfig
from mapreview.errors import ConfigError, LogError, MapReviewError
from mapreview.geometry import (
    compose,
    interpolate_poses,
    inverse,
    rot2,
    transform_points,
    wrap_angle,
)
from mapreview.logs.writer import LogWriter
from mapreview.sim.flight import Feedback, Trajectory, fly
from mapreview.sim.reference import Reference, build_reference, figure_eight
from mapreview.sim.report import SimResult, write_report
from mapreview.sim.sensors import ImuModel, LaserModel, pressure_pa, specific_force_flu
from mapreview.sim.world import World, make_forest, make_ground, make_indoor
from mapreview.types import FrontEnd

#: Estimates a recorded log: the onboard estimator behind ``controller_feedback="frontend"``.
#: The caller hands it in (:func:`mapreview.pipeline.log_estimator` builds the project's
#: front-end); the simulator only records the log and measures the estimate against its truth.
Estimator = Callable[[Path], FrontEnd]

log = logging.getLogger(__name__)

TAKEOFF_S = 4.0
RAMP_S = 4.0
HOVER_S = 3.0
RANGE_LINK_Z_M = -0.03
SITE_ALTITUDE_M = 30.0  # barometer: altitude of the take-off point above sea level
_QUAT_DOWN = (0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5))  # x axis pointing down (Range's axis)


# ------------------------------------------------------------------------------------------------
def _gerono_length(half: np.ndarray) -> float:
    u = np.linspace(0.0, 2.0 * np.pi, 4001)
    dx = half[0] * np.cos(u)
    dy = 2.0 * half[1] * np.cos(2.0 * u)
    sp = np.hypot(dx, dy)
    return float(np.sum(0.5 * (sp[1:] + sp[:-1]) * np.diff(u)))


def plan_reference(cfg: SimConfig, ground_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> Reference:
    """The figure-eight reference for ``cfg``: as large as the area allows (margin for trees
    around it), flown enough laps to fill the duration at ``speed_mps``."""
    if cfg.scenario == "forest":
        extent = np.asarray(cfg.area_m, float) / 2.0 - 8.0
    else:
        extent = np.asarray(cfg.room_m, float) / 2.0 - 2.5
    extent = np.maximum(extent, 1.0)
    half = extent.copy()  # x amplitude, and amplitude of the sin(2u) lobe in y
    move_s = max(cfg.duration_s - TAKEOFF_S - HOVER_S, 2.0 * RAMP_S + 1.0)
    needed = cfg.speed_mps * (move_s - RAMP_S)
    full = _gerono_length(half)
    laps = int(cfg.laps) if cfg.laps > 0 else max(1, math.ceil(needed / full))
    scale = min(1.0, needed / (laps * full))
    waypoints = figure_eight(np.zeros(2), half * scale, n=16)
    return build_reference(
        waypoints,
        closed=True,
        duration_s=cfg.duration_s,
        speed_mps=cfg.speed_mps,
        height_m=cfg.flight_height_m,
        laps=laps,
        takeoff_s=TAKEOFF_S,
        ramp_s=RAMP_S,
        hover_s=HOVER_S,
        yaw_mode=cfg.yaw_mode,
        rate_hz=50.0,
        ground_fn=ground_fn,
        start_height_m=cfg.gear_height_m,
    )


def _check(cfg: SimConfig) -> None:
    if cfg.scenario not in ("forest", "indoor"):
        raise ConfigError(f"sim.scenario must be 'forest' or 'indoor', not {cfg.scenario!r}")
    if cfg.height_sensor not in ("range", "pressure"):
        raise ConfigError(f"sim.height_sensor must be 'range' or 'pressure', not {cfg.height_sensor!r}")
    if cfg.controller_feedback not in ("truth", "frontend", "model"):
        raise ConfigError(
            f"sim.controller_feedback must be 'truth', 'frontend' or 'model', not {cfg.controller_feedback!r}"
        )
    if cfg.yaw_mode not in ("tangent", "fixed"):
        raise ConfigError(f"sim.yaw_mode must be 'tangent' or 'fixed', not {cfg.yaw_mode!r}")
    if cfg.duration_s < 2.0 * RAMP_S + TAKEOFF_S + HOVER_S + 1.0:
        raise ConfigError(f"sim.duration_s = {cfg.duration_s} is too short; use at least {2 * RAMP_S + TAKEOFF_S + HOVER_S + 1:.0f} s")
    for name in ("laser_rate_hz", "imu_rate_hz", "truth_rate_hz", "height_rate_hz", "control_rate_hz"):
        rate = getattr(cfg, name)
        ratio = cfg.physics_rate_hz / rate if rate > 0 else math.inf
        if rate <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(
                f"sim.{name} = {rate} must divide sim.physics_rate_hz = {cfg.physics_rate_hz} "
                "(sensors are sampled at physics steps); e.g. 10, 20, 25, 40 or 50 Hz"
            )
    if cfg.laser_beams < 2:
        raise ConfigError("sim.laser_beams must be at least 2")


def simulate(
    config: SimConfig,
    out: str | Path,
    *,
    report_dir: Path | None = None,
    estimator: Estimator | None = None,
) -> SimResult:
    """Simulate a flight per ``config`` and record it to ``out`` (``.mcap`` or ``.bag``).

    ``report_dir`` (optional): write ``tracking.png`` and ``tracking.json`` (Fig. 8 style).
    ``estimator`` (needed for ``controller_feedback="frontend"``): estimates a recorded log;
    :func:`mapreview.pipeline.log_estimator` builds the project's front-end.
    """
    cfg = config
    out = _check_output(cfg, Path(out), estimator)
    seeds = np.random.SeedSequence(int(cfg.seed)).spawn(8)
    rng_world, rng_gust, rng_est, rng_laser, rng_imu, rng_height, rng_ground = (
        np.random.default_rng(s) for s in seeds[:7]
    )
    world, reference = _make_world(cfg, rng_world, rng_ground)
    traj, note = _fly(cfg, out, world, reference, seeds[7], rng_gust, rng_est, estimator)
    topics = _record(cfg, out, world, reference, traj, rng_laser, rng_imu, rng_height)

    every = int(round(cfg.physics_rate_hz / cfg.truth_rate_hz))
    idx = np.arange(0, traj.t_s.size, every)
    t = traj.t_s[idx]
    err = traj.position_m[idx, :2] - traj.ref_position_m[idx, :2]
    result = SimResult(
        path=out,
        config=cfg,
        world=world,
        reference=reference,
        t_s=t,
        stamp_ns=cfg.start_time_ns + np.round(t * 1e9).astype(np.int64),
        position_m=traj.position_m[idx],
        yaw_rad=traj.yaw_rad[idx],
        ref_position_m=traj.ref_position_m[idx],
        tracking_error_m=err,
        tracking=_tracking(traj, idx, err),
        topics=topics,
        size_bytes=out.stat().st_size,
        feedback_note=note,
    )
    if report_dir is not None:
        result = dataclasses.replace(result, report_files=write_report(result, Path(report_dir)))
    return result


def _check_output(cfg: SimConfig, out: Path, estimator: Estimator | None) -> Path:
    """Refuse, before flying, what would fail after it: a front-end feedback without an
    estimator, an output folder that cannot be made, a file name that says another format."""
    _check(cfg)
    if cfg.controller_feedback == "frontend" and estimator is None:
        raise ConfigError(
            "sim.controller_feedback is 'frontend' but no estimator was handed in; pass "
            "simulate(..., estimator=mapreview.pipeline.log_estimator()) or use 'truth' or 'model'"
        )
    try:  # fail before flying, not after
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(out, f"cannot create the output folder ({exc.strerror})", "choose a writable --out path") from exc
    implied = {".bag": "bag", ".mcap": "mcap"}.get(out.suffix)
    if implied is not None and implied != cfg.format:
        raise ConfigError(
            f"{out}: the file name says {implied} but sim.format is {cfg.format!r}; "
            f"name the file .{cfg.format} or set the format to {implied} (--format {implied})"
        )
    return out


def _make_world(cfg: SimConfig, rng_world: np.random.Generator, rng_ground: np.random.Generator) -> tuple[World, Reference]:
    """The reference trajectory and the world built around its path (forest or indoor)."""
    ground = make_ground(cfg, rng_ground) if cfg.scenario == "forest" else None
    ground_fn = ground.height if ground is not None else None
    reference = plan_reference(cfg, ground_fn)
    path_xy = reference.at(np.linspace(0.0, reference.duration_s, int(reference.duration_s * 20) + 1))["pos"][:, :2]
    if ground is not None:
        world = make_forest(cfg, rng_world, path_xy, ground)
    else:
        world = make_indoor(cfg, rng_world, path_xy)
    log.info("world: %s", world.counts())
    return world, reference


def _fly(
    cfg: SimConfig, out: Path, world: World, reference: Reference, seed: np.random.SeedSequence,
    rng_gust: np.random.Generator, rng_est: np.random.Generator, estimator: Estimator | None,
) -> tuple[Trajectory, str]:
    """The flight with the controller fed per ``sim.controller_feedback``, and what fed it."""

    def flight(feedback: Feedback, rng: np.random.Generator) -> Trajectory:
        return fly(
            reference,
            world.ground,
            rng=rng,
            gear_height_m=cfg.gear_height_m,
            physics_rate_hz=cfg.physics_rate_hz,
            control_rate_hz=cfg.control_rate_hz,
            drag_per_s=cfg.drag_per_s,
            gust_mps2=cfg.gust_mps2,
            gust_time_s=cfg.gust_time_s,
            feedback=feedback,
        )

    if cfg.controller_feedback == "frontend" and estimator is not None:
        # Pass 1 on truth, the project's front-end on its log, pass 2 fed by truth + its errors.
        first = flight("truth", np.random.default_rng(seed))
        feedback, note = _frontend_feedback(cfg, out, world, reference, first, seed, estimator)
        return flight(feedback, np.random.default_rng(seed)), note
    if cfg.controller_feedback == "model":
        return flight("model", rng_est), "a noise-and-drift model of an onboard estimate"
    return flight("truth", rng_gust), "the true state"


def _tracking(traj: Trajectory, idx: np.ndarray, err: np.ndarray) -> dict[str, float]:
    """RMS and maximum tracking errors after take-off, at the truth rate."""
    flying = traj.t_s[idx] >= TAKEOFF_S
    return {
        "rms_x_m": float(np.sqrt(np.mean(err[flying, 0] ** 2))),
        "rms_y_m": float(np.sqrt(np.mean(err[flying, 1] ** 2))),
        "max_x_m": float(np.abs(err[flying, 0]).max()),
        "max_y_m": float(np.abs(err[flying, 1]).max()),
        "rms_z_m": float(np.sqrt(np.mean((traj.position_m[idx, 2] - traj.ref_position_m[idx, 2])[flying] ** 2))),
    }


# ------------------------------------------------------------------------------------------------
def _frontend_feedback(
    cfg: SimConfig,
    out: Path,
    world: World,
    reference: Reference,
    first: Trajectory,
    seed: np.random.SeedSequence,
    estimator: Estimator,
) -> tuple[Feedback, str]:
    """What the controller sees when fed by an onboard estimator (paper §V-B closed loop).

    The estimator runs offline, so the closed loop is approximated in two passes: the flight
    ``first`` (fed by truth) is recorded, ``estimator`` (the project's front-end, handed in by
    the caller) estimates it, and its errors (Kalman-filter position and velocity, keyframe
    heading; the estimate placed in the map by the true pose at its first keyframe, as an
    initialised system would be, not fitted) are added to the true state of the second pass.
    Falls back to the noise-and-drift model when the estimator fails.
    """
    rngs = [np.random.default_rng(s) for s in seed.spawn(3)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"first_pass{out.suffix or '.mcap'}"
            _record(cfg, path, world, reference, first, *rngs)
            fe = estimator(path)
    except (ImportError, MapReviewError) as exc:
        log.warning("front-end feedback unavailable (%s); using the estimate model instead", exc)
        model = "model"
        return model, "a noise-and-drift model of an onboard estimate (the front-end failed)"

    t0 = int(cfg.start_time_ns)
    truth_ns = t0 + np.round(first.t_s * 1e9).astype(np.int64)
    truth_pose = np.column_stack([first.position_m[:, :2], first.yaw_rad])
    T_map_fe = compose(interpolate_poses(truth_ns, truth_pose, fe.stamp_ns[:1])[0], inverse(fe.poses[0]))
    est_xy = transform_points(T_map_fe, fe.state[:, :2])
    est_v = fe.state[:, 3:5] @ rot2(T_map_fe[2]).T
    t_state = (fe.state_stamp_ns - t0) * 1e-9
    t_key = (fe.stamp_ns - t0) * 1e-9
    est_yaw = np.unwrap(fe.poses[:, 2] + T_map_fe[2])
    t = first.t_s
    # Errors on the physics grid (ENU): position, velocity, heading.
    e = np.column_stack([
        np.interp(t, t_state, est_xy[:, 0]) - first.position_m[:, 0],
        np.interp(t, t_state, est_xy[:, 1]) - first.position_m[:, 1],
        np.interp(t, t_state, est_v[:, 0]) - first.velocity_mps[:, 0],
        np.interp(t, t_state, est_v[:, 1]) - first.velocity_mps[:, 1],
        wrap_angle(np.interp(t, t_key, est_yaw) - first.yaw_rad),
    ])

    def feedback(k: int, p: np.ndarray, v: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray, float]:
        ek = e[min(k, len(e) - 1)]
        # ENU errors into the controllers' NED: (east, north) -> (north, east), yaw sign flips.
        return p + np.array([ek[1], ek[0], 0.0]), v + np.array([ek[3], ek[2], 0.0]), psi - ek[4]

    ate = float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))
    drift = float(np.hypot(e[-1, 0], e[-1, 1]))
    return feedback, (
        f"the front-end's estimate (its errors on a first, truth-fed pass: position rms {ate:.2f} m, "
        f"final {drift:.2f} m)"
    )


# ------------------------------------------------------------------------------------------------
def _record(
    cfg: SimConfig,
    out: Path,
    world: World,
    reference: Reference,
    traj: Trajectory,
    rng_laser: np.random.Generator,
    rng_imu: np.random.Generator,
    rng_height: np.random.Generator,
) -> dict[str, int]:
    """Write every stream in log-time order; returns message counts per topic."""
    clock = _Clock(int(cfg.start_time_ns), cfg.physics_rate_hz, traj)
    with LogWriter(out, fmt=cfg.format, compression=cfg.compression) as w:
        m = w.msg
        events = (
            _static_events(m, cfg, world, reference, clock)
            + _truth_events(m, cfg, traj, clock)
            + _imu_events(m, cfg, traj, clock, rng_imu)
            + _height_events(m, cfg, world, traj, clock, rng_height)
            + _laser_events(m, cfg, world, traj, clock, rng_laser)
        )
        events.sort(key=lambda e: (e[0], e[1]))
        counts: dict[str, int] = {}
        for s, _, topic, typ, msg in events:
            w.add(topic, typ, msg, s)
            counts[topic] = counts.get(topic, 0) + 1
    return counts


# One message to write: (stamp_ns, order among equal stamps, topic, type, payload).
_Event = tuple[int, int, str, str, object]
_Msg = Callable[..., object]


@dataclass(frozen=True)
class _Clock:
    """Log time of the trajectory's physics steps: ``stamp(t_s)`` in ns from the log's start,
    ``steps(rate_hz)`` the physics-step indices of a stream at that rate."""

    t0: int
    physics_rate_hz: float
    traj: Trajectory

    def stamp(self, t_s: float) -> int:
        return self.t0 + int(round(t_s * 1e9))

    def steps(self, rate_hz: float) -> np.ndarray:
        return np.arange(0, self.traj.t_s.size, int(round(self.physics_rate_hz / rate_hz)))


def _static_events(m: _Msg, cfg: SimConfig, world: World, reference: Reference, clock: _Clock) -> list[_Event]:
    """Once, at the start: the static transforms, the true stems as markers, the reference path."""
    t0 = clock.t0

    def tf(child: str, xyz: tuple[float, ...], q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> object:
        return m(
            "geometry_msgs/msg/TransformStamped",
            header=(t0, "base_link"),
            child_frame_id=child,
            transform={
                "translation": dict(zip("xyz", map(float, xyz), strict=True)),
                "rotation": dict(zip("xyzw", q, strict=True)),
            },
        )

    offset = np.asarray(cfg.laser_offset_m, float)
    tfs = [tf("laser", tuple(offset)), tf("imu_link", (0.0, 0.0, 0.0))]
    if cfg.height_sensor == "range":
        tfs.append(tf("range_link", (0.0, 0.0, RANGE_LINK_Z_M), _QUAT_DOWN))
    else:
        tfs.append(tf("pressure_link", (0.0, 0.0, 0.0)))
    events: list[_Event] = [(t0, 0, "/tf_static", "tf2_msgs/msg/TFMessage", m("tf2_msgs/msg/TFMessage", transforms=tfs))]

    stem_h = 3.0 if world.scenario == "indoor" else 10.0
    markers = []
    for i, ((x, y), r) in enumerate(zip(world.trees_xy, world.tree_radius_m, strict=True)):
        zg = float(world.ground.height(x, y))
        markers.append(m(
            "visualization_msgs/msg/Marker",
            header=(t0, "map"), ns="trees", id=i, type=3, action=0,
            pose={"position": {"x": float(x), "y": float(y), "z": zg + stem_h / 2}, "orientation": {"w": 1.0}},
            scale={"x": 2.0 * float(r), "y": 2.0 * float(r), "z": stem_h},
            color={"r": 0.45, "g": 0.3, "b": 0.15, "a": 1.0},
        ))
    events.append((t0, 1, "/ground_truth/trees", "visualization_msgs/msg/MarkerArray",
                   m("visualization_msgs/msg/MarkerArray", markers=markers)))

    t_ref = np.arange(0.0, reference.duration_s + 1e-9, 0.2)
    ref = reference.at(t_ref)
    poses = [
        m("geometry_msgs/msg/PoseStamped", header=(clock.stamp(tt), "map"), pose=_pose(p, yaw))
        for tt, p, yaw in zip(t_ref, ref["pos"], ref["yaw"], strict=True)
    ]
    events.append((t0, 2, "/reference/path", "nav_msgs/msg/Path", m("nav_msgs/msg/Path", header=(t0, "map"), poses=poses)))
    return events


def _truth_events(m: _Msg, cfg: SimConfig, traj: Trajectory, clock: _Clock) -> list[_Event]:
    """The true pose and body-frame twist at ``truth_rate_hz``."""
    events: list[_Event] = []
    quat = _quats(traj.R_enu_flu)
    for k in clock.steps(cfg.truth_rate_hz):
        R = traj.R_enu_flu[k]
        v_body = R.T @ traj.velocity_mps[k]
        s = clock.stamp(traj.t_s[k])
        events.append((s, 3, "/ground_truth/odom", "nav_msgs/msg/Odometry", m(
            "nav_msgs/msg/Odometry",
            header=(s, "map"),
            child_frame_id="base_link",
            pose={"pose": {"position": _xyz(traj.position_m[k]), "orientation": _q(quat[k])}},
            twist={"twist": {"linear": _xyz(v_body), "angular": _xyz(traj.omega_flu_radps[k])}},
        )))
    return events


def _imu_events(m: _Msg, cfg: SimConfig, traj: Trajectory, clock: _Clock, rng_imu: np.random.Generator) -> list[_Event]:
    """The IMU's orientation, angular velocity and specific force at ``imu_rate_hz``."""
    ki = clock.steps(cfg.imu_rate_hz)
    f_flu = specific_force_flu(traj.R_enu_flu[ki], traj.acceleration_mps2[ki])
    imu = ImuModel().measure(traj.t_s[ki], traj.R_enu_flu[ki], traj.omega_flu_radps[ki], f_flu, rng_imu)
    im = ImuModel()
    cov_q = np.diag([im.attitude_noise_rad**2, im.attitude_noise_rad**2, 0.01**2]).ravel()
    cov_w = np.diag([im.gyro_noise_radps**2] * 3).ravel()
    cov_a = np.diag([im.accel_noise_mps2**2] * 3).ravel()
    events: list[_Event] = []
    for j, k in enumerate(ki):
        s = clock.stamp(traj.t_s[k])
        events.append((s, 4, "/imu/data", "sensor_msgs/msg/Imu", m(
            "sensor_msgs/msg/Imu",
            header=(s, "imu_link"),
            orientation=_q(imu["orientation_xyzw"][j]),
            orientation_covariance=cov_q,
            angular_velocity=_xyz(imu["angular_velocity"][j]),
            angular_velocity_covariance=cov_w,
            linear_acceleration=_xyz(imu["specific_force"][j]),
            linear_acceleration_covariance=cov_a,
        )))
    return events


def _height_events(
    m: _Msg, cfg: SimConfig, world: World, traj: Trajectory, clock: _Clock, rng_height: np.random.Generator,
) -> list[_Event]:
    """The height sensor at ``height_rate_hz``: a downward range finder over the ground, or a
    barometer with a slow drift."""
    kh = clock.steps(cfg.height_rate_hz)
    events: list[_Event] = []
    if cfg.height_sensor == "range":
        down = traj.R_enu_flu[kh] @ np.array([0.0, 0.0, -1.0])
        link = traj.position_m[kh] + traj.R_enu_flu[kh] @ np.array([0.0, 0.0, RANGE_LINK_Z_M])
        zg = world.ground.height(link[:, 0], link[:, 1])
        rng_m = (link[:, 2] - zg) / np.maximum(-down[:, 2], 1e-3) + rng_height.normal(0.0, 0.02, kh.size)
        rng_m = np.where(rng_m < 0.05, -np.inf, np.where(rng_m > 40.0, np.inf, rng_m))
        for k, r in zip(kh, rng_m, strict=True):
            s = clock.stamp(traj.t_s[k])
            events.append((s, 5, "/height", "sensor_msgs/msg/Range", m(
                "sensor_msgs/msg/Range", header=(s, "range_link"), radiation_type=1,
                field_of_view=0.03, min_range=0.05, max_range=40.0, range=float(r),
            )))
        return events
    drift = np.cumsum(rng_height.normal(0.0, 0.05, kh.size))  # Pa, slow weather drift
    p = pressure_pa(SITE_ALTITUDE_M + traj.position_m[kh, 2]) + drift + rng_height.normal(0.0, 1.5, kh.size)
    for k, pa in zip(kh, p, strict=True):
        s = clock.stamp(traj.t_s[k])
        events.append((s, 5, "/pressure", "sensor_msgs/msg/FluidPressure", m(
            "sensor_msgs/msg/FluidPressure", header=(s, "pressure_link"), fluid_pressure=float(pa), variance=2.25,
        )))
    return events


def _laser_events(
    m: _Msg, cfg: SimConfig, world: World, traj: Trajectory, clock: _Clock, rng_laser: np.random.Generator,
) -> list[_Event]:
    """The laser scans at ``laser_rate_hz``, cast in the world from the laser's pose."""
    laser = LaserModel(
        n_beams=int(cfg.laser_beams),
        fov_rad=math.radians(cfg.laser_fov_deg),
        range_max_m=float(cfg.laser_range_m),
        noise_m=float(cfg.laser_noise_m),
        dropout_prob=float(cfg.laser_dropout_prob),
        mixed_pixel_prob=float(cfg.laser_mixed_pixel_prob),
    )
    offset = np.asarray(cfg.laser_offset_m, float)
    n_circles = world.scene.n_circles
    period = 1.0 / cfg.laser_rate_hz
    events: list[_Event] = []
    for k in clock.steps(cfg.laser_rate_hz):
        R = traj.R_enu_flu[k]
        origin = traj.position_m[k] + R @ offset
        ideal, label = laser.ideal(world, origin, R, float(traj.t_s[k]))
        ranges = laser.measure(ideal, label, n_circles, rng_laser)
        s = clock.stamp(traj.t_s[k])
        events.append((s, 6, "/scan", "sensor_msgs/msg/LaserScan", m(
            "sensor_msgs/msg/LaserScan",
            header=(s, "laser"),
            angle_min=laser.angle_min_rad,
            angle_max=laser.angle_min_rad + laser.angle_increment_rad * (laser.n_beams - 1),
            angle_increment=laser.angle_increment_rad,
            time_increment=0.0,
            scan_time=period,
            range_min=laser.range_min_m,
            range_max=laser.range_max_m,
            ranges=ranges,
        )))
    return events


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _q(q: np.ndarray) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _pose(p: np.ndarray, yaw: float) -> dict[str, Any]:
    return {"position": _xyz(p), "orientation": {"z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _quats(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return np.where(q[:, 3:4] < 0.0, -q, q)

