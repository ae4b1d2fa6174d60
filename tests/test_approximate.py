"""Prediction with linear function approximation on the 1000-state walk (Sutton & Barto chapter 9): gradient and
least-squares Monte Carlo against the exact projection of the true values, semi-gradient TD against its own fixed
point, and every kernel against its NumPy twin on small cases.

The accuracy tests are seeded; each states the noise its tolerance allows for.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl.envs import make, simulate
from mcrl.envs._random_walk_1000 import make_random_walk_1000
from mcrl.exact import evaluate_policy, expected_visits, td_fixed_point, value_projection
from mcrl.features import dense_feature_table, parse_features, table_bounds
from mcrl.features._tables import used_feature_table
from mcrl.policies import uniform_policy
from mcrl.prediction import ApproximatePrediction, gradient_mc, least_squares_mc, predict_approximate, semi_gradient_td
from mcrl.prediction._approximate import (
    MAX_CLUSTER_CELLS,
    MAX_SOLVED_FEATURES,
    check_options,
    gradient_mc_reference,
    least_squares_mc_reference,
    new_learner,
    semi_gradient_td_reference,
)


@pytest.fixture(scope="module")
def walk():
    env = make("mcrl/RandomWalk1000-v0")
    return env, uniform_policy(env.state_space, 1)


@pytest.fixture(scope="module")
def exact(walk):
    """True values, the on-policy distribution, the aggregation's features and the two fixed points."""
    env, policy = walk
    v = evaluate_policy(env.model, policy).v
    eta = expected_visits(env.model, policy)
    low, high = table_bounds(env.state_space)
    x = dense_feature_table(parse_features("aggregate:100", low=low, high=high), env.state_space)
    return {"v": v, "mu": eta / eta.sum(), "x": x, "projection": value_projection(env.model, policy, x),
            "td": td_fixed_point(env.model, policy, x)}


# ------------------------------------------------------------------------------------------------- exact answers


def test_the_projection_is_the_mu_weighted_mean_of_v_in_each_group(exact):
    mu, v = exact["mu"].reshape(10, 100), exact["v"].reshape(10, 100)
    np.testing.assert_allclose(exact["projection"], (mu * v).sum(axis=1) / mu.sum(axis=1), rtol=0, atol=1e-12)
    # Figure 9.1's staircase: from about -0.83 to +0.83
    assert exact["projection"][0] == pytest.approx(-0.83, abs=0.01)


def test_the_td_fixed_point_solves_eq_9_12(walk, exact):
    env, _ = walk
    model, x = env.model, exact["x"]
    p = np.zeros((1000, 1000))
    r = np.zeros(1000)
    for s in range(1000):
        rows = model.outcomes(s, 0)
        r[s] = model.prob[rows] @ model.reward[rows]
        live = ~model.terminated[rows]
        np.add.at(p[s], model.next_state[rows][live], model.prob[rows][live])
    d = np.diag(exact["mu"])
    a = x.T @ d @ (np.eye(1000) - p) @ x  # E[x_t (x_t - x_{t+1})'] under mu, eq. 9.11 with gamma = 1
    b = x.T @ d @ r  # E[R_{t+1} x_t]
    np.testing.assert_allclose(exact["td"], np.linalg.solve(a, b), rtol=0, atol=1e-12)
    # TD's fixed point is not the projection: it is pulled towards 0 (bootstrapping on coarse neighbours)
    assert np.abs(exact["td"] - exact["projection"]).max() > 0.1


def chain_by_hand(model) -> tuple[np.ndarray, np.ndarray]:
    """``(P, r)`` of a one-action model straight from its outcomes: transitions between non-terminal states (the
    mass of a jump past an end is lost) and the expected reward of a step."""
    n = model.n_states
    p, r = np.zeros((n, n)), np.zeros(n)
    for s in range(n):
        rows = model.outcomes(s, 0)
        r[s] = model.prob[rows] @ model.reward[rows]
        live = ~model.terminated[rows]
        np.add.at(p[s], model.next_state[rows][live], model.prob[rows][live])
    return p, r


@pytest.mark.parametrize("gamma", [1.0, 0.9])
@pytest.mark.parametrize("spec", ["aggregate:3", "polynomial:2"])
def test_the_n_step_td_fixed_point_solves_its_equations_on_a_small_walk(gamma, spec):
    from mcrl.exact._approximate import n_step_td_fixed_point

    env = make_random_walk_1000(10, 3)
    policy = uniform_policy(env.state_space, 1)
    _, x = small_features(env, spec)
    p, r = chain_by_hand(env.model)
    # independently of mcrl's solvers: the visits eta = mu0 + P' eta, v = (I - gamma P)^-1 r, and
    # sum_{k<n} (gamma P)^k r = (I - (gamma P)^n) v (a geometric sum), with numpy's matrix powers
    eta = np.linalg.solve(np.eye(10) - p.T, env.model.initial_probs)
    v = np.linalg.solve(np.eye(10) - gamma * p, r)
    d = np.diag(eta)
    for n in (1, 2, 3, 7):
        m = np.linalg.matrix_power(gamma * p, n)
        a = x.T @ d @ (x - m @ x)
        b = x.T @ d @ (v - m @ v)
        want = np.linalg.lstsq(a, b, rcond=None)[0]
        np.testing.assert_allclose(n_step_td_fixed_point(env.model, policy, x, gamma, n), want, rtol=1e-10,
                                   atol=1e-12)
    # n = 1 is TD(0)'s fixed point to rounding; a long n is Monte Carlo's projection
    np.testing.assert_allclose(n_step_td_fixed_point(env.model, policy, x, gamma, 1),
                               td_fixed_point(env.model, policy, x, gamma), rtol=0, atol=1e-13)
    np.testing.assert_allclose(n_step_td_fixed_point(env.model, policy, x, gamma, 100_000),
                               value_projection(env.model, policy, x, gamma), rtol=1e-9, atol=1e-12)


def test_the_n_step_td_fixed_point_lies_between_td_and_the_projection(walk, exact):
    from mcrl.exact._approximate import n_step_td_fixed_point

    env, policy = walk
    distances = []
    for n in (1, 2, 4, 8):
        w = n_step_td_fixed_point(env.model, policy, exact["x"], 1.0, n)
        distances.append((np.abs(w - exact["td"]).max(), np.abs(w - exact["projection"]).max()))
    assert distances[0] == (0.0, pytest.approx(np.abs(exact["td"] - exact["projection"]).max()))
    from_td, from_projection = zip(*distances, strict=True)
    assert list(from_td) == sorted(from_td) and list(from_projection) == sorted(from_projection, reverse=True)
    with pytest.raises(McrlInputError, match="n \\(TD steps\\) must be a positive"):
        n_step_td_fixed_point(env.model, policy, exact["x"], 1.0, 0)


# -------------------------------------------------------------------------------------------- accuracy on the walk


def test_gradient_mc_settles_on_the_projection(walk, exact):
    env, policy = walk
    # Example 9.1's settings. Constant alpha leaves noise: a group visited ~n times per episode gets n perfectly
    # correlated kicks of alpha (G - w), so the weight's steady-state sd is about sqrt(alpha n / 2) <= 0.013 (n up to
    # 15); 0.05 is about 4 of them. The initial bias has decayed: the least visited groups see ~2.4 visits per
    # episode, exp(-2e-5 * 2.4 * 1e5) < 0.01. A kernel with a wrong return, sign or step fails by far more.
    result = predict_approximate(env, policy, "aggregate:100", 100_000, algorithm="gradient-mc", step_size=2e-5,
                                 seed=1)
    assert result.n_episodes == 100_000 and result.n_steps > 8_000_000 and result.n_truncated == 0
    assert np.abs(result.weights - exact["projection"]).max() < 0.05
    np.testing.assert_array_equal(result.values, np.repeat(result.weights, 100))
    assert result.standard_error is None and result.method == "every-visit" and result.features == "aggregate:100"


def test_least_squares_mc_hits_the_projection_with_honest_standard_errors(walk, exact):
    env, policy = walk
    # the standard errors here are 0.003-0.005, so 0.05 is 10 of them; the z-scores should look standard normal
    result = predict_approximate(env, policy, "aggregate:100", 50_000, algorithm="least-squares-mc", seed=2)
    assert np.abs(result.weights - exact["projection"]).max() < 0.05
    z = (result.weights - exact["projection"]) / result.weight_standard_error
    assert (np.abs(z) < 4).sum() >= 9
    assert (result.weight_standard_error > 0.002).all() and (result.weight_standard_error < 0.01).all()
    np.testing.assert_allclose(result.standard_error, np.repeat(result.weight_standard_error, 100), rtol=1e-9)
    low, high = result.confidence_interval(0.95)
    assert (low < result.values).all() and (result.values < high).all()


def test_least_squares_mc_standard_errors_are_calibrated_state_by_state(walk, exact):
    env, policy = walk
    # one-hot features: least squares is every-visit MC, and its 1000 z-scores against the true values should have
    # a root mean square near 1. Neighbouring states share episodes, so the z's are correlated and the rms spreads
    # about +-0.15 across seeds; [0.75, 1.33] fails standard errors off by a factor 1.35 either way.
    result = predict_approximate(env, policy, "onehot", 20_000, algorithm="least-squares-mc", seed=3)
    z = (result.values - exact["v"]) / result.standard_error
    assert 0.75 < np.sqrt(np.mean(z ** 2)) < 1.33
    assert np.mean(np.abs(z) < 1.96) > 0.85


def test_semi_gradient_td_settles_on_its_own_fixed_point(walk, exact):
    env, policy = walk
    # constant alpha 5e-4 leaves a steady-state sd of about 0.01 (seeds 0-4: max deviation 0.012-0.021); the TD
    # fixed point is 0.17 away from the projection in the end groups, so 0.05 separates the two clearly
    result = predict_approximate(env, policy, "aggregate:100", 30_000, algorithm="semi-gradient-td", step_size=5e-4,
                                 seed=4)
    assert np.abs(result.weights - exact["td"]).max() < 0.05
    assert np.abs(result.weights - exact["projection"]).max() > 0.1
    assert result.n == 1 and result.method is None


def test_n_step_td_settles_on_the_n_step_fixed_point_not_on_td_zeros(walk, exact):
    from mcrl.exact._approximate import n_step_td_fixed_point

    env, policy = walk
    # 4-step TD with alpha 5e-4: the max deviation from its fixed point is 0.011-0.026 over seeds 0-4; that fixed
    # point is 0.126 from TD(0)'s and 0.048 from the projection, so 0.04 tells the three apart
    fixed = n_step_td_fixed_point(env.model, policy, exact["x"], 1.0, 4)
    result = predict_approximate(env, policy, "aggregate:100", 30_000, algorithm="semi-gradient-td", step_size=5e-4,
                                 n=4, seed=4)
    assert np.abs(result.weights - fixed).max() < 0.04
    assert np.abs(result.weights - exact["td"]).max() > 0.08


# ------------------------------------------------------------------------------------------- twins on small cases


@pytest.fixture(scope="module")
def small():
    env = make_random_walk_1000(10, 3)
    policy = uniform_policy(env.state_space, 1)
    return env, policy, simulate(env, policy, 150, seed=5)


SPECS = ["aggregate:3", "onehot", "tiles:4:2", "tiles:4:2:5", "fourier:2", "polynomial:3"]


def small_features(env, spec):
    low, high = table_bounds(env.state_space)
    f = parse_features(spec, low=low, high=high)
    return f, dense_feature_table(f, env.state_space)


@pytest.mark.parametrize("spec", SPECS)
def test_gradient_mc_and_td_kernels_equal_their_twins(small, spec):
    env, _, batch = small
    f, x = small_features(env, spec)
    w0 = np.linspace(-0.2, 0.3, f.n_features)
    args = (batch.state, batch.reward, batch.offsets, x)
    for method in ("every-visit", "first-visit"):
        got = gradient_mc(batch, f, step_size=0.05, method=method, gamma=0.9, initial_weights=w0)
        want = gradient_mc_reference(*args, w0, 0.05, 0.9, method == "first-visit")
        np.testing.assert_allclose(got.weights, want, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(got.values, x @ want, rtol=1e-12, atol=1e-14)
    for n in (1, 3):
        got = semi_gradient_td(batch, f, step_size=0.05, n=n, gamma=0.9, initial_weights=w0)
        want = semi_gradient_td_reference(*args, w0, 0.05, 0.9, n)
        np.testing.assert_allclose(got.weights, want, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("spec", SPECS)
def test_least_squares_mc_equals_its_twin(small, spec):
    env, _, batch = small
    f, x = small_features(env, spec)
    for method in ("every-visit", "first-visit"):
        for ridge in (0.0, 0.5):
            got = least_squares_mc(batch, f, method=method, gamma=0.9, ridge=ridge)
            w, cov = least_squares_mc_reference(batch.state, batch.reward, batch.offsets, x, 0.9,
                                                method == "first-visit", ridge)
            np.testing.assert_allclose(got.weights, w, rtol=1e-8, atol=1e-10)
            seen = np.isfinite(got.weight_standard_error)
            np.testing.assert_allclose(got.weight_standard_error[seen], np.sqrt(np.diag(cov))[seen], rtol=1e-7,
                                       atol=1e-10)
            np.testing.assert_allclose(got.standard_error, np.sqrt(np.einsum("ij,jk,ik->i", x, cov, x)),
                                       rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("spec, disjoint", [("aggregate:3", True), ("onehot", True), ("tiles:4:2", False),
                                            ("fourier:2", False)])
def test_only_partitions_of_the_states_take_the_diagonal_sums(small, spec, disjoint):
    env, _, _ = small
    options = check_options("least-squares-mc", spec, env.state_space, None, "every-visit", 1, 1.0, 0.0, True)
    learner = new_learner("least-squares-mc", options, env.state_space, None)
    n_cells = options["cells"][0].shape[0]
    assert options["disjoint"] is disjoint
    assert learner.pairs.shape == ((n_cells, 4) if disjoint else (n_cells * (n_cells + 1) // 2, 4))


def test_one_hot_standard_errors_need_no_pair_sums_beyond_the_cell_limit():
    env = make_random_walk_1000(MAX_CLUSTER_CELLS + 100, 50)
    policy = uniform_policy(env.state_space, 1)
    batch = simulate(env, policy, 40, seed=2)
    got = least_squares_mc(batch, "onehot")
    counted = np.bincount(batch.state, minlength=env.state_space.n) > 0
    assert np.isfinite(got.standard_error[counted]).all() and np.isnan(got.standard_error[~counted]).all()
    with pytest.raises(McrlInputError, match="limited to 2048"):
        least_squares_mc(batch, "tiles:2:1200")


def test_features_never_counted_have_no_standard_error(small):
    env, _, batch = small
    f, _ = small_features(env, "tiles:4:2")  # the displaced edge tiles of some tilings hold no table state
    got = least_squares_mc(batch, f)
    unseen = np.isnan(got.weight_standard_error)
    assert unseen.any() and np.abs(got.weights[unseen]).max() < 1e-12  # the minimum-norm solution
    assert np.isfinite(got.standard_error).all()


def test_hashed_tiles_solve_over_the_features_in_use(small):
    # 2^22 hashed weights, of which the 10 states use at most 12: the dense [10, 2^22] table and the 2^22 x 2^22
    # normal matrix are never formed; the solution is the twin's over the features in use, 0 elsewhere
    env, _, batch = small
    low, high = table_bounds(env.state_space)
    f = parse_features("tiles:4:2:4194304", low=low, high=high)
    x, used = used_feature_table(f, env.state_space)
    got = least_squares_mc(batch, f, gamma=0.9)
    w, cov = least_squares_mc_reference(batch.state, batch.reward, batch.offsets, x, 0.9, False, 0.0)
    np.testing.assert_allclose(got.weights[used], w, rtol=1e-8, atol=1e-10)
    assert not np.delete(got.weights, used).any() and np.isnan(np.delete(got.weight_standard_error, used)).all()
    np.testing.assert_allclose(got.values, x @ w, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(got.standard_error, np.sqrt(np.einsum("ij,jk,ik->i", x, cov, x)), rtol=1e-7)
    got = gradient_mc(batch, f, step_size=0.05, gamma=0.9)
    want = gradient_mc_reference(batch.state, batch.reward, batch.offsets, x, np.zeros(len(used)), 0.05, 0.9, False)
    np.testing.assert_allclose(got.values, x @ want, rtol=1e-12, atol=1e-14)


def test_least_squares_refuses_more_solved_features_than_its_cap(small):
    env, _, batch = small
    message = f"fourier:{MAX_SOLVED_FEATURES} has {MAX_SOLVED_FEATURES + 1} of them, more than {MAX_SOLVED_FEATURES}"
    with pytest.raises(McrlInputError, match=message):  # before any pseudo-inverse of 4097 x 4097
        least_squares_mc(batch, f"fourier:{MAX_SOLVED_FEATURES}")


@pytest.mark.parametrize("algorithm, options", [
    ("gradient-mc", {"step_size": 0.02, "method": "first-visit"}),
    ("semi-gradient-td", {"step_size": 0.02, "n": 2}),
    ("least-squares-mc", {"ridge": 0.1}),
])
@pytest.mark.parametrize("spec", ["tiles:4:2"])  # sparse rows; dense ones run the same driver (each compiles ~2 s)
def test_the_fused_kernel_learns_what_the_batch_functions_learn(small, algorithm, options, spec):
    env, policy, _ = small
    fused = predict_approximate(env, policy, spec, 300, algorithm=algorithm, seed=9, n_streams=1, **options)
    batch = simulate(env, policy, 300, seed=9, n_streams=1)
    functions = {"gradient-mc": gradient_mc, "semi-gradient-td": semi_gradient_td,
                 "least-squares-mc": least_squares_mc}
    from_batch = functions[algorithm](batch, spec, **options)
    np.testing.assert_array_equal(fused.weights, from_batch.weights)
    assert fused.n_steps == batch.n_steps and fused.n_episodes == 300
    if algorithm == "least-squares-mc":  # blocks sum in another order: equal up to rounding
        blocks = predict_approximate(env, policy, spec, 300, algorithm=algorithm, seed=9, n_streams=4, **options)
        four = least_squares_mc(simulate(env, policy, 300, seed=9, n_streams=4), spec, **options)
        np.testing.assert_allclose(blocks.weights, four.weights, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(blocks.standard_error, four.standard_error, rtol=1e-8)


# ------------------------------------------------------------------------------------------ results and errors


def test_the_result_is_json_ready(small):
    env, policy, batch = small
    result = least_squares_mc(batch, "aggregate:5")
    assert isinstance(result, ApproximatePrediction)
    doc = json.loads(json.dumps(result.to_dict()))
    assert doc["algorithm"] == "least-squares-mc" and doc["features"] == "aggregate:5" and doc["n_features"] == 2
    assert len(doc["values"]) == 10 and set(doc["values"][0]) == {"state", "value", "standard_error"}
    doc = gradient_mc(batch, "aggregate:5", step_size=0.1).to_dict()
    assert doc["weight_standard_error"] is None and "standard_error" not in doc["values"][0]


def test_bad_options_fail_in_one_line(small):
    env, policy, batch = small
    cases = [
        (lambda: predict_approximate(env, policy, "aggregate:5", 10, algorithm="lstd"), "algorithm must be one of"),
        (lambda: predict_approximate(env, policy, "aggregate:5", 10), "gradient-mc needs a step size"),
        (lambda: gradient_mc(batch, "aggregate:5", step_size=-1.0), "step size must be a number > 0"),
        (lambda: gradient_mc(batch, "aggregate:5", step_size=0.1, method="each"), "method must be one of"),
        (lambda: semi_gradient_td(batch, "aggregate:5", step_size=0.1, n=0), "n (TD steps) must be a positive"),
        (lambda: least_squares_mc(batch, "aggregate:5", ridge=-1), "ridge must be a number >= 0"),
        (lambda: gradient_mc(batch, "fourier", step_size=0.1), "feature spec 'fourier'"),
        (lambda: gradient_mc(batch, parse_features("fourier:2", low=[0, 0], high=[1, 1]), step_size=0.1),
         "over 1 coordinate(s) of the table"),
        (lambda: gradient_mc(batch, "aggregate:5", step_size=0.1, initial_weights=[0.0]),
         "initial weights must be 2 finite numbers"),
        (lambda: gradient_mc(batch, "aggregate:5", step_size=0.1).confidence_interval(),
         "gradient-mc gives no standard errors"),
    ]
    for call, message in cases:
        with pytest.raises(McrlInputError) as info:
            call()
        assert message in str(info.value) and "\n" not in str(info.value)
