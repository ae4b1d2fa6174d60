"""The statistics every estimate in mcrl shares: the check of a confidence level, normal and Student t quantiles
and intervals, means with their standard errors, the variance reduction factor with its interval (and the interval
of any ratio of two variances), and the quantiles of episode lengths.

The normal quantile comes from the standard library (:class:`statistics.NormalDist`: Wichura's AS241, accurate to
about 1e-16) and its distribution function from :func:`math.erfc`; Student t's quantile from
:func:`scipy.special.stdtrit` (what ``scipy.stats.t.ppf`` computes), imported when a t quantile is first asked for:
:mod:`scipy.special` takes a tenth of a second or more to import, :mod:`scipy.stats` about a second, and a command
that needs neither should not wait for them.

A *unit* is what a method makes independent: an episode (plain Monte Carlo, control variates), an antithetic pair,
or a randomised-QMC replication (all its episodes share one scrambling). Per-unit terms ``y_i`` of a method average
to its estimate; with ``K`` units the standard error is ``sd(y) / sqrt(K)``.

Variance reduction factor (VRF) on the same budget: ``VRF = se_plain^2 / se_method^2``. With
``z_i = (y_i - ybar)^2 / s^2`` for each sample's unit terms, ``Var(log s^2) ~ Var(z) / K`` (the large-sample variance
of a sample variance, ``(kurtosis - 1) / K``). For paired samples (the same units, as for control variates) the
interval is the delta method on ``log VRF`` with ``z`` the difference of the two ``z``'s, which accounts for their
correlation. For two independent samples each variance is a scaled chi-square with Satterthwaite's degrees of
freedom ``2 K / Var(z)``, at most normal theory's ``K - 1``, and the interval is ``F``'s.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from mcrl._core.errors import McrlInputError

DEFAULT_CONFIDENCE_LEVEL = 0.95


def check_confidence_level(confidence_level) -> float:
    """The level as a float; McrlInputError unless it is a number in (0, 1)."""
    if isinstance(confidence_level, bool) or not isinstance(confidence_level, int | float | np.integer | np.floating) \
            or not 0.0 < confidence_level < 1.0:
        percent = isinstance(confidence_level, int | float | np.integer | np.floating) \
            and not isinstance(confidence_level, bool) and 50.0 <= confidence_level < 100.0
        hint = f"; for {confidence_level:g}% give {confidence_level / 100:g}" if percent else ""
        raise McrlInputError(f"the confidence level (--confidence, confidence_level) must be in (0, 1), got "
                             f"{confidence_level!r}{hint}")
    return float(confidence_level)


STANDARD_NORMAL = NormalDist()


def normal_ppf(p: float) -> float:
    """The standard normal quantile of a probability ``p`` (``-inf`` at 0, ``inf`` at 1, NaN outside [0, 1])."""
    if not 0.0 < p < 1.0:
        return -math.inf if p == 0.0 else math.inf if p == 1.0 else math.nan
    return STANDARD_NORMAL.inv_cdf(p)


def normal_cdf(x: float) -> float:
    """The standard normal distribution function at ``x``, ``erfc(-x / sqrt 2) / 2``: accurate relative to its value
    in the lower tail too (``NormalDist.cdf``'s ``(1 + erf) / 2`` is not, below about -5)."""
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def normal_quantile(confidence_level: float) -> float:
    """``z_{(1 + c) / 2}``: the half-width of a two-sided normal interval of level ``c`` in standard errors."""
    return normal_ppf(0.5 + check_confidence_level(confidence_level) / 2.0)


def t_quantile(confidence_level: float, df):
    """``t_{df, (1 + c) / 2}`` (``df`` a number or an array of them)."""
    from scipy.special import stdtrit

    return stdtrit(df, 0.5 + check_confidence_level(confidence_level) / 2.0)


def normal_interval(center, standard_error, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple:
    """``center -/+ z se`` (scalars or arrays)."""
    half = normal_quantile(confidence_level) * standard_error
    return center - half, center + half


def t_interval(center: float, standard_error: float, n: int,
               confidence_level: float = DEFAULT_CONFIDENCE_LEVEL, df: float | None = None) -> tuple[float, float]:
    """``center -/+ t_{df, (1 + c)/2} se`` of a mean of ``n`` independent terms (``df = n - 1`` unless given);
    NaN for ``n < 2`` or a non-finite center or standard error."""
    if n < 2 or not (math.isfinite(center) and math.isfinite(standard_error)):
        return math.nan, math.nan
    half = float(t_quantile(confidence_level, n - 1 if df is None else df)) * standard_error
    return center - half, center + half


def t_interval_of_mean(terms: np.ndarray, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL
                       ) -> tuple[float, float, float]:
    """``(low, high, standard_error)`` of the mean of independent ``terms``: the :func:`t_interval` with
    ``se = s / sqrt(n)``; NaN for ``n < 2`` or non-finite terms."""
    n = len(terms)
    mean = float(np.mean(terms)) if n else math.nan
    if n < 2 or not math.isfinite(mean):  # a NaN or infinite term makes the mean so
        return math.nan, math.nan, math.nan
    deviations = terms - mean
    se = math.sqrt(float(np.dot(deviations, deviations)) / (n - 1) / n)  # np.std's passes, in one (7M terms: 4x)
    return (*t_interval(mean, se, n, confidence_level), se)


def t_intervals_of_means(n: np.ndarray, mean: np.ndarray, sd: np.ndarray,
                         confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` arrays: ``mean -/+ t_{n-1, (1 + c)/2} sd / sqrt(n)`` entry by entry (NaN where ``n < 2``)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        half = np.where(n >= 2, t_quantile(confidence_level, np.maximum(n - 1, 1)) * sd / np.sqrt(n), np.nan)
    return mean - half, mean + half


def confidence_sequence_rho2(confidence_level: float, n_target: int) -> float:
    """The mixing variance ``rho^2`` that makes :func:`confidence_sequence_half_width` narrowest at ``n_target``
    samples: ``(-2 log alpha + log(-2 log alpha + 1)) / n_target`` (Waudby-Smith et al. 2024, eq. 2.5)."""
    log_alpha = math.log(1.0 - confidence_level)
    return (-2.0 * log_alpha + math.log(-2.0 * log_alpha + 1.0)) / n_target


def confidence_sequence_half_width(standard_deviation: float, n: int, confidence_level: float, rho2: float) -> float:
    """Half-width of the asymptotic confidence sequence for a mean (Waudby-Smith, Arnold, Wu & Ramdas 2024,
    "Time-uniform central limit theory and asymptotic confidence sequences", Theorem 2.2): after ``n`` i.i.d.
    samples of standard deviation ``s``,

        ``s sqrt( 2 (n rho^2 + 1) / (n^2 rho^2) log( sqrt(n rho^2 + 1) / alpha ) )``, ``alpha = 1 - level``.

    The interval ``mean -/+ half-width`` holds the mean at every ``n`` at once with probability about ``level``
    (asymptotically), so a run may stop when it is narrow enough and keep its coverage: a t interval looked at
    after every batch would not. NaN for ``n < 2``."""
    if n < 2 or not math.isfinite(standard_deviation):
        return math.nan
    alpha = 1.0 - confidence_level
    scale = n * rho2 + 1.0
    return standard_deviation * math.sqrt(2.0 * scale / (n * n * rho2) * math.log(math.sqrt(scale) / alpha))


def mean_and_standard_error(unit_terms: np.ndarray) -> tuple[float, float]:
    """``(mean, sd / sqrt(K))`` of ``K`` independent unit terms (standard error NaN for ``K < 2``)."""
    k = len(unit_terms)
    se = float(np.std(unit_terms, ddof=1) / np.sqrt(k)) if k >= 2 else float("nan")
    return float(np.mean(unit_terms)), se


def standardised_squares(unit_terms: np.ndarray) -> np.ndarray:
    """``z_i = (y_i - ybar)^2 / s^2`` (all 0 when ``s = 0``)."""
    deviation = (unit_terms - unit_terms.mean()) ** 2
    s2 = deviation.sum() / (len(unit_terms) - 1)
    return deviation / s2 if s2 > 0 else np.zeros_like(deviation)


def variance_degrees_of_freedom(z: np.ndarray) -> float:
    """``nu`` of a sample variance ``s^2 / sigma^2 ~ chi^2_nu / nu`` from its ``K`` units' standardised squares
    ``z``: Satterthwaite's ``2 K / Var(z)`` (the delta method's variance of ``log s^2``, module docstring), at most
    normal theory's ``K - 1``. The bound matters for few units: 2 QMC replications have ``z = (1/2, 1/2)`` and no
    estimated spread, and a kurtosis from 32 replication means (near normal) is mostly noise."""
    var_z = float(np.var(z, ddof=1))
    return float(len(z) - 1) if var_z <= 0.0 else min(float(len(z) - 1), 2.0 * len(z) / var_z)


def variance_reduction_factor(plain_units: np.ndarray, method_units: np.ndarray, *, paired: bool = False,
                              confidence_level: float = 0.95) -> tuple[float, float, float]:
    """``(VRF, low, high)``: ``se_plain^2 / se_method^2`` and its interval (module docstring). ``paired``: the two
    arrays are terms of the same units (same length): the delta method on the log scale. Independent samples: the
    ratio ``VRF_hat / VRF`` is ``F(nu_plain, nu_method)`` (:func:`variance_degrees_of_freedom`), so with 2 QMC
    replications, whose one degree of freedom says little of the method's variance, the interval is as wide as it
    must be (the delta method gave it no width from that side at all). ``inf`` when only the method's standard
    error is 0, ``0`` when only the plain one's is, NaN when both are."""
    se2_plain = np.var(plain_units, ddof=1) / len(plain_units)
    se2_method = np.var(method_units, ddof=1) / len(method_units)
    if se2_method == 0.0 and se2_plain == 0.0:
        return math.nan, math.nan, math.nan
    if se2_method == 0.0:
        return math.inf, math.inf, math.inf
    vrf = float(se2_plain / se2_method)
    if se2_plain == 0.0:
        return 0.0, 0.0, 0.0
    za, zb = standardised_squares(plain_units), standardised_squares(method_units)
    if paired:
        half = normal_quantile(confidence_level) * float(np.sqrt(np.var(za - zb, ddof=1) / len(za)))
        return vrf, float(np.exp(np.log(vrf) - half)), float(np.exp(np.log(vrf) + half))
    return (vrf, *variance_ratio_interval(vrf, variance_degrees_of_freedom(za), variance_degrees_of_freedom(zb),
                                          confidence_level))


def variance_ratio_interval(ratio: float, nu_num: float, nu_den: float,
                            confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
    """``(low, high)`` of the ratio of two independent variances estimated by ``ratio``, each estimate a scaled
    chi-square with ``nu_num`` and ``nu_den`` degrees of freedom: ``ratio / F_{1 - a/2}`` to ``ratio / F_{a/2}``
    with ``F`` Snedecor's of ``(nu_num, nu_den)`` (:func:`scipy.special.fdtri`)."""
    from scipy.special import fdtri

    tail = (1.0 - check_confidence_level(confidence_level)) / 2.0
    return float(ratio / fdtri(nu_num, nu_den, 1.0 - tail)), float(ratio / fdtri(nu_num, nu_den, tail))


LENGTH_QUANTILES = (0.5, 0.9, 0.99)
"""The quantiles of episode lengths every summary reports (the OPE diagnostics, the convergence report)."""


def quantile_label(q: float) -> str:
    """``"50%"`` for 0.5: the key of a quantile in the JSON."""
    return f"{100 * q:g}%"


def histogram_quantiles(histogram, levels=LENGTH_QUANTILES) -> dict[str, int]:
    """``{"50%": L, ...}`` of the values counted by ``histogram[L]`` (episodes of length ``L``): for each level
    ``q`` the smallest ``L`` with at least a share ``q`` of the counts at or below it, NumPy's ``inverted_cdf``, so
    a quantile is a length some episode has (never between two)."""
    cdf = np.cumsum(np.asarray(histogram))
    n = cdf[-1]
    return {quantile_label(q): int(np.searchsorted(cdf, q * n - 1e-9 * n)) for q in levels}
