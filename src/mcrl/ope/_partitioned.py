"""Off-policy evaluation of a partitioned Parquet log (a folder of files, one partition per file) on many workers.

Each worker reads one partition and reduces it to the fixed-size sufficient statistics of
:mod:`mcrl.ope._streaming` (:class:`~mcrl.ope._streaming.StreamStatistics`: per-time-step weighted sums in log
space, Welford moments of the per-episode terms, the wis sums, counts and extremes). Only those statistics travel
back, a few kilobytes per partition whatever its size. The driver merges them in file order
(:meth:`~mcrl.ope._streaming.StreamStatistics.merged`: rows added at the larger log shift, moments by Chan, Golub
and LeVeque's pairwise update), which is exactly the streaming pass over the whole folder up to the order of float
additions; the merge order is fixed, so the result is the same bit for bit on any executor and worker count.
wpdis and wdr intervals take a second distributed pass: each worker computes its partition's influence moments with
the merged per-step normalisers (:meth:`~mcrl.ope._streaming.StreamStatistics.influence_moments`), and the driver
adds them.

Partitions must hold whole episodes. Before any work is sent, the driver reads the first and last ``episode_id``
of every file (one column of two row groups per file): an episode whose rows continue into the next file is
refused with one line naming the episode and both files, and ids that do not increase from file to file (which the
single-machine reader refuses too) likewise. Regrouping such episodes would need the rows of neighbouring files on
one worker, which is what partitioning avoids: write each episode into one file.

Not available here, with a clear error: ``--on-bad-episode skip`` (one quarantine file for the whole log), dr and
wdr with a Q model fitted on half of the episodes (the half is the even positions of the whole log, and a Q fitted
on each partition is not the Q of the whole; give ``q_model``), bootstrap, Bernstein and HCOPE intervals (they need
every episode's terms: the intervals are Student t, as in streaming mode).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._errors import McrlInputError
from mcrl.ope._diagnostics import Diagnostics, DiagnosticThresholds
from mcrl.ope._intervals import Estimate

PARTITIONED_ESTIMATORS = ("on-policy", "ois", "wis", "pdis", "wpdis", "dr", "wdr")
DOUBLY_ROBUST = ("dr", "wdr")


@dataclass(frozen=True)
class PartitionTask:
    """What one worker needs to reduce one partition: plain data, a few kilobytes."""

    file: str
    target: Any
    columns: dict[str, str] | None
    state_space: Any
    n_actions: int
    estimators: tuple[str, ...]
    gamma: float
    clip: float | None
    truncate: float | None
    q_model: np.ndarray | None
    chunk_rows: int
    thresholds: DiagnosticThresholds


@dataclass(frozen=True)
class PartitionStatistics:
    """What comes back from one partition: its statistics and the reader's counts."""

    statistics: Any
    n_rows: int
    n_episodes_read: int
    behavior_policy_ids: dict[str, int]


@dataclass(frozen=True, eq=False)
class PartitionedEvaluation:
    """The result of :func:`evaluate_partitioned`.

    Attributes:
        estimates: estimator name -> :class:`~mcrl.ope._intervals.Estimate` (Student t intervals).
        diagnostics: of every episode (weight quantiles NaN, as in streaming mode).
        n_episodes, n_steps, n_rows: of the whole log.
        files: the partitions, in the order merged; episodes_per_file: episodes of each.
        behavior_policy_ids: episodes per behaviour policy id (empty without the column).
        target_name: the target policy's label.
        passes: distributed passes over the partitions (2 when wpdis or wdr intervals were computed).
        executor, workers: where the partitions were reduced (never changes the result).
        seconds: wall time.
    """

    estimates: dict[str, Estimate]
    diagnostics: Diagnostics
    n_episodes: int
    n_steps: int
    n_rows: int
    files: tuple[Path, ...]
    episodes_per_file: tuple[int, ...]
    behavior_policy_ids: dict[str, int]
    target_name: str
    passes: int
    executor: str
    workers: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "n_episodes": self.n_episodes, "n_steps": self.n_steps, "n_rows": self.n_rows,
            "partitions": [{"file": str(f), "episodes": n} for f, n in zip(self.files, self.episodes_per_file,
                                                                           strict=True)],
            "target": self.target_name, "passes": self.passes, "executor": self.executor, "workers": self.workers,
            "seconds": self.seconds, "estimates": {name: e.to_dict() for name, e in self.estimates.items()},
            "diagnostics": self.diagnostics.to_dict(with_arrays=False),
            "warnings": [w["message"] for w in self.diagnostics.warnings],
            "behavior_policy_ids": self.behavior_policy_ids,
        }


# ---------------------------------------------------------------------------------------------------------------
# Partition boundaries


def first_and_last_id(file: Path, column: str) -> tuple[int, int] | None:
    """The first and last ``episode_id`` of a Parquet file (None if it has no rows), reading one column of its
    first and last non-empty row groups."""
    import pyarrow as pa

    from mcrl._logs import _parquet_file, error_first_line

    reader = _parquet_file(file)
    try:
        if column not in reader.schema_arrow.names:
            raise McrlInputError(f"{file}: no {column!r} column")
        groups = [g for g in range(reader.num_row_groups) if reader.metadata.row_group(g).num_rows > 0]
        if not groups:
            return None
        first = reader.read_row_group(groups[0], columns=[column]).column(0)
        last = first if groups[-1] == groups[0] else reader.read_row_group(groups[-1], columns=[column]).column(0)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as error:
        raise McrlInputError(f"{file}: not a readable Parquet file ({error_first_line(error)})") from None
    return int(first[0].as_py()), int(last[len(last) - 1].as_py())


def check_partition_boundaries(files: Sequence[Path], column: str = "episode_id") -> None:
    """McrlInputError if an episode continues from one file into the next, or ids do not increase across files."""
    previous = None
    for file in files:
        ids = first_and_last_id(file, column)
        if ids is None:
            continue
        if previous is not None:
            (last_file, last_id), first_id = previous, ids[0]
            if first_id == last_id:
                raise McrlInputError(f"episode {first_id} straddles partitions {last_file.name} and {file.name}: "
                                     "each episode's rows must be in one file to evaluate the partitions apart")
            if first_id < last_id:
                raise McrlInputError(f"episode ids must increase from file to file: {file.name} starts at episode "
                                     f"{first_id}, but {last_file.name} ended at episode {last_id}")
        previous = (file, ids[1])


# ---------------------------------------------------------------------------------------------------------------
# The work of one partition


def partition_chunks(task: PartitionTask):
    from mcrl.ope._loading import iter_evaluation_chunks

    return iter_evaluation_chunks(task.file, task.target, columns=task.columns, state_space=task.state_space,
                                  n_actions=task.n_actions, chunk_rows=task.chunk_rows)


def reduce_partition(task: PartitionTask) -> PartitionStatistics:
    """Pass 1 on a worker: the partition's streamed statistics (one read of the file)."""
    from mcrl.ope._streaming import stream_statistics

    chunks = partition_chunks(task)
    statistics = stream_statistics(chunks, task.estimators, gamma=task.gamma, clip=task.clip, truncate=task.truncate,
                                   q_model=task.q_model, self_normalised_intervals=False, thresholds=task.thresholds)
    return PartitionStatistics(statistics, chunks.n_rows, chunks.n_episodes_read, dict(chunks.behavior_policy_ids))


def partition_influence(merged, task: PartitionTask) -> np.ndarray:
    """Pass 2 on a worker: the partition's wpdis / wdr influence moments with the merged normalisers."""
    return merged.influence_moments(partition_chunks(task))


def merged_statistics(parts: Sequence[PartitionStatistics]):
    """The statistics of every partition merged in file order (:meth:`StreamStatistics.merged`)."""
    merged = parts[0].statistics
    for part in parts[1:]:
        merged = merged + part.statistics
    return merged


# ---------------------------------------------------------------------------------------------------------------
# The whole log


def check_partitioned_estimators(estimators: Sequence[str], q_model: np.ndarray | None) -> tuple[str, ...]:
    from mcrl.ope._estimators import check_estimators

    estimators = check_estimators(estimators)
    fitted = [name for name in estimators if name in DOUBLY_ROBUST]
    if fitted and q_model is None:
        raise McrlInputError(f"{' and '.join(fitted)} with a Q fitted on half of the episodes cannot be evaluated "
                             "partition by partition (the half is the even positions of the whole log); give a Q "
                             "model, or leave them out of the estimators")
    return estimators


def evaluate_partitioned(path: str | Path, target, estimators: Sequence[str] = ("ois", "wis", "pdis", "wpdis"), *,
                         executor=None, columns: Mapping[str, str] | None = None, env=None, state_space=None,
                         n_actions: int | None = None, gamma: float = 1.0, clip: float | None = None,
                         truncate: float | None = None, q_model: np.ndarray | None = None, confidence: float = 0.95,
                         chunk_rows: int | None = None,
                         thresholds: DiagnosticThresholds | None = None) -> PartitionedEvaluation:
    """Evaluate a folder of Parquet files, one partition per file, with the partitions reduced on ``executor``.

    Args:
        path: a folder of ``.parquet`` files (sorted by name, as the single-machine reader orders them), or one file.
        target: a :class:`~mcrl.TabularPolicy` or ``{"column": ...}``, as for
            :func:`~mcrl.ope._loading.iter_evaluation_chunks`.
        estimators: names among on-policy, ois, wis, pdis, wpdis, and dr / wdr with ``q_model``.
        executor: a :class:`~mcrl._executors.LocalExecutor` (default) or :class:`~mcrl._executors.RayExecutor`.
        columns, env, state_space, n_actions: as for the reader; the spaces are settled once, here, for all files.
        gamma, clip, truncate, q_model, confidence, thresholds: as for :func:`~mcrl.ope._streaming.evaluate_log`.
        chunk_rows: rows per chunk within a partition (memory per worker).

    The estimates equal :func:`~mcrl.ope._streaming.evaluate_log` on the folder up to the order of float additions.

    Raises:
        McrlInputError: an episode straddles two files, ids decrease across files, a bad row (one line naming the
            file and row), or an estimator this mode cannot do.
    """
    from mcrl._executors import LocalExecutor
    from mcrl.ope._loading import iter_evaluation_chunks
    from mcrl.ope._streaming import DEFAULT_THRESHOLDS, STREAM_CHUNK_ROWS

    start = time.perf_counter()
    estimators = check_partitioned_estimators(estimators, q_model)
    executor = LocalExecutor() if executor is None else executor
    thresholds = DEFAULT_THRESHOLDS if thresholds is None else thresholds
    opened = iter_evaluation_chunks(path, target, columns=columns, env=env, state_space=state_space,
                                    n_actions=n_actions)  # settles the spaces and checks every file's columns
    if opened.format != "parquet":
        raise McrlInputError(f"{path}: partitioned evaluation reads Parquet files (a folder of them), not "
                             f"{opened.format}")
    names = dict(columns or {})
    check_partition_boundaries(opened.files, names.get("episode_id", "episode_id"))
    tasks = [PartitionTask(str(file), target, names or None, opened.state_space, opened.n_actions, estimators,
                           float(gamma), clip, truncate, q_model, chunk_rows or STREAM_CHUNK_ROWS, thresholds)
             for file in opened.files]
    parts = executor.map(reduce_partition, tasks)
    merged = merged_statistics(parts)
    passes = 1
    influence = [name for name in ("wpdis", "wdr") if name in estimators]
    if influence:
        moments = executor.map(functools.partial(partition_influence, merged), tasks)
        merged = merged.with_influence_moments(*moments)
        passes = 2
    behavior_ids: dict[str, int] = {}
    for part in parts:
        for name, n in part.behavior_policy_ids.items():
            behavior_ids[name] = behavior_ids.get(name, 0) + n
    return PartitionedEvaluation(
        merged.estimates(confidence), merged.diagnostics(thresholds), merged.n_episodes, merged.n_steps,
        sum(p.n_rows for p in parts), tuple(opened.files), tuple(p.statistics.n_episodes for p in parts), behavior_ids,
        opened.target_name, passes, executor.name, executor.workers, time.perf_counter() - start)


# ---------------------------------------------------------------------------------------------------------------
# The command line: ``mcrl evaluate`` with ``--seeds K`` or ``--executor``


def scaled_evaluate(logs: Path, *, target: str | None, target_column: str | None, env_id: str | None,
                    env_option: list[str] | None, names: dict[str, str], estimators: str | None, ci, confidence: float,
                    gamma: float, clip: float | None, truncate: float | None, return_range: str | None,
                    resamples: int, seed: int, seeds: int, executor, ray_address: str | None, json_output: bool,
                    unsupported: Mapping[str, Any]) -> None:
    """``--seeds K``: the in-memory evaluation with each of the K child seeds (:func:`~mcrl._multiseed.evaluate_seeds`);
    ``--executor`` alone: the partitions of a folder reduced on the executor (:func:`evaluate_partitioned`)."""
    from mcrl import _cli_output as out
    from mcrl import cli
    from mcrl._executors import make_executor

    for option, value in unsupported.items():
        if value:
            raise McrlInputError(f"{option} is not available with --seeds or --executor (docs/scaling.md)")
    env, recorded = cli.evaluation_env(logs, env_id, env_option, needed=target is not None)
    if target is not None:
        from mcrl._policy_files import policy_from_spec

        scored_by = policy_from_spec(target, cli.policy_spaces(logs, env, recorded, target))
    else:
        scored_by = out.target_column_spec(target_column)
    ci_name = None if ci is None else str(ci.value if hasattr(ci, "value") else ci)
    with make_executor(executor, ray_address) as runner:
        if seeds > 1:
            multiseed_evaluation(logs, scored_by, env, runner, names=names, estimators=estimators,
                                 column_target=target_column is not None, ci=ci_name or "bootstrap-bca",
                                 confidence=confidence, gamma=gamma, clip=clip, truncate=truncate,
                                 return_range=out.parsed_return_range(return_range), resamples=resamples, seed=seed,
                                 seeds=seeds, json_output=json_output)
            return
        if ci_name not in (None, "t"):
            raise McrlInputError(f"--executor evaluates the partitions apart from sums of fixed size: Student t "
                                 f"intervals only, not --ci {ci_name} (use --ci t)")
        chosen = out.chosen_estimators(estimators, target_column is not None, "t")
        if estimators is None:  # the defaults, less those this mode cannot do without a given Q
            chosen = tuple(name for name in chosen if name not in DOUBLY_ROBUST)
        cli.check_evaluation_options(chosen, cli.IntervalMethod.t, confidence, clip, truncate,
                                     target_column is not None, None)
        with cli.spinner(f"evaluating the partitions of {logs} on {runner.name}"):
            result = evaluate_partitioned(logs, scored_by, chosen, executor=runner, columns=names or None, env=env,
                                          gamma=gamma, clip=clip, truncate=truncate, confidence=confidence)
    document = out.json_ready({"logs": str(logs), "env": None if env is None else env.id, **result.to_dict()})
    if json_output:
        for message in document["warnings"]:
            cli.say(cli.stderr, f"warning: {message}")
        cli.emit_json(document)
        return
    print_partitioned(document)


def print_partitioned(document: dict[str, Any]) -> None:
    from rich.console import Console

    from mcrl import _cli_output as out
    from mcrl.cli import say

    console = Console()
    say(console, f"{document['target']} on {document['n_episodes']:,} episodes ({document['n_steps']:,} steps) in "
                 f"{len(document['partitions'])} partitions, reduced on {document['executor']} with "
                 f"{document['workers']} workers in {document['seconds']:.2f} s ({document['passes']} passes)")
    console.print(out.estimates_table(document["estimates"]))
    console.print(out.diagnostics_table(document["diagnostics"]))
    for message in document["warnings"]:
        console.print("[bold yellow]warning[/]: ", end="")
        say(console, message)


def multiseed_evaluation(logs: Path, scored_by, env, runner, *, names, estimators, column_target: bool, ci: str,
                         confidence, gamma, clip, truncate, return_range, resamples, seed, seeds, json_output) -> None:
    from mcrl import _cli_output as out
    from mcrl import cli
    from mcrl._multiseed import evaluate_command
    from mcrl.ope._loading import load_for_evaluation

    chosen = out.chosen_estimators(estimators, column_target, ci)
    cli.check_evaluation_options(chosen, cli.IntervalMethod(ci), confidence, clip, truncate, column_target, None)
    with cli.spinner(f"reading {logs}"):
        loaded = load_for_evaluation(logs, scored_by, columns=names or None, env=env)
    header = {"logs": str(logs), "env": None if env is None else env.id, "target": loaded.data.target_name,
              "n_episodes": loaded.data.episodes.n_episodes, "n_steps": loaded.data.episodes.n_steps}
    evaluate_command(loaded.data, chosen, seeds=seeds, executor=runner, seed=seed, json_output=json_output,
                     header=header, confidence=confidence, ci=ci, gamma=gamma, clip=clip, truncate=truncate,
                     n_resamples=resamples, return_range=return_range)
