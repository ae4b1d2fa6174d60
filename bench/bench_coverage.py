"""Coverage of the two interval methods ``ci="auto"`` switches between, on logs at the switch (issue 13).

Run: .venv/bin/python bench/bench_coverage.py [--repetitions R] [--steps S]
Prints a table and writes bench/results/coverage.json.

Each repetition simulates a Blackjack log of about ``--steps`` steps (uniform behaviour; default: the size at which
``auto`` stops resampling, ``BOOTSTRAP_BUDGET / DEFAULT_RESAMPLES``), evaluates the target stick20 with the default
estimators and both ``bootstrap-bca`` and ``t`` at 95%, and checks each interval against the exact value of stick20
(:func:`mcrl.evaluate_policy`). Repetitions draw their logs and resamples from children of one SeedSequence. The
binomial standard error of a coverage ``p`` over ``R`` repetitions is ``sqrt(p (1 - p) / R)``: 0.49 points at 95%
and 2,000 repetitions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

import mcrl
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._intervals import BOOTSTRAP_BUDGET, DEFAULT_RESAMPLES, evaluate_estimators
from mcrl.ope._names import DEFAULT_ESTIMATORS

METHODS = ("bootstrap-bca", "t")
STEPS_PER_EPISODE = 1.37
"""Mean Blackjack episode length under the uniform behaviour (measured: 27,457 steps in 20,000 episodes)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=BOOTSTRAP_BUDGET // DEFAULT_RESAMPLES)
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "coverage.json")
    args = parser.parse_args()
    env = mcrl.make("Blackjack-v1")
    behaviour, target = mcrl.uniform_policy(env.state_space, 2), mcrl.blackjack_threshold_policy(20)
    truth = mcrl.evaluate_policy(env.model, target).start_value
    n_episodes = int(round(args.steps / STEPS_PER_EPISODE))
    hits = {(method, name): 0 for method in METHODS for name in DEFAULT_ESTIMATORS}
    widths = {key: 0.0 for key in hits}
    steps = []
    start = time.perf_counter()
    for r, child in enumerate(np.random.SeedSequence(args.seed).spawn(args.repetitions)):
        logs_seed, interval_seed = child.spawn(2)
        data = OffPolicyBatch.from_policy(mcrl.simulate(env, behaviour, n_episodes, seed=logs_seed), target)
        steps.append(data.episodes.n_steps)
        for method in METHODS:
            estimates = evaluate_estimators(data, DEFAULT_ESTIMATORS, ci=method, confidence_level=args.confidence,
                                            seed=np.random.default_rng(interval_seed))
            for name, e in estimates.items():
                hits[(method, name)] += int(e.ci[0] <= truth <= e.ci[1])
                widths[(method, name)] += (e.ci[1] - e.ci[0]) / args.repetitions
        if (r + 1) % 100 == 0:
            print(f"{r + 1} repetitions, {time.perf_counter() - start:.0f} s", flush=True)
    rows = []
    print(f"\n{args.repetitions} logs of {n_episodes:,} episodes ({np.mean(steps):,.0f} steps on average), exact "
          f"value {truth:.6f}, nominal {100 * args.confidence:g}%")
    print(f"{'estimator':<10}" + "".join(f"{method + ' coverage':>26}{'width':>10}" for method in METHODS))
    for name in DEFAULT_ESTIMATORS:
        line = f"{name:<10}"
        for method in METHODS:
            p = hits[(method, name)] / args.repetitions
            se = math.sqrt(p * (1 - p) / args.repetitions)
            rows.append({"estimator": name, "method": method, "coverage": p, "standard_error": se,
                         "mean_width": widths[(method, name)]})
            line += f"{100 * p:>19.2f} ± {100 * se:.2f}{widths[(method, name)]:>10.4f}"
        print(line)
    document = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                "date": time.strftime("%Y-%m-%d"), "repetitions": args.repetitions, "episodes": n_episodes,
                "mean_steps": float(np.mean(steps)), "budget": BOOTSTRAP_BUDGET, "resamples": DEFAULT_RESAMPLES,
                "confidence_level": args.confidence, "exact_value": truth, "seconds": time.perf_counter() - start,
                "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")


if __name__ == "__main__":
    main()
