"""The quarantine file: the episodes a reader set aside (``on_bad_episode="skip"``), kept with their reasons."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mcrl._core.errors import McrlInputError
from mcrl.logs._parquet import ARROW_TYPES, EpisodeBlock, LogColumns

QUARANTINE_REASON = "quarantine_reason"


def checked_quarantine_path(quarantine_path, on_bad_episode: str, path: Path, files: Sequence[Path]) -> Path | None:
    if on_bad_episode != "skip":
        return None
    if quarantine_path is None:
        raise McrlInputError("on_bad_episode='skip' needs quarantine_path, the Parquet file for the episodes set "
                             "aside")
    quarantine = Path(quarantine_path)
    if any(quarantine.resolve() == file.resolve() for file in files):
        raise McrlInputError(f"quarantine file {quarantine} is one of the log's files")
    if path.is_dir() and quarantine.resolve().parent == path.resolve() \
            and quarantine.name.lower().endswith(".parquet") and not quarantine.name.startswith((".", "_")):
        raise McrlInputError(f"quarantine file {quarantine} is inside the log folder {path}, where it would be read "
                             f"as part of the log next time")
    if not quarantine.parent.is_dir():
        raise McrlInputError(f"quarantine file {quarantine}: the folder {quarantine.parent} does not exist")
    if quarantine.is_dir():
        raise McrlInputError(f"quarantine file {quarantine} is a folder; give a file path such as "
                             f"{quarantine / 'quarantine.parquet'}")
    if not quarantine.name.lower().endswith(".parquet"):
        raise McrlInputError(f"quarantine file {quarantine}: it is written as Parquet; name it FILE.parquet")
    if quarantine.exists() and not is_quarantine_file(quarantine):
        raise McrlInputError(f"quarantine file {quarantine} exists and is not a quarantine file (it has no "
                             f"{QUARANTINE_REASON!r} column), so it would be lost; give another path or remove it")
    return quarantine


def is_quarantine_file(path: Path) -> bool:
    """Whether ``path`` is a Parquet file with a ``quarantine_reason`` column (one an earlier read wrote, which a
    new read may replace)."""
    try:
        return QUARANTINE_REASON in pq.read_schema(path).names
    except (OSError, pa.ArrowException):
        return False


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
        self.types = [ARROW_TYPES[columns.kinds[column]] for column in self.canonical]
        self.writer, self.written = None, False
        self._open()  # at once: a folder that cannot be written fails before the log is read

    def _open(self) -> None:
        self.schema = pa.schema([*zip(self.names, self.types, strict=True), (QUARANTINE_REASON, pa.string())])
        try:
            self.writer = pq.ParquetWriter(self.partial, self.schema)
        except (OSError, pa.ArrowException) as error:
            raise McrlInputError(f"{self.path}: cannot write the quarantine file ({error})") from None

    def write(self, block: EpisodeBlock, bad: np.ndarray, reasons: list[str]) -> None:
        lengths = np.diff(block.run_offsets)
        rows = block.rows.table.filter(pa.array(np.repeat(bad, lengths)))
        arrays = [rows.column(column) for column in self.canonical]
        types = [array.type for array in arrays]
        if types != self.types:  # episode ids read as strings: the file takes the log's types
            if self.written:
                arrays = [array.cast(kind) for array, kind in zip(arrays, self.types, strict=True)]
            else:
                self.writer.close()
                self.types = types
                self._open()
        arrays.append(pa.array(np.repeat(np.array(reasons, dtype=object), lengths[bad]), pa.string()))
        self.writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.written = True

    def commit(self) -> None:
        self.writer.close()
        os.replace(self.partial, self.path)

    def abort(self) -> None:
        self.writer.close()
        self.partial.unlink(missing_ok=True)


SKIPPED_LISTED = 10_000
"""At most this many (episode_id, reason) pairs are kept in memory; the quarantine file has every episode."""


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
