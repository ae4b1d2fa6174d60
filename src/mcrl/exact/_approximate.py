"""Exact answers for linear function approximation (Sutton & Barto chapter 9) on a tabular model.

Given the features of every observation as a matrix ``X`` (float64 ``[O, n_features]``, e.g.
:func:`mcrl.features.dense_feature_table`), model state ``s`` has features ``x(s) = X[observation_index[s]]``, and
with ``eta`` the expected visits per episode (:func:`~mcrl.exact.expected_visits`, undiscounted: the on-policy
distribution ``mu = eta / sum eta`` of eq. 9.3 up to its normalisation):

* :func:`value_projection` gives the weights every-visit Monte Carlo converges to, the ``mu``-weighted
  least-squares projection of ``v_pi`` onto the features, ``argmin_w sum_s mu(s) [v_pi(s) - x(s) . w]^2``
  (the minimiser of ``VE``, eq. 9.1): ``w = (X' D X)^+ X' D v`` with ``D = diag(eta)``;
* :func:`td_fixed_point` gives the TD fixed point ``w_TD = A^+ b`` (eq. 9.12) with
  ``A = sum_s eta(s) x(s) [x(s) - gamma sum_s' P_pi(s, s') x(s')]'`` and ``b = sum_s eta(s) r_pi(s) x(s)``
  (the expectations of eq. 9.11 under ``mu``; terminal states have features 0), where semi-gradient TD(0)
  settles.

Both use undiscounted visits (the steps every-visit methods update on), so the policy must end every episode
from the start distribution (McrlInputError otherwise). ``^+`` is the pseudo-inverse (the minimum-norm weights
when features never visited or collinear leave them undetermined).
"""

from __future__ import annotations

import numpy as np

from mcrl._core.checks import check_gamma
from mcrl._core.errors import McrlInputError
from mcrl.envs._tabular import TabularMDP
from mcrl.exact._solvers import checked_policy, evaluate_policy, expected_visits, pair_dynamics, policy_chain


def model_features(model: TabularMDP, features: np.ndarray) -> np.ndarray:
    """float64 ``[S, n_features]``: the features of every model state; McrlInputError unless ``features`` has one
    finite row per observation."""
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] != model.n_observations or not np.isfinite(x).all():
        raise McrlInputError(f"features must be a finite matrix [{model.n_observations}, n_features] (one row per "
                             f"observation), got shape {x.shape}")
    return x[model.observation_index]


def value_projection(model: TabularMDP, probs, features: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """float64 ``[n_features]``: the weights of the ``mu``-weighted projection of ``v_pi`` onto the features
    (module docstring), where every-visit gradient and least-squares Monte Carlo converge."""
    gamma = check_gamma(gamma)
    x = model_features(model, features)
    eta = expected_visits(model, probs, 1.0)
    v = evaluate_policy(model, probs, gamma).v_model
    live = eta > 0
    weighted = x[live] * eta[live, None]
    return np.linalg.pinv(weighted.T @ x[live], hermitian=True) @ (weighted.T @ v[live])


def td_fixed_point(model: TabularMDP, probs, features: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """float64 ``[n_features]``: the TD fixed point ``w_TD`` of eq. 9.12 (module docstring), where semi-gradient
    TD(0) with a small constant step size settles."""
    gamma = check_gamma(gamma)
    x = model_features(model, features)
    eta = expected_visits(model, probs, 1.0)
    pi_obs, _ = checked_policy(model, probs)
    chain = policy_chain(pair_dynamics(model), pi_obs[model.observation_index])
    weighted = x * eta[:, None]
    a = weighted.T @ (x - gamma * (chain.transition @ x))
    b = weighted.T @ chain.reward
    return np.linalg.pinv(a) @ b
