"""Scaling of mcrl's parallel work on this machine's cores and Ray's fixed cost (issue 5).

Run: .venv/bin/python bench/bench_scale.py [--quick] [--no-ray]

* multi-seed runs: K seeds of on-policy control on Blackjack-v1 (compiled, one thread per seed) on 1 and 2 workers;
* generic-env rollouts: episodes of FrozenLake-v1 through the real Gymnasium ``step`` (Python-bound), the stream
  blocks on 1 and 2 worker processes (``simulate_parallel``) against the in-process ``simulate``;
* Ray: the same two jobs on a local Ray instance of 2 CPUs with 1 and 2 workers, and the fixed cost of a small job
  (Ray start-up, and a round of tiny tasks) against the local executor.

Every pair of timings is taken alternately in this process (best of a few repeats), and every pair of results is
checked equal, so a figure is a ratio of like with like. Prints a table and writes bench/results/scale.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

import mcrl
from mcrl._core.executors import LocalExecutor
from mcrl.envs import make
from mcrl.envs._rollouts import simulate, simulate_parallel
from mcrl.policies._tabular import uniform_policy
from mcrl.runs._multiseed import control_seeds


def timed(function):
    start = time.perf_counter()
    value = function()
    return time.perf_counter() - start, value


def alternating_best(repeats: int, first, second):
    """Best wall times of ``first()`` and ``second()`` run alternately, and their last results."""
    a, b = [], []
    for _ in range(repeats):
        ta, ra = timed(first)
        tb, rb = timed(second)
        a.append(ta)
        b.append(tb)
    return min(a), min(b), ra, rb


def seeds_job(executor, episodes: int, k: int):
    env = make("Blackjack-v1")
    return control_seeds(env, "on-policy", episodes, seeds=k, seed=0, executor=executor, threads=1)


def rollout_job(executor, episodes: int):
    env = make("FrozenLake-v1", backend="gymnasium")
    policy = uniform_policy(env.state_space, env.n_actions)
    if executor is None:
        return simulate(env, policy, episodes, seed=0, backend="gymnasium")
    return simulate_parallel(env, policy, episodes, executor, seed=0)


def same_batch(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("offsets", "state", "action", "reward"))


def square(x: int) -> int:
    return x * x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small jobs (a smoke test, not a measurement)")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray figures")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    # ~1 s per seed: long enough that the scaling figure measures the work, not Ray's fixed per-task cost (the
    # small-job rows below measure that cost on its own).
    seed_episodes = 20_000 if args.quick else 16_000_000
    rollout_episodes = 2_000 if args.quick else 40_000
    k, repeats = 4, 1 if args.quick else 3
    rows, results = [], {}

    one, two = LocalExecutor(1), LocalExecutor(2)
    rollout_job(two, 16)  # start the two worker processes before timing
    seeds_job(one, 1000, 2)  # compile (or load) the kernels
    t1, t2, r1, r2 = alternating_best(repeats, lambda: seeds_job(one, seed_episodes, k),
                                      lambda: seeds_job(two, seed_episodes, k))
    assert np.array_equal(r1.samples["q"], r2.samples["q"], equal_nan=True)
    results["seeds_local"] = {"one": t1, "two": t2, "speedup": t1 / t2, "seeds": k, "episodes": seed_episodes}
    rows.append((f"{k} seeds x {seed_episodes:,} on-policy Blackjack, local", t1, t2))

    t1, t2, r1, r2 = alternating_best(repeats, lambda: rollout_job(None, rollout_episodes),
                                      lambda: rollout_job(two, rollout_episodes))
    assert same_batch(r1, r2)
    results["rollouts_local"] = {"one": t1, "two": t2, "speedup": t1 / t2, "episodes": rollout_episodes}
    rows.append((f"{rollout_episodes:,} FrozenLake episodes (Gymnasium step), local", t1, t2))

    if not args.no_ray:
        import ray

        from mcrl._core.executors import RayExecutor

        start_seconds, _ = timed(lambda: ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                                                  logging_level="ERROR"))
        ray_one, ray_two = RayExecutor(workers=1), RayExecutor(workers=2)
        ray_two.map(square, range(4))  # start the workers
        for _ in range(2):  # and load the compiled kernels in both (the first call in a process loads the cache)
            seeds_job(ray_two, 1000, 4)
        t1, t2, r1, r2 = alternating_best(repeats, lambda: seeds_job(ray_one, seed_episodes, k),
                                          lambda: seeds_job(ray_two, seed_episodes, k))
        assert np.array_equal(r1.samples["q"], r2.samples["q"], equal_nan=True)
        results["seeds_ray"] = {"one": t1, "two": t2, "speedup": t1 / t2}
        rows.append((f"{k} seeds x {seed_episodes:,} on-policy Blackjack, ray", t1, t2))
        t1, t2, r1, r2 = alternating_best(repeats, lambda: rollout_job(ray_one, rollout_episodes),
                                          lambda: rollout_job(ray_two, rollout_episodes))
        assert same_batch(r1, r2)
        results["rollouts_ray"] = {"one": t1, "two": t2, "speedup": t1 / t2}
        rows.append((f"{rollout_episodes:,} FrozenLake episodes (Gymnasium step), ray", t1, t2))
        small = 2_000
        local_small, ray_small, a, b = alternating_best(3, lambda: seeds_job(two, small, 2),
                                                        lambda: seeds_job(ray_two, small, 2))
        assert np.array_equal(a.samples["q"], b.samples["q"], equal_nan=True)
        tiny_local, tiny_ray, _, _ = alternating_best(3, lambda: two.map(square, range(20)),
                                                      lambda: ray_two.map(square, range(20)))
        results["ray_overhead"] = {"start_seconds": start_seconds, "small_job_local": local_small,
                                   "small_job_ray": ray_small, "twenty_tiny_tasks_local": tiny_local,
                                   "twenty_tiny_tasks_ray": tiny_ray}
        ray.shutdown()

    print(f"{'job':<58} {'1 worker':>9} {'2 workers':>9} {'speed-up':>8}")
    for name, t1, t2 in rows:
        print(f"{name:<58} {t1:>8.2f}s {t2:>8.2f}s {t1 / t2:>7.2f}x")
    if "ray_overhead" in results:
        o = results["ray_overhead"]
        print(f"Ray start-up {o['start_seconds']:.2f} s; 2 seeds x 2,000 episodes: local {o['small_job_local']:.3f} s, "
              f"ray {o['small_job_ray']:.3f} s; 20 tiny tasks: local {1e3 * o['twenty_tiny_tasks_local']:.2f} ms, "
              f"ray {1e3 * o['twenty_tiny_tasks_ray']:.1f} ms")
    results["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "mcrl": mcrl.__version__,
                          "quick": args.quick, "date": time.strftime("%Y-%m-%d %H:%M"),
                          "load_average_before": load_before, "load_average_after": os.getloadavg()[0]}
    print(f"load average (1 min) before {load_before:.2f}, after {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    out = Path(__file__).parent / "results" / "scale.json"
    if not args.quick:
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
