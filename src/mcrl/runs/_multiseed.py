"""Multi-seed runs: K independent runs of one experiment and what they agree on.

The K runs take the children of the run's seed, ``SeedSequence(seed).spawn(K)`` (never ``seed + i``): run ``i``
is the experiment with seed ``children[i]``, the same on any executor and any number of workers. Each run gives
run-level values (``V`` per state, ``Q`` per pair, the learning curve, an estimate); across the runs, per entry,

    mean  m = (1/n) sum_i x_i,      s^2 = 1/(n - 1) sum_i (x_i - m)^2,
    interval  m -/+ t_{(1 + c)/2, n - 1} s / sqrt(n)

(Student t over the ``n`` runs where the entry is finite; NaN for ``n < 2``). This interval is about the
*experiment*: how far another batch of K seeds would put the mean. Each run's own standard errors are about its
episodes; the two agree when a run's estimator is unbiased and its errors are honest (a test checks this).

Runs are shipped to an executor (:mod:`mcrl._core.executors`): threads for compiled environments, processes or Ray
tasks for Gymnasium environments. See docs/scaling.md.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._core.checks import check_keyword_options, check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import SeedLike, as_seed_sequence, spawn_generators
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, t_intervals_of_means

# ---------------------------------------------------------------------------------------------------------------
# Statistics across seeds


def check_seed_count(k: int) -> int:
    return check_positive_int(k, "the number of seeds")


def seed_counts(samples: np.ndarray) -> np.ndarray:
    """int64 ``[...]``: the runs in which each entry of ``samples`` (``[K, ...]``) is finite."""
    return np.isfinite(samples).sum(axis=0)


def seed_means(samples: np.ndarray) -> np.ndarray:
    """``[...]``: the mean over the runs where the entry is finite (NaN where none is)."""
    finite = np.isfinite(samples)
    n = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(finite, samples, 0.0).sum(axis=0) / n, np.nan)


def seed_standard_deviations(samples: np.ndarray) -> np.ndarray:
    """``[...]``: the sample standard deviation ``s`` (ddof 1) over the finite runs (NaN with fewer than 2)."""
    finite = np.isfinite(samples)
    n = finite.sum(axis=0)
    deviations = np.where(finite, samples - seed_means(samples), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n >= 2, np.sqrt((deviations**2).sum(axis=0) / (n - 1)), np.nan)


def t_intervals(samples: np.ndarray, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``: ``m -/+ t_{(1+c)/2, n-1} s / sqrt(n)`` per entry over the finite runs (NaN for n < 2)."""
    return t_intervals_of_means(seed_counts(samples), seed_means(samples), seed_standard_deviations(samples),
                                confidence_level)


# ---------------------------------------------------------------------------------------------------------------
# The result


@dataclass(frozen=True, eq=False)
class MultiSeedResult:
    """K independent runs of one experiment and their run-level values.

    Attributes:
        runs: the K results, in seed order (run ``i`` used ``SeedSequence(seed).spawn(K)[i]``).
        samples: name -> float64 ``[K, ...]``, each run's values (NaN where a run has none, e.g. an unvisited
            state); the first name is the main one (``confidence_interval()``'s default).
        seed: the run's seed; n_seeds: K.
        executor, workers: where the runs ran (never changes the result).
        seconds: wall time of all the runs.
        labels: name -> labels of the last axis of the samples, where they have names (estimators).
    """

    runs: tuple
    samples: dict[str, np.ndarray]
    seed: int | None
    n_seeds: int
    executor: str
    workers: int
    seconds: float
    labels: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def main(self) -> str:
        return next(iter(self.samples))

    def _samples(self, name: str | None) -> np.ndarray:
        name = self.main if name is None else name
        if name not in self.samples:
            raise McrlInputError(f"no run-level values named {name!r}; there are {', '.join(self.samples)}")
        return self.samples[name]

    def mean(self, name: str | None = None) -> np.ndarray:
        """The mean over the seeds, per entry."""
        return seed_means(self._samples(name))

    def std(self, name: str | None = None) -> np.ndarray:
        """The standard deviation across seeds (ddof 1), per entry."""
        return seed_standard_deviations(self._samples(name))

    def standard_error(self, name: str | None = None) -> np.ndarray:
        """``s / sqrt(n)``: the standard error of the mean over the seeds, per entry."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.std(name) / np.sqrt(seed_counts(self._samples(name)))

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL, *,
                            name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Student t interval of the mean over the seeds, per entry (see the module docstring)."""
        return t_intervals(self._samples(name), confidence_level)

    def summary(self, name: str | None = None, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> dict[str, Any]:
        """``{"mean", "std", "low", "high", "n_seeds"}`` arrays of one set of run-level values."""
        low, high = self.confidence_interval(confidence_level, name=name)
        samples = self._samples(name)
        return {"mean": self.mean(name), "std": self.std(name), "low": low, "high": high,
                "n_seeds": seed_counts(samples)}

    def to_dict(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> dict[str, Any]:
        """JSON-ready (NaN and infinities, of states a seed never visited, become None): the seeds, and per set of
        run-level values the mean, std and interval across seeds."""
        summaries = {}
        for name in self.samples:
            entry = {key: value.tolist() for key, value in self.summary(name, confidence_level).items()}
            entry["samples"] = self.samples[name].tolist()
            if name in self.labels:
                entry["labels"] = list(self.labels[name])
            summaries[name] = entry
        return json_ready({"seed": self.seed, "n_seeds": self.n_seeds,
                           "child_seeds": child_seed_records(self.seed, self.n_seeds), "executor": self.executor,
                           "workers": self.workers, "seconds": self.seconds, "confidence_level": confidence_level,
                           "ci_method": "student-t over seeds", "summaries": summaries})


def child_seed_records(seed: SeedLike, k: int) -> list[dict[str, Any]]:
    """How to rebuild each run's seed: ``SeedSequence(entropy, spawn_key=spawn_key)``."""
    return [{"entropy": child.entropy, "spawn_key": list(child.spawn_key)} for child in child_seeds(seed, k)]


def child_seeds(seed: SeedLike, k: int) -> list[np.random.SeedSequence]:
    """The K runs' seeds: ``SeedSequence(seed).spawn(K)``."""
    return as_seed_sequence(seed).spawn(check_seed_count(k))


# ---------------------------------------------------------------------------------------------------------------
# Running


def _seeded_call(job: tuple[Callable[[np.random.SeedSequence], Any], np.random.SeedSequence]) -> Any:
    function, child = job
    return function(child)


def default_summary(result: Any) -> dict[str, np.ndarray]:
    """``{"value": result}`` for a run that returns a number or an array."""
    try:
        return {"value": np.asarray(result, dtype=np.float64)}
    except (TypeError, ValueError):
        raise McrlInputError(f"a run returned {type(result).__name__}; give summarize= to turn it into "
                             "numbers") from None


def run_seeds(function: Callable[[np.random.SeedSequence], Any], seed: SeedLike, k: int, *, executor=None,
              summarize: Callable[[Any], Mapping[str, Any]] | None = None, holds_gil: bool = False,
              labels: Mapping[str, tuple[str, ...]] | None = None) -> MultiSeedResult:
    """Run ``function(child)`` for the K children of ``seed`` in parallel and collect their values.

    Args:
        function: one run; takes its :class:`~numpy.random.SeedSequence` (pass it as ``seed=`` to any mcrl
            function). Must be picklable (a top-level function or a ``functools.partial`` of one) for process
            and Ray executors.
        seed: the run's seed; k: the number of runs.
        executor: a :class:`~mcrl._core.executors.LocalExecutor` (default) or
        :class:`~mcrl._core.executors.RayExecutor`.
        summarize: result -> ``{name: array}`` of run-level values (default: the result itself, as ``"value"``).
            Called in this process.
        holds_gil: the runs are Python-bound (the generic Gymnasium path): a local executor uses processes.
        labels: names of the last axis of some values.

    Every run's values must have the same shape for each name.
    """
    from mcrl._core.executors import LocalExecutor

    children = child_seeds(seed, k)
    executor = LocalExecutor() if executor is None else executor
    start = time.perf_counter()
    runs = executor.map(_seeded_call, [(function, child) for child in children], holds_gil=holds_gil)
    seconds = time.perf_counter() - start
    summarize = default_summary if summarize is None else summarize
    per_run = [{name: np.asarray(value, dtype=np.float64) for name, value in summarize(run).items()} for run in runs]
    samples = {}
    for name in per_run[0]:
        shapes = {values[name].shape for values in per_run}
        if len(shapes) > 1:
            raise McrlInputError(f"the runs' {name} have different shapes {sorted(shapes)}")
        samples[name] = np.stack([values[name] for values in per_run])
    seed_value = seed if seed is None or isinstance(seed, int | np.integer) else None
    return MultiSeedResult(tuple(runs), samples, None if seed_value is None else int(seed_value), len(children),
                           executor.name, executor.workers, seconds, dict(labels or {}))


def threads_per_run(executor, k: int) -> int:
    """Threads each run may use: the local cores shared by the runs in flight (1 on Ray: a task is one CPU)."""
    from mcrl._core.threads import default_threads

    if executor is None or executor.name == "local":
        cores = default_threads()  # MCRL_THREADS, else the machine's cores
        workers = cores if executor is None else executor.workers
        return max(1, cores // max(1, min(k, workers)))
    return 1


def run_threads(threads: int | None, executor, k: int) -> int:
    """Threads each of ``k`` runs uses: ``threads`` when given (McrlInputError unless it is an integer >= 1), else
    :func:`threads_per_run`."""
    return threads_per_run(executor, k) if threads is None else check_positive_int(threads, "threads")


# ---------------------------------------------------------------------------------------------------------------
# Prediction, control and evaluation over seeds


def _predict_run(env, policy, n_episodes: int, options: dict, child):
    from mcrl.prediction._tabular import predict_policy

    return predict_policy(env, policy, n_episodes, seed=child, **options)


def prediction_summary(result) -> dict[str, np.ndarray]:
    """The run-level values of a prediction: ``V`` (``[n_states]``) or ``Q`` (``[n_states, n_actions]``)."""
    return {"values": result.values}


def predict_seeds(env, policy, n_episodes: int, *, seeds: int, seed: SeedLike = 0, executor=None,
                  **options) -> MultiSeedResult:
    """:func:`~mcrl.predict_policy` with each of the K children of ``seed``; ``samples["values"]`` is
    ``[K, n_states]`` (or ``[K, n_states, n_actions]``). ``options`` go to ``predict_policy`` (``threads`` is set
    per run).

    Args:
        env: the environment, as ``predict_policy`` takes it.
        policy: the policy, as ``predict_policy`` takes it.
        n_episodes: the episodes of each run.
        seeds: ``K``, the number of runs, an integer >= 1.
        seed: the parent seed (an int >= 0, a SeedSequence or None) whose K children seed the runs.
        executor: None for a local executor, or an executor (local processes or Ray) the runs go to.
        **options: keyword options of ``predict_policy``; McrlInputError for one it does not take.

    Returns:
        A :class:`MultiSeedResult`.
    """
    from mcrl.envs._base import resolve_backend
    from mcrl.prediction._tabular import predict_policy

    seeds = check_seed_count(seeds)
    check_keyword_options(options, predict_policy, "predict_policy")
    options = {**options, "threads": run_threads(options.get("threads"), executor, seeds)}
    run = functools.partial(_predict_run, env, policy, n_episodes, options)
    gymnasium = resolve_backend(env, options.get("backend", "auto")) == "gymnasium"
    return run_seeds(run, seed, seeds, executor=executor, summarize=prediction_summary, holds_gil=gymnasium)


CONTROL_LEARNERS = {"es": "mc_exploring_starts", "on-policy": "mc_on_policy", "off-policy": "mc_off_policy"}
ADAPTIVE = "adaptive"
"""The method name of :func:`mcrl.control._adaptive.run_adaptive_control` here (on-policy control with an adaptive
update rule, normalisation or exploration; its options are that function's)."""


def _control_run(env, method: str, n_episodes: int, options: dict, child):
    if method == ADAPTIVE:
        from mcrl.control._adaptive import run_adaptive_control

        return run_adaptive_control(env, n_episodes, seed=child, **options)
    from mcrl.runs import _learners

    return getattr(_learners, CONTROL_LEARNERS[method])(env, n_episodes, seed=child, **options)


def control_summary(result) -> dict[str, np.ndarray]:
    """The run-level values of a control run: ``Q`` ``[n_states, n_actions]``, the greedy action per state
    (NaN where the state was never updated), the learning curve (mean return per round, or per curve point of
    the adaptive learner) and, for the adaptive learner, the fraction of optimal actions per curve point."""
    defined = result.visits.sum(axis=1) > 0
    greedy = np.where(defined, result.policy.greedy_actions().astype(np.float64), np.nan)
    values = {"q": result.q, "greedy_action": greedy, "curve_return": result.curve_return}
    fraction = getattr(result, "curve_optimal_fraction", None)
    if fraction is not None and len(fraction):
        values["curve_optimal_fraction"] = fraction
    return values


def control_seeds(env, method: str, n_episodes: int, *, seeds: int, seed: SeedLike = 0, executor=None,
                  **options) -> MultiSeedResult:
    """A control method (``"es"``, ``"on-policy"``, ``"off-policy"``, or ``"adaptive"``:
    :func:`~mcrl.control._adaptive.run_adaptive_control`) with each of the K children of ``seed``.

    ``samples``: ``"q"`` ``[K, n_states, n_actions]``, ``"greedy_action"`` ``[K, n_states]`` (see
    :func:`policy_agreement`) and ``"curve_return"`` ``[K, n_rounds]`` (every run has the same rounds: they
    depend on the episodes and streams only); adaptive: also ``"curve_optimal_fraction"`` ``[K, n_points]`` when
    the env has exact models. ``options`` go to the learner (``schedule``, ``gamma``, ...).

    Args:
        env: the environment, as the learner takes it (an :class:`~mcrl.envs.Environment`).
        method: ``"es"``, ``"on-policy"``, ``"off-policy"`` or ``"adaptive"``; McrlInputError otherwise.
        n_episodes: the episodes of each run.
        seeds: ``K``, the number of runs, an integer >= 1.
        seed: the parent seed (an int >= 0, a SeedSequence or None) whose K children seed the runs.
        executor: None for a local executor, or an executor (local processes or Ray) the runs go to.
        **options: keyword options of the learner; McrlInputError for one it does not take. ``threads`` (not for
            ``"adaptive"``) defaults to a share of the cores per run.

    Returns:
        A :class:`MultiSeedResult` with the ``samples`` above.
    """
    from mcrl.envs._base import resolve_backend

    if method not in CONTROL_LEARNERS and method != ADAPTIVE:
        raise McrlInputError(f"method must be one of {', '.join([*CONTROL_LEARNERS, ADAPTIVE])}, got {method!r}")
    seeds = check_seed_count(seeds)
    if method == ADAPTIVE:
        from mcrl.control._adaptive import run_adaptive_control as learner
    else:
        from mcrl.runs import _learners

        learner = getattr(_learners, CONTROL_LEARNERS[method])
    check_keyword_options(options, learner, learner.__name__)
    if method != ADAPTIVE:  # the adaptive learner plays one ordered stream in one thread
        options = {**options, "threads": run_threads(options.get("threads"), executor, seeds)}
    run = functools.partial(_control_run, env, method, n_episodes, options)
    gymnasium = resolve_backend(env, options.get("backend", "auto")) == "gymnasium"
    return run_seeds(run, seed, seeds, executor=executor, summarize=control_summary, holds_gil=gymnasium)


def policy_agreement(result: MultiSeedResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(modal action, agreement, seeds)`` per state of a multi-seed control run.

    ``modal``: int64 ``[n_states]``, the greedy action most seeds chose (lowest on ties; -1 where no seed updated
    the state); ``agreement``: the fraction of the seeds that updated the state whose greedy action is the modal
    one; ``seeds``: how many updated it.
    """
    greedy = result.samples["greedy_action"]
    n_actions = result.samples["q"].shape[-1]
    counts = np.stack([(greedy == a).sum(axis=0) for a in range(n_actions)], axis=-1)
    seeds = counts.sum(axis=-1)
    modal = np.where(seeds > 0, np.argmax(counts, axis=-1), -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        agreement = np.where(seeds > 0, counts.max(axis=-1) / seeds, np.nan)
    return modal.astype(np.int64), agreement, seeds


def _evaluate_run(data, estimators: tuple[str, ...], options: dict, child):
    from mcrl.ope._intervals import evaluate_estimators

    rng = spawn_generators(child, 2)[0]  # the stream ``mcrl evaluate --seed`` gives the estimates
    return evaluate_estimators(data, estimators, seed=rng, **options)


def evaluation_summary(estimates: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per run, each estimator's value and interval bounds (``[n_estimators]`` each, in the requested order)."""
    values = list(estimates.values())
    return {"estimate": [e.value for e in values], "low": [e.ci[0] for e in values],
            "high": [e.ci[1] for e in values]}


def evaluate_seeds(data, estimators, *, seeds: int, seed: SeedLike = 0, executor=None, **options) -> MultiSeedResult:
    """:func:`~mcrl.evaluate_estimators` of one log with each of the K children of ``seed``.

    What a seed changes in off-policy evaluation is the random part of the estimators: the folds of the episodes
    that cross-fit dr / wdr's Q, the bootstrap resamples, HCOPE's split. The spread across seeds says how much the
    answer depends on those draws; each run's interval is still the data's uncertainty. ``samples``:
    ``"estimate"``, ``"low"``, ``"high"``, each ``[K, n_estimators]`` (``labels`` name the estimators).

    Args:
        data: the :class:`~mcrl.ope.OffPolicyBatch` every run evaluates.
        estimators: an iterable of estimator names, as for :func:`~mcrl.evaluate_estimators`.
        seeds: ``K``, the number of runs, an integer >= 1.
        seed: the parent seed (an int >= 0, a SeedSequence or None) whose K children seed the runs.
        executor: None for a local executor, or an executor (local processes or Ray) the runs go to.
        **options: keyword options of ``evaluate_estimators`` (``ci``, ``n_resamples``, ...); McrlInputError for one
            it does not take.

    Returns:
        A :class:`MultiSeedResult` with the ``samples`` above.
    """
    from mcrl.ope._intervals import evaluate_estimators

    seeds = check_seed_count(seeds)
    check_keyword_options(options, evaluate_estimators, "evaluate_estimators")
    estimators = tuple(estimators)
    run = functools.partial(_evaluate_run, data, estimators, options)
    labels = {name: estimators for name in ("estimate", "low", "high")}
    return run_seeds(run, seed, seeds, executor=executor, summarize=evaluation_summary, labels=labels)


# ---------------------------------------------------------------------------------------------------------------
# One run on an executor (``--executor`` without ``--seeds``)


def predict_with_executor(executor, env, policy, n_episodes: int, *, seed: SeedLike = 0, **options):
    """:func:`~mcrl.predict_policy` with its work on ``executor``; the same result as ``predict_policy``.

    On the generic Gymnasium path the stream blocks of episodes run on the workers
    (:func:`~mcrl.envs._rollouts.simulate_parallel`, each with its own copy of the env) and are estimated here; a
    compiled run is one task (its blocks run on the task's threads).
    """
    from dataclasses import replace

    from mcrl.envs._base import resolve_backend
    from mcrl.envs._rollouts import simulate_parallel
    from mcrl.prediction._tabular import check_prediction_options, predict

    backend = options.get("backend", "auto")
    if resolve_backend(env, backend) != "gymnasium":
        run = functools.partial(_predict_run, env, policy, n_episodes, options)
        return executor.map(run, [seed])[0]
    method, target = options.get("method", "first-visit"), options.get("target", "v")
    gamma, step_size = options.get("gamma", 1.0), options.get("step_size")
    check_prediction_options(method, target, gamma, step_size)
    start = time.perf_counter()
    n_streams = 1 if step_size is not None else options.get("n_streams")
    batch = simulate_parallel(env, policy, n_episodes, executor, seed=seed, max_steps=options.get("max_steps"),
                              n_streams=n_streams)
    result = predict(batch, method=method, target=target, gamma=gamma, step_size=step_size)
    return replace(result, seconds=time.perf_counter() - start)


def control_with_executor(executor, env, method: str, n_episodes: int, *, seed: SeedLike = 0, **options):
    """One control run as one task of ``executor`` (on Ray: on the cluster); the same result as running it here."""
    from mcrl.envs._base import resolve_backend

    run = functools.partial(_control_run, env, method, n_episodes, options)
    gymnasium = resolve_backend(env, options.get("backend", "auto")) == "gymnasium"
    return executor.map(run, [seed], holds_gil=gymnasium)[0]


# ---------------------------------------------------------------------------------------------------------------
# The command line: ``--seeds K`` on predict, control and evaluate


def interval_coverage(low: np.ndarray, high: np.ndarray, exact: np.ndarray) -> dict[str, Any]:
    """How many entries with an interval and a finite exact value have the exact value inside the interval."""
    compared = np.isfinite(low) & np.isfinite(high) & np.isfinite(exact)
    inside = compared & (low <= exact) & (exact <= high)
    n = int(compared.sum())
    return {"entries_compared": n, "inside": int(inside.sum()), "fraction": float(inside.sum() / n) if n else None}


def prediction_records(env, result: MultiSeedResult, confidence_level: float, exact: np.ndarray | None) -> list[dict]:
    """One record per entry some seed estimated: mean, std, interval across seeds, seeds, exact value."""
    summary = result.summary("values", confidence_level)
    records = []
    for index in np.argwhere(summary["n_seeds"] > 0):
        key = tuple(index)
        record: dict[str, Any] = {"state": env.state_space.to_json(int(index[0]))}
        if len(key) == 2:
            record["action"] = int(index[1])
        record |= {name: summary[name][key] for name in ("mean", "std", "low", "high", "n_seeds")}
        if exact is not None:
            record["exact"] = exact[key]
        records.append(record)
    return records


def control_records(env, result: MultiSeedResult, confidence_level: float, optimal) -> list[dict]:
    """One record per state some seed updated: the modal greedy action, the agreement, Q's mean and interval."""
    modal, agreement, updated_by = policy_agreement(result)
    q = result.summary("q", confidence_level)
    records = []
    for s in np.flatnonzero(updated_by > 0):
        record = {"state": env.state_space.to_json(int(s)), "modal_action": int(modal[s]),
                  "agreement": agreement[s], "seeds": int(updated_by[s]),
                  "q_mean": q["mean"][s], "q_low": q["low"][s], "q_high": q["high"][s], "q_std": q["std"][s]}
        if optimal is not None and optimal.optimal_actions is not None:
            record["optimal"] = bool(optimal.optimal_actions[s, modal[s]])
        records.append(record)
    return records


def curve_record(result: MultiSeedResult, confidence_level: float) -> dict[str, Any]:
    """The learning curve's mean return per round with its band across seeds; for the adaptive learner also the
    fraction of optimal actions, its t interval intersected with [0, 1]."""
    curve = result.summary("curve_return", confidence_level)
    record = {"episodes": result.runs[0].curve_episodes, "mean": curve["mean"], "low": curve["low"],
              "high": curve["high"], "std": curve["std"]}
    if "curve_optimal_fraction" in result.samples:
        fraction = result.summary("curve_optimal_fraction", confidence_level)
        # A fraction lies in [0, 1]: the t interval is intersected with it (which keeps its coverage).
        record["optimal_action_fraction"] = {"mean": fraction["mean"], "low": np.clip(fraction["low"], 0.0, 1.0),
                                             "high": np.clip(fraction["high"], 0.0, 1.0), "std": fraction["std"]}
    return record


# ---------------------------------------------------------------------------------------------------------------
# What the commands call first


