"""Episode logs on disk: an :class:`~mcrl.EpisodeBatch` as a Parquet table with one row per step.

The format (``mcrl.episodes/1``, described in ``docs/log-format.md``) has the columns::

    episode_id  int64    the episode; an episode's rows are contiguous and ids strictly increase down the file
    t           int64    0, 1, ..., len - 1 within the episode
    <obs ...>   int64    one column per observation component, named by ``StateSpace.names``
    action      int64    A_t in [0, n_actions)
    reward      float64  R_{t+1}, finite
    terminated  bool     set on the last step of an episode that reached a terminal state
    truncated   bool     set on the last step of an episode that was cut off
    behavior_prob  float64  b(A_t | S_t) in (0, 1]; null where unknown
    behavior_logp  float64  log b(A_t | S_t), finite and <= 0; null where unknown

and the Arrow schema metadata key ``mcrl`` holds JSON with the format tag, the state space, ``n_actions`` and
the environment's id and options. :func:`write_episodes` writes both behaviour columns; a reader needs one of
them and prefers ``behavior_logp`` (so logs written by mcrl restore bit-identical log-probabilities).

Reading is built for logs larger than memory: :func:`open_log` checks the files' schemas and metadata, and
:meth:`EpisodeLog.chunks` yields validated :class:`StepChunk` s one Arrow record batch at a time, carrying an
:class:`EpisodeCarry` (the last row's episode, ``t`` and end flag) across batch and file boundaries, so
episodes may straddle row groups and files. :func:`read_episodes` composes the chunks into one batch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mcrl._episodes import EpisodeBatch
from mcrl._errors import McrlInputError
from mcrl._policies import PROBABILITY_TOLERANCE
from mcrl._spaces import StateSpace

FORMAT = "mcrl.episodes/1"
"""The format tag written to, and required in, the ``mcrl`` schema metadata."""

METADATA_KEY = b"mcrl"

DEFAULT_CHUNK_ROWS = 1 << 20
"""Rows per record batch when reading: memory use is proportional to this, not to the size of the log."""

INTEGER_COLUMNS = ("episode_id", "t", "action")
FLAG_COLUMNS = ("terminated", "truncated")
BEHAVIOR_COLUMNS = ("behavior_prob", "behavior_logp")
RESERVED_COLUMNS = (*INTEGER_COLUMNS, "reward", *FLAG_COLUMNS, *BEHAVIOR_COLUMNS)
FLAGS = "columns 'terminated'/'truncated'"


# ---------------------------------------------------------------------------------------------------- writing


def write_episodes(batch: EpisodeBatch, path: str | Path, *, env_id: str | None = None,
                   env_options: dict[str, Any] | None = None, row_group_size: int = 1_000_000) -> Path:
    """Write ``batch`` to the Parquet file ``path`` in the one-row-per-step format; returns the path.

    ``behavior_logp`` is written as is and ``behavior_prob`` as ``exp(behavior_logp)``; steps whose
    log-probability is unknown (NaN) are null in both. Episode ids must strictly increase (batches from
    :func:`mcrl.simulate` and :func:`~mcrl._episodes.concatenate` number them 0..n-1).
    """
    if isinstance(row_group_size, bool) or not isinstance(row_group_size, int) or row_group_size < 1:
        raise McrlInputError(f"row_group_size must be a positive integer, got {row_group_size!r}")
    table = episode_table(batch, env_id=env_id, env_options=env_options)
    path = Path(path)
    try:
        pq.write_table(table, path, row_group_size=row_group_size)
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{path}: cannot write the episode log ({_first_line(error)})") from None
    return path


def episode_table(batch: EpisodeBatch, *, env_id: str | None = None,
                  env_options: dict[str, Any] | None = None) -> pa.Table:
    """The Arrow table of ``batch``: one row per step, with the ``mcrl`` schema metadata."""
    if batch.n_episodes == 0:
        raise McrlInputError("the episode batch is empty; there is nothing to write")
    check_column_names(batch.state_space)
    decreasing = np.flatnonzero(np.diff(batch.episode_id) <= 0)
    if decreasing.size:
        i = int(decreasing[0])
        raise McrlInputError(
            f"episode ids must strictly increase to be written, but episode {batch.episode_id[i + 1]} "
            f"follows episode {batch.episode_id[i]} (positions {i} and {i + 1} of the batch)"
        )
    unknown = np.isnan(batch.behavior_logp)
    columns: dict[str, pa.Array] = {
        "episode_id": pa.array(np.repeat(batch.episode_id, batch.lengths)),
        "t": pa.array(batch.t),
    }
    for name, values in zip(batch.state_space.names, batch.state_space.components(batch.state), strict=True):
        columns[name] = pa.array(values)
    columns |= {
        "action": pa.array(batch.action),
        "reward": pa.array(batch.reward),
        "terminated": pa.array(batch.terminated),
        "truncated": pa.array(batch.truncated),
        "behavior_prob": pa.array(np.exp(batch.behavior_logp), mask=unknown),
        "behavior_logp": pa.array(batch.behavior_logp, mask=unknown),
    }
    metadata = log_metadata(batch.state_space, batch.n_actions, env_id, env_options)
    return pa.table(columns).replace_schema_metadata({METADATA_KEY: metadata})


def log_metadata(state_space: StateSpace, n_actions: int, env_id: str | None,
                 env_options: dict[str, Any] | None) -> bytes:
    """The JSON stored under the ``mcrl`` schema metadata key."""
    if env_id is not None and not isinstance(env_id, str):
        raise McrlInputError(f"env_id must be a string, got {env_id!r}")
    document = {
        "format": FORMAT,
        "state_space": {
            "sizes": list(state_space.sizes), "starts": list(state_space.starts),
            "names": list(state_space.names), "is_tuple": state_space.is_tuple,
        },
        "n_actions": int(n_actions),
        "env_id": env_id,
        "env_options": env_options,
    }
    try:
        return json.dumps(document, allow_nan=False).encode()
    except (TypeError, ValueError) as error:
        raise McrlInputError(f"env_options must be JSON data (numbers, strings, lists, dicts): {error}") \
            from None


def check_column_names(state_space: StateSpace) -> None:
    """McrlInputError unless the observation column names are distinct and not names of other log columns."""
    names = state_space.names
    clash = [name for name in names if name in RESERVED_COLUMNS]
    if clash:
        raise McrlInputError(f"observation component {clash[0]!r} has the name of another log column")
    if len(set(names)) != len(names):
        raise McrlInputError(f"observation component names {list(names)} are not distinct")


# ---------------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class StepChunk:
    """Validated steps of one record batch of a log, as EpisodeBatch columns (all ``[n_rows]``).

    ``first_row`` is the position of the chunk's first row in ``file``. ``behavior_logp`` is NaN where the
    log gives no behaviour probability (null). The chunk's first episode may have begun in an earlier chunk
    and its last may go on in the next.
    """

    file: Path
    first_row: int
    episode_id: np.ndarray
    t: np.ndarray
    state: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    behavior_logp: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class EpisodeCarry:
    """What the order checks need from the rows before a chunk: the last row's episode, ``t`` and end flag.

    ``last_id`` is None before the first row of a log.
    """

    last_id: int | None = None
    last_t: int = -1
    last_ended: bool = True
    last_row: int = -1


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """An opened episode log (one Parquet file or a folder of them) whose schemas and metadata were checked.

    Attributes:
        files: the Parquet files, in the order they are read (sorted by name for a folder).
        state_space: the observation space (from the metadata, the caller, or inferred).
        n_actions: the number of actions.
        env_id: the environment id recorded in the metadata, or None.
        env_options: the environment options recorded in the metadata, or None.
    """

    files: tuple[Path, ...]
    state_space: StateSpace
    n_actions: int
    env_id: str | None = None
    env_options: dict[str, Any] | None = None

    def chunks(self, chunk_rows: int = DEFAULT_CHUNK_ROWS) -> Iterator[StepChunk]:
        """Validated chunks of at most ``chunk_rows`` steps, in file order; raises McrlInputError at the first
        bad row, including a log whose last episode never ends."""
        if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int) or chunk_rows < 1:
            raise McrlInputError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
        carry = EpisodeCarry()
        for file in self.files:
            parquet = _parquet_file(file)
            columns = [*log_columns(self.state_space.names), *behavior_columns_of(parquet.schema_arrow, file)]
            first_row = 0
            for record_batch in _record_batches(parquet, file, columns, chunk_rows):
                if record_batch.num_rows == 0:
                    continue
                chunk = decode_chunk(record_batch, self.state_space, self.n_actions, file, first_row)
                carry = check_episode_order(chunk, carry)
                first_row += len(chunk)
                yield chunk
        check_log_end(carry, self.files[-1])


def read_episodes(path: str | Path, *, state_space: StateSpace | None = None, n_actions: int | None = None,
                  chunk_rows: int = DEFAULT_CHUNK_ROWS) -> EpisodeBatch:
    """Read an episode log (a Parquet file, or a folder of ``.parquet`` files read in sorted name order).

    Without ``mcrl`` metadata the caller's ``state_space`` and ``n_actions`` are used; if they are not given
    either, the observation columns are the columns that are not standard log columns, each with start 0 and
    size ``max + 1``, and ``n_actions`` is ``max(action) + 1``. Every failed check raises one McrlInputError
    naming the file, column, episode and row.
    """
    log = open_log(path, state_space=state_space, n_actions=n_actions)
    chunks = list(log.chunks(chunk_rows))

    def column(name: str) -> np.ndarray:
        return np.concatenate([getattr(chunk, name) for chunk in chunks])

    episode_id = column("episode_id")
    starts = np.flatnonzero(np.concatenate([[True], episode_id[1:] != episode_id[:-1]]))
    offsets = np.append(starts, len(episode_id)).astype(np.int64)
    return EpisodeBatch(
        offsets, column("state"), column("action"), column("reward"), column("terminated"),
        column("truncated"), column("behavior_logp"), log.state_space, log.n_actions, episode_id[starts],
    )


def open_log(path: str | Path, *, state_space: StateSpace | None = None,
             n_actions: int | None = None) -> EpisodeLog:
    """Check the files' schemas and metadata and settle the state space and number of actions (see
    :func:`read_episodes`); the rows are checked as :meth:`EpisodeLog.chunks` reads them."""
    files = log_files(Path(path))
    parquets = [_parquet_file(file) for file in files]
    for file, parquet in zip(files, parquets, strict=True):
        if parquet.metadata.num_rows == 0:
            raise McrlInputError(f"{file}: the episode log is empty (no rows)")
    schemas = [parquet.schema_arrow for parquet in parquets]
    recorded = recorded_layout(files, schemas)
    state_space = _agreed(state_space, recorded.get("state_space"), files[0], "state space")
    n_actions = _agreed(n_actions, recorded.get("n_actions"), files[0], "number of actions")
    if n_actions is not None and (isinstance(n_actions, bool) or not isinstance(n_actions, int)
                                  or n_actions < 1):
        raise McrlInputError(f"n_actions must be a positive integer, got {n_actions!r}")
    names = observation_names(schemas[0], files[0]) if state_space is None else state_space.names
    for file, schema in zip(files, schemas, strict=True):
        check_schema(schema, names, file)
    if state_space is None:
        state_space = inferred_state_space(files, names)
    check_column_names(state_space)
    if n_actions is None:
        n_actions = inferred_n_actions(files)
    return EpisodeLog(
        tuple(files), state_space, n_actions, recorded.get("env_id"), recorded.get("env_options")
    )


def log_files(path: Path) -> list[Path]:
    """``[path]`` for a file, or the ``.parquet`` files of a folder sorted by name."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".parquet" and p.is_file())
        if not files:
            raise McrlInputError(f"{path}: the folder holds no .parquet files")
        return files
    if not path.exists():
        raise McrlInputError(f"{path}: no such file or folder")
    return [path]


def log_columns(observation_names: Sequence[str]) -> list[str]:
    """The columns every log must have, in the order mcrl writes them."""
    return ["episode_id", "t", *observation_names, "action", "reward", *FLAG_COLUMNS]


def behavior_columns_of(schema: pa.Schema, file: Path) -> list[str]:
    """The behaviour columns a file has; McrlInputError if it has neither."""
    present = [name for name in BEHAVIOR_COLUMNS if name in schema.names]
    if not present:
        raise McrlInputError(
            f"{file}: missing column 'behavior_logp' (or 'behavior_prob'), the behaviour policy's "
            f"probability of each action (null where unknown)"
        )
    return present


# --------------------------------------------------------------------------------- metadata and schema checks


def recorded_layout(files: Sequence[Path], schemas: Sequence[pa.Schema]) -> dict[str, Any]:
    """What the files' ``mcrl`` metadata records (``{}`` if none has any); McrlInputError if two disagree."""
    layouts = [(file, parsed_metadata(schema, file)) for file, schema in zip(files, schemas, strict=True)]
    layouts = [(file, layout) for file, layout in layouts if layout is not None]
    if not layouts:
        return {}
    first_file, first = layouts[0]
    for file, layout in layouts[1:]:
        for key in ("state_space", "n_actions", "env_id", "env_options"):
            if layout[key] != first[key]:
                raise McrlInputError(
                    f"{file}: metadata {key} {_describe(layout[key])} differs from {first_file}'s "
                    f"{_describe(first[key])}"
                )
    return first


def parsed_metadata(schema: pa.Schema, file: Path) -> dict[str, Any] | None:
    """The ``mcrl`` metadata of one file with its state space as a StateSpace, or None if it has none."""
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        return None
    try:
        document = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as error:
        raise McrlInputError(f"{file}: the 'mcrl' schema metadata is not valid JSON ({error})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        found = document.get("format") if isinstance(document, dict) else document
        raise McrlInputError(f"{file}: unsupported episode log format {found!r}; this mcrl reads {FORMAT!r}")
    try:
        space = document["state_space"]
        state_space = StateSpace(
            tuple(_int(v) for v in space["sizes"]), tuple(_int(v) for v in space["starts"]),
            tuple(_str(v) for v in space["names"]), _bool(space["is_tuple"]),
        )
        n_actions = _int(document["n_actions"])
        env_id = document.get("env_id")
        env_options = document.get("env_options")
        if min(state_space.sizes) < 1 or n_actions < 1 or not isinstance(env_id, str | None) \
                or not isinstance(env_options, dict | None):
            raise ValueError("a size, n_actions, env_id or env_options has an impossible value")
    except (KeyError, TypeError, ValueError) as error:
        raise McrlInputError(f"{file}: malformed 'mcrl' schema metadata ({_first_line(error)})") from None
    return {"state_space": state_space, "n_actions": n_actions, "env_id": env_id, "env_options": env_options}


def check_schema(schema: pa.Schema, observation_names: Sequence[str], file: Path) -> None:
    """McrlInputError naming the first missing column or column of the wrong type."""
    expected = {name: ("integer", pa.types.is_integer) for name in INTEGER_COLUMNS}
    expected |= {name: ("integer or bool", _is_integer_or_bool) for name in observation_names}
    expected |= {"reward": ("floating-point or integer", _is_number)}
    expected |= {name: ("bool", pa.types.is_boolean) for name in FLAG_COLUMNS}
    expected |= {name: ("floating-point", pa.types.is_floating) for name in BEHAVIOR_COLUMNS}
    for name in log_columns(observation_names):
        if name not in schema.names:
            raise McrlInputError(f"{file}: missing column {name!r} (the file has {', '.join(schema.names)})")
    behavior_columns_of(schema, file)
    for name, (kind, accepts) in expected.items():
        if name in schema.names and not accepts(schema.field(name).type):
            found = schema.field(name).type
            raise McrlInputError(f"{file}: column {name!r} has type {found}, expected {kind}")


def observation_names(schema: pa.Schema, file: Path) -> list[str]:
    """The columns of a metadata-less file that are not standard log columns: its observation components."""
    names = [name for name in schema.names if name not in RESERVED_COLUMNS]
    if not names:
        raise McrlInputError(f"{file}: missing observation columns (the file has {', '.join(schema.names)})")
    return names


def inferred_state_space(files: Sequence[Path], names: list[str]) -> StateSpace:
    """Components with start 0 and size ``max + 1`` over all files (a Discrete space if there is one)."""
    sizes = [int(_column_max(files, name)) + 1 for name in names]
    if len(names) == 1:
        return StateSpace.discrete(sizes[0], name=names[0])
    return StateSpace.tuple_of(sizes, names)


def inferred_n_actions(files: Sequence[Path]) -> int:
    return int(_column_max(files, "action")) + 1


def _column_max(files: Sequence[Path], name: str) -> int:
    """The largest value of an integer or bool column over all files; McrlInputError at a negative value."""
    largest = 0
    for file in files:
        parquet = _parquet_file(file)
        names = parquet.schema_arrow.names
        if name not in names:
            raise McrlInputError(f"{file}: missing column {name!r} (the file has {', '.join(names)})")
        field_type = parquet.schema_arrow.field(name).type
        if not _is_integer_or_bool(field_type):
            raise McrlInputError(f"{file}: column {name!r} has type {field_type}, expected integer or bool")
        first_row = 0
        for record_batch in _record_batches(parquet, file, ["episode_id", name], DEFAULT_CHUNK_ROWS):
            values = _valid(record_batch.column(1).cast(pa.int64()))
            negative = np.flatnonzero(values < 0)
            if negative.size:
                row = int(negative[0])
                raise _row_error(
                    file, f"column {name!r}", record_batch.column(0)[row].as_py(), first_row + row,
                    f"value {values[row]} is negative; pass the state space and n_actions to read this log",
                )
            largest = max(largest, int(values.max(initial=0)))
            first_row += record_batch.num_rows
    return largest


# ------------------------------------------------------------------------------------------- per-chunk checks


def decode_chunk(record_batch: pa.RecordBatch, state_space: StateSpace, n_actions: int, file: Path,
                 first_row: int) -> StepChunk:
    """The validated columns of one record batch whose schema passed :func:`check_schema`.

    Checks: no nulls (except in behaviour columns, where null means unknown), observations inside the state
    space, actions in ``[0, n_actions)``, finite rewards, ``behavior_prob`` in ``(0, 1]``, ``behavior_logp``
    finite and ``<= 0``, and, where both are given, ``|exp(behavior_logp) - behavior_prob| <= 1e-6``.
    """
    episode_id = None

    def fail(column: str, row: int, problem: str) -> McrlInputError:
        episode = None if episode_id is None else episode_id[row]
        return _row_error(file, f"column {column!r}", episode, first_row + row, problem)

    def required(name: str, arrow_type: pa.DataType) -> np.ndarray:
        array = record_batch.column(name)
        if array.null_count:
            row = int(np.flatnonzero(array.is_null().to_numpy(zero_copy_only=False))[0])
            raise fail(name, row, "value is missing (null)")
        return _cast(array, arrow_type, lambda row, problem: fail(name, row, problem))

    episode_id = required("episode_id", pa.int64())
    t = required("t", pa.int64())
    state = np.zeros(record_batch.num_rows, np.int64)
    for name, size, start in zip(state_space.names, state_space.sizes, state_space.starts, strict=True):
        component = required(name, pa.int64())
        outside = np.flatnonzero((component < start) | (component >= start + size))
        if outside.size:
            row = int(outside[0])
            raise fail(name, row, f"value {component[row]} is outside [{start}, {start + size - 1}]")
        state = state * size + (component - start)
    action = required("action", pa.int64())
    outside = np.flatnonzero((action < 0) | (action >= n_actions))
    if outside.size:
        row = int(outside[0])
        raise fail("action", row, f"action {action[row]} is outside [0, {n_actions - 1}]")
    reward = required("reward", pa.float64())
    not_finite = np.flatnonzero(~np.isfinite(reward))
    if not_finite.size:
        row = int(not_finite[0])
        raise fail("reward", row, f"reward {reward[row]} is not finite")
    terminated = required("terminated", pa.bool_())
    truncated = required("truncated", pa.bool_())
    behavior_logp = behavior_log_probabilities(record_batch, fail)
    return StepChunk(
        file, first_row, episode_id, t, state, action, reward, terminated, truncated, behavior_logp
    )


def behavior_log_probabilities(record_batch: pa.RecordBatch, fail) -> np.ndarray:
    """float64 ``[n_rows]``: ``behavior_logp`` where given, else ``log(behavior_prob)``, else NaN (unknown).

    ``fail(column, row, problem)`` makes the error for a bad value.
    """
    n = record_batch.num_rows
    logp, logp_given = np.full(n, np.nan), np.zeros(n, bool)
    prob, prob_given = np.full(n, np.nan), np.zeros(n, bool)
    names = record_batch.schema.names
    if "behavior_prob" in names:
        prob, prob_given = _nullable_float(record_batch.column("behavior_prob"))
        bad = np.flatnonzero(prob_given & ~((prob > 0) & (prob <= 1)))
        if bad.size:
            row = int(bad[0])
            raise fail("behavior_prob", row, f"probability {prob[row]} is not in (0, 1]")
    if "behavior_logp" in names:
        logp, logp_given = _nullable_float(record_batch.column("behavior_logp"))
        bad = np.flatnonzero(logp_given & ~(np.isfinite(logp) & (logp <= 0)))
        if bad.size:
            row = int(bad[0])
            raise fail("behavior_logp", row, f"log-probability {logp[row]} is not finite and <= 0")
    disagree = np.flatnonzero(logp_given & prob_given & (np.abs(np.exp(logp) - prob) > PROBABILITY_TOLERANCE))
    if disagree.size:
        row = int(disagree[0])
        raise fail("behavior_prob", row, f"probability {prob[row]} disagrees with behavior_logp {logp[row]} "
                                         f"(exp = {math.exp(logp[row])})")
    return np.where(logp_given, logp, np.log(prob))


def check_episode_order(chunk: StepChunk, carry: EpisodeCarry) -> EpisodeCarry:
    """Check the episode structure of a chunk given the rows before it; returns the carry for the next chunk.

    Each episode is a contiguous block of rows with ``t = 0, 1, ..., len - 1``; episode ids strictly increase
    down the log; ``terminated`` or ``truncated`` is set on an episode's last step and on no other.
    """
    n = len(chunk)
    episode, t = chunk.episode_id, chunk.t
    ended = chunk.terminated | chunk.truncated
    has_previous = carry.last_id is not None
    previous_episode = np.concatenate([[carry.last_id if has_previous else -1], episode[:-1]])
    previous_t = np.concatenate([[carry.last_t], t[:-1]])
    previous_ended = np.concatenate([[carry.last_ended], ended[:-1]])
    first_of_log = np.zeros(n, bool)
    first_of_log[0] = not has_previous
    starts = first_of_log | (episode != previous_episode)
    follows = starts & ~first_of_log
    checks = [
        (follows & (episode < previous_episode), "column 'episode_id'", lambda i: (
            f"episode {episode[i]} comes after episode {previous_episode[i]}; the rows of each episode must "
            f"be contiguous and episode ids must increase down the log")),
        (follows & ~previous_ended, FLAGS, lambda i: (
            f"episode {episode[i]} starts here, but the last step (t={previous_t[i]}) of episode "
            f"{previous_episode[i]} has neither flag set")),
        (~starts & previous_ended, FLAGS, lambda i: (
            f"the episode goes on at t={t[i]} after a step with a flag set; only an episode's last step may "
            f"set 'terminated' or 'truncated'")),
        (starts & (t != 0), "column 't'", lambda i: f"the episode starts at t={t[i]}, expected t=0"),
        (~starts & (t == previous_t), "column 't'", lambda i: f"duplicate t={t[i]}"),
        (~starts & (t != previous_t + 1), "column 't'", lambda i: (
            f"t={t[i]} follows t={previous_t[i]}, expected t={previous_t[i] + 1}")),
    ]
    failures = [(int(np.argmax(mask)), k) for k, (mask, _, _) in enumerate(checks) if mask.any()]
    if failures:
        i, k = min(failures)
        _, columns, problem = checks[k]
        raise _row_error(chunk.file, columns, episode[i], chunk.first_row + i, problem(i))
    return EpisodeCarry(int(episode[-1]), int(t[-1]), bool(ended[-1]), chunk.first_row + n - 1)


def check_log_end(carry: EpisodeCarry, last_file: Path) -> None:
    """McrlInputError if the log has no rows or its last episode has neither flag set on its last step."""
    if carry.last_id is None:
        raise McrlInputError(f"{last_file}: the episode log is empty (no rows)")
    if not carry.last_ended:
        raise _row_error(
            last_file, FLAGS, carry.last_id, carry.last_row,
            f"the log ends, but the episode's last step (t={carry.last_t}) has neither flag set",
        )


# ---------------------------------------------------------------------------------------------------- helpers


def _row_error(file: Path, columns: str, episode_id, row: int, problem: str) -> McrlInputError:
    episode = "" if episode_id is None else f", episode {episode_id}"
    return McrlInputError(f"{file}: {columns}{episode}, row {row}: {problem}")


def _parquet_file(file: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(file)
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{file}: not a readable Parquet file ({_first_line(error)})") from None


def _record_batches(parquet: pq.ParquetFile, file: Path, columns: list[str], chunk_rows: int
                    ) -> Iterator[pa.RecordBatch]:
    """The file's record batches, turning pyarrow's errors on a damaged file into one McrlInputError."""
    batches = parquet.iter_batches(batch_size=chunk_rows, columns=columns)
    while True:
        try:
            record_batch = next(batches)
        except StopIteration:
            return
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{file}: not a readable Parquet file ({_first_line(error)})") from None
        yield record_batch


def _cast(array: pa.Array, arrow_type: pa.DataType, fail) -> np.ndarray:
    """A null-free array as a NumPy array of ``arrow_type``; ``fail(row, problem)`` for a value too large."""
    if pa.types.is_uint64(array.type) and arrow_type == pa.int64():
        too_large = np.flatnonzero(array.to_numpy() > np.iinfo(np.int64).max)
        if too_large.size:
            raise fail(int(too_large[0]), "value does not fit in int64")
    return array.cast(arrow_type).to_numpy(zero_copy_only=False)


def _nullable_float(array: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """``(values, given)``: the values as float64 (NaN where null) and the mask of non-null rows."""
    values = array.cast(pa.float64()).to_numpy(zero_copy_only=False)
    given = ~array.is_null().to_numpy(zero_copy_only=False) if array.null_count else np.ones(len(array), bool)
    return values, given


def _valid(array: pa.Array) -> np.ndarray:
    """The non-null values of an int64 array (nulls become 0; :func:`decode_chunk` reports them later)."""
    return array.fill_null(0).to_numpy(zero_copy_only=False)


def _is_integer_or_bool(arrow_type: pa.DataType) -> bool:
    return pa.types.is_integer(arrow_type) or pa.types.is_boolean(arrow_type)


def _is_number(arrow_type: pa.DataType) -> bool:
    return pa.types.is_floating(arrow_type) or pa.types.is_integer(arrow_type)


def _agreed(given, recorded, file: Path, what: str):
    """The caller's value, or the recorded one; McrlInputError if both are given and differ."""
    if given is not None and recorded is not None and given != recorded:
        raise McrlInputError(
            f"{file}: the log's {what} {_describe(recorded)} differs from the expected {_describe(given)}"
        )
    return recorded if given is None else given


def _describe(value) -> str:
    if isinstance(value, StateSpace):
        return f"(sizes {value.sizes}, starts {value.starts}, names {value.names})"
    return repr(value)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _int(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"expected an integer, got {value!r}")
    return value


def _str(value) -> str:
    if not isinstance(value, str):
        raise TypeError(f"expected a string, got {value!r}")
    return value


def _bool(value) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"expected true or false, got {value!r}")
    return value
