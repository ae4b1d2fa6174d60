"""Multi-seed runs: K independent runs of one experiment and what they agree on.

The K runs take the children of the run's seed, ``SeedSequence(seed).spawn(K)`` (never ``seed + i``): run ``i``
is the experiment with seed ``children[i]``, the same on any executor and any number of workers. Each run gives
run-level values (``V`` per state, ``Q`` per pair, the learning curve, an estimate); across the runs, per entry,

    mean  m = (1/n) sum_i x_i,      s^2 = 1/(n - 1) sum_i (x_i - m)^2,
    interval  m -/+ t_{(1 + c)/2, n - 1} s / sqrt(n)

(Student t over the ``n`` runs where the entry is finite; NaN for ``n < 2``). This interval is about the
*experiment*: how far another batch of K seeds would put the mean. Each run's own standard errors are about its
episodes; the two agree when a run's estimator is unbiased and its errors are honest (a test checks this).

Runs are shipped to an executor (:mod:`mcrl._executors`): threads for compiled environments, processes or Ray
tasks for Gymnasium environments. See docs/scaling.md.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._errors import McrlInputError
from mcrl._rng import SeedLike, as_seed_sequence, spawn_generators

DEFAULT_CONFIDENCE = 0.95


# ---------------------------------------------------------------------------------------------------------------
# Statistics across seeds


def check_seed_count(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise McrlInputError(f"the number of seeds must be a positive integer, got {k!r}")
    return int(k)


def check_confidence_level(confidence_level: float) -> float:
    if not 0.0 < confidence_level < 1.0:
        raise McrlInputError(f"confidence level must be in (0, 1), got {confidence_level}")
    return float(confidence_level)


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


def t_intervals(samples: np.ndarray, confidence_level: float = DEFAULT_CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``: ``m -/+ t_{(1+c)/2, n-1} s / sqrt(n)`` per entry over the finite runs (NaN for n < 2)."""
    from scipy.stats import t

    confidence_level = check_confidence_level(confidence_level)
    n = seed_counts(samples)
    mean, s = seed_means(samples), seed_standard_deviations(samples)
    with np.errstate(invalid="ignore", divide="ignore"):
        half = np.where(n >= 2, t.ppf(0.5 + confidence_level / 2.0, np.maximum(n - 1, 1)) * s / np.sqrt(n), np.nan)
    return mean - half, mean + half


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

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE,
                            name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Student t interval of the mean over the seeds, per entry (see the module docstring)."""
        return t_intervals(self._samples(name), confidence_level)

    def summary(self, name: str | None = None, confidence_level: float = DEFAULT_CONFIDENCE) -> dict[str, Any]:
        """``{"mean", "std", "low", "high", "n_seeds"}`` arrays of one set of run-level values."""
        low, high = self.confidence_interval(confidence_level, name)
        samples = self._samples(name)
        return {"mean": self.mean(name), "std": self.std(name), "low": low, "high": high,
                "n_seeds": seed_counts(samples)}

    def to_dict(self, confidence_level: float = DEFAULT_CONFIDENCE) -> dict[str, Any]:
        """JSON-ready: the seeds, and per set of run-level values the mean, std and interval across seeds."""
        summaries = {}
        for name in self.samples:
            entry = {key: value.tolist() for key, value in self.summary(name, confidence_level).items()}
            entry["samples"] = self.samples[name].tolist()
            if name in self.labels:
                entry["labels"] = list(self.labels[name])
            summaries[name] = entry
        return {"seed": self.seed, "n_seeds": self.n_seeds, "child_seeds": child_seed_records(self.seed, self.n_seeds),
                "executor": self.executor, "workers": self.workers, "seconds": self.seconds,
                "confidence_level": confidence_level, "interval": "student-t over seeds", "summaries": summaries}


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
        executor: a :class:`~mcrl._executors.LocalExecutor` (default) or :class:`~mcrl._executors.RayExecutor`.
        summarize: result -> ``{name: array}`` of run-level values (default: the result itself, as ``"value"``).
            Called in this process.
        holds_gil: the runs are Python-bound (the generic Gymnasium path): a local executor uses processes.
        labels: names of the last axis of some values.

    Every run's values must have the same shape for each name.
    """
    from mcrl._executors import LocalExecutor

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
    from mcrl._executors import cores

    if executor is None or executor.name == "local":
        workers = cores() if executor is None else executor.workers
        return max(1, cores() // max(1, min(k, workers)))
    return 1


# ---------------------------------------------------------------------------------------------------------------
# Prediction, control and evaluation over seeds


def _predict_run(env, policy, n_episodes: int, options: dict, child):
    from mcrl._prediction import predict_policy

    return predict_policy(env, policy, n_episodes, seed=child, **options)


def prediction_summary(result) -> dict[str, np.ndarray]:
    """The run-level values of a prediction: ``V`` (``[n_states]``) or ``Q`` (``[n_states, n_actions]``)."""
    return {"values": result.values}


def predict_seeds(env, policy, n_episodes: int, *, seeds: int, seed: SeedLike = 0, executor=None,
                  **options) -> MultiSeedResult:
    """:func:`~mcrl.predict_policy` with each of the K children of ``seed``; ``samples["values"]`` is
    ``[K, n_states]`` (or ``[K, n_states, n_actions]``). ``options`` go to ``predict_policy`` (``threads`` is set
    per run)."""
    from mcrl._simulate import resolve_backend

    seeds = check_seed_count(seeds)
    options = {**options, "threads": options.get("threads") or threads_per_run(executor, seeds)}
    run = functools.partial(_predict_run, env, policy, n_episodes, options)
    gymnasium = resolve_backend(env, options.get("backend", "auto")) == "gymnasium"
    return run_seeds(run, seed, seeds, executor=executor, summarize=prediction_summary, holds_gil=gymnasium)


CONTROL_LEARNERS = {"es": "mc_exploring_starts", "on-policy": "mc_on_policy", "off-policy": "mc_off_policy"}
ADAPTIVE = "adaptive"
"""The method name of :func:`mcrl._adaptive.run_adaptive_control` here (on-policy control with an adaptive update
rule, normalisation or exploration; its options are that function's)."""


def _control_run(env, method: str, n_episodes: int, options: dict, child):
    if method == ADAPTIVE:
        from mcrl._adaptive import run_adaptive_control

        return run_adaptive_control(env, n_episodes, seed=child, **options)
    import mcrl._control as control

    return getattr(control, CONTROL_LEARNERS[method])(env, n_episodes, seed=child, **options)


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
    :func:`~mcrl._adaptive.run_adaptive_control`) with each of the K children of ``seed``.

    ``samples``: ``"q"`` ``[K, n_states, n_actions]``, ``"greedy_action"`` ``[K, n_states]`` (see
    :func:`policy_agreement`) and ``"curve_return"`` ``[K, n_rounds]`` (every run has the same rounds: they
    depend on the episodes and streams only); adaptive: also ``"curve_optimal_fraction"`` ``[K, n_points]`` when
    the env has exact models. ``options`` go to the learner (``schedule``, ``gamma``, ...).
    """
    from mcrl._simulate import resolve_backend

    if method not in CONTROL_LEARNERS and method != ADAPTIVE:
        raise McrlInputError(f"method must be one of {', '.join([*CONTROL_LEARNERS, ADAPTIVE])}, got {method!r}")
    seeds = check_seed_count(seeds)
    if method != ADAPTIVE:  # the adaptive learner plays one ordered stream in one thread
        options = {**options, "threads": options.get("threads") or threads_per_run(executor, seeds)}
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
    return evaluate_estimators(data, estimators, rng=rng, **options)


def evaluation_summary(estimates: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per run, each estimator's value and interval bounds (``[n_estimators]`` each, in the requested order)."""
    values = list(estimates.values())
    return {"estimate": [e.value for e in values], "low": [e.ci[0] for e in values],
            "high": [e.ci[1] for e in values]}


def evaluate_seeds(data, estimators, *, seeds: int, seed: SeedLike = 0, executor=None, **options) -> MultiSeedResult:
    """:func:`~mcrl.evaluate_estimators` of one log with each of the K children of ``seed``.

    What a seed changes in off-policy evaluation is the random part of the estimators: the half of the episodes
    that fits dr / wdr's Q, the bootstrap resamples, HCOPE's split. The spread across seeds says how much the
    answer depends on those draws; each run's interval is still the data's uncertainty. ``samples``:
    ``"estimate"``, ``"low"``, ``"high"``, each ``[K, n_estimators]`` (``labels`` name the estimators).
    """
    seeds = check_seed_count(seeds)
    estimators = tuple(estimators)
    run = functools.partial(_evaluate_run, data, estimators, options)
    labels = {name: estimators for name in ("estimate", "low", "high")}
    return run_seeds(run, seed, seeds, executor=executor, summarize=evaluation_summary, labels=labels)


# ---------------------------------------------------------------------------------------------------------------
# One run on an executor (``--executor`` without ``--seeds``)


def predict_with_executor(executor, env, policy, n_episodes: int, *, seed: SeedLike = 0, **options):
    """:func:`~mcrl.predict_policy` with its work on ``executor``; the same result as ``predict_policy``.

    On the generic Gymnasium path the stream blocks of episodes run on the workers
    (:func:`~mcrl._executors.simulate_parallel`, each with its own copy of the env) and are estimated here; a
    compiled run is one task (its blocks run on the task's threads).
    """
    from dataclasses import replace

    from mcrl._executors import simulate_parallel
    from mcrl._prediction import check_prediction_options, predict
    from mcrl._simulate import resolve_backend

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
    from mcrl._simulate import resolve_backend

    run = functools.partial(_control_run, env, method, n_episodes, options)
    gymnasium = resolve_backend(env, options.get("backend", "auto")) == "gymnasium"
    return executor.map(run, [seed], holds_gil=gymnasium)[0]


# ---------------------------------------------------------------------------------------------------------------
# The command line: ``--seeds K`` on predict, control and evaluate


def exact_or_none(compute: Callable[[], Any]):
    try:
        return compute()
    except McrlInputError:
        return None


def interval_coverage(low: np.ndarray, high: np.ndarray, exact: np.ndarray) -> dict[str, Any]:
    """How many entries with an interval and a finite exact value have the exact value inside the interval."""
    compared = np.isfinite(low) & np.isfinite(high) & np.isfinite(exact)
    inside = compared & (low <= exact) & (exact <= high)
    n = int(compared.sum())
    return {"entries_compared": n, "inside": int(inside.sum()), "fraction": float(inside.sum() / n) if n else None}


def executor_record(result: MultiSeedResult) -> str:
    return f"{result.executor}, {result.workers} worker{'s' if result.workers != 1 else ''}"


def plus_minus(mean: float, low: float, high: float) -> str:
    from mcrl._cli_output import format_number

    if not math.isfinite(mean):
        return "-"
    if not (math.isfinite(low) and math.isfinite(high)):
        return format_number(mean)
    return f"{format_number(mean, 3)}±{(high - low) / 2:.3f}"


def prediction_records(env, result: MultiSeedResult, confidence: float, exact: np.ndarray | None) -> list[dict]:
    """One record per entry some seed estimated: mean, std, interval across seeds, seeds, exact value."""
    summary = result.summary("values", confidence)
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


def predict_command(env, policy, policy_spec: str, n_episodes: int, *, seeds: int, executor, seed: int,
                    json_output: bool, exact: bool, confidence: float = DEFAULT_CONFIDENCE, **options) -> None:
    """``mcrl predict --seeds K``: the K runs, the mean and Student t interval across seeds per entry."""
    from rich.console import Console

    from mcrl import _cli_output as out
    from mcrl.cli import emit_json, print_rows, say, spinner

    with spinner(f"{seeds} seeds of {options.get('method', 'first-visit')} prediction on {env.id}"):
        result = predict_seeds(env, policy, n_episodes, seeds=seeds, seed=seed, executor=executor, **options)
    target = result.runs[0].target
    exact_values = None
    if exact and env.model is not None:
        from mcrl._exact import evaluate_policy

        solution = exact_or_none(lambda: evaluate_policy(env.model, policy, options.get("gamma", 1.0)))
        exact_values = None if solution is None else (solution.v if target == "v" else solution.q)
    low, high = result.confidence_interval(confidence, "values")
    document = {
        "env": env.id, "policy": policy_spec, "method": result.runs[0].method, "target": target,
        "gamma": result.runs[0].gamma, "episodes": n_episodes, **multiseed_header(result, confidence),
        "values": prediction_records(env, result, confidence, exact_values),
    }
    if exact_values is not None:
        document["exact"] = interval_coverage(low, high, exact_values)
    if json_output:
        emit_json(out.json_ready(document))
        return
    console = Console()
    say(console, f"{document['method']} prediction of {target} on {env.id}: {seeds} seeds x {n_episodes:,} episodes "
                 f"in {result.seconds:.2f} s ({executor_record(result)}); mean and {100 * confidence:g}% Student t "
                 "interval across seeds")
    mean = result.mean("values")
    if out.is_blackjack(env) and target == "v":
        for row in out.blackjack_value_tables(mean, exact_values):
            console.print(row)
    else:
        print_rows(console, multiseed_value_table(env, document["values"], target, exact_values is not None))
    if "exact" in document and document["exact"]["entries_compared"]:
        coverage = document["exact"]
        say(console, f"the exact value is inside the across-seed interval for {coverage['inside']} of "
                     f"{coverage['entries_compared']} entries ({100 * coverage['fraction']:.1f}%)")


def multiseed_header(result: MultiSeedResult, confidence: float) -> dict[str, Any]:
    return {"seed": result.seed, "seeds": result.n_seeds, "child_seeds": child_seed_records(result.seed,
                                                                                            result.n_seeds),
            "executor": result.executor, "workers": result.workers, "seconds": result.seconds,
            "confidence_level": confidence, "interval": "student-t over seeds"}


def multiseed_value_table(env, records: list[dict], target: str, with_exact: bool):
    from rich.table import Table

    from mcrl._cli_output import MAX_TABLE_ROWS, action_label, format_number, observation_text

    table = Table(title=f"mean estimate of {target} across seeds")
    table.add_column("state")
    if target == "q":
        table.add_column("action")
    for name in ("mean", "low", "high", "std", "seeds"):
        table.add_column(name, justify="right")
    if with_exact:
        table.add_column("exact", justify="right")
    for record in records[:MAX_TABLE_ROWS]:
        row = [observation_text(env.state_space, env.state_space.from_json(record["state"]))]
        if target == "q":
            row.append(action_label(env, record["action"]))
        row += [format_number(record[name]) for name in ("mean", "low", "high", "std")] + [str(record["n_seeds"])]
        if with_exact:
            row.append(format_number(record["exact"]))
        table.add_row(*row)
    return table, max(0, len(records) - MAX_TABLE_ROWS)


def control_records(env, result: MultiSeedResult, confidence: float, optimal) -> list[dict]:
    """One record per state some seed updated: the modal greedy action, the agreement, Q's mean and interval."""
    modal, agreement, updated_by = policy_agreement(result)
    q = result.summary("q", confidence)
    records = []
    for s in np.flatnonzero(updated_by > 0):
        record = {"state": env.state_space.to_json(int(s)), "modal_action": int(modal[s]),
                  "agreement": agreement[s], "seeds": int(updated_by[s]),
                  "q_mean": q["mean"][s], "q_low": q["low"][s], "q_high": q["high"][s], "q_std": q["std"][s]}
        if optimal is not None and optimal.optimal_actions is not None:
            record["optimal"] = bool(optimal.optimal_actions[s, modal[s]])
        records.append(record)
    return records


def curve_record(result: MultiSeedResult, confidence: float) -> dict[str, Any]:
    """The learning curve's mean return per round with its band across seeds; for the adaptive learner also the
    fraction of optimal actions, its t interval intersected with [0, 1]."""
    curve = result.summary("curve_return", confidence)
    record = {"episodes": result.runs[0].curve_episodes, "mean": curve["mean"], "low": curve["low"],
              "high": curve["high"], "std": curve["std"]}
    if "curve_optimal_fraction" in result.samples:
        fraction = result.summary("curve_optimal_fraction", confidence)
        # A fraction lies in [0, 1]: the t interval is intersected with it (which keeps its coverage).
        record["optimal_action_fraction"] = {"mean": fraction["mean"], "low": np.clip(fraction["low"], 0.0, 1.0),
                                             "high": np.clip(fraction["high"], 0.0, 1.0), "std": fraction["std"]}
    return record


def control_command(env, method: str, n_episodes: int, *, seeds: int, executor, seed: int, json_output: bool,
                    exact: bool, plot=None, confidence: float = DEFAULT_CONFIDENCE, **options) -> None:
    """``mcrl control --seeds K``: the K runs; per state the modal greedy action and how many seeds agree,
    ``Q``'s mean and interval across seeds; the learning curve with its band."""
    from rich.console import Console

    from mcrl import _cli_output as out
    from mcrl.cli import emit_json, print_rows, say, spinner

    with spinner(f"{seeds} seeds of {method} on {env.id}"):
        result = control_seeds(env, method, n_episodes, seeds=seeds, seed=seed, executor=executor, **options)
    optimal = None
    if exact and env.model is not None:
        from mcrl._exact import solve_optimal

        optimal = exact_or_none(lambda: solve_optimal(env.model, options.get("gamma", 1.0)))
    records = control_records(env, result, confidence, optimal)
    document = {"env": env.id, "method": method, "episodes": n_episodes, **multiseed_header(result, confidence),
                "states": records, "curve": curve_record(result, confidence),
                "mean_agreement": float(np.mean([r["agreement"] for r in records])) if records else None}
    if optimal is not None:
        compared = [r for r in records if "optimal" in r]
        document["exact"] = {"states_compared": len(compared), "modal_optimal": sum(r["optimal"] for r in compared)}
    if plot is not None:
        document["figures"] = [str(write_curve_band(result, plot, confidence, f"{method} on {env.id}"))]
    if json_output:
        emit_json(out.json_ready(document))
        return
    console = Console()
    say(console, f"{method} on {env.id}: {seeds} seeds x {n_episodes:,} episodes in {result.seconds:.2f} s "
                 f"({executor_record(result)})")
    print_rows(console, multiseed_control_table(env, records, confidence))
    if document["mean_agreement"] is not None:
        say(console, f"seeds agree with the modal greedy action in {100 * document['mean_agreement']:.1f}% of the "
                     f"cases, over {len(records)} states")
    if "exact" in document:
        say(console, f"the modal greedy action is optimal in {document['exact']['modal_optimal']} of "
                     f"{document['exact']['states_compared']} states")
    console.print(curve_table(document["curve"], confidence))
    fraction = document["curve"].get("optimal_action_fraction")
    if fraction is not None and np.isfinite(fraction["mean"][-1]):
        low, high = (100 * fraction[end][-1] for end in ("low", "high"))
        say(console, f"optimal actions in the last curve point: {100 * fraction['mean'][-1]:.1f}% (t interval "
                     f"across seeds, within [0, 100] %: {low:.1f}-{high:.1f}%)")
    for path in document.get("figures", []):
        say(console, f"wrote {path}")


def multiseed_control_table(env, records: list[dict], confidence: float):
    from rich.table import Table

    from mcrl._cli_output import MAX_TABLE_ROWS, action_label, format_number, observation_text

    table = Table(title=f"greedy policy across seeds (Q: mean ± half-width of the {100 * confidence:g}% interval)")
    table.add_column("state")
    table.add_column("action")
    table.add_column("agree", justify="right")
    for a in range(env.n_actions):
        table.add_column(f"Q({action_label(env, a)})", justify="right")
    if records and "optimal" in records[0]:
        table.add_column("optimal")
    for record in records[:MAX_TABLE_ROWS]:
        row = [observation_text(env.state_space, env.state_space.from_json(record["state"])),
               action_label(env, record["modal_action"]),
               f"{format_number(100 * record['agreement'], 0)}% ({record['seeds']})"]
        row += [plus_minus(record["q_mean"][a], record["q_low"][a], record["q_high"][a]) for a in range(env.n_actions)]
        if "optimal" in record:
            row.append("yes" if record["optimal"] else "no")
        table.add_row(*row)
    return table, max(0, len(records) - MAX_TABLE_ROWS)


def curve_table(curve: dict[str, Any], confidence: float, rows: int = 16):
    """The learning curve (mean return of each round) with its band across seeds, at most ``rows`` rounds."""
    from rich.table import Table

    from mcrl._cli_output import format_number

    table = Table(title=f"learning curve: mean return per round, {100 * confidence:g}% band across seeds")
    for name in ("episodes", "mean", "low", "high"):
        table.add_column(name, justify="right")
    n = len(curve["episodes"])
    for i in np.unique(np.linspace(0, n - 1, min(rows, n)).round().astype(int)):
        table.add_row(f"{int(curve['episodes'][i]):,}", *(format_number(curve[name][i]) for name in
                                                           ("mean", "low", "high")))
    return table


def write_curve_band(result: MultiSeedResult, directory, confidence: float, title: str):
    """``learning_curve_seeds.png``: the mean return per round across seeds and its band; for the adaptive learner
    a second panel with the fraction of optimal actions (its band within [0, 1], see :func:`curve_record`)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    curve = curve_record(result, confidence)
    fraction = curve.get("optimal_action_fraction")
    panels = 1 if fraction is None else 2
    figure, axes = plt.subplots(1, panels, figsize=(6 * panels, 4), squeeze=False)
    left = axes[0, 0]
    left.plot(curve["episodes"], curve["mean"], label=f"mean of {result.n_seeds} seeds")
    left.fill_between(curve["episodes"], curve["low"], curve["high"], alpha=0.3,
                      label=f"{100 * confidence:g}% interval")
    left.set_xlabel("episodes")
    left.set_ylabel("mean return of the round")
    left.set_title(title)
    left.legend()
    if fraction is not None:
        right = axes[0, 1]
        right.plot(curve["episodes"], fraction["mean"], label=f"mean of {result.n_seeds} seeds")
        right.fill_between(curve["episodes"], fraction["low"], fraction["high"], alpha=0.3,
                           label=f"{100 * confidence:g}% interval, within [0, 1]")
        right.set_ylim(0.0, 1.02)
        right.set_xlabel("episodes")
        right.set_ylabel("fraction of optimal actions")
        right.legend()
    path = directory / "learning_curve_seeds.png"
    figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(figure)
    return path


def evaluate_command(data, estimators, *, seeds: int, executor, seed: int, json_output: bool, header: dict,
                     confidence: float = DEFAULT_CONFIDENCE, **options) -> None:
    """``mcrl evaluate --seeds K``: each estimator's mean over the K seeds, its interval across seeds, and the mean
    of the runs' own intervals."""
    from rich.console import Console
    from rich.table import Table

    from mcrl import _cli_output as out
    from mcrl.cli import emit_json, say, spinner

    with spinner(f"{seeds} seeds of {', '.join(estimators)}"):
        result = evaluate_seeds(data, estimators, seeds=seeds, seed=seed, executor=executor, confidence=confidence,
                                **options)
    value = result.summary("estimate", confidence)
    run_low, run_high = result.mean("low"), result.mean("high")
    records = [{"estimator": name, "mean": value["mean"][j], "std": value["std"][j], "low": value["low"][j],
                "high": value["high"][j], "run_ci_mean": [run_low[j], run_high[j]],
                "values": result.samples["estimate"][:, j]} for j, name in enumerate(estimators)]
    document = {**header, **multiseed_header(result, confidence), "estimates": records,
                "ci_method_of_runs": options.get("ci", "bootstrap-bca")}
    if json_output:
        emit_json(out.json_ready(document))
        return
    console = Console()
    say(console, f"{seeds} seeds of the evaluation in {result.seconds:.2f} s ({executor_record(result)}); the seed "
                 "changes the dr/wdr fitting half, the bootstrap resamples and the HCOPE split")
    table = Table(title=f"estimates across seeds ({100 * confidence:g}% Student t interval of the mean)")
    for name in ("estimator", "mean", "low", "high", "std", "runs' interval (mean)"):
        table.add_column(name, justify="right" if name != "estimator" else "left")
    for r in records:
        table.add_row(r["estimator"], *(out.format_number(r[name]) for name in ("mean", "low", "high", "std")),
                      out.interval_text(r["run_ci_mean"]))
    console.print(table)


# ---------------------------------------------------------------------------------------------------------------
# What the commands call first


def refuse_with_seeds(seeds: int, **options: Any) -> None:
    """McrlInputError for the first option given (not None) that a multi-seed run does not take."""
    if seeds > 1:
        for name, value in options.items():
            if value is not None:
                raise McrlInputError(f"--{name.replace('_', '-')} is not available with --seeds (it is about one run)")


def scaled_control(env, method: str, n_episodes: int, *, seeds: int, executor: str | None, ray_address: str | None,
                   json_output: bool, exact: bool, plot, save_policy, seed: int, **options):
    """``mcrl control`` with ``--seeds`` or ``--executor``: prints a multi-seed run and returns None, or returns the
    one run's ControlResult (run on the executor) for the command to print as usual."""
    from mcrl._executors import make_executor

    refuse_with_seeds(seeds, save_policy=save_policy)
    with make_executor(executor, ray_address) as runner:
        if seeds > 1:
            control_command(env, method, n_episodes, seeds=seeds, executor=runner, seed=seed, json_output=json_output,
                            exact=exact, plot=plot, **options)
            return None
        return control_with_executor(runner, env, method, n_episodes, seed=seed, **options)


def scaled_predict(env, policy, policy_spec: str, n_episodes: int, *, seeds: int, executor: str | None,
                   ray_address: str | None, json_output: bool, exact: bool, plot, seed: int, **options):
    """``mcrl predict`` with ``--seeds`` or ``--executor``: prints a multi-seed run and returns None, or returns the
    one run's PredictionResult (its Gymnasium episodes played on the executor's workers)."""
    from mcrl._executors import make_executor

    refuse_with_seeds(seeds, plot=plot)
    with make_executor(executor, ray_address) as runner:
        if seeds > 1:
            predict_command(env, policy, policy_spec, n_episodes, seeds=seeds, executor=runner, seed=seed,
                            json_output=json_output, exact=exact, **options)
            return None
        return predict_with_executor(runner, env, policy, n_episodes, seed=seed, **options)
