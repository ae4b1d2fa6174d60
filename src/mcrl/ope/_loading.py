"""Reading logged episodes for off-policy evaluation: Parquet, CSV or JSON Lines, scored by a target policy.

``load_for_evaluation(path, target)`` returns one :class:`~mcrl.ope._data.OffPolicyBatch` of every valid episode;
``iter_evaluation_chunks(path, target)`` yields the same episodes as OffPolicyBatch chunks of whole episodes, with
memory bounded by ``chunk_rows`` plus the longest episode (for logs larger than memory). Both read

* Parquet (a file, or a folder of ``.parquet`` files) in the format of ``docs/log-format.md``, CSV, and JSON Lines
  (one JSON object per row), optionally compressed (``.gz``, ``.bz2``, ``.zst``);
* under the caller's column names (``columns={"episode_id": "session", "action": "act"}``);
* with the target policy's ``log pi(A_t | S_t)`` from a policy table, or from a column of the logs that holds
  precomputed probabilities (``{"column": "target_prob"}``) or log-probabilities (``{"column": "target_logp"}``),
  checked against ``target_prob_0 .. target_prob_{k-1}`` when the logs carry every action's probability;
* with an optional ``behavior_policy_id`` column for logs that mix several behaviour policies.

Every rule of ``mcrl._logs`` applies, plus: every step's behaviour probability is known, target probabilities are
in [0, 1] (log-probabilities <= 0) and the target policy knows each logged state, and an episode has one
behaviour policy id. A broken rule is one McrlInputError line naming the file, column, episode and row; with
``on_bad_episode="skip"`` the episode is instead written to a quarantine Parquet file and counted (rows read =
rows kept + rows quarantined). Problems that belong to no episode (a missing column, an unreadable file, a row
without an episode id) fail in both modes. ``docs/ope-input.md`` is the user's guide.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json
import pyarrow.parquet as pq

from mcrl._episodes import EpisodeBatch
from mcrl._errors import McrlInputError
from mcrl._logs import (
    ARROW_TYPES,
    BEHAVIOR_COLUMNS,
    DEFAULT_CHUNK_ROWS,
    FLAG,
    INTEGER,
    LABEL,
    NUMBER,
    OBSERVATION,
    PROBABILITY,
    RESERVED_COLUMNS,
    Check,
    CleanBlock,
    EpisodeBlock,
    LogColumns,
    Piece,
    StepRows,
    behavior_columns_present,
    check_chunk_rows,
    check_column_names,
    check_n_actions,
    check_schema,
    clean_block,
    complete_episode_blocks,
    converted,
    decode_rows,
    describe_value,
    error_first_line,
    inferred_state_space,
    log_files,
    missing_behavior_error,
    missing_column_error,
    observed_maxima,
    parquet_pieces,
    parquet_schemas,
    recorded_layout,
)
from mcrl._policies import PROBABILITY_TOLERANCE, TabularPolicy
from mcrl._spaces import StateSpace
from mcrl.ope._data import OffPolicyBatch

POLICY_ID = "behavior_policy_id"
TARGET_COLUMNS = ("target_prob", "target_logp")
ACTION_PROBABILITY = re.compile(r"target_prob_(\d+)")
"""``target_prob_<a>``: the target policy's probability of action ``a`` in the step's state."""
OPE_COLUMNS = (POLICY_ID, *TARGET_COLUMNS)
QUARANTINE_REASON = "quarantine_reason"
ON_BAD_EPISODE = ("error", "skip")
SKIPPED_LISTED = 10_000
"""At most this many (episode_id, reason) pairs are kept in memory; the quarantine file has every episode."""

COMPRESSION_SUFFIXES = (".gz", ".bz2", ".zst")
FORMAT_SUFFIXES = {".parquet": "parquet", ".csv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl"}
JSON_BLOCK_BYTES = 1 << 22
EVALUATION_CHUNK_ROWS = 1 << 18
"""Rows per chunk by default. Peak memory grows with it (an 82-million-step Blackjack log streams in 460 MB RSS
at 2^18, 900 MB at 2^20, of which about 190 MB is the interpreter and its libraries); speed does not."""


# ---------------------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Skipped:
    """Episodes set aside by ``on_bad_episode="skip"``.

    Attributes:
        n_episodes: how many episodes (runs of rows with one ``episode_id``) were set aside.
        n_rows: how many rows they had.
        episodes: ``(episode_id, reason)`` of the first :data:`SKIPPED_LISTED` of them, in log order; the reason
            is the one-line message of the episode's first problem.
    """

    n_episodes: int = 0
    n_rows: int = 0
    episodes: tuple[tuple[int, str], ...] = ()


@dataclass(frozen=True, eq=False)
class LoadedLogs:
    """Logs read for off-policy evaluation.

    Attributes:
        data: the valid episodes with the target's log-probabilities.
        n_rows: rows read (``data.episodes.n_steps + skipped.n_rows``).
        n_episodes_read: episodes read (``data.episodes.n_episodes + skipped.n_episodes``).
        skipped: the episodes set aside (none unless ``on_bad_episode="skip"``).
        quarantine_path: the Parquet file holding the episodes set aside (written, possibly with no rows, in skip
            mode), else None.
        behavior_policy_ids: behaviour policy id -> number of episodes kept, in order of first appearance; empty
            if the logs have no ``behavior_policy_id`` column.
        episode_behavior_policy: int64 ``[n_episodes]``, each episode's position in ``behavior_policy_ids``, or
            None without the column.
        files: the files read, in order.
        format: ``"parquet"``, ``"csv"`` or ``"jsonl"``.
    """

    data: OffPolicyBatch
    n_rows: int
    n_episodes_read: int
    skipped: Skipped
    quarantine_path: Path | None
    behavior_policy_ids: dict[str, int]
    episode_behavior_policy: np.ndarray | None
    files: tuple[Path, ...]
    format: str


def load_for_evaluation(path: str | Path, target, *, columns: Mapping[str, str] | None = None,
                        on_bad_episode: str = "error", quarantine_path: str | Path | None = None,
                        state_space: StateSpace | None = None, n_actions: int | None = None, env=None,
                        chunk_rows: int = EVALUATION_CHUNK_ROWS) -> LoadedLogs:
    """Read a log for off-policy evaluation (see :func:`iter_evaluation_chunks` for the arguments).

    Raises McrlInputError at the first bad row (``on_bad_episode="error"``), or if every episode was set aside.
    """
    chunks = iter_evaluation_chunks(
        path, target, columns=columns, on_bad_episode=on_bad_episode, quarantine_path=quarantine_path,
        state_space=state_space, n_actions=n_actions, env=env, chunk_rows=chunk_rows,
    )
    parts = list(chunks.batches_with_policy_codes())
    if not parts:
        raise McrlInputError(
            f"{chunks.path}: no episode is left to evaluate: all {chunks.n_episodes_read} episodes were set aside "
            f"(see {chunks.quarantine_path})"
        )
    data = concatenated([batch for batch, _ in parts])
    episode_policy = None
    if chunks.has_policy_ids:
        position = {name: k for k, name in enumerate(chunks.behavior_policy_ids)}
        lookup = np.array([position.get(name, -1) for name in chunks.policy_names], np.int64)
        episode_policy = lookup[np.concatenate([codes for _, codes in parts])]
    return LoadedLogs(
        data, chunks.n_rows, chunks.n_episodes_read, chunks.skipped, chunks.quarantine_path,
        chunks.behavior_policy_ids, episode_policy, chunks.files, chunks.format,
    )


def iter_evaluation_chunks(path: str | Path, target, *, columns: Mapping[str, str] | None = None,
                           on_bad_episode: str = "error", quarantine_path: str | Path | None = None,
                           state_space: StateSpace | None = None, n_actions: int | None = None, env=None,
                           chunk_rows: int = EVALUATION_CHUNK_ROWS) -> EvaluationChunks:
    """The episodes of a log as OffPolicyBatch chunks of whole episodes (iterate the result).

    Args:
        path: a ``.parquet`` file or a folder of them, a ``.csv`` file, or a JSON Lines file (``.jsonl``,
            ``.ndjson``, ``.json``); CSV and JSON Lines may be compressed (``.gz``, ``.bz2``, ``.zst``).
        target: a :class:`~mcrl.TabularPolicy` over the logs' state space, or ``{"column": "target_prob"}`` /
            ``{"column": "target_logp"}`` (optionally with ``"name"``) for precomputed target probabilities or
            log-probabilities of the logged actions.
        columns: canonical column name -> the logs' column name, for logs whose columns are named otherwise.
        on_bad_episode: ``"error"`` (raise at the first bad row) or ``"skip"`` (set bad episodes aside).
        quarantine_path: the Parquet file for the episodes set aside; required with ``"skip"``.
        state_space, n_actions, env: the spaces of the logs (``env`` is an :class:`~mcrl.envs.Environment`); all
            that are given, the target policy's and the Parquet metadata's must agree. Without any, they are
            inferred (see ``docs/ope-input.md``).
        chunk_rows: rows per chunk (a chunk holds whole episodes: about this many rows, more for a long episode).

    Opening checks the files, columns and spaces at once; rows are checked as the chunks are read. The counts
    (``n_rows``, ``skipped``, ...) are complete once the iteration ends.
    """
    return EvaluationChunks(
        Path(path), target, columns=columns, on_bad_episode=on_bad_episode, quarantine_path=quarantine_path,
        state_space=state_space, n_actions=n_actions, env=env, chunk_rows=chunk_rows,
    )


# ------------------------------------------------------------------------------------------------- the stream


class EvaluationChunks:
    """The chunks of :func:`iter_evaluation_chunks`: iterating yields OffPolicyBatch chunks of whole episodes.

    Attributes (settled when opened):
        path, files, format: what is read.
        state_space, n_actions: the logs' spaces.
        columns: the columns read (canonical names, kinds and the logs' names).
        target_name: the target policy's label.
        on_bad_episode, quarantine_path, chunk_rows: as given.

    Attributes (complete after an iteration):
        n_rows, n_episodes_read, skipped, behavior_policy_ids: as in :class:`LoadedLogs`.
    """

    def __init__(self, path: Path, target, *, columns: Mapping[str, str] | None, on_bad_episode: str,
                 quarantine_path: str | Path | None, state_space: StateSpace | None, n_actions: int | None, env,
                 chunk_rows: int):
        self.path = path
        self.chunk_rows = check_chunk_rows(chunk_rows)
        if on_bad_episode not in ON_BAD_EPISODE:
            raise McrlInputError(f"on_bad_episode must be 'error' or 'skip', got {on_bad_episode!r}")
        self.on_bad_episode = on_bad_episode
        names = checked_mapping(columns)
        self._target = checked_target(target)
        self._source = open_source(path)
        self.files, self.format = self._source.files, self._source.format
        self.quarantine_path = checked_quarantine_path(quarantine_path, on_bad_episode, path, self.files)
        layout = settled_layout(self._source, names, self._target, state_space, n_actions, env)
        self.state_space, self.n_actions, self.columns, self._target = layout
        self.target_name = self._target.name(self.columns)
        self.has_policy_ids = POLICY_ID in self.columns.kinds
        self._restart()

    def _restart(self) -> None:
        self.policy_names: list[str] = []
        self._codes: dict[str, int] = {}
        self.n_rows = self.n_episodes_read = 0
        self.skipped = Skipped()
        self.behavior_policy_ids: dict[str, int] = {}

    def __iter__(self) -> Iterator[OffPolicyBatch]:
        for batch, _ in self.batches_with_policy_codes():
            yield batch

    @property
    def policy_tables(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(defined, log pi)`` of a target policy table whose clean blocks the compiled scan may take whole (a
        Parquet source, no behaviour policy ids, every ``log pi`` in ``[-inf, 0]``), else None."""
        if self.format != "parquet" or self.has_policy_ids or not isinstance(self._target, PolicyTarget) \
                or not self._target.log_probs_in_range:
            return None
        return self._target.policy.defined, self._target.log_probs

    @property
    def target_probs(self) -> np.ndarray | None:
        return self._target.probs

    def fused_chunks(self, scan) -> Iterator:
        """The chunks of an iteration, where each block of whole episodes that ``scan(piece, columns,
        largest_before, scan.prepared(piece, columns))`` takes (a clean block, whose statistics it added while
        checking it) is yielded as what it returns, with ``n_episodes``, ``n_steps`` and ``largest_id``; the other
        blocks are checked and yielded as OffPolicyBatch chunks as usual. The blocks are read, and ``prepared``,
        one ahead in a worker thread (:func:`~mcrl.ope._streaming.prefetched`), so ``scan`` (a compiled kernel
        that releases the GIL) overlaps the reading. Needs :attr:`policy_tables`."""
        for batch, _ in self.batches_with_policy_codes(scan):
            yield batch

    def batches_with_policy_codes(self, scan=None) -> Iterator[tuple[OffPolicyBatch, np.ndarray | None]]:
        """Each chunk with its episodes' behaviour policy codes (indices into ``policy_names``; None without the
        column). The counts restart with every iteration. ``scan``: see :meth:`fused_chunks`."""
        self._restart()
        quarantine = Quarantine(self.quarantine_path, self.columns) if self.on_bad_episode == "skip" else None
        try:
            for block in self._checked_blocks(scan):
                if not isinstance(block, EpisodeBlock | CleanBlock):
                    yield block, None
                    continue
                first_bad = block.first_failed_rows()
                bad = first_bad >= 0
                if bad.any():
                    if quarantine is None:
                        raise block.first_error()
                    self._set_aside(block, first_bad, quarantine)
                if not bad.all():
                    kept = self._kept(block, ~bad)
                    del block  # hold no reference to the block while the next piece is read
                    yield kept
            if self.n_rows == 0:
                raise McrlInputError(f"{self.files[0]}: the episode log is empty (no rows)")
        except BaseException:
            if quarantine is not None:
                quarantine.abort()
            raise
        if quarantine is not None:
            quarantine.commit()

    def _checked_blocks(self, scan=None) -> Iterator:
        """The log's blocks of whole episodes with every check done, counted as read (and the results of
        ``scan``, see :meth:`fused_chunks`)."""
        largest_id = None
        if scan is not None and not scan.parallel_decode:
            pieces = self._source.pieces(self.columns, self.chunk_rows, parallel_decode=False)
        else:
            pieces = self._source.pieces(self.columns, self.chunk_rows)
        policy_tables = (self._target.policy.defined, self._target.log_probs) \
            if isinstance(self._target, PolicyTarget) and not self.has_policy_ids else None
        blocks = ((piece, next_id, None) for piece, next_id in
                  complete_episode_blocks(pieces, self.columns, self.chunk_rows))
        if scan is not None:  # a worker thread reads and prepares the next block while ``scan`` takes this one
            from mcrl.ope._streaming import prefetched

            blocks = prefetched((piece, next_id, scan.prepared(piece, self.columns)) for piece, next_id, _ in blocks)
        for piece, next_id, prepared in blocks:
            scanned = None if scan is None else scan(piece, self.columns, largest_id, prepared)
            if scanned is not None:
                largest_id = scanned.largest_id
                self.n_rows += scanned.n_steps
                self.n_episodes_read += scanned.n_episodes
                del piece, prepared  # hold no reference to the block while the next one is read
                yield scanned
                del scanned
                continue
            block = None if policy_tables is None or scan is not None else \
                clean_block(piece, self.columns, self.state_space, self.n_actions, largest_id, policy_tables)
            if block is None:
                rows = self._scored(decode_rows(piece, self.columns, self.state_space, self.n_actions))
                block = EpisodeBlock(rows, self.columns, largest_id, next_id, self._episode_checks)
                del rows
            largest_id = block.largest_id
            self.n_rows += len(block)
            self.n_episodes_read += block.n_runs
            del piece, prepared
            yield block
            del block

    def _set_aside(self, block: EpisodeBlock, first_bad: np.ndarray, quarantine: Quarantine) -> None:
        """Write the bad runs of a block to the quarantine file and count them."""
        bad = first_bad >= 0
        reasons = [block.message(int(row)) for row in first_bad[bad]]
        quarantine.write(block, bad, reasons)
        listed = self.skipped.episodes
        listed += tuple(zip(block.run_ids[bad].tolist(), reasons, strict=True))[:SKIPPED_LISTED - len(listed)]
        self.skipped = Skipped(self.skipped.n_episodes + int(bad.sum()),
                               self.skipped.n_rows + int(np.diff(block.run_offsets)[bad].sum()), listed)

    # ------------------------------------------------------------------------------------ per rows and blocks

    def _scored(self, rows: StepRows) -> StepRows:
        """The rows with the evaluation's checks and columns: ``target_logp`` and, with the column,
        ``behavior_policy`` (a code per row, -1 where null)."""
        table = rows.table
        behavior = self.columns.behavior
        unknown = np.logical_and.reduce([_nulls(table.column(name)) for name in behavior])
        checks = [Check(self.columns.label(*behavior), unknown, lambda i: (
            "the behaviour probability is unknown (null); off-policy evaluation needs b(A_t | S_t) on every step"))]
        target_checks, target_logp = self._target.score(rows, self.columns, self.state_space)
        checks += target_checks
        extra = {"target_logp": target_logp}
        if self.has_policy_ids:
            codes = self._policy_codes(table.column(POLICY_ID))
            checks.append(Check(self.columns.label(POLICY_ID), codes < 0, lambda i: "value is missing (null)"))
            extra["behavior_policy"] = codes
        return rows.with_checks(checks, **extra)

    def _policy_codes(self, column: pa.ChunkedArray) -> np.ndarray:
        """int64 ``[n]``: each row's behaviour policy id as a code (first appearance order), -1 where null."""
        encoded = pc.dictionary_encode(column.combine_chunks())
        names = encoded.dictionary.to_pylist()
        for name in names:
            if name not in self._codes:
                self._codes[name] = len(self.policy_names)
                self.policy_names.append(name)
        lookup = np.array([self._codes[name] for name in names] + [-1], np.int64)
        indices = encoded.indices.fill_null(len(names)).to_numpy(zero_copy_only=False)
        return lookup[indices]

    def _episode_checks(self, block: EpisodeBlock) -> list[Check]:
        """An episode has one behaviour policy id."""
        if not self.has_policy_ids:
            return []
        codes = block.columns["behavior_policy"]
        previous = np.concatenate([codes[:1], codes[:-1]])
        changed = ~block.run_start & (codes != previous) & (codes >= 0) & (previous >= 0)
        names = self.policy_names
        return [Check(self.columns.label(POLICY_ID), changed, lambda i: (
            f"behaviour policy id {names[codes[i]]!r} differs from {names[previous[i]]!r} on the episode's earlier "
            f"steps; an episode has one behaviour policy"))]

    def _kept(self, block: EpisodeBlock, keep: np.ndarray) -> tuple[OffPolicyBatch, np.ndarray | None]:
        """The kept runs of a block as an OffPolicyBatch, and their behaviour policy codes (counted)."""
        columns = block.columns
        lengths = np.diff(block.run_offsets)
        rows = slice(None) if keep.all() else np.repeat(keep, lengths)
        parts = (np.concatenate([[0], np.cumsum(lengths[keep])]), columns["state"][rows], columns["action"][rows],
                 columns["reward"][rows], columns["terminated"][rows], columns["truncated"][rows],
                 columns["behavior_logp"][rows], self.state_space, self.n_actions, block.run_ids[keep])
        if isinstance(block, CleanBlock) and self._target.log_probs_in_range:  # every value passed the scan
            batch = OffPolicyBatch.trusted(EpisodeBatch.trusted(*parts), columns["target_logp"], self._target.probs,
                                           self.target_name)
        else:
            batch = OffPolicyBatch(EpisodeBatch(*parts), columns["target_logp"][rows], self._target.probs,
                                   self.target_name)
        if not self.has_policy_ids:
            return batch, None
        codes = columns["behavior_policy"][block.run_offsets[:-1][keep]]
        _, first, counts = np.unique(codes, return_index=True, return_counts=True)
        for k in np.argsort(first):  # ids in the order their first kept episode comes
            name = self.policy_names[codes[first[k]]]
            self.behavior_policy_ids[name] = self.behavior_policy_ids.get(name, 0) + int(counts[k])
        return batch, codes


def concatenated(batches: Sequence[OffPolicyBatch]) -> OffPolicyBatch:
    """One OffPolicyBatch holding ``batches`` in order (episode ids kept)."""
    if len(batches) == 1:
        return batches[0]
    parts = [batch.episodes for batch in batches]
    lengths = np.concatenate([part.lengths for part in parts])

    def column(name: str) -> np.ndarray:
        return np.concatenate([getattr(part, name) for part in parts])

    first = parts[0]
    episodes = EpisodeBatch(
        np.concatenate([[0], np.cumsum(lengths)]), column("state"), column("action"), column("reward"),
        column("terminated"), column("truncated"), column("behavior_logp"), first.state_space, first.n_actions,
        column("episode_id"),
    )
    return OffPolicyBatch(episodes, np.concatenate([batch.target_logp for batch in batches]),
                          batches[0].target_probs, batches[0].target_name)


# ------------------------------------------------------------------------------------------------- the target


@dataclass(frozen=True, eq=False)
class PolicyTarget:
    """A target policy table: ``log pi(A_t | S_t)`` looked up, and every logged state must be defined."""

    policy: TabularPolicy

    @property
    def probs(self) -> np.ndarray:
        return self.policy.probs

    def name(self, columns: LogColumns) -> str:
        return self.policy.name

    def score(self, rows: StepRows, columns: LogColumns, state_space: StateSpace) -> tuple[list[Check], np.ndarray]:
        """The check that the policy defines every logged state, and ``log pi(A_t | S_t)``, float64 ``[n]``."""
        state, action = rows.columns["state"], rows.columns["action"]
        policy = self.policy
        undefined = ~policy.defined[state]
        check = Check(columns.label(*state_space.names), undefined, lambda i: (
            f"the target policy {policy.name} does not define state {json.dumps(state_space.to_json(int(state[i])))}"))
        return [check], self.log_probs[state, action]

    @functools.cached_property
    def log_probs(self) -> np.ndarray:
        """float64 ``[n_states, n_actions]``: ``log pi(a | s)`` (the values of ``TabularPolicy.log_prob``)."""
        with np.errstate(divide="ignore"):
            return np.log(self.policy.probs)

    @functools.cached_property
    def log_probs_in_range(self) -> bool:
        """Whether every ``log pi(a | s)`` is in ``[-inf, 0]`` (what OffPolicyBatch checks row by row)."""
        return not (np.isnan(self.log_probs) | (self.log_probs > 1e-12)).any()


@dataclass(frozen=True, eq=False)
class ColumnTarget:
    """Target probabilities (``target_prob``) or log-probabilities (``target_logp``) of the logged actions, from a
    column of the logs. With ``action_columns`` (``target_prob_0 .. target_prob_{k-1}``, every action's
    probability) their rows must sum to 1 and agree with the column, which may then be absent (``target_prob`` is
    then read from them)."""

    column: str
    label: str | None = None
    action_columns: tuple[str, ...] = field(default=())

    @property
    def probs(self) -> None:
        return None  # no policy table: doubly robust estimators need one

    def name(self, columns: LogColumns) -> str:
        return self.label or columns.names.get(self.column, self.column)

    def score(self, rows: StepRows, columns: LogColumns, state_space: StateSpace) -> tuple[list[Check], np.ndarray]:
        checks, target_logp = [], None
        if self.column in columns.kinds:
            checks, target_logp = target_column_checks(rows.table, self.column, columns)
        if self.action_columns:
            more, taken = action_probability_checks(rows, self.action_columns, columns)
            checks += more
            if target_logp is None:
                with np.errstate(divide="ignore", invalid="ignore"):
                    target_logp = np.log(taken)
            else:
                checks.append(agreement_check(rows, self.column, target_logp, taken, self.action_columns, columns))
        # Rows that fail a check may hold anything (they are never kept); OffPolicyBatch needs [-inf, 0].
        failed = np.logical_or.reduce([check.failed for check in checks])
        return checks, np.where(failed, -np.inf, target_logp)


def target_column_checks(table: pa.Table, column: str, columns: LogColumns) -> tuple[list[Check], np.ndarray]:
    """The checks of ``target_prob`` (in [0, 1]) or ``target_logp`` (<= 0; -inf is probability 0), and
    ``log pi(A_t | S_t)`` from it."""
    values, given = table.column(column).to_numpy(), ~_nulls(table.column(column))
    label = columns.label(column)
    checks = [Check(label, ~given, lambda i: "value is missing (null)")]
    if column == "target_logp":
        checks.append(Check(label, given & ~(values <= 0), lambda i: f"target log-probability {values[i]} is not <= 0"))
        return checks, values
    checks.append(Check(label, given & ~((values >= 0) & (values <= 1)),
                        lambda i: f"target probability {values[i]} is not in [0, 1]"))
    with np.errstate(divide="ignore", invalid="ignore"):
        return checks, np.log(values)


def action_probability_checks(rows: StepRows, action_columns: Sequence[str], columns: LogColumns
                              ) -> tuple[list[Check], np.ndarray]:
    """The checks of every action's target probability (each in [0, 1], summing to 1 within 1e-6), and the
    probability of the logged action, float64 ``[n]``."""
    table = rows.table
    probs = np.stack([table.column(name).to_numpy() for name in action_columns], axis=1)
    checks = []
    for a, name in enumerate(action_columns):
        missing = _nulls(table.column(name))
        checks.append(Check(columns.label(name), missing, lambda i: "value is missing (null)"))
        checks.append(Check(columns.label(name), ~((probs[:, a] >= 0) & (probs[:, a] <= 1)) & ~missing,
                            lambda i, a=a: f"target probability {probs[i, a]} is not in [0, 1]"))
    sums = probs.sum(axis=1)
    checks.append(Check(columns.label(*action_columns), np.abs(sums - 1) > PROBABILITY_TOLERANCE, lambda i: (
        f"target probabilities sum to {sums[i]:.10g}, not 1 (within {PROBABILITY_TOLERANCE})")))
    return checks, probs[np.arange(len(rows)), rows.columns["action"]]


def agreement_check(rows: StepRows, column: str, target_logp: np.ndarray, taken: np.ndarray,
                    action_columns: Sequence[str], columns: LogColumns) -> Check:
    """``exp(log pi(A_t | S_t))`` from the target column must equal ``target_prob_<A_t>`` within 1e-6."""
    action, values = rows.columns["action"], rows.table.column(column).to_numpy()
    with np.errstate(over="ignore", invalid="ignore"):
        disagree = np.abs(np.exp(target_logp) - taken) > PROBABILITY_TOLERANCE
    what = "probability" if column == "target_prob" else "log-probability"
    return Check(columns.label(column), disagree, lambda i: (
        f"target {what} {values[i]} disagrees with {columns.names[action_columns[action[i]]]!r} = {taken[i]} for "
        f"action {action[i]}"))


def checked_target(target) -> PolicyTarget | ColumnTarget:
    """The target as given: a policy table or a column spec."""
    if isinstance(target, TabularPolicy):
        return PolicyTarget(target)
    if isinstance(target, Mapping):
        unknown = [key for key in target if key not in ("column", "name")]
        column = target.get("column")
        label = target.get("name")
        if unknown or column not in TARGET_COLUMNS or not isinstance(label, str | None):
            raise McrlInputError(
                f"target {dict(target)!r}: a column target is {{'column': 'target_prob'}} or "
                f"{{'column': 'target_logp'}}, optionally with a 'name'"
            )
        return ColumnTarget(column, label)
    raise McrlInputError(
        f"target must be a TabularPolicy or {{'column': 'target_prob' | 'target_logp'}}, got {type(target).__name__}"
    )


# ------------------------------------------------------------------------------ columns, spaces and the layout


def checked_mapping(columns: Mapping[str, str] | None) -> dict[str, str]:
    """The caller's column names (their keys are checked once the state space is known)."""
    if columns is None:
        return {}
    if not isinstance(columns, Mapping):
        raise McrlInputError(f"columns must map canonical column names to the logs' names, got {columns!r}")
    for key, value in columns.items():
        if not isinstance(key, str) or not isinstance(value, str) or not value:
            raise McrlInputError(f"columns: {key!r} -> {value!r}: both must be non-empty column names")
    return dict(columns)


def canonical_names(state_space: StateSpace | None) -> list[str]:
    """The names a column mapping may use (observation names only with a known state space)."""
    observations = list(state_space.names) if state_space is not None else []
    return ["episode_id", "t", *observations, "action", "reward", "terminated", "truncated", *BEHAVIOR_COLUMNS,
            *OPE_COLUMNS]


def check_mapping_keys(names: Mapping[str, str], state_space: StateSpace | None) -> None:
    valid = canonical_names(state_space)
    for key in names:
        if key not in valid and not ACTION_PROBABILITY.fullmatch(key):
            hint = "" if state_space is not None else \
                " (observation columns can be renamed only when the state space is known: pass env or state_space)"
            raise McrlInputError(
                f"columns: unknown column name {key!r}; valid names are {', '.join(valid)}, target_prob_<a>{hint}"
            )


@dataclass(frozen=True)
class Candidate:
    """One source's word on the state space or the number of actions."""

    source: str
    value: Any


def settled(what: str, candidates: Sequence[Candidate]) -> Any:
    """The value all sources that say something agree on (None if none does)."""
    given = [candidate for candidate in candidates if candidate.value is not None]
    for other in given[1:]:
        if other.value != given[0].value:
            raise McrlInputError(
                f"{other.source} has {what} {describe_value(other.value)}, but {given[0].source} has "
                f"{describe_value(given[0].value)}"
            )
    return given[0].value if given else None


def settled_layout(source, names: dict[str, str], target, state_space: StateSpace | None, n_actions: int | None,
                   env) -> tuple[StateSpace, int, LogColumns, PolicyTarget | ColumnTarget]:
    """The logs' state space, number of actions and columns, and the target with its columns: from every source
    that says something, else inferred from the data. Checks that the files have the columns."""
    file, file_columns = source.files[0], source.column_names()
    recorded = source.recorded()
    if env is not None and recorded.get("env_id") is not None and recorded["env_id"] != env.id:
        raise McrlInputError(f"{file}: the log was recorded in {recorded['env_id']}, not {env.id}")
    check_n_actions(n_actions)
    if isinstance(target, ColumnTarget):
        action_columns = action_probability_columns(file_columns, names, file)
        target = dataclasses.replace(target, action_columns=tuple(action_columns))
    state_space, n_actions = settled_spaces(file, recorded, target, state_space, n_actions, env)
    check_mapping_keys(names, state_space)
    if state_space is not None:
        check_column_names(state_space)
        observations = list(state_space.names)
    else:
        observations = inferred_observation_names(file_columns, names, file)
    extra = evaluation_columns(target, names, file_columns, file)
    columns = LogColumns.of(observations, source.behavior_columns(names), names, extra)
    source.check_columns(columns)
    if state_space is None or n_actions is None:
        pieces = source.pieces(columns.subset(["episode_id", *observations, "action"]), DEFAULT_CHUNK_ROWS)
        largest = observed_maxima(pieces, columns, [*observations, "action"])
        state_space = state_space or inferred_state_space(observations, [largest[name] for name in observations])
        n_actions = n_actions or largest["action"] + 1
    return state_space, n_actions, columns, target


def settled_spaces(file: Path, recorded: dict[str, Any], target, state_space: StateSpace | None,
                   n_actions: int | None, env) -> tuple[StateSpace | None, int | None]:
    """What the arguments, the environment, the target (its policy table or ``target_prob_<a>`` columns) and the
    log's metadata say the spaces are; McrlInputError if two disagree."""
    policy = target.policy if isinstance(target, PolicyTarget) else None
    action_columns = getattr(target, "action_columns", ())
    environment = f"environment {getattr(env, 'id', '')}"
    policy_name = f"target policy {getattr(policy, 'name', '')}"
    state_space = settled("state space", [
        Candidate("the state_space argument", state_space),
        Candidate(environment, getattr(env, "state_space", None)),
        Candidate(policy_name, getattr(policy, "state_space", None)),
        Candidate(f"{file}'s metadata", recorded.get("state_space")),
    ])
    n_actions = settled("number of actions", [
        Candidate("the n_actions argument", n_actions),
        Candidate(environment, getattr(env, "n_actions", None)),
        Candidate(policy_name, getattr(policy, "n_actions", None)),
        Candidate(f"{file}'s metadata", recorded.get("n_actions")),
        Candidate(f"{file}'s target_prob_<a> columns", len(action_columns) or None),
    ])
    return state_space, n_actions


def evaluation_columns(target, names: Mapping[str, str], file_columns: Sequence[str], file: Path) -> dict[str, str]:
    """The columns read besides the standard ones (name -> kind): ``behavior_policy_id`` if the logs have it, and
    the target's columns; McrlInputError if the target's column is missing."""
    extra = {POLICY_ID: LABEL} if names.get(POLICY_ID, POLICY_ID) in file_columns else {}
    if not isinstance(target, ColumnTarget):
        return extra
    if names.get(target.column, target.column) in file_columns:
        extra[target.column] = PROBABILITY
    elif not (target.column == "target_prob" and target.action_columns):
        raise missing_column_error(file, LogColumns.of([], names=dict(names)).label(target.column), file_columns)
    return extra | dict.fromkeys(target.action_columns, PROBABILITY)


def inferred_observation_names(file_columns: Sequence[str], names: Mapping[str, str], file: Path) -> list[str]:
    """The logs' columns that no other role uses: the observation components of a log without a state space."""
    used = set(names.values()) | set(RESERVED_COLUMNS) | set(OPE_COLUMNS) | {QUARANTINE_REASON}
    observations = [name for name in file_columns if name not in used and not ACTION_PROBABILITY.fullmatch(name)]
    if not observations:
        raise McrlInputError(f"{file}: missing observation columns (the file has {', '.join(file_columns)})")
    return observations


def action_probability_columns(file_columns: Sequence[str], names: Mapping[str, str], file: Path) -> list[str]:
    """``target_prob_0 .. target_prob_{k-1}`` if the logs have them (all of them, or an error), else ``[]``."""
    canonical_of_file = {value: key for key, value in names.items()}
    actions = sorted(int(match.group(1)) for name in file_columns
                     if (match := ACTION_PROBABILITY.fullmatch(canonical_of_file.get(name, name))))
    if not actions:
        return []
    if actions != list(range(len(actions))):
        missing = min(set(range(max(actions) + 1)) - set(actions))
        raise McrlInputError(
            f"{file}: the logs have target probability columns for actions {actions} but not "
            f"{names.get(f'target_prob_{missing}', f'target_prob_{missing}')!r}; they must be target_prob_0 .. "
            f"target_prob_<k-1>, one per action"
        )
    return [f"target_prob_{a}" for a in actions]


def checked_quarantine_path(quarantine_path, on_bad_episode: str, path: Path, files: Sequence[Path]) -> Path | None:
    if on_bad_episode != "skip":
        return None
    if quarantine_path is None:
        raise McrlInputError("on_bad_episode='skip' needs quarantine_path, the Parquet file for the episodes set "
                             "aside")
    quarantine = Path(quarantine_path)
    if any(quarantine.resolve() == file.resolve() for file in files):
        raise McrlInputError(f"quarantine file {quarantine} is one of the log's files")
    if path.is_dir() and quarantine.resolve().parent == path.resolve() and quarantine.suffix == ".parquet":
        raise McrlInputError(f"quarantine file {quarantine} is inside the log folder {path}, where it would be read "
                             f"as part of the log next time")
    if not quarantine.parent.is_dir():
        raise McrlInputError(f"quarantine file {quarantine}: the folder {quarantine.parent} does not exist")
    return quarantine


class Quarantine:
    """The Parquet file of the episodes set aside: the columns read, under the logs' names and in the types of
    their kinds (null where a value was unreadable), plus ``quarantine_reason``. Written to ``<path>.partial``
    and renamed when the read ends, or removed if it fails."""

    def __init__(self, path: Path, columns: LogColumns):
        self.path = path
        self.partial = path.with_name(path.name + ".partial")
        self.canonical = []
        for column in columns.kinds:  # a column of the logs read under two names is written once
            if columns.names[column] not in [columns.names[c] for c in self.canonical]:
                self.canonical.append(column)
        self.names = [columns.names[column] for column in self.canonical]
        types = [ARROW_TYPES[columns.kinds[column]] for column in self.canonical]
        self.schema = pa.schema([*zip(self.names, types, strict=True), (QUARANTINE_REASON, pa.string())])
        try:
            self.writer = pq.ParquetWriter(self.partial, self.schema)
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{path}: cannot write the quarantine file ({error})") from None

    def write(self, block: EpisodeBlock, bad: np.ndarray, reasons: list[str]) -> None:
        lengths = np.diff(block.run_offsets)
        rows = block.rows.table.filter(pa.array(np.repeat(bad, lengths)))
        arrays = [rows.column(column) for column in self.canonical]
        arrays.append(pa.array(np.repeat(np.array(reasons, dtype=object), lengths[bad]), pa.string()))
        self.writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))

    def commit(self) -> None:
        self.writer.close()
        os.replace(self.partial, self.path)

    def abort(self) -> None:
        self.writer.close()
        self.partial.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------------- sources


def log_format(path: Path) -> str:
    """``"parquet"``, ``"csv"`` or ``"jsonl"`` from the path's suffix (a folder is Parquet)."""
    if path.is_dir():
        return "parquet"
    name = path.name.lower()
    compressed = next((suffix for suffix in COMPRESSION_SUFFIXES if name.endswith(suffix)), "")
    stem = name[:len(name) - len(compressed)]
    found = next((kind for suffix, kind in FORMAT_SUFFIXES.items() if stem.endswith(suffix)), None)
    if found is None or (compressed and found == "parquet"):
        raise McrlInputError(
            f"{path}: unknown log format; use .parquet (or a folder of them), .csv, or JSON Lines (.jsonl, .ndjson, "
            f".json), the last two optionally compressed ({', '.join(COMPRESSION_SUFFIXES)})"
        )
    return found


def open_source(path: Path):
    kind = log_format(path)
    if kind == "parquet":
        return ParquetSource(path)
    if not path.exists():
        raise McrlInputError(f"{path}: no such file or folder")
    return CsvSource(path) if kind == "csv" else JsonLinesSource(path)


class ParquetSource:
    """A Parquet file or folder, read by ``mcrl._logs``."""

    format = "parquet"

    def __init__(self, path: Path):
        self.files = tuple(log_files(path))
        self.schemas = parquet_schemas(self.files)

    def recorded(self) -> dict[str, Any]:
        return recorded_layout(self.files, self.schemas)

    def column_names(self) -> list[str]:
        return list(self.schemas[0].names)

    def behavior_columns(self, names: Mapping[str, str]) -> list[str]:
        return behavior_columns_present(self.files, self.schemas, dict(names))

    def check_columns(self, columns: LogColumns) -> None:
        for file, schema in zip(self.files, self.schemas, strict=True):
            check_schema(schema, columns, file)

    def pieces(self, columns: LogColumns, chunk_rows: int, parallel_decode: bool = True) -> Iterator[Piece]:
        return parquet_pieces(self.files, columns, chunk_rows, parallel_decode)


class TextSource:
    """What CSV and JSON Lines files share: one file, no metadata, column names from the first rows."""

    format = ""

    def __init__(self, path: Path):
        self.file = path
        self.files = (path,)
        self.names = self.read_column_names()

    def read_column_names(self) -> list[str]:
        raise NotImplementedError

    def recorded(self) -> dict[str, Any]:
        return {}

    def column_names(self) -> list[str]:
        return self.names

    def behavior_columns(self, names: Mapping[str, str]) -> list[str]:
        return [column for column in BEHAVIOR_COLUMNS if names.get(column, column) in self.names]

    def check_columns(self, columns: LogColumns) -> None:
        for column in columns.kinds:
            if column not in columns.optional and columns.names[column] not in self.names:
                raise missing_column_error(self.file, columns.label(column), self.names)
        if not columns.behavior:
            raise missing_behavior_error(self.file, columns.names)
        for name in dict.fromkeys(columns.names[column] for column in columns.kinds):
            if self.names.count(name) > 1:
                raise McrlInputError(f"{self.file}: the header names column {name!r} more than once")

    def input_stream(self) -> pa.NativeFile:
        try:
            return pa.input_stream(self.file, compression="detect")
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{self.file}: cannot read the file ({error_first_line(error)})") from None


# ------------------------------------------------------------------------------------------------------- CSV

INTEGER_PATTERN = r"^-?[0-9]{1,18}$"
FLOAT_PATTERN = r"^[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|(?i:nan|inf|infinity))$"
TRUE_WORDS = ["true", "True", "TRUE", "1"]
FALSE_WORDS = ["false", "False", "FALSE", "0"]
KIND_WORDS = {INTEGER: "an integer", OBSERVATION: "an integer", NUMBER: "a number", PROBABILITY: "a number",
              FLAG: "true or false", LABEL: "a string or an integer"}


class CsvSource(TextSource):
    """A CSV file with a header row; every value is read as text and converted by the grammar of its kind:
    integers ``-?[0-9]{1,18}``; numbers as in C (``1``, ``-0.5``, ``1e-3``, ``nan``, ``inf``); flags ``true``,
    ``false`` (any case as written: ``True``, ``FALSE``) or ``1``, ``0``; observations also take ``true``/``false``.
    An empty cell is null."""

    format = "csv"

    def read_column_names(self) -> list[str]:
        if self.file.stat().st_size == 0:
            raise McrlInputError(f"{self.file}: the episode log is empty (no rows)")
        reader = self._reader(None)
        try:
            names = list(reader.schema.names)
        except UnicodeDecodeError:
            raise McrlInputError(f"{self.file}: not a readable CSV file (the header is not UTF-8 text)") from None
        finally:
            reader.close()
        return names

    def _reader(self, include: list[str] | None) -> pa_csv.CSVStreamingReader:
        convert = pa_csv.ConvertOptions(
            column_types=dict.fromkeys(include or [], pa.string()), include_columns=include or [],
            strings_can_be_null=True, null_values=[""],
        )
        try:
            return pa_csv.open_csv(self.input_stream(), convert_options=convert)
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{self.file}: not a readable CSV file ({error_first_line(error)})") from None

    def pieces(self, columns: LogColumns, chunk_rows: int) -> Iterator[Piece]:
        wanted = list(dict.fromkeys(name for name in columns.names.values() if name in self.names))
        reader = self._reader(wanted)
        first_row = 0
        while True:
            try:
                record_batch = reader.read_next_batch()
            except StopIteration:
                return
            except (OSError, pa.ArrowException) as error:
                raise McrlInputError(f"{self.file}: not a readable CSV file ({error_first_line(error)})") from None
            for lo in range(0, record_batch.num_rows, chunk_rows):
                part = record_batch.slice(lo, chunk_rows)
                yield text_piece(part, columns, self.file, first_row + lo, csv_column)
            first_row += record_batch.num_rows


def csv_column(text: pa.Array, kind: str, label: str) -> tuple[pa.Array, Check | None]:
    """A column of CSV text as its kind's type, and the check reporting values its grammar does not accept."""
    if kind == LABEL:
        return text, None
    if kind == FLAG:
        true, false = pc.is_in(text, pa.array(TRUE_WORDS)), pc.is_in(text, pa.array(FALSE_WORDS))
        values = pc.if_else(true, True, pc.if_else(false, False, pa.scalar(None, pa.bool_())))
        readable = pc.or_(true, false)
    else:
        if kind == OBSERVATION:
            text = pc.if_else(pc.is_in(text, pa.array(TRUE_WORDS[:3])), "1",
                              pc.if_else(pc.is_in(text, pa.array(FALSE_WORDS[:3])), "0", text))
        pattern = INTEGER_PATTERN if kind in (INTEGER, OBSERVATION) else FLOAT_PATTERN
        readable = pc.match_substring_regex(text, pattern)
        values = pc.if_else(readable, text, pa.scalar(None, pa.string())).cast(ARROW_TYPES[kind])
    bad = pc.invert(readable).fill_null(False).to_numpy(zero_copy_only=False)
    if not bad.any():
        return values, None
    return values, Check(label, bad, lambda i: f"value {text[i].as_py()!r} is not {KIND_WORDS[kind]}")


def text_piece(record_batch, columns: LogColumns, file: Path, first_row: int, convert) -> Piece:
    """A piece from a batch of text-format columns, each converted by ``convert(array, kind, label)``."""
    arrays, unreadable = {}, {}
    n = record_batch.num_rows
    for column, kind in columns.kinds.items():
        name = columns.names[column]
        if name not in record_batch.column_names:
            arrays[column] = pa.nulls(n, ARROW_TYPES[kind])
            continue
        array = record_batch.column(name)
        if isinstance(array, pa.ChunkedArray):
            array = array.combine_chunks()
        arrays[column], check = convert(array, kind, columns.label(column))
        if check is not None:
            unreadable[column] = check
    return Piece.of(file, first_row, pa.table(arrays), unreadable)


# ------------------------------------------------------------------------------------------------- JSON Lines


class JsonLinesSource(TextSource):
    """A file of JSON objects, one per row (JSON Lines; blank lines are skipped). Values keep their JSON types:
    integers (an integral number such as ``2.0`` counts as ``2``), numbers, ``true``/``false`` (also for
    observations), strings or integers for ``behavior_policy_id``; ``null`` or a missing key is null. Column names
    are the keys of the first rows (the first block of about 4 MiB).

    Blocks are parsed by pyarrow; a block whose columns mix JSON types is parsed again by Python's ``json`` to
    find the rows at fault, with the same rules."""

    format = "jsonl"

    def read_column_names(self) -> list[str]:
        for _, _, _, records in self.blocks():
            if isinstance(records, pa.Table):
                return list(records.column_names)
            return list(dict.fromkeys(key for record in records for key in record))
        raise McrlInputError(f"{self.file}: the episode log is empty (no rows)")

    def blocks(self) -> Iterator[tuple[int, int, bytes, pa.Table | list[dict]]]:
        """``(first_row, first_line, text, rows)`` for each block of whole lines; ``rows`` is a pyarrow table, or
        Python dicts where pyarrow cannot type the block."""
        stream = self.input_stream()
        rest, first_row, first_line, at_end = b"", 0, 1, False
        while not at_end:
            try:
                data = stream.read(JSON_BLOCK_BYTES)
            except (OSError, pa.ArrowException) as error:
                raise McrlInputError(f"{self.file}: cannot read the file ({error_first_line(error)})") from None
            at_end = not data
            buffer = rest + data
            cut = len(buffer) if at_end else buffer.rfind(b"\n") + 1  # 0: a line longer than the block
            chunk, rest = buffer[:cut], buffer[cut:]
            if chunk.strip():
                rows = self.parsed(chunk, first_row, first_line)
                yield first_row, first_line, chunk, rows
                first_row += rows.num_rows if isinstance(rows, pa.Table) else len(rows)
            first_line += chunk.count(b"\n")

    def parsed(self, chunk: bytes, first_row: int, first_line: int) -> pa.Table | list[dict]:
        try:
            table = pa_json.read_json(pa.py_buffer(chunk), read_options=pa_json.ReadOptions(block_size=len(chunk) + 1))
            table.validate(full=True)  # pyarrow does not check that keys and strings are UTF-8
            table.column_names  # noqa: B018
        except (pa.ArrowInvalid, UnicodeDecodeError):
            return json_records(chunk, first_row, first_line, self.file)
        return table

    def pieces(self, columns: LogColumns, chunk_rows: int) -> Iterator[Piece]:
        exact = [columns.names[column] for column, kind in columns.kinds.items() if kind in (INTEGER, OBSERVATION,
                                                                                            LABEL)]
        for first_row, first_line, chunk, rows in self.blocks():
            if isinstance(rows, pa.Table) and needs_python_path(rows, exact):
                rows = json_records(chunk, first_row, first_line, self.file)
            n = rows.num_rows if isinstance(rows, pa.Table) else len(rows)
            for lo in range(0, n, chunk_rows):
                if isinstance(rows, pa.Table):
                    yield text_piece(rows.slice(lo, chunk_rows), columns, self.file, first_row + lo, json_column)
                else:
                    yield json_records_piece(rows[lo:lo + chunk_rows], columns, self.file, first_row + lo)


WHITESPACE = re.compile(r"\s*")
EXACT_FLOAT_INTEGERS = 2.0**53


def needs_python_path(table: pa.Table, names: Sequence[str]) -> bool:
    """Whether pyarrow typed one of the integer columns ``names`` as double while it holds numbers of magnitude
    2^53 or more: pyarrow makes a column double when one value is fractional or too large for int64, and the
    integers in it may then have been rounded, so the block is read again by Python's exact parser."""
    for name in names:
        if name not in table.column_names:
            continue
        column = table.column(name)
        if pa.types.is_floating(column.type) and column.null_count < len(column):
            largest = pc.max(pc.abs(column)).as_py()
            if largest is not None and largest >= EXACT_FLOAT_INTEGERS:
                return True
    return False


def json_records(chunk: bytes, first_row: int, first_line: int, file: Path) -> list[dict]:
    """The JSON objects of a block, parsed by Python; McrlInputError naming the row of invalid JSON."""
    try:
        text = chunk.decode("utf-8-sig" if first_row == 0 else "utf-8")
    except UnicodeDecodeError as error:
        line = first_line + chunk[:error.start].count(b"\n")
        raise McrlInputError(f"{file}: line {line}: not valid JSON Lines (the text is not UTF-8)") from None
    decoder = json.JSONDecoder(object_pairs_hook=_object_without_repeated_keys)
    records, i = [], WHITESPACE.match(text, 0).end()
    while i < len(text):
        row = first_row + len(records)
        line = first_line + text.count("\n", 0, i)
        try:
            value, i = decoder.raw_decode(text, i)
        except json.JSONDecodeError as error:
            raise McrlInputError(f"{file}: row {row} (line {line}): not valid JSON ({error.msg})") from None
        except ValueError as error:
            raise McrlInputError(f"{file}: row {row} (line {line}): {error}") from None
        if not isinstance(value, dict):
            raise McrlInputError(f"{file}: row {row} (line {line}): expected a JSON object, found "
                                 f"{json.dumps(value)[:40]}")
        records.append(value)
        i = WHITESPACE.match(text, i).end()
    return records


def _object_without_repeated_keys(pairs: list[tuple[str, Any]]) -> dict:
    keys = [key for key, _ in pairs]
    repeated = next((key for key in keys if keys.count(key) > 1), None)
    if repeated is not None:
        raise ValueError(f"key {repeated!r} appears twice in the object")
    return dict(pairs)


INT64_RANGE = (-(2**63), 2**63)


def json_column(array: pa.Array, kind: str, label: str) -> tuple[pa.Array, Check | None]:
    """A column pyarrow parsed from JSON (its type inferred per block) as its kind's type, and the check that
    reports values of a JSON type the kind does not take (the rules of :func:`json_value`)."""
    arrow_type, n = array.type, len(array)
    if pa.types.is_null(arrow_type):
        return pa.nulls(n, ARROW_TYPES[kind]), None
    integers = pa.types.is_integer(arrow_type)
    if (kind in (INTEGER, OBSERVATION, NUMBER, PROBABILITY, LABEL) and integers) \
            or (kind in (NUMBER, PROBABILITY) and pa.types.is_floating(arrow_type)) \
            or (kind in (OBSERVATION, FLAG) and pa.types.is_boolean(arrow_type)) \
            or (kind == LABEL and pa.types.is_string(arrow_type)):
        return converted(array, kind, label)
    if kind in (INTEGER, OBSERVATION, LABEL) and pa.types.is_floating(arrow_type):
        floats = array.to_numpy(zero_copy_only=False)
        with np.errstate(invalid="ignore"):
            readable = (np.floor(floats) == floats) & (floats >= INT64_RANGE[0]) & (floats < INT64_RANGE[1])
        values = pa.array(np.where(readable, floats, 0).astype(np.int64), mask=~readable).cast(ARROW_TYPES[kind])
    else:
        readable, values = np.zeros(n, bool), pa.nulls(n, ARROW_TYPES[kind])
    bad = ~readable & ~_nulls(array)
    if not bad.any():
        return values, None
    return values, Check(label, bad, lambda i: f"value {json.dumps(array[i].as_py())} is not {KIND_WORDS[kind]}")


def json_value(value: Any, kind: str) -> tuple[Any, bool]:
    """``(converted, readable)`` for one Python JSON value of a column of ``kind`` (None is null, readable)."""
    if value is None:
        return None, True
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if kind in (INTEGER, OBSERVATION):
        if kind == OBSERVATION and isinstance(value, bool):
            return int(value), True
        if isinstance(value, float) and value.is_integer():
            value, is_int = int(value), True
        if is_int and INT64_RANGE[0] <= value < INT64_RANGE[1]:
            return value, True
        return None, False
    if kind in (NUMBER, PROBABILITY):
        if is_int:
            return float(value), True
        return (value, True) if isinstance(value, float) else (None, False)
    if kind == FLAG:
        return (value, True) if isinstance(value, bool) else (None, False)
    if isinstance(value, str):
        return value, True
    if isinstance(value, float) and value.is_integer():
        value, is_int = int(value), True
    if is_int and INT64_RANGE[0] <= value < INT64_RANGE[1]:
        return str(value), True
    return None, False


def json_records_piece(records: list[dict], columns: LogColumns, file: Path, first_row: int) -> Piece:
    """A piece from Python JSON objects (the slow path for blocks pyarrow cannot type)."""
    arrays, unreadable = {}, {}
    for column, kind in columns.kinds.items():
        name = columns.names[column]
        raw = [record.get(name) for record in records]
        converted = [json_value(value, kind) for value in raw]
        arrays[column] = pa.array([value for value, _ in converted], ARROW_TYPES[kind])
        bad = np.array([not readable for _, readable in converted], bool)
        if bad.any():
            unreadable[column] = Check(columns.label(column), bad, lambda i, raw=raw, kind=kind: (
                f"value {json.dumps(raw[i])} is not {KIND_WORDS[kind]}"))
    return Piece.of(file, first_row, pa.table(arrays), unreadable)


# ---------------------------------------------------------------------------------------------------- helpers


def _nulls(column) -> np.ndarray:
    if not column.null_count:
        return np.zeros(len(column), bool)
    return column.is_null().to_numpy(zero_copy_only=False)
