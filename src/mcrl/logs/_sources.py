"""Where logged steps come from: a Parquet file or folder, a CSV file, or a JSON Lines file (optionally compressed).

Every source yields the same :class:`~mcrl.logs._parquet.Piece` objects (Arrow columns under the caller's names,
with where each row came from), so the checks and the readers above them do not depend on the format.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json

from mcrl._core.errors import McrlInputError, error_first_line
from mcrl._core.files import object_without_repeated_keys
from mcrl.logs._parquet import (
    ARROW_TYPES,
    BEHAVIOR_COLUMNS,
    EPISODE,
    FLAG,
    INTEGER,
    LABEL,
    NUMBER,
    OBSERVATION,
    PROBABILITY,
    VECTOR,
    Check,
    LogColumns,
    Piece,
    behavior_columns_present,
    check_schema,
    converted,
    converted_piece,
    is_list_of_numbers,
    log_files,
    missing_behavior_error,
    missing_column_error,
    parquet_footers,
    parquet_pieces,
    recorded_layout,
)

COMPRESSION_SUFFIXES = (".gz", ".bz2", ".zst")


FORMAT_SUFFIXES = {".parquet": "parquet", ".csv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl"}


JSON_BLOCK_BYTES = 1 << 22

MAX_JSON_DEPTH = 1000
"""Blocks of JSON Lines nested deeper than this (a log's rows are 2 or 3 deep; pyarrow reads 10,000 deep) are parsed
by Python, whose errors name the row: pyarrow's reader ends the process with a segmentation fault on a row 100,000
deep."""

NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def nested_deeper_than(chunk: bytes, depth: int) -> bool:
    """Whether the brackets of ``chunk`` (``[``, ``{`` against ``]``, ``}``, strings not told apart: an over-count
    only sends the block to Python's parser) open more than ``depth`` deep. A row that deep is longer than
    ``2 depth`` bytes, so a block of shorter lines is let through after finding its newlines (about 4 ms for 5.6
    MiB, against 90 for pyarrow's parse)."""
    data = np.frombuffer(chunk, dtype=np.uint8)
    newlines = np.flatnonzero(data == ord("\n"))
    if np.diff(newlines, prepend=-1, append=len(data)).max() <= 2 * depth:
        return False
    brackets = np.frombuffer(chunk.translate(None, NOT_BRACKETS), dtype=np.uint8)
    steps = np.where((brackets == ord("[")) | (brackets == ord("{")), 1, -1)
    return len(steps) > depth and int(np.cumsum(steps).max()) > depth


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
    """A Parquet file or folder, read by ``mcrl.logs._parquet``."""

    format = "parquet"

    def __init__(self, path: Path):
        self.files = tuple(log_files(path))
        footers = parquet_footers(self.files)
        self.schemas = [schema for schema, _ in footers]
        self.n_rows: int | None = sum(n for _, n in footers)
        """The rows of every file, from their metadata."""

    def recorded(self) -> dict[str, Any]:
        return recorded_layout(self.files, self.schemas)

    def column_names(self) -> list[str]:
        return list(self.schemas[0].names)

    def behavior_columns(self, names: Mapping[str, str]) -> list[str]:
        return behavior_columns_present(self.files, self.schemas, dict(names))

    def list_columns(self) -> list[str]:
        """The columns holding lists of numbers (vector observations)."""
        return [field.name for field in self.schemas[0] if is_list_of_numbers(field.type)]

    def check_columns(self, columns: LogColumns) -> None:
        for file, schema in zip(self.files, self.schemas, strict=True):
            check_schema(schema, columns, file)

    def pieces(self, columns: LogColumns, chunk_rows: int, parallel_decode: bool = True) -> Iterator[Piece]:
        return parquet_pieces(self.files, columns, chunk_rows, parallel_decode)


class TextSource:
    """What CSV and JSON Lines files share: one file, no metadata, column names from the first rows."""

    format = ""
    n_rows: int | None = None
    """Unknown before the file is read."""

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

    def list_columns(self) -> list[str]:
        return []

    def behavior_columns(self, names: Mapping[str, str]) -> list[str]:
        return [column for column in BEHAVIOR_COLUMNS if names.get(column, column) in self.names]

    def check_columns(self, columns: LogColumns) -> None:
        for column in columns.kinds:
            if column == "observation" and columns.components:
                continue  # found by their names
            if column not in columns.optional and columns.names[column] not in self.names:
                raise missing_column_error(self.file, columns.label(column), self.names)
        if not columns.behavior:
            raise missing_behavior_error(self.file, columns.names)
        for name in columns.file_columns():
            if self.names.count(name) > 1:
                raise McrlInputError(f"{self.file}: the header names column {name!r} more than once")

    def input_stream(self) -> pa.NativeFile:
        try:
            return pa.input_stream(self.file, compression="detect")
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{self.file}: cannot read the file ({error_first_line(error)})") from None


INTEGER_PATTERN = r"^-?[0-9]{1,18}$"


ID_INTEGER_PATTERN = r"^(?:0|-?[1-9][0-9]{0,17})$"
"""An episode id read as an integer: written as Python writes one (no leading zero, no ``-0``), so that ``000005``
stays the string it is, as written, and cannot meet the ``5`` of another session."""


FLOAT_PATTERN = r"^[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|(?i:nan|inf|infinity))$"


TRUE_WORDS = ["true", "True", "TRUE", "1"]


FALSE_WORDS = ["false", "False", "FALSE", "0"]


KIND_WORDS = {INTEGER: "an integer", OBSERVATION: "an integer", NUMBER: "a number", PROBABILITY: "a number",
              FLAG: "true or false", LABEL: "a string or an integer", EPISODE: "an integer or a string",
              VECTOR: "a list of numbers"}


class CsvSource(TextSource):
    """A CSV file with a header row; every value is read as text and converted by the grammar of its kind:
    integers ``-?[0-9]{1,18}`` (episode ids only as Python writes integers, :data:`ID_INTEGER_PATTERN`, else
    they are strings: ``000005`` stays ``'000005'``); numbers as in C (``1``, ``-0.5``, ``1e-3``, ``nan``,
    ``inf``); flags ``true``, ``false`` (any case as written: ``True``, ``FALSE``) or ``1``, ``0``; observations
    also take ``true``/``false``. An empty cell is null."""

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

    def _named(self, message: str) -> str:
        """Arrow's message with its ``CSV column #k`` (the file's k-th column, from 0) named by the header."""
        names = getattr(self, "names", [])  # unknown while the header itself is read

        def name(match: re.Match) -> str:
            k = int(match.group(1))
            return f"column {names[k]!r}" if k < len(names) else match.group(0)

        return re.sub(r"CSV column #(\d+)", name, message)

    def _reader(self, include: list[str] | None) -> pa_csv.CSVStreamingReader:
        convert = pa_csv.ConvertOptions(
            column_types=dict.fromkeys(include or [], pa.string()), include_columns=include or [],
            strings_can_be_null=True, null_values=[""],
        )
        try:
            return pa_csv.open_csv(self.input_stream(), convert_options=convert)
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(self._unreadable(error, "in its first block of rows")) from None

    def _unreadable(self, error: Exception, otherwise: str) -> str:
        """The message of a file Arrow cannot parse: naming the first row whose fields do not fit the header
        (:meth:`_first_unreadable_row`), else saying where it failed (``otherwise``)."""
        reason = self._named(error_first_line(error))
        row = self._first_unreadable_row()
        if row is None:
            return f"{self.file}: not a readable CSV file ({reason}, {otherwise})"
        return f"{self.file}: row {row}: not a readable CSV row ({reason})"

    def _first_unreadable_row(self) -> int | None:
        """The first row (from 0, after the header) whose fields do not fit the header, found by reading the file
        again on one thread (Arrow numbers rows only then; a log that reads is read on all of them)."""
        rows: list[int] = []

        def note(row) -> str:
            if row.number is not None:
                rows.append(row.number)
            return "error"

        try:
            reader = pa_csv.open_csv(self.input_stream(), read_options=pa_csv.ReadOptions(use_threads=False),
                                     parse_options=pa_csv.ParseOptions(invalid_row_handler=note))
            for _ in reader:
                pass
        except (OSError, pa.ArrowException, UnicodeDecodeError):
            pass
        return rows[0] - 2 if rows else None  # Arrow counts from 1, the header first

    def pieces(self, columns: LogColumns, chunk_rows: int) -> Iterator[Piece]:
        wanted = [name for name in columns.file_columns() if name in self.names]
        reader = self._reader(wanted)
        first_row = 0
        while True:
            try:
                record_batch = reader.read_next_batch()
            except StopIteration:
                return
            except (OSError, pa.ArrowException) as error:
                raise McrlInputError(self._unreadable(error, f"at or after row {first_row}")) from None
            for lo in range(0, record_batch.num_rows, chunk_rows):
                part = record_batch.slice(lo, chunk_rows)
                yield converted_piece(part, columns, self.file, first_row + lo, csv_column)
            first_row += record_batch.num_rows


def csv_column(text: pa.Array, kind: str, label: str) -> tuple[pa.Array, Check | None]:
    """A column of CSV text as its kind's type, and the check reporting values its grammar does not accept."""
    if kind == LABEL:
        return text, None
    if kind == EPISODE:  # integers if every id of the piece is one as written, else strings (session ids, UUIDs)
        integers = pc.all(pc.match_substring_regex(text, ID_INTEGER_PATTERN)).as_py() is not False
        return (text.cast(pa.int64()) if integers else text), None
    if kind == FLAG:
        true, false = pc.is_in(text, pa.array(TRUE_WORDS)), pc.is_in(text, pa.array(FALSE_WORDS))
        values = pc.if_else(true, True, pc.if_else(false, False, pa.scalar(None, pa.bool_())))
        readable = pc.if_else(pc.is_null(text), pa.scalar(None, pa.bool_()), pc.or_(true, false))  # empty: null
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
                self._lists = [name for name in records.column_names if is_list_of_numbers(records.column(name).type)]
                return list(records.column_names)
            self._lists = list(dict.fromkeys(key for record in records for key, value in record.items()
                                             if isinstance(value, list)))
            return list(dict.fromkeys(key for record in records for key in record))
        raise McrlInputError(f"{self.file}: the episode log is empty (no rows)")

    def list_columns(self) -> list[str]:
        """The columns whose first block holds JSON arrays (vector observations)."""
        return self._lists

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
        if nested_deeper_than(chunk, MAX_JSON_DEPTH):  # pyarrow's reader crashes the process past about 10^5
            return json_records(chunk, first_row, first_line, self.file)
        try:
            table = pa_json.read_json(pa.py_buffer(chunk), read_options=pa_json.ReadOptions(block_size=len(chunk) + 1))
            table.validate(full=True)  # pyarrow does not check that keys and strings are UTF-8
            table.column_names  # noqa: B018
        except (pa.ArrowInvalid, UnicodeDecodeError):
            return json_records(chunk, first_row, first_line, self.file)
        return table

    def pieces(self, columns: LogColumns, chunk_rows: int) -> Iterator[Piece]:
        exact = [columns.names[column] for column, kind in columns.kinds.items()
                 if kind in (INTEGER, OBSERVATION, LABEL, EPISODE)]
        for first_row, first_line, chunk, rows in self.blocks():
            if isinstance(rows, pa.Table) and needs_python_path(rows, exact):
                rows = json_records(chunk, first_row, first_line, self.file)
            n = rows.num_rows if isinstance(rows, pa.Table) else len(rows)
            for lo in range(0, n, chunk_rows):
                if isinstance(rows, pa.Table):
                    yield converted_piece(rows.slice(lo, chunk_rows), columns, self.file, first_row + lo, json_column)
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
    decoder = json.JSONDecoder(object_pairs_hook=object_without_repeated_keys)
    records, i = [], WHITESPACE.match(text, 0).end()
    while i < len(text):
        row = first_row + len(records)
        line = first_line + text.count("\n", 0, i)
        try:
            value, i = decoder.raw_decode(text, i)
        except json.JSONDecodeError as error:
            raise McrlInputError(f"{file}: row {row} (line {line}): not valid JSON ({error.msg})") from None
        except RecursionError:
            raise McrlInputError(f"{file}: row {row} (line {line}): not valid JSON Lines (nested too deeply)") from None
        except ValueError as error:
            raise McrlInputError(f"{file}: row {row} (line {line}): {error}") from None
        if not isinstance(value, dict):
            raise McrlInputError(f"{file}: row {row} (line {line}): expected a JSON object, found "
                                 f"{json.dumps(value)[:40]}")
        records.append(value)
        i = WHITESPACE.match(text, i).end()
    return records


INT64_RANGE = (-(2**63), 2**63)


def json_column(array: pa.Array, kind: str, label: str) -> tuple[pa.Array, Check | None]:
    """A column pyarrow parsed from JSON (its type inferred per block) as its kind's type, and the check that
    reports values of a JSON type the kind does not take (the rules of :func:`json_value`)."""
    arrow_type, n = array.type, len(array)
    if pa.types.is_null(arrow_type):
        return pa.nulls(n, ARROW_TYPES[kind]), None
    integers = pa.types.is_integer(arrow_type)
    if kind == VECTOR:
        if is_list_of_numbers(arrow_type):
            return converted(array, kind, label)
        bad = ~_nulls(array)
        return pa.nulls(n, ARROW_TYPES[kind]), Check(label, bad, lambda i: (
            f"value {json.dumps(array[i].as_py())[:60]} is not {KIND_WORDS[kind]}"))
    if (kind in (INTEGER, OBSERVATION, NUMBER, PROBABILITY, LABEL, EPISODE) and integers) \
            or (kind in (NUMBER, PROBABILITY) and pa.types.is_floating(arrow_type)) \
            or (kind in (OBSERVATION, FLAG) and pa.types.is_boolean(arrow_type)) \
            or (kind in (LABEL, EPISODE) and pa.types.is_string(arrow_type)):
        return converted(array, kind, label)
    if kind in (INTEGER, OBSERVATION, LABEL, EPISODE) and pa.types.is_floating(arrow_type):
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
    if kind == VECTOR:
        numbers = isinstance(value, list) and all(
            item is None or (isinstance(item, int | float) and not isinstance(item, bool)) for item in value)
        return ([None if item is None else float(item) for item in value], True) if numbers else (None, False)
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
    if kind == EPISODE:
        return json_value(value, INTEGER)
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
        if column == "observation" and columns.components:
            raw = [[record.get(part) for part in columns.components] for record in records]
        converted, arrow_type = [json_value(value, kind) for value in raw], ARROW_TYPES[kind]
        if kind == EPISODE and any(isinstance(value, str) for value, _ in converted):  # then all are strings
            converted = [(None if value is None else str(value), readable) for value, readable in converted]
            arrow_type = pa.string()
        arrays[column] = pa.array([value for value, _ in converted], arrow_type)
        bad = np.array([not readable for _, readable in converted], bool)
        if bad.any():
            unreadable[column] = Check(columns.label(column), bad, lambda i, raw=raw, kind=kind: (
                f"value {json.dumps(raw[i])} is not {KIND_WORDS[kind]}"))
    return Piece.of(file, first_row, pa.table(arrays), unreadable)


def _nulls(column) -> np.ndarray:
    if not column.null_count:
        return np.zeros(len(column), bool)
    return column.is_null().to_numpy(zero_copy_only=False)
