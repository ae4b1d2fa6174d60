"""Production logs: feature-vector observations, session ids, and target policies and Q models given as code.

The logs are RLlib-style (``eps_id`` strings, ``obs`` arrays of 4 floats, ``action_prob``), written here in JSON
Lines, Parquet and CSV. The ground truth is stated here with NumPy from the same rows: the importance sampling
estimators (Sutton & Barto eqs. 5.5, 5.6 and the per-decision form of section 5.9) and Jiang & Li (2016)'s per-step
doubly robust estimator ``sum_t [w_t r_t - (w_t Q(s_t, a_t) - w_{t-1} V(s_t))]``, ``w_{-1} = 1``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
import pytest

from conftest import run_mcrl

N_EPISODES = 400
N_ACTIONS = 3
DIM = 4
WEIGHTS = np.array([[0.5, -0.2, 0.1, 0.0], [-0.3, 0.4, 0.0, 0.2], [0.1, 0.1, -0.4, 0.3]])
RLLIB_COLUMNS = ("--column", "episode_id=eps_id", "--column", "behavior_prob=action_prob", "--column",
                 "observation=obs")

TARGET_CODE = '''
import numpy as np

WEIGHTS = np.array({weights})
CALLS = []


def policy(obs):
    CALLS.append(len(obs))
    z = obs @ WEIGHTS.T
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    return p / p.sum(axis=1, keepdims=True)


def logits(obs):
    return obs @ WEIGHTS.T


def q(obs):
    return np.stack([obs[:, 0], obs[:, 1] - 0.5, 0.25 * obs[:, 2] + obs[:, 3]], axis=1)


def q_two_actions(obs):
    return q(obs)[:, :2]


def raises(obs):
    raise ValueError("the feature store is down")


def half(obs):
    return np.full((len(obs), 3), 0.3)


def first_feature(obs):
    assert obs.shape[1] == 1
    return policy(np.pad(obs, ((0, 0), (0, 3))))
'''


def softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    p = np.exp(z)
    return p / p.sum(axis=1, keepdims=True)


def q_values(obs: np.ndarray) -> np.ndarray:
    return np.stack([obs[:, 0], obs[:, 1] - 0.5, 0.25 * obs[:, 2] + obs[:, 3]], axis=1)


def rllib_rows(seed: int = 0) -> list[dict]:
    """Steps of a behaviour policy that is not the target: probabilities from other weights."""
    rng = np.random.default_rng(seed)
    behavior_weights = rng.normal(scale=0.5, size=(N_ACTIONS, DIM))
    rows = []
    for e in range(N_EPISODES):
        length = int(rng.integers(1, 9))
        for t in range(length):
            obs = rng.normal(size=DIM)
            probs = softmax((behavior_weights @ obs)[None, :])[0]
            action = int(rng.choice(N_ACTIONS, p=probs))
            rows.append({"eps_id": f"session-{e:04d}", "t": t, "obs": obs.tolist(), "action": action,
                         "reward": float(rng.normal(loc=action)), "terminated": t == length - 1,
                         "truncated": False, "action_prob": float(probs[action])})
    return rows


def reference(rows: list[dict]) -> dict[str, float]:
    """OIS, WIS, PDIS and per-step DR computed from the rows with NumPy, episode by episode."""
    episodes: dict[str, list[dict]] = {}
    for row in rows:
        episodes.setdefault(row["eps_id"], []).append(row)
    ois, weights, pdis, dr = [], [], [], []
    for steps in episodes.values():
        obs = np.array([step["obs"] for step in steps])
        action = np.array([step["action"] for step in steps])
        reward = np.array([step["reward"] for step in steps])
        pi = softmax(obs @ WEIGHTS.T)
        rho = pi[np.arange(len(steps)), action] / np.array([step["action_prob"] for step in steps])
        w = np.cumprod(rho)
        w_before = np.concatenate([[1.0], w[:-1]])
        q = q_values(obs)
        v = (pi * q).sum(axis=1)
        ois.append(w[-1] * reward.sum())
        weights.append(w[-1])
        pdis.append((w * reward).sum())
        dr.append((w * reward - (w * q[np.arange(len(steps)), action] - w_before * v)).sum())
    return {"ois": float(np.mean(ois)), "wis": float(np.sum(ois) / np.sum(weights)), "pdis": float(np.mean(pdis)),
            "dr": float(np.mean(dr))}


def write_jsonl(rows: list[dict], path: Path) -> Path:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))
    return path


def write_parquet(rows: list[dict], path: Path) -> Path:
    table = pa.table({key: [row[key] for row in rows] for key in rows[0]})
    assert pa.types.is_list(table.schema.field("obs").type)
    pq.write_table(table, path)
    return path


def write_csv(rows: list[dict], path: Path) -> Path:
    flat = [{**{k: v for k, v in row.items() if k != "obs"}, **{f"obs_{j}": x for j, x in enumerate(row["obs"])}}
            for row in rows]
    pa_csv.write_csv(pa.table({key: [row[key] for row in flat] for key in flat[0]}), path)
    return path


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return rllib_rows()


@pytest.fixture(scope="module")
def folder(tmp_path_factory, rows) -> Path:
    folder = tmp_path_factory.mktemp("production")
    (folder / "target.py").write_text(TARGET_CODE.format(weights=WEIGHTS.tolist()))
    write_jsonl(rows, folder / "sessions.jsonl")
    write_parquet(rows, folder / "sessions.parquet")
    write_csv(rows, folder / "sessions.csv")
    return folder


def run_json(*args) -> dict:
    status, stdout, stderr = run_mcrl(*args, "--json")
    assert status == 0, stderr
    return json.loads(stdout)


def error_line(*args) -> str:
    """The one line of a refused command (exit status 2, no traceback)."""
    status, stdout, stderr = run_mcrl(*args)
    assert status == 2, (status, stdout, stderr)
    assert "Traceback" not in stderr and stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    return lines[0]


def values(document: dict) -> dict[str, float]:
    return {name: estimate["value"] for name, estimate in document["estimates"].items()}


# ------------------------------------------------------------------------------------------ the estimates


@pytest.mark.parametrize("name", ["sessions.jsonl", "sessions.parquet"])
@pytest.mark.parametrize("stream", [False, True])
def test_a_target_given_as_code_gives_the_numpy_estimates(folder, rows, name, stream):
    document = run_json("evaluate", folder / name, "--target", f"{folder / 'target.py'}:policy", *RLLIB_COLUMNS,
                        "--ci", "t", *(["--stream"] if stream else []))
    expected = reference(rows)
    got = values(document)
    for estimator in ("ois", "wis", "pdis"):
        assert got[estimator] == pytest.approx(expected[estimator], rel=1e-9), estimator
    assert document["n_episodes"] == N_EPISODES and document["n_steps"] == len(rows)
    assert set(got) == {"ois", "wis", "pdis", "wpdis"}  # no dr / wdr without a Q model


@pytest.mark.parametrize("stream", [False, True])
def test_a_q_model_given_as_code_gives_the_per_step_doubly_robust_estimate(folder, rows, stream):
    document = run_json("evaluate", folder / "sessions.parquet", "--target", f"{folder / 'target.py'}:policy",
                        "--q-model", f"{folder / 'target.py'}:q", "--estimators", "dr,wdr", *RLLIB_COLUMNS,
                        "--ci", "t", *(["--stream"] if stream else []))
    assert values(document)["dr"] == pytest.approx(reference(rows)["dr"], rel=1e-9)
    assert any("q.py" in note or "target.py:q" in note for note in document["estimates"]["dr"]["assumptions"])


@pytest.mark.parametrize("stream", [False, True])
def test_the_target_mass_on_actions_the_log_never_contains_is_measured_in_memory_and_streamed(tmp_path, folder, rows,
                                                                                              stream):
    two_actions = [{**row, "action": row["action"] % 2} for row in rows]  # action 2 never logged
    log = write_parquet(two_actions, tmp_path / "two_actions.parquet")
    document = run_json("evaluate", log, "--target", f"{folder / 'target.py'}:policy", *RLLIB_COLUMNS, "--ci", "t",
                        *(["--stream"] if stream else []))
    diagnostics = document["diagnostics"]
    unlogged_mass = softmax(np.array([row["obs"] for row in rows]) @ WEIGHTS.T)[:, 2].mean()
    assert diagnostics["support_check"] == "actions" and diagnostics["support_unlogged_actions"] == [2]
    assert diagnostics["support_violation_mass"] == pytest.approx(unlogged_mass, rel=1e-12)
    assert "unlogged_actions" in {w["code"] for w in document["warnings"]}


def test_logits_are_softmaxed(folder, rows):
    document = run_json("evaluate", folder / "sessions.jsonl", "--target", f"{folder / 'target.py'}:logits",
                        "--target-output", "logits", *RLLIB_COLUMNS, "--ci", "t", "--estimators", "ois,pdis")
    assert values(document)["ois"] == pytest.approx(reference(rows)["ois"], rel=1e-9)


def test_numbered_observation_columns_of_a_csv_are_one_vector(folder, rows):
    document = run_json("evaluate", folder / "sessions.csv", "--target", f"{folder / 'target.py'}:policy",
                        *RLLIB_COLUMNS, "--ci", "t", "--estimators", "wis")
    assert values(document)["wis"] == pytest.approx(reference(rows)["wis"], rel=1e-9)


def test_a_plain_column_named_as_the_observation_is_a_vector_of_one(folder, rows, tmp_path):
    one = [row | {"obs": [row["obs"][0], 0.0, 0.0, 0.0]} for row in rows]  # what the target sees, for the reference
    table = pa.table({key: [row[key][0] if key == "obs" else row[key] for row in rows] for key in rows[0]})
    pa_csv.write_csv(table, tmp_path / "scalar.csv")
    document = run_json("evaluate", tmp_path / "scalar.csv", "--target", f"{folder / 'target.py'}:first_feature",
                        *RLLIB_COLUMNS, "--ci", "t", "--estimators", "ois,wis,pdis")
    expected = reference(one)
    for estimator in ("ois", "wis", "pdis"):
        assert values(document)[estimator] == pytest.approx(expected[estimator], rel=1e-9)


def test_a_log_without_observations_is_evaluated_from_its_target_probabilities(tmp_path, rows):
    with_target = []
    for row in rows:
        pi = softmax((WEIGHTS @ np.array(row["obs"]))[None, :])[0]
        with_target.append({k: v for k, v in row.items() if k != "obs"} | {"target_prob": float(pi[row["action"]])})
    path = write_jsonl(with_target, tmp_path / "no-obs.jsonl")
    document = run_json("evaluate", path, "--target-column", "target_prob", "--column", "episode_id=eps_id",
                        "--column", "behavior_prob=action_prob", "--ci", "t")
    expected = reference(rows)
    for estimator in ("ois", "wis", "pdis"):
        assert values(document)[estimator] == pytest.approx(expected[estimator], rel=1e-9)


def test_the_python_api_takes_a_callable_and_calls_it_per_block(folder, rows):
    from mcrl.ope._intervals import evaluate_estimators
    from mcrl.ope._loading import load_for_evaluation

    calls = []

    def target(obs):
        calls.append(obs.shape)
        return softmax(obs @ WEIGHTS.T)

    columns = {"episode_id": "eps_id", "behavior_prob": "action_prob", "observation": "obs"}
    loaded = load_for_evaluation(folder / "sessions.parquet", target, columns=columns, q_model=q_values,
                                 chunk_rows=1000)
    assert all(shape[1] == DIM for shape in calls) and sum(shape[0] for shape in calls) == len(rows)
    assert len(calls) <= len(rows) // 1000 + 2  # whole blocks, never a step at a time
    assert loaded.data.episodes.n_actions == N_ACTIONS  # the function's width
    estimates = evaluate_estimators(loaded.data, ("ois", "dr"), ci="t")
    assert estimates["ois"].value == pytest.approx(reference(rows)["ois"], rel=1e-9)
    assert estimates["dr"].value == pytest.approx(reference(rows)["dr"], rel=1e-9)


def test_an_onnx_target_gives_the_numpy_estimates(tmp_path, folder, rows):
    pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["z"]), helper.make_node("Softmax", ["z"], ["probs"], axis=1)],
        "policy", [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, [None, DIM])],
        [helper.make_tensor_value_info("probs", TensorProto.DOUBLE, [None, N_ACTIONS])],
        [numpy_helper.from_array(WEIGHTS.T.copy(), "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, tmp_path / "policy.onnx")
    document = run_json("evaluate", folder / "sessions.parquet", "--target", tmp_path / "policy.onnx", *RLLIB_COLUMNS,
                        "--ci", "t", "--estimators", "ois,wis")
    assert values(document)["wis"] == pytest.approx(reference(rows)["wis"], rel=1e-9)


def test_integer_ids_need_not_increase(tmp_path, folder, rows):
    renumbered = [row | {"eps_id": (7919 * int(row["eps_id"].split("-")[1])) % 1009} for row in rows]
    path = write_jsonl(renumbered, tmp_path / "ids.jsonl")
    document = run_json("evaluate", path, "--target", f"{folder / 'target.py'}:policy", *RLLIB_COLUMNS, "--ci", "t",
                        "--estimators", "ois")
    assert values(document)["ois"] == pytest.approx(reference(rows)["ois"], rel=1e-9)


# --------------------------------------------------------------------------------------------- bad input


def first_rows_of(rows: list[dict], eps_id) -> int:
    return next(i for i, row in enumerate(rows) if row["eps_id"] == eps_id)


@pytest.mark.parametrize("ids", ["string", "integer"])
def test_an_id_that_appears_again_names_the_id_and_both_rows(tmp_path, folder, rows, ids):
    ids_of = [row["eps_id"] for row in rows]
    start = next(i for i in range(1, len(rows)) if ids_of[i] != ids_of[i - 1] and ids_of[i:i + 2] == [ids_of[i]] * 2)
    end = start + ids_of.count(ids_of[start])
    following = end + ids_of.count(ids_of[end])
    # the episode's last row moves after the next episode; the row before it now ends its first part
    moved = rows[:end - 2] + [rows[end - 2] | {"terminated": True}] + rows[end:following] + [rows[end - 1]] \
        + rows[following:]
    if ids == "integer":
        moved = [row | {"eps_id": int(row["eps_id"].split("-")[1])} for row in moved]
    path = write_jsonl(moved, tmp_path / "split.jsonl")
    line = error_line("evaluate", path, "--target", f"{folder / 'target.py'}:policy", *RLLIB_COLUMNS)
    shown = repr(moved[start]["eps_id"])
    assert f"episode {shown}, row {following - 1}: episode {shown} appears again after other episodes" in line
    assert f"its first rows start at row {start} of {path}" in line


BAD_ROWS = [
    ("ragged", lambda row: row | {"obs": row["obs"][:3]}, "column 'obs' (observation), episode 'session-0003', "
                                                         "row {row}: the observation has 3 values, expected 4"),
    ("nan", lambda row: row | {"obs": [0.1, float("nan"), 0.2, 0.3]},
     "column 'obs' (observation), episode 'session-0003', row {row}: component 1 of the observation (from 0) is nan, "
     "not finite"),
    ("null", lambda row: row | {"obs": None}, "column 'obs' (observation), episode 'session-0003', row {row}: value "
                                              "is missing (null)"),
]


@pytest.mark.parametrize("problem, change, message", BAD_ROWS, ids=[case[0] for case in BAD_ROWS])
@pytest.mark.parametrize("name", ["sessions.jsonl", "sessions.parquet"])
def test_a_bad_observation_is_one_line_or_set_aside(tmp_path, folder, rows, problem, change, message, name):
    k = first_rows_of(rows, "session-0003") + 1
    if k >= len(rows) or rows[k]["eps_id"] != "session-0003":
        k -= 1
    broken = [change(row) if i == k else row for i, row in enumerate(rows)]
    path = (write_jsonl if name.endswith("jsonl") else write_parquet)(broken, tmp_path / name)
    target = f"{folder / 'target.py'}:policy"
    assert error_line("evaluate", path, "--target", target, *RLLIB_COLUMNS) == \
        f"error: {path}: {message.format(row=k)}"
    quarantine = tmp_path / "quarantine.parquet"
    document = run_json("evaluate", path, "--target", target, *RLLIB_COLUMNS, "--ci", "t", "--on-bad-episode", "skip",
                        "--quarantine", quarantine)
    assert document["skipped"]["n_episodes"] == 1 and document["n_episodes"] == N_EPISODES - 1
    kept = pq.read_table(quarantine)
    assert set(kept.column("eps_id").to_pylist()) == {"session-0003"}
    assert document["n_rows"] == len(rows)


def test_a_target_that_raises_names_the_target_and_the_rows(folder):
    line = error_line("evaluate", folder / "sessions.jsonl", "--target", f"{folder / 'target.py'}:raises",
                      *RLLIB_COLUMNS)
    assert line.startswith(f"error: target {folder / 'target.py'}:raises raised ValueError: the feature store is "
                           "down (on rows 0-")


def test_probabilities_that_do_not_sum_to_one_are_named(folder):
    line = error_line("evaluate", folder / "sessions.jsonl", "--target", f"{folder / 'target.py'}:half",
                      *RLLIB_COLUMNS)
    assert line == (f"error: {folder / 'sessions.jsonl'}: target {folder / 'target.py'}:half, episode 'session-0000', "
                    "row 0: the probabilities [0.3, 0.3, 0.3] sum to 0.9, not 1 (within 1e-06)")


def test_a_missing_function_and_a_q_model_of_the_wrong_shape_are_named(folder):
    target = folder / "target.py"
    line = error_line("evaluate", folder / "sessions.jsonl", "--target", f"{target}:polcy", *RLLIB_COLUMNS)
    assert f"target {target}:polcy: " in line and "no function 'polcy'" in line
    line = error_line("evaluate", folder / "sessions.jsonl", "--target", f"{target}:policy", "--q-model",
                      f"{target}:q_two_actions", *RLLIB_COLUMNS, "--estimators", "dr")
    assert line.startswith(f"error: q-model {target}:q_two_actions returned an array of shape (")
    assert "expected [" in line and ", 3], a value for each action the target has" in line


def test_dr_with_a_target_function_needs_a_q_model(folder):
    line = error_line("evaluate", folder / "sessions.jsonl", "--target", f"{folder / 'target.py'}:policy",
                      *RLLIB_COLUMNS, "--estimators", "dr")
    assert "add --q-model" in line


def test_a_target_function_needs_an_observation_column(tmp_path, folder, rows):
    path = write_jsonl([{k: v for k, v in row.items() if k != "obs"} for row in rows], tmp_path / "no-obs.jsonl")
    line = error_line("evaluate", path, "--target", f"{folder / 'target.py'}:policy", *RLLIB_COLUMNS)
    assert line.startswith(f"error: {path}: missing column 'obs' (or obs_0, obs_1, ...), the observations")


def test_the_vector_log_writer_records_the_dimension(tmp_path, rows):
    from mcrl.logs._parquet import write_observation_log
    from mcrl.ope._loading import iter_evaluation_chunks

    columns = {key: [row[key] for row in rows] for key in rows[0]}
    path = write_observation_log(tmp_path / "log.parquet", episode_id=np.array(columns["eps_id"], dtype=object),
                                 t=columns["t"], observation=np.array(columns["obs"]), action=columns["action"],
                                 reward=columns["reward"], terminated=columns["terminated"],
                                 truncated=columns["truncated"], behavior_prob=columns["action_prob"],
                                 n_actions=N_ACTIONS)
    metadata = json.loads(pq.read_schema(path).metadata[b"mcrl"])
    assert metadata["observation_dim"] == DIM and metadata["n_actions"] == N_ACTIONS
    assert pa.types.is_fixed_size_list(pq.read_schema(path).field("observation").type)
    chunks = iter_evaluation_chunks(path, lambda obs: softmax(obs @ WEIGHTS.T))
    assert chunks.observation_dim == DIM and chunks.n_actions == N_ACTIONS
    batches = list(chunks)
    assert sum(batch.episodes.n_steps for batch in batches) == len(rows)


@pytest.mark.parametrize("broken", ["none", "nan", "negative", "sum", "action"])
def test_the_compiled_probability_pass_equals_its_numpy_twin(broken):
    from mcrl.policies._distributions import taken_log_probabilities, taken_log_probabilities_kernel

    rng = np.random.default_rng(5)
    probs = softmax(rng.normal(size=(1000, N_ACTIONS)))
    action = rng.integers(0, N_ACTIONS, size=1000)
    probs[::7, 0] = 0.0
    probs[::7] /= probs[::7].sum(axis=1, keepdims=True)
    row = 613
    if broken == "nan":
        probs[row, 1] = np.nan
    elif broken == "negative":
        probs[row] = [-0.1, 0.6, 0.5]
    elif broken == "sum":
        probs[row] *= 1.01
    elif broken == "action":
        action[row] = N_ACTIONS
    logp = np.full(1000, np.nan)
    first = taken_log_probabilities_kernel(probs, action, 1e-6, logp)
    twin_first, twin_logp = taken_log_probabilities(probs, action, 1e-6)
    assert first == twin_first == (-1 if broken == "none" else row)
    stop = 1000 if first < 0 else first
    np.testing.assert_array_equal(logp[:stop], twin_logp[:stop])
    assert np.isneginf(logp[:stop]).any()  # the rows with probability 0 of the logged action


@pytest.mark.parametrize("row, problem", [
    ([0.25, 0.75], None),
    ([1.0, 0.0, 0.0], None),
    ([0.5, 0.5 + 9e-7], None),  # within the tolerance
    ([0.5, 0.5 + 2e-6], "the probabilities [0.5, 0.500002] sum to 1.000002, not 1 (within 1e-06)"),
    ([0.7, 0.7], "the probabilities [0.7, 0.7] sum to 1.4, not 1 (within 1e-06)"),
    ([np.nan, 1.0], "the probabilities [nan, 1] are not finite"),
    ([np.inf, 0.0], "the probabilities [inf, 0] are not finite"),
    ([1.5, -0.5], "the probabilities [1.5, -0.5] are not all in [0, 1]"),  # sums to 1, yet no distribution
])
def test_one_wording_says_why_a_row_is_not_a_distribution_and_the_mask_agrees(row, problem):
    from mcrl.policies._tabular import distribution_problem, distribution_rows

    assert distribution_problem(np.array(row)) == problem
    assert distribution_rows(np.array([row]))[0] == (problem is None)


def test_an_action_of_probability_zero_is_never_drawn_from_a_row_summing_just_under_one():
    """A float32 softmax with a masked last action sums to 1 - 2e-7 (accepted, within 1e-6); a uniform past that
    sum once drew the last action, whose probability is 0."""
    from mcrl.policies._distributions import sampled_actions

    third = float(np.float32(1 / 3))
    row = np.array([third, third, third - 2e-7, 0.0])
    uniforms = np.array([0.0, 0.3, 0.5, 0.9999999, 1 - 2 ** -53])
    actions = sampled_actions(np.repeat(row[None], len(uniforms), axis=0), uniforms)
    assert actions.tolist() == [0, 0, 1, 2, 2]
    exact = np.array([[0.25, 0.25, 0.5]] * 4)  # rows summing to 1: the bits of the plain inverse CDF
    assert sampled_actions(exact, np.array([0.0, 0.25, 0.5, 0.99])).tolist() == [0, 1, 2, 2]
