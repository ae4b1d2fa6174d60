"""The four functions every compiled environment provides to mcrl's numba kernels.

Each compiled environment has a parameter namedtuple (``BlackjackParams``, ``TabularParams``) and registers a
numba ``@overload`` of these stubs for it, so one kernel (simulation, prediction, control) serves every compiled
environment and is still cached on disk. An environment's *internal* state is an int64 that may carry more than
the observation (Blackjack remembers whether the hand is a natural); ``env_observe`` gives the observation's flat
index, which is what tables and episode batches hold.

    env_reset(params, gen) -> state                     start of an episode, as the environment deals it
    env_exploring_start(params, gen) -> state           a start drawn uniformly from the exploring-start states
    env_step(params, state, action, gen) -> (state, reward, terminated)
    env_observe(params, state) -> observation index

``gen`` is where the rules get their uniforms, through :func:`draw_uniform`: a ``numpy.random.Generator`` or a
:class:`UniformSource` (a given vector of uniforms, then a generator).
"""

from collections import namedtuple

import numba as nb
from numba.extending import overload


def env_reset(params, gen):  # pragma: no cover - numba overloads replace it
    raise NotImplementedError("env_reset is only callable from numba kernels")


def env_exploring_start(params, gen):  # pragma: no cover
    raise NotImplementedError("env_exploring_start is only callable from numba kernels")


def env_step(params, state, action, gen):  # pragma: no cover
    raise NotImplementedError("env_step is only callable from numba kernels")


def env_observe(params, state):  # pragma: no cover
    raise NotImplementedError("env_observe is only callable from numba kernels")


def is_params_of(params_type, cls) -> bool:
    """Whether a numba type is the namedtuple type ``cls`` (used by the overloads to pick their implementation)."""
    from numba.core import types

    return isinstance(params_type, types.BaseNamedTuple) and params_type.instance_class is cls


# ---------------------------------------------------------------------------------------------------------------
# Where an environment's uniforms come from
# ---------------------------------------------------------------------------------------------------------------

UniformSource = namedtuple("UniformSource", ["u", "start", "cursor", "fallback"])
"""Uniforms handed out in order from given vectors, then from a generator. The environment's sources of randomness
(streams: Blackjack draws its cards from stream 0 and the dealer's hand from stream 1) each have their own slice of
``u`` (float64 ``[d]``, in ``[0, 1)``): stream ``j`` reads ``u[start[j]:start[j + 1]]`` (``start``: int64), and once
its slice is used up, draws of ``fallback`` (a ``numpy.random.Generator``). ``cursor`` (int64 ``[n_streams]``) counts
each stream's draws: set it to 0 at the start of an episode. Driving an episode by a given vector ``u`` is what
antithetic variates, quasi-Monte Carlo and common random numbers need (see :mod:`mcrl.variance`); one slice per source
of randomness keeps the draws of two policies in step for common random numbers."""


def draw_uniform(source):
    """The next uniform in ``[0, 1)`` of stream 0 of ``source``: see :func:`draw_uniform_from`."""
    return draw_uniform_from(source, 0)


def draw_uniform_from(source, stream):
    """The next uniform in ``[0, 1)`` of ``source``'s ``stream``: for a ``numpy.random.Generator``,
    ``source.random()`` whatever the stream (so an env driven by a Generator draws exactly what it drew before
    these functions existed); for a :class:`UniformSource`, the stream's next given uniform, then its fallback.

    In Python (the twins of the kernels) any object with ``random()`` (and optionally ``random_from(stream)``) works.
    """
    pick = getattr(source, "random_from", None)
    return source.random() if pick is None else pick(stream)


@overload(draw_uniform, inline="always")
def _draw_uniform(source):
    def impl(source):
        return draw_uniform_from(source, 0)
    return impl


@overload(draw_uniform_from, inline="always")
def _draw_uniform_from(source, stream):
    from numba.core import types

    if isinstance(source, types.NumPyRandomGeneratorType):
        def from_generator(source, stream):
            return source.random()
        return from_generator
    if is_params_of(source, UniformSource):
        def from_vector(source, stream):
            return next_given_uniform(source, stream)
        return from_vector


@nb.njit(cache=True)
def next_given_uniform(source, stream):
    """The next uniform of ``stream`` of a :class:`UniformSource` (its slice of ``u``, then its fallback).

    A function of its own, not inlined: numba 0.68 drops the cursor update when this body is inlined into a caller
    (``inline="always"``).
    """
    k = source.cursor[stream]
    source.cursor[stream] = k + 1
    i = source.start[stream] + k
    if i < source.start[stream + 1]:
        return source.u[i]
    return source.fallback.random()
