"""The Ray executor on one local Ray instance of 2 CPUs shared by the module: the same results as the local
executor with 1 and 2 workers, errors as one line, and a worker killed mid-job retried without loss or double
counting."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from mcrl._core.errors import McrlInputError  # noqa: E402
from mcrl._core.executors import LocalExecutor, RayExecutor  # noqa: E402
from mcrl.envs import make  # noqa: E402
from mcrl.envs._rollouts import simulate_parallel  # noqa: E402
from mcrl.policies._tabular import uniform_policy  # noqa: E402
from mcrl.runs._multiseed import control_seeds, predict_seeds, run_seeds  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def ray_instance():
    """One local Ray instance for every test here; the executors join it and leave it running."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield
    ray.shutdown()


def test_map_in_task_order_with_a_window_of_workers():
    for workers in (1, 2):
        executor = RayExecutor(workers=workers)
        assert executor.map(lambda x: x * x, [4, 1, 3, 2, 5]) == [16, 1, 9, 4, 25]
        executor.close()
    assert ray.is_initialized()  # the executor joined the fixture's instance, so it leaves it running


@pytest.mark.parametrize("workers", [1, 2])
def test_seeds_on_ray_equal_the_local_executor_bit_for_bit(random_walk_env, workers):
    policy = uniform_policy(random_walk_env.state_space, random_walk_env.n_actions)
    local = predict_seeds(random_walk_env, policy, 400, seeds=3, seed=8, executor=LocalExecutor(1))
    remote = predict_seeds(random_walk_env, policy, 400, seeds=3, seed=8, executor=RayExecutor(workers=workers))
    assert np.array_equal(local.samples["values"], remote.samples["values"], equal_nan=True)
    assert remote.executor == "ray" and remote.workers == workers


def test_control_seeds_on_ray_equal_local(corridor_env):
    run = functools.partial(control_seeds, corridor_env, "es", 600, seeds=2, seed=1, round_size=100, n_streams=2)
    local, remote = run(executor=LocalExecutor(2)), run(executor=RayExecutor(workers=2))
    for name in ("q", "curve_return"):
        assert np.array_equal(local.samples[name], remote.samples[name], equal_nan=True)


def test_gymnasium_rollouts_on_ray_equal_the_local_batch():
    from mcrl.envs._rollouts import simulate

    env = make("FrozenLake-v1", backend="gymnasium")
    policy = uniform_policy(env.state_space, env.n_actions)
    expected = simulate(env, policy, 300, seed=2, backend="gymnasium", n_streams=4)
    batch = simulate_parallel(env, policy, 300, RayExecutor(workers=2), seed=2, n_streams=4)
    for name in ("offsets", "state", "action", "reward", "terminated", "truncated", "behavior_logp"):
        assert np.array_equal(getattr(batch, name), getattr(expected, name)), name


def bad_input(_):
    raise McrlInputError("state 7 is not in the policy")


def test_bad_input_in_a_task_is_the_same_one_line_error():
    with pytest.raises(McrlInputError, match=r"^state 7 is not in the policy$"):
        RayExecutor(workers=2).map(bad_input, [1, 2])


def dies_on_first_attempt(folder: str, child: np.random.SeedSequence) -> float:
    """The seed's first uniform; the run of spawn key (1,) kills its worker process the first time it starts."""
    folder = Path(folder)
    with open(folder / "attempts.log", "a") as log:
        log.write(f"{child.spawn_key}\n")
    marker = folder / "died"
    if child.spawn_key == (1,) and not marker.exists():
        marker.write_text("killed once")
        os._exit(1)  # the worker process dies mid-job, as if killed: Ray reruns the task
    return float(np.random.default_rng(child).random())


def test_a_killed_worker_is_retried_and_nothing_is_lost_or_counted_twice(tmp_path):
    run = functools.partial(dies_on_first_attempt, str(tmp_path))
    result = run_seeds(run, 5, 3, executor=RayExecutor(workers=2))
    assert (tmp_path / "died").exists()
    attempts = (tmp_path / "attempts.log").read_text().split()
    assert sorted(attempts) == ["(0,)", "(1,)", "(1,)", "(2,)"]  # the killed run ran twice, the others once
    children = np.random.SeedSequence(5).spawn(3)
    assert result.samples["value"].tolist() == [np.random.default_rng(c).random() for c in children]
    assert len(result.runs) == 3


def test_cli_executor_ray_predict_equals_local(capsys):
    import json

    from test_executors import run_cli

    args = ("predict", "FrozenLake-v1", "--policy", "uniform", "--backend", "gymnasium", "--episodes", 200,
            "--streams", 2, "--json")
    local = json.loads(run_cli(capsys, *args)[1])
    status, stdout, _ = run_cli(capsys, *args, "--executor", "ray")
    assert status == 0
    assert json.loads(stdout)["values"] == local["values"]


def test_partitioned_evaluation_on_ray_equals_local_bit_for_bit(tmp_path):
    from mcrl.ope._partitioned import evaluate_partitioned
    from test_executors import ESTIMATORS, write_partitions

    target, _ = write_partitions(tmp_path, [200, 700], n_episodes=900)
    local = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=LocalExecutor(1))
    for workers in (1, 2):
        remote = evaluate_partitioned(tmp_path, target, ESTIMATORS, executor=RayExecutor(workers=workers))
        assert remote.episodes_per_file == (200, 500, 200)
        for name in ESTIMATORS:
            a, b = local.estimates[name], remote.estimates[name]
            assert (a.value, a.standard_error, a.ci) == (b.value, b.standard_error, b.ci)
