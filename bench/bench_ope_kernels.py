"""Speed of the off-policy estimator kernels against the naive pure-Python reference (issue 3, section 7).

Run: .venv/bin/python bench/bench_ope_kernels.py [--quick] [--out FILE.json]

For random in-memory logs of several episode lengths it times, on one core:

* ``weights + returns, all estimators``: one pass of :func:`mcrl.ope._estimators.weighted_sums_kernel` (log-space
  weights, per-step normalisers, returns and the doubly robust corrections with a Q model) plus
  :func:`~mcrl.ope._estimators.values_kernel` (the seven estimates from the sums);
* ``per-episode terms``: :func:`~mcrl.ope._estimators.episode_terms_kernel` (contributions and pseudo-values, for
  t / Bernstein / HCOPE intervals);
* the naive reference (:func:`twins.ope_reference.estimates_reference`, all seven estimators) on the first
  episodes of the same arrays, with the compiled pass on exactly those episodes for the ratio.

Each timing is the best of a few repeats (the machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from mcrl._core.spaces import StateSpace
from mcrl.episodes._batch import EpisodeBatch
from mcrl.ope._data import OffPolicyBatch
from mcrl.ope._estimators import KernelInputs, values_kernel, weighted_sums_kernel
from mcrl.ope._names import ESTIMATORS
from twins.ope_reference import estimates_reference

N_STATES, N_ACTIONS = 1000, 4
MEAN_LENGTHS = (1.5, 10.0, 100.0)


def random_logs(n_steps: int, mean_length: float, seed: int) -> tuple[OffPolicyBatch, np.ndarray]:
    """Episodes with geometric lengths (mean ``mean_length``), uniform behaviour over 4 actions, a random
    target policy table and a random Q model."""
    rng = np.random.default_rng(seed)
    lengths = rng.geometric(1.0 / mean_length, size=int(2 * n_steps / mean_length) + 10)
    lengths = lengths[: np.searchsorted(np.cumsum(lengths), n_steps) + 1]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    n = int(offsets[-1])
    state = rng.integers(0, N_STATES, n)
    action = rng.integers(0, N_ACTIONS, n)
    reward = rng.normal(size=n)
    terminated = np.zeros(n, bool)
    terminated[offsets[1:] - 1] = True
    episodes = EpisodeBatch(offsets, state, action, reward, terminated, np.zeros(n, bool),
                            np.full(n, np.log(1.0 / N_ACTIONS)), StateSpace.discrete(N_STATES), N_ACTIONS)
    probs = rng.dirichlet(np.full(N_ACTIONS, 5.0), N_STATES)
    target_logp = np.log(probs[state, action])
    return OffPolicyBatch(episodes, target_logp, probs, "random"), rng.normal(size=(N_STATES, N_ACTIONS))


def best_of(repeats: int, function) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def all_estimates(inputs: KernelInputs, counts: np.ndarray, table: np.ndarray, totals: np.ndarray,
                  work: list[np.ndarray], out: np.ndarray) -> None:
    weighted_sums_kernel(*inputs.pass_args(), counts, inputs.gamma, inputs.log_clip, inputs.log_cap,
                         inputs.with_dr, table, totals)
    values_kernel(table, totals, *work, out)


def compiled_seconds(inputs: KernelInputs, repeats: int) -> float:
    counts = np.ones(inputs.n_episodes)
    table, totals = np.empty((inputs.max_length, 8)), np.zeros(1)
    work, out = [np.empty(inputs.max_length) for _ in range(3)], np.empty(len(ESTIMATORS))
    all_estimates(inputs, counts, table, totals, work, out)  # compile / load from cache
    return best_of(repeats, lambda: all_estimates(inputs, counts, table, totals, work, out))


def first_episodes(data: OffPolicyBatch, n_steps: int) -> OffPolicyBatch:
    e = data.episodes
    k = int(np.searchsorted(e.offsets, n_steps))
    rows = int(e.offsets[k])
    episodes = EpisodeBatch(e.offsets[: k + 1], e.state[:rows], e.action[:rows], e.reward[:rows],
                            e.terminated[:rows], e.truncated[:rows], e.behavior_logp[:rows], e.state_space,
                            e.n_actions)
    return OffPolicyBatch(episodes, data.target_logp[:rows], data.target_probs, data.target_name)


def run(n_steps: int, reference_steps: int, repeats: int) -> list[dict]:
    rows = []
    for mean_length in MEAN_LENGTHS:
        data, q = random_logs(n_steps, mean_length, seed=3)
        inputs = KernelInputs.of(data, 1.0, np.inf, np.inf, q)
        seconds = compiled_seconds(inputs, repeats)
        terms_seconds = best_of(repeats, inputs.terms)
        small = first_episodes(data, reference_steps)
        small_inputs = KernelInputs.of(small, 1.0, np.inf, np.inf, q)
        small_seconds = compiled_seconds(small_inputs, repeats)
        reference_seconds = best_of(1, lambda small=small, q=q: estimates_reference(small, q_model=q))
        row = {
            "mean_length": mean_length,
            "n_steps": data.episodes.n_steps,
            "n_episodes": data.episodes.n_episodes,
            "compiled_steps_per_second": data.episodes.n_steps / seconds,
            "terms_steps_per_second": data.episodes.n_steps / terms_seconds,
            "reference_n_steps": small.episodes.n_steps,
            "reference_steps_per_second": small.episodes.n_steps / reference_seconds,
            "compiled_same_arrays_steps_per_second": small.episodes.n_steps / small_seconds,
        }
        row["speedup_over_reference"] = row["compiled_same_arrays_steps_per_second"] / row[
            "reference_steps_per_second"]
        rows.append(row)
        print(f"mean length {mean_length:>5}: all estimators {row['compiled_steps_per_second'] / 1e6:7.1f} M steps/s"
              f" ({row['n_steps']:,} steps); per-episode terms {row['terms_steps_per_second'] / 1e6:6.1f} M steps/s;"
              f" naive reference {row['reference_steps_per_second'] / 1e3:6.1f} k steps/s on the first "
              f"{row['reference_n_steps']:,} steps, where compiled runs "
              f"{row['compiled_same_arrays_steps_per_second'] / 1e6:.1f} M steps/s: "
              f"{row['speedup_over_reference']:,.0f}x", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 million steps instead of 20 million")
    parser.add_argument("--out", help="write the figures to this JSON file")
    args = parser.parse_args()
    n_steps = 2_000_000 if args.quick else 20_000_000
    rows = run(n_steps, reference_steps=20_000, repeats=3 if args.quick else 5)
    if args.out:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
                "threads": 1}
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
