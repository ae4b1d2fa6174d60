"""``mcrl predict ENV --policy P --method gradient-mc | least-squares | td | n-step-td --features F``: Monte Carlo
(and TD, for comparison) with linear function approximation, against the exact values, their ``mu``-weighted
projection onto the features and the TD fixed point (docs/function-approximation.md)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.cli._console import emit_json, rich_console, say, spinner

ALGORITHMS = {"gradient-mc": "gradient-mc", "least-squares": "least-squares-mc", "td": "semi-gradient-td",
              "n-step-td": "semi-gradient-td"}
"""The command line's ``--method`` names of the approximate methods, and the library's algorithm names."""


def predict_approximate_command(env, pi, policy: str, method: str, features: str | None, episodes: int, *, seed: int,
                                gamma: float, step_size: float | None, visit: str, n: int, ridge: float,
                                max_steps: int | None, exact: bool, json_output: bool) -> None:
    """Learn the linear approximation, compare it with the exact answers, print or emit the document."""
    from mcrl.prediction._approximate import predict_approximate

    if features is None:
        raise McrlInputError(f"--method {method} needs --features F (aggregate:SIZE, polynomial:ORDER, fourier:ORDER, "
                             "tiles:TILINGS:TILES_PER_DIM, onehot)")
    if method == "td" and n != 1:
        raise McrlInputError("--method td is one-step TD; use --method n-step-td --n N")
    with spinner(f"{method} with {features} on {env.id}"):
        result = predict_approximate(env, pi, features, episodes, algorithm=ALGORITHMS[method], step_size=step_size,
                                     method=visit, n=n, gamma=gamma, ridge=ridge, seed=seed, max_steps=max_steps)
    document: dict[str, Any] = {"env": env.id, "policy": policy, "seed": seed, **result.to_dict()}
    if exact and env.model is not None:
        document["exact"] = exact_comparison(env, pi, result, gamma)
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
                     f"true values: VE {comparison['value_error']:.5f} (the projection's "
                     f"{comparison['projection_value_error']:.5f})")
        if "max_abs_error_td_fixed_point" in comparison:
            say(console, f"vs the TD fixed point: max |error| {comparison['max_abs_error_td_fixed_point']:.4f}")


def exact_comparison(env, pi, result, gamma: float) -> dict[str, Any]:
    """The learned values against the true values ``v_pi``, their ``mu``-weighted projection onto the features
    (where Monte Carlo converges) and, for TD, the TD fixed point (eq. 9.12): max absolute and root-mean-square
    errors over the states, and ``VE = sum_s mu(s) [v(s) - v_pi(s)]^2`` (eq. 9.1)."""
    from mcrl.exact._approximate import td_fixed_point, value_projection
    from mcrl.exact._solvers import evaluate_policy, expected_visits
    from mcrl.features import dense_feature_table, parse_features
    from mcrl.features._tables import table_bounds

    low, high = table_bounds(env.state_space)
    x = dense_feature_table(parse_features(result.features, low=low, high=high), env.state_space)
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
        td = x @ td_fixed_point(env.model, pi, x, gamma)
        out["max_abs_error_td_fixed_point"] = float(np.abs(result.values - td).max())
        out["td_fixed_point"] = td.tolist()
    return out
