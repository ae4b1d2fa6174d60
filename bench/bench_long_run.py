"""Long control runs in flat memory (issue 4, section 5): MC exploring starts on Blackjack-v1 for 1M, 10M and 100M
episodes, recorded with ``run_dir`` and checkpoints, with the process's resident memory sampled over each run.

Run: .venv/bin/python bench/bench_long_run.py [--episodes 1000000,10000000,100000000] [--out FILE.json]

Each job runs in a fresh subprocess, which first plays a recorded run of 1,000 episodes (so numba's cached kernels,
pyarrow, scipy and the diagnostics are loaded in both jobs before anything is measured), then
samples its VmRSS (``/proc/self/status``) every 10 ms from a thread while it plays the job's episodes, and reports
the resident memory before the run, the largest sample during it and VmHWM (the kernel's high-water mark). Jobs:

* ``recorded``: ``mc_exploring_starts(..., run_dir=DIR, checkpoint_every=n // 10)`` (config.json, metrics per
  round, ten checkpoints written atomically, result.npz, diagnostics.json; no figures);
* ``plain``: ``mc_exploring_starts(...)`` without a record, the baseline the recorded figures are compared with.

Every job runs ``--repeats`` times (default 3, interleaved); the fastest time and the largest peak are reported.
Memory is flat when the peak during a 100M-episode run is the peak during a 1M-episode run (within a few MiB: the
learning curve is one entry per round, ``ceil(n / (8 x 262,144))`` rounds past 33M episodes, i.e. 48 at 100M).
The per-pair return moments are kept at round boundaries, at most 64 snapshots (thinned by 2 when full, and within
64 MiB), and the episode-length histogram has ``min(max_steps, 4096) + 2`` bins, so neither grows with the run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

JOB = r"""
import json, sys, threading, time
from pathlib import Path
from mcrl import make, mc_exploring_starts

def status(key):
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1]) / 1024.0
    return float("nan")

n, kind, run_dir = int(sys.argv[1]), sys.argv[2], sys.argv[3]
env = make("Blackjack-v1")
mc_exploring_starts(env, 1000, seed=0, run_dir=Path(run_dir).with_name("warm-up"))  # loads every module a record uses
samples, done = [], threading.Event()

def sample():
    while not done.is_set():
        samples.append(status("VmRSS"))
        time.sleep(0.01)

before = status("VmRSS")
sampler = threading.Thread(target=sample, daemon=True)
sampler.start()
start = time.perf_counter()
options = {"run_dir": run_dir, "checkpoint_every": n // 10} if kind == "recorded" else {}
result = mc_exploring_starts(env, n, seed=1, **options)
seconds = time.perf_counter() - start
done.set()
sampler.join()
rows = None
if kind == "recorded":
    import pyarrow.parquet as pq
    rows = pq.read_metadata(Path(run_dir) / "metrics.parquet").num_rows
print(json.dumps({"episodes": n, "job": kind, "seconds": seconds, "episodes_per_second": n / seconds,
                  "rss_before_mib": before, "rss_peak_during_mib": max(samples, default=before),
                  "vm_hwm_mib": status("VmHWM"), "rss_samples": len(samples),
                  "curve_length": int(len(result.curve_return)), "metrics_rows": rows,
                  "moment_snapshots": int(len(result.checkpoint_episodes)),
                  "length_histogram_bins": int(len(result.length_histogram)),
                  "round_size": result.settings["round_size"]}))
"""


def run_job(n: int, kind: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="mcrl-long-run-") as tmp:
        proc = subprocess.run([sys.executable, "-c", JOB, str(n), kind, str(Path(tmp) / "run")], capture_output=True,
                              text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", default="1000000,10000000,100000000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "long_run.json")
    args = parser.parse_args()
    sizes = [int(x) for x in args.episodes.split(",")]
    jobs = []
    for n in sizes:
        runs = {kind: [] for kind in ("recorded", "plain")}
        for _ in range(args.repeats):
            for kind in runs:
                runs[kind].append(run_job(n, kind))
        for kind, repeats in runs.items():
            job = min(repeats, key=lambda j: j["seconds"]) | {
                "rss_peak_during_mib": max(j["rss_peak_during_mib"] for j in repeats),
                "vm_hwm_mib": max(j["vm_hwm_mib"] for j in repeats), "repeats": len(repeats)}
            jobs.append(job)
            print(f"{n:>12,} {kind:>9}: {job['seconds']:7.2f} s ({job['episodes_per_second'] / 1e6:5.1f} M eps/s), "
                  f"RSS {job['rss_before_mib']:6.1f} MiB before, peak {job['rss_peak_during_mib']:6.1f} MiB during "
                  f"(VmHWM {job['vm_hwm_mib']:6.1f}), curve {job['curve_length']} rounds", flush=True)
    recorded = {j["episodes"]: j for j in jobs if j["job"] == "recorded"}
    smallest, largest = recorded[min(sizes)], recorded[max(sizes)]
    growth = largest["rss_peak_during_mib"] - smallest["rss_peak_during_mib"]
    print(f"peak RSS growth from {min(sizes):,} to {max(sizes):,} episodes (recorded): {growth:+.1f} MiB")
    document = {"date": datetime.date.today().isoformat(), "machine": platform.platform(), "jobs": jobs,
                "peak_rss_growth_mib": growth}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
