"""mcrl's environments: the registry (:func:`make`), the built-ins and the generic Gymnasium path.

Blackjack and the racetrack are imported on first use (``mcrl.envs.make_blackjack``), as is Gymnasium itself.
"""

from __future__ import annotations

import importlib

from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._infinite_variance import make_infinite_variance
from mcrl.envs._random_walk import make_random_walk
from mcrl.envs._registry import list_environments, make, parse_env_options
from mcrl.envs._tabular import TabularMDP

_LAZY = {
    "make_blackjack": "mcrl.envs._blackjack",
    "blackjack_model": "mcrl.envs._blackjack",
    "blackjack_threshold_policy": "mcrl.envs._blackjack",
    "make_racetrack": "mcrl.envs._racetrack",
    "make_gymnasium_env": "mcrl.envs._gymnasium",
    "model_from_p_table": "mcrl.envs._gymnasium",
    "rollout_gymnasium": "mcrl.envs._gymnasium",
    "GymnasiumEpisodeSource": "mcrl.envs._gymnasium",
    "Episode": "mcrl.envs._gymnasium",
}

__all__ = [
    "DEFAULT_MAX_STEPS",
    "Environment",
    "TabularMDP",
    "list_environments",
    "make",
    "make_infinite_variance",
    "make_random_walk",
    "parse_env_options",
    *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mcrl.envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
