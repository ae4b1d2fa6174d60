"""Generating episodes: the compiled simulator for built-in environments and the generic Gymnasium path.

Both give the same :class:`~mcrl.EpisodeBatch`. Episodes are generated in blocks, each block with its own
(environment, policy) generator pair from :func:`mcrl._rng.spawn_streams`; blocks run on a thread pool, so the
batch depends on the seed and the number of streams, never on the number of threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

from mcrl._episodes import EpisodeBatch, concatenate
from mcrl._errors import McrlInputError
from mcrl._policies import TabularPolicy
from mcrl._rng import SeedLike, Stream, spawn_streams
from mcrl.envs._base import Environment
from mcrl.envs._kernel_api import env_observe, env_reset, env_step

DEFAULT_STREAMS = 8
"""Blocks of episodes per run; results depend on this and the seed, not on the thread count."""


def default_threads() -> int:
    """Worker threads for compiled blocks: ``MCRL_THREADS`` or the machine's cores."""
    value = os.environ.get("MCRL_THREADS")
    if value is not None:
        if not value.isdigit() or int(value) < 1:
            raise McrlInputError(f"MCRL_THREADS must be a positive integer, got {value!r}")
        return int(value)
    return os.cpu_count() or 1


def split_evenly(total: int, parts: int) -> list[int]:
    """``parts`` non-negative integers summing to ``total``, the first ones larger by at most 1."""
    base, extra = divmod(total, parts)
    return [base + (i < extra) for i in range(parts)]


def run_blocks(function, blocks: list, threads: int | None = None) -> list:
    """``[function(b) for b in blocks]`` on a thread pool (the kernels release the GIL), results in block order."""
    threads = min(default_threads() if threads is None else threads, len(blocks))
    if threads <= 1:
        return [function(b) for b in blocks]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(function, blocks))


@nb.njit(cache=True, inline="always")
def sample_action(cum_policy, deterministic_action, obs, gen):
    """``A ~ pi(. | obs)`` by inverse CDF over the row's cumulative probabilities; no draw if the row is one-hot."""
    a = deterministic_action[obs]
    if a >= 0:
        return a
    u = gen.random()
    n_actions = cum_policy.shape[1]
    a = 0
    while a < n_actions - 1 and u >= cum_policy[obs, a]:
        a += 1
    return a


@nb.njit(cache=True, nogil=True)
def simulate_kernel(params, cum_policy, deterministic_action, n_episodes, max_steps, env_gen, policy_gen):
    """Run ``n_episodes`` episodes of a policy on a compiled environment.

    Returns ``(offsets, state, action, reward, terminated, truncated, logp)`` as in :class:`~mcrl.EpisodeBatch`;
    ``logp`` is ``log pi(A_t | S_t)`` of the acting policy. An episode still running after ``max_steps`` steps is
    cut there and flagged truncated.
    """
    capacity = max(16, 4 * n_episodes)
    state = np.empty(capacity, np.int64)
    action = np.empty(capacity, np.int64)
    reward = np.empty(capacity, np.float64)
    terminated = np.zeros(capacity, np.bool_)
    truncated = np.zeros(capacity, np.bool_)
    offsets = np.empty(n_episodes + 1, np.int64)
    offsets[0] = 0
    n = 0
    for i in range(n_episodes):
        s = env_reset(params, env_gen)
        for t in range(max_steps):
            if n == capacity:
                capacity *= 2
                state = _grown(state, capacity)
                action = _grown(action, capacity)
                reward = _grown(reward, capacity)
                terminated = _grown(terminated, capacity)
                truncated = _grown(truncated, capacity)
            obs = env_observe(params, s)
            a = sample_action(cum_policy, deterministic_action, obs, policy_gen)
            s2, r, done = env_step(params, s, a, env_gen)
            state[n] = obs
            action[n] = a
            reward[n] = r
            terminated[n] = done
            truncated[n] = (not done) and t == max_steps - 1
            n += 1
            if done:
                break
            s = s2
        offsets[i + 1] = n
    logp = np.empty(n, np.float64)
    for k in range(n):
        p = cum_policy[state[k], action[k]] - (cum_policy[state[k], action[k] - 1] if action[k] > 0 else 0.0)
        logp[k] = np.log(p)
    return offsets, state[:n].copy(), action[:n].copy(), reward[:n].copy(), terminated[:n].copy(), \
        truncated[:n].copy(), logp


@nb.njit(cache=True)
def _grown(array, capacity):
    out = np.zeros(capacity, array.dtype)
    out[: len(array)] = array
    return out


def policy_tables(policy: TabularPolicy) -> tuple[np.ndarray, np.ndarray]:
    """The policy as the kernels read it: cumulative probabilities and the one-hot action (-1 if stochastic)."""
    one_hot = policy.probs.max(axis=1) == 1.0
    deterministic_action = np.where(one_hot, policy.greedy_actions(), -1).astype(np.int64)
    return policy.cumulative(), deterministic_action


def check_episode_count(n_episodes: int, name: str = "episodes") -> int:
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer) or n_episodes <= 0:
        raise McrlInputError(f"{name} must be a positive integer, got {n_episodes!r}")
    return int(n_episodes)


def check_max_steps(max_steps: int | None, env: Environment) -> int:
    """The step limit to use: ``max_steps`` if given, else the env's.

    A Gymnasium environment's own TimeLimit still cuts its episodes when ``max_steps`` is larger, so the limit is
    capped at it on every backend and the compiled and Gymnasium backends give the same episodes.
    """
    if max_steps is None:
        return env.max_steps
    if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer) or max_steps <= 0:
        raise McrlInputError(f"max_steps must be a positive integer, got {max_steps!r}")
    if env.gymnasium_factory is not None:
        return min(int(max_steps), env.max_steps)
    return int(max_steps)


def check_policy_fits(policy: TabularPolicy, env: Environment) -> None:
    if policy.state_space != env.state_space or policy.n_actions != env.n_actions:
        raise McrlInputError(
            f"policy {policy.name} is over {policy.state_space.n} states x {policy.n_actions} actions, "
            f"but {env.id} has {env.state_space.n} x {env.n_actions}"
        )


def simulate(
    env: Environment,
    policy: TabularPolicy,
    n_episodes: int,
    *,
    seed: SeedLike = 0,
    max_steps: int | None = None,
    backend: str = "auto",
    n_streams: int = DEFAULT_STREAMS,
    threads: int | None = None,
) -> EpisodeBatch:
    """Generate ``n_episodes`` episodes of ``policy`` on ``env``.

    Args:
        env: from :func:`mcrl.make`.
        policy: the behaviour policy; its probabilities are recorded as ``behavior_logp``.
        n_episodes: how many episodes.
        seed: the run's seed (see :mod:`mcrl._rng`).
        max_steps: the step limit (default: the env's); cut episodes are flagged truncated.
        backend: ``"compiled"``, ``"gymnasium"`` or ``"auto"`` (compiled when the env has a compiled simulator).
        n_streams: blocks of episodes with their own random streams (the result depends on it).
        threads: worker threads (default: all cores); never changes the result.
    """
    n_episodes = check_episode_count(n_episodes)
    max_steps = check_max_steps(max_steps, env)
    check_policy_fits(policy, env)
    use_compiled = resolve_backend(env, backend) == "compiled"
    n_streams = max(1, min(n_streams, n_episodes))
    streams = spawn_streams(seed, n_streams)
    counts = split_evenly(n_episodes, n_streams)
    if use_compiled:
        cum_policy, deterministic_action = policy_tables(policy)

        def block(job: tuple[Stream, int]) -> EpisodeBatch:
            stream, count = job
            columns = simulate_kernel(env.kernel_params, cum_policy, deterministic_action, count, max_steps,
                                      stream.env, stream.policy)
            return EpisodeBatch(*columns, state_space=env.state_space, n_actions=env.n_actions)

        batch = concatenate(run_blocks(block, list(zip(streams, counts, strict=True)), threads))
        policy.require_defined(batch.state, f" (visited while simulating {env.id})")
        return batch
    from mcrl.envs._gymnasium import rollout_gymnasium

    return concatenate([
        rollout_gymnasium(env, policy, count, stream, max_steps) for stream, count in zip(streams, counts, strict=True)
    ])


def resolve_backend(env: Environment, backend: str) -> str:
    """``"compiled"`` or ``"gymnasium"`` for the requested backend, or McrlInputError if the env lacks it."""
    if backend not in ("auto", "compiled", "gymnasium"):
        raise McrlInputError(f"backend must be auto, compiled or gymnasium, got {backend!r}")
    if backend == "compiled" and not env.has_compiled:
        raise McrlInputError(f"{env.id} has no compiled simulator; use --backend gymnasium")
    if backend == "gymnasium" and env.gymnasium_factory is None:
        raise McrlInputError(f"{env.id} is built into mcrl and has no Gymnasium version; use --backend compiled")
    if backend == "auto":
        return "compiled" if env.has_compiled else "gymnasium"
    return backend
