"""A run's convergence diagnostics recomputed from its records, and their figures (``mcrl diagnose RUN_DIR``).

A run directory (written by ``--run-dir``) holds ``config.json`` (the run's configuration), ``metrics.parquet``
(one row per round: ``episodes`` cumulative, ``seconds``, ``mean_return``, ``return_variance``, ``mean_length``,
``n_truncated``, ``epsilon``), ``result.npz`` (``q``, ``visits``, optionally a ``valid_pairs`` bool mask, a
``length_histogram`` with ``max_length`` (a control run's: its last bin counts the longer episodes), and the
per-pair return moments ``pair_return_moments`` with ``checkpoint_episodes``), ``diagnostics.json`` and
``figures/``. The report is recomputed from ``metrics.parquet`` and
``result.npz`` of a run that ended (an unfinished run is refused: finish it with ``mcrl control --resume``).
``config.json`` is required (it gives the step limit, the title and, for a control run's record, the environment
whose shape the tables must have). A missing, unreadable or malformed file is one ``error:`` line naming it and the
field, array, column or row (exit status 2). See docs/run-records.md and docs/convergence.md.
"""

from __future__ import annotations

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
from mcrl.runs._checkpoints import checkpoints
from mcrl.runs._records import (
    CONFIG,
    FIGURES,
    KIND,
    METRIC_PARTS,
    METRICS,
    PREDICTION_KIND,
    RESULT,
    config_document,
    config_from_record,
    recorded_environment,
)

FIGURE_NAMES = ("convergence_curve.png", "coverage.png", "episode_lengths.png", "return_variance.png")
"""The figures :func:`mcrl.plots._convergence.write_diagnostic_figures` writes."""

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
    """The run's configuration; McrlInputError when it is missing, unreadable, or the record of another kind of
    run (a prediction run's, or not mcrl's); a control run's record (``kind`` ``mcrl-control-run``) has its fields
    checked as ``mcrl control --resume`` checks them."""
    run_dir = path.parent
    if not path.is_file():
        raise McrlInputError(f"{run_dir}: no {CONFIG}; diagnose reads the folder of a control run written by "
                             f"mcrl control --run-dir ({CONFIG}, {METRICS}, {RESULT})")
    config = config_document(path)
    kind = config.get("kind")
    if kind == PREDICTION_KIND:
        raise McrlInputError(f"{run_dir}: the record of a prediction run (mcrl predict --run-dir), which has no "
                             f"rounds; diagnose needs a control run's folder (mcrl control --run-dir) with {METRICS} "
                             f"and {RESULT}")
    if kind is not None and kind != KIND:
        raise McrlInputError(f"{path}: not the record of an mcrl control run (kind {kind!r})")
    if kind == KIND:
        config_from_record(path, config)
    return config


def check_finished(run_dir: Path, config: dict[str, Any]) -> None:
    """McrlInputError for a control run that has not ended (its metrics still in parts, no result)."""
    if (run_dir / METRICS).exists() and (run_dir / RESULT).exists():
        return
    if config.get("kind") == KIND or (run_dir / METRIC_PARTS).is_dir() or checkpoints(run_dir):
        missing = " and ".join(name for name in (METRICS, RESULT) if not (run_dir / name).exists())
        raise McrlInputError(f"{run_dir}: an unfinished control run (no {missing}: they are written when it ends); "
                             f"diagnose needs a run that ended: finish it with mcrl control --resume {run_dir}, "
                             "then diagnose it")


def recorded_shape(path: Path, config: dict[str, Any]) -> tuple[int, int] | None:
    """``(n_obs, n_actions)`` of the recorded environment; None when the configuration names none the registry
    knows (a hand-made record). A control run's record must name one that can be made here."""
    from mcrl.envs._registry import is_known_environment

    env_id, options = config.get("env_id"), config.get("env_options") or {}
    if config.get("kind") != KIND and (not isinstance(env_id, str) or not isinstance(options, dict)
                                       or not is_known_environment(env_id)):
        return None
    env = recorded_environment(path, env_id, options)
    return env.state_space.n, env.n_actions


def numeric_type(column) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(column.type) or pa.types.is_floating(column.type) or pa.types.is_null(column.type)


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
    if len(table) == 0:
        raise McrlInputError(f"{path}: no rows (a run writes one row per round)")
    columns: dict[str, np.ndarray | None] = {}
    rounds = table.column("round").to_numpy(zero_copy_only=False) if "round" in table.column_names \
        and numeric_type(table.column("round")) else None

    def where(row: int) -> str:
        return f"row {row}" + (f" (round {rounds[row]})" if rounds is not None else "")

    for name in REQUIRED_COLUMNS + OPTIONAL_COLUMNS:
        if name not in table.column_names:
            if name in REQUIRED_COLUMNS:
                raise McrlInputError(f"{path}: no column {name!r}")
            columns[name] = None
            continue
        if not numeric_type(table.column(name)):
            raise McrlInputError(f"{path}: column {name!r} holds {table.column(name).type} values, not numbers")
        values = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        # return_variance is NaN only for a round of one episode (checked below against the round sizes).
        # A NaN mean return in some rounds (a NaN reward) is a finding that convergence_report warns about; a
        # column without any finite mean return is no learning curve.
        if name == "mean_return":
            if table.column(name).null_count:
                row = int(np.flatnonzero(np.isnan(values))[0])
                raise McrlInputError(f"{path}: column 'mean_return' has a missing value in {where(row)}")
            if not np.isfinite(values).any():
                raise McrlInputError(f"{path}: column 'mean_return' has no finite value (every one of its "
                                     f"{len(values)} rows is {values[0]})")
        elif name != "return_variance":
            bad = ~np.isfinite(values) | (values < 0)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise McrlInputError(f"{path}: column {name!r}, {where(row)}: value {values[row]} is not a finite "
                                     "number >= 0")
        columns[name] = values
    sizes = np.diff(columns["episodes"], prepend=0.0)
    if (sizes <= 0).any():
        row = int(np.flatnonzero(sizes <= 0)[0])
        raise McrlInputError(f"{path}: column 'episodes' must be increasing cumulative counts; {where(row)} holds "
                             f"{columns['episodes'][row]:g}"
                             + (f" after {columns['episodes'][row - 1]:g}" if row else ""))
    truncated = columns["n_truncated"]
    if truncated is not None and (truncated > sizes).any():
        row = int(np.flatnonzero(truncated > sizes)[0])
        raise McrlInputError(f"{path}: column 'n_truncated', {where(row)}: {truncated[row]:g} episodes cut at the step "
                             f"limit in a round of {sizes[row]:g} (column 'episodes')")
    lengths = columns["mean_length"]
    if lengths is not None and (lengths < 1).any():
        row = int(np.flatnonzero(lengths < 1)[0])
        raise McrlInputError(f"{path}: column 'mean_length', {where(row)}: {lengths[row]:g} is below 1 (every "
                             "episode has a step)")
    variance = columns["return_variance"]
    if variance is not None:
        unknown = np.isnan(variance) & ((sizes <= 1) | ~np.isfinite(columns["mean_return"]))
        bad = (~np.isfinite(variance) | (variance < 0)) & ~unknown
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise McrlInputError(f"{path}: column 'return_variance', {where(row)}: value {variance[row]} is not a "
                                 "finite number >= 0 (NaN only for a round of one episode or of a NaN mean return)")
    return columns


def read_result(path: Path, shape: tuple[int, int] | None = None) -> dict[str, Any]:
    """``visits`` (with ``q``, checked and not returned; both of ``shape`` when given) and the optional
    ``valid_pairs``, ``length_histogram``, ``max_length``, ``pair_return_moments``,
    ``checkpoint_episodes`` (None when absent) from ``result.npz`` (no pickles), their shapes checked."""
    if not path.is_file():
        raise McrlInputError(f"{path}: missing (the run's tables)")
    try:
        with np.load(path, allow_pickle=False) as arrays:
            contents = {name: arrays[name] for name in arrays.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise McrlInputError(f"{path}: cannot read the run's tables ({error})") from None
    for name in ("q", "visits"):
        if name not in contents:
            raise McrlInputError(f"{path}: no array {name!r}")
    visits, q = contents["visits"], contents["q"]
    expected = "[n_states, n_actions]" if shape is None else f"{list(shape)} (the recorded environment's)"
    if visits.ndim not in (1, 2) or not np.issubdtype(visits.dtype, np.integer) or (visits < 0).any() \
            or (shape is not None and visits.shape != shape):
        raise McrlInputError(f"{path}: 'visits' must be counts >= 0 of shape {expected}, got "
                             f"{visits.dtype} {visits.shape}")
    if not np.issubdtype(q.dtype, np.floating) or q.shape != visits.shape:
        raise McrlInputError(f"{path}: 'q' must be floats of shape {list(visits.shape)} like 'visits', got "
                             f"{q.dtype} {q.shape}")
    if q.size and np.isnan(q).all():
        raise McrlInputError(f"{path}: 'q' is NaN everywhere: no pair was ever updated, not the table of a run")
    for name in ("q_standard_error", "policy"):
        other = contents.get(name)
        if other is not None and (not np.issubdtype(other.dtype, np.floating) or other.shape != visits.shape):
            raise McrlInputError(f"{path}: {name!r} must be floats of shape {list(visits.shape)}, got "
                                 f"{other.dtype} {other.shape}")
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
    if moments is not None and (not np.isfinite(moments).all() or (moments[..., 0] < 0).any()
                                or (moments[..., 2] < 0).any() or (np.diff(episodes) <= 0).any()):
        raise McrlInputError(f"{path}: 'pair_return_moments' must be finite (count >= 0, mean, M2 >= 0) at "
                             "increasing 'checkpoint_episodes'")
    return {"visits": visits, "valid_pairs": valid, "length_histogram": histogram,
            "max_length": None if max_length is None else int(max_length), "pair_return_moments": moments,
            "checkpoint_episodes": episodes}


def read_run(run_dir: Path) -> RunRecords:
    if not run_dir.is_dir():
        raise McrlInputError(f"{run_dir}: not a run directory")
    config = read_config(run_dir / CONFIG)
    check_finished(run_dir, config)
    shape = recorded_shape(run_dir / CONFIG, config)
    columns = read_metrics(run_dir / METRICS)
    result = read_result(run_dir / RESULT, shape)
    check_records_agree(run_dir, config, columns, result)
    return RunRecords(config, columns, **result)


def check_records_agree(run_dir: Path, config: dict[str, Any], columns: dict, result: dict) -> None:
    """McrlInputError when the metrics, the configuration and the tables of an mcrl run count different episodes
    (files of two runs, or of one run and its extension, in one folder). Other tools' records may count otherwise."""
    if config.get("kind") != KIND:
        return
    episodes = int(columns["episodes"][-1])
    recorded = config.get("n_episodes")
    if isinstance(recorded, int) and not isinstance(recorded, bool) and recorded != episodes:
        raise McrlInputError(f"{run_dir / METRICS}: its rounds end at {episodes:,} episodes, {CONFIG} beside it "
                             f"records n_episodes {recorded:,}")
    histogram = result["length_histogram"]
    if histogram is not None and histogram.sum() and int(histogram.sum()) != episodes:
        raise McrlInputError(f"{run_dir / RESULT}: its length_histogram counts {int(histogram.sum()):,} episodes, "
                             f"{METRICS} beside it {episodes:,}")


def recorded_max_steps(config: dict[str, Any]) -> int | None:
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
    max_steps = recorded_max_steps(records.config)
    lengths = None
    sizes = np.diff(c["episodes"], prepend=0.0)
    n_truncated = c["n_truncated"] if c["n_truncated"] is not None else None
    if records.length_histogram is not None and records.length_histogram.sum() > 0:
        total = None if n_truncated is None else int(round(float(n_truncated.sum())))
        overflow = records.max_length is not None  # a control run's histogram: its last bin is the overflow
        mean = None
        if overflow and c["mean_length"] is not None and len(sizes):
            mean = float(sizes @ c["mean_length"]) / float(sizes.sum())
        lengths = episode_length_summary(histogram=records.length_histogram, max_steps=max_steps,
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
                              max_steps=max_steps, return_variance_trend=trend)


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


def check_figure_folder(out: Path) -> None:
    """McrlInputError before any work when the figures cannot be written into ``out``."""
    if out.exists() and not out.is_dir():
        raise McrlInputError(f"{out}: a file where diagnose writes its figures' folder; move it away or give --out")
    for name in FIGURE_NAMES:
        if (out / name).exists() and not (out / name).is_file():
            raise McrlInputError(f"{out / name}: a folder where diagnose writes a figure; move it away or give --out")


def run_diagnostics(run_dir: str | Path) -> ConvergenceReport:
    """The :class:`~mcrl.diagnostics._convergence.ConvergenceReport` of a finished run folder (``--run-dir``),
    recomputed from its records: what ``mcrl diagnose RUN_DIR`` prints, without the figures.

    Raises McrlInputError, one line naming the folder or file, for a folder that is not a finished run's or
    records that do not read.

    Args:
        run_dir: the finished run's folder, a str or Path.
    """
    run_dir = Path(run_dir)
    return records_report(run_dir, read_run(run_dir))


def records_report(run_dir: Path, records: RunRecords) -> ConvergenceReport:
    """:func:`run_report`, a failure named with the run's metrics file."""
    try:
        return run_report(records)
    except McrlInputError as error:  # the tables were checked on reading: what is left is in the metrics
        raise McrlInputError(f"{run_dir / METRICS}: {error}") from None


def diagnose_run(run_dir: Path, out_dir: Path | None = None) -> dict[str, Any]:
    """Read ``run_dir``, recompute its report and write its figures; the ``--json`` document."""
    from mcrl.plots._convergence import write_diagnostic_figures

    records = read_run(run_dir)
    out = out_dir if out_dir is not None else run_dir / FIGURES
    check_figure_folder(out)
    report = records_report(run_dir, records)
    c = records.columns
    try:
        figures = write_diagnostic_figures(
            out, report, curve_episodes=c["episodes"], curve_return=c["mean_return"],
            return_variance=c["return_variance"], visits=records.visits, valid_pairs=records.valid_pairs,
            length_histogram=records.length_histogram, pair_return_moments=records.pair_return_moments,
            checkpoint_episodes=records.checkpoint_episodes, weighted=records.weighted,
            title=run_title(run_dir, records.config), observation=recorded_observation(records.config))
    except OSError as error:
        raise McrlInputError(f"{error.filename or out}: cannot write the figure ({error.strerror or error})") from None
    return {"run_dir": str(run_dir), "diagnostics": report.to_dict(), "figures": [str(p) for p in figures]}
