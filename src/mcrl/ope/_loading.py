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

Every rule of ``mcrl.logs._parquet`` applies, plus: every step's behaviour probability is known, target probabilities
are in [0, 1] (log-probabilities <= 0) and the target policy knows each logged state, and an episode has one
behaviour policy id. A broken rule is one McrlInputError line naming the file, column, episode and row; with
``on_bad_episode="skip"`` the episode is instead written to a quarantine Parquet file and counted (rows read =
rows kept + rows quarantined). Problems that belong to no episode (a missing column, an unreadable file, a row
without an episode id) fail in both modes. ``docs/ope-input.md`` is the user's guide.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import MAX_STATE_ACTION_PAIRS, StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.logs._ids import EpisodeIds
from mcrl.logs._parquet import (
    BEHAVIOR_COLUMNS,
    DEFAULT_CHUNK_ROWS,
    EPISODE,
    LABEL,
    PROBABILITY,
    RESERVED_COLUMNS,
    VECTOR,
    Check,
    CleanBlock,
    EpisodeBlock,
    LogColumns,
    Piece,
    StepRows,
    check_chunk_rows,
    check_column_names,
    check_n_actions,
    clean_block,
    complete_episode_blocks,
    decode_rows,
    describe_value,
    inferred_state_space,
    missing_column_error,
    observed_maxima,
)
from mcrl.logs._quarantine import QUARANTINE_REASON, SKIPPED_LISTED, Quarantine, Skipped, checked_quarantine_path
from mcrl.logs._sources import _nulls, open_source
from mcrl.ope._data import NO_STATE, OffPolicyBatch, StepObservations, StepValues, target_action_mass
from mcrl.ope._fitted_q import fitted_q_spec
from mcrl.policies._distributions import checked_log_probabilities
from mcrl.policies._functions import ObservationFunction, softmax
from mcrl.policies._tabular import (
    PROBABILITY_TOLERANCE,
    TabularPolicy,
    distribution_problem,
    distribution_rows,
    row_text,
)

POLICY_ID = "behavior_policy_id"
TARGET_COLUMNS = ("target_prob", "target_logp")
ACTION_PROBABILITY = re.compile(r"target_prob_(\d+)")
"""``target_prob_<a>``: the target policy's probability of action ``a`` in the step's state."""
OPE_COLUMNS = (POLICY_ID, *TARGET_COLUMNS)
ON_BAD_EPISODE = ("error", "skip")
TARGET_OUTPUTS = ("probs", "logits")
OBSERVATION = "observation"
"""The canonical name of a feature-vector observation: one list column, or numbered columns ``observation_<j>``."""
OBSERVATION_COMPONENT = re.compile(r"(.+)_(\d+)")

ANY_NUMBER_OF_ACTIONS = np.iinfo(np.int64).max
"""What the row checks take as the number of actions before a target function's first block says it."""

EVALUATION_CHUNK_ROWS = 1 << 18
"""Rows per chunk by default. Peak memory grows with it (an 82-million-step Blackjack log streams in 460 MB RSS
at 2^18, 900 MB at 2^20, of which about 190 MB is the interpreter and its libraries); speed does not."""


# ---------------------------------------------------------------------------------------------------- results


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
                        chunk_rows: int = EVALUATION_CHUNK_ROWS, q_model=None,
                        target_output: str = "probs") -> LoadedLogs:
    """Read a log for off-policy evaluation (see :func:`iter_evaluation_chunks` for the arguments).

    Raises McrlInputError at the first bad row (``on_bad_episode="error"``), or if every episode was set aside.

    Args:
        path: the log: a Parquet file or folder, a CSV or a JSON Lines file.
        target: a :class:`~mcrl.TabularPolicy`, a ``{"column": ...}`` mapping, or a function of the observations.
        columns: canonical column name -> the log's column name, or None.
        on_bad_episode: ``"error"`` or ``"skip"`` (set bad episodes aside).
        quarantine_path: the Parquet file for the episodes set aside; required with ``"skip"``.
        state_space: the log's state space, or None (from the metadata, ``env`` or the target, else inferred).
        n_actions: the number of actions, or None (as for ``state_space``).
        env: an :class:`~mcrl.envs.Environment` giving both spaces, or None.
        chunk_rows: rows per chunk read (whole episodes; default 2^18).
        q_model: a function of the observations returning ``[n, k]`` action values, ``"fitted"`` /
            ``"fitted:FEATURES"``, or None.
        target_output: ``"probs"`` or ``"logits"`` (a function target's output is softmaxed).

    Returns:
        :class:`LoadedLogs`: the whole log as one OffPolicyBatch, with the counts read and set aside, the behaviour
        policy ids (and each episode's), the files and their format.
    """
    chunks = iter_evaluation_chunks(
        path, target, columns=columns, on_bad_episode=on_bad_episode, quarantine_path=quarantine_path,
        state_space=state_space, n_actions=n_actions, env=env, chunk_rows=chunk_rows, q_model=q_model,
        target_output=target_output,
    )
    batches, policy_codes = ConcatenatedBatches(chunks.expected_rows), []
    for batch, codes in chunks.batches_with_policy_codes():
        batches.append(batch)
        policy_codes.append(codes)
        del batch  # the block's arrays are freed as soon as they are copied
    if not batches.n_batches:
        raise McrlInputError(
            f"{chunks.path}: no episode is left to evaluate: all {chunks.n_episodes_read} episodes were set aside "
            f"(see {chunks.quarantine_path})"
        )
    data = batches.result()
    episode_policy = None
    if chunks.has_policy_ids:
        position = {name: k for k, name in enumerate(chunks.behavior_policy_ids)}
        lookup = np.array([position.get(name, -1) for name in chunks.policy_names], np.int64)
        episode_policy = lookup[np.concatenate(policy_codes)]
    return LoadedLogs(
        data, chunks.n_rows, chunks.n_episodes_read, chunks.skipped, chunks.quarantine_path,
        chunks.behavior_policy_ids, episode_policy, chunks.files, chunks.format,
    )


def iter_evaluation_chunks(path: str | Path, target, *, columns: Mapping[str, str] | None = None,
                           on_bad_episode: str = "error", quarantine_path: str | Path | None = None,
                           state_space: StateSpace | None = None, n_actions: int | None = None, env=None,
                           chunk_rows: int = EVALUATION_CHUNK_ROWS, q_model=None,
                           target_output: str = "probs") -> EvaluationChunks:
    """The episodes of a log as OffPolicyBatch chunks of whole episodes (iterate the result).

    Args:
        path: a ``.parquet`` file or a folder of them, a ``.csv`` file, or a JSON Lines file (``.jsonl``,
            ``.ndjson``, ``.json``); CSV and JSON Lines may be compressed (``.gz``, ``.bz2``, ``.zst``).
        target: a :class:`~mcrl.TabularPolicy` over the logs' state space; ``{"column": "target_prob"}`` /
            ``{"column": "target_logp"}`` (optionally with ``"name"``) for precomputed target probabilities or
            log-probabilities of the logged actions; or a function of the observations (a Python callable, or an
            :class:`~mcrl.policies.ObservationFunction` from ``load_function("target.py:policy")`` or an ONNX
            model) that takes float64 ``[n, d]`` and returns the probabilities ``[n, k]`` of every action, called
            once per block of steps.
        columns: canonical column name -> the logs' column name, for logs whose columns are named otherwise.
        on_bad_episode: ``"error"`` (raise at the first bad row) or ``"skip"`` (set bad episodes aside).
        quarantine_path: the Parquet file for the episodes set aside; required with ``"skip"``.
        state_space, n_actions, env: the spaces of the logs (``env`` is an :class:`~mcrl.envs.Environment`); all
            that are given, the target policy's and the Parquet metadata's must agree. Without any, they are
            inferred (see ``docs/ope-input.md``).
        chunk_rows: rows per chunk (a chunk holds whole episodes: about this many rows, more for a long episode).
        q_model: a function of the observations (as for ``target``) returning action values ``[n, k]``, for the
            doubly robust estimators: each chunk then carries ``Q(S_t, A_t)`` and ``V(S_t) = sum_a pi(a | S_t)
            Q(S_t, a)`` (:class:`~mcrl.ope._data.StepValues`). Needs a target that gives every action's
            probability (a function or a policy table). ``"fitted"`` or ``"fitted:FEATURES"`` (a
            :mod:`mcrl.features` spec) with a target function: the estimators fit a linear Q on the logs
            themselves (:mod:`mcrl.ope._fitted_q`; each chunk carries the observations and the target's
            probabilities); with a policy table the tabular Q is fitted anyway.
        target_output: ``"probs"`` or ``"logits"`` (a function target's output is softmaxed).

    Opening checks the files, columns and spaces at once; rows are checked as the chunks are read. The counts
    (``n_rows``, ``skipped``, ...) are complete once the iteration ends.
    """
    return EvaluationChunks(
        Path(path), target, columns=columns, on_bad_episode=on_bad_episode, quarantine_path=quarantine_path,
        state_space=state_space, n_actions=n_actions, env=env, chunk_rows=chunk_rows, q_model=q_model,
        target_output=target_output,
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
        episode_ids: the ids read (:class:`~mcrl.logs._ids.EpisodeIds`).
    """

    def __init__(self, path: Path, target, *, columns: Mapping[str, str] | None, on_bad_episode: str,
                 quarantine_path: str | Path | None, state_space: StateSpace | None, n_actions: int | None, env,
                 chunk_rows: int, q_model=None, target_output: str = "probs"):
        self.path = path
        self.chunk_rows = check_chunk_rows(chunk_rows)
        if on_bad_episode not in ON_BAD_EPISODE:
            raise McrlInputError(f"on_bad_episode must be 'error' or 'skip', got {on_bad_episode!r}")
        self.on_bad_episode = on_bad_episode
        names = checked_mapping(columns)
        self._target = checked_target(target, target_output)
        fitted = fitted_q_spec(q_model)  # a policy table's Q is fitted on the logs anyway (tabular)
        if fitted is not None and isinstance(self._target, ColumnTarget):
            raise McrlInputError("a Q fitted on the logs needs the target's probability of every action in each "
                                 "logged state (a target function), not only that of the logged action")
        self._fitted_q = fitted if isinstance(self._target, FunctionTarget) else None
        self._q_model = None if fitted is not None else checked_q_function(q_model, self._target)
        self._source = open_source(path)
        self.files, self.format = self._source.files, self._source.format
        self.quarantine_path = checked_quarantine_path(quarantine_path, on_bad_episode, path, self.files)
        layout = settled_layout(self._source, names, self._target, state_space, n_actions, env,
                                needs_observations=self._q_model is not None or self._fitted_q is not None)
        self.state_space, self.n_actions, self.columns, self._target = layout
        self._decoded_actions = self.n_actions or ANY_NUMBER_OF_ACTIONS  # None: the target function's, checked then
        self.target_name = self._target.name(self.columns)
        self.has_policy_ids = POLICY_ID in self.columns.kinds
        self._restart()

    @property
    def q_model_name(self) -> str | None:
        """The name of the Q model of the observations whose values each chunk carries, else None."""
        return None if self._q_model is None else self._q_model.name

    @property
    def fitted_q_features(self) -> str | None:
        """The features of a Q to be fitted on the logs (each chunk then carries its observations), else None."""
        return self._fitted_q

    @property
    def observation_dim(self) -> int:
        """The length of a feature-vector observation (0 for logs of table states)."""
        return self.columns.observation_dim

    @property
    def episode_ids(self) -> EpisodeIds:
        """The episode ids of the last iteration, complete once it ends (what a partition's worker reports)."""
        return self._ids

    def _restart(self) -> None:
        self.policy_names: list[str] = []
        self._ids = EpisodeIds()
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
        one ahead in a worker thread (:func:`~mcrl._core.threads.prefetched`), so ``scan`` (a compiled kernel
        that releases the GIL) overlaps the reading. Needs :attr:`policy_tables`."""
        for batch, _ in self.batches_with_policy_codes(scan):
            yield batch

    @property
    def expected_rows(self) -> int | None:
        """The log's rows from its metadata (Parquet), before it is read; None when unknown (CSV, JSON Lines)."""
        return self._source.n_rows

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
            if isinstance(self._target, PolicyTarget) and not self.has_policy_ids and self._q_model is None else None
        blocks = ((piece, next_id, None) for piece, next_id in
                  complete_episode_blocks(pieces, self.columns, self.chunk_rows, self._ids))
        if scan is not None:  # a worker thread reads and prepares the next block while ``scan`` takes this one
            from mcrl._core.threads import prefetched

            blocks = prefetched((piece, next_id, scan.prepared(piece, self.columns)) for piece, next_id, _ in blocks)
        for piece, next_id, prepared in blocks:
            self._ids.add_file_rows(self.n_rows, piece.origins)
            scanned = None if scan is None else scan(piece, self.columns, largest_id, prepared)
            if scanned is not None:
                starts = np.flatnonzero(np.concatenate([[True], piece.ids[1:] != piece.ids[:-1]]))
                self._ids.record(piece.ids[starts], self.n_rows + starts)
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
                rows = self._scored(self._decoded(piece))
                block = EpisodeBlock(rows, self.columns, largest_id, next_id, self._episode_checks, self._ids,
                                     self.n_rows)
                del rows
            self._ids.record(block.run_ids, self.n_rows + block.run_offsets[:-1])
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
        labels = [self._ids.label(code) for code in block.run_ids[bad][:SKIPPED_LISTED - len(listed)].tolist()]
        listed += tuple(zip(labels, reasons, strict=False))
        self.skipped = Skipped(self.skipped.n_episodes + int(bad.sum()),
                               self.skipped.n_rows + int(np.diff(block.run_offsets)[bad].sum()), listed)

    # ------------------------------------------------------------------------------------ per rows and blocks

    def _scored(self, rows: StepRows) -> StepRows:
        """The rows with the evaluation's checks and columns: ``target_logp`` (-inf in rows that fail a target
        check); with a Q model, ``q_taken`` and ``v`` (:class:`~mcrl.ope._data.StepValues`); with the column,
        ``behavior_policy`` (a code per row, -1 where null). A target function and the Q model are called once on
        the whole block."""
        table = rows.table
        behavior = self.columns.behavior
        unknown = np.logical_and.reduce([_nulls(table.column(name)) for name in behavior])
        checks = [Check(self.columns.label(*behavior), unknown, lambda i: (
            "the behaviour probability is unknown (null); off-policy evaluation needs b(A_t | S_t) on every step"))]
        extra = {}
        if isinstance(self._target, FunctionTarget):
            observation = self._observations(rows)
            target_checks, probs, target_logp = self._target.probabilities(observation, rows, self.columns)
            if self.n_actions is None:  # the first block scored: the function's width is the number of actions
                self.n_actions = probs.shape[1]
                self._target = dataclasses.replace(self._target, n_actions=self.n_actions)
            extra["step_target_probs"] = probs  # this block's only: its kept rows' sums go to the batch
            if self._fitted_q is not None:
                extra |= {"fit_observation": observation, "fit_probs": probs}
        else:
            target_checks, target_logp = self._target.score(rows, self.columns, self.state_space)
            probs = self._target.probs[rows.columns["state"]] if self._q_model is not None else None
        checks += target_checks
        if self._q_model is not None:
            observation = observation if isinstance(self._target, FunctionTarget) else self._observations(rows)
            q_checks, q_taken, v = q_model_values(self._q_model, observation, probs, rows)
            checks += q_checks
            extra |= {"q_taken": q_taken, "v": v}
        failed = np.logical_or.reduce([check.failed for check in target_checks]) if target_checks else None
        extra["target_logp"] = target_logp if failed is None else np.where(failed, -np.inf, target_logp)
        if self.has_policy_ids:
            codes = self._policy_codes(table.column(POLICY_ID))
            checks.append(Check(self.columns.label(POLICY_ID), codes < 0, lambda i: "value is missing (null)"))
            extra["behavior_policy"] = codes
        return rows.with_checks(checks, **extra)

    def _decoded(self, piece: Piece) -> StepRows:
        """The rows of a block with their value checks (:func:`~mcrl.logs._parquet.decode_rows`)."""
        return decode_rows(piece, self.columns, self.state_space, self._decoded_actions)

    def _observations(self, rows: StepRows) -> np.ndarray:
        """float64 ``[n, d]``: the feature vectors, or a table state's components as numbers (0 in bad rows)."""
        if "observation" in rows.columns:
            return rows.columns["observation"]
        table = rows.table
        return np.stack([table.column(name).fill_null(0).to_numpy().astype(np.float64)
                         for name in self.columns.observations], axis=1)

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
        mass = target_action_mass(columns["step_target_probs"][rows]) if "step_target_probs" in columns else None
        if isinstance(block, CleanBlock) and self._target.log_probs_in_range:  # every value passed the scan
            batch = OffPolicyBatch.trusted(EpisodeBatch.trusted(*parts), columns["target_logp"], self._target.probs,
                                           self.target_name, target_action_mass=mass)
        else:
            step_values = None if self._q_model is None else \
                StepValues(columns["q_taken"][rows], columns["v"][rows], self._q_model.name)
            observations = None if self._fitted_q is None else \
                StepObservations(columns["fit_observation"][rows], columns["fit_probs"][rows], self._fitted_q)
            batch = OffPolicyBatch(EpisodeBatch(*parts), columns["target_logp"][rows], self._target.probs,
                                   self.target_name, step_values, observations, mass)
        if not self.has_policy_ids:
            return batch, None
        codes = columns["behavior_policy"][block.run_offsets[:-1][keep]]
        _, first, counts = np.unique(codes, return_index=True, return_counts=True)
        for k in np.argsort(first):  # ids in the order their first kept episode comes
            name = self.policy_names[codes[first[k]]]
            self.behavior_policy_ids[name] = self.behavior_policy_ids.get(name, 0) + int(counts[k])
        return batch, codes


STEP_COLUMNS = ("state", "action", "reward", "terminated", "truncated", "behavior_logp")
"""The EpisodeBatch arrays with a row per step."""


def step_arrays(batch: OffPolicyBatch) -> dict[str, np.ndarray]:
    """Every array of ``batch`` with a row per step, by name (the optional ones when present)."""
    arrays = {name: getattr(batch.episodes, name) for name in STEP_COLUMNS} | {"target_logp": batch.target_logp}
    if batch.step_values is not None:
        arrays |= {"q_taken": batch.step_values.q_taken, "v": batch.step_values.v}
    if batch.step_observations is not None:
        arrays |= {"observation": batch.step_observations.observation, "probs": batch.step_observations.probs}
    return arrays


class ConcatenatedBatches:
    """Checked batches appended in order into one allocation per array, sized by the log's row count when it is
    known (Parquet's metadata): each array is written once, in place, while the blocks it comes from are freed one
    by one, so the log is never held twice and the memory of the arrays' unused tail is never touched (the rows set
    aside). Without a row count, or past it, the arrays double. A single batch is returned as it is.

    The batches were checked when they were made, so the whole is not checked again.
    """

    def __init__(self, expected_steps: int | None):
        self._expected_steps = expected_steps
        self._first: OffPolicyBatch | None = None  # the only batch so far, kept as it is
        self._template: OffPolicyBatch | None = None  # the first batch, whose spaces, target and names the whole has
        self._steps: dict[str, np.ndarray] = {}
        self._offsets = self._episode_id = np.zeros(0, np.int64)
        self._mass: np.ndarray | None = None  # the batches' target_action_mass, added up
        self.n_steps = self.n_episodes = self.n_batches = 0

    def append(self, batch: OffPolicyBatch) -> None:
        self.n_batches += 1
        if self.n_batches == 1:
            self._first = batch
            return
        if self._first is not None:
            first, self._first = self._first, None
            self._allocate(first, max(self._expected_steps or 0, 2 * (first.episodes.n_steps + batch.episodes.n_steps)))
            self._write(first)
        self._write(batch)

    def result(self) -> OffPolicyBatch:
        if self._first is not None or self.n_batches == 0:
            return self._first
        n, m = self.n_steps, self.n_episodes
        steps = {name: array[:n] for name, array in self._steps.items()}
        first = self._template
        episodes = EpisodeBatch.trusted(self._offsets[:m + 1], *(steps[name] for name in STEP_COLUMNS),
                                        first.episodes.state_space, first.episodes.n_actions, self._episode_id[:m])
        step_values = None if first.step_values is None else \
            StepValues(steps["q_taken"], steps["v"], first.step_values.name)
        observations = None if first.step_observations is None else \
            StepObservations(steps["observation"], steps["probs"], first.step_observations.features)
        return OffPolicyBatch.trusted(episodes, steps["target_logp"], first.target_probs, first.target_name,
                                      step_values, observations, self._mass)

    def _allocate(self, first: OffPolicyBatch, capacity: int) -> None:
        self._template = first
        self._steps = {name: np.empty((capacity, *a.shape[1:]), a.dtype) for name, a in step_arrays(first).items()}
        self._offsets = np.empty(capacity + 1, np.int64)  # not zeros: calloc of reused memory would touch it all
        self._offsets[0] = 0
        self._episode_id = np.empty(capacity, first.episodes.episode_id.dtype)

    def _write(self, batch: OffPolicyBatch) -> None:
        n, m = batch.episodes.n_steps, batch.episodes.n_episodes
        if self.n_steps + n > len(self._offsets) - 1:
            self._grow(2 * (self.n_steps + n))
        for name, array in step_arrays(batch).items():
            self._steps[name][self.n_steps:self.n_steps + n] = array
        self._offsets[self.n_episodes + 1:self.n_episodes + m + 1] = batch.episodes.offsets[1:] + self.n_steps
        self._episode_id[self.n_episodes:self.n_episodes + m] = batch.episodes.episode_id
        if batch.target_action_mass is not None:
            self._mass = batch.target_action_mass if self._mass is None else self._mass + batch.target_action_mass
        self.n_steps += n
        self.n_episodes += m

    def _grow(self, capacity: int) -> None:
        def grown(array: np.ndarray, used: int, rows: int) -> np.ndarray:
            bigger = np.empty((rows, *array.shape[1:]), array.dtype)
            bigger[:used] = array[:used]
            return bigger

        self._steps = {name: grown(a, self.n_steps, capacity) for name, a in self._steps.items()}
        self._offsets = grown(self._offsets, self.n_episodes + 1, capacity + 1)
        self._episode_id = grown(self._episode_id, self.n_episodes, capacity)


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


@dataclass(frozen=True, eq=False)
class FunctionTarget:
    """A target policy given as a function of the observations (code or an ONNX model): called once per block
    of steps on float64 ``[n, d]`` observations, it returns every action's probability ``[n, k]`` (or logits,
    ``output="logits"``, which are softmaxed). ``n_actions``: the number of actions the spaces state (the
    function must return that many columns), None when it is inferred from the logged actions."""

    function: ObservationFunction
    output: str = "probs"
    n_actions: int | None = None

    @property
    def probs(self) -> None:
        return None  # no policy table: the doubly robust estimators need a Q model of the observations

    @property
    def log_probs_in_range(self) -> bool:
        return False

    def name(self, columns: LogColumns) -> str:
        return self.function.name

    def probabilities(self, observation: np.ndarray, rows: StepRows, columns: LogColumns
                      ) -> tuple[list[Check], np.ndarray, np.ndarray]:
        """The checks of the function's output on a block (``[]`` when every row passes), the probabilities
        float64 ``[n, k]`` (0 in the rows that fail a check) and ``log pi(A_t | S_t)`` ``[n]``."""
        output = called_on_block(self.function, observation, rows)
        n = len(rows)
        if output.ndim != 2 or output.shape[0] != n:
            raise McrlInputError(f"target {self.function.name} returned an array of shape {output.shape} for {n} "
                                 f"observations; expected [{n}, k], a probability for each of the k actions "
                                 f"({block_rows(rows)})")
        k = output.shape[1]
        if self.n_actions is not None and k != self.n_actions:
            raise McrlInputError(f"target {self.function.name} returned {k} probabilities per observation, but the "
                                 f"logs have {self.n_actions} actions ({block_rows(rows)})")
        probs = softmax(output) if self.output == "logits" else output
        action = rows.columns["action"]
        logp = checked_log_probabilities(probs, action, PROBABILITY_TOLERANCE)
        if logp is not None:  # every row passes (one compiled pass)
            return [], probs, logp
        checks = probability_checks(f"target {self.function.name}", probs, output, self.output)
        checks.append(Check(columns.label("action"), action >= k, lambda i: (
            f"action {action[i]} is outside the target's {k} actions")))
        failed = np.logical_or.reduce([check.failed for check in checks])
        probs = np.where(failed[:, None], 0.0, probs)
        with np.errstate(divide="ignore"):
            return checks, probs, np.log(probs[np.arange(len(rows)), np.minimum(action, k - 1)])


def probability_checks(label: str, probs: np.ndarray, output: np.ndarray, kind: str) -> list[Check]:
    """The row checks of a target function's probabilities ``[n, k]`` (``output``: what it returned,
    probabilities or logits): each row a distribution (:func:`~mcrl.policies._distributions.distribution_problem`)."""
    if kind == "logits":
        return [Check(label, ~np.isfinite(output).all(axis=1),
                      lambda i: f"the logits {row_text(output[i])} are not finite")]
    return [Check(label, ~distribution_rows(probs), lambda i: distribution_problem(probs[i]))]


def checked_q_function(q_model, target) -> ObservationFunction | None:
    """The Q model of the observations as an ObservationFunction (None without one); it needs a target that
    gives every action's probability."""
    if q_model is None:
        return None
    if not callable(q_model):
        raise McrlInputError(f"the reader's q_model must be a function of the observations, got "
                             f"{type(q_model).__name__} (a table Q[s, a] goes to the estimators)")
    if isinstance(target, ColumnTarget):
        raise McrlInputError("a Q model of the observations needs the target's probability of every action in each "
                             "logged state (a target function or policy table), not only that of the logged action")
    return ObservationFunction.of_callable(q_model, role="q-model")


def q_model_values(q_model: ObservationFunction, observation: np.ndarray, probs: np.ndarray, rows: StepRows
                   ) -> tuple[list[Check], np.ndarray, np.ndarray]:
    """The check that the Q model's values are finite, ``Q(S_t, A_t)`` and ``V(S_t) = sum_a pi(a | S_t) Q(S_t,
    a)`` (float64 ``[n]``) of a block; McrlInputError if its output is not ``[n, k]`` like the target's."""
    q = called_on_block(q_model, observation, rows)
    if q.shape != probs.shape:
        raise McrlInputError(f"q-model {q_model.name} returned an array of shape {q.shape} for {len(rows)} "
                             f"observations; expected {list(probs.shape)}, a value for each action the target has "
                             f"({block_rows(rows)})")
    checks = []
    if not np.isfinite(q).all():
        finite = np.isfinite(q).all(axis=1)
        q = np.where(finite[:, None], q, 0.0)
        checks.append(Check(f"q-model {q_model.name}", ~finite, lambda i: "an action value is not finite"))
    taken = np.minimum(rows.columns["action"], q.shape[1] - 1)  # a larger action failed a check
    return checks, q[np.arange(len(rows)), taken], (probs * q).sum(axis=1)


def called_on_block(function: ObservationFunction, observation: np.ndarray, rows: StepRows) -> np.ndarray:
    """``function(observation)``, a failure naming the block's rows."""
    try:
        return function(observation)
    except McrlInputError as error:
        raise McrlInputError(f"{error} (on {block_rows(rows)})") from None


def block_rows(rows: StepRows) -> str:
    """``rows 0-262143 of FILE`` for a message about a whole block."""
    first_file, first = rows.where(0)
    last_file, last = rows.where(len(rows) - 1)
    if first_file == last_file:
        return f"rows {first}-{last} of {first_file}"
    return f"rows {first} of {first_file} to {last} of {last_file}"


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


def checked_target(target, output: str = "probs") -> PolicyTarget | ColumnTarget | FunctionTarget:
    """The target as given: a policy table, a column spec, or a function of the observations."""
    if output not in TARGET_OUTPUTS:
        raise McrlInputError(f"target_output must be 'probs' or 'logits', got {output!r}")
    if output != "probs" and (isinstance(target, TabularPolicy | Mapping) or not callable(target)):
        raise McrlInputError("target_output='logits' applies to a target given as a function or an ONNX model")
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
    if callable(target):
        return FunctionTarget(ObservationFunction.of_callable(target, role="target"), output)
    raise McrlInputError(
        f"target must be a TabularPolicy, {{'column': 'target_prob' | 'target_logp'}} or a function of the "
        f"observations, got {type(target).__name__}"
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
    observations = list(state_space.names) if state_space is not None else [OBSERVATION]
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
                   env, needs_observations: bool = False
                   ) -> tuple[StateSpace, int | None, LogColumns, PolicyTarget | ColumnTarget | FunctionTarget]:
    """The logs' state space, number of actions and columns, and the target with its columns: from every source
    that says something, else inferred from the data. Checks that the files have the columns.

    Without a known state space the observation is a feature vector when the files have a list column
    ``observation`` or numbered columns ``observation_0 ..`` (under the caller's name for it); else the columns
    no other role uses are a table state's components; a log may have none when nothing needs the observations
    (a target given as a column). The number of actions of feature-vector logs scored by a function, when no
    source states it, is the width of the function's output (None until the first block is scored)."""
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
    needs_observations = needs_observations or isinstance(target, FunctionTarget)
    vector = None
    if state_space is not None:
        check_column_names(state_space)
        observations = list(state_space.names)
    else:
        vector = vector_columns(source, names, file_columns)
        observations = [] if vector is not None else inferred_observation_names(file_columns, names, file)
        if not observations and vector is None and needs_observations:
            name = names.get(OBSERVATION, OBSERVATION)
            raise McrlInputError(f"{file}: missing column {name!r} (or {name}_0, {name}_1, ...), the observations "
                                 f"the target is called on (the file has {', '.join(file_columns)})")
        if not observations:
            state_space = NO_STATE
    extra = {"episode_id": EPISODE} | evaluation_columns(target, names, file_columns, file)
    if vector is not None:
        extra[OBSERVATION] = VECTOR
    columns = LogColumns.of(observations, source.behavior_columns(names), names, extra)
    if vector is not None:
        columns = dataclasses.replace(columns, components=vector)
    source.check_columns(columns)
    if vector is not None:
        columns = dataclasses.replace(columns, observation_dim=len(vector) or vector_length(source, columns, recorded))
    if isinstance(target, FunctionTarget):
        target = dataclasses.replace(target, n_actions=n_actions)
        if n_actions is None and not observations:
            return state_space, None, columns, target
    if not observations and n_actions is None:
        largest = observed_maxima(source.pieces(columns.subset(["episode_id", "action"]), DEFAULT_CHUNK_ROWS),
                                  columns, ["action"])
        n_actions = largest["action"] + 1
    if state_space is None or n_actions is None:
        pieces = source.pieces(columns.subset(["episode_id", *observations, "action"]), DEFAULT_CHUNK_ROWS)
        largest = observed_maxima(pieces, columns, [*observations, "action"])
        if state_space is None:
            state_space = inferred_state_space(observations, [largest[name] for name in observations])
            check_inferred_size(file, state_space, n_actions or largest["action"] + 1)
        n_actions = n_actions or largest["action"] + 1
    return state_space, n_actions, columns, target


def check_inferred_size(file: Path, state_space: StateSpace, n_actions: int) -> None:
    """McrlInputError when the columns taken for a table state's components (every column no other role uses, in
    logs without metadata) make more state-action pairs than tables hold: a timestamp column among them asked for
    1.7e12 states and ran out of memory on a 50-episode log."""
    if state_space.n * n_actions > MAX_STATE_ACTION_PAIRS:
        sizes = " x ".join(f"{name} {size:,}" for name, size in zip(state_space.names, state_space.sizes, strict=True))
        raise McrlInputError(
            f"{file}: the columns no other role uses were taken for the state's components ({sizes} values: "
            f"{state_space.n:.3g} states), more than tables hold; drop the columns that are not the state, or give "
            "the environment (--env)")


def vector_columns(source, names: Mapping[str, str], file_columns: Sequence[str]) -> tuple[str, ...] | None:
    """How the files hold a feature-vector observation: ``()`` for one list column, the numbered columns
    ``(name_0, .., name_{d-1})`` in order, or None if they hold none."""
    name = names.get(OBSERVATION, OBSERVATION)
    if name in source.list_columns():
        return ()
    numbered = {}
    for column in file_columns:
        match = OBSERVATION_COMPONENT.fullmatch(column)
        if match and match.group(1) == name:
            numbered[int(match.group(2))] = column
    if not numbered:
        # a plain column the user named as the observation (--column observation=NAME): a vector of one component
        return (name,) if OBSERVATION in names and name in file_columns else None
    if sorted(numbered) != list(range(len(numbered))):
        missing = min(set(range(max(numbered) + 1)) - set(numbered))
        raise McrlInputError(f"{source.files[0]}: the logs have observation columns {name}_<j> for j in "
                             f"{sorted(numbered)} but not {name}_{missing}; they must be {name}_0 .. {name}_<d-1>")
    return tuple(numbered[j] for j in range(len(numbered)))


def vector_length(source, columns: LogColumns, recorded: Mapping[str, Any]) -> int:
    """The length of the feature vectors: the Parquet metadata's ``observation_dim`` or fixed-size list, else the
    length of the first observation of the log."""
    if recorded.get("observation_dim"):
        return int(recorded["observation_dim"])
    for schema in getattr(source, "schemas", [])[:1]:
        arrow_type = schema.field(columns.names[OBSERVATION]).type
        if pa.types.is_fixed_size_list(arrow_type):
            return arrow_type.list_size
    for piece in source.pieces(columns.subset(["episode_id", OBSERVATION]), 1024):
        array = piece.table.column(OBSERVATION).combine_chunks()
        lengths = pc.list_value_length(array).drop_null().to_numpy(zero_copy_only=False)
        if len(lengths):
            return int(lengths[0])
    raise McrlInputError(f"{source.files[0]}: {columns.label(OBSERVATION)} holds no observation (every value is "
                         "null)")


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
    """The logs' columns that no other role uses: the observation components of a log without a state space (none
    is fine for a target given as a column)."""
    used = set(names.values()) | set(RESERVED_COLUMNS) | set(OPE_COLUMNS) | {QUARANTINE_REASON}
    return [name for name in file_columns if name not in used and not ACTION_PROBABILITY.fullmatch(name)]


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
