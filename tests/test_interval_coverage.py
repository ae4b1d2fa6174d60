"""The small-log default interval (issue 17): Student t with jackknife standard errors, wis on the logit scale of the
return range; how ``ci="auto"`` chooses it; the measured coverage in the notes; a small seeded coverage check.

Hand cases use one state, ``b = (0.5, 0.5)``, ``pi = (0.8, 0.2)`` and one-step episodes, so every leave-one-out
estimate is a fraction computed below. Every random quantity comes from fixed seeds.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import mcrl
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import t_interval_of_mean, t_quantile
from mcrl.ope import _intervals
from mcrl.ope._bootstrap import jackknife_estimates
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import episode_contributions, prepare_estimators
from mcrl.ope._intervals import (
    COVERAGE_REPETITIONS,
    MEASURED_COVERAGE,
    chosen_interval,
    compare_targets,
    coverage_note,
    evaluate_estimators,
    jackknife_standard_errors,
    kurtosis_degrees_of_freedom,
    logit_t_interval,
)
from mcrl.ope._names import CI_METHODS, ESTIMATORS

SIX = ("ois", "wis", "pdis", "wpdis", "dr", "wdr")


def seeded(seed: int) -> np.random.Generator:
    return spawn_generators(seed, 1)[0]


def one_step_episodes(actions, rewards):
    """One state, b = (0.5, 0.5), pi = (0.8, 0.2): action 0 has ratio 1.6, action 1 ratio 0.4."""
    n = len(actions)
    batch = mcrl.EpisodeBatch(np.arange(n + 1), np.zeros(n, int), actions, np.asarray(rewards, float),
                              np.ones(n, bool), np.zeros(n, bool), np.log(np.full(n, 0.5)), StateSpace.discrete(1), 2)
    target = mcrl.TabularPolicy(np.array([[0.8, 0.2]]), np.ones(1, bool), batch.state_space)
    return OffPolicyBatch.from_policy(batch, target)


def blackjack_logs(n_episodes, seed, target=None):
    env = mcrl.make("Blackjack-v1")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), n_episodes, seed=seed)
    return OffPolicyBatch.from_policy(episodes, target or mcrl.blackjack_threshold_policy(20))


# ---------------------------------------------------------------------------------------------------------------
# The formulas by hand
# ---------------------------------------------------------------------------------------------------------------

def test_three_episode_jackknife_interval_by_hand():
    # weights 1.6, 1.6, 0.4; returns 1, 3, 0. wis = 6.4 / 3.6 = 16/9; leaving out each episode in turn:
    # 4.8 / 2.0 = 2.4, 1.6 / 2.0 = 0.8, 6.4 / 3.2 = 2.0 (mean 26/15; deviations 2/3, -14/15, 4/15), so
    # se_J^2 = (2/3)(100 + 196 + 16) / 225 = 208 / 225.
    data = one_step_episodes([0, 0, 1], [1.0, 3.0, 0.0])
    results = evaluate_estimators(data, ("ois", "wis", "wpdis"), ci="t-jackknife")
    wis = results["wis"]
    assert wis.value == pytest.approx(16 / 9)
    se = math.sqrt(208 / 225)
    assert wis.standard_error == pytest.approx(se)
    delta_method = math.sqrt(sum((3 * w * (g - 16 / 9) / 3.6) ** 2 for w, g in ((1.6, 1), (1.6, 3), (0.4, 0))) / 6)
    assert wis.standard_error > delta_method  # the leverage of the heavy episodes widens it
    # wis on the logit scale of the logged returns' range [0, 3]: p = 16/27
    p = 16 / 27
    half = t_quantile(0.95, 2) * se / (3 * p * (1 - p))
    centre = math.log(p / (1 - p))
    assert wis.ci == pytest.approx((3 / (1 + math.exp(-(centre - half))), 3 / (1 + math.exp(-(centre + half)))))
    assert 0 < wis.ci[0] < wis.value < wis.ci[1] < 3
    assert "interval on the logit scale of the return range [0, 3] (of the logged returns)" in wis.notes
    wider = evaluate_estimators(data, ("wis",), ci="t-jackknife", return_range=(-3.0, 6.0))["wis"]
    p_wide = (16 / 9 + 3) / 9
    half_wide = t_quantile(0.95, 2) * se / (9 * p_wide * (1 - p_wide))
    centre_wide = math.log(p_wide / (1 - p_wide))
    assert wider.ci == pytest.approx((-3 + 9 / (1 + math.exp(-(centre_wide - half_wide))),
                                      -3 + 9 / (1 + math.exp(-(centre_wide + half_wide)))))
    assert "interval on the logit scale of the return range [-3, 6] (given)" in wider.notes
    # wpdis equals wis on one-step episodes; with every reward >= 0 its interval is on the log scale
    wpdis = results["wpdis"]
    assert wpdis.value == pytest.approx(16 / 9) and wpdis.standard_error == pytest.approx(se)
    half_log = t_quantile(0.95, 2) * se / (16 / 9)
    assert wpdis.ci == pytest.approx((16 / 9 * math.exp(-half_log), 16 / 9 * math.exp(half_log)))
    # ois is a mean: its jackknife standard error is s / sqrt(n), the t interval's; its terms w G = 1.6, 4.8, 0 are
    # all >= 0, so the interval is on the log scale: value exp(-/+ t se / value), value = 6.4 / 3
    t = evaluate_estimators(data, ("ois",), ci="t")["ois"]
    ois = results["ois"]
    assert ois.standard_error == pytest.approx(t.standard_error, rel=1e-12)
    half = t_quantile(0.95, 2) * t.standard_error / (6.4 / 3)
    assert ois.ci == pytest.approx((6.4 / 3 * math.exp(-half), 6.4 / 3 * math.exp(half)), rel=1e-12)
    assert ois.ci[0] > 0 and ois.ci[1] - ois.value > ois.value - ois.ci[0]


def test_edgeworths_quantile_by_hand_and_never_below_students():
    z = float(t_quantile(0.95, 99))
    rng = seeded(3)
    skewed = rng.exponential(size=100)  # right-skewed: the interval widens beyond Student's
    n, g, k = 100, *_intervals.skewness_and_excess_kurtosis(skewed)
    d = skewed - skewed.mean()
    m2 = np.mean(d ** 2)
    assert (g, k) == pytest.approx((np.mean(d ** 3) / m2 ** 1.5, np.mean(d ** 4) / m2 ** 2 - 3))
    q = z * (k * (z * z - 3) / 12 - g * g * (z ** 4 + 2 * z * z - 3) / 18 - (z * z + 3) / 4)
    assert _intervals.edgeworth_t_quantile(skewed, 0.95) == pytest.approx(z - q / n) and z - q / n > z
    equal = np.full(100, 0.25)  # no skewness or kurtosis: only the normal-to-t part, (z^2 + 3) / (4 n) wider
    assert _intervals.edgeworth_t_quantile(equal, 0.95) == pytest.approx(z * (1 + (z * z + 3) / 400))
    symmetric_heavy = np.r_[-10.0, 10.0, np.zeros(98)]  # kurtosis 47, no skewness: q > 0, kept at Student's
    assert _intervals.edgeworth_t_quantile(symmetric_heavy, 0.95) == z


def test_heavy_tailed_terms_take_satterthwaites_degrees_of_freedom_by_hand():
    # nine terms 0 and one 1: mean 0.1, m2 = (9 * 0.01 + 0.81) / 10 = 0.09, m4 = (9 * 1e-4 + 0.6561) / 10 = 0.0657,
    # excess kurtosis 0.0657 / 0.0081 - 3 = 46 / 9, so nu = 2 / (2 / 9 + 46 / 90) = 30 / 11
    x = np.array([0.0] * 9 + [1.0])
    assert kurtosis_degrees_of_freedom(x) == pytest.approx(30 / 11, rel=1e-12)
    assert kurtosis_degrees_of_freedom(np.arange(10.0)) == 9  # lighter tails than the normal: n - 1
    assert kurtosis_degrees_of_freedom(np.ones(10)) == 9
    assert kurtosis_degrees_of_freedom(1e100 * x) == pytest.approx(30 / 11, rel=1e-12)  # no overflow of x^4
    # ois of ten one-step episodes, one of them rewarded: its terms w G are x * 1.6, the same kurtosis; every
    # reward >= 0, so the interval is on the log scale with t_{30/11}
    data = one_step_episodes([0] * 10, [0.0] * 9 + [1.0])
    ois = evaluate_estimators(data, ("ois",), ci="t-jackknife")["ois"]
    se = float(np.std(1.6 * x, ddof=1) / math.sqrt(10))
    assert ois.standard_error == pytest.approx(se, rel=1e-12)
    half = t_quantile(0.95, 30 / 11) * se / 0.16
    assert ois.ci == pytest.approx((0.16 * math.exp(-half), 0.16 * math.exp(half)), rel=1e-12)
    assert "Student t with 2.7 degrees of freedom, not 9: the terms are heavy tailed (Satterthwaite's degrees of " \
           "freedom for their excess kurtosis)" in ois.notes


def test_one_signed_rewards_put_ois_pdis_and_wpdis_on_the_log_scale_and_mixed_signs_take_edgeworths_t():
    positive = one_step_episodes([0, 0, 1, 1], [1.0, 0.0, 2.0, 0.0])
    negative = one_step_episodes([0, 0, 1, 1], [-1.0, 0.0, -2.0, 0.0])
    mixed = one_step_episodes([0, 0, 1, 1], [1.0, 0.0, -2.0, 0.0])
    names = ("ois", "pdis", "wpdis")
    up, down, both = (evaluate_estimators(d, names, ci="t-jackknife") for d in (positive, negative, mixed))
    terms = prepare_estimators(mixed, names).terms().by_estimator
    for name in names:
        assert up[name].ci == pytest.approx(tuple(-x for x in reversed(down[name].ci)), rel=1e-12)  # mirrored
        assert up[name].ci[0] > 0
        e = both[name]  # the linear scale: Student's quantile moved by Edgeworth's term, here wider than t_3's
        quantile = edgeworth_quantile_by_hand(terms[name])
        assert quantile > t_quantile(0.95, 3)
        assert e.ci == pytest.approx((e.value - quantile * e.standard_error, e.value + quantile * e.standard_error),
                                     rel=1e-12)
        assert f"t quantile {quantile:.3f}, not Student's {t_quantile(0.95, 3):.3f} for 3 degrees of freedom: moved " \
               "by Hall's 1/n Edgeworth term for the terms' skewness and kurtosis" in e.notes


def test_on_policy_and_ois_of_the_same_terms_get_the_same_interval():
    """A log whose target is its behaviour: ois's terms are on-policy's returns, and so is the interval (on-policy
    once took the linear scale and Edgeworth's quantile, ois the log scale)."""
    n = 30
    rewards = seeded(12).integers(0, 4, n).astype(float)  # skewed enough that the two scales differ
    rewards[:3] = 40.0
    episodes = mcrl.EpisodeBatch(np.arange(n + 1), np.zeros(n, int), np.zeros(n, int), rewards, np.ones(n, bool),
                                 np.zeros(n, bool), np.log(np.full(n, 0.5)), StateSpace.discrete(1), 2)
    data = OffPolicyBatch(episodes, episodes.behavior_logp)
    result = evaluate_estimators(data, ("on-policy", "ois"), ci="t-jackknife")
    assert result["on-policy"].value == pytest.approx(result["ois"].value, rel=1e-12)
    assert result["on-policy"].ci == pytest.approx(result["ois"].ci, rel=1e-12)
    assert result["on-policy"].ci[0] > 0  # the log scale: a mean of nonnegative returns keeps its sign


def test_jackknife_standard_errors_match_the_leave_one_out_kernel_and_the_mean_case():
    x = np.array([[1.0, 2.0, 4.0, 7.0]])
    loo = (x.sum() - x) / 3
    assert jackknife_standard_errors(loo)[0] == pytest.approx(np.std(x, ddof=1) / 2)
    data = blackjack_logs(150, seed=3)
    prepared = prepare_estimators(data, SIX, seed=seeded(1))
    leave_one_out = jackknife_estimates(prepared.main)
    by_hand = [prepared.main.values(np.where(np.arange(150) == i, 0.0, 1.0)) for i in (0, 7, 149)]
    np.testing.assert_allclose(leave_one_out[[0, 7, 149]], by_hand, rtol=1e-12)


def test_logit_interval_stays_inside_the_range_and_leans_away_from_the_near_end():
    low, high = logit_t_interval(-0.9, 0.2, 50, -1.0, 1.0, 0.95)
    assert -1.0 < low < -0.9 < high
    assert high - (-0.9) > (-0.9) - low  # room on the far side
    assert logit_t_interval(-1.0, 0.0, 50, -1.0, 1.0, 0.95) == (-1.0, -1.0)  # every weighted return at an end
    assert logit_t_interval(0.0, 0.0, 50, 0.0, 0.0, 0.95) == (0.0, 0.0)  # every return the same (no success)
    assert all(math.isnan(v) for v in logit_t_interval(0.0, math.nan, 50, -1.0, 1.0, 0.95))
    assert all(math.isnan(v) for v in logit_t_interval(0.0, 0.1, 1, -1.0, 1.0, 0.95))
    # far from both ends and with a small standard error it is the t interval
    low, high = logit_t_interval(0.0, 1e-4, 1000, -1.0, 1.0, 0.95)
    assert (low, high) == pytest.approx((-t_quantile(0.95, 999) * 1e-4, t_quantile(0.95, 999) * 1e-4), rel=1e-6)


def test_an_episode_holding_all_the_weight_leaves_the_wis_interval_undefined():
    data = one_step_episodes([0, 1, 1], [1.0, 0.0, 2.0])  # weights 1.6, 0.4, 0.4: no zero weight
    assert np.isfinite(evaluate_estimators(data, ("wis",), ci="t-jackknife")["wis"].ci).all()
    pi = mcrl.TabularPolicy(np.array([[1.0, 0.0]]), np.ones(1, bool), StateSpace.discrete(1))
    only = OffPolicyBatch.from_policy(data.episodes, pi)  # weights 2, 0, 0: without episode 0 wis is undefined
    e = evaluate_estimators(only, ("wis",), ci="t-jackknife")["wis"]
    assert all(math.isnan(v) for v in e.ci)
    assert any("holds all the weight" in note for note in e.notes)


# ---------------------------------------------------------------------------------------------------------------
# The default
# ---------------------------------------------------------------------------------------------------------------

def test_auto_gives_t_jackknife_on_small_logs_and_keeps_the_big_log_choice():
    assert "t-jackknife" in CI_METHODS
    assert chosen_interval("auto", 274, 2000, 200)[0] == "t-jackknife"
    assert chosen_interval("auto", 2740, 2000, _intervals.SMALL_LOG_EPISODES)[0] == "t-jackknife"
    assert chosen_interval("auto", 2741, 2000, _intervals.SMALL_LOG_EPISODES + 1)[0] == "bootstrap-bca"
    too_long = _intervals.JACKKNIFE_MAX_WORK // 1000 + 1  # 1,000 long episodes: t-jackknife, its se from influence
    assert chosen_interval("auto", too_long, 1000, 1000)[0] == "t-jackknife"  # values (covers better than BCa there)
    assert chosen_interval("auto", 50_001, 2000, 36_500)[0] == "t"
    assert chosen_interval("auto", 50_000, 2000)[0] == "bootstrap-bca"  # no episode count: as before
    assert chosen_interval("t-jackknife", 10**9, 2000, 10**6) == ("t-jackknife", [])


def edgeworth_quantile_by_hand(x: np.ndarray, confidence: float = 0.95) -> float:
    """``max(z - q(z) / n, z)``, Hall (1992) section 3.5's two-sided term about the t quantile, the moments written
    out."""
    n, mean = len(x), float(np.mean(x))
    m2, m3, m4 = (float(np.mean((x - mean) ** r)) for r in (2, 3, 4))
    g, k = m3 / m2 ** 1.5, m4 / m2 ** 2 - 3
    z = float(t_quantile(confidence, n - 1))
    q = z * (k * (z ** 2 - 3) / 12 - g ** 2 * (z ** 4 + 2 * z ** 2 - 3) / 18 - (z ** 2 + 3) / 4)
    return max(z - q / n, z)


def edgeworth_interval_by_hand(x: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """``mean -/+ (s / sqrt(n)) max(z - q(z) / n, z)``: the linear-scale interval of a mean's terms."""
    mean, half = float(np.mean(x)), float(np.std(x, ddof=1)) / math.sqrt(len(x)) * edgeworth_quantile_by_hand(x)
    return mean - half, mean + half


def test_the_default_on_a_small_log_is_t_jackknife_with_its_reason_and_measured_coverage():
    data = blackjack_logs(200, seed=5)
    auto = evaluate_estimators(data, SIX, seed=seeded(9))
    forced = evaluate_estimators(data, SIX, ci="t-jackknife", seed=seeded(9))
    for name in SIX:
        e = auto[name]
        assert e.ci_method == "t-jackknife" and e.ci == forced[name].ci
        assert e.notes[0].startswith("interval chosen by log size (ci auto): t-jackknife, as 200 episodes")
        assert e.notes[1:] == forced[name].notes
        assert "standard error from the jackknife (200 leave-one-out estimates)" in e.notes
        if name in ("dr", "wdr"):  # their terms carry the variance of the mean of 32 splits
            assert _intervals.SPLIT_VARIANCE_NOTE in e.notes
        if name in ("ois", "dr"):  # means (jackknife standard error s / sqrt(n)) on the linear scale: Edgeworth's t
            terms = episode_contributions(data, name, seed=seeded(9))
            assert e.ci == pytest.approx(edgeworth_interval_by_hand(terms), rel=1e-9)
            assert e.ci[0] < t_interval_of_mean(terms, 0.95)[0]  # never narrower than the t interval
        assert CI_METHODS and _intervals.CI_ASSUMPTIONS["t-jackknife"] in e.assumptions
        measured = MEASURED_COVERAGE[("t-jackknife", name)][200][0]
        assert e.notes[-1].startswith(f"measured coverage: at 200 episodes this method covered {measured:.1f}% in "
                                      "our experiment (")
        assert e.to_dict()["notes"][-1] == e.notes[-1]
    assert any("logit scale of the return range [-1, 1] (of the logged returns)" in note for note in auto["wis"].notes)


def test_the_same_seed_gives_the_same_bits_on_one_or_two_threads(monkeypatch):
    data = blackjack_logs(300, seed=2)
    runs = []
    for threads in ("1", "2"):
        monkeypatch.setenv("MCRL_THREADS", threads)
        runs.append(evaluate_estimators(data, SIX, seed=seeded(4)))
        runs.append(compare_targets(data, blackjack_logs(300, seed=2, target=mcrl.blackjack_threshold_policy(19)),
                                    "wdr", seed=seeded(4)))
    assert runs[0] == runs[2] and runs[1].to_dict() == runs[3].to_dict()


def test_paired_jackknife_comparison():
    data_a = blackjack_logs(400, seed=6)
    data_b = blackjack_logs(400, seed=6, target=mcrl.blackjack_threshold_policy(18))
    c = compare_targets(data_a, data_b, "wis", seed=seeded(1))
    assert c.ci_method == "t-jackknife" and c.notes[0].startswith("interval chosen by log size (ci auto): t-jack")
    column = ESTIMATORS.index("wis")
    jack = [jackknife_estimates(prepare_estimators(d, ("wis",)).main)[:, column] for d in (data_a, data_b)]
    se = jackknife_standard_errors((jack[0] - jack[1])[None, :])[0]
    assert c.standard_error == pytest.approx(se)
    terms = [prepare_estimators(d, ("wis",)).terms().by_estimator["wis"] for d in (data_a, data_b)]
    quantile = edgeworth_quantile_by_hand(terms[0] - terms[1])  # the difference is on the linear scale
    assert quantile > t_quantile(0.95, 399)  # most episodes have the same term for both targets: skewed differences
    half = quantile * se
    assert c.ci == pytest.approx((c.difference - half, c.difference + half))
    assert any(note.startswith(f"t quantile {quantile:.3f}, not Student's") for note in c.notes)
    single = evaluate_estimators(data_a, ("wis",), seed=seeded(1))["wis"]
    assert c.a.ci == pytest.approx(single.ci) and c.a.standard_error == pytest.approx(single.standard_error)
    itself = compare_targets(data_a, data_a, "wis", ci="t-jackknife")
    assert itself.difference == 0.0 and itself.ci == (0.0, 0.0)


def test_paired_dr_comparison_takes_edgeworths_t_as_the_single_estimates_do():
    data_a = blackjack_logs(400, seed=6)
    data_b = blackjack_logs(400, seed=6, target=mcrl.blackjack_threshold_policy(18))
    c = compare_targets(data_a, data_b, "dr", seed=seeded(1))
    assert c.ci_method == "t-jackknife"
    assert _intervals.SPLIT_VARIANCE_NOTE in c.notes and _intervals.SPLIT_VARIANCE_NOTE in c.a.notes
    # the same splits for both targets (one seed), so the difference's terms are the difference of theirs
    terms = [episode_contributions(data, "dr", seed=seeded(1)) for data in (data_a, data_b)]
    assert c.a.ci == pytest.approx(edgeworth_interval_by_hand(terms[0]), rel=1e-12)
    assert c.b.ci == pytest.approx(edgeworth_interval_by_hand(terms[1]), rel=1e-12)
    assert c.ci == pytest.approx(edgeworth_interval_by_hand(terms[0] - terms[1]), rel=1e-12)


def test_dr_with_one_split_or_a_given_q_takes_edgeworths_t_without_the_split_note():
    data = blackjack_logs(300, seed=8)
    one_split = evaluate_estimators(data, ("dr",), seed=seeded(2), cross_fit_splits=1)["dr"]
    terms = episode_contributions(data, "dr", seed=seeded(2), cross_fit_splits=1)
    assert one_split.ci == pytest.approx(edgeworth_interval_by_hand(terms), rel=1e-9)
    q = np.zeros((data.episodes.state_space.n, 2))  # a given Q: dr's terms are a plain mean
    given = evaluate_estimators(data, ("dr",), q_model=q)["dr"]
    assert given.ci == pytest.approx(edgeworth_interval_by_hand(episode_contributions(data, "dr", q_model=q)),
                                     rel=1e-9)
    assert _intervals.SPLIT_VARIANCE_NOTE not in one_split.notes + given.notes


# ---------------------------------------------------------------------------------------------------------------
# The note
# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("method", "results"), [("t-jackknife", "coverage-4000.json"), ("t", "coverage-4000.json"),
                                                   ("bootstrap-bca", "coverage-small.json")])
def test_measured_coverage_is_the_recorded_experiment(method, results):
    """The table the notes quote is the benchmark's result file, rounded (bench/bench_coverage.py --python-table):
    every size of the file, every log in the order of ``COVERAGE_LOGS``."""
    document = json.loads((Path(__file__).parents[1] / "bench" / "results" / results).read_text())
    envs = ("blackjack-stick20", "blackjack-near", "frozenlake", "racetrack")
    assert COVERAGE_REPETITIONS[method] == document["repetitions"]
    for name in SIX:
        recorded = {}
        for env in envs:
            for row in document["rows"]:
                if (row["env"], row["method"], row["estimator"]) == (env, method, name):
                    recorded.setdefault(row["episodes"], []).append(round(100 * row["coverage"], 1))
        table = {n: v for n, v in MEASURED_COVERAGE[(method, name)].items() if n != _intervals.SWITCH_EPISODES}
        assert table == {n: tuple(v) for n, v in recorded.items()}


def test_coverage_note_at_between_below_and_above_the_sizes_measured():
    table = MEASURED_COVERAGE[("t-jackknife", "wis")]
    sizes = sorted(table)
    first, second = sizes[0], sizes[1]
    at = coverage_note("wis", "t-jackknife", first)
    assert at.startswith(f"measured coverage: at {first:,} episodes this method covered {table[first][0]:.1f}% in "
                         "our experiment (4,000 seeded logs of stick20 from uniform-behaviour Blackjack; ")
    assert f"; {table[first][1]:.1f}% for a target nearer the behaviour" in at
    assert f"; {table[first][2]:.1f}% on FrozenLake logs with rare successes" in at
    assert f"; {table[first][3]:.1f}% on racetrack logs" in at
    bca = coverage_note("wis", "bootstrap-bca", first)  # a method of the 1,000-log table, on three logs
    assert "(1,000 seeded logs of" in bca and "racetrack" not in bca
    assert at.endswith("nominal 95%; bench/bench_coverage.py, docs/ope-estimators.md)")
    between = coverage_note("wis", "t-jackknife", first + 1)  # each log kind at the size nearest in ratio
    assert between.startswith(f"measured coverage: at {first:,} episodes this method covered {table[first][0]:.1f}% "
                              "in our experiment (4,000 seeded logs of ")
    assert between.endswith(f"nearest (in ratio) to this log's {first + 1:,} episodes")
    assert coverage_note("wis", "t-jackknife", second - 1).startswith(f"measured coverage: at {second:,} episodes")
    below = coverage_note("wis", "t-jackknife", first - 1)
    assert below.startswith(f"measured coverage: at {first:,} episodes")
    assert below.endswith(f"; this log's {first - 1:,} episodes are fewer than the smallest log measured")
    largest = max(MEASURED_COVERAGE[("bootstrap-bca", "wis")])
    above = coverage_note("wis", "bootstrap-bca", largest + 1)
    assert above.startswith(f"measured coverage: at {largest:,} episodes") and "(2,000 seeded logs of" in above
    assert above.endswith("are more than the largest log measured")
    assert coverage_note("wis", "bernstein", 200) is None and coverage_note("wis", "t-jackknife", 200, 0.9) is None


# ---------------------------------------------------------------------------------------------------------------
# Coverage, measured
# ---------------------------------------------------------------------------------------------------------------

def test_default_intervals_cover_stick20_on_200_episode_logs():
    # 200 seeded logs of 200 uniform-behaviour Blackjack episodes, stick20 (exact -0.350111), ois and wis with the
    # default interval. The binomial standard error of a 95% coverage over 200 logs is 1.54 points; we require
    # |coverage - 0.95| <= 3 standard errors (0.046). The old default (BCa) covered ois 92.7% at this size
    # (bench/bench_coverage.py, 1,000 logs), which this tolerance could not always tell apart; the 1,000-log figures
    # are in docs/ope-estimators.md.
    env = mcrl.make("Blackjack-v1")
    truth = mcrl.evaluate_policy(env.model, mcrl.blackjack_threshold_policy(20)).start_value
    hits = {"ois": 0, "wis": 0}
    repetitions = 200
    for child in np.random.SeedSequence(17).spawn(repetitions):
        logs_seed, interval_seed = child.spawn(2)
        data = blackjack_logs(200, seed=logs_seed)
        for name, e in evaluate_estimators(data, tuple(hits), seed=np.random.default_rng(interval_seed)).items():
            assert e.ci_method == "t-jackknife"
            hits[name] += int(e.ci[0] <= truth <= e.ci[1])
    tolerance = 3 * math.sqrt(0.95 * 0.05 / repetitions)
    for name, count in hits.items():
        assert abs(count / repetitions - 0.95) <= tolerance, (name, count)


def test_streamed_t_intervals_carry_the_measured_coverage_of_t(tmp_path):
    from mcrl.logs._parquet import write_episodes
    from mcrl.ope._streaming import evaluate_log

    env = mcrl.make("Blackjack-v1")
    path = tmp_path / "logs.parquet"
    write_episodes(mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), 500, seed=4), path)
    streamed = evaluate_log(path, mcrl.blackjack_threshold_policy(20), ("ois", "wis"), env=env)
    for name, e in streamed.estimates.items():
        assert e.ci_method == "t"
        assert e.notes[-1] == coverage_note(name, "t", 500)
        assert f"covered {MEASURED_COVERAGE[('t', name)][500][0]:.1f}% in our experiment" in e.notes[-1]
