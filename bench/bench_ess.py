"""Time and peak memory of the effective sample size of long series: FFT lengths of 2, 3 and 5 against powers of 2.

.venv/bin/python bench/bench_ess.py [--sizes 10000000,16777217]

Each size runs in a fresh process (peak RSS is per process), twice: :func:`~mcrl.diagnostics.effective_sample_size`
as it is, and the same with its FFT padded to the next power of two (how it was until 2026-12-22), alternating.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np
from mcrl.diagnostics import _convergence

n, padding = int(sys.argv[1]), sys.argv[2]
if padding == "power-of-two":
    _convergence.smooth_size = lambda m: 1 << max(m - 1, 0).bit_length()
x = np.random.default_rng(0).standard_normal(n)
start = time.perf_counter()
ess = _convergence.effective_sample_size(x)
seconds = time.perf_counter() - start
print(json.dumps({"n": n, "padding": padding, "seconds": seconds, "ess": ess,
                  "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000000,16777217")
    args = parser.parse_args()
    print("| n | FFT length | seconds | peak RSS | ESS |")
    print("|---|---|---|---|---|")
    for n in (int(size) for size in args.sizes.split(",")):
        for padding in ("2-3-5", "power-of-two"):
            out = subprocess.run([sys.executable, "-c", CHILD, str(n), padding], capture_output=True, text=True,
                                 check=True).stdout
            row = json.loads(out)
            print(f"| {n:,} | {padding} | {row['seconds']:.2f} | {row['peak_gb']:.2f} GB | {row['ess']:,.0f} |")


if __name__ == "__main__":
    main()
