import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import Stream, spawn_streams
from mcrl.control._gymnasium import play_block
from mcrl.control._schedules import EpsilonSchedule
from mcrl.control._tabular import ReturnSums as _Sums
from mcrl.control._tabular import compiled_block_runner, length_bins
from mcrl.runs._learners import mc_exploring_starts, mc_off_policy, mc_on_policy
from twins.control import tabular_block_runner_reference

OPTIMAL_CORRIDOR_V = np.array([-4.0, -3.0, -2.0, -1.0])


@pytest.mark.parametrize("algorithm", [0, 1, 2])
@pytest.mark.parametrize("fixture", ["corridor_env", "infinite_variance_env"])
@pytest.mark.parametrize("max_steps", [60, 300])  # 300: long episodes outgrow the kernel's 64-step buffers
def test_kernel_matches_python_twin_bit_for_bit(algorithm, fixture, max_steps, request):
    env = request.getfixturevalue(fixture)
    schedule = EpsilonSchedule("inverse", 0.5, 20.0)
    sums = _Sums.zeros(env.state_space.n, env.n_actions)
    sums.num[:, 1], sums.den[:, :] = -20.0, 1.0  # a snapshot preferring "left": corridor episodes loop
    compiled_stream, twin_stream = spawn_streams(9, 1)[0], spawn_streams(9, 1)[0]
    compiled = compiled_block_runner(env, algorithm, schedule, 0.95, max_steps)(sums, compiled_stream, 300, 7)
    twin = tabular_block_runner_reference(env.kernel_params, algorithm, schedule, 0.95, max_steps)(sums, twin_stream,
                                                                                                  300, 7)
    if fixture == "corridor_env" and max_steps == 300:
        assert compiled[5] > 0  # some episodes ran to 300 steps, past the first buffer
    for a, b in zip(compiled, twin, strict=True):
        np.testing.assert_array_equal(a, b)


def test_exploring_starts_solves_the_corridor(corridor_env):
    result = mc_exploring_starts(corridor_env, 4000, seed=1, round_size=100)
    assert result.policy.greedy_actions().tolist() == [1, 1, 1, 1]
    # Q averages returns of every policy on the way; the last step's return is always exactly -1.
    assert result.q[3, 1] == -1.0


def test_on_policy_glie_finds_the_optimal_policy(corridor_env):
    schedule = EpsilonSchedule("inverse", 1.0, 50.0)
    result = mc_on_policy(corridor_env, 5000, schedule=schedule, seed=2, round_size=100)
    assert result.policy.greedy_actions().tolist() == [1, 1, 1, 1]
    assert result.curve_return[-1] > result.curve_return[0]


def test_off_policy_weighted_is_recovers_optimal_q(corridor_env):
    result = mc_off_policy(corridor_env, 5000, schedule=EpsilonSchedule("constant", 0.3), seed=3, round_size=100)
    assert result.policy.greedy_actions().tolist() == [1, 1, 1, 1]
    # Returns counted while the greedy target was still wrong keep Q above |v*| near the start; the last two
    # states are reached only through optimal tails once the target is right there.
    assert result.q[3, 1] == -1.0
    assert abs(result.q[2, 1] - OPTIMAL_CORRIDOR_V[2]) < 0.01


class ScriptedDraws:
    """A generator stand-in whose ``random()`` returns the given numbers in order."""

    def __init__(self, *values):
        self.values = list(values)

    def random(self):
        return self.values.pop(0)


@pytest.mark.parametrize("second_action, expected_w0", [(0, 1.0 / 0.75), (1, 0.0)])
def test_off_policy_trace_follows_the_greedy_policy_the_episode_was_played_with(second_action, expected_w0):
    # Two states, two actions, epsilon 0.5 (b = 0.75 for the greedy action, 0.25 for the other). The snapshot has
    # Q(0, 0) = -5, Q(1, 0) = -10 and action 1 untried in both. The episode takes the greedy action 0 in state 0,
    # then in state 1 action `second_action` with reward 0, and ends. Going backwards, (1, a) gets W = 1. If a = 0
    # (greedy when played) W becomes 1 / 0.75 for (0, 0). If a = 1 (exploratory) the trace stops, although its own
    # return of 0 has just made action 1 greedy in state 1: the book's box would go on with W = 1 / 0.25 = 4.
    sums = _Sums.zeros(2, 2)
    sums.num[0, 0], sums.num[1, 0], sums.den[:, 0] = -5.0, -10.0, 1.0
    draws = ScriptedDraws(0.9, 0.9 if second_action == 0 else 0.4)  # u < eps explores: a = int(u / eps * 2)

    def step(obs, a, gen):
        return (1, -1.0, False, False) if obs == 0 else (0, 0.0, True, False)

    dnum, dden, dvisits, *_ = play_block(
        sums, Stream(None, draws), 1, 0, algorithm=2, schedule=EpsilonSchedule("constant", 0.5), gamma=1.0,
        max_steps=10, reset=lambda gen: 0, exploring_start=None, step=step)
    assert dden[1, second_action] == 1.0 and dnum[1, second_action] == 0.0
    assert dden[0, 0] == expected_w0 and dnum[0, 0] == -expected_w0
    assert dvisits.sum() == (2 if second_action == 0 else 1)


def test_off_policy_learns_example_5_5(infinite_variance_env):
    # Uniform behaviour; the greedy target settles on "left" (value 1). Returns of 0 counted while "right" was
    # still greedy pull Q(s, left) below 1, and later returns (all 1) push it back up.
    result = mc_off_policy(infinite_variance_env, 2000, schedule=EpsilonSchedule("constant", 1.0), seed=4,
                           round_size=100)
    assert result.policy.greedy_actions()[0] == 0
    assert 0.9 < result.q[0, 0] <= 1.0 and result.q[0, 1] == 0.0


@pytest.mark.parametrize("learner", [mc_exploring_starts, mc_on_policy, mc_off_policy])
def test_same_q_with_one_or_two_threads(corridor_env, learner):
    one = learner(corridor_env, 20_000, seed=8, threads=1, n_streams=4, round_size=500)
    two = learner(corridor_env, 20_000, seed=8, threads=2, n_streams=4, round_size=500)
    np.testing.assert_array_equal(one.q, two.q)
    np.testing.assert_array_equal(one.visits, two.visits)
    np.testing.assert_array_equal(one.curve_return, two.curve_return)
    np.testing.assert_array_equal(one.length_histogram, two.length_histogram)
    np.testing.assert_array_equal(one.pair_return_moments, two.pair_return_moments)
    np.testing.assert_array_equal(one.q_standard_error, two.q_standard_error)


def test_one_stream_is_the_textbook_algorithm(corridor_env):
    # With one stream and one round the run is a single block from an empty table: the twin's result.
    result = mc_on_policy(corridor_env, 300, seed=5, n_streams=1, round_size=300)
    runner = tabular_block_runner_reference(corridor_env.kernel_params, 1, EpsilonSchedule(), 1.0,
                                            corridor_env.max_steps)
    twin = runner(_Sums.zeros(4, 2), spawn_streams(5, 1)[0], 300, 0)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(result.q, np.where(twin[1] > 0, twin[0] / twin[1], np.nan))


def test_schedules():
    assert EpsilonSchedule("inverse", 0.5, 10.0)(10) == pytest.approx(0.25)
    assert EpsilonSchedule("exponential", 1.0, 1.0, 0.05)(100) == 0.05
    assert EpsilonSchedule("constant", 0.2)(10**9) == 0.2


@pytest.mark.parametrize("call, message", [
    (lambda env: mc_on_policy(env, 0), "episodes"),
    (lambda env: mc_on_policy(env, 10, gamma=-0.1), "gamma"),
    (lambda env: mc_on_policy(env, 10, schedule=EpsilonSchedule("constant", 1.5)), "epsilon"),
    (lambda env: mc_on_policy(env, 10, schedule=EpsilonSchedule("sometimes", 0.1)), "schedule"),
    (lambda env: mc_off_policy(env, 10, schedule=EpsilonSchedule("constant", 0.0)), "soft"),
    (lambda env: mc_exploring_starts(env, 10, max_steps=0), "max_steps"),
])
def test_bad_options(corridor_env, call, message):
    with pytest.raises(McrlInputError, match=message):
        call(corridor_env)


# ------------------------------------------------------------------------------ episode lengths and return moments


@pytest.mark.parametrize("algorithm", [0, 1, 2])
def test_long_episodes_fall_in_the_overflow_bin_in_kernel_and_twin(corridor_env, algorithm):
    # A snapshot preferring "left" in every state: greedy episodes loop in state 0 until the 5000-step limit.
    sums = _Sums.zeros(4, 2)
    sums.num[:, 1], sums.den[:, :] = -1e6, 1.0
    schedule = EpsilonSchedule("constant", 0.05)
    compiled = compiled_block_runner(corridor_env, algorithm, schedule, 1.0, 5000)(sums, spawn_streams(4, 1)[0], 12, 0)
    twin = tabular_block_runner_reference(corridor_env.kernel_params, algorithm, schedule, 1.0, 5000)(
        sums, spawn_streams(4, 1)[0], 12, 0)
    for a, b in zip(compiled, twin, strict=True):
        np.testing.assert_array_equal(a, b)
    lengths, longest_overflow = compiled[8], compiled[9]
    assert len(lengths) == length_bins(5000) == 4098 and lengths.sum() == 12 and lengths[0] == 0
    assert lengths[-1] > 0 and longest_overflow > 4096  # some episodes ran past 4096 steps
    assert compiled[5] == 0 or longest_overflow == 5000  # a truncated episode is 5000 steps long


def test_length_histogram_counts_every_episode(corridor_env):
    result = mc_on_policy(corridor_env, 3000, seed=6, round_size=100, n_streams=2, max_steps=12)
    h = result.length_histogram
    assert len(h) == 14 and h.sum() == 3000 and h[-1] == 0  # 12 < 4096 steps: no overflow bin in use
    assert np.arange(14) @ h == result.n_steps
    assert h[12] == result.n_truncated  # an episode of 12 steps here cannot have ended: the corridor needs 4
    assert result.max_length == int(np.flatnonzero(h)[-1]) and h[:4].sum() == 0  # shortest: 4 steps


@pytest.mark.parametrize("learner", [mc_exploring_starts, mc_on_policy, mc_off_policy])
def test_moment_snapshots_are_the_sums_of_the_shorter_run(corridor_env, learner):
    # 130 rounds of 2 x 10 episodes on a [4, 2] table: thinned from 64 to 32 snapshots at round 64, stride 2,
    # then to 32 again at round 128 (stride 4); the run's end is added as the last snapshot.
    result = learner(corridor_env, 2600, seed=7, n_streams=2, round_size=10)
    episodes = result.checkpoint_episodes
    assert episodes.tolist() == [80 * k for k in range(1, 33)] + [2600]
    assert result.pair_return_moments.shape == (33, 4, 2, 3)
    final = result.pair_return_moments[-1]
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(np.where(final[..., 0] > 0, final[..., 1] / final[..., 0], np.nan), result.q)
    if learner is not mc_off_policy:
        np.testing.assert_array_equal(final[..., 0], result.visits)
    # Rounds are a prefix of any longer run's: the snapshot after 1280 episodes is the end of a 1280-episode run.
    shorter = learner(corridor_env, 1280, seed=7, n_streams=2, round_size=10)
    np.testing.assert_array_equal(result.pair_return_moments[15], shorter.pair_return_moments[-1])


def test_q_standard_error_by_hand(infinite_variance_env):
    # Example 5.5 with ES (first visit): Q(s, right) is always 0; Q(s, left) averages returns of 0 and 1.
    result = mc_exploring_starts(infinite_variance_env, 4000, seed=3, round_size=500, n_streams=2)
    count, total, squares = result.pair_return_moments[-1, 0, 0]
    variance = (squares - total**2 / count) / (count - 1)
    assert result.q_standard_error[0, 0] == pytest.approx(np.sqrt(variance / count), rel=1e-12)
    assert squares == total  # every return is 0 or 1
    assert result.q_standard_error[0, 1] == 0.0


def test_weighted_q_standard_error_by_hand():
    # Returns 1 and 3 with weights 1 and 3 in two episodes: a = (1, 9), b = (1, 3), Q = 10 / 4 = 2.5,
    # sum_e (a_e - Q b_e)^2 = 1.5^2 + 1.5^2 = 4.5, k / (k - 1) = 2: SE = sqrt(9) / 4 (columns: sum W G^2,
    # sum b^2, sum a b, sum a^2, episodes).
    sums = _Sums(np.array([[10.0]]), np.array([[4.0]]), np.array([[2]]), np.array([[[28.0, 10.0, 28.0, 82.0, 2.0]]]))
    assert sums.q_standard_error(weighted=True)[0, 0] == pytest.approx(0.75)
    # The same two visits in one episode: one cluster, no standard error.
    sums = _Sums(np.array([[10.0]]), np.array([[4.0]]), np.array([[2]]), np.array([[[28.0, 16.0, 40.0, 100.0, 1.0]]]))
    assert np.isnan(sums.q_standard_error(weighted=True)[0, 0])
    # The same returns unweighted (n = 2, sum 4, sum of squares 10): s^2 = 2, SE = 1.
    sums = _Sums(np.array([[4.0]]), np.array([[2.0]]), np.array([[2]]), np.array([[[10.0, 0.0, 0.0, 0.0, 0.0]]]))
    assert sums.q_standard_error(weighted=False)[0, 0] == pytest.approx(1.0)


# ------------------------------------------------------------------------------ schedules, threads and seeds refused


def test_an_exponential_floor_above_the_starting_epsilon_is_refused():
    with pytest.raises(McrlInputError) as refused:
        EpsilonSchedule("exponential", 0.1, 1.0, 0.5)
    assert str(refused.value) == ("epsilon floor 0.5 is above the starting epsilon 0.1: the exponential schedule "
                                  "would stay at the floor from the first episode; give a floor <= epsilon")
    assert EpsilonSchedule("exponential", 0.5, 1.0, 0.5)(10**6) == 0.5  # a floor equal to epsilon is a constant
    assert EpsilonSchedule("constant", 0.1, floor=0.5)(0) == 0.1  # other kinds have no floor to hold them


ON_POLICY_GREEDY = ("on-policy control learns an epsilon-soft policy: epsilon must be > 0, got 0.0 (with 0 the "
                    "policy is greedy and stops exploring); use exploring starts (method es) for greedy control, or a "
                    "positive epsilon")


@pytest.mark.parametrize("schedule", [EpsilonSchedule("constant", 0.0), EpsilonSchedule("inverse", 0.0, 10.0),
                                      EpsilonSchedule("exponential", 0.0, 10.0)])
def test_on_policy_control_refuses_a_schedule_starting_at_epsilon_zero(corridor_env, tmp_path, schedule):
    with pytest.raises(McrlInputError) as refused:
        mc_on_policy(corridor_env, 100, schedule=schedule, run_dir=tmp_path / "run")
    assert str(refused.value) == ON_POLICY_GREEDY
    assert not (tmp_path / "run").exists()
    assert mc_on_policy(corridor_env, 100, schedule=EpsilonSchedule("inverse", 0.01, 10.0)).n_episodes == 100


@pytest.mark.parametrize("args, message", [
    (["--schedule", "exponential", "--epsilon", "0.1", "--epsilon-floor", "0.5"],
     "epsilon floor 0.5 is above the starting epsilon 0.1: the exponential schedule would stay at the floor from the "
     "first episode; give a floor <= epsilon"),
    (["--schedule", "exponential", "--epsilon-floor", "0.5"],  # above the default epsilon 0.1
     "epsilon floor 0.5 is above the starting epsilon 0.1"),
    (["--epsilon", "0"], "--epsilon 0 with --method on-policy is not epsilon-soft: the policy would be greedy and "
                         "stop exploring; use --method es (greedy, with exploring starts) or a positive --epsilon"),
    (["--epsilon", "0", "--schedule", "inverse"], "--epsilon 0 with --method on-policy is not epsilon-soft"),
    (["--epsilon", "0", "--step-size", "0.1"], "--epsilon 0 with --method on-policy is not epsilon-soft"),
])
def test_the_cli_refuses_on_policy_epsilons_that_do_not_explore(tmp_path, args, message):
    from conftest import mcrl_process

    proc = mcrl_process("control", "FrozenLake-v1", "--method", "on-policy", "--episodes", "100", *args,
                        "--run-dir", tmp_path / "run")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith(f"error: {message}") and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("threads", [-3, 0, 1.5, "two", True])
@pytest.mark.parametrize("learner", [mc_exploring_starts, mc_on_policy, mc_off_policy])
def test_threads_must_be_a_positive_integer(corridor_env, tmp_path, learner, threads):
    with pytest.raises(McrlInputError) as refused:
        learner(corridor_env, 100, threads=threads, run_dir=tmp_path / "run")
    assert str(refused.value) == f"threads must be a positive integer, got {threads!r}"
    assert not (tmp_path / "run").exists()  # 1.5 was written to config.json


def test_a_resume_checks_threads_too(tmp_path):
    from mcrl.envs._registry import make
    from mcrl.runs._records import resume_control

    mc_exploring_starts(make("Blackjack-v1"), 1000, run_dir=tmp_path / "run")
    with pytest.raises(McrlInputError, match=r"threads must be a positive integer, got 1\.5"):
        resume_control(tmp_path / "run", threads=1.5)


def test_a_generator_seed_draws_the_int_seed_of_the_run(corridor_env):
    from_generator = mc_on_policy(corridor_env, 500, seed=np.random.default_rng(5), n_streams=2)
    seed = int(np.random.default_rng(5).integers(0, 2**63 - 1))
    from_int = mc_on_policy(corridor_env, 500, seed=seed, n_streams=2)
    np.testing.assert_array_equal(from_generator.q, from_int.q)
    np.testing.assert_array_equal(from_generator.visits, from_int.visits)


def test_a_run_without_a_seed_keeps_the_one_it_drew_and_repeats_from_it(corridor_env):
    fresh = mc_on_policy(corridor_env, 500, seed=None, n_streams=2)
    seed = fresh.settings["seed"]
    assert isinstance(seed, int) and seed >= 0
    again = mc_on_policy(corridor_env, 500, seed=seed, n_streams=2)
    np.testing.assert_array_equal(fresh.q, again.q)
    child = np.random.SeedSequence(5).spawn(3)[2]  # a spawned stream: entropy and spawn key
    spawned = mc_on_policy(corridor_env, 500, seed=child, n_streams=2)
    assert spawned.settings["seed"] == {"entropy": 5, "spawn_key": [2]}
    kept = np.random.SeedSequence(5, spawn_key=(2,))
    np.testing.assert_array_equal(mc_on_policy(corridor_env, 500, seed=kept, n_streams=2).q, spawned.q)


@pytest.mark.parametrize("seed", ["zero", -1, 1.5, True])
def test_a_bad_seed_names_what_is_accepted(corridor_env, seed):
    with pytest.raises(McrlInputError) as refused:
        mc_exploring_starts(corridor_env, 100, seed=seed)
    assert str(refused.value) == ("seed must be a non-negative integer, a numpy SeedSequence or Generator, or None, "
                                  f"got {seed!r}")


def test_a_recorded_run_of_a_generator_seed_records_the_drawn_int(tmp_path):
    from mcrl.envs._registry import make
    from mcrl.runs._records import read_recorded_config

    mc_exploring_starts(make("Blackjack-v1"), 1000, seed=np.random.default_rng(2), run_dir=tmp_path / "run")
    assert read_recorded_config(tmp_path / "run")["seed"] == int(np.random.default_rng(2).integers(0, 2**63 - 1))


# ------------------------------------------------------------------------------ the summary's agreement line


def test_the_agreement_line_names_the_states_compared():
    from mcrl.cli._control import agreement_text

    exact = {"states_agreeing": 843, "states_compared": 1897}
    assert agreement_text("es", exact) == "agrees with the optimal policy in 843 of 1897 exploring-start states"
    for method in ("on-policy", "off-policy"):
        assert agreement_text(method, exact) == ("agrees with the optimal policy in 843 of 1897 decision states it "
                                                 "updated")


def test_an_on_policy_summary_does_not_speak_of_exploring_starts():
    from conftest import mcrl_process

    proc = mcrl_process("control", "FrozenLake-v1", "--method", "on-policy", "--episodes", "3000")
    assert proc.returncode == 0, proc.stderr
    assert "decision states it updated" in proc.stdout and "exploring" not in proc.stdout


@pytest.mark.parametrize("n_episodes, n_streams, round_size", [(1, 1, 5), (1000, 8, 7), (999_999, 8, 4096),
                                                               (17, 3, 2)])
def test_the_round_plan_by_hand_and_for_an_allowed_size_that_no_list_would_hold(n_episodes, n_streams, round_size):
    """Rounds of n_streams x round_size episodes split evenly over the streams, the last one what is left; the
    plan once was a list of every round, which for 10^15 episodes (allowed) filled the memory before a step."""
    from mcrl._core.threads import split_evenly
    from mcrl.control._rounds import round_plan

    plan, done, expected = round_plan(n_episodes, n_streams, round_size), 0, []
    while done < n_episodes:
        counts = split_evenly(min(n_streams * round_size, n_episodes - done), n_streams)
        expected.append((counts, [done + sum(counts[:j]) for j in range(n_streams)]))
        done += sum(counts)
    assert list(plan) == expected and len(plan) == len(expected)
    assert list(plan[1:]) == expected[1:] and plan[:2] == expected[:2] and plan[1:] != expected
    huge = round_plan(10 ** 15, 8, 262_144)
    assert len(huge) == 476_837_159 and huge[-1] == ([53_248] * 8, [10 ** 15 - 8 * 53_248 + 53_248 * j
                                                                   for j in range(8)])


THREE_STATES = [  # per state, per action: (probability, next state, reward, terminates); state 1's action 1 loops
    [[(0.7, 1, -1.0, False), (0.3, 0, 0.0, False)], [(1.0, 2, -2.0, False)],
     [(0.5, 0, 1.0, True), (0.5, 1, -3.0, False)]],
    [[(0.6, 2, 2.0, False), (0.4, 0, -1.0, False)], [(1.0, 1, -0.5, False)],
     [(0.9, 1, 0.0, True), (0.1, 2, 5.0, False)]],
    [[(1.0, 0, 1.0, True)], [(0.5, 2, -1.0, False), (0.5, 1, 3.0, True)],
     [(0.2, 0, 0.5, False), (0.8, 2, -0.2, True)]],
]


def test_off_policy_standard_errors_match_the_spread_over_seeds():
    """The control review's MDP, where pairs recur within an episode: the standard errors treated each visit as
    independent and left out the weights' correlation with the returns, 1.5-5x too small (0.0031 against a spread
    of 0.0156 for Q(0, 0)). Clustered by episode they are within the spread's noise (20 seeds: about 16 %)."""
    from conftest import tabular_env

    env = tabular_env(THREE_STATES, [0.6, 0.4, 0.0], max_steps=200)
    runs = [mc_off_policy(env, 100_000, seed=seed, gamma=0.9, schedule=EpsilonSchedule("constant", 0.3))
            for seed in range(20)]
    q = np.array([run.q for run in runs])
    errors = np.array([run.q_standard_error for run in runs])
    pairs = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 1)]  # those every seed updates often
    ratio = np.array([errors[:, s, a].mean() / q[:, s, a].std(ddof=1) for s, a in pairs])
    assert (ratio > 0.6).all() and (ratio < 1.6).all(), ratio
