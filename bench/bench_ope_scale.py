"""Off-policy evaluation at scale: a 100-million-step Parquet log evaluated end to end in bounded memory (issue 3,
section 7), side by side with the in-memory path on a smaller log.

Run: .venv/bin/python bench/bench_ope_scale.py [--quick] [--steps N] [--memory-steps N] [--out FILE.json]

The logs come from :func:`mcrl.simulate` on a synthetic tabular MDP (:func:`bench_mdp`: 1,000 states, 4 actions,
each step ends the episode with probability 1/100, so episodes last 100 steps on average) under a random
behaviour policy, written with mcrl's own Parquet layout (:func:`mcrl.logs._parquet.episode_table` and the writer's
encodings) in row groups of 2^20 rows. They are cached under ``--dir`` (default /tmp/mcrl-bench-ope-scale) and
regenerated only when missing or written with other settings. The target is another random policy close to the
behaviour, and its exact value (:func:`mcrl.evaluate_policy`) is printed beside the estimates.

Every measurement runs ``--repeats`` times (default 3, the jobs interleaved; the fastest is reported, with the
largest peak RSS) in a fresh subprocess that first evaluates a tiny log (so numba's cached kernels are loaded),
then times one job and reports its own peak RSS (VmHWM, see :func:`peak_rss_mib`; it includes the interpreter,
numpy, pyarrow, scipy and numba, about 270 MiB before any log is read):

* ``stream, 1 pass``: :func:`mcrl.ope._streaming.evaluate_log` with ois, wis, pdis (+ all streaming diagnostics);
* ``stream, all estimators``: ois, wis, pdis, wpdis, dr, wdr with a fitted Q (Q fit + estimates + the wpdis / wdr
  intervals: 3 passes, the later two over the spill);
* ``reader only``: iterating :func:`mcrl.ope._loading.iter_evaluation_chunks` and nothing else;
* ``pyarrow decode only``: ``ParquetFile.iter_batches`` and ``to_numpy`` of every column (no checks);
* ``pyarrow decode only (read_row_group)``: ``ParquetFile.read_row_group`` (columns decoded in parallel) and
  ``to_numpy`` of every column, the baseline the end-to-end figures are given as ratios of (the reader reads
  every column of this log: both behaviour columns, whose agreement it checks);
* with ``--pre-buffer-rows``, jobs with ``pre_buffer=False`` patched in (:func:`without_pre_buffer`; the reader
  has opened files so since commit d7b2af5);
* ``in memory``: :func:`~mcrl.ope._loading.load_for_evaluation`, :func:`~mcrl.ope._intervals.evaluate_estimators`
  (``ci="t"``) and :func:`~mcrl.ope._diagnostics.diagnose`, on the smaller log, with the streaming and compute-only
  figures on the same log;
* on the smaller log, side by side: ``evaluate_log`` (its fused first pass, ``scan_stream_kernel``) against the
  same statistics through the separate kernels (:func:`separate_kernels`: the reader's chunks, then
  ``stream_kernel`` and ``behavior_pairs_kernel``), for one pass and for all six estimators; the same log without
  ``behavior_prob`` (:func:`logp_only_log`: one behaviour column, no agreement check) with its own decode
  baseline; and the writer settings of :func:`encoding_variants` (bytes per row, decode CPU and wall ns per row).

Every job also reports its CPU time per step (``time.process_time``, all threads): on a shared machine the wall
times move with the other jobs' load, the CPU time much less.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

N_STATES, N_ACTIONS = 1000, 4
END_PROBABILITY = 0.01
ROW_GROUP_ROWS = 1 << 20
GENERATION_BLOCK_EPISODES = 40_000
LOG_VERSION = "ope-scale/2"  # 2: columns without nulls written as required
"""Part of the cache tag of the logs: change it when the MDP or the behaviour policy changes."""
ALL_ESTIMATORS = ("ois", "wis", "pdis", "wpdis", "dr", "wdr")
ONE_PASS_ESTIMATORS = ("ois", "wis", "pdis")


# --------------------------------------------------------------------------------------------------- the logs


def bench_mdp_arrays(seed: int) -> dict[str, np.ndarray]:
    """The random tables of the benchmark MDP and its two policies, from ``seed`` (spawned streams).

    From state ``s`` action ``a`` leads to ``next_state[s, a]`` with reward ``reward[s, a]`` (probability 0.99), or
    ends the episode with reward ``reward[s, a] + 1`` (0.01). Behaviour ``b = 0.8 Dirichlet(2) + 0.05`` per state
    (every probability at least 0.05); target ``pi = 0.95 b + 0.05 Dirichlet(1)``, close enough that the weights
    of 100-step episodes stay usable.
    """
    from mcrl._core.rng import spawn_generators

    g_next, g_reward, g_behavior, g_target = spawn_generators(seed, 4)
    behavior = 0.8 * g_behavior.dirichlet(np.full(N_ACTIONS, 2.0), N_STATES) + 0.2 / N_ACTIONS
    target = 0.95 * behavior + 0.05 * g_target.dirichlet(np.full(N_ACTIONS, 1.0), N_STATES)
    return {"next_state": g_next.integers(0, N_STATES, (N_STATES, N_ACTIONS)),
            "reward": np.round(g_reward.normal(size=(N_STATES, N_ACTIONS)), 3), "behavior": behavior,
            "target": target}


def bench_mdp(seed: int):
    """``(env, behaviour policy, target policy)`` of :func:`bench_mdp_arrays`, starting uniformly over states."""
    from mcrl import TabularPolicy
    from mcrl._core.spaces import StateSpace
    from mcrl.envs._base import Environment
    from mcrl.envs._tabular import TabularMDP

    x = bench_mdp_arrays(seed)
    outcomes = [[[(1 - END_PROBABILITY, int(x["next_state"][s, a]), float(x["reward"][s, a]), False),
                  (END_PROBABILITY, s, float(x["reward"][s, a]) + 1.0, True)] for a in range(N_ACTIONS)]
                for s in range(N_STATES)]
    model = TabularMDP.from_outcomes(outcomes, np.full(N_STATES, 1.0 / N_STATES))
    space = StateSpace.discrete(N_STATES)
    env = Environment("bench/ope-scale", {}, space, N_ACTIONS, kernel_params=model.kernel_params(), model=model)
    defined = np.ones(N_STATES, bool)
    return env, TabularPolicy(x["behavior"], defined, space, "behaviour"), TabularPolicy(x["target"], defined,
                                                                                         space, "target")


def writer_options() -> dict:
    """The Parquet encodings of mcrl's writer (:func:`mcrl.logs._parquet.parquet_encodings`) for the log's columns."""
    from mcrl.logs._parquet import parquet_encodings

    names = ["episode_id", "t", "state", "action", "reward", "terminated", "truncated", "behavior_prob",
             "behavior_logp"]
    return parquet_encodings(names)


def log_tag(n_steps: int, seed: int) -> str:
    return json.dumps({"version": LOG_VERSION, "n_steps": n_steps, "seed": seed, "row_group": ROW_GROUP_ROWS,
                       "writer": writer_options()})


def cached_log(path: Path, n_steps: int, seed: int) -> tuple[Path, float]:
    """The log at ``path`` (written unless a log with the same settings is there); seconds spent writing."""
    import pyarrow.parquet as pq

    tag = log_tag(n_steps, seed)
    if path.exists():
        metadata = pq.read_schema(path).metadata or {}
        if metadata.get(b"mcrl-bench", b"").decode() == tag:
            return path, 0.0
    start = time.perf_counter()
    write_log(path, n_steps, seed, tag)
    return path, time.perf_counter() - start


def write_log(path: Path, n_steps: int, seed: int, tag: str) -> None:
    """Simulate blocks of episodes until ``n_steps`` steps (the last episode cut to fit) and write them."""
    import pyarrow.parquet as pq

    from mcrl import simulate
    from mcrl.episodes._batch import EpisodeBatch
    from mcrl.logs._parquet import episode_table

    env, behavior, _ = bench_mdp(seed)
    root = np.random.SeedSequence(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    written, first_id, writer = 0, 0, None
    try:
        while written < n_steps:
            (block_seed,) = root.spawn(1)
            e = simulate(env, behavior, GENERATION_BLOCK_EPISODES, seed=block_seed)
            e = first_steps(e, n_steps - written)
            e = EpisodeBatch(e.offsets, e.state, e.action, e.reward, e.terminated, e.truncated, e.behavior_logp,
                             e.state_space, e.n_actions, first_id + np.arange(e.n_episodes))
            table = episode_table(e, env_id=env.id)
            if writer is None:
                schema = table.schema.with_metadata({**table.schema.metadata, b"mcrl-bench": tag.encode()})
                writer = pq.ParquetWriter(partial, schema, **writer_options())
            writer.write_table(table.cast(writer.schema), row_group_size=ROW_GROUP_ROWS)
            written += e.n_steps
            first_id += e.n_episodes
            print(f"\r  writing {path.name}: {written / 1e6:.0f}M of {n_steps / 1e6:.0f}M steps", end="", flush=True)
    finally:
        if writer is not None:
            writer.close()
    print()
    partial.replace(path)


def logp_only_log(path: Path) -> Path:
    """The log at ``path`` without its ``behavior_prob`` column (so with one behaviour column, no agreement check),
    beside it, written once per version of ``path`` (same row groups and encodings)."""
    import pyarrow.parquet as pq

    from mcrl.logs._parquet import parquet_encodings

    target = path.with_name(path.stem + "_logp.parquet")
    tag = (pq.read_schema(path).metadata or {}).get(b"mcrl-bench", b"")
    if target.exists() and (pq.read_schema(target).metadata or {}).get(b"mcrl-bench", b"") == tag:
        return target
    source = pq.ParquetFile(path, pre_buffer=False)
    names = [name for name in source.schema_arrow.names if name != "behavior_prob"]
    partial = target.with_suffix(".partial")
    with pq.ParquetWriter(partial, source.schema_arrow.remove(source.schema_arrow.get_field_index("behavior_prob")),
                          **parquet_encodings(names)) as writer:
        for k in range(source.num_row_groups):
            writer.write_table(source.read_row_group(k, columns=names), row_group_size=ROW_GROUP_ROWS)
    partial.replace(target)
    return target


def first_steps(e, n_steps: int):
    """The episodes of ``e`` within its first ``n_steps`` steps, the last one cut (flagged truncated) to fit."""
    from mcrl.episodes._batch import EpisodeBatch

    if e.n_steps <= n_steps:
        return e
    k = int(np.searchsorted(e.offsets, n_steps, side="left"))
    offsets = np.concatenate([e.offsets[:k], [n_steps]])
    terminated, truncated = e.terminated[:n_steps].copy(), e.truncated[:n_steps].copy()
    if e.offsets[k] != n_steps:
        terminated[-1], truncated[-1] = False, True
    return EpisodeBatch(offsets, e.state[:n_steps], e.action[:n_steps], e.reward[:n_steps], terminated, truncated,
                        e.behavior_logp[:n_steps], e.state_space, e.n_actions)


# ----------------------------------------------------------------------------------------- measured children


def peak_rss_mib() -> float:
    """This process's peak resident set (VmHWM). ``getrusage(RUSAGE_SELF).ru_maxrss`` would do, but Linux carries
    the parent's peak over ``fork`` + ``exec`` into it, and the parent holds the generated logs' memory."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def without_pre_buffer() -> None:
    """Open Parquet files with ``pre_buffer=False`` in this process (the reader's fix proposed in
    docs/ope-scale.md): pyarrow 26's default pre-buffers the column chunks of every row group that
    ``iter_batches`` will read, so its memory grows with the file."""
    import pyarrow.parquet as pq

    import mcrl.logs._parquet

    opened = mcrl.logs._parquet._parquet_file

    def patched(file):
        opened(file)  # the reader's own checks and errors
        return pq.ParquetFile(file, pre_buffer=False)

    mcrl.logs._parquet._parquet_file = patched


def child(job: str, path: str, seed: int, chunk_rows: int, warmup: str) -> dict:
    """One measured job in this (fresh) process; ``JOB+nopre`` runs ``JOB`` with :func:`without_pre_buffer`."""
    from mcrl.ope._streaming import evaluate_log

    job, _, patch = job.partition("+")
    pre_buffer = patch != "nopre"
    if not pre_buffer:
        without_pre_buffer()

    _, _, target = bench_mdp(seed)
    # numba's cached kernels are loaded here, for both paths (the fused first pass serves one-pass evaluations
    # only) and for the measured log's behaviour columns (a log without behavior_prob is another specialisation).
    import pyarrow.parquet as pq

    if "behavior_prob" not in pq.read_schema(path).names:
        warmup = str(logp_only_log(Path(warmup)))
    for estimators in (ONE_PASS_ESTIMATORS, ALL_ESTIMATORS):
        evaluate_log(warmup, target, estimators, chunk_rows=chunk_rows)
    start, cpu_start = time.perf_counter(), time.process_time()
    out: dict = {}
    if job.startswith("stream"):
        estimators = ONE_PASS_ESTIMATORS if job == "stream-1" else ALL_ESTIMATORS
        result = evaluate_log(path, target, estimators, chunk_rows=chunk_rows)
        out |= {"n_steps": result.n_steps, "n_episodes": result.n_episodes, "passes": result.passes,
                "statistics_bytes": result.statistics_nbytes, "ess": result.diagnostics.ess,
                "estimates": {name: {"value": e.value, "standard_error": e.standard_error, "ci": list(e.ci)}
                              for name, e in result.estimates.items()}}
    elif job.startswith("separate"):
        out |= separate_kernels(path, target, ONE_PASS_ESTIMATORS if job == "separate-1" else ALL_ESTIMATORS,
                                chunk_rows)
    elif job == "encodings":
        out |= encodings(path)
    elif job == "read":
        from mcrl.ope._loading import iter_evaluation_chunks

        n = 0
        for chunk in iter_evaluation_chunks(path, target, chunk_rows=chunk_rows):
            n += chunk.episodes.n_steps
        out["n_steps"] = n
    elif job == "decode":
        import pyarrow.parquet as pq

        n = 0
        for batch in pq.ParquetFile(path, pre_buffer=pre_buffer).iter_batches(batch_size=chunk_rows):
            for column in batch.columns:
                column.to_numpy(zero_copy_only=False)
            n += batch.num_rows
        out["n_steps"] = n
    elif job == "decode-rg":
        import pyarrow.parquet as pq

        parquet, n = pq.ParquetFile(path, pre_buffer=False), 0
        for k in range(parquet.metadata.num_row_groups):
            table = parquet.read_row_group(k, use_threads=True)
            for column in table.columns:
                column.to_numpy()
            n += table.num_rows
        out["n_steps"] = n
    elif job == "memory":
        out |= in_memory(path, target, chunk_rows, start)
    out["seconds"] = time.perf_counter() - start
    out["cpu_seconds"] = time.process_time() - cpu_start
    out["peak_rss_mib"] = peak_rss_mib()
    return out


def separate_kernels(path: str, target, estimators, chunk_rows: int) -> dict:
    """``evaluate_log``'s first pass as it was before the fused kernel: the reader's chunks (scan, decoded columns,
    ``log_ratio``) read ahead in a thread, then ``stream_kernel`` and ``behavior_pairs_kernel`` on each."""
    import tempfile

    from mcrl._core.threads import prefetched
    from mcrl.ope._loading import iter_evaluation_chunks
    from mcrl.ope._streaming import stream_statistics

    stats = stream_statistics(prefetched(iter_evaluation_chunks(path, target, chunk_rows=chunk_rows)), estimators,
                              spill_dir=tempfile.gettempdir())
    return {"n_steps": stats.n_steps, "passes": stats.passes,
            "estimates": {name: {"value": e.value, "standard_error": e.standard_error, "ci": list(e.ci)}
                          for name, e in stats.estimates().items()}}


def encoding_variants(names: list[str]) -> dict[str, dict]:
    """Writer settings compared by :func:`encodings`: mcrl's (:func:`mcrl.logs._parquet.parquet_encodings`, columns
    without nulls required), the ones before it (every column nullable; ``t`` dictionary-encoded), other codecs, no
    dictionary for the floats, and narrower integer types."""
    from mcrl.logs._parquet import parquet_encodings

    ours = parquet_encodings(names)
    dictionary_t = {"nullable": True, "use_dictionary": [n for n in names if n != "episode_id"],
                    "column_encoding": {"episode_id": "DELTA_BINARY_PACKED"}, "compression": "snappy"}
    plain_floats = {**ours, "use_dictionary": [n for n in ours["use_dictionary"] if n in ("state", "action")]}
    return {"mcrl (required columns, snappy, episode_id and t delta, rest dictionary)": ours,
            "every column nullable (the writer before)": {**ours, "nullable": True},
            "t dictionary-encoded (the writer before that)": dictionary_t,
            "codec none": {**ours, "compression": "none"}, "codec lz4": {**ours, "compression": "lz4"},
            "codec zstd": {**ours, "compression": "zstd"},
            "floats without dictionary": plain_floats,
            "int32 t, int16 state, int8 action (cast to int64 on reading)": {**ours, "narrow": True}}


def encodings(path: str, row_groups: int = 4, repeats: int = 5) -> dict:
    """Per writer setting (:func:`encoding_variants`): bytes per row and the decode time per row (CPU and wall, the
    best of ``repeats``) of ``read_row_group`` + ``to_numpy`` of every column, on the first ``row_groups`` row
    groups of the log rewritten with that setting; narrow types are cast to int64 as the reader does."""
    import tempfile

    import pyarrow as pa
    import pyarrow.parquet as pq

    source = pq.ParquetFile(path, pre_buffer=False)
    table = pa.concat_tables([source.read_row_group(k) for k in range(min(row_groups, source.num_row_groups))])
    narrow_types = {"t": pa.int32(), "state": pa.int16(), "action": pa.int8()}
    narrow = pa.table({name: table.column(name).cast(narrow_types.get(name, table.schema.field(name).type))
                       for name in table.column_names})
    out = {}
    with tempfile.TemporaryDirectory() as folder:
        files = {}
        for label, options in encoding_variants(table.column_names).items():
            options = dict(options)
            written = narrow if options.pop("narrow", False) else table
            if options.pop("nullable", False):
                written = written.cast(pa.schema([field.with_nullable(True) for field in written.schema]))
            files[label] = Path(folder) / f"{len(files)}.parquet"
            pq.write_table(written, files[label], row_group_size=ROW_GROUP_ROWS, **options)
        best = {label: (math.inf, math.inf) for label in files}
        for _ in range(repeats):  # interleaved
            for label, file in files.items():
                wall, cpu = time.perf_counter(), time.process_time()
                parquet = pq.ParquetFile(file, pre_buffer=False)
                for k in range(parquet.num_row_groups):
                    for column in parquet.read_row_group(k, use_threads=True).columns:
                        (column.cast(pa.int64()) if pa.types.is_integer(column.type) else column).to_numpy()
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                best[label] = (min(best[label][0], cpu), min(best[label][1], wall))
        for label, file in files.items():
            out[label] = {"bytes_per_row": file.stat().st_size / table.num_rows,
                          "cpu_ns_per_row": best[label][0] / table.num_rows * 1e9,
                          "wall_ns_per_row": best[label][1] / table.num_rows * 1e9}
    return {"n_steps": table.num_rows, "encodings": out}


def in_memory(path: str, target, chunk_rows: int, start: float) -> dict:
    """The in-memory path, then the streaming statistics alone over the loaded log cut into chunks (no reading)."""
    from mcrl.ope._diagnostics import diagnose
    from mcrl.ope._estimators import subset
    from mcrl.ope._intervals import evaluate_estimators
    from mcrl.ope._loading import load_for_evaluation
    from mcrl.ope._streaming import stream_statistics

    data = load_for_evaluation(path, target, chunk_rows=chunk_rows).data
    loaded = time.perf_counter()
    estimates = evaluate_estimators(data, ALL_ESTIMATORS, ci="t")
    diagnose(data)
    done = time.perf_counter()
    e = data.episodes
    cuts = np.unique(np.concatenate([np.searchsorted(e.offsets, np.arange(0, e.n_steps, chunk_rows)),
                                     [e.n_episodes]]))
    chunks = [subset(data, np.arange(lo, hi)) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]
    compute = {}
    for label, estimators in (("1", ONE_PASS_ESTIMATORS), ("all", ALL_ESTIMATORS)):
        begin = time.perf_counter()
        stats = stream_statistics(chunks, estimators, spill_dir=None)
        compute[label] = {"seconds": time.perf_counter() - begin, "passes": stats.passes}
    return {"n_steps": e.n_steps, "n_episodes": e.n_episodes, "load_seconds": loaded - start,
            "estimate_seconds": done - loaded, "compute_only": compute, "seconds_override": done - start,
            "estimates": {name: {"value": x.value, "standard_error": x.standard_error, "ci": list(x.ci)}
                          for name, x in estimates.items()}}


def run_child(job: str, path: Path, args) -> dict:
    """One run of ``job`` in a fresh process."""
    command = [sys.executable, __file__, "--child", job, "--log", str(path), "--seed", str(args.seed),
               "--chunk-rows", str(args.chunk_rows), "--warmup", str(args.warmup)]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        raise SystemExit(f"{job} failed:\n{completed.stderr}")
    out = json.loads(completed.stdout.strip().splitlines()[-1])
    if "seconds_override" in out:
        out["seconds"] = out.pop("seconds_override")
    return out


def fastest(runs: list[dict]) -> dict:
    """The fastest run (the machine is shared), with every run's seconds and the largest peak RSS."""
    best = dict(min(runs, key=lambda r: r["seconds"]))
    best["all_seconds"] = [r["seconds"] for r in runs]
    best["peak_rss_mib"] = max(r["peak_rss_mib"] for r in runs)
    best["steps_per_second"] = best["n_steps"] / best["seconds"]
    best["cpu_ns_per_step"] = min(r["cpu_seconds"] for r in runs) / best["n_steps"] * 1e9
    return best


# ------------------------------------------------------------------------------------------------------- main


def exact_value(seed: int) -> float:
    import mcrl

    env, _, target = bench_mdp(seed)
    return float(mcrl.evaluate_policy(env.model, target).start_value)


def table_row(label: str, steps: int, r: dict, base: dict | None = None) -> str:
    ratio = f"{r['steps_per_second'] / base['steps_per_second']:>6.2f}" if base else ""
    return (f"{label:<44} {steps / 1e6:>6.0f}M {r.get('passes', ''):>6} {r['seconds']:>8.1f} "
            f"{r['steps_per_second'] / 1e6:>9.1f} {r['cpu_ns_per_step']:>8.1f} {r['peak_rss_mib']:>9.0f} {ratio}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10M and 2M steps instead of 100M and 10M")
    parser.add_argument("--steps", type=float, help="steps of the large log (default 1e8)")
    parser.add_argument("--memory-steps", type=float, help="steps of the in-memory log (default 1e7)")
    parser.add_argument("--chunk-rows", type=int, default=None, help="rows per chunk (default: evaluate_log's)")
    parser.add_argument("--dir", default="/tmp/mcrl-bench-ope-scale", help="where the logs are cached")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each job; the fastest is reported")
    parser.add_argument("--out", help="write the figures to this JSON file")
    parser.add_argument("--pre-buffer-rows", action="store_true",
                        help="also run the jobs with pre_buffer=False patched in (the reader has it since d7b2af5)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--log", help=argparse.SUPPRESS)
    parser.add_argument("--warmup", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.chunk_rows is None:
        from mcrl.ope._streaming import STREAM_CHUNK_ROWS

        args.chunk_rows = STREAM_CHUNK_ROWS
    if args.child:
        print(json.dumps(child(args.child, args.log, args.seed, args.chunk_rows, args.warmup)))
        return
    big = int(args.steps or (1e7 if args.quick else 1e8))
    small = int(args.memory_steps or (2e6 if args.quick else 1e7))
    folder = Path(args.dir)
    args.warmup, _ = cached_log(folder / "warmup.parquet", 20_000, args.seed)
    big_path, big_write = cached_log(folder / f"log_{big // 10**6}M.parquet", big, args.seed)
    small_path, small_write = cached_log(folder / f"log_{small // 10**6}M.parquet", small, args.seed + 1)
    print(f"logs in {folder}: {big_path.name} ({big_path.stat().st_size / 2**30:.2f} GiB"
          f"{f', written in {big_write:.0f} s' if big_write else ', cached'}), {small_path.name}")

    logp_path = logp_only_log(small_path)
    jobs = [("stream-1", big_path), ("stream-all", big_path), ("read", big_path), ("decode", big_path),
            ("decode-rg", big_path), ("memory", small_path), ("stream-1-small", small_path),
            ("stream-all-small", small_path), ("separate-1-small", small_path), ("separate-all-small", small_path),
            ("decode-rg-small", small_path), ("stream-1-logp-small", logp_path), ("decode-rg-logp-small", logp_path),
            ("encodings-small", small_path)]
    if args.pre_buffer_rows:
        jobs[4:4] = [("stream-1+nopre", big_path), ("read+nopre", big_path), ("decode+nopre", big_path)]
    runs: dict[str, list[dict]] = {job: [] for job, _ in jobs}
    for repeat in range(args.repeats):  # the jobs interleaved, so a busy spell of the machine hits all of them
        for job, path in jobs:
            runs[job].append(run_child(job.replace("-small", "").replace("-logp", ""), path, args))
            print(f"  run {repeat + 1}, {job}: {runs[job][-1]['seconds']:.1f} s", flush=True)
    rows = {job: fastest(job_runs) for job, job_runs in runs.items()}
    truth = exact_value(args.seed)

    base = rows["decode-rg"]
    print(f"\n{'':<44} {'steps':>7} {'passes':>6} {'seconds':>8} {'M steps/s':>9} {'CPU ns':>8} {'peak MiB':>9} "
          f"{'ratio to read_row_group decode':>6}")
    print(table_row("stream, ois/wis/pdis (evaluate_log)", big, rows["stream-1"], base))
    print(table_row("stream, all 6 with fitted Q", big, rows["stream-all"], base))
    print(table_row("reader only (iter_evaluation_chunks)", big, rows["read"], base))
    print(table_row("pyarrow decode only (iter_batches)", big, rows["decode"], base))
    print(table_row("pyarrow decode only (read_row_group)", big, rows["decode-rg"], base))
    if args.pre_buffer_rows:
        print("with pre_buffer=False patched in the measured process:")
        for job in ("stream-1+nopre", "read+nopre", "decode+nopre"):
            print(table_row(job, big, rows[job], base))
    small_base, logp_base = rows["decode-rg-small"], rows["decode-rg-logp-small"]
    print(f"on the {small / 1e6:.0f}M-step log: the fused first pass against the separate kernels, and a log with "
          "only behavior_logp (ratios to the decode of its own columns):")
    print(table_row("pyarrow decode only (read_row_group)", small, small_base, small_base))
    print(table_row("stream, ois/wis/pdis (fused first pass)", small, rows["stream-1-small"], small_base))
    print(table_row("stream, ois/wis/pdis (separate kernels)", small, rows["separate-1-small"], small_base))
    print(table_row("stream, all 6 (fused first pass)", small, rows["stream-all-small"], small_base))
    print(table_row("stream, all 6 (separate kernels)", small, rows["separate-all-small"], small_base))
    print(table_row("behavior_logp only: decode (read_row_group)", small, logp_base, logp_base))
    print(table_row("behavior_logp only: stream, ois/wis/pdis", small, rows["stream-1-logp-small"], logp_base))
    print(table_row("in memory: load + t + diagnose", small, rows["memory"], small_base))
    print("writer settings, on the first 4 row groups of the smaller log (decode = read_row_group + to_numpy):")
    for label, e in rows["encodings-small"]["encodings"].items():
        print(f"  {label:<62} {e['bytes_per_row']:5.2f} bytes/row  {e['cpu_ns_per_row']:5.1f} CPU ns/row  "
              f"{e['wall_ns_per_row']:5.1f} wall ns/row")
    memory = rows["memory"]
    print(f"  in memory on {small / 1e6:.0f}M steps: load {memory['load_seconds']:.1f} s, estimates + diagnostics "
          f"{memory['estimate_seconds']:.1f} s; streaming statistics alone on the loaded chunks: "
          + ", ".join(f"{k} estimators {small / v['seconds'] / 1e6:.0f}M steps/s ({v['passes']} passes)"
                      for k, v in memory["compute_only"].items()))
    print(f"\nexact value of the target: {truth:.5f}")
    for name, e in rows["stream-all"]["estimates"].items():
        print(f"  {name:>5}: {e['value']:.5f}  95% t interval [{e['ci'][0]:.5f}, {e['ci'][1]:.5f}]")
    if args.out:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor(),
                "cpus": os.cpu_count(), "load_average": os.getloadavg(),
                "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                "chunk_rows": args.chunk_rows, "log_bytes": big_path.stat().st_size, "seed": args.seed,
                "repeats": args.repeats, "command": " ".join(sys.argv)}
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "exact_value": truth, "big_steps": big, "small_steps": small, "rows": rows}, f,
                      indent=2)


if __name__ == "__main__":
    main()
