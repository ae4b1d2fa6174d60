"""Action distributions: what a row of action probabilities must be (:data:`PROBABILITY_TOLERANCE`,
:func:`distribution_rows`, and :func:`distribution_problem`, the one wording of a row that is not one), the
one-pass test of a block's rows, the log-probabilities of the actions taken, and sampling actions from them.

A target or a policy given as code returns every action's probability ``pi(. | S_t)``, float64 ``[n, k]``, for a
block of observations. Every row must be a distribution (each value in [0, 1], summing to 1 within a tolerance)
and, for logged steps, hold the logged action (``A_t < k``). The compiled kernel tests the rows in one pass and
takes the logs; only when a row fails does the caller build its row-by-row checks (which name the row and the
problem). :func:`taken_log_probabilities` is its NumPy twin (the same results, tested).
"""

from __future__ import annotations

import numba as nb
import numpy as np

PROBABILITY_TOLERANCE = 1e-6
"""How far a row of action probabilities may be from summing to 1."""


def distribution_rows(probs: np.ndarray) -> np.ndarray:
    """bool ``[n]``: which rows of ``probs`` (``[n, k]``) are distributions: finite, in [0, 1], summing to 1 within
    :data:`PROBABILITY_TOLERANCE`."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(probs).all(axis=1) & (probs >= 0).all(axis=1) & (probs <= 1).all(axis=1)
                & (np.abs(probs.sum(axis=1) - 1.0) <= PROBABILITY_TOLERANCE))


def row_text(values: np.ndarray) -> str:
    """``[0.7, 0.7]``: a row of numbers for a message, its first 8 values."""
    return "[" + ", ".join(f"{value:.6g}" for value in values[:8]) + (", ..." if len(values) > 8 else "") + "]"


def distribution_problem(row: np.ndarray) -> str | None:
    """Why ``row`` (float ``[k]``) is not a distribution, None if it is: ``the probabilities [0.7, 0.7] sum to 1.4,
    not 1 (within 1e-06)``, ``... are not finite`` or ``... are not all in [0, 1]``. Every check of action
    probabilities words its message with this, after the row's name and a colon."""
    row = np.asarray(row, dtype=np.float64)
    values = f"the probabilities {row_text(row)}"
    if not np.isfinite(row).all():
        return f"{values} are not finite"
    if not ((row >= 0) & (row <= 1)).all():
        return f"{values} are not all in [0, 1]"
    total = float(row.sum())
    if abs(total - 1.0) > PROBABILITY_TOLERANCE:
        return f"{values} sum to {total:.10g}, not 1 (within {PROBABILITY_TOLERANCE})"
    return None


@nb.njit(cache=True, nogil=True)
def taken_log_probabilities_kernel(probs, action, tolerance, logp):
    """The first row of ``probs`` (``[n, k]``) that is not a distribution within ``tolerance`` or whose ``action``
    (``[n]``) is not in ``[0, k)``, -1 if none; ``logp[i] = log probs[i, action[i]]`` (``[n]``) for the rows
    before it."""
    n, k = probs.shape
    for i in range(n):
        total = 0.0
        for a in range(k):
            p = probs[i, a]
            if not (p >= 0.0 and p <= 1.0):  # NaN fails too
                return i
            total += p
        if abs(total - 1.0) > tolerance or action[i] < 0 or action[i] >= k:
            return i
        logp[i] = np.log(probs[i, action[i]])
    return -1


def taken_log_probabilities(probs: np.ndarray, action: np.ndarray, tolerance: float) -> tuple[int, np.ndarray]:
    """NumPy twin of :func:`taken_log_probabilities_kernel`: ``(first bad row or -1, log probs[i, action[i]])``
    (the logs of every row, where the kernel stops at the first bad one)."""
    n, k = probs.shape
    bad = ~((probs >= 0) & (probs <= 1)).all(axis=1) | (np.abs(probs.sum(axis=1) - 1) > tolerance) \
        | (action < 0) | (action >= k)
    with np.errstate(divide="ignore"):
        logp = np.log(probs[np.arange(n), np.clip(action, 0, k - 1)])
    return (int(np.argmax(bad)) if bad.any() else -1), logp


def checked_log_probabilities(probs: np.ndarray, action: np.ndarray, tolerance: float) -> np.ndarray | None:
    """``log pi(A_t | S_t)`` float64 ``[n]`` of a block whose every row passes, else None (the caller then finds and
    names the rows at fault)."""
    logp = np.empty(len(probs))
    return None if first_invalid_row(probs, action, tolerance, logp) >= 0 else logp


def first_invalid_row(probs: np.ndarray, action: np.ndarray, tolerance: float, logp: np.ndarray | None = None) -> int:
    """The first row of ``probs`` that is not a distribution or does not hold its ``action``, -1 if none (the
    logs of the rows before it go into ``logp`` when given)."""
    probs = np.ascontiguousarray(probs, dtype=np.float64)
    logp = np.empty(len(probs)) if logp is None else logp
    return int(taken_log_probabilities_kernel(probs, np.ascontiguousarray(action, dtype=np.int64), tolerance, logp))


def sampled_actions(probs: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """int64 ``[n]``: the action of each row of ``probs`` (``[n, k]``, rows summing to 1 within the tolerance)
    drawn by inverse CDF from ``uniforms`` (``[n]`` in [0, 1)): the first ``a`` with ``u sum_b pi(b) < sum_{b <= a}
    pi(b)``. Scaling ``u`` by the row's sum never draws an action of probability 0, which a row summing to 1 - 2e-7
    (a float32 softmax) once gave the last action for ``u`` past its sum."""
    cumulative = np.cumsum(probs, axis=1)
    return np.minimum((uniforms[:, None] * cumulative[:, -1:] >= cumulative).sum(axis=1), probs.shape[1] - 1)
