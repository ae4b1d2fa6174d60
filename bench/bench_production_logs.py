"""Off-policy evaluation of a production log scored by a target given as code (issue 14).

Run: .venv/bin/python bench/bench_production_logs.py [--steps 10000000] [--repeats 3] [--data DIR]
Prints a table and writes bench/results/production_logs.json.

The log: ``--steps`` steps of 8-float feature-vector observations, 4 actions, episodes of 1-39 steps (20 on
average), integer session ids, written by ``mcrl.logs._parquet.write_observation_log`` (row groups of 1M steps), and
the same log with string session ids. The target: a NumPy softmax policy ``softmax(obs @ W.T)`` in a Python file,
which adds the seconds spent inside it to a file named by ``MCRL_BENCH_TARGET_SECONDS`` when the process ends, so
the callable's share of the time is measured in the same run.

Each command is a new process (``python -m mcrl.cli evaluate LOG --target target.py:policy ... --json``), run once to
warm numba's caches, then ``--repeats`` times interleaved with the floor: a process that reads the observation and
action columns with pyarrow and calls the same target on them, block by block, and nothing else (what any
evaluation of this log must do). Peak RSS is the child's ``ru_maxrss`` from ``os.wait4``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE.parent / "src"
DIM, N_ACTIONS = 8, 4

TARGET = '''
import atexit
import os
import time

import numpy as np

WEIGHTS = np.random.default_rng(7).normal(scale=0.4, size=(4, 8))
SECONDS = [0.0]


def policy(obs):
    start = time.perf_counter()
    z = obs @ WEIGHTS.T
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    SECONDS[0] += time.perf_counter() - start
    return z


def policy_by_columns(obs):
    """The same softmax, each action's scores a contiguous row: no reduction over rows of 4 (production-logs.md)."""
    start = time.perf_counter()
    z = WEIGHTS @ obs.T
    z -= np.maximum(np.maximum(z[0], z[1]), np.maximum(z[2], z[3]))
    np.exp(z, out=z)
    z /= z[0] + z[1] + z[2] + z[3]
    SECONDS[0] += time.perf_counter() - start
    return z.T


@atexit.register
def _report():
    path = os.environ.get("MCRL_BENCH_TARGET_SECONDS")
    if path:
        with open(path, "w") as file:
            file.write(str(SECONDS[0]))
'''

FLOOR = '''
import sys
import pyarrow.parquet as pq
import numpy as np
sys.path.insert(0, sys.argv[2])
import target
policy = getattr(target, sys.argv[3])

n = 0
for batch in pq.ParquetFile(sys.argv[1]).iter_batches(batch_size=1 << 18, columns=["observation", "action"]):
    obs = batch.column("observation").flatten().to_numpy().reshape(-1, 8)
    action = batch.column("action").to_numpy()
    probs = policy(obs)
    n += len(np.log(probs[np.arange(len(obs)), action]))
print(n)
'''


def write_log(path: Path, steps: int, string_ids: bool) -> None:
    """The benchmark log: a uniform behaviour over 4 actions, rewards N(action, 1). Run in a process of its own
    (``--write-log``), so that the children of this one do not start with its memory (``ru_maxrss`` counts what
    a child shares with its parent at the fork)."""
    sys.path.insert(0, str(SOURCE))
    import numpy as np

    from mcrl.logs._parquet import write_observation_log

    rng = np.random.default_rng(1)
    lengths = rng.integers(1, 40, size=steps // 20 + 10)
    lengths = lengths[:np.searchsorted(np.cumsum(lengths), steps) + 1]
    lengths[-1] -= lengths.sum() - steps
    lengths = lengths[lengths > 0]
    episode = np.repeat(np.arange(len(lengths)), lengths)
    t = np.arange(steps) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    last = np.zeros(steps, bool)
    last[np.cumsum(lengths) - 1] = True
    action = rng.integers(0, N_ACTIONS, size=steps)
    ids = np.char.add("session-", episode.astype(str)).astype(object) if string_ids else episode
    write_observation_log(path, episode_id=ids, t=t, observation=rng.normal(size=(steps, DIM)), action=action,
                          reward=rng.normal(loc=action.astype(float)), terminated=last, truncated=np.zeros(steps, bool),
                          behavior_prob=np.full(steps, 1 / N_ACTIONS), n_actions=N_ACTIONS)


def run(argv: list[str], env: dict[str, str]) -> tuple[float, int, str]:
    """``(wall seconds, peak RSS in bytes, stdout)`` of a child process."""
    with tempfile.TemporaryFile() as stderr:
        start = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=stderr, env=env)
        stdout = proc.stdout.read().decode()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            stderr.seek(0)
            raise SystemExit(f"{' '.join(argv)} failed:\n{stderr.read().decode()[-3000:]}")
    return wall, usage.ru_maxrss * 1024, stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "mcrl-bench-production")
    parser.add_argument("--write-log", nargs=2, metavar=("PATH", "KIND"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.write_log:
        return write_log(Path(args.write_log[0]), args.steps, string_ids=args.write_log[1] == "string ids")
    args.data.mkdir(parents=True, exist_ok=True)
    (args.data / "target.py").write_text(TARGET)
    logs = {"integer ids": args.data / f"vectors-{args.steps}.parquet",
            "string ids": args.data / f"vectors-{args.steps}-strings.parquet"}
    for kind, path in logs.items():
        if not path.exists():
            subprocess.run([sys.executable, __file__, "--steps", str(args.steps), "--write-log", str(path), kind],
                           check=True)
    seconds_file = args.data / "target-seconds.txt"
    env = {**os.environ, "PYTHONPATH": str(SOURCE), "MCRL_BENCH_TARGET_SECONDS": str(seconds_file)}
    target = f"{args.data / 'target.py'}:policy"
    commands = {f"--stream, {kind}": [sys.executable, "-m", "mcrl.cli", "evaluate", str(path), "--target", target,
                                      "--stream", "--json"] for kind, path in logs.items()}
    commands["in memory, integer ids, --ci t"] = [sys.executable, "-m", "mcrl.cli", "evaluate",
                                                  str(logs["integer ids"]), "--target", target, "--ci", "t", "--json"]
    commands["--stream, integer ids, target by columns"] = [
        sys.executable, "-m", "mcrl.cli", "evaluate", str(logs["integer ids"]), "--target",
        f"{args.data / 'target.py'}:policy_by_columns", "--stream", "--json"]
    floors = {"floor: read + target": [sys.executable, "-c", FLOOR, str(logs["integer ids"]), str(args.data),
                                       "policy"],
              "floor: read + target by columns": [sys.executable, "-c", FLOOR, str(logs["integer ids"]),
                                                  str(args.data), "policy_by_columns"]}
    for argv in [*commands.values(), *floors.values()]:
        run(argv, env)  # numba's caches and the page cache warm
    samples: dict[str, list[dict]] = {name: [] for name in [*commands, *floors]}
    for _ in range(args.repeats):
        for name, floor in floors.items():
            wall, rss, _ = run(floor, env)
            samples[name].append({"wall": wall, "rss": rss, "target": float(seconds_file.read_text())})
        for name, argv in commands.items():
            wall, rss, stdout = run(argv, env)
            document = json.loads(stdout)
            samples[name].append({"wall": wall, "rss": rss, "target": float(seconds_file.read_text()),
                                  "reported": document["seconds"], "n_steps": document["n_steps"]})
    rows = []
    floor_wall = statistics.median(s["wall"] for s in samples["floor: read + target"])
    for name, runs in samples.items():
        wall = statistics.median(s["wall"] for s in runs)
        target_seconds = statistics.median(s["target"] for s in runs)
        reported = statistics.median(s.get("reported", wall) for s in runs)
        rows.append({"command": name, "wall_seconds": wall, "reported_seconds": reported,
                     "steps_per_second_whole": args.steps / wall, "steps_per_second_reported": args.steps / reported,
                     "peak_rss_mib": max(s["rss"] for s in runs) / 2**20, "target_seconds": target_seconds,
                     "target_share_of_reported": target_seconds / reported, "x_floor_whole": wall / floor_wall})
    print(f"{'command':42} {'whole s':>8} {'reported s':>10} {'M steps/s':>10} {'whole M/s':>10} {'RSS MiB':>8} "
          f"{'target s':>8} {'share':>6} {'x floor':>7}")
    for row in rows:
        print(f"{row['command']:42} {row['wall_seconds']:8.2f} {row['reported_seconds']:10.2f} "
              f"{row['steps_per_second_reported'] / 1e6:10.2f} {row['steps_per_second_whole'] / 1e6:10.2f} "
              f"{row['peak_rss_mib']:8.0f} {row['target_seconds']:8.2f} {row['target_share_of_reported']:6.1%} "
              f"{row['x_floor_whole']:7.2f}")
    result = {"benchmark": "production_logs", "date": time.strftime("%Y-%m-%d"), "steps": args.steps,
              "repeats": args.repeats, "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                                   "python": platform.python_version()}, "rows": rows}
    (HERE / "results" / "production_logs.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
