"""Checkpoints of control runs: a run killed with SIGKILL and resumed ends with the same Q, bit for bit; corrupted
or mismatched checkpoints are refused, never loaded; a failed write leaves nothing behind."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl.control._schedules import EpsilonSchedule
from mcrl.envs._registry import make
from mcrl.runs._checkpoints import checkpoints, load_checkpoint, read_manifest, save_checkpoint
from mcrl.runs._learners import learn, mc_exploring_starts, mc_off_policy, mc_on_policy
from mcrl.runs._records import new_run_folder, plan_resume, read_recorded_config, resume_control, run_lock

MCRL = [sys.executable, "-m", "mcrl"]


class Killed(Exception):
    """Raised from a round hook to stop a run mid-way, as a crash would (nothing after it runs)."""


def kill_after(n_rounds: int):
    def on_round(metrics, state):
        if metrics.round + 1 == n_rounds:
            raise Killed
    return on_round


def mcrl(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*MCRL, *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def assert_same_run(a, b) -> None:
    np.testing.assert_array_equal(a.q, b.q)  # NaN where never updated, in both
    np.testing.assert_array_equal(a.visits, b.visits)
    np.testing.assert_array_equal(a.curve_episodes, b.curve_episodes)
    np.testing.assert_array_equal(a.curve_return, b.curve_return)
    np.testing.assert_array_equal(a.curve_return_variance, b.curve_return_variance)
    np.testing.assert_array_equal(a.length_histogram, b.length_histogram)
    np.testing.assert_array_equal(a.pair_return_moments, b.pair_return_moments)
    np.testing.assert_array_equal(a.checkpoint_episodes, b.checkpoint_episodes)
    np.testing.assert_array_equal(a.q_standard_error, b.q_standard_error)
    assert a.max_length == b.max_length
    assert (a.n_episodes, a.n_steps, a.n_truncated) == (b.n_episodes, b.n_steps, b.n_truncated)


# ------------------------------------------------------------------------------------------------ THE test


def test_sigkill_then_resume_ends_with_the_q_of_an_uninterrupted_run(tmp_path):
    run_dir = tmp_path / "run"
    episodes, every = 8_000_000, 500_000  # 16 rounds of 8 x 62,500: a checkpoint after every round
    env = {"MCRL_THREADS": "1"}  # slower, so the kill lands mid-run; the result does not depend on threads
    process = subprocess.Popen([*MCRL, "control", "Blackjack-v1", "--episodes", str(episodes), "--seed", "11",
                                "--run-dir", str(run_dir), "--checkpoint-every", str(every), "--no-exact", "--json"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, **env})
    deadline = time.monotonic() + 240
    while not list(run_dir.glob("checkpoint-*.json")):
        assert process.poll() is None, process.stderr.read().decode()
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.005)
    os.kill(process.pid, signal.SIGKILL)
    assert process.wait(timeout=60) == -signal.SIGKILL
    assert not (run_dir / "result.npz").exists()  # it died mid-run
    done = read_manifest(checkpoints(run_dir)[-1])["body"]["n_episodes_done"]
    assert 0 < done < episodes

    resumed = mcrl("control", "--resume", str(run_dir), "--no-exact", "--json")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["n_episodes"] == episodes
    with np.load(run_dir / "result.npz", allow_pickle=False) as record:
        recorded = {name: record[name] for name in record.files}
    uninterrupted = mc_exploring_starts(make("Blackjack-v1"), episodes, seed=11, threads=2)
    np.testing.assert_array_equal(recorded["q"], uninterrupted.q)
    # the episode lengths and the per-pair moments over time went through the checkpoint too
    np.testing.assert_array_equal(recorded["length_histogram"], uninterrupted.length_histogram)
    assert recorded["max_length"] == uninterrupted.max_length
    np.testing.assert_array_equal(recorded["pair_return_moments"], uninterrupted.pair_return_moments)
    np.testing.assert_array_equal(recorded["checkpoint_episodes"], uninterrupted.checkpoint_episodes)
    assert read_recorded_config(run_dir)["resumed"][0]["from_episodes"] == done


# ------------------------------------------------------------------------------------------------ resuming


@pytest.mark.parametrize("learner", [mc_exploring_starts, mc_on_policy, mc_off_policy])
@pytest.mark.parametrize("threads", [1, 2])
def test_resume_after_a_crash_repeats_the_run(corridor_env, tmp_path, learner, threads):
    options = dict(seed=5, n_streams=3, round_size=40, threads=threads)
    uninterrupted = learner(corridor_env, 3000, **options)
    with pytest.raises(Killed):
        learn_with_hook(learner, corridor_env, 3000, tmp_path / "run", kill_after(7), checkpoint_every=300, **options)
    # rounds of 3 x 40 episodes: checkpoints after 360 and 600 episodes; killed after 840, so 2 rounds are replayed
    assert [read_manifest(p)["body"]["n_episodes_done"] for p in checkpoints(tmp_path / "run")] == [360, 600]
    resumed = resume_from_tabular(tmp_path / "run", corridor_env, threads)
    assert_same_run(resumed, uninterrupted)


def learn_with_hook(learner, env, n, run_dir, hook, **options):
    method = {mc_exploring_starts: "es", mc_on_policy: "on-policy", mc_off_policy: "off-policy"}[learner]
    schedule = EpsilonSchedule("constant", 0.0) if method == "es" else EpsilonSchedule()
    return learn(env, method, n, schedule=schedule, gamma=1.0, max_steps=None, backend="auto", on_round=hook,
                 run_dir=run_dir, **options)


def resume_from_tabular(run_dir: Path, env, threads: int):
    """resume_control for a test env that the registry cannot make: the plan with the env swapped in."""
    from mcrl.runs._records import run_resume

    plan = plan_resume_with_env(run_dir, env)
    return run_resume(plan, threads=threads)


def plan_resume_with_env(run_dir: Path, env, n_episodes=None):
    import mcrl.envs._registry as registry

    original = registry.make
    registry.make = lambda env_id, backend="auto", **options: env
    try:
        return plan_resume(run_dir, n_episodes)
    finally:
        registry.make = original


def test_resume_without_a_checkpoint_starts_over(corridor_env, tmp_path):
    options = dict(seed=2, n_streams=2, round_size=50, threads=1)
    uninterrupted = mc_on_policy(corridor_env, 1000, **options)
    with pytest.raises(Killed):
        learn_with_hook(mc_on_policy, corridor_env, 1000, tmp_path / "run", kill_after(3), **options)
    assert checkpoints(tmp_path / "run") == []
    assert_same_run(resume_from_tabular(tmp_path / "run", corridor_env, 1), uninterrupted)


def test_resume_of_an_ended_run_changes_nothing(tmp_path):
    env = make("Blackjack-v1")
    run_dir = tmp_path / "run"
    ended = mc_on_policy(env, 50_000, seed=3, run_dir=run_dir, checkpoint_every=20_000)
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in run_dir.iterdir() if p.is_file()}
    again = resume_control(run_dir)
    assert_same_run(again, ended)
    assert again.seconds == ended.seconds
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in run_dir.iterdir() if p.is_file()} == before


def test_extending_a_run_equals_the_longer_run(tmp_path):
    env = make("Blackjack-v1")
    options = dict(seed=8, n_streams=2, round_size=4096)
    mc_exploring_starts(env, 8 * 8192, run_dir=tmp_path / "run", **options)  # 8 full rounds
    extended = resume_control(tmp_path / "run", n_episodes=12 * 8192)
    assert_same_run(extended, mc_exploring_starts(env, 12 * 8192, **options))
    assert read_recorded_config(tmp_path / "run")["n_episodes"] == 12 * 8192


def test_an_extension_killed_while_finishing_leaves_no_result_of_the_shorter_run(tmp_path, monkeypatch):
    """An extension killed between metrics.parquet and result.npz kept the shorter run's result.npz (and
    diagnostics.json): resuming returned the longer run but left the old tables on disk, and ``diagnose`` mixed
    them. The ended run's final files go when the extension starts and are written again when it ends."""
    import mcrl.runs._records as records

    env, options = make("Blackjack-v1"), dict(seed=8, n_streams=2, round_size=4096)
    run_dir = tmp_path / "run"
    mc_exploring_starts(env, 4 * 8192, run_dir=run_dir, **options)
    original = records.write_final_files

    def killed(*args):
        raise Killed

    monkeypatch.setattr(records, "write_final_files", killed)
    with pytest.raises(Killed):
        resume_control(run_dir, n_episodes=8 * 8192)
    assert not (run_dir / "result.npz").exists() and not (run_dir / "diagnostics.json").exists()
    monkeypatch.setattr(records, "write_final_files", original)
    resumed = resume_control(run_dir)
    longer = mc_exploring_starts(env, 8 * 8192, **options)
    assert_same_run(resumed, longer)
    with np.load(run_dir / "result.npz", allow_pickle=False) as record:
        np.testing.assert_array_equal(record["visits"], longer.visits)
    assert (run_dir / "diagnostics.json").is_file()


def test_a_run_killed_before_its_diagnostics_writes_them_when_resumed(tmp_path):
    """Killed after result.npz, before diagnostics.json: resuming found result.npz and never wrote the
    diagnostics (their warnings were lost)."""
    env = make("Blackjack-v1")
    run_dir = tmp_path / "run"
    mc_exploring_starts(env, 2 * 8192, seed=8, n_streams=2, round_size=4096, run_dir=run_dir)
    expected = (run_dir / "diagnostics.json").read_bytes()
    (run_dir / "diagnostics.json").unlink()
    resume_control(run_dir)
    assert (run_dir / "diagnostics.json").read_bytes() == expected


def test_figures_of_a_record_are_replaced_whole(tmp_path, monkeypatch):
    """Killed while drawing, a record kept a truncated learning_curve.png and no blackjack_policy.png, and the
    resume took them for its figures. Figures are drawn into a draft folder that replaces the old one."""
    import mcrl.plots._results as results
    from mcrl.runs._records import write_run_figures

    env = make("Blackjack-v1")
    run_dir = tmp_path / "run"
    result = mc_exploring_starts(env, 8192, seed=8, n_streams=2, round_size=4096, run_dir=run_dir)
    first = write_run_figures(run_dir, env, result)
    before = {p.name: p.read_bytes() for p in first}
    assert sorted(before) == ["blackjack_policy.png", "learning_curve.png"]
    original = results.save_figure
    calls = []

    def dies_on_the_second(fig, path):
        calls.append(path)
        if len(calls) == 2:
            raise Killed
        return original(fig, path)

    monkeypatch.setattr(results, "save_figure", dies_on_the_second)
    longer = mc_exploring_starts(env, 4 * 8192, seed=8, n_streams=2, round_size=4096)  # other figures
    with pytest.raises(Killed):
        write_run_figures(run_dir, env, longer)
    assert {p.name: p.read_bytes() for p in (run_dir / "figures").iterdir()} == before
    assert sorted(p.name for p in run_dir.iterdir() if "figures" in p.name) == ["figures"]


def test_extending_a_run_whose_last_round_was_partial_is_refused(tmp_path):
    env = make("Blackjack-v1")
    mc_exploring_starts(env, 10_000, seed=8, n_streams=2, round_size=4096, run_dir=tmp_path / "run")
    with pytest.raises(McrlInputError, match="cannot extend .* deterministically: its last round held 1,808"):
        plan_resume(tmp_path / "run", 20_000)
    with pytest.raises(McrlInputError, match="extended, not shortened"):
        plan_resume(tmp_path / "run", 5_000)


# ------------------------------------------------------------------------------------------------ refusals


@pytest.fixture
def ended_run(tmp_path) -> Path:
    mc_on_policy(make("Blackjack-v1"), 30_000, seed=1, n_streams=2, round_size=2500, run_dir=tmp_path / "run",
                 checkpoint_every=10_000)
    return tmp_path / "run"


def newest(run_dir: Path) -> tuple[Path, Path]:
    manifest = checkpoints(run_dir)[-1]
    return manifest, manifest.with_suffix(".npz")


def flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


def rewrite_manifest(path: Path, change) -> None:
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


CORRUPTIONS = {
    "flipped bit in the arrays": (lambda m, a: flip_byte(a, len(a.read_bytes()) // 2), "SHA-256 mismatch"),
    "truncated arrays": (lambda m, a: a.write_bytes(a.read_bytes()[:100]), "corrupted or truncated"),
    "missing arrays": (lambda m, a: a.unlink(), "cannot read its arrays"),
    "truncated manifest": (lambda m, a: m.write_bytes(m.read_bytes()[:40]), "not valid JSON"),
    "edited body": (lambda m, a: rewrite_manifest(m, lambda d: d["body"].update(n_steps=1)),
                    "SHA-256 mismatch of its body"),
    "another format version": (lambda m, a: rewrite_manifest(m, lambda d: d.update(version=1)),
                               "format version 1 .* reads version 2"),
    "not a checkpoint": (lambda m, a: m.write_text('{"format": "something else"}'), "not an mcrl control checkpoint"),
    "a key twice": (lambda m, a: m.write_text(m.read_text().rstrip()[:-1] + ', "version": 2}'), "appears twice"),
}


@pytest.mark.parametrize("corruption", CORRUPTIONS)
def test_a_corrupted_checkpoint_is_refused(ended_run, corruption):
    damage, message = CORRUPTIONS[corruption]
    manifest, arrays = newest(ended_run)
    damage(manifest, arrays)
    with pytest.raises(McrlInputError, match=message) as refused:
        plan_resume(ended_run)
    assert str(manifest.name) in str(refused.value) or str(arrays.name) in str(refused.value)


def test_the_cli_refuses_a_corrupted_checkpoint_with_one_line(ended_run):
    manifest, arrays = newest(ended_run)
    flip_byte(arrays, 200)
    refused = mcrl("control", "--resume", str(ended_run))
    assert refused.returncode == 2
    assert refused.stdout == ""
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: checkpoint ") and arrays.name in lines[0]
    assert "SHA-256 mismatch" in lines[0]


@pytest.mark.parametrize("key, value", [("seed", 2), ("env_id", "FrozenLake-v1"), ("method", "off-policy"),
                                        ("round_size", 999)])
def test_a_checkpoint_of_another_run_is_refused(ended_run, key, value):
    config = json.loads((ended_run / "config.json").read_text())
    config[key] = value
    if key == "env_id":
        config["env_options"] = {}
    (ended_run / "config.json").write_text(json.dumps(config))
    manifest, _ = newest(ended_run)
    with pytest.raises(McrlInputError, match=f"{manifest.name} is of another run: {key} "):
        plan_resume(ended_run)


def test_a_checkpoint_copied_from_another_run_is_refused(ended_run, tmp_path):
    mc_on_policy(make("Blackjack-v1"), 40_000, seed=9, n_streams=2, round_size=2500, run_dir=tmp_path / "other")
    manifest, arrays = newest(tmp_path / "other")
    (ended_run / manifest.name).write_bytes(manifest.read_bytes())  # newer than the run's own checkpoints
    (ended_run / arrays.name).write_bytes(arrays.read_bytes())
    with pytest.raises(McrlInputError, match=f"{manifest.name} is of another run: seed 9, but the run records 1"):
        plan_resume(ended_run)


def test_arrays_of_another_shape_are_refused(ended_run):
    manifest, _ = newest(ended_run)
    recorded = read_recorded_config(ended_run)
    with pytest.raises(McrlInputError, match="num has shape"):
        load_checkpoint(manifest, recorded, (5, 2))


@pytest.mark.parametrize("name, forged", [("num", np.nan), ("den", -1.0), ("visits", -3)])
def test_arrays_no_run_makes_are_refused_even_with_their_checksums(ended_run, name, forged):
    """A checkpoint whose arrays were edited and checksummed again (NaN sums, negative visits) resumed and played
    on; the arrays' own checks refuse it (``read_arrays``, which load_checkpoint calls after the checksums)."""
    import io

    from mcrl.runs._checkpoints import read_arrays

    _, arrays_path = newest(ended_run)
    with np.load(arrays_path, allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    shape = arrays["num"].shape
    assert read_arrays(arrays_path, arrays_path.read_bytes(), shape)["num"].shape == shape  # as written: loaded
    arrays[name] = arrays[name].copy()
    arrays[name].flat[0] = forged
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with pytest.raises(McrlInputError, match=f"{name} holds values no run makes"):
        read_arrays(arrays_path, buffer.getvalue(), shape)


@pytest.mark.parametrize("field, forged, message", [
    ("generator_states", lambda s: s.generator_states[:1], "1 generator state entries for the run's 2 streams"),
    ("generator_states", lambda s: [[{"state": 0}, p[1]] for p in s.generator_states], "PCG64 does not take"),
    ("snapshot_stride", lambda s: 0, "snapshot_stride 0"),
    ("n_steps", lambda s: -5, "n_steps -5"),
    ("n_truncated", lambda s: s.n_episodes_done + 1, "truncated"),
    ("curve_return", lambda s: s.curve_return[:-1], "a learning curve of"),
    ("length_histogram", lambda s: s.length_histogram[:3], "a length histogram of 3 bins"),
])
def test_a_body_no_run_makes_is_refused_even_with_its_checksum(ended_run, field, forged, message):
    """Checkpoints edited with their checksums recomputed: two generator states for four streams, a garbage state
    or a stride of 0 crashed with zip's ValueError, TypeError or ZeroDivisionError (after a round was played); a
    shorter curve was used and pruned the good checkpoints; -5 steps were reported as a result."""
    import dataclasses

    from mcrl.runs._checkpoints import state_problem

    manifest, _ = newest(ended_run)
    recorded = read_recorded_config(ended_run)
    state = load_checkpoint(manifest, recorded, (704, 2))
    assert state_problem(state, 2, recorded["max_steps"]) is None
    problem = state_problem(dataclasses.replace(state, **{field: forged(state)}), 2, recorded["max_steps"])
    assert problem is not None and message in problem


def test_resume_refuses_a_forged_body_naming_the_checkpoint(ended_run):
    from mcrl.runs._checkpoints import canonical_json, sha256

    manifest_path, _ = newest(ended_run)
    manifest = json.loads(manifest_path.read_text())
    manifest["body"]["n_steps"] = -5
    manifest["body_sha256"] = sha256(canonical_json(manifest["body"]))
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(McrlInputError, match=f"checkpoint {manifest_path}: n_steps -5, which no run makes"):
        resume_control(ended_run)


@pytest.mark.parametrize("args, message", [
    (["--seed", "5"], "--seed 5 contradicts the run's recorded 1"),
    (["--method", "es"], "--method es contradicts"),
    (["--epsilon", "0.3"], "--epsilon 0.3 contradicts the run's recorded 0.1"),
    (["--env-option", "sab=false"], "--env-option"),
    (["FrozenLake-v1"], "ENV FrozenLake-v1 contradicts the run's recorded Blackjack-v1"),
    (["--seeds", "3"], "record one run"),
    (["--episodes", "1000"], "extended, not shortened"),
])
def test_the_cli_refuses_options_that_contradict_the_record(ended_run, capsys, args, message):
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(ended_run), *args)
    assert status == 2 and stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], stderr


def test_the_cli_accepts_options_that_agree_with_the_record(ended_run, capsys):
    """``--env-option sab=true`` is the recorded value (the record fills in the defaults: it was refused as
    "contradicting" {'natural': False, 'sab': True}); ``--confidence`` changes only the printed interval."""
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(ended_run), "--seed", "1",
                                             "--method", "on-policy", "--env-option", "sab=true",
                                             "--confidence", "0.9", "--no-exact", "--json")
    assert status == 0, stderr
    assert json.loads(stdout)["n_episodes"] == 30_000


def mcrl_in_process(capsys, *args: str) -> tuple[int, str, str]:
    """``(exit status, stdout, stderr)`` of ``mcrl ARGS`` run by :func:`mcrl.cli.main` in this process."""
    from mcrl.cli import main

    with pytest.raises(SystemExit) as exit_request:
        main(list(args))
    captured = capsys.readouterr()
    return exit_request.value.code, captured.out, captured.err


# ------------------------------------------------------------------------------------------------ atomic writes


class DiskFull(OSError):
    pass


@pytest.mark.parametrize("failing", ["arrays", "manifest"])
def test_a_failed_write_leaves_no_partial_file(ended_run, monkeypatch, failing):
    import mcrl._core.files as module

    files_before = sorted(p.name for p in ended_run.iterdir())
    manifest, _ = newest(ended_run)
    state = load_checkpoint(manifest, read_recorded_config(ended_run), (704, 2))
    state.n_episodes_done += 1  # a new name, so the write would add files
    original = module.write_atomically

    def write_then_fail(path, write):
        if (failing == "arrays") == path.name.endswith(".npz"):
            def half_then_raise(f):
                f.write(b"PK\x03\x04 half a zip file")
                raise DiskFull("no space left on device")
            return original(path, half_then_raise)
        return original(path, write)

    monkeypatch.setattr(module, "write_atomically", write_then_fail)
    plan = plan_resume(ended_run)
    with pytest.raises(DiskFull):
        save_checkpoint(ended_run, state, plan.config)
    assert sorted(p.name for p in ended_run.iterdir()) == files_before
    plan_resume(ended_run)  # the previous checkpoints are intact


def test_only_the_last_two_checkpoints_are_kept(ended_run):
    names = [p.name for p in checkpoints(ended_run)]
    assert names == ["checkpoint-000000000020000.json", "checkpoint-000000000030000.json"]
    assert all((ended_run / n).with_suffix(".npz").exists() for n in names)


def test_checkpoints_need_a_run_dir_and_the_compiled_backend(corridor_env, tmp_path):
    with pytest.raises(McrlInputError, match="checkpoint_every and tensorboard need run_dir"):
        mc_on_policy(corridor_env, 100, checkpoint_every=10)
    with pytest.raises(McrlInputError, match="checkpoints need the compiled backend"):
        mc_on_policy(make("FrozenLake-v1"), 100, backend="gymnasium", run_dir=tmp_path / "g", checkpoint_every=10)


def test_leftovers_of_a_killed_write_are_removed_on_resume(ended_run):
    manifest, arrays = newest(ended_run)
    (ended_run / f"{manifest.name}.tmp-12345").write_bytes(b'{"format": "mcrl-contr')  # killed mid-write
    (ended_run / "checkpoint-000000000040000.npz").write_bytes(arrays.read_bytes())  # killed before its manifest
    plan = plan_resume(ended_run)
    assert plan.checkpoint == manifest and plan.finished
    assert sorted(p.name for p in ended_run.glob("checkpoint-*")) == [
        "checkpoint-000000000020000.json", "checkpoint-000000000020000.npz",
        "checkpoint-000000000030000.json", "checkpoint-000000000030000.npz"]


# ------------------------------------------------------------------------------------------------ damaged records


@pytest.mark.parametrize("field, value, message", [
    ("seed", "zero", "field 'seed' must be an integer >= 0, got \"zero\""),
    ("n_episodes", 2.5, "field 'n_episodes' must be an integer in [1, 1e+15], got 2.5"),
    ("n_episodes", 10 ** 15 + 1, "field 'n_episodes' must be an integer in [1, 1e+15], got 1000000000000001"),
    ("gamma", "one", "field 'gamma' must be a number in [0, 1], got \"one\""),
    ("env_options", [], "field 'env_options' must be a JSON object, got []"),
    ("schedule", {"kind": "constant"}, "field 'schedule' must be an object with kind, epsilon, scale and floor"),
    ("round_size", True, "field 'round_size' must be an integer >= 1, got true"),
    ("checkpoint_every", "often", "field 'checkpoint_every' must be null or an integer >= 1, got \"often\""),
    ("threads", 1.5, "field 'threads' must be an integer >= 1, got 1.5"),
])
def test_a_config_field_of_the_wrong_type_is_one_error_line(ended_run, capsys, field, value, message):
    config = json.loads((ended_run / "config.json").read_text())
    config[field] = value
    (ended_run / "config.json").write_text(json.dumps(config))
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(ended_run))
    assert status == 2 and stdout == ""
    assert stderr.startswith(f"error: {ended_run / 'config.json'}: {message}") and stderr.count("\n") == 1, stderr


@pytest.fixture
def interrupted_run(tmp_path) -> Path:
    """A run killed after 6 of its 12 rounds, a checkpoint after each round: metrics in 6 parts, one per round."""
    with pytest.raises(Killed):
        learn_with_hook(mc_on_policy, make("Blackjack-v1"), 24_000, tmp_path / "run", kill_after(6), seed=1,
                        n_streams=2, round_size=1000, checkpoint_every=2000, threads=1)
    assert len(list((tmp_path / "run" / "metrics").glob("*.parquet"))) == 6
    return tmp_path / "run"


def make_folder(path: Path) -> None:
    if path.exists():
        path.unlink()
    path.mkdir(parents=True)
    (path / "inside").write_text("x")


DAMAGES = {
    "garbage part": (lambda run: (run / "metrics" / "rounds-0000002-0000002.parquet").write_bytes(b"garbage"),
                     "metrics/rounds-0000002-0000002.parquet: cannot read the run's metrics"),
    "truncated part": (lambda run: (run / "metrics" / "rounds-0000002-0000002.parquet").write_bytes(
        (run / "metrics" / "rounds-0000002-0000002.parquet").read_bytes()[:200]),
        "metrics/rounds-0000002-0000002.parquet: cannot read the run's metrics"),
    "metrics folder is a file": (lambda run: (shutil.rmtree(run / "metrics"), (run / "metrics").write_text("x")),
                                 "metrics: a file where the run writes its folder metrics/"),
    "metrics.parquet is a folder": (lambda run: make_folder(run / "metrics.parquet"),
                                    "metrics.parquet: a folder where the run writes its file metrics.parquet"),
    "result.npz is a folder": (lambda run: make_folder(run / "result.npz"),
                               "result.npz: a folder where the run writes its file result.npz"),
    "a figure is a folder": (lambda run: make_folder(run / "figures" / "learning_curve.png"),
                             "figures/learning_curve.png: a folder where the run writes a figure"),
    "a part missing": (lambda run: (run / "metrics" / "rounds-0000003-0000003.parquet").unlink(),
                       "metrics: no row for round 3 (the checkpoint covers rounds 0 to 5, one row each)"),
    "two parts missing": (lambda run: [(run / "metrics" / f"rounds-000000{k}-000000{k}.parquet").unlink()
                                       for k in (0, 4)], "metrics: no row for rounds 0, 4"),
}


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_record_is_refused_before_the_run_continues(interrupted_run, capsys, damage):
    change, message = DAMAGES[damage]
    change(interrupted_run)
    before = sorted(p.name for p in interrupted_run.rglob("*"))
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(interrupted_run), "--no-exact")
    assert status == 2 and stdout == ""
    assert stderr.startswith(f"error: {interrupted_run / message.split(':')[0]}: ") and stderr.count("\n") == 1
    assert message in stderr, stderr
    assert sorted(p.name for p in interrupted_run.rglob("*")) == before  # nothing played, nothing written


def test_a_result_npz_folder_of_an_ended_run_is_refused_too(ended_run):
    (ended_run / "result.npz").unlink()
    make_folder(ended_run / "result.npz")
    with pytest.raises(McrlInputError, match="result.npz: a folder where the run writes its file result.npz"):
        plan_resume(ended_run)


# ------------------------------------------------------------------------------------------------ one writer


def wait_for(condition, process: subprocess.Popen, what: str, seconds: float = 240) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert process.poll() is None, process.stderr.read().decode()
        assert time.monotonic() < deadline, f"no {what} appeared"
        time.sleep(0.005)


def test_a_second_writer_is_refused_until_the_first_dies_then_resume_succeeds(tmp_path, capsys):
    run_dir = tmp_path / "conc"
    episodes = 48_000_000  # ~6 s on one thread: the run lasts while the second writers are refused in this process
    process = subprocess.Popen([*MCRL, "control", "Blackjack-v1", "--episodes", str(episodes), "--seed", "3",
                                "--run-dir", str(run_dir), "--checkpoint-every", "20000000", "--no-exact", "--json"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               env={**os.environ, "MCRL_THREADS": "1"})
    try:
        wait_for(lambda: (run_dir / "run.lock").exists() and (run_dir / "config.json").exists(), process, "lock")
        assert (run_dir / "run.lock").read_text() == f"{process.pid}\n"
        busy = (f"error: run folder {run_dir} is being written by another process (pid {process.pid}); wait for it "
                "or use another --run-dir\n")
        for args in (["--resume", str(run_dir)], ["Blackjack-v1", "--run-dir", str(run_dir)]):
            assert mcrl_in_process(capsys, "control", *args, "--no-exact", "--json") == (2, "", busy)
        with pytest.raises(McrlInputError, match=f"being written by another process \\(pid {process.pid}\\)"):
            resume_control(run_dir)
        assert process.poll() is None, "the first run ended before the second writers were refused"
    finally:
        os.kill(process.pid, signal.SIGKILL)  # the kernel drops its flock with it
    assert process.wait(timeout=60) == -signal.SIGKILL
    assert not (run_dir / "result.npz").exists() and (run_dir / "run.lock").exists()  # a stale file, no lock
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(run_dir), "--no-exact", "--json")
    assert status == 0, stderr
    assert json.loads(stdout)["n_episodes"] == episodes
    assert (run_dir / "run.lock").read_text() == f"{os.getpid()}\n"  # the resuming process's pid


def test_the_lock_is_reentrant_in_a_thread_and_refused_to_another_thread(tmp_path):
    import threading

    errors = []

    def other_thread() -> None:
        try:
            with run_lock(tmp_path):
                pass
        except McrlInputError as error:
            errors.append(str(error))

    with run_lock(tmp_path), run_lock(tmp_path):
        assert (tmp_path / "run.lock").read_text() == f"{os.getpid()}\n"
        thread = threading.Thread(target=other_thread)
        thread.start()
        thread.join()
    assert errors == [f"run folder {tmp_path} is being written by another process (pid {os.getpid()}); wait for "
                      "it or use another --run-dir"]
    with run_lock(tmp_path):  # released at the end of the block
        pass


def test_a_new_run_refused_before_writing_leaves_no_folder_or_lock(tmp_path):
    with pytest.raises(McrlInputError, match="refused"), new_run_folder(tmp_path / "a" / "b"):
        assert (tmp_path / "a" / "b" / "run.lock").exists()
        raise McrlInputError("refused")
    assert not (tmp_path / "a").exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(McrlInputError, match="refused"), new_run_folder(tmp_path / "empty"):
        raise McrlInputError("refused")
    assert (tmp_path / "empty").is_dir() and not any((tmp_path / "empty").iterdir())  # it was there before


def test_a_folder_holding_only_a_stale_lock_file_takes_a_new_run(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.lock").write_text("99999999\n")  # left by a run killed before it wrote config.json
    ended = mc_exploring_starts(make("Blackjack-v1"), 5000, seed=1, run_dir=tmp_path / "run")
    assert ended.n_episodes == 5000 and (tmp_path / "run" / "run.lock").read_text() == f"{os.getpid()}\n"


# ------------------------------------------------------------------------------------------------ Gymnasium runs


@pytest.fixture
def gymnasium_run(tmp_path) -> tuple[Path, object]:
    env = make("Blackjack-v1", backend="gymnasium")
    result = mc_on_policy(env, 3000, seed=4, backend="gymnasium", n_streams=2, round_size=500,
                          run_dir=tmp_path / "gym")
    return tmp_path / "gym", result


def test_resuming_an_ended_gymnasium_run_returns_its_recorded_result(gymnasium_run):
    run_dir, ended = gymnasium_run
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in run_dir.iterdir() if p.is_file()}
    again = resume_control(run_dir)
    assert_same_run(again, ended)
    assert again.seconds == ended.seconds and again.settings == ended.settings
    np.testing.assert_array_equal(again.policy.probs, ended.policy.probs)
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in run_dir.iterdir() if p.is_file()} == before


def test_the_cli_resumes_an_ended_gymnasium_run(gymnasium_run, capsys):
    run_dir, ended = gymnasium_run
    status, stdout, stderr = mcrl_in_process(capsys, "control", "--resume", str(run_dir), "--no-exact", "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    assert (document["n_episodes"], document["n_steps"], document["settings"]["backend"]) == (
        3000, ended.n_steps, "gymnasium")


def test_an_unfinished_or_extended_gymnasium_run_is_refused(gymnasium_run):
    run_dir, _ = gymnasium_run
    with pytest.raises(McrlInputError, match="records 3,000 episodes and the run used the gymnasium backend, whose "
                                             "environments' random state is not checkpointed, so it cannot be "
                                             "extended"):
        plan_resume(run_dir, 6000)
    (run_dir / "result.npz").unlink()
    with pytest.raises(McrlInputError, match="the run used the gymnasium backend, whose environments' random state "
                                             "is not checkpointed, so a run that did not end cannot be resumed"):
        resume_control(run_dir)


def test_ctrl_c_ends_a_recorded_run_with_one_line_that_says_how_to_resume(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mcrl.cli", "control", "Blackjack-v1", "--method", "on-policy",
                             "--episodes", "200000000", "--run-dir", str(run), "--checkpoint-every", "5000000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a shell's background job (CI under `cmd &`) ignores SIGINT, and Python keeps an
                            # ignored SIGINT ignored: give the child the default, as a terminal's foreground has
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not any(run.glob("checkpoint-*.json")) and time.monotonic() < deadline:  # the run is under way
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert stderr.strip().splitlines()[-1] == f"interrupted; resume it with mcrl control --resume {run}"
    assert "Traceback" not in stderr
