"""Exact answers for linear function approximation (Sutton & Barto chapter 9) on a tabular model.

Given the features of every observation as a matrix ``X`` (float64 ``[O, n_features]``, e.g.
:func:`mcrl.features.dense_feature_table`), model state ``s`` has features ``x(s) = X[observation_index[s]]``, and
with ``eta`` the expected visits per episode (:func:`~mcrl.exact.expected_visits`, undiscounted: the on-policy
distribution ``mu = eta / sum eta`` of eq. 9.3 up to its normalisation):

* :func:`value_projection` gives the weights every-visit Monte Carlo converges to, the ``mu``-weighted
  least-squares projection of ``v_pi`` onto the features, ``argmin_w sum_s mu(s) [v_pi(s) - x(s) . w]^2``
  (the minimiser of ``VE``, eq. 9.1): ``w = (X' D X)^+ X' D v`` with ``D = diag(eta)``, solved as the least
  squares of ``D^(1/2) X w = D^(1/2) v`` (:func:`weighted_least_squares`: the polynomials of order 20 on [0, 1] have
  ``cond(D^(1/2) X)`` about 1e15, so ``X' D X`` is past float64 and its pseudo-inverse drops directions);
* :func:`td_fixed_point` gives the TD fixed point ``w_TD = A^+ b`` (eq. 9.12) with
  ``A = sum_s eta(s) x(s) [x(s) - gamma sum_s' P_pi(s, s') x(s')]'`` and ``b = sum_s eta(s) r_pi(s) x(s)``
  (the expectations of eq. 9.11 under ``mu``; terminal states have features 0), where semi-gradient TD(0)
  settles;
* :func:`n_step_td_fixed_point` gives the fixed point of n-step semi-gradient TD (eq. 7.1's target in eq. 9.15),
  where the expected update ``sum_s eta(s) x(s) [E G_{t:t+n} - x(s) . w]`` is 0: ``A w = b`` with
  ``A = X' D (X - gamma^n P_pi^n X)`` and ``b = X' D sum_{k<n} gamma^k P_pi^k r_pi``, ``P_pi`` the transitions
  between non-terminal states (an episode that ends loses its mass, so bootstrapping past the end counts 0 and its
  rewards stop there); ``n = 1`` is :func:`td_fixed_point`, and as ``n`` grows it tends to :func:`value_projection`
  (the n-step return becomes the Monte Carlo return).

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
    (module docstring), where every-visit gradient and least-squares Monte Carlo converge.

    Args:
        model: the MDP.
        probs: float ``[O, A]`` action probabilities per observation, or a :class:`~mcrl.TabularPolicy`, as for
            :func:`~mcrl.exact.evaluate_policy`.
        features: float ``[O, n_features]``, one finite row per observation; McrlInputError otherwise.
        gamma: discount in ``[0, 1]`` of ``v_pi``. The visit weights are undiscounted whatever it is, so the policy
            must end every episode from the start distribution even with ``gamma < 1`` (McrlInputError).
    """
    gamma = check_gamma(gamma)
    x = model_features(model, features)
    eta = expected_visits(model, probs, 1.0)
    v = evaluate_policy(model, probs, gamma).v_model
    live = eta > 0
    return weighted_least_squares(x[live], v[live], eta[live])


def weighted_least_squares(x: np.ndarray, y: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """float64 ``[n_features]``: the minimum-norm ``argmin_w sum_s weights(s) (y(s) - x(s) . w)^2`` (``x`` ``[S,
    n_features]``, ``y`` and ``weights >= 0`` ``[S]``), by an SVD of ``diag(weights)^(1/2) x``, which keeps the
    condition number that the normal equations square. Singular values under float64's epsilon relative to the
    largest count as 0 (exactly collinear features); NumPy's default cut, ``S`` times higher, dropped a direction
    of the order-20 polynomials on the 1000-state walk (smallest relative singular value 9e-16: sqrt(VE) 0.000241
    against the 0.000230 of the shifted Chebyshev basis of the same span)."""
    root = np.sqrt(weights)
    return np.linalg.lstsq(x * root[:, None], y * root, rcond=np.finfo(np.float64).eps)[0]


def td_fixed_point(model: TabularMDP, probs, features: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """float64 ``[n_features]``: the TD fixed point ``w_TD`` of eq. 9.12 (module docstring), where semi-gradient
    TD(0) with a small constant step size settles.

    Args:
        model: the MDP.
        probs: float ``[O, A]`` action probabilities per observation, or a :class:`~mcrl.TabularPolicy`, as for
            :func:`~mcrl.exact.evaluate_policy`.
        features: float ``[O, n_features]``, one finite row per observation; McrlInputError otherwise.
        gamma: discount in ``[0, 1]`` of the TD target. The visit weights are undiscounted whatever it is, so the
            policy must end every episode from the start distribution even with ``gamma < 1`` (McrlInputError).
    """
    gamma = check_gamma(gamma)
    x = model_features(model, features)
    eta = expected_visits(model, probs, 1.0)
    pi_obs, _ = checked_policy(model, probs)
    chain = policy_chain(pair_dynamics(model), pi_obs[model.observation_index])
    weighted = x * eta[:, None]
    a = weighted.T @ (x - gamma * (chain.transition @ x))
    b = weighted.T @ chain.reward
    return np.linalg.pinv(a) @ b


def n_step_td_fixed_point(model: TabularMDP, probs, features: np.ndarray, gamma: float = 1.0, n: int = 1
                          ) -> np.ndarray:
    """float64 ``[n_features]``: the n-step TD fixed point ``A^+ b`` (module docstring), where n-step semi-gradient
    TD with a small constant step size settles; ``n = 1`` gives :func:`td_fixed_point`'s weights.

    ``P_pi^k [X, r_pi]`` is applied one sparse step at a time, and the sums stop early once the terms left are
    below rounding (the chain has ended from every state by then, to float64's precision)."""
    from mcrl._core.checks import check_positive_int

    gamma = check_gamma(gamma)
    n = check_positive_int(n, "n (TD steps)")
    x = model_features(model, features)
    eta = expected_visits(model, probs, 1.0)
    pi_obs, _ = checked_policy(model, probs)
    chain = policy_chain(pair_dynamics(model), pi_obs[model.observation_index])
    reward_sum, ahead = n_step_sums(chain.transition, chain.reward, x, gamma, n)
    weighted = x * eta[:, None]
    return np.linalg.pinv(weighted.T @ (x - ahead)) @ (weighted.T @ reward_sum)


def n_step_sums(transition, reward: np.ndarray, x: np.ndarray, gamma: float, n: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(sum_{k<n} gamma^k P^k r, gamma^n P^n X)`` for the (sub-stochastic) transitions ``P`` between model
    states: the expected discounted rewards of the next ``n`` steps and the discounted features ``n`` steps ahead
    (0 once the episode has ended). Stops early when ``gamma^k P^k [X, r]`` falls below ``1e-17`` of its start
    (the remaining terms do not change a float64 sum)."""
    scale = max(float(np.abs(x).max(initial=0.0)), float(np.abs(reward).max(initial=0.0)), 1e-300)
    reward_sum = np.zeros_like(reward)
    ahead_r, ahead_x = reward.copy(), x.copy()
    for _ in range(n):
        reward_sum += ahead_r
        ahead_r = gamma * (transition @ ahead_r)
        ahead_x = gamma * (transition @ ahead_x)
        if max(float(np.abs(ahead_x).max(initial=0.0)), float(np.abs(ahead_r).max(initial=0.0))) < 1e-17 * scale:
            return reward_sum, np.zeros_like(x)
    return reward_sum, ahead_x
