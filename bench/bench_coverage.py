"""Coverage of the off-policy intervals: small logs (issue 17) and the size at which ``ci="auto"`` switches (issue 13).

Small logs (the default): .venv/bin/python bench/bench_coverage.py [--sizes 100,200,500,2000]
    [--repetitions 1000] [--envs blackjack-stick20,blackjack-near,frozenlake] [--resamples 2000]
Prints a table per environment and writes bench/results/coverage-small.json and coverage-small.md.

At the switch (issue 13): .venv/bin/python bench/bench_coverage.py --switch [--repetitions R] [--steps S]
writes bench/results/coverage.json.

Small logs. Each repetition simulates a log of ``n`` episodes of the behaviour, scores the target, evaluates the six
default estimators (``Q`` of dr and wdr cross-fitted as the library does by default: up to 32 random splits, each
episode's influence through its fit in its terms) and checks every interval against the
exact value of the target (:func:`mcrl.evaluate_policy` on ``env.model``). The methods:

* ``t``, ``bootstrap-percentile``, ``bootstrap-bca`` (acceleration from the jackknife up to
  ``JACKKNIFE_MAX_EPISODES``): the library's code (:func:`mcrl.ope._bootstrap.bootstrap_estimates`,
  :func:`mcrl.ope._intervals.bootstrap_intervals`, :func:`mcrl._core.stats.t_interval_of_mean`);
* ``bca-influence``: BCa with the acceleration from the influence values instead of the jackknife;
* ``bootstrap-t``: the studentized bootstrap, ``(value - q_{1-a/2} se, value - q_{a/2} se)`` with ``q`` the
  quantiles of ``(theta* - value) / se*`` and ``se*`` the influence-function standard error recomputed in each
  resample (weights, normalisers and estimate of the resample);
* ``t-jackknife``: the library's (:func:`mcrl.ope._intervals.jackknife_t_interval`): ``value -/+ t_nu se_J`` with
  the jackknife standard error ``se_J^2 = (n - 1) / n sum_i (theta_(i) - mean theta_(.))^2`` (``s / sqrt(n)`` for the
  means ois, pdis, dr; for the ratio estimators the leave-one-out change is the influence value over ``1 - h_i``,
  ``h_i`` the episode's share of the normaliser: an HC3-type leverage correction), wis on the logit scale of the
  logged return range, ois / pdis / wpdis on the log scale when the rewards have one sign, with Satterthwaite's
  degrees of freedom there; on the linear scale (dr, wdr, and the others on rewards of both signs) the
  Edgeworth-corrected quantile (``t-edgeworth``: since stop 27 the same intervals there);
* ``t-jackknife-linear``: the same with wis on its own scale; ``t-jackknife-bc``: centred on the jackknife's
  bias-corrected estimate ``n theta - (n - 1) mean theta_(.)``;
* ``hall``: Hall's (1992) transformation that removes the skewness of the t statistic, on the jackknife
  pseudo-values ``n theta - (n - 1) theta_(i)`` (their standard deviation and skewness), centred on the estimate;
* ``fieller``: for wis, Fieller's interval of the ratio ``mean(w G) / mean(w)`` (the ``theta`` whose t statistic of
  ``mean(w (G - theta))`` is within ``t_{n-1}``); ``t`` for the others;
* ``t-jackknife-n-1``: ``t-jackknife`` with its quantile from a t of ``n - 1`` degrees of freedom, the library's
  until 2026-12-21 (``t-jackknife`` takes ``nu = 2 / (2 / (n - 1) + k / n)``, ``k >= 0`` the terms' excess
  kurtosis: Satterthwaite's match of the variance of the sample variance, ``Var(s^2) / sigma^4 ~ 2 / (n - 1) +
  k / n``; :func:`mcrl.ope._intervals.kurtosis_degrees_of_freedom`), on the same scales;
* ``t-edgeworth``: the linear t interval with its quantile moved by the ``1 / n`` Edgeworth term of two-sided
  coverage of the studentized mean (Hall 1992, section 3.5): ``z* = z - q(z) / n``, ``q(z) = z (k (z^2 - 3) / 12 -
  g^2 (z^4 + 2 z^2 - 3) / 18 - (z^2 + 3) / 4)`` with the terms' skewness ``g`` and excess kurtosis ``k`` (never
  below ``z``; :func:`mcrl.ope._intervals.edgeworth_t_quantile`), on the linear scale for every estimator;
* ``auto``: the column of the method ``chosen_interval`` picks for ``ci="auto"`` at that size (recorded per cell).

The resampling-based candidates are computed here in linear space from dense ``[n, max_length]`` arrays (checked
against the library's estimates and influence values at the first repetition of each cell). The binomial standard
error of a coverage ``p`` over ``R`` repetitions is ``sqrt(p (1 - p) / R)``: 0.69 points at 95% and 1,000.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

import mcrl
from mcrl._core.stats import t_interval, t_interval_of_mean, t_quantile
from mcrl.ope._bootstrap import bootstrap_estimates
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import prepare_estimators
from mcrl.ope._intervals import (
    BOOTSTRAP_BUDGET,
    DEFAULT_RESAMPLES,
    bootstrap_intervals,
    chosen_interval,
    edgeworth_t_quantile,
    evaluate_estimators,
    jackknife_t_interval,
    logit_range,
    one_sign,
    scaled_t_interval,
    uses_jackknife,
)
from mcrl.ope._names import AUTO_CI, DEFAULT_ESTIMATORS, ESTIMATORS
from mcrl.policies._tabular import TabularPolicy

RESULTS = Path(__file__).parent / "results"
ENVS = ("blackjack-stick20", "blackjack-near", "frozenlake", "racetrack")
"""The environments, in the order that numbers their seeds (``SeedSequence([seed, index, episodes])``)."""
SMALL_METHODS = ("t", "bootstrap-percentile", "bootstrap-bca", "bca-influence", "bootstrap-t", "t-jackknife",
                 "t-jackknife-linear", "t-jackknife-bc", "fieller", "hall", "t-jackknife-n-1", "t-edgeworth",
                 "auto")
STEPS_PER_EPISODE = 1.37
"""Mean Blackjack episode length under the uniform behaviour (measured: 27,457 steps in 20,000 episodes)."""
FROZENLAKE_EPSILONS = (0.4, 0.3)
"""FrozenLake: behaviour and target epsilon-greedy in the optimal Q (eps 0.4 and 0.3: 17 steps an episode)."""
RACETRACK_EPSILONS = (0.3, 0.2)
"""Racetrack: behaviour and target epsilon-greedy in the optimal Q (22 steps an episode under the behaviour); not in
the default ``--envs`` (a check of the log scale on one-signed rewards that are not rare: ``--envs racetrack``)."""
AUTO_COLUMNS: dict[str, str] = {}
"""The column of the method ``auto`` chose, where the bench computes it under another name (the same formula)."""
NEAR_MIX = 0.5
"""blackjack-near: the target takes stick20's action with this probability, else acts uniformly."""


# ---------------------------------------------------------------------------------------------------------------
# The environments
# ---------------------------------------------------------------------------------------------------------------

def environment(name: str):
    """``(env, behaviour, target, exact value, max_steps, description)``."""
    if name.startswith("blackjack"):
        env = mcrl.make("Blackjack-v1")
        uniform, stick = mcrl.uniform_policy(env.state_space, 2), mcrl.blackjack_threshold_policy(20)
        if name == "blackjack-stick20":
            target, text = stick, "Blackjack, stick20 from uniform behaviour"
        else:
            probs = NEAR_MIX * stick.probs + (1 - NEAR_MIX) * uniform.probs
            target = TabularPolicy(probs, stick.defined, env.state_space, "stick20-mix")
            text = (f"Blackjack, {NEAR_MIX:g} stick20 + {1 - NEAR_MIX:g} uniform (ratios 1.5 / 0.5) from uniform "
                    "behaviour")
        return env, uniform, target, mcrl.evaluate_policy(env.model, target).start_value, None, text
    if name == "frozenlake":
        env = mcrl.make("FrozenLake-v1")
        q = mcrl.solve_optimal(env.model).q
        behaviour, target = (mcrl.epsilon_greedy_policy(q, eps, env.state_space) for eps in FROZENLAKE_EPSILONS)
        text = (f"FrozenLake 4x4 slippery, epsilon-greedy(q*) eps {FROZENLAKE_EPSILONS[1]:g} from eps "
                f"{FROZENLAKE_EPSILONS[0]:g} (Gymnasium's 100-step limit; exact value up to the cut)")
        return env, behaviour, target, value_up_to(env.model, target, env.max_steps), None, text
    if name == "racetrack":
        env = mcrl.make("mcrl/Racetrack-v0")
        q = mcrl.solve_optimal(env.model).q
        behaviour, target = (mcrl.epsilon_greedy_policy(q, eps, env.state_space) for eps in RACETRACK_EPSILONS)
        text = (f"Racetrack (Exercise 5.12, track A), epsilon-greedy(q*) eps {RACETRACK_EPSILONS[1]:g} from eps "
                f"{RACETRACK_EPSILONS[0]:g}: -1 per step (one-signed rewards), 9 actions")
        return env, behaviour, target, mcrl.evaluate_policy(env.model, target).start_value, None, text
    raise SystemExit(f"unknown env {name!r}")


def value_up_to(model, policy, horizon: int) -> float:
    """The exact expected return of ``policy`` from the start distribution counting only the first ``horizon``
    steps (what logs cut by a step limit estimate): ``horizon`` backups ``V <- r_pi + P_pi V`` from ``V = 0``.
    (FrozenLake under the target: 0.066218, against 0.066742 without the limit, :func:`mcrl.evaluate_policy`.)"""
    pairs = model.n_states * model.n_actions
    pair = np.repeat(np.arange(pairs), np.diff(model.offsets))
    weights = policy.probs[model.observation_index].reshape(-1)[pair] * model.prob
    v = np.zeros(model.n_states)
    for _ in range(horizon):
        backed = model.reward + np.where(model.terminated, 0.0, v[model.next_state])
        v = np.bincount(pair // model.n_actions, weights * backed, minlength=model.n_states)
    return float(model.initial_probs @ v)


# ---------------------------------------------------------------------------------------------------------------
# Dense per-step arrays and the resampled estimates and standard errors in linear space
# ---------------------------------------------------------------------------------------------------------------

class Dense:
    """``[n, L]`` arrays of one log: padded weights ``w_pad`` (an ended episode keeps its final weight),
    ``wr = w_t R_t`` and ``wd = w_t delta_t`` (0 after the end), and per episode ``w`` (final), ``G``, ``v0``."""

    def __init__(self, inputs):
        offsets = inputs.offsets
        n, length = len(offsets) - 1, inputs.max_length
        lengths = np.diff(offsets)
        episode = np.repeat(np.arange(n), lengths)
        t = np.arange(len(inputs.log_ratio)) - np.repeat(offsets[:-1], lengths)
        log_w = np.empty(len(t))
        for i in range(n):  # cumulative log ratio within each episode
            log_w[offsets[i]:offsets[i + 1]] = np.cumsum(inputs.log_ratio[offsets[i]:offsets[i + 1]])
        w = np.exp(log_w)
        self.w_pad = np.zeros((n, length))
        self.w_pad[episode, t] = w
        last = np.exp(log_w[offsets[1:] - 1])
        mask = np.arange(length)[None, :] >= lengths[:, None]
        self.w_pad[mask] = np.broadcast_to(last[:, None], (n, length))[mask]
        self.wr = np.zeros((n, length))
        self.wr[episode, t] = w * inputs.reward
        self.wd = np.zeros((n, length))
        if inputs.with_dr:
            self.wd[episode, t] = w * inputs.delta
        self.v0 = inputs.v_start if inputs.with_dr else np.zeros(n)
        self.w = last
        self.g = np.add.reduceat(inputs.reward, offsets[:-1])
        self.n = n

    def estimates_and_ses(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[6, B]`` estimates and influence-function standard errors (DEFAULT_ESTIMATORS order) of each row of
        ``counts`` (``[B, n]``)."""
        n = self.n
        out, se = np.empty((6, counts.shape[0])), np.empty((6, counts.shape[0]))
        with np.errstate(invalid="ignore", divide="ignore"):
            xs = [self.w * self.g, self.wr.sum(axis=1), self.v0 + self.wd.sum(axis=1)]
            w2 = self.w ** 2
            columns = np.stack([*xs, *(x * x for x in xs), self.w, w2 * self.g ** 2, w2 * self.g, w2, self.v0], axis=1)
            sums = counts @ columns  # [B, 12]
            for k, j in enumerate((0, 2, 4)):
                m = sums[:, k] / n
                out[j] = m
                se[j] = np.sqrt(np.maximum(sums[:, 3 + k] / n - m * m, 0.0) * n / (n - 1) / n)
            total_w = sums[:, 6]
            theta = sums[:, 0] / total_w
            out[1] = theta
            ss = sums[:, 7] - 2 * theta * sums[:, 8] + theta ** 2 * sums[:, 9]
            se[1] = np.sqrt(np.maximum(ss, 0.0) * n * n / total_w ** 2 / (n * (n - 1)))
            d = counts @ self.w_pad  # [B, L]
            v0_mean = sums[:, 10] / n
            for j, num in ((3, self.wr), (5, self.wd)):
                step = counts @ num  # [B, L]
                theta_t = step / d
                out[j] = np.nansum(theta_t, axis=1) + (v0_mean if j == 5 else 0.0)
                inverse = np.where(d > 0, 1.0 / d, 0.0)
                influence = n * (num @ inverse.T - self.w_pad @ np.where(d > 0, theta_t / d, 0.0).T)  # [n, B]
                if j == 5:
                    influence += self.v0[:, None] - v0_mean[None, :]
                se[j] = np.sqrt((counts * (influence.T ** 2)).sum(axis=1) / (n * (n - 1)))
            bad = ~np.isfinite(total_w) | (total_w <= 0)
            for j in (1, 3, 5):
                out[j, bad] = np.nan
        return out, se

    def jackknife(self) -> np.ndarray:
        """``[6, n]`` leave-one-out estimates in closed form (sums minus the left-out episode's row)."""
        n = self.n
        out = np.empty((6, n))
        with np.errstate(invalid="ignore", divide="ignore"):
            for j, x in ((0, self.w * self.g), (2, self.wr.sum(axis=1)), (4, self.v0 + self.wd.sum(axis=1))):
                out[j] = (x.sum() - x) / (n - 1)
            out[1] = ((self.w * self.g).sum() - self.w * self.g) / (self.w.sum() - self.w)
            d = self.w_pad.sum(axis=0)[None, :] - self.w_pad
            for j, num in ((3, self.wr), (5, self.wd)):
                out[j] = np.nansum((num.sum(axis=0)[None, :] - num) / d, axis=1)
            out[5] += (self.v0.sum() - self.v0) / (n - 1)
        return out


def fieller_interval(x: np.ndarray, y: np.ndarray, confidence: float) -> tuple[float, float]:
    """Fieller's interval for ``mean y / mean x``: the ``theta`` whose t statistic of ``mean(y - theta x)`` is
    within ``t_{n-1}``; ``(-inf, inf)`` when the denominator is not significantly positive."""
    n = len(x)
    q = float(t_quantile(confidence, n - 1)) ** 2 / n
    cov = np.cov(np.stack([x, y]), ddof=1)
    xm, ym = x.mean(), y.mean()
    a, b, c = xm * xm - q * cov[0, 0], -2.0 * (xm * ym - q * cov[0, 1]), ym * ym - q * cov[1, 1]
    disc = b * b - 4 * a * c
    if a <= 0 or disc < 0:
        return -math.inf, math.inf
    root = math.sqrt(disc)
    return (-b - root) / (2 * a), (-b + root) / (2 * a)


def hall_interval(value: float, pseudo: np.ndarray, confidence: float) -> tuple[float, float]:
    """Hall's (1992) skewness-removing transformation of the t statistic, on the jackknife pseudo-values ``pseudo``
    (sd ``s``, skewness ``g``): ``u = (value - theta) / s``, ``g(u) = ((1 + g u / 3)^3 - 1) / g + g / (6 n)``
    monotone, ``sqrt(n) g(u)`` within ``t_{n-1}``; centred on ``value``."""
    n = len(pseudo)
    s = float(np.std(pseudo, ddof=1))
    if not (np.isfinite(s) and np.isfinite(value)):
        return math.nan, math.nan
    if s == 0.0:
        return value, value
    g = float(np.mean((pseudo - pseudo.mean()) ** 3)) / s ** 3
    q = float(t_quantile(confidence, n - 1)) / math.sqrt(n)

    def inverse(v: float) -> float:
        return v if abs(g) < 1e-12 else 3.0 / g * (float(np.cbrt(1.0 + g * (v - g / (6.0 * n)))) - 1.0)

    ends = sorted((value - s * inverse(q), value - s * inverse(-q)))
    return ends[0], ends[1]


def jackknife_se(leave_one_out: np.ndarray) -> np.ndarray:
    n = leave_one_out.shape[1]
    return np.sqrt((n - 1) / n * ((leave_one_out - leave_one_out.mean(axis=1, keepdims=True)) ** 2).sum(axis=1))


# ---------------------------------------------------------------------------------------------------------------
# One repetition
# ---------------------------------------------------------------------------------------------------------------

def one_repetition(env, behaviour, target, n: int, max_steps, child: np.random.SeedSequence, resamples: int,
                   confidence: float, check: bool, skip: frozenset = frozenset()) -> tuple[dict, str]:
    """``{(method, estimator): (low, high)}`` and the method ``auto`` chose; ``skip`` leaves out the groups
    ``bootstrap`` (percentile and both BCa) and ``bootstrap-t`` (the same logs and intervals otherwise)."""
    logs_seed, q_seed, boot_seed, tboot_seed = child.spawn(4)
    data = OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, n, seed=logs_seed, max_steps=max_steps), target)
    prepared = prepare_estimators(data, DEFAULT_ESTIMATORS, seed=np.random.default_rng(q_seed))
    terms = prepared.terms()
    theta = np.array([terms.values[name] for name in DEFAULT_ESTIMATORS])
    influence = [terms.by_estimator[name] - terms.values[name] for name in DEFAULT_ESTIMATORS]
    columns = [ESTIMATORS.index(name) for name in DEFAULT_ESTIMATORS]
    out: dict = {}
    for name, x in zip(DEFAULT_ESTIMATORS, influence, strict=True):
        low, high, _ = t_interval_of_mean(x + terms.values[name], confidence)
        out[("t", name)] = (low, high)
    dense = Dense(prepared.main)
    jack = dense.jackknife()
    small = uses_jackknife(n, data.episodes.n_steps)  # as the library decides: the jackknife or influence values
    bootstraps = () if "bootstrap" in skip else (("bootstrap-percentile", None),
                                                 ("bootstrap-bca", jack if small else None), ("bca-influence", None))
    if bootstraps:
        distribution = bootstrap_estimates([prepared.main], resamples,
                                           np.random.default_rng(boot_seed))[0][:, columns].T
    for method, jackknife in bootstraps:
        kind = "bootstrap-percentile" if method == "bootstrap-percentile" else "bootstrap-bca"
        boot = bootstrap_intervals(distribution, theta, influence, jackknife=jackknife, method=kind,
                                   confidence_level=confidence)
        for j, name in enumerate(DEFAULT_ESTIMATORS):
            out[(method, name)] = (boot.low[j], boot.high[j])
    se_j = jackknife_se(jack)
    bias_corrected = n * theta - (n - 1) * jack.mean(axis=1)
    g_lo, g_hi = logit_range(None, terms.returns)
    reward_sign = one_sign(data.episodes.reward)
    for j, name in enumerate(DEFAULT_ESTIMATORS):
        x = terms.by_estimator[name]
        low, high, se, _ = jackknife_t_interval(name, theta[j], x, jack[j] if small else None, g_lo, g_hi,
                                                confidence, reward_sign)
        out[("t-jackknife", name)] = (low, high)
        out[("t-jackknife-linear", name)] = t_interval(theta[j], se_j[j], n, confidence)
        out[("t-jackknife-bc", name)] = t_interval(bias_corrected[j], se_j[j], n, confidence)
        out[("fieller", name)] = out[("t", name)]
        out[("hall", name)] = hall_interval(theta[j], n * theta[j] - (n - 1) * jack[j], confidence)
        out[("t-jackknife-n-1", name)] = scaled_t_interval(name, theta[j], se, n, g_lo, g_hi, confidence,
                                                           reward_sign)
        half = se * edgeworth_t_quantile(x, confidence)
        out[("t-edgeworth", name)] = (theta[j] - half, theta[j] + half)
    out[("fieller", "wis")] = fieller_interval(dense.w, dense.w * dense.g, confidence)
    _, se_hat = dense.estimates_and_ses(np.ones((1, n)))
    alpha = (1.0 - confidence) / 2.0
    if "bootstrap-t" not in skip:
        draws = np.random.default_rng(tboot_seed).integers(0, n, (resamples, n)) + n * np.arange(resamples)[:, None]
        counts = np.bincount(draws.ravel(), minlength=resamples * n).reshape(resamples, n).astype(np.float64)
        star, se_star = dense.estimates_and_ses(counts)
    for j, name in enumerate(DEFAULT_ESTIMATORS if "bootstrap-t" not in skip else ()):
        with np.errstate(invalid="ignore", divide="ignore"):
            pivot = (star[j] - theta[j]) / se_star[j]
        pivot = pivot[np.isfinite(pivot)]  # resamples whose standard error is 0 (or undefined) give no pivot
        if len(pivot) < resamples // 2 or not np.isfinite(se_hat[j, 0]):
            out[("bootstrap-t", name)] = (math.nan, math.nan)
            continue
        q_low, q_high = np.quantile(pivot, [alpha, 1.0 - alpha])
        out[("bootstrap-t", name)] = (theta[j] - q_high * se_hat[j, 0], theta[j] - q_low * se_hat[j, 0])
    auto_method, _ = chosen_interval(AUTO_CI, data.episodes.n_steps, resamples, n)
    if check:
        library_jack = np.array([[prepared.main.values(np.where(np.arange(n) == i, 0.0, 1.0))[c] for i in range(n)]
                                 for c in columns])
        assert np.allclose(jack, library_jack, rtol=1e-9, atol=1e-12), "closed-form jackknife differs"
        assert np.allclose(dense.estimates_and_ses(np.ones((1, n)))[0][:, 0], theta, rtol=1e-9, atol=1e-12)
        t_se = [np.std(x, ddof=1) / math.sqrt(n) for x in influence]
        assert np.allclose(se_hat[:, 0], t_se, rtol=1e-7, atol=1e-12), (se_hat[:, 0], t_se)
    return out, auto_method


def small_logs(args) -> None:
    skip = frozenset(filter(None, args.skip.split(",")))
    sizes = [int(s) for s in args.sizes.split(",")]
    env_names = args.envs.split(",")
    rows, cells = [], []
    start = time.perf_counter()
    for env_name in env_names:
        env, behaviour, target, truth, max_steps, description = environment(env_name)
        for n in sizes:
            cell_start = time.perf_counter()
            hits: dict = {}
            widths: dict = {}
            undefined: dict = {}
            auto_methods: dict = {}
            root = np.random.SeedSequence([args.seed, ENVS.index(env_name), n])
            for r, child in enumerate(root.spawn(args.repetitions)):
                intervals, auto_method = one_repetition(env, behaviour, target, n, max_steps, child, args.resamples,
                                                        args.confidence, check=r == 0, skip=skip)
                auto_methods[auto_method] = auto_methods.get(auto_method, 0) + 1
                for key, (low, high) in intervals.items():
                    ok = bool(np.isfinite(low) and np.isfinite(high))
                    hits[key] = hits.get(key, 0) + int(ok and low <= truth <= high)
                    undefined[key] = undefined.get(key, 0) + int(not ok)
                    widths[key] = widths.get(key, 0.0) + ((high - low) if ok else 0.0)
            seconds = time.perf_counter() - cell_start
            cells.append({"env": env_name, "episodes": n, "auto": auto_methods, "seconds": seconds})
            print(f"\n{description}: {args.repetitions} logs of {n} episodes, exact {truth:.6f}, "
                  f"auto gave {auto_methods}, {seconds:.0f} s", flush=True)
            methods = [m for m in SMALL_METHODS if (m, "ois") in hits]
            print(f"{'estimator':<8}" + "".join(f"{m:>22}" for m in methods))
            for name in DEFAULT_ESTIMATORS:
                line = f"{name:<8}"
                for method in methods:
                    key = (method, name)
                    p = hits[key] / args.repetitions
                    se = math.sqrt(p * (1 - p) / args.repetitions)
                    defined = args.repetitions - undefined[key]
                    rows.append({"env": env_name, "episodes": n, "estimator": name, "method": method, "coverage": p,
                                 "standard_error": se, "undefined": undefined[key],
                                 "mean_width": widths[key] / defined if defined else None})
                    line += f"{100 * p:>15.1f} ± {100 * se:.1f}"
                print(line, flush=True)
            document = merged(args, {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                                     "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                     "commands": [args.command], "repetitions": args.repetitions,
                                     "resamples": args.resamples, "confidence_level": args.confidence,
                                     "seed": args.seed, "envs": {name: environment(name)[5] for name in env_names},
                                     "seconds": time.perf_counter() - start, "cells": cells, "rows": rows})
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(document, indent=2) + "\n")
            args.out.with_suffix(".md").write_text(markdown(document))


def merged(args, document: dict) -> dict:
    """``document`` with, under ``--merge``, the rows and cells of the existing ``--out`` that this run did not
    compute (the same seeds give the same logs, so columns computed by separate runs are of the same logs); then the
    ``auto`` rows: per cell, a copy of the rows of the method ``auto`` chose (the most frequent, counts in cells)."""
    new_rows = [row for row in document["rows"] if row["method"] != "auto"]
    if args.merge and args.out.exists():
        old = json.loads(args.out.read_text())
        keys = {(row["env"], row["episodes"], row["method"]) for row in new_rows}
        cells = {(c["env"], c["episodes"]) for c in document["cells"]}
        new_rows = [row for row in old["rows"] if row["method"] != "auto" and row["method"] in SMALL_METHODS
                    and (row["env"], row["episodes"], row["method"]) not in keys] + new_rows  # columns gone: dropped
        document["cells"] = [c for c in old["cells"] if (c["env"], c["episodes"]) not in cells] + document["cells"]
        document["envs"] = {**old["envs"], **document["envs"]}
        document["commands"] = list(dict.fromkeys([*old.get("commands", []), *document["commands"]]))
        document["seconds"] += old.get("seconds", 0.0)
    rows = list(new_rows)
    for cell in document["cells"]:
        chosen = max(cell["auto"], key=cell["auto"].get)
        source = AUTO_COLUMNS.get(chosen, chosen)
        rows += [{**row, "method": "auto", "auto_method": chosen} for row in new_rows
                 if row["env"] == cell["env"] and row["episodes"] == cell["episodes"] and row["method"] == source]
    order = {name: k for k, name in enumerate(ENVS)}
    rows.sort(key=lambda row: (order[row["env"]], row["episodes"], SMALL_METHODS.index(row["method"]),
                               DEFAULT_ESTIMATORS.index(row["estimator"])))
    document["cells"].sort(key=lambda c: (order[c["env"]], c["episodes"]))
    document["rows"] = rows
    return document


def markdown(document: dict) -> str:
    """One table per environment: a row per (episodes, estimator), a column per method, coverage in %, and the
    method ``auto`` chose."""
    lines = [f"Coverage (%) of 95% intervals, {document['repetitions']:,} seeded logs per row (binomial SE about "
             f"{100 * math.sqrt(0.95 * 0.05 / document['repetitions']):.1f} points), {document['resamples']:,} "
             f"resamples; {document['date']}; " + "; ".join(f"`{c}`" for c in document["commands"]) + ".", ""]
    present = {row["method"] for row in document["rows"]}
    methods = [m for m in SMALL_METHODS if m in present]
    for env_name, description in document["envs"].items():
        rows = [row for row in document["rows"] if row["env"] == env_name]
        if not rows:
            continue
        lines += [f"**{env_name}**: {description}", "",
                  "| episodes | estimator | " + " | ".join(f"`{m}`" for m in methods) + " |",
                  "|---|---|" + "---|" * len(methods)]
        for n in sorted({row["episodes"] for row in rows}):
            cell = next(c for c in document["cells"] if c["env"] == env_name and c["episodes"] == n)
            chosen = ", ".join(f"{m} ({k})" if len(cell["auto"]) > 1 else m for m, k in cell["auto"].items())
            for name in DEFAULT_ESTIMATORS:
                cover = {row["method"]: row["coverage"] for row in rows
                         if row["episodes"] == n and row["estimator"] == name}
                values = [f"{100 * cover[m]:.1f}" if m in cover else "" for m in methods]
                label = f"{n}" if name != DEFAULT_ESTIMATORS[0] else f"{n} (auto: {chosen})"
                lines.append(f"| {label} | {name} | " + " | ".join(values) + " |")
        lines.append("")
    return "\n".join(lines)


def python_table(documents: list[dict], switch: dict | None, methods=("t-jackknife", "bootstrap-bca", "t")) -> str:
    """The ``MEASURED_COVERAGE`` and ``COVERAGE_REPETITIONS`` literals of :mod:`mcrl.ope._intervals`: per (method,
    estimator), per log size, the coverage on each environment (in :data:`ENVS` order) from the first of
    ``documents`` with rows of that method (the 4,000-log table before the standard one), and from the ``switch``
    result (issue 13, stick20 only) its size for ``bootstrap-bca`` and ``t``; per method, the logs per size."""
    lines = ["MEASURED_COVERAGE: dict[tuple[str, str], dict[int, tuple[float, ...]]] = {"]
    repetitions = {}
    for method in methods:
        document = next(d for d in documents if any(row["method"] == method for row in d["rows"]))
        repetitions[method] = document["repetitions"]
        for name in DEFAULT_ESTIMATORS:
            by_size: dict[int, list[float]] = {}
            for env_name in ENVS:
                for row in document["rows"]:
                    if row["env"] == env_name and row["method"] == method and row["estimator"] == name:
                        by_size.setdefault(row["episodes"], []).append(round(100 * row["coverage"], 1))
            for row in (switch or {}).get("rows", []):
                if row["method"] == method and row["estimator"] == name:
                    by_size[switch["episodes"]] = [round(100 * row["coverage"], 1)]
            if by_size:
                items = [f"{n}: ({', '.join(map(str, v))}{',' if len(v) == 1 else ''})"
                         for n, v in sorted(by_size.items())]
                lines.append(f'    ("{method}", "{name}"): {{')
                lines += ["        " + ", ".join(items[k:k + 3]) + "," for k in range(0, len(items), 3)]
                lines.append("    },")
    lines.append("}")
    lines.append("COVERAGE_REPETITIONS = {" + ", ".join(f'"{m}": {r}' for m, r in repetitions.items()) + "}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# Issue 13: the two methods at the switch
# ---------------------------------------------------------------------------------------------------------------

def at_switch(args) -> None:
    methods = ("bootstrap-bca", "t")
    env = mcrl.make("Blackjack-v1")
    behaviour, target = mcrl.uniform_policy(env.state_space, 2), mcrl.blackjack_threshold_policy(20)
    truth = mcrl.evaluate_policy(env.model, target).start_value
    n_episodes = int(round(args.steps / STEPS_PER_EPISODE))
    hits = {(method, name): 0 for method in methods for name in DEFAULT_ESTIMATORS}
    widths = {key: 0.0 for key in hits}
    steps = []
    start = time.perf_counter()
    for r, child in enumerate(np.random.SeedSequence(args.seed).spawn(args.repetitions)):
        logs_seed, interval_seed = child.spawn(2)
        data = OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, n_episodes, seed=logs_seed), target)
        steps.append(data.episodes.n_steps)
        for method in methods:
            estimates = evaluate_estimators(data, DEFAULT_ESTIMATORS, ci=method, confidence_level=args.confidence,
                                            seed=np.random.default_rng(interval_seed))
            for name, e in estimates.items():
                hits[(method, name)] += int(e.ci[0] <= truth <= e.ci[1])
                widths[(method, name)] += (e.ci[1] - e.ci[0]) / args.repetitions
        if (r + 1) % 100 == 0:
            print(f"{r + 1} repetitions, {time.perf_counter() - start:.0f} s", flush=True)
    rows = []
    print(f"\n{args.repetitions} logs of {n_episodes:,} episodes ({np.mean(steps):,.0f} steps on average), exact "
          f"value {truth:.6f}, nominal {100 * args.confidence:g}%")
    print(f"{'estimator':<10}" + "".join(f"{method + ' coverage':>26}{'width':>10}" for method in methods))
    for name in DEFAULT_ESTIMATORS:
        line = f"{name:<10}"
        for method in methods:
            p = hits[(method, name)] / args.repetitions
            se = math.sqrt(p * (1 - p) / args.repetitions)
            rows.append({"estimator": name, "method": method, "coverage": p, "standard_error": se,
                         "mean_width": widths[(method, name)]})
            line += f"{100 * p:>19.2f} ± {100 * se:.2f}{widths[(method, name)]:>10.4f}"
        print(line)
    document = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                "date": time.strftime("%Y-%m-%d"), "repetitions": args.repetitions, "episodes": n_episodes,
                "mean_steps": float(np.mean(steps)), "budget": BOOTSTRAP_BUDGET, "resamples": DEFAULT_RESAMPLES,
                "confidence_level": args.confidence, "exact_value": truth, "seconds": time.perf_counter() - start,
                "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--switch", action="store_true", help="issue 13's experiment at the auto switch")
    parser.add_argument("--sizes", default="100,200,500,2000")
    parser.add_argument("--envs", default="blackjack-stick20,blackjack-near,frozenlake")
    parser.add_argument("--repetitions", type=int, default=None)
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES)
    parser.add_argument("--steps", type=int, default=BOOTSTRAP_BUDGET // DEFAULT_RESAMPLES)
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--skip", default="", help="groups to leave out: bootstrap, bootstrap-t")
    parser.add_argument("--merge", action="store_true", help="keep the rows of --out this run does not compute")
    parser.add_argument("--python-table", action="store_true",
                        help="print MEASURED_COVERAGE of mcrl/ope/_intervals.py from --out (default: the 4,000-log "
                             "table, then the standard one for the methods it lacks), run nothing")
    args = parser.parse_args()
    args.command = "python bench/bench_coverage.py " + " ".join(os.sys.argv[1:])
    if args.switch:
        args.repetitions = args.repetitions or 2000
        args.out = args.out or RESULTS / "coverage.json"
        at_switch(args)
    elif args.python_table:
        switch = RESULTS / "coverage.json"
        tables = [args.out] if args.out else [RESULTS / "coverage-4000.json", RESULTS / "coverage-small.json"]
        print(python_table([json.loads(path.read_text()) for path in tables],
                           json.loads(switch.read_text()) if switch.exists() else None))
    else:
        args.repetitions = args.repetitions or 1000
        args.out = args.out or RESULTS / "coverage-small.json"
        small_logs(args)


if __name__ == "__main__":
    main()
