"""The generic Gymnasium path: spaces, P-table compilation, rollouts, episode source, errors."""

import dataclasses

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from scipy import stats

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_streams
from mcrl.envs import make
from mcrl.envs._base import DEFAULT_MAX_STEPS
from mcrl.envs._gymnasium import (
    GymnasiumEpisodeSource,
    has_only_bookkeeping_wrappers,
    make_gymnasium_env,
    rollout_gymnasium,
)
from mcrl.envs._rollouts import simulate
from mcrl.policies._tabular import TabularPolicy, deterministic_policy, uniform_policy

K_SE = 4.0
"""Mean comparisons pass when |z| < 4 (two-sided level ~6e-5)."""
KS_LEVEL = 1e-4
"""Distribution comparisons pass when the two-sample Kolmogorov-Smirnov p-value exceeds this."""

LEFT, DOWN, RIGHT, UP = 0, 1, 2, 3  # FrozenLake's actions
FROZEN_LAKE_GOOD = [LEFT, UP, UP, UP, LEFT, LEFT, LEFT, LEFT, UP, DOWN, LEFT, LEFT, LEFT, RIGHT, DOWN, LEFT]
"""An optimal policy of slippery 4x4 FrozenLake (success ~0.74, ~10% of episodes hit the 100-step limit)."""


def episode_returns(batch) -> np.ndarray:
    return np.add.reduceat(batch.reward, batch.offsets[:-1])


def z_score(x, y) -> float:
    """Welch's z for the difference of two sample means (0 when both samples are constant and equal)."""
    se = np.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y))
    diff = x.mean() - y.mean()
    return 0.0 if se == 0 and diff == 0 else diff / se


def assert_same_distribution(x, y, what):
    assert abs(z_score(x, y)) < K_SE, f"{what}: means {x.mean()} vs {y.mean()}"
    assert stats.ks_2samp(x, y, method="asymp").pvalue > KS_LEVEL, f"{what}: distributions differ"


def outcome_rows(model, s, a):
    """The outcomes ``(p, s', r, terminated)`` of pair (s, a), p rounded to 12 digits (1/3 is not exact)."""
    k = model.outcomes(s, a)
    return [(round(float(p), 12), int(s2), float(r), bool(d)) for p, s2, r, d in
            zip(model.prob[k], model.next_state[k], model.reward[k], model.terminated[k], strict=True)]


def taxi_state(row, col, passenger, destination):
    """Taxi's observation: ((row * 5 + col) * 5 + passenger) * 4 + destination (its docstring's encoding)."""
    return ((row * 5 + col) * 5 + passenger) * 4 + destination


# --------------------------------------------------------------------------------------------------------------
# Spaces, limits and the compiled P tables


def test_frozen_lake_spaces_limit_and_model():
    env = make("FrozenLake-v1")
    assert env.state_space.n == 16 and env.n_actions == 4 and env.max_steps == 100
    assert env.action_names == ("left", "down", "right", "up")
    assert env.has_compiled and env.gymnasium_factory is not None
    np.testing.assert_array_equal(env.model.initial_probs, np.eye(16)[0])
    third = round(1 / 3, 12)
    # LEFT from the corner slips UP, LEFT or DOWN (listed in that order): two walls, one move to state 4
    assert outcome_rows(env.model, 0, LEFT) == [(third, 0, 0.0, False), (third, 0, 0.0, False),
                                                (third, 4, 0.0, False)]
    # RIGHT next to the goal: slips DOWN (wall, stays), reaches the goal (+1, end) or slips UP to 10
    assert outcome_rows(env.model, 14, RIGHT) == [(third, 14, 0.0, False), (third, 15, 1.0, True),
                                                  (third, 10, 0.0, False)]
    assert outcome_rows(env.model, 1, DOWN)[1] == (third, 5, 0.0, True)  # hole at 5


def test_frozen_lake_options_reach_gymnasium():
    env = make("FrozenLake-v1", is_slippery=False, max_episode_steps=7)
    assert env.max_steps == 7 and env.options == {"is_slippery": False, "max_episode_steps": 7}
    assert outcome_rows(env.model, 0, DOWN) == [(1.0, 4, 0.0, False)]
    assert make("FrozenLake-v1", map_name="8x8").state_space.n == 64


def test_cliff_walking_cliff_and_goal():
    env = make("CliffWalking-v1")
    assert env.state_space.n == 48 and env.max_steps == DEFAULT_MAX_STEPS  # CliffWalking has no TimeLimit
    assert env.action_names == ("up", "right", "down", "left")
    np.testing.assert_array_equal(env.model.initial_probs, np.eye(48)[36])
    assert outcome_rows(env.model, 36, 1) == [(1.0, 36, -100.0, False)]  # right from the start: the cliff
    assert outcome_rows(env.model, 24, 1) == [(1.0, 25, -1.0, False)]
    assert outcome_rows(env.model, 35, 2) == [(1.0, 47, -1.0, True)]  # down into the goal


def test_taxi_rewards_and_start_distribution():
    env = make("Taxi-v4")
    assert env.state_space.n == 500 and env.n_actions == 6 and env.max_steps == 200
    starts = np.flatnonzero(env.model.initial_probs)
    assert len(starts) == 25 * 4 * 3  # passenger at one of 4 stops, destination another
    np.testing.assert_allclose(env.model.initial_probs[starts], 1 / 300)
    pickup, dropoff = 4, 5
    assert outcome_rows(env.model, taxi_state(0, 0, 0, 1), pickup) == [(1.0, taxi_state(0, 0, 4, 1), -1.0, False)]
    assert outcome_rows(env.model, taxi_state(0, 4, 4, 1), dropoff) == [(1.0, taxi_state(0, 4, 1, 1), 20.0, True)]
    assert outcome_rows(env.model, taxi_state(2, 2, 0, 1), pickup) == [(1.0, taxi_state(2, 2, 0, 1), -10.0, False)]


def test_fickle_taxi_has_no_model():
    env = make("Taxi-v4", fickle_passenger=True)
    assert env.model is None and not env.has_compiled and env.gymnasium_factory is not None


def test_blackjack_on_the_generic_path_has_no_model():
    env = make_gymnasium_env("Blackjack-v1")
    assert env.state_space.sizes == (32, 11, 2) and env.state_space.is_tuple
    assert env.model is None and not env.has_compiled and env.action_names == ("stick", "hit")


def test_wrappers_that_change_dynamics_block_compilation():
    plain = gymnasium.make("FrozenLake-v1")
    assert has_only_bookkeeping_wrappers(plain)
    assert not has_only_bookkeeping_wrappers(gymnasium.wrappers.TransformReward(plain, lambda r: 2 * r))


# --------------------------------------------------------------------------------------------------------------
# Rollouts on the real env


def test_rollout_shapes_and_flags():
    env = make("FrozenLake-v1")
    batch = simulate(env, uniform_policy(env.state_space, 4), 300, seed=1, backend="gymnasium")
    assert batch.n_episodes == 300 and len(batch.offsets) == 301 and batch.n_steps == batch.lengths.sum()
    last = np.zeros(batch.n_steps, bool)
    last[batch.offsets[1:] - 1] = True
    assert ((batch.terminated | batch.truncated) == last).all()
    assert not (batch.terminated & batch.truncated).any()
    np.testing.assert_allclose(batch.behavior_logp, np.log(0.25))
    assert batch.state.min() >= 0 and batch.state.max() < 16
    assert (batch.state[batch.offsets[:-1]] == 0).all()


def test_truncation_at_the_time_limit_and_at_max_steps():
    env = make("FrozenLake-v1", is_slippery=False)
    walls = deterministic_policy(env.state_space, np.full(16, LEFT), 4, "left")  # stays in the corner forever
    for backend in ("gymnasium", "compiled"):
        batch = simulate(env, walls, 5, seed=0, backend=backend)
        assert (batch.lengths == 100).all() and batch.n_truncated == 5 and not batch.terminated.any()
        assert (batch.state == 0).all() and (batch.reward == 0).all()
        cut = simulate(env, walls, 5, seed=0, backend=backend, max_steps=10)
        assert (cut.lengths == 10).all() and cut.n_truncated == 5
    # the real env's TimeLimit still cuts at 100 when mcrl's own limit is higher
    longer = simulate(env, walls, 3, seed=0, backend="gymnasium", max_steps=1000)
    assert (longer.lengths == 100).all() and longer.n_truncated == 3
    short = make("FrozenLake-v1", is_slippery=False, max_episode_steps=3)
    assert (simulate(short, walls, 4, seed=0, backend="gymnasium").lengths == 3).all()


def test_rollout_records_exactly_what_the_env_did():
    """Replay the rollout's env seed on a fresh env: observations and rewards must match step for step."""
    env = make_gymnasium_env("Blackjack-v1")
    stick = deterministic_policy(env.state_space, np.zeros(env.state_space.n, int), 2, "stick")
    stream = spawn_streams(9, 1)[0]
    seed = int(spawn_streams(9, 1)[0].env.integers(2**63))
    batch = rollout_gymnasium(env, stick, 50, stream, env.max_steps)
    replay = gymnasium.make("Blackjack-v1")
    observations, rewards = [], []
    for i in range(50):
        obs, _ = replay.reset(seed=seed if i == 0 else None)
        observations.append(obs)
        rewards.append(replay.step(0)[1])
    assert (batch.lengths == 1).all() and batch.terminated.all()
    assert [env.state_space.observation(s) for s in batch.state] == observations
    np.testing.assert_array_equal(batch.reward, rewards)


def test_rollout_is_deterministic_given_the_seed():
    env = make("Taxi-v4")
    policy = uniform_policy(env.state_space, 6)
    a = simulate(env, policy, 20, seed=3, backend="gymnasium")
    b = simulate(env, policy, 20, seed=3, backend="gymnasium")
    c = simulate(env, policy, 20, seed=4, backend="gymnasium")
    for name in ("offsets", "state", "action", "reward", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.state[:50], c.state[:50])


def test_undefined_state_is_an_error_naming_it():
    env = make("FrozenLake-v1")
    defined = np.ones(16, bool)
    defined[4] = False
    policy = TabularPolicy(np.full((16, 4), 0.25), defined, env.state_space, "partial")
    down = deterministic_policy(env.state_space, np.full(16, DOWN), 4, "down", defined)
    with pytest.raises(McrlInputError, match="^policy down does not define state 4$"):
        simulate(env, down, 200, seed=0, backend="gymnasium")
    with pytest.raises(McrlInputError, match="policy partial does not define state 4"):
        simulate(env, policy, 200, seed=0, backend="gymnasium")


# --------------------------------------------------------------------------------------------------------------
# The compiled P table has the Gymnasium env's return distribution, truncation included


@pytest.fixture(scope="module")
def frozen_lake_good():
    """FrozenLake-v1 with the good policy: the env, the policy, and 2500 episodes on the real env."""
    env = make("FrozenLake-v1")
    good = deterministic_policy(env.state_space, FROZEN_LAKE_GOOD, 4, "good")
    return env, good, simulate(env, good, 2500, seed=202, backend="gymnasium")


def assert_compiled_matches(compiled, real, what):
    assert_same_distribution(episode_returns(compiled), episode_returns(real), f"{what} returns")
    assert_same_distribution(compiled.lengths, real.lengths, f"{what} lengths")
    truncated = [b.truncated[b.offsets[1:] - 1].astype(float) for b in (compiled, real)]
    assert abs(z_score(*truncated)) < K_SE, f"{what}: truncation rates differ"


def test_frozen_lake_compiled_matches_gymnasium_under_a_uniform_policy():
    env = make("FrozenLake-v1")
    uniform = uniform_policy(env.state_space, 4)
    compiled = simulate(env, uniform, 3000, seed=101, backend="compiled")
    real = simulate(env, uniform, 3000, seed=202, backend="gymnasium")
    assert_compiled_matches(compiled, real, "uniform")


def test_frozen_lake_compiled_matches_gymnasium_with_truncations(frozen_lake_good):
    env, good, real = frozen_lake_good
    assert real.n_truncated > 100  # ~10% of the episodes reach the 100-step limit
    assert_compiled_matches(simulate(env, good, 2500, seed=101, backend="compiled"), real, "good")


def test_the_comparison_detects_a_missing_time_limit(frozen_lake_good):
    """Power check: the same comparison fails against a compiled run without FrozenLake's 100-step limit."""
    env, good, real = frozen_lake_good
    without_limit = dataclasses.replace(env, max_steps=10_000, gymnasium_factory=None)
    unlimited = simulate(without_limit, good, 2500, seed=101, backend="compiled")
    with pytest.raises(AssertionError):
        assert_compiled_matches(unlimited, real, "unlimited")
    assert abs(z_score(episode_returns(unlimited), episode_returns(real))) > K_SE


@pytest.mark.parametrize("options", [{}, {"is_rainy": True}])
def test_taxi_compiled_matches_gymnasium_under_a_uniform_policy(options):
    env = make("Taxi-v4", **options)
    policy = uniform_policy(env.state_space, 6)
    compiled = simulate(env, policy, 400, seed=303, backend="compiled")
    real = simulate(env, policy, 400, seed=404, backend="gymnasium")
    assert_same_distribution(episode_returns(compiled), episode_returns(real), "returns")
    assert_same_distribution(compiled.lengths, real.lengths, "lengths")
    assert compiled.lengths.max() == real.lengths.max() == 200


def test_deterministic_cliff_walking_gives_identical_episodes_on_both_backends():
    """CliffWalking has no randomness of its own, and both backends draw one uniform per stochastic action from
    the same policy stream: the episodes, cliff falls and truncations included, must be identical."""
    env = make("CliffWalking-v1", max_episode_steps=100)
    policy = uniform_policy(env.state_space, 4)
    compiled = simulate(env, policy, 300, seed=7, backend="compiled")
    real = simulate(env, policy, 300, seed=7, backend="gymnasium")
    for name in ("offsets", "state", "action", "reward", "terminated", "truncated", "behavior_logp"):
        np.testing.assert_array_equal(getattr(compiled, name), getattr(real, name))
    assert (real.reward == -100).any() and real.n_truncated > 0


# --------------------------------------------------------------------------------------------------------------
# One episode at a time


def one_hot(action, n_states=16, n_actions=4):
    probs = np.zeros((n_states, n_actions))
    probs[:, action] = 1.0
    return probs


def test_episode_source_follows_a_changing_table():
    env = make("FrozenLake-v1", is_slippery=False)
    with GymnasiumEpisodeSource(env, spawn_streams(0, 1)[0]) as source:
        down = source.episode(one_hot(DOWN))
        np.testing.assert_array_equal(down.states, [0, 4, 8])  # 12 is a hole
        np.testing.assert_array_equal(down.actions, [DOWN] * 3)
        np.testing.assert_array_equal(down.rewards, [0, 0, 0])
        np.testing.assert_array_equal(down.terminated, [False, False, True])
        assert not down.truncated.any()
        left = source.episode(one_hot(LEFT))
        assert len(left.states) == 100 and left.truncated[-1] and not left.terminated.any()
        uniform = source.episode(np.full((16, 4), 0.25))
        assert len(uniform.states) == len(uniform.actions) == len(uniform.rewards) >= 1


def test_episode_source_exploring_starts_cover_states_and_actions():
    env = make("FrozenLake-v1", is_slippery=False)
    starts, first_actions = set(), set()
    with GymnasiumEpisodeSource(env, spawn_streams(1, 1)[0], max_steps=5) as source:
        for _ in range(300):
            episode = source.episode(one_hot(LEFT), exploring_start=True)
            starts.add(int(episode.states[0]))
            first_actions.add(int(episode.actions[0]))
            assert (episode.actions[1:] == LEFT).all() and len(episode.states) <= 5
    # the non-terminal cells reachable from the start on the deterministic 4x4 map (holes 5, 7, 11, 12; goal 15)
    assert starts == {0, 1, 2, 3, 4, 6, 8, 9, 10, 13, 14}
    assert first_actions == {0, 1, 2, 3}


def test_episode_source_errors():
    stream = spawn_streams(0, 1)[0]
    with GymnasiumEpisodeSource(make_gymnasium_env("Blackjack-v1"), stream) as source:
        with pytest.raises(McrlInputError, match="exploring starts need a transition table"):
            source.episode(np.full((704, 2), 0.5), exploring_start=True)
        with pytest.raises(McrlInputError, match=r"shape \(16, 2\), expected \(704, 2\)"):
            source.episode(np.full((16, 2), 0.5))
    with pytest.raises(McrlInputError, match="no Gymnasium version"):
        GymnasiumEpisodeSource(make("mcrl/RandomWalk-v0"), stream)


# --------------------------------------------------------------------------------------------------------------
# Errors


class BoxActionEnv(gymnasium.Env):
    """A finite-observation env with continuous actions, which mcrl must refuse."""

    observation_space = spaces.Discrete(3)
    action_space = spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        return 0, 0.0, True, False, {}


if "mcrl_test/BoxAction-v0" not in gymnasium.registry:
    gymnasium.register(id="mcrl_test/BoxAction-v0", entry_point=BoxActionEnv)


def one_line_error(function, *args, **kwargs) -> str:
    with pytest.raises(McrlInputError) as info:
        function(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message and message
    return message


@pytest.mark.parametrize("env_id", ["CartPole-v1", "MountainCar-v0"])
def test_continuous_observations_are_refused(env_id):
    message = one_line_error(make, env_id)
    assert message.startswith(f"{env_id}: observations are Box of shape (")
    assert "need Discrete or a Tuple of Discrete" in message and f"mcrl predict {env_id} --policy agent.py" in message


def test_continuous_actions_are_refused():
    message = one_line_error(make, "mcrl_test/BoxAction-v0")
    assert message.startswith("mcrl_test/BoxAction-v0: action space Box(")
    assert "mcrl needs a Discrete action space" in message


@pytest.mark.filterwarnings("ignore:.*Taxi-v3 is out of date")
def test_unknown_ids():
    assert one_line_error(make, "NoSuchEnv-v0").startswith("unknown environment 'NoSuchEnv-v0'")
    assert "close matches: FrozenLake-v1" in one_line_error(make, "Frozenlake-v1")
    assert "Taxi-v4" in one_line_error(make, "Taxi-v3")  # deprecated in Gymnasium 1.x


def test_bad_gymnasium_options_name_the_option():
    assert one_line_error(make, "FrozenLake-v1", foo=1) == "FrozenLake-v1: unknown option 'foo'"
    message = one_line_error(make, "FrozenLake-v1", map_name="9x9")
    assert message.startswith("FrozenLake-v1: gymnasium.make rejected option map_name='9x9'")
    message = one_line_error(make, "FrozenLake-v1", max_episode_steps=2.5)
    assert message.startswith("FrozenLake-v1: gymnasium.make rejected option max_episode_steps=2.5")


def test_a_non_positive_max_episode_steps_removes_the_time_limit_as_in_gymnasium():
    assert make("FrozenLake-v1", max_episode_steps=-1).max_steps == DEFAULT_MAX_STEPS


def test_generic_env_without_a_table_refuses_the_compiled_backend():
    assert "has no compiled simulator" in one_line_error(make, "Taxi-v4", backend="compiled",
                                                         fickle_passenger=True)


def test_max_steps_above_the_time_limit_is_capped_on_both_backends():
    env = make("FrozenLake-v1")
    policy = uniform_policy(env.state_space, env.n_actions)
    for backend in ("compiled", "gymnasium"):
        batch = simulate(env, policy, 200, seed=1, backend=backend, max_steps=10_000)
        assert batch.lengths.max() <= env.max_steps == 100


class NeedsAMissingModule(gymnasium.Env):
    """An env whose constructor imports what is not installed (as tabular/Blackjack-v0 imports jax)."""

    def __init__(self):
        import mcrl_test_module_that_is_not_installed  # noqa: F401


def test_an_env_whose_dependency_is_missing_is_one_line():
    """tabular/Blackjack-v0, which mcrl suggests for a misspelled Blackjack, gave ModuleNotFoundError: jax."""
    gymnasium.register("mcrl-test/NeedsAMissingModule-v0", entry_point=NeedsAMissingModule)
    try:
        with pytest.raises(McrlInputError, match="mcrl-test/NeedsAMissingModule-v0: Gymnasium cannot make it here: "
                                                 "it needs the module 'mcrl_test_module_that_is_not_installed'"):
            make("mcrl-test/NeedsAMissingModule-v0")
    finally:
        gymnasium.registry.pop("mcrl-test/NeedsAMissingModule-v0", None)
