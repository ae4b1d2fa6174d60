"""The compiled kernels of streaming off-policy evaluation: one pass over a chunk adds its episodes to fixed-size sums.

What the sums are and why they merge across chunks exactly is in :mod:`mcrl.ope._streaming`; each kernel that has a
plain-Python twin has it beside it, and the tests run both.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from mcrl.logs._checks import (
    REWARD_LIMIT,
    agreed_slots,
    episode_flags,
    flat_state,
    loaded_scan,
    record_failures,
    stored_scan,
)
from mcrl.ope._estimators import (
    DELTA,
    END_WEIGHT,
    N_COLUMNS,
    NO_WEIGHT,
    REWARD,
    V_START,
    WEIGHT,
    add_episode_end,
    add_step,
    ended_suffixes,
    exp_any,
    exp_nonpositive,
)
from mcrl.policies._tabular import PROBABILITY_TOLERANCE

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


LOG_FLOAT_MAX = math.log(np.finfo(np.float64).max)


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
    ``d = delta_t``): pdis and dr at the episode's shift, ``G``, ``gamma^{t+1}``.

    The shift is the largest ``log w_t`` of the steps that added something (``r`` or ``d`` not 0), as the in-memory
    kernel adds only those: a weight that rises by more than ``e^745`` over steps of reward 0 and comes back down
    would otherwise leave the later rewards below the smallest float at its peak's shift, and the term 0."""
    log_w, log_raw, log_w_t, _, discount, g, shift, pdis, dr, n_clipped, capped = running
    if log_w_t > -np.inf and discount != 0.0 and (r != 0.0 or (with_dr and d != 0.0)):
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


def stream_reference(log_ratio, reward, delta, v_start, terminated, truncated, offsets, counts, gamma, log_clip,
                     log_cap, with_dr, max_length) -> dict:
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
    """:func:`~mcrl.logs._checks.scan_rows`, the per-step log ratio and :func:`stream_kernel` (without a Q model,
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
        bad_reward = not abs(r) <= REWARD_LIMIT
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


def influence_moments_reference(log_ratio, reward, delta, v_start, offsets, include, gamma, log_clip, log_cap, with_dr,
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

