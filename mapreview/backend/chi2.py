"""Quantiles of the chi-square distribution, the values of ``scipy.stats.chi2.ppf``/``median``,
from ``scipy.special`` alone.

The back-end's tests and bounds need chi2's quantiles only. ``scipy.stats`` costs about 0.2 s of
CPU to import (its hundred distributions, and ``scipy.interpolate``/``integrate`` with them):
a tenth of the whole ``mapreview process`` of a short log. ``scipy.stats.chi2.ppf(p, dof)``
is ``2 · gammaincinv(dof / 2, p)`` (``chi2_gen._ppf``) where ``dof > 0`` and ``0 < p < 1``, 0
at ``p == 0``, +inf at ``p == 1``, NaN elsewhere; this module computes the same expression
under the same conditions, so the values are bit-identical (``tests/test_backend_chi2.py``).
``scipy.special`` is loaded with SciPy's KD-trees and optimizers anyway.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview.lazy import lazy_module

if TYPE_CHECKING:
    from scipy import special
else:
    special = lazy_module("scipy.special")


def ppf(p: Any, dof: Any) -> Any:
    """The ``p`` quantile of chi-square with ``dof`` degrees of freedom (broadcast; a NumPy
    scalar for scalar arguments), as ``scipy.stats.chi2.ppf(p, dof)``."""
    q, df = np.broadcast_arrays(np.asarray(p), np.asarray(dof))
    valid = df > 0
    inside = valid & (q > 0) & (q < 1)
    out = np.full(q.shape, np.nan)
    out[valid & (q == 0)] = 0.0
    out[valid & (q == 1)] = np.inf
    if inside.any():
        out[inside] = 2 * special.gammaincinv(df[inside] / 2, q[inside])
    return out[()] if out.ndim == 0 else out


def median(dof: Any) -> Any:
    """The median of chi-square with ``dof`` degrees of freedom, as ``scipy.stats.chi2.median``."""
    return ppf(0.5, dof)
