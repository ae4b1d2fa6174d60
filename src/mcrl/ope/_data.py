"""The input of every off-policy estimator: logged episodes plus the target policy's log-probabilities.

The behaviour policy's ``log b(A_t | S_t)`` comes with the logs (``EpisodeBatch.behavior_logp``); the target's
``log pi(A_t | S_t)`` is computed from a policy table or read from a column of the logs. Everything downstream
works with the per-step log ratio ``log rho_t = log pi(A_t | S_t) - log b(A_t | S_t)``, so weights of long
episodes never overflow or underflow: ``rho_{0:t} = exp(sum_{k <= t} log rho_k)`` is only formed after shifting by
a maximum (log-sum-exp).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.policies._tabular import TabularPolicy


@dataclass(frozen=True, eq=False)
class StepValues:
    """A Q model's values at the logged steps, for the doubly robust estimators when the model is a function of
    the observations rather than a table.

    Attributes:
        q_taken: float64 ``[n_steps]``, ``Q(S_t, A_t)``.
        v: float64 ``[n_steps]``, ``V(S_t) = sum_a pi(a | S_t) Q(S_t, a)`` under the target policy.
        name: the model's label.
    """

    q_taken: np.ndarray
    v: np.ndarray
    name: str = "q-model"

    def select(self, rows) -> StepValues:
        return StepValues(self.q_taken[rows], self.v[rows], self.name)


@dataclass(frozen=True, eq=False)
class StepObservations:
    """What a Q fitted on the logs needs at every logged step.

    Attributes:
        observation: float64 ``[n_steps, d]``, ``S_t``.
        probs: float64 ``[n_steps, k]``, the target's ``pi(. | S_t)``.
        features: the feature spec of the fit (``"linear"``, ``[1, s]``, or a :mod:`mcrl.features` spec; see
            :mod:`mcrl.ope._fitted_q`).
    """

    observation: np.ndarray
    probs: np.ndarray
    features: str = "linear"

    def select(self, rows) -> StepObservations:
        return StepObservations(self.observation[rows], self.probs[rows], self.features)


NO_STATE = StateSpace.discrete(1, name="observation")
"""The state space of logs whose observations are feature vectors, or absent: one state (its steps' ``state`` is
0; the estimators of the importance-sampling family never look at it, a Q model of the observations gives the
doubly robust ones, and the diagnostics check no per-state rule on it)."""

SUPPORT_STEP_MASS = 1e-3
"""A logged step counts in the support check's step shares when the target puts more than this on an action."""


def target_action_mass(probs: np.ndarray) -> np.ndarray:
    """float64 ``[2, n_actions]`` of a target's probabilities ``[n_steps, n_actions]`` at logged steps: row 0 the
    sum over the steps of ``pi(a | S_t)``, row 1 the steps where ``pi(a | S_t) > SUPPORT_STEP_MASS``. Blocks of a
    log add up (the diagnostics divide by the steps)."""
    probs = np.asarray(probs, dtype=np.float64)
    return np.stack([probs.sum(axis=0), (probs > SUPPORT_STEP_MASS).sum(axis=0).astype(np.float64)])


@dataclass(frozen=True, eq=False)
class OffPolicyBatch:
    """Logged episodes and the target policy's log-probability of each logged action.

    Attributes:
        episodes: the logs; ``behavior_logp`` must be finite (a logged action had positive probability).
        target_logp: float64 ``[n_steps]``, ``log pi(A_t | S_t)``; ``-inf`` where the target never takes the
            logged action.
        target_probs: float64 ``[n_states, n_actions]`` if the target is a policy table (needed by doubly robust
            estimators for ``V(s) = sum_a pi(a | s) Q(s, a)``), else None (target given as a column).
        target_name: a label for output.
        step_values: the Q model's values at every step (:class:`StepValues`) when the logs were scored by a model
            of the observations, else None.
        step_observations: the observations and the target's probabilities at every step
            (:class:`StepObservations`) when the doubly robust estimators fit their Q on the
            logs, else None.
        target_action_mass: float64 ``[2, n_actions]`` when the target is a function of the observations (the
            diagnostics' support check without states, :func:`target_action_mass`), else None.
    """

    episodes: EpisodeBatch
    target_logp: np.ndarray
    target_probs: np.ndarray | None = None
    target_name: str = "target"
    step_values: StepValues | None = None
    step_observations: StepObservations | None = None
    target_action_mass: np.ndarray | None = None
    log_ratio: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        target_logp = np.ascontiguousarray(self.target_logp, dtype=np.float64)
        if target_logp.shape != (self.episodes.n_steps,):
            raise McrlInputError(f"target log-probabilities need one value per step ({self.episodes.n_steps})")
        if np.isnan(target_logp).any() or (target_logp > 1e-12).any():
            row = int(np.flatnonzero(np.isnan(target_logp) | (target_logp > 1e-12))[0])
            raise McrlInputError(f"target log-probability at row {row} is {target_logp[row]}, not in [-inf, 0]")
        behavior = self.episodes.behavior_logp
        if not np.isfinite(behavior).all():
            row = int(np.flatnonzero(~np.isfinite(behavior))[0])
            raise McrlInputError(
                f"behaviour log-probability at row {row} is {behavior[row]}: it must be known and > -inf")
        if self.step_values is not None and any(
                values.shape != (self.episodes.n_steps,) for values in (self.step_values.q_taken, self.step_values.v)):
            raise McrlInputError(f"the Q model's step values need one value per step ({self.episodes.n_steps})")
        if self.step_observations is not None and len(self.step_observations.observation) != self.episodes.n_steps:
            raise McrlInputError(f"the step observations need one row per step ({self.episodes.n_steps})")
        if self.target_action_mass is not None and np.shape(self.target_action_mass) != (2, self.episodes.n_actions):
            raise McrlInputError(f"the target's action mass needs shape [2, {self.episodes.n_actions}], got "
                                 f"{np.shape(self.target_action_mass)}")
        object.__setattr__(self, "target_logp", target_logp)
        object.__setattr__(self, "log_ratio", target_logp - behavior)

    @classmethod
    def trusted(cls, episodes: EpisodeBatch, target_logp: np.ndarray, target_probs: np.ndarray | None,
                target_name: str, step_values: StepValues | None = None,
                step_observations: StepObservations | None = None,
                target_action_mass: np.ndarray | None = None) -> OffPolicyBatch:
        """A batch of already checked arrays (contiguous float64 ``target_logp`` in ``[-inf, 0]``, finite
        ``behavior_logp``: the log reader's compiled scan checked them): only ``log_ratio`` is computed."""
        batch = object.__new__(cls)
        for name, value in (("episodes", episodes), ("target_logp", target_logp), ("target_probs", target_probs),
                            ("target_name", target_name), ("step_values", step_values),
                            ("step_observations", step_observations), ("target_action_mass", target_action_mass),
                            ("log_ratio", target_logp - episodes.behavior_logp)):
            object.__setattr__(batch, name, value)
        return batch

    @property
    def has_q_model(self) -> bool:
        """Whether the doubly robust estimators can run: a target table, the Q model's step values, or what a Q
        fitted on the logs needs."""
        return self.target_probs is not None or self.step_values is not None or self.step_observations is not None

    @classmethod
    def from_policy(cls, episodes: EpisodeBatch, target: TabularPolicy) -> OffPolicyBatch:
        """Score the logs with a target policy table (refusing states the policy does not define)."""
        if target.state_space != episodes.state_space or target.n_actions != episodes.n_actions:
            raise McrlInputError(f"target policy {target.name} does not fit the logs' state and action spaces")
        target.require_defined(episodes.state, " (a state in the logs)")
        return cls(episodes, target.log_prob(episodes.state, episodes.action), target.probs, target.name)
