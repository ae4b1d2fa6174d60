"""The random walk of Sutton & Barto, Example 6.2 (5 states) and Example 7.1 (19 states)."""

from __future__ import annotations

import math

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._tabular import TabularMDP

RANDOM_WALK_ID = "mcrl/RandomWalk-v0"


def make_random_walk(n_states: int = 5, left_reward: float | None = None) -> Environment:
    """A row of ``n_states`` non-terminal states between two terminal exits.

    Every step moves one state left or right with probability 1/2 each. The episode starts in the centre state
    and ends by walking off either end. With ``n_states=5`` this is Example 6.2 (states A-E, left exit reward 0,
    right exit +1, true values ``v(k) = (k + 1) / 6``: 1/6 .. 5/6); with ``n_states=19`` it is Example 7.1 (left
    exit -1, right exit +1, true values -0.9 .. 0.9). In general, with left exit reward ``L`` and ``gamma = 1``,
    state ``k`` is left through the right end with probability ``(k + 1) / (n + 1)``, so

        v(k) = L + (1 - L) (k + 1) / (n_states + 1).

    ## Action Space
    ``Discrete(1)``: the single action ``0`` ("step"); the walk is a Markov reward process.

    ## Observation Space
    ``Discrete(n_states)``: the position, ``0`` the leftmost non-terminal state (A), ``n_states - 1`` the
    rightmost (E for 5 states). The terminal exits are not observations.

    ## Starting State
    The centre state ``(n_states - 1) // 2`` (C for 5 states).

    ## Rewards
    +1 for leaving through the right end, ``left_reward`` for leaving through the left end, 0 for every other step.

    ## Episode End
    The episode terminates when the walk leaves either end. There is no time limit beyond mcrl's
    ``DEFAULT_MAX_STEPS`` (an episode of the 19-state walk lasts 100 steps on average).

    ## Arguments
    ``n_states``: an odd integer >= 3 (default 5).
    ``left_reward``: the reward of the left exit; default 0 for ``n_states=5`` (Example 6.2) and -1 for every other
    size (Example 7.1's convention).
    """
    n = random_walk_size(n_states)
    r_left = default_left_reward(n) if left_reward is None else finite_reward(left_reward)
    model = random_walk_model(n, r_left)
    options = {"n_states": n} if left_reward is None else {"n_states": n, "left_reward": r_left}
    return Environment(
        id=RANDOM_WALK_ID,
        options=options,
        state_space=StateSpace.discrete(n),
        n_actions=1,
        max_steps=DEFAULT_MAX_STEPS,
        kernel_params=model.kernel_params(),
        model=model,
        gymnasium_factory=None,
        action_names=("step",),
    )


def random_walk_size(n_states) -> int:
    """``n_states`` as an int, or McrlInputError unless it is an odd integer >= 3 (the walk needs a centre)."""
    if isinstance(n_states, bool) or not isinstance(n_states, int | np.integer) or n_states < 3 or n_states % 2 == 0:
        raise McrlInputError(f"random walk option n_states must be an odd integer >= 3, got {n_states!r}")
    return int(n_states)


def default_left_reward(n_states: int) -> float:
    """0 for the 5-state walk of Example 6.2, -1 for every other size (Example 7.1)."""
    return 0.0 if n_states == 5 else -1.0


def finite_reward(value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not math.isfinite(value):
        raise McrlInputError(f"random walk option left_reward must be a finite number, got {value!r}")
    return float(value)


def random_walk_model(n_states: int, left_reward: float) -> TabularMDP:
    """The walk's outcome table: from state ``k``, ``k - 1`` or ``k + 1`` with probability 1/2 each.

    Leaving through an end is a terminating outcome whose ``next_state`` is the state left from (never observed).
    """
    outcomes = []
    for k in range(n_states):
        left = (0.5, k, left_reward, True) if k == 0 else (0.5, k - 1, 0.0, False)
        right = (0.5, k, 1.0, True) if k == n_states - 1 else (0.5, k + 1, 0.0, False)
        outcomes.append([[left, right]])
    initial = np.zeros(n_states)
    initial[(n_states - 1) // 2] = 1.0
    return TabularMDP.from_outcomes(outcomes, initial, es_states=np.arange(n_states))
