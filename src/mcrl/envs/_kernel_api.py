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
"""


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
