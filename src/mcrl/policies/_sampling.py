"""A tabular policy as the compiled kernels read it, and the inverse-CDF draw of an action from it."""

from __future__ import annotations

import numba as nb
import numpy as np

from mcrl.policies._tabular import TabularPolicy


@nb.njit(cache=True, inline="always")
def inverse_cdf_action(cum_policy, obs, u):
    """The first action whose cumulative probability in row ``obs`` exceeds the uniform ``u``."""
    n_actions = cum_policy.shape[1]
    a = 0
    while a < n_actions - 1 and u >= cum_policy[obs, a]:
        a += 1
    return a


def policy_tables(policy: TabularPolicy) -> tuple[np.ndarray, np.ndarray]:
    """The policy as the kernels read it: cumulative probabilities and the one-hot action (-1 if stochastic)."""
    one_hot = policy.probs.max(axis=1) == 1.0
    deterministic_action = np.where(one_hot, policy.greedy_actions(), -1).astype(np.int64)
    return policy.cumulative(), deterministic_action
