"""The 1000-state random walk of Sutton & Barto, Example 9.1 (the test bed of chapter 9's function approximation).

States ``0 .. n_states - 1`` here are the book's states ``1 .. n_states``: index ``k`` is the book's state ``k + 1``.
Every step jumps uniformly to one of the ``jump`` states on the left or the ``jump`` states on the right (``2 jump``
equally likely moves, never staying put). A jump past an end terminates: the probability of every missing
neighbour on that side goes to the terminal exit, so index 0 (the book's state 1) ends on the left with probability
1/2 and index ``jump - 1`` (the book's state 100) with probability 1/200 (for ``jump = 100``). The left exit pays
``-1``, the right exit ``+1``, every other step 0; ``gamma = 1``.

The compiled simulator draws one uniform per step, ``j = floor(2 jump u)``, and moves by ``j - jump`` when
``j < jump`` and by ``j - jump + 1`` otherwise (a constant-time step; the generic tabular simulator would scan up
to 200 outcomes). The exact model (:func:`jump_walk_model`) is a :class:`~mcrl.envs.TabularMDP` with the same
probabilities, so :mod:`mcrl.exact` gives the true values (the book's Figure 9.1: from about -0.92 at the left
to +0.92 at the right, nearly 0 in the middle, with small steps at the edges of each jump range) and the expected
visits (the on-policy distribution ``mu`` of eq. 9.2 once normalised).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba.extending import overload

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._kernel_api import draw_uniform, env_exploring_start, env_observe, env_reset, env_step, is_params_of
from mcrl.envs._tabular import TabularMDP

RANDOM_WALK_1000_ID = "mcrl/RandomWalk1000-v0"
DEFAULT_N_STATES = 1000
DEFAULT_JUMP = 100

JumpWalkParams = namedtuple("JumpWalkParams", ["n_states", "jump", "start"])
"""Compiled view of the walk: the number of states, the jump range and the start index (all int64)."""


def make_random_walk_1000(n_states: int = DEFAULT_N_STATES, jump: int = DEFAULT_JUMP) -> Environment:
    """The random walk of Sutton & Barto Example 9.1: 1000 states, jumps of up to 100 to either side.

    ## Action Space
    ``Discrete(1)``: the single action ``0`` ("step"); the walk is a Markov reward process.

    ## Observation Space
    ``Discrete(n_states)``: the position; index ``k`` is the book's state ``k + 1`` (index 0 is the book's state
    1 at the left end, index 999 its state 1000 at the right end).

    ## Starting State
    Index ``n_states // 2 - 1``: the book's state 500 for 1000 states.

    ## Rewards
    -1 for a jump past the left end, +1 for a jump past the right end, 0 for every other step.

    ## Episode End
    The episode terminates on a jump past either end (83 steps on average from state 500). No time
    limit beyond mcrl's ``DEFAULT_MAX_STEPS``.

    ## Arguments
    ``n_states``: an integer >= 2 (default 1000); ``jump``: the jump range, an integer in ``[1, n_states]``
    (default 100). The built-in ``mcrl/RandomWalk1000-v0`` fixes both to the book's values; other sizes are
    for tests and experiments through :func:`make_random_walk_1000`.
    """
    n, jump = walk_sizes(n_states, jump)
    model = jump_walk_model(n, jump)
    return Environment(
        id=RANDOM_WALK_1000_ID,
        options={} if (n, jump) == (DEFAULT_N_STATES, DEFAULT_JUMP) else {"n_states": n, "jump": jump},
        state_space=StateSpace.discrete(n),
        n_actions=1,
        max_steps=DEFAULT_MAX_STEPS,
        kernel_params=JumpWalkParams(np.int64(n), np.int64(jump), np.int64(start_index(n))),
        model=model,
        gymnasium_factory=None,
        action_names=("step",),
    )


def walk_sizes(n_states, jump) -> tuple[int, int]:
    """``(n_states, jump)`` as ints, or McrlInputError naming the bad one."""
    for name, value, low in (("n_states", n_states, 2), ("jump", jump, 1)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise McrlInputError(f"random walk option {name} must be an integer >= {low}, got {value!r}")
    if jump > n_states:
        raise McrlInputError(f"random walk option jump must be at most n_states ({n_states}), got {jump!r}")
    return int(n_states), int(jump)


def start_index(n_states: int) -> int:
    """The start: the book's state ``n_states / 2`` (500 of 1000), index ``n_states // 2 - 1``."""
    return max(n_states // 2 - 1, 0)


def jump_walk_model(n_states: int, jump: int) -> TabularMDP:
    """The exact model: from index ``k``, each of ``k - jump .. k - 1`` and ``k + 1 .. k + jump`` with probability
    ``1 / (2 jump)``; the mass of the moves past an end is one terminating outcome (reward -1 on the left, +1 on
    the right) whose ``next_state`` is ``k`` (never observed).

    Outcomes of state ``k`` are listed left exit, left neighbours, right neighbours, right exit (those with positive
    probability).
    """
    p = 1.0 / (2 * jump)
    counts = np.zeros(n_states, np.int64)
    prob, next_state, reward, terminated = [], [], [], []
    for k in range(n_states):
        left = np.arange(max(k - jump, 0), k)
        right = np.arange(k + 1, min(k + jump, n_states - 1) + 1)
        missing_left, missing_right = jump - len(left), jump - len(right)
        rows_p = [p * missing_left] if missing_left else []
        rows_s = [k] if missing_left else []
        rows_r = [-1.0] if missing_left else []
        rows_t = [True] if missing_left else []
        rows_p += [p] * (len(left) + len(right))
        rows_s += left.tolist() + right.tolist()
        rows_r += [0.0] * (len(left) + len(right))
        rows_t += [False] * (len(left) + len(right))
        if missing_right:
            rows_p.append(p * missing_right)
            rows_s.append(k)
            rows_r.append(1.0)
            rows_t.append(True)
        counts[k] = len(rows_p)
        prob += rows_p
        next_state += rows_s
        reward += rows_r
        terminated += rows_t
    offsets = np.concatenate([[0], np.cumsum(counts)])
    initial = np.zeros(n_states)
    initial[start_index(n_states)] = 1.0
    return TabularMDP(n_states, 1, offsets, np.array(prob), np.array(next_state), np.array(reward),
                      np.array(terminated), initial, np.arange(n_states), np.arange(n_states), n_states)


@overload(env_reset, inline="always")
def _walk_reset(params, gen):
    if is_params_of(params, JumpWalkParams):
        return lambda params, gen: params.start


@overload(env_exploring_start, inline="always")
def _walk_exploring_start(params, gen):
    if is_params_of(params, JumpWalkParams):
        def impl(params, gen):
            return min(np.int64(draw_uniform(gen) * params.n_states), params.n_states - 1)
        return impl


@overload(env_step, inline="always")
def _walk_step(params, state, action, gen):
    if is_params_of(params, JumpWalkParams):
        def impl(params, state, action, gen):
            moves = 2 * params.jump
            j = min(np.int64(draw_uniform(gen) * moves), moves - 1)
            s = state + j - params.jump + (j >= params.jump)
            if s < 0:
                return state, -1.0, True
            if s >= params.n_states:
                return state, 1.0, True
            return s, 0.0, False
        return impl


@overload(env_observe, inline="always")
def _walk_observe(params, state):
    if is_params_of(params, JumpWalkParams):
        return lambda params, state: state
