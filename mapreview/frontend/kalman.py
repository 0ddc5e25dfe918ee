"""The front-end's Kalman filter (paper eqs. 11–12): position and velocity from IMU specific
force (time update at the IMU rate) and scan-matching velocity plus height (measurement update
at the laser / height rate).

Frames — the one place where the paper's NED equations become the project's ENU/FLU:

* The paper writes eq. (11) in local NED with the body FRD: ``v̇_n = R_n/b (a_b + w_a)``, where
  ``a_b`` is the gravity-compensated acceleration, and eq. (12) measures ``y = (P_down, v_north,
  v_east)``.
* Here the state is ``x = (p_E, p_N, p_U, v_E, v_N, v_U)`` in ENU (REP-103) and the IMU gives
  specific force ``f_b`` in FLU, so (11) reads ``v̇ = R_wb (f_b - b_a) + g`` with
  ``g = (0, 0, -9.80665)``: gravity is removed by adding it back, since an accelerometer at rest
  reads ``+9.81`` on z. ``b_a`` is an optional accelerometer bias state (body frame, random walk).
* Eq. (12) measures the height ``p_U`` (= ``-P_down``) and the horizontal velocity
  ``(v_E, v_N)`` (the paper's ``(v_north, v_east)`` with the axes swapped).
  :data:`NED_FROM_ENU` converts vectors if NED output is ever needed.

Discretisation is zero-order hold on the input, as the paper says. With no IMU the same filter
runs as a constant-velocity model whose process noise is a white acceleration.
"""

from __future__ import annotations

import numpy as np

from mapreview.frontend import kernels

GRAVITY_ENU = np.array([0.0, 0.0, -9.80665])
# x_ned = NED_FROM_ENU @ x_enu for any vector (it is its own inverse)
NED_FROM_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_I3 = np.arange(3)
# state entries measured by eq. (12) and the pseudo-measurement of v_U
_ZVXY, _VXY, _Z, _VZ = np.array([2, 3, 4]), np.array([3, 4]), np.array([2]), np.array([5])
_NO_R = np.zeros((3, 3))


class VelocityKF:
    """Linear KF on ``(p, v)`` ENU (6 states), plus an accelerometer bias (3) when
    ``bias_walk_mps2 > 0``.

    ``accel_sigma_mps2``: white noise of the acceleration input (the IMU's specific force, or
    the unknown acceleration of the constant-velocity model); ``bias_walk_mps2``: bias random
    walk in m/s² per sqrt(s).
    """

    def __init__(
        self,
        *,
        accel_sigma_mps2: float,
        bias_walk_mps2: float = 0.0,
        p0: np.ndarray | None = None,
        v0: np.ndarray | None = None,
        p_sigma_m: float = 0.01,
        v_sigma_mps: float = 1.0,
        bias_sigma_mps2: float = 0.2,
    ) -> None:
        self.with_bias = bias_walk_mps2 > 0
        n = 9 if self.with_bias else 6
        self.x = np.zeros(n)
        if p0 is not None:
            self.x[:3] = p0
        if v0 is not None:
            self.x[3:6] = v0
        sig = [p_sigma_m] * 3 + [v_sigma_mps] * 3 + ([bias_sigma_mps2] * 3 if self.with_bias else [])
        self.P = np.diag(np.square(sig))
        self.last_accel_w = np.zeros((0, 3))
        self.accel_var = accel_sigma_mps2**2
        self.bias_var = bias_walk_mps2**2
        self._eye = np.eye(n)
        # F = I + dt E_pv (+ bias blocks); Q = dt³/3 Q3 + dt²/2 Q2 + dt Q1
        self._E_pv = np.zeros((n, n))
        self._E_pv[_I3, _I3 + 3] = 1.0
        Q3, Q2, Q1 = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
        q = self.accel_var
        Q3[_I3, _I3] = q
        Q2[_I3, _I3 + 3] = Q2[_I3 + 3, _I3] = q
        Q1[_I3 + 3, _I3 + 3] = q
        if self.with_bias:
            Q1[_I3 + 6, _I3 + 6] = self.bias_var
        self._Q = (Q3, Q2, Q1)

    @property
    def position(self) -> np.ndarray:
        return self.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        return self.x[3:6]

    @property
    def bias(self) -> np.ndarray:
        return self.x[6:9] if self.with_bias else np.zeros(3)

    def predict(
        self, dt_s: float, specific_force_b: np.ndarray | None = None, R_wb: np.ndarray | None = None
    ) -> None:
        """Time update over ``dt_s`` with the specific force ``(3,)`` (FLU body frame) held
        constant (ZOH) and ``R_wb`` ``(3, 3)`` the attitude; without them, constant velocity."""
        if dt_s <= 0:
            return
        dt = dt_s
        x = self.x
        if specific_force_b is not None and R_wb is not None:
            f = specific_force_b - x[6:9] if self.with_bias else specific_force_b
            a = R_wb @ f + GRAVITY_ENU
        else:
            a = np.zeros(3)
        x[:3] += x[3:6] * dt + 0.5 * dt * dt * a
        x[3:6] += a * dt
        self._propagate_cov(dt, R_wb)

    def predict_many(
        self, dt_s: np.ndarray, specific_force_b: np.ndarray, R_wb: np.ndarray
    ) -> np.ndarray:
        """Time updates over consecutive IMU intervals at once: ``dt_s`` ``(m,)``, the specific
        force ``(m, 3)`` of each interval (ZOH) and attitudes ``(m, 3, 3)``. Returns the states
        ``(m, 6)`` (p, v) at the end of each interval.

        The mean propagates exactly, sample by sample (cumulative sums). The covariance takes
        one step over the whole span: exact without the bias state (white acceleration noise
        adds up over sub-intervals) and with the span's mean attitude for the bias coupling.
        """
        dt = np.asarray(dt_s, float)
        keep = dt > 0
        if not keep.any():
            return np.tile(self.x[:6], (len(dt), 1))
        f = np.asarray(specific_force_b, float)
        if self.with_bias:
            f = f - self.x[6:9]
        a = np.matmul(R_wb, f[:, :, None])[:, :, 0] + GRAVITY_ENU
        a[~keep] = 0.0
        self.last_accel_w = a  # world acceleration of each interval, for the caller
        dt = np.where(keep, dt, 0.0)
        v = self.x[3:6] + np.cumsum(a * dt[:, None], axis=0)
        v_before = np.vstack([self.x[3:6], v[:-1]])
        p = self.x[:3] + np.cumsum(v_before * dt[:, None] + 0.5 * a * (dt * dt)[:, None], axis=0)
        total = float(dt.sum())
        R_mean = np.mean(R_wb[keep], axis=0)
        self._propagate_cov(total, R_mean)
        self.x[:3], self.x[3:6] = p[-1], v[-1]
        return np.hstack([p, v])

    def predict_span(
        self,
        total_s: float,
        sum_dt_a: np.ndarray,
        sum_dt_R: np.ndarray,
        sum_w_a: np.ndarray,
        sum_w_R: np.ndarray,
        R_mean: np.ndarray,
    ) -> None:
        """Time update over a span of consecutive ZOH intervals ``i`` (durations ``dt_i``,
        total ``total_s``), given sums prepared for the whole span in world ENU:
        ``sum_dt_a = Σ dt_i R_i f_i`` ``(3,)`` and ``sum_dt_R = Σ dt_i R_i`` ``(3, 3)`` (f_i the
        specific force, R_i the attitude), ``sum_w_a = Σ w_i R_i f_i`` and ``sum_w_R = Σ w_i R_i``
        with ``w_i = dt_i (total_s - e_i + dt_i / 2)`` (``e_i`` the time at the end of interval
        i since the span's start); ``R_mean`` ``(3, 3)`` the mean attitude for the bias coupling.

        The same mean as :meth:`predict_many` (the process is linear in the input, so the
        double integral over the span is a weighted sum), without per-sample arrays; the
        covariance takes the same single step over the span."""
        if total_s <= 0:
            return
        x = self.x
        if self.with_bias:
            b = x[6:9]
            dv = sum_dt_a - sum_dt_R @ b
            dp = sum_w_a - sum_w_R @ b
        else:
            dv, dp = sum_dt_a, sum_w_a
        T = total_s
        x[:3] += x[3:6] * T + dp + (0.5 * T * T) * GRAVITY_ENU
        x[3:6] += dv + T * GRAVITY_ENU
        self._propagate_cov(T, R_mean)

    def _propagate_cov(self, dt: float, R_wb: np.ndarray | None) -> None:
        # F = [[I, dt I, -dt²/2 R], [0, I, -dt R], [0, 0, I]]; Q from a white acceleration
        # (variance rate q): [[dt³/3, dt²/2], [dt²/2, dt]] q per axis, plus the bias walk.
        # Compiled (kernels.kf_propagate): NumPy's cost per call on 9x9 matrices dominated.
        Q3, Q2, Q1 = self._Q
        use_R = self.with_bias and R_wb is not None
        R = np.ascontiguousarray(R_wb, dtype=float) if use_R else _NO_R
        self.P = kernels.kf_propagate(self.P, float(dt), R, use_R, self._E_pv, self._eye, Q3, Q2, Q1)

    def update_eq12(self, z_m: float | None, v_xy: np.ndarray | None, cov_v: np.ndarray | None, sigma_z_m: float) -> float:
        """Eq. (12): measure the height ``p_U`` and/or the horizontal velocity ``(v_E, v_N)``
        in one update; either may be None. Returns the innovation's squared Mahalanobis norm."""
        if z_m is not None and v_xy is not None:
            R = np.zeros((3, 3))
            R[0, 0] = sigma_z_m**2
            R[1:, 1:] = cov_v
            return self._update_rows(_ZVXY, np.array([z_m, v_xy[0], v_xy[1]]), R)
        if v_xy is not None:
            return self._update_rows(_VXY, np.asarray(v_xy, float), np.asarray(cov_v, float))
        if z_m is not None:
            return self._update_rows(_Z, np.array([z_m]), np.array([[sigma_z_m**2]]))
        return 0.0

    def update(self, H: np.ndarray, y: np.ndarray, R: np.ndarray) -> float:
        """Measurement update ``y = H x + v``, ``v ~ N(0, R)``; returns the squared Mahalanobis
        distance of the innovation (for gating by the caller)."""
        innov = y - H @ self.x
        PHt = self.P @ H.T
        S_inv = np.linalg.inv(H @ PHt + R)
        K = PHt @ S_inv
        self.x = self.x + K @ innov
        IKH = self._eye - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric PSD
        return float(innov @ S_inv @ innov)

    def _update_rows(self, rows: np.ndarray, y: np.ndarray, R: np.ndarray) -> float:
        """:meth:`update` for an ``H`` that selects the state entries ``rows`` (each row of H a
        unit vector): the same maths with the products by H done as indexing, compiled
        (:func:`mapreview.frontend.kernels.kf_update_rows`); :meth:`update` when the
        innovation covariance is singular."""
        ok, x, P, d2 = kernels.kf_update_rows(self.x, self.P, rows, np.asarray(y, dtype=float), np.asarray(R, dtype=float))
        if not ok:
            return self.update(self._eye[rows], np.asarray(y, float), np.asarray(R, float))
        self.x, self.P = x, P
        return float(d2)

    def update_velocity_xy(self, v_xy: np.ndarray, cov: np.ndarray) -> float:
        """Eq. (12), horizontal part: the scan-matching velocity ``(v_E, v_N)`` m/s."""
        H = np.zeros((2, len(self.x)))
        H[0, 3] = H[1, 4] = 1.0
        return self.update(H, np.asarray(v_xy, float), np.asarray(cov, float))

    def update_height(self, z_m: float, sigma_m: float) -> float:
        """Eq. (12), vertical part: the height ``p_U`` m."""
        H = np.zeros((1, len(self.x)))
        H[0, 2] = 1.0
        return self.update(H, np.array([z_m]), np.array([[sigma_m**2]]))

    def update_velocity_z(self, vz_mps: float, sigma_mps: float) -> float:
        """A pseudo-measurement of vertical velocity (keeps z bounded without a height sensor)."""
        return self._update_rows(_VZ, np.array([vz_mps]), np.array([[sigma_mps**2]]))
