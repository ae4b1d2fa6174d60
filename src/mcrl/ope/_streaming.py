"""Off-policy evaluation of logs larger than memory: estimates, t intervals and diagnostics from a stream of chunks.

Every chunk (an :class:`~mcrl.ope._data.OffPolicyBatch` of whole episodes, e.g. from
:func:`~mcrl.ope._loading.iter_evaluation_chunks`) goes once through one compiled kernel
(:func:`stream_kernel`) that adds its episodes to fixed-size sufficient statistics; the chunk is then dropped.
The statistics carry on from chunk to chunk exactly as they would over one array of every episode, so the
estimates at the end are those of the whole log:

* the per-time-step table of :func:`~mcrl.ope._estimators.weighted_sums_kernel` (``[max_length, 8]``): each row
  is a set of sums ``exp(M_t) S_t`` with ``M_t`` the largest log weight added so far, and an episode of a later
  chunk raises ``M_t`` and rescales ``S_t`` the same way (adding the chunks' tables at the larger shift,
  ``S = S_a exp(M_a - M) + S_b exp(M_b - M)``, is the same merge). :func:`~mcrl.ope._estimators.values_kernel`
  turns the table into the seven estimates of the in-memory pass;
* for the t intervals of the unbiased estimators (on-policy, ois, pdis, dr), the count, mean and sum of squared
  deviations of the per-episode terms ``x_i`` (Welford 1962), in log space as ``exp(K) mean'`` and
  ``exp(2K) M2'`` with ``K`` the largest ``log |x_i|`` so far, so terms ``w_i G_i`` with ``w_i = e^500`` (squares
  beyond float64) still give a standard error; ``se = sqrt(M2 / (n (n - 1)))``;
* for wis, the delta-method variance from one-pass weighted sums in log space: with episode weights ``w_i``,
  ``W = sum w_i``, ``W2 = sum w_i^2``, the ``w^2``-weighted mean ``m2`` of ``G`` and ``S2 = sum w_i^2 (G_i -
  m2)^2`` (West 1979), the influence values ``IF_i = n w_i (G_i - wis) / W`` have ``sum IF_i^2 = n^2 (S2 +
  W2 (m2 - wis)^2) / W^2``: the t interval on the pseudo-values ``wis + IF_i`` of the in-memory path, without
  keeping them;
* for wpdis and wdr the influence value of an episode needs the *final* per-step normalisers ``D_t``, ``theta_t``,
  ``beta_t`` (:func:`~mcrl.ope._estimators.episode_terms_kernel`), and its square summed over episodes is a
  quadratic form over pairs of steps: ``max_length^2`` sums, too many for 10,000-step episodes, and no honest
  linearisation avoids them. So these intervals take one more pass with the finished table's normalisers
  (:func:`influence_moments_kernel`), which gives exactly the in-memory pseudo-values; without it
  (``self_normalised_intervals=False``) they are reported as not available;
* the diagnostics that are sums, extremes or log-sums over episodes or steps (all of
  :func:`~mcrl.ope._diagnostics.diagnose` but the weight quantiles, which need every weight): Kish ESS, largest
  weight share, zero weights, ESS over ``t``, lengths, support and logged-probability checks;
* the clipping report (steps and episodes clipped, log-sums of removed and unclipped weights, ``max |G|``).

Doubly robust estimators need a Q model. Given (``q_model``), everything runs in the first pass. Otherwise Q is
fitted in the first pass (every-visit weighted IS, :func:`~mcrl.ope._estimators.fit_q_kernel`, whose
``[n_states, n_actions]`` sums merge by log shifts) on the episodes at **even positions** of the stream (0, 2,
...), and dr and wdr are estimated in a second pass on the episodes at odd positions: a split fixed in advance, so
a rerun gives the same answer and no episode both fits Q and is evaluated with it. (The in-memory path draws a
random half; with ``split=`` set to the even and odd positions it gives the same numbers.)

Passes after the first read a spill of the four columns they need (:class:`Spill`, about 19 bytes per step, in a
temporary folder deleted at the end) when the source is a one-shot iterator or a file, so a log is read and
checked once. Passes: 1, plus 1 for a fitted Q, plus 1 for the wpdis / wdr intervals (2 more for wdr with a fitted
Q, whose normalisers are final only after the second pass).

Memory: the chunk being processed plus statistics sized by the longest episode (the per-step rows) and by
``n_states * n_actions`` (the Q fit and the logged-probability checks), never by the number of episodes or steps
(:attr:`StreamStatistics.nbytes`).

Intervals in streaming mode are Student t on the per-episode terms, the ``ci="t"`` intervals of
:func:`~mcrl.ope._intervals.evaluate_estimators` (equal to them up to rounding). The bootstrap (resampling whole
episodes), the empirical Bernstein bound and HCOPE (which need every term, or a split chosen on part of them) stay
in memory. See docs/ope-scale.md.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numba as nb
import numpy as np
import scipy.stats

from mcrl._errors import McrlInputError
from mcrl._log_checks import LARGEST as LARGEST_ID
from mcrl._log_checks import (
    agreed_slots,
    episode_flags,
    flat_state,
    loaded_scan,
    record_failures,
    stored_scan,
)
from mcrl._policies import PROBABILITY_TOLERANCE
from mcrl._prediction import check_gamma
from mcrl._spaces import StateSpace
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._diagnostics import (
    WEIGHT_QUANTILES,
    Diagnostics,
    DiagnosticThresholds,
    behavior_pairs_kernel,
    ess_collapse_step,
    kish_ess,
    length_summary,
    log_relevance,
    percent_keys,
    probability_checks,
    running_counts,
    support_summary,
    warnings_of,
)
from mcrl.ope._estimators import (
    DELTA,
    DOUBLY_ROBUST,
    DR,
    END_RETURN,
    END_WEIGHT,
    ESTIMATORS,
    N_COLUMNS,
    NO_WEIGHT,
    ON_POLICY_TOLERANCE,
    REWARD,
    SHIFT,
    V_START,
    WDR,
    WEIGHT,
    ClippingReport,
    add_episode_end,
    add_step,
    check_estimators,
    check_q_model,
    check_threshold,
    clipping_summary,
    ended_suffixes,
    exp_any,
    exp_nonpositive,
    fit_q_kernel,
    step_normalisers,
    values_kernel,
)
from mcrl.ope._intervals import (
    CI_ASSUMPTIONS,
    DEFAULT_ESTIMATORS,
    ESTIMATOR_ASSUMPTIONS,
    SHARED_ASSUMPTION,
    Estimate,
    check_confidence,
)

if TYPE_CHECKING:  # pragma: no cover
    from mcrl.ope._loading import Skipped

# Rows of the moments table: the per-episode terms whose count, mean and squared deviations the t intervals read.
# Unbiased estimators: their contributions; wpdis, wdr: influence values (their pseudo-values minus the estimate).
TERM_ROWS = {"on-policy": 0, "ois": 1, "pdis": 2, "dr": 3, "wpdis": 4, "wdr": 5}
N_TERM_ROWS = 6
# Columns of a moments row: the terms are exp(TERM_SHIFT) times values whose mean and sum of squared deviations
# are TERM_MEAN and TERM_M2 (the latter a multiple of exp(2 TERM_SHIFT)).
TERM_COUNT, TERM_SHIFT, TERM_MEAN, TERM_M2 = range(4)
# The weighted sums of wis, multiples of exp(W_SHIFT) (W2_*: of exp(2 W_SHIFT)): W_SUM = sum w, W2_SUM = sum w^2,
# W2_MEAN = the w^2-weighted mean return (not scaled), W2_M2 = sum w^2 (G - W2_MEAN)^2.
W_SHIFT, W_SUM, W2_SUM, W2_MEAN, W2_M2 = range(5)
# The clipping sums: steps clipped, episodes affected, log-sums (shift, scaled sum) of the weight removed and of
# the unclipped weights, and max |G|.
CLIPPED_STEPS, AFFECTED, REMOVED_SHIFT, REMOVED_SUM, RAW_SHIFT, RAW_SUM, MAX_ABS_RETURN = range(7)
# Episode counts of the diagnostics: terminated and truncated episodes, episodes whose weight was truncated,
# episodes of weight 0, the largest log episode weight, the largest log rho_t (before clipping).
N_TERMINATED, N_TRUNCATED, N_CAPPED, N_ZERO_WEIGHT, MAX_LOG_W, MAX_LOG_RHO = range(6)

DEFAULT_THRESHOLDS = DiagnosticThresholds()
LOG_FLOAT_MAX = math.log(np.finfo(np.float64).max)

STREAM_CHUNK_ROWS = 1 << 18
"""Rows per chunk of :func:`evaluate_log`: peak memory grows with it, speed does not (docs/ope-scale.md)."""


# ---------------------------------------------------------------------------------------------------------------
# Kernels and their NumPy twins
# ---------------------------------------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def welford_push(moments, row, x_shift, x_scaled):
    """Add the term ``x = x_scaled * exp(x_shift)`` to ``moments[row]`` (columns ``TERM_*``).

    Welford's update ``n += 1; d = x - mean; mean += d / n; M2 += d (x - mean)`` on values divided by
    ``exp(TERM_SHIFT)``, the shift raised (rescaling mean and M2) when ``|x|`` exceeds it.
    """
    m = moments[row]
    x = 0.0
    if x_scaled != 0.0:
        log_abs = x_shift + np.log(abs(x_scaled))
        if log_abs > m[TERM_SHIFT]:
            scale = exp_nonpositive(m[TERM_SHIFT] - log_abs)
            m[TERM_MEAN] *= scale
            m[TERM_M2] *= scale * scale
            m[TERM_SHIFT] = log_abs
        x = x_scaled * exp_any(x_shift - m[TERM_SHIFT])
    m[TERM_COUNT] += 1.0
    d = x - m[TERM_MEAN]
    m[TERM_MEAN] += d / m[TERM_COUNT]
    m[TERM_M2] += d * (x - m[TERM_MEAN])


@nb.njit(cache=True, inline="always")
def log_sum_push(sums, shift, total, log_x):
    """Add ``exp(log_x)`` to the log-space sum ``exp(sums[shift]) * sums[total]``."""
    if log_x == -np.inf:
        return
    if log_x > sums[shift]:
        sums[total] *= exp_nonpositive(sums[shift] - log_x)
        sums[shift] = log_x
    sums[total] += exp_nonpositive(log_x - sums[shift])


@nb.njit(cache=True, inline="always")
def weighted_push(weighted, log_w, g):
    """Add an episode of log weight ``log_w`` and return ``g`` to the wis sums (columns ``W_*``): West's (1979)
    weighted update of the ``w^2``-weighted mean and squared deviations."""
    if log_w == -np.inf:
        return
    if log_w > weighted[W_SHIFT]:
        scale = exp_nonpositive(weighted[W_SHIFT] - log_w)
        weighted[W_SUM] *= scale
        weighted[W2_SUM] *= scale * scale
        weighted[W2_M2] *= scale * scale
        weighted[W_SHIFT] = log_w
    w = exp_nonpositive(log_w - weighted[W_SHIFT])
    weighted[W_SUM] += w
    u = w * w
    if u > 0.0:
        weighted[W2_SUM] += u
        d = g - weighted[W2_MEAN]
        weighted[W2_MEAN] += d * u / weighted[W2_SUM]
        weighted[W2_M2] += u * d * (g - weighted[W2_MEAN])


NEW_EPISODE = (0.0, 0.0, 0.0, 0.0, 1.0, 0.0, NO_WEIGHT, 0.0, 0.0, 0, False)
"""The running sums of an episode before its first step (see :func:`clipped_step`)."""
LOG_W_T, DISCOUNT = 2, 4
"""Positions of ``log w_t`` and ``gamma^t`` in the running sums."""


@nb.njit(cache=True, inline="always")
def clipped_step(x, log_clip, log_cap, running):
    """The running sums after the weight part of a step with ``x = log rho_t``: ``log w`` (clipped ratios), ``log w``
    unclipped, ``log w_t`` (truncated), steps clipped, capped.

    ``running`` is ``(log w, log w unclipped, log w_t, w_t at the table row's shift, gamma^t, G so far, shift,
    pdis, dr, steps clipped, capped)`` (:data:`NEW_EPISODE` before the first step); pdis and dr are multiples of
    ``exp(shift)``, the episode's largest ``log w_t`` so far. A step is ``clipped_step``, then the table row's
    sums (in each kernel: they touch arrays), then :func:`returns_step`.
    """
    log_w, log_raw, _, w, discount, g, shift, pdis, dr, n_clipped, capped = running
    log_raw += x
    if x > log_clip:
        x = log_clip
        n_clipped += 1
    log_w += x
    log_w_t = log_w
    if log_w_t > log_cap:
        log_w_t = log_cap
        capped = True
    return log_w, log_raw, log_w_t, w, discount, g, shift, pdis, dr, n_clipped, capped


@nb.njit(cache=True, inline="always")
def returns_step(w, r, d, gamma, with_dr, running):
    """The running sums after the return part of a step (``w`` its weight at the table row's shift, ``r = R_{t+1}``,
    ``d = delta_t``): pdis and dr at the episode's shift, ``G``, ``gamma^{t+1}``."""
    log_w, log_raw, log_w_t, _, discount, g, shift, pdis, dr, n_clipped, capped = running
    if log_w_t > -np.inf:
        if log_w_t > shift:
            scale = exp_nonpositive(shift - log_w_t)
            pdis *= scale
            dr *= scale
            shift = log_w_t
        u = discount * exp_nonpositive(log_w_t - shift)
        pdis += u * r
        if with_dr:
            dr += u * d
    g += discount * r
    return log_w, log_raw, log_w_t, w, discount * gamma, g, shift, pdis, dr, n_clipped, capped


@nb.njit(cache=True, inline="always")
def episode_push(table, length_counts, episode_counts, moments, weighted, clipping, length, c, with_dr, v_0,
                 running):
    """Add an episode of ``length`` steps, whose last step returned ``running``, to the per-episode
    statistics (the end rows of the table, the moments, the wis and clipping sums, the counts but the flags')."""
    _, log_raw, log_w_t, w, _, g, shift, pdis, dr, n_clipped, capped = running
    add_episode_end(table, length - 1, w, g, c)
    length_counts[length] += 1
    episode_counts[N_CAPPED] += capped
    if log_w_t == -np.inf:
        episode_counts[N_ZERO_WEIGHT] += 1.0
    episode_counts[MAX_LOG_W] = max(episode_counts[MAX_LOG_W], log_w_t)
    welford_push(moments, 0, 0.0, g)
    welford_push(moments, 1, log_w_t, g if log_w_t > -np.inf else 0.0)
    welford_push(moments, 2, shift, pdis)
    if with_dr:
        if shift > 0.0:
            welford_push(moments, 3, shift, dr + v_0 * exp_nonpositive(-shift))
        else:
            welford_push(moments, 3, 0.0, v_0 + dr * exp_nonpositive(shift))
    weighted_push(weighted, log_w_t, g)
    clipping[CLIPPED_STEPS] += n_clipped
    if n_clipped > 0 or capped:
        clipping[AFFECTED] += 1.0
        if log_raw > -np.inf:
            log_sum_push(clipping, REMOVED_SHIFT, REMOVED_SUM,
                         log_raw + np.log(-np.expm1(min(log_w_t - log_raw, 0.0))))
    log_sum_push(clipping, RAW_SHIFT, RAW_SUM, log_raw)
    clipping[MAX_ABS_RETURN] = max(clipping[MAX_ABS_RETURN], abs(g))


@nb.njit(cache=True, nogil=True, fastmath={"contract"})
def stream_kernel(log_ratio, reward, delta, v_start, terminated, truncated, offsets, counts, gamma, log_clip,
                  log_cap, with_dr, table, totals, square_t, length_counts, episode_counts, moments, weighted,
                  clipping):
    """Add the episodes with ``counts[i] = 1`` (0: skipped) of one chunk to the running statistics, in one pass.

    Per step, as :func:`~mcrl.ope._estimators.weighted_sums_kernel` (notation of :mod:`mcrl.ope._estimators`):
    ``table`` (``[>= max_length, 8]``, its columns) and ``totals[V_START]``, continuing from their contents, plus
    ``square_t[t] = sum w_t^2`` at the table's shift ``2 M_t`` (the per-decision ESS). Per episode:

    * ``moments`` (``[6, 4]``, rows ``TERM_ROWS``, columns ``TERM_*``): :func:`welford_push` of ``G`` (on-policy),
      ``w G`` (ois), ``sum_t gamma^t w_t R_t`` (pdis) and, ``with_dr``, ``V(S_0) + sum_t gamma^t w_t delta_t``
      (dr), the last two summed with the episode's running maximum ``log w_t`` as their shift;
    * ``weighted`` (``[5]``): :func:`weighted_push` of ``(log w, G)``;
    * ``clipping`` (``[7]``): steps with ``rho_t > clip``, episodes clipped or truncated, the log-sums of
      ``w_unclipped - w`` and of ``w_unclipped``, and ``max |G|``;
    * ``length_counts[T] += 1`` (``[>= max_length + 1]``) and ``episode_counts`` (``[6]``, ``N_TERMINATED`` ...;
      the flags ``terminated``, ``truncated`` are read at each episode's last step unless they are empty).

    ``log_ratio``, ``reward``: ``[n_steps]``; ``offsets``: ``[n_episodes + 1]``; ``counts``: float64
    ``[n_episodes]``; ``delta`` ``[n_steps]`` and ``v_start`` ``[n_episodes]`` are read only ``with_dr``.
    """
    with_flags = len(terminated) > 0
    v_start_sum = 0.0
    max_log_rho = episode_counts[MAX_LOG_RHO]
    for i in range(len(offsets) - 1):
        c = counts[i]
        if c == 0.0:
            continue
        lo, hi = offsets[i], offsets[i + 1]
        running = NEW_EPISODE
        for k in range(lo, hi):
            t = k - lo
            x = log_ratio[k]
            max_log_rho = max(max_log_rho, x)
            running = clipped_step(x, log_clip, log_cap, running)
            r, d = reward[k], delta[k] if with_dr else 0.0
            w, scale = add_step(table, t, running[LOG_W_T], c, running[DISCOUNT], r)
            if with_dr:
                table[t, DELTA] += w * running[DISCOUNT] * d
            if scale != 1.0:
                square_t[t] *= scale * scale
            square_t[t] += w * w
            running = returns_step(w, r, d, gamma, with_dr, running)
        v_0 = v_start[i] if with_dr else 0.0
        v_start_sum += c * v_0
        episode_push(table, length_counts, episode_counts, moments, weighted, clipping, hi - lo, c, with_dr, v_0,
                     running)
        if with_flags:
            episode_counts[N_TERMINATED] += terminated[hi - 1]
            episode_counts[N_TRUNCATED] += truncated[hi - 1]
    episode_counts[MAX_LOG_RHO] = max_log_rho
    totals[V_START] += v_start_sum


def stream_twin(log_ratio, reward, delta, v_start, terminated, truncated, offsets, counts, gamma, log_clip, log_cap,
                with_dr, max_length) -> dict:
    """NumPy twin of :func:`stream_kernel` from empty statistics, in linear space (weights within float64).

    Returns a dict: ``table`` (``[max_length, 7]``, the table's columns after ``SHIFT`` as plain sums),
    ``v_start_sum``, ``square_t``, ``length_counts``, ``episode_counts`` (``[6]``); ``terms`` (name -> the
    per-episode terms of on-policy, ois, pdis and, ``with_dr``, dr); ``weighted`` = ``(sum w, sum w^2,
    sum w^2 G / sum w^2, sum w^2 (G - that)^2)``; ``clipping`` = ``(steps clipped, episodes affected,
    sum (w_unclipped - w), sum w_unclipped, max |G|)``.
    """
    table, square_t = np.zeros((max_length, N_COLUMNS - 1)), np.zeros(max_length)
    length_counts, episode_counts = np.zeros(max_length + 1, np.int64), np.zeros(6)
    episode_counts[[MAX_LOG_W, MAX_LOG_RHO]] = -np.inf
    terms = {name: [] for name in ("on-policy", "ois", "pdis", "dr")}
    w_final, w_raw, returns, affected, n_clipped, v_start_sum = [], [], [], [], 0, 0.0
    for i in np.flatnonzero(counts):
        lo, hi = offsets[i], offsets[i + 1]
        x = log_ratio[lo:hi]
        uncapped = np.cumsum(np.minimum(x, log_clip))
        w_t = np.exp(np.minimum(uncapped, log_cap))
        discount = gamma ** np.arange(hi - lo)
        r = reward[lo:hi]
        g = float(np.sum(discount * r))
        steps = np.arange(hi - lo)
        table[steps, WEIGHT - 1] += w_t
        table[steps, REWARD - 1] += w_t * discount * r
        square_t[steps] += w_t**2
        if with_dr:
            table[steps, DELTA - 1] += w_t * discount * delta[lo:hi]
            terms["dr"].append(v_start[i] + float(np.sum(discount * w_t * delta[lo:hi])))
            v_start_sum += v_start[i]
        end = hi - lo - 1
        table[end, END_WEIGHT - 1:] += (w_t[-1], w_t[-1] * g, g, 1.0)
        length_counts[hi - lo] += 1
        if len(terminated):
            episode_counts[N_TERMINATED] += terminated[hi - 1]
            episode_counts[N_TRUNCATED] += truncated[hi - 1]
        episode_counts[N_CAPPED] += bool((uncapped > log_cap).any())
        episode_counts[N_ZERO_WEIGHT] += w_t[-1] == 0.0
        episode_counts[MAX_LOG_W] = max(episode_counts[MAX_LOG_W], math.log(w_t[-1]) if w_t[-1] > 0 else -np.inf)
        episode_counts[MAX_LOG_RHO] = max(episode_counts[MAX_LOG_RHO], float(x.max()))
        terms["on-policy"].append(g)
        terms["ois"].append(w_t[-1] * g)
        terms["pdis"].append(float(np.sum(discount * w_t * r)))
        clipped = int(np.count_nonzero(x > log_clip))
        n_clipped += clipped
        affected.append(clipped > 0 or bool((uncapped > log_cap).any()))
        w_final.append(w_t[-1])
        w_raw.append(math.exp(float(np.sum(x))))
        returns.append(g)
    w, g, raw, affected = np.array(w_final), np.array(returns), np.array(w_raw), np.array(affected, bool)
    w2 = w * w
    mean_w2 = float(np.sum(w2 * g) / np.sum(w2))
    return {
        "table": table, "v_start_sum": v_start_sum, "square_t": square_t, "length_counts": length_counts,
        "episode_counts": episode_counts, "terms": {name: np.array(x) for name, x in terms.items() if x},
        "weighted": (float(w.sum()), float(w2.sum()), mean_w2, float(np.sum(w2 * (g - mean_w2) ** 2))),
        "clipping": (n_clipped, int(affected.sum()), float(np.sum((raw - w)[affected])), float(raw.sum()),
                     float(np.abs(g).max())),
    }


# The entries of the ``running`` array of scan_stream_kernel: the episode's running sums (the tuple of clipped_step),
# then its steps so far, the flags of the last row seen, and the longest episode of the block (its steps).
RUNNING_SUMS, POSITION, LAST_TERMINATED, LAST_TRUNCATED, LONGEST = 0, 11, 12, 13, 14
N_RUNNING = 15
# The entries of ``pair_small``: steps with log b < log_small, those of them with pi > 0, the smallest log b of a
# step with pi > 0.
N_SMALL, N_SMALL_TARGET_POSITIVE, MIN_LOGP_TARGET_POSITIVE = range(3)


def new_running() -> np.ndarray:
    """float64 ``[N_RUNNING]``: the ``running`` array of :func:`scan_stream_kernel` at the start of a block."""
    running = np.zeros(N_RUNNING)
    running[:POSITION] = NEW_EPISODE
    return running


@nb.njit(cache=True, inline="always")
def loaded_running(running):
    """The :func:`clipped_step` tuple held in ``running[:POSITION]``."""
    return (running[0], running[1], running[2], running[3], running[4], running[5], running[6], running[7],
            running[8], np.int64(running[9]), running[10] != 0.0)


@nb.njit(cache=True, nogil=True, fastmath={"contract"})
def scan_stream_kernel(episode, t, components, sizes, starts, action, n_actions, reward, terminated, truncated, prob,
                       logp, defined, log_probs, offset, last, gamma, log_clip, log_cap, log_small, carry, first,
                       running, table, square_t, length_counts, episode_counts, moments, weighted, clipping,
                       pair_count, pair_min, pair_max, pair_small):
    """:func:`~mcrl._log_checks.scan_rows`, the per-step log ratio and :func:`stream_kernel` (without a Q model,
    every count 1) and :func:`~mcrl.ope._diagnostics.behavior_pairs_kernel` in one pass over one segment of a block
    of whole episodes (block rows ``offset ..``), with no decoded column written in between.

    The arguments up to ``log_probs`` and ``carry``, ``first`` are those of ``scan_rows`` (a target policy is
    required); ``log rho_t = log pi(A_t | S_t) - log b(A_t | S_t)``, with ``log b = log(prob)`` when ``logp`` is
    absent. The statistics arrays are those of ``stream_kernel`` (``table`` and ``square_t`` with rows for the
    block's longest episode: a longer episode leaves them unfinished, and ``running[LONGEST]`` says how many rows
    the block needs) and of ``behavior_pairs_kernel`` (``pair_*``, ``pair_small``). ``running`` (``new_running()``
    at the block's start) carries the episode in progress from one segment to the next; the block's last segment
    (``last``) adds its last episode.

    The statistics are those of the clean block only if ``first`` records no failure: the caller keeps a copy.
    """
    has_prob, has_logp = len(prob) > 0, len(logp) > 0
    slots = agreed_slots(has_prob, has_logp, sizes, n_actions)
    agreed_logp, agreed_prob = np.full(slots, np.nan), np.full(slots, np.nan)
    n_rows = len(square_t)
    scan = loaded_scan(carry)
    episode_sums = loaded_running(running)
    position, longest = np.int64(running[POSITION]), np.int64(running[LONGEST])
    last_terminated, last_truncated = running[LAST_TERMINATED], running[LAST_TRUNCATED]
    max_log_rho = episode_counts[MAX_LOG_RHO]
    n_small, n_small_positive = pair_small[N_SMALL], pair_small[N_SMALL_TARGET_POSITIVE]
    min_logp_positive = pair_small[MIN_LOGP_TARGET_POSITIVE]
    for j in range(len(episode)):
        i = offset + j
        # The checks of scan_rows, in the same order and kept as a copy (see there for why).
        s, outside = flat_state(components, sizes, starts, j)
        a = action[j]
        bad_action = (a < 0) | (a >= n_actions)
        a = 0 if bad_action else a
        r = reward[j]
        bad_reward = not np.isfinite(r)
        b = np.nan
        bad_prob = bad_logp = disagree = False
        if has_prob:
            b = prob[j]
            bad_prob = not ((b > 0) & (b <= 1))
        if has_logp:
            lp = logp[j]
            bad_logp = not (np.isfinite(lp) & (lp <= 0))
            if has_prob:
                slot = (s * n_actions + a) & (slots - 1)
                if not (agreed_logp[slot] == lp and agreed_prob[slot] == b):
                    disagree = np.abs(np.exp(lp) - b) > PROBABILITY_TOLERANCE
                    if not disagree:
                        agreed_logp[slot], agreed_prob[slot] = lp, b
            b = lp
        undefined = not defined[s]
        start, unended, out_of_order, bad_start, after_end, duplicate, bad_step, scan = episode_flags(
            episode[j], t[j], terminated[j] | truncated[j], scan)
        if outside | bad_action | bad_reward | bad_prob | bad_logp | disagree | undefined | unended | out_of_order \
                | bad_start | after_end | duplicate | bad_step:
            record_failures(first, i, components, sizes, starts, j, (
                bad_action, bad_reward, bad_prob, bad_logp, disagree, undefined, out_of_order, bad_start, after_end,
                duplicate, bad_step, unended))

        log_b = b if has_logp else np.log(b)
        log_pi = log_probs[s, a]
        x = log_pi - log_b
        if start and position > 0:
            if position <= n_rows:
                episode_push(table, length_counts, episode_counts, moments, weighted, clipping, position, 1.0,
                             False, 0.0, episode_sums)
            episode_counts[N_TERMINATED] += last_terminated
            episode_counts[N_TRUNCATED] += last_truncated
            episode_sums = NEW_EPISODE
            position = 0
        if position < n_rows:  # the statistics of stream_kernel's step, with c = 1 and no Q model (see there)
            t_k = position
            max_log_rho = max(max_log_rho, x)
            episode_sums = clipped_step(x, log_clip, log_cap, episode_sums)
            w, scale = add_step(table, t_k, episode_sums[LOG_W_T], 1.0, episode_sums[DISCOUNT], r)
            if scale != 1.0:
                square_t[t_k] *= scale * scale
            square_t[t_k] += w * w
            episode_sums = returns_step(w, r, 0.0, gamma, False, episode_sums)
        position += 1
        longest = max(longest, position)
        last_terminated, last_truncated = terminated[j], truncated[j]
        pair = s * n_actions + a
        pair_count[pair] += 1
        if log_b < pair_min[pair]:
            pair_min[pair] = log_b
        if log_b > pair_max[pair]:
            pair_max[pair] = log_b
        if log_b < log_small:
            n_small += 1.0
            if x > -np.inf:
                n_small_positive += 1.0
        if log_b < min_logp_positive and x > -np.inf:
            min_logp_positive = log_b
    if last and position > 0:
        if position <= n_rows:
            episode_push(table, length_counts, episode_counts, moments, weighted, clipping, position, 1.0, False,
                         0.0, episode_sums)
        episode_counts[N_TERMINATED] += last_terminated
        episode_counts[N_TRUNCATED] += last_truncated
    episode_counts[MAX_LOG_RHO] = max_log_rho
    pair_small[N_SMALL], pair_small[N_SMALL_TARGET_POSITIVE] = n_small, n_small_positive
    pair_small[MIN_LOGP_TARGET_POSITIVE] = min_logp_positive
    stored_scan(carry, scan)
    (running[0], running[1], running[2], running[3], running[4], running[5], running[6], running[7], running[8],
     running[9], running[10]) = episode_sums
    running[POSITION], running[LONGEST] = position, longest
    running[LAST_TERMINATED], running[LAST_TRUNCATED] = last_terminated, last_truncated


@nb.njit(cache=True, nogil=True, fastmath={"contract"})
def influence_moments_kernel(log_ratio, reward, delta, v_start, offsets, include, gamma, log_clip, log_cap, with_dr,
                             log_d, theta, beta, n, v_start_mean, moments):
    """Add the wpdis and (``with_dr``) wdr influence values of the included episodes to ``moments`` (rows 4, 5).

    ``IF_i = n sum_t w_i,min(t, T_i - 1) (gamma^t R_it [t < T_i] - theta_t) / D_t`` for wpdis and the same with
    ``delta``, ``beta`` plus ``V(S_i0) - mean V(S_0)`` for wdr, as in
    :func:`~mcrl.ope._estimators.episode_terms_kernel` but with the normalisers ``log_d``, ``theta``, ``beta``
    (:func:`~mcrl.ope._estimators.step_normalisers`) of the whole stream's table, ``n`` its number of episodes and
    ``v_start_mean`` its mean ``V(S_0)``; the steps after an episode's end are summed in closed form
    (:func:`~mcrl.ope._estimators.ended_suffixes`). ``include``: bool ``[n_episodes]``.
    """
    rho, s_theta, s_beta = ended_suffixes(log_d, theta, beta)
    for i in range(len(offsets) - 1):
        if not include[i]:
            continue
        lo, hi = offsets[i], offsets[i + 1]
        log_w = 0.0
        log_w_t = 0.0
        discount = 1.0
        wpdis = 0.0
        wdr = 0.0
        for k in range(lo, hi):
            t = k - lo
            log_w += min(log_ratio[k], log_clip)
            log_w_t = min(log_w, log_cap)
            relative = exp_nonpositive(log_w_t - log_d[t]) if log_w_t > -np.inf else 0.0
            wpdis += relative * (discount * reward[k] - theta[t])
            if with_dr:
                wdr += relative * (discount * delta[k] - beta[t])
            discount *= gamma
        length = hi - lo
        frozen = exp_nonpositive(log_w_t + rho[length]) if log_w_t > -np.inf and rho[length] > -np.inf else 0.0
        welford_push(moments, 4, 0.0, n * (wpdis - frozen * s_theta[length]))
        if with_dr:
            welford_push(moments, 5, 0.0, (v_start[i] - v_start_mean) + n * (wdr - frozen * s_beta[length]))


def influence_twin(log_ratio, reward, delta, v_start, offsets, include, gamma, log_clip, log_cap, with_dr,
                   log_d, theta, beta, n, v_start_mean) -> dict[str, np.ndarray]:
    """NumPy twin of :func:`influence_moments_kernel`: the influence values themselves, every episode padded to
    ``len(log_d)`` steps with its final weight and reward 0 (Thomas 2015's absorbing state)."""
    horizon = len(log_d)
    out = {"wpdis": [], "wdr": []}
    d = np.exp(log_d)
    discount = gamma ** np.arange(horizon)
    for i in np.flatnonzero(include):
        lo, hi = offsets[i], offsets[i + 1]
        pad = horizon - (hi - lo)
        w = np.exp(np.minimum(np.cumsum(np.minimum(log_ratio[lo:hi], log_clip)), log_cap))
        with np.errstate(invalid="ignore", divide="ignore"):
            share = np.where(d > 0, np.concatenate([w, np.full(pad, w[-1])]) / d, 0.0)
        r = np.concatenate([reward[lo:hi], np.zeros(pad)])
        out["wpdis"].append(n * float(np.sum(share * (discount * r - theta))))
        if with_dr:
            dl = np.concatenate([delta[lo:hi], np.zeros(pad)])
            out["wdr"].append((v_start[i] - v_start_mean) + n * float(np.sum(share * (discount * dl - beta))))
    return {name: np.array(x) for name, x in out.items() if x}


@nb.njit(cache=True, nogil=True)
def dr_corrections_kernel(reward, state, action, offsets, q, v, gamma, delta, v_start):
    """``delta_t = R_{t+1} - Q(S_t, A_t) + gamma V(S_{t+1})`` (``V = 0`` after an episode's last step) into
    ``delta`` (``[n_steps]``) and ``V(S_0)`` into ``v_start`` (``[n_episodes]``), with ``v[s] = sum_a pi(a | s)
    Q(s, a)``. Twin: :func:`mcrl.ope._estimators.dr_corrections` (the same operations, so the same bits)."""
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        v_start[i] = v[state[lo]]
        for k in range(lo, hi):
            v_next = v[state[k + 1]] if k + 1 < hi else 0.0
            delta[k] = reward[k] - q[state[k], action[k]] + gamma * v_next


# ---------------------------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------------------------

def new_moments() -> np.ndarray:
    moments = np.zeros((N_TERM_ROWS, 4))
    moments[:, TERM_SHIFT] = NO_WEIGHT
    return moments


def new_weighted() -> np.ndarray:
    return np.array([NO_WEIGHT, 0.0, 0.0, 0.0, 0.0])


def new_clipping() -> np.ndarray:
    return np.array([0.0, 0.0, NO_WEIGHT, 0.0, NO_WEIGHT, 0.0, 0.0])


def new_episode_counts() -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, 0.0, -np.inf, -np.inf])


def empty_table(n_rows: int) -> np.ndarray:
    """A per-time-step table with no episode added."""
    table = np.zeros((n_rows, N_COLUMNS))
    table[:, SHIFT] = NO_WEIGHT
    return table


def grown(x: np.ndarray, n_rows: int, fill) -> np.ndarray:
    """``x`` with at least ``n_rows`` rows, new rows set to ``fill`` (``x`` itself if it is long enough)."""
    if len(x) >= n_rows:
        return x
    extra = np.empty((n_rows - len(x), *x.shape[1:]), x.dtype)
    extra[...] = fill
    return np.concatenate([x, extra])


def merged_q_sums(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``(q_num, q_den, shift)`` of :func:`~mcrl.ope._estimators.fit_q_kernel` over the episodes of both: the
    sums of each pair added at the larger shift."""
    shift = np.maximum(a[2], b[2])
    scale_a, scale_b = np.exp(a[2] - shift), np.exp(b[2] - shift)
    return a[0] * scale_a + b[0] * scale_b, a[1] * scale_a + b[1] * scale_b, shift


def merged_moments(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Moments rows (``[k, 4]``, columns ``TERM_*``) of the terms of both: Chan, Golub and LeVeque's (1979) pairwise
    update ``n = n_a + n_b``, ``mean = mean_a + d n_b / n``, ``M2 = M2_a + M2_b + d^2 n_a n_b / n`` (``d = mean_b -
    mean_a``), on values rescaled to the larger shift."""
    out = np.empty_like(a)
    for k in range(len(a)):
        ra, rb = a[k], b[k]
        if rb[TERM_COUNT] == 0 or ra[TERM_COUNT] == 0:
            out[k] = ra if rb[TERM_COUNT] == 0 else rb
            continue
        shift = max(ra[TERM_SHIFT], rb[TERM_SHIFT])
        sa, sb = math.exp(ra[TERM_SHIFT] - shift), math.exp(rb[TERM_SHIFT] - shift)
        na, nb = ra[TERM_COUNT], rb[TERM_COUNT]
        n = na + nb
        d = rb[TERM_MEAN] * sb - ra[TERM_MEAN] * sa
        out[k] = (n, shift, ra[TERM_MEAN] * sa + d * nb / n,
                  ra[TERM_M2] * sa * sa + rb[TERM_M2] * sb * sb + d * d * na * nb / n)
    return out


def merged_weighted(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The wis sums (columns ``W_*``) of both: West's weighted form of the pairwise update, weights ``w^2``."""
    shift = max(a[W_SHIFT], b[W_SHIFT])
    sa, sb = math.exp(a[W_SHIFT] - shift), math.exp(b[W_SHIFT] - shift)
    ua, ub = a[W2_SUM] * sa * sa, b[W2_SUM] * sb * sb
    u = ua + ub
    d = b[W2_MEAN] - a[W2_MEAN]
    mean = a[W2_MEAN] + d * ub / u if u > 0.0 else 0.0
    m2 = a[W2_M2] * sa * sa + b[W2_M2] * sb * sb + (d * d * ua * ub / u if u > 0.0 else 0.0)
    return np.array([shift, a[W_SUM] * sa + b[W_SUM] * sb, u, mean, m2])


def merged_log_sum(a_shift: float, a_sum: float, b_shift: float, b_sum: float) -> tuple[float, float]:
    """``(shift, scaled sum)`` of ``exp(a_shift) a_sum + exp(b_shift) b_sum``."""
    shift = max(a_shift, b_shift)
    return shift, a_sum * math.exp(a_shift - shift) + b_sum * math.exp(b_shift - shift)


@dataclass(eq=False)
class Sums:
    """The statistics one :func:`stream_kernel` pass accumulates (arrays as documented there)."""

    table: np.ndarray = field(default_factory=lambda: empty_table(0))
    totals: np.ndarray = field(default_factory=lambda: np.zeros(1))
    square_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    length_counts: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    episode_counts: np.ndarray = field(default_factory=new_episode_counts)
    moments: np.ndarray = field(default_factory=new_moments)
    weighted: np.ndarray = field(default_factory=new_weighted)
    clipping: np.ndarray = field(default_factory=new_clipping)

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in vars(self).values())

    def add(self, columns: ChunkColumns, counts: np.ndarray, delta: np.ndarray, v_start: np.ndarray,
            terminated: np.ndarray, truncated: np.ndarray, gamma: float, log_clip: float, log_cap: float,
            with_dr: bool) -> None:
        """Run :func:`stream_kernel` on a chunk (rows grown to its longest episode first)."""
        rows = columns.max_length
        self.table = grown(self.table, rows, (NO_WEIGHT,) + (0.0,) * (N_COLUMNS - 1))
        self.square_t = grown(self.square_t, rows, 0.0)
        self.length_counts = grown(self.length_counts, rows + 1, 0)
        stream_kernel(columns.log_ratio, columns.reward, delta, v_start, terminated, truncated, columns.offsets,
                      counts, gamma, log_clip, log_cap, with_dr, self.table, self.totals, self.square_t,
                      self.length_counts, self.episode_counts, self.moments, self.weighted, self.clipping)

    def merged(self, other: Sums) -> Sums:
        """The sums of this stream followed by ``other``'s: what one :func:`stream_kernel` pass over both gives (up
        to the order of additions). Per-step rows are added at the larger shift ``S = S_a exp(M_a - M) + S_b
        exp(M_b - M)``, counts added, extremes taken, moments merged pairwise (:func:`merged_moments`)."""
        rows = max(len(self.table), len(other.table))
        fill = (NO_WEIGHT,) + (0.0,) * (N_COLUMNS - 1)
        ta, tb = grown(self.table, rows, fill), grown(other.table, rows, fill)
        qa, qb = grown(self.square_t, rows, 0.0), grown(other.square_t, rows, 0.0)
        shift = np.maximum(ta[:, SHIFT], tb[:, SHIFT])
        sa, sb = np.exp(ta[:, SHIFT] - shift)[:, None], np.exp(tb[:, SHIFT] - shift)[:, None]
        table = np.empty_like(ta)
        table[:, SHIFT] = shift
        table[:, WEIGHT:END_RETURN] = ta[:, WEIGHT:END_RETURN] * sa + tb[:, WEIGHT:END_RETURN] * sb
        table[:, END_RETURN:] = ta[:, END_RETURN:] + tb[:, END_RETURN:]
        n_lengths = max(len(self.length_counts), len(other.length_counts))
        counts = np.concatenate([self.episode_counts[:MAX_LOG_W] + other.episode_counts[:MAX_LOG_W],
                                 np.maximum(self.episode_counts[MAX_LOG_W:], other.episode_counts[MAX_LOG_W:])])
        a, b = self.clipping, other.clipping
        clipping = np.array([a[CLIPPED_STEPS] + b[CLIPPED_STEPS], a[AFFECTED] + b[AFFECTED],
                             *merged_log_sum(a[REMOVED_SHIFT], a[REMOVED_SUM], b[REMOVED_SHIFT], b[REMOVED_SUM]),
                             *merged_log_sum(a[RAW_SHIFT], a[RAW_SUM], b[RAW_SHIFT], b[RAW_SUM]),
                             max(a[MAX_ABS_RETURN], b[MAX_ABS_RETURN])])
        return Sums(table, self.totals + other.totals, qa * sa[:, 0] ** 2 + qb * sb[:, 0] ** 2,
                    grown(self.length_counts, n_lengths, 0) + grown(other.length_counts, n_lengths, 0), counts,
                    merged_moments(self.moments, other.moments), merged_weighted(self.weighted, other.weighted),
                    clipping)

    def values(self) -> np.ndarray:
        """float64 ``[7]``: :func:`values_kernel` of the table."""
        out = np.empty(len(ESTIMATORS))
        values_kernel(self.table, self.totals, *(np.empty(len(self.table)) for _ in range(3)), out)
        return out


@dataclass(eq=False)
class PairSums:
    """The logged-probability statistics of :func:`~mcrl.ope._diagnostics.behavior_pairs_kernel`, merged: per
    ``(s, a)`` pair (``[n_states * n_actions]``) visits, smallest and largest ``log b``; small-probability counts."""

    log_small: float
    count: np.ndarray | None = None
    logp_min: np.ndarray | None = None
    logp_max: np.ndarray | None = None
    n_small: int = 0
    n_small_target_positive: int = 0
    min_logp_target_positive: float = math.inf

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.count, self.logp_min, self.logp_max) if x is not None)

    def add(self, data: OffPolicyBatch) -> None:
        e = data.episodes
        count, logp_min, logp_max, n_small, n_small_positive, min_logp_positive = behavior_pairs_kernel(
            e.state, e.action, e.behavior_logp, data.log_ratio, e.state_space.n, e.n_actions, self.log_small)
        if self.count is None:
            self.count, self.logp_min, self.logp_max = count, logp_min, logp_max
        else:
            self.count += count
            np.minimum(self.logp_min, logp_min, out=self.logp_min)
            np.maximum(self.logp_max, logp_max, out=self.logp_max)
        self.n_small += int(n_small)
        self.n_small_target_positive += int(n_small_positive)
        self.min_logp_target_positive = min(self.min_logp_target_positive, float(min_logp_positive))

    def merged(self, other: PairSums) -> PairSums:
        """The pair sums of both streams (visits added, extremes taken)."""
        if self.log_small != other.log_small:
            raise McrlInputError("statistics counted small behaviour probabilities with different thresholds")
        return PairSums(self.log_small, self.count + other.count, np.minimum(self.logp_min, other.logp_min),
                        np.maximum(self.logp_max, other.logp_max), self.n_small + other.n_small,
                        self.n_small_target_positive + other.n_small_target_positive,
                        min(self.min_logp_target_positive, other.min_logp_target_positive))


@dataclass(eq=False)
class StreamStatistics:
    """Fixed-size sufficient statistics of a stream of off-policy chunks (see the module docstring).

    Built by :func:`stream_statistics`; :meth:`estimates` and :meth:`diagnostics` finish them.

    Attributes:
        estimators, gamma, clip, truncate: as requested.
        log_clip, log_cap: ``log`` of the thresholds (``inf`` for none).
        q_model: the Q model of dr / wdr (given or fitted), or None.
        q_source: how it was obtained (``""`` without one).
        state_space, n_actions, target_probs: of the first chunk (every chunk must agree).
        n_episodes, n_steps, n_dr_episodes: episodes and steps of the stream, and the episodes dr / wdr use.
        passes: passes made over the chunks; spill_nbytes: bytes of the spill the later passes read (0: none).
        main: the sums of every episode (with the Q model's corrections when it was given).
        dr: the sums of the episodes at odd positions with the fitted Q, or None.
        pairs: the logged-probability sums.
        influence_done: the estimators whose influence moments (rows of ``main.moments``) are complete.
        notes: facts about the run that qualify the intervals.
    """

    estimators: tuple[str, ...]
    gamma: float
    clip: float | None
    truncate: float | None
    log_clip: float
    log_cap: float
    pairs: PairSums
    q_model: np.ndarray | None = None
    q_source: str = ""
    state_space: StateSpace | None = None
    n_actions: int = 0
    target_probs: np.ndarray | None = None
    n_episodes: int = 0
    n_steps: int = 0
    n_dr_episodes: int = 0
    passes: int = 0
    spill_nbytes: int = 0
    main: Sums = field(default_factory=Sums)
    dr: Sums | None = None
    influence_done: set[str] = field(default_factory=set)
    notes: list[str] = field(default_factory=list)

    @property
    def nbytes(self) -> int:
        """Bytes held by the statistics' arrays: set by the longest episode and the spaces, not the log's size."""
        extra = [x.nbytes for x in (self.q_model, self.target_probs) if x is not None]
        return self.main.nbytes + (self.dr.nbytes if self.dr else 0) + self.pairs.nbytes + sum(extra)

    @property
    def fitted_q(self) -> bool:
        return self.dr is not None

    def values(self) -> dict[str, float]:
        """The point estimates from the tables (the doubly robust ones of the odd positions with a fitted Q)."""
        out = self.main.values()
        if self.fitted_q:
            out[[DR, WDR]] = self.dr.values()[[DR, WDR]]
        return {name: float(out[ESTIMATORS.index(name)]) for name in self.estimators}

    def episodes_used(self, name: str) -> int:
        return self.n_dr_episodes if name in DOUBLY_ROBUST else self.n_episodes

    def term_moments(self, name: str) -> np.ndarray:
        source = self.dr if name == "dr" and self.fitted_q else self.main
        return source.moments[TERM_ROWS[name]]

    def clipping_report(self) -> ClippingReport:
        """The :class:`~mcrl.ope._estimators.ClippingReport` of the in-memory path, from the streamed sums."""
        return streamed_clipping_report(self.clip, self.truncate, self.main.clipping, self.n_episodes, self.n_steps)

    def estimates(self, confidence: float = 0.95) -> dict[str, Estimate]:
        """Every requested estimate with a Student t interval (see the module docstring for which exist)."""
        confidence = check_confidence(confidence)
        values = self.values()
        clipping = self.clipping_report()
        results = {}
        for name in self.estimators:
            notes = list(self.notes)
            n = self.episodes_used(name)
            if name in ("wpdis", "wdr"):
                if name in self.influence_done:
                    mean_if, se, _ = term_mean_and_se(self.term_moments(name))
                    center = values[name] + mean_if
                    notes.append("delta-method pseudo-values from a further pass with the final per-step normalisers")
                else:
                    center, se = math.nan, math.nan
                    notes.append(f"interval not available in streaming mode without a further pass: {name}'s "
                                 "influence values need the final per-step normalisers (use "
                                 "self_normalised_intervals=True, or the in-memory path)")
            elif name == "wis":
                center, se = values[name], wis_standard_error(self.main.weighted, self.n_episodes, values[name])
                notes.append("delta-method standard error from one-pass weighted sums of w, w^2 and w^2 G")
            else:
                center, se, _ = term_mean_and_se(self.term_moments(name))
                if not math.isfinite(se) and n >= 2:
                    notes.append("the mean or spread of the per-episode terms is beyond float64: no interval")
            low, high = student_t_interval(center, se, n, confidence)
            results[name] = Estimate(name, values[name], float(se), (low, high), "t", confidence, n, self.gamma,
                                     tuple(self.assumptions(name, clipping)), clipping, tuple(notes))
        return results

    def assumptions(self, name: str, clipping: ClippingReport) -> list[str]:
        out = [ESTIMATOR_ASSUMPTIONS[name], SHARED_ASSUMPTION]
        if name in DOUBLY_ROBUST:
            if self.fitted_q:
                out.append(f"Q {self.q_source}; the estimate uses the other {self.n_dr_episodes} episodes (odd "
                           "positions) and its interval is conditional on that Q")
            else:
                out.append("Q given; it must not have been fitted on these episodes for the unbiasedness to hold")
        truncated = int(self.main.episode_counts[N_TRUNCATED])
        if truncated:
            out.append(f"{truncated} episodes were cut by a step limit: they count as ending at the cut, so this "
                       "estimates the return up to the cut")
        if clipping.active:
            out.append(clipping.bias)
        out.append(CI_ASSUMPTIONS["t"])
        return out

    def merged(self, other: StreamStatistics) -> StreamStatistics:
        """The statistics of this stream followed by ``other`` (e.g. two partitions of a log evaluated apart):
        equal, up to the order of additions, to :func:`stream_statistics` over the chunks of both in that order.

        Both must have the same estimators, gamma, clip, truncate, spaces, target and Q model (given, or none: a Q
        fitted on one part is not the Q of the whole, so statistics with a fitted Q are refused). Point estimates,
        the intervals of on-policy, ois, wis, pdis and dr, and the diagnostics are then complete; the wpdis / wdr
        influence moments need the merged normalisers, so they are dropped: compute them with
        :meth:`influence_moments` on each part and add them with :meth:`with_influence_moments`.
        ``a + b`` is ``a.merged(b)``.
        """
        if not isinstance(other, StreamStatistics):
            return NotImplemented
        for attribute in ("estimators", "gamma", "clip", "truncate", "state_space", "n_actions"):
            if getattr(self, attribute) != getattr(other, attribute):
                raise McrlInputError(f"cannot merge stream statistics with different {attribute}: "
                                     f"{getattr(self, attribute)!r} and {getattr(other, attribute)!r}")
        if self.fitted_q or other.fitted_q:
            raise McrlInputError("cannot merge stream statistics with a Q fitted on each part: fit Q first (or give "
                                 "it) and pass it as q_model to every part")
        for attribute in ("target_probs", "q_model"):
            a, b = getattr(self, attribute), getattr(other, attribute)
            if (a is None) != (b is None) or (a is not None and not np.array_equal(a, b)):
                raise McrlInputError(f"cannot merge stream statistics with different {attribute}")
        main = self.main.merged(other.main)
        main.moments[[TERM_ROWS["wpdis"], TERM_ROWS["wdr"]]] = new_moments()[:2]
        return StreamStatistics(
            self.estimators, self.gamma, self.clip, self.truncate, self.log_clip, self.log_cap,
            self.pairs.merged(other.pairs), self.q_model, self.q_source, self.state_space, self.n_actions,
            self.target_probs, self.n_episodes + other.n_episodes, self.n_steps + other.n_steps,
            self.n_dr_episodes + other.n_dr_episodes, max(self.passes, other.passes),
            self.spill_nbytes + other.spill_nbytes, main, None, set(),
            list(dict.fromkeys([*self.notes, *other.notes, "merged from statistics of parts of the stream"])))

    __add__ = merged

    def influence_moments(self, chunks: Iterable) -> np.ndarray:
        """Moments rows (``[6, 4]``; rows ``wpdis`` and ``wdr`` filled) of the wpdis / wdr influence values of the
        episodes of ``chunks`` (OffPolicyBatch or ChunkColumns; a part of the stream) with these (finished,
        merged) statistics' per-step normalisers: one more pass over that part."""
        with_dr = "wdr" in self.estimators
        normalisers = finished_normalisers(self.main, self.n_episodes)
        v = (self.target_probs * self.q_model).sum(axis=1) if with_dr else None
        moments = new_moments()
        for chunk in chunks:
            columns = chunk if isinstance(chunk, ChunkColumns) else ChunkColumns.of(chunk)
            if columns.n_episodes == 0:
                continue
            delta, v_start = columns.corrections(self.q_model if with_dr else None, v, self.gamma)
            influence_moments_kernel(columns.log_ratio, columns.reward, delta, v_start, columns.offsets,
                                     np.ones(columns.n_episodes, bool), self.gamma, self.log_clip, self.log_cap,
                                     with_dr, *normalisers, moments)
        return moments

    def with_influence_moments(self, *parts: np.ndarray) -> StreamStatistics:
        """These statistics with the influence moments of :meth:`influence_moments` of every part added; wpdis
        (and wdr) get their interval once the parts cover every episode."""
        rows = [TERM_ROWS["wpdis"], TERM_ROWS["wdr"]]
        moments = self.main.moments[rows]
        for part in parts:
            moments = merged_moments(moments, part[rows])
        main = dataclasses.replace(self.main, moments=self.main.moments.copy())
        main.moments[rows] = moments
        done = {name for name, row in (("wpdis", moments[0]), ("wdr", moments[1]))
                if name in self.estimators and row[TERM_COUNT] == self.n_episodes}
        return dataclasses.replace(self, main=main, influence_done=self.influence_done | done)

    def diagnostics(self, thresholds: DiagnosticThresholds = DEFAULT_THRESHOLDS) -> Diagnostics:
        """:func:`~mcrl.ope._diagnostics.diagnose` of the whole stream; ``weight_quantiles`` are NaN (they need
        every weight). The small-probability counts were taken with the thresholds given to
        :func:`stream_statistics`; ``thresholds`` sets the warnings."""
        return streamed_diagnostics(self, thresholds)


def exp_or_inf(x: float) -> float:
    return math.exp(x) if x < LOG_FLOAT_MAX else math.inf


def log_of(shift: float, scaled: float) -> float:
    """``log(exp(shift) * scaled)`` for ``scaled >= 0`` (``-inf`` for 0)."""
    return shift + math.log(scaled) if scaled > 0.0 else -math.inf


def term_mean_and_se(row: np.ndarray) -> tuple[float, float, int]:
    """``(mean, standard error s / sqrt(n), n)`` of one moments row (NaN for n < 2 or beyond float64)."""
    n, shift, mean, m2 = int(row[TERM_COUNT]), row[TERM_SHIFT], row[TERM_MEAN], row[TERM_M2]
    if n < 2:
        return math.nan, math.nan, n
    value = math.copysign(exp_or_inf(shift + math.log(abs(mean))), mean) if mean != 0.0 else 0.0
    se = exp_or_inf(shift + 0.5 * math.log(m2 / (n * (n - 1.0)))) if m2 > 0.0 else 0.0
    if not (math.isfinite(value) and math.isfinite(se)):
        return math.nan, math.nan, n
    return value, se, n


def wis_standard_error(weighted: np.ndarray, n: int, wis: float) -> float:
    """``s / sqrt(n)`` of the pseudo-values ``wis + IF_i``, ``IF_i = n w_i (G_i - wis) / W``, from the weighted sums:
    ``sum IF_i^2 = n^2 (S2 + W2 (m2 - wis)^2) / W^2`` (the shifts cancel); NaN for n < 2 or no weight."""
    if n < 2 or not weighted[W_SUM] > 0.0 or not math.isfinite(wis):
        return math.nan
    spread = weighted[W2_M2] + weighted[W2_SUM] * (weighted[W2_MEAN] - wis) ** 2
    return math.sqrt(n / (n - 1.0) * max(spread, 0.0)) / weighted[W_SUM]


def student_t_interval(center: float, se: float, n: int, confidence: float) -> tuple[float, float]:
    """``center -/+ t_{n-1, (1 + confidence)/2} se``, as :func:`~mcrl.ope._intervals.t_interval`."""
    if n < 2 or not (math.isfinite(center) and math.isfinite(se)):
        return math.nan, math.nan
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * se
    return center - half, center + half


def streamed_clipping_report(clip: float | None, truncate: float | None, sums: np.ndarray, n_episodes: int,
                             n_steps: int) -> ClippingReport:
    """:func:`~mcrl.ope._estimators.clipping_report` from the clipping sums of :func:`stream_kernel`."""
    if clip is None and truncate is None:
        return ClippingReport(None, None, 0.0, 0.0, 0.0, 0.0, 0.0, "no clipping or truncation: no bias from it")
    log_removed = log_of(sums[REMOVED_SHIFT], sums[REMOVED_SUM])
    log_total = log_of(sums[RAW_SHIFT], sums[RAW_SUM])
    share = math.exp(log_removed - log_total) if log_total > -math.inf else 0.0
    mean_removed = math.exp(log_removed - math.log(n_episodes))
    bound = mean_removed * sums[MAX_ABS_RETURN]
    return clipping_summary(clip, truncate, sums[CLIPPED_STEPS] / n_steps, sums[AFFECTED] / n_episodes, share,
                            mean_removed, bound)


def streamed_diagnostics(stats: StreamStatistics, thresholds: DiagnosticThresholds) -> Diagnostics:
    """The :class:`~mcrl.ope._diagnostics.Diagnostics` of :func:`~mcrl.ope._diagnostics.diagnose` on the whole
    stream, from the main sums (weight quantiles NaN)."""
    s, n, counts = stats.main, stats.n_episodes, stats.main.episode_counts
    shift = s.table[:, SHIFT]
    with np.errstate(divide="ignore"):
        log_sum_t = np.where(s.table[:, WEIGHT] > 0, shift + np.log(s.table[:, WEIGHT]), -np.inf)
        log_sum_sq_t = np.where(s.square_t > 0, 2 * shift + np.log(s.square_t), -np.inf)
    log_sum_w = log_of(s.weighted[W_SHIFT], s.weighted[W_SUM])
    log_sum_sq_w = log_of(2 * s.weighted[W_SHIFT], s.weighted[W2_SUM])
    ess = float(kish_ess(np.asarray(log_sum_w), np.asarray(log_sum_sq_w)))
    ess_t = kish_ess(log_sum_t, log_sum_sq_t)
    log_target_survival_t = log_sum_t - math.log(n)
    zero = int(counts[N_ZERO_WEIGHT])
    p = stats.pairs
    shape = (stats.state_space.n, stats.n_actions)
    count, logp_min, logp_max = (x.reshape(shape) for x in (p.count, p.logp_min, p.logp_max))
    d = {
        "n_episodes": n, "n_steps": stats.n_steps, "gamma": stats.gamma,
        "clip": None if stats.clip is None else float(stats.clip),
        "truncate": None if stats.truncate is None else float(stats.truncate),
        "ess": ess, "ess_fraction": ess / n,
        "max_weight": math.exp(counts[MAX_LOG_W] - log_sum_w) if zero < n else math.nan,
        "log_max_weight": float(counts[MAX_LOG_W]),
        "weight_quantiles": percent_keys(WEIGHT_QUANTILES, [math.nan] * len(WEIGHT_QUANTILES)),
        "zero_weight_episodes": zero, "zero_weight_share": zero / n,
        "clipped_steps": int(s.clipping[CLIPPED_STEPS]), "capped_episodes": int(counts[N_CAPPED]),
        "max_log_step_ratio": float(counts[MAX_LOG_RHO]),
        "ess_t": ess_t, "n_running_t": running_counts(s.length_counts), "log_target_survival_t": log_target_survival_t,
        "ess_t_collapse_step": ess_collapse_step(ess_t, log_relevance(log_target_survival_t, stats.gamma), n,
                                                 thresholds),
        **length_summary(s.length_counts),
        "n_terminated": int(counts[N_TERMINATED]), "n_truncated": int(counts[N_TRUNCATED]),
        **support_summary(stats.target_probs, count, logp_min, stats.state_space, thresholds),
        "small_behavior_prob_steps": p.n_small,
        "small_behavior_prob_steps_target_positive": p.n_small_target_positive,
        "min_behavior_prob_target_positive": math.exp(p.min_logp_target_positive)
        if p.min_logp_target_positive < math.inf else math.nan,
        **probability_checks(count, logp_min, logp_max, stats.state_space, thresholds),
    }
    return Diagnostics(**d, thresholds=thresholds, warnings=warnings_of(d, thresholds))


# ---------------------------------------------------------------------------------------------------------------
# Chunks, the spill, and the passes
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ChunkColumns:
    """The columns of a chunk that the passes after the first read: float64 ``log_ratio`` and ``reward``, integer
    ``state`` and ``action`` (``[n_steps]``), int64 ``offsets`` (``[n_episodes + 1]``)."""

    log_ratio: np.ndarray
    reward: np.ndarray
    state: np.ndarray
    action: np.ndarray
    offsets: np.ndarray

    @classmethod
    def of(cls, data: OffPolicyBatch) -> ChunkColumns:
        e = data.episodes
        return cls(data.log_ratio, e.reward, e.state, e.action, e.offsets)

    @property
    def n_episodes(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_steps(self) -> int:
        return len(self.log_ratio)

    @property
    def max_length(self) -> int:
        return int(np.diff(self.offsets).max())

    def corrections(self, q: np.ndarray | None, v: np.ndarray | None, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """``(delta [n_steps], V(S_0) [n_episodes])`` of the Q model (empty arrays without one)."""
        if q is None:
            return np.zeros(0), np.zeros(0)
        delta, v_start = np.empty(self.n_steps), np.empty(self.n_episodes)
        dr_corrections_kernel(self.reward, self.state, self.action, self.offsets, q, v, gamma, delta, v_start)
        return delta, v_start


class Spill:
    """The columns of the first pass's chunks in binary files of a temporary folder, read back chunk by chunk.

    Later passes read these instead of the source, so a one-shot iterator needs no second look and a log is read
    and checked once. Per step: ``log rho_t`` and ``R_{t+1}`` (float64), ``S_t`` and ``A_t`` (the smallest integer
    types that hold the spaces); per episode its length; per chunk its numbers of episodes and steps: 19 bytes per
    step for 1,000 states and 4 actions. A writer thread puts the chunks on disk (at most ``SPILL_QUEUE`` waiting),
    so the first pass does not wait for the disk. The folder is deleted by :meth:`close`.
    """

    SPILL_QUEUE = 4

    def __init__(self, directory: str | Path, n_states: int, n_actions: int):
        try:
            self._folder = tempfile.TemporaryDirectory(prefix="mcrl-stream-", dir=directory)
        except OSError as error:
            raise McrlInputError(f"{directory}: cannot make a folder for the spill of the first pass ({error})") \
                from None
        self.dtypes = {"log_ratio": np.dtype(np.float64), "reward": np.dtype(np.float64),
                       "state": np.min_scalar_type(max(n_states - 1, 0)),
                       "action": np.min_scalar_type(max(n_actions - 1, 0)), "lengths": np.dtype(np.int64),
                       "chunks": np.dtype(np.int64)}
        self._paths = {name: Path(self._folder.name) / f"{name}.bin" for name in self.dtypes}
        self._files = {name: open(path, "wb") for name, path in self._paths.items()}
        self._queue: queue.Queue = queue.Queue(maxsize=self.SPILL_QUEUE)
        self._error: McrlInputError | None = None
        self._writer = threading.Thread(target=self._drain, name="mcrl-spill", daemon=True)
        self._writer.start()

    @property
    def nbytes(self) -> int:
        """Bytes on disk."""
        return sum(path.stat().st_size for path in self._paths.values() if path.exists())

    def write(self, columns: ChunkColumns) -> None:
        """Queue a chunk for the writer thread (McrlInputError if an earlier write failed)."""
        if self._error is not None:
            raise self._error
        parts = {"log_ratio": columns.log_ratio, "reward": columns.reward, "state": columns.state,
                 "action": columns.action, "lengths": np.diff(columns.offsets),
                 "chunks": np.array([columns.n_episodes, columns.n_steps])}
        self._queue.put({name: np.asarray(values, dtype=self.dtypes[name]) for name, values in parts.items()})

    def _drain(self) -> None:
        while True:
            parts = self._queue.get()
            if parts is None:
                return
            if self._error is not None:
                continue  # keep taking chunks, so that write() never waits on a dead writer
            try:
                for name, values in parts.items():
                    values.tofile(self._files[name])
            except OSError as error:
                self._error = McrlInputError(f"{self._folder.name}: cannot write the spill of the first pass "
                                             f"({error})")

    def _stop_writer(self) -> None:
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join()
        for file in self._files.values():
            file.close()

    def finish_writing(self) -> None:
        """Wait for the writer; McrlInputError if a write failed."""
        self._stop_writer()
        if self._error is not None:
            raise self._error

    def __iter__(self):
        files = {name: open(path, "rb") for name, path in self._paths.items()}
        try:
            while True:
                record = np.fromfile(files["chunks"], dtype=np.int64, count=2)
                if len(record) < 2:
                    return
                n_episodes, n_steps = (int(x) for x in record)
                lengths = np.fromfile(files["lengths"], dtype=np.int64, count=n_episodes)
                offsets = np.concatenate([[0], np.cumsum(lengths)])
                columns = {name: np.fromfile(files[name], dtype=self.dtypes[name], count=n_steps)
                           for name in ("log_ratio", "reward", "state", "action")}
                yield ChunkColumns(**columns, offsets=offsets)
        finally:
            for file in files.values():
                file.close()

    def close(self) -> None:
        """Stop the writer and delete the folder (never raises for a failed write: :meth:`finish_writing` does)."""
        self._stop_writer()
        self._folder.cleanup()


_END = object()


def prefetched(chunks: Iterable, depth: int = 1) -> Iterator:
    """``chunks`` read ahead by a worker thread, at most ``depth`` chunks waiting: the reader fills the next chunk
    while the kernels (which release the GIL) work on this one. The reader's exceptions are raised here; leaving
    the loop early stops the worker after the chunk it is reading."""
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        iterator = iter(chunks)
        try:
            for chunk in iterator:
                if not put((chunk, None)):
                    return
                del chunk
            put((_END, None))
        except BaseException as error:  # handed to the consumer, which raises it
            put((None, error))
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()  # an abandoned reader cleans up (its quarantine file) in this thread, now

    worker = threading.Thread(target=produce, name="mcrl-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item, error = buffer.get()
            if error is not None:
                raise error
            if item is _END:
                return
            yield item
            del item
    finally:
        stop.set()
        worker.join()


@dataclass(frozen=True, eq=False)
class ScannedChunk:
    """A clean block whose statistics :class:`FusedScan` added while checking it (nothing else to add): its
    counts, and the reader's largest episode id after it."""

    n_episodes: int
    n_steps: int
    largest_id: int


class FusedScan:
    """The first pass over clean Parquet blocks in one compiled pass (:func:`scan_stream_kernel`): the reader's
    checks, ``log rho_t`` and the statistics of :func:`stream_kernel` and of the logged-probability checks, with no
    decoded column in between.

    Called by :meth:`~mcrl.ope._loading.EvaluationChunks.fused_chunks` with each block of whole episodes: returns
    a :class:`ScannedChunk`, or None when the block is not a clean block of the standard columns (nulls, extra
    columns, or a failed check): the statistics are then as before the block, and the reader's NumPy checks take
    it (an error, or the episodes set aside and the rest yielded as an OffPolicyBatch). For evaluations of one
    pass only (see :func:`fused_scan`).
    """

    def __init__(self, stats: StreamStatistics, state_space: StateSpace, n_actions: int,
                 policy_tables: tuple[np.ndarray, np.ndarray], target_probs: np.ndarray | None):
        self.stats, self.state_space, self.n_actions = stats, state_space, n_actions
        self.defined, self.log_probs = policy_tables
        self.target_probs = np.exp(self.log_probs) if target_probs is None else target_probs
        # The main thread is busy with this kernel and the reader's thread with the decode: pyarrow's parallel
        # decode would only compete with the kernel (10-20 % fewer steps per second, docs/ope-scale.md).
        self.parallel_decode = False
        self.sizes = np.array(state_space.sizes, np.int64)
        self.starts = np.array(state_space.starts, np.int64)
        pairs = stats.pairs
        if pairs.count is None:
            n_pairs = state_space.n * n_actions
            pairs.count, pairs.logp_min, pairs.logp_max = (np.zeros(n_pairs, np.int64), np.full(n_pairs, np.inf),
                                                           np.full(n_pairs, -np.inf))

    def _grow(self, rows: int) -> None:
        """Rows of the per-step statistics for episodes of ``rows`` steps."""
        main = self.stats.main
        main.table = grown(main.table, rows, (NO_WEIGHT,) + (0.0,) * (N_COLUMNS - 1))
        main.square_t = grown(main.square_t, rows, 0.0)
        main.length_counts = grown(main.length_counts, rows + 1, 0)

    def _arrays(self) -> list[np.ndarray]:
        main, pairs = self.stats.main, self.stats.pairs
        return [main.table, main.square_t, main.length_counts, main.episode_counts, main.moments, main.weighted,
                main.clipping, pairs.count, pairs.logp_min, pairs.logp_max]

    def prepared(self, piece, columns) -> tuple[list[tuple], int] | None:
        """The block's record batches as NumPy arguments of the kernel (:func:`mcrl._logs.scan_segments`) and its
        longest run of one episode id (the table rows it needs), or None if it is not a block of the standard
        columns without nulls. Run by the reader's worker thread."""
        from mcrl._log_checks import longest_run_kernel
        from mcrl._logs import scan_segments

        segments = scan_segments(piece, columns, self.state_space)
        return None if segments is None else (segments, int(longest_run_kernel(piece.ids)))

    def __call__(self, piece, columns, largest_before: int | None, prepared: tuple[list[tuple], int] | None
                 ) -> ScannedChunk | None:
        from mcrl._log_checks import N_RUNS

        if prepared is None:
            return None
        segments, longest = prepared
        n, main = len(piece), self.stats.main
        rows_before = (main.table, main.square_t, main.length_counts)  # not written when _grow makes new ones
        self._grow(longest)
        saved = [x.copy() for x in self._arrays()]
        first, carry, running, pair_small = self.scanned(segments, n, largest_before)
        if (first >= 0).any() or running[LONGEST] > len(main.table):
            for x, copy in zip(self._arrays(), saved, strict=True):
                np.copyto(x, copy)
            main.table, main.square_t, main.length_counts = rows_before  # sized by the kept episodes only
            return None
        pairs = self.stats.pairs
        pairs.n_small += int(pair_small[N_SMALL])
        pairs.n_small_target_positive += int(pair_small[N_SMALL_TARGET_POSITIVE])
        pairs.min_logp_target_positive = min(pairs.min_logp_target_positive,
                                             float(pair_small[MIN_LOGP_TARGET_POSITIVE]))
        return ScannedChunk(int(carry[N_RUNS]), n, int(carry[LARGEST_ID]))

    def scanned(self, segments: list[tuple], n: int, largest_before: int | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One :func:`scan_stream_kernel` pass over a block's ``segments`` (``n`` rows) into the statistics:
        ``(first, carry, running, pair_small)`` as the kernel leaves them, the block's last row checked for an end
        flag (as :func:`mcrl._logs.scanned_block` does)."""
        from mcrl._log_checks import N_CHECKS, UNENDED, new_carry

        m, main, pairs = len(self.state_space.names), self.stats.main, self.stats.pairs
        carry, first = new_carry(largest_before), np.full(m + N_CHECKS, -1, np.int64)
        running, pair_small = new_running(), np.array([0.0, 0.0, np.inf])
        offset = 0
        for k, segment in enumerate(segments):
            scan_stream_kernel(*segment[:3], self.sizes, self.starts, segment[3], self.n_actions, *segment[4:],
                               self.defined, self.log_probs, offset, k == len(segments) - 1, self.stats.gamma,
                               self.stats.log_clip, self.stats.log_cap, pairs.log_small, carry, first, running,
                               main.table, main.square_t, main.length_counts, main.episode_counts, main.moments,
                               main.weighted, main.clipping, pairs.count, pairs.logp_min, pairs.logp_max, pair_small)
            offset += len(segment[0])
        if not (running[LAST_TERMINATED] or running[LAST_TRUNCATED]) and first[m + UNENDED] < 0:
            first[m + UNENDED] = n - 1
        return first, carry, running, pair_small


class EmptyStream(McrlInputError):
    """The stream yielded no episode."""


def parities(first_position: int, n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """bool ``(even, odd)`` masks of a chunk's episodes by their position in the whole stream."""
    odd = (np.arange(first_position, first_position + n_episodes) % 2).astype(bool)
    return ~odd, odd


def checked_chunk(data, stats: StreamStatistics, wants_dr: bool) -> OffPolicyBatch:
    """A chunk of the first pass, with the checks the in-memory estimators make (rows counted over the stream)."""
    if not isinstance(data, OffPolicyBatch):
        raise McrlInputError(f"a stream chunk must be an OffPolicyBatch, got {type(data).__name__} (the chunk "
                             f"starting at episode {stats.n_episodes})")
    if "on-policy" in stats.estimators:
        off = np.flatnonzero(~(np.abs(data.log_ratio) <= ON_POLICY_TOLERANCE))
        if off.size:
            k = int(off[0])
            raise McrlInputError(f"on-policy estimator needs target == behaviour, but row {stats.n_steps + k} has "
                                 f"pi/b = {np.exp(data.log_ratio[k]):.6g}")
    if wants_dr and data.target_probs is None:
        raise McrlInputError("dr and wdr need the target policy's probabilities (a policy table), "
                             "not only logged target log-probabilities")
    e = data.episodes
    if stats.state_space is not None and (e.state_space, e.n_actions) != (stats.state_space, stats.n_actions):
        raise McrlInputError(f"the chunk starting at episode {stats.n_episodes} has other state or action spaces "
                             "than the first chunk")
    return data


def later_chunks(source, stats: StreamStatistics):
    """``(columns, first episode position)`` of each chunk in a pass after the first: from the spill, or from the
    source again (which must yield the same episodes)."""
    position, rows = 0, 0
    for chunk in source:
        columns = chunk if isinstance(chunk, ChunkColumns) else ChunkColumns.of(chunk)
        if columns.n_episodes == 0:
            continue
        yield columns, position
        position += columns.n_episodes
        rows += columns.n_steps
    if (position, rows) != (stats.n_episodes, stats.n_steps):
        raise McrlInputError(f"the chunks changed between passes: pass {stats.passes + 1} saw {position} episodes "
                             f"and {rows} steps, the first {stats.n_episodes} and {stats.n_steps}")


def fitted_q_sums(columns: ChunkColumns, stats: StreamStatistics, q_sums: tuple[np.ndarray, ...] | None
                  ) -> tuple[np.ndarray, ...]:
    """The Q fit's sums (:func:`~mcrl.ope._estimators.fit_q_kernel`) over the episodes at even positions so far,
    this chunk's added (its first episode is at position ``stats.n_episodes``)."""
    even, _ = parities(stats.n_episodes, columns.n_episodes)
    sums = tuple(np.empty((stats.state_space.n, stats.n_actions)) for _ in range(3))
    fit_q_kernel(columns.log_ratio, columns.reward, columns.state, columns.action, columns.offsets,
                 even.astype(np.float64), stats.gamma, *sums)
    return sums if q_sums is None else merged_q_sums(q_sums, sums)


def first_pass(source, stats: StreamStatistics, wants_dr: bool, fit_q: bool, spill_dir: str | Path | None,
               fused: FusedScan | None = None) -> tuple[tuple[np.ndarray, ...] | None, Spill | None]:
    """The main and pair sums of every episode, the Q fit's sums over the even positions, and (with
    ``spill_dir``) the spill of the columns for the later passes. ``source`` yields OffPolicyBatch chunks, and
    :class:`ScannedChunk` s from ``fused`` (which added their main and pair sums already; one pass only)."""
    q_sums, spill, v = None, None, None
    with_dr = stats.q_model is not None
    try:
        for data in source:
            if isinstance(data, ScannedChunk):
                if stats.state_space is None:
                    stats.state_space, stats.n_actions = fused.state_space, fused.n_actions
                    stats.target_probs = fused.target_probs
                stats.n_episodes += data.n_episodes
                stats.n_steps += data.n_steps
                continue
            data = checked_chunk(data, stats, wants_dr)
            e = data.episodes
            if e.n_episodes == 0:
                continue
            if stats.state_space is None:
                stats.state_space, stats.n_actions, stats.target_probs = e.state_space, e.n_actions, data.target_probs
                if with_dr:
                    stats.q_model = check_q_model(stats.q_model, data)
                    v = (data.target_probs * stats.q_model).sum(axis=1)
                if spill_dir is not None:
                    spill = Spill(spill_dir, e.state_space.n, e.n_actions)
            columns = ChunkColumns.of(data)
            if spill is not None:
                spill.write(columns)
            delta, v_start = columns.corrections(stats.q_model if with_dr else None, v, stats.gamma)
            stats.main.add(columns, np.ones(e.n_episodes), delta, v_start, e.terminated, e.truncated, stats.gamma,
                           stats.log_clip, stats.log_cap, with_dr)
            stats.pairs.add(data)
            if fit_q:
                q_sums = fitted_q_sums(columns, stats, q_sums)
            stats.n_episodes += e.n_episodes
            stats.n_steps += e.n_steps
            del data, e, columns, delta, v_start  # hold no chunk while the next one is read
    except BaseException:
        if spill is not None:
            spill.close()
        raise
    stats.passes += 1
    if spill is not None:
        try:
            spill.finish_writing()
        except BaseException:
            spill.close()
            raise
    if stats.n_episodes == 0:
        raise EmptyStream("the stream has no episodes to evaluate")
    stats.n_dr_episodes = stats.n_episodes // 2 if fit_q else stats.n_episodes
    return q_sums, spill


def dr_pass(source, stats: StreamStatistics, wpdis_influence: bool) -> None:
    """With the fitted Q: the sums of the odd positions (dr, wdr); wpdis's influence values if asked."""
    normalisers = finished_normalisers(stats.main, stats.n_episodes) if wpdis_influence else None
    v = (stats.target_probs * stats.q_model).sum(axis=1)
    dr = Sums(table=empty_table(len(stats.main.table)), square_t=np.zeros(len(stats.main.table)))
    no_flags = np.zeros(0, bool)
    for columns, position in later_chunks(source, stats):
        _, odd = parities(position, columns.n_episodes)
        delta, v_start = columns.corrections(stats.q_model, v, stats.gamma)
        dr.add(columns, odd.astype(np.float64), delta, v_start, no_flags, no_flags, stats.gamma, stats.log_clip,
               stats.log_cap, True)
        if normalisers is not None:
            influence_moments_kernel(columns.log_ratio, columns.reward, delta, v_start, columns.offsets,
                                     np.ones(columns.n_episodes, bool), stats.gamma, stats.log_clip, stats.log_cap,
                                     False, *normalisers, stats.main.moments)
    stats.passes += 1
    stats.dr = dr
    if wpdis_influence:
        stats.influence_done.add("wpdis")


def influence_pass(source, stats: StreamStatistics, names: set[str]) -> None:
    """The influence values of ``names`` (wpdis with the main sums, wdr with the doubly robust ones)."""
    with_dr = "wdr" in names
    on_dr = with_dr and stats.fitted_q
    normalisers = finished_normalisers(stats.dr, stats.n_dr_episodes) if on_dr else finished_normalisers(
        stats.main, stats.n_episodes)
    v = (stats.target_probs * stats.q_model).sum(axis=1) if with_dr else None
    moments = new_moments()  # the kernel fills both rows; only those of ``names`` are kept
    for columns, position in later_chunks(source, stats):
        include = parities(position, columns.n_episodes)[1] if on_dr else np.ones(columns.n_episodes, bool)
        delta, v_start = columns.corrections(stats.q_model if with_dr else None, v, stats.gamma)
        influence_moments_kernel(columns.log_ratio, columns.reward, delta, v_start, columns.offsets, include,
                                 stats.gamma, stats.log_clip, stats.log_cap, with_dr, *normalisers, moments)
    stats.passes += 1
    for name in names:
        stats.main.moments[TERM_ROWS[name]] = moments[TERM_ROWS[name]]
    stats.influence_done |= names


def finished_normalisers(sums: Sums, n: int) -> tuple:
    """``(log_d, theta, beta, n, mean V(S_0))`` of finished sums: the arguments of
    :func:`influence_moments_kernel`."""
    log_d, theta, beta = (np.empty(len(sums.table)) for _ in range(3))
    step_normalisers(sums.table, log_d, theta, beta)
    return log_d, theta, beta, float(n), float(sums.totals[V_START] / n)


FUSED_PAIRS_PER_CHUNK_ROW = 1 / 16
FUSED_PAIRS = 1 << 12
"""The fused first pass copies the pair statistics (``3 n_states n_actions`` numbers) before each block, so it is
used while there are at most ``FUSED_PAIRS`` pairs or ``FUSED_PAIRS_PER_CHUNK_ROW`` per row of a chunk; larger
spaces take the separate kernels."""


def fused_scan(reader, stats: StreamStatistics, one_pass: bool) -> FusedScan | None:
    """The :class:`FusedScan` of a reader's first pass, or None where it does not apply: evaluations of more than
    one pass (``one_pass`` False: the spill and the Q fit would run in the kernel's thread, and the separate kernels,
    spread over two threads, were 15-20 % faster there, docs/ope-scale.md), a source other than Parquet, a target
    given as a column or with behaviour policy ids, log-probabilities of the target outside ``[-inf, 0]``, the
    on-policy estimator (its check of every ratio), a Q model given for dr / wdr (their corrections need the next
    step's state), or a pair table too large to copy per block."""
    tables = reader.policy_tables
    n_pairs = reader.state_space.n * reader.n_actions
    if not one_pass or tables is None or "on-policy" in stats.estimators or stats.q_model is not None \
            or n_pairs > max(FUSED_PAIRS, FUSED_PAIRS_PER_CHUNK_ROW * reader.chunk_rows):
        return None
    return FusedScan(stats, reader.state_space, reader.n_actions, tables, reader.target_probs)


def stream_statistics(chunks: Iterable[OffPolicyBatch], estimators=DEFAULT_ESTIMATORS, *, gamma: float = 1.0,
                      clip: float | None = None, truncate: float | None = None, q_model: np.ndarray | None = None,
                      self_normalised_intervals: bool = True, spill_dir: str | Path | None = None,
                      thresholds: DiagnosticThresholds = DEFAULT_THRESHOLDS) -> StreamStatistics:
    """The statistics of every pass :func:`evaluate_stream` makes over ``chunks`` (see the module docstring).

    Passes after the first read a spill of the columns they need (:class:`Spill`) in ``spill_dir``, or in the
    system's temporary folder when ``chunks`` is a one-shot iterator; otherwise (``spill_dir`` None and ``chunks``
    re-iterable, e.g. a list) they iterate ``chunks`` again, which must then yield the same episodes.
    ``thresholds.small_behavior_prob`` sets what the logged-probability checks count as small.
    """
    return streamed_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                               self_normalised_intervals=self_normalised_intervals, spill_dir=spill_dir,
                               thresholds=thresholds)


def streamed_statistics(chunks, estimators, *, gamma: float, clip: float | None, truncate: float | None,
                        q_model: np.ndarray | None, self_normalised_intervals: bool, spill_dir: str | Path | None,
                        thresholds: DiagnosticThresholds, reader=None) -> StreamStatistics:
    """:func:`stream_statistics`; with ``reader`` (an :class:`~mcrl.ope._loading.EvaluationChunks` over Parquet
    files, ``chunks`` ignored) the first pass takes its clean blocks through :class:`FusedScan` when it can (see
    :func:`fused_scan`), the others as chunks."""
    estimators = check_estimators(estimators)
    gamma = check_gamma(gamma)
    log_clip, log_cap = check_threshold(clip, "clip"), check_threshold(truncate, "truncate")
    wants_dr = any(name in DOUBLY_ROBUST for name in estimators)
    fit_q = wants_dr and q_model is None
    influence = {name for name in ("wpdis", "wdr") if name in estimators} if self_normalised_intervals else set()
    if spill_dir is None and iter(chunks) is chunks and (fit_q or influence):
        spill_dir = tempfile.gettempdir()
    small = thresholds.small_behavior_prob
    stats = StreamStatistics(estimators, gamma, clip, truncate, log_clip, log_cap,
                             PairSums(math.log(small) if small > 0 else -math.inf),
                             q_model=q_model if wants_dr else None, q_source="given" if wants_dr and not fit_q else "")
    spill_dir = spill_dir if fit_q or influence else None
    fused = None if reader is None else fused_scan(reader, stats, one_pass=spill_dir is None)
    if fused is not None:
        chunks = reader.fused_chunks(fused)
    elif reader is not None:
        chunks = prefetched(reader)
    q_sums, spill = first_pass(chunks, stats, wants_dr, fit_q, spill_dir, fused)
    later = chunks if spill is None else spill
    try:
        if fit_q:
            if stats.n_episodes < 2:
                raise McrlInputError("fitting a Q model on half of the episodes needs at least 2 episodes")
            q_num, q_den, _ = q_sums
            with np.errstate(invalid="ignore", divide="ignore"):
                stats.q_model = np.where(q_den > 0, q_num / q_den, 0.0)
            stats.q_source = (f"fitted on {(stats.n_episodes + 1) // 2} episodes (every-visit weighted IS), those "
                              "at even positions")
            dr_pass(later, stats, "wpdis" in influence)
            influence -= stats.influence_done
        if influence:
            influence_pass(later, stats, influence)
    finally:
        if spill is not None:
            stats.spill_nbytes = spill.nbytes
            spill.close()
    stats.notes.append(f"streaming: {stats.passes} pass{'es' if stats.passes > 1 else ''} over the chunks"
                       + (f" (after the first, over a {stats.spill_nbytes / 2**20:.0f} MiB spill of the columns "
                          "they need)" if spill is not None else ""))
    return stats


def evaluate_stream(chunks: Iterable[OffPolicyBatch], estimators=DEFAULT_ESTIMATORS, *, gamma: float = 1.0,
                    clip: float | None = None, truncate: float | None = None, q_model: np.ndarray | None = None,
                    confidence: float = 0.95, self_normalised_intervals: bool = True,
                    spill_dir: str | Path | None = None) -> dict[str, Estimate]:
    """Every requested estimate of a stream of off-policy chunks, with a Student t interval, in bounded memory.

    Args:
        chunks: OffPolicyBatch chunks of whole episodes (one target policy, one state and action space), e.g.
            :func:`~mcrl.ope._loading.iter_evaluation_chunks`.
        estimators: names from :data:`~mcrl.ope._estimators.ESTIMATORS`.
        gamma, clip, truncate: as for :func:`~mcrl.ope._estimators.estimate`.
        q_model: ``Q[s, a]`` for dr / wdr; None fits it on the episodes at even positions and estimates on the odd.
        confidence: the intervals' level in (0, 1).
        self_normalised_intervals: whether wpdis and wdr get their interval from a further pass (else NaN).
        spill_dir: where passes after the first keep the columns they read (see :func:`stream_statistics`).

    The values equal :func:`~mcrl.ope._intervals.evaluate_estimators` on the concatenated chunks (with the even/odd
    split for a fitted Q), and the intervals its ``ci="t"`` ones, up to rounding.
    """
    stats = stream_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                              self_normalised_intervals=self_normalised_intervals, spill_dir=spill_dir)
    return stats.estimates(confidence)


# ---------------------------------------------------------------------------------------------------------------
# From a file
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class LogEvaluation:
    """The result of :func:`evaluate_log`.

    Attributes:
        estimates: estimator name -> :class:`~mcrl.ope._intervals.Estimate` (Student t intervals).
        diagnostics: :class:`~mcrl.ope._diagnostics.Diagnostics` of the kept episodes (weight quantiles NaN).
        n_episodes, n_steps: the episodes and steps evaluated.
        n_rows, n_episodes_read, skipped, quarantine_path, behavior_policy_ids, files, format: from the reader
            (:class:`~mcrl.ope._loading.EvaluationChunks`).
        target_name: the target policy's label.
        passes: passes over the log (the first reads the file, the others its spill).
        seconds: wall time of the whole evaluation, reading included.
        statistics_nbytes: bytes of the streamed statistics (set by the longest episode and the spaces).
        spill_nbytes: bytes of the spill on disk, deleted at the end (0 with one pass).
    """

    estimates: dict[str, Estimate]
    diagnostics: Diagnostics
    n_episodes: int
    n_steps: int
    n_rows: int
    n_episodes_read: int
    skipped: Skipped
    quarantine_path: Path | None
    behavior_policy_ids: dict[str, int]
    files: tuple[Path, ...]
    format: str
    target_name: str
    passes: int
    seconds: float
    statistics_nbytes: int
    spill_nbytes: int

    @property
    def steps_per_second(self) -> float:
        return self.n_steps / self.seconds if self.seconds > 0 else math.inf

    def to_dict(self) -> dict:
        """JSON-ready, with the keys of ``mcrl evaluate --json``."""
        return {
            "n_episodes": self.n_episodes, "n_steps": self.n_steps, "seconds": self.seconds,
            "steps_per_second": self.steps_per_second, "passes": self.passes,
            "estimates": {name: e.to_dict() for name, e in self.estimates.items()},
            "diagnostics": self.diagnostics.to_dict(with_arrays=False),
            "warnings": [w["message"] for w in self.diagnostics.warnings],
            "skipped": {"n_episodes": self.skipped.n_episodes, "n_rows": self.skipped.n_rows},
        }


def evaluate_log(path: str | Path, target, estimators=DEFAULT_ESTIMATORS, *, columns: Mapping[str, str] | None = None,
                 on_bad_episode: str = "error", quarantine_path: str | Path | None = None,
                 state_space: StateSpace | None = None, n_actions: int | None = None, env=None,
                 chunk_rows: int = STREAM_CHUNK_ROWS, gamma: float = 1.0, clip: float | None = None,
                 truncate: float | None = None, q_model: np.ndarray | None = None, confidence: float = 0.95,
                 self_normalised_intervals: bool = True, spill_dir: str | Path | None = None,
                 thresholds: DiagnosticThresholds = DEFAULT_THRESHOLDS) -> LogEvaluation:
    """Evaluate a log of any size: :func:`~mcrl.ope._loading.iter_evaluation_chunks` then :func:`evaluate_stream`.

    ``path``, ``target``, ``columns``, ``on_bad_episode``, ``quarantine_path``, ``state_space``, ``n_actions``,
    ``env`` and ``chunk_rows`` go to the reader, the rest to :func:`stream_statistics`. The log is read and checked
    once, one chunk ahead in a worker thread (:func:`prefetched`); passes after the first (a fitted Q, the wpdis /
    wdr intervals) read a spill of the columns they need in ``spill_dir`` (default: the system's temporary
    folder; about 19 bytes per step, deleted at the end).
    """
    from mcrl.ope._loading import iter_evaluation_chunks

    start = time.perf_counter()
    chunks = iter_evaluation_chunks(path, target, columns=columns, on_bad_episode=on_bad_episode,
                                    quarantine_path=quarantine_path, state_space=state_space, n_actions=n_actions,
                                    env=env, chunk_rows=chunk_rows)
    try:
        stats = streamed_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate,
                                    q_model=q_model, self_normalised_intervals=self_normalised_intervals,
                                    spill_dir=tempfile.gettempdir() if spill_dir is None else spill_dir,
                                    thresholds=thresholds, reader=chunks)
    except EmptyStream:
        raise McrlInputError(f"{chunks.path}: no episode is left to evaluate: all {chunks.n_episodes_read} "
                             f"episodes were set aside (see {chunks.quarantine_path})") from None
    estimates = stats.estimates(confidence)
    diagnostics = stats.diagnostics(thresholds)
    return LogEvaluation(
        estimates, diagnostics, stats.n_episodes, stats.n_steps, chunks.n_rows, chunks.n_episodes_read,
        chunks.skipped, chunks.quarantine_path, dict(chunks.behavior_policy_ids), chunks.files, chunks.format,
        chunks.target_name, stats.passes, time.perf_counter() - start, stats.nbytes, stats.spill_nbytes,
    )
