"""Doubly robust estimators with a linear Q fitted on the logs (``--q-model fitted``), for vector observations.

Ground truths: per-action mean rewards (one-step episodes, a constant feature), fitted-Q *iteration* run to
convergence with ``numpy.linalg.lstsq`` (the fixed point ``lstdq_weights`` solves in one step), the other fold's fit
for every cross-fitted episode, and Blackjack's exact value of stick20 from the dynamic-programming solver.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_mcrl
from mcrl import blackjack_threshold_policy, uniform_policy
from mcrl._core.errors import McrlInputError
from mcrl.envs import make, simulate
from mcrl.exact import evaluate_policy
from mcrl.logs._parquet import write_episodes
from mcrl.ope._data import StepObservations
from mcrl.ope._fitted_q import (
    fitted_q_spec,
    fitted_step_values,
    lstdq_influence,
    lstdq_system,
    lstdq_weights,
    q_features,
)
from mcrl.ope._intervals import evaluate_estimators
from mcrl.ope._loading import load_for_evaluation

STICK = 0


def stick20(obs: np.ndarray) -> np.ndarray:
    """pi(. | s) of "stick on 20 or 21" from Blackjack's observation (player sum, dealer card, usable ace)."""
    probs = np.zeros((len(obs), 2))
    sticks = obs[:, 0] >= 20
    probs[sticks, STICK] = 1.0
    probs[~sticks, 1 - STICK] = 1.0
    return probs


def random_episodes(rng, n_episodes: int, k: int, d: int):
    lengths = rng.integers(1, 6, n_episodes)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    n = int(offsets[-1])
    obs = rng.normal(size=(n, d))
    probs = rng.dirichlet(np.ones(k), n)
    return offsets, obs, rng.integers(0, k, n), rng.normal(1.0, 1.0, n) + obs[:, 0], probs


def test_one_step_episodes_with_a_constant_feature_give_each_action_its_mean_reward():
    action = np.array([0, 1, 0, 1, 1])
    reward = np.array([1.0, 4.0, 3.0, 2.0, 0.0])
    offsets = np.arange(6)
    x = np.ones((5, 1))
    theta = lstdq_weights(x, action, reward, np.full((5, 2), 0.5), offsets, np.ones(5), gamma=1.0)
    np.testing.assert_allclose(theta[:, 0], [2.0, 2.0])
    weighted = lstdq_weights(x, action, reward, np.full((5, 2), 0.5), offsets, np.array([1, 1, 3, 1, 0.0]), 1.0)
    np.testing.assert_allclose(weighted[:, 0], [(1 + 9) / 4, 3.0])  # weights 1 and 3 on action 0; the 0 drops out


def test_lstdq_is_the_fixed_point_of_fitted_q_iteration():
    rng = np.random.default_rng(7)
    offsets, obs, action, reward, probs = random_episodes(rng, 60, 3, 2)
    x = q_features("linear", obs)
    gamma = 0.8
    theta = lstdq_weights(x, action, reward, probs, offsets, np.ones(len(action)), gamma)
    n, d, k = len(action), x.shape[1], probs.shape[1]
    last = np.zeros(n, bool)
    last[offsets[1:] - 1] = True
    phi = np.zeros((n, k * d))
    for a in range(k):
        phi[action == a, a * d:(a + 1) * d] = x[action == a]
    iterate = np.zeros((k, d))
    for _ in range(400):  # Le et al.'s FQE: regress R + gamma V(S') on phi, again and again
        v = (probs * (x @ iterate.T)).sum(axis=1)
        target = reward + gamma * np.where(last, 0.0, np.roll(v, -1))
        iterate = np.linalg.lstsq(phi, target, rcond=None)[0].reshape(k, d)
    np.testing.assert_allclose(theta, iterate, rtol=1e-6, atol=1e-8)


def test_every_episode_is_valued_by_the_fold_it_did_not_help_fit():
    rng = np.random.default_rng(3)
    offsets, obs, action, reward, probs = random_episodes(rng, 40, 2, 3)
    folds = (np.arange(0, 40, 2), np.arange(1, 40, 2))
    values, (theta_a, theta_b), influence = fitted_step_values(StepObservations(obs, probs), action, reward, offsets,
                                                               folds, 0.9, np.ones(40))
    assert influence is None  # without the estimators' step weights
    x = q_features("linear", obs)
    episode = np.repeat(np.arange(40), np.diff(offsets))
    in_a = episode % 2 == 0
    step_a = np.where(np.repeat(np.arange(40) % 2 == 0, np.diff(offsets)), 1.0, 0.0)
    np.testing.assert_array_equal(theta_a, lstdq_weights(x, action, reward, probs, offsets, step_a, 0.9))
    theta = np.where(in_a[:, None, None], theta_b, theta_a)  # [n, k, d]
    q = np.einsum("nkd,nd->nk", theta, x)
    np.testing.assert_allclose(values.q_taken, q[np.arange(len(action)), action], rtol=1e-12)
    np.testing.assert_allclose(values.v, (probs * q).sum(axis=1), rtol=1e-12)


def test_feature_specs_span_the_observed_range():
    obs = np.array([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]])
    np.testing.assert_array_equal(q_features("linear", obs), np.column_stack([np.ones(3), obs]))
    aggregated = q_features("aggregate:1", obs)  # cells [0, 1), [1, 2] (the maximum in the last) x [5, 6)
    assert aggregated.shape == (3, 2) and (aggregated.sum(axis=1) == 1).all()
    np.testing.assert_array_equal(aggregated.argmax(axis=1), [0, 1, 1])
    assert fitted_q_spec("fitted") == "linear" and fitted_q_spec("fitted:polynomial:2") == "polynomial:2"
    assert fitted_q_spec("critic.py:q") is None and fitted_q_spec(None) is None
    with pytest.raises(McrlInputError, match=r"tiles:8:4 has 3,125,000 features per action x 2 actions = 6,250,000"):
        q_features("tiles:8:4", np.random.default_rng(0).random((5, 8)), 2)


@pytest.fixture(scope="module")
def blackjack_log(tmp_path_factory):
    env = make("Blackjack-v1")
    batch = simulate(env, uniform_policy(env.state_space, 2), 20_000, seed=3)
    path = write_episodes(batch, tmp_path_factory.mktemp("logs") / "blackjack.parquet", env_id="Blackjack-v1")
    return path, evaluate_policy(env.model, blackjack_threshold_policy(20)).start_value


@pytest.mark.parametrize("features", ["linear", "polynomial:2"])
def test_fitted_dr_covers_the_exact_value_and_is_narrower_than_pdis(blackjack_log, features):
    path, exact = blackjack_log
    data = load_for_evaluation(path, target=stick20, q_model=f"fitted:{features}").data
    assert data.step_observations.features == features and data.step_observations.observation.shape[1] == 3
    estimates = evaluate_estimators(data, ("pdis", "dr", "wdr"), ci="t", seed=0)
    for name in ("dr", "wdr"):
        e = estimates[name]
        assert abs(e.value - exact) < 4 * e.standard_error
        assert e.standard_error < 0.9 * estimates["pdis"].standard_error  # measured 0.84 (linear), 0.82 (poly 2)
        assert any("fitted-Q evaluation" in line for line in e.assumptions)


def test_the_command_line_fits_q_for_a_target_function(blackjack_log, tmp_path):
    path, exact = blackjack_log
    target = tmp_path / "stick20.py"
    target.write_text("import numpy as np\n\n\ndef policy(obs):\n    p = np.zeros((len(obs), 2))\n"
                      "    p[obs[:, 0] >= 20, 0] = 1.0\n    p[obs[:, 0] < 20, 1] = 1.0\n    return p\n")
    status, out, err = run_mcrl("evaluate", path, "--target", f"{target}:policy", "--q-model", "fitted",
                                "--estimators", "pdis,dr,wdr", "--ci", "t", "--json")
    assert status == 0, err
    estimates = json.loads(out)["estimates"]
    assert set(estimates) == {"pdis", "dr", "wdr"}
    assert abs(estimates["dr"]["value"] - exact) < 4 * estimates["dr"]["standard_error"]
    for args, named in [(("--target", "stick20", "--q-model", "fitted"), "policy table"),
                        (("--target", f"{target}:policy", "--q-model", "fitted", "--stream"), "--stream"),
                        (("--target", f"{target}:policy", "--q-model", "fitted:nonsense:3"), "nonsense")]:
        status, out, err = run_mcrl("evaluate", path, *args)
        assert status == 2 and out == "" and err.count("\n") == 1 and err.startswith("error: ") and named in err


@pytest.mark.parametrize("gamma", [1.0, 0.8])
def test_lstdq_influence_is_the_derivative_of_dr_in_the_episode_s_fit_weight(gamma):
    """``IF_j = n d dr / d c_j``, ``c_j`` episode j's weight in the fit of its fold (the terms keep unit counts):
    the central difference of dr refitted, on random episodes with per-decision weights."""
    rng = np.random.default_rng(11)
    offsets, obs, action, reward, probs = random_episodes(rng, 30, 2, 2)
    n, lengths = 30, np.diff(offsets)
    w_t = np.exp(rng.normal(0.0, 0.3, len(action)).cumsum())  # any positive weights; w_{t-1} from them
    first = np.zeros(len(action), bool)
    first[offsets[:-1]] = True
    w_before = np.where(first, 1.0, np.roll(w_t, 1))
    x = q_features("linear", obs)
    fold_a = np.arange(0, n, 2)
    in_a = np.repeat(np.isin(np.arange(n), fold_a), lengths)

    def dr(weights):  # the terms of the episodes outside fold a, corrected with the Q fitted on fold a
        theta = lstdq_weights(x, action, reward, probs, offsets, np.where(in_a, np.repeat(weights, lengths), 0.0),
                              gamma)
        q = x @ theta.T
        q_taken, v = q[np.arange(len(action)), action], (probs * q).sum(axis=1)
        t = np.arange(len(action)) - np.repeat(offsets[:-1], lengths)
        v_next = np.where(np.r_[~first[1:], False], np.roll(v, -1), 0.0)
        per_step = gamma ** t * w_t * (reward - q_taken + gamma * v_next)
        terms = np.add.reduceat(per_step, offsets[:-1]) + v[offsets[:-1]]
        return terms[~np.isin(np.arange(n), fold_a)].sum() / n

    a_matrix, b = lstdq_system(x, action, reward, probs, offsets, in_a.astype(float), gamma)
    theta_a = np.linalg.solve(a_matrix, b).reshape(2, -1)
    np.testing.assert_allclose(theta_a, lstdq_weights(x, action, reward, probs, offsets, in_a.astype(float), gamma),
                               rtol=1e-10)
    influence = lstdq_influence(x, action, reward, probs, offsets, in_a, theta_a, gamma, w_t, w_before, a_matrix)
    assert np.all(influence[1::2] == 0.0) and abs(influence[fold_a].sum()) < 1e-9 * np.abs(influence).sum()
    h = 1e-6
    for j in fold_a[:6]:
        up, down = np.ones(n), np.ones(n)
        up[j], down[j] = 1 + h, 1 - h
        assert influence[j] == pytest.approx(n * (dr(up) - dr(down)) / (2 * h), rel=1e-5, abs=1e-9), j
