"""The episode bootstrap of the off-policy estimators, compiled: resample counts drawn in the kernel, the seven
estimates of each resample from per-step terms computed once, resamples in blocks on threads.

A resample gives episode ``i`` a count ``c_i`` (multinomial: ``n`` draws of an episode, uniformly;
:func:`~mcrl._core.rng_kernels.uniform_counts_kernel`). The estimators read the per-time-step table of
:func:`~mcrl.ope._estimators.weighted_sums_kernel`; with the estimators' clipped and truncated log weights ``l_k`` of
every step ``k`` (episode ``i``, time ``t``) and ``M_t = max l_k`` over the steps at time ``t``, the terms

    s_k = exp(l_k - M_t),   a_k = s_k gamma^t R_{t+1},   b_k = s_k gamma^t delta_t   (doubly robust corrections)

are computed once, and a resample's table row ``t`` (at shift ``M_t``) is ``sum_i c_i (s_k, a_k, b_k)`` over the
steps at ``t``, plus each episode's end terms (``s`` of its last step, times its return ``G_i``): multiply-adds only,
no exponential and no array of indices per resample. :func:`~mcrl.ope._estimators.values_kernel` reads the seven
estimates off the table, as for the logs themselves (the same numbers up to the order of float additions).

The terms are laid out with the episodes relabelled longest first (:func:`resampling_terms_kernel`): the episodes
with a step at time ``t`` are then the first ``n_t``, and those ending at ``t`` the block ``n_{t+1} .. n_t - 1``, so
every sum of a row is a dot product of a prefix or a block of the counts with a contiguous array (vectorised, no
gather). The relabelling changes which episode a count goes to, not the distribution of the counts.

Resamples run in blocks of :data:`BLOCK`, each block with a generator of its own (a xoshiro256** state from a child
of one :class:`~numpy.random.Generator`), so the distribution is the same for any number of threads. Two targets
scored on the same logs are resampled in one pass with the same counts (a paired bootstrap).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mcrl._core.rng_kernels import kernel_state, uniform_counts_kernel, uniform_counts_reference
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
"""Resamples per block of the thread pool, each block with its own generator."""


@nb.njit(cache=True, nogil=True)
def resampling_terms_kernel(log_ratio, reward, delta, v_start, offsets, gamma, log_clip, log_cap, with_dr,
                            max_length):
    """The terms of the module docstring, episodes relabelled longest first (ties in log order).

    Returns ``order`` (``[n]``: the log's episode at each new label), ``at_time`` (``[max_length + 1]``: ``n_t``, the
    episodes with a step at time ``t``; 0 at the end), ``time_starts`` (its cumulative sum: the steps at time ``t``
    are ``time_starts[t] + p`` for the episodes ``p < n_t``), ``shift`` (``M_t``), per step ``s, a, b`` (``b`` empty
    without ``with_dr``), and per episode in the new order ``G`` and ``V(S_0)`` (empty without ``with_dr``). An
    episode's end terms are its last step's ``s`` (and ``s G``).
    """
    n_steps, n = len(log_ratio), len(offsets) - 1
    at_time = np.zeros(max_length + 1, np.int64)
    for i in range(n):
        at_time[offsets[i + 1] - offsets[i] - 1] += 1
    for t in range(max_length - 2, -1, -1):  # episodes ending at t or later
        at_time[t] += at_time[t + 1]
    time_starts = np.zeros(max_length + 1, np.int64)
    time_starts[1:] = np.cumsum(at_time[:-1])
    order = np.empty(n, np.int64)
    fill = at_time[1:].copy()  # episodes of length L take the labels n_L .. n_{L-1} - 1, in log order
    for i in range(n):
        length = offsets[i + 1] - offsets[i]
        order[fill[length - 1]] = i
        fill[length - 1] += 1
    log_w, shift = np.empty(n_steps), np.full(max_length, NO_WEIGHT)
    for p in range(n):
        i, cumulative = order[p], 0.0
        for k in range(offsets[i], offsets[i + 1]):
            cumulative += min(log_ratio[k], log_clip)
            j = time_starts[k - offsets[i]] + p
            log_w[j] = min(cumulative, log_cap)
            shift[k - offsets[i]] = max(shift[k - offsets[i]], log_w[j])
    s, a, b = np.empty(n_steps), np.empty(n_steps), np.zeros(n_steps if with_dr else 0)
    g = np.empty(n)
    v_start_sorted = np.empty(n if with_dr else 0)
    for p in range(n):
        i, discount, g_i = order[p], 1.0, 0.0
        for k in range(offsets[i], offsets[i + 1]):
            t = k - offsets[i]
            j = time_starts[t] + p
            s_j = exp_nonpositive(log_w[j] - shift[t])
            s[j], a[j] = s_j, s_j * discount * reward[k]
            if with_dr:
                b[j] = s_j * discount * delta[k]
            g_i += discount * reward[k]
            discount *= gamma
        g[p] = g_i
        if with_dr:
            v_start_sorted[p] = v_start[i]
    return order, at_time, time_starts, shift, s, a, b, g, v_start_sorted


FAST = {"reassoc", "contract"}
"""The sums' flags: vectorised, in the compiler's order of additions. The sums are functions of their own (not
inlined: numba would compile an inlined function with its caller's flags)."""


@nb.njit(cache=True, fastmath=FAST)
def dot(c, x):
    """``sum_i c_i x_i``."""
    total = 0.0
    for i in range(len(c)):
        total += c[i] * x[i]
    return total


@nb.njit(cache=True, fastmath=FAST)
def step_sums(c, s, a):
    """``(sum_i c_i s_i, sum_i c_i a_i)`` over the steps of episodes that go on after this time."""
    weight = reward = 0.0
    for i in range(len(c)):
        weight += c[i] * s[i]
        reward += c[i] * a[i]
    return weight, reward


@nb.njit(cache=True, fastmath=FAST)
def end_sums(c, s, a, g):
    """The same sums over the episodes ending at this time, and ``(sum c s G, sum c G, sum c)``, in one pass."""
    weight = reward = weighted_return = total_return = count = 0.0
    for i in range(len(c)):
        c_g = c[i] * g[i]
        weight += c[i] * s[i]
        reward += c[i] * a[i]
        weighted_return += c_g * s[i]
        total_return += c_g
        count += c[i]
    return weight, reward, weighted_return, total_return, count


@nb.njit(cache=True, inline="always")
def fill_table(at_time, time_starts, shift, s, a, b, g, v_start, counts, table, totals):
    """The table and totals of one resample with episode counts ``counts`` (in the terms' labels). Row ``t`` reads
    the episodes ``p < n_t`` with a step at ``t``, in two contiguous blocks: those that go on (``p < n_{t+1}``) and
    those that end at ``t`` (a count of 0 adds 0)."""
    for t in range(len(shift)):
        m, base, ending = at_time[t], time_starts[t], at_time[t + 1]
        weight, reward = step_sums(counts[:ending], s[base:base + ending], a[base:base + ending])
        end_weight, end_reward, end_weighted_return, end_return, end_count = end_sums(
            counts[ending:m], s[base + ending:base + m], a[base + ending:base + m], g[ending:m])
        table[t, SHIFT] = shift[t]
        table[t, WEIGHT], table[t, REWARD] = weight + end_weight, reward + end_reward
        table[t, DELTA] = dot(counts[:m], b[base:base + m]) if len(b) else 0.0
        table[t, END_WEIGHT], table[t, END_WEIGHTED_RETURN] = end_weight, end_weighted_return
        table[t, END_RETURN], table[t, END_COUNT] = end_return, end_count
    totals[V_START] = dot(counts, v_start) if len(v_start) else 0.0


@nb.njit(cache=True, nogil=True)
def resampled_estimates_kernel(at_time, time_starts, shift, s, a, b, g, v_start, state, out):
    """``out[j, r]`` (``[n_targets, n_resamples, 7]``): the seven estimates of target ``j`` in resample ``r``, the
    counts of the resamples drawn one after the other from ``state`` (advanced in place), the same for every target.
    The per-target arrays have a first axis of the targets (the steps' and episodes' layout is the logs')."""
    n, max_length = g.shape[1], shift.shape[1]
    counts = np.zeros(n)
    table = np.empty((max_length, N_COLUMNS))
    totals = np.zeros(1)
    log_d, theta, beta = np.empty(max_length), np.empty(max_length), np.empty(max_length)
    for r in range(out.shape[1]):
        uniform_counts_kernel(counts, state)
        for j in range(shift.shape[0]):
            fill_table(at_time, time_starts, shift[j], s[j], a[j], b[j], g[j], v_start[j], counts, table, totals)
            values_kernel(table, totals, log_d, theta, beta, out[j, r])


@nb.njit(cache=True, nogil=True)
def jackknife_estimates_kernel(order, at_time, time_starts, shift, s, a, b, g, v_start, out):
    """``out[i]`` = the seven estimates without the log's episode ``i`` (leave-one-out counts), for one target."""
    n, max_length = len(g), len(shift)
    counts = np.ones(n)
    table = np.empty((max_length, N_COLUMNS))
    totals = np.zeros(1)
    log_d, theta, beta = np.empty(max_length), np.empty(max_length), np.empty(max_length)
    for p in range(n):
        counts[p] = 0.0
        fill_table(at_time, time_starts, shift, s, a, b, g, v_start, counts, table, totals)
        values_kernel(table, totals, log_d, theta, beta, out[order[p]])
        counts[p] = 1.0


def resampling_terms(inputs: KernelInputs) -> tuple[np.ndarray, ...]:
    """:func:`resampling_terms_kernel` of one target's inputs."""
    return resampling_terms_kernel(inputs.log_ratio, inputs.reward, inputs.delta, inputs.v_start, inputs.offsets,
                                   inputs.gamma, inputs.log_clip, inputs.log_cap, inputs.with_dr, inputs.max_length)


SHARED = 3
"""The terms before this position (``order``, ``at_time``, ``time_starts``) are the logs'; the others the target's."""


def stacked_terms(terms: list[tuple[np.ndarray, ...]]) -> list[np.ndarray]:
    """The arguments of :func:`resampled_estimates_kernel` for several targets of the same logs: the logs' terms
    once, each target's stacked on a first axis (an empty ``b`` or ``V(S_0)`` padded with zeros when another target
    has a Q model)."""
    stacked = []
    for k in range(SHARED, len(terms[0])):
        rows = [t[k] for t in terms]
        size = max(len(row) for row in rows)
        stacked.append(np.stack([row if len(row) == size else np.zeros(size) for row in rows]))
    return [*terms[0][1:SHARED], *stacked]


def bootstrap_estimates(targets: list[KernelInputs], n_resamples: int, rng: np.random.Generator,
                        threads: int | None = None) -> np.ndarray:
    """float64 ``[n_targets, n_resamples, 7]``: every estimate (``ESTIMATORS`` order) of each target in each
    resample of the episodes, the targets resampled together; the same for any ``threads``."""
    args = stacked_terms([resampling_terms(inputs) for inputs in targets])
    out = np.empty((len(targets), n_resamples, len(ESTIMATORS)))
    starts = list(range(0, n_resamples, BLOCK))

    def run(job: tuple[int, np.random.Generator]) -> None:
        start, gen = job
        part = np.empty((len(targets), min(start + BLOCK, n_resamples) - start, len(ESTIMATORS)))
        resampled_estimates_kernel(*args, kernel_state(gen), part)
        out[:, start:start + part.shape[1]] = part

    run_blocks(run, list(zip(starts, rng.spawn(len(starts)), strict=True)), threads)
    return out


def resample_counts_reference(order: np.ndarray, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """NumPy twin of the counts :func:`bootstrap_estimates` draws: float64 ``[n_resamples, n_episodes]``, in the log's
    order (``order`` of :func:`resampling_terms_kernel` gives the episode of each label)."""
    rows = []
    for gen in rng.spawn(len(range(0, n_resamples, BLOCK))):
        state = kernel_state(gen)
        for _ in range(min(BLOCK, n_resamples - len(rows))):
            counts, state = uniform_counts_reference(len(order), state)
            row = np.empty(len(order))
            row[order] = counts
            rows.append(row)
    return np.array(rows)


def jackknife_estimates(inputs: KernelInputs) -> np.ndarray:
    """float64 ``[n_episodes, 7]``: every estimate with each episode left out in turn (the log's order)."""
    out = np.empty((inputs.n_episodes, len(ESTIMATORS)))
    jackknife_estimates_kernel(*resampling_terms(inputs), out)
    return out
