"""Blackjack as Gymnasium's ``Blackjack-v1`` plays it: compiled rules, the exact model, threshold policies.

Sutton & Barto, *Reinforcement Learning: An Introduction* (2nd ed.), Example 5.1, with Gymnasium's rules
(``gymnasium/envs/toy_text/blackjack.py``): an infinite deck, a dealer who draws while the hand totals less than
17 (a soft 17 counts as 17, so the dealer stands on it), and the ``natural`` / ``sab`` reward flags.

A hand is held as ``(raw_sum, has_ace)``: its total counting every ace as 1, and whether it holds an ace. The
rule functions are named after Gymnasium's (``draw_card``, ``usable_ace``, ``sum_hand``, ``score``,
``is_natural``, ``cmp``); the exact model and the compiled simulator are both built on them. Those without a
random draw are plain Python where Python calls them (the model, the tables below: no kernel to load at import)
and compiled into the kernels that call them (``register_jitable``); those with one are numba functions.

Compiled state (an int64)::

    state = p * 22 + d * 2 + u  +  NATURAL_FLAG * [the hand is the two dealt cards A and 10]

where ``p * 22 + d * 2 + u`` is the observation's flat index in ``Tuple(Discrete(32), Discrete(11),
Discrete(2))``. For speed the simulator draws exactly the distributions Gymnasium's card-by-card play gives,
with fewer uniforms: the deal takes one uniform (its first three base-13 digits are the three cards), a hit
one uniform (one card), a stick one uniform (the dealer's final hand, face-down card included, by inverse CDF
over its exact distribution). The rules take their uniforms through ``draw_uniform(gen)`` (cards, deal) and
``draw_uniform_from(gen, DEALER_STREAM)`` (the dealer): a ``numpy.random.Generator`` or a given vector of uniforms
(:class:`~mcrl.envs._kernel_api.UniformSource`, for variance reduction).
"""

from __future__ import annotations

from collections import defaultdict, namedtuple
from fractions import Fraction
from functools import cache, partial

import numba as nb
import numpy as np
from numba.extending import overload, register_jitable

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._kernel_api import (
    draw_uniform,
    draw_uniform_from,
    env_exploring_start,
    env_observe,
    env_reset,
    env_step,
    is_params_of,
)
from mcrl.envs._tabular import TabularMDP
from mcrl.policies._tabular import TabularPolicy, deterministic_policy

BlackjackParams = namedtuple("BlackjackParams", ["natural", "sab"])
"""The compiled Blackjack's parameters: the two reward flags, as booleans."""

STICK, HIT = 0, 1
N_PLAYER_SUMS, N_DEALER_CARDS = 32, 11
N_OBSERVATIONS = N_PLAYER_SUMS * N_DEALER_CARDS * 2
"""704 flat observation indices ``p * 22 + d * 2 + u``."""
NATURAL_FLAG = 1024
"""Added to the observation index in the compiled state when the hand is a natural (``> N_OBSERVATIONS``)."""
OBSERVATION_MASK = NATURAL_FLAG - 1
N_MODEL_STATES = N_OBSERVATIONS + 10
"""Model states: the 704 observation states, then one natural state per dealer card (``704 + d - 1``)."""
ES_PLAYER_SUMS = tuple(range(12, 22))
"""Exploring starts (Sutton & Barto Example 5.3): player sums 12..21 x dealer cards 1..10 x usable ace 0/1."""
N_EXPLORING_STARTS = 200

CARD_PROBABILITIES = {card: Fraction(4 if card == 10 else 1, 13) for card in range(1, 11)}
"""Infinite deck: ace (1) and 2..9 with probability 1/13 each, ten-valued cards (10, J, Q, K) 4/13."""

BLACKJACK_ID = "Blackjack-v1"
BLACKJACK_STATE_SPACE = StateSpace.tuple_of([N_PLAYER_SUMS, N_DEALER_CARDS, 2],
                                            ["player_sum", "dealer_card", "usable_ace"])


def is_blackjack(env) -> bool:
    """Whether ``env`` is Blackjack-v1 with mcrl's observation layout, so the textbook's tables and figures apply."""
    return env.id == BLACKJACK_ID and env.state_space == BLACKJACK_STATE_SPACE


# ---------------------------------------------------------------------------------------------------------------
# The rules (plain Python where Python calls them, compiled inside the kernels)
# ---------------------------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def draw_card(gen):
    """A card from the infinite deck with one uniform draw: ``min(floor(13 u) + 1, 10)``, so P(10) = 4/13."""
    return min(int(draw_uniform(gen) * 13.0) + 1, 10)


@register_jitable
def usable_ace(raw_sum, has_ace):
    """Whether the hand's ace can count as 11 without the total passing 21."""
    return has_ace and raw_sum + 10 <= 21


@register_jitable
def sum_hand(raw_sum, has_ace):
    """The hand's total: ``raw_sum + 10`` with a usable ace, else ``raw_sum``."""
    return raw_sum + 10 if usable_ace(raw_sum, has_ace) else raw_sum


@register_jitable
def score(total):
    """The total a hand scores at the end: 0 if bust (over 21)."""
    return 0 if total > 21 else total


@register_jitable
def is_natural(first_card, second_card):
    """Whether two cards are a natural: an ace and a ten-valued card."""
    return first_card + second_card == 11 and (first_card == 1 or second_card == 1)


@register_jitable
def cmp(a, b):
    """``+1.0`` if ``a > b``, ``-1.0`` if ``a < b``, else ``0.0``."""
    return float(int(a > b) - int(a < b))


@register_jitable
def observation_index(player_sum, dealer_card, usable):
    """The flat index ``player_sum * 22 + dealer_card * 2 + usable`` of an observation."""
    return player_sum * 22 + dealer_card * 2 + usable


@register_jitable
def hit_hand(player_sum, usable, card):
    """``(player_sum, usable)`` after drawing ``card``.

    A hand without a usable ace that holds an ace has a raw sum of at least 12, so its ace can never count 11
    again: ``(player_sum, usable)`` is all the future depends on (the Markov state of Example 5.1).
    """
    raw_sum = player_sum - 10 * usable + card
    has_ace = usable == 1 or card == 1
    return sum_hand(raw_sum, has_ace), int(usable_ace(raw_sum, has_ace))


@register_jitable
def dealer_hits(raw_sum, has_ace):
    """Whether the dealer draws another card: the total is below 17 (a soft 17 is 17, so the dealer stands)."""
    return sum_hand(raw_sum, has_ace) < 17


@register_jitable
def stick_reward(player_sum, player_natural, dealer_score, dealer_natural, natural, sab):
    """The reward when the player sticks, as Gymnasium's ``step(0)`` gives it.

    ``cmp(player_sum, dealer_score)``; with ``sab`` a player natural against a dealer without one wins +1
    (both natural: the draw of ``cmp``); otherwise with ``natural`` a winning natural pays +1.5.
    """
    r = cmp(player_sum, dealer_score)
    if sab:
        if player_natural and not dealer_natural:
            r = 1.0
    elif natural and player_natural and r == 1.0:
        r = 1.5
    return r


@register_jitable
def dealt_state(dealer_card, first, second):
    """The compiled state of the deal: the dealer shows ``dealer_card``, the player holds ``first, second``."""
    raw_sum = first + second
    has_ace = first == 1 or second == 1
    obs = observation_index(sum_hand(raw_sum, has_ace), dealer_card, int(usable_ace(raw_sum, has_ace)))
    return obs + NATURAL_FLAG * int(is_natural(first, second))


# ---------------------------------------------------------------------------------------------------------------
# The dealer's final hand, exactly
# ---------------------------------------------------------------------------------------------------------------

DEALER_SCORES = (0, 17, 18, 19, 20, 21, 21)
"""The dealer's final outcomes in sampling order: bust (score 0), 17..21 without a natural, then the natural."""
DEALER_NATURAL = 6
"""The index of the natural in ``DEALER_SCORES``."""
DEALER_STREAM = 1
"""The stream of a :class:`~mcrl.envs._kernel_api.UniformSource` the dealer's hand is drawn from (cards: stream 0)."""


@cache
def dealer_final_score_probabilities(raw_sum: int, has_ace: bool) -> dict[int, Fraction]:
    """Exact ``P(final score)`` from a dealer hand ``(raw_sum, has_ace)``; score 0 is bust.

    ``P(f | hand) = [f = score(hand)]`` if the dealer stands (total 17 or more, soft 17 included), else
    ``sum_c P(c) P(f | hand + c)`` over the next card ``c`` of the infinite deck. Exact rationals.
    """
    if not dealer_hits(raw_sum, has_ace):
        return {int(score(sum_hand(raw_sum, has_ace))): Fraction(1)}
    out: dict[int, Fraction] = defaultdict(Fraction)
    for card, p_card in CARD_PROBABILITIES.items():
        for final, p in dealer_final_score_probabilities(raw_sum + card, has_ace or card == 1).items():
            out[final] += p_card * p
    return dict(out)


@cache
def dealer_outcome_probabilities(dealer_card: int) -> tuple[Fraction, ...]:
    """Exact probabilities of the 7 outcomes of ``DEALER_SCORES`` given the dealer's face-up card.

    Sums over the face-down card ``h``: ``{dealer_card, h} = {1, 10}`` is the natural (it stands at 21), any
    other ``h`` continues with :func:`dealer_final_score_probabilities` of the two-card hand.
    """
    out = [Fraction(0)] * len(DEALER_SCORES)
    for hidden, p_hidden in CARD_PROBABILITIES.items():
        if is_natural(dealer_card, hidden):
            out[DEALER_NATURAL] += p_hidden
            continue
        for final, p in dealer_final_score_probabilities(dealer_card + hidden,
                                                         dealer_card == 1 or hidden == 1).items():
            out[DEALER_SCORES.index(final)] += p_hidden * p
    return tuple(out)


def dealer_outcome_cdf() -> np.ndarray:
    """float64 ``[11, 7]``: row ``d`` holds the cumulative outcome probabilities, each rounded from the exact sum.

    Rounding the exact partial sums (not summing rounded terms) makes a row end at exactly 1.0 and keeps an
    impossible outcome (a natural behind a 5) impossible. Row 0 (no such card) is all ones.
    """
    cdf = np.ones((N_DEALER_CARDS, len(DEALER_SCORES)))
    for dealer_card in range(1, 11):
        partial_sum = Fraction(0)
        for k, p in enumerate(dealer_outcome_probabilities(dealer_card)):
            partial_sum += p
            cdf[dealer_card, k] = float(partial_sum)
    return cdf


def deal_state_table() -> np.ndarray:
    """int16 ``[13**3]``: the compiled deal state for each rank triple ``k = 169 r_dealer + 13 r_first + r_second``.

    Ranks 0..12 are ace, 2..9, 10, J, Q, K (card value ``min(r + 1, 10)``); the 2197 triples are equally likely.
    """
    table = np.empty(13 ** 3, np.int16)
    for k in range(13 ** 3):
        dealer_card, first, second = (min(rank + 1, 10) for rank in (k // 169, (k // 13) % 13, k % 13))
        table[k] = dealt_state(dealer_card, first, second)
    return table


DEALER_CDF = dealer_outcome_cdf()
DEAL_STATES = deal_state_table()


# ---------------------------------------------------------------------------------------------------------------
# The compiled environment
# ---------------------------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def deal(gen):
    """The state after the deal, from one draw: ``floor(2197 u)`` is the uniform rank triple of the three cards.

    The dealer's face-up card and the player's two cards are independent, each ace / 2..9 / ten-valued with
    probability 1/13 / 1/13 / 4/13, as from three :func:`draw_card` calls (both exact up to the 2**-53
    resolution of a uniform); one uniform carries the three base-13 digits, so the deal costs one draw, not three.
    Gymnasium also deals the dealer's face-down card here; with an infinite deck it is independent of everything
    the player sees, so it is drawn with the rest of the dealer's hand when the player sticks.
    """
    return np.int64(DEAL_STATES[min(int(draw_uniform(gen) * 2197.0), 2196)])


@nb.njit(cache=True)
def draw_dealer_outcome(dealer_card, gen):
    """An index into ``DEALER_SCORES``, drawn from the exact distribution of the dealer's final hand (one draw).

    Inverse CDF without branches: the number of cumulative probabilities the uniform reaches. The uniform comes
    from ``DEALER_STREAM`` (the same ``gen.random()`` for a Generator; its own slice of a given vector, see
    :class:`~mcrl.envs._kernel_api.UniformSource`).
    """
    u = draw_uniform_from(gen, DEALER_STREAM)
    k = 0
    for j in range(DEALER_NATURAL):
        k += u >= DEALER_CDF[dealer_card, j]
    return k


@nb.njit(cache=True)
def exploring_start(gen):
    """A state uniform over the 200 exploring starts, never a natural (one draw)."""
    k = min(int(draw_uniform(gen) * N_EXPLORING_STARTS), N_EXPLORING_STARTS - 1)
    return observation_index(ES_PLAYER_SUMS[0] + k // 20, 1 + (k // 2) % 10, k % 2)


def blackjack_step(params, state, action, gen):
    """``(state', reward, terminated)`` after ``action`` (0 stick, anything else hit), as Gymnasium's ``step``.

    Stick: the dealer's final hand is drawn from its exact distribution (one draw), the episode ends and the
    state stays. Hit: one card (one draw); the episode ends with -1 on a bust.

    The ``env_step`` implementation for :class:`BlackjackParams`, compiled by numba inside each kernel. It is a
    plain function rather than an ``njit`` one wrapped by the overload: the extra call level cost ~15% of the
    episode rate in a bare simulation loop.
    """
    obs = state & OBSERVATION_MASK
    player_sum = obs // 22
    if action == STICK:
        k = draw_dealer_outcome((obs // 2) % 11, gen)
        r = stick_reward(player_sum, state > OBSERVATION_MASK, DEALER_SCORES[k], k == DEALER_NATURAL,
                         params.natural, params.sab)
        return state, r, True
    usable = obs & 1
    new_sum, new_usable = hit_hand(player_sum, usable, draw_card(gen))
    bust = new_sum > 21
    return obs + 22 * (new_sum - player_sum) + (new_usable - usable), -1.0 if bust else 0.0, bust


@overload(env_reset, inline="always")
def _blackjack_reset(params, gen):
    if is_params_of(params, BlackjackParams):
        def impl(params, gen):
            return deal(gen)
        return impl


@overload(env_exploring_start, inline="always")
def _blackjack_exploring_start(params, gen):
    if is_params_of(params, BlackjackParams):
        def impl(params, gen):
            return exploring_start(gen)
        return impl


@overload(env_step, inline="always")
def _blackjack_step(params, state, action, gen):
    if is_params_of(params, BlackjackParams):
        return blackjack_step


@overload(env_observe, inline="always")
def _blackjack_observe(params, state):
    if is_params_of(params, BlackjackParams):
        def impl(params, state):
            return state & OBSERVATION_MASK
        return impl


# ---------------------------------------------------------------------------------------------------------------
# The exact model
# ---------------------------------------------------------------------------------------------------------------

def model_state(player_sum: int, dealer_card: int, usable: int, natural: bool = False) -> int:
    """The model state of a hand: its observation index, or ``704 + dealer_card - 1`` for a natural."""
    if natural:
        return N_OBSERVATIONS + dealer_card - 1
    return int(observation_index(player_sum, dealer_card, usable))


def model_state_of(compiled_state: int) -> int:
    """The model state of a compiled state (the natural flag moves the hand to ``704 + d - 1``)."""
    obs = compiled_state & OBSERVATION_MASK
    return model_state(obs // 22, (obs // 2) % 11, obs % 2, compiled_state > OBSERVATION_MASK)


def model_observation(state: int) -> int:
    """The observation index of a model state."""
    return state if state < N_OBSERVATIONS else int(observation_index(21, state - N_OBSERVATIONS + 1, 1))


def model_hand(state: int) -> tuple[int, int, int, bool]:
    """``(player_sum, dealer_card, usable_ace, is_natural)`` of a model state."""
    if state >= N_OBSERVATIONS:
        return 21, state - N_OBSERVATIONS + 1, 1, True
    return state // 22, (state // 2) % 11, state % 2, False


def is_playable(player_sum: int, dealer_card: int, usable: int) -> bool:
    """Whether the player can be asked to act here: a dealt or hit-to hand that is not bust.

    Dealer card 1..10 and player sum 4..21 without a usable ace, 12..21 with one. Every other observation index
    (bust sums 22..31, dealer card 0, impossible sums) ends the episode at once with reward 0 in the model.
    """
    low = 12 if usable else 4
    return 1 <= dealer_card <= 10 and low <= player_sum <= 21


def stick_outcome_probabilities(player_sum: int, player_natural: bool, dealer_card: int, natural: bool,
                                sab: bool) -> dict[float, Fraction]:
    """Exact ``P(reward)`` when the player sticks on ``player_sum`` against ``dealer_card``."""
    out: dict[float, Fraction] = defaultdict(Fraction)
    for k, p in enumerate(dealer_outcome_probabilities(dealer_card)):
        out[float(stick_reward(player_sum, player_natural, DEALER_SCORES[k], k == DEALER_NATURAL, natural, sab))] += p
    return dict(out)


def hit_outcome_probabilities(player_sum: int, usable: int, dealer_card: int) -> dict[int, Fraction]:
    """Exact ``P(next observation index)`` when the player hits (a bust sum means the episode ends)."""
    out: dict[int, Fraction] = defaultdict(Fraction)
    for card, p_card in CARD_PROBABILITIES.items():
        new_sum, new_usable = hit_hand(player_sum, usable, card)
        out[int(observation_index(new_sum, dealer_card, new_usable))] += p_card
    return dict(out)


def deal_probabilities() -> dict[int, Fraction]:
    """Exact ``P(model state after the deal)``: the dealer's face-up card x the player's two cards."""
    out: dict[int, Fraction] = defaultdict(Fraction)
    for dealer_card, p_dealer in CARD_PROBABILITIES.items():
        for first, p_first in CARD_PROBABILITIES.items():
            for second, p_second in CARD_PROBABILITIES.items():
                out[model_state_of(int(dealt_state(dealer_card, first, second)))] += p_dealer * p_first * p_second
    return dict(out)


def exploring_start_states() -> np.ndarray:
    """The 200 exploring-start model states (non-natural), in the compiled ``exploring_start`` order."""
    return np.array([model_state(p, d, u) for p in ES_PLAYER_SUMS for d in range(1, 11) for u in (0, 1)],
                    dtype=np.int64)


def _state_outcomes(state: int, natural: bool, sab: bool) -> list[list[tuple[float, int, float, bool]]]:
    """``[stick outcomes, hit outcomes]`` of one model state, as ``(p, s', r, terminated)``."""
    player_sum, dealer_card, usable, player_natural = model_hand(state)
    if not is_playable(player_sum, dealer_card, usable):
        return [[(1.0, state, 0.0, True)], [(1.0, state, 0.0, True)]]
    stick = [(float(p), state, r, True)
             for r, p in sorted(stick_outcome_probabilities(player_sum, player_natural, dealer_card, natural,
                                                             sab).items())]
    hit = [(float(p), s2, -1.0 if s2 // 22 > 21 else 0.0, s2 // 22 > 21)
           for s2, p in sorted(hit_outcome_probabilities(player_sum, usable, dealer_card).items())]
    return [stick, hit]


def blackjack_model(natural: bool = False, sab: bool = True) -> TabularMDP:
    """The exact MDP of Blackjack-v1 (exact expectations over the infinite deck; no simulation).

    States: the 704 observation indices (a natural never is one of them), then the 10 natural hands
    ``704 + d - 1`` (player A+10 against dealer card ``d``), 714 in all; ``observation_index`` maps each to its
    observation. Stick ends the episode in the same state with the exact win / draw / loss (/ 1.5) probabilities
    of :func:`stick_outcome_probabilities`; hit moves to the next hand, or ends with -1 on a bust. Unplayable
    observation indices (see :func:`is_playable`) end at once with reward 0. ``initial_probs`` is the exact deal
    distribution and ``es_states`` the 200 exploring starts.
    """
    natural, sab = check_flags(natural, sab)
    outcomes = [_state_outcomes(s, natural, sab) for s in range(N_MODEL_STATES)]
    initial_probs = np.zeros(N_MODEL_STATES)
    for s, p in deal_probabilities().items():
        initial_probs[s] = float(p)
    observation = np.array([model_observation(s) for s in range(N_MODEL_STATES)], dtype=np.int64)
    return TabularMDP.from_outcomes(outcomes, initial_probs, exploring_start_states(), observation, N_OBSERVATIONS)


# ---------------------------------------------------------------------------------------------------------------
# Environment and policies
# ---------------------------------------------------------------------------------------------------------------

def check_flags(natural, sab) -> tuple[bool, bool]:
    """The two flags as Python bools; McrlInputError unless each is a boolean."""
    for name, value in (("natural", natural), ("sab", sab)):
        if not isinstance(value, bool | np.bool_):
            raise McrlInputError(f"Blackjack-v1 option {name} must be true or false, got {value!r}")
    return bool(natural), bool(sab)


def _gymnasium_blackjack(natural: bool, sab: bool):
    import gymnasium

    return gymnasium.make(BLACKJACK_ID, natural=natural, sab=sab)


def make_blackjack(natural: bool = False, sab: bool = True) -> Environment:
    """Blackjack-v1 (Sutton & Barto Example 5.1) with a compiled simulator and its exact model.

    The player's two cards and the dealer's face-up card are dealt from an infinite deck (ace = 1, 2..9, and
    10 / J / Q / K = 10). The player hits until sticking or going bust; then the dealer draws while the hand is
    below 17 (standing on a soft 17) and the totals are compared.

    ## Action Space
    ``Discrete(2)``: 0 stick, 1 hit.

    ## Observation Space
    ``Tuple(Discrete(32), Discrete(11), Discrete(2))``: (player's sum, dealer's face-up card 1..10 with 1 the ace,
    usable ace 0/1), flat index ``p * 22 + d * 2 + u`` (704 indices).

    ## Rewards
    +1 win, -1 loss (or bust), 0 draw; with ``natural=True`` (and ``sab=False``) a winning natural pays +1.5;
    with ``sab=True`` a natural beats any dealer hand but a dealer natural (a draw).

    ## Episode End
    The player sticks, or hits and goes over 21. A natural does not end the episode: the player still acts.

    ## Arguments
    natural: pay 1.5 for a winning natural (ignored when ``sab`` is True).
    sab: Sutton & Barto's natural rule. Defaults are ``gymnasium.make("Blackjack-v1")``'s: Gymnasium registers
        the id with ``sab=True, natural=False``.
    """
    natural, sab = check_flags(natural, sab)
    return Environment(
        id=BLACKJACK_ID,
        options={"natural": natural, "sab": sab},
        state_space=BLACKJACK_STATE_SPACE,
        n_actions=2,
        kernel_params=BlackjackParams(natural, sab),
        model=partial(blackjack_model, natural, sab),
        gymnasium_factory=partial(_gymnasium_blackjack, natural, sab),
        action_names=("stick", "hit"),
    )


STICK_THRESHOLDS = range(12, 22)
"""The thresholds of the built-in policies ``stick12`` .. ``stick21`` (the function takes any: 0 always sticks, 22
always hits)."""


def blackjack_threshold_policy(threshold: int, name: str | None = None) -> TabularPolicy:
    """Stick when the player's sum is at least ``threshold``, else hit (all 704 observations).

    ``blackjack_threshold_policy(20)`` is Example 5.1's policy ("stick20").

    Args:
        threshold: an integer (not a bool; McrlInputError otherwise): the smallest player's sum that sticks. 0 or
            less always sticks, more than 31 always hits; the built-in ``stickN`` policies take ``STICK_THRESHOLDS``
            (12..21).
        name: the policy's name; None for ``"stick{threshold}"``.
    """
    if isinstance(threshold, bool) or not isinstance(threshold, int | np.integer):
        raise McrlInputError(f"blackjack threshold must be an integer, got {threshold!r}")
    player_sum = BLACKJACK_STATE_SPACE.components(np.arange(N_OBSERVATIONS))[0]
    actions = np.where(player_sum >= threshold, STICK, HIT)
    return deterministic_policy(BLACKJACK_STATE_SPACE, actions, 2, f"stick{int(threshold)}" if name is None else name)
