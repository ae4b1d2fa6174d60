"""``mcrl simulate --behavior`` and ``mcrl evaluate``, run the way users run them (in this process: see conftest).

Ground truths are stated here, not taken from the CLI: the uniform behaviour's probability 1/2 of each Blackjack
action, the stick-on-20 target written out as a rule (stick, action 0, iff the player's sum is 20 or 21), the
textbook's importance sampling formulas (Sutton & Barto eqs. 5.5 and 5.6) and Kish's effective sample size computed
with NumPy from the log itself, and the exact start value of each target from the core's dynamic programming
(``evaluate_policy(env.model, policy).start_value``). Interval checks use a 99.9% level and fixed seeds.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
import pytest

from conftest import mcrl_process, read_terminal

N_EPISODES = 20_000
SEED = 11
STICK = 0
LEVEL = 0.999


def run_cli(*args) -> subprocess.CompletedProcess:
    return mcrl_process(*args)


def not_json(constant: str):
    raise AssertionError(f"{constant} is not JSON; NaN and infinities must be written as null")


def run_json(*args) -> dict:
    proc = run_cli(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return json.loads(proc.stdout, parse_constant=not_json)


def stick20_probability(player_sum: np.ndarray, action: np.ndarray) -> np.ndarray:
    """pi(a | s) of "stick on 20 or 21, else hit" (Sutton & Barto example 5.1), written out."""
    sticks = player_sum >= 20
    return np.where(sticks == (action == STICK), 1.0, 0.0)


def exact_start_value(policy_name: str) -> float:
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import evaluate_policy

    env = make("Blackjack-v1")
    return float(evaluate_policy(env.model, policy_from_spec(policy_name, env)).start_value)


def episode_sums(table: pa.Table, values: np.ndarray) -> np.ndarray:
    """Per-episode sums of a per-row array (the log's episodes are contiguous)."""
    episode_id = table.column("episode_id").to_numpy()
    starts = np.flatnonzero(np.r_[True, episode_id[1:] != episode_id[:-1]])
    return np.add.reduceat(values, starts)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "blackjack.parquet"
    doc = run_json("simulate", "Blackjack-v1", "--behavior", "uniform", "--episodes", N_EPISODES, "--seed", SEED,
                   "--out", path)
    assert doc["n_episodes"] == N_EPISODES and doc["path"] == str(path)
    return path


@pytest.fixture(scope="module")
def evaluation(logs, tmp_path_factory) -> dict:
    report = tmp_path_factory.mktemp("report") / "stick20"
    return run_json("evaluate", logs, "--target", "stick20", "--compare", "stick17", "--confidence", LEVEL,
                    "--seed", 5, "--report", report)


# ------------------------------------------------------------------------------------------------- simulate


def test_simulate_logs_the_behaviour_probability_of_every_step(logs, tmp_path):
    table = pq.read_table(logs)
    assert table.num_rows > N_EPISODES  # some hands hit more than once
    np.testing.assert_array_equal(table.column("behavior_prob").to_numpy(), 0.5)  # uniform over stick / hit
    assert table.column("behavior_prob").null_count == 0
    assert json.loads(table.schema.metadata[b"mcrl"])["env_id"] == "Blackjack-v1"
    # --policy is the same option under its older name
    alias = tmp_path / "alias.parquet"
    run_json("simulate", "Blackjack-v1", "--policy", "uniform", "--episodes", N_EPISODES, "--seed", SEED,
             "--out", alias)
    assert pq.read_table(alias).equals(table)


# ----------------------------------------------------------------------------------------- the round trip


def test_every_interval_contains_the_exact_value(evaluation):
    exact = exact_start_value("stick20")
    estimates = evaluation["estimates"]
    assert list(estimates) == ["ois", "wis", "pdis", "wpdis", "dr", "wdr"]
    for name, e in estimates.items():
        low, high = e["ci"]
        assert low < e["value"] < high, name
        assert low <= exact <= high, (name, e, exact)
        assert abs(e["value"] - exact) <= 4.0 * e["standard_error"], (name, e, exact)
        assert e["ci_method"] == "bootstrap-bca" and e["confidence_level"] == LEVEL
        assert e["notes"][0].startswith("interval chosen by log size (ci auto): bootstrap-bca"), e["notes"]
        assert e["assumptions"] and all(isinstance(text, str) for text in e["assumptions"])
    assert estimates["dr"]["n_episodes"] == N_EPISODES  # cross-fitted: every episode, each with the other fold's Q


def test_estimates_and_diagnostics_are_the_textbook_formulas_on_the_log(logs, evaluation):
    table = pq.read_table(logs)
    rho = stick20_probability(table.column("player_sum").to_numpy(), table.column("action").to_numpy()) / 0.5
    with np.errstate(divide="ignore"):
        w = np.exp(episode_sums(table, np.log(rho)))
    g = episode_sums(table, table.column("reward").to_numpy())
    assert len(w) == evaluation["n_episodes"] == evaluation["n_episodes_read"] == N_EPISODES
    assert evaluation["n_steps"] == evaluation["n_rows"] == table.num_rows
    estimates, d = evaluation["estimates"], evaluation["diagnostics"]
    assert estimates["ois"]["value"] == pytest.approx(np.mean(w * g), abs=1e-12)  # eq. 5.5
    assert estimates["wis"]["value"] == pytest.approx(np.sum(w * g) / np.sum(w), abs=1e-12)  # eq. 5.6
    assert d["ess"] == pytest.approx(np.sum(w) ** 2 / np.sum(w**2), rel=1e-10)
    assert d["ess_fraction"] == pytest.approx(d["ess"] / N_EPISODES, rel=1e-12)
    assert d["max_weight"] == pytest.approx(w.max() / w.sum(), rel=1e-10)
    assert d["zero_weight_episodes"] == int(np.sum(w == 0))
    assert d["length_max"] == int(np.bincount(table.column("episode_id").to_numpy()).max())
    assert evaluation["target"] == "stick20" and evaluation["env"] == "Blackjack-v1"
    assert evaluation["seconds"] > 0
    assert evaluation["steps_per_second"] == pytest.approx(table.num_rows / evaluation["seconds"], rel=1e-9)
    assert evaluation["skipped"] == {"n_episodes": 0, "n_rows": 0, "episodes": [], "quarantine": None}
    # two thirds of the hands take an action stick20 never takes: the diagnostics say so
    assert "many_zero_weights" in [w["code"] for w in evaluation["warnings"]]
    assert set(evaluation["warnings"][0]) == {"code", "message", "value", "threshold"}


def test_compare_gives_a_paired_interval_of_the_difference(evaluation):
    comparison = evaluation["comparison"]
    a, b = comparison["a"], comparison["b"]
    assert (a["target"], b["target"], comparison["estimator"]) == ("stick20", "stick17", "wis")
    assert a["value"] == pytest.approx(evaluation["estimates"]["wis"]["value"], abs=1e-12)
    assert comparison["difference"] == pytest.approx(a["value"] - b["value"], abs=1e-12)
    exact_a, exact_b = exact_start_value("stick20"), exact_start_value("stick17")
    for entry, exact in ((a, exact_a), (b, exact_b), (comparison, exact_a - exact_b)):
        low, high = entry["ci"]
        assert low <= exact <= high, (entry, exact)
    low, high = comparison["ci"]
    assert high < 0  # sticking on 17 is better than on 20, and the paired interval is sure of it
    assert comparison["confidence_level"] == LEVEL and "paired" in " ".join(comparison["assumptions"])


def test_the_comparison_row_of_the_target_is_its_estimate(evaluation):
    # one interval per estimate in a run: the comparison draws from the estimates' streams (the same resamples)
    estimate, row = evaluation["estimates"]["wis"], evaluation["comparison"]["a"]
    assert evaluation["comparison"]["ci_method"] == estimate["ci_method"] == "bootstrap-bca"
    assert (row["value"], row["standard_error"], row["ci"]) == (estimate["value"], estimate["standard_error"],
                                                               estimate["ci"])


def test_settings_record_the_cross_fit_splits_used(evaluation, logs):
    # 27,000-odd logged steps: the default is the most splits, 32 (1,000,000 split-steps allow 36)
    assert evaluation["settings"]["cross_fit_splits"] == 32
    assert "each fold of 32 random splits" in " ".join(evaluation["estimates"]["dr"]["assumptions"])
    without_q = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois,wis", "--ci", "t")
    assert without_q["settings"]["cross_fit_splits"] is None


def test_report_files_are_written_and_listed(evaluation):
    report = evaluation["report"]
    index = Path(report["index"])
    assert index.name == "index.html" and index.is_file()
    names = sorted(Path(f).name for f in report["figures"])
    assert names == ["comparison.png", "ess_over_time.png", "estimates.png", "weights.png"]
    for figure in map(Path, report["figures"]):
        assert figure.parent == index.parent and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = index.read_text()
    for name in names:
        assert f'src="{name}"' in page
    for e in evaluation["estimates"].values():
        assert f"{e['value']:,.4f}" in page and f"{e['ci'][0]:,.4f}" in page
    assert "interval chosen by log size (ci auto): bootstrap-bca, as " in page  # which interval, and why


def test_the_seed_fixes_the_bootstrap(logs):
    def run(seed: int) -> dict:
        doc = run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis,dr", "--resamples", 200,
                       "--seed", seed)
        return {k: v for k, v in doc.items() if k not in ("seconds", "steps_per_second", "timings")}

    first, again, other = run(1), run(1), run(2)
    assert first == again
    assert first["estimates"]["wis"]["value"] == other["estimates"]["wis"]["value"]  # the data decide the value
    assert first["estimates"]["wis"]["ci"] != other["estimates"]["wis"]["ci"]  # the resamples decide the interval
    assert first["estimates"]["dr"]["value"] != other["estimates"]["dr"]["value"]  # and the folds Q is fitted on


def test_the_default_interval_is_t_past_the_bootstrap_budget(logs):
    resamples = 100_000_000 // pq.read_metadata(logs).num_rows + 1  # steps x resamples just past the budget
    auto = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois,wis", "--resamples", resamples)
    t = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois,wis", "--ci", "t")
    assert auto["settings"]["ci"] == "auto"
    for name in ("ois", "wis"):
        chosen = auto["estimates"][name]
        assert chosen["ci_method"] == "t" and chosen["ci"] == t["estimates"][name]["ci"]
        assert "exceeds the bootstrap budget of 100,000,000 step-resamples" in chosen["notes"][0]


def test_human_output_shows_the_estimates_and_the_warnings(logs):
    proc = run_cli("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--ci", "t")
    assert proc.returncode == 0, proc.stderr
    assert "wis" in proc.stdout and "Kish effective sample size" in proc.stdout
    assert "many_zero_weights" in proc.stdout  # the report lists them beside the diagnostics
    warnings = run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--ci", "t")["warnings"]
    # and stderr has each as the one warning: line every command gives, as with --json
    assert proc.stderr.splitlines() == [f"warning: {item['message']}" for item in warnings] != []


def test_warnings_reach_a_terminal_once_wherever_the_tables_go(logs, tmp_path):
    """The tables list the warnings: on a terminal they are not repeated on stderr; with the tables in a file, the
    terminal still gets them as warning: lines (whether it is a terminal is asked of the command's own stdout)."""
    pytest.importorskip("termios")
    import os
    import pty
    import sys

    args = [sys.executable, "-m", "mcrl", "evaluate", str(logs), "--target", "stick20", "--estimators", "wis",
            "--ci", "t"]

    def on_a_terminal(stream: str) -> tuple[bytes, bytes]:
        controller, terminal = pty.openpty()
        other = open(tmp_path / f"{stream}.txt", "wb")  # noqa: SIM115 - closed below
        streams = {"stdout": terminal, "stderr": other} if stream == "stdout" else {"stdout": other, "stderr": terminal}
        subprocess.run(args, **streams, timeout=300, check=True)
        os.close(terminal)
        other.close()
        return read_terminal(controller), (tmp_path / f"{stream}.txt").read_bytes()

    terminal, stderr = on_a_terminal("stdout")  # tables on the terminal: they list the warnings, stderr stays quiet
    assert b"many_zero_weights" in terminal and b"warning:" not in stderr
    terminal, stdout = on_a_terminal("stderr")  # tables into a file: the terminal gets the warning: lines
    assert b"many_zero_weights" in stdout and b"warning: " in terminal


# ---------------------------------------------------------------------------------- other ways to give input


def test_a_q_model_given_with_a_policy_table_is_the_one_dr_uses(logs, tmp_path):
    # Jiang & Li's per-step dr with Q = 0 is pdis; a Q of the player's sum per action moves dr off it
    q_file = tmp_path / "q.py"
    q_file.write_text("import numpy as np\n\ndef zero(obs):\n    return np.zeros((len(obs), 2))\n\n"
                      "def by_sum(obs):\n    return np.stack([obs[:, 0] / 21 - 0.5, 0.4 - obs[:, 0] / 30], axis=1)\n\n"
                      "def nan(obs):\n    return np.full((len(obs), 2), np.nan)\n")
    zero = run_json("evaluate", logs, "--target", "stick20", "--q-model", f"{q_file}:zero", "--estimators", "dr,pdis",
                    "--ci", "t")["estimates"]
    assert zero["dr"]["value"] == pytest.approx(zero["pdis"]["value"], rel=1e-12)
    fitted = run_json("evaluate", logs, "--target", "stick20", "--estimators", "dr", "--ci", "t")["estimates"]
    by_sum = run_json("evaluate", logs, "--target", "stick20", "--q-model", f"{q_file}:by_sum", "--estimators", "dr",
                      "--ci", "t")["estimates"]
    assert len({zero["dr"]["value"], fitted["dr"]["value"], by_sum["dr"]["value"]}) == 3
    proc = run_cli("evaluate", logs, "--target", "stick20", "--q-model", f"{q_file}:nan", "--estimators", "dr")
    assert proc.returncode == 2 and proc.stderr.startswith(f"error: {logs}: q-model {q_file}:nan, episode ")


def test_q_options_without_an_estimator_that_uses_a_q_are_refused(logs, tmp_path):
    q_file = tmp_path / "q.py"
    q_file.write_text("import numpy as np\n\ndef zero(obs):\n    return np.zeros((len(obs), 2))\n")
    cases = {
        ("--estimators", "ois", "--q-model", f"{q_file}:zero"):
            "--q-model does not apply with --estimators ois: only dr and wdr use a Q",
        ("--estimators", "ois,wis", "--cross-fit-splits", "4"):
            "--cross-fit-splits does not apply with --estimators ois,wis: only dr and wdr use a Q",
        ("--estimators", "dr", "--q-model", f"{q_file}:zero", "--cross-fit-splits", "4"):
            f"--cross-fit-splits does not apply with --q-model {q_file}:zero: that Q is given, not fitted on the logs",
    }
    for options, message in cases.items():
        proc = run_cli("evaluate", logs, "--target", "stick20", *options)
        assert (proc.returncode, proc.stderr) == (2, f"error: {message}\n")
    compared = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois", "--compare", "stick17",
                        "--compare-estimator", "dr", "--cross-fit-splits", "2", "--ci", "t")
    assert compared["settings"]["cross_fit_splits"] == 2


def test_one_column_of_the_logs_cannot_be_read_as_two(logs):
    for extra in ((), ("--stream",)):
        proc = run_cli("evaluate", logs, "--target", "stick20", "--column", "reward=action", *extra)
        assert (proc.returncode, proc.stderr) == (2, "error: the logs' column 'action' would be read as both action "
                                                     "and reward; give each its own column (--column CANON=NAME)\n")


def test_env_options_that_contradict_the_logs_recorded_ones_are_refused(logs):
    proc = run_cli("evaluate", logs, "--env", "Blackjack-v1", "--env-option", "sab=false", "--target", "stick20",
                   "--estimators", "epdis", "--reward-model", "env")
    assert proc.returncode == 2
    assert proc.stderr == (f"error: --env-option sab=false contradicts the options Blackjack-v1 was played with in "
                           f"{logs} (natural=false, sab=true); leave out --env and --env-option: the recorded "
                           "environment is then used\n")


def test_an_env_without_options_is_checked_against_the_logs_recorded_options(tmp_path):
    """Logs of sab=false, natural=true evaluated with --env Blackjack-v1 used the default rules' reward model
    without a word (epdis -0.347 against -0.331)."""
    logs = tmp_path / "natural.parquet"
    assert run_cli("simulate", "Blackjack-v1", "--behavior", "uniform", "--episodes", "500", "--out", logs,
                   "--env-option", "sab=false", "--env-option", "natural=true").returncode == 0
    proc = run_cli("evaluate", logs, "--env", "Blackjack-v1", "--target", "stick20", "--estimators", "epdis",
                   "--reward-model", "env")
    assert proc.returncode == 2
    assert proc.stderr == (f"error: --env Blackjack-v1 (its default options) contradicts the options Blackjack-v1 was "
                           f"played with in {logs} (natural=true, sab=false); leave out --env: the recorded "
                           "environment is then used\n")
    assert run_cli("evaluate", logs, "--target", "stick20", "--estimators", "epdis", "--reward-model", "env",
                   "--json").returncode == 0


def with_target_columns(logs: Path, directory: Path) -> tuple[Path, Path]:
    """The log with the target's probabilities in a renamed column (``score``), and as CSV without metadata with
    ``target_logp`` and the episode id under another name."""
    table = pq.read_table(logs)
    probability = stick20_probability(table.column("player_sum").to_numpy(), table.column("action").to_numpy())
    scored = table.append_column("score", pa.array(probability))
    scored_path = directory / "scored.parquet"
    pq.write_table(scored.replace_schema_metadata(table.schema.metadata), scored_path)
    with np.errstate(divide="ignore"):
        log_probability = np.log(probability)
    text = table.drop_columns(["behavior_logp"])
    text = text.rename_columns(["session" if name == "episode_id" else name for name in text.column_names])
    csv_path = directory / "scored.csv"
    pa_csv.write_csv(text.append_column("target_logp", pa.array(log_probability)).replace_schema_metadata(None),
                     csv_path)
    return scored_path, csv_path


def test_target_column_gives_the_policy_path_estimates(logs, tmp_path):
    scored, csv = with_target_columns(logs, tmp_path)
    common = ("--estimators", "ois,wis,pdis,wpdis", "--ci", "t")
    by_policy = run_json("evaluate", logs, "--target", "stick20", *common)
    by_probability = run_json("evaluate", scored, "--target-column", "target_prob", "--column",
                              "target_prob=score", *common)
    by_log_probability = run_json("evaluate", csv, "--target-column", "target_logp", "--column",
                                  "episode_id=session", *common)
    for other in (by_probability, by_log_probability):
        assert other["n_episodes"] == N_EPISODES and other["n_steps"] == by_policy["n_steps"]
        for name, e in by_policy["estimates"].items():
            assert other["estimates"][name]["value"] == pytest.approx(e["value"], abs=1e-12), name
            assert other["estimates"][name]["ci"] == pytest.approx(e["ci"], abs=1e-12), name
        assert other["diagnostics"]["ess"] == pytest.approx(by_policy["diagnostics"]["ess"], rel=1e-12)
    assert by_log_probability["format"] == "csv" and by_log_probability["env"] is None
    assert by_probability["diagnostics"]["support_checked"] is False  # no policy table to check support with


def test_csv_logs_need_the_env_for_a_policy_target(logs, tmp_path):
    _, csv = with_target_columns(logs, tmp_path)
    common = ("--estimators", "wis", "--ci", "t", "--column", "episode_id=session")
    proc = run_cli("evaluate", csv, "--target", "stick20", *common, "--json")
    assert proc.returncode == 2 and "--env" in proc.stderr and proc.stdout == ""
    from_csv = run_json("evaluate", csv, "--target", "stick20", "--env", "Blackjack-v1", *common)
    from_parquet = run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--ci", "t")
    assert from_csv["estimates"]["wis"]["value"] == pytest.approx(from_parquet["estimates"]["wis"]["value"],
                                                                   abs=1e-12)


def test_csv_logs_take_a_policy_file_that_records_its_state_space(logs, tmp_path):
    """A policy file from mcrl.save_policy records its state space, so logs without metadata (a production
    system's CSV) need no --env for it; a file that records none still needs one, and says so."""
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.envs._registry import make
    from mcrl.policies._files import save_policy

    _, csv = with_target_columns(logs, tmp_path)
    common = ("--estimators", "ois,wis", "--ci", "t", "--column", "episode_id=session")
    want = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois,wis", "--ci", "t")
    for suffix in (".json", ".parquet"):
        policy_file = save_policy(policy_from_spec("stick20", make("Blackjack-v1")), tmp_path / f"stick20{suffix}")
        for stream in ((), ("--stream",)):
            got = run_json("evaluate", csv, "--target", policy_file, *common, *stream)
            for name in ("ois", "wis"):
                assert got["estimates"][name]["value"] == pytest.approx(want["estimates"][name]["value"], rel=1e-12)
    bare = tmp_path / "bare.json"
    document = json.loads((tmp_path / "stick20.json").read_text())
    del document["state_space"]
    bare.write_text(json.dumps(document))
    proc = run_cli("evaluate", csv, "--target", bare, *common, "--json")
    assert proc.returncode == 2 and proc.stdout == "" and "Traceback" not in proc.stderr
    assert "--env" in proc.stderr and "records its state space" in proc.stderr


def with_recorded_env(logs: Path, directory: Path, env_id: str | None) -> Path:
    """The log with another environment id (or none) in its ``mcrl`` metadata; the same spaces and rows."""
    table = pq.read_table(logs)
    metadata = dict(table.schema.metadata)
    document = json.loads(metadata[b"mcrl"])
    document["env_id"], document["env_options"] = env_id, None
    metadata[b"mcrl"] = json.dumps(document).encode()
    path = directory / f"{env_id or 'no-env'}.parquet".replace("/", "-")
    pq.write_table(table.replace_schema_metadata(metadata), path)
    return path


@pytest.mark.parametrize("env_id", ["acme/Checkout-v3", None])
@pytest.mark.parametrize("stream", [False, True])
def test_a_policy_file_is_read_over_the_spaces_the_logs_record_when_their_env_is_unknown(logs, tmp_path, env_id,
                                                                                          stream):
    """Logs of a system this machine cannot build (a production service) still take a policy file: it is read over
    the state space and actions their metadata records, and gives what the same policy gives on the env's logs."""
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.envs._registry import make
    from mcrl.policies._files import save_policy

    policy_file = save_policy(policy_from_spec("stick20", make("Blackjack-v1")), tmp_path / "stick20.json")
    foreign = with_recorded_env(logs, tmp_path, env_id)
    options = ("--estimators", "ois,wis", "--ci", "t", *(("--stream",) if stream else ()))
    got = run_json("evaluate", foreign, "--target", policy_file, *options)
    want = run_json("evaluate", logs, "--target", "stick20", *options)
    for name in ("ois", "wis"):
        assert got["estimates"][name]["value"] == pytest.approx(want["estimates"][name]["value"], rel=1e-12)
    builtin = run_cli("evaluate", foreign, "--target", "stick20", *options)  # stick20 is for Blackjack only
    assert builtin.returncode == 2 and builtin.stdout == "" and "Traceback" not in builtin.stderr
    assert builtin.stderr.strip().splitlines()[-1].endswith("policy stick20 is for Blackjack, not "
                                                           f"{env_id or 'an environment the logs do not name'}")
    if env_id is not None:  # a file naming another environment than the logs is refused, as with a known env
        named = save_policy(policy_from_spec("stick20", make("Blackjack-v1")), tmp_path / "named.json",
                            env_id="Blackjack-v1")
        refused = run_cli("evaluate", foreign, "--target", named, *options)
        assert refused.returncode == 2 and f"the policy is for Blackjack-v1, not {env_id}" in refused.stderr


# --------------------------------------------------------------------------------------- skip and quarantine


def corrupted_log(logs: Path, directory: Path, n_episodes: int = 300) -> tuple[Path, dict[int, int]]:
    """The first ``n_episodes`` of the log with a behaviour probability of 1.5 in episode 5 and a NaN reward in
    episode 9; returns the path and the rows of the two bad episodes."""
    table = pq.read_table(logs)
    table = table.filter(pc.less(table.column("episode_id"), n_episodes)).drop_columns(["behavior_logp"])
    episode_id = table.column("episode_id").to_numpy()
    behavior = table.column("behavior_prob").to_numpy().copy()
    reward = table.column("reward").to_numpy().copy()
    behavior[np.flatnonzero(episode_id == 5)[0]] = 1.5
    reward[np.flatnonzero(episode_id == 9)[-1]] = math.nan
    table = table.set_column(table.column_names.index("behavior_prob"), "behavior_prob", pa.array(behavior))
    table = table.set_column(table.column_names.index("reward"), "reward", pa.array(reward))
    path = directory / "corrupted.parquet"
    pq.write_table(table.replace_schema_metadata(pq.read_schema(logs).metadata), path)
    return path, {5: int(np.sum(episode_id == 5)), 9: int(np.sum(episode_id == 9))}


def test_skip_mode_quarantines_bad_episodes_beside_the_report(logs, tmp_path):
    path, bad_rows = corrupted_log(logs, tmp_path)
    report = tmp_path / "report"
    doc = run_json("evaluate", path, "--target", "stick20", "--on-bad-episode", "skip", "--report", report,
                   "--estimators", "ois,wis", "--ci", "t")
    skipped = doc["skipped"]
    assert skipped["n_episodes"] == 2 and skipped["n_rows"] == sum(bad_rows.values())
    assert [e["episode_id"] for e in skipped["episodes"]] == [5, 9]
    assert "behavior_prob" in skipped["episodes"][0]["reason"] and "reward" in skipped["episodes"][1]["reason"]
    assert skipped["quarantine"] == str(report / "quarantine.parquet")
    quarantined = pq.read_table(skipped["quarantine"])
    assert sorted(set(quarantined.column("episode_id").to_pylist())) == [5, 9]
    assert quarantined.num_rows == skipped["n_rows"] and "quarantine_reason" in quarantined.column_names
    assert doc["n_episodes"] == 298 and doc["n_episodes_read"] == 300
    assert doc["n_rows"] == doc["n_steps"] + skipped["n_rows"] == pq.read_metadata(path).num_rows
    assert "skipped_episodes" in [w["code"] for w in doc["warnings"]]
    page = (report / "index.html").read_text()
    assert 'href="quarantine.parquet"' in page and "episodes (" in page


def test_a_quarantine_named_with_an_underscore_may_sit_in_the_logs_folder(logs, tmp_path):
    """ope-input.md allows it (the folder's reader skips _ names) and the library did; the CLI refused it."""
    folder = tmp_path / "folder"
    folder.mkdir()
    path, _ = corrupted_log(logs, folder)
    doc = run_json("evaluate", folder, "--target", "stick20", "--on-bad-episode", "skip", "--quarantine",
                   folder / "_quarantine.parquet", "--estimators", "ois", "--ci", "t")
    assert doc["skipped"]["n_episodes"] == 2 and doc["skipped"]["quarantine"] == str(folder / "_quarantine.parquet")
    again = run_json("evaluate", folder, "--target", "stick20", "--on-bad-episode", "skip", "--quarantine",
                     folder / "_quarantine.parquet", "--estimators", "ois", "--ci", "t")
    assert again["n_episodes_read"] == doc["n_episodes_read"]  # the quarantine is not read as a part of the log
    proc = run_cli("evaluate", folder, "--target", "stick20", "--on-bad-episode", "skip", "--quarantine",
                   folder / "quarantine.parquet")
    assert proc.returncode == 2 and proc.stderr.endswith(
        "writing there would destroy it; give another path, or a name starting with _ in that folder, which its "
        "reader skips\n")


def test_skip_mode_without_a_report_writes_the_quarantine_beside_the_logs(logs, tmp_path):
    path, bad_rows = corrupted_log(logs, tmp_path)
    doc = run_json("evaluate", path, "--target", "stick20", "--on-bad-episode", "skip", "--estimators", "wis",
                   "--ci", "t")
    assert doc["skipped"]["quarantine"] == str(tmp_path / "_corrupted.parquet.quarantine.parquet")
    assert pq.read_metadata(tmp_path / "_corrupted.parquet.quarantine.parquet").num_rows == sum(bad_rows.values())
    chosen = tmp_path / "elsewhere.parquet"
    doc = run_json("evaluate", path, "--target", "stick20", "--on-bad-episode", "skip", "--quarantine", chosen,
                   "--estimators", "wis", "--ci", "t")
    assert doc["skipped"]["quarantine"] == str(chosen) and chosen.is_file()
    for wrong, problem in ((tmp_path, "is a folder"), (tmp_path / "q.txt", "it is written as Parquet")):
        proc = run_cli("evaluate", path, "--target", "stick20", "--on-bad-episode", "skip", "--quarantine", wrong)
        assert proc.returncode == 2 and proc.stderr.splitlines() == [
            next(line for line in proc.stderr.splitlines() if line.startswith(f"error: quarantine file {wrong}"))]
        assert problem in proc.stderr and not wrong.with_name(wrong.name + ".partial").exists()


def test_the_default_quarantine_of_a_file_leaves_its_folder_readable_as_a_log(logs, tmp_path):
    from mcrl.cli._evaluate import default_quarantine

    folder = tmp_path / "fold"
    folder.mkdir()
    path, bad_rows = corrupted_log(logs, folder)
    common = ("--target", "stick20", "--on-bad-episode", "skip", "--estimators", "wis", "--ci", "t")
    one_file = run_json("evaluate", path, *common)
    assert Path(one_file["skipped"]["quarantine"]) == folder / "_corrupted.parquet.quarantine.parquet"
    whole_folder = run_json("evaluate", folder, *common)  # the quarantine beside the file is not read as a log
    assert whole_folder["files"] == [str(path)] and whole_folder["n_rows"] == one_file["n_rows"]
    assert whole_folder["skipped"]["quarantine"] == str(tmp_path / "_fold.quarantine.parquet")
    # one quarantine per log, even for logs of one name in several formats
    names = {default_quarantine(tmp_path / name).name for name in ("sessions.csv", "sessions.jsonl",
                                                                  "sessions.csv.gz", "sessions.parquet")}
    assert names == {"_sessions.csv.quarantine.parquet", "_sessions.jsonl.quarantine.parquet",
                     "_sessions.csv.gz.quarantine.parquet", "_sessions.parquet.quarantine.parquet"}


# ------------------------------------------------------------------------------------------------- --stream


def assert_close(a, b, where: str = "") -> None:
    """Equal JSON data, numbers to 1e-9 relative."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for key in a:
            assert_close(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{where}[{k}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12), where
    else:
        assert a == b, where


def without_run_facts(document: dict) -> dict:
    return {k: v for k, v in document.items() if k not in ("seconds", "steps_per_second", "timings", "passes",
                                                              "settings")}


@pytest.mark.parametrize("options", [(), ("--gamma", "0.9", "--clip", "1.5", "--confidence", "0.9")])
def test_stream_gives_the_in_memory_t_document(logs, options):
    common = ("evaluate", logs, "--target", "stick20", "--estimators", "ois,wis,pdis,wpdis", *options)
    in_memory = run_json(*common, "--ci", "t")
    streamed = run_json(*common, "--stream")
    assert set(in_memory) <= set(streamed) and streamed["settings"]["stream"] is True
    assert set(streamed["settings"]) == set(in_memory["settings"])
    assert streamed["passes"] == 2  # wpdis's interval takes a pass over the spill
    a, b = without_run_facts(in_memory), without_run_facts(streamed)
    for name, e in a["estimates"].items():
        s = b["estimates"][name]
        assert s["value"] == pytest.approx(e["value"], rel=1e-9, abs=1e-12), name
        assert s["standard_error"] == pytest.approx(e["standard_error"], rel=1e-9), name
        assert s["ci"] == pytest.approx(e["ci"], rel=1e-9), name
        assert (s["ci_method"], s["confidence_level"], s["n_episodes"]) == (e["ci_method"], e["confidence_level"],
                                                                      e["n_episodes"])
    d_memory, d_stream = a.pop("diagnostics"), b.pop("diagnostics")
    assert set(d_memory) == set(d_stream)
    assert all(q is None for q in d_stream.pop("weight_quantiles").values())  # they need every weight
    d_memory.pop("weight_quantiles")
    assert_close(d_memory, d_stream, "diagnostics")
    for doc in (a, b):
        doc.pop("estimates")
    assert a == b  # counts, files, target, warnings, skipped: the same


def test_stream_cross_fits_q_on_even_and_odd_positions_and_covers_the_exact_value(logs):
    doc = run_json("evaluate", logs, "--target", "stick20", "--stream", "--estimators", "dr,wdr", "--confidence",
                   LEVEL)
    exact = exact_start_value("stick20")
    for name, e in doc["estimates"].items():
        assert e["n_episodes"] == N_EPISODES, name
        assert e["ci"][0] <= exact <= e["ci"][1], (name, e, exact)
        assert "even positions and on the" in " ".join(e["assumptions"])


def test_stream_sets_bad_episodes_aside_like_the_in_memory_path(logs, tmp_path):
    path, bad_rows = corrupted_log(logs, tmp_path)
    common = ("evaluate", path, "--target", "stick20", "--on-bad-episode", "skip", "--estimators", "ois,wis")
    streamed = run_json(*common, "--stream", "--quarantine", tmp_path / "streamed.parquet")
    in_memory = run_json(*common, "--ci", "t", "--quarantine", tmp_path / "memory.parquet")
    assert streamed["skipped"]["n_episodes"] == 2 and streamed["skipped"]["n_rows"] == sum(bad_rows.values())
    assert streamed["skipped"]["episodes"] == in_memory["skipped"]["episodes"]
    assert (streamed["n_episodes"], streamed["n_rows"]) == (in_memory["n_episodes"], in_memory["n_rows"]) == (
        298, pq.read_metadata(path).num_rows)
    quarantined = [pq.read_table(tmp_path / name) for name in ("streamed.parquet", "memory.parquet")]
    assert quarantined[0].column_names == quarantined[1].column_names
    for name in quarantined[0].column_names:  # NaN rewards included
        np.testing.assert_array_equal(*(q.column(name).to_numpy(zero_copy_only=False) for q in quarantined))
    assert streamed["estimates"]["wis"]["value"] == pytest.approx(in_memory["estimates"]["wis"]["value"],
                                                                  rel=1e-12)


STREAM_REFUSALS = {
    "bootstrap-bca": (["--ci", "bootstrap-bca"], "--ci bootstrap-bca"),
    "bootstrap-percentile": (["--ci", "bootstrap-percentile"], "--ci bootstrap-percentile"),
    "bernstein": (["--ci", "bernstein", "--estimators", "ois"], "--ci bernstein"),
    "hcope": (["--ci", "hcope", "--estimators", "ois"], "--ci hcope"),
    "compare": (["--compare", "stick17"], "--compare"),
    "report": (["--report", "{out}"], "--report"),
    "cross-fit-splits": (["--cross-fit-splits", "2"], "--cross-fit-splits"),
}


@pytest.mark.parametrize("case", list(STREAM_REFUSALS))
def test_stream_refuses_what_it_cannot_do_in_one_line_naming_the_option(case, logs, tmp_path):
    extra, named = STREAM_REFUSALS[case]
    extra = [a.format(out=tmp_path / "report") for a in extra]
    proc = run_cli("evaluate", logs, "--target", "stick20", "--stream", *extra, "--json")
    assert proc.returncode == 2 and proc.stdout == "" and "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and named in lines[0] and "--stream" in lines[0]
    assert not (tmp_path / "report").exists()  # refused before anything is read or written


# ---------------------------------------------------------------------------------------------- bad input


def bad_inputs(logs: Path, directory: Path) -> dict[str, Path]:
    garbage = directory / "garbage.parquet"
    garbage.write_bytes(b"PAR1 this is not a parquet file")
    empty = directory / "empty.csv"
    empty.write_text("")
    corrupted, _ = corrupted_log(logs, directory, n_episodes=20)
    return {"logs": logs, "garbage": garbage, "empty": empty, "corrupted": corrupted,
            "missing": directory / "no-such-log.parquet", "out": directory / "out"}


EVALUATE_ERRORS = {
    "no target": ["{logs}"],
    "target and target column": ["{logs}", "--target", "stick20", "--target-column", "target_prob"],
    "quarantine without skip": ["{logs}", "--target", "stick20", "--quarantine", "{out}"],
    "unknown policy": ["{logs}", "--target", "stick99"],
    "unknown estimator": ["{logs}", "--target", "stick20", "--estimators", "wis,magic"],
    "empty estimator list": ["{logs}", "--target", "stick20", "--estimators", "wis,,ois"],
    "confidence above 1": ["{logs}", "--target", "stick20", "--confidence", "1.5"],
    "clip not positive": ["{logs}", "--target", "stick20", "--clip", "0"],
    "unknown interval": ["{logs}", "--target", "stick20", "--ci", "jackknife"],
    "bernstein for wis": ["{logs}", "--target", "stick20", "--ci", "bernstein", "--estimators", "wis"],
    "compare with hcope": ["{logs}", "--target", "stick20", "--compare", "stick17", "--ci", "hcope"],
    "compare without a policy": ["{logs}", "--target-column", "target_prob", "--compare", "stick17"],
    "bad target column": ["{logs}", "--target-column", "score"],
    "target column not in the logs": ["{logs}", "--target-column", "target_prob"],
    "doubly robust without a policy table": ["{logs}", "--target-column", "target_prob", "--estimators", "dr"],
    "malformed column mapping": ["{logs}", "--target", "stick20", "--column", "episode_id"],
    "unknown canonical column": ["{logs}", "--target", "stick20", "--column", "session=episode_id"],
    "env option without env": ["{logs}", "--target", "stick20", "--env-option", "sab=false"],
    "env that does not fit the logs": ["{logs}", "--target", "uniform", "--env", "FrozenLake-v1"],
    "bad return range": ["{logs}", "--target", "stick20", "--ci", "hcope", "--return-range", "low,high"],
    "missing log": ["{missing}", "--target", "stick20"],
    "corrupted parquet": ["{garbage}", "--target", "stick20"],
    "empty csv": ["{empty}", "--target-column", "target_prob"],
    "bad row in error mode": ["{corrupted}", "--target", "stick20"],
    "bad row in error mode, streaming": ["{corrupted}", "--target", "stick20", "--stream"],
    "corrupted parquet, streaming": ["{garbage}", "--target", "stick20", "--stream"],
    "empty csv, streaming": ["{empty}", "--target-column", "target_prob", "--stream"],
    "missing log, streaming": ["{missing}", "--target", "stick20", "--stream"],
    "doubly robust without a policy table, streaming": ["{logs}", "--target-column", "target_prob", "--estimators",
                                                        "dr", "--stream"],
    "simulate without --behavior": None,
}


@pytest.mark.parametrize("case", list(EVALUATE_ERRORS))
def test_bad_input_is_one_error_line_and_status_2(case, logs, tmp_path):
    files = bad_inputs(logs, tmp_path)
    if EVALUATE_ERRORS[case] is None:
        args = ["simulate", "Blackjack-v1", "--out", files["out"]]
    else:
        args = ["evaluate", *(a.format(**files) if a.startswith("{") else a for a in EVALUATE_ERRORS[case])]
    proc = run_cli(*args, "--json")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and len(lines[0]) > len("error: "), proc.stderr
    if case.startswith("bad row in error mode"):
        assert "behavior_prob" in lines[0] and "episode 5" in lines[0]


RESAMPLES_WHY = ("only the bootstrap resamples episodes (--ci bootstrap-bca or bootstrap-percentile, or auto, which "
                 "may choose it)")
RETURN_RANGE_WHY = ("it bounds the returns of --ci bernstein and hcope, and the logit scale of wis under t-jackknife "
                    "(or auto, which may choose it)")


UNUSED_INTERVAL_OPTIONS = {
    ("--resamples", "500", "--ci", "t"): "--resamples does not apply with --ci t: " + RESAMPLES_WHY,
    ("--resamples", "500", "--ci", "t-jackknife"): "--resamples does not apply with --ci t-jackknife: "
                                                   + RESAMPLES_WHY,
    ("--resamples", "500", "--stream"): "--resamples does not apply with --stream (Student t intervals only): "
                                        + RESAMPLES_WHY,
    ("--resamples", "500", "--estimators", "epdis"): "--resamples does not apply with --estimators epdis: epdis and "
                                                     "wepdis give normal intervals; nothing is resampled",
    ("--return-range=-5,5", "--ci", "t"): "--return-range does not apply with --ci t: " + RETURN_RANGE_WHY,
    ("--return-range=-5,5", "--ci", "bootstrap-bca"): "--return-range does not apply with --ci bootstrap-bca: "
                                                      + RETURN_RANGE_WHY,
    ("--return-range=-5,5", "--ci", "t-jackknife", "--estimators", "ois,dr"):
        "--return-range does not apply with --ci t-jackknife without wis: " + RETURN_RANGE_WHY,
    ("--return-range=-5,5", "--estimators", "ois"): "--return-range does not apply with --ci auto without wis: "
                                                    + RETURN_RANGE_WHY,
}
@pytest.mark.parametrize("options", list(UNUSED_INTERVAL_OPTIONS))
def test_interval_options_the_interval_would_not_use_are_refused(logs, options):
    proc = run_cli("evaluate", logs, "--target", "stick20", *options)
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", f"error: {UNUSED_INTERVAL_OPTIONS[options]}\n")


def test_interval_options_are_recorded_where_the_interval_uses_them(logs):
    auto = run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--resamples", 300)
    assert auto["settings"]["n_resamples"] == 300 and "300 resamples" in auto["estimates"]["wis"]["notes"]
    assert run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--ci", "t")["settings"][
        "n_resamples"] is None  # nothing resampled
    ranged = run_json("evaluate", logs, "--target", "stick20", "--estimators", "wis", "--ci", "t-jackknife",
                      "--return-range=-5,5")
    assert ranged["settings"]["return_range"] == [-5.0, 5.0]
    assert "interval on the logit scale of the return range [-5, 5] (given)" in ranged["estimates"]["wis"]["notes"]
    bound = run_json("evaluate", logs, "--target", "stick20", "--estimators", "ois", "--ci", "hcope",
                     "--return-range=-5,5")
    assert bound["settings"]["return_range"] == [-5.0, 5.0]


def test_dr_of_a_target_function_without_a_q_model_names_both_ways_to_give_one(logs, tmp_path):
    target = f"{tmp_path / 'target.py'}:probs"  # refused before the function is loaded
    proc = run_cli("evaluate", logs, "--target", target, "--estimators", "wis,dr")
    assert (proc.returncode, proc.stderr) == (2, "error: dr with a target function needs a Q model: add --q-model "
                                                 "fitted (a linear Q fitted on the logs) or --q-model "
                                                 "FILE.py:FUNCTION (observations -> action values [n, k])\n")
    proc = run_cli("evaluate", logs, "--target", target, "--estimators", "dr,wdr", "--stream")
    assert (proc.returncode, proc.stderr) == (2, "error: dr and wdr with a target function need a Q model: add "
                                                 "--q-model FILE.py:FUNCTION (observations -> action values [n, k]), "
                                                 "or drop --stream for --q-model fitted (a linear Q fitted on the "
                                                 "logs)\n")


def test_cross_fit_splits_sets_the_splits_of_the_fitted_q(logs):
    from mcrl._core.rng import spawn_generators
    from mcrl.envs._policy_specs import policy_from_spec
    from mcrl.envs._registry import make
    from mcrl.ope._intervals import evaluate_estimators
    from mcrl.ope._loading import load_for_evaluation

    data = load_for_evaluation(logs, policy_from_spec("stick20", make("Blackjack-v1"))).data
    for splits in (1, 3):
        document = run_json("evaluate", logs, "--target", "stick20", "--estimators", "dr,wdr", "--ci", "t",
                            "--seed", 4, "--cross-fit-splits", splits)
        assert document["settings"]["cross_fit_splits"] == splits
        want = evaluate_estimators(data, ("dr", "wdr"), ci="t", seed=spawn_generators(4, 2)[0],
                                   cross_fit_splits=splits)
        for name in ("dr", "wdr"):
            got = document["estimates"][name]
            assert got["value"] == pytest.approx(want[name].value, rel=1e-12)
            assert got["standard_error"] == pytest.approx(want[name].standard_error, rel=1e-12)
        q_source = [a for a in document["estimates"]["dr"]["assumptions"] if a.startswith("Q cross-fitted")][0]
        assert ("3 random splits" in q_source) == (splits == 3) and "influence through the Q it fitted" in q_source
    proc = run_cli("evaluate", logs, "--target", "stick20", "--seeds", 2, "--cross-fit-splits", 2, "--json")
    assert proc.returncode == 2 and "--cross-fit-splits is not available with --seeds" in proc.stderr
    proc = run_cli("evaluate", logs, "--target", "stick20", "--estimators", "dr", "--cross-fit-splits", 10 ** 9)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("error: cross_fit_splits (--cross-fit-splits) 1,000,000,000 would hold ")
