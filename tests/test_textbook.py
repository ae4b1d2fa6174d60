"""Agreement of Monte Carlo estimates with the exact answers on Blackjack (Sutton & Barto Examples 5.1 and 5.3).

Tolerances: a state's estimate may miss the exact value by at most 4.6 standard errors, the two-sided Bonferroni
bound for the ~280 states at family level 0.001; control must agree with the exact optimal policy in nearly all of
the 200 textbook states, and may disagree only where the two actions' exact values are within 0.05. Seeds are fixed.
"""

import numpy as np
import pytest

import mcrl
from mcrl.exact._solvers import evaluate_policy, solve_optimal

Z_FAMILY = 4.6


@pytest.fixture(scope="module")
def blackjack():
    env = mcrl.make("Blackjack-v1")
    return env, solve_optimal(env.model)


@pytest.mark.parametrize("method", ["first-visit", "every-visit"])
def test_stick20_values_agree_with_the_exact_solution(blackjack, method):
    env, _ = blackjack
    policy = mcrl.blackjack_threshold_policy(20)
    estimate = mcrl.predict_policy(env, policy, 500_000, method=method, seed=1)
    exact = evaluate_policy(env.model, policy)
    seen = estimate.episodes_visiting >= 30
    assert seen.sum() >= 270  # the reachable decision states of the deal
    z = (estimate.values[seen] - exact.v[seen]) / estimate.standard_error[seen]
    assert np.abs(z).max() < Z_FAMILY
    # Example 5.1: the stick-on-20 policy is bad except at 20 and 21.
    assert exact.v[env.state_space.index((13, 5, 0))] < -0.2 < 0.6 < exact.v[env.state_space.index((20, 5, 0))]


def test_stick20_action_values_agree_with_the_exact_solution(blackjack):
    env, _ = blackjack
    policy = mcrl.blackjack_threshold_policy(20)
    estimate = mcrl.predict_policy(env, policy, 500_000, target="q", seed=2)
    exact = evaluate_policy(env.model, policy)
    seen = estimate.episodes_visiting >= 30
    z = (estimate.values[seen] - exact.q[seen]) / estimate.standard_error[seen]
    assert np.abs(z).max() < Z_FAMILY


def agreement(env, exact, result):
    starts = env.exploring_start_states()
    greedy = result.policy.greedy_actions()[starts]
    agrees = exact.optimal_actions[starts, greedy]
    gaps = np.abs(exact.q[starts, 0] - exact.q[starts, 1])[~agrees]
    return int(agrees.sum()), gaps


def test_exploring_starts_recovers_the_optimal_policy(blackjack):
    env, exact = blackjack
    result = mcrl.mc_exploring_starts(env, 1_000_000, seed=0)
    agrees, gaps = agreement(env, exact, result)
    assert agrees >= 195
    assert np.all(gaps < 0.05)  # the few misses are near-ties


@pytest.mark.parametrize("learner, kwargs", [
    (mcrl.mc_on_policy, {"schedule": mcrl.EpsilonSchedule("constant", 0.1)}),
    (mcrl.mc_off_policy, {"schedule": mcrl.EpsilonSchedule("constant", 1.0)}),
    (mcrl.mc_off_policy, {"schedule": mcrl.EpsilonSchedule("constant", 0.1)}),  # greedy tails: the trace rule matters
])
def test_soft_control_recovers_the_optimal_policy(blackjack, learner, kwargs):
    env, exact = blackjack
    result = learner(env, 2_000_000, seed=0, **kwargs)
    agrees, _ = agreement(env, exact, result)
    assert agrees >= 190


def test_exploring_starts_stick_values_are_unbiased(blackjack):
    # The return after sticking does not depend on the policy, so every Q(s, stick) that MC ES averages is an
    # unbiased mean of bounded rewards (|G| <= 1): its standard error is at most 1 / sqrt(visits).
    # Exploring starts are never naturals, so each is compared with its own (non-natural) model state, not with the
    # observation's value, which under Gymnasium's default sab=True also averages in the natural hands.
    env, exact = blackjack
    result = mcrl.mc_exploring_starts(env, 2_000_000, seed=3)
    model_states = env.model.es_states
    starts = env.model.observation_index[model_states]
    error = np.abs(result.q[starts, 0] - exact.q_model[model_states, 0])
    assert np.all(error < Z_FAMILY / np.sqrt(result.visits[starts, 0]))
