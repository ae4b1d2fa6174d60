"""Monte Carlo control (Sutton & Barto 5.3, 5.4 and 5.7).

Three learners share one compiled kernel and one Python twin:

* ``exploring starts`` (MC ES, 5.3): each episode starts in a uniformly drawn state with a uniformly drawn first
  action, then follows the greedy policy; first-visit sample averages of ``G`` update ``Q(s, a)``.
* ``on-policy`` (5.4): first-visit control of an epsilon-greedy policy, ``epsilon_k`` from an
  :class:`~mcrl.EpsilonSchedule` (GLIE with the ``inverse`` schedule).
* ``off-policy`` (5.7): the behaviour is epsilon-greedy in the current ``Q`` (its actual probability
  ``b(A_t | S_t)`` is recorded at each step), the target is greedy, and ``Q`` is the weighted importance-sampling
  average ``Q(s, a) = sum W G / sum W`` computed backwards with ``W <- W / b(A_t | S_t)``, stopping at the first
  step whose action the greedy target would not take.

Every learner's state is additive: ``Q = numerator / denominator`` with per-pair sums. That is what lets episodes
run in parallel deterministically. A run is a sequence of rounds; in round ``k`` every stream block starts from the
same snapshot, the sums after rounds ``0..k-2`` (so two rounds are in flight at once), plays its share of episodes
acting on ``snapshot + its own increments`` (so one block is exactly the textbook's algorithm), and the increments
are added in block order. The result depends on the seed, ``n_streams`` and ``round_size``, never on the thread
count.
"""

from __future__ import annotations

import time
from collections import namedtuple
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numba.extending import overload

from mcrl._errors import McrlInputError
from mcrl._policies import TabularPolicy, deterministic_policy
from mcrl._prediction import check_gamma
from mcrl._rng import SeedLike, Stream, spawn_streams
from mcrl._schedules import EpsilonSchedule, epsilon_at
from mcrl._simulate import (
    DEFAULT_STREAMS,
    N_STEPS,
    N_TRUNCATED,
    NEXT_EPISODE,
    PENDING_LENGTH,
    PENDING_STATE,
    check_episode_count,
    check_max_steps,
    default_threads,
    resolve_backend,
    run_growing,
    split_evenly,
    thread_pool,
)
from mcrl._spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._kernel_api import env_exploring_start, env_observe, env_reset, env_step, is_params_of

METHODS = ("es", "on-policy", "off-policy")
EXPLORING_STARTS, ON_POLICY, OFF_POLICY = range(3)
MIN_ROUND_SIZE, MAX_ROUND_SIZE = 4096, 262144
PENDING_ACTION = 5  # progress[5]: the action chosen for the state of an episode that outgrew the buffers
SUM_OF_RETURNS, PENDING_PROBABILITY = 0, 1  # totals[0], totals[1]
FIRST_BUFFER = 4096
"""Steps the per-episode buffers hold before they grow. Large enough that two threads' hot buffers never share a
cache line (small arrays come from a shared allocator cache and may sit side by side)."""


def default_round_size(n_episodes: int, n_streams: int) -> int:
    """Episodes each stream block plays between two merges: about 16 rounds per run, within [4096, 262144].

    It depends only on the run's size, so results stay independent of the thread count. Short rounds cost
    thread hand-offs (below ~4096 episodes a round takes longer to schedule than to play); long rounds let the
    blocks drift apart between merges.
    """
    return max(MIN_ROUND_SIZE, min(MAX_ROUND_SIZE, n_episodes // (16 * n_streams)))


@dataclass(frozen=True, eq=False)
class ControlResult:
    """What a control run learned.

    Attributes:
        q: float64 ``[n_states, n_actions]``, ``numerator / denominator``; NaN where never updated.
        policy: the greedy policy of ``q`` over the actions that were updated (ties to the lowest action),
            defined on the states where any action was updated.
        visits: int64 ``[n_states, n_actions]``, how many returns updated each pair.
        curve_episodes: int64, episodes played at the end of each round.
        curve_return: float64, mean return ``G_0`` of the episodes of each round (as generated, i.e. of the
            behaviour policy for off-policy control).
        n_episodes, n_steps: the work done.
        n_truncated: episodes cut at the step limit (their partial returns were still used).
        method, gamma, settings: what was run (``settings`` holds every other option).
        state_space: the observation space of the rows.
        seconds: wall time.
    """

    q: np.ndarray
    policy: TabularPolicy
    visits: np.ndarray
    curve_episodes: np.ndarray
    curve_return: np.ndarray
    n_episodes: int
    n_steps: int
    n_truncated: int
    method: str
    gamma: float
    state_space: StateSpace
    seconds: float
    settings: dict = field(default_factory=dict)

    @property
    def episodes_per_second(self) -> float:
        return self.n_episodes / self.seconds if self.seconds > 0 else float("inf")


NUM, DEN, DNUM, DDEN = range(4)
"""The last axis of a control kernel's table: the round's snapshot ``num``, ``den`` and the block's increments."""


@nb.njit(cache=True, inline="always")
def greedy_action(table, obs, n_actions):
    """``argmax_a Q(obs, a)`` with ``Q = (num + dnum) / (den + dden)`` from ``table[obs, a]``, lowest on ties.

    Actions never updated in ``obs`` are never preferred to one that was (as if their ``Q`` were ``-inf``); if none
    was, the choice is action 0. A zero initial ``Q`` would instead stall off-policy control whenever rewards are
    negative: the greedy target would keep choosing an untried action and cut every trace short.
    """
    best = 0
    best_q = -np.inf
    for a in range(n_actions):
        d = table[obs, a, DEN] + table[obs, a, DDEN]
        if d > 0.0:
            q = (table[obs, a, NUM] + table[obs, a, DNUM]) / d
            if q > best_q:
                best_q = q
                best = a
    return best


ExploringStarts = namedtuple("ExploringStarts", ["code"])
OnPolicy = namedtuple("OnPolicy", ["code"])
OffPolicy = namedtuple("OffPolicy", ["code"])
"""The method a control kernel runs. The kernel is compiled once per type, so the choice costs nothing per step."""
METHOD_TYPES = (ExploringStarts(0), OnPolicy(1), OffPolicy(2))


def first_state_and_action(method, params, table, eps, env_gen, policy_gen):  # pragma: no cover
    raise NotImplementedError  # numba overloads replace it, as the next two


def choose_action(method, table, obs, eps, gen):  # pragma: no cover
    raise NotImplementedError


def update_from_episode(method, table, dvisits, obs_t, a_t, r_t, b_t, first_t, length, gamma,
                        stamp, episode_no):  # pragma: no cover
    raise NotImplementedError


@overload(first_state_and_action, inline="always")
def _first_state_and_action(method, params, table, eps, env_gen, policy_gen):
    """``(S_0, A_0, b(A_0 | S_0))``. An exploring start draws the state and a uniform first action (b = 1), so that
    the step loop only ever acts greedily; the other methods start as the environment deals and act as in the loop."""
    if is_params_of(method, ExploringStarts):
        def exploring_start(method, params, table, eps, env_gen, policy_gen):
            s = env_exploring_start(params, env_gen)
            n_actions = table.shape[1]
            return s, min(int(policy_gen.random() * n_actions), n_actions - 1), 1.0
        return exploring_start

    def environment_start(method, params, table, eps, env_gen, policy_gen):
        s = env_reset(params, env_gen)
        a, b = choose_action(method, table, env_observe(params, s), eps, policy_gen)
        return s, a, b
    return environment_start


@overload(choose_action, inline="always")
def _choose_action(method, table, obs, eps, gen):
    """``(A_t, b(A_t | S_t))``: greedy for exploring starts (after the first step, b = 1), epsilon-greedy in the
    current Q for the other methods."""
    if is_params_of(method, ExploringStarts):
        return lambda method, table, obs, eps, gen: (
            greedy_action(table, obs, table.shape[1]), 1.0)

    def epsilon_greedy(method, table, obs, eps, gen):
        n_actions = table.shape[1]
        greedy = greedy_action(table, obs, n_actions)
        u = gen.random()
        a = min(int(u / eps * n_actions), n_actions - 1) if u < eps else greedy
        return a, eps / n_actions + (1.0 - eps if a == greedy else 0.0)
    return epsilon_greedy


@overload(update_from_episode, inline="always")
def _update_from_episode(method, table, dvisits, obs_t, a_t, r_t, b_t, first_t, length, gamma,
                         stamp, episode_no):
    """Add one episode's returns to the increments; returns ``G_0``."""
    if is_params_of(method, OffPolicy):
        def weighted_importance_sampling(method, table, dvisits, obs_t, a_t, r_t, b_t, first_t,
                                         length, gamma, stamp, episode_no):
            n_actions = table.shape[1]
            g = 0.0
            w = 1.0
            for t in range(length - 1, -1, -1):
                g = r_t[t] + gamma * g
                if w > 0.0:
                    s, a = obs_t[t], a_t[t]
                    table[s, a, DDEN] += w
                    table[s, a, DNUM] += w * g
                    dvisits[s, a] += 1
                    w = 0.0 if a != greedy_action(table, s, n_actions) else w / b_t[t]
            return g
        return weighted_importance_sampling

    def first_visit_averages(method, table, dvisits, obs_t, a_t, r_t, b_t, first_t, length, gamma,
                             stamp, episode_no):
        n_actions = table.shape[1]
        for t in range(length):
            key = obs_t[t] * n_actions + a_t[t]
            first_t[t] = stamp[key] != episode_no
            stamp[key] = episode_no
        g = 0.0
        for t in range(length - 1, -1, -1):
            g = r_t[t] + gamma * g
            if first_t[t]:
                table[obs_t[t], a_t[t], DNUM] += g
                table[obs_t[t], a_t[t], DDEN] += 1.0
                dvisits[obs_t[t], a_t[t]] += 1
        return g
    return first_visit_averages


@nb.njit(cache=True, nogil=True)
def control_block_kernel(params, method, table, n_episodes, first_episode, schedule_kind, epsilon, scale, floor,
                         gamma, max_steps, env_gen, policy_gen, dvisits, stamp, obs_t, a_t, r_t, b_t, first_t, progress,
                         totals):
    """Play episodes ``progress[NEXT_EPISODE]..n_episodes - 1`` of one stream block, adding to its increments.

    ``table[s, a]`` (``[n_obs, n_actions, 4]``) holds the round's snapshot ``num, den`` (not modified) and the
    block's increments ``dnum, dden`` side by side, so choosing the greedy action reads one cache line per state;
    the block acts on ``snapshot + increments``. ``obs_t, a_t, r_t, b_t, first_t`` hold the current episode; returns
    False when an
    episode outgrew them (call again with larger buffers holding the same contents, see
    :func:`mcrl._simulate.run_growing`), True when done. ``totals[SUM_OF_RETURNS]`` sums the returns ``G_0``.
    """
    capacity = len(obs_t)
    n_steps = 0
    n_truncated = 0
    sum_of_returns = 0.0
    for i in range(progress[NEXT_EPISODE], n_episodes):
        eps = epsilon_at(schedule_kind, epsilon, scale, floor, first_episode + i)
        if progress[PENDING_LENGTH] > 0:
            s = progress[PENDING_STATE]
            length = progress[PENDING_LENGTH]
            a = progress[PENDING_ACTION]
            b = totals[PENDING_PROBABILITY]
            progress[PENDING_LENGTH] = 0
        else:
            s, a, b = first_state_and_action(method, params, table, eps, env_gen, policy_gen)
            length = 0
        # One way out of the step loop (a second one halves the speed of the compiled loop): full buffers return.
        # The next action is chosen at the end of each step, so the loop steps the environment in one place only.
        while True:
            if length == capacity:
                progress[NEXT_EPISODE] = i
                progress[PENDING_STATE] = s
                progress[PENDING_LENGTH] = length
                progress[PENDING_ACTION] = a
                totals[PENDING_PROBABILITY] = b
                progress[N_STEPS] += n_steps
                progress[N_TRUNCATED] += n_truncated
                totals[SUM_OF_RETURNS] += sum_of_returns
                return False
            obs_t[length] = env_observe(params, s)
            s, r, done = env_step(params, s, a, env_gen)
            a_t[length] = a
            r_t[length] = r
            b_t[length] = b
            length += 1
            if done or length == max_steps:
                break
            a, b = choose_action(method, table, env_observe(params, s), eps, policy_gen)
        n_truncated += not done
        n_steps += length
        sum_of_returns += update_from_episode(method, table, dvisits, obs_t, a_t, r_t, b_t, first_t,
                                              length, gamma, stamp, i)
    progress[NEXT_EPISODE] = n_episodes
    progress[N_STEPS] += n_steps
    progress[N_TRUNCATED] += n_truncated
    totals[SUM_OF_RETURNS] += sum_of_returns
    return True


@dataclass
class _Sums:
    """The additive state of a learner: ``Q = num / den`` and per-pair update counts."""

    num: np.ndarray
    den: np.ndarray
    visits: np.ndarray

    @classmethod
    def zeros(cls, n_obs: int, n_actions: int) -> _Sums:
        return cls(np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions), np.int64))

    def q(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.den > 0, self.num / self.den, np.nan)


BlockRunner = Callable[[_Sums, Stream, int, int], tuple]
"""``(snapshot, stream, n_episodes, first_episode) -> (dnum, dden, dvisits, sum_of_returns, n_steps, n_truncated)``"""


def compiled_block_runner(env: Environment, algorithm: int, schedule: EpsilonSchedule, gamma: float,
                          max_steps: int) -> BlockRunner:
    kind, epsilon, scale, floor = schedule.as_kernel_args()
    method = METHOD_TYPES[algorithm]
    n_obs, n_actions = env.state_space.n, env.n_actions

    workspaces: dict[int, list] = {}  # per stream, reused across rounds

    def run(sums: _Sums, stream: Stream, n_episodes: int, first_episode: int) -> tuple:
        if id(stream) not in workspaces:
            workspaces[id(stream)] = [
                np.zeros((n_obs, n_actions, 4)), np.full(n_obs * n_actions, -1, np.int64),
                [np.zeros(FIRST_BUFFER, dtype) for dtype in (np.int64, np.int64, np.float64, np.float64, np.bool_)],
            ]
        workspace = workspaces[id(stream)]
        table, stamp = workspace[0], workspace[1]
        table[:, :, NUM], table[:, :, DEN], table[:, :, DNUM:] = sums.num, sums.den, 0.0
        stamp[:] = -1
        dvisits, progress, totals = np.zeros((n_obs, n_actions), np.int64), np.zeros(8, np.int64), np.zeros(8)
        workspace[2] = run_growing(
            lambda b: control_block_kernel(env.kernel_params, method, table, n_episodes, first_episode, kind, epsilon,
                                           scale, floor, gamma, max_steps, stream.env, stream.policy, dvisits, stamp,
                                           *b, progress, totals),
            workspace[2], max_steps)
        return (table[:, :, DNUM].copy(), table[:, :, DDEN].copy(), dvisits, totals[SUM_OF_RETURNS],
                progress[N_STEPS], progress[N_TRUNCATED])

    return run


def round_plan(n_episodes: int, n_streams: int, round_size: int) -> list[tuple[list[int], list[int]]]:
    """For each round, the episodes of each stream block and the global number of each block's first episode."""
    rounds, done = [], 0
    while done < n_episodes:
        counts = split_evenly(min(n_streams * round_size, n_episodes - done), n_streams)
        firsts = (done + np.concatenate([[0], np.cumsum(counts)[:-1]])).astype(int).tolist()
        rounds.append((counts, firsts))
        done += sum(counts)
    return rounds


def play_rounds(runner: BlockRunner, sums: _Sums, streams: list[Stream], rounds: list, threads: int | None):
    """Yield ``(counts, parts)`` round by round, each block's increments in block order.

    Round ``k`` acts on a snapshot of the sums after rounds ``0..k-2`` (the caller merges each round before the
    next is asked for), so two rounds are in flight at once and the threads never wait at a merge; a stream's
    block waits for the same stream's block of the round before, whose generator it continues. The schedule is the
    same for any thread count, so the results are too.
    """
    threads = default_threads() if threads is None else threads

    def snapshot() -> _Sums:
        return _Sums(sums.num.copy(), sums.den.copy(), sums.visits)

    if threads <= 1:
        previous = snapshot()
        for counts, firsts in rounds:
            current = snapshot()  # the sums after the rounds before the one just played
            yield counts, [runner(previous, stream, count, first)
                           for stream, count, first in zip(streams, counts, firsts, strict=True) if count]
            previous = current
        return
    pool = thread_pool(threads)
    last: dict[int, Future] = {}

    def submit(k: int, view: _Sums) -> list[Future | None]:
        counts, firsts = rounds[k]
        futures = []
        for j, (stream, count, first) in enumerate(zip(streams, counts, firsts, strict=True)):
            if count:
                last[j] = pool.submit(after, last.get(j), runner, view, stream, count, first)
            futures.append(last[j] if count else None)
        return futures

    in_flight = [submit(0, snapshot())]
    if len(rounds) > 1:
        in_flight.append(submit(1, snapshot()))
    for k, (counts, _) in enumerate(rounds):
        parts = [f.result() for f in in_flight.pop(0) if f is not None]
        yield counts, parts
        if k + 2 < len(rounds):
            in_flight.append(submit(k + 2, snapshot()))


def after(previous: Future | None, runner: BlockRunner, view: _Sums, stream: Stream, count: int, first: int):
    """Run one block once the same stream's previous block is done."""
    if previous is not None:
        previous.result()
    return runner(view, stream, count, first)


def learn(env: Environment, method: str, n_episodes: int, *, schedule: EpsilonSchedule, seed: SeedLike,
          gamma: float, max_steps: int | None, backend: str, n_streams: int, round_size: int | None,
          threads: int | None, progress: Callable[[int], None] | None = None) -> ControlResult:
    """Run a control method in rounds of stream blocks (see the module docstring)."""
    if method not in METHODS:
        raise McrlInputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    n_episodes = check_episode_count(n_episodes)
    gamma = check_gamma(gamma)
    max_steps = check_max_steps(max_steps, env)
    if not isinstance(n_streams, int) or n_streams < 1:
        raise McrlInputError(f"n_streams must be a positive integer, got {n_streams!r}")
    if round_size is None:
        round_size = default_round_size(n_episodes, n_streams)
    if not isinstance(round_size, int) or round_size < 1:
        raise McrlInputError(f"round_size must be a positive integer, got {round_size!r}")
    algorithm = METHODS.index(method)
    if resolve_backend(env, backend) == "compiled":
        runner = compiled_block_runner(env, algorithm, schedule, gamma, max_steps)
    else:
        from mcrl._control_twin import gymnasium_block_runner

        runner = gymnasium_block_runner(env, algorithm, schedule, gamma, max_steps)
        threads = 1  # each block drives its own Gymnasium env through Python: no gain from threads
    start = time.perf_counter()
    sums = _Sums.zeros(env.state_space.n, env.n_actions)
    streams = spawn_streams(seed, n_streams)
    rounds = round_plan(n_episodes, n_streams, round_size)
    n_steps, n_truncated = 0, 0
    curve_episodes, curve_return = [], []
    for counts, parts in play_rounds(runner, sums, streams, rounds, threads):
        round_return = 0.0
        for dnum, dden, dvisits, sum_of_returns, steps, truncated in parts:
            sums.num += dnum
            sums.den += dden
            sums.visits += dvisits
            round_return += sum_of_returns
            n_steps += steps
            n_truncated += truncated
        curve_episodes.append(sum(counts) + (curve_episodes[-1] if curve_episodes else 0))
        curve_return.append(round_return / sum(counts))
        if progress is not None:
            progress(sum(counts))
    q = sums.q()
    updated = sums.visits.sum(axis=1) > 0
    policy = deterministic_policy(env.state_space, np.argmax(np.nan_to_num(q, nan=-np.inf), axis=1), env.n_actions,
                                  f"{method} greedy", defined=updated)
    settings = {"epsilon": schedule.epsilon, "schedule": schedule.kind, "schedule_scale": schedule.scale,
                "epsilon_floor": schedule.floor, "max_steps": max_steps, "n_streams": n_streams,
                "round_size": round_size, "backend": resolve_backend(env, backend)}
    return ControlResult(q, policy, sums.visits, np.asarray(curve_episodes, np.int64), np.asarray(curve_return),
                         n_episodes, n_steps, n_truncated, method, gamma, env.state_space,
                         time.perf_counter() - start, settings)


def mc_exploring_starts(env: Environment, n_episodes: int, *, seed: SeedLike = 0, gamma: float = 1.0,
                        max_steps: int | None = None, backend: str = "auto", n_streams: int = DEFAULT_STREAMS,
                        round_size: int | None = None, threads: int | None = None,
                        progress: Callable[[int], None] | None = None) -> ControlResult:
    """Monte Carlo ES (Sutton & Barto 5.3): exploring starts, greedy policy, first-visit sample averages.

    The greedy policy of a deterministic env can loop forever; such episodes are cut at ``max_steps`` and counted
    in ``n_truncated``.
    """
    return learn(env, "es", n_episodes, schedule=EpsilonSchedule("constant", 0.0), seed=seed, gamma=gamma,
                 max_steps=max_steps, backend=backend, n_streams=n_streams, round_size=round_size, threads=threads,
                 progress=progress)


def mc_on_policy(env: Environment, n_episodes: int, *, schedule: EpsilonSchedule | None = None, seed: SeedLike = 0,
                 gamma: float = 1.0, max_steps: int | None = None, backend: str = "auto",
                 n_streams: int = DEFAULT_STREAMS, round_size: int | None = None, threads: int | None = None,
                 progress: Callable[[int], None] | None = None) -> ControlResult:
    """On-policy first-visit MC control of epsilon-soft policies (Sutton & Barto 5.4); default epsilon 0.1."""
    return learn(env, "on-policy", n_episodes, schedule=schedule or EpsilonSchedule(), seed=seed, gamma=gamma,
                 max_steps=max_steps, backend=backend, n_streams=n_streams, round_size=round_size, threads=threads,
                 progress=progress)


def mc_off_policy(env: Environment, n_episodes: int, *, schedule: EpsilonSchedule | None = None,
                  seed: SeedLike = 0, gamma: float = 1.0, max_steps: int | None = None, backend: str = "auto",
                  n_streams: int = DEFAULT_STREAMS, round_size: int | None = None, threads: int | None = None,
                  progress: Callable[[int], None] | None = None) -> ControlResult:
    """Off-policy MC control with weighted importance sampling (Sutton & Barto 5.7).

    The behaviour policy is epsilon-greedy in the current ``Q`` with ``epsilon_k`` from ``schedule`` (default a
    constant 0.1; ``EpsilonSchedule("constant", 1.0)`` is the uniform random behaviour); the target is greedy.
    """
    schedule = schedule or EpsilonSchedule()
    if schedule(0) <= 0.0:
        raise McrlInputError("off-policy control needs a soft behaviour policy: epsilon must be > 0")
    return learn(env, "off-policy", n_episodes, schedule=schedule, seed=seed, gamma=gamma, max_steps=max_steps,
                 backend=backend, n_streams=n_streams, round_size=round_size, threads=threads, progress=progress)
