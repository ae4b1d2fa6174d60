"""Comparing two policies on common random numbers: the paired difference of their start values.

Episode ``i`` of policy A and episode ``i`` of policy B are driven by the same environment uniforms (row ``i`` of one
matrix; see :mod:`mcrl.variance._episodes`) and, past the row, by identically seeded generators: the same deal, the
same next card while the two play alike. The difference ``D_i = G_i^A - G_i^B`` has variance
``Var G^A + Var G^B - 2 Cov(G^A, G^B)``, smaller than with independent streams whenever the returns are positively
correlated (Glasserman 2004, section 4.2; Law 2015, section 11.2). Each episode is still a plain one of its policy, so
the difference of means is unbiased; its standard error is ``sd(D) / sqrt(n)``. Synchronisation is by draw number:
once the two policies act differently, their later draws serve different purposes and the coupling loosens.

The variance reduction factor compares with independent streams on the same budget (``n`` episodes per policy):
``VRF = (se_A^2 + se_B^2) / se_D^2``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mcrl._core.checks import check_gamma, check_positive_int
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import DEFAULT_STREAMS, SeedLike, as_seed_sequence
from mcrl._core.stats import standardised_squares, t_interval, variance_degrees_of_freedom, variance_ratio_interval
from mcrl._core.threads import run_blocks, split_evenly
from mcrl.envs._base import Environment, check_max_steps, check_policy_fits
from mcrl.policies._tabular import TabularPolicy
from mcrl.variance._episodes import check_uniform_env, simulate_uniform
from mcrl.variance._prediction import default_dimension
from mcrl.variance._uniforms import independent_uniforms


@dataclass(frozen=True, eq=False)
class PolicyComparison:
    """``v_A - v_B`` from the start distribution, with common random numbers or independent streams.

    Attributes:
        policies: the two names (A, B).
        crn: whether the reported difference used common random numbers.
        value_a, value_b, standard_error_a, standard_error_b: each policy's start value and standard error.
        difference, standard_error: ``v_A - v_B`` and its standard error (paired with CRN).
        correlation: the correlation of the paired returns (None without CRN: nothing is paired).
        independent_difference, independent_standard_error: the same budget on independent streams (None when
            not measured, and without CRN, where they are the difference itself).
        variance_reduction, variance_reduction_interval: ``independent se^2 / CRN se^2`` and its interval (None
            without CRN).
        n_episodes: episodes per policy; gamma, dimension: discount and uniforms given per episode.
        seconds: wall time.
    """

    policies: tuple[str, str]
    crn: bool
    value_a: float
    value_b: float
    standard_error_a: float
    standard_error_b: float
    difference: float
    standard_error: float
    correlation: float | None
    independent_difference: float | None
    independent_standard_error: float | None
    variance_reduction: float | None
    variance_reduction_interval: tuple[float, float] | None
    n_episodes: int
    gamma: float
    dimension: int
    seconds: float
    confidence_level: float = 0.95
    n_truncated: int = 0
    """Episodes cut at the step limit, over every run of both policies (their returns are partial)."""

    def confidence_interval(self, confidence_level: float = 0.95) -> tuple[float, float]:
        """Student t interval of the difference ``v_A - v_B``, ``n - 1`` degrees of freedom for its ``n`` episode
        pairs (with CRN) or episodes per policy (normal from about 30 on; with 2 episodes, 12.7 standard errors)."""
        return t_interval(self.difference, self.standard_error, self.n_episodes, confidence_level)

    def to_dict(self) -> dict:
        low, high = self.confidence_interval(self.confidence_level)
        return json_ready({
            "policies": self.policies, "crn": self.crn, "value_a": self.value_a, "value_b": self.value_b,
            "standard_error_a": self.standard_error_a, "standard_error_b": self.standard_error_b,
            "difference": self.difference, "standard_error": self.standard_error,
            "ci": [low, high], "confidence_level": self.confidence_level,
            "correlation": self.correlation,
            "independent_difference": self.independent_difference,
            "independent_standard_error": self.independent_standard_error,
            "variance_reduction": self.variance_reduction,
            "variance_reduction_interval": self.variance_reduction_interval,
            "variance_reduction_interval_method": "F(nu_independent, nu_crn) of se_independent^2 / se_crn^2" if self.crn
            else None,
            "n_episodes": self.n_episodes, "n_truncated": self.n_truncated, "gamma": self.gamma,
            "dimension": self.dimension, "seconds": self.seconds,
        })


def start_returns_of(env, policy, seqs, counts, d_env, max_steps, gamma, threads) -> tuple[np.ndarray, int]:
    """``(G_0 [n], episodes cut at the step limit)`` of episodes of ``policy``, block ``b`` driven by uniforms and
    generators from ``seqs[b]`` (so two policies given the same ``seqs`` share their random numbers).

    The env's uniforms and the policy's come from streams of their own, so the env's are the same whether or not
    the policy draws any (a deterministic policy draws none): one stream for both would give a stochastic
    policy's episode ``i`` the env uniforms of a deterministic one's episode ``2 i``, and no common numbers."""

    def block(job):
        seq, count = job
        uniform_seq, env_seq, policy_seq, policy_uniform_seq = as_seed_sequence(seq).spawn(4)  # both policies alike
        u_env = independent_uniforms(np.random.Generator(np.random.PCG64(uniform_seq)), count, d_env)
        u_policy = np.empty((count, 0)) if policy.is_deterministic else independent_uniforms(
            np.random.Generator(np.random.PCG64(policy_uniform_seq)), count, d_env)
        episodes = simulate_uniform(env, policy, u_env, u_policy, np.random.Generator(np.random.PCG64(env_seq)),
                                    np.random.Generator(np.random.PCG64(policy_seq)), max_steps)
        policy.require_defined(episodes.obs, f" (visited while simulating {env.id})")
        return episodes.start_returns(gamma), episodes.n_truncated

    parts = run_blocks(block, [(s, c) for s, c in zip(seqs, counts, strict=True) if c > 0], threads)
    return np.concatenate([returns for returns, _ in parts]), sum(cut for _, cut in parts)


def crn_factor_interval(a: np.ndarray, b: np.ndarray, d: np.ndarray, confidence_level: float
                        ) -> tuple[float, float, float]:
    """``(VRF, low, high)`` of ``(se_a^2 + se_b^2) / se_d^2`` (independent samples ``a``, ``b``; the CRN
    differences ``d``, from other runs, so independent of both): ``F(nu_num, nu_d)``'s interval, each sample's
    variance a scaled chi-square with :func:`~mcrl._core.stats.variance_degrees_of_freedom` (Satterthwaite's, at
    most ``n - 1``) and the numerator's two by Satterthwaite's rule for a sum. With 2 episodes per policy the delta
    method gave the factor no width at all."""
    n_a, n_b, n_d = len(a), len(b), len(d)
    va, vb, vd = np.var(a, ddof=1), np.var(b, ddof=1), np.var(d, ddof=1)
    numerator, denominator = va / n_a + vb / n_b, vd / n_d
    if denominator == 0.0:
        return float("inf"), float("inf"), float("inf")
    vrf = float(numerator / denominator)
    if numerator == 0.0:
        return 0.0, 0.0, 0.0
    nu_a, nu_b, nu_d = (variance_degrees_of_freedom(standardised_squares(x)) for x in (a, b, d))
    nu_num = numerator ** 2 / ((va / n_a) ** 2 / nu_a + (vb / n_b) ** 2 / nu_b)
    return (vrf, *variance_ratio_interval(vrf, nu_num, nu_d, confidence_level))


def compare_policies(env: Environment, policy_a: TabularPolicy, policy_b: TabularPolicy, n_episodes: int, *,
                     crn: bool = True, measure_reduction: bool = True, gamma: float = 1.0, seed: SeedLike = 0,
                     max_steps: int | None = None, dimension: int | None = None, n_streams: int = DEFAULT_STREAMS,
                     threads: int | None = None, confidence_level: float = 0.95) -> PolicyComparison:
    """Estimate ``v_A - v_B`` (start values) from ``n_episodes`` of each policy.

    With ``crn`` both policies share their random numbers episode by episode (module docstring); with
    ``measure_reduction`` an independent-streams comparison on the same budget is run too and the VRF reported.
    ``dimension``: uniforms per episode shared by row (default as for prediction); ``seed``: the run's seed.

    Args:
        env: an :class:`~mcrl.envs.Environment` whose compiled simulator uniforms can drive (Blackjack or a tabular
            model, stationary); McrlInputError otherwise.
        policy_a: a :class:`~mcrl.TabularPolicy` over ``env``'s states and actions.
        policy_b: likewise; the difference is ``v_A - v_B``.
        n_episodes: episodes per policy in each comparison, an integer >= 2.
        crn: whether both policies play the same random numbers (False: independent streams).
        measure_reduction: with ``crn``, also run the independent comparison (twice the episodes again) and report
            the VRF with its interval; ignored without ``crn``.
        gamma: discount in ``[0, 1]``.
        seed: an int >= 0, a SeedSequence, or None (OS entropy).
        max_steps: the step limit per episode, an integer >= 1; None for the env's.
        dimension: an integer >= 1, or None for :func:`default_dimension`.
        n_streams: the blocks the episodes are split into (default 8, at most ``n_episodes``; an integer >= 1).
        threads: threads the blocks run on, or None for the default.
        confidence_level: the level of the VRF's interval, in (0, 1) (default 0.95).

    Returns:
        A :class:`PolicyComparison`: both start values with their standard errors, the difference and its standard
        error, and with ``crn`` the correlation of the paired returns (and, measured, the independent difference and
        the VRF).
    """
    n_episodes = check_positive_int(n_episodes, "episodes")
    gamma = check_gamma(gamma)
    for policy in (policy_a, policy_b):
        check_policy_fits(policy, env)
    check_uniform_env(env)
    max_steps = check_max_steps(max_steps, env)
    d_env = default_dimension(env) if dimension is None else check_positive_int(dimension, "dimension")
    if n_episodes < 2:
        raise McrlInputError("comparing policies needs at least 2 episodes per policy")
    start_numba()
    start = time.perf_counter()
    shared_seq, a_seq, b_seq = as_seed_sequence(seed).spawn(3)
    n_blocks = min(check_positive_int(n_streams, "n_streams"), n_episodes)
    counts = split_evenly(n_episodes, n_blocks)

    shared_blocks, a_blocks, b_blocks = (seq.spawn(n_blocks) for seq in (shared_seq, a_seq, b_seq))

    n_truncated = 0

    def run(policy: TabularPolicy, blocks: list[np.random.SeedSequence]) -> np.ndarray:
        nonlocal n_truncated
        returns, cut = start_returns_of(env, policy, blocks, counts, d_env, max_steps, gamma, threads)
        n_truncated += cut
        return returns

    independent = None
    if not crn or measure_reduction:
        independent = (run(policy_a, a_blocks), run(policy_b, b_blocks))
    if crn:
        g_a, g_b = run(policy_a, shared_blocks), run(policy_b, shared_blocks)
    else:
        g_a, g_b = independent
    se_a, se_b = (float(np.std(g, ddof=1) / np.sqrt(n_episodes)) for g in (g_a, g_b))
    if crn:
        d = g_a - g_b
        se = float(np.std(d, ddof=1) / np.sqrt(n_episodes))
        with np.errstate(invalid="ignore", divide="ignore"):
            correlation = float(np.corrcoef(g_a, g_b)[0, 1]) if se_a > 0 and se_b > 0 else float("nan")
    else:
        se, correlation = float(np.hypot(se_a, se_b)), None
    ind_diff = ind_se = vrf = interval = None
    if independent is not None and crn:
        ia, ib = independent
        ind_diff = float(ia.mean() - ib.mean())
        ind_se = float(np.hypot(np.std(ia, ddof=1), np.std(ib, ddof=1)) / np.sqrt(n_episodes))
        vrf, low, high = crn_factor_interval(ia, ib, g_a - g_b, confidence_level)
        interval = (low, high)
    return PolicyComparison(
        (policy_a.name, policy_b.name), crn, float(g_a.mean()), float(g_b.mean()), se_a, se_b,
        float(g_a.mean() - g_b.mean()), se, correlation, ind_diff, ind_se, vrf, interval, n_episodes, gamma, d_env,
        time.perf_counter() - start, confidence_level, n_truncated)
