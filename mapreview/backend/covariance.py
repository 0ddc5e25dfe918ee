"""Covariance hygiene shared by the graph builders (pure numpy)."""

from __future__ import annotations

import numpy as np

# Covariances below this variance are raised to it so that information matrices stay finite
# (a front-end may report exact zeros for a degenerate direction).
MIN_VARIANCE = 1e-10


def sanitize_covariance(cov: np.ndarray, floor: float = MIN_VARIANCE) -> np.ndarray:
    """Symmetric positive-definite copies of ``(..., n, n)`` covariances.

    Non-finite matrices become a large isotropic covariance (1e6: the edge says nothing) and
    eigenvalues below ``floor`` are raised to it.
    """
    cov = np.array(cov, dtype=float, copy=True)
    bad = ~np.isfinite(cov).all(axis=(-2, -1))
    n = cov.shape[-1]
    cov[bad] = np.eye(n) * 1e6
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    w, v = np.linalg.eigh(cov)
    if (w < floor).any():
        w = np.maximum(w, floor)
        cov = (v * w[..., None, :]) @ np.swapaxes(v, -1, -2)
    return cov
