"""Single-pass numba kernels for the row and episode checks of ``mcrl._logs`` (the fast path of a clean block).

:func:`scan_rows` makes one pass over the rows of a block of whole episodes, segment by segment (the record
batches the block was joined from, so no column is concatenated first), and records for every check the first
row that breaks it (-1 if none). A block with no null value and no failed check is done: the kernel has written
its decoded columns. Otherwise the block goes through the NumPy checks of ``mcrl._logs`` (``decode_rows``,
``EpisodeBlock``), which stay the reference: they build the one-line messages, and the tests check that this
kernel's first failures are theirs on random and corrupted blocks.

The checks, by slot of the ``first`` array (``m`` observation components):

* ``0 .. m-1``: component ``k`` outside ``[starts[k], starts[k] + sizes[k])``;
* :data:`ACTION` ``= m``: ``A_t`` outside ``[0, n_actions)``; :data:`REWARD`: ``R_{t+1}`` not finite;
* :data:`PROB`: ``behavior_prob`` not in ``(0, 1]``; :data:`LOGP`: ``behavior_logp`` not finite and ``<= 0``;
  :data:`DISAGREE`: ``|exp(behavior_logp) - behavior_prob| > PROBABILITY_TOLERANCE``;
* :data:`UNDEFINED`: the target policy does not define ``S_t``;
* the episode checks: :data:`ORDER` (a run's id not above every earlier id), :data:`START_T` (a run starts at
  ``t != 0``), :data:`AFTER_END` (a row after a flagged row of its run), :data:`DUPLICATE_T` (``t`` repeats),
  :data:`T_STEP` (``t`` does not follow ``t - 1``), :data:`UNENDED` (a run's last row has no flag).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mcrl._policies import PROBABILITY_TOLERANCE

ACTION, REWARD, PROB, LOGP, DISAGREE, UNDEFINED, ORDER, START_T, AFTER_END, DUPLICATE_T, T_STEP, UNENDED = range(12)
"""Slots after the ``m`` observation slots: check ``c`` is slot ``m + c``."""
N_CHECKS = 12

AGREED_SLOTS = 1 << 16
"""Largest table of (log-probability, probability) pairs :func:`scan_rows` remembers as agreeing."""

N_RUNS, HAS_PREVIOUS, PREVIOUS_ID, PREVIOUS_T, PREVIOUS_ENDED, HAS_LARGEST, LARGEST = range(7)
"""Entries of the ``carry`` array: what the scan of one segment leaves for the next."""


def new_carry(largest_before: int | None) -> np.ndarray:
    """int64 ``[7]``: the scan state at the start of a block (no run yet; the largest id of earlier blocks)."""
    carry = np.zeros(7, np.int64)
    if largest_before is not None:
        carry[HAS_LARGEST], carry[LARGEST] = 1, largest_before
    return carry


@nb.njit(cache=True)
def _record(first, slot, i):
    if first[slot] < 0:
        first[slot] = i


@nb.njit(cache=True, nogil=True)
def scan_rows(episode, t, components, sizes, starts, action, n_actions, reward, terminated, truncated, prob, logp,
              defined, log_probs, offset, state_out, action_out, reward_out, terminated_out, truncated_out,
              behavior_out, target_out, run_first, carry, first):
    """Check and decode one segment of a block: its rows are block rows ``offset .. offset + n - 1``.

    Inputs are ``[n]`` arrays (``components`` a tuple of ``m`` int64 arrays); ``prob`` / ``logp`` have length 0
    when the column is absent, ``defined`` length 0 without a target policy (``log_probs`` is float64
    ``[n_states, n_actions]``, ``log pi(a | s)``). Writes block rows of the outputs: ``state_out`` (the flat
    index, 0 where a component is outside), ``action_out`` (0 where outside), copies of reward and flags,
    ``behavior_out`` (``logp`` if given, else ``prob``, whose log the caller takes), ``target_out``
    (``log_probs[S_t, A_t]``, with a policy), and ``run_first`` (the first row of each run, counted in
    ``carry[N_RUNS]``).
    ``first[slot]`` becomes the first block row failing the slot's check (see the module docstring); a run's
    last row is known only at the next run's start, so the caller checks the block's last row itself.
    """
    n = len(episode)
    m = len(sizes)
    has_prob, has_logp, has_policy = len(prob) > 0, len(logp) > 0, len(defined) > 0
    # (logp, prob) pairs found to agree, by (S_t, A_t) (hashed into AGREED_SLOTS for large spaces): a behaviour
    # policy logs the same probability of a pair again and again, so exp is computed about once per pair.
    slots = 1
    if has_prob and has_logp:
        n_pairs = n_actions
        for k in range(m):
            n_pairs = min(n_pairs * sizes[k], AGREED_SLOTS)
        while slots < n_pairs:
            slots *= 2
    agreed_logp, agreed_prob = np.full(slots, np.nan), np.full(slots, np.nan)
    n_runs, has_previous, previous_id, previous_t = carry[N_RUNS], carry[HAS_PREVIOUS], carry[PREVIOUS_ID], \
        carry[PREVIOUS_T]
    previous_ended, has_largest, largest = carry[PREVIOUS_ENDED], carry[HAS_LARGEST], carry[LARGEST]
    # Every test is computed without a branch and recorded in one branch taken only by a failing row: episodes
    # of one or two steps would make a branch per run start a coin flip for the processor.
    for j in range(n):
        s = 0
        outside = False
        for k in range(m):
            c = components[k][j]
            outside |= (c < starts[k]) | (c >= starts[k] + sizes[k])
            s = s * sizes[k] + (c - starts[k])
        s = 0 if outside else s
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
        undefined = False
        if has_policy:
            undefined = not defined[s]
            target_out[offset + j] = log_probs[s, a]

        e, t_i = episode[j], t[j]
        ended = terminated[j] | truncated[j]
        start = (has_previous == 0) | (e != previous_id)
        within = not start
        unended = start & (has_previous == 1) & (previous_ended == 0)
        out_of_order = start & (has_largest == 1) & (e <= largest)
        largest = max(largest, e) if has_largest == 1 else e
        has_largest = 1
        bad_start = start & (t_i != 0)
        after_end = within & (previous_ended == 1)
        duplicate = within & (t_i == previous_t)
        bad_step = within & (t_i != previous_t + 1)
        run_first[n_runs] = offset + j
        n_runs += start
        has_previous, previous_id, previous_t, previous_ended = 1, e, t_i, ended

        if outside | bad_action | bad_reward | bad_prob | bad_logp | disagree | undefined | unended | out_of_order \
                | bad_start | after_end | duplicate | bad_step:
            i = offset + j
            for k in range(m):
                c = components[k][j]
                if c < starts[k] or c >= starts[k] + sizes[k]:
                    _record(first, k, i)
            for slot, failed in ((ACTION, bad_action), (REWARD, bad_reward), (PROB, bad_prob), (LOGP, bad_logp),
                                 (DISAGREE, disagree), (UNDEFINED, undefined), (ORDER, out_of_order),
                                 (START_T, bad_start), (AFTER_END, after_end), (DUPLICATE_T, duplicate),
                                 (T_STEP, bad_step)):
                if failed:
                    _record(first, m + slot, i)
            if unended:
                _record(first, m + UNENDED, i - 1)

        state_out[offset + j] = s
        action_out[offset + j] = a
        reward_out[offset + j] = r
        terminated_out[offset + j] = terminated[j]
        truncated_out[offset + j] = truncated[j]
        behavior_out[offset + j] = b
    carry[N_RUNS], carry[HAS_PREVIOUS], carry[PREVIOUS_ID], carry[PREVIOUS_T] = n_runs, has_previous, previous_id, \
        previous_t
    carry[PREVIOUS_ENDED], carry[HAS_LARGEST], carry[LARGEST] = previous_ended, has_largest, largest


@nb.njit(cache=True, nogil=True)
def last_run_start_kernel(ids):
    """The row where the last run of equal values of int64 ``ids`` (length >= 1) starts, scanning back from the
    end (so the cost is the last run's length)."""
    i = len(ids) - 1
    while i > 0 and ids[i - 1] == ids[i]:
        i -= 1
    return i
