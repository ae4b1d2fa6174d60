"""Speed of mcrl's core against baselines, measured side by side in one run (issue 2, section 5).

Run: .venv/bin/python bench/bench_core.py [--quick]
Prints a table and writes bench/results/core.json. Figures are ratios of runs made one after the other in this
process, because these machines are noisy; each timing is the best of a few repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import mcrl
from mcrl.envs._blackjack import blackjack_threshold_policy
from mcrl.envs._rollouts import simulate
from mcrl.prediction._tabular import predict_policy
from mcrl.runs._learners import mc_exploring_starts, mc_off_policy, mc_on_policy


def best_of(repeats, function):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def interleaved_best(repeats, run):
    """Best wall time of ``run(1)`` and of ``run(2)`` (threads), alternating so both see the same machine."""
    one, two = [], []
    for _ in range(repeats):
        one.append(best_of(1, lambda: run(1)))
        two.append(best_of(1, lambda: run(2)))
    return min(one), min(two)


def tutorial_control(n_episodes: int, seed: int) -> dict:
    """The tutorial-style baseline: dict Q-table, gymnasium env.step, random choice, epsilon-greedy (0.1) MC."""
    import gymnasium

    env = gymnasium.make("Blackjack-v1")
    rng = np.random.default_rng(seed)
    q, counts = {}, {}
    env.reset(seed=seed)
    for _ in range(n_episodes):
        state, _ = env.reset()
        episode, done = [], False
        while not done:
            values = q.get(state, [0.0, 0.0])
            probs = np.full(2, 0.05)
            probs[int(np.argmax(values))] += 0.9
            action = int(rng.choice(2, p=probs))
            next_state, reward, terminated, truncated, _ = env.step(action)
            episode.append((state, action, reward))
            state, done = next_state, terminated or truncated
        g = 0.0
        for state, action, reward in reversed(episode):
            g += reward
            key = (state, action)
            counts[key] = counts.get(key, 0) + 1
            values = q.setdefault(state, [0.0, 0.0])
            values[action] += (g - values[action]) / counts[key]
    return q


def bare_step_loop(env_id: str, n_episodes: int, seed: int) -> int:
    """A bare Gymnasium loop with uniformly random actions: the cost of env.step itself."""
    import gymnasium

    env = gymnasium.make(env_id)
    rng = np.random.default_rng(seed)
    n_actions = env.action_space.n
    steps = 0
    env.reset(seed=seed)
    for _ in range(n_episodes):
        env.reset()
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(int(rng.integers(n_actions)))
            steps += 1
            done = terminated or truncated
    return steps


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="smaller runs (a smoke test of the script)")
    args = parser.parse_args()
    scale = 0.1 if args.quick else 1.0
    env = mcrl.make("Blackjack-v1")
    stick20 = blackjack_threshold_policy(20)
    rows = {}

    # Warm up every kernel (compilation is cached on disk after the first run).
    for threads in (1, 2):
        for learner in (mc_exploring_starts, mc_on_policy, mc_off_policy):
            learner(env, 10_000, threads=threads)
        predict_policy(env, stick20, 10_000, threads=threads)

    n_control = int(20_000_000 * scale)
    for name, learner in (("es", mc_exploring_starts), ("on_policy", mc_on_policy), ("off_policy", mc_off_policy)):
        one, two = interleaved_best(3, lambda th: learner(env, n_control, seed=1, threads=th))  # noqa: B023
        rows[f"control_{name}_blackjack_1_thread_eps"] = n_control / one
        rows[f"control_{name}_blackjack_2_threads_eps"] = n_control / two
        rows[f"control_{name}_2_thread_speedup"] = one / two

    n_predict = int(50_000_000 * scale)
    one, two = interleaved_best(3, lambda th: predict_policy(env, stick20, n_predict, seed=1, threads=th))
    rows["predict_first_visit_blackjack_1_thread_eps"] = n_predict / one
    rows["predict_first_visit_blackjack_2_threads_eps"] = n_predict / two

    n_tutorial = int(100_000 * scale)
    tutorial = best_of(1, lambda: tutorial_control(n_tutorial, 1))
    rows["tutorial_on_policy_eps"] = n_tutorial / tutorial
    for threads in ("1_thread", "2_threads"):
        ours = rows[f"control_on_policy_blackjack_{threads}_eps"]
        rows[f"speedup_vs_tutorial_{threads}"] = ours / rows["tutorial_on_policy_eps"]

    for env_id in ("FrozenLake-v1", "Blackjack-v1"):
        generic = mcrl.make(env_id)
        uniform = mcrl.uniform_policy(generic.state_space, generic.n_actions)
        n_generic = int(20_000 * scale)
        bare = best_of(3, lambda: bare_step_loop(env_id, n_generic, 1))  # noqa: B023
        path = best_of(3, lambda: simulate(generic, uniform, n_generic, seed=1, backend="gymnasium"))  # noqa: B023
        rows[f"generic_path_over_bare_step_{env_id}"] = path / bare

    command = [sys.executable, "-m", "mcrl.cli", "control", "Blackjack-v1", "--episodes", "100000", "--json"]
    subprocess.run(command, check=True, capture_output=True)
    rows["cli_control_100k_seconds"] = best_of(
        3, lambda: subprocess.run(command, check=True, capture_output=True))

    machine = {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
               "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "quick": args.quick}
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / ("core-quick.json" if args.quick else "core.json")).write_text(
        json.dumps({"machine": machine, "results": rows}, indent=2) + "\n")
    width = max(map(len, rows))
    for name, value in rows.items():
        print(f"{name:<{width}}  {value:,.3f}")


if __name__ == "__main__":
    main()
