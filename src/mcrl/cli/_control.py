"""``mcrl control ENV``: Monte Carlo control, and with it the run folder options (``--run-dir``,
``--checkpoint-every``, ``--resume``, ``--tensorboard``) and the adaptive learner's (``--step-size``, ``--window``,
``--normalise-returns``, ``--exploration``, ``--ucb-c``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mcrl._core.errors import McrlInputError
from mcrl.cli import _render as out
from mcrl.cli._console import (
    RAISE_THE_LIMIT,
    emit_json,
    episode_progress,
    exact_or_warning,
    print_figures,
    print_rows,
    rate_text,
    rich_console,
    say,
    spinner,
    warn,
    warn_if_cut,
    write_figures,
)
from mcrl.cli._options import (
    MAX_COUNT,
    Backend,
    BackendOption,
    ConfidenceLevel,
    ControlMethod,
    EnvOptions,
    ExecutorOption,
    Exploration,
    Gamma,
    JsonFlag,
    MaxSteps,
    PlotDir,
    RayAddress,
    ReturnNormalisation,
    Schedule,
    Seed,
    SeedsOption,
    Streams,
    check_executor_options,
    check_not_an_input,
    check_policy_output,
    epsilon_schedule,
    make_env,
    number_in,
    streams_argument,
)

if TYPE_CHECKING:
    from rich.console import Console

    from mcrl.control._adaptive import AdaptiveControlResult
    from mcrl.control._rounds import ControlConfig
    from mcrl.control._schedules import EpsilonSchedule
    from mcrl.control._tabular import ControlResult
from mcrl.envs._base import Environment


def run_control(env, method: ControlMethod, episodes: int, *, seed: int, gamma: float, schedule, max_steps,
                backend: Backend, streams: int | None, progress_label: str, run_dir: Path | None = None,
                checkpoint_every: int | None = None, resume: Path | None = None, tensorboard: bool = False):
    from mcrl.runs._learners import mc_exploring_starts, mc_off_policy, mc_on_policy

    if resume is not None:
        from mcrl.cli._control import resume_for_cli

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
    from mcrl.exact._solvers import evaluate_policy, solve_optimal

    with spinner("solving the exact model"):
        optimal = exact_or_warning(lambda: solve_optimal(env.model, gamma), "optimal policy")
        if optimal is None:
            return None, None
        try:
            learned = evaluate_policy(env.model, result.policy.probs, gamma, exploring_starts=result.method == "es")
        except McrlInputError:
            learned = None  # a greedy policy may loop forever with gamma = 1: it has no value
    horizon = result.settings.get("max_steps", env.max_steps)
    return optimal, out.control_exact_summary(env, result, optimal, learned, horizon)


def print_control(console: Console, env, result, optimal, exact: dict[str, Any] | None,
                  confidence_level: float = 0.95) -> None:
    say(console, f"{result.method} on {env.id}: {rate_text(result.n_episodes, result.seconds)}, "
                 f"{result.n_truncated:,} truncated")
    say(console, out.mean_return_text(out.mean_return_record(result, confidence_level), result.method))
    from mcrl.envs._blackjack import is_blackjack

    if is_blackjack(env):
        defined = result.visits.sum(axis=1) > 0
        for row in out.blackjack_policy_tables(result.policy.greedy_actions(), defined, optimal):
            console.print(row)
        say(console, "S stick, H hit; * not an optimal action; . never updated")
    else:
        print_rows(console, out.control_table(env, result, optimal))
    if exact is not None:
        say(console, agreement_text(result.method, exact))
        learned = exact["learned_start_value"]
        learned_text = "undefined (it may never end an episode)" if learned is None else f"{learned:+.4f}"
        exploring = exact["start_distribution"] == "exploring-starts"
        starts = "the exploring starts" if exploring else "the start states"
        say(console, f"exact expected return from {starts}: learned policy {learned_text}, "
                     f"optimal {exact['optimal_start_value']:+.4f}")
        if "time_limit" in exact:
            limit = exact["time_limit"]
            say(console, f"within the {limit['max_steps']:,}-step limit, which the exact values above ignore: "
                         f"learned policy {limit['learned_start_value']:+.4f}, best possible "
                         f"{limit['best_start_value']:+.4f} (a policy that may depend on the step), the untruncated "
                         f"optimum's {limit['optimal_policy_start_value']:+.4f}")


def agreement_text(method: str, exact: dict[str, Any]) -> str:
    """The line saying in how many of the states compared (:func:`mcrl.cli._render.compared_states`: the
    exploring-start states the learner updated) the learned greedy action is optimal, worded by what they are to
    the method: exploring starts begin in them; for on-policy and off-policy runs, which begin at the env's start
    states, they are the decision states (Blackjack's 200 of Figure 5.2, whose sums below 12 always hit; the
    reachable non-terminal states of other models) they updated."""
    what = ("exploring-start states" if method == "es"
            else "decision states it updated")
    return f"agrees with the optimal policy in {exact['states_agreeing']} of {exact['states_compared']} {what}"


def control(
    ctx: typer.Context,
    env_id: Annotated[str | None, typer.Argument(
        metavar="ENV", help="Environment id (see `mcrl envs`); left out with --resume.")] = None,
    method: Annotated[ControlMethod, typer.Option(
        help="es: exploring starts (S&B 5.3); on-policy: epsilon-soft (5.4); off-policy: weighted importance "
             "sampling (5.7).")] = ControlMethod.es,
    episodes: Annotated[int, typer.Option(min=1, max=MAX_COUNT, help="Episodes to learn from.")] = 100_000,
    seed: Seed = 0,
    gamma: Gamma = 1.0,
    epsilon: Annotated[float | None, typer.Option(
        callback=number_in(0.0, 1.0), help="Exploration rate epsilon_0 of on-policy and of the off-policy behaviour. "
                               "Default 0.1.")] = None,
    schedule: Annotated[Schedule, typer.Option(
        help="How epsilon_k changes with the episode number k.")] = Schedule.constant,
    schedule_scale: Annotated[float | None, typer.Option(
        help="The scale in episodes, > 0, of the inverse and exponential schedules. Default 1.")] = None,
    epsilon_floor: Annotated[float | None, typer.Option(
        callback=number_in(0.0, 1.0),
        help="Lower bound of the exponential schedule, at most --epsilon. Default 0.")] = None,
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
        min=1, max=MAX_COUNT, metavar="N",
        help="With --run-dir: a checkpoint at the first round boundary after every N episodes (the last two are "
             "kept).")] = None,
    resume: Annotated[Path | None, typer.Option(
        metavar="DIR", help="Continue the run recorded in DIR from its last checkpoint, with its recorded "
                            "configuration (--episodes N may extend it).")] = None,
    tensorboard: Annotated[bool, typer.Option(
        "--tensorboard", help="With --run-dir: also write TensorBoard event files of the per-round metrics "
                              "into DIR/tensorboard.")] = False,
    json_output: JsonFlag = False,
    confidence_level: ConfidenceLevel = 0.95,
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
    from mcrl._core.stats import check_confidence_level

    check_confidence_level(confidence_level)
    check_executor_options(executor, ray_address)
    check_not_an_input(plot, "--plot", {"the --save-policy file": save_policy})
    check_policy_output(save_policy)
    check_not_an_input(save_policy, "--save-policy", {"the run folder": resume or run_dir})
    check_run_options(env_id, run_dir, checkpoint_every, resume, seeds > 1 or executor is not None, tensorboard)
    if resume is not None:
        env_id, env_option, method, seed, gamma, episodes = resumed_cli_options(ctx, resume, env_id)
        method = ControlMethod(method)  # config.json's fields are checked as it is read (mcrl.runs._records)
    if streams is not None and streams > episodes:
        raise McrlInputError(f"--streams {streams:,} is more than the {episodes:,} episodes: each stream plays a block "
                             "of at least one episode")
    if resume is None:
        env = make_env(env_id, env_option, backend)
    else:
        from mcrl.envs._registry import parse_env_options
        from mcrl.runs._records import CONFIG, recorded_environment

        env = recorded_environment(Path(resume) / CONFIG, env_id, parse_env_options(env_option),
                                   backend=backend.value)
    epsilon_given = epsilon is not None or epsilon_floor is not None or schedule is not Schedule.constant \
        or schedule_scale is not None
    if exploration is not None and exploration.value != "epsilon" and epsilon_given:
        raise McrlInputError(f"--epsilon, --schedule, --schedule-scale and --epsilon-floor apply to --exploration "
                             f"epsilon, not --exploration {exploration.value}")
    schedule_used = epsilon_schedule(method, schedule, epsilon, schedule_scale, epsilon_floor)
    from mcrl.control import _adaptive

    adaptive = {"step_size": step_size, "window": window, "normalise_returns": normalise_returns,
                "exploration": exploration, "ucb_c": ucb_c}
    if resume is None:  # a resumed run keeps its recorded schedule
        check_on_policy_epsilon(method, schedule_used, adaptive)
    from mcrl.runs._multiseed import ADAPTIVE

    if _adaptive.adaptive_requested(env, adaptive):
        method_name = ADAPTIVE
        learner_options = options_from_cli(
            env, method.value, adaptive, schedule=schedule_used,
            epsilon_given=epsilon_given,
            streams=streams, backend=backend.value, gamma=gamma, max_steps=max_steps,
            recorded=run_dir is not None or resume is not None)
    else:
        method_name = method.value
        learner_options = dict(gamma=gamma, max_steps=max_steps, backend=backend.value, **streams_argument(streams),
                               **({} if schedule_used is None else {"schedule": schedule_used}))
    if seeds > 1 or executor is not None:  # multi-seed runs and executors: mcrl.runs._multiseed (docs/scaling.md)
        from mcrl._core.executors import make_executor
        from mcrl.cli._seeds import control_command, refuse_with_seeds
        from mcrl.runs._multiseed import control_with_executor

        refuse_with_seeds(seeds, save_policy=save_policy)
        with make_executor(executor, ray_address) as runner:
            if seeds > 1:
                control_command(env, method_name, episodes, seeds=seeds, executor=runner, seed=seed,
                                json_output=json_output, exact=exact, plot=plot, confidence_level=confidence_level,
                                **learner_options)
                return
            result = control_with_executor(runner, env, method_name, episodes, seed=seed, **learner_options)
    elif method_name == ADAPTIVE:
        with episode_progress(f"adaptive on-policy on {env.id}", episodes) as progress:
            result = _adaptive.run_adaptive_control(env, episodes, seed=seed, progress=progress, **learner_options)
    with record_lock(run_dir, resume):  # a recorded run holds its folder's lock from its start to its figures
        if seeds == 1 and executor is None and method_name != ADAPTIVE:
            result = run_control(env, method, episodes, seed=seed, gamma=gamma, schedule=schedule_used,
                                 max_steps=max_steps, backend=backend, streams=streams,
                                 progress_label=f"{method.value} on {env.id}", run_dir=run_dir,
                                 checkpoint_every=checkpoint_every, resume=resume, tensorboard=tensorboard)
        optimal, summary = control_exact(env, result, gamma, exact)
        document = out.control_document(env, result, seed, summary, confidence_level)
        if run_dir is not None or resume is not None:  # the record's figures; its diagnostics' warnings on stderr
            document["run_dir"] = finish_cli_record(resume or run_dir, env, result, optimal, warn)
        elif getattr(result, "n_truncated", 0):  # a record's diagnostics say it as their step-limit warning
            warn_if_cut(result.n_truncated, result.n_episodes,
                        f"their partial returns went into Q ({RAISE_THE_LIMIT})")
    if save_policy is not None:
        from mcrl.policies._files import save_policy as write_policy

        document["policy_file"] = write_policy(result.policy, save_policy, env_id=env.id)
    if plot is not None:
        document["figures"] = write_figures("control", env, result, plot, optimal)
    if isinstance(result, _adaptive.AdaptiveControlResult):
        extend_control_document(document, env, result, plot)
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    print_control(console, env, result, optimal, summary, confidence_level)
    if save_policy is not None:
        say(console, f"saved the policy to {document['policy_file']}")
    print_figures(console, document.get("figures", []))


CLI_IDENTITY = {"method": "method", "seed": "seed", "gamma": "gamma", "max_steps": "max_steps",
                "streams": "n_streams", "backend": "backend"}


CLI_SCHEDULE = {"epsilon": "epsilon", "schedule": "kind", "schedule_scale": "scale", "epsilon_floor": "floor"}


CLI_FREE = {"resume", "episodes", "json_output", "plot", "exact", "save_policy", "confidence_level"}
"""Options ``--resume`` accepts freely (output and the extension of a run); the rest must agree with the record."""


def typed_options(ctx) -> dict[str, tuple[str, Any]]:
    """``{parameter name: (flag, value)}`` of the options typed on the command line of a click/typer context."""
    commandline = type(ctx.get_parameter_source("resume")).COMMANDLINE  # typer vendors click: its own enum
    flags = {p.name: (p.opts[0] if p.opts else p.name) for p in ctx.command.params}
    return {name: (flags.get(name, name), value) for name, value in ctx.params.items()
            if ctx.get_parameter_source(name) == commandline}


def record_lock(run_dir: Path | None, resume: Path | None):
    """The context that holds the lock of the run folder a command records into
    (:func:`mcrl.runs._records.run_lock`): for ``--run-dir``, the new folder checked, made and locked (removed
    again if the run is refused before it writes anything); for ``--resume``, the recorded folder locked; without
    either, nothing."""
    if run_dir is None and resume is None:
        return contextlib.nullcontext()
    from mcrl.runs._records import new_run_folder, run_lock

    if resume is not None:
        return run_lock(resume)
    return new_run_folder(run_dir, f"continue it with --resume {run_dir} or choose a new folder")


def check_on_policy_epsilon(method: ControlMethod, schedule: EpsilonSchedule | None, adaptive: dict) -> None:
    """McrlInputError for ``--method on-policy`` with a schedule that starts at epsilon 0 (greedy, so not
    epsilon-soft), unless the adaptive learner explores some other way (``--exploration ucb`` or ``variance``)."""
    if method is not ControlMethod.on_policy or schedule is None or schedule(0) > 0.0:
        return
    if adaptive.get("exploration") not in (None, "epsilon"):
        return
    raise McrlInputError(f"--epsilon {schedule.epsilon:g} with --method on-policy is not epsilon-soft: the policy "
                         "would be greedy and stop exploring; use --method es (greedy, with exploring starts) or a "
                         "positive --epsilon")


def check_run_options(env_id: str | None, run_dir, checkpoint_every, resume, scaled: bool,
                      tensorboard: bool = False) -> None:
    """McrlInputError for ``--run-dir`` / ``--checkpoint-every`` / ``--resume`` combinations that cannot work."""
    if env_id is None and resume is None:
        raise McrlInputError("missing the environment: give ENV (see `mcrl envs`), or --resume DIR")
    if tensorboard and run_dir is None and resume is None:
        raise McrlInputError("--tensorboard needs --run-dir DIR (the event files go into DIR/tensorboard)")
    if checkpoint_every is not None and run_dir is None and resume is None:
        raise McrlInputError("--checkpoint-every needs --run-dir DIR (where the checkpoints go)")
    if run_dir is not None and resume is not None and Path(run_dir).resolve() != Path(resume).resolve():
        raise McrlInputError(f"--run-dir {run_dir} and --resume {resume} name different folders")
    if scaled and (run_dir is not None or resume is not None):
        raise McrlInputError("--run-dir and --resume record one run: they do not apply with --seeds or --executor")


def resumed_cli_options(ctx, run_dir: Path, env_id: str | None) -> tuple[str, list[str], str, int, float, int]:
    """``(env id, --env-option items, method, seed, gamma, episodes)`` of the recorded run in ``run_dir``, after
    refusing any option typed on the command line that contradicts the record (:func:`check_resume_options`)."""
    from mcrl.runs._records import CONFIG, config_from_record, read_recorded_config

    recorded = read_recorded_config(run_dir)
    config = config_from_record(Path(run_dir) / CONFIG, recorded)
    given = typed_options(ctx)
    check_resume_options(config, recorded, Path(run_dir), given, env_id)
    episodes = given["episodes"][1] if "episodes" in given else config.n_episodes
    items = [f"{key}={json.dumps(value)}" for key, value in config.env_options.items()]
    return config.env_id, items, config.method, int(config.seed), config.gamma, episodes


def check_resume_options(config: ControlConfig, recorded: dict[str, Any], run_dir: Path,
                         given: dict[str, tuple[str, Any]], env_id: str | None) -> None:
    """McrlInputError for the first option on the command line that contradicts the recorded run.

    ``given`` maps the command's parameter names to ``(flag, value)`` for the options typed on the command line
    (:func:`typed_options`); options this module does not know cannot be given with ``--resume``.
    """
    from mcrl.runs._records import CONFIG

    where = run_dir / CONFIG
    recorded_schedule = dataclasses.asdict(config.schedule)

    def contradiction(flag: str, value, recorded_value) -> McrlInputError:
        return McrlInputError(f"{flag} {value} contradicts the run's recorded {recorded_value} ({where}); leave it "
                              "out to resume with the recorded configuration")

    if env_id is not None and env_id != config.env_id:
        raise contradiction("ENV", env_id, config.env_id)
    for name, (flag, value) in given.items():
        value = getattr(value, "value", value)
        if name in CLI_FREE or name == "env_id":
            continue
        if name in CLI_IDENTITY:
            expected = getattr(config, CLI_IDENTITY[name])
            same = value == expected or (name == "backend" and value == "auto")  # auto: compiled when there is one
        elif name in CLI_SCHEDULE:
            expected = recorded_schedule[CLI_SCHEDULE[name]]
            same = value == expected
        elif name == "env_option":
            from mcrl.envs._registry import make, parse_env_options

            value, expected = parse_env_options(value or []), config.env_options
            same = make(config.env_id, backend=config.backend, **value).options == expected  # defaults filled in
        elif name == "run_dir":
            same, expected = Path(value).resolve() == run_dir.resolve(), run_dir
        elif name in ("checkpoint_every", "tensorboard"):
            expected = recorded.get(name)
            same = value == expected
        else:
            raise McrlInputError(f"{flag} cannot be given with --resume: the run continues with its recorded "
                                 f"configuration ({where})")
        if not same:
            raise contradiction(flag, value, expected)


def resume_for_cli(run_dir: Path, episodes: int, progress_bar) -> ControlResult:
    """:func:`run_resume` of ``run_dir`` to ``episodes`` with a progress bar over the episodes left
    (``progress_bar(total)`` is a context manager yielding the callback)."""
    from mcrl.runs._records import plan_resume, run_resume

    plan = plan_resume(run_dir, episodes)
    with progress_bar(plan.config.n_episodes - plan.episodes_done) as progress:
        return run_resume(plan, progress=progress)


def finish_cli_record(run_dir: Path, env, result: ControlResult, optimal, warn: Callable[[str], None]) -> dict:
    """Write the record's figures (unless they are newer than its result, as after resuming an ended run), pass
    the diagnostics' warnings to ``warn``; the ``run_dir`` entry of the JSON document."""
    from mcrl.runs._checkpoints import checkpoints
    from mcrl.runs._records import DIAGNOSTICS, FIGURES, RESULT, recorded_warnings, write_run_figures

    run_dir = Path(run_dir)
    figures_dir, result_path = run_dir / FIGURES, run_dir / RESULT
    figures = sorted(figures_dir.glob("*.png")) if figures_dir.exists() else []
    if not figures or min(p.stat().st_mtime for p in figures) < result_path.stat().st_mtime:
        figures = write_run_figures(run_dir, env, result, optimal)
    warnings = recorded_warnings(run_dir / DIAGNOSTICS)
    for line in warnings:
        warn(f"diagnostics: {line}")
    return {"path": str(run_dir), "figures": [str(p) for p in figures], "warnings": warnings,
            "checkpoints": [str(p) for p in checkpoints(run_dir)]}


def options_from_cli(env: Environment, method: str, options: dict, *, schedule: EpsilonSchedule,
                     epsilon_given: bool, streams: int | None, backend: str, gamma: float, max_steps: int | None,
                     recorded: bool = False) -> dict:
    """The keyword arguments of :func:`run_adaptive_control` (but the seed) for ``mcrl control`` with
    ``--step-size``, ``--window``, ``--normalise-returns``, ``--exploration`` or ``--ucb-c`` (``options``), or on a
    drifting env; McrlInputError naming the options that do not go together (``recorded``: ``--run-dir`` or
    ``--resume`` was given). ``--seeds`` and ``--executor`` run the learner once per seed
    (:func:`mcrl.runs._multiseed.control_seeds` with method ``"adaptive"``)."""
    given = [f"--{name.replace('_', '-')}" for name, value in options.items() if value is not None]
    named = ", ".join(given) if given else f"{env.id} (it drifts with the episode number)"
    if method != "on-policy":
        raise McrlInputError(f"{named} needs --method on-policy (the adaptive learner), got --method {method}")
    if recorded:
        raise McrlInputError(f"{named}: --run-dir, --checkpoint-every and --resume do not apply to the adaptive "
                             "learner (it has no checkpoints)")
    if streams is not None:
        raise McrlInputError(f"{named}: --streams does not apply; the adaptive learner plays one ordered stream")
    if backend == "gymnasium":
        raise McrlInputError(f"{named}: the adaptive learner runs on the compiled simulator only, not --backend "
                             "gymnasium")
    exploration = options.get("exploration") or "epsilon"
    if epsilon_given and exploration != "epsilon":
        raise McrlInputError(f"--epsilon, --schedule and --epsilon-floor apply to --exploration epsilon, not "
                             f"--exploration {exploration}")
    return {"step_size": options.get("step_size"), "window": options.get("window"),
            "normalise_returns": options.get("normalise_returns") or "none", "exploration": exploration,
            "schedule": schedule if exploration == "epsilon" else None, "ucb_c": options.get("ucb_c"),
            "gamma": gamma, "max_steps": max_steps}


def extend_control_document(document: dict, env: Environment, result: AdaptiveControlResult, plot_dir) -> None:
    """Add the learning curve (and, with ``--plot DIR``, ``optimal_action_fraction.png``) to a control document."""
    from mcrl.control._adaptive import adaptive_summary
    from mcrl.plots._adaptive import write_adaptive_figures

    document["learning_curve"] = adaptive_summary(result)
    if plot_dir is not None:
        document.setdefault("figures", []).extend(write_adaptive_figures(env, result, plot_dir))
