"""What mcrl knows about an environment: its spaces, how to simulate it, and its exact model if it has one."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.policies._tabular import TabularPolicy

DEFAULT_MAX_STEPS = 100_000
"""Episodes still running after this many steps are cut and flagged truncated (override with ``max_steps``)."""


class BuiltOnFirstUse:
    """A dataclass field given either its value or a zero-argument function, called once when the field is first
    read; the value then replaces it. Commands that never read the field never pay for it."""

    def __set_name__(self, owner, name: str) -> None:
        self.slot = f"_{name}"

    def __get__(self, obj, owner=None):
        if obj is None:
            return None  # the field's default
        value = obj.__dict__[self.slot]
        if callable(value):
            value = value()
            obj.__dict__[self.slot] = value
        return value

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.slot] = value


@dataclass(frozen=True, eq=False)
class Environment:
    """A finite episodic environment.

    Attributes:
        id: the Gymnasium id (``"Blackjack-v1"``, ``"FrozenLake-v1"``) or mcrl's id for a built-in
            (``"RandomWalk5-v0"``).
        options: the keyword options it was made with (Gymnasium's ``make`` kwargs).
        state_space: how observations map to flat state indices.
        n_actions: the size of the Discrete action space.
        max_steps: the step limit: the Gymnasium TimeLimit if the env has one, else ``DEFAULT_MAX_STEPS``.
        kernel_params: the parameter namedtuple of the compiled simulator, or None (generic Gymnasium path only).
        model: the exact tabular model (:class:`~mcrl.envs.TabularMDP`) if one is known, else None. A constructor
            may give a function that builds it instead, called when ``model`` is first read (Blackjack's takes
            50-100 ms, which an evaluation that needs only the spaces does not pay).
        gymnasium_factory: makes the real Gymnasium env (for ``backend="gymnasium"``), or None.
        action_names: a label per action, for tables and plots.
        stationary: False when the dynamics change with the episode number (``mcrl/DriftingBandit-v0``); only
            the adaptive control learner, which counts episodes, plays such an environment.
    """

    id: str
    options: dict[str, Any]
    state_space: StateSpace
    n_actions: int
    max_steps: int = DEFAULT_MAX_STEPS
    kernel_params: Any = None
    model: Any = BuiltOnFirstUse()
    gymnasium_factory: Any = None
    action_names: tuple[str, ...] = field(default=())
    stationary: bool = True

    @property
    def has_compiled(self) -> bool:
        return self.kernel_params is not None

    def require_stationary(self, what: str) -> None:
        """McrlInputError unless the env's dynamics are the same in every episode (``what`` names the caller)."""
        if not self.stationary:
            from mcrl._core.errors import McrlInputError

            raise McrlInputError(f"{self.id} changes with the episode number, so {what} cannot play it (it would "
                                 "only ever see the first phase); use adaptive control: docs/nonstationary.md")

    def exploring_start_states(self) -> np.ndarray:
        """Observation indices exploring starts draw from (the model's, if any)."""
        if self.model is not None:
            return np.unique(self.model.observation_index[self.model.es_states])
        return np.arange(self.state_space.n, dtype=np.int64)


def check_max_steps(max_steps: int | None, env: Environment) -> int:
    """The step limit to use: ``max_steps`` if given, else the env's.

    A Gymnasium environment's own TimeLimit still cuts its episodes when ``max_steps`` is larger, so the limit is
    capped at it on every backend and the compiled and Gymnasium backends give the same episodes.
    """
    if max_steps is None:
        return env.max_steps
    max_steps = check_positive_int(max_steps, "max_steps")
    return min(max_steps, env.max_steps) if env.gymnasium_factory is not None else max_steps


def check_policy_fits(policy: TabularPolicy, env: Environment) -> None:
    """McrlInputError unless ``env`` is an Environment (``mcrl.make``) and ``policy`` a TabularPolicy of its spaces."""
    if not isinstance(env, Environment):
        raise McrlInputError(f"env must be an mcrl Environment (mcrl.make(env_id)), got {type(env).__name__}")
    if not isinstance(policy, TabularPolicy):
        raise McrlInputError(f"policy must be a TabularPolicy (mcrl.uniform_policy, mcrl.load_policy, ...), got "
                             f"{type(policy).__name__}")
    if policy.state_space != env.state_space or policy.n_actions != env.n_actions:
        raise McrlInputError(
            f"policy {policy.name} is over {policy.state_space.n} states x {policy.n_actions} actions, "
            f"but {env.id} has {env.state_space.n} x {env.n_actions}"
        )


def resolve_backend(env: Environment, backend: str) -> str:
    """``"compiled"`` or ``"gymnasium"`` for the requested backend, or McrlInputError if the env lacks it."""
    if backend not in ("auto", "compiled", "gymnasium"):
        raise McrlInputError(f"backend must be auto, compiled or gymnasium, got {backend!r}")
    if backend == "compiled" and not env.has_compiled:
        raise McrlInputError(f"{env.id} has no compiled simulator; use --backend gymnasium")
    if backend == "gymnasium" and env.gymnasium_factory is None:
        raise McrlInputError(f"{env.id} is built into mcrl and has no Gymnasium version; use --backend compiled")
    if backend == "auto":
        return "compiled" if env.has_compiled else "gymnasium"
    return backend
