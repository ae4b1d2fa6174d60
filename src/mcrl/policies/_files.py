"""Policy files (JSON and Parquet) and the built-in policies named on the command line.

A policy file lists the states it covers, each with its action probabilities or its single action; states it
does not list are undefined (the policy says nothing about them). JSON (``docs/policies.md``)::

    {"format": "mcrl.policy/1", "env": "Blackjack-v1", "n_actions": 2,
     "state_names": ["player_sum", "dealer_card", "usable_ace"],
     "states": [{"state": [20, 10, 0], "action": 0}, {"state": [13, 2, 1], "probs": [0.25, 0.75]}]}

A state is its Gymnasium observation as JSON: an int for a ``Discrete`` space, a list of ints for a ``Tuple``.
Parquet has one row per state: the observation columns (named by ``StateSpace.names``) and either an
``action`` column or the columns ``prob_0 .. prob_{k-1}``, with the same header in the ``mcrl`` schema
metadata. Nothing is ever unpickled or evaluated.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mcrl._core.arrow_columns import check_unique_columns, is_integer_or_bool
from mcrl._core.checks import is_int
from mcrl._core.errors import McrlInputError
from mcrl._core.files import RepeatedKeyError, parsed_json
from mcrl._core.spaces import StateSpace
from mcrl.policies._tabular import TabularPolicy, distribution_problem, distribution_rows

FORMAT = "mcrl.policy/1"
METADATA_KEY = b"mcrl"

HEADER_KEYS = ("format", "env", "n_actions", "state_names", "state_space")
"""The keys of a policy file's header (a JSON file's top level also has ``"states"``)."""
STATE_KEYS = ("state", "probs", "action")
STATE_SPACE_KEYS = ("sizes", "starts", "names", "is_tuple")


def check_keys(document: dict[str, Any], valid: tuple[str, ...], where: str) -> None:
    """McrlInputError naming the keys of ``document`` that are not in ``valid`` (a typo is not ignored)."""
    unknown = [key for key in document if key not in valid]
    if unknown:
        names = ", ".join(json.dumps(key) for key in unknown)
        raise McrlInputError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {names}; the valid keys are "
                             f"{', '.join(json.dumps(key) for key in valid)}")

# ----------------------------------------------------------------------------------------------------- saving

POLICY_FILE_SUFFIXES = (".json", ".parquet")


def save_policy(policy: TabularPolicy, path: str | Path, env_id: str | None = None) -> Path:
    """Write the states ``policy`` defines to ``path`` (``.json`` or ``.parquet``); returns the path.

    JSON rows with a single action of probability 1 are written as ``"action"``, the others as ``"probs"``;
    Parquet uses an ``action`` column if every defined row is one-hot, else ``prob_0 .. prob_{k-1}``.

    Args:
        policy: the :class:`~mcrl.TabularPolicy` to write.
        path: a ``.json`` or ``.parquet`` file in a folder that exists; McrlInputError for another suffix, a folder,
            a missing parent folder, or a write that fails.
        env_id: the environment id recorded in the file, or None; McrlInputError unless a string or None.
    """
    path = check_policy_path(Path(path))
    suffix = path.suffix.lower()
    if env_id is not None and not isinstance(env_id, str):
        raise McrlInputError(f"env_id must be a string, got {env_id!r}")
    try:
        if suffix == ".json":
            path.write_text(policy_json(policy, env_id))
        else:
            pq.write_table(policy_table(policy, env_id), path)
    except (OSError, pa.ArrowException) as error:
        raise McrlInputError(f"{path}: cannot write the policy file ({error})") from None
    return path


def check_policy_path(path: Path, option: str | None = None) -> Path:
    """``path`` if a policy file can be written there; else McrlInputError naming it (and ``option``, the CLI's
    ``--save-policy``): a suffix other than ``.json`` or ``.parquet``, a folder, a missing parent folder."""
    name = f"{option} {path}" if option else str(path)
    if path.suffix.lower() not in POLICY_FILE_SUFFIXES:
        raise McrlInputError(f"{name}: a policy file must end in {' or '.join(POLICY_FILE_SUFFIXES)}")
    if path.is_dir():
        raise McrlInputError(f"{name} is a folder; give a file")
    if not path.parent.is_dir():
        raise McrlInputError(f"{name}: its folder {path.parent} does not exist")
    return path


def policy_document(policy: TabularPolicy, env_id: str | None = None) -> dict[str, Any]:
    """The JSON document of a policy: its header and one entry per defined state, in flat-index order."""
    one_hot = one_hot_rows(policy.probs)
    states = []
    for s in np.flatnonzero(policy.defined):
        entry: dict[str, Any] = {"state": policy.state_space.to_json(int(s))}
        if one_hot[s]:
            entry["action"] = int(np.argmax(policy.probs[s]))
        else:
            entry["probs"] = [float(p) for p in policy.probs[s]]
        states.append(entry)
    return {**policy_header(policy, env_id), "states": states}


def policy_json(policy: TabularPolicy, env_id: str | None = None) -> str:
    """The JSON text of a policy file: the header on the first line, then one line per state."""
    document = policy_document(policy, env_id)
    states = ",\n  ".join(json.dumps(entry) for entry in document.pop("states"))
    return json.dumps(document)[:-1] + ',\n "states": [\n  ' + states + "\n]}\n"


def policy_table(policy: TabularPolicy, env_id: str | None = None) -> pa.Table:
    """The Parquet table of a policy: observation columns, then ``action`` or ``prob_0 .. prob_{k-1}``."""
    defined = np.flatnonzero(policy.defined)
    observation = policy.state_space.components(defined)
    columns = dict(zip(policy.state_space.names, observation, strict=True))
    probs = policy.probs[defined]
    if one_hot_rows(probs).all():
        columns["action"] = np.argmax(probs, axis=1).astype(np.int64)
    else:
        columns |= {f"prob_{a}": probs[:, a] for a in range(policy.n_actions)}
    header = json.dumps(policy_header(policy, env_id)).encode()
    return pa.table(columns).replace_schema_metadata({METADATA_KEY: header})


def policy_header(policy: TabularPolicy, env_id: str | None) -> dict[str, Any]:
    space = policy.state_space
    return {
        "format": FORMAT, "env": env_id, "n_actions": policy.n_actions, "state_names": list(space.names),
        "state_space": {"sizes": list(space.sizes), "starts": list(space.starts), "names": list(space.names),
                        "is_tuple": space.is_tuple},
    }


def header_state_space(header: dict[str, Any], path: Path) -> StateSpace | None:
    """The state space a policy file's header records (``"state_space"``, optional), None if it records none."""
    space = header.get("state_space")
    if space is None:
        return None
    if isinstance(space, dict):
        check_keys(space, STATE_SPACE_KEYS, f"{path}: 'state_space'")
    try:
        sizes, starts, names, is_tuple = space["sizes"], space["starts"], space["names"], space["is_tuple"]
        if not (all(map(is_int, [*sizes, *starts])) and all(isinstance(n, str) for n in names)
                and isinstance(is_tuple, bool) and min(sizes) >= 1):
            raise ValueError
        return StateSpace(tuple(sizes), tuple(starts), tuple(names), is_tuple)
    except (KeyError, TypeError, ValueError):
        raise McrlInputError(f"{path}: 'state_space' must hold \"sizes\" (positive integers), \"starts\" "
                             f"(integers), \"names\" (strings) and \"is_tuple\", one per component") from None


def recorded_policy_spaces(spec: str) -> tuple[StateSpace, int, str | None] | None:
    """``(state space, n_actions, env)`` a policy file's header records, None for a built-in policy or a file that
    records no state space (McrlInputError for an unreadable file or a malformed header)."""
    path = Path(spec.strip()) if isinstance(spec, str) else None
    if path is None or path.suffix.lower() not in (".json", ".parquet"):
        return None
    if path.suffix.lower() == ".json":
        header = json_document(path)
    else:
        header = parquet_header(path, read_parquet_policy(path, pq.read_schema)) or {}
    space, n_actions = header_state_space(header, path), header.get("n_actions")
    if space is None or not is_int(n_actions) or n_actions < 1:
        return None
    env = header.get("env")
    return space, int(n_actions), env if isinstance(env, str) else None


def one_hot_rows(probs: np.ndarray) -> np.ndarray:
    """bool ``[n_rows]``: rows with one probability exactly 1 and the others exactly 0."""
    return ((probs == 1.0).sum(axis=1) == 1) & ((probs == 0.0).sum(axis=1) == probs.shape[1] - 1)


# ---------------------------------------------------------------------------------------------------- loading


def load_policy(path: str | Path, state_space: StateSpace, n_actions: int, *,
                env_id: str | None = None) -> TabularPolicy:
    """Read a policy file (by suffix: ``.json`` or ``.parquet``) over ``state_space`` and ``n_actions``.

    States the file does not list are undefined. If the file and ``env_id`` both name an environment they must
    agree. Every problem raises one McrlInputError naming the file and the state or position at fault.

    Args:
        path: a ``.json`` or ``.parquet`` policy file; McrlInputError for another suffix.
        state_space: the :class:`~mcrl.StateSpace` the file's states are read in.
        n_actions: the number of actions of each row.
        env_id: the environment the caller expects, or None to accept whatever the file names.

    Returns:
        A :class:`~mcrl.TabularPolicy` named after the file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        probs, defined = json_policy_rows(path, state_space, n_actions, env_id)
    elif suffix == ".parquet":
        probs, defined = parquet_policy_rows(path, state_space, n_actions, env_id)
    else:
        raise McrlInputError(f"{path}: a policy file must end in {' or '.join(POLICY_FILE_SUFFIXES)}")
    return TabularPolicy(probs, defined, state_space, path.name)


def json_policy_rows(path: Path, state_space: StateSpace, n_actions: int, env_id: str | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(probs [n_states, n_actions], defined [n_states])`` from a JSON policy file."""
    document = json_document(path)
    check_header(document, path, state_space, n_actions, env_id, required=True)
    entries = document.get("states")
    if not isinstance(entries, list):
        raise McrlInputError(f"{path}: 'states' must be a list of objects with \"state\" and \"probs\" or "
                             f"\"action\"")
    probs = np.zeros((state_space.n, n_actions))
    defined = np.zeros(state_space.n, bool)
    first_position: dict[int, int] = {}
    for i, entry in enumerate(entries):
        where = f"{path}: states[{i}]"
        if isinstance(entry, dict):
            check_keys(entry, STATE_KEYS, where)
        if not isinstance(entry, dict) or "state" not in entry or ("probs" in entry) == ("action" in entry):
            raise McrlInputError(f"{where} must be an object with \"state\" and one of \"probs\", \"action\"")
        s = json_state_index(entry["state"], state_space, where)
        where = f"{where} (state {json.dumps(entry['state'])})"
        if s in first_position:
            raise McrlInputError(f"{where}: duplicate state, first listed at states[{first_position[s]}]")
        first_position[s] = i
        if "action" in entry:
            probs[s] = one_hot(entry["action"], n_actions, where)
        else:
            probs[s] = probability_row(entry["probs"], n_actions, where)
        defined[s] = True
    return probs, defined


def json_document(path: Path) -> dict[str, Any]:
    """The parsed JSON object of a policy file, or a one-line McrlInputError saying why it has none."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise McrlInputError(f"{path}: not valid JSON (the file is not UTF-8 text)") from None
    except OSError as error:
        raise McrlInputError(f"{path}: cannot read the policy file ({error.strerror or error})") from None
    try:
        document = parsed_json(text)
    except RepeatedKeyError as error:
        raise McrlInputError(f"{path}: {error}") from None
    except json.JSONDecodeError as error:
        raise McrlInputError(
            f"{path}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno})"
        ) from None
    if not isinstance(document, dict):
        found = type(document).__name__
        raise McrlInputError(f"{path}: a policy file must hold a JSON object, found {found}")
    check_keys(document, (*HEADER_KEYS, "states"), str(path))
    return document


def check_header(header: dict[str, Any], path: Path, state_space: StateSpace, n_actions: int,
                 env_id: str | None, required: bool) -> None:
    """Check the format tag, ``n_actions``, ``env`` and ``state_names`` of a policy file's header."""
    if header.get("format") != FORMAT:
        raise McrlInputError(f"{path}: 'format' is {header.get('format')!r}, expected {FORMAT!r}")
    if "n_actions" in header or required:
        found = header.get("n_actions")
        if found is not None and not is_int(found):
            raise McrlInputError(f"{path}: 'n_actions' is {json.dumps(found)}, expected an integer (the number of "
                                 "actions)")
        if found != n_actions:
            raise McrlInputError(
                f"{path}: 'n_actions' is {found!r}, but the environment has {n_actions} actions"
            )
    file_env = header.get("env")
    if file_env is not None and not isinstance(file_env, str):
        raise McrlInputError(f"{path}: 'env' must be an environment id or null, found {file_env!r}")
    if file_env is not None and env_id is not None and file_env != env_id:
        raise McrlInputError(f"{path}: the policy is for {file_env}, not {env_id}")
    recorded = header_state_space(header, path)
    if recorded is not None and (recorded.sizes, recorded.starts, recorded.is_tuple) != \
            (state_space.sizes, state_space.starts, state_space.is_tuple):
        raise McrlInputError(
            f"{path}: the policy's state space (sizes {list(recorded.sizes)}, starts {list(recorded.starts)}) is "
            f"not the environment's (sizes {list(state_space.sizes)}, starts {list(state_space.starts)})")
    names = header.get("state_names")
    if names is not None and names != list(state_space.names):
        raise McrlInputError(
            f"{path}: 'state_names' is {json.dumps(names)}, but the environment's observation has "
            f"{json.dumps(list(state_space.names))}"
        )


def json_state_index(value: Any, state_space: StateSpace, where: str) -> int:
    """The flat index of a JSON observation, or McrlInputError if it is not a state of ``state_space``."""
    shown = json.dumps(value)
    if state_space.is_tuple:
        k = len(state_space.sizes)
        if not isinstance(value, list) or len(value) != k or not all(map(is_int, value)):
            raise McrlInputError(
                f"{where}: state {shown} is not a state of the environment "
                f"(expected a list of {k} integers {list(state_space.names)})"
            )
    elif not is_int(value):
        raise McrlInputError(
            f"{where}: state {shown} is not a state of the environment (expected an integer)"
        )
    try:
        return state_space.from_json(value)
    except McrlInputError as error:
        raise McrlInputError(f"{where}: state {shown} is not a state of the environment ({error})") from None


def one_hot(action: Any, n_actions: int, where: str) -> np.ndarray:
    if not is_int(action) or not 0 <= action < n_actions:
        raise McrlInputError(
            f"{where}: action {json.dumps(action)} is not an integer in [0, {n_actions - 1}]"
        )
    row = np.zeros(n_actions)
    row[action] = 1.0
    return row


def probability_row(probs: Any, n_actions: int, where: str) -> np.ndarray:
    """A validated row of action probabilities from JSON."""
    if not isinstance(probs, list) or not all(_is_number(p) for p in probs):
        raise McrlInputError(f"{where}: 'probs' must be a list of {n_actions} numbers")
    if len(probs) != n_actions:
        raise McrlInputError(f"{where}: 'probs' has {len(probs)} probabilities, expected {n_actions}")
    try:
        row = np.array(probs, dtype=np.float64)
    except OverflowError:  # an integer of hundreds of digits
        raise McrlInputError(f"{where}: 'probs' holds a number beyond float64") from None
    check_probability_rows(row[None, :], lambda i: where)
    return row


def check_probability_rows(probs: np.ndarray, where: Callable[[int], str]) -> None:
    """McrlInputError naming the first row of ``probs`` that is not a distribution (``where(i)`` names row ``i``)."""
    bad = np.flatnonzero(~distribution_rows(probs))
    if bad.size:
        i = int(bad[0])
        raise McrlInputError(f"{where(i)}: {distribution_problem(probs[i])}")


def read_parquet_policy(path: Path, read: Callable):
    """``read(path)`` (``pq.read_table`` or ``pq.read_schema``) of a Parquet policy file, its failures as one line."""
    if not path.exists():
        raise McrlInputError(f"{path}: cannot read the policy file (no such file)")
    try:
        check_unique_columns(pq.read_schema(path).names, path)
        return read(path)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as error:
        raise McrlInputError(f"{path}: not a readable Parquet file ({str(error).strip().splitlines()[0]})") \
            from None


def parquet_header(path: Path, schema: pa.Schema) -> dict[str, Any] | None:
    """The header in a Parquet policy file's ``mcrl`` schema metadata (None without it)."""
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        return None
    try:
        header = parsed_json(raw)
    except RepeatedKeyError as error:
        raise McrlInputError(f"{path}: the 'mcrl' schema metadata: {error}") from None
    except (ValueError, UnicodeDecodeError):
        raise McrlInputError(f"{path}: the 'mcrl' schema metadata is not valid JSON") from None
    if not isinstance(header, dict):
        raise McrlInputError(f"{path}: the 'mcrl' schema metadata must be a JSON object")
    check_keys(header, HEADER_KEYS, f"{path}: the 'mcrl' schema metadata")
    return header


def parquet_policy_rows(path: Path, state_space: StateSpace, n_actions: int, env_id: str | None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """``(probs [n_states, n_actions], defined [n_states])`` from a Parquet policy file (a row per state)."""
    table = read_parquet_policy(path, pq.read_table)
    header = parquet_header(path, table.schema)
    if header is not None:
        check_header(header, path, state_space, n_actions, env_id, required=False)
    states = parquet_state_indices(table, state_space, path)
    first = np.unique(states, return_index=True)[1]
    repeated = np.setdiff1d(np.arange(len(states)), first)
    if repeated.size:
        row = int(repeated[0])
        original = int(np.flatnonzero(states == states[row])[0])
        shown = json.dumps(state_space.to_json(int(states[row])))
        raise McrlInputError(
            f"{path}: row {row} (state {shown}): duplicate state, first listed at row {original}"
        )
    rows = parquet_probability_rows(table, n_actions, path)
    known = {*state_space.names, "action", *(f"prob_{a}" for a in range(n_actions))}
    unknown = [name for name in table.column_names if name not in known]
    if unknown:
        raise McrlInputError(f"{path}: unknown column {unknown[0]!r}; a policy file has the observation columns "
                             f"{', '.join(state_space.names)} and 'action' or prob_0 .. prob_{n_actions - 1}")
    check_probability_rows(
        rows, lambda i: f"{path}: row {i} (state {json.dumps(state_space.to_json(int(states[i])))})"
    )
    probs = np.zeros((state_space.n, n_actions))
    defined = np.zeros(state_space.n, bool)
    probs[states] = rows
    defined[states] = True
    return probs, defined


def parquet_state_indices(table: pa.Table, state_space: StateSpace, path: Path) -> np.ndarray:
    """int64 ``[n_rows]``: the flat state index of each row of a Parquet policy."""
    flat = np.zeros(table.num_rows, np.int64)
    for name, size, start in zip(state_space.names, state_space.sizes, state_space.starts, strict=True):
        column = _column(table, name, path, "an integer or bool", is_integer_or_bool)
        values = int64_values(column, name, path)
        outside = np.flatnonzero((values < start) | (values >= start + size))
        if outside.size:
            row = int(outside[0])
            raise McrlInputError(
                f"{path}: row {row}: column {name!r} value {values[row]} is outside "
                f"[{start}, {start + size - 1}], so the row is not a state of the environment"
            )
        flat = flat * size + (values - start)
    return flat


def parquet_probability_rows(table: pa.Table, n_actions: int, path: Path) -> np.ndarray:
    """float64 ``[n_rows, n_actions]`` from the ``action`` column or the ``prob_*`` columns."""
    prob_columns = [name for name in table.column_names if re.fullmatch(r"prob_\d+", name)]
    expected = [f"prob_{a}" for a in range(n_actions)]
    if "action" in table.column_names and prob_columns:
        raise McrlInputError(f"{path}: has both an 'action' column and probability columns; keep one")
    if "action" in table.column_names:
        actions = _column(table, "action", path, "an integer", pa.types.is_integer)
        actions = int64_values(actions, "action", path)
        outside = np.flatnonzero((actions < 0) | (actions >= n_actions))
        if outside.size:
            row = int(outside[0])
            raise McrlInputError(f"{path}: row {row}: action {actions[row]} is outside [0, {n_actions - 1}]")
        rows = np.zeros((table.num_rows, n_actions))
        rows[np.arange(table.num_rows), actions] = 1.0
        return rows
    if not prob_columns:
        raise McrlInputError(f"{path}: needs an 'action' column or the columns {', '.join(expected)}")
    if sorted(prob_columns) != sorted(expected):
        raise McrlInputError(
            f"{path}: has probability columns {', '.join(prob_columns)}, expected {', '.join(expected)} "
            f"for {n_actions} actions"
        )
    number = "a floating-point or integer"
    return np.column_stack([
        _column(table, name, path, number, lambda t: pa.types.is_floating(t) or pa.types.is_integer(t))
        .cast(pa.float64()).to_numpy()
        for name in expected
    ]).reshape(table.num_rows, n_actions)


def _column(table: pa.Table, name: str, path: Path, kind: str, accepts) -> pa.ChunkedArray:
    """A column that exists, has an accepted type and no nulls."""
    if name not in table.column_names:
        found = ", ".join(table.column_names)
        raise McrlInputError(f"{path}: missing column {name!r} (the file has {found})")
    column = table.column(name)
    if not accepts(column.type):
        raise McrlInputError(f"{path}: column {name!r} has type {column.type}, expected {kind} column")
    if column.null_count:
        row = int(np.flatnonzero(column.is_null().to_numpy())[0])
        raise McrlInputError(f"{path}: row {row}: column {name!r} is missing (null)")
    return column


def int64_values(column: pa.ChunkedArray, name: str, path: Path) -> np.ndarray:
    """int64 values of an integer or bool column; McrlInputError naming the row when one is beyond int64 (uint64)."""
    try:
        return column.cast(pa.int64()).to_numpy()
    except pa.ArrowInvalid:
        values = column.to_numpy()
        row = int(np.flatnonzero(values > np.iinfo(np.int64).max)[0])
        raise McrlInputError(f"{path}: row {row}: column {name!r} holds {values[row]}, beyond int64") from None


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


# -------------------------------------------------------------------------------------------------- built-ins


