"""A run's convergence diagnostics recomputed from its records, and their figures (``mcrl diagnose RUN_DIR``).

A run directory (written by ``--run-dir``) holds ``config.json`` (the run's configuration), ``metrics.parquet``
(one row per round: ``episodes`` cumulative, ``seconds``, ``mean_return``, ``return_variance``, ``mean_length``,
``n_truncated``, ``epsilon``), ``result.npz`` (``q``, ``visits``, optionally a ``valid_pairs`` bool mask, a
``length_histogram`` with ``max_length`` (a control run's: its last bin counts the longer episodes), and the
per-pair return moments ``pair_return_moments`` with ``checkpoint_episodes``), ``diagnostics.json`` and
``figures/``. The report is recomputed from ``metrics.parquet`` and
``result.npz``, so it works on a run killed mid-way. ``config.json`` is optional here (it gives the step limit and
the title). A missing or unreadable file is one ``error:`` line naming it (exit status 2). See docs/convergence.md.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.diagnostics._convergence import (
    ConvergenceReport,
    convergence_report,
    episode_length_summary,
    length_summary_from_rounds,
    return_variance_trend,
)
from mcrl.runs._records import CONFIG, METRICS, RESULT

REQUIRED_COLUMNS = ("episodes", "mean_return")


OPTIONAL_COLUMNS = ("return_variance", "mean_length", "n_truncated")


STEP_LIMIT_KEYS = ("max_steps", "step_limit")


@dataclass(frozen=True, eq=False)
class RunRecords:
    """What ``mcrl diagnose`` reads from a run directory (columns absent from the metrics are None)."""

    config: dict[str, Any]
    columns: dict[str, np.ndarray | None]
    visits: np.ndarray
    valid_pairs: np.ndarray | None
    length_histogram: np.ndarray | None
    max_length: int | None = None
    pair_return_moments: np.ndarray | None = None
    checkpoint_episodes: np.ndarray | None = None

    @property
    def weighted(self) -> bool:
        """Whether the moments are importance-weighted (off-policy control)."""
        return self.config.get("method") == "off-policy"


def read_config(path: Path) -> dict[str, Any]:
    """The run's configuration, ``{}`` if the file is absent."""
    if not path.exists():
        return {}
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise McrlInputError(f"{path}: cannot read the run configuration ({error})") from None
    if not isinstance(config, dict):
        raise McrlInputError(f"{path}: the run configuration must be a JSON object")
    return config


def read_metrics(path: Path) -> dict[str, np.ndarray | None]:
    """The per-round columns of ``metrics.parquet`` as float64 arrays, in round order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise McrlInputError(f"{path}: missing (the run's per-round metrics)")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as error:
        raise McrlInputError(f"{path}: cannot read the metrics ({error})") from None
    columns: dict[str, np.ndarray | None] = {}
    for name in REQUIRED_COLUMNS + OPTIONAL_COLUMNS:
        if name not in table.column_names:
            if name in REQUIRED_COLUMNS:
                raise McrlInputError(f"{path}: no column {name!r}")
            columns[name] = None
            continue
        try:
            values = table.column(name).to_numpy().astype(np.float64)
        except (pa.ArrowException, TypeError, ValueError):
            raise McrlInputError(f"{path}: column {name!r} is not numeric") from None
        # return_variance is NaN for a round of one episode; convergence_report checks it against the round sizes.
        # A NaN mean return (a NaN reward) is a finding that convergence_report warns about, not a broken file.
        if name == "mean_return" and table.column(name).null_count:
            raise McrlInputError(f"{path}: column 'mean_return' has a missing value")
        if name not in ("return_variance", "mean_return") and not np.isfinite(values).all():
            raise McrlInputError(f"{path}: column {name!r} has a missing or non-finite value in row "
                                 f"{int(np.flatnonzero(~np.isfinite(values))[0])}")
        columns[name] = values
    if (np.diff(columns["episodes"], prepend=0.0) <= 0).any():
        raise McrlInputError(f"{path}: column 'episodes' must be increasing cumulative counts")
    return columns


def read_result(path: Path) -> dict[str, Any]:
    """``visits`` and the optional ``valid_pairs``, ``length_histogram``, ``max_length``, ``pair_return_moments``,
    ``checkpoint_episodes`` (None when absent) from ``result.npz`` (no pickles), their shapes checked."""
    if not path.is_file():
        raise McrlInputError(f"{path}: missing (the run's tables)")
    try:
        with np.load(path, allow_pickle=False) as arrays:
            contents = {name: arrays[name] for name in arrays.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise McrlInputError(f"{path}: cannot read the run's tables ({error})") from None
    visits = contents.get("visits")
    if visits is None:
        raise McrlInputError(f"{path}: no array 'visits'")
    if visits.ndim not in (1, 2) or not np.issubdtype(visits.dtype, np.integer) or (visits < 0).any():
        raise McrlInputError(f"{path}: 'visits' must be counts >= 0 of shape [n_states, n_actions], got "
                             f"{visits.dtype} {visits.shape}")
    valid = contents.get("valid_pairs")
    if valid is not None and (valid.dtype != np.bool_ or valid.shape != visits.shape):
        raise McrlInputError(f"{path}: 'valid_pairs' must be a bool mask of shape {visits.shape}, got "
                             f"{valid.dtype} {valid.shape}")
    histogram = contents.get("length_histogram")
    if histogram is not None and (histogram.ndim != 1 or not np.issubdtype(histogram.dtype, np.integer)
                                  or (histogram < 0).any()):
        raise McrlInputError(f"{path}: 'length_histogram' must be 1-D counts >= 0")
    max_length = contents.get("max_length")
    if max_length is not None and (max_length.shape != () or not np.issubdtype(max_length.dtype, np.integer)):
        raise McrlInputError(f"{path}: 'max_length' must be one integer")
    moments, episodes = contents.get("pair_return_moments"), contents.get("checkpoint_episodes")
    if (moments is None) != (episodes is None):
        raise McrlInputError(f"{path}: 'pair_return_moments' and 'checkpoint_episodes' go together")
    if moments is not None and (moments.ndim != 4 or moments.shape[1:] != (*visits.shape, 3)
                                or episodes.shape != moments.shape[:1]
                                or not np.issubdtype(moments.dtype, np.floating)):
        shape = ", ".join(map(str, visits.shape))
        raise McrlInputError(f"{path}: 'pair_return_moments' must be floats of shape [C, {shape}, 3] with C "
                             f"'checkpoint_episodes', got {moments.shape} and {episodes.shape}")
    return {"visits": visits, "valid_pairs": valid, "length_histogram": histogram,
            "max_length": None if max_length is None else int(max_length), "pair_return_moments": moments,
            "checkpoint_episodes": episodes}


def read_run(run_dir: Path) -> RunRecords:
    if not run_dir.is_dir():
        raise McrlInputError(f"{run_dir}: not a run directory")
    config = read_config(run_dir / CONFIG)
    columns = read_metrics(run_dir / METRICS)
    return RunRecords(config, columns, **read_result(run_dir / RESULT))


def recorded_step_limit(config: dict[str, Any]) -> int | None:
    """The step limit the configuration records (top level, or one level down, e.g. under hyperparameters)."""
    places = [config] + [value for value in config.values() if isinstance(value, dict)]
    for place in places:
        for key in STEP_LIMIT_KEYS:
            value = place.get(key)
            if isinstance(value, int) and not isinstance(value, bool) and value > 0:
                return value
    return None


def run_report(records: RunRecords) -> ConvergenceReport:
    """The :class:`ConvergenceReport` of a run's records."""
    c = records.columns
    step_limit = recorded_step_limit(records.config)
    lengths = None
    sizes = np.diff(c["episodes"], prepend=0.0)
    n_truncated = c["n_truncated"] if c["n_truncated"] is not None else None
    if records.length_histogram is not None and records.length_histogram.sum() > 0:
        total = None if n_truncated is None else int(round(float(n_truncated.sum())))
        overflow = records.max_length is not None  # a control run's histogram: its last bin is the overflow
        mean = None
        if overflow and c["mean_length"] is not None and len(sizes):
            mean = float(sizes @ c["mean_length"]) / float(sizes.sum())
        lengths = episode_length_summary(histogram=records.length_histogram, step_limit=step_limit,
                                         n_truncated=total, overflow=overflow, max_length=records.max_length,
                                         mean=mean)
    elif len(sizes) and c["mean_length"] is not None:
        lengths = length_summary_from_rounds(c["mean_length"], sizes,
                                             n_truncated if n_truncated is not None else np.zeros_like(sizes))
    trend = None
    if records.pair_return_moments is not None:
        trend = return_variance_trend(records.pair_return_moments, records.checkpoint_episodes,
                                      weighted=records.weighted)
    return convergence_report(c["mean_return"], curve_episodes=c["episodes"], return_variance=c["return_variance"],
                              visits=records.visits, valid_pairs=records.valid_pairs, lengths=lengths,
                              step_limit=step_limit, return_variance_trend=trend)


def run_title(run_dir: Path, config: dict[str, Any]) -> str:
    """``"ENV_ID METHOD, SEED s"`` from the configuration, else the folder's name."""
    parts = [config[key] for key in ("env_id", "method") if isinstance(config.get(key), str)]
    if parts and isinstance(config.get("seed"), int):
        parts[-1] += f", seed {config['seed']}"
    return " ".join(parts) or run_dir.name


def recorded_observation(config: dict[str, Any]):
    """``StateSpace.observation`` of the recorded environment (``env_id``, ``env_options``), so the figures name
    states as the environment does; None when the record names none or it cannot be made here."""
    from mcrl.envs._registry import make

    env_id, options = config.get("env_id"), config.get("env_options") or {}
    if not isinstance(env_id, str) or not isinstance(options, dict):
        return None
    try:
        return make(env_id, **options).state_space.observation
    except McrlInputError:
        return None


def diagnose_run(run_dir: Path, out_dir: Path | None = None) -> dict[str, Any]:
    """Read ``run_dir``, recompute its report and write its figures; the ``--json`` document."""
    from mcrl.plots._convergence import write_diagnostic_figures

    records = read_run(run_dir)
    try:
        report = run_report(records)
    except McrlInputError as error:  # the tables were checked on reading: what is left is in the metrics
        raise McrlInputError(f"{run_dir / METRICS}: {error}") from None
    c = records.columns
    figures = write_diagnostic_figures(out_dir if out_dir is not None else run_dir / "figures", report,
                                       curve_episodes=c["episodes"], curve_return=c["mean_return"],
                                       return_variance=c["return_variance"], visits=records.visits,
                                       valid_pairs=records.valid_pairs, length_histogram=records.length_histogram,
                                       pair_return_moments=records.pair_return_moments,
                                       checkpoint_episodes=records.checkpoint_episodes, weighted=records.weighted,
                                       title=run_title(run_dir, records.config),
                                       observation=recorded_observation(records.config))
    return {"run_dir": str(run_dir), "diagnostics": report.to_dict(), "figures": [str(p) for p in figures]}
