"""What the ``mcrl`` commands print: JSON documents, comparisons with exact answers, and rich tables.

Everything here is a pure function of results the library already computed; :mod:`mcrl.cli` only wires the
options to the library and calls these. Observations appear as ``StateSpace.to_json`` gives them: an int, or a
list such as ``[player_sum, dealer_card, usable_ace]``.

Comparisons with an exact model (Sutton & Barto ch. 4's dynamic programming, :mod:`mcrl._exact`):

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcrl._errors import McrlInputError
from mcrl._json import json_ready
from mcrl._spaces import StateSpace

BLACKJACK_ID = "Blackjack-v1"
BLACKJACK_NAMES = ("player_sum", "dealer_card", "usable_ace")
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


def updated_states(visits: np.ndarray) -> np.ndarray:
    """int64: the flat states updated; ``visits`` is ``[n_states]`` or ``[n_states, n_actions]``."""
    counts = visits if visits.ndim == 1 else visits.sum(axis=1)
    return np.flatnonzero(counts > 0).astype(np.int64)


def action_records(state_space, actions: np.ndarray, states: np.ndarray) -> list[dict[str, Any]]:
    """``[{"state": OBS, "action": A}]`` for the given flat states."""
    return [{"state": state_space.to_json(int(s)), "action": int(actions[s])} for s in states]


def row_records(state_space, table: np.ndarray, states: np.ndarray, field: str) -> list[dict[str, Any]]:
    """``[{"state": OBS, field: [x_0, x_1, ...]}]``: each state's row of a ``[n_states, n_actions]`` table."""
    return [{"state": state_space.to_json(int(s)), field: table[s].tolist()} for s in states]


# ---------------------------------------------------------------------------------------- exact comparisons


def reachable_observations(model) -> np.ndarray:
    """int64: the observations an agent can be asked to act in.

    They are the observations of the model states some policy reaches, before the episode ends, from the start
    distribution or an exploring-start state (the states :func:`mcrl._exact.solve_optimal` solves).
    """
    from mcrl._exact import action_mixer, edge_pattern, pair_dynamics, reachable, start_states

    every_action = np.ones((model.n_states, model.n_actions))
    graph = edge_pattern(action_mixer(every_action) @ pair_dynamics(model).transition)
    relevant = reachable(graph, start_states(model))
    return np.unique(model.observation_index[relevant]).astype(np.int64)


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


def control_exact_summary(env, result, optimal, learned) -> dict[str, Any]:
    """The ``"exact"`` block of ``mcrl control``: start values and agreement with the optimal policy.

    ``optimal`` is the solution of :func:`~mcrl._exact.solve_optimal`; ``learned`` is the exact evaluation of
    the learned greedy policy, or None if it has none (with ``gamma = 1`` a greedy policy may loop forever).
    """
    states = compared_states(env, updated_states(result.visits))
    return {
        "start_distribution": "exploring-starts" if result.method == "es" else "environment",
        "optimal_start_value": start_value(env.model, optimal, result.method),
        "learned_start_value": None if learned is None else start_value(env.model, learned, result.method),
        "states_agreeing": states_agreeing(result.policy.greedy_actions(), optimal.optimal_actions, states),
        "states_compared": int(states.size),
    }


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


def control_document(env, result, seed: int, exact: dict[str, Any] | None) -> dict[str, Any]:
    """The JSON document of ``mcrl control`` (schema in docs/cli.md); it lists only the updated states."""
    states = updated_states(result.visits)
    space = env.state_space
    document = {
        "env": env.id,
        "method": result.method,
        "episodes": result.n_episodes,
        "seed": seed,
        "seconds": result.seconds,
        "episodes_per_second": result.episodes_per_second,
        "policy": action_records(space, result.policy.greedy_actions(), states),
        "q": row_records(space, result.q, states, "values"),
        "visits": row_records(space, result.visits, states, "counts"),
        "n_steps": result.n_steps,
        "n_truncated": result.n_truncated,
        "settings": {"gamma": result.gamma, "env_options": env.options, **result.settings},
        "mean_return": mean_return_record(result),
    }
    if getattr(result, "q_standard_error", None) is not None:
        document["q_standard_error"] = row_records(space, result.q_standard_error, states, "standard_errors")
    if exact is not None:
        document["exact"] = exact
    return document


def standard_error_text(se: float | None) -> str:
    return "-" if se is None or not math.isfinite(se) else f"{se:.2g}"


def mean_return_text(record: dict[str, Any]) -> str:
    """One line: the post-burn-in mean return with its standard error and interval."""
    first, last = record["rounds"]
    low, high = record["confidence_interval"]
    return (f"mean return of rounds {first + 1}-{last} ({record['episodes']:,} episodes, after the burn-in): "
            f"{format_number(record['mean'])} ± {standard_error_text(record['standard_error'])} (Monte Carlo standard "
            f"error; 95% CI [{format_number(low)}, {format_number(high)}])")


def mean_return_record(result) -> dict[str, Any]:
    """The mean return ``G_0`` of a control run's episodes with its Monte Carlo standard error (batch means, one
    batch per round; :mod:`mcrl._convergence`): after the burn-in (the first half of the rounds), which is what
    the run settled at, and over all rounds."""
    from mcrl._convergence import control_diagnostics

    report = control_diagnostics(result)
    sizes = np.diff(np.asarray(result.curve_episodes), prepend=0)
    return {
        "mean": report.post_burn_in_mean_return, "standard_error": report.post_burn_in_mean_return_se,
        "confidence_interval": list(report.post_burn_in_confidence_interval()),
        "rounds": [report.burn_in_rounds, report.n_rounds], "episodes": int(sizes[report.burn_in_rounds:].sum()),
        "all_rounds": {"mean": report.mean_return, "standard_error": report.mean_return_se,
                       "confidence_interval": list(report.confidence_interval())},
    }


def value_records(result) -> list[dict[str, Any]]:
    """``[{"state", ("action",) "value", "standard_error", "visits"}]`` for every counted entry."""
    space = result.state_space
    records = []
    for index in np.argwhere(result.visits > 0):
        entry: dict[str, Any] = {"state": space.to_json(int(index[0]))}
        if result.target == "q":
            entry["action"] = int(index[1])
        key = tuple(index)
        entry |= {
            "value": result.values[key],
            "standard_error": result.standard_error[key],
            "visits": result.visits[key],
        }
        records.append(entry)
    return records


def prediction_document(env, policy_spec: str, seed: int, result,
                        exact: dict[str, Any] | None) -> dict[str, Any]:
    """The JSON document of ``mcrl predict`` (schema in docs/cli.md)."""
    document = {
        "env": env.id,
        "policy": policy_spec,
        "method": result.method,
        "target": result.target,
        "gamma": result.gamma,
        "step_size": result.step_size,
        "episodes": result.n_episodes,
        "seed": seed,
        "seconds": result.seconds,
        "episodes_per_second": result.n_episodes / result.seconds if result.seconds > 0 else None,
        "n_steps": result.n_steps,
        "n_truncated": result.n_truncated,
        "env_options": env.options,
        "values": value_records(result),
    }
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


def is_blackjack(env) -> bool:
    """Whether the env is Blackjack-v1 with mcrl's observation layout (the textbook's figures apply)."""
    return env.id == BLACKJACK_ID and tuple(env.state_space.names) == BLACKJACK_NAMES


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

    ``optimal`` is an :class:`~mcrl._exact.ExactSolution` of ``solve_optimal``. Learned cells whose action is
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


def control_table(env, result, optimal) -> tuple[Any, int]:
    """A table of the updated states: greedy action, ``Q`` per action, visits, optimal actions if known."""
    from rich.table import Table

    states, left_out = first_rows(updated_states(result.visits))
    greedy = result.policy.greedy_actions()
    table = Table(title=f"greedy policy learned by {result.method}")
    table.add_column("state")
    table.add_column("action")
    for a in range(env.n_actions):
        table.add_column(f"Q({action_label(env, a)})", justify="right")
    q_se = getattr(result, "q_standard_error", None)
    if q_se is not None:
        table.add_column("SE", justify="right")  # the Monte Carlo standard error of Q(s, action)
    table.add_column("visits", justify="right")
    if optimal is not None:
        table.add_column("optimal", no_wrap=True)
    for s in states:
        row = [observation_text(env.state_space, s), action_label(env, greedy[s])]
        row += [format_number(result.q[s, a]) for a in range(env.n_actions)]
        if q_se is not None:
            row.append(format_number(q_se[s, greedy[s]]))
        row.append(str(int(result.visits[s].sum())))
        if optimal is not None:
            best = ", ".join(action_label(env, a) for a in np.flatnonzero(optimal.optimal_actions[s]))
            row.append(best if optimal.optimal_actions[s, greedy[s]] else f"{best} {DISAGREEMENT_MARK}")
        table.add_row(*row)
    return table, left_out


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
    table = Table(title="exact values")
    table.add_column("state")
    table.add_column("v", justify="right")
    for a in range(env.n_actions):
        table.add_column(f"q({action_label(env, a)})", justify="right")
    table.add_column("action")
    for s in shown:
        row = [observation_text(env.state_space, s), format_number(solution.v[s])]
        row += [format_number(solution.q[s, a]) for a in range(env.n_actions)]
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


DEFAULT_OPE_ESTIMATORS = ("ois", "wis", "pdis", "wpdis", "dr", "wdr")
COLUMN_TARGET_ESTIMATORS = ("ois", "wis", "pdis", "wpdis")
"""Without a policy table there is no ``V(s) = sum_a pi(a | s) Q(s, a)``, so no doubly robust estimate."""
BOUND_ESTIMATORS = ("ois",)
"""The default of ``--ci bernstein`` and ``hcope``, which need per-episode terms of known range."""
TARGET_COLUMNS = ("target_prob", "target_logp")
EXPECTED_ESTIMATORS = ("epdis", "wepdis")
"""The expected (Rao-Blackwellised) per-decision estimators of :mod:`mcrl.ope._expected`: never a default, since they
need ``pi(a | s)`` of every action (``--target P``) and all episodes in memory."""
REWARD_MODELS = ("auto", "env", "fitted")
EXPECTED_INTERVAL = (
    "normal interval value -/+ z se on the per-episode terms (with a fitted table each term includes the episode's "
    "influence through the table it helped fit; delta-method pseudo-values for wepdis): needs a finite variance and "
    "enough episodes for the central limit theorem; not valid under infinite variance")
EXPECTED_COVERAGE = ("under coverage (the behaviour gives positive probability to every action the target can take) "
                     "each step's term is replaced by its conditional expectation given the history")


def column_mapping(items: Sequence[str]) -> dict[str, str]:
    """``{"episode_id": "session"}`` from repeated ``--column CANON=NAME``; McrlInputError for a malformed item."""
    mapping: dict[str, str] = {}
    for item in items:
        canonical, sep, name = (part.strip() for part in item.partition("="))
        if not sep or not canonical or not name:
            raise McrlInputError(f"--column {item!r} must be CANON=NAME, e.g. episode_id=session")
        if canonical in mapping:
            raise McrlInputError(f"--column {canonical} is given twice")
        mapping[canonical] = name
    return mapping


def chosen_estimators(listing: str | None, column_target: bool, ci: str) -> tuple[str, ...]:
    """The estimators of ``--estimators a,b,c`` (the default depends on the target and the interval)."""
    if listing is None:
        if ci in ("bernstein", "hcope"):
            return BOUND_ESTIMATORS
        return COLUMN_TARGET_ESTIMATORS if column_target else DEFAULT_OPE_ESTIMATORS
    names = tuple(name.strip() for name in listing.split(","))
    if not all(names):
        raise McrlInputError(f"--estimators {listing!r}: a comma-separated list such as ois,wis,pdis")
    return names


def split_estimators(chosen: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(those of mcrl.ope._intervals, the expected per-decision ones)`` of ``chosen``, each in the order asked;
    McrlInputError for an unknown name or a name listed twice."""
    from mcrl.ope._estimators import ESTIMATORS

    for name in chosen:
        if name not in ESTIMATORS and name not in EXPECTED_ESTIMATORS:
            raise McrlInputError(f"unknown estimator {name!r}; choose from "
                                 f"{', '.join((*ESTIMATORS, *EXPECTED_ESTIMATORS))}")
    if len(set(chosen)) != len(chosen):
        raise McrlInputError(f"estimator listed twice in {', '.join(chosen)}")
    return (tuple(n for n in chosen if n not in EXPECTED_ESTIMATORS),
            tuple(n for n in chosen if n in EXPECTED_ESTIMATORS))


def check_expected_options(listing: str | None, *, column_target: bool, stream: bool, scaled: bool,
                           compare_estimator: str, reward_model: str | None, clip: float | None,
                           truncate: float | None) -> tuple[str, ...]:
    """The expected per-decision estimators of ``--estimators`` (docs/ope-cli.md); McrlInputError naming the first
    option they cannot honour, before anything is read."""
    if compare_estimator in EXPECTED_ESTIMATORS:
        raise McrlInputError(f"--compare-estimator {compare_estimator} is not available: the paired comparison of two "
                             "targets has no expected per-decision form; use pdis or wpdis")
    names = tuple(n.strip() for n in (listing or "").split(",") if n.strip() in EXPECTED_ESTIMATORS)
    if not names:
        if reward_model is not None:
            raise McrlInputError(f"--reward-model applies to {' and '.join(EXPECTED_ESTIMATORS)}; add one to "
                                 "--estimators")
        return names
    what = " and ".join(names)
    needs, is_, does = ("need", "are", "do") if len(names) > 1 else ("needs", "is", "does")
    if column_target:
        raise McrlInputError(f"{what} {needs} the target's probabilities of every action in every state (--target P), "
                             "not only those of the logged actions (--target-column)")
    if stream:
        raise McrlInputError(f"{what} {is_} not available with --stream: the cross-fitted reward table and the paired "
                             "variance reduction need every episode in memory; drop --stream")
    if scaled:
        raise McrlInputError(f"{what} {is_} not available with --seeds or --executor: partitioned evaluation merges "
                             "sums over files, and the cross-fitted reward table needs every episode at once")
    if clip is not None or truncate is not None:
        raise McrlInputError(f"{what} {does} not clip or truncate the importance weights: drop --clip and --truncate, "
                             f"or evaluate {what} separately")
    return names


def expected_reward_env(reward_model: str | None, env):
    """The environment whose model gives ``rbar`` for ``--reward-model`` (None: fit the table on the logs)."""
    model = getattr(env, "model", None)
    if reward_model == "env" and model is None:
        name = "the logs record no environment" if env is None else f"{env.id} has no exact model"
        raise McrlInputError(f"--reward-model env needs an environment with an exact model, and {name}: use "
                             "--reward-model fitted (or auto)")
    if reward_model == "fitted" or model is None:
        return None
    return env


def parsed_return_range(text: str | None) -> tuple[float, float] | None:
    """``(low, high)`` of ``--return-range LOW,HIGH``."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        low, high = (float(part) for part in parts)
    except ValueError:
        raise McrlInputError(f"--return-range {text!r} must be two numbers LOW,HIGH, e.g. -1,1") from None
    return low, high


def target_column_spec(column: str) -> dict[str, str]:
    """The loader's column target of ``--target-column``."""
    if column not in TARGET_COLUMNS:
        raise McrlInputError(f"--target-column is target_prob or target_logp, not {column!r} (for a column of "
                             f"another name add --column target_prob={column} or --column target_logp={column})")
    return {"column": column}


@dataclass(frozen=True)
class RecordedSpaces:
    """The state space and actions a log's metadata records, with its environment id and options (None if none):
    what a policy file is read over when the environment itself cannot be made."""

    state_space: StateSpace
    n_actions: int
    id: str | None
    options: dict[str, Any] | None = None


def recorded_spaces(logs: Path) -> RecordedSpaces | None:
    """The :class:`RecordedSpaces` of a Parquet log with ``mcrl`` metadata, else None."""
    from mcrl._logs import log_files, parquet_schemas, recorded_layout
    from mcrl.ope._loading import log_format

    if log_format(logs) != "parquet":
        return None
    files = log_files(logs)
    layout = recorded_layout(files, parquet_schemas(files))
    if layout.get("state_space") is None or layout.get("n_actions") is None:
        return None
    return RecordedSpaces(layout["state_space"], int(layout["n_actions"]), layout.get("env_id"),
                          layout.get("env_options"))


def log_stem(logs: Path) -> str:
    """The name of a log without its format and compression suffixes (``sessions.csv.gz`` -> ``sessions``)."""
    name = logs.name
    for suffix in (".gz", ".bz2", ".zst"):
        name = name.removesuffix(suffix)
    for suffix in (".parquet", ".csv", ".jsonl", ".ndjson", ".json"):
        name = name.removesuffix(suffix)
    return name or "logs"


def skipped_record(loaded) -> dict[str, Any]:
    """The ``"skipped"`` block: episodes and rows set aside, why (the first ones), and the quarantine file."""
    skipped = loaded.skipped
    return {
        "n_episodes": skipped.n_episodes,
        "n_rows": skipped.n_rows,
        "episodes": [{"episode_id": episode_id, "reason": reason} for episode_id, reason in skipped.episodes],
        "quarantine": None if loaded.quarantine_path is None else str(loaded.quarantine_path),
    }


def skipped_warning(skipped: dict[str, Any]) -> list[dict[str, Any]]:
    """A warning when episodes were set aside (nothing is dropped silently)."""
    if not skipped["n_episodes"]:
        return []
    first = skipped["episodes"][0] if skipped["episodes"] else None
    example = f"; the first, episode {first['episode_id']}: {first['reason']}" if first else ""
    message = (f"{skipped['n_episodes']:,} episodes ({skipped['n_rows']:,} rows) failed a check and were set aside "
               f"in {skipped['quarantine']}{example}")
    return [{"code": "skipped_episodes", "message": message, "value": skipped["n_episodes"], "threshold": 0}]


def comparison_record(comparison, name_a: str, name_b: str) -> dict[str, Any]:
    """``Comparison.to_dict()`` with each side's target named."""
    record = comparison.to_dict()
    record["a"]["target"], record["b"]["target"] = name_a, name_b
    return record


def expected_interval_note(estimator: str, ci: str, n_episodes: int, confidence: float) -> str:
    """What the normal interval of an expected per-decision estimate stands in for, given ``--ci``."""
    if ci != "t":
        return (f"--ci {ci} is not implemented for {estimator}: this is its normal interval, from the standard error "
                "of its per-episode terms")
    from scipy.stats import norm, t

    ratio = t.ppf(0.5 + confidence / 2, n_episodes - 1) / norm.ppf(0.5 + confidence / 2)
    return f"normal quantile z, not Student t's: with {n_episodes:,} episodes t_(n-1) / z = {ratio:.5f}"


def expected_record(result, *, requested: str, ci: str, seed: dict[str, Any] | None, n_truncated: int
                    ) -> dict[str, Any]:
    """The ``estimates`` entry of an :class:`~mcrl.ope._expected.ExpectedPerDecision`: the keys of the other
    estimates plus ``variance_reduction`` (against pdis, or wpdis for wepdis, paired on the same episodes),
    ``variance_reduction_whole_episode`` (against ois or wis) and ``reward_model``."""
    from mcrl.ope._estimators import clipping_report
    from mcrl.ope._intervals import SHARED_ASSUMPTION

    low, high = result.confidence_interval()
    assumptions = [f"{EXPECTED_COVERAGE}: {result.unbiased_by}", SHARED_ASSUMPTION]
    if n_truncated:
        assumptions.append(f"{n_truncated} episodes were cut by a step limit: they count as ending at the cut, so "
                           "this estimates the return up to the cut")
    assumptions.append(EXPECTED_INTERVAL)
    notes = [expected_interval_note(result.estimator, ci, result.n_episodes, result.confidence_level)]
    coverage = result.coverage
    if coverage.unseen_pairs:
        notes.append(f"{coverage.unseen_pairs:,} table entries the target can take were never seen by the fit half: "
                     f"{coverage.sampled_steps:,} steps keep their sampled per-decision term")
    per_decision, whole_episode = (vr.to_dict() for vr in result.variance_reduction)
    per_decision["interval_method"] = "delta method on log(se_baseline^2 / se^2), paired episode terms"
    no_clipping = clipping_report(None, None, np.empty((0, 4)), np.empty(0), 0)
    return json_ready({
        "estimator": result.estimator, "value": result.value, "standard_error": result.standard_error,
        "ci": [low, high], "ci_method": "normal", "confidence": result.confidence_level,
        "n_episodes": result.n_episodes, "gamma": result.gamma, "assumptions": assumptions, "notes": notes,
        "clipping": vars(no_clipping),
        "variance_reduction": per_decision, "variance_reduction_whole_episode": whole_episode,
        "reward_model": {"requested": requested, "source": "env" if result.reward_model == "model" else "fitted",
                         "detail": result.reward_model_detail if seed is None else (
                             "mean reward per (first step or later, state, action), 2-fold cross-fitted on halves "
                             f"drawn with SeedSequence({seed['entropy']}).spawn(3)[2]"),
                         "seed": seed, "coverage": vars(coverage),
                         "aliased_observations": result.aliased_observations},
    })


def expected_lines(estimates: dict[str, dict[str, Any]]) -> list[str]:
    """One line per expected per-decision estimate: its variance reduction and where its reward table came from."""
    lines = []
    for name, e in estimates.items():
        if name not in EXPECTED_ESTIMATORS:
            continue
        vr = e["variance_reduction"]
        factor = "undefined" if vr["factor"] is None else f"{vr['factor']:.3g}"
        interval = ""
        if vr["interval"] is not None:
            low, high = vr["interval"]
            interval = f" ({100 * e['confidence']:g}% interval {low:.3g} to {high:.3g})"
        lines.append(f"{name}: variance reduction against {vr['baseline']} {factor}{interval}, paired on the same "
                     f"episodes; reward model {e['reward_model']['source']}: {e['reward_model']['detail']}; "
                     f"{e['notes'][0]}")
    return lines


def evaluation_document(logs: Path, env, loaded, estimates, comparison, diagnostics, seconds: float,
                        timings: dict[str, float], settings: dict[str, Any], compare: str | None) -> dict[str, Any]:
    """The JSON document of ``mcrl evaluate`` (schema in docs/ope-cli.md)."""
    data = loaded.data
    diagnostics_record = diagnostics.to_dict()
    diagnostic_warnings = diagnostics_record.pop("warnings")
    skipped = skipped_record(loaded)
    document = {
        "logs": str(logs),
        "format": loaded.format,
        "files": [str(f) for f in loaded.files],
        "env": None if env is None else env.id,
        "target": data.target_name,
        "n_episodes": data.episodes.n_episodes,
        "n_steps": data.episodes.n_steps,
        "n_rows": loaded.n_rows,
        "n_episodes_read": loaded.n_episodes_read,
        "seconds": seconds,
        "steps_per_second": loaded.n_rows / seconds if seconds > 0 else None,
        "timings": timings,
        "estimates": {name: estimate if isinstance(estimate, dict) else estimate.to_dict()
                      for name, estimate in estimates.items()},
        "diagnostics": diagnostics_record,
        "warnings": [*diagnostic_warnings, *skipped_warning(skipped)],
        "skipped": skipped,
        "behavior_policy_ids": loaded.behavior_policy_ids,
        "settings": settings,
    }
    if comparison is not None:
        document["comparison"] = comparison_record(comparison, data.target_name, compare)
    return json_ready(document)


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
    level = f"{100 * any_estimate['confidence']:g}%"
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

    level = f"{100 * comparison['confidence']:g}%"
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
    if d["support_checked"]:
        rows.append(("states outside the behaviour's support", str(d["support_violation_states_certain"])))
        rows.append(("... other states, target actions unlogged", str(d["support_violation_states_uncertain"])))
    rows.append(("smallest behaviour probability", format_number(d["min_behavior_prob"])))
    for label, value in rows:
        table.add_row(label, value)
    return table
