import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._rollouts import simulate
from mcrl.episodes._batch import EpisodeBatch
from mcrl.policies._tabular import uniform_policy
from mcrl.prediction._tabular import accumulate_batch_kernel, accumulate_batch_reference, predict, predict_policy


def batch_of(episodes, n_states=1, n_actions=1):
    """episodes: lists of (state, action, reward); every episode terminates."""
    rows = [step for ep in episodes for step in ep]
    offsets = np.concatenate([[0], np.cumsum([len(ep) for ep in episodes])])
    terminated = np.zeros(len(rows), bool)
    terminated[offsets[1:] - 1] = True
    return EpisodeBatch(offsets, [s for s, _, _ in rows], [a for _, a, _ in rows], [r for _, _, r in rows],
                        terminated, np.zeros(len(rows), bool), np.zeros(len(rows)), StateSpace.discrete(n_states),
                        n_actions)


def test_exercise_5_5_first_visit_10_every_visit_5_5():
    # One nonterminal state, an episode of 10 steps with reward +1 each, gamma 1 (Sutton & Barto Exercise 5.5).
    batch = batch_of([[(0, 0, 1.0)] * 10])
    assert predict(batch, method="first-visit").values[0] == 10.0
    assert predict(batch, method="every-visit").values[0] == pytest.approx(5.5)


def test_clustered_standard_error_by_hand():
    # State 0: episode A returns (from the back) 1 and 2 at its two visits; episode B returns 4 at one visit.
    batch = batch_of([[(0, 0, 1.0), (0, 0, 1.0)], [(0, 0, 4.0)]])
    every = predict(batch, method="every-visit")
    # S_e = (2 + 1, 4), N_e = (2, 1): v = 7 / 3; residuals 3 - 2v = -5/3, 4 - v = 5/3
    v = 7 / 3
    se = np.sqrt(2 / 1 * ((3 - 2 * v) ** 2 + (4 - v) ** 2)) / 3
    assert every.values[0] == pytest.approx(v)
    assert every.standard_error[0] == pytest.approx(se)
    first = predict(batch, method="first-visit")  # returns 2 and 4: mean 3, sd sqrt(2), se 1
    assert first.values[0] == pytest.approx(3.0)
    assert first.standard_error[0] == pytest.approx(1.0)
    assert first.visits[0] == 2 and every.visits[0] == 3


def test_constant_step_size_by_hand():
    # alpha 0.5, returns 2 then 4 (one visit each): V = 0 -> 1 -> 2.5
    batch = batch_of([[(0, 0, 2.0)], [(0, 0, 4.0)]])
    assert predict(batch, step_size=0.5).values[0] == pytest.approx(2.5)


def test_constant_step_updates_an_episode_in_time_order_as_gradient_mc_does():
    # one state visited twice: rewards 0 then 2, gamma 0.5, so G_0 = 1 and G_1 = 2; alpha 0.5 in time order:
    # V = 0 -> 0.5 (G_0) -> 1.25 (G_1); the other order would give 1.0
    batch = batch_of([[(0, 0, 0.0), (0, 0, 2.0)]])
    assert predict(batch, method="every-visit", gamma=0.5, step_size=0.5).values[0] == pytest.approx(1.25)
    assert predict(batch, method="first-visit", gamma=0.5, step_size=0.5).values[0] == pytest.approx(0.5)
    from mcrl import gradient_mc

    rng = np.random.default_rng(5)
    data = [[(int(s), 0, float(r)) for s, r in zip(rng.integers(0, 3, n), rng.normal(size=n), strict=True)]
            for n in rng.integers(1, 8, 20)]
    batch = batch_of(data, n_states=3)
    for method in ("every-visit", "first-visit"):
        table = predict(batch, method=method, gamma=0.9, step_size=0.1).values
        one_hot = gradient_mc(batch, "onehot", step_size=0.1, method=method, gamma=0.9).weights
        np.testing.assert_allclose(table, one_hot, rtol=1e-12, atol=1e-15)


def test_action_values_by_hand():
    batch = batch_of([[(0, 1, 1.0), (1, 0, 2.0)], [(0, 0, -1.0)]], n_states=2, n_actions=2)
    q = predict(batch, target="q").values
    assert q[0, 1] == 3.0 and q[1, 0] == 2.0 and q[0, 0] == -1.0 and np.isnan(q[1, 1])


@pytest.mark.parametrize("method", ["first-visit", "every-visit"])
def test_random_walk_agrees_with_true_values(random_walk_env, method):
    # Example 6.2's true values are 1/6 .. 5/6; every estimate within 4 standard errors (seeded).
    policy = uniform_policy(random_walk_env.state_space, 1)
    result = predict_policy(random_walk_env, policy, 40_000, method=method, seed=11)
    truth = np.arange(1, 6) / 6
    assert np.all(np.abs(result.values - truth) < 4 * result.standard_error)
    assert np.all(result.standard_error < 0.01)


def test_fused_kernel_equals_simulate_then_predict(random_walk_env):
    policy = uniform_policy(random_walk_env.state_space, 1)
    for method in ("first-visit", "every-visit"):
        fused = predict_policy(random_walk_env, policy, 3000, method=method, seed=5, n_streams=1)
        batch = predict(simulate(random_walk_env, policy, 3000, seed=5, n_streams=1), method=method)
        np.testing.assert_array_equal(fused.values, batch.values)
        np.testing.assert_array_equal(fused.standard_error, batch.standard_error)


def test_same_bits_with_one_or_two_threads(random_walk_env):
    policy = uniform_policy(random_walk_env.state_space, 1)
    one = predict_policy(random_walk_env, policy, 20_000, seed=3, threads=1, n_streams=4)
    two = predict_policy(random_walk_env, policy, 20_000, seed=3, threads=2, n_streams=4)
    np.testing.assert_array_equal(one.values, two.values)
    np.testing.assert_array_equal(one.standard_error, two.standard_error)
    other = predict_policy(random_walk_env, policy, 20_000, seed=4, threads=2, n_streams=4)
    assert not np.array_equal(one.values, other.values)


episodes = st.lists(st.lists(st.tuples(st.integers(0, 3), st.integers(-3, 3)), min_size=1, max_size=10),
                    min_size=1, max_size=10)


@settings(max_examples=60, deadline=None)
@given(episodes, st.sampled_from([1.0, 0.9]), st.booleans(), st.sampled_from([0.0, 0.1]))
def test_accumulator_kernel_matches_twin(data, gamma, first_visit, alpha):
    key = np.array([k for ep in data for k, _ in ep])
    reward = np.array([float(r) for ep in data for _, r in ep])
    offsets = np.concatenate([[0], np.cumsum([len(ep) for ep in data])]).astype(np.int64)
    acc, v, steady = accumulate_batch_kernel(key, reward, offsets, 4, gamma, first_visit, alpha)
    acc_twin, v_twin, steady_twin = accumulate_batch_reference(key, reward, offsets, 4, gamma, first_visit, alpha)
    np.testing.assert_allclose(acc, acc_twin, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(v, v_twin, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(steady, steady_twin, rtol=1e-12, atol=1e-9)


def test_truncated_episodes_are_counted(random_walk_env):
    policy = uniform_policy(random_walk_env.state_space, 1)
    result = predict_policy(random_walk_env, policy, 1000, seed=1, max_steps=2)
    # From the centre no exit is possible within 2 steps: every episode is cut.
    assert result.n_truncated == 1000 and result.n_steps == 2000


@pytest.mark.parametrize("kwargs, message", [
    ({"method": "third-visit"}, "method"), ({"gamma": 1.5}, "gamma"), ({"target": "x"}, "target"),
    ({"step_size": 0.0}, "step size"),
])
def test_bad_options(random_walk_env, kwargs, message):
    policy = uniform_policy(random_walk_env.state_space, 1)
    with pytest.raises(McrlInputError, match=message):
        predict_policy(random_walk_env, policy, 10, **kwargs)


def test_bad_episode_counts(random_walk_env):
    policy = uniform_policy(random_walk_env.state_space, 1)
    for n in (0, -3, 2.5, True):
        with pytest.raises(McrlInputError, match="episodes"):
            predict_policy(random_walk_env, policy, n)


def test_a_policy_that_does_not_cover_a_visited_state_is_refused(random_walk_env):
    from mcrl.policies._tabular import TabularPolicy

    defined = np.array([True, True, True, False, True])
    policy = TabularPolicy(np.ones((5, 1)), defined, random_walk_env.state_space, "partial")
    with pytest.raises(McrlInputError, match="does not define state 3"):
        predict_policy(random_walk_env, policy, 100, seed=0)
    with pytest.raises(McrlInputError, match="does not define state 3"):
        simulate(random_walk_env, policy, 100, seed=0)


@pytest.mark.parametrize("method", ["first-visit", "every-visit"])
def test_constant_step_standard_errors_match_the_spread_over_seeds(method):
    """19-state walk, alpha = 0.05, 500 episodes, 200 seeds. Every-visit's returns of one episode are alike (a walk's
    visits to a state share its exit), so the episode moves the estimate together: the standard errors once treated
    each return as independent and were 2-4 times too small in the middle (coverage 28-40 %)."""
    from mcrl import make, uniform_policy

    env = make("mcrl/RandomWalk19-v0")
    policy = uniform_policy(env.state_space, 1)
    runs = [predict_policy(env, policy, 500, method=method, step_size=0.05, seed=seed) for seed in range(200)]
    values = np.array([run.values for run in runs])
    errors = np.array([run.standard_error for run in runs])
    middle = [4, 9, 14]
    spread = values.std(axis=0, ddof=1)[middle]
    np.testing.assert_allclose(errors.mean(axis=0)[middle], spread, rtol=0.15)  # 200 seeds: spread known to 5 %
    covered = (np.abs(values - np.linspace(-0.9, 0.9, 19)) <= 1.96 * errors).mean(axis=0)[middle]
    assert (covered > 0.9).all() and (covered < 0.99).all(), covered
