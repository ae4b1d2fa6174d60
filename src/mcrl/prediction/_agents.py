"""Monte Carlo evaluation of a learned agent: its value from the env's start distribution, with an interval, and
the audit of its critic against Monte Carlo returns.

``v_pi(start) = E[G_0]``, estimated by the mean return of ``n`` independent episodes (each from a reset) with a
Student t interval ``mean -/+ t_{n-1} s / sqrt(n)``, next to the returns' quantiles, the episodes' lengths and the
share the env truncated: a truncated return is the return up to the cut, so when episodes are truncated the
estimate is the value of the time-limited task, not of the unlimited one (the notes say so).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import as_seed_sequence
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, check_confidence_level, t_interval, t_interval_of_mean
from mcrl.envs._agents import AGENT_BLOCK, DEFAULT_ENVS, AgentReturns, block_sizes, concatenated_returns, rollout_blocks

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


@dataclass(frozen=True, eq=False)
class AgentEvaluation:
    """The Monte Carlo value of an agent from the env's start distribution.

    Attributes:
        env_id, policy: what was evaluated.
        value, standard_error: the mean return and its standard error ``s / sqrt(n)``.
        confidence_level, interval: the Student t interval of the value.
        gamma: the discount of the returns.
        episodes: the rollout (returns, lengths, truncation flags).
        notes: what qualifies the estimate (truncation).
    """

    env_id: str
    policy: str
    value: float
    standard_error: float
    confidence_level: float
    interval: tuple[float, float]
    gamma: float
    episodes: AgentReturns
    notes: tuple[str, ...]
    interval_method: str = "t"

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """``(low, high)`` of the start value at ``confidence_level``: :attr:`interval` at its own level, else the
        Student t interval ``value -/+ t_{n-1} standard_error`` of the same episodes (NaN below 2 episodes);
        McrlInputError for a ``--precision`` run's interval (confidence sequence, two-stage), which is not
        recomputed from the standard error: evaluate again at that level."""
        if check_confidence_level(confidence_level) == self.confidence_level:
            return self.interval
        if self.interval_method != "t":
            raise McrlInputError(f"the {self.interval_method} interval was computed at confidence "
                                 f"{self.confidence_level}; evaluate again with confidence_level={confidence_level}")
        return t_interval(self.value, self.standard_error, len(self.episodes.returns), confidence_level)

    def to_dict(self) -> dict:
        e = self.episodes
        lengths = e.lengths
        return {
            "env": self.env_id, "policy": self.policy, "gamma": self.gamma,
            "start_value": {"value": self.value, "standard_error": self.standard_error,
                            "ci": list(self.interval), "confidence_level": self.confidence_level,
                            "ci_method": self.interval_method},
            "returns": {"mean": self.value, "std": float(np.std(e.returns, ddof=1)) if len(e.returns) > 1 else None,
                        "min": float(e.returns.min()), "max": float(e.returns.max()),
                        "quantiles": {str(q): float(np.quantile(e.returns, q)) for q in QUANTILES}},
            "lengths": {"mean": float(lengths.mean()), "min": int(lengths.min()), "max": int(lengths.max()),
                        "quantiles": {str(q): float(np.quantile(lengths, q)) for q in QUANTILES}},
            "n_episodes": len(e.returns), "n_truncated": int(e.truncated.sum()),
            "truncated_share": float(e.truncated.mean()), "n_steps": e.n_steps, "n_envs": e.n_envs,
            "seconds": e.seconds, "steps_per_second": e.n_steps / e.seconds if e.seconds > 0 else None,
            "notes": list(self.notes),
        }




def evaluate_agent(env_id: str, policy, n_episodes: int, *, seed: int = 0, gamma: float = 1.0,
                   confidence_level: float = DEFAULT_CONFIDENCE_LEVEL, n_envs: int = DEFAULT_ENVS,
                   options: dict | None = None, precision: float | None = None,
                   precision_rule: str = "confidence-sequence", executor=None,
                   backend: str = "auto", progress: Callable[[int], None] | None = None) -> AgentEvaluation:
    """The Monte Carlo value of ``policy`` (an :class:`~mcrl.policies.ObservationFunction`, or a Python callable
    ``observations [n, d] -> probabilities [n, k] | actions [n]``) in the Gymnasium env ``env_id`` over
    ``n_episodes`` episodes (:func:`~mcrl.envs._agents.rollout_agent`), with a Student t interval.

    Episodes run in blocks of ``AGENT_BLOCK``, block ``b`` from ``SeedSequence(seed).spawn(...)[b]``, in this
    process or on ``executor`` (local processes or Ray; the policy then given by its spec): the same episodes on any
    executor and number of workers. With ``precision``, the blocks run one at a time until the half-width of the
    asymptotic confidence sequence (:func:`~mcrl._core.stats.confidence_sequence_half_width`, tuned for the first
    block) is at most ``precision``, or ``n_episodes`` have run: stopping on the interval keeps its coverage.
    ``precision_rule="two-stage"`` sizes the run from its first block instead (:func:`two_stage_rounds`, Stein
    1945): an interval of half-width ``precision`` at about nominal coverage, not valid at every ``n``.

    ``backend``: ``"auto"`` runs a linear-softmax policy file (:func:`~mcrl.policies.load_linear_softmax`) on
    CartPole-v1, MountainCar-v0 or Acrobot-v1 in the compiled twins of :mod:`mcrl.envs._classic_control`
    (without env options), everything else through Gymnasium's vector API; ``"compiled"`` insists on the first,
    ``"gymnasium"`` on the second. The two draw different random numbers: the same seed gives other episodes.

    ``progress``, if given, is called with the number of episodes each block (or round) just finished; a compiled
    run and a run on one of mcrl's table envs report all of theirs at the end. The library never prints.

    Args:
        env_id: a Gymnasium id, or the id of one of mcrl's table envs (rolled out compiled, in this process).
        policy: an :class:`~mcrl.policies.ObservationFunction` or a Python callable, as above.
        n_episodes: the episodes to run (with ``precision``, the most to run), an integer >= 1.
        seed: the run's seed, an int >= 0.
        gamma: discount in ``[0, 1]`` of the returns.
        confidence_level: the interval's level in (0, 1) (default 0.95).
        n_envs: Gymnasium vector envs per block (default 64); not used by compiled or table-env runs.
        options: keyword options of the env (``gymnasium.make``'s, or ``mcrl.make``'s for a table env), or None; any
            option rules out the compiled backend.
        precision: None to run ``n_episodes``, or the half-width to stop at, a finite number > 0.
        precision_rule: ``"confidence-sequence"`` or ``"two-stage"``; McrlInputError otherwise.
        executor: None (this process) or an executor the blocks run on; not used by compiled or table-env runs, nor
            with ``precision`` (the blocks then run one at a time here).
        backend: ``"auto"``, ``"compiled"`` or ``"gymnasium"``; McrlInputError otherwise, or for ``"compiled"`` where
            no compiled twin applies.
        progress: None, or a callable given the number of episodes each block just finished.

    Returns:
        An :class:`AgentEvaluation`: the mean return, its standard error and interval, the episodes and notes.
    """
    from mcrl._core.checks import check_gamma
    from mcrl.policies._functions import ObservationFunction

    confidence_level = check_confidence_level(confidence_level)
    n_episodes = check_positive_int(n_episodes, "n_episodes")
    gamma = check_gamma(gamma)
    if precision_rule not in PRECISION_RULES:
        raise McrlInputError(f"precision rule must be one of {', '.join(PRECISION_RULES)}, got {precision_rule!r}")
    policy = ObservationFunction.of_callable(policy, role="policy")
    notes = []
    table_env = None if backend == "gymnasium" else table_environment(env_id, options)
    compiled = table_env is None and runs_compiled(env_id, policy, backend, options)
    if compiled:
        notes.append(f"compiled {env_id} (bit for bit Gymnasium's dynamics) with the linear-softmax policy run "
                     "inside the kernel, in this process" + (" (the executor was not used)" if executor else ""))
    if table_env is not None:
        notes.append(table_env_note(env_id, executor is not None))
    elif precision is not None and executor is not None and not compiled:
        notes.append("the executor was not used: --precision plays its rounds one after the other in this process")
    if table_env is not None and precision is None:
        from mcrl.envs._table_agents import rollout_table_agent

        episodes = reported(rollout_table_agent(table_env, policy, n_episodes, seed=seed, gamma=gamma), progress)
        low, high, se = t_interval_of_mean(episodes.returns, confidence_level)
        method = "t"
    elif compiled and precision is None:
        episodes = reported(compiled_rollout(env_id, policy, n_episodes, seed=seed, gamma=gamma), progress)
        low, high, se = t_interval_of_mean(episodes.returns, confidence_level)
        method = "t"
    elif precision is None:
        sizes = block_sizes(n_episodes)
        episodes = rollout_blocks(env_id, policy, sizes, as_seed_sequence(seed).spawn(len(sizes)), gamma=gamma,
                                  n_envs=n_envs, options=options, executor=executor, progress=progress)
        low, high, se = t_interval_of_mean(episodes.returns, confidence_level)
        method = "t"
    else:
        episodes, (low, high), se, sizing = sequential_rollout(
            env_id, policy, n_episodes, precision, rule=precision_rule, seed=seed, gamma=gamma,
            confidence_level=confidence_level, n_envs=n_envs, options=options, compiled=compiled,
            table_env=table_env, progress=progress)
        method = precision_rule
        n = len(episodes.returns)
        reached = (high - low) / 2 <= precision * (1 + 1e-12)
        if precision_rule == "two-stage":
            notes.append(f"two-stage interval (Stein 1945): the first {sizing:,} episodes sized the run and are not "
                         f"in the estimate, the mean of the {n:,} episodes after them -/+ {precision:g}; its coverage "
                         "is about nominal, but it is not valid at every n (--precision-rule confidence-sequence is)"
                         + ("" if reached else f"; the {n_episodes:,} episodes allowed stopped it short: the t "
                            f"interval of those {n:,} has half-width {(high - low) / 2:.4g}"))
        else:
            notes.append("anytime-valid interval (asymptotic confidence sequence, Waudby-Smith et al. 2024): "
                         + (f"stopped after {n:,} episodes, its half-width {(high - low) / 2:.4g} within the "
                            f"precision {precision:g} asked for" if reached else
                            f"its half-width is {(high - low) / 2:.4g} after the {n:,} episodes allowed, above the "
                            f"precision {precision:g} asked for"))
    n_truncated = int(episodes.truncated.sum())
    if n_truncated:
        notes.append(time_limit_note(n_truncated, len(episodes.returns)))
    if len(episodes.returns) >= 2 and se == 0:
        notes.append(f"all {len(episodes.returns):,} returns are {episodes.returns[0]:g}: the standard error is 0 and "
                     "the interval has no width, which says only that these episodes did not vary")
    return AgentEvaluation(env_id, policy.name, float(episodes.returns.mean()), se, confidence_level, (low, high),
                           gamma, episodes, tuple(notes), method)


def time_limit_note(n_truncated: int, n_episodes: int) -> str:
    """The note of a start value whose episodes the env's time limit cut: what the value is then."""
    return (f"{some_of(n_truncated, n_episodes)} truncated by the env's time limit: a truncated return stops at the "
            "cut, so this is the value of the time-limited task")


def some_of(k: int, n: int, noun: str = "episode") -> str:
    """``"1 of 1 episode was"``, ``"1 of 3 episodes was"``, ``"2 of 3 episodes were"``: ``k`` of ``n`` things with
    the verb agreeing, the start of a note."""
    return f"{k:,} of {n:,} {noun}{'' if n == 1 else 's'} {'was' if k == 1 else 'were'}"


def reported(episodes: AgentReturns, progress: Callable[[int], None] | None) -> AgentReturns:
    """``episodes``, after telling ``progress`` (if given) how many they are."""
    if progress is not None:
        progress(len(episodes.returns))
    return episodes


def runs_compiled(env_id: str, policy, backend: str, options: dict | None) -> bool:
    """Whether the rollout runs in a compiled classic-control twin (see :func:`evaluate_agent`'s ``backend``)."""
    from mcrl.envs._classic_control import COMPILED_ENVS

    if backend not in ("auto", "compiled", "gymnasium"):
        raise McrlInputError(f"backend must be auto, compiled or gymnasium, got {backend!r}")
    possible = getattr(policy, "linear", None) is not None and env_id in COMPILED_ENVS and not options
    if backend == "compiled" and not possible:
        raise McrlInputError(f"the compiled backend runs a linear-softmax policy file on {', '.join(COMPILED_ENVS)} "
                             f"without env options; {policy.name} on {env_id} runs with --backend gymnasium")
    return possible and backend != "gymnasium"


def compiled_rollout(env_id: str, policy, n_episodes: int, *, seed, gamma: float) -> AgentReturns:
    """The episodes of :func:`mcrl.envs._classic_control.linear_softmax_rollout` as an AgentReturns."""
    import time

    from mcrl.envs._classic_control import linear_softmax_rollout

    weights, bias = policy.linear
    start = time.perf_counter()
    returns, lengths, truncated = linear_softmax_rollout(env_id, weights, bias, n_episodes, seed=seed, gamma=gamma)
    return AgentReturns(returns, lengths, truncated, weights.shape[0], weights.shape[1], 0,
                        time.perf_counter() - start)


def sequential_rollout(env_id: str, policy, max_episodes: int, precision: float, *, rule: str, seed: int,
                       gamma: float, confidence_level: float, n_envs: int, options: dict | None,
                       compiled: bool = False, table_env=None, progress: Callable[[int], None] | None = None
                       ) -> tuple[AgentReturns, tuple[float, float], float, int]:
    """Rounds of episodes until the ``rule``'s interval has half-width at most ``precision`` (or ``max_episodes``;
    :func:`sequential_rounds`, :func:`two_stage_rounds`): the episodes of the estimate, the interval, the standard
    error of their mean and the episodes run only to size the run (0 for the confidence sequence). ``progress``
    (if given) is called with each round's episodes."""
    def run_round(size: int, round_seed) -> AgentReturns:
        if table_env is not None:
            from mcrl.envs._table_agents import rollout_table_agent

            return reported(rollout_table_agent(table_env, policy, size, seed=round_seed, gamma=gamma), progress)
        if compiled:
            return reported(compiled_rollout(env_id, policy, size, seed=round_seed, gamma=gamma), progress)
        return rollout_blocks(env_id, policy, [size], [round_seed], gamma=gamma, n_envs=n_envs, options=options,
                              progress=progress)

    sizing = 0
    if rule == "two-stage":
        first, parts, half = two_stage_rounds(run_round, max_episodes, precision, confidence_level, seed)
        sizing = len(first.returns)
    else:
        parts, half = sequential_rounds(run_round, max_episodes, precision, confidence_level, seed)
    episodes = concatenated_returns(parts)
    returns = episodes.returns
    mean = float(returns.mean())
    se = float(np.std(returns, ddof=1) / np.sqrt(len(returns))) if len(returns) > 1 else float("nan")
    return episodes, (mean - half, mean + half), se, sizing


PRECISION_RULES = ("confidence-sequence", "two-stage")
"""How ``--precision`` stops: an anytime-valid confidence sequence, or Stein's two stages."""


def check_precision(precision) -> float:
    if not (isinstance(precision, int | float) and not isinstance(precision, bool) and precision > 0
            and np.isfinite(precision)):
        raise McrlInputError(f"precision must be a number > 0, got {precision!r}")
    return float(precision)


def two_stage_rounds(run_round, max_n: int, precision: float, confidence_level: float, seed
                     ) -> tuple[AgentReturns, list, float]:
    """Stein's (1945) two-stage procedure for an interval of half-width ``precision``: a first round of
    ``AGENT_BLOCK`` returns gives their standard deviation ``s_1``, then ``n_2 = ceil((t_{n_1 - 1} s_1 /
    precision)^2)`` (at least 2) more returns are run in rounds (round ``r`` from ``SeedSequence(seed).spawn(...)
    [r]``, as :func:`sequential_rounds`), and the interval is their mean ``-/+ precision``.

    With normal returns its coverage is exactly the level whatever their variance; the estimate leaves the first
    round out, so that its size, chosen from the first round, is independent of the returns it averages, which keeps
    the coverage near the level for skewed returns too (rare successes; ``bench/bench_precision.py``). Not valid
    at every ``n``: it looks once. Past ``max_n`` returns in all it stops short, with the t interval of the second
    stage. Returns the first round, the second stage's parts and the half-width."""
    from mcrl._core.stats import t_quantile

    check_precision(precision)
    if max_n < 4:
        raise McrlInputError(f"the two-stage rule needs at least 4 episodes (2 per stage), got {max_n}")
    first_round = min(AGENT_BLOCK, max_n - 2)
    rounds = as_seed_sequence(seed).spawn(-(-max_n // AGENT_BLOCK) + 1)
    first = run_round(first_round, rounds[0])
    with np.errstate(invalid="ignore"):
        s_1 = float(np.std(first.returns, ddof=1))
    size_2 = (float(t_quantile(confidence_level, first_round - 1)) * s_1 / precision) ** 2
    wanted = max(2, math.ceil(size_2)) if math.isfinite(size_2) else max_n  # a non-finite return: run them all
    n_2 = min(wanted, max_n - first_round)
    parts, total = [], 0
    while total < n_2:
        size = min(AGENT_BLOCK, n_2 - total)
        parts.append(run_round(size, rounds[len(parts) + 1]))
        total += size
    if n_2 < wanted:
        returns = np.concatenate([part.returns for part in parts])
        low, high, _ = t_interval_of_mean(returns, confidence_level)
        return first, parts, (high - low) / 2
    return first, parts, precision


def sequential_rounds(run_round, max_n: int, precision: float, confidence_level: float, seed) -> tuple[list, float]:
    """``run_round(size, seed_sequence)`` (a part with ``returns``) in rounds of ``AGENT_BLOCK`` (round ``r``
    from ``SeedSequence(seed).spawn(...)[r]``) until the half-width of the asymptotic confidence sequence of the
    mean return, tuned for the first round, is at most ``precision``, or ``max_n`` returns are in: the parts and
    that half-width."""
    from mcrl._core.stats import confidence_sequence_half_width, confidence_sequence_rho2

    check_precision(precision)
    first_round = min(AGENT_BLOCK, max_n)
    rho2 = confidence_sequence_rho2(confidence_level, first_round)
    rounds = as_seed_sequence(seed).spawn(-(-max_n // first_round))
    parts, total, half = [], 0, float("nan")
    while total < max_n:
        size = min(first_round, max_n - total)
        parts.append(run_round(size, rounds[len(parts)]))
        total += size
        returns = np.concatenate([part.returns for part in parts])
        half = confidence_sequence_half_width(float(np.std(returns, ddof=1)) if total > 1 else math.nan, total,
                                              confidence_level, rho2)
        if half <= precision:
            break
    return parts, half


# ------------------------------------------------------------------------------------------- the critic's audit

CALIBRATION_BINS = 10
BY_TIME_STEPS = 50


@dataclass(frozen=True)
class Bias:
    """A mean of ``C - G`` with its standard error and interval."""

    value: float
    standard_error: float
    interval: tuple[float, float]
    n: int

    def to_dict(self) -> dict:
        return {"value": self.value, "standard_error": self.standard_error, "ci": list(self.interval), "n": self.n}


def pooled_bias(difference_t: np.ndarray, offsets: np.ndarray, confidence_level: float) -> Bias:
    """``sum_i sum_t (C(S_t) - G_t) / sum_i n_i`` over every visited step, with the episode-clustered (delta method)
    standard error of a ratio of means: ``sqrt(sum_i (D_i - b n_i)^2 / (N (N - 1))) / mean(n_i)``, ``D_i`` the sum
    of episode ``i``'s differences and ``n_i`` its steps: the steps of one episode are not independent, its episodes
    are."""
    from mcrl._core.stats import t_interval

    per_episode = np.add.reduceat(difference_t, offsets[:-1]) if len(difference_t) else np.zeros(0)
    steps = np.diff(offsets).astype(np.float64)
    n = len(steps)
    bias = float(per_episode.sum() / steps.sum())
    se = float(np.sqrt(((per_episode - bias * steps) ** 2).sum() / (n * (n - 1))) / steps.mean()) if n > 1 \
        else float("nan")
    return Bias(bias, se, t_interval(bias, se, n, confidence_level), int(steps.sum()))


def mean_bias(difference: np.ndarray, confidence_level: float) -> Bias:
    """The mean of independent differences (one per episode) with its t interval."""
    low, high, se = t_interval_of_mean(difference, confidence_level)
    return Bias(float(difference.mean()), se, (low, high), len(difference))


@dataclass(frozen=True, eq=False)
class CriticAudit:
    """A critic's values against the Monte Carlo returns of the policy it should describe.

    Attributes:
        env_id, policy, critic, critic_kind: what was audited (``"v"``: ``C(S_t)``; ``"q"``: ``Q(S_t, A_t)``).
        bias: ``C - G`` pooled over every visited step (episode-clustered standard error).
        start_bias: ``C(S_0) - G_0`` over the episodes' first steps.
        by_time_step: ``(t, Bias)`` for the first ``BY_TIME_STEPS`` steps.
        calibration: rows ``{critic_mean, return_mean, return_ci, n}`` of the critic's value deciles (of each of
            its distinct values when it takes at most ``CALIBRATION_BINS``).
        verdict: ``"overestimates"``, ``"underestimates"``, ``"consistent"`` (the interval holds 0) or
            ``"undetermined"`` (the interval is not finite: fewer than 2 episodes with steps, say).
        truncated_steps: steps of truncated episodes in the pooled bias (their ``G_t`` leave out the rewards
            after the cut);
        excluded_tail: the last steps of each truncated episode left out (``exclude_truncated_tail``).
        evaluation: the rollout's start value (:class:`AgentEvaluation`).
    """

    env_id: str
    policy: str
    critic: str
    critic_kind: str
    bias: Bias
    start_bias: Bias
    by_time_step: tuple[tuple[int, Bias], ...]
    calibration: tuple[dict, ...]
    verdict: str
    truncated_steps: int
    excluded_tail: int
    evaluation: AgentEvaluation

    def exceeds(self, max_bias: float) -> bool:
        """Whether the pooled bias fails the gate ``+/- max_bias`` (a CI pipeline's failure): True unless its whole
        interval lies within it, so the gate passes only a critic shown to be that close (a test of equivalence); a
        run too short to show it fails, as an undetermined one (an interval that is not finite) does."""
        low, high = self.bias.interval
        if not (math.isfinite(low) and math.isfinite(high)):
            return True
        return low < -max_bias or high > max_bias

    def to_dict(self) -> dict:
        return {
            "env": self.env_id, "policy": self.policy, "critic": self.critic, "critic_kind": self.critic_kind,
            "bias": self.bias.to_dict(), "start_bias": self.start_bias.to_dict(),
            "bias_by_time_step": [{"t": t, **bias.to_dict()} for t, bias in self.by_time_step],
            "calibration": list(self.calibration), "verdict": self.verdict,
            "truncated_steps": self.truncated_steps, "excluded_truncated_tail": self.excluded_tail,
            "start_value": self.evaluation.to_dict()["start_value"],
            "n_episodes": len(self.evaluation.episodes.returns), "n_steps": self.evaluation.episodes.n_steps,
            "seconds": self.evaluation.episodes.seconds, "notes": list(self.evaluation.notes),
        }


def audit_critic(env_id: str, policy, critic, n_episodes: int, *, critic_kind: str = "v", seed: int = 0,
                 gamma: float = 1.0, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL, n_envs: int = DEFAULT_ENVS,
                 exclude_truncated_tail: int = 0, options: dict | None = None, executor=None,
                 progress: Callable[[int], None] | None = None) -> CriticAudit:
    """Roll out ``policy`` and compare ``critic`` (observations -> ``[n]`` state values, or ``[n, k]`` action
    values with ``critic_kind="q"``) with the Monte Carlo return ``G_t`` at every visited step: Monte Carlo
    returns are unbiased for ``v_pi(S_t)`` (and ``q_pi(S_t, A_t)``), so a bias of ``C - G`` is the critic's.
    ``exclude_truncated_tail`` leaves out the last K steps of each truncated episode, whose returns stop at the
    cut. ``progress`` (if given) is called with the episodes each block just finished (as :func:`evaluate_agent`).
    With fewer than 2 episodes (with steps left) the intervals are NaN and the verdict ``"undetermined"``.

    Args:
        env_id: a Gymnasium id, or the id of one of mcrl's table envs (then rolled out compiled, in this process).
        policy: an :class:`~mcrl.policies.ObservationFunction` or a Python callable, as for :func:`evaluate_agent`.
        critic: an ObservationFunction or a callable of float ``[n, d]`` observations returning float ``[n]`` state
            values (``critic_kind="v"``) or ``[n, k]`` action values (``"q"``).
        n_episodes: the episodes to roll out, an integer >= 1.
        critic_kind: ``"v"`` or ``"q"``; McrlInputError for anything else.
        seed: the run's seed, an int >= 0, spawned into one child per block of episodes.
        gamma: discount in ``[0, 1]`` of the returns ``G_t``.
        confidence_level: the intervals' level in (0, 1) (default 0.95).
        n_envs: Gymnasium vector envs per block (default 64); not used on mcrl's table envs.
        exclude_truncated_tail: ``K``, an integer >= 0 (default 0: every step is audited); McrlInputError if it
            leaves no step.
        options: keyword options of the env (``gymnasium.make``'s, or ``mcrl.make``'s for a table env), or None.
        executor: None (this process) or an executor the blocks run on; not used on mcrl's table envs (a note says so).
        progress: None, or a callable given the number of episodes each block just finished.

    Returns:
        A :class:`CriticAudit`: the pooled bias ``C - G`` with its interval, the bias at the start and at each of the
        first ``t``, calibration rows, the verdict, and the rollout's :class:`AgentEvaluation`.
    """
    from mcrl._core.checks import check_gamma
    from mcrl.policies._functions import ObservationFunction

    if critic_kind not in ("v", "q"):
        raise McrlInputError(f"critic_kind must be 'v' or 'q', got {critic_kind!r}")
    if isinstance(exclude_truncated_tail, bool) or not isinstance(exclude_truncated_tail, int) \
            or exclude_truncated_tail < 0:
        raise McrlInputError(f"exclude_truncated_tail must be an integer >= 0, got {exclude_truncated_tail!r}")
    confidence_level = check_confidence_level(confidence_level)
    n_episodes = check_positive_int(n_episodes, "n_episodes")
    gamma = check_gamma(gamma)
    policy = ObservationFunction.of_callable(policy, role="policy")
    critic = ObservationFunction.of_callable(critic, role="critic")
    table_env = table_environment(env_id, options)
    if table_env is not None:  # one of mcrl's table envs: compiled, in this process (mcrl.envs._table_agents)
        from mcrl.envs._table_agents import rollout_table_agent

        e = reported(rollout_table_agent(table_env, policy, n_episodes, seed=seed, gamma=gamma, critic=critic,
                                         critic_kind=critic_kind), progress)
    else:
        sizes = block_sizes(n_episodes)
        e = rollout_blocks(env_id, policy, sizes, as_seed_sequence(seed).spawn(len(sizes)), gamma=gamma,
                           n_envs=n_envs, options=options, critic=critic, critic_kind=critic_kind,
                           executor=executor, progress=progress)
    low, high, se = t_interval_of_mean(e.returns, confidence_level)
    notes = [] if not e.truncated.any() else [
        f"{some_of(int(e.truncated.sum()), len(e.returns))} truncated by the env's time limit: a truncated "
        "episode's returns G_t stop at the cut and leave out the rewards after it (low where rewards are "
        "positive, as CartPole's; high where they are negative, as MountainCar's), most near the cut"]
    if table_env is not None:
        notes.append(table_env_note(env_id, executor is not None))
    evaluation = AgentEvaluation(env_id, policy.name, float(e.returns.mean()), se, confidence_level, (low, high),
                                 gamma, e, tuple(notes))
    offsets = e.offsets
    position = np.arange(e.n_steps) - np.repeat(offsets[:-1], e.lengths)  # t within the episode
    keep = ~(np.repeat(e.truncated, e.lengths) & (position >= np.repeat(e.lengths, e.lengths) - exclude_truncated_tail))
    if not keep.any():
        raise McrlInputError(f"exclude_truncated_tail (--exclude-truncated-tail) {exclude_truncated_tail:,} leaves no "
                             f"step to audit: all {len(e.lengths):,} episodes were truncated within that many steps; "
                             "ask for fewer steps left out or longer episodes")
    difference = e.critic_t - e.g_t
    kept_lengths = np.add.reduceat(keep.astype(np.int64), offsets[:-1])
    has_steps = kept_lengths > 0
    kept_offsets = np.concatenate([[0], np.cumsum(kept_lengths[has_steps])])
    bias = pooled_bias(difference[keep], kept_offsets, confidence_level)
    start = mean_bias(difference[offsets[:-1]], confidence_level)
    by_time = []
    for t in range(min(BY_TIME_STEPS, int(e.lengths.max()))):
        at_t = difference[(position == t) & keep]
        if len(at_t) > 1:
            by_time.append((t, mean_bias(at_t, confidence_level)))
    calibration = calibration_rows(e.critic_t[keep], e.g_t[keep], confidence_level)
    verdict = bias_verdict(bias.interval)
    truncated_steps = int(np.repeat(e.truncated, e.lengths)[keep].sum())
    return CriticAudit(env_id, policy.name, critic.name, critic_kind, bias, start, tuple(by_time), calibration,
                       verdict, truncated_steps, exclude_truncated_tail, evaluation)


def bias_verdict(interval: tuple[float, float]) -> str:
    """``"overestimates"`` (the interval of ``C - G`` lies above 0), ``"underestimates"`` (below), ``"consistent"``
    (it holds 0) or ``"undetermined"`` (it is not finite)."""
    low, high = interval
    if not (math.isfinite(low) and math.isfinite(high)):
        return "undetermined"
    if low > 0:
        return "overestimates"
    if high < 0:
        return "underestimates"
    return "consistent"


def table_env_note(env_id: str, executor_given: bool) -> str:
    """The note of a run on one of mcrl's table envs (no vector env, no executor)."""
    return (f"{env_id} is one of mcrl's table envs: the policy was called on every state's observation and simulated "
            "as that table by the compiled kernel, in this process (no vector env"
            + (", and the executor was not used)" if executor_given else ")"))


def table_environment(env_id: str, options: dict | None):
    """The environment when ``env_id`` names one of mcrl's own (table) environments, else None (a Gymnasium id)."""
    from mcrl.envs._builtins import is_builtin

    if not is_builtin(env_id):
        return None
    from mcrl.envs._registry import make

    return make(env_id, **(options or {}))


def calibration_bins(critic_t: np.ndarray) -> tuple[np.ndarray, int]:
    """``(bin of each step, number of bins)``: the critic's value deciles (``CALIBRATION_BINS`` bins between
    quantiles, ties merged), or one bin per distinct value when it takes at most ``CALIBRATION_BINS`` of them."""
    edges = np.unique(np.quantile(critic_t, np.linspace(0, 1, CALIBRATION_BINS + 1)))
    if len(edges) <= CALIBRATION_BINS:  # quantiles tied: maybe few distinct values (np.unique sorts only then)
        distinct = np.unique(critic_t)
        if len(distinct) <= CALIBRATION_BINS:
            return np.searchsorted(distinct, critic_t), len(distinct)
    bins = np.clip(np.searchsorted(edges, critic_t, side="right") - 1, 0, max(len(edges) - 2, 0))
    return bins, max(len(edges) - 1, 1)


def calibration_rows(critic_t: np.ndarray, g_t: np.ndarray, confidence_level: float) -> tuple[dict, ...]:
    """The critic's value deciles (or its distinct values, :func:`calibration_bins`): each bin's mean critic value,
    mean return with a t interval (over its steps, which ignores the correlation of steps within an episode: an
    indication, not a test), and size; bins of fewer than 2 steps are left out."""
    bins, n_bins = calibration_bins(critic_t)
    rows = []
    for b in range(n_bins):
        inside = bins == b
        if inside.sum() < 2:
            continue
        low, high, _ = t_interval_of_mean(g_t[inside], confidence_level)
        rows.append({"critic_mean": float(critic_t[inside].mean()), "return_mean": float(g_t[inside].mean()),
                     "return_ci": [low, high], "n": int(inside.sum())})
    return tuple(rows)
