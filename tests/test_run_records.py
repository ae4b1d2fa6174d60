"""Run records: config.json, metrics.parquet (one row per round, with the return variance the kernel now sums),
result.npz, diagnostics.json and figures; metrics written in parts so memory does not grow with the run."""

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import mcrl_process, tabular_env
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import spawn_streams
from mcrl.control._schedules import EpsilonSchedule
from mcrl.control._tabular import ReturnSums as _Sums
from mcrl.control._tabular import compiled_block_runner
from mcrl.envs._registry import make
from mcrl.runs._checkpoints import checkpoints
from mcrl.runs._learners import learn, mc_exploring_starts, mc_on_policy
from mcrl.runs._records import METRIC_COLUMNS, ROWS_PER_PART, read_recorded_config
from twins.control import tabular_block_runner_reference


@pytest.fixture
def coin_env():
    """One state, two actions: action 0 ends with +1 with probability 0.3 (else 0), action 1 ends with -1.

    Under epsilon-greedy on-policy control the returns are Bernoulli-like mixtures; with epsilon = 1 (uniform
    actions) G = +1 w.p. 0.15, 0 w.p. 0.35, -1 w.p. 0.5: mean -0.35, variance 0.65 - 0.1225 = 0.5275.
    """
    return tabular_env([[[(0.3, 0, 1.0, True), (0.7, 0, 0.0, True)], [(1.0, 0, -1.0, True)]]], [1.0])


def metrics_rows(run_dir) -> list[dict]:
    return pq.read_table(run_dir / "metrics.parquet").to_pylist()


def test_metrics_have_one_row_per_round_with_the_round_statistics(coin_env, tmp_path):
    schedule = EpsilonSchedule("constant", 1.0)
    result = learn(coin_env, "on-policy", 8 * 40_000, schedule=schedule, seed=4, gamma=1.0, max_steps=None,
                   backend="compiled", n_streams=2, round_size=20_000, threads=2, run_dir=tmp_path / "run")
    rows = metrics_rows(tmp_path / "run")
    assert list(rows[0]) == list(METRIC_COLUMNS)
    assert [r["round"] for r in rows] == list(range(8))
    assert [r["episodes"] for r in rows] == [40_000 * (k + 1) for k in range(8)]
    np.testing.assert_array_equal([r["mean_return"] for r in rows], result.curve_return)
    assert all(r["mean_length"] == 1.0 and r["n_truncated"] == 0 and r["epsilon"] == 1.0 for r in rows)
    seconds = [r["seconds"] for r in rows]
    assert seconds == sorted(seconds) and seconds[-1] == pytest.approx(result.seconds)
    # G in {+1, 0, -1} with probabilities 0.15, 0.35, 0.5: mean -0.35, variance 0.5275, fourth central moment
    # E[(G - mu)^4] gives the standard error of the sample variance, sqrt((mu_4 - sigma^4) / n).
    p, g = np.array([0.15, 0.35, 0.5]), np.array([1.0, 0.0, -1.0])
    mu, var = p @ g, p @ g**2 - (p @ g) ** 2
    mu4 = p @ (g - mu) ** 4
    se_var = math.sqrt((mu4 - var**2) / 40_000)
    for r in rows:
        assert abs(r["return_variance"] - var) < 4 * se_var
        assert abs(r["mean_return"] - mu) < 4 * math.sqrt(var / 40_000)


def test_the_return_variance_is_zero_when_every_return_is_the_same(tmp_path):
    env = tabular_env([[[(1.0, 1, -1.0, False)]], [[(1.0, 1, -2.0, True)]]], [1.0, 0.0])  # 0 -> 1 -> end: G = -3
    learn(env, "on-policy", 5000, schedule=EpsilonSchedule("constant", 0.5), seed=0, gamma=1.0, max_steps=None,
          backend="compiled", n_streams=1, round_size=1000, threads=1, run_dir=tmp_path / "run")
    rows = metrics_rows(tmp_path / "run")
    assert all(r["return_variance"] == 0.0 and r["mean_return"] == -3.0 and r["mean_length"] == 2.0 for r in rows)


def test_the_kernel_sums_squared_returns_as_its_twin(corridor_env):
    schedule = EpsilonSchedule("inverse", 0.5, 20.0)
    sums = _Sums.zeros(corridor_env.state_space.n, corridor_env.n_actions)
    compiled = compiled_block_runner(corridor_env, 1, schedule, 0.9, 60)(sums, spawn_streams(3, 1)[0], 400, 0)
    twin = tabular_block_runner_reference(corridor_env.kernel_params, 1, schedule, 0.9, 60)(
        sums, spawn_streams(3, 1)[0], 400, 0)
    assert compiled[6] == twin[6] > 0.0  # bit for bit


def test_epsilon_column_is_the_schedule_at_each_rounds_last_episode(corridor_env, tmp_path):
    schedule = EpsilonSchedule("inverse", 0.5, 100.0)
    learn(corridor_env, "on-policy", 1200, schedule=schedule, seed=1, gamma=1.0, max_steps=None, backend="compiled",
          n_streams=3, round_size=100, threads=1, run_dir=tmp_path / "run")
    rows = metrics_rows(tmp_path / "run")
    assert [r["epsilon"] for r in rows] == [0.5 / (1.0 + (300 * (k + 1) - 1) / 100.0) for k in range(4)]


def test_config_records_every_setting_and_the_versions(tmp_path):
    env = make("Blackjack-v1")
    mc_on_policy(env, 20_000, schedule=EpsilonSchedule("exponential", 0.4, 5000.0, 0.05), seed=12, gamma=0.9,
                 max_steps=50, n_streams=4, round_size=1000, threads=1, run_dir=tmp_path / "run",
                 checkpoint_every=5000)
    config = read_recorded_config(tmp_path / "run")
    assert config["env_id"] == "Blackjack-v1" and config["env_options"] == {"natural": False, "sab": True}
    assert (config["method"], config["n_episodes"], config["seed"], config["gamma"]) == ("on-policy", 20_000, 12, 0.9)
    assert config["schedule"] == {"kind": "exponential", "epsilon": 0.4, "scale": 5000.0, "floor": 0.05}
    assert (config["max_steps"], config["n_streams"], config["round_size"]) == (50, 4, 1000)
    assert (config["threads"], config["checkpoint_every"], config["backend"]) == (1, 5000, "compiled")
    assert set(config["versions"]) == {"mcrl", "numpy", "numba", "python", "gymnasium"}
    assert config["versions"]["numpy"] == np.__version__
    assert config["started"].endswith("+00:00") and config["command"]


def test_a_seed_of_none_is_drawn_once_and_recorded(corridor_env, tmp_path):
    first = mc_on_policy(corridor_env, 600, seed=None, round_size=50, threads=1, run_dir=tmp_path / "run")
    seed = read_recorded_config(tmp_path / "run")["seed"]
    assert isinstance(seed, int)
    np.testing.assert_array_equal(first.q, mc_on_policy(corridor_env, 600, seed=seed, round_size=50, threads=1).q)


def test_result_npz_holds_the_final_tables(tmp_path):
    env = make("Blackjack-v1")
    result = mc_exploring_starts(env, 50_000, seed=2, run_dir=tmp_path / "run")
    with np.load(tmp_path / "run" / "result.npz", allow_pickle=False) as record:
        np.testing.assert_array_equal(record["q"], result.q)
        np.testing.assert_array_equal(record["visits"], result.visits)
        np.testing.assert_array_equal(record["policy"], result.policy.probs)
        np.testing.assert_array_equal(record["q_standard_error"], result.q_standard_error)
        np.testing.assert_array_equal(record["length_histogram"], result.length_histogram)
        np.testing.assert_array_equal(record["pair_return_moments"], result.pair_return_moments)
        np.testing.assert_array_equal(record["checkpoint_episodes"], result.checkpoint_episodes)
        assert record["max_length"] == result.max_length
        assert record["length_histogram"].sum() == 50_000 and len(record["length_histogram"]) == 4096 + 2
        assert record["pair_return_moments"].shape == (2, space_size(env), 2, 3)  # one snapshot per round
        valid = record["valid_pairs"]
    # Exploring starts reach the 200 states of Figure 5.2 (player 12..21 x dealer 1..10 x usable ace), both actions
    space = env.state_space
    assert valid.sum() == 2 * 200
    assert valid[space.index((12, 1, 0))].all() and not valid[space.index((4, 1, 0))].any()


def space_size(env) -> int:
    return env.state_space.n


def test_diagnostics_json_is_the_convergence_report(tmp_path):
    pytest.importorskip("mcrl.diagnostics._convergence")
    from mcrl.diagnostics._convergence import control_diagnostics

    result = mc_exploring_starts(make("Blackjack-v1"), 50_000, seed=2, run_dir=tmp_path / "run")
    written = json.loads((tmp_path / "run" / "diagnostics.json").read_text())
    assert written["n_rounds"] == len(result.curve_return) == 2  # rounds of 8 x 4096 episodes
    assert written["warnings"] == list(control_diagnostics(result, max_steps=result.settings["max_steps"],
                                                           valid_pairs=np.load(tmp_path / "run" / "result.npz")[
                                                               "valid_pairs"]).warnings)


def test_metrics_are_written_in_parts_while_the_run_goes_on(corridor_env, tmp_path):
    seen = {}

    def on_round(metrics, state):
        if metrics.round == ROWS_PER_PART + 5:
            seen["parts"] = sorted(p.name for p in (tmp_path / "run" / "metrics").glob("*.parquet"))

    learn(corridor_env, "on-policy", 100 * 20, schedule=EpsilonSchedule(), seed=0, gamma=1.0, max_steps=None,
          backend="compiled", n_streams=1, round_size=20, threads=1, run_dir=tmp_path / "run", on_round=on_round)
    assert seen["parts"] == [f"rounds-0000000-{ROWS_PER_PART - 1:07d}.parquet"]
    assert [r["round"] for r in metrics_rows(tmp_path / "run")] == list(range(100))
    assert not (tmp_path / "run" / "metrics").exists()


def test_a_resumed_run_has_each_round_once_in_its_metrics(corridor_env, tmp_path):
    import mcrl.envs._registry as registry
    from mcrl.runs._records import resume_control

    class Killed(Exception):
        pass

    def crash(metrics, state):
        if metrics.round == 170:
            raise Killed

    # Rounds of 2 episodes: a checkpoint after round 99; rounds 100..163 reach the disk as a metrics part
    # (ROWS_PER_PART = 64) after the last checkpoint, and must not appear twice once they are played again.
    options = dict(schedule=EpsilonSchedule(), seed=0, gamma=1.0, max_steps=None, backend="compiled", n_streams=2,
                   round_size=1, threads=1, run_dir=tmp_path / "run")
    with pytest.raises(Killed):
        learn(corridor_env, "on-policy", 500, checkpoint_every=200, on_round=crash, **options)
    assert [p.name for p in checkpoints(tmp_path / "run")][-1] == "checkpoint-000000000000200.json"
    assert (tmp_path / "run" / "metrics" / "rounds-0000100-0000163.parquet").exists()
    original = registry.make
    registry.make = lambda env_id, backend="auto", **kw: corridor_env
    try:
        resumed = resume_control(tmp_path / "run", threads=2)
    finally:
        registry.make = original
    rows = metrics_rows(tmp_path / "run")
    assert [r["round"] for r in rows] == list(range(250))
    np.testing.assert_array_equal([r["mean_return"] for r in rows], resumed.curve_return)


def test_a_folder_holding_a_run_is_not_reused(corridor_env, tmp_path):
    mc_on_policy(corridor_env, 100, run_dir=tmp_path / "run")
    with pytest.raises(McrlInputError, match="already holds a run"):
        mc_on_policy(corridor_env, 100, run_dir=tmp_path / "run")


def test_the_cli_writes_the_run_record_and_prints_the_diagnostics_warnings(tmp_path):
    run_dir = tmp_path / "run"
    proc = mcrl_process("control", "Blackjack-v1", "--episodes", "40000", "--run-dir", run_dir,
                        "--checkpoint-every", "20000", "--max-steps", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    document = json.loads(proc.stdout)
    assert sorted(p.name for p in run_dir.iterdir()) == [
        "checkpoint-000000000032768.json", "checkpoint-000000000032768.npz",
        "checkpoint-000000000040000.json", "checkpoint-000000000040000.npz",
        "config.json", "diagnostics.json", "figures", "metrics.parquet", "result.npz", "run.lock"]
    assert {p.name for p in (run_dir / "figures").iterdir()} == {"learning_curve.png", "blackjack_policy.png"}
    assert "control Blackjack-v1 --episodes 40000" in read_recorded_config(run_dir)["command"]
    warnings = document["run_dir"]["warnings"]
    assert any(line.startswith("step limit") for line in warnings)  # every hit is cut at 1 step
    for line in warnings:
        assert f"warning: diagnostics: {line}" in proc.stderr


def test_cli_option_checks(tmp_path):
    proc = mcrl_process("control", "Blackjack-v1", "--checkpoint-every", "10")
    assert proc.returncode == 2 and proc.stderr.strip() == (
        "error: --checkpoint-every needs --run-dir DIR (where the checkpoints go)")
    proc = mcrl_process("control")
    assert proc.returncode == 2 and proc.stderr.strip().startswith("error: missing the environment")


def test_predict_records_its_run(tmp_path, capsys):
    from mcrl.cli import main
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.prediction._tabular import predict_policy

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_request:
        main(["predict", "Blackjack-v1", "--policy", "stick20", "--episodes", "20000", "--seed", "3", "--run-dir",
              str(run_dir), "--json"])
    assert exit_request.value.code == 0, capsys.readouterr().err
    assert json.loads(capsys.readouterr().out)["run_dir"]["path"] == str(run_dir)
    env = make("Blackjack-v1")
    expected = predict_policy(env, policy_from_spec("stick20", env), 20_000, seed=3)
    with np.load(run_dir / "result.npz", allow_pickle=False) as record:
        np.testing.assert_array_equal(record["values"], expected.values)
        np.testing.assert_array_equal(record["visits"], expected.visits)
    config = read_recorded_config_of_prediction(run_dir)
    assert (config["policy"], config["seed"], config["n_episodes"], config["method"]) == ("stick20", 3, 20_000,
                                                                                          "first-visit")
    assert (config["backend"], config["max_steps"]) == ("compiled", env.max_steps)  # resolved: "auto", null before
    assert (run_dir / "figures" / "blackjack_values.png").exists() and (run_dir / "diagnostics.json").exists()


def read_recorded_config_of_prediction(run_dir):
    config = json.loads((run_dir / "config.json").read_text())
    assert config["kind"] == "mcrl-prediction-run"
    return config


# ------------------------------------------------------------------------------------------------ TensorBoard


def test_crc32c_known_answers():
    from mcrl.runs._tensorboard import crc32c

    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    assert crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720, B.4: 32 bytes of zeros
    assert crc32c(bytes(range(32))) == 0x46DD794E  # RFC 3720, B.4: 0x00..0x1f


def read_tfrecords(path) -> list[bytes]:
    """The payloads of a TFRecord file, checking both masked CRCs of every record."""
    import struct

    from mcrl.runs._tensorboard import crc32c

    def masked(data: bytes) -> int:
        crc = crc32c(data)
        return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF

    data, records, at = path.read_bytes(), [], 0
    while at < len(data):
        header = data[at:at + 8]
        (length,) = struct.unpack("<Q", header)
        assert struct.unpack("<I", data[at + 8:at + 12])[0] == masked(header)
        payload = data[at + 12:at + 12 + length]
        assert struct.unpack("<I", data[at + 12 + length:at + 16 + length])[0] == masked(payload)
        records.append(payload)
        at += 16 + length
    return records


def protobuf_fields(message: bytes) -> list[tuple[int, object]]:
    """``(field number, value)`` of a protobuf message: varints as ints, fixed64 / fixed32 as raw bytes,
    length-delimited as bytes."""
    fields, at = [], 0

    def varint() -> int:
        nonlocal at
        value, shift = 0, 0
        while True:
            byte = message[at]
            at += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    while at < len(message):
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            fields.append((number, varint()))
        elif wire == 1:
            fields.append((number, message[at:at + 8]))
            at += 8
        elif wire == 5:
            fields.append((number, message[at:at + 4]))
            at += 4
        else:
            length = varint()
            fields.append((number, message[at:at + length]))
            at += length
    return fields


def test_tensorboard_events_hold_the_metrics_of_each_round(corridor_env, tmp_path):
    import struct

    learn(corridor_env, "on-policy", 600, schedule=EpsilonSchedule("inverse", 0.5, 50.0), seed=0, gamma=1.0,
          max_steps=None, backend="compiled", n_streams=2, round_size=100, threads=1, run_dir=tmp_path / "run",
          tensorboard=True)
    (events,) = (tmp_path / "run" / "tensorboard").iterdir()
    assert events.name.startswith("events.out.tfevents.")
    records = [dict(protobuf_fields(r)) for r in read_tfrecords(events)]
    assert records[0][3] == b"brain.Event:2" and records[0][2] == 0
    rows = metrics_rows(tmp_path / "run")
    assert len(records) == 1 + len(rows) == 4
    for record, row in zip(records[1:], rows, strict=True):
        assert record[2] == row["episodes"]
        values = [dict(protobuf_fields(v)) for n, v in protobuf_fields(record[5]) if n == 1]
        scalars = {v[1].decode(): struct.unpack("<f", v[2])[0] for v in values}
        assert scalars == {f"mcrl/{k}": np.float32(row[k]) for k in
                           ("mean_return", "return_variance", "mean_length", "n_truncated", "epsilon")}
