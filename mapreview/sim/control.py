"""The outer-loop robust perfect tracking (RPT) controllers of the paper (§III-B, eqs. 1–10).

Two augmented systems, each with the integral of the tracking error as a state:

* x/y (one per horizontal axis), eq. (1): ``x̃ = [∫e, r_p, r_v, r_a, p, v]``, ``ṗ = v``,
  ``v̇ = u``; the control ``u = F_xy(ε) x̃`` (eqs. 2–3) is a desired acceleration, m/s².
* height and yaw, eq. (6): ``x̃ = [∫e, r_p, r_v, p]``, ``ṗ = u``; the control
  ``u = F_hy(ε) x̃`` (eqs. 7–8) is a desired velocity (m/s, NED down for height) or yaw rate
  (rad/s).

``e = p − r_p``. The gains are implemented exactly as printed in the paper. For ``ε = 1`` the
error dynamics of the x/y loop have the characteristic polynomial ``p(s)`` of eq. (4),
``(s + k_i)(s² + 2ζω_n s + ω_n²)``, and the height/yaw loop ``s² + 2ζω_n s + ω_n²``. (For
``ε ≠ 1`` the x/y roots scale by ``1/ε``; the height/yaw gains as printed give
``s² + (2ζω_n/ε²) s + ω_n²/ε``.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np


class HYParams(TypedDict):
    """The parameters of a height or yaw loop (:class:`RptHY`)."""

    omega_n: float
    zeta: float
    eps: float


class XYParams(HYParams):
    """The parameters of an x/y loop (:class:`RptXY`): those of a height loop and ``k_i``."""

    k_i: float


# The paper's parameters, eqs. (5), (9) and (10).
XY_PARAMS: XYParams = {"omega_n": 0.4, "zeta": 1.2, "eps": 1.0, "k_i": 0.8}
HEIGHT_PARAMS: HYParams = {"omega_n": 0.5, "zeta": 1.1, "eps": 1.0}
YAW_PARAMS: HYParams = {"omega_n": 1.0, "zeta": 1.0, "eps": 1.0}


def augmented_xy() -> tuple[np.ndarray, np.ndarray]:
    """``(A (6, 6), B (6, 1))`` of Σ_AUG^xy, eq. (1)."""
    A = np.zeros((6, 6))
    A[0, 1], A[0, 4] = -1.0, 1.0  # d∫e/dt = p − r_p
    A[1, 2] = 1.0  # ṙ_p = r_v
    A[2, 3] = 1.0  # ṙ_v = r_a
    A[4, 5] = 1.0  # ṗ = v
    B = np.zeros((6, 1))
    B[5, 0] = 1.0  # v̇ = u
    return A, B


def augmented_hy() -> tuple[np.ndarray, np.ndarray]:
    """``(A (4, 4), B (4, 1))`` of Σ_AUG^hy, eq. (6)."""
    A = np.zeros((4, 4))
    A[0, 1], A[0, 3] = -1.0, 1.0
    A[1, 2] = 1.0
    B = np.zeros((4, 1))
    B[3, 0] = 1.0  # ṗ = u
    return A, B


def gain_xy(omega_n: float, zeta: float, eps: float, k_i: float) -> np.ndarray:
    """``F_xy(ε)`` ``(1, 6)``, eq. (3) (printed there as two rows of three)."""
    a1 = omega_n**2 + 2.0 * zeta * omega_n * k_i
    a2 = 2.0 * zeta * omega_n + k_i
    return np.array([[-k_i * omega_n**2 / eps**3, a1 / eps**2, a2 / eps, 1.0, -a1 / eps**2, -a2 / eps]])


def gain_hy(omega_n: float, zeta: float, eps: float) -> np.ndarray:
    """``F_hy(ε)`` ``(1, 4)``, eq. (8), as printed."""
    return np.array([[-(omega_n**2) / eps, 2.0 * zeta * omega_n / eps**2, 1.0, -2.0 * zeta * omega_n / eps**2]])


def desired_polynomial_xy(omega_n: float, zeta: float, k_i: float, eps: float = 1.0) -> np.ndarray:
    """Coefficients of ``p(s)`` of eq. (4) with roots scaled by ``1/ε``, highest power first."""
    p = np.polymul([1.0, k_i], [1.0, 2.0 * zeta * omega_n, omega_n**2])
    return p / eps ** np.arange(4)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class RptXY:
    """One horizontal axis: ``update(dt, r_p, r_v, r_a, p, v) -> u`` (m/s²)."""

    omega_n: float = XY_PARAMS["omega_n"]
    zeta: float = XY_PARAMS["zeta"]
    eps: float = XY_PARAMS["eps"]
    k_i: float = XY_PARAMS["k_i"]
    int_e: float = 0.0
    F: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.F = gain_xy(self.omega_n, self.zeta, self.eps, self.k_i)[0]

    def update(self, dt: float, r_p: float, r_v: float, r_a: float, p: float, v: float) -> float:
        f = self.F
        u = f[0] * self.int_e + f[1] * r_p + f[2] * r_v + f[3] * r_a + f[4] * p + f[5] * v
        self.int_e += (p - r_p) * dt  # the augmented state ∫e, advanced after use (causal)
        return float(u)


@dataclass
class RptHY:
    """Height or yaw: ``update(dt, r_p, r_v, p) -> u`` (velocity or rate). With ``angular``
    the error is wrapped to (−π, π] so that the yaw loop turns the short way."""

    omega_n: float = HEIGHT_PARAMS["omega_n"]
    zeta: float = HEIGHT_PARAMS["zeta"]
    eps: float = HEIGHT_PARAMS["eps"]
    angular: bool = False
    int_e: float = 0.0
    F: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.F = gain_hy(self.omega_n, self.zeta, self.eps)[0]

    def update(self, dt: float, r_p: float, r_v: float, p: float) -> float:
        f = self.F
        if self.angular:
            # Use p relative to r_p so that only the wrapped error enters: F[1] = −F[3].
            e = _wrap(p - r_p)
            u = f[0] * self.int_e + f[3] * e + f[2] * r_v
        else:
            e = p - r_p
            u = f[0] * self.int_e + f[1] * r_p + f[2] * r_v + f[3] * p
        self.int_e += e * dt
        return float(u)
