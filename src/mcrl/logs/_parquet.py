"""Episode logs on disk: an :class:`~mcrl.EpisodeBatch` as a Parquet table with one row per step.

The format (``mcrl.episodes/1``, described in ``docs/log-format.md``) has the columns::

    episode_id  int64    the episode; an episode's rows are contiguous and ids strictly increase down the file
    t           int64    0, 1, ..., len - 1 within the episode
    <obs ...>   int64    one column per observation component, named by ``StateSpace.names``
    action      int64    A_t in [0, n_actions)
    reward      float64  R_{t+1}, finite, |R| <= REWARD_LIMIT (1e100)
    terminated  bool     set on the last step of an episode that reached a terminal state
    truncated   bool     set on the last step of an episode that was cut off
    behavior_prob  float64  b(A_t | S_t) in (0, 1]; null where unknown
    behavior_logp  float64  log b(A_t | S_t), finite and <= 0; null where unknown

and the Arrow schema metadata key ``mcrl`` holds JSON with the format tag, the state space, ``n_actions`` and
the environment's id and options. :func:`write_episodes` writes both behaviour columns; a reader needs one of
them and prefers ``behavior_logp`` (so logs written by mcrl restore bit-identical log-probabilities).

Reading is built for logs larger than memory and is shared with the off-policy loader (``mcrl.ope._loading``),
which adds CSV, JSON Lines, renamed columns and setting bad episodes aside. It goes in three stages:

1. a :class:`Piece` is one record batch of a file with every column converted to the type of its kind
   (:data:`ARROW_TYPES`), null where the file's value is missing or unreadable;
2. :func:`decode_rows` turns a piece into :class:`StepRows`: NumPy columns plus, for every row, the first
   :class:`Check` it fails (value checks: nulls, ranges, probabilities);
3. :func:`complete_episode_blocks` groups rows into blocks of whole episodes (runs of rows with one
   ``episode_id``), carrying the unfinished last episode into the next block, and :class:`EpisodeBlock` adds the
   episode checks (``t``, end flags, id order). Memory is bounded by the chunk size plus the longest episode.

:func:`read_episodes` raises the first problem of a block and composes the blocks into one batch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from mcrl._core.arrow_columns import check_unique_columns, is_integer_or_bool
from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError, error_first_line
from mcrl._core.files import parsed_json, write_atomically
from mcrl._core.spaces import MAX_STATE_ACTION_PAIRS, StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.logs._checks import (
    LARGEST,
    N_CHECKS,
    N_RUNS,
    REWARD_LIMIT,
    UNENDED,
    last_run_start_kernel,
    new_carry,
    scan_rows,
)
from mcrl.policies._tabular import PROBABILITY_TOLERANCE

FORMAT = "mcrl.episodes/1"
"""The format tag written to, and required in, the ``mcrl`` schema metadata."""

METADATA_KEY = b"mcrl"

DEFAULT_CHUNK_ROWS = 1 << 20
"""Rows per record batch when reading: memory use is proportional to this, not to the size of the log."""


DELTA_COLUMNS = ("episode_id", "t")
"""Columns the writer delta-encodes (docs/ope-scale.md, Measured: the writer's encodings)."""


def parquet_encodings(names: Sequence[str]) -> dict[str, Any]:
    """Writer options: snappy (pyarrow's default codec); ``episode_id`` and ``t`` delta-encoded (ids rise by small
    steps and ``t`` by 1: for ids a third of the decoding time and a tenth of the bytes of the dictionary encoding,
    which overflows into plain values; for ``t`` about 3 ns less per row to decode and 2 % fewer bytes on the
    benchmark log), the rest dictionary-encoded. Measured in docs/ope-scale.md."""
    return {"use_dictionary": [name for name in names if name not in DELTA_COLUMNS],
            "column_encoding": {name: "DELTA_BINARY_PACKED" for name in DELTA_COLUMNS if name in names},
            "compression": "snappy"}

INTEGER_COLUMNS = ("episode_id", "t", "action")
FLAG_COLUMNS = ("terminated", "truncated")
BEHAVIOR_COLUMNS = ("behavior_prob", "behavior_logp")
RESERVED_COLUMNS = (*INTEGER_COLUMNS, "reward", *FLAG_COLUMNS, *BEHAVIOR_COLUMNS)

# ---------------------------------------------------------------------------------------------------- writing


def write_episodes(batch: EpisodeBatch, path: str | Path, *, env_id: str | None = None,
                   env_options: dict[str, Any] | None = None, row_group_size: int = 1_000_000) -> Path:
    """Write ``batch`` to the Parquet file ``path`` in the one-row-per-step format; returns the path.

    ``behavior_logp`` is written as is and ``behavior_prob`` as ``exp(behavior_logp)``; steps whose
    log-probability is unknown (NaN) are null in both. Episode ids must strictly increase (batches from
    :func:`mcrl.simulate` and :func:`~mcrl.episodes._batch.concatenate` number them 0..n-1).

    Args:
        batch: a non-empty :class:`~mcrl.episodes.EpisodeBatch`; McrlInputError for an empty one.
        path: the Parquet file to write; McrlInputError if it cannot be written.
        env_id: the environment id recorded in the ``mcrl`` metadata, or None.
        env_options: the env's options recorded with it, or None.
        row_group_size: rows per Parquet row group, an integer >= 1.
    """
    check_positive_int(row_group_size, "row_group_size")
    table = episode_table(batch, env_id=env_id, env_options=env_options)
    path = Path(path)
    try:  # through a temporary file: a failed or killed write leaves the file that was there, not half a log
        write_atomically(path, lambda f: pq.write_table(table, f, row_group_size=row_group_size,
                                                        **parquet_encodings(table.column_names)))
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{path}: cannot write the episode log ({error_first_line(error)})") from None
    return path


def episode_table(batch: EpisodeBatch, *, env_id: str | None = None,
                  env_options: dict[str, Any] | None = None) -> pa.Table:
    """The Arrow table of ``batch``: one row per step, with the ``mcrl`` schema metadata."""
    if batch.n_episodes == 0:
        raise McrlInputError("the episode batch is empty; there is nothing to write")
    check_column_names(batch.state_space)
    decreasing = np.flatnonzero(batch.episode_id[1:] <= batch.episode_id[:-1])  # np.diff overflows past 2^63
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
    # A column without nulls is written as required: no definition levels to decode, 29-30 % (9-10 ns) less CPU
    # per row for the nine columns of the benchmark log (docs/ope-scale.md, Measured, third session).
    schema = pa.schema([pa.field(name, array.type, nullable=array.null_count > 0) for name, array in columns.items()],
                       metadata={METADATA_KEY: metadata})
    return pa.Table.from_arrays(list(columns.values()), schema=schema)


def log_metadata(state_space: StateSpace | None, n_actions: int, env_id: str | None,
                 env_options: dict[str, Any] | None, observation_dim: int | None = None) -> bytes:
    """The JSON stored under the ``mcrl`` schema metadata key: a table state space, or (``state_space`` None) the
    length ``observation_dim`` of feature-vector observations."""
    if env_id is not None and not isinstance(env_id, str):
        raise McrlInputError(f"env_id must be a string, got {env_id!r}")
    space = None if state_space is None else {
        "sizes": list(state_space.sizes), "starts": list(state_space.starts),
        "names": list(state_space.names), "is_tuple": state_space.is_tuple,
    }
    document = {
        "format": FORMAT,
        "state_space": space,
        "n_actions": int(n_actions),
        "env_id": env_id,
        "env_options": env_options,
    }
    if observation_dim is not None:
        document["observation_dim"] = int(observation_dim)
    try:
        return json.dumps(document, allow_nan=False).encode()
    except (TypeError, ValueError) as error:
        raise McrlInputError(f"env_options must be JSON data (numbers, strings, lists, dicts): {error}") \
            from None


def write_observation_log(path: str | Path, *, episode_id, t, observation, action, reward, terminated, truncated,
                          behavior_prob, n_actions: int | None = None, extra: dict[str, Any] | None = None,
                          env_id: str | None = None, row_group_size: int = 1_000_000) -> Path:
    """Write logged steps whose observations are feature vectors to the Parquet file ``path``; returns the path.

    ``observation`` is float ``[n_steps, d]`` and becomes the column ``observation`` of type
    ``fixed_size_list<double>[d]``; ``episode_id`` may hold integers or strings (session ids); the other arguments
    are ``[n_steps]`` as in :func:`write_episodes`'s format, and ``extra`` adds columns (``target_prob``, ...). The
    ``mcrl`` metadata records ``observation_dim`` (``d``) and ``n_actions`` (default ``max(action) + 1``), so a
    reader knows both before it reads a row. Values are written as given: the reader checks them.

    Args:
        path: the Parquet file to write; McrlInputError if it cannot be written.
        episode_id: ``[n_steps]`` integers or strings, the episode of each step.
        t: integer ``[n_steps]``, the step's time within its episode.
        observation: float ``[n_steps, d]``, ``d >= 1``; McrlInputError otherwise.
        action: integer ``[n_steps]``, the logged actions.
        reward: float ``[n_steps]``.
        terminated: bool ``[n_steps]``.
        truncated: bool ``[n_steps]``.
        behavior_prob: float ``[n_steps]``, the behaviour policy's probability of the logged action.
        n_actions: recorded in the metadata; None for ``max(action) + 1`` (a given value is not checked).
        extra: column name -> ``[n_steps]`` values, or None.
        env_id: the environment id recorded in the metadata, or None.
        row_group_size: rows per Parquet row group, an integer >= 1.

    McrlInputError unless every column has ``n_steps`` values.
    """
    check_positive_int(row_group_size, "row_group_size")
    observation = np.ascontiguousarray(observation, dtype=np.float64)
    if observation.ndim != 2 or observation.shape[1] < 1:
        raise McrlInputError(f"observation must be [n_steps, d] with d >= 1, got shape {observation.shape}")
    n, d = observation.shape
    action = np.asarray(action, dtype=np.int64)
    columns = {
        "episode_id": pa.array(np.asarray(episode_id).tolist() if np.asarray(episode_id).dtype.kind in "OUS"
                               else np.asarray(episode_id, dtype=np.int64)),
        "t": pa.array(np.asarray(t, dtype=np.int64)),
        "observation": pa.FixedSizeListArray.from_arrays(pa.array(observation.reshape(-1)), d),
        "action": pa.array(action),
        "reward": pa.array(np.asarray(reward, dtype=np.float64)),
        "terminated": pa.array(np.asarray(terminated, dtype=bool)),
        "truncated": pa.array(np.asarray(truncated, dtype=bool)),
        "behavior_prob": pa.array(np.asarray(behavior_prob, dtype=np.float64)),
    }
    columns |= {name: pa.array(values) for name, values in (extra or {}).items()}
    lengths = {name: len(array) for name, array in columns.items() if len(array) != n}
    if lengths:
        raise McrlInputError(f"every column needs one value per step ({n}); {lengths}")
    n_actions = int(action.max(initial=0)) + 1 if n_actions is None else n_actions
    metadata = log_metadata(None, n_actions, env_id, None, observation_dim=d)
    schema = pa.schema([pa.field(name, array.type, nullable=array.null_count > 0) for name, array in columns.items()],
                       metadata={METADATA_KEY: metadata})
    encodings = parquet_encodings(schema.names)
    if not pa.types.is_integer(columns["episode_id"].type):  # string ids: dictionary-encoded like the rest
        del encodings["column_encoding"]["episode_id"]
        encodings["use_dictionary"].append("episode_id")
    path = Path(path)
    try:
        pq.write_table(pa.Table.from_arrays(list(columns.values()), schema=schema), path,
                       row_group_size=row_group_size, **encodings)
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{path}: cannot write the log ({error_first_line(error)})") from None
    return path


def check_column_names(state_space: StateSpace) -> None:
    """McrlInputError unless the observation column names are distinct and not names of other log columns."""
    names = state_space.names
    clash = [name for name in names if name in RESERVED_COLUMNS]
    if clash:
        raise McrlInputError(f"observation component {clash[0]!r} has the name of another log column")
    if len(set(names)) != len(names):
        raise McrlInputError(f"observation component names {list(names)} are not distinct")



# ---------------------------------------------------------------------------------------------- column kinds

INTEGER, OBSERVATION, NUMBER, FLAG, PROBABILITY, LABEL, EPISODE, VECTOR = (
    "integer", "observation", "number", "flag", "probability", "label", "episode", "vector"
)
"""What a column holds; the kind fixes which input types are accepted and the type the column is read as.
``EPISODE`` is an episode id of the off-policy loader (an integer, or a string such as a session id: read as
int64 or as string, whichever the file holds); ``VECTOR`` a feature-vector observation (a list of numbers per
row, read as ``list<float64>``)."""

ARROW_TYPES = {
    INTEGER: pa.int64(), OBSERVATION: pa.int64(), NUMBER: pa.float64(), FLAG: pa.bool_(),
    PROBABILITY: pa.float64(), LABEL: pa.string(), EPISODE: pa.int64(), VECTOR: pa.list_(pa.float64()),
}


def _is_number(arrow_type: pa.DataType) -> bool:
    return pa.types.is_floating(arrow_type) or pa.types.is_integer(arrow_type)


def _is_label(arrow_type: pa.DataType) -> bool:
    if pa.types.is_dictionary(arrow_type):
        arrow_type = arrow_type.value_type
    return pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type) or pa.types.is_integer(arrow_type)


def _is_episode_id(arrow_type: pa.DataType) -> bool:
    if pa.types.is_dictionary(arrow_type):
        arrow_type = arrow_type.value_type
    return pa.types.is_integer(arrow_type) or is_text(arrow_type)


def is_text(arrow_type: pa.DataType) -> bool:
    return pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type)


def is_list_of_numbers(arrow_type: pa.DataType) -> bool:
    """A Parquet / Arrow list, large list or fixed-size list of integers or floats: a vector observation."""
    if not (pa.types.is_list(arrow_type) or pa.types.is_large_list(arrow_type)
            or pa.types.is_fixed_size_list(arrow_type)):
        return False
    return _is_number(arrow_type.value_type)


PARQUET_TYPES = {
    INTEGER: ("integer", pa.types.is_integer),
    EPISODE: ("integer or string", _is_episode_id),
    VECTOR: ("list of numbers", is_list_of_numbers),
    OBSERVATION: ("integer or bool", is_integer_or_bool),
    NUMBER: ("floating-point or integer", _is_number),
    FLAG: ("bool", pa.types.is_boolean),
    PROBABILITY: ("floating-point", pa.types.is_floating),
    LABEL: ("string or integer", _is_label),
}
"""The Parquet types accepted for each kind, and how an error describes them."""


@dataclass(frozen=True)
class LogColumns:
    """The columns a reader takes from a log: the kind of each, and its name in the files.

    Columns are known by canonical names (``episode_id``, ``t``, the state space's observation names, ``action``,
    ...). ``names`` maps each to the files' column (the identity unless the caller renames columns). Columns in
    ``optional`` may be absent from a file and are then read as null; the behaviour columns are optional one by
    one, but a file needs at least one of them.
    """

    kinds: dict[str, str]
    names: dict[str, str]
    observations: tuple[str, ...]
    optional: frozenset[str] = frozenset(BEHAVIOR_COLUMNS)
    observation_dim: int = 0
    """The length of a ``VECTOR`` observation (0 for a table state)."""
    components: tuple[str, ...] = ()
    """The files' numbered columns ``observation_0 .. observation_{d-1}`` that a ``VECTOR`` column ``observation``
    is read from (a CSV, a flat warehouse export), or ``()`` when the files hold it as one list column."""

    @classmethod
    def of(cls, observations: Sequence[str], behavior: Sequence[str] = BEHAVIOR_COLUMNS,
           names: dict[str, str] | None = None, extra: dict[str, str] | None = None) -> LogColumns:
        """The standard columns with the given observation and behaviour columns, plus ``extra`` (name -> kind)."""
        kinds = {"episode_id": INTEGER, "t": INTEGER, **{name: OBSERVATION for name in observations},
                 "action": INTEGER, "reward": NUMBER, "terminated": FLAG, "truncated": FLAG}
        kinds |= {name: PROBABILITY for name in BEHAVIOR_COLUMNS if name in behavior}
        kinds |= extra or {}
        names = names or {}
        file_names = {column: names.get(column, column) for column in kinds}
        read_as: dict[str, str] = {}
        for column, name in file_names.items():
            if name in read_as:
                raise McrlInputError(f"the logs' column {name!r} would be read as both {read_as[name]} and {column}; "
                                     "give each its own column (--column CANON=NAME)")
            read_as[name] = column
        return cls(kinds, file_names, tuple(observations))

    def subset(self, columns: Sequence[str]) -> LogColumns:
        """The same names restricted to ``columns`` (for a pass that needs only some of them)."""
        return replace(self, kinds={column: self.kinds[column] for column in columns})

    @property
    def vector(self) -> bool:
        """Whether the observation is a feature vector (the ``VECTOR`` column ``observation``)."""
        return self.kinds.get("observation") == VECTOR

    def file_columns(self) -> list[str]:
        """The files' columns read, each once (the components in place of a numbered vector observation)."""
        names = []
        for column in self.kinds:
            if column == "observation" and self.components:
                names += self.components
            else:
                names.append(self.names[column])
        return list(dict.fromkeys(names))

    @property
    def behavior(self) -> list[str]:
        return [name for name in BEHAVIOR_COLUMNS if name in self.kinds]

    def label(self, *columns: str) -> str:
        """How a message names columns: ``column 'reward'``, ``column 'r' (reward)``, ``columns 'a'/'b'``."""
        shown = [self.names.get(column, column) for column in columns]
        word = "column" if len(columns) == 1 else "columns"
        quoted = "/".join(repr(name) for name in shown)
        if shown == list(columns):
            return f"{word} {quoted}"
        return f"{word} {quoted} ({'/'.join(columns)})"


# ---------------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """An opened episode log (one Parquet file or a folder of them) whose schemas and metadata were checked.

    Attributes:
        files: the Parquet files, in the order they are read (sorted by name for a folder).
        state_space: the observation space (from the metadata, the caller, or inferred).
        n_actions: the number of actions.
        env_id: the environment id recorded in the metadata, or None.
        env_options: the environment options recorded in the metadata, or None.
        columns: the columns read.
    """

    files: tuple[Path, ...]
    state_space: StateSpace
    n_actions: int
    env_id: str | None = None
    env_options: dict[str, Any] | None = None
    columns: LogColumns = field(default=None)  # type: ignore[assignment]

    def blocks(self, chunk_rows: int = DEFAULT_CHUNK_ROWS) -> Iterator[EpisodeBlock | CleanBlock]:
        """Blocks of whole episodes of about ``chunk_rows`` rows (more when an episode is longer), each checked
        completely; raises McrlInputError at the first bad row of the log."""
        largest_id = None
        pieces = parquet_pieces(self.files, self.columns, check_chunk_rows(chunk_rows))
        for piece, next_id in complete_episode_blocks(pieces, self.columns, chunk_rows):
            block = clean_block(piece, self.columns, self.state_space, self.n_actions, largest_id)
            if block is None:
                rows = decode_rows(piece, self.columns, self.state_space, self.n_actions)
                block = EpisodeBlock(rows, self.columns, largest_id, next_id)
                error = block.first_error()
                if error is not None:
                    raise error
                del rows
            largest_id = block.largest_id
            del piece
            yield block
            del block


def read_episodes(path: str | Path, *, state_space: StateSpace | None = None, n_actions: int | None = None,
                  chunk_rows: int = DEFAULT_CHUNK_ROWS) -> EpisodeBatch:
    """Read an episode log (a Parquet file, or a folder of ``.parquet`` files read in sorted name order).

    Without ``mcrl`` metadata the caller's ``state_space`` and ``n_actions`` are used; if they are not given
    either, the observation columns are the columns that are not standard log columns, each with start 0 and
    size ``max + 1``, and ``n_actions`` is ``max(action) + 1``. Every failed check raises one McrlInputError
    naming the file, column, episode and row.

    Args:
        path: a Parquet file, or a folder of ``.parquet`` files.
        state_space: the :class:`~mcrl.StateSpace` for a log without ``mcrl`` metadata, or None.
        n_actions: the number of actions for a log without ``mcrl`` metadata, or None.
        chunk_rows: rows read per block (default 2^20).
    """
    log = open_log(path, state_space=state_space, n_actions=n_actions)
    blocks = list(log.blocks(chunk_rows))

    def column(name: str) -> np.ndarray:
        return _concatenated([block.columns[name] for block in blocks])

    lengths = _concatenated([np.diff(block.run_offsets) for block in blocks])
    return EpisodeBatch(
        np.concatenate([[0], np.cumsum(lengths)]), column("state"), column("action"), column("reward"),
        column("terminated"), column("truncated"), column("behavior_logp"), log.state_space, log.n_actions,
        _concatenated([block.run_ids for block in blocks]),
    )


def open_log(path: str | Path, *, state_space: StateSpace | None = None,
             n_actions: int | None = None) -> EpisodeLog:
    """Check the files' schemas and metadata and settle the state space and number of actions (see
    :func:`read_episodes`); the rows are checked as :meth:`EpisodeLog.blocks` reads them."""
    files = log_files(Path(path))
    schemas = parquet_schemas(files)
    recorded = recorded_layout(files, schemas)
    state_space = _agreed(state_space, recorded.get("state_space"), files[0], "state space")
    n_actions = _agreed(n_actions, recorded.get("n_actions"), files[0], "number of actions")
    check_n_actions(n_actions)
    names = observation_names(schemas[0], files[0]) if state_space is None else state_space.names
    columns = LogColumns.of(names, behavior_columns_present(files, schemas))
    for file, schema in zip(files, schemas, strict=True):
        check_schema(schema, columns, file)
    if state_space is None or n_actions is None:
        needed = ["episode_id", *names, "action"]
        largest = observed_maxima(parquet_pieces(files, columns.subset(needed), DEFAULT_CHUNK_ROWS), columns,
                                  [*names, "action"])
        state_space = state_space or inferred_state_space(names, [largest[name] for name in names])
        n_actions = n_actions or largest["action"] + 1
    check_column_names(state_space)
    return EpisodeLog(tuple(files), state_space, n_actions, recorded.get("env_id"), recorded.get("env_options"),
                      columns)


LOG_FILE_SUFFIX = ".parquet"

OTHER_LOG_SUFFIXES = (".csv", ".jsonl", ".ndjson", ".json", ".gz", ".bz2", ".zst")
"""Suffixes of the other log formats (and of compressed files): in a log folder such a file is an error, not
data silently left unread."""

PARQUET_MAGIC = b"PAR1"


def log_files(path: Path) -> list[Path]:
    """``[path]`` for a file, or the log files of a folder sorted by name: its files whose name ends in
    ``.parquet`` (any case). Entries whose name starts with ``.`` or ``_`` are ignored (as Arrow datasets do:
    ``_SUCCESS``, ``_metadata``, ``.crc`` files); any other subfolder, file of another log format or Parquet file
    under another name is an error naming it, so that no data in the folder is silently left unread."""
    if path.is_dir():
        files = []
        for entry in sorted(path.iterdir()):
            if entry.name.startswith((".", "_")):
                continue
            if entry.is_dir():
                raise McrlInputError(f"{entry}: a subfolder of the log folder {path}; a log folder holds only "
                                     f"{LOG_FILE_SUFFIX} files (subfolders are not read): move it out, or name it "
                                     "with a leading '_' to have it ignored")
            if entry.name.lower().endswith(LOG_FILE_SUFFIX):
                files.append(entry)
            elif entry.name.lower().endswith(OTHER_LOG_SUFFIXES) or _starts_with_parquet_magic(entry):
                raise McrlInputError(f"{entry}: not a {LOG_FILE_SUFFIX} file, in the log folder {path} whose "
                                     f"{LOG_FILE_SUFFIX} files are the log; move it out (or, if it is part of "
                                     f"the log, convert it to Parquet named *{LOG_FILE_SUFFIX})")
        if not files:
            raise McrlInputError(f"{path}: the folder holds no .parquet files")
        return files
    if not path.exists():
        raise McrlInputError(f"{path}: no such file or folder")
    return [path]


def _starts_with_parquet_magic(file: Path) -> bool:
    try:
        with open(file, "rb") as stream:
            return stream.read(len(PARQUET_MAGIC)) == PARQUET_MAGIC
    except OSError:
        return False


def parquet_schemas(files: Sequence[Path]) -> list[pa.Schema]:
    """The Arrow schema of each file; McrlInputError for an unreadable or empty file."""
    return [schema for schema, _ in parquet_footers(files)]


def parquet_footers(files: Sequence[Path]) -> list[tuple[pa.Schema, int]]:
    """The Arrow schema and the number of rows of each file; McrlInputError for an unreadable or empty file."""
    footers = []
    for file in files:
        parquet = _parquet_file(file)
        try:
            n_rows, schema = parquet.metadata.num_rows, parquet.schema_arrow
            schema.names  # noqa: B018 (decodes the names: a damaged footer fails here)
        except (OSError, pa.ArrowException, UnicodeDecodeError) as error:
            raise McrlInputError(f"{file}: not a readable Parquet file ({error_first_line(error)})") from None
        check_unique_columns(schema.names, file)
        if n_rows == 0:
            raise McrlInputError(f"{file}: the episode log is empty (no rows)")
        footers.append((schema, n_rows))
    return footers


def log_columns(observation_names: Sequence[str]) -> list[str]:
    """The columns every log must have, in the order mcrl writes them."""
    return ["episode_id", "t", *observation_names, "action", "reward", *FLAG_COLUMNS]


def behavior_columns_present(files: Sequence[Path], schemas: Sequence[pa.Schema],
                             names: dict[str, str] | None = None) -> list[str]:
    """The behaviour columns found in any file (:func:`check_schema` requires one in each)."""
    names = names or {}
    return [column for column in BEHAVIOR_COLUMNS
            if any(names.get(column, column) in schema.names for schema in schemas)]


def missing_behavior_error(file: Path, names: dict[str, str]) -> McrlInputError:
    logp, prob = (names.get(column, column) for column in ("behavior_logp", "behavior_prob"))
    return McrlInputError(
        f"{file}: missing column {logp!r} (or {prob!r}), the behaviour policy's probability of each action "
        f"(null where unknown)"
    )


def check_n_actions(n_actions) -> None:
    if n_actions is not None:
        check_positive_int(n_actions, "n_actions")


def check_chunk_rows(chunk_rows) -> int:
    return check_positive_int(chunk_rows, "chunk_rows")


# --------------------------------------------------------------------------------- metadata and schema checks


def recorded_layout(files: Sequence[Path], schemas: Sequence[pa.Schema]) -> dict[str, Any]:
    """What the files' ``mcrl`` metadata records (``{}`` if none has any); McrlInputError if two disagree."""
    layouts = [(file, parsed_metadata(schema, file)) for file, schema in zip(files, schemas, strict=True)]
    with_metadata = [(file, layout) for file, layout in layouts if layout is not None]
    if not with_metadata:
        return {}
    first_file, first = with_metadata[0]
    without = next((file for file, layout in layouts if layout is None), None)
    if without is not None:
        raise McrlInputError(f"{without}: has no 'mcrl' schema metadata, but {first_file} has; all files of a log "
                             "must have the same metadata (write them with the same tool)")
    layouts = with_metadata
    for file, layout in layouts[1:]:
        for key in ("state_space", "n_actions", "env_id", "env_options", "observation_dim"):
            if layout[key] != first[key]:
                raise McrlInputError(
                    f"{file}: metadata {key} {describe_value(layout[key])} differs from {first_file}'s "
                    f"{describe_value(first[key])}"
                )
    return first


def parsed_metadata(schema: pa.Schema, file: Path) -> dict[str, Any] | None:
    """The ``mcrl`` metadata of one file with its state space as a StateSpace, or None if it has none."""
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        return None
    try:
        document = parsed_json(raw)
    except (ValueError, UnicodeDecodeError) as error:
        raise McrlInputError(f"{file}: the 'mcrl' schema metadata is not valid JSON ({error})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        found = document.get("format") if isinstance(document, dict) else document
        raise McrlInputError(f"{file}: unsupported episode log format {found!r}; this mcrl reads {FORMAT!r}")
    try:
        space = document["state_space"]
        state_space = None if space is None else StateSpace(
            tuple(_int(v) for v in space["sizes"]), tuple(_int(v) for v in space["starts"]),
            tuple(_str(v) for v in space["names"]), _bool(space["is_tuple"]),
        )
        n_actions = _int(document["n_actions"])
        env_id = document.get("env_id")
        env_options = document.get("env_options")
        observation_dim = document.get("observation_dim")
        if (state_space is None) == (observation_dim is None):
            raise ValueError("it needs a state_space or an observation_dim, not both")
        if (state_space is not None and min(state_space.sizes) < 1) or n_actions < 1 \
                or not isinstance(env_id, str | None) or not isinstance(env_options, dict | None) \
                or (observation_dim is not None and _int(observation_dim) < 1):
            raise ValueError("a size, n_actions, observation_dim, env_id or env_options has an impossible value")
        n_states = 1 if state_space is None else state_space.n
        if n_states * n_actions > MAX_STATE_ACTION_PAIRS:
            raise ValueError(f"its {n_states:.3g} states x {n_actions:.3g} actions are more than "
                             f"{MAX_STATE_ACTION_PAIRS:.3g} state-action pairs, more than tables can hold")
    except (KeyError, TypeError, ValueError) as error:
        raise McrlInputError(f"{file}: malformed 'mcrl' schema metadata ({error_first_line(error)})") from None
    return {"state_space": state_space, "n_actions": n_actions, "env_id": env_id, "env_options": env_options,
            "observation_dim": observation_dim}


def check_schema(schema: pa.Schema, columns: LogColumns, file: Path) -> None:
    """McrlInputError naming the first missing column or column of a type its kind does not accept."""
    for column in columns.kinds:
        if column == "observation" and columns.components:
            for name in columns.components:
                if name not in schema.names:
                    raise missing_column_error(file, f"column {name!r}", schema.names)
                if not _is_number(schema.field(name).type):
                    raise McrlInputError(f"{file}: column {name!r} has type {schema.field(name).type}, expected "
                                         "floating-point or integer")
        elif column not in columns.optional and columns.names[column] not in schema.names:
            raise missing_column_error(file, columns.label(column), schema.names)
    if not any(columns.names.get(column, column) in schema.names for column in BEHAVIOR_COLUMNS):
        raise missing_behavior_error(file, columns.names)
    for column, kind in columns.kinds.items():
        name = columns.names[column]
        expected, accepts = PARQUET_TYPES[kind]
        if column == "observation" and columns.components:
            continue
        if name in schema.names and not accepts(schema.field(name).type):
            found = schema.field(name).type
            raise McrlInputError(f"{file}: {columns.label(column)} has type {found}, expected {expected}")


def missing_column_error(file: Path, label: str, present: Sequence[str]) -> McrlInputError:
    return McrlInputError(f"{file}: missing {label} (the file has {', '.join(present) or 'no columns'})")


def observation_names(schema: pa.Schema, file: Path) -> list[str]:
    """The columns of a metadata-less file that are not standard log columns: its observation components."""
    names = [name for name in schema.names if name not in RESERVED_COLUMNS]
    if not names:
        raise McrlInputError(f"{file}: missing observation columns (the file has {', '.join(schema.names)})")
    return names


def inferred_state_space(names: Sequence[str], largest: Sequence[int]) -> StateSpace:
    """Components with start 0 and size ``largest + 1`` (a Discrete space if there is one component)."""
    sizes = [value + 1 for value in largest]
    if len(names) == 1:
        return StateSpace.discrete(sizes[0], name=names[0])
    return StateSpace.tuple_of(sizes, names)


def observed_maxima(pieces: Iterable[Piece], columns: LogColumns, names: Sequence[str]) -> dict[str, int]:
    """The largest value of each integer column ``names`` (0 if it has none); McrlInputError at a negative value.

    Missing and unreadable values are left out: the row checks report them.
    """
    largest = dict.fromkeys(names, 0)
    for piece in pieces:
        for name in names:
            column = piece.table.column(name)
            values = column.fill_null(0).to_numpy()
            negative = np.flatnonzero(values < 0)
            if negative.size:
                row = int(negative[0])
                episode = piece.table.column("episode_id")[row].as_py()
                raise _row_error(
                    piece.file, columns.label(name), episode, piece.first_row + row,
                    f"value {values[row]} is negative; pass the state space and n_actions to read this log",
                )
            largest[name] = max(largest[name], int(values.max(initial=0)))
    return largest


# --------------------------------------------------------------------------------------- pieces and row checks


@dataclass(frozen=True, eq=False)
class Check:
    """One rule over the rows of a piece or block: which rows break it and how to describe a broken row.

    Attributes:
        columns: how the message names the columns at fault (``column 'reward'``).
        failed: bool ``[n]``, the rows that break the rule.
        problem: ``problem(i)`` describes row ``i`` (``"reward nan is not finite"``).
    """

    columns: str
    failed: np.ndarray
    problem: Callable[[int], str]

    def slice(self, lo: int, hi: int) -> Check:
        return Check(self.columns, self.failed[lo:hi], lambda i: self.problem(i + lo))


def first_failed(checks: Sequence[Check], n: int) -> np.ndarray:
    """int16 ``[n]``: the index of the first check each row fails, -1 where it passes them all."""
    code = np.full(n, -1, np.int16)
    for k in range(len(checks) - 1, -1, -1):
        code[checks[k].failed] = k
    return code


@dataclass(frozen=True)
class Origin:
    """Rows of a piece from one file: from piece row ``start`` on, they are the file's rows ``first_row``, ..."""

    start: int
    file: Path
    first_row: int


@dataclass(frozen=True, eq=False)
class Piece:
    """Rows of a log as read, before the row checks.

    A reader yields one piece per record batch of a file; :func:`complete_episode_blocks` slices and joins them
    into pieces of whole episodes, which may span files.

    Attributes:
        origins: where the rows come from (one entry per file, by increasing ``start``).
        table: one column per canonical name of the :class:`LogColumns`, in the type of its kind; null where the
            file's value is missing or unreadable, or the (optional) column is absent from the file.
        unreadable: canonical name -> the check that reports the values that could not be read as the kind.
        ids: int64 ``[n]`` episode ids, once :func:`episode_ids` has checked them; else None.
    """

    origins: tuple[Origin, ...]
    table: pa.Table
    unreadable: dict[str, Check]
    ids: np.ndarray | None = None

    @classmethod
    def of(cls, file: Path, first_row: int, table: pa.Table, unreadable: dict[str, Check] | None = None) -> Piece:
        return cls((Origin(0, file, first_row),), table, unreadable or {})

    def __len__(self) -> int:
        return self.table.num_rows

    def where(self, i: int) -> tuple[Path, int]:
        """The file and the row in it of piece row ``i``."""
        return _where(self.origins, i)

    def slice(self, lo: int, hi: int, copy: bool = False) -> Piece:
        """Rows ``lo:hi``; with ``copy``, in buffers of their own (a slice keeps the whole piece's buffers alive)."""
        origins = tuple(
            Origin(max(o.start - lo, 0), o.file, o.first_row + max(lo - o.start, 0))
            for o, end in zip(self.origins, [*(o.start for o in self.origins[1:]), len(self)], strict=True)
            if o.start < hi and end > lo
        )
        unreadable = {column: check.slice(lo, hi) for column, check in self.unreadable.items()}
        ids = None if self.ids is None else self.ids[lo:hi]
        table = self.table.slice(lo, hi - lo)
        if copy:
            table = table.take(pa.array(np.arange(hi - lo)))
            ids = None if ids is None else ids.copy()
            unreadable = {column: replace(check, failed=check.failed.copy()) for column, check in unreadable.items()}
        return Piece(origins, table, unreadable, ids)

    @staticmethod
    def joined(pieces: Sequence[Piece]) -> Piece:
        """One piece holding ``pieces`` in order (the Arrow columns are not copied)."""
        if len(pieces) == 1:
            return pieces[0]
        starts = np.cumsum([0, *(len(piece) for piece in pieces)])
        origins = []
        for piece, start in zip(pieces, starts[:-1], strict=True):
            for o in piece.origins:
                if origins and origins[-1].file == o.file and \
                        origins[-1].first_row + (start + o.start - origins[-1].start) == o.first_row:
                    continue  # the same file goes on
                origins.append(Origin(int(start + o.start), o.file, o.first_row))
        unreadable = {}
        for column in dict.fromkeys(column for piece in pieces for column in piece.unreadable):
            unreadable[column] = _joined_check(pieces, starts, column)
        ids = None if any(piece.ids is None for piece in pieces) else np.concatenate([p.ids for p in pieces])
        return Piece(tuple(origins), concatenated_tables(pieces), unreadable, ids)


def concatenated_tables(pieces: Sequence[Piece]) -> pa.Table:
    """The pieces' tables one after the other, their files' column types unified: numbers promoted (int32 and
    int64, integers and floats), and a column of integers in one file and strings in another read as strings (the
    episode ids' rule, :mod:`mcrl.logs._ids`; a reward of strings is then a bad value of its rows). McrlInputError
    naming the column and two files for types nothing unifies."""
    tables = [piece.table for piece in pieces]
    try:
        return pa.concat_tables(tables, promote_options="permissive")
    except (pa.ArrowTypeError, pa.ArrowInvalid):
        pass
    for name in dict.fromkeys(name for table in tables for name in table.column_names):
        types = [table.schema.field(name).type for table in tables if name in table.column_names]
        if any(pa.types.is_string(t) or pa.types.is_large_string(t) for t in types) and \
                all(pa.types.is_string(t) or pa.types.is_large_string(t) or is_integer_or_bool(t) for t in types):
            tables = [table.set_column(table.column_names.index(name), name, table.column(name).cast(pa.string()))
                      if name in table.column_names else table for table in tables]
    try:
        return pa.concat_tables(tables, promote_options="permissive")
    except (pa.ArrowTypeError, pa.ArrowInvalid):
        for name in tables[0].column_names:
            kinds = {str(table.schema.field(name).type): piece.origins[0].file
                     for table, piece in zip(tables, pieces, strict=True) if name in table.column_names}
            if len(kinds) > 1:
                (first, file_a), (second, file_b) = list(kinds.items())[:2]
                raise McrlInputError(f"{file_b}: column {name!r} is {second}, but in {file_a} it is {first}; "
                                     "the files of a log must agree on their columns' types") from None
        raise


def _joined_check(pieces: Sequence[Piece], starts: np.ndarray, column: str) -> Check:
    """The unreadable-value check of ``column`` over joined pieces (some pieces may have none)."""
    parts = [piece.unreadable.get(column) for piece in pieces]
    failed = np.concatenate([np.zeros(len(piece), bool) if part is None else part.failed
                             for piece, part in zip(pieces, parts, strict=True)])

    def problem(i: int) -> str:
        k = int(np.searchsorted(starts, i, side="right")) - 1
        return parts[k].problem(i - int(starts[k]))

    return Check(next(part for part in parts if part is not None).columns, failed, problem)


def _where(origins: Sequence[Origin], i: int) -> tuple[Path, int]:
    k = int(np.searchsorted([o.start for o in origins], i, side="right")) - 1
    return origins[k].file, origins[k].first_row + i - origins[k].start


def parquet_pieces(files: Sequence[Path], columns: LogColumns, chunk_rows: int,
                   parallel_decode: bool = True) -> Iterator[Piece]:
    """The pieces of Parquet files, one record batch of at most ``chunk_rows`` rows at a time (``parallel_decode``:
    see :func:`_record_batches`)."""
    for file in files:
        parquet = _parquet_file(file)
        available = set(parquet.schema_arrow.names)
        wanted = [name for name in columns.file_columns() if name in available]
        first_row = 0
        for record_batch in _record_batches(parquet, file, wanted, chunk_rows, parallel_decode):
            if record_batch.num_rows:
                yield parquet_piece(record_batch, columns, file, first_row)
            first_row += record_batch.num_rows


def parquet_piece(record_batch: pa.RecordBatch, columns: LogColumns, file: Path, first_row: int) -> Piece:
    """A Parquet record batch (types already accepted by :func:`check_schema`) as a :class:`Piece`."""
    return converted_piece(record_batch, columns, file, first_row, converted)


def converted_piece(record_batch, columns: LogColumns, file: Path, first_row: int, convert) -> Piece:
    """A piece from a batch of the files' columns, each converted by ``convert(array, kind, label)`` (a vector
    observation of numbered columns from its components); absent optional columns are null."""
    arrays, unreadable = {}, {}
    n = record_batch.num_rows
    for column, kind in columns.kinds.items():
        if column == "observation" and columns.components:
            arrays[column], check = vector_of_components(record_batch, columns, convert)
        elif columns.names[column] not in record_batch.schema.names:
            arrays[column], check = pa.nulls(n, ARROW_TYPES[kind]), None
        else:
            array = record_batch.column(columns.names[column])
            if isinstance(array, pa.ChunkedArray):
                array = array.combine_chunks()
            arrays[column], check = convert(array, kind, columns.label(column))
        if check is not None:
            unreadable[column] = check
    return Piece.of(file, first_row, pa.table(arrays), unreadable)


def vector_of_components(record_batch, columns: LogColumns, convert) -> tuple[pa.Array, Check | None]:
    """The ``list<float64>`` observation of the numbered columns ``columns.components`` (a null component is a
    null value of the list), and the check reporting components that could not be read as numbers."""
    parts, checks = [], []
    for name in columns.components:
        array = record_batch.column(name)
        if isinstance(array, pa.ChunkedArray):
            array = array.combine_chunks()
        values, check = convert(array, NUMBER, columns.label("observation"))
        parts.append(values)
        if check is not None:
            checks.append((name, check))
    n, d = record_batch.num_rows, len(parts)
    flat = np.stack([part.to_numpy(zero_copy_only=False) for part in parts], axis=1).reshape(-1)
    missing = np.stack([_nulls(part) for part in parts], axis=1).reshape(-1)
    offsets = pa.array(np.arange(0, n * d + 1, d, dtype=np.int32))
    vector = pa.ListArray.from_arrays(offsets, pa.array(flat, pa.float64(), mask=missing if missing.any() else None))
    if not checks:
        return vector, None
    failed = np.logical_or.reduce([check.failed for _, check in checks])

    def problem(i: int) -> str:
        name, check = next((name, check) for name, check in checks if check.failed[i])
        return f"{check.problem(i)} (column {name!r})"

    return vector, Check(columns.label("observation"), failed, problem)


def converted(array: pa.Array, kind: str, label: str) -> tuple[pa.Array, Check | None]:
    """An array of a type its kind accepts, as the kind's type; uint64 values beyond int64 become null, with the
    check that reports them (None if there are none)."""
    check = None
    if kind == VECTOR:
        return array.cast(ARROW_TYPES[VECTOR]), None
    if kind == EPISODE:
        if pa.types.is_dictionary(array.type):
            array = array.cast(array.type.value_type)
        if is_text(array.type):
            return array.cast(pa.string()), None
    if pa.types.is_uint64(array.type) and kind in (INTEGER, OBSERVATION, EPISODE):
        too_large = pc.fill_null(pc.greater(array, pa.scalar(np.iinfo(np.int64).max, pa.uint64())), False)
        mask = too_large.to_numpy(zero_copy_only=False)
        if mask.any():
            values = array.to_numpy(zero_copy_only=False)
            check = Check(label, mask, lambda i: f"value {values[i]} does not fit in int64")
            array = pc.if_else(too_large, pa.scalar(None, array.type), array)
    # Large integers become the nearest float64 (a safe cast would refuse them).
    return array.cast(ARROW_TYPES[kind], safe=kind not in (NUMBER, PROBABILITY)), check


def episode_ids(piece: Piece, columns: LogColumns, ids=None, first_global_row: int = 0) -> np.ndarray:
    """int64 ``[n]``; McrlInputError at a missing or unreadable id (such a row belongs to no episode). With ``ids``
    (an :class:`~mcrl.logs._ids.EpisodeIds`; the piece's first row is global row ``first_global_row``), the codes
    of integer or string ids."""
    if piece.ids is not None:
        return piece.ids
    column = piece.table.column("episode_id")
    missing = _nulls(column)
    if missing.any():
        row = int(np.argmax(missing))
        unreadable = piece.unreadable.get("episode_id")
        problem = unreadable.problem(row) if unreadable is not None and unreadable.failed[row] else \
            "value is missing (null)"
        file, file_row = piece.where(row)
        raise _row_error(file, columns.label("episode_id"), None, file_row,
                         f"{problem}; every row needs the id of its episode")
    if ids is not None:
        return ids.codes(column, first_global_row, piece.where)
    return column.to_numpy()


@dataclass(frozen=True, eq=False)
class StepRows:
    """Decoded rows, each with the first check it fails.

    Attributes:
        origins: where the rows come from (see :class:`Piece`).
        columns: canonical name -> NumPy ``[n]``: ``episode_id``, ``t``, ``state`` (flat index, 0 where an
            observation is bad), ``action`` (0 where bad), ``reward``, ``terminated``, ``truncated``,
            ``behavior_logp`` (NaN where unknown); callers may add their own.
        table: the rows as read (the piece's Arrow table, canonical columns and types).
        checks: the row checks.
        failed: int16 ``[n]``: the index in ``checks`` of the row's first failed check, -1 if it passes them all.
    """

    origins: tuple[Origin, ...]
    columns: dict[str, np.ndarray]
    table: pa.Table
    checks: tuple[Check, ...]
    failed: np.ndarray

    def __len__(self) -> int:
        return len(self.failed)

    def where(self, i: int) -> tuple[Path, int]:
        return _where(self.origins, i)

    def message(self, i: int) -> str:
        """The one-line message for row ``i``'s first failed check."""
        check = self.checks[self.failed[i]]
        file, row = self.where(i)
        return _row_error(file, check.columns, self.episode_label(i), row, check.problem(i)).args[0]

    def episode_label(self, i: int):
        """Row ``i``'s episode id as the log wrote it (an int, or a string)."""
        return self.table.column("episode_id")[i].as_py()

    def with_checks(self, checks: Sequence[Check], **columns: np.ndarray) -> StepRows:
        """These rows with more checks (a row that fails an earlier check keeps it as its first) and columns."""
        added = first_failed(checks, len(self))
        base = len(self.checks)
        failed = np.where(self.failed >= 0, self.failed, np.where(added >= 0, added + base, -1)).astype(np.int16)
        return replace(self, columns=self.columns | columns, checks=(*self.checks, *checks), failed=failed)


def decode_rows(piece: Piece, columns: LogColumns, state_space: StateSpace, n_actions: int) -> StepRows:
    """The rows of a piece with their value checks.

    Every row needs a readable ``episode_id`` (else McrlInputError: a row that belongs to no episode cannot be
    checked as part of one). Checks, in the order a row reports them: unreadable values, missing (null) values,
    observations inside the state space, actions in ``[0, n_actions)``, finite rewards, ``behavior_prob`` in
    ``(0, 1]``, ``behavior_logp`` finite and ``<= 0``, and, where both are given,
    ``|exp(behavior_logp) - behavior_prob| <= 1e-6``.
    """
    table, n = piece.table, len(piece)
    episode_id = episode_ids(piece, columns)
    checks = [check for column, check in piece.unreadable.items() if column != "episode_id"]
    required = [column for column in columns.kinds if column in log_columns(columns.observations)]
    for column in required[1:]:
        checks.append(Check(columns.label(column), _nulls(table.column(column)), lambda i: "value is missing (null)"))

    t = _ints(table.column("t"))
    state, state_ok = np.zeros(n, np.int64), np.ones(n, bool)
    components = zip(state_space.names, state_space.sizes, state_space.starts, strict=True) \
        if columns.observations else ()  # none: feature vectors, or no observation (one state)
    for name, size, start in components:
        component = _ints(table.column(name))
        outside = ~_nulls(table.column(name)) & ((component < start) | (component >= start + size))
        checks.append(Check(columns.label(name), outside, lambda i, v=component, lo=start, hi=start + size - 1:
                            f"value {v[i]} is outside [{lo}, {hi}]"))
        state_ok &= ~outside
        state = state * size + (component - start)
    observation = None
    if columns.vector:
        observation, vector_checks = vector_observations(table.column("observation"), columns.observation_dim,
                                                         columns.label("observation"))
        checks += vector_checks
    action = _ints(table.column("action"))
    outside = (action < 0) | (action >= n_actions)
    checks.append(Check(columns.label("action"), outside & ~_nulls(table.column("action")),
                        lambda i: f"action {action[i]} is outside [0, {n_actions - 1}]"))
    reward = table.column("reward").to_numpy()
    checks.append(Check(columns.label("reward"), ~(np.abs(reward) <= REWARD_LIMIT) & ~_nulls(table.column("reward")),
                        lambda i: reward_problem(reward[i])))
    behavior_logp, behavior_checks = behavior_log_probabilities(table, columns)
    checks += behavior_checks
    decoded = {
        "episode_id": episode_id, "t": t, "state": np.where(state_ok, state, 0),
        "action": np.where(outside, 0, action), "reward": reward, "terminated": _flags(table.column("terminated")),
        "truncated": _flags(table.column("truncated")), "behavior_logp": behavior_logp,
    }
    if observation is not None:
        decoded["observation"] = observation
    return StepRows(piece.origins, decoded, table, tuple(checks), first_failed(checks, n))


def reward_problem(reward: float) -> str:
    if not math.isfinite(reward):
        return f"reward {reward} is not finite"
    return (f"reward {reward:g} is beyond +-{REWARD_LIMIT:g}, where the estimators' sums of squares overflow "
            "float64: rescale the rewards")


def vector_observations(column, d: int, label: str) -> tuple[np.ndarray, list[Check]]:
    """float64 ``[n, d]`` feature vectors of a ``list<float64>`` column, 0 in the rows that fail a check, and the
    checks: the value is given, has ``d`` numbers, and each is given and finite."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(array)
    missing = _nulls(array)
    lengths = pc.list_value_length(array).fill_null(d).to_numpy(zero_copy_only=False)
    flat_array = array.values.slice(array.offsets[0].as_py(), array.offsets[-1].as_py() - array.offsets[0].as_py()) \
        if n else array.values
    flat = flat_array.to_numpy(zero_copy_only=False)
    flat_missing = _nulls(flat_array)
    ragged = lengths != d
    if not ragged.any() and not missing.any():
        observation = flat.reshape(n, d)
        if np.isfinite(observation).all():  # the common case: one pass, no check can fail
            return observation, []
        observation = observation.copy()
        component_missing = flat_missing.reshape(n, d)
    else:
        observation = np.zeros((n, d))
        sized = ~ragged & ~missing
        starts = array.offsets.to_numpy()[:-1] - array.offsets[0].as_py()
        index = starts[sized, None] + np.arange(d)
        observation[sized] = flat[index]
        component_missing = np.zeros((n, d), bool)
        component_missing[sized] = flat_missing[index]
    bad_values = component_missing | ~np.isfinite(observation)
    not_finite = bad_values.any(axis=1)
    observation[ragged | missing | not_finite] = 0.0

    def bad_value(i: int) -> str:
        j = int(np.argmax(bad_values[i]))
        if component_missing[i, j]:
            return f"component {j} of the observation (from 0) is missing (null)"
        return f"component {j} of the observation (from 0) is {flat[starts_of(i) + j]}, not finite"

    def starts_of(i: int) -> int:
        return int(array.offsets[i].as_py() - array.offsets[0].as_py())

    return observation, [
        Check(label, missing, lambda i: "value is missing (null)"),
        Check(label, ragged & ~missing, lambda i: f"the observation has {lengths[i]} values, expected {d}"),
        Check(label, not_finite & ~ragged & ~missing, bad_value),
    ]


def behavior_log_probabilities(table: pa.Table, columns: LogColumns) -> tuple[np.ndarray, list[Check]]:
    """float64 ``[n]``: ``behavior_logp`` where given, else ``log(behavior_prob)``, else NaN (unknown); and the
    checks on the behaviour columns."""
    n = table.num_rows
    logp, logp_given = np.full(n, np.nan), np.zeros(n, bool)
    prob, prob_given = np.full(n, np.nan), np.zeros(n, bool)
    checks = []
    if "behavior_prob" in columns.kinds:
        prob, prob_given = table.column("behavior_prob").to_numpy(), ~_nulls(table.column("behavior_prob"))
        checks.append(Check(columns.label("behavior_prob"), prob_given & ~((prob > 0) & (prob <= 1)),
                            lambda i: f"probability {prob[i]} is not in (0, 1]"))
    if "behavior_logp" in columns.kinds:
        logp, logp_given = table.column("behavior_logp").to_numpy(), ~_nulls(table.column("behavior_logp"))
        checks.append(Check(columns.label("behavior_logp"), logp_given & ~(np.isfinite(logp) & (logp <= 0)),
                            lambda i: f"log-probability {logp[i]} is not finite and <= 0"))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        if "behavior_prob" in columns.kinds and "behavior_logp" in columns.kinds:
            disagree = logp_given & prob_given & (np.abs(np.exp(logp) - prob) > PROBABILITY_TOLERANCE)
            checks.append(Check(columns.label("behavior_prob"), disagree, lambda i: (
                f"probability {prob[i]} disagrees with behavior_logp {logp[i]} (exp = {math.exp(logp[i])})")))
        if "behavior_prob" not in columns.kinds or logp_given.all():
            return logp, checks
        return np.where(logp_given, logp, np.log(prob)), checks


# ---------------------------------------------------------------------------------------------- episode blocks


def complete_episode_blocks(pieces: Iterable[Piece], columns: LogColumns, chunk_rows: int, ids=None
                            ) -> Iterator[tuple[Piece, int | None]]:
    """Group pieces into pieces of whole episodes: ``(block, next_id)`` pairs.

    A block is cut once at least ``chunk_rows`` rows are waiting, just before the start of the last run of rows
    with one ``episode_id``; that run (which may go on in the next piece or file) waits for the next block. So a
    block holds fewer than ``chunk_rows`` rows plus one piece plus the longest episode. ``next_id`` is the
    episode id of the row after the block, None after the last block. Raises McrlInputError at a row without a
    readable episode id. ``ids``: see :func:`episode_ids`.
    """
    pending: list[Piece] = []
    waiting = read = 0
    for piece in pieces:
        if not len(piece):
            continue
        pending.append(replace(piece, ids=episode_ids(piece, columns, ids, read)))
        waiting += len(piece)
        read += len(piece)
        if waiting < chunk_rows:
            continue
        cut = last_run_start([waiting_piece.ids for waiting_piece in pending])
        if cut is None:
            continue  # one episode so far: wait for its end
        p, i = cut
        block = pending[:p] + ([pending[p].slice(0, i)] if i else [])
        pending = [pending[p].slice(i, len(pending[p]), copy=p == len(pending) - 1), *pending[p + 1:]]
        waiting = sum(len(waiting_piece) for waiting_piece in pending)
        block = Piece.joined(block)
        del piece  # hold no reference to the block while the next piece is read
        yield block, int(pending[0].ids[0])
        del block
    if pending:
        yield Piece.joined(pending), None


def last_run_start(ids: Sequence[np.ndarray]) -> tuple[int, int] | None:
    """``(piece, row)`` where the last run of one episode id starts, None if the pieces' ``ids`` are one run."""
    for p in range(len(ids) - 1, -1, -1):
        start = last_run_start_kernel(ids[p])
        if start > 0:
            return p, start
        if p > 0 and ids[p][0] != ids[p - 1][-1]:
            return p, 0
    return None


class EpisodeBlock:
    """Whole episodes, as runs of consecutive rows with one ``episode_id``, with every row's first problem.

    On top of the rows' value checks it checks the episodes: ids strictly increase from one run to the next
    (over the whole log: ``largest_before`` is the largest id of all earlier blocks), so the rows of an episode
    are contiguous; ``t`` runs 0, 1, ...; ``terminated`` or ``truncated`` is set on a run's last row and on no
    other. ``extra_checks(block)`` may add the caller's own episode checks.

    Attributes:
        rows: the decoded rows.
        columns: ``rows.columns``.
        run_start: bool ``[n]``: rows that start a run.
        run_offsets: int64 ``[n_runs + 1]``: run ``r`` is rows ``run_offsets[r]:run_offsets[r + 1]``.
        run_ids: int64 ``[n_runs]``: the episode id of each run.
        failed: bool ``[n]``: rows that fail any check.
        largest_id: the largest episode id up to the end of this block.
    """

    def __init__(self, rows: StepRows, columns: LogColumns, largest_before: int | None, next_id: int | None,
                 extra_checks: Callable[[EpisodeBlock], list[Check]] | None = None, ids=None,
                 first_global_row: int = 0):
        self.rows = rows
        self.columns = rows.columns
        episode = self.columns["episode_id"]
        self.run_start = np.concatenate([[True], episode[1:] != episode[:-1]])
        self.run_offsets = np.append(np.flatnonzero(self.run_start), len(episode)).astype(np.int64)
        self.run_ids = episode[self.run_offsets[:-1]]
        self.largest_id = int(self.run_ids.max()) if largest_before is None else \
            max(largest_before, int(self.run_ids.max()))
        self.checks = episode_checks(self, columns, largest_before, next_id, ids, first_global_row)
        self.checks += extra_checks(self) if extra_checks is not None else []
        self._episode_failed = first_failed(self.checks, len(episode))
        self.failed = (rows.failed >= 0) | (self._episode_failed >= 0) if self.checks else rows.failed >= 0

    def __len__(self) -> int:
        return len(self.failed)

    @property
    def n_runs(self) -> int:
        return len(self.run_ids)

    def message(self, row: int) -> str:
        """The one-line message for the first problem of block row ``row`` (which must have one)."""
        if self.rows.failed[row] >= 0:
            return self.rows.message(row)
        check = self.checks[self._episode_failed[row]]
        file, file_row = self.rows.where(row)
        return _row_error(file, check.columns, self.rows.episode_label(row), file_row, check.problem(row)).args[0]

    def first_error(self) -> McrlInputError | None:
        """The error for the block's first bad row, or None if every row passes."""
        if not self.failed.any():
            return None
        return McrlInputError(self.message(int(np.argmax(self.failed))))

    def first_failed_rows(self) -> np.ndarray:
        """int64 ``[n_runs]``: the first bad row of each run, -1 for a run whose rows all pass."""
        if not self.failed.any():
            return np.full(self.n_runs, -1, np.int64)
        rows = np.where(self.failed, np.arange(len(self)), len(self))
        first = np.minimum.reduceat(rows, self.run_offsets[:-1])
        return np.where(first < self.run_offsets[1:], first, -1)


class CleanBlock:
    """Whole episodes whose rows pass every check, decoded in one pass by :func:`mcrl.logs._checks.scan_rows`;
    the same attributes as an :class:`EpisodeBlock` that found no problem.

    Attributes:
        columns: canonical name -> NumPy ``[n]``: ``episode_id``, ``state``, ``action``, ``reward``, ``terminated``,
            ``truncated``, ``behavior_logp`` and, with a target policy, ``target_logp`` (``log pi(A_t | S_t)``).
        run_offsets: int64 ``[n_runs + 1]``; run_ids: int64 ``[n_runs]``; largest_id: as in EpisodeBlock.
    """

    def __init__(self, columns: dict[str, np.ndarray], run_offsets: np.ndarray, largest_id: int):
        self.columns = columns
        self.run_offsets = run_offsets
        self.run_ids = columns["episode_id"][run_offsets[:-1]]
        self.largest_id = largest_id

    def __len__(self) -> int:
        return len(self.columns["episode_id"])

    @property
    def n_runs(self) -> int:
        return len(self.run_ids)

    @property
    def failed(self) -> np.ndarray:
        return np.zeros(len(self), bool)

    def first_error(self) -> None:
        return None

    def first_failed_rows(self) -> np.ndarray:
        return np.full(self.n_runs, -1, np.int64)


STANDARD_KINDS = {"episode_id": INTEGER, "t": INTEGER, "action": INTEGER, "reward": NUMBER, "terminated": FLAG,
                  "truncated": FLAG, "behavior_prob": PROBABILITY, "behavior_logp": PROBABILITY}


def clean_block(piece: Piece, columns: LogColumns, state_space: StateSpace, n_actions: int,
                largest_before: int | None, policy_tables: tuple[np.ndarray, np.ndarray] | None = None
                ) -> CleanBlock | None:
    """The block of a piece of whole episodes if every row passes every check, else None (then the NumPy checks
    of :func:`decode_rows` and :class:`EpisodeBlock` find and describe the problem).

    Only blocks of the standard columns without a null or unreadable value take this path. ``policy_tables`` is
    ``(defined, log_probs)`` of a target policy (bool ``[n_states]``, float64 ``[n_states, n_actions]``): its
    states must be defined, and the block gets ``target_logp``.
    """
    scanned = scanned_block(piece, columns, state_space, n_actions, largest_before, policy_tables)
    if scanned is None:
        return None
    first, decoded, run_offsets, largest_id = scanned
    if (first >= 0).any():
        return None
    if "behavior_logp" not in columns.behavior:
        with np.errstate(divide="ignore", invalid="ignore"):
            np.log(decoded["behavior_logp"], out=decoded["behavior_logp"])
    return CleanBlock(decoded, run_offsets, largest_id)


def scanned_block(piece: Piece, columns: LogColumns, state_space: StateSpace, n_actions: int,
                  largest_before: int | None, policy_tables: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, int] | None:
    """One :func:`~mcrl.logs._checks.scan_rows` pass over a piece of whole episodes, record batch by record batch:
    ``(first, columns, run_offsets, largest_id)``, where ``first`` (int64 ``[m + N_CHECKS]``) holds each check's
    first failing row (-1 if none; slots as in ``mcrl.logs._checks``) and ``columns`` the decoded rows (with
    ``behavior_prob``, not its log, where ``behavior_logp`` is absent). None if the piece has columns besides the
    standard ones or a null or unreadable value."""
    segments = scan_segments(piece, columns, state_space)
    if segments is None:
        return None
    n, m = len(piece), len(state_space.names)
    sizes, starts = np.array(state_space.sizes, np.int64), np.array(state_space.starts, np.int64)
    defined, log_probs = policy_tables if policy_tables is not None else (np.zeros(0, bool), np.zeros((0, 1)))
    out = {"state": np.empty(n, np.int64), "action": np.empty(n, np.int64), "reward": np.empty(n),
           "terminated": np.empty(n, bool), "truncated": np.empty(n, bool), "behavior_logp": np.empty(n),
           "target_logp": np.empty(n if policy_tables is not None else 0)}
    run_first = np.empty(n + 1, np.int64)
    carry, first = new_carry(largest_before), np.full(m + N_CHECKS, -1, np.int64)
    offset = 0
    for segment in segments:
        scan_rows(*segment[:3], sizes, starts, segment[3], n_actions, *segment[4:], defined, log_probs, offset,
                  out["state"], out["action"], out["reward"], out["terminated"], out["truncated"],
                  out["behavior_logp"], out["target_logp"], run_first, carry, first)
        offset += len(segment[0])
    if not (out["terminated"][-1] or out["truncated"][-1]) and first[m + UNENDED] < 0:
        first[m + UNENDED] = n - 1
    if policy_tables is None:
        del out["target_logp"]
    out["episode_id"] = piece.ids
    n_runs = int(carry[N_RUNS])
    run_first[n_runs] = n
    return first, out, run_first[:n_runs + 1].copy(), int(carry[LARGEST])


def scan_segments(piece: Piece, columns: LogColumns, state_space: StateSpace) -> list[tuple] | None:
    """The arguments of :func:`~mcrl.logs._checks.scan_rows` that come from the rows, one tuple per record batch
    of the piece: ``(episode_id, t, components, action, reward, terminated, truncated, prob, logp)`` as NumPy
    arrays in the file's types (``prob`` / ``logp`` of length 0 when absent). None if the piece has columns besides
    the standard ones, or a null or unreadable value (those take the NumPy checks)."""
    table = piece.table
    kinds = STANDARD_KINDS | dict.fromkeys(state_space.names, OBSERVATION)
    standard = all(kinds.get(column) == kind or (column == "episode_id" and kind == EPISODE)
                   for column, kind in columns.kinds.items())
    if piece.unreadable or piece.ids is None or not standard \
            or any(table.column(column).null_count for column in columns.kinds):
        return None
    behavior, absent = columns.behavior, np.zeros(0)
    absent.flags.writeable = False  # as the columns read without a copy: one compiled signature fewer
    segments, start = [], 0
    for segment in table.to_batches():
        def array(name: str, segment=segment) -> np.ndarray:
            return segment.column(name).to_numpy(zero_copy_only=False)

        codes = piece.ids[start:start + segment.num_rows].view()  # the ids' codes (the ids for integers)
        codes.flags.writeable = False  # as the other columns: one compiled signature
        start += segment.num_rows
        segments.append((codes, array("t"), tuple(array(name) for name in state_space.names),
                         array("action"), array("reward"), array("terminated"), array("truncated"),
                         array("behavior_prob") if "behavior_prob" in behavior else absent,
                         array("behavior_logp") if "behavior_logp" in behavior else absent))
    return segments


def episode_checks(block: EpisodeBlock, columns: LogColumns, largest_before: int | None,
                   next_id: int | None, ids=None, first_global_row: int = 0) -> list[Check]:
    """The episode rules over a block of whole runs (see :class:`EpisodeBlock`); ``[]`` if every row keeps them.

    A block keeps them exactly when run ids increase, ``t`` equals each row's position in its run, and the rows
    with a flag set are the runs' last rows; only otherwise are the six checks built one by one. With ``ids`` (an
    :class:`~mcrl.logs._ids.EpisodeIds` of the off-policy loader, the block's first row being global row
    ``first_global_row``) ids need not increase: only an id that appears again after another episode fails.
    """
    episode, t = block.columns["episode_id"], block.columns["t"]
    ended = block.columns["terminated"] | block.columns["truncated"]
    n = len(t)
    start, run_first = block.run_start, block.run_offsets[:-1]
    last = np.append(start[1:], True)
    earlier = np.concatenate([[np.iinfo(np.int64).min if largest_before is None else largest_before],
                              np.maximum.accumulate(block.run_ids)[:-1]])
    has_earlier = np.ones(block.n_runs, bool)
    has_earlier[0] = largest_before is not None
    run_out_of_order = has_earlier & (block.run_ids <= earlier)
    within_block = np.full(block.n_runs, -1, np.int64)
    if ids is not None and ids.kind == "integer" and run_out_of_order.any():
        run_out_of_order, within_block = reappearing_integer_ids(block.run_ids, ids)
    position = np.arange(n, dtype=np.int64) - np.repeat(run_first, np.diff(block.run_offsets))
    if not run_out_of_order.any() and np.array_equal(t, position) and np.array_equal(ended, last):
        return []
    out_of_order = np.zeros(n, bool)
    out_of_order[run_first] = run_out_of_order
    describe = repr if ids is None else ids.describe
    previous_t = np.concatenate([[-1], t[:-1]])
    previous_ended = np.concatenate([[True], ended[:-1]])
    within = ~start
    flags = columns.label(*FLAG_COLUMNS)

    def largest_earlier(i: int) -> int:
        return int(earlier[np.searchsorted(run_first, i, side="right") - 1])

    def unended(i: int) -> str:
        if i == n - 1 and next_id is None:
            return f"the log ends, but the episode's last step (t={t[i]}) has neither flag set"
        following = episode[i + 1] if i + 1 < n else next_id
        return f"the episode's last step (t={t[i]}) has neither flag set, and episode {describe(int(following))} " \
               f"starts at the next row"

    def appears_again(i: int) -> str:
        if ids is None:
            return (f"episode {episode[i]} comes after episode {largest_earlier(i)}; the rows of each episode must "
                    f"be contiguous and episode ids must increase down the log")
        code = int(episode[i])
        if ids.kind == "integer" and within_block[np.searchsorted(run_first, i)] >= 0:
            where = ids.place(first_global_row + int(run_first[within_block[np.searchsorted(run_first, i)]]))
            earlier_rows = f"its first rows start at {where}"
        else:
            earlier_rows = ids.earlier_rows(code)
        return (f"episode {describe(code)} appears again after other episodes ({earlier_rows}); the rows of each "
                "episode must be contiguous")

    return [
        Check(columns.label("episode_id"), out_of_order, appears_again),
        Check(columns.label("t"), start & (t != 0), lambda i: f"the episode starts at t={t[i]}, expected t=0"),
        Check(flags, within & previous_ended, lambda i: (
            f"the episode goes on at t={t[i]} after a step with a flag set; only an episode's last step may set "
            f"one")),
        Check(columns.label("t"), within & (t == previous_t), lambda i: f"duplicate t={t[i]}"),
        Check(columns.label("t"), within & (t != previous_t + 1), lambda i: (
            f"t={t[i]} follows t={previous_t[i]}, expected t={previous_t[i] + 1}")),
        Check(flags, last & ~ended, unended),
    ]


def reappearing_integer_ids(run_ids: np.ndarray, ids) -> tuple[np.ndarray, np.ndarray]:
    """bool ``[n_runs]``: the runs whose integer id was seen before (in an earlier block, or an earlier run of this
    one), and int64 ``[n_runs]``: the earlier run of this block with the id, -1 if none."""
    _, first, inverse = np.unique(run_ids, return_index=True, return_inverse=True)
    earlier_run = first[inverse]
    within = np.where(earlier_run < np.arange(len(run_ids)), earlier_run, -1)
    return (within >= 0) | (ids.earlier(run_ids) >= 0), within


# ---------------------------------------------------------------------------------------------------- helpers


def _row_error(file: Path, columns: str, episode_id, row: int, problem: str) -> McrlInputError:
    if episode_id is not None and not isinstance(episode_id, str):
        episode_id = int(episode_id)
    episode = "" if episode_id is None else f", episode {episode_id!r}"
    return McrlInputError(f"{file}: {columns}{episode}, row {row}: {problem}")


READ_BUFFER_BYTES = 1 << 20
"""Parquet column chunks are read through buffered streams of this size, not whole: pre-buffering holds every row
group (memory grows with the file), and reading a row group's column chunks whole held 260 MB more and cost
0.8 s more system time on a 10M-step log of 8-float observations (docs/benchmarks.md, production logs)."""


def _parquet_file(file: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(file, pre_buffer=False, buffer_size=READ_BUFFER_BYTES)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as error:  # a damaged footer's names may not decode
        raise McrlInputError(f"{file}: not a readable Parquet file ({error_first_line(error)})") from None


def _record_batches(parquet: pq.ParquetFile, file: Path, columns: list[str], chunk_rows: int,
                    parallel_decode: bool = True) -> Iterator[pa.RecordBatch]:
    """The file's record batches of at most ``chunk_rows`` rows, each row group read in batches
    (``iter_batches``), pyarrow's errors on a damaged file as one McrlInputError.

    With ``parallel_decode`` (the readers whose checks run in NumPy), the next batch is decoded, its columns on
    pyarrow's threads, by a worker of ``mcrl._core.threads.thread_pool(1)`` while the caller checks this one (and
    calls a target function on it): as fast as reading whole row groups ahead with ``read_row_group``, which
    decodes faster but kept two decoded row groups alive (on a 10M-step log of 8-float observations, 855-924
    against 567-578 MiB peak for ``--stream``, 1.2-1.3 GB against 0.92-0.95 GB in memory; docs/ope-scale.md).
    A future, not a thread feeding a queue, which deadlocked when a caller abandoned the generator mid-file.

    Without (the fused first pass of ``mcrl.ope._streaming``, whose compiled kernel keeps the other core busy and
    which reads in a thread of its own), the batches are decoded in the calling thread, one column after the
    other.
    """
    from mcrl._core.threads import read_ahead, thread_pool

    try:
        n_groups = parquet.metadata.num_row_groups
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{file}: not a readable Parquet file ({error_first_line(error)})") from None
    for k in range(n_groups):
        try:
            batches = parquet.iter_batches(batch_size=chunk_rows, row_groups=[k], columns=columns,
                                           use_threads=parallel_decode)
            if parallel_decode:
                batches = read_ahead(batches, thread_pool(1))
            while True:
                record_batch = next(batches, None)
                if record_batch is None:
                    break
                yield record_batch
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{file}: not a readable Parquet file ({error_first_line(error)})") from None


def _concatenated(arrays: Sequence[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _nulls(column) -> np.ndarray:
    """bool ``[n]``: the null rows of an Arrow array."""
    if not column.null_count:
        return np.zeros(len(column), bool)
    return column.is_null().to_numpy(zero_copy_only=False)


def _ints(column) -> np.ndarray:
    """An int64 Arrow array as NumPy, 0 where null (the null check reports those rows)."""
    return (column.fill_null(0) if column.null_count else column).to_numpy()


def _flags(column) -> np.ndarray:
    return (column.fill_null(False) if column.null_count else column).to_numpy(zero_copy_only=False)


def _agreed(given, recorded, file: Path, what: str):
    """The caller's value, or the recorded one; McrlInputError if both are given and differ."""
    if given is not None and recorded is not None and given != recorded:
        raise McrlInputError(
            f"{file}: the log's {what} {describe_value(recorded)} differs from the expected {describe_value(given)}"
        )
    return recorded if given is None else given


def describe_value(value) -> str:
    """A value for an error message (a StateSpace by its sizes, starts and names)."""
    if isinstance(value, StateSpace):
        return f"(sizes {value.sizes}, starts {value.starts}, names {value.names})"
    return repr(value)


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
