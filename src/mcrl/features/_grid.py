"""State aggregation and one-hot tables: one active feature per observation, the cell of a grid over the bounds
(Sutton & Barto section 9.3, Example 9.1; the table is the special case of cells one state wide).

Coordinate ``k`` is cut into ``n_bins[k]`` cells of width ``width[k]`` starting at ``low[k]``; an observation's cell
is ``c_k = clip(floor((x_k - low_k) / width_k), 0, n_bins_k - 1)`` and its feature the mixed-radix index
``sum_k c_k prod_{j > k} n_bins_j`` (the first coordinate most significant, as :class:`~mcrl.StateSpace` orders table
states). For the 1000-state walk, ``aggregate:100`` over the bounds ``[0, 1000)`` gives 10 groups of 100 states:
states 0-99 are feature 0, ..., states 900-999 feature 9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numba as nb
import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.features._base import check_count, checked_bounds, checked_observations

SPAN_TOLERANCE = 1e-9
"""A span of ``q`` cell widths within this (relative) of a whole number ``m`` has ``m`` cells, not ``m + 1``."""


@nb.njit(cache=True, inline="always")
def grid_cell(x, low, width, n_bins):
    """The mixed-radix cell index of one observation ``x`` (float64 ``[d]``), coordinates clipped to the grid."""
    flat = 0
    for k in range(len(x)):
        b = np.floor((x[k] - low[k]) / width[k])
        c = 0
        if b >= n_bins[k]:
            c = n_bins[k] - 1
        elif b > 0:
            c = np.int64(b)
        flat = flat * n_bins[k] + c
    return flat


@nb.njit(cache=True, nogil=True)
def grid_active_kernel(obs, low, width, n_bins):
    """int64 ``[n, 1]``: the cell of each row of ``obs`` (float64 ``[n, d]``; ``low``, ``width`` float64 ``[d]``,
    ``n_bins`` int64 ``[d]``). Rows must not hold NaN."""
    out = np.empty((obs.shape[0], 1), np.int64)
    for i in range(obs.shape[0]):
        out[i, 0] = grid_cell(obs[i], low, width, n_bins)
    return out


def grid_active_reference(obs: np.ndarray, low: np.ndarray, width: np.ndarray, n_bins: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`grid_active_kernel`."""
    cells = np.clip(np.floor((obs - low) / width), 0, n_bins - 1).astype(np.int64)
    return np.ravel_multi_index(tuple(cells.T), tuple(int(n) for n in n_bins))[:, None].astype(np.int64)


def dense_from_active(active: np.ndarray, n_features: int) -> np.ndarray:
    """float64 ``[n, n_features]``: the 0/1 matrix of sparse features (a feature listed twice counts twice)."""
    dense = np.zeros((active.shape[0], n_features))
    np.add.at(dense, (np.repeat(np.arange(active.shape[0]), active.shape[1]), active.ravel()), 1.0)
    return dense


def number_text(x: float) -> str:
    """``100`` for 100.0, ``0.25`` for 0.25: a number as a spec writes it."""
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def cells_across(span: np.ndarray, width: np.ndarray) -> np.ndarray:
    """float64 ``[d]``: how many cells of ``width`` cover ``span``, whole numbers (a whole number of widths, within
    the tolerance, is exact), as floats so that a count past int64 (or ``inf``) reaches the size check unwrapped."""
    with np.errstate(over="ignore", invalid="ignore"):
        q = span / width
        whole = np.round(q)
        return np.maximum(np.where(np.abs(q - whole) <= SPAN_TOLERANCE * np.maximum(1.0, whole), whole,
                                   np.ceil(q)), 1.0)


def grid_bins(cells: np.ndarray, what: str, hint: str) -> tuple[np.ndarray, int]:
    """``(n_bins, n_features)``: the whole-number float cell counts ``cells`` (``[d]``) as int64 and their product,
    McrlInputError (:func:`check_count`) when that exceeds the cap, checked before the cast could wrap."""
    n_features = check_count(math.prod(cells.tolist()), what, hint)
    return cells.astype(np.int64), n_features


class GridCells:
    """What state aggregation and one-hot share: a grid of cells ``width`` wide from ``low``, ``n_bins`` along each
    coordinate, one active feature per observation (its cell's flat index)."""

    def active(self, obs) -> np.ndarray:
        """int64 ``[n, 1]``: the cell of each observation (NumPy)."""
        return grid_active_reference(checked_observations(obs, len(self.low), self.spec), self.low, self.width,
                                     self.n_bins)

    def active_compiled(self, obs) -> np.ndarray:
        """:meth:`active` by the compiled kernel."""
        return grid_active_kernel(checked_observations(obs, len(self.low), self.spec), self.low, self.width,
                                  self.n_bins)

    def transform(self, obs) -> np.ndarray:
        """float64 ``[n, n_features]``: the 0/1 indicator of each observation's cell."""
        return dense_from_active(self.active(obs), self.n_features)


@dataclass(frozen=True, eq=False)
class StateAggregation(GridCells):
    """State aggregation ``aggregate:SIZE``: groups of ``size`` consecutive states of a table (or cells ``size``
    wide along each coordinate of a bounded vector), one active feature per observation (Sutton & Barto 9.3).

    Attributes:
        low, high: float64 ``[d]``, the bounds (a table: ``(first index, last index + 1)``).
        size: the width of a group in observation units (a number of states for a table).
        n_bins: int64 ``[d]``, the groups along each coordinate: ``ceil((high - low) / size)``.
        n_features: ``prod(n_bins)``.
    """

    low: np.ndarray
    high: np.ndarray
    size: float
    n_bins: np.ndarray = field(init=False)
    n_features: int = field(init=False)
    sparse: ClassVar[bool] = True
    n_active: ClassVar[int] = 1

    def __post_init__(self) -> None:
        low, high = checked_bounds(self.low, self.high, "aggregate")
        if isinstance(self.size, bool) or not isinstance(self.size, int | float | np.integer | np.floating) \
                or not (math.isfinite(self.size) and self.size > 0):
            raise McrlInputError(f"aggregate: SIZE must be a number > 0, got {self.size!r}")
        object.__setattr__(self, "size", float(self.size))
        n_bins, n_features = grid_bins(cells_across(high - low, np.full(len(low), self.size)), self.spec,
                                       "use a larger SIZE")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "n_bins", n_bins)
        object.__setattr__(self, "n_features", n_features)

    @property
    def spec(self) -> str:
        return f"aggregate:{number_text(self.size)}"

    @property
    def width(self) -> np.ndarray:
        return np.full(len(self.low), self.size)



@dataclass(frozen=True, eq=False)
class OneHot(GridCells):
    """The table as features, ``onehot``: one feature per table state (a grid of cells one state wide), so
    linear function approximation with it is the tabular method.

    Attributes:
        low, high: float64 ``[d]``, the table's bounds ``(first index, last index + 1)`` per coordinate (the spans
            must be whole numbers of states).
        n_bins: int64 ``[d]``, the states along each coordinate.
        n_features: the number of table states; feature ``i`` is the state of flat index ``i``.
    """

    low: np.ndarray
    high: np.ndarray
    n_bins: np.ndarray = field(init=False)
    n_features: int = field(init=False)
    sparse: ClassVar[bool] = True
    n_active: ClassVar[int] = 1
    spec: ClassVar[str] = "onehot"

    def __post_init__(self) -> None:
        low, high = checked_bounds(self.low, self.high, "onehot")
        span = high - low
        if (np.abs(span - np.round(span)) > SPAN_TOLERANCE * np.maximum(1.0, span)).any():
            raise McrlInputError(f"onehot: the bounds must span a whole number of table states in every coordinate, "
                                 f"got high - low = {span.tolist()}")
        n_bins, n_features = grid_bins(np.round(span), "onehot", "use aggregate:SIZE or tiles")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "n_bins", n_bins)
        object.__setattr__(self, "n_features", n_features)

    @property
    def width(self) -> np.ndarray:
        return np.ones(len(self.low))

