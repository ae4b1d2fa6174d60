"""Intervals of off-policy estimates: hand-checked formulas, the bootstrap's wiring, coverage measured over seeded
repetitions against the exact value, and paired comparisons of two targets.

Every random quantity comes from fixed seeds, so each test gives the same result on every run; tolerances are
stated in binomial standard errors of the measured coverage.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

import mcrl
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import t_interval_of_mean as t_interval
from mcrl.envs._base import Environment
from mcrl.envs._blackjack import model_state
from mcrl.envs._tabular import TabularMDP
from mcrl.ope import _intervals
from mcrl.ope._bootstrap import bootstrap_estimates, jackknife_estimates, resample_counts_reference, resampling_terms
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import estimate, prepare_estimators, subset
from mcrl.ope._intervals import (
    bernstein_lower_bound,
    bootstrap_intervals,
    compare_targets,
    evaluate,
    evaluate_estimators,
    hcope_lower_bound,
    predicted_bounds,
)
from mcrl.ope._names import ESTIMATORS

SIX = ("ois", "wis", "pdis", "wpdis", "dr", "wdr")


def seeded(seed: int) -> np.random.Generator:
    return spawn_generators(seed, 1)[0]


# ---------------------------------------------------------------------------------------------------------------
# Formulas by hand
# ---------------------------------------------------------------------------------------------------------------

def test_t_interval_by_hand():
    low, high, se = t_interval(np.array([1.0, 2.0, 3.0, 4.0]), 0.95)
    s = math.sqrt(((1.5 ** 2) * 2 + (0.5 ** 2) * 2) / 3)
    assert se == pytest.approx(s / 2)
    assert (low, high) == pytest.approx((2.5 - 3.182446305284263 * s / 2, 2.5 + 3.182446305284263 * s / 2))
    assert all(math.isnan(x) for x in t_interval(np.array([1.0]), 0.95))
    assert all(math.isnan(x) for x in t_interval(np.array([1.0, np.inf]), 0.95))


def test_bernstein_lower_bound_by_hand():
    x = np.array([0.0, 1.0, 1.0, 2.0])  # mean 1, sample variance 2/3, range [0, 2]
    log_term = math.log(2 / 0.1)
    want = 1.0 - math.sqrt(2 * (2 / 3) * log_term / 4) - 7 * 2 * log_term / (3 * 3)
    assert bernstein_lower_bound(x, 2.0, 0.1) == pytest.approx(want)


def test_hcope_predicted_bounds_equal_the_direct_computation():
    rng = seeded(4)
    x = rng.exponential(size=37) * (rng.random(37) < 0.7)
    thresholds = np.concatenate([np.unique(x[x > 0]), [0.01, 10.0]])
    delta, n_post = 0.05, 500
    direct = []
    for c in thresholds:
        y = np.minimum(x, c)
        direct.append(y.mean() - math.sqrt(2 * y.var(ddof=1) * math.log(2 / delta) / n_post)
                      - 7 * c * math.log(2 / delta) / (3 * (n_post - 1)))
    np.testing.assert_allclose(predicted_bounds(x, thresholds, n_post, delta), direct, rtol=1e-10, atol=1e-12)


def test_hcope_bound_holds_for_heavy_tailed_terms():
    # X = w G with a log-normal weight (mean 1) and G uniform on [0, 1]: E X = 1/2. 200 seeded repetitions.
    rng = seeded(6)
    held = 0
    for r in range(200):
        w = rng.lognormal(-2.0, 2.0, 400)  # mean exp(-2 + 2) = 1, heavy tail
        x = w * rng.random(400)
        bound, c, n_pre, n_post = hcope_lower_bound(x, 0.95, seeded(100 + r))
        held += bound <= 0.5
        assert (n_pre, n_post) == (20, 380) and c > 0
    assert held / 200 >= 0.95  # a bound at 95%: it may be conservative, never below


# ---------------------------------------------------------------------------------------------------------------
# The bootstrap's wiring
# ---------------------------------------------------------------------------------------------------------------

def blackjack_logs(n_episodes, seed, target=None):
    env = mcrl.make("Blackjack-v1")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), n_episodes, seed=seed)
    return OffPolicyBatch.from_policy(episodes, target or mcrl.blackjack_threshold_policy(18))


def test_resampled_values_recompute_every_self_normaliser():
    data = blackjack_logs(300, seed=2)
    prepared = prepare_estimators(data, SIX, seed=seeded(3))
    counts = np.stack([np.bincount(row, minlength=300) for row in seeded(5).integers(0, 300, (4, 300))])
    got = prepared.resampled_values(counts)
    dr_terms = prepared.terms().by_estimator["dr"]
    for b in range(4):
        for j, name in enumerate(SIX):
            if name == "dr":  # the Qs stay the splits' fits: dr is linear, the resample's mean of the episodes' terms
                want = counts[b] @ dr_terms / counts[b].sum()
            elif name == "wdr":  # self-normalised over both folds: the single pass with these corrections
                want = prepared.main.values(counts[b])[ESTIMATORS.index("wdr")]
            else:
                want = estimate(data, name, counts=counts[b])
            assert got[j, b] == pytest.approx(want, rel=1e-12), name


def test_percentile_interval_is_the_quantiles_of_the_resampled_estimates():
    data = blackjack_logs(200, seed=7)
    prepared = prepare_estimators(data, ("wis", "wpdis"))
    values, n_resamples = prepared.values(), 500
    columns = [ESTIMATORS.index("wis"), ESTIMATORS.index("wpdis")]
    distribution = bootstrap_estimates([prepared.main], n_resamples, seeded(11))[0][:, columns].T
    boot = bootstrap_intervals(distribution, np.array([values["wis"], values["wpdis"]]), [np.zeros(200)] * 2,
                               jackknife=None, method="bootstrap-percentile", confidence_level=0.9)
    counts = resample_counts_reference(resampling_terms(prepared.main)[0], n_resamples, seeded(11))
    manual = np.array([[estimate(data, name, counts=row) for row in counts] for name in ("wis", "wpdis")])
    np.testing.assert_allclose(boot.distribution, manual, rtol=1e-12)
    np.testing.assert_allclose(boot.low, np.quantile(manual, 0.05, axis=1), rtol=1e-12)
    np.testing.assert_allclose(boot.high, np.quantile(manual, 0.95, axis=1), rtol=1e-12)
    np.testing.assert_allclose(boot.standard_error, manual.std(axis=1, ddof=1), rtol=1e-12)


def test_the_bootstrap_is_the_same_on_one_or_two_threads_and_pairs_two_targets():
    data = blackjack_logs(300, seed=3)
    other = OffPolicyBatch.from_policy(data.episodes, mcrl.blackjack_threshold_policy(20))
    inputs = [prepare_estimators(d, SIX).main for d in (data, other)]
    one = bootstrap_estimates(inputs, 100, seeded(4), threads=1)
    two = bootstrap_estimates(inputs, 100, seeded(4), threads=2)
    np.testing.assert_array_equal(one, two)
    alone = bootstrap_estimates(inputs[1:], 100, seeded(4), threads=1)
    np.testing.assert_array_equal(one[1], alone[0])  # the same counts for both targets: a paired resample


def test_the_jackknife_leaves_each_episode_out():
    data = blackjack_logs(40, seed=6)
    prepared = prepare_estimators(data, SIX)
    jack = jackknife_estimates(prepared.main)
    for i in (0, 17, 39):
        counts = np.ones(40)
        counts[i] = 0.0
        for name in ("ois", "wis", "pdis", "wpdis"):  # dr and wdr keep the Qs fitted on every episode
            want = estimate(data, name, counts=counts)
            assert jack[i, ESTIMATORS.index(name)] == pytest.approx(want, rel=1e-12), name


def test_bca_acceleration_from_influence_values_agrees_with_the_jackknife(monkeypatch):
    data = blackjack_logs(1500, seed=8)
    jackknife = evaluate_estimators(data, SIX, ci="bootstrap-bca", n_resamples=1000, seed=seeded(1))
    monkeypatch.setattr(_intervals, "JACKKNIFE_MAX_EPISODES", 0)
    influence = evaluate_estimators(data, SIX, ci="bootstrap-bca", n_resamples=1000, seed=seeded(1))
    for name in SIX:
        a, b = jackknife[name], influence[name]
        assert "BCa acceleration from the jackknife" in a.notes
        assert "BCa acceleration from the influence values" in b.notes
        width = a.ci[1] - a.ci[0]
        # same resamples; the two accelerations differ by O(1/n), so the endpoints move by a small share of it
        assert abs(a.ci[0] - b.ci[0]) < 0.03 * width and abs(a.ci[1] - b.ci[1]) < 0.03 * width, name


# ---------------------------------------------------------------------------------------------------------------
# Coverage against the exact value
# ---------------------------------------------------------------------------------------------------------------

def coverage_env() -> Environment:
    """Three states in a row, at most 3 steps. Action 0: reward 1 or 0 (even odds), next state. Action 1: reward 2
    (0.42) or 0 (0.28) and next state, or the episode ends at once with 0 (0.3). Returns lie in [0, 6]."""
    outcomes = []
    for s in range(3):
        end, nxt = s == 2, min(s + 1, 2)
        outcomes.append([[(0.5, nxt, 1.0, end), (0.5, nxt, 0.0, end)],
                         [(0.42, nxt, 2.0, end), (0.28, nxt, 0.0, end), (0.3, s, 0.0, True)]])
    model = TabularMDP.from_outcomes(outcomes, np.array([1.0, 0.0, 0.0]))
    return Environment("coverage-chain", {}, StateSpace.discrete(3), 2, max_steps=10,
                       kernel_params=model.kernel_params(), model=model)


REPETITIONS, EPISODES = 400, 200


@pytest.fixture(scope="module")
def coverage():
    """Share of REPETITIONS seeded data sets of EPISODES uniform-behaviour episodes whose interval holds the exact
    value, per (method, estimator)."""
    env = coverage_env()
    target = mcrl.TabularPolicy(np.array([[0.8, 0.2], [0.3, 0.7], [0.6, 0.4]]), np.ones(3, bool), env.state_space)
    truth = mcrl.evaluate_policy(env.model, target).start_value
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), REPETITIONS * EPISODES, seed=11)
    data = OffPolicyBatch.from_policy(episodes, target)
    generators = spawn_generators(5, REPETITIONS)
    hits: dict[tuple[str, str], list[bool]] = {}
    for r in range(REPETITIONS):
        run = subset(data, np.arange(r * EPISODES, (r + 1) * EPISODES))
        for ci in ("t", "bootstrap-percentile", "bootstrap-bca"):
            for name, e in evaluate_estimators(run, SIX, ci=ci, n_resamples=1000, seed=generators[r]).items():
                hits.setdefault((ci, name), []).append(e.ci[0] <= truth <= e.ci[1])
        for ci in ("bernstein", "hcope"):
            e = evaluate(run, "ois", ci=ci, clip=1.6, return_range=(0.0, 6.0), seed=generators[r])
            hits.setdefault((ci, "ois"), []).append(e.ci[0] <= truth <= e.ci[1])
    return {key: float(np.mean(v)) for key, v in hits.items()}


@pytest.mark.parametrize("ci", ["t", "bootstrap-percentile", "bootstrap-bca"])
def test_coverage_of_approximate_intervals_is_close_to_nominal(coverage, ci):
    # 400 repetitions: the binomial standard error of a 95% coverage is 0.011; allow 3.2 of them either side
    for name in SIX:
        assert abs(coverage[(ci, name)] - 0.95) <= 0.035, (ci, name, coverage[(ci, name)])


@pytest.mark.parametrize("ci", ["bernstein", "hcope"])
def test_coverage_of_finite_sample_bounds_is_at_least_nominal(coverage, ci):
    assert coverage[(ci, "ois")] >= 0.95 - 0.02, coverage[(ci, "ois")]


@pytest.fixture(scope="module")
def example_5_4_logs():
    env = mcrl.make("Blackjack-v1")
    start = np.zeros(env.model.n_states)
    start[model_state(13, 2, 1)] = 1.0
    model = dataclasses.replace(env.model, initial_probs=start)
    from_start = Environment("Blackjack-13-2-ace", {}, env.state_space, env.n_actions, env.max_steps,
                             model.kernel_params(), model)
    target = mcrl.blackjack_threshold_policy(20)
    truth = mcrl.evaluate_policy(env.model, target).v[env.state_space.index((13, 2, 1))]
    episodes = mcrl.simulate(from_start, mcrl.uniform_policy(env.state_space, 2), 5000, seed=504)
    return OffPolicyBatch.from_policy(episodes, target), truth


@pytest.mark.parametrize("ci", ["t", "bootstrap-bca"])
def test_example_5_4_estimates_agree_with_the_exact_value_within_their_intervals(example_5_4_logs, ci):
    data, truth = example_5_4_logs
    for name, e in evaluate_estimators(data, SIX, ci=ci, confidence_level=0.99, seed=seeded(3)).items():
        assert e.ci[0] <= truth <= e.ci[1], (name, e.value, e.ci)
        assert e.ci[1] - e.ci[0] < 0.3, name  # and the interval says something
    bound = evaluate(data, "ois", ci="hcope", return_range=(-1.0, 1.0), seed=seeded(3))
    assert -1.0 < bound.ci[0] <= truth and bound.ci[1] == math.inf


# ---------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------

def test_undefined_resamples_are_reported():
    env = mcrl.make("mcrl/InfiniteVariance-v0")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), 15, seed=2)
    data = OffPolicyBatch.from_policy(episodes, mcrl.deterministic_policy(env.state_space, np.array([0]), 2))
    consistent = int((np.exp(np.add.reduceat(data.log_ratio, episodes.offsets[:-1])) > 0).sum())
    assert consistent == 1  # so about (14/15)^15 = 36% of the resamples draw no consistent episode
    e = evaluate(data, "wis", ci="bootstrap-percentile", n_resamples=500, seed=seeded(2))
    assert e.value == 1.0 and all(math.isnan(x) for x in e.ci)
    assert any("no episode with positive weight" in note for note in e.notes)


def test_estimate_states_its_assumptions_and_serialises_to_json():
    data = blackjack_logs(500, seed=3)
    results = evaluate_estimators(data, SIX, ci="t", seed=seeded(4))
    for name, e in results.items():
        assert e.estimator == name and e.ci_method == "t" and e.confidence_level == 0.95
        assert e.confidence_interval() == e.ci and e.ci[0] < e.value < e.ci[1]
        assert any("Student t" in text for text in e.assumptions)
        json.dumps(e.to_dict(), allow_nan=False)
    assert results["wis"].n_episodes == 500 and results["dr"].n_episodes == 500
    assert any("cross-fitted" in text for text in results["wdr"].assumptions)
    hcope = evaluate(data, "ois", ci="hcope", seed=seeded(4))
    assert hcope.to_dict()["ci"][1] is None and any("taken from the logs" in n for n in hcope.notes)


def two_episodes():
    """One state, b = (0.5, 0.5), pi = (0.8, 0.2). Episode 1: actions 0, 0, rewards 1, 2 (ratios 1.6, 1.6);
    episode 2: action 1, reward 4 (ratio 0.4). Unclipped episode weights 2.56 and 0.4; clipped at 1.5: 2.25."""
    batch = mcrl.EpisodeBatch([0, 2, 3], [0, 0, 0], [0, 0, 1], [1.0, 2.0, 4.0], [False, True, True],
                              [False, False, False], np.log([0.5, 0.5, 0.5]), StateSpace.discrete(1), 2)
    target = mcrl.TabularPolicy(np.array([[0.8, 0.2]]), np.ones(1, bool), batch.state_space)
    return OffPolicyBatch.from_policy(batch, target)


def test_clipping_report_by_hand():
    e = evaluate(two_episodes(), "ois", ci="t", clip=1.5)
    report = e.clipping
    assert report.steps_clipped_share == pytest.approx(2 / 3) and report.episodes_affected_share == pytest.approx(0.5)
    assert report.removed_weight_share == pytest.approx((2.56 - 2.25) / 2.96)
    assert report.mean_removed_weight == pytest.approx((2.56 - 2.25) / 2)
    assert report.ois_bias_bound == pytest.approx((2.56 - 2.25) / 2 * 4)
    assert "biased downward" in report.bias and report.bias in e.assumptions
    unclipped = evaluate(two_episodes(), "ois", ci="t").clipping
    assert not unclipped.active and unclipped.removed_weight_share == 0.0


def test_same_generator_gives_the_same_intervals():
    data = blackjack_logs(300, seed=5)
    a = evaluate_estimators(data, SIX, n_resamples=300, seed=seeded(9))
    b = evaluate_estimators(data, SIX, n_resamples=300, seed=seeded(9))
    c = evaluate_estimators(data, SIX, n_resamples=300, seed=seeded(10))
    assert all(a[name] == b[name] for name in SIX)
    assert any(a[name].ci != c[name].ci for name in SIX)


def test_auto_interval_is_the_bootstrap_within_the_budget_and_t_beyond(monkeypatch):
    data = blackjack_logs(300, seed=5)
    # past the small logs (t-jackknife there: tests/test_interval_coverage.py), as if 300 episodes were many
    monkeypatch.setattr(_intervals, "SMALL_LOG_EPISODES", data.episodes.n_episodes - 1)
    auto = evaluate_estimators(data, SIX, n_resamples=300, seed=seeded(9))
    bca = evaluate_estimators(data, SIX, ci="bootstrap-bca", n_resamples=300, seed=seeded(9))
    for name in SIX:
        assert auto[name].ci_method == "bootstrap-bca" and auto[name].ci == bca[name].ci
        assert auto[name].notes == (f"interval chosen by log size (ci auto): bootstrap-bca, as "
                                    f"{data.episodes.n_steps:,} steps x 300 resamples is within the bootstrap "
                                    f"budget of {_intervals.BOOTSTRAP_BUDGET:,} step-resamples", *bca[name].notes)
    monkeypatch.setattr(_intervals, "BOOTSTRAP_BUDGET", data.episodes.n_steps * 300 - 1)
    past = evaluate_estimators(data, SIX, n_resamples=300, seed=seeded(9))
    t = evaluate_estimators(data, SIX, ci="t", n_resamples=300, seed=seeded(9))
    for name in SIX:
        assert past[name].ci_method == "t" and past[name].ci == t[name].ci
        assert past[name].notes[0].startswith("interval chosen by log size (ci auto): t (delta method")
        assert "ci bootstrap-bca forces the bootstrap" in past[name].notes[0]
    comparison = compare_targets(data, data, "wis", n_resamples=300, seed=seeded(1))
    assert comparison.ci_method == "t" and comparison.notes[0].startswith("interval chosen by log size")


def test_chosen_interval_keeps_a_requested_method():
    for ci in ("bootstrap-bca", "bootstrap-percentile", "t", "bernstein", "hcope"):
        assert _intervals.chosen_interval(ci, 10**9, 2000) == (ci, [])
    assert _intervals.chosen_interval("auto", 50_000, 2000)[0] == "bootstrap-bca"
    assert _intervals.chosen_interval("auto", 50_001, 2000)[0] == "t"


# ---------------------------------------------------------------------------------------------------------------
# Comparing two targets
# ---------------------------------------------------------------------------------------------------------------

def test_comparing_a_target_with_itself_gives_zero_difference():
    data = blackjack_logs(400, seed=6)
    for ci in ("t", "bootstrap-percentile"):
        c = compare_targets(data, data, "wis", ci=ci, n_resamples=300, seed=seeded(1))
        assert c.difference == 0.0 and c.ci == (0.0, 0.0) and c.standard_error == 0.0


@pytest.mark.parametrize("ci", ["t", "bootstrap-bca"])
def test_paired_interval_of_close_targets_is_narrower_than_unpaired(ci):
    env = mcrl.make("Blackjack-v1")
    data_a = blackjack_logs(3000, seed=7, target=mcrl.blackjack_threshold_policy(18))
    data_b = OffPolicyBatch.from_policy(data_a.episodes, mcrl.blackjack_threshold_policy(19))
    c = compare_targets(data_a, data_b, "wpdis", ci=ci, seed=seeded(2))
    assert c.difference == pytest.approx(c.a.value - c.b.value)
    assert c.a.value == pytest.approx(estimate(data_a, "wpdis")) and c.b.value == estimate(data_b, "wpdis")
    unpaired = math.hypot(c.a.ci[1] - c.a.ci[0], c.b.ci[1] - c.b.ci[0])
    assert c.ci[1] - c.ci[0] < 0.8 * unpaired
    truth = (mcrl.evaluate_policy(env.model, mcrl.blackjack_threshold_policy(18)).start_value
             - mcrl.evaluate_policy(env.model, mcrl.blackjack_threshold_policy(19)).start_value)
    assert c.ci[0] <= truth <= c.ci[1]
    json.dumps(c.to_dict(), allow_nan=False)


def test_paired_comparison_with_fitted_q_uses_the_same_folds():
    data_a = blackjack_logs(600, seed=8, target=mcrl.blackjack_threshold_policy(17))
    data_b = OffPolicyBatch.from_policy(data_a.episodes, mcrl.blackjack_threshold_policy(20))
    c = compare_targets(data_a, data_b, "dr", ci="t", seed=seeded(3))
    assert c.n_episodes == c.a.n_episodes == c.b.n_episodes == 600
    assert c.difference == pytest.approx(c.a.value - c.b.value) and c.ci[0] < c.difference < c.ci[1]
    assert c.standard_error < math.hypot(c.a.standard_error, c.b.standard_error)


@pytest.mark.parametrize("ci", ["bootstrap-bca", "bootstrap-percentile", "t", "t-jackknife"])
def test_from_the_same_seed_the_comparisons_target_row_is_its_estimate(ci):
    # one interval per estimate in a run: the same Q splits and resamples, so the same value, error and interval
    data_a = blackjack_logs(600, seed=13)
    data_b = OffPolicyBatch.from_policy(data_a.episodes, mcrl.blackjack_threshold_policy(17))
    return_range = (-1.5, 1.5) if ci == "t-jackknife" else None  # wis's logit scale, given to both
    estimates = evaluate_estimators(data_a, SIX, ci=ci, n_resamples=300, seed=seeded(4), return_range=return_range)
    for name in ("wis", "dr"):
        row = compare_targets(data_a, data_b, name, ci=ci, n_resamples=300, seed=seeded(4),
                              return_range=return_range).a
        assert (row.value, row.standard_error, row.ci) == (estimates[name].value, estimates[name].standard_error,
                                                           estimates[name].ci), name


def test_cross_fit_splits_used_is_the_count_the_q_was_averaged_over(monkeypatch):
    from mcrl.ope import _estimators

    data = blackjack_logs(300, seed=5)
    for work, splits in ((10 ** 6, 32), (5 * data.episodes.n_steps + 1, 5)):  # the most splits, then fewer
        monkeypatch.setattr(_estimators, "CROSS_FIT_WORK", work)  # one rule for the fit and for the record
        q_source = [a for a in evaluate(data, "dr", ci="t").assumptions if a.startswith("Q cross-fitted")][0]
        assert f"each fold of {splits} random splits" in q_source
        assert _intervals.cross_fit_splits_used(data, ("wis", "dr")) == splits
    assert _intervals.cross_fit_splits_used(data, ("dr",), cross_fit_splits=3) == 3
    assert _intervals.cross_fit_splits_used(data, ("ois", "wis")) is None  # no Q
    assert _intervals.cross_fit_splits_used(data, ("dr",), q_model=np.zeros((704, 2))) is None  # a given Q


# ---------------------------------------------------------------------------------------------------------------
# Measured coverage in the notes
# ---------------------------------------------------------------------------------------------------------------

def test_coverage_note_quotes_every_log_kind_at_its_nearest_size():
    table = _intervals.MEASURED_COVERAGE[("bootstrap-bca", "wis")]
    # 3,000 episodes: 2,000 is nearer than 36,496 (in ratio) for every kind; FrozenLake's undercoverage is not hidden
    note = _intervals.coverage_note("wis", "bootstrap-bca", 3000)
    assert note.startswith(f"measured coverage: at 2,000 episodes this method covered {table[2000][0]:.1f}% in our "
                           "experiment (1,000 seeded logs of stick20")
    assert f"; {table[2000][2]:.1f}% on FrozenLake logs with rare successes" in note
    assert note.endswith("; each figure is at the size measured nearest (in ratio) to this log's 3,000 episodes")
    # 20,000: stick20 was measured at 36,496 too; the other kinds only up to 2,000, quoted with their size
    note = _intervals.coverage_note("wis", "bootstrap-bca", 20_000)
    assert note.startswith(f"measured coverage: at 36,496 episodes this method covered {table[36_496][0]:.1f}% in our "
                           "experiment (2,000 seeded logs of stick20")
    assert (f"; {table[2000][1]:.1f}% at 2,000 episodes (1,000 seeded logs) for a target nearer the behaviour"
            in note)
    assert f"; {table[2000][2]:.1f}% at 2,000 episodes (1,000 seeded logs) on FrozenLake logs" in note
    t_note = _intervals.coverage_note("wis", "t", 3000)  # four kinds; FrozenLake's 92.2% at 2,000
    assert "; 92.2% on FrozenLake logs" in t_note and "on racetrack logs" in t_note


def test_of_two_sizes_as_near_the_note_takes_the_worse_coverage():
    table = {100: (95.0, 96.0), 400: (93.0, 97.0)}  # 200 episodes: a factor 2 from both
    assert _intervals.nearest_measured_size(table, 0, 200) == 400
    assert _intervals.nearest_measured_size(table, 1, 200) == 100
    assert _intervals.nearest_measured_size(table, 0, 150) == 100


# ---------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------

def test_bad_interval_options_raise_one_line_errors():
    data = blackjack_logs(50, seed=9)
    other = blackjack_logs(50, seed=10)
    cases = [
        (lambda: evaluate(data, "wis", ci="jackknife"), "unknown interval method"),
        (lambda: evaluate(data, "wis", confidence_level=1.0), r"must be in \(0, 1\)"),
        (lambda: evaluate(data, "wis", n_resamples=10), "n_resamples must be an integer >= 100"),
        (lambda: evaluate(data, "wis", n_resamples=10 ** 9), "n_resamples \\(--resamples\\) 1,000,000,000 is more than "
                                                               "10,000,000: .* \\(52.2 GiB for one\\)"),
        (lambda: evaluate(data, "wis", ci="bernstein"), "bernstein needs per-episode terms of known range"),
        (lambda: evaluate(data, "ois", ci="bernstein"), "unbounded without clip or truncate"),
        (lambda: evaluate(data, "ois", ci="hcope", return_range=(0.0, 1.0)), "lies outside return_range"),
        (lambda: evaluate(data, "ois", ci="hcope", return_range=(1.0, -1.0)), "low < high"),
        (lambda: compare_targets(data, other, "wis"), "same logs"),
        (lambda: compare_targets(data, data, "wis", ci="hcope"), "unknown interval method"),
        (lambda: compare_targets(data, data, "dr", q_model_a=np.zeros((704, 2))), "for both targets or"),
    ]
    for call, message in cases:
        with pytest.raises(McrlInputError, match=message) as info:
            call()
        assert "\n" not in str(info.value)



def test_evaluate_and_estimate_draw_the_same_q_split_from_a_generator():
    data = blackjack_logs(200, seed=11)
    e = evaluate(data, "wdr", ci="t", seed=seeded(12))
    assert e.value == estimate(data, "wdr", seed=seeded(12))
    assert evaluate(data, "wdr", ci="t").value == estimate(data, "wdr")  # default: seed 0 for both
