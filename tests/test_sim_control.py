"""The RPT controllers of eqs. (1)-(10): closed-loop poles and the implemented laws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from mapreview.sim.control import (
    HEIGHT_PARAMS,
    XY_PARAMS,
    YAW_PARAMS,
    RptHY,
    RptXY,
    augmented_hy,
    augmented_xy,
    desired_polynomial_xy,
    gain_hy,
    gain_xy,
)


def _sorted(z):
    return np.sort_complex(np.asarray(z, complex))


@pytest.mark.parametrize("eps", [1.0, 0.5])
def test_xy_closed_loop_poles_are_roots_of_p(eps):
    A, B = augmented_xy()
    params = {**XY_PARAMS, "eps": eps}
    F = gain_xy(**params)
    poles = np.linalg.eigvals(A + B @ F)
    # Three poles of the (uncontrolled) reference generator at 0, the rest are p(s)'s roots.
    expected = np.r_[np.zeros(3), np.roots(desired_polynomial_xy(params["omega_n"], params["zeta"], params["k_i"], eps))]
    np.testing.assert_allclose(_sorted(poles), _sorted(expected), atol=1e-6)
    # With the paper's parameters: (s + 0.8)(s^2 + 0.96 s + 0.16).
    if eps == 1.0:
        roots = np.roots(np.polymul([1, 0.8], [1, 2 * 1.2 * 0.4, 0.16]))
        np.testing.assert_allclose(_sorted(poles[np.abs(poles) > 1e-6]), _sorted(roots), atol=1e-6)


@pytest.mark.parametrize("params", [HEIGHT_PARAMS, YAW_PARAMS], ids=["height", "yaw"])
def test_hy_closed_loop_poles(params):
    A, B = augmented_hy()
    F = gain_hy(**params)
    poles = np.linalg.eigvals(A + B @ F)
    wn, z = params["omega_n"], params["zeta"]
    expected = np.r_[np.zeros(2), np.roots([1.0, 2 * z * wn, wn**2])]
    np.testing.assert_allclose(_sorted(poles), _sorted(expected), atol=1e-6)


def test_rpt_xy_class_reproduces_the_closed_loop_solution():
    """Drive a double integrator with RptXY at a fine step; compare with expm of A + B F."""
    A, B = augmented_xy()
    F = gain_xy(**XY_PARAMS)
    x0 = np.array([0.0, 1.0, 0.3, 0.05, -0.5, 0.2])  # reference ahead, vehicle behind
    Acl = A + B @ F
    dt, T = 1e-3, 6.0
    ctl = RptXY(**XY_PARAMS)
    rp, rv, ra, p, v = x0[1:]
    for _ in range(int(T / dt)):
        u = ctl.update(dt, rp, rv, ra, p, v)
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
        rp, rv = rp + rv * dt + 0.5 * ra * dt * dt, rv + ra * dt
    x_T = expm(Acl * T) @ x0
    assert p == pytest.approx(x_T[4], abs=5e-3)
    assert ctl.int_e == pytest.approx(x_T[0], abs=5e-3)
    # The tracking error decays as the slowest root of p(s), ~exp(-0.215 t): far below the start.
    assert abs(p - rp) < 0.5 * abs(x0[4] - x0[1])


def test_yaw_controller_turns_the_short_way():
    ctl = RptHY(**YAW_PARAMS, angular=True)
    # Heading 179 deg, reference -179 deg: the error is -2 deg, so the rate command is positive.
    u = ctl.update(0.02, np.deg2rad(-179.0), 0.0, np.deg2rad(179.0))
    assert 0 < u < 0.1
