"""Monte Carlo prediction with variance reduction, measured against plain Monte Carlo on the same episode budget.

Methods (see docs/variance-reduction.md):

* ``none``: plain first-visit Monte Carlo (episodes from the generators, as :func:`mcrl.simulate` plays them);
* ``antithetic``: episode pairs driven by ``u`` and ``1 - u`` (:mod:`mcrl.variance._uniforms`);
* ``qmc``: ``R`` independent scramblings of a Sobol sequence, ``n / R`` episodes each (randomised QMC);
* ``baseline``: the start-state baseline with its known mean and a cross-fitted optimal coefficient;
* ``td``: the TD-error (martingale) control variate with ``V`` learned on the other half (or given)
  (:mod:`mcrl.variance._control_variates`).

The VRF of antithetic and QMC compares with a plain run on independent streams of the same seed; the control
variates post-process plain episodes, so they compare with the plain estimate of the *same* episodes (paired).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mcrl._core.checks import check_gamma, check_optional_positive_int, check_positive_int
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import DEFAULT_STREAMS, SeedLike, as_seed_sequence
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import check_confidence_level, mean_and_standard_error, t_quantile, variance_reduction_factor
from mcrl._core.threads import run_blocks, split_evenly
from mcrl.envs._base import Environment, check_max_steps, check_policy_fits
from mcrl.envs._blackjack import BlackjackParams
from mcrl.policies._tabular import TabularPolicy
from mcrl.variance import _control_variates as cv
from mcrl.variance._episodes import UniformEpisodes, check_uniform_env, concatenate_episodes, simulate_uniform
from mcrl.variance._estimates import clustered_ratio, median_ratio, unit_means
from mcrl.variance._uniforms import antithetic_uniforms, independent_uniforms, sobol_uniforms

METHODS = ("none", "antithetic", "qmc", "baseline", "td")
DEFAULT_REPLICATIONS = 32
"""Scramblings of randomised QMC: its standard error has ``R - 1`` degrees of freedom."""
BLACKJACK_DIMENSION = 12
"""Uniforms per Blackjack episode: the deal, the player's hits and the dealer's cards, for most episodes (stick20
plays at most 17 steps, soft hands falling back to hard totals, but rarely past 10; past the row an episode draws
from its generators, which keeps it unbiased and only loses the pairing or the low discrepancy)."""
TABULAR_DIMENSION = 32
UNBIASED_BY = {
    "none": "plain Monte Carlo",
    "antithetic": "each episode of a pair is driven by uniforms (u or 1 - u), so it is distributed as a plain one",
    "qmc": "each scrambled Sobol point is uniform on [0, 1)^d, so each episode is distributed as a plain one",
    "baseline": "control b(S_0) with its exact mean under the start distribution; baseline and coefficient fitted on "
                "the other half of the episodes (2-fold cross-fitting)",
    "td": "martingale differences R + gamma V(S') - E[R + gamma V(S') | S, A] have mean 0 for any fixed V; V learned "
          "on the other half of the episodes (2-fold cross-fitting) or given",
}


@dataclass(frozen=True, eq=False)
class VarianceReducedPrediction:
    """A variance-reduced estimate of ``v_pi`` and how much it reduced the variance of plain Monte Carlo.

    Attributes:
        method: one of ``METHODS``.
        start_value, start_standard_error: the estimate of the expected return from the start distribution.
        values, standard_error, visits: first-visit per-state estimates over observations (``[n_states]``, NaN
            where never visited) and their standard errors clustered by unit.
        plain_start_value, plain_start_standard_error, plain_values, plain_standard_error: plain Monte Carlo on
            the same budget (the same episodes when ``paired``).
        variance_reduction: ``VRF = plain se^2 / method se^2`` of the start value (None for ``none``, NaN when the
            method's standard error is not known: see ``notes``).
        variance_reduction_interval: its ``(low, high)`` at ``confidence_level``: the F interval of two
            independent samples (antithetic, QMC) or the delta method on log VRF for paired ones (baseline, td),
            the latter *given the V and the folds of this run* (:data:`PAIRED_INTERVAL_NOTE`).
        per_state_variance_reduction: the median over states of the per-state VRF (None if undefined).
        n_episodes: episodes of the method (and of the plain run); n_units: independent units; unit: their kind.
        paired: the plain comparison used the same episodes.
        gamma, dimension: discount; uniforms given per episode (past them episodes use generators).
        unbiased_by: why the estimate is unbiased.
        n_steps, n_truncated: of the method's episodes; seconds, plain_seconds: wall times.
        state_space: the observation space.
        notes: facts about this run that qualify its standard errors and intervals.
    """

    method: str
    start_value: float
    start_standard_error: float
    values: np.ndarray
    standard_error: np.ndarray
    visits: np.ndarray
    plain_start_value: float
    plain_start_standard_error: float
    plain_values: np.ndarray
    plain_standard_error: np.ndarray
    variance_reduction: float | None
    variance_reduction_interval: tuple[float, float] | None
    per_state_variance_reduction: float | None
    n_episodes: int
    n_units: int
    unit: str
    paired: bool
    gamma: float
    dimension: int
    unbiased_by: str
    n_steps: int
    n_truncated: int
    seconds: float
    plain_seconds: float
    state_space: StateSpace
    confidence_level: float = 0.95
    notes: tuple[str, ...] = ()

    def confidence_interval(self, confidence_level: float = 0.95) -> tuple[float, float]:
        """Student t interval of the start value, ``start_value -/+ t * start_standard_error`` with ``n_units - 1``
        degrees of freedom: the standard error is the spread of that many independent units (episodes, antithetic
        pairs, or QMC's ``R`` scramblings, where ``R = 2`` gives ``t = 12.7``, not 1.96)."""
        t = self.units_t(confidence_level)
        return self.start_value - t * self.start_standard_error, self.start_value + t * self.start_standard_error

    def units_t(self, confidence_level: float) -> float:
        """Student t's quantile with ``n_units - 1`` degrees of freedom at ``confidence_level`` (NaN for one unit)."""
        return float(t_quantile(confidence_level, self.n_units - 1)) if self.n_units > 1 else float("nan")

    def state_confidence_interval(self, confidence_level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Student t intervals of the per-state values with ``n_units - 1`` degrees of freedom (a state's standard
        error is clustered over the units that visit it, at most ``n_units``: with QMC's ``R = 2`` a normal
        interval covered 70 % of the states)."""
        t = self.units_t(confidence_level)
        return self.values - t * self.standard_error, self.values + t * self.standard_error

    def to_dict(self) -> dict:
        """A JSON-ready summary (per-state arrays as lists, non-finite numbers as None)."""
        low, high = self.confidence_interval(self.confidence_level)
        return json_ready({
            "method": self.method, "start_value": self.start_value, "start_standard_error": self.start_standard_error,
            "start_ci": [low, high], "plain_start_value": self.plain_start_value,
            "plain_start_standard_error": self.plain_start_standard_error,
            "variance_reduction": self.variance_reduction,
            "variance_reduction_interval": self.variance_reduction_interval,
            "variance_reduction_interval_method": None if self.method == "none"
            else f"delta method on log(se_plain^2 / se_method^2), {PAIRED_INTERVAL_NOTE}" if self.paired
            else "F(nu_plain, nu_method) of se_plain^2 / se_method^2, Satterthwaite's nu (at most K - 1)",
            "confidence_level": self.confidence_level, "notes": self.notes,
            "per_state_variance_reduction_median": self.per_state_variance_reduction,
            "n_episodes": self.n_episodes, "n_units": self.n_units, "unit": self.unit, "paired": self.paired,
            "gamma": self.gamma, "dimension": self.dimension, "unbiased_by": self.unbiased_by,
            "n_steps": self.n_steps, "n_truncated": self.n_truncated, "seconds": self.seconds,
            "plain_seconds": self.plain_seconds,
            "values": self.values, "standard_error": self.standard_error, "visits": self.visits,
            "plain_values": self.plain_values, "plain_standard_error": self.plain_standard_error,
        })


PAIRED_INTERVAL_NOTE = (
    "given this run's V and folds: it leaves out how the VRF moves with them (Blackjack stick20, td, 200,000 "
    "episodes: the VRF spread across 16 seeds 7x as wide as the interval says)")
"""What the paired VRF interval of ``baseline`` and ``td`` is conditional on (docs/variance-reduction.md)."""


FEW_UNITS = 30
"""Up to this many units, unit means that agree while the returns vary (rare binary returns over QMC's ``R = 2``
replications: 76 of 400 FrozenLake seeds) leave the standard error unknown (NaN), not 0; from more, a spread of 0
stands (antithetic pairs that cancel exactly) and is noted as a bound."""


def equal_unit_means_note(n_units: int, unit: str) -> str:
    if n_units <= FEW_UNITS:
        return (f"all {n_units} {unit} means are equal though the returns vary: the standard error and the VRF are "
                "not known from so few (more units: --replications, --episodes)")
    return (f"all {n_units} {unit} means are equal though the returns vary: the method's variance is below what "
            f"{n_units} units resolve, so the standard error 0 and the VRF inf are bounds, not measurements")


def default_dimension(env: Environment) -> int:
    """Uniforms given per episode: ``BLACKJACK_DIMENSION`` for Blackjack, ``TABULAR_DIMENSION`` otherwise."""
    return BLACKJACK_DIMENSION if isinstance(env.kernel_params, BlackjackParams) else TABULAR_DIMENSION


def check_method(method: str) -> str:
    if method not in METHODS:
        raise McrlInputError(f"variance reduction (--variance-reduction) must be one of {', '.join(METHODS)}, got "
                             f"{method!r}")
    return method


# ---------------------------------------------------------------------------------------------------------------
# Blocks of episodes: each with its own SeedSequence child (uniforms, environment fallback, policy fallback)
# ---------------------------------------------------------------------------------------------------------------

def block_generators(seq: np.random.SeedSequence) -> tuple[np.random.SeedSequence, np.random.Generator,
                                                            np.random.Generator]:
    uniform_seq, env_seq, policy_seq = as_seed_sequence(seq).spawn(3)
    return uniform_seq, np.random.Generator(np.random.PCG64(env_seq)), np.random.Generator(np.random.PCG64(policy_seq))


def block_uniforms(kind: str, uniform_seq: np.random.SeedSequence, count: int, d: int) -> np.ndarray:
    """float64 ``[count, d]`` for a block of ``kind`` (``plain``: no given uniforms, all from the generators)."""
    if kind == "plain":
        return np.zeros((count, 0))
    if kind == "antithetic":
        return antithetic_uniforms(np.random.Generator(np.random.PCG64(uniform_seq)), count // 2, d)
    if kind == "qmc":
        return sobol_uniforms(uniform_seq, count, d)
    return independent_uniforms(np.random.Generator(np.random.PCG64(uniform_seq)), count, d)


def run_episode_blocks(env: Environment, policy: TabularPolicy, kind: str, seqs: list[np.random.SeedSequence],
                       counts: list[int], d_env: int, d_policy: int, max_steps: int, threads: int | None
                       ) -> UniformEpisodes:
    """The episodes of every block, in block order (the same for any thread count)."""

    def block(job: tuple[np.random.SeedSequence, int]) -> UniformEpisodes:
        seq, count = job
        uniform_seq, env_gen, policy_gen = block_generators(seq)
        u = block_uniforms(kind, uniform_seq, count, d_env + d_policy if kind != "plain" else 0)
        return simulate_uniform(env, policy, u[:, :d_env] if kind != "plain" else u, u[:, d_env:],
                                env_gen, policy_gen, max_steps)

    jobs = [(s, c) for s, c in zip(seqs, counts, strict=True) if c > 0]
    return concatenate_episodes(run_blocks(block, jobs, threads))


def plain_episodes(env, policy, seq, n_episodes, n_streams, max_steps, threads) -> UniformEpisodes:
    n_streams = max(1, min(n_streams, n_episodes))
    return run_episode_blocks(env, policy, "plain", seq.spawn(n_streams), split_evenly(n_episodes, n_streams), 0, 0,
                              max_steps, threads)


# ---------------------------------------------------------------------------------------------------------------
# Estimates from episodes
# ---------------------------------------------------------------------------------------------------------------

def per_state(episodes: UniformEpisodes, reward: np.ndarray, gamma: float, n_obs: int, unit_size: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-visit ``(values, standard_error, visits)`` over observations of the discounted returns of ``reward``,
    clustered by units of ``unit_size`` consecutive episodes."""
    episode, key, g = cv.first_visit_returns(episodes, episodes.obs, reward, gamma, n_obs)
    return clustered_ratio(episode // unit_size, key, g, n_obs)


def predict_variance_reduced(env: Environment, policy: TabularPolicy, n_episodes: int, *, method: str = "antithetic",
                             gamma: float = 1.0, seed: SeedLike = 0, max_steps: int | None = None,
                             dimension: int | None = None, replications: int | None = None,
                             value: np.ndarray | None = None, baseline: np.ndarray | None = None,
                             n_streams: int = DEFAULT_STREAMS, threads: int | None = None,
                             confidence_level: float = 0.95) -> VarianceReducedPrediction:
    """Estimate ``v_pi`` (start value and per state) with a variance-reduction ``method`` and measure its VRF.

    Args:
        env: Blackjack or a tabular environment (compiled); ``baseline`` and ``td`` also need its model.
        policy: the policy evaluated (episodes are on-policy).
        n_episodes: the budget; antithetic uses ``2 * (n // 2)`` episodes, QMC ``R * (n // R)``.
        method: one of ``METHODS``.
        gamma: discount in [0, 1].
        seed: the run's seed; the method, the plain comparison and the folds use separate children of it.
        max_steps: step limit (default the env's).
        dimension: uniforms given per episode for antithetic / QMC (default :func:`default_dimension`); a
            stochastic policy gets as many again for its own draws.
        replications: ``R``, the independent scramblings of QMC (>= 2; default ``DEFAULT_REPLICATIONS``).
        value: for ``td``, a fixed ``V`` over model states or observations (e.g. exact); None learns it.
        baseline: for ``baseline``, a fixed ``b`` over model states or observations; None learns ``V``.
        n_streams: blocks of plain / antithetic episodes (the result depends on it, not on ``threads``); QMC's
            blocks are its replications, so there it sets the plain comparison's only.
        threads: worker threads.
        confidence_level: of the start value's interval and the VRF's.

    Each of ``dimension``, ``replications``, ``value`` and ``baseline`` given to a method that does not use it is
    McrlInputError, as are ``n_streams`` and ``threads`` that are not positive integers.
    """
    method = check_method(method)
    unused = {"dimension": dimension is not None and method not in ("antithetic", "qmc"),
              "replications": replications is not None and method != "qmc",
              "value": value is not None and method != "td", "baseline": baseline is not None and method != "baseline"}
    for name, given in unused.items():
        if given:
            raise McrlInputError(f"{name} does not apply to method {method!r}")
    replications = DEFAULT_REPLICATIONS if replications is None else replications
    n_episodes = check_positive_int(n_episodes, "episodes")
    n_streams = check_positive_int(n_streams, "n_streams")
    threads = check_optional_positive_int(threads, "threads")
    gamma = check_gamma(gamma)
    check_policy_fits(policy, env)
    check_uniform_env(env)
    max_steps = check_max_steps(max_steps, env)
    d_env = default_dimension(env) if dimension is None else check_positive_int(dimension, "dimension")
    d_policy = 0 if policy.is_deterministic else d_env
    confidence_level = check_confidence_level(confidence_level)
    method_seq, plain_seq, fold_seq = as_seed_sequence(seed).spawn(3)
    n_obs = env.state_space.n
    start_numba()
    start = time.perf_counter()
    if method in ("none", "baseline", "td"):
        model = None if method == "none" else cv.require_model(env, method)
        episodes = plain_episodes(env, policy, method_seq, n_episodes, n_streams, max_steps, threads)
        plain_seconds = time.perf_counter() - start
        plain_terms = episodes.start_returns(gamma)
        plain_state = per_state(episodes, episodes.reward, gamma, n_obs, 1)
        fold = None if method == "none" else cv.random_folds(episodes.n_episodes,
                                                             np.random.Generator(np.random.PCG64(fold_seq)))
        reward = episodes.reward
        if method == "baseline":
            terms, _ = cv.baseline_terms(episodes, model, fold, gamma, baseline)
        elif method == "td":
            reward, terms = cv.td_terms(episodes, model, fold, gamma, value)
        else:
            terms = plain_terms
        method_state = plain_state if method != "td" else per_state(episodes, reward, gamma, n_obs, 1)
        unit_terms, unit_size, paired, unit = terms, 1, True, "episode"
        seconds = time.perf_counter() - start
    else:
        if method == "antithetic":
            n_pairs = n_episodes // 2
            if n_pairs < 2:
                raise McrlInputError(f"episodes {n_episodes}: antithetic variates need at least 4 (2 pairs)")
            n_blocks = max(1, min(n_streams, n_pairs))
            seqs, counts = method_seq.spawn(n_blocks), [2 * c for c in split_evenly(n_pairs, n_blocks)]
            unit_size, unit = 2, "antithetic pair"
        else:
            replications = check_positive_int(replications, "replications")
            if replications < 2 or n_episodes // replications < 1:
                raise McrlInputError(f"replications {replications} for episodes {n_episodes}: QMC needs at least 2 "
                                     "replications of at least 1 episode each")
            unit_size = n_episodes // replications
            seqs, counts, unit = method_seq.spawn(replications), [unit_size] * replications, "QMC replication"
        episodes = run_episode_blocks(env, policy, method, seqs, counts, d_env, d_policy, max_steps, threads)
        seconds = time.perf_counter() - start
        terms = episodes.start_returns(gamma)
        unit_terms = unit_means(terms, unit_size)
        method_state = per_state(episodes, episodes.reward, gamma, n_obs, unit_size)
        plain_start = time.perf_counter()
        plain = plain_episodes(env, policy, plain_seq, episodes.n_episodes, n_streams, max_steps, threads)
        plain_seconds = time.perf_counter() - plain_start
        plain_terms = plain.start_returns(gamma)
        plain_state = per_state(plain, plain.reward, gamma, n_obs, 1)
        paired = False
    value_mean, value_se = mean_and_standard_error(unit_terms)
    plain_mean, plain_se = mean_and_standard_error(plain_terms)
    notes: tuple[str, ...] = ()
    if method == "none":
        vrf, interval, per_state_vrf = None, None, None
    else:
        vrf, low, high = variance_reduction_factor(plain_terms, unit_terms, paired=paired,
                                                   confidence_level=confidence_level)
        interval = (low, high)
        per_state_vrf = median_ratio(plain_state[1] ** 2, method_state[1] ** 2)
        if value_se == 0.0 and np.ptp(terms) > 0.0:  # the returns vary, the unit means agree: see FEW_UNITS
            notes = (equal_unit_means_note(len(unit_terms), unit),)
            if len(unit_terms) <= FEW_UNITS:
                value_se, vrf, interval = float("nan"), float("nan"), (float("nan"), float("nan"))
    return VarianceReducedPrediction(
        method, value_mean, value_se, method_state[0], method_state[1], method_state[2], plain_mean, plain_se,
        plain_state[0], plain_state[1], vrf, interval, per_state_vrf, episodes.n_episodes, len(unit_terms), unit,
        paired, gamma, d_env if method in ("antithetic", "qmc") else 0, UNBIASED_BY[method], episodes.n_steps,
        episodes.n_truncated, seconds, plain_seconds, env.state_space, confidence_level, notes)

