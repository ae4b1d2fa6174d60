"""What the ``mcrl`` commands print: JSON documents, comparisons with exact answers, and rich tables.

Everything here is a pure function of results the library already computed; :mod:`mcrl.cli` only wires the
options to the library and calls these. Observations appear as ``StateSpace.to_json`` gives them: an int, or a
list such as ``[player_sum, dealer_card, usable_ace]``.

Comparisons with an exact model (Sutton & Barto ch. 4's dynamic programming, :mod:`mcrl.exact._solvers`):

* control: the learned greedy action agrees with the optimum in state ``s`` when it is one of the optimal
  actions ``{a : q*(s, a) >= max_b q*(s, b) - tol}``. The states compared are the exploring-start states the
  learner updated (for Blackjack-v1 the 200 states of Figure 5.2). Start values are the expected returns
  ``E[G_0]`` from where the method starts its episodes: uniform over the exploring-start states for ``es``,
  the environment's start distribution otherwise.
* prediction: over the entries with an estimate and a finite exact value, ``max |V - v|`` and
  ``rmse = sqrt(mean (V - v)^2)``; ``within_3se_fraction`` is the share of the entries with a standard error
  whose error is at most 3 standard errors.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mcrl._core.jsonable import json_ready
from mcrl._core.spaces import action_records, row_records, updated_states
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL

BLACKJACK_SUMS = tuple(range(21, 11, -1))
"""Rows of the textbook's Blackjack figures: player sum 21 at the top down to 12."""
BLACKJACK_DEALER_CARDS = tuple(range(1, 11))
"""Columns: the dealer's face-up card, ace (1) then 2..10."""
DISAGREEMENT_MARK = "*"
POLICY_WIDTH = 3
VALUE_WIDTH = 6
"""Characters per cell of a Blackjack policy table (``" S*"``) and value table (``" -0.54"``)."""
MAX_TABLE_ROWS = 40
"""Rows the generic human tables show before pointing at ``--json``."""


# ---------------------------------------------------------------------------------------------------- JSON


def json_text(document: dict[str, Any]) -> str:
    """The one JSON document a ``--json`` command prints (strict JSON: no NaN, no Infinity)."""
    return json.dumps(json_ready(document), allow_nan=False)


# ---------------------------------------------------------------------------------------- exact comparisons


def reachable_observations(model) -> np.ndarray:
    """int64: the observations an agent can be asked to act in.

    They are the observations of the model states some policy reaches, before the episode ends, from the start
    distribution or an exploring-start state (the states :func:`mcrl.exact._solvers.solve_optimal` solves).
    """
    from mcrl.exact._solvers import start_states

    return np.unique(model.observation_index[model.reachable(start_states(model))]).astype(np.int64)


def compared_states(env, updated: np.ndarray) -> np.ndarray:
    """int64: the exploring-start observations among the ``updated`` flat states (sorted)."""
    return np.intersect1d(env.exploring_start_states(), updated).astype(np.int64)


def states_agreeing(learned_actions: np.ndarray, optimal_actions: np.ndarray, states: np.ndarray) -> int:
    """How many ``states`` have their learned action among the optimal ones (``optimal_actions`` [O, A])."""
    return int(optimal_actions[states, learned_actions[states]].sum())


def start_value(model, solution, method: str) -> float:
    """``E[G_0]`` under the solution's policy from where ``method`` starts its episodes (module docstring)."""
    if method == "es":
        return float(np.mean(solution.v_model[model.es_states]))
    return float(solution.start_value)


TIME_LIMIT_HORIZON_MAX = 10_000
"""Step limits up to which ``mcrl control`` also solves the time-limited task (``horizon`` backward steps; the
envs without a TimeLimit have 100,000, where it would cost seconds)."""


def control_exact_summary(env, result, optimal, learned, horizon: int | None = None) -> dict[str, Any]:
    """The ``"exact"`` block of ``mcrl control``: start values and agreement with the optimal policy.

    ``optimal`` is the solution of :func:`~mcrl.exact._solvers.solve_optimal`; ``learned`` is the exact evaluation of
    the learned greedy policy, or None if it has none (with ``gamma = 1`` a greedy policy may loop forever). Both
    ignore the step limit; with ``horizon`` (the run's limit, at most :data:`TIME_LIMIT_HORIZON_MAX`) where the
    limit changes a start value, ``time_limit`` gives the values within it
    (:func:`~mcrl.exact._solvers.time_limited_start_values`).
    """
    states = compared_states(env, updated_states(result.visits))
    summary = {
        "start_distribution": "exploring-starts" if result.method == "es" else "environment",
        "optimal_start_value": start_value(env.model, optimal, result.method),
        "learned_start_value": None if learned is None else start_value(env.model, learned, result.method),
        "states_agreeing": states_agreeing(result.policy.greedy_actions(), optimal.optimal_actions, states),
        "states_compared": int(states.size),
    }
    if horizon is not None and horizon <= TIME_LIMIT_HORIZON_MAX and result.method != "es":
        from mcrl.exact._solvers import time_limited_start_values

        best, learned_within = time_limited_start_values(env.model, result.policy.probs, horizon, optimal.gamma)
        _, optimal_within = time_limited_start_values(env.model, optimal.policy, horizon, optimal.gamma)
        untruncated = (summary["optimal_start_value"], summary["learned_start_value"])
        if any(value is None or abs(value - within) > 1e-9 for value, within in
               zip(untruncated, (optimal_within, learned_within), strict=True)) or abs(best - optimal_within) > 1e-9:
            summary["time_limit"] = {"max_steps": horizon, "best_start_value": best,
                                     "learned_start_value": learned_within,
                                     "optimal_policy_start_value": optimal_within}
    return summary


def prediction_errors(estimate: np.ndarray, standard_error: np.ndarray, exact: np.ndarray) -> dict[str, Any]:
    """``max_abs_error``, ``rmse`` and ``within_3se_fraction`` of estimates against exact values (same shape).

    Entries without an estimate or an exact value are left out, and ``within_3se_fraction`` counts only the
    entries with a standard error. A value is None when there is nothing to compare.
    """
    estimate, standard_error, exact = (np.asarray(x, np.float64).ravel()
                                       for x in (estimate, standard_error, exact))
    compared = np.isfinite(estimate) & np.isfinite(exact)
    error = np.abs(estimate[compared] - exact[compared])
    se = standard_error[compared]
    with_se = np.isfinite(se)
    return {
        "max_abs_error": float(error.max()) if error.size else None,
        "rmse": float(np.sqrt(np.mean(error**2))) if error.size else None,
        "within_3se_fraction": float(np.mean(error[with_se] <= 3.0 * se[with_se])) if with_se.any() else None,
        "states_compared": int(compared.sum()),
    }


# --------------------------------------------------------------------------------------------- documents


def control_document(env, result, seed: int, exact: dict[str, Any] | None,
                     confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> dict[str, Any]:
    """The JSON document of ``mcrl control`` (schema in docs/cli.md); it lists only the updated states."""
    document = {"env": env.id, "seed": seed, **result.to_dict(),
                "mean_return": mean_return_record(result, confidence_level)}
    document["settings"] = {"gamma": result.gamma, "env_options": env.options, **result.settings}
    if exact is not None:
        document["exact"] = exact
    return document


def standard_error_text(se: float | None) -> str:
    return "-" if se is None or not math.isfinite(se) else f"{se:.2g}"


PLAYED_BY = {"es": "greedy after an exploring start", "on-policy": "the epsilon-soft policy as it learned",
             "off-policy": "the behaviour policy, not the learned one"}
"""Whose returns a control run's mean return is, by method (the episodes it played)."""


def mean_return_text(record: dict[str, Any], method: str | None = None) -> str:
    """One line: the post-burn-in mean return of the episodes a run of ``method`` played, with its standard error
    and interval."""
    first, last = record["rounds"]
    low, high = record["ci"]
    if last == 0:
        rounds = f"the only round ({record['n_episodes']:,} episodes)"
    else:
        rounds = f"rounds {first}-{last} of 0-{last} ({record['n_episodes']:,} episodes, after the burn-in)"
    who = f" ({PLAYED_BY[method]})" if method in PLAYED_BY else ""
    return (f"mean return of the episodes played{who}, {rounds}: "
            f"{format_number(record['mean'])} ± {standard_error_text(record['standard_error'])} (this run's standard "
            f"error, from its rounds; {100 * record['confidence_level']:g}% CI [{format_number(low)}, "
            f"{format_number(high)}]; while the policy still learns, runs of other seeds differ by more: --seeds K)")


def mean_return_record(result, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> dict[str, Any]:
    """The mean return ``G_0`` of a control run's episodes with its Monte Carlo standard error (batch means, one
    batch per round; :mod:`mcrl.diagnostics._convergence`): after the burn-in (the first half of the rounds), which is
    what the run settled at, and over all rounds."""
    from mcrl.diagnostics._convergence import control_diagnostics

    report = control_diagnostics(result)
    sizes = np.diff(np.asarray(result.curve_episodes), prepend=0)
    return {
        "mean": report.post_burn_in_mean_return, "standard_error": report.post_burn_in_mean_return_se,
        "ci": list(report.post_burn_in_confidence_interval(confidence_level)), "confidence_level": confidence_level,
        "rounds": [report.burn_in_rounds, report.n_rounds - 1],
        "n_episodes": int(sizes[report.burn_in_rounds:].sum()),
        "all_rounds": {"mean": report.mean_return, "standard_error": report.mean_return_se,
                       "ci": list(report.confidence_interval(confidence_level))},
    }


def prediction_document(env, policy_spec: str, seed: int, result,
                        exact: dict[str, Any] | None) -> dict[str, Any]:
    """The JSON document of ``mcrl predict`` (schema in docs/cli.md)."""
    document = {"env": env.id, "policy": policy_spec, "seed": seed, **result.to_dict(), "env_options": env.options}
    if exact is not None:
        document["exact"] = exact
    return document


def exact_document(env, solution, states: np.ndarray, policy_spec: str | None) -> dict[str, Any]:
    """The JSON document of ``mcrl exact``: values and actions over ``states`` (flat observation indices)."""
    space = env.state_space
    policy = action_records(space, np.argmax(solution.policy, axis=1), states)
    if solution.optimal_actions is not None:
        for entry, s in zip(policy, states, strict=True):
            entry["optimal_actions"] = np.flatnonzero(solution.optimal_actions[s]).tolist()
    return {
        "env": env.id,
        "policy_spec": policy_spec,
        "gamma": solution.gamma,
        "start_value": solution.start_value,
        "env_options": env.options,
        "values": [{"state": space.to_json(int(s)), "value": solution.v[s]} for s in states],
        "q": row_records(space, solution.q, states, "values"),
        "policy": policy,
    }


# ----------------------------------------------------------------------------------------------- tables


def blackjack_index(player_sum: int, dealer_card: int, usable_ace: int) -> int:
    """The flat index of a Blackjack observation (``StateSpace`` mixed radix over sizes 32, 11, 2)."""
    return player_sum * 22 + dealer_card * 2 + usable_ace


def blackjack_grid(title: str, usable_ace: int, cell: Callable[[int], str], width: int = POLICY_WIDTH):
    """A rich table in the layout of Sutton & Barto Figures 5.1/5.2: player sum 21..12 by dealer card A..10.

    ``cell(flat_index)`` gives the text of each cell, right-aligned in ``width`` characters.
    """
    from rich.table import Table

    table = Table(title=title, box=None, padding=0, header_style="bold underline")
    table.add_column("sum", justify="right", style="bold", min_width=3)
    for card in BLACKJACK_DEALER_CARDS:
        table.add_column("A" if card == 1 else str(card), justify="right", min_width=width)
    for player_sum in BLACKJACK_SUMS:
        table.add_row(str(player_sum), *(cell(blackjack_index(player_sum, card, usable_ace))
                                         for card in BLACKJACK_DEALER_CARDS))
    return table


def side_by_side(*renderables):
    """The renderables in a row with a gap between them, on more rows when the console is too narrow."""
    from rich.columns import Columns

    return Columns(renderables, padding=(0, 4))


def policy_letter(action: int) -> str:
    return "SH"[action]


def value_cell(values: np.ndarray) -> Callable[[int], str]:
    """Cells of a value table: two decimals, blank where there is no value."""
    return lambda s: "" if not np.isfinite(values[s]) else f"{values[s]:+.2f}"


def blackjack_policy_tables(learned: np.ndarray, defined: np.ndarray, optimal=None) -> list:
    """The learned policy (``S``/``H``) beside the optimal one if given, usable ace first (Figure 5.2).

    ``optimal`` is an :class:`~mcrl.exact._solvers.ExactSolution` of ``solve_optimal``. Learned cells whose action is
    not optimal carry ``*``; states the learner never updated show ``.``.
    """
    def learned_cell(s: int) -> str:
        if not defined[s]:
            return "."
        if optimal is not None and not optimal.optimal_actions[s, learned[s]]:
            return f"[bold red]{policy_letter(learned[s])}{DISAGREEMENT_MARK}[/]"
        return policy_letter(learned[s])

    best = None if optimal is None else np.argmax(optimal.policy, axis=1)
    rows = []
    for usable, label in ((1, "usable ace"), (0, "no usable ace")):
        grids = [blackjack_grid(f"learned, {label}", usable, learned_cell)]
        if best is not None:
            grids.append(blackjack_grid(f"optimal, {label}", usable, lambda s: policy_letter(best[s])))
        rows.append(side_by_side(*grids))
    return rows


def blackjack_exact_tables(solution) -> list:
    """The policy of an exact solution beside its values, each in the textbook's layout."""
    actions = np.argmax(solution.policy, axis=1)
    rows = []
    for usable, label in ((1, "usable ace"), (0, "no usable ace")):
        rows.append(side_by_side(
            blackjack_grid(f"policy, {label}", usable, lambda s: policy_letter(actions[s])),
            blackjack_grid(f"v, {label}", usable, value_cell(solution.v), VALUE_WIDTH),
        ))
    return rows


def blackjack_value_tables(values: np.ndarray, exact: np.ndarray | None) -> list:
    """State values in Figure 5.1's layout, the estimate beside the exact values when there are some."""
    rows = []
    for usable, label in ((1, "usable ace"), (0, "no usable ace")):
        grids = [blackjack_grid(f"estimate, {label}", usable, value_cell(values), VALUE_WIDTH)]
        if exact is not None:
            grids.append(blackjack_grid(f"exact, {label}", usable, value_cell(exact), VALUE_WIDTH))
        rows.append(side_by_side(*grids))
    return rows


def observation_text(state_space, s: int) -> str:
    from rich.markup import escape

    return escape(json.dumps(state_space.to_json(int(s))))


def action_label(env, a: int) -> str:
    return env.action_names[a] if a < len(env.action_names) else str(a)


def format_number(x: float | None, digits: int = 4) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def first_rows(states: np.ndarray) -> tuple[np.ndarray, int]:
    """The first ``MAX_TABLE_ROWS`` states and how many were left out."""
    return states[:MAX_TABLE_ROWS], max(0, len(states) - MAX_TABLE_ROWS)


MAX_ACTION_COLUMNS = 4
"""Tables show a column per action up to this many actions; beyond (the racetrack's 9), only the chosen action's
value, so that the table fits a terminal (``--json`` has every action's)."""

MAX_ACTIONS_LISTED = 3
"""The optimal actions of a state are listed up to this many; beyond, counted (``5 of 9``)."""


def control_table(env, result, optimal) -> tuple[Any, int]:
    """A table of the updated states: greedy action, ``Q`` per action (or of the greedy action only, for more than
    :data:`MAX_ACTION_COLUMNS` actions), visits, optimal actions if known."""
    from rich.table import Table

    states, left_out = first_rows(updated_states(result.visits))
    greedy = result.policy.greedy_actions()
    every_action = env.n_actions <= MAX_ACTION_COLUMNS
    title = f"greedy policy learned by {result.method}" + (", Q of every action" if every_action else "")
    table = Table(title=title)
    table.add_column("state")
    table.add_column("action")
    for a in range(env.n_actions) if every_action else ():
        table.add_column(action_label(env, a), justify="right")  # Q's column of the action
    if not every_action:
        table.add_column("Q", justify="right")  # of the greedy action
    q_se = getattr(result, "q_standard_error", None)
    if q_se is not None:
        table.add_column("SE", justify="right")  # the Monte Carlo standard error of Q(s, action)
    table.add_column("visits", justify="right")
    if optimal is not None:
        table.add_column("best", overflow="fold")  # the exact optimal actions
    for s in states:
        row = [observation_text(env.state_space, s), action_label(env, greedy[s])]
        row += [format_number(result.q[s, a]) for a in (range(env.n_actions) if every_action else [greedy[s]])]
        if q_se is not None:
            row.append(format_number(q_se[s, greedy[s]]))
        row.append(str(int(result.visits[s].sum())))
        if optimal is not None:
            best = optimal_actions_text(env, optimal.optimal_actions[s])
            row.append(best if optimal.optimal_actions[s, greedy[s]] else f"{best} {DISAGREEMENT_MARK}")
        table.add_row(*row)
    return table, left_out


def optimal_actions_text(env, optimal: np.ndarray) -> str:
    """A state's optimal actions (a boolean row): listed up to :data:`MAX_ACTIONS_LISTED`, else counted."""
    best = np.flatnonzero(optimal)
    if len(best) > MAX_ACTIONS_LISTED:
        return "any" if len(best) == env.n_actions else f"{len(best)} of {env.n_actions}"
    return ", ".join(action_label(env, a) for a in best)


def prediction_table(env, result, exact_values: np.ndarray | None) -> tuple[Any, int]:
    """A table of the counted entries: estimate, standard error, visits, and the exact value if known."""
    from rich.table import Table

    entries = np.argwhere(result.visits > 0)
    table = Table(title=f"{result.method} estimate of {result.target}")
    table.add_column("state")
    if result.target == "q":
        table.add_column("action")
    for name in ("estimate", "std. error", "visits"):
        table.add_column(name, justify="right")
    if exact_values is not None:
        table.add_column("exact", justify="right")
    for index in entries[:MAX_TABLE_ROWS]:
        key = tuple(index)
        row = [observation_text(env.state_space, index[0])]
        if result.target == "q":
            row.append(action_label(env, int(index[1])))
        row += [format_number(result.values[key]), format_number(result.standard_error[key]),
                str(int(result.visits[key]))]
        if exact_values is not None:
            row.append(format_number(exact_values[key]))
        table.add_row(*row)
    return table, max(0, len(entries) - MAX_TABLE_ROWS)


def exact_table(env, solution, states: np.ndarray) -> tuple[Any, int]:
    """A table of exact values and of the policy's (most probable or optimal) action per state."""
    from rich.table import Table

    shown, left_out = first_rows(states)
    actions = np.argmax(solution.policy, axis=1)
    every_action = env.n_actions <= MAX_ACTION_COLUMNS  # else v is the chosen action's q
    table = Table(title="exact values")
    table.add_column("state")
    table.add_column("v", justify="right")
    for a in range(env.n_actions) if every_action else ():
        table.add_column(f"q({action_label(env, a)})", justify="right", overflow="fold")
    table.add_column("action")
    for s in shown:
        row = [observation_text(env.state_space, s), format_number(solution.v[s])]
        row += [format_number(solution.q[s, a]) for a in range(env.n_actions) if every_action]
        row.append(action_label(env, actions[s]))
        table.add_row(*row)
    return table, left_out


def environment_table(entries: Sequence[tuple[str, str]]):
    from rich.table import Table

    table = Table(title="environments")
    table.add_column("id", style="bold")
    table.add_column("description")
    for env_id, summary in entries:
        table.add_row(env_id, summary)
    return table


# ------------------------------------------------------------------------------------------ off-policy evaluation


def evaluation_headline(document: dict[str, Any]) -> str:
    rate = document["steps_per_second"]
    rate_text = "" if rate is None else f", {rate:,.0f} steps/s"
    return (f"{document['target']} on {document['n_episodes']:,} episodes ({document['n_steps']:,} steps) of "
            f"{document['logs']}: {document['seconds']:.2f} s{rate_text}")


def interval_text(ci: Sequence[float | None]) -> str:
    low, high = ci
    return f"[{format_number(low)}, {'inf' if high is None else format_number(high)}]"


def estimates_table(estimates: dict[str, dict[str, Any]]):
    """Each estimate with its standard error and interval (rich)."""
    from rich.table import Table

    any_estimate = next(iter(estimates.values()))
    level = f"{100 * any_estimate['confidence_level']:g}%"
    methods = list(dict.fromkeys(e["ci_method"] for e in estimates.values()))
    table = Table(title=f"estimates of the target's expected return ({level} {' / '.join(methods)} intervals)")
    table.add_column("estimator", style="bold")
    table.add_column("value", justify="right")
    table.add_column("std. error", justify="right")
    table.add_column(f"{level} interval", justify="right", no_wrap=True)
    if len(methods) > 1:
        table.add_column("interval method")
    table.add_column("episodes used", justify="right")
    for name, e in estimates.items():
        method = [e["ci_method"]] if len(methods) > 1 else []
        table.add_row(name, format_number(e["value"]), format_number(e["standard_error"]), interval_text(e["ci"]),
                      *method, f"{e['n_episodes']:,}")
    return table


def comparison_table(comparison: dict[str, Any]):
    """Both targets' values and the paired difference (rich)."""
    from rich.table import Table

    level = f"{100 * comparison['confidence_level']:g}%"
    table = Table(title=f"comparison by {comparison['estimator']} ({comparison['ci_method']}, paired)")
    table.add_column("")
    table.add_column("value", justify="right")
    table.add_column("std. error", justify="right")
    table.add_column(f"{level} interval", justify="right", no_wrap=True)
    for side in ("a", "b"):
        entry = comparison[side]
        table.add_row(str(entry["target"]), format_number(entry["value"]), format_number(entry["standard_error"]),
                      interval_text(entry["ci"]))
    label = f"{comparison['a']['target']} - {comparison['b']['target']}"
    table.add_row(f"[bold]{label}[/]", format_number(comparison["difference"]),
                  format_number(comparison["standard_error"]), interval_text(comparison["ci"]))
    return table


def diagnostics_table(d: dict[str, Any]):
    """The main diagnostics (rich); ``--json`` and the report have all of them."""
    from rich.table import Table

    def share(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.3g}%"

    table = Table(title="diagnostics", show_header=False)
    table.add_column("diagnostic")
    table.add_column("value", justify="right")
    rows = [
        ("Kish effective sample size", f"{format_number(d['ess'], 1)} ({share(d['ess_fraction'])} of "
                                       f"{d['n_episodes']:,} episodes)"),
        ("heaviest episode's share of the weight", share(d["max_weight"])),
        ("episodes of weight 0", f"{d['zero_weight_episodes']:,} ({share(d['zero_weight_share'])})"),
        ("episode lengths (min / mean / max)", f"{d['length_min']} / {d['length_mean']:.3g} / {d['length_max']}"),
        ("terminated / truncated", f"{d['n_terminated']:,} / {d['n_truncated']:,}"),
    ]
    if d.get("clip") is not None:
        rows.append(("steps clipped", f"{d['clipped_steps']:,}"))
    if d.get("truncate") is not None:
        rows.append(("episodes whose weight was capped", f"{d['capped_episodes']:,}"))
    if d["ess_t_collapse_step"] is not None:
        rows.append(("per-decision ESS collapses at step", str(d["ess_t_collapse_step"])))
    if d["support_check"] == "states":
        rows.append(("states outside the behaviour's support", str(d["support_violation_states_certain"])))
        rows.append(("... other states, target actions unlogged", str(d["support_violation_states_uncertain"])))
    elif d["support_check"] == "actions":
        rows.append(("target mass on never-logged actions", share(d["support_violation_mass"])))
    else:
        rows.append(("support of the target", "not checked (a target column gives no other actions)"))
    rows.append(("smallest behaviour probability", format_number(d["min_behavior_prob"])))
    for label, value in rows:
        table.add_row(label, value)
    return table
