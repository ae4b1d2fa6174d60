"""Off-policy estimators of a target policy's value from logged episodes, computed in log space.

Notation (episode ``i`` of length ``T_i``, steps ``t = 0..T_i - 1``, ``N = sum_i c_i`` with episode multiplicities
``c_i``, all 1 unless a bootstrap resample sets them):

* per-step ratio ``rho_t = pi(A_t | S_t) / b(A_t | S_t)``, clipped to ``min(rho_t, clip)`` when ``clip`` is set;
* per-decision weight ``w_t = min(rho_0 ... rho_t, truncate)`` (the cap ``truncate`` on the cumulative weight
  applies at every ``t``); episode weight ``w = w_{T-1}``; return ``G = sum_t gamma^t R_{t+1}``;
* a Q model ``Q(s, a)`` and ``V(s) = sum_a pi(a | s) Q(s, a)``; ``delta_t = R_{t+1} - Q(S_t, A_t) +
  gamma V(S_{t+1})`` with ``V(S_T) = 0`` at the last logged step.

The estimators (Precup, Sutton & Singh 2000; Sutton & Barto 2018 sections 5.5 and 5.9; Jiang & Li 2016;
Thomas & Brunskill 2016)::

    on-policy  (1/N) sum_i c_i G_i                           (target == behaviour only)
    ois        (1/N) sum_i c_i w_i G_i                       (ordinary importance sampling, eq. 5.5)
    wis        sum_i c_i w_i G_i / sum_i c_i w_i             (weighted importance sampling, eq. 5.6)
    pdis       (1/N) sum_i c_i sum_t gamma^t w_it R_it       (per-decision IS)
    wpdis      sum_t sum_i c_i w_it gamma^t R_it / D_t       (weighted per-decision IS)
    dr         (1/N) sum_i c_i [V(S_i0) + sum_t gamma^t w_it delta_it]
    wdr        (1/N) sum_i c_i V(S_i0) + sum_t sum_i c_i w_it gamma^t delta_it / D_t

``dr`` is Jiang & Li's recursion ``V_DR = V(S_t) + rho_t (R_{t+1} + gamma V_DR' - Q(S_t, A_t))`` unrolled, and
``wdr`` is Thomas & Brunskill's ``sum_t gamma^t sum_i [wbar_it (R_it - Q_it) + wbar_i,t-1 V_it]`` with
``wbar_it = w_it / D_t`` and ``wbar_i,-1 = 1/N``, regrouped the same way. The per-step normaliser ``D_t`` sums
``c_i w_i,min(t, T_i - 1)`` over *all* episodes: an episode that has ended keeps its final weight, as if it sat in an
absorbing state with reward 0 and ratio 1 (Thomas 2015, ch. 3, pads every episode to the horizon). With episodes of
one length this is the textbook's form; with one step it makes ``wpdis == wis``; and it keeps the estimate
consistent when the target makes episodes longer or shorter than the behaviour does.

Log space: a 10,000-step episode with ratio 2 per step has weight ``2^10000``, far beyond float64. The kernels
carry ``log w_t``; every sum over episodes at a time step ``t`` is kept as ``exp(M_t) * S_t`` with a running
maximum ``M_t`` of the log weights added so far (rescaling ``S_t`` when the maximum grows), so only ratios of weights
are ever exponentiated. Estimates leave log space at the very end: self-normalised ones are always finite;
``ois``, ``pdis`` and ``dr`` are ``inf`` only when the value itself exceeds float64.

Every estimator takes episode multiplicities ``counts`` (``c_i``), so a bootstrap resample is the same pass with other
counts, and the self-normalisers are recomputed in every resample. Episodes with ``c_i = 0`` are skipped entirely.
Truncated episodes (cut by a step limit) count as if they ended at the cut: the estimate is then of the return up
to the cut.

See docs/ope-estimators.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from mcrl._core.checks import check_gamma, check_threshold
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import SeedLike, as_generator, random_half
from mcrl.ope._data import OffPolicyBatch, StepValues
from mcrl.ope._fitted_q import fitted_step_values, q_features
from mcrl.ope._names import DOUBLY_ROBUST, DR, ESTIMATORS, OIS, ON_POLICY, PDIS, WDR, WIS, WPDIS
from mcrl.ope._q_influence import q_coefficients, q_influence, used_step_weights
from mcrl.policies._tabular import PROBABILITY_TOLERANCE

# Columns of the per-time-step table of a kernel pass. Row t holds sums over episodes at step t, each a multiple of
# exp(SHIFT): WEIGHT = sum c w_t, REWARD = sum c w_t gamma^t R, DELTA = sum c w_t gamma^t delta_t; over the episodes
# whose last step is t: END_WEIGHT = sum c w, END_WEIGHTED_RETURN = sum c w G; and, not scaled, END_RETURN = sum c G,
# END_COUNT = sum c. Eight float64 columns: one cache line per step.
SHIFT, WEIGHT, REWARD, DELTA, END_WEIGHT, END_WEIGHTED_RETURN, END_RETURN, END_COUNT = range(8)
N_COLUMNS = 8
NO_WEIGHT = -1e300
"""The shift of a row no weight has reached yet: below any log weight, yet ``x - NO_WEIGHT`` stays finite."""

V_START = 0
"""``totals[V_START] = sum_i c_i V(S_i0)``."""

MAX_CROSS_FIT_SPLITS = 32
"""The most random splits a cross-fitted Q is averaged over (:func:`repeated_cross_fitted_corrections`)."""
CROSS_FIT_WORK = 1_000_000
"""Splits x logged steps the default cross-fitting may take (90-160 ns each, bench/bench_cross_fitting.py): 32 splits
up to 31,250 steps, 8 at 125,000, 1 from 1,000,000."""

SPLITS_MEMORY = 2 ** 30
"""The most bytes the per-split fits of a cross-fitted Q may hold at once (:func:`check_split_memory`)."""

Q_INFLUENCE_NOTE = "each episode's influence through the Q it fitted is in its terms (delta method)"
"""Ends the ``q_source`` of a tabular cross-fitted Q (:mod:`mcrl.ope._q_influence`)."""

ON_POLICY_TOLERANCE = PROBABILITY_TOLERANCE
"""The on-policy estimator refuses logs where some ``|log rho_t|`` exceeds this (target != behaviour)."""

_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_LOG2E = 1.4426950408889634
_LOG_MAX = math.log(np.finfo(np.float64).max)
_POW2 = np.array([2.0 ** n if n >= -1074 else 0.0 for n in range(-1100, 1)])
"""``_POW2[n + 1100] = 2^n`` for ``n`` in ``[-1100, 0]`` (0 below the smallest subnormal)."""
_POW2_SIXTYFOURTHS = np.array([2.0 ** (j / 64) for j in range(64)])
"""``2^(j / 64)`` for ``j`` in ``0 .. 63``."""


@nb.njit(cache=True, inline="always", fastmath={"contract"})
def exp_nonpositive(x):
    """``exp(x)`` for ``x <= 0`` (``-inf`` included) within 2 ulp; 4.9 ns in a compiled loop against 7.3 for the
    libm call (and 6.6 for the degree-12 polynomial without a table it replaced: 3 ns less per step in the fused
    streaming kernel, docs/ope-scale.md).

    ``x = (64 n + j) ln 2 / 64 + r`` with ``0 <= j < 64`` and ``|r| <= ln 2 / 128`` (Cody-Waite reduction), so
    ``exp(x) = 2^n 2^(j / 64) exp(r)``: ``exp(r)`` by its Taylor polynomial to degree 6 (truncation error below
    1e-17), the powers of 2 from tables (Tang 1989, "Table-driven implementation of the exponential function").
    """
    x = max(x, -746.0)
    k = np.floor(x * (64.0 * _LOG2E) + 0.5)
    r = (x - k * (_LN2_HI / 64.0)) - k * (_LN2_LO / 64.0)
    p = 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    k_int = np.int64(k)  # NaN becomes the smallest int64: the clamp keeps the table lookup in bounds
    return p * _POW2_SIXTYFOURTHS[k_int & 63] * _POW2[min(max(k_int >> 6, -1100), 0) + 1100]


@nb.njit(cache=True, inline="always")
def exp_any(x):
    """``exp(x)`` for any ``x`` (``inf`` beyond float64) through :func:`exp_nonpositive`."""
    if x <= 0.0:
        return exp_nonpositive(x)
    return 1.0 / exp_nonpositive(-x) if x < _LOG_MAX else np.inf


@nb.njit(cache=True, inline="always")
def raise_shift(table, t, log_w):
    """Make ``log_w`` the shift of row ``t``, rescaling the row's weighted sums."""
    scale = exp_nonpositive(table[t, SHIFT] - log_w)
    for j in range(WEIGHT, END_RETURN):
        table[t, j] *= scale
    table[t, SHIFT] = log_w


@nb.njit(cache=True, inline="always")
def add_step(table, t, log_w_t, c, discount, r):
    """Add a step of weight ``c exp(log_w_t)``, discount ``gamma^t`` and reward ``r`` to row ``t`` of the per-step
    table, raising the row's shift to ``log_w_t`` first if it is larger; returns ``(w, scale)``: the step's weight
    at the row's shift and the factor the row's sums were rescaled by (1.0 if the shift stayed). The caller adds
    ``w gamma^t delta_t`` to the ``DELTA`` column (a branch on a run-time flag in here would keep numba from
    pruning the table's reference counting, 5 times slower). Shared by :func:`weighted_sums_kernel` and the
    streaming kernels."""
    scale = 1.0
    if log_w_t > table[t, SHIFT]:
        scale = exp_nonpositive(table[t, SHIFT] - log_w_t)
        for j in range(WEIGHT, END_RETURN):
            table[t, j] *= scale
        table[t, SHIFT] = log_w_t
    w = c * exp_nonpositive(log_w_t - table[t, SHIFT])
    table[t, WEIGHT] += w
    table[t, REWARD] += w * discount * r
    return w, scale


@nb.njit(cache=True, inline="always")
def add_episode_end(table, t, w, g, c):
    """Add an episode whose last step is ``t`` (final weight ``w`` at the row's shift, return ``g``, count ``c``)
    to the table's end columns."""
    table[t, END_WEIGHT] += w
    table[t, END_WEIGHTED_RETURN] += w * g
    table[t, END_RETURN] += c * g
    table[t, END_COUNT] += c


@nb.njit(cache=True, nogil=True, fastmath={"contract"})
def weighted_sums_kernel(log_ratio, reward, delta, v_start, offsets, counts, gamma, log_clip, log_cap, with_dr,
                         table, totals):
    """One pass over the steps: fill ``table`` (``[max_length, 8]``, columns above) and ``totals[V_START]``.

    ``log_ratio``, ``reward``: ``[n_steps]``; ``offsets``: ``[n_episodes + 1]``; ``counts``: float64
    ``[n_episodes]``; ``log_clip = log(clip)``, ``log_cap = log(truncate)`` (``inf`` for none); ``delta``
    (``[n_steps]``, ``delta_t`` of the Q model) and ``v_start`` (``[n_episodes]``, ``V(S_0)``) are read only when
    ``with_dr`` (see :func:`dr_corrections`).
    """
    table[:, SHIFT] = NO_WEIGHT
    table[:, WEIGHT:] = 0.0
    totals[:] = 0.0
    v_start_sum = 0.0
    for i in range(len(offsets) - 1):
        c = counts[i]
        if c == 0.0:
            continue
        lo, hi = offsets[i], offsets[i + 1]
        log_w = 0.0
        log_w_t = 0.0
        w = 0.0
        discount = 1.0
        g = 0.0
        for k in range(lo, hi):
            log_w += min(log_ratio[k], log_clip)
            log_w_t = min(log_w, log_cap)
            r = reward[k]
            w, _ = add_step(table, k - lo, log_w_t, c, discount, r)
            if with_dr:
                table[k - lo, DELTA] += w * discount * delta[k]
            g += discount * r
            discount *= gamma
        add_episode_end(table, hi - 1 - lo, w, g, c)
        if with_dr:
            v_start_sum += c * v_start[i]
    totals[V_START] = v_start_sum


@nb.njit(cache=True, inline="always")
def log_add(a, b):
    """``log(exp(a) + exp(b))``."""
    if a < b:
        a, b = b, a
    if b == -np.inf:
        return a
    return a + np.log1p(np.exp(b - a))


@nb.njit(cache=True)
def step_normalisers(table, log_d, theta, beta):
    """Fill ``log_d[t] = log D_t`` (running and ended episodes' weights), ``theta[t]`` (the wpdis term of step
    ``t``, ``sum_i c w_it gamma^t R_it / D_t``) and ``beta[t]`` (the wdr term, with ``delta``); return the log of
    the total final weight ``sum_i c_i w_i`` (``-inf`` if every episode has weight 0)."""
    ended = -np.inf
    for t in range(len(table)):
        m = table[t, SHIFT]
        running = m + np.log(table[t, WEIGHT]) if table[t, WEIGHT] > 0.0 else -np.inf
        log_d[t] = log_add(running, ended)
        if table[t, WEIGHT] > 0.0:
            d_relative = table[t, WEIGHT] + (np.exp(ended - m) if ended > -np.inf else 0.0)  # D_t / exp(M_t)
            theta[t] = table[t, REWARD] / d_relative
            beta[t] = table[t, DELTA] / d_relative
        else:  # no running episode has weight, so the step's sums are 0
            theta[t] = 0.0
            beta[t] = 0.0
        if table[t, END_WEIGHT] > 0.0:
            ended = log_add(ended, m + np.log(table[t, END_WEIGHT]))
    return ended


@nb.njit(cache=True)
def scaled_total(shift, x, log_n):
    """``sum_t exp(shift_t) x_t / exp(log_n)`` without forming any ``exp(shift_t)``: ``inf`` only if the result
    itself overflows."""
    top = -np.inf
    for t in range(len(x)):
        if x[t] != 0.0 and shift[t] > top:
            top = shift[t]
    if top == -np.inf:
        return 0.0
    s = 0.0
    for t in range(len(x)):
        if x[t] != 0.0:
            s += np.exp(shift[t] - top) * x[t]
    if s == 0.0:
        return 0.0
    return np.sign(s) * np.exp(top + np.log(abs(s)) - log_n)


@nb.njit(cache=True)
def values_kernel(table, totals, log_d, theta, beta, out):
    """The seven estimates (in ``ESTIMATORS`` order) from one pass's ``table`` and ``totals`` into ``out``.

    ``log_d``, ``theta``, ``beta`` are work arrays of ``len(table)``. NaN for every estimator if ``N = 0``; NaN for the
    self-normalised ones when every episode has weight 0 (the data say nothing about the target).
    """
    n = table[:, END_COUNT].sum()
    if n == 0.0:
        out[:] = np.nan
        return
    log_n = np.log(n)
    log_final = step_normalisers(table, log_d, theta, beta)
    shift = table[:, SHIFT]
    out[ON_POLICY] = table[:, END_RETURN].sum() / n
    out[OIS] = scaled_total(shift, table[:, END_WEIGHTED_RETURN], log_n)
    out[PDIS] = scaled_total(shift, table[:, REWARD], log_n)
    out[DR] = totals[V_START] / n + scaled_total(shift, table[:, DELTA], log_n)
    if log_final == -np.inf:
        out[WIS] = np.nan
        out[WPDIS] = np.nan
        out[WDR] = np.nan
        return
    top = -np.inf
    for t in range(len(table)):
        if table[t, END_WEIGHT] > 0.0 and shift[t] > top:
            top = shift[t]
    numerator, denominator = 0.0, 0.0
    for t in range(len(table)):
        if table[t, END_WEIGHT] > 0.0:
            numerator += np.exp(shift[t] - top) * table[t, END_WEIGHTED_RETURN]
            denominator += np.exp(shift[t] - top) * table[t, END_WEIGHT]
    out[WIS] = numerator / denominator
    out[WPDIS] = theta.sum()
    out[WDR] = totals[V_START] / n + beta.sum()


@nb.njit(cache=True, nogil=True)
def resampled_values_kernel(log_ratio, reward, delta, v_start, offsets, counts, gamma, log_clip, log_cap, with_dr,
                            max_length, out):
    """``out[b]`` = the seven estimates with episode multiplicities ``counts[b]`` (``[n_resamples, n_episodes]``)."""
    table = np.empty((max_length, N_COLUMNS))
    totals = np.zeros(1)
    log_d = np.empty(max_length)
    theta = np.empty(max_length)
    beta = np.empty(max_length)
    for b in range(counts.shape[0]):
        weighted_sums_kernel(log_ratio, reward, delta, v_start, offsets, counts[b], gamma, log_clip, log_cap,
                             with_dr, table, totals)
        values_kernel(table, totals, log_d, theta, beta, out[b])


@nb.njit(cache=True)
def ended_suffixes(log_d, theta, beta):
    """For each length ``T``: ``rho[T] = max_{t >= T} -log D_t`` and ``sum_{t >= T} theta_t exp(-log D_t - rho[T])``
    (and the same with ``beta``): the sums an episode that ended at ``T`` adds to its influence with its frozen
    weight. Arrays of ``len(log_d) + 1``; steps without weight (``D_t = 0``) are left out."""
    n = len(log_d)
    rho = np.full(n + 1, -np.inf)
    s_theta = np.zeros(n + 1)
    s_beta = np.zeros(n + 1)
    for t in range(n - 1, -1, -1):
        rho[t], s_theta[t], s_beta[t] = rho[t + 1], s_theta[t + 1], s_beta[t + 1]
        if log_d[t] == -np.inf:
            continue
        x = -log_d[t]
        if x > rho[t]:
            scale = np.exp(rho[t] - x)
            s_theta[t] *= scale
            s_beta[t] *= scale
            rho[t] = x
        s_theta[t] += theta[t] * np.exp(x - rho[t])
        s_beta[t] += beta[t] * np.exp(x - rho[t])
    return rho, s_theta, s_beta


TERMS_BLOCK_EPISODES = 100_000
"""Episodes per thread at least, for the per-episode terms (smaller logs run on one thread)."""


@nb.njit(cache=True, nogil=True)
def episode_terms_kernel(log_ratio, reward, delta, v_start, offsets, gamma, log_clip, log_cap, with_dr, log_d,
                         theta, beta, log_final, values, n_total, v_start_mean, terms, diagnostics):
    """Per-episode terms of every estimator (all ``c_i = 1``) into ``terms`` (``[7, n_episodes]``), for the episodes
    of ``offsets`` (a block of ``n_total`` episodes; ``v_start``, ``terms`` and ``diagnostics`` the block's rows,
    ``v_start_mean`` over all episodes): each episode's terms depend only on it and the whole log's sums, so blocks
    may run on threads.

    For the unbiased estimators the term of episode ``i`` is its contribution (``w_i G_i`` for ois); the estimate is
    their mean. For the self-normalised ones it is the pseudo-value ``estimate + IF_i`` with the empirical influence
    ``IF_i = N d estimate / d c_i`` (delta method), e.g. ``IF_i = N w_i (G_i - wis) / sum_j w_j`` for wis; wpdis::

        IF_i = N sum_t w_i,min(t, T_i - 1) (gamma^t R_it [t < T_i] - theta_t) / D_t

    and wdr likewise with ``delta`` and ``beta`` plus ``V(S_i0) - mean V(S_0)``. Their mean is the estimate and their
    variance the delta-method variance. ``log_d``, ``theta``, ``beta``, ``log_final`` come from
    :func:`step_normalisers` and ``values`` from :func:`values_kernel` on the same episodes with unit counts.

    ``diagnostics[i]`` = (log of the unclipped episode weight, steps whose ratio was clipped, 1 if the cumulative
    weight was truncated at some step, log of the episode weight used).
    """
    n = n_total
    rho, s_theta, s_beta = ended_suffixes(log_d, theta, beta)
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        log_w = 0.0
        log_w_raw = 0.0
        log_w_t = 0.0
        discount = 1.0
        g = 0.0
        pdis = 0.0
        dr = 0.0
        wpdis = 0.0
        wdr = 0.0
        n_clipped = 0.0
        capped = 0.0
        for k in range(lo, hi):
            t = k - lo
            log_w_raw += log_ratio[k]
            if log_ratio[k] > log_clip:
                n_clipped += 1.0
            log_w += min(log_ratio[k], log_clip)
            if log_w > log_cap:
                capped = 1.0
            log_w_t = min(log_w, log_cap)
            r = reward[k]
            relative = exp_nonpositive(log_w_t - log_d[t]) if log_w_t > -np.inf else 0.0
            if r != 0.0 and discount != 0.0:
                pdis += discount * exp_any(log_w_t) * r
            wpdis += relative * (discount * r - theta[t])
            if with_dr:
                if delta[k] != 0.0 and discount != 0.0:
                    dr += discount * exp_any(log_w_t) * delta[k]
                wdr += relative * (discount * delta[k] - beta[t])
            g += discount * r
            discount *= gamma
        length = hi - lo
        frozen = exp_nonpositive(log_w_t + rho[length]) if log_w_t > -np.inf and rho[length] > -np.inf else 0.0
        wpdis -= frozen * s_theta[length]
        wdr -= frozen * s_beta[length]
        w_share = exp_nonpositive(log_w_t - log_final) if log_w_t > -np.inf else 0.0
        v_0 = v_start[i] if with_dr else 0.0
        terms[ON_POLICY, i] = g
        terms[OIS, i] = exp_any(log_w_t) * g if g != 0.0 else 0.0
        terms[WIS, i] = values[WIS] + n * w_share * (g - values[WIS])
        terms[PDIS, i] = pdis
        terms[WPDIS, i] = values[WPDIS] + n * wpdis
        terms[DR, i] = v_0 + dr
        terms[WDR, i] = values[WDR] + (v_0 - v_start_mean) + n * wdr
        diagnostics[i, 0] = log_w_raw
        diagnostics[i, 1] = n_clipped
        diagnostics[i, 2] = capped
        diagnostics[i, 3] = log_w_t


@nb.njit(cache=True, nogil=True)
def fit_q_kernel(log_ratio, reward, state, action, offsets, counts, model, gamma, q_num, q_den, shift):
    """Every-visit weighted importance sampling of ``q_pi`` (Sutton & Barto section 5.6, for action values).

    Each visit of ``(S_t, A_t)`` adds its return ``G_t`` with weight ``c_i W_t``, ``W_t = prod_{k > t} rho_k``
    (unclipped: the action at ``t`` is given, only the rest of the episode is reweighted), walking each episode
    backwards as the textbook's algorithm box does. ``q_num``, ``q_den``: ``[n_models, n_states, n_actions]`` sums,
    each a multiple of ``exp(shift)`` (log space, as in :func:`weighted_sums_kernel`); episode ``i`` adds to those
    of model ``model[i]`` (cross-fitting fits its two folds in one pass).
    """
    q_num[:] = 0.0
    q_den[:] = 0.0
    shift[:] = NO_WEIGHT
    for i in range(len(offsets) - 1):
        c = counts[i]
        if c == 0.0:
            continue
        m = model[i]
        g = 0.0
        log_w = 0.0
        for k in range(offsets[i + 1] - 1, offsets[i] - 1, -1):
            g = reward[k] + gamma * g
            s, a = state[k], action[k]
            if log_w > shift[m, s, a]:
                scale = exp_nonpositive(shift[m, s, a] - log_w)
                q_num[m, s, a] *= scale
                q_den[m, s, a] *= scale
                shift[m, s, a] = log_w
            w = c * exp_nonpositive(log_w - shift[m, s, a])
            q_num[m, s, a] += w * g
            q_den[m, s, a] += w
            log_w += log_ratio[k]


# ---------------------------------------------------------------------------------------------------------------
# Python side: checked options, the arrays a pass reads, and the public functions
# ---------------------------------------------------------------------------------------------------------------

def check_estimators(estimators) -> tuple[str, ...]:
    if isinstance(estimators, str):
        estimators = (estimators,)
    estimators = tuple(estimators)
    if not estimators:
        raise McrlInputError("no estimators requested")
    for name in estimators:
        if name not in ESTIMATORS:
            raise McrlInputError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATORS)}")
    if len(set(estimators)) != len(estimators):
        raise McrlInputError(f"estimator listed twice in {', '.join(estimators)}")
    return estimators


def check_counts(counts, n_episodes: int) -> np.ndarray:
    if counts is None:
        return np.ones(n_episodes)
    counts = np.ascontiguousarray(counts, dtype=np.float64)
    if counts.shape != (n_episodes,):
        raise McrlInputError(f"counts need one value per episode ({n_episodes}), got shape {counts.shape}")
    if not np.isfinite(counts).all() or (counts < 0).any():
        raise McrlInputError("counts must be finite and >= 0")
    if counts.sum() == 0:
        raise McrlInputError("counts are all 0: no episode to estimate from")
    return counts


def subset(data: OffPolicyBatch, episodes: np.ndarray) -> OffPolicyBatch:
    """The off-policy batch of the given episodes (positions in ``data``), in that order."""
    batch = data.episodes
    episodes = np.asarray(episodes, dtype=np.int64)
    lengths = batch.lengths[episodes]
    rows = np.repeat(batch.offsets[episodes] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    rows = rows + np.arange(int(lengths.sum()))
    step_values = None if data.step_values is None else data.step_values.select(rows)
    observations = None if data.step_observations is None else data.step_observations.select(rows)
    return OffPolicyBatch(batch.select(episodes), data.target_logp[rows], data.target_probs, data.target_name,
                          step_values, observations)


@nb.njit(cache=True, nogil=True)
def dr_corrections_kernel(reward, state, action, offsets, q, v, model, gamma, delta, v_start):
    """``delta_t = R_{t+1} - Q(S_t, A_t) + gamma V(S_{t+1})`` (``V = 0`` after an episode's last step) into
    ``delta`` (``[n_steps]``) and ``V(S_0)`` into ``v_start`` (``[n_episodes]``), with ``v[m, s] = sum_a pi(a | s)
    Q_m(s, a)``: episode ``i`` is corrected with ``Q_m``, ``m = model[i]`` (``q``: ``[n_models, n_states,
    n_actions]``; cross-fitting passes two). Twin: :func:`dr_corrections_reference` (the same operations, so the
    same bits)."""
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        m = model[i]
        v_start[i] = v[m, state[lo]]
        for k in range(lo, hi):
            v_next = v[m, state[k + 1]] if k + 1 < hi else 0.0
            delta[k] = reward[k] - q[m, state[k], action[k]] + gamma * v_next


def dr_corrections(data: OffPolicyBatch, q: np.ndarray, gamma: float, model: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(delta [n_steps], v_start [n_episodes])`` of a Q model: ``delta_t = R_{t+1} - Q(S_t, A_t) + gamma V(S_{t+1})``
    with ``V(S_T) = 0`` after the last logged step, and ``V(S_0)`` of each episode (:func:`dr_corrections_kernel`).

    ``q``: ``[n_states, n_actions]``, or ``[n_models, n_states, n_actions]`` with ``model`` (``[n_episodes]``) the
    model each episode is corrected with."""
    e = data.episodes
    q, model = stacked_models(q, model, e.n_episodes)
    delta, v_start = np.empty(e.n_steps), np.empty(e.n_episodes)
    dr_corrections_kernel(e.reward, e.state, e.action, e.offsets, q, (data.target_probs * q).sum(axis=2), model,
                          gamma, delta, v_start)
    return delta, v_start


def stacked_models(q: np.ndarray, model: np.ndarray | None, n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """``(q [n_models, n_states, n_actions], model [n_episodes])`` of :func:`dr_corrections`'s arguments."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    if q.ndim == 2:
        return q[None], np.zeros(n_episodes, np.intp)
    return q, np.ascontiguousarray(model, dtype=np.intp)


def dr_corrections_reference(data: OffPolicyBatch, q: np.ndarray, gamma: float, model: np.ndarray | None = None
                             ) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of :func:`dr_corrections`."""
    e = data.episodes
    q, model = stacked_models(q, model, e.n_episodes)
    v = (data.target_probs * q).sum(axis=2)
    step_model = np.repeat(model, e.lengths)
    v_next = np.zeros(e.n_steps)
    v_next[:-1] = v[step_model[:-1], e.state[1:]]
    v_next[e.offsets[1:] - 1] = 0.0
    return e.reward - q[step_model, e.state, e.action] + gamma * v_next, v[model, e.state[e.offsets[:-1]]]


def step_dr_corrections(data: OffPolicyBatch, gamma: float, values: StepValues | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dr_corrections` of a Q model given by its values at the logged steps (``values``, by default
    ``data.step_values``):
    ``delta_t = R_{t+1} - Q(S_t, A_t) + gamma V(S_{t+1})``, ``V = 0`` after an episode's last step, and ``V(S_0)``.

    With them the doubly robust estimate is Jiang & Li (2016)'s per-step form
    ``sum_t gamma^t [w_t R_{t+1} - (w_t Q(S_t, A_t) - w_{t-1} V(S_t))]``, ``w_{-1} = 1``.
    """
    e, values = data.episodes, data.step_values if values is None else values
    v_next = np.zeros(e.n_steps)
    v_next[:-1] = values.v[1:]
    v_next[e.offsets[1:] - 1] = 0.0
    return e.reward - values.q_taken + gamma * v_next, values.v[e.offsets[:-1]]


@dataclass(frozen=True, eq=False)
class KernelInputs:
    """The arrays one kernel pass reads for a set of episodes, and the settings it runs with.

    Attributes:
        log_ratio, reward: ``[n_steps]``; offsets: ``[n_episodes + 1]``.
        delta, v_start: the Q model's ``delta_t`` ``[n_steps]`` and ``V(S_0)`` ``[n_episodes]`` (see
            :func:`dr_corrections`; empty without a Q model).
        gamma, log_clip, log_cap: the discount and ``log`` of the clipping thresholds (``inf`` for none).
        with_dr: whether a Q model is used (the DELTA column is filled).
        max_length: the longest episode.
    """

    log_ratio: np.ndarray
    reward: np.ndarray
    delta: np.ndarray
    v_start: np.ndarray
    offsets: np.ndarray
    gamma: float
    log_clip: float
    log_cap: float
    with_dr: bool
    max_length: int

    @classmethod
    def of(cls, data: OffPolicyBatch, gamma: float, log_clip: float, log_cap: float,
           q_model: np.ndarray | None = None, *,
           corrections: tuple[np.ndarray, np.ndarray] | None = None) -> KernelInputs:
        """The inputs of ``data``, with the doubly robust corrections ``(delta, v_start)`` (:func:`dr_corrections`)
        of ``q_model`` or given as ``corrections`` (cross-fitted ones), or without."""
        e = data.episodes
        if q_model is not None:
            corrections = dr_corrections(data, np.asarray(q_model, dtype=np.float64), gamma)
        delta, v_start = (np.zeros(0), np.zeros(0)) if corrections is None else corrections
        return cls(data.log_ratio, e.reward, delta, v_start, e.offsets, gamma, log_clip, log_cap,
                   corrections is not None, int(e.lengths.max()))

    @property
    def n_episodes(self) -> int:
        return len(self.offsets) - 1

    def pass_args(self) -> tuple:
        return (self.log_ratio, self.reward, self.delta, self.v_start, self.offsets)

    def sums(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The table and totals of one pass with multiplicities ``counts``."""
        table, totals = np.empty((self.max_length, N_COLUMNS)), np.zeros(1)
        weighted_sums_kernel(*self.pass_args(), counts, self.gamma, self.log_clip, self.log_cap, self.with_dr,
                             table, totals)
        return table, totals

    def values(self, counts: np.ndarray) -> np.ndarray:
        """float64 ``[7]``: every estimate (``ESTIMATORS`` order) with multiplicities ``counts``."""
        table, totals = self.sums(counts)
        out = np.empty(len(ESTIMATORS))
        values_kernel(table, totals, *(np.empty(self.max_length) for _ in range(3)), out)
        return out

    def resampled_values(self, counts: np.ndarray) -> np.ndarray:
        """float64 ``[n_resamples, 7]`` for a matrix of multiplicities ``[n_resamples, n_episodes]``.

        Resamples are independent rows, so they are split over the thread pool (same values for any thread count).
        """
        from mcrl._core.threads import default_threads, run_blocks, split_evenly

        counts = counts if counts.dtype == np.float64 and counts.flags.c_contiguous else \
            np.ascontiguousarray(counts, dtype=np.float64)
        out = np.empty((counts.shape[0], len(ESTIMATORS)))
        sizes = split_evenly(counts.shape[0], max(1, min(default_threads(), counts.shape[0])))
        starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)

        def rows(block: tuple[int, int]) -> None:
            lo, hi = block
            resampled_values_kernel(*self.pass_args(), counts[lo:hi], self.gamma, self.log_clip, self.log_cap,
                                    self.with_dr, self.max_length, out[lo:hi])

        run_blocks(rows, list(zip(starts[:-1], starts[1:], strict=True)))
        return out

    def terms(self, threads: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(values [7], terms [7, n_episodes], diagnostics [n_episodes, 4])`` with unit counts (see
        :func:`episode_terms_kernel`), blocks of episodes on ``threads`` (the same bits for any number)."""
        from mcrl._core.threads import default_threads, run_blocks, split_evenly

        n = self.n_episodes
        table, totals = self.sums(np.ones(n))
        log_d, theta, beta = (np.empty(self.max_length) for _ in range(3))
        values = np.empty(len(ESTIMATORS))
        values_kernel(table, totals, log_d, theta, beta, values)
        log_final = step_normalisers(table, log_d, theta, beta)
        terms, diagnostics = np.empty((len(ESTIMATORS), n)), np.empty((n, 4))
        v_start_mean = float(self.v_start.mean()) if self.with_dr else 0.0
        threads = default_threads() if threads is None else threads
        sizes = split_evenly(n, max(1, min(threads, n // TERMS_BLOCK_EPISODES)))
        starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

        def block(bounds: tuple[int, int]) -> None:
            lo, hi = bounds
            v_start = self.v_start[lo:hi] if self.with_dr else self.v_start
            episode_terms_kernel(self.log_ratio, self.reward, self.delta, v_start, self.offsets[lo:hi + 1],
                                 self.gamma, self.log_clip, self.log_cap, self.with_dr, log_d, theta, beta,
                                 log_final, values, n, v_start_mean, terms[:, lo:hi], diagnostics[lo:hi])

        run_blocks(block, list(zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True)), threads)
        return values, terms, diagnostics


def fit_q_model(data: OffPolicyBatch, *, gamma: float = 1.0, counts: np.ndarray | None = None) -> np.ndarray:
    """``Q(s, a)`` of the target policy by every-visit weighted importance sampling (see :func:`fit_q_kernel`).

    float64 ``[n_states, n_actions]``; 0 for pairs the logs never visit or visit only with weight 0 (a doubly robust
    estimate stays unbiased for any fixed Q; a poor one only costs variance). With target == behaviour every weight
    is 1 and this is every-visit Monte Carlo prediction of ``q``.
    """
    n = data.episodes.n_episodes
    q_num, q_den, _ = weighted_is_q_sums(data, check_gamma(gamma), check_counts(counts, n), np.zeros(n, np.intp), 1)
    return q_from_sums(q_num, q_den)[0]


def weighted_is_q_sums(data: OffPolicyBatch, gamma: float, counts: np.ndarray, model: np.ndarray,
                       n_models: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q_num, q_den, shift)``, each ``[n_models, n_states, n_actions]``: :func:`fit_q_kernel`'s sums of the
    episodes of each model (``model``: ``[n_episodes]``, each in ``0 .. n_models - 1``), in one pass; ``counts`` may
    be all 0 (then Q is 0)."""
    e = data.episodes
    sums = tuple(np.empty((n_models, e.state_space.n, e.n_actions)) for _ in range(3))
    fit_q_kernel(data.log_ratio, e.reward, e.state, e.action, e.offsets, counts, model, gamma, *sums)
    return sums


def q_from_sums(q_num: np.ndarray, q_den: np.ndarray) -> np.ndarray:
    """``Q = q_num / q_den`` per pair from the sums of :func:`fit_q_kernel` (each pair's shift cancels), 0 where no
    weight reached the pair.

    Measured and not kept (issue 17): filling such pairs with their state's pooled ratio, or the target-weighted
    mean of the state's reached actions, cut the variance of ``dr`` on the racetrack by a third at 500 episodes
    but lowered its coverage on Blackjack logs of 100 and 500 episodes by 1-3 points (docs/ope-estimators.md)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(q_den > 0, q_num / q_den, 0.0)


def check_q_model(q_model, data: OffPolicyBatch) -> np.ndarray:
    shape = (data.episodes.state_space.n, data.episodes.n_actions)
    try:
        q = np.asarray(q_model, dtype=np.float64)
    except (TypeError, ValueError):
        raise McrlInputError(f"q_model must be a table of numbers [n_states, n_actions] = {list(shape)}, got "
                             f"{type(q_model).__name__} {q_model!r:.60}") from None
    if q.shape != shape:
        raise McrlInputError(f"q_model must have shape [n_states, n_actions] = {list(shape)}, got {list(q.shape)}")
    if not np.isfinite(q).all():
        raise McrlInputError("q_model has NaN or infinite entries (set unknown pairs to 0)")
    return q


def check_on_policy(data: OffPolicyBatch) -> None:
    off = np.flatnonzero(~(np.abs(data.log_ratio) <= ON_POLICY_TOLERANCE))
    if off.size:
        row = int(off[0])
        raise McrlInputError(
            f"on-policy estimator needs target == behaviour, but row {row} has pi/b = {np.exp(data.log_ratio[row]):.6g}"
        )


def carries_influence(weights: np.ndarray, influence: bool | None) -> bool:
    """Whether cross-fitted terms carry each episode's influence through the Q it fitted: ``influence`` if given,
    else when every fit weight is 1 (fits weighted by episode multiplicities do not)."""
    return bool(np.all(weights == 1.0)) if influence is None else bool(influence)


def cross_fitted_corrections(data: OffPolicyBatch, folds: tuple[np.ndarray, np.ndarray], gamma: float,
                             weights: np.ndarray, log_clip: float = math.inf, log_cap: float = math.inf,
                             influence: bool | None = None
                             ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]:
    """``((delta, v_start), (q_a, q_b))`` of cross-fitting (Chernozhukov et al. 2018): Q fitted on each fold (episode
    positions ``folds[0]``, ``folds[1]``; ``weights`` weight the fits) and each episode's corrections from the Q of
    the fold it is not in, so every episode is evaluated and none with a Q fitted on itself.

    With ``influence`` (by default when every weight is 1), ``v_start`` also carries each episode's influence through
    the Q it fitted (:mod:`mcrl.ope._q_influence`, with the clipping ``log_clip``, ``log_cap`` the estimators use):
    the estimates are unchanged (the influence sums to 0) and the intervals include the fits' variability."""
    e = data.episodes
    in_b = np.ones(e.n_episodes, np.intp)
    in_b[folds[0]] = 0
    sums = weighted_is_q_sums(data, gamma, weights, in_b, 2)  # model 0 fitted on fold a, 1 on fold b
    q = q_from_sums(sums[0], sums[1])
    delta, v_start = dr_corrections(data, q, gamma, model=1 - in_b)
    if carries_influence(weights, influence):
        coefficient = q_coefficients(data.log_ratio, e.state, e.action, e.offsets, 1 - in_b, data.target_probs, 2,
                                     gamma, log_clip, log_cap)
        v_start += q_influence(data.log_ratio, e.reward, e.state, e.action, e.offsets, weights, in_b, gamma, sums,
                               coefficient)
    return (delta, v_start), (q[0], q[1])


def repeated_cross_fitted_corrections(data: OffPolicyBatch, splits: list[tuple[np.ndarray, np.ndarray]],
                                      gamma: float, weights: np.ndarray, log_clip: float = math.inf,
                                      log_cap: float = math.inf, influence: bool | None = None,
                                      threads: int | None = None
                                      ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]:
    """:func:`cross_fitted_corrections` averaged over ``splits`` (Chernozhukov et al. 2018, section 3.4, repeated
    cross-fitting): ``(delta, v_start)`` the mean over the splits and every split's two Qs. The doubly robust terms
    are linear in the corrections, so they are the mean of each split's terms: the same unbiasedness, and the
    variance the choice of one random split adds is divided by ``len(splits)``. The splits are fitted on
    ``threads`` (default: every core) and averaged in their order, so the bits do not depend on the threads."""
    from mcrl._core.threads import run_blocks

    fits = run_blocks(lambda folds: cross_fitted_corrections(data, folds, gamma, weights, log_clip, log_cap,
                                                             influence), splits, threads)
    with_influence = carries_influence(weights, influence)
    return (mean_of_splits(data, [c for c, _ in fits], gamma, log_clip, log_cap, with_influence),
            tuple(q for _, qs in fits for q in qs))


def mean_of_splits(data: OffPolicyBatch, corrections: list[tuple[np.ndarray, np.ndarray]], gamma: float,
                   log_clip: float, log_cap: float, with_influence: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(delta, v_start)``: the mean of the splits' ``corrections``; with ``with_influence`` (the splits' terms carry
    the fits' influence) and several splits, ``v_start`` also carries :func:`split_variance_correction`."""
    if len(corrections) == 1:
        return corrections[0]
    delta, v_start = (np.mean(parts, axis=0) for parts in zip(*corrections, strict=True))
    if with_influence:
        v_start = v_start + split_variance_correction(dr_terms_of_splits(data, corrections, gamma, log_clip,
                                                                         log_cap))
    return delta, v_start


def dr_terms_of_splits(data: OffPolicyBatch, corrections: list[tuple[np.ndarray, np.ndarray]], gamma: float,
                       log_clip: float, log_cap: float) -> np.ndarray:
    """float64 ``[n_splits, n_episodes]``: each split's dr terms ``T_i = V(S_0) + sum_t gamma^t w_t delta_t`` (the
    per-step form of :func:`step_dr_corrections` rearranged; ``w_t`` clipped and capped as the estimators use them)."""
    e = data.episodes
    episode = e.step_episode
    discounted_w = np.asarray(gamma, dtype=np.float64) ** e.t * used_step_weights(data.log_ratio, e.offsets,
                                                                                  log_clip, log_cap)[0]
    return np.array([v_start + np.bincount(episode, discounted_w * delta, minlength=e.n_episodes)
                     for delta, v_start in corrections])


def split_variance_correction(split_terms: np.ndarray) -> np.ndarray:
    """``[n]``, summing to 0: added to the terms of the mean of ``K`` splits (``split_terms``: ``[K, n]``, each split's
    dr terms with the fits' influence), it widens their spread about their mean to the repeated-split variance
    ``n Var(mean_k theta_k) = mean_k s_k^2 - (1 - 1 / K) n B`` when that is the larger (else 0).

    ``s_k^2`` is split ``k``'s term variance, whose ``s_k^2 / n`` estimates the variance of one split's estimate
    ``Var(theta_1)`` (the influence makes it match: issue 17); ``B`` is the variance of the ``K`` estimates
    ``theta_k`` about their mean, an unbiased estimate of the variance the split alone adds, of which the mean of
    ``K`` splits keeps ``B / K``. The spread of the averaged terms misses part of both (on racetrack logs of 500
    episodes, standard errors 4 % below the spread of the estimates with 32 splits, and 0 % with one); taking the
    larger of the two keeps the estimate from narrowing where ``B``, from ``K`` values only, is noisy."""
    k, n = split_terms.shape
    averaged = split_terms.mean(axis=0)
    spread = averaged.var(ddof=1)
    repeated = split_terms.var(axis=1, ddof=1).mean() - (1.0 - 1.0 / k) * n * split_terms.mean(axis=1).var(ddof=1)
    if not (repeated > spread > 0.0):
        return np.zeros(n)
    return (math.sqrt(repeated / spread) - 1.0) * (averaged - averaged.mean())


def default_cross_fit_splits(n_steps: int) -> int:
    """The random two-fold splits a cross-fitted Q is averaged over by default: as many as :data:`CROSS_FIT_WORK`
    allows on ``n_steps`` logged steps, between 1 and :data:`MAX_CROSS_FIT_SPLITS`."""
    return min(MAX_CROSS_FIT_SPLITS, max(1, CROSS_FIT_WORK // max(n_steps, 1)))


def random_splits(n_episodes: int, n_steps: int, rng: np.random.Generator, n_splits: int | None = None,
                  fit_values: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_splits`` random two-fold splits (:func:`random_halves`, drawn one after the other from ``rng``); by default
    as many as :data:`CROSS_FIT_WORK` allows on ``n_steps``, between 1 and :data:`MAX_CROSS_FIT_SPLITS`. A given
    ``n_splits`` whose fits (``fit_values`` values each, :func:`fit_size`) would outgrow :data:`SPLITS_MEMORY` is
    refused (:func:`check_split_memory`)."""
    if n_splits is None:
        n_splits = default_cross_fit_splits(n_steps)
    elif isinstance(n_splits, bool) or not isinstance(n_splits, (int, np.integer)) or n_splits < 1:
        raise McrlInputError(f"cross_fit_splits must be a positive integer, got {n_splits!r}")
    check_split_memory(int(n_splits), n_episodes, n_steps, fit_values)
    return [random_halves(n_episodes, rng) for _ in range(int(n_splits))]


def fit_size(data: OffPolicyBatch) -> int:
    """The values one split's two fits of a Q hold: two tables ``[n_states, n_actions]``, or (vector observations,
    the LSTD-Q fit) the fitted value of every step."""
    e = data.episodes
    return 2 * e.state_space.n * e.n_actions if data.target_probs is not None else e.n_steps


def check_split_memory(n_splits: int, n_episodes: int, n_steps: int, fit_values: int) -> None:
    """Refuse ``n_splits`` splits whose fits would hold more than :data:`SPLITS_MEMORY` bytes: each split keeps its
    folds' positions and its corrections (``n_episodes`` and ``n_steps`` values each, about) and the ``fit_values``
    of its two fits until they are averaged."""
    per_split = 8 * (2 * n_episodes + 2 * n_steps + fit_values)
    if n_splits * per_split > SPLITS_MEMORY:
        raise McrlInputError(
            f"cross_fit_splits (--cross-fit-splits) {n_splits:,} would hold {n_splits * per_split / 2 ** 30:.1f} GiB "
            f"of per-split fits on these logs ({n_episodes:,} episodes, {n_steps:,} steps); at most "
            f"{max(1, SPLITS_MEMORY // per_split):,} splits fit in {SPLITS_MEMORY / 2 ** 30:.0f} GiB")


def random_halves(n_episodes: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two random folds of the episode positions: ``n // 2`` of them (:func:`~mcrl._core.rng.random_half`, every
    such split equally likely) and the rest, each sorted."""
    if n_episodes < 2:
        raise McrlInputError("cross-fitting a Q model on two folds of the episodes needs at least 2 episodes")
    in_first = random_half(n_episodes, rng)
    return np.flatnonzero(in_first), np.flatnonzero(~in_first)


@dataclass(frozen=True, eq=False)
class PreparedEstimators:
    """Estimators set up on one off-policy batch: what a bootstrap resamples and intervals read.

    Attributes:
        estimators: the requested names.
        n_episodes: episodes of the batch (the bootstrap's sample size); every estimator uses all of them.
        main: the kernel inputs over all episodes, with the doubly robust corrections when they are wanted.
        q_models: the Q model(s) of the doubly robust estimators: ``(Q,)`` given, ``(Q_a, Q_b)`` cross-fitted on
            the two folds, or ``()``.
        q_source: ``"given"``, how they were cross-fitted, or ``""``.
        split_variance: the doubly robust terms carry the repeated-split variance (:func:`mean_of_splits`: a Q
            cross-fitted over several splits with the fits' influence).
    """

    estimators: tuple[str, ...]
    n_episodes: int
    main: KernelInputs
    q_models: tuple[np.ndarray, ...]
    q_source: str
    split_variance: bool = False

    def resampled_values(self, counts: np.ndarray) -> np.ndarray:
        """float64 ``[len(estimators), n_resamples]``: the estimates for each row of ``counts``
        (``[n_resamples, n_episodes]``)."""
        out = self.main.resampled_values(counts)
        return out[:, [ESTIMATORS.index(name) for name in self.estimators]].T

    def values(self, counts: np.ndarray | None = None) -> dict[str, float]:
        counts = np.ones((1, self.n_episodes)) if counts is None else np.asarray(counts, np.float64)[None, :]
        return dict(zip(self.estimators, self.resampled_values(counts)[:, 0].tolist(), strict=True))

    def terms(self) -> EpisodeTerms:
        """Per-episode terms of each estimator (see :func:`episode_terms_kernel`), with the estimates (those of
        :meth:`values`: the same pass and kernel), the pass's diagnostics and returns."""
        values, terms, diagnostics = self.main.terms()
        columns = {name: ESTIMATORS.index(name) for name in self.estimators}
        return EpisodeTerms({name: terms[j] for name, j in columns.items()},
                            {name: float(values[j]) for name, j in columns.items()}, diagnostics, terms[ON_POLICY])


@dataclass(frozen=True, eq=False)
class EpisodeTerms:
    """Per-episode quantities of a :class:`PreparedEstimators`.

    Attributes:
        by_estimator: name -> float64 terms whose mean is the estimate (see :func:`episode_terms_kernel`).
        values: name -> the estimate.
        diagnostics: float64 ``[n_episodes, 4]`` of all episodes (see :func:`episode_terms_kernel`).
        returns: float64 ``[n_episodes]``, ``G_i`` of all episodes.
    """

    by_estimator: dict[str, np.ndarray]
    values: dict[str, float]
    diagnostics: np.ndarray
    returns: np.ndarray

    @property
    def used_weights(self) -> np.ndarray:
        """The episode weights as used (after clipping and truncation)."""
        return np.exp(self.diagnostics[:, 3])


def prepare_estimators(data: OffPolicyBatch, estimators=ESTIMATORS[1:], *, gamma: float = 1.0,
                       clip: float | None = None, truncate: float | None = None, q_model: np.ndarray | None = None,
                       seed: SeedLike | np.random.Generator = 0, split: tuple[np.ndarray, np.ndarray] | None = None,
                       fit_counts: np.ndarray | None = None, splits: list | None = None,
                       cross_fit_splits: int | None = None) -> PreparedEstimators:
    """Check the options and set up the kernel inputs of ``estimators`` on ``data``.

    Without ``q_model``, the doubly robust estimators are cross-fitted: Q is fitted on each of two random folds of
    the episodes and each episode is corrected with the Q of the other fold (:func:`cross_fitted_corrections`),
    averaged over ``cross_fit_splits`` random splits (by default as many as :func:`random_splits` allows for a
    tabular Q, 1 for the LSTD-Q fit of vector observations; drawn from ``seed``, an int, a SeedSequence or a
    Generator), or over the given ``splits`` (a list of fold pairs), or the one ``split``; ``fit_counts`` weight the
    fits.
    """
    estimators = check_estimators(estimators)
    gamma = check_gamma(gamma)
    log_clip, log_cap = check_threshold(clip, "clip"), check_threshold(truncate, "truncate")
    if "on-policy" in estimators:
        check_on_policy(data)
    n = data.episodes.n_episodes
    wants_dr = any(name in DOUBLY_ROBUST for name in estimators)
    if wants_dr and not data.has_q_model:
        raise McrlInputError("dr and wdr need the target policy's probabilities (a policy table) or a Q model of "
                             "the observations, not only logged target log-probabilities")
    if not wants_dr:
        return PreparedEstimators(estimators, n, KernelInputs.of(data, gamma, log_clip, log_cap, None), (), "")
    if q_model is None and data.step_values is not None:
        main = KernelInputs.of(data, gamma, log_clip, log_cap, corrections=step_dr_corrections(data, gamma))
        return PreparedEstimators(estimators, n, main, (), f"given: {data.step_values.name} (per step)")
    if q_model is not None:
        q = check_q_model(q_model, data)
        main = KernelInputs.of(data, gamma, log_clip, log_cap, q)
        return PreparedEstimators(estimators, n, main, (q,), "given")
    if split is not None:
        splits = [split]
    elif splits is None:
        if cross_fit_splits is None and data.target_probs is None:
            cross_fit_splits = 1  # an LSTD-Q split builds two dense systems (0.09 s on 27,000 steps): one unless asked
        splits = random_splits(n, data.episodes.n_steps, as_generator(seed), cross_fit_splits, fit_size(data))
    weights = np.ones(n) if fit_counts is None else check_counts(fit_counts, n)
    folds = splits[0]
    if len(splits) == 1:
        how = f"on each of two random folds of {len(folds[0])} and {len(folds[1])} episodes and used on the other"
    else:
        how = (f"on each fold of {len(splits)} random splits into two folds of {len(folds[0])} and {len(folds[1])} "
               f"episodes, each episode corrected with the mean of the {len(splits)} Qs fitted without it")
    unit = bool(np.all(weights == 1.0))
    split_variance = unit and len(splits) > 1  # the terms then carry it (mean_of_splits)
    influence_note = f"; {Q_INFLUENCE_NOTE}" if unit else ""
    if data.target_probs is None:  # vector observations: a linear Q fitted on them (mcrl.ope._fitted_q)
        e = data.episodes
        step_weights = used_step_weights(data.log_ratio, e.offsets, log_clip, log_cap) if unit else None
        observations = data.step_observations
        x = q_features(observations.features, observations.observation, observations.probs.shape[1])
        fits = [fitted_step_values(observations, e.action, e.reward, e.offsets, f, gamma, weights,
                                   step_weights=step_weights, x=x) for f in splits]
        corrections = [step_dr_corrections(data, gamma, values) for values, _, _ in fits]
        if unit:
            corrections = [(delta, v_start + influence) for (delta, v_start), (_, _, influence)
                           in zip(corrections, fits, strict=True)]
        main = KernelInputs.of(data, gamma, log_clip, log_cap,
                               corrections=mean_of_splits(data, corrections, gamma, log_clip, log_cap, unit))
        return PreparedEstimators(estimators, n, main, tuple(theta for _, thetas, _ in fits for theta in thetas),
                                  f"cross-fitted: linear fitted-Q evaluation (LSTD-Q) on "
                                  f"{data.step_observations.features} features of the observations, fitted "
                                  f"{how}{influence_note}", split_variance)
    corrections, q_models = repeated_cross_fitted_corrections(data, splits, gamma, weights, log_clip, log_cap, unit)
    main = KernelInputs.of(data, gamma, log_clip, log_cap, corrections=corrections)
    return PreparedEstimators(estimators, n, main, q_models,
                              f"cross-fitted: fitted (every-visit weighted IS) {how}{influence_note}",
                              split_variance)


def estimate(data: OffPolicyBatch, estimator: str, *, gamma: float = 1.0, clip: float | None = None,
             truncate: float | None = None, q_model: np.ndarray | None = None, counts: np.ndarray | None = None,
             seed: SeedLike | np.random.Generator = 0,
             cross_fit_splits: int | None = None) -> float:
    """The value of ``data``'s target policy by one estimator (see the module docstring for the equations).

    Args:
        data: logged episodes and the target's log-probabilities.
        estimator: one of ``ESTIMATORS``.
        gamma: discount in ``[0, 1]``.
        clip: per-step ratio cap ``c``: ``rho_t <- min(rho_t, c)`` (None: no clipping).
        truncate: cap on the cumulative weights ``w_t`` (and so on the episode weight) (None: none).
        q_model: ``Q[s, a]`` for dr / wdr; None cross-fits one on two random folds of the episodes (drawn from
            ``seed``), each episode corrected with the Q of the other fold, averaged over ``cross_fit_splits``
            random splits (default: :func:`random_splits`' budget).
        counts: episode multiplicities (float64 ``[n_episodes]``, default all 1); with cross-fitted Qs they weight
            the fits and the estimate.

    Returns NaN for a self-normalised estimator when every episode has weight 0.
    """
    counts = check_counts(counts, data.episodes.n_episodes)
    prepared = prepare_estimators(data, (estimator,), gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                                  seed=seed, fit_counts=counts, cross_fit_splits=cross_fit_splits)
    return prepared.values(counts)[estimator]


def episode_contributions(data: OffPolicyBatch, estimator: str, *, gamma: float = 1.0, clip: float | None = None,
                          truncate: float | None = None, q_model: np.ndarray | None = None,
                          seed: SeedLike | np.random.Generator = 0,
                          cross_fit_splits: int | None = None) -> np.ndarray:
    """Per-episode terms whose mean is the estimate (float64, one per episode the estimate uses).

    For on-policy, ois, pdis and dr these are the independent contributions (``w_i G_i`` for ois). For wis, wpdis
    and wdr they are delta-method pseudo-values ``estimate + IF_i`` (see :func:`episode_terms_kernel`): their mean
    is the estimate and their variance / n its large-sample variance, but they depend on the whole sample. With
    cross-fitted Qs (dr, wdr without ``q_model``) each episode's term uses the Q of the fold it is not in (the mean
    over the splits) plus, for tabular Qs, its influence through the Q it fitted (:mod:`mcrl.ope._q_influence`).
    """
    prepared = prepare_estimators(data, (estimator,), gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                                  seed=seed, cross_fit_splits=cross_fit_splits)
    return prepared.terms().by_estimator[estimator]


@dataclass(frozen=True)
class ClippingReport:
    """How much weight clipping and truncation removed, and the bias it can cause.

    Attributes:
        clip: the per-step ratio cap (``rho_t <- min(rho_t, clip)``), or None.
        truncate: the cap on the cumulative weights ``w_t``, or None.
        steps_clipped_share: share of the steps whose ratio exceeded ``clip``.
        episodes_affected_share: share of the episodes with a clipped step or a truncated weight.
        removed_weight_share: ``sum_i (w_i - w~_i) / sum_i w_i``, the share of the total episode weight removed
            (``w`` unclipped, ``w~`` as used).
        mean_removed_weight: ``(1/n) sum_i (w_i - w~_i)``, an estimate of ``E[w - w~]``.
        ois_bias_bound: ``mean_removed_weight * max_i |G_i|``, a plug-in estimate of the bound
            ``|E[(w - w~) G]| <= E[w - w~] max |G|`` on the bias of ois.
        bias: the same in words.
    """

    clip: float | None
    truncate: float | None
    steps_clipped_share: float
    episodes_affected_share: float
    removed_weight_share: float
    mean_removed_weight: float
    ois_bias_bound: float
    bias: str

    @property
    def active(self) -> bool:
        return self.clip is not None or self.truncate is not None


def log_sum_exp(x: np.ndarray) -> float:
    top = np.max(x) if len(x) else -np.inf
    if not np.isfinite(top):
        return float(top)
    return float(top + np.log(np.sum(np.exp(x - top))))


def clipping_report(clip: float | None, truncate: float | None, diagnostics: np.ndarray, returns: np.ndarray,
                    n_steps: int) -> ClippingReport:
    """The :class:`ClippingReport` of a pass's diagnostics (see :func:`episode_terms_kernel`) and returns ``G_i``."""
    if clip is None and truncate is None:
        return ClippingReport(None, None, 0.0, 0.0, 0.0, 0.0, 0.0, "no clipping or truncation: no bias from it")
    log_raw, log_used = diagnostics[:, 0], diagnostics[:, 3]
    n = len(log_raw)
    affected = (diagnostics[:, 1] > 0) | (diagnostics[:, 2] > 0)
    removed = np.full(n, -np.inf)
    lower = affected & (log_raw > -np.inf)
    with np.errstate(divide="ignore"):
        removed[lower] = log_raw[lower] + np.log(-np.expm1(np.minimum(log_used[lower] - log_raw[lower], 0.0)))
    log_removed, log_total = log_sum_exp(removed), log_sum_exp(log_raw)
    share = float(np.exp(log_removed - log_total)) if log_total > -np.inf else 0.0
    mean_removed = float(np.exp(log_removed - np.log(n)))
    bound = mean_removed * float(np.max(np.abs(returns)))
    steps = float(diagnostics[:, 1].sum() / n_steps)
    return clipping_summary(clip, truncate, steps, float(affected.mean()), share, mean_removed, bound)


def clipping_summary(clip: float | None, truncate: float | None, steps: float, affected: float, share: float,
                     mean_removed: float, bound: float) -> ClippingReport:
    """The :class:`ClippingReport` of clipped weights (its fields, see there) with its sentence on the bias; shared
    by :func:`clipping_report` and the streaming one."""
    bias = (
        f"clipping lowers importance weights, so the estimates are biased: with non-negative rewards ois and pdis "
        f"are biased downward, ois by at most E[w - w_clipped] max|G| (estimated {bound:.3g}); self-normalised and "
        f"doubly robust estimates move toward the behaviour policy's value. {share:.3%} of the episode weight was "
        f"removed ({affected:.2%} of the episodes, {steps:.2%} of the steps clipped)"
    )
    return ClippingReport(None if clip is None else float(clip), None if truncate is None else float(truncate),
                          float(steps), float(affected), float(share), float(mean_removed), float(bound), bias)


def episode_log_weights(data, *, clip: float | None = None, truncate: float | None = None) -> np.ndarray:
    """float64 ``[n_episodes]``: ``log w_e = min(sum_t min(log rho_t, log clip), log truncate)`` of an
    :class:`~mcrl.ope._data.OffPolicyBatch`, the episode weights the estimators use (``-inf`` for weight 0)."""
    log_clip, log_cap = check_threshold(clip, "clip"), check_threshold(truncate, "truncate")
    offsets = data.episodes.offsets
    log_w = np.add.reduceat(np.minimum(data.log_ratio, log_clip), offsets[:-1])
    return np.minimum(log_w, log_cap)
