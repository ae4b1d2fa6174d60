"""Action distributions a function of observations returns for a block of steps: the one-pass test that each row is
a distribution (as :func:`mcrl.policies._tabular.distribution_rows` defines one), the log-probabilities of the actions
taken, and sampling actions from them.

A target or a policy given as code returns every action's probability ``pi(. | S_t)``, float64 ``[n, k]``, for a
block of observations. Every row must be a distribution (each value in [0, 1], summing to 1 within a tolerance)
and, for logged steps, hold the logged action (``A_t < k``). The compiled kernel tests the rows in one pass and
takes the logs; only when a row fails does the caller build its row-by-row checks (which name the row and the
problem). :func:`taken_log_probabilities` is its NumPy twin (the same results, tested).
"""

from __future__ import annotations

import numba as nb
import numpy as np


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
