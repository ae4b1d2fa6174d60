"""Episode ids of any type: integers, or strings such as session ids and UUIDs.

The off-policy loader reads an episode as its contiguous run of rows with one id, in file order. The checks and
kernels work on int64 *codes*: an integer id is its own code, and a string id gets the next code the first time
it appears (so codes of string ids increase down the log, and a string id that appears again has an old code).
An id that appears again after another episode started is an error naming the id and both rows.

Memory: string ids keep each id and the row of its first appearance (about 100 bytes per episode); integer ids
keep ranges of consecutive ids (one range for ids 0, 1, 2, ..., so constant memory for such logs).

A pass over one partition of a log ends with what the driver compares across partitions
(:mod:`mcrl.ope._partitioned`): the smallest and largest integer id (:meth:`EpisodeIds.extremes`), or the sorted
8-byte digests of the ids (:meth:`EpisodeIds.digests`, :func:`label_digests`), the same in every process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mcrl._core.errors import McrlInputError

INTEGER_IDS, STRING_IDS = "integer", "string"


@dataclass(frozen=True)
class FileStart:
    """From global row ``row`` on (rows counted over every file read so far), the rows are ``file``'s, from
    ``first_row`` on."""

    row: int
    file: Path
    first_row: int


class EpisodeIds:
    """The ids of one pass over a log: their codes, their labels and where each was seen.

    Attributes:
        kind: ``"integer"`` or ``"string"`` (set by the first piece), or None before it.
    """

    def __init__(self):
        self.kind: str | None = None
        self._codes: dict[str, int] = {}
        self._labels: list[str] = []
        self._first_rows: list[int] = []  # global row of each string id's first appearance
        self._ranges: list[np.ndarray] = []  # [k, 4] int64 blocks of (lo, hi, row of lo, row of hi)
        self._merged = np.zeros((0, 4), np.int64)
        self._files: list[FileStart] = []
        self._largest = np.iinfo(np.int64).min

    # ---------------------------------------------------------------------------------------- codes and labels

    def codes(self, column: pa.Array, first_global_row: int, where: Callable[[int], tuple[Path, int]]
              ) -> np.ndarray:
        """int64 ``[n]`` codes of a piece's ids (no nulls: the caller checked), the piece's first row being global
        row ``first_global_row``."""
        if isinstance(column, pa.ChunkedArray):
            column = column.combine_chunks()
        text = pa.types.is_string(column.type)
        if self.kind is None:
            self.kind = STRING_IDS if text else INTEGER_IDS
        if not text:
            if self.kind == INTEGER_IDS:
                return column.to_numpy()
            column = column.cast(pa.string())
        elif self.kind == INTEGER_IDS:  # a CSV block read as text because one of its ids is not an integer
            integer_text = pc.match_substring_regex(column, r"^\s*[+-]?[0-9]+\s*$").to_numpy(zero_copy_only=False)
            i = 0 if integer_text.all() else int(np.argmin(integer_text))  # the value that made the block text
            file, row = where(i)
            what = "is a string" if integer_text.all() else "is not an integer"
            raise McrlInputError(f"{file}: column episode_id, row {row}: the id {column[i].as_py()!r} {what}, but "
                                 "the earlier episode ids are integers; a log's ids are all integers or all strings")
        n = len(column)
        if n == 0:
            return np.zeros(0, np.int64)
        changes = pc.not_equal(column.slice(1), column.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        starts = np.flatnonzero(np.concatenate([[True], changes]))  # the rows that start a run of one id
        encoded = pc.dictionary_encode(column.take(starts))  # the runs' labels, in order of first appearance
        labels = encoded.dictionary.to_pylist()
        run_label = encoded.indices.to_numpy()
        lookup = np.full(len(labels), -1, np.int64)
        seen = self._codes.keys() & set(labels)  # mostly empty, or the id of an episode the last piece began
        if seen:
            at = np.flatnonzero(pc.is_in(encoded.dictionary, value_set=pa.array(list(seen), encoded.dictionary.type))
                                .to_numpy(zero_copy_only=False))
            lookup[at] = [self._codes[labels[k]] for k in at.tolist()]
        new = np.flatnonzero(lookup < 0)
        if len(new):
            firsts = starts[np.unique(run_label, return_index=True)[1]]  # each label's first row
            codes = np.arange(len(self._labels), len(self._labels) + len(new))
            lookup[new] = codes
            new_labels = [labels[k] for k in new.tolist()]
            self._codes.update(zip(new_labels, codes.tolist(), strict=True))
            self._labels.extend(new_labels)
            self._first_rows.extend((first_global_row + firsts[new]).tolist())
        return np.repeat(lookup[run_label], np.diff(np.append(starts, n)))

    def label(self, code: int):
        """The id as the log wrote it (an int, or a string)."""
        return self._labels[code] if self.kind == STRING_IDS else int(code)

    def describe(self, code: int) -> str:
        """The id in a message: ``17`` or ``'u0'``."""
        return repr(self.label(code))

    # ----------------------------------------------------------------------------------- where ids were seen

    def add_file_rows(self, first_global_row: int, origins) -> None:
        """Note where a block's rows come from (its :class:`~mcrl.logs._parquet.Origin` s)."""
        for origin in origins:
            row = first_global_row + origin.start
            last = self._files[-1] if self._files else None
            if last is not None and last.file == origin.file and last.first_row + row - last.row == origin.first_row:
                continue
            self._files.append(FileStart(row, origin.file, origin.first_row))

    def place(self, global_row: int) -> str:
        """``row R of FILE`` for a global row."""
        k = max(i for i, start in enumerate(self._files) if start.row <= global_row)
        start = self._files[k]
        return f"row {start.first_row + global_row - start.row} of {start.file}"

    def record(self, run_ids: np.ndarray, run_rows: np.ndarray) -> None:
        """Remember a checked block's runs (integer ids: as ranges of consecutive ids), ``run_rows`` their global
        first rows."""
        if self.kind != INTEGER_IDS or not len(run_ids):
            return
        increasing = run_ids[0] > self._largest and (len(run_ids) == 1 or (np.diff(run_ids) > 0).all())
        if not increasing:  # keep only each id's first run: an id seen before is the error, not a new range
            _, first = np.unique(run_ids, return_index=True)
            first = np.sort(first)
            new = first[self.earlier(run_ids[first]) < 0]
            order = np.argsort(run_ids[new], kind="stable")
            run_ids, run_rows = run_ids[new][order], run_rows[new][order]
            if not len(run_ids):
                return
        self._largest = max(self._largest, int(run_ids.max()))
        breaks = np.flatnonzero(np.diff(run_ids) != 1) + 1
        first = np.concatenate([[0], breaks])
        last = np.concatenate([breaks - 1, [len(run_ids) - 1]])
        self._ranges.append(np.stack([run_ids[first], run_ids[last], run_rows[first], run_rows[last]], axis=1))
        if len(self._ranges) > 64:
            self._merge()

    def _merge(self) -> np.ndarray:
        if self._ranges:
            merged = np.concatenate([self._merged, *self._ranges])
            self._merged = merged[np.argsort(merged[:, 0], kind="stable")]
            self._ranges = []
        return self._merged

    def earlier(self, ids: np.ndarray) -> np.ndarray:
        """int64 ``[m]``: for each integer id, the index of the recorded range that holds it, -1 if none."""
        ranges = self._merge()
        k = np.searchsorted(ranges[:, 0], ids, side="right") - 1
        inside = (k >= 0) & (ids <= ranges[np.maximum(k, 0), 1]) if len(ranges) else np.zeros(len(ids), bool)
        return np.where(inside, k, -1)

    def earlier_rows(self, code: int) -> str:
        """Where an id that appears again was first seen: its row, or for an integer id the rows of the range of
        consecutive ids it belongs to."""
        if self.kind == STRING_IDS:
            return f"its first rows start at {self.place(self._first_rows[code])}"
        k = int(self.earlier(np.array([code]))[0])
        if k < 0:
            return "it appeared earlier in this block"
        lo, hi, row_lo, row_hi = (int(x) for x in self._merged[k])
        if lo == hi or code == lo:
            return f"its first rows start at {self.place(row_lo)}"
        if code == hi:
            return f"its first rows start at {self.place(row_hi)}"
        return f"its first rows are among those of episodes {lo}..{hi}, {self.place(row_lo)} to {self.place(row_hi)}"

    # ------------------------------------------------------------------------------------ across partitions

    def extremes(self) -> tuple[int, int] | None:
        """The smallest and largest integer id recorded, or None for string ids or none recorded."""
        ranges = self._merge()
        if self.kind != INTEGER_IDS or not len(ranges):
            return None
        return int(ranges[0, 0]), self._largest

    def digests(self) -> np.ndarray:
        """uint64 ``[m]``, sorted and distinct: the :func:`label_digests` of every id seen, an integer id digested
        as its decimal text (as the reader compares integer ids that come after string ids)."""
        if self.kind == STRING_IDS:
            return sorted_distinct(label_digests(self._labels))
        ranges = self._merge()
        lengths = ranges[:, 1] - ranges[:, 0] + 1
        ids = np.repeat(ranges[:, 0] - np.cumsum(lengths) + lengths, lengths) + np.arange(int(lengths.sum()))
        return sorted_distinct(label_digests([str(i) for i in ids.tolist()]))


def sorted_distinct(values: np.ndarray) -> np.ndarray:
    """The distinct values, sorted: ``np.unique``, which takes ten times as long on 500,000 uint64 digests."""
    values = np.sort(values)
    keep = np.ones(len(values), bool)
    keep[1:] = values[1:] != values[:-1]
    return values[keep]


def label_digests(labels: Sequence[str]) -> np.ndarray:
    """uint64 ``[n]``: a stable 8-byte digest of each label's UTF-8 bytes, the same in every process and on every
    machine (64-bit FNV-1a, then the length and murmur3's finaliser mixed in). Distinct labels rarely share one:
    equal digests say only that two labels may be equal."""
    text = pa.array(labels, pa.large_string())
    _, offsets, data = text.buffers()
    if offsets is None:
        return np.zeros(0, np.uint64)
    offsets = np.frombuffer(offsets, np.int64)[text.offset:text.offset + len(text) + 1]
    return digest_kernel(offsets, np.zeros(0, np.uint8) if data is None else np.frombuffer(data, np.uint8))


@nb.njit(cache=True, nogil=True)
def digest_kernel(offsets, data):
    """uint64 ``[n]``: the digest of bytes ``data[offsets[i]:offsets[i + 1]]`` for each ``i``
    (:func:`label_digests`)."""
    out = np.empty(len(offsets) - 1, np.uint64)
    prime = np.uint64(0x100000001B3)
    for i in range(len(out)):
        h = np.uint64(0xCBF29CE484222325)
        for k in range(offsets[i], offsets[i + 1]):
            h = (h ^ np.uint64(data[k])) * prime
        h ^= np.uint64(offsets[i + 1] - offsets[i])
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xC4CEB9FE1A85EC53)
        h ^= h >> np.uint64(33)
        out[i] = h
    return out


def digest_reference(offsets: np.ndarray, data: np.ndarray) -> np.ndarray:
    """Plain-Python twin of :func:`digest_kernel` (64-bit arithmetic as integers masked to 64 bits)."""
    mask = (1 << 64) - 1
    out = []
    for start, stop in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True):
        h = 0xCBF29CE484222325
        for byte in data[start:stop].tolist():
            h = ((h ^ byte) * 0x100000001B3) & mask
        h ^= stop - start
        for multiplier in (0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53):
            h = ((h ^ (h >> 33)) * multiplier) & mask
        out.append(h ^ (h >> 33))
    return np.array(out, np.uint64)
