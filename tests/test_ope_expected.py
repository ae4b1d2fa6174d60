"""Expected (Rao-Blackwellised) per-decision IS: hand-computed cases, kernels against their twin, agreement with
exact values, the variance reduction it claims (and a case where it has none), log space, bad input.

Statistical checks use fixed seeds and state their tolerance in standard errors (K_SE).
"""

import json
import math

import numpy as np
import pytest

import mcrl
from conftest import tabular_env
from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.exact._solvers import evaluate_policy
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import episode_contributions, estimate
from mcrl.ope._expected import (
    expected_pass,
    expected_pass_reference,
    expected_per_decision,
    fitted_reward_table,
    model_reward_table,
    step_inputs,
)

K_SE = 4.0


def batch(episodes, behaviour_prob, target_probs, n_actions=2):
    """``episodes``: lists of ``(state, action, reward)``; one behaviour probability per step (flat)."""
    rows = [step for ep in episodes for step in ep]
    offsets = np.concatenate([[0], np.cumsum([len(ep) for ep in episodes])])
    terminated = np.zeros(len(rows), bool)
    terminated[offsets[1:] - 1] = True
    target_probs = np.asarray(target_probs, float)
    space = StateSpace.discrete(len(target_probs))
    e = EpisodeBatch(offsets, [s for s, _, _ in rows], [a for _, a, _ in rows], [r for _, _, r in rows], terminated,
                     np.zeros(len(rows), bool), np.log(behaviour_prob), space, n_actions)
    return OffPolicyBatch.from_policy(e, mcrl.TabularPolicy(target_probs, np.ones(len(target_probs), bool), space))


# ---------------------------------------------------------------------------------------------------------------
# By hand
# ---------------------------------------------------------------------------------------------------------------

def hand_case():
    """b = 1/2 everywhere; pi(.|s0) = (0.9, 0.1), pi(.|s1) = (0.25, 0.75); rbar(s0) = (1, 3), rbar(s1) = (4, 2),
    so vbar(s0) = 0.9 + 0.3 = 1.2, vbar(s1) = 1 + 1.5 = 2.5; rho(s0, a0) = 1.8. Two two-step episodes."""
    episodes = [[(0, 0, 1.0), (1, 1, 2.0)], [(0, 0, 5.0), (1, 0, 7.0)]]
    data = batch(episodes, np.full(4, 0.5), [[0.9, 0.1], [0.25, 0.75]])
    return data, np.array([[1.0, 3.0], [4.0, 2.0]])


def test_two_step_episodes_by_hand():
    data, rbar = hand_case()
    r = expected_per_decision(data, gamma=0.9, reward_table=rbar)
    # each episode: vbar(s0) + gamma rho_0 vbar(s1) = 1.2 + 0.9 * 1.8 * 2.5 = 5.25 (the sampled rewards never count)
    np.testing.assert_allclose(r.terms, [5.25, 5.25], rtol=1e-12)
    assert r.value == pytest.approx(5.25, rel=1e-12)
    assert r.standard_error == 0.0
    w = expected_per_decision(data, gamma=0.9, reward_table=rbar, weighted=True)
    # D_0 = 2, D_1 = 1.8 + 1.8: theta_0 = 1.2, theta_1 = 2 * 0.9 * 1.8 * 2.5 / 3.6 = 2.25
    assert w.value == pytest.approx(1.2 + 2.25, rel=1e-12)


def test_weighted_influence_terms_by_hand():
    # the second episode ends after one step with rho = 0.2 (action 1): D_1 = 1.8 + 0.2 = 2
    episodes = [[(0, 0, 1.0), (1, 1, 2.0)], [(0, 1, 5.0)]]
    data = batch(episodes, np.full(3, 0.5), [[0.9, 0.1], [0.25, 0.75]])
    rbar = np.array([[1.0, 3.0], [4.0, 2.0]])
    r = expected_per_decision(data, gamma=0.9, reward_table=rbar)
    np.testing.assert_allclose(r.terms, [5.25, 1.2], rtol=1e-12)
    w = expected_per_decision(data, gamma=0.9, reward_table=rbar, weighted=True)
    # theta_0 = 1.2, theta_1 = 4.05 / 2 = 2.025; IF_1 = (4.05 - 1.8 * 2.025) / 2 = 0.2025, IF_2 = -0.2 * 2.025 / 2
    assert w.value == pytest.approx(3.225, rel=1e-12)
    np.testing.assert_allclose(w.terms, [3.225 + 2 * 0.2025, 3.225 - 2 * 0.2025], rtol=1e-12)
    assert w.terms.mean() == pytest.approx(w.value, rel=1e-12)


def test_first_step_and_later_rows_of_a_table():
    data, rbar = hand_case()
    two_rows = np.stack([rbar, 2.0 * rbar])  # later steps read row 1: vbar(s1) = 5
    r = expected_per_decision(data, gamma=0.9, reward_table=two_rows)
    assert r.value == pytest.approx(1.2 + 0.9 * 1.8 * 5.0, rel=1e-12)


def test_fitted_table_and_its_unseen_entries_by_hand():
    data, _ = hand_case()
    rbar, count = fitted_reward_table(data)
    # row 0: (s0, a0) twice with rewards 1 and 5; row 1: (s1, a1) reward 2, (s1, a0) reward 7; the rest unseen
    assert rbar[0, 0, 0] == 3.0 and count[0, 0, 0] == 2
    assert rbar[1, 1, 1] == 2.0 and rbar[1, 1, 0] == 7.0
    assert np.isnan(rbar[0, 0, 1]) and np.isnan(rbar[1, 0, 0]) and count.sum() == 4


def test_unseen_entries_keep_the_sampled_term():
    # a table that knows only (s1, a1): at s0 the sampled term rho_0 R_1 stays, at s1 the unseen a0 stays sampled
    data, _ = hand_case()
    known = np.full((2, 2), np.nan)
    known[1, 1] = 2.0
    v, u, key = step_inputs(data, np.stack([known, known]))
    np.testing.assert_allclose(v, [0.0, 0.75 * 2.0, 0.0, 0.75 * 2.0])
    np.testing.assert_allclose(u, [1.0, 0.0, 5.0, 7.0])
    value, *_ = expected_pass(data.log_ratio, v, u, key, data.episodes.offsets, 1.0, 4)
    # episode 1: 1.8 * 1 (sampled) + 1.8 * 1.5 (expected at s1); episode 2: 1.8 * 5 + 1.8 * 1.5 + the sampled
    # term of the unseen (s1, a0), 1.8 * (0.25 / 0.5) * 7
    assert value == pytest.approx((1.8 + 2.7 + 9.0 + 2.7 + 6.3) / 2, rel=1e-12)


def test_dr_with_q_equal_to_rbar_is_epdis_plus_the_sampled_correction():
    # Jiang & Li's DR with Q = rbar regroups into EPDIS + sum_t gamma^t w_t (R_{t+1} - rbar(S_t, A_t))
    data, rbar = hand_case()
    gamma = 0.9
    r = expected_per_decision(data, gamma=gamma, reward_table=rbar)
    dr = episode_contributions(data, "dr", gamma=gamma, q_model=rbar)
    e = data.episodes
    correction = []
    for i in range(e.n_episodes):
        w, total = 1.0, 0.0
        for t, k in enumerate(range(e.offsets[i], e.offsets[i + 1])):
            w *= math.exp(data.log_ratio[k])
            total += gamma ** t * w * (e.reward[k] - rbar[e.state[k], e.action[k]])
        correction.append(total)
    np.testing.assert_allclose(dr, r.terms + np.array(correction), rtol=1e-12)
    assert estimate(data, "dr", gamma=gamma, q_model=rbar) == pytest.approx(r.value + np.mean(correction))


def cancelling_env():
    """One action. From state 0: +1 then state 1, or -1 then state 2 (1/2 each); state 1 ends with -1, state 2 with
    +1. Every return is 0, but the expected rewards of the second step are -1 or +1."""
    return tabular_env([[[(0.5, 1, 1.0, False), (0.5, 2, -1.0, False)]], [[(1.0, 0, -1.0, True)]],
                        [[(1.0, 0, 1.0, True)]]], [1.0, 0.0, 0.0])


def test_rao_blackwell_is_termwise_and_the_sum_can_be_noisier():
    env = cancelling_env()
    pi = mcrl.deterministic_policy(env.state_space, np.zeros(3, np.int64), 1)
    data = OffPolicyBatch.from_policy(mcrl.simulate(env, pi, 200, seed=3), pi)
    r = expected_per_decision(data, env=env)
    assert set(np.unique(r.terms).tolist()) == {-1.0, 1.0}  # rbar(0) + rbar(S_1) = 0 -/+ 1
    pdis = r.variance_reduction[0]
    assert pdis.baseline == "pdis" and pdis.baseline_standard_error == 0.0  # PDIS returns 0 every time
    assert pdis.factor == 0.0
    assert abs(r.value) < K_SE * r.standard_error  # still unbiased: exact value 0


# ---------------------------------------------------------------------------------------------------------------
# Kernels against the twin
# ---------------------------------------------------------------------------------------------------------------

def random_inputs(rng, n_episodes, gamma):
    lengths = rng.integers(1, 7, n_episodes)
    n = int(lengths.sum())
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    with np.errstate(divide="ignore"):  # ratio 0: the target never takes the logged action
        log_ratio = np.log(rng.choice([0.0, 0.5, 1.0, 2.0, 3.0], n, p=[0.1, 0.3, 0.2, 0.3, 0.1]))
    v = rng.normal(size=n)
    u = np.where(rng.random(n) < 0.3, rng.normal(size=n), 0.0)
    key = rng.integers(0, 6, n).astype(np.int64)
    return log_ratio, v, u, key, offsets, gamma, 6


@pytest.mark.parametrize("seed", range(40))
def test_kernels_match_the_twin_on_random_logs(seed):
    rng = np.random.default_rng(seed)
    args = random_inputs(rng, int(rng.integers(1, 8)), float(rng.choice([1.0, 0.9, 0.0])))
    got, want = expected_pass(*args), expected_pass_reference(*args)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# Agreement with exact values, and the variance reduction
# ---------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def blackjack_logs():
    env = mcrl.make("Blackjack-v1")
    target = mcrl.blackjack_threshold_policy(20)
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), 60_000, seed=2024)
    return env, OffPolicyBatch.from_policy(episodes, target), evaluate_policy(env.model, target).start_value


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("source", ["model", "fitted"])
def test_blackjack_agrees_with_the_exact_value_and_beats_pdis(blackjack_logs, source, weighted):
    env, data, exact = blackjack_logs
    r = expected_per_decision(data, weighted=weighted, env=env if source == "model" else None, seed=5)
    assert abs(r.value - exact) < K_SE * r.standard_error
    assert r.terms.mean() == pytest.approx(r.value, rel=1e-9)
    per_decision, whole = r.variance_reduction
    assert per_decision.baseline == ("wpdis" if weighted else "pdis")
    assert whole.baseline == ("wis" if weighted else "ois")
    assert per_decision.interval[0] > 1.0  # a reduction: the interval excludes 1
    assert per_decision.interval[0] < per_decision.factor < per_decision.interval[1]
    if not weighted:  # Blackjack's reward comes at the last step, so per-decision IS is ordinary IS here
        assert per_decision.baseline_value == pytest.approx(whole.baseline_value, rel=1e-9)


def test_blackjack_model_table_is_exact_for_naturals():
    env = mcrl.make("Blackjack-v1")
    rbar, aliased = model_reward_table(env.model, mcrl.blackjack_threshold_policy(20).probs, 1.0)
    assert aliased == 10  # (21, d, usable ace): a natural at the start, a soft 21 after hitting
    s = env.state_space.index((21, 10, 1))
    # sticking on a natural wins unless the dealer also has one (sab rules): row 0 is the natural, row 1 is not
    assert rbar[0, s, 0] > rbar[1, s, 0]
    assert rbar[0, s, 1] == rbar[1, s, 1] == 0.0  # hitting a soft 21 cannot bust
    low = env.state_space.index((12, 5, 0))
    assert rbar[0, low, 0] == rbar[1, low, 0]


def pushed_walk(noise=1.0):
    """Five states between two exits (left -1, right +1), start in the middle; action 0 moves left with
    probability 0.7, action 1 right with 0.7; every move adds a reward of +noise or -noise (1/2 each)."""
    outcomes = []
    for s in range(5):
        pairs = []
        for p_right in (0.3, 0.7):
            pair = []
            for p_dir, s2, exit_reward, done in ((1 - p_right, s - 1, -1.0, s == 0), (p_right, s + 1, 1.0, s == 4)):
                r = exit_reward if done else 0.0
                for sign in (1.0, -1.0):
                    pair.append((p_dir / 2, min(max(s2, 0), 4), r + sign * noise, done))
            pairs.append(pair)
        outcomes.append(pairs)
    return tabular_env(outcomes, [0, 0, 1, 0, 0])


@pytest.fixture(scope="module")
def walk_logs():
    env = pushed_walk()
    target = mcrl.TabularPolicy(np.tile([0.3, 0.7], (5, 1)), np.ones(5, bool), env.state_space, "right-0.7")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), 20_000, seed=77)
    return env, OffPolicyBatch.from_policy(episodes, target), evaluate_policy(env.model, target, 0.95).start_value


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("source", ["model", "fitted"])
def test_random_walk_agrees_with_the_exact_value(walk_logs, source, weighted):
    env, data, exact = walk_logs
    r = expected_per_decision(data, weighted=weighted, gamma=0.95, env=env if source == "model" else None)
    assert abs(r.value - exact) < K_SE * r.standard_error
    # the model removes the reward noise; a fitted table brings back the noise of its own means (about as much as
    # PDIS's reward noise), so only the noise of the actions' ratios is gone
    assert r.variance_reduction[0].interval[0] > (4.0 if source == "model" else 1.0)
    assert r.coverage.unseen_pairs == 0


@pytest.mark.parametrize("weighted", [False, True])
def test_fitted_standard_error_includes_the_noise_of_the_table(walk_logs, weighted):
    # over independent replications the spread of the estimate matches its reported standard error (without the
    # table's influence terms the spread is about 2.6 times the reported standard error)
    env, _, _ = walk_logs
    target = mcrl.TabularPolicy(np.tile([0.3, 0.7], (5, 1)), np.ones(5, bool), env.state_space)
    behaviour = mcrl.uniform_policy(env.state_space, 2)
    values, errors = [], []
    for seq in np.random.SeedSequence(11).spawn(60):
        data = OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, 400, seed=seq), target)
        r = expected_per_decision(data, gamma=0.95, weighted=weighted)
        values.append(r.value)
        errors.append(r.standard_error)
    spread, reported = np.std(values, ddof=1), np.sqrt(np.mean(np.square(errors)))
    # the spread of 60 values is known to about 1 / sqrt(2 * 59) = 9%: allow 3 such standard errors
    assert abs(spread / reported - 1.0) < 0.3


def test_the_fit_is_seeded(walk_logs):
    _, data, _ = walk_logs
    a, b = expected_per_decision(data, gamma=0.95, seed=1), expected_per_decision(data, gamma=0.95, seed=1)
    c = expected_per_decision(data, gamma=0.95, seed=2)
    assert a.value == b.value and np.array_equal(a.terms, b.terms)
    assert a.value != c.value


def test_result_to_dict_is_json(blackjack_logs):
    env, data, _ = blackjack_logs
    r = expected_per_decision(data, env=env)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["estimator"] == "epdis" and d["reward_model"] == "model"
    assert d["variance_reduction"][0]["baseline"] == "pdis"
    low, high = r.confidence_interval()
    assert d["interval"] == pytest.approx([low, high])
    assert r.confidence_interval(0.99)[0] < low


# ---------------------------------------------------------------------------------------------------------------
# Log space
# ---------------------------------------------------------------------------------------------------------------

T_LONG = 10_000
TARGET = [[1.0, 0.0], [0.25, 0.75], [0.5, 0.5]]  # with b = 1/2, action 0 has ratio 2 in s0, 1/2 in s1, 1 in s2
RBAR = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 3.0]])


def long_batch(n_up: int, n_down: int, n_episodes: int = 3):
    episode = [(0, 0, 0.0)] * n_up + [(1, 0, 0.0)] * n_down + [(2, 0, 1.0)]
    return batch([episode] * n_episodes, np.full(n_episodes * len(episode), 0.5), TARGET)


def test_weights_that_overflow_midway_give_exact_values():
    # 2^5000 midway, 2^5000 * 2^-4999 = 2 at the last step, where vbar = 3
    data = long_batch(T_LONG // 2, T_LONG // 2 - 1)
    for weighted, want in ((False, 6.0), (True, 3.0)):
        r = expected_per_decision(data, reward_table=RBAR, weighted=weighted)
        assert r.value == pytest.approx(want, rel=1e-9)
        assert np.isfinite(r.terms).all()


def test_weights_beyond_float64_keep_the_weighted_value_finite():
    data = long_batch(T_LONG - 1, 0)  # w = 2^9999 at the last step
    weighted = expected_per_decision(data, reward_table=RBAR, weighted=True)
    assert weighted.value == pytest.approx(3.0, rel=1e-12)
    ordinary = expected_per_decision(data, reward_table=RBAR)
    assert ordinary.value == math.inf  # 3 * 2^9999 is beyond float64: the honest answer
    assert not np.isnan(ordinary.terms).any()


# ---------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------

def one_line_error(call) -> str:
    with pytest.raises(McrlInputError) as info:
        call()
    assert "\n" not in str(info.value)
    return str(info.value)


def test_bad_input_raises_one_line_errors(blackjack_logs):
    env, data, _ = blackjack_logs
    small, rbar = hand_case()
    assert "shape" in one_line_error(lambda: expected_per_decision(small, reward_table=np.zeros((3, 2))))
    assert "shape" in one_line_error(lambda: expected_per_decision(small, reward_table=np.zeros((3, 2, 2))))
    bad = rbar.copy()
    bad[1, 0] = np.nan
    assert "reward_table[0, 1, 0]" in one_line_error(lambda: expected_per_decision(small, reward_table=bad))
    assert "either" in one_line_error(lambda: expected_per_decision(small, reward_table=rbar, env=env))
    assert "FrozenLake" in one_line_error(lambda: expected_per_decision(data, env="FrozenLake-v1"))
    logged_only = OffPolicyBatch(small.episodes, small.target_logp)
    assert "probabilities" in one_line_error(lambda: expected_per_decision(logged_only, reward_table=rbar))
    assert "gamma" in one_line_error(lambda: expected_per_decision(small, reward_table=rbar, gamma=1.5))
    assert "confidence" in one_line_error(lambda: expected_per_decision(small, reward_table=rbar,
                                                                        confidence_level=1.0))
