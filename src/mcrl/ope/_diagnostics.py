"""Diagnostics of an off-policy batch: can these logs answer a question about the target policy?

Every number is computed from the per-step log ratios ``log rho_t = log pi(A_t | S_t) - log b(A_t | S_t)``
(:class:`~mcrl.ope._data.OffPolicyBatch`) and never leaves log space until it has been shifted by a maximum, so
episodes of 10,000 steps with ratio 2 per step (weights ``2^10000``) give finite answers.

* Episode weights ``w_e = rho_{0:T_e-1} = prod_t rho_t`` and their Kish effective sample size
  ``ESS = (sum_e w_e)^2 / sum_e w_e^2`` (Kish 1965; Owen, *Monte Carlo theory, methods and examples*, ch. 9):
  ``n`` for equal weights, 1 when one episode holds all the weight, 0 when every weight is 0.
  In logs, ``log ESS = 2 LSE(log w) - LSE(2 log w)`` with ``LSE(x) = log sum_e exp(x_e)``.
* Per-decision weights ``rho_{0:t}`` (Sutton & Barto section 5.9): ``ESS_t`` over the episodes still running at
  step ``t``, and ``S_t = (1/n) sum_e rho_{0:t, e} [T_e > t]``, an unbiased estimate (under support) of the
  target's probability of still running at ``t``.
* Support of the target: with a policy table, per visited state, the actions never logged there (``"states"``);
  with the target's probabilities ``pi(. | S_t)`` at the logged steps (a target given as a function of feature-vector
  observations), the actions never logged anywhere and the target's mean mass on them (``"actions"``).
* The logged behaviour probabilities of each ``(s, a)`` pair: probabilities that vary (only where the logs have
  table states), probabilities near 0, and per-state sums no single stationary policy could produce.

With the estimators' options ``clip`` (``rho_t -> min(rho_t, clip)``) and ``truncate`` (``rho_{0:t} ->
min(rho_{0:t}, truncate)``) the weight diagnostics describe the clipped and capped weights the estimators use.

See docs/ope-diagnostics.md for what each number means and what to do when a warning fires.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numba as nb
import numpy as np

from mcrl._core.checks import check_gamma, check_threshold
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import histogram_quantiles, quantile_label
from mcrl.ope._data import NO_STATE, SUPPORT_STEP_MASS, OffPolicyBatch, target_action_mass

WEIGHT_QUANTILES = (0.5, 0.9, 0.99, 0.999)
"""Levels of the reported quantiles of the episode weights (relative to their mean)."""

"""Levels of the reported quantiles of the episode lengths."""

MAX_EXAMPLES = 5
"""How many example states a diagnostic lists (the most visited first)."""

NO_TABLE_STATE = NO_STATE
"""The state space of feature-vector logs (:data:`~mcrl.ope._data.NO_STATE`): pairs ``(s, a)`` pool every
observation, so probabilities that vary with the features are no sign of a drifting logger."""


@dataclass(frozen=True)
class DiagnosticThresholds:
    """When a diagnostic becomes a warning. Each warning compares its ``value`` with one of these.

    Attributes:
        ess_min: warn if the Kish ESS of the episode weights is below this many episodes.
        ess_fraction_min: warn if ``ESS / n_episodes`` is below this.
        max_weight_share: warn if one episode holds more than this share of the total weight.
        zero_weight_share: warn if more than this share of the episodes has weight 0.
        support_violations_max: warn if more visited states than this certainly have target mass outside the
            behaviour's support (target mass on never-logged actions, and the logged probabilities already sum to
            1); states where the unlogged actions may just not have been drawn yet are counted, not warned about.
        unlogged_action_mass_max: without a policy table, warn if the target's probability on actions never logged
            anywhere, averaged over the logged steps, is above this (the ``"actions"`` support check).
        ess_t_fraction_min: warn at the first step ``t`` where ``ESS_t / n_episodes`` is below this ...
        ess_t_relevance_min: ... among the steps with ``gamma^t S_t`` at least this (steps the value depends on).
        small_behavior_prob: warn if a behaviour probability below this meets a positive target probability.
        behavior_prob_spread: warn if one ``(s, a)`` pair is logged with probabilities further apart than this.
        probability_sum_tolerance: warn if a state's logged probabilities sum to more than ``1 + tol``, or (all
            actions logged) to less than ``1 - tol``.
    """

    ess_min: float = 100.0
    ess_fraction_min: float = 0.10
    max_weight_share: float = 0.5
    zero_weight_share: float = 0.5
    support_violations_max: int = 0
    unlogged_action_mass_max: float = 0.01
    ess_t_fraction_min: float = 0.10
    ess_t_relevance_min: float = 0.01
    small_behavior_prob: float = 1e-3
    behavior_prob_spread: float = 1e-6
    probability_sum_tolerance: float = 1e-3

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise McrlInputError(f"diagnostic threshold {item.name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """What the logs can say about the target policy (see the module docstring and docs/ope-diagnostics.md).

    Weights (after ``clip`` and ``truncate``, if given): ``ess``, ``ess_fraction``; ``max_weight = max w / sum w``;
    ``log_max_weight = max log w_e``; ``weight_quantiles`` of ``w_e / mean(w)`` keyed ``"50%"`` ...;
    ``zero_weight_episodes`` / ``zero_weight_share`` (the target gives probability 0 to a logged action);
    ``clipped_steps``; ``capped_episodes``; ``max_log_step_ratio`` (largest ``log rho_t``, before clipping).

    Per decision, float64 / int64 ``[max_length]``: ``ess_t``, ``n_running_t`` (episodes with ``T_e > t``),
    ``log_target_survival_t`` (``log S_t``, in logs since ``S_t`` of a log at odds with support can overflow);
    ``ess_t_collapse_step``, the first relevant ``t`` where ``ESS_t`` is below
    ``ess_t_fraction_min * n_episodes`` (None if none).

    Lengths: ``length_min``, ``length_mean``, ``length_quantiles``, ``length_max``, ``n_terminated``,
    ``n_truncated`` (from the flags of each episode's last step).

    Support: ``support_check`` says which check ran: ``"states"`` (a target policy table), ``"actions"`` (no table,
    but the target's probabilities at every logged step) or None (neither: the other fields None, no examples);
    ``support_checked`` is ``support_check is not None``. Both checks give ``support_unlogged_actions`` (the actions
    never logged anywhere in the log), ``support_violation_mass`` (the target's mass on unlogged actions, averaged
    over logged steps: actions unlogged in the step's state for ``"states"``, unlogged anywhere for ``"actions"``),
    ``support_violation_step_share`` (``"states"``: the share of logged steps where that mass exceeds
    SUPPORT_STEP_MASS; ``"actions"``: the largest share of logged steps on which one unlogged action gets more than
    it, a lower bound of the same) and
    ``support_violation_examples`` (states for ``"states"``, actions for ``"actions"``). Only ``"states"``:
    ``support_violation_states`` (visited states where the target puts mass on actions never logged there),
    ``support_violation_states_certain`` (those whose logged behaviour probabilities already sum to 1, so the
    unlogged actions have ``b = 0``: the ``support_violation`` warning counts these),
    ``support_violation_states_uncertain`` (the others, where the actions may only not have been drawn yet:
    information). ``"actions"`` warns (``unlogged_actions``) on ``support_violation_mass``.

    Logged probabilities: ``n_logged_pairs``, ``min_behavior_prob``, ``small_behavior_prob_steps`` (``b`` below
    the threshold), ``small_behavior_prob_steps_target_positive`` (of those, where ``pi > 0``),
    ``min_behavior_prob_target_positive`` (the smallest ``b`` of a step with ``pi > 0``; NaN if none),
    ``varying_behavior_prob_checked`` (False for logs without table states, :data:`NO_TABLE_STATE`: the next three
    are then None, None and empty), ``varying_behavior_prob_pairs``, ``max_behavior_prob_spread`` (largest
    ``max b - min b`` of one pair), ``varying_behavior_prob_examples``, ``inconsistent_prob_sum_states``,
    ``max_prob_sum_error`` (how far the worst state's sum is outside the possible range),
    ``inconsistent_prob_sum_examples``.

    ``warnings``: dicts ``{"code", "message", "value", "threshold"}``.
    """

    n_episodes: int
    n_steps: int
    gamma: float
    clip: float | None
    truncate: float | None
    ess: float
    ess_fraction: float
    max_weight: float
    log_max_weight: float
    weight_quantiles: dict[str, float]
    zero_weight_episodes: int
    zero_weight_share: float
    clipped_steps: int
    capped_episodes: int
    max_log_step_ratio: float
    ess_t: np.ndarray
    n_running_t: np.ndarray
    log_target_survival_t: np.ndarray
    ess_t_collapse_step: int | None
    length_min: int
    length_mean: float
    length_quantiles: dict[str, float]
    length_max: int
    n_terminated: int
    n_truncated: int
    support_checked: bool
    support_check: str | None
    support_unlogged_actions: tuple[int, ...] | None
    support_violation_mass: float | None
    support_violation_step_share: float | None
    support_violation_states: int | None
    support_violation_states_certain: int | None
    support_violation_states_uncertain: int | None
    support_violation_examples: tuple[dict, ...]
    n_logged_pairs: int
    min_behavior_prob: float
    small_behavior_prob_steps: int
    small_behavior_prob_steps_target_positive: int
    min_behavior_prob_target_positive: float
    varying_behavior_prob_checked: bool
    varying_behavior_prob_pairs: int | None
    max_behavior_prob_spread: float | None
    varying_behavior_prob_examples: tuple[dict, ...]
    inconsistent_prob_sum_states: int
    max_prob_sum_error: float
    inconsistent_prob_sum_examples: tuple[dict, ...]
    thresholds: DiagnosticThresholds
    warnings: tuple[dict, ...]

    def to_dict(self, with_arrays: bool = True) -> dict:
        """JSON-ready values (non-finite floats become None); ``with_arrays=False`` leaves out the per-step arrays."""
        out = {}
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, np.ndarray) and not with_arrays:
                continue
            out[item.name] = asdict(value) if isinstance(value, DiagnosticThresholds) else value
        return json_ready(out)


# ---------------------------------------------------------------------------------------------------------------
# Kernels (one pass each over the steps) and their NumPy twins.


@nb.njit(cache=True, nogil=True)
def log_sum_exp_kernel(shift, s):
    """``log sum_j exp(shift_j) s_j`` over the ``j`` with ``s_j > 0`` (``-inf`` if none)."""
    top = -np.inf
    for j in range(len(s)):
        if s[j] > 0.0:
            top = max(top, shift[j] + np.log(s[j]))
    if top == -np.inf:
        return top
    total = 0.0
    for j in range(len(s)):
        if s[j] > 0.0:
            total += np.exp(shift[j] + np.log(s[j]) - top)
    return top + np.log(total)


@nb.njit(cache=True, nogil=True)
def episode_pass_kernel(log_rho, offsets, terminated, truncated, log_clip, log_cap):
    """One pass over the episodes: log weights, log-sums of the per-decision and episode weights, lengths.

    Args:
        log_rho: float64 ``[n_steps]``, ``log rho_t`` (``-inf`` where the target never takes the logged action).
        offsets: int64 ``[n_episodes + 1]``; every episode has at least one step.
        terminated, truncated: bool ``[n_steps]``, read at each episode's last step.
        log_clip: ``log c``; each ``rho_t`` is replaced by ``min(rho_t, c)`` (``inf`` for no clipping).
        log_cap: ``log u``; the per-decision weights are ``w_t = min(rho_{0:t}, u)`` (``inf`` for no cap).

    Returns:
        ``log_w`` float64 ``[n_episodes]``, ``log w_e = log w_{T-1}``; ``log_sum_t`` and ``log_sum_sq_t`` float64
        ``[max_length]``, ``LSE_e log w_t`` and ``LSE_e 2 log w_t`` over the episodes with ``T_e > t``;
        ``log_sum_w`` and ``log_sum_sq_w``, the same over the episode weights; ``length_counts`` int64
        ``[max_length + 1]`` (episodes of each length); the numbers of terminated and truncated episodes, of clipped
        steps and of capped episodes (``rho_{0:t} > u`` at some ``t``); the largest ``log rho_t`` before clipping.

    Each sum at step ``t`` is ``exp(shift_t) s_t`` with ``shift_t`` the largest ``log w_t`` so far (an online
    log-sum-exp: a new maximum rescales ``s_t`` instead of overflowing it). The episodes ending at ``t`` share that
    shift (``e_t``), so the episode weights' sums cost no second exponential per episode.
    """
    n_episodes = len(offsets) - 1
    max_length = 0
    for i in range(n_episodes):
        max_length = max(max_length, offsets[i + 1] - offsets[i])
    log_w = np.empty(n_episodes, np.float64)
    shift = np.full(max_length, -np.inf)
    s1, s2 = np.zeros(max_length), np.zeros(max_length)
    e1, e2 = np.zeros(max_length), np.zeros(max_length)
    length_counts = np.zeros(max_length + 1, np.int64)
    n_terminated = 0
    n_truncated = 0
    n_clipped = 0
    n_capped = 0
    max_log_rho = -np.inf
    for i in range(n_episodes):
        lo, hi = offsets[i], offsets[i + 1]
        length_counts[hi - lo] += 1
        n_terminated += terminated[hi - 1]
        n_truncated += truncated[hi - 1]
        log_rho_0t = 0.0
        log_w_t = 0.0
        w_t = 0.0  # exp(log_w_t - shift_t) at the last step, reused for the episode weight
        capped = False
        for k in range(lo, hi):
            log_rho_t = log_rho[k]
            if log_rho_t > max_log_rho:
                max_log_rho = log_rho_t
            if log_rho_t > log_clip:
                log_rho_t = log_clip
                n_clipped += 1
            log_rho_0t += log_rho_t
            log_w_t = log_rho_0t
            if log_w_t > log_cap:
                log_w_t = log_cap
                capped = True
            if log_w_t == -np.inf:
                continue
            t = k - lo
            if log_w_t > shift[t]:
                scale = np.exp(shift[t] - log_w_t)
                s1[t] = s1[t] * scale + 1.0
                s2[t] = s2[t] * scale * scale + 1.0
                e1[t] *= scale
                e2[t] *= scale * scale
                shift[t] = log_w_t
                w_t = 1.0
            else:
                w_t = np.exp(log_w_t - shift[t])
                s1[t] += w_t
                s2[t] += w_t * w_t
        n_capped += capped
        log_w[i] = log_w_t
        if log_w_t > -np.inf:
            e1[hi - 1 - lo] += w_t
            e2[hi - 1 - lo] += w_t * w_t
    log_sum_t = np.full(max_length, -np.inf)
    log_sum_sq_t = np.full(max_length, -np.inf)
    for t in range(max_length):
        if s1[t] > 0.0:
            log_sum_t[t] = shift[t] + np.log(s1[t])
            log_sum_sq_t[t] = 2.0 * shift[t] + np.log(s2[t])
    log_sum_w = log_sum_exp_kernel(shift, e1)
    log_sum_sq_w = log_sum_exp_kernel(2.0 * shift, e2)
    return (log_w, log_sum_t, log_sum_sq_t, log_sum_w, log_sum_sq_w, length_counts, n_terminated, n_truncated,
            n_clipped, n_capped, max_log_rho)


def episode_pass_reference(log_rho: np.ndarray, offsets: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                           log_clip: float, log_cap: float):
    """NumPy twin of :func:`episode_pass_kernel`: cumulative sums per episode, then a log-sum-exp per step."""
    lengths = np.diff(offsets)
    clipped = np.minimum(log_rho, log_clip)
    uncapped = [np.cumsum(clipped[lo:hi]) for lo, hi in zip(offsets[:-1], offsets[1:], strict=True)]
    cumulative = [np.minimum(c, log_cap) for c in uncapped]
    log_w = np.array([c[-1] for c in cumulative])
    max_length = int(lengths.max())
    at_t = [np.array([c[t] for c in cumulative if len(c) > t]) for t in range(max_length)]
    log_sum_t = np.array([log_sum_exp(x) for x in at_t])
    log_sum_sq_t = np.array([log_sum_exp(2.0 * x) for x in at_t])
    last = offsets[1:] - 1
    return (log_w, log_sum_t, log_sum_sq_t, log_sum_exp(log_w), log_sum_exp(2.0 * log_w),
            np.bincount(lengths, minlength=max_length + 1),
            int(terminated[last].sum()), int(truncated[last].sum()), int(np.count_nonzero(log_rho > log_clip)),
            sum(bool((c > log_cap).any()) for c in uncapped), float(log_rho.max()))


@nb.njit(cache=True, nogil=True)
def behavior_pairs_kernel(state, action, behavior_logp, log_rho, n_states, n_actions, log_small):
    """Per ``(s, a)`` pair: visits and the smallest and largest logged ``log b(a | s)``; small-probability counts.

    Returns:
        ``count`` int64, ``logp_min`` and ``logp_max`` float64, each ``[n_states * n_actions]`` (pair
        ``s * n_actions + a``; ``+inf`` / ``-inf`` for pairs never logged), the number of steps with
        ``log b < log_small``, how many of those have ``pi(A_t | S_t) > 0``, and the smallest ``log b`` of a
        step with ``pi(A_t | S_t) > 0`` (``inf`` if none).
    """
    n_pairs = n_states * n_actions
    count = np.zeros(n_pairs, np.int64)
    logp_min = np.full(n_pairs, np.inf)
    logp_max = np.full(n_pairs, -np.inf)
    n_small = 0
    n_small_target_positive = 0
    min_logp_target_positive = np.inf
    for k in range(len(state)):
        pair = state[k] * n_actions + action[k]
        logp = behavior_logp[k]
        count[pair] += 1
        if logp < logp_min[pair]:
            logp_min[pair] = logp
        if logp > logp_max[pair]:
            logp_max[pair] = logp
        if logp < log_small:
            n_small += 1
            if log_rho[k] > -np.inf:
                n_small_target_positive += 1
        if logp < min_logp_target_positive and log_rho[k] > -np.inf:
            min_logp_target_positive = logp
    return count, logp_min, logp_max, n_small, n_small_target_positive, min_logp_target_positive


def behavior_pairs_reference(state, action, behavior_logp, log_rho, n_states, n_actions, log_small):
    """NumPy twin of :func:`behavior_pairs_kernel` (``bincount`` and unbuffered ``minimum.at`` / ``maximum.at``)."""
    pair = state * n_actions + action
    count = np.bincount(pair, minlength=n_states * n_actions).astype(np.int64)
    logp_min = np.full(n_states * n_actions, np.inf)
    logp_max = np.full(n_states * n_actions, -np.inf)
    np.minimum.at(logp_min, pair, behavior_logp)
    np.maximum.at(logp_max, pair, behavior_logp)
    small = behavior_logp < log_small
    target_positive = log_rho > -np.inf
    min_logp = behavior_logp[target_positive].min() if target_positive.any() else np.inf
    return count, logp_min, logp_max, int(small.sum()), int((small & target_positive).sum()), float(min_logp)


# ---------------------------------------------------------------------------------------------------------------
# Pure summaries.


def log_sum_exp(x: np.ndarray) -> float:
    """``log sum_i exp(x_i)`` without overflow; ``-inf`` if every ``x_i`` is ``-inf`` (or ``x`` is empty)."""
    shift = np.max(x) if len(x) else -np.inf
    if shift == -np.inf:
        return -np.inf
    return float(shift + np.log(np.sum(np.exp(x - shift))))


def below(value: float, threshold: float) -> bool:
    """``value < threshold`` by more than the rounding of log space: the Kish ESS of ``n`` equal weights is ``n``
    within 1e-15 relative, on either side (``exp(log n)``), and must not warn that it is below ``n``."""
    return value < threshold * (1.0 - 1e-9)


def above(value: float, threshold: float) -> bool:
    """``value > threshold`` by more than the rounding of log space (:func:`below`): two episodes of weight
    ``2^5000 2^-5000 = 1`` each hold half the weight within 2e-13, and must not warn that one holds more."""
    return value > threshold * (1.0 + 1e-9)


def kish_ess(log_sum: np.ndarray, log_sum_sq: np.ndarray) -> np.ndarray:
    """``ESS = (sum w)^2 / sum w^2`` from ``log sum w`` and ``log sum w^2``, elementwise; 0 where every w is 0."""
    finite = log_sum > -np.inf
    return np.where(finite, np.exp(2.0 * np.where(finite, log_sum, 0.0) - np.where(finite, log_sum_sq, 0.0)), 0.0)


def linear_quantiles(sorted_x: np.ndarray, levels: tuple[float, ...], transform=None) -> np.ndarray:
    """Quantiles of ``f(x)`` for sorted ``x`` and increasing ``f`` (``transform``, applied only where needed).

    NumPy's default (linear) method: ``q(p) = y_(j) + (h - j) (y_(j+1) - y_(j))`` with ``y = f(x)`` sorted,
    ``h = (n - 1) p`` and ``j = floor(h)``.
    """
    h = (len(sorted_x) - 1) * np.asarray(levels, float)
    j = np.floor(h).astype(np.int64)
    lower, upper = sorted_x[j], sorted_x[np.minimum(j + 1, len(sorted_x) - 1)]
    if transform is not None:
        lower, upper = transform(lower), transform(upper)
    return lower + (h - j) * (upper - lower)


def percent_keys(levels: tuple[float, ...], values) -> dict[str, float]:
    """``{"50%": value, ...}``."""
    return {quantile_label(level): float(value) for level, value in zip(levels, values, strict=True)}


def weight_summary(log_w: np.ndarray, log_sum: float, log_sum_sq: float) -> dict:
    """Kish ESS, the largest weight's share, quantiles of ``w_e / mean(w)`` and the zero weights.

    Args:
        log_w: ``log w_e`` of every episode; sorted in place.
        log_sum, log_sum_sq: ``log sum_e w_e`` and ``log sum_e w_e^2``.
    """
    n = len(log_w)
    log_w.sort()
    zero = int(np.searchsorted(log_w, -np.inf, side="right"))
    log_mean = log_sum - math.log(n)
    with np.errstate(invalid="ignore"):
        quantiles = linear_quantiles(log_w, WEIGHT_QUANTILES, lambda x: np.exp(x - log_mean))
    ess = float(kish_ess(np.asarray(log_sum), np.asarray(log_sum_sq)))
    return {
        "ess": ess, "ess_fraction": ess / n, "max_weight": math.exp(log_w[-1] - log_sum) if zero < n else math.nan,
        "log_max_weight": float(log_w[-1]), "weight_quantiles": percent_keys(WEIGHT_QUANTILES, quantiles),
        "zero_weight_episodes": zero, "zero_weight_share": zero / n,
    }


def running_counts(length_counts: np.ndarray) -> np.ndarray:
    """int64 ``[max_length]``: how many episodes have more than ``t`` steps, from the counts of each length."""
    return (length_counts.sum() - np.cumsum(length_counts)[:-1]).astype(np.int64)


def log_relevance(log_survival_t: np.ndarray, gamma: float) -> np.ndarray:
    """``log(gamma^t S_t)``: how much the value can depend on step ``t`` (``gamma^0 = 1``, also for gamma 0)."""
    t = np.arange(len(log_survival_t))
    log_discount_t = t * math.log(gamma) if gamma > 0 else np.where(t == 0, 0.0, -np.inf)
    return log_discount_t + log_survival_t


def ess_collapse_step(ess_t: np.ndarray, log_relevance_t: np.ndarray, n_episodes: int,
                      thresholds: DiagnosticThresholds) -> int | None:
    """The first ``t`` with ``gamma^t S_t >= relevance_min`` and ``ESS_t < fraction_min * n_episodes``, or None."""
    with np.errstate(divide="ignore"):
        relevant = log_relevance_t >= np.log(thresholds.ess_t_relevance_min)
    collapsed = relevant & (ess_t < thresholds.ess_t_fraction_min * n_episodes)
    return int(np.argmax(collapsed)) if collapsed.any() else None


def length_summary(length_counts: np.ndarray) -> dict:
    """Min, mean, quantiles and max of the episode lengths from ``length_counts[L]``, the episodes of length L."""
    lengths = np.flatnonzero(length_counts)
    counts = length_counts[lengths]
    return {
        "length_min": int(lengths[0]), "length_mean": float((lengths * counts).sum() / counts.sum()),
        "length_quantiles": histogram_quantiles(length_counts), "length_max": int(lengths[-1]),
    }


def most_visited(mask: np.ndarray, visits: np.ndarray) -> np.ndarray:
    """Up to MAX_EXAMPLES indices where ``mask`` holds, the most visited first (lowest index on ties)."""
    candidates = np.flatnonzero(mask)
    order = np.lexsort((candidates, -visits[candidates]))
    return candidates[order[:MAX_EXAMPLES]]


def has_table_states(state_space: StateSpace) -> bool:
    """Whether the logs' states are table states (False for :data:`NO_TABLE_STATE`, feature-vector logs)."""
    return state_space != NO_TABLE_STATE


def support_action_mass(data: OffPolicyBatch) -> np.ndarray | None:
    """The sums of the target's probabilities at the logged steps: the batch's ``target_action_mass`` (a target
    function), else from the probabilities a Q fitted on the logs keeps, else None."""
    if data.target_action_mass is not None:
        return data.target_action_mass
    if data.step_observations is not None:
        return target_action_mass(data.step_observations.probs)
    return None


def support_summary(target_probs: np.ndarray | None, count: np.ndarray, logp_min: np.ndarray,
                    state_space: StateSpace, thresholds: DiagnosticThresholds,
                    action_mass: np.ndarray | None = None) -> dict:
    """The support fields of :class:`Diagnostics`: :func:`state_support_summary` with a target policy table
    (``target_probs``, ``[n_states, n_actions]``), else :func:`action_support_summary` with the sums of the
    target's probabilities at the logged steps (``action_mass``, :func:`~mcrl.ope._data.target_action_mass`), else
    every field None. ``count`` and ``logp_min`` are ``[n_states, n_actions]``."""
    if target_probs is not None:
        return state_support_summary(target_probs, count, logp_min, state_space, thresholds)
    if action_mass is not None:
        return action_support_summary(action_mass, count.sum(axis=0) > 0, int(count.sum()))
    return {"support_checked": False, "support_check": None, "support_unlogged_actions": None,
            "support_violation_mass": None, "support_violation_step_share": None, "support_violation_states": None,
            "support_violation_states_certain": None, "support_violation_states_uncertain": None,
            "support_violation_examples": ()}


def state_support_summary(target_probs: np.ndarray, count: np.ndarray, logp_min: np.ndarray,
                          state_space: StateSpace, thresholds: DiagnosticThresholds) -> dict:
    """The ``"states"`` support check: visited states where the target puts probability on actions never logged
    there.

    A state's unlogged actions certainly have ``b(a | s) = 0`` (for one stationary behaviour policy) when the
    smallest logged probabilities of its logged actions already sum to ``1 - probability_sum_tolerance`` or more.
    Every array is ``[n_states, n_actions]``.
    """
    logged = count > 0
    visits = count.sum(axis=1)
    unlogged_mass = np.where(logged, 0.0, target_probs).sum(axis=1)
    logged_behavior_mass = np.where(logged, np.exp(logp_min), 0.0).sum(axis=1)
    violating = (visits > 0) & (unlogged_mass > 0.0)
    certain = violating & (logged_behavior_mass >= 1.0 - thresholds.probability_sum_tolerance)
    examples = tuple(
        {"state": state_space.to_json(int(s)), "visits": int(visits[s]),
         "unlogged_actions": np.flatnonzero(~logged[s] & (target_probs[s] > 0)).tolist(),
         "target_mass": float(unlogged_mass[s]), "logged_behavior_mass": float(logged_behavior_mass[s]),
         "certain": bool(certain[s])}
        for s in most_visited(violating, visits)
    )
    return {
        "support_checked": True, "support_check": "states",
        "support_unlogged_actions": tuple(np.flatnonzero(~logged.any(axis=0)).tolist()),
        "support_violation_mass": float((visits * np.where(violating, unlogged_mass, 0.0)).sum() / visits.sum()),
        "support_violation_step_share": float(visits[unlogged_mass > SUPPORT_STEP_MASS].sum() / visits.sum()),
        "support_violation_states": int(violating.sum()), "support_violation_states_certain": int(certain.sum()),
        "support_violation_states_uncertain": int((violating & ~certain).sum()),
        "support_violation_examples": examples,
    }


def action_support_summary(action_mass: np.ndarray, logged_actions: np.ndarray, n_steps: int) -> dict:
    """The ``"actions"`` support check, which needs no states: the target's mass on the actions never logged
    anywhere in the log, from the sums of its probabilities at the logged steps (kept block by block, so the check
    costs ``2 n_actions`` numbers, not a row per step).

    Args:
        action_mass: float64 ``[2, n_actions]``, :func:`~mcrl.ope._data.target_action_mass` of the logged steps:
            ``sum_t pi(a | S_t)`` and the steps where ``pi(a | S_t) > SUPPORT_STEP_MASS``.
        logged_actions: bool ``[n_actions]``, whether each action occurs in the log.
        n_steps: the logged steps.

    Returns:
        The support fields of :class:`Diagnostics`: ``support_violation_mass`` is ``(1/n) sum_t sum_{a unlogged}
        pi(a | S_t)``, ``support_violation_step_share`` the largest share of the steps on which one unlogged
        action gets more than SUPPORT_STEP_MASS (at least that share of steps put more than it on unlogged
        actions); ``support_violation_examples`` are the unlogged actions the target gives mass, the most mass
        first (``action``, ``target_mass`` averaged over the steps, ``step_share``); the per-state fields are None.
    """
    action_mass = np.asarray(action_mass, dtype=np.float64)
    if action_mass.shape != (2, len(logged_actions)):
        raise McrlInputError(f"the target's action mass has shape {action_mass.shape}, not [2, {len(logged_actions)}] "
                             "(one column per action)")
    unlogged = np.flatnonzero(~logged_actions)
    steps = max(n_steps, 1)
    action_mean, action_share = action_mass[0, unlogged] / steps, action_mass[1, unlogged] / steps
    order = np.lexsort((unlogged, -action_mean))
    examples = tuple({"action": int(unlogged[j]), "target_mass": float(action_mean[j]),
                      "step_share": float(action_share[j])}
                     for j in order[:MAX_EXAMPLES] if action_mean[j] > 0.0)
    return {
        "support_checked": True, "support_check": "actions", "support_unlogged_actions": tuple(unlogged.tolist()),
        "support_violation_mass": float(action_mean.sum()),
        "support_violation_step_share": float(action_share.max()) if len(unlogged) else 0.0,
        "support_violation_states": None, "support_violation_states_certain": None,
        "support_violation_states_uncertain": None, "support_violation_examples": examples,
    }


def probability_checks(count: np.ndarray, logp_min: np.ndarray, logp_max: np.ndarray, state_space: StateSpace,
                       thresholds: DiagnosticThresholds) -> dict:
    """Logged behaviour probabilities that vary per pair, and per-state sums impossible for one stationary policy.

    A state's sum is inconsistent if the smallest logged probabilities of its logged actions sum to more than
    ``1 + tol``, or if every action was logged and the largest logged probabilities sum to less than ``1 - tol``.
    Arrays are ``[n_states, n_actions]``. Without table states (:func:`has_table_states`) the varying-probability
    check is not made (``varying_behavior_prob_checked`` False, its counts None): one pair then pools every
    observation. The sums stay valid there: pooled minima sum to at most 1 and pooled maxima to at least 1.
    """
    logged = count > 0
    b_min = np.where(logged, np.exp(logp_min), 0.0)
    b_max = np.where(logged, np.exp(logp_max), 0.0)
    spread = b_max - b_min
    checked = has_table_states(state_space)
    varying = (spread > thresholds.behavior_prob_spread) & checked
    pair_visits = count.ravel()
    n_actions = count.shape[1]
    varying_examples = tuple(
        {"state": state_space.to_json(int(p // n_actions)), "action": int(p % n_actions), "visits": int(pair_visits[p]),
         "min_prob": float(b_min.flat[p]), "max_prob": float(b_max.flat[p])}
        for p in most_visited(varying.ravel(), pair_visits)
    )
    tol = thresholds.probability_sum_tolerance
    visits = count.sum(axis=1)
    all_logged = logged.all(axis=1)
    sum_min, sum_max = b_min.sum(axis=1), b_max.sum(axis=1)
    excess = np.where(visits > 0, sum_min - 1.0, -np.inf)
    shortfall = np.where(all_logged, 1.0 - sum_max, -np.inf)
    inconsistent = (excess > tol) | (shortfall > tol)
    sum_examples = tuple(
        {"state": state_space.to_json(int(s)), "visits": int(visits[s]), "all_actions_logged": bool(all_logged[s]),
         "min_prob_sum": float(sum_min[s]), "max_prob_sum": float(sum_max[s])}
        for s in most_visited(inconsistent, visits)
    )
    return {
        "n_logged_pairs": int(logged.sum()), "min_behavior_prob": float(np.exp(logp_min.min())),
        "varying_behavior_prob_checked": checked,
        "varying_behavior_prob_pairs": int(varying.sum()) if checked else None,
        "max_behavior_prob_spread": float(spread.max()) if checked else None,
        "varying_behavior_prob_examples": varying_examples,
        "inconsistent_prob_sum_states": int(inconsistent.sum()),
        "max_prob_sum_error": max(float(np.maximum(excess, shortfall).max()), 0.0),
        "inconsistent_prob_sum_examples": sum_examples,
    }


def exp_text(log_x: float) -> str:
    """``exp(log_x)`` for a message, written as ``e^...`` where it would overflow."""
    return f"{math.exp(log_x):.3g}" if log_x < 700 else f"e^{log_x:.6g}"


def warning(code: str, message: str, value, threshold) -> dict:
    """One warning as a JSON-ready dict."""
    return json_ready({"code": code, "message": message, "value": value, "threshold": threshold})


def warnings_of(d: dict, t: DiagnosticThresholds) -> tuple[dict, ...]:
    """The warnings the diagnostic fields ``d`` raise under thresholds ``t``.

    Each fires when its ``value`` passes its ``threshold``: below a ``*_min`` or ``small_behavior_prob``, above
    anything else.
    """
    n = d["n_episodes"]
    out = []
    if below(d["ess"], t.ess_min):
        message = f"Kish effective sample size {d['ess']:.3g} is below {t.ess_min:g} episodes"
        out.append(warning("low_ess", message, d["ess"], t.ess_min))
    if below(d["ess_fraction"], t.ess_fraction_min):
        message = (f"Kish effective sample size is {100 * d['ess_fraction']:.3g}% of the {n} episodes, "
                   f"below {100 * t.ess_fraction_min:g}%")
        out.append(warning("low_ess_fraction", message, d["ess_fraction"], t.ess_fraction_min))
    if above(d["max_weight"], t.max_weight_share):
        message = (f"one episode holds {100 * d['max_weight']:.3g}% of the total weight, "
                   f"more than {100 * t.max_weight_share:g}%")
        out.append(warning("dominant_episode", message, d["max_weight"], t.max_weight_share))
    if d["zero_weight_share"] > t.zero_weight_share:
        message = (f"{d['zero_weight_episodes']} of {n} episodes have weight 0 (a logged action the target never "
                   f"takes), more than {100 * t.zero_weight_share:g}%")
        out.append(warning("many_zero_weights", message, d["zero_weight_share"], t.zero_weight_share))
    step = d["ess_t_collapse_step"]
    if step is not None:
        relevance = log_relevance(d["log_target_survival_t"][: step + 1], d["gamma"])[step]
        message = (f"at step t={step} (gamma^t S_t = {exp_text(relevance)}) the per-decision ESS "
                   f"{d['ess_t'][step]:.3g} is below {100 * t.ess_t_fraction_min:g}% of the {n} episodes")
        out.append(warning("ess_t_collapse", message, d["ess_t"][step] / n, t.ess_t_fraction_min))
    if d["support_check"] == "states" and d["support_violation_states_certain"] > t.support_violations_max:
        message = (f"in {d['support_violation_states_certain']} visited states the target puts probability on "
                   f"actions outside the behaviour's support (never logged there, and the logged actions' "
                   f"probabilities sum to 1; {d['support_violation_states_uncertain']} more states have unlogged "
                   f"actions that may only not have been drawn yet; "
                   f"{100 * d['support_violation_mass']:.3g}% of the target's mass per logged step is on unlogged "
                   "actions)")
        out.append(warning("support_violation", message, d["support_violation_states_certain"],
                           t.support_violations_max))
    if d["support_check"] == "actions" and d["support_violation_mass"] > t.unlogged_action_mass_max:
        listed = ", ".join(str(example["action"]) for example in d["support_violation_examples"])
        n_unlogged = len(d["support_unlogged_actions"])
        if n_unlogged > len(d["support_violation_examples"]):
            listed += f"; {n_unlogged} actions are never logged"
        message = (f"the target puts {100 * d['support_violation_mass']:.3g}% of its probability on actions the log "
                   f"never contains ({listed}): the estimates cannot see their rewards "
                   f"(mean over the {d['n_steps']:,} logged steps; on {100 * d['support_violation_step_share']:.3g}% "
                   f"of them one such action gets more than {SUPPORT_STEP_MASS:g})")
        out.append(warning("unlogged_actions", message, d["support_violation_mass"], t.unlogged_action_mass_max))
    if d["min_behavior_prob_target_positive"] < t.small_behavior_prob:
        message = (f"{d['small_behavior_prob_steps_target_positive']} steps have a behaviour probability below "
                   f"{t.small_behavior_prob:g} for an action the target takes (per-step ratios up to "
                   f"{exp_text(d['max_log_step_ratio'])})")
        out.append(warning("small_behavior_prob", message, d["min_behavior_prob_target_positive"],
                           t.small_behavior_prob))
    if d["varying_behavior_prob_checked"] and d["max_behavior_prob_spread"] > t.behavior_prob_spread:
        message = (f"{d['varying_behavior_prob_pairs']} state-action pairs are logged with probabilities up to "
                   f"{d['max_behavior_prob_spread']:.3g} apart: several behaviour policies or a non-stationary logger")
        out.append(warning("varying_behavior_prob", message, d["max_behavior_prob_spread"], t.behavior_prob_spread))
    if d["max_prob_sum_error"] > t.probability_sum_tolerance:
        message = (f"in {d['inconsistent_prob_sum_states']} states the logged behaviour probabilities sum to more "
                   "than 1 (or, all actions logged, to less than 1): no single stationary policy logged them")
        out.append(warning("inconsistent_behavior_probs", message, d["max_prob_sum_error"],
                           t.probability_sum_tolerance))
    return tuple(out)


# ---------------------------------------------------------------------------------------------------------------


def diagnose(data: OffPolicyBatch, *, gamma: float = 1.0, clip: float | None = None, truncate: float | None = None,
             thresholds: DiagnosticThresholds = DiagnosticThresholds()) -> Diagnostics:
    """Diagnostics of ``data`` for importance sampling (see the module docstring).

    Args:
        data: the logs and the target's log-probabilities.
        gamma: the discount in ``[0, 1]``; steps with ``gamma^t S_t`` below ``thresholds.ess_t_relevance_min``
            are not checked for ESS collapse.
        clip: if given (``> 0``), every per-step ratio is replaced by ``min(rho_t, clip)`` before weights are formed.
        truncate: if given (``> 0``), the per-decision and episode weights are capped: ``w_t = min(rho_{0:t},
            truncate)``. Both as in the estimators, so the diagnostics describe the weights they use.
        thresholds: when diagnostics become warnings.
    """
    episodes = data.episodes
    if episodes.n_episodes == 0:
        raise McrlInputError("no episodes to diagnose")
    gamma = check_gamma(gamma)
    log_clip, log_cap = check_threshold(clip, "clip"), check_threshold(truncate, "truncate")
    n = episodes.n_episodes
    log_small = math.log(thresholds.small_behavior_prob) if thresholds.small_behavior_prob > 0 else -math.inf
    (log_w, log_sum_t, log_sum_sq_t, log_sum_w, log_sum_sq_w, length_counts, n_terminated, n_truncated, n_clipped,
     n_capped, max_log_rho) = episode_pass_kernel(data.log_ratio, episodes.offsets, episodes.terminated,
                                                  episodes.truncated, log_clip, log_cap)
    count, logp_min, logp_max, n_small, n_small_target_positive, min_logp_target_positive = behavior_pairs_kernel(
        episodes.state, episodes.action, episodes.behavior_logp, data.log_ratio, episodes.state_space.n,
        episodes.n_actions, log_small)
    shape = (episodes.state_space.n, episodes.n_actions)
    count, logp_min, logp_max = count.reshape(shape), logp_min.reshape(shape), logp_max.reshape(shape)

    ess_t = kish_ess(log_sum_t, log_sum_sq_t)
    log_target_survival_t = log_sum_t - math.log(n)
    d = {
        "n_episodes": n, "n_steps": episodes.n_steps, "gamma": float(gamma),
        "clip": None if clip is None else float(clip), "truncate": None if truncate is None else float(truncate),
        **weight_summary(log_w, log_sum_w, log_sum_sq_w),
        "clipped_steps": int(n_clipped), "capped_episodes": int(n_capped), "max_log_step_ratio": float(max_log_rho),
        "ess_t": ess_t, "n_running_t": running_counts(length_counts), "log_target_survival_t": log_target_survival_t,
        "ess_t_collapse_step": ess_collapse_step(ess_t, log_relevance(log_target_survival_t, gamma), n, thresholds),
        **length_summary(length_counts), "n_terminated": int(n_terminated), "n_truncated": int(n_truncated),
        **support_summary(data.target_probs, count, logp_min, episodes.state_space, thresholds,
                          support_action_mass(data)),
        "small_behavior_prob_steps": int(n_small),
        "small_behavior_prob_steps_target_positive": int(n_small_target_positive),
        "min_behavior_prob_target_positive": math.exp(min_logp_target_positive)
        if min_logp_target_positive < math.inf else math.nan,
        **probability_checks(count, logp_min, logp_max, episodes.state_space, thresholds),
    }
    return Diagnostics(**d, thresholds=thresholds, warnings=warnings_of(d, thresholds))
