"""Policy files (JSON and Parquet) and the built-in policies of the command line."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._base import Environment
from mcrl.envs._policy_specs import policy_from_spec
from mcrl.policies._files import load_policy, save_policy
from mcrl.policies._tabular import TabularPolicy, deterministic_policy

BLACKJACK = StateSpace.tuple_of([32, 11, 2], ["player_sum", "dealer_card", "usable_ace"])
WALK = StateSpace.discrete(5, start=1)


def mixed_policy() -> TabularPolicy:
    """Three defined Blackjack states: two stochastic rows and one deterministic row; the rest undefined."""
    probs = np.full((BLACKJACK.n, 2), 0.5)
    defined = np.zeros(BLACKJACK.n, bool)
    for obs, row in [((13, 2, 1), [0.25, 0.75]), ((20, 10, 0), [1.0, 0.0]), ((4, 1, 0), [0.1, 0.9])]:
        probs[BLACKJACK.index(obs)] = row
        defined[BLACKJACK.index(obs)] = True
    return TabularPolicy(probs, defined, BLACKJACK, "mixed")


def write_json(path, document) -> str:
    path.write_text(json.dumps(document))
    return str(path)


def header(**changes) -> dict:
    return {"format": "mcrl.policy/1", "env": "Blackjack-v1", "n_actions": 2,
            "state_names": ["player_sum", "dealer_card", "usable_ace"], **changes}


def load_error(path, state_space=BLACKJACK, n_actions=2, **kwargs) -> str:
    with pytest.raises(McrlInputError) as caught:
        load_policy(path, state_space, n_actions, **kwargs)
    assert "\n" not in str(caught.value)
    return str(caught.value)


# ---------------------------------------------------------------------------------------------- round trips


def test_json_file_has_the_documented_layout(tmp_path):
    path = save_policy(mixed_policy(), tmp_path / "p.json", env_id="Blackjack-v1")
    assert len(path.read_text().splitlines()) == 6  # header, '"states": [', one line per state, ']}'
    document = json.loads(path.read_text())
    # States in flat-index order: (4, 1, 0) = 90, (13, 2, 1) = 291, (20, 10, 0) = 460.
    blackjack = {"sizes": [32, 11, 2], "starts": [0, 0, 0], "names": ["player_sum", "dealer_card", "usable_ace"],
                 "is_tuple": True}
    assert document == header(state_space=blackjack, states=[
        {"state": [4, 1, 0], "probs": [0.1, 0.9]},
        {"state": [13, 2, 1], "probs": [0.25, 0.75]},
        {"state": [20, 10, 0], "action": 0},
    ])


@pytest.mark.parametrize("suffix", [".json", ".parquet"])
def test_round_trip_keeps_probabilities_and_coverage(tmp_path, suffix):
    policy = mixed_policy()
    loaded = load_policy(save_policy(policy, tmp_path / f"p{suffix}", env_id="Blackjack-v1"), BLACKJACK, 2)
    np.testing.assert_array_equal(loaded.defined, policy.defined)
    np.testing.assert_array_equal(loaded.probs, policy.probs)
    assert loaded.name == f"p{suffix}" and loaded.defined.sum() == 3


@pytest.mark.parametrize("suffix", [".json", ".parquet"])
def test_an_epsilon_greedy_policy_loads_back_bit_for_bit(tmp_path, suffix):
    """Rows were divided by their sums whenever a policy was made, which is not idempotent: FrozenLake's 1/3-greedy
    policy came back with 0.08333333333333333 for 0.08333333333333331 (49 % of the entries moved by an ulp)."""
    from mcrl.policies._tabular import epsilon_greedy_policy

    states = StateSpace.discrete(16)
    policy = epsilon_greedy_policy(np.random.default_rng(0).normal(size=(16, 4)), 1 / 3, states)
    loaded = load_policy(save_policy(policy, tmp_path / f"p{suffix}"), states, 4)
    np.testing.assert_array_equal(loaded.probs, policy.probs)
    rebuilt = TabularPolicy(policy.probs, policy.defined, states)
    np.testing.assert_array_equal(rebuilt.probs, policy.probs)


def test_rows_are_rescaled_only_beyond_rounding():
    states = StateSpace.discrete(2)
    policy = TabularPolicy(np.array([[0.5, 0.5 + 4e-7], [0.3, 0.7 - 1e-16]]), np.ones(2, bool), states)
    assert policy.probs[0].sum() == pytest.approx(1.0, abs=1e-15) and policy.probs[0, 0] != 0.5  # rescaled
    assert policy.probs[1, 1] == 0.7 - 1e-16  # kept: its sum is 1 to rounding


def test_an_action_of_probability_zero_after_the_last_positive_one_is_never_drawn():
    """cumsum of [0.59..., 0.40..., 0.0] could be [..., 0.9999999999999999, 0.9999999999999999] with only the last
    entry forced to 1.0: a uniform u = 1 - 2^-53 drew action 2, of probability 0."""
    states = StateSpace.discrete(1)
    rng = np.random.default_rng(0)
    policy = None
    while policy is None or np.cumsum(policy.probs[0])[1] == 1.0:  # a row whose two sums round below 1
        policy = TabularPolicy(np.r_[rng.dirichlet([1, 1]), 0.0][None, :], np.ones(1, bool), states)
    cum = policy.cumulative()
    assert cum[0, 1] == 1.0 and cum[0, 2] == 1.0
    u = np.nextafter(1.0, 0.0)
    assert int(np.argmax(u < cum[0])) == 1


def test_numbers_beyond_float64_and_int64_are_refused_naming_them(tmp_path):
    """OverflowError and ArrowInvalid tracebacks before."""
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"format": "mcrl.policy/1", "n_actions": 2,
                                "states": [{"state": 0, "probs": [10 ** 400, 0]}]}))
    with pytest.raises(McrlInputError, match="'probs' holds a number beyond float64"):
        load_policy(path, StateSpace.discrete(2), 2)
    for column in ("state", "action"):
        values = {"state": pa.array([0], pa.uint64()), "action": pa.array([0], pa.uint64())}
        values[column] = pa.array([2 ** 64 - 1], pa.uint64())
        pq.write_table(pa.table(values), tmp_path / f"{column}.parquet")
        with pytest.raises(McrlInputError, match=f"row 0: column '{column}' holds 18446744073709551615, beyond int64"):
            load_policy(tmp_path / f"{column}.parquet", StateSpace.discrete(2), 2)


@pytest.mark.parametrize("suffix", [".json", ".parquet"])
def test_round_trip_of_a_deterministic_policy_on_a_discrete_space(tmp_path, suffix):
    policy = deterministic_policy(WALK, np.array([0, 1, 1, 0, 1]), 2, "walk",
                                  defined=np.array([True, True, False, True, True]))
    path = save_policy(policy, tmp_path / f"walk{suffix}")
    loaded = load_policy(path, WALK, 2)
    np.testing.assert_array_equal(loaded.probs[loaded.defined], policy.probs[policy.defined])
    np.testing.assert_array_equal(loaded.defined, policy.defined)
    if suffix == ".parquet":
        table = pq.read_table(path)
        assert table.column_names == ["state", "action"]
        assert table.column("state").to_pylist() == [1, 2, 4, 5]
        assert table.column("action").to_pylist() == [0, 1, 0, 1]
    else:
        assert json.loads(path.read_text())["states"][0] == {"state": 1, "action": 0}


def test_stochastic_parquet_uses_prob_columns(tmp_path):
    table = pq.read_table(save_policy(mixed_policy(), tmp_path / "p.parquet"))
    assert table.column_names == ["player_sum", "dealer_card", "usable_ace", "prob_0", "prob_1"]
    assert table.column("prob_1").to_pylist() == [0.9, 0.75, 0.0]
    assert json.loads(table.schema.metadata[b"mcrl"])["format"] == "mcrl.policy/1"


def test_hand_written_files_load_to_the_stated_probabilities(tmp_path):
    path = write_json(tmp_path / "hand.json", {"format": "mcrl.policy/1", "n_actions": 3, "states": [
        {"state": 5, "probs": [0.2, 0.3, 0.5]}, {"state": 2, "action": 2}]})
    walk = StateSpace.discrete(5, start=1)
    policy = load_policy(path, walk, 3)
    assert policy.defined.tolist() == [False, True, False, False, True]
    np.testing.assert_allclose(policy.probs[walk.index(5)], [0.2, 0.3, 0.5], rtol=1e-15)
    assert policy.probs[walk.index(2)].tolist() == [0.0, 0.0, 1.0]
    plain = pa.table({"state": pa.array([3, 1], pa.int8()), "prob_0": [1.0, 0.5], "prob_1": [0, 0.5],
                      "prob_2": [0.0, 0.0]})
    pq.write_table(plain, tmp_path / "plain.parquet")
    policy = load_policy(tmp_path / "plain.parquet", walk, 3)
    assert policy.defined.tolist() == [True, False, True, False, False]
    assert policy.probs[walk.index(1)].tolist() == [0.5, 0.5, 0.0]


def test_the_documented_example_loads(tmp_path):
    path = write_json(tmp_path / "doc.json", header(states=[
        {"state": [20, 10, 0], "action": 0}, {"state": [13, 2, 1], "probs": [0.25, 0.75]}]))
    policy = load_policy(path, BLACKJACK, 2, env_id="Blackjack-v1")
    assert np.flatnonzero(policy.defined).tolist() == [13 * 22 + 2 * 2 + 1, 20 * 22 + 10 * 2 + 0]
    assert policy.probs[460].tolist() == [1.0, 0.0] and policy.probs[291].tolist() == [0.25, 0.75]
    with pytest.raises(McrlInputError, match=r"policy doc.json does not define state \[12, 2, 0\]"):
        policy.require_defined(np.array([BLACKJACK.index((12, 2, 0))]))


def test_probabilities_within_the_tolerance_are_accepted(tmp_path):
    path = write_json(tmp_path / "p.json", header(states=[{"state": [13, 2, 1], "probs": [0.5, 0.5000005]}]))
    row = load_policy(path, BLACKJACK, 2).probs[BLACKJACK.index((13, 2, 1))]
    np.testing.assert_allclose(row, [0.5 / 1.0000005, 0.5000005 / 1.0000005], rtol=1e-15)


# ---------------------------------------------------------------------------------------------- JSON errors


def test_unreadable_and_malformed_json(tmp_path):
    assert "cannot read the policy file" in load_error(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "mcrl.policy/1",\n "states": [}')
    assert load_error(tmp_path / "bad.json") == \
        f"{tmp_path / 'bad.json'}: not valid JSON (Expecting value at line 2, column 13)"
    (tmp_path / "list.json").write_text("[1, 2]")
    assert "must hold a JSON object, found list" in load_error(tmp_path / "list.json")
    (tmp_path / "bytes.json").write_bytes(b"\xff\xfe\x00")
    assert "not UTF-8" in load_error(tmp_path / "bytes.json")


@pytest.mark.parametrize("changes, expected", [
    ({"format": "mcrl.policy/2"}, "'format' is 'mcrl.policy/2', expected 'mcrl.policy/1'"),
    ({"format": None}, "'format' is None, expected 'mcrl.policy/1'"),
    ({"n_actions": 3}, "'n_actions' is 3, but the environment has 2 actions"),
    ({"n_actions": None}, "'n_actions' is None, but the environment has 2 actions"),
    ({"state_names": ["a", "b", "c"]}, "'state_names' is [\"a\", \"b\", \"c\"]"),
    ({"states": {"state": [13, 2, 1]}}, "'states' must be a list"),
    ({"state_space": {"sizes": [32, 11, 2], "starts": [0, 1, 0], "names": ["player_sum", "dealer_card",
                                                                         "usable_ace"], "is_tuple": True}},
     "the policy's state space (sizes [32, 11, 2], starts [0, 1, 0]) is not the environment's (sizes [32, 11, 2], "
     "starts [0, 0, 0])"),
    ({"state_space": {"sizes": [32, 0, 2]}}, "'state_space' must hold \"sizes\" (positive integers)"),
    ({"state_space": [32, 11, 2]}, "'state_space' must hold"),
    ({"n_actions": 2.0}, "'n_actions' is 2.0, expected an integer (the number of actions)"),
    ({"n_actions": True}, "'n_actions' is true, expected an integer"),
    ({"policy": "greedy"}, 'unknown key "policy"; the valid keys are "format", "env", "n_actions", "state_names", '
                           '"state_space", "states"'),
    ({"state_space": {"sizes": [32, 11, 2], "starts": [0, 0, 0], "names": ["player_sum", "dealer_card",
                                                                         "usable_ace"], "is_tuple": True,
                      "size": 3}},
     "'state_space': unknown key \"size\"; the valid keys are \"sizes\", \"starts\", \"names\", \"is_tuple\""),
])
def test_bad_header(tmp_path, changes, expected):
    assert expected in load_error(write_json(tmp_path / "p.json", header(**{"states": [], **changes})))


@pytest.mark.parametrize("text, key", [
    ('{"format": "mcrl.policy/1", "n_actions": 2, "states": [], "states": [{"state": [20, 10, 0], "action": 0}]}',
     "states"),
    ('{"format": "mcrl.policy/1", "format": "mcrl.policy/1", "n_actions": 2, "states": []}', "format"),
    ('{"format": "mcrl.policy/1", "n_actions": 2, "states": [{"state": [20, 10, 0], "action": 0, "action": 1}]}',
     "action"),
])
def test_a_key_given_twice_is_refused_naming_it(tmp_path, text, key):
    (tmp_path / "p.json").write_text(text)
    assert load_error(tmp_path / "p.json") == \
        f"{tmp_path / 'p.json'}: the key \"{key}\" appears twice in one JSON object; each key must appear once"


def test_a_policy_for_another_environment_is_refused(tmp_path):
    path = write_json(tmp_path / "p.json", header(env="FrozenLake-v1", states=[]))
    assert "the policy is for FrozenLake-v1, not Blackjack-v1" in load_error(path, env_id="Blackjack-v1")
    assert load_policy(path, BLACKJACK, 2).defined.sum() == 0


@pytest.mark.parametrize("entry, expected", [
    ({"state": [40, 2, 1], "action": 0}, "states[1]: state [40, 2, 1] is not a state of the environment "
                                         "(state (40, 2, 1): player_sum=40 is outside [0, 31])"),
    ({"state": 5, "action": 0}, "states[1]: state 5 is not a state of the environment (expected a list of 3"),
    ({"state": [13, 2], "action": 0}, "states[1]: state [13, 2] is not a state of the environment"),
    ({"state": [13, 2.5, 1], "action": 0}, "states[1]: state [13, 2.5, 1] is not a state"),
    ({"state": [12, 2, 1], "probs": [0.5, 0.4]},
     "states[1] (state [12, 2, 1]): the probabilities [0.5, 0.4] sum to 0.9, not 1 (within 1e-06)"),
    ({"state": [12, 2, 1], "probs": [1.5, -0.5]},
     "states[1] (state [12, 2, 1]): the probabilities [1.5, -0.5] are not all in [0, 1]"),
    ({"state": [12, 2, 1], "probs": [1.0, 0.0, 0.0]},
     "states[1] (state [12, 2, 1]): 'probs' has 3 probabilities, expected 2"),
    ({"state": [12, 2, 1], "probs": [0.5, "0.5"]},
     "states[1] (state [12, 2, 1]): 'probs' must be a list of 2"),
    ({"state": [12, 2, 1], "action": 2},
     "states[1] (state [12, 2, 1]): action 2 is not an integer in [0, 1]"),
    ({"state": [12, 2, 1], "action": True},
     "states[1] (state [12, 2, 1]): action true is not an integer in [0, 1]"),
    ({"state": [13, 2, 1], "action": 1},
     "states[1] (state [13, 2, 1]): duplicate state, first listed at states[0]"),
    ({"state": [12, 2, 1], "action": 1, "probs": [0.5, 0.5]}, "states[1] must be an object with \"state\""),
    ({"action": 1}, "states[1] must be an object"),
    ({"state": [12, 2, 1], "probs ": [0.5, 0.5]},
     'states[1]: unknown key "probs "; the valid keys are "state", "probs", "action"'),
    ({"state": [12, 2, 1], "action": 1, "weight": 2}, 'states[1]: unknown key "weight"'),
])
def test_bad_state_entry_names_the_state_and_its_position(tmp_path, entry, expected):
    path = write_json(tmp_path / "p.json", header(states=[{"state": [13, 2, 1], "action": 0}, entry]))
    assert load_error(path).startswith(f"{path}: {expected}")


def test_wrong_suffix(tmp_path):
    assert "must end in .json or .parquet" in load_error(tmp_path / "p.pickle")
    with pytest.raises(McrlInputError, match="must end in .json or .parquet"):
        save_policy(mixed_policy(), tmp_path / "p.pkl")


# ------------------------------------------------------------------------------------------- Parquet errors


def parquet_error(tmp_path, columns: dict, metadata: dict | None = None) -> str:
    table = pa.table(columns)
    if metadata is not None:
        table = table.replace_schema_metadata({b"mcrl": json.dumps(metadata).encode()})
    pq.write_table(table, tmp_path / "p.parquet")
    return load_error(tmp_path / "p.parquet", WALK, 2)


@pytest.mark.parametrize("columns, expected", [
    ({"state": [1, 9], "action": [0, 1]}, "row 1: column 'state' value 9 is outside [1, 5]"),
    ({"state": [1, 3, 1], "action": [0, 1, 1]}, "row 2 (state 1): duplicate state, first listed at row 0"),
    ({"state": [1, 2], "prob_0": [0.5, 0.7], "prob_1": [0.5, 0.2]},
     "row 1 (state 2): the probabilities [0.7, 0.2] sum to 0.9"),
    ({"state": [1], "prob_0": [-0.5], "prob_1": [1.5]},
     "row 0 (state 1): the probabilities [-0.5, 1.5] are not all in [0, 1]"),
    ({"state": [1], "prob_0": [0.5], "prob_1": [0.25], "prob_2": [0.25]},
     "has probability columns prob_0, prob_1, prob_2, expected prob_0, prob_1 for 2 actions"),
    ({"state": [1], "prob_0": [1.0]}, "has probability columns prob_0, expected prob_0, prob_1"),
    ({"state": [1], "action": [0], "prob_0": [1.0], "prob_1": [0.0]},
     "has both an 'action' column and probability"),
    ({"state": [1]}, "needs an 'action' column or the columns prob_0, prob_1"),
    ({"state": [1, 2], "action": [0, 2]}, "row 1: action 2 is outside [0, 1]"),
    ({"cell": [1], "action": [0]}, "missing column 'state'"),
    ({"state": [1.0], "action": [0]}, "column 'state' has type double, expected an integer or bool column"),
    ({"state": pa.array([1, None]), "action": [0, 1]}, "row 1: column 'state' is missing (null)"),
    ({"state": [1], "prob_0": [0.5], "prob_1": [0.5], "probs_0": [0.9]},
     "unknown column 'probs_0'; a policy file has the observation columns state and 'action' or prob_0 .. prob_1"),
])
def test_bad_parquet_policy(tmp_path, columns, expected):
    assert parquet_error(tmp_path, columns).startswith(f"{tmp_path / 'p.parquet'}: {expected}")


def test_a_duplicated_parquet_column_is_named(tmp_path):
    table = pa.Table.from_arrays([pa.array([1, 2]), pa.array([0, 1]), pa.array([1, 0])],
                                 names=["state", "action", "action"])
    pq.write_table(table, tmp_path / "p.parquet")
    assert load_error(tmp_path / "p.parquet", WALK, 2) == \
        f"{tmp_path / 'p.parquet'}: column 'action' appears twice (columns 1 and 2); every column name must be unique"


def test_parquet_header_is_checked(tmp_path):
    assert "'format' is 'other', expected" in parquet_error(tmp_path, {"state": [1], "action": [0]},
                                                            {"format": "other"})
    assert "'n_actions' is 4" in parquet_error(tmp_path, {"state": [1], "action": [0]},
                                               {"format": "mcrl.policy/1", "n_actions": 4})
    assert "the 'mcrl' schema metadata: unknown key \"states\"" in parquet_error(
        tmp_path, {"state": [1], "action": [0]}, {"format": "mcrl.policy/1", "states": []})


def test_corrupt_parquet_policy(tmp_path):
    (tmp_path / "p.parquet").write_text("state,action\n1,0\n")
    assert "not a readable Parquet file" in load_error(tmp_path / "p.parquet", WALK, 2)
    assert "cannot read the policy file" in load_error(tmp_path / "none.parquet", WALK, 2)


# ----------------------------------------------------------------------------------------------- built-ins


def env(env_id: str, state_space: StateSpace, n_actions: int) -> Environment:
    return Environment(env_id, {}, state_space, n_actions)


def test_uniform_and_random_cover_every_state():
    for name in ("uniform", "random"):
        policy = policy_from_spec(name, env("mcrl/RandomWalk-v0", WALK, 3))
        assert policy.name == name and policy.defined.all()
        np.testing.assert_array_equal(policy.probs, np.full((5, 3), 1 / 3))


def test_stick_n_sticks_on_n_or_more():
    blackjack = env("Blackjack-v1", BLACKJACK, 2)
    policy = policy_from_spec("stick20", blackjack)
    stick, hit = [1.0, 0.0], [0.0, 1.0]
    for obs, row in [((20, 5, 0), stick), ((21, 1, 1), stick), ((19, 5, 0), hit), ((12, 10, 1), hit)]:
        assert policy.probs[BLACKJACK.index(obs)].tolist() == row
    assert policy_from_spec("stick12", blackjack).probs[BLACKJACK.index((12, 3, 0))].tolist() == stick
    for spec in ("stick11", "stick22"):
        with pytest.raises(McrlInputError, match="threshold must be in 12..21"):
            policy_from_spec(spec, blackjack)
    with pytest.raises(McrlInputError, match="policy stick20 is for Blackjack, not FrozenLake-v1"):
        policy_from_spec("stick20", env("FrozenLake-v1", StateSpace.discrete(16), 4))
    with pytest.raises(McrlInputError, match="unknown policy 'stick012'"):  # was stick12
        policy_from_spec("stick012", blackjack)


def test_unknown_names_list_the_built_ins(tmp_path):
    with pytest.raises(McrlInputError, match=r"unknown policy 'greedy'; use a built-in \(uniform, random"):
        policy_from_spec("greedy", env("FrozenLake-v1", StateSpace.discrete(16), 4))
    (tmp_path / "p.txt").write_text("{}")
    with pytest.raises(McrlInputError, match="policy files must end in .json or .parquet"):
        policy_from_spec(str(tmp_path / "p.txt"), env("FrozenLake-v1", StateSpace.discrete(16), 4))


def test_a_file_spec_loads_the_file_for_that_environment(tmp_path):
    path = save_policy(mixed_policy(), tmp_path / "p.json", env_id="Blackjack-v1")
    policy = policy_from_spec(str(path), env("Blackjack-v1", BLACKJACK, 2))
    np.testing.assert_array_equal(policy.probs, mixed_policy().probs)
    with pytest.raises(McrlInputError, match="the policy is for Blackjack-v1, not Other-v0"):
        policy_from_spec(str(path), env("Other-v0", BLACKJACK, 2))
