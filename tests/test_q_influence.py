"""Each episode's influence on a cross-fitted doubly robust estimate through the Q it fitted, and repeated
cross-fitting (mcrl.ope._q_influence, issue 17)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mcrl
from mcrl._core.errors import McrlInputError
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import (
    CROSS_FIT_WORK,
    MAX_CROSS_FIT_SPLITS,
    SPLITS_MEMORY,
    KernelInputs,
    cross_fitted_corrections,
    dr_terms_of_splits,
    fit_q_kernel,
    fit_size,
    prepare_estimators,
    random_halves,
    random_splits,
    repeated_cross_fitted_corrections,
    split_variance_correction,
)
from mcrl.ope._names import ESTIMATORS
from mcrl.ope._q_influence import (
    q_coefficients_kernel,
    q_coefficients_reference,
    q_influence_kernel,
    q_influence_reference,
)


@pytest.fixture(scope="module")
def frozenlake_logs():
    env = mcrl.make("FrozenLake-v1")
    q = mcrl.solve_optimal(env.model).q
    behaviour, target = (mcrl.epsilon_greedy_policy(q, eps, env.state_space) for eps in (0.4, 0.3))
    return OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, 120, seed=3), target)


def in_fold_b(n: int, folds) -> np.ndarray:
    in_b = np.ones(n, np.intp)
    in_b[folds[0]] = 0
    return in_b


@pytest.mark.parametrize(("gamma", "clip"), [(1.0, math.inf), (0.9, math.log(1.5)), (0.5, math.inf)])
def test_kernels_equal_their_numpy_twins(frozenlake_logs, gamma, clip):
    data, e = frozenlake_logs, frozenlake_logs.episodes
    in_b = in_fold_b(e.n_episodes, random_halves(e.n_episodes, np.random.default_rng(1)))
    coefficients = [np.zeros((2, e.state_space.n, e.n_actions)) for _ in range(2)]
    for kernel, out in zip((q_coefficients_kernel, q_coefficients_reference), coefficients, strict=True):
        kernel(data.log_ratio, e.state, e.action, e.offsets, 1 - in_b, data.target_probs, gamma, clip, math.log(4.0),
               out)
    np.testing.assert_allclose(coefficients[0], coefficients[1], rtol=1e-12, atol=1e-12)
    assert np.abs(coefficients[0]).max() > 0
    sums = tuple(np.empty((2, e.state_space.n, e.n_actions)) for _ in range(3))
    counts = np.ones(e.n_episodes)
    counts[[3, 10]] = (0.0, 2.0)
    fit_q_kernel(data.log_ratio, e.reward, e.state, e.action, e.offsets, counts, in_b, gamma, *sums)
    influences = [np.empty(e.n_episodes) for _ in range(2)]
    for kernel, out in zip((q_influence_kernel, q_influence_reference), influences, strict=True):
        kernel(data.log_ratio, e.reward, e.state, e.action, e.offsets, counts, in_b, gamma, *sums, coefficients[0],
               out)
    np.testing.assert_allclose(influences[0], influences[1], rtol=1e-10, atol=1e-13)
    assert influences[0][3] == 0.0 and np.abs(influences[0]).max() > 0


def test_influence_is_the_derivative_of_the_estimate_in_the_episode_s_fit_weight(frozenlake_logs):
    """``IF_j = n d dr / d c_j`` with ``c_j`` episode j's weight in the Q fits only (the terms keep unit counts):
    the central difference of the refitted estimate."""
    data = frozenlake_logs
    n = data.episodes.n_episodes
    folds = random_halves(n, np.random.default_rng(7))
    (_, v_start), _ = cross_fitted_corrections(data, folds, 1.0, np.ones(n))
    (_, v_plain), _ = cross_fitted_corrections(data, folds, 1.0, np.ones(n), influence=False)
    influence = v_start - v_plain

    def dr_with_fit_weights(weights):
        corrections, _ = cross_fitted_corrections(data, folds, 1.0, weights, influence=False)
        inputs = KernelInputs.of(data, 1.0, math.inf, math.inf, corrections=corrections)
        return inputs.values(np.ones(n))[ESTIMATORS.index("dr")]

    h = 1e-5
    moved = [j for j in range(n) if abs(influence[j]) > 1e-3][:6]
    assert len(moved) >= 3
    for j in moved:
        up, down = np.ones(n), np.ones(n)
        up[j], down[j] = 1 + h, 1 - h
        derivative = n * (dr_with_fit_weights(up) - dr_with_fit_weights(down)) / (2 * h)
        assert influence[j] == pytest.approx(derivative, rel=1e-5, abs=1e-9), j
    for fold in folds:  # each fold's influence values sum to 0: the estimate is unchanged
        assert abs(influence[fold].sum()) < 1e-9 * np.abs(influence).sum()


def test_influence_leaves_the_estimates_and_widens_the_dr_interval(frozenlake_logs):
    data = frozenlake_logs
    n = data.episodes.n_episodes
    folds = random_halves(n, np.random.default_rng(2))
    with_influence = prepare_estimators(data, ("dr", "wdr"), split=folds)
    corrections, _ = cross_fitted_corrections(data, folds, 1.0, np.ones(n), influence=False)
    without = KernelInputs.of(data, 1.0, math.inf, math.inf, corrections=corrections)
    values, terms, _ = without.terms()
    got = with_influence.terms()
    for name in ("dr", "wdr"):
        j = ESTIMATORS.index(name)
        assert got.values[name] == pytest.approx(values[j], rel=1e-12)
        assert got.by_estimator[name].mean() == pytest.approx(terms[j].mean(), rel=1e-12)
        assert not np.allclose(got.by_estimator[name], terms[j])
    assert "influence through the Q it fitted" in with_influence.q_source


def test_repeated_cross_fitting_is_the_mean_of_its_splits(frozenlake_logs):
    data = frozenlake_logs
    n, n_steps = data.episodes.n_episodes, data.episodes.n_steps
    splits = random_splits(n, n_steps, np.random.default_rng(5), 4)
    repeated = prepare_estimators(data, ("dr", "wdr"), splits=splits)
    singles = [prepare_estimators(data, ("dr", "wdr"), split=folds) for folds in splits]
    for name in ("dr", "wdr"):
        assert repeated.values()[name] == pytest.approx(np.mean([p.values()[name] for p in singles]), rel=1e-12)
    single_terms = np.array([p.terms().by_estimator["dr"] for p in singles])
    np.testing.assert_allclose(repeated.terms().by_estimator["dr"],
                               single_terms.mean(axis=0) + split_variance_correction(single_terms), rtol=1e-12)
    assert len(repeated.q_models) == 8 and "4 random splits" in repeated.q_source
    # the default draws its splits from the seed's generator, one after the other
    default = prepare_estimators(data, ("dr",), seed=np.random.default_rng(5))
    assert default.values() == prepare_estimators(data, ("dr",), splits=random_splits(
        n, n_steps, np.random.default_rng(5))).values()
    assert len(default.q_models) == 2 * MAX_CROSS_FIT_SPLITS


def test_split_variance_correction_by_hand():
    # Two splits of three episodes: terms (1, 2, 6) and (3, 2, 4). Their variances 7 and 1 (mean 4); estimates 3 and
    # 3, so B = 0 and the repeated-split variance is 4; the averaged terms (2, 2, 5) have variance 3, so they are
    # widened about their mean 3 by sqrt(4 / 3).
    terms = np.array([[1.0, 2.0, 6.0], [3.0, 2.0, 4.0]])
    correction = split_variance_correction(terms)
    widened = terms.mean(axis=0) + correction
    np.testing.assert_allclose(widened, 3.0 + math.sqrt(4 / 3) * np.array([-1.0, -1.0, 2.0]), rtol=1e-14)
    assert correction.sum() == pytest.approx(0.0, abs=1e-14)
    # estimates 3 and 4: B = 0.5, repeated 4 - (1/2) 3 (0.5) = 3.25 > 3
    terms = np.array([[1.0, 2.0, 6.0], [4.0, 3.0, 5.0]])
    widened = terms.mean(axis=0) + split_variance_correction(terms)
    assert widened.var(ddof=1) == pytest.approx(3.25, rel=1e-14) and widened.mean() == pytest.approx(3.5, rel=1e-15)
    # where the split variance takes the repeated-split variance below the averaged terms' spread: unchanged
    terms = np.array([[1.0, 2.0, 6.0], [7.0, 8.0, 12.0]])
    assert not split_variance_correction(terms).any()


def test_split_dr_terms_equal_the_kernel_s_and_the_correction_widens_racetrack_intervals(frozenlake_logs):
    """The per-split terms the correction reads equal the estimators' dr terms (discount, clip and cap as they use
    them); on sparse racetrack logs the repeated-split variance is the larger and widens the dr interval."""
    data = frozenlake_logs
    n = data.episodes.n_episodes
    splits = random_splits(n, data.episodes.n_steps, np.random.default_rng(1), 3)
    corrections = [cross_fitted_corrections(data, folds, 0.9, np.ones(n), math.log(1.5), math.log(4.0))[0]
                   for folds in splits]
    got = dr_terms_of_splits(data, corrections, 0.9, math.log(1.5), math.log(4.0))
    for k, c in enumerate(corrections):
        want = KernelInputs.of(data, 0.9, math.log(1.5), math.log(4.0), corrections=c).terms()[1]
        np.testing.assert_allclose(got[k], want[ESTIMATORS.index("dr")], rtol=1e-12, atol=1e-12)
    env = mcrl.make("mcrl/Racetrack-v0")
    q = mcrl.solve_optimal(env.model).q
    behaviour, target = (mcrl.epsilon_greedy_policy(q, eps, env.state_space) for eps in (0.3, 0.2))
    racetrack = OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, 300, seed=2), target)
    splits = random_splits(300, racetrack.episodes.n_steps, np.random.default_rng(3), 16)
    corrected = prepare_estimators(racetrack, ("dr",), splits=splits).terms().by_estimator["dr"]
    fits = [cross_fitted_corrections(racetrack, folds, 1.0, np.ones(300))[0] for folds in splits]
    plain = dr_terms_of_splits(racetrack, fits, 1.0, math.inf, math.inf).mean(axis=0)
    assert corrected.mean() == pytest.approx(plain.mean(), rel=1e-12)
    assert corrected.std() > 1.01 * plain.std()


def test_default_splits_follow_the_work_budget():
    rng = np.random.default_rng(0)
    assert len(random_splits(10, 1000, rng)) == MAX_CROSS_FIT_SPLITS
    assert len(random_splits(10, CROSS_FIT_WORK // 3, rng)) == 3
    assert len(random_splits(10, CROSS_FIT_WORK, rng)) == 1
    assert len(random_splits(10, 10 * CROSS_FIT_WORK, rng)) == 1
    assert len(random_splits(10, 10 * CROSS_FIT_WORK, rng, 5)) == 5
    for bad in (0, -1, 2.5, True, "2"):
        with pytest.raises(McrlInputError, match="cross_fit_splits must be a positive integer"):
            random_splits(10, 100, rng, bad)


def test_splits_that_would_outgrow_the_memory_bound_are_refused_before_any_is_drawn(frozenlake_logs):
    data = frozenlake_logs
    n, n_steps = data.episodes.n_episodes, data.episodes.n_steps
    per_split = 8 * (2 * n + 2 * n_steps + 2 * 16 * 4)  # FrozenLake 4x4: two Q tables of 16 states x 4 actions
    most = SPLITS_MEMORY // per_split
    assert fit_size(data) == 2 * 16 * 4
    assert len(random_splits(n, n_steps, np.random.default_rng(0), 3, fit_size(data))) == 3
    with pytest.raises(McrlInputError, match=f"cross_fit_splits \\(--cross-fit-splits\\) {most + 1:,} would hold "
                                             f".* GiB .*; at most {most:,} splits fit in 1 GiB"):
        prepare_estimators(data, ("dr",), cross_fit_splits=most + 1)
    with pytest.raises(McrlInputError, match="at most"):
        mcrl.compare_targets(data, data, "dr", cross_fit_splits=10 ** 9)


def test_repeated_cross_fitting_gives_the_same_bits_on_one_and_two_threads(frozenlake_logs):
    data = frozenlake_logs
    splits = random_splits(data.episodes.n_episodes, data.episodes.n_steps, np.random.default_rng(9), 6)
    one, q_one = repeated_cross_fitted_corrections(data, splits, 0.9, np.ones(data.episodes.n_episodes), threads=1)
    two, q_two = repeated_cross_fitted_corrections(data, splits, 0.9, np.ones(data.episodes.n_episodes), threads=2)
    for a, b in zip((*one, *q_one), (*two, *q_two), strict=True):
        np.testing.assert_array_equal(a, b)
