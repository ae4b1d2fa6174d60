"""``mcrl predict ENV --policy FILE.py:FUNCTION``: the Monte Carlo value of a learned agent in any Gymnasium env;
``mcrl audit ENV --policy P --critic C``: its critic against Monte Carlo returns (docs/learned-agents.md)."""

from __future__ import annotations

from collections.abc import Mapping
from contextlib import nullcontext
from typing import Annotated, Any

import typer

from mcrl._core.errors import McrlInputError
from mcrl.cli._console import emit_json, episode_progress, note, rich_console, say, warn
from mcrl.cli._options import (
    MAX_COUNT,
    ConfidenceLevel,
    CriticKind,
    EnvArgument,
    EnvOptions,
    ExecutorOption,
    Gamma,
    JsonFlag,
    PlotDir,
    RayAddress,
    Seed,
    check_executor_options,
    refuse_options,
)

AUDIT_MIN_EPISODES = 2
"""The audit's intervals (of the pooled bias, the verdict and ``--max-bias``) need two episodes."""


def counted(n: int, noun: str) -> str:
    """``"1 episode"``, ``"3,000 episodes"``: ``n`` with ``noun`` in the singular or the plural."""
    return f"{n:,} {noun}" if n == 1 else f"{n:,} {noun}s"


def refuse_approximation_options(spec: str, *, n: int, ridge: float, standard_errors: bool) -> None:
    """McrlInputError naming ``--n``, ``--ridge`` or ``--no-standard-errors`` given for the plain Monte Carlo start
    value of the policy ``spec`` (no approximate ``--method``), which uses none of them; else nothing."""
    from mcrl.cli._approximate import refuse_unused_method_options

    refuse_unused_method_options(f"the start value of a policy given as code or ONNX ({spec}) without --method "
                                 "least-squares, gradient-mc, td or n-step-td", None, n=n, ridge=ridge,
                                 standard_errors=standard_errors)


def refuse_envs_on_a_table_env(env_id: str, envs_given: bool, backend: str) -> None:
    """McrlInputError for ``--envs`` with one of mcrl's table envs, where a policy given as code is read as a table
    and run in the compiled simulator (no vector env), unless ``--backend gymnasium`` asks for Gymnasium's env."""
    from mcrl.envs._builtins import is_builtin

    refuse_options(f"{env_id}, one of mcrl's table envs", {
        "--envs": envs_given and backend != "gymnasium" and is_builtin(env_id)},
        why="the policy is read as a table at every state and simulated by the compiled kernel, in no vector env")


def predict_agent(env_id: str, spec: str, episodes: int, *, seed: int, gamma: float, env_option: list[str] | None,
                  n_envs: int, precision: float | None, precision_rule: str, executor, ray_address: str | None,
                  backend: str, json_output: bool, unsupported: Mapping[str, bool],
                  confidence_level: float = 0.95) -> None:
    """Roll out the agent ``spec`` in ``env_id`` and print its start value with an interval."""
    from mcrl._core.executors import make_executor
    from mcrl.envs._registry import parse_env_options
    from mcrl.policies._functions import load_function
    from mcrl.prediction._agents import evaluate_agent

    for option, given in unsupported.items():
        if given:
            raise McrlInputError(f"{option} is not available with a policy given as code or ONNX ({spec}): it "
                                 "applies to table policies")
    if executor is not None and precision is not None:
        raise McrlInputError("--precision runs its blocks one after the other, in this process: drop --executor")
    policy = load_function(spec, role="policy")
    with episode_progress(f"rolling out {spec} in {env_id}", episodes) as progress, \
            make_executor(executor.value, ray_address) if executor is not None else nullcontext() as runner:
        result = evaluate_agent(env_id, policy, episodes, seed=seed, gamma=gamma, n_envs=n_envs,
                                options=parse_env_options(env_option or []), precision=precision,
                                precision_rule=precision_rule, executor=runner,
                                backend=backend, progress=progress, confidence_level=confidence_level)
    document: dict[str, Any] = {"command": "predict", "seed": seed, **result.to_dict()}
    for text in result.notes:  # printed as note: lines when the command ends (cli._app.main)
        note(text)
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    value = document["start_value"]
    low, high = value["ci"]
    say(console, f"{spec} in {env_id}: start value {value['value']:.4f} (standard error "
                 f"{value['standard_error']:.4f}, {100 * value['confidence_level']:.0f}% interval [{low:.4f}, "
                 f"{high:.4f}]) over {counted(document['n_episodes'], 'episode')}, "
                 f"{counted(document['n_steps'], 'step')} at {document['steps_per_second']:,.0f} steps/s")
    lengths = document["lengths"]
    say(console, f"episode lengths: mean {lengths['mean']:.1f}, min {lengths['min']}, max {lengths['max']}; "
                 f"{document['n_truncated']:,} truncated ({100 * document['truncated_share']:.1f}%)")


def audit(
    env_id: EnvArgument,
    policy: Annotated[str, typer.Option(
        metavar="P", help="The policy: FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx (observations [n, d] "
                          "-> probabilities [n, k] or actions [n]).")],
    critic: Annotated[str, typer.Option(
        metavar="C", help="The critic: FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx (observations "
                          "-> state values [n], or action values [n, k] with --critic-kind q).")],
    critic_kind: Annotated[CriticKind, typer.Option(
        help="v: the critic gives V(s); q: Q(s, a), read at the action taken.")] = CriticKind.v,
    episodes: Annotated[int, typer.Option(
        max=MAX_COUNT, help="Episodes to roll out, at least 2 (the intervals need two).")] = 3000,
    seed: Seed = 0,
    gamma: Gamma = 1.0,
    confidence_level: ConfidenceLevel = 0.95,
    max_bias: Annotated[float | None, typer.Option(
        metavar="X", help="Exit with status 0 only when the pooled bias's whole interval lies within +/- X (a "
                          "critic shown to be that close; for CI pipelines), else 1.")] = None,
    exclude_truncated_tail: Annotated[int, typer.Option(
        min=0, max=MAX_COUNT, metavar="K",
        help="Leave out the last K steps of each truncated episode, whose returns stop at the cut.")] = 0,
    env_option: EnvOptions = None,
    envs: Annotated[int | None, typer.Option(
        min=1, help="Sub-envs stepped together by Gymnasium's vector API. Default 64.")] = None,
    executor: ExecutorOption = None,
    ray_address: RayAddress = None,
    plot: PlotDir = None,
    json_output: JsonFlag = False,
) -> int:
    """Audit a critic (a TD-trained value function, say) against the Monte Carlo returns of its policy.

    The bias C(S_t) - G_t pooled over every visited step with an interval, at the start states, by time step, and
    a calibration table (docs/learned-agents.md)."""
    from mcrl.envs._agents import DEFAULT_ENVS
    from mcrl.envs._registry import parse_env_options
    from mcrl.policies._functions import load_function
    from mcrl.prediction._agents import audit_critic

    check_executor_options(executor, ray_address)
    refuse_envs_on_a_table_env(env_id, envs is not None, "auto")
    envs = DEFAULT_ENVS if envs is None else envs
    if episodes < AUDIT_MIN_EPISODES:
        raise McrlInputError(f"--episodes must be at least {AUDIT_MIN_EPISODES} for an audit, got {episodes}: the "
                             "bias's interval (its verdict and --max-bias) needs two episodes")
    if max_bias is not None and not max_bias >= 0:
        raise McrlInputError(f"--max-bias must be >= 0, got {max_bias}")
    policy_function = load_function(policy, role="policy")
    critic_function = load_function(critic, role="critic")
    from mcrl._core.executors import make_executor

    with episode_progress(f"rolling out {policy} in {env_id} and reading {critic}", episodes) as progress, \
            make_executor(executor.value, ray_address) if executor is not None else nullcontext() as runner:
        result = audit_critic(env_id, policy_function, critic_function, episodes, critic_kind=critic_kind.value,
                              seed=seed, gamma=gamma, confidence_level=confidence_level, n_envs=envs,
                              exclude_truncated_tail=exclude_truncated_tail,
                              options=parse_env_options(env_option or []), executor=runner, progress=progress)
    document: dict[str, Any] = {"command": "audit", "seed": seed, **result.to_dict()}
    if plot is not None:
        from mcrl.plots._agents import write_audit_figures

        document["figures"] = [str(path) for path in write_audit_figures(result, plot)]
    failed = max_bias is not None and result.exceeds(max_bias)
    if max_bias is not None:
        document["max_bias"] = {"threshold": max_bias, "within": not failed,  # passes only when shown within
                                "undetermined": result.verdict == "undetermined"}
    for text in result.evaluation.notes:  # printed as note: lines when the command ends (cli._app.main)
        note(text)
    if json_output:
        emit_json(document)
        return 1 if failed else 0
    console = rich_console()
    bias, start = document["bias"], document["start_bias"]
    say(console, f"critic {critic} against Monte Carlo returns of {policy} in {env_id} "
                 f"({counted(document['n_episodes'], 'episode')}, {counted(document['n_steps'], 'step')}): "
                 f"{result.verdict}")
    say(console, f"bias C - G pooled over every step: {bias['value']:+.4f} (standard error "
                 f"{bias['standard_error']:.4f}, interval [{bias['ci'][0]:+.4f}, {bias['ci'][1]:+.4f}]); at the start "
                 f"states {start['value']:+.4f} [{start['ci'][0]:+.4f}, {start['ci'][1]:+.4f}]")
    say(console, "calibration (critic deciles, or its distinct values): " + "; ".join(
        f"{row['critic_mean']:.3g} -> {row['return_mean']:.3g}" for row in document["calibration"]))
    for path in document.get("figures", []):
        say(console, f"wrote {path}")
    if failed:
        low, high = bias["ci"]
        warn(f"the bias's interval [{low:+.4g}, {high:+.4g}] is not within +/- {max_bias:g}: exit status 1 (the gate "
             "passes a critic shown to be that close; more episodes narrow the interval)"
             if result.verdict != "undetermined" else
             f"the bias's interval could not be computed, so it is not known to lie within +/- {max_bias:g}: exit "
             "status 1")
    return 1 if failed else 0
