"""The ``mcrl`` command line, run as a subprocess the way users run it.

Ground truths are stated here, not taken from the CLI: Figure 5.2's optimal Blackjack policy, the random
walks' closed-form values ``v(k) = L + (1 - L)(k + 1)/(n + 1)``, step limits no FrozenLake episode can finish
within, and the library's exact dynamic programming for the statistical checks (k standard errors, fixed
seeds).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mcrl
from conftest import mcrl_process, run_mcrl
from mcrl.cli import _render as out

TEXTBOOK_STATES = [[p, d, u] for p in range(12, 22) for d in range(1, 11) for u in (0, 1)]
STICK, HIT = 0, 1


def run_cli(*args, module: str = "mcrl.cli") -> subprocess.CompletedProcess:
    """``mcrl ARGS``: in this process for ``mcrl.cli`` (see conftest), as ``python -m MODULE`` for any other."""
    if module == "mcrl.cli":
        return mcrl_process(*args)
    environment = {**os.environ, "COLUMNS": "120"}  # the width rich lays human tables out in
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=environment)


def not_json(constant: str):
    raise AssertionError(f"{constant} is not JSON; NaN and infinities must be written as null")


def run_json(*args, module: str = "mcrl.cli") -> dict:
    proc = run_cli(*args, "--json", module=module)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return json.loads(proc.stdout, parse_constant=not_json)  # exactly one strict JSON document


def textbook_optimal_action(player_sum: int, dealer_card: int, usable_ace: int) -> int:
    """Sutton & Barto Figure 5.2, pi*: the optimal Blackjack policy for player sums 12..21."""
    if usable_ace:
        stick = player_sum >= 19 or (player_sum == 18 and 2 <= dealer_card <= 8)
    else:
        stick = player_sum >= 17 or (13 <= player_sum <= 16 and 2 <= dealer_card <= 6) or \
            (player_sum == 12 and 4 <= dealer_card <= 6)
    return STICK if stick else HIT


def without_timing(document: dict) -> dict:
    return {k: v for k, v in document.items() if k not in ("seconds", "episodes_per_second", "policy_file")}


# ------------------------------------------------------------------------------------------------- control


def test_es_on_blackjack_learns_figure_5_2():
    doc = run_json("control", "Blackjack-v1", "--method", "es", "--episodes", 200_000, "--seed", 1)
    assert doc["env"] == "Blackjack-v1" and doc["method"] == "es"
    assert doc["n_episodes"] == 200_000 and doc["seed"] == 1 and doc["n_truncated"] == 0
    assert doc["seconds"] > 0 and doc["episodes_per_second"] > 0
    assert doc["settings"]["gamma"] == 1.0
    assert doc["settings"]["env_options"] == {"natural": False, "sab": True}
    # exploring starts begin in the 200 textbook states and hitting never leaves them
    states = [entry["state"] for entry in doc["policy"]]
    assert sorted(states) == sorted(TEXTBOOK_STATES)
    assert [e["state"] for e in doc["q"]] == states == [e["state"] for e in doc["visits"]]
    for policy, q, visits in zip(doc["policy"], doc["q"], doc["visits"], strict=True):
        assert policy["action"] == int(np.argmax(q["values"]))
        assert all(-1.0 <= v <= 1.0 for v in q["values"])
        assert sum(visits["counts"]) > 0
    agree_with_book = sum(e["action"] == textbook_optimal_action(*e["state"]) for e in doc["policy"])
    exact = doc["exact"]
    assert exact["states_compared"] == 200
    assert exact["states_agreeing"] >= 180
    assert agree_with_book <= exact["states_agreeing"]  # the book's pi* is optimal; ties could add more
    assert exact["start_distribution"] == "exploring-starts"
    assert exact["learned_start_value"] <= exact["optimal_start_value"] + 1e-12


def test_control_agreement_is_counted_against_the_exact_optimal_actions():
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import solve_optimal

    doc = run_json("control", "Blackjack-v1", "--method", "off-policy", "--epsilon", 0.3,
                   "--episodes", 30_000, "--seed", 5, "--streams", 2)
    env = make("Blackjack-v1")
    optimal = solve_optimal(env.model).optimal_actions
    textbook = {tuple(s) for s in TEXTBOOK_STATES}
    agreeing = sum(bool(optimal[env.state_space.from_json(e["state"]), e["action"]]) for e in doc["policy"]
                   if tuple(e["state"]) in textbook)
    assert doc["exact"]["states_compared"] == 200
    assert doc["exact"]["states_agreeing"] == agreeing
    assert doc["exact"]["start_distribution"] == "environment"
    assert doc["settings"]["n_streams"] == 2 and doc["settings"]["epsilon"] == 0.3


def test_control_is_deterministic_and_saves_its_policy(tmp_path):
    from mcrl.envs._registry import make
    from mcrl.policies._files import load_policy

    args = ("control", "Blackjack-v1", "--method", "on-policy", "--episodes", 20_000, "--seed", 3,
            "--schedule", "inverse", "--schedule-scale", 1000)
    first = run_json(*args, "--save-policy", tmp_path / "policy.json")
    second = run_json(*args)
    assert without_timing(first) == without_timing(second)
    other_seed = run_json(*args[:6], "--seed", 4, *args[8:])
    assert other_seed["q"] != first["q"]
    env = make("Blackjack-v1")
    saved = load_policy(first["policy_file"], env.state_space, env.n_actions, env_id="Blackjack-v1")
    assert int(saved.defined.sum()) == len(first["policy"])
    for entry in first["policy"]:
        assert saved.greedy_actions()[env.state_space.from_json(entry["state"])] == entry["action"]


def test_control_max_steps_truncates_every_episode_that_cannot_end():
    # FrozenLake starts in cell 0; the nearest hole (5) is two moves away, so no episode ends in one step.
    doc = run_json("control", "FrozenLake-v1", "--method", "on-policy", "--episodes", 3000, "--max-steps", 1)
    assert doc["n_truncated"] == 3000 and doc["n_steps"] == 3000
    assert doc["settings"]["max_steps"] == 1


def test_control_warns_of_episodes_cut_at_the_step_limit():
    proc = run_cli("control", "FrozenLake-v1", "--episodes", 20_000, "--max-steps", 20, "--json")
    cut = json.loads(proc.stdout)["n_truncated"]
    assert proc.returncode == 0 and cut > 0
    assert f"warning: {cut:,} of 20,000 episodes were cut at the step limit" in proc.stderr
    assert "warning" not in run_cli("control", "Blackjack-v1", "--episodes", 20_000, "--json").stderr


def test_control_human_output_shows_the_textbook_tables():
    proc = run_cli("control", "Blackjack-v1", "--episodes", 50_000)
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    for policy in ("learned", "optimal"):
        assert f"{policy}, usable ace" in text and f"{policy}, no usable ace" in text
    assert "of 200 exploring-start states" in text and "episodes/s" in text
    # the four tables' rows for a player sum of 21 (two tables share a line when the terminal is wide enough)
    cells = [token for line in text.splitlines() if line.split()[:1] == ["21"] for token in line.split()]
    assert cells.count("21") == 4 and sorted(set(cells)) == ["21", "S"] and len(cells) == 44


def test_a_table_of_nine_actions_fits_80_columns_with_the_greedy_actions_value_and_counted_ties():
    proc = mcrl_process("control", "mcrl/Racetrack-v0", "--env-option", "track=a", "--method", "off-policy",
                        "--epsilon", "0.05", "--max-steps", "300", "--episodes", "20000", columns=80)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    header = next(line for line in lines if "action" in line and "visits" in line).split("┃")
    assert [cell.strip() for cell in header[1:4]] == ["state", "action", "Q"] and "Q((-1,-1))" not in proc.stdout
    table = [line for line in lines if line[:1] in "┏┃┡│└"]
    assert "…" not in proc.stdout and max(map(len, table)) <= 80
    assert any(line.rstrip(" │").endswith("│ any") for line in table)  # every action optimal: not 9 listed
    four = mcrl_process("control", "FrozenLake-v1", "--episodes", "20000", columns=80).stdout.splitlines()
    header = next(line for line in four if "visits" in line).split("┃")  # four actions: a Q column each, by name
    assert [cell.strip() for cell in header[1:-1]] == ["state", "action", "left", "down", "right", "up", "SE",
                                                       "visits", "best"]
    assert "…" not in "\n".join(four) and max(len(line) for line in four if line[:1] in "┏┃┡│└") <= 80


def test_exact_blackjack_prints_each_grid_once():
    text = run_cli("exact", "Blackjack-v1").stdout
    assert text.count("v, usable ace") == 1 and text.count("v, no usable ace") == 1 and "estimate" not in text


# ---------------------------------------------------------------------------------------------- prediction


def test_predict_stick20_matches_the_exact_values():
    from mcrl.envs._blackjack import blackjack_threshold_policy
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import evaluate_policy

    doc = run_json("predict", "Blackjack-v1", "--policy", "stick20", "--method", "first-visit",
                   "--episodes", 100_000, "--seed", 2)
    assert doc["env"] == "Blackjack-v1" and doc["policy"] == "stick20" and doc["method"] == "first-visit"
    assert doc["n_episodes"] == 100_000 and doc["n_truncated"] == 0
    env = make("Blackjack-v1")
    v = evaluate_policy(env.model, blackjack_threshold_policy(20)).v
    errors, ses = [], []
    for entry in doc["values"]:
        assert entry["visits"] > 0
        exact = v[env.state_space.from_json(entry["state"])]
        errors.append(abs(entry["value"] - exact))
        if entry["visits"] >= 1000:
            assert errors[-1] <= 5 * entry["standard_error"], entry
        ses.append(entry["standard_error"])
    # dealt hands: sums 4..21 without a usable ace, 12..21 with one, against dealer cards A..10
    assert len(doc["values"]) == 180 + 100
    assert doc["exact"]["max_abs_error"] == pytest.approx(max(errors), abs=1e-12)
    assert doc["exact"]["rmse"] == pytest.approx(float(np.sqrt(np.mean(np.square(errors)))), abs=1e-12)
    assert doc["exact"]["within_3se_fraction"] >= 0.95


def test_predict_random_walk_against_closed_form_values():
    # Example 6.2: v(k) = (k + 1) / 6 for the five states A..E; every-visit MC of v, then q (one action).
    doc = run_json("predict", "mcrl/RandomWalk5-v0", "--policy", "uniform", "--method", "every-visit",
                   "--episodes", 20_000, "--seed", 7)
    assert [e["state"] for e in doc["values"]] == [0, 1, 2, 3, 4]
    for entry in doc["values"]:
        assert abs(entry["value"] - (entry["state"] + 1) / 6) <= 4 * entry["standard_error"]
    assert doc["exact"]["states_compared"] == 5
    q_doc = run_json("predict", "mcrl/RandomWalk5-v0", "--policy", "uniform", "--target", "q",
                     "--episodes", 5000, "--seed", 7)
    assert [(e["state"], e["action"]) for e in q_doc["values"]] == [(k, 0) for k in range(5)]


def test_predict_of_a_policy_that_never_ends_warns_and_skips_the_exact_values(tmp_path):
    # On the non-slippery lake "always left" stays in cell 0 forever: every episode is cut, every return is 0,
    # and with gamma = 1 the policy has no exact value.
    path = tmp_path / "left.json"
    path.write_text(json.dumps({"format": "mcrl.policy/1", "env": "FrozenLake-v1", "n_actions": 4,
                                "states": [{"state": s, "action": 0} for s in range(16)]}))
    proc = run_cli("predict", "FrozenLake-v1", "--env-option", "is_slippery=false", "--policy", path,
                   "--episodes", 50, "--max-steps", 5, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout, parse_constant=not_json)
    assert doc["n_truncated"] == 50 and doc["n_steps"] == 250
    assert doc["values"] == [{"state": 0, "value": 0.0, "standard_error": 0.0, "visits": 50}]
    assert "exact" not in doc
    assert proc.stderr.startswith("warning: no exact values of the policy:")
    assert "Traceback" not in proc.stderr


def test_predict_max_steps_counts_truncated_episodes():
    doc = run_json("predict", "FrozenLake-v1", "--policy", "uniform", "--episodes", 500, "--max-steps", 1)
    assert doc["n_truncated"] == 500 and doc["n_steps"] == 500
    assert [e["state"] for e in doc["values"]] == [0]


# ------------------------------------------------------------------------------------------ exact, simulate


def test_exact_blackjack_is_figure_5_2():
    doc = run_json("exact", "Blackjack-v1")
    assert doc["env"] == "Blackjack-v1" and doc["gamma"] == 1.0
    listed = {tuple(e["state"]) for e in doc["values"]}
    expected = {(p, d, 0) for p in range(4, 22) for d in range(1, 11)} | {(p, d, 1) for p in range(12, 22)
                                                                         for d in range(1, 11)}
    assert listed == expected
    for entry in doc["policy"]:
        player_sum, dealer_card, usable = entry["state"]
        if player_sum >= 12:
            assert entry["action"] == textbook_optimal_action(player_sum, dealer_card, usable), entry
        else:
            assert entry["action"] == HIT  # a hand of 11 or less cannot go bust
        assert entry["action"] in entry["optimal_actions"]
    assert all(-1.0 <= e["value"] <= 1.0 for e in doc["values"])
    assert -1.0 < doc["start_value"] < 0.0  # the house keeps its edge against the best policy


def test_exact_policy_values_of_the_19_state_walk():
    # Example 7.1: v(k) = -1 + 2 (k + 1) / 20, so the centre state (the start) is worth 0.
    doc = run_json("exact", "mcrl/RandomWalk19-v0", "--policy", "uniform")
    assert [e["state"] for e in doc["values"]] == list(range(19))
    for entry in doc["values"]:
        assert entry["value"] == pytest.approx(-1 + 2 * (entry["state"] + 1) / 20, abs=1e-12)
    assert doc["start_value"] == pytest.approx(0.0, abs=1e-12)


def test_simulate_writes_the_log_it_reports(tmp_path):
    from mcrl.logs._parquet import read_episodes

    path = tmp_path / "frozen.parquet"
    doc = run_json("simulate", "FrozenLake-v1", "--policy", "uniform", "--episodes", 400, "--seed", 9,
                   "--max-steps", 2, "--out", path)
    batch = read_episodes(path)
    assert doc == {"n_episodes": 400, "n_steps": batch.n_steps, "path": str(path),
                   "n_truncated": batch.n_truncated, "mcrl_version": mcrl.__version__}
    assert batch.n_episodes == 400 and batch.lengths.max() <= 2
    # an episode either falls into a hole (5) on its second step or is cut off
    ended = batch.offsets[1:] - 1
    assert np.array_equal(batch.truncated[ended], ~batch.terminated[ended])
    assert 0 < doc["n_truncated"] < 400


def test_demo_writes_its_figures(tmp_path):
    doc = run_json("demo", "--episodes", 20_000, "--prediction-episodes", 20_000,
                   "--out", tmp_path / "figures")
    assert doc["control"]["exact"]["states_compared"] == 200
    assert doc["prediction"]["policy"] == "stick20" and doc["prediction"]["exact"]["max_abs_error"] < 1.0
    assert doc["figures"]
    for figure in map(Path, doc["figures"]):
        assert figure.parent == tmp_path / "figures"
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_envs_lists_blackjack_through_python_dash_m_mcrl():
    doc = run_json("envs", module="mcrl")
    ids = [e["id"] for e in doc["environments"]]
    assert "Blackjack-v1" in ids and "CartPole-v1, MountainCar-v0, Acrobot-v1" in ids  # learned agents' envs too
    assert "any other Gymnasium id" in ids


def test_help_is_readable_at_80_columns():
    listing = mcrl_process("--help", columns=80).stdout
    assert "Commands:" in listing and max(map(len, listing.splitlines())) <= 80
    assert "  predict    Estimate a policy's values by Monte Carlo prediction: a table" in listing
    predict = mcrl_process("predict", "--help", columns=80).stdout
    assert max(map(len, predict.splitlines())) <= 80 and "…" not in predict  # no name or example cut off
    # a paragraph of the docstring is reflowed, not kept with its source line breaks
    assert "code or ONNX (--policy agent.py:policy) gets its value from the env's start" in predict
    assert "  --variance-reduction" in predict and "  --standard-errors / --no-standard-errors" in predict


def test_mcrl_alone_prints_the_help_and_exits_with_status_2():
    proc = run_cli(module="mcrl")
    assert proc.returncode == 2 and proc.stdout.startswith("Usage: mcrl [OPTIONS] COMMAND") and "predict" in proc.stdout
    assert "\\[" not in mcrl_process("control", "--help", columns=200).stdout  # no markup escapes in plain help


def test_importing_the_cli_loads_no_heavy_library():
    heavy = ("numba", "scipy", "matplotlib", "pyarrow", "gymnasium")
    code = f"import sys, mcrl.cli; print(' '.join(m for m in {heavy!r} if m in sys.modules))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == ""


NEVER_ON_A_RUN = ("scipy.stats", "matplotlib", "pyarrow", "ray", "gymnasium", "rich", "onnxruntime", "tensorboardX")
"""What a tabular run with ``--json`` into a pipe needs none of (each is a tenth of a second or more to import)."""
IMPORT_PATHS = {
    "control --help": (["control", "Blackjack-v1", "--help"], ("numba", "scipy", "matplotlib", "pyarrow", "ray")),
    "control": (["control", "Blackjack-v1", "--episodes", "2000", "--json"], NEVER_ON_A_RUN),
    "control on-policy": (["control", "Blackjack-v1", "--method", "on-policy", "--episodes", "2000", "--json"],
                          NEVER_ON_A_RUN),
    "predict": (["predict", "mcrl/RandomWalk19-v0", "--policy", "uniform", "--episodes", "200", "--json"],
                NEVER_ON_A_RUN),
    "exact": (["exact", "Blackjack-v1", "--json"], NEVER_ON_A_RUN),
}


def imported_modules(*args) -> set[str]:
    """The modules ``python -X importtime -m mcrl.cli ARGS`` imports (the command must succeed)."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "mcrl.cli", *args], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")]
    return set(lines[1:])  # the first line is the header


@pytest.mark.parametrize("case", list(IMPORT_PATHS))
def test_a_command_imports_only_what_it_uses(case):
    args, never = IMPORT_PATHS[case]
    modules = imported_modules(*args)
    assert "typer" in modules  # the parse of -X importtime's lines works
    loaded = sorted(name for name in never if name in modules)
    assert not loaded, f"mcrl {' '.join(args)} imports {loaded}"


def test_an_evaluation_imports_only_what_it_uses(tmp_path):
    logs = tmp_path / "logs.parquet"
    assert run_cli("simulate", "Blackjack-v1", "--policy", "uniform", "--episodes", 500, "--out", logs).returncode == 0
    modules = imported_modules("evaluate", logs, "--target", "stick20", "--json")
    assert "pyarrow" in modules  # it reads Parquet
    loaded = sorted(name for name in NEVER_ON_A_RUN if name != "pyarrow" and name in modules)
    assert not loaded, f"mcrl evaluate imports {loaded}"


# ------------------------------------------------------------------------------------------------- errors


def bad_policy_files(directory: Path) -> dict[str, Path]:
    header = {"format": "mcrl.policy/1", "env": "Blackjack-v1", "n_actions": 2,
              "state_names": ["player_sum", "dealer_card", "usable_ace"]}
    files = {
        "malformed": "{not json",
        "probabilities": json.dumps({**header, "states": [{"state": [20, 10, 0], "probs": [0.5, 0.4]}]}),
        "unknown_state": json.dumps({**header, "states": [{"state": [40, 10, 0], "action": 0}]}),
        "one_state": json.dumps({**header, "states": [{"state": [20, 10, 0], "action": 0}]}),
    }
    paths = {"out": directory / "never-written.parquet", "csv": directory / "never-written.csv"}
    for name, text in files.items():
        paths[name] = directory / f"{name}.json"
        paths[name].write_text(text)
    return paths


ERROR_CASES = {
    "unknown env": ["control", "NoSuchEnv-v0"],
    "deprecated env version": ["control", "Taxi-v3"],
    "unsupported space": ["control", "CartPole-v1"],
    "zero episodes": ["control", "Blackjack-v1", "--episodes", "0"],
    "negative episodes": ["predict", "Blackjack-v1", "--policy", "stick20", "--episodes", "-5"],
    "gamma above 1": ["control", "Blackjack-v1", "--gamma", "1.5"],
    "gamma below 0": ["exact", "Blackjack-v1", "--gamma", "-0.1"],
    "epsilon above 1": ["control", "Blackjack-v1", "--method", "on-policy", "--epsilon", "1.5"],
    "epsilon with es": ["control", "Blackjack-v1", "--epsilon", "0.2"],
    "env option without =": ["control", "Blackjack-v1", "--env-option", "natural"],
    "unknown env option": ["control", "Blackjack-v1", "--env-option", "colour=red"],
    "bad env option value": ["exact", "Blackjack-v1", "--env-option", "sab=maybe"],
    "unknown control method": ["control", "Blackjack-v1", "--method", "sarsa"],
    "unknown prediction method": ["predict", "Blackjack-v1", "--policy", "stick20", "--method", "third"],
    "unknown policy": ["predict", "Blackjack-v1", "--policy", "stick99"],
    "malformed policy file": ["predict", "Blackjack-v1", "--policy", "{malformed}"],
    "probabilities not summing to 1": ["exact", "Blackjack-v1", "--policy", "{probabilities}"],
    "unknown state in policy": ["simulate", "Blackjack-v1", "--policy", "{unknown_state}", "--out", "{out}"],
    "missing option": ["simulate", "Blackjack-v1", "--policy", "stick20"],
    "episodes past any machine": ["simulate", "Blackjack-v1", "--policy", "stick20", "--episodes",
                                  "99999999999999999999", "--out", "{out}"],
    "n past int64": ["predict", "mcrl/RandomWalk1000-v0", "--policy", "uniform", "--method", "n-step-td",
                     "--features", "aggregate:10", "--step-size", "0.1", "--n", "9223372036854775807"],
    "too many seeds": ["predict", "Blackjack-v1", "--policy", "stick20", "--seeds", "9223372036854775808"],
    "too many streams": ["control", "Blackjack-v1", "--episodes", "100", "--streams", "9223372036854775808"],
    "a log named .csv written as Parquet": ["simulate", "Blackjack-v1", "--policy", "stick20", "--out", "{csv}"],
    "figures into a file": ["control", "Blackjack-v1", "--episodes", "10", "--plot", "{malformed}"],
    "a policy compared where it is not defined": ["compare", "Blackjack-v1", "--policies", "stick20,{one_state}",
                                                  "--episodes", "100"],
    "options of another method, approximate": ["predict", "mcrl/RandomWalk1000-v0", "--policy", "uniform",
                                               "--method", "least-squares", "--features", "aggregate:100", "--seeds",
                                               "2"],
    "options of another method, table": ["predict", "Blackjack-v1", "--policy", "stick20", "--ridge", "0.5"],
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_input_is_one_error_line_and_status_2(case, tmp_path):
    files = bad_policy_files(tmp_path)
    args = [a.format(**files) if a.startswith("{") else a for a in ERROR_CASES[case]]
    proc = run_cli(*args, "--json")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and len(lines[0]) > len("error: "), proc.stderr


BJ_ON_POLICY = ["control", "Blackjack-v1", "--episodes", "10", "--method", "on-policy"]
RW = ["predict", "mcrl/RandomWalk19-v0", "--policy", "uniform", "--episodes", "10"]
REFUSED_WITH_THEIR_REASON = {
    "nan gamma": ([*RW, "--gamma", "nan"], "Invalid value for '--gamma': must be a number in [0, 1], got nan"),
    "nan epsilon": ([*BJ_ON_POLICY, "--epsilon", "nan"],
                    "Invalid value for '--epsilon': must be a number in [0, 1], got nan"),
    "negative ridge": ([*RW, "--method", "least-squares", "--features", "onehot", "--ridge", "-1"],
                       "Invalid value for '--ridge': must be a number >= 0, got -1.0"),
    "a floor without the exponential schedule": (
        [*BJ_ON_POLICY, "--schedule", "inverse", "--epsilon-floor", "0.05"],
        "--epsilon-floor applies to --schedule exponential, not --schedule inverse (it has no floor)"),
    "a scale for the constant schedule": (
        [*BJ_ON_POLICY, "--schedule-scale", "100"],
        "--schedule-scale applies to --schedule inverse or exponential, not --schedule constant"),
    "a Ray address without Ray, control": ([*BJ_ON_POLICY, "--ray-address", "auto"],
                                           "--ray-address needs --executor ray"),
    "a Ray address without Ray, predict": ([*RW, "--ray-address", "auto"], "--ray-address needs --executor ray"),
    "a Ray address without Ray, audit": (["audit", "CartPole-v1", "--policy", "agent.py:policy", "--critic",
                                          "agent.py:value", "--ray-address", "auto"],
                                         "--ray-address needs --executor ray"),
    "a Ray address without Ray, evaluate": (["evaluate", "logs.parquet", "--target", "stick20", "--ray-address",
                                             "auto"], "--ray-address needs --executor ray"),
    "a comparison's estimator without a comparison": (
        ["evaluate", "logs.parquet", "--target", "stick20", "--compare-estimator", "pdis"],
        "--compare-estimator is the estimator of --compare P2; give that too, or leave it out"),
    "more streams than episodes": (["control", "Blackjack-v1", "--episodes", "100", "--streams", "101"],
                                   "--streams 101 is more than the 100 episodes: each stream plays a block of at "
                                   "least one episode"),
    "replications without qmc": ([*RW, "--replications", "5"],
                                 "--replications does not apply with --variance-reduction none: it sets the "
                                 "scramblings of qmc"),
    "sub-envs of a table env": ([*RW, "--envs", "4"], "--envs does not apply with the table policy uniform: --envs "
                                                      "sets the sub-envs of Gymnasium's vector API that a policy "
                                                      "given as code or ONNX is stepped in; a table policy runs in "
                                                      "mcrl's own simulator"),
    "the visit rule with TD": (["predict", "mcrl/RandomWalk1000-v0", "--policy", "uniform", "--method", "td",
                                "--step-size", "5e-4", "--features", "aggregate:100", "--visit", "first-visit"],
                               "--visit does not apply with --method td: TD bootstraps from the next values; the "
                               "visit rule is Monte Carlo's (gradient-mc, least-squares)"),
    "the visit rule of the approximate methods": ([*RW, "--visit", "first-visit"],
                                                  "--visit does not apply with --method first-visit"),
    "a policy compared with itself": (["compare", "Blackjack-v1", "--policies", "stick20,stick20", "--episodes",
                                       "100"], "--policies stick20 and stick20 act the same in every state: their "
                                               "difference is 0 without an episode"),
    "a truthy number for a Gymnasium flag": (
        ["control", "FrozenLake-v1", "--episodes", "10", "--env-option", "is_slippery=5"],
        "FrozenLake-v1: option is_slippery must be true or false (default true), got 5"),
}


@pytest.mark.parametrize("case", list(REFUSED_WITH_THEIR_REASON))
def test_an_option_that_would_change_nothing_or_mean_nothing_is_refused_with_its_reason(case):
    args, message = REFUSED_WITH_THEIR_REASON[case]
    proc = run_cli(*args, "--json")
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", f"error: {message}\n")


def test_what_user_code_prints_goes_to_stderr_and_the_json_stays_whole(tmp_path):
    agent = tmp_path / "agent.py"
    agent.write_text("import numpy as np\nprint('loading the agent')\n\ndef policy(obs):\n"
                     "    print('called on', len(obs))\n    return np.full((len(obs), 2), 0.5)\n")
    proc = run_cli("predict", "CartPole-v1", "--policy", f"{agent}:policy", "--episodes", "8", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["n_episodes"] == 8
    assert proc.stderr.startswith("loading the agent\ncalled on ")


def test_a_refused_command_leaves_no_folder_its_options_made(tmp_path):
    kept = tmp_path / "kept"
    kept.mkdir()
    for plot in (tmp_path / "new" / "figures", kept / "figures", kept):
        proc = run_cli("control", "Blackjack-v1", "--episodes", "10", "--plot", plot, "--epsilon", "0.2")
        assert proc.returncode == 2 and proc.stderr.startswith("error: --epsilon")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"] and not any(kept.iterdir())
    proc = run_cli("control", "Blackjack-v1", "--episodes", "10", "--plot", tmp_path / "new" / "figures", "--json")
    assert proc.returncode == 0 and any((tmp_path / "new" / "figures").iterdir())


def test_an_output_onto_the_commands_own_files_is_refused_before_the_work(tmp_path):
    policy = tmp_path / "policy.parquet"
    assert run_cli("control", "Blackjack-v1", "--episodes", "1000", "--save-policy", policy, "--json").returncode == 0
    saved = policy.read_bytes()
    run_dir = tmp_path / "run"
    assert run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", run_dir, "--json").returncode == 0
    config = (run_dir / "config.json").read_text()
    cases = {
        ("simulate", "Blackjack-v1", "--policy", policy, "--out", policy, "--episodes", "10"):
            f"--out {policy} is the behaviour policy's file: writing there would destroy it; give another path",
        ("control", "--resume", run_dir, "--save-policy", run_dir / "config.json"):
            f"--save-policy {run_dir / 'config.json'} is inside the run folder: writing there would destroy it; give "
            "another path",
        ("control", "Blackjack-v1", "--episodes", "10", "--save-policy", tmp_path / "no" / "p.json"):
            f"--save-policy {tmp_path / 'no' / 'p.json'}: its folder {tmp_path / 'no'} does not exist",
        ("control", "Blackjack-v1", "--episodes", "10", "--save-policy", tmp_path / "p.txt"):
            f"--save-policy {tmp_path / 'p.txt'}: a policy file must end in .json or .parquet",
        ("control", "Blackjack-v1", "--episodes", "10", "--save-policy", tmp_path / "y.json", "--plot",
         tmp_path / "y.json"):
            f"--plot {tmp_path / 'y.json'} is the --save-policy file: writing there would destroy it; give another "
            "path",
    }
    for args, message in cases.items():
        proc = run_cli(*args)
        assert (proc.returncode, proc.stderr) == (2, f"error: {message}\n"), args
    assert policy.read_bytes() == saved and (run_dir / "config.json").read_text() == config
    assert not (tmp_path / "y.json").exists()


def test_a_bad_recorded_environment_is_named_with_the_file_that_records_it(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", run_dir, "--json").returncode == 0
    config = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps({**config, "env_options": {"bogus": 1}}))
    proc = run_cli("control", "--resume", run_dir)
    assert proc.returncode == 2 and proc.stderr.startswith(f"error: {run_dir / 'config.json'}: ")
    assert "unknown option 'bogus'" in proc.stderr
    import pyarrow.parquet as pq

    logs = tmp_path / "logs.parquet"
    assert run_cli("simulate", "Blackjack-v1", "--policy", "uniform", "--episodes", "50", "--out", logs).returncode == 0
    table = pq.read_table(logs)
    layout = json.loads(table.schema.metadata[b"mcrl"])
    pq.write_table(table.replace_schema_metadata({b"mcrl": json.dumps({**layout, "env_options": {"bogus": 1}})}),
                   logs)
    proc = run_cli("evaluate", logs, "--target", "stick20")
    assert proc.returncode == 2 and proc.stderr == (
        f"error: {logs}: the environment its metadata records: Blackjack-v1: unknown option 'bogus'; valid options: "
        "natural, sab\n")


def test_the_exponential_floor_and_the_inverse_scale_still_apply():
    for schedule in (["--schedule", "exponential", "--epsilon-floor", "0.05"], ["--schedule", "inverse",
                                                                                 "--schedule-scale", "100"]):
        proc = run_cli(*BJ_ON_POLICY, *schedule, "--json")
        assert proc.returncode == 0, proc.stderr


def test_a_new_run_folder_with_a_folder_where_a_figure_goes_is_refused_before_the_run(tmp_path):
    taken = tmp_path / "run" / "figures" / "learning_curve.png"
    taken.mkdir(parents=True)
    proc = run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", tmp_path / "run")
    assert (proc.returncode, proc.stderr) == (2, f"error: {taken}: a folder where the run writes a figure; move it "
                                                 "away and run again\n")
    assert not (tmp_path / "run" / "config.json").exists()


def test_a_config_json_that_is_not_text_is_one_line_for_resume_and_diagnose(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", run_dir, "--json").returncode == 0
    (run_dir / "config.json").write_bytes(b"\xff\xfe{}")
    for args in (("control", "--resume", run_dir), ("diagnose", run_dir)):
        proc = run_cli(*args)
        assert (proc.returncode, proc.stderr) == (2, f"error: {run_dir / 'config.json'}: not valid JSON (the file is "
                                                     "not UTF-8 text)\n")


def test_a_run_is_never_recorded_into_a_folder_holding_other_files(tmp_path):
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "metrics.parquet").write_text("precious")
    proc = run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", str(folder))
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        f"error: run folder {folder} is not empty (it holds metrics.parquet); a run is recorded in a new or empty "
        "folder"]
    assert sorted(p.name for p in folder.iterdir()) == ["metrics.parquet"]
    assert (folder / "metrics.parquet").read_text() == "precious"


def test_a_resumed_run_with_an_unknown_method_is_one_error_line(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli("control", "Blackjack-v1", "--episodes", "1000", "--run-dir", str(run_dir), "--json").returncode == 0
    config = json.loads((run_dir / "config.json").read_text())
    config["method"] = "foo"
    (run_dir / "config.json").write_text(json.dumps(config))
    proc = run_cli("control", "--resume", str(run_dir))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[-1] == (f"error: {run_dir / 'config.json'}: field 'method' must be one of es, "
                                            'on-policy, off-policy, got "foo"')


# ------------------------------------------------------------------------------ output helpers, in process


def test_json_text_turns_non_finite_numbers_into_null():
    document = {"a": np.float64("nan"), "b": [np.inf, 1.5, np.int64(3)], "c": np.array([True, False]),
                "d": (Path("x") / "y",)}
    assert json.loads(out.json_text(document)) == {"a": None, "b": [None, 1.5, 3], "c": [True, False],
                                                   "d": ["x/y"]}


def test_prediction_errors_by_hand():
    estimate = np.array([1.0, 2.0, np.nan, 0.0])
    standard_error = np.array([0.5, np.nan, 1.0, 0.1])
    exact = np.array([2.0, 2.5, 0.0, np.nan])
    errors = out.prediction_errors(estimate, standard_error, exact)
    # compared: entries 0 and 1 (errors 1.0 and 0.5); only entry 0 has a standard error, and 1.0 <= 3 * 0.5
    assert errors == {"max_abs_error": 1.0, "rmse": pytest.approx(np.sqrt((1.0 + 0.25) / 2)),
                      "within_3se_fraction": 1.0, "states_compared": 2}
    assert out.prediction_errors(estimate, standard_error * 0.1, exact)["within_3se_fraction"] == 0.0


def test_states_agreeing_counts_ties_as_agreement():
    learned = np.array([0, 1, 1, 0])
    optimal = np.array([[True, False], [True, True], [True, False], [False, True]])
    assert out.states_agreeing(learned, optimal, np.array([0, 1, 2, 3])) == 2
    assert out.states_agreeing(learned, optimal, np.array([2, 3])) == 0


def test_predict_warns_when_truncated_episodes_are_compared_with_exact_values():
    completed = run_cli("predict", "FrozenLake-v1", "--policy", "uniform", "--episodes", "500", "--max-steps", "3",
                        "--json")
    assert completed.returncode == 0
    document = json.loads(completed.stdout)
    assert document["n_truncated"] > 0
    assert "cut at the step limit" in completed.stderr and completed.stderr.startswith("warning:")


def test_a_file_system_error_on_a_named_file_is_one_error_line(monkeypatch, capsys, tmp_path):
    import mcrl.envs._rollouts as rollouts
    from mcrl.cli._app import run

    def folder_in_the_way(*args, **kwargs):
        raise IsADirectoryError(21, "Is a directory", str(tmp_path / "log.parquet"))

    monkeypatch.setattr(rollouts, "simulate", folder_in_the_way)
    with pytest.raises(SystemExit) as exit_info:
        run(["simulate", "Blackjack-v1", "--behavior", "uniform", "--episodes", "10", "--out",
             str(tmp_path / "log.parquet")])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"error: {tmp_path / 'log.parquet'}: Is a directory"]


def test_running_out_of_memory_is_one_error_line_and_status_2(monkeypatch, capsys, tmp_path):
    import mcrl.envs._rollouts as rollouts
    from mcrl.cli._app import run

    def too_big(*args, **kwargs):
        raise MemoryError("Unable to allocate 93.1 GiB for an array with shape (12500000001,) and data type int64")

    monkeypatch.setattr(rollouts, "simulate", too_big)
    with pytest.raises(SystemExit) as exit_info:
        run(["simulate", "Blackjack-v1", "--behavior", "uniform", "--episodes", "100000000000",
             "--out", str(tmp_path / "huge.parquet")])
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["error: out of memory: Unable to allocate 93.1 GiB for an array with shape (12500000001,) and "
                     "data type int64; ask for less (fewer episodes, seeds or resamples) or use a machine with more "
                     "memory"]


def test_every_json_document_says_which_mcrl_computed_it(tmp_path):
    from conftest import run_mcrl

    run_dir = tmp_path / "run"
    commands = [("envs",), ("exact", "mcrl/RandomWalk5-v0"),
                ("control", "mcrl/RandomWalk5-v0", "--episodes", "200", "--run-dir", run_dir),
                ("diagnose", run_dir)]
    for command in commands:
        status, stdout, stderr = run_mcrl(*command, "--json")
        assert status == 0, stderr
        assert json.loads(stdout)["mcrl_version"] == mcrl.__version__, command


def test_confidence_sets_the_level_of_control_compare_and_variance_reduced_intervals():
    import scipy.stats

    from conftest import run_mcrl

    def document(*args):
        status, stdout, stderr = run_mcrl(*args, "--json")
        assert status == 0, stderr
        return json.loads(stdout)

    at_95 = document("control", "Blackjack-v1", "--episodes", 200_000)["mean_return"]
    at_80 = document("control", "Blackjack-v1", "--episodes", 200_000, "--confidence", 0.8)["mean_return"]
    assert (at_95["confidence_level"], at_80["confidence_level"]) == (0.95, 0.8) and at_95["mean"] == at_80["mean"]
    rounds = at_80["rounds"][1] - at_80["rounds"][0] + 1  # Student t over the rounds after the burn-in
    half = (at_80["ci"][1] - at_80["ci"][0]) / 2
    assert half == pytest.approx(scipy.stats.t.ppf(0.9, rounds - 1) * at_80["standard_error"], rel=1e-9)
    comparison = document("compare", "Blackjack-v1", "--policies", "stick20,stick17", "--episodes", 2000,
                          "--confidence", 0.9)["comparison"]
    assert comparison["confidence_level"] == 0.9
    assert (comparison["ci"][1] - comparison["ci"][0]) / 2 == pytest.approx(
        scipy.stats.t.ppf(0.95, 1999) * comparison["standard_error"], rel=1e-9)
    reduced = document("predict", "Blackjack-v1", "--policy", "stick20", "--variance-reduction", "antithetic",
                       "--episodes", 2000, "--confidence", 0.99)["variance_reduction"]
    assert reduced["confidence_level"] == 0.99
    status, _, stderr = run_mcrl("predict", "Blackjack-v1", "--policy", "stick20", "--episodes", 100,
                                 "--confidence", 0.9)
    assert status == 2 and stderr.startswith("error: --confidence sets the level of intervals, and a table's values")


def test_json_nested_past_any_parser_is_one_line_wherever_it_is_read(tmp_path):
    """A policy file, a run's config.json and JSON Lines logs nested deeper than Python's recursion limit raised
    RecursionError tracebacks, and pyarrow's JSON reader ended the process (a segmentation fault) on a row 100,000
    deep; a run's diagnostics.json was read unchecked."""
    deep = "[" * 100_000 + "]" * 100_000
    (tmp_path / "policy.json").write_text(deep)
    status, _, stderr = run_mcrl("predict", "FrozenLake-v1", "--policy", tmp_path / "policy.json", "--episodes", 10)
    assert status == 2 and stderr == f"error: {tmp_path / 'policy.json'}: not valid JSON (nested too deeply at " \
                                     "line 1, column 1)\n"
    log = tmp_path / "deep.jsonl"
    log.write_text('{"episode_id": 0, "t": 0, "state": 0, "action": 0, "reward": 0.0, "terminated": true, '
                   f'"truncated": false, "behavior_prob": 0.25, "extra": {deep}}}\n')
    done = run_cli("evaluate", log, "--target", "uniform", "--env", "FrozenLake-v1", module="mcrl")  # a process
    assert done.returncode == 2 and done.stderr == f"error: {log}: row 0 (line 1): not valid JSON Lines (nested too " \
                                                   "deeply)\n", done.stderr[-500:]
    run_dir = tmp_path / "run"
    assert run_mcrl("control", "FrozenLake-v1", "--episodes", 200, "--run-dir", run_dir, "--json")[0] == 0
    for written, expected in (("{oops", "not valid JSON"), ("[1]", "the run's diagnostics must be a JSON object"),
                              ('{"warnings": "abc"}', "'warnings' must be a list of strings")):
        (run_dir / "diagnostics.json").write_text(written)
        status, _, stderr = run_mcrl("control", "--resume", run_dir)
        assert status == 2 and stderr.startswith(f"error: {run_dir / 'diagnostics.json'}: {expected}"), stderr
    (run_dir / "config.json").write_text(deep)
    status, _, stderr = run_mcrl("control", "--resume", run_dir)
    assert status == 2 and "config.json: not valid JSON (nested too deeply" in stderr and stderr.count("\n") == 1


@pytest.mark.parametrize("args, message", [
    (["evaluate", ""], "the argument after 'evaluate' is empty: give a value"),
    (["control", "--resume", ""], "--resume is empty: give it a value"),
    (["simulate", "Blackjack-v1", "--out", ""], "--out is empty: give it a value"),
])
def test_an_empty_argument_is_refused_not_read_as_the_current_folder(args, message):
    """``evaluate ''`` read the folder ``.`` as a log, ``--resume ''`` said ``. is not a run folder``."""
    assert run_mcrl(*args)[::2] == (2, f"error: {message}\n")


@pytest.mark.parametrize("args, message", [
    (["simulate", "Blackjack-v1", "--policy", "uniform", "--behavior", "stick20", "--out", "/nonexistent/x.parquet"],
     "--policy and --behavior are one option, given twice: give it once"),
    (["control", "Blackjack-v1", "--episodes", "10", "--episodes", "20"], "--episodes is given twice: give it once"),
    (["predict", "Blackjack-v1", "--standard-errors", "--no-standard-errors"],
     "--standard-errors and --no-standard-errors are one option, given twice"),
])
def test_an_option_of_one_value_given_twice_is_refused(args, message):
    """click keeps the last value silently: simulate --policy uniform --behavior stick20 logged stick20."""
    status, stdout, stderr = run_mcrl(*args)
    assert status == 2 and stdout == "" and stderr.startswith(f"error: {message}")


def test_control_gives_the_values_within_the_step_limit_where_it_binds():
    status, stdout, _ = run_mcrl("control", "FrozenLake8x8-v1", "--method", "on-policy", "--episodes", 5000, "--json")
    limit = json.loads(stdout)["exact"]["time_limit"]
    assert status == 0 and limit["max_steps"] == 200 and 0.91 < limit["best_start_value"] < 0.92
    assert limit["optimal_policy_start_value"] < 0.05  # the untruncated optimum (1.0) is too slow for the limit
    status, stdout, _ = run_mcrl("control", "Blackjack-v1", "--method", "on-policy", "--episodes", 5000, "--json")
    assert status == 0 and "time_limit" not in json.loads(stdout)["exact"]  # no TimeLimit


@pytest.mark.parametrize("method, whose", [("es", "greedy after an exploring start"),
                                           ("on-policy", "the epsilon-soft policy as it learned"),
                                           ("off-policy", "the behaviour policy, not the learned one")])
def test_the_mean_return_line_says_whose_returns_it_is(method, whose):
    """Off-policy control printed the uniform behaviour's -0.39 as "mean return", two lines above the learned
    policy's -0.04."""
    from conftest import run_mcrl

    status, stdout, stderr = run_mcrl("control", "Blackjack-v1", "--method", method, "--episodes", "20000",
                                      "--no-exact")
    assert status == 0, stderr
    assert f"mean return of the episodes played ({whose}), " in stdout


@pytest.mark.parametrize("args, message", [
    (["control", "Blackjack-v1", "--episodes", "1e6"],
     "error: Invalid value for '--episodes': expected an integer written in full (1000000, not 1e6 or 1.5)"),
    (["control", "Blackjack-v1", "--gamma", "abc"], "error: Invalid value for '--gamma': expected a number"),
    (["evaluate", "x.parquet", "--target", "stick20", "--ci", "boostrap"],
     "error: Invalid value for '--ci': 'boostrap' is not one of 'auto',"),
    (["control", "Blackjack-v1", "--confidence", "95"],
     "error: the confidence level (--confidence, confidence_level) must be in (0, 1), got 95.0; for 95% give 0.95"),
])
def test_usage_errors_speak_plainly(args, message):
    """pydantic's wording leaked through typer ("Value error, ...", "unable to parse string as an integer"), and a
    confidence of 95 did not say to give 0.95."""
    from conftest import run_mcrl

    status, stdout, stderr = run_mcrl(*args)
    assert status == 2 and stdout == "" and stderr.startswith(message) and stderr.count("\n") == 1, stderr


def test_the_program_prints_its_version():
    from mcrl._core.version import __version__

    done = run_cli("--version")
    assert (done.returncode, done.stdout, done.stderr) == (0, f"mcrl {__version__}\n", "")
