"""Rollouts of a learned agent in any Gymnasium env with vector observations, through Gymnasium's vector API.

The agent is a function of observations (:class:`~mcrl.policies.ObservationFunction`: code or an ONNX model) that
takes float64 ``[n_envs, d]`` and returns every action's probability ``[n_envs, k]``, or the actions ``[n_envs]``
of a deterministic policy. :func:`rollout_agent` steps ``gymnasium.make_vec(env_id, num_envs)`` (the env's own
vectorised implementation where it has one, CartPole's say, else a ``SyncVectorEnv``) and calls the agent once per
step on the whole batch.

Episodes are counted in the order they start, and every episode that starts is finished and kept: collecting the
first ``n`` episodes to *finish* would over-sample short ones. Gymnasium's vector envs reset a sub-env on the step
after its episode ends (``AutoresetMode.NEXT_STEP``): that step's action is ignored and its reward, 0, is not part
of any episode, so it is not counted. A truncated episode (the env's TimeLimit) is kept and flagged: its return is
the return up to the cut, not the value.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import as_seed_sequence
from mcrl.policies._distributions import first_invalid_row, sampled_actions
from mcrl.policies._functions import ObservationFunction
from mcrl.policies._tabular import PROBABILITY_TOLERANCE, distribution_problem

DEFAULT_ENVS = 64
"""Sub-envs stepped together: a batch the agent is called on at every step."""


@dataclass(frozen=True, eq=False)
class AgentReturns:
    """The episodes of an agent's rollout.

    Attributes:
        returns: float64 ``[n_episodes]``, ``G_0 = sum_t gamma^t R_{t+1}`` of each episode.
        lengths: int64 ``[n_episodes]``, steps of each episode.
        truncated: bool ``[n_episodes]``, the episodes the env cut off (their return is not the value).
        n_actions: the env's number of actions; observation_dim: ``d``.
        n_envs: sub-envs stepped together; seconds: time spent stepping and calling the agent (and the critic);
            on an executor, the wall time of its blocks (not the sum of the workers' times).
        critic_t, g_t: with a critic, float64 ``[n_steps]``: its value ``C(S_t)`` (or ``Q(S_t, A_t)``) and the
            Monte Carlo return ``G_t`` at every step, episode after episode (``offsets``, int64
            ``[n_episodes + 1]``); else None.
        observation_t, reward_t: with ``keep_observations``, float64 ``[n_steps, d]`` and ``[n_steps]``: the
            observation ``S_t`` the action was chosen on and the reward ``R_{t+1}`` of every step, episode after
            episode (and ``g_t`` then holds the returns); else None.
    """

    returns: np.ndarray
    lengths: np.ndarray
    truncated: np.ndarray
    n_actions: int
    observation_dim: int
    n_envs: int
    seconds: float
    critic_t: np.ndarray | None = None
    g_t: np.ndarray | None = None
    observation_t: np.ndarray | None = None
    reward_t: np.ndarray | None = None

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.lengths)])

    @property
    def n_steps(self) -> int:
        return int(self.lengths.sum())


def make_vector_env(env_id: str, n_envs: int, options: dict | None = None):
    """``gymnasium.make_vec(env_id, num_envs=n_envs, **options)`` with a Box or Discrete observation space and a
    Discrete action space; McrlInputError otherwise."""
    import gymnasium

    try:
        env = gymnasium.make_vec(env_id, num_envs=n_envs, **(options or {}))
    except gymnasium.error.Error as error:
        raise McrlInputError(f"environment {env_id!r}: {error}") from None
    except TypeError as error:
        raise McrlInputError(f"environment {env_id!r}: bad option ({error})") from None
    observations, actions = env.single_observation_space, env.single_action_space
    if not isinstance(actions, gymnasium.spaces.Discrete):
        env.close()
        raise McrlInputError(f"environment {env_id!r}: action space {actions} is not Discrete")
    if not isinstance(observations, gymnasium.spaces.Box | gymnasium.spaces.Discrete):
        env.close()
        tuple_hint = ("; a Tuple of Discrete is a table env's observation: run it without --backend gymnasium, as "
                      "the table of every state's observation" if isinstance(observations, gymnasium.spaces.Tuple)
                      else "")
        raise McrlInputError(f"environment {env_id!r}: observation space {observations} is not a Box or Discrete "
                             f"(Gymnasium's vector path){tuple_hint}")
    return env


def observation_rows(obs) -> np.ndarray:
    """float64 ``[n_envs, d]``: a batch of Box observations flattened, or Discrete ones as one column."""
    obs = np.asarray(obs, dtype=np.float64)
    return obs.reshape(len(obs), -1)


def called_at_step(function: ObservationFunction, observation: np.ndarray, step: int) -> np.ndarray:
    """``function(observation)``; what it raises (an exception of the user's code, an output that is not an array
    of numbers) as McrlInputError naming the step too (the sub-envs' observations are passed together, so no one
    sub-env is at fault)."""
    try:
        return function(observation)
    except McrlInputError as error:
        raise McrlInputError(f"{error} (at step {step}, called on the observations of {len(observation)} "
                             "sub-envs together)") from None


def agent_actions(policy: ObservationFunction, observation: np.ndarray, n_actions: int, uniforms: np.ndarray,
                  step: int, sub_envs: np.ndarray | None = None) -> np.ndarray:
    """The actions ``[n]`` the agent takes on ``n`` observations: drawn from its probabilities ``[n, k]``, or its
    own actions ``[n]``; McrlInputError naming the policy and the step (and the sub-env, ``sub_envs[i]`` for row
    ``i`` when given, for a bad row or action) for an exception, output of another shape or invalid values."""
    output = called_at_step(policy, observation, step)
    n = len(observation)
    sub_envs = np.arange(n) if sub_envs is None else sub_envs
    if output.shape == (n,):
        actions = output.astype(np.int64)
        if not ((actions == output) & (actions >= 0) & (actions < n_actions)).all():
            bad = int(np.argmax(~((actions == output) & (actions >= 0) & (actions < n_actions))))
            raise McrlInputError(f"policy {policy.name} returned action {output[bad]:g} at step {step} (sub-env "
                                 f"{sub_envs[bad]}); actions are integers in [0, {n_actions - 1}]")
        return actions
    if output.shape != (n, n_actions):
        raise McrlInputError(f"policy {policy.name} returned an array of shape {output.shape} for {n} observations at "
                             f"step {step}; expected [{n}, {n_actions}] probabilities or [{n}] actions")
    bad = first_invalid_row(output, np.zeros(n, np.int64), PROBABILITY_TOLERANCE)  # action 0: every row holds it
    if bad >= 0:
        problem = distribution_problem(output[bad])
        raise McrlInputError(f"policy {policy.name} at step {step} (sub-env {sub_envs[bad]}): {problem}")
    return sampled_actions(output, uniforms)


def critic_values(critic: ObservationFunction, kind: str, observation: np.ndarray, actions: np.ndarray,
                  n_actions: int, step: int, sub_envs: np.ndarray | None = None) -> np.ndarray:
    """float64 ``[n]``: a state-value critic's ``C(S_t)`` (output ``[n]``) or an action-value critic's
    ``Q(S_t, A_t)`` (output ``[n, k]`` read at the actions taken); McrlInputError naming the step (and the
    sub-env, ``sub_envs[i]`` for row ``i`` when given, for a value) for an exception, another shape or a value that
    is not finite."""
    output = called_at_step(critic, observation, step)
    n = len(observation)
    sub_envs = np.arange(n) if sub_envs is None else sub_envs
    expected = (n,) if kind == "v" else (n, n_actions)
    if output.shape != expected:
        raise McrlInputError(f"critic {critic.name} returned an array of shape {output.shape} for {n} observations at "
                             f"step {step}; expected {list(expected)} "
                             f"({'state values' if kind == 'v' else 'action values'})")
    values = output if kind == "v" else output[np.arange(n), actions]
    if not np.isfinite(values).all():
        bad = int(np.argmax(~np.isfinite(values)))
        raise McrlInputError(f"critic {critic.name} returned {values[bad]} at step {step} (sub-env "
                             f"{sub_envs[bad]}): values must be finite")
    return values


def rollout_agent(env_id: str, policy: ObservationFunction, n_episodes: int, *,
                  seed: int | np.random.SeedSequence = 0, gamma: float = 1.0,
                  n_envs: int = DEFAULT_ENVS, options: dict | None = None, critic: ObservationFunction | None = None,
                  critic_kind: str = "v", keep_observations: bool = False) -> AgentReturns:
    """Roll out ``policy`` in ``env_id`` for ``n_episodes`` episodes (see the module docstring).

    ``seed`` spawns the streams (``SeedSequence(seed).spawn(2)``): the sub-envs' reset seeds and the actions'
    uniforms; the same seed and ``n_envs`` give the same episodes. With ``critic`` (kind ``"v"``: observations
    -> ``[n]``, or ``"q"``: -> ``[n, k]``), it is called on the same observations at every step and the result
    holds its values and the returns ``G_t`` of every step (memory: two floats per step and sub-env). With
    ``keep_observations`` it holds every step's observation, reward and return (``d + 2`` floats per step and
    sub-env), for learners over features of the observations (:mod:`mcrl.prediction._agents_approximate`).
    """
    check_positive_int(n_episodes, "episodes")
    check_positive_int(n_envs, "n_envs")
    n_envs = min(n_envs, n_episodes)
    root = seed if isinstance(seed, np.random.SeedSequence) else as_seed_sequence(seed)
    env_stream, action_stream = root.spawn(2)
    rng = np.random.default_rng(action_stream)
    env = make_vector_env(env_id, n_envs, options)
    n_actions = int(env.single_action_space.n)
    start = time.perf_counter()
    try:
        obs, _ = env.reset(seed=int(env_stream.generate_state(1)[0]))  # a vector env seeds its sub-envs from it
        returns, lengths, truncated = [], [], []
        running = np.ones(n_envs, bool)  # the sub-env is in an episode that counts
        resetting = np.zeros(n_envs, bool)  # its next step is Gymnasium's autoreset step
        started = n_envs
        total, discount, length = np.zeros(n_envs), np.ones(n_envs), np.zeros(n_envs, np.int64)
        step = 0
        rewards_by_step, values_by_step, spans = [], [], []  # with a critic: [n_envs] per step, (env, first, last)
        first_step = np.zeros(n_envs, np.int64)
        observations_by_step = []  # with keep_observations: [n_envs, d] per step
        keep_steps = critic is not None or keep_observations
        while running.any():
            observation = observation_rows(obs)
            # The policy and the critic see the steps of counted episodes only: not the last observation of an
            # episode, whose action Gymnasium's autoreset step ignores, nor a sub-env whose episodes are all run.
            playing = np.flatnonzero(running & ~resetting)
            uniforms = rng.random(n_envs)  # drawn for every sub-env, so a sub-env's actions never depend on others
            actions = np.zeros(n_envs, np.int64)
            values = np.full(n_envs, np.nan)
            if playing.size:
                actions[playing] = agent_actions(policy, observation[playing], n_actions, uniforms[playing], step,
                                                 playing)
                if critic is not None:
                    values[playing] = critic_values(critic, critic_kind, observation[playing], actions[playing],
                                                    n_actions, step, playing)
            if critic is not None:
                values_by_step.append(values)
            if keep_observations:
                observations_by_step.append(observation)
            obs, reward, terminated, cut, _ = env.step(actions)
            reward = np.asarray(reward, dtype=np.float64)
            if keep_steps:
                rewards_by_step.append(reward)
            counted = running & ~resetting
            total += np.where(counted, discount * reward, 0.0)
            discount = np.where(counted, discount * gamma, discount)
            length += counted
            ended = counted & (np.asarray(terminated) | np.asarray(cut))
            for i in np.flatnonzero(ended):
                returns.append(total[i])
                lengths.append(length[i])
                truncated.append(bool(cut[i]) and not bool(terminated[i]))
                spans.append((i, first_step[i], step))
            restarted = resetting & running  # the autoreset step just gave a new episode's first observation
            total[restarted], discount[restarted], length[restarted] = 0.0, 1.0, 0
            first_step[restarted] = step + 1
            step += 1
            resetting = ended
            more = np.flatnonzero(ended)
            keep = more[:max(n_episodes - started, 0)]
            running[np.setdiff1d(more, keep)] = False
            started += len(keep)
    finally:
        env.close()
    critic_t = g_t = observation_t = reward_t = None
    if keep_steps:
        from mcrl.episodes._returns import discounted_returns

        rewards = np.stack(rewards_by_step)
        step_rewards = np.concatenate([rewards[lo:hi + 1, e] for e, lo, hi in spans])
        g_t = discounted_returns(step_rewards, np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64), gamma)
        if critic is not None:
            values = np.stack(values_by_step)
            critic_t = np.concatenate([values[lo:hi + 1, e] for e, lo, hi in spans])
        if keep_observations:
            observations = np.stack(observations_by_step)
            observation_t = np.concatenate([observations[lo:hi + 1, e] for e, lo, hi in spans])
            reward_t = step_rewards
    return AgentReturns(np.array(returns), np.array(lengths, np.int64), np.array(truncated, bool), n_actions,
                        observation_rows(obs).shape[1], n_envs, time.perf_counter() - start, critic_t, g_t,
                        observation_t, reward_t)


# ------------------------------------------------------------------------------------- blocks and executors

AGENT_BLOCK = 1000
"""Episodes per block: the unit of work an executor runs, each from its own child of the run's seed, so a run's
episodes do not depend on where or in how many workers the blocks run."""


def block_sizes(n_episodes: int, block: int = AGENT_BLOCK) -> list[int]:
    """``n_episodes`` in blocks of ``block`` (the last one smaller)."""
    return [min(block, n_episodes - start) for start in range(0, n_episodes, block)]


@dataclass(frozen=True)
class RolloutTask:
    """One block of a rollout as plain data, for a worker process: the policy and critic by their specs (loaded in
    the worker: a function read from a user's file is never pickled)."""

    env_id: str
    policy: str
    size: int
    seed: np.random.SeedSequence
    gamma: float
    n_envs: int
    options: dict | None
    critic: str | None = None
    critic_kind: str = "v"
    keep_observations: bool = False


@functools.lru_cache(maxsize=16)
def loaded(spec: str, role: str) -> ObservationFunction:
    """A worker's functions, loaded once per process."""
    from mcrl.policies._functions import load_function

    return load_function(spec, role=role)


def run_rollout_task(task: RolloutTask) -> AgentReturns:
    """A block of episodes in a worker (the executors' function: importable, top level)."""
    critic = None if task.critic is None else loaded(task.critic, "critic")
    return rollout_agent(task.env_id, loaded(task.policy, "policy"), task.size, seed=task.seed, gamma=task.gamma,
                         n_envs=task.n_envs, options=task.options, critic=critic, critic_kind=task.critic_kind,
                         keep_observations=task.keep_observations)


def concatenated_returns(parts: list[AgentReturns]) -> AgentReturns:
    """The blocks of a rollout as one, in block order."""
    def column(name: str):
        values = [getattr(part, name) for part in parts]
        return None if values[0] is None else np.concatenate(values)

    first = parts[0]
    return AgentReturns(column("returns"), column("lengths"), column("truncated"), first.n_actions,
                        first.observation_dim, first.n_envs, sum(part.seconds for part in parts), column("critic_t"),
                        column("g_t"), column("observation_t"), column("reward_t"))


def rollout_blocks(env_id: str, policy: ObservationFunction, sizes: list[int], seeds: list, *, gamma: float,
                   n_envs: int, options: dict | None, critic: ObservationFunction | None = None,
                   critic_kind: str = "v", executor=None, keep_observations: bool = False,
                   progress: Callable[[int], None] | None = None) -> AgentReturns:
    """Blocks of episodes (``sizes[b]`` from ``seeds[b]``), in this process or on ``executor`` (a
    :class:`~mcrl._core.executors.LocalExecutor`'s processes or Ray's workers): the same episodes either way.
    ``progress`` (if given) is called with the episodes of each block as it ends (on an executor, of each round of
    ``executor.workers`` blocks)."""
    if executor is None:
        parts = []
        for size, block_seed in zip(sizes, seeds, strict=True):
            parts.append(rollout_agent(env_id, policy, size, seed=block_seed, gamma=gamma, n_envs=n_envs,
                                       options=options, critic=critic, critic_kind=critic_kind,
                                       keep_observations=keep_observations))
            if progress is not None:
                progress(size)
        return concatenated_returns(parts)
    from mcrl.policies._functions import is_function_spec

    for function in (policy, critic):
        if function is not None and not is_function_spec(function.name):
            raise McrlInputError(f"parallel rollouts load the {function.name!r} function in each worker: give it as "
                                 "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx, not as a Python object")
    tasks = [RolloutTask(env_id, absolute_spec(policy.name), size, block_seed, gamma, n_envs, options,
                         None if critic is None else absolute_spec(critic.name), critic_kind, keep_observations)
             for size, block_seed in zip(sizes, seeds, strict=True)]
    start = time.perf_counter()
    if progress is None:
        parts = executor.map(run_rollout_task, tasks, holds_gil=True)
    else:
        parts = []
        for group in executor_rounds(tasks, executor):
            parts.extend(executor.map(run_rollout_task, group, holds_gil=True))
            progress(sum(task.size for task in group))
    return replace(concatenated_returns(parts), seconds=time.perf_counter() - start)


def executor_rounds(tasks: list, executor) -> list[list]:
    """``tasks`` in rounds of ``executor.workers`` (at least 1), in order: one round runs at a time."""
    step = max(1, int(getattr(executor, "workers", 1) or 1))
    return [tasks[start:start + step] for start in range(0, len(tasks), step)]


def absolute_spec(spec: str) -> str:
    """A spec whose file is named by its absolute path (a worker may run in another folder)."""
    from pathlib import Path

    if spec.lower().endswith(".onnx"):
        return str(Path(spec).resolve())
    source, colon, function = spec.rpartition(":")
    return f"{Path(source).resolve()}:{function}" if source.lower().endswith(".py") else spec
