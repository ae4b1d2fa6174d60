"""Expected (Rao-Blackwellised) per-decision importance sampling, where the target's action probabilities are known.

Per-decision importance sampling (Precup, Sutton & Singh 2000; Sutton & Barto 2018 section 5.9) weights each reward
by the ratios up to its own action::

    PDIS = sum_t gamma^t w_t R_{t+1},        w_t = rho_0 ... rho_t,   rho_k = pi(A_k | S_k) / b(A_k | S_k).

Condition the ``t``-th term on the history ``H_t = (S_0, A_0, R_1, ..., S_t)``, before ``A_t`` is drawn from ``b``.
``w_{t-1}`` is fixed given ``H_t``, and ``E_b[rho_t f(A_t) | H_t] = sum_a pi(a | S_t) f(a)`` for any ``f``, so::

    E[w_t R_{t+1} | H_t] = w_{t-1} sum_a pi(a | S_t) rbar(S_t, a) = w_{t-1} vbar(S_t),
    rbar(s, a) = E[R_{t+1} | S_t = s, A_t = a]

(``w_{-1} = 1``). The expected per-decision estimator replaces each reward term by this conditional expectation::

    EPDIS  = (1/n) sum_i sum_t gamma^t w_{i,t-1} vbar_t(S_it)
    WEPDIS = sum_t sum_i w_{i,t-1} gamma^t vbar_t(S_it) / D_t,    D_t = sum_i w_{i, min(t - 1, T_i - 1)}

This is the expected form of the per-decision return with control variates of Sutton & Barto section 7.4
(eq. 7.13-7.14: ``G = rho_t (R_{t+1} + gamma G_{t+1}) + (1 - rho_t) V(S_t)``) taken one step at a time: it never
looks at the sampled ``R_{t+1}`` or ``A_t`` of step ``t``, only at where the episode is. ``WEPDIS`` is self-normalised
per step like wpdis in :mod:`mcrl.ope._estimators`, with the weight that multiplies step ``t``'s term, ``w_{t-1}``
(so ``E_b[w_{t-1}] = 1`` under coverage); an episode that has ended keeps its final weight in later normalisers
(absorbing-state padding, as wpdis does).

**Unbiasedness.** Summing over ``t``, ``E[EPDIS] = E[PDIS] = v_pi(mu)`` when ``vbar`` is the exact conditional
expectation (or, more weakly, when it is exact on average over the target's visits, see the model tables below).
A reward table fitted on episodes independent of those it is applied to (cross-fitting: fit on half A and evaluate
half B, and the other way round) is unbiased at every pair it has seen, because a per-pair sample mean is unbiased
for ``E_b[R | s, a] = rbar(s, a)`` whatever the policy, when the observation is Markov; pairs the fit half never saw
keep their sampled term (below), which has the same conditional mean.

**Variance.** By Rao-Blackwell each term's variance is no larger than the matching PDIS term's. The *sum* need not
be: ``PDIS = EPDIS + sum_t gamma^t M_t`` with ``M_t = w_t R_{t+1} - w_{t-1} vbar(S_t)``, ``E[M_t | H_t] = 0``;
``M_t`` is uncorrelated with the terms of steps ``<= t`` but not with later ones, so a later reward that cancels an
earlier one (in PDIS) can make EPDIS noisier. The tests show such a case; the reported factor is what was measured.
A model table removes the noise of the actions and of the rewards given ``(s, a)``; a fitted table brings back the
noise of its own means (about as large as PDIS's reward noise), so mostly the noise of the actions goes.

**Relation to doubly robust** (Jiang & Li 2016). DR needs a Q model; this needs only a one-step reward model. With
``Q = rbar`` (a Q model that stops after one step), DR regroups as::

    DR = sum_t gamma^t w_{t-1} vbar(S_t) + sum_t gamma^t w_t (R_{t+1} - rbar(S_t, A_t)) = EPDIS + (mean-zero part)

so EPDIS is exactly DR's "expected" part with that Q, without the sampled correction (whose conditional mean given
``(H_t, A_t)`` is 0). A test checks the identity against :func:`mcrl.ope._estimators.estimate`.

**Reward tables.** ``rbar`` is float64 ``[2, n_obs, n_actions]``: row 0 for the first step (``t = 0``), row 1 for
later steps. Sources:

* ``model``: from an environment's :class:`~mcrl.envs.TabularMDP` (``r(s, a) = sum p r`` per model state). Where an
  observation stands for one model state, that is it. At ``t = 0`` the model state given the observation is
  distributed as the start distribution ``mu`` restricted to it (the policy only sees observations), so row 0 is
  the ``mu``-weighted average: exact. Where an observation aliases model states with different rewards (Blackjack's
  natural vs a soft 21 reached by hitting), row 1 is their average weighted by the target's discounted visits from
  ``t = 1`` on, ``eta_pi(s) - mu(s)`` (:func:`mcrl.exact._solvers.expected_visits`): then ``E[EPDIS]`` equals
  ``sum_s eta_pi(s) sum_a pi(a | s) r(s, a) = v_pi(mu)`` exactly. For Blackjack both rows are exact conditional
  expectations (naturals occur only at ``t = 0``).
* ``fitted``: per ``(row, s, a)`` mean reward of the fit half. A needed entry the fit half never saw has no value
  (any made-up one, such as the state's mean reward or 0, biases the estimate); at such a state the step's term is
  ``gamma^t (w_{t-1} sum_{a seen} pi(a | S_t) rbar(S_t, a) + w_t R_{t+1} [A_t unseen])``, the expectation over the
  seen actions plus the sampled per-decision term of the unseen ones. Its conditional mean given ``H_t`` is the same
  (which form is used depends only on ``S_t`` and the other half), so the estimate stays unbiased, and it is PDIS
  where nothing was seen. Their numbers are in ``ExpectedPerDecision.coverage``.
* ``given``: a table ``[n_obs, n_actions]`` (both rows) or ``[2, n_obs, n_actions]``.

**Standard error.** With a fixed table (model, given) the per-episode terms ``y_i = sum_t gamma^t w_{i,t-1}
vbar(S_it)`` are independent and the standard error is ``sd(y) / sqrt(n)``; the weighted variant uses delta-method
pseudo-values ``value + IF_i`` as wpdis does. A cross-fitted table adds its own noise, which the terms of the
evaluation half alone miss: each episode's term also carries its influence through the table it helped fit,
``sum_k c(s_k, a_k) (R_k - rbar(s_k, a_k)) / N(s_k, a_k)`` over its steps, with ``c`` the derivative of the other
half's estimate with respect to that table entry and ``N`` the entry's count (the linearisation of the sample
means). The mean of the terms is the estimate and their variance / n its large-sample variance.

**Log space.** ``log w_t`` is accumulated; the kernels reuse the shifted sums of :mod:`mcrl.ope._estimators`, so a
10,000-step episode with weights beyond float64 gives finite self-normalised values and an ``inf`` ordinary value
only if the value itself exceeds float64.

The variance reduction factor against PDIS and OIS (WPDIS and WIS for the weighted variant) is measured on the same
episodes, paired (:func:`mcrl._core.stats.variance_reduction_factor`). See docs/variance-reduction.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba as nb
import numpy as np

from mcrl._core.checks import check_gamma
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import SeedLike, spawn_generators
from mcrl._core.stats import (
    DEFAULT_CONFIDENCE_LEVEL,
    mean_and_standard_error,
    normal_interval,
    normal_quantile,
    variance_reduction_factor,
)
from mcrl.envs._base import Environment
from mcrl.envs._tabular import TabularMDP
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import (
    END_COUNT,
    END_WEIGHT,
    N_COLUMNS,
    NO_WEIGHT,
    REWARD,
    SHIFT,
    WEIGHT,
    ended_suffixes,
    episode_contributions,
    exp_any,
    exp_nonpositive,
    raise_shift,
    random_halves,
    scaled_total,
    step_normalisers,
    subset,
)

ALIAS_TOLERANCE = 1e-12
"""Model states of one observation whose expected rewards differ by more than this are aliased."""


# ---------------------------------------------------------------------------------------------------------------
# Compiled kernels and their plain twin
# ---------------------------------------------------------------------------------------------------------------

@nb.njit(cache=True, nogil=True)
def expected_sums_kernel(log_ratio, v, u, offsets, gamma, table):
    """Fill ``table`` (``[max_length, N_COLUMNS]``, the column layout of :mod:`mcrl.ope._estimators`): row ``t``
    holds, each a multiple of ``exp(table[t, SHIFT])``, ``WEIGHT = sum_i w_{i,t-1}`` and ``REWARD = sum_i gamma^t
    (w_{i,t-1} v_it + w_it u_it)`` over the episodes with a step ``t``; ``END_WEIGHT`` the final weights
    ``w_{i,T_i-1}`` of the episodes whose last step is ``t``, ``END_COUNT`` their number.

    ``log_ratio``; ``v``, the expected reward ``vbar`` of each step's state over the known table entries; ``u``, the
    sampled reward of steps whose logged pair has no entry (else 0): float64 ``[n_steps]``. ``offsets``:
    ``[n_episodes + 1]``.
    """
    table[:, SHIFT] = NO_WEIGHT
    table[:, WEIGHT:] = 0.0
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        log_w = 0.0
        discount = 1.0
        for k in range(lo, hi):
            t = k - lo
            log_w_next = log_w + log_ratio[k]
            top = max(log_w, log_w_next) if u[k] != 0.0 else log_w
            if top > table[t, SHIFT]:
                raise_shift(table, t, top)
            w = exp_nonpositive(log_w - table[t, SHIFT])
            table[t, WEIGHT] += w
            term = w * v[k]
            if u[k] != 0.0:
                term += exp_nonpositive(log_w_next - table[t, SHIFT]) * u[k]
            table[t, REWARD] += discount * term
            log_w = log_w_next
            discount *= gamma
        t = hi - 1 - lo
        if log_w > table[t, SHIFT]:
            raise_shift(table, t, log_w)
        table[t, END_WEIGHT] += exp_nonpositive(log_w - table[t, SHIFT])
        table[t, END_COUNT] += 1.0


@nb.njit(cache=True, nogil=True)
def expected_terms_kernel(log_ratio, v, u, key, offsets, gamma, log_d, theta, rho, s_theta, weighted_value, terms,
                          weighted_terms, c_key, cw_key):
    """Per-episode terms and the table derivatives of one set of episodes.

    ``terms[i] = sum_t gamma^t (w_{i,t-1} v_it + w_it u_it)`` (EPDIS's independent terms); ``weighted_terms[i] =
    weighted_value + n IF_i`` with ``IF_i = sum_t [gamma^t (w_{i,t-1} v_it + w_it u_it) [t < T_i] -
    w_{i,min(t-1, T_i-1)} theta_t] / D_t`` (the empirical influence of WEPDIS; the steps after the episode's end
    come from :func:`ended_suffixes` through ``rho``, ``s_theta``). ``c_key[k] += gamma^t w_{t-1}`` and
    ``cw_key[k] += gamma^t w_{t-1} / D_t`` at each step's ``key`` (int64 ``[n_steps]``, ``row * n_obs + state``):
    the derivatives of ``n EPDIS`` and of ``WEPDIS`` with respect to ``v`` at that key. ``log_d``, ``theta``: from
    :func:`step_normalisers` of the same episodes.
    """
    n = len(offsets) - 1
    c_key[:] = 0.0
    cw_key[:] = 0.0
    for i in range(n):
        lo, hi = offsets[i], offsets[i + 1]
        log_w = 0.0
        discount = 1.0
        y = 0.0
        influence = 0.0
        for k in range(lo, hi):
            t = k - lo
            log_w_next = log_w + log_ratio[k]
            if log_w > -np.inf and discount != 0.0:
                relative = exp_nonpositive(log_w - log_d[t])
                if v[k] != 0.0:
                    y += discount * exp_any(log_w) * v[k]
                if u[k] != 0.0 and log_w_next > -np.inf:
                    y += discount * exp_any(log_w_next) * u[k]
                    influence += discount * exp_any(log_w_next - log_d[t]) * u[k]
                c_key[key[k]] += discount * exp_any(log_w)
                cw_key[key[k]] += discount * relative
                influence += relative * (discount * v[k] - theta[t])
            elif log_w > -np.inf:
                influence -= exp_nonpositive(log_w - log_d[t]) * theta[t]
            log_w = log_w_next
            discount *= gamma
        length = hi - lo
        if log_w > -np.inf and rho[length] > -np.inf:
            influence -= exp_nonpositive(log_w + rho[length]) * s_theta[length]
        terms[i] = y
        weighted_terms[i] = weighted_value + n * influence


def expected_pass(log_ratio: np.ndarray, v: np.ndarray, u: np.ndarray, key: np.ndarray, offsets: np.ndarray,
                  gamma: float, n_keys: int) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(epdis, wepdis, terms [n_episodes], weighted_terms [n_episodes], c_key [n_keys], cw_key [n_keys])`` of one
    set of episodes through the compiled kernels (see :func:`expected_sums_kernel`, :func:`expected_terms_kernel`)."""
    n = len(offsets) - 1
    max_length = int(np.diff(offsets).max())
    table = np.empty((max_length, N_COLUMNS))
    expected_sums_kernel(log_ratio, v, u, offsets, gamma, table)
    log_d, theta, beta = np.empty(max_length), np.empty(max_length), np.empty(max_length)
    step_normalisers(table, log_d, theta, beta)
    value = float(scaled_total(table[:, SHIFT], table[:, REWARD], math.log(n)))
    weighted_value = float(theta.sum())
    rho, s_theta, _ = ended_suffixes(log_d, theta, beta)
    terms, weighted_terms = np.empty(n), np.empty(n)
    c_key, cw_key = np.empty(n_keys), np.empty(n_keys)
    expected_terms_kernel(log_ratio, v, u, key, offsets, gamma, log_d, theta, rho, s_theta, weighted_value, terms,
                          weighted_terms, c_key, cw_key)
    return value, weighted_value, terms, weighted_terms, c_key, cw_key


def expected_pass_reference(log_ratio: np.ndarray, v: np.ndarray, u: np.ndarray, key: np.ndarray, offsets: np.ndarray,
                            gamma: float, n_keys: int
                            ) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python twin of :func:`expected_pass`, straight from the formulas in linear space (tests, small logs)."""
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    horizon = int(lengths.max())
    w_prev = []  # w_{i,t-1} for t = 0..T_i (the last one is the final weight)
    for i in range(n):
        w = [1.0]
        for k in range(offsets[i], offsets[i + 1]):
            w.append(w[-1] * math.exp(log_ratio[k]))
        w_prev.append(w)

    def g(i: int, t: int) -> float:
        """Episode ``i``'s term at step ``t`` (0 after its end)."""
        if t >= lengths[i]:
            return 0.0
        k = offsets[i] + t
        return gamma ** t * (w_prev[i][t] * v[k] + w_prev[i][t + 1] * u[k])

    d = [sum(w_prev[i][min(t, lengths[i])] for i in range(n)) for t in range(horizon)]
    theta = [sum(g(i, t) for i in range(n)) / d[t] if d[t] > 0 else 0.0 for t in range(horizon)]
    weighted_value = sum(theta)
    terms, weighted_terms = np.zeros(n), np.zeros(n)
    c_key, cw_key = np.zeros(n_keys), np.zeros(n_keys)
    for i in range(n):
        influence = 0.0
        for t in range(horizon):
            if d[t] > 0:
                influence += (g(i, t) - w_prev[i][min(t, lengths[i])] * theta[t]) / d[t]
            if t < lengths[i]:
                terms[i] += g(i, t)
                c_key[key[offsets[i] + t]] += gamma ** t * w_prev[i][t]
                cw_key[key[offsets[i] + t]] += gamma ** t * w_prev[i][t] / d[t] if d[t] > 0 else 0.0
        weighted_terms[i] = weighted_value + n * influence
    return float(terms.mean()), float(weighted_value), terms, weighted_terms, c_key, cw_key


# ---------------------------------------------------------------------------------------------------------------
# Reward tables
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TableCoverage:
    """How much of a fitted table the evaluation needed but its fit half never saw.

    Attributes:
        unseen_pairs: needed entries (``pi(a | s) > 0`` at an evaluated ``(row, s)``) with no step in the fit half.
        partial_steps: evaluated steps whose state has such an entry (only partly Rao-Blackwellised).
        sampled_steps: evaluated steps whose own logged pair has no entry: their reward enters as the sampled
            per-decision term ``gamma^t w_t R_{t+1}``.
    """

    unseen_pairs: int = 0
    partial_steps: int = 0
    sampled_steps: int = 0

    def __add__(self, other: TableCoverage) -> TableCoverage:
        return TableCoverage(self.unseen_pairs + other.unseen_pairs, self.partial_steps + other.partial_steps,
                             self.sampled_steps + other.sampled_steps)


def observation_mean(model: TabularMDP, values: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(mean [n_obs, A], total [n_obs])``: ``values`` (``[S, A]``) averaged over the model states of each
    observation with ``weights`` (``[S]``), and the observation's total weight (mean 0 where it is 0)."""
    obs, n_obs = model.observation_index, model.n_observations
    total = np.bincount(obs, weights=weights, minlength=n_obs)
    sums = np.stack([np.bincount(obs, weights=weights * values[:, a], minlength=n_obs)
                     for a in range(values.shape[1])], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total[:, None] > 0, sums / total[:, None], 0.0), total


def aliased_observations(model: TabularMDP, r_model: np.ndarray) -> np.ndarray:
    """bool ``[n_obs]``: observations whose model states have expected rewards differing by more than
    ``ALIAS_TOLERANCE`` for some action."""
    obs, n_obs = model.observation_index, model.n_observations
    high = np.full((n_obs, model.n_actions), -np.inf)
    low = np.full((n_obs, model.n_actions), np.inf)
    np.maximum.at(high, obs, r_model)
    np.minimum.at(low, obs, r_model)
    return ((high - low) > ALIAS_TOLERANCE).any(axis=1)


def model_reward_table(model: TabularMDP, target_probs: np.ndarray, gamma: float) -> tuple[np.ndarray, int]:
    """``(rbar [2, n_obs, n_actions], n_aliased)``: the expected reward of each observation and action at the first
    step (row 0, start-distribution weighted) and later (row 1, target-visit weighted where aliased), see the module
    docstring. ``target_probs``: float64 ``[n_obs, n_actions]``."""
    from mcrl.exact._solvers import expected_visits, pair_dynamics

    r_model = pair_dynamics(model).reward.reshape(model.n_states, model.n_actions)
    plain, _ = observation_mean(model, r_model, np.ones(model.n_states))
    aliased = aliased_observations(model, r_model)
    later = plain
    if aliased.any():
        eta = expected_visits(model, target_probs, gamma)
        weighted, total = observation_mean(model, r_model, np.maximum(eta - model.initial_probs, 0.0))
        later = np.where((aliased & (total > 0))[:, None], weighted, plain)
    start, start_mass = observation_mean(model, r_model, model.initial_probs)
    start = np.where(start_mass[:, None] > 0, start, later)
    return np.stack([start, later]), int(aliased.sum())


def step_rows(data: OffPolicyBatch) -> np.ndarray:
    """int64 ``[n_steps]``: the table row of each step, 0 at ``t = 0`` and 1 after."""
    return (data.episodes.t > 0).astype(np.int64)


def fitted_reward_table(data: OffPolicyBatch) -> tuple[np.ndarray, np.ndarray]:
    """``(rbar, count)``, each float64 ``[2, n_obs, n_actions]``: the mean reward of each ``(row, state, action)``
    in ``data`` (NaN where it has no step) and its number of steps."""
    e = data.episodes
    shape = (2, e.state_space.n, e.n_actions)
    flat = (step_rows(data) * e.state_space.n + e.state) * e.n_actions + e.action
    size = int(np.prod(shape))
    count = np.bincount(flat, minlength=size).reshape(shape).astype(np.float64)
    total = np.bincount(flat, weights=e.reward, minlength=size).reshape(shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan), count


def table_coverage(rbar: np.ndarray, evaluated: OffPolicyBatch) -> TableCoverage:
    """The :class:`TableCoverage` of a fitted table (NaN: unseen) on the episodes it is applied to."""
    e = evaluated.episodes
    rows = step_rows(evaluated)
    visited = np.zeros(rbar.shape[:2], bool)
    visited[rows, e.state] = True
    unseen = visited[:, :, None] & (evaluated.target_probs[None, :, :] > 0) & np.isnan(rbar)
    partial = unseen.any(axis=2)[rows, e.state]
    sampled = np.isnan(rbar[rows, e.state, e.action]) & (evaluated.target_probs[e.state, e.action] > 0)
    return TableCoverage(int(unseen.sum()), int(partial.sum()), int(sampled.sum()))


def check_reward_table(table, n_obs: int, n_actions: int) -> np.ndarray:
    """A given table as float64 ``[2, n_obs, n_actions]``; McrlInputError for a wrong shape or non-finite entries."""
    rbar = np.asarray(table, dtype=np.float64)
    if rbar.shape == (n_obs, n_actions):
        rbar = np.stack([rbar, rbar])
    if rbar.shape != (2, n_obs, n_actions):
        raise McrlInputError(f"reward_table must have shape [n_states, n_actions] = {[n_obs, n_actions]} or "
                             f"[2, n_states, n_actions], got {list(np.shape(table))}")
    if not np.isfinite(rbar).all():
        row, s, a = (int(x) for x in np.argwhere(~np.isfinite(rbar))[0])
        raise McrlInputError(f"reward_table[{row}, {s}, {a}] is {rbar[row, s, a]}: expected rewards must be finite")
    return rbar


def environment_model(env, data: OffPolicyBatch) -> tuple[TabularMDP, str]:
    """The model of ``env`` (an :class:`Environment` or an id for :func:`mcrl.make`) and its id, checked against the
    logs' spaces."""
    if isinstance(env, str):
        from mcrl.envs._registry import make

        env = make(env)
    if not isinstance(env, Environment):
        raise McrlInputError(f"env must be an environment or an environment id, got {type(env).__name__}")
    if env.model is None:
        raise McrlInputError(f"the expected rewards of {env.id} are unknown: it has no model (use the fitted table)")
    e = data.episodes
    if env.model.n_observations != e.state_space.n or env.model.n_actions != e.n_actions:
        raise McrlInputError(f"{env.id} has {env.model.n_observations} states and {env.model.n_actions} actions, the "
                             f"logs {e.state_space.n} and {e.n_actions}")
    return env.model, env.id


# ---------------------------------------------------------------------------------------------------------------
# The estimator
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VarianceReduction:
    """The variance reduction factor against a baseline estimator on the same episodes (paired).

    Attributes:
        baseline: the estimator compared with (``pdis``, ``ois``, ``wpdis``, ``wis``).
        factor: ``se_baseline^2 / se^2`` (None when a standard error is not finite).
        interval: its ``(low, high)`` at ``confidence_level`` (delta method on ``log factor``, paired terms).
        baseline_value, baseline_standard_error: the baseline's estimate on the same episodes.
    """

    baseline: str
    factor: float | None
    interval: tuple[float, float] | None
    baseline_value: float
    baseline_standard_error: float

    def to_dict(self) -> dict:
        return json_ready(vars(self))


@dataclass(frozen=True, eq=False)
class ExpectedPerDecision:
    """An expected (Rao-Blackwellised) per-decision estimate of the target's value.

    Attributes:
        estimator: ``epdis`` (ordinary) or ``wepdis`` (self-normalised per step).
        value: the estimate; standard_error: its standard error (module docstring; NaN when a term is beyond
            float64).
        n_episodes: episodes used (all of them, also when the table is cross-fitted); gamma: the discount.
        reward_model: ``model``, ``fitted`` or ``given``; reward_model_detail: where the table came from.
        variance_reduction: against per-decision IS of the same kind (pdis / wpdis), then whole-episode IS
            (ois / wis), on the same episodes.
        coverage: fitted entries the fit half never saw (all 0 for other sources).
        aliased_observations: observations of the model whose model states have different expected rewards.
        terms: float64 ``[n_episodes]`` whose mean is ``value`` and whose ``sd / sqrt(n)`` is the standard error.
        unbiased_by: why the estimate is unbiased.
        confidence_level: of the intervals in ``to_dict``; seconds: wall time.
    """

    estimator: str
    value: float
    standard_error: float
    n_episodes: int
    gamma: float
    reward_model: str
    reward_model_detail: str
    variance_reduction: tuple[VarianceReduction, ...]
    coverage: TableCoverage
    aliased_observations: int
    terms: np.ndarray
    unbiased_by: str
    confidence_level: float = 0.95
    seconds: float = 0.0

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """Normal interval ``value -/+ z * standard_error`` at ``confidence_level``."""
        return normal_interval(self.value, self.standard_error, confidence_level)

    def to_dict(self) -> dict:
        """JSON-ready (non-finite numbers as None; the per-episode terms are left out)."""
        low, high = self.confidence_interval(self.confidence_level)
        return json_ready({
            "estimator": self.estimator, "value": self.value, "standard_error": self.standard_error,
            "interval": [low, high], "confidence_level": self.confidence_level,
            "n_episodes": self.n_episodes, "gamma": self.gamma, "reward_model": self.reward_model,
            "reward_model_detail": self.reward_model_detail,
            "variance_reduction": [vr.to_dict() for vr in self.variance_reduction],
            "variance_reduction_interval_method": "delta method on log(se_baseline^2 / se^2), paired episode terms",
            "coverage": vars(self.coverage), "aliased_observations": self.aliased_observations,
            "unbiased_by": self.unbiased_by, "seconds": self.seconds,
        })


UNBIASED_BY = {
    "model": "E[w_t R_{t+1} | H_t] = w_{t-1} sum_a pi(a|S_t) rbar(S_t, a) with rbar from the environment's model "
             "(start-distribution weighted at t = 0, target-visit weighted for aliased observations later)",
    "given": "E[w_t R_{t+1} | H_t] = w_{t-1} sum_a pi(a|S_t) rbar(S_t, a), if the given table is the expected reward",
    "fitted": "E[w_t R_{t+1} | H_t] = w_{t-1} sum_a pi(a|S_t) rbar(S_t, a) with rbar the mean reward of each pair in "
              "the other half of the episodes (2-fold cross-fitting; unbiased given Markov observations); pairs that "
              "half never saw keep the sampled term w_t R_{t+1}, which has the same conditional mean",
}


def step_inputs(data: OffPolicyBatch, rbar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(v, u, key)`` of each step (``[n_steps]``): ``v = sum_a pi(a | S_t) rbar[row_t, S_t, a]`` over the known
    (non-NaN) entries; ``u = R_{t+1}`` where the logged pair's entry is unknown, else 0; ``key = row_t * n_obs +
    S_t``."""
    e = data.episodes
    rows = step_rows(data)
    known = ~np.isnan(rbar)
    vbar = (data.target_probs[None, :, :] * np.where(known, rbar, 0.0)).sum(axis=2)
    u = np.where(known[rows, e.state, e.action], 0.0, e.reward)
    return vbar[rows, e.state], u, rows * e.state_space.n + e.state


def run_pass(data: OffPolicyBatch, rbar: np.ndarray, gamma: float):
    """:func:`expected_pass` of ``data`` with the table ``rbar`` (NaN entries: unknown)."""
    v, u, key = step_inputs(data, rbar)
    return expected_pass(data.log_ratio, v, u, key, data.episodes.offsets, gamma, 2 * data.episodes.state_space.n)


def table_correction(fit: OffPolicyBatch, rbar: np.ndarray, count: np.ndarray, coefficient: np.ndarray
                     ) -> np.ndarray:
    """float64 ``[n_fit_episodes]``: each fit episode's influence through the table ``rbar`` fitted on it,
    ``sum_k C(row_k, s_k) pi(a_k | s_k) (R_k - rbar_k) / N_k`` with ``coefficient`` ``C`` (``[2 * n_obs]``,
    the derivative of the other half's estimate scaled to the terms; module docstring)."""
    e = fit.episodes
    rows = step_rows(fit)
    pi = fit.target_probs[e.state, e.action]
    residual = np.where(pi > 0, e.reward - rbar[rows, e.state, e.action], 0.0)
    per_step = np.zeros(e.n_steps)
    moved = residual != 0.0
    keys = (rows * e.state_space.n + e.state)[moved]
    per_step[moved] = coefficient[keys] * pi[moved] * residual[moved] / count[rows, e.state, e.action][moved]
    return np.add.reduceat(per_step, e.offsets[:-1])


def cross_fitted_terms(data: OffPolicyBatch, gamma: float, rng: np.random.Generator
                       ) -> tuple[float, float, np.ndarray, np.ndarray, TableCoverage]:
    """``(epdis, wepdis, terms, weighted_terms, coverage)`` with the table of each half fitted on the other half;
    the terms (``[n_episodes]``, batch order) include each episode's influence through the table it fitted."""
    n = data.episodes.n_episodes
    halves = random_halves(n, rng)
    parts = [subset(data, h) for h in halves]
    tables = [fitted_reward_table(p) for p in parts]
    passes = [run_pass(parts[j], tables[1 - j][0], gamma) for j in range(2)]  # half j with the other's table
    coverage = table_coverage(tables[1][0], parts[0]) + table_coverage(tables[0][0], parts[1])
    sizes = np.array([len(h) for h in halves], dtype=np.float64)
    value = float((sizes[0] * passes[0][0] + sizes[1] * passes[1][0]) / n)
    weighted_value = float((sizes[0] * passes[0][1] + sizes[1] * passes[1][1]) / n)
    terms, weighted_terms = np.empty(n), np.empty(n)
    for j in range(2):
        rbar, count = tables[j]  # fitted on half j, applied to the other half
        _, _, _, _, c_other, cw_other = passes[1 - j]
        _, w_j, y_j, wy_j, _, _ = passes[j]
        terms[halves[j]] = y_j + table_correction(parts[j], rbar, count, c_other)
        weighted_terms[halves[j]] = (weighted_value + (wy_j - w_j)
                                     + table_correction(parts[j], rbar, count, sizes[1 - j] * cw_other))
    return value, weighted_value, terms, weighted_terms, coverage


def compare_with(baseline: str, data: OffPolicyBatch, gamma: float, terms: np.ndarray, confidence_level: float
                 ) -> VarianceReduction:
    """The paired :class:`VarianceReduction` of ``terms`` against ``baseline``'s terms on the same episodes."""
    base = episode_contributions(data, baseline, gamma=gamma)
    if not np.isfinite(base).all():
        return VarianceReduction(baseline, None, None, float(np.mean(base)), math.nan)
    base_value, base_se = mean_and_standard_error(base)
    if not np.isfinite(terms).all():
        return VarianceReduction(baseline, None, None, base_value, base_se)
    factor, low, high = variance_reduction_factor(base, terms, paired=True, confidence_level=confidence_level)
    return VarianceReduction(baseline, factor, (low, high), base_value, base_se)


def expected_per_decision(data: OffPolicyBatch, *, weighted: bool = False, gamma: float = 1.0, env=None,
                          reward_table=None, seed: SeedLike = 0, confidence_level: float = 0.95
                          ) -> ExpectedPerDecision:
    """The expected (Rao-Blackwellised) per-decision estimate of ``data``'s target (module docstring).

    Args:
        data: logged episodes scored by a target policy table (``target_probs`` is needed).
        weighted: the self-normalised variant ``wepdis`` (else ``epdis``).
        gamma: discount in ``[0, 1]``.
        env: an environment (or its id) whose model gives the expected rewards; must match the logs' spaces.
        reward_table: a given ``rbar``, float ``[n_states, n_actions]`` or ``[2, n_states, n_actions]`` (first step,
            later steps). With neither ``env`` nor ``reward_table`` the table is fitted, 2-fold cross-fitted.
        seed: of the random halves of the cross-fitting.
        confidence_level: of the interval and of the variance reduction intervals.
    """
    start_numba()
    start = time.perf_counter()
    gamma = check_gamma(gamma)
    normal_quantile(confidence_level)
    if data.target_probs is None:
        raise McrlInputError("the expected per-decision estimator needs the target's action probabilities "
                             "(a policy table), not only logged target log-probabilities")
    if env is not None and reward_table is not None:
        raise McrlInputError("give either env (model rewards) or reward_table, not both")
    e = data.episodes
    n = e.n_episodes
    if n < 2:
        raise McrlInputError("the expected per-decision estimator needs at least 2 episodes")
    coverage, aliased = TableCoverage(), 0
    if env is None and reward_table is None:
        source = "fitted"
        detail = f"mean reward per (first step or later, state, action), cross-fitted on 2 halves (seed {seed})"
        value, weighted_value, terms, weighted_terms, coverage = cross_fitted_terms(
            data, gamma, spawn_generators(seed, 1)[0])
    else:
        if env is not None:
            model, env_id = environment_model(env, data)
            rbar, aliased = model_reward_table(model, data.target_probs, gamma)
            source, detail = "model", f"expected rewards of the {env_id} model ({aliased} aliased observations)"
        else:
            rbar = check_reward_table(reward_table, e.state_space.n, e.n_actions)
            source, detail = "given", "given table"
        value, weighted_value, terms, weighted_terms, _, _ = run_pass(data, rbar, gamma)
    if weighted:
        estimator, estimate, chosen, baselines = "wepdis", weighted_value, weighted_terms, ("wpdis", "wis")
    else:
        estimator, estimate, chosen, baselines = "epdis", value, terms, ("pdis", "ois")
    se = mean_and_standard_error(chosen)[1] if np.isfinite(chosen).all() else math.nan
    reductions = tuple(compare_with(b, data, gamma, chosen, confidence_level) for b in baselines)
    unbiased_by = UNBIASED_BY[source] + ("; self-normalised per step: consistent, O(1/n) bias" if weighted else "")
    return ExpectedPerDecision(estimator, estimate, se, n, gamma, source, detail, reductions, coverage, aliased,
                               chosen, unbiased_by, confidence_level, time.perf_counter() - start)
