"""The Kalman filter of eqs. (11)–(12) on known motions."""

from __future__ import annotations

import numpy as np

from mapreview.frontend.kalman import GRAVITY_ENU, NED_FROM_ENU, VelocityKF


def _const_accel_run(kf, *, accel_w, bias_b=(0.0, 0.0, 0.0), imu_hz=50, scan_hz=10, duration=20.0, seed=0, yaw_rate=0.0):
    rng = np.random.default_rng(seed)
    dt = 1.0 / imu_hz
    p, v = np.zeros(3), np.zeros(3)
    p[2] = 1.5
    every = imu_hz // scan_hz
    for i in range(int(duration * imu_hz)):
        yaw = yaw_rate * i * dt
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        f_b = R.T @ (accel_w - GRAVITY_ENU) + np.asarray(bias_b) + rng.normal(0, 0.02, 3)
        kf.predict(dt, f_b, R)
        p = p + v * dt + 0.5 * accel_w * dt * dt
        v = v + accel_w * dt
        if (i + 1) % every == 0:
            kf.update_eq12(p[2] + rng.normal(0, 0.02), v[:2] + rng.normal(0, 0.02, 2), 0.02**2 * np.eye(2), 0.02)
    return p, v


def test_constant_acceleration_converges_to_the_truth():
    accel = np.array([0.3, -0.2, 0.05])
    kf = VelocityKF(accel_sigma_mps2=0.05, p0=np.array([0, 0, 1.5]), v0=np.array([1.0, -1.0, 0.5]))
    p, v = _const_accel_run(kf, accel_w=accel)
    assert np.all(np.abs(kf.velocity - v) < 0.03)
    assert abs(kf.position[2] - p[2]) < 0.05
    # the horizontal position is the integral of the fused velocity: small error over 20 s
    assert np.all(np.abs(kf.position[:2] - p[:2]) < 0.5)
    assert np.all(np.linalg.eigvalsh(kf.P) > 0)


def test_accelerometer_bias_is_estimated_while_turning():
    bias = np.array([0.15, -0.1, 0.08])
    kf = VelocityKF(accel_sigma_mps2=0.05, bias_walk_mps2=1e-4, p0=np.array([0, 0, 1.5]))
    _, v = _const_accel_run(kf, accel_w=np.array([0.1, 0.0, 0.0]), bias_b=bias, duration=60.0, yaw_rate=0.2)
    assert np.all(np.abs(kf.bias - bias) < 0.03), kf.bias
    assert np.all(np.abs(kf.velocity - v) < 0.03)


def test_constant_velocity_model_without_imu():
    kf = VelocityKF(accel_sigma_mps2=0.5, p0=np.zeros(3))
    v_true = np.array([0.8, -0.4])
    rng = np.random.default_rng(1)
    for _ in range(100):
        kf.predict(0.1)
        kf.update_eq12(None, v_true + rng.normal(0, 0.05, 2), 0.05**2 * np.eye(2), 0.05)
    assert np.all(np.abs(kf.velocity[:2] - v_true) < 0.05)
    assert np.all(np.abs(kf.position[:2] - 10.0 * v_true) < 0.3)


def test_predict_many_equals_sample_by_sample():
    rng = np.random.default_rng(2)
    a = VelocityKF(accel_sigma_mps2=0.2, v0=np.array([0.5, 0.1, 0.0]))
    b = VelocityKF(accel_sigma_mps2=0.2, v0=np.array([0.5, 0.1, 0.0]))
    dts = rng.uniform(0.01, 0.03, 7)
    f = rng.normal(0, 0.5, (7, 3)) + [0, 0, 9.80665]
    R = np.tile(np.eye(3), (7, 1, 1))
    states = a.predict_many(dts, f, R)
    for i in range(7):
        b.predict(dts[i], f[i], R[i])
        assert np.allclose(states[i], b.x[:6])
    assert np.allclose(a.P, b.P)


def test_ned_conversion_is_an_involution():
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(NED_FROM_ENU @ v, [2.0, 1.0, -3.0])
    assert np.allclose(NED_FROM_ENU @ NED_FROM_ENU, np.eye(3))


def test_predict_span_equals_predict_many_with_bias():
    # the closed-form step over a span (sums prepared upfront) gives the same mean and
    # covariance as integrating the intervals one after another
    rng = np.random.default_rng(5)
    kw = dict(accel_sigma_mps2=0.2, bias_walk_mps2=0.01, v0=np.array([0.5, 0.1, 0.0]))
    a, b = VelocityKF(**kw), VelocityKF(**kw)
    a.x[6:9] = b.x[6:9] = [0.05, -0.03, 0.02]
    dts = rng.uniform(0.01, 0.03, 6)
    f = rng.normal(0, 0.5, (6, 3)) + [0, 0, 9.80665]
    yaw = rng.uniform(-0.2, 0.2, 6)
    R = np.zeros((6, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1
    a.predict_many(dts, f, R)
    T = dts.sum()
    e = np.cumsum(dts)
    w = dts * (T - e + 0.5 * dts)
    Rf = np.einsum("nij,nj->ni", R, f)
    b.predict_span(T, dts @ Rf, np.einsum("n,nij->ij", dts, R), w @ Rf, np.einsum("n,nij->ij", w, R), R.mean(0))
    assert np.allclose(a.x, b.x, atol=1e-12)
    assert np.allclose(a.P, b.P, atol=1e-12)
