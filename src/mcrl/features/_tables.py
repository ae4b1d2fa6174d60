"""Features of the states of a table (a finite observation space): bounds, observations and feature tables.

A table state of flat index ``i`` is observed as its components (``StateSpace.components``, ``[d]`` integers), and
each component ``v`` is the unit cell ``[v, v + 1)``: the bounds of a table are ``low = starts`` and
``high = starts + sizes``, so ``aggregate:SIZE`` groups ``SIZE`` consecutive states and ``tiles:T:P`` over 1000
states has tiles ``1000 / P`` states wide, as in Sutton & Barto's chapter 9.
"""

from __future__ import annotations

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.features._grid import dense_from_active

MAX_DENSE_ENTRIES = 1 << 27
"""The most numbers a dense table of features over table states may hold (1 GiB of float64)."""


def table_bounds(state_space: StateSpace) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, float64 ``[d]``: ``starts`` and ``starts + sizes`` of the table's components."""
    low = np.asarray(state_space.starts, dtype=np.float64)
    return low, low + np.asarray(state_space.sizes, dtype=np.float64)


def table_observations(state_space: StateSpace) -> np.ndarray:
    """float64 ``[n_states, d]``: the components of every table state, row ``i`` the state of flat index ``i``."""
    return np.stack(state_space.components(np.arange(state_space.n)), axis=1).astype(np.float64)


def check_dense_size(spec: str, n_rows: int, n_columns: int, hint: str) -> None:
    """McrlInputError naming ``spec`` and the size when a dense float64 ``[n_rows, n_columns]`` table of its
    features would hold more than :data:`MAX_DENSE_ENTRIES` numbers (``hint`` says what to change)."""
    if n_rows * n_columns > MAX_DENSE_ENTRIES:
        raise McrlInputError(f"{spec} needs a dense table of features [{n_rows}, {n_columns}] "
                             f"({8 * n_rows * n_columns / 2 ** 30:.3g} GiB), more than {MAX_DENSE_ENTRIES:,} numbers "
                             f"(1 GiB); {hint}")


def feature_table(features, state_space: StateSpace) -> np.ndarray:
    """The features of every table state: int64 ``[n_states, n_active]`` active indices for a sparse kind,
    float64 ``[n_states, n_features]`` values for a dense one (:func:`dense_feature_table`)."""
    if features.sparse:
        return features.active(table_observations(state_space))
    return dense_feature_table(features, state_space)


def dense_feature_table(features, state_space: StateSpace, hint: str = "use fewer features") -> np.ndarray:
    """float64 ``[n_states, n_features]``: the feature vector ``x(s)`` of every table state (dense for any kind);
    McrlInputError (:func:`check_dense_size`) beyond :data:`MAX_DENSE_ENTRIES` numbers."""
    check_dense_size(features.spec, state_space.n, features.n_features, hint)
    return features.transform(table_observations(state_space))


def used_feature_table(features, state_space: StateSpace, hint: str = "use fewer features"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """``(x, used)``: the dense features of every table state over only the features some state has, float64
    ``[n_states, n_used]``, and those features' indices, int64 ``[n_used]`` ascending (all of a dense kind), so
    that ``x(s) . w = x[s] . w[used]`` for any weights: hashed tiles over a small table stay small. McrlInputError
    (:func:`check_dense_size`) beyond :data:`MAX_DENSE_ENTRIES` numbers."""
    if not features.sparse:
        return dense_feature_table(features, state_space, hint), np.arange(features.n_features)
    active = feature_table(features, state_space)
    used, compact = np.unique(active, return_inverse=True)
    check_dense_size(features.spec, state_space.n, len(used), hint)
    return dense_from_active(compact.reshape(active.shape), len(used)), used
