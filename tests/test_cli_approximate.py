"""``mcrl predict --method gradient-mc | least-squares | td | n-step-td --features F`` on the 1000-state random walk
(Sutton & Barto Example 9.1): the issue's done-when, against the exact mu-weighted projection computed here."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from conftest import run_mcrl

WALK = "mcrl/RandomWalk1000-v0"


def projection_of_true_values() -> np.ndarray:
    """The mu-weighted mean of v_pi within each group of 100 states: the projection onto state aggregation."""
    import mcrl
    from mcrl.exact._solvers import evaluate_policy, expected_visits

    env = mcrl.make(WALK)
    policy = mcrl.uniform_policy(env.state_space, env.n_actions)
    v = evaluate_policy(env.model, policy).v
    mu = np.bincount(env.model.observation_index, weights=expected_visits(env.model, policy, 1.0), minlength=1000)
    groups = np.arange(1000) // 100
    group_mean = np.bincount(groups, weights=mu * v) / np.bincount(groups, weights=mu)
    return group_mean[groups]


def run_json(*args) -> dict:
    status, stdout, stderr = run_mcrl(*args, "--json")
    assert status == 0, stderr
    return json.loads(stdout)


@pytest.mark.parametrize("method, options, episodes", [
    ("gradient-mc", ("--step-size", "2e-5"), 100_000),
    ("least-squares", (), 50_000),
])
def test_monte_carlo_with_aggregation_lands_on_the_projection(method, options, episodes):
    document = run_json("predict", WALK, "--policy", "uniform", "--method", method, "--features", "aggregate:100",
                        *options, "--episodes", episodes)
    values = np.array([entry["value"] for entry in document["values"]])
    projection = projection_of_true_values()
    assert np.abs(values - projection).max() < 0.05  # the done-when, every state
    assert document["exact"]["max_abs_error_projection"] == pytest.approx(np.abs(values - projection).max())
    assert document["n_features"] == 10 and len(values) == 1000


def test_td_settles_at_its_own_fixed_point_not_at_the_projection():
    document = run_json("predict", WALK, "--policy", "uniform", "--method", "td", "--features", "aggregate:100",
                        "--step-size", "5e-4", "--episodes", 30_000)
    assert document["exact"]["max_abs_error_td_fixed_point"] < 0.05
    assert document["exact"]["max_abs_error_projection"] > 0.1


def test_n_step_td_is_compared_with_the_n_step_fixed_point():
    from mcrl.exact import td_fixed_point

    document = run_json("predict", WALK, "--policy", "uniform", "--method", "n-step-td", "--n", 4, "--features",
                        "aggregate:100", "--step-size", "5e-4", "--episodes", 30_000)
    exact = document["exact"]
    assert "max_abs_error_td_fixed_point" not in exact and "td_fixed_point" not in exact  # TD(0)'s: not this one
    assert exact["max_abs_error_n_step_td_fixed_point"] < 0.04  # measured 0.011-0.026 over seeds 0-4
    values, fixed = np.array([entry["value"] for entry in document["values"]]), np.array(exact["n_step_td_fixed_point"])
    assert exact["max_abs_error_n_step_td_fixed_point"] == pytest.approx(np.abs(values - fixed).max())
    # the 4-step fixed point is not TD(0)'s (0.126 apart in the end groups), and the values are near the first
    import mcrl
    from mcrl.features import dense_feature_table, parse_features, table_bounds

    env = mcrl.make(WALK)
    low, high = table_bounds(env.state_space)
    x = dense_feature_table(parse_features("aggregate:100", low=low, high=high), env.state_space)
    td_zero = x @ td_fixed_point(env.model, mcrl.uniform_policy(env.state_space, env.n_actions), x)
    assert np.abs(values - td_zero).max() > 0.08 and np.abs(fixed - td_zero).max() > 0.1
    status, stdout, stderr = run_mcrl("predict", WALK, "--policy", "uniform", "--method", "n-step-td", "--n", 4,
                                      "--features", "aggregate:100", "--step-size", "5e-4", "--episodes", 3000)
    assert status == 0 and "vs the 4-step TD fixed point: max |error|" in stdout, stderr


def test_episodes_cut_at_max_steps_give_a_warning():
    status, stdout, stderr = run_mcrl("predict", WALK, "--policy", "uniform", "--method", "least-squares",
                                      "--features", "aggregate:100", "--episodes", 2000, "--max-steps", 20, "--json")
    assert status == 0, stderr
    cut = json.loads(stdout)["n_truncated"]
    assert cut > 1000  # about 1,825: most walks from the middle need more than 20 steps
    assert stderr.strip().splitlines() == [
        f"warning: {cut:,} of 2,000 episodes were cut at the step limit: their returns are partial, while the exact "
        "values assume episodes run to the end (to compare, raise --max-steps; a Gymnasium env's own TimeLimit caps "
        "it, raised by --env-option max_episode_steps=N)"]
    status, _, stderr = run_mcrl("predict", WALK, "--policy", "uniform", "--method", "least-squares", "--features",
                                 "aggregate:100", "--episodes", 2000, "--max-steps", 20, "--no-exact", "--json")
    assert status == 0 and f"warning: {cut:,} of 2,000 episodes were cut at the step limit" in stderr, stderr
    status, _, stderr = run_mcrl("predict", WALK, "--policy", "uniform", "--method", "least-squares", "--features",
                                 "aggregate:100", "--episodes", 200, "--json")
    assert status == 0 and "warning" not in stderr, stderr


def test_small_value_errors_keep_their_digits():
    # groups of 10 states: the projection's VE is 2.9e-5 (exact, whatever the seed), the learned values' about
    # 1e-4; a fixed 5-decimal format printed 0.00003 and 0.00012, 2-3% off
    args = ("predict", WALK, "--policy", "uniform", "--method", "least-squares", "--features", "aggregate:10",
            "--episodes", 20_000)
    document = run_json(*args)
    status, stdout, stderr = run_mcrl(*args)
    assert status == 0, stderr
    printed = re.search(r"VE (\S+) \(the projection's (\S+)\)", stdout)
    learned, projection = float(printed.group(1)), float(printed.group(2))
    assert 1e-5 < document["exact"]["projection_value_error"] < 1e-4
    assert projection == pytest.approx(document["exact"]["projection_value_error"], rel=5e-3)
    assert learned == pytest.approx(document["exact"]["value_error"], rel=5e-3)


@pytest.mark.parametrize("args, message", [
    (("--method", "gradient-mc", "--step-size", "2e-5"), "--method gradient-mc needs --features F (aggregate:SIZE, "
     "polynomial:ORDER, fourier:ORDER, tiles:TILINGS:TILES_PER_DIM[:HASH], onehot)"),
    (("--method", "least-squares", "--features", "aggregate:1e-300"),  # 1e303 cells wrapped in int64
     "error: aggregate:1e-300 has 1e+303 features, more than 16777216; use a larger SIZE"),
    (("--method", "least-squares", "--features", "tiles:8:99999999999999999999:4096"), "past int64 (2^63)"),
    (("--method", "least-squares", "--features", "fourier:99999"), "has 100000 of them, more than 4096"),
    (("--method", "least-squares", "--features", "tiles:+8:5"), "TILINGS must be an integer >= 1, got '+8'"),
    (("--features", "aggregate:100"), "--features applies to --method gradient-mc, least-squares, td or n-step-td"),
    (("--method", "td", "--features", "aggregate:100", "--step-size", "1e-3", "--n", "3"), "use --method n-step-td"),
    (("--method", "gradient-mc", "--features", "aggregate:0", "--step-size", "2e-5"), "aggregate:0"),
    (("--method", "td", "--features", "aggregate:100"),
     "error: --method td needs --step-size ALPHA, a constant step size > 0"),
    (("--method", "n-step-td", "--n", "3", "--features", "aggregate:100"),
     "error: --method n-step-td needs --step-size"),
    (("--method", "gradient-mc", "--features", "aggregate:100", "--step-size", "2e-5", "--n", "3"),
     "error: --n does not apply with --method gradient-mc: it sets the steps of --method n-step-td"),
    (("--method", "least-squares", "--features", "aggregate:100", "--n", "3"),
     "error: --n does not apply with --method least-squares"),
    (("--method", "gradient-mc", "--features", "aggregate:100", "--step-size", "2e-5", "--no-standard-errors"),
     "error: --no-standard-errors does not apply with --method gradient-mc: only --method least-squares computes "
     "standard errors"),
    (("--method", "td", "--features", "aggregate:100", "--step-size", "2e-5", "--no-standard-errors"),
     "error: --no-standard-errors does not apply with --method td"),
])
def test_bad_options_are_one_line(args, message):
    status, stdout, stderr = run_mcrl("predict", WALK, "--policy", "uniform", *args, "--episodes", 10)
    assert status == 2 and stdout == "" and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1 and message in stderr, stderr
    assert "semi-gradient-td" not in stderr and "step_size" not in stderr  # the options as the user typed them


def test_the_json_names_the_visit_rule_visit_as_the_option_does():
    status, stdout, stderr = run_mcrl("predict", WALK, "--policy", "uniform", "--method", "gradient-mc", "--features",
                                      "aggregate:100", "--step-size", "2e-5", "--visit", "first-visit",
                                      "--episodes", 50, "--no-exact", "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    assert document["visit"] == "first-visit" and document["algorithm"] == "gradient-mc" and "method" not in document
