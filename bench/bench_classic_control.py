"""mcrl's compiled classic-control rollouts against Gymnasium's NumPy vector CartPole, side by side in one run.

Run: .venv/bin/python bench/bench_classic_control.py [--repeats 7] [--episodes 20000] [--vector-steps 600]
Prints a table and writes bench/results/classic_control.json.

The policy: a fixed linear softmax ``pi(a | o) = softmax(W o + b)`` on CartPole-v1's observation (episodes of about
360 steps on average, 45% of them reaching the 500-step limit). Gymnasium's side is its own vectorised CartPole
(``gymnasium.make_vec("CartPole-v1", num_envs=4096, vectorization_mode="vector_entry_point")``, NumPy over the
4096 envs) with the same policy in NumPy: ``obs @ W.T + b``, softmax, and an action per env by inverse CDF from
``rng.random(4096)``; only real transitions are counted (the autoreset step that follows the end of an episode is
not). mcrl's side is :func:`mcrl.envs._classic_control.linear_softmax_rollout` (``--episodes`` episodes, all the
machine's threads, and one thread). The runs alternate, ``--repeats`` rounds, and the figures are medians, so both
sides see the same machine; the ratio is the median of the per-round ratios. MountainCar-v0 and Acrobot-v1 are timed
too (compiled only: Gymnasium has no vector version of them). The mean returns are a sanity check, not a comparison:
Gymnasium's are those of the episodes that ended within a run, which favours short ones. OpenBLAS runs on one thread
(``OPENBLAS_NUM_THREADS=1`` unless set): its worker threads only slow the ``[4096, 4] @ [4, 2]`` product down, and
they keep spinning after it, taking cores from the runs that follow. The load average before and after the run is
recorded, as other processes on the machine change the figures of the multi-threaded runs most.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads OpenBLAS

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))

from mcrl._core.threads import default_threads  # noqa: E402
from mcrl.envs._classic_control import linear_softmax_rollout  # noqa: E402

NUM_ENVS = 4096
CARTPOLE_W = np.array([[0.0, -0.5, -3.0, -1.5], [0.0, 0.5, 3.0, 1.5]])
CARTPOLE_B = np.zeros(2)
OTHER_POLICIES = {  # (weights, bias, episodes)
    "MountainCar-v0": (np.array([[0.0, -400.0], [0.0, 0.0], [0.0, 400.0]]), np.zeros(3), 10_000),
    "Acrobot-v1": (np.array([[0.0, 0.0, 0.0, 0.0, -5.0, -2.5], [0.0] * 6, [0.0, 0.0, 0.0, 0.0, 5.0, 2.5]]),
                   np.zeros(3), 2000),
}


def gymnasium_vector(vector_steps: int, seed: int) -> tuple[float, int, float]:
    """``(seconds, transitions, mean return of the episodes that ended)`` of ``vector_steps`` steps of Gymnasium's
    vector CartPole driven by the NumPy policy."""
    import gymnasium

    envs = gymnasium.make_vec("CartPole-v1", num_envs=NUM_ENVS, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    prev_done = np.zeros(NUM_ENVS, bool)
    episode_return = np.zeros(NUM_ENVS)
    finished: list[np.ndarray] = []
    transitions = 0
    start = time.perf_counter()
    for _ in range(vector_steps):
        logits = obs.astype(np.float64) @ CARTPOLE_W.T + CARTPOLE_B
        logits -= logits.max(axis=1, keepdims=True)
        np.exp(logits, out=logits)
        cdf = np.cumsum(logits, axis=1)
        u = rng.random(NUM_ENVS) * cdf[:, -1]
        action = (u[:, None] >= cdf[:, :-1]).sum(axis=1)
        obs, reward, terminated, truncated, _ = envs.step(action)
        transitions += int(NUM_ENVS - prev_done.sum())
        episode_return += reward
        prev_done = terminated | truncated
        if prev_done.any():
            finished.append(episode_return[prev_done].copy())
            episode_return[prev_done] = 0.0
    seconds = time.perf_counter() - start
    envs.close()
    returns = np.concatenate(finished) if finished else np.zeros(0)
    return seconds, transitions, float(returns.mean()) if len(returns) else float("nan")


def compiled(env_id: str, weights, bias, episodes: int, seed: int, threads: int | None) -> tuple[float, int, float]:
    """``(seconds, transitions, mean return)`` of mcrl's compiled rollout."""
    start = time.perf_counter()
    returns, lengths, _ = linear_softmax_rollout(env_id, weights, bias, episodes, seed=seed, threads=threads)
    return time.perf_counter() - start, int(lengths.sum()), float(returns.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--episodes", type=int, default=20_000, help="CartPole episodes per mcrl run")
    parser.add_argument("--vector-steps", type=int, default=600, help="steps of the 4096 vector envs per run")
    args = parser.parse_args()

    threads = default_threads()
    load_before = os.getloadavg()
    runs = {
        "gymnasium vector (NumPy, 4096 envs)": lambda seed: gymnasium_vector(args.vector_steps, seed),
        f"mcrl compiled, {threads} threads": lambda seed: compiled("CartPole-v1", CARTPOLE_W, CARTPOLE_B,
                                                                   args.episodes, seed, None),
        "mcrl compiled, 1 thread": lambda seed: compiled("CartPole-v1", CARTPOLE_W, CARTPOLE_B, args.episodes,
                                                         seed, 1),
    }
    for env_id, (weights, bias, episodes) in OTHER_POLICIES.items():
        runs[f"{env_id}: mcrl compiled, {threads} threads"] = (
            lambda seed, e=env_id, w=weights, b=bias, n=episodes: compiled(e, w, b, n, seed, None))
    for run in runs.values():  # numba's caches, Gymnasium's imports
        run(0)
    samples: dict[str, list[tuple[float, int, float]]] = {name: [] for name in runs}
    for repeat in range(args.repeats):
        for name, run in runs.items():
            samples[name].append(run(repeat + 1))

    rates = {name: [steps / seconds for seconds, steps, _ in rows] for name, rows in samples.items()}
    baseline_name = next(iter(runs))
    baseline = rates[baseline_name]
    rows = []
    for name, rows_of_run in samples.items():
        row = {"run": name, "steps_per_second": statistics.median(rates[name]),
               "steps_per_run": statistics.median(steps for _, steps, _ in rows_of_run),
               "seconds_per_run": statistics.median(seconds for seconds, _, _ in rows_of_run),
               "mean_return": statistics.median(mean for _, _, mean in rows_of_run)}
        if not name.startswith(("MountainCar", "Acrobot")):
            row["x_gymnasium_vector"] = statistics.median(r / b for r, b in zip(rates[name], baseline, strict=True))
        rows.append(row)

    print(f"{'run':44} {'M steps/s':>10} {'x gym vec':>9} {'mean return':>11}")
    for row in rows:
        ratio = f"{row['x_gymnasium_vector']:9.2f}" if "x_gymnasium_vector" in row else f"{'':9}"
        print(f"{row['run']:44} {row['steps_per_second'] / 1e6:10.2f} {ratio} {row['mean_return']:11.1f}")
    result = {"benchmark": "classic_control", "date": time.strftime("%Y-%m-%d"), "repeats": args.repeats,
              "episodes": args.episodes, "vector_steps": args.vector_steps, "num_envs": NUM_ENVS, "threads": threads,
              "policy": {"weights": CARTPOLE_W.tolist(), "bias": CARTPOLE_B.tolist()},
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "python": platform.python_version(),
                          "openblas_threads": os.environ["OPENBLAS_NUM_THREADS"],
                          "load_average_before": load_before, "load_average_after": os.getloadavg()},
              "rows": rows}
    (HERE / "results" / "classic_control.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
