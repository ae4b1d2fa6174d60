"""Run records of control runs: a folder holding everything about a run, and resuming a run from it.

Layout of a run folder (docs/run-records.md)::

    config.json          the configuration (every hyperparameter, seed, streams, round size, versions, start time)
    metrics.parquet      one row per round (written at the end; meanwhile rows go to metrics/ in parts)
    result.npz           q, q_standard_error, visits, policy probabilities, valid_pairs (when the env has a model),
                         length_histogram, max_length, pair_return_moments, checkpoint_episodes
    diagnostics.json     the convergence report (mcrl.diagnostics._convergence)
    figures/             the control figures (written by the CLI, or :func:`write_run_figures`)
    checkpoint-*.json/.npz  the last two checkpoints (mcrl.runs._checkpoints)
    run.lock             the lock of the process writing the folder (:func:`run_lock`), with its pid

:func:`record_new_run` starts a recorded run, :func:`resume_control` continues one from its newest checkpoint
(or from the start when it has none) and ends with bit-identical tables to a run never interrupted. Both hold the
folder's lock for the whole run: a second process writing the same folder is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import io
import json
import math
import os
import platform
import shutil
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._core.checks import MAX_COUNT, check_positive_int, is_int
from mcrl._core.errors import McrlInputError
from mcrl._core.files import (
    RepeatedKeyError,
    fsync_directory,
    parsed_json,
    remove_leftovers,
    write_atomically,
    write_bytes_atomically,
    write_json_atomically,
)
from mcrl._core.invocation import command_line
from mcrl._core.rng import DEFAULT_STREAMS
from mcrl._core.threads import default_threads
from mcrl.control._rounds import (
    ControlConfig,
    RoundHook,
    RoundMetrics,
    RunState,
    check_threads,
    continue_control,
    control_result,
    tables_result,
)
from mcrl.control._tabular import METHODS as CONTROL_METHODS
from mcrl.control._tabular import ControlResult
from mcrl.runs._checkpoints import checkpoints, load_checkpoint, save_checkpoint
from mcrl.runs._tensorboard import TensorBoardWriter

KIND = "mcrl-control-run"
CONFIG, METRICS, RESULT, DIAGNOSTICS, FIGURES, METRIC_PARTS, LOCK = (
    "config.json", "metrics.parquet", "result.npz", "diagnostics.json", "figures", "metrics", "run.lock")
METRIC_COLUMNS = ("round", "episodes", "seconds", "mean_return", "return_variance", "mean_length", "n_truncated",
                  "epsilon")
ROWS_PER_PART = 64
"""Rounds of metrics held in memory before they are written out as a part (also written at every checkpoint)."""


# ------------------------------------------------------------------------------------------------ configuration


def versions() -> dict[str, str]:
    import gymnasium
    import numba

    from mcrl._core.version import __version__

    return {"mcrl": __version__, "numpy": np.__version__, "numba": numba.__version__,
            "python": platform.python_version(), "gymnasium": gymnasium.__version__}


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")




def recorded_config(config: ControlConfig, *, checkpoint_every: int | None, threads: int, command: str | None,
                    tensorboard: bool = False) -> dict[str, Any]:
    """The document of ``config.json``."""
    return {"kind": KIND, "command": command or command_line(), **config.to_dict(),
            "checkpoint_every": checkpoint_every, "threads": threads, "tensorboard": bool(tensorboard),
            "versions": versions(), "started": now(), "resumed": []}


def read_recorded_config(run_dir: Path) -> dict[str, Any]:
    """``config.json`` of a run folder; McrlInputError if it is missing or not an mcrl control run's."""
    path = Path(run_dir) / CONFIG
    if not path.exists():
        if Path(run_dir).is_dir():
            check_not_locked(Path(run_dir))  # a run starting there has not written it yet
        raise McrlInputError(f"{run_dir} is not a run folder: it has no {CONFIG}")
    document = config_document(path)
    if document.get("kind") != KIND:
        raise McrlInputError(f"{path}: not the record of an mcrl control run")
    return document


def config_document(path: Path, what: str = "the run configuration") -> dict[str, Any]:
    """The JSON object of a run's ``config.json`` (or another of its JSON files, ``what``); McrlInputError saying
    why there is none."""
    try:
        document = parsed_json(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise McrlInputError(f"{path}: cannot read it ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise McrlInputError(f"{path}: not valid JSON (the file is not UTF-8 text)") from None
    except (json.JSONDecodeError, RepeatedKeyError) as error:
        raise McrlInputError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(document, dict):
        raise McrlInputError(f"{path}: {what} must be a JSON object")
    return document


def recorded_warnings(path: Path) -> list[str]:
    """The ``warnings`` of a run's ``diagnostics.json`` (none if the file is absent); McrlInputError for a file
    that is not the diagnostics' JSON object with a list of strings there."""
    if not path.exists():
        return []
    warnings = config_document(path, "the run's diagnostics").get("warnings", [])
    if not isinstance(warnings, list) or not all(isinstance(line, str) for line in warnings):
        raise McrlInputError(f"{path}: 'warnings' must be a list of strings (the diagnostics' own warnings); "
                             "mcrl diagnose DIR writes them again")
    return warnings


def config_from_record(path: Path, recorded: dict[str, Any]) -> ControlConfig:
    """The :class:`ControlConfig` of a run's ``config.json`` (at ``path``), every field's type and range checked:
    McrlInputError ``PATH: field 'NAME' must be ..., got VALUE`` naming the first wrong field."""
    check_recorded_fields(path, recorded)
    try:
        return ControlConfig.from_dict(recorded)
    except McrlInputError as error:  # the schedule's own checks (its fields' types are checked above)
        raise McrlInputError(f"{path}: field 'schedule': {error}") from None


def is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


RECORDED_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "env_id": ("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "env_options": ("a JSON object", lambda v: isinstance(v, dict)),
    "method": (f"one of {', '.join(CONTROL_METHODS)}", lambda v: v in CONTROL_METHODS),
    "n_episodes": (f"an integer in [1, {MAX_COUNT:.0e}]", lambda v: is_int(v) and 1 <= v <= MAX_COUNT),
    "seed": ("an integer >= 0", lambda v: is_int(v) and v >= 0),
    "gamma": ("a number in [0, 1]", lambda v: is_number(v) and 0 <= v <= 1),
    "schedule": ("an object with kind, epsilon, scale and floor",
                 lambda v: isinstance(v, dict) and set(v) == {"kind", "epsilon", "scale", "floor"}
                 and isinstance(v["kind"], str) and all(is_number(v[k]) for k in ("epsilon", "scale", "floor"))),
    "max_steps": ("an integer >= 1", lambda v: is_int(v) and v >= 1),
    "backend": ("compiled or gymnasium", lambda v: v in ("compiled", "gymnasium")),
    "n_streams": ("an integer >= 1", lambda v: is_int(v) and v >= 1),
    "round_size": ("an integer >= 1", lambda v: is_int(v) and v >= 1),
}
"""The fields of ``config.json`` a run's result depends on: what each must be, and the check."""
OPTIONAL_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "checkpoint_every": ("null or an integer >= 1", lambda v: v is None or (is_int(v) and v >= 1)),
    "tensorboard": ("true or false", lambda v: isinstance(v, bool)),
    "resumed": ("a list", lambda v: isinstance(v, list)),
    "threads": ("an integer >= 1", lambda v: is_int(v) and v >= 1),
}


def check_recorded_fields(path: Path, recorded: dict[str, Any]) -> None:
    """McrlInputError naming ``path`` and the first field of ``config.json`` that is missing or wrong."""
    for name, (expected, valid) in RECORDED_FIELDS.items():
        if name not in recorded:
            raise McrlInputError(f"{path}: field {name!r} is missing")
        if not valid(recorded[name]):
            raise McrlInputError(f"{path}: field {name!r} must be {expected}, got {shown(recorded[name])}")
    for name, (expected, valid) in OPTIONAL_FIELDS.items():
        if name in recorded and not valid(recorded[name]):
            raise McrlInputError(f"{path}: field {name!r} must be {expected}, got {shown(recorded[name])}")


def shown(value) -> str:
    """A recorded value as JSON, shortened to 60 characters."""
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def seeded(config: ControlConfig) -> ControlConfig:
    """``config`` with its seed as a plain int (a seed of None became the int of its OS entropy in
    :func:`~mcrl.control._rounds.control_seed`, so a resume draws the same); a SeedSequence cannot be recorded."""
    if isinstance(config.seed, bool) or not isinstance(config.seed, int | np.integer):
        raise McrlInputError(f"a recorded run needs an integer seed (or None), got {config.seed!r}")
    return dataclasses.replace(config, seed=int(config.seed))


def check_checkpoint_every(checkpoint_every: int | None, config: ControlConfig) -> int | None:
    if checkpoint_every is None:
        return None
    checkpoint_every = check_positive_int(checkpoint_every, "checkpoint_every")
    if config.backend != "compiled":
        raise McrlInputError("checkpoints need the compiled backend: a Gymnasium env's own random state is not "
                             "saved, so a resumed run would not repeat the episodes")
    return int(checkpoint_every)


# ------------------------------------------------------------------------------------------------ the lock


_HELD: dict[str, list] = {}
"""The run folders' locks this process holds: the lock file's real path -> [descriptor, depth, thread id]."""
_HELD_GUARD = threading.Lock()


def busy_error(run_dir: Path, pid: int | None) -> McrlInputError:
    """The refusal of a second writer of ``run_dir``, naming the holder's ``pid`` when it is known."""
    return McrlInputError(f"run folder {run_dir} is being written by another process "
                          f"(pid {'unknown' if pid is None else pid}); wait for it or use another --run-dir")


def recorded_pid(fd: int, attempts: int = 20) -> int | None:
    """The pid in the lock file open as ``fd``, or None when it holds none (the holder writes it right after it
    takes the lock, so an empty file is read again a few times, 5 ms apart)."""
    for attempt in range(attempts):
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        if text.isdigit():
            return int(text)
        if attempt + 1 < attempts:
            time.sleep(0.005)
    return None


def held_here(path: Path) -> bool:
    """Whether this process holds the lock file ``path``; McrlInputError when another thread of it does."""
    key = os.path.realpath(path)
    with _HELD_GUARD:
        held = _HELD.get(key)
    if held is not None and held[2] != threading.get_ident():
        raise busy_error(path.parent, os.getpid())
    return held is not None


def check_not_locked(run_dir: Path) -> None:
    """McrlInputError (:func:`busy_error`) when another process holds the lock of ``run_dir``; creates nothing."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): runs are not locked
        return
    path = Path(run_dir) / LOCK
    if held_here(path):
        return
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:  # no lock file: no writer
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise busy_error(Path(run_dir), recorded_pid(fd)) from None
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def run_lock(run_dir) -> Iterator[None]:
    """Hold the lock of the run folder ``run_dir`` (which must exist) while the block runs.

    The lock is ``fcntl.flock`` (exclusive, non-blocking) on ``run_dir/run.lock``, which then holds this process's
    pid: McrlInputError :func:`busy_error` when another process (or another thread of this one) holds it. The
    kernel releases a flock with the last descriptor of its file, so the lock ends with the block or with the
    process, also on SIGKILL; a crash leaves the file but no lock. The file stays (deleting it would let a third
    process lock a new file while a second still holds the old one). Re-entrant in one thread. Without fcntl
    (Windows) nothing is locked.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    run_dir = Path(run_dir)
    path = run_dir / LOCK
    key = os.path.realpath(path)
    if held_here(path):
        with _HELD_GUARD:
            _HELD[key][1] += 1
        try:
            yield
        finally:
            with _HELD_GUARD:
                _HELD[key][1] -= 1
        return
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise McrlInputError(f"run folder {run_dir}: cannot create its lock file {LOCK} "
                             f"({error.strerror or error})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise busy_error(run_dir, recorded_pid(fd)) from None
        pid = f"{os.getpid()}\n".encode()
        if os.pread(fd, 64, 0) != pid:  # unchanged when this process took it last: resuming an ended run
            os.ftruncate(fd, 0)
            os.pwrite(fd, pid, 0)
        with _HELD_GUARD:
            _HELD[key] = [fd, 1, threading.get_ident()]
        try:
            yield
        finally:
            with _HELD_GUARD:
                del _HELD[key]
    finally:
        os.close(fd)  # releases the flock


@contextlib.contextmanager
def new_run_folder(run_dir, hint: str = "choose a new folder") -> Iterator[Path]:
    """``run_dir`` checked (:func:`check_new_run_folder`), made and locked (:func:`run_lock`) while the block
    runs. When the block raises before anything but the lock file is in the folder, the lock file and the folders
    made here are removed again: a refused run leaves nothing behind."""
    run_dir = Path(run_dir)
    check_new_run_folder(run_dir, hint)
    made = [folder for folder in (run_dir, *run_dir.parents) if not folder.exists()]
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise McrlInputError(f"run folder {run_dir}: {error.strerror or error}") from None
    try:
        with run_lock(run_dir):
            check_new_run_folder(run_dir, hint)  # again, under the lock: another run may have started meanwhile
            try:
                yield run_dir
            except BaseException:
                if not folder_files(run_dir, ignore=(LOCK,)):
                    (run_dir / LOCK).unlink(missing_ok=True)
                raise
    except BaseException:
        for folder in made:  # the innermost first
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty
        raise


def folder_files(folder: Path, ignore: tuple[str, ...] = ()) -> list[str]:
    """The files under ``folder`` (paths relative to it, sorted), but those named in ``ignore`` at its top."""
    return sorted(str(entry.relative_to(folder)) for entry in folder.rglob("*")
                  if not entry.is_dir() and str(entry.relative_to(folder)) not in ignore)


# ------------------------------------------------------------------------------------------------ recording


def check_new_run_folder(run_dir: Path, hint: str = "choose a new folder") -> None:
    """McrlInputError unless ``run_dir`` is missing or holds no file (empty folders, such as a ``--plot`` folder
    made inside it, are fine, and so is the lock file of a run that wrote nothing): a record never writes beside,
    or moves, files it did not make. A folder another process is writing is refused first (:func:`busy_error`)."""
    run_dir = Path(run_dir)
    if run_dir.is_dir():
        check_not_locked(run_dir)
    if (run_dir / CONFIG).exists():
        raise McrlInputError(f"{run_dir} already holds a run ({CONFIG}); {hint}")
    if run_dir.exists() and not run_dir.is_dir():
        raise McrlInputError(f"run folder {run_dir} is a file; choose a new folder")
    if run_dir.is_dir():
        held = folder_files(run_dir, ignore=(LOCK,))
        if held:
            shown = ", ".join(held[:3]) + (f" and {len(held) - 3} more" if len(held) > 3 else "")
            raise McrlInputError(f"run folder {run_dir} is not empty (it holds {shown}); a run is recorded in a new "
                                 "or empty folder")
        check_write_targets(run_dir, {}, then="run again")  # an empty folder where a file goes (figures/x.png/)


def record_new_run(env, config: ControlConfig, run_dir, *, checkpoint_every: int | None = None,
                   threads: int | None = None, progress: Callable[[int], None] | None = None,
                   on_round: RoundHook | None = None, command: str | None = None,
                   tensorboard: bool = False) -> ControlResult:
    """Run ``config`` from the start, recording it in the new folder ``run_dir`` (see the module docstring) under
    the folder's lock (:func:`new_run_folder`); with ``tensorboard``, also TensorBoard event files of the per-round
    metrics. The run's result."""
    run_dir = Path(run_dir)
    config = seeded(config)
    checkpoint_every = check_checkpoint_every(checkpoint_every, config)
    threads = check_threads(threads)
    hint = f"continue it with --resume {run_dir} or choose a new folder"
    check_new_run_folder(run_dir, hint)
    try:
        json.dumps(config.env_options, allow_nan=False)
    except (TypeError, ValueError):
        raise McrlInputError(f"a recorded run needs JSON-able env options, got {config.env_options!r}") from None
    threads = 1 if config.backend != "compiled" else default_threads() if threads is None else threads
    with new_run_folder(run_dir, hint):
        write_json_atomically(run_dir / CONFIG, recorded_config(config, checkpoint_every=checkpoint_every,
                                                                threads=threads, command=command,
                                                                tensorboard=tensorboard))
        recorder = RunRecorder(run_dir, env, config, checkpoint_every, next_round=0, tensorboard=tensorboard)
        result = continue_control(env, config, None, threads=threads, progress=progress,
                                  on_round=recorder.hook(on_round))
        recorder.finish(result)
    return result


class RunRecorder:
    """Writes a run's metrics and checkpoints round by round, and its final files at the end."""

    def __init__(self, run_dir: Path, env, config: ControlConfig, checkpoint_every: int | None, next_round: int,
                 episodes_checkpointed: int = 0, tensorboard: bool = False) -> None:
        self.run_dir, self.env, self.config, self.every = run_dir, env, config, checkpoint_every
        self.metrics = MetricsLog(run_dir, next_round)
        self.events = TensorBoardWriter(run_dir) if tensorboard else None
        self.episodes_checkpointed = episodes_checkpointed
        self.state: RunState | None = None

    def hook(self, then: RoundHook | None) -> RoundHook:
        def on_round(metrics: RoundMetrics, state: RunState) -> None:
            self.on_round(metrics, state)
            if then is not None:
                then(metrics, state)

        return on_round

    def on_round(self, metrics: RoundMetrics, state: RunState) -> None:
        self.state = state
        self.metrics.append(metrics)
        if self.events is not None:
            self.events.write(metrics)
        if self.every is not None and state.n_episodes_done // self.every > self.episodes_checkpointed // self.every:
            self.checkpoint(state)

    def checkpoint(self, state: RunState) -> None:
        try:
            self.metrics.flush()  # rows up to this boundary are on disk before the checkpoint that covers them
            save_checkpoint(self.run_dir, state, self.config)
        except OSError as error:  # disk full, folder removed, ...: the previous checkpoints are intact
            raise McrlInputError(f"run folder {self.run_dir}: cannot write the checkpoint after "
                                 f"{state.n_episodes_done:,} episodes ({error.strerror or error})") from None
        self.episodes_checkpointed = state.n_episodes_done

    def finish(self, result: ControlResult) -> list[str]:
        """The final checkpoint (unless the last round wrote one), metrics.parquet, result.npz, diagnostics.json;
        the diagnostics' warnings."""
        if self.state is not None and self.config.backend == "compiled" \
                and self.episodes_checkpointed != self.state.n_episodes_done:
            self.checkpoint(self.state)
        self.metrics.finish()
        if self.events is not None:
            self.events.close()
        return write_final_files(self.run_dir, self.env, self.config, result)


def write_final_files(run_dir: Path, env, config: ControlConfig, result: ControlResult) -> list[str]:
    pairs = valid_pairs(env, config.method)
    write_result(run_dir / RESULT, result, pairs)
    return write_diagnostics(run_dir / DIAGNOSTICS, result, config.max_steps, pairs)


def final_files_hold(run_dir: Path, result: ControlResult) -> bool:
    """Whether ``diagnostics.json`` is there and ``result.npz`` holds ``result``'s tables, bit for bit (a run
    killed between its final files, or while it extended an ended run, left them missing or of fewer episodes)."""
    if not (run_dir / DIAGNOSTICS).is_file():
        return False
    try:
        with np.load(run_dir / RESULT, allow_pickle=False) as npz:
            return "q" in npz.files and "visits" in npz.files and np.array_equal(npz["visits"], result.visits) \
                and np.array_equal(npz["q"], result.q, equal_nan=True)  # NaN: pairs never updated
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return False


def valid_pairs(env, method: str) -> np.ndarray | None:
    """bool ``[n_obs, n_actions]``: the pairs a run can try, every action in the observations some policy reaches
    from where ``method`` starts episodes (the exploring-start states for ``es``, else the start distribution);
    None without a model."""
    if env.model is None:
        return None
    model = env.model
    if method == "es":
        sources = np.zeros(model.n_states, bool)
        sources[model.es_states] = True
    else:
        sources = model.initial_probs > 0
    pairs = np.zeros((env.state_space.n, env.n_actions), bool)
    pairs[np.unique(model.observation_index[model.reachable(sources)])] = True
    return pairs


def write_result(path: Path, result: ControlResult, pairs: np.ndarray | None) -> Path:
    """``result.npz``: the tables, the episode-length histogram and the per-pair return moments over time."""
    arrays = {"q": result.q, "visits": result.visits, "policy": result.policy.probs}
    extras = {"q_standard_error": result.q_standard_error, "length_histogram": result.length_histogram,
              "pair_return_moments": result.pair_return_moments, "checkpoint_episodes": result.checkpoint_episodes}
    arrays |= {name: value for name, value in extras.items() if value is not None}
    if result.max_length is not None:
        arrays["max_length"] = np.int64(result.max_length)
    if pairs is not None:
        arrays["valid_pairs"] = pairs
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return write_bytes_atomically(path, buffer.getvalue())


def write_diagnostics(path: Path, result: ControlResult, max_steps: int, pairs: np.ndarray | None) -> list[str]:
    """``diagnostics.json`` from :func:`mcrl.diagnostics._convergence.control_diagnostics`; its warnings."""
    from mcrl.diagnostics._convergence import control_diagnostics

    report = control_diagnostics(result, max_steps=max_steps, valid_pairs=pairs)
    write_json_atomically(path, report.to_dict())
    return [str(w) for w in report.warnings]


def write_run_figures(run_dir, env, result: ControlResult, exact=None) -> list[Path]:
    """The control figures (:func:`mcrl.plots._results.write_control_figures`) in ``run_dir/figures``.

    Args:
        run_dir: the run folder, a str or Path.
        env: the run's :class:`~mcrl.envs.Environment`.
        result: its :class:`~mcrl.ControlResult`.
        exact: None, or the env's exact solution (marks the optimal actions where a figure shows them).

    Returns:
        The paths written.
    """
    from mcrl.plots._results import write_control_figures

    figures = Path(run_dir) / FIGURES
    with replaced_folder(figures) as drafts:
        written = write_control_figures(env, result, drafts, exact=exact)
    return [figures / Path(p).name for p in written]


@contextlib.contextmanager
def replaced_folder(folder: Path) -> Iterator[Path]:
    """A fresh draft folder beside ``folder`` that replaces it when the block ends: a process killed while
    drawing leaves the old figures (or none), never some old and some new or a truncated one."""
    draft = folder.with_name(f"{folder.name}.draft")
    shutil.rmtree(draft, ignore_errors=True)
    draft.mkdir()
    try:
        yield draft
    except BaseException:
        shutil.rmtree(draft, ignore_errors=True)
        raise
    old = folder.with_name(f"{folder.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        os.replace(folder, old)
    os.replace(draft, folder)
    shutil.rmtree(old, ignore_errors=True)
    fsync_directory(folder.parent)


class MetricsLog:
    """Per-round metrics on disk in parts (``metrics/rounds-FIRST-LAST.parquet``), merged into metrics.parquet at
    the end; at most :data:`ROWS_PER_PART` rows in memory.

    Opening it for a run resumed at round ``next_round`` drops rows of rounds ``>= next_round`` (written after
    the checkpoint, they are played again).
    """

    def __init__(self, run_dir: Path, next_round: int) -> None:
        self.parts = Path(run_dir) / METRIC_PARTS
        self.merged = Path(run_dir) / METRICS
        self.rows: list[RoundMetrics] = []
        self.parts.mkdir(exist_ok=True)
        if self.merged.exists():  # an ended run extended: its merged rows become the first part
            for part in self.parts.glob("*.parquet"):
                part.unlink()
            self.merged.replace(self.parts / "rounds-0000000-merged.parquet")
        for part in sorted(self.parts.glob("*.parquet")):
            self.drop_rounds_from(part, next_round)

    @staticmethod
    def drop_rounds_from(part: Path, next_round: int) -> None:
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        table = pq.read_table(part)
        if len(table) == 0 or pc.max(table["round"]).as_py() < next_round:
            return
        kept = table.filter(pc.less(table["round"], next_round))
        if len(kept) == 0:
            part.unlink()
            return
        write_atomically(part, lambda f: pq.write_table(kept, f))

    def append(self, metrics: RoundMetrics) -> None:
        self.rows.append(metrics)
        if len(self.rows) >= ROWS_PER_PART:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        import pyarrow.parquet as pq

        table = metrics_table(self.rows)
        name = f"rounds-{self.rows[0].round:07d}-{self.rows[-1].round:07d}.parquet"
        write_atomically(self.parts / name, lambda f: pq.write_table(table, f))
        self.rows = []

    def finish(self) -> Path:
        """Merge the parts, in round order and one at a time, into metrics.parquet; remove the parts."""
        import pyarrow.parquet as pq

        self.flush()
        parts = sorted(self.parts.glob("*.parquet"))  # names start with the zero-padded first round

        def merge(f) -> None:
            with pq.ParquetWriter(f, metrics_table([]).schema) as writer:
                for part in parts:
                    writer.write_table(pq.read_table(part))

        write_atomically(self.merged, merge)
        shutil.rmtree(self.parts, ignore_errors=True)
        fsync_directory(self.merged.parent)
        return self.merged


def metrics_table(rows: list[RoundMetrics]):
    import pyarrow as pa

    types = {"round": pa.int64(), "episodes": pa.int64(), "n_truncated": pa.int64()}
    return pa.table({name: pa.array([getattr(r, name) for r in rows], types.get(name, pa.float64()))
                     for name in METRIC_COLUMNS})


# ------------------------------------------------------------------------------------------------ resuming


@dataclass
class ResumePlan:
    """A recorded run about to be continued: its env, configuration (with the episodes to reach) and state, or
    for a run that ended without a checkpoint (the Gymnasium backend) its recorded result."""

    run_dir: Path
    env: Any
    config: ControlConfig
    recorded: dict[str, Any]
    state: RunState | None
    checkpoint: Path | None
    ended: ControlResult | None = None

    @property
    def episodes_done(self) -> int:
        if self.ended is not None:
            return self.ended.n_episodes
        return 0 if self.state is None else self.state.n_episodes_done

    @property
    def finished(self) -> bool:
        return self.episodes_done == self.config.n_episodes


def plan_resume(run_dir, n_episodes: int | None = None) -> ResumePlan:
    """Read a run folder and its newest checkpoint (checked whole, see :func:`mcrl.runs._checkpoints.load_checkpoint`),
    holding the folder's lock (:func:`run_lock`; hold it across this and :func:`run_resume`, as
    :func:`resume_control` does, so that no other process starts writing the folder in between).

    ``n_episodes`` (default: the recorded number) may extend the run when the extended run's rounds begin with
    the rounds done, i.e. when the result equals a run of ``n_episodes`` with the recorded round size. A run of
    the Gymnasium backend has no checkpoints: once it ended, its plan holds the recorded result
    (:func:`recorded_result`); before, it cannot be resumed.
    """
    run_dir = Path(run_dir)
    recorded = read_recorded_config(run_dir)
    config = config_from_record(run_dir / CONFIG, recorded)
    with run_lock(run_dir):
        if config.backend != "compiled":
            return ended_run_plan(run_dir, recorded, config, n_episodes)
        env = recorded_environment(run_dir / CONFIG, config.env_id, config.env_options, backend=config.backend)
        check_write_targets(run_dir, recorded)
        remove_leftovers(run_dir)
        manifests = checkpoints(run_dir)
        state = None
        if manifests:
            state = load_checkpoint(manifests[-1], recorded, (env.state_space.n, env.n_actions))
        check_metrics_on_disk(run_dir, 0 if state is None else state.next_round)
        target = config.n_episodes if n_episodes is None else check_positive_int(n_episodes, "episodes")
        if target < config.n_episodes:
            raise McrlInputError(f"--episodes {target:,} is fewer than the {config.n_episodes:,} episodes {run_dir} "
                                 "records; a run can be extended, not shortened")
        extended = dataclasses.replace(config, n_episodes=target)
        if state is not None:
            check_same_rounds(manifests[-1], config, extended, state)
        return ResumePlan(run_dir, env, extended, recorded, state, manifests[-1] if manifests else None)


def ended_run_plan(run_dir: Path, recorded: dict[str, Any], config: ControlConfig,
                   n_episodes: int | None) -> ResumePlan:
    """The plan of a run without checkpoints (its backend's environments keep a random state that is not saved):
    its recorded result when it ended; McrlInputError when it did not, or when ``n_episodes`` would extend it."""
    reason = (f"the run used the {config.backend} backend, whose environments' random state is not "
              "checkpointed")
    if not (run_dir / RESULT).is_file() or not (run_dir / METRICS).is_file():
        raise McrlInputError(f"{run_dir}: {reason}, so a run that did not end cannot be resumed; start it again in "
                             "a new folder")
    target = config.n_episodes if n_episodes is None else check_positive_int(n_episodes, "episodes")
    if target != config.n_episodes:
        raise McrlInputError(f"--episodes {target:,}: {run_dir} records {config.n_episodes:,} episodes and {reason}, "
                             "so it cannot be extended or shortened")
    env = recorded_environment(run_dir / CONFIG, config.env_id, config.env_options, backend=config.backend)
    check_write_targets(run_dir, recorded)
    check_metrics_on_disk(run_dir, len(config.rounds()))
    return ResumePlan(run_dir, env, config, recorded, None, None, ended=recorded_result(run_dir, env, config))


def recorded_result(run_dir: Path, env, config: ControlConfig) -> ControlResult:
    """The :class:`ControlResult` an ended run returned, from its ``result.npz`` (the tables) and
    ``metrics.parquet`` (the learning curve, the counters: ``n_steps`` is the sum of each round's mean length times
    its episodes, exact in float64, and ``seconds`` the last round's); McrlInputError naming the file when either
    does not fit ``env``."""
    path = run_dir / RESULT
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise McrlInputError(f"{path}: cannot read the run's result, the file is corrupted or truncated "
                             f"({error})") from None
    shape = (env.state_space.n, env.n_actions)
    for name in ("q", "visits"):
        if name not in arrays or arrays[name].shape != shape:
            raise McrlInputError(f"{path}: no {name} array of the environment's shape {shape}")
    rows = read_metrics_file(run_dir / METRICS).sort_by("round").to_pydict()
    n = len(rows["round"])
    if n == 0 or rows["episodes"][-1] != config.n_episodes:
        raise McrlInputError(f"{run_dir / METRICS}: its rounds do not reach the {config.n_episodes:,} episodes "
                             f"{run_dir / CONFIG} records")
    played = np.diff([0, *rows["episodes"]])
    n_steps = sum(round(length * count) for length, count in zip(rows["mean_length"], played, strict=True))
    moments = (arrays.get("pair_return_moments"), arrays.get("checkpoint_episodes"))
    return tables_result(env, config, arrays["q"], arrays["visits"], rows["episodes"], rows["mean_return"],
                         rows["return_variance"], n_episodes=config.n_episodes, n_steps=int(n_steps),
                         n_truncated=int(sum(rows["n_truncated"])), seconds=float(rows["seconds"][-1]),
                         length_histogram=arrays.get("length_histogram"),
                         max_length=int(arrays["max_length"]) if "max_length" in arrays else None,
                         moments=moments, q_standard_error=arrays.get("q_standard_error"))


def recorded_environment(path: Path, env_id: str, options: dict[str, Any], **make_options):
    """The environment a run's ``config.json`` (at ``path``) records; McrlInputError naming the file's fields when
    it cannot be made here."""
    from mcrl.envs._registry import make

    try:
        return make(env_id, **make_options, **options)
    except McrlInputError as error:
        raise McrlInputError(f"{path}: fields 'env_id', 'env_options': {error}") from None


def check_write_targets(run_dir: Path, recorded: dict[str, Any], then: str = "resume again") -> None:
    """McrlInputError, before a resumed run plays a round, when a path the run writes to is taken by the wrong
    kind of entry (a folder where a file goes, a file where a folder goes): found now, not after the run."""
    files = [CONFIG, METRICS, RESULT, DIAGNOSTICS]
    folders = [METRIC_PARTS, FIGURES] + (["tensorboard"] if recorded.get("tensorboard") else [])
    for name in files:
        path = run_dir / name
        if path.exists() and not path.is_file():
            raise McrlInputError(f"{path}: a folder where the run writes its file {name}; move it away and {then}")
    for name in folders:
        path = run_dir / name
        if path.exists() and not path.is_dir():
            raise McrlInputError(f"{path}: a file where the run writes its folder {name}/; move it away and {then}")
    figures = run_dir / FIGURES
    if figures.is_dir():
        for path in sorted(figures.glob("*.png")):
            if not path.is_file():
                raise McrlInputError(f"{path}: a folder where the run writes a figure; move it away and {then}")


def read_metrics_file(path: Path):
    """The table of a metrics file (``metrics.parquet`` or a part), McrlInputError naming it unless it reads
    whole with the columns and types of :func:`metrics_table`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException, ValueError) as error:
        raise McrlInputError(f"{path}: cannot read the run's metrics, the file is corrupted or truncated "
                             f"({str(error).splitlines()[0] if str(error) else type(error).__name__})") from None
    if not table.schema.equals(metrics_table([]).schema, check_metadata=False):
        raise McrlInputError(f"{path}: not the run's metrics: columns {', '.join(table.schema.names)} of types "
                             f"{', '.join(str(t) for t in table.schema.types)}, expected "
                             f"{', '.join(METRIC_COLUMNS)} (int64 round, episodes, n_truncated; float64 the rest)")
    return table


def check_metrics_on_disk(run_dir: Path, next_round: int) -> None:
    """McrlInputError unless the metrics on disk (``metrics.parquet`` when present, else the parts in
    ``metrics/``) are readable and hold each round ``0..next_round - 1`` once: a resumed run's metrics never
    silently lack a round."""
    merged = run_dir / METRICS
    sources = [merged] if merged.is_file() else sorted((run_dir / METRIC_PARTS).glob("*.parquet")) \
        if (run_dir / METRIC_PARTS).is_dir() else []
    for path in sources:
        if not path.is_file():
            raise McrlInputError(f"{path}: a folder where the run keeps a metrics file; move it away and resume "
                                 "again")
    counts = np.zeros(next_round, np.int64)
    for path in sources:
        rounds = read_metrics_file(path).column("round").to_numpy()
        rounds = rounds[(rounds >= 0) & (rounds < next_round)]
        np.add.at(counts, rounds, 1)
    where = merged if merged.is_file() else run_dir / METRIC_PARTS
    for problem, rounds in (("no row", np.flatnonzero(counts == 0)), ("more than one row",
                                                                       np.flatnonzero(counts > 1))):
        if len(rounds):
            listed = ", ".join(map(str, rounds[:10])) + (f" and {len(rounds) - 10} more" if len(rounds) > 10 else "")
            raise McrlInputError(f"{where}: {problem} for round{'s' if len(rounds) > 1 else ''} {listed} (the "
                                 f"checkpoint covers rounds 0 to {next_round - 1}, one row each); not resumed, as "
                                 "its metrics.parquet would silently lack or repeat rounds")


def check_same_rounds(path: Path, recorded: ControlConfig, extended: ControlConfig, state: RunState) -> None:
    """McrlInputError unless the rounds done are the first rounds of both the recorded and the extended run."""
    done = recorded.rounds()[:state.next_round]
    if sum(sum(counts) for counts, _ in done) != state.n_episodes_done:
        raise McrlInputError(f"checkpoint {path}: {state.n_episodes_done:,} episodes in {state.next_round} rounds do "
                             "not fit the run's round plan; not loaded")
    if extended.rounds()[:state.next_round] != done:
        raise McrlInputError(
            f"cannot extend {path.parent} to {extended.n_episodes:,} episodes deterministically: its last round "
            f"held {sum(done[-1][0]):,} episodes, not a full round of {recorded.n_streams} x {recorded.round_size:,}, "
            "so a run never interrupted would have split the episodes differently")


def run_resume(plan: ResumePlan, *, threads: int | None = None, progress: Callable[[int], None] | None = None,
               on_round: RoundHook | None = None, command: str | None = None) -> ControlResult:
    """Continue the run of ``plan`` to its end, holding the folder's lock (:func:`run_lock`); the run's result. A
    run already ended returns its result and changes nothing."""
    threads = check_threads(threads)
    with run_lock(plan.run_dir):
        return continue_resumed(plan, threads, progress, on_round, command)


def continue_resumed(plan: ResumePlan, threads: int | None, progress: Callable[[int], None] | None,
                     on_round: RoundHook | None, command: str | None) -> ControlResult:
    """:func:`run_resume` once the lock is held."""
    run_dir, config, state = plan.run_dir, plan.config, plan.state
    if plan.ended is not None:
        return plan.ended
    if plan.finished:
        result = control_result(plan.env, config, state)
        if not (run_dir / METRICS).exists():  # killed while finishing
            MetricsLog(run_dir, state.next_round).finish()
        if not final_files_hold(run_dir, result):  # killed while finishing, or while extending an ended run
            write_final_files(run_dir, plan.env, config, result)
        return result
    for name in (RESULT, DIAGNOSTICS):  # an ended run's, now extended: gone until the extension ends
        (run_dir / name).unlink(missing_ok=True)
    recorded = dict(plan.recorded)
    recorded["n_episodes"] = config.n_episodes
    recorded["resumed"] = [*recorded.get("resumed", []), {"time": now(), "command": command or command_line(),
                                                          "from_episodes": plan.episodes_done}]
    write_json_atomically(run_dir / CONFIG, recorded)
    threads = default_threads() if threads is None else threads
    recorder = RunRecorder(run_dir, plan.env, config, recorded.get("checkpoint_every"),
                           next_round=0 if state is None else state.next_round,
                           episodes_checkpointed=plan.episodes_done, tensorboard=bool(recorded.get("tensorboard")))
    result = continue_control(plan.env, config, state, threads=threads, progress=progress,
                              on_round=recorder.hook(on_round))
    recorder.finish(result)
    return result


def resume_control(run_dir, *, n_episodes: int | None = None, threads: int | None = None,
                   progress: Callable[[int], None] | None = None) -> ControlResult:
    """Continue the recorded control run in ``run_dir`` from its newest checkpoint to its end (or to
    ``n_episodes``, extending it), holding the folder's lock throughout; its :class:`~mcrl.ControlResult`, with
    ``q`` bit-identical to a run never interrupted. A run that ended is returned as it is, whatever its backend.

    Args:
        run_dir: the run folder (``--run-dir``), a str or Path.
        n_episodes: None to finish the recorded run, or a larger total to extend it to.
        threads: the threads to run on, an integer >= 1, or None for the default.
        progress: None, or a callable given the number of episodes each round just finished.

    Raises:
        McrlInputError: not a run folder, a folder another process is writing, a corrupted or mismatched
            checkpoint (never loaded), an unfinished run of the Gymnasium backend, bad ``threads``, or an
            extension that would not be deterministic.
    """
    threads = check_threads(threads)
    run_dir = Path(run_dir)
    read_recorded_config(run_dir)  # a run folder, before its lock file is made
    with run_lock(run_dir):
        return run_resume(plan_resume(run_dir, n_episodes), threads=threads, progress=progress)


# ------------------------------------------------------------------------------------------------ the CLI


# ------------------------------------------------------------------------------------------------ prediction


PREDICTION_KIND = "mcrl-prediction-run"


def check_prediction_record(run_dir, scaled: bool) -> None:
    """McrlInputError before a prediction when ``run_dir`` cannot take its record."""
    if scaled:
        raise McrlInputError("--run-dir records one run: it does not apply with --seeds, --executor or "
                             "--variance-reduction")
    check_new_run_folder(Path(run_dir))


def record_prediction(run_dir, env, policy_spec: str, policy, result, solution, *, seed: int, n_episodes: int,
                      options: dict[str, Any], warn: Callable[[str], None]) -> dict:
    """The record of a prediction run (no rounds, so no metrics or checkpoints): config.json, result.npz
    (``values``, ``standard_error``, ``visits``, ``episodes_visiting``, ``policy``), figures/ and diagnostics.json;
    the ``run_dir`` entry of the JSON document. Written under the folder's lock (:func:`new_run_folder`)."""
    run_dir = Path(run_dir)
    check_prediction_record(run_dir, False)
    with new_run_folder(run_dir):
        return write_prediction_record(run_dir, env, policy_spec, policy, result, solution, seed=seed,
                                       n_episodes=n_episodes, options=options, warn=warn)


def write_prediction_record(run_dir: Path, env, policy_spec: str, policy, result, solution, *, seed: int,
                            n_episodes: int, options: dict[str, Any], warn: Callable[[str], None]) -> dict:
    """The files of :func:`record_prediction` in the locked folder ``run_dir``; the ``run_dir`` entry."""
    from mcrl.envs._base import check_max_steps, resolve_backend
    from mcrl.plots._results import write_prediction_figures

    options = options | {"backend": resolve_backend(env, options.get("backend", "auto")),  # as a control record
                         "max_steps": check_max_steps(options.get("max_steps"), env)}
    write_json_atomically(run_dir / CONFIG, {
        "kind": PREDICTION_KIND, "command": command_line(), "env_id": env.id, "env_options": env.options,
        "policy": policy_spec, "n_episodes": n_episodes, "seed": seed, "n_streams": DEFAULT_STREAMS, **options,
        "versions": versions(),
        "started": now()})
    arrays = {"values": result.values, "standard_error": result.standard_error, "visits": result.visits,
              "episodes_visiting": result.episodes_visiting, "policy": policy.probs}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_bytes_atomically(run_dir / RESULT, buffer.getvalue())
    figures = [Path(p) for p in write_prediction_figures(env, result, run_dir / FIGURES, exact=solution)]
    from mcrl.diagnostics._convergence import prediction_diagnostics

    report = prediction_diagnostics(result, max_steps=options.get("max_steps"))
    write_json_atomically(run_dir / DIAGNOSTICS, report.to_dict())
    warnings = [str(w) for w in report.warnings]
    for line in warnings:
        warn(f"diagnostics: {line}")
    return {"path": str(run_dir), "figures": [str(p) for p in figures], "warnings": warnings}


# ------------------------------------------------------------------------------------------------ TensorBoard


