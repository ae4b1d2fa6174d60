"""Convergence diagnostics of a Monte Carlo run: is the reported mean settled, and did the run explore enough?

Monte Carlo is unbiased but noisy, and a run can fail silently: the learning curve still drifting, pairs never
tried, episodes cut at the step limit. These are small pure functions over arrays; :func:`convergence_report`
combines them into a :class:`ConvergenceReport` whose ``warnings`` say which thresholds were crossed. See
docs/convergence.md for what each diagnostic means and what to do when it fires.

For a series ``x_1..x_n`` with mean ``mu`` and autocovariances ``gamma_k`` the variance of the sample mean is
``Var(x_bar) ~ sigma^2_LR / n`` with the long-run variance (the spectral density at frequency 0, times ``2 pi``)

    sigma^2_LR = gamma_0 + 2 sum_{k>=1} gamma_k = gamma_0 * tau,      tau = 1 + 2 sum_{k>=1} rho_k,

so that the effective sample size is ``ESS = n / tau`` and the Monte Carlo standard error is
``MCSE = sqrt(sigma^2_LR / n)``. Two estimators of ``sigma^2_LR`` are given: Geyer's (1992) initial monotone
sequence over the FFT autocorrelations (:func:`integrated_autocorrelation_time`), and non-overlapping batch means
(:func:`batch_means_standard_error`, Flegal & Jones 2010). A control run's learning curve (the mean return of each
round of episodes) is already a batch-means series, one batch per round.

References: C. J. Geyer (1992), Practical Markov chain Monte Carlo, *Statistical Science* 7(4); J. Geweke (1992),
Evaluating the accuracy of sampling-based approaches to the calculation of posterior moments, *Bayesian
Statistics 4*; J. M. Flegal & G. L. Jones (2010), Batch means and spectral variance estimators in MCMC, *Annals
of Statistics* 38(2); T. F. Chan, G. H. Golub & R. J. LeVeque (1979), Updating formulae and a pairwise algorithm
for computing sample variances.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, histogram_quantiles, normal_interval, t_interval

GEWEKE_Z_MAX = 2.0
"""Warn when ``|z| > 2``: the first and last parts of the learning curve have different means."""
ESS_MIN = 100.0
"""Warn when the effective sample size of the mean return is below 100 episodes."""
RARE_VISITS = 10
"""A valid pair tried at least once but fewer than 10 times is *rarely tried*."""
GEWEKE_FIRST, GEWEKE_LAST = 0.1, 0.5
"""Geweke's default segments: the first 10% and the last 50% of the series."""
GEWEKE_MIN_SEGMENT = 5
"""A series' Geweke z needs at least this many points in each segment (else NaN)."""
BURN_IN_SHARE = 0.5
"""The first ``floor(0.5 K)`` of ``K`` rounds are burn-in: the rounds played before the learner settled. The Geweke
warning and the post-burn-in mean are computed on the rounds after them."""
VARIANCE_WINDOW_SHARE = 0.25
"""The return variance of a pair over the last quarter of a run's episodes is compared with its variance over the
episodes before them."""
VARIANCE_CHANGE = 0.1
"""A pair's return variance is *still changing* when it moved by more than 10% over that window."""


# ---------------------------------------------------------------------------------------------------------------
# Autocorrelation, ESS and standard errors of a correlated series


def as_series(x, what: str = "series") -> np.ndarray:
    """``x`` as a 1-D float64 array of finite numbers; McrlInputError otherwise."""
    try:
        x = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise McrlInputError(f"{what}: expected numbers") from None
    if x.ndim != 1:
        raise McrlInputError(f"{what}: expected a 1-D array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise McrlInputError(f"{what}: value {int(np.flatnonzero(~np.isfinite(x))[0])} is not finite")
    return x


def autocovariance(x) -> np.ndarray:
    """float64 ``[n]``: ``gamma_k = (1/n) sum_{t<n-k} (x_t - x_bar)(x_{t+k} - x_bar)`` for ``k = 0..n-1``, by FFT.

    The ``1/n`` (not ``1/(n-k)``) estimator, whose sequence is positive semi-definite (Geyer 1992, section 3.3).
    A constant series has ``gamma = 0`` exactly (its mean's rounding is not taken for a fluctuation).
    """
    scaled, scale = scaled_deviations(as_series(x))
    with np.errstate(over="ignore"):  # inf where gamma is beyond float64 (|x| near 1e154 and above)
        return scaled_autocovariance(scaled) * scale * scale


def scaled_deviations(x: np.ndarray) -> tuple[np.ndarray, float]:
    """``((x - x_bar) / c, c)`` with ``c`` the largest ``|x - x_bar|`` (``c = 0`` and zeros for a constant or empty
    series): the autocorrelations of series near float64's largest numbers are computed without overflow."""
    if len(x) == 0 or x.min() == x.max():
        return np.zeros(len(x)), 0.0
    top = float(np.abs(x).max())
    deviations = x / top - np.mean(x / top)
    scale = float(np.abs(deviations).max())
    return deviations / scale, scale * top


def scaled_autocovariance(deviations: np.ndarray) -> np.ndarray:
    """:func:`autocovariance` of a centred series, by an FFT of length ``>= 2n - 1`` with factors 2, 3 and 5 only
    (a power of two could be 1.9x longer: 21 bytes of work per byte of series)."""
    n = len(deviations)
    if n == 0:
        return np.zeros(0)
    size = smooth_size(2 * n - 1)
    spectrum = np.fft.rfft(deviations, size)
    return np.fft.irfft(spectrum * np.conj(spectrum), size)[:n] / n


def smooth_size(n: int) -> int:
    """The smallest ``2^a 3^b 5^c >= n`` (an FFT length pocketfft computes at full speed)."""
    best = 1 << max(n - 1, 0).bit_length()
    power5 = 1
    while power5 < best:
        power35 = power5
        while power35 < best:
            size = power35 << max(0, (n - 1) // power35).bit_length()  # the least power35 * 2^a >= n
            best = min(best, size)
            power35 *= 3
        power5 *= 5
    return best


def integrated_autocorrelation_time(x) -> float:
    """``tau = 1 + 2 sum_{k>=1} rho_k``, by Geyer's (1992) initial monotone sequence estimator.

    With ``rho_k = gamma_k / gamma_0`` (:func:`autocovariance`), the pair sums ``Gamma_m = rho_{2m} + rho_{2m+1}``
    of a reversible chain are positive and decreasing. The sum stops before the first ``Gamma_m < 0`` (initial
    positive sequence) and each ``Gamma_m`` is lowered to ``min(Gamma_m, Gamma_{m-1})`` (initial monotone
    sequence); then ``tau = -1 + 2 sum_m Gamma_m``. As in ArviZ and Stan, ``tau`` is kept at least
    ``1 / log10(n)``, so an antithetic series has ``ESS <= n log10(n)``. A constant series has ``tau = 1``
    (its mean has no Monte Carlo error).

    Args:
        x: float ``[n]`` with ``n >= 2``.
    """
    return scaled_spread(x)[2]


def scaled_spread(x) -> tuple[float, float, float]:
    """``(gamma_0 / c^2, c, tau)`` of a series of ``n >= 2`` points, from one FFT (``c`` as in
    :func:`scaled_deviations`, ``tau`` as in :func:`integrated_autocorrelation_time`): what the ESS, the long-run
    variance and the standard error are made of."""
    x = as_series(x)
    n = len(x)
    if n < 2:
        raise McrlInputError(f"autocorrelation time: needs at least 2 points, got {n}")
    deviations, scale = scaled_deviations(x)
    gamma = scaled_autocovariance(deviations)
    if gamma[0] <= 0.0:
        return float(gamma[0]), scale, 1.0
    rho = gamma / gamma[0]
    n_pairs = n // 2
    pairs = rho[0:2 * n_pairs:2] + rho[1:2 * n_pairs:2]
    negative = np.flatnonzero(pairs < 0.0)
    positive = pairs[:negative[0]] if len(negative) else pairs
    monotone = np.minimum.accumulate(positive)
    tau = -1.0 + 2.0 * float(monotone.sum())
    return float(gamma[0]), scale, max(tau, 1.0 / math.log10(n))


def effective_sample_size(x) -> float:
    """``ESS = n / tau`` of a correlated series (Geyer 1992; ``tau`` from :func:`integrated_autocorrelation_time`).

    For an AR(1) series ``x_t = phi x_{t-1} + e_t`` it is ``n (1 - phi) / (1 + phi)``; ``n`` for independent draws.

    Args:
        x: float ``[n]``, ``n >= 2``, in time order.
    """
    x = as_series(x)
    return len(x) / integrated_autocorrelation_time(x)


def long_run_variance(x) -> float:
    """``sigma^2_LR = gamma_0 * tau``, the spectral density at frequency 0 times ``2 pi`` (Geyer 1992).

    Args:
        x: float ``[n]``, ``n >= 2``, in time order.
    """
    gamma0, scale, tau = scaled_spread(x)
    return gamma0 * scale * scale * tau  # inf where it is beyond float64


def monte_carlo_standard_error(x) -> float:
    """The standard error of the mean of a correlated series: ``MCSE = sqrt(gamma_0 * tau / n) = sqrt(gamma_0 / ESS)``.

    Args:
        x: float ``[n]``, ``n >= 2``, in time order.
    """
    x = as_series(x)
    gamma0, scale, tau = scaled_spread(x)
    return scale * math.sqrt(gamma0 * tau / len(x))


def default_batch_count(n: int) -> int:
    """``floor(sqrt(n))`` batches (of about ``sqrt(n)`` points each, Flegal & Jones 2010)."""
    return math.isqrt(n)


def batch_means(x, n_batches: int) -> np.ndarray:
    """float64 ``[n_batches]``: the means of ``n_batches`` consecutive batches of ``b = n // n_batches`` points.

    The first ``n - n_batches * b`` points (the oldest, most likely still in a transient) are left out.
    """
    x = as_series(x)
    if not 2 <= n_batches <= len(x):
        raise McrlInputError(f"batch means: n_batches must be in 2..{len(x)} (the series length), got {n_batches}")
    b = len(x) // n_batches
    return x[len(x) - n_batches * b:].reshape(n_batches, b).mean(axis=1)


def standard_error_from_batch_means(means, sizes=None) -> float:
    """The standard error of the overall mean from batch means ``y_j`` of batches of ``n_j`` points.

    ``SE^2 = sum_j n_j (y_j - y_bar)^2 / ((a - 1) N)`` with ``N = sum_j n_j`` and ``y_bar = sum_j n_j y_j / N``:
    each batch mean has variance ``~ sigma^2_LR / n_j``, so ``sum_j n_j (y_j - y_bar)^2 / (a - 1)`` estimates
    ``sigma^2_LR``. With equal sizes this is ``sum_j (y_j - y_bar)^2 / (a (a - 1))``.

    Args:
        means: float ``[a]``, ``a >= 2``.
        sizes: float or int ``[a]`` (> 0), or None for equal batches.
    """
    means = as_series(means, "batch means")
    a = len(means)
    if a < 2:
        raise McrlInputError(f"batch means: need at least 2 batches, got {a}")
    sizes = np.ones(a) if sizes is None else np.asarray(sizes, dtype=np.float64)
    if sizes.shape != means.shape or not (sizes > 0).all():
        raise McrlInputError(f"batch means: sizes must be {a} positive counts, got shape {sizes.shape}")
    total = sizes.sum()
    grand_mean = float(sizes @ means) / total
    return math.sqrt(float(sizes @ (means - grand_mean) ** 2) / ((a - 1) * total))


def batch_means_standard_error(x, n_batches: int | None = None) -> float:
    """The Monte Carlo standard error of the mean of a correlated series by non-overlapping batch means.

    ``SE^2 = sum_j (y_j - y_bar)^2 / (a (a - 1))`` over the means ``y_j`` of ``a`` batches of ``b = n // a``
    consecutive points (:func:`batch_means`); consistent when ``a`` and ``b`` both grow (Flegal & Jones 2010).

    Args:
        x: float ``[n]`` in time order, ``n >= 4`` with the default ``a = floor(sqrt(n))``.
        n_batches: ``a``, or None for ``floor(sqrt(n))``.
    """
    x = as_series(x)
    n_batches = default_batch_count(len(x)) if n_batches is None else check_positive_int(n_batches, "n_batches")
    return standard_error_from_batch_means(batch_means(x, n_batches))


# ---------------------------------------------------------------------------------------------------------------
# Geweke


def geweke_segments(n: int, first: float = GEWEKE_FIRST, last: float = GEWEKE_LAST) -> tuple[int, int]:
    """``(n_A, n_B)``: the lengths of the first ``floor(first n)`` and the last ``floor(last n)`` points."""
    if not (0.0 < first < 1.0 and 0.0 < last < 1.0 and first + last <= 1.0):
        raise McrlInputError(f"geweke: first and last must be in (0, 1) with first + last <= 1, got {first}, {last}")
    return int(math.floor(first * n)), int(math.floor(last * n))


def geweke_z(x, first: float = GEWEKE_FIRST, last: float = GEWEKE_LAST) -> float:
    """Geweke's (1992) convergence z-score of a series: do its first and last parts have the same mean?

    ``z = (x_bar_A - x_bar_B) / sqrt(S_A(0) / n_A + S_B(0) / n_B)`` with ``A`` the first ``floor(first n)`` and
    ``B`` the last ``floor(last n)`` points, and ``S(0)`` each segment's spectral density at zero (times ``2 pi``),
    i.e. its long-run variance, estimated by Geyer's initial monotone sequence (:func:`long_run_variance`). For a
    stationary series ``z`` is approximately standard normal when segment ``A`` holds about 40 effective draws
    or more; with 10 or fewer ``|z| > 2`` is 2.5 to 7 times as frequent (``bench/bench_geweke.py``).

    Args:
        x: float ``[n]`` in time order.
        first, last: the shares of the two segments (``first + last <= 1``).

    Returns:
        ``z``; NaN when a segment has fewer than ``GEWEKE_MIN_SEGMENT`` points, or both are constant.
    """
    x = as_series(x)
    n_a, n_b = geweke_segments(len(x), first, last)
    if min(n_a, n_b) < GEWEKE_MIN_SEGMENT:
        return math.nan
    top = float(np.abs(x).max())
    x = x / top if top > 0.0 else x  # z does not change with the scale; near float64's largest it stays finite
    a, b = x[:n_a], x[len(x) - n_b:]
    variance = long_run_variance(a) / n_a + long_run_variance(b) / n_b
    if variance == 0.0:  # both segments constant: their means, rounded, could differ in the last bit
        return _z(float(a[0] - b[0]), variance)
    return _z(a.mean() - b.mean(), variance)


def geweke_z_of_batches(means, sizes, variances=None, first: float = GEWEKE_FIRST,
                        last: float = GEWEKE_LAST) -> float:
    """Geweke's z on a batch-means series (a learning curve: one mean per round of ``n_k`` episodes).

    ``z = (y_A - y_B) / sqrt(V_A + V_B)`` with ``y_A = sum_{k in A} n_k y_k / N_A`` over the first
    ``max(1, floor(first K))`` batches (likewise ``B``, the last ``max(1, floor(last K))``). The batches are
    taken as independent (the batch-means assumption). ``V`` comes from

    * the within-batch variances ``s_k^2`` when given: ``V_A = sum_{k in A} n_k s_k^2 / N_A^2`` (episodes of a
      round independent: exact for prediction, close for control within a round);
    * otherwise the spread of the last segment's batch means: ``sigma^2 = sum_{k in B} n_k (y_k - y_B)^2 /
      (K_B - 1)`` estimates the per-episode long-run variance (under the null hypothesis that the series is
      stationary), ``V_A = sigma^2 / N_A``, ``V_B = sigma^2 / N_B``; this needs ``K_B >= 2``.

    Args:
        means: float ``[K]``, ``K >= 2``; sizes: positive ``[K]``; variances: float ``[K]`` or None.

    Returns:
        ``z``, or NaN when it cannot be computed (too few batches, zero variance).
    """
    means = as_series(means, "batch means")
    sizes = as_series(sizes, "batch sizes")
    k = len(means)
    if sizes.shape != means.shape or not (sizes > 0).all():
        raise McrlInputError(f"geweke: sizes must be {k} positive counts, got shape {sizes.shape}")
    n_a, n_b = geweke_segments(k, first, last)
    n_a, n_b = max(1, n_a), max(1, n_b)
    if k < 2 or n_a + n_b > k:
        return math.nan
    seg_a, seg_b = slice(0, n_a), slice(k - n_b, k)
    total_a, total_b = sizes[seg_a].sum(), sizes[seg_b].sum()
    y_a, y_b = sizes[seg_a] @ means[seg_a] / total_a, sizes[seg_b] @ means[seg_b] / total_b
    if variances is not None:
        variances = as_series(variances, "batch variances")
        if variances.shape != means.shape or (variances < 0).any():
            raise McrlInputError(f"geweke: variances must be {k} numbers >= 0, got shape {variances.shape}")
        variance = sizes[seg_a] @ variances[seg_a] / total_a ** 2 + sizes[seg_b] @ variances[seg_b] / total_b ** 2
    else:
        if n_b < 2:
            return math.nan
        sigma2 = sizes[seg_b] @ (means[seg_b] - y_b) ** 2 / (n_b - 1)
        variance = sigma2 / total_a + sigma2 / total_b
    return _z(y_a - y_b, float(variance))


def _z(difference: float, variance: float) -> float:
    if variance > 0.0:
        return float(difference) / math.sqrt(variance)
    return math.nan if difference == 0.0 else math.copysign(math.inf, difference)


# ---------------------------------------------------------------------------------------------------------------
# Per-state return variance over time (streaming moments)


def moments_of(keys, values, n_keys: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-key ``(count, mean, M2)`` of ``values`` grouped by ``keys``, ``M2 = sum (v - mean)^2``; each ``[n_keys]``."""
    keys = np.asarray(keys, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64)
    if keys.shape != values.shape or keys.ndim != 1:
        raise McrlInputError(f"moments: keys {keys.shape} and values {values.shape} must be 1-D of one length")
    if len(keys) and (keys.min() < 0 or keys.max() >= n_keys):
        raise McrlInputError(f"moments: keys must lie in 0..{n_keys - 1}")
    count = np.bincount(keys, minlength=n_keys).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, np.bincount(keys, values, minlength=n_keys) / count, 0.0)
    m2 = np.bincount(keys, (values - mean[keys]) ** 2, minlength=n_keys)
    return count, mean, m2


def merge_moments(a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chan, Golub & LeVeque's (1979) pairwise update: the ``(count, mean, M2)`` of the union of two groups.

    ``n = n_a + n_b``, ``mean = mean_a + delta n_b / n``, ``M2 = M2_a + M2_b + delta^2 n_a n_b / n`` with
    ``delta = mean_b - mean_a``; Welford's update is the case ``n_b = 1``.
    """
    (n_a, mean_a, m2_a), (n_b, mean_b, m2_b) = a, b
    n = n_a + n_b
    delta = mean_b - mean_a
    with np.errstate(invalid="ignore", divide="ignore"):
        share_b = np.where(n > 0, n_b / np.where(n > 0, n, 1.0), 0.0)
    return n, mean_a + delta * share_b, m2_a + m2_b + delta ** 2 * n_a * share_b


def return_variance_over_time(keys, returns, n_keys: int, checkpoints) -> np.ndarray:
    """float64 ``[len(checkpoints), n_keys]``: each key's sample variance of the returns seen up to each checkpoint.

    Entry ``[c, s]`` is ``M2_s / (count_s - 1)`` over the first ``checkpoints[c]`` returns (NaN with fewer than 2),
    accumulated chunk by chunk with :func:`merge_moments`, so memory is ``O(n_keys)`` besides the output. A
    variance that keeps growing with the checkpoints suggests infinite variance (Sutton & Barto Example 5.5).

    Args:
        keys: int ``[n]`` (a state, or ``s * n_actions + a``) in the order the returns were observed.
        returns: float ``[n]``.
        n_keys: the number of keys.
        checkpoints: increasing ints in ``0..n``.
    """
    keys = np.asarray(keys, dtype=np.int64)
    checkpoints = np.asarray(checkpoints, dtype=np.int64)
    if checkpoints.ndim != 1 or (np.diff(checkpoints) < 0).any() or (len(checkpoints) and (
            checkpoints[0] < 0 or checkpoints[-1] > len(keys))):
        raise McrlInputError(f"checkpoints must be increasing positions in 0..{len(keys)}")
    returns = np.asarray(returns, dtype=np.float64)
    state = (np.zeros(n_keys), np.zeros(n_keys), np.zeros(n_keys))
    out = np.empty((len(checkpoints), n_keys))
    done = 0
    for c, stop in enumerate(checkpoints):
        state = merge_moments(state, moments_of(keys[done:stop], returns[done:stop], n_keys))
        done = stop
        count, _, m2 = state
        with np.errstate(invalid="ignore", divide="ignore"):
            out[c] = np.where(count >= 2, m2 / (count - 1), np.nan)
    return out


def variance_from_moments(moments, weighted: bool = False) -> np.ndarray:
    """float64 ``[...]``: the return variance of each pair from its moments ``[..., 3]``.

    First-visit returns, moments ``(n, S1, S2) = (count, sum G, sum G^2)``: the sample variance
    ``s^2 = (S2 - S1^2 / n) / (n - 1)``, NaN for ``n < 2``. Weighted returns (off-policy control), moments
    ``(W, S1, S2) = (sum W, sum W G, sum W G^2)``: ``sigma_w^2 = S2 / W - (S1 / W)^2``, the variance of the returns
    under the importance-weighted empirical distribution, i.e. an estimate of the variance of the return the
    greedy target policy would see from the pair (not the variance of the estimate); NaN for ``W = 0``.
    Rounding below 0 is clipped to 0.

    Args:
        moments: float ``[..., 3]``; McrlInputError unless the last axis has 3 entries.
        weighted: False for first-visit moments ``(n, S1, S2)``, True for weighted ones ``(W, S1, S2)``.
    """
    moments = np.asarray(moments, dtype=np.float64)
    if moments.ndim < 1 or moments.shape[-1] != 3:
        raise McrlInputError(f"return moments: the last axis must hold (count, sum, sum of squares), got shape "
                             f"{moments.shape}")
    n, s1, s2 = moments[..., 0], moments[..., 1], moments[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        if weighted:
            variance = np.where(n > 0, s2 / n - (s1 / n) ** 2, np.nan)
        else:
            variance = np.where(n >= 2, (s2 - s1 * s1 / n) / (n - 1), np.nan)
    return np.where(np.isnan(variance), np.nan, np.maximum(variance, 0.0))


@dataclass(frozen=True)
class ReturnVarianceTrend:
    """How the per-pair return variances moved over a run: the returns of its last quarter of episodes against
    those before them.

    Attributes:
        n_snapshots: snapshots recorded.
        reference_episodes, last_episodes: episodes played at the snapshot that splits the run (the last one at or
            before 75 % of its episodes; the first when none is) and at its end: ``v_ref`` is the variance of the
            returns up to the first, ``v_last`` of the returns between the two (differences of the moments).
        n_pairs_compared: pairs with a variance in both windows (first-visit: at least ``min_count`` returns in
            each; weighted: a positive weight in each).
        n_changing: of those, the pairs whose variance moved by more than :data:`VARIANCE_CHANGE`.
        median_relative_change: the median over the pairs compared of ``|v_last - v_ref| / max(v_last, v_ref)``
            (0 when both are 0); NaN when no pair is compared.
        weighted: whether the moments are importance-weighted (see :func:`variance_from_moments`).
    """

    n_snapshots: int
    reference_episodes: int | None
    last_episodes: int | None
    n_pairs_compared: int
    n_changing: int
    median_relative_change: float
    weighted: bool = False


def relative_change(before, after) -> np.ndarray:
    """``|after - before| / max(|after|, |before|)``, 0 where both are 0."""
    before, after = np.asarray(before, np.float64), np.asarray(after, np.float64)
    scale = np.maximum(np.abs(after), np.abs(before))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(scale > 0, np.abs(after - before) / np.where(scale > 0, scale, 1.0), 0.0)


def return_variance_trend(moments, episodes, *, weighted: bool = False,
                          min_count: int = RARE_VISITS) -> ReturnVarianceTrend:
    """The :class:`ReturnVarianceTrend` of per-pair moments recorded over a run.

    Args:
        moments: float ``[C, n_obs, n_actions, 3]`` (any number of pair axes), oldest first
            (``pair_return_moments`` of a control run).
        episodes: int ``[C]``, the episodes played at each snapshot (``checkpoint_episodes``).
        weighted: moments of importance-weighted returns (off-policy control).
        min_count: first-visit pairs need this many returns at the reference snapshot to be compared.
    """
    moments = np.asarray(moments, dtype=np.float64)
    episodes = np.asarray(episodes)
    if moments.ndim < 2 or moments.shape[-1] != 3 or episodes.shape != moments.shape[:1]:
        raise McrlInputError(f"return moments: expected [C, ..., 3] with C episode counts, got {moments.shape} and "
                             f"{episodes.shape}")
    n = len(moments)
    if n < 2:
        return ReturnVarianceTrend(n, None, int(episodes[-1]) if n else None, 0, 0, math.nan, weighted)
    split = np.flatnonzero(episodes[:-1] <= (1.0 - VARIANCE_WINDOW_SHARE) * episodes[-1])
    k = int(split[-1]) if split.size else 0
    since = moments[-1] - moments[k]  # the moments are sums: the returns after snapshot k
    before = variance_from_moments(moments[k], weighted)
    after = variance_from_moments(since, weighted)
    if weighted:
        enough = (moments[k, ..., 0] > 0) & (since[..., 0] > 0)
    else:
        enough = (moments[k, ..., 0] >= max(min_count, 2)) & (since[..., 0] >= max(min_count, 2))
    compared = enough & np.isfinite(before) & np.isfinite(after)
    change = relative_change(before[compared], after[compared])
    median = float(np.median(change)) if change.size else math.nan
    return ReturnVarianceTrend(n, int(episodes[k]), int(episodes[-1]), int(compared.sum()),
                               int((change > VARIANCE_CHANGE).sum()), median, weighted)


def most_visited_pairs(counts, k: int = 6) -> np.ndarray:
    """int ``[min(k, pairs with count > 0), 2]``: the ``(state, action)`` pairs with the largest counts, most first
    (ties to the lowest flat index)."""
    counts = np.asarray(counts, dtype=np.float64)
    if counts.ndim != 2:
        raise McrlInputError(f"most visited pairs: expected [n_obs, n_actions] counts, got shape {counts.shape}")
    flat = counts.ravel()
    order = np.argsort(-flat, kind="stable")[:k]
    order = order[flat[order] > 0]
    return np.stack(np.unravel_index(order, counts.shape), axis=1)


# ---------------------------------------------------------------------------------------------------------------
# Coverage and episode lengths


@dataclass(frozen=True)
class Coverage:
    """How well a run tried the valid state-action pairs (or states, for a state-value table).

    Attributes:
        n_valid: pairs that count (the valid mask's, else those of the states visited at least once).
        n_never: valid pairs never tried (0 visits).
        n_rare: valid pairs tried at least once but fewer than ``rare_visits`` times.
        never_fraction, rare_fraction: ``n_never / n_valid``, ``n_rare / n_valid`` (NaN if ``n_valid`` is 0).
        min_visits: the fewest visits of a valid pair (None if there are none).
        rare_visits: the threshold.
        entries: what is counted: ``"pairs"``, or ``"states"`` for a state-value table.
    """

    n_valid: int
    n_never: int
    n_rare: int
    never_fraction: float
    rare_fraction: float
    min_visits: int | None
    rare_visits: int = RARE_VISITS
    entries: str = "pairs"


def default_valid_pairs(visits) -> np.ndarray:
    """bool like ``visits``: every pair of the states visited at least once (a visited state is reachable and all
    its actions are legal); for a ``[n_states]`` table, the visited states."""
    visits = np.asarray(visits)
    if visits.ndim == 1:
        return visits > 0
    return np.broadcast_to((visits.sum(axis=1) > 0)[:, None], visits.shape).copy()


def state_action_coverage(visits, valid_pairs=None, rare_visits: int = RARE_VISITS) -> Coverage:
    """Counts and shares of the valid pairs never tried and rarely tried (``1 <= visits < rare_visits``).

    Args:
        visits: int ``[n_states, n_actions]`` (or ``[n_states]``), how many returns updated each entry.
        valid_pairs: bool of the same shape, True where the pair can be tried (the env's mask of reachable
            states and legal actions); None for every pair of the states visited at least once.
        rare_visits: the rarely-tried threshold (default 10).
    """
    visits = np.asarray(visits)
    if visits.ndim not in (1, 2) or not np.issubdtype(visits.dtype, np.number) or (visits < 0).any():
        raise McrlInputError(f"coverage: visits must be counts >= 0 of shape [n_states(, n_actions)], got "
                             f"{visits.dtype} {visits.shape}")
    valid = default_valid_pairs(visits) if valid_pairs is None else np.asarray(valid_pairs)
    if valid.shape != visits.shape or valid.dtype != np.bool_:
        raise McrlInputError(f"coverage: valid pairs must be a bool mask of shape {visits.shape}, got "
                             f"{valid.dtype} {valid.shape}")
    counts = visits[valid]
    n_valid = int(counts.size)
    n_never = int((counts == 0).sum())
    n_rare = int(((counts > 0) & (counts < rare_visits)).sum())
    return Coverage(n_valid, n_never, n_rare, _share(n_never, n_valid), _share(n_rare, n_valid),
                    int(counts.min()) if n_valid else None, int(rare_visits), "states" if visits.ndim == 1 else "pairs")


def _share(k: int, n: int) -> float:
    return k / n if n else math.nan


@dataclass(frozen=True)
class LengthSummary:
    """The distribution of episode lengths (steps per episode).

    Attributes:
        n_episodes: episodes summarised.
        mean: mean length.
        quantiles: ``{"50%": L, "90%": L, "99%": L}`` (``inverted_cdf`` quantiles: the smallest length whose share
            of episodes at or below it reaches the level), empty when only per-round means are known.
        max: the longest episode (None when unknown).
        n_at_limit: episodes that hit the step limit (truncated).
        share_at_limit: ``n_at_limit / n_episodes``.
    """

    n_episodes: int
    mean: float
    quantiles: dict[str, int] = field(default_factory=dict)
    max: int | None = None
    n_at_limit: int = 0
    share_at_limit: float = 0.0


def episode_length_summary(lengths=None, *, histogram=None, max_steps: int | None = None,
                           n_truncated: int | None = None, overflow: bool = False, max_length: int | None = None,
                           mean: float | None = None) -> LengthSummary:
    """Quantiles, mean, max and the share at the step limit of episode lengths, from the lengths or their histogram.

    Args:
        lengths: int ``[n_episodes]``; or
        histogram: int ``[H + 1]``, ``histogram[L]`` episodes of length ``L``; with ``overflow`` its last bin
            ``histogram[H]`` counts every episode longer than ``H - 1`` (a control run's ``length_histogram``),
            and a quantile falling in it is reported as ``H``, read "at least ``H``".
        max_steps: episodes of exactly this length count as cut at the limit (when ``n_truncated`` is not given).
        n_truncated: the number of truncated episodes, when the run counted them (authoritative: an episode that
            ends at the limit by terminating is not truncated).
        max_length, mean: the longest episode and the mean length when known exactly (needed with an overflow bin
            in use; otherwise computed from the histogram).
    """
    if (lengths is None) == (histogram is None):
        raise McrlInputError("episode lengths: give either lengths or a histogram")
    if lengths is not None:
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or not np.issubdtype(lengths.dtype, np.integer) or (lengths < 0).any():
            raise McrlInputError(f"episode lengths must be 1-D integers >= 0, got {lengths.dtype} {lengths.shape}")
        histogram = np.bincount(lengths) if len(lengths) else np.zeros(1, np.int64)
    histogram = np.asarray(histogram)
    if histogram.ndim != 1 or not np.issubdtype(histogram.dtype, np.integer) or (histogram < 0).any():
        raise McrlInputError(f"length histogram must be 1-D counts >= 0, got {histogram.dtype} {histogram.shape}")
    n = int(histogram.sum())
    if n == 0:
        raise McrlInputError("episode lengths: no episodes")
    steps = np.arange(len(histogram))
    quantiles = histogram_quantiles(histogram)
    if n_truncated is None:
        in_bins = max_steps is not None and max_steps < len(histogram) - (1 if overflow else 0)
        n_truncated = int(histogram[max_steps]) if in_bins else 0
    longest = int(np.flatnonzero(histogram)[-1]) if max_length is None else int(max_length)
    average = float(steps @ histogram) / n if mean is None else float(mean)
    return LengthSummary(n, average, quantiles, longest, int(n_truncated), n_truncated / n)


def length_summary_from_rounds(mean_length, counts, n_truncated) -> LengthSummary:
    """The :class:`LengthSummary` a run's per-round metrics allow: the mean and the share cut at the limit."""
    mean_length = as_series(mean_length, "mean_length")
    counts = np.asarray(counts, dtype=np.float64)
    n_truncated = np.asarray(n_truncated, dtype=np.float64)
    n = float(counts.sum())
    if n <= 0:
        raise McrlInputError("episode lengths: no episodes")
    total_truncated = int(round(float(n_truncated.sum())))
    return LengthSummary(int(round(n)), float(counts @ mean_length) / n, {}, None, total_truncated,
                         total_truncated / n)


# ---------------------------------------------------------------------------------------------------------------
# The report


@dataclass(frozen=True)
class ConvergenceReport:
    """The convergence diagnostics of one run and the warnings they raise (see docs/convergence.md).

    Attributes:
        n_episodes: episodes of the run (of the learning curve, else of ``lengths``).
        n_rounds: points of the learning curve (0: no curve, e.g. prediction).
        mean_return: the mean return ``G_0`` over all rounds' episodes (NaN without a curve).
        mean_return_se: its Monte Carlo standard error by batch means, one batch per round
            (:func:`standard_error_from_batch_means`); for a run of one round, from the variance within it
            (:func:`within_round_standard_error`; NaN without it).
        ess: the effective sample size of the mean return in episodes, ``s^2 / SE^2`` with ``s^2`` the sample
            variance of single episodes' returns (:func:`episode_return_variance`; None unless per-round return
            variances are known).
        geweke_z: Geweke's z (:func:`geweke_z_of_batches`) of the learning curve after its burn-in (the first
            ``burn_in_rounds`` rounds left out), the one that warns; None if it cannot be computed.
        coverage: :class:`Coverage` of the visits, or None.
        lengths: :class:`LengthSummary`, or None.
        max_steps: the run's step limit, if known.
        warnings: one line per crossed threshold.
        burn_in_rounds: ``floor(BURN_IN_SHARE K)`` of the ``K`` rounds.
        geweke_z_full_run: Geweke's z of the whole curve, burn-in included (information: for a learner it says
            that the early rounds were worse, which is expected); None if it cannot be computed.
        post_burn_in_mean_return, post_burn_in_mean_return_se: the mean return of the rounds after the burn-in
            and its batch-means standard error (one round: from its within-round variance): what the run settled
            at.
        nonfinite_rounds: rounds whose mean return is NaN or infinite; the curve's statistics are then NaN/None.
        return_variance: :class:`ReturnVarianceTrend` of the per-pair return moments over time, or None.
    """

    n_episodes: int
    n_rounds: int
    mean_return: float
    mean_return_se: float
    ess: float | None
    geweke_z: float | None
    coverage: Coverage | None
    lengths: LengthSummary | None
    max_steps: int | None
    warnings: tuple[str, ...] = ()
    burn_in_rounds: int = 0
    geweke_z_full_run: float | None = None
    post_burn_in_mean_return: float = math.nan
    post_burn_in_mean_return_se: float = math.nan
    nonfinite_rounds: tuple[int, ...] = ()
    return_variance: ReturnVarianceTrend | None = None

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """Student t interval ``mean_return -/+ t_{K-1} mean_return_se`` over the ``K`` rounds' batch means (a run
        of one round: the normal interval of its within-round standard error); NaN when the SE is unknown."""
        return batch_means_interval(self.mean_return, self.mean_return_se, self.n_rounds, confidence_level)

    def post_burn_in_confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL
                                         ) -> tuple[float, float]:
        """Student t interval of ``post_burn_in_mean_return``, ``t`` with one degree of freedom fewer than the
        rounds after the burn-in (one round: normal, from its within-round standard error)."""
        return batch_means_interval(self.post_burn_in_mean_return, self.post_burn_in_mean_return_se,
                                    self.n_rounds - self.burn_in_rounds, confidence_level)

    def to_dict(self) -> dict:
        """Plain JSON data: NaN and infinities become None, the thresholds are included."""
        out = asdict(self)
        out["warnings"] = list(self.warnings)
        out["nonfinite_rounds"] = list(self.nonfinite_rounds)
        out["ci"] = list(self.confidence_interval())
        out["post_burn_in_ci"] = list(self.post_burn_in_confidence_interval())
        out["confidence_level"] = DEFAULT_CONFIDENCE_LEVEL
        out["thresholds"] = {"geweke_z_max": GEWEKE_Z_MAX, "ess_min": ESS_MIN, "rare_visits": RARE_VISITS,
                             "burn_in_share": BURN_IN_SHARE, "variance_change": VARIANCE_CHANGE}
        return json_ready(out)


def report_warnings(*, geweke: float | None, ess: float | None, coverage: Coverage | None,
                    lengths: LengthSummary | None, nonfinite_rounds=()) -> tuple[str, ...]:
    """One line per threshold crossed: non-finite returns, ``|z| > GEWEKE_Z_MAX`` (``geweke``: the post-burn-in
    z), ``ESS < ESS_MIN``, valid pairs never or rarely tried, episodes cut at the step limit."""
    lines = []
    if len(nonfinite_rounds):
        shown = ", ".join(str(k) for k in nonfinite_rounds[:10]) + (", ..." if len(nonfinite_rounds) > 10 else "")
        lines.append(f"returns: non-finite returns in rounds {shown} ({len(nonfinite_rounds)} rounds): a reward was "
                     f"NaN or infinite; the learning curve's mean, standard error, ESS and Geweke z are not computed")
    if geweke is not None and abs(geweke) > GEWEKE_Z_MAX:
        lines.append(f"geweke: |z| = {abs(geweke):.2f} > {GEWEKE_Z_MAX:g}: after the burn-in (the first half of "
                     f"the rounds), the first 10% and last 50% of the learning curve differ in mean; the run has "
                     f"not settled")
    if ess is not None and ess < ESS_MIN:
        lines.append(f"ess: the mean return rests on {ess:.1f} effective episodes (< {ESS_MIN:g})")
    if coverage is not None and coverage.n_never:
        lines.append(f"coverage: {coverage.n_never} of {coverage.n_valid} valid {coverage.entries} never tried "
                     f"({100 * coverage.never_fraction:.1f}%)")
    if coverage is not None and coverage.n_rare:
        lines.append(f"coverage: {coverage.n_rare} of {coverage.n_valid} valid {coverage.entries} tried fewer than "
                     f"{coverage.rare_visits} times ({100 * coverage.rare_fraction:.1f}%)")
    if lengths is not None and lengths.n_at_limit:
        lines.append(f"step limit: {lengths.n_at_limit} of {lengths.n_episodes} episodes cut at the step limit "
                     f"({100 * lengths.share_at_limit:.2f}%); their returns are partial")
    return tuple(lines)


def round_sizes(curve_episodes) -> np.ndarray:
    """float64 ``[K]``: episodes of each round from the cumulative counts ``curve_episodes``."""
    cumulative = np.asarray(curve_episodes, dtype=np.float64)
    sizes = np.diff(cumulative, prepend=0.0)
    if cumulative.ndim != 1 or not (sizes > 0).all():
        raise McrlInputError("learning curve: episodes must be increasing cumulative counts")
    return sizes


def episode_return_variance(means, sizes, variances) -> float:
    """The sample variance of all episodes' returns from per-round means, sizes and sample variances (``ddof=1``).

    ``s^2 = (sum_k (n_k - 1) s_k^2 + sum_k n_k (y_k - y_bar)^2) / (N - 1)`` (the law of total variance).
    """
    total = sizes.sum()
    grand = sizes @ means / total
    return float((sizes - 1.0) @ variances + sizes @ (means - grand) ** 2) / (total - 1.0)


def round_variances(return_variance, sizes) -> np.ndarray:
    """float64 ``[K]``: the per-round sample variances, 0 for rounds of one episode (whose variance is NaN)."""
    variances = np.asarray(return_variance, dtype=np.float64)
    if variances.shape != sizes.shape:
        raise McrlInputError(f"return_variance: {variances.size} values for {len(sizes)} rounds")
    variances = np.where(np.isnan(variances) & (sizes <= 1), 0.0, variances)
    bad = ~np.isfinite(variances) | (variances < 0)
    if bad.any():
        raise McrlInputError(f"return_variance: value {int(np.flatnonzero(bad)[0])} is not a finite number >= 0")
    return variances


def burn_in_rounds(n_rounds: int) -> int:
    """``floor(BURN_IN_SHARE K)``: the rounds left out of the post-burn-in statistics."""
    return int(math.floor(BURN_IN_SHARE * n_rounds))


@dataclass(frozen=True)
class _CurveStatistics:
    n_episodes: int = 0
    mean: float = math.nan
    se: float = math.nan
    ess: float | None = None
    z: float | None = None
    z_full_run: float | None = None
    post_mean: float = math.nan
    post_se: float = math.nan


def curve_statistics(means: np.ndarray, sizes: np.ndarray, variances: np.ndarray | None) -> _CurveStatistics:
    """The learning curve's mean, batch-means SE, ESS and Geweke z (whole run and after the burn-in)."""
    n_rounds = len(means)
    if not n_rounds:
        return _CurveStatistics()
    n_episodes = int(round(float(sizes.sum())))
    mean = float(sizes @ means) / sizes.sum()
    if n_rounds < 2:
        se = within_round_standard_error(sizes, variances)
        return _CurveStatistics(n_episodes, mean, se, post_mean=mean, post_se=se)
    se = standard_error_from_batch_means(means, sizes)
    ess = None
    if variances is not None:
        s2 = episode_return_variance(means, sizes, variances)
        ess = float(n_episodes) if se == 0.0 else s2 / se ** 2
    late = slice(burn_in_rounds(n_rounds), n_rounds)
    late_variances = None if variances is None else variances[late]
    post_mean = float(sizes[late] @ means[late]) / sizes[late].sum()
    post_se = (standard_error_from_batch_means(means[late], sizes[late]) if n_rounds - late.start >= 2
               else within_round_standard_error(sizes[late], late_variances))
    return _CurveStatistics(n_episodes, mean, se, ess, nan_to_none(geweke_z_of_batches(
        means[late], sizes[late], late_variances)), nan_to_none(geweke_z_of_batches(means, sizes, variances)),
        post_mean, post_se)


def batch_means_interval(mean: float, standard_error: float, n_batches: int,
                         confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
    """``mean -/+ t_{a-1, (1 + c)/2} SE`` for a batch-means SE over ``a = n_batches >= 2`` batches (its ``a - 1``
    degrees of freedom: 4 rounds take 3.18 standard errors at 95 %, not 1.96); for one batch, whose SE comes from
    the variance of its many episodes, the normal interval. NaN when the SE or the mean is not finite."""
    if n_batches >= 2:
        return t_interval(mean, standard_error, n_batches, confidence_level)
    return normal_interval(mean, standard_error, confidence_level)


def within_round_standard_error(sizes: np.ndarray, variances: np.ndarray | None) -> float:
    """``sqrt(sum_k n_k s_k^2) / N``: the standard error of the mean of rounds too few for batch means (one), from
    the variances within them (episodes of a round taken as independent); NaN without variances or episodes."""
    if variances is None or sizes.sum() <= 1:
        return math.nan
    return math.sqrt(float(sizes @ variances)) / float(sizes.sum())


def nan_to_none(z: float) -> float | None:
    return None if math.isnan(z) else z


def convergence_report(curve_return=None, *, curve_episodes=None, return_variance=None, visits=None,
                       valid_pairs=None, lengths: LengthSummary | None = None, max_steps: int | None = None,
                       rare_visits: int = RARE_VISITS,
                       return_variance_trend: ReturnVarianceTrend | None = None) -> ConvergenceReport:
    """Every diagnostic a run's records allow, and the warnings they raise.

    A learning curve with non-finite rounds (a NaN reward) gives a warning naming them and NaN/None curve
    statistics; coverage and lengths are still computed, so a diagnostics pass never fails a run that produced a
    result.

    Args:
        curve_return: float ``[K]``, the mean return of each round (a batch-means series), or None.
        curve_episodes: int ``[K]``, cumulative episodes at the end of each round (None: rounds of equal size 1).
        return_variance: float ``[K]``, the sample variance (``ddof=1``) of the returns within each round (NaN
            allowed for a round of one episode, or of a non-finite mean), or None.
        visits: ``[n_states, n_actions]`` (or ``[n_states]``) visit counts, or None.
        valid_pairs: bool mask like ``visits``, or None (see :func:`state_action_coverage`).
        lengths: the :class:`LengthSummary` of the episodes, or None.
        max_steps: the run's step limit, recorded in the report.
        rare_visits: the rarely-tried threshold.
        return_variance_trend: :func:`return_variance_trend` of the run's per-pair moments, or None.
    """
    n_rounds, statistics, nonfinite, burn_in = 0, _CurveStatistics(), (), 0
    if curve_return is not None:
        means = np.asarray(curve_return, dtype=np.float64)
        if means.ndim != 1:
            raise McrlInputError(f"learning curve: expected a 1-D array, got shape {means.shape}")
        n_rounds = len(means)
        sizes = np.ones(n_rounds) if curve_episodes is None else round_sizes(curve_episodes)
        if sizes.shape != means.shape:
            raise McrlInputError(f"learning curve: {len(sizes)} episode counts for {n_rounds} rounds")
        burn_in = burn_in_rounds(n_rounds)
        nonfinite = tuple(int(k) for k in np.flatnonzero(~np.isfinite(means)))
        if nonfinite:
            statistics = _CurveStatistics(int(round(float(sizes.sum()))))
        else:
            variances = None if return_variance is None else round_variances(return_variance, sizes)
            statistics = curve_statistics(means, sizes, variances)
    n_episodes = statistics.n_episodes
    if not n_rounds and lengths is not None:
        n_episodes = lengths.n_episodes
    coverage = None if visits is None else state_action_coverage(visits, valid_pairs, rare_visits)
    warnings = report_warnings(geweke=statistics.z, ess=statistics.ess, coverage=coverage, lengths=lengths,
                               nonfinite_rounds=nonfinite)
    return ConvergenceReport(n_episodes, n_rounds, statistics.mean, statistics.se, statistics.ess, statistics.z,
                             coverage, lengths, None if max_steps is None else int(max_steps), warnings, burn_in,
                             statistics.z_full_run, statistics.post_mean, statistics.post_se, nonfinite,
                             return_variance_trend)


def control_lengths(result) -> LengthSummary | None:
    """The :class:`LengthSummary` of a control result: quantiles and max from its ``length_histogram`` when it
    carries one, else the mean and the truncated count only."""
    if not result.n_episodes:
        return None
    mean = result.n_steps / result.n_episodes
    histogram = getattr(result, "length_histogram", None)
    if histogram is None or int(np.sum(histogram)) != result.n_episodes:
        return LengthSummary(int(result.n_episodes), mean, {}, None, int(result.n_truncated),
                             result.n_truncated / result.n_episodes)
    return episode_length_summary(histogram=np.asarray(histogram, np.int64), n_truncated=int(result.n_truncated),
                                  overflow=True, max_length=getattr(result, "max_length", None), mean=mean)


def control_diagnostics(result, *, max_steps: int | None = None, valid_pairs=None) -> ConvergenceReport:
    """The :class:`ConvergenceReport` of a :class:`~mcrl.ControlResult`.

    Uses ``curve_return`` / ``curve_episodes`` (one batch per round), ``visits``, ``n_truncated``, the episode
    lengths (:func:`control_lengths`), the per-pair return moments over time (``pair_return_moments``) and the step
    limit (``max_steps``, else ``settings["max_steps"]``). Per-round return variances, when the result carries
    ``curve_return_variance``, give the ESS and a Geweke z with within-round variances.

    Args:
        result: a :class:`~mcrl.ControlResult`.
        max_steps: the step limit that cut episodes, or None for ``result.settings["max_steps"]``.
        valid_pairs: bool ``[n_states, n_actions]``, True where a pair can be tried, or None for every pair of the
            visited states (see :func:`state_action_coverage`).
    """
    if max_steps is None:
        max_steps = result.settings.get("max_steps")
    trend = None
    moments = getattr(result, "pair_return_moments", None)
    if moments is not None and getattr(result, "checkpoint_episodes", None) is not None:
        trend = return_variance_trend(moments, result.checkpoint_episodes, weighted=result.method == "off-policy")
    return convergence_report(result.curve_return, curve_episodes=result.curve_episodes,
                              return_variance=getattr(result, "curve_return_variance", None), visits=result.visits,
                              valid_pairs=valid_pairs, lengths=control_lengths(result), max_steps=max_steps,
                              return_variance_trend=trend)


def prediction_diagnostics(result, *, max_steps: int | None = None, valid_pairs=None) -> ConvergenceReport:
    """The :class:`ConvergenceReport` of a :class:`~mcrl.PredictionResult`: coverage of ``visits`` and the
    episodes cut at the step limit (a prediction result has no learning curve).

    Args:
        result: a :class:`~mcrl.PredictionResult`.
        max_steps: the step limit that cut episodes, or None (not read from the result, unlike
            :func:`control_diagnostics`).
        valid_pairs: bool of ``visits``' shape, True where an entry can be visited, or None for every entry of the
            visited states (see :func:`state_action_coverage`).
    """
    lengths = None
    if result.n_episodes:
        lengths = LengthSummary(int(result.n_episodes), result.n_steps / result.n_episodes, {}, None,
                                int(result.n_truncated), result.n_truncated / result.n_episodes)
    return convergence_report(None, visits=result.visits, valid_pairs=valid_pairs, lengths=lengths,
                              max_steps=max_steps)
