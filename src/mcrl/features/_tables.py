"""Features of the states of a table (a finite observation space): bounds, observations and feature tables.

A table state of flat index ``i`` is observed as its components (``StateSpace.components``, ``[d]`` integers), and
each component ``v`` is the unit cell ``[v, v + 1)``: the bounds of a table are ``low = starts`` and
``high = starts + sizes``, so ``aggregate:SIZE`` groups ``SIZE`` consecutive states and ``tiles:T:P`` over 1000
states has tiles ``1000 / P`` states wide, as in Sutton & Barto's chapter 9.
"""

from __future__ import annotations

import numpy as np

from mcrl._core.spaces import StateSpace


def table_bounds(state_space: StateSpace) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, float64 ``[d]``: ``starts`` and ``starts + sizes`` of the table's components."""
    low = np.asarray(state_space.starts, dtype=np.float64)
    return low, low + np.asarray(state_space.sizes, dtype=np.float64)


def table_observations(state_space: StateSpace) -> np.ndarray:
    """float64 ``[n_states, d]``: the components of every table state, row ``i`` the state of flat index ``i``."""
    return np.stack(state_space.components(np.arange(state_space.n)), axis=1).astype(np.float64)


def feature_table(features, state_space: StateSpace) -> np.ndarray:
    """The features of every table state: int64 ``[n_states, n_active]`` active indices for a sparse kind,
    float64 ``[n_states, n_features]`` values for a dense one."""
    obs = table_observations(state_space)
    return features.active(obs) if features.sparse else features.transform(obs)


def dense_feature_table(features, state_space: StateSpace) -> np.ndarray:
    """float64 ``[n_states, n_features]``: the feature vector ``x(s)`` of every table state (dense for any kind)."""
    return features.transform(table_observations(state_space))
