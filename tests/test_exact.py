"""Exact dynamic-programming answers against hand computations, textbook values and plain-loop twins."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._tabular import TabularMDP
from mcrl.exact._solvers import evaluate_policy, expected_visits, solve_optimal, time_limited_start_values
from mcrl.policies._tabular import TabularPolicy, uniform_policy

# ---------------------------------------------------------------- twins: plain loops over P[s][a] outcome lists


def iterative_evaluation(outcomes, probs, gamma, tol=1e-14, max_sweeps=200_000):
    """Iterative policy evaluation (Sutton & Barto section 4.1) by in-place sweeps over ``outcomes[s][a]``."""
    v = np.zeros(len(outcomes))
    for _ in range(max_sweeps):
        delta = 0.0
        for s, actions in enumerate(outcomes):
            new = sum(probs[s][a] * sum(p * (r + (0.0 if done else gamma * v[s2])) for p, s2, r, done in actions[a])
                      for a in range(len(actions)))
            delta = max(delta, abs(new - v[s]))
            v[s] = new
        if delta < tol:
            return v
    raise AssertionError("iterative evaluation did not converge")


def value_iteration(outcomes, gamma, tol=1e-14, max_sweeps=200_000):
    """Value iteration (Sutton & Barto section 4.4) by in-place sweeps over ``outcomes[s][a]``."""
    v = np.zeros(len(outcomes))
    for _ in range(max_sweeps):
        delta = 0.0
        for s, actions in enumerate(outcomes):
            new = max(sum(p * (r + (0.0 if done else gamma * v[s2])) for p, s2, r, done in pair) for pair in actions)
            delta = max(delta, abs(new - v[s]))
            v[s] = new
        if delta < tol:
            return v
    raise AssertionError("value iteration did not converge")


def one_step_q(outcomes, v, gamma):
    """``q[s, a] = sum p (r + gamma [not done] v[s'])`` by loops."""
    return np.array([[sum(p * (r + (0.0 if done else gamma * v[s2])) for p, s2, r, done in pair) for pair in actions]
                     for actions in outcomes])


# ---------------------------------------------------------------- models


def random_walk(n, left_reward, right_reward):
    """The textbook random walk (Example 6.2 / 7.1): one action, left or right with probability 1/2, start centre."""
    outcomes = []
    for s in range(n):
        left = (0.5, s, left_reward, True) if s == 0 else (0.5, s - 1, 0.0, False)
        right = (0.5, s, right_reward, True) if s == n - 1 else (0.5, s + 1, 0.0, False)
        outcomes.append([[left, right]])
    return TabularMDP.from_outcomes(outcomes, np.eye(n)[n // 2])


def example_5_5():
    """Sutton & Barto Example 5.5: left returns w.p. 0.9 (reward 0) or ends w.p. 0.1 (reward +1); right ends (0)."""
    return TabularMDP.from_outcomes([[[(0.9, 0, 0.0, False), (0.1, 0, 1.0, True)], [(1.0, 0, 0.0, True)]]], [1.0])


def gridworld_4x4_outcomes():
    """Sutton & Barto Example 4.1: reward -1 per step, moves off the grid leave the state unchanged, corners end."""
    moves = ((-1, 0), (0, 1), (1, 0), (0, -1))
    outcomes = []
    for s in range(16):
        y, x = divmod(s, 4)
        actions = []
        for dy, dx in moves:
            s2 = min(max(y + dy, 0), 3) * 4 + min(max(x + dx, 0), 3)
            actions.append([(1.0, s2, -1.0, s2 in (0, 15))])
        outcomes.append(actions)
    return outcomes


def gymnasium_model(env_id, **kwargs):
    """A TabularMDP from a Gymnasium toy-text env's ``P`` table and ``initial_state_distrib``."""
    env = gym.make(env_id, **kwargs).unwrapped
    outcomes = [[env.P[s][a] for a in range(env.action_space.n)] for s in range(env.observation_space.n)]
    return TabularMDP.from_outcomes(outcomes, env.initial_state_distrib), outcomes


def random_outcomes(rng, n_states, n_actions, end_probability):
    """Random outcome lists in which every pair ends the episode with probability ``end_probability``."""
    outcomes = []
    for _ in range(n_states):
        actions = []
        for _ in range(n_actions):
            targets = rng.choice(n_states, size=2, replace=False)
            split = rng.dirichlet(np.ones(2)) * (1.0 - end_probability)
            pair = [(float(p), int(s2), float(rng.normal()), False) for p, s2 in zip(split, targets, strict=True)]
            pair.append((end_probability, int(targets[0]), float(rng.normal()), True))
            actions.append(pair)
        outcomes.append(actions)
    return outcomes


# ---------------------------------------------------------------- hand-computed cases


@pytest.mark.parametrize("gamma", [1.0, 0.9, 0.5])
def test_two_state_chain_matches_hand_solution(gamma):
    # A -> B with reward 1; B ends with reward 2 w.p. 1/2, else back to A with reward 0.
    # v(B) = 1 + gamma v(A) / 2 and v(A) = 1 + gamma v(B), so v(B) = (1 + gamma/2) / (1 - gamma^2 / 2).
    model = TabularMDP.from_outcomes([[[(1.0, 1, 1.0, False)]], [[(0.5, 1, 2.0, True), (0.5, 0, 0.0, False)]]],
                                     [1.0, 0.0])
    sol = evaluate_policy(model, np.ones((2, 1)), gamma)
    v_b = (1 + gamma / 2) / (1 - gamma**2 / 2)
    np.testing.assert_allclose(sol.v_model, [1 + gamma * v_b, v_b], rtol=1e-12)
    np.testing.assert_allclose(sol.q_model[:, 0], sol.v_model, rtol=1e-12)
    assert sol.start_value == pytest.approx(1 + gamma * v_b, rel=1e-12)
    # Discounted visits: eta(A) = 1 + gamma eta(B) / 2, eta(B) = gamma eta(A).
    eta_a = 1 / (1 - gamma**2 / 2)
    np.testing.assert_allclose(expected_visits(model, np.ones((2, 1)), gamma), [eta_a, gamma * eta_a], rtol=1e-12)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_never_ending_loop_is_geometric_when_discounted(gamma):
    model = TabularMDP.from_outcomes([[[(1.0, 0, 1.0, False)]]], [1.0])
    sol = evaluate_policy(model, [[1.0]], gamma)
    assert sol.v_model[0] == pytest.approx(1 / (1 - gamma), rel=1e-12)
    assert sol.visits_model[0] == pytest.approx(1 / (1 - gamma), rel=1e-12)
    assert solve_optimal(model, gamma).start_value == pytest.approx(1 / (1 - gamma), rel=1e-12)
    with pytest.raises(McrlInputError, match="state 0"):
        evaluate_policy(model, [[1.0]], 1.0)
    with pytest.raises(McrlInputError, match="no policy ends them from state 0"):
        solve_optimal(model, 1.0)


def test_random_walk_5_values_and_visits():
    model = random_walk(5, 0.0, 1.0)
    sol = evaluate_policy(model, np.ones((5, 1)))
    np.testing.assert_allclose(sol.v_model, np.arange(1, 6) / 6, atol=1e-12)
    np.testing.assert_allclose(sol.v, sol.v_model, atol=0)
    assert sol.start_value == pytest.approx(0.5, abs=1e-12)
    # Gambler's ruin Green's function from i = 3 with absorbing 0 and 6: 2 min(i, j) (6 - max(i, j)) / 6.
    j = np.arange(1, 6)
    np.testing.assert_allclose(sol.visits_model, 2 * np.minimum(3, j) * (6 - np.maximum(3, j)) / 6, atol=1e-12)


def test_random_walk_19_values():
    sol = evaluate_policy(random_walk(19, -1.0, 1.0), np.ones((19, 1)))
    np.testing.assert_allclose(sol.v_model, np.linspace(-0.9, 0.9, 19), atol=1e-12)
    assert sol.start_value == pytest.approx(0.0, abs=1e-12)


def test_example_5_5_values():
    model = example_5_5()
    left = evaluate_policy(model, [[1.0, 0.0]])
    assert left.v_model[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(left.q_model[0], [1.0, 0.0], atol=1e-12)
    assert left.visits_model[0] == pytest.approx(10.0, rel=1e-12)  # geometric, ends w.p. 0.1 per step
    # Uniform: v = (0.9 v + 0.1) / 2, so v = 1/11; q(left) = 0.1 + 0.9 / 11 = 2/11; visits 1 / (1 - 0.45).
    uniform = evaluate_policy(model, [[0.5, 0.5]])
    assert uniform.v[0] == pytest.approx(1 / 11, rel=1e-12)
    np.testing.assert_allclose(uniform.q[0], [2 / 11, 0.0], atol=1e-12)
    assert uniform.visits_model[0] == pytest.approx(20 / 11, rel=1e-12)
    best = solve_optimal(model)
    assert best.start_value == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(best.policy, [[1.0, 0.0]])
    np.testing.assert_array_equal(best.optimal_actions, [[True, False]])


def test_q_is_one_step_lookahead_of_v_on_a_random_mdp():
    rng = np.random.default_rng(20240605)
    outcomes = random_outcomes(rng, 6, 3, end_probability=0.3)
    model = TabularMDP.from_outcomes(outcomes, rng.dirichlet(np.ones(6)))
    probs = rng.dirichlet(np.ones(3), size=6)
    for gamma in (1.0, 0.8):
        sol = evaluate_policy(model, probs, gamma)
        np.testing.assert_allclose(sol.q_model, one_step_q(outcomes, sol.v_model, gamma), atol=1e-12)
        np.testing.assert_allclose(sol.v_model, (probs * sol.q_model).sum(axis=1), atol=1e-12)
        np.testing.assert_allclose(sol.v_model, iterative_evaluation(outcomes, probs, gamma), atol=1e-11)
        assert sol.start_value == pytest.approx(model.initial_probs @ sol.v_model, abs=1e-12)


def test_optimum_beats_every_deterministic_policy_on_a_random_mdp():
    rng = np.random.default_rng(7)
    outcomes = random_outcomes(rng, 5, 3, end_probability=0.25)
    model = TabularMDP.from_outcomes(outcomes, rng.dirichlet(np.ones(5)))
    for gamma in (1.0, 0.9):
        best = solve_optimal(model, gamma)
        np.testing.assert_allclose(best.v_model, value_iteration(outcomes, gamma), atol=1e-11)
        np.testing.assert_allclose(best.v_model, best.q_model.max(axis=1), atol=1e-12)
        np.testing.assert_allclose(best.q_model, one_step_q(outcomes, best.v_model, gamma), atol=1e-12)
        values = [evaluate_policy(model, np.eye(3)[list(actions)], gamma).v_model
                  for actions in itertools.product(range(3), repeat=5)]
        np.testing.assert_allclose(np.max(values, axis=0), best.v_model, atol=1e-12)
        assert best.policy[np.arange(5), np.argmax(best.policy, axis=1)].min() == 1.0


# ---------------------------------------------------------------- episodes that may never end


def test_improper_policy_error_names_the_state_it_gets_stuck_in():
    # State 0: action 0 ends w.p. 1/2 or moves to state 1; state 1: action 0 stays forever. Action 1 always ends.
    model = TabularMDP.from_outcomes(
        [[[(0.5, 0, 1.0, True), (0.5, 1, 0.0, False)], [(1.0, 0, 0.0, True)]],
         [[(1.0, 1, 0.0, False)], [(1.0, 1, 0.0, True)]]],
        [1.0, 0.0],
    )
    with pytest.raises(McrlInputError, match=r"from state 0 .* reach state 1, which never ends"):
        evaluate_policy(model, [[1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(McrlInputError, match="from state 0"):
        expected_visits(model, [[1.0, 0.0], [1.0, 0.0]])
    sol = evaluate_policy(model, [[1.0, 0.0], [0.5, 0.5]])  # leaving state 1 w.p. 1/2 per step is enough
    assert sol.v_model[0] == pytest.approx(0.5, abs=1e-12)


def test_state_reachable_only_by_exploring_starts_must_end_too():
    outcomes = [[[(1.0, 0, 1.0, True)], [(1.0, 1, 0.0, False)]], [[(1.0, 1, 0.0, False)], [(1.0, 1, 0.0, True)]]]
    policy = [[1.0, 0.0], [1.0, 0.0]]
    exploring = TabularMDP.from_outcomes(outcomes, [1.0, 0.0], es_states=np.array([0, 1]))
    with pytest.raises(McrlInputError, match="state 1"):
        evaluate_policy(exploring, policy)
    # Without exploring starts state 1 is never reached: its value is NaN (documented), not an error.
    sol = evaluate_policy(TabularMDP.from_outcomes(outcomes, [1.0, 0.0], es_states=np.array([0])), policy)
    assert sol.v_model[0] == pytest.approx(1.0)
    assert np.isnan(sol.v_model[1]) and np.isnan(sol.v[1])
    assert np.isnan(sol.q_model[0, 1])  # action 1 leads to the never-ending state
    assert sol.q_model[0, 0] == pytest.approx(1.0)
    np.testing.assert_array_equal(sol.visits_model, [1.0, 0.0])


def test_ties_with_zero_reward_loops_still_give_a_policy_that_ends():
    # Deterministic FrozenLake with gamma = 1: every action that avoids holes is worth 1, including bumping into
    # the left wall, which the lowest-action tie-break (LEFT = 0) would repeat forever.
    model, outcomes = gymnasium_model("FrozenLake-v1", is_slippery=False)
    best = solve_optimal(model)
    reached = np.isfinite(best.v_model)
    np.testing.assert_allclose(best.v_model[reached], 1.0, atol=1e-12)
    assert best.optimal_actions[0, 0]  # LEFT at the start is optimal in value ...
    assert best.policy[0, 0] == 0.0  # ... but the policy does not take it
    achieved = evaluate_policy(model, best.policy)
    np.testing.assert_allclose(achieved.v_model[reached], 1.0, atol=1e-12)
    np.testing.assert_allclose(iterative_evaluation(outcomes, best.policy, 1.0)[reached], 1.0, atol=1e-12)


def test_unbounded_returns_are_reported():
    # A reward +1 loop next to an exit: every policy that ends has finite value, but no maximum exists.
    model = TabularMDP.from_outcomes([[[(1.0, 0, 0.0, True)], [(1.0, 0, 1.0, False)]]], [1.0])
    with pytest.raises(McrlInputError, match="unbounded"):
        solve_optimal(model)
    assert solve_optimal(model, 0.9).start_value == pytest.approx(10.0)


# ---------------------------------------------------------------- optimal control


def test_gridworld_4x4_random_policy_and_optimum_match_the_textbook():
    outcomes = gridworld_4x4_outcomes()
    initial = np.ones(16)
    initial[[0, 15]] = 0.0
    model = TabularMDP.from_outcomes(outcomes, initial / 14)
    inner = np.arange(1, 15)
    uniform = evaluate_policy(model, np.full((16, 4), 0.25))
    figure_4_1 = np.array([0, -14, -20, -22, -14, -18, -20, -20, -20, -20, -18, -14, -22, -20, -14, 0.0])
    np.testing.assert_allclose(uniform.v_model[inner], figure_4_1[inner], atol=1e-10)
    best = solve_optimal(model)
    y, x = np.divmod(np.arange(16), 4)
    steps_to_corner = np.minimum(y + x, 6 - y - x)
    np.testing.assert_allclose(best.v_model[inner], -steps_to_corner[inner], atol=1e-12)
    # State 6 (row 1, col 2) is three steps from both corners: up and left lead to (0, 0), right and down to (3, 3).
    np.testing.assert_array_equal(best.optimal_actions[6], [True, True, True, True])
    np.testing.assert_array_equal(best.optimal_actions[1], [False, False, False, True])
    np.testing.assert_allclose(evaluate_policy(model, best.policy).v_model[inner], best.v_model[inner], atol=1e-12)


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_slippery_frozen_lake_against_loop_twins(gamma):
    model, outcomes = gymnasium_model("FrozenLake-v1", map_name="4x4", is_slippery=True)
    best = solve_optimal(model, gamma)
    reached = np.isfinite(best.v_model)
    assert reached.sum() == 11  # 16 cells minus 4 holes and the goal, which are only entered as episode ends
    twin = value_iteration(outcomes, gamma)
    np.testing.assert_allclose(best.v_model[reached], twin[reached], atol=1e-10)
    np.testing.assert_allclose(iterative_evaluation(outcomes, best.policy, gamma)[reached], twin[reached], atol=1e-10)
    assert best.start_value == pytest.approx(twin[0], abs=1e-10)
    uniform = evaluate_policy(model, np.full((16, 4), 0.25), gamma)
    np.testing.assert_allclose(uniform.v_model[reached], iterative_evaluation(outcomes, np.full((16, 4), 0.25),
                                                                              gamma)[reached], atol=1e-10)


# ---------------------------------------------------------------- observation aliasing


def aliased_model(reward_2_action_1=1.0):
    """Model states 1 and 2 share observation 1; 3 and 4 (observation 2) are never reached; observation 3 is unused.

    From state 0 either action moves to state 1 w.p. 3/4 or state 2 w.p. 1/4. In state 1 action 0 ends with +1 and
    action 1 with -1. In state 2 action 0 ends with +3 w.p. 1/2 or stays; action 1 ends with ``reward_2_action_1``.
    """
    to_1_or_2 = [(0.75, 1, 0.0, False), (0.25, 2, 0.0, False)]
    outcomes = [
        [to_1_or_2, to_1_or_2],
        [[(1.0, 1, 1.0, True)], [(1.0, 1, -1.0, True)]],
        [[(0.5, 2, 3.0, True), (0.5, 2, 0.0, False)], [(1.0, 2, reward_2_action_1, True)]],
        [[(1.0, 3, 2.0, True)], [(1.0, 3, 2.0, True)]],
        [[(1.0, 4, 4.0, True)], [(1.0, 4, 4.0, True)]],
    ]
    return TabularMDP.from_outcomes(outcomes, np.eye(5)[0], es_states=np.array([0]),
                                    observation_index=np.array([0, 1, 1, 2, 2]), n_observations=4)


def test_aliased_observations_are_weighted_by_expected_visits():
    model = aliased_model()
    probs = np.array([[1.0, 0.0]] * 4)
    sol = evaluate_policy(model, probs)
    np.testing.assert_allclose(sol.v_model, [1.5, 1.0, 3.0, 2.0, 4.0], atol=1e-12)
    # State 2 is visited 1/4 * 2 times on average (it stays w.p. 1/2), state 1 3/4 times.
    np.testing.assert_allclose(sol.visits_model, [1.0, 0.75, 0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(expected_visits(model, probs), sol.visits_model, atol=1e-12)
    assert sol.v[1] == pytest.approx((0.75 * 1.0 + 0.5 * 3.0) / 1.25, abs=1e-12)  # not the plain mean 2
    assert sol.q[1, 1] == pytest.approx((0.75 * -1.0 + 0.5 * 1.0) / 1.25, abs=1e-12)
    assert sol.v[2] == pytest.approx(3.0, abs=1e-12)  # never visited: plain mean of 2 and 4
    assert np.isnan(sol.v[3]) and np.isnan(sol.q[3]).all()  # no model state
    assert sol.start_value == pytest.approx(1.5, abs=1e-12)


def test_aliased_weights_stay_undiscounted_visit_counts_when_discounting():
    # Every-visit MC with gamma = 1/2 still averages over all visits, so the weights are the gamma = 1 visits.
    sol = evaluate_policy(aliased_model(), np.array([[1.0, 0.0]] * 4), gamma=0.5)
    v_2 = 0.5 * 3.0 / (1 - 0.5 * 0.5)  # v(2) = (3 + gamma v(2)) / 2
    np.testing.assert_allclose(sol.v_model[1:3], [1.0, v_2], atol=1e-12)
    np.testing.assert_allclose(sol.visits_model, [1.0, 0.75, 0.5, 0.0, 0.0], atol=1e-12)
    assert sol.v[1] == pytest.approx((0.75 * 1.0 + 0.5 * v_2) / 1.25, abs=1e-12)


def test_aliased_optimum_needs_a_common_optimal_action():
    best = solve_optimal(aliased_model())
    np.testing.assert_array_equal(best.policy[:2], [[1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(best.optimal_actions[1], [True, False])
    assert not best.optimal_actions[2:].any()  # observations no policy reaches
    assert np.isnan(best.v_model[3:]).all()
    assert best.start_value == pytest.approx(1.5, abs=1e-12)
    with pytest.raises(McrlInputError, match="observation 1 is shared by model states"):
        solve_optimal(aliased_model(reward_2_action_1=5.0))  # state 2 now prefers action 1, state 1 action 0


def test_aliased_error_names_model_state_and_observation():
    model = TabularMDP.from_outcomes([[[(1.0, 1, 0.0, False)]], [[(1.0, 1, 0.0, False)]]], [1.0, 0.0],
                                     observation_index=np.array([0, 0]), n_observations=1)
    with pytest.raises(McrlInputError, match=r"model state 0 \(observation 0\)"):
        evaluate_policy(model, [[1.0]])


# ---------------------------------------------------------------- input checking and policies


def test_bad_inputs_raise_one_line_errors():
    model = example_5_5()
    for probs, pattern in (([[1.0]], "shape"), ([[0.7, 0.7]], "sum to 1.4"), ([[np.nan, 1.0]], "are not finite"),
                           ([[-0.5, 1.5]], r"are not all in \[0, 1\]")):
        with pytest.raises(McrlInputError, match=pattern):
            evaluate_policy(model, probs)
    with pytest.raises(McrlInputError, match="gamma"):
        evaluate_policy(model, [[0.5, 0.5]], gamma=1.5)
    with pytest.raises(McrlInputError, match="tol"):
        solve_optimal(model, tol=-1.0)


def test_tabular_policy_is_accepted_and_undefined_reached_states_are_refused():
    model = random_walk(5, 0.0, 1.0)
    space = StateSpace.discrete(5)
    np.testing.assert_allclose(evaluate_policy(model, uniform_policy(space, 1)).v_model, np.arange(1, 6) / 6)
    partial = TabularPolicy(np.ones((5, 1)), np.array([True, True, True, False, True]), space, "partial")
    with pytest.raises(McrlInputError, match="does not define state 3"):
        evaluate_policy(model, partial)


# ---------------------------------------------------------------- scale


def open_field(height, width, slip):
    """A racetrack-sized grid: 9 actions (8 neighbours and stay), the move fails w.p. ``slip``, reward -1 per
    step, entering the bottom-right cell ends the episode, moves off the grid are clipped."""
    moves = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    n_states, n_actions = height * width, len(moves)
    y, x = np.divmod(np.arange(n_states), width)
    target = (np.clip(y[:, None] + moves[:, 0], 0, height - 1) * width
              + np.clip(x[:, None] + moves[:, 1], 0, width - 1))
    next_state = np.stack([target, np.broadcast_to(np.arange(n_states)[:, None], target.shape)], axis=-1).ravel()
    goal = n_states - 1
    initial = np.zeros(n_states)
    initial[0] = 1.0
    return TabularMDP(n_states, n_actions, np.arange(0, 2 * n_states * n_actions + 1, 2),
                      np.tile([1.0 - slip, slip], n_states * n_actions), next_state,
                      np.full(2 * n_states * n_actions, -1.0), next_state == goal, initial,
                      np.arange(n_states - 1), np.arange(n_states), n_states)


def test_fifteen_thousand_states_solve_exactly():
    # Racetrack-sized (15k states x 9 actions): a dense solver would make this test take minutes.
    model = open_field(122, 123, slip=0.1)
    best = solve_optimal(model)
    uniform = evaluate_policy(model, np.full((model.n_states, 9), 1 / 9))
    # Every step moves at most one cell in Chebyshev distance and succeeds w.p. 0.9, so v* = -distance / 0.9.
    y, x = np.divmod(np.arange(model.n_states), 123)
    distance = np.maximum(121 - y, 122 - x)
    away = distance > 0
    np.testing.assert_allclose(best.v_model[away], -distance[away] / 0.9, rtol=1e-10)
    np.testing.assert_allclose(uniform.v_model, (uniform.policy * uniform.q_model).sum(axis=1), rtol=1e-9)
    assert uniform.start_value < best.start_value


def test_a_policy_that_loops_only_where_no_episode_starts_has_a_start_value():
    """FrozenLake without slipping: the shortest path from state 0 to the goal, but 'up' in the corner state 3
    (off the path), which never leaves it. On-policy control's episodes start in state 0 only, so its learned
    policy has the value 1 there; with exploring starts, state 3 starts episodes that never end."""
    from mcrl.envs._registry import make

    model = make("FrozenLake-v1", is_slippery=False).model
    path = {0: 1, 4: 1, 8: 2, 9: 1, 13: 2, 14: 2}  # down, down, right, down, right, right
    probs = np.full((16, 4), 0.25)
    for state, action in {**path, 3: 3}.items():
        probs[state] = np.eye(4)[action]
    assert evaluate_policy(model, probs, exploring_starts=False).start_value == 1.0
    with pytest.raises(McrlInputError, match="state 3, which never ends"):
        evaluate_policy(model, probs)


def test_time_limited_start_values_equal_backward_induction_on_gymnasiums_own_table():
    """FrozenLake8x8's TimeLimit cuts episodes at 200 steps: with gamma = 1 the untruncated optimum (1.0: never
    fall, however slowly) is not the best within the limit. Backward induction written here on Gymnasium's P."""
    from mcrl.envs._registry import make

    table = gym.make("FrozenLake8x8-v1").unwrapped.P
    horizon, n = 200, len(table)
    v = np.zeros(n)
    for _ in range(horizon):
        v = np.array([max(sum(p * (r + (0.0 if done else v[s2])) for p, s2, r, done in table[s][a])
                          for a in table[s]) for s in range(n)])
    model = make("FrozenLake8x8-v1").model
    optimal = solve_optimal(model)
    best, policy_within = time_limited_start_values(model, optimal.policy, horizon)
    assert optimal.start_value == pytest.approx(1.0)
    assert best == pytest.approx(v[0], rel=1e-12) and 0.91 < best < 0.92
    assert policy_within < 0.05  # the untruncated optimum is slow: most of its episodes are cut
    uniform = np.full((n, 4), 0.25)
    assert time_limited_start_values(model, uniform, 10_000)[1] == pytest.approx(
        evaluate_policy(model, uniform).start_value, abs=1e-9)  # a limit that never binds changes nothing
