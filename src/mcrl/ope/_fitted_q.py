"""A Q model fitted on the logs themselves, for the doubly robust estimators of logs with vector observations.

Teams without a critic of their own still want dr / wdr. With linear features ``x(s)`` of the observation
(``[1, s]`` for ``"linear"``, or any :mod:`mcrl.features` spec over the observations' range), the action values
are ``Q(s, a) = theta_a . x(s)`` and fitted-Q evaluation (Le, Voloshin & Yue 2019) iterates
``theta <- argmin sum_t [R_{t+1} + gamma V(S_{t+1}) - Q(S_t, A_t)]^2`` with ``V(s) = sum_a pi(a | s) Q(s, a)``. With
a linear class its fixed point is the LSTD-Q solution (Lagoudakis & Parr 2003; Duan, Jia & Wang 2020), solved
directly here::

    A theta = b,   A = sum_t c_t phi_t (phi_t - gamma psi_{t+1})' + ridge I,   b = sum_t c_t phi_t R_{t+1}

with ``phi_t = e_{A_t} (x) x(S_t)`` (the features in the block of the logged action) and ``psi_{t+1} = sum_a
pi(a | S_{t+1}) e_a (x) x(S_{t+1})`` (0 after an episode's last logged step, where ``V = 0`` as in
:func:`mcrl.ope._estimators.dr_corrections`); ``c_t`` is the episode's weight in the fit. ``A`` may be singular
(an action never logged, collinear features): the least-squares (minimum-norm) solution is taken.

The estimate stays unbiased whatever Q is, as long as Q does not depend on the episodes it corrects: Q is
**cross-fitted** (Chernozhukov et al. 2018), fitted on each of two random folds of the episodes and used on the
other, so every episode is evaluated (:func:`fitted_step_values`).
"""

from __future__ import annotations

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.ope._data import StepObservations, StepValues

__all__ = ["DEFAULT_FEATURES", "FITTED_PREFIX", "fitted_q_spec", "fitted_step_values", "lstdq_influence",
           "lstdq_solution", "lstdq_system", "lstdq_weights", "q_features"]

FITTED_PREFIX = "fitted"
"""``--q-model fitted`` or ``fitted:FEATURES``: fit Q on the logs instead of loading a model."""
MAX_WEIGHTS = 4096
"""The most weights (features x actions) a fit solves for: its ``A`` is dense, ``MAX_WEIGHTS^2`` floats (128 MB)."""
DEFAULT_FEATURES = "linear"
"""``[1, s]``: the observation and a constant (also :class:`~mcrl.ope._data.StepObservations`' default)."""


def fitted_q_spec(q_model) -> str | None:
    """The feature spec of ``q_model = "fitted"`` / ``"fitted:FEATURES"``, else None (a model to load or call)."""
    if not isinstance(q_model, str) or q_model.split(":", 1)[0] != FITTED_PREFIX:
        return None
    spec = q_model.partition(":")[2] or DEFAULT_FEATURES
    if spec != DEFAULT_FEATURES:
        from mcrl.features._parse import parse_features

        parse_features(spec, low=np.zeros(1), high=np.ones(1))  # the form's own errors, before the logs are read
    return spec


def q_features(spec: str, observation: np.ndarray, n_actions: int = 1) -> np.ndarray:
    """float64 ``[n, n_features]``: ``x(S_t)`` of every step; feature specs other than ``"linear"`` are taken over
    the observations' range (their minimum and maximum in the logs, per dimension; a constant dimension spans 1).
    McrlInputError when the fit would have more than ``MAX_WEIGHTS`` weights (``n_features`` per action)."""
    if spec == DEFAULT_FEATURES:
        check_weights(spec, observation.shape[1] + 1, n_actions)
        return np.column_stack([np.ones(len(observation)), observation])
    from mcrl.features._parse import parse_features

    low, high = observation.min(axis=0), observation.max(axis=0)
    high = np.where(high > low, high, low + 1.0)
    features = parse_features(spec, low=low, high=high)
    check_weights(spec, features.n_features, n_actions)
    return features.transform(np.clip(observation, low, np.nextafter(high, low)))


def check_weights(spec: str, n_features: int, n_actions: int) -> None:
    if n_features * n_actions > MAX_WEIGHTS:
        raise McrlInputError(f"--q-model fitted:{spec} has {n_features:,} features per action x {n_actions} actions = "
                             f"{n_features * n_actions:,} weights; the fit solves a dense system of at most "
                             f"{MAX_WEIGHTS:,}: choose fewer features (a lower order, fewer tiles)")


def next_step_rows(offsets: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(next_row [n_steps], has_next [n_steps])``: the row of ``S_{t+1}`` in the same episode, and whether there
    is one (False at each episode's last logged step)."""
    has_next = np.ones(n_steps, bool)
    has_next[offsets[1:] - 1] = False
    return np.minimum(np.arange(1, n_steps + 1), n_steps - 1), has_next


def lstdq_system(x: np.ndarray, action: np.ndarray, reward: np.ndarray, probs: np.ndarray, offsets: np.ndarray,
                 weight: np.ndarray, gamma: float, ridge: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(A [k d, k d], b [k d])`` of the linear fitted-Q fixed point ``A theta = b`` (module docstring).

    Args:
        x: ``[n_steps, n_features]`` features of ``S_t``; action, reward: ``[n_steps]``; probs: ``[n_steps, k]``
            target probabilities at ``S_t``; offsets: ``[n_episodes + 1]``.
        weight: ``[n_steps]``, ``c_t`` (0 leaves a step out of the fit).
        gamma: the discount; ridge: the penalty on ``|theta|^2`` (>= 0).
    """
    n_steps, d = x.shape
    k = probs.shape[1]
    next_row, has_next = next_step_rows(offsets, n_steps)
    x_next = x[next_row] * has_next[:, None]
    p_next = probs[next_row]
    a_matrix = ridge * np.eye(k * d)
    b = np.zeros(k * d)
    for a in range(k):
        rows = (action == a) & (weight > 0)
        xa, wa = x[rows], weight[rows]
        block = slice(a * d, (a + 1) * d)
        a_matrix[block, block] += (xa * wa[:, None]).T @ xa
        b[block] = (xa * wa[:, None]).T @ reward[rows]
        for a_next in range(k):
            weighted_next = x_next[rows] * (gamma * wa * p_next[rows, a_next])[:, None]
            a_matrix[block, a_next * d:(a_next + 1) * d] -= xa.T @ weighted_next
    return a_matrix, b


def lstdq_weights(x: np.ndarray, action: np.ndarray, reward: np.ndarray, probs: np.ndarray, offsets: np.ndarray,
                  weight: np.ndarray, gamma: float, ridge: float = 0.0) -> np.ndarray:
    """float64 ``theta [k, n_features]``: the least-squares (minimum-norm) solution of :func:`lstdq_system`."""
    return lstdq_solution(*lstdq_system(x, action, reward, probs, offsets, weight, gamma, ridge), probs.shape[1])


def lstdq_solution(a_matrix: np.ndarray, b: np.ndarray, n_actions: int) -> np.ndarray:
    """float64 ``theta [n_actions, n_features]`` solving ``A theta = b`` in least squares (minimum norm)."""
    theta, *_ = np.linalg.lstsq(a_matrix, b, rcond=None)
    return theta.reshape(n_actions, -1)


def lstdq_influence(x: np.ndarray, action: np.ndarray, reward: np.ndarray, probs: np.ndarray, offsets: np.ndarray,
                    fitted: np.ndarray, theta: np.ndarray, gamma: float, w_t: np.ndarray, w_before: np.ndarray,
                    a_matrix: np.ndarray) -> np.ndarray:
    """float64 ``[n_episodes]``: each episode's influence on the doubly robust estimate through the LSTD-Q weights
    ``theta`` (``[k, d]``) it helped fit (:mod:`mcrl.ope._q_influence` for the tabular fit); 0 for the episodes
    outside the fit.

    ``fitted``: bool ``[n_steps]``, the steps of the fit (unit weights); the other steps are those ``theta``
    corrects, with their weights as the estimators use them, ``w_t`` and ``w_{t-1}`` (``w_before``; 1 at ``t = 0``).
    Their terms ``T_i = V(S_0) + sum_t gamma^t w_t (R_{t+1} - Q(S_t, A_t) + gamma V(S_{t+1}))`` have the gradient
    ``g = sum_t gamma^t (w_{t-1} psi_t - w_t phi_t)`` in ``theta``, and ``d theta / dc_j = A^{-1} sum_{t in j} phi_t
    delta_t`` with ``delta_t`` the fit's own residual ``R_{t+1} + gamma V(S_{t+1}) - Q(S_t, A_t)``, so
    ``IF_j = sum_{t in j} (u . phi_t) delta_t``, ``A' u = g`` (least squares when ``A`` is singular; ``a_matrix``
    the fit's :func:`lstdq_system`)."""
    n_steps, d = x.shape
    k = probs.shape[1]
    lengths = np.diff(offsets)
    t = np.arange(n_steps) - np.repeat(offsets[:-1], lengths)
    discount = np.asarray(gamma, dtype=np.float64) ** t
    corrected = ~fitted
    from_v = np.where(corrected, discount * w_before, 0.0)
    from_q = np.where(corrected, discount * w_t, 0.0)
    gradient = (probs * from_v[:, None]).T @ x  # [k, d]: + gamma^t w_{t-1} pi(a | S_t) x_t in every block a
    for a in range(k):
        rows = action == a
        gradient[a] -= from_q[rows] @ x[rows]
    u = np.linalg.lstsq(a_matrix.T, gradient.reshape(-1), rcond=None)[0].reshape(k, d)
    q_taken, v = step_values_of(theta, x, action, probs)
    next_row, has_next = next_step_rows(offsets, n_steps)
    residual = reward + gamma * np.where(has_next, v[next_row], 0.0) - q_taken
    per_step = np.where(fitted, np.einsum("nd,nd->n", u[action], x) * residual, 0.0)
    return np.add.reduceat(per_step, offsets[:-1]) if n_steps else np.zeros(len(lengths))


def step_values_of(theta: np.ndarray, x: np.ndarray, action: np.ndarray, probs: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(Q(S_t, A_t), V(S_t))`` float64 ``[n_steps]`` each, of the weights ``theta`` ``[k, n_features]``."""
    q = x @ theta.T
    return q[np.arange(len(action)), action], (probs * q).sum(axis=1)


def fitted_step_values(observations: StepObservations, action: np.ndarray, reward: np.ndarray,
                       offsets: np.ndarray, folds: tuple[np.ndarray, np.ndarray], gamma: float,
                       weights: np.ndarray, ridge: float = 0.0,
                       step_weights: tuple[np.ndarray, np.ndarray] | None = None, x: np.ndarray | None = None
                       ) -> tuple[StepValues, tuple[np.ndarray, ...], np.ndarray | None]:
    """``(step values, (theta_a, theta_b), influence)``: Q fitted by :func:`lstdq_weights` on each fold (episode
    positions ``folds[0]``, ``folds[1]``, weighted by ``weights [n_episodes]``), each episode's steps valued by the Q
    of the fold it is not in; with ``step_weights`` (the estimators' ``(w_t, w_{t-1})``, unit ``weights``) each
    episode's influence through the Q it fitted (:func:`lstdq_influence`), else None. ``x``: the observations'
    :func:`q_features`, when already computed."""
    probs = observations.probs
    if probs.shape[1] != 0 and action.size and action.max() >= probs.shape[1]:
        raise McrlInputError(f"a logged action ({int(action.max())}) is beyond the target's {probs.shape[1]} actions")
    if x is None:
        x = q_features(observations.features, observations.observation, probs.shape[1])
    lengths = np.diff(offsets)
    in_a = np.zeros(len(lengths), bool)
    in_a[folds[0]] = True
    step_in_a = np.repeat(in_a, lengths)
    step_weight = np.repeat(weights, lengths)
    fits = []
    for fitted in (step_in_a, ~step_in_a):
        a_matrix, b = lstdq_system(x, action, reward, probs, offsets, np.where(fitted, step_weight, 0.0), gamma,
                                   ridge)
        fits.append((fitted, lstdq_solution(a_matrix, b, probs.shape[1]), a_matrix))
    (_, theta_a, _), (_, theta_b, _) = fits
    q_a, v_a = step_values_of(theta_a, x, action, probs)
    q_b, v_b = step_values_of(theta_b, x, action, probs)
    values = StepValues(np.where(step_in_a, q_b, q_a), np.where(step_in_a, v_b, v_a),
                        f"fitted Q ({observations.features} features)")
    influence = None
    if step_weights is not None:
        influence = sum(lstdq_influence(x, action, reward, probs, offsets, fitted, theta, gamma, *step_weights,
                                        a_matrix) for fitted, theta, a_matrix in fits)
    return values, (theta_a, theta_b), influence
