"""Checkpoints of control runs: atomic, checksummed, refused when corrupted or from another run.

A checkpoint is the :class:`~mcrl.control._rounds.RunState` at a round boundary, in two files named after the episodes
done (``checkpoint-000000000400000``):

* ``.npz`` (``numpy.savez``, read with ``allow_pickle=False``): the arrays ``num``, ``den``, ``visits`` (the sums
  after the rounds done), ``previous_num``, ``previous_den`` (the sums before the last merge: the snapshot the next
  round acts on, since two rounds are in flight), ``curve_episodes``, ``curve_return``, ``curve_return_variance``,
  ``sq`` (the per-pair squares), ``length_histogram`` and the per-pair moment snapshots ``pair_return_moments``
  ``[C, n_obs, n_actions, 3]`` with their ``checkpoint_episodes`` ``[C]``.
* ``.json``, the manifest: the format name and version, the SHA-256 of the ``.npz`` file, and a ``body`` (the run's
  configuration, the round index, counters, the longest episode of the overflow bin, the snapshot stride, seconds
  and each stream's generator states ``bit_generator.state``)
  with the SHA-256 of its canonical JSON text.

Each file is written atomically (:func:`write_atomically`: a temporary file in the same folder, flush, fsync,
``os.replace``, fsync of the folder), the ``.npz`` first and the manifest last: a checkpoint exists once its
manifest does, and a process killed at any moment leaves either the previous checkpoints or the new one, plus at
most a temporary file that :func:`remove_leftovers` deletes. See docs/run-records.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from pathlib import Path

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.files import RepeatedKeyError, parsed_json, write_bytes_atomically
from mcrl.control._rounds import ControlConfig, RunState
from mcrl.control._tabular import N_SQUARES, ReturnSums, length_bins

FORMAT = "mcrl-control-checkpoint"
VERSION = 2
"""Version 2 added the squares, the episode-length histogram and the moment snapshots."""
KEEP = 2
"""Checkpoints kept in a run folder (the newest ones)."""
NAME = re.compile(r"^checkpoint-(\d{15})\.json$")
ARRAYS = ("num", "den", "visits", "previous_num", "previous_den", "curve_episodes", "curve_return",
          "curve_return_variance", "sq", "length_histogram", "pair_return_moments", "checkpoint_episodes")
IDENTITY = ("env_id", "env_options", "method", "seed", "gamma", "schedule", "max_steps", "backend", "n_streams",
            "round_size")
"""The configuration entries a checkpoint must share with the run it continues (``n_episodes`` may grow)."""


class CheckpointError(McrlInputError):
    """A checkpoint that cannot be loaded: corrupted, truncated, of another format, or of another run."""


# ------------------------------------------------------------------------------------------------ atomic files


# ------------------------------------------------------------------------------------------------ writing


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def canonical_json(value) -> bytes:
    """The bytes the body checksum is taken over: sorted keys, no spaces (floats as Python's shortest repr)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def checkpoint_path(run_dir: Path, n_episodes_done: int) -> Path:
    return Path(run_dir) / f"checkpoint-{n_episodes_done:015d}.json"


def state_arrays(state: RunState) -> dict[str, np.ndarray]:
    return {"num": state.sums.num, "den": state.sums.den, "visits": state.sums.visits,
            "previous_num": state.previous.num, "previous_den": state.previous.den,
            "curve_episodes": np.asarray(state.curve_episodes, np.int64),
            "curve_return": np.asarray(state.curve_return, np.float64),
            "curve_return_variance": np.asarray(state.curve_return_variance, np.float64),
            "sq": state.sums.sq, "length_histogram": np.asarray(state.length_histogram, np.int64),
            "pair_return_moments": (np.stack(state.moment_snapshots) if state.moment_snapshots
                                    else np.zeros((0, *state.sums.num.shape, 3))),
            "checkpoint_episodes": np.asarray(state.snapshot_episodes, np.int64)}


def state_body(state: RunState, config: ControlConfig) -> dict:
    return {"config": config.to_dict(), "next_round": int(state.next_round),
            "n_episodes_done": int(state.n_episodes_done), "n_steps": int(state.n_steps),
            "n_truncated": int(state.n_truncated), "seconds": float(state.seconds),
            "longest_overflow": int(state.longest_overflow), "snapshot_stride": int(state.snapshot_stride),
            "generator_states": state.generator_states}


def save_checkpoint(run_dir: Path, state: RunState, config: ControlConfig, *, keep: int = KEEP) -> Path:
    """Write the checkpoint of ``state`` (arrays, then manifest) and delete all but the newest ``keep``; its
    manifest's path."""
    from mcrl._core.version import __version__

    manifest_path = checkpoint_path(run_dir, state.n_episodes_done)
    arrays_path = manifest_path.with_suffix(".npz")
    buffer = io.BytesIO()
    np.savez(buffer, **state_arrays(state))
    arrays = buffer.getvalue()
    body = state_body(state, config)
    manifest = {"format": FORMAT, "version": VERSION, "mcrl_version": __version__,
                "arrays": {"file": arrays_path.name, "sha256": sha256(arrays)},
                "body_sha256": sha256(canonical_json(body)), "body": body}
    write_bytes_atomically(arrays_path, arrays)
    try:
        write_bytes_atomically(manifest_path, canonical_json(manifest) + b"\n")
    except BaseException:
        arrays_path.unlink(missing_ok=True)  # no manifest, no checkpoint: leave no arrays without one either
        raise
    prune(run_dir, keep)
    return manifest_path


def checkpoints(run_dir: Path) -> list[Path]:
    """The manifests in ``run_dir``, oldest first."""
    return sorted(p for p in Path(run_dir).glob("checkpoint-*.json") if NAME.match(p.name))


def prune(run_dir: Path, keep: int) -> None:
    for manifest in checkpoints(run_dir)[:-keep]:
        manifest.unlink(missing_ok=True)  # the manifest first: a half-pruned checkpoint is no checkpoint
        manifest.with_suffix(".npz").unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------ loading


def load_checkpoint(path: Path, recorded: dict, shape: tuple[int, int]) -> RunState:
    """The :class:`RunState` in the checkpoint ``path`` (its manifest), after checking it whole.

    Args:
        path: the ``checkpoint-*.json`` manifest.
        recorded: the run's recorded configuration (``config.json``), which the checkpoint must match in
            every :data:`IDENTITY` entry.
        shape: ``(n_obs, n_actions)`` of the environment.

    Raises:
        CheckpointError: one line naming the file and what is wrong (unparsable, truncated, checksum mismatch,
            another format version, another run's configuration, arrays of the wrong shape).
    """
    path = Path(path)
    manifest = read_manifest(path)
    body = manifest["body"]
    check_identity(path, body["config"], recorded)
    arrays_path = path.with_name(manifest["arrays"]["file"])
    try:
        data = arrays_path.read_bytes()
    except OSError as error:
        raise CheckpointError(f"checkpoint {path}: cannot read its arrays {arrays_path.name} "
                              f"({error.strerror or error})") from None
    if sha256(data) != manifest["arrays"]["sha256"]:
        raise CheckpointError(f"checkpoint {arrays_path}: SHA-256 mismatch, the file is corrupted or truncated "
                              f"({len(data):,} bytes); not loaded")
    arrays = read_arrays(arrays_path, data, shape)
    try:
        state = RunState(
            ReturnSums(arrays["num"], arrays["den"], arrays["visits"], arrays["sq"]),
            ReturnSums(arrays["previous_num"], arrays["previous_den"], arrays["visits"]),
            [list(pair) for pair in body["generator_states"]], int(body["next_round"]), int(body["n_episodes_done"]),
            int(body["n_steps"]), int(body["n_truncated"]), arrays["curve_episodes"].tolist(),
            arrays["curve_return"].tolist(), arrays["curve_return_variance"].tolist(), float(body["seconds"]),
            length_histogram=arrays["length_histogram"], longest_overflow=int(body["longest_overflow"]),
            moment_snapshots=list(arrays["pair_return_moments"]),
            snapshot_episodes=arrays["checkpoint_episodes"].tolist(), snapshot_stride=int(body["snapshot_stride"]))
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path}: malformed body ({error}); not loaded") from None
    problem = state_problem(state, int(recorded["n_streams"]), int(recorded["max_steps"]))
    if problem is not None:  # a checksum recomputed over an edited body: the run would crash or play on from it
        raise CheckpointError(f"checkpoint {path}: {problem}, which no run makes; not loaded")
    return state


def state_problem(state: RunState, n_streams: int, max_steps: int) -> str | None:
    """What in ``state`` disagrees with itself or with a run of ``n_streams`` streams and step limit
    ``max_steps`` (the generator states, the counters, the learning curve, the length histogram), or None."""
    pairs = state.generator_states
    if len(pairs) != n_streams or any(len(pair) != 2 for pair in pairs):
        return f"{len(pairs)} generator state entries for the run's {n_streams} streams of [env, policy]"
    try:
        for pair in pairs:
            for generator_state in pair:
                np.random.PCG64().state = generator_state
    except (TypeError, ValueError, KeyError, AttributeError) as error:
        return f"a generator state PCG64 does not take ({error})"
    counters = {"next_round": state.next_round, "n_episodes_done": state.n_episodes_done, "n_steps": state.n_steps,
                "n_truncated": state.n_truncated, "longest_overflow": state.longest_overflow}
    negative = next((name for name, value in counters.items() if value < 0), None)
    if negative is not None or state.snapshot_stride < 1:
        return f"{negative} {counters[negative]}" if negative else f"snapshot_stride {state.snapshot_stride}"
    if state.n_truncated > state.n_episodes_done or state.n_steps < state.n_episodes_done:
        return (f"{state.n_episodes_done:,} episodes of {state.n_steps:,} steps, {state.n_truncated:,} of them "
                "truncated")
    curve = (state.curve_episodes, state.curve_return, state.curve_return_variance)
    if any(len(column) != state.next_round for column in curve) \
            or (state.next_round and state.curve_episodes[-1] != state.n_episodes_done):
        return (f"a learning curve of {[len(column) for column in curve]} entries ending at "
                f"{state.curve_episodes[-1] if state.curve_episodes else 0:,} episodes for {state.next_round} rounds "
                f"and {state.n_episodes_done:,} episodes")
    bins = length_bins(max_steps) if state.next_round else 0
    if len(state.length_histogram) != bins or int(state.length_histogram.sum()) != state.n_episodes_done:
        return (f"a length histogram of {len(state.length_histogram)} bins counting "
                f"{int(state.length_histogram.sum()):,} episodes, for {bins} bins and {state.n_episodes_done:,}")
    return None


def read_manifest(path: Path) -> dict:
    """The manifest at ``path`` with its format, version and body checksum checked."""
    try:
        manifest = parsed_json(path.read_bytes())
    except OSError as error:
        raise CheckpointError(f"checkpoint {path}: cannot read it ({error.strerror or error})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RepeatedKeyError) as error:
        raise CheckpointError(f"checkpoint {path}: not valid JSON, truncated or corrupted ({error}); "
                              "not loaded") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not an mcrl control checkpoint (format "
                              f"{manifest.get('format') if isinstance(manifest, dict) else None!r}); not loaded")
    if manifest.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path}: format version {manifest.get('version')!r} (written by mcrl "
                              f"{manifest.get('mcrl_version')}), this mcrl reads version {VERSION}; not loaded")
    body, arrays = manifest.get("body"), manifest.get("arrays")
    if not isinstance(body, dict) or not isinstance(arrays, dict) or "sha256" not in arrays or "file" not in arrays:
        raise CheckpointError(f"checkpoint {path}: incomplete manifest (no body or arrays entry); not loaded")
    if sha256(canonical_json(body)) != manifest.get("body_sha256"):
        raise CheckpointError(f"checkpoint {path}: SHA-256 mismatch of its body, the file is corrupted; not loaded")
    if not isinstance(body.get("config"), dict) or Path(arrays["file"]).name != arrays["file"]:
        raise CheckpointError(f"checkpoint {path}: malformed manifest; not loaded")
    return manifest


def check_identity(path: Path, config: dict, recorded: dict) -> None:
    """CheckpointError naming the first :data:`IDENTITY` entry where the checkpoint and the run differ."""
    for key in IDENTITY:
        mine, theirs = json_normal(config.get(key)), json_normal(recorded.get(key))
        if mine != theirs:
            raise CheckpointError(f"checkpoint {path} is of another run: {key} {json.dumps(mine)}, but the run "
                                  f"records {json.dumps(theirs)}; not loaded")


def json_normal(value):
    return json.loads(json.dumps(value, sort_keys=True))


def read_arrays(path: Path, data: bytes, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The arrays of a checkpoint's ``.npz`` (already checksummed), with their shapes and types checked."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in ARRAYS}
    except (KeyError, ValueError, OSError, EOFError) as error:
        raise CheckpointError(f"checkpoint {path}: unreadable arrays ({error}); not loaded") from None
    for name in ("num", "den", "visits", "previous_num", "previous_den"):
        if arrays[name].shape != shape:
            raise CheckpointError(f"checkpoint {path}: {name} has shape {arrays[name].shape}, the environment "
                                  f"{shape}; not loaded")
    moments = arrays["pair_return_moments"]
    if arrays["sq"].shape[:-1] == shape and arrays["sq"].shape[-1] == 2:  # written before the clustered squares
        raise CheckpointError(f"checkpoint {path}: written by an earlier mcrl, before the clustered standard errors "
                              f"(its sq has 2 columns, not {N_SQUARES}); start the run again; not loaded")
    if arrays["sq"].shape != (*shape, N_SQUARES) or moments.shape[1:] != (*shape, 3) \
            or len(arrays["checkpoint_episodes"]) != len(moments):
        raise CheckpointError(f"checkpoint {path}: sq {arrays['sq'].shape} or pair_return_moments {moments.shape} "
                              f"do not fit the environment's {shape}; not loaded")
    if arrays["visits"].dtype != np.int64 or arrays["length_histogram"].dtype != np.int64 \
            or any(arrays[n].dtype != np.float64 for n in ("num", "den", "previous_num", "previous_den", "sq",
                                                            "pair_return_moments", "curve_return",
                                                            "curve_return_variance")):
        raise CheckpointError(f"checkpoint {path}: arrays of the wrong type; not loaded")
    sums = ("num", "den", "previous_num", "previous_den", "sq")
    bad = next((name for name in sums if not np.isfinite(arrays[name]).all()), None)
    bad = bad or next((name for name in ("den", "previous_den", "visits", "length_histogram")
                       if (arrays[name] < 0).any()), None)
    if bad is not None:  # a checksum recomputed over edited arrays: the run would go on from numbers no run makes
        raise CheckpointError(f"checkpoint {path}: {bad} holds values no run makes (not finite, or counts and "
                              "weights below 0); not loaded")
    return arrays
