"""Monte Carlo values of learned agents (policies given as code) in Gymnasium envs, through the vector API.

Ground truths: an independent loop over ``gymnasium.make`` written here, one env and one episode at a time; and the
exact value of the uniform policy on FrozenLake from mcrl's dynamic programming on the env's own ``P`` table.
"""

from __future__ import annotations

import json
import math

import gymnasium
import numpy as np
import pytest
import scipy.stats

from conftest import read_terminal, run_mcrl
from mcrl._core.errors import McrlInputError
from mcrl.prediction._agents import audit_critic, evaluate_agent

WEAK = np.array([[0.0, 0.0, -1.0, -0.3], [0.0, 0.0, 1.0, 0.3]])
"""Logits of a CartPole policy that balances for about 40 steps: short episodes, so the reference loop is quick."""

AGENT = '''
import numpy as np

WEAK = np.array({weak})


def policy(obs):
    z = obs @ WEAK.T
    p = np.exp(z - z.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def greedy(obs):
    return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)


def wrong_shape(obs):
    return np.full((len(obs), 3), 1 / 3)


def nan(obs):
    return np.full((len(obs), 2), np.nan)


def raises(obs):
    raise RuntimeError("the model server is down")


def bad_action(obs):
    return np.full(len(obs), 2)


def critic(obs):
    return 100.0 + 10.0 * obs[:, 0]


def critic_wrong_shape(obs):
    return np.zeros((len(obs), 5))


def critic_nan(obs):
    return np.full(len(obs), np.nan)


def critic_raises(obs):
    raise KeyError("weights")
'''


def weak_policy(obs: np.ndarray) -> np.ndarray:
    z = obs @ WEAK.T
    p = np.exp(z - z.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def reference_returns(n_episodes: int, seed: int) -> np.ndarray:
    """CartPole-v1 returns of the weak policy, one ``gymnasium.make`` env, one step at a time."""
    env = gymnasium.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    returns = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed * 100_003 + episode)
        total, done = 0.0, False
        while not done:
            probs = weak_policy(np.asarray(obs, dtype=np.float64)[None, :])[0]
            obs, reward, terminated, truncated, _ = env.step(int(rng.random() >= probs[0]))
            total += reward
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.array(returns)


def test_the_start_value_agrees_with_an_independent_gymnasium_loop():
    result = evaluate_agent("CartPole-v1", weak_policy, 3000, seed=3)
    reference = reference_returns(1000, seed=4)
    reference_se = reference.std(ddof=1) / math.sqrt(len(reference))
    combined = math.hypot(result.standard_error, reference_se)
    assert abs(result.value - reference.mean()) < 4 * combined
    per_episode = result.standard_error * math.sqrt(3000)
    assert 1 / 1.5 < per_episode / (reference_se * math.sqrt(1000)) < 1.5  # the same spread of returns
    low, high = result.confidence_interval()
    assert low < result.value < high
    assert result.episodes.n_steps == int(result.episodes.returns.sum())  # CartPole: reward 1 per step


def test_the_uniform_policy_on_frozenlake_has_its_exact_value():
    import mcrl
    from mcrl.exact._solvers import evaluate_policy

    env = mcrl.make("FrozenLake-v1")
    exact = evaluate_policy(env.model, mcrl.uniform_policy(env.state_space, env.n_actions)).start_value
    result = evaluate_agent("FrozenLake-v1", lambda obs: np.full((len(obs), 4), 0.25), 10_000, seed=1, n_envs=16,
                            options={"max_episode_steps": 100_000})
    assert abs(result.value - exact) < 4 * result.standard_error
    assert len(result.episodes.returns) == 10_000


def test_the_same_seed_gives_the_same_episodes_and_a_deterministic_policy_runs():
    a = evaluate_agent("CartPole-v1", weak_policy, 200, seed=9)
    b = evaluate_agent("CartPole-v1", weak_policy, 200, seed=9)
    np.testing.assert_array_equal(a.episodes.returns, b.episodes.returns)
    greedy = evaluate_agent("CartPole-v1", lambda obs: (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64), 20)
    assert greedy.value == 500.0 and greedy.episodes.truncated.all() and greedy.notes


def test_predict_takes_a_policy_file(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    status, stdout, stderr = run_mcrl("predict", "CartPole-v1", "--policy", f"{tmp_path / 'agent.py'}:policy",
                                      "--episodes", 500, "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    assert document["n_episodes"] == 500 and document["start_value"]["ci"][0] < document["start_value"]["value"]
    assert set(document["returns"]["quantiles"]) == {"0.05", "0.25", "0.5", "0.75", "0.95"}


def test_predict_takes_the_confidence_level_of_the_start_values_interval(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    spec = f"{tmp_path / 'agent.py'}:policy"
    widths = {}
    for level in (0.8, 0.99):
        status, stdout, stderr = run_mcrl("predict", "CartPole-v1", "--policy", spec, "--episodes", 300,
                                          "--confidence", level, "--json")
        assert status == 0, stderr
        value = json.loads(stdout)["start_value"]
        assert value["confidence_level"] == level
        widths[level] = (value["ci"][1] - value["ci"][0]) / value["standard_error"]
    assert widths[0.8] == pytest.approx(2 * scipy.stats.t.ppf(0.9, 299), rel=1e-9)  # the same episodes, seed 0
    assert widths[0.99] == pytest.approx(2 * scipy.stats.t.ppf(0.995, 299), rel=1e-9)


def test_predict_refuses_the_approximate_methods_options_without_one(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    spec = f"{tmp_path / 'agent.py'}:policy"
    status, stdout, stderr = run_mcrl("predict", "CartPole-v1", "--policy", spec, "--ridge", "1", "--json")
    assert (status, stdout) == (2, "") and stderr == (
        f"error: --ridge does not apply with the start value of a policy given as code or ONNX ({spec}) without "
        "--method least-squares, gradient-mc, td or n-step-td: it is the penalty of --method least-squares\n")


@pytest.mark.parametrize("function, message", [
    ("wrong_shape", "returned an array of shape (64, 3) for 64 observations at step 0; expected [64, 2] "
                    "probabilities or [64] actions"),
    ("nan", "at step 0 (sub-env 0): the probabilities [nan, nan] are not finite"),
    ("raises", "raised RuntimeError: the model server is down (at step 0, called on the observations of 64 "
               "sub-envs together)"),
    ("bad_action", "returned action 2 at step 0 (sub-env 0); actions are integers in [0, 1]"),
    ("missing", "has no function 'missing'"),
])
def test_a_bad_policy_is_one_line(tmp_path, function, message):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    spec = f"{tmp_path / 'agent.py'}:{function}"
    status, stdout, stderr = run_mcrl("predict", "CartPole-v1", "--policy", spec, "--episodes", 100)
    assert status == 2 and stdout == "" and "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: policy {spec}") and message in lines[0], stderr


def test_table_options_are_refused_for_a_policy_given_as_code(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    status, _, stderr = run_mcrl("predict", "CartPole-v1", "--policy", f"{tmp_path / 'agent.py'}:policy",
                                 "--target", "q")
    assert status == 2 and stderr.startswith("error: --target q is not available with a policy given as code")


# ----------------------------------------------------------------------------------------------- the audit


def linear_critic(obs: np.ndarray) -> np.ndarray:
    return 20.0 + 10.0 * obs[:, 0]


def reference_pooled_bias(n_episodes: int, seed: int) -> tuple[float, float]:
    """``sum (C(S_t) - G_t) / sum n_i`` and its episode-clustered standard error, from one ``gymnasium.make``
    env, one step at a time (gamma = 1)."""
    env = gymnasium.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    sums, steps = [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed * 100_003 + episode)
        values, rewards, done = [], [], False
        while not done:
            observation = np.asarray(obs, dtype=np.float64)[None, :]
            values.append(linear_critic(observation)[0])
            obs, reward, terminated, truncated, _ = env.step(int(rng.random() >= weak_policy(observation)[0, 0]))
            rewards.append(reward)
            done = terminated or truncated
        g = np.cumsum(rewards[::-1])[::-1]
        sums.append(float(np.sum(np.array(values) - g)))
        steps.append(len(rewards))
    env.close()
    sums, steps = np.array(sums), np.array(steps, float)
    bias = sums.sum() / steps.sum()
    se = np.sqrt(((sums - bias * steps) ** 2).sum() / (n_episodes * (n_episodes - 1))) / steps.mean()
    return bias, se


def test_the_pooled_bias_agrees_with_an_independent_gymnasium_loop():
    audit = audit_critic("CartPole-v1", weak_policy, linear_critic, 3000, seed=5)
    bias, se = reference_pooled_bias(1000, seed=6)
    assert abs(audit.bias.value - bias) < 4 * math.hypot(audit.bias.standard_error, se)
    assert 1 / 1.5 < audit.bias.standard_error * math.sqrt(3000) / (se * math.sqrt(1000)) < 1.5
    assert audit.bias.n == audit.evaluation.episodes.n_steps


@pytest.fixture(scope="module")
def frozenlake_values():
    import mcrl
    from mcrl.exact._solvers import evaluate_policy

    env = mcrl.make("FrozenLake-v1")
    return evaluate_policy(env.model, mcrl.uniform_policy(env.state_space, env.n_actions))


NO_TIME_LIMIT = {"max_episode_steps": 100_000}
"""The exact values are those of the task without FrozenLake's limit of 100 steps: truncated episodes' returns
stop at the cut and would bias every comparison with them upwards (C - G > 0)."""


def uniform4(obs):
    return np.full((len(obs), 4), 0.25)


@pytest.mark.parametrize("offset", [0.0, 0.1])
def test_a_critic_with_a_known_bias_is_found(frozenlake_values, offset):
    v = frozenlake_values.v

    def critic(obs):
        return v[obs[:, 0].astype(int)] + offset

    audit = audit_critic("FrozenLake-v1", uniform4, critic, 10_000, seed=2, n_envs=16, options=NO_TIME_LIMIT)
    assert abs(audit.bias.value - offset) < 4 * audit.bias.standard_error  # 4 standard errors, a fixed seed
    assert abs(audit.start_bias.value - offset) < 4 * audit.start_bias.standard_error
    if offset:
        assert audit.verdict == "overestimates"


def test_an_action_value_critic_is_read_at_the_action_taken(frozenlake_values):
    q = frozenlake_values.q

    def critic(obs):
        return q[obs[:, 0].astype(int)] - 0.05

    audit = audit_critic("FrozenLake-v1", uniform4, critic, 10_000, critic_kind="q", seed=3, n_envs=16,
                         options=NO_TIME_LIMIT)
    assert abs(audit.bias.value + 0.05) < 4 * audit.bias.standard_error and audit.verdict == "underestimates"


def test_truncated_tails_can_be_left_out():
    always_up = lambda obs: (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)  # noqa: E731 (500 steps each)
    full = audit_critic("CartPole-v1", always_up, lambda obs: np.zeros(len(obs)), 8)
    cut = audit_critic("CartPole-v1", always_up, lambda obs: np.zeros(len(obs)), 8, exclude_truncated_tail=100)
    assert full.truncated_steps == 8 * 500 and cut.truncated_steps == 8 * 400
    assert full.bias.value == pytest.approx(-250.5) and cut.bias.value == pytest.approx(-300.5)  # G_t = 500 - t
    with pytest.raises(McrlInputError, match="exclude_truncated_tail .* 500 leaves no step to audit: all 8 episodes"):
        audit_critic("CartPole-v1", always_up, lambda obs: np.zeros(len(obs)), 8, exclude_truncated_tail=500)


def test_audit_exits_1_beyond_max_bias_and_2_for_a_bad_critic(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    agent = tmp_path / "agent.py"
    common = ("audit", "CartPole-v1", "--policy", f"{agent}:policy", "--episodes", 300)
    status, stdout, stderr = run_mcrl(*common, "--critic", f"{agent}:critic", "--max-bias", 0.5, "--json")
    document = json.loads(stdout)
    assert status == 1 and not document["max_bias"]["within"] and document["verdict"] == "overestimates"
    status, _, stderr = run_mcrl(*common, "--critic", f"{agent}:critic", "--max-bias", 1000)
    assert status == 0, stderr
    low, high = document["bias"]["ci"]  # a threshold the interval straddles: not shown within it, so it fails
    status, _, stderr = run_mcrl(*common, "--critic", f"{agent}:critic", "--max-bias", (low + high) / 2)
    assert status == 1 and f"is not within +/- {(low + high) / 2:g}: exit status 1" in stderr, stderr
    for name, message in (("critic_wrong_shape", "returned an array of shape (64, 5) for 64 observations at step "
                                                 "0; expected [64] (state values)"),
                          ("critic_nan", "returned nan at step 0 (sub-env 0): values must be finite"),
                          ("critic_raises", "raised KeyError: 'weights' (at step 0, called on the observations of "
                                            "64 sub-envs together)")):
        status, stdout, stderr = run_mcrl(*common, "--critic", f"{agent}:{name}")
        lines = stderr.strip().splitlines()
        assert status == 2 and stdout == "" and len(lines) == 1, stderr
        assert lines[0].startswith(f"error: critic {agent}:{name}") and message in lines[0], stderr


# ------------------------------------------------------------------------------------ stopping at a precision


def bernoulli_rounds(p: float):
    """A round of ``size`` returns of FrozenLake's uniform policy (a return is 1 at the goal, else 0: Bernoulli)."""
    from types import SimpleNamespace

    return lambda size, seed: SimpleNamespace(returns=(np.random.default_rng(seed).random(size) < p).astype(float))


def test_stopping_on_the_confidence_sequence_keeps_its_coverage(frozenlake_values):
    from mcrl.prediction._agents import sequential_rounds

    p = frozenlake_values.start_value
    covered, sizes = [], []
    for rep in range(400):
        parts, half = sequential_rounds(bernoulli_rounds(p), 100_000, 0.007, 0.95, rep)
        returns = np.concatenate([part.returns for part in parts])
        covered.append(abs(returns.mean() - p) <= half)
        sizes.append(len(returns))
    assert np.mean(covered) >= 0.95 - 0.015  # measured 98-99.6%: conservative, never below nominal
    assert len(set(sizes)) > 1  # the runs stopped at different sizes: the stopping rule was exercised


def test_predict_stops_at_the_precision_asked(frozenlake_values):
    result = evaluate_agent("FrozenLake-v1", uniform4, 20_000, seed=4, n_envs=16, precision=0.01,
                            options=NO_TIME_LIMIT)
    low, high = result.interval
    assert (high - low) / 2 <= 0.01 and result.interval_method == "confidence-sequence"
    assert len(result.episodes.returns) % 1000 == 0 and low < frozenlake_values.start_value < high
    assert "stopped after" in result.notes[0]


def test_the_two_stage_rule_covers_near_nominal_with_fewer_episodes(frozenlake_values):
    from mcrl._core.stats import t_quantile
    from mcrl.prediction._agents import sequential_rounds, two_stage_rounds

    p = frozenlake_values.start_value
    covered, sizes, sequence_sizes = [], [], []
    for rep in range(2000):  # the coverage's binomial SE: 0.5 points
        first, parts, half = two_stage_rounds(bernoulli_rounds(p), 100_000, 0.007, 0.95, rep)
        returns = np.concatenate([part.returns for part in parts])
        assert half == 0.007 and len(first.returns) == 1000
        covered.append(abs(returns.mean() - p) <= half)
        sizes.append(len(first.returns) + len(returns))
        if rep < 200:
            sequence_sizes.append(sum(len(part.returns) for part in sequential_rounds(
                bernoulli_rounds(p), 100_000, 0.007, 0.95, rep)[0]))
    assert abs(np.mean(covered) - 0.95) <= 0.015  # measured 94.0% (the confidence sequence: 98-99.6%)
    assert np.mean(sizes) < 0.8 * np.mean(sequence_sizes)
    # the second stage's size follows the first round's standard deviation: (t s_1 / EPS)^2
    first, parts, _ = two_stage_rounds(bernoulli_rounds(p), 100_000, 0.007, 0.95, 3)
    s_1 = np.std(first.returns, ddof=1)
    assert sum(len(part.returns) for part in parts) == math.ceil((float(t_quantile(0.95, 999)) * s_1 / 0.007) ** 2)


def test_the_two_stage_rule_stops_short_at_the_episodes_allowed(frozenlake_values):
    result = evaluate_agent("FrozenLake-v1", uniform4, 1500, seed=4, n_envs=16, precision=0.001,
                            precision_rule="two-stage", options=NO_TIME_LIMIT)
    low, high = result.interval
    assert result.interval_method == "two-stage" and len(result.episodes.returns) == 500
    assert (high - low) / 2 > 0.001 and "stopped it short" in result.notes[0]
    done = evaluate_agent("FrozenLake-v1", uniform4, 20_000, seed=4, n_envs=16, precision=0.01,
                          precision_rule="two-stage", options=NO_TIME_LIMIT)
    assert done.interval[1] - done.interval[0] == pytest.approx(0.02)
    assert "the first 1,000 episodes sized the run" in done.notes[0]
    with pytest.raises(McrlInputError, match="precision rule must be one of confidence-sequence, two-stage"):
        evaluate_agent("FrozenLake-v1", uniform4, 2000, precision=0.01, precision_rule="stein")


def test_predict_takes_the_precision_rule(tmp_path):
    (tmp_path / "agent.py").write_text("import numpy as np\n\n\ndef uniform4(obs):\n"
                                       "    return np.full((len(obs), 4), 0.25)\n")
    spec = f"{tmp_path / 'agent.py'}:uniform4"
    status, stdout, stderr = run_mcrl("predict", "FrozenLake-v1", "--policy", spec, "--episodes", 20000,
                                      "--precision", 0.01, "--precision-rule", "two-stage", "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    low, high = document["start_value"]["ci"]
    assert high - low == pytest.approx(0.02) and document["start_value"]["ci_method"] == "two-stage"
    status, _, stderr = run_mcrl("predict", "FrozenLake-v1", "--policy", spec, "--precision-rule", "two-stage")
    assert status == 2 and stderr == "error: --precision-rule applies with --precision\n"


def test_the_episodes_are_the_same_on_an_executor(tmp_path):
    from mcrl._core.executors import LocalExecutor
    from mcrl.policies._functions import load_function

    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    policy = load_function(f"{tmp_path / 'agent.py'}:policy", role="policy")
    here = evaluate_agent("CartPole-v1", policy, 2500, seed=8)
    with LocalExecutor(2) as executor:
        import time

        start = time.perf_counter()
        there = evaluate_agent("CartPole-v1", policy, 2500, seed=8, executor=executor)
        wall = time.perf_counter() - start
    assert there.episodes.seconds <= wall  # the wall time of the blocks, not the sum of the workers' (was 2x)
    np.testing.assert_array_equal(here.episodes.returns, there.episodes.returns)
    np.testing.assert_array_equal(here.episodes.lengths, there.episodes.lengths)
    with pytest.raises(McrlInputError, match="give it as FILE.py:FUNCTION"):
        evaluate_agent("CartPole-v1", weak_policy, 10, executor=LocalExecutor(2))


def test_audit_writes_its_figures(tmp_path, frozenlake_values):
    from mcrl.plots._agents import write_audit_figures

    v = frozenlake_values.v
    audit = audit_critic("FrozenLake-v1", uniform4, lambda obs: v[obs[:, 0].astype(int)] + 0.1, 2000, seed=1,
                         n_envs=16, options=NO_TIME_LIMIT)
    paths = write_audit_figures(audit, tmp_path / "figures")
    assert [path.name for path in paths] == ["critic_calibration.png", "critic_bias_by_step.png"]
    assert all(path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000 for path in paths)


def test_an_onnx_policy_rolls_out_as_its_numpy_twin(tmp_path):
    pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from mcrl.policies._functions import load_function

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["z"]), helper.make_node("Softmax", ["z"], ["probs"], axis=1)],
        "policy", [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, [None, 4])],
        [helper.make_tensor_value_info("probs", TensorProto.DOUBLE, [None, 2])],
        [numpy_helper.from_array(WEAK.T.copy(), "w")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "policy.onnx")
    from_onnx = evaluate_agent("CartPole-v1", load_function(str(tmp_path / "policy.onnx"), role="policy"), 300, seed=2)
    from_numpy = evaluate_agent("CartPole-v1", weak_policy, 300, seed=2)
    np.testing.assert_array_equal(from_onnx.episodes.returns, from_numpy.episodes.returns)


def test_a_linear_softmax_file_runs_compiled_and_agrees_with_the_gymnasium_path(tmp_path):
    from mcrl.policies._functions import load_function

    path = tmp_path / "linear.json"
    path.write_text(json.dumps({"kind": "linear-softmax", "weights": WEAK.tolist(), "bias": [0.0, 0.0]}))
    policy = load_function(str(path), role="policy")
    compiled = evaluate_agent("CartPole-v1", policy, 20_000, seed=1)
    generic = evaluate_agent("CartPole-v1", policy, 3000, seed=1, backend="gymnasium")
    assert compiled.notes[0].startswith("compiled CartPole-v1") and not generic.notes
    assert abs(compiled.value - generic.value) < 4 * math.hypot(compiled.standard_error, generic.standard_error)
    with pytest.raises(McrlInputError, match="the compiled backend runs a linear-softmax policy file"):
        evaluate_agent("CartPole-v1", weak_policy, 10, backend="compiled")


# ------------------------------------------------------------------------------------ review fixes (2026-12)


def test_an_audit_needs_two_episodes_and_an_undetermined_interval_fails_the_gate(tmp_path):
    from mcrl.prediction._agents import bias_verdict

    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    agent = tmp_path / "agent.py"
    for episodes in (1, 0):
        status, stdout, stderr = run_mcrl("audit", "CartPole-v1", "--policy", f"{agent}:policy", "--critic",
                                          f"{agent}:critic", "--episodes", episodes, "--max-bias", 1, "--json")
        assert status == 2 and stdout == "" and stderr == (
            f"error: --episodes must be at least 2 for an audit, got {episodes}: the bias's interval (its verdict "
            "and --max-bias) needs two episodes\n")
    # one episode through the library: no interval, so no verdict, and a gate that cannot pass
    audit = audit_critic("CartPole-v1", weak_policy, linear_critic, 1, seed=1)
    assert math.isnan(audit.bias.interval[0]) and audit.verdict == "undetermined"
    assert audit.exceeds(1e9) and audit.to_dict()["verdict"] == "undetermined"
    assert [bias_verdict(ci) for ci in ((0.1, 0.3), (-0.3, -0.1), (-0.1, 0.1), (math.nan, math.nan),
                                        (-math.inf, 1.0))] == ["overestimates", "underestimates", "consistent",
                                                               "undetermined", "undetermined"]


def test_the_calibration_gives_distinct_critic_values_distinct_rows():
    from scipy import stats

    from mcrl.prediction._agents import calibration_rows

    # a critic giving only 10 or 20: two rows, with their returns' means and t intervals by hand
    critic_t = np.array([10.0, 20.0, 10.0, 20.0, 20.0])
    g_t = np.array([1.0, 5.0, 3.0, 7.0, 9.0])
    rows = calibration_rows(critic_t, g_t, 0.95)
    assert [(row["critic_mean"], row["return_mean"], row["n"]) for row in rows] == [(10.0, 2.0, 2), (20.0, 7.0, 3)]
    half_10 = stats.t.ppf(0.975, 1) * np.std([1.0, 3.0], ddof=1) / math.sqrt(2)
    half_20 = stats.t.ppf(0.975, 2) * np.std([5.0, 7.0, 9.0], ddof=1) / math.sqrt(3)
    np.testing.assert_allclose(rows[0]["return_ci"], [2.0 - half_10, 2.0 + half_10], rtol=1e-12)
    np.testing.assert_allclose(rows[1]["return_ci"], [7.0 - half_20, 7.0 + half_20], rtol=1e-12)
    # ten distinct values: ten rows; many: the deciles, 100 steps each of 1,000 distinct values
    values = np.repeat(np.arange(10.0), 3)
    assert [row["critic_mean"] for row in calibration_rows(values, values, 0.95)] == list(np.arange(10.0))
    spread = np.random.default_rng(0).random(1000)
    assert [row["n"] for row in calibration_rows(spread, spread, 0.95)] == [100] * 10


def test_the_start_values_interval_at_another_level():
    from scipy import stats

    result = evaluate_agent("CartPole-v1", weak_policy, 300, seed=2, confidence_level=0.95)
    returns = result.episodes.returns
    half = stats.t.ppf(0.995, 299) * np.std(returns, ddof=1) / math.sqrt(300)  # by hand, at 0.99
    np.testing.assert_allclose(result.confidence_interval(0.99), (returns.mean() - half, returns.mean() + half),
                               rtol=1e-12)
    assert result.confidence_interval() == result.interval  # the default is the level it ran at, here 0.95
    assert evaluate_agent("CartPole-v1", weak_policy, 300, seed=2, confidence_level=0.99).interval == \
        pytest.approx(result.confidence_interval(0.99), rel=1e-12)
    stopped = evaluate_agent("FrozenLake-v1", uniform4, 2000, seed=4, n_envs=16, precision=0.05)
    with pytest.raises(McrlInputError, match="the confidence-sequence interval was computed at confidence 0.95"):
        stopped.confidence_interval(0.99)


def test_long_runs_report_their_progress_block_by_block(tmp_path):
    from mcrl._core.executors import LocalExecutor
    from mcrl.policies._functions import load_function

    calls: list[int] = []
    evaluate_agent("CartPole-v1", weak_policy, 2500, seed=1, progress=calls.append)
    assert calls == [1000, 1000, 500]
    calls.clear()
    audit_critic("CartPole-v1", weak_policy, linear_critic, 1200, seed=1, progress=calls.append)
    assert calls == [1000, 200]
    calls.clear()
    evaluate_agent("FrozenLake-v1", uniform4, 20_000, seed=4, n_envs=16, precision=0.01, options=NO_TIME_LIMIT,
                   progress=calls.append)
    assert calls and set(calls) == {1000} and sum(calls) < 20_000  # one call per round, stopped early
    calls.clear()
    evaluate_agent("mcrl/RandomWalk1000-v0", lambda obs: np.ones((len(obs), 1)), 300, progress=calls.append)
    assert calls == [300]  # a table env's run: all at the end
    calls.clear()
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    policy = load_function(f"{tmp_path / 'agent.py'}:policy", role="policy")
    here = evaluate_agent("CartPole-v1", policy, 2100, seed=1)
    with LocalExecutor(2) as executor:  # two workers: rounds of two blocks
        there = evaluate_agent("CartPole-v1", policy, 2100, seed=1, executor=executor, progress=calls.append)
    assert calls == [2000, 100]
    np.testing.assert_array_equal(here.episodes.returns, there.episodes.returns)  # the rounds change no episode


def test_a_progress_bar_is_drawn_on_a_terminal_only(tmp_path):
    termios = pytest.importorskip("termios")  # a pseudo-terminal: POSIX
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import sys

    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    args = [sys.executable, "-m", "mcrl", "predict", "CartPole-v1", "--policy", f"{tmp_path / 'agent.py'}:policy",
            "--episodes", 3000, "--json"]
    controller, terminal = pty.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 200, 0, 0))  # room for "1000/3000"
    env = {**os.environ, "TERM": "xterm"}
    env.pop("NO_COLOR", None)
    process = subprocess.run([str(a) for a in args], stdout=subprocess.PIPE, stderr=terminal, env=env, timeout=300)
    os.close(terminal)
    drawn = read_terminal(controller)
    assert process.returncode == 0
    assert json.loads(process.stdout)["n_episodes"] == 3000  # stdout, a pipe, holds the JSON alone
    assert b"/3000" in drawn and b"rolling out" in drawn, drawn[-400:]
    status, _, stderr = run_mcrl("predict", "CartPole-v1", "--policy", f"{tmp_path / 'agent.py'}:policy",
                                 "--episodes", 3000, "--json")
    assert status == 0 and "3000" not in stderr and "\x1b" not in stderr  # no bar into a pipe


def test_the_start_value_of_one_episode_is_worded_in_the_singular(tmp_path):
    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    status, stdout, stderr = run_mcrl("predict", "CartPole-v1", "--policy", f"{tmp_path / 'agent.py'}:policy",
                                      "--episodes", 1)
    assert status == 0, stderr
    assert " over 1 episode, " in stdout and "1 episodes" not in stdout
    greedy = lambda obs: (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)  # noqa: E731 (500 steps: truncated)
    assert evaluate_agent("CartPole-v1", greedy, 1).notes[0].startswith("1 of 1 episode was truncated by the env's")
    assert evaluate_agent("CartPole-v1", greedy, 2).notes[0].startswith("2 of 2 episodes were truncated")


@pytest.mark.parametrize("option, why", [
    ({"n": 3}, "--n does not apply with the start value of a policy given as code or ONNX (agent.py:policy) "
               "without --method least-squares, gradient-mc, td or n-step-td: it sets the steps of --method "
               "n-step-td"),
    ({"ridge": 0.5}, "--ridge does not apply with the start value of a policy given as code or ONNX "
                     "(agent.py:policy) without --method least-squares, gradient-mc, td or n-step-td: it is the "
                     "penalty of --method least-squares"),
    ({"standard_errors": False}, "--no-standard-errors does not apply with the start value of a policy given as "
                                 "code or ONNX (agent.py:policy) without --method least-squares, gradient-mc, td or "
                                 "n-step-td: only --method least-squares computes standard errors"),
])
def test_options_of_the_approximate_methods_are_refused_without_one(option, why):
    from mcrl.cli._agents import refuse_approximation_options

    settings = {"n": 1, "ridge": 0.0, "standard_errors": True}
    refuse_approximation_options("agent.py:policy", **settings)  # the defaults: nothing given, nothing refused
    with pytest.raises(McrlInputError) as info:
        refuse_approximation_options("agent.py:policy", **{**settings, **option})
    assert str(info.value) == why


def test_the_policy_and_critic_see_only_the_steps_of_counted_episodes():
    """A function may be undefined where no episode needs it: at the last observation of an episode (CartPole's pole
    past 12 degrees, whose action Gymnasium's autoreset step ignores) and on sub-envs whose episodes are all run.
    They were called there too (a policy that refused a terminal observation stopped the run); the episodes are
    the same bits either way."""
    def terminal(obs):
        return np.abs(obs[:, 2]) > 0.2095

    def strict_policy(obs):
        if terminal(obs).any():
            raise ValueError("a terminal observation")
        return weak_policy(obs)

    def strict_critic(obs):
        values = linear_critic(obs)
        values[terminal(obs)] = np.nan
        return values

    plain = audit_critic("CartPole-v1", weak_policy, linear_critic, 100, seed=3, n_envs=16)
    strict = audit_critic("CartPole-v1", strict_policy, strict_critic, 100, seed=3, n_envs=16)
    episodes, strict_episodes = plain.evaluation.episodes, strict.evaluation.episodes
    np.testing.assert_array_equal(strict_episodes.returns, episodes.returns)
    np.testing.assert_array_equal(strict_episodes.critic_t, episodes.critic_t)
    assert strict.bias.value == plain.bias.value


def test_returns_that_never_vary_say_that_their_interval_has_no_width():
    """MountainCar's uniform policy never reaches the flag in 200 steps: every return is -200."""
    result = evaluate_agent("MountainCar-v0", lambda obs: np.full((len(obs), 3), 1 / 3), 20, seed=0)
    assert result.standard_error == 0 and result.interval == (-200.0, -200.0)
    assert "all 20 returns are -200: the standard error is 0 and the interval has no width" in " ".join(result.notes)


def test_precision_says_that_it_does_not_use_the_executor(tmp_path):
    """--precision plays its rounds in this process: an executor given with it was ignored without a word."""
    from mcrl._core.executors import LocalExecutor
    from mcrl.policies._functions import load_function

    (tmp_path / "agent.py").write_text(AGENT.format(weak=WEAK.tolist()))
    policy = load_function(f"{tmp_path / 'agent.py'}:policy", role="policy")
    with LocalExecutor(2) as executor:
        result = evaluate_agent("CartPole-v1", policy, 2000, seed=8, precision=50.0, executor=executor)
    assert any(note.startswith("the executor was not used: --precision") for note in result.notes), result.notes
