"""Means and standard errors over independent units, and the variance reduction factor with its interval.

A *unit* is what a method makes independent: an episode (plain Monte Carlo, control variates), an antithetic pair,
or a randomised-QMC replication (all its episodes share one scrambling). Per-episode terms ``y_i`` (the return
``G_0``, or a corrected return) of a method average to its estimate; with ``K`` units of equal size the standard
error is ``sd(unit means) / sqrt(K)``.

Per-state values are first-visit averages ``v(x) = sum_u S_u(x) / sum_u N_u(x)`` with ``S_u(x)`` the sum of the
(corrected) returns after the first visits of ``x`` in unit ``u`` and ``N_u(x)`` their number; their standard error
is the delta method clustered by unit, as in :mod:`mcrl.prediction._tabular`::

    se(v) = sqrt(k / (k - 1) * sum_u (S_u - v N_u)^2) / sum_u N_u        (k units visiting x)

The variance reduction factor ``VRF = se_plain^2 / se_method^2`` on the same episode budget and its interval are
:func:`mcrl._core.stats.variance_reduction_factor` (the F interval for independent samples, the delta method on
``log VRF`` for paired ones).
"""

from __future__ import annotations

import numpy as np


def unit_means(terms: np.ndarray, unit_size: int) -> np.ndarray:
    """float64 ``[K]``: the mean of each run of ``unit_size`` consecutive terms (``len(terms) = K * unit_size``)."""
    return terms.reshape(-1, unit_size).mean(axis=1)


def clustered_ratio(unit: np.ndarray, key: np.ndarray, y: np.ndarray, n_keys: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(values, standard_error, counted)`` per key (float64, float64, int64 ``[n_keys]``): the ratio estimate
    ``sum_u S_u / sum_u N_u`` of the terms ``y`` at ``key`` and its standard error clustered by ``unit`` (module
    docstring). NaN where nothing was counted; standard error NaN with fewer than 2 units."""
    pair = unit.astype(np.int64) * n_keys + key
    cells, inverse = np.unique(pair, return_inverse=True)
    s_cell = np.bincount(inverse, weights=y, minlength=len(cells))
    n_cell = np.bincount(inverse, minlength=len(cells)).astype(np.float64)
    cell_key = cells % n_keys
    k = np.bincount(cell_key, minlength=n_keys).astype(np.float64)
    sum_s = np.bincount(cell_key, weights=s_cell, minlength=n_keys)
    sum_n = np.bincount(cell_key, weights=n_cell, minlength=n_keys)
    with np.errstate(invalid="ignore", divide="ignore"):
        values = sum_s / sum_n
        residual = np.bincount(cell_key, weights=(s_cell - values[cell_key] * n_cell) ** 2, minlength=n_keys)
        se = np.where(k >= 2, np.sqrt(k / (k - 1.0) * residual) / sum_n, np.nan)
    return values, se, sum_n.astype(np.int64)


def clustered_ratio_reference(unit: np.ndarray, key: np.ndarray, y: np.ndarray, n_keys: int
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python twin of :func:`clustered_ratio` (used by the tests)."""
    sums: dict[int, dict[int, list[float]]] = {}
    for u, x, value in zip(unit.tolist(), key.tolist(), y.tolist(), strict=True):
        cell = sums.setdefault(x, {}).setdefault(u, [0.0, 0.0])
        cell[0] += value
        cell[1] += 1.0
    values, se, counted = np.full(n_keys, np.nan), np.full(n_keys, np.nan), np.zeros(n_keys, np.int64)
    for x, cells in sums.items():
        s = np.array([c[0] for c in cells.values()])
        n = np.array([c[1] for c in cells.values()])
        values[x] = s.sum() / n.sum()
        counted[x] = int(n.sum())
        k = len(s)
        if k >= 2:
            se[x] = np.sqrt(k / (k - 1) * ((s - values[x] * n) ** 2).sum()) / n.sum()
    return values, se, counted


def median_ratio(numerator: np.ndarray, denominator: np.ndarray) -> float | None:
    """The median of ``numerator / denominator`` over entries where both are finite and positive (None if none)."""
    ok = np.isfinite(numerator) & np.isfinite(denominator) & (numerator > 0) & (denominator > 0)
    return float(np.median(numerator[ok] / denominator[ok])) if ok.any() else None
