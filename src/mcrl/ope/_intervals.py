"""Standard errors, confidence intervals and bounds for off-policy estimates, and comparisons of two targets.

Five methods, each stating what it rests on in the result (``Estimate.assumptions``), and ``auto``, the default,
which picks one by the size of the logs (:func:`chosen_interval`):

* ``bootstrap-percentile`` and ``bootstrap-bca``: the episode-level bootstrap, compiled (:mod:`mcrl.ope._bootstrap`).
  A resample draws episodes with replacement; the estimators run again with those multiplicities, so every
  self-normaliser (wis, wpdis per step, wdr per step) is recomputed in every resample. BCa (Efron 1987) needs the
  acceleration ``a = sum U_i^3 / (6 (sum U_i^2)^{3/2})``: ``U`` from the jackknife (the leave-one-out estimates) up to
  ``JACKKNIFE_MAX_EPISODES`` episodes and ``JACKKNIFE_MAX_WORK`` episode-steps; above, the empirical influence values
  (the delta-method terms of :func:`mcrl.ope._estimators.episode_terms_kernel`, what the jackknife approximates;
  Efron & Tibshirani 1993, ch. 14 and 22).
* ``t``: Student t on the per-episode terms (contributions of the unbiased estimators, delta-method pseudo-values of
  the self-normalised ones): ``value -/+ t_{n-1} s / sqrt(n)``.
* ``t-jackknife``: Student t with the jackknife standard error ``se_J^2 = (n - 1) / n sum_i (theta_(i) -
  mean theta_(.))^2`` (``theta_(i)`` without episode ``i``): ``s / sqrt(n)`` exactly for the means (ois, pdis, dr);
  for the self-normalised estimators the leave-one-out change is the influence value over ``1 - h_i``, ``h_i`` the
  episode's share of the normaliser (an HC3-type leverage correction). ``wis``, a weighted average of returns, gets
  its interval on the logit scale of its place between the smallest and largest return (:func:`logit_t_interval`),
  so the interval stays where such an average can lie and is asymmetric near an end; when every reward has one
  sign, ``ois``, ``pdis`` and ``wpdis`` get theirs on the log scale (:func:`log_t_interval`). The default on small
  logs (issue 17: measured coverage in :data:`MEASURED_COVERAGE`).
* ``bernstein``: the empirical Bernstein bound of Maurer & Pontil (2009, Theorem 4): for i.i.d. ``X`` in
  ``[0, b]``, with probability at least ``1 - delta``, ``E X >= mean - sqrt(2 V ln(2/delta) / n) -
  7 b ln(2/delta) / (3 (n - 1))`` (``V`` the sample variance). Applied to ``G - g_lo`` and ``g_hi - G`` (on-policy)
  or to ``w~ (G - g_lo)`` and ``w~ (g_hi - G)`` (ois, ``w~`` the clipped weight, which needs ``clip`` or
  ``truncate`` so that ``b`` is finite), one side each at ``delta = (1 - confidence) / 2``. Clipping only lowers
  these non-negative terms, and ``E[w] = 1`` under coverage, so both sides bound the value itself.
* ``hcope``: a one-sided lower bound in the style of Thomas, Theocharous & Ghavamzadeh (2015): the terms
  ``X = w~ (G - g_lo) >= 0`` are truncated at ``c``, ``c`` chosen to maximise the bound predicted from a random
  ``HCOPE_PRE_FRACTION`` of the episodes, and the bound above (``b = c``, ``delta = 1 - confidence``) applied to
  ``min(X, c)`` on the other episodes; then ``v >= g_lo + bound``.

``g_lo``, ``g_hi`` are the bounds of an episode's return: ``return_range`` if given, else the smallest and largest
return in the logs (then the bound holds only if no episode can return more or less; the result says so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import SeedLike, as_generator
from mcrl._core.stats import (
    DEFAULT_CONFIDENCE_LEVEL,
    check_confidence_level,
    normal_cdf,
    normal_ppf,
    t_interval,
    t_interval_of_mean,
    t_quantile,
)
from mcrl.ope._bootstrap import bootstrap_estimates, jackknife_estimates
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import (
    Q_INFLUENCE_NOTE,
    ClippingReport,
    PreparedEstimators,
    check_estimators,
    clipping_report,
    default_cross_fit_splits,
    fit_size,
    prepare_estimators,
    random_splits,
)
from mcrl.ope._names import (
    AUTO_CI,
    BOOTSTRAP_METHODS,
    BOUND_METHODS,
    BOUNDED_ESTIMATORS,
    CI_CHOICES,
    DEFAULT_ESTIMATORS,
    DOUBLY_ROBUST,
    ESTIMATORS,
    JACKKNIFE_T,
)

DEFAULT_RESAMPLES = 2000
MAX_RESAMPLES = 10_000_000
"""The most bootstrap resamples asked for (:func:`check_resamples`): their estimates alone hold 0.5 GiB per target
(seven float64 each), and Monte Carlo error of the interval's ends is far below the sampling error by then."""
JACKKNIFE_MAX_EPISODES = 2000
JACKKNIFE_MAX_WORK = 50_000_000
"""BCa takes its acceleration from the jackknife when ``n_episodes <= JACKKNIFE_MAX_EPISODES`` and
``n_episodes * n_steps <= JACKKNIFE_MAX_WORK`` (the jackknife is ``n`` passes over the steps); above, from the influence
values."""
BOOTSTRAP_BUDGET = 100_000_000
"""``ci="auto"`` resamples while ``n_steps * n_resamples`` is at most this many step-resamples (about 0.3 s on two
cores; docs/benchmarks.md), and gives ``t`` intervals beyond."""
SMALL_LOG_EPISODES = JACKKNIFE_MAX_EPISODES
"""``ci="auto"`` gives ``t-jackknife`` up to this many episodes (its standard error from the jackknife while that
is affordable, :func:`uses_jackknife`, else from the influence values) and ``bootstrap-bca`` or ``t`` beyond, as
before (issue 17)."""
HCOPE_PRE_FRACTION = 1 / 20
"""Share of the episodes (at least 2) that chooses the HCOPE truncation threshold; the bound uses the rest."""

ESTIMATOR_ASSUMPTIONS = {
    "on-policy": "the logs come from the target policy itself (checked: every ratio is 1)",
    "ois": "unbiased if the behaviour gives positive probability to every action the target can take (coverage)",
    "wis": "consistent under coverage, biased for finite n (bias O(1/n)); undefined if every episode has weight 0",
    "pdis": "unbiased under coverage; each reward is weighted by the ratios up to its own step",
    "wpdis": ("consistent under coverage; an ended episode keeps its final weight in the normalisers of later steps "
              "(absorbing-state padding)"),
    "dr": "unbiased under coverage for any Q fixed independently of the episodes it is applied to",
    "wdr": "consistent under coverage for a fixed Q; an ended episode keeps its final weight in later normalisers",
}
SHARED_ASSUMPTION = ("episodes are independent draws of the logging process, and the logged behaviour "
                     "probabilities are those the actions were drawn with")


def q_model_assumption(q_source: str) -> str:
    """What the doubly robust estimates assume of their Q model, given how it was obtained (``q_source``)."""
    if q_source.startswith("given"):
        return f"Q {q_source}; it must not have been fitted on these episodes for the unbiasedness to hold"
    if q_source.endswith(Q_INFLUENCE_NOTE):
        return (f"Q {q_source}; every episode counts, each corrected with Qs it did not help fit, and the interval "
                "includes the fits' variability to first order and, over several splits, the splits' own")
    return (f"Q {q_source}; every episode counts, each corrected with Qs it did not help fit, and the interval "
            "is conditional on the fits")

CI_ASSUMPTIONS = {
    "bootstrap-percentile": (
        "episode-level bootstrap, percentile interval: approximate; needs enough episodes that resampling them "
        "reproduces the spread of the weights, and fails when a few episodes hold most of the weight"),
    "bootstrap-bca": (
        "episode-level bootstrap, bias-corrected and accelerated (BCa, Efron 1987): approximate, second-order "
        "accurate for smooth estimators; fails when a few episodes hold most of the weight"),
    "t": (
        "Student t on the per-episode terms (delta-method pseudo-values for self-normalised estimators): needs a "
        "finite variance and enough episodes for the central limit theorem; not valid under infinite variance"),
    "t-jackknife": (
        "Student t with the jackknife standard error (s / sqrt(n) for the means ois, pdis and dr; for the "
        "self-normalised estimators it adds the leverage of episodes holding much of the normaliser); on the linear "
        "scale (dr, wdr, and ois, pdis and wpdis when the rewards have both signs) the quantile of n - 1 degrees of "
        "freedom moved by Hall's 1/n Edgeworth term for the terms' skewness and kurtosis (never narrower); wis on "
        "the logit scale of its place between the smallest and largest return, and ois, pdis and wpdis on the log "
        "scale when every reward has one sign, with Satterthwaite's degrees of freedom for the terms' excess "
        "kurtosis k, nu = 2 / (2 / (n - 1) + k / n) (n - 1 when k <= 0): approximate, needs a finite variance and "
        "enough episodes for the central limit theorem; not valid under infinite variance"),
    "bernstein": (
        "empirical Bernstein bound (Maurer & Pontil 2009, Thm 4), one side each at (1 - confidence)/2: "
        "finite-sample and distribution-free given independent episodes, coverage (E[w] = 1) and returns within "
        "the stated range"),
    "hcope": (
        "one-sided lower bound (Thomas et al. 2015): truncated importance-weighted returns w (G - g_lo), threshold "
        "chosen on a held-out share of the episodes, empirical Bernstein on the rest; holds at the stated "
        "confidence given independent episodes, coverage and returns >= g_lo"),
}


@dataclass(frozen=True)
class Estimate:
    """One estimator's value with its uncertainty.

    Attributes:
        estimator: the estimator's name.
        value: the estimate.
        standard_error: its standard error (the bootstrap's for bootstrap methods, else ``s / sqrt(n)`` of the
            per-episode terms).
        ci: ``(low, high)``; ``high = inf`` for the one-sided ``hcope``; NaN where undefined.
        ci_method: one of ``CI_METHODS``: the method used (``auto`` chooses one; the notes say which and why).
        confidence_level: the level of ``ci``.
        n_episodes: the episodes the estimate uses.
        gamma: the discount.
        assumptions: what the estimate and its interval rest on.
        clipping: what clipping and truncation removed, and the bias it can cause.
        notes: facts about this run that qualify the interval (data-derived ranges, undefined resamples, ...).
    """

    estimator: str
    value: float
    standard_error: float
    ci: tuple[float, float]
    ci_method: str
    confidence_level: float
    n_episodes: int
    gamma: float
    assumptions: tuple[str, ...]
    clipping: ClippingReport
    notes: tuple[str, ...] = ()

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """``(low, high)`` at ``confidence_level``: :attr:`ci` at its own level, and recomputed from the standard
        error for the other levels of a ``t`` interval (McrlInputError for the other methods: evaluate again)."""
        return interval_at(self, self.value, confidence_level)

    def to_dict(self) -> dict:
        """JSON-ready: non-finite numbers become None."""
        return json_ready({
            "estimator": self.estimator, "value": self.value, "standard_error": self.standard_error, "ci": self.ci,
            "ci_method": self.ci_method, "confidence_level": self.confidence_level, "n_episodes": self.n_episodes,
            "gamma": self.gamma, "assumptions": self.assumptions, "notes": self.notes, "clipping": vars(self.clipping),
        })


@dataclass(frozen=True)
class Comparison:
    """Two target policies evaluated on the same logs, and their difference ``a.value - b.value``.

    Attributes:
        estimator: the estimator used for both.
        a, b: each target's estimate with its own interval.
        difference: ``a.value - b.value``.
        standard_error, ci, ci_method, confidence_level: of the difference, from the paired resampling (the same
            episodes in every resample for both targets) or the paired per-episode terms.
        n_episodes: the episodes both estimates use.
        assumptions: what the paired interval rests on.
        notes: facts about this run that qualify the interval (how ``auto`` chose it, the resamples).
    """

    estimator: str
    a: Estimate
    b: Estimate
    difference: float
    standard_error: float
    ci: tuple[float, float]
    ci_method: str
    confidence_level: float
    n_episodes: int
    assumptions: tuple[str, ...] = field(default=())
    notes: tuple[str, ...] = field(default=())

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """``(low, high)`` at ``confidence_level``: :attr:`ci` at its own level, and recomputed from the standard
        error for the other levels of a ``t`` interval (McrlInputError for the other methods: evaluate again)."""
        return interval_at(self, self.difference, confidence_level)

    def to_dict(self) -> dict:
        return json_ready({
            "estimator": self.estimator, "a": self.a.to_dict(), "b": self.b.to_dict(), "difference": self.difference,
            "standard_error": self.standard_error, "ci": self.ci, "ci_method": self.ci_method,
            "confidence_level": self.confidence_level, "n_episodes": self.n_episodes, "assumptions": self.assumptions,
            "notes": self.notes,
        })


def interval_at(result: Estimate | Comparison, center: float, confidence_level: float) -> tuple[float, float]:
    """``result.ci`` when ``confidence_level`` is its level, else the t interval ``center -/+ t se`` of the same
    standard error and episodes (what a ``t`` interval at that level is); McrlInputError for other methods, whose
    interval cannot be had from the standard error."""
    if check_confidence_level(confidence_level) == result.confidence_level:  # as Python floats, not np.float64
        return tuple(x if x is None else float(x) for x in result.ci)
    if result.ci_method != "t":
        raise McrlInputError(f"the {result.ci_method} interval was computed at confidence {result.confidence_level}; "
                             f"evaluate again with confidence_level={confidence_level}")
    return t_interval(center, result.standard_error, result.n_episodes, confidence_level)


# ---------------------------------------------------------------------------------------------------------------
# Intervals from per-episode terms
# ---------------------------------------------------------------------------------------------------------------

def bernstein_lower_bound(x: np.ndarray, b: float, delta: float) -> float:
    """Maurer & Pontil (2009, Thm 4): ``E X >= mean - sqrt(2 V ln(2/delta) / n) - 7 b ln(2/delta) / (3 (n - 1))``
    with probability at least ``1 - delta``, for i.i.d. ``X`` in ``[0, b]`` (``V``: sample variance, ddof 1)."""
    n = len(x)
    log_term = math.log(2.0 / delta)
    variance = float(np.var(x, ddof=1))
    return float(np.mean(x)) - math.sqrt(2.0 * variance * log_term / n) - 7.0 * b * log_term / (3.0 * (n - 1))


def bernstein_interval(upper_terms: np.ndarray, lower_terms: np.ndarray, b: float, g_lo: float, g_hi: float,
                       confidence_level: float) -> tuple[float, float]:
    """``(g_lo + LB(upper_terms), g_hi - LB(lower_terms))``, each one-sided bound at ``(1 - confidence) / 2``, for
    terms in ``[0, b]`` with ``E[upper_terms] <= v - g_lo`` and ``E[lower_terms] <= g_hi - v``; clamped to
    ``[g_lo, g_hi]``."""
    delta = (1.0 - confidence_level) / 2.0
    low = g_lo + bernstein_lower_bound(upper_terms, b, delta)
    high = g_hi - bernstein_lower_bound(lower_terms, b, delta)
    return max(low, g_lo), min(high, g_hi)


def predicted_bounds(x_pre: np.ndarray, thresholds: np.ndarray, n_post: int, delta: float) -> np.ndarray:
    """The HCOPE bound each threshold ``c`` would give on ``n_post`` episodes if ``min(X, c)`` had the mean and
    variance it has on ``x_pre`` (sorted prefix sums: ``O(m log m)`` for ``m`` thresholds)."""
    x = np.sort(x_pre)
    m = len(x)
    prefix, prefix_sq = np.concatenate([[0.0], np.cumsum(x)]), np.concatenate([[0.0], np.cumsum(x * x)])
    below = np.searchsorted(x, thresholds, side="left")
    above = m - below
    mean = (prefix[below] + thresholds * above) / m
    second = (prefix_sq[below] + thresholds ** 2 * above) / m
    variance = np.maximum(second - mean ** 2, 0.0) * m / max(m - 1, 1)
    log_term = math.log(2.0 / delta)
    return mean - np.sqrt(2.0 * variance * log_term / n_post) - 7.0 * thresholds * log_term / (3.0 * (n_post - 1))


def hcope_lower_bound(x: np.ndarray, confidence_level: float, rng: np.random.Generator,
                      pre_fraction: float = HCOPE_PRE_FRACTION) -> tuple[float, float, int, int]:
    """``(bound, c, n_pre, n_post)``: with probability at least ``confidence``, ``E X >= bound`` for i.i.d.
    ``X >= 0`` (Thomas et al. 2015's Theorem 1 with one threshold ``c`` chosen on a random ``pre_fraction``)."""
    n = len(x)
    n_pre = max(2, int(round(pre_fraction * n)))
    if n - n_pre < 2:
        raise McrlInputError(f"hcope needs at least {n_pre + 2} episodes, got {n}")
    order = rng.permutation(n)
    x_pre, x_post = x[order[:n_pre]], x[order[n_pre:]]
    delta = 1.0 - confidence_level
    candidates = np.unique(x_pre[x_pre > 0])
    if candidates.size == 0:
        candidates = np.array([1.0])  # every held-out term is 0: any c gives the same (trivial) bound
    c = float(candidates[np.argmax(predicted_bounds(x_pre, candidates, len(x_post), delta))])
    return bernstein_lower_bound(np.minimum(x_post, c), c, delta), c, n_pre, len(x_post)


# ---------------------------------------------------------------------------------------------------------------
# Student t with jackknife standard errors (issue 17)
# ---------------------------------------------------------------------------------------------------------------

def jackknife_standard_errors(leave_one_out: np.ndarray) -> np.ndarray:
    """``[k]`` from the leave-one-out estimates ``[k, n]``: ``sqrt((n - 1) / n sum_i (theta_(i) - mean)^2)`` (Efron &
    Tibshirani 1993, eq. 11.5); NaN where a leave-one-out estimate is undefined."""
    n = leave_one_out.shape[1]
    deviations = leave_one_out - leave_one_out.mean(axis=1, keepdims=True)
    return np.sqrt((n - 1) / n * np.sum(deviations ** 2, axis=1))


def expit(x: float) -> float:
    """``1 / (1 + exp(-x))`` without overflow."""
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def logit_t_interval(value: float, standard_error: float, n: int, g_lo: float, g_hi: float,
                     confidence_level: float, df: float | None = None) -> tuple[float, float]:
    """The t interval of ``logit(p)``, ``p = (value - g_lo) / (g_hi - g_lo)``, with the delta-method standard error
    ``se / ((g_hi - g_lo) p (1 - p))``, mapped back to the value's scale: inside ``(g_lo, g_hi)`` and wider on the
    side away from the nearer end. ``(value, value)`` when ``value`` is at an end (every weighted return there, so
    ``se`` is 0) or every return is the same; NaN for ``n < 2`` or a non-finite value or standard error."""
    if n < 2 or not (math.isfinite(value) and math.isfinite(standard_error)):
        return math.nan, math.nan
    span = g_hi - g_lo
    if not span > 0:  # every return the same: so is the estimate, whatever the weights
        return value, value
    p = (value - g_lo) / span
    if not 0.0 < p < 1.0:
        return value, value
    half = float(t_quantile(confidence_level, n - 1 if df is None else df)) * standard_error / (span * p * (1.0 - p))
    centre = math.log(p / (1.0 - p))
    return g_lo + span * expit(centre - half), g_lo + span * expit(centre + half)


def jackknife_t_interval(estimator: str, value: float, terms: np.ndarray, leave_one_out: np.ndarray | None,
                         g_lo: float, g_hi: float, confidence_level: float, reward_sign: float = 0.0
                         ) -> tuple[float, float, float, str]:
    """``(low, high, standard_error, quantile_note)`` of the ``t-jackknife`` method.

    The standard error is the jackknife's of the ``leave_one_out`` estimates (``[n]``; ``None``: the influence
    values' ``s / sqrt(n)`` of ``terms``, the same to ``O(1/n)``). The interval is on the estimator's scale
    (:func:`interval_scale`): on the linear scale ``value -/+ se z*`` with Hall's Edgeworth-corrected quantile
    (:func:`edgeworth_t_quantile`); on the log and logit scales Student t with Satterthwaite's
    :func:`kurtosis_degrees_of_freedom` of ``terms``, the transformation taking the skewness. ``quantile_note`` says
    how the quantile departs from Student's ``n - 1`` degrees of freedom ("" where it does not).
    """
    n = len(terms)
    if n < 2 or not np.isfinite(terms).all():
        return math.nan, math.nan, math.nan, ""
    if leave_one_out is None:
        se = float(np.std(terms, ddof=1) / math.sqrt(n))
    else:
        se = float(jackknife_standard_errors(leave_one_out[None, :])[0])
    students = float(t_quantile(confidence_level, n - 1))
    if interval_scale(estimator, value, reward_sign) == "linear":
        quantile = edgeworth_t_quantile(terms, confidence_level)
        note = "" if quantile <= students else (
            f"t quantile {quantile:.3f}, not Student's {students:.3f} for {n - 1:,} degrees of freedom: moved by "
            "Hall's 1/n Edgeworth term for the terms' skewness and kurtosis")
        return value - se * quantile, value + se * quantile, se, note
    df = kurtosis_degrees_of_freedom(terms)
    note = "" if df >= n - 1 - 1e-9 else (
        f"Student t with {df:.1f} degrees of freedom, not {n - 1:,}: the terms are heavy tailed (Satterthwaite's "
        "degrees of freedom for their excess kurtosis)")
    return (*scaled_t_interval(estimator, value, se, n, g_lo, g_hi, confidence_level, reward_sign, df), se, note)


def skewness_and_excess_kurtosis(terms: np.ndarray) -> tuple[float, float]:
    """``(g, k)``: the moment estimates ``m3 / m2^{3/2}`` and ``m4 / m2^2 - 3`` of the ``n`` terms (``m_r`` the mean
    ``r``-th power of their deviations); ``(0, 0)`` when they are all equal."""
    n = len(terms)
    deviations = terms - terms.mean()
    largest = float(np.max(np.abs(deviations)))
    if not 0.0 < largest < math.inf:
        return 0.0, 0.0
    z = deviations / largest  # scale-free: the fourth powers of terms like 1e100 stay finite
    m2 = float(np.dot(z, z)) / n
    squares = z * z
    return float(np.dot(squares, z)) / n / m2 ** 1.5, float(np.dot(squares, squares)) / n / (m2 * m2) - 3.0


def kurtosis_degrees_of_freedom(terms: np.ndarray) -> float:
    """``nu = 2 / (2 / (n - 1) + k / n)``, ``k`` the excess kurtosis of the ``n`` terms (moment estimate; ``n - 1``
    when ``k <= 0`` or the terms are all equal).

    Satterthwaite's match of a chi-square to the sample variance: ``Var(s^2) / sigma^4 = 2 / (n - 1) + k / n``,
    so the studentized mean is nearer a t of ``nu`` degrees of freedom than of ``n - 1`` when the terms are heavy
    tailed (rare large importance-weighted returns: FrozenLake's kurtosis is about 145 at 2,000 episodes, where
    ``nu`` is about 27). It moves the quantile only: the estimate and its standard error are unchanged.
    """
    n = len(terms)
    k = skewness_and_excess_kurtosis(terms)[1]
    return 2.0 / (2.0 / (n - 1) + max(k, 0.0) / n)


def edgeworth_t_quantile(terms: np.ndarray, confidence_level: float) -> float:
    """``z* = max(z - q(z) / n, z)``: the quantile ``z = t_{n-1, (1 + c) / 2}`` moved by the ``1 / n`` term of the
    Edgeworth expansion of the studentized mean's two-sided coverage (Hall 1992, *The Bootstrap and Edgeworth
    Expansion*, section 3.5): ``P(|T| <= x) = 2 Phi(x) - 1 + 2 q(x) phi(x) / n + O(n^-2)`` with ``q(x) = x (k (x^2 -
    3) / 12 - g^2 (x^4 + 2 x^2 - 3) / 18 - (x^2 + 3) / 4)``, ``g`` and ``k`` the terms' skewness and excess kurtosis
    (:func:`skewness_and_excess_kurtosis`); never narrower than ``z``.

    Hall's expansion is about the normal quantile, whose ``-(x^2 + 3) / 4`` part is what Student's t adds for normal
    terms; taken about the t quantile, as here, it widens by a further ``(z^2 + 3) / (4 n)`` of the half-width (1.7 %
    at 100 terms, 0.35 % at 500). That is the variant measured in the coverage experiment (``t-edgeworth`` in
    bench/bench_coverage.py), the ``t-jackknife`` quantile on the linear scale (issue 17).
    """
    n = len(terms)
    g, k = skewness_and_excess_kurtosis(terms)
    z = float(t_quantile(confidence_level, n - 1))
    q = z * (k * (z * z - 3) / 12 - g * g * (z ** 4 + 2 * z * z - 3) / 18 - (z * z + 3) / 4)
    return max(z - q / n, z)


def interval_scale(estimator: str, value: float, reward_sign: float = 0.0) -> str:
    """The scale of the ``t-jackknife`` interval: ``"logit"`` for ``wis`` (of its return range), ``"log"`` for the
    ``ONE_SIGNED_ESTIMATORS`` when every reward has one sign (``reward_sign``) and so has ``value``, else
    ``"linear"`` (dr, wdr, a difference of two targets, rewards of both signs)."""
    if estimator == "wis":
        return "logit"
    sign = reward_sign if estimator in ONE_SIGNED_ESTIMATORS else 0.0
    return "log" if sign and sign * value > 0 else "linear"


def scaled_t_interval(estimator: str, value: float, standard_error: float, n: int, g_lo: float, g_hi: float,
                      confidence_level: float, reward_sign: float = 0.0, df: float | None = None
                      ) -> tuple[float, float]:
    """The Student t interval (``df`` degrees of freedom, ``n - 1`` unless given) on the estimator's
    :func:`interval_scale`."""
    scale = interval_scale(estimator, value, reward_sign)
    if scale == "logit":
        return logit_t_interval(value, standard_error, n, g_lo, g_hi, confidence_level, df)
    if scale == "log":
        low, high = sorted(reward_sign * bound for bound in log_t_interval(reward_sign * value, standard_error, n,
                                                                           confidence_level, df))
        return low, high
    return t_interval(value, standard_error, n, confidence_level, df)


ONE_SIGNED_ESTIMATORS = ("on-policy", "ois", "pdis", "wpdis")
"""The estimators that are sums of weighted rewards with nonnegative weights (on-policy's weights are 1): when every
logged reward has one sign so do they, and ``t-jackknife`` puts their interval on the log scale
(:func:`log_t_interval`; wis has its logit scale, and dr / wdr add a Q model's values, of any sign). On a log whose
target is its behaviour, on-policy and ois have the same terms, so the same interval."""


def one_sign(x: np.ndarray) -> float:
    """``1.0`` when every value is >= 0, ``-1.0`` when every value is <= 0 (and some is not 0), else ``0.0``."""
    if (x >= 0).all():
        return 1.0
    return -1.0 if (x <= 0).all() else 0.0


def log_t_interval(value: float, standard_error: float, n: int, confidence_level: float,
                   df: float | None = None) -> tuple[float, float]:
    """The t interval of ``log(value)`` (a positive mean), with the delta-method standard error ``se / value``,
    mapped back: ``value exp(-/+ t_df se / value)`` (``df = n - 1`` unless given), positive and longer on the
    right. A mean of nonnegative terms that are mostly 0 with a few large ones (rare rewards, heavy importance
    weights) has a sampling distribution skewed to the right, so the symmetric interval misses high true values
    when the estimate is low (FrozenLake's rare successes: docs/ope-estimators.md)."""
    half = float(t_quantile(confidence_level, n - 1 if df is None else df)) * standard_error / value
    return value * math.exp(-half), value * math.exp(half)


# ---------------------------------------------------------------------------------------------------------------
# The episode-level bootstrap
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BootstrapIntervals:
    """Per statistic: ``low``, ``high``, ``standard_error`` (float64 ``[k]``), the distribution ``[k, n_resamples]``
    and how the BCa acceleration was obtained (``"jackknife"``, ``"influence values"`` or ``""``)."""

    low: np.ndarray
    high: np.ndarray
    standard_error: np.ndarray
    distribution: np.ndarray
    acceleration: str


def bca_from_influence(distribution: np.ndarray, theta: np.ndarray, influence: list[np.ndarray],
                       confidence_level: float) -> tuple[np.ndarray, np.ndarray]:
    """BCa percentiles (Efron & Tibshirani 1993, eq. 14.10) from a bootstrap distribution ``[k, B]``, the estimates
    ``theta`` ``[k]`` and, per statistic, influence values ``U`` (acceleration ``sum U^3 / (6 (sum U^2)^{3/2})``)."""
    low, high = np.full(len(theta), np.nan), np.full(len(theta), np.nan)
    z = normal_ppf((1.0 - confidence_level) / 2.0)
    for j, u in enumerate(influence):
        row = distribution[j]
        if not np.isfinite(row).all() or not np.isfinite(theta[j]) or not np.isfinite(u).all():
            continue
        z0 = normal_ppf(((row < theta[j]).sum() + (row <= theta[j]).sum()) / (2.0 * len(row)))
        scale = float(np.sum(u ** 2)) ** 1.5
        a = float(np.sum(u ** 3)) / (6.0 * scale) if scale > 0 else 0.0
        alpha_1 = normal_cdf(z0 + (z0 + z) / (1.0 - a * (z0 + z)))
        alpha_2 = normal_cdf(z0 + (z0 - z) / (1.0 - a * (z0 - z)))
        if np.isfinite(alpha_1) and np.isfinite(alpha_2):
            low[j], high[j] = np.quantile(row, [alpha_1, alpha_2])
    return low, high


def bootstrap_intervals(distribution: np.ndarray, theta: np.ndarray, influence: list[np.ndarray], *,
                        jackknife: np.ndarray | None, method: str, confidence_level: float) -> BootstrapIntervals:
    """Percentile or BCa intervals of ``k`` statistics from their bootstrap ``distribution`` (``[k, B]``, from
    :func:`~mcrl.ope._bootstrap.bootstrap_estimates`) and estimates ``theta`` (``[k]``). The BCa acceleration comes
    from the ``jackknife`` (``[k, n]`` leave-one-out estimates) when given, else from the ``influence`` values."""
    k = len(theta)
    if distribution.shape[1] == 0 or not len(influence[0]) >= 2:  # fewer than 2 episodes: nothing to resample
        nothing = np.full(k, np.nan)
        return BootstrapIntervals(nothing, nothing.copy(), nothing.copy(), np.full((k, 1), np.nan), "")
    bca = method == "bootstrap-bca"
    if bca:
        accelerations = influence if jackknife is None else [row.mean() - row for row in jackknife]
        low, high = bca_from_influence(distribution, theta, accelerations, confidence_level)
    else:
        alpha = (1.0 - confidence_level) / 2.0
        with np.errstate(invalid="ignore"):
            low, high = np.quantile(distribution, [alpha, 1.0 - alpha], axis=1)
    constant = (distribution == theta[:, None]).all(axis=1)  # no resample moves the estimate (BCa gives NaN)
    low[constant], high[constant] = theta[constant], theta[constant]
    undefined = ~np.isfinite(distribution).all(axis=1) | ~np.isfinite(theta)
    low[undefined], high[undefined] = np.nan, np.nan
    with np.errstate(invalid="ignore"):
        se = np.where(undefined, np.nan, np.std(distribution, axis=1, ddof=1))
    acceleration = ("jackknife" if jackknife is not None else "influence values") if bca else ""
    return BootstrapIntervals(low, high, se, distribution, acceleration)


def uses_jackknife(n_episodes: int, n_steps: int) -> bool:
    """Whether the BCa acceleration comes from the jackknife (small logs) or from influence values."""
    return n_episodes <= JACKKNIFE_MAX_EPISODES and n_episodes * n_steps <= JACKKNIFE_MAX_WORK


# ---------------------------------------------------------------------------------------------------------------
# Top level
# ---------------------------------------------------------------------------------------------------------------

def check_ci(ci: str, allowed: tuple[str, ...] = CI_CHOICES) -> str:
    if ci not in allowed:
        raise McrlInputError(f"unknown interval method {ci!r}; choose from {', '.join(allowed)}")
    return ci


def chosen_interval(ci: str, n_steps: int, n_resamples: int, n_episodes: int | None = None) -> tuple[str, list[str]]:
    """``(method, notes)``: ``ci`` itself, or for ``auto``: ``t-jackknife`` on small logs (at most
    :data:`SMALL_LOG_EPISODES` episodes; ``n_episodes`` not given: skipped), the BCa bootstrap while resampling the
    logs costs at most :data:`BOOTSTRAP_BUDGET` step-resamples, else
    ``t``; the notes say which and why.

    On small logs ``t-jackknife`` covers closest to nominal of the methods measured (issue 17, docs/ope-estimators.md;
    BCa undercovers ois by 2-4 points at 100-200 episodes, ``t`` undercovers wis by 3). Past the budget the logs hold
    enough episodes for the central limit theorem that the t interval rests on, and both methods cover at their level
    there (the coverage experiments of docs/ope-estimators.md)."""
    if ci != AUTO_CI:
        return ci, []
    if n_episodes is not None and n_episodes <= SMALL_LOG_EPISODES:
        return JACKKNIFE_T, [f"interval chosen by log size (ci auto): t-jackknife, as {n_episodes:,} episodes are at "
                             f"most {SMALL_LOG_EPISODES:,} (small logs, where it covers closest to nominal); "
                             "ci bootstrap-bca forces the bootstrap"]
    work = f"{n_steps:,} steps x {n_resamples:,} resamples"
    budget = f"the bootstrap budget of {BOOTSTRAP_BUDGET:,} step-resamples"
    if n_steps * n_resamples <= BOOTSTRAP_BUDGET:
        return "bootstrap-bca", [f"interval chosen by log size (ci auto): bootstrap-bca, as {work} is within {budget}"]
    return "t", [f"interval chosen by log size (ci auto): t (delta method for the self-normalised estimators), as "
                 f"{work} exceeds {budget}; ci bootstrap-bca forces the bootstrap"]


def check_resamples(n_resamples: int) -> int:
    """``n_resamples`` as an int: at least 100, at most :data:`MAX_RESAMPLES`."""
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int | np.integer) or n_resamples < 100:
        raise McrlInputError(f"n_resamples must be an integer >= 100, got {n_resamples!r}")
    if n_resamples > MAX_RESAMPLES:
        raise McrlInputError(f"n_resamples (--resamples) {n_resamples:,} is more than {MAX_RESAMPLES:,}: the bootstrap "
                             f"keeps every resample's {len(ESTIMATORS)} estimates of each target "
                             f"({n_resamples * len(ESTIMATORS) * 8 / 2 ** 30:.1f} GiB for one)")
    return int(n_resamples)


def return_bounds(return_range, returns: np.ndarray) -> tuple[float, float, str]:
    """``(g_lo, g_hi, note)``: the given range (checked against the logs) or the logs' smallest and largest return."""
    if return_range is None:
        g_lo, g_hi = float(returns.min()), float(returns.max())
        return g_lo, g_hi, (f"return range [{g_lo:.6g}, {g_hi:.6g}] taken from the logs: the bound holds only if "
                            "no episode can return less or more")
    try:
        g_lo, g_hi = (float(x) for x in return_range)
    except (TypeError, ValueError):
        raise McrlInputError(f"return_range must be two numbers (low, high), got {return_range!r}") from None
    if not (math.isfinite(g_lo) and math.isfinite(g_hi) and g_lo < g_hi):
        raise McrlInputError(f"return_range (--return-range) must be finite with low < high, got {return_range!r}")
    if returns.min() < g_lo or returns.max() > g_hi:
        raise McrlInputError(f"a logged return ({returns.min():.6g} .. {returns.max():.6g}) lies outside "
                             f"return_range [{g_lo:.6g}, {g_hi:.6g}]")
    return g_lo, g_hi, f"return range [{g_lo:.6g}, {g_hi:.6g}] (given)"


def weight_bound(estimator: str, clip: float | None, truncate: float | None, max_length: int) -> float:
    """The largest weight an episode can carry: 1 on-policy; ``min(truncate, max(clip, clip^T_max))`` for ois."""
    if estimator == "on-policy":
        return 1.0
    if clip is None and truncate is None:
        raise McrlInputError(f"{estimator} terms are unbounded without clip or truncate; set one for "
                             "bernstein (or use hcope, which truncates by itself)")
    by_clip = math.inf if clip is None else max(clip, clip ** max_length)
    return min(by_clip, math.inf if truncate is None else truncate)


def estimator_assumptions(name: str, prepared: PreparedEstimators, data: OffPolicyBatch,
                          clipping: ClippingReport) -> list[str]:
    out = [ESTIMATOR_ASSUMPTIONS[name], SHARED_ASSUMPTION]
    if name in DOUBLY_ROBUST:
        out.append(q_model_assumption(prepared.q_source))
    truncated = data.episodes.n_truncated
    if truncated:
        out.append(f"{truncated} episodes were cut by a step limit: they count as ending at the cut, so this "
                   "estimates the return up to the cut")
    if clipping.active:
        out.append(clipping.bias)
    return out


def evaluate_estimators(data: OffPolicyBatch, estimators=DEFAULT_ESTIMATORS, *, ci: str = AUTO_CI,
                        confidence_level: float = 0.95, gamma: float = 1.0, clip: float | None = None,
                        truncate: float | None = None, q_model: np.ndarray | None = None,
                        return_range: tuple[float, float] | None = None, n_resamples: int = DEFAULT_RESAMPLES,
                        seed: SeedLike | np.random.Generator = 0, cross_fit_splits: int | None = None
                        ) -> dict[str, Estimate]:
    """Every requested estimate with its standard error and interval.

    Args:
        data: logged episodes and the target's log-probabilities.
        estimators: names from :data:`mcrl.ope._names.ESTIMATORS`.
        ci: ``auto`` (:func:`chosen_interval`: ``t-jackknife`` on small logs, ``bootstrap-bca`` within the
            bootstrap budget, else ``t``) or one of
            ``CI_METHODS`` (``bernstein`` and ``hcope`` only for on-policy and ois).
        confidence_level: the interval's level in (0, 1).
        gamma, clip, truncate, q_model: as for :func:`mcrl.ope._estimators.estimate`.
        return_range: ``(g_lo, g_hi)`` bounds of an episode's return for ``bernstein`` and ``hcope`` (default: the
            logs' extremes, flagged in the notes).
        n_resamples: bootstrap resamples.
        seed: an int, a SeedSequence or a Generator (:func:`mcrl._core.rng.as_generator`): the generator's own
            stream draws the Q splits (the same splits :func:`~mcrl.ope._estimators.estimate` draws from the same
            seed), its spawned children the HCOPE split and the bootstrap.
        cross_fit_splits: the random two-fold splits a cross-fitted Q of dr / wdr is averaged over (default: as
            many as :func:`~mcrl.ope._estimators.random_splits` allows for the log's size, 1 to 32).
    """
    estimators = check_estimators(estimators)
    n_resamples = check_resamples(n_resamples)
    ci, ci_notes = chosen_interval(check_ci(ci), data.episodes.n_steps, n_resamples, data.episodes.n_episodes)
    confidence_level = check_confidence_level(confidence_level)
    if ci in BOUND_METHODS:
        for name in estimators:
            if name not in BOUNDED_ESTIMATORS:
                raise McrlInputError(f"{ci} needs per-episode terms of known range: it applies to "
                                     f"{' and '.join(BOUNDED_ESTIMATORS)}, not {name}")
    rng = as_generator(seed)
    hcope_rng, bootstrap_rng = rng.spawn(2)  # spawning leaves rng's own stream, which draws the Q split, as it is
    prepared = prepare_estimators(data, estimators, gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                                  seed=rng, cross_fit_splits=cross_fit_splits)
    episode_terms = prepared.terms()
    values = episode_terms.values
    terms, returns = episode_terms.by_estimator, episode_terms.returns
    clipping = clipping_report(clip, truncate, episode_terms.diagnostics, returns, data.episodes.n_steps)
    results: dict[str, Estimate] = {}
    if ci in BOOTSTRAP_METHODS:
        theta = np.array([values[name] for name in estimators])
        influence = [terms[name] - values[name] for name in estimators]  # BCa's acceleration past the jackknife
        columns = [ESTIMATORS.index(name) for name in estimators]
        distribution = bootstrap_estimates([prepared.main], n_resamples, bootstrap_rng)[0][:, columns].T
        jackknife = None
        if ci == "bootstrap-bca" and uses_jackknife(prepared.n_episodes, data.episodes.n_steps):
            jackknife = jackknife_estimates(prepared.main)[:, columns].T
        boot = bootstrap_intervals(distribution, theta, influence, jackknife=jackknife, method=ci,
                                   confidence_level=confidence_level)
        for j, name in enumerate(estimators):
            notes = [*ci_notes, f"{n_resamples} resamples"]
            if boot.acceleration:
                notes.append(f"BCa acceleration from the {boot.acceleration}")
            if prepared.n_episodes < 2:
                notes.append("fewer than 2 episodes: nothing to resample, interval undefined")
            elif not np.isfinite(boot.distribution[j]).all():
                bad = int((~np.isfinite(boot.distribution[j])).sum())
                notes.append(f"{bad} of {n_resamples} resamples gave no estimate (no episode with positive weight): "
                             "interval undefined")
            results[name] = make_estimate(name, values[name], boot.standard_error[j], (boot.low[j], boot.high[j]),
                                          ci, confidence_level, prepared, data, clipping, notes, gamma)
        return results
    if ci == JACKKNIFE_T:
        leave_one_out = None
        if prepared.n_episodes >= 2 and uses_jackknife(prepared.n_episodes, data.episodes.n_steps):
            columns = [ESTIMATORS.index(name) for name in estimators]
            leave_one_out = jackknife_estimates(prepared.main)[:, columns].T
        g_lo, g_hi = logit_range(return_range, returns)
        reward_sign = one_sign(data.episodes.reward)
        for j, name in enumerate(estimators):
            row = None if leave_one_out is None else leave_one_out[j]
            split_variance = name in DOUBLY_ROBUST and prepared.split_variance
            low, high, se, quantile_note = jackknife_t_interval(name, values[name], terms[name], row, g_lo, g_hi,
                                                                confidence_level, reward_sign)
            notes = [*ci_notes, *jackknife_notes(name, row, prepared.n_episodes, g_lo, g_hi, low, quantile_note,
                                                 given_range=return_range is not None),
                     *([SPLIT_VARIANCE_NOTE] if split_variance else [])]
            results[name] = make_estimate(name, values[name], se, (low, high), ci, confidence_level, prepared, data,
                                          clipping, notes, gamma)
        return results
    for name in estimators:
        low, high, se = t_interval_of_mean(terms[name], confidence_level)
        notes = list(ci_notes)
        if ci == "t" and not np.isfinite(terms[name]).all():
            notes.append("a per-episode term is not finite: interval undefined")
        if ci in BOUND_METHODS:
            g_lo, g_hi, note = return_bounds(return_range, returns)
            notes.append(note)
            weight = episode_terms.used_weights if name == "ois" else np.ones(len(returns))
            if ci == "bernstein":
                b = weight_bound(name, clip, truncate, prepared.main.max_length) * (g_hi - g_lo)
                notes.append(f"terms in [0, {b:.6g}]")
                low, high = bernstein_interval(weight * (returns - g_lo), weight * (g_hi - returns), b, g_lo, g_hi,
                                               confidence_level)
            else:
                bound, c, n_pre, n_post = hcope_lower_bound(weight * (returns - g_lo), confidence_level, hcope_rng)
                notes.append(f"truncation threshold c = {c:.6g} chosen on {n_pre} episodes, bound on {n_post}")
                low, high = max(g_lo + bound, g_lo), math.inf
        results[name] = make_estimate(name, values[name], se, (low, high), ci, confidence_level, prepared, data,
                                      clipping, notes, gamma)
    return results


def cross_fit_splits_used(data: OffPolicyBatch, estimators, cross_fit_splits: int | None = None,
                          q_model: np.ndarray | None = None) -> int | None:
    """The random two-fold splits the Q of ``estimators`` cross-fitted on ``data`` is averaged over:
    ``cross_fit_splits`` when given, else the default of :func:`~mcrl.ope._estimators.prepare_estimators` (1 for
    the LSTD-Q of vector observations, else :func:`~mcrl.ope._estimators.default_cross_fit_splits`); None when no
    estimator is doubly robust or their Q is given (``q_model``, or a Q model of the observations that scored
    ``data``)."""
    if not set(estimators) & set(DOUBLY_ROBUST) or q_model is not None or data.step_values is not None:
        return None
    if cross_fit_splits is not None:
        return int(cross_fit_splits)
    if data.target_probs is None:
        return 1
    return default_cross_fit_splits(data.episodes.n_steps)


def logit_range(return_range, returns: np.ndarray) -> tuple[float, float]:
    """The ends of the logit scale of ``wis`` under ``t-jackknife``: ``return_range`` when given (checked), else the
    smallest and largest logged return (a weighted average of the returns cannot leave them)."""
    if return_range is not None:
        g_lo, g_hi, _ = return_bounds(return_range, returns)
        return g_lo, g_hi
    if len(returns) == 0:
        return math.nan, math.nan
    return float(returns.min()), float(returns.max())


SPLIT_VARIANCE_NOTE = ("the terms carry the variance of the mean of the random cross-fitting splits (the larger of "
                       "two estimates of it)")
"""The ``t-jackknife`` note of dr and wdr whose Q was cross-fitted over several splits (issue 17)."""


def jackknife_notes(name: str, leave_one_out: np.ndarray | None, n_episodes: int, g_lo: float, g_hi: float,
                    low: float, quantile_note: str, given_range: bool = False) -> list[str]:
    """What a ``t-jackknife`` interval was computed from (``quantile_note`` from :func:`jackknife_t_interval`), and
    why it is undefined when it is."""
    if n_episodes < 2:
        return ["fewer than 2 episodes: interval undefined"]
    if leave_one_out is None:
        out = [f"standard error from the influence values (s / sqrt(n)): the jackknife of {n_episodes:,} episodes "
               f"is past {JACKKNIFE_MAX_EPISODES:,} episodes or {JACKKNIFE_MAX_WORK:,} episode-steps"]
    else:
        out = [f"standard error from the jackknife ({n_episodes:,} leave-one-out estimates)"]
        if not np.isfinite(leave_one_out).all():
            out.append("an episode holds all the weight (the estimate without it is undefined): interval undefined")
    if name == "wis":
        source = "given" if given_range else "of the logged returns"
        out.append(f"interval on the logit scale of the return range [{g_lo:.6g}, {g_hi:.6g}] ({source})")
    elif not math.isfinite(low) and leave_one_out is not None and np.isfinite(leave_one_out).all():
        out.append("a per-episode term is not finite: interval undefined")
    return out + ([quantile_note] if quantile_note else [])


# ---------------------------------------------------------------------------------------------------------------
# Measured coverage (issue 17)
# ---------------------------------------------------------------------------------------------------------------

COVERAGE_LOGS = (
    "stick20 from uniform-behaviour Blackjack",
    "for a target nearer the behaviour (stick20 mixed half and half with uniform)",
    "on FrozenLake logs with rare successes (5% of 17-step episodes)",
    "on racetrack logs (22-step episodes over 9 actions, -1 per step)",
)
"""The logs of the coverage experiment, in the order of the values in :data:`MEASURED_COVERAGE`: the first names the
logs themselves, the others how the figures after the first differ."""
COVERAGE_SOURCE = "nominal 95%; bench/bench_coverage.py, docs/ope-estimators.md"
SWITCH_EPISODES = 36_496
SWITCH_REPETITIONS = 2000
"""The log size of issue 13's experiment at the ``auto`` switch and its seeded logs (stick20 only)."""
# Generated by `.venv/bin/python bench/bench_coverage.py --python-table`: t-jackknife and t from
# bench/results/coverage-4000.json (4,000 logs per size, all four logs), bootstrap-bca from coverage-small.json (1,000,
# the first three: the larger table skips the bootstrap), each made by the commands listed in it and in
# docs/benchmarks.md; plus the bootstrap-bca and t rows at the switch (SWITCH_EPISODES, from
# bench/results/coverage.json: `bench/bench_coverage.py --switch`, stick20 only, 2,000 logs).
# Per (method, estimator), per log size: coverage in % of the nominal-95% interval on each of COVERAGE_LOGS;
# COVERAGE_REPETITIONS: the seeded logs per size behind each method's figures.
MEASURED_COVERAGE: dict[tuple[str, str], dict[int, tuple[float, ...]]] = {
    ("t-jackknife", "ois"): {
        100: (95.9, 95.4, 98.0, 94.5), 200: (95.7, 95.6, 96.3, 94.8), 500: (95.2, 95.5, 94.6, 95.0),
        2000: (95.0, 95.9, 94.8, 94.9),
    },
    ("t-jackknife", "wis"): {
        100: (96.5, 96.0, 97.8, 94.9), 200: (95.8, 95.7, 96.5, 94.2), 500: (95.3, 95.2, 94.8, 94.7),
        2000: (95.6, 95.6, 94.8, 95.4),
    },
    ("t-jackknife", "pdis"): {
        100: (95.9, 95.4, 98.0, 95.0), 200: (95.7, 95.6, 96.3, 94.8), 500: (95.2, 95.5, 94.6, 95.9),
        2000: (95.0, 95.9, 94.8, 95.0),
    },
    ("t-jackknife", "wpdis"): {
        100: (94.4, 95.5, 97.8, 94.6), 200: (94.8, 95.5, 96.2, 94.7), 500: (95.0, 94.8, 94.5, 95.0),
        2000: (95.2, 95.4, 94.9, 95.4),
    },
    ("t-jackknife", "dr"): {
        100: (95.2, 95.5, 94.7, 95.7), 200: (95.7, 94.6, 96.2, 94.9), 500: (94.5, 95.1, 95.7, 94.6),
        2000: (95.4, 95.9, 95.4, 95.6),
    },
    ("t-jackknife", "wdr"): {
        100: (94.2, 95.4, 94.7, 95.7), 200: (94.9, 94.5, 96.2, 95.0), 500: (94.5, 95.1, 95.6, 94.7),
        2000: (95.4, 95.9, 95.5, 95.6),
    },
    ("bootstrap-bca", "ois"): {
        100: (91.6, 94.2, 89.4), 200: (92.8, 94.4, 91.2), 500: (94.9, 94.8, 92.5),
        2000: (94.2, 94.7, 93.0), 36496: (94.0,),
    },
    ("bootstrap-bca", "wis"): {
        100: (94.2, 95.0, 90.2), 200: (93.8, 94.2, 93.2), 500: (95.0, 95.0, 92.8),
        2000: (94.4, 94.8, 92.9), 36496: (95.2,),
    },
    ("bootstrap-bca", "pdis"): {
        100: (91.6, 94.2, 89.4), 200: (92.8, 94.4, 91.2), 500: (94.9, 94.8, 92.5),
        2000: (94.2, 94.7, 93.0), 36496: (94.0,),
    },
    ("bootstrap-bca", "wpdis"): {
        100: (92.5, 94.9, 90.8), 200: (93.3, 93.8, 92.0), 500: (93.9, 95.1, 92.7),
        2000: (94.1, 94.7, 93.0), 36496: (94.8,),
    },
    ("bootstrap-bca", "dr"): {
        100: (91.9, 94.5, 91.5), 200: (92.2, 95.0, 94.9), 500: (95.8, 95.2, 94.9),
        2000: (95.4, 95.6, 92.7), 36496: (95.3,),
    },
    ("bootstrap-bca", "wdr"): {
        100: (91.8, 94.0, 91.7), 200: (93.3, 94.6, 95.1), 500: (95.8, 95.4, 95.1),
        2000: (95.5, 95.5, 92.5), 36496: (95.3,),
    },
    ("t", "ois"): {
        100: (94.9, 94.8, 82.2, 92.8), 200: (95.1, 95.4, 86.3, 93.5), 500: (94.9, 95.4, 89.5, 94.4),
        2000: (95.0, 95.8, 92.2, 94.5), 36496: (94.5,),
    },
    ("t", "wis"): {
        100: (90.6, 94.4, 83.0, 92.7), 200: (92.3, 94.7, 87.2, 92.4), 500: (93.7, 94.9, 89.8, 93.5),
        2000: (94.9, 95.5, 92.2, 94.8), 36496: (95.5,),
    },
    ("t", "pdis"): {
        100: (94.9, 94.8, 82.2, 94.1), 200: (95.1, 95.4, 86.3, 93.9), 500: (94.9, 95.4, 89.5, 95.3),
        2000: (95.0, 95.8, 92.2, 94.9), 36496: (94.5,),
    },
    ("t", "wpdis"): {
        100: (92.5, 94.5, 82.7, 93.7), 200: (93.8, 94.9, 86.4, 94.0), 500: (94.4, 94.7, 89.8, 94.7),
        2000: (95.1, 95.3, 92.0, 95.0), 36496: (95.1,),
    },
    ("t", "dr"): {
        100: (94.5, 95.2, 93.4, 95.1), 200: (95.1, 94.3, 95.5, 94.7), 500: (94.4, 94.8, 95.1, 94.5),
        2000: (95.4, 95.9, 95.1, 95.5), 36496: (95.5,),
    },
    ("t", "wdr"): {
        100: (92.4, 94.5, 93.3, 95.0), 200: (93.7, 94.3, 95.2, 94.7), 500: (94.3, 95.0, 95.0, 94.5),
        2000: (95.3, 95.9, 95.1, 95.6), 36496: (95.5,),
    },
}
COVERAGE_REPETITIONS = {"t-jackknife": 4000, "bootstrap-bca": 1000, "t": 4000}


def coverage_note(estimator: str, method: str, n_episodes: int, confidence_level: float = 0.95) -> str | None:
    """What the coverage experiment measured for ``method`` on ``estimator`` near ``n_episodes``: one sentence for
    the notes, quoting every log kind of :data:`COVERAGE_LOGS` measured for the method at the size nearest the log's
    in ratio (:func:`nearest_measured_size`; each figure with its size where that is not the first kind's), e.g.
    "measured coverage: at 200 episodes this method covered 95.8% in our experiment (4,000 seeded logs of stick20
    ...; 95.7% for a target nearer the behaviour ...; nominal 95%; ...)"; None where nothing was measured (another
    method or estimator, or a level other than 95%)."""
    table = MEASURED_COVERAGE.get((method, estimator))
    if table is None or confidence_level != 0.95:
        return None
    n_kinds = max(len(row) for row in table.values())
    chosen = [nearest_measured_size(table, kind, n_episodes) for kind in range(n_kinds)]
    lead = chosen[0]
    others = []
    for kind, size in enumerate(chosen[1:], start=1):
        at = "" if size == lead else f" at {size:,} episodes"
        logs = "" if repetitions_at(method, size) == repetitions_at(method, lead) else (
            f" ({repetitions_at(method, size):,} seeded logs)")
        others.append(f"{table[size][kind]:.1f}%{at}{logs} {COVERAGE_LOGS[kind]}")
    detail = "; ".join([f"{repetitions_at(method, lead):,} seeded logs of {COVERAGE_LOGS[0]}", *others,
                        COVERAGE_SOURCE])
    return (f"measured coverage: at {lead:,} episodes this method covered {table[lead][0]:.1f}% in our experiment "
            f"({detail}){size_note(sorted(table), chosen, n_episodes)}")


def nearest_measured_size(table: dict[int, tuple[float, ...]], kind: int, n_episodes: int) -> int:
    """The log size measured for log kind ``kind`` (its index in :data:`COVERAGE_LOGS`) nearest ``n_episodes`` in
    ratio (``|log(size / n)|``); of two as near, the one where the method covered less, so no worse case is hidden."""
    sizes = [size for size, row in table.items() if len(row) > kind]
    n = max(n_episodes, 1)
    return min(sizes, key=lambda size: (abs(math.log(size / n)), table[size][kind]))


def repetitions_at(method: str, size: int) -> int:
    """The seeded logs behind ``method``'s coverage figures at log size ``size``."""
    return SWITCH_REPETITIONS if size == SWITCH_EPISODES else COVERAGE_REPETITIONS[method]


def size_note(sizes: list[int], chosen: list[int], n_episodes: int) -> str:
    """The end of :func:`coverage_note`: how the sizes quoted (``chosen``, of the measured ``sizes``) stand to the
    log's ``n_episodes`` ("" when every figure is at that size)."""
    if all(size == n_episodes for size in chosen):
        return ""
    if n_episodes < sizes[0]:
        return f"; this log's {n_episodes:,} episodes are fewer than the smallest log measured"
    if n_episodes > sizes[-1]:
        return f"; this log's {n_episodes:,} episodes are more than the largest log measured"
    return f"; each figure is at the size measured nearest (in ratio) to this log's {n_episodes:,} episodes"


def make_estimate(name: str, value: float, se: float, interval: tuple[float, float], ci: str, confidence_level: float,
                  prepared: PreparedEstimators, data: OffPolicyBatch, clipping: ClippingReport, notes: list[str],
                  gamma: float) -> Estimate:
    assumptions = estimator_assumptions(name, prepared, data, clipping) + [CI_ASSUMPTIONS[ci]]
    measured = coverage_note(name, ci, prepared.n_episodes, confidence_level)
    notes = [*notes, measured] if measured and not math.isnan(interval[0]) else list(notes)
    return Estimate(name, float(value), float(se), (float(interval[0]), float(interval[1])), ci, confidence_level,
                    prepared.n_episodes, float(gamma), tuple(assumptions), clipping, tuple(notes))


def evaluate(data: OffPolicyBatch, estimator: str = "wis", **options) -> Estimate:
    """:func:`evaluate_estimators` for one estimator."""
    return evaluate_estimators(data, (estimator,), **options)[estimator]


def same_logs(a: OffPolicyBatch, b: OffPolicyBatch) -> bool:
    if a.episodes is b.episodes:
        return True
    names = ("offsets", "state", "action", "reward", "behavior_logp")
    return all(np.array_equal(getattr(a.episodes, name), getattr(b.episodes, name)) for name in names)


def compare_targets(data_a: OffPolicyBatch, data_b: OffPolicyBatch, estimator: str = "wis", *,
                    ci: str = AUTO_CI, confidence_level: float = 0.95, gamma: float = 1.0,
                    clip: float | None = None, truncate: float | None = None, q_model_a: np.ndarray | None = None,
                    q_model_b: np.ndarray | None = None, n_resamples: int = DEFAULT_RESAMPLES,
                    seed: SeedLike | np.random.Generator = 0, cross_fit_splits: int | None = None,
                    return_range: tuple[float, float] | None = None) -> Comparison:
    """Two targets scored on the same logs: both estimates and a paired interval for ``a - b``.

    The paired bootstrap applies the same resampled episodes to both targets (``ci`` a bootstrap method); ``t`` uses
    the differences of the per-episode terms; ``t-jackknife`` leaves the same episode out of both targets (``wis``
    on the logit scale of ``return_range``, else of the logged returns); ``auto`` chooses among ``t-jackknife``,
    ``bootstrap-bca`` and ``t`` as :func:`evaluate_estimators` does. With cross-fitted Q models both use the same
    splits. ``seed`` feeds the streams :func:`evaluate_estimators` draws from (the Q splits from the generator's own
    stream, the resamples from its second child), so from the same seed ``a`` is the estimate
    ``evaluate_estimators`` gives for target ``a``, to the bit: one interval per estimate in a run.

    Args:
        data_a: the logs scored with target ``a`` (an :class:`~mcrl.ope.OffPolicyBatch`).
        data_b: the same logs scored with target ``b``; McrlInputError if the logs are not the same.
        estimator: one name of :data:`mcrl.ope._names.ESTIMATORS` (default ``"wis"``).
        ci: ``"auto"``, ``"bootstrap-bca"``, ``"bootstrap-percentile"``, ``"t"`` or ``"t-jackknife"`` (not
            ``bernstein`` or ``hcope``); McrlInputError otherwise.
        confidence_level: the intervals' level in (0, 1).
        gamma: discount in ``[0, 1]``.
        clip: as for :func:`mcrl.ope._estimators.estimate` (None: no clipping).
        truncate: as for :func:`mcrl.ope._estimators.estimate` (None: no truncation).
        q_model_a: float ``[n_states, n_actions]`` ``Q[s, a]`` of target ``a`` for dr / wdr, or None to cross-fit;
            give both Q models or neither (McrlInputError).
        q_model_b: the same for target ``b``.
        n_resamples: paired bootstrap resamples, an integer from 100 to ``MAX_RESAMPLES`` (default 2000).
        seed: an int, a SeedSequence or a Generator, as for :func:`evaluate_estimators`.
        cross_fit_splits: as for :func:`evaluate_estimators` (used only for dr / wdr without Q models).
        return_range: ``(g_lo, g_hi)`` bounds of an episode's return for ``t-jackknife``'s logit scale of wis, or None
            for the logged returns' extremes.

    Returns:
        A :class:`Comparison`: each target's estimate and the difference ``a - b`` with its standard error and paired
        interval.
    """
    (estimator,) = check_estimators((estimator,))
    confidence_level = check_confidence_level(confidence_level)
    n_resamples = check_resamples(n_resamples)
    ci, ci_notes = chosen_interval(check_ci(ci, (AUTO_CI, *BOOTSTRAP_METHODS, "t", JACKKNIFE_T)),
                                   data_a.episodes.n_steps, n_resamples, data_a.episodes.n_episodes)
    if not same_logs(data_a, data_b):
        raise McrlInputError("compare_targets needs both targets scored on the same logs")
    rng = as_generator(seed)
    _, bootstrap_rng = rng.spawn(2)  # evaluate_estimators's streams: its hcope child, then the bootstrap
    n = data_a.episodes.n_episodes
    if (q_model_a is None) != (q_model_b is None):
        raise McrlInputError("compare_targets needs a Q model for both targets or for neither")
    splits = None
    if estimator in DOUBLY_ROBUST and q_model_a is None:
        splits = random_splits(n, data_a.episodes.n_steps, rng, cross_fit_splits, fit_size(data_a))
    pair = [prepare_estimators(data, (estimator,), gamma=gamma, clip=clip, truncate=truncate, q_model=q,
                               splits=splits if q is None else None)
            for data, q in ((data_a, q_model_a), (data_b, q_model_b))]
    term_sets = [p.terms() for p in pair]
    values = [t.values[estimator] for t in term_sets]
    terms = [t.by_estimator[estimator] for t in term_sets]
    clippings = [clipping_report(clip, truncate, t.diagnostics, t.returns, data_a.episodes.n_steps)
                 for t in term_sets]
    used = pair[0].n_episodes
    if ci == JACKKNIFE_T:
        return jackknife_comparison(estimator, pair, (data_a, data_b), values, terms, clippings, ci_notes,
                                    confidence_level, gamma, return_range)
    if ci == "t":
        singles = [t_interval_of_mean(x, confidence_level) for x in terms]
        low, high, se = t_interval_of_mean(terms[0] - terms[1], confidence_level)
        estimates = [make_estimate(estimator, v, s[2], s[:2], ci, confidence_level, p, d, c, ci_notes, gamma)
                     for v, s, p, d, c in zip(values, singles, pair, (data_a, data_b), clippings, strict=True)]
        assumptions = (CI_ASSUMPTIONS["t"] + "; paired: the per-episode differences of the two targets' terms",)
        return Comparison(estimator, *estimates, values[0] - values[1], se, (low, high), ci, confidence_level, used,
                          assumptions, tuple(ci_notes))

    column = ESTIMATORS.index(estimator)
    a, b = bootstrap_estimates([p.main for p in pair], n_resamples, bootstrap_rng)[:, :, column]
    jackknife = None
    if ci == "bootstrap-bca" and uses_jackknife(n, data_a.episodes.n_steps):
        jack_a, jack_b = (jackknife_estimates(p.main)[:, column] for p in pair)
        jackknife = np.stack([jack_a, jack_b, jack_a - jack_b])
    theta = np.array([values[0], values[1], values[0] - values[1]])
    influence = [terms[0] - values[0], terms[1] - values[1], (terms[0] - values[0]) - (terms[1] - values[1])]
    boot = bootstrap_intervals(np.stack([a, b, a - b]), theta, influence, jackknife=jackknife, method=ci,
                               confidence_level=confidence_level)
    notes = [*ci_notes, f"{n_resamples} paired resamples"]
    if boot.acceleration:
        notes.append(f"BCa acceleration from the {boot.acceleration}")
    estimates = [make_estimate(estimator, values[j], boot.standard_error[j], (boot.low[j], boot.high[j]), ci,
                               confidence_level, pair[j], (data_a, data_b)[j], clippings[j], notes, gamma)
                 for j in (0, 1)]
    assumptions = (CI_ASSUMPTIONS[ci] + "; paired: every resample applies the same episodes to both targets",)
    return Comparison(estimator, *estimates, values[0] - values[1], float(boot.standard_error[2]),
                      (float(boot.low[2]), float(boot.high[2])), ci, confidence_level, used, assumptions, tuple(notes))


def jackknife_comparison(estimator: str, pair: list[PreparedEstimators], datas: tuple[OffPolicyBatch, OffPolicyBatch],
                         values: list[float], terms: list[np.ndarray], clippings: list[ClippingReport],
                         ci_notes: list[str], confidence_level: float, gamma: float,
                         return_range: tuple[float, float] | None = None) -> Comparison:
    """The paired ``t-jackknife`` comparison: the jackknife of ``a - b`` leaves the same episode out of both targets
    (influence values past the jackknife's size); each target's own interval as :func:`evaluate_estimators` gives
    (``return_range``: the ends of wis's logit scale, as there)."""
    n, n_steps = pair[0].n_episodes, datas[0].episodes.n_steps
    column = ESTIMATORS.index(estimator)
    rows = [None, None]
    if n >= 2 and uses_jackknife(n, n_steps):
        rows = [jackknife_estimates(p.main)[:, column] for p in pair]
    split_variance = [estimator in DOUBLY_ROBUST and p.split_variance for p in pair]
    estimates = []
    for j in (0, 1):
        g_lo, g_hi = logit_range(return_range, pair[j].terms().returns)
        low, high, se, quantile_note = jackknife_t_interval(estimator, values[j], terms[j], rows[j], g_lo, g_hi,
                                                            confidence_level, one_sign(datas[j].episodes.reward))
        notes = [*ci_notes, *jackknife_notes(estimator, rows[j], n, g_lo, g_hi, low, quantile_note,
                                             given_range=return_range is not None),
                 *([SPLIT_VARIANCE_NOTE] if split_variance[j] else [])]
        estimates.append(make_estimate(estimator, values[j], se, (low, high), JACKKNIFE_T, confidence_level, pair[j],
                                       datas[j], clippings[j], notes, gamma))
    difference_rows = None if rows[0] is None else rows[0] - rows[1]
    low, high, se, quantile_note = jackknife_t_interval("difference", values[0] - values[1], terms[0] - terms[1],
                                                        difference_rows, math.nan, math.nan, confidence_level)
    notes = [*ci_notes, *jackknife_notes("difference", difference_rows, n, math.nan, math.nan, low, quantile_note),
             *([SPLIT_VARIANCE_NOTE] if any(split_variance) else [])]
    assumptions = (CI_ASSUMPTIONS[JACKKNIFE_T] + "; paired: each leave-one-out estimate leaves the same episode out "
                   "of both targets (the difference on its own scale, not the logit)",)
    return Comparison(estimator, *estimates, values[0] - values[1], se, (low, high), JACKKNIFE_T, confidence_level, n,
                      assumptions, tuple(notes))
