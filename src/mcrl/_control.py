"""Monte Carlo control (Sutton & Barto 5.3, 5.4 and 5.7).

Three learners share one compiled kernel and one Python twin:

* ``exploring starts`` (MC ES, 5.3): each episode starts in a uniformly drawn state with a uniformly drawn first
  action, then follows the greedy policy; first-visit sample averages of ``G`` update ``Q(s, a)``.
* ``on-policy`` (5.4): first-visit control of an epsilon-greedy policy, ``epsilon_k`` from an
  :class:`~mcrl.EpsilonSchedule` (GLIE with the ``inverse`` schedule).
* ``off-policy`` (5.7): the behaviour is epsilon-greedy in the current ``Q``, the target is the greedy policy of
  the ``Q`` the behaviour acted on, and ``Q`` is the weighted importance-sampling average
  ``Q(s, a) = sum W G / sum W`` computed backwards with ``W <- W rho_t``,
  ``rho_t = pi(A_t | S_t) / b(A_t | S_t)`` (recorded when the action is chosen: ``1 / b`` for the greedy action,
  0 for any other), so the trace stops at the first step, going backwards, that was not greedy when it was played.
  The book's box instead re-takes ``argmax Q(S_t, .)`` after each update, so an exploratory action whose own
  return just made it greedy carries the trace on with ``W / b = W n_actions / epsilon``: the target then depends on the
  return being weighted, and those jumps let a few lucky returns outweigh everything else (docs/algorithms.md).

Every learner's state is additive: ``Q = numerator / denominator`` with per-pair sums. That is what lets episodes
run in parallel deterministically. A run is a sequence of rounds; in round ``k`` every stream block starts from the
same snapshot, the sums after rounds ``0..k-2`` (so two rounds are in flight at once), plays its share of episodes
acting on ``snapshot + its own increments`` (so one block is exactly the textbook's algorithm), and the increments
are added in block order. The result depends on the seed, ``n_streams`` and ``round_size``, never on the thread
count. Between rounds a run is a :class:`RunState` (the sums, the sums before the last merge, each stream's generator
states, the curve and counters): :mod:`mcrl._checkpoints` saves it and :func:`continue_control` carries on from it
bit for bit (docs/run-records.md).
"""

from __future__ import annotations

import dataclasses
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
MAX_LENGTH = 6  # progress[6]: the longest episode of the block in the overflow bin
SUM_OF_RETURNS, PENDING_RATIO, SUM_OF_SQUARES = 0, 1, 2  # totals[0..2]
EXACT_LENGTHS = 4096
"""Episode lengths counted exactly, one bin each, up to ``min(max_steps, 4096)``; longer ones share one overflow bin."""
SQUARES, SQUARED_WEIGHTS = 0, 1
"""The last axis of the per-pair squares ``sq``: ``sum G^2`` (``sum W G^2`` off-policy) and ``sum W^2`` (off-policy
only; the count for the first-visit learners)."""
MAX_SNAPSHOTS, SNAPSHOT_BUDGET = 64, 64 * 2**20
"""Per-pair return moments are kept at round boundaries: at most 64 snapshots and 64 MiB (fewer snapshots for large
tables, at least 4); when full every other one is dropped and the interval between snapshots doubles."""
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


def length_bins(max_steps: int) -> int:
    """Bins of the episode-length histogram ``counts[L]``: ``L = 0..H`` exactly with ``H = min(max_steps, 4096)``
    (``counts[0]`` stays 0: an episode has at least one step), and ``counts[H + 1]`` for every length above ``H``
    (only when ``max_steps > 4096``)."""
    return min(max_steps, EXACT_LENGTHS) + 2


def longest(lengths: np.ndarray, longest_overflow: int) -> int:
    """The longest episode of a length histogram (:func:`length_bins`): ``longest_overflow`` (kept by the kernel)
    when the overflow bin is used, else the last non-empty exact bin (0 for no episodes)."""
    if lengths[-1]:
        return longest_overflow
    used = np.flatnonzero(lengths)
    return int(used[-1]) if len(used) else 0


def snapshot_capacity(n_obs: int, n_actions: int) -> int:
    """How many per-pair moment snapshots ``[n_obs, n_actions, 3]`` a run keeps: at most :data:`MAX_SNAPSHOTS`
    and :data:`SNAPSHOT_BUDGET` bytes, an even number and at least 4."""
    fit = SNAPSHOT_BUDGET // (24 * n_obs * n_actions)
    return max(4, min(MAX_SNAPSHOTS, fit - fit % 2))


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
        curve_return_variance: float64, the sample variance of ``G_0`` over the episodes of each round.
        length_histogram: int64 ``[min(max_steps, 4096) + 2]``, episodes of each length (:func:`length_bins`; the
            last bin counts the longer ones); max_length: the longest episode.
        pair_return_moments: float64 ``[C, n_obs, n_actions, 3]``, per pair ``(count, sum G, sum G^2)`` of the
            first-visit returns averaged into ``Q`` (off-policy: ``(sum W, sum W G, sum W G^2)``) after the rounds
            ending at ``checkpoint_episodes`` (int64 ``[C]``), the last one the run's end (see
            :func:`keep_moment_snapshot` for which rounds are kept).
        q_standard_error: float64 ``[n_obs, n_actions]``, the standard error of each ``Q(s, a)`` as a mean of
            returns: ``sqrt(s^2 / n)`` with ``s^2`` the sample variance of its returns; off-policy
            ``sqrt(sigma_w^2 sum W^2) / sum W`` with ``sigma_w^2`` their weighted variance (the Kish effective
            sample size ``(sum W)^2 / sum W^2``). NaN with fewer than 2 returns. Returns of a policy still changing
            are not identically distributed, so it measures noise, not distance to ``q*``.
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
    curve_return_variance: np.ndarray | None = None
    length_histogram: np.ndarray | None = None
    max_length: int | None = None
    pair_return_moments: np.ndarray | None = None
    checkpoint_episodes: np.ndarray | None = None
    q_standard_error: np.ndarray | None = None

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


def update_from_episode(method, table, dvisits, dsq, obs_t, a_t, r_t, rho_t, first_t, length, gamma,
                        stamp, episode_no):  # pragma: no cover
    raise NotImplementedError


@overload(first_state_and_action, inline="always")
def _first_state_and_action(method, params, table, eps, env_gen, policy_gen):
    """``(S_0, A_0, rho_0)``. An exploring start draws the state and a uniform first action (``rho_0`` unused), so
    that the step loop only ever acts greedily; the other methods start as the environment deals and act as in the
    loop."""
    if is_params_of(method, ExploringStarts):
        def exploring_start(method, params, table, eps, env_gen, policy_gen):
            s = env_exploring_start(params, env_gen)
            n_actions = table.shape[1]
            return s, min(int(policy_gen.random() * n_actions), n_actions - 1), 1.0
        return exploring_start

    def environment_start(method, params, table, eps, env_gen, policy_gen):
        s = env_reset(params, env_gen)
        a, rho = choose_action(method, table, env_observe(params, s), eps, policy_gen)
        return s, a, rho
    return environment_start


@overload(choose_action, inline="always")
def _choose_action(method, table, obs, eps, gen):
    """``(A_t, rho_t)``: greedy for exploring starts (after the first step; ``rho_t = 1``), epsilon-greedy in the
    current Q for the other methods, with ``rho_t = pi(A_t | S_t) / b(A_t | S_t)`` for the greedy target ``pi`` of
    that Q: ``1 / (1 - eps + eps / n_actions)`` for the greedy action, 0 for the others."""
    if is_params_of(method, ExploringStarts):
        return lambda method, table, obs, eps, gen: (
            greedy_action(table, obs, table.shape[1]), 1.0)

    def epsilon_greedy(method, table, obs, eps, gen):
        n_actions = table.shape[1]
        greedy = greedy_action(table, obs, n_actions)
        u = gen.random()
        a = min(int(u / eps * n_actions), n_actions - 1) if u < eps else greedy
        return a, 1.0 / (1.0 - eps + eps / n_actions) if a == greedy else 0.0
    return epsilon_greedy


@overload(update_from_episode, inline="always")
def _update_from_episode(method, table, dvisits, dsq, obs_t, a_t, r_t, rho_t, first_t, length, gamma,
                         stamp, episode_no):
    """Add one episode's returns to the increments (``dsq[s, a]``: ``G^2``, or ``W G^2`` and ``W^2``); returns
    ``G_0``."""
    if is_params_of(method, OffPolicy):
        def weighted_importance_sampling(method, table, dvisits, dsq, obs_t, a_t, r_t, rho_t, first_t,
                                         length, gamma, stamp, episode_no):
            g = 0.0
            w = 1.0
            for t in range(length - 1, -1, -1):
                g = r_t[t] + gamma * g
                if w > 0.0:
                    s, a = obs_t[t], a_t[t]
                    table[s, a, DDEN] += w
                    table[s, a, DNUM] += w * g
                    dsq[s, a, SQUARES] += w * g * g
                    dsq[s, a, SQUARED_WEIGHTS] += w * w
                    dvisits[s, a] += 1
                    w *= rho_t[t]
            return g
        return weighted_importance_sampling

    def first_visit_averages(method, table, dvisits, dsq, obs_t, a_t, r_t, rho_t, first_t, length, gamma,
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
                s, a = obs_t[t], a_t[t]
                table[s, a, DNUM] += g
                table[s, a, DDEN] += 1.0
                dsq[s, a, SQUARES] += g * g
                dvisits[s, a] += 1
        return g
    return first_visit_averages


@nb.njit(cache=True, nogil=True)
def control_block_kernel(params, method, table, n_episodes, first_episode, schedule_kind, epsilon, scale, floor,
                         gamma, max_steps, env_gen, policy_gen, dvisits, dsq, lengths, stamp, obs_t, a_t, r_t, rho_t,
                         first_t, progress, totals):
    """Play episodes ``progress[NEXT_EPISODE]..n_episodes - 1`` of one stream block, adding to its increments.

    ``table[s, a]`` (``[n_obs, n_actions, 4]``) holds the round's snapshot ``num, den`` (not modified) and the
    block's increments ``dnum, dden`` side by side, so choosing the greedy action reads one cache line per state;
    the block acts on ``snapshot + increments``. ``obs_t, a_t, r_t, rho_t, first_t`` hold the current episode; returns
    False when an
    episode outgrew them (call again with larger buffers holding the same contents, see
    :func:`mcrl._simulate.run_growing`), True when done. ``totals[SUM_OF_RETURNS]`` sums the returns ``G_0`` and
    ``totals[SUM_OF_SQUARES]`` their squares ``G_0^2``. ``dsq`` (``[n_obs, n_actions, 2]``, apart from ``table``
    so that choosing actions reads no more memory) adds the squares of the returns averaged into ``Q``;
    ``lengths[min(L, len(lengths) - 1)]`` counts the episodes of length ``L`` (:func:`length_bins`) and
    ``progress[MAX_LENGTH]`` keeps the longest of those in the overflow bin (:func:`longest`).
    """
    capacity = len(obs_t)
    overflow = len(lengths) - 1
    n_steps = 0
    n_truncated = 0
    sum_of_returns = 0.0
    sum_of_squares = 0.0
    for i in range(progress[NEXT_EPISODE], n_episodes):
        eps = epsilon_at(schedule_kind, epsilon, scale, floor, first_episode + i)
        if progress[PENDING_LENGTH] > 0:
            s = progress[PENDING_STATE]
            length = progress[PENDING_LENGTH]
            a = progress[PENDING_ACTION]
            rho = totals[PENDING_RATIO]
            progress[PENDING_LENGTH] = 0
        else:
            s, a, rho = first_state_and_action(method, params, table, eps, env_gen, policy_gen)
            length = 0
        # One way out of the step loop (a second one halves the speed of the compiled loop): full buffers return.
        # The next action is chosen at the end of each step, so the loop steps the environment in one place only.
        while True:
            if length == capacity:
                progress[NEXT_EPISODE] = i
                progress[PENDING_STATE] = s
                progress[PENDING_LENGTH] = length
                progress[PENDING_ACTION] = a
                totals[PENDING_RATIO] = rho
                progress[N_STEPS] += n_steps
                progress[N_TRUNCATED] += n_truncated
                totals[SUM_OF_RETURNS] += sum_of_returns
                totals[SUM_OF_SQUARES] += sum_of_squares
                return False
            obs_t[length] = env_observe(params, s)
            s, r, done = env_step(params, s, a, env_gen)
            a_t[length] = a
            r_t[length] = r
            rho_t[length] = rho
            length += 1
            if done or length == max_steps:
                break
            a, rho = choose_action(method, table, env_observe(params, s), eps, policy_gen)
        n_truncated += not done
        n_steps += length
        if length < overflow:
            lengths[length] += 1
        else:  # rare: the longest episode is read off the exact bins unless one overflowed
            lengths[overflow] += 1
            progress[MAX_LENGTH] = max(progress[MAX_LENGTH], length)
        g = update_from_episode(method, table, dvisits, dsq, obs_t, a_t, r_t, rho_t, first_t, length, gamma, stamp,
                                i)
        sum_of_returns += g
        sum_of_squares += g * g
    progress[NEXT_EPISODE] = n_episodes
    progress[N_STEPS] += n_steps
    progress[N_TRUNCATED] += n_truncated
    totals[SUM_OF_RETURNS] += sum_of_returns
    totals[SUM_OF_SQUARES] += sum_of_squares
    return True


@dataclass
class _Sums:
    """The additive state of a learner: ``Q = num / den``, per-pair update counts and, in ``sq``
    (``[n_obs, n_actions, 2]``, None in the snapshots blocks act on), the squares (:data:`SQUARES`,
    :data:`SQUARED_WEIGHTS`)."""

    num: np.ndarray
    den: np.ndarray
    visits: np.ndarray
    sq: np.ndarray | None = None

    @classmethod
    def zeros(cls, n_obs: int, n_actions: int) -> _Sums:
        return cls(np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions), np.int64),
                   np.zeros((n_obs, n_actions, 2)))

    def q(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.den > 0, self.num / self.den, np.nan)

    def moments(self) -> np.ndarray:
        """float64 ``[n_obs, n_actions, 3]``: ``(den, num, sum of squares)``, i.e. ``(n, sum G, sum G^2)`` or
        ``(sum W, sum W G, sum W G^2)``."""
        return np.stack([self.den, self.num, self.sq[:, :, SQUARES]], axis=-1)

    def q_standard_error(self, weighted: bool) -> np.ndarray:
        """float64 ``[n_obs, n_actions]``: see :attr:`ControlResult.q_standard_error`."""
        n, total, squares = self.den, self.num, self.sq[:, :, SQUARES]
        with np.errstate(invalid="ignore", divide="ignore"):
            if weighted:
                variance = np.maximum(squares / n - (total / n) ** 2, 0.0)
                se = np.sqrt(variance * self.sq[:, :, SQUARED_WEIGHTS]) / n
            else:
                se = np.sqrt(np.maximum(squares - total * total / n, 0.0) / (n - 1) / n)
        return np.where(self.visits >= 2, se, np.nan)


BlockRunner = Callable[[_Sums, Stream, int, int], tuple]
"""``(snapshot, stream, n_episodes, first_episode) ->
(dnum, dden, dvisits, sum_of_returns, n_steps, n_truncated, sum_of_squares, dsq, lengths, longest_overflow)``:
the block's increments of ``num``, ``den``, ``visits`` and ``sq``, its return and step totals, its episode-length
histogram (:func:`length_bins`) and the longest of its episodes in the overflow bin (0 if none)."""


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
        dsq, lengths = np.zeros((n_obs, n_actions, 2)), np.zeros(length_bins(max_steps), np.int64)
        workspace[2] = run_growing(
            lambda b: control_block_kernel(env.kernel_params, method, table, n_episodes, first_episode, kind, epsilon,
                                           scale, floor, gamma, max_steps, stream.env, stream.policy, dvisits, dsq,
                                           lengths, stamp, *b, progress, totals),
            workspace[2], max_steps)
        return (table[:, :, DNUM].copy(), table[:, :, DDEN].copy(), dvisits, totals[SUM_OF_RETURNS],
                progress[N_STEPS], progress[N_TRUNCATED], totals[SUM_OF_SQUARES], dsq, lengths,
                int(progress[MAX_LENGTH]))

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


def play_rounds(runner: BlockRunner, sums: _Sums, streams: list[Stream], rounds: list, threads: int | None,
                previous: _Sums | None = None):
    """Yield ``(counts, parts)`` round by round, each block's increments in block order.

    Round ``k`` acts on a snapshot of the sums after rounds ``0..k-2`` (the caller merges each round before the
    next is asked for), so two rounds are in flight at once and the threads never wait at a merge; a stream's
    block waits for the same stream's block of the round before, whose generator it continues. The schedule is the
    same for any thread count, so the results are too. ``previous`` is the snapshot the first of ``rounds`` acts
    on (default: ``sums``, right for a run's round 0); a resumed run passes the sums before its last merge.
    """
    if not rounds:
        return
    threads = default_threads() if threads is None else threads

    def snapshot() -> _Sums:
        return _Sums(sums.num.copy(), sums.den.copy(), sums.visits)

    first_view = snapshot() if previous is None else _Sums(previous.num.copy(), previous.den.copy(), sums.visits)
    if threads <= 1:
        previous = first_view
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

    in_flight = [submit(0, first_view)]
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


@dataclass(frozen=True)
class ControlConfig:
    """Everything a control run's result depends on (the thread count is not among it).

    ``seed`` is what :func:`mcrl._rng.spawn_streams` takes; ``max_steps``, ``backend`` and ``round_size`` are
    resolved (never None or ``"auto"``).
    """

    env_id: str
    env_options: dict
    method: str
    n_episodes: int
    seed: SeedLike
    gamma: float
    schedule: EpsilonSchedule
    max_steps: int
    backend: str
    n_streams: int
    round_size: int

    def to_dict(self) -> dict:
        schedule = {"kind": self.schedule.kind, "epsilon": self.schedule.epsilon, "scale": self.schedule.scale,
                    "floor": self.schedule.floor}
        return {"env_id": self.env_id, "env_options": dict(self.env_options), "method": self.method,
                "n_episodes": self.n_episodes, "seed": self.seed, "gamma": self.gamma, "schedule": schedule,
                "max_steps": self.max_steps, "backend": self.backend, "n_streams": self.n_streams,
                "round_size": self.round_size}

    @classmethod
    def from_dict(cls, d: dict) -> ControlConfig:
        return cls(d["env_id"], dict(d["env_options"]), d["method"], int(d["n_episodes"]), d["seed"],
                   float(d["gamma"]), EpsilonSchedule(**d["schedule"]), int(d["max_steps"]), d["backend"],
                   int(d["n_streams"]), int(d["round_size"]))

    def rounds(self) -> list[tuple[list[int], list[int]]]:
        return round_plan(self.n_episodes, self.n_streams, self.round_size)


def control_config(env: Environment, method: str, n_episodes: int, *, schedule: EpsilonSchedule, seed: SeedLike,
                   gamma: float, max_steps: int | None, backend: str, n_streams: int,
                   round_size: int | None) -> ControlConfig:
    """The checked, resolved configuration of a run; McrlInputError naming the first bad option."""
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
    return ControlConfig(env.id, dict(env.options), method, n_episodes, seed, gamma, schedule, max_steps,
                         resolve_backend(env, backend), n_streams, round_size)


@dataclass
class RunState:
    """What a control run carries from one round boundary to the next: enough to continue it bit for bit.

    Attributes:
        sums: the sums after rounds ``0..next_round - 1``.
        previous: ``num, den`` after rounds ``0..next_round - 2``, the snapshot round ``next_round`` acts on (two
            rounds are in flight, see :func:`play_rounds`); its ``visits`` are unused.
        generator_states: per stream, ``[env, policy]`` ``bit_generator.state`` after the stream's last block.
        next_round, n_episodes_done, n_steps, n_truncated: progress and counters.
        curve_episodes, curve_return, curve_return_variance: the learning curve so far, one entry per round.
        seconds: wall time spent in rounds so far (over every resumed segment).
        length_histogram, longest_overflow: the episode lengths so far (:func:`length_bins`; empty before round
            0) and the longest episode in its overflow bin (0 if none).
        moment_snapshots, snapshot_episodes, snapshot_stride: the per-pair moments ``sums.moments()`` after the
            rounds kept (every ``snapshot_stride``-th, see :func:`keep_moment_snapshot`) and the episodes then.
    """

    sums: _Sums
    previous: _Sums
    generator_states: list[list[dict]]
    next_round: int = 0
    n_episodes_done: int = 0
    n_steps: int = 0
    n_truncated: int = 0
    curve_episodes: list[int] = field(default_factory=list)
    curve_return: list[float] = field(default_factory=list)
    curve_return_variance: list[float] = field(default_factory=list)
    seconds: float = 0.0
    length_histogram: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    longest_overflow: int = 0
    moment_snapshots: list[np.ndarray] = field(default_factory=list)
    snapshot_episodes: list[int] = field(default_factory=list)
    snapshot_stride: int = 1

    @classmethod
    def fresh(cls, n_obs: int, n_actions: int, streams: list[Stream]) -> RunState:
        return cls(_Sums.zeros(n_obs, n_actions), _Sums.zeros(n_obs, n_actions), generator_states(streams))


def generator_states(streams: list[Stream]) -> list[list[dict]]:
    """Each stream's ``[env, policy]`` generator state (JSON-able dicts)."""
    return [[s.env.bit_generator.state, s.policy.bit_generator.state] for s in streams]


@dataclass(frozen=True)
class RoundMetrics:
    """What one round did: ``episodes`` and ``seconds`` are cumulative, the rest are of the round's episodes.

    ``return_variance`` is the sample variance (``ddof=1``) of ``G_0``; ``epsilon`` is ``epsilon_k`` at the
    round's last episode (0 for exploring starts).
    """

    round: int
    episodes: int
    seconds: float
    mean_return: float
    return_variance: float
    mean_length: float
    n_truncated: int
    epsilon: float


RoundHook = Callable[[RoundMetrics, RunState], None]
"""Called after each round is merged, between rounds (the next round may already be running on other threads)."""


def learn(env: Environment, method: str, n_episodes: int, *, schedule: EpsilonSchedule, seed: SeedLike,
          gamma: float, max_steps: int | None, backend: str, n_streams: int, round_size: int | None,
          threads: int | None, progress: Callable[[int], None] | None = None, run_dir=None,
          checkpoint_every: int | None = None, on_round: RoundHook | None = None,
          command: str | None = None, tensorboard: bool = False) -> ControlResult:
    """Run a control method in rounds of stream blocks (see the module docstring).

    With ``run_dir`` the run is recorded there (:mod:`mcrl._run_records`: configuration, metrics per round,
    final tables, diagnostics) with a checkpoint at the first round boundary after every ``checkpoint_every``
    episodes and one at the end; :func:`mcrl._run_records.resume_control` continues it. ``tensorboard`` adds
    TensorBoard event files of the per-round metrics to the record.
    """
    env.require_stationary("the additive control learners")
    config = control_config(env, method, n_episodes, schedule=schedule, seed=seed, gamma=gamma,
                            max_steps=max_steps, backend=backend, n_streams=n_streams, round_size=round_size)
    if run_dir is None:
        if checkpoint_every is not None or tensorboard:
            raise McrlInputError("checkpoint_every and tensorboard need run_dir (where the record goes)")
        return continue_control(env, config, None, threads=threads, progress=progress, on_round=on_round)
    from mcrl._run_records import record_new_run

    return record_new_run(env, config, run_dir, checkpoint_every=checkpoint_every, threads=threads,
                          progress=progress, on_round=on_round, command=command, tensorboard=tensorboard)


def continue_control(env: Environment, config: ControlConfig, state: RunState | None, *, threads: int | None,
                     progress: Callable[[int], None] | None = None,
                     on_round: RoundHook | None = None) -> ControlResult:
    """Play the rounds of ``config`` from ``state`` (None: from the start) to the end; the run's result.

    ``state`` is updated in place round by round, so ``on_round`` sees (and may save) the state at each boundary.
    """
    algorithm = METHODS.index(config.method)
    if config.backend == "compiled":
        runner = compiled_block_runner(env, algorithm, config.schedule, config.gamma, config.max_steps)
    else:
        from mcrl._control_twin import gymnasium_block_runner

        runner = gymnasium_block_runner(env, algorithm, config.schedule, config.gamma, config.max_steps)
        threads = 1  # each block drives its own Gymnasium env through Python: no gain from threads
    streams = spawn_streams(config.seed, config.n_streams)
    if state is None:
        state = RunState.fresh(env.state_space.n, env.n_actions, streams)
    for stream, (env_state, policy_state) in zip(streams, state.generator_states, strict=True):
        stream.env.bit_generator.state = env_state
        stream.policy.bit_generator.state = policy_state
    rounds = config.rounds()[state.next_round:]
    segment_start, seconds_before = time.perf_counter(), state.seconds
    for counts, parts in play_rounds(recording_generator_states(runner), state.sums, streams, rounds, threads,
                                     state.previous):
        metrics = merge_round(state, counts, parts, config.schedule)
        state.seconds = seconds_before + time.perf_counter() - segment_start
        if on_round is not None:
            on_round(dataclasses.replace(metrics, seconds=state.seconds), state)
        if progress is not None:
            progress(sum(counts))
    return control_result(env, config, state)


def recording_generator_states(runner: BlockRunner) -> BlockRunner:
    """``runner`` returning ``(part, [env state, policy state])``: the stream's generators right after its block
    (a stream's next block waits for this one, so nothing draws from them in between)."""
    def run(sums: _Sums, stream: Stream, n_episodes: int, first_episode: int) -> tuple:
        part = runner(sums, stream, n_episodes, first_episode)
        return part, [stream.env.bit_generator.state, stream.policy.bit_generator.state]

    return run


def merge_round(state: RunState, counts: list[int], parts: list, schedule: EpsilonSchedule) -> RoundMetrics:
    """Add one round's increments to ``state`` in block order; the round's metrics (seconds left at 0)."""
    state.previous = _Sums(state.sums.num.copy(), state.sums.den.copy(), state.sums.visits)
    played = [j for j, count in enumerate(counts) if count]
    n, sum_g, sum_g2, steps, truncated = sum(counts), 0.0, 0.0, 0, 0
    for j, ((dnum, dden, dvisits, sum_of_returns, n_steps, n_truncated, sum_of_squares, dsq, lengths,
             longest_overflow), states) in zip(played, parts, strict=True):
        state.sums.num += dnum
        state.sums.den += dden
        state.sums.visits += dvisits
        state.sums.sq += dsq
        if len(state.length_histogram) == 0:
            state.length_histogram = np.zeros(len(lengths), np.int64)
        state.length_histogram += lengths
        state.longest_overflow = max(state.longest_overflow, int(longest_overflow))
        state.generator_states[j] = states
        sum_g += float(sum_of_returns)
        sum_g2 += float(sum_of_squares)
        steps += int(n_steps)
        truncated += int(n_truncated)
    state.next_round += 1
    state.n_episodes_done += n
    state.n_steps += steps
    state.n_truncated += truncated
    state.curve_episodes.append(state.n_episodes_done)
    state.curve_return.append(sum_g / n)
    variance = max(sum_g2 - sum_g * sum_g / n, 0.0) / (n - 1) if n > 1 else float("nan")
    state.curve_return_variance.append(variance)
    keep_moment_snapshot(state)
    return RoundMetrics(state.next_round - 1, state.n_episodes_done, 0.0, sum_g / n, variance, steps / n,
                        truncated, float(schedule(state.n_episodes_done - 1)))


def keep_moment_snapshot(state: RunState) -> None:
    """After round ``k = state.next_round`` (rounds counted from 1), keep ``state.sums.moments()`` when ``k`` is a
    multiple of the stride; when :func:`snapshot_capacity` snapshots are kept, drop every other one (those at odd
    multiples of the stride) and double the stride. So the snapshots stay evenly spaced over the rounds done,
    between half the capacity and the capacity of them, whatever the run's length."""
    if state.next_round % state.snapshot_stride:
        return
    state.moment_snapshots.append(state.sums.moments())
    state.snapshot_episodes.append(state.n_episodes_done)
    if len(state.moment_snapshots) >= snapshot_capacity(*state.sums.num.shape):
        state.moment_snapshots = state.moment_snapshots[1::2]
        state.snapshot_episodes = state.snapshot_episodes[1::2]
        state.snapshot_stride *= 2


def moments_over_time(state: RunState) -> tuple[np.ndarray, np.ndarray]:
    """``(pair_return_moments [C, n_obs, n_actions, 3], checkpoint_episodes [C])``: the kept snapshots, and the
    moments at the end of the run when the last snapshot is older."""
    snapshots, episodes = list(state.moment_snapshots), list(state.snapshot_episodes)
    if not episodes or episodes[-1] != state.n_episodes_done:
        snapshots.append(state.sums.moments())
        episodes.append(state.n_episodes_done)
    return np.stack(snapshots), np.asarray(episodes, np.int64)


def control_result(env: Environment, config: ControlConfig, state: RunState) -> ControlResult:
    """The :class:`ControlResult` of a run whose rounds are all merged into ``state``."""
    q = state.sums.q()
    updated = state.sums.visits.sum(axis=1) > 0
    policy = deterministic_policy(env.state_space, np.argmax(np.nan_to_num(q, nan=-np.inf), axis=1), env.n_actions,
                                  f"{config.method} greedy", defined=updated)
    schedule = config.schedule
    settings = {"epsilon": schedule.epsilon, "schedule": schedule.kind, "schedule_scale": schedule.scale,
                "epsilon_floor": schedule.floor, "max_steps": config.max_steps, "n_streams": config.n_streams,
                "round_size": config.round_size, "backend": config.backend}
    return ControlResult(q, policy, state.sums.visits, np.asarray(state.curve_episodes, np.int64),
                         np.asarray(state.curve_return, np.float64), state.n_episodes_done, state.n_steps,
                         state.n_truncated, config.method, config.gamma, env.state_space, state.seconds, settings,
                         np.asarray(state.curve_return_variance, np.float64), state.length_histogram.copy(),
                         longest(state.length_histogram, state.longest_overflow), *moments_over_time(state),
                         state.sums.q_standard_error(weighted=config.method == "off-policy"))


def mc_exploring_starts(env: Environment, n_episodes: int, *, seed: SeedLike = 0, gamma: float = 1.0,
                        max_steps: int | None = None, backend: str = "auto", n_streams: int = DEFAULT_STREAMS,
                        round_size: int | None = None, threads: int | None = None,
                        progress: Callable[[int], None] | None = None, run_dir=None,
                        checkpoint_every: int | None = None, tensorboard: bool = False) -> ControlResult:
    """Monte Carlo ES (Sutton & Barto 5.3): exploring starts, greedy policy, first-visit sample averages.

    The greedy policy of a deterministic env can loop forever; such episodes are cut at ``max_steps`` and counted
    in ``n_truncated``. ``run_dir``, ``checkpoint_every``, ``tensorboard``: see :func:`learn`.
    """
    return learn(env, "es", n_episodes, schedule=EpsilonSchedule("constant", 0.0), seed=seed, gamma=gamma,
                 max_steps=max_steps, backend=backend, n_streams=n_streams, round_size=round_size, threads=threads,
                 progress=progress, run_dir=run_dir, checkpoint_every=checkpoint_every, tensorboard=tensorboard)


def mc_on_policy(env: Environment, n_episodes: int, *, schedule: EpsilonSchedule | None = None, seed: SeedLike = 0,
                 gamma: float = 1.0, max_steps: int | None = None, backend: str = "auto",
                 n_streams: int = DEFAULT_STREAMS, round_size: int | None = None, threads: int | None = None,
                 progress: Callable[[int], None] | None = None, run_dir=None,
                 checkpoint_every: int | None = None, tensorboard: bool = False) -> ControlResult:
    """On-policy first-visit MC control of epsilon-soft policies (Sutton & Barto 5.4); default epsilon 0.1.

    ``run_dir``, ``checkpoint_every``, ``tensorboard``: see :func:`learn`.
    """
    return learn(env, "on-policy", n_episodes, schedule=schedule or EpsilonSchedule(), seed=seed, gamma=gamma,
                 max_steps=max_steps, backend=backend, n_streams=n_streams, round_size=round_size, threads=threads,
                 progress=progress, run_dir=run_dir, checkpoint_every=checkpoint_every, tensorboard=tensorboard)


def mc_off_policy(env: Environment, n_episodes: int, *, schedule: EpsilonSchedule | None = None,
                  seed: SeedLike = 0, gamma: float = 1.0, max_steps: int | None = None, backend: str = "auto",
                  n_streams: int = DEFAULT_STREAMS, round_size: int | None = None, threads: int | None = None,
                  progress: Callable[[int], None] | None = None, run_dir=None,
                  checkpoint_every: int | None = None, tensorboard: bool = False) -> ControlResult:
    """Off-policy MC control with weighted importance sampling (Sutton & Barto 5.7).

    The behaviour policy is epsilon-greedy in the current ``Q`` with ``epsilon_k`` from ``schedule`` (default a
    constant 0.1; ``EpsilonSchedule("constant", 1.0)`` is the uniform random behaviour); the target is greedy in
    the ``Q`` each step was played with, so each backward trace stops at the first step that was not greedy when
    played (the module docstring says how this differs from the book's box). ``run_dir``, ``checkpoint_every``,
    ``tensorboard``: see :func:`learn`.
    """
    schedule = schedule or EpsilonSchedule()
    if schedule(0) <= 0.0:
        raise McrlInputError("off-policy control needs a soft behaviour policy: epsilon must be > 0")
    return learn(env, "off-policy", n_episodes, schedule=schedule, seed=seed, gamma=gamma, max_steps=max_steps,
                 backend=backend, n_streams=n_streams, round_size=round_size, threads=threads, progress=progress,
                 run_dir=run_dir, checkpoint_every=checkpoint_every, tensorboard=tensorboard)
