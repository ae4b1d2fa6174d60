"""Single-pass numba kernels for the row and episode checks of ``mcrl.logs._parquet`` (the fast path of a clean block).

:func:`scan_rows` makes one pass over the rows of a block of whole episodes, segment by segment (the record
batches the block was joined from, so no column is concatenated first), and records for every check the first
row that breaks it (-1 if none). A block with no null value and no failed check is done: the kernel has written
its decoded columns. Otherwise the block goes through the NumPy checks of ``mcrl.logs._parquet`` (``decode_rows``,
``EpisodeBlock``), which stay the reference: they build the one-line messages, and the tests check that this
kernel's first failures are theirs on random and corrupted blocks.

The checks, by slot of the ``first`` array (``m`` observation components):

* ``0 .. m-1``: component ``k`` outside ``[starts[k], starts[k] + sizes[k])``;
* :data:`ACTION` ``= m``: ``A_t`` outside ``[0, n_actions)``; :data:`REWARD`: ``|R_{t+1}|`` not within
  :data:`REWARD_LIMIT` (NaN and infinities included);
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

from mcrl.policies._tabular import PROBABILITY_TOLERANCE

ACTION, REWARD, PROB, LOGP, DISAGREE, UNDEFINED, ORDER, START_T, AFTER_END, DUPLICATE_T, T_STEP, UNENDED = range(12)
"""Slots after the ``m`` observation slots: check ``c`` is slot ``m + c``."""
N_CHECKS = 12

REWARD_LIMIT = 1e100
"""The largest ``|R_{t+1}|`` a log may hold. The estimators square sums of weighted returns, so a finite reward
near float64's 1.8e308 would overflow into inf and NaN: a reward past this is a unit to rescale, not data."""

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


@nb.njit(cache=True)
def agreed_slots(has_prob, has_logp, sizes, n_actions):
    """Size of the table of agreeing ``(logp, prob)`` pairs: a power of 2 >= the number of ``(s, a)`` pairs (at
    most :data:`AGREED_SLOTS`), 1 unless both behaviour columns are read."""
    slots = 1
    if has_prob and has_logp:
        n_pairs = n_actions
        for k in range(len(sizes)):
            n_pairs = min(n_pairs * sizes[k], AGREED_SLOTS)
        while slots < n_pairs:
            slots *= 2
    return slots


@nb.njit(cache=True, inline="always")
def flat_state(components, sizes, starts, j):
    """``(S_t, outside)``: the flat index of row ``j``'s observation (0 if a component is outside its range)."""
    s = 0
    outside = False
    for k in range(len(sizes)):
        c = components[k][j]
        outside |= (c < starts[k]) | (c >= starts[k] + sizes[k])
        s = s * sizes[k] + (c - starts[k])
    return (0 if outside else s), outside


@nb.njit(cache=True, inline="always")
def episode_flags(e, t_i, ended, scan):
    """The episode checks of a row with id ``e``, time ``t_i`` and end flag ``ended``: ``(start, unended,
    out_of_order, bad_start, after_end, duplicate, bad_step, scan)``, ``scan`` the tuple ``(n_runs, has_previous,
    previous_id, previous_t, previous_ended, has_largest, largest)`` (the ``carry`` entries) before the row, and
    after it in the result."""
    n_runs, has_previous, previous_id, previous_t, previous_ended, has_largest, largest = scan
    start = (has_previous == 0) | (e != previous_id)
    within = not start
    unended = start & (has_previous == 1) & (previous_ended == 0)
    out_of_order = start & (has_largest == 1) & (e <= largest)
    largest = max(largest, e) if has_largest == 1 else e
    bad_start = start & (t_i != 0)
    after_end = within & (previous_ended == 1)
    duplicate = within & (t_i == previous_t)
    bad_step = within & (t_i != previous_t + 1)
    scan = (np.int64(n_runs + start), np.int64(1), np.int64(e), np.int64(t_i), np.int64(ended), np.int64(1),
            np.int64(largest))
    return start, unended, out_of_order, bad_start, after_end, duplicate, bad_step, scan


@nb.njit(cache=True)
def record_failures(first, i, components, sizes, starts, j, failed):
    """Record block row ``i`` (segment row ``j``) in the slots of ``first`` whose checks it fails: the observation
    components outside their range, and ``failed``, the flags of the other checks in slot order (``ACTION`` ..
    ``T_STEP``, then ``UNENDED``, recorded at the row before)."""
    m = len(sizes)
    for k in range(m):
        c = components[k][j]
        if c < starts[k] or c >= starts[k] + sizes[k]:
            _record(first, k, i)
    for slot in range(UNENDED):
        if failed[slot]:
            _record(first, m + slot, i)
    if failed[UNENDED]:
        _record(first, m + UNENDED, i - 1)


@nb.njit(cache=True, inline="always")
def loaded_scan(carry):
    """The scan tuple of :func:`checked_row` from the ``carry`` array."""
    return (carry[N_RUNS], carry[HAS_PREVIOUS], carry[PREVIOUS_ID], carry[PREVIOUS_T], carry[PREVIOUS_ENDED],
            carry[HAS_LARGEST], carry[LARGEST])


@nb.njit(cache=True, inline="always")
def stored_scan(carry, scan):
    """Write the scan tuple of :func:`checked_row` back to ``carry``."""
    carry[N_RUNS], carry[HAS_PREVIOUS], carry[PREVIOUS_ID], carry[PREVIOUS_T] = scan[0], scan[1], scan[2], scan[3]
    carry[PREVIOUS_ENDED], carry[HAS_LARGEST], carry[LARGEST] = scan[4], scan[5], scan[6]


@nb.njit(cache=True, nogil=True)
def scan_rows(episode, t, components, sizes, starts, action, n_actions, reward, terminated, truncated, prob, logp,
              defined, log_probs, offset, state_out, action_out, reward_out, terminated_out, truncated_out,
              behavior_out, target_out, run_first, carry, first):
    """Check and decode one segment of a block: its rows are block rows ``offset .. offset + n - 1``.

    Inputs are ``[n]`` arrays of any integer (``episode``, ``t``, ``action``, the ``m`` arrays of the tuple
    ``components``) or float type; ``prob`` / ``logp`` have length 0
    when the column is absent, ``defined`` length 0 without a target policy (``log_probs`` is float64
    ``[n_states, n_actions]``, ``log pi(a | s)``). Writes block rows of the outputs: ``state_out`` (the flat
    index, 0 where a component is outside), ``action_out`` (0 where outside), copies of reward and flags,
    ``behavior_out`` (``logp`` if given, else ``prob``, whose log the caller takes), ``target_out``
    (``log_probs[S_t, A_t]``, with a policy), and ``run_first`` (the first row of each run, counted in
    ``carry[N_RUNS]``).
    ``first[slot]`` becomes the first block row failing the slot's check (see the module docstring); a run's
    last row is known only at the next run's start, so the caller checks the block's last row itself.
    """
    has_prob, has_logp, has_policy = len(prob) > 0, len(logp) > 0, len(defined) > 0
    # (logp, prob) pairs found to agree, by (S_t, A_t) (hashed into AGREED_SLOTS for large spaces): a behaviour
    # policy logs the same probability of a pair again and again, so exp is computed about once per pair.
    slots = agreed_slots(has_prob, has_logp, sizes, n_actions)
    agreed_logp, agreed_prob = np.full(slots, np.nan), np.full(slots, np.nan)
    scan = loaded_scan(carry)
    # Every test is computed without a branch and recorded in one branch taken only by a failing row: episodes
    # of one or two steps would make a branch per run start a coin flip for the processor.
    # scan_stream_kernel (mcrl.ope._streaming) repeats the row checks below line for line: an inlined helper
    # returning them as one tuple, called by both, measured twice the nanoseconds per row (bench_ope_scale.py).
    for j in range(len(episode)):
        i = offset + j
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
        undefined = False
        if has_policy:
            undefined = not defined[s]
            target_out[i] = log_probs[s, a]
        run_first[scan[0]] = i
        start, unended, out_of_order, bad_start, after_end, duplicate, bad_step, scan = episode_flags(
            episode[j], t[j], terminated[j] | truncated[j], scan)
        if outside | bad_action | bad_reward | bad_prob | bad_logp | disagree | undefined | unended | out_of_order \
                | bad_start | after_end | duplicate | bad_step:
            record_failures(first, i, components, sizes, starts, j, (
                bad_action, bad_reward, bad_prob, bad_logp, disagree, undefined, out_of_order, bad_start, after_end,
                duplicate, bad_step, unended))
        state_out[i] = s
        action_out[i] = a
        reward_out[i] = r
        terminated_out[i] = terminated[j]
        truncated_out[i] = truncated[j]
        behavior_out[i] = b
    stored_scan(carry, scan)


@nb.njit(cache=True, nogil=True)
def last_run_start_kernel(ids):
    """The row where the last run of equal values of int64 ``ids`` (length >= 1) starts, scanning back from the
    end (so the cost is the last run's length)."""
    i = len(ids) - 1
    while i > 0 and ids[i - 1] == ids[i]:
        i -= 1
    return i


@nb.njit(cache=True, nogil=True)
def longest_run_kernel(ids):
    """The length of the longest run of equal consecutive values of int64 ``ids`` (0 if empty). Twin:
    ``numpy.diff`` of the run starts in the tests."""
    longest = 0
    length = 0
    for i in range(len(ids)):
        length = length + 1 if i > 0 and ids[i] == ids[i - 1] else 1
        longest = max(longest, length)
    return longest
