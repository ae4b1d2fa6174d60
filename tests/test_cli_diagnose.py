"""``mcrl diagnose RUN_DIR``: a run directory built here by hand (config.json, metrics.parquet, result.npz), the report
recomputed from it, the figures, and one ``error:`` line with exit status 2 for each missing or corrupt file."""

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import mcrl_process
from mcrl.cli import main

ROUNDS, ROUND_SIZE = 12, 500


def write_run_dir(path, *, mean_return=None, n_truncated=None, visits=None, valid_pairs=None, length_histogram=None,
                  config=None):
    """A run directory as ``--run-dir`` writes it; ``mean_return`` defaults to a stationary curve near 0.5."""
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    if mean_return is None:
        mean_return = 0.5 + rng.normal(0.0, 1.0 / math.sqrt(ROUND_SIZE), ROUNDS)
    rounds = len(mean_return)
    pq.write_table(pa.table({
        "episodes": np.arange(1, rounds + 1, dtype=np.int64) * ROUND_SIZE,
        "seconds": np.arange(1, rounds + 1) * 0.5,
        "mean_return": np.asarray(mean_return, float),
        "return_variance": np.ones(rounds),
        "mean_length": np.full(rounds, 4.0),
        "n_truncated": np.zeros(rounds, np.int64) if n_truncated is None else np.asarray(n_truncated, np.int64),
        "epsilon": np.full(rounds, 0.1),
    }), path / "metrics.parquet")
    visits = np.full((6, 2), 40, np.int64) if visits is None else visits
    arrays = {"q": np.zeros(visits.shape), "visits": visits}
    if valid_pairs is not None:
        arrays["valid_pairs"] = valid_pairs
    if length_histogram is not None:
        arrays["length_histogram"] = length_histogram
    np.savez(path / "result.npz", **arrays)
    config = {"command": "control", "env_id": "test-mdp", "method": "on-policy",
              "hyperparameters": {"max_steps": 20}, "seed": 0} if config is None else config
    (path / "config.json").write_text(json.dumps(config))
    return path


def diagnose(capsys, *args) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_request:
        main(["diagnose", *map(str, args)])
    captured = capsys.readouterr()
    return exit_request.value.code, captured.out, captured.err


def diagnose_json(capsys, *args) -> dict:
    status, out, err = diagnose(capsys, *args, "--json")
    assert status == 0, err
    return json.loads(out)


def assert_png(path):
    import matplotlib.image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(path)
    assert image.shape[0] >= 200 and image.shape[1] >= 300 and image[..., :3].var() > 1e-3


def test_a_settled_run_has_no_warnings_and_its_figures(tmp_path, capsys):
    run = write_run_dir(tmp_path / "run", length_histogram=np.bincount([1, 3, 3, 4, 8]))
    document = diagnose_json(capsys, run)
    d = document["diagnostics"]
    assert d["warnings"] == []
    assert d["n_rounds"] == ROUNDS and d["n_episodes"] == ROUNDS * ROUND_SIZE and d["max_steps"] == 20
    curve = pq.read_table(run / "metrics.parquet").column("mean_return").to_numpy()
    assert d["mean_return"] == pytest.approx(curve.mean())
    assert d["mean_return_se"] == pytest.approx(curve.std(ddof=1) / math.sqrt(ROUNDS))
    assert d["lengths"]["quantiles"] == {"50%": 3, "90%": 8, "99%": 8} and d["lengths"]["max"] == 8
    names = sorted(p.rsplit("/", 1)[-1] for p in document["figures"])
    assert names == ["convergence_curve.png", "coverage.png", "episode_lengths.png"]
    for figure in document["figures"]:
        assert figure.startswith(str(run / "figures"))
        assert_png(Path(figure))


def test_a_recorded_control_run_is_diagnosed_with_its_lengths_and_return_variance(tmp_path, capsys):
    from mcrl.envs._registry import make
    from mcrl.runs._learners import mc_on_policy

    run = tmp_path / "run"
    result = mc_on_policy(make("Blackjack-v1"), 40_000, seed=3, n_streams=2, round_size=2000, run_dir=run)
    (run / "figures").mkdir(exist_ok=True)
    (run / "figures" / "learning_curve.png").write_bytes(b"the control command's own figure")
    document = diagnose_json(capsys, run)
    d = document["diagnostics"]
    import mcrl

    assert mcrl.run_diagnostics(str(run)).to_dict() == d  # the Python API's report is the command's
    assert d["lengths"]["max"] == result.max_length and d["lengths"]["n_episodes"] == 40_000
    assert d["lengths"]["mean"] == pytest.approx(result.n_steps / 40_000)
    assert d["return_variance"]["n_snapshots"] == 10 and d["return_variance"]["last_episodes"] == 40_000
    assert d["burn_in_rounds"] == 5 and d["post_burn_in_mean_return_se"] > 0
    names = sorted(p.rsplit("/", 1)[-1] for p in document["figures"])
    assert names == ["convergence_curve.png", "coverage.png", "episode_lengths.png", "return_variance.png"]
    for figure in document["figures"]:
        assert_png(Path(figure))
    assert (run / "figures" / "learning_curve.png").read_bytes() == b"the control command's own figure"
    status, out, _ = diagnose(capsys, run)
    assert status == 0 and "after burn-in: rounds " in out and "return variance" in out


def test_a_nan_mean_return_is_a_warning(tmp_path, capsys):
    run = write_run_dir(tmp_path / "run", mean_return=[0.5] * 5 + [math.nan] + [0.5] * 6)
    d = diagnose_json(capsys, run)["diagnostics"]
    assert d["warnings"][0].startswith("returns: non-finite returns in rounds 5 (1 rounds)")
    assert d["mean_return"] is None and d["coverage"]["n_never"] == 0


def test_a_round_with_a_nan_reward_is_a_warning_with_its_variance_nan_too(tmp_path, capsys):
    # what a run with a NaN reward records: the round's mean and variance both NaN
    run = write_run_dir(tmp_path / "run", mean_return=[0.5] * 5 + [math.nan] + [0.5] * 6)
    table = pq.read_table(run / "metrics.parquet")
    variance = np.ones(table.num_rows)
    variance[5] = math.nan
    pq.write_table(table.set_column(table.schema.get_field_index("return_variance"), "return_variance",
                                    pa.array(variance)), run / "metrics.parquet")
    d = diagnose_json(capsys, run)["diagnostics"]
    assert d["warnings"][0].startswith("returns: non-finite returns in rounds 5 (1 rounds)")


def test_every_threshold_crossed_is_a_warning(tmp_path, capsys):
    visits = np.full((6, 2), 40, np.int64)
    visits[1, 0], visits[2, 1] = 0, 3
    # rounds 0..5 are burn-in; the shift in round 6, the first after it, is what Geweke sees
    shifted = np.r_[np.full(6, 0.5), -1.0, np.full(ROUNDS - 7, 0.5)]
    run = write_run_dir(tmp_path / "run", mean_return=shifted, n_truncated=[0] * (ROUNDS - 1) + [7], visits=visits)
    d = diagnose_json(capsys, run)["diagnostics"]
    assert [w.split(":")[0] for w in d["warnings"]] == ["geweke", "ess", "coverage", "coverage", "step limit"]
    assert d["coverage"]["n_never"] == 1 and d["coverage"]["n_rare"] == 1
    assert d["lengths"]["n_at_limit"] == 7


def test_the_valid_mask_decides_which_pairs_count(tmp_path, capsys):
    visits = np.full((4, 2), 40, np.int64)
    visits[3] = 0
    valid = np.ones((4, 2), bool)
    d = diagnose_json(capsys, write_run_dir(tmp_path / "a", visits=visits))["diagnostics"]
    assert d["coverage"]["n_valid"] == 6 and d["coverage"]["n_never"] == 0
    d = diagnose_json(capsys, write_run_dir(tmp_path / "b", visits=visits, valid_pairs=valid))["diagnostics"]
    assert d["coverage"]["n_valid"] == 8 and d["coverage"]["n_never"] == 2


def test_tables_and_out_folder(tmp_path, capsys):
    visits = np.full((6, 2), 40, np.int64)
    visits[0, 0] = 0
    run = write_run_dir(tmp_path / "run", visits=visits)
    status, out, err = diagnose(capsys, run, "--out", tmp_path / "figs")
    assert status == 0, err
    assert "convergence diagnostics" in out and "1 of 12 valid pairs never tried" in out
    assert (tmp_path / "figs" / "coverage.png").is_file() and not (run / "figures").exists()


def test_a_run_killed_after_one_round_still_diagnoses(tmp_path, capsys):
    run = write_run_dir(tmp_path / "run", mean_return=[0.25])
    d = diagnose_json(capsys, run)["diagnostics"]
    assert d["n_rounds"] == 1 and d["mean_return"] == 0.25
    # one round: no batch means; the standard error comes from the round's own variance (1.0 over 500 episodes)
    assert d["mean_return_se"] == pytest.approx(math.sqrt(1.0 / ROUND_SIZE))
    assert d["post_burn_in_mean_return"] == 0.25 and d["burn_in_rounds"] == 0
    assert d["geweke_z"] is None and d["warnings"] == []


@pytest.mark.parametrize("damage, named", [
    (lambda run: (run / "metrics.parquet").unlink(), "metrics.parquet"),
    (lambda run: (run / "metrics.parquet").write_bytes(b"not parquet"), "metrics.parquet"),
    (lambda run: pq.write_table(pa.table({"episodes": [1, 2]}), run / "metrics.parquet"), "metrics.parquet"),
    (lambda run: (run / "result.npz").unlink(), "result.npz"),
    (lambda run: (run / "result.npz").write_bytes(b"PK\x03\x04broken"), "result.npz"),
    (lambda run: np.savez(run / "result.npz", visits=np.array([{"a": 1}], dtype=object)), "result.npz"),
    (lambda run: np.savez(run / "result.npz", q=np.zeros(3)), "result.npz"),
    (lambda run: (run / "config.json").write_text("{not json"), "config.json"),
])
def test_missing_or_corrupt_files_are_one_error_line(tmp_path, capsys, damage, named):
    run = write_run_dir(tmp_path / "run")
    damage(run)
    status, out, err = diagnose(capsys, run)
    assert status == 2 and out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and named in err


def test_the_command_line_program(tmp_path):
    run = write_run_dir(tmp_path / "run")
    done = mcrl_process("diagnose", run, "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["diagnostics"]["n_rounds"] == ROUNDS
    done = mcrl_process("diagnose", tmp_path / "nothing")
    assert done.returncode == 2 and done.stderr == f"error: {tmp_path / 'nothing'}: not a run directory\n"


def test_return_variance_may_be_missing_only_for_rounds_of_one_episode(tmp_path, capsys):
    run = tmp_path / "run"
    pq.write_table(pa.table({"episodes": [1, 2, 502], "mean_return": [0.0, 1.0, 0.5],
                             "return_variance": [None, None, 1.0]}), write_run_dir(run) / "metrics.parquet")
    d = diagnose_json(capsys, run)["diagnostics"]
    assert d["n_episodes"] == 502 and d["lengths"] is None
    pq.write_table(pa.table({"episodes": [1, 501], "mean_return": [0.0, 0.5], "return_variance": [1.0, None]}),
                   run / "metrics.parquet")
    status, _, err = diagnose(capsys, run)
    assert status == 2 and err == f"error: {run / 'metrics.parquet'}: column 'return_variance', row 1: value nan is " \
                                  "not a finite number >= 0 (NaN only for a round of one episode or of a NaN mean " \
                                  "return)\n"


def test_coverage_grid_of_a_hand_made_table():
    from mcrl.plots._convergence import coverage_grid

    logged, never, valid = coverage_grid(np.array([[0, 5], [12, 0], [0, 0]]))
    assert logged.shape == never.shape == valid.shape == (2, 3)  # actions x states
    np.testing.assert_array_equal(never, [[True, False, False], [False, True, False]])
    np.testing.assert_array_equal(valid, [[True, True, False], [True, True, False]])
    assert logged[1, 0] == pytest.approx(math.log10(5)) and logged[0, 1] == pytest.approx(math.log10(12))
    assert np.isnan(logged[0, 0]) and np.isnan(logged[:, 2]).all()


def test_coverage_grid_of_many_states_shows_each_blocks_fewest_visits():
    from mcrl.plots._convergence import MAX_HEATMAP_STATES, coverage_grid

    n = 2 * MAX_HEATMAP_STATES + 1  # blocks of 3 states
    visits = np.full((n, 1), 100, np.int64)
    visits[4, 0] = 7
    visits[9, 0] = 0
    logged, never, valid = coverage_grid(visits, np.ones((n, 1), bool))
    assert logged.shape == (1, -(-n // 3))
    assert logged[0, 1] == pytest.approx(math.log10(7)) and never[0, 3] and never.sum() == 1 and valid.all()


def test_learning_curve_bands():
    from matplotlib.figure import Figure

    from mcrl.diagnostics._convergence import convergence_report
    from mcrl.plots._convergence import plot_curve_with_bands

    episodes, returns, variances = [100, 200, 300, 400], [0.0, 1.0, 0.5, 0.5], [4.0, 4.0, 1.0, 1.0]
    report = convergence_report(returns, curve_episodes=episodes, return_variance=variances)
    ax = Figure().add_subplot(1, 1, 1)
    plot_curve_with_bands(ax, episodes, returns, report, variances)
    band = next(c for c in ax.collections if c.get_gid() == "round-band")
    top = band.get_paths()[0].vertices[:, 1].max()
    assert top == pytest.approx(1.0 + 1.959963984540054 * math.sqrt(4.0 / 100))
    span = next(p for p in ax.patches if p.get_gid() == "batch-means-band")  # y in data coordinates
    se = math.sqrt(sum(100 * (y - 0.5) ** 2 for y in returns) / (3 * 400))
    t_3 = 3.182446  # Student t, 4 rounds' batch means
    assert span.get_y() == pytest.approx(0.5 - t_3 * se)
    assert span.get_y() + span.get_height() == pytest.approx(0.5 + t_3 * se)


def test_a_one_round_curve_names_its_band_for_what_it_is():
    """One round has no batch means: its band is the interval of that round's episodes ("1 rounds" before)."""
    from matplotlib.figure import Figure

    from mcrl.diagnostics._convergence import convergence_report
    from mcrl.plots._convergence import plot_curve_with_bands

    report = convergence_report([0.5], curve_episodes=[100], return_variance=[4.0])
    ax = Figure().add_subplot(1, 1, 1)
    plot_curve_with_bands(ax, [100], [0.5], report, [4.0])
    assert ax.get_title().startswith("learning curve (1 round,")
    labels = ax.get_legend_handles_labels()[1]
    assert not any("batch-means" in label for label in labels), labels


def test_the_return_variance_legend_names_states_as_the_recorded_environment_does():
    from mcrl.envs._registry import make
    from mcrl.plots._convergence import return_variance_figure
    from mcrl.runs._diagnose import recorded_observation

    observation = recorded_observation({"env_id": "Blackjack-v1", "env_options": {}})
    assert observation(make("Blackjack-v1").state_space.index((13, 2, 1))) == (13, 2, 1)
    assert recorded_observation({"env_id": "test-mdp"}) is None  # unknown here: flat indices instead
    moments = np.zeros((2, 3, 2, 3))
    moments[:, 2, 1] = [[4.0, 2.0, 3.0], [8.0, 4.0, 6.0]]  # the most visited pair: state 2, action 1
    labels = [line.get_label() for line in
              return_variance_figure(moments, np.array([10, 20]), observation=lambda s: ("cell", s)).axes[0].lines]
    assert labels[0] == "state ('cell', 2), action 1"
    assert return_variance_figure(moments, np.array([10, 20])).axes[0].lines[0].get_label() == "state 2, action 1"


@pytest.fixture
def control_run(tmp_path) -> Path:
    """A small recorded Blackjack run (8 rounds), as ``mcrl control --run-dir`` writes it."""
    from mcrl.envs._registry import make
    from mcrl.runs._learners import mc_on_policy

    mc_on_policy(make("Blackjack-v1"), 8000, seed=3, n_streams=2, round_size=500, threads=1, run_dir=tmp_path / "r")
    return tmp_path / "r"


def rewrite_result(run: Path, change) -> None:
    with np.load(run / "result.npz") as npz:
        arrays = dict(npz)
    change(arrays)
    np.savez(run / "result.npz", **arrays)


def rewrite_metrics(run: Path, name: str, values) -> None:
    table = pq.read_table(run / "metrics.parquet")
    pq.write_table(table.set_column(table.column_names.index(name), name, pa.array(values)), run / "metrics.parquet")


def nan_q(arrays):
    arrays["q"][:] = np.nan


def variance_of_round_2_negative(run):
    variances = pq.read_table(run / "metrics.parquet").column("return_variance").to_numpy().copy()
    variances[2] = -1.0
    rewrite_metrics(run, "return_variance", variances)


RECORD_DAMAGES = {
    "no config.json": (lambda run: (run / "config.json").unlink(), "r: no config.json; diagnose reads the folder "
                       "of a control run written by mcrl control --run-dir"),
    "a config field of the wrong type": (
        lambda run: (run / "config.json").write_text(
            json.dumps({**json.loads((run / "config.json").read_text()), "seed": "zero"})),
        "r/config.json: field 'seed' must be an integer >= 0, got \"zero\""),
    "no q": (lambda run: rewrite_result(run, lambda a: a.pop("q")), "r/result.npz: no array 'q'"),
    "q of the wrong shape": (lambda run: rewrite_result(run, lambda a: a.update(q=a["q"][:5])),
                             "r/result.npz: 'q' must be floats of shape [704, 2] like 'visits', got float64 (5, 2)"),
    "tables of another env's shape": (
        lambda run: rewrite_result(run, lambda a: [a.update({k: a[k][:5]}) for k in ("q", "visits")]),
        "r/result.npz: 'visits' must be counts >= 0 of shape [704, 2] (the recorded environment's), got int64 (5, 2)"),
    "q all NaN": (lambda run: rewrite_result(run, nan_q), "r/result.npz: 'q' is NaN everywhere"),
    "q of strings": (lambda run: rewrite_result(run, lambda a: a.update(q=a["q"].astype(str))),
                     "r/result.npz: 'q' must be floats of shape [704, 2] like 'visits', got <U32 (704, 2)"),
    "metrics without rows": (lambda run: pq.write_table(pq.read_table(run / "metrics.parquet").slice(0, 0),
                                                        run / "metrics.parquet"),
                             "r/metrics.parquet: no rows (a run writes one row per round)"),
    "mean_return of strings": (lambda run: rewrite_metrics(run, "mean_return", ["0.5"] * 8),
                               "r/metrics.parquet: column 'mean_return' holds string values, not numbers"),
    "mean_return all NaN": (lambda run: rewrite_metrics(run, "mean_return", [math.nan] * 8),
                            "r/metrics.parquet: column 'mean_return' has no finite value (every one of its 8 rows is "
                            "nan)"),
    "a negative return variance": (
        variance_of_round_2_negative,
        "r/metrics.parquet: column 'return_variance', row 2 (round 2): value -1.0 is not a finite number >= 0"),
    "a figure's name taken by a folder": (
        lambda run: (run / "figures" / "convergence_curve.png").mkdir(parents=True),
        "r/figures/convergence_curve.png: a folder where diagnose writes a figure"),
    # each of these was diagnosed without a word (a cut share of 500000000%, a report mixing two runs' counts)
    "more episodes cut than played": (
        lambda run: rewrite_metrics(run, "n_truncated", pa.array([10 ** 12] + [0] * 7, pa.int64())),
        "r/metrics.parquet: column 'n_truncated', row 0 (round 0): 1e+12 episodes cut at the step limit in a round "
        "of 1000"),
    "metrics of another length of run": (
        lambda run: rewrite_metrics(run, "episodes", pa.array([2000 * (k + 1) for k in range(8)], pa.int64())),
        "r/metrics.parquet: its rounds end at 16,000 episodes, config.json beside it records n_episodes 8,000"),
    "a histogram of another run": (
        lambda run: rewrite_result(run, lambda a: a.update(length_histogram=a["length_histogram"] * 2)),
        "r/result.npz: its length_histogram counts 16,000 episodes, metrics.parquet beside it 8,000"),
    "NaN moments": (lambda run: rewrite_result(run, lambda a: a["pair_return_moments"].__setitem__((0, 0, 0, 1),
                                                                                                   np.nan)),
                    "r/result.npz: 'pair_return_moments' must be finite"),
    "an unfinished run": (lambda run: [(run / name).unlink() for name in ("metrics.parquet", "result.npz")],
                          "r: an unfinished control run (no metrics.parquet and result.npz: they are written when it "
                          "ends); diagnose needs a run that ended: finish it with mcrl control --resume"),
}


@pytest.mark.parametrize("damage", RECORD_DAMAGES)
def test_diagnose_checks_what_it_reads(control_run, capsys, damage):
    change, message = RECORD_DAMAGES[damage]
    change(control_run)
    status, out, err = diagnose(capsys, control_run)
    assert status == 2 and out == ""
    assert err.startswith(f"error: {control_run.parent / message}") and err.count("\n") == 1, err


def test_diagnose_of_a_prediction_run_says_what_it_needs(tmp_path, capsys):
    run = tmp_path / "p"  # as mcrl predict --run-dir writes it: config.json, result.npz, no rounds
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "mcrl-prediction-run", "env_id": "Blackjack-v1"}))
    np.savez(run / "result.npz", values=np.zeros(704), visits=np.ones(704, np.int64))
    status, out, err = diagnose(capsys, run)
    assert status == 2 and out == "" and err.count("\n") == 1
    assert err.startswith(f"error: {run}: the record of a prediction run (mcrl predict --run-dir), which has no "
                          "rounds; diagnose needs a control run's folder (mcrl control --run-dir)")
