"""The laser-odometry front-end (paper §IV-B): tree features, feature-based scan matching with
a dense ICP fallback, and the Kalman filter. Entry point: :func:`run_frontend`."""

from mapreview.frontend.odometry import run_frontend

__all__ = ["run_frontend"]
