"""Files written atomically: complete or absent after a crash (temporary file, fsync, rename, fsync of the folder)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from mcrl._core.errors import McrlInputError

TEMPORARY = ".tmp-"


def write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write ``path`` so that it is either absent/unchanged or complete: ``write(f)`` fills a temporary file in the
    same folder, which is flushed, fsynced and renamed over ``path``; then the folder is fsynced so the rename
    survives a crash. If ``write`` raises, the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    temporary = path.with_name(f"{path.name}{TEMPORARY}{os.getpid()}")
    try:
        with open(temporary, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)
    return path


def write_bytes_atomically(path: Path, data: bytes) -> Path:
    return write_atomically(path, lambda f: f.write(data))


def write_json_atomically(path: Path, document: dict) -> Path:
    return write_bytes_atomically(path, (json.dumps(document, indent=2, allow_nan=True) + "\n").encode())


def fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_leftovers(run_dir: Path) -> None:
    """Delete temporary files of interrupted writes, and ``.npz`` files whose manifest was never written."""
    run_dir = Path(run_dir)
    for path in run_dir.glob(f"*{TEMPORARY}*"):
        path.unlink(missing_ok=True)
    for path in run_dir.glob("checkpoint-*.npz"):
        if not path.with_suffix(".json").exists():
            path.unlink(missing_ok=True)


def made_folder(path, what: str = "output folder") -> Path:
    """``path`` as a folder that exists (made with its parents); McrlInputError naming it as ``what`` when it
    cannot be made."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise McrlInputError(f"{what} {folder} is a file; give a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise McrlInputError(f"{what} {folder}: {error.strerror or error}") from None
    return folder


class RepeatedKeyError(ValueError):
    """A JSON object holds a key twice (``json.loads`` would keep the last value silently)."""

    def __init__(self, key: str):
        super().__init__(f"the key {json.dumps(key)} appears twice in one JSON object; each key must appear once")
        self.key = key


def parsed_json(text: str | bytes) -> Any:
    """``json.loads(text)`` of a file or option the user gave, each object's keys checked
    (:func:`object_without_repeated_keys`); a document nested past Python's recursion limit raises
    ``json.JSONDecodeError`` ("nested too deeply") as other invalid JSON does, never RecursionError."""
    try:
        return json.loads(text, object_pairs_hook=object_without_repeated_keys)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", text if isinstance(text, str) else "", 0) from None


def object_without_repeated_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` of ``json.loads``: the object, or :class:`RepeatedKeyError` for a key it holds twice."""
    document: dict[str, Any] = {}
    for key, value in pairs:
        if key in document:
            raise RepeatedKeyError(key)
        document[key] = value
    return document
