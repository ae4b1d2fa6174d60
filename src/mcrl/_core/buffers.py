"""Resumable kernels: the progress array they keep between calls and the buffers that grow between calls.

A kernel that writes episodes into preallocated arrays returns False when they are full; the caller grows them
(:func:`run_growing`) and calls again, and the kernel carries on from ``progress`` where it stopped.
"""

from __future__ import annotations

import numpy as np

# Progress of a resumable kernel, kept in an int64 array between calls: the next episode to play, the state and
# length of an episode that outgrew the buffers (0 if none), and running counts.
NEXT_EPISODE, PENDING_STATE, PENDING_LENGTH, N_STEPS, N_TRUNCATED = range(5)


def new_progress() -> np.ndarray:
    return np.zeros(5, np.int64)


def run_growing(call, buffers: list[np.ndarray], limit: int) -> list[np.ndarray]:
    """Call a resumable kernel until it finishes, doubling its buffers (keeping their contents) when it asks.

    ``call(buffers)`` returns True when done, False when an episode outgrew the buffers. Buffers never grow inside
    the kernels: an array reassigned in a numba loop costs reference counting on every step.
    """
    while not call(buffers):
        capacity = min(2 * len(buffers[0]), max(limit, len(buffers[0]) + 1))
        grown = []
        for buffer in buffers:
            bigger = np.zeros(capacity, buffer.dtype)
            bigger[: len(buffer)] = buffer
            grown.append(bigger)
        buffers = grown
    return buffers
