"""The one place random generators are made.

Every random stream in mcrl comes from :class:`numpy.random.SeedSequence` spawning: a run's seed gives a root
sequence, the root spawns one child per stream block, and each block spawns separate children for the
environment and the policy. Nothing uses ``seed + i`` or the global ``np.random`` state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SeedLike = int | np.random.SeedSequence | None


def as_seed_sequence(seed: SeedLike) -> np.random.SeedSequence:
    """A fresh SeedSequence for ``seed`` (an int >= 0, a SeedSequence, or None for OS entropy)."""
    if isinstance(seed, np.random.SeedSequence):
        return np.random.SeedSequence(seed.entropy, spawn_key=seed.spawn_key, pool_size=seed.pool_size)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0):
        from mcrl._core.errors import McrlInputError

        raise McrlInputError(f"seed must be a non-negative integer, a numpy SeedSequence, or None, got {seed!r}"
                             + (" (a Generator seeds the control learners and the evaluation; here draw an int from "
                                "it: int(rng.integers(2**63)))" if isinstance(seed, np.random.Generator) else ""))
    return np.random.SeedSequence(None if seed is None else int(seed))


@dataclass(frozen=True)
class Stream:
    """The two generators of one block of episodes: one for the environment, one for the policy."""

    env: np.random.Generator
    policy: np.random.Generator


def spawn_streams(seed: SeedLike, n_streams: int) -> list[Stream]:
    """``n_streams`` independent (environment, policy) generator pairs, the same for the same seed.

    Args:
        seed: an int >= 0, a SeedSequence, or None (OS entropy: not repeatable); McrlInputError otherwise.
        n_streams: the number of streams, an integer >= 1; McrlInputError otherwise.

    Returns:
        ``n_streams`` :class:`Stream` (block ``i`` from ``SeedSequence(seed).spawn(n_streams)[i]``, split in two).
    """
    from mcrl._core.checks import check_positive_int

    blocks = as_seed_sequence(seed).spawn(check_positive_int(n_streams, "n_streams"))
    streams = []
    for block in blocks:
        env_seq, policy_seq = block.spawn(2)
        streams.append(Stream(np.random.Generator(np.random.PCG64(env_seq)),
                              np.random.Generator(np.random.PCG64(policy_seq))))
    return streams


def as_generator(seed: SeedLike | np.random.Generator) -> np.random.Generator:
    """The generator a function draws from: ``seed`` itself when it is a Generator, else the first generator of
    :func:`spawn_generators` for it."""
    return seed if isinstance(seed, np.random.Generator) else spawn_generators(seed, 1)[0]


def spawn_generators(seed: SeedLike, n: int) -> list[np.random.Generator]:
    """``n`` independent generators from one seed (for bootstrap, splits and other non-episode streams)."""
    return [np.random.Generator(np.random.PCG64(child)) for child in as_seed_sequence(seed).spawn(n)]


DEFAULT_STREAMS = 8
"""Blocks of episodes per run; results depend on this and the seed, not on the thread count."""


def random_half(n: int, rng: np.random.Generator) -> np.ndarray:
    """bool ``[n]`` with ``n // 2`` True, every such subset equally likely.

    Each position is True with probability 1/2 (a random bit), then a uniform choice of the surplus turns False (or
    of the deficit True): a uniform subset of one size, thinned or grown uniformly, is a uniform subset of the other
    (a permutation of all positions does the same at several times the cost on millions of positions)."""
    chosen = np.unpackbits(np.frombuffer(rng.bytes(-(-n // 8)), np.uint8), count=n).view(bool)
    surplus = int(np.count_nonzero(chosen)) - n // 2
    if surplus:
        movers = np.flatnonzero(chosen if surplus > 0 else ~chosen)
        chosen[rng.choice(movers, abs(surplus), replace=False)] = surplus < 0
    return chosen
