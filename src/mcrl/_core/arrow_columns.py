"""Checks of Arrow schemas shared by every reader of Parquet files (logs and policy files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa

from mcrl._core.errors import McrlInputError

__all__ = ["check_unique_columns", "is_integer_or_bool"]


def check_unique_columns(names: Sequence[str], file: Path) -> None:
    """McrlInputError naming the first column name that appears twice (which of the two to read is undefined)."""
    seen = set()
    for k, name in enumerate(names):
        if name in seen:
            raise McrlInputError(f"{file}: column {name!r} appears twice (columns {names.index(name)} and {k}); "
                                 "every column name must be unique")
        seen.add(name)


def is_integer_or_bool(arrow_type: pa.DataType) -> bool:
    """Whether a column of ``arrow_type`` holds integers or booleans (a table state's values)."""
    return pa.types.is_integer(arrow_type) or pa.types.is_boolean(arrow_type)
