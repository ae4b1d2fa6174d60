"""The rounds a control run is played in: its configuration, the state it carries from one round boundary to the
next, and the merge of each round's stream blocks in block order (see :mod:`mcrl.control._tabular`).

A run is reproducible from its :class:`ControlConfig` alone, and :class:`RunState` at a round boundary is enough
to continue it bit for bit (what :mod:`mcrl.runs._checkpoints` saves).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._core.checks import check_gamma, check_optional_positive_int, check_positive_int
from mcrl._core.compiled import start_numba
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import SeedLike, Stream, spawn_streams
from mcrl._core.threads import default_threads, split_evenly, thread_pool
from mcrl.control._schedules import EpsilonSchedule
from mcrl.control._tabular import METHODS, BlockRunner, ControlResult, ReturnSums, compiled_block_runner, longest
from mcrl.envs._base import Environment, check_max_steps, resolve_backend
from mcrl.policies._tabular import deterministic_policy

MIN_ROUND_SIZE, MAX_ROUND_SIZE = 4096, 262144


MAX_SNAPSHOTS, SNAPSHOT_BUDGET = 64, 64 * 2**20
"""Per-pair return moments are kept at round boundaries: at most 64 snapshots and 64 MiB (fewer snapshots for large
tables, at least 4); when full every other one is dropped and the interval between snapshots doubles."""


def default_round_size(n_episodes: int, n_streams: int) -> int:
    """Episodes each stream block plays between two merges: about 16 rounds per run, within [4096, 262144].

    It depends only on the run's size, so results stay independent of the thread count. Short rounds cost
    thread hand-offs (below ~4096 episodes a round takes longer to schedule than to play); long rounds let the
    blocks drift apart between merges.
    """
    return max(MIN_ROUND_SIZE, min(MAX_ROUND_SIZE, n_episodes // (16 * n_streams)))


def snapshot_capacity(n_obs: int, n_actions: int) -> int:
    """How many per-pair moment snapshots ``[n_obs, n_actions, 3]`` a run keeps: at most :data:`MAX_SNAPSHOTS`
    and :data:`SNAPSHOT_BUDGET` bytes, an even number and at least 4."""
    fit = SNAPSHOT_BUDGET // (24 * n_obs * n_actions)
    return max(4, min(MAX_SNAPSHOTS, fit - fit % 2))


class RoundPlan(Sequence):
    """For each round, ``(counts, firsts)``: the episodes of each stream block and the global number of each
    block's first episode. Round ``k`` plays ``n_streams x round_size`` episodes from episode ``k n_streams
    round_size`` (the last one what is left), split evenly over the streams; a round is computed when asked for,
    so a plan of 10^15 episodes costs nothing (a list of its 4.8 x 10^8 rounds did not fit in memory). Slices
    are plans of their rounds; two plans are equal when their rounds are."""

    def __init__(self, n_episodes: int, n_streams: int, round_size: int, indices: range | None = None):
        self.n_episodes, self.n_streams, self.round_size = n_episodes, n_streams, round_size
        per_round = n_streams * round_size
        self.indices = range(-(-n_episodes // per_round)) if indices is None else indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return RoundPlan(self.n_episodes, self.n_streams, self.round_size, self.indices[k])
        done = self.indices[k] * self.n_streams * self.round_size
        counts = split_evenly(min(self.n_streams * self.round_size, self.n_episodes - done), self.n_streams)
        firsts = (done + np.concatenate([[0], np.cumsum(counts)[:-1]])).astype(int).tolist()
        return counts, firsts

    def __eq__(self, other) -> bool:
        return isinstance(other, Sequence) and len(self) == len(other) \
            and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None


def round_plan(n_episodes: int, n_streams: int, round_size: int) -> RoundPlan:
    """The rounds of a run (:class:`RoundPlan`)."""
    return RoundPlan(n_episodes, n_streams, round_size)


def play_rounds(runner: BlockRunner, sums: ReturnSums, streams: list[Stream], rounds: list, threads: int | None,
                previous: ReturnSums | None = None):
    """Yield ``(counts, parts)`` round by round, each block's increments in block order.

    Round ``k`` acts on a snapshot of the sums after rounds ``0..k-2`` (the caller merges each round before the
    next is asked for), so two rounds are in flight at once and the threads never wait at a merge; a stream's
    block waits for the same stream's block of the round before, whose generator it continues. The schedule is the
    same for any thread count, so the results are too. ``previous`` is the snapshot the first of ``rounds`` acts
    on (default: ``sums``, right for a run's round 0); a resumed run passes the sums before its last merge.
    """
    if not rounds:
        return
    threads = default_threads() if threads is None else threads

    def snapshot() -> ReturnSums:
        return ReturnSums(sums.num.copy(), sums.den.copy(), sums.visits)

    first_view = snapshot() if previous is None else ReturnSums(previous.num.copy(), previous.den.copy(), sums.visits)
    if threads <= 1:
        previous = first_view
        for counts, firsts in rounds:
            current = snapshot()  # the sums after the rounds before the one just played
            yield counts, [runner(previous, stream, count, first)
                           for stream, count, first in zip(streams, counts, firsts, strict=True) if count]
            previous = current
        return
    pool = thread_pool(threads)
    last: dict[int, Future] = {}

    def submit(k: int, view: ReturnSums) -> list[Future | None]:
        counts, firsts = rounds[k]
        futures = []
        for j, (stream, count, first) in enumerate(zip(streams, counts, firsts, strict=True)):
            if count:
                last[j] = pool.submit(after, last.get(j), runner, view, stream, count, first)
            futures.append(last[j] if count else None)
        return futures

    in_flight = [submit(0, first_view)]
    if len(rounds) > 1:
        in_flight.append(submit(1, snapshot()))
    for k, (counts, _) in enumerate(rounds):
        parts = [f.result() for f in in_flight.pop(0) if f is not None]
        yield counts, parts
        if k + 2 < len(rounds):
            in_flight.append(submit(k + 2, snapshot()))


def after(previous: Future | None, runner: BlockRunner, view: ReturnSums, stream: Stream, count: int, first: int):
    """Run one block once the same stream's previous block is done."""
    if previous is not None:
        previous.result()
    return runner(view, stream, count, first)


@dataclass(frozen=True)
class ControlConfig:
    """Everything a control run's result depends on (the thread count is not among it).

    ``seed`` is what :func:`mcrl._core.rng.spawn_streams` takes; ``max_steps``, ``backend`` and ``round_size`` are
    resolved (never None or ``"auto"``).
    """

    env_id: str
    env_options: dict
    method: str
    n_episodes: int
    seed: SeedLike
    gamma: float
    schedule: EpsilonSchedule
    max_steps: int
    backend: str
    n_streams: int
    round_size: int

    def to_dict(self) -> dict:
        schedule = {"kind": self.schedule.kind, "epsilon": self.schedule.epsilon, "scale": self.schedule.scale,
                    "floor": self.schedule.floor}
        return {"env_id": self.env_id, "env_options": dict(self.env_options), "method": self.method,
                "n_episodes": self.n_episodes, "seed": self.seed, "gamma": self.gamma, "schedule": schedule,
                "max_steps": self.max_steps, "backend": self.backend, "n_streams": self.n_streams,
                "round_size": self.round_size}

    @classmethod
    def from_dict(cls, d: dict) -> ControlConfig:
        return cls(d["env_id"], dict(d["env_options"]), d["method"], int(d["n_episodes"]), d["seed"],
                   float(d["gamma"]), EpsilonSchedule(**d["schedule"]), int(d["max_steps"]), d["backend"],
                   int(d["n_streams"]), int(d["round_size"]))

    def rounds(self) -> RoundPlan:
        return round_plan(self.n_episodes, self.n_streams, self.round_size)


def check_threads(threads) -> int | None:
    """``threads`` as an int, or None (the default, :func:`mcrl._core.threads.default_threads`); McrlInputError
    unless it is None or an integer >= 1."""
    return check_optional_positive_int(threads, "threads")


def control_seed(seed: SeedLike | np.random.Generator) -> SeedLike:
    """The seed a control run spawns its streams from: ``seed`` itself when it is an int >= 0 or a SeedSequence;
    for None, the int entropy of a fresh ``SeedSequence()`` (OS entropy, kept in the result's settings so that
    the run can be repeated); for a NumPy Generator, an int drawn from it (the same generator state gives the same
    run, and a recorded run records that int). McrlInputError naming what is accepted otherwise."""
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(0, 2**63 - 1))
    if seed is None:
        return int(np.random.SeedSequence().entropy)
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise McrlInputError(f"seed must be a non-negative integer, a numpy SeedSequence or Generator, or None, "
                             f"got {seed!r}")
    return int(seed)


def control_config(env: Environment, method: str, n_episodes: int, *, schedule: EpsilonSchedule,
                   seed: SeedLike | np.random.Generator, gamma: float, max_steps: int | None, backend: str,
                   n_streams: int, round_size: int | None) -> ControlConfig:
    """The checked, resolved configuration of a run; McrlInputError naming the first bad option."""
    if method not in METHODS:
        raise McrlInputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    seed = control_seed(seed)
    n_episodes = check_positive_int(n_episodes, "episodes")
    gamma = check_gamma(gamma)
    max_steps = check_max_steps(max_steps, env)
    n_streams = check_positive_int(n_streams, "n_streams")
    round_size = check_positive_int(default_round_size(n_episodes, n_streams) if round_size is None else round_size,
                                    "round_size")
    return ControlConfig(env.id, dict(env.options), method, n_episodes, seed, gamma, schedule, max_steps,
                         resolve_backend(env, backend), n_streams, round_size)


@dataclass
class RunState:
    """What a control run carries from one round boundary to the next: enough to continue it bit for bit.

    Attributes:
        sums: the sums after rounds ``0..next_round - 1``.
        previous: ``num, den`` after rounds ``0..next_round - 2``, the snapshot round ``next_round`` acts on (two
            rounds are in flight, see :func:`play_rounds`); its ``visits`` are unused.
        generator_states: per stream, ``[env, policy]`` ``bit_generator.state`` after the stream's last block.
        next_round, n_episodes_done, n_steps, n_truncated: progress and counters.
        curve_episodes, curve_return, curve_return_variance: the learning curve so far, one entry per round.
        seconds: wall time spent in rounds so far (over every resumed segment).
        length_histogram, longest_overflow: the episode lengths so far (:func:`length_bins`; empty before round
            0) and the longest episode in its overflow bin (0 if none).
        moment_snapshots, snapshot_episodes, snapshot_stride: the per-pair moments ``sums.moments()`` after the
            rounds kept (every ``snapshot_stride``-th, see :func:`keep_moment_snapshot`) and the episodes then.
    """

    sums: ReturnSums
    previous: ReturnSums
    generator_states: list[list[dict]]
    next_round: int = 0
    n_episodes_done: int = 0
    n_steps: int = 0
    n_truncated: int = 0
    curve_episodes: list[int] = field(default_factory=list)
    curve_return: list[float] = field(default_factory=list)
    curve_return_variance: list[float] = field(default_factory=list)
    seconds: float = 0.0
    length_histogram: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    longest_overflow: int = 0
    moment_snapshots: list[np.ndarray] = field(default_factory=list)
    snapshot_episodes: list[int] = field(default_factory=list)
    snapshot_stride: int = 1

    @classmethod
    def fresh(cls, n_obs: int, n_actions: int, streams: list[Stream]) -> RunState:
        return cls(ReturnSums.zeros(n_obs, n_actions), ReturnSums.zeros(n_obs, n_actions), generator_states(streams))


def generator_states(streams: list[Stream]) -> list[list[dict]]:
    """Each stream's ``[env, policy]`` generator state (JSON-able dicts)."""
    return [[s.env.bit_generator.state, s.policy.bit_generator.state] for s in streams]


@dataclass(frozen=True)
class RoundMetrics:
    """What one round did: ``episodes`` and ``seconds`` are cumulative, the rest are of the round's episodes.

    ``return_variance`` is the sample variance (``ddof=1``) of ``G_0``; ``epsilon`` is ``epsilon_k`` at the
    round's last episode (0 for exploring starts).
    """

    round: int
    episodes: int
    seconds: float
    mean_return: float
    return_variance: float
    mean_length: float
    n_truncated: int
    epsilon: float


RoundHook = Callable[[RoundMetrics, RunState], None]
"""Called after each round is merged, between rounds (the next round may already be running on other threads)."""


def continue_control(env: Environment, config: ControlConfig, state: RunState | None, *, threads: int | None,
                     progress: Callable[[int], None] | None = None,
                     on_round: RoundHook | None = None) -> ControlResult:
    """Play the rounds of ``config`` from ``state`` (None: from the start) to the end; the run's result.

    ``state`` is updated in place round by round, so ``on_round`` sees (and may save) the state at each boundary.
    ``threads``: None (the default) or an integer >= 1 (McrlInputError otherwise); results do not depend on it.
    """
    threads = check_threads(threads)
    algorithm = METHODS.index(config.method)
    if config.backend == "compiled":
        runner = compiled_block_runner(env, algorithm, config.schedule, config.gamma, config.max_steps)
    else:
        from mcrl.control._gymnasium import gymnasium_block_runner

        runner = gymnasium_block_runner(env, algorithm, config.schedule, config.gamma, config.max_steps)
        threads = 1  # each block drives its own Gymnasium env through Python: no gain from threads
    streams = spawn_streams(config.seed, config.n_streams)
    if state is None:
        state = RunState.fresh(env.state_space.n, env.n_actions, streams)
    for stream, (env_state, policy_state) in zip(streams, state.generator_states, strict=True):
        stream.env.bit_generator.state = env_state
        stream.policy.bit_generator.state = policy_state
    rounds = config.rounds()[state.next_round:]
    start_numba()
    segment_start, seconds_before = time.perf_counter(), state.seconds
    for counts, parts in play_rounds(recording_generator_states(runner), state.sums, streams, rounds, threads,
                                     state.previous):
        metrics = merge_round(state, counts, parts, config.schedule)
        state.seconds = seconds_before + time.perf_counter() - segment_start
        if on_round is not None:
            on_round(dataclasses.replace(metrics, seconds=state.seconds), state)
        if progress is not None:
            progress(sum(counts))
    return control_result(env, config, state)


def recording_generator_states(runner: BlockRunner) -> BlockRunner:
    """``runner`` returning ``(part, [env state, policy state])``: the stream's generators right after its block
    (a stream's next block waits for this one, so nothing draws from them in between)."""
    def run(sums: ReturnSums, stream: Stream, n_episodes: int, first_episode: int) -> tuple:
        part = runner(sums, stream, n_episodes, first_episode)
        return part, [stream.env.bit_generator.state, stream.policy.bit_generator.state]

    return run


def merge_round(state: RunState, counts: list[int], parts: list, schedule: EpsilonSchedule) -> RoundMetrics:
    """Add one round's increments to ``state`` in block order; the round's metrics (seconds left at 0)."""
    state.previous = ReturnSums(state.sums.num.copy(), state.sums.den.copy(), state.sums.visits)
    played = [j for j, count in enumerate(counts) if count]
    n, sum_g, sum_g2, steps, truncated = sum(counts), 0.0, 0.0, 0, 0
    for j, ((dnum, dden, dvisits, sum_of_returns, n_steps, n_truncated, sum_of_squares, dsq, lengths,
             longest_overflow), states) in zip(played, parts, strict=True):
        state.sums.num += dnum
        state.sums.den += dden
        state.sums.visits += dvisits
        state.sums.sq += dsq
        if len(state.length_histogram) == 0:
            state.length_histogram = np.zeros(len(lengths), np.int64)
        state.length_histogram += lengths
        state.longest_overflow = max(state.longest_overflow, int(longest_overflow))
        state.generator_states[j] = states
        sum_g += float(sum_of_returns)
        sum_g2 += float(sum_of_squares)
        steps += int(n_steps)
        truncated += int(n_truncated)
    state.next_round += 1
    state.n_episodes_done += n
    state.n_steps += steps
    state.n_truncated += truncated
    state.curve_episodes.append(state.n_episodes_done)
    state.curve_return.append(sum_g / n)
    variance = max(sum_g2 - sum_g * sum_g / n, 0.0) / (n - 1) if n > 1 else float("nan")
    state.curve_return_variance.append(variance)
    keep_moment_snapshot(state)
    return RoundMetrics(state.next_round - 1, state.n_episodes_done, 0.0, sum_g / n, variance, steps / n,
                        truncated, float(schedule(state.n_episodes_done - 1)))


def keep_moment_snapshot(state: RunState) -> None:
    """After round ``k = state.next_round`` (rounds counted from 1), keep ``state.sums.moments()`` when ``k`` is a
    multiple of the stride; when :func:`snapshot_capacity` snapshots are kept, drop every other one (those at odd
    multiples of the stride) and double the stride. So the snapshots stay evenly spaced over the rounds done,
    between half the capacity and the capacity of them, whatever the run's length."""
    if state.next_round % state.snapshot_stride:
        return
    state.moment_snapshots.append(state.sums.moments())
    state.snapshot_episodes.append(state.n_episodes_done)
    if len(state.moment_snapshots) >= snapshot_capacity(*state.sums.num.shape):
        state.moment_snapshots = state.moment_snapshots[1::2]
        state.snapshot_episodes = state.snapshot_episodes[1::2]
        state.snapshot_stride *= 2


def moments_over_time(state: RunState) -> tuple[np.ndarray, np.ndarray]:
    """``(pair_return_moments [C, n_obs, n_actions, 3], checkpoint_episodes [C])``: the kept snapshots, and the
    moments at the end of the run when the last snapshot is older."""
    snapshots, episodes = list(state.moment_snapshots), list(state.snapshot_episodes)
    if not episodes or episodes[-1] != state.n_episodes_done:
        snapshots.append(state.sums.moments())
        episodes.append(state.n_episodes_done)
    return np.stack(snapshots), np.asarray(episodes, np.int64)


def control_result(env: Environment, config: ControlConfig, state: RunState) -> ControlResult:
    """The :class:`ControlResult` of a run whose rounds are all merged into ``state``."""
    return tables_result(env, config, state.sums.q(), state.sums.visits, state.curve_episodes, state.curve_return,
                         state.curve_return_variance, n_episodes=state.n_episodes_done, n_steps=state.n_steps,
                         n_truncated=state.n_truncated, seconds=state.seconds,
                         length_histogram=state.length_histogram.copy(),
                         max_length=longest(state.length_histogram, state.longest_overflow),
                         moments=moments_over_time(state),
                         q_standard_error=state.sums.q_standard_error(weighted=config.method == "off-policy"))


def seed_setting(seed: int | np.random.SeedSequence) -> int | dict[str, Any]:
    """The seed as the result's settings keep it (JSON): the int, or a SeedSequence's entropy and spawn key
    (``SeedSequence(entropy, spawn_key=tuple(spawn_key))`` gives it back)."""
    if isinstance(seed, np.random.SeedSequence):
        return {"entropy": int(seed.entropy), "spawn_key": [int(k) for k in seed.spawn_key]}
    return int(seed)


def tables_result(env: Environment, config: ControlConfig, q: np.ndarray, visits: np.ndarray, curve_episodes,
                  curve_return, curve_return_variance, *, n_episodes: int, n_steps: int, n_truncated: int,
                  seconds: float, length_histogram: np.ndarray | None, max_length: int | None,
                  moments: tuple[np.ndarray, np.ndarray] | tuple[None, None],
                  q_standard_error: np.ndarray | None) -> ControlResult:
    """The :class:`ControlResult` of a run of ``config`` with these tables and counters: the greedy policy of
    ``q`` (over the updated pairs, ties to the lowest action) and the settings of ``config`` (what
    :func:`control_result` and a recorded run's ``result.npz`` share)."""
    updated = visits.sum(axis=1) > 0
    policy = deterministic_policy(env.state_space, np.argmax(np.nan_to_num(q, nan=-np.inf), axis=1), env.n_actions,
                                  f"{config.method} greedy", defined=updated)
    schedule = config.schedule
    settings = {"epsilon": schedule.epsilon, "schedule": schedule.kind, "schedule_scale": schedule.scale,
                "epsilon_floor": schedule.floor, "max_steps": config.max_steps, "n_streams": config.n_streams,
                "round_size": config.round_size, "backend": config.backend, "seed": seed_setting(config.seed)}
    return ControlResult(q, policy, visits, np.asarray(curve_episodes, np.int64),
                         np.asarray(curve_return, np.float64), n_episodes, n_steps, n_truncated, config.method,
                         config.gamma, env.state_space, seconds, settings,
                         np.asarray(curve_return_variance, np.float64), length_histogram, max_length, *moments,
                         q_standard_error)
