"""Off-policy estimators: compiled kernels against the naive reference, hand-computed cases, log space, identities,
and the textbook's Examples 5.4 and 5.5.

Statistical checks use fixed seeds and state their tolerance in standard errors; agreement between the compiled
kernels and the reference is to 1e-9 relative (the kernels regroup sums and use fused multiply-adds).
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mcrl
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._blackjack import model_state
from mcrl.episodes._batch import EpisodeBatch
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import (
    KernelInputs,
    episode_contributions,
    estimate,
    exp_nonpositive,
    fit_q_model,
    prepare_estimators,
    random_halves,
    subset,
)
from mcrl.ope._names import ESTIMATORS
from twins.ope_reference import dr_recursive_reference, estimates_reference, fit_q_reference, terms_reference

RTOL = 1e-9
RANDOM = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def batch_from_steps(episodes, behavior_prob, target_probs=None, target_logp=None, n_states=1, n_actions=2,
                     truncated_last=()):
    """episodes: lists of (state, action, reward); one behaviour probability per step (flat)."""
    rows = [step for ep in episodes for step in ep]
    offsets = np.concatenate([[0], np.cumsum([len(ep) for ep in episodes])])
    terminated = np.zeros(len(rows), bool)
    truncated = np.zeros(len(rows), bool)
    for i, end in enumerate(offsets[1:] - 1):
        (truncated if i in truncated_last else terminated)[end] = True
    batch = EpisodeBatch(offsets, [s for s, _, _ in rows], [a for _, a, _ in rows], [r for _, _, r in rows],
                         terminated, truncated, np.log(behavior_prob), StateSpace.discrete(n_states), n_actions)
    if target_probs is not None:
        policy = mcrl.TabularPolicy(np.asarray(target_probs, float), np.ones(n_states, bool), batch.state_space)
        return OffPolicyBatch.from_policy(batch, policy)
    return OffPolicyBatch(batch, target_logp)


def compiled_all(data, *, gamma=1.0, clip=None, truncate=None, q_model=None, counts=None):
    """The seven estimates of one compiled pass, by name."""
    inputs = KernelInputs.of(data, gamma, math.log(clip) if clip else math.inf,
                             math.log(truncate) if truncate else math.inf, q_model)
    counts = np.ones(data.episodes.n_episodes) if counts is None else np.asarray(counts, float)
    return dict(zip(ESTIMATORS, inputs.values(counts), strict=True))


def assert_same(got, want, rtol=RTOL):
    for name, value in want.items():
        if math.isnan(value):
            assert math.isnan(got[name]), name
        else:
            assert got[name] == pytest.approx(value, rel=rtol, abs=1e-12), name


@st.composite
def random_logs(draw):
    """Small random logs: 1-6 episodes of 1-5 steps, per-step behaviour probabilities, a target table with zeros
    (so some episodes have weight 0), some episodes truncated, and a random Q model."""
    n_states, n_actions = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    lengths = draw(st.lists(st.integers(1, 5), min_size=1, max_size=6))
    n = sum(lengths)
    steps = st.lists(st.tuples(st.integers(0, n_states - 1), st.integers(0, n_actions - 1),
                               st.sampled_from([-1.0, 0.0, 0.5, 2.0])), min_size=n, max_size=n)
    flat = draw(steps)
    episodes, k = [], 0
    for length in lengths:
        episodes.append(flat[k:k + length])
        k += length
    behavior = draw(st.lists(st.sampled_from([0.05, 0.25, 0.5, 0.9, 1.0]), min_size=n, max_size=n))
    weights = np.array(draw(st.lists(st.sampled_from([0.0, 0.2, 1.0, 3.0]), min_size=n_states * n_actions,
                                     max_size=n_states * n_actions))).reshape(n_states, n_actions)
    weights[weights.sum(axis=1) == 0, 0] = 1.0
    target = weights / weights.sum(axis=1, keepdims=True)
    truncated = set(draw(st.lists(st.integers(0, len(lengths) - 1), max_size=2)))
    data = batch_from_steps(episodes, behavior, target, n_states=n_states, n_actions=n_actions,
                            truncated_last=truncated)
    q = np.array(draw(st.lists(st.sampled_from([-2.0, -0.5, 0.0, 1.0, 3.0]), min_size=n_states * n_actions,
                               max_size=n_states * n_actions))).reshape(n_states, n_actions)
    return data, q


options = st.fixed_dictionaries({
    "gamma": st.sampled_from([1.0, 0.9, 0.0]),
    "clip": st.sampled_from([None, 1.5, 0.7]),
    "truncate": st.sampled_from([None, 2.0]),
})


# ---------------------------------------------------------------------------------------------------------------
# Compiled kernels against the naive reference
# ---------------------------------------------------------------------------------------------------------------

@RANDOM
@given(logs=random_logs(), settings_=options, data=st.data())
def test_every_estimator_matches_the_naive_reference_on_random_logs(logs, settings_, data):
    batch, q = logs
    counts = np.array(data.draw(st.lists(st.integers(0, 3), min_size=batch.episodes.n_episodes,
                                         max_size=batch.episodes.n_episodes)), float)
    if counts.sum() == 0:
        counts[0] = 1.0
    want = estimates_reference(batch, q_model=q, counts=counts, **settings_)
    assert_same(compiled_all(batch, q_model=q, counts=counts, **settings_), want)


@RANDOM
@given(logs=random_logs(), settings_=options)
def test_per_episode_terms_match_the_reference(logs, settings_):
    """Contributions of the unbiased estimators; pseudo-values (delta method) of the self-normalised ones, against
    the reference's numerical derivative in the counts (central differences: tolerance 1e-6)."""
    batch, q = logs
    inputs = KernelInputs.of(batch, settings_["gamma"],
                             math.log(settings_["clip"]) if settings_["clip"] else math.inf,
                             math.log(settings_["truncate"]) if settings_["truncate"] else math.inf, q)
    values, terms, _ = inputs.terms()
    for j, name in enumerate(ESTIMATORS):
        want = np.array(terms_reference(batch, name, q_model=q, **settings_))
        if np.isnan(want).all():
            assert np.isnan(terms[j]).all(), name
            continue
        assert terms[j] == pytest.approx(want, rel=1e-6, abs=1e-6), name
        assert terms[j].mean() == pytest.approx(values[j], rel=1e-9, abs=1e-12), name


@RANDOM
@given(logs=random_logs(), gamma=st.sampled_from([1.0, 0.9]), data=st.data())
def test_q_fit_matches_the_reference(logs, gamma, data):
    batch, _ = logs
    counts = np.array(data.draw(st.lists(st.integers(0, 2), min_size=batch.episodes.n_episodes,
                                         max_size=batch.episodes.n_episodes)), float)
    if counts.sum() == 0:
        counts[-1] = 1.0
    np.testing.assert_allclose(fit_q_model(batch, gamma=gamma, counts=counts),
                               fit_q_reference(batch, gamma, counts), rtol=RTOL, atol=1e-12)


@RANDOM
@given(logs=random_logs(), gamma=st.sampled_from([1.0, 0.9, 0.0]))
def test_doubly_robust_is_jiang_and_li_recursion(logs, gamma):
    batch, q = logs
    assert estimate(batch, "dr", gamma=gamma, q_model=q) == pytest.approx(
        dr_recursive_reference(batch, q, gamma), rel=RTOL, abs=1e-12)


def test_fast_exponential_is_accurate_to_two_ulp():
    x = -np.concatenate([np.geomspace(1e-300, 700, 20_000), np.linspace(0, 745, 20_001),
                         spawn_generators(5, 1)[0].uniform(0, 708, 20_000)])
    got = np.array([exp_nonpositive(v) for v in x[::3]])
    want = np.exp(x[::3].astype(np.longdouble))  # libm's float64 exp is itself off by up to 0.5 ulp
    normal = want > np.finfo(float).tiny
    ulp = np.spacing(want[normal].astype(float))
    extended = np.finfo(np.longdouble).eps < np.finfo(float).eps  # not on every platform
    assert np.max(np.abs(got[normal] - want[normal]) / ulp) <= (2.0 if extended else 2.5)
    assert exp_nonpositive(0.0) == 1.0 and exp_nonpositive(-np.inf) == 0.0 and exp_nonpositive(-800.0) == 0.0
    assert np.isnan(exp_nonpositive(np.nan))  # the kernels meet NaN in rows that fail a check


# ---------------------------------------------------------------------------------------------------------------
# Hand-computed cases
# ---------------------------------------------------------------------------------------------------------------

def two_episodes():
    """One state, b = (0.5, 0.5), pi = (0.8, 0.2): ratio 1.6 for action 0 and 0.4 for action 1.
    Episode 1: actions 0, 0 with rewards 1, 2 (weights 1.6, 2.56; G = 3). Episode 2: action 1, reward 4
    (weight 0.4; G = 4)."""
    return batch_from_steps([[(0, 0, 1.0), (0, 0, 2.0)], [(0, 1, 4.0)]], [0.5, 0.5, 0.5], [[0.8, 0.2]])


def test_estimators_by_hand():
    data, q = two_episodes(), np.array([[1.0, 2.0]])  # V(s) = 0.8 * 1 + 0.2 * 2 = 1.2
    got = {name: estimate(data, name, q_model=q) for name in ESTIMATORS[1:]}
    assert got["ois"] == pytest.approx((2.56 * 3 + 0.4 * 4) / 2)
    assert got["wis"] == pytest.approx((2.56 * 3 + 0.4 * 4) / (2.56 + 0.4))
    assert got["pdis"] == pytest.approx((1.6 * 1 + 2.56 * 2 + 0.4 * 4) / 2)
    # t = 0: D = 1.6 + 0.4, sum w R = 1.6 + 1.6; t = 1: D = 2.56 + 0.4 (episode 2 ended, weight kept), sum = 5.12
    assert got["wpdis"] == pytest.approx(3.2 / 2.0 + 5.12 / 2.96)
    # delta: episode 1: 1 - 1 + 1.2 = 1.2, then 2 - 1 + 0 = 1; episode 2: 4 - 2 + 0 = 2
    assert got["dr"] == pytest.approx(((1.2 + 1.6 * 1.2 + 2.56 * 1) + (1.2 + 0.4 * 2)) / 2)
    assert got["wdr"] == pytest.approx(1.2 + (1.6 * 1.2 + 0.4 * 2) / 2.0 + 2.56 * 1 / 2.96)


def test_clipping_and_truncation_by_hand():
    data = two_episodes()
    # clip 1.5: episode 1 weights 1.5, 2.25
    assert estimate(data, "ois", clip=1.5) == pytest.approx((2.25 * 3 + 0.4 * 4) / 2)
    assert estimate(data, "pdis", clip=1.5) == pytest.approx((1.5 * 1 + 2.25 * 2 + 0.4 * 4) / 2)
    # truncate 2: episode 1 weights 1.6, min(2.56, 2) = 2
    assert estimate(data, "ois", truncate=2.0) == pytest.approx((2.0 * 3 + 0.4 * 4) / 2)
    assert estimate(data, "wis", truncate=2.0) == pytest.approx((2.0 * 3 + 0.4 * 4) / 2.4)
    # both: weights 1.5, min(2.25, 2) = 2
    assert estimate(data, "pdis", clip=1.5, truncate=2.0) == pytest.approx((1.5 + 2.0 * 2 + 0.4 * 4) / 2)


def test_discounting_by_hand():
    data = two_episodes()
    assert estimate(data, "ois", gamma=0.5) == pytest.approx((2.56 * (1 + 0.5 * 2) + 0.4 * 4) / 2)
    assert estimate(data, "pdis", gamma=0.5) == pytest.approx((1.6 + 0.5 * 2.56 * 2 + 0.4 * 4) / 2)


def test_contributions_by_hand():
    data = two_episodes()
    np.testing.assert_allclose(episode_contributions(data, "ois"), [2.56 * 3, 0.4 * 4])
    np.testing.assert_allclose(episode_contributions(data, "pdis"), [1.6 + 2.56 * 2, 0.4 * 4])
    wis = (2.56 * 3 + 0.4 * 4) / 2.96
    np.testing.assert_allclose(episode_contributions(data, "wis"),
                               [wis + 2 * 2.56 * (3 - wis) / 2.96, wis + 2 * 0.4 * (4 - wis) / 2.96])


# ---------------------------------------------------------------------------------------------------------------
# Log space: 10,000-step episodes
# ---------------------------------------------------------------------------------------------------------------

T_LONG = 10_000


def long_episodes(ratios, returns):
    """Episodes of T_LONG steps in one state; the ratio of each step is given (through the target's logged
    log-probability, b = 0.5) and the reward is the return, on the last step."""
    episodes = [[(0, 0, 0.0)] * (T_LONG - 1) + [(0, 0, g)] for g in returns]
    return batch_from_steps(episodes, np.full(T_LONG * len(returns), 0.5),
                            target_logp=np.log(0.5 * np.concatenate(ratios)))


def test_weights_that_overflow_midway_cancel_exactly_in_log_space():
    # ratio 2 for 5000 steps then 0.5 for 5000: every weight is 1, but 2^5000 overflows a linear-space product
    up_down = np.concatenate([np.full(T_LONG // 2, 2.0), np.full(T_LONG // 2, 0.5)])
    data = long_episodes([up_down] * 3, [1.0, 2.0, 6.0])
    naive = estimates_reference(data)
    assert not (math.isfinite(naive["wis"]) or math.isfinite(naive["ois"]) or math.isfinite(naive["wpdis"]))
    for name in ("ois", "wis", "pdis", "wpdis"):
        assert estimate(data, name) == pytest.approx(3.0, rel=1e-10), name


def test_self_normalised_estimates_of_overflowing_weights_are_finite():
    # two episodes of weight 2^10000 (returns 1, 3) and one of weight 2^-10000 (return 100)
    data = long_episodes([np.full(T_LONG, 2.0)] * 2 + [np.full(T_LONG, 0.5)], [1.0, 3.0, 100.0])
    assert math.isnan(estimates_reference(data)["wis"])
    assert estimate(data, "wis") == pytest.approx(2.0, rel=1e-12)
    assert estimate(data, "wpdis") == pytest.approx(2.0, rel=1e-12)
    assert estimate(data, "ois") == math.inf  # (2^10000 * 4 + ...) / 3 is beyond float64: the honest answer
    np.testing.assert_allclose(episode_contributions(data, "wis"), [0.5, 3.5, 2.0], rtol=1e-12)
    # truncating the cumulative weight at 10^6 makes every weight but the last small one 10^6
    assert estimate(data, "ois", truncate=1e6) == pytest.approx(1e6 * 4 / 3, rel=1e-12)


def test_underflowing_weights_keep_their_ratios():
    # every weight is 2^-10000 (0 in float64), yet they are equal, so wis is the mean return
    data = long_episodes([np.full(T_LONG, 0.5)] * 3, [1.0, 3.0, 5.0])
    assert math.isnan(estimates_reference(data)["wis"])
    assert estimate(data, "wis") == pytest.approx(3.0, rel=1e-12)
    assert estimate(data, "wpdis") == pytest.approx(3.0, rel=1e-12)
    assert estimate(data, "ois") == 0.0  # 3 * 2^-10000 underflows: correct to float64


def test_doubly_robust_on_ten_thousand_step_episodes():
    # state 0: pi = (1, 0), so action 0 has ratio 2 (b = 0.5); state 1: pi = (0.25, 0.75), action 0 ratio 0.5
    episode = [(0, 0, 0.0)] * (T_LONG // 2) + [(1, 0, 0.0)] * (T_LONG // 2 - 1)
    episodes = [episode + [(1, 0, g)] for g in (1.0, 2.0, 6.0)]
    data = batch_from_steps(episodes, np.full(3 * T_LONG, 0.5), [[1.0, 0.0], [0.25, 0.75]], n_states=2)
    zero_q = np.zeros((2, 2))
    assert estimate(data, "dr", q_model=zero_q) == pytest.approx(3.0, rel=1e-10)
    assert estimate(data, "wdr", q_model=zero_q) == pytest.approx(3.0, rel=1e-10)
    q = np.array([[3.0, 0.0], [3.0, 3.0]])  # the exact q of these logs' "policy": every return's mean is 3
    assert estimate(data, "wdr", q_model=q) == pytest.approx(3.0, rel=1e-10)
    assert np.isfinite(episode_contributions(data, "dr", q_model=q)).all()


def test_an_episode_with_count_zero_is_left_out_entirely():
    heavy = long_episodes([np.full(T_LONG, 2.0), np.full(T_LONG, 0.5), np.full(T_LONG, 0.5)], [7.0, 1.0, 3.0])
    for name in ("ois", "wis", "pdis", "wpdis"):
        without = estimate(heavy, name, counts=np.array([0.0, 1.0, 1.0]))
        assert without == pytest.approx(estimate(subset(heavy, [1, 2]), name), rel=1e-12), name
    assert estimate(heavy, "wis", counts=np.array([0.0, 1.0, 1.0])) == pytest.approx(2.0)


# ---------------------------------------------------------------------------------------------------------------
# Identities
# ---------------------------------------------------------------------------------------------------------------

def blackjack_logs(n_episodes, seed, behaviour=None, target=None):
    env = mcrl.make("Blackjack-v1")
    behaviour = behaviour or mcrl.uniform_policy(env.state_space, 2)
    episodes = mcrl.simulate(env, behaviour, n_episodes, seed=seed)
    return OffPolicyBatch.from_policy(episodes, target or behaviour)


def test_per_episode_terms_are_the_same_bits_on_one_or_two_threads(monkeypatch):
    from mcrl.ope import _estimators

    monkeypatch.setattr(_estimators, "TERMS_BLOCK_EPISODES", 50)  # 301 episodes: blocks of 150 and 151
    data = blackjack_logs(301, seed=3, target=mcrl.blackjack_threshold_policy(19))
    inputs = prepare_estimators(data, ESTIMATORS[1:], seed=4).main
    one, two = inputs.terms(threads=1), inputs.terms(threads=2)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(one[1]).all() and one[1].shape == (len(ESTIMATORS), 301)


def test_the_terms_pass_gives_the_estimates_bit_for_bit():
    data = blackjack_logs(400, seed=8, target=mcrl.blackjack_threshold_policy(18))
    prepared = prepare_estimators(data, ESTIMATORS[1:], clip=3.0, gamma=0.9, seed=2)
    assert prepared.terms().values == prepared.values()


def test_integer_counts_equal_repeated_episodes():
    data = blackjack_logs(40, seed=3, target=mcrl.blackjack_threshold_policy(18))
    rng = spawn_generators(8, 1)[0]
    counts = rng.integers(0, 4, data.episodes.n_episodes).astype(float)
    repeated = subset(data, np.repeat(np.arange(data.episodes.n_episodes), counts.astype(int)))
    q = rng.normal(size=(data.episodes.state_space.n, 2))
    for name in ESTIMATORS[1:]:
        assert estimate(data, name, counts=counts, q_model=q) == pytest.approx(
            estimate(repeated, name, q_model=q), rel=1e-12), name


def test_target_equal_to_behaviour_makes_every_importance_estimate_the_mean_return():
    data = blackjack_logs(3000, seed=5)
    mean_return = float(np.mean(mcrl.discounted_returns(data.episodes.reward, data.episodes.offsets)[
        data.episodes.offsets[:-1]]))
    assert estimate(data, "on-policy") == pytest.approx(mean_return, rel=1e-12)
    for name in ("ois", "wis", "pdis", "wpdis"):
        assert estimate(data, name) == pytest.approx(mean_return, rel=1e-12), name


def test_one_step_episodes_make_wpdis_equal_wis():
    data = batch_from_steps([[(0, 0, 1.0)], [(0, 1, 3.0)], [(0, 0, -2.0)]], [0.5, 0.5, 0.5], [[0.9, 0.1]])
    assert estimate(data, "wpdis") == pytest.approx(estimate(data, "wis"), rel=1e-14)


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_doubly_robust_with_the_exact_q_of_a_deterministic_env_has_zero_variance(corridor_env, gamma):
    env = corridor_env
    behaviour = mcrl.uniform_policy(env.state_space, 2)
    target = mcrl.TabularPolicy(np.tile([0.2, 0.8], (4, 1)), np.ones(4, bool), env.state_space)
    exact = mcrl.evaluate_policy(env.model, target, gamma=gamma)
    episodes = mcrl.simulate(env, behaviour, 500, seed=9, max_steps=10_000)
    assert episodes.n_truncated == 0
    data = OffPolicyBatch.from_policy(episodes, target)
    terms = episode_contributions(data, "dr", gamma=gamma, q_model=exact.q)
    # every episode starts in state 0 and every delta_t = R + gamma V(S') - Q(S, A) is 0: each term is v(0)
    np.testing.assert_allclose(terms, exact.v[0], rtol=1e-9)
    assert np.std(terms) < 1e-9
    assert estimate(data, "wdr", gamma=gamma, q_model=exact.q) == pytest.approx(exact.v[0], rel=1e-9)
    assert np.std(episode_contributions(data, "pdis", gamma=gamma)) > 1.0  # importance sampling alone is noisy


def test_fitted_q_with_target_equal_to_behaviour_is_every_visit_mc():
    data = blackjack_logs(2000, seed=12)
    mc = mcrl.predict(data.episodes, method="every-visit", target="q").values
    np.testing.assert_allclose(fit_q_model(data), np.nan_to_num(mc, nan=0.0), rtol=1e-12, atol=1e-12)


def test_fitted_q_is_cross_fitted_on_two_seeded_random_folds():
    data = blackjack_logs(101, seed=4, target=mcrl.blackjack_threshold_policy(18))
    a = prepare_estimators(data, ("dr", "wdr"), seed=spawn_generators(1, 1)[0], cross_fit_splits=1)
    b = prepare_estimators(data, ("dr", "wdr"), seed=spawn_generators(1, 1)[0], cross_fit_splits=1)
    c = prepare_estimators(data, ("dr", "wdr"), seed=spawn_generators(2, 1)[0], cross_fit_splits=1)
    assert a.n_episodes == 101 and "cross-fitted" in a.q_source and "50 and 51 episodes" in a.q_source
    assert a.values() == b.values()
    assert not np.array_equal(a.q_models[0], c.q_models[0])
    fold_a, fold_b = random_halves(101, spawn_generators(1, 1)[0])
    np.testing.assert_allclose(a.q_models[0], fit_q_model(subset(data, fold_a)), rtol=1e-12)
    np.testing.assert_allclose(a.q_models[1], fit_q_model(subset(data, fold_b)), rtol=1e-12)
    # Every episode counts, each corrected with the Q of the fold it is not in: dr is the mean over both folds of
    # each fold's dr with the other fold's Q (the influence through the Qs in the terms sums to 0).
    by_fold = [estimate(subset(data, fold), "dr", q_model=q) for fold, q in ((fold_a, a.q_models[1]),
                                                                              (fold_b, a.q_models[0]))]
    assert a.values()["dr"] == pytest.approx((50 * by_fold[0] + 51 * by_fold[1]) / 101, rel=1e-12)
    assert len(episode_contributions(data, "dr", seed=spawn_generators(1, 1)[0])) == 101


def test_random_halves_are_exact_halves_and_every_split_is_equally_likely():
    rng = spawn_generators(5, 1)[0]
    for n in (2, 3, 8, 101, 100_001):
        a, b = random_halves(n, rng)
        assert len(a) == n // 2 and len(b) == n - n // 2
        np.testing.assert_array_equal(np.sort(np.concatenate([a, b])), np.arange(n))
        assert np.all(np.diff(a) > 0) and np.all(np.diff(b) > 0)
    draws = 30_000  # 5 positions: 10 splits of 2, each 1 / 10; its count's standard error is 52
    counts = {}
    for _ in range(draws):
        split = tuple(random_halves(5, rng)[0].tolist())
        counts[split] = counts.get(split, 0) + 1
    assert len(counts) == 10
    assert all(abs(c - draws / 10) < 5 * math.sqrt(draws * 0.1 * 0.9) for c in counts.values()), counts


# ---------------------------------------------------------------------------------------------------------------
# Sutton & Barto, Examples 5.4 and 5.5
# ---------------------------------------------------------------------------------------------------------------

def test_example_5_5_weighted_is_is_exactly_one_after_the_first_consistent_episode():
    env = mcrl.make("mcrl/InfiniteVariance-v0")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), 200, seed=55)
    data = OffPolicyBatch.from_policy(episodes, mcrl.deterministic_policy(env.state_space, np.array([0]), 2))
    consistent = np.flatnonzero(np.exp(np.add.reduceat(data.log_ratio, episodes.offsets[:-1])) > 0)
    first = int(consistent[0])
    counts = np.zeros(episodes.n_episodes)
    for k in range(episodes.n_episodes):
        counts[k] = 1.0
        wis = estimate(data, "wis", counts=counts)
        if k < first:
            assert math.isnan(wis)  # no episode consistent with the target yet: no answer
        else:
            assert wis == 1.0
    assert len(consistent) > 5 and estimate(data, "ois") != 1.0


@pytest.fixture(scope="module")
def example_5_4():
    """Blackjack from dealer 2, player sum 13 with a usable ace; uniform behaviour; target stick on 20 or 21."""
    env = mcrl.make("Blackjack-v1")
    start = np.zeros(env.model.n_states)
    start[model_state(13, 2, 1)] = 1.0
    model = dataclasses.replace(env.model, initial_probs=start)
    from_start = Environment("Blackjack-13-2-ace", {}, env.state_space, env.n_actions, env.max_steps,
                             model.kernel_params(), model)
    target = mcrl.blackjack_threshold_policy(20)
    truth = mcrl.evaluate_policy(env.model, target).v[env.state_space.index((13, 2, 1))]
    episodes = mcrl.simulate(from_start, mcrl.uniform_policy(env.state_space, 2), 20_000, seed=54)
    assert set(episodes.state[episodes.offsets[:-1]].tolist()) == {env.state_space.index((13, 2, 1))}
    return OffPolicyBatch.from_policy(episodes, target), truth


def test_example_5_4_true_value(example_5_4):
    _, truth = example_5_4
    assert truth == pytest.approx(-0.27726, abs=1e-3)  # the textbook's value (its rules differ slightly)


def test_example_5_4_ordinary_is_unbiased_and_weighted_is_has_lower_error(example_5_4):
    data, truth = example_5_4
    n_runs, n = 2000, 10
    ois, wis = np.empty(n_runs), np.empty(n_runs)
    for r in range(n_runs):
        run = subset(data, np.arange(r * n, (r + 1) * n))
        ois[r], wis[r] = estimate(run, "ois"), estimate(run, "wis")
    se = ois.std(ddof=1) / math.sqrt(n_runs)
    assert abs(ois.mean() - truth) < 4 * se  # unbiased: within 4 standard errors over 2000 runs
    # Figure 5.3's convention: weighted IS is 0 while no episode is consistent with the target
    wis = np.where(np.isnan(wis), 0.0, wis)
    gap = (ois - truth) ** 2 - (wis - truth) ** 2
    assert gap.mean() > 4 * gap.std(ddof=1) / math.sqrt(n_runs)  # MSE(ois) - MSE(wis) > 4 SE


# ---------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------

def test_bad_options_raise_one_line_errors():
    data, q = two_episodes(), np.zeros((1, 2))
    cases = [
        (lambda: estimate(data, "snis"), "unknown estimator"),
        (lambda: estimate(data, "on-policy"), "on-policy estimator needs target == behaviour"),
        (lambda: estimate(data, "ois", clip=0), "clip must be a number > 0"),
        (lambda: estimate(data, "ois", truncate=-1.0), "truncate must be a number > 0"),
        (lambda: estimate(data, "ois", gamma=1.5), "gamma"),
        (lambda: estimate(data, "ois", counts=[1.0]), "counts need one value per episode"),
        (lambda: estimate(data, "ois", counts=[0.0, 0.0]), "counts are all 0"),
        (lambda: estimate(data, "ois", counts=[1.0, -1.0]), "counts must be finite and >= 0"),
        (lambda: estimate(data, "dr", q_model=np.zeros((2, 2))), "q_model must have shape"),
        (lambda: estimate(data, "dr", q_model=np.full((1, 2), np.nan)), "NaN or infinite"),
        (lambda: prepare_estimators(data, ("ois", "ois")), "listed twice"),
    ]
    for call, message in cases:
        with pytest.raises(McrlInputError, match=message) as info:
            call()
        assert "\n" not in str(info.value)
    column_only = OffPolicyBatch(data.episodes, data.target_logp)
    with pytest.raises(McrlInputError, match="need the target policy's probabilities"):
        estimate(column_only, "wdr", q_model=q)
    assert estimate(column_only, "wis") == estimate(data, "wis")
