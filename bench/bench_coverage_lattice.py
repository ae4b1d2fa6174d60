"""How close to 95 % can any interval cover when a log's estimate is driven by a count of rare successes?

.venv/bin/python bench/bench_coverage_lattice.py [--sizes 100,200,500,2000] [--spread 0.2]

FrozenLake's logs in ``bench_coverage.py`` (``frozenlake``) succeed in about 5 of 100 episodes, and their importance
sampling estimates move with the count of successes ``K ~ Binomial(n, p)``. A confidence interval for ``p`` built
from ``K`` alone covers ``p`` with probability ``sum_k P(K = k)`` over the ``k`` whose interval contains ``p``: a sum
of a few large lumps, so its coverage jumps as ``p`` moves. This prints, at the behaviour's success probability
``p_b`` and over ``p`` in ``[(1 - spread) p_b, (1 + spread) p_b]``, the coverage of four standard intervals for a
binomial proportion (Brown, Cai & DasGupta 2001): Clopper-Pearson (exact: never below 95 % at any ``p``), Wilson,
Jeffreys, and the Wald interval on the log scale (the scale ``t-jackknife`` takes for one-signed rewards).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).parent))
import bench_coverage  # noqa: E402  (the environments of the coverage experiment)

LEVEL = 0.95


def proportion_intervals(k: int, n: int) -> dict[str, tuple[float, float]]:
    """``{method: (low, high)}`` of the 95 % intervals for a binomial proportion after ``k`` successes in ``n``."""
    alpha, z = 1 - LEVEL, stats.norm.ppf(1 - (1 - LEVEL) / 2)
    p_hat = k / n
    centre = (p_hat + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p_hat * (1 - p_hat) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    spread = z * np.sqrt((1 - p_hat) / k) if k else 0.0
    return {
        "clopper-pearson": (stats.beta.ppf(alpha / 2, k, n - k + 1) if k else 0.0,
                            stats.beta.ppf(1 - alpha / 2, k + 1, n - k) if k < n else 1.0),
        "wilson": (centre - half, centre + half),
        "jeffreys": (stats.beta.ppf(alpha / 2, k + 0.5, n - k + 0.5) if k else 0.0,
                     stats.beta.ppf(1 - alpha / 2, k + 0.5, n - k + 0.5) if k < n else 1.0),
        "log-wald": (p_hat * np.exp(-spread), p_hat * np.exp(spread)),
    }


def blaker_coverage(n: int, p: float) -> float:
    """The coverage at ``p`` of Blaker's exact interval: the mass of the counts ``k`` that its test accepts at
    ``p``, those whose smaller tail ``min(P(K <= k), P(K >= k))`` is not among the least likely (total mass of the
    counts with a tail as small or smaller above ``1 - LEVEL``)."""
    counts = np.arange(n + 1)
    pmf = stats.binom.pmf(counts, n, p)
    tail = np.minimum(stats.binom.cdf(counts, n, p), stats.binom.sf(counts - 1, n, p))
    order = np.argsort(tail, kind="stable")
    at_most = np.cumsum(pmf[order])  # the mass of the counts with a tail no larger, in increasing tail
    last_tie = np.searchsorted(tail[order], tail[order] * (1 + 1e-9), side="right") - 1
    p_value = np.empty(n + 1)
    p_value[order] = at_most[last_tie]
    return float(pmf[p_value > 1 - LEVEL].sum())


def coverage_curves(n: int, grid: np.ndarray) -> dict[str, np.ndarray]:
    """``{method: coverage at each p of grid}``: the binomial mass of the counts whose interval contains ``p``."""
    counts = np.arange(n + 1)
    bounds = [proportion_intervals(int(k), n) for k in counts]
    curves = {"blaker": np.array([blaker_coverage(n, p) for p in grid])}
    for method in bounds[0]:
        low = np.array([b[method][0] for b in bounds])
        high = np.array([b[method][1] for b in bounds])
        inside = (low[None, :] <= grid[:, None]) & (grid[:, None] <= high[None, :])
        curves[method] = (stats.binom.pmf(counts[None, :], n, grid[:, None]) * inside).sum(axis=1)
    return curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,200,500,2000")
    parser.add_argument("--spread", type=float, default=0.2)
    args = parser.parse_args()
    env, behaviour, _, _, _, text = bench_coverage.environment("frozenlake")
    p_b = bench_coverage.value_up_to(env.model, behaviour, env.max_steps)
    print(f"{text}\nbehaviour's success probability per episode p_b = {p_b:.5f}\n")
    grid = np.linspace((1 - args.spread) * p_b, (1 + args.spread) * p_b, 401)
    at = int(np.argmin(abs(grid - p_b)))
    print(f"| episodes | expected successes | method | coverage at p_b | range over p within {args.spread:.0%} |")
    print("|---|---|---|---|---|")
    for n in (int(s) for s in args.sizes.split(",")):
        for method, curve in coverage_curves(n, grid).items():
            print(f"| {n:,} | {n * p_b:.1f} | {method} | {100 * curve[at]:.1f} % | "
                  f"{100 * curve.min():.1f}-{100 * curve.max():.1f} % |")


if __name__ == "__main__":
    main()
