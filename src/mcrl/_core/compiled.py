"""numba's start-up, paid once per process before a run starts the clock of its ``seconds``."""

from __future__ import annotations

import functools

import numba as nb


@nb.njit(cache=True)
def identity_kernel(x):
    return x


@functools.cache
def start_numba() -> None:
    """Initialise numba's CPU target by loading one cached kernel.

    The first compiled kernel a process loads costs about 0.4 s: numba loads its registries of implementations,
    and they import scipy.linalg. Every later kernel loads from its cache in milliseconds. A run calls this before it
    starts its clock, so that its ``seconds`` time the run; the whole process (docs/benchmarks.md) still pays it.
    """
    identity_kernel(0)
