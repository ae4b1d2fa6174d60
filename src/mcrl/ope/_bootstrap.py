"""The episode bootstrap of the off-policy estimators, compiled: resample counts drawn in the kernel, the seven
estimates of each resample from per-step terms computed once, resamples in blocks on threads.

A resample gives episode ``i`` a count ``c_i`` (multinomial: ``n`` draws of an episode, uniformly;
:func:`draw_counts`). The estimators
read the per-time-step table of :func:`~mcrl.ope._estimators.weighted_sums_kernel`; with the estimators' clipped and
truncated log weights ``l_k`` of every step ``k`` (episode ``i``, time ``t``) and ``M_t = max l_k`` over the steps
at time ``t``, the terms

    s_k = exp(l_k - M_t),   a_k = s_k gamma^t R_{t+1},   b_k = s_k gamma^t delta_t   (doubly robust corrections)

are computed once, and a resample's table row ``t`` (at shift ``M_t``) is ``sum_i c_i (s_k, a_k, b_k)`` over the
steps at ``t``, plus each episode's end terms (``s`` of its last step, times its return ``G_i``): multiply-adds only,
no exponential and no array of indices per resample. :func:`~mcrl.ope._estimators.values_kernel` reads the seven
estimates off the table, as for the logs themselves (the same numbers up to the order of float additions).

Resamples run in blocks of :data:`BLOCK` with a generator of their own each (children of one
:class:`~numpy.random.Generator`), so the distribution is the same for any number of threads. Two targets scored on
the same logs are resampled in one pass with the same counts (a paired bootstrap).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mcrl._core.threads import run_blocks
from mcrl.ope._estimators import (
    DELTA,
    END_COUNT,
    END_RETURN,
    END_WEIGHT,
    END_WEIGHTED_RETURN,
    N_COLUMNS,
    NO_WEIGHT,
    REWARD,
    SHIFT,
    V_START,
    WEIGHT,
    KernelInputs,
    exp_nonpositive,
    values_kernel,
)
from mcrl.ope._names import ESTIMATORS

BLOCK = 32
"""Resamples per block of the thread pool at most, each block with its own generator."""


@nb.njit(cache=True, nogil=True)
def scaled_steps_kernel(log_ratio, reward, delta, offsets, gamma, log_clip, log_cap, with_dr, max_length):
    """The terms of the module docstring, time-major: ``shift`` and ``time_starts`` (``[max_length + 1]``: the
    steps at time ``t`` are ``time_starts[t]:time_starts[t + 1]``); per step, in that order, ``s, a, b`` and the
    step's episode; per episode, ordered by the time of its last step (``end_starts``, ``[max_length + 1]``), the
    episode, ``s`` of its last step, ``s G`` and ``G``."""
    n_steps, n_episodes = len(log_ratio), len(offsets) - 1
    log_w, shift = np.empty(n_steps), np.full(max_length, NO_WEIGHT)
    time_starts, end_starts = np.zeros(max_length + 1, np.int64), np.zeros(max_length + 1, np.int64)
    for i in range(n_episodes):
        cumulative = 0.0
        for k in range(offsets[i], offsets[i + 1]):
            cumulative += min(log_ratio[k], log_clip)
            log_w[k] = min(cumulative, log_cap)
            t = k - offsets[i]
            time_starts[t + 1] += 1
            shift[t] = max(shift[t], log_w[k])
        end_starts[offsets[i + 1] - offsets[i]] += 1
    time_starts, end_starts = np.cumsum(time_starts), np.cumsum(end_starts)
    s, a, b = np.empty(n_steps), np.empty(n_steps), np.zeros(n_steps)
    step_episode = np.empty(n_steps, np.int64)
    end_episode = np.empty(n_episodes, np.int64)
    s_last, weighted_return, g = np.empty(n_episodes), np.empty(n_episodes), np.empty(n_episodes)
    step_fill, end_fill = time_starts[:-1].copy(), end_starts[:-1].copy()
    for i in range(n_episodes):
        discount, g_i, s_k = 1.0, 0.0, 0.0
        for k in range(offsets[i], offsets[i + 1]):
            t = k - offsets[i]
            j = step_fill[t]
            step_fill[t] += 1
            s_k = exp_nonpositive(log_w[k] - shift[t])
            s[j], a[j], step_episode[j] = s_k, s_k * discount * reward[k], i
            if with_dr:
                b[j] = s_k * discount * delta[k]
            g_i += discount * reward[k]
            discount *= gamma
        e = end_fill[offsets[i + 1] - offsets[i] - 1]
        end_fill[offsets[i + 1] - offsets[i] - 1] += 1
        end_episode[e], s_last[e], weighted_return[e], g[e] = i, s_k, s_k * g_i, g_i
    return shift, time_starts, s, a, b, step_episode, end_starts, end_episode, s_last, weighted_return, g


@nb.njit(cache=True, inline="always", fastmath={"reassoc", "contract"})
def fill_table(shift, time_starts, s, a, b, step_episode, end_starts, end_episode, s_last, weighted_return, g,
               v_start, counts, table, totals):
    """The table and totals of one resample with episode counts ``counts``: each row's sums in registers, over the
    steps at its time and the episodes ending there, without a branch on the counts (a count of 0 adds 0)."""
    for t in range(len(shift)):
        weight = reward = correction = 0.0
        for j in range(time_starts[t], time_starts[t + 1]):
            c = counts[step_episode[j]]
            weight += c * s[j]
            reward += c * a[j]
            correction += c * b[j]
        end_weight = end_weighted_return = end_return = end_count = 0.0
        for e in range(end_starts[t], end_starts[t + 1]):
            c = counts[end_episode[e]]
            end_weight += c * s_last[e]
            end_weighted_return += c * weighted_return[e]
            end_return += c * g[e]
            end_count += c
        table[t, SHIFT], table[t, WEIGHT], table[t, REWARD], table[t, DELTA] = shift[t], weight, reward, correction
        table[t, END_WEIGHT], table[t, END_WEIGHTED_RETURN] = end_weight, end_weighted_return
        table[t, END_RETURN], table[t, END_COUNT] = end_return, end_count
    v_start_sum = 0.0
    for i in range(len(v_start)):
        v_start_sum += counts[i] * v_start[i]
    totals[V_START] = v_start_sum


TWO_PER_UNIFORM = 1 << 20
"""Up to this many episodes a resample takes two of its draws from one uniform (see :func:`draw_counts`)."""
UNIFORMS_PER_BLOCK = 1 << 20
"""Uniforms drawn at a time for a block of resamples (8 MiB); a block holds fewer resamples on large logs."""


def uniforms_per_resample(n: int) -> int:
    return (n + 1) // 2 if n <= TWO_PER_UNIFORM else n


@nb.njit(cache=True, inline="always")
def draw_counts(counts, u):
    """Fill ``counts`` (``[n]``) with the multiplicities of ``n`` uniform draws of an episode, with replacement,
    from the uniforms ``u`` (:func:`uniforms_per_resample` of them).

    A draw is ``floor(u n)``. Up to :data:`TWO_PER_UNIFORM` episodes a uniform gives two draws: ``u n = i + f`` and
    the second is ``floor(f n)``, ``f`` keeping at least 33 of the uniform's 53 bits, so each episode's chance is
    ``1 / n`` within a relative ``2^-13``; half the generator's work.
    """
    n = len(counts)
    counts[:] = 0.0
    if n <= TWO_PER_UNIFORM:
        for m in range(n // 2):
            x = u[m] * n
            first = min(int(x), n - 1)
            counts[first] += 1.0
            counts[min(int((x - first) * n), n - 1)] += 1.0
        if n % 2:
            counts[min(int(u[n // 2] * n), n - 1)] += 1.0
    else:
        for m in range(n):
            counts[min(int(u[m] * n), n - 1)] += 1.0


@nb.njit(cache=True, nogil=True)
def resampled_estimates_kernel(shift, time_starts, s, a, b, step_episode, end_starts, end_episode, s_last,
                               weighted_return, g, v_start, uniforms, out):
    """``out[j, r]`` (``[n_targets, n_resamples, 7]``): the seven estimates of target ``j`` in resample ``r``, the
    counts of resample ``r`` from the row ``uniforms[r]``, the same for every target. The per-target arrays have a
    first axis of the targets (the steps' order, episodes and times are the logs')."""
    n = g.shape[1]
    max_length = shift.shape[1]
    counts = np.zeros(n)
    table = np.empty((max_length, N_COLUMNS))
    totals = np.zeros(1)
    log_d, theta, beta = np.empty(max_length), np.empty(max_length), np.empty(max_length)
    for r in range(uniforms.shape[0]):
        draw_counts(counts, uniforms[r])
        for j in range(shift.shape[0]):
            fill_table(shift[j], time_starts, s[j], a[j], b[j], step_episode, end_starts, end_episode, s_last[j],
                       weighted_return[j], g[j], v_start[j], counts, table, totals)
            values_kernel(table, totals, log_d, theta, beta, out[j, r])


@nb.njit(cache=True, nogil=True)
def jackknife_estimates_kernel(shift, time_starts, s, a, b, step_episode, end_starts, end_episode, s_last,
                               weighted_return, g, v_start, out):
    """``out[i]`` = the seven estimates without episode ``i`` (leave-one-out counts), for one target."""
    n = len(g)
    max_length = len(shift)
    counts = np.ones(n)
    table = np.empty((max_length, N_COLUMNS))
    totals = np.zeros(1)
    log_d, theta, beta = np.empty(max_length), np.empty(max_length), np.empty(max_length)
    for i in range(n):
        counts[i] = 0.0
        fill_table(shift, time_starts, s, a, b, step_episode, end_starts, end_episode, s_last, weighted_return, g,
                   v_start, counts, table, totals)
        values_kernel(table, totals, log_d, theta, beta, out[i])
        counts[i] = 1.0


def resampling_terms(inputs: KernelInputs) -> tuple[np.ndarray, ...]:
    """The arguments of the resampling kernels for one target (see :func:`scaled_steps_kernel`), and ``v_start``."""
    terms = scaled_steps_kernel(inputs.log_ratio, inputs.reward, inputs.delta, inputs.offsets, inputs.gamma,
                                inputs.log_clip, inputs.log_cap, inputs.with_dr, inputs.max_length)
    return (*terms, inputs.v_start if inputs.with_dr else np.zeros(0))


PER_TARGET = (0, 2, 3, 4, 8, 9, 10, 11)
"""The positions in :func:`resampling_terms` of the terms that depend on the target (the others are the logs')."""


def bootstrap_estimates(targets: list[KernelInputs], n_resamples: int, rng: np.random.Generator,
                        threads: int | None = None) -> np.ndarray:
    """float64 ``[n_targets, n_resamples, 7]``: every estimate (``ESTIMATORS`` order) of each target in each
    resample of the episodes, the targets resampled together; the same for any ``threads``."""
    terms = [resampling_terms(inputs) for inputs in targets]
    args = [np.ascontiguousarray(np.stack([t[k] for t in terms])) if k in PER_TARGET else terms[0][k]
            for k in range(len(terms[0]))]
    per_resample = uniforms_per_resample(targets[0].n_episodes)
    block = max(1, min(BLOCK, UNIFORMS_PER_BLOCK // per_resample))
    out = np.empty((len(targets), n_resamples, len(ESTIMATORS)))
    starts = list(range(0, n_resamples, block))

    def run(job: tuple[int, np.random.Generator]) -> None:
        start, gen = job
        stop = min(start + block, n_resamples)
        uniforms = gen.random((stop - start, per_resample))
        part = np.empty((len(targets), stop - start, len(ESTIMATORS)))
        resampled_estimates_kernel(*args, uniforms, part)
        out[:, start:stop] = part

    run_blocks(run, list(zip(starts, rng.spawn(len(starts)), strict=True)), threads)
    return out


def jackknife_estimates(inputs: KernelInputs) -> np.ndarray:
    """float64 ``[n_episodes, 7]``: every estimate with each episode left out in turn."""
    out = np.empty((inputs.n_episodes, len(ESTIMATORS)))
    jackknife_estimates_kernel(*resampling_terms(inputs), out)
    return out
