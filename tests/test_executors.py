"""Executors: results in task order, threads or processes by the kind of work, the same batch on any worker count,
and the one-line errors of the CLI options (Ray itself is tested in test_ray.py)."""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError, WorkersLost
from mcrl._core.executors import LocalExecutor, make_executor
from mcrl.envs import make
from mcrl.envs._rollouts import simulate, simulate_parallel
from mcrl.policies._tabular import TabularPolicy

BATCH_FIELDS = ("offsets", "state", "action", "reward", "terminated", "truncated", "behavior_logp")


def square(x: int) -> int:
    return x * x


def process_id(_: int) -> int:
    return os.getpid()


def test_local_map_keeps_task_order_on_threads_and_processes():
    tasks = [5, 3, 9, 1, 7, 2]
    for workers in (1, 2):
        executor = LocalExecutor(workers)
        assert executor.map(square, tasks) == [25, 9, 81, 1, 49, 4]
        assert executor.map(square, tasks, holds_gil=True) == [25, 9, 81, 1, 49, 4]


def test_local_python_bound_work_runs_in_other_processes_compiled_work_in_this_one():
    executor = LocalExecutor(2)
    assert set(executor.map(process_id, range(4))) == {os.getpid()}  # threads
    assert os.getpid() not in set(executor.map(process_id, range(4), holds_gil=True))  # spawned processes
    assert set(LocalExecutor(1).map(process_id, range(3), holds_gil=True)) == {os.getpid()}  # 1 worker: inline


def square_or_die(folder: str, deaths: int, x: int) -> int:
    """``x * x``; the task of ``x = 3`` kills its worker process on its first ``deaths`` attempts."""
    log = Path(folder) / "attempts.log"
    with open(log, "a") as f:
        f.write(f"{x}\n")
    if x == 3 and log.read_text().split().count("3") <= deaths:
        os._exit(1)  # the worker process dies mid-job, as if killed
    return x * x


def raises_for_two(x: int) -> int:
    if x == 2:
        raise McrlInputError("state 2 is not in the policy")
    return x


def test_a_killed_worker_process_is_replaced_and_its_tasks_rerun(tmp_path):
    result = LocalExecutor(2).map(functools.partial(square_or_die, str(tmp_path), 1), range(6), holds_gil=True)
    assert result == [0, 1, 4, 9, 16, 25]  # one result per task, in task order
    attempts = (tmp_path / "attempts.log").read_text().split()
    assert attempts.count("3") == 2  # killed once, rerun once (a task in flight in the other worker may rerun too)
    assert set(attempts) == {str(x) for x in range(6)}
    # A task that kills its worker in every attempt fails the job, saying so; here one retry is allowed.
    (tmp_path / "always").mkdir()
    with pytest.raises(WorkersLost, match="died in each of 2 attempts"):
        LocalExecutor(2, max_retries=1).map(functools.partial(square_or_die, str(tmp_path / "always"), 99),
                                            range(6), holds_gil=True)
    assert LocalExecutor(2).map(square, range(4), holds_gil=True) == [0, 1, 4, 9]  # the next job: a fresh pool


class TwoArguments(Exception):
    """An exception pickle cannot rebuild in the parent (its ``__init__`` takes two arguments)."""

    def __init__(self, a, b):
        super().__init__(f"{a} and {b}")


def raises_what_cannot_be_read_back(x: int) -> int:
    raise TwoArguments(x, "b")


def test_an_error_that_cannot_be_read_back_is_raised_once_not_taken_for_a_death():
    """The pool breaks reading such an error back: that was taken for a dead worker, rerun in four fresh pools
    (14 s) and reported as "a worker process died in each of 4 attempts"."""
    with pytest.raises(RuntimeError, match=r"task \d: its result or error could not be read back .*TwoArguments"):
        LocalExecutor(2).map(raises_what_cannot_be_read_back, [1, 2], holds_gil=True)
    assert LocalExecutor(2).map(square, range(3), holds_gil=True) == [0, 1, 4]


def test_a_task_that_raises_in_a_process_is_not_retried():
    with pytest.raises(McrlInputError, match=r"^state 2 is not in the policy$"):
        LocalExecutor(2).map(raises_for_two, [1, 2, 3], holds_gil=True)
    with pytest.raises(McrlInputError, match="max_retries"):
        LocalExecutor(2, max_retries=-1)
    with pytest.raises(McrlInputError, match="max_retries must be an integer >= 0, got True"):
        LocalExecutor(2, max_retries=True)


def test_the_threads_of_each_of_several_runs_share_the_cores_mcrl_threads_gives(monkeypatch):
    from mcrl.runs._multiseed import threads_per_run

    monkeypatch.setenv("MCRL_THREADS", "4")
    assert threads_per_run(None, 2) == 2 and threads_per_run(LocalExecutor(4), 4) == 1
    monkeypatch.setenv("MCRL_THREADS", "1")
    assert threads_per_run(None, 8) == 1


def uniform(env) -> TabularPolicy:
    from mcrl.policies._tabular import uniform_policy

    return uniform_policy(env.state_space, env.n_actions)


@pytest.mark.parametrize("workers", [1, 2])
def test_parallel_gymnasium_rollouts_equal_the_local_batch_bit_for_bit(workers):
    env = make("FrozenLake-v1", backend="gymnasium")
    policy = uniform(env)
    expected = simulate(env, policy, 600, seed=11, backend="gymnasium", n_streams=5)
    batch = simulate_parallel(env, policy, 600, LocalExecutor(workers), seed=11, n_streams=5)
    for name in BATCH_FIELDS:
        assert np.array_equal(getattr(batch, name), getattr(expected, name)), name
    assert batch.n_episodes == 600


def test_parallel_rollouts_refuse_an_env_without_a_gymnasium_version():
    env = make("RandomWalk5-v0")
    with pytest.raises(McrlInputError, match="no Gymnasium version"):
        simulate_parallel(env, uniform(env), 10, LocalExecutor(1))


def test_make_executor_checks_its_options():
    assert make_executor(None).name == "local"
    assert make_executor("local", workers=3).workers == 3
    with pytest.raises(McrlInputError, match="local or ray"):
        make_executor("dask")
    with pytest.raises(McrlInputError, match="--ray-address needs --executor ray"):
        make_executor("local", "localhost:6379")
    with pytest.raises(McrlInputError, match="workers must be a positive integer"):
        LocalExecutor(0)


def run_cli(capsys, *args) -> tuple[int, str, str]:
    from mcrl.cli._app import run

    try:
        status = run([str(a) for a in args])
    except SystemExit as exit_request:
        status = exit_request.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_executor_ray_without_ray_installed_is_one_line_with_the_install_hint(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    status, stdout, stderr = run_cli(capsys, "predict", "RandomWalk5-v0", "--policy", "uniform", "--episodes", 10,
                                     "--executor", "ray")
    assert status == 2
    assert stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("error: ")
    assert "pip install 'mcrl[ray]'" in stderr


def test_predict_with_the_local_executor_equals_the_plain_run(capsys):
    args = ("predict", "FrozenLake-v1", "--policy", "uniform", "--backend", "gymnasium", "--episodes", 300,
            "--streams", 3, "--json")
    plain = json.loads(run_cli(capsys, *args)[1])
    local = json.loads(run_cli(capsys, *args, "--executor", "local")[1])
    assert plain["values"] == local["values"]
    assert plain["n_steps"] == local["n_steps"]


def test_ray_address_needs_the_ray_executor(capsys):
    status, _, stderr = run_cli(capsys, "control", "RandomWalk5-v0", "--episodes", 10, "--executor", "local",
                                "--ray-address", "auto")
    assert status == 2
    assert stderr == "error: --ray-address needs --executor ray\n"


# ------------------------------------------------------------------------------------- partitioned evaluation


def write_partitions(folder, cuts, n_episodes=1200, seed=1, rows_past_cut=0):
    """A FrozenLake log of a uniform behaviour in files ``part-i.parquet``, a new file starting at each episode
    number in ``cuts`` (``rows_past_cut`` rows later, which cuts that episode in two); the target and the table."""
    import pyarrow.parquet as pq

    from mcrl.logs._parquet import write_episodes

    env = make("FrozenLake-v1", is_slippery=False)
    probs = np.full((env.state_space.n, env.n_actions), 0.1)
    probs[:, 1] = probs[:, 2] = 0.4
    target = TabularPolicy(probs, np.ones(env.state_space.n, bool), env.state_space, "right-down")
    whole = folder / "whole.parquet.tmp"
    write_episodes(simulate(env, uniform(env), n_episodes, seed=seed), whole, env_id=env.id, env_options=env.options)
    table = pq.read_table(whole)
    whole.unlink()
    ids = table.column("episode_id").to_numpy()
    rows = [0, *[int(np.searchsorted(ids, c)) + rows_past_cut for c in cuts], len(ids)]
    for i, (lo, hi) in enumerate(zip(rows[:-1], rows[1:], strict=True)):
        pq.write_table(table.slice(lo, hi - lo), folder / f"part-{i}.parquet", row_group_size=500)
    return target, table


ESTIMATORS = ("ois", "wis", "pdis", "wpdis")


def test_partitioned_evaluation_equals_the_single_machine_stream(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [300, 310, 900])
    single = evaluate_log(tmp_path, target, ESTIMATORS)
    one = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    two = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(2))
    assert one.episodes_per_file == (300, 10, 590, 300) and one.n_episodes == single.n_episodes == 1200
    assert one.passes == 2  # wpdis's interval takes the influence pass
    for name in ESTIMATORS:
        a, b, s = one.estimates[name], two.estimates[name], single.estimates[name]
        assert (a.value, a.standard_error, a.ci) == (b.value, b.standard_error, b.ci)  # any worker count: bitwise
        assert a.value == pytest.approx(s.value, rel=1e-12)
        assert a.standard_error == pytest.approx(s.standard_error, rel=1e-9)
        np.testing.assert_allclose(a.ci, s.ci, rtol=1e-9)
    assert one.diagnostics.to_dict(with_arrays=False)["ess"] == pytest.approx(
        single.diagnostics.to_dict(with_arrays=False)["ess"], rel=1e-12)


def test_an_episode_straddling_two_files_is_refused_naming_both(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned

    target, _ = write_partitions(tmp_path, [500], rows_past_cut=2)  # episode 500 has 2 rows in part-0
    with pytest.raises(McrlInputError, match=r"^episode 500 straddles partitions part-0.parquet and part-1.parquet"):
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))


def relabel_partitions(folder, label):
    """Rewrite every ``part-i.parquet`` of ``folder`` with its episode ids replaced by ``label(id)``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for file in sorted(folder.glob("part-*.parquet")):
        table = pq.read_table(file)
        ids = [label(i) for i in table.column("episode_id").to_pylist()]
        pq.write_table(table.set_column(0, "episode_id", pa.array(ids)), file)


def test_partitions_with_string_ids_equal_the_single_machine_stream(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [300, 900])
    relabel_partitions(tmp_path, lambda i: f"u{i:04d}")
    single = evaluate_log(tmp_path, target, ESTIMATORS)
    parts = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    assert parts.episodes_per_file == (300, 600, 300) and parts.n_episodes == single.n_episodes == 1200
    for name in ESTIMATORS:
        a, s = parts.estimates[name], single.estimates[name]
        assert a.value == pytest.approx(s.value, rel=1e-12)
        assert a.standard_error == pytest.approx(s.standard_error, rel=1e-9)


def test_partitions_with_string_ids_refuse_a_straddling_episode(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned

    target, _ = write_partitions(tmp_path, [500], rows_past_cut=2)
    relabel_partitions(tmp_path, lambda i: f"u{i}")
    with pytest.raises(McrlInputError, match=r"^episode 'u500' straddles partitions part-0.parquet and part-1"):
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))


def test_partitions_mixing_integer_and_string_ids_are_refused_as_by_the_stream(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mcrl.ope._partitioned import evaluate_partitioned
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [500])
    second = pq.read_table(tmp_path / "part-1.parquet")
    ids = pa.array([str(i) for i in second.column("episode_id").to_pylist()])
    pq.write_table(second.set_column(0, "episode_id", ids), tmp_path / "part-1.parquet")
    with pytest.raises(McrlInputError) as streamed:
        evaluate_log(tmp_path, target, ESTIMATORS)
    with pytest.raises(McrlInputError) as partitioned:
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    assert str(partitioned.value) == str(streamed.value)
    assert str(partitioned.value).startswith(f"{tmp_path / 'part-1.parquet'}: column episode_id, row 0: the id "
                                             "'500' is a string, but the earlier episode ids are integers")


def first_row(table, episode, start_episode=0) -> int:
    """The row where ``episode`` starts in the file whose first episode is ``start_episode``."""
    ids = table.column("episode_id").to_numpy()
    return int(np.searchsorted(ids, episode) - np.searchsorted(ids, start_episode))


@pytest.mark.parametrize("reused", [800, 1199])  # part-2's first episode (caught before the work) or its last
def test_an_integer_id_in_two_files_is_refused_naming_the_id_and_both_files(capsys, tmp_path, reused):
    from mcrl.ope._partitioned import evaluate_partitioned

    target, table = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: 100 if i == reused else i)  # part-2 has episode 100 of part-0 again
    message = (f"episode 100 appears in part-0.parquet (row {first_row(table, 100)}) and again in part-2.parquet "
               f"(row {first_row(table, reused, 800)}); each file's episode ids must lie above every id of the files "
               "before it")
    with pytest.raises(McrlInputError) as refused:
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(2))
    assert str(refused.value) == message
    status, stdout, stderr = run_cli(capsys, "evaluate", tmp_path, "--target", "uniform", "--executor", "local")
    assert (status, stdout, stderr) == (2, "", f"error: {message}\n")


def test_an_integer_id_in_adjacent_files_with_unsorted_ids_is_refused(tmp_path):
    """Each file starts above the previous one's last id, so comparing the boundaries alone let this log through."""
    from mcrl.ope._partitioned import evaluate_partitioned

    target, table = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: 397 if i == 600 else i)  # an episode in the middle of part-1
    with pytest.raises(McrlInputError, match=(
            rf"^episode 397 appears in part-0.parquet \(row {first_row(table, 397)}\) and again in part-1.parquet "
            rf"\(row {first_row(table, 600, 400)}\); each file's episode ids must lie above every id of the files "
            r"before it$")):
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))


def test_integer_ids_must_lie_above_every_id_of_the_earlier_files(tmp_path):
    """No id is in two files, but part-2's ids are not all above part-1's: a stronger rule than the reader's."""
    from mcrl.ope._partitioned import evaluate_partitioned

    target, _ = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: 5000 if i == 600 else i)
    with pytest.raises(McrlInputError, match=r"^episode ids must increase from file to file: part-2.parquet's "
                                             r"smallest id 800 is not above part-1.parquet's largest 5000$"):
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))


def test_a_string_id_in_two_files_is_refused_naming_the_id_and_both_files(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned

    target, table = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: "u0100" if i == 1000 else f"u{i:04d}")
    with pytest.raises(McrlInputError, match=(
            rf"^episode 'u0100' appears in part-0.parquet \(row {first_row(table, 100)}\) and again in "
            rf"part-2.parquet \(row {first_row(table, 1000, 800)}\); the rows of each episode must be contiguous, "
            r"in one file$")):
        evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(2))


def test_valid_string_ids_are_not_refused_when_their_digests_collide(tmp_path, monkeypatch):
    """Equal digests only make the driver read the two files' ids; distinct ids are then evaluated."""
    import mcrl.logs._ids as ids
    from mcrl.ope._partitioned import evaluate_partitioned
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: f"s{(i * 7919) % 1200:05d}")  # distinct, in no order across files
    single = evaluate_log(tmp_path, target, ESTIMATORS)
    honest = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(2))
    monkeypatch.setattr(ids, "label_digests", lambda labels: np.zeros(len(labels), np.uint64))
    colliding = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    assert colliding.n_episodes == honest.n_episodes == single.n_episodes == 1200
    for name in ESTIMATORS:
        a, b, s = colliding.estimates[name], honest.estimates[name], single.estimates[name]
        assert (a.value, a.standard_error, a.ci) == (b.value, b.standard_error, b.ci)
        assert a.value == pytest.approx(s.value, rel=1e-12)
        assert a.standard_error == pytest.approx(s.standard_error, rel=1e-9)


def test_valid_unsorted_integer_ids_give_the_single_machine_estimates(tmp_path):
    """Ids out of order inside each file, all above those of the earlier files: each worker reports its file's
    smallest and largest id, and the estimates are those of the single-machine stream."""
    from mcrl.ope._partitioned import PartitionTask, evaluate_partitioned, reduce_partition
    from mcrl.ope._stream_statistics import DEFAULT_THRESHOLDS
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [400, 800])
    relabel_partitions(tmp_path, lambda i: 2 * (i // 400 * 400 + (i * 173) % 400))  # a permutation inside each file
    single = evaluate_log(tmp_path, target, ESTIMATORS)
    one = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    two = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(2))
    assert one.episodes_per_file == (400, 400, 400)
    for name in ESTIMATORS:
        a, b, s = one.estimates[name], two.estimates[name], single.estimates[name]
        assert (a.value, a.standard_error, a.ci) == (b.value, b.standard_error, b.ci)
        assert a.value == pytest.approx(s.value, rel=1e-12)
        assert a.standard_error == pytest.approx(s.standard_error, rel=1e-9)
    task = PartitionTask(str(tmp_path / "part-1.parquet"), target, None, target.state_space, 4, ("ois",), 1.0, None,
                         None, None, 1 << 16, DEFAULT_THRESHOLDS)
    ids = reduce_partition(task).ids
    assert (ids.smallest, ids.largest, ids.digests) == (800, 1598, None)


def test_partitioned_doubly_robust_needs_a_given_q(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned
    from mcrl.ope._streaming import evaluate_log

    target, _ = write_partitions(tmp_path, [600])
    with pytest.raises(McrlInputError, match="dr and wdr with a Q cross-fitted on the episodes"):
        evaluate_partitioned(tmp_path, target, ("wis", "dr", "wdr"), executor=LocalExecutor(1))
    q = np.linspace(0.0, 1.0, 16 * 4).reshape(16, 4)
    parts = evaluate_partitioned(tmp_path, target, ("dr", "wdr"), executor=LocalExecutor(2), q_model=q)
    single = evaluate_log(tmp_path, target, ("dr", "wdr"), q_model=q)
    for name in ("dr", "wdr"):
        assert parts.estimates[name].value == pytest.approx(single.estimates[name].value, rel=1e-12)
        np.testing.assert_allclose(parts.estimates[name].ci, single.estimates[name].ci, rtol=1e-9)


def test_cli_evaluate_partitions_of_an_unknown_env_with_a_policy_file(capsys, tmp_path):
    """Partitions whose metadata names an environment this machine cannot build take a policy file, read over the
    spaces the metadata records, as the single-machine path does."""
    import pyarrow.parquet as pq

    from mcrl.ope._streaming import evaluate_log
    from mcrl.policies._files import save_policy

    target, _ = write_partitions(tmp_path, [400])
    for part in sorted(tmp_path.glob("part-*.parquet")):
        table = pq.read_table(part)
        metadata = dict(table.schema.metadata)
        document = json.loads(metadata[b"mcrl"])
        document["env_id"], document["env_options"] = "acme/Checkout-v3", None
        metadata[b"mcrl"] = json.dumps(document).encode()
        pq.write_table(table.replace_schema_metadata(metadata), part, row_group_size=500)
    policy_file = save_policy(target, tmp_path.parent / f"{tmp_path.name}-target.json")
    status, stdout, stderr = run_cli(capsys, "evaluate", tmp_path, "--target", policy_file, "--executor", "local",
                                     "--estimators", "ois,wis", "--json")
    assert status == 0, stderr
    document = json.loads(stdout)
    single = evaluate_log(tmp_path, target, ("ois", "wis"))
    for name in ("ois", "wis"):
        assert document["estimates"][name]["value"] == pytest.approx(single.estimates[name].value, rel=1e-12)


def test_cli_evaluate_partitions_and_seeds(capsys, tmp_path):
    _, table = write_partitions(tmp_path, [400, 800])
    from conftest import run_mcrl

    status, stdout, stderr = run_mcrl("evaluate", tmp_path, "--target", "uniform", "--executor", "local", "--json")
    assert status == 0
    document = json.loads(stdout)
    assert [p["n_episodes"] for p in document["partitions"]] == [400, 400, 400]
    assert set(document["estimates"]) == {"ois", "wis", "pdis", "wpdis"}  # the defaults without a fitted Q
    assert "note: dr and wdr left out of the default estimators" in stderr  # said, not silently dropped
    _, single, _ = run_mcrl("evaluate", sorted(tmp_path.glob("*.parquet"))[0], "--target", "uniform", "--json")
    assert set(document["settings"]) == set(json.loads(single)["settings"])  # it lacked seed, stream and six more
    assert document["passes"] == 2 and "partitioned: 3 files reduced apart, 2 passes over each" in \
        document["estimates"]["wpdis"]["notes"]  # the notes said "streaming: 1 pass" of each file's first
    status, _, stderr = run_cli(capsys, "evaluate", tmp_path, "--target", "uniform", "--executor", "local",
                                "--estimators", "ois,dr")
    assert status == 2 and stderr.startswith("error: --estimators dr with --executor: ") and \
        "leave them out, or evaluate the log without --executor" in stderr  # not "give a Q model", refused here
    one_file = sorted(tmp_path.glob("*.parquet"))[0]
    status, _, stderr = run_cli(capsys, "evaluate", one_file, "--target", "uniform", "--executor", "local")
    assert status == 2 and stderr.startswith(f"error: --executor evaluates the files of a Parquet folder as "
                                             f"partitions, and {one_file} is one file")
    assert document["estimates"]["ois"]["value"] == pytest.approx(
        float(np.mean(_episode_returns(table))), rel=1e-12)  # the target is the behaviour: ois = mean return
    status, _, stderr = run_cli(capsys, "evaluate", tmp_path, "--target", "uniform", "--executor", "local",
                                "--ci", "bootstrap-bca")
    assert status == 2 and "Student t intervals only" in stderr and stderr.count("\n") == 1
    status, stdout, _ = run_cli(capsys, "evaluate", tmp_path, "--target", "uniform", "--seeds", 3,
                                "--estimators", "wis,dr", "--ci", "t", "--json")
    assert status == 0
    records = {r["estimator"]: r for r in json.loads(stdout)["estimates"]}
    assert records["wis"]["std"] == 0.0 and records["dr"]["std"] > 0.0


def _episode_returns(table) -> np.ndarray:
    ids = table.column("episode_id").to_numpy()
    reward = table.column("reward").to_numpy()
    return np.bincount(ids - ids.min(), weights=reward)


def test_an_address_where_no_cluster_listens_is_one_line_at_once():
    # ray.init would retry for minutes, printing Ray's log lines; the address is tried first
    import socket

    from mcrl._core.ray_tasks import check_reachable, host_and_port

    assert host_and_port("ray://head:10001") == ("head", 10001) and host_and_port("10.0.0.1:6379") == ("10.0.0.1", 6379)
    assert host_and_port("auto") is None
    with socket.socket() as probe:  # a port nothing listens on: bound, then closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(McrlInputError, match=rf"cannot reach the Ray cluster at 127.0.0.1:{port}: nothing accepts a "
                                             rf"connection at 127.0.0.1:{port} \(connection refused\)"):
        check_reachable(f"127.0.0.1:{port}")
    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        check_reachable(f"127.0.0.1:{listening.getsockname()[1]}")  # something answers: Ray takes it from there


# ------------------------------------------------------------------------------------------------ signals


def child_processes(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (from /proc)."""
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                children.append(int(entry.name))
    return children


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_sigterm_ends_a_command_and_its_worker_processes(tmp_path):
    """SIGTERM to a command whose Gymnasium episodes ran on spawned processes: the command died, its workers
    lived on with no parent (150 s later still running), holding its stderr open."""
    import signal
    import subprocess
    import time

    command = [sys.executable, "-m", "mcrl", "predict", "FrozenLake-v1", "--policy", "uniform", "--backend",
               "gymnasium", "--episodes", "2000000", "--executor", "local", "--json"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               env={**os.environ, "MCRL_THREADS": "2"})
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while len(workers) < 2:  # the spawned workers (and multiprocessing's resource tracker)
        assert process.poll() is None, process.stderr.read().decode()
        assert time.monotonic() < deadline, "no worker processes appeared"
        time.sleep(0.2)
        workers = [pid for pid in child_processes(process.pid)
                   if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    time.sleep(1.0)  # the workers have tasks
    process.send_signal(signal.SIGTERM)
    try:
        assert process.wait(timeout=60) == 143
        assert process.stderr.read().decode() == "terminated\n"
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(pid) for pid in workers)
    finally:
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


KILLED_ENV = '''
import multiprocessing
import os

import gymnasium as gym
from gymnasium import spaces


class DiesInWorkers(gym.Env):
    """Two steps to the end; the step kills the process whenever it runs in a spawned worker."""

    observation_space = spaces.Discrete(3)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return 0, {}

    def step(self, action):
        if multiprocessing.parent_process() is not None:
            os._exit(1)
        self.t += 1
        return self.t, 0.0, self.t == 2, False, {}


gym.register("DiesInWorkers-v0", entry_point=DiesInWorkers)
'''


def test_workers_that_die_in_every_attempt_end_the_command_with_one_line(tmp_path):
    """47 lines of BrokenProcessPool traceback and exit 1 before."""
    import subprocess

    (tmp_path / "dies_in_workers.py").write_text(KILLED_ENV)
    done = subprocess.run([sys.executable, "-m", "mcrl", "predict", "dies_in_workers:DiesInWorkers-v0", "--policy",
                           "uniform", "--backend", "gymnasium", "--episodes", "200", "--executor", "local"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MCRL_THREADS": "2", "PYTHONPATH": str(tmp_path)})
    assert done.returncode == 1 and done.stdout == ""
    assert done.stderr.startswith("error: a worker process died in each of 4 attempts at ") \
        and done.stderr.endswith("(killed, or out of memory)\n") and done.stderr.count("\n") == 1, done.stderr
