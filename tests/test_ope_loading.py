"""Reading logs for off-policy evaluation: every format, renamed columns, targets, behaviour policy ids, every
bad-input case of issue 3 section 8, quarantine in skip mode, and chunked reading equal to the whole load."""

import gzip
import json
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mcrl
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.logs._parquet import episode_table, write_episodes
from mcrl.logs._sources import FLOAT_PATTERN, INTEGER_PATTERN, KIND_WORDS, json_column, json_value, needs_python_path
from mcrl.ope._loading import iter_evaluation_chunks, load_for_evaluation
from mcrl.policies._tabular import TabularPolicy, epsilon_greedy_policy, uniform_policy

BLACKJACK = StateSpace.tuple_of([32, 11, 2], ["player_sum", "dealer_card", "usable_ace"])
ARRAYS = ("offsets", "state", "action", "reward", "terminated", "truncated", "behavior_logp", "episode_id")
FORMATS = ("parquet", "csv", "jsonl")


@pytest.fixture(scope="module")
def blackjack():
    return mcrl.make("Blackjack-v1")


@pytest.fixture(scope="module")
def logged(blackjack) -> EpisodeBatch:
    """Blackjack episodes of the uniform behaviour policy (lengths 1 to about 6)."""
    return mcrl.simulate(blackjack, uniform_policy(BLACKJACK, 2), 120, seed=2024)


@pytest.fixture(scope="module")
def soft_target() -> TabularPolicy:
    """A stochastic target over all Blackjack states: 0.85 on a random action, 0.15 on the other."""
    q = spawn_generators(5, 1)[0].normal(size=(BLACKJACK.n, 2))
    return epsilon_greedy_policy(q, 0.3, BLACKJACK, name="soft")


def tiny_batch() -> EpisodeBatch:
    """Three Blackjack episodes (ids 3, 7, 9) of lengths 2, 1, 3; the last is cut off. Rows 0-1, 2, 3-5."""
    obs = [(13, 2, 1), (20, 2, 1), (12, 10, 0), (4, 1, 0), (14, 1, 0), (21, 1, 1)]
    return EpisodeBatch(
        offsets=[0, 2, 3, 6], state=[BLACKJACK.index(o) for o in obs], action=[1, 0, 0, 1, 1, 0],
        reward=[0.0, -1.0, 1.0, 0.0, 0.0, 0.5], terminated=[False, True, True, False, False, False],
        truncated=[False, False, False, False, False, True], behavior_logp=np.log([0.5, 0.25, 1.0, 0.3, 0.7, 0.1]),
        state_space=BLACKJACK, n_actions=2, episode_id=[3, 7, 9],
    )


TINY_EPISODE = [3, 3, 7, 9, 9, 9]


# ------------------------------------------------------------------------------------------------------ helpers


def write_log(table: pa.Table, path: Path, format_: str) -> Path:
    """``table`` as a Parquet, CSV or JSON Lines file (``path`` without suffix; the suffix is added)."""
    path = path.with_suffix("." + format_)
    if format_ == "parquet":
        pq.write_table(table, path)
    elif format_ == "csv":
        pa_csv.write_csv(table, path)
    else:
        path.write_text("".join(json.dumps(row) + "\n" for row in table.to_pylist()))
    return path


def with_value(table: pa.Table, column: str, row: int, value, type_=None) -> pa.Table:
    values = table.column(column).to_pylist()
    values[row] = value
    return with_column(table, column, values, type_ or table.schema.field(column).type)


def with_column(table: pa.Table, name: str, values, type_=None) -> pa.Table:
    array = pa.array(values, type=type_)
    if name in table.column_names:
        return table.set_column(table.schema.get_field_index(name), name, array)
    return table.append_column(name, array)


def error_of(path, target=None, **kwargs) -> str:
    with pytest.raises(McrlInputError) as caught:
        load_for_evaluation(path, uniform_policy(BLACKJACK, 2) if target is None else target, **kwargs)
    message = str(caught.value)
    assert "\n" not in message
    return message


def assert_same_episodes(a: EpisodeBatch, b: EpisodeBatch) -> None:
    assert a.state_space == b.state_space and a.n_actions == b.n_actions
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name


def table_of(batch: EpisodeBatch, **extra) -> pa.Table:
    table = episode_table(batch)
    for name, values in extra.items():
        table = with_column(table, name, values)
    return table


# ---------------------------------------------------------------------------------------------- formats


@pytest.mark.parametrize("format_", FORMATS)
def test_each_format_reads_back_the_simulated_episodes_bit_for_bit(tmp_path, blackjack, logged, soft_target, format_):
    path = write_log(episode_table(logged), tmp_path / "log", format_)
    env = None if format_ == "parquet" else blackjack  # CSV and JSON Lines carry no metadata
    loaded = load_for_evaluation(path, soft_target, env=env)
    assert_same_episodes(loaded.data.episodes, logged)
    assert loaded.data.target_logp.tobytes() == soft_target.log_prob(logged.state, logged.action).tobytes()
    assert loaded.data.target_name == "soft" and loaded.data.target_probs is soft_target.probs
    assert (loaded.n_rows, loaded.n_episodes_read) == (logged.n_steps, logged.n_episodes)
    assert loaded.skipped.n_episodes == 0 and loaded.quarantine_path is None
    assert loaded.format == format_ and loaded.files == (path,)
    assert loaded.behavior_policy_ids == {} and loaded.episode_behavior_policy is None


def test_a_parquet_folder_and_compressed_text_logs(tmp_path, blackjack, logged):
    table = episode_table(logged)
    (tmp_path / "parts").mkdir()
    pq.write_table(table.slice(0, 100), tmp_path / "parts" / "part-0.parquet")  # an episode straddles the files
    pq.write_table(table.slice(100), tmp_path / "parts" / "part-1.parquet")
    target = uniform_policy(BLACKJACK, 2)
    assert_same_episodes(load_for_evaluation(tmp_path / "parts", target).data.episodes, logged)
    csv = write_log(table, tmp_path / "log", "csv")
    for suffix, data in [(".csv.gz", gzip.compress(csv.read_bytes())),
                         (".jsonl.gz", gzip.compress(write_log(table, tmp_path / "log", "jsonl").read_bytes()))]:
        path = tmp_path / ("compressed" + suffix)
        path.write_bytes(data)
        assert_same_episodes(load_for_evaluation(path, target, env=blackjack).data.episodes, logged)


def test_the_files_of_a_folder_may_differ_in_integer_width_and_in_id_kind(tmp_path, logged):
    table = episode_table(logged)
    split = int(np.flatnonzero(np.diff(table.column("episode_id").to_numpy()))[40]) + 1  # between two episodes
    first, second = table.slice(0, split), table.slice(split)
    (tmp_path / "widths").mkdir()
    pq.write_table(first, tmp_path / "widths" / "part-0.parquet")
    narrow = second.set_column(second.column_names.index("action"), "action",
                               second.column("action").cast(pa.int8()))
    pq.write_table(narrow, tmp_path / "widths" / "part-1.parquet")  # int8 actions beside int64 ones
    target = uniform_policy(BLACKJACK, 2)
    assert_same_episodes(load_for_evaluation(tmp_path / "widths", target).data.episodes, logged)
    (tmp_path / "kinds").mkdir()
    labels = pa.array([f"s{i}" for i in first.column("episode_id").to_pylist()])
    pq.write_table(first.set_column(0, "episode_id", labels), tmp_path / "kinds" / "part-0.parquet")
    pq.write_table(second, tmp_path / "kinds" / "part-1.parquet")  # integer ids after string ids: read as strings
    loaded = load_for_evaluation(tmp_path / "kinds", target)
    assert loaded.data.episodes.n_episodes == logged.n_episodes
    (tmp_path / "clash").mkdir()
    pq.write_table(first, tmp_path / "clash" / "part-0.parquet")
    words = second.set_column(second.column_names.index("terminated"), "terminated",
                              pa.array([1.5] * len(second)))
    pq.write_table(words, tmp_path / "clash" / "part-1.parquet")
    with pytest.raises(McrlInputError, match="terminated"):
        load_for_evaluation(tmp_path / "clash", target)


def test_zero_padded_csv_ids_stay_the_strings_they_are(tmp_path, blackjack, logged):
    table = episode_table(logged)
    ids = table.column("episode_id").to_numpy()
    reward = table.column("reward").to_numpy().copy()
    reward[np.flatnonzero(ids == ids[0])[0]] = np.nan  # the first episode is set aside, named by its id
    table = table.set_column(table.column_names.index("reward"), "reward", pa.array(reward))
    for name, written in (("padded", [f"{i:06d}" for i in ids.tolist()]), ("plain", ids.tolist())):
        path = write_log(table.set_column(0, "episode_id", pa.array(written)), tmp_path / name, "csv")
        loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack, on_bad_episode="skip",
                                     quarantine_path=tmp_path / f"_{name}.quarantine.parquet")
        assert loaded.data.episodes.n_episodes == logged.n_episodes - 1
        assert loaded.skipped.episodes[0][0] == written[0]  # '000000' as written (it was 0), or the int 0


def test_logs_without_metadata_infer_spaces_or_take_them_from_env(tmp_path, blackjack):
    path = write_log(table_of(tiny_batch(), target_prob=np.full(6, 0.5)), tmp_path / "log", "csv")
    inferred = load_for_evaluation(path, {"column": "target_prob"}).data.episodes
    # Largest values in tiny_batch: player_sum 21, dealer_card 10, usable_ace 1, action 1.
    assert inferred.state_space == StateSpace.tuple_of([22, 11, 2], BLACKJACK.names) and inferred.n_actions == 2
    assert [inferred.state_space.observation(s) for s in inferred.state] == \
        [BLACKJACK.observation(s) for s in tiny_batch().state]
    assert load_for_evaluation(path, uniform_policy(BLACKJACK, 2)).data.episodes.state_space == BLACKJACK
    assert load_for_evaluation(path, {"column": "target_prob"}, env=blackjack).data.episodes.state_space == BLACKJACK


def test_spaces_from_every_source_must_agree(tmp_path, blackjack):
    path = write_episodes(tiny_batch(), tmp_path / "log.parquet", env_id="Blackjack-v1")
    other = StateSpace.tuple_of([32, 11, 2], BLACKJACK.names, starts=[0, 1, 0])
    message = error_of(path, uniform_policy(other, 2))
    assert message.startswith(f"{path}'s metadata has state space (sizes (32, 11, 2), starts (0, 0, 0)")
    assert "but target policy uniform has" in message
    assert "has number of actions 2, but the n_actions argument has 3" in error_of(path, n_actions=3)
    walk = mcrl.make("mcrl/RandomWalk5-v0")
    assert error_of(path, env=walk) == f"{path}: the log was recorded in Blackjack-v1, not {walk.id}"
    assert load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack).n_rows == 6


def test_a_discrete_state_column_and_episodes_of_many_lengths(tmp_path):
    walk = mcrl.make("mcrl/RandomWalk5-v0")
    batch = mcrl.simulate(walk, uniform_policy(walk.state_space, walk.n_actions), 60, seed=8, max_steps=9)
    assert 0 < batch.n_truncated < batch.n_episodes and len(set(batch.lengths.tolist())) >= 4
    path = write_log(episode_table(batch), tmp_path / "walk", "jsonl")
    assert json.loads(path.read_text().splitlines()[0]).keys() >= {"state"}
    loaded = load_for_evaluation(path, uniform_policy(walk.state_space, walk.n_actions), env=walk)
    assert_same_episodes(loaded.data.episodes, batch)
    episodes = loaded.data.episodes
    last = episodes.offsets[1:] - 1
    assert np.array_equal(episodes.truncated[last], batch.truncated[last])  # cut off and terminated kept apart
    assert episodes.n_truncated == batch.n_truncated


@pytest.mark.parametrize("format_", FORMATS)
def test_chunks_hold_whole_episodes_and_add_up_to_the_whole_load(tmp_path, blackjack, logged, format_):
    path = write_log(episode_table(logged), tmp_path / "log", format_)
    whole = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack).data
    longest = int(logged.lengths.max())
    for chunk_rows in (1, 2, 5, 64, 10_000):
        chunks = list(iter_evaluation_chunks(path, uniform_policy(BLACKJACK, 2), env=blackjack, chunk_rows=chunk_rows))
        assert len(chunks) >= min(3, -(-logged.n_steps // (chunk_rows + 2 * longest)))
        for chunk in chunks:
            episodes = chunk.episodes
            last = episodes.offsets[1:] - 1
            assert (episodes.terminated | episodes.truncated)[last].all()
            assert episodes.n_steps < 2 * chunk_rows + longest
        for name in ARRAYS[1:]:
            assert np.concatenate([getattr(c.episodes, name) for c in chunks]).tobytes() == \
                getattr(whole.episodes, name).tobytes()
        assert np.concatenate([c.log_ratio for c in chunks]).tobytes() == whole.log_ratio.tobytes()


@pytest.mark.parametrize("format_", FORMATS)
def test_a_log_read_in_many_blocks_is_the_log_read_in_one(tmp_path, blackjack, logged, format_):
    """The blocks are written in place into one allocation per array (sized by Parquet's row count, grown for the
    text formats): the same arrays as one block, bit for bit."""
    path = write_log(episode_table(logged), tmp_path / "log", format_)
    target = uniform_policy(BLACKJACK, 2)
    one = load_for_evaluation(path, target, env=blackjack, chunk_rows=10**7).data
    for chunk_rows in (3, 64):
        many = load_for_evaluation(path, target, env=blackjack, chunk_rows=chunk_rows).data
        assert_same_episodes(many.episodes, one.episodes)
        assert many.target_logp.tobytes() == one.target_logp.tobytes()
        assert many.log_ratio.tobytes() == one.log_ratio.tobytes()


def test_a_reader_abandoned_mid_file_returns_and_reads_the_same_batches_again(tmp_path, blackjack, logged):
    """The next batch is read ahead by a worker: leaving the loop early waits for it and nothing hangs."""
    path = write_episodes(logged, tmp_path / "log.parquet", row_group_size=40)
    target = uniform_policy(BLACKJACK, 2)
    for _ in range(3):
        chunks = iter(iter_evaluation_chunks(path, target, env=blackjack, chunk_rows=16))
        first = next(chunks)
        del chunks
    whole = load_for_evaluation(path, target, env=blackjack, chunk_rows=16).data
    n = first.episodes.n_steps
    assert first.log_ratio.tobytes() == whole.log_ratio[:n].tobytes()


# ------------------------------------------------------------------------------------------- column names


RENAMED = {"episode_id": "session", "t": "step", "player_sum": "hand", "action": "act", "reward": "r",
           "terminated": "done", "truncated": "cut", "behavior_prob": "p_logged"}


@pytest.mark.parametrize("format_", FORMATS)
def test_renamed_columns_are_read_through_the_mapping(tmp_path, blackjack, logged, format_):
    table = episode_table(logged).drop_columns(["behavior_logp"])
    table = table.rename_columns([RENAMED.get(name, name) for name in table.column_names])
    path = write_log(table, tmp_path / "renamed", format_)
    loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), columns=RENAMED, env=blackjack)
    episodes = loaded.data.episodes
    assert np.array_equal(episodes.state, logged.state) and np.array_equal(episodes.reward, logged.reward)
    np.testing.assert_allclose(episodes.behavior_logp, logged.behavior_logp, rtol=1e-15)
    bad = write_log(with_value(table, "r", 4, float("nan")), tmp_path / "bad", format_)
    episode = int(logged.episode_id[logged.step_episode[4]])
    assert error_of(bad, columns=RENAMED, env=blackjack) == \
        f"{bad}: column 'r' (reward), episode {episode}, row 4: reward nan is not finite"
    message = error_of(path, env=blackjack)
    assert message.startswith(f"{path}: missing column 'episode_id' (the file has session, step, hand,")


def test_a_mapping_names_only_known_columns(tmp_path, blackjack):
    path = write_log(episode_table(tiny_batch()), tmp_path / "log", "csv")
    message = error_of(path, columns={"episode": "session"}, env=blackjack)
    assert message.startswith("columns: unknown column name 'episode'; valid names are episode_id, t, player_sum, "
                              "dealer_card, usable_ace, action, reward, terminated, truncated, behavior_prob, "
                              "behavior_logp, behavior_policy_id, target_prob, target_logp, target_prob_<a>")
    assert "pass env or state_space" in error_of(path, columns={"player_sum": "hand"}, target={"column": "target_prob"})
    assert "both must be non-empty column names" in error_of(path, columns={"t": 3}, env=blackjack)
    assert "columns must map" in error_of(path, columns=["t"], env=blackjack)


# ----------------------------------------------------------------------------------------------- targets


def scored_table(batch: EpisodeBatch, target: TabularPolicy) -> pa.Table:
    """The log with the target's probabilities precomputed the way a production team would: of the logged action,
    as a log-probability, and for every action."""
    probs = target.probs[batch.state]
    taken = probs[np.arange(batch.n_steps), batch.action]
    return table_of(batch, target_prob=taken, target_logp=np.log(taken), target_prob_0=probs[:, 0],
                    target_prob_1=probs[:, 1])


@pytest.mark.parametrize("format_", FORMATS)
def test_a_target_from_the_policy_table_or_from_precomputed_columns_gives_the_same_ratios(
        tmp_path, blackjack, logged, soft_target, format_):
    path = write_log(scored_table(logged, soft_target), tmp_path / "scored", format_)
    from_table = load_for_evaluation(path, soft_target, env=blackjack).data
    from_prob = load_for_evaluation(path, {"column": "target_prob", "name": "new-model"}, env=blackjack).data
    from_logp = load_for_evaluation(path, {"column": "target_logp"}, env=blackjack).data
    vector_only = write_log(scored_table(logged, soft_target).drop_columns(["target_prob", "target_logp"]),
                            tmp_path / "vector", format_)
    from_vector = load_for_evaluation(vector_only, {"column": "target_prob"}).data  # n_actions from the columns
    expected = soft_target.log_prob(logged.state, logged.action) - logged.behavior_logp
    for data in (from_table, from_prob, from_logp, from_vector):
        assert data.log_ratio.tobytes() == expected.tobytes()
    assert (from_prob.target_name, from_logp.target_name) == ("new-model", "target_logp")
    assert from_prob.target_probs is None and from_table.target_probs is soft_target.probs


@pytest.mark.parametrize("column, row, value, problem", [
    ("target_prob", 4, 1.5, "target probability 1.5 is not in [0, 1]"),
    ("target_prob", 0, -0.25, "target probability -0.25 is not in [0, 1]"),
    ("target_prob", 5, float("nan"), "target probability nan is not in [0, 1]"),
    ("target_prob", 2, None, "value is missing (null)"),
    ("target_prob", 3, 0.6, "target probability 0.6 disagrees with 'target_prob_1' = 0.5 for action 1"),
    ("target_prob_0", 1, 0.75, "target probabilities sum to 1.25, not 1 (within 1e-06)"),
    ("target_prob_1", 1, 1.5, "target probability 1.5 is not in [0, 1]"),
])
@pytest.mark.parametrize("format_", FORMATS)
def test_bad_target_probabilities_name_column_episode_and_row(tmp_path, column, row, value, problem, format_):
    table = scored_table(tiny_batch(), uniform_policy(BLACKJACK, 2))
    path = write_log(with_value(table, column, row, value), tmp_path / "log", format_)
    columns = "columns 'target_prob_0'/'target_prob_1'" if "sum" in problem else f"column {column!r}"
    message = error_of(path, {"column": "target_prob"}, state_space=BLACKJACK)
    assert message == f"{path}: {columns}, episode {TINY_EPISODE[row]}, row {row}: {problem}"


@pytest.mark.parametrize("row, value, problem", [
    (4, 0.5, "target log-probability 0.5 is not <= 0"),
    (0, float("nan"), "target log-probability nan is not <= 0"),
    (1, float("inf"), "target log-probability inf is not <= 0"),
])
def test_bad_target_log_probabilities(tmp_path, row, value, problem):
    table = table_of(tiny_batch(), target_logp=np.log(np.full(6, 0.5)))
    path = write_log(with_value(table, "target_logp", row, value), tmp_path / "log", "parquet")
    assert error_of(path, {"column": "target_logp"}) == \
        f"{path}: column 'target_logp', episode {TINY_EPISODE[row]}, row {row}: {problem}"
    zero = write_log(with_value(table, "target_logp", row, -float("inf")), tmp_path / "zero", "parquet")
    assert load_for_evaluation(zero, {"column": "target_logp"}).data.target_logp[row] == -np.inf  # pi = 0 is fine


def test_target_columns_must_be_present_and_complete(tmp_path):
    table = scored_table(tiny_batch(), uniform_policy(BLACKJACK, 2))
    path = write_log(table.drop_columns(["target_prob_0", "target_prob_1", "target_prob"]), tmp_path / "a", "csv")
    assert "missing column 'target_prob' (the file has episode_id" in error_of(path, {"column": "target_prob"})
    renamed = write_log(table.rename_columns([{"target_logp": "score"}.get(n, n) for n in table.column_names]),
                        tmp_path / "b", "parquet")
    assert "missing column 'target_logp'" in error_of(renamed, {"column": "target_logp"})
    assert load_for_evaluation(renamed, {"column": "target_logp"}, columns={"target_logp": "score"}).n_rows == 6
    gap = write_log(table.drop_columns(["target_prob_0"]), tmp_path / "c", "parquet")
    assert "target probability columns for actions [1] but not 'target_prob_0'" in \
        error_of(gap, {"column": "target_prob"})
    three = write_log(table.append_column("target_prob_2", pa.array(np.zeros(6))), tmp_path / "d", "parquet")
    assert "target_prob_<a> columns has number of actions 3" in error_of(three, {"column": "target_prob"})
    for spec in ({"column": "prob"}, {"column": "target_prob", "model": "x"}, "target_prob", None):
        assert "target" in error_of(path, spec if spec is not None else 42)


@pytest.mark.parametrize("format_", FORMATS)
def test_states_the_target_policy_does_not_define(tmp_path, blackjack, format_):
    defined = np.ones(BLACKJACK.n, bool)
    defined[BLACKJACK.index((4, 1, 0))] = False
    partial = TabularPolicy(np.full((BLACKJACK.n, 2), 0.5), defined, BLACKJACK, "partial")
    path = write_log(episode_table(tiny_batch()), tmp_path / "log", format_)
    assert error_of(path, partial, env=blackjack) == (
        f"{path}: columns 'player_sum'/'dealer_card'/'usable_ace', episode 9, row 3: the target policy partial does "
        f"not define state [4, 1, 0]")
    loaded = load_for_evaluation(path, partial, env=blackjack, on_bad_episode="skip",
                                 quarantine_path=tmp_path / "q.parquet")
    assert loaded.data.episodes.episode_id.tolist() == [3, 7] and loaded.skipped.episodes[0][0] == 9


# ------------------------------------------------------------------------------------- behaviour policy ids


def test_several_behavior_policies_in_one_log(tmp_path, blackjack):
    uniform = uniform_policy(BLACKJACK, 2)
    greedyish = epsilon_greedy_policy(np.tile([0.0, 1.0], (BLACKJACK.n, 1)), 0.4, BLACKJACK)
    first = mcrl.simulate(blackjack, uniform, 30, seed=1)
    second = mcrl.simulate(blackjack, greedyish, 20, seed=2)
    both = mcrl.concatenate([first, second])
    ids = ["uniform"] * first.n_steps + ["hit-more"] * second.n_steps
    table = table_of(both, behavior_policy_id=ids)
    for format_ in FORMATS:
        path = write_log(table, tmp_path / "mixed", format_)
        loaded = load_for_evaluation(path, uniform, env=blackjack, chunk_rows=16)
        assert loaded.behavior_policy_ids == {"uniform": 30, "hit-more": 20}
        assert loaded.episode_behavior_policy.tolist() == [0] * 30 + [1] * 20
        # Each episode is weighed against its own logged behaviour probabilities.
        expected = uniform.log_prob(both.state, both.action) - np.concatenate(
            [uniform.log_prob(first.state, first.action), greedyish.log_prob(second.state, second.action)])
        np.testing.assert_array_equal(loaded.data.log_ratio, expected)
    integers = write_log(table_of(both, behavior_policy_id=[7] * first.n_steps + [9] * second.n_steps),
                         tmp_path / "integers", "parquet")
    assert load_for_evaluation(integers, uniform).behavior_policy_ids == {"7": 30, "9": 20}


@pytest.mark.parametrize("format_", FORMATS)
def test_an_episode_has_one_behavior_policy_id(tmp_path, format_):
    table = table_of(tiny_batch(), behavior_policy_id=["a", "a", "b", "b", "c", "b"])
    path = write_log(table, tmp_path / "log", format_)
    assert error_of(path, state_space=BLACKJACK) == (
        f"{path}: column 'behavior_policy_id', episode 9, row 4: behaviour policy id 'c' differs from 'b' on the "
        f"episode's earlier steps; an episode has one behaviour policy")
    missing = write_log(with_value(table, "behavior_policy_id", 2, None), tmp_path / "null", format_)
    assert error_of(missing, state_space=BLACKJACK).endswith(
        "column 'behavior_policy_id', episode 7, row 2: value is missing (null)")
    loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), state_space=BLACKJACK, on_bad_episode="skip",
                                 quarantine_path=tmp_path / "q.parquet")
    assert loaded.behavior_policy_ids == {"a": 1, "b": 1} and loaded.episode_behavior_policy.tolist() == [0, 1]


# ------------------------------------------------------------------------------- bad input: one line each

NAN, INF = float("nan"), float("inf")
ROW_CASES = [  # (column, row, value, the message after "column 'X', episode E, row R: ")
    ("behavior_prob", 1, 0.0, "probability 0.0 is not in (0, 1]"),
    ("behavior_prob", 4, -0.5, "probability -0.5 is not in (0, 1]"),
    ("behavior_prob", 4, 1.5, "probability 1.5 is not in (0, 1]"),
    ("behavior_prob", 5, NAN, "probability nan is not in (0, 1]"),
    ("behavior_logp", 2, 0.25, "log-probability 0.25 is not finite and <= 0"),
    ("behavior_logp", 0, NAN, "log-probability nan is not finite and <= 0"),
    ("reward", 5, NAN, "reward nan is not finite"),
    ("reward", 3, INF, "reward inf is not finite"),
    ("reward", 4, -1e300, "reward -1e+300 is beyond +-1e+100, where the estimators' sums of squares overflow "
                          "float64: rescale the rewards"),
    ("reward", 2, None, "value is missing (null)"),
    ("action", 2, 2, "action 2 is outside [0, 1]"),
    ("player_sum", 3, 32, "value 32 is outside [0, 31]"),
    ("usable_ace", 0, -1, "value -1 is outside [0, 1]"),
]


@pytest.mark.parametrize("format_", FORMATS)
@pytest.mark.parametrize("column, row, value, problem", ROW_CASES)
def test_a_bad_value_names_column_episode_and_row(tmp_path, blackjack, format_, column, row, value, problem):
    path = write_log(with_value(episode_table(tiny_batch()), column, row, value), tmp_path / "log", format_)
    assert error_of(path, env=blackjack) == f"{path}: column {column!r}, episode {TINY_EPISODE[row]}, row {row}: " \
                                             f"{problem}"


@pytest.mark.parametrize("format_", FORMATS)
def test_an_unknown_behavior_probability_cannot_be_evaluated(tmp_path, blackjack, format_):
    table = with_value(with_value(episode_table(tiny_batch()), "behavior_prob", 4, None), "behavior_logp", 4, None)
    path = write_log(table, tmp_path / "log", format_)
    assert error_of(path, env=blackjack) == (
        f"{path}: columns 'behavior_prob'/'behavior_logp', episode 9, row 4: the behaviour probability is unknown "
        f"(null); off-policy evaluation needs b(A_t | S_t) on every step")


EPISODE_CASES = [  # (column, values, the message after the file name)
    ("t", [1, 2, 0, 0, 1, 2], "column 't', episode 3, row 0: the episode starts at t=1, expected t=0"),
    ("t", [0, 1, 0, 0, 2, 3], "column 't', episode 9, row 4: t=2 follows t=0, expected t=1"),
    ("t", [0, 1, 0, 0, 1, 1], "column 't', episode 9, row 5: duplicate t=1"),
    ("episode_id", [3, 3, 7, 3, 3, 3], "column 'episode_id', episode 3, row 3: episode 3 appears again after "
                                       "other episodes (its first rows start at row 0 of {path}); the rows of each "
                                       "episode must be contiguous"),
    ("terminated", [False, False, True, False, False, False], "columns 'terminated'/'truncated', episode 3, row 1: "
     "the episode's last step (t=1) has neither flag set, and episode 7 starts at the next row"),
    ("truncated", [False] * 6, "columns 'terminated'/'truncated', episode 9, row 5: the log ends, but the "
                               "episode's last step (t=2) has neither flag set"),
    ("truncated", [True, False, False, False, False, True], "columns 'terminated'/'truncated', episode 3, row 1: "
     "the episode goes on at t=1 after a step with a flag set; only an episode's last step may set one"),
]


@pytest.mark.parametrize("format_", FORMATS)
@pytest.mark.parametrize("column, values, problem", EPISODE_CASES)
def test_a_broken_episode_names_column_episode_and_row(tmp_path, blackjack, format_, column, values, problem):
    table = episode_table(tiny_batch())
    table = with_column(table, column, values, table.schema.field(column).type)
    path = write_log(table, tmp_path / "log", format_)
    for chunk_rows in (1, 4, 100):
        assert error_of(path, env=blackjack, chunk_rows=chunk_rows) == f"{path}: {problem.replace('{path}', str(path))}"


TYPE_CASES = [  # (format, column, row, the file's text for the value, the problem)
    ("csv", "reward", 3, "abc", "value 'abc' is not a number"),
    ("csv", "t", 4, "1.0", "value '1.0' is not an integer"),
    ("csv", "action", 0, "+1", "value '+1' is not an integer"),
    ("csv", "terminated", 1, "yes", "value 'yes' is not true or false"),
    ("csv", "terminated", 1, "", "value is missing (null)"),  # as Parquet and JSON Lines say; was "value None is"
    ("csv", "behavior_prob", 2, "0,5", None),  # an extra field: the row cannot be read at all
    ("jsonl", "reward", 3, '"abc"', 'value "abc" is not a number'),
    ("jsonl", "t", 4, "1.5", "value 1.5 is not an integer"),
    ("jsonl", "terminated", 1, "1", "value 1 is not true or false"),
    ("jsonl", "player_sum", 5, "[21]", "value [21] is not an integer"),
    ("jsonl", "action", 2, "true", "value true is not an integer"),
]


@pytest.mark.parametrize("format_, column, row, text, problem", TYPE_CASES)
def test_a_value_of_the_wrong_type_in_a_text_log(tmp_path, blackjack, format_, column, row, text, problem):
    path = write_log(episode_table(tiny_batch()), tmp_path / "log", format_)
    lines = path.read_text().splitlines()
    if format_ == "csv":
        header = [name.strip('"') for name in lines[0].split(",")]
        cells = lines[row + 1].split(",")
        cells[header.index(column)] = text
        lines[row + 1] = ",".join(cells)
    else:
        record = json.loads(lines[row])
        record[column] = "@@"
        lines[row] = json.dumps(record).replace('"@@"', text)
    path.write_text("\n".join(lines) + "\n")
    message = error_of(path, env=blackjack)
    if problem is None:
        assert message.startswith(f"{path}: row {row}: not a readable CSV row (CSV parse error: Expected 11 columns, "
                                  "got 12")
    else:
        assert message == f"{path}: column {column!r}, episode {TINY_EPISODE[row]}, row {row}: {problem}"
        skipped = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack, on_bad_episode="skip",
                                      quarantine_path=tmp_path / "q.parquet")
        assert skipped.skipped.episodes == ((TINY_EPISODE[row], message),)


def test_large_integer_ids_in_json_lines_are_read_exactly(tmp_path, blackjack):
    """A fractional-looking id makes pyarrow read the column as double, which would round 2^60 + 1."""
    path = write_log(episode_table(tiny_batch()), tmp_path / "log", "jsonl")
    lines = path.read_text().splitlines()
    ids = [2**60 + 1, 2**60 + 1, 2**60 + 3, 4 * 10**18, 4 * 10**18, 4 * 10**18]
    for row, id_ in enumerate(ids):
        record = json.loads(lines[row])
        record["episode_id"] = float(id_) if row == 3 else id_
        lines[row] = json.dumps(record)
    path.write_text("\n".join(lines) + "\n")
    assert pa_json.read_json(path).column("episode_id").type == pa.float64()
    loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack)
    assert loaded.data.episodes.episode_id.tolist() == [2**60 + 1, 2**60 + 3, 4 * 10**18]


def test_a_parquet_column_of_the_wrong_type(tmp_path):
    table = episode_table(tiny_batch())
    cases = [("t", pa.float64(), "integer"), ("reward", pa.string(), "floating-point or integer"),
             ("terminated", pa.int8(), "bool"), ("behavior_prob", pa.int64(), "floating-point")]
    for column, type_, expected in cases:
        values = [str(v) for v in table.column(column).to_pylist()] if type_ == pa.string() else \
            [1] * 6 if column == "behavior_prob" else table.column(column).cast(type_).to_pylist()
        path = write_log(with_column(table, column, values, type_), tmp_path / column, "parquet")
        assert error_of(path) == f"{path}: column {column!r} has type {type_}, expected {expected}"
        with pytest.raises(McrlInputError):  # not an episode's fault: skipping does not help
            load_for_evaluation(path, uniform_policy(BLACKJACK, 2), on_bad_episode="skip",
                                quarantine_path=tmp_path / "q.parquet")
    big = with_column(table, "action", [1, 0, 0, 2**64 - 1, 1, 0], pa.uint64())
    path = write_log(big, tmp_path / "big", "parquet")
    assert error_of(path) == f"{path}: column 'action', episode 9, row 3: value 18446744073709551615 does not fit in " \
                             f"int64"


def test_a_duplicated_parquet_column_is_one_line_naming_it_in_every_reader(tmp_path):
    table = episode_table(tiny_batch())
    doubled = pa.Table.from_arrays([*table.columns, table.column("reward")], names=[*table.column_names, "reward"])
    path = write_log(doubled.replace_schema_metadata(table.schema.metadata), tmp_path / "doubled", "parquet")
    expected = f"{path}: column 'reward' appears twice (columns {table.column_names.index('reward')} and " \
               f"{len(table.columns)}); every column name must be unique"
    assert error_of(path) == expected
    with pytest.raises(McrlInputError, match=r"appears twice"):
        list(iter_evaluation_chunks(path, uniform_policy(BLACKJACK, 2)))


def test_a_folder_with_data_it_would_not_read_is_refused_naming_the_entry(tmp_path):
    table = episode_table(tiny_batch())
    (tmp_path / "log").mkdir()
    pq.write_table(table.slice(0, 2), tmp_path / "log" / "part-0.parquet")
    text = tmp_path / "log" / "part-1.csv"
    pa_csv.write_csv(table.slice(2), text)
    assert error_of(tmp_path / "log").startswith(f"{text}: not a .parquet file, in the log folder")
    text.unlink()
    pq.write_table(table.slice(2), tmp_path / "log" / "part-1.PARQUET")
    assert load_for_evaluation(tmp_path / "log", uniform_policy(BLACKJACK, 2)).n_rows == 6


@pytest.mark.parametrize("format_", FORMATS)
@pytest.mark.parametrize("column", ["episode_id", "t", "player_sum", "action", "reward", "terminated", "truncated"])
def test_a_missing_column(tmp_path, blackjack, format_, column):
    path = write_log(episode_table(tiny_batch()).drop_columns([column]), tmp_path / "log", format_)
    message = error_of(path, env=blackjack, on_bad_episode="skip", quarantine_path=tmp_path / "q.parquet")
    assert message.startswith(f"{path}: missing column {column!r} (the file has ")
    assert not (tmp_path / "q.parquet").exists() and not (tmp_path / "q.parquet.partial").exists()


@pytest.mark.parametrize("format_", FORMATS)
def test_missing_behavior_columns_and_rows_without_an_episode(tmp_path, blackjack, format_):
    table = episode_table(tiny_batch())
    path = write_log(table.drop_columns(["behavior_prob", "behavior_logp"]), tmp_path / "log", format_)
    assert "missing column 'behavior_logp' (or 'behavior_prob')" in error_of(path, env=blackjack)
    path = write_log(with_value(table, "episode_id", 4, None), tmp_path / "ids", format_)
    message = error_of(path, env=blackjack, on_bad_episode="skip", quarantine_path=tmp_path / "q.parquet")
    assert message == f"{path}: column 'episode_id', row 4: value is missing (null); every row needs the id of its " \
                      f"episode"


def test_empty_files(tmp_path, blackjack):
    table = episode_table(tiny_batch())
    empty_parquet = write_log(table.slice(0, 0), tmp_path / "empty", "parquet")
    header_only = write_log(table.slice(0, 0), tmp_path / "header", "csv")
    no_bytes = [tmp_path / name for name in ("nothing.csv", "nothing.jsonl")]
    blank = tmp_path / "blank.jsonl"
    blank.write_text("\n  \n\n")
    for path in no_bytes:
        path.write_bytes(b"")
    for path in [empty_parquet, header_only, *no_bytes, blank]:
        assert error_of(path, env=blackjack) == f"{path}: the episode log is empty (no rows)"


def test_a_csv_cell_that_is_not_text_is_named_by_its_column(tmp_path, blackjack):
    csv = write_log(episode_table(tiny_batch()), tmp_path / "log", "csv")
    lines = csv.read_bytes().split(b"\n")
    cells = lines[3].split(b",")
    cells[2] = b"\xff\xfe"  # player_sum, the file's third column
    lines[3] = b",".join(cells)
    csv.write_bytes(b"\n".join(lines))
    assert error_of(csv, env=blackjack) == (f"{csv}: not a readable CSV file (In column 'player_sum': CSV conversion "
                                            "error to string: invalid UTF8 data, in its first block of rows)")


def test_corrupted_files(tmp_path, blackjack):
    table = episode_table(tiny_batch())
    good = write_log(table, tmp_path / "good", "parquet").read_bytes()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(good[: len(good) // 2])
    assert error_of(cut).startswith(f"{cut}: not a readable Parquet file (")
    lines = write_log(table, tmp_path / "log", "jsonl").read_text().splitlines()
    broken = tmp_path / "broken.jsonl"
    broken.write_text("\n".join([*lines[:2], "", lines[2][:-5], *lines[3:]]) + "\n")
    message = error_of(broken, env=blackjack)
    assert message.startswith(f"{broken}: row 2 (line 4): not valid JSON (")
    array = tmp_path / "array.jsonl"
    array.write_text(lines[0] + "\n[1, 2]\n")
    assert error_of(array, env=blackjack) == f"{array}: row 1 (line 2): expected a JSON object, found [1, 2]"
    latin = tmp_path / "latin.jsonl"
    latin.write_bytes((lines[0] + "\n").encode() + b'{"reward": "\xe9"}\n')
    assert error_of(latin, env=blackjack) == f"{latin}: line 2: not valid JSON Lines (the text is not UTF-8)"
    twice = tmp_path / "twice.jsonl"
    twice.write_text(lines[0] + "\n" + lines[1].replace('{"episode_id": 3,', '{"episode_id": 3, "t": 1,') + "\n")
    assert error_of(twice, env=blackjack) == (f'{twice}: row 1 (line 2): the key "t" appears twice in one JSON object; '
                                                "each key must appear once")
    gz = tmp_path / "log.csv.gz"
    gz.write_bytes(gzip.compress(write_log(table, tmp_path / "log", "csv").read_bytes())[:-30])
    assert error_of(gz, env=blackjack).startswith(f"{gz}: ")
    assert error_of(tmp_path / "log.txt") .startswith(f"{tmp_path / 'log.txt'}: unknown log format")
    assert error_of(tmp_path / "nowhere.csv") == f"{tmp_path / 'nowhere.csv'}: no such file or folder"


# ------------------------------------------------------------------------------------------ skip and quarantine


def corrupted_log(batch: EpisodeBatch) -> tuple[pa.Table, dict[int, str]]:
    """The log of ``batch`` with six episodes broken in six ways: episode position -> the column at fault."""
    table = episode_table(batch)
    starts = batch.offsets[:-1]
    broken = {}

    def episode_with(length_at_least: int, after: int) -> int:
        return next(i for i in range(after, batch.n_episodes) if batch.lengths[i] >= length_at_least)

    i = episode_with(1, 3)
    table = with_value(table, "behavior_prob", int(starts[i]), 1.5)
    broken[i] = "behavior_prob"
    i = episode_with(2, i + 5)
    table = with_value(table, "t", int(starts[i]) + 1, 5)
    broken[i] = "t"
    i = episode_with(1, i + 5)
    table = with_value(table, "reward", int(batch.offsets[i + 1]) - 1, float("nan"))
    broken[i] = "reward"
    i = episode_with(1, i + 5)
    last = int(batch.offsets[i + 1]) - 1
    table = with_value(with_value(table, "terminated", last, False), "truncated", last, False)
    broken[i] = "terminated"
    i = episode_with(1, i + 5)
    table = with_value(table, "player_sum", int(starts[i]), 40)
    broken[i] = "player_sum"
    i = batch.n_episodes - 1  # the last episode: its end is the end of the log
    table = with_value(table, "action", int(starts[i]), 9)
    broken[i] = "action"
    return table, broken


@pytest.mark.parametrize("format_", FORMATS)
def test_skip_sets_exactly_the_bad_episodes_aside_and_the_counts_add_up(tmp_path, blackjack, logged, format_):
    table, broken = corrupted_log(logged)
    path = write_log(table, tmp_path / "log", format_)
    quarantine = tmp_path / "report" / "quarantine.parquet"
    quarantine.parent.mkdir()
    loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), env=blackjack, on_bad_episode="skip",
                                 quarantine_path=quarantine, chunk_rows=32)
    bad = sorted(broken)
    good = [i for i in range(logged.n_episodes) if i not in broken]
    assert_same_episodes(loaded.data.episodes, logged.select(good))
    skipped_rows = int(logged.lengths[bad].sum())
    assert loaded.skipped.n_episodes == len(bad) and loaded.skipped.n_rows == skipped_rows
    assert loaded.n_rows == loaded.data.episodes.n_steps + loaded.skipped.n_rows == logged.n_steps
    assert loaded.n_episodes_read == loaded.data.episodes.n_episodes + loaded.skipped.n_episodes
    assert [episode for episode, _ in loaded.skipped.episodes] == logged.episode_id[bad].tolist()
    for (_, reason), i in zip(loaded.skipped.episodes, bad, strict=True):
        columns = "columns 'terminated'/'truncated'" if broken[i] == "terminated" else f"column {broken[i]!r}"
        assert reason.startswith(f"{path}: {columns}, episode {logged.episode_id[i]}, row ")
    assert loaded.quarantine_path == quarantine and not quarantine.with_name("quarantine.parquet.partial").exists()
    held = pq.read_table(quarantine)
    assert held.column_names == [*table.column_names, "quarantine_reason"]
    rows = np.concatenate([np.arange(logged.offsets[i], logged.offsets[i + 1]) for i in bad])
    original = table.take(pa.array(rows))
    for name in ("episode_id", "t", "action", "terminated", "truncated", "behavior_logp"):
        assert held.column(name).to_pylist() == original.column(name).cast(held.schema.field(name).type).to_pylist()
    reasons = held.column("quarantine_reason").to_pylist()
    assert reasons == np.repeat([reason for _, reason in loaded.skipped.episodes], logged.lengths[bad]).tolist()
    first_error = error_of(path, env=blackjack)
    assert first_error == loaded.skipped.episodes[0][1]  # error mode stops at the first of them


def test_the_quarantine_does_not_depend_on_the_chunk_size(tmp_path, blackjack, logged):
    table, _ = corrupted_log(logged)
    path = write_log(table, tmp_path / "log", "parquet")
    tables = []
    for chunk_rows in (1, 7, 50, 100_000):
        target = tmp_path / f"q{chunk_rows}.parquet"
        loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), on_bad_episode="skip",
                                     quarantine_path=target, chunk_rows=chunk_rows)
        tables.append((pq.read_table(target), loaded.data.log_ratio))
    for held, log_ratio in tables[1:]:
        assert json.dumps(held.to_pylist()) == json.dumps(tables[0][0].to_pylist())  # NaN rewards included
        assert held.schema.equals(tables[0][0].schema) and log_ratio.tobytes() == tables[0][1].tobytes()


def test_an_episode_split_in_two_keeps_its_first_part_and_sets_the_second_aside(tmp_path):
    table = with_column(episode_table(tiny_batch()), "episode_id", [3, 3, 7, 3, 3, 3], pa.int64())
    table = with_column(table, "t", [0, 1, 0, 0, 1, 2], pa.int64())
    path = write_log(table, tmp_path / "log", "parquet")
    loaded = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), on_bad_episode="skip",
                                 quarantine_path=tmp_path / "q.parquet")
    assert loaded.data.episodes.episode_id.tolist() == [3, 7]
    assert loaded.skipped.n_rows == 3 and "episode 3 appears again" in loaded.skipped.episodes[0][1]
    assert loaded.n_rows == 6


def test_skip_mode_needs_a_safe_quarantine_path_and_some_good_episodes(tmp_path, blackjack):
    table = episode_table(tiny_batch())
    path = write_log(table, tmp_path / "log", "parquet")
    assert "needs quarantine_path" in error_of(path, on_bad_episode="skip")
    assert "one of the log's files" in error_of(path, on_bad_episode="skip", quarantine_path=path)
    assert "does not exist" in error_of(path, on_bad_episode="skip", quarantine_path=tmp_path / "no" / "q.parquet")
    (tmp_path / "folder").mkdir()
    pq.write_table(table, tmp_path / "folder" / "part-0.parquet")
    assert "inside the log folder" in error_of(tmp_path / "folder", on_bad_episode="skip",
                                               quarantine_path=tmp_path / "folder" / "q.parquet")
    assert "inside the log folder" in error_of(tmp_path / "folder", on_bad_episode="skip",
                                               quarantine_path=tmp_path / "folder" / "q.PARQUET")  # read too
    assert "'error' or 'skip'" in error_of(path, on_bad_episode="drop")
    clean = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), on_bad_episode="skip",
                                quarantine_path=tmp_path / "clean.parquet")
    assert clean.skipped.n_episodes == 0 and pq.read_table(tmp_path / "clean.parquet").num_rows == 0
    again = load_for_evaluation(path, uniform_policy(BLACKJACK, 2), on_bad_episode="skip",
                                quarantine_path=tmp_path / "clean.parquet")  # a quarantine file is replaced
    assert again.skipped.n_episodes == 0
    other = tmp_path / "other.parquet"  # any other file is kept: it was once replaced by an empty quarantine
    pq.write_table(table, other)
    assert error_of(path, on_bad_episode="skip", quarantine_path=other) == (
        f"quarantine file {other} exists and is not a quarantine file (it has no 'quarantine_reason' column), so it "
        "would be lost; give another path or remove it")
    assert pq.read_table(other).equals(table)
    hopeless = write_log(with_column(table, "reward", [NAN] * 6, pa.float64()), tmp_path / "hopeless", "parquet")
    message = error_of(hopeless, on_bad_episode="skip", quarantine_path=tmp_path / "all.parquet")
    assert message == f"{hopeless}: no episode is left to evaluate: all 3 episodes were set aside (see " \
                      f"{tmp_path / 'all.parquet'})"
    assert pq.read_table(tmp_path / "all.parquet").num_rows == 6


# ------------------------------------------------------------------------------------ property-based tests

SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                       HealthCheck.function_scoped_fixture])
SPACES = st.one_of(
    st.builds(StateSpace.discrete, st.integers(1, 6), st.integers(-2, 2)),
    st.builds(lambda sizes: StateSpace.tuple_of(sizes, [f"c{k}" for k in range(len(sizes))]),
              st.lists(st.integers(1, 4), min_size=2, max_size=3)),
)


def random_batch(seed: int, space: StateSpace, n_actions: int, lengths) -> EpisodeBatch:
    gen = spawn_generators(seed, 1)[0]
    lengths = np.asarray(lengths, np.int64)
    n = int(lengths.sum())
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    cut = gen.random(len(lengths)) < 0.3
    terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
    terminated[offsets[1:][~cut] - 1] = True
    truncated[offsets[1:][cut] - 1] = True
    return EpisodeBatch(offsets, gen.integers(0, space.n, n), gen.integers(0, n_actions, n), gen.normal(0, 3, n),
                        terminated, truncated, np.log(gen.uniform(0.05, 1.0, n)), space, n_actions,
                        np.cumsum(gen.integers(1, 4, len(lengths))))


# A row-level corruption that breaks exactly one episode, whatever the values around it.
CORRUPTIONS = [
    ("behavior_prob", lambda v: 0.0), ("behavior_prob", lambda v: 2.0), ("behavior_logp", lambda v: 0.5),
    ("reward", lambda v: float("nan")), ("reward", lambda v: None), ("action", lambda v: 99),
    ("t", lambda v: v + 7), ("target_prob", lambda v: 1.25), ("target_prob", lambda v: None),
]


@SLOW
@given(seed=st.integers(0, 2**31), space=SPACES, n_actions=st.integers(1, 3),
       lengths=st.lists(st.integers(1, 5), min_size=2, max_size=12), data=st.data())
def test_random_row_corruptions_fail_cleanly_or_are_quarantined_exactly(tmp_path, seed, space, n_actions, lengths,
                                                                        data):
    batch = random_batch(seed, space, n_actions, lengths)
    target = uniform_policy(space, n_actions)
    table = table_of(batch, target_prob=np.exp(target.log_prob(batch.state, batch.action)))
    rows = data.draw(st.lists(st.integers(0, batch.n_steps - 1), max_size=4, unique=True))
    bad_episodes = set()
    for row in rows:
        column, corrupt = data.draw(st.sampled_from(CORRUPTIONS))
        table = with_value(table, column, row, corrupt(table.column(column)[row].as_py()))
        bad_episodes.add(int(batch.step_episode[row]))
    format_ = data.draw(st.sampled_from(FORMATS))
    chunk_rows = data.draw(st.integers(1, 16))
    with tempfile.TemporaryDirectory() as folder:
        path = write_log(table, Path(folder) / "log", format_)
        arguments = {"state_space": space, "n_actions": n_actions, "chunk_rows": chunk_rows}
        spec = {"column": "target_prob"}
        if bad_episodes:
            with pytest.raises(McrlInputError) as caught:
                load_for_evaluation(path, spec, **arguments)
            first = min(bad_episodes)
            assert "\n" not in str(caught.value) and f", episode {batch.episode_id[first]}, row " in str(caught.value)
        quarantine = Path(folder) / "q.parquet"
        good = [i for i in range(batch.n_episodes) if i not in bad_episodes]
        if not good:
            with pytest.raises(McrlInputError, match="no episode is left"):
                load_for_evaluation(path, spec, on_bad_episode="skip", quarantine_path=quarantine, **arguments)
        else:
            loaded = load_for_evaluation(path, spec, on_bad_episode="skip", quarantine_path=quarantine, **arguments)
            assert_same_episodes(loaded.data.episodes, batch.select(good))
            assert loaded.n_rows == batch.n_steps == loaded.data.episodes.n_steps + loaded.skipped.n_rows
        held = pq.read_table(quarantine)
        expected = sorted(batch.episode_id[sorted(bad_episodes)].tolist())
        assert sorted(set(held.column("episode_id").to_pylist())) == expected
        assert held.num_rows == int(batch.lengths[sorted(bad_episodes)].sum())


def damaged(table: pa.Table, format_: str, folder: Path, draw) -> Path:
    """A log damaged at random: rows shuffled or dropped, columns dropped, bytes flipped, or the file cut."""
    damage = draw(st.sampled_from(["shuffle", "drop_rows", "drop_column", "flip", "cut", "duplicate"]))
    n = table.num_rows
    if damage == "shuffle":
        table = table.take(pa.array(draw(st.permutations(range(n)))))
    elif damage == "drop_rows":
        keep = draw(st.lists(st.booleans(), min_size=n, max_size=n))
        table = table.filter(pa.array(keep))
    elif damage == "drop_column":
        table = table.drop_columns([draw(st.sampled_from(table.column_names))])
    elif damage == "duplicate":
        row = draw(st.integers(0, n - 1))
        table = pa.concat_tables([table.slice(0, row + 1), table.slice(row)])
    path = write_log(table, folder / "log", format_)
    data = bytearray(path.read_bytes())
    if damage == "flip" and data:
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    elif damage == "cut":
        data = data[: draw(st.integers(0, len(data)))]
    path.write_bytes(bytes(data))
    return path


@SLOW
@given(seed=st.integers(0, 2**31), space=SPACES, lengths=st.lists(st.integers(1, 4), min_size=1, max_size=8),
       data=st.data())
def test_random_damage_never_escapes_as_another_exception(seed, space, lengths, data):
    batch = random_batch(seed, space, 2, lengths)
    format_ = data.draw(st.sampled_from(FORMATS))
    mode = data.draw(st.sampled_from(["error", "skip"]))
    with tempfile.TemporaryDirectory() as folder:
        path = damaged(table_of(batch), format_, Path(folder), data.draw)
        quarantine = Path(folder) / "q.parquet"
        try:
            loaded = load_for_evaluation(path, uniform_policy(space, 2), state_space=space, n_actions=2,
                                         on_bad_episode=mode, quarantine_path=quarantine,
                                         chunk_rows=data.draw(st.integers(1, 9)))
        except McrlInputError as error:
            assert "\n" not in str(error) and str(error)
            return
        assert loaded.n_rows == loaded.data.episodes.n_steps + loaded.skipped.n_rows
        if mode == "skip":
            assert pq.read_table(quarantine).num_rows == loaded.skipped.n_rows


def test_a_footer_whose_column_names_do_not_decode_is_one_error_line(tmp_path):
    """Found by the test above: a byte flipped in a column name of the footer made pyarrow raise
    UnicodeDecodeError while opening the file, which escaped as a traceback."""
    path = write_log(table_of(random_batch(0, StateSpace.discrete(3), 2, [1, 2])), tmp_path / "log", "parquet")
    data = bytearray(path.read_bytes())
    footer = len(data) - 8 - int.from_bytes(data[-8:-4], "little")  # the footer ends with its length and b"PAR1"
    at = data.index(b"episode_id", footer)  # the name in the footer's schema
    data[at] = 0x80  # not a UTF-8 start byte
    path.write_bytes(bytes(data))
    with pytest.raises(McrlInputError) as caught:
        load_for_evaluation(path, uniform_policy(StateSpace.discrete(3), 2), state_space=StateSpace.discrete(3),
                            n_actions=2)
    assert str(caught.value).startswith(f"{path}: not a readable Parquet file") and "\n" not in str(caught.value)


@given(st.text(alphabet="0123456789+-.eEinfaINFAtyx ", max_size=12))
def test_the_csv_number_grammar_accepts_only_what_arrow_parses(text):
    for pattern, type_ in ((INTEGER_PATTERN, pa.int64()), (FLOAT_PATTERN, pa.float64())):
        if pc.match_substring_regex(pa.array([text]), pattern)[0].as_py():
            pc.cast(pa.array([text]), type_)  # must not raise


JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                        st.floats(allow_nan=False, allow_infinity=False),
                        st.text(st.characters(blacklist_categories=("Cs",)), max_size=3),
                        st.lists(st.integers(0, 3), max_size=2))


@settings(max_examples=150, deadline=None)
@given(values=st.lists(JSON_VALUES, min_size=1, max_size=6), kind=st.sampled_from(sorted(KIND_WORDS)))
def test_the_json_fast_path_reads_values_as_the_python_path_does(values, kind):
    text = "".join(json.dumps({"v": value}) + "\n" for value in values).encode()
    try:
        table = pa_json.read_json(pa.py_buffer(text))
    except pa.ArrowInvalid:
        return  # pyarrow cannot type the block: the loader takes the Python path for all of it
    if needs_python_path(table, ["v"]) and kind in ("integer", "observation", "label", "episode"):
        return  # integers pyarrow stored as inexact doubles: the Python path again
    array = table.column("v").combine_chunks() if "v" in table.column_names else pa.nulls(len(values))
    fast, check = json_column(array, kind, "column 'v'")
    slow = [json_value(json.loads(json.dumps(value)), kind) for value in values]
    bad = np.zeros(len(values), bool) if check is None else check.failed
    assert bad.tolist() == [not readable for _, readable in slow]
    for k, (value, readable) in enumerate(slow):
        if readable and value is not None and isinstance(value, float):
            assert fast[k].as_py() == pytest.approx(value, rel=1e-15)
        elif readable:
            assert fast[k].as_py() == value


def test_inferred_state_columns_beyond_any_table_are_refused_naming_them(tmp_path):
    """A timestamp column, taken for a state component in a log without metadata, asked for 1.7e12 states and ran
    out of memory on a 50-episode log ("ask for fewer episodes")."""
    table = table_of(tiny_batch(), target_prob=np.full(6, 0.5))
    table = table.append_column("timestamp", pa.array(1_700_000_000_000 + np.arange(6)))
    path = write_log(table, tmp_path / "log", "csv")
    message = error_of(path, {"column": "target_prob"})
    assert "the columns no other role uses were taken for the state's components" in message
    assert "timestamp 1,700,000,000,006 values" in message


def test_a_non_integer_id_in_a_later_csv_block_is_named_at_its_row(tmp_path):
    """pyarrow reads a CSV in blocks of about 1 MB; a block with one id written 'nan' is read as text, and the
    message named that block's first row and its integer id '18850' instead of the row of 'nan'."""
    n = 80_000
    lines = ["episode_id,t,state,action,reward,terminated,truncated,behavior_prob,target_prob"]
    ids = [str(i) for i in range(n)]
    ids[n - 5] = "nan"
    lines += [f"{episode},0,0,0,1.0,true,false,0.5,0.5" for episode in ids]
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    assert path.stat().st_size > 2 * 2 ** 20  # more than one block
    message = error_of(path, {"column": "target_prob"})
    assert message == (f"{path}: column episode_id, row {n - 5}: the id 'nan' is not an integer, but the earlier "
                       "episode ids are integers; a log's ids are all integers or all strings")
