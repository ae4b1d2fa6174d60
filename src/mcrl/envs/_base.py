"""What mcrl knows about an environment: its spaces, how to simulate it, and its exact model if it has one."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._spaces import StateSpace

DEFAULT_MAX_STEPS = 100_000
"""Episodes still running after this many steps are cut and flagged truncated (override with ``max_steps``)."""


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
        model: the exact tabular model (:class:`~mcrl.envs.TabularMDP`) if one is known, else None.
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
    model: Any = None
    gymnasium_factory: Any = None
    action_names: tuple[str, ...] = field(default=())
    stationary: bool = True

    @property
    def has_compiled(self) -> bool:
        return self.kernel_params is not None

    def require_stationary(self, what: str) -> None:
        """McrlInputError unless the env's dynamics are the same in every episode (``what`` names the caller)."""
        if not self.stationary:
            from mcrl._errors import McrlInputError

            raise McrlInputError(f"{self.id} changes with the episode number, so {what} cannot play it (it would "
                                 "only ever see the first phase); use adaptive control: docs/nonstationary.md")

    def exploring_start_states(self) -> np.ndarray:
        """Observation indices exploring starts draw from (the model's, if any)."""
        if self.model is not None:
            return np.unique(self.model.observation_index[self.model.es_states])
        return np.arange(self.state_space.n, dtype=np.int64)
