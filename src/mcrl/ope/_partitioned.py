"""Off-policy evaluation of a partitioned Parquet log (a folder of files, one partition per file) on many workers.

Each worker reads one partition and reduces it to the fixed-size sufficient statistics of
:mod:`mcrl.ope._streaming` (:class:`~mcrl.ope._stream_statistics.StreamStatistics`: per-time-step weighted sums in log
space, Welford moments of the per-episode terms, the wis sums, counts and extremes). Only those statistics travel
back, a few kilobytes per partition whatever its size. The driver merges them in file order
(:meth:`~mcrl.ope._stream_statistics.StreamStatistics.merged`: rows added at the larger log shift, moments by Chan,
Golub and LeVeque's pairwise update), which is exactly the streaming pass over the whole folder up to the order of float
additions; the merge order is fixed, so the result is the same bit for bit on any executor and worker count.
wpdis and wdr intervals take a second distributed pass: each worker computes its partition's influence moments with
the merged per-step normalisers (:meth:`~mcrl.ope._stream_statistics.StreamStatistics.influence_moments`), and the
driver adds them.

Partitions must hold whole episodes. Before any work is sent, the driver reads the first and last ``episode_id``
of every file (one column of two row groups per file): an episode whose rows continue into the next file is
refused with one line naming the episode and both files, integer ids that do not increase from file to file
likewise, and string ids after integer ids with the single-machine reader's message (ids are compared as that
reader compares them: string ids need not increase). Regrouping such episodes would need the rows of
neighbouring files on one worker, which is what partitioning avoids: write each episode into one file.

Not available here, with a clear error: ``--on-bad-episode skip`` (one quarantine file for the whole log), dr and
wdr with a Q model cross-fitted on the episodes (the folds are the even and odd positions of the whole log, and
Qs fitted on each partition are not those of the whole; give ``q_model``), bootstrap, Bernstein and HCOPE
intervals (they need every episode's terms: the intervals are Student t, as in streaming mode).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError, error_first_line
from mcrl.logs._quarantine import Skipped
from mcrl.ope._diagnostics import DiagnosticThresholds
from mcrl.ope._evaluation import Evaluation
from mcrl.ope._names import DOUBLY_ROBUST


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


# ---------------------------------------------------------------------------------------------------------------
# Partition boundaries


def first_and_last_id(file: Path, column: str) -> tuple[Any, Any] | None:
    """The first and last ``episode_id`` of a Parquet file as the log wrote them (ints or strings; None for a
    null, which the file's worker reports), or None if it has no rows, reading one column of its first and last
    non-empty row groups."""
    import pyarrow as pa

    from mcrl.logs._parquet import _parquet_file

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
    return first[0].as_py(), last[len(last) - 1].as_py()


def check_partition_boundaries(files: Sequence[Path], column: str = "episode_id") -> None:
    """McrlInputError if an episode continues from one file into the next, or integer ids do not increase across
    files, or string ids come after integer ids.

    Ids are compared as the single-machine reader compares them (:class:`~mcrl.logs._ids.EpisodeIds`): the first
    file's kind rules; string ids after integer ids are refused at the first row of their file (the reader's
    message), integer ids after string ids are read as strings. String ids need not increase. A null id is left
    to the file's worker, which reports its row.
    """
    previous = None
    strings = None  # True / False once a file's first id settles the kind
    for file in files:
        ids = first_and_last_id(file, column)
        if ids is None or ids[0] is None:
            previous = None if ids is not None else previous
            continue
        if strings is None:
            strings = isinstance(ids[0], str)
        elif not strings and isinstance(ids[0], str):
            raise McrlInputError(f"{file}: column episode_id, row 0: the id {ids[0]!r} is a string, but the earlier "
                                 "episode ids are integers; a log's ids are all integers or all strings")
        first_id, last_id = (str(i) if strings and i is not None else i for i in ids)
        if previous is not None:
            last_file, previous_last = previous
            if first_id == previous_last:
                raise McrlInputError(f"episode {first_id!r} straddles partitions {last_file.name} and {file.name}: "
                                     "each episode's rows must be in one file to evaluate the partitions apart")
            if not strings and first_id < previous_last:
                raise McrlInputError(f"episode ids must increase from file to file: {file.name} starts at episode "
                                     f"{first_id}, but {last_file.name} ended at episode {previous_last}")
        previous = None if last_id is None else (file, last_id)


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
        raise McrlInputError(f"{' and '.join(fitted)} with a Q cross-fitted on the episodes cannot be evaluated "
                             "partition by partition (the folds are positions in the whole log); give a Q "
                             "model, or leave them out of the estimators")
    return estimators


PartitionedEvaluation = Evaluation
"""The name of :class:`~mcrl.ope._evaluation.Evaluation` when partitioned evaluation returned a type of its own."""


def evaluate_partitioned(path: str | Path, target, estimators: Sequence[str] = ("ois", "wis", "pdis", "wpdis"), *,
                         executor=None, columns: Mapping[str, str] | None = None, env=None, state_space=None,
                         n_actions: int | None = None, gamma: float = 1.0, clip: float | None = None,
                         truncate: float | None = None, q_model: np.ndarray | None = None,
                         confidence_level: float = 0.95,
                         chunk_rows: int | None = None,
                         thresholds: DiagnosticThresholds | None = None) -> Evaluation:
    """Evaluate a folder of Parquet files, one partition per file, with the partitions reduced on ``executor``.

    Args:
        path: a folder of ``.parquet`` files (sorted by name, as the single-machine reader orders them), or one file.
        target: a :class:`~mcrl.TabularPolicy` or ``{"column": ...}``, as for
            :func:`~mcrl.ope._loading.iter_evaluation_chunks`.
        estimators: names among on-policy, ois, wis, pdis, wpdis, and dr / wdr with ``q_model``.
        executor: a :class:`~mcrl._core.executors.LocalExecutor` (default) or
        :class:`~mcrl._core.executors.RayExecutor`.
        columns, env, state_space, n_actions: as for the reader; the spaces are settled once, here, for all files.
        gamma, clip, truncate, q_model, confidence_level, thresholds: as for :func:`~mcrl.ope._streaming.evaluate_log`.
        chunk_rows: rows per chunk within a partition (memory per worker).

    The estimates equal :func:`~mcrl.ope._streaming.evaluate_log` on the folder up to the order of float additions.

    Raises:
        McrlInputError: an episode straddles two files, ids decrease across files, a bad row (one line naming the
            file and row), or an estimator this mode cannot do.
    """
    from mcrl._core.executors import LocalExecutor
    from mcrl.ope._loading import iter_evaluation_chunks
    from mcrl.ope._stream_statistics import DEFAULT_THRESHOLDS
    from mcrl.ope._streaming import STREAM_CHUNK_ROWS

    start_numba()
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
    return Evaluation(
        opened.target_name, merged.estimates(confidence_level), merged.diagnostics(thresholds), merged.n_episodes,
        merged.n_steps, sum(p.n_rows for p in parts), sum(p.n_episodes_read for p in parts), Skipped(), None,
        behavior_ids, tuple(opened.files), "parquet", "partitioned", passes, time.perf_counter() - start,
        episodes_per_file=tuple(p.statistics.n_episodes for p in parts), executor=executor.name,
        workers=executor.workers)


# ---------------------------------------------------------------------------------------------------------------
# The command line: ``mcrl evaluate`` with ``--seeds K`` or ``--executor``


