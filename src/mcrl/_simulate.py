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


_POOLS: dict[int, ThreadPoolExecutor] = {}


def run_blocks(function, blocks: list, threads: int | None = None) -> list:
    """``[function(b) for b in blocks]`` on a thread pool (the kernels release the GIL), results in block order.

    Pools live as long as the process: a kernel's first call on a new thread costs milliseconds, which a pool per
    call would pay again in every round of a control run.
    """
    threads = min(default_threads() if threads is None else threads, len(blocks))
    if threads <= 1:
        return [function(b) for b in blocks]
    return list(thread_pool(threads).map(function, blocks))


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """The process-wide pool of ``threads`` worker threads."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="mcrl")
    return _POOLS[threads]


@nb.njit(cache=True, inline="always")
def inverse_cdf_action(cum_policy, obs, u):
    """The first action whose cumulative probability in row ``obs`` exceeds the uniform ``u``."""
    n_actions = cum_policy.shape[1]
    a = 0
    while a < n_actions - 1 and u >= cum_policy[obs, a]:
        a += 1
    return a


# Progress of a resumable kernel, kept in an int64 array between calls: the next episode to play, the state and
# length of an episode that outgrew the buffers (0 if none), and running counts.
NEXT_EPISODE, PENDING_STATE, PENDING_LENGTH, N_STEPS, N_TRUNCATED = range(5)


def new_progress() -> np.ndarray:
    return np.zeros(5, np.int64)


def run_growing(call, buffers: list[np.ndarray], limit: int) -> list[np.ndarray]:
    """Call a resumable kernel until it finishes, doubling its buffers (keeping their contents) when it asks.

    ``call(buffers)`` returns True when done, False when an episode outgrew the buffers. Buffers never grow inside
    the kernels: an array reassigned in a numba loop costs reference counting on every step.
    """
    while not call(buffers):
        capacity = min(2 * len(buffers[0]), max(limit, len(buffers[0]) + 1))
        grown = []
        for buffer in buffers:
            bigger = np.zeros(capacity, buffer.dtype)
            bigger[: len(buffer)] = buffer
            grown.append(bigger)
        buffers = grown
    return buffers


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


def policy_tables(policy: TabularPolicy) -> tuple[np.ndarray, np.ndarray]:
    """The policy as the kernels read it: cumulative probabilities and the one-hot action (-1 if stochastic)."""
    one_hot = policy.probs.max(axis=1) == 1.0
    deterministic_action = np.where(one_hot, policy.greedy_actions(), -1).astype(np.int64)
    return policy.cumulative(), deterministic_action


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
    env.require_stationary("simulate")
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
            return simulate_block(env, policy, job[1], job[0], max_steps, cum_policy, deterministic_action)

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
