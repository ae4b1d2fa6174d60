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
states, the curve and counters): :mod:`mcrl.runs._checkpoints` saves it and :func:`continue_control` carries on from it
bit for bit (docs/run-records.md).
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Callable
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numba.extending import overload

from mcrl._core.buffers import N_STEPS, N_TRUNCATED, NEXT_EPISODE, PENDING_LENGTH, PENDING_STATE, run_growing
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import Stream
from mcrl._core.spaces import StateSpace, action_records, row_records, updated_states
from mcrl.control._schedules import EpsilonSchedule, epsilon_at
from mcrl.envs._base import Environment
from mcrl.envs._kernel_api import env_exploring_start, env_observe, env_reset, env_step, is_params_of
from mcrl.policies._tabular import TabularPolicy

METHODS = ("es", "on-policy", "off-policy")
EXPLORING_STARTS, ON_POLICY, OFF_POLICY = range(3)
PENDING_ACTION = 5  # progress[5]: the action chosen for the state of an episode that outgrew the buffers
MAX_LENGTH = 6  # progress[6]: the longest episode of the block in the overflow bin
SUM_OF_RETURNS, PENDING_RATIO, SUM_OF_SQUARES = 0, 1, 2  # totals[0..2]
EXACT_LENGTHS = 4096
"""Episode lengths counted exactly, one bin each, up to ``min(max_steps, 4096)``; longer ones share one overflow bin."""
SQUARES, SQUARED_WEIGHTS, CROSS_SUMS, SQUARED_SUMS, EPISODES = range(5)
N_SQUARES = 5
"""The last axis of the per-pair squares ``sq``: ``sum G^2`` (``sum W G^2`` off-policy) and, off-policy only, over
the episodes ``e`` that update the pair, of its per-episode sums ``b_e = sum W`` and ``a_e = sum W G`` (its visits
of one episode together): ``sum_e b_e^2``, ``sum_e a_e b_e``, ``sum_e a_e^2`` and the number of those episodes, the
clustered standard error's (:meth:`ReturnSums.q_standard_error`)."""
FIRST_BUFFER = 4096
"""Steps the per-episode buffers hold before they grow. Large enough that two threads' hot buffers never share a
cache line (small arrays come from a shared allocator cache and may sit side by side)."""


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
            returns: ``sqrt(s^2 / n)`` with ``s^2`` the sample variance of its returns; off-policy the sandwich
            of the weighted mean clustered by episode, ``sqrt(k / (k - 1) sum_e (a_e - Q b_e)^2) / sum W`` with
            ``a_e``, ``b_e`` the sums of ``W G`` and ``W`` of the pair's visits in episode ``e`` (``k`` such
            episodes; NaN below 2). NaN with fewer than 2 returns. Returns of a policy still changing are not
            identically distributed, so it measures noise, not distance to ``q*``.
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

    def to_dict(self) -> dict:
        """JSON-ready, with the keys of ``mcrl control --json`` (docs/cli.md) that do not depend on the command; the
        tables list only the states where some action was updated."""
        states = updated_states(self.visits)
        space = self.state_space
        document = {
            "method": self.method, "n_episodes": self.n_episodes, "seconds": self.seconds,
            "episodes_per_second": self.episodes_per_second,
            "policy": action_records(space, self.policy.greedy_actions(), states),
            "q": row_records(space, self.q, states, "values"),
            "visits": row_records(space, self.visits, states, "counts"),
            "n_steps": self.n_steps, "n_truncated": self.n_truncated,
            "settings": {"gamma": self.gamma, **self.settings},
        }
        if getattr(self, "q_standard_error", None) is not None:
            document["q_standard_error"] = row_records(space, self.q_standard_error, states, "standard_errors")
        return json_ready(document)

    @property
    def episodes_per_second(self) -> float:
        return self.n_episodes / self.seconds if self.seconds > 0 else float("inf")


NUM, DEN, DNUM, DDEN, EPISODE_WG, EPISODE_W = range(6)
N_TABLE_COLUMNS = 6
"""The last axis of a control kernel's per-pair table: the round's snapshot ``num``, ``den``, the block's increments,
and (off-policy) the current episode's ``a_e``, ``b_e`` of the pair so far."""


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
            n_actions = table.shape[1]
            g = 0.0
            w = 1.0
            for t in range(length - 1, -1, -1):
                g = r_t[t] + gamma * g
                if w > 0.0:
                    s, a = obs_t[t], a_t[t]
                    wg = w * g
                    table[s, a, DDEN] += w
                    table[s, a, DNUM] += wg
                    dsq[s, a, SQUARES] += wg * g
                    key = s * n_actions + a
                    if stamp[key] != episode_no:  # the pair's first visit of this episode
                        stamp[key] = episode_no
                        table[s, a, EPISODE_WG] = 0.0
                        table[s, a, EPISODE_W] = 0.0
                        dsq[s, a, EPISODES] += 1.0
                    x, y = table[s, a, EPISODE_WG], table[s, a, EPISODE_W]  # a_e, b_e before this visit
                    dsq[s, a, SQUARED_SUMS] += (2.0 * x + wg) * wg  # (a + wg)^2 - a^2
                    dsq[s, a, CROSS_SUMS] += x * w + y * wg + wg * w  # (a + wg)(b + w) - a b
                    dsq[s, a, SQUARED_WEIGHTS] += (2.0 * y + w) * w  # (b + w)^2 - b^2
                    table[s, a, EPISODE_WG] = x + wg
                    table[s, a, EPISODE_W] = y + w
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
    :func:`mcrl._core.buffers.run_growing`), True when done. ``totals[SUM_OF_RETURNS]`` sums the returns ``G_0`` and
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
class ReturnSums:
    """The additive state of a learner: ``Q = num / den``, per-pair update counts and, in ``sq``
    (``[n_obs, n_actions, 2]``, None in the snapshots blocks act on), the squares (:data:`SQUARES`,
    :data:`SQUARED_WEIGHTS`)."""

    num: np.ndarray
    den: np.ndarray
    visits: np.ndarray
    sq: np.ndarray | None = None

    @classmethod
    def zeros(cls, n_obs: int, n_actions: int) -> ReturnSums:
        return cls(np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions)), np.zeros((n_obs, n_actions), np.int64),
                   np.zeros((n_obs, n_actions, N_SQUARES)))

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
            if weighted:  # sum_e (a_e - Q b_e)^2 / (sum W)^2: the sandwich of the ratio, clustered by episode
                q = total / n
                residual = np.maximum(self.sq[:, :, SQUARED_SUMS] - 2.0 * q * self.sq[:, :, CROSS_SUMS]
                                      + q * q * self.sq[:, :, SQUARED_WEIGHTS], 0.0)
                k = self.sq[:, :, EPISODES]  # the clusters: episodes that updated the pair
                se = np.where(k >= 2, np.sqrt(residual * k / (k - 1.0)) / n, np.nan)
            else:
                se = np.sqrt(np.maximum(squares - total * total / n, 0.0) / (n - 1) / n)
        return np.where(self.visits >= 2, se, np.nan)


BlockRunner = Callable[[ReturnSums, Stream, int, int], tuple]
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

    def run(sums: ReturnSums, stream: Stream, n_episodes: int, first_episode: int) -> tuple:
        if id(stream) not in workspaces:
            workspaces[id(stream)] = [
                np.zeros((n_obs, n_actions, N_TABLE_COLUMNS)), np.full(n_obs * n_actions, -1, np.int64),
                [np.zeros(FIRST_BUFFER, dtype) for dtype in (np.int64, np.int64, np.float64, np.float64, np.bool_)],
            ]
        workspace = workspaces[id(stream)]
        table, stamp = workspace[0], workspace[1]
        table[:, :, NUM], table[:, :, DEN], table[:, :, DNUM:] = sums.num, sums.den, 0.0
        stamp[:] = -1
        dvisits, progress, totals = np.zeros((n_obs, n_actions), np.int64), np.zeros(8, np.int64), np.zeros(8)
        dsq, lengths = np.zeros((n_obs, n_actions, N_SQUARES)), np.zeros(length_bins(max_steps), np.int64)
        workspace[2] = run_growing(
            lambda b: control_block_kernel(env.kernel_params, method, table, n_episodes, first_episode, kind, epsilon,
                                           scale, floor, gamma, max_steps, stream.env, stream.policy, dvisits, dsq,
                                           lengths, stamp, *b, progress, totals),
            workspace[2], max_steps)
        return (table[:, :, DNUM].copy(), table[:, :, DDEN].copy(), dvisits, totals[SUM_OF_RETURNS],
                progress[N_STEPS], progress[N_TRUNCATED], totals[SUM_OF_SQUARES], dsq, lengths,
                int(progress[MAX_LENGTH]))

    return run


