"""The back-end's chi-square quantiles (:mod:`mapreview.backend.chi2`) are SciPy's, bit for bit."""

from __future__ import annotations

import numpy as np
from scipy import stats

from mapreview.backend import chi2


def test_ppf_equals_scipy_bit_for_bit_on_the_back_ends_arguments() -> None:
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(0, 1, 500), [0.5, 0.9, 0.95, 0.99, 0.999, 1 - 1e-12, 1e-300]])
    # the back-end's calls: p ** (1 / n) family bounds, dof 2, 3 and 2 · (count − 1)
    p = np.concatenate([p, 0.95 ** (1.0 / np.arange(1, 400)), 0.999 ** (1.0 / np.arange(1, 400))])
    for dof in (1, 2, 3, 4, 6, 10, 57, 398, 2.5):
        mine, ref = chi2.ppf(p, dof), stats.chi2.ppf(p, dof)
        assert mine.dtype == ref.dtype and np.array_equal(mine, ref), dof
        for q in p[:20]:
            a, b = chi2.ppf(float(q), dof), stats.chi2.ppf(float(q), dof)
            assert type(a) is type(b) and a == b
    dofs = rng.integers(-2, 40, 300)  # an array of degrees of freedom, some not positive
    qs = rng.uniform(0, 1, 300)
    assert np.array_equal(chi2.ppf(qs, dofs), stats.chi2.ppf(qs, dofs), equal_nan=True)
    assert np.array_equal(chi2.ppf(0.9, dofs), stats.chi2.ppf(0.9, dofs), equal_nan=True)
    assert chi2.median(3) == stats.chi2.median(3)


def test_ppf_edges_are_scipy_s() -> None:
    q = np.array([0.0, 1.0, -0.1, 1.1, np.nan, 0.5])
    for dof in (3, 0, -1, np.nan, np.inf):
        assert np.array_equal(chi2.ppf(q, dof), stats.chi2.ppf(q, dof), equal_nan=True), dof
