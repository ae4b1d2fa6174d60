"""``mcrl predict ENV --policy P``: Monte Carlo prediction against the exact values, with the variance-reduced
methods (``--variance-reduction``) and the run folder of a prediction (``--run-dir``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mcrl._core.errors import McrlInputError
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, check_confidence_level
from mcrl.cli import _render as out
from mcrl.cli._console import (
    emit_json,
    exact_or_warning,
    print_figures,
    print_rows,
    rate_text,
    require_visited_defined,
    rich_console,
    say,
    spinner,
    warn,
    warn_if_truncated,
    write_figures,
)
from mcrl.cli._options import (
    MAX_COUNT,
    Backend,
    BackendOption,
    EnvArgument,
    EnvOptions,
    ExecutorOption,
    Gamma,
    JsonFlag,
    MaxSteps,
    PlotDir,
    PolicyOption,
    PrecisionRule,
    PredictionMethod,
    RayAddress,
    Seed,
    SeedsOption,
    Streams,
    Target,
    Visit,
    check_executor_options,
    make_env,
    number_in,
    refuse_options,
    streams_argument,
)

if TYPE_CHECKING:
    from rich.console import Console

def print_prediction(console: Console, env, result, exact_values, errors: dict[str, Any] | None) -> None:
    say(console, f"{result.method} prediction of {result.target} on {env.id}: "
                 f"{rate_text(result.n_episodes, result.seconds)}, {result.n_truncated:,} truncated")
    from mcrl.envs._blackjack import is_blackjack

    if is_blackjack(env) and result.target == "v":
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
    from mcrl.exact._solvers import evaluate_policy

    with spinner("evaluating the policy exactly"):
        solution = exact_or_warning(lambda: evaluate_policy(env.model, policy, gamma), "values of the policy")
    if solution is None:
        return None, None, None
    exact_values = solution.v if result.target == "v" else solution.q
    return solution, exact_values, out.prediction_errors(result.values, result.standard_error, exact_values)


TD_METHODS = ("td", "n-step-td")
"""The approximate methods that bootstrap: they have no visit rule (--visit is Monte Carlo's)."""


def predict(
    env_id: EnvArgument,
    policy: PolicyOption,
    method: Annotated[PredictionMethod, typer.Option(
        help="Average the first or every visit's return (tables); or, with --features, gradient Monte Carlo, "
             "least-squares Monte Carlo, or semi-gradient TD(0) / n-step TD for comparison (Sutton & Barto ch. 9).")]
    = PredictionMethod.first_visit,
    features: Annotated[str | None, typer.Option(
        metavar="F", help="Features of the approximate methods: aggregate:SIZE, polynomial:ORDER, fourier:ORDER, "
                          "tiles:TILINGS:TILES_PER_DIM[:HASH], onehot.")] = None,
    visit: Annotated[Visit | None, typer.Option(
        help="Gradient and least-squares Monte Carlo: update on every visit's return or the first's. Default "
             "every-visit.")] = None,
    n: Annotated[int, typer.Option("--n", min=1, max=MAX_COUNT, help="The steps of --method n-step-td.")] = 1,
    ridge: Annotated[float, typer.Option(
        callback=number_in(0.0), help="Ridge penalty of --method least-squares, >= 0.")] = 0.0,
    episodes: Annotated[int, typer.Option(min=1, max=MAX_COUNT, help="Episodes to simulate.")] = 100_000,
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
    replications: Annotated[int | None, typer.Option(
        min=2, help="With --variance-reduction qmc: independent Sobol scramblings. Default 32.")] = None,
    envs: Annotated[int | None, typer.Option(
        min=1, help="With a policy given as code or ONNX: sub-envs stepped together by Gymnasium's vector API. "
                    "Default 64.")] = None,
    precision: Annotated[float | None, typer.Option(
        metavar="EPS", help="With a policy given as code or ONNX: run rounds of 1,000 episodes until the start "
                            "value's interval has half-width <= EPS (at most --episodes), by --precision-rule.")]
    = None,
    precision_rule: Annotated[PrecisionRule, typer.Option(
        help="With --precision: confidence-sequence (anytime-valid: covers at every round, so it runs 1.5-2.7x the "
             "episodes of two-stage) or two-stage (Stein: the first round sizes the run; about nominal coverage).")]
    = PrecisionRule.confidence_sequence,
    feature_bounds: Annotated[str | None, typer.Option(
        metavar="LOW:HIGH,...", help="With --features and a policy given as code or ONNX: the features' bounds of "
                                     "each observation coordinate (an empty entry keeps the env's; needed where "
                                     "the env's are infinite, CartPole's velocities: ',-3:3,,-3.5:3.5').")] = None,
    standard_errors: Annotated[bool, typer.Option(
        help="--method least-squares: the episode-clustered standard errors (for a policy given as code or ONNX, "
             "a replay of the episodes).")] = True,
    confidence_level: Annotated[float | None, typer.Option(
        "--confidence", metavar="LEVEL", help="Level of the intervals, in (0, 1): a learned agent's start value, "
                                              "--variance-reduction, --seeds. Default 0.95.")] = None,
) -> None:
    """Estimate a policy's values by Monte Carlo prediction: a table compared with the exact values, a learned
    agent's start value with an interval, or a linear approximation over features.

    A table policy's values are compared with the exact ones. A policy given as code or ONNX (--policy
    agent.py:policy) gets its value from the env's start distribution with an interval, in any Gymnasium env with
    Box or Discrete observations. With --method least-squares, gradient-mc, td or n-step-td and --features F, a
    linear approximation of its values: its weights (in the JSON), compared with the exact values on a table env,
    and for a policy given as code its start value. --seeds applies to table policies only."""
    from mcrl.cli._approximate import ALGORITHMS
    from mcrl.policies._functions import is_function_spec

    check_executor_options(executor, ray_address)
    level = DEFAULT_CONFIDENCE_LEVEL if confidence_level is None else check_confidence_level(confidence_level)
    if precision is None and precision_rule is not PrecisionRule.confidence_sequence:
        raise McrlInputError("--precision-rule applies with --precision")
    refuse_options(f"--variance-reduction {variance_reduction}",
                   {"--replications": replications is not None and variance_reduction != "qmc"},
                   why="it sets the scramblings of qmc")
    given = {"--envs": envs is not None, "--visit": visit is not None}
    refuse_options(f"--method {method.value}", {"--visit": given["--visit"] and method.value in TD_METHODS},
                   why="TD bootstraps from the next values; the visit rule is Monte Carlo's (gradient-mc, "
                       "least-squares)")
    visit = Visit.every_visit if visit is None else visit
    if is_function_spec(policy):  # only code steps vector envs: a policy table's run never imports them
        from mcrl.envs._agents import DEFAULT_ENVS

        envs = DEFAULT_ENVS if envs is None else envs
    if is_function_spec(policy) and method.value in ALGORITHMS:  # vector observations: mcrl.cli._approximate
        from mcrl.cli._approximate import predict_agent_approximate_command

        if precision is not None:
            raise McrlInputError("--precision applies to the plain Monte Carlo start value, not to --method "
                                 f"{method.value}")
        return predict_agent_approximate_command(
            env_id, policy, method.value, features, episodes, seed=seed, gamma=gamma, step_size=step_size,
            visit=visit.value, n=n, ridge=ridge, feature_bounds=feature_bounds, standard_errors=standard_errors,
            env_option=env_option, n_envs=envs, executor=executor, ray_address=ray_address, backend=backend.value,
            json_output=json_output, confidence_level=level, unsupported={
                "--target q": target is not Target.v, "--max-steps": max_steps is not None,
                "--streams": streams is not None, "--plot": plot is not None, "--seeds": seeds > 1,
                "--run-dir": run_dir is not None, "--variance-reduction": variance_reduction != "none"})
    if feature_bounds is not None:
        raise McrlInputError("--feature-bounds applies to --features with a policy given as code or ONNX (the "
                             "bounds of a table env are its states)")
    if is_function_spec(policy):  # a learned agent: mcrl.cli._agents (docs/learned-agents.md)
        from mcrl.cli._agents import predict_agent, refuse_approximation_options, refuse_envs_on_a_table_env

        if features is not None:
            raise McrlInputError("--features applies to --method gradient-mc, least-squares, td or n-step-td")
        refuse_approximation_options(policy, n=n, ridge=ridge, standard_errors=standard_errors)
        refuse_envs_on_a_table_env(env_id, given["--envs"], backend.value)
        return predict_agent(env_id, policy, episodes, seed=seed, gamma=gamma, env_option=env_option, n_envs=envs,
                             precision=precision, precision_rule=precision_rule.value, executor=executor,
                             ray_address=ray_address, backend=backend.value, confidence_level=level,
                             json_output=json_output, unsupported={
                                 "--method every-visit": method is not PredictionMethod.first_visit,
                                 "--target q": target is not Target.v, "--step-size": step_size is not None,
                                 "--max-steps": max_steps is not None,
                                 "--streams": streams is not None, "--plot": plot is not None, "--seeds": seeds > 1,
                                 "--run-dir": run_dir is not None, "--visit": given["--visit"],
                                 "--variance-reduction": variance_reduction != "none"})
    refuse_options(f"the table policy {policy}", {"--envs": given["--envs"]},  # from here on, a table policy
                   why="--envs sets the sub-envs of Gymnasium's vector API that a policy given as code or ONNX is "
                       "stepped in; a table policy runs in mcrl's own simulator")
    if precision is not None:
        raise McrlInputError("--precision applies to a policy given as code or ONNX (--policy agent.py:policy)")
    if method.value in ALGORITHMS:  # linear function approximation: mcrl.cli._approximate
        from mcrl.cli._approximate import predict_approximate_command
        from mcrl.envs._policy_specs import policy_from_spec

        refuse_options(f"--method {method.value}", {
            "--confidence": confidence_level is not None,
            "--target q": target is not Target.v, "--streams": streams is not None, "--plot": plot is not None,
            "--seeds": seeds > 1, "--run-dir": run_dir is not None, "--executor": executor is not None,
            "--variance-reduction": variance_reduction != "none",
            "--step-size": step_size is not None and method is PredictionMethod.least_squares,
            "--ridge": ridge != 0.0 and method is not PredictionMethod.least_squares})
        env = make_env(env_id, env_option, backend)
        return predict_approximate_command(env, policy_from_spec(policy, env), policy, method.value, features,
                                           episodes, seed=seed, gamma=gamma, step_size=step_size, visit=visit.value,
                                           n=n, ridge=ridge, max_steps=max_steps, exact=exact,
                                           json_output=json_output, standard_errors=standard_errors)
    if features is not None:
        raise McrlInputError("--features applies to --method gradient-mc, least-squares, td or n-step-td")
    refuse_options(f"--method {method.value}", {"--n": n != 1, "--ridge": ridge != 0.0,
                                                "--no-standard-errors": not standard_errors,
                                                "--visit": given["--visit"]})
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.prediction._tabular import predict_policy

    env = make_env(env_id, env_option, backend)
    pi = policy_from_spec(policy, env)
    if run_dir is not None:  # mcrl.runs._records (docs/run-records.md)
        from mcrl.runs._records import check_prediction_record

        check_prediction_record(run_dir, seeds > 1 or executor is not None or variance_reduction != "none")
    if variance_reduction != "none":  # mcrl.cli._variance (docs/variance-reduction.md)
        from mcrl.cli._variance import run_variance_reduced_prediction

        refuse_options(f"--variance-reduction {variance_reduction}", {
            "--method every-visit": method is not PredictionMethod.first_visit, "--target q": target is not Target.v,
            "--step-size": step_size is not None, "--plot": plot is not None,
            "--backend gymnasium": backend is Backend.gymnasium, "--seeds": seeds > 1,
            "--executor": executor is not None}, why="it estimates first-visit v on the compiled simulator in one run")
        return run_variance_reduced_prediction(env, pi, policy, variance_reduction, episodes, seed=seed, gamma=gamma,
                                               max_steps=max_steps, streams=streams_argument(streams),
                                               replications=replications, exact=exact, json_output=json_output,
                                               confidence_level=level)
    if confidence_level is not None and seeds == 1:
        raise McrlInputError("--confidence sets the level of intervals, and a table's values have standard errors, "
                             "no intervals; it applies with --seeds, --variance-reduction or a policy given as code")
    options = dict(method=method.value, target=target.value, gamma=gamma, step_size=step_size, max_steps=max_steps,
                   backend=backend.value, **streams_argument(streams))
    if seeds > 1 or executor is not None:  # multi-seed runs and executors: mcrl.runs._multiseed (docs/scaling.md)
        from mcrl._core.executors import make_executor
        from mcrl.cli._seeds import predict_command, refuse_with_seeds
        from mcrl.runs._multiseed import predict_with_executor

        refuse_with_seeds(seeds, plot=plot)
        with make_executor(executor, ray_address) as runner:
            if seeds > 1:
                predict_command(env, pi, policy, episodes, seeds=seeds, executor=runner, seed=seed,
                                json_output=json_output, exact=exact, confidence_level=level, **options)
                return
            result = predict_with_executor(runner, env, pi, episodes, seed=seed, **options)
    else:
        with spinner(f"{method.value} prediction on {env.id}"):
            result = predict_policy(env, pi, episodes, seed=seed, **options)
    require_visited_defined(pi, result.visits)
    solution, exact_values, errors = prediction_exact(env, pi, result, gamma, exact)
    warn_if_truncated(result.n_truncated, result.n_episodes, solution is not None)  # printed when the command ends
    document = out.prediction_document(env, policy, seed, result, errors)
    if run_dir is not None:
        from mcrl.runs._records import record_prediction

        document["run_dir"] = record_prediction(run_dir, env, policy, pi, result, solution, seed=seed,
                                                n_episodes=episodes, options=options, warn=warn)
    if plot is not None:
        document["figures"] = write_figures("prediction", env, result, plot, solution)
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    print_prediction(console, env, result, exact_values, errors)
    print_figures(console, document.get("figures", []))
