"""The batched time update of the front-end: the IMU samples between scans prepared for the
whole log (ImuSpans) give the same filter as integrating each interval sample by sample."""

from __future__ import annotations

import numpy as np

from mapreview.frontend.kalman import VelocityKF
from mapreview.frontend.odometry import ImuTrack, _rz, _states_from_spans, imu_spans


def _track(rng) -> ImuTrack:
    # 50 Hz with jitter, a stamp equal to a scan stamp, and a 0.5 s dropout
    t = np.cumsum(rng.uniform(0.015, 0.025, 120)) * 1e9
    t = t[(t < 1.0e9) | (t > 1.5e9)].astype(np.int64)
    t[10] = 300_000_000
    t = np.unique(t)
    m = len(t)
    tilt = _rz(rng.normal(0, 0.05, m)) @ np.array([[1, 0, 0], [0, np.cos(0.05), -np.sin(0.05)], [0, np.sin(0.05), np.cos(0.05)]])
    f = rng.normal(0, 0.5, (m, 3)) + [0, 0, 9.80665]
    return ImuTrack(t, f, tilt, np.cumsum(rng.normal(0, 0.01, m)), True)


def test_spans_equal_sample_by_sample_integration():
    rng = np.random.default_rng(3)
    imu = _track(rng)
    stamps = np.arange(1, 24, dtype=np.int64) * 100_000_000  # 10 Hz, t = 0.1 .. 2.3 s
    sp = imu_spans(imu, stamps)
    kw = dict(accel_sigma_mps2=0.2, bias_walk_mps2=0.01, v0=np.array([0.5, 0.1, 0.0]))
    a, b = VelocityKF(**kw), VelocityKF(**kw)
    a.x[6:9] = b.x[6:9] = [0.05, -0.03, 0.02]
    R_imu = _rz(imu.heading_rad) @ imu.R_level_body
    n = len(stamps)
    delta = rng.uniform(-0.5, 0.5, n - 1)
    x_start, x_post, rows = np.zeros((n - 1, 9)), np.zeros((n - 1, 6)), []
    for k in range(1, n):
        # the reference: each ZOH interval of (t_{k-1}, t_k] integrated one after another
        j0, j1 = np.searchsorted(imu.stamp_ns, stamps[[k - 1, k]], side="right")
        here = j1 > j0 or (j0 > 0 and stamps[k] - imu.stamp_ns[j0 - 1] < 200_000_000)
        assert here == sp.here[k - 1]
        x_start[k - 1] = b.x
        if not here:
            a.predict((stamps[k] - stamps[k - 1]) * 1e-9)
            b.predict((stamps[k] - stamps[k - 1]) * 1e-9)
            rows.append(a.x[None, :6].copy())
        else:
            idx = np.clip(np.arange(j0 - 1, j1), 0, len(imu.stamp_ns) - 1)
            edges = np.concatenate([[stamps[k - 1]], imu.stamp_ns[j0:j1], [stamps[k]]])
            Rz = _rz(delta[k - 1])
            rows.append(a.predict_many(np.diff(edges) * 1e-9, imu.specific_force_b[idx], Rz @ R_imu[idx]))
            m = Rz @ np.concatenate(
                [sp.sum_dt_a[k - 1, :, None], sp.sum_dt_R[k - 1], sp.sum_w_a[k - 1, :, None], sp.sum_w_R[k - 1], sp.R_mean[k - 1]],
                axis=1,
            )
            b.predict_span(sp.total_s[k - 1], m[:, 0], m[:, 1:4], m[:, 4], m[:, 5:8], m[:, 8:11])
            assert np.allclose(a.x, b.x, atol=1e-12) and np.allclose(a.P, b.P, atol=1e-12)
        # a measurement between the intervals, as the front-end makes
        for kf in (a, b):
            kf.update_eq12(0.1 * k, np.array([0.5, 0.1]), 0.01 * np.eye(2), 0.05)
        rows[-1][-1] = a.x[:6]
        x_post[k - 1] = b.x[:6]
    assert not sp.here.all()  # the dropout is bridged by the constant-velocity model
    ref = np.vstack(rows)
    assert ref.shape[0] == len(sp.t_end_ns)
    assert np.allclose(_states_from_spans(sp, delta, x_start, x_post), ref, atol=1e-10)
