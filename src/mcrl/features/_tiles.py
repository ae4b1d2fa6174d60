"""Tile coding with Sutton's asymmetric offsets (Sutton & Barto section 9.5.4), optionally hashed.

``tiles:T:P`` lays ``T`` tilings over the bounds, each a grid of tiles ``w_k = (high_k - low_k) / P`` wide along
coordinate ``k``. Tiling ``t`` is displaced by ``t (1, 3, 5, ..., 2d - 1)`` in units of ``w / T`` (the book's
displacement vector, which avoids the diagonal artefacts of uniform offsets), taken modulo one tile width. With
``u_k = clip((x_k - low_k) / w_k, 0, P)`` the tile of tiling ``t`` along coordinate ``k`` is

    c_{t,k} = floor(u_k + ((t (2k + 1)) mod T) / T)          in {0, ..., P}

so each tiling has ``(P + 1)^d`` tiles (the extra tile per coordinate covers the displaced edge) and the feature
of tiling ``t`` is ``t (P + 1)^d + sum_k c_{t,k} (P + 1)^{d - 1 - k}``: ``T (P + 1)^d`` features, exactly ``T``
active (value 1) for every observation, one per tiling. For the 1000-state walk, ``tiles:50:5`` over ``[0, 1000)``
has tiles 200 states wide offset by 4 states, as in the book's Figure 9.10.

With a hash size ``H`` (``tiles:T:P:H``) the feature is ``mix(index) mod H`` instead, ``mix`` the 64-bit finaliser
of splitmix64 (Steele, Lea & Flood 2014) of that int64 index (so ``T (P + 1)^d`` must be below 2^63, else the
spec is refused): any number of coordinates fits in ``H`` weights, at the cost of
collisions (two tiles sharing a weight; a collision within one observation's tiles lists that weight twice, as a
feature of value 2 in ``transform``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numba as nb
import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.features._base import MAX_FEATURES, checked_bounds, checked_observations
from mcrl.features._grid import dense_from_active

MIX_ADD = np.uint64(0x9E3779B97F4A7C15)
MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
MIX_2 = np.uint64(0x94D049BB133111EB)
S30, S27, S31 = np.uint64(30), np.uint64(27), np.uint64(31)
INDEX_LIMIT = 1 << 63
"""The unhashed tile index ``t (P + 1)^d + flat`` is int64 in both twins: ``T (P + 1)^d`` must stay below this."""


@nb.njit(cache=True, inline="always")
def mix64(index):
    """splitmix64's finaliser of ``index + golden gamma`` (uint64 arithmetic, wrapping)."""
    z = np.uint64(index) + MIX_ADD
    z = (z ^ (z >> S30)) * MIX_1
    z = (z ^ (z >> S27)) * MIX_2
    return z ^ (z >> S31)


def mix64_reference(index: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`mix64` (uint64 arrays wrap on overflow)."""
    with np.errstate(over="ignore"):
        z = index.astype(np.uint64) + MIX_ADD
        z = (z ^ (z >> S30)) * MIX_1
        z = (z ^ (z >> S27)) * MIX_2
        return z ^ (z >> S31)


@nb.njit(cache=True, inline="always")
def tile_row(x, low, width, n_tilings, tiles_per_dim, hash_size, out):
    """The ``n_tilings`` active features of one observation ``x`` into ``out`` (int64 ``[n_tilings]``)."""
    d = len(x)
    side = tiles_per_dim + 1
    per_tiling = side ** d
    for t in range(n_tilings):
        flat = 0
        for k in range(d):
            u = (x[k] - low[k]) / width[k]
            if u < 0.0:
                u = 0.0
            elif u > tiles_per_dim:
                u = float(tiles_per_dim)
            shift = ((t * (2 * k + 1)) % n_tilings) / n_tilings
            flat = flat * side + np.int64(np.floor(u + shift))
        index = t * per_tiling + flat
        if hash_size > 0:
            index = np.int64(mix64(index) % np.uint64(hash_size))
        out[t] = index


@nb.njit(cache=True, nogil=True)
def tile_active_kernel(obs, low, width, n_tilings, tiles_per_dim, hash_size):
    """int64 ``[n, n_tilings]``: the active tiles of each row of ``obs`` (float64 ``[n, d]``); ``width`` float64
    ``[d]`` is the tile width, ``hash_size`` 0 for no hashing. Rows must not hold NaN."""
    out = np.empty((obs.shape[0], n_tilings), np.int64)
    for i in range(obs.shape[0]):
        tile_row(obs[i], low, width, n_tilings, tiles_per_dim, hash_size, out[i])
    return out


def tile_active_reference(obs: np.ndarray, low: np.ndarray, width: np.ndarray, n_tilings: int, tiles_per_dim: int,
                          hash_size: int) -> np.ndarray:
    """NumPy twin of :func:`tile_active_kernel`."""
    n, d = obs.shape
    side = tiles_per_dim + 1
    u = np.clip((obs - low) / width, 0.0, float(tiles_per_dim))  # [n, d]
    t = np.arange(n_tilings)
    shift = ((t[:, None] * (2 * np.arange(d)[None, :] + 1)) % n_tilings) / n_tilings  # [T, d]
    cells = np.floor(u[:, None, :] + shift[None, :, :]).astype(np.int64)  # [n, T, d]
    strides = side ** np.arange(d - 1, -1, -1, dtype=np.int64)
    index = t[None, :] * side ** d + cells @ strides
    if hash_size > 0:
        index = (mix64_reference(index) % np.uint64(hash_size)).astype(np.int64)
    return index.astype(np.int64)


def checked_count(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise McrlInputError(f"tiles: {name} must be an integer >= {low}, got {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class TileCoding:
    """Tile coding ``tiles:TILINGS:TILES_PER_DIM[:HASH_SIZE]`` (Sutton & Barto 9.5.4; the module docstring gives
    the offsets and the indices). Sparse: ``n_tilings`` active features of value 1.

    Attributes:
        low, high: float64 ``[d]``, the bounds the tiles cover.
        n_tilings: ``T``, the number of tilings (Sutton & Barto suggest a power of 2 >= 4 d).
        tiles_per_dim: ``P``, tiles per coordinate across the bounds (each tiling has ``P + 1`` per coordinate).
        hash_size: ``H`` > 0 to hash tiles into ``H`` weights, or 0 for none.
        n_features: ``T (P + 1)^d``, or ``H`` when hashed.
    """

    low: np.ndarray
    high: np.ndarray
    n_tilings: int
    tiles_per_dim: int
    hash_size: int = 0
    n_features: int = field(init=False)
    sparse: ClassVar[bool] = True

    def __post_init__(self) -> None:
        low, high = checked_bounds(self.low, self.high, "tiles")
        n_tilings = checked_count(self.n_tilings, "TILINGS", 1)
        tiles = checked_count(self.tiles_per_dim, "TILES_PER_DIM", 1)
        hash_size = checked_count(self.hash_size, "HASH_SIZE", 0)
        if hash_size > MAX_FEATURES:
            raise McrlInputError(f"tiles: HASH_SIZE must be at most {MAX_FEATURES}, got {hash_size}")
        unhashed = n_tilings * (tiles + 1) ** len(low)
        if unhashed >= INDEX_LIMIT:
            raise McrlInputError(
                f"tiles:{n_tilings}:{tiles} over {len(low)} coordinates numbers its tiles up to T (P + 1)^d = "
                f"{unhashed:.4g}, past int64 (2^63), before hashing; use fewer TILINGS or TILES_PER_DIM")
        if hash_size == 0 and unhashed > MAX_FEATURES:
            raise McrlInputError(
                f"tiles:{n_tilings}:{tiles} over {len(low)} coordinates has {unhashed} tiles, more than "
                f"{MAX_FEATURES}; hash them: tiles:{n_tilings}:{tiles}:HASH_SIZE (e.g. 4096)")
        for name, value in (("low", low), ("high", high), ("n_tilings", n_tilings), ("tiles_per_dim", tiles),
                            ("hash_size", hash_size), ("n_features", hash_size or unhashed)):
            object.__setattr__(self, name, value)

    @property
    def spec(self) -> str:
        suffix = f":{self.hash_size}" if self.hash_size else ""
        return f"tiles:{self.n_tilings}:{self.tiles_per_dim}{suffix}"

    @property
    def n_active(self) -> int:
        return self.n_tilings

    @property
    def width(self) -> np.ndarray:
        """float64 ``[d]``: the tile width along each coordinate."""
        return (self.high - self.low) / self.tiles_per_dim

    def active(self, obs) -> np.ndarray:
        """int64 ``[n, n_tilings]``: the active tile of each tiling for each observation (NumPy)."""
        x = checked_observations(obs, len(self.low), self.spec)
        return tile_active_reference(x, self.low, self.width, self.n_tilings, self.tiles_per_dim, self.hash_size)

    def active_compiled(self, obs) -> np.ndarray:
        """:meth:`active` by the compiled kernel."""
        x = checked_observations(obs, len(self.low), self.spec)
        return tile_active_kernel(x, self.low, self.width, self.n_tilings, self.tiles_per_dim, self.hash_size)

    def transform(self, obs) -> np.ndarray:
        """float64 ``[n, n_features]``: the count of active tiles per feature (1, or more on a hash collision)."""
        return dense_from_active(self.active(obs), self.n_features)
