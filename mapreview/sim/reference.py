"""Reference trajectories from waypoints: position, velocity and acceleration, ENU.

The path through the waypoints is a (periodic when closed) cubic spline; it is flown at a
cruise speed reached and left with smooth (quintic smoothstep) speed ramps, after a vertical
minimum-jerk take-off from the ground to the flight height and before a final hover. The
time-parametrised positions are splined again in time, which gives C² references: velocity and
acceleration are the spline's derivatives. Heading follows the path tangent ("tangent") or
stays at the initial one ("fixed").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapreview.lazy import lazy_module

if TYPE_CHECKING:
    from scipy import interpolate
else:
    interpolate = lazy_module("scipy.interpolate")


@dataclass(frozen=True)
class Reference:
    """A reference trajectory in the world (ENU). Sample with :meth:`at`.

    ``t_s`` ``(N,)`` seconds from the start of the flight; ``waypoints_xy`` the ``(W, 2)``
    points it was built from.
    """

    t_s: np.ndarray
    pos: interpolate.CubicSpline  # t -> (3,) m
    yaw: interpolate.CubicSpline  # t -> unwrapped yaw, rad
    waypoints_xy: np.ndarray
    duration_s: float
    path_length_m: float
    cruise_speed_mps: float

    def at(self, t_s: np.ndarray | float) -> dict[str, np.ndarray]:
        """``pos`` ``(…, 3)`` m, ``vel`` m/s, ``acc`` m/s², ``yaw`` rad, ``yaw_rate`` rad/s."""
        t = np.clip(t_s, self.t_s[0], self.t_s[-1])
        return {
            "pos": self.pos(t),
            "vel": self.pos(t, 1),
            "acc": self.pos(t, 2),
            "yaw": self.yaw(t),
            "yaw_rate": self.yaw(t, 1),
        }


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


def _smoothstep_integral(x: np.ndarray) -> np.ndarray:
    """∫₀ˣ smoothstep, for x in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x**4 * (2.5 - 3.0 * x + x**2)


def figure_eight(centre_xy: np.ndarray, half_size_xy: np.ndarray, n: int = 16) -> np.ndarray:
    """``(n, 2)`` waypoints of a Gerono figure-eight through ``centre_xy`` (its crossing point,
    visited at the start, halfway and at the end: the flight revisits it)."""
    u = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    x = half_size_xy[0] * np.sin(u)
    y = half_size_xy[1] * np.sin(u) * np.cos(u) * 2.0
    return np.column_stack([x, y]) + centre_xy


def build_reference(
    waypoints_xy: np.ndarray,
    *,
    closed: bool,
    duration_s: float,
    speed_mps: float,
    height_m: float,
    laps: int = 1,
    takeoff_s: float = 4.0,
    ramp_s: float = 4.0,
    hover_s: float = 3.0,
    yaw_mode: str = "tangent",
    rate_hz: float = 50.0,
    ground_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    start_height_m: float = 0.0,
) -> Reference:
    """Fly ``laps`` times along the waypoints (``(W, 2)`` m, ENU) at up to ``speed_mps``.

    The cruise speed is what fits the path into ``duration_s`` after take-off, ramps and hover,
    capped at ``speed_mps`` (then the flight ends early and hovers to ``duration_s``). With
    ``ground_fn(x, y) -> z`` the height reference follows the terrain at ``height_m`` above it;
    the take-off starts at ``start_height_m`` (where base_link rests on the landing gear).
    """
    wp = np.asarray(waypoints_xy, dtype=np.float64)
    if closed:
        pts = np.vstack([wp, wp[:1]])
    else:
        pts = wp
    chord = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    shape = interpolate.CubicSpline(chord, pts, bc_type="periodic" if closed else "not-a-knot")
    # Arc length of one lap, tabulated finely so that time -> path parameter is accurate.
    u = np.linspace(0.0, chord[-1], 4000)
    d = shape(u, 1)
    arc = np.r_[0.0, np.cumsum(0.5 * (np.hypot(*d[1:].T) + np.hypot(*d[:-1].T)) * np.diff(u))]
    lap_len = float(arc[-1])
    total_len = lap_len * laps

    move_s = max(duration_s - takeoff_s - hover_s, 2.0 * ramp_s + 1.0)
    v = min(speed_mps, total_len / (move_s - ramp_s))
    move_s = min(move_s, total_len / v + ramp_s)

    t = np.arange(0.0, duration_s + 0.5 / rate_hz, 1.0 / rate_hz)
    tm = t - takeoff_s  # time since the horizontal motion began
    x_end = (tm - (move_s - ramp_s)) / ramp_s  # progress through the decelerating ramp
    s = np.where(
        tm <= 0.0,
        0.0,
        v * ramp_s * _smoothstep_integral(tm / ramp_s)
        + v * np.clip(tm - ramp_s, 0.0, move_s - 2.0 * ramp_s)
        + v * ramp_s * (np.clip(x_end, 0.0, 1.0) - _smoothstep_integral(x_end)),
    )
    s = np.clip(s, 0.0, total_len)
    s_lap = np.mod(s, lap_len) if closed else np.minimum(s, lap_len)
    s_lap[s >= total_len] = lap_len if not closed else 0.0
    u_of_s = np.interp(s_lap, arc, u)
    xy = shape(u_of_s)
    z = start_height_m + (height_m - start_height_m) * _smoothstep(t / takeoff_s)
    if ground_fn is not None:
        z = z + ground_fn(xy[:, 0], xy[:, 1])
    pos = np.column_stack([xy, z])

    tangent = shape(u_of_s, 1)
    if yaw_mode == "tangent":
        yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    elif yaw_mode == "fixed":
        yaw = np.full(t.shape, math.atan2(tangent[0, 1], tangent[0, 0]))
    else:
        raise ValueError(f"yaw_mode must be 'tangent' or 'fixed', not {yaw_mode!r}")
    return Reference(
        t_s=t,
        pos=interpolate.CubicSpline(t, pos),
        yaw=interpolate.CubicSpline(t, yaw),
        waypoints_xy=wp,
        duration_s=float(duration_s),
        path_length_m=float(total_len),
        cruise_speed_mps=float(v),
    )
