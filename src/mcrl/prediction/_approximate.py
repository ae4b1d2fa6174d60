"""Prediction with linear function approximation (Sutton & Barto chapter 9): gradient and least-squares Monte
Carlo, and n-step semi-gradient TD for the comparison.

The value of a state is linear in its features, ``v(s, w) = w . x(s)`` (eq. 9.8), so ``grad v(s, w) = x(s)``.
Episodes come from an :class:`~mcrl.EpisodeBatch` (simulated or logged) or are simulated inside the kernel on a
compiled environment (nothing stored); ``G_t`` is the return of step ``t`` (eq. 3.8 with discount ``gamma``).

* **Gradient Monte Carlo** (section 9.3, the box on p. 202): after each episode, for ``t = 0, 1, ..., T - 1``,

      w <- w + alpha [G_t - v(S_t, w)] x(S_t)

  on every step (every-visit, the book's box) or on the first visit of each state in the episode (first-visit).
  With every-visit updates it is stochastic gradient descent on ``VE(w) = sum_s mu(s) [v_pi(s) - v(s, w)]^2``
  (eq. 9.1), ``mu`` the on-policy distribution (eq. 9.3); with a small constant ``alpha`` it settles near its
  minimiser, the ``mu``-weighted projection of ``v_pi`` onto the features (:func:`mcrl.exact.value_projection`).

* **Least-squares Monte Carlo**: the exact minimiser of ``sum_t [G_t - x(S_t) . w]^2 + ridge |w|^2`` over the
  counted steps, ``w = A^+ b`` with ``A = X'X + ridge I`` and ``b = X'G`` (``A^+`` the pseudo-inverse: the
  minimum-norm solution when features are collinear or never seen). The sums are accumulated per table state
  (per cell, below): ``X'X = sum_s N_s x(s) x(s)'`` and ``X'G = sum_s S_s x(s)``, with ``N_s`` the counted visits
  of ``s`` and ``S_s`` the sum of their returns, in constant memory whatever the number of episodes. Its standard
  errors treat the episode as the independent unit (the returns of one episode are correlated): with episode
  ``e``'s score ``u_e = sum_{t in e} x(S_t) [G_t - x(S_t) . w]`` the sandwich (cluster-robust) covariance is

      Cov(w) = K / (K - 1) A^+ (sum_e u_e u_e') A^+          (K episodes)

  and ``se v(s) = sqrt(x(s)' Cov(w) x(s))``. One pass suffices: ``u_e = X' r_e`` with
  ``r_e(s) = S_e(s) - N_e(s) v(s)`` (``S_e``, ``N_e`` the episode's per-state sums), so
  ``sum_e r_e r_e' = P_SS - P_SN D - D P_SN' + D P_NN D``, ``D = diag(v)``, from the three per-state-pair sums
  ``P_SS = sum_e S_e S_e'``, ``P_SN = sum_e S_e N_e'``, ``P_NN = sum_e N_e N_e'``. States with the same
  feature vector are summed as one *cell* (the 1000-state walk aggregated by 100 has 10 cells), so the pair sums
  take ``16 n_cells^2`` bytes per stream block, for at most ``MAX_CLUSTER_CELLS`` cells. When the cells are
  *disjoint* (each has one nonzero feature and no two share one: state aggregation, one-hot), ``A`` is diagonal,
  the standard errors need only the diagonal of ``Cov(w)``, and that needs only the diagonal pair sums
  (``a = b``): one sum per cell and visit instead of one per pair of cells an episode meets, whatever the size.

* **n-step semi-gradient TD** (eq. 7.2 and eq. 9.15 of section 9.4; ``n = 1`` is semi-gradient TD(0), the box on
  p. 203): for ``t = 0, 1, ..., T - 1``, in the order the online algorithm makes them,

      G_{t:t+n} = R_{t+1} + gamma R_{t+2} + ... + gamma^{n-1} R_{t+n} + gamma^n v(S_{t+n}, w)
      w <- w + alpha [G_{t:t+n} - v(S_t, w)] x(S_t)

  (no bootstrap term once ``t + n >= T``). The policy is fixed, so an episode does not depend on ``w`` and
  updating after it ends gives exactly the online algorithm's weights. With constant ``alpha`` TD(0) settles near
  the TD fixed point (eq. 9.12, :func:`mcrl.exact.td_fixed_point`), not the projection. An episode cut by the step
  limit is treated as ending there (the batch holds no state after the cut).

Features act through their table over states (:func:`mcrl.features.feature_table`): sparse kinds as int64
``[n_states, n_active]`` active indices (value 1 each), dense kinds as float64 ``[n_states, n_features]``.
"""

from __future__ import annotations

import time
from collections import namedtuple
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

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
from mcrl._core.checks import check_gamma, check_positive_int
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
from mcrl.episodes._returns import discounted_returns_reference
from mcrl.features._parse import parse_features
from mcrl.features._tables import feature_table, table_bounds
from mcrl.policies._sampling import inverse_cdf_action, policy_tables
from mcrl.policies._tabular import TabularPolicy

if TYPE_CHECKING:
    from scipy import sparse

ALGORITHMS = ("gradient-mc", "least-squares-mc", "semi-gradient-td")
METHODS = ("every-visit", "first-visit")
MAX_CLUSTER_CELLS = 2048
"""Least-squares MC's standard errors keep 4 sums per pair of distinct feature vectors (cells) per stream block,
``16 n_cells^2`` bytes (64 MB at this size); more cells need ``standard_errors=False``, unless the cells are
disjoint (aggregation, one-hot), which keep 4 sums per cell."""
MAX_SOLVED_FEATURES = 4096
"""Least-squares MC solves one equation per feature some counted step has (the others get weight 0): a dense
``[n, n]`` pseudo-inverse, at most this many (128 MB, about 20 s)."""
FIRST_BUFFER = 4096


# ---------------------------------------------------------------------------------------------------------------
# Feature rows as the kernels read them
# ---------------------------------------------------------------------------------------------------------------

SparseRows = namedtuple("SparseRows", ["active"])
"""Sparse features of the table states: ``active`` int64 ``[n_states, n_active]`` (each of value 1)."""
DenseRows = namedtuple("DenseRows", ["values"])
"""Dense features of the table states: ``values`` float64 ``[n_states, n_features]``."""


def row_value(rows, s, w):  # pragma: no cover - numba overloads replace it
    raise NotImplementedError("row_value is only callable from numba kernels")


def row_value_pair(rows, s, s2, w):  # pragma: no cover
    raise NotImplementedError("row_value_pair is only callable from numba kernels")


def row_add(rows, s, w, step):  # pragma: no cover
    raise NotImplementedError("row_add is only callable from numba kernels")


@overload(row_value, inline="always")
def _row_value(rows, s, w):
    """``x(s) . w``."""
    if is_params_of(rows, SparseRows):
        def sparse(rows, s, w):
            total = 0.0
            for j in range(rows.active.shape[1]):
                total += w[rows.active[s, j]]
            return total
        return sparse
    if is_params_of(rows, DenseRows):
        def dense(rows, s, w):
            total = 0.0
            for j in range(rows.values.shape[1]):
                total += rows.values[s, j] * w[j]
            return total
        return dense


@overload(row_value_pair, inline="always")
def _row_value_pair(rows, s, s2, w):
    """``(x(s) . w, x(s2) . w)``."""
    if is_params_of(rows, SparseRows):
        def sparse(rows, s, s2, w):
            first = 0.0
            second = 0.0
            for j in range(rows.active.shape[1]):
                first += w[rows.active[s, j]]
                second += w[rows.active[s2, j]]
            return first, second
        return sparse
    if is_params_of(rows, DenseRows):
        def dense(rows, s, s2, w):
            first = 0.0
            second = 0.0
            for j in range(rows.values.shape[1]):
                first += rows.values[s, j] * w[j]
                second += rows.values[s2, j] * w[j]
            return first, second
        return dense


@overload(row_add, inline="always")
def _row_add(rows, s, w, step):
    """``w <- w + step x(s)``."""
    if is_params_of(rows, SparseRows):
        def sparse(rows, s, w, step):
            for j in range(rows.active.shape[1]):
                w[rows.active[s, j]] += step
        return sparse
    if is_params_of(rows, DenseRows):
        def dense(rows, s, w, step):
            for j in range(rows.values.shape[1]):
                w[j] += step * rows.values[s, j]
        return dense


# ---------------------------------------------------------------------------------------------------------------
# Learners: what is done with each finished episode
# ---------------------------------------------------------------------------------------------------------------

GradientMC = namedtuple("GradientMC", ["rows", "w", "alpha", "gamma", "first_visit", "stamp"])
"""Gradient MC's state: feature rows, the weights (updated in place), ``alpha``, ``gamma``, first-visit or not, and
the per-state stamp of the last episode that visited (int64 ``[n_states]``, -1 at first)."""

SemiGradientTD = namedtuple("SemiGradientTD", ["rows", "w", "alpha", "gamma", "n"])
"""n-step semi-gradient TD's state: feature rows, the weights (updated in place), ``alpha``, ``gamma``, ``n``."""

LeastSquaresMC = namedtuple("LeastSquaresMC", ["gamma", "first_visit", "state_stamp", "cell", "n_cells", "stamp",
                                               "touched", "s_e", "n_e", "count", "total", "clustered", "pairs",
                                               "disjoint"])
"""Least-squares MC's sums over *cells*, the distinct feature vectors (``cell`` int64 ``[n_states]`` maps a state
to its cell; states with the same features are one cell, so aggregation by 100 has 10): per cell the counted
visits ``count`` (``N_c``) and their returns ``total`` (``S_c``); with ``clustered``, the per-pair sums of the
module docstring packed by :func:`pair_index` for ``a <= b``: ``pairs[p] = (sum S_a S_b, sum S_a N_b,
sum S_b N_a, sum N_a N_b)`` (float64 ``[n_cells (n_cells + 1) / 2, 4]``, else ``[0, 4]``); with ``disjoint``
cells only the pairs ``a = b``, row ``a`` of ``[n_cells, 4]``. ``stamp``,
``touched``, ``s_e``, ``n_e`` (``[n_cells]``) are per-episode scratch; ``state_stamp`` (``[n_states]``) finds the
first visits of states (not cells) for first-visit MC."""


@nb.njit(cache=True, inline="always")
def pair_index(a, b, n):
    """The row of the pair ``a <= b`` of ``n`` cells in the packed upper triangle (``numpy.triu_indices`` order)."""
    return a * n - (a * (a - 1)) // 2 + b - a


def learn_episode(learner, key, reward, scratch, flag, lo, hi, episode):  # pragma: no cover
    raise NotImplementedError("learn_episode is only callable from numba kernels")


@nb.njit(cache=True, inline="always")
def returns_into(reward, lo, hi, gamma, out):
    """``out[k] = G_k`` for the episode in rows ``lo:hi``."""
    g = 0.0
    for k in range(hi - 1, lo - 1, -1):
        g = reward[k] + gamma * g
        out[k] = g


@nb.njit(cache=True, inline="always")
def first_visits_into(key, lo, hi, stamp, episode, out):
    """``out[k]``: whether row ``k`` is the first visit of its state in the episode (``stamp`` marks the states
    seen in episode ``episode``)."""
    for k in range(lo, hi):
        x = key[k]
        out[k] = stamp[x] != episode
        stamp[x] = episode


@overload(learn_episode, inline="always")
def _learn_episode(learner, key, reward, scratch, flag, lo, hi, episode):
    if is_params_of(learner, GradientMC):
        def gradient_mc(learner, key, reward, scratch, flag, lo, hi, episode):
            returns_into(reward, lo, hi, learner.gamma, scratch)
            if learner.first_visit:
                first_visits_into(key, lo, hi, learner.stamp, episode, flag)
            for k in range(lo, hi):
                if learner.first_visit and not flag[k]:
                    continue
                s = key[k]
                error = scratch[k] - row_value(learner.rows, s, learner.w)
                row_add(learner.rows, s, learner.w, learner.alpha * error)
        return gradient_mc
    if is_params_of(learner, SemiGradientTD):
        def semi_gradient_td(learner, key, reward, scratch, flag, lo, hi, episode):
            n, gamma = learner.n, learner.gamma
            for k in range(lo, hi):
                end = min(k + n, hi)
                g = 0.0
                discount = 1.0
                for j in range(k, end):
                    g += discount * reward[j]
                    discount *= gamma
                # both values in one inlined call (two inlined row_value calls trip numba's IR checks); the
                # bootstrap one is of S_t itself when the episode ends within n steps, and unused
                s = key[k]
                value, bootstrap = row_value_pair(learner.rows, s, key[end if end < hi else k], learner.w)
                if end < hi:
                    g += discount * bootstrap
                error = g - value
                row_add(learner.rows, s, learner.w, learner.alpha * error)
        return semi_gradient_td
    if is_params_of(learner, LeastSquaresMC):
        def least_squares_mc(learner, key, reward, scratch, flag, lo, hi, episode):
            returns_into(reward, lo, hi, learner.gamma, scratch)
            if learner.first_visit:
                first_visits_into(key, lo, hi, learner.state_stamp, episode, flag)
            s_e, n_e, touched, stamp, cell = learner.s_e, learner.n_e, learner.touched, learner.stamp, learner.cell
            n_touched = 0
            for k in range(lo, hi):
                x = cell[key[k]]
                if stamp[x] != episode:
                    stamp[x] = episode
                    touched[n_touched] = x
                    n_touched += 1
                    s_e[x] = 0.0
                    n_e[x] = 0.0
                if flag[k] or not learner.first_visit:
                    s_e[x] += scratch[k]
                    n_e[x] += 1.0
            for a in range(n_touched):
                x = touched[a]
                learner.count[x] += n_e[x]
                learner.total[x] += s_e[x]
            if learner.clustered and learner.disjoint:
                for i in range(n_touched):
                    a = touched[i]
                    sa, na = s_e[a], n_e[a]
                    learner.pairs[a, 0] += sa * sa
                    learner.pairs[a, 1] += sa * na
                    learner.pairs[a, 2] += sa * na
                    learner.pairs[a, 3] += na * na
            elif learner.clustered:
                pairs, n_cells = learner.pairs, learner.n_cells
                touched[:n_touched].sort()  # rows of the triangle in order, columns increasing within a row
                for i in range(n_touched):
                    a = touched[i]
                    sa, na = s_e[a], n_e[a]
                    for j in range(i, n_touched):
                        b = touched[j]
                        sb, nb_ = s_e[b], n_e[b]
                        p = pair_index(a, b, n_cells)
                        pairs[p, 0] += sa * sb
                        pairs[p, 1] += sa * nb_
                        pairs[p, 2] += sb * na
                        pairs[p, 3] += na * nb_
        return least_squares_mc


@nb.njit(cache=True, nogil=True)
def learn_batch_kernel(key, reward, offsets, learner, scratch, flag):
    """Hand every episode of a batch (rows ``offsets[i]:offsets[i + 1]`` of ``key``, the state index, and
    ``reward``) to ``learner`` in order. ``scratch`` (float64) and ``flag`` (bool) are as long as ``key``."""
    for i in range(len(offsets) - 1):
        learn_episode(learner, key, reward, scratch, flag, offsets[i], offsets[i + 1], i)


@nb.njit(cache=True, nogil=True)
def learn_env_kernel(params, cum_policy, deterministic_action, n_episodes, max_steps, env_gen, policy_gen, learner,
                     key, reward, scratch, flag, progress):
    """Simulate episodes of a policy on a compiled env and hand each to ``learner`` as it ends (nothing stored).

    Draws random numbers in exactly the order of :func:`mcrl.envs._rollouts.simulate_kernel`, so it learns what
    :func:`learn_batch_kernel` learns from ``simulate`` with the same streams. ``key``, ``reward``, ``scratch``
    and ``flag`` hold the current episode; returns False when an episode outgrew them (call again with larger
    buffers holding the same contents, :func:`mcrl._core.buffers.run_growing`), True when done.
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
        while True:  # one way out of the step loop, as in simulate_kernel
            if length == capacity:
                progress[NEXT_EPISODE] = i
                progress[PENDING_STATE] = s
                progress[PENDING_LENGTH] = length
                progress[N_STEPS] += n_steps
                progress[N_TRUNCATED] += n_truncated
                return False
            obs = env_observe(params, s)
            a = deterministic_action[obs]
            if a < 0:
                a = inverse_cdf_action(cum_policy, obs, policy_gen.random())
            s, r, done = env_step(params, s, a, env_gen)
            key[length] = obs
            reward[length] = r
            length += 1
            if done or length == max_steps:
                break
        n_truncated += not done
        n_steps += length
        learn_episode(learner, key, reward, scratch, flag, 0, length, i)
    progress[NEXT_EPISODE] = n_episodes
    progress[N_STEPS] += n_steps
    progress[N_TRUNCATED] += n_truncated
    return True


# ---------------------------------------------------------------------------------------------------------------
# NumPy twins (dense features, one step at a time)
# ---------------------------------------------------------------------------------------------------------------

def counted_steps(key: np.ndarray, offsets: np.ndarray, first_visit: bool) -> np.ndarray:
    """bool ``[n_steps]``: the steps Monte Carlo counts (all, or the first visit of each state per episode)."""
    counted = np.ones(len(key), bool)
    if first_visit:
        for i in range(len(offsets) - 1):
            seen = set()
            for k in range(offsets[i], offsets[i + 1]):
                counted[k] = int(key[k]) not in seen
                seen.add(int(key[k]))
    return counted


def gradient_mc_reference(key, reward, offsets, x, w, alpha, gamma, first_visit) -> np.ndarray:
    """NumPy twin of gradient MC in :func:`learn_batch_kernel`: the weights after every episode (``x`` the dense
    features of the table states ``[n_states, n_features]``, ``w`` the initial weights)."""
    w = np.array(w, dtype=np.float64)
    g = discounted_returns_reference(reward, offsets, gamma)
    counted = counted_steps(key, offsets, first_visit)
    for k in range(len(key)):
        if counted[k]:
            w += alpha * (g[k] - x[key[k]] @ w) * x[key[k]]
    return w


def semi_gradient_td_reference(key, reward, offsets, x, w, alpha, gamma, n) -> np.ndarray:
    """NumPy twin of n-step semi-gradient TD in :func:`learn_batch_kernel`."""
    w = np.array(w, dtype=np.float64)
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        for t in range(lo, hi):
            end = min(t + n, hi)
            g = sum(gamma ** (j - t) * reward[j] for j in range(t, end))
            if end < hi:
                g += gamma ** n * (x[key[end]] @ w)
            w += alpha * (g - x[key[t]] @ w) * x[key[t]]
    return w


def least_squares_mc_reference(key, reward, offsets, x, gamma, first_visit, ridge) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of least-squares MC: ``(w, Cov(w))`` straight from the feature matrix of the counted steps and
    the per-episode scores ``u_e`` (module docstring), without the per-state sums."""
    g = discounted_returns_reference(reward, offsets, gamma)
    counted = counted_steps(key, offsets, first_visit)
    rows = x[key]
    a = rows[counted].T @ rows[counted] + ridge * np.eye(x.shape[1])
    a_pinv = np.linalg.pinv(a, hermitian=True)
    w = a_pinv @ (rows[counted].T @ g[counted])
    meat = np.zeros_like(a)
    for i in range(len(offsets) - 1):
        steps = np.arange(offsets[i], offsets[i + 1])[counted[offsets[i]:offsets[i + 1]]]
        u = rows[steps].T @ (g[steps] - rows[steps] @ w)
        meat += np.outer(u, u)
    k = len(offsets) - 1
    return w, k / (k - 1) * a_pinv @ meat @ a_pinv


# ---------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ApproximatePrediction:
    """A linear approximation ``v(s, w) = w . x(s)`` of ``v_pi`` learned from episodes.

    Attributes:
        weights: float64 ``[n_features]``.
        values: float64 ``[n_states]``, ``v(s, w)`` of every table state (visited or not).
        weight_standard_error: float64 ``[n_features]`` (least-squares MC; NaN for features never counted), or
            None where the algorithm gives none.
        standard_error: float64 ``[n_states]``, of each value (least-squares MC; NaN where a feature of the state
            was never counted), or None.
        algorithm: one of ``ALGORITHMS``.
        features: the feature spec (``"aggregate:100"``); ``n_features`` its size.
        method: ``"every-visit"`` or ``"first-visit"`` for Monte Carlo, None for TD.
        n: the TD steps (None for Monte Carlo).
        step_size: ``alpha`` (None for least squares); ridge: the ridge penalty (None unless least squares).
        gamma: the discount.
        n_episodes, n_steps, n_truncated: the size of the data (truncated episodes were cut by the step limit).
        state_space: the table the values are over.
        seconds: wall time (simulation included when simulated).
    """

    weights: np.ndarray
    values: np.ndarray
    weight_standard_error: np.ndarray | None
    standard_error: np.ndarray | None
    algorithm: str
    features: str
    n_features: int
    method: str | None
    n: int | None
    step_size: float | None
    ridge: float | None
    gamma: float
    n_episodes: int
    n_steps: int
    n_truncated: int
    state_space: StateSpace
    seconds: float = 0.0

    def confidence_interval(self, confidence_level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Normal-approximation interval ``values -/+ z * standard_error`` per state (least-squares MC only)."""
        if self.standard_error is None:
            raise McrlInputError(f"{self.algorithm} gives no standard errors; use least-squares-mc for intervals")
        return normal_interval(self.values, self.standard_error, confidence_level)

    def to_dict(self) -> dict:
        """JSON-ready: the settings, the size and speed of the run, the weights and the value of every state."""
        values: list[dict[str, Any]] = []
        for s in range(len(self.values)):
            entry: dict[str, Any] = {"state": self.state_space.to_json(s), "value": self.values[s]}
            if self.standard_error is not None:
                entry["standard_error"] = self.standard_error[s]
            values.append(entry)
        return json_ready({
            "algorithm": self.algorithm, "features": self.features, "n_features": self.n_features,
            "visit": self.method, "n": self.n, "step_size": self.step_size, "ridge": self.ridge, "gamma": self.gamma,
            "n_episodes": self.n_episodes, "seconds": self.seconds,
            "steps_per_second": self.n_steps / self.seconds if self.seconds > 0 else None,
            "n_steps": self.n_steps, "n_truncated": self.n_truncated, "weights": self.weights,
            "weight_standard_error": self.weight_standard_error, "values": values,
        })


# ---------------------------------------------------------------------------------------------------------------
# Checks and set-up
# ---------------------------------------------------------------------------------------------------------------

def resolved_features(features, state_space: StateSpace):
    """The feature object: ``features`` itself, or the spec parsed over the table's bounds; McrlInputError if its
    coordinates are not the table's."""
    if isinstance(features, str):
        low, high = table_bounds(state_space)
        return parse_features(features, low=low, high=high)
    n_dims = len(state_space.sizes)
    if not hasattr(features, "sparse") or not hasattr(features, "n_features") or len(features.low) != n_dims:
        what = f"{features.spec} over {len(features.low)}" if hasattr(features, "spec") else type(features).__name__
        raise McrlInputError(f"features must be a spec string or a feature object over {n_dims} coordinate(s) of "
                             f"the table, got {what}")
    return features


def kernel_rows(features, state_space: StateSpace) -> SparseRows | DenseRows:
    table = feature_table(features, state_space)
    return SparseRows(np.ascontiguousarray(table, np.int64)) if features.sparse \
        else DenseRows(np.ascontiguousarray(table, np.float64))


def check_step_size(step_size) -> float:
    if isinstance(step_size, bool) or not isinstance(step_size, int | float | np.integer | np.floating) \
            or not (np.isfinite(step_size) and step_size > 0):
        raise McrlInputError(f"step size must be a number > 0, got {step_size!r}")
    return float(step_size)


def check_method(method: str) -> bool:
    """True for first-visit; McrlInputError unless ``method`` is one of ``METHODS``."""
    if method not in METHODS:
        raise McrlInputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    return method == "first-visit"


def check_ridge(ridge) -> float:
    if isinstance(ridge, bool) or not isinstance(ridge, int | float | np.integer | np.floating) \
            or not (np.isfinite(ridge) and ridge >= 0):
        raise McrlInputError(f"ridge must be a number >= 0, got {ridge!r}")
    return float(ridge)


def initial_weights_of(initial_weights, n_features: int) -> np.ndarray:
    if initial_weights is None:
        return np.zeros(n_features)
    w = np.array(initial_weights, dtype=np.float64).reshape(-1)
    if w.shape != (n_features,) or not np.isfinite(w).all():
        raise McrlInputError(f"initial weights must be {n_features} finite numbers (one per feature), got shape "
                             f"{np.shape(initial_weights)}")
    return w


def new_learner(algorithm: str, options: dict[str, Any], state_space: StateSpace, initial_weights):
    """The learner namedtuple of ``algorithm`` with fresh state (weights or sums), from :func:`check_options`."""
    gamma, first_visit = options["gamma"], options["first_visit"]
    if algorithm == "least-squares-mc":
        x_cells, cell = options["cells"]
        n_cells = x_cells.shape[0]
        disjoint = options["disjoint"]
        size = 0 if not options["standard_errors"] else n_cells if disjoint else n_cells * (n_cells + 1) // 2
        return LeastSquaresMC(gamma, first_visit, np.full(state_space.n, -1, np.int64), cell, np.int64(n_cells),
                              np.full(n_cells, -1, np.int64),
                              np.zeros(n_cells, np.int64), np.zeros(n_cells), np.zeros(n_cells), np.zeros(n_cells),
                              np.zeros(n_cells), options["standard_errors"], np.zeros((size, 4)), disjoint)
    features = options["features"]
    rows = kernel_rows(features, state_space)
    w = initial_weights_of(initial_weights, features.n_features)
    if algorithm == "gradient-mc":
        return GradientMC(rows, w, options["step_size"], gamma, first_visit, np.full(state_space.n, -1, np.int64))
    return SemiGradientTD(rows, w, options["step_size"], gamma, np.int64(options["n"]))


def check_options(algorithm: str, features, state_space: StateSpace, step_size, method: str, n, gamma, ridge,
                  standard_errors: bool) -> dict[str, Any]:
    """The checked options of an algorithm as :func:`new_learner` and :func:`finished` take them."""
    if algorithm not in ALGORITHMS:
        raise McrlInputError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    features = resolved_features(features, state_space)
    options: dict[str, Any] = {"features": features, "gamma": check_gamma(gamma), "first_visit": False, "n": 1,
                               "step_size": None, "ridge": None, "method": None, "standard_errors": False,
                               "cells": None, "disjoint": False}
    if algorithm != "semi-gradient-td":
        options["first_visit"] = check_method(method)
        options["method"] = method
    if algorithm == "least-squares-mc":
        options["ridge"] = check_ridge(ridge)
        if not features.sparse and features.n_features > MAX_SOLVED_FEATURES:
            raise too_many_solved(features.spec, features.n_features)
        options["cells"] = feature_cells(features, state_space)
        options["disjoint"] = disjoint_cells(options["cells"][0])
        n_cells = options["cells"][0].shape[0]
        if standard_errors and n_cells > MAX_CLUSTER_CELLS and not options["disjoint"]:
            raise McrlInputError(f"least-squares MC's standard errors are limited to {MAX_CLUSTER_CELLS} distinct "
                                 f"feature vectors ({n_cells} here, {features.spec} over {state_space.n} states); "
                                 "pass standard_errors=False")
        options["standard_errors"] = bool(standard_errors)
    else:
        if step_size is None:
            raise McrlInputError(f"{algorithm} needs a step size alpha (step_size, --step-size)")
        options["step_size"] = check_step_size(step_size)
    if algorithm == "semi-gradient-td":
        options["n"] = check_positive_int(n, "n (TD steps)")
    return options


def finished(algorithm: str, learners: list, options: dict[str, Any], state_space: StateSpace, *, n_episodes: int,
             n_steps: int, n_truncated: int, seconds: float) -> ApproximatePrediction:
    """The result from the learners' final state (one learner, or one per stream block for least squares)."""
    features = options["features"]
    weight_se = value_se = None
    if algorithm == "least-squares-mc":
        x_cells, cell = options["cells"]
        w, cov, seen = least_squares_solution(learners, x_cells, options["ridge"], n_episodes,
                                              options["standard_errors"], features.spec)
        values = (x_cells @ w)[cell]
        if cov is not None:
            weight_se = np.full(features.n_features, np.nan)
            weight_se[seen] = np.sqrt(np.maximum(np.diag(cov), 0.0))
            value_se = cell_standard_errors(x_cells, cov, seen)[cell]
    else:
        w = learners[0].w.copy()
        values = rows_values(learners[0].rows, w)
    return ApproximatePrediction(
        weights=w, values=values, weight_standard_error=weight_se, standard_error=value_se, algorithm=algorithm,
        features=features.spec, n_features=features.n_features, method=options["method"],
        n=options["n"] if algorithm == "semi-gradient-td" else None, step_size=options["step_size"],
        ridge=options["ridge"], gamma=options["gamma"], n_episodes=n_episodes, n_steps=n_steps,
        n_truncated=n_truncated, state_space=state_space, seconds=seconds,
    )


def rows_values(rows: SparseRows | DenseRows, w: np.ndarray) -> np.ndarray:
    """float64 ``[n_states]``: ``x(s) . w`` of every table state from the kernels' feature rows."""
    return w[rows.active].sum(axis=1) if isinstance(rows, SparseRows) else rows.values @ w


def feature_cells(features, state_space: StateSpace) -> tuple[sparse.csr_matrix, np.ndarray]:
    """``(x_cells, cell)``: the distinct feature vectors of the table states, a sparse float64 ``[n_cells,
    n_features]`` matrix, and the cell of each state (int64 ``[n_states]``). A sparse kind's cells are its distinct
    sorted rows of active indices (never a dense ``[n_states, n_features]`` table); a dense kind's the distinct
    rows of its table."""
    from scipy import sparse  # least squares only: the other learners and commands do not pay its import

    table = feature_table(features, state_space)
    if features.sparse:
        table = np.sort(table, axis=1)
    unique, cell = np.unique(table, axis=0, return_inverse=True)
    if features.sparse:  # a hash collision lists an index twice: the coo -> csr conversion sums it to 2
        rows = np.repeat(np.arange(len(unique)), unique.shape[1])
        x_cells = sparse.csr_matrix((np.ones(unique.size), (rows, unique.ravel())),
                                    shape=(len(unique), features.n_features))
    else:
        x_cells = sparse.csr_matrix(unique)
    return x_cells, np.ascontiguousarray(cell.reshape(-1), dtype=np.int64)


def disjoint_cells(x_cells: sparse.csr_matrix) -> bool:
    """Whether each cell has at most one nonzero feature and no two cells share one (then ``X'X`` is diagonal)."""
    nonzero = (x_cells != 0).tocsr()
    return bool(np.diff(nonzero.indptr).max(initial=0) <= 1
                and np.bincount(nonzero.indices, minlength=1).max() <= 1)


def too_many_solved(spec: str, n_solved: int) -> McrlInputError:
    return McrlInputError(f"least squares solves one equation per feature the counted steps have: {spec} has "
                          f"{n_solved} of them, more than {MAX_SOLVED_FEATURES}; use fewer features (or gradient-mc)")


def cell_standard_errors(x_cells: sparse.csr_matrix, cov: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """float64 ``[n_cells]``: ``sqrt(x' Cov(w) x)`` of each cell, ``Cov(w)`` over the features ``seen`` (int64
    ``[n_seen]``); NaN for a cell with a feature outside them."""
    xs = x_cells[:, seen]
    variance = np.maximum(np.asarray(xs.multiply(xs @ cov).sum(axis=1)).reshape(-1), 0.0)
    touches_unseen = np.diff(xs.indptr) < np.diff((x_cells != 0).tocsr().indptr)
    return np.where(touches_unseen, np.nan, np.sqrt(variance))


def unpacked_pairs(pairs: np.ndarray, n_cells: int, disjoint: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(P_SS, P_SN, P_NN)``, each ``[n_cells, n_cells]``, from the packed pair sums of :class:`LeastSquaresMC`
    (zero off the diagonal for ``disjoint`` cells, whose sums hold the diagonal alone)."""
    if disjoint:
        return np.diag(pairs[:, 0]), np.diag(pairs[:, 1]), np.diag(pairs[:, 3])
    rows, cols = np.triu_indices(n_cells)
    out = []
    for upper, lower in ((0, 0), (1, 2), (3, 3)):
        full = np.empty((n_cells, n_cells))
        full[cols, rows] = pairs[:, lower]
        full[rows, cols] = pairs[:, upper]
        out.append(full)
    return out[0], out[1], out[2]


def least_squares_solution(learners: list, x_cells: sparse.csr_matrix, ridge: float, n_episodes: int,
                           clustered: bool, spec: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(w, Cov(w) or None, seen)`` from the per-cell sums of the blocks (summed in block order), solved over
    ``seen`` (int64 ``[n_seen]``), the features some counted step has: ``w`` (``[n_features]``) is 0 elsewhere, the
    minimum-norm solution, and ``Cov(w)`` is ``[n_seen, n_seen]`` (module docstring for the equations; NaN for
    one episode). McrlInputError past :data:`MAX_SOLVED_FEATURES` seen features (``spec`` names them). For
    disjoint cells ``Cov(w)`` holds its diagonal alone (zeros elsewhere), all the standard errors read of it."""
    count = sum_blocks([learner.count for learner in learners])
    total = sum_blocks([learner.total for learner in learners])
    seen = np.flatnonzero(abs(x_cells).T @ (count > 0).astype(np.float64) > 0)
    if len(seen) > MAX_SOLVED_FEATURES:
        raise too_many_solved(spec, len(seen))
    xs = x_cells[:, seen]
    a = (xs.T @ (xs.multiply(count[:, None]))).toarray() + ridge * np.eye(len(seen))
    a_pinv = np.linalg.pinv(a, hermitian=True)
    w = np.zeros(x_cells.shape[1])
    w[seen] = a_pinv @ (xs.T @ total)
    if not clustered:
        return w, None, seen
    if n_episodes < 2:
        return w, np.full_like(a, np.nan), seen
    v = x_cells @ w
    pss, psn, pnn = unpacked_pairs(sum_blocks([learner.pairs for learner in learners]), x_cells.shape[0],
                                   learners[0].disjoint)
    residual_products = pss - psn * v[None, :] - v[:, None] * psn.T + v[:, None] * pnn * v[None, :]
    meat = (xs.T @ (xs.T @ residual_products).T).T  # X' R X as (X' (X' R)')'
    return w, n_episodes / (n_episodes - 1) * a_pinv @ meat @ a_pinv, seen


def sum_blocks(arrays: list[np.ndarray]) -> np.ndarray:
    total = arrays[0].copy()
    for array in arrays[1:]:
        total += array
    return total


# ---------------------------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------------------------

def learn_from_batch(algorithm: str, batch: EpisodeBatch, features, *, step_size=None, method: str = "every-visit",
                     n: int = 1, gamma: float = 1.0, ridge: float = 0.0, initial_weights=None,
                     standard_errors: bool = True) -> ApproximatePrediction:
    """Run ``algorithm`` over the episodes of ``batch`` in order (see :func:`gradient_mc` and its siblings)."""
    options = check_options(algorithm, features, batch.state_space, step_size, method, n, gamma, ridge,
                            standard_errors)
    start_numba()
    start = time.perf_counter()
    learner = new_learner(algorithm, options, batch.state_space, initial_weights)
    learn_batch_kernel(batch.state, batch.reward, batch.offsets, learner, np.empty(batch.n_steps),
                       np.empty(batch.n_steps, np.bool_))
    return finished(algorithm, [learner], options, batch.state_space, n_episodes=batch.n_episodes,
                    n_steps=batch.n_steps, n_truncated=batch.n_truncated, seconds=time.perf_counter() - start)


def gradient_mc(batch: EpisodeBatch, features, *, step_size: float, method: str = "every-visit", gamma: float = 1.0,
                initial_weights=None) -> ApproximatePrediction:
    """Gradient Monte Carlo (Sutton & Barto 9.3) over the episodes of ``batch``, in order.

    Args:
        batch: episodes of the policy being evaluated.
        features: a feature object over the table's coordinates, or a spec (``"aggregate:100"``) parsed over the
            table's bounds (:func:`mcrl.features.table_bounds`).
        step_size: ``alpha`` > 0.
        method: ``"every-visit"`` (the book's box: every step) or ``"first-visit"``.
        gamma: the discount in [0, 1].
        initial_weights: ``[n_features]`` (default zeros).
    """
    return learn_from_batch("gradient-mc", batch, features, step_size=step_size, method=method, gamma=gamma,
                            initial_weights=initial_weights)


def least_squares_mc(batch: EpisodeBatch, features, *, method: str = "every-visit", gamma: float = 1.0,
                     ridge: float = 0.0, standard_errors: bool = True) -> ApproximatePrediction:
    """Least-squares Monte Carlo: the exact (ridge) least-squares fit of the returns on the features, with
    episode-clustered standard errors of the weights and values (module docstring).

    Args:
        batch, features, method, gamma: as for :func:`gradient_mc`.
        ridge: the penalty ``ridge |w|^2`` (>= 0; 0 for plain least squares, the minimum-norm solution when the
            features are collinear).
        standard_errors: False to skip them (needed above ``MAX_CLUSTER_CELLS`` distinct feature vectors).
    """
    return learn_from_batch("least-squares-mc", batch, features, method=method, gamma=gamma, ridge=ridge,
                            standard_errors=standard_errors)


def semi_gradient_td(batch: EpisodeBatch, features, *, step_size: float, n: int = 1, gamma: float = 1.0,
                     initial_weights=None) -> ApproximatePrediction:
    """n-step semi-gradient TD (Sutton & Barto eq. 9.15; ``n = 1`` is TD(0), p. 203) over the episodes of
    ``batch``, in order; the weights are exactly the online algorithm's. Arguments as for :func:`gradient_mc`.

    Args:
        batch: episodes of the policy being evaluated.
        features: a feature object, or a spec parsed over the table's bounds, as for :func:`gradient_mc`.
        step_size: ``alpha`` > 0 (required).
        n: the steps before bootstrapping, an integer >= 1 (1: TD(0)).
        gamma: the discount in [0, 1].
        initial_weights: ``[n_features]`` (default zeros).
    """
    return learn_from_batch("semi-gradient-td", batch, features, step_size=step_size, n=n, gamma=gamma,
                            initial_weights=initial_weights)


def predict_approximate(env: Environment, policy: TabularPolicy, features, n_episodes: int, *,
                        algorithm: str = "gradient-mc", step_size: float | None = None,
                        method: str = "every-visit", n: int = 1, gamma: float = 1.0, ridge: float = 0.0,
                        initial_weights=None, standard_errors: bool = True, seed: SeedLike = 0,
                        max_steps: int | None = None, backend: str = "auto", n_streams: int = DEFAULT_STREAMS,
                        threads: int | None = None) -> ApproximatePrediction:
    """Simulate ``n_episodes`` of ``policy`` on ``env`` and learn a linear approximation of its values.

    On a compiled environment simulation and learning are fused in one kernel (nothing is stored). Gradient MC
    and TD depend on the order of all episodes, so they run as one stream on one thread and learn exactly what
    they learn from ``simulate(env, policy, n_episodes, seed=seed, n_streams=1)``; least-squares MC sums over
    ``n_streams`` blocks on ``threads`` threads and agrees with the batch functions on ``simulate(...,
    n_streams=n_streams)`` up to float summation order (exactly with one stream).

    Args:
        env, policy, n_episodes, seed, max_steps, backend, n_streams, threads: as for :func:`mcrl.predict_policy`.
        features: a feature object or a spec (``"aggregate:100"``, ``"tiles:50:5"``, ...).
        algorithm: ``"gradient-mc"``, ``"least-squares-mc"`` or ``"semi-gradient-td"``.
        step_size, method, n, gamma, ridge, initial_weights, standard_errors: as for :func:`gradient_mc`,
            :func:`least_squares_mc` and :func:`semi_gradient_td`.
    """
    env.require_stationary("prediction")
    options = check_options(algorithm, features, env.state_space, step_size, method, n, gamma, ridge,
                            standard_errors)
    n_episodes = check_positive_int(n_episodes, "episodes")
    max_steps = check_max_steps(max_steps, env)
    check_policy_fits(policy, env)
    sequential = algorithm != "least-squares-mc"
    n_streams = 1 if sequential else max(1, min(check_positive_int(n_streams, "n_streams"), n_episodes))
    settings = {"step_size": step_size, "method": method, "n": n, "gamma": gamma, "ridge": ridge,
                "initial_weights": initial_weights, "standard_errors": standard_errors}
    if resolve_backend(env, backend) != "compiled" or not policy.defined.all():
        start_numba()
        start = time.perf_counter()
        batch = simulate(env, policy, n_episodes, seed=seed, max_steps=max_steps, backend=backend,
                         n_streams=n_streams, threads=threads)
        result = learn_from_batch(algorithm, batch, options["features"], **settings)
        return replace(result, seconds=time.perf_counter() - start)
    start_numba()
    start = time.perf_counter()
    cum_policy, deterministic_action = policy_tables(policy)

    def block(job: tuple[Stream, int]):
        stream, count = job
        learner = new_learner(algorithm, options, env.state_space, initial_weights)
        progress = new_progress()
        run_growing(
            lambda buffers: learn_env_kernel(env.kernel_params, cum_policy, deterministic_action, count, max_steps,
                                             stream.env, stream.policy, learner, *buffers, progress),
            [np.zeros(FIRST_BUFFER, np.int64), np.zeros(FIRST_BUFFER), np.zeros(FIRST_BUFFER),
             np.zeros(FIRST_BUFFER, np.bool_)], max_steps)
        return learner, int(progress[N_STEPS]), int(progress[N_TRUNCATED])

    jobs = list(zip(spawn_streams(seed, n_streams), split_evenly(n_episodes, n_streams), strict=True))
    parts = run_blocks(block, jobs, threads)
    return finished(algorithm, [p[0] for p in parts], options, env.state_space, n_episodes=n_episodes,
                    n_steps=sum(p[1] for p in parts), n_truncated=sum(p[2] for p in parts),
                    seconds=time.perf_counter() - start)
