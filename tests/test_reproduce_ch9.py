"""Chapter 9's reproductions beyond Figure 9.1 (tests/test_reproduce.py has fig9.1): Figures 9.2, 9.5 and 9.10 on
small budgets, each claim computed and able to fail, and the checkpointed learner they read their curves from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl.exact._approximate import value_projection
from mcrl.prediction._approximate import predict_approximate
from mcrl.textbook import _reproductions as rep


@pytest.fixture(scope="module")
def truth():
    return rep.walk_truth()


@pytest.mark.parametrize("spec, algorithm, step_size, n", [
    ("aggregate:100", "gradient-mc", 2e-5, 1),
    ("fourier:5", "gradient-mc", 5e-5, 1),
    ("tiles:50:5", "semi-gradient-td", 1e-3, 4),
])
def test_weights_at_each_checkpoint_are_predict_approximates(truth, spec, algorithm, step_size, n):
    seed = np.random.SeedSequence(7).spawn(3)[2]
    checkpoints = [1, 4, 30]
    rows = rep.weights_at(truth.env, truth.policy, spec, checkpoints, step_size=step_size, algorithm=algorithm, n=n,
                          seed=seed)
    for row, count in zip(rows, checkpoints, strict=True):
        result = predict_approximate(truth.env, truth.policy, spec, count, algorithm=algorithm, step_size=step_size,
                                     n=n, seed=seed)
        np.testing.assert_array_equal(row, result.weights)
    assert not np.array_equal(rows[0], rows[-1])


@pytest.mark.parametrize("checkpoints", [[], [0, 3], [5, 5], [[1, 2]]])
def test_weights_at_rejects_checkpoints_that_do_not_increase(truth, checkpoints):
    with pytest.raises(McrlInputError, match="checkpoints must be increasing"):
        rep.weights_at(truth.env, truth.policy, "aggregate:100", checkpoints, step_size=1e-4)


@pytest.mark.parametrize("spec", ["aggregate:200", "polynomial:5"])
def test_walk_projection_is_value_projection(truth, spec):
    x = truth.features(spec)
    np.testing.assert_allclose(truth.projection(spec), x @ value_projection(truth.env.model, truth.policy, x),
                               atol=1e-9)
    assert truth.root_ve(truth.projection(spec)) < truth.root_ve(x @ np.ones(x.shape[1]) * 0.01)


def test_the_projection_onto_order_20_polynomials_is_the_best_fit_of_their_span(truth):
    """``s^0 .. s^20`` on [0, 1] and the shifted Chebyshev polynomials ``T_0 .. T_20`` span the same functions; the
    latter are well conditioned, so their weighted least squares is the minimiser. The normal equations of the
    powers (``cond`` about 1e30) once gave a sqrt(VE) 40 % above it."""
    x = truth.features("polynomial:20")
    s = x[:, 1]  # the state scaled to [0, 1]
    chebyshev = np.polynomial.chebyshev.chebvander(2 * s - 1, 20)
    best = chebyshev @ np.linalg.lstsq(chebyshev * np.sqrt(truth.mu)[:, None], truth.v * np.sqrt(truth.mu),
                                       rcond=None)[0]
    assert truth.root_ve(truth.projection("polynomial:20")) == pytest.approx(truth.root_ve(best), rel=0.01)


def test_curve_checkpoints():
    assert list(rep.curve_checkpoints(5000, 100))[:3] == [50, 100, 150]
    assert list(rep.curve_checkpoints(3, 100)) == [1, 2, 3]


def test_fig9_2(tmp_path):
    result = rep.reproduce_fig9_2(tmp_path, runs=4, seed=0)
    assert result.all_hold, [claim for claim in result.claims if not claim.holds]
    left, right = result.numbers["left"], result.numbers["right"]
    assert left["max_abs_from_td_fixed_point"] < 0.05 < left["max_abs_from_projection"]
    errors = np.array(right["rms_error"])
    assert errors.shape == (10, 13) and np.isfinite(errors).all()
    assert np.allclose(errors[:, 0], errors[0, 0]) and right["alpha"][0] == 0.0  # alpha 0: the zero weights' error
    assert right["best"]["rms_error"] == errors.min() < 0.35
    assert result.settings["runs"] == 4 and result.settings["episodes"] == rep.FIG9_2_EPISODES
    assert (tmp_path / "fig9_2.png").stat().st_size > 10_000
    assert json.loads(result.data.read_text()) == result.to_dict()
    few = rep.reproduce_fig9_2(tmp_path / "few", runs=1, episodes=300, seed=0)
    assert not few.claims[1].holds  # 300 episodes of TD(0) at 2e-4 are far from the fixed point


def test_fig9_2_claims_fail_on_the_other_outcomes():
    holding = rep.fig9_2_claims(0.01, 0.003, 0.01, 0.2, 4, 0.4, 0.29, [0.8, 0.6, 0.4, 0.2] + [0.1] * 6)
    assert all(claim.holds for claim in holding)
    failing = rep.fig9_2_claims(0.002, 0.003, 0.01, 0.005, 1, 0.8, 0.35, [0.6, 0.8] + [0.1] * 8)
    assert not any(claim.holds for claim in failing)
    far = rep.fig9_2_claims(0.01, 0.003, 0.01, 0.2, 64, 0.05, 0.29, [0.1] * 10)  # passed the old, looser claims
    assert not far[2].holds and not far[3].holds
    assert not rep.fig9_2_claims(0.01, 0.003, 0.01, 0.2, 4, 0.4, 0.40, [0.8] * 10)[2].holds  # the error too high
    unconverged = rep.fig9_2_claims(0.144, 0.103, 0.57, 0.6, 4, 0.4, 0.29, [0.8] * 10)  # 2,000 episodes: TD far
    assert not unconverged[0].holds and not unconverged[1].holds  # from its asymptote, so not its asymptotic values


def test_fig9_5(tmp_path):
    result = rep.reproduce_fig9_5(tmp_path, runs=2, episodes=1000, seed=0)
    assert result.all_hold, [claim for claim in result.claims if not claim.holds]
    numbers = result.numbers
    assert numbers["episodes"][0] == 0 and numbers["episodes"][-1] == 1000 and len(numbers["episodes"]) == 101
    for label in rep.fig9_5_bases():
        curve = numbers[label]["curve"]
        assert curve[-1] < 0.8 * curve[0]  # learning: sqrt(VE) falls from the zero weights'
        assert numbers[label]["projection_root_ve"] < 0.01
    assert (tmp_path / "fig9_5.png").stat().st_size > 10_000
    swapped = {**numbers}
    for order in rep.FIG9_5_ORDERS:  # the other outcome: the polynomial basis learning better fails the claims
        swapped[f"fourier order {order}"] = numbers[f"polynomial order {order}"]
        swapped[f"polynomial order {order}"] = numbers[f"fourier order {order}"]
    assert not any(claim.holds for claim in rep.fig9_5_claims(swapped))


def test_fig9_10(tmp_path):
    result = rep.reproduce_fig9_10(tmp_path, runs=2, episodes=3000, seed=0)
    assert result.all_hold, [claim for claim in result.claims if not claim.holds]
    tiles, single = (result.numbers[label] for label in rep.fig9_10_bases())
    assert tiles["features"] == "tiles:50:5" and tiles["step_size"] == pytest.approx(1e-4 / 50)
    assert single["features"] == "aggregate:200" and single["final_root_ve"] >= single["projection_root_ve"]
    assert (tmp_path / "fig9_10.png").stat().st_size > 10_000
    few = rep.reproduce_fig9_10(tmp_path / "few", runs=2, episodes=300, seed=0)
    assert not few.claims[1].holds  # after 300 episodes the 50 tilings are still above the single tiling's floor


def test_cli_runs_fig9_10_with_runs_and_episodes(tmp_path, capsys):
    from mcrl.cli._reproduce import run_reproduce

    run_reproduce("fig9.10", tmp_path, 1, 20, 0, True)  # the command's body, in process (startup costs seconds)
    (reproduction,) = json.loads(capsys.readouterr().out)["reproductions"]
    assert reproduction["name"] == "fig9.10"
    assert reproduction["settings"]["runs"] == 1 and reproduction["settings"]["episodes"] == 20
    assert len(reproduction["claims"]) == 2
    assert (tmp_path / "fig9_10.png").exists() and (tmp_path / "fig9_10.json").exists()
