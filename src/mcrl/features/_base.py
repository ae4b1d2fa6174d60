"""What every feature kind shares: the checks of its bounds and of the observations it is given, and scaling.

Observations are float64 ``[n, d]``; the bounds ``low`` and ``high`` (float64 ``[d]``, ``low < high``) describe the
box the features cover. Observations outside it are clipped onto it by every kind.
"""

from __future__ import annotations

import numpy as np

from mcrl._core.errors import McrlInputError

MAX_FEATURES = 1 << 24
"""The most features a kind may have without hashing (16.8M weights, 134 MB of float64)."""


def checked_bounds(low, high, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` as contiguous float64 ``[d]``; McrlInputError unless both are finite, equally long and
    ``low < high`` with a finite span ``high - low`` in every coordinate (``-1e308, 1e308`` spans past float64).
    ``what`` names the feature kind in the message."""
    try:
        lo = np.ascontiguousarray(np.atleast_1d(np.asarray(low, dtype=np.float64)))
        hi = np.ascontiguousarray(np.atleast_1d(np.asarray(high, dtype=np.float64)))
    except (TypeError, ValueError):
        raise McrlInputError(f"{what}: bounds low={low!r} and high={high!r} must be arrays of numbers") from None
    if lo.ndim != 1 or hi.ndim != 1 or len(lo) != len(hi) or not len(lo):
        raise McrlInputError(f"{what}: bounds low and high must be 1-d arrays of the same length >= 1, got shapes "
                             f"{lo.shape} and {hi.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        bad = np.flatnonzero(~(np.isfinite(lo) & np.isfinite(hi) & (lo < hi) & np.isfinite(hi - lo)))
    if bad.size:
        k = int(bad[0])
        raise McrlInputError(f"{what}: bounds of coordinate {k} must be finite with low < high and a finite span "
                             f"high - low, got low={float(lo[k])!r}, high={float(hi[k])!r}")
    return lo, hi


def checked_observations(obs, n_dims: int, what: str) -> np.ndarray:
    """``obs`` as contiguous float64 ``[n, n_dims]`` (a 1-d array is read as ``[n, 1]`` when ``n_dims == 1``);
    McrlInputError if its shape is wrong or it holds a NaN."""
    x = np.asarray(obs, dtype=np.float64)
    if x.ndim == 1 and n_dims == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != n_dims:
        raise McrlInputError(f"{what}: observations must have shape [n, {n_dims}], got {x.shape}")
    if np.isnan(x).any():
        row = int(np.flatnonzero(np.isnan(x).any(axis=1))[0])
        raise McrlInputError(f"{what}: observation row {row} holds NaN")
    return np.ascontiguousarray(x)


def scaled_reference(obs: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``s = clip((x - low) / (high - low), 0, 1)``, float64 ``[n, d]``: observations scaled onto the unit box."""
    return np.clip((obs - low) / (high - low), 0.0, 1.0)


def check_count(n_features: int | float, what: str, hint: str) -> int:
    """``n_features`` as an int, or McrlInputError if it exceeds :data:`MAX_FEATURES` (``hint`` says what to
    change). A count may be a float, computed before any cast to int64 could wrap (``inf`` past float64)."""
    if n_features > MAX_FEATURES:
        shown = n_features if isinstance(n_features, int) else f"{n_features:.4g}"
        raise McrlInputError(f"{what} has {shown} features, more than {MAX_FEATURES}; {hint}")
    return int(n_features)


