"""Monte Carlo prediction: estimate ``v_pi`` or ``q_pi`` by averaging observed returns (Sutton & Barto 5.1).

First-visit MC averages ``G_t`` over the first visit of each state (or state-action pair) in each episode;
every-visit MC over all visits. With a constant step size ``alpha`` the estimate is updated as
``V(S_t) <- V(S_t) + alpha * (G_t - V(S_t))`` (eq. 6.1's constant-alpha MC) after the episode, in time order
``t = 0, 1, ..., T - 1`` as in gradient MC's box (S&B 9.3), whose one-hot case this is: of two visits to a state in
one episode the later weighs more, as later episodes do.

Standard errors treat the *episode* as the independent unit, since every-visit returns within one episode are
correlated. For a key ``x`` let ``S_e`` be the sum of the returns counted in episode ``e`` and ``N_e`` their number;
the estimate is the ratio ``v = sum_e S_e / sum_e N_e`` and its standard error (delta method, clustered by episode)

    se(v) = sqrt(k / (k - 1) * sum_e (S_e - v N_e)^2) / sum_e N_e

over the ``k`` episodes that visit ``x``. For first-visit MC (``N_e = 1``) this is the usual ``s / sqrt(k)``.

For constant ``alpha`` the estimate after ``n`` counted returns is the weighted sum ``sum_j alpha (1 - alpha)^(n - j)
G_j`` (plus ``(1 - alpha)^n`` of the initial 0), and an episode's returns, counted one after the other, weigh
``alpha (1 - alpha)^(n - end_e) C_e`` with ``C_e = sum_i (1 - alpha)^(m_e - 1 - i) G_{e,i}`` over its ``m_e``
counted returns. With episodes independent and alike, clustered by episode as above,

    se(v)^2 = alpha^2 D sum_e (C_e - g B_e)^2 / (k - 1),   D = sum_e (1 - alpha)^(2 (n - end_e)),

``B_e`` the ``C_e`` of returns all 1 and ``g = sum_e S_e / sum_e N_e`` the mean counted return. For first-visit MC
(``m_e = 1``) this tends to the steady-state ``sqrt(alpha / (2 - alpha)) * s``; for every-visit MC it keeps that
an episode's visits move the estimate together (by about ``1 - (1 - alpha)^m_e`` when their returns are alike, as in
a random walk), which treating each return as independent understated 2-4 times.
"""

from __future__ import annotations

import time
from collections import namedtuple
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np
from numba.extending import overload

from mcrl._core.buffers import (
    N_STEPS,
    N_TRUNCATED,
    NEXT_EPISODE,
    PENDING_LENGTH,
    PENDING_STATE,
    new_progress,
    run_growing,
)
from mcrl._core.checks import check_gamma, check_optional_positive_int, check_positive_int
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import DEFAULT_STREAMS, SeedLike, Stream, spawn_streams
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import normal_interval
from mcrl._core.threads import run_blocks, split_evenly
from mcrl.envs._base import Environment, check_max_steps, check_policy_fits, resolve_backend
from mcrl.envs._kernel_api import env_observe, env_reset, env_step, is_params_of
from mcrl.envs._rollouts import simulate
from mcrl.episodes._batch import EpisodeBatch
from mcrl.policies._sampling import inverse_cdf_action, policy_tables
from mcrl.policies._tabular import TabularPolicy

METHODS = ("first-visit", "every-visit")
FIRST_BUFFER = 4096
"""Steps the episode buffers hold before they grow (large, so two threads' buffers never share a cache line)."""
TARGETS = ("v", "q")

# Columns of the per-key accumulator: episodes visiting, sum S_e, sum N_e, sum S_e^2, sum N_e^2, sum S_e N_e,
# and the sum of squared counted returns.
K, S, N, SS, NN, SN, GG = range(7)
N_ACCUMULATORS = 7
# Columns of the constant-step accumulator: sum C_e^2, sum C_e B_e, sum B_e^2 and D (module docstring).
CC, CB, BB, D = range(4)
N_CONSTANT_STEP_ACCUMULATORS = 4


@dataclass(frozen=True, eq=False)
class PredictionResult:
    """Monte Carlo estimates of ``v_pi`` (shape ``[n_states]``) or ``q_pi`` (``[n_states, n_actions]``).

    Attributes:
        values: the estimates; NaN where a state (pair) was never counted.
        standard_error: per-entry standard error (see the module docstring); NaN with fewer than 2 episodes.
        visits: how many returns were counted per entry.
        episodes_visiting: how many episodes counted at least one return per entry.
        n_episodes, n_steps: the size of the data.
        n_truncated: episodes cut by the step limit (their returns are partial and still counted).
        method, target, gamma, step_size: the settings (``step_size`` None for sample averages).
        state_space: the observation space of the rows.
        seconds: wall time of the estimation (including simulation when it was simulated).
    """

    values: np.ndarray
    standard_error: np.ndarray
    visits: np.ndarray
    episodes_visiting: np.ndarray
    n_episodes: int
    n_steps: int
    n_truncated: int
    method: str
    target: str
    gamma: float
    step_size: float | None
    state_space: StateSpace
    seconds: float = 0.0

    def confidence_interval(self, confidence_level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Normal-approximation interval ``values -/+ z * standard_error`` per entry."""
        return normal_interval(self.values, self.standard_error, confidence_level)

    def to_dict(self) -> dict:
        """JSON-ready, with the keys of ``mcrl predict --json`` (docs/cli.md) that do not depend on the command."""
        return json_ready({
            "method": self.method, "target": self.target, "gamma": self.gamma, "step_size": self.step_size,
            "n_episodes": self.n_episodes, "seconds": self.seconds,
            "episodes_per_second": self.n_episodes / self.seconds if self.seconds > 0 else None,
            "n_steps": self.n_steps, "n_truncated": self.n_truncated, "values": value_records(self),
        })


@nb.njit(cache=True, inline="always")
def accumulate_episode(key, reward, first_flag, lo, hi, gamma, first_visit, episode_no, stamp, s_e, n_e,
                       touched, acc):
    """Count the returns of the episode in rows ``lo:hi`` into the per-key accumulators ``acc``; set
    ``first_flag[lo:hi]`` to whether each row is its key's first visit in the episode."""
    n_touched = 0
    for k in range(lo, hi):
        x = key[k]
        if stamp[x] != episode_no:
            stamp[x] = episode_no
            first_flag[k] = True
            touched[n_touched] = x
            n_touched += 1
            s_e[x] = 0.0
            n_e[x] = 0.0
        else:
            first_flag[k] = False
    g = 0.0
    for k in range(hi - 1, lo - 1, -1):
        g = reward[k] + gamma * g
        if first_visit and not first_flag[k]:
            continue
        x = key[k]
        s_e[x] += g
        n_e[x] += 1.0
        acc[x, 6] += g * g
    for j in range(n_touched):
        x = touched[j]
        acc[x, 0] += 1.0
        acc[x, 1] += s_e[x]
        acc[x, 2] += n_e[x]
        acc[x, 3] += s_e[x] * s_e[x]
        acc[x, 4] += n_e[x] * n_e[x]
        acc[x, 5] += s_e[x] * n_e[x]


@nb.njit(cache=True, inline="always")
def constant_step_episode(key, reward, first_flag, returns, lo, hi, gamma, first_visit, v, alpha, c_e, b_e,
                          steady):
    """``v[S_t] += alpha * (G_t - v[S_t])`` for the counted steps of the episode in rows ``lo:hi``, in time order
    (``returns`` a buffer for its ``G_t``; ``first_flag`` as :func:`accumulate_episode` left it), and the
    episode's ``C_e``, ``B_e`` and each key's ``D`` added to ``steady`` (``[n_keys, 4]``, columns ``CC, CB, BB,
    D``; ``c_e``, ``b_e``: zeroed scratch ``[n_keys]``, left zeroed)."""
    g = 0.0
    for k in range(hi - 1, lo - 1, -1):
        g = reward[k] + gamma * g
        returns[k] = g
    decay = 1.0 - alpha
    for k in range(lo, hi):
        if first_visit and not first_flag[k]:
            continue
        x = key[k]
        v[x] += alpha * (returns[k] - v[x])
        c_e[x] = decay * c_e[x] + returns[k]
        b_e[x] = decay * b_e[x] + 1.0
        steady[x, 3] *= decay * decay
    for k in range(lo, hi):
        x = key[k]
        if b_e[x] > 0.0:
            steady[x, 0] += c_e[x] * c_e[x]
            steady[x, 1] += c_e[x] * b_e[x]
            steady[x, 2] += b_e[x] * b_e[x]
            steady[x, 3] += 1.0
            c_e[x] = 0.0
            b_e[x] = 0.0


@nb.njit(cache=True, inline="always")
def accumulate_first_visits(key, reward, first_flag, lo, hi, gamma, episode_no, stamp, acc):
    """:func:`accumulate_episode` for first-visit sample averages: one return per key and episode, so the
    per-episode sums are the return itself (``S_e = G``, ``N_e = 1``). Only the columns K, S and SS are summed;
    :func:`complete_first_visit_sums` fills in the others (N = NN = K, SN = S, GG = SS)."""
    for k in range(lo, hi):
        x = key[k]
        first_flag[k] = stamp[x] != episode_no
        stamp[x] = episode_no
    g = 0.0
    for k in range(hi - 1, lo - 1, -1):
        g = reward[k] + gamma * g
        if first_flag[k]:
            x = key[k]
            acc[x, 0] += 1.0
            acc[x, 1] += g
            acc[x, 3] += g * g


@nb.njit(cache=True, nogil=True)
def accumulate_batch_kernel(key, reward, offsets, n_keys, gamma, first_visit, alpha):
    """Accumulators ``[n_keys, 7]``, and with a constant step (``alpha > 0``) the values ``[n_keys]`` and the
    constant-step accumulators ``[n_keys, 4]`` (else empty), over every episode of a batch."""
    acc = np.zeros((n_keys, N_ACCUMULATORS), np.float64)
    v = np.zeros(n_keys, np.float64)
    stamp = np.full(n_keys, -1, np.int64)
    s_e = np.zeros(n_keys, np.float64)
    n_e = np.zeros(n_keys, np.float64)
    touched = np.empty(n_keys, np.int64)
    first_flag = np.empty(len(key), np.bool_)
    returns = np.empty(len(key) if alpha > 0.0 else 0, np.float64)
    n_constant = n_keys if alpha > 0.0 else 0
    steady = np.zeros((n_constant, N_CONSTANT_STEP_ACCUMULATORS), np.float64)
    c_e = np.zeros(n_constant, np.float64)
    b_e = np.zeros(n_constant, np.float64)
    for i in range(len(offsets) - 1):
        accumulate_episode(key, reward, first_flag, offsets[i], offsets[i + 1], gamma, first_visit, i, stamp,
                           s_e, n_e, touched, acc)
        if alpha > 0.0:
            constant_step_episode(key, reward, first_flag, returns, offsets[i], offsets[i + 1], gamma, first_visit,
                                  v, alpha, c_e, b_e, steady)
    return acc, v, steady


FirstVisits = namedtuple("FirstVisits", ["first_visit"])
EveryVisit = namedtuple("EveryVisit", ["first_visit"])
"""How a fused kernel counts returns. The kernel is compiled once per type, so the choice costs nothing per step."""


def count_returns(counting, key, reward, first_flag, length, gamma, episode_no, stamp, s_e, n_e, touched,
                  acc):  # pragma: no cover - numba overloads replace it
    raise NotImplementedError("count_returns is only callable from numba kernels")


@overload(count_returns, inline="always")
def _count_returns(counting, key, reward, first_flag, length, gamma, episode_no, stamp, s_e, n_e, touched, acc):
    if is_params_of(counting, FirstVisits):
        def first_visits(counting, key, reward, first_flag, length, gamma, episode_no, stamp, s_e, n_e, touched,
                         acc):
            accumulate_first_visits(key, reward, first_flag, 0, length, gamma, episode_no, stamp, acc)
        return first_visits
    if is_params_of(counting, EveryVisit):
        def every_visit(counting, key, reward, first_flag, length, gamma, episode_no, stamp, s_e, n_e, touched,
                        acc):
            accumulate_episode(key, reward, first_flag, 0, length, gamma, False, episode_no, stamp, s_e, n_e,
                               touched, acc)
        return every_visit


@nb.njit(cache=True, nogil=True)
def predict_env_kernel(params, cum_policy, deterministic_action, n_episodes, max_steps, gamma, counting,
                       q_actions, env_gen, policy_gen, acc, stamp, s_e, n_e, touched, key, reward, first_flag,
                       progress):
    """Simulate episodes of a policy on a compiled env and add their returns to ``acc`` without storing them.

    Draws random numbers in exactly the order of :func:`mcrl.envs._rollouts.simulate_kernel`, so it gives the same
    accumulators as simulating and then calling :func:`accumulate_batch_kernel`. ``q_actions`` is 0 for ``v``
    (keys are states) or the number of actions for ``q`` (keys are ``s * n_actions + a``). ``key``, ``reward``
    and ``first_flag`` hold the current episode; returns False when an episode outgrew them (call again with
    larger buffers holding the same contents, see :func:`mcrl._core.buffers.run_growing`), True when done.
    """
    capacity = len(key)
    n_steps = 0
    n_truncated = 0
    for i in range(progress[NEXT_EPISODE], n_episodes):
        if progress[PENDING_LENGTH] > 0:
            s = progress[PENDING_STATE]
            length = progress[PENDING_LENGTH]
            progress[PENDING_LENGTH] = 0
        else:
            s = env_reset(params, env_gen)
            length = 0
        # One way out of the step loop (a second one halves the speed of the compiled loop): a full buffer returns.
        while True:
            if length == capacity:
                progress[NEXT_EPISODE] = i
                progress[PENDING_STATE] = s
                progress[PENDING_LENGTH] = length
                progress[N_STEPS] += n_steps
                progress[N_TRUNCATED] += n_truncated
                return False
            obs = env_observe(params, s)
            a = deterministic_action[obs]  # one-hot rows draw nothing from the policy stream
            if a < 0:
                a = inverse_cdf_action(cum_policy, obs, policy_gen.random())
            s, r, done = env_step(params, s, a, env_gen)
            key[length] = obs if q_actions == 0 else obs * q_actions + a
            reward[length] = r
            length += 1
            if done or length == max_steps:
                break
        n_truncated += not done
        n_steps += length
        count_returns(counting, key, reward, first_flag, length, gamma, i, stamp, s_e, n_e, touched, acc)
    progress[NEXT_EPISODE] = n_episodes
    progress[N_STEPS] += n_steps
    progress[N_TRUNCATED] += n_truncated
    return True


def complete_first_visit_sums(acc: np.ndarray) -> np.ndarray:
    """The full accumulator columns from the K, S and SS that :func:`accumulate_first_visits` sums."""
    acc[:, N], acc[:, NN], acc[:, SN], acc[:, GG] = acc[:, K], acc[:, K], acc[:, S], acc[:, SS]
    return acc


def check_prediction_options(method: str, target: str, gamma: float, step_size: float | None) -> None:
    if method not in METHODS:
        raise McrlInputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if target not in TARGETS:
        raise McrlInputError(f"target must be 'v' or 'q', got {target!r}")
    check_gamma(gamma)
    if step_size is not None and not 0.0 < step_size <= 1.0:
        raise McrlInputError(f"step size must be in (0, 1], got {step_size}")


def result_from_accumulators(acc: np.ndarray, v_const: np.ndarray | None, steady: np.ndarray | None,
                             shape: tuple[int, ...], *,
                             n_episodes: int, n_steps: int, n_truncated: int, method: str, target: str,
                             gamma: float, step_size: float | None, state_space: StateSpace,
                             seconds: float) -> PredictionResult:
    """Turn per-key sums into estimates and standard errors (equations in the module docstring)."""
    k, sum_s, sum_n = acc[:, K], acc[:, S], acc[:, N]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sum_s / sum_n
        if step_size is None:
            residual = np.maximum(acc[:, SS] - 2.0 * mean * acc[:, SN] + mean * mean * acc[:, NN], 0.0)
            se = np.sqrt(k / (k - 1.0) * residual) / sum_n
            values = mean
        else:
            residual = np.maximum(steady[:, CC] - 2.0 * mean * steady[:, CB] + mean * mean * steady[:, BB], 0.0)
            se = step_size * np.sqrt(steady[:, D] * residual / (k - 1.0))
            values = np.where(sum_n > 0, v_const, np.nan)
    se = np.where(k >= 2, se, np.nan)
    return PredictionResult(
        values.reshape(shape), se.reshape(shape), sum_n.astype(np.int64).reshape(shape),
        k.astype(np.int64).reshape(shape), n_episodes, n_steps, n_truncated, method, target, gamma, step_size,
        state_space, seconds,
    )


def predict(batch: EpisodeBatch, *, method: str = "first-visit", target: str = "v", gamma: float = 1.0,
            step_size: float | None = None) -> PredictionResult:
    """Monte Carlo prediction from a batch of episodes (simulated or loaded from a log).

    Args:
        batch: the episodes, generated by the policy being evaluated (on-policy).
        method: ``"first-visit"`` or ``"every-visit"``.
        target: ``"v"`` for state values, ``"q"`` for action values.
        gamma: discount in [0, 1] (1 is the textbook's episodic setting).
        step_size: None for sample averages, or a constant ``alpha`` in (0, 1].
    """
    check_prediction_options(method, target, gamma, step_size)
    start_numba()
    start = time.perf_counter()
    n_obs = batch.state_space.n
    key = batch.state if target == "v" else batch.state * batch.n_actions + batch.action
    n_keys = n_obs if target == "v" else n_obs * batch.n_actions
    acc, v_const, steady = accumulate_batch_kernel(key, batch.reward, batch.offsets, n_keys, float(gamma),
                                                   method == "first-visit",
                                                   0.0 if step_size is None else float(step_size))
    shape = (n_obs,) if target == "v" else (n_obs, batch.n_actions)
    return result_from_accumulators(
        acc, v_const, steady, shape, n_episodes=batch.n_episodes, n_steps=batch.n_steps, n_truncated=batch.n_truncated,
        method=method, target=target, gamma=float(gamma), step_size=step_size, state_space=batch.state_space,
        seconds=time.perf_counter() - start,
    )


def predict_policy(env: Environment, policy: TabularPolicy, n_episodes: int, *, method: str = "first-visit",
                   target: str = "v", gamma: float = 1.0, step_size: float | None = None, seed: SeedLike = 0,
                   max_steps: int | None = None, backend: str = "auto", n_streams: int = DEFAULT_STREAMS,
                   threads: int | None = None) -> PredictionResult:
    """Simulate ``n_episodes`` of ``policy`` on ``env`` and estimate its values.

    On a compiled environment with sample averages, simulation and estimation are fused in one kernel per stream
    block (nothing is stored). It draws the same random numbers as ``predict(simulate(...))`` with the same seed
    and streams, so the two agree exactly with one stream and up to float summation order with several.
    A constant ``step_size`` depends on the order of all episodes, so it runs as one stream.

    Args:
        env: a finite :class:`~mcrl.Environment`.
        policy: a :class:`~mcrl.TabularPolicy` over ``env``'s states and actions (``mcrl.uniform_policy``,
            ``mcrl.blackjack_threshold_policy``, a policy file).
        n_episodes: episodes to simulate (>= 1).
        method: ``"first-visit"`` or ``"every-visit"`` (Sutton & Barto 5.1).
        target: ``"v"`` (state values) or ``"q"`` (action values).
        gamma: discount factor in [0, 1].
        step_size: a constant step size alpha in (0, 1] instead of sample averages (None).
        seed: an int >= 0, a ``SeedSequence`` or None; same seed, same bits, whatever ``threads``.
        max_steps, backend, n_streams, threads: the step limit (None: the env's), the simulator (``"auto"``,
            ``"compiled"``, ``"gymnasium"``), the independent random streams (results depend on it), the worker
            threads (results do not).

    Returns:
        :class:`~mcrl.prediction._tabular.PredictionResult`: ``values`` ``[n_states]`` (or ``[n_states,
        n_actions]`` for ``"q"``; NaN where never visited), ``visits``, ``standard_error`` (clustered by episode),
        counts and ``seconds``.
    """
    check_policy_fits(policy, env)
    env.require_stationary("prediction")
    check_prediction_options(method, target, gamma, step_size)
    n_episodes = check_positive_int(n_episodes, "episodes")
    max_steps = check_max_steps(max_steps, env)
    n_streams = check_positive_int(n_streams, "n_streams")
    threads = check_optional_positive_int(threads, "threads")
    if step_size is not None:
        n_streams = 1
    if resolve_backend(env, backend) != "compiled" or step_size is not None:
        start_numba()
        start = time.perf_counter()
        batch = simulate(env, policy, n_episodes, seed=seed, max_steps=max_steps, backend=backend,
                         n_streams=n_streams, threads=threads)
        result = predict(batch, method=method, target=target, gamma=gamma, step_size=step_size)
        return _with_seconds(result, time.perf_counter() - start)
    start_numba()
    start = time.perf_counter()
    n_streams = min(n_streams, n_episodes)
    cum_policy, deterministic_action = policy_tables(policy)
    q_actions = 0 if target == "v" else env.n_actions

    n_keys = env.state_space.n * (1 if target == "v" else env.n_actions)

    def block(job: tuple[Stream, int]):
        stream, count = job
        acc, progress = np.zeros((n_keys, N_ACCUMULATORS)), new_progress()
        scratch = (np.full(n_keys, -1, np.int64), np.zeros(n_keys), np.zeros(n_keys), np.zeros(n_keys, np.int64))
        run_growing(
            lambda buffers: predict_env_kernel(
                env.kernel_params, cum_policy, deterministic_action, count, max_steps, float(gamma),
                FirstVisits(True) if method == "first-visit" else EveryVisit(False), q_actions, stream.env,
                stream.policy, acc, *scratch, *buffers, progress),
            [np.zeros(FIRST_BUFFER, np.int64), np.zeros(FIRST_BUFFER), np.zeros(FIRST_BUFFER, np.bool_)], max_steps)
        return acc, progress[N_STEPS], progress[N_TRUNCATED]

    jobs = list(zip(spawn_streams(seed, n_streams), split_evenly(n_episodes, n_streams), strict=True))
    parts = run_blocks(block, jobs, threads)
    acc = parts[0][0].copy()
    for part in parts[1:]:
        acc += part[0]
    if method == "first-visit":
        complete_first_visit_sums(acc)
    shape = (env.state_space.n,) if target == "v" else (env.state_space.n, env.n_actions)
    visited = (acc[:, K] > 0).reshape(shape)
    policy.require_defined(np.flatnonzero(visited if target == "v" else visited.any(axis=1)),
                           f" (visited while simulating {env.id})")
    return result_from_accumulators(
        acc, None, None, shape, n_episodes=n_episodes, n_steps=sum(p[1] for p in parts),
        n_truncated=sum(p[2] for p in parts), method=method, target=target, gamma=float(gamma), step_size=None,
        state_space=env.state_space, seconds=time.perf_counter() - start,
    )


def _with_seconds(result: PredictionResult, seconds: float) -> PredictionResult:
    from dataclasses import replace

    return replace(result, seconds=seconds)


def accumulate_batch_reference(key: np.ndarray, reward: np.ndarray, offsets: np.ndarray, n_keys: int, gamma: float,
                               first_visit: bool, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python twin of :func:`accumulate_batch_kernel` (used by the tests)."""
    acc = np.zeros((n_keys, N_ACCUMULATORS))
    v = np.zeros(n_keys)
    steady = np.zeros((n_keys if alpha > 0.0 else 0, N_CONSTANT_STEP_ACCUMULATORS))
    for i in range(len(offsets) - 1):
        rows = range(offsets[i], offsets[i + 1])
        first_row = {}
        for k in rows:
            first_row.setdefault(int(key[k]), k)
        s_e, n_e, g, returns = {}, {}, 0.0, {}
        for k in reversed(rows):
            g = reward[k] + gamma * g
            returns[k] = g
            x = int(key[k])
            if first_visit and first_row[x] != k:
                continue
            s_e[x] = s_e.get(x, 0.0) + g
            n_e[x] = n_e.get(x, 0.0) + 1.0
            acc[x, GG] += g * g
        if alpha > 0.0:
            counted = [k for k in rows if not first_visit or first_row[int(key[k])] == k]
            for k in counted:
                x = int(key[k])
                v[x] += alpha * (returns[k] - v[x])
            for x in first_row:  # C_e, B_e: the episode's returns of x weighted as its last one will be
                mine = [k for k in counted if int(key[k]) == x]
                c = sum((1 - alpha) ** (len(mine) - 1 - i) * returns[k] for i, k in enumerate(mine))
                b = sum((1 - alpha) ** (len(mine) - 1 - i) for i in range(len(mine)))
                steady[x, D] = steady[x, D] * (1 - alpha) ** (2 * len(mine)) + 1.0
                steady[x, [CC, CB, BB]] += [c * c, c * b, b * b]
        for x in first_row:
            acc[x] += [1.0, s_e[x], n_e[x], s_e[x] ** 2, n_e[x] ** 2, s_e[x] * n_e[x], 0.0]
    return acc, v, steady


def value_records(result) -> list[dict[str, Any]]:
    """``[{"state", ("action",) "value", "standard_error", "visits"}]`` for every counted entry."""
    space = result.state_space
    records = []
    for index in np.argwhere(result.visits > 0):
        entry: dict[str, Any] = {"state": space.to_json(int(index[0]))}
        if result.target == "q":
            entry["action"] = int(index[1])
        key = tuple(index)
        entry |= {
            "value": result.values[key],
            "standard_error": result.standard_error[key],
            "visits": result.visits[key],
        }
        records.append(entry)
    return records
