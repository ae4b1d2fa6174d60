"""Streaming off-policy evaluation: the merged statistics of many chunks give the in-memory estimates, t intervals,
diagnostics and clipping reports; the kernels agree with their NumPy twins; the statistics' size does not depend on
the number of chunks; and a Parquet log evaluated with evaluate_log matches the in-memory path.

Agreement with the in-memory path is to 1e-12 relative (the merged sums differ only in the order of additions);
kernels against their twins to 1e-10 (the twins form the weights in linear space).
"""

import json
import math
import tempfile
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hypothesis_strategies

import mcrl
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl._core.stats import t_interval_of_mean as t_interval
from mcrl._core.threads import prefetched
from mcrl.episodes._batch import EpisodeBatch
from mcrl.logs._parquet import write_episodes
from mcrl.ope import _streaming as streaming
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._diagnostics import diagnose
from mcrl.ope._estimators import (
    SHIFT,
    V_START,
    clipping_report,
    dr_corrections,
    dr_corrections_kernel,
    dr_corrections_reference,
    prepare_estimators,
    step_normalisers,
    subset,
)
from mcrl.ope._intervals import evaluate_estimators
from mcrl.ope._loading import iter_evaluation_chunks, load_for_evaluation
from mcrl.ope._stream_kernels import (
    MAX_ABS_RETURN,
    N_CAPPED,
    N_TRUNCATED,
    TERM_COUNT,
    TERM_M2,
    TERM_MEAN,
    TERM_ROWS,
    TERM_SHIFT,
    W2_M2,
    W2_MEAN,
    W2_SUM,
    W_SHIFT,
    W_SUM,
    influence_moments_kernel,
    influence_moments_reference,
    stream_reference,
)
from mcrl.ope._stream_statistics import ChunkColumns, Sums, new_moments
from mcrl.ope._streaming import evaluate_log, evaluate_stream, stream_statistics
from mcrl.policies._tabular import TabularPolicy, uniform_policy
from test_logs import batches, corrupted_table

RTOL = 1e-12
N_STATES, N_ACTIONS = 6, 3
UNBIASED = ("ois", "pdis", "dr")
ALL = ("ois", "wis", "pdis", "wpdis", "dr", "wdr")


def random_logs(seed: int, n_episodes: int, mean_length: float = 5.0, long_episodes=(), log_ratio_scale=1.0,
                target_is_behaviour=False) -> tuple[OffPolicyBatch, np.ndarray]:
    """Episodes with geometric lengths (plus ``long_episodes`` of given lengths, spread through the log), random
    behaviour and target tables (``log_ratio_scale`` sharpens the target), positive rewards, a random Q."""
    g_len, g_steps, g_policy = spawn_generators(seed, 3)
    lengths = g_len.geometric(1.0 / mean_length, n_episodes)
    for k, length in enumerate(long_episodes):
        lengths[(k * 7919) % n_episodes] = length
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    n = int(offsets[-1])
    state, action = g_steps.integers(0, N_STATES, n), g_steps.integers(0, N_ACTIONS, n)
    reward = g_steps.random(n) + 0.5
    behavior = g_policy.dirichlet(np.full(N_ACTIONS, 4.0), N_STATES)
    logits = np.log(behavior) + log_ratio_scale * g_policy.normal(size=(N_STATES, N_ACTIONS)) * 0.3
    target = behavior if target_is_behaviour else np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    terminated = np.zeros(n, bool)
    terminated[offsets[1:] - 1] = True
    truncated = np.zeros(n, bool)
    truncated[offsets[1:][::5] - 1], terminated[offsets[1:][::5] - 1] = True, False
    episodes = EpisodeBatch(offsets, state, action, reward, terminated, truncated, np.log(behavior[state, action]),
                            StateSpace.discrete(N_STATES), N_ACTIONS)
    policy = TabularPolicy(target, np.ones(N_STATES, bool), episodes.state_space, "random")
    return OffPolicyBatch.from_policy(episodes, policy), g_policy.normal(size=(N_STATES, N_ACTIONS))


def chunked(data: OffPolicyBatch, n_chunks: int) -> list[OffPolicyBatch]:
    """``data`` cut into ``n_chunks`` runs of whole episodes of uneven sizes."""
    n = data.episodes.n_episodes
    cuts = np.unique(np.concatenate([[0, n], np.sort(spawn_generators(n_chunks, 1)[0].integers(1, n, n_chunks - 1))]))
    return [subset(data, np.arange(lo, hi)) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]


def even_odd(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.arange(0, n, 2), np.arange(1, n, 2)


def in_memory(data, estimators=ALL, **options):
    """``(values, terms)`` of the in-memory path with the streaming folds (even and odd positions)."""
    prepared = prepare_estimators(data, estimators, split=even_odd(data.episodes.n_episodes), **options)
    return prepared.values(), prepared.terms().by_estimator


# ------------------------------------------------------------------------------------------- point estimates


@pytest.mark.parametrize("n_chunks", [1, 2, 7, 60])
@pytest.mark.parametrize("options", [{}, {"gamma": 0.9}, {"clip": 1.5, "truncate": 4.0}, {"q_model": "given"}])
def test_streamed_point_estimates_equal_the_in_memory_pass(n_chunks, options):
    data, q = random_logs(1, 240)
    options = {**options, "q_model": q} if options.get("q_model") == "given" else options
    values, _ = in_memory(data, **options)
    streamed = evaluate_stream(chunked(data, n_chunks), ALL, **options)
    for name in ALL:
        assert streamed[name].value == pytest.approx(values[name], rel=RTOL), name


def test_on_policy_streams_and_refuses_a_different_target_naming_the_row_of_the_stream():
    data, _ = random_logs(2, 100, target_is_behaviour=True)
    values, _ = in_memory(data, ("on-policy", "wis"))
    streamed = evaluate_stream(chunked(data, 9), ("on-policy", "wis"))
    assert streamed["on-policy"].value == pytest.approx(values["on-policy"], rel=RTOL)
    assert streamed["wis"].value == pytest.approx(values["on-policy"], rel=RTOL)
    other, _ = random_logs(2, 100)
    chunks = chunked(other, 9)
    row = chunks[0].episodes.n_steps + int(np.flatnonzero(np.abs(chunks[1].log_ratio) > 1e-6)[0])
    chunks[0] = chunked(data, 9)[0]  # the first chunk is on-policy, the second is not
    with pytest.raises(McrlInputError, match=f"on-policy estimator needs target == behaviour, but row {row} "):
        evaluate_stream(chunks, ("on-policy",))


def test_episodes_of_10000_steps_with_weights_beyond_float64():
    data, q = random_logs(3, 300, long_episodes=(10_000, 10_000, 7_000), log_ratio_scale=6.0)
    long_log_w = np.cumsum(data.log_ratio[: data.episodes.offsets[1]])  # the first episode is 10,000 steps long
    assert np.abs(long_log_w).max() > 2000  # weights of e^-2000 or e^2000: far outside float64's range
    for options in ({}, {"q_model": q}, {"gamma": 0.999, "truncate": 1e30}):
        values, _ = in_memory(data, **options)
        streamed = evaluate_stream(chunked(data, 25), ALL, **options)
        for name in ALL:
            np.testing.assert_allclose(streamed[name].value, values[name], rtol=RTOL, err_msg=name)
        assert all(math.isfinite(streamed[name].value) for name in ("wis", "wpdis", "wdr"))


# --------------------------------------------------------------------------------------------------- intervals


def test_a_weight_that_passes_e745_and_comes_back_keeps_its_episodes_term_in_the_stream():
    """Episode 0: ``rho = 2`` for K steps then ``1/2`` for K (weight 2^K midway, 1 at the end), reward 7 at the
    end; episode 1 the other way round, reward 1; episode 2: 3 steps of weight 1/2, reward 2. Its pdis terms are
    [7, 1, 1] (by hand): the estimate 3, the standard error sqrt(12 / 3). The stream once kept each episode's sum
    at its largest weight's shift, e^-762 under it, so 7 became 0 and the standard error 1/3."""
    k = 1100
    log_ratio = np.concatenate([np.full(k, math.log(2)), np.full(k, -math.log(2)),
                                np.full(k, -math.log(2)), np.full(k, math.log(2)), [-math.log(2), 0.0, 0.0]])
    reward = np.zeros(len(log_ratio))
    reward[[2 * k - 1, 4 * k - 1, 4 * k + 2]] = 7.0, 1.0, 2.0
    offsets = np.array([0, 2 * k, 4 * k, 4 * k + 3])
    n = len(log_ratio)
    terminated = np.zeros(n, bool)
    terminated[offsets[1:] - 1] = True
    behavior_logp = np.full(n, math.log(0.5))
    episodes = EpisodeBatch(offsets, np.zeros(n, np.int64), np.zeros(n, np.int64), reward, terminated,
                            np.zeros(n, bool), behavior_logp, StateSpace.discrete(1), 2)
    data = OffPolicyBatch(episodes, behavior_logp + log_ratio)
    memory = evaluate_estimators(data, ("pdis",), ci="t")
    for chunks in ([data], chunked(data, 2)):
        streamed = evaluate_stream(chunks, ("pdis",))
        assert streamed["pdis"].value == pytest.approx(3.0, rel=1e-9)
        assert streamed["pdis"].standard_error == pytest.approx(2.0, rel=1e-9)
        assert memory["pdis"].standard_error == pytest.approx(2.0, rel=1e-9)



@pytest.mark.parametrize("options", [{}, {"gamma": 0.8, "clip": 2.0}])
def test_t_intervals_equal_the_in_memory_t_intervals_with_a_given_q(options):
    data, q = random_logs(4, 300)
    memory = evaluate_estimators(data, ALL, ci="t", confidence_level=0.9, q_model=q, **options)
    streamed = evaluate_stream(chunked(data, 13), ALL, confidence_level=0.9, q_model=q, **options)
    for name in ALL:
        assert streamed[name].ci_method == "t"
        assert streamed[name].standard_error == pytest.approx(memory[name].standard_error, rel=1e-10), name
        np.testing.assert_allclose(streamed[name].ci, memory[name].ci, rtol=1e-10, err_msg=name)


def test_t_intervals_with_the_cross_fitted_q_equal_the_in_memory_terms_on_the_same_folds():
    data, _ = random_logs(5, 301)
    _, terms = in_memory(data)
    stats = stream_statistics(chunked(data, 11), ALL)
    assert stats.passes == 3  # Q fit; dr, wdr and wpdis's influence values; wdr's influence values
    assert "the 151 episodes at even positions and on the 150 at odd positions" in stats.q_source
    streamed = stats.estimates(0.95)
    for name in ALL:
        low, high, se = t_interval(terms[name], 0.95)
        assert streamed[name].standard_error == pytest.approx(se, rel=1e-10), name
        np.testing.assert_allclose(streamed[name].ci, (low, high), rtol=1e-10, err_msg=name)


def test_the_wis_standard_error_by_hand():
    # Weights 2, 1, 1 with returns 1, 4, 0: W = 4, wis = 6/4 = 1.5, IF = 3 w (G - 1.5) / 4 = -0.75, 1.875, -1.125;
    # sample variance (0.5625 + 3.515625 + 1.265625) / 2 = 2.671875, se = sqrt(2.671875 / 3).
    episodes = EpisodeBatch([0, 1, 2, 3], [0, 0, 0], [0, 1, 1], [1.0, 4.0, 0.0], [True] * 3, [False] * 3,
                            np.log([0.25, 0.5, 0.5]), StateSpace.discrete(1), 2)
    data = OffPolicyBatch(episodes, np.log([0.5, 0.5, 0.5]))
    estimate = evaluate_stream([subset(data, [0]), subset(data, [1, 2])], ("wis",), confidence_level=0.9)["wis"]
    assert estimate.value == pytest.approx(1.5, rel=1e-15)
    se = math.sqrt(2.671875 / 3)
    assert estimate.standard_error == pytest.approx(se, rel=1e-14)
    assert estimate.ci == pytest.approx((1.5 - 2.919986 * se, 1.5 + 2.919986 * se), rel=1e-6)  # t_{2, 0.95}


def test_moments_stay_in_log_space_when_the_squared_terms_overflow():
    # Adding c to the first log ratio of every episode multiplies every weight w_t by e^c: ois and pdis terms,
    # their means and standard errors scale by e^c. With c = 460 the squares (e^920) overflow float64.
    data, _ = random_logs(6, 200)
    e = data.episodes
    behavior_logp = e.behavior_logp.copy()
    behavior_logp[e.offsets[:-1]] -= 460.0  # a behaviour probability of e^-460 / 4 or so: still a float64
    shifted = OffPolicyBatch(EpisodeBatch(e.offsets, e.state, e.action, e.reward, e.terminated, e.truncated,
                                          behavior_logp, e.state_space, e.n_actions), data.target_logp)
    plain = evaluate_stream(chunked(data, 5), ("ois", "pdis", "wis"))
    big = evaluate_stream(chunked(shifted, 5), ("ois", "pdis", "wis"))
    for name in ("ois", "pdis"):
        assert math.log(big[name].value) - math.log(plain[name].value) == pytest.approx(460.0, rel=1e-13)
        assert math.log(big[name].standard_error) - math.log(plain[name].standard_error) == pytest.approx(
            460.0, rel=1e-13)
    assert big["wis"].value == pytest.approx(plain["wis"].value, rel=RTOL)
    assert big["wis"].standard_error == pytest.approx(plain["wis"].standard_error, rel=1e-10)


def test_without_a_further_pass_wpdis_and_wdr_have_no_interval_and_say_why():
    data, q = random_logs(7, 80)
    stats = stream_statistics(chunked(data, 4), ALL, q_model=q, self_normalised_intervals=False)
    assert stats.passes == 1
    results = stats.estimates()
    for name in ("wpdis", "wdr"):
        assert math.isnan(results[name].standard_error) and all(math.isnan(x) for x in results[name].ci)
        assert any("interval not available in streaming mode" in note for note in results[name].notes)
    assert all(math.isfinite(results[name].standard_error) for name in ("ois", "wis", "pdis", "dr"))


# ------------------------------------------------------------------------------------- merging partial statistics


@pytest.mark.parametrize("options", [{}, {"gamma": 0.9, "clip": 1.3, "truncate": 5.0}])
def test_merged_statistics_of_parts_equal_one_pass_over_the_whole(options):
    data, q = random_logs(21, 400, long_episodes=(70,))
    chunks = chunked(data, 9)
    parts = [chunks[:3], chunks[3:4], chunks[4:]]  # the long episode is in one part only
    whole = stream_statistics(chunks, ALL, q_model=q, **options)
    partial = [stream_statistics(part, ALL, q_model=q, self_normalised_intervals=False, **options) for part in parts]
    merged = partial[0] + partial[1] + partial[2]
    assert (merged.n_episodes, merged.n_steps) == (whole.n_episodes, whole.n_steps)
    assert merged.main.table.shape == whole.main.table.shape
    before = merged.estimates()
    for name in ("wpdis", "wdr"):  # their influence values need the merged normalisers: a further pass per part
        assert math.isnan(before[name].standard_error)
    merged = merged.with_influence_moments(*(merged.influence_moments(part) for part in parts))
    expected, got = whole.estimates(0.9), merged.estimates(0.9)
    for name in ALL:
        assert got[name].value == pytest.approx(expected[name].value, rel=RTOL), name
        assert got[name].standard_error == pytest.approx(expected[name].standard_error, rel=1e-10), name
        np.testing.assert_allclose(got[name].ci, expected[name].ci, rtol=1e-10, err_msg=name)
    d_whole, d_merged = whole.diagnostics(), merged.diagnostics()
    for name, value in vars(d_whole).items():
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(getattr(d_merged, name), value, rtol=1e-12, err_msg=name)
        elif isinstance(value, float):
            assert getattr(d_merged, name) == pytest.approx(value, rel=1e-12, nan_ok=True), name
        elif name not in ("warnings", "weight_quantiles"):
            assert getattr(d_merged, name) == value, name
    assert [w["code"] for w in d_merged.warnings] == [w["code"] for w in d_whole.warnings]


def test_merging_refuses_statistics_that_do_not_add_up():
    data, q = random_logs(22, 60)
    a, b = chunked(data, 2)
    base = stream_statistics([a], ("ois", "wis"))
    for other, what in ((stream_statistics([b], ("ois",)), "estimators"),
                        (stream_statistics([b], ("ois", "wis"), gamma=0.5), "gamma"),
                        (stream_statistics([b], ("ois", "wis"), clip=2.0), "clip")):
        with pytest.raises(McrlInputError, match=what):
            base + other
    fitted = stream_statistics([a], ("dr",))
    with pytest.raises(McrlInputError, match="Q fitted on each part"):
        fitted + stream_statistics([b], ("dr",))
    with pytest.raises(McrlInputError, match="q_model"):
        stream_statistics([a], ("dr",), q_model=q) + stream_statistics([b], ("dr",), q_model=q + 1.0)


# ----------------------------------------------------------------------------------------- diagnostics, memory


def test_streamed_diagnostics_and_clipping_report_equal_the_in_memory_ones():
    data, _ = random_logs(8, 250, long_episodes=(60,))
    stats = stream_statistics(chunked(data, 17), ("ois", "wis"), clip=1.2, truncate=2.0, gamma=0.95)
    streamed, memory = stats.diagnostics(), diagnose(data, clip=1.2, truncate=2.0, gamma=0.95)
    for name, value in vars(memory).items():
        if name == "warnings":
            assert [w["code"] for w in streamed.warnings] == [w["code"] for w in value] != []
            assert [w["value"] for w in streamed.warnings] == pytest.approx([w["value"] for w in value], rel=1e-12)
        elif name == "weight_quantiles":
            assert all(math.isnan(x) for x in streamed.weight_quantiles.values())
        elif isinstance(value, np.ndarray):
            np.testing.assert_allclose(getattr(streamed, name), value, rtol=1e-12, err_msg=name)
        elif isinstance(value, float):
            assert getattr(streamed, name) == pytest.approx(value, rel=1e-12, nan_ok=True), name
        else:
            assert getattr(streamed, name) == value, name
    terms = prepare_estimators(data, ("ois",), clip=1.2, truncate=2.0, gamma=0.95).terms()
    expected = clipping_report(1.2, 2.0, terms.diagnostics, terms.returns, data.episodes.n_steps)
    report = stats.clipping_report()
    assert report.removed_weight_share > 0.01 and report.bias == expected.bias
    for name, value in vars(expected).items():
        assert getattr(report, name) == (pytest.approx(value, rel=1e-12) if isinstance(value, float) else value)


def test_the_statistics_do_not_grow_with_the_number_of_chunks_or_episodes():
    data, q = random_logs(9, 3000, mean_length=3.0, long_episodes=(40,))
    few = stream_statistics(chunked(subset(data, np.arange(300)), 10), ALL)
    many = stream_statistics(chunked(data, 1000), ALL)
    assert many.n_episodes == 10 * few.n_episodes
    assert many.nbytes == few.nbytes
    given = stream_statistics(chunked(data, 1000), ALL, q_model=q)
    assert given.nbytes < many.nbytes  # no second table without a fitted Q
    assert many.main.table.shape == many.dr.table.shape == (40, 8)  # a row per step of the longest episode


def test_a_one_shot_iterator_is_spilled_once_and_the_spill_is_deleted(tmp_path):
    data, _ = random_logs(10, 150)
    chunks = chunked(data, 8)
    from_list = evaluate_stream(chunks, ALL)
    from_generator = evaluate_stream((chunk for chunk in chunks), ALL, spill_dir=tmp_path)
    for name in ALL:
        assert from_generator[name].value == pytest.approx(from_list[name].value, rel=RTOL)
        assert from_generator[name].ci == pytest.approx(from_list[name].ci, rel=RTOL)
    assert any("spill" in note for note in from_generator["wdr"].notes)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(McrlInputError, match="cannot make a folder for the spill"):
        evaluate_stream((chunk for chunk in chunks), ALL, spill_dir=tmp_path / "missing")


def test_chunks_that_change_between_passes_are_refused():
    data, _ = random_logs(11, 60)

    class Shrinking:
        def __init__(self):
            self.calls = 0

        def __iter__(self):
            self.calls += 1
            return iter(chunked(data, 3)[: 4 - self.calls])

    with pytest.raises(McrlInputError, match="the chunks changed between passes: pass 2 saw"):
        evaluate_stream(Shrinking(), ("wis", "dr"))


def test_bad_streams():
    data, _ = random_logs(12, 20)
    with pytest.raises(McrlInputError, match="no episodes to evaluate"):
        evaluate_stream([], ("wis",))
    with pytest.raises(McrlInputError, match="must be an OffPolicyBatch, got EpisodeBatch"):
        evaluate_stream([data.episodes], ("wis",))
    column_target = OffPolicyBatch(data.episodes, data.target_logp)
    with pytest.raises(McrlInputError, match="dr and wdr need the target policy's probabilities"):
        evaluate_stream([column_target], ("dr",))
    with pytest.raises(McrlInputError, match="q_model must have shape"):
        evaluate_stream([data], ("dr",), q_model=np.zeros((2, 2)))
    with pytest.raises(McrlInputError, match="q_model must be a table of numbers"):  # was numpy's ValueError
        evaluate_stream([data], ("dr",), q_model="bogus")


def test_evaluate_log_refuses_a_fitted_q_which_needs_the_logs_in_memory(tmp_path):
    """``q_model="fitted"`` (load_for_evaluation's word for a Q fitted on the logs) reached the estimators as a
    table: numpy's ValueError "could not convert string to float"."""
    from mcrl.ope import evaluate_log

    with pytest.raises(McrlInputError, match="needs the logs in memory.*load_for_evaluation"):
        evaluate_log(tmp_path / "never-read.parquet", lambda observations: observations, q_model="fitted")


# ----------------------------------------------------------------------------------------- kernels and twins


@pytest.mark.parametrize("seed", [13, 14])
def test_the_stream_kernel_agrees_with_its_twin(seed):
    data, q = random_logs(seed, 120, log_ratio_scale=2.0)
    e = data.episodes
    counts = (spawn_generators(seed, 1)[0].random(e.n_episodes) < 0.7).astype(np.float64)
    delta, v_start = dr_corrections(data, q, 0.9)
    args = (data.log_ratio, e.reward, delta, v_start, e.terminated, e.truncated, e.offsets, counts, 0.9,
            math.log(1.3), math.log(1.5), True)
    sums = Sums()
    sums.add(ChunkColumns.of(data), counts, *args[2:6], *args[8:])
    twin = stream_reference(*args, int(e.lengths.max()))
    shift = np.exp(sums.table[:, SHIFT])
    np.testing.assert_allclose(sums.table[:, 1:6] * shift[:, None], twin["table"][:, :5], rtol=1e-10)
    np.testing.assert_allclose(sums.table[:, 6:], twin["table"][:, 5:], rtol=1e-12)
    np.testing.assert_allclose(sums.square_t * shift**2, twin["square_t"], rtol=1e-10)
    assert sums.totals[V_START] == pytest.approx(twin["v_start_sum"], rel=1e-12)
    np.testing.assert_array_equal(sums.length_counts, twin["length_counts"])
    np.testing.assert_allclose(sums.episode_counts, twin["episode_counts"], rtol=1e-12)
    assert sums.episode_counts[N_TRUNCATED] > 0 and sums.episode_counts[N_CAPPED] > 0
    for name in ("on-policy", "ois", "pdis", "dr"):
        row, terms = sums.moments[TERM_ROWS[name]], twin["terms"][name]
        assert row[TERM_COUNT] == counts.sum()
        assert row[TERM_MEAN] * math.exp(row[TERM_SHIFT]) == pytest.approx(terms.mean(), rel=1e-10)
        assert row[TERM_M2] * math.exp(2 * row[TERM_SHIFT]) == pytest.approx(((terms - terms.mean()) ** 2).sum(),
                                                                             rel=1e-10)
    weighted, scale = sums.weighted, math.exp(sums.weighted[W_SHIFT])
    w, w2, mean_w2, m2_w2 = twin["weighted"]
    assert weighted[W_SUM] * scale == pytest.approx(w, rel=1e-10)
    assert weighted[W2_SUM] * scale**2 == pytest.approx(w2, rel=1e-10)
    assert weighted[W2_MEAN] == pytest.approx(mean_w2, rel=1e-10)
    assert weighted[W2_M2] * scale**2 == pytest.approx(m2_w2, rel=1e-10)
    clipped, affected, removed, raw, max_g = twin["clipping"]
    assert sums.clipping[:2].tolist() == [clipped, affected] and 0 < affected < counts.sum()
    assert sums.clipping[3] * math.exp(sums.clipping[2]) == pytest.approx(removed, rel=1e-10)
    assert sums.clipping[5] * math.exp(sums.clipping[4]) == pytest.approx(raw, rel=1e-10)
    assert sums.clipping[MAX_ABS_RETURN] == pytest.approx(max_g, rel=1e-15)


def test_chunks_continue_the_sums_where_the_last_chunk_left_them():
    data, q = random_logs(18, 200, long_episodes=(30,))
    whole, parts = Sums(), Sums()
    for sums, chunks in ((whole, [data]), (parts, chunked(data, 23))):
        for chunk in chunks:
            e = chunk.episodes
            delta, v_start = dr_corrections(chunk, q, 1.0)
            sums.add(ChunkColumns.of(chunk), np.ones(e.n_episodes), delta, v_start, e.terminated, e.truncated, 1.0,
                     math.inf, math.inf, True)
    np.testing.assert_allclose(parts.table, whole.table, rtol=1e-13)
    np.testing.assert_allclose(parts.moments, whole.moments, rtol=1e-13)
    np.testing.assert_allclose(parts.values(), whole.values(), rtol=1e-13)


def test_the_influence_kernel_agrees_with_its_twin():
    data, q = random_logs(15, 90, long_episodes=(25,))
    e = data.episodes
    log_clip, log_cap, gamma = math.log(3.0), math.inf, 0.95
    inputs = prepare_estimators(data, ("wdr",), gamma=gamma, clip=3.0, q_model=q).main
    table, totals = inputs.sums(np.ones(e.n_episodes))
    log_d, theta, beta = (np.empty(len(table)) for _ in range(3))
    step_normalisers(table, log_d, theta, beta)
    delta, v_start = dr_corrections(data, q, gamma)
    include = np.ones(e.n_episodes, bool)
    include[::4] = False
    args = (data.log_ratio, e.reward, delta, v_start, e.offsets, include, gamma, log_clip, log_cap, True, log_d,
            theta, beta, float(e.n_episodes), float(v_start.mean()))
    moments = new_moments()
    influence_moments_kernel(*args, moments)
    twin = influence_moments_reference(*args)
    for name in ("wpdis", "wdr"):
        row = moments[TERM_ROWS[name]]
        assert row[TERM_MEAN] * math.exp(row[TERM_SHIFT]) == pytest.approx(twin[name].mean(), rel=1e-10)
        assert row[TERM_M2] * math.exp(2 * row[TERM_SHIFT]) == pytest.approx(
            ((twin[name] - twin[name].mean()) ** 2).sum(), rel=1e-10)


def test_the_dr_corrections_kernel_gives_the_bits_of_its_twin():
    data, q = random_logs(16, 50)
    for gamma in (1.0, 0.7):
        delta, v_start = dr_corrections_reference(data, q, gamma)
        np.testing.assert_array_equal(dr_corrections(data, q, gamma)[0], delta)  # the in-memory path's kernel
        np.testing.assert_array_equal(dr_corrections(data, q, gamma)[1], v_start)
        v = (data.target_probs * q).sum(axis=1)
        columns = ChunkColumns.of(data)
        kernel_delta, kernel_v_start = columns.corrections(q, v, gamma)
        np.testing.assert_array_equal(kernel_delta, delta)
        np.testing.assert_array_equal(kernel_v_start, v_start)
    assert dr_corrections_kernel.signatures  # the compiled kernel ran


def test_the_dr_corrections_of_two_models_give_each_episode_its_own_model():
    data, q = random_logs(17, 60)
    q_b = q[::-1].copy()
    model = (np.arange(60) % 3 == 0)
    delta, v_start = dr_corrections(data, np.stack([q, q_b]), 0.9, model=model)
    np.testing.assert_array_equal(delta, dr_corrections_reference(data, np.stack([q, q_b]), 0.9, model=model)[0])
    one, other = dr_corrections(data, q, 0.9), dr_corrections(data, q_b, 0.9)
    step_model = np.repeat(model, data.episodes.lengths)
    np.testing.assert_array_equal(delta, np.where(step_model, other[0], one[0]))
    np.testing.assert_array_equal(v_start, np.where(model, other[1], one[1]))


# ------------------------------------------------------------------------------------------------------ files


@pytest.fixture(scope="module")
def logged_file(tmp_path_factory):
    """Random-walk-like logs written with mcrl's writer in small row groups, and their target policy."""
    data, q = random_logs(17, 400, mean_length=6.0)
    path = tmp_path_factory.mktemp("logs") / "logs.parquet"
    write_episodes(data.episodes, path, row_group_size=97)
    policy = TabularPolicy(data.target_probs, np.ones(N_STATES, bool), data.episodes.state_space, "random")
    return path, policy, q


def test_evaluate_log_equals_the_in_memory_path_on_the_same_file(logged_file):
    path, policy, q = logged_file
    assert pq.ParquetFile(path).num_row_groups > 10
    loaded = load_for_evaluation(path, policy).data
    values, terms = in_memory(loaded)
    result = evaluate_log(path, policy, ALL, chunk_rows=64)
    assert (result.n_episodes, result.n_steps, result.n_rows) == (400, loaded.episodes.n_steps, loaded.episodes.n_steps)
    assert result.passes == 3 and result.statistics_nbytes > 0
    for name in ALL:
        assert result.estimates[name].value == pytest.approx(values[name], rel=RTOL), name
        assert result.estimates[name].standard_error == pytest.approx(t_interval(terms[name], 0.95)[2], rel=1e-10)
    memory = evaluate_estimators(loaded, ("ois", "wis", "wpdis", "wdr"), ci="t", q_model=q)
    given = evaluate_log(path, policy, ("ois", "wis", "wpdis", "wdr"), q_model=q, chunk_rows=150)
    for name, estimate in memory.items():
        assert given.estimates[name].value == pytest.approx(estimate.value, rel=RTOL)
        np.testing.assert_allclose(given.estimates[name].ci, estimate.ci, rtol=1e-10)
    assert given.diagnostics.ess == pytest.approx(diagnose(loaded).ess, rel=RTOL)
    report = given.to_dict()
    assert report["n_steps"] == loaded.episodes.n_steps and set(report["estimates"]) == set(memory)


def test_an_error_of_the_estimators_mid_file_stops_the_reader(tmp_path, logged_file):
    path, policy, _ = logged_file
    quarantine = tmp_path / "quarantine.parquet"
    before = threading.active_count()
    with pytest.raises(McrlInputError, match="on-policy estimator needs target == behaviour"):
        evaluate_log(path, policy, ("on-policy",), chunk_rows=64, on_bad_episode="skip", quarantine_path=quarantine)
    assert threading.active_count() == before and not quarantine.exists()


def test_evaluate_log_sets_bad_episodes_aside_and_counts_them(tmp_path, logged_file):
    path, policy, _ = logged_file
    table = pq.read_table(path)
    reward = table.column("reward").to_numpy().copy()
    reward[[10, 11]], reward[500] = np.nan, 1e300  # episodes holding rows 10, 11 and 500 (a reward too large)
    bad = tmp_path / "bad.parquet"
    broken = table.set_column(table.schema.get_field_index("reward"), "reward", pa.chunked_array([reward]))
    pq.write_table(broken.replace_schema_metadata(table.schema.metadata), bad)
    episode = table.column("episode_id").to_numpy()
    set_aside = np.unique(episode[[10, 11, 500]])
    with pytest.raises(McrlInputError, match="reward nan is not finite"):
        evaluate_log(bad, policy, ("wis",))
    quarantine = tmp_path / "quarantine.parquet"
    result = evaluate_log(bad, policy, ("wis", "dr"), on_bad_episode="skip", quarantine_path=quarantine,
                          chunk_rows=100)
    assert result.skipped.n_episodes == len(set_aside) and result.n_episodes == 400 - len(set_aside)
    assert sorted(pq.read_table(quarantine).column("episode_id").to_numpy().tolist()) == \
        sorted(episode[np.isin(episode, set_aside)].tolist())
    kept = load_for_evaluation(bad, policy, on_bad_episode="skip", quarantine_path=tmp_path / "q2.parquet").data
    values, _ = in_memory(kept, ("wis", "dr"))
    assert result.estimates["wis"].value == pytest.approx(values["wis"], rel=RTOL)
    assert result.estimates["dr"].value == pytest.approx(values["dr"], rel=RTOL)


def test_evaluate_log_of_simulated_blackjack_agrees_with_the_exact_value(tmp_path):
    # Example 5.4's target (stick on 20 or 21) under the uniform behaviour, from every start: 40,000 episodes.
    env = mcrl.make("Blackjack-v1")
    space = env.state_space
    behavior = uniform_policy(space, 2)
    sticks = np.array([1 if space.to_json(s)[0] < 20 else 0 for s in range(space.n)])
    target = mcrl.TabularPolicy(np.eye(2)[sticks], np.ones(space.n, bool), space, "stick20")
    path = write_episodes(mcrl.simulate(env, behavior, 40_000, seed=7), tmp_path / "blackjack.parquet")
    result = evaluate_log(path, target, ("ois", "wis"), chunk_rows=10_000)
    truth = mcrl.evaluate_policy(env.model, target).start_value
    for name in ("ois", "wis"):
        estimate = result.estimates[name]
        assert abs(estimate.value - truth) < 4 * estimate.standard_error, name
    assert result.diagnostics.n_episodes == 40_000


def separate_kernels(path, policy, estimators, **options):
    """The statistics of the chunks of the reader through the separate kernels (scan, then ``stream_kernel`` and
    ``behavior_pairs_kernel``): what ``evaluate_log`` computed before the fused first pass."""
    reader_options = {key: options.pop(key) for key in ("on_bad_episode", "quarantine_path", "chunk_rows",
                                                         "state_space", "n_actions") if key in options}
    chunks = iter_evaluation_chunks(path, policy, **reader_options)
    return stream_statistics(prefetched(chunks), estimators, spill_dir=tempfile.gettempdir(), **options)


def same_results(fused, separate, estimators, exact=True):
    """The estimates, intervals, diagnostics and clipping notes of ``evaluate_log`` and of
    :func:`separate_kernels`: the same bits (``exact``), else to 1e-12."""
    estimates = separate.estimates()
    for name in estimators:
        a, b = fused.estimates[name], estimates[name]
        if exact:
            assert (a.value, a.standard_error, a.ci) == (b.value, b.standard_error, b.ci), name
            assert a.notes == b.notes, name
        else:
            assert a.value == pytest.approx(b.value, rel=RTOL), name
            np.testing.assert_allclose(a.ci, b.ci, rtol=1e-10)
    a, b = fused.diagnostics.to_dict(), separate.diagnostics().to_dict()
    if exact:
        assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    assert a["warnings"] == b["warnings"]
    assert (fused.n_episodes, fused.n_steps, fused.passes) == (separate.n_episodes, separate.n_steps, separate.passes)


@pytest.fixture(scope="module")
def long_file(tmp_path_factory):
    """Logs with episodes of 1 to 400 steps (the per-step rows grow mid-stream) and weights up to about e^20."""
    data, q = random_logs(29, 300, mean_length=4.0, long_episodes=(40, 150, 400), log_ratio_scale=3.0)
    path = tmp_path_factory.mktemp("long") / "logs.parquet"
    write_episodes(data.episodes, path, row_group_size=211)
    policy = TabularPolicy(data.target_probs, np.ones(N_STATES, bool), data.episodes.state_space, "random")
    return path, policy, q


@pytest.mark.parametrize("estimators", [("ois", "wis", "pdis"), ("wis",)])
@pytest.mark.parametrize("options", [{}, {"gamma": 0.9}, {"clip": 1.5, "truncate": 4.0}])
def test_the_fused_first_pass_gives_the_bits_of_the_separate_kernels(long_file, monkeypatch, estimators, options):
    path, policy, _ = long_file
    rows = []
    kernel = streaming.scan_stream_kernel

    def counted(*args):
        rows.append(len(args[0]))
        return kernel(*args)

    monkeypatch.setattr(streaming, "scan_stream_kernel", counted)
    fused = evaluate_log(path, policy, estimators, chunk_rows=100, **options)
    assert sum(rows) == fused.n_steps  # every block went through the fused kernel, once
    same_results(fused, separate_kernels(path, policy, estimators, chunk_rows=100, **options), estimators)


def test_the_fused_first_pass_hands_bad_blocks_to_the_numpy_checks_with_the_statistics_untouched(tmp_path,
                                                                                                 long_file):
    path, policy, _ = long_file
    table = pq.read_table(path)
    reward, t = table.column("reward").to_numpy().copy(), table.column("t").to_numpy().copy()
    reward[[5, 900]], t[[1500]] = np.nan, 7  # a bad value in two blocks, a gap in t in a third
    bad = tmp_path / "bad.parquet"
    table = table.set_column(table.schema.get_field_index("reward"), "reward", pa.chunked_array([reward]))
    table = table.set_column(table.schema.get_field_index("t"), "t", pa.chunked_array([t]))
    pq.write_table(table, bad, row_group_size=211)
    with pytest.raises(McrlInputError, match="row 5: reward nan is not finite"):
        evaluate_log(bad, policy, ("wis",), chunk_rows=100)
    for estimators in (("ois", "wis", "pdis"), ALL):
        options = {"on_bad_episode": "skip", "chunk_rows": 100}
        fused = evaluate_log(bad, policy, estimators, quarantine_path=tmp_path / "q1.parquet", **options)
        separate = separate_kernels(bad, policy, estimators, quarantine_path=tmp_path / "q2.parquet", **options)
        assert fused.skipped.n_episodes == 3
        same_results(fused, separate, estimators)
        set_aside = [pq.read_table(tmp_path / name) for name in ("q1.parquet", "q2.parquet")]
        assert set_aside[0].drop_columns(["reward"]).equals(set_aside[1].drop_columns(["reward"]))
        np.testing.assert_array_equal(*(table.column("reward").to_numpy() for table in set_aside))  # NaN == NaN


@pytest.mark.parametrize("dropped", ["behavior_prob", "behavior_logp"])
def test_the_fused_first_pass_with_one_behaviour_column(tmp_path, long_file, dropped):
    path, policy, _ = long_file
    one = tmp_path / "one.parquet"
    pq.write_table(pq.read_table(path).drop_columns([dropped]), one, row_group_size=211)
    estimators = ("ois", "wis", "pdis")
    fused = evaluate_log(one, policy, estimators, chunk_rows=100)
    # log(behavior_prob) is numba's log in the fused kernel and NumPy's in the separate path: equal to rounding.
    same_results(fused, separate_kernels(one, policy, estimators, chunk_rows=100), estimators,
                 exact=dropped == "behavior_prob")


def test_where_the_fused_first_pass_does_not_apply_evaluate_log_takes_the_chunks(long_file, monkeypatch):
    path, policy, q = long_file
    calls = []
    monkeypatch.setattr(streaming, "scan_stream_kernel", lambda *args: calls.append(1))
    given_q = evaluate_log(path, policy, ("wis", "dr"), q_model=q, chunk_rows=100)  # dr's corrections need S_{t+1}
    more_passes = evaluate_log(path, policy, ALL, chunk_rows=100)  # the spill and the Q fit: separate kernels
    monkeypatch.undo()
    assert calls == []
    same_results(given_q, separate_kernels(path, policy, ("wis", "dr"), q_model=q, chunk_rows=100), ("wis", "dr"))
    same_results(more_passes, separate_kernels(path, policy, ALL, chunk_rows=100), ALL)


def test_an_abandoned_fused_reader_stops_its_worker(long_file):
    path, policy, _ = long_file
    before = threading.active_count()
    reader = iter_evaluation_chunks(path, policy, chunk_rows=50)
    stats = streaming.StreamStatistics(("wis",), 1.0, None, None, np.inf, np.inf, streaming.PairSums(math.log(0.01)))
    scan = streaming.fused_scan(reader, stats, one_pass=True)
    chunks = reader.fused_chunks(scan)
    done = threading.Event()

    def abandon():
        assert next(chunks).n_episodes > 0
        chunks.close()
        done.set()

    worker = threading.Thread(target=abandon, daemon=True)
    worker.start()
    worker.join(timeout=30)
    assert done.is_set(), "closing the fused reader hung"
    assert threading.active_count() == before


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(batch=batches(), data=hypothesis_strategies.data(), row_group_size=hypothesis_strategies.integers(1, 7),
       chunk_rows=hypothesis_strategies.integers(1, 9))
def test_on_corrupted_logs_the_fused_first_pass_gives_the_errors_and_results_of_the_separate_kernels(
        batch, data, row_group_size, chunk_rows):
    table = corrupted_table(batch, data)
    gen = spawn_generators(data.draw(hypothesis_strategies.integers(0, 2**32 - 1)), 1)[0]
    space, n_actions = batch.state_space, batch.n_actions
    policy = TabularPolicy(gen.dirichlet(np.ones(n_actions), space.n), gen.random(space.n) < 0.95, space, "random")
    estimators = ("ois", "wis", "pdis")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "log.parquet"
        pq.write_table(table, path, row_group_size=row_group_size)
        for skip in (False, True):
            options = {"chunk_rows": chunk_rows, "state_space": space, "n_actions": n_actions}
            if skip:
                options["on_bad_episode"] = "skip"
            outcomes = []
            for run in ("fused", "separate"):
                if skip:
                    options["quarantine_path"] = Path(folder) / f"{run}.parquet"
                try:
                    outcomes.append(evaluate_log(path, policy, estimators, **options) if run == "fused" else
                                    separate_kernels(path, policy, estimators, **options))
                except streaming.EmptyStream:  # evaluate_log says so in its own words
                    outcomes.append("no episode is left to evaluate")
                except McrlInputError as error:
                    outcomes.append(str(error))
            fused, separate = outcomes
            if isinstance(separate, str):
                assert fused == separate or (separate == "no episode is left to evaluate" and separate in fused)
            else:
                assert not isinstance(fused, str), fused
                same_results(fused, separate, estimators)


def test_prefetching_keeps_the_order_raises_the_readers_errors_and_stops_when_left():
    assert list(prefetched(iter(range(50)))) == list(range(50))

    def failing():
        yield 1
        raise McrlInputError("logs.parquet: row 7: broken")

    with pytest.raises(McrlInputError, match="row 7: broken"):
        list(prefetched(failing()))
    before, reads = threading.active_count(), []

    def endless():
        while True:
            reads.append(len(reads))
            yield reads[-1]

    ahead = prefetched(endless())
    assert next(ahead) == 0
    ahead.close()
    assert threading.active_count() == before and len(reads) <= 3


ABANDONED_IN_A_CYCLE = """
import faulthandler, gc, sys, time
from mcrl._core.threads import prefetched, read_ahead, thread_pool

def items(collect_at):
    for i in range(10):
        if i == collect_at:
            time.sleep(0.3)   # the consumer has abandoned the iteration by now
            gc.collect()      # the cyclic collector runs on the pool's worker, as it may at any allocation
        yield i

def abandoned(iteration, steps):
    for _ in range(steps):
        next(iteration)
    cycle = [iteration]
    cycle.append(cycle)   # only the cyclic collector can free it

gc.disable()
if sys.argv[1] == "prefetched":  # the reader thread waits for an item the pool's worker would close it on
    abandoned(prefetched(read_ahead(items(3), thread_pool(1))), 1)
else:  # the pool's worker closes the read-ahead whose item it is taking
    abandoned(read_ahead(items(2), thread_pool(1)), 2)
faulthandler.dump_traceback_later(30, exit=True)  # a deadlock exits 1 with every thread's stack
time.sleep(1)
print(thread_pool(1).submit(lambda: "the pool is free").result())
"""


@pytest.mark.parametrize("reader", ["prefetched", "read_ahead"])
def test_an_iteration_abandoned_in_a_cycle_never_deadlocks_the_reading_pool(reader):
    """The suite once hung in test_logs' property tests: a reader abandoned mid-file in a reference cycle, closed
    by the garbage collector on the pool worker, waited for that worker (tests/test_ope_streaming.py)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", ABANDONED_IN_A_CYCLE, reader], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "the pool is free", done.stderr[-2000:]


def test_the_streaming_api_is_exported_from_mcrl_and_mcrl_ope():
    import mcrl.ope
    from mcrl.ope import _streaming

    for name in ("evaluate_log", "evaluate_stream", "stream_statistics", "LogEvaluation", "StreamStatistics"):
        assert name in mcrl.__all__ and name in mcrl.ope.__all__, name
        assert getattr(mcrl, name) is getattr(mcrl.ope, name) is getattr(_streaming, name), name
