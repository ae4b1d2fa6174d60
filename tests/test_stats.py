"""The shared quantiles of mcrl._core.stats against scipy's, the reference implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special
import scipy.stats

from mcrl._core.stats import normal_cdf, normal_ppf, normal_quantile, t_quantile

PROBABILITIES = [1e-300, 1e-12, 1e-6, 0.001, 0.025, 0.1, 0.3, 0.5, 0.7, 0.9, 0.975, 0.999, 1 - 1e-6, 1 - 1e-12]


@pytest.mark.parametrize("p", PROBABILITIES)
def test_normal_quantile_is_scipys(p):
    assert normal_ppf(p) == pytest.approx(float(scipy.special.ndtri(p)), rel=1e-14, abs=1e-14)


@pytest.mark.parametrize("x", [-38.0, -8.0, -3.0, -1.0, -1e-3, 0.0, 0.5, 1.96, 4.0, 9.0])
def test_normal_distribution_function_is_scipys(x):
    assert normal_cdf(x) == pytest.approx(float(scipy.special.ndtr(x)), rel=1e-13, abs=1e-300)


def test_normal_quantile_edges():
    assert normal_ppf(0.0) == -math.inf and normal_ppf(1.0) == math.inf
    assert math.isnan(normal_ppf(-0.1)) and math.isnan(normal_ppf(1.5)) and math.isnan(normal_ppf(math.nan))
    assert normal_cdf(-math.inf) == 0.0 and normal_cdf(math.inf) == 1.0 and math.isnan(normal_cdf(math.nan))
    assert normal_quantile(0.95) == pytest.approx(1.959963984540054, rel=1e-15)


@pytest.mark.parametrize("df", [1, 2, 5, 30, 1000, 10**7])
def test_t_quantile_is_scipy_stats(df):
    for level in (0.5, 0.9, 0.95, 0.999):
        assert t_quantile(level, df) == pytest.approx(scipy.stats.t.ppf(0.5 + level / 2, df), rel=1e-12)
    np.testing.assert_allclose(t_quantile(0.95, np.array([df, df + 1])),
                               scipy.stats.t.ppf(0.975, [df, df + 1]), rtol=1e-12)
