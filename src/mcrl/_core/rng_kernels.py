"""A random generator inside compiled kernels: xoshiro256** (Blackman & Vigna, "Scrambled linear pseudorandom number
generators", ACM TOMS 47(4), 2021), seeded from a NumPy :class:`~numpy.random.Generator`.

A kernel that needs hundreds of millions of draws (the bootstrap's resample counts) cannot afford NumPy's API per
draw (3-4 ns a word on this project's machines, through an array written and read back); the generator's step is a
few integer operations inlined in the kernel's loop. Its state, four words, comes from the stream's NumPy generator
(:func:`kernel_state`), so every stream still starts from :class:`~numpy.random.SeedSequence` spawning
(:mod:`mcrl._core.rng`) and is the same bits for the same seed on any number of threads.

Each kernel has its plain-Python twin beside it (``*_reference``); the tests run both.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["TWO_DRAWS_MAX", "kernel_state", "next_word", "uniform_counts_kernel", "uniform_counts_reference",
           "words_reference"]

MASK_64 = (1 << 64) - 1
TWO_DRAWS_MAX = 1 << 20
"""Up to this many categories a word gives two draws (its two 32-bit halves), each category's chance ``1 / n``
within a relative ``n / 2^32`` (at most ``2^-12``); above it, one draw per word from its top 53 bits."""


def kernel_state(rng: np.random.Generator) -> np.ndarray:
    """uint64 ``[4]``: a xoshiro256** state drawn from ``rng`` (never all zero, the generator's one fixed point)."""
    state = rng.integers(0, 1 << 64, size=4, dtype=np.uint64)
    if not state.any():
        state[0] = 1
    return state


@nb.njit(cache=True, inline="always")
def rotate_left(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@nb.njit(cache=True, inline="always")
def next_word(s0, s1, s2, s3):
    """``(word, s0, s1, s2, s3)``: xoshiro256**'s next 64-bit word and the state after it."""
    word = rotate_left(s1 * np.uint64(5), 7) * np.uint64(9)
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = rotate_left(s3, 45)
    return word, s0, s1, s2, s3


def words_reference(state: np.ndarray, k: int) -> tuple[list[int], np.ndarray]:
    """Plain-Python twin of :func:`next_word`: ``k`` words from ``state`` and the state after them."""
    s0, s1, s2, s3 = (int(x) for x in state)

    def rotate(x: int, r: int) -> int:
        return ((x << r) | (x >> (64 - r))) & MASK_64

    words = []
    for _ in range(k):
        words.append(rotate(s1 * 5 & MASK_64, 7) * 9 & MASK_64)
        t = s1 << 17 & MASK_64
        s2 ^= s0
        s3 ^= s1
        s1 ^= s2
        s0 ^= s3
        s2 ^= t
        s3 = rotate(s3, 45)
    return words, np.array([s0, s1, s2, s3], dtype=np.uint64)


@nb.njit(cache=True, inline="always")
def uniform_counts_kernel(counts, state):
    """Fill ``counts`` (float64 ``[n]``) with how often each of ``n`` categories comes up in ``n`` uniform draws
    with replacement (a multinomial with equal chances), advancing ``state`` (uint64 ``[4]``) in place.

    A draw from a 32-bit half ``h`` of a word is ``(h n) >> 32`` (Lemire's multiply-shift, no division); up to
    :data:`TWO_DRAWS_MAX` categories a word gives two draws (its high half, then its low half), above it one,
    ``floor(u n)`` with ``u`` the word's top 53 bits over ``2^53``.
    """
    n = len(counts)
    counts[:] = 0.0
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    if n <= TWO_DRAWS_MAX:
        n_64, low = np.uint64(n), np.uint64(0xFFFFFFFF)
        for _ in range(n // 2):
            word, s0, s1, s2, s3 = next_word(s0, s1, s2, s3)
            counts[((word >> np.uint64(32)) * n_64) >> np.uint64(32)] += 1.0
            counts[((word & low) * n_64) >> np.uint64(32)] += 1.0
        if n % 2:
            word, s0, s1, s2, s3 = next_word(s0, s1, s2, s3)
            counts[((word >> np.uint64(32)) * n_64) >> np.uint64(32)] += 1.0
    else:
        for _ in range(n):
            word, s0, s1, s2, s3 = next_word(s0, s1, s2, s3)
            counts[min(int((word >> np.uint64(11)) * 2.0**-53 * n), n - 1)] += 1.0
    state[0], state[1], state[2], state[3] = s0, s1, s2, s3


def uniform_counts_reference(n: int, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain-Python twin of :func:`uniform_counts_kernel`: ``(counts, state after)`` for ``n`` categories."""
    if n <= TWO_DRAWS_MAX:
        words, state = words_reference(state, (n + 1) // 2)
        draws = [d for w in words for d in ((w >> 32) * n >> 32, (w & 0xFFFFFFFF) * n >> 32)][:n]
    else:
        words, state = words_reference(state, n)
        draws = [min(int((w >> 11) * 2.0**-53 * n), n - 1) for w in words]
    return np.bincount(draws, minlength=n).astype(float), state
