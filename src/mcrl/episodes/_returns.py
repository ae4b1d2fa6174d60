"""Returns and first visits of the episodes of a batch (numba kernels with NumPy twins).

``G_t = R_{t+1} + gamma * G_{t+1}``, with ``G`` of the step after the last equal to 0 (Sutton & Barto eq. 3.9).
A step is a *first visit* of its key (a state, or a state-action pair) if the key does not occur earlier in the
same episode (Sutton & Barto section 5.1).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mcrl._core.checks import check_gamma, check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl.episodes._batch import checked_offsets


@nb.njit(cache=True, nogil=True)
def discounted_returns_kernel(reward, offsets, gamma):
    """float64 ``[n_steps]``: ``G_t`` of every step; episodes are ``offsets[i]:offsets[i+1]``."""
    g_t = np.empty(len(reward), np.float64)
    for i in range(len(offsets) - 1):
        g = 0.0
        for k in range(offsets[i + 1] - 1, offsets[i] - 1, -1):
            g = reward[k] + gamma * g
            g_t[k] = g
    return g_t


def discounted_returns_reference(reward: np.ndarray, offsets: np.ndarray, gamma: float) -> np.ndarray:
    """Plain-Python twin of :func:`discounted_returns_kernel` (used by the tests)."""
    g_t = np.empty(len(reward))
    for i in range(len(offsets) - 1):
        g = 0.0
        for k in reversed(range(offsets[i], offsets[i + 1])):
            g = reward[k] + gamma * g
            g_t[k] = g
    return g_t


@nb.njit(cache=True, nogil=True)
def first_visit_mask_kernel(key, offsets, n_keys):
    """bool ``[n_steps]``: True where ``key[k]`` occurs for the first time in its episode."""
    last_seen = np.full(n_keys, -1, np.int64)
    first = np.zeros(len(key), np.bool_)
    for i in range(len(offsets) - 1):
        for k in range(offsets[i], offsets[i + 1]):
            if last_seen[key[k]] != i:
                last_seen[key[k]] = i
                first[k] = True
    return first


def first_visit_mask_reference(key: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`first_visit_mask_kernel`: the first row of each (episode, key) pair."""
    episode = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    first = np.zeros(len(key), bool)
    _, first_rows = np.unique(np.stack([episode, key]), axis=1, return_index=True)
    first[first_rows] = True
    return first


def discounted_returns(reward: np.ndarray, offsets: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """``G_t`` for every step of a batch (see the module docstring).

    Args:
        reward: float ``[n_steps]``, the rewards ``R_{t+1}`` of the steps, episode after episode.
        offsets: int ``[n_episodes + 1]``: episode ``i`` is rows ``offsets[i]:offsets[i+1]``; McrlInputError unless
            they run from 0 to ``n_steps`` without decreasing.
        gamma: discount in ``[0, 1]``.

    Returns:
        float64 ``[n_steps]``: ``G_t`` of every step, each episode's returns stopping at its end.
    """
    reward = np.ascontiguousarray(reward, np.float64)
    return discounted_returns_kernel(reward, checked_offsets(offsets, len(reward)), check_gamma(gamma))


def first_visit_mask(key: np.ndarray, offsets: np.ndarray, n_keys: int) -> np.ndarray:
    """True at the first occurrence of each key within each episode.

    Args:
        key: integer ``[n_steps]`` keys (states, or ``s * n_actions + a``), each in ``[0, n_keys - 1]``;
            McrlInputError otherwise.
        offsets: int ``[n_episodes + 1]`` episode boundaries, as for :func:`discounted_returns`.
        n_keys: the number of keys, an integer >= 1.

    Returns:
        bool ``[n_steps]``.
    """
    key = np.ascontiguousarray(key, np.int64)
    n_keys = check_positive_int(n_keys, "n_keys")
    if len(key) and (key.min() < 0 or key.max() >= n_keys):  # the kernel indexes a table of n_keys by them
        raise McrlInputError(f"keys must be in [0, {n_keys - 1}], got {int(key.min())} to {int(key.max())}")
    return first_visit_mask_kernel(key, checked_offsets(offsets, len(key)), n_keys)

