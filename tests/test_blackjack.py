"""Blackjack: the rules by hand, the compiled simulator against a Python twin and against Gymnasium, the exact model.

Independent references used here: Gymnasium's own rule functions and ``step`` (``gymnasium.envs.toy_text.
blackjack``), brute-force enumeration of the dealer's card sequences, and Sutton & Barto's Figure 5.2. Statistical
comparisons use fixed seeds: chi-square two-sample tests at level 0.001, Monte Carlo means within 4 standard errors.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from fractions import Fraction
from functools import cache

import gymnasium
import numba as nb
import numpy as np
import pytest
from gymnasium.envs.toy_text import blackjack as gym_bj
from scipy.stats import chi2_contingency, chisquare

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import Stream
from mcrl._core.spaces import StateSpace
from mcrl.envs._blackjack import (
    BLACKJACK_STATE_SPACE,
    DEALER_NATURAL,
    DEALER_SCORES,
    N_MODEL_STATES,
    N_OBSERVATIONS,
    BlackjackParams,
    blackjack_model,
    blackjack_threshold_policy,
    deal,
    dealer_final_score_probabilities,
    dealer_hits,
    dealer_outcome_probabilities,
    draw_card,
    exploring_start,
    hit_hand,
    is_natural,
    make_blackjack,
    model_hand,
    model_state,
    stick_reward,
    sum_hand,
    usable_ace,
)
from mcrl.envs._kernel_api import env_exploring_start, env_observe, env_reset
from mcrl.envs._rollouts import simulate, simulate_block
from mcrl.policies._tabular import TabularPolicy

LEVEL = 0.001
"""Significance level of every chi-square test here (fixed seeds, so each test is deterministic)."""

STICK, HIT = 0, 1
FLAG_SETTINGS = [(False, False), (True, False), (False, True), (True, True)]
CARD_P = {card: Fraction(n, len(gym_bj.deck)) for card, n in Counter(gym_bj.deck).items()}
"""The infinite deck as Gymnasium defines it (its 13-card list)."""


def rng(entropy: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))


# ------------------------------------------------------------------------------------------------------------
# Independent references
# ------------------------------------------------------------------------------------------------------------

@cache
def brute_force_dealer(shown: int) -> dict[tuple[int, bool], Fraction]:
    """P(dealer's final (score, natural)) by enumerating every card sequence with Gymnasium's list rules."""
    out: dict[tuple[int, bool], Fraction] = defaultdict(Fraction)

    def play(hand: list[int], p: Fraction) -> None:
        if gym_bj.sum_hand(hand) >= 17:
            out[(gym_bj.score(hand), gym_bj.is_natural(hand))] += p
            return
        for card, p_card in CARD_P.items():
            play(hand + [card], p * p_card)

    for hidden, p_hidden in CARD_P.items():
        play([shown, hidden], p_hidden)
    return dict(out)


def brute_force_dealer_cdf(shown: int) -> list[float]:
    """The cumulative outcome probabilities in the documented sampling order (bust, 17..21, natural)."""
    outcomes = [(0, False), (17, False), (18, False), (19, False), (20, False), (21, False), (21, True)]
    probs, partial_sum, cdf = brute_force_dealer(shown), Fraction(0), []
    for outcome in outcomes:
        partial_sum += probs.get(outcome, Fraction(0))
        cdf.append(float(partial_sum))
    return cdf


DEALER_HAND_OF_OUTCOME = [[10, 6, 10], [10, 7], [10, 8], [10, 9], [10, 10], [5, 6, 10], [1, 10]]
"""A final dealer hand (one that stands) for each outcome of the sampling order."""


@cache
def gymnasium_unwrapped(natural: bool, sab: bool):
    env = gymnasium.make("Blackjack-v1", natural=natural, sab=sab)
    env.reset(seed=0)
    return env.unwrapped


def gymnasium_stick_reward(player: list[int], dealer: list[int], natural: bool, sab: bool) -> float:
    """Gymnasium's own reward for sticking with ``player`` against a dealer hand that already stands."""
    env = gymnasium_unwrapped(natural, sab)
    env.player, env.dealer = list(player), list(dealer)
    _, reward, terminated, _, _ = env.step(STICK)
    assert terminated and env.dealer == dealer  # the dealer stood: no card was drawn
    return reward


def representative_hands(player_sum: int, usable: int) -> list[list[int]]:
    """Non-natural hands with the given (sum, usable ace), including a hard hand that holds an ace."""
    if usable:
        return [[1, player_sum - 11]] if player_sum < 21 else [[1, 4, 6], [1, 1, 9]]
    hands = [[2, player_sum - 2]] if player_sum <= 12 else [[10, player_sum - 10]] if player_sum <= 20 else [
        [10, 9, 2]]
    if player_sum >= 12:
        hands.append([1, 10, player_sum - 11])
    return hands


def playable_states() -> list[tuple[int, int, int]]:
    return [(p, d, u) for d in range(1, 11) for u in (0, 1) for p in range(12 if u else 4, 22)]


def blackjack_episodes_reference(n: int, probs: np.ndarray, natural: bool, sab: bool, env_gen, policy_gen):
    """Episodes by Gymnasium's list rules, drawing uniforms in the compiled simulator's documented order.

    Deal: one uniform whose base-13 digits ``floor(2197 u) = 169 r_dealer + 13 r_first + r_second`` are the
    ranks; hit: one uniform per card; stick: one uniform, inverse CDF over the brute-force dealer outcomes.
    Actions: inverse CDF of the policy row, no draw when the row is one-hot.
    """
    cum = np.cumsum(probs, axis=1)
    states, actions, rewards, ends = [], [], [], []
    for _ in range(n):
        k = min(int(env_gen.random() * 2197), 2196)
        dealer_card, first, second = (min(rank + 1, 10) for rank in (k // 169, (k // 13) % 13, k % 13))
        player = [first, second]
        while True:
            obs = BLACKJACK_STATE_SPACE.index((gym_bj.sum_hand(player), dealer_card, gym_bj.usable_ace(player)))
            if probs[obs].max() == 1.0:
                a = int(np.argmax(probs[obs]))
            else:
                a = int(np.searchsorted(cum[obs], policy_gen.random(), side="right"))
            if a == HIT:
                player.append(min(int(env_gen.random() * 13) + 1, 10))
                done = gym_bj.is_bust(player)
                r = -1.0 if done else 0.0
            else:
                u = env_gen.random()
                outcome = sum(u >= c for c in brute_force_dealer_cdf(dealer_card)[:-1])
                r, done = gymnasium_stick_reward(player, DEALER_HAND_OF_OUTCOME[outcome], natural, sab), True
            states.append(obs)
            actions.append(a)
            rewards.append(r)
            ends.append(done)
            if done:
                break
    return np.array(states), np.array(actions), np.array(rewards), np.array(ends)


def stochastic_policy() -> TabularPolicy:
    """Hit with probability ``clip((21 - sum) / 9, 0.05, 0.95)``: every action is taken in every state."""
    player_sum = BLACKJACK_STATE_SPACE.components(np.arange(N_OBSERVATIONS))[0]
    p_hit = np.clip((21 - player_sum) / 9, 0.05, 0.95)
    probs = np.stack([1 - p_hit, p_hit], axis=1)
    return TabularPolicy(probs, np.ones(N_OBSERVATIONS, bool), BLACKJACK_STATE_SPACE, "soft-threshold")


def gymnasium_episodes(policy: TabularPolicy, n: int, natural: bool, sab: bool, seed: int):
    """Returns and lengths of ``n`` episodes of the real Gymnasium env (seeded once), policy from a Generator."""
    env = gymnasium.make("Blackjack-v1", natural=natural, sab=sab)
    policy_gen = rng(seed)
    returns, lengths = np.zeros(n), np.zeros(n, np.int64)
    obs, _ = env.reset(seed=seed)
    for i in range(n):
        if i:
            obs, _ = env.reset()
        while True:
            a = int(policy_gen.random() < policy.probs[BLACKJACK_STATE_SPACE.index(obs), HIT])
            obs, r, terminated, truncated, _ = env.step(a)
            returns[i] += r
            lengths[i] += 1
            if terminated or truncated:
                break
    return returns, lengths


def compiled_episodes(policy: TabularPolicy, n: int, natural: bool, sab: bool, seed: int):
    batch = simulate(make_blackjack(natural, sab), policy, n, seed=seed)
    return np.add.reduceat(batch.reward, batch.offsets[:-1]), np.diff(batch.offsets)


def two_sample_p_value(a: np.ndarray, b: np.ndarray) -> float:
    """Chi-square test of homogeneity of two samples of category labels."""
    categories = np.union1d(a, b)
    table = np.array([[np.sum(x == c) for c in categories] for x in (a, b)])
    return chi2_contingency(table).pvalue


def optimal_q(model) -> np.ndarray:
    """Value iteration ``q(s, a) = sum p (r + [not terminal] max_b q(s', b))`` to the fixed point (gamma = 1)."""
    v = np.zeros(model.n_states)
    for _ in range(200):
        backup = model.prob * (model.reward + np.where(model.terminated, 0.0, v[model.next_state]))
        q = np.add.reduceat(backup, model.offsets[:-1]).reshape(model.n_states, model.n_actions)
        if np.array_equal(q.max(axis=1), v):
            return q
        v = q.max(axis=1)
    raise AssertionError("value iteration did not converge")


def policy_value(model, probs_obs: np.ndarray) -> np.ndarray:
    """``v_pi`` of the model by iterating the Bellman expectation backup (the episode ends in a few steps)."""
    pi = probs_obs[model.observation_index]
    v = np.zeros(model.n_states)
    for _ in range(200):
        backup = model.prob * (model.reward + np.where(model.terminated, 0.0, v[model.next_state]))
        q = np.add.reduceat(backup, model.offsets[:-1]).reshape(model.n_states, model.n_actions)
        v_new = (pi * q).sum(axis=1)
        if np.array_equal(v_new, v):
            return v
        v = v_new
    raise AssertionError("policy evaluation did not converge")


@nb.njit
def _starts(params, n, exploring, gen):
    out = np.empty(n, np.int64)
    for i in range(n):
        s = env_exploring_start(params, gen) if exploring else env_reset(params, gen)
        out[i] = s
    return out


@nb.njit
def _observe(params, states):
    out = np.empty(len(states), np.int64)
    for i in range(len(states)):
        out[i] = env_observe(params, states[i])
    return out


# ------------------------------------------------------------------------------------------------------------
# Rules, by hand and against Gymnasium's functions
# ------------------------------------------------------------------------------------------------------------

def test_sum_hand_and_usable_ace_by_hand():
    assert sum_hand(7, True) == 17 and usable_ace(7, True)          # A, 6: soft 17
    assert sum_hand(17, True) == 17 and not usable_ace(17, True)    # A, 6, 10: hard 17
    assert sum_hand(2, True) == 12                                  # A, A
    assert sum_hand(11, True) == 21                                 # A, 10
    assert sum_hand(12, True) == 12 and not usable_ace(12, True)    # A, A, 10
    assert sum_hand(15, False) == 15 and not usable_ace(15, False)


def test_rules_match_gymnasium_on_every_hand_of_up_to_four_cards():
    def hands(size):
        if size == 0:
            yield []
            return
        for hand in hands(size - 1):
            for card in range(1, 11):
                yield hand + [card]

    for size in (1, 2, 3, 4):
        for hand in hands(size):
            raw_sum, has_ace = sum(hand), 1 in hand
            assert sum_hand(raw_sum, has_ace) == gym_bj.sum_hand(hand), hand
            assert int(usable_ace(raw_sum, has_ace)) == gym_bj.usable_ace(hand), hand
            assert dealer_hits(raw_sum, has_ace) == (gym_bj.sum_hand(hand) < 17), hand
            if size == 2:
                assert is_natural(*hand) == gym_bj.is_natural(hand), hand


def test_naturals_by_hand():
    assert is_natural(1, 10) and is_natural(10, 1)
    assert not is_natural(5, 6) and not is_natural(1, 9) and not is_natural(10, 10) and not is_natural(1, 1)


def test_dealer_stands_on_soft_17_and_hits_soft_16():
    assert not dealer_hits(7, True)      # A, 6
    assert dealer_hits(6, True)          # A, 5
    assert dealer_hits(16, False)
    assert not dealer_hits(17, False)
    assert dealer_final_score_probabilities(7, True) == {17: 1}


def test_dealer_from_hard_16_by_hand():
    # One more card: A..5 give 17..21 (the ace counts 1), 6..9 and the four tens bust.
    third = Fraction(1, 13)
    assert dealer_final_score_probabilities(16, False) == {17: third, 18: third, 19: third, 20: third, 21: third,
                                                           0: Fraction(8, 13)}


def test_dealer_outcomes_equal_brute_force_enumeration():
    for shown in range(1, 11):
        expected = brute_force_dealer(shown)
        got = dealer_outcome_probabilities(shown)
        for k, p in enumerate(got):
            assert p == expected.get((DEALER_SCORES[k], k == DEALER_NATURAL), 0), (shown, k)
        assert sum(got) == 1
    # Hand-checkable pieces: a natural behind an ace is a ten (4/13), behind a ten an ace (1/13).
    assert dealer_outcome_probabilities(1)[DEALER_NATURAL] == Fraction(4, 13)
    assert dealer_outcome_probabilities(10)[DEALER_NATURAL] == Fraction(1, 13)
    assert dealer_outcome_probabilities(6)[DEALER_NATURAL] == 0


def test_probability_dealer_busts_showing_6():
    p_bust = dealer_outcome_probabilities(6)[0]
    assert p_bust == brute_force_dealer(6)[(0, False)]
    assert 0.42 < p_bust < 0.43


def test_hit_hand_matches_gymnasium_hands():
    for player_sum, _, usable in {(p, 1, u) for p, _, u in playable_states()}:
        for hand in representative_hands(player_sum, usable):
            assert gym_bj._hand_sum_and_usable_ace(hand) == (player_sum, usable), hand
            for card in range(1, 11):
                assert hit_hand(player_sum, usable, card) == gym_bj._hand_sum_and_usable_ace(hand + [card])


@pytest.mark.parametrize("natural,sab", FLAG_SETTINGS)
def test_stick_reward_matches_gymnasium_step(natural, sab):
    players = [[1, 10], [1, 4, 6], [10, 10], [10, 5], [10, 7], [9, 9]]
    for player in players:
        for dealer in DEALER_HAND_OF_OUTCOME + [[1, 6], [10, 6, 1]]:
            expected = gymnasium_stick_reward(player, dealer, natural, sab)
            got = stick_reward(gym_bj.sum_hand(player), gym_bj.is_natural(player), gym_bj.score(dealer),
                               gym_bj.is_natural(dealer), natural, sab)
            assert got == expected, (player, dealer)


def test_natural_rewards_by_hand():
    # player natural (21) against: dealer 20, a non-natural 21, a natural
    for natural, sab, vs_20, vs_21, vs_natural in [(False, False, 1.0, 0.0, 0.0), (True, False, 1.5, 0.0, 0.0),
                                                    (False, True, 1.0, 1.0, 0.0), (True, True, 1.0, 1.0, 0.0)]:
        assert stick_reward(21, True, 20, False, natural, sab) == vs_20
        assert stick_reward(21, True, 21, False, natural, sab) == vs_21
        assert stick_reward(21, True, 21, True, natural, sab) == vs_natural
        assert stick_reward(21, False, 20, False, natural, sab) == 1.0  # a soft 21 after hitting is no natural
        assert stick_reward(18, False, 21, True, natural, sab) == -1.0


# ------------------------------------------------------------------------------------------------------------
# The compiled simulator against its Python twin (same uniforms, same bits)
# ------------------------------------------------------------------------------------------------------------

def test_draw_card_uses_one_uniform_per_card():
    gen, twin = rng(11), rng(11)
    cards = [draw_card(gen) for _ in range(2000)]
    assert cards == [min(int(twin.random() * 13) + 1, 10) for _ in range(2000)]
    assert gen.random() == twin.random()  # both streams advanced equally


def test_deal_and_exploring_start_equal_python_twin():
    gen, twin = rng(12), rng(12)
    for _ in range(3000):
        k = min(int(twin.random() * 2197), 2196)
        dealer_card, first, second = (min(rank + 1, 10) for rank in (k // 169, (k // 13) % 13, k % 13))
        obs = BLACKJACK_STATE_SPACE.index((gym_bj.sum_hand([first, second]), dealer_card,
                                           gym_bj.usable_ace([first, second])))
        assert deal(gen) == obs + 1024 * gym_bj.is_natural([first, second])
    for _ in range(3000):
        k = min(int(twin.random() * 200), 199)
        expected = (12 + k // 20, 1 + (k // 2) % 10, k % 2)
        assert BLACKJACK_STATE_SPACE.observation(exploring_start(gen)) == expected


@pytest.mark.parametrize("natural,sab", FLAG_SETTINGS)
def test_compiled_episodes_equal_python_twin(natural, sab):
    env = make_blackjack(natural, sab)
    for policy in (blackjack_threshold_policy(20), stochastic_policy()):
        batch = simulate_block(env, policy, 3000, Stream(rng(21), rng(22)), 100)
        offsets, state, action, reward = batch.offsets, batch.state, batch.action, batch.reward
        terminated, truncated = batch.terminated, batch.truncated
        twin = blackjack_episodes_reference(3000, policy.probs, natural, sab, rng(21), rng(22))
        np.testing.assert_array_equal(state, twin[0])
        np.testing.assert_array_equal(action, twin[1])
        np.testing.assert_array_equal(reward, twin[2])
        np.testing.assert_array_equal(terminated, twin[3])
        assert not truncated.any() and offsets[-1] == len(state)


def test_natural_flag_is_hidden_from_the_observation():
    params = BlackjackParams(False, True)
    states = _starts(params, 20_000, False, rng(31))
    natural = states >= 1024
    assert natural.any()
    observed = _observe(params, states)
    assert (observed < N_OBSERVATIONS).all()
    assert (observed[natural] == states[natural] - 1024).all()
    assert all(BLACKJACK_STATE_SPACE.observation(int(s))[::2] == (21, 1) for s in observed[natural])


# ------------------------------------------------------------------------------------------------------------
# The compiled simulator against the real Gymnasium env
# ------------------------------------------------------------------------------------------------------------

N_GYMNASIUM = 30_000
N_COMPILED = 200_000


@cache
def gymnasium_sample(policy_name: str, natural: bool, sab: bool):
    policy = blackjack_threshold_policy(20) if policy_name == "stick20" else stochastic_policy()
    return gymnasium_episodes(policy, N_GYMNASIUM, natural, sab, seed=4242)


@pytest.mark.parametrize("policy_name,natural,sab", [
    ("stick20", False, True), ("stick20", False, False), ("stochastic", False, False),
    ("stochastic", True, False), ("stochastic", False, True),
])
def test_compiled_matches_gymnasium(policy_name, natural, sab):
    policy = blackjack_threshold_policy(20) if policy_name == "stick20" else stochastic_policy()
    gym_returns, gym_lengths = gymnasium_sample(policy_name, natural, sab)
    returns, lengths = compiled_episodes(policy, N_COMPILED, natural, sab, seed=777)
    assert set(np.unique(returns)) <= {-1.0, 0.0, 1.0, 1.5}
    assert (1.5 in returns) == (natural and not sab) == (1.5 in gym_returns)
    assert two_sample_p_value(gym_returns, returns) > LEVEL
    assert two_sample_p_value(np.minimum(gym_lengths, 4), np.minimum(lengths, 4)) > LEVEL


def test_chi_square_comparison_detects_a_different_policy():
    gym_returns, _ = gymnasium_sample("stick20", False, True)
    returns, _ = compiled_episodes(blackjack_threshold_policy(17), N_COMPILED, False, True, seed=778)
    assert two_sample_p_value(gym_returns, returns) < LEVEL


# ------------------------------------------------------------------------------------------------------------
# Exploring starts
# ------------------------------------------------------------------------------------------------------------

def test_exploring_starts_are_uniform_over_the_200_textbook_states():
    model = blackjack_model()
    states = _starts(BlackjackParams(False, True), 200_000, True, rng(41))
    assert (states < 1024).all()  # never a natural
    counts = Counter(states.tolist())
    expected = {model_state(p, d, u) for p in range(12, 22) for d in range(1, 11) for u in (0, 1)}
    assert set(counts) == expected == set(model.es_states.tolist())
    assert len(model.es_states) == 200
    assert chisquare([counts[s] for s in sorted(expected)]).pvalue > LEVEL


# ------------------------------------------------------------------------------------------------------------
# The exact model
# ------------------------------------------------------------------------------------------------------------

def test_model_layout():
    model = blackjack_model()
    assert model.n_states == N_MODEL_STATES == 714 and model.n_observations == 704 and model.n_actions == 2
    for d in range(1, 11):
        s = model_state(21, d, 1, natural=True)
        assert model_hand(s) == (21, d, 1, True)
        assert BLACKJACK_STATE_SPACE.observation(int(model.observation_index[s])) == (21, d, 1)
    assert (model.observation_index[:N_OBSERVATIONS] == np.arange(N_OBSERVATIONS)).all()


def test_model_is_built_when_first_read_and_once():
    import subprocess
    import sys

    code = ("import mcrl, mcrl.envs._blackjack as b\n"
            "env = mcrl.make('Blackjack-v1')\n"
            "assert callable(env.__dict__['_model'])  # not built yet\n"
            "assert b.deal.signatures == [] and b.draw_dealer_outcome.signatures == []  # no kernel loaded\n"
            "model = env.model\n"
            "assert env.model is model and env.__dict__['_model'] is model\n"
            "print(model.n_states)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["714"]
    env = make_blackjack(natural=True, sab=False)
    built, expected = env.model, blackjack_model(natural=True, sab=False)
    for name in ("offsets", "prob", "next_state", "reward", "terminated", "initial_probs", "es_states"):
        np.testing.assert_array_equal(getattr(built, name), getattr(expected, name))


def test_model_deal_distribution_equals_enumeration_of_gymnasium_hands():
    expected = np.zeros(N_MODEL_STATES)
    for dealer_card, p_d in CARD_P.items():
        for first, p_1 in CARD_P.items():
            for second, p_2 in CARD_P.items():
                hand = [first, second]
                s = model_state(gym_bj.sum_hand(hand), dealer_card, gym_bj.usable_ace(hand), gym_bj.is_natural(hand))
                expected[s] += float(p_d * p_1 * p_2)
    model = blackjack_model()
    np.testing.assert_allclose(model.initial_probs, expected, rtol=0, atol=1e-15)
    # by hand: a natural is an ace and a ten in either order; a 4 is 2 + 2; a 20 facing an ace includes 10 + 10
    assert model.initial_probs[N_OBSERVATIONS:].sum() == pytest.approx(2 * (1 / 13) * (4 / 13), abs=1e-15)
    assert model.initial_probs[model_state(4, 5, 0)] == pytest.approx(1 / 13 ** 3, abs=1e-17)


def test_model_hit_outcomes_equal_gymnasium_hands():
    model = blackjack_model()
    for p, d, u in playable_states():
        expected = defaultdict(float)
        hand = representative_hands(p, u)[0]
        for card, p_card in CARD_P.items():
            new_sum, new_usable = gym_bj._hand_sum_and_usable_ace(hand + [card])
            expected[(BLACKJACK_STATE_SPACE.index((new_sum, d, new_usable)), new_sum > 21)] += float(p_card)
        k = model.outcomes(model_state(p, d, u), HIT)
        got = defaultdict(float)
        for s2, done, r, prob in zip(model.next_state[k], model.terminated[k], model.reward[k], model.prob[k],
                                     strict=True):
            assert r == (-1.0 if done else 0.0)
            got[(int(s2), bool(done))] += prob
        assert got.keys() == expected.keys()
        for key in got:
            assert got[key] == pytest.approx(expected[key], abs=1e-15)


@pytest.mark.parametrize("natural,sab", FLAG_SETTINGS)
def test_model_stick_outcomes_equal_brute_force_and_gymnasium_rewards(natural, sab):
    model = blackjack_model(natural, sab)
    for p, d, u in playable_states():
        for player_natural in ((False, True) if (p, u) == (21, 1) else (False,)):
            player = [1, 10] if player_natural else representative_hands(p, u)[0]
            expected = defaultdict(Fraction)
            for k, dealer in enumerate(DEALER_HAND_OF_OUTCOME):
                outcome = (DEALER_SCORES[k], k == DEALER_NATURAL)
                expected[gymnasium_stick_reward(player, dealer, natural, sab)] += brute_force_dealer(d).get(
                    outcome, Fraction(0))
            s = model_state(p, d, u, player_natural)
            k = model.outcomes(s, STICK)
            assert model.terminated[k].all() and (model.next_state[k] == s).all()
            got = dict(zip(model.reward[k].tolist(), model.prob[k].tolist(), strict=True))
            assert got.keys() == {r for r, q in expected.items() if q > 0}
            for r in got:
                assert got[r] == pytest.approx(float(expected[r]), abs=1e-15)


@pytest.mark.parametrize("natural,sab", [(False, True), (False, False), (True, False)])
def test_model_value_of_stick20_equals_monte_carlo(natural, sab):
    model = blackjack_model(natural, sab)
    policy = blackjack_threshold_policy(20)
    exact = model.initial_probs @ policy_value(model, policy.probs)
    returns, _ = compiled_episodes(policy, 400_000, natural, sab, seed=999)
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - exact) < 4 * se


def test_model_value_of_stochastic_policy_with_naturals_equals_monte_carlo():
    model = blackjack_model(True, False)
    policy = stochastic_policy()
    exact = model.initial_probs @ policy_value(model, policy.probs)
    returns, _ = compiled_episodes(policy, 400_000, True, False, seed=1001)
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - exact) < 4 * se


def book_figure_5_2_action(player_sum: int, dealer_card: int, usable: int) -> int:
    """Sutton & Barto (2nd ed.) Figure 5.2, the optimal policy pi_*, read off the figure (dealer 1 = ace)."""
    if usable:
        return STICK if player_sum >= 19 or (player_sum == 18 and 2 <= dealer_card <= 8) else HIT
    if player_sum >= 17:
        return STICK
    if 13 <= player_sum <= 16:
        return STICK if 2 <= dealer_card <= 6 else HIT
    if player_sum == 12:
        return STICK if 4 <= dealer_card <= 6 else HIT
    return HIT


@pytest.mark.parametrize("natural,sab", [(False, True), (False, False)])
def test_optimal_policy_of_the_model_is_figure_5_2(natural, sab):
    model = blackjack_model(natural, sab)
    q = optimal_q(model)
    for s in model.es_states:
        p, d, u, _ = model_hand(int(s))
        assert abs(q[s, STICK] - q[s, HIT]) > 1e-6, (p, d, u)  # no near-tie decides the comparison
        assert int(np.argmax(q[s])) == book_figure_5_2_action(p, d, u), (p, d, u)
    for d in range(1, 11):
        assert np.argmax(q[model_state(21, d, 1, natural=True)]) == STICK


# ------------------------------------------------------------------------------------------------------------
# Environment, policies, determinism
# ------------------------------------------------------------------------------------------------------------

def test_make_blackjack_describes_gymnasium_blackjack():
    env = make_blackjack()
    reference = gymnasium.make("Blackjack-v1")
    assert env.options == {"natural": reference.unwrapped.natural, "sab": reference.unwrapped.sab}
    assert env.id == "Blackjack-v1" and env.n_actions == 2 and env.action_names == ("stick", "hit")
    gym_space = StateSpace.from_gymnasium(reference.observation_space)
    assert env.state_space.sizes == gym_space.sizes == (32, 11, 2) and env.state_space.n == 704
    assert env.state_space.index((13, 2, 1)) == 13 * 22 + 2 * 2 + 1
    made = make_blackjack(natural=True, sab=False).gymnasium_factory()
    assert (made.unwrapped.natural, made.unwrapped.sab) == (True, False)
    assert make_blackjack(True, False).kernel_params == BlackjackParams(True, False)
    assert env.has_compiled and env.model.n_states == N_MODEL_STATES


@pytest.mark.parametrize("kwargs", [{"natural": "yes"}, {"sab": 1}, {"natural": None}])
def test_make_blackjack_rejects_non_boolean_flags(kwargs):
    with pytest.raises(McrlInputError, match=next(iter(kwargs))) as info:
        make_blackjack(**kwargs)
    assert "\n" not in str(info.value)
    with pytest.raises(McrlInputError):
        blackjack_model(**kwargs)


def test_threshold_policy():
    policy = blackjack_threshold_policy(20)
    assert policy.name == "stick20" and policy.defined.all() and policy.is_deterministic
    assert policy.probs[BLACKJACK_STATE_SPACE.index((20, 10, 0)), STICK] == 1.0
    assert policy.probs[BLACKJACK_STATE_SPACE.index((21, 1, 1)), STICK] == 1.0
    assert policy.probs[BLACKJACK_STATE_SPACE.index((19, 1, 1)), HIT] == 1.0
    assert policy.probs[BLACKJACK_STATE_SPACE.index((4, 5, 0)), HIT] == 1.0
    assert blackjack_threshold_policy(17, name="s17").name == "s17"
    for bad in (19.5, "20", True):
        with pytest.raises(McrlInputError, match="threshold"):
            blackjack_threshold_policy(bad)


def test_same_seed_same_episodes_other_seed_other_episodes():
    env, policy = make_blackjack(), stochastic_policy()
    a, b, c = (simulate(env, policy, 5000, seed=seed) for seed in (5, 5, 6))
    for column in ("offsets", "state", "action", "reward", "behavior_logp"):
        np.testing.assert_array_equal(getattr(a, column), getattr(b, column))
    assert len(a.state) != len(c.state) or not np.array_equal(a.state, c.state)
