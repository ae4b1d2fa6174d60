"""The options several commands share: their choices (enums), their typer declarations, and the helpers that turn
them into library arguments.
"""

from __future__ import annotations

import math
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mcrl._core.checks import MAX_COUNT
from mcrl._core.errors import McrlInputError

DEFAULT_EPSILON = 0.1
MAX_SEEDS = 100_000
"""The most independent seeds (``--seeds``) a command runs: each is a whole run."""
MAX_STREAMS = 65_536
"""The most random streams (``--streams``): each is a block of episodes with its own generator."""


class ControlMethod(StrEnum):
    es = "es"
    on_policy = "on-policy"
    off_policy = "off-policy"


class PredictionMethod(StrEnum):
    first_visit = "first-visit"
    every_visit = "every-visit"
    gradient_mc = "gradient-mc"
    least_squares = "least-squares"
    td = "td"
    n_step_td = "n-step-td"


class PrecisionRule(StrEnum):
    confidence_sequence = "confidence-sequence"
    two_stage = "two-stage"


class Visit(StrEnum):
    every_visit = "every-visit"
    first_visit = "first-visit"


class Schedule(StrEnum):
    constant = "constant"
    inverse = "inverse"
    exponential = "exponential"


class Backend(StrEnum):
    auto = "auto"
    compiled = "compiled"
    gymnasium = "gymnasium"


class Target(StrEnum):
    v = "v"
    q = "q"


class IntervalMethod(StrEnum):
    auto = "auto"
    bootstrap_bca = "bootstrap-bca"
    bootstrap_percentile = "bootstrap-percentile"
    t = "t"
    t_jackknife = "t-jackknife"
    bernstein = "bernstein"
    hcope = "hcope"


class CriticKind(StrEnum):
    v = "v"
    q = "q"


class TargetOutput(StrEnum):
    probs = "probs"
    logits = "logits"


class BadEpisode(StrEnum):
    error = "error"
    skip = "skip"


class ReturnNormalisation(StrEnum):
    none = "none"
    mean_std = "mean-std"
    median_iqr = "median-iqr"


class Exploration(StrEnum):
    epsilon = "epsilon"
    ucb = "ucb"
    variance = "variance"


# Options shared by several commands.
EnvArgument = Annotated[str, typer.Argument(metavar="ENV", help="Environment id (see `mcrl envs`).")]


EnvOptions = Annotated[list[str] | None, typer.Option(
    "--env-option", metavar="KEY=VALUE",
    help="Environment option (repeatable); VALUE is read as JSON when it is JSON, else as a string.")]


BackendOption = Annotated[Backend, typer.Option(
    help="Simulator: the compiled kernel, the real Gymnasium env, or auto (compiled when there is one).")]


MaxSteps = Annotated[int | None, typer.Option(
    min=1, max=MAX_COUNT, help="Cut episodes after this many steps (flagged truncated, counted in n_truncated).")]


Streams = Annotated[int | None, typer.Option(
    min=1, max=MAX_STREAMS, help="Independent random streams (blocks of episodes); results depend on it. Default 8.")]


Seed = Annotated[int, typer.Option(min=0, help="Seed of every random stream.")]


def number_in(low: float, high: float = math.inf):
    """A typer callback refusing a number outside ``[low, high]``, NaN included: typer's own ``min`` / ``max``
    answer NaN with a message about the bound it did not pass."""

    def checked(value: float | None) -> float | None:
        if value is not None and not low <= value <= high:
            bounds = f"in [{low:g}, {high:g}]" if math.isfinite(high) else f">= {low:g}"
            raise typer.BadParameter(f"must be a number {bounds}, got {value}")
        return value

    return checked


Gamma = Annotated[float, typer.Option(callback=number_in(0.0, 1.0), help="Discount factor in [0, 1].")]


JsonFlag = Annotated[bool, typer.Option(
    "--json", help="Print one JSON document on stdout instead of tables.")]

ConfidenceLevel = Annotated[float, typer.Option(
    "--confidence", metavar="LEVEL", help="Level of the intervals, in (0, 1).")]


def refuse_options(what: str, given: dict[str, bool], why: str = "") -> None:
    """McrlInputError naming the options (``{option: whether it was given}``) that do not apply with ``what``
    (and ``why``, when given), rather than ignoring them."""
    refused = [option for option, was_given in given.items() if was_given]
    if refused:
        raise McrlInputError(f"{', '.join(refused)} {'does' if len(refused) == 1 else 'do'} not apply with {what}"
                             + (f": {why}" if why else ""))


def check_not_an_input(output: Path | None, option: str, inputs: dict[str, str | Path | None], *,
                       hidden_in_logs: str | None = None) -> None:
    """McrlInputError when the file ``output`` (of ``option``) is one of the command's other files (``{what it is:
    its path or spec}``: its inputs, another output; a policy spec ``FILE.py:FUNCTION`` counts as its file) or lies
    inside such a folder (a run's record): writing it would destroy that file. A file whose name starts with ``_``
    or ``.``, directly in the folder of ``inputs[hidden_in_logs]``, is allowed: the logs' reader skips such names."""
    if output is None:
        return
    written = Path(output).resolve()
    logs = inputs.get(hidden_in_logs) if hidden_in_logs is not None else None
    if logs is not None and Path(logs).is_dir() and written.parent == Path(logs).resolve() \
            and written.name.startswith(("_", ".")):
        inputs = {what: given for what, given in inputs.items() if what != hidden_in_logs}
    for what, given in inputs.items():
        if given is None:
            continue
        path = Path(str(given).rsplit(":", 1)[0] if ".py:" in str(given) else given)
        if not path.exists():
            continue
        path = path.resolve()
        if written == path or (path.is_dir() and path in written.parents):
            where = "is" if written == path else "is inside"
            hidden = ", or a name starting with _ in that folder, which its reader skips" \
                if hidden_in_logs == what and written != path else ""
            raise McrlInputError(f"{option} {output} {where} {what}: writing there would destroy it; give another "
                                 f"path{hidden}")


def check_policy_output(path: Path | None) -> None:
    """McrlInputError, before any work, for a ``--save-policy`` file that could not be written after it."""
    if path is not None:
        from mcrl.policies._files import check_policy_path  # pyarrow: saving the policy imports it anyway

        check_policy_path(path, "--save-policy")


FOLDERS_MADE: list[Path] = []
"""The folders :func:`figure_folder` made for the running command, deepest first: a refused command removes those
still empty (:func:`remove_empty_folders_made`), so bad input leaves nothing behind."""


def figure_folder(path: Path | None) -> Path | None:
    """The ``--plot`` / ``--out`` folder, made as the options are read: a folder that cannot be written fails
    before the work, not after it."""
    from mcrl._core.files import made_folder

    if path is None:
        return None
    missing = [folder for folder in (Path(path), *Path(path).parents) if not folder.exists()]
    made = made_folder(path, "figure folder")
    FOLDERS_MADE.extend(missing)
    return made


def remove_empty_folders_made() -> None:
    """Remove the folders :data:`FOLDERS_MADE` lists that are still empty (a refused command wrote nothing)."""
    while FOLDERS_MADE:
        try:
            FOLDERS_MADE.pop(0).rmdir()
        except OSError:  # something was written into it, or it is gone
            pass


PlotDir = Annotated[Path | None, typer.Option(metavar="DIR", help="Write PNG figures into this folder.",
                                              callback=figure_folder)]


PolicyOption = Annotated[str, typer.Option(
    "--policy", metavar="P",
    help="A built-in policy (uniform, random, stick12..stick21), a .json/.parquet policy file, or a learned agent: "
         "code FILE.py:FUNCTION or package.module:FUNCTION, an ONNX model MODEL.onnx, or a linear-softmax .json "
         "file (docs/learned-agents.md).")]


SeedsOption = Annotated[int, typer.Option(
    "--seeds", min=1, max=MAX_SEEDS, metavar="K",
    help="Run K independent seeds (children of --seed) in parallel; report the mean and a Student t interval across "
         "seeds (docs/scaling.md).")]


class ExecutorName(StrEnum):
    local = "local"
    ray = "ray"


ExecutorOption = Annotated[ExecutorName | None, typer.Option(
    "--executor", help="Where parallel work runs: local (this machine's cores: threads for compiled envs, processes "
                       "for Gymnasium envs) or ray (pip install 'mcrl[ray]'). Default: this process (local with "
                       "--seeds, where a command has it).")]


def check_executor_options(executor: ExecutorName | None, ray_address: str | None) -> None:
    """McrlInputError for ``--ray-address`` without ``--executor ray`` (it would be ignored)."""
    if ray_address is not None and executor is not ExecutorName.ray:
        raise McrlInputError("--ray-address needs --executor ray")


RayAddress = Annotated[str | None, typer.Option(
    "--ray-address", metavar="ADDRESS", help="A running Ray cluster (host:port, ray://host:10001, auto); without it "
                                             "--executor ray starts a local Ray instance.")]


def make_env(env_id: str, env_option: list[str] | None, backend: Backend = Backend.auto):
    from mcrl.envs._registry import make, parse_env_options

    return make(env_id, backend=backend.value, **parse_env_options(env_option or []))


def streams_argument(streams: int | None) -> dict[str, int]:
    return {} if streams is None else {"n_streams": streams}


def epsilon_schedule(method: ControlMethod, schedule: Schedule, epsilon: float | None, scale: float | None,
                     floor: float | None):
    """The exploration schedule of ``method``; McrlInputError if epsilon options are given to ``es``, or a
    schedule's option to a schedule without it."""
    from mcrl.control._schedules import EpsilonSchedule

    if method is ControlMethod.es:
        if epsilon is not None or floor is not None or schedule is not Schedule.constant:
            raise McrlInputError("--epsilon, --schedule and --epsilon-floor apply to on-policy and "
                                 "off-policy, not es (exploring starts acts greedily)")
        return None
    if floor is not None and schedule is not Schedule.exponential:
        raise McrlInputError(f"--epsilon-floor applies to --schedule exponential, not --schedule {schedule.value} "
                             "(it has no floor)")
    if scale is not None and schedule is Schedule.constant:
        raise McrlInputError("--schedule-scale applies to --schedule inverse or exponential, not --schedule "
                             "constant")
    return EpsilonSchedule(schedule.value, DEFAULT_EPSILON if epsilon is None else epsilon,
                           1.0 if scale is None else scale, 0.0 if floor is None else floor)


class RewardModel(StrEnum):
    auto = "auto"
    env = "env"
    fitted = "fitted"
