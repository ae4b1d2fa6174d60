"""The ``mcrl`` command line: Monte Carlo control, prediction, exact answers, simulation and a textbook demo.

Each command makes its environment with :func:`mcrl.envs._registry.make` and calls the library; what is
printed is built in :mod:`mcrl._cli_output`. ``--json`` prints exactly one JSON document on stdout; progress,
warnings and errors go to stderr. Bad input (:class:`~mcrl.McrlInputError`, or a usage error) prints one line
``error: ...`` on stderr and exits with status 2. Heavy modules (numba kernels, scipy, pyarrow, matplotlib,
gymnasium) are imported inside the commands, so ``mcrl --help`` starts fast. See docs/cli.md.
"""

from __future__ import annotations

import re
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from mcrl import _cli_output as out
from mcrl._cli_diagnose import diagnose_command
from mcrl._errors import McrlInputError

INPUT_ERROR_STATUS = 2
INTERRUPTED_STATUS = 130
DEFAULT_EPSILON = 0.1
DEMO_CONTROL_EPISODES = 1_000_000
DEMO_PREDICTION_EPISODES = 500_000
DEMO_POLICY = "stick20"

app = typer.Typer(
    name="mcrl",
    help="Tabular Monte Carlo reinforcement learning (Sutton & Barto, chapter 5).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
stderr = Console(stderr=True)


class ControlMethod(StrEnum):
    es = "es"
    on_policy = "on-policy"
    off_policy = "off-policy"


class PredictionMethod(StrEnum):
    first_visit = "first-visit"
    every_visit = "every-visit"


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
    bootstrap_bca = "bootstrap-bca"
    bootstrap_percentile = "bootstrap-percentile"
    t = "t"
    bernstein = "bernstein"
    hcope = "hcope"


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
    min=1, help="Cut episodes after this many steps (flagged truncated, counted in n_truncated).")]
Streams = Annotated[int | None, typer.Option(
    min=1, help="Independent random streams (blocks of episodes); results depend on it. Default 8.")]
Seed = Annotated[int, typer.Option(min=0, help="Seed of every random stream.")]
Gamma = Annotated[float, typer.Option(min=0.0, max=1.0, help="Discount factor in [0, 1].")]
JsonFlag = Annotated[bool, typer.Option(
    "--json", help="Print one JSON document on stdout instead of tables.")]
PlotDir = Annotated[Path | None, typer.Option(metavar="DIR", help="Write PNG figures into this folder.")]
PolicyOption = Annotated[str, typer.Option(
    "--policy", metavar="P",
    help="A built-in policy (uniform, random, stick12..stick21) or a .json/.parquet policy file.")]
SeedsOption = Annotated[int, typer.Option(
    "--seeds", min=1, metavar="K", help="Run K independent seeds (children of --seed) in parallel; report the mean "
                                        "and a Student t interval across seeds (docs/scaling.md).")]


class ExecutorName(StrEnum):
    local = "local"
    ray = "ray"


ExecutorOption = Annotated[ExecutorName | None, typer.Option(
    "--executor", help="Where parallel work runs: local (this machine's cores: threads for compiled envs, processes "
                       "for Gymnasium envs) or ray (pip install 'mcrl\\[ray]'). Default: this process; local with "
                       "--seeds.")]
RayAddress = Annotated[str | None, typer.Option(
    "--ray-address", metavar="ADDRESS", help="A running Ray cluster (host:port, ray://host:10001, auto); without it "
                                             "--executor ray starts a local Ray instance.")]


# ------------------------------------------------------------------------------------------------- helpers


def make_env(env_id: str, env_option: list[str] | None, backend: Backend = Backend.auto):
    from mcrl.envs._registry import make, parse_env_options

    return make(env_id, backend=backend.value, **parse_env_options(env_option or []))


def streams_argument(streams: int | None) -> dict[str, int]:
    return {} if streams is None else {"n_streams": streams}


def say(console: Console, text: str) -> None:
    """Print a line of plain text (no markup, no highlighting, no wrapping)."""
    console.print(text, markup=False, highlight=False, soft_wrap=True)


class CliWarning(UserWarning):
    """A note for the user; :func:`main` prints it as a ``warning:`` line on stderr when the command ends."""


def warn(message: str) -> None:
    warnings.warn(message, CliWarning, stacklevel=2)


def emit_json(document: dict[str, Any]) -> None:
    sys.stdout.write(out.json_text(document) + "\n")
    sys.stdout.flush()


@contextmanager
def episode_progress(description: str, total: int) -> Iterator[Callable[[int], None] | None]:
    """A rich progress bar on stderr (only on a terminal); yields the callback taking episodes just done."""
    if not stderr.is_terminal:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=stderr, transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n: progress.advance(task, n)


@contextmanager
def spinner(description: str) -> Iterator[None]:
    """A spinner on stderr (only on a terminal) for work without a progress callback."""
    if not stderr.is_terminal:
        yield
        return
    with stderr.status(description):
        yield


def exact_or_warning(compute: Callable[[], Any], what: str):
    """``compute()``, or None with a warning when the exact model cannot answer (e.g. an improper policy)."""
    try:
        return compute()
    except McrlInputError as error:
        warn(f"no exact {what}: {error}")
        return None


def require_visited_defined(policy, visits) -> None:
    """McrlInputError naming a state the episodes visited but the policy does not define."""
    policy.require_defined(out.updated_states(visits), " (the simulated episodes visited it)")


def epsilon_schedule(method: ControlMethod, schedule: Schedule, epsilon: float | None, scale: float,
                     floor: float | None):
    """The exploration schedule of ``method``; McrlInputError if epsilon options are given to ``es``."""
    from mcrl._schedules import EpsilonSchedule

    if method is ControlMethod.es:
        if epsilon is not None or floor is not None or schedule is not Schedule.constant:
            raise McrlInputError("--epsilon, --schedule and --epsilon-floor apply to on-policy and "
                                 "off-policy, not es (exploring starts acts greedily)")
        return None
    return EpsilonSchedule(schedule.value, DEFAULT_EPSILON if epsilon is None else epsilon, scale,
                           0.0 if floor is None else floor)


def run_control(env, method: ControlMethod, episodes: int, *, seed: int, gamma: float, schedule, max_steps,
                backend: Backend, streams: int | None, progress_label: str, run_dir: Path | None = None,
                checkpoint_every: int | None = None, resume: Path | None = None, tensorboard: bool = False):
    from mcrl._control import mc_exploring_starts, mc_off_policy, mc_on_policy

    if resume is not None:
        from mcrl._run_records import resume_for_cli

        return resume_for_cli(resume, episodes, lambda total: episode_progress(progress_label, total))
    options = dict(seed=seed, gamma=gamma, max_steps=max_steps, backend=backend.value,
                   **streams_argument(streams))
    if run_dir is not None:
        options |= {"run_dir": run_dir, "checkpoint_every": checkpoint_every, "tensorboard": tensorboard}
    with episode_progress(progress_label, episodes) as progress:
        if method is ControlMethod.es:
            return mc_exploring_starts(env, episodes, progress=progress, **options)
        learner = mc_on_policy if method is ControlMethod.on_policy else mc_off_policy
        return learner(env, episodes, schedule=schedule, progress=progress, **options)


def control_exact(env, result, gamma: float, enabled: bool):
    """``(optimal solution, exact summary)`` of a control run, or ``(None, None)`` without a usable model."""
    if not enabled or env.model is None:
        return None, None
    from mcrl._exact import evaluate_policy, solve_optimal

    with spinner("solving the exact model"):
        optimal = exact_or_warning(lambda: solve_optimal(env.model, gamma), "optimal policy")
        if optimal is None:
            return None, None
        try:
            learned = evaluate_policy(env.model, result.policy.probs, gamma)
        except McrlInputError:
            learned = None  # a greedy policy may loop forever with gamma = 1: it has no value
    return optimal, out.control_exact_summary(env, result, optimal, learned)


def write_figures(kind: str, env, result, directory: Path, exact) -> list[Path]:
    from mcrl import _plots

    directory.mkdir(parents=True, exist_ok=True)
    writer = _plots.write_control_figures if kind == "control" else _plots.write_prediction_figures
    return [Path(p) for p in writer(env, result, directory, exact=exact)]


def print_figures(console: Console, paths: list[Path]) -> None:
    for path in paths:
        say(console, f"wrote {path}")


def print_rows(console: Console, table_and_left_out: tuple[Any, int]) -> None:
    table, left_out = table_and_left_out
    console.print(table)
    if left_out:
        say(console, f"... {left_out} more rows; use --json for all of them")


def rate_text(n_episodes: int, seconds: float) -> str:
    rate = f"{n_episodes / seconds:,.0f}" if seconds > 0 else "inf"
    return f"{n_episodes:,} episodes in {seconds:.2f} s ({rate} episodes/s)"


def print_control(console: Console, env, result, optimal, exact: dict[str, Any] | None) -> None:
    say(console, f"{result.method} on {env.id}: {rate_text(result.n_episodes, result.seconds)}, "
                 f"{result.n_truncated:,} truncated")
    say(console, out.mean_return_text(out.mean_return_record(result)))
    if out.is_blackjack(env):
        defined = result.visits.sum(axis=1) > 0
        for row in out.blackjack_policy_tables(result.policy.greedy_actions(), defined, optimal):
            console.print(row)
        say(console, "S stick, H hit; * not an optimal action; . never updated")
    else:
        print_rows(console, out.control_table(env, result, optimal))
    if exact is not None:
        say(console, f"agrees with the optimal policy in {exact['states_agreeing']} of "
                     f"{exact['states_compared']} exploring-start states")
        learned = exact["learned_start_value"]
        learned_text = "undefined (it may never end an episode)" if learned is None else f"{learned:+.4f}"
        exploring = exact["start_distribution"] == "exploring-starts"
        starts = "the exploring starts" if exploring else "the start states"
        say(console, f"exact expected return from {starts}: learned policy {learned_text}, "
                     f"optimal {exact['optimal_start_value']:+.4f}")


def print_prediction(console: Console, env, result, exact_values, errors: dict[str, Any] | None) -> None:
    say(console, f"{result.method} prediction of {result.target} on {env.id}: "
                 f"{rate_text(result.n_episodes, result.seconds)}, {result.n_truncated:,} truncated")
    if out.is_blackjack(env) and result.target == "v":
        for row in out.blackjack_value_tables(result.values, exact_values):
            console.print(row)
    else:
        print_rows(console, out.prediction_table(env, result, exact_values))
    if errors is not None and errors["max_abs_error"] is not None:
        within = errors["within_3se_fraction"]
        within_text = "" if within is None else f", {100 * within:.1f}% within 3 standard errors"
        say(console, f"vs exact over {errors['states_compared']} entries: max |error| "
                     f"{errors['max_abs_error']:.4f}, rmse {errors['rmse']:.4f}{within_text}")


def prediction_exact(env, policy, result, gamma: float, enabled: bool):
    """``(exact solution, exact values shaped like the estimate, error summary)``; Nones without a model."""
    if not enabled or env.model is None:
        return None, None, None
    from mcrl._exact import evaluate_policy

    with spinner("evaluating the policy exactly"):
        solution = exact_or_warning(lambda: evaluate_policy(env.model, policy, gamma), "values of the policy")
    if solution is None:
        return None, None, None
    exact_values = solution.v if result.target == "v" else solution.q
    if result.n_truncated:
        warn(f"{result.n_truncated:,} of {result.n_episodes:,} episodes were cut at the step limit: their returns are "
             "partial, while the exact values assume episodes run to the end (raise --max-steps or the env's "
             "max_episode_steps to compare)")
    return solution, exact_values, out.prediction_errors(result.values, result.standard_error, exact_values)


# ------------------------------------------------------------------------------------------------ commands


@app.command()
def control(
    ctx: typer.Context,
    env_id: Annotated[str | None, typer.Argument(
        metavar="ENV", help="Environment id (see `mcrl envs`); left out with --resume.")] = None,
    method: Annotated[ControlMethod, typer.Option(
        help="es: exploring starts (S&B 5.3); on-policy: epsilon-soft (5.4); off-policy: weighted importance "
             "sampling (5.7).")] = ControlMethod.es,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to learn from.")] = 100_000,
    seed: Seed = 0,
    gamma: Gamma = 1.0,
    epsilon: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Exploration rate epsilon_0 of on-policy and of the off-policy behaviour. "
                               "Default 0.1.")] = None,
    schedule: Annotated[Schedule, typer.Option(
        help="How epsilon_k changes with the episode number k.")] = Schedule.constant,
    schedule_scale: Annotated[float, typer.Option(help="The schedule's scale in episodes, > 0.")] = 1.0,
    epsilon_floor: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Lower bound of the exponential schedule. Default 0.")] = None,
    env_option: EnvOptions = None,
    backend: BackendOption = Backend.auto,
    max_steps: MaxSteps = None,
    streams: Streams = None,
    save_policy: Annotated[Path | None, typer.Option(
        metavar="FILE", help="Save the greedy policy (.json or .parquet).")] = None,
    plot: PlotDir = None,
    exact: Annotated[bool, typer.Option(
        help="Compare with the exact optimal policy when the env has a model.")] = True,
    run_dir: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Record the run in this new folder: config.json, metrics.parquet, result.npz, figures, "
                            "diagnostics and checkpoints (docs/run-records.md).")] = None,
    checkpoint_every: Annotated[int | None, typer.Option(
        min=1, metavar="N", help="With --run-dir: a checkpoint at the first round boundary after every N "
                                 "episodes (the last two are kept).")] = None,
    resume: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Continue the run recorded in DIR from its last checkpoint, with its recorded "
                            "configuration (--episodes N may extend it).")] = None,
    tensorboard: Annotated[bool, typer.Option(
        "--tensorboard", help="With --run-dir: also write TensorBoard event files of the per-round metrics "
                              "into DIR/tensorboard.")] = False,
    json_output: JsonFlag = False,
    seeds: SeedsOption = 1,
    executor: ExecutorOption = None,
    ray_address: RayAddress = None,
    step_size: Annotated[float | None, typer.Option(
        "--step-size", metavar="ALPHA", help="Adaptive learner: constant step size in (0, 1] (exponential recency "
        "weights; docs/nonstationary.md).")] = None,
    window: Annotated[int | None, typer.Option(
        metavar="N", help="Adaptive learner: average the returns of the last N episodes only.")] = None,
    normalise_returns: Annotated[ReturnNormalisation | None, typer.Option(
        help="Adaptive learner: normalise each return by running mean/std or median/IQR. Default none.")] = None,
    exploration: Annotated[Exploration | None, typer.Option(
        help="Adaptive learner: epsilon-greedy, UCB or variance-based (Thompson-like). Default epsilon.")] = None,
    ucb_c: Annotated[float | None, typer.Option(
        "--ucb-c", metavar="C", help="Adaptive learner: the UCB constant c > 0. Default 2.")] = None,
) -> None:
    """Learn a policy by Monte Carlo control and compare it with the exact optimum."""
    from mcrl import _run_records  # --run-dir, --checkpoint-every, --resume: docs/run-records.md

    _run_records.check_run_options(env_id, run_dir, checkpoint_every, resume, seeds > 1 or executor is not None,
                                   tensorboard)
    if resume is not None:
        env_id, env_option, method, seed, gamma, episodes = _run_records.resumed_cli_options(ctx, resume, env_id)
        method = ControlMethod(method)
    env = make_env(env_id, env_option, backend)
    schedule_used = epsilon_schedule(method, schedule, epsilon, schedule_scale, epsilon_floor)
    from mcrl import _adaptive  # --step-size, --window, ... and drifting envs: docs/nonstationary.md

    adaptive = {"step_size": step_size, "window": window, "normalise_returns": normalise_returns,
                "exploration": exploration, "ucb_c": ucb_c}
    if _adaptive.adaptive_requested(env, adaptive):
        adaptive_options = _adaptive.options_from_cli(
            env, method.value, adaptive, schedule=schedule_used,
            epsilon_given=epsilon is not None or epsilon_floor is not None or schedule is not Schedule.constant,
            streams=streams, backend=backend.value, gamma=gamma, max_steps=max_steps,
            recorded=run_dir is not None or resume is not None)
        if seeds > 1 or executor is not None:
            from mcrl._multiseed import ADAPTIVE, scaled_control

            result = scaled_control(env, ADAPTIVE, episodes, seeds=seeds, executor=executor, ray_address=ray_address,
                                    json_output=json_output, exact=exact, plot=plot, save_policy=save_policy,
                                    seed=seed, **adaptive_options)
            if result is None:
                return
        else:
            with episode_progress(f"adaptive on-policy on {env.id}", episodes) as progress:
                result = _adaptive.run_adaptive_control(env, episodes, seed=seed, progress=progress,
                                                        **adaptive_options)
    elif seeds > 1 or executor is not None:  # multi-seed runs and executors: mcrl._multiseed (docs/scaling.md)
        from mcrl._multiseed import scaled_control

        learner_options = {} if schedule_used is None else {"schedule": schedule_used}
        result = scaled_control(env, method.value, episodes, seeds=seeds, executor=executor, ray_address=ray_address,
                                json_output=json_output, exact=exact, plot=plot, save_policy=save_policy, seed=seed,
                                gamma=gamma, max_steps=max_steps, backend=backend.value, **learner_options,
                                **streams_argument(streams))
        if result is None:
            return
    else:
        result = run_control(env, method, episodes, seed=seed, gamma=gamma, schedule=schedule_used,
                             max_steps=max_steps, backend=backend, streams=streams,
                             progress_label=f"{method.value} on {env.id}", run_dir=run_dir,
                             checkpoint_every=checkpoint_every, resume=resume, tensorboard=tensorboard)
    optimal, summary = control_exact(env, result, gamma, exact)
    document = out.control_document(env, result, seed, summary)
    if run_dir is not None or resume is not None:  # the record's figures; its diagnostics' warnings on stderr
        document["run_dir"] = _run_records.finish_cli_record(resume or run_dir, env, result, optimal, warn)
    if save_policy is not None:
        from mcrl._policy_files import save_policy as write_policy

        document["policy_file"] = write_policy(result.policy, save_policy, env_id=env.id)
    if plot is not None:
        document["figures"] = write_figures("control", env, result, plot, optimal)
    if isinstance(result, _adaptive.AdaptiveControlResult):
        _adaptive.extend_control_document(document, env, result, plot)
    if json_output:
        emit_json(document)
        return
    console = Console()
    print_control(console, env, result, optimal, summary)
    if save_policy is not None:
        say(console, f"saved the policy to {document['policy_file']}")
    print_figures(console, document.get("figures", []))


@app.command()
def predict(
    env_id: EnvArgument,
    policy: PolicyOption,
    method: Annotated[PredictionMethod, typer.Option(help="Average the first or every visit's return.")]
    = PredictionMethod.first_visit,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to simulate.")] = 100_000,
    seed: Seed = 0,
    gamma: Gamma = 1.0,
    target: Annotated[Target, typer.Option(help="Estimate state values v or action values q.")] = Target.v,
    step_size: Annotated[float | None, typer.Option(
        help="A constant step size alpha in (0, 1] instead of sample averages.")] = None,
    env_option: EnvOptions = None,
    backend: BackendOption = Backend.auto,
    max_steps: MaxSteps = None,
    streams: Streams = None,
    plot: PlotDir = None,
    exact: Annotated[bool, typer.Option(
        help="Compare with the policy's exact values when the env has a model.")] = True,
    json_output: JsonFlag = False,
    seeds: SeedsOption = 1,
    executor: ExecutorOption = None,
    ray_address: RayAddress = None,
    run_dir: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Record the run in this new folder: config.json, result.npz, figures, diagnostics "
                            "(docs/run-records.md).")] = None,
    variance_reduction: Annotated[str, typer.Option(
        metavar="{none,antithetic,qmc,baseline,td}", help="Estimate the start value and first-visit v with a "
        "variance-reduction method and report its VRF against plain MC (docs/variance-reduction.md).")] = "none",
    replications: Annotated[int, typer.Option(
        min=2, help="With --variance-reduction qmc: independent Sobol scramblings.")] = 32,
) -> None:
    """Estimate a policy's values by Monte Carlo prediction and compare them with the exact values."""
    from mcrl._policy_files import policy_from_spec
    from mcrl._prediction import predict_policy

    env = make_env(env_id, env_option, backend)
    pi = policy_from_spec(policy, env)
    if run_dir is not None:  # mcrl._run_records (docs/run-records.md)
        from mcrl._run_records import check_prediction_record

        check_prediction_record(run_dir, seeds > 1 or executor is not None or variance_reduction != "none")
    if variance_reduction != "none":  # mcrl._cli_variance (docs/variance-reduction.md)
        from mcrl._cli_variance import refuse_unsupported_options, run_variance_reduced_prediction

        refuse_unsupported_options(variance_reduction, {
            "--method every-visit": method is not PredictionMethod.first_visit, "--target q": target is not Target.v,
            "--step-size": step_size is not None, "--plot": plot is not None,
            "--backend gymnasium": backend is Backend.gymnasium, "--seeds": seeds > 1,
            "--executor": executor is not None})
        return run_variance_reduced_prediction(env, pi, policy, variance_reduction, episodes, seed=seed, gamma=gamma,
                                               max_steps=max_steps, streams=streams_argument(streams),
                                               replications=replications, exact=exact, json_output=json_output)
    options = dict(method=method.value, target=target.value, gamma=gamma, step_size=step_size, max_steps=max_steps,
                   backend=backend.value, **streams_argument(streams))
    if seeds > 1 or executor is not None:  # multi-seed runs and executors: mcrl._multiseed (docs/scaling.md)
        from mcrl._multiseed import scaled_predict

        result = scaled_predict(env, pi, policy, episodes, seeds=seeds, executor=executor, ray_address=ray_address,
                                json_output=json_output, exact=exact, plot=plot, seed=seed, **options)
        if result is None:
            return
    else:
        with spinner(f"{method.value} prediction on {env.id}"):
            result = predict_policy(env, pi, episodes, seed=seed, **options)
    require_visited_defined(pi, result.visits)
    solution, exact_values, errors = prediction_exact(env, pi, result, gamma, exact)
    document = out.prediction_document(env, policy, seed, result, errors)
    if run_dir is not None:
        from mcrl._run_records import record_prediction

        document["run_dir"] = record_prediction(run_dir, env, policy, pi, result, solution, seed=seed,
                                                n_episodes=episodes, options=options, warn=warn)
    if plot is not None:
        document["figures"] = write_figures("prediction", env, result, plot, solution)
    if json_output:
        emit_json(document)
        return
    console = Console()
    print_prediction(console, env, result, exact_values, errors)
    print_figures(console, document.get("figures", []))


@app.command()
def compare(
    env_id: EnvArgument,
    policies: Annotated[str, typer.Option(metavar="A,B", help="Two policies, e.g. stick20,stick17.")],
    episodes: Annotated[int, typer.Option(min=2, help="Episodes per policy.")] = 100_000,
    crn: Annotated[bool, typer.Option(help="Common random numbers (paired episodes) or independent streams.")] = True,
    seed: Seed = 0,
    gamma: Gamma = 1.0,
    env_option: EnvOptions = None,
    max_steps: MaxSteps = None,
    streams: Streams = None,
    exact: Annotated[bool, typer.Option(help="Show the exact difference when the env has a model.")] = True,
    json_output: JsonFlag = False,
) -> None:
    """Compare two policies' start values: the paired difference on common random numbers, with its VRF."""
    from mcrl._cli_variance import run_comparison

    run_comparison(make_env(env_id, env_option), policies, episodes, crn=crn, seed=seed, gamma=gamma,
                   max_steps=max_steps, streams=streams_argument(streams), exact=exact, json_output=json_output)


@app.command("exact")
def exact_command(
    env_id: EnvArgument,
    policy: Annotated[str | None, typer.Option(
        metavar="P", help="Evaluate this policy instead of solving for the optimal one.")] = None,
    gamma: Gamma = 1.0,
    env_option: EnvOptions = None,
    json_output: JsonFlag = False,
) -> None:
    """Exact values by dynamic programming: the optimal policy, or the values of --policy."""
    env = make_env(env_id, env_option)
    if env.model is None:
        raise McrlInputError(f"{env.id} has no exact model, so its values cannot be computed exactly")
    from mcrl._exact import evaluate_policy, solve_optimal

    with spinner("solving the exact model"):
        if policy is None:
            solution = solve_optimal(env.model, gamma)
        else:
            from mcrl._policy_files import policy_from_spec

            solution = evaluate_policy(env.model, policy_from_spec(policy, env), gamma)
        states = out.reachable_observations(env.model)
    document = out.exact_document(env, solution, states, policy)
    if json_output:
        emit_json(document)
        return
    console = Console()
    what = "optimal policy" if policy is None else f"policy {policy}"
    say(console, f"{env.id}, {what}, gamma {gamma:g}: expected return from the start states "
                 f"{solution.start_value:+.6f}")
    if out.is_blackjack(env):
        for row in out.blackjack_exact_tables(solution):
            console.print(row)
        for row in out.blackjack_value_tables(solution.v, None):
            console.print(row)
    else:
        print_rows(console, out.exact_table(env, solution, states))


@app.command()
def simulate(
    env_id: EnvArgument,
    policy: Annotated[str, typer.Option(
        "--behavior", "--policy", metavar="P",
        help="The behaviour policy that acts and whose action probabilities are logged (behavior_prob): a "
             "built-in (uniform, random, stick12..stick21) or a .json/.parquet policy file. --policy is an "
             "alias.")],
    out_path: Annotated[Path, typer.Option("--out", metavar="FILE.parquet", help="Episode log to write.")],
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to simulate.")] = 1000,
    seed: Seed = 0,
    env_option: EnvOptions = None,
    backend: BackendOption = Backend.auto,
    max_steps: MaxSteps = None,
    streams: Streams = None,
    json_output: JsonFlag = False,
) -> None:
    """Simulate a behaviour policy and write the episodes as a Parquet log (docs/log-format.md)."""
    from mcrl._logs import write_episodes
    from mcrl._policy_files import policy_from_spec
    from mcrl._simulate import simulate as simulate_episodes

    env = make_env(env_id, env_option, backend)
    pi = policy_from_spec(policy, env)
    with spinner(f"simulating {policy} on {env.id}"):
        batch = simulate_episodes(env, pi, episodes, seed=seed, max_steps=max_steps, backend=backend.value,
                                  **streams_argument(streams))
    pi.require_defined(batch.state, " (the simulated episodes visited it)")
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise McrlInputError(f"--out {out_path}: cannot create its folder ({error.strerror})") from None
    path = write_episodes(batch, out_path, env_id=env.id, env_options=env.options)
    document = {"episodes": batch.n_episodes, "steps": batch.n_steps, "path": str(path),
                "n_truncated": batch.n_truncated}
    if json_output:
        emit_json(document)
        return
    say(Console(), f"wrote {batch.n_episodes:,} episodes ({batch.n_steps:,} steps, {batch.n_truncated:,} "
                   f"truncated) to {path}")


class RewardModel(StrEnum):
    auto = "auto"
    env = "env"
    fitted = "fitted"


@app.command()
def evaluate(
    logs: Annotated[Path, typer.Argument(
        metavar="LOGS", help="Logged episodes: a .parquet file or a folder of them, a .csv, or JSON Lines (.jsonl); "
                             "CSV and JSON Lines may be compressed (.gz, .bz2, .zst).")],
    target: Annotated[str | None, typer.Option(
        metavar="P", help="The target policy: a built-in (uniform, random, stick12..stick21) or a .json/.parquet "
                          "policy file, over the env of --env or of the logs' metadata.")] = None,
    target_column: Annotated[str | None, typer.Option(
        metavar="COL", help="Instead of --target: the logs' precomputed target probabilities (target_prob) or "
                            "log-probabilities (target_logp) of the logged actions; rename a column with "
                            "--column target_prob=NAME.")] = None,
    env_id: Annotated[str | None, typer.Option(
        "--env", metavar="ENV", help="The environment of the logs (default: the one their metadata records).")]
    = None,
    env_option: EnvOptions = None,
    column: Annotated[list[str] | None, typer.Option(
        metavar="CANON=NAME", help="The logs' name of a standard column (repeatable): --column episode_id=session "
                                   "--column behavior_prob=propensity.")] = None,
    estimators: Annotated[str | None, typer.Option(
        metavar="LIST", help="Comma-separated estimators: on-policy, ois, wis, pdis, wpdis, dr, wdr, and the "
                             "expected per-decision epdis, wepdis (--target only; normal intervals). Default: "
                             "ois,wis,pdis,wpdis,dr,wdr with a policy, without dr,wdr with --target-column, ois with "
                             "--ci bernstein or hcope.")] = None,
    reward_model: Annotated[RewardModel | None, typer.Option(
        help="Expected rewards of epdis / wepdis: env (the environment's exact model), fitted (mean rewards "
             "cross-fitted on the logs with --seed), auto (env when it has a model, else fitted). Default auto.")]
    = None,
    ci: Annotated[IntervalMethod | None, typer.Option(
        "--ci", help="Confidence interval: episode bootstrap (BCa or percentile), Student t, empirical Bernstein, "
                     "or the one-sided high-confidence lower bound (hcope). Default bootstrap-bca; t with --stream "
                     "(its only method).")] = None,
    confidence: Annotated[float, typer.Option(help="Level of the intervals, in (0, 1).")] = 0.95,
    gamma: Gamma = 1.0,
    clip: Annotated[float | None, typer.Option(
        metavar="C", help="Clip every per-step ratio pi/b at C > 0 (lowers variance, adds a bias that the output "
                          "states).")] = None,
    truncate: Annotated[float | None, typer.Option(
        metavar="W", help="Cap the cumulative importance weights at W > 0 (bias stated in the output).")] = None,
    return_range: Annotated[str | None, typer.Option(
        metavar="LOW,HIGH", help="Bounds of an episode's return for --ci bernstein / hcope (default: the logs' "
                                 "smallest and largest return).")] = None,
    resamples: Annotated[int, typer.Option(min=100, help="Bootstrap resamples.")] = 2000,
    compare: Annotated[str | None, typer.Option(
        metavar="P2", help="A second target policy: both values and a paired interval of target - P2.")] = None,
    compare_estimator: Annotated[str, typer.Option(
        metavar="E", help="The estimator of the comparison.")] = "wis",
    on_bad_episode: Annotated[BadEpisode, typer.Option(
        help="error: stop at the first bad row; skip: set bad episodes aside in a quarantine file and count "
             "them.")] = BadEpisode.error,
    quarantine: Annotated[Path | None, typer.Option(
        metavar="FILE.parquet", help="Quarantine file of --on-bad-episode skip (default: quarantine.parquet in the "
                                     "--report folder, else LOGS.quarantine.parquet beside the logs).")] = None,
    report: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Write PNG plots and an index.html report into this folder.")] = None,
    stream: Annotated[bool, typer.Option(
        "--stream", help="Evaluate in one pass over the log's row groups and files, in memory that does not grow "
                         "with the log: t intervals only, no --compare or --report (docs/ope-scale.md).")] = False,
    seed: Seed = 0,
    json_output: JsonFlag = False,
    seeds: SeedsOption = 1,
    executor: Annotated[ExecutorName | None, typer.Option(
        "--executor", help="Evaluate the files of a Parquet folder as partitions on local (this machine's cores) or "
                           "ray (pip install 'mcrl\\[ray]'); with --seeds, where the seeds run.")] = None,
    ray_address: RayAddress = None,
) -> None:
    """Off-policy evaluation: estimate a target policy's value from logged episodes, with intervals and
    diagnostics."""
    import time

    from mcrl.ope._loading import load_for_evaluation

    started = time.perf_counter()
    if (target is None) == (target_column is None):
        raise McrlInputError("give the target policy: either --target P or --target-column COL")
    names = out.column_mapping(column or [])
    expected = out.check_expected_options(estimators, column_target=target_column is not None, stream=stream,
                                          scaled=seeds > 1 or executor is not None,
                                          compare_estimator=compare_estimator,
                                          reward_model=reward_model and reward_model.value, clip=clip,
                                          truncate=truncate)
    if seeds > 1 or executor is not None:  # multi-seed runs and partitioned evaluation: docs/scaling.md
        from mcrl.ope._partitioned import scaled_evaluate

        unsupported = {"--compare": compare, "--report": report, "--quarantine": quarantine, "--stream": stream,
                       "--on-bad-episode skip": on_bad_episode is BadEpisode.skip}
        return scaled_evaluate(logs, target=target, target_column=target_column, env_id=env_id, env_option=env_option,
                               names=names, estimators=estimators, ci=ci, confidence=confidence, gamma=gamma,
                               clip=clip, truncate=truncate, return_range=return_range, resamples=resamples,
                               seed=seed, seeds=seeds, executor=executor, ray_address=ray_address,
                               json_output=json_output, unsupported=unsupported)
    if stream:
        check_streaming_options(ci, compare, report)
    ci = ci or (IntervalMethod.t if stream else IntervalMethod.bootstrap_bca)
    chosen = out.chosen_estimators(estimators, target_column is not None, ci.value)
    bounds = out.parsed_return_range(return_range)
    check_evaluation_options(chosen, ci, confidence, clip, truncate, target_column is not None,
                             compare_estimator if compare is not None else None)
    if compare is not None and target is None:
        raise McrlInputError("--compare needs --target (a policy), not --target-column")
    env, recorded = evaluation_env(logs, env_id, env_option, needed=target is not None)
    requested = (reward_model or RewardModel.auto).value if expected else None
    reward_env = out.expected_reward_env(requested, env) if expected else None
    quarantine_path = quarantine_file(logs, quarantine, report) if on_bad_episode is BadEpisode.skip else None
    policies = {}
    if target is not None:
        from mcrl._policy_files import policy_from_spec

        policies = {"target": policy_from_spec(target, policy_spaces(logs, env, recorded, target))}
        if compare is not None:
            policies["compare"] = policy_from_spec(compare, policy_spaces(logs, env, recorded, compare))
    scored_by = policies["target"] if target is not None else out.target_column_spec(target_column)
    if stream:
        document = stream_evaluation(logs, scored_by, chosen, env, started, names=names, quarantine=quarantine_path,
                                     on_bad_episode=on_bad_episode, confidence=confidence, gamma=gamma, clip=clip,
                                     truncate=truncate, seed=seed)
        print_or_emit_evaluation(document, json_output)
        return
    with spinner(f"reading {logs}"):
        loaded = load_for_evaluation(logs, scored_by, columns=names or None, on_bad_episode=on_bad_episode.value,
                                     quarantine_path=quarantine_path, env=env)
    timings = {"load": time.perf_counter() - started}
    options = dict(ci=ci.value, confidence=confidence, gamma=gamma, clip=clip, truncate=truncate,
                   n_resamples=resamples)
    estimates, comparison, diagnostics = run_evaluation(loaded.data, chosen, options, bounds, policies, seed,
                                                        compare_estimator, timings, (requested, reward_env))
    seconds = time.perf_counter() - started
    settings = {"estimators": list(chosen), **options, "return_range": bounds, "seed": seed,
                "on_bad_episode": on_bad_episode.value, "columns": names,
                "compare_estimator": compare_estimator if compare is not None else None, "stream": False,
                "reward_model": requested}
    document = out.evaluation_document(logs, env, loaded, estimates, comparison, diagnostics, seconds, timings,
                                       settings, compare)
    if report is not None:
        start = time.perf_counter()
        document["report"] = write_evaluation_report(report, document, loaded.data, clip, truncate)
        document["timings"]["report"] = time.perf_counter() - start
    print_or_emit_evaluation(document, json_output)


def print_or_emit_evaluation(document: dict[str, Any], json_output: bool) -> None:
    """The JSON document on stdout (warnings on stderr), or the tables."""
    if json_output:
        for item in document["warnings"]:
            say(stderr, f"warning: {item['message']}")
        emit_json(document)
        return
    print_evaluation(Console(), document)


STREAMING_REFUSALS = {
    "ci": "--stream gives Student t intervals only (from sums of fixed size); --ci {ci} needs every episode in "
          "memory: use --ci t, or drop --stream",
    "compare": "--compare is not available with --stream: its paired interval needs both targets' terms for every "
               "episode in memory; drop --stream",
    "report": "--report is not available with --stream: its weight figure needs every episode's importance weight, "
              "which streaming does not keep; drop --stream",
}


def check_streaming_options(ci: IntervalMethod | None, compare: str | None, report: Path | None) -> None:
    """McrlInputError naming the first option ``--stream`` cannot honour (docs/ope-scale.md)."""
    if ci is not None and ci is not IntervalMethod.t:
        raise McrlInputError(STREAMING_REFUSALS["ci"].format(ci=ci.value))
    if compare is not None:
        raise McrlInputError(STREAMING_REFUSALS["compare"])
    if report is not None:
        raise McrlInputError(STREAMING_REFUSALS["report"])


def stream_evaluation(logs: Path, scored_by, chosen: tuple[str, ...], env, started: float, *, names, quarantine,
                      on_bad_episode: BadEpisode, confidence: float, gamma: float, clip: float | None,
                      truncate: float | None, seed: int) -> dict[str, Any]:
    """The document of ``mcrl evaluate --stream`` (the keys of the in-memory path) from
    :func:`mcrl.ope._streaming.evaluate_log`."""
    import time
    from types import SimpleNamespace

    from mcrl.ope._streaming import evaluate_log

    with spinner(f"streaming {logs}"):
        result = evaluate_log(logs, scored_by, chosen, columns=names or None, on_bad_episode=on_bad_episode.value,
                              quarantine_path=quarantine, env=env, gamma=gamma, clip=clip, truncate=truncate,
                              confidence=confidence)
    seconds = time.perf_counter() - started
    episodes = SimpleNamespace(n_episodes=result.n_episodes, n_steps=result.n_steps)
    loaded = SimpleNamespace(data=SimpleNamespace(target_name=result.target_name, episodes=episodes),
                             **{key: getattr(result, key) for key in ("format", "files", "n_rows", "n_episodes_read",
                                                                      "skipped", "quarantine_path",
                                                                      "behavior_policy_ids")})
    settings = {"estimators": list(chosen), "ci": "t", "confidence": confidence, "gamma": gamma, "clip": clip,
                "truncate": truncate, "n_resamples": None, "return_range": None, "seed": seed,
                "on_bad_episode": on_bad_episode.value, "columns": names, "compare_estimator": None, "stream": True,
                "reward_model": None}
    document = out.evaluation_document(logs, env, loaded, result.estimates, None, result.diagnostics, seconds,
                                       {"stream": result.seconds}, settings, None)
    document["passes"] = result.passes
    return document


def check_evaluation_options(chosen: tuple[str, ...], ci: IntervalMethod, confidence: float, clip: float | None,
                             truncate: float | None, column_target: bool, compare_estimator: str | None) -> None:
    """McrlInputError for options the estimators would refuse, before a possibly large log is read."""
    from mcrl.ope._estimators import DOUBLY_ROBUST, check_estimators, check_threshold
    from mcrl.ope._intervals import BOUNDED_ESTIMATORS, check_confidence

    standard, _ = out.split_estimators(chosen)
    if standard:
        check_estimators(standard)
    check_confidence(confidence)
    check_threshold(clip, "--clip")
    check_threshold(truncate, "--truncate")
    if ci in (IntervalMethod.bernstein, IntervalMethod.hcope):
        unbounded = [name for name in chosen if name not in BOUNDED_ESTIMATORS]
        if unbounded:
            raise McrlInputError(f"--ci {ci.value} needs per-episode terms of known range: it applies to "
                                 f"{' and '.join(BOUNDED_ESTIMATORS)}, not {', '.join(unbounded)}")
    if column_target and any(name in DOUBLY_ROBUST for name in chosen):
        raise McrlInputError("dr and wdr need the target policy's probabilities in every state (--target P), not "
                             "only those of the logged actions (--target-column)")
    if compare_estimator is not None:
        check_estimators((compare_estimator,))
        if ci in (IntervalMethod.bernstein, IntervalMethod.hcope):
            raise McrlInputError(f"--compare gives paired bootstrap or t intervals, not --ci {ci.value}")


def run_evaluation(data, chosen, options, bounds, policies, seed, compare_estimator, timings,
                   reward_model=(None, None)):
    """``(estimates, comparison or None, diagnostics)`` of the loaded logs; adds the stages' seconds to ``timings``.
    ``reward_model``: ``(--reward-model, the env whose model gives rbar or None)`` of the expected estimators."""
    import time

    from mcrl._rng import spawn_generators
    from mcrl.ope._data import OffPolicyBatch
    from mcrl.ope._diagnostics import diagnose
    from mcrl.ope._intervals import compare_targets, evaluate_estimators

    estimates_rng, compare_rng = spawn_generators(seed, 2)
    standard, expected = out.split_estimators(chosen)
    start = time.perf_counter()
    estimates = {}
    if standard:
        with spinner(f"estimating {', '.join(standard)} with {options['ci']} intervals"):
            estimates = evaluate_estimators(data, standard, return_range=bounds, rng=estimates_rng, **options)
    if expected:
        estimates |= expected_estimates(data, expected, options, seed, *reward_model)
    estimates = {name: estimates[name] for name in chosen}
    timings["estimates"] = time.perf_counter() - start
    comparison = None
    if "compare" in policies:
        start = time.perf_counter()
        with spinner(f"comparing {policies['target'].name} with {policies['compare'].name}"):
            other = OffPolicyBatch.from_policy(data.episodes, policies["compare"])
            comparison = compare_targets(data, other, compare_estimator, rng=compare_rng, **options)
        timings["comparison"] = time.perf_counter() - start
    start = time.perf_counter()
    with spinner("diagnostics"):
        diagnostics = diagnose(data, gamma=options["gamma"], clip=options["clip"], truncate=options["truncate"])
    timings["diagnostics"] = time.perf_counter() - start
    return estimates, comparison, diagnostics


def expected_estimates(data, names: tuple[str, ...], options: dict[str, Any], seed: int, requested: str,
                       reward_env) -> dict[str, dict[str, Any]]:
    """The ``estimates`` entries of epdis / wepdis (:func:`mcrl.ope._expected.expected_per_decision`); a fitted
    table is cross-fitted on halves drawn with ``SeedSequence(seed).spawn(3)[2]``, a stream of its own."""
    import numpy as np

    from mcrl.ope._expected import expected_per_decision

    halves_seed = None if reward_env is not None else np.random.SeedSequence(seed).spawn(3)[2]
    seed_record = None if halves_seed is None else {"entropy": seed, "spawn_key": list(halves_seed.spawn_key)}
    source = "the env's model" if reward_env is not None else "a cross-fitted table"
    records = {}
    with spinner(f"estimating {', '.join(names)} with {source}"):
        for name in names:
            result = expected_per_decision(data, weighted=name == "wepdis", gamma=options["gamma"], env=reward_env,
                                           seed=halves_seed, confidence_level=options["confidence"])
            records[name] = out.expected_record(result, requested=requested, ci=options["ci"], seed=seed_record,
                                                n_truncated=data.episodes.n_truncated)
    return records


def evaluation_env(logs: Path, env_id: str | None, env_option: list[str] | None, needed: bool):
    """``(env, recorded)``: the env of ``--env``, else (when a policy needs one) the env the logs' metadata records
    if this machine knows it, else None; and the spaces that metadata records (None without it), which a policy is
    read over when there is no env (:func:`policy_spaces`)."""
    if env_id is not None:
        return make_env(env_id, env_option), None
    if env_option:
        raise McrlInputError("--env-option needs --env")
    if not needed:
        return None, None
    from mcrl.envs._registry import is_known_environment, make

    recorded = out.recorded_spaces(logs)
    if recorded is not None and recorded.id is not None:
        try:
            return make(recorded.id, **(recorded.options or {})), recorded
        except McrlInputError:
            if is_known_environment(recorded.id):
                raise  # a known env with bad options
    return None, recorded


def policy_spaces(logs: Path, env, recorded, spec: str):
    """What the policy ``spec`` is read over (a ``state_space``, ``n_actions`` and ``id``): ``env``, else the spaces
    the logs' metadata records (``recorded``: logs of an environment this machine does not know, such as a
    production system's), else those the policy file records (logs without metadata: CSV, JSON Lines)."""
    from mcrl._policy_files import recorded_policy_spaces

    if env is not None:
        return env
    if recorded is not None:
        return recorded
    own = recorded_policy_spaces(spec)
    if own is not None:
        return out.RecordedSpaces(*own)
    raise McrlInputError(f"{logs}: the logs record no environment; name it with --env to read the target policy "
                         f"{spec!r} (or give a policy file that records its state space, as mcrl.save_policy writes)")


def quarantine_file(logs: Path, given: Path | None, report: Path | None) -> Path:
    """Where skipped episodes go: ``given``, else ``quarantine.parquet`` in the report folder, else beside the logs."""
    if given is not None:
        return given
    if report is not None:
        try:
            report.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise McrlInputError(f"report folder {report}: {error.strerror or error}") from None
        return report / "quarantine.parquet"
    return logs.parent / f"{out.log_stem(logs)}.quarantine.parquet"


def write_evaluation_report(report: Path, document: dict[str, Any], data, clip, truncate) -> dict[str, Any]:
    """Write the report folder; its files for the ``"report"`` entry of the document."""
    import shlex

    from mcrl.ope._report import episode_log_weights, write_report

    with spinner(f"writing the report to {report}"):
        log_w = episode_log_weights(data, clip=clip, truncate=truncate)
        paths = write_report(report, document, log_w,
                             command=shlex.join(["mcrl", *sys.argv[1:]]))
    return {"index": str(paths["index"]), "figures": [str(p) for key, p in paths.items() if key != "index"]}


def print_evaluation(console: Console, document: dict[str, Any]) -> None:
    say(console, out.evaluation_headline(document))
    console.print(out.estimates_table(document["estimates"]))
    for line in out.expected_lines(document["estimates"]):
        say(console, line)
    if document.get("comparison"):
        console.print(out.comparison_table(document["comparison"]))
    console.print(out.diagnostics_table(document["diagnostics"]))
    for item in document["warnings"]:
        console.print(f"[bold yellow]warning[/] [dim]{item['code']}[/]: ", end="")
        say(console, item["message"])
    if document["behavior_policy_ids"]:
        counts = ", ".join(f"{name} ({n:,})" for name, n in document["behavior_policy_ids"].items())
        say(console, f"episodes per behaviour policy: {counts}")
    skipped = document["skipped"]
    if skipped["n_episodes"]:
        say(console, f"set aside {skipped['n_episodes']:,} episodes ({skipped['n_rows']:,} rows) in "
                     f"{skipped['quarantine']}")
    if "report" in document:
        say(console, f"wrote the report {document['report']['index']}")


@app.command()
def demo(
    out_dir: Annotated[Path, typer.Option("--out", metavar="DIR", help="Folder for the figures.")]
    = Path("mcrl-output"),
    episodes: Annotated[int, typer.Option(min=1, help="Episodes of MC exploring starts.")]
    = DEMO_CONTROL_EPISODES,
    prediction_episodes: Annotated[int, typer.Option(min=1, help="Episodes of first-visit prediction.")]
    = DEMO_PREDICTION_EPISODES,
    seed: Seed = 0,
    json_output: JsonFlag = False,
) -> None:
    """Sutton & Barto ch. 5 on Blackjack-v1: MC ES (Figure 5.2) and first-visit prediction (Figure 5.1)."""
    from mcrl._control import mc_exploring_starts
    from mcrl._policy_files import policy_from_spec
    from mcrl._prediction import predict_policy

    env = make_env(out.BLACKJACK_ID, [])
    console = Console(stderr=json_output)
    pi = policy_from_spec(DEMO_POLICY, env)
    # Compile (or load from numba's cache) before the timed runs, so episodes/s measures the runs themselves.
    with spinner("compiling kernels (cached on disk after the first run)"):
        mc_exploring_starts(env, 1000, seed=seed)
        predict_policy(env, pi, 1000, seed=seed)
    result = run_control(env, ControlMethod.es, episodes, seed=seed, gamma=1.0, schedule=None,
                         max_steps=None, backend=Backend.auto, streams=None,
                         progress_label="MC exploring starts on Blackjack-v1")
    optimal, summary = control_exact(env, result, 1.0, True)
    if not json_output:
        console.rule("Monte Carlo ES (Sutton & Barto Figure 5.2)")
        print_control(console, env, result, optimal, summary)
    with spinner(f"first-visit prediction of {DEMO_POLICY}"):
        prediction = predict_policy(env, pi, prediction_episodes, seed=seed)
    policy_values, exact_values, errors = prediction_exact(env, pi, prediction, 1.0, True)
    if not json_output:
        console.rule(f"first-visit prediction of {DEMO_POLICY} (Sutton & Barto Figure 5.1)")
        print_prediction(console, env, prediction, exact_values, errors)
    figures = write_figures("control", env, result, out_dir, optimal)
    figures += write_figures("prediction", env, prediction, out_dir, policy_values)
    if json_output:
        emit_json({
            "control": out.control_document(env, result, seed, summary),
            "prediction": out.prediction_document(env, DEMO_POLICY, seed, prediction, errors),
            "figures": figures,
        })
        return
    print_figures(console, figures)


@app.command()
def reproduce(
    name: Annotated[str, typer.Argument(metavar="NAME", help="fig5.1, fig5.2, fig5.3, fig5.4, racetrack or all.")],
    out_dir: Annotated[Path, typer.Option("--out", metavar="DIR", help="Folder for the PNG and JSON files.")]
    = Path("mcrl-reproductions"),
    runs: Annotated[int | None, typer.Option(min=1, help="Independent runs of fig5.3 (default 100) and fig5.4 "
                                                         "(default 10).")] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Episode budget (per run; racetrack: per track).")]
    = None,
    seed: Seed = 0,
    json_output: JsonFlag = False,
) -> None:
    """Reproduce a figure of Sutton & Barto chapter 5 and compare it with the published result."""
    from mcrl._cli_reproduce import run_reproduce

    run_reproduce(name, out_dir, runs, episodes, seed, json_output)


@app.command()
def envs(json_output: JsonFlag = False) -> None:
    """List the environments mcrl knows (any finite Gymnasium env works too)."""
    from mcrl.envs._registry import list_environments

    entries = list_environments()
    if json_output:
        emit_json({"environments": [{"id": env_id, "summary": summary} for env_id, summary in entries]})
        return
    Console().print(out.environment_table(entries))


app.command("diagnose")(diagnose_command)  # mcrl diagnose RUN_DIR: convergence diagnostics (mcrl._cli_diagnose)


# --------------------------------------------------------------------------------------------------- entry


def one_line(text: str) -> str:
    """``text`` on one line: its lines joined by spaces, terminal colour codes removed."""
    plain = re.sub(r"\x1b\[[0-9;]*m", "", str(text))
    return " ".join(part.strip() for part in plain.splitlines() if part.strip())


def fail(message: str) -> None:
    """Print ``error: <message>`` as one line on stderr and exit with status 2."""
    sys.stderr.write(f"error: {one_line(message)}\n")
    sys.stderr.flush()
    raise SystemExit(INPUT_ERROR_STATUS)


def run(argv: list[str] | None) -> int:
    """Run one command; its exit status, or SystemExit(2) after the ``error:`` line for bad input."""
    command = typer.main.get_command(app)
    try:
        status = command.main(args=argv, prog_name="mcrl", standalone_mode=False)
    except McrlInputError as error:
        fail(str(error))
    except typer.TyperException as error:  # click's usage errors (typer vendors click)
        if type(error).__name__ == "NoArgsIsHelpError":  # the help was printed already
            raise SystemExit(INPUT_ERROR_STATUS) from None
        fail(error.format_message())
    except typer.Abort:
        sys.stderr.write("aborted\n")
        raise SystemExit(INTERRUPTED_STATUS) from None
    return status if isinstance(status, int) else 0


def main(argv: list[str] | None = None) -> None:
    """The ``mcrl`` program: bad input exits with status 2 and one ``error:`` line; bugs keep their traceback.

    Python warnings raised by the libraries (Gymnasium's deprecation notices, ...) are held back and printed
    as ``warning:`` lines at the end, except after bad input, whose output is the ``error:`` line alone.
    """
    with warnings.catch_warnings(record=True) as caught:
        try:
            status = run(argv)
        except SystemExit as exit_request:
            if exit_request.code != INPUT_ERROR_STATUS:
                show_warnings(caught)
            raise
        except BaseException:
            show_warnings(caught)
            raise
    show_warnings(caught)
    raise SystemExit(status)


def show_warnings(caught: list[warnings.WarningMessage]) -> None:
    for message in caught:
        say(stderr, f"warning: {one_line(str(message.message))}")


if __name__ == "__main__":
    main()
