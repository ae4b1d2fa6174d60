"""Whole-process times of the commands a new user runs first, against the numpy + numba import (issue 13).

Run: .venv/bin/python bench/bench_startup.py [--before OLD_CHECKOUT/src] [--repeats R] [--only NAME ...]
Prints a table and writes bench/results/startup.json.

Every command runs as a new process (``python -m mcrl.cli ... --json``, output to a pipe), timed from the parent:
start-up, imports, loading the compiled kernels and the work. Each is run once first (numba's caches warm), then
``--repeats`` times, interleaved with the import floor (``python -c "import numpy, numba"``) and a process that loads
one cached numba kernel (numba's own floor), so every ratio is of figures taken moments apart. With ``--before``
the same commands run on another checkout too, interleaved with this one. The logs are simulated once into
``--data`` (a 20,000-episode Blackjack log and a log of ``--big-steps`` steps). Each tree's modules are
byte-compiled first (``compileall``), as installing a wheel does and ``make`` does for the editable install;
``--compile after`` compiles only this checkout (the other as it is), ``--compile none`` neither.
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE.parent / "src"
FLOOR = [sys.executable, "-c", "import numpy, numba"]
ONE_KERNEL = "import numba\n\n\n@numba.njit(cache=True)\ndef f(x):\n    return x\n\n\nf(1)\n"
"""A script that loads one cached kernel (numba caches only functions defined in a file)."""


def commands(data: Path) -> dict[str, list[str]]:
    small, big = data / "blackjack-20k.parquet", data / "blackjack-big.parquet"
    return {
        "control 100k": ["control", "Blackjack-v1", "--episodes", "100000"],
        "control es 1M": ["control", "Blackjack-v1", "--method", "es", "--episodes", "1000000"],
        "control on-policy 20M": ["control", "Blackjack-v1", "--method", "on-policy", "--episodes", "20000000"],
        "predict RandomWalk19 1k": ["predict", "mcrl/RandomWalk19-v0", "--policy", "uniform", "--episodes", "1000"],
        "evaluate 20k, no report": ["evaluate", str(small), "--target", "stick20", "--compare", "stick17"],
        "evaluate 20k --report": ["evaluate", str(small), "--target", "stick20", "--compare", "stick17", "--report",
                                  str(data / "report")],
        "evaluate big, 4 estimators": ["evaluate", str(big), "--target", "stick20", "--estimators",
                                       "ois,wis,pdis,wpdis"],
        "evaluate big, defaults": ["evaluate", str(big), "--target", "stick20"],
    }


def timed(argv: list[str], env: dict[str, str], timeout: float) -> tuple[float, dict | None]:
    """``(wall seconds, the JSON document or None)``; ``inf`` if the process ran past ``timeout``."""
    start = time.perf_counter()
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return float("inf"), None
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    try:
        return wall, json.loads(proc.stdout)
    except json.JSONDecodeError:
        return wall, None


def tree_env(source: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(source)}


def simulate_logs(data: Path, big_steps: int) -> None:
    data.mkdir(parents=True, exist_ok=True)
    env = tree_env(SOURCE)
    episodes = {"blackjack-20k.parquet": 20_000, "blackjack-big.parquet": int(big_steps / 1.37)}
    for name, n in episodes.items():
        if not (data / name).exists():
            subprocess.run([sys.executable, "-m", "mcrl.cli", "simulate", "Blackjack-v1", "--behavior", "uniform",
                            "--episodes", str(n), "--seed", "1", "--out", str(data / name)], env=env, check=True,
                           capture_output=True)


def reported(document: dict | None) -> dict[str, float]:
    """The rate and ``seconds`` the command itself reports."""
    if not document:
        return {}
    out = {key: document[key] for key in ("seconds", "steps_per_second", "episodes_per_second")
           if isinstance(document.get(key), int | float)}
    for key in ("seconds", "episodes_per_second"):  # control documents keep them in "learning"
        inner = (document.get("learning") or {}).get(key)
        if isinstance(inner, int | float):
            out.setdefault(key, inner)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, help="the src folder of the checkout to compare with")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", nargs="+", help="run these commands only (names as printed)")
    parser.add_argument("--data", type=Path, default=Path("/tmp/mcrl-bench-startup"))
    parser.add_argument("--big-steps", type=int, default=10_000_000)
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds before a run counts as not finishing")
    parser.add_argument("--compile", choices=("both", "after", "none"), default="both",
                        help="byte-compile the trees' modules first (default both)")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "startup.json")
    args = parser.parse_args()
    simulate_logs(args.data, args.big_steps)
    (args.data / "one_kernel.py").write_text(ONE_KERNEL)
    one_kernel = [sys.executable, str(args.data / "one_kernel.py")]
    trees = {"after": SOURCE} | ({"before": args.before.resolve()} if args.before else {})
    for tree, source in trees.items():
        if args.compile == "both" or (args.compile == "after" and tree == "after"):
            compileall.compile_dir(source, quiet=1)
    chosen = {name: argv for name, argv in commands(args.data).items() if not args.only or name in args.only}
    rows = []
    for name, argv in chosen.items():
        walls: dict[str, list[float]] = {tree: [] for tree in trees}
        documents: dict[str, dict | None] = {}
        floors, numba_floors = [], []
        for tree, source in trees.items():  # warm numba's caches; a run past the timeout is not repeated
            if timed([sys.executable, "-m", "mcrl.cli", *argv, "--json"], tree_env(source), args.timeout)[0] \
                    == float("inf"):
                walls[tree].append(float("inf"))
        for _ in range(args.repeats):
            floors.append(timed(FLOOR, os.environ.copy(), args.timeout)[0])
            numba_floors.append(timed(one_kernel, os.environ.copy(), args.timeout)[0])
            for tree, source in trees.items():
                if walls[tree] and walls[tree][-1] == float("inf"):
                    continue  # did not finish once: not again
                wall, document = timed([sys.executable, "-m", "mcrl.cli", *argv, "--json"], tree_env(source),
                                       args.timeout)
                walls[tree].append(wall)
                documents[tree] = document
        floor, numba_floor = statistics.median(floors), statistics.median(numba_floors)
        row = {"command": name, "argv": argv, "import_floor": floor, "numba_floor": numba_floor}
        for tree in trees:
            wall = statistics.median(walls[tree]) if float("inf") not in walls[tree] else float("inf")
            row[tree] = {"wall": wall, "walls": walls[tree], "ratio_to_import": wall / floor,
                         "reported": reported(documents.get(tree))}
        rows.append(row)
        line = f"{name:<28} import {floor:5.2f} s, one numba kernel {numba_floor:5.2f} s"
        for tree in trees:
            r = row[tree]
            rate = {k: v for k, v in r["reported"].items() if k != "seconds"}
            rate_text = ", ".join(f"{k} {v:,.0f}" for k, v in rate.items())
            line += (f" | {tree}: {r['wall']:7.2f} s = {r['ratio_to_import']:5.1f}x import, reported seconds "
                     f"{r['reported'].get('seconds', float('nan')):.3f} {rate_text}")
        print(line, flush=True)
    document = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0]},
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "repeats": args.repeats,
                "trees": {tree: str(path) for tree, path in trees.items()}, "compiled": args.compile,
                "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")


if __name__ == "__main__":
    main()
