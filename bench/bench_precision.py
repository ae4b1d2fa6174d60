"""Coverage of ``mcrl predict --precision EPS``: the confidence sequence it stops on, against the t interval.

Run: .venv/bin/python bench/bench_precision.py [--repetitions 2000]
Prints a table and writes bench/results/precision.json.

Issue 15 asks that stopping at a precision keep the interval's coverage "within 1.5 points of nominal". Returns are
drawn in rounds of 1,000 (as ``evaluate_agent`` rolls them out) from Bernoulli distributions with a known mean (a
FrozenLake-like rare success, p = 0.0139, the uniform policy's value of the 4x4 map; and p = 0.05, 0.3, 0.5), until
the half-width is at most EPS. Two rules, each with its own interval at the stop:

* ``confidence-sequence`` (mcrl's): the asymptotic confidence sequence of Waudby-Smith et al. (2024), tuned for the
  first round (:func:`mcrl.prediction._agents.sequential_rounds`): valid whatever the stopping rule;
* ``two-stage`` (mcrl's ``--precision-rule two-stage``, Stein 1945, :func:`mcrl.prediction._agents.two_stage_rounds`):
  the first round's standard deviation sizes a second stage, whose mean -/+ EPS is the interval (its episodes
  counted with the first round's);
* ``t at the stop`` (Chow & Robbins 1965, fixed-width sequential estimation): the t interval, asymptotically exact
  as EPS -> 0 because the rule looks only at the standard deviation, not at the mean.

Repetitions use seeds 0..R-1; the binomial standard error of a coverage ``p`` is ``sqrt(p (1 - p) / R)`` (0.49
points at 95% and R = 2,000).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))

from mcrl.prediction._agents import sequential_rounds, two_stage_rounds  # noqa: E402

CASES = ((0.0139, 0.007), (0.0139, 0.003), (0.05, 0.005), (0.3, 0.01), (0.5, 0.02))
LEVEL = 0.95
ROUND = 1000
MAX_N = 1_000_000


def bernoulli_round(p: float):
    return lambda size, seed: SimpleNamespace(returns=(np.random.default_rng(seed).random(size) < p).astype(float))


def t_at_the_stop(p: float, eps: float, seed: int) -> tuple[bool, int]:
    rounds = np.random.SeedSequence(seed).spawn(MAX_N // ROUND)
    returns = np.empty(0)
    half = math.nan
    for round_seed in rounds:
        returns = np.concatenate([returns, bernoulli_round(p)(ROUND, round_seed).returns])
        n = len(returns)
        half = stats.t.ppf(0.5 + LEVEL / 2, n - 1) * returns.std(ddof=1) / math.sqrt(n)
        if half <= eps:
            break
    return abs(returns.mean() - p) <= half, len(returns)


def confidence_sequence(p: float, eps: float, seed: int) -> tuple[bool, int]:
    parts, half = sequential_rounds(bernoulli_round(p), MAX_N, eps, LEVEL, seed)
    returns = np.concatenate([part.returns for part in parts])
    return abs(returns.mean() - p) <= half, len(returns)


def two_stage(p: float, eps: float, seed: int) -> tuple[bool, int]:
    first, parts, half = two_stage_rounds(bernoulli_round(p), MAX_N, eps, LEVEL, seed)
    returns = np.concatenate([part.returns for part in parts])
    return abs(returns.mean() - p) <= half, len(returns) + len(first.returns)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=2000)
    args = parser.parse_args()
    rows = []
    start = time.perf_counter()
    print(f"{'p':>7} {'EPS':>6} {'rule':22} {'coverage':>9} {'mean episodes':>14}")
    for p, eps in CASES:
        for rule, run in (("confidence-sequence", confidence_sequence), ("two-stage", two_stage),
                          ("t at the stop", t_at_the_stop)):
            outcomes = [run(p, eps, seed) for seed in range(args.repetitions)]
            coverage = float(np.mean([covered for covered, _ in outcomes]))
            episodes = float(np.mean([n for _, n in outcomes]))
            rows.append({"p": p, "precision": eps, "rule": rule, "coverage": coverage, "mean_episodes": episodes})
            print(f"{p:7.4f} {eps:6.3f} {rule:22} {100 * coverage:8.1f}% {episodes:14,.0f}")
    result = {"benchmark": "precision", "date": time.strftime("%Y-%m-%d"), "repetitions": args.repetitions,
              "confidence_level": LEVEL, "round": ROUND, "seconds": time.perf_counter() - start,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "python": platform.python_version()}, "rows": rows}
    (HERE / "results" / "precision.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
