"""``mcrl demo``: Sutton & Barto chapter 5 on Blackjack-v1, exploring starts (Figure 5.2) and first-visit
prediction (Figure 5.1) against the exact answers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mcrl.cli import _render as out
from mcrl.cli._console import emit_json, print_figures, rich_console, spinner, write_figures
from mcrl.cli._control import control_exact, print_control, run_control
from mcrl.cli._options import MAX_COUNT, Backend, ControlMethod, JsonFlag, Seed, figure_folder, make_env
from mcrl.cli._predict import prediction_exact, print_prediction

DEMO_CONTROL_EPISODES = 1_000_000


DEMO_PREDICTION_EPISODES = 500_000


DEMO_POLICY = "stick20"


def demo(
    out_dir: Annotated[Path, typer.Option("--out", metavar="DIR", help="Folder for the figures.",
                                          callback=figure_folder)]
    = Path("mcrl-output"),
    episodes: Annotated[int, typer.Option(min=1, max=MAX_COUNT, help="Episodes of MC exploring starts.")]
    = DEMO_CONTROL_EPISODES,
    prediction_episodes: Annotated[int, typer.Option(min=1, max=MAX_COUNT, help="Episodes of first-visit prediction.")]
    = DEMO_PREDICTION_EPISODES,
    seed: Seed = 0,
    json_output: JsonFlag = False,
) -> None:
    """Sutton & Barto ch. 5 on Blackjack-v1: MC ES (Figure 5.2) and first-visit prediction (Figure 5.1)."""
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.prediction._tabular import predict_policy
    from mcrl.runs._learners import mc_exploring_starts

    env = make_env("Blackjack-v1", [])
    console = rich_console(stderr=json_output)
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
