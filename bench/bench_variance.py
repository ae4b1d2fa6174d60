"""VRF and time of each variance-reduction method, side by side with plain MC on the same episode budget.

Blackjack ``stick20`` prediction (start value) and the ``stick20 - stick17`` comparison (CRN vs independent
streams). Run: ``python bench/bench_variance.py [--episodes N] [--json FILE]``. See docs/variance-reduction.md.
"""

from __future__ import annotations

import argparse
import json
import time

import mcrl
from mcrl.variance._crn import compare_policies
from mcrl.variance._prediction import predict_variance_reduced


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    env = mcrl.make("Blackjack-v1")
    stick20, stick17 = mcrl.blackjack_threshold_policy(20), mcrl.blackjack_threshold_policy(17)
    predict_variance_reduced(env, stick20, 1000, method="qmc")  # compile outside the timings
    rows = []
    for method in ("none", "antithetic", "qmc", "baseline", "td"):
        start = time.perf_counter()
        r = predict_variance_reduced(env, stick20, args.episodes, method=method, seed=args.seed)
        rows.append({"task": "predict stick20", "method": method, "episodes": r.n_episodes,
                     "estimate": r.start_value, "se": r.start_standard_error, "vrf": r.variance_reduction,
                     "vrf_interval": r.variance_reduction_interval, "method_seconds": r.seconds,
                     "plain_seconds": r.plain_seconds, "total_seconds": time.perf_counter() - start})
    r = compare_policies(env, stick20, stick17, args.episodes, seed=args.seed)
    rows.append({"task": "stick20 - stick17", "method": "crn", "episodes": r.n_episodes, "estimate": r.difference,
                 "se": r.standard_error, "vrf": r.variance_reduction, "vrf_interval": r.variance_reduction_interval,
                 "total_seconds": r.seconds})
    for row in rows:
        interval = row["vrf_interval"]
        vrf = "-" if row["vrf"] is None else f"{row['vrf']:.3g} [{interval[0]:.3g}, {interval[1]:.3g}]"
        print(f"{row['task']:18s} {row['method']:11s} n={row['episodes']:>8,} est={row['estimate']:+.5f} "
              f"se={row['se']:.5f} VRF={vrf:24s} {row['total_seconds']:.2f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
