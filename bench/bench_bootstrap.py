"""The compiled episode bootstrap against scipy.stats.bootstrap on the same statistic and the same log (issue 13).

Run: .venv/bin/python bench/bench_bootstrap.py [--episodes N ...] [--resamples B] [--repeats R]
Prints a table and writes bench/results/bootstrap.json.

The statistic is the seven off-policy estimates of a Blackjack log (uniform behaviour, target stick20), recomputed
with each resample's episode counts. scipy's side is what mcrl ran before: ``scipy.stats.bootstrap`` drawing index
arrays ``[batch, n]``, turned into counts and evaluated by mcrl's compiled kernel
(:meth:`~mcrl.ope._estimators.KernelInputs.resampled_values`, threaded); mcrl's side is
:func:`~mcrl.ope._bootstrap.bootstrap_estimates` (counts drawn in the kernel, per-step terms computed once). Two
intervals: the percentile one (the resampling alone) and BCa, mcrl's default before and the interval ``auto`` picks
on small logs (scipy adds the jackknife, ``n`` more evaluations of the statistic on ``n - 1`` episodes each; mcrl
the jackknife up to 2,000 episodes, the influence values above: :func:`~mcrl.ope._intervals.uses_jackknife`).
scipy's BCa runs up to ``--scipy-bca-max`` episodes (its jackknife is quadratic in ``n``). Both sides run one after
the other in this process, best of ``--repeats``; the ratio is what counts on a noisy machine. The wis intervals of
the two are printed too: different random draws, so they agree within Monte Carlo error.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numba as nb
import numpy as np
import scipy.stats

import mcrl
from mcrl._core.threads import default_threads
from mcrl.ope._bootstrap import bootstrap_estimates, jackknife_estimates
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import prepare_estimators
from mcrl.ope._intervals import bootstrap_intervals, uses_jackknife

ESTIMATORS = ("ois", "wis", "pdis", "wpdis")


def blackjack_log(n_episodes: int) -> OffPolicyBatch:
    env = mcrl.make("Blackjack-v1")
    episodes = mcrl.simulate(env, mcrl.uniform_policy(env.state_space, 2), n_episodes, seed=1)
    return OffPolicyBatch.from_policy(episodes, mcrl.blackjack_threshold_policy(20))


@nb.njit(cache=True, nogil=True)
def counts_from_indices(indices, n):
    """``counts[r, e]``: how often episode ``e`` appears in row ``r`` of the resampled indices (mcrl's kernel
    before issue 13)."""
    counts = np.zeros((indices.shape[0], n), np.float64)
    for r in range(indices.shape[0]):
        for j in range(indices.shape[1]):
            counts[r, indices[r, j]] += 1.0
    return counts


WIS = 2  # the column of wis in mcrl.ope._names.ESTIMATORS (on-policy, ois, wis, ...)


def scipy_bootstrap(inputs, n: int, n_resamples: int, seed: int, method: str):
    """``(wis interval, [n_resamples, 7] distribution)`` by scipy.stats.bootstrap with index arrays, the statistic
    mcrl's compiled kernel (mcrl's path before issue 13)."""
    rows = []

    def statistic(indices, axis=-1):
        indices = np.atleast_2d(indices)
        values = inputs.resampled_values(counts_from_indices(np.ascontiguousarray(indices, np.int64), n))
        rows.append(values)
        return values[:, WIS]  # scipy wants one statistic; the others are kept in ``rows``

    result = scipy.stats.bootstrap((np.arange(n),), statistic, vectorized=True, n_resamples=n_resamples,
                                   batch=max(1, 4_000_000 // n), method=method, rng=np.random.default_rng(seed))
    low, high = (float(np.squeeze(end)) for end in result.confidence_interval)
    return (low, high), np.concatenate(rows)[:n_resamples]


def mcrl_bootstrap(inputs, data, n_resamples: int, seed: int, method: str):
    """``(wis interval, [n_resamples, 7] distribution)`` by mcrl's compiled bootstrap, as evaluate_estimators runs
    it (the jackknife or the influence values for BCa)."""
    distribution = bootstrap_estimates([inputs], n_resamples, np.random.default_rng(seed))[0]
    values, terms, _ = inputs.terms()
    jackknife = None
    if method == "bootstrap-bca" and uses_jackknife(data.episodes.n_episodes, data.episodes.n_steps):
        jackknife = jackknife_estimates(inputs)[:, [WIS]].T
    boot = bootstrap_intervals(distribution[:, [WIS]].T, values[[WIS]], [terms[WIS] - values[WIS]],
                               jackknife=jackknife, method=method, confidence_level=0.95)
    return (float(boot.low[0]), float(boot.high[0])), distribution


def theirs_is_quick(n: int) -> bool:
    return n <= 20_000


def best_of(repeats: int, function, *args):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function(*args)
        times.append(time.perf_counter() - start)
    return min(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[2_000, 20_000, 200_000])
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scipy-bca-max", type=int, default=20_000, help="largest log scipy's BCa runs on")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bootstrap.json")
    args = parser.parse_args()
    rows = []
    for n in args.episodes:
        data = blackjack_log(n)
        inputs = prepare_estimators(data, ESTIMATORS).main
        for method, scipy_method in (("bootstrap-percentile", "percentile"), ("bootstrap-bca", "BCa")):
            mcrl_bootstrap(inputs, data, 100, 0, method)  # load the kernels before timing
            ours, (mcrl_ci, _) = best_of(args.repeats, mcrl_bootstrap, inputs, data, args.resamples, 7, method)
            row = {"episodes": n, "steps": data.episodes.n_steps, "resamples": args.resamples, "method": method,
                   "mcrl_seconds": ours, "mcrl_wis_ci": mcrl_ci,
                   "mcrl_step_resamples_per_second": data.episodes.n_steps * args.resamples / ours}
            line = (f"{n:>9,} episodes ({row['steps']:,} steps), {args.resamples} resamples, {method:<20}: "
                    f"mcrl {ours:8.3f} s")
            if scipy_method == "percentile" or n <= args.scipy_bca_max:
                scipy_bootstrap(inputs, n, 100, 0, scipy_method)
                theirs, (scipy_ci, _) = best_of(args.repeats if theirs_is_quick(n) else 1, scipy_bootstrap, inputs, n,
                                                args.resamples, 7, scipy_method)
                row |= {"scipy_seconds": theirs, "speedup": theirs / ours, "scipy_wis_ci": scipy_ci}
                line += (f", scipy.stats.bootstrap {theirs:8.3f} s, x{theirs / ours:.1f}; wis 95% "
                         f"{mcrl_ci[0]:.4f}..{mcrl_ci[1]:.4f} (mcrl) {scipy_ci[0]:.4f}..{scipy_ci[1]:.4f} (scipy)")
            else:
                line += f", scipy not run (its BCa jackknife is n^2 = {n * n:.1e} episode evaluations)"
            rows.append(row)
            print(line, flush=True)
    document = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": default_threads()},
                "date": time.strftime("%Y-%m-%d"), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")


if __name__ == "__main__":
    main()
