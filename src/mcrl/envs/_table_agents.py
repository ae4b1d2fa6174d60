"""A policy and a critic given as functions of the observations, rolled out on one of mcrl's table environments.

mcrl's built-in environments (``mcrl/RandomWalk1000-v0``, Blackjack, the racetrack, ...) are not Gymnasium ids, so
the vector-API rollouts of :mod:`mcrl.envs._agents` cannot make them. Their states are a finite table, though, and
the observation of a state is its components as numbers (``StateSpace.components``: the 1000-state walk's state
``s`` is ``[s]``, Blackjack's ``[player sum, dealer card, usable ace]``). So a function of the observations is called
once on the observations of *every* state: the policy becomes the table ``pi(a | s)`` and is simulated by the
compiled kernel (:func:`mcrl.envs._rollouts.simulate`, the same episodes as ``simulate(env, table, n, seed=seed)``),
and the critic becomes the table ``C(s)`` (or ``Q(s, a)``) read at every visited step. The result is the
:class:`~mcrl.envs._agents.AgentReturns` of a Gymnasium rollout, so the audit reads both alike.
"""

from __future__ import annotations

import time

import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl.envs._agents import AgentReturns
from mcrl.envs._base import Environment
from mcrl.envs._rollouts import simulate
from mcrl.episodes._returns import discounted_returns
from mcrl.policies._functions import ObservationFunction
from mcrl.policies._tabular import TabularPolicy, distribution_problem, distribution_rows

__all__ = ["critic_table", "policy_table", "refuse_visited", "rollout_table_agent", "state_observations"]


def state_observations(env: Environment) -> np.ndarray:
    """float64 ``[n_states, d]``: the observation of every table state (its components), row ``i`` state ``i``."""
    space = env.state_space
    return np.stack(space.components(np.arange(space.n)), axis=1).astype(np.float64)


def policy_table(policy: ObservationFunction, env: Environment) -> tuple[TabularPolicy, list[str | None]]:
    """The table ``pi(a | s)`` of a policy function called on the observations of every state (its probabilities
    ``[n_states, k]``, or its actions ``[n_states]`` as a deterministic table), and for each state what is wrong
    with its output (None where nothing is): such a state is refused only if an episode visits it
    (:func:`refuse_visited`; a function need not answer for states the env never reaches, Blackjack's sums below 4).
    McrlInputError for output of another shape."""
    observation = state_observations(env)
    output = policy(observation)
    n, k = env.state_space.n, env.n_actions
    problems: list[str | None] = [None] * n
    if output.shape == (n,):
        with np.errstate(invalid="ignore"):
            actions = output.astype(np.int64)
        bad = ~((actions == output) & (actions >= 0) & (actions < k))
        for i in np.flatnonzero(bad):
            problems[i] = f"it returned action {output[i]:g}; actions are integers in [0, {k - 1}]"
        probs = np.zeros((n, k))
        probs[np.arange(n), np.where(bad, 0, actions)] = 1.0
    elif output.shape == (n, k):
        bad = ~distribution_rows(output)
        for i in np.flatnonzero(bad):
            problems[i] = distribution_problem(output[i])
        probs = np.where(bad[:, None], 1.0 / k, output)
    else:
        raise McrlInputError(f"policy {policy.name} returned an array of shape {output.shape} for the {n} states of "
                             f"{env.id}; expected [{n}, {k}] probabilities or [{n}] actions")
    # a row that is not a distribution is played uniformly: an episode that reaches it is refused afterwards
    return TabularPolicy(probs, np.ones(n, bool), env.state_space, policy.name), problems


def refuse_visited(what: str, problems: list[str | None], visited: np.ndarray, env: Environment) -> None:
    """McrlInputError for the first state of ``visited`` (flat indices, in visiting order) with a problem."""
    has_problem = np.array([problem is not None for problem in problems])
    hit = has_problem[visited]
    if hit.any():
        state = int(visited[np.argmax(hit)])
        observation = state_observations(env)[state].tolist()
        raise McrlInputError(f"{what}, in state {observation} (which the episodes visit): {problems[state]}")


def rollout_table_agent(env: Environment, policy: ObservationFunction, n_episodes: int, *,
                        seed: int | np.random.SeedSequence = 0, gamma: float = 1.0,
                        critic: ObservationFunction | None = None, critic_kind: str = "v") -> AgentReturns:
    """``n_episodes`` of ``policy`` on the table environment ``env`` (module docstring), with the critic's values
    and the returns ``G_t`` of every step when ``critic`` is given."""
    check_positive_int(n_episodes, "episodes")
    start = time.perf_counter()
    table, problems = policy_table(policy, env)
    batch = simulate(env, table, n_episodes, seed=seed)
    refuse_visited(f"policy {policy.name}", problems, batch.state, env)
    g_t = discounted_returns(batch.reward, batch.offsets, gamma)
    critic_t = None
    if critic is not None:
        values = critic_table(critic, critic_kind, env)
        critic_t = values[batch.state] if critic_kind == "v" else values[batch.state, batch.action]
        finite = np.isfinite(critic_t)
        if not finite.all():
            state = int(batch.state[np.argmin(finite)])
            raise McrlInputError(f"critic {critic.name}, in state {state_observations(env)[state].tolist()} (which "
                                 f"the episodes visit), returned {values[state]}: values must be finite")
    lengths = np.diff(batch.offsets)
    return AgentReturns(g_t[batch.offsets[:-1]], lengths, batch.truncated[batch.offsets[1:] - 1].copy(),
                        env.n_actions, state_observations(env).shape[1], 1, time.perf_counter() - start,
                        critic_t, g_t if critic is not None else None)


def critic_table(critic: ObservationFunction, kind: str, env: Environment) -> np.ndarray:
    """float64 ``[n_states]`` (``kind="v"``) or ``[n_states, k]`` (``"q"``): the critic called on the observations
    of every state; McrlInputError naming the critic for another shape (its values are checked where the episodes
    read them: a state they never visit may hold anything)."""
    observation = state_observations(env)
    output = critic(observation)
    n = len(observation)
    expected = (n,) if kind == "v" else (n, env.n_actions)
    if output.shape != expected:
        raise McrlInputError(f"critic {critic.name} returned an array of shape {output.shape} for the {n} states "
                             f"of {env.id}; expected {list(expected)} "
                             f"({'state values' if kind == 'v' else 'action values'})")
    return output
