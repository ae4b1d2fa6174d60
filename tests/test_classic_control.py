"""The compiled twins of CartPole-v1, MountainCar-v0 and Acrobot-v1 against Gymnasium, their resets, the compiled
linear-softmax rollout against its Python twin and against a plain Gymnasium loop, and linear-softmax policy files.

Independent references: ``gymnasium.make(id).unwrapped`` itself (its ``state`` set directly, as the envs store it),
the stated uniform reset distributions, and the TimeLimit-wrapped ``gymnasium.make(id)`` driven by a NumPy policy.
Statistical checks use fixed seeds: means within 4 standard errors, Kolmogorov-Smirnov tests at level 0.001.
"""

from __future__ import annotations

import json
import math

import gymnasium
import numba as nb
import numpy as np
import pytest
from scipy.stats import kstest

from mcrl._core.errors import McrlInputError
from mcrl.envs import _classic_control as cc
from mcrl.policies._functions import ObservationFunction, is_linear_softmax_file, load_linear_softmax, softmax

STATE_BOUNDS = {  # where the random states of the one-step checks are drawn (beyond the termination bounds too)
    "CartPole-v1": ([-2.6, -3.0, -0.25, -3.5], [2.6, 3.0, 0.25, 3.5]),
    "MountainCar-v0": ([-1.2, -0.07], [0.6, 0.07]),
    "Acrobot-v1": ([-math.pi, -math.pi, -4 * math.pi, -9 * math.pi], [math.pi, math.pi, 4 * math.pi, 9 * math.pi]),
}

POLICIES = {  # (weights, bias): episodes that end both ways (terminated and truncated) in each env
    "CartPole-v1": ([[0.0, -0.5, -3.0, -1.5], [0.0, 0.5, 3.0, 1.5]], [0.1, -0.1]),
    "MountainCar-v0": ([[0.0, -40.0], [0.0, 0.0], [0.0, 40.0]], [0.0, -0.5, 0.0]),
    "Acrobot-v1": ([[0.1, 0.0, 0.0, 0.2, -5.0, -2.5], [0.0] * 6, [0.0, 0.3, 0.0, 0.0, 5.0, 2.5]], [0.0, 0.2, 0.0]),
}


def random_states(env_id: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states over the whole state box, with the edge cases of each env mixed in."""
    low, high = STATE_BOUNDS[env_id]
    states = rng.uniform(low, high, size=(n, len(low)))
    k = n // 10
    if env_id == "MountainCar-v0":
        states[:k, 0] = -1.2  # at the left wall: the velocity is zeroed when pushing into it
        states[:k, 1] = rng.uniform(-0.07, 0.0, k)
        states[k:2 * k, 0] = rng.uniform(0.44, 0.5, k)  # at the goal
        states[k:2 * k, 1] = rng.uniform(0.0, 0.07, k)
        states[2 * k:3 * k, 1] = rng.choice([-0.07, 0.07], k)  # at the speed limit
    elif env_id == "CartPole-v1":
        states[:k, 0] = rng.choice([-2.4, 2.4], k) + rng.uniform(-0.05, 0.05, k)  # at the termination bounds
        states[k:2 * k, 2] = rng.choice([-1, 1], k) * (12 * 2 * math.pi / 360) + rng.uniform(-0.01, 0.01, k)
    else:
        states[:k, :2] = rng.choice([-1, 1], (k, 2)) * (math.pi - rng.uniform(0, 0.02, (k, 2)))  # wrap
        states[k:2 * k, 2] = rng.choice([-1, 1], k) * 4 * math.pi  # at the speed bounds
        states[k:2 * k, 3] = rng.choice([-1, 1], k) * 9 * math.pi
    return states


def gymnasium_step(env, action: int):
    """Gymnasium's ``step`` of the unwrapped env; CartPole is told no episode has terminated yet, so that steps past
    a termination keep reward 1.0 (and do not warn) as the twin does: episodes never go on there."""
    if hasattr(env, "steps_beyond_terminated"):
        env.steps_beyond_terminated = None
    obs, reward, terminated, truncated, _ = env.step(action)
    assert truncated is False
    return obs, reward, terminated


# ------------------------------------------------------------------------------------------------- bit for bit


@pytest.mark.parametrize("env_id", cc.COMPILED_ENVS)
def test_one_step_from_random_states_is_gymnasiums_bit_for_bit(env_id):
    rng = np.random.default_rng(20260101)
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    for k, start in enumerate(random_states(env_id, 200, rng)):
        action = int(rng.integers(cc.N_ACTIONS[env_id]))
        env.state = start.copy()
        obs, reward, terminated = gymnasium_step(env, action)
        state, twin_obs, twin_reward, twin_terminated = cc.step(env_id, start, action)
        assert obs.dtype == twin_obs.dtype == np.float32
        assert np.array_equal(obs, twin_obs), (k, start, action, obs, twin_obs)
        assert (reward, terminated) == (twin_reward, twin_terminated), (k, start, action)
        assert np.array_equal(np.asarray(env.state, dtype=np.float64), state), (k, env.state, state)
    env.close()


@pytest.mark.parametrize("env_id", cc.COMPILED_ENVS)
def test_long_trajectories_are_gymnasiums_bit_for_bit(env_id):
    """From Gymnasium's own resets, 500 steps of the same random actions, past terminations (CartPole's pole then
    falls to any angle, so its sin and cos see large arguments): equal at every step."""
    rng = np.random.default_rng(7)
    env = gymnasium.make(env_id).unwrapped
    n_terminated = 0
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        state = np.array(env.state, dtype=np.float64)  # Acrobot keeps its reset state as float32
        assert np.array_equal(obs, cc.observation(env_id, state))
        for t in range(500):
            action = int(rng.integers(cc.N_ACTIONS[env_id]))
            obs, reward, terminated = gymnasium_step(env, action)
            _, twin_reward, twin_terminated = cc._STEPS[env_id](state, action)
            assert np.array_equal(obs, cc.observation(env_id, state)), (episode, t)
            assert (reward, terminated) == (twin_reward, twin_terminated), (episode, t)
            assert np.array_equal(np.asarray(env.state, dtype=np.float64), state), (episode, t)
            n_terminated += terminated
    env.close()
    if env_id == "CartPole-v1":
        assert n_terminated > 0


@nb.njit(error_model="numpy")
def sin_and_cos(x):
    return math.sin(x), math.cos(x)  # one sincos call, once LLVM has merged them


def test_numpy_sin_and_cos_are_the_compiled_ones():
    """The twins' exactness rests on NumPy's float64 scalar sin and cos being the C library's, as numba's are."""
    rng = np.random.default_rng(4)
    for x in np.concatenate([rng.uniform(-1, 1, 5000), rng.uniform(-10, 10, 5000), rng.uniform(-1e4, 1e4, 1000)]):
        assert sin_and_cos(x) == (np.sin(x), np.cos(x)), x


def test_acrobot_squares_are_pow_not_products():
    """NumPy's float64 ``x ** 2`` is C's ``pow(x, 2.0)``, which is not always ``x * x``: the twin calls pow too."""
    x = np.random.default_rng(3).uniform(-4, 4, 20_000)
    numpy_squares = np.array([np.float64(v) ** 2 for v in x])
    assert (numpy_squares != x * x).any()  # else this check would not tell the two apart
    assert np.array_equal(np.array([cc.numpy_square(v) for v in x]), numpy_squares)


# ------------------------------------------------------------------------------------------------------ resets


@pytest.mark.parametrize("env_id", cc.COMPILED_ENVS)
def test_resets_are_uniform_on_gymnasiums_bounds(env_id):
    n = 20_000
    states = cc.reset_states(env_id, n, np.random.default_rng(11))
    assert states.shape == (n, cc.STATE_DIMS[env_id])
    low, high = {"CartPole-v1": (-0.05, 0.05), "MountainCar-v0": (-0.6, -0.4), "Acrobot-v1": (-0.1, 0.1)}[env_id]
    components = [0] if env_id == "MountainCar-v0" else range(4)
    if env_id == "MountainCar-v0":
        assert (states[:, 1] == 0.0).all()
    if env_id == "Acrobot-v1":  # Gymnasium keeps the reset state in float32, whose bounds are a little wider
        assert np.array_equal(states, states.astype(np.float32))
        low, high = float(np.float32(low)), float(np.float32(high))
    for j in components:
        x = states[:, j]
        assert low <= x.min() and x.max() <= high, j
        standard_error = (high - low) / math.sqrt(12 * n)
        assert abs(x.mean() - (low + high) / 2) < 4 * standard_error, j
        assert kstest(x, "uniform", args=(low, high - low)).pvalue > 1e-3, j
        assert x.min() < low + (high - low) * 1e-3 and x.max() > high - (high - low) * 1e-3, j  # the whole range


def test_resets_draw_what_gymnasium_draws_from_the_same_generator():
    """The twin's resets are ``Generator.uniform`` draws, as Gymnasium's: from equal generators, equal starts."""
    for env_id in cc.COMPILED_ENVS:
        states = cc.reset_states(env_id, 5, np.random.default_rng(5))
        rng = np.random.default_rng(5)
        if env_id == "CartPole-v1":
            expected = rng.uniform(-0.05, 0.05, size=(5, 4))
        elif env_id == "MountainCar-v0":
            expected = np.array([[rng.uniform(-0.6, -0.4), 0.0] for _ in range(5)])
        else:
            expected = rng.uniform(-0.1, 0.1, size=(5, 4)).astype(np.float32)
        assert np.array_equal(states, expected), env_id


# ----------------------------------------------------------------------------------------------------- rollouts


@pytest.mark.parametrize("env_id", cc.COMPILED_ENVS)
def test_rollout_kernel_equals_its_python_twin_on_gymnasium(env_id, monkeypatch):
    """50 episodes in 4 blocks (blocks of 16 for this test), gamma < 1: the same returns, lengths and flags, exactly.
    The twin steps Gymnasium's own envs, so this is also the compiled rollout against Gymnasium, whole episodes."""
    monkeypatch.setattr(cc, "BLOCK_EPISODES", 16)
    weights, bias = POLICIES[env_id]
    compiled = cc.linear_softmax_rollout(env_id, weights, bias, 50, seed=3, gamma=0.99)
    reference = cc.linear_softmax_rollout_reference(env_id, weights, bias, 50, seed=3, gamma=0.99)
    returns, lengths, truncated = compiled
    assert returns.dtype == np.float64 and lengths.dtype == np.int64 and truncated.dtype == np.bool_
    for got, expected in zip(compiled, reference, strict=True):
        assert np.array_equal(got, expected)
    assert truncated.any() and not truncated.all()  # both ways of ending are compared
    assert (lengths[truncated] == cc.TIME_LIMITS[env_id]).all() and (lengths <= cc.TIME_LIMITS[env_id]).all()


def test_undiscounted_returns_are_the_rewards_summed():
    returns, lengths, truncated = cc.linear_softmax_rollout("CartPole-v1", *POLICIES["CartPole-v1"], 300, seed=1)
    assert np.array_equal(returns, lengths.astype(float))  # reward 1.0 on every step, the terminating one too
    returns, lengths, truncated = cc.linear_softmax_rollout("Acrobot-v1", *POLICIES["Acrobot-v1"], 100, seed=1)
    assert np.array_equal(returns, -(lengths - ~truncated).astype(float))  # -1 per step, 0 on the terminating one
    returns, lengths, _ = cc.linear_softmax_rollout("MountainCar-v0", *POLICIES["MountainCar-v0"], 100, seed=1)
    assert np.array_equal(returns, -lengths.astype(float))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "MountainCar-v0"])
def test_rollouts_do_not_depend_on_the_number_of_threads(env_id, monkeypatch):
    n = 3 * cc.BLOCK_EPISODES + 100  # 4 blocks
    weights, bias = POLICIES[env_id]
    one = cc.linear_softmax_rollout(env_id, weights, bias, n, seed=9, threads=1)
    two = cc.linear_softmax_rollout(env_id, weights, bias, n, seed=9, threads=2)
    monkeypatch.setenv("MCRL_THREADS", "2")
    by_environment = cc.linear_softmax_rollout(env_id, weights, bias, n, seed=9)
    monkeypatch.setenv("MCRL_THREADS", "1")
    by_environment_one = cc.linear_softmax_rollout(env_id, weights, bias, n, seed=9)
    for results in (two, by_environment, by_environment_one):
        for got, expected in zip(results, one, strict=True):
            assert np.array_equal(got, expected)
    other_seed = cc.linear_softmax_rollout(env_id, weights, bias, n, seed=10, threads=2)
    assert not np.array_equal(other_seed[0], one[0])
    first_block = cc.linear_softmax_rollout(env_id, weights, bias, cc.BLOCK_EPISODES, seed=9)
    assert np.array_equal(first_block[0], one[0][:cc.BLOCK_EPISODES])  # a seed's first blocks, whatever n_episodes


def test_compiled_cartpole_mean_return_agrees_with_a_plain_gymnasium_loop():
    """The TimeLimit-wrapped ``gymnasium.make("CartPole-v1")``, the same softmax policy in NumPy: the mean returns
    agree within 4 combined standard errors (300 Gymnasium episodes, 20,000 compiled ones)."""
    weights, bias = np.array([[0.0, 0.0, -1.0, -1.0], [0.0, 0.0, 1.0, 1.0]]), np.array([0.0, 0.2])
    env = gymnasium.make("CartPole-v1")
    rng = np.random.default_rng(17)
    gym_returns = []
    obs, _ = env.reset(seed=17)
    for _ in range(300):
        total, done = 0.0, False
        while not done:
            p = softmax((weights @ obs.astype(np.float64) + bias)[None, :])[0]
            obs, reward, terminated, truncated, _ = env.step(int(rng.random() >= p[0]))
            total += reward
            done = terminated or truncated
        gym_returns.append(total)
        obs, _ = env.reset()
    env.close()
    compiled, _, _ = cc.linear_softmax_rollout("CartPole-v1", weights, bias, 20_000, seed=17)
    gym_returns = np.array(gym_returns)
    se = math.sqrt(gym_returns.var(ddof=1) / len(gym_returns) + compiled.var(ddof=1) / len(compiled))
    assert abs(gym_returns.mean() - compiled.mean()) < 4 * se, (gym_returns.mean(), compiled.mean(), se)
    assert se < 0.1 * compiled.mean()  # a test with teeth: episodes of ~100 steps, a standard error of a few


def test_rollout_checks_its_arguments():
    weights, bias = POLICIES["CartPole-v1"]
    with pytest.raises(McrlInputError, match="no compiled classic-control env 'Pendulum-v1'"):
        cc.linear_softmax_rollout("Pendulum-v1", weights, bias, 10)
    with pytest.raises(McrlInputError, match=r"shape \[2, 4\].*got shape \[3, 2\]"):
        cc.linear_softmax_rollout("CartPole-v1", *POLICIES["MountainCar-v0"], 10)
    with pytest.raises(McrlInputError, match="bias of length 2"):
        cc.linear_softmax_rollout("CartPole-v1", weights, [0.0], 10)
    with pytest.raises(McrlInputError, match="finite"):
        cc.linear_softmax_rollout("CartPole-v1", [[0.0, 0, 0, math.nan], [0.0] * 4], [0, 0], 10)
    with pytest.raises(McrlInputError, match="gamma"):
        cc.linear_softmax_rollout("CartPole-v1", weights, bias, 10, gamma=1.5)
    with pytest.raises(McrlInputError, match="n_episodes"):
        cc.linear_softmax_rollout("CartPole-v1", weights, bias, -1)
    empty = cc.linear_softmax_rollout("CartPole-v1", weights, bias, 0)
    assert [len(a) for a in empty] == [0, 0, 0]


# --------------------------------------------------------------------------------------- linear-softmax files


def write(tmp_path, name, document) -> str:
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return str(path)


def test_linear_softmax_file_loads_and_runs_in_the_compiled_rollout(tmp_path):
    weights, bias = POLICIES["CartPole-v1"]
    path = write(tmp_path, "cartpole.json", {"kind": "linear-softmax", "weights": weights, "bias": bias})
    assert is_linear_softmax_file(path)
    policy = load_linear_softmax(path)
    assert isinstance(policy, ObservationFunction)
    assert (policy.kind, policy.name, policy.input_dim) == ("linear-softmax", path, 4)
    w, b = policy.linear
    assert np.array_equal(w, weights) and np.array_equal(b, bias) and not w.flags.writeable
    obs = np.random.default_rng(0).normal(size=(5, 4))
    logits = obs @ np.array(weights).T + np.array(bias)
    expected = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    assert np.allclose(policy(obs), expected, rtol=1e-12)
    with pytest.raises(McrlInputError, match="dimension 4, these have dimension 3"):
        policy(obs[:, :3])
    from_file = cc.linear_softmax_rollout("CartPole-v1", *policy.linear, 100, seed=2)
    direct = cc.linear_softmax_rollout("CartPole-v1", weights, bias, 100, seed=2)
    assert np.array_equal(from_file[0], direct[0])
    old_style = ObservationFunction("f", "code", None, lambda o: o)  # the constructor's earlier calls still work
    assert old_style.linear is None


@pytest.mark.parametrize(("document", "problem"), [
    ({"weights": [[1.0, 2.0]], "bias": [0.0]}, 'no "kind"'),
    ({"kind": "softmax", "weights": [[1.0, 2.0]], "bias": [0.0]}, '"kind" is "softmax", not "linear-softmax"'),
    ({"kind": "linear-softmax", "weights": [[1.0, 2.0], [3.0]], "bias": [0.0, 0.0]},
     '"weights" is ragged: row 0 has 2 numbers, row 1 has 1'),
    ('{"kind": "linear-softmax", "weights": [[1.0, NaN]], "bias": [0.0]}', '"weights" row 0 entry 1 is nan'),
    ({"kind": "linear-softmax", "weights": [[1.0, 2.0], [3.0, 4.0]], "bias": [0.0]},
     '"bias" has 1 number, but "weights" has 2 rows'),
    ({"kind": "linear-softmax", "weights": [[1.0, "2"]], "bias": [0.0]},
     '"weights" row 0 entry 1 is "2", not a number'),
    ({"kind": "linear-softmax", "weights": [[1.0, True]], "bias": [0.0]}, "entry 1 is true, not a number"),
    ({"kind": "linear-softmax", "weights": [], "bias": []}, '"weights" is empty'),
    ({"kind": "linear-softmax", "weights": [[1.0]], "bias": [1e999]}, '"bias" entry 0 is inf'),
    ({"kind": "linear-softmax", "weights": [[1.0]]}, 'no "bias"'),
    ([1, 2], "must hold a JSON object, it holds an array"),
    ('{"kind": "linear-softmax", "weights": [[1.0]', "not valid JSON"),
    ('{"kind": "linear-softmax", "weights": [[1.0]], "bias": [0.0], "bias": [1.0]}',
     'the key "bias" appears twice in one JSON object'),
    ({"kind": "linear-softmax", "weights": [[1.0]], "bias": [0.0], "biases": [1.0]}, 'unknown key "biases"'),
    ({"kind": "linear-softmax", "weights": [[1e308]], "bias": [0.0]},
     '"weights" row 0 entry 0 is 1e+308, beyond +-1e+100, where the logits overflow float64'),
])
def test_bad_linear_softmax_files_are_one_line_naming_the_file(tmp_path, document, problem):
    path = write(tmp_path, "policy.json", document)
    with pytest.raises(McrlInputError) as error:
        load_linear_softmax(path, role="target")
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"target {path}: ") and problem in message, message


def test_is_linear_softmax_file_never_raises(tmp_path):
    good = {"kind": "linear-softmax", "weights": [[1.0]], "bias": [0.0]}
    assert is_linear_softmax_file(write(tmp_path, "good.JSON", good))
    assert not is_linear_softmax_file(write(tmp_path, "good.txt", good))  # not a .json path
    assert is_linear_softmax_file(write(tmp_path, "other.json", {"kind": "tabular"}))  # load_ says what is wrong
    assert not is_linear_softmax_file(write(tmp_path, "table.json", {"format": "mcrl.policy/1"}))
    assert not is_linear_softmax_file(write(tmp_path, "list.json", [good]))
    assert not is_linear_softmax_file(write(tmp_path, "broken.json", "{not json"))
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00")
    assert not is_linear_softmax_file(str(tmp_path / "binary.json"))
    (tmp_path / "folder.json").mkdir()
    assert not is_linear_softmax_file(str(tmp_path / "folder.json"))
    assert not is_linear_softmax_file(str(tmp_path / "missing.json"))
    assert not is_linear_softmax_file("stick20")
    assert not is_linear_softmax_file(None)
    with pytest.raises(McrlInputError, match="no such file"):
        load_linear_softmax(str(tmp_path / "missing.json"))


def test_a_file_of_another_kind_is_refused_as_a_linear_softmax_file(tmp_path):
    """``"kind": "linear"`` (a typo) was not taken for a linear-softmax file and went on to the policy tables,
    whose message was about the env's observations."""
    from mcrl.policies import load_function

    path = write(tmp_path, "policy.json", {"kind": "linear", "weights": [[1.0]], "bias": [0.0]})
    with pytest.raises(McrlInputError, match='"kind" is "linear", not "linear-softmax"'):
        load_function(path, role="policy")
