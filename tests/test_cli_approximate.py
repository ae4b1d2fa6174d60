"""``mcrl predict --method gradient-mc | least-squares | td | n-step-td --features F`` on the 1000-state random walk
(Sutton & Barto Example 9.1): the issue's done-when, against the exact mu-weighted projection computed here."""

from __future__ import annotations

import json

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


@pytest.mark.parametrize("args, message", [
    (("--method", "gradient-mc", "--step-size", "2e-5"), "--method gradient-mc needs --features F"),
    (("--features", "aggregate:100"), "--features applies to --method gradient-mc, least-squares, td or n-step-td"),
    (("--method", "td", "--features", "aggregate:100", "--step-size", "1e-3", "--n", "3"), "use --method n-step-td"),
    (("--method", "gradient-mc", "--features", "aggregate:0", "--step-size", "2e-5"), "aggregate:0"),
])
def test_bad_options_are_one_line(args, message):
    status, stdout, stderr = run_mcrl("predict", WALK, "--policy", "uniform", *args, "--episodes", 10)
    assert status == 2 and stdout == "" and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1 and message in stderr, stderr
