"""Off-policy evaluation of logs larger than memory: estimates, t intervals and diagnostics from a stream of chunks.

Every chunk (an :class:`~mcrl.ope._data.OffPolicyBatch` of whole episodes, e.g. from
:func:`~mcrl.ope._loading.iter_evaluation_chunks`) goes once through one compiled kernel
(:func:`stream_kernel`) that adds its episodes to fixed-size sufficient statistics; the chunk is then dropped.
The statistics carry on from chunk to chunk exactly as they would over one array of every episode, so the
estimates at the end are those of the whole log:

* the per-time-step table of :func:`~mcrl.ope._estimators.weighted_sums_kernel` (``[max_length, 8]``): each row
  is a set of sums ``exp(M_t) S_t`` with ``M_t`` the largest log weight added so far, and an episode of a later
  chunk raises ``M_t`` and rescales ``S_t`` the same way (adding the chunks' tables at the larger shift,
  ``S = S_a exp(M_a - M) + S_b exp(M_b - M)``, is the same merge). :func:`~mcrl.ope._estimators.values_kernel`
  turns the table into the seven estimates of the in-memory pass;
* for the t intervals of the unbiased estimators (on-policy, ois, pdis, dr), the count, mean and sum of squared
  deviations of the per-episode terms ``x_i`` (Welford 1962), in log space as ``exp(K) mean'`` and
  ``exp(2K) M2'`` with ``K`` the largest ``log |x_i|`` so far, so terms ``w_i G_i`` with ``w_i = e^500`` (squares
  beyond float64) still give a standard error; ``se = sqrt(M2 / (n (n - 1)))``;
* for wis, the delta-method variance from one-pass weighted sums in log space: with episode weights ``w_i``,
  ``W = sum w_i``, ``W2 = sum w_i^2``, the ``w^2``-weighted mean ``m2`` of ``G`` and ``S2 = sum w_i^2 (G_i -
  m2)^2`` (West 1979), the influence values ``IF_i = n w_i (G_i - wis) / W`` have ``sum IF_i^2 = n^2 (S2 +
  W2 (m2 - wis)^2) / W^2``: the t interval on the pseudo-values ``wis + IF_i`` of the in-memory path, without
  keeping them;
* for wpdis and wdr the influence value of an episode needs the *final* per-step normalisers ``D_t``, ``theta_t``,
  ``beta_t`` (:func:`~mcrl.ope._estimators.episode_terms_kernel`), and its square summed over episodes is a
  quadratic form over pairs of steps: ``max_length^2`` sums, too many for 10,000-step episodes, and no honest
  linearisation avoids them. So these intervals take one more pass with the finished table's normalisers
  (:func:`influence_moments_kernel`), which gives exactly the in-memory pseudo-values; without it
  (``self_normalised_intervals=False``) they are reported as not available;
* the diagnostics that are sums, extremes or log-sums over episodes or steps (all of
  :func:`~mcrl.ope._diagnostics.diagnose` but the weight quantiles, which need every weight): Kish ESS, largest
  weight share, zero weights, ESS over ``t``, lengths, support and logged-probability checks;
* the clipping report (steps and episodes clipped, log-sums of removed and unclipped weights, ``max |G|``).

Doubly robust estimators need a Q model. Given (``q_model``), everything runs in the first pass. Otherwise they are
**cross-fitted**: the first pass fits two Qs (every-visit weighted IS, :func:`~mcrl.ope._estimators.fit_q_kernel`,
whose ``[n_states, n_actions]`` sums merge by log shifts), one on the episodes at even positions of the stream (0,
2, ...) and one on those at odd positions, and dr and wdr are estimated in a second pass over every episode, each
corrected with the Q of the other parity: folds fixed in advance, so a rerun gives the same answer and no episode is
evaluated with a Q it helped fit. (The in-memory path draws two random folds; with ``split=`` set to the even and
odd positions it gives the same numbers.)

Passes after the first read a spill of the four columns they need (:class:`Spill`, about 19 bytes per step, in a
temporary folder deleted at the end) when the source is a one-shot iterator or a file, so a log is read and
checked once. Passes: 1, plus 1 for a fitted Q, plus 1 for the wpdis / wdr intervals (2 more for wdr with a fitted
Q, whose normalisers are final only after the second pass).

Memory: the chunk being processed plus statistics sized by the longest episode (the per-step rows) and by
``n_states * n_actions`` (the Q fit and the logged-probability checks), never by the number of episodes or steps
(:attr:`StreamStatistics.nbytes`).

Intervals in streaming mode are Student t on the per-episode terms, the ``ci="t"`` intervals of
:func:`~mcrl.ope._intervals.evaluate_estimators` (equal to them up to rounding). The bootstrap (resampling whole
episodes), the empirical Bernstein bound and HCOPE (which need every term, or a split chosen on part of them) stay
in memory. See docs/ope-scale.md.
"""

from __future__ import annotations

import math
import queue
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcrl._core.checks import check_gamma, check_threshold
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl._core.threads import prefetched
from mcrl.logs._checks import LARGEST as LARGEST_ID
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._diagnostics import DiagnosticThresholds, support_action_mass
from mcrl.ope._estimators import (
    N_COLUMNS,
    NO_WEIGHT,
    ON_POLICY_TOLERANCE,
    Q_INFLUENCE_NOTE,
    check_estimators,
    check_q_model,
    fit_q_kernel,
    q_from_sums,
)
from mcrl.ope._evaluation import Evaluation
from mcrl.ope._intervals import Estimate
from mcrl.ope._names import DEFAULT_ESTIMATORS, DOUBLY_ROBUST, INFLUENCE_PASS_ESTIMATORS
from mcrl.ope._q_influence import q_coefficients_kernel
from mcrl.ope._stream_kernels import (
    LAST_TERMINATED,
    LAST_TRUNCATED,
    LONGEST,
    MIN_LOGP_TARGET_POSITIVE,
    N_SMALL,
    N_SMALL_TARGET_POSITIVE,
    TERM_ROWS,
    influence_moments_kernel,
    new_running,
    scan_stream_kernel,
)
from mcrl.ope._stream_statistics import (
    DEFAULT_THRESHOLDS,
    ChunkColumns,
    PairSums,
    StreamStatistics,
    Sums,
    empty_table,
    finished_normalisers,
    grown,
    merged_q_sums,
    new_moments,
)

STREAM_CHUNK_ROWS = 1 << 18
"""Rows per chunk of :func:`evaluate_log`: peak memory grows with it, speed does not (docs/ope-scale.md)."""



# ---------------------------------------------------------------------------------------------------------------
# Chunks, the spill, and the passes
# ---------------------------------------------------------------------------------------------------------------


class Spill:
    """The columns of the first pass's chunks in binary files of a temporary folder, read back chunk by chunk.

    Later passes read these instead of the source, so a one-shot iterator needs no second look and a log is read
    and checked once. Per step: ``log rho_t`` and ``R_{t+1}`` (float64), ``S_t`` and ``A_t`` (the smallest integer
    types that hold the spaces); per episode its length; per chunk its numbers of episodes and steps: 19 bytes per
    step for 1,000 states and 4 actions. A writer thread puts the chunks on disk (at most ``SPILL_QUEUE`` waiting),
    so the first pass does not wait for the disk. The folder is deleted by :meth:`close`.
    """

    SPILL_QUEUE = 4

    def __init__(self, directory: str | Path, n_states: int, n_actions: int, step_values: bool = False):
        try:
            self._folder = tempfile.TemporaryDirectory(prefix="mcrl-stream-", dir=directory)
        except OSError as error:
            raise McrlInputError(f"{directory}: cannot make a folder for the spill of the first pass ({error})") \
                from None
        self.dtypes = {"log_ratio": np.dtype(np.float64), "reward": np.dtype(np.float64),
                       "state": np.min_scalar_type(max(n_states - 1, 0)),
                       "action": np.min_scalar_type(max(n_actions - 1, 0)), "lengths": np.dtype(np.int64),
                       "chunks": np.dtype(np.int64)}
        if step_values:  # a Q model's values at every step (float64 Q(S_t, A_t) and V(S_t))
            self.dtypes |= {"q_taken": np.dtype(np.float64), "v": np.dtype(np.float64)}
        self._paths = {name: Path(self._folder.name) / f"{name}.bin" for name in self.dtypes}
        self._files = {name: open(path, "wb") for name, path in self._paths.items()}
        self._queue: queue.Queue = queue.Queue(maxsize=self.SPILL_QUEUE)
        self._error: McrlInputError | None = None
        self._writer = threading.Thread(target=self._drain, name="mcrl-spill", daemon=True)
        self._writer.start()

    @property
    def nbytes(self) -> int:
        """Bytes on disk."""
        return sum(path.stat().st_size for path in self._paths.values() if path.exists())

    def write(self, columns: ChunkColumns) -> None:
        """Queue a chunk for the writer thread (McrlInputError if an earlier write failed)."""
        if self._error is not None:
            raise self._error
        parts = {"log_ratio": columns.log_ratio, "reward": columns.reward, "state": columns.state,
                 "action": columns.action, "lengths": np.diff(columns.offsets),
                 "chunks": np.array([columns.n_episodes, columns.n_steps])}
        if "v" in self.dtypes:
            parts |= {"q_taken": columns.q_taken, "v": columns.v}
        self._queue.put({name: np.asarray(values, dtype=self.dtypes[name]) for name, values in parts.items()})

    def _drain(self) -> None:
        while True:
            parts = self._queue.get()
            if parts is None:
                return
            if self._error is not None:
                continue  # keep taking chunks, so that write() never waits on a dead writer
            try:
                for name, values in parts.items():
                    values.tofile(self._files[name])
            except OSError as error:
                self._error = McrlInputError(f"{self._folder.name}: cannot write the spill of the first pass "
                                             f"({error})")

    def _stop_writer(self) -> None:
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join()
        for file in self._files.values():
            file.close()

    def finish_writing(self) -> None:
        """Wait for the writer; McrlInputError if a write failed."""
        self._stop_writer()
        if self._error is not None:
            raise self._error

    def __iter__(self):
        files = {name: open(path, "rb") for name, path in self._paths.items()}
        try:
            while True:
                record = np.fromfile(files["chunks"], dtype=np.int64, count=2)
                if len(record) < 2:
                    return
                n_episodes, n_steps = (int(x) for x in record)
                lengths = np.fromfile(files["lengths"], dtype=np.int64, count=n_episodes)
                offsets = np.concatenate([[0], np.cumsum(lengths)])
                columns = {name: np.fromfile(files[name], dtype=self.dtypes[name], count=n_steps)
                           for name in self.dtypes if name not in ("lengths", "chunks")}
                yield ChunkColumns(**columns, offsets=offsets)
        finally:
            for file in files.values():
                file.close()

    def close(self) -> None:
        """Stop the writer and delete the folder (never raises for a failed write: :meth:`finish_writing` does)."""
        self._stop_writer()
        self._folder.cleanup()


@dataclass(frozen=True, eq=False)
class ScannedChunk:
    """A clean block whose statistics :class:`FusedScan` added while checking it (nothing else to add): its
    counts, and the reader's largest episode id after it."""

    n_episodes: int
    n_steps: int
    largest_id: int


class FusedScan:
    """The first pass over clean Parquet blocks in one compiled pass (:func:`scan_stream_kernel`): the reader's
    checks, ``log rho_t`` and the statistics of :func:`stream_kernel` and of the logged-probability checks, with no
    decoded column in between.

    Called by :meth:`~mcrl.ope._loading.EvaluationChunks.fused_chunks` with each block of whole episodes: returns
    a :class:`ScannedChunk`, or None when the block is not a clean block of the standard columns (nulls, extra
    columns, or a failed check): the statistics are then as before the block, and the reader's NumPy checks take
    it (an error, or the episodes set aside and the rest yielded as an OffPolicyBatch). For evaluations of one
    pass only (see :func:`fused_scan`).
    """

    def __init__(self, stats: StreamStatistics, state_space: StateSpace, n_actions: int,
                 policy_tables: tuple[np.ndarray, np.ndarray], target_probs: np.ndarray | None):
        self.stats, self.state_space, self.n_actions = stats, state_space, n_actions
        self.defined, self.log_probs = policy_tables
        self.target_probs = np.exp(self.log_probs) if target_probs is None else target_probs
        # The main thread is busy with this kernel and the reader's thread with the decode: pyarrow's parallel
        # decode would only compete with the kernel (10-20 % fewer steps per second, docs/ope-scale.md).
        self.parallel_decode = False
        self.sizes = np.array(state_space.sizes, np.int64)
        self.starts = np.array(state_space.starts, np.int64)
        pairs = stats.pairs
        if pairs.count is None:
            n_pairs = state_space.n * n_actions
            pairs.count, pairs.logp_min, pairs.logp_max = (np.zeros(n_pairs, np.int64), np.full(n_pairs, np.inf),
                                                           np.full(n_pairs, -np.inf))

    def _grow(self, rows: int) -> None:
        """Rows of the per-step statistics for episodes of ``rows`` steps."""
        main = self.stats.main
        main.table = grown(main.table, rows, (NO_WEIGHT,) + (0.0,) * (N_COLUMNS - 1))
        main.square_t = grown(main.square_t, rows, 0.0)
        main.length_counts = grown(main.length_counts, rows + 1, 0)

    def _arrays(self) -> list[np.ndarray]:
        main, pairs = self.stats.main, self.stats.pairs
        return [main.table, main.square_t, main.length_counts, main.episode_counts, main.moments, main.weighted,
                main.clipping, pairs.count, pairs.logp_min, pairs.logp_max]

    def prepared(self, piece, columns) -> tuple[list[tuple], int] | None:
        """The block's record batches as NumPy arguments of the kernel (:func:`mcrl.logs._parquet.scan_segments`) and
        its longest run of one episode id (the table rows it needs), or None if it is not a block of the standard
        columns without nulls. Run by the reader's worker thread."""
        from mcrl.logs._checks import longest_run_kernel
        from mcrl.logs._parquet import scan_segments

        segments = scan_segments(piece, columns, self.state_space)
        return None if segments is None else (segments, int(longest_run_kernel(piece.ids)))

    def __call__(self, piece, columns, largest_before: int | None, prepared: tuple[list[tuple], int] | None
                 ) -> ScannedChunk | None:
        from mcrl.logs._checks import N_RUNS

        if prepared is None:
            return None
        segments, longest = prepared
        n, main = len(piece), self.stats.main
        rows_before = (main.table, main.square_t, main.length_counts)  # not written when _grow makes new ones
        self._grow(longest)
        saved = [x.copy() for x in self._arrays()]
        first, carry, running, pair_small = self.scanned(segments, n, largest_before)
        if (first >= 0).any() or running[LONGEST] > len(main.table):
            for x, copy in zip(self._arrays(), saved, strict=True):
                np.copyto(x, copy)
            main.table, main.square_t, main.length_counts = rows_before  # sized by the kept episodes only
            return None
        pairs = self.stats.pairs
        pairs.n_small += int(pair_small[N_SMALL])
        pairs.n_small_target_positive += int(pair_small[N_SMALL_TARGET_POSITIVE])
        pairs.min_logp_target_positive = min(pairs.min_logp_target_positive,
                                             float(pair_small[MIN_LOGP_TARGET_POSITIVE]))
        return ScannedChunk(int(carry[N_RUNS]), n, int(carry[LARGEST_ID]))

    def scanned(self, segments: list[tuple], n: int, largest_before: int | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One :func:`scan_stream_kernel` pass over a block's ``segments`` (``n`` rows) into the statistics:
        ``(first, carry, running, pair_small)`` as the kernel leaves them, the block's last row checked for an end
        flag (as :func:`mcrl.logs._parquet.scanned_block` does)."""
        from mcrl.logs._checks import N_CHECKS, UNENDED, new_carry

        m, main, pairs = len(self.state_space.names), self.stats.main, self.stats.pairs
        carry, first = new_carry(largest_before), np.full(m + N_CHECKS, -1, np.int64)
        running, pair_small = new_running(), np.array([0.0, 0.0, np.inf])
        offset = 0
        for k, segment in enumerate(segments):
            scan_stream_kernel(*segment[:3], self.sizes, self.starts, segment[3], self.n_actions, *segment[4:],
                               self.defined, self.log_probs, offset, k == len(segments) - 1, self.stats.gamma,
                               self.stats.log_clip, self.stats.log_cap, pairs.log_small, carry, first, running,
                               main.table, main.square_t, main.length_counts, main.episode_counts, main.moments,
                               main.weighted, main.clipping, pairs.count, pairs.logp_min, pairs.logp_max, pair_small)
            offset += len(segment[0])
        if not (running[LAST_TERMINATED] or running[LAST_TRUNCATED]) and first[m + UNENDED] < 0:
            first[m + UNENDED] = n - 1
        return first, carry, running, pair_small


class EmptyStream(McrlInputError):
    """The stream yielded no episode."""


def checked_chunk(data, stats: StreamStatistics, wants_dr: bool) -> OffPolicyBatch:
    """A chunk of the first pass, with the checks the in-memory estimators make (rows counted over the stream)."""
    if not isinstance(data, OffPolicyBatch):
        raise McrlInputError(f"a stream chunk must be an OffPolicyBatch, got {type(data).__name__} (the chunk "
                             f"starting at episode {stats.n_episodes})")
    if "on-policy" in stats.estimators:
        off = np.flatnonzero(~(np.abs(data.log_ratio) <= ON_POLICY_TOLERANCE))
        if off.size:
            k = int(off[0])
            raise McrlInputError(f"on-policy estimator needs target == behaviour, but row {stats.n_steps + k} has "
                                 f"pi/b = {np.exp(data.log_ratio[k]):.6g}")
    if wants_dr and not data.has_q_model:
        raise McrlInputError("dr and wdr need the target policy's probabilities (a policy table) or a Q model of "
                             "the observations, not only logged target log-probabilities")
    if stats.step_q and data.step_values is None:
        raise McrlInputError(f"the chunk starting at episode {stats.n_episodes} has no Q model values, but the "
                             "first had")
    e = data.episodes
    if stats.state_space is not None and (e.state_space, e.n_actions) != (stats.state_space, stats.n_actions):
        raise McrlInputError(f"the chunk starting at episode {stats.n_episodes} has other state or action spaces "
                             "than the first chunk")
    return data


def later_chunks(source, stats: StreamStatistics):
    """``(columns, first episode position)`` of each chunk in a pass after the first: from the spill, or from the
    source again (which must yield the same episodes)."""
    position, rows = 0, 0
    for chunk in source:
        columns = chunk if isinstance(chunk, ChunkColumns) else ChunkColumns.of(chunk)
        if columns.n_episodes == 0:
            continue
        yield columns, position
        position += columns.n_episodes
        rows += columns.n_steps
    if (position, rows) != (stats.n_episodes, stats.n_steps):
        raise McrlInputError(f"the chunks changed between passes: pass {stats.passes + 1} saw {position} episodes "
                             f"and {rows} steps, the first {stats.n_episodes} and {stats.n_steps}")


def fitted_q_sums(columns: ChunkColumns, stats: StreamStatistics, q_sums: list | None) -> list:
    """The two Q fits' sums (:func:`~mcrl.ope._estimators.fit_q_kernel`) over the episodes at even and at odd
    positions so far, this chunk's added (its first episode is at position ``stats.n_episodes``); and the chunk's
    coefficients of each Q in the terms it corrects added to ``stats.q_coefficients``
    (:func:`~mcrl.ope._q_influence.q_coefficients_kernel`)."""
    odd = np.arange(stats.n_episodes, stats.n_episodes + columns.n_episodes) % 2  # the model each episode fits
    sums = tuple(np.empty((2, stats.state_space.n, stats.n_actions)) for _ in range(3))
    fit_q_kernel(columns.log_ratio, columns.reward, columns.state, columns.action, columns.offsets,
                 np.ones(columns.n_episodes), odd, stats.gamma, *sums)
    if stats.q_coefficients is None:
        stats.q_coefficients = np.zeros((2, stats.state_space.n, stats.n_actions))
    q_coefficients_kernel(columns.log_ratio, columns.state, columns.action, columns.offsets, 1 - odd,
                          stats.target_probs, stats.gamma, stats.log_clip, stats.log_cap, stats.q_coefficients)
    fits = [tuple(x[m] for x in sums) for m in (0, 1)]
    return fits if q_sums is None else [merged_q_sums(a, b) for a, b in zip(q_sums, fits, strict=True)]


def first_pass(source, stats: StreamStatistics, wants_dr: bool, fit_q: bool, spill_dir: str | Path | None,
               fused: FusedScan | None = None) -> tuple[tuple[np.ndarray, ...] | None, Spill | None]:
    """The main and pair sums of every episode, the two Q fits' sums (even and odd positions), and (with
    ``spill_dir``) the spill of the columns for the later passes. ``source`` yields OffPolicyBatch chunks, and
    :class:`ScannedChunk` s from ``fused`` (which added their main and pair sums already; one pass only)."""
    q_sums, spill = None, None
    with_dr = stats.q_model is not None or stats.step_q
    try:
        for data in source:
            if isinstance(data, ScannedChunk):
                if stats.state_space is None:
                    stats.state_space, stats.n_actions = fused.state_space, fused.n_actions
                    stats.target_probs = fused.target_probs
                stats.n_episodes += data.n_episodes
                stats.n_steps += data.n_steps
                continue
            data = checked_chunk(data, stats, wants_dr)
            e = data.episodes
            if e.n_episodes == 0:
                continue
            if stats.state_space is None:
                stats.state_space, stats.n_actions, stats.target_probs = e.state_space, e.n_actions, data.target_probs
                if stats.q_model is not None:
                    stats.q_model = check_q_model(stats.q_model, data)
                if spill_dir is not None:
                    spill = Spill(spill_dir, e.state_space.n, e.n_actions, step_values=stats.step_q)
            columns = ChunkColumns.of(data)
            if spill is not None:
                spill.write(columns)
            delta, v_start = stats.corrections(columns, stats.n_episodes)
            stats.main.add(columns, np.ones(e.n_episodes), delta, v_start, e.terminated, e.truncated, stats.gamma,
                           stats.log_clip, stats.log_cap, with_dr)
            stats.pairs.add(data)
            mass = support_action_mass(data)
            if mass is not None:
                stats.action_mass = mass if stats.action_mass is None else stats.action_mass + mass
            if fit_q:
                q_sums = fitted_q_sums(columns, stats, q_sums)
            stats.n_episodes += e.n_episodes
            stats.n_steps += e.n_steps
            del data, e, columns, delta, v_start  # hold no chunk while the next one is read
    except BaseException:
        if spill is not None:
            spill.close()
        raise
    stats.passes += 1
    if spill is not None:
        try:
            spill.finish_writing()
        except BaseException:
            spill.close()
            raise
    if stats.n_episodes == 0:
        raise EmptyStream("the stream has no episodes to evaluate")
    return q_sums, spill


def dr_pass(source, stats: StreamStatistics, wpdis_influence: bool) -> None:
    """With the cross-fitted Qs: the sums of every episode with its corrections (dr, wdr); wpdis's influence
    values if asked."""
    normalisers = finished_normalisers(stats.main, stats.n_episodes) if wpdis_influence else None
    dr = Sums(table=empty_table(len(stats.main.table)), square_t=np.zeros(len(stats.main.table)))
    no_flags = np.zeros(0, bool)
    for columns, position in later_chunks(source, stats):
        delta, v_start = stats.corrections(columns, position)
        dr.add(columns, np.ones(columns.n_episodes), delta, v_start, no_flags, no_flags, stats.gamma,
               stats.log_clip, stats.log_cap, True)
        if normalisers is not None:
            influence_moments_kernel(columns.log_ratio, columns.reward, delta, v_start, columns.offsets,
                                     np.ones(columns.n_episodes, bool), stats.gamma, stats.log_clip, stats.log_cap,
                                     False, *normalisers, stats.main.moments)
    stats.passes += 1
    stats.dr = dr
    if wpdis_influence:
        stats.influence_done.add("wpdis")


def influence_pass(source, stats: StreamStatistics, names: set[str]) -> None:
    """The influence values of ``names`` (wpdis with the main sums, wdr with the doubly robust ones)."""
    with_dr = "wdr" in names
    on_dr = with_dr and stats.fitted_q
    normalisers = finished_normalisers(stats.dr if on_dr else stats.main, stats.n_episodes)
    moments = new_moments()  # the kernel fills both rows; only those of ``names`` are kept
    for columns, position in later_chunks(source, stats):
        delta, v_start = stats.corrections(columns, position) if with_dr else (np.zeros(0), np.zeros(0))
        influence_moments_kernel(columns.log_ratio, columns.reward, delta, v_start, columns.offsets,
                                 np.ones(columns.n_episodes, bool), stats.gamma, stats.log_clip, stats.log_cap,
                                 with_dr, *normalisers, moments)
    stats.passes += 1
    for name in names:
        stats.main.moments[TERM_ROWS[name]] = moments[TERM_ROWS[name]]
    stats.influence_done |= names


FUSED_PAIRS_PER_CHUNK_ROW = 1 / 16
FUSED_PAIRS = 1 << 12
"""The fused first pass copies the pair statistics (``3 n_states n_actions`` numbers) before each block, so it is
used while there are at most ``FUSED_PAIRS`` pairs or ``FUSED_PAIRS_PER_CHUNK_ROW`` per row of a chunk; larger
spaces take the separate kernels."""


def fused_scan(reader, stats: StreamStatistics, one_pass: bool) -> FusedScan | None:
    """The :class:`FusedScan` of a reader's first pass, or None where it does not apply: evaluations of more than
    one pass (``one_pass`` False: the spill and the Q fit would run in the kernel's thread, and the separate kernels,
    spread over two threads, were 15-20 % faster there, docs/ope-scale.md), a source other than Parquet, a target
    given as a column or with behaviour policy ids, log-probabilities of the target outside ``[-inf, 0]``, the
    on-policy estimator (its check of every ratio), a Q model given for dr / wdr (their corrections need the next
    step's state), or a pair table too large to copy per block."""
    tables = reader.policy_tables
    if tables is None:
        return None
    n_pairs = reader.state_space.n * reader.n_actions
    if not one_pass or "on-policy" in stats.estimators or stats.q_model is not None or stats.step_q \
            or n_pairs > max(FUSED_PAIRS, FUSED_PAIRS_PER_CHUNK_ROW * reader.chunk_rows):
        return None
    return FusedScan(stats, reader.state_space, reader.n_actions, tables, reader.target_probs)


def stream_statistics(chunks: Iterable[OffPolicyBatch], estimators=DEFAULT_ESTIMATORS, *, gamma: float = 1.0,
                      clip: float | None = None, truncate: float | None = None, q_model: np.ndarray | None = None,
                      self_normalised_intervals: bool = True, spill_dir: str | Path | None = None,
                      thresholds: DiagnosticThresholds = DEFAULT_THRESHOLDS) -> StreamStatistics:
    """The statistics of every pass :func:`evaluate_stream` makes over ``chunks`` (see the module docstring).

    Passes after the first read a spill of the columns they need (:class:`Spill`) in ``spill_dir``, or in the
    system's temporary folder when ``chunks`` is a one-shot iterator; otherwise (``spill_dir`` None and ``chunks``
    re-iterable, e.g. a list) they iterate ``chunks`` again, which must then yield the same episodes.
    ``thresholds.small_behavior_prob`` sets what the logged-probability checks count as small.

    Args:
        chunks: OffPolicyBatch chunks of whole episodes (one target, one state and action space): a list or iterator.
        estimators: names of :data:`~mcrl.ope._names.ESTIMATORS` (default all but ``on-policy``).
        gamma: discount in ``[0, 1]``.
        clip: as for :func:`~mcrl.ope._estimators.estimate` (None: no clipping).
        truncate: as for :func:`~mcrl.ope._estimators.estimate` (None: no truncation).
        q_model: float ``Q[s, a]`` for dr / wdr, or None to cross-fit it.
        self_normalised_intervals: whether wpdis and wdr get their interval from a further pass (else NaN).
        spill_dir: the folder for the spill, or None (above).
        thresholds: the :class:`DiagnosticThresholds`.

    Returns:
        The :class:`StreamStatistics`; its ``estimates(confidence_level)`` and ``diagnostics(thresholds)`` give the
        results.
    """
    return streamed_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                               self_normalised_intervals=self_normalised_intervals, spill_dir=spill_dir,
                               thresholds=thresholds)


def streamed_statistics(chunks, estimators, *, gamma: float, clip: float | None, truncate: float | None,
                        q_model: np.ndarray | None, self_normalised_intervals: bool, spill_dir: str | Path | None,
                        thresholds: DiagnosticThresholds, reader=None, step_q: str | None = None
                        ) -> StreamStatistics:
    """:func:`stream_statistics`; with ``reader`` (an :class:`~mcrl.ope._loading.EvaluationChunks` over Parquet
    files, ``chunks`` ignored) the first pass takes its clean blocks through :class:`FusedScan` when it can (see
    :func:`fused_scan`), the others as chunks. ``step_q``: the name of the Q model whose values come with every
    chunk (``OffPolicyBatch.step_values``), else None."""
    estimators = check_estimators(estimators)
    gamma = check_gamma(gamma)
    log_clip, log_cap = check_threshold(clip, "clip"), check_threshold(truncate, "truncate")
    wants_dr = any(name in DOUBLY_ROBUST for name in estimators)
    fit_q = wants_dr and q_model is None and step_q is None
    influence = {name for name in INFLUENCE_PASS_ESTIMATORS if name in estimators} if self_normalised_intervals \
        else set()
    if spill_dir is None and iter(chunks) is chunks and (fit_q or influence):
        spill_dir = tempfile.gettempdir()
    small = thresholds.small_behavior_prob
    stats = StreamStatistics(estimators, gamma, clip, truncate, log_clip, log_cap,
                             PairSums(math.log(small) if small > 0 else -math.inf),
                             q_model=q_model if wants_dr else None, q_source="given" if wants_dr and not fit_q else "",
                             step_q=wants_dr and step_q is not None)
    if stats.step_q:
        stats.q_source = f"given: {step_q} (per step)"
    spill_dir = spill_dir if fit_q or influence else None
    fused = None if reader is None else fused_scan(reader, stats, one_pass=spill_dir is None)
    if fused is not None:
        chunks = reader.fused_chunks(fused)
    elif reader is not None:
        chunks = prefetched(reader)
    q_sums, spill = first_pass(chunks, stats, wants_dr, fit_q, spill_dir, fused)
    later = chunks if spill is None else spill
    try:
        if fit_q:
            if stats.n_episodes < 2:
                raise McrlInputError("cross-fitting a Q model on two folds of the episodes needs at least 2 episodes")
            stats.cross_fitted = tuple(q_from_sums(q_num, q_den) for q_num, q_den, _ in q_sums)
            stats.q_fit_sums = tuple(np.stack(parts) for parts in zip(*q_sums, strict=True))
            stats.q_source = (f"cross-fitted: fitted on the {(stats.n_episodes + 1) // 2} episodes at even positions "
                              f"and on the {stats.n_episodes // 2} at odd positions (every-visit weighted IS), each "
                              f"used on the other; {Q_INFLUENCE_NOTE}")
            dr_pass(later, stats, "wpdis" in influence)
            influence -= stats.influence_done
        if influence:
            influence_pass(later, stats, influence)
    finally:
        if spill is not None:
            stats.spill_nbytes = spill.nbytes
            spill.close()
    stats.notes.append(f"streaming: {stats.passes} pass{'es' if stats.passes > 1 else ''} over the chunks"
                       + (f" (after the first, over a {stats.spill_nbytes / 2**20:.0f} MiB spill of the columns "
                          "they need)" if spill is not None else ""))
    return stats


def evaluate_stream(chunks: Iterable[OffPolicyBatch], estimators=DEFAULT_ESTIMATORS, *, gamma: float = 1.0,
                    clip: float | None = None, truncate: float | None = None, q_model: np.ndarray | None = None,
                    confidence_level: float = 0.95, self_normalised_intervals: bool = True,
                    spill_dir: str | Path | None = None) -> dict[str, Estimate]:
    """Every requested estimate of a stream of off-policy chunks, with a Student t interval, in bounded memory.

    Args:
        chunks: OffPolicyBatch chunks of whole episodes (one target policy, one state and action space), e.g.
            :func:`~mcrl.ope._loading.iter_evaluation_chunks`.
        estimators: names from :data:`~mcrl.ope._names.ESTIMATORS`.
        gamma, clip, truncate: as for :func:`~mcrl.ope._estimators.estimate`.
        q_model: ``Q[s, a]`` for dr / wdr; None fits it on the episodes at even positions and estimates on the odd.
        confidence_level: the intervals' level in (0, 1).
        self_normalised_intervals: whether wpdis and wdr get their interval from a further pass (else NaN).
        spill_dir: where passes after the first keep the columns they read (see :func:`stream_statistics`).

    The values equal :func:`~mcrl.ope._intervals.evaluate_estimators` on the concatenated chunks (with the even/odd
    split for a fitted Q), and the intervals its ``ci="t"`` ones, up to rounding.
    """
    stats = stream_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate, q_model=q_model,
                              self_normalised_intervals=self_normalised_intervals, spill_dir=spill_dir)
    return stats.estimates(confidence_level)


# ---------------------------------------------------------------------------------------------------------------
# From a file
# ---------------------------------------------------------------------------------------------------------------

LogEvaluation = Evaluation
"""The name of :class:`~mcrl.ope._evaluation.Evaluation` when streamed evaluation returned a type of its own."""


def evaluate_log(path: str | Path, target, estimators=DEFAULT_ESTIMATORS, *, columns: Mapping[str, str] | None = None,
                 on_bad_episode: str = "error", quarantine_path: str | Path | None = None,
                 state_space: StateSpace | None = None, n_actions: int | None = None, env=None,
                 chunk_rows: int = STREAM_CHUNK_ROWS, gamma: float = 1.0, clip: float | None = None,
                 truncate: float | None = None, q_model=None, confidence_level: float = 0.95,
                 self_normalised_intervals: bool = True, spill_dir: str | Path | None = None,
                 thresholds: DiagnosticThresholds = DEFAULT_THRESHOLDS, target_output: str = "probs") -> Evaluation:
    """Evaluate a log of any size: :func:`~mcrl.ope._loading.iter_evaluation_chunks` then :func:`evaluate_stream`.

    ``path``, ``target``, ``columns``, ``on_bad_episode``, ``quarantine_path``, ``state_space``, ``n_actions``,
    ``env``, ``chunk_rows`` and ``target_output`` go to the reader, the rest to :func:`stream_statistics`;
    ``q_model`` is a table ``Q[s, a]`` for the estimators, or a function of the observations that the reader calls
    on every block (see :func:`~mcrl.ope._loading.iter_evaluation_chunks`). The log is read and checked
    once, one chunk ahead in a worker thread (:func:`prefetched`); passes after the first (a fitted Q, the wpdis /
    wdr intervals) read a spill of the columns they need in ``spill_dir`` (default: the system's temporary
    folder; about 19 bytes per step, deleted at the end).

    Args:
        path: the log: a Parquet file or folder, a CSV or a JSON Lines file (see ``iter_evaluation_chunks``).
        target: a :class:`~mcrl.TabularPolicy`, a ``{"column": ...}`` mapping, or a function of the observations.
        estimators: names of :data:`~mcrl.ope._names.ESTIMATORS` (default all but ``on-policy``).
        columns: canonical column name -> the log's column name, or None.
        on_bad_episode: ``"error"`` (McrlInputError at the first bad row) or ``"skip"`` (set the episode aside).
        quarantine_path: the Parquet file for the episodes set aside; required with ``"skip"``.
        state_space: the log's state space, or None (from the metadata, ``env`` or the target, else inferred).
        n_actions: the number of actions, or None (as for ``state_space``).
        env: an :class:`~mcrl.envs.Environment` giving both spaces, or None.
        chunk_rows: about how many rows each chunk holds (whole episodes; default 2^18).
        gamma: discount in ``[0, 1]``.
        clip: as for :func:`~mcrl.ope._estimators.estimate` (None: no clipping).
        truncate: as for :func:`~mcrl.ope._estimators.estimate` (None: no truncation).
        q_model: float ``Q[s, a]``, a function of the observations returning ``[n, k]``, or None to cross-fit dr / wdr.
        confidence_level: the intervals' level in (0, 1).
        self_normalised_intervals: whether wpdis and wdr get their interval from a further pass (else NaN).
        spill_dir: the folder for the spill, or None for the system's temporary folder.
        thresholds: the :class:`DiagnosticThresholds` the diagnostics and logged-probability checks use.
        target_output: ``"probs"`` or ``"logits"`` (a function target's output is softmaxed).

    Returns:
        An :class:`~mcrl.ope._evaluation.Evaluation`: the estimates, diagnostics, counts read and set aside, and the
        passes made.

    McrlInputError if every episode was set aside.
    """
    from mcrl.ope._fitted_q import fitted_q_spec
    from mcrl.ope._loading import iter_evaluation_chunks

    if fitted_q_spec(q_model) is not None:
        raise McrlInputError(f"q_model={q_model!r} needs the logs in memory (the fit reads all of them before the "
                             "evaluation): load_for_evaluation(path, target, q_model=...), then evaluate_estimators")
    start_numba()
    start = time.perf_counter()
    q_function = q_model if callable(q_model) else None
    chunks = iter_evaluation_chunks(path, target, columns=columns, on_bad_episode=on_bad_episode,
                                    quarantine_path=quarantine_path, state_space=state_space, n_actions=n_actions,
                                    env=env, chunk_rows=chunk_rows, q_model=q_function, target_output=target_output)
    try:
        stats = streamed_statistics(chunks, estimators, gamma=gamma, clip=clip, truncate=truncate,
                                    q_model=None if q_function is not None else q_model,
                                    self_normalised_intervals=self_normalised_intervals,
                                    spill_dir=tempfile.gettempdir() if spill_dir is None else spill_dir,
                                    thresholds=thresholds, reader=chunks, step_q=chunks.q_model_name)
    except EmptyStream:
        raise McrlInputError(f"{chunks.path}: no episode is left to evaluate: all {chunks.n_episodes_read} "
                             f"episodes were set aside (see {chunks.quarantine_path})") from None
    estimates = stats.estimates(confidence_level)
    diagnostics = stats.diagnostics(thresholds)
    return Evaluation(
        chunks.target_name, estimates, diagnostics, stats.n_episodes, stats.n_steps, chunks.n_rows,
        chunks.n_episodes_read, chunks.skipped, chunks.quarantine_path, dict(chunks.behavior_policy_ids), chunks.files,
        chunks.format, "stream", stats.passes, time.perf_counter() - start, statistics_nbytes=stats.nbytes,
        spill_nbytes=stats.spill_nbytes,
    )
