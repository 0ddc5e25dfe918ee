"""Closed-loop flight: RPT outer loop (50 Hz) driving the identified inner loop (physics step).

The loop runs in the paper's NED frames; :func:`fly` returns the trajectory converted once to
REP-103 (ENU world, FLU body) through :mod:`mapreview.sim.frames`.

Outer-loop commands become inner-loop inputs as follows: the x/y RPT laws give a desired NED
acceleration, to which the known linear drag is added back (model inversion), then the roll and
pitch that produce it (:func:`~mapreview.sim.vehicle.attitude_for_acceleration`) divided by the
static gain of H1; the yaw law gives a yaw rate divided by the gain of H2; the height law gives
a heave velocity w (NED, down) divided by the static gain of H3 (negative: more collective
climbs).

Controller feedback (``feedback``): the true state (``"truth"``); ``"model"``, a stochastic
model of an onboard estimate — position drifting as a random walk of a correlated velocity error,
white noise on position and velocity, a slowly drifting heading; or any callable
``(k, p_ned, v_ned, psi) -> (p, v, psi)`` giving what the controller sees at physics step ``k``
(the simulator passes the project's front-end errors this way, see
:func:`mapreview.sim.simulate.simulate`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mapreview.sim import frames
from mapreview.sim.control import HEIGHT_PARAMS, XY_PARAMS, YAW_PARAMS, RptHY, RptXY
from mapreview.sim.reference import Reference
from mapreview.sim.vehicle import (
    InnerLoop,
    attitude_for_acceleration,
    body_rates_frd,
    sticks_from_commands,
    thrust_acceleration_ned,
)
from mapreview.sim.world import Ground


@dataclass(frozen=True)
class Trajectory:
    """The flown trajectory at every physics step ``t_s`` ``(N,)`` s from take-off, REP-103.

    ``position_m``, ``velocity_mps``, ``acceleration_mps2`` ``(N, 3)`` world ENU;
    ``R_enu_flu`` ``(N, 3, 3)``; ``omega_flu_radps`` ``(N, 3)`` body rates; ``euler_ned``
    ``(N, 3)`` the paper's (φ, θ, ψ); ``sticks`` ``(N, 4)`` (δlat, δlon, δped, δcol);
    ``ref_position_m`` ``(N, 3)`` and ``ref_yaw_rad`` ``(N,)`` ENU references at the same times;
    ``estimate_position_m`` ``(N, 3)`` what the controller was fed (ENU).
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    R_enu_flu: np.ndarray
    omega_flu_radps: np.ndarray
    euler_ned: np.ndarray
    sticks: np.ndarray
    ref_position_m: np.ndarray
    ref_yaw_rad: np.ndarray
    estimate_position_m: np.ndarray

    @property
    def yaw_rad(self) -> np.ndarray:
        """ENU yaw of the body, wrapped to (−π, π]."""
        return np.arctan2(self.R_enu_flu[:, 1, 0], self.R_enu_flu[:, 0, 0])


class _EstimateModel:
    """Noise-and-drift model of an onboard estimate, NED, advanced at the controller rate."""

    def __init__(self, rng: np.random.Generator, dt: float) -> None:
        self.rng = rng
        self.dt = dt
        self.drift_pos = np.zeros(3)
        self.vel_err = np.zeros(3)
        self.yaw_err = 0.0
        self.tau = 8.0
        self.sigma_vel = np.array([0.04, 0.04, 0.01])  # m/s, correlated velocity error

    def __call__(self, p: np.ndarray, v: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray, float]:
        a = math.exp(-self.dt / self.tau)
        self.vel_err = a * self.vel_err + self.sigma_vel * math.sqrt(1 - a * a) * self.rng.normal(size=3)
        self.drift_pos += self.vel_err * self.dt
        self.yaw_err += self.rng.normal() * 0.0005 * math.sqrt(self.dt)
        p_est = p + self.drift_pos + self.rng.normal(0.0, 0.02, 3)
        v_est = v + self.vel_err + self.rng.normal(0.0, 0.03, 3)
        return p_est, v_est, psi + self.yaw_err


def fly(
    reference: Reference,
    ground: Ground,
    *,
    rng: np.random.Generator,
    physics_rate_hz: float = 200.0,
    control_rate_hz: float = 50.0,
    drag_per_s: float = 0.35,
    gust_mps2: float = 0.3,
    gust_time_s: float = 3.0,
    max_tilt_deg: float = 25.0,
    gear_height_m: float = 0.0,
    feedback: Feedback = "truth",
) -> Trajectory:
    """Fly ``reference`` from rest on the ground at its start (base_link ``gear_height_m``
    above the ground on its landing gear); return the trajectory (ENU)."""
    if not callable(feedback) and feedback not in ("truth", "model"):
        raise ValueError(f"feedback must be 'truth', 'model' or a callable, not {feedback!r}")
    dt = 1.0 / physics_rate_hz
    div = max(1, int(round(physics_rate_hz / control_rate_hz)))
    dtc = dt * div
    n = int(round(reference.duration_s * physics_rate_hz)) + 1
    t = np.arange(n) * dt
    ref = reference.at(t)
    outer = _OuterLoops(ref, dtc, drag_per_s, math.radians(max_tilt_deg))
    estimate = _estimator(feedback, rng, dtc)

    inner = InnerLoop(dt)
    inner.set_yaw(float(outer.r_psi[0]))
    p = outer.r_p[0].copy()
    p[2] = -float(ground.height(p[1], p[0])) - gear_height_m  # resting on the ground (NED z down)
    v_h = np.zeros(2)
    gust = np.zeros(2)
    g_decay = math.exp(-dt / gust_time_s)
    g_kick = gust_mps2 * math.sqrt(1.0 - g_decay * g_decay)
    u = np.zeros(4)
    rec = _Samples(n)
    p_fb = p.copy()
    for k in range(n):
        y, ydot = inner.outputs(u)
        phi, theta, psi, w = (float(v) for v in y)
        v = np.array([v_h[0], v_h[1], w])
        if k % div == 0:
            p_fb, v_fb, psi_fb = (p, v, psi) if estimate is None else estimate(k, p, v, psi)
            u = outer.sticks(k, p_fb, v_fb, psi_fb)
            y, ydot = inner.outputs(u)
        a = thrust_acceleration_ned(phi, theta, psi, float(ydot[3]))
        a[:2] += -drag_per_s * v_h + gust
        rec.store(k, p, v, a, (phi, theta, psi), body_rates_frd(phi, theta, float(ydot[0]), float(ydot[1]), float(ydot[2])), u, p_fb)
        # Advance: inner loop exactly (ZOH), translation by the trapezoid rule.
        inner.step(u)
        w_next = float(inner.C[3] @ inner.x)
        v_h_next = v_h + a[:2] * dt
        p = p + np.array([*(0.5 * (v_h + v_h_next) * dt), 0.5 * (w + w_next) * dt])
        v_h = v_h_next
        z_ground = -float(ground.height(p[1], p[0])) - gear_height_m
        if p[2] >= z_ground:  # standing on the ground: no sliding, no descent
            p[2] = z_ground
            p[:2] -= 0.5 * (v_h + v_h_next) * dt
            v_h = np.zeros(2)
        # Gusts build up with height above the ground (sheltered at take-off).
        shelter = min(1.0, max(0.0, (z_ground - p[2]) / 1.0))
        gust = g_decay * gust + g_kick * shelter * rng.normal(size=2)
    return rec.trajectory(t, ref)


# what the controller is fed: "truth", "model", or a callable (k, p, v, psi) -> (p, v, psi), NED
Estimate = Callable[[int, np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray, float]]
Feedback = str | Estimate


def _estimator(feedback: Feedback, rng: np.random.Generator, dtc: float) -> Estimate | None:
    """The state the controllers see: None for the true state, else an estimate."""
    if callable(feedback):
        return feedback
    if feedback == "model":
        model = _EstimateModel(rng, dtc)

        def estimate(k: int, p: np.ndarray, v: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray, float]:
            return model(p, v, psi)

        return estimate
    return None


class _OuterLoops:
    """The RPT outer loops (north, east, height, yaw) on the reference, converted once to NED."""

    def __init__(self, ref: dict[str, np.ndarray], dtc: float, drag_per_s: float, max_tilt_rad: float) -> None:
        self.r_p = frames.world_ned_to_enu(ref["pos"])
        self.r_v = frames.world_ned_to_enu(ref["vel"])
        self.r_a = frames.world_ned_to_enu(ref["acc"])
        self.r_psi = np.asarray(frames.yaw_ned_to_enu(ref["yaw"]))  # the same map takes ENU yaw to NED heading
        self.r_psi_rate = -ref["yaw_rate"]
        self.dtc, self.drag_per_s, self.max_tilt = dtc, drag_per_s, max_tilt_rad
        self.ctl_n, self.ctl_e = RptXY(**XY_PARAMS), RptXY(**XY_PARAMS)
        self.ctl_h = RptHY(**HEIGHT_PARAMS)
        self.ctl_yaw = RptHY(**YAW_PARAMS, angular=True)

    def sticks(self, k: int, p_fb: np.ndarray, v_fb: np.ndarray, psi_fb: float) -> np.ndarray:
        """The stick inputs at physics step ``k`` from the fed-back state."""
        dtc, drag = self.dtc, self.drag_per_s
        r_p, r_v, r_a = self.r_p, self.r_v, self.r_a
        a_n = self.ctl_n.update(dtc, r_p[k, 0], r_v[k, 0], r_a[k, 0], p_fb[0], v_fb[0]) + drag * v_fb[0]
        a_e = self.ctl_e.update(dtc, r_p[k, 1], r_v[k, 1], r_a[k, 1], p_fb[1], v_fb[1]) + drag * v_fb[1]
        w_cmd = self.ctl_h.update(dtc, r_p[k, 2], r_v[k, 2], p_fb[2])
        r_cmd = self.ctl_yaw.update(dtc, float(self.r_psi[k]), float(self.r_psi_rate[k]), psi_fb)
        phi_ref, theta_ref = attitude_for_acceleration(a_n, a_e, psi_fb, self.max_tilt)
        return sticks_from_commands(phi_ref, theta_ref, r_cmd, w_cmd)


class _Samples:
    """The flight's state at every physics step (NED), turned into a :class:`Trajectory`."""

    def __init__(self, n: int) -> None:
        self.pos, self.vel, self.acc = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        self.euler, self.rates = np.empty((n, 3)), np.empty((n, 3))
        self.sticks, self.est = np.empty((n, 4)), np.empty((n, 3))

    def store(
        self, k: int, p: np.ndarray, v: np.ndarray, a: np.ndarray, euler: tuple[float, float, float],
        rates: np.ndarray, u: np.ndarray, p_fb: np.ndarray,
    ) -> None:
        self.pos[k], self.vel[k], self.acc[k] = p, v, a
        self.euler[k] = euler
        self.rates[k] = rates
        self.sticks[k] = u
        self.est[k] = p_fb

    def trajectory(self, t: np.ndarray, ref: dict[str, np.ndarray]) -> Trajectory:
        euler = self.euler
        return Trajectory(
            t_s=t,
            position_m=frames.world_ned_to_enu(self.pos),
            velocity_mps=frames.world_ned_to_enu(self.vel),
            acceleration_mps2=frames.world_ned_to_enu(self.acc),
            R_enu_flu=frames.rotation_enu_flu(euler[:, 0], euler[:, 1], euler[:, 2]),
            omega_flu_radps=frames.body_frd_to_flu(self.rates),
            euler_ned=euler,
            sticks=self.sticks,
            ref_position_m=ref["pos"],
            ref_yaw_rad=ref["yaw"],
            estimate_position_m=frames.world_ned_to_enu(self.est),
        )
