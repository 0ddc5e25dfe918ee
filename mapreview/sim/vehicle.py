"""The quadrotor of the paper (§III-A): identified inner loop plus rigid-body outer loop, in NED.

Inner loop (the autopilot as a black box), transfer functions identified in the paper:

* roll/pitch ``H1 = 9688 / (s⁴ + 27.68 s³ + 485.9 s² + 5691 s + 15750)``: δlat → φ, δlon → θ;
* yaw ``H2 = 3.372 / s``: δped → ψ;
* heave ``H3 = −13.35 / (s + 2.32)``: δcol → w (NED, positive down: more collective climbs).

Each is realised with ``scipy.signal.tf2ss`` and discretised exactly (zero-order hold on the
inputs) with ``scipy.signal.cont2discrete`` at the physics step.

Outer loop: the thrust balances gravity plus the heave acceleration,
``T/m = (g − ẇ) / (cos φ cos θ)``, and points along −z of the body, so the world (NED)
acceleration is ``a = R_ned_frd (0, 0, −T/m) + (0, 0, g)`` minus linear drag ``c_d v`` on the
horizontal velocity plus a gust disturbance; the vertical velocity is the heave output w
(small-angle: body and world down coincide for the heave loop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapreview.lazy import lazy_module

if TYPE_CHECKING:
    from scipy import linalg, signal
else:
    linalg = lazy_module("scipy.linalg")
    signal = lazy_module("scipy.signal")

GRAVITY_MPS2 = 9.81

H1 = ([9688.0], [1.0, 27.68, 485.9, 5691.0, 15750.0])
H2 = ([3.372], [1.0, 0.0])
H3 = ([-13.35], [1.0, 2.32])


def dc_gain(tf: tuple[list[float], list[float]]) -> float:
    """Static gain ``num(0)/den(0)`` (``inf`` for an integrator)."""
    num, den = tf
    return math.inf if den[-1] == 0.0 else num[-1] / den[-1]


@dataclass(frozen=True)
class StateSpace:
    """A SISO transfer function as continuous ``(A, B, C, D)`` and its ZOH discretisation."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    dt_s: float

    @classmethod
    def from_tf(cls, tf: tuple[list[float], list[float]], dt_s: float) -> StateSpace:
        A, B, C, D = signal.tf2ss(*tf)
        Ad, Bd, _, _, _ = signal.cont2discrete((A, B, C, D), dt_s, method="zoh")
        return cls(A, B, C, D, Ad, Bd, dt_s)

    @property
    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)


class InnerLoop:
    """The four inner-loop channels stacked into one discrete system.

    Inputs ``u = (δlat, δlon, δped, δcol)``; outputs ``(φ, θ, ψ, w)`` (rad, rad, rad, m/s) and
    their time derivatives ``(φ̇, θ̇, ψ̇, ẇ)``.
    """

    def __init__(self, dt_s: float) -> None:
        self.channels = [StateSpace.from_tf(tf, dt_s) for tf in (H1, H1, H2, H3)]
        self.A = linalg.block_diag(*[c.A for c in self.channels])
        self.B = linalg.block_diag(*[c.B for c in self.channels])
        self.C = linalg.block_diag(*[c.C for c in self.channels])
        self.D = linalg.block_diag(*[c.D for c in self.channels])
        self.Ad = linalg.block_diag(*[c.Ad for c in self.channels])
        self.Bd = linalg.block_diag(*[c.Bd for c in self.channels])
        self.x = np.zeros(self.A.shape[0])

    def set_yaw(self, psi_rad: float) -> None:
        """Start with heading ``psi_rad`` (the yaw channel is a pure integrator)."""
        i = sum(c.A.shape[0] for c in self.channels[:2])
        c = self.channels[2]
        self.x[i : i + 1] = psi_rad / float(c.C[0, 0])

    def outputs(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = self.C @ self.x + self.D @ u
        ydot = self.C @ (self.A @ self.x + self.B @ u)
        return y, ydot

    def step(self, u: np.ndarray) -> None:
        self.x = self.Ad @ self.x + self.Bd @ u


# Inverse DC gains: the outer loop's attitude/rate/velocity requests become stick inputs.
H1_DC = dc_gain(H1)
H2_GAIN = H2[0][0]
H3_DC = dc_gain(H3)


def sticks_from_commands(phi_ref: float, theta_ref: float, yaw_rate_ref: float, w_ref: float) -> np.ndarray:
    """``(δlat, δlon, δped, δcol)`` that hold the requested attitude, yaw rate and heave rate in
    steady state (inverse of each channel's static gain; H2 is a rate gain)."""
    return np.array([phi_ref / H1_DC, theta_ref / H1_DC, yaw_rate_ref / H2_GAIN, w_ref / H3_DC])


def attitude_for_acceleration(a_n: float, a_e: float, psi: float, max_tilt_rad: float) -> tuple[float, float]:
    """Roll and pitch (rad) that produce the horizontal NED acceleration ``(a_n, a_e)`` at
    heading ``psi`` when thrust holds the height (exact inverse of the model above for ẇ = 0)."""
    c, s = math.cos(psi), math.sin(psi)
    a_fwd = c * a_n + s * a_e
    a_right = -s * a_n + c * a_e
    theta = math.atan2(-a_fwd, GRAVITY_MPS2)
    phi = math.atan2(a_right * math.cos(theta), GRAVITY_MPS2)
    return (
        float(np.clip(phi, -max_tilt_rad, max_tilt_rad)),
        float(np.clip(theta, -max_tilt_rad, max_tilt_rad)),
    )


def body_rates_frd(phi: float, theta: float, phi_dot: float, theta_dot: float, psi_dot: float) -> np.ndarray:
    """Body angular velocity ``(p, q, r)`` FRD (rad/s) from ZYX Euler rates."""
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return np.array([
        phi_dot - psi_dot * st,
        theta_dot * cp + psi_dot * ct * sp,
        -theta_dot * sp + psi_dot * ct * cp,
    ])


def thrust_acceleration_ned(phi: float, theta: float, psi: float, w_dot: float) -> np.ndarray:
    """World NED acceleration from thrust and gravity (no drag), m/s²."""
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sy, cy = math.sin(psi), math.cos(psi)
    t_m = (GRAVITY_MPS2 - w_dot) / (cp * ct)
    z_body = np.array([cy * st * cp + sy * sp, sy * st * cp - cy * sp, ct * cp])
    return -t_m * z_body + np.array([0.0, 0.0, GRAVITY_MPS2])
