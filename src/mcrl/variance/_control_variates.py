"""Control variates for on-policy prediction: a start-state baseline and the TD-error (martingale) control variate.

Both fit what they need (a value function ``V`` over model states, a coefficient) on one half of the episodes and
apply it to the other half, and the other way round (2-fold cross-fitting). Given the other half, the fitted ``V``
and coefficient are fixed, so each half's terms have exactly the mean of the plain return: the estimate is unbiased,
not only consistent.

**Baseline** (known-mean control variate, e.g. Glasserman 2004, section 4.1). The control is ``C = b(S_0)`` for a
baseline ``b`` over model states; its mean ``E[C] = sum_s mu(s) b(s)`` is known exactly from the start distribution
``mu`` of the environment's model. Each episode's term is ``G_0 - c (C - E[C])`` with ``c = Cov(G_0, C) / Var(C)``
fitted on the other half (the optimal coefficient). It removes the part of the return's variance explained by the
start state; a function of ``S_t`` alone is constant given ``S_t``, so it cannot help the per-state values (they
are the plain ones).

**TD-error control variate** (Henderson & Glynn 2002, approximating martingales; the model-based form of the
control-variate return of Sutton & Barto section 7.4). With ``Y_{t+1} = R_{t+1} + gamma V(S_{t+1})`` (``V = 0``
after the episode ends) and its one-step expectation under the model ``E[Y_{t+1} | S_t, A_t]``, the martingale
differences ``M_t = Y_{t+1} - E[Y_{t+1} | S_t, A_t]`` have mean 0 for *any* ``V``, so::

    G_t - sum_{k >= t} gamma^(k-t) M_k  =  V(S_t) + sum_{k >= t} gamma^(k-t) dbar_k,
    dbar_k = E[delta_k | S_k, A_k] = E[R_{k+1} + gamma V(S_{k+1}) | S_k, A_k] - V(S_k)

is unbiased for ``v(S_t)`` (and at the first visit of a state: a first visit is a stopping time). For the start
value the first term ``V(S_0) - E_mu[V(S_0)]`` (known mean, as for the baseline) is taken out too, so the episode's
term is ``E_mu[V(S_0)] + sum_t gamma^t dbar_t``. The *sampled*
``V(S_0) + sum_t gamma^t delta_t`` telescopes back to ``G_0`` on-policy (its variance is the plain one); it is the
expectation of ``delta_t`` given ``(S_t, A_t)``, from the model, that removes the noise of the transitions. With the
exact ``v_pi`` the corrected return from ``S_t`` is ``v_pi(S_t)`` itself (deterministic policy): zero variance given
the state, and the start-value term is the exact start value. Needs the environment's model (one-step expectations
only).
"""

from __future__ import annotations

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import random_half
from mcrl.envs._base import Environment
from mcrl.envs._tabular import TabularMDP
from mcrl.episodes._returns import discounted_returns, first_visit_mask
from mcrl.variance._episodes import UniformEpisodes

N_FOLDS = 2


def random_folds(n_episodes: int, rng: np.random.Generator) -> np.ndarray:
    """int64 ``[n_episodes]``: fold 0 or 1 of each episode, ``n // 2`` episodes in fold 0, at random."""
    if n_episodes < 4:
        raise McrlInputError("control variates fitted on half of the episodes need at least 4 episodes")
    return np.where(random_half(n_episodes, rng), 0, 1)


def require_model(env: Environment, what: str) -> TabularMDP:
    if env.model is None:
        raise McrlInputError(f"the {what} control variate needs the model of {env.id} (it has none)")
    return env.model


def first_visit_returns(episodes: UniformEpisodes, key: np.ndarray, reward: np.ndarray, gamma: float,
                        n_keys: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(episode, key, G_t)`` at the first visit of each key in each episode, ``G_t`` the discounted return of
    ``reward`` (float64 ``[n_steps]``) from that step."""
    first = first_visit_mask(key, episodes.offsets, n_keys)
    g_t = discounted_returns(reward, episodes.offsets, gamma)
    episode = np.repeat(np.arange(episodes.n_episodes), np.diff(episodes.offsets))
    return episode[first], key[first], g_t[first]


def fold_values(episodes: UniformEpisodes, fold: np.ndarray, gamma: float, n_states: int) -> np.ndarray:
    """float64 ``[2, n_states]``: row ``f`` is first-visit MC of ``v`` over model states from the episodes *not* in
    fold ``f`` (0 where those never visit a state: any fixed ``V`` keeps the estimates unbiased)."""
    episode, state, g = first_visit_returns(episodes, episodes.state, episodes.reward, gamma, n_states)
    out = np.zeros((N_FOLDS, n_states))
    for f in range(N_FOLDS):
        other = fold[episode] != f
        total = np.bincount(state[other], weights=g[other], minlength=n_states)
        count = np.bincount(state[other], minlength=n_states)
        out[f] = np.where(count > 0, total / np.maximum(count, 1), 0.0)
    return out


def model_values(value: np.ndarray, model: TabularMDP) -> np.ndarray:
    """A given ``V`` as float64 ``[n_model_states]``: over model states, or over observations (mapped through the
    model's ``observation_index``); NaN entries (unreachable states) become 0."""
    value = np.asarray(value, dtype=np.float64)
    if value.shape == (model.n_states,):
        out = value
    elif value.shape == (model.n_observations,):
        out = value[model.observation_index]
    else:
        raise McrlInputError(f"a given value function needs {model.n_states} model-state or {model.n_observations} "
                             f"observation entries, got shape {list(value.shape)}")
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def start_mean(model: TabularMDP, b: np.ndarray) -> float:
    """``E[b(S_0)] = sum_s mu(s) b(s)``, exact from the model's start distribution."""
    return float(model.initial_probs @ b)


def baseline_terms(episodes: UniformEpisodes, model: TabularMDP, fold: np.ndarray, gamma: float,
                   baseline: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(terms [n_episodes], coefficients [2])``: ``G_0 - c_f (b_f(S_0) - E[b_f(S_0)])`` for each episode of fold
    ``f``, with ``b_f`` the given baseline or V learned on the other fold, and ``c_f`` fitted on the other fold."""
    g0 = episodes.start_returns(gamma)
    s0 = episodes.state[episodes.offsets[:-1]]
    b = fold_values(episodes, fold, gamma, model.n_states) if baseline is None else \
        np.repeat(model_values(baseline, model)[None, :], N_FOLDS, axis=0)
    terms, coefficients = np.empty(episodes.n_episodes), np.zeros(N_FOLDS)
    for f in range(N_FOLDS):
        mine, other = fold == f, fold != f
        control = b[f][s0]
        coefficients[f] = optimal_coefficient(g0[other], control[other])
        terms[mine] = g0[mine] - coefficients[f] * (control[mine] - start_mean(model, b[f]))
    return terms, coefficients


def optimal_coefficient(y: np.ndarray, c: np.ndarray) -> float:
    """``Cov(y, c) / Var(c)`` (0 when the control does not vary)."""
    var = np.var(c)
    return float(np.mean((y - y.mean()) * (c - c.mean())) / var) if var > 0 else 0.0


def one_step_expectations(model: TabularMDP, v: np.ndarray, gamma: float) -> np.ndarray:
    """float64 ``[n_states, n_actions]``: ``E[R + gamma V(S') [not ended] | s, a]`` under the model."""
    after = model.reward + gamma * np.where(model.terminated, 0.0, v[model.next_state])
    return np.add.reduceat(model.prob * after, model.offsets[:-1]).reshape(model.n_states, model.n_actions)


def td_corrected_rewards(episodes: UniformEpisodes, model: TabularMDP, v: np.ndarray, gamma: float,
                         row_fold: np.ndarray) -> np.ndarray:
    """float64 ``[n_steps]``: ``R_{t+1} - M_t = E[Y_{t+1} | S_t, A_t] - gamma V(S_{t+1}) [not ended]`` (module
    docstring), with ``v[f]`` (``[2, n_states]``) the ``V`` of the fold ``row_fold`` of each row. Their discounted
    sum from ``t`` is the corrected return."""
    expected = np.stack([one_step_expectations(model, v[f], gamma) for f in range(len(v))])
    next_state = np.empty(episodes.n_steps, np.int64)
    next_state[:-1] = episodes.state[1:]
    last = episodes.offsets[1:] - 1
    next_state[last] = episodes.end_state
    alive = np.ones(episodes.n_steps, bool)
    alive[last] = ~episodes.terminated
    v_next = np.where(alive, v[row_fold, next_state], 0.0)
    return expected[row_fold, episodes.state, episodes.action] - gamma * v_next


def td_terms(episodes: UniformEpisodes, model: TabularMDP, fold: np.ndarray, gamma: float,
             value: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(rewards [n_steps], start_terms [n_episodes])``: the corrected rewards of :func:`td_corrected_rewards`
    with ``V`` given, or learned on the other fold of each episode, and each episode's start-value term
    ``E_mu[V(S_0)] + sum_t gamma^t dbar_t``: the corrected return from ``S_0`` with the known-mean start control
    ``V(S_0) - E_mu[V(S_0)]`` (coefficient 1) taken out as well, the first martingale difference of the sum."""
    v = fold_values(episodes, fold, gamma, model.n_states) if value is None else \
        np.repeat(model_values(value, model)[None, :], N_FOLDS, axis=0)
    row_fold = np.repeat(fold, np.diff(episodes.offsets))
    reward = td_corrected_rewards(episodes, model, v, gamma, row_fold)
    t = np.arange(episodes.n_steps) - np.repeat(episodes.offsets[:-1], np.diff(episodes.offsets))
    corrected_start = np.add.reduceat(reward * gamma ** t, episodes.offsets[:-1])
    s0 = episodes.state[episodes.offsets[:-1]]
    start_control = v[fold, s0] - np.array([start_mean(model, v[f]) for f in range(N_FOLDS)])[fold]
    return reward, corrected_start - start_control


def td_corrected_rewards_reference(episodes: UniformEpisodes, model: TabularMDP, v: np.ndarray, gamma: float
                                   ) -> np.ndarray:
    """Loop twin of :func:`td_corrected_rewards` for one ``V`` (``[n_states]``), outcome by outcome (tests)."""
    out = np.empty(episodes.n_steps)
    for i in range(episodes.n_episodes):
        lo, hi = episodes.offsets[i], episodes.offsets[i + 1]
        for k in range(lo, hi):
            s, a = int(episodes.state[k]), int(episodes.action[k])
            outcomes = model.outcomes(s, a)
            expected = sum(p * (r + (0.0 if done else gamma * v[s2])) for p, s2, r, done in zip(
                model.prob[outcomes], model.next_state[outcomes], model.reward[outcomes],
                model.terminated[outcomes], strict=True))
            if k < hi - 1:
                v_next = v[episodes.state[k + 1]]
            else:
                v_next = 0.0 if episodes.terminated[i] else v[episodes.end_state[i]]
            out[k] = expected - gamma * v_next
    return out
