"""The identified inner loop (paper §III-A): realisations match the transfer functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from mapreview.sim import frames
from mapreview.sim.vehicle import (
    GRAVITY_MPS2,
    H1,
    H2,
    H3,
    InnerLoop,
    StateSpace,
    attitude_for_acceleration,
    dc_gain,
    thrust_acceleration_ned,
)

DT = 0.005


def _step(ss: StateSpace, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(seconds / ss.dt_s)) + 1
    x = np.zeros(ss.A.shape[0])
    y = np.empty(n)
    for k in range(n):
        y[k] = (ss.C @ x)[0]
        x = ss.Ad @ x + ss.Bd[:, 0]
    return np.arange(n) * ss.dt_s, y


@pytest.mark.parametrize("tf", [H1, H3], ids=["H1 roll/pitch", "H3 heave"])
def test_step_response_settles_at_dc_gain_and_matches_continuous(tf):
    ss = StateSpace.from_tf(tf, DT)
    t, y = _step(ss, 12.0)
    assert y[-1] == pytest.approx(dc_gain(tf), rel=1e-6)
    # ZOH discretisation is exact for a step: the samples equal the continuous response.
    _, y_c = signal.step(signal.lti(*tf), T=t)
    np.testing.assert_allclose(y, y_c, atol=1e-6 * abs(dc_gain(tf)))


def test_poles_are_the_roots_of_the_denominators():
    for tf in (H1, H2, H3):
        ss = StateSpace.from_tf(tf, DT)
        np.testing.assert_allclose(np.sort_complex(ss.poles), np.sort_complex(np.roots(tf[1])), atol=1e-9)
        # and the discrete poles are exp(p dt)
        np.testing.assert_allclose(
            np.sort_complex(np.linalg.eigvals(ss.Ad)), np.sort_complex(np.exp(np.roots(tf[1]) * DT)), atol=1e-9
        )


def test_heave_sign_and_time_constant():
    # Positive collective gives negative w (NED down), i.e. a climb; tau = 1/2.32 s.
    ss = StateSpace.from_tf(H3, DT)
    t, y = _step(ss, 3.0)
    k = int(round(1.0 / 2.32 / DT))
    assert y[-1] < 0
    assert y[k] == pytest.approx(dc_gain(H3) * (1 - math.exp(-DT * k * 2.32)), rel=1e-6)


def test_yaw_channel_integrates_at_its_gain():
    ss = StateSpace.from_tf(H2, DT)
    t, y = _step(ss, 2.0)
    slope = np.polyfit(t[10:], y[10:], 1)[0]
    assert slope == pytest.approx(3.372, rel=1e-9)
    assert math.isinf(dc_gain(H2))


def test_inner_loop_stacks_channels_and_hover_is_unaccelerated():
    inner = InnerLoop(DT)
    assert inner.A.shape == (10, 10)
    u = np.array([0.1, -0.05, 0.0, 0.0])
    for _ in range(int(15 / DT)):
        inner.step(u)
    y, _ = inner.outputs(u)
    np.testing.assert_allclose(y[:2], u[:2] * dc_gain(H1), rtol=1e-6)
    # Level, no heave acceleration: thrust exactly cancels gravity.
    np.testing.assert_allclose(thrust_acceleration_ned(0.0, 0.0, 0.3, 0.0), 0.0, atol=1e-12)


def test_attitude_inverse_reproduces_the_requested_acceleration():
    for psi in (0.0, 0.7, -2.5):
        phi, theta = attitude_for_acceleration(0.8, -0.5, psi, math.radians(30))
        a = thrust_acceleration_ned(phi, theta, psi, 0.0)
        np.testing.assert_allclose(a, [0.8, -0.5, 0.0], atol=1e-12)
    # Pitch nose-up (theta > 0) accelerates backwards (north at psi = 0 is -x).
    assert thrust_acceleration_ned(0.0, 0.1, 0.0, 0.0)[0] == pytest.approx(-GRAVITY_MPS2 * math.tan(0.1))


def test_ned_to_enu_conversion():
    # Heading east in NED (psi = pi/2) is yaw 0 in ENU; level body z is world up.
    R = frames.rotation_enu_flu(np.array([0.0]), np.array([0.0]), np.array([math.pi / 2]))[0]
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frames.world_ned_to_enu(np.array([1.0, 2.0, 3.0])), [2.0, 1.0, -3.0])
    # Nose-up pitch in NED stays nose-up in ENU: body x gains a +z component.
    R = frames.rotation_enu_flu(np.array([0.0]), np.array([0.2]), np.array([0.0]))[0]
    assert R[2, 0] == pytest.approx(math.sin(0.2))
