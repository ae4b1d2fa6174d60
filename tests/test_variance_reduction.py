"""Variance reduction: each method unbiased (exact values), reducing variance where it claims to; twins; determinism."""

import json
import math

import numpy as np
import pytest
import scipy.stats

import mcrl
from conftest import tabular_env
from mcrl._core.rng import spawn_streams
from mcrl._core.stats import variance_reduction_factor
from mcrl.cli import main
from mcrl.exact._solvers import evaluate_policy
from mcrl.policies._tabular import deterministic_policy, uniform_policy
from mcrl.variance import _control_variates as cv
from mcrl.variance._crn import compare_policies
from mcrl.variance._episodes import simulate_uniform, simulate_uniform_reference
from mcrl.variance._estimates import clustered_ratio, clustered_ratio_reference
from mcrl.variance._prediction import plain_episodes, predict_variance_reduced
from mcrl.variance._uniforms import antithetic_uniforms

K_SE = 4.0
COLUMNS = ("offsets", "obs", "state", "action", "reward", "end_state", "terminated")


@pytest.fixture(scope="module")
def blackjack():
    return mcrl.make("Blackjack-v1")


@pytest.fixture(scope="module")
def stick20():
    return mcrl.blackjack_threshold_policy(20)


@pytest.fixture(scope="module")
def stick20_exact(blackjack, stick20):
    return evaluate_policy(blackjack.model, stick20)


def one_step_env(rewards):
    """One state, one action, one step: reward ``rewards[k]`` with probability ``1 / len(rewards)``, then the end."""
    p = 1.0 / len(rewards)
    return tabular_env([[[(p, 0, float(r), True) for r in rewards]]], [1.0])


def single_action(env):
    return deterministic_policy(env.state_space, np.zeros(env.state_space.n, np.int64), env.n_actions, "only")


def walk5():
    """Example 6.2's five-state walk from the centre, one action; v = (1..5) / 6."""
    outcomes = [[[(0.5, max(s - 1, 0), 0.0, s == 0), (0.5, min(s + 1, 4), 1.0 if s == 4 else 0.0, s == 4)]]
                for s in range(5)]
    return tabular_env(outcomes, [0, 0, 1, 0, 0])


def assert_same_episodes(a, b):
    for name in COLUMNS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# ------------------------------------------------------------------------------------------ the uniform-driven kernel

def test_kernel_matches_twin_on_blackjack_with_fallback_past_the_rows(blackjack, stick20):
    u = np.random.default_rng(1).random((400, 3))  # 3 columns: long hands run past them onto the generator
    args = (u, np.zeros((400, 0)))
    a = simulate_uniform(blackjack, stick20, *args, np.random.default_rng(5), np.random.default_rng(6), 100)
    b = simulate_uniform_reference(blackjack, stick20, *args, np.random.default_rng(5), np.random.default_rng(6), 100)
    assert_same_episodes(a, b)
    assert np.diff(a.offsets).max() > 2


def test_kernel_matches_twin_with_a_stochastic_policy_and_step_limit():
    env = mcrl.make("FrozenLake-v1")
    pi = uniform_policy(env.state_space, env.n_actions)
    rng = np.random.default_rng(2)
    env_u, policy_u = rng.random((150, 6)), rng.random((150, 5))
    a = simulate_uniform(env, pi, env_u, policy_u, np.random.default_rng(7), np.random.default_rng(8), 12)
    b = simulate_uniform_reference(env, pi, env_u, policy_u, np.random.default_rng(7), np.random.default_rng(8), 12)
    assert_same_episodes(a, b)
    assert (~a.terminated).any() and a.terminated.any()


def test_empty_rows_draw_exactly_what_simulate_draws(blackjack, stick20):
    batch = mcrl.simulate(blackjack, stick20, 2000, seed=3, n_streams=1)
    stream = spawn_streams(3, 1)[0]
    episodes = simulate_uniform(blackjack, stick20, np.zeros((2000, 0)), np.zeros((2000, 0)), stream.env,
                                stream.policy, blackjack.max_steps)
    np.testing.assert_array_equal(batch.offsets, episodes.offsets)
    np.testing.assert_array_equal(batch.state, episodes.obs)
    np.testing.assert_array_equal(batch.reward, episodes.reward)


def test_blackjack_dealer_reads_the_last_column(blackjack):
    """Stick at once; the dealer's uniform is the row's last column whatever the row's width."""
    stick = mcrl.blackjack_threshold_policy(0)
    rows = np.array([[0.5, 0.2, 0.2, 0.0], [0.5, 0.9, 0.9, BELOW]])
    episodes = simulate_uniform(blackjack, stick, rows, np.zeros((2, 0)), np.random.default_rng(0),
                                np.random.default_rng(0), 10)
    # the deal u = 0.5 is rank triple 1098: dealer 7, player 7 + 7. Dealer u = 0 is the first outcome (bust: the
    # player wins); u just below 1 the last possible one behind a 7 (21: the player's 14 loses)
    assert episodes.reward.tolist() == [1.0, -1.0]


BELOW = float(np.nextafter(1.0, 0.0))


# ------------------------------------------------------------------------------------------ hand-computed cases

def test_antithetic_pairs_cancel_exactly_on_a_two_outcome_step():
    env = one_step_env([0.0, 1.0])  # G(u) = [u >= 1/2], G(1 - u) = 1 - G(u)
    result = predict_variance_reduced(env, single_action(env), 400, method="antithetic", seed=4)
    assert result.start_value == 0.5 and result.start_standard_error == 0.0
    assert result.variance_reduction == np.inf and "are bounds, not measurements" in result.notes[0]


def test_antithetic_uniforms_are_mirrored_pairs():
    u = antithetic_uniforms(np.random.default_rng(0), 3, 2)
    np.testing.assert_allclose(u[0::2] + u[1::2], 1.0)


def test_td_control_variate_with_exact_values_has_zero_variance():
    env = walk5()
    pi = single_action(env)
    exact = evaluate_policy(env.model, pi)
    result = predict_variance_reduced(env, pi, 2000, method="td", seed=5, value=exact.v_model)
    assert abs(result.start_value - 0.5) < 1e-12 and result.start_standard_error < 1e-12
    visited = np.isfinite(result.values)
    np.testing.assert_allclose(result.values[visited], exact.v[visited], atol=1e-12)
    assert result.plain_start_standard_error > 0.01


def test_sampled_td_errors_telescope_to_the_return(blackjack, stick20, stick20_exact):
    """``V(S_0) + sum_t gamma^t delta_t`` with sampled deltas is ``G_0``: only the expected delta reduces variance."""
    episodes = plain_episodes(blackjack, stick20, np.random.SeedSequence(6), 500, 2, 100, 1)
    v = stick20_exact.v_model
    next_v = np.append(v[episodes.state[1:]], 0.0)
    next_v[episodes.offsets[1:] - 1] = 0.0
    delta = episodes.reward + next_v - v[episodes.state]
    sampled = v[episodes.state[episodes.offsets[:-1]]] + np.add.reduceat(delta, episodes.offsets[:-1])
    np.testing.assert_allclose(sampled, episodes.start_returns(1.0), atol=1e-12)


def test_td_corrected_rewards_match_their_twin(blackjack, stick20, stick20_exact):
    episodes = plain_episodes(blackjack, stick20, np.random.SeedSequence(7), 300, 2, 100, 1)
    v = np.random.default_rng(0).normal(size=blackjack.model.n_states)
    fast = cv.td_corrected_rewards(episodes, blackjack.model, v[None, :], 0.9, np.zeros(episodes.n_steps, np.int64))
    np.testing.assert_allclose(fast, cv.td_corrected_rewards_reference(episodes, blackjack.model, v, 0.9), atol=1e-12)


def test_clustered_ratio_matches_its_twin():
    rng = np.random.default_rng(3)
    unit, key, y = rng.integers(0, 30, 500), rng.integers(0, 7, 500), rng.normal(size=500)
    for fast, slow in zip(clustered_ratio(unit, key, y, 9), clustered_ratio_reference(unit, key, y, 9), strict=True):
        np.testing.assert_allclose(fast, slow, atol=1e-12)


def test_variance_reduction_factor_by_hand():
    plain = np.array([0.0, 1.0, 3.0, 4.0, 7.0])  # mean 3, squared deviations 9 4 0 1 16: variance 30 / 4
    method = np.array([1.0, 2.0, 2.5])  # mean 11/6, squared deviations 25/36 1/36 16/36: variance 7/12
    vrf, low, high = variance_reduction_factor(plain, method)
    assert vrf == pytest.approx((7.5 / 5) / (7 / 12 / 3))
    assert low < vrf < high
    assert variance_reduction_factor(plain, plain, paired=True) == (1.0, 1.0, 1.0)
    # independent samples: VRF_hat / VRF ~ F(nu_plain, nu_method); z of the plain terms (9 4 0 1 16) / 7.5 has
    # variance 1.0311..., so nu_plain = min(4, 10 / 1.0311) = 4, and the method's 3 units give nu_method = 2
    f = scipy.stats.f(4, 2)
    assert (low, high) == pytest.approx((vrf / f.ppf(0.975), vrf / f.ppf(0.025)), rel=1e-12)
    assert np.isnan(variance_reduction_factor(np.ones(4), np.ones(3))[0])  # 0 / 0: no factor
    assert variance_reduction_factor(plain, np.ones(3)) == (math.inf, math.inf, math.inf)


@pytest.mark.parametrize("replications", [2, 4, 32])
def test_the_factor_of_few_independent_units_covers(replications):
    # QMC's R replication means against plain episodes: the delta method gave R = 2 no width from the method side
    # (its z's are both 1/2) and covered 5%; normal unit means of variance 1/4, plain terms of variance 1, 200 each
    rng = np.random.default_rng(17)
    true_vrf = (1.0 / 200) / (0.25 / replications)
    covered = [low <= true_vrf <= high for low, high in (
        variance_reduction_factor(rng.normal(size=200), rng.normal(scale=0.5, size=replications))[1:]
        for _ in range(2000))]
    assert 0.935 <= np.mean(covered) <= 0.965  # 2,000 repetitions: a standard error of 0.5 points


# ------------------------------------------------------------------------------------------ unbiased, and reducing

@pytest.mark.parametrize("method", ["none", "antithetic", "qmc", "baseline", "td"])
def test_each_method_agrees_with_the_exact_start_value(blackjack, stick20, stick20_exact, method):
    result = predict_variance_reduced(blackjack, stick20, 40_000, method=method, seed=11)
    assert abs(result.start_value - stick20_exact.start_value) < K_SE * result.start_standard_error
    seen = result.visits >= 500
    error = np.abs(result.values[seen] - stick20_exact.v[seen])
    assert np.mean(error < 3.0 * result.standard_error[seen] + 1e-12) > 0.95  # td: states that stick have se ~ 0


@pytest.mark.parametrize("method", ["baseline", "td"])
def test_control_variates_reduce_variance_on_blackjack(blackjack, stick20, method):
    result = predict_variance_reduced(blackjack, stick20, 40_000, method=method, seed=12)
    low, _ = result.variance_reduction_interval
    assert low > (1.2 if method == "baseline" else 20.0)


def test_antithetic_reduces_variance_on_the_random_walk():
    env = walk5()  # the mirrored walk exits on the other side: pairs sum to 1 unless a walk outlives its row
    result = predict_variance_reduced(env, single_action(env), 4000, method="antithetic", seed=13)
    assert result.variance_reduction_interval[0] > 5.0
    assert abs(result.start_value - 0.5) < K_SE * result.start_standard_error


def test_qmc_reduces_variance_on_a_smooth_one_step_integrand():
    env = one_step_env(np.arange(64) / 63.0)
    result = predict_variance_reduced(env, single_action(env), 32 * 256, method="qmc", seed=14)
    assert abs(result.start_value - 0.5) < K_SE * result.start_standard_error
    assert result.variance_reduction_interval[0] > 10.0


def test_common_random_numbers_unbiased_and_reducing(blackjack, stick20, stick20_exact):
    stick17 = mcrl.blackjack_threshold_policy(17)
    exact = stick20_exact.start_value - evaluate_policy(blackjack.model, stick17).start_value
    result = compare_policies(blackjack, stick20, stick17, 40_000, seed=15)
    assert abs(result.difference - exact) < K_SE * result.standard_error
    assert abs(result.independent_difference - exact) < K_SE * result.independent_standard_error
    assert result.variance_reduction_interval[0] > 1.5 and result.correlation > 0.3
    low, high = result.confidence_interval()
    assert low < result.difference < high


def test_common_random_numbers_pair_a_deterministic_policy_with_a_stochastic_one(blackjack, stick20):
    # stick20 against itself mixed with 1e-9 of uniform: the same actions but for a 1e-9 chance, so CRN pairs
    # episodes that are the same episode (the env's uniforms must not depend on whether the policy draws any)
    nearly = mcrl.TabularPolicy((1 - 1e-9) * stick20.probs + 1e-9 / stick20.probs.shape[1], stick20.defined,
                                stick20.state_space, "stick20, nearly")
    assert stick20.is_deterministic and not nearly.is_deterministic
    result = compare_policies(blackjack, stick20, nearly, 5000, seed=4)
    assert result.correlation > 0.999 and result.difference == 0.0


# ------------------------------------------------------------------------------------------ determinism, CLI

@pytest.mark.parametrize("method", ["antithetic", "qmc", "td"])
def test_same_seed_same_bits_for_any_thread_count(blackjack, stick20, method):
    one = predict_variance_reduced(blackjack, stick20, 6000, method=method, seed=21, threads=1)
    two = predict_variance_reduced(blackjack, stick20, 6000, method=method, seed=21, threads=2)
    assert one.start_value == two.start_value and one.variance_reduction == two.variance_reduction
    np.testing.assert_array_equal(one.values, two.values)
    other = predict_variance_reduced(blackjack, stick20, 6000, method=method, seed=22, threads=1)
    assert other.start_value != one.start_value


def test_crn_is_deterministic(blackjack, stick20):
    stick17 = mcrl.blackjack_threshold_policy(17)
    one = compare_policies(blackjack, stick20, stick17, 3000, seed=3, threads=1)
    two = compare_policies(blackjack, stick20, stick17, 3000, seed=3, threads=2)
    assert one.to_dict()["difference"] == two.to_dict()["difference"]


def test_bad_input_is_one_line():
    with pytest.raises(mcrl.McrlInputError, match=r"variance reduction \(--variance-reduction\) must be one of"):
        predict_variance_reduced(mcrl.make("Blackjack-v1"), mcrl.blackjack_threshold_policy(20), 10, method="x")


def run_cli(capsys, *argv):
    with pytest.raises(SystemExit) as exit_info:
        main(list(argv))
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def test_cli_predict_and_compare(capsys):
    code, stdout, _ = run_cli(capsys, "predict", "Blackjack-v1", "--policy", "stick20", "--episodes", "4000",
                              "--variance-reduction", "baseline", "--json")
    assert code == 0
    document = json.loads(stdout)["variance_reduction"]
    assert document["method"] == "baseline" and document["variance_reduction"] > 1.0
    code, stdout, _ = run_cli(capsys, "compare", "Blackjack-v1", "--policies", "stick20,stick17", "--episodes",
                              "4000", "--json")
    assert code == 0 and json.loads(stdout)["comparison"]["crn"] is True
    code, stdout, _ = run_cli(capsys, "compare", "Blackjack-v1", "--policies", "stick20", "--episodes", "10")
    assert code == 2 and stdout == ""


@pytest.mark.parametrize("extra, named", [
    (("--method", "every-visit"), "--method every-visit"), (("--target", "q"), "--target q"),
    (("--step-size", "0.1"), "--step-size"), (("--seeds", "2"), "--seeds"),
    (("--backend", "gymnasium"), "--backend gymnasium"),
])
def test_cli_refuses_options_variance_reduction_cannot_honour(capsys, extra, named):
    code, stdout, stderr = run_cli(capsys, "predict", "Blackjack-v1", "--policy", "stick20", "--episodes", "100",
                                   "--variance-reduction", "antithetic", *extra)
    assert code == 2 and stdout == ""
    assert stderr == (f"error: {named} does not apply with --variance-reduction antithetic: it estimates first-visit v "
                      "on the compiled simulator in one run\n")


def test_runs_cut_at_the_step_limit_are_counted_and_warned_of_beside_exact_values(capsys):
    code, stdout, stderr = run_cli(capsys, "compare", "Blackjack-v1", "--policies", "stick20,stick17", "--episodes",
                                   "1000", "--max-steps", "1", "--json")
    comparison = json.loads(stdout)["comparison"]
    assert code == 0 and comparison["n_truncated"] > 0
    assert stderr.startswith(f"warning: {comparison['n_truncated']:,} of 4,000 episodes were cut at the step limit")
    code, stdout, stderr = run_cli(capsys, "compare", "Blackjack-v1", "--policies", "stick20,stick17", "--episodes",
                                   "1000", "--json")
    assert json.loads(stdout)["comparison"]["n_truncated"] == 0 and "cut at the step limit" not in stderr
    code, stdout, stderr = run_cli(capsys, "predict", "Blackjack-v1", "--policy", "stick20", "--variance-reduction",
                                   "td", "--max-steps", "1", "--episodes", "1000", "--json")
    assert code == 0 and "of 1,000 episodes were cut at the step limit" in stderr


def test_the_start_interval_is_student_t_on_the_independent_units():
    import mcrl
    from mcrl.variance._prediction import predict_variance_reduced

    env = mcrl.make("Blackjack-v1")
    result = predict_variance_reduced(env, mcrl.blackjack_threshold_policy(20), 400, method="qmc", replications=2,
                                      seed=3)
    low, high = result.confidence_interval(0.95)
    assert result.n_units == 2
    assert (high - low) / 2 == pytest.approx(12.706204736 * result.start_standard_error, rel=1e-9)


def test_unit_means_that_agree_though_the_returns_vary_give_no_standard_error():
    """FrozenLake, 2 QMC replications (seed 9000): both replications succeeded in 2 of 128 episodes, and the run
    printed "+0.01562 +/- 0.00000" with a VRF of inf (exact 0.01394): 76 of 400 seeds did so."""
    env = mcrl.make("FrozenLake-v1")
    policy = uniform_policy(env.state_space, env.n_actions)
    result = predict_variance_reduced(env, policy, 256, method="qmc", replications=2, seed=9000)
    assert math.isnan(result.start_standard_error) and math.isnan(result.variance_reduction)
    assert all(math.isnan(x) for x in result.confidence_interval())
    assert "the standard error and the VRF are not known" in result.notes[0]
    assert result.to_dict()["notes"] == list(result.notes)
    measured = predict_variance_reduced(env, policy, 256, method="qmc", replications=8, seed=9000)
    assert measured.start_standard_error > 0 and measured.notes == ()


def test_per_state_intervals_are_student_t_on_the_units():
    """A normal interval over 2 QMC replications covered 70 % of Blackjack's states."""
    env = mcrl.make("Blackjack-v1")
    result = predict_variance_reduced(env, mcrl.blackjack_threshold_policy(20), 400, method="qmc", replications=2,
                                      seed=3)
    low, high = result.state_confidence_interval(0.95)
    seen = np.isfinite(result.standard_error) & (result.standard_error > 0)
    np.testing.assert_allclose(((high - low) / 2)[seen], 12.706204736 * result.standard_error[seen], rtol=1e-9)


def test_the_paired_vrf_interval_says_what_it_is_conditional_on(blackjack, stick20):
    document = predict_variance_reduced(blackjack, stick20, 2000, method="td", seed=1).to_dict()
    assert "given this run's V and folds" in document["variance_reduction_interval_method"]
    assert predict_variance_reduced(blackjack, stick20, 200, method="none").to_dict()[
        "variance_reduction_interval_method"] is None


@pytest.mark.parametrize("options, message", [
    ({"method": "antithetic", "value": np.zeros(3)}, "value does not apply to method 'antithetic'"),
    ({"method": "td", "baseline": np.zeros(3)}, "baseline does not apply to method 'td'"),
    ({"method": "td", "replications": 7}, "replications does not apply to method 'td'"),
    ({"method": "baseline", "dimension": 3}, "dimension does not apply to method 'baseline'"),
    ({"method": "antithetic", "n_streams": 0}, "n_streams must be a positive integer, got 0"),
    ({"method": "td", "threads": 0}, "threads must be a positive integer, got 0"),
])
def test_options_a_method_does_not_use_are_refused_not_ignored(blackjack, stick20, options, message):
    with pytest.raises(mcrl.McrlInputError, match=message):
        predict_variance_reduced(blackjack, stick20, 100, **options)


def test_without_common_random_numbers_nothing_is_paired_or_measured_against(blackjack, stick20):
    result = compare_policies(blackjack, stick20, mcrl.blackjack_threshold_policy(17), 500, crn=False, seed=2)
    assert result.correlation is None and result.independent_difference is None and result.variance_reduction is None
    document = result.to_dict()
    assert document["variance_reduction_interval_method"] is None
    assert document["ci"] == pytest.approx(list(result.confidence_interval()))


def test_the_crn_factor_interval_covers_and_is_wide_with_few_episodes():
    # independent runs a, b of variance 1 each, CRN differences of variance 1/2: VRF = 4 at any n
    from mcrl.variance._crn import crn_factor_interval

    rng = np.random.default_rng(8)
    for n, repetitions in ((3, 2000), (50, 2000)):
        covered = [low <= 4.0 <= high for low, high in (
            crn_factor_interval(rng.normal(size=n), rng.normal(size=n), rng.normal(scale=math.sqrt(0.5), size=n),
                                  0.95)[1:] for _ in range(repetitions))]
        assert 0.935 <= np.mean(covered) <= 0.975, n  # at most n - 1 degrees of freedom each: never too narrow
    vrf, low, high = crn_factor_interval(np.array([0.0, 1.0]), np.array([1.0, 0.0]), np.array([0.5, -0.5]), 0.95)
    assert low < vrf / 100 and high > vrf * 10  # 2 episodes: 1 degree of freedom a side (was a zero width)


def test_the_difference_interval_is_student_t(blackjack, stick20):
    result = compare_policies(blackjack, stick20, mcrl.blackjack_threshold_policy(17), 2, seed=0)
    low, high = result.confidence_interval()
    assert (high - low) / 2 == pytest.approx(scipy.stats.t.ppf(0.975, 1) * result.standard_error, rel=1e-12)
