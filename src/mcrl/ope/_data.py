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
from mcrl.episodes._batch import EpisodeBatch
from mcrl.policies._tabular import TabularPolicy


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
    """

    episodes: EpisodeBatch
    target_logp: np.ndarray
    target_probs: np.ndarray | None = None
    target_name: str = "target"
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
        object.__setattr__(self, "target_logp", target_logp)
        object.__setattr__(self, "log_ratio", target_logp - behavior)

    @classmethod
    def trusted(cls, episodes: EpisodeBatch, target_logp: np.ndarray, target_probs: np.ndarray | None,
                target_name: str) -> OffPolicyBatch:
        """A batch of already checked arrays (contiguous float64 ``target_logp`` in ``[-inf, 0]``, finite
        ``behavior_logp``: the log reader's compiled scan checked them): only ``log_ratio`` is computed."""
        batch = object.__new__(cls)
        for name, value in (("episodes", episodes), ("target_logp", target_logp), ("target_probs", target_probs),
                            ("target_name", target_name), ("log_ratio", target_logp - episodes.behavior_logp)):
            object.__setattr__(batch, name, value)
        return batch

    @classmethod
    def from_policy(cls, episodes: EpisodeBatch, target: TabularPolicy) -> OffPolicyBatch:
        """Score the logs with a target policy table (refusing states the policy does not define)."""
        if target.state_space != episodes.state_space or target.n_actions != episodes.n_actions:
            raise McrlInputError(f"target policy {target.name} does not fit the logs' state and action spaces")
        target.require_defined(episodes.state, " (a state in the logs)")
        return cls(episodes, target.log_prob(episodes.state, episodes.action), target.probs, target.name)
