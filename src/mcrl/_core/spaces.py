"""Finite observation spaces: the map between Gymnasium observations and flat state indices.

A Gymnasium ``Discrete(n, start)`` observation is an int; a ``Tuple`` of ``Discrete`` spaces is a tuple of ints.
mcrl's tables are indexed by one integer, the mixed-radix index of the observation::

    index = sum_k (obs_k - start_k) * prod_{j > k} size_j

so Blackjack's ``Tuple(Discrete(32), Discrete(11), Discrete(2))`` has 704 indices and ``(13, 2, 1)`` is
``13 * 22 + 2 * 2 + 1 = 291``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError

MAX_STATE_ACTION_PAIRS = 1 << 40
"""The most state-action pairs of a space read from a file (8 TiB per float64 table): past this, metadata cannot be
of a log any table could be made for (sizes of 10^30, or products that wrapped int64, crashed the reader)."""


@dataclass(frozen=True)
class StateSpace:
    """A finite space of observations with one component per entry of ``sizes``.

    Attributes:
        sizes: number of values of each component.
        starts: smallest value of each component (Gymnasium's ``Discrete.start``).
        names: column name of each component in episode logs and policy files.
        is_tuple: whether observations are tuples (Gymnasium ``Tuple``) rather than plain ints (``Discrete``).
    """

    sizes: tuple[int, ...]
    starts: tuple[int, ...]
    names: tuple[str, ...]
    is_tuple: bool

    def __post_init__(self) -> None:
        if not (len(self.sizes) == len(self.starts) == len(self.names)) or not self.sizes:
            raise ValueError("StateSpace needs one size, start and name per component")
        if not self.is_tuple and len(self.sizes) != 1:
            raise ValueError("a non-tuple StateSpace has exactly one component")

    @classmethod
    def discrete(cls, n: int, start: int = 0, name: str = "state") -> StateSpace:
        return cls((int(n),), (int(start),), (name,), False)

    @classmethod
    def tuple_of(cls, sizes: Sequence[int], names: Sequence[str], starts: Sequence[int] | None = None) -> StateSpace:
        starts = tuple(0 for _ in sizes) if starts is None else tuple(int(s) for s in starts)
        return cls(tuple(int(s) for s in sizes), starts, tuple(names), True)

    @classmethod
    def from_gymnasium(cls, space, env_id: str = "environment") -> StateSpace:
        """The StateSpace of a Gymnasium ``Discrete`` or ``Tuple``-of-``Discrete`` observation space."""
        from gymnasium import spaces

        if isinstance(space, spaces.Discrete):
            return cls.discrete(int(space.n), int(space.start))
        if isinstance(space, spaces.Tuple) and all(isinstance(s, spaces.Discrete) for s in space.spaces):
            return cls.tuple_of(
                [int(s.n) for s in space.spaces],
                [f"obs_{k}" for k in range(len(space.spaces))],
                [int(s.start) for s in space.spaces],
            )
        shape = f" of shape {space.shape}" if getattr(space, "shape", None) else ""
        raise McrlInputError(
            f"{env_id}: observations are {type(space).__name__}{shape}, not finite: tables (control, exact values, "
            "table policies) need Discrete or a Tuple of Discrete; a learned policy given as code or ONNX is "
            f"evaluated in any env (mcrl predict {env_id} --policy agent.py:policy, docs/learned-agents.md)"
        )

    @property
    def n(self) -> int:
        """The number of flat indices."""
        return math.prod(self.sizes)  # Python's integers: np.prod wrapped past int64 (2^59 + 1 x 32 x 2 gave 64)

    @property
    def _strides(self) -> np.ndarray:
        return np.cumprod((self.sizes[1:] + (1,))[::-1])[::-1].astype(np.int64)

    def index(self, obs) -> int:
        """The flat index of one observation; raises McrlInputError if it is not in the space."""
        components = tuple(obs) if self.is_tuple else (obs,)
        if len(components) != len(self.sizes):
            raise McrlInputError(f"state {obs!r} has {len(components)} components, expected {len(self.sizes)}")
        flat = 0
        for value, size, start, name in zip(components, self.sizes, self.starts, self.names, strict=True):
            if isinstance(value, bool | np.bool_):
                value = int(value)
            if not isinstance(value, int | np.integer) or not start <= value < start + size:
                raise McrlInputError(f"state {obs!r}: {name}={value!r} is outside [{start}, {start + size - 1}]")
            flat = flat * size + int(value) - start
        return flat

    def observation(self, index: int):
        """The Gymnasium observation (int or tuple of ints) of a flat index."""
        values = self.components(np.asarray([index]))
        if self.is_tuple:
            return tuple(int(column[0]) for column in values)
        return int(values[0][0])

    def components(self, indices: np.ndarray) -> list[np.ndarray]:
        """One int64 array per component for an array of flat indices."""
        indices = np.asarray(indices, dtype=np.int64)
        return [
            (indices // stride) % size + start
            for stride, size, start in zip(self._strides, self.sizes, self.starts, strict=True)
        ]

    def indices(self, columns: Sequence[np.ndarray]) -> np.ndarray:
        """Flat indices from one array per component; raises McrlInputError naming the first bad row."""
        flat = np.zeros(len(columns[0]), dtype=np.int64)
        for column, size, start, name in zip(columns, self.sizes, self.starts, self.names, strict=True):
            column = np.asarray(column)
            if not np.issubdtype(column.dtype, np.integer) and column.dtype != np.bool_:
                raise McrlInputError(f"column {name!r} must hold integers, found {column.dtype}")
            column = column.astype(np.int64)
            bad = np.flatnonzero((column < start) | (column >= start + size))
            if bad.size:
                row = int(bad[0])
                raise McrlInputError(
                    f"column {name!r} row {row}: value {column[row]} is outside [{start}, {start + size - 1}]"
                )
            flat = flat * size + (column - start)
        return flat

    def to_json(self, index: int):
        """The observation of ``index`` as JSON data: an int, or a list of ints for tuple spaces."""
        obs = self.observation(index)
        return list(obs) if self.is_tuple else obs

    def from_json(self, value) -> int:
        """The flat index of a JSON observation (an int, or a list for tuple spaces)."""
        if self.is_tuple and isinstance(value, list):
            value = tuple(value)
        return self.index(value)


def updated_states(visits: np.ndarray) -> np.ndarray:
    """int64: the flat states updated; ``visits`` is ``[n_states]`` or ``[n_states, n_actions]``."""
    counts = visits if visits.ndim == 1 else visits.sum(axis=1)
    return np.flatnonzero(counts > 0).astype(np.int64)


def action_records(state_space, actions: np.ndarray, states: np.ndarray) -> list[dict[str, Any]]:
    """``[{"state": OBS, "action": A}]`` for the given flat states."""
    return [{"state": state_space.to_json(int(s)), "action": int(actions[s])} for s in states]


def row_records(state_space, table: np.ndarray, states: np.ndarray, field: str) -> list[dict[str, Any]]:
    """``[{"state": OBS, field: [x_0, x_1, ...]}]``: each state's row of a ``[n_states, n_actions]`` table."""
    return [{"state": state_space.to_json(int(s)), field: table[s].tolist()} for s in states]
