"""Convergence diagnostics: AR(1) series with known variance of the mean, Geweke on stationary and shifted series,
hand-computed tiny cases, coverage and lengths on hand-made tables, and warnings exactly at their thresholds.

An AR(1) series ``x_t = phi x_{t-1} + e_t`` (``e_t ~ N(0, 1)``, started from its stationary law) has
``gamma_k = phi^k / (1 - phi^2)``, long-run variance ``1 / (1 - phi)^2``, ``tau = (1 + phi) / (1 - phi)`` and
``Var(x_bar) = (gamma_0 / n) (1 + 2 sum_{k<n} (1 - k/n) phi^k)`` exactly. Replications use seeds from one
``SeedSequence.spawn``, so every test is deterministic.
"""

import json
import math

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from mcrl._core.errors import McrlInputError
from mcrl.diagnostics._convergence import (
    ESS_MIN,
    GEWEKE_Z_MAX,
    RARE_VISITS,
    Coverage,
    LengthSummary,
    autocovariance,
    batch_means,
    batch_means_standard_error,
    control_diagnostics,
    convergence_report,
    effective_sample_size,
    episode_length_summary,
    episode_return_variance,
    geweke_z,
    geweke_z_of_batches,
    integrated_autocorrelation_time,
    length_summary_from_rounds,
    long_run_variance,
    merge_moments,
    moments_of,
    monte_carlo_standard_error,
    most_visited_pairs,
    prediction_diagnostics,
    report_warnings,
    return_variance_over_time,
    return_variance_trend,
    standard_error_from_batch_means,
    state_action_coverage,
    variance_from_moments,
)
from mcrl.policies._tabular import uniform_policy
from mcrl.prediction._tabular import predict_policy
from mcrl.runs._learners import mc_exploring_starts, mc_on_policy

PHI, N, REPLICATIONS = 0.5, 10_000, 200


def ar1(rng, n: int, phi: float) -> np.ndarray:
    """A stationary AR(1) series with unit innovation variance."""
    e = rng.normal(0.0, 1.0, n)
    e[0] /= math.sqrt(1.0 - phi ** 2)
    return lfilter([1.0], [1.0, -phi], e)


def ar1_autocovariance(phi: float, n: int) -> np.ndarray:
    return phi ** np.arange(n) / (1.0 - phi ** 2)


def ar1_variance_of_mean(phi: float, n: int) -> float:
    gamma = ar1_autocovariance(phi, n)
    k = np.arange(1, n)
    return (gamma[0] + 2.0 * np.sum((1.0 - k / n) * gamma[1:])) / n


def replications(n_series: int, n: int, phi: float, seed: int) -> list[np.ndarray]:
    return [ar1(np.random.default_rng(s), n, phi) for s in np.random.SeedSequence(seed).spawn(n_series)]


def within_binomial(count: int, trials: int, p: float, k: float = 3.5) -> bool:
    """``count / trials`` within ``k`` binomial standard errors of ``p``."""
    return abs(count / trials - p) <= k * math.sqrt(p * (1.0 - p) / trials)


# ---------------------------------------------------------------------------------------------------------------
# Autocovariance and ESS: hand cases and the direct formula


def direct_autocovariance(x) -> np.ndarray:
    """The textbook ``(1/n) sum_t (x_t - x_bar)(x_{t+k} - x_bar)`` by loops (the FFT's twin)."""
    x = np.asarray(x, float)
    d = x - x.mean()
    return np.array([sum(d[t] * d[t + k] for t in range(len(x) - k)) / len(x) for k in range(len(x))])


def test_fft_autocovariance_matches_the_direct_sum():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 17, 64, 101):
        x = rng.normal(size=n)
        np.testing.assert_allclose(autocovariance(x), direct_autocovariance(x), atol=1e-12)


def test_ess_of_a_square_wave_by_hand():
    # x = 1,1,-1,-1,1,1,-1,-1: rho_1 = 1/8, rho_2 = -6/8, rho_3 = -1/8. Gamma_0 = 1.125 > 0, Gamma_1 = -0.875 < 0
    # stops the sum: tau = -1 + 2 * 1.125 = 1.25 (above the floor 1/log10(8)), ESS = 8 / 1.25.
    x = [1, 1, -1, -1, 1, 1, -1, -1]
    assert integrated_autocorrelation_time(x) == pytest.approx(1.25)
    assert effective_sample_size(x) == pytest.approx(6.4)
    assert long_run_variance(x) == pytest.approx(1.25)
    assert monte_carlo_standard_error(x) == pytest.approx(math.sqrt(1.25 / 8))


def test_ess_of_an_alternating_series_is_held_at_the_floor():
    # rho_k = (-1)^k (20 - k) / 20: each of the 10 pair sums is 1/20, tau = -1 + 2 * 0.5 = 0 < 1 / log10(20), so
    # ESS = 20 log10(20) (an antithetic series may beat n, but only so far).
    assert integrated_autocorrelation_time([1.0, -1.0] * 10) == pytest.approx(1.0 / math.log10(20))
    assert effective_sample_size([1.0, -1.0] * 10) == pytest.approx(20 * math.log10(20))


@pytest.mark.parametrize("value", [3.0, 0.3, 1 / 3, 0.7, -0.08])
def test_constant_series_has_ess_n_and_no_monte_carlo_error(value):
    """A mean of 0.3s is not exactly 0.3: the deviations of about 1e-17 were taken for a fluctuation (ESS 1 of a
    1,000-point series, Geweke z 1.41 for a constant one)."""
    assert effective_sample_size(np.full(1000, value)) == 1000.0
    assert monte_carlo_standard_error(np.full(1000, value)) == 0.0
    assert batch_means_standard_error(np.full(9, 3.0)) == 0.0
    assert math.isnan(geweke_z(np.full(100, value)))
    assert geweke_z(np.r_[np.full(50, value), np.full(50, value + 1)]) == -math.inf


def test_series_near_the_largest_float_keep_their_autocorrelation():
    """ESS and Geweke's z do not depend on the scale; at 1e300 the FFT overflowed to NaN and z to inf."""
    x = np.random.default_rng(3).normal(size=5000)
    assert effective_sample_size(x * 1e300) == pytest.approx(effective_sample_size(x), rel=1e-12)
    assert geweke_z(x * 1e300) == pytest.approx(geweke_z(x), rel=1e-12)
    assert monte_carlo_standard_error(x * 1e300) / 1e300 == pytest.approx(monte_carlo_standard_error(x), rel=1e-12)
    for function in (monte_carlo_standard_error, long_run_variance, effective_sample_size):
        with pytest.raises(McrlInputError, match="at least 2 points"):  # was IndexError for the first two
            function([])


def test_fft_length_is_the_least_product_of_2_3_and_5_that_holds_the_series():
    """A power of two made the FFT of 2^24 + 1 points 2.8 GB (21x the series) and twice as slow."""
    from mcrl.diagnostics._convergence import smooth_size

    def brute(n):
        m = n
        while True:
            k = m
            for p in (2, 3, 5):
                while k % p == 0:
                    k //= p
            if k == 1:
                return m
            m += 1

    assert [smooth_size(n) for n in range(1, 2000)] == [brute(n) for n in range(1, 2000)]


def test_ess_of_independent_draws_is_near_n():
    # Geyer's estimator on iid N(0, 1), n = 10000: the mean ESS / n over 100 series within 4 SE + 2% of 1.
    ratios = np.array([effective_sample_size(x) / N for x in replications(100, N, 0.0, seed=11)])
    assert abs(ratios.mean() - 1.0) <= 4 * ratios.std(ddof=1) / math.sqrt(len(ratios)) + 0.02


def test_ess_and_mcse_of_ar1_agree_with_the_known_answer():
    """Mean over 200 series of ESS and MCSE^2 within 4 standard errors (of that mean) + 2% of the exact values.

    The 2% allows the estimator's finite-n bias (measured at about 0.5%); 4 SE is about 1.5%.
    """
    series = replications(REPLICATIONS, N, PHI, seed=1)
    true_ess = N * (1 - PHI) / (1 + PHI)
    true_var = ar1_variance_of_mean(PHI, N)
    ess = np.array([effective_sample_size(x) for x in series]) / true_ess
    mcse2 = np.array([monte_carlo_standard_error(x) ** 2 for x in series]) / true_var
    for ratios in (ess, mcse2):
        assert abs(ratios.mean() - 1.0) <= 4 * ratios.std(ddof=1) / math.sqrt(REPLICATIONS) + 0.02
    lrv = np.array([long_run_variance(x) for x in series]) * (1 - PHI) ** 2
    assert abs(lrv.mean() - 1.0) <= 4 * lrv.std(ddof=1) / math.sqrt(REPLICATIONS) + 0.02


def test_mcse_intervals_cover_the_true_mean_95_percent():
    series = replications(400, 4000, PHI, seed=2)
    covered = sum(abs(x.mean()) <= 1.959964 * monte_carlo_standard_error(x) for x in series)
    assert within_binomial(covered, len(series), 0.95)


# ---------------------------------------------------------------------------------------------------------------
# Batch means


def test_batch_means_by_hand():
    # Batches (1, 2), (3, 4), (5, 6): means 1.5, 3.5, 5.5, squared deviations 4 + 0 + 4 = 8, SE^2 = 8 / (3 * 2).
    np.testing.assert_allclose(batch_means([1, 2, 3, 4, 5, 6], 3), [1.5, 3.5, 5.5])
    assert batch_means_standard_error([1, 2, 3, 4, 5, 6], 3) == pytest.approx(math.sqrt(8 / 6))
    # The oldest point left over by n // a is left out.
    np.testing.assert_allclose(batch_means([100, 1, 2, 3, 4, 5, 6], 3), [1.5, 3.5, 5.5])
    # Default a = floor(sqrt(9)) = 3 batches of 3.
    assert batch_means_standard_error(np.arange(9.0)) == pytest.approx(math.sqrt(18 / 6))
    for bad in (0, 2.5):  # 0 was read as "the default", 2.5 raised a TypeError
        with pytest.raises(McrlInputError, match=f"n_batches must be a positive integer, got {bad}"):
            batch_means_standard_error(np.arange(9.0), bad)


def test_weighted_batch_means_by_hand():
    # Means 0, 1 of 1 and 3 points: grand mean 0.75, sum n_j (y_j - 0.75)^2 = 0.5625 + 0.1875 = 0.75, SE^2 = 0.75 / 4.
    assert standard_error_from_batch_means([0.0, 1.0], [1, 3]) == pytest.approx(math.sqrt(0.75 / 4))
    assert standard_error_from_batch_means([2.0, 4.0, 6.0]) == pytest.approx(math.sqrt(8 / 6))


def exact_expected_batch_means_variance(phi: float, n: int, a: int) -> float:
    """``E[SE^2]`` of :func:`batch_means_standard_error` for AR(1): ``(tr C - 1'C1 / a) / (a (a - 1))``, where
    ``C`` is the covariance matrix of the batch means, computed from the exact autocovariances."""
    b = n // a
    gamma = ar1_autocovariance(phi, n)
    u = np.arange(-(b - 1), b)
    c = np.array([np.sum((b - np.abs(u)) * gamma[np.abs(d * b + u)]) for d in range(a)]) / b ** 2
    cov = c[np.abs(np.subtract.outer(np.arange(a), np.arange(a)))]
    return (np.trace(cov) - cov.sum() / a) / (a * (a - 1))


def test_batch_means_se_of_ar1_agrees_with_its_exact_expectation_and_the_truth():
    series = replications(REPLICATIONS, N, PHI, seed=3)
    se2 = np.array([batch_means_standard_error(x) ** 2 for x in series])
    expected = exact_expected_batch_means_variance(PHI, N, math.isqrt(N))
    assert abs(se2.mean() - expected) <= 4 * se2.std(ddof=1) / math.sqrt(REPLICATIONS)
    # Its bias against Var(x_bar) is O(1 / b) with b = 100 points per batch: within 3% here.
    assert expected / ar1_variance_of_mean(PHI, N) == pytest.approx(1.0, abs=0.03)


def test_batch_means_se_of_iid_draws_is_sigma_over_root_n():
    se2 = np.array([batch_means_standard_error(x) ** 2 for x in replications(REPLICATIONS, 2500, 0.0, seed=4)])
    assert abs(se2.mean() * 2500 - 1.0) <= 4 * se2.std(ddof=1) * 2500 / math.sqrt(REPLICATIONS)


# ---------------------------------------------------------------------------------------------------------------
# Geweke


def test_geweke_z_of_stationary_ar1_is_standard_normal():
    """|z| > 2 in 4.55% of stationary series (N(0, 1)), within 3.5 binomial SE over 400 series."""
    z = np.array([geweke_z(x) for x in replications(400, N, PHI, seed=5)])
    assert within_binomial(int((np.abs(z) > 2).sum()), len(z), 2 * stats.norm.sf(2.0))
    assert abs(z.mean()) <= 4 / math.sqrt(len(z))


def test_geweke_z_is_large_when_the_mean_shifts():
    # A shift of 1 in the second half: z ~ -1 / sqrt(4 / 1000 + 4 / 5000) ~ -14 for phi = 0.5.
    for x in replications(20, N, PHI, seed=6):
        shifted = x + (np.arange(N) >= N // 2)
        assert geweke_z(shifted) < -5.0
        assert abs(geweke_z(x)) < 5.0


def test_geweke_z_needs_long_enough_segments():
    assert math.isnan(geweke_z(np.arange(49.0)))  # first 10% is 4 points
    assert math.isfinite(geweke_z(np.random.default_rng(0).normal(size=50)))
    with pytest.raises(McrlInputError, match="first and last"):
        geweke_z(np.zeros(100), first=0.6, last=0.5)


def test_geweke_of_batches_by_hand():
    # First 10% of 10 batches = batch 0 (mean 0), last 50% = batches 5..9 (mean 1); 100 episodes each, variance 1:
    # V_A = 100 / 100^2, V_B = 500 / 500^2, z = -1 / sqrt(0.012).
    means = [0.0] + [1.0] * 9
    assert geweke_z_of_batches(means, [100] * 10, [1.0] * 10) == pytest.approx(-1 / math.sqrt(0.012))
    # Without variances: the last segment's spread, here means 1, 3, 1, 3, 1 of 4 episodes: y_B = 1.8,
    # sigma^2 = 4 * (3 * 0.64 + 2 * 1.44) / 4 = 4.8; V = 4.8 / 4 + 4.8 / 20; y_A = 0.
    means = [0.0, 9, 9, 9, 9, 1, 3, 1, 3, 1]
    assert geweke_z_of_batches(means, [4] * 10) == pytest.approx(-1.8 / math.sqrt(4.8 / 4 + 4.8 / 20))


def test_geweke_of_stationary_batches_with_their_variances_is_standard_normal():
    sizes = np.full(16, 500)
    z = []
    for seed in np.random.SeedSequence(7).spawn(400):
        rng = np.random.default_rng(seed)
        returns = rng.normal(0.3, 2.0, (16, 500))
        z.append(geweke_z_of_batches(returns.mean(axis=1), sizes, returns.var(axis=1)))
    assert within_binomial(int((np.abs(np.array(z)) > 2).sum()), len(z), 2 * stats.norm.sf(2.0))


def test_geweke_of_batches_without_variances_is_student_t():
    # Equal normal batch means: z = (y_A - y_B) / (s_B sqrt(1/N_A + 1/N_B)) is exactly t with K_B - 1 = 9 df.
    z = [geweke_z_of_batches(np.random.default_rng(s).normal(size=20), np.ones(20))
         for s in np.random.SeedSequence(8).spawn(400)]
    assert within_binomial(int((np.abs(np.array(z)) > 2).sum()), len(z), 2 * stats.t.sf(2.0, 9))


# ---------------------------------------------------------------------------------------------------------------
# Per-state return variance over time


def test_streaming_moments_match_direct_variances_at_each_checkpoint():
    rng = np.random.default_rng(9)
    keys = rng.integers(0, 5, 300)
    returns = rng.normal(keys.astype(float), 1.0 + keys)
    checkpoints = [0, 1, 7, 50, 51, 200, 300]
    out = return_variance_over_time(keys, returns, 6, checkpoints)
    assert out.shape == (7, 6)
    for c, stop in enumerate(checkpoints):
        for s in range(6):
            seen = returns[:stop][keys[:stop] == s]
            if len(seen) >= 2:
                assert out[c, s] == pytest.approx(np.var(seen, ddof=1))
            else:
                assert math.isnan(out[c, s])


def test_merging_two_groups_equals_the_moments_of_their_union():
    rng = np.random.default_rng(10)
    keys, values = rng.integers(0, 3, 40), rng.normal(size=40)
    merged = merge_moments(moments_of(keys[:13], values[:13], 3), moments_of(keys[13:], values[13:], 3))
    for got, want in zip(merged, moments_of(keys, values, 3), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# Coverage and lengths


def test_coverage_of_a_hand_made_visits_table():
    visits = np.array([[0, 5], [12, 0], [0, 0], [10, 9]])
    # Default: the pairs of states 0, 1, 3 (state 2 never visited): 6 pairs, 2 never tried, 5 and 9 rare.
    assert state_action_coverage(visits) == Coverage(6, 2, 2, 2 / 6, 2 / 6, 0, RARE_VISITS)
    valid = np.ones((4, 2), bool)
    valid[1, 1] = False
    assert state_action_coverage(visits, valid) == Coverage(7, 3, 2, 3 / 7, 2 / 7, 0, RARE_VISITS)
    assert state_action_coverage(visits, rare_visits=6).n_rare == 1
    assert state_action_coverage(np.array([3, 0, 20])) == Coverage(2, 0, 1, 0.0, 0.5, 3, RARE_VISITS, "states")


def test_coverage_refuses_a_mask_of_another_shape():
    with pytest.raises(McrlInputError, match="valid pairs"):
        state_action_coverage(np.zeros((3, 2), int), np.ones((3, 3), bool))
    with pytest.raises(McrlInputError, match="visits"):
        state_action_coverage(np.array([[-1, 2]]))


def test_length_summary_by_hand_and_from_the_histogram():
    summary = episode_length_summary([1, 2, 2, 3, 10], max_steps=10)
    assert summary == LengthSummary(5, 3.6, {"50%": 2, "90%": 10, "99%": 10}, 10, 1, 0.2)
    assert episode_length_summary(histogram=np.bincount([1, 2, 2, 3, 10]), max_steps=10) == summary
    assert episode_length_summary([1, 2, 2, 3, 10], max_steps=10, n_truncated=0).n_at_limit == 0


def test_length_quantiles_are_numpys_inverted_cdf():
    lengths = np.random.default_rng(12).geometric(0.05, 997)
    summary = episode_length_summary(lengths)
    want = np.quantile(lengths, [0.5, 0.9, 0.99], method="inverted_cdf")
    assert list(summary.quantiles.values()) == [int(q) for q in want]
    assert summary.max == lengths.max() and summary.mean == pytest.approx(lengths.mean())


def test_length_summary_from_rounds():
    summary = length_summary_from_rounds([2.0, 4.0], [10, 30], [0, 3])
    assert summary == LengthSummary(40, 3.5, {}, None, 3, 3 / 40)


# ---------------------------------------------------------------------------------------------------------------
# Report and warnings


def coverage_with(n_never: int = 0, n_rare: int = 0) -> Coverage:
    return Coverage(100, n_never, n_rare, n_never / 100, n_rare / 100, 0 if n_never else 10)


def test_each_warning_fires_exactly_past_its_threshold():
    quiet = report_warnings(geweke=GEWEKE_Z_MAX, ess=ESS_MIN, coverage=coverage_with(),
                            lengths=LengthSummary(50, 3.0, n_at_limit=0))
    assert quiet == ()
    assert [w.split(":")[0] for w in report_warnings(geweke=-2.0001, ess=None, coverage=None, lengths=None)] \
        == ["geweke"]
    assert [w.split(":")[0] for w in report_warnings(geweke=None, ess=99.9, coverage=None, lengths=None)] == ["ess"]
    lines = report_warnings(geweke=None, ess=None, coverage=coverage_with(n_never=1), lengths=None)
    assert lines == ("coverage: 1 of 100 valid pairs never tried (1.0%)",)
    lines = report_warnings(geweke=None, ess=None, coverage=coverage_with(n_rare=3), lengths=None)
    assert lines == ("coverage: 3 of 100 valid pairs tried fewer than 10 times (3.0%)",)
    lines = report_warnings(geweke=None, ess=None, coverage=None, lengths=LengthSummary(50, 3.0, n_at_limit=1,
                                                                                         share_at_limit=0.02))
    assert lines == ("step limit: 1 of 50 episodes cut at the step limit (2.00%); their returns are partial",)
    assert all("\n" not in line for line in report_warnings(geweke=9.0, ess=1.0, coverage=coverage_with(1, 1),
                                                            lengths=LengthSummary(5, 1.0, n_at_limit=1)))


def test_report_of_a_settled_run_has_no_warnings_and_a_shifted_one_warns():
    rng = np.random.default_rng(13)
    episodes = np.cumsum(np.full(20, 1000))
    returns = rng.normal(0.0, 1.0, (20, 1000))
    means, variances = returns.mean(axis=1), returns.var(axis=1, ddof=1)
    visits = np.full((4, 2), 50)
    report = convergence_report(means, curve_episodes=episodes, return_variance=variances, visits=visits)
    assert report.warnings == ()
    assert report.n_episodes == 20_000 and report.n_rounds == 20
    assert report.mean_return == pytest.approx(returns.mean())
    assert abs(report.geweke_z) < 2
    # ESS in episodes: s^2 / SE^2, near 20000 for independent episodes (SE^2 has 19 degrees of freedom).
    assert 20_000 / 3 < report.ess < 20_000 * 3
    # A shift in the first 2 rounds is burn-in (rounds 0..9 of 20): the full-run z sees it, no warning.
    early = means - np.where(np.arange(20) < 2, 1.0, 0.0)
    report = convergence_report(early, curve_episodes=episodes, return_variance=variances, visits=visits)
    assert report.burn_in_rounds == 10 and report.geweke_z_full_run < -GEWEKE_Z_MAX
    assert abs(report.geweke_z) < GEWEKE_Z_MAX and report.warnings == ()
    assert report.post_burn_in_mean_return == pytest.approx(returns[10:].mean())
    # A shift in round 10, the first after the burn-in, warns.
    late = means - np.where(np.arange(20) == 10, 1.0, 0.0)
    report = convergence_report(late, curve_episodes=episodes, return_variance=variances, visits=visits)
    assert report.geweke_z < -GEWEKE_Z_MAX and report.warnings[0].startswith("geweke:")


def test_report_ess_by_hand():
    # Two rounds of one episode, returns 0 and 1 (their variances NaN): s^2 = 0.5 / (2 - 1), SE^2 = 0.5 / 2,
    # ESS = 2 = N (two independent episodes; < 100: a warning).
    report = convergence_report([0.0, 1.0], curve_episodes=[1, 2], return_variance=[np.nan, np.nan])
    assert report.ess == pytest.approx(2.0)
    assert report.mean_return_se == pytest.approx(0.5)
    assert any(w.startswith("ess:") for w in report.warnings)
    low, high = report.confidence_interval(0.95)  # two batch means: Student t with 1 degree of freedom
    assert (low, high) == pytest.approx((0.5 - 12.706205 * 0.5, 0.5 + 12.706205 * 0.5), rel=1e-6)


def test_batch_means_intervals_are_student_t_with_one_degree_of_freedom_fewer_than_the_rounds():
    means = [0.0, 2.0, 1.0, 3.0, 1.0, 2.0, 0.0, 3.0]  # 8 equal rounds of 10 episodes; the burn-in is the first 4
    report = convergence_report(means, curve_episodes=np.arange(1, 9) * 10)
    assert report.burn_in_rounds == 4
    se = math.sqrt(np.var(means, ddof=1) / 8)
    assert report.confidence_interval(0.9) == pytest.approx((1.5 - 1.894579 * se, 1.5 + 1.894579 * se), rel=1e-6)
    late = means[4:]  # t_3, 97.5 %: 3.182446 (1.96 would cover 86 %)
    se_late = math.sqrt(np.var(late, ddof=1) / 4)
    assert report.post_burn_in_mean_return_se == pytest.approx(se_late)
    assert report.post_burn_in_confidence_interval() == pytest.approx(
        (np.mean(late) - 3.182446 * se_late, np.mean(late) + 3.182446 * se_late), rel=1e-6)
    one_round = convergence_report([1.0], curve_episodes=[100], return_variance=[4.0])  # many episodes: normal
    assert one_round.confidence_interval() == pytest.approx((1.0 - 1.959964 * 0.2, 1.0 + 1.959964 * 0.2), rel=1e-6)


def test_batch_means_intervals_over_few_rounds_cover_95_percent():
    # 4,000 runs of 5 rounds of i.i.d. normal means: the t_4 interval covers 95 %; 1.96 standard errors would
    # cover 88 %. 4,000 runs: the coverage's standard error is 0.34 points; the bounds are 3 of them.
    gen = np.random.default_rng(2029)
    covered = [convergence_report(gen.normal(0.0, 1.0, 5), curve_episodes=np.arange(1, 6) * 100)
               .confidence_interval() for _ in range(4000)]
    coverage = np.mean([low <= 0.0 <= high for low, high in covered])
    assert 0.94 <= coverage <= 0.96


def test_report_to_dict_is_strict_json():
    report = convergence_report([1.0], curve_episodes=[10], visits=np.array([[1, 0]]),
                                lengths=LengthSummary(10, 2.0, n_at_limit=2, share_at_limit=0.2), max_steps=5)
    d = report.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["mean_return_se"] is None and d["geweke_z"] is None and d["ess"] is None
    assert d["coverage"]["n_never"] == 1 and d["max_steps"] == 5
    assert d["warnings"] == list(report.warnings) and len(d["warnings"]) == 3


def test_episode_variance_from_rounds_is_the_pooled_sample_variance():
    rng = np.random.default_rng(14)
    rounds = [rng.normal(k, 1.0 + k, size) for k, size in enumerate((5, 9, 2, 30))]
    sizes = np.array([len(r) for r in rounds], float)
    means = np.array([r.mean() for r in rounds])
    variances = np.array([r.var(ddof=1) for r in rounds])
    assert episode_return_variance(means, sizes, variances) == pytest.approx(np.concatenate(rounds).var(ddof=1))


def test_report_refuses_mismatched_curves():
    with pytest.raises(McrlInputError, match="4 episode counts for 3 rounds"):
        convergence_report([1.0, 2.0, 3.0], curve_episodes=[1, 2, 3, 4])
    with pytest.raises(McrlInputError, match="increasing"):
        convergence_report([1.0, 2.0], curve_episodes=[5, 5])
    with pytest.raises(McrlInputError, match="return_variance: value 1"):
        convergence_report([1.0, 2.0], curve_episodes=[3, 6], return_variance=[1.0, np.nan])


def test_control_diagnostics_of_a_real_run(corridor_env):
    result = mc_on_policy(corridor_env, 20_000, seed=3, round_size=250, n_streams=2, max_steps=6)
    report = control_diagnostics(result)
    assert report.n_rounds == len(result.curve_return) and report.n_episodes == result.n_episodes
    assert report.max_steps == 6
    assert report.coverage.n_valid == 8 and report.coverage.n_never == int((result.visits == 0).sum())
    assert report.lengths.n_at_limit == result.n_truncated
    assert (result.n_truncated > 0) == any(w.startswith("step limit:") for w in report.warnings)
    weights = np.diff(result.curve_episodes, prepend=0)
    assert report.mean_return == pytest.approx(weights @ result.curve_return / weights.sum())


def test_prediction_diagnostics_of_a_real_run(random_walk_env):
    result = predict_policy(random_walk_env, uniform_policy(random_walk_env.state_space, 1), 2000, seed=4)
    report = prediction_diagnostics(result)
    assert report.n_rounds == 0 and report.n_episodes == 2000
    assert report.coverage == state_action_coverage(result.visits)
    assert report.warnings == ()


# ------------------------------------------------------------------------------ return moments over time


def test_variance_from_moments_by_hand():
    returns = np.array([1.0, 2.0, 4.0])
    moments = np.array([[3.0, returns.sum(), (returns**2).sum()], [1.0, 5.0, 25.0], [0.0, 0.0, 0.0]])
    v = variance_from_moments(moments)
    assert v[0] == pytest.approx(returns.var(ddof=1)) and np.isnan(v[1]) and np.isnan(v[2])
    # weighted: returns 1 and 3 with weights 1 and 3: mean 2.5, sum W (G - 2.5)^2 / sum W = (2.25 + 0.75) / 4
    w = variance_from_moments(np.array([4.0, 10.0, 28.0]), weighted=True)
    assert w == pytest.approx(0.75)
    with pytest.raises(McrlInputError, match="last axis"):
        variance_from_moments(np.zeros((2, 2)))


def test_return_variance_trend_by_hand():
    # 5 snapshots of 2 pairs at 80 .. 400 episodes: the run splits at the last one at or before 75 % of 400 (300),
    # and the returns up to it are compared with the 100 after it (the moments are sums: their differences)
    rng = np.random.default_rng(21)
    stable, growing = rng.normal(0, 1, 400), np.r_[rng.normal(0, 1, 300), rng.normal(0, 10, 100)]
    cuts = [80, 160, 240, 300, 400]

    def moments(x):
        return np.array([[len(x[:c]), x[:c].sum(), (x[:c] ** 2).sum()] for c in cuts])

    snapshots = np.stack([moments(stable), moments(growing)], axis=1)  # [5, 2, 3]
    trend = return_variance_trend(snapshots, np.array(cuts))
    assert (trend.n_snapshots, trend.reference_episodes, trend.last_episodes) == (5, 300, 400)
    change = [abs(x[300:].var(ddof=1) - x[:300].var(ddof=1)) / max(x[300:].var(ddof=1), x[:300].var(ddof=1))
              for x in (stable, growing)]
    assert trend.n_pairs_compared == 2 and trend.median_relative_change == pytest.approx(np.median(change))
    assert trend.n_changing == sum(c > 0.1 for c in change) == 1
    assert return_variance_trend(snapshots[:1], np.array(cuts[:1])).n_pairs_compared == 0


def test_a_short_last_round_does_not_hide_a_change_in_the_return_variance():
    # snapshots at 100, 200, 300 and a remainder round ending at 304: the split is by episodes (at 200, the last
    # at or before 228), not the snapshot before the last (300, which compared 300 returns with 304 of the same)
    rng = np.random.default_rng(5)
    x = np.r_[rng.normal(0, 1, 200), rng.normal(0, 3, 104)]
    cuts = [100, 200, 300, 304]
    snapshots = np.array([[[len(x[:c]), x[:c].sum(), (x[:c] ** 2).sum()]] for c in cuts])  # [4, 1, 3]
    trend = return_variance_trend(snapshots, np.array(cuts))
    assert trend.reference_episodes == 200 and trend.n_changing == 1 and trend.median_relative_change > 0.7


def test_most_visited_pairs():
    counts = np.array([[5, 0], [9, 5], [0, 0]])
    assert most_visited_pairs(counts, 3).tolist() == [[1, 0], [0, 0], [1, 1]]
    assert most_visited_pairs(counts, 10).shape == (3, 2)


def test_report_of_a_real_run_has_lengths_and_variance_trend(corridor_env):
    result = mc_exploring_starts(corridor_env, 6000, seed=2, round_size=100, n_streams=2)
    report = control_diagnostics(result)
    assert report.lengths.max == result.max_length and report.lengths.n_episodes == 6000
    assert report.lengths.mean == pytest.approx(result.n_steps / 6000)
    assert report.return_variance.n_snapshots == len(result.checkpoint_episodes) == 30
    assert report.return_variance.last_episodes == 6000
    assert json.loads(json.dumps(report.to_dict(), allow_nan=False))["return_variance"]["n_snapshots"] == 30


def test_length_summary_with_an_overflow_bin():
    histogram = np.array([0, 2, 1, 0, 3])  # lengths 1, 1, 2 and three episodes longer than 3
    summary = episode_length_summary(histogram=histogram, overflow=True, max_length=9000, mean=3000.0,
                                     n_truncated=1)
    assert summary.quantiles == {"50%": 2, "90%": 4, "99%": 4}  # the 3rd of 6 is 2; 4 reads "at least 4"
    assert summary.max == 9000 and summary.mean == 3000.0 and summary.n_at_limit == 1


# ------------------------------------------------------------------------------ NaN returns and burn-in


def test_nan_returns_warn_instead_of_raising(coverage_env_with_nan_reward):
    result = mc_on_policy(coverage_env_with_nan_reward, 2000, seed=0, round_size=100, n_streams=2)
    assert np.isnan(result.curve_return).all()
    report = control_diagnostics(result)
    assert report.warnings[0].startswith("returns: non-finite returns in rounds 0, 1, 2, 3, 4, 5, 6, 7, 8, 9 ")
    assert report.nonfinite_rounds == tuple(range(10)) and math.isnan(report.mean_return) and report.geweke_z is None
    assert report.coverage.n_valid == 2 and report.lengths.n_episodes == 2000  # the rest is still computed
    json.dumps(report.to_dict(), allow_nan=False)
    partial = convergence_report([0.5, np.inf, 0.5], curve_episodes=[10, 20, 30], return_variance=[1, np.nan, 1])
    assert partial.nonfinite_rounds == (1,) and partial.warnings[0].startswith("returns: non-finite returns in "
                                                                             "rounds 1 (1 rounds)")


@pytest.fixture
def coverage_env_with_nan_reward():
    from conftest import tabular_env

    return tabular_env([[[(1.0, 0, float("nan"), True)], [(1.0, 0, -1.0, True)]]], [1.0])


def test_geweke_after_burn_in_on_blackjack():
    from mcrl.control._schedules import EpsilonSchedule
    from mcrl.envs._registry import make

    env = make("Blackjack-v1")
    # ES settles within ~10^4 episodes: after the burn-in a 2M-episode run is stationary, while the whole-run z
    # still sees the early rounds.
    settled = control_diagnostics(mc_exploring_starts(env, 2_000_000, seed=0, threads=1))
    assert not any(w.startswith("geweke") for w in settled.warnings)
    assert abs(settled.geweke_z) < GEWEKE_Z_MAX < abs(settled.geweke_z_full_run)
    # On-policy with epsilon still decaying (exp(-k / 10^5)) keeps improving in the second half: it warns.
    decaying = EpsilonSchedule("exponential", 1.0, 100_000.0)
    unsettled = control_diagnostics(mc_on_policy(env, 200_000, schedule=decaying, seed=0, threads=1))
    assert unsettled.geweke_z < -GEWEKE_Z_MAX and unsettled.warnings[0].startswith("geweke:")
