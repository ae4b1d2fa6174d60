"""The ids mcrl builds itself, and where their factories are (imported only when an env is made)."""

from __future__ import annotations

from typing import Any, NamedTuple

MCRL_PREFIX = "mcrl/"

COMPILED_ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
"""The Gymnasium ids with a compiled twin in :mod:`mcrl.envs._classic_control`."""


class BuiltinEnv(NamedTuple):
    """A built-in id: the factory (``"module:function"``, imported on first use), options the id fixes, a summary."""

    factory: str
    fixed: dict[str, Any]
    summary: str


BUILTINS: dict[str, BuiltinEnv] = {
    "Blackjack-v1": BuiltinEnv(
        "mcrl.envs._blackjack:make_blackjack", {},
        "Blackjack as in Sutton & Barto Example 5.1 (compiled; Gymnasium's rules with backend gymnasium)",
    ),
    "mcrl/RandomWalk-v0": BuiltinEnv(
        "mcrl.envs._random_walk:make_random_walk", {},
        "random walk of Examples 6.2/7.1 (n_states odd >= 3, default 5)",
    ),
    "mcrl/RandomWalk5-v0": BuiltinEnv(
        "mcrl.envs._random_walk:make_random_walk", {"n_states": 5},
        "5-state random walk, Example 6.2 (exits 0 / +1, values 1/6..5/6)",
    ),
    "mcrl/RandomWalk19-v0": BuiltinEnv(
        "mcrl.envs._random_walk:make_random_walk", {"n_states": 19},
        "19-state random walk, Example 7.1 (exits -1 / +1, values -0.9..0.9)",
    ),
    "mcrl/RandomWalk1000-v0": BuiltinEnv(
        "mcrl.envs._random_walk_1000:make_random_walk_1000", {"n_states": 1000, "jump": 100},
        "1000-state random walk, Example 9.1 (jumps of 1..100 either way, exits -1 / +1; chapter 9)",
    ),
    "mcrl/InfiniteVariance-v0": BuiltinEnv(
        "mcrl.envs._infinite_variance:make_infinite_variance", {},
        "one-state MDP of Example 5.5 (ordinary importance sampling has infinite variance)",
    ),
    "mcrl/Racetrack-v0": BuiltinEnv(
        "mcrl.envs._racetrack:make_racetrack", {},
        "racetrack of Exercise 5.12",
    ),
    "mcrl/DriftingBandit-v0": BuiltinEnv(
        "mcrl.envs._drifting:make_drifting_bandit", {},
        "Bernoulli bandit whose best arm changes at episode switch_at (default 1000); non-stationary",
    ),
}


def builtin_ids() -> list[str]:
    """Every id mcrl builds itself (Gymnasium ids are found by Gymnasium)."""
    return list(BUILTINS)


def is_builtin(env_id: str) -> bool:
    """Whether ``env_id`` (with or without its ``mcrl/`` prefix) names one of mcrl's own (table) environments."""
    return canonical_id(env_id) in BUILTINS


def canonical_id(env_id: str) -> str:
    """``env_id`` with the ``mcrl/`` prefix added when it names a built-in without it."""
    if env_id not in BUILTINS and MCRL_PREFIX + env_id in BUILTINS:
        return MCRL_PREFIX + env_id
    return env_id
