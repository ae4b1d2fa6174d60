"""VRF and time of each variance-reduction method, side by side with plain MC on the same episode budget.

Blackjack ``stick20`` prediction (start value), the ``stick20 - stick17`` comparison (CRN vs independent
streams), and off-policy evaluation of ``stick20`` from uniform-behaviour logs by the expected (Rao-Blackwellised)
per-decision estimator against per-decision IS on the same logs (reward table from the model, or cross-fitted).
Run: ``python bench/bench_variance.py [--episodes N] [--json FILE]``. See docs/variance-reduction.md.
"""

from __future__ import annotations

import argparse
import json
import time

import mcrl
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._expected import expected_per_decision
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
    rows += expected_rows(env, stick20, args.episodes, args.seed)
    for row in rows:
        interval = row["vrf_interval"]
        vrf = "-" if row["vrf"] is None else f"{row['vrf']:.3g} [{interval[0]:.3g}, {interval[1]:.3g}]"
        print(f"{row['task']:18s} {row['method']:14s} n={row['episodes']:>8,} est={row['estimate']:+.5f} "
              f"se={row['se']:.5f} VRF={vrf:24s} {row['total_seconds']:.2f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)



def expected_rows(env, target, n_episodes: int, seed: int) -> list[dict]:
    """EPDIS vs PDIS (paired, the same logs) on Blackjack logs of a uniform behaviour, with the model's and a
    cross-fitted reward table. The PDIS time is that of its per-episode terms on the same logs."""
    from mcrl.ope._estimators import episode_contributions

    logs = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, env.n_actions), n_episodes, seed=seed)
    data = OffPolicyBatch.from_policy(logs, target)
    expected_per_decision(data, env=env)  # compile outside the timings
    start = time.perf_counter()
    episode_contributions(data, "pdis")
    pdis_seconds = time.perf_counter() - start
    rows = []
    for label, options in (("epdis (model)", {"env": env}), ("epdis (fitted)", {"seed": seed})):
        r = expected_per_decision(data, **options)
        vs_pdis = r.variance_reduction[0]
        rows.append({"task": "OPE stick20", "method": label, "episodes": r.n_episodes, "estimate": r.value,
                     "se": r.standard_error, "vrf": vs_pdis.factor, "vrf_interval": vs_pdis.interval,
                     "baseline": "pdis", "baseline_estimate": vs_pdis.baseline_value,
                     "baseline_se": vs_pdis.baseline_standard_error, "method_seconds": r.seconds,
                     "plain_seconds": pdis_seconds, "total_seconds": r.seconds})
    return rows


if __name__ == "__main__":
    main()
