"""A two-phase bandit whose best arm changes at a given episode, and the hook that lets kernels see the phase.

A drifting environment's dynamics depend on the episode number, which the four functions of
:mod:`mcrl.envs._kernel_api` never see. :func:`env_at_episode` is the hook a kernel that counts episodes calls at
the start of episode ``k``: ``(phase, params_k) = env_at_episode(params, k)``, then plays the episode on
``params_k``. For every stationary environment it is ``(0, params)`` (an overload chosen at compile time, so it
costs nothing); for :class:`DriftingParams` it is phase 0 and the model before the switch for ``k < switch_at``,
phase 1 and the model after it from then on.

Kernels that do not count episodes (simulation, prediction, the additive control learners of
:mod:`mcrl.control._tabular`, whose parallel blocks cannot share an episode counter) would play a
:class:`DriftingParams`
as its phase 0, so their entry points refuse an environment with ``stationary=False``; the adaptive learner
(:mod:`mcrl.control._adaptive`) is the one that passes the episode number.
"""

from __future__ import annotations

import math
from collections import namedtuple
from collections.abc import Sequence

import numpy as np
from numba.extending import overload

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._kernel_api import env_exploring_start, env_observe, env_reset, env_step, is_params_of
from mcrl.envs._tabular import TabularMDP

DRIFTING_BANDIT_ID = "mcrl/DriftingBandit-v0"
DEFAULT_SWITCH_AT = 1000
DEFAULT_P_BEFORE = (0.8, 0.2)
DEFAULT_P_AFTER = (0.2, 0.8)

DriftingParams = namedtuple("DriftingParams", ["before", "after", "switch_at"])
"""Compiled view of a two-phase environment: two ``TabularParams`` and the first episode (int64) of phase 1."""


def env_at_episode(params, episode):  # pragma: no cover - numba overloads replace it
    raise NotImplementedError("env_at_episode is only callable from numba kernels")


@overload(env_at_episode, inline="always")
def _env_at_episode(params, episode):
    """``(phase, params of episode k)``: the phase's model for DriftingParams, ``(0, params)`` for any other env."""
    if is_params_of(params, DriftingParams):
        def drifting(params, episode):
            if episode < params.switch_at:
                return 0, params.before
            return 1, params.after
        return drifting
    return lambda params, episode: (0, params)


@overload(env_reset, inline="always")
def _drifting_reset(params, gen):
    if is_params_of(params, DriftingParams):
        return lambda params, gen: env_reset(params.before, gen)


@overload(env_exploring_start, inline="always")
def _drifting_exploring_start(params, gen):
    if is_params_of(params, DriftingParams):
        return lambda params, gen: env_exploring_start(params.before, gen)


@overload(env_step, inline="always")
def _drifting_step(params, state, action, gen):
    if is_params_of(params, DriftingParams):
        return lambda params, state, action, gen: env_step(params.before, state, action, gen)


@overload(env_observe, inline="always")
def _drifting_observe(params, state):
    if is_params_of(params, DriftingParams):
        return lambda params, state: env_observe(params.before, state)


def make_drifting_bandit(switch_at: int = DEFAULT_SWITCH_AT, p_before: Sequence[float] = DEFAULT_P_BEFORE,
                         p_after: Sequence[float] = DEFAULT_P_AFTER, reward_scale: float = 1.0) -> Environment:
    """A Bernoulli bandit (one-step episodes) whose arm probabilities change at episode ``switch_at``.

    Arm ``a`` pays ``reward_scale`` with probability ``p_before[a]`` in episodes ``0 .. switch_at - 1`` and with
    probability ``p_after[a]`` from episode ``switch_at`` on, else 0. With the defaults the best arm is 0
    (``0.8`` against ``0.2``) before the switch and 1 after it: a sample average that has seen ``switch_at``
    episodes of arm 0 needs about as many again before its estimate falls below the other arm's (see
    docs/nonstationary.md), while a constant step size or a window forgets the old phase. The exact optimal
    action of each phase comes from :func:`drifting_bandit_models` (two :class:`~mcrl.envs.TabularMDP`) or
    :func:`phase_models`.

    ## Action Space
    ``Discrete(n_arms)``, ``n_arms = len(p_before)``: the arm to pull.

    ## Observation Space
    ``Discrete(1)``: the single state ``0``.

    ## Starting State
    State ``0``.

    ## Rewards
    ``reward_scale`` with probability ``p[a]`` of the current phase, 0 otherwise.

    ## Episode End
    Every episode terminates after one step. The phase is the episode number's: only a learner that counts
    episodes (:func:`mcrl.run_adaptive_control`, and ``mcrl control`` on this env) sees the switch; simulation
    and prediction refuse the env (they would play phase 0 alone).

    ## Arguments
    ``switch_at``: the first episode of phase 1, an integer >= 0 (default 1000).
    ``p_before``, ``p_after``: the arms' success probabilities in each phase, equally long lists of at least 2
    numbers in [0, 1] (default ``[0.8, 0.2]`` and ``[0.2, 0.8]``).
    ``reward_scale``: the reward of a success, a finite number > 0 (default 1).

    Args:
        switch_at: an integer >= 0 (not a bool); McrlInputError otherwise.
        p_before: a sequence of at least 2 probabilities in ``[0, 1]``; McrlInputError otherwise.
        p_after: the same, as long as ``p_before``.
        reward_scale: a finite number > 0; McrlInputError otherwise.

    Returns:
        The :class:`~mcrl.envs.Environment` ``mcrl/DriftingBandit-v0`` (not stationary).
    """
    switch_at = checked_switch(switch_at)
    before, after = drifting_bandit_models(p_before, p_after, reward_scale)
    options = {"switch_at": switch_at, "p_before": [float(p) for p in p_before],
               "p_after": [float(p) for p in p_after], "reward_scale": float(reward_scale)}
    return Environment(
        id=DRIFTING_BANDIT_ID,
        options=options,
        state_space=StateSpace.discrete(1),
        n_actions=before.n_actions,
        max_steps=DEFAULT_MAX_STEPS,
        kernel_params=DriftingParams(before.kernel_params(), after.kernel_params(), np.int64(switch_at)),
        model=None,
        gymnasium_factory=None,
        action_names=tuple(f"arm {a}" for a in range(before.n_actions)),
        stationary=False,
    )


def checked_switch(switch_at) -> int:
    if isinstance(switch_at, bool) or not isinstance(switch_at, int | np.integer) or switch_at < 0:
        raise McrlInputError(f"drifting bandit option switch_at must be an integer >= 0, got {switch_at!r}")
    return int(switch_at)


def checked_arms(p, name: str) -> list[float]:
    if isinstance(p, str | bytes) or not isinstance(p, Sequence) or len(p) < 2:
        raise McrlInputError(f"drifting bandit option {name} must be a list of at least 2 probabilities, got {p!r}")
    values = []
    for x in p:
        if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating) or not 0.0 <= x <= 1.0:
            raise McrlInputError(f"drifting bandit option {name} must hold probabilities in [0, 1], got {x!r}")
        values.append(float(x))
    return values


def drifting_bandit_models(p_before: Sequence[float] = DEFAULT_P_BEFORE, p_after: Sequence[float] = DEFAULT_P_AFTER,
                           reward_scale: float = 1.0) -> tuple[TabularMDP, TabularMDP]:
    """The bandit of each phase: arm ``a`` ends the episode with reward ``reward_scale`` w.p. ``p[a]``, else 0."""
    before, after = checked_arms(p_before, "p_before"), checked_arms(p_after, "p_after")
    if len(before) != len(after):
        raise McrlInputError(f"drifting bandit options p_before and p_after must be equally long, got "
                             f"{len(before)} and {len(after)} arms")
    if isinstance(reward_scale, bool) or not isinstance(reward_scale, int | float | np.integer | np.floating) \
            or not math.isfinite(reward_scale) or reward_scale <= 0:
        raise McrlInputError(f"drifting bandit option reward_scale must be a finite number > 0, got {reward_scale!r}")
    return bandit_model(before, float(reward_scale)), bandit_model(after, float(reward_scale))


def bandit_model(p: Sequence[float], reward: float) -> TabularMDP:
    """One state; arm ``a``: ``(p[a], 0, reward, end)``, ``(1 - p[a], 0, 0, end)``."""
    arms = [[(pa, 0, reward, True), (1.0 - pa, 0, 0.0, True)] for pa in p]
    return TabularMDP.from_outcomes([arms], np.array([1.0]), es_states=np.array([0]))


def phase_models(env: Environment) -> tuple[list[TabularMDP], list[int]] | None:
    """``(models, first episodes)`` of the phases of a drifting env (``[before, after], [0, switch_at]``); None for
    an environment that is not drifting."""
    params = env.kernel_params
    if not isinstance(params, DriftingParams):
        return None
    return ([model_of_params(params.before, env.state_space.n), model_of_params(params.after, env.state_space.n)],
            [0, int(params.switch_at)])


def model_of_params(params, n_observations: int) -> TabularMDP:
    """The :class:`~mcrl.envs.TabularMDP` a ``TabularParams`` was made from (probabilities from the cumulative ones;
    the last outcome of a pair absorbs the rounding, as in the simulator)."""
    n_pairs = len(params.offsets) - 1
    prob = np.diff(params.cumprob, prepend=0.0)
    prob[params.offsets[:-1]] = params.cumprob[params.offsets[:-1]]
    n_states = n_pairs // int(params.n_actions)
    initial = np.zeros(n_states)
    initial[params.initial_states] = np.diff(params.initial_cumprob, prepend=0.0)
    return TabularMDP(n_states, int(params.n_actions), params.offsets, prob, params.next_state, params.reward,
                      params.terminated, initial, params.es_states, params.observation_index, n_observations)
