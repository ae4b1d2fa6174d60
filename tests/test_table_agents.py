"""The critic's audit on mcrl's own table environments, with a TD(0)-trained linear critic (issues 15 and 16).

Ground truths: the 1000-state walk's exact values ``v_pi`` and on-policy distribution ``mu`` from the dynamic
programming solvers; a critic's expected pooled bias is then ``sum_s mu(s) [C(s) - v_pi(s)]`` (every visited step
counts once, and ``mu`` is the share of steps in each state). The TD critic is semi-gradient TD(0) with state
aggregation (Sutton & Barto Example 9.2), whose values are flatter than the true ones: it overestimates the left end
of the walk and underestimates the right one (Figure 9.2), which Monte Carlo returns reveal.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_mcrl
from mcrl import blackjack_threshold_policy
from mcrl._core.errors import McrlInputError
from mcrl.envs import make, simulate
from mcrl.envs._table_agents import policy_table, rollout_table_agent
from mcrl.exact import evaluate_policy, expected_visits
from mcrl.features import parse_features, table_bounds
from mcrl.policies import uniform_policy
from mcrl.policies._functions import ObservationFunction
from mcrl.prediction import predict_approximate
from mcrl.prediction._agents import audit_critic, evaluate_agent

WALK = "mcrl/RandomWalk1000-v0"


def uniform(obs: np.ndarray) -> np.ndarray:
    """The walk's policy: its one action (the env draws the jump)."""
    return np.ones((len(obs), 1))


def stick20(obs: np.ndarray) -> np.ndarray:
    """Blackjack's stick-on-20 as actions of the observation (player sum, dealer card, usable ace)."""
    return np.where(obs[:, 0] >= 20, 0, 1)


@pytest.fixture(scope="module")
def walk():
    env = make(WALK)
    policy = uniform_policy(env.state_space, env.n_actions)
    visits = np.bincount(env.model.observation_index, weights=expected_visits(env.model, policy, 1.0),
                         minlength=env.state_space.n)
    return env, policy, evaluate_policy(env.model, policy).v, visits / visits.sum()


@pytest.fixture(scope="module")
def td_critic(walk):
    """Semi-gradient TD(0), 10 groups of 100 states, alpha 2e-4, 20,000 episodes: the critic as code of obs."""
    env, policy, _, _ = walk
    result = predict_approximate(env, policy, "aggregate:100", 20_000, algorithm="semi-gradient-td",
                                 step_size=2e-4, seed=1)
    low, high = table_bounds(env.state_space)
    features = parse_features("aggregate:100", low=low, high=high)
    return lambda obs: features.transform(obs) @ result.weights


def test_a_policy_function_becomes_the_table_it_describes():
    env = make("Blackjack-v1")
    table, problems = policy_table(ObservationFunction.of_callable(stick20, role="policy"), env)
    np.testing.assert_array_equal(table.probs, blackjack_threshold_policy(20).probs)
    assert problems == [None] * env.state_space.n
    halves, _ = policy_table(ObservationFunction.of_callable(lambda obs: np.full((len(obs), 2), 0.5),
                                                             role="policy"), env)
    np.testing.assert_array_equal(halves.probs, uniform_policy(env.state_space, 2).probs)
    n = env.state_space.n
    with pytest.raises(McrlInputError, match=rf"returned an array of shape \({n}, 3\) for the {n} states"):
        policy_table(ObservationFunction.of_callable(lambda obs: np.full((len(obs), 3), 1 / 3), role="policy"), env)
    _, problems = policy_table(ObservationFunction.of_callable(lambda obs: np.full(len(obs), 2), role="policy"), env)
    assert problems[0] == "it returned action 2; actions are integers in [0, 1]"


def test_a_policy_or_critic_may_answer_anything_where_the_episodes_never_go():
    # Blackjack never deals a player sum below 4: NaN there is fine; NaN at a sum of 19, which episodes reach, is not
    def nan_where(sums):
        def policy(obs):
            probs = np.where((obs[:, 0] < 20)[:, None], [0.0, 1.0], [1.0, 0.0])
            probs[np.isin(obs[:, 0], sums)] = np.nan
            return probs
        return ObservationFunction.of_callable(policy, role="policy")

    env = make("Blackjack-v1")
    critic = ObservationFunction.of_callable(lambda obs: np.where(obs[:, 0] < 4, np.nan, 0.0), role="critic")
    unreachable = rollout_table_agent(env, nan_where([0, 1, 2, 3]), 2000, seed=4, critic=critic)
    plain = rollout_table_agent(env, ObservationFunction.of_callable(stick20, role="policy"), 2000, seed=4)
    np.testing.assert_array_equal(unreachable.returns, plain.returns)
    with pytest.raises(McrlInputError, match=r", in state \[19\.0, [0-9.]+, [01]\.0\] \(which the episodes visit\): "
                                             r"the probabilities \[nan, nan\] are not finite"):
        rollout_table_agent(env, nan_where([19]), 2000, seed=4)
    inf_at_19 = ObservationFunction.of_callable(lambda obs: np.where(obs[:, 0] == 19, np.inf, 0.0), role="critic")
    with pytest.raises(McrlInputError, match=r"returned inf: values must be finite"):
        rollout_table_agent(env, ObservationFunction.of_callable(stick20, role="policy"), 2000, seed=4,
                            critic=inf_at_19)


def test_the_episodes_are_those_of_simulate_with_the_table(walk):
    env, policy, _, _ = walk
    got = rollout_table_agent(env, ObservationFunction.of_callable(uniform, role="policy"), 300, seed=9,
                              critic=ObservationFunction.of_callable(lambda obs: obs[:, 0], role="critic"))
    batch = simulate(env, policy, 300, seed=9)
    np.testing.assert_array_equal(got.lengths, np.diff(batch.offsets))
    np.testing.assert_array_equal(got.critic_t, batch.state.astype(float))  # the walk's observation is its state
    np.testing.assert_allclose(got.returns, np.add.reduceat(batch.reward, batch.offsets[:-1]))


@pytest.mark.parametrize("offset", [0.0, -0.1])
def test_an_exact_critic_with_an_offset_has_that_bias(walk, offset):
    env, _, v, _ = walk
    audit = audit_critic(WALK, uniform, lambda obs: v[obs[:, 0].astype(int)] + offset, 2000, seed=3)
    assert abs(audit.bias.value - offset) < 4 * audit.bias.standard_error
    assert abs(audit.start_bias.value - offset) < 4 * audit.start_bias.standard_error
    assert audit.verdict == ("underestimates" if offset else "consistent")


def test_the_audit_finds_the_td_critics_bias_at_both_ends(walk, td_critic):
    env, _, v, mu = walk
    audit = audit_critic(WALK, uniform, td_critic, 3000, seed=4)
    c = td_critic(np.arange(env.state_space.n, dtype=float)[:, None])
    expected = float(np.sum(mu * (c - v)))  # the pooled bias the audit should measure
    assert abs(audit.bias.value - expected) < 4 * audit.bias.standard_error
    low, high = audit.calibration[0], audit.calibration[-1]
    assert low["critic_mean"] > low["return_ci"][1]  # the lowest values overestimate (Figure 9.2, left end)
    assert high["critic_mean"] < high["return_ci"][0]  # the highest underestimate (right end)
    exact_critic = v[None, :]
    assert np.abs(c - exact_critic).max() > 0.15  # the TD critic is visibly off at the ends


def test_the_command_line_audits_a_table_env(walk, tmp_path):
    env, _, v, _ = walk
    np.save(tmp_path / "v.npy", v)
    (tmp_path / "agent.py").write_text(
        "import numpy as np\nfrom pathlib import Path\n\nV = np.load(Path(__file__).parent / 'v.npy')\n\n\n"
        "def policy(obs):\n    return np.ones((len(obs), 1))\n\n\n"
        "def critic(obs):\n    return V[obs[:, 0].astype(int)] + 0.2\n")
    status, out, err = run_mcrl("audit", WALK, "--policy", f"{tmp_path / 'agent.py'}:policy", "--critic",
                                f"{tmp_path / 'agent.py'}:critic", "--episodes", 3000, "--max-bias", 0.05, "--json")
    document = json.loads(out)
    assert status == 1 and document["verdict"] == "overestimates" and not document["max_bias"]["within"], err
    assert abs(document["bias"]["value"] - 0.2) < 4 * document["bias"]["standard_error"]
    status, out, err = run_mcrl("audit", WALK, "--policy", f"{tmp_path / 'agent.py'}:policy", "--critic",
                                f"{tmp_path / 'agent.py'}:nothing", "--episodes", 10)
    assert status == 2 and err.startswith("error: ") and err.count("\n") == 1


def test_the_start_value_of_a_policy_function_on_a_table_env(walk):
    env, policy, v, _ = walk
    result = evaluate_agent(WALK, uniform, 2000, seed=5)
    batch = simulate(env, policy, 2000, seed=5)
    assert result.value == float(np.add.reduceat(batch.reward, batch.offsets[:-1]).mean())
    assert abs(result.value - v[500]) < 4 * result.standard_error and "table envs" in result.notes[0]
    stopped = evaluate_agent(WALK, uniform, 50_000, seed=5, precision=0.05)
    assert stopped.interval_method == "confidence-sequence" and (stopped.interval[1] - stopped.interval[0]) / 2 <= 0.05
    assert len(stopped.episodes.returns) % 1000 == 0 and len(stopped.episodes.returns) < 50_000


def test_an_audit_on_a_table_env_says_it_ran_in_this_process_without_the_executor():
    from mcrl._core.executors import LocalExecutor
    from mcrl.prediction._agents import audit_critic

    critic = lambda obs: np.zeros(len(obs))  # noqa: E731
    with LocalExecutor(1) as executor:
        audit = audit_critic("Blackjack-v1", stick20, critic, 500, seed=1, executor=executor)
    assert audit.evaluation.notes[-1].startswith("Blackjack-v1 is one of mcrl's table envs")
    assert audit.evaluation.notes[-1].endswith("(no vector env, and the executor was not used)")


def test_the_gymnasium_backend_is_not_ignored_on_a_table_env():
    """--backend gymnasium asks for Gymnasium's own env: a table env's code policy is then not simulated as the
    table (it was, silently); Blackjack's Tuple observations are refused by the vector path, saying why."""
    from mcrl.prediction._agents import evaluate_agent

    def stick20(obs):
        return (obs[:, 0] < 20).astype(np.int64)

    assert evaluate_agent("Blackjack-v1", stick20, 50, backend="auto").notes  # the table path, with its note
    with pytest.raises(McrlInputError, match=r"Tuple of Discrete is a table env's observation: run it without "
                                             r"--backend gymnasium"):
        evaluate_agent("Blackjack-v1", stick20, 50, backend="gymnasium")


def test_how_a_table_env_ran_the_policy_is_a_note_not_a_warning(tmp_path):
    (tmp_path / "agent.py").write_text("import numpy as np\n\n\ndef stick20(obs):\n"
                                       "    return (obs[:, 0] < 20).astype(np.int64)\n")
    status, _, stderr = run_mcrl("predict", "Blackjack-v1", "--policy", f"{tmp_path / 'agent.py'}:stick20",
                                 "--episodes", 100, "--json")
    assert status == 0 and "warning" not in stderr
    assert stderr.startswith("note: Blackjack-v1 is one of mcrl's table envs")


def test_sub_envs_on_a_table_env_are_refused_with_the_reason(tmp_path):
    (tmp_path / "agent.py").write_text("import numpy as np\n\n\ndef stick20(obs):\n"
                                       "    return (obs[:, 0] < 20).astype(np.int64)\n\n\n"
                                       "def zero(obs):\n    return np.zeros(len(obs))\n")
    policy, critic = f"{tmp_path / 'agent.py'}:stick20", f"{tmp_path / 'agent.py'}:zero"
    why = ("--envs does not apply with Blackjack-v1, one of mcrl's table envs: the policy is read as a table at every "
           "state and simulated by the compiled kernel, in no vector env")
    for args in (["predict", "Blackjack-v1", "--policy", policy], ["audit", "Blackjack-v1", "--policy", policy,
                                                                    "--critic", critic]):
        status, stdout, stderr = run_mcrl(*args, "--envs", 4, "--episodes", 50, "--json")
        assert (status, stdout, stderr) == (2, "", f"error: {why}\n")
    status, _, _ = run_mcrl("audit", "Blackjack-v1", "--policy", policy, "--critic", critic, "--episodes", 50, "--json")
    assert status == 0  # without --envs: the table path
