"""Linear function approximation of a learned agent's values in vector-observation Gymnasium envs: gradient MC,
least-squares MC with episode-clustered standard errors, and semi-gradient TD (mcrl.prediction._agents_approximate).

Ground truths: two envs registered here whose values are known in closed form (a 3-step countdown, where least
squares fits the returns exactly and one episode of gradient MC or TD(0) is computed by hand; and ``Stay``, whose
value ``v(s) = s / p`` is linear in the observation), np.linalg.lstsq and the NumPy twins (the exact clustered
sandwich one episode at a time, gradient MC and TD one step at a time) on the same episodes stored.
"""

from __future__ import annotations

import json
import math

import gymnasium
import numpy as np
import pytest

from conftest import run_mcrl
from mcrl._core.errors import McrlInputError
from mcrl.envs._agents import block_sizes, rollout_agent
from mcrl.features import parse_features
from mcrl.prediction._agents_approximate import least_squares_reference, predict_agent_approximate
from mcrl.prediction._approximate import gradient_mc_reference, semi_gradient_td_reference


class Countdown(gymnasium.Env):
    """Observation ``t`` (0, 1, 2), reward 1 per step, ends after 3 steps: ``G_t = 3 - t``."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(0.0, 4.0, (1,), np.float64)
        self.action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0]), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)]), 1.0, self.t == 3, False, {}


class Stay(gymnasium.Env):
    """``s ~ U(0, 1)`` at reset and kept; reward ``s`` per step; each step ends the episode with probability ``p``:
    ``v(s) = s / p``, linear in ``s``, and the start value ``E[v(S_0)] = 0.5 / p``."""

    def __init__(self, p: float = 0.5):
        self.p = p
        self.observation_space = gymnasium.spaces.Box(0.0, 1.0, (1,), np.float64)
        self.action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = float(self.np_random.random())
        return np.array([self.s]), {}

    def step(self, action):
        return np.array([self.s]), self.s, bool(self.np_random.random() < self.p), False, {}


for _id, _entry in (("McrlTest/Countdown-v0", Countdown), ("McrlTest/Stay-v0", Stay)):
    if _id not in gymnasium.registry:
        gymnasium.register(_id, entry_point=_entry)

POLICIES = '''
import numpy as np

WEAK = np.array([[0.0, 0.0, -1.0, -0.3], [0.0, 0.0, 1.0, 0.3]])


def uniform(obs):
    return np.full((len(obs), 2), 0.5)


def weak(obs):
    z = obs @ WEAK.T
    p = np.exp(z - z.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def noisy(obs):
    return np.random.default_rng().integers(0, 2, len(obs))
'''


def uniform(obs: np.ndarray) -> np.ndarray:
    return np.full((len(obs), 2), 0.5)


@pytest.fixture
def agent_file(tmp_path):
    path = tmp_path / "agent.py"
    path.write_text(POLICIES)
    return path


def stored_episodes(env_id: str, n_episodes: int, seed: int, n_envs: int, policy=uniform):
    """The episodes predict_agent_approximate learns from, stored: observations, rewards, returns G_t, offsets."""
    sizes = block_sizes(n_episodes)
    parts = [rollout_agent(env_id, policy, size, seed=block_seed, n_envs=n_envs, keep_observations=True)
             for size, block_seed in zip(sizes, np.random.SeedSequence(seed).spawn(len(sizes)), strict=True)]
    lengths = np.concatenate([p.lengths for p in parts])
    return (np.concatenate([p.observation_t for p in parts]), np.concatenate([p.reward_t for p in parts]),
            np.concatenate([p.g_t for p in parts]), np.concatenate([[0], np.cumsum(lengths)]),
            np.concatenate([p.returns for p in parts]))


# ------------------------------------------------------------------------------------------- by hand

def test_least_squares_gradient_mc_and_td_by_hand_on_the_countdown():
    features = parse_features("polynomial:1", low=[0.0], high=[4.0])
    np.testing.assert_array_equal(features.transform(np.array([[0.0], [4.0]])), [[1, 0], [1, 1]])  # x = [1, s/4]
    # G_t = 3 - t = 3 - 4 (t / 4): least squares fits it exactly, w = [3, -4]; every episode alike: no spread
    ls = predict_agent_approximate("McrlTest/Countdown-v0", uniform, "polynomial:1", 3, n_envs=2)
    np.testing.assert_allclose(ls.weights, [3.0, -4.0], atol=1e-12)
    assert ls.start_value == pytest.approx(3.0) and ls.mc_start_value == 3.0 and ls.n_steps == 9
    assert ls.start_standard_error < 1e-9 and np.all(ls.weight_standard_error < 1e-6)
    assert ls.bounds_source == ("env",) and ls.clipped_steps == 0
    # one episode, alpha 0.5, w from 0, (s, G) = (0, 3), (1, 2), (2, 1), x = [1, s/4]:
    #   gradient MC: w = [1.5, 0]; error 2 - 1.5 = 0.5: w = [1.75, 0.0625]; v(2) = 1.78125, error -0.78125:
    #   w = [1.75 - 0.390625, 0.0625 - 0.1953125]
    #   TD(0): target 1 + v(1) = 1: w = [0.5, 0]; target 1 + v(2) = 1.5, v(1) = 0.5: w = [1, 0.125];
    #   last step, target 1, v(2) = 1.0625: w = [1 - 0.03125, 0.125 - 0.015625]
    mc = predict_agent_approximate("McrlTest/Countdown-v0", uniform, "polynomial:1", 1, algorithm="gradient-mc",
                                   step_size=0.5, n_envs=1)
    np.testing.assert_allclose(mc.weights, [1.359375, -0.1328125], rtol=1e-15)
    td = predict_agent_approximate("McrlTest/Countdown-v0", uniform, "polynomial:1", 1,
                                   algorithm="semi-gradient-td", step_size=0.5, n_envs=1)
    np.testing.assert_allclose(td.weights, [0.96875, 0.109375], rtol=1e-15)
    assert td.start_value == pytest.approx(0.96875) and np.isnan(td.start_standard_error)


# ------------------------------------------------------------------------------------------- against the twins

@pytest.mark.parametrize("spec", ["polynomial:2", "tiles:3:4"])
def test_least_squares_is_lstsq_with_the_exact_clustered_sandwich(spec):
    # 1,300 episodes: two blocks of rollouts, the second pass replays both
    result = predict_agent_approximate("McrlTest/Stay-v0", uniform, spec, 1300, seed=3, n_envs=16)
    obs, _, g, offsets, returns = stored_episodes("McrlTest/Stay-v0", 1300, 3, 16)
    x = parse_features(spec, low=[0.0], high=[1.0]).transform(obs)  # the NumPy twins of the features
    assert result.n_steps == len(g) and result.mc_start_value == returns.mean()
    np.testing.assert_allclose(x @ result.weights, x @ np.linalg.lstsq(x, g, rcond=None)[0], rtol=1e-9, atol=1e-9)
    twin = least_squares_reference(x, g, offsets, returns)
    np.testing.assert_allclose(result.weights, twin["w"], rtol=1e-8, atol=1e-9)
    seen = np.isfinite(result.weight_standard_error)
    assert seen.sum() == result.features_seen == (x != 0).any(axis=0).sum()
    np.testing.assert_allclose(result.weight_standard_error[seen], np.sqrt(np.diag(twin["cov"]))[seen], rtol=1e-7)
    assert result.start_value == pytest.approx(twin["start_value"], rel=1e-10)
    assert result.start_standard_error == pytest.approx(twin["start_se"], rel=1e-8)
    assert result.difference_standard_error == pytest.approx(twin["difference_se"], rel=1e-8)
    # v(s) = s / p = 2 s is in the span: the fit is near it, the start value near 1
    assert abs(result.start_value - 1.0) < 4 * result.start_standard_error


def test_one_hot_least_squares_on_a_discrete_space_is_every_visit_monte_carlo():
    # FrozenLake's Discrete(16) observations are the table [0, 16); one-hot least squares is each state's mean return
    def uniform4(obs):
        return np.full((len(obs), 4), 0.25)

    result = predict_agent_approximate("FrozenLake-v1", uniform4, "onehot", 400, seed=1, n_envs=16)
    obs, _, g, _, _ = stored_episodes("FrozenLake-v1", 400, 1, 16, policy=uniform4)
    state = obs[:, 0].astype(int)
    visited = np.unique(state)
    assert result.features_seen == len(visited) and result.low.tolist() == [0.0] and result.high.tolist() == [16.0]
    np.testing.assert_allclose(result.weights[visited], [g[state == s].mean() for s in visited], rtol=1e-9, atol=1e-12)
    assert np.isnan(result.weight_standard_error[np.setdiff1d(np.arange(16), visited)]).all()


@pytest.mark.parametrize("algorithm", ["gradient-mc", "semi-gradient-td"])
def test_gradient_mc_and_td_are_their_twins_on_the_stored_steps(algorithm):
    spec, alpha = "tiles:4:3", 0.05
    result = predict_agent_approximate("McrlTest/Stay-v0", uniform, spec, 1300, algorithm=algorithm,
                                       step_size=alpha, n=2, seed=5, n_envs=16)
    obs, reward, _, offsets, returns = stored_episodes("McrlTest/Stay-v0", 1300, 5, 16)
    x = parse_features(spec, low=[0.0], high=[1.0]).transform(obs)
    key = np.arange(len(obs))
    if algorithm == "gradient-mc":
        w = gradient_mc_reference(key, reward, offsets, x, np.zeros(x.shape[1]), alpha, 1.0, False)
    else:
        w = semi_gradient_td_reference(key, reward, offsets, x, np.zeros(x.shape[1]), alpha, 1.0, 2)
    np.testing.assert_allclose(result.weights, w, rtol=1e-10, atol=1e-12)
    assert result.start_value == pytest.approx(x[offsets[:-1]].mean(axis=0) @ w, rel=1e-12)
    assert result.mc_start_value == returns.mean() and result.weight_standard_error is None


def stay_episodes(rng: np.random.Generator, k: int, p: float):
    """``k`` episodes of Stay drawn in NumPy: ``(x = [1, s] per step, G_t, offsets, G_0)``."""
    s = rng.random(k)
    lengths = rng.geometric(p, k)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    obs = np.repeat(s, lengths)
    g = obs * (np.repeat(lengths, lengths) - (np.arange(offsets[-1]) - np.repeat(offsets[:-1], lengths)))
    return np.stack([np.ones_like(obs), obs], axis=1), g, offsets, s * lengths


@pytest.mark.parametrize(("k", "repetitions", "lowest", "highest"), [(1000, 400, 0.93, 0.975), (100, 1000, 0.86, 0.95)])
def test_the_clustered_start_value_interval_covers_the_true_value(k, repetitions, lowest, highest):
    # the start value of Stay with p = 0.5 is 0.5 / p = 1 exactly, and v(s) = 2 s is in the span of [1, s]; the
    # library computes the twin's sandwich (test above), whose intervals are checked here over seeded runs. The
    # returns s L (L + 1) / 2 summed in each episode's score are skewed: at 100 episodes the interval covers
    # about 89% (the plain t interval of G_0 about 93%), at 1,000 about 95%
    from mcrl._core.stats import t_interval

    covered, estimates, errors = [], [], []
    for stream in np.random.SeedSequence(7).spawn(repetitions):
        x, g, offsets, returns = stay_episodes(np.random.default_rng(stream), k, 0.5)
        twin = least_squares_reference(x, g, offsets, returns)
        low, high = t_interval(twin["start_value"], twin["start_se"], k, 0.95)
        covered.append(low < 1.0 < high)
        estimates.append(twin["start_value"])
        errors.append(twin["start_se"])
    assert lowest <= np.mean(covered) <= highest
    assert abs(np.mean(estimates) - 1.0) < 4 * np.std(estimates) / np.sqrt(repetitions)
    assert 0.8 < np.mean(errors) / np.std(estimates, ddof=1) < 1.2


# ------------------------------------------------------------------------------------------- determinism

def test_the_same_seed_gives_the_same_bits_in_one_process_and_on_an_executor(agent_file):
    from mcrl._core.executors import LocalExecutor
    from mcrl.policies._functions import load_function
    from mcrl.prediction._agents import evaluate_agent

    policy = load_function(f"{agent_file}:weak", role="policy")
    settings = dict(seed=4, bounds=",-3:3,,-3.5:3.5")
    here = predict_agent_approximate("CartPole-v1", policy, "polynomial:1", 1001, **settings)
    again = predict_agent_approximate("CartPole-v1", policy, "polynomial:1", 1001, **settings)
    np.testing.assert_array_equal(here.weights, again.weights)
    np.testing.assert_array_equal(here.weight_standard_error, again.weight_standard_error)
    assert here.start_standard_error == again.start_standard_error
    assert here.mc_start_value == evaluate_agent("CartPole-v1", policy, 1001, seed=4).value  # the same episodes
    gradient = dict(algorithm="gradient-mc", step_size=1e-3, **settings)
    mc_here = predict_agent_approximate("CartPole-v1", policy, "tiles:2:3", 1001, **gradient)
    with LocalExecutor(2) as executor:
        there = predict_agent_approximate("CartPole-v1", policy, "polynomial:1", 1001, executor=executor, **settings)
        mc_there = predict_agent_approximate("CartPole-v1", policy, "tiles:2:3", 1001, executor=executor, **gradient)
    np.testing.assert_array_equal(here.weights, there.weights)
    np.testing.assert_array_equal(here.weight_standard_error, there.weight_standard_error)
    assert here.start_interval == there.start_interval and here.clipped_steps == there.clipped_steps
    np.testing.assert_array_equal(mc_here.weights, mc_there.weights)


# ------------------------------------------------------------------------------------------- the command line

def test_predict_prints_the_weights_and_the_start_value(agent_file):
    args = ["predict", "McrlTest/Stay-v0", "--policy", f"{agent_file}:uniform", "--episodes", 400, "--envs", 8,
            "--seed", 2, "--features", "polynomial:1"]
    status, stdout, stderr = run_mcrl(*args, "--method", "least-squares", "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    library = predict_agent_approximate("McrlTest/Stay-v0", uniform, "polynomial:1", 400, seed=2, n_envs=8)
    np.testing.assert_allclose(document["weights"], library.weights, rtol=1e-12)
    start = document["start_value"]
    assert start["ci"][0] < start["value"] < start["ci"][1] and start["standard_error"] > 0
    assert document["n_steps"] == library.n_steps and document["seconds"] > 0
    assert len(document["weight_standard_error"]) == 2 and document["bounds"]["source"] == ["env"]
    assert document["mc_start_value"]["value"] == library.mc_start_value
    status, stdout, stderr = run_mcrl(*args, "--method", "n-step-td", "--n", 3, "--step-size", 0.05, "--json")
    assert status == 0, stderr
    td = json.loads(stdout)
    assert td["algorithm"] == "semi-gradient-td" and td["n"] == 3 and td["start_value"]["standard_error"] is None
    status, stdout, stderr = run_mcrl(*args, "--method", "gradient-mc", "--step-size", 0.05)
    assert status == 0, stderr
    assert "start value mean x(S_0) . w" in stdout and "w[1] =" in stdout


@pytest.mark.parametrize(("extra", "message"), [
    (["--method", "bogus", "--features", "polynomial:1"], "Invalid value for '--method'"),
    (["--method", "least-squares"], "needs --features F"),
    (["--features", "polynomial:1"], "--features applies to --method"),
    (["--method", "least-squares", "--features", "tiles:1:20000000"], "more than 16777216"),
    (["--method", "least-squares", "--features", "polynomial:x"], "ORDER must be an integer"),
    (["--method", "least-squares", "--features", "polynomial:1", "--feature-bounds", "0:1,0:1"],
     "feature bounds give 2 coordinate(s); the observations of McrlTest/Stay-v0 have 1"),
    (["--method", "least-squares", "--features", "polynomial:1", "--feature-bounds", "1:0"],
     "--feature-bounds entry 0"),
    (["--method", "gradient-mc", "--features", "polynomial:1"],
     "error: --method gradient-mc needs --step-size ALPHA, a constant step size > 0"),
    (["--method", "td", "--features", "polynomial:1"], "error: --method td needs --step-size ALPHA"),
    (["--method", "td", "--features", "polynomial:1", "--step-size", "0.1", "--ridge", "1"],
     "error: --ridge does not apply with --method td: it is the penalty of --method least-squares"),
    (["--method", "gradient-mc", "--features", "polynomial:1", "--step-size", "0.1", "--n", "3"],
     "error: --n does not apply with --method gradient-mc: it sets the steps of --method n-step-td"),
    (["--method", "least-squares", "--features", "polynomial:1", "--n", "3"],
     "error: --n does not apply with --method least-squares"),
    (["--method", "n-step-td", "--n", "2", "--features", "polynomial:1", "--step-size", "0.1",
      "--no-standard-errors"], "error: --no-standard-errors does not apply with --method n-step-td: only --method "
                               "least-squares computes standard errors"),
    (["--method", "gradient-mc", "--features", "polynomial:1", "--step-size", "-1"], "step size must be a number > 0"),
    (["--method", "td", "--features", "polynomial:1", "--step-size", "0.1", "--n", "3"], "one-step TD"),
    (["--method", "gradient-mc", "--features", "polynomial:1", "--step-size", "0.1", "--visit", "first-visit"],
     "applies to table envs"),
    (["--method", "least-squares", "--features", "polynomial:1", "--backend", "compiled"], "compiled twins"),
    (["--method", "least-squares", "--features", "polynomial:1", "--precision", "0.1"], "--precision applies"),
    (["--method", "least-squares", "--features", "polynomial:1", "--step-size", "0.1"], "--step-size applies"),
])
def test_bad_input_is_one_error_line(agent_file, extra, message):
    status, stdout, stderr = run_mcrl("predict", "McrlTest/Stay-v0", "--policy", f"{agent_file}:uniform",
                                      "--episodes", 20, "--envs", 4, *extra)
    lines = stderr.strip().splitlines()
    assert status == 2 and stdout == "" and "Traceback" not in stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], stderr
    assert "semi-gradient-td" not in stderr and "step_size" not in stderr  # the options as the user typed them


def test_the_start_values_interval_at_another_level_and_the_progress_of_both_passes():
    from scipy import stats

    calls: list[int] = []
    result = predict_agent_approximate("McrlTest/Stay-v0", uniform, "polynomial:1", 1300, seed=3, n_envs=16,
                                       progress=calls.append)
    assert calls == [1000, 300, 1000, 300]  # the first pass, then the replay of the standard errors
    half = stats.t.ppf(0.995, 1299) * result.start_standard_error  # by hand, at 0.99 with K - 1 = 1299
    np.testing.assert_allclose(result.confidence_interval(0.99),
                               (result.start_value - half, result.start_value + half), rtol=1e-12)
    assert result.confidence_interval() == result.start_interval  # its own level, 0.95
    at_99 = predict_agent_approximate("McrlTest/Stay-v0", uniform, "polynomial:1", 1300, seed=3, n_envs=16,
                                      confidence_level=0.99)
    np.testing.assert_allclose(at_99.start_interval, result.confidence_interval(0.99), rtol=1e-12)
    calls.clear()
    td = predict_agent_approximate("McrlTest/Stay-v0", uniform, "polynomial:1", 1300, algorithm="semi-gradient-td",
                                   step_size=0.05, seed=3, n_envs=16, progress=calls.append)
    assert calls == [1000, 300] and all(math.isnan(end) for end in td.confidence_interval(0.99))


def test_unbounded_coordinates_and_a_random_policy_are_refused(agent_file):
    status, _, stderr = run_mcrl("predict", "CartPole-v1", "--policy", f"{agent_file}:weak", "--method",
                                 "least-squares", "--features", "tiles:8:4", "--episodes", 20)
    assert status == 2 and stderr.strip().splitlines() == [
        "error: observation coordinate 1 of CartPole-v1 is unbounded (-inf to inf) and the features need bounds: "
        "give them with --feature-bounds ,LOW:HIGH,,LOW:HIGH (an empty entry keeps the env's bounds; observations "
        "beyond them are clipped onto them)"]
    # a policy with randomness of its own gives other episodes on the replay: refused, or without standard errors
    args = ["predict", "CartPole-v1", "--policy", f"{agent_file}:noisy", "--method", "least-squares",
            "--features", "polynomial:1", "--feature-bounds", ",-3:3,,-3.5:3.5", "--episodes", 30, "--envs", 8,
            "--json"]
    status, _, stderr = run_mcrl(*args)
    assert status == 2 and "gave other episodes when block 0 was replayed" in stderr and "Traceback" not in stderr
    status, stdout, stderr = run_mcrl(*args, "--no-standard-errors")
    assert status == 0, stderr
    assert json.loads(stdout)["weight_standard_error"] is None
    with pytest.raises(McrlInputError, match="are over 2 coordinate"):
        predict_agent_approximate("McrlTest/Stay-v0", uniform, parse_features("fourier:1", low=[0, 0], high=[1, 1]),
                                  10)
