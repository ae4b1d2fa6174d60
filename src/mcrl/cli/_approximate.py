"""``mcrl predict ENV --policy P --method gradient-mc | least-squares | td | n-step-td --features F``: Monte Carlo
(and TD, for comparison) with linear function approximation, against the exact values, their ``mu``-weighted
projection onto the features and the TD fixed point of the method's ``n`` (docs/function-approximation.md)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.cli._console import emit_json, episode_progress, note, rich_console, say, spinner, warn_if_truncated
from mcrl.cli._options import refuse_options

ALGORITHMS = {"gradient-mc": "gradient-mc", "least-squares": "least-squares-mc", "td": "semi-gradient-td",
              "n-step-td": "semi-gradient-td"}
"""The command line's ``--method`` names of the approximate methods, and the library's algorithm names."""
FEATURE_HELP = "aggregate:SIZE, polynomial:ORDER, fourier:ORDER, tiles:TILINGS:TILES_PER_DIM[:HASH], onehot"
"""The feature forms as a missing ``--features`` lists them."""

METHOD_OPTIONS = {
    "--n": ("n-step-td", "it sets the steps of --method n-step-td"),
    "--ridge": ("least-squares", "it is the penalty of --method least-squares"),
    "--no-standard-errors": ("least-squares", "only --method least-squares computes standard errors"),
}
"""The options of one approximate method: ``{option: (the --method that uses it, why another refuses it)}``."""


def refuse_unused_method_options(what: str, method: str | None, *, n: int, ridge: float,
                                 standard_errors: bool) -> None:
    """McrlInputError naming ``--n``, ``--ridge`` or ``--no-standard-errors`` when given with ``what`` (``--method
    method``, or None for a run without an approximate method), which does not use it, and why; else nothing."""
    given = {"--n": n != 1, "--ridge": ridge != 0.0, "--no-standard-errors": not standard_errors}
    for option, (owner, why) in METHOD_OPTIONS.items():
        refuse_options(what, {option: given[option] and method != owner}, why=why)


def check_method_settings(method: str, *, n: int, step_size: float | None) -> None:
    """McrlInputError, naming the options as typed, for ``--method td`` with ``--n`` and for a gradient method
    without ``--step-size``; else nothing."""
    if method == "td" and n != 1:
        raise McrlInputError("--method td is one-step TD; use --method n-step-td --n N")
    if method != "least-squares" and step_size is None:
        raise McrlInputError(f"--method {method} needs --step-size ALPHA, a constant step size > 0 (least squares "
                             "needs none: --method least-squares)")


def predict_approximate_command(env, pi, policy: str, method: str, features: str | None, episodes: int, *, seed: int,
                                gamma: float, step_size: float | None, visit: str, n: int, ridge: float,
                                max_steps: int | None, exact: bool, json_output: bool,
                                standard_errors: bool = True) -> None:
    """Learn the linear approximation, compare it with the exact answers, print or emit the document."""
    from mcrl.prediction._approximate import predict_approximate

    if features is None:
        raise McrlInputError(f"--method {method} needs --features F ({FEATURE_HELP})")
    check_method_settings(method, n=n, step_size=step_size)
    refuse_unused_method_options(f"--method {method}", method, n=n, ridge=ridge, standard_errors=standard_errors)
    with spinner(f"{method} with {features} on {env.id}"):
        result = predict_approximate(env, pi, features, episodes, algorithm=ALGORITHMS[method], step_size=step_size,
                                     method=visit, n=n, gamma=gamma, ridge=ridge, seed=seed, max_steps=max_steps,
                                     standard_errors=standard_errors)
    document: dict[str, Any] = {"env": env.id, "policy": policy, "seed": seed, **result.to_dict()}
    compared = exact and env.model is not None
    if compared:
        document["exact"] = exact_comparison(env, pi, result, gamma)
    warn_if_truncated(result.n_truncated, result.n_episodes, compared)  # printed when the command ends
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    rate = document["steps_per_second"]
    say(console, f"{method} with {result.features} ({result.n_features} features) on {env.id}: {result.n_episodes:,} "
                 f"episodes, {result.n_steps:,} steps in {result.seconds:.2f} s"
                 + (f" ({rate:,.0f} steps/s)" if rate else ""))
    comparison = document.get("exact")
    if comparison:
        say(console, f"vs the mu-weighted projection of the true values: max |error| "
                     f"{comparison['max_abs_error_projection']:.4f}, rmse {comparison['rmse_projection']:.4f}; vs the "
                     f"true values: VE {comparison['value_error']:.3g} (the projection's "
                     f"{comparison['projection_value_error']:.3g})")
        if "max_abs_error_td_fixed_point" in comparison:
            say(console, f"vs the TD fixed point: max |error| {comparison['max_abs_error_td_fixed_point']:.4f}")
        if "max_abs_error_n_step_td_fixed_point" in comparison:
            say(console, f"vs the {result.n}-step TD fixed point: max |error| "
                         f"{comparison['max_abs_error_n_step_td_fixed_point']:.4f}")


def exact_comparison(env, pi, result, gamma: float) -> dict[str, Any]:
    """The learned values against the true values ``v_pi``, their ``mu``-weighted projection onto the features
    (where Monte Carlo converges) and, for TD, the fixed point of TD with its ``n`` (``td_fixed_point``, eq. 9.12,
    for TD(0); ``n_step_td_fixed_point`` for ``n > 1``): max absolute and root-mean-square errors over the states,
    and ``VE = sum_s mu(s) [v(s) - v_pi(s)]^2`` (eq. 9.1)."""
    from mcrl.exact._approximate import n_step_td_fixed_point, value_projection
    from mcrl.exact._solvers import evaluate_policy, expected_visits
    from mcrl.features import parse_features
    from mcrl.features._tables import table_bounds, used_feature_table

    low, high = table_bounds(env.state_space)
    # over the features some state has: the same fitted values, and hashed tiles of a small table stay small
    x, _ = used_feature_table(parse_features(result.features, low=low, high=high), env.state_space,
                              "pass --no-exact to skip the comparison with the exact values")
    v_true = evaluate_policy(env.model, pi, gamma).v
    eta = expected_visits(env.model, pi, 1.0)
    mu = np.bincount(env.model.observation_index, weights=eta, minlength=env.state_space.n)
    mu = mu / mu.sum()
    projection = x @ value_projection(env.model, pi, x, gamma)
    out = {
        "max_abs_error_projection": float(np.abs(result.values - projection).max()),
        "rmse_projection": float(np.sqrt(np.mean((result.values - projection) ** 2))),
        "value_error": float(np.sum(mu * (result.values - v_true) ** 2)),
        "projection_value_error": float(np.sum(mu * (projection - v_true) ** 2)),
        "true_values": v_true.tolist(), "projection": projection.tolist(),
    }
    if result.algorithm == "semi-gradient-td":
        td = x @ n_step_td_fixed_point(env.model, pi, x, gamma, result.n)
        key = "td_fixed_point" if result.n == 1 else "n_step_td_fixed_point"
        out[f"max_abs_error_{key}"] = float(np.abs(result.values - td).max())
        out[key] = td.tolist()
    return out


PRINTED_WEIGHTS = 16
"""The human output lists the weights (with their intervals) of at most this many features; the JSON lists all."""


def predict_agent_approximate_command(env_id: str, spec: str, method: str, features: str | None, episodes: int, *,
                                      seed: int, gamma: float, step_size: float | None, visit: str, n: int,
                                      ridge: float, feature_bounds: str | None, standard_errors: bool,
                                      env_option: list[str] | None, n_envs: int, executor, ray_address: str | None,
                                      backend: str, json_output: bool, unsupported: dict[str, bool],
                                      confidence_level: float = 0.95) -> None:
    """``mcrl predict ENV --policy agent.py:policy --method M --features F``: learn ``v(s, w) = w . x(s)`` over the
    features of a learned agent's observations (mcrl.prediction._agents_approximate) and print the weights and
    the start value with their intervals, beside the plain Monte Carlo start value of the same episodes."""
    from contextlib import nullcontext

    from mcrl._core.executors import make_executor
    from mcrl.envs._registry import parse_env_options
    from mcrl.policies._functions import load_function
    from mcrl.prediction._agents_approximate import parse_feature_bounds, predict_agent_approximate

    refuse_options(f"--method {method} and a policy given as code or ONNX ({spec})", unsupported)
    if features is None:
        raise McrlInputError(f"--method {method} needs --features F ({FEATURE_HELP})")
    if method == "least-squares" and step_size is not None:
        raise McrlInputError("--step-size applies to --method gradient-mc, td and n-step-td; least squares solves "
                             "for the weights")
    check_method_settings(method, n=n, step_size=step_size)
    refuse_unused_method_options(f"--method {method}", method, n=n, ridge=ridge, standard_errors=standard_errors)
    if visit != "every-visit":
        raise McrlInputError(f"--visit {visit} applies to table envs: observations of a vector env do not repeat, so "
                             f"--method {method} updates on every visit")
    if backend == "compiled":
        raise McrlInputError(f"--method {method} needs every step's observation, which the compiled twins do not "
                             "keep: it runs through Gymnasium's vector API (--backend auto or gymnasium)")
    bounds = parse_feature_bounds(feature_bounds) if feature_bounds is not None else None
    policy = load_function(spec, role="policy")
    passes = 2 if method == "least-squares" and standard_errors and episodes > 1 else 1  # the replay
    with episode_progress(f"{method} with {features} on {spec} in {env_id}", passes * episodes) as progress, \
            make_executor(executor.value, ray_address) if executor is not None else nullcontext() as runner:
        result = predict_agent_approximate(env_id, policy, features, episodes, algorithm=ALGORITHMS[method],
                                           step_size=step_size, n=n, gamma=gamma, ridge=ridge,
                                           standard_errors=standard_errors, seed=seed, bounds=bounds,
                                           n_envs=n_envs, options=parse_env_options(env_option or []),
                                           executor=runner, progress=progress, confidence_level=confidence_level)
    document: dict[str, Any] = {"command": "predict", "seed": seed, **result.to_dict()}
    for text in result.notes:  # printed as note: lines when the command ends (cli._app.main)
        note(text)
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    rate = document["steps_per_second"]
    say(console, f"{method} with {result.features} ({result.n_features} features, {result.features_seen} activated) "
                 f"for {spec} in {env_id}: {result.n_episodes:,} episodes, {result.n_steps:,} steps in "
                 f"{result.seconds:.2f} s" + (f" ({rate:,.0f} steps/s)" if rate else ""))
    level = f"{100 * result.confidence_level:.0f}%"
    if np.isfinite(result.start_standard_error):
        low, high = result.start_interval
        say(console, f"start value mean x(S_0) . w: {result.start_value:.4f} (standard error "
                     f"{result.start_standard_error:.4f}, {level} interval [{low:.4f}, {high:.4f}])")
    else:
        say(console, f"start value mean x(S_0) . w: {result.start_value:.4f}")
    low, high = result.mc_interval
    say(console, f"plain Monte Carlo start value of the same episodes: {result.mc_start_value:.4f} (standard error "
                 f"{result.mc_standard_error:.4f}, {level} interval [{low:.4f}, {high:.4f}]); difference "
                 f"{result.difference:+.4f}" + (f" (standard error {result.difference_standard_error:.4f})"
                                                if np.isfinite(result.difference_standard_error) else ""))
    intervals = result.weight_intervals()
    if result.n_features <= PRINTED_WEIGHTS:
        for j, weight in enumerate(result.weights):
            text = f"  w[{j}] = {weight:+.5g}"
            if intervals is not None and np.isfinite(result.weight_standard_error[j]):
                text += f"  [{intervals[0][j]:+.5g}, {intervals[1][j]:+.5g}]"
            say(console, text)
    else:
        say(console, f"weights: {result.n_features} (--json lists them), largest |w| "
                     f"{float(np.abs(result.weights).max()):.4g}")
