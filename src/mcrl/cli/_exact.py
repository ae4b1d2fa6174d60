"""``mcrl exact ENV``: the exact answers of an environment's model: the optimal policy, or a policy's values."""

from __future__ import annotations

from typing import Annotated

import typer

from mcrl._core.errors import McrlInputError
from mcrl.cli import _render as out
from mcrl.cli._console import emit_json, print_rows, rich_console, say, spinner
from mcrl.cli._options import EnvArgument, EnvOptions, Gamma, JsonFlag, make_env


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
    from mcrl.exact._solvers import evaluate_policy, solve_optimal

    with spinner("solving the exact model"):
        if policy is None:
            solution = solve_optimal(env.model, gamma)
        else:
            from mcrl.envs._policy_specs import policy_from_spec

            solution = evaluate_policy(env.model, policy_from_spec(policy, env), gamma)
        states = out.reachable_observations(env.model)
    document = out.exact_document(env, solution, states, policy)
    if json_output:
        emit_json(document)
        return
    console = rich_console()
    what = "optimal policy" if policy is None else f"policy {policy}"
    say(console, f"{env.id}, {what}, gamma {gamma:g}: expected return from the start states "
                 f"{solution.start_value:+.6f}")
    from mcrl.envs._blackjack import is_blackjack

    if is_blackjack(env):
        for row in out.blackjack_exact_tables(solution):
            console.print(row)
    else:
        print_rows(console, out.exact_table(env, solution, states))
