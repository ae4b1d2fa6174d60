"""How often does Geweke's z cross |z| > 2 on stationary series, by length and autocorrelation?

.venv/bin/python bench/bench_geweke.py [--replications 400] [--seed 7]

For AR(1) series ``x_t = phi x_{t-1} + e_t`` (stationary from the start) it prints the share of ``|z| > 2`` of
:func:`~mcrl.diagnostics.geweke_z` (4.55 % for a standard normal z) beside the effective sample size of the first
segment, the 10 % of the series whose long-run variance the z leans on; and for learning curves of independent
rounds (4,096 normal episodes each) the share for :func:`~mcrl.diagnostics.geweke_z_of_batches` with and without
the per-round variances (without them z is Student t with ``K_B - 1`` degrees of freedom). docs/convergence.md
quotes the figures.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.signal import lfilter

from mcrl.diagnostics._convergence import effective_sample_size, geweke_z, geweke_z_of_batches

EPISODES_PER_ROUND = 4096


def ar1(n: int, phi: float, rng: np.random.Generator) -> np.ndarray:
    """float64 ``[n]``: a stationary AR(1) series of unit innovations (its first point from the stationary law)."""
    e = rng.standard_normal(n)
    e[0] /= np.sqrt(1.0 - phi * phi)
    return lfilter([1.0], [1.0, -phi], e)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replications", type=int, default=400)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print("| series | ESS of the first 10% (mean) | share with |z| > 2 |")
    print("|---|---|---|")
    for phi in (0.0, 0.5, 0.9):
        for n in (200, 1000, 5000):
            series = [ar1(n, phi, rng) for _ in range(args.replications)]
            z = np.array([geweke_z(x) for x in series])
            ess = np.mean([effective_sample_size(x[: n // 10]) for x in series])
            print(f"| phi = {phi}, n = {n:,} | {ess:.0f} | {np.mean(np.abs(z) > 2):.1%} |")
    print()
    print("| rounds given | with the per-round variances | without |")
    print("|---|---|---|")
    for k in (8, 16, 40):
        with_variances, without = [], []
        for _ in range(args.replications):
            episodes = rng.standard_normal((k, EPISODES_PER_ROUND))
            means, variances = episodes.mean(axis=1), episodes.var(axis=1, ddof=1)
            sizes = np.full(k, float(EPISODES_PER_ROUND))
            with_variances.append(geweke_z_of_batches(means, sizes, variances))
            without.append(geweke_z_of_batches(means, sizes))
        print(f"| {k} | {np.mean(np.abs(with_variances) > 2):.1%} | {np.mean(np.abs(without) > 2):.1%} |")


if __name__ == "__main__":
    main()
