"""Episode logs on disk: the documented one-row-per-step Parquet format, exact round trips, every check."""

import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_generators
from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.logs._checks import (
    AFTER_END,
    DISAGREE,
    DUPLICATE_T,
    LOGP,
    N_CHECKS,
    ORDER,
    PROB,
    START_T,
    T_STEP,
    UNDEFINED,
    UNENDED,
    last_run_start_kernel,
    longest_run_kernel,
)
from mcrl.logs._parquet import (
    EpisodeBlock,
    clean_block,
    complete_episode_blocks,
    decode_rows,
    episode_table,
    log_columns,
    open_log,
    parquet_pieces,
    read_episodes,
    scanned_block,
    write_episodes,
)

BLACKJACK = StateSpace.tuple_of([32, 11, 2], ["player_sum", "dealer_card", "usable_ace"])
COLUMNS = ["episode_id", "t", "player_sum", "dealer_card", "usable_ace", "action", "reward", "terminated",
           "truncated", "behavior_prob", "behavior_logp"]
ARRAYS = ("offsets", "state", "action", "reward", "terminated", "truncated", "behavior_logp", "episode_id")


def tiny_batch() -> EpisodeBatch:
    """Three Blackjack episodes (ids 3, 7, 9) of lengths 2, 1, 3; the last one is cut off (truncated)."""
    obs = [(13, 2, 1), (20, 2, 1), (12, 10, 0), (4, 1, 0), (14, 1, 0), (21, 1, 1)]
    state = [BLACKJACK.index(o) for o in obs]
    return EpisodeBatch(
        offsets=[0, 2, 3, 6], state=state, action=[1, 0, 0, 1, 1, 0],
        reward=[0.0, -1.0, 1.0, 0.0, 0.0, 0.5],
        terminated=[False, True, True, False, False, False],
        truncated=[False, False, False, False, False, True],
        behavior_logp=np.log([0.5, 0.25, 1.0, 0.3, 0.7, 0.1]), state_space=BLACKJACK, n_actions=2,
        episode_id=[3, 7, 9],
    )


def random_batch(gen: np.random.Generator, state_space: StateSpace, n_actions: int, lengths,
                 unknown_fraction: float = 0.0) -> EpisodeBatch:
    """Episodes of random states, actions, rewards and log-probabilities; each ends terminated or cut off."""
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    last = offsets[1:] - 1
    cut = gen.random(len(lengths)) < 0.3
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    terminated[last[~cut]] = True
    truncated[last[cut]] = True
    logp = np.log(gen.uniform(1e-3, 1.0, n))
    logp[gen.random(n) < unknown_fraction] = np.nan
    ids = np.cumsum(gen.integers(1, 5, len(lengths))) - 1
    return EpisodeBatch(offsets, gen.integers(0, state_space.n, n), gen.integers(0, n_actions, n),
                        gen.normal(0, 10, n), terminated, truncated, logp, state_space, n_actions, ids)


def assert_identical(a: EpisodeBatch, b: EpisodeBatch) -> None:
    """Every array equal bit for bit (NaN and -0.0 included), and the same spaces."""
    assert a.state_space == b.state_space and a.n_actions == b.n_actions
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


def write_table(table: pa.Table, path: Path) -> Path:
    pq.write_table(table, path)
    return path


def with_column(table: pa.Table, name: str, values, type_=None) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values, type=type_))


def error_of(path, **kwargs) -> str:
    with pytest.raises(McrlInputError) as caught:
        read_episodes(path, **kwargs)
    message = str(caught.value)
    assert "\n" not in message
    return message


# ------------------------------------------------------------------------------------------------ the format


def test_the_writer_delta_encodes_ids_and_t_and_dictionary_encodes_the_rest_with_snappy(tmp_path):
    path = write_episodes(tiny_batch(), tmp_path / "log.parquet")
    group = pq.ParquetFile(path).metadata.row_group(0)
    chunks = {group.column(k).path_in_schema: group.column(k) for k in range(group.num_columns)}
    for name, chunk in chunks.items():
        assert chunk.compression == "SNAPPY", name
        if name in ("episode_id", "t"):
            assert "DELTA_BINARY_PACKED" in chunk.encodings and "RLE_DICTIONARY" not in chunk.encodings, name
        elif chunk.physical_type != "BOOLEAN":
            assert "RLE_DICTIONARY" in chunk.encodings, name


@pytest.mark.parametrize("codec", ["none", "snappy", "lz4", "zstd", "gzip", "brotli"])
@pytest.mark.parametrize("widths", [(pa.int8(), pa.int16(), pa.int32()), (pa.uint8(), pa.uint16(), pa.uint32()),
                                    (pa.int32(), pa.int8(), pa.int64())])
def test_any_integer_width_and_any_codec_read_back_the_same_batch(tmp_path, codec, widths):
    batch = tiny_batch()
    table = episode_table(batch)
    small, medium, large = widths
    narrow = {"t": small, "player_sum": medium, "dealer_card": small, "usable_ace": small, "action": small,
              "episode_id": large}
    for name, type_ in narrow.items():
        table = table.set_column(table.schema.get_field_index(name), name, table.column(name).cast(type_))
    path = tmp_path / "log.parquet"
    pq.write_table(table, path, compression=codec, use_dictionary=codec != "gzip")
    back = read_episodes(path)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name), err_msg=name)




def test_written_file_has_the_documented_columns_types_and_metadata(tmp_path):
    path = write_episodes(tiny_batch(), tmp_path / "log.parquet", env_id="Blackjack-v1",
                          env_options={"natural": False, "sab": True})
    table = pq.read_table(path)
    assert table.column_names == COLUMNS
    types = {name: str(table.schema.field(name).type) for name in COLUMNS}
    assert types == {**{name: "int64" for name in COLUMNS[:6]}, "reward": "double", "terminated": "bool",
                     "truncated": "bool", "behavior_prob": "double", "behavior_logp": "double"}
    columns = table.to_pydict()
    assert columns["episode_id"] == [3, 3, 7, 9, 9, 9]
    assert columns["t"] == [0, 1, 0, 0, 1, 2]
    assert columns["player_sum"] == [13, 20, 12, 4, 14, 21]
    assert columns["dealer_card"] == [2, 2, 10, 1, 1, 1]
    assert columns["usable_ace"] == [1, 1, 0, 0, 0, 1]
    assert columns["terminated"] == [False, True, True, False, False, False]
    assert columns["truncated"] == [False, False, False, False, False, True]
    np.testing.assert_allclose(columns["behavior_prob"], [0.5, 0.25, 1.0, 0.3, 0.7, 0.1], rtol=1e-15)
    metadata = json.loads(table.schema.metadata[b"mcrl"])
    assert metadata == {
        "format": "mcrl.episodes/1",
        "state_space": {"sizes": [32, 11, 2], "starts": [0, 0, 0],
                        "names": ["player_sum", "dealer_card", "usable_ace"], "is_tuple": True},
        "n_actions": 2, "env_id": "Blackjack-v1", "env_options": {"natural": False, "sab": True},
    }


def test_the_documented_example_table_reads_as_documented(tmp_path):
    half = float(np.log(0.5))
    example = pa.table({
        "episode_id": [0, 0, 1, 2, 2, 2], "t": [0, 1, 0, 0, 1, 2],
        "player_sum": [13, 20, 12, 4, 14, 21], "dealer_card": [2, 2, 10, 1, 1, 1],
        "usable_ace": [1, 1, 0, 0, 0, 0], "action": [1, 0, 0, 1, 1, 1],
        "reward": [0.0, -1.0, 1.0, 0.0, 0.0, 0.0], "terminated": [False, True, True, False, False, False],
        "truncated": [False, False, False, False, False, True],
        "behavior_prob": [0.5] * 6, "behavior_logp": [half] * 6,
    })
    path = write_table(example, tmp_path / "example.parquet")
    batch = read_episodes(path, state_space=BLACKJACK, n_actions=2)
    assert batch.offsets.tolist() == [0, 2, 3, 6] and batch.episode_id.tolist() == [0, 1, 2]
    assert batch.state.tolist() == [13 * 22 + 2 * 2 + 1, 20 * 22 + 2 * 2 + 1, 12 * 22 + 10 * 2,
                                    4 * 22 + 1 * 2, 14 * 22 + 1 * 2, 21 * 22 + 1 * 2]
    assert batch.n_truncated == 1 and batch.behavior_logp.tolist() == [half] * 6


def test_round_trip_is_bit_identical_and_keeps_ids_and_env(tmp_path):
    batch = tiny_batch()
    path = write_episodes(batch, tmp_path / "log.parquet", env_id="Blackjack-v1", env_options={"sab": True})
    assert_identical(read_episodes(path), batch)
    log = open_log(path)
    assert (log.env_id, log.env_options, log.n_actions, log.state_space) == ("Blackjack-v1", {"sab": True}, 2,
                                                                               BLACKJACK)
    assert read_episodes(path).n_truncated == 1


def test_round_trip_of_a_discrete_space_with_a_start_and_unknown_probabilities(tmp_path):
    space = StateSpace.discrete(5, start=-2)
    gen = spawn_generators(11, 1)[0]
    batch = random_batch(gen, space, 3, [1, 4, 2, 7, 1], unknown_fraction=0.4)
    assert np.isnan(batch.behavior_logp).any()
    path = write_episodes(batch, tmp_path / "walk.parquet")
    table = pq.read_table(path)
    assert table.column("state").to_pylist() == [int(v) for v in space.components(batch.state)[0]]
    assert min(table.column("state").to_pylist()) >= -2
    unknown = np.isnan(batch.behavior_logp)
    assert np.array_equal(table.column("behavior_logp").is_null().to_numpy(zero_copy_only=False), unknown)
    assert np.array_equal(table.column("behavior_prob").is_null().to_numpy(zero_copy_only=False), unknown)
    assert_identical(read_episodes(path), batch)


def test_columns_without_nulls_are_written_required_and_nullable_files_read_the_same(tmp_path):
    gen = spawn_generators(12, 1)[0]
    space = StateSpace.discrete(5)
    known = random_batch(gen, space, 3, [3, 2, 4])
    unknown = random_batch(gen, space, 3, [3, 2, 4], unknown_fraction=0.5)
    schema = pq.read_schema(write_episodes(known, tmp_path / "known.parquet"))
    assert not any(field.nullable for field in schema)
    schema = pq.read_schema(write_episodes(unknown, tmp_path / "unknown.parquet"))
    assert [field.name for field in schema if field.nullable] == ["behavior_prob", "behavior_logp"]
    # The same rows with every column nullable (as other writers make them) read back identically.
    table = pq.read_table(tmp_path / "known.parquet")
    nullable = table.cast(pa.schema([field.with_nullable(True) for field in table.schema],
                                    metadata=table.schema.metadata))
    pq.write_table(nullable, tmp_path / "nullable.parquet")
    assert all(field.nullable for field in pq.read_schema(tmp_path / "nullable.parquet"))
    assert_identical(read_episodes(tmp_path / "nullable.parquet"), read_episodes(tmp_path / "known.parquet"))


def test_episodes_straddling_row_groups_and_chunks_read_back_the_same(tmp_path):
    gen = spawn_generators(5, 1)[0]
    batch = random_batch(gen, BLACKJACK, 2, gen.integers(1, 9, 40))
    path = write_episodes(batch, tmp_path / "log.parquet", row_group_size=7)
    assert pq.ParquetFile(path).metadata.num_row_groups == -(-batch.n_steps // 7)
    for chunk_rows in (1, 3, 7, 1000):
        assert_identical(read_episodes(path, chunk_rows=chunk_rows), batch)
    blocks = list(open_log(path).blocks(chunk_rows=5))
    assert len(blocks) > 1
    for block in blocks:  # whole episodes only: every run ends on a flagged step
        last = block.run_offsets[1:] - 1
        assert (block.columns["terminated"] | block.columns["truncated"])[last].all()
        assert len(block) < 5 + 5 + batch.lengths.max()
    assert np.concatenate([block.run_ids for block in blocks]).tolist() == batch.episode_id.tolist()
    assert np.concatenate([block.columns["state"] for block in blocks]).tobytes() == batch.state.tobytes()


def test_a_folder_is_the_concatenation_of_its_parquet_files_in_name_order(tmp_path):
    gen = spawn_generators(8, 1)[0]
    whole = random_batch(gen, BLACKJACK, 2, gen.integers(1, 6, 12))
    parts = [whole.select(np.arange(0, 5)), whole.select(np.arange(5, 6)), whole.select(np.arange(6, 12))]
    names = ["part-00.parquet", "part-01.parquet", "part-02.parquet"]
    for k in (2, 0, 1):
        write_episodes(parts[k], tmp_path / names[k])
    (tmp_path / "README.txt").write_text("not a log")
    assert_identical(read_episodes(tmp_path), whole)
    assert [f.name for f in open_log(tmp_path).files] == names


def test_an_episode_may_continue_into_the_next_file_of_a_folder(tmp_path):
    batch = tiny_batch()
    table = episode_table(batch)
    write_table(table.slice(0, 4), tmp_path / "a.parquet")  # episode 9 starts in a.parquet ...
    write_table(table.slice(4), tmp_path / "b.parquet")  # ... and ends in b.parquet
    assert_identical(read_episodes(tmp_path), batch)
    write_table(table.slice(0, 4), tmp_path / "c.parquet")
    message = error_of(tmp_path)
    assert "c.parquet" in message and "episode 3 comes after episode 9" in message


@pytest.mark.parametrize("chunk_rows", [1, 2, 3, 100])
def test_a_problem_in_an_episode_that_straddles_files_names_the_right_file_and_row(tmp_path, chunk_rows):
    table = with_column(episode_table(tiny_batch()), "t", [0, 1, 0, 0, 1, 1], pa.int64())
    write_table(table.slice(0, 4), tmp_path / "a.parquet")  # episode 9: row 3 of a.parquet ...
    write_table(table.slice(4), tmp_path / "b.parquet")  # ... and rows 0, 1 of b.parquet
    assert error_of(tmp_path, chunk_rows=chunk_rows) == \
        f"{tmp_path / 'b.parquet'}: column 't', episode 9, row 1: duplicate t=1"
    flags = with_column(episode_table(tiny_batch()), "truncated", [False] * 6, pa.bool_())
    write_table(flags.slice(0, 5), tmp_path / "a.parquet")
    write_table(flags.slice(5), tmp_path / "b.parquet")
    assert error_of(tmp_path, chunk_rows=chunk_rows) == (
        f"{tmp_path / 'b.parquet'}: columns 'terminated'/'truncated', episode 9, row 0: the log ends, but the "
        f"episode's last step (t=2) has neither flag set")


def test_files_of_a_folder_must_share_their_metadata(tmp_path):
    batch = tiny_batch()
    write_episodes(batch.select([0]), tmp_path / "a.parquet", env_id="Blackjack-v1")
    write_episodes(batch.select([1]), tmp_path / "b.parquet", env_id="FrozenLake-v1")
    message = error_of(tmp_path)
    assert "b.parquet" in message and "env_id" in message and "FrozenLake-v1" in message


def test_a_file_without_metadata_beside_files_with_it_is_refused(tmp_path):
    batch = tiny_batch()
    write_episodes(batch.select([0]), tmp_path / "a.parquet", env_id="Blackjack-v1")
    write_table(episode_table(batch.select([1])).replace_schema_metadata(None), tmp_path / "b.parquet")
    assert error_of(tmp_path) == (f"{tmp_path / 'b.parquet'}: has no 'mcrl' schema metadata, but "
                                  f"{tmp_path / 'a.parquet'} has; all files of a log must have the same metadata "
                                  "(write them with the same tool)")


def test_a_folder_reads_its_parquet_files_of_any_case_and_ignores_hidden_and_underscore_entries(tmp_path):
    batch = tiny_batch()
    write_episodes(batch.select([0]), tmp_path / "part-0.parquet")
    write_episodes(batch.select([1]), tmp_path / "part-1.PARQUET")
    write_episodes(batch.select([2]), tmp_path / "part-2.Parquet")
    write_episodes(batch.select([1]), tmp_path / ".part-1.parquet")  # hidden: ignored, as Arrow datasets do
    (tmp_path / "_SUCCESS").write_text("")
    (tmp_path / "_tmp").mkdir()
    (tmp_path / "notes.md").write_text("not data")
    assert [f.name for f in open_log(tmp_path).files] == ["part-0.parquet", "part-1.PARQUET", "part-2.Parquet"]
    assert_identical(read_episodes(tmp_path), batch)


@pytest.mark.parametrize("entry", ["part-1.csv", "part-1.jsonl", "part-1.json.gz", "sub", "part-1.parquet/",
                                   "part-1"])
def test_a_folder_entry_that_looks_like_data_but_is_not_read_is_an_error_naming_it(tmp_path, entry):
    batch = tiny_batch()
    write_episodes(batch.select([0]), tmp_path / "part-0.parquet")
    if entry == "sub":
        (tmp_path / "sub").mkdir()
        write_episodes(batch.select([1]), tmp_path / "sub" / "part-1.parquet")
    elif entry.endswith("/"):
        (tmp_path / entry).mkdir()
    elif entry == "part-1":  # Parquet without the suffix
        write_episodes(batch.select([1]), tmp_path / "x.parquet")
        (tmp_path / "x.parquet").rename(tmp_path / entry)
    else:
        (tmp_path / entry).write_text("episode_id\n")
    message = error_of(tmp_path)
    assert message.startswith(f"{tmp_path / entry.rstrip('/')}: ")
    assert ("a subfolder of the log folder" if entry in ("sub", "part-1.parquet/") else "not a .parquet file") \
        in message


def test_a_duplicated_column_name_is_one_error_naming_it(tmp_path):
    table = episode_table(tiny_batch())
    doubled = pa.Table.from_arrays([*table.columns, table.column("reward")], names=[*table.column_names, "reward"])
    path = write_table(doubled.replace_schema_metadata(table.schema.metadata), tmp_path / "log.parquet")
    position = table.column_names.index("reward")
    assert error_of(path) == (f"{path}: column 'reward' appears twice (columns {position} and {len(table.columns)}); "
                              "every column name must be unique")


def test_reader_prefers_logp_uses_prob_alone_and_checks_that_they_agree(tmp_path):
    table = episode_table(tiny_batch())
    logp = np.log([0.5, 0.25, 1.0, 0.3, 0.7, 0.1])
    near = with_column(table, "behavior_prob", np.exp(logp) - 4e-7)
    read = read_episodes(write_table(near, tmp_path / "near.parquet"))
    assert read.behavior_logp.tobytes() == logp.tobytes()
    prob_only = table.drop_columns(["behavior_logp"])
    read = read_episodes(write_table(prob_only, tmp_path / "prob.parquet"))
    assert read.behavior_logp.tobytes() == np.log(np.exp(logp)).tobytes()
    far = with_column(table, "behavior_prob", [0.5, 0.25, 1.0, 0.3, 0.6, 0.1])
    message = error_of(write_table(far, tmp_path / "far.parquet"))
    assert "column 'behavior_prob', episode 9, row 4" in message and "disagrees" in message
    logp_only = table.drop_columns(["behavior_prob"])
    assert read_episodes(write_table(logp_only, tmp_path / "logp.parquet")).behavior_logp.tobytes() == \
        logp.tobytes()


def test_a_log_without_metadata_uses_the_callers_spaces_or_infers_them(tmp_path):
    table = episode_table(tiny_batch()).replace_schema_metadata(None)
    path = write_table(table, tmp_path / "plain.parquet")
    assert_identical(read_episodes(path, state_space=BLACKJACK, n_actions=2), tiny_batch())
    inferred = read_episodes(path)
    # Largest values in tiny_batch: player_sum 21, dealer_card 10, usable_ace 1, action 1.
    assert inferred.state_space == StateSpace.tuple_of([22, 11, 2], BLACKJACK.names)
    assert inferred.n_actions == 2
    assert [inferred.state_space.observation(s) for s in inferred.state] == \
        [BLACKJACK.observation(s) for s in tiny_batch().state]
    single = pa.table({
        "episode_id": [0, 0, 1], "t": [0, 1, 0], "cell": pa.array([3, 5, 0], pa.int32()), "action": [2, 0, 1],
        "reward": [1, 2, 3], "terminated": [False, True, True], "truncated": [False, False, False],
        "behavior_prob": [0.5, 0.5, 0.25],
    })
    read = read_episodes(write_table(single, tmp_path / "single.parquet"))
    assert read.state_space == StateSpace.discrete(6, name="cell") and read.n_actions == 3
    assert read.state.tolist() == [3, 5, 0] and read.reward.tolist() == [1.0, 2.0, 3.0]
    np.testing.assert_array_equal(read.behavior_logp, np.log([0.5, 0.5, 0.25]))


def test_callers_spaces_must_match_the_metadata(tmp_path):
    path = write_episodes(tiny_batch(), tmp_path / "log.parquet")
    other = StateSpace.tuple_of([32, 11, 2], ["player_sum", "dealer_card", "usable_ace"], starts=[0, 1, 0])
    assert "state space" in error_of(path, state_space=other)
    assert "number of actions 2 differs from the expected 3" in error_of(path, n_actions=3)
    assert_identical(read_episodes(path, state_space=BLACKJACK, n_actions=2), tiny_batch())


@pytest.mark.parametrize("chunk_rows", [1, 2, 3, 4])
def test_episode_checks_see_across_record_batches(tmp_path, chunk_rows):
    table = episode_table(tiny_batch())
    duplicate = write_table(with_column(table, "t", [0, 1, 0, 0, 1, 1], pa.int64()), tmp_path / "dup.parquet")
    message = error_of(duplicate, chunk_rows=chunk_rows)
    assert message == f"{duplicate}: column 't', episode 9, row 5: duplicate t=1"
    unended = with_column(table, "terminated", [False, False, True, False, False, False], pa.bool_())
    path = write_table(unended, tmp_path / "unended.parquet")
    assert error_of(path, chunk_rows=chunk_rows) == (
        f"{path}: columns 'terminated'/'truncated', episode 3, row 1: the episode's last step (t=1) has neither "
        f"flag set, and episode 7 starts at the next row")


@pytest.mark.parametrize("row_group_size", [5, 40, 1000])
def test_pieces_are_batches_of_the_file_with_or_without_parallel_decode(tmp_path, row_group_size, monkeypatch):
    """Every reader reads each row group in batches of at most ``chunk_rows`` rows, never a whole row group (two
    decoded ones were alive, docs/ope-scale.md), the next batch read ahead with parallel decode: the file's rows in
    its order either way."""
    batch = random_batch(spawn_generators(3, 1)[0], BLACKJACK, 2, np.arange(1, 40) % 7 + 1)
    path = write_episodes(batch, tmp_path / "log.parquet", row_group_size=row_group_size)
    log = open_log(path)
    chunk_rows = 8
    whole = pq.read_table(path, columns=[p for p in log.columns.file_columns()])
    monkeypatch.setattr(pq.ParquetFile, "read_row_group", None)  # would raise if called
    for parallel_decode in (False, True):
        batched = list(parquet_pieces(log.files, log.columns, chunk_rows, parallel_decode=parallel_decode))
        assert all(len(piece) <= chunk_rows for piece in batched)
        assert pa.concat_tables([p.table for p in batched]).select(whole.column_names).to_pydict() == whole.to_pydict()
        assert [p.origins[0].first_row for p in batched] == list(np.cumsum([0] + [len(p) for p in batched])[:-1])


# ----------------------------------------------------------------------------------------------- write errors


def test_writing_rejects_what_cannot_be_read_back(tmp_path):
    batch = tiny_batch()
    with pytest.raises(McrlInputError, match="episode 3 follows episode 9"):
        write_episodes(batch.select([2, 0]), tmp_path / "x.parquet")
    empty = EpisodeBatch([0], [], [], [], [], [], [], BLACKJACK, 2)
    with pytest.raises(McrlInputError, match="empty"):
        write_episodes(empty, tmp_path / "x.parquet")
    with pytest.raises(McrlInputError, match="env_options must be JSON"):
        write_episodes(batch, tmp_path / "x.parquet", env_options={"f": object()})
    with pytest.raises(McrlInputError, match="row_group_size"):
        write_episodes(batch, tmp_path / "x.parquet", row_group_size=0)
    clash = StateSpace.discrete(BLACKJACK.n, name="reward")
    with pytest.raises(McrlInputError, match="'reward' has the name of another log column"):
        write_episodes(EpisodeBatch(batch.offsets, batch.state, batch.action, batch.reward, batch.terminated,
                                    batch.truncated, batch.behavior_logp, clash, 2), tmp_path / "x.parquet")
    with pytest.raises(McrlInputError, match="cannot write"):
        write_episodes(batch, tmp_path / "missing-folder" / "x.parquet")


# ------------------------------------------------------------------------------------------------ read errors


@pytest.fixture
def table() -> pa.Table:
    return episode_table(tiny_batch())


@pytest.mark.parametrize("column", ["episode_id", "t", "player_sum", "usable_ace", "action", "reward",
                                    "terminated", "truncated"])
def test_missing_column(tmp_path, table, column):
    message = error_of(write_table(table.drop_columns([column]), tmp_path / "log.parquet"))
    assert f"missing column {column!r}" in message and "log.parquet" in message


def test_missing_both_behavior_columns(tmp_path, table):
    path = write_table(table.drop_columns(["behavior_prob", "behavior_logp"]), tmp_path / "log.parquet")
    assert "missing column 'behavior_logp' (or 'behavior_prob')" in error_of(path)


@pytest.mark.parametrize("column, values, type_, expected", [
    ("t", [0.0, 1.0, 0.0, 0.0, 1.0, 2.0], pa.float64(), "integer"),
    ("reward", ["0", "-1", "1", "0", "0", "0.5"], pa.string(), "floating-point or integer"),
    ("terminated", [0, 1, 1, 0, 0, 0], pa.int8(), "bool"),
    ("player_sum", [13.0, 20.0, 12.0, 4.0, 14.0, 21.0], pa.float32(), "integer or bool"),
    ("behavior_prob", [1, 1, 1, 1, 1, 1], pa.int64(), "floating-point"),
])
def test_wrong_column_type(tmp_path, table, column, values, type_, expected):
    path = write_table(with_column(table, column, values, type_), tmp_path / "log.parquet")
    assert f"column {column!r} has type {type_}, expected {expected}" in error_of(path)


@pytest.mark.parametrize("column, row, value, problem", [
    ("behavior_prob", 1, 0.0, "probability 0.0 is not in (0, 1]"),
    ("behavior_prob", 4, -0.5, "probability -0.5 is not in (0, 1]"),
    ("behavior_prob", 4, 1.5, "probability 1.5 is not in (0, 1]"),
    ("behavior_prob", 5, float("nan"), "probability nan is not in (0, 1]"),
    ("behavior_logp", 2, 0.25, "log-probability 0.25 is not finite and <= 0"),
    ("behavior_logp", 0, float("nan"), "log-probability nan is not finite and <= 0"),
    ("behavior_logp", 3, -float("inf"), "log-probability -inf is not finite and <= 0"),
    ("reward", 5, float("nan"), "reward nan is not finite"),
    ("reward", 3, float("inf"), "reward inf is not finite"),
    ("reward", 4, -1e300, "reward -1e+300 is beyond +-1e+100, where the estimators' sums of squares overflow "
                          "float64: rescale the rewards"),
    ("action", 2, 2, "action 2 is outside [0, 1]"),
    ("action", 4, -1, "action -1 is outside [0, 1]"),
    ("player_sum", 3, 32, "value 32 is outside [0, 31]"),
    ("usable_ace", 0, -1, "value -1 is outside [0, 1]"),
])
def test_bad_value_names_column_episode_and_row(tmp_path, table, column, row, value, problem):
    values = table.column(column).to_pylist()
    values[row] = value
    corrupted = with_column(table, column, values, table.schema.field(column).type)
    path = write_table(corrupted, tmp_path / "log.parquet")
    episode = [3, 3, 7, 9, 9, 9][row]
    assert error_of(path) == f"{path}: column {column!r}, episode {episode}, row {row}: {problem}"


def test_null_values(tmp_path, table):
    rewards = table.column("reward").to_pylist()
    rewards[2] = None
    path = write_table(with_column(table, "reward", rewards, pa.float64()), tmp_path / "log.parquet")
    assert error_of(path).endswith("column 'reward', episode 7, row 2: value is missing (null)")
    ids = table.column("episode_id").to_pylist()
    ids[1] = None
    path = write_table(with_column(table, "episode_id", ids, pa.int64()), tmp_path / "ids.parquet")
    assert error_of(path) == f"{path}: column 'episode_id', row 1: value is missing (null); every row needs the " \
        f"id of its episode"


@pytest.mark.parametrize("ts, problem", [
    ([1, 2, 0, 0, 1, 2], "column 't', episode 3, row 0: the episode starts at t=1, expected t=0"),
    ([0, 1, 0, 0, 2, 3], "column 't', episode 9, row 4: t=2 follows t=0, expected t=1"),
    ([0, 1, 0, 0, 0, 1], "column 't', episode 9, row 4: duplicate t=0"),
    ([0, 1, 0, 0, 1, 1], "column 't', episode 9, row 5: duplicate t=1"),
    ([0, 1, 0, 0, 2, 1], "column 't', episode 9, row 4: t=2 follows t=0, expected t=1"),
])
def test_bad_time_steps(tmp_path, table, ts, problem):
    path = write_table(with_column(table, "t", ts, pa.int64()), tmp_path / "log.parquet")
    assert error_of(path) == f"{path}: {problem}"


def test_rows_of_an_episode_must_be_contiguous(tmp_path, table):
    again = with_column(table, "episode_id", [3, 3, 7, 3, 3, 3], pa.int64())  # episode 3, 7, then 3 again
    message = error_of(write_table(again, tmp_path / "again.parquet"))
    assert message.endswith("column 'episode_id', episode 3, row 3: episode 3 comes after episode 7; the "
                            "rows of each episode must be contiguous and episode ids must increase down the "
                            "log")
    interleaved = table.take([0, 2, 1, 3, 4, 5])  # episode 7's row sits inside episode 3
    message = error_of(write_table(interleaved, tmp_path / "interleaved.parquet"))
    assert "episode 3, row 0: the episode's last step (t=0) has neither flag set, and episode 7 starts" in message
    ids = with_column(table, "episode_id", [3, 3, 2, 9, 9, 9], pa.int64())
    assert "column 'episode_id', episode 2, row 2: episode 2 comes after episode 3" in \
        error_of(write_table(ids, tmp_path / "ids.parquet"))


def test_episode_end_flags(tmp_path, table):
    unended = with_column(table, "terminated", [False, False, True, False, False, False], pa.bool_())
    message = error_of(write_table(unended, tmp_path / "a.parquet"))
    assert "columns 'terminated'/'truncated', episode 3, row 1: the episode's last step (t=1) has neither flag " \
        "set, and episode 7 starts at the next row" in message
    early = with_column(table, "truncated", [True, False, False, False, False, True], pa.bool_())
    message = error_of(write_table(early, tmp_path / "b.parquet"))
    assert "columns 'terminated'/'truncated', episode 3, row 1: the episode goes on at t=1 after a step " \
        "with a flag set; only an episode's last step may set one" in message
    last = with_column(table, "truncated", [False] * 6, pa.bool_())
    message = error_of(write_table(last, tmp_path / "c.parquet"))
    assert message.endswith("columns 'terminated'/'truncated', episode 9, row 5: the log ends, but the "
                            "episode's last step (t=2) has neither flag set")


def test_empty_corrupt_and_missing_files(tmp_path, table):
    empty = write_table(table.slice(0, 0), tmp_path / "empty.parquet")
    assert error_of(empty) == f"{empty}: the episode log is empty (no rows)"
    text = tmp_path / "text.parquet"
    text.write_text("episode_id,t\n0,0\n")
    assert error_of(text).startswith(f"{text}: not a readable Parquet file (")
    good = write_table(table, tmp_path / "good.parquet").read_bytes()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(good[: len(good) // 2])
    assert error_of(cut).startswith(f"{cut}: not a readable Parquet file (")
    assert "no such file or folder" in error_of(tmp_path / "nowhere.parquet")
    (tmp_path / "folder").mkdir()
    assert "holds no .parquet files" in error_of(tmp_path / "folder")


def test_damaged_data_pages_give_one_line(tmp_path, table):
    good = write_table(table, tmp_path / "good.parquet").read_bytes()
    damaged = bytearray(good)
    for k in range(8, len(good) // 3):
        damaged[k] ^= 0x5A  # scramble the first column chunks but keep the footer
    path = tmp_path / "damaged.parquet"
    path.write_bytes(bytes(damaged))
    message = error_of(path)
    assert message.startswith(f"{path}: ")


def test_bad_metadata(tmp_path, table):
    def with_metadata(value: bytes, name: str) -> Path:
        return write_table(table.replace_schema_metadata({b"mcrl": value}), tmp_path / name)

    assert "not valid JSON" in error_of(with_metadata(b"{nope", "a.parquet"))
    twice = table.schema.metadata[b"mcrl"][:-1] + b', "format": "mcrl.episodes/1"}'
    assert 'the key "format" appears twice' in error_of(with_metadata(twice, "twice.parquet"))
    future = json.dumps({"format": "mcrl.episodes/9"}).encode()
    assert "unsupported episode log format 'mcrl.episodes/9'" in error_of(with_metadata(future, "b.parquet"))
    document = json.loads(table.schema.metadata[b"mcrl"])
    document["state_space"]["sizes"] = [32, "eleven", 2]
    malformed = with_metadata(json.dumps(document).encode(), "c.parquet")
    assert "malformed 'mcrl' schema metadata" in error_of(malformed)
    # sizes whose product wrapped int64 (to 64 states: the reader then segfaulted), or beyond any table
    huge_spaces = [([32, 2 ** 59 + 1, 2], 2), ([2 ** 40] * 3, 2), ([10 ** 30, 1, 1], 2), ([32, 11, 2], 10 ** 30)]
    for sizes, n_actions in huge_spaces:
        document["state_space"]["sizes"], document["n_actions"] = sizes, n_actions
        huge = with_metadata(json.dumps(document).encode(), "huge.parquet")
        assert "state-action pairs, more than tables can hold" in error_of(huge)


# --------------------------------------------------------------------------------------- property-based tests

SPACES = st.one_of(
    st.builds(StateSpace.discrete, st.integers(1, 9), st.integers(-3, 3)),
    st.builds(lambda sizes, starts: StateSpace.tuple_of(sizes, [f"c{k}" for k in range(len(sizes))],
                                                       starts[: len(sizes)]),
              st.lists(st.integers(1, 5), min_size=1, max_size=3), st.lists(st.integers(-2, 2), min_size=3,
                                                                             max_size=3)),
)
SLOW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def batches(draw) -> EpisodeBatch:
    seed = draw(st.integers(0, 2**32 - 1))
    space = draw(SPACES)
    lengths = draw(st.lists(st.integers(1, 6), min_size=1, max_size=8))
    unknown = draw(st.sampled_from([0.0, 0.3, 1.0]))
    return random_batch(spawn_generators(seed, 1)[0], space, draw(st.integers(1, 4)), lengths, unknown)


@SLOW
@given(batch=batches(), row_group_size=st.integers(1, 20), chunk_rows=st.integers(1, 20))
def test_random_batches_round_trip_bit_identically(batch, row_group_size, chunk_rows):
    with tempfile.TemporaryDirectory() as folder:
        path = write_episodes(batch, Path(folder) / "log.parquet", row_group_size=row_group_size)
        assert_identical(read_episodes(path, chunk_rows=chunk_rows), batch)


def read_corrupted(table: pa.Table, chunk_rows: int = 4) -> str:
    """The one-line message McrlInputError gives for ``table`` (no other exception type may escape)."""
    with tempfile.TemporaryDirectory() as folder:
        path = write_table(table, Path(folder) / "log.parquet")
        with pytest.raises(McrlInputError) as caught:
            read_episodes(path, chunk_rows=chunk_rows)
    assert "\n" not in str(caught.value)
    return str(caught.value)


def _rows_with_a_predecessor(batch: EpisodeBatch) -> np.ndarray:
    return np.flatnonzero(batch.t > 0)


@SLOW
@given(batch=batches(), data=st.data())
def test_dropping_a_required_column_always_fails(batch, data):
    table = episode_table(batch)
    column = data.draw(st.sampled_from(["episode_id", "t", *batch.state_space.names, "action", "reward",
                                        "terminated", "truncated"]))
    assert f"missing column {column!r}" in read_corrupted(table.drop_columns([column]))


@SLOW
@given(batch=batches(), data=st.data())
def test_a_bad_behavior_value_always_fails(batch, data):
    table = episode_table(batch)
    row = data.draw(st.integers(0, batch.n_steps - 1))
    column, value = data.draw(st.sampled_from([
        ("behavior_prob", 0.0), ("behavior_prob", float("nan")), ("behavior_prob", 1.25),
        ("behavior_logp", float("nan")), ("behavior_logp", 1e-9),
    ]))
    values = table.column(column).to_pylist()  # keeps the nulls of unknown probabilities
    values[row] = value
    message = read_corrupted(with_column(table, column, values, pa.float64()))
    assert f"column {column!r}, episode {batch.episode_id[batch.step_episode[row]]}, row {row}:" in message


@SLOW
@given(batch=batches(), data=st.data())
def test_a_repeated_or_shifted_time_step_always_fails(batch, data):
    table = episode_table(batch)
    t = batch.t.copy()
    row = data.draw(st.integers(0, batch.n_steps - 1))
    rows_after_first = _rows_with_a_predecessor(batch)
    if rows_after_first.size and data.draw(st.booleans()):
        row = data.draw(st.sampled_from(rows_after_first.tolist()))
        t[row] = t[row - 1]  # duplicate the previous step's t
    else:
        t[row] += data.draw(st.sampled_from([-1, 1, 5]))
    message = read_corrupted(with_column(table, "t", t, pa.int64()))
    assert "column 't'" in message


@SLOW
@given(batch=batches(), data=st.data())
def test_shuffled_rows_fail_unless_the_order_is_unchanged(batch, data):
    table = episode_table(batch)
    order = np.array(data.draw(st.permutations(range(batch.n_steps))), dtype=np.int64)
    shuffled = table.take(order)
    if np.array_equal(order, np.arange(batch.n_steps)):
        assert_identical(read_episodes_from(shuffled), batch)
    else:
        read_corrupted(shuffled, chunk_rows=data.draw(st.integers(1, 10)))


def read_episodes_from(table: pa.Table) -> EpisodeBatch:
    with tempfile.TemporaryDirectory() as folder:
        return read_episodes(write_table(table, Path(folder) / "log.parquet"))


# --------------------------------------------------------------------------- the kernel against the NumPy checks

BAD_INTEGERS = [-1, 0, 1, 2, 5, 31, 32, 10**12, -(2**62)]
BAD_FLOATS = [float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1.0, 1.25, -0.5, 1e-9, -1e-300]


def corrupted_table(batch: EpisodeBatch, data) -> pa.Table:
    """``episode_table(batch)`` with up to 6 cells replaced by values that break (or keep) some rule, possibly
    without one of the behaviour columns, and possibly with two rows swapped; no nulls (unknown probabilities are
    written as log(0.5))."""
    table = episode_table(replace(batch, behavior_logp=np.where(np.isnan(batch.behavior_logp), np.log(0.5),
                                                                batch.behavior_logp)))
    for _ in range(data.draw(st.integers(0, 6))):
        column = data.draw(st.sampled_from(table.column_names))
        values = table.column(column).to_numpy(zero_copy_only=False).copy()
        row = data.draw(st.integers(0, len(values) - 1))
        if values.dtype == bool:
            values[row] = not values[row]
        elif values.dtype == np.int64:
            values[row] = data.draw(st.sampled_from([*BAD_INTEGERS, values[row] + 1, values[row] - 1,
                                                     values[row - 1]]))
        else:
            values[row] = data.draw(st.sampled_from(BAD_FLOATS))
        table = with_column(table, column, values)
    if table.num_rows > 1 and data.draw(st.booleans()):
        i = data.draw(st.integers(0, table.num_rows - 2))
        order = np.arange(table.num_rows)
        order[[i, i + 1]] = order[[i + 1, i]]
        table = table.take(order)
    dropped = data.draw(st.sampled_from([[], ["behavior_prob"], ["behavior_logp"]]))
    return table.drop_columns(dropped)


def first_failures_reference(block: EpisodeBlock, columns, state_space: StateSpace, defined) -> np.ndarray:
    """The NumPy checks' first failing row of each kernel slot (see ``mcrl.logs._checks``), -1 if none, for a block
    without nulls: the value checks of ``decode_rows`` after its null checks, the target policy's defined states
    (as ``PolicyTarget.score``), and the six episode checks (none if the block keeps every episode rule)."""
    def first_row(failed: np.ndarray) -> int:
        return int(np.argmax(failed)) if failed.any() else -1

    m = len(state_space.names)
    checks = list(block.rows.checks)
    n_null_checks = len(log_columns(state_space.names)) - 1
    assert not any(check.failed.any() for check in checks[:n_null_checks])
    value_checks = checks[n_null_checks:]
    first = np.full(m + N_CHECKS, -1, np.int64)
    for k in range(m + 2):  # the observations, action, reward
        first[k] = first_row(value_checks[k].failed)
    behavior_slots = [slot for slot, name in ((PROB, "behavior_prob"), (LOGP, "behavior_logp"))
                      if name in columns.behavior]
    if len(behavior_slots) == 2:
        behavior_slots.append(DISAGREE)
    for slot, check in zip(behavior_slots, value_checks[m + 2:], strict=True):
        first[m + slot] = first_row(check.failed)
    first[m + UNDEFINED] = first_row(~defined[block.columns["state"]])
    if block.checks:
        for slot, check in zip((ORDER, START_T, AFTER_END, DUPLICATE_T, T_STEP, UNENDED), block.checks, strict=True):
            first[m + slot] = first_row(check.failed)
    return first


def fused_first_failures(piece, columns, state_space: StateSpace, n_actions: int, largest: int | None,
                         policy_tables) -> np.ndarray:
    """The first failures the off-policy evaluator's fused kernel (``mcrl.ope._stream_kernels.scan_stream_kernel``,
    checks and statistics in one pass) records for a block: they must be ``scan_rows``'s, so that no bad block
    reaches the statistics."""
    from mcrl.ope._stream_statistics import PairSums, StreamStatistics
    from mcrl.ope._streaming import FusedScan

    stats = StreamStatistics(("ois",), 1.0, None, None, np.inf, np.inf, PairSums(np.log(0.01)))
    fused = FusedScan(stats, state_space, n_actions, policy_tables, None)
    segments, longest = fused.prepared(piece, columns)
    fused._grow(longest)
    return fused.scanned(segments, len(piece), largest)[0]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(batch=batches(), data=st.data(), row_group_size=st.integers(1, 7), chunk_rows=st.integers(1, 9))
def test_the_kernel_finds_the_first_failure_of_every_check_that_the_numpy_checks_find(batch, data, row_group_size,
                                                                                       chunk_rows):
    table = corrupted_table(batch, data)
    state_space, n_actions = batch.state_space, batch.n_actions
    gen = spawn_generators(data.draw(st.integers(0, 2**32 - 1)), 1)[0]
    defined = gen.random(state_space.n) < 0.9
    log_probs = np.log(gen.dirichlet(np.ones(n_actions), state_space.n))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "log.parquet"
        pq.write_table(table, path, row_group_size=row_group_size)
        log = open_log(path, state_space=state_space, n_actions=n_actions)
        largest = None
        for piece, next_id in complete_episode_blocks(parquet_pieces(log.files, log.columns, chunk_rows),
                                                      log.columns, chunk_rows):
            first, decoded, run_offsets, largest_id = scanned_block(piece, log.columns, state_space, n_actions,
                                                                    largest, (defined, log_probs))
            slow = EpisodeBlock(decode_rows(piece, log.columns, state_space, n_actions), log.columns, largest,
                                next_id)
            np.testing.assert_array_equal(first, first_failures_reference(slow, log.columns, state_space, defined))
            np.testing.assert_array_equal(fused_first_failures(piece, log.columns, state_space, n_actions, largest,
                                                               (defined, log_probs)), first)
            assert largest_id == slow.largest_id
            np.testing.assert_array_equal(run_offsets, slow.run_offsets)
            clean = clean_block(piece, log.columns, state_space, n_actions, largest)
            assert (clean is None) == bool(slow.failed.any())
            if clean is not None:
                for name in ("state", "action", "reward", "terminated", "truncated", "behavior_logp", "episode_id"):
                    assert clean.columns[name].tobytes() == slow.columns[name].tobytes(), name
                np.testing.assert_array_equal(clean.run_ids, slow.run_ids)
            no_undefined = np.delete(first, len(state_space.names) + UNDEFINED)
            assert (clean is None) == bool((no_undefined >= 0).any())
            target_logp = log_probs[slow.columns["state"], slow.columns["action"]]
            assert decoded["target_logp"].tobytes() == target_logp.tobytes()
            largest = slow.largest_id


@given(st.lists(st.integers(0, 3), max_size=30))
def test_the_longest_run_kernel_is_the_longest_run_of_equal_ids(values):
    ids = np.array(values, np.int64)
    starts = np.concatenate([[0], np.flatnonzero(ids[1:] != ids[:-1]) + 1, [len(ids)]]) if len(ids) else [0]
    assert longest_run_kernel(ids) == int(np.diff(starts).max(initial=0))


@given(st.lists(st.integers(0, 3), min_size=1, max_size=30))
def test_the_last_run_start_kernel_is_where_the_last_run_of_equal_ids_starts(values):
    ids = np.array(values, np.int64)
    changes = np.flatnonzero(ids[1:] != ids[:-1])
    assert last_run_start_kernel(ids) == (int(changes[-1]) + 1 if changes.size else 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_string_id_codes_are_a_first_appearance_numbering_across_pieces(seed):
    """``EpisodeIds.codes`` numbers string ids in order of first appearance over the whole log: a piece that
    continues the last piece's episode, an id that appears again (an error the reader reports: its code is the old
    one), and runs of one row; each id's first row is kept for that error's message."""
    from mcrl.logs._ids import EpisodeIds

    rng = np.random.default_rng(seed)
    labels = [f"u{k}" for k in range(40)]
    rows = [labels[k] for k in rng.integers(0, 40, 60) for _ in range(int(rng.integers(1, 5)))]
    expected_codes, first_rows = {}, {}
    for i, label in enumerate(rows):
        first_rows.setdefault(label, i)
        expected_codes.setdefault(label, len(expected_codes))
    ids, got, start = EpisodeIds(), [], 0
    for size in rng.integers(0, 30, 100):
        piece = rows[start:start + int(size)]
        got.append(ids.codes(pa.array(piece, pa.string()), start, lambda i: ("log", i)))
        start += len(piece)
        if start >= len(rows):
            break
    assert np.concatenate(got).tolist() == [expected_codes[label] for label in rows]
    assert [ids.label(code) for code in range(len(expected_codes))] == list(expected_codes)
    assert ids._first_rows == [first_rows[label] for label in expected_codes]


def test_the_digest_kernel_equals_its_twin_and_is_fixed():
    from mcrl.logs._ids import digest_kernel, digest_reference, label_digests

    labels = ["", "u0", "u1", "session-123", "é漢字", "x" * 300, "u0"]
    text = pa.array(labels, pa.large_string())
    offsets = np.frombuffer(text.buffers()[1], np.int64)[:len(labels) + 1]
    data = np.frombuffer(text.buffers()[2], np.uint8)
    digests = label_digests(labels)
    np.testing.assert_array_equal(digest_kernel(offsets, data), digest_reference(offsets, data))
    np.testing.assert_array_equal(digests, digest_reference(offsets, data))
    assert digests[1] == digests[6] and len(set(digests.tolist())) == 6
    # the same in every process and on every machine: FNV-1a of b"" is its offset basis, then the length and
    # murmur3's finaliser (computed here by hand)
    h = 0xCBF29CE484222325
    for multiplier in (0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53):
        h = ((h ^ (h >> 33)) * multiplier) % 2**64
    assert int(digests[0]) == h ^ (h >> 33)


def test_ids_that_increase_across_the_whole_int64_range_are_written(tmp_path):
    """np.diff of [-2^63, 0, 2^63 - 1] overflows: the writer said "episode ids must strictly increase"."""
    from mcrl.episodes._batch import EpisodeBatch

    ids = np.array([np.iinfo(np.int64).min, 0, np.iinfo(np.int64).max])
    batch = EpisodeBatch(offsets=[0, 1, 2, 3], state=[0, 0, 0], action=[0, 0, 0], reward=[0.0, 1.0, 0.0],
                         terminated=[True] * 3, truncated=[False] * 3, behavior_logp=np.zeros(3),
                         state_space=StateSpace.discrete(1), n_actions=1, episode_id=ids)
    read = read_episodes(write_episodes(batch, tmp_path / "ids.parquet"))
    np.testing.assert_array_equal(read.episode_id, ids)
