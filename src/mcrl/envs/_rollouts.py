"""Generating episodes: the compiled simulator for built-in environments and the generic Gymnasium path.

Both give the same :class:`~mcrl.EpisodeBatch`. Episodes are generated in blocks, each block with its own
(environment, policy) generator pair from :func:`mcrl._core.rng.spawn_streams`; blocks run on a thread pool, so the
batch depends on the seed and the number of streams, never on the number of threads.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from mcrl._core.buffers import (
    N_STEPS,
    N_TRUNCATED,
    NEXT_EPISODE,
    PENDING_LENGTH,
    PENDING_STATE,
    new_progress,
    run_growing,
)
from mcrl._core.checks import check_optional_positive_int, check_positive_int
from mcrl._core.executors import Executor
from mcrl._core.rng import DEFAULT_STREAMS, SeedLike, Stream, spawn_streams
from mcrl._core.threads import run_blocks, split_evenly
from mcrl.envs._base import Environment, check_max_steps, check_policy_fits, resolve_backend
from mcrl.envs._kernel_api import env_observe, env_reset, env_step
from mcrl.episodes._batch import EpisodeBatch, concatenate
from mcrl.policies._sampling import inverse_cdf_action, policy_tables
from mcrl.policies._tabular import TabularPolicy


@nb.njit(cache=True, nogil=True)
def simulate_kernel(params, cum_policy, deterministic_action, n_episodes, max_steps, env_gen, policy_gen, offsets,
                    state, action, reward, terminated, truncated, progress):
    """Play episodes ``progress[NEXT_EPISODE]..n_episodes - 1`` of a policy on a compiled environment.

    Writes rows into ``state, action, reward, terminated, truncated`` (as in :class:`~mcrl.EpisodeBatch`) and
    ``offsets[i + 1]`` after episode ``i``. Returns True when all episodes are done, or False when the step arrays are
    full (call again with larger arrays holding the same contents). An episode still running after ``max_steps``
    steps is cut there and flagged truncated.
    """
    capacity = len(state)
    n = progress[N_STEPS]
    for i in range(progress[NEXT_EPISODE], n_episodes):
        if progress[PENDING_LENGTH] > 0:
            s = progress[PENDING_STATE]
            t = progress[PENDING_LENGTH]
            progress[PENDING_LENGTH] = 0
        else:
            s = env_reset(params, env_gen)
            t = 0
        # One way out of the step loop (a second one halves the speed of the compiled loop): full arrays return.
        while True:
            if n == capacity:
                progress[NEXT_EPISODE] = i
                progress[PENDING_STATE] = s
                progress[PENDING_LENGTH] = t
                progress[N_STEPS] = n
                return False
            obs = env_observe(params, s)
            a = deterministic_action[obs]  # one-hot rows draw nothing from the policy stream
            if a < 0:
                a = inverse_cdf_action(cum_policy, obs, policy_gen.random())
            s, r, done = env_step(params, s, a, env_gen)
            state[n] = obs
            action[n] = a
            reward[n] = r
            terminated[n] = done
            t += 1
            n += 1
            if done or t == max_steps:
                break
        if not done:
            truncated[n - 1] = True
            progress[N_TRUNCATED] += 1
        offsets[i + 1] = n
    progress[NEXT_EPISODE] = n_episodes
    progress[N_STEPS] = n
    return True


def simulate_block(env: Environment, policy: TabularPolicy, n_episodes: int, stream: Stream, max_steps: int,
                   cum_policy: np.ndarray | None = None, deterministic_action: np.ndarray | None = None
                   ) -> EpisodeBatch:
    """One stream block of :func:`simulate` on the compiled backend (``policy_tables`` may be passed precomputed)."""
    if cum_policy is None or deterministic_action is None:
        cum_policy, deterministic_action = policy_tables(policy)
    offsets, progress = np.zeros(n_episodes + 1, np.int64), new_progress()
    capacity = 4 * n_episodes + 16
    columns = [np.zeros(capacity, dtype) for dtype in (np.int64, np.int64, np.float64, np.bool_, np.bool_)]
    columns = run_growing(
        lambda c: simulate_kernel(env.kernel_params, cum_policy, deterministic_action, n_episodes, max_steps,
                                  stream.env, stream.policy, offsets, *c, progress),
        columns, np.iinfo(np.int64).max)
    n = progress[N_STEPS]
    state, action, reward, terminated, truncated = (c[:n] for c in columns)
    return EpisodeBatch(offsets, state, action, reward, terminated, truncated, policy.log_prob(state, action),
                        env.state_space, env.n_actions)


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
        seed: the run's seed (see :mod:`mcrl._core.rng`).
        max_steps: the step limit (default: the env's); cut episodes are flagged truncated.
        backend: ``"compiled"``, ``"gymnasium"`` or ``"auto"`` (compiled when the env has a compiled simulator).
        n_streams: blocks of episodes with their own random streams (the result depends on it).
        threads: worker threads (default: all cores); never changes the result.
    """
    check_policy_fits(policy, env)
    env.require_stationary("simulate")
    n_episodes = check_positive_int(n_episodes, "episodes")
    max_steps = check_max_steps(max_steps, env)
    threads = check_optional_positive_int(threads, "threads")
    use_compiled = resolve_backend(env, backend) == "compiled"
    n_streams = min(check_positive_int(n_streams, "n_streams"), n_episodes)
    streams = spawn_streams(seed, n_streams)
    counts = split_evenly(n_episodes, n_streams)
    if use_compiled:
        cum_policy, deterministic_action = policy_tables(policy)

        def block(job: tuple[Stream, int]) -> EpisodeBatch:
            return simulate_block(env, policy, job[1], job[0], max_steps, cum_policy, deterministic_action)

        batch = concatenate(run_blocks(block, list(zip(streams, counts, strict=True)), threads))
        policy.require_defined(batch.state, f" (visited while simulating {env.id})")
        return batch
    from mcrl.envs._gymnasium import rollout_gymnasium

    return concatenate([
        rollout_gymnasium(env, policy, count, stream, max_steps) for stream, count in zip(streams, counts, strict=True)
    ])


def _rollout_block(job) -> Any:
    from mcrl.envs._gymnasium import rollout_gymnasium

    env, policy, count, stream, max_steps = job
    return rollout_gymnasium(env, policy, count, stream, max_steps)


def simulate_parallel(env, policy, n_episodes: int, executor: Executor, *, seed=0, max_steps: int | None = None,
                      n_streams: int | None = None):
    """``simulate(env, policy, n_episodes, seed=seed, backend="gymnasium", ...)`` with the stream blocks on
    ``executor``: the same batch, bit for bit.

    Each worker makes its own copy of the env (``gymnasium.make`` through ``env.gymnasium_factory``), seeds it
    from its block's stream and plays its block; the blocks are concatenated in block order. What is sent per
    block: the Environment (id, options, spaces), the policy table, the episode count and the block's two
    generators; what comes back: the block's columns.

    Args:
        env: an :class:`~mcrl.envs.Environment` with a Gymnasium factory.
        policy: a :class:`~mcrl.TabularPolicy` over ``env``'s states and actions; McrlInputError otherwise.
        n_episodes: the episodes to simulate, an integer >= 1.
        executor: the executor the blocks run on (:class:`~mcrl._core.executors.LocalExecutor` or ``RayExecutor``).
        seed: an int >= 0, a SeedSequence, or None (OS entropy).
        max_steps: the step limit, an integer >= 1 (capped at the env's TimeLimit), or None for the env's.
        n_streams: the stream blocks, None for ``DEFAULT_STREAMS`` (8); at most ``n_episodes``, an integer >= 1.

    Returns:
        The :class:`~mcrl.episodes.EpisodeBatch` of all blocks.
    """
    from mcrl._core.checks import check_positive_int
    from mcrl._core.rng import DEFAULT_STREAMS, spawn_streams
    from mcrl._core.threads import split_evenly
    from mcrl.envs._base import check_max_steps, check_policy_fits, resolve_backend
    from mcrl.episodes._batch import concatenate

    n_episodes = check_positive_int(n_episodes, "episodes")
    max_steps = check_max_steps(max_steps, env)
    check_policy_fits(policy, env)
    resolve_backend(env, "gymnasium")
    n_streams = min(check_positive_int(DEFAULT_STREAMS if n_streams is None else n_streams, "n_streams"), n_episodes)
    streams = spawn_streams(seed, n_streams)
    counts = split_evenly(n_episodes, n_streams)
    jobs = [(env, policy, count, stream, max_steps) for stream, count in zip(streams, counts, strict=True)]
    return concatenate(executor.map(_rollout_block, jobs, holds_gil=True))
