"""The variance-reduction commands: ``mcrl predict --variance-reduction`` and ``mcrl compare``.

The command functions in :mod:`mcrl.cli` call these; they print a few lines, or one JSON document with ``--json``.
See docs/variance-reduction.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.cli._console import emit_json, rich_console, say, warn_if_cut


def vrf_text(vrf: float | None, interval, level: float) -> str:
    if vrf is None:
        return "no comparison"
    low, high = interval
    return f"VRF {vrf:.3g} ({100 * level:g}% interval {low:.3g} to {high:.3g})"


def exact_start_value(env, policy, gamma: float) -> float | None:
    if env.model is None:
        return None
    from mcrl.exact._solvers import evaluate_policy

    try:
        return float(evaluate_policy(env.model, policy, gamma).start_value)
    except McrlInputError:
        return None


def run_variance_reduced_prediction(env, policy, policy_spec: str, method: str, episodes: int, *, seed: int,
                                    gamma: float, max_steps: int | None, streams: dict[str, int],
                                    replications: int | None, exact: bool, json_output: bool,
                                    confidence_level: float = 0.95) -> None:
    """``mcrl predict --variance-reduction METHOD``: the estimate, plain MC on the same budget, the VRF."""
    from mcrl.variance._prediction import PAIRED_INTERVAL_NOTE, predict_variance_reduced

    result = predict_variance_reduced(env, policy, episodes, method=method, gamma=gamma, seed=seed,
                                      max_steps=max_steps, confidence_level=confidence_level,
                                      **({} if replications is None else {"replications": replications}), **streams)
    exact_value = exact_start_value(env, policy, gamma) if exact else None
    if exact_value is not None:
        warn_if_cut(result.n_truncated, result.n_episodes)
    document: dict[str, Any] = {"command": "predict", "env": env.id, "env_options": env.options,
                                "policy": policy_spec, "seed": seed, "variance_reduction": result.to_dict(),
                                "exact_start_value": exact_value}
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    low, high = result.confidence_interval(confidence_level)
    level = f"{100 * confidence_level:g}%"
    say(console, f"{method} prediction of v on {env.id}: {result.n_episodes:,} episodes "
                 f"({result.n_units:,} independent {result.unit}s) in {result.seconds:.2f} s")
    say(console, f"start value {result.start_value:+.5f} +/- {result.start_standard_error:.5f} "
                 f"({level} interval {low:+.5f} to {high:+.5f})")
    say(console, f"plain Monte Carlo, same budget{' (same episodes)' if result.paired else ''}: "
                 f"{result.plain_start_value:+.5f} +/- {result.plain_start_standard_error:.5f}")
    say(console, f"variance reduction of the start value: "
                 f"{vrf_text(result.variance_reduction, result.variance_reduction_interval, confidence_level)}")
    if result.per_state_variance_reduction is not None:
        say(console, f"per-state variance reduction (median over states): {result.per_state_variance_reduction:.3g}")
    if exact_value is not None:
        say(console, f"exact start value {exact_value:+.5f}; error {result.start_value - exact_value:+.5f} "
                     f"({(result.start_value - exact_value) / result.start_standard_error:+.2f} standard errors)"
            if result.start_standard_error > 0 else f"exact start value {exact_value:+.5f}")
    say(console, f"unbiased: {result.unbiased_by}")
    if result.paired and result.variance_reduction is not None:
        say(console, f"the VRF interval is {PAIRED_INTERVAL_NOTE}")
    for note in result.notes:
        say(console, f"note: {note}")


def run_comparison(env, policies: str, episodes: int, *, crn: bool, seed: int, gamma: float,
                   max_steps: int | None, streams: dict[str, int], exact: bool, json_output: bool,
                   confidence_level: float = 0.95) -> None:
    """``mcrl compare ENV --policies A,B``: ``v_A - v_B`` with common random numbers or independent streams."""
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.variance._crn import compare_policies

    specs = [part.strip() for part in policies.split(",")]
    if len(specs) != 2 or not all(specs):
        raise McrlInputError(f"--policies needs two policies separated by a comma, got {policies!r}")
    pi_a, pi_b = (policy_from_spec(spec, env) for spec in specs)
    same_states = np.array_equal(pi_a.defined, pi_b.defined)
    if same_states and np.array_equal(pi_a.probs[pi_a.defined], pi_b.probs[pi_b.defined]):
        raise McrlInputError(f"--policies {specs[0]} and {specs[1]} act the same in every state: their difference is "
                             "0 without an episode")
    result = compare_policies(env, pi_a, pi_b, episodes, crn=crn, gamma=gamma, seed=seed, max_steps=max_steps,
                              confidence_level=confidence_level, **streams)
    exact_a, exact_b = (exact_start_value(env, pi, gamma) if exact else None for pi in (pi_a, pi_b))
    exact_difference = None if exact_a is None or exact_b is None else exact_a - exact_b
    if exact_difference is not None:
        runs = 4 if result.independent_difference is not None and result.crn else 2
        warn_if_cut(result.n_truncated, runs * result.n_episodes)
    document = {"command": "compare", "env": env.id, "env_options": env.options, "policies": specs, "seed": seed,
                "comparison": result.to_dict(), "exact_difference": exact_difference}
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    low, high = result.confidence_interval(confidence_level)
    mode = "common random numbers" if crn else "independent streams"
    say(console, f"{specs[0]} - {specs[1]} on {env.id}, {result.n_episodes:,} episodes each, {mode}: "
                 f"{result.difference:+.5f} +/- {result.standard_error:.5f} ({100 * confidence_level:g}% interval "
                 f"{low:+.5f} to {high:+.5f})")
    say(console, f"{specs[0]} {result.value_a:+.5f} +/- {result.standard_error_a:.5f}, "
                 f"{specs[1]} {result.value_b:+.5f} +/- {result.standard_error_b:.5f}")
    if crn:
        say(console, f"correlation of the paired returns {result.correlation:.3f}; independent streams, same budget: "
                     f"{result.independent_difference:+.5f} +/- {result.independent_standard_error:.5f}")
        say(console, f"variance reduction of the difference: "
                     f"{vrf_text(result.variance_reduction, result.variance_reduction_interval, confidence_level)}")
    if exact_difference is not None:
        say(console, f"exact difference {exact_difference:+.5f}")
