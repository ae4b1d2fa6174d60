"""The one-state MDP of Sutton & Barto, Example 5.5, where ordinary importance sampling has infinite variance."""

from __future__ import annotations

import numpy as np

from mcrl._core.spaces import StateSpace
from mcrl.envs._base import DEFAULT_MAX_STEPS, Environment
from mcrl.envs._tabular import TabularMDP

INFINITE_VARIANCE_ID = "mcrl/InfiniteVariance-v0"
LEFT, RIGHT = 0, 1
P_LEFT_ENDS = 0.1
"""Probability that action left ends the episode (with reward +1) rather than returning to the state."""


def make_infinite_variance() -> Environment:
    """One non-terminal state ``s`` and two actions.

    Under the target policy "always left" every episode ends with return +1, so ``v_pi(s) = 1``; under the
    textbook's uniform behaviour policy an episode ends with +1 with probability ``0.05 / 0.55 = 1/11``. The
    ordinary importance-sampling estimate of ``v_pi(s)`` from behaviour episodes is unbiased but has infinite
    variance (Figure 5.4).

    ## Action Space
    ``Discrete(2)``: ``0`` left, ``1`` right.

    ## Observation Space
    ``Discrete(1)``: the single non-terminal state ``0``.

    ## Starting State
    State ``0``.

    ## Rewards
    +1 when left ends the episode, 0 otherwise.

    ## Episode End
    Right terminates at once (reward 0). Left terminates with probability 0.1 (reward +1) and otherwise returns to
    the state (reward 0). No time limit beyond mcrl's ``DEFAULT_MAX_STEPS``.

    ## Arguments
    None.
    """
    model = infinite_variance_model()
    return Environment(
        id=INFINITE_VARIANCE_ID,
        options={},
        state_space=StateSpace.discrete(1),
        n_actions=2,
        max_steps=DEFAULT_MAX_STEPS,
        kernel_params=model.kernel_params(),
        model=model,
        gymnasium_factory=None,
        action_names=("left", "right"),
    )


def infinite_variance_model() -> TabularMDP:
    """``left: (0.9, s, 0, continue), (0.1, s, +1, end)``; ``right: (1, s, 0, end)``."""
    left = [(1.0 - P_LEFT_ENDS, 0, 0.0, False), (P_LEFT_ENDS, 0, 1.0, True)]
    right = [(1.0, 0, 0.0, True)]
    return TabularMDP.from_outcomes([[left, right]], np.array([1.0]))
