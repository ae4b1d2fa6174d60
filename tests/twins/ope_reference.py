"""Naive pure-Python reference estimators: the papers' formulas, in linear space, one loop per sum.

These are the twins of the compiled kernels in :mod:`mcrl.ope._estimators`; the tests compare the two on random
logs. They are written from the published forms, not from the kernels' regrouped ones: weighted per-decision IS by
padding every episode to the longest one (Thomas 2015, ch. 3), doubly robust in Thomas & Brunskill's (2016) form
``sum_t gamma^t [w_t R_t - (w_t Q(S_t, A_t) - w_{t-1} V(S_t))]`` and also by Jiang & Li's (2016) backward recursion,
and the pseudo-values of the self-normalised estimators by numerical differentiation in the episode counts.
Products of ratios are formed in linear space, so long episodes overflow here: that is what the log-space kernels
avoid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mcrl.ope._data import OffPolicyBatch


@dataclass(frozen=True)
class Episode:
    """One logged episode as Python lists (``ratios[t] = pi(A_t | S_t) / b(A_t | S_t)``)."""

    states: list[int]
    actions: list[int]
    rewards: list[float]
    ratios: list[float]


def episodes_of(data: OffPolicyBatch) -> list[Episode]:
    e = data.episodes
    out = []
    for i in range(e.n_episodes):
        lo, hi = int(e.offsets[i]), int(e.offsets[i + 1])
        out.append(Episode([int(s) for s in e.state[lo:hi]], [int(a) for a in e.action[lo:hi]],
                           [float(r) for r in e.reward[lo:hi]], [math.exp(x) for x in data.log_ratio[lo:hi]]))
    return out


def cumulative_weights(episode: Episode, clip: float | None, truncate: float | None) -> list[float]:
    """``w_t = min(prod_{k <= t} min(rho_k, clip), truncate)``."""
    weights, product = [], 1.0
    for rho in episode.ratios:
        product *= rho if clip is None else min(rho, clip)
        weights.append(product if truncate is None else min(product, truncate))
    return weights


def discounted_return(episode: Episode, gamma: float) -> float:
    return sum(gamma ** t * r for t, r in enumerate(episode.rewards))


def estimates_reference(data: OffPolicyBatch, *, gamma: float = 1.0, clip: float | None = None,
                        truncate: float | None = None, q_model: np.ndarray | None = None,
                        counts=None) -> dict[str, float]:
    """Every estimator of :data:`mcrl.ope._names.ESTIMATORS` (dr and wdr only with ``q_model``)."""
    episodes = episodes_of(data)
    c = [1.0] * len(episodes) if counts is None else [float(x) for x in counts]
    w = [cumulative_weights(ep, clip, truncate) for ep in episodes]
    g = [discounted_return(ep, gamma) for ep in episodes]
    n = sum(c)
    horizon = max(len(ep.rewards) for ep in episodes)
    total_weight = sum(ci * wi[-1] for ci, wi in zip(c, w, strict=True))

    def weight_at(i: int, t: int) -> float:
        """The weight of episode i at step t, held at its final value once it has ended."""
        return w[i][min(t, len(w[i]) - 1)]

    normaliser = [sum(c[i] * weight_at(i, t) for i in range(len(episodes))) for t in range(horizon)]
    out = {
        "on-policy": sum(ci * gi for ci, gi in zip(c, g, strict=True)) / n,
        "ois": sum(ci * wi[-1] * gi for ci, wi, gi in zip(c, w, g, strict=True)) / n,
        "wis": (sum(ci * wi[-1] * gi for ci, wi, gi in zip(c, w, g, strict=True)) / total_weight
                if total_weight > 0 else math.nan),
        "pdis": sum(c[i] * sum(gamma ** t * w[i][t] * r for t, r in enumerate(ep.rewards))
                    for i, ep in enumerate(episodes)) / n,
    }
    wpdis = 0.0
    for t in range(horizon):
        numerator = sum(c[i] * w[i][t] * gamma ** t * ep.rewards[t] for i, ep in enumerate(episodes)
                        if t < len(ep.rewards))
        wpdis += numerator / normaliser[t] if normaliser[t] > 0 else 0.0
    out["wpdis"] = wpdis if total_weight > 0 else math.nan
    if q_model is None:
        return out
    q = np.asarray(q_model, float)
    v = (data.target_probs * q).sum(axis=1)
    dr = 0.0
    for i, ep in enumerate(episodes):
        term = 0.0
        for t, (s, a, r) in enumerate(zip(ep.states, ep.actions, ep.rewards, strict=True)):
            w_before = 1.0 if t == 0 else w[i][t - 1]
            term += gamma ** t * (w[i][t] * r - (w[i][t] * q[s, a] - w_before * v[s]))
        dr += c[i] * term
    out["dr"] = dr / n
    wdr = 0.0
    for t in range(horizon):
        for i, ep in enumerate(episodes):
            if t >= len(ep.rewards):
                continue
            s, a, r = ep.states[t], ep.actions[t], ep.rewards[t]
            w_now = c[i] * w[i][t] / normaliser[t] if normaliser[t] > 0 else 0.0
            if t == 0:
                w_before = c[i] / n
            else:
                w_before = c[i] * w[i][t - 1] / normaliser[t - 1] if normaliser[t - 1] > 0 else 0.0
            wdr += gamma ** t * (w_now * r - (w_now * q[s, a] - w_before * v[s]))
    out["wdr"] = wdr if total_weight > 0 else math.nan
    return out


def dr_recursive_reference(data: OffPolicyBatch, q_model: np.ndarray, gamma: float = 1.0) -> float:
    """Jiang & Li's doubly robust estimate: per episode, backwards from ``V_DR = 0`` after the last step,
    ``V_DR <- V(S_t) + rho_t (R_{t+1} + gamma V_DR - Q(S_t, A_t))``; the mean of ``V_DR`` at ``t = 0``."""
    q = np.asarray(q_model, float)
    v = (data.target_probs * q).sum(axis=1)
    total = 0.0
    episodes = episodes_of(data)
    for ep in episodes:
        v_dr = 0.0
        for s, a, r, rho in reversed(list(zip(ep.states, ep.actions, ep.rewards, ep.ratios, strict=True))):
            v_dr = v[s] + rho * (r + gamma * v_dr - q[s, a])
        total += v_dr
    return total / len(episodes)


def terms_reference(data: OffPolicyBatch, estimator: str, *, gamma: float = 1.0, clip: float | None = None,
                    truncate: float | None = None, q_model: np.ndarray | None = None,
                    step: float = 1e-6) -> list[float]:
    """Per-episode terms: for on-policy, ois, pdis and dr the episode's own estimate (the estimator on that episode
    alone); for wis, wpdis and wdr ``estimate + N d estimate / d c_i`` by central differences in the counts."""
    settings = {"gamma": gamma, "clip": clip, "truncate": truncate, "q_model": q_model}
    n = data.episodes.n_episodes
    if estimator in ("on-policy", "ois", "pdis", "dr"):
        terms = []
        for i in range(n):
            only_i = np.zeros(n)
            only_i[i] = 1.0
            terms.append(estimates_reference(data, counts=only_i, **settings)[estimator])
        return terms
    value = estimates_reference(data, **settings)[estimator]
    terms = []
    for i in range(n):
        up, down = np.ones(n), np.ones(n)
        up[i] += step
        down[i] -= step
        derivative = (estimates_reference(data, counts=up, **settings)[estimator]
                      - estimates_reference(data, counts=down, **settings)[estimator]) / (2 * step)
        terms.append(value + n * derivative)
    return terms


def fit_q_reference(data: OffPolicyBatch, gamma: float = 1.0, counts=None) -> np.ndarray:
    """Every-visit weighted IS of ``q_pi``: ``Q(s, a) = sum c W_t G_t / sum c W_t`` over the visits of ``(s, a)``,
    ``W_t`` the product of the ratios after ``t``; 0 where the sum of weights is 0."""
    e = data.episodes
    num = np.zeros((e.state_space.n, e.n_actions))
    den = np.zeros_like(num)
    for i, ep in enumerate(episodes_of(data)):
        ci = 1.0 if counts is None else float(counts[i])
        for t in range(len(ep.rewards)):
            g_t = sum(gamma ** (k - t) * ep.rewards[k] for k in range(t, len(ep.rewards)))
            w_after = math.prod(ep.ratios[t + 1:])
            num[ep.states[t], ep.actions[t]] += ci * w_after * g_t
            den[ep.states[t], ep.actions[t]] += ci * w_after
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, 0.0)
