"""Diagnostics of off-policy batches: hand-computed cases, log-space robustness, kernels against twins, warnings."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.ope._data import OffPolicyBatch, StepObservations, target_action_mass
from mcrl.ope._diagnostics import (
    NO_TABLE_STATE,
    SUPPORT_STEP_MASS,
    DiagnosticThresholds,
    action_support_summary,
    behavior_pairs_kernel,
    behavior_pairs_reference,
    diagnose,
    episode_pass_kernel,
    episode_pass_reference,
    length_summary,
    linear_quantiles,
)
from mcrl.policies._tabular import TabularPolicy


def off_policy_log(episodes, n_states=4, n_actions=2, target=None, truncated=(), state_space=None):
    """A batch from episodes given as lists of steps ``(s, a, b(a|s), pi(a|s))``.

    ``target``: a ``[n_states, n_actions]`` probability table (then the ``pi`` entries are ignored and the target
    log-probabilities come from the table). ``truncated``: episodes cut off rather than terminated.
    ``state_space``: instead of ``StateSpace.discrete(n_states)``.
    """
    steps = [step for episode in episodes for step in episode]
    offsets = np.concatenate([[0], np.cumsum([len(episode) for episode in episodes])])
    last = offsets[1:] - 1
    terminated, cut = np.zeros(len(steps), bool), np.zeros(len(steps), bool)
    terminated[last] = True
    terminated[last[list(truncated)]] = False
    cut[last[list(truncated)]] = True
    batch = EpisodeBatch(offsets, [s for s, _, _, _ in steps], [a for _, a, _, _ in steps], np.zeros(len(steps)),
                         terminated, cut, np.log([b for _, _, b, _ in steps]),
                         state_space or StateSpace.discrete(n_states), n_actions)
    if target is not None:
        policy = TabularPolicy(np.asarray(target, float), np.ones(n_states, bool), batch.state_space, "target")
        return OffPolicyBatch.from_policy(batch, policy)
    with np.errstate(divide="ignore"):
        return OffPolicyBatch(batch, np.log([pi for _, _, _, pi in steps]))


def feature_log(episodes, probs):
    """A batch of feature-vector logs (one placeholder state, as the loader makes them) from episodes given as lists
    of steps ``(a, b(a|s))``, with the target's probabilities ``probs`` ``[n_steps, k]`` at the steps (kept as a Q
    fitted on the logs keeps them)."""
    probs = np.asarray(probs, float)
    steps = [step for episode in episodes for step in episode]
    offsets = np.concatenate([[0], np.cumsum([len(episode) for episode in episodes])])
    terminated = np.zeros(len(steps), bool)
    terminated[offsets[1:] - 1] = True
    action = np.array([a for a, _ in steps])
    batch = EpisodeBatch(offsets, np.zeros(len(steps), np.int64), action, np.zeros(len(steps)), terminated,
                         np.zeros(len(steps), bool), np.log([b for _, b in steps]), NO_TABLE_STATE, probs.shape[1])
    with np.errstate(divide="ignore"):
        target_logp = np.log(probs[np.arange(len(steps)), action])
    return OffPolicyBatch(batch, target_logp, None, "target", None, StepObservations(np.zeros((len(steps), 2)), probs))


def one_step_log(ratios):
    """One-step episodes in state 0, behaviour 1/2 on actions 0 and 1 alternately, target ``ratio / 2``."""
    return off_policy_log([[(0, e % 2, 0.5, 0.5 * r)] for e, r in enumerate(ratios)])


def codes(diagnostics):
    return {w["code"] for w in diagnostics.warnings}


# --- hand-computed cases -----------------------------------------------------------------------------------------


def test_equal_weights_have_ess_n():
    d = diagnose(one_step_log([1, 1, 1, 1]))
    assert d.ess == pytest.approx(4.0) and d.ess_fraction == pytest.approx(1.0)
    assert d.max_weight == pytest.approx(0.25) and d.log_max_weight == pytest.approx(0.0)
    assert d.weight_quantiles == pytest.approx({"50%": 1.0, "90%": 1.0, "99%": 1.0, "99.9%": 1.0})
    assert d.zero_weight_episodes == 0


def test_one_nonzero_weight_has_ess_one():
    d = diagnose(one_step_log([1, 0, 0, 0]))
    assert d.ess == pytest.approx(1.0) and d.ess_fraction == pytest.approx(0.25)
    assert d.max_weight == pytest.approx(1.0)
    assert d.zero_weight_episodes == 3 and d.zero_weight_share == 0.75
    # w / mean(w) sorted is (0, 0, 0, 4); h = 3p: 50% -> 0, 90% -> 0.7 * 4, 99% -> 0.97 * 4, 99.9% -> 0.997 * 4
    assert d.weight_quantiles == pytest.approx({"50%": 0.0, "90%": 2.8, "99%": 3.88, "99.9%": 3.988})


def test_weights_and_per_decision_ess_by_hand():
    # episodes with ratios (1, 1, 1), (1, 3), (1): weights 1, 3, 1
    data = off_policy_log([[(0, 0, 1, 1)] * 3, [(0, 0, 1, 1), (1, 0, 1 / 3, 1)], [(0, 0, 1, 1)]], truncated=[1])
    d = diagnose(data)
    assert d.ess == pytest.approx(25 / 11) and d.max_weight == pytest.approx(3 / 5)
    assert d.log_max_weight == pytest.approx(math.log(3))
    # t = 0: weights (1, 1, 1); t = 1: (1, 3) -> 16 / 10; t = 2: (1)
    np.testing.assert_allclose(d.ess_t, [3.0, 1.6, 1.0])
    assert d.n_running_t.tolist() == [3, 2, 1]
    np.testing.assert_allclose(np.exp(d.log_target_survival_t), [1.0, 4 / 3, 1 / 3])
    assert (d.length_min, d.length_mean, d.length_max) == (1, 2.0, 3)
    assert d.length_quantiles == {"50%": 2, "90%": 3, "99%": 3}  # lengths 1, 2, 3: inverted CDF, a length
    assert (d.n_terminated, d.n_truncated) == (2, 1)
    assert d.max_log_step_ratio == pytest.approx(math.log(3))


def test_support_violations_by_hand():
    # state 0: only action 0 logged, with b = 1 -> action 1 certainly has b = 0, the target gives it 0.3
    # state 1: only action 0 logged, with b = 0.5 -> action 1 maybe unseen by chance, the target gives it 0.5
    # state 2: both actions logged
    target = [[0.7, 0.3], [0.5, 0.5], [0.5, 0.5], [1.0, 0.0]]
    data = off_policy_log([[(0, 0, 1.0, None), (1, 0, 0.5, None)], [(1, 0, 0.5, None), (2, 0, 0.5, None),
                                                                      (2, 1, 0.5, None)]], target=target)
    d = diagnose(data)
    assert d.support_checked and d.support_check == "states"
    assert d.support_unlogged_actions == ()  # action 1 is logged in state 2
    assert d.support_violation_step_share == pytest.approx(3 / 5)  # states 0 and 1, visited 1 + 2 of 5 steps
    assert d.support_violation_states == 2 and d.support_violation_states_certain == 1
    assert d.support_violation_states_uncertain == 1
    assert d.support_violation_mass == pytest.approx((1 * 0.3 + 2 * 0.5) / 5)
    first, second = d.support_violation_examples  # the most visited first
    assert (first["state"], first["visits"], first["unlogged_actions"], first["certain"]) == (1, 2, [1], False)
    assert first["target_mass"] == pytest.approx(0.5) and first["logged_behavior_mass"] == pytest.approx(0.5)
    assert (second["state"], second["visits"], second["certain"]) == (0, 1, True)
    assert second["target_mass"] == pytest.approx(0.3)
    (warned,) = [w for w in d.warnings if w["code"] == "support_violation"]
    assert warned["value"] == 1 and warned["threshold"] == 0  # state 0 only: state 1's action may not be drawn yet
    assert warned["message"].startswith("in 1 visited states") and "1 more states" in warned["message"]
    relaxed = diagnose(data, thresholds=DiagnosticThresholds(support_violations_max=1))
    assert "support_violation" not in codes(relaxed) and relaxed.support_violation_states_certain == 1


def test_unlogged_actions_that_may_not_have_been_drawn_yet_are_counted_but_not_warned_about():
    # states 0 and 1: only action 0 logged, with b = 0.6 and 0.5: action 1 may have b > 0 and not have come up
    target = [[0.5, 0.5], [0.2, 0.8], [0.5, 0.5], [0.5, 0.5]]
    data = off_policy_log([[(0, 0, 0.6, None), (1, 0, 0.5, None)], [(0, 0, 0.6, None)]], target=target)
    d = diagnose(data)
    assert (d.support_violation_states, d.support_violation_states_certain, d.support_violation_states_uncertain) \
        == (2, 0, 2)
    assert d.support_violation_mass == pytest.approx((2 * 0.5 + 1 * 0.8) / 3)
    assert not any(example["certain"] for example in d.support_violation_examples)
    assert "support_violation" not in codes(d)


def test_no_support_check_without_a_target_table():
    d = diagnose(off_policy_log([[(0, 0, 1.0, 0.7)]]))
    assert not d.support_checked and d.support_check is None and d.support_violation_states is None
    assert d.support_violation_states_uncertain is None and d.support_unlogged_actions is None
    assert d.support_violation_mass is None and d.support_violation_step_share is None
    assert not {"support_violation", "unlogged_actions"} & codes(d)


# --- support without states: the target's probabilities at the logged steps --------------------------------------


def test_action_support_by_hand():
    # 4 actions, 0 and 1 logged; the target's mass on the unlogged 2 and 3 at the four steps: 0, 0.5, 0.0005, 1
    probs = [[0.5, 0.5, 0.0, 0.0], [0.2, 0.3, 0.5, 0.0], [0.9, 0.0995, 0.0005, 0.0], [0.0, 0.0, 1.0, 0.0]]
    mass = target_action_mass(np.array(probs))
    np.testing.assert_allclose(mass, [[1.6, 0.8995, 1.5005, 0.0], [3, 3, 2, 0]])  # sums; steps above 1e-3
    halves = target_action_mass(np.array(probs[:2])) + target_action_mass(np.array(probs[2:]))
    np.testing.assert_allclose(halves, mass)  # blocks of a log add up
    summary = action_support_summary(mass, np.array([True, True, False, False]), 4)
    assert summary["support_check"] == "actions" and summary["support_unlogged_actions"] == (2, 3)
    assert summary["support_violation_mass"] == pytest.approx((0 + 0.5 + 0.0005 + 1) / 4)
    assert summary["support_violation_step_share"] == pytest.approx(2 / 4)  # 0.0005 is below SUPPORT_STEP_MASS
    (example,) = summary["support_violation_examples"]  # action 3 has no target mass: not an example
    assert example == {"action": 2, "target_mass": pytest.approx(1.5005 / 4), "step_share": 0.5}
    assert summary["support_violation_states"] is None
    assert SUPPORT_STEP_MASS == 1e-3


def test_action_support_refuses_sums_of_the_wrong_width():
    with pytest.raises(McrlInputError, match="one column per action"):
        action_support_summary(np.full((2, 2), 0.5), np.array([True, True, False]), 2)


def test_target_mass_on_never_logged_actions_warns_without_states():
    # two 1- and 2-step episodes taking actions 0 and 1 only (of 3); target (0.25, 0.25, 0.5) everywhere
    episodes = [[(0, 0.6), (1, 0.3)], [(1, 0.4)]]
    d = diagnose(feature_log(episodes, [[0.25, 0.25, 0.5]] * 3))
    assert d.support_checked and d.support_check == "actions" and d.support_unlogged_actions == (2,)
    assert d.support_violation_mass == pytest.approx(0.5) and d.support_violation_step_share == 1.0
    (warned,) = [w for w in d.warnings if w["code"] == "unlogged_actions"]
    assert warned["value"] == pytest.approx(0.5) and warned["threshold"] == 0.01
    assert warned["message"] == ("the target puts 50% of its probability on actions the log never contains (2): "
                                 "the estimates cannot see their rewards (mean over the 3 logged steps; on 100% of "
                                 "them one such action gets more than 0.001)")
    assert "support_violation" not in codes(d)
    assert d.to_dict()["support_violation_examples"] == [{"action": 2, "target_mass": 0.5, "step_share": 1.0}]


def test_small_target_mass_on_never_logged_actions_is_reported_not_warned_about():
    episodes = [[(0, 0.6), (1, 0.3)], [(1, 0.4)]]
    probs = [[0.5, 0.5, 0.0], [0.5, 0.476, 0.024], [0.5, 0.5, 0.0]]  # mean mass 0.008 on action 2: below 1%
    d = diagnose(feature_log(episodes, probs))
    assert d.support_violation_mass == pytest.approx(0.008) and d.support_violation_step_share == pytest.approx(1 / 3)
    assert "unlogged_actions" not in codes(d)
    strict = diagnose(feature_log(episodes, probs), thresholds=DiagnosticThresholds(unlogged_action_mass_max=0.005))
    assert "unlogged_actions" in codes(strict)
    covered = diagnose(feature_log(episodes, [[0.5, 0.5, 0.0]] * 3))
    assert covered.support_violation_mass == 0.0 and covered.support_violation_examples == ()
    assert not {"unlogged_actions", "support_violation"} & codes(covered)


def test_a_policy_table_keeps_the_per_state_check():
    # a table target and step probabilities: the per-state check runs, not the per-action one
    data = off_policy_log([[(0, 0, 1.0, None)]], n_states=1, target=[[0.5, 0.5]])
    with_steps = OffPolicyBatch(data.episodes, data.target_logp, data.target_probs, "target", None,
                                StepObservations(np.zeros((1, 2)), np.array([[0.5, 0.5]])))
    d = diagnose(with_steps)
    assert d.support_check == "states" and d.support_violation_states_certain == 1
    assert codes(d) >= {"support_violation"} and "unlogged_actions" not in codes(d)


def test_clipping_caps_each_step_ratio():
    # ratios (3, 3) and (1, 0.5); clipped at 2: weights 4 and 0.5
    data = off_policy_log([[(0, 0, 1 / 3, 1), (1, 0, 1 / 3, 1)], [(2, 0, 0.5, 0.5), (3, 0, 0.5, 0.25)]])
    d = diagnose(data, clip=2.0)
    assert d.clipped_steps == 2 and d.max_log_step_ratio == pytest.approx(math.log(3))
    assert d.ess == pytest.approx(4.5**2 / 16.25) and d.max_weight == pytest.approx(4 / 4.5)
    np.testing.assert_allclose(d.ess_t, [(2 + 1) ** 2 / 5, 4.5**2 / 16.25])
    assert diagnose(data).ess == pytest.approx(9.5**2 / 81.25)


def test_truncation_caps_the_cumulative_weight():
    # ratios (3, 3) and (1, 0.5); capped at 4: per-decision weights (3, 4) and (1, 0.5), the cap binds once
    data = off_policy_log([[(0, 0, 1 / 3, 1), (1, 0, 1 / 3, 1)], [(2, 0, 0.5, 0.5), (3, 0, 0.5, 0.25)]])
    d = diagnose(data, truncate=4.0)
    assert d.capped_episodes == 1 and d.log_max_weight == pytest.approx(math.log(4))
    np.testing.assert_allclose(d.ess_t, [4**2 / 10, 4.5**2 / 16.25])
    assert diagnose(data, truncate=4.0, clip=1.5).capped_episodes == 0  # 1.5^2 < 4


# --- log-space robustness ----------------------------------------------------------------------------------------


def test_ten_thousand_steps_of_ratio_two_stay_finite():
    doubling = [(0, 0, 0.5, 1.0)] * 10_000  # weight 2^10000
    halved_end = [(0, 0, 0.5, 1.0)] * 9_999 + [(1, 0, 0.5, 0.5)]  # weight 2^9999
    d = diagnose(off_policy_log([doubling, doubling, doubling, halved_end]))
    # weights proportional to (1, 1, 1, 1/2): ESS = 3.5^2 / 3.25
    assert d.ess == pytest.approx(3.5**2 / 3.25) and d.max_weight == pytest.approx(1 / 3.5)
    assert d.log_max_weight == pytest.approx(10_000 * math.log(2))
    assert np.isfinite(d.ess_t).all() and np.isfinite(d.log_target_survival_t).all()
    np.testing.assert_allclose(d.ess_t[:-1], 4.0)
    assert d.ess_t[-1] == pytest.approx(3.5**2 / 3.25)
    assert d.log_target_survival_t[-1] == pytest.approx(math.log(3.5 / 4) + 10_000 * math.log(2))
    assert all(math.isfinite(v) for v in d.weight_quantiles.values())
    json.dumps(d.to_dict(), allow_nan=False)


def test_all_zero_weights_are_json_ready():
    d = diagnose(one_step_log([0, 0, 0]))
    assert d.ess == 0.0 and d.zero_weight_share == 1.0 and math.isnan(d.max_weight)
    out = d.to_dict()
    json.dumps(out, allow_nan=False)
    assert out["max_weight"] is None and out["log_max_weight"] is None and out["ess_t"] == [0.0]
    assert {"low_ess", "many_zero_weights"} <= codes(d)


def test_to_dict_holds_only_json_types():
    out = diagnose(one_step_log([1, 2, 0, 1])).to_dict()
    assert json.loads(json.dumps(out, allow_nan=False)) == out
    short = diagnose(one_step_log([1, 2, 0, 1])).to_dict(with_arrays=False)
    assert "ess_t" not in short and short["ess"] == out["ess"]


def test_diagnostics_are_deterministic():
    data = off_policy_log([[(s % 4, s % 2, 0.5, 0.25 * (1 + s % 3)) for s in range(e % 7 + 1)] for e in range(40)])
    assert diagnose(data).to_dict() == diagnose(data).to_dict()


# --- kernels against twins, and the whole pass against naive linear-space sums -----------------------------------

step = st.tuples(st.integers(0, 3), st.integers(0, 2), st.floats(-4, 0), st.one_of(st.just(-math.inf),
                                                                                    st.floats(-4, 0)))
episodes = st.lists(st.lists(step, min_size=1, max_size=9), min_size=1, max_size=12)


def random_log(data, flags):
    """Arrays of a random log: offsets, state, action, log b, log rho, terminated, truncated."""
    rows = [r for episode in data for r in episode]
    offsets = np.concatenate([[0], np.cumsum([len(episode) for episode in data])]).astype(np.int64)
    state, action = np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.int64)
    log_b, log_pi = np.array([r[2] for r in rows]), np.array([r[3] for r in rows])
    terminated = np.array([flags.draw(st.booleans()) for _ in rows])
    truncated = np.array([flags.draw(st.booleans()) for _ in rows])
    return offsets, state, action, log_b, log_pi - log_b, terminated, truncated


@settings(max_examples=80, deadline=None)
@given(episodes, st.one_of(st.just(math.inf), st.floats(-1, 2)), st.one_of(st.just(math.inf), st.floats(-2, 6)),
       st.data())
def test_episode_pass_kernel_matches_twin(data, log_clip, log_cap, flags):
    offsets, _, _, _, log_rho, terminated, truncated = random_log(data, flags)
    got = episode_pass_kernel(log_rho, offsets, terminated, truncated, log_clip, log_cap)
    want = episode_pass_reference(log_rho, offsets, terminated, truncated, log_clip, log_cap)
    for g, w in zip(got[:5], want[:5], strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(got[5], want[5])
    assert got[6:] == want[6:]


@settings(max_examples=80, deadline=None)
@given(episodes, st.floats(-8, 0), st.data())
def test_behavior_pairs_kernel_matches_twin(data, log_small, flags):
    _, state, action, log_b, log_rho, _, _ = random_log(data, flags)
    got = behavior_pairs_kernel(state, action, log_b, log_rho, 4, 3, log_small)
    want = behavior_pairs_reference(state, action, log_b, log_rho, 4, 3, log_small)
    for g, w in zip(got[:3], want[:3], strict=True):
        np.testing.assert_array_equal(g, w)
    assert got[3:] == want[3:]


@settings(max_examples=60, deadline=None)
@given(episodes)
def test_diagnose_matches_naive_linear_weights(data):
    """Weights small enough to form directly: ESS, shares, quantiles, ESS_t and lengths from their definitions."""
    log = off_policy_log([[(s, a, math.exp(lb), math.exp(lp)) for s, a, lb, lp in ep] for ep in data], n_actions=3)
    d = diagnose(log)
    rho = np.exp(log.log_ratio)
    starts, lengths = log.episodes.offsets[:-1], log.episodes.lengths
    w = np.array([np.prod(rho[lo:lo + n]) for lo, n in zip(starts, lengths, strict=True)])
    if w.sum() > 0:
        assert d.ess == pytest.approx(w.sum() ** 2 / (w**2).sum(), rel=1e-9)
        assert d.max_weight == pytest.approx(w.max() / w.sum(), rel=1e-9)
        want = np.quantile(w / w.mean(), [0.5, 0.9, 0.99, 0.999])
        np.testing.assert_allclose(list(d.weight_quantiles.values()), want, rtol=1e-9, atol=1e-12)
    else:
        assert d.ess == 0.0
    assert d.zero_weight_episodes == int((w == 0).sum())
    for t in range(lengths.max()):
        running = np.array([np.prod(rho[lo:lo + t + 1]) for lo, n in zip(starts, lengths, strict=True) if n > t])
        ess_t = running.sum() ** 2 / (running**2).sum() if running.sum() > 0 else 0.0
        assert d.ess_t[t] == pytest.approx(ess_t, rel=1e-9)
        assert d.n_running_t[t] == len(running)
    assert list(d.length_quantiles.values()) == list(np.quantile(lengths, [0.5, 0.9, 0.99], method="inverted_cdf"))
    assert d.length_mean == pytest.approx(lengths.mean())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=1, max_size=40))
def test_linear_quantiles_match_numpy(x):
    x = np.sort(np.array(x))
    levels = (0.0, 0.25, 0.5, 0.9, 0.999, 1.0)
    np.testing.assert_allclose(linear_quantiles(x, levels), np.quantile(x, levels), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(linear_quantiles(x, levels, np.exp), np.quantile(np.exp(x), levels), rtol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 30), min_size=1, max_size=60))
def test_length_summary_matches_numpy(lengths):
    lengths = np.array(lengths)
    summary = length_summary(np.bincount(lengths))
    assert list(summary["length_quantiles"].values()) == list(
        np.quantile(lengths, [0.5, 0.9, 0.99], method="inverted_cdf"))  # as the convergence report's
    assert (summary["length_min"], summary["length_max"]) == (lengths.min(), lengths.max())


# --- warnings: each one fires on a log built for it, none on a benign log ----------------------------------------


def benign_episodes(n):
    """``n`` three-step episodes over states 0, 1, 2, both actions logged in each, behaviour = target = 1/2."""
    return [[(0, e % 2, 0.5, 0.5), (1, (e // 2) % 2, 0.5, 0.5), (2, e % 2, 0.5, 0.5)] for e in range(n)]


def test_benign_log_raises_no_warning():
    assert diagnose(off_policy_log(benign_episodes(1000))).warnings == ()
    uniform = np.full((4, 2), 0.5)
    d = diagnose(off_policy_log(benign_episodes(1000), target=uniform))
    assert d.warnings == () and d.support_violation_states == 0 and d.ess == pytest.approx(1000)


def test_few_episodes_give_low_ess():
    d = diagnose(off_policy_log(benign_episodes(50)))
    assert codes(d) == {"low_ess"}
    assert d.warnings[0]["value"] == pytest.approx(50) and d.warnings[0]["threshold"] == 100


def test_an_ess_equal_to_the_minimum_up_to_rounding_is_not_below_it():
    at_200 = DiagnosticThresholds(ess_min=200)
    d = diagnose(one_step_log([1.0] * 200), thresholds=at_200)
    assert d.ess == pytest.approx(200, rel=1e-14)  # exp(log 200): 199.9999999999999 here
    assert "low_ess" not in codes(d)
    assert "low_ess" in codes(diagnose(one_step_log([1.0] * 199), thresholds=at_200))


def test_spread_weights_give_low_ess_fraction():
    # 150 weights 2 and 1850 weights 0.02: ESS = 337^2 / 600.74 ~ 189 (>= 100), 9.5 % of 2000
    d = diagnose(one_step_log([2.0] * 150 + [0.02] * 1850))
    assert d.ess == pytest.approx(337**2 / (600 + 1850 * 0.0004))
    # one-step episodes: ESS_0 is the episode ESS, so the per-decision check fires with it
    assert codes(d) == {"low_ess_fraction", "ess_t_collapse"}


def test_one_heavy_episode_dominates():
    d = diagnose(one_step_log([2.0] + [0.002] * 199))
    assert d.max_weight == pytest.approx(2 / 2.398)
    assert "dominant_episode" in codes(d)


def test_two_episodes_of_equal_weight_up_to_rounding_do_not_dominate():
    """Weights 2^5000 2^-5000 = 1 each, summed in log space: each holds half the weight within 2e-13, which once
    warned that one holds more than 50%."""
    k = 5000
    up = [(0, 0, 0.5, 1.0)] * k + [(0, 1, 0.5, 0.25)] * k  # ratio 2, then 1/2
    d = diagnose(off_policy_log([up, up[::-1]]))
    assert d.max_weight == pytest.approx(0.5, rel=1e-9)
    assert "dominant_episode" not in codes(d)


def test_mostly_zero_weights():
    d = diagnose(one_step_log([0.0] * 600 + [1.0] * 400))
    assert codes(d) == {"many_zero_weights"}
    assert d.warnings[0]["value"] == pytest.approx(0.6)


def ess_dip_episodes():
    """1000 three-step episodes whose weights are all 1 at the end but spread at t = 1.

    30 episodes have ratios (1, 2, 1/2), 970 have (1, 0.02, 50): ESS_1 = 79.4^2 / 120.388 ~ 52 < 100.
    """
    heavy = [(0, 0, 0.5, 0.5), (1, 0, 0.5, 1.0), (2, 0, 0.5, 0.25)]
    light = [(0, 1, 0.5, 0.5), (1, 1, 0.5, 0.01), (2, 1, 0.01, 0.5)]
    return [heavy] * 30 + [light] * 970


def test_ess_t_collapse_at_a_relevant_step():
    d = diagnose(off_policy_log(ess_dip_episodes(), n_actions=3))
    assert d.ess == pytest.approx(1000)
    assert d.ess_t[1] == pytest.approx(79.4**2 / 120.388) and d.ess_t_collapse_step == 1
    assert codes(d) == {"ess_t_collapse"}
    # with gamma 0.1, step 1 carries gamma * S_1 = 0.1 * 0.0794 < 0.01 of the value: not a warning
    assert diagnose(off_policy_log(ess_dip_episodes(), n_actions=3), gamma=0.1).warnings == ()


def test_small_behavior_probability_for_a_target_action():
    tiny = [(3, 0, 1e-4, 1e-4)]
    d = diagnose(off_policy_log(benign_episodes(1000) + [tiny]))
    assert codes(d) == {"small_behavior_prob"}
    assert d.warnings[0]["value"] == pytest.approx(1e-4) and d.small_behavior_prob_steps_target_positive == 1
    ignored = diagnose(off_policy_log(benign_episodes(1000) + [[(3, 0, 1e-4, 0.0)]]))
    assert "small_behavior_prob" not in codes(ignored) and ignored.small_behavior_prob_steps == 1


def test_varying_behavior_probability():
    episodes = benign_episodes(1000)
    episodes[0] = [(0, 0, 0.4, 0.4)] + episodes[0][1:]  # pair (0, 0) is logged with 0.5 elsewhere
    d = diagnose(off_policy_log(episodes))
    assert codes(d) == {"varying_behavior_prob"}
    assert d.varying_behavior_prob_pairs == 1 and d.max_behavior_prob_spread == pytest.approx(0.1)
    assert d.varying_behavior_prob_examples[0]["min_prob"] == pytest.approx(0.4)
    assert d.varying_behavior_prob_checked


def test_varying_behavior_probability_is_not_checked_without_table_states():
    # the same two probabilities of action 0, once in one table state (a bandit: a drifting logger) and once in
    # feature-vector logs (one placeholder state: b may depend on the features)
    steps = [(0, 0, 0.4, 0.4), (0, 0, 0.5, 0.5), (0, 1, 0.5, 0.5)]
    table = diagnose(off_policy_log([[step] for step in steps], n_states=1))
    assert table.varying_behavior_prob_checked and "varying_behavior_prob" in codes(table)
    assert table.max_behavior_prob_spread == pytest.approx(0.1)
    vectors = diagnose(off_policy_log([[step] for step in steps], state_space=NO_TABLE_STATE))
    assert not vectors.varying_behavior_prob_checked and "varying_behavior_prob" not in codes(vectors)
    assert vectors.varying_behavior_prob_pairs is None and vectors.max_behavior_prob_spread is None
    assert vectors.varying_behavior_prob_examples == ()
    assert vectors.to_dict()["max_behavior_prob_spread"] is None
    # the probability sums are still checked: pooled minima 0.4 + 0.5 do not exceed 1
    assert vectors.inconsistent_prob_sum_states == 0


@pytest.mark.parametrize("b0, b1", [(0.7, 0.6), (0.3, 0.3)])
def test_inconsistent_probability_sums(b0, b1):
    # (0.7, 0.6) sums to more than 1; (0.3, 0.3) covers every action yet sums to less than 1
    episodes = benign_episodes(1000) + [[(3, 0, b0, b0)], [(3, 1, b1, b1)]]
    d = diagnose(off_policy_log(episodes))
    assert codes(d) == {"inconsistent_behavior_probs"}
    assert d.inconsistent_prob_sum_states == 1 and d.inconsistent_prob_sum_examples[0]["state"] == 3
    assert d.warnings[0]["value"] == pytest.approx(abs(b0 + b1 - 1))


def test_thresholds_are_configurable():
    thresholds = DiagnosticThresholds(ess_min=10)
    assert diagnose(off_policy_log(benign_episodes(50)), thresholds=thresholds).warnings == ()


# --- bad input ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("options", [{"gamma": 1.5}, {"gamma": -0.1}, {"clip": 0.0}, {"clip": math.inf},
                                     {"truncate": -1.0}])
def test_bad_options_raise_one_line(options):
    with pytest.raises(McrlInputError, match="gamma|clip|truncate"):
        diagnose(one_step_log([1.0]), **options)


def test_negative_threshold_is_refused():
    with pytest.raises(McrlInputError, match="ess_min"):
        DiagnosticThresholds(ess_min=-1)


# --- feature-vector logs read from a file ------------------------------------------------------------------------


def write_two_action_log(path, n_sessions=300, seed=7):
    """JSON Lines sessions of 1 to 3 steps with 2-feature observations; the behaviour takes action 1 with
    probability ``sigmoid(2 x_0 - x_1)`` and action 0 otherwise, never action 2."""
    rng = np.random.default_rng(seed)
    with open(path, "w") as out:
        for session in range(n_sessions):
            length = int(rng.integers(1, 4))
            for t in range(length):
                x = rng.uniform(-1, 1, 2)
                p1 = 1 / (1 + math.exp(-(2 * x[0] - x[1])))
                action = int(rng.random() < p1)
                row = {"session": f"s{session}", "t": t, "observation": x.tolist(), "action": action,
                       "reward": float(rng.normal(action)), "terminated": t == length - 1, "truncated": False,
                       "behavior_prob": p1 if action else 1 - p1}
                out.write(json.dumps(row) + "\n")


def half_on_two(obs):
    """A target of 3 actions that puts half its probability on action 2 everywhere."""
    return np.tile([0.25, 0.25, 0.5], (len(obs), 1))


def on_logged_actions(obs):
    return np.tile([0.5, 0.5, 0.0], (len(obs), 1))


def test_feature_vector_logs_are_one_placeholder_state():
    from mcrl.ope._loading import NO_STATE

    assert NO_TABLE_STATE == NO_STATE


def test_a_feature_vector_log_gets_the_action_support_check_and_no_varying_probability_warning(tmp_path):
    from mcrl.ope._loading import load_for_evaluation

    path = tmp_path / "two.jsonl"
    write_two_action_log(path)
    # a Q fitted on the logs keeps the target's probabilities of every action at every step
    loaded = load_for_evaluation(path, half_on_two, columns={"episode_id": "session"}, q_model="fitted")
    d = diagnose(loaded.data)
    assert loaded.data.episodes.state_space == NO_TABLE_STATE and loaded.data.episodes.n_actions == 3
    assert d.support_check == "actions" and d.support_unlogged_actions == (2,)
    assert d.support_violation_mass == pytest.approx(0.5) and d.support_violation_step_share == 1.0
    assert "unlogged_actions" in codes(d)
    assert not d.varying_behavior_prob_checked and "varying_behavior_prob" not in codes(d)
    assert d.n_logged_pairs == 2  # the behaviour's probabilities vary with the features: no warning for it
    covered = diagnose(load_for_evaluation(path, on_logged_actions, columns={"episode_id": "session"},
                                           q_model="fitted").data)
    assert covered.support_violation_mass == 0.0 and "unlogged_actions" not in codes(covered)


def test_a_target_function_alone_gets_the_action_support_check(tmp_path):
    from mcrl.ope._loading import load_for_evaluation

    path = tmp_path / "two.jsonl"
    write_two_action_log(path)
    loaded = load_for_evaluation(path, half_on_two, columns={"episode_id": "session"})
    assert loaded.data.step_observations is None
    d = diagnose(loaded.data)
    assert d.support_check == "actions" and d.support_violation_mass == pytest.approx(0.5)
    assert "unlogged_actions" in codes(d) and "varying_behavior_prob" not in codes(d)
