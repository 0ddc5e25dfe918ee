"""The front-end's synthetic flight (:mod:`synthetic.frontend`) itself: its IMU is consistent
with the truth."""

from __future__ import annotations

import numpy as np
from synthetic.frontend import G, laser_imu_flight, trajectory

from mapreview import geometry as geo


def test_synthetic_imu_integrates_to_the_truth():
    fl = laser_imu_flight(duration_s=10.0, accel_noise_mps2=0.0, accel_bias_mps2=(0, 0, 0))
    t = (fl.imu.stamp_ns - fl.imu.stamp_ns[0]) * 1e-9
    _, vel, _, yaw, _ = trajectory(t)
    a_w = np.einsum("nij,nj->ni", geo.rot2(yaw), fl.imu.specific_force_mps2[:, :2])
    v = vel[0] + np.vstack([[0, 0], np.cumsum(a_w[:-1] * np.diff(t)[:, None], axis=0)])
    assert np.max(np.linalg.norm(v - vel, axis=1)) < 0.05
    assert np.allclose(fl.imu.specific_force_mps2[:, 2], G)
