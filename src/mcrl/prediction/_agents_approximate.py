"""Linear function approximation of a learned agent's values in a Gymnasium env with vector observations: gradient
and least-squares Monte Carlo, and n-step semi-gradient TD for the comparison (Sutton & Barto chapter 9).

The agent's episodes come from :func:`mcrl.envs._agents.rollout_agent` (Gymnasium's vector API), in blocks of
``AGENT_BLOCK`` episodes, block ``b`` from the ``b``-th child of ``SeedSequence(seed)``: the same episodes as
:func:`mcrl.evaluate_agent` with the same seed, in this process or on an executor. Each block keeps every step's
observation (``d + 2`` floats per step) and is learned from and dropped before the next one runs, so memory does
not grow with the number of episodes (beyond 17 bytes per episode for the returns, lengths and truncation flags).

The features ``x(s)`` are any kind of :mod:`mcrl.features` over the observation's bounds: the env's
``observation_space`` where they are finite (a Box bound at or beyond float32's largest number, Gymnasium's
"unbounded", counts as infinite; a Discrete space ``n`` is the table ``[start, start + n)``), else given
(``bounds``); an observation outside the bounds is clipped onto them, and the result counts the steps that were.

* **Gradient Monte Carlo**, every visit (first-visit has no meaning for continuous observations, which never
  repeat): ``w <- w + alpha [G_t - x(S_t) . w] x(S_t)`` for every step of every episode in order, by the same
  compiled kernel as the tabular path (:func:`mcrl.prediction._approximate.learn_batch_kernel`) with step ``t``
  as its own "state" (the rows of the kernel's feature table are the steps' features).
* **n-step semi-gradient TD** (``n = 1``: TD(0)), the same way; a truncated episode is treated as ending at the cut
  (no bootstrap from the state after it), as Monte Carlo's return stops there.
* **Least-squares Monte Carlo**: ``w = (X'X + ridge I)^+ X'G`` over every step, with ``X'X`` and ``X'G``
  accumulated block by block (dense ``d x d`` for dense kinds, scipy.sparse for sparse ones, whose unvisited tiles
  cost nothing); the solve is restricted to the features some step activated (the others get weight 0, as the
  minimum-norm solution gives them), at most ``MAX_SOLVED_FEATURES`` of them.

**Standard errors of least squares: the exact episode-clustered sandwich, by replaying the episodes.** The
cluster-robust covariance ``Cov(w) = K / (K - 1) A^+ (sum_e u_e u_e') A^+`` (``K`` episodes, ``A = X'X + ridge I``)
needs each episode's score ``u_e = sum_{t in e} x(S_t) [G_t - x(S_t) . w]`` *at the final* ``w``. Tables sum it
from per-state sums (:mod:`mcrl.prediction._approximate`); continuous features have no such sums: expanding
``u_e u_e'`` in ``w`` needs per-episode moments of order 4 in ``x``. Keeping ``A_e`` per episode grows with ``K``;
a delete-a-group jackknife over ``G`` groups keeps ``G d^2`` numbers over all ``d`` features (which ones the
episodes activate is known at the end only: 6.4 GB for the 5,000 tiles of ``tiles:8:4`` on CartPole with
``G = 32``) and has only ``G - 1`` degrees of freedom. mcrl's rollouts are deterministic
functions of the seed (the policy's probabilities are sampled with mcrl's own uniforms), so the second pass
*replays the same blocks* and sums ``u_e u_e'`` at the final ``w``: the exact sandwich of the tabular path, in
``d^2`` memory, for twice the rollout time (``seconds`` includes both passes). The replay is checked: every
block's returns and lengths must equal the first pass's bit for bit, else McrlInputError says the policy is not a
deterministic function of its observations (pass ``standard_errors=False``).

**The start value** is ``v(s0) = mean_e x(S_0^e) . w``, the fitted value averaged over the episodes' start states
(the env's start distribution; ``E[v(S_0, w)]``). Its standard error is the delta method's, clustered by episode:
with ``mu0 = mean_e x(S_0^e)`` and ``c = A^+ mu0``, episode ``e``'s influence is
``phi_e = (x(S_0^e) . w - v(s0)) / K + c . u_e`` and ``se^2 = K / (K - 1) sum_e phi_e^2``, summed in the replay.
Beside it the plain Monte Carlo start value of the same episodes, ``mean_e G_0^e`` with its Student t interval
(what :func:`mcrl.evaluate_agent` reports), and their difference with its clustered standard error
(``phi_e - (G_0^e - mean G_0) / K``): when the features can represent ``v_pi``, the difference is 0 up to noise;
a difference beyond its interval is the approximation's bias at the start states. Intervals are Student t with
``K - 1`` degrees of freedom.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcrl._core.checks import check_gamma, check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import as_seed_sequence
from mcrl._core.stats import DEFAULT_CONFIDENCE_LEVEL, check_confidence_level, t_interval, t_interval_of_mean
from mcrl.envs._agents import (
    DEFAULT_ENVS,
    AgentReturns,
    RolloutTask,
    absolute_spec,
    block_sizes,
    executor_rounds,
    make_vector_env,
    rollout_agent,
    run_rollout_task,
)
from mcrl.prediction._approximate import (
    MAX_SOLVED_FEATURES,
    DenseRows,
    GradientMC,
    SemiGradientTD,
    SparseRows,
    check_ridge,
    check_step_size,
    initial_weights_of,
    learn_batch_kernel,
)

ALGORITHMS = ("gradient-mc", "least-squares-mc", "semi-gradient-td")
UNBOUNDED = float(np.finfo(np.float32).max)
"""A Box bound at or beyond this (float32's largest number, what Gymnasium writes for "unbounded") is infinite."""
DENSE_FLOATS = 1 << 22
"""Dense feature rows are computed this many floats (32 MB) at a time, whole episodes per chunk."""
EMPTY_STAMP = np.full(0, -1, np.int64)  # first-visit's stamps, unused (every visit)


# ---------------------------------------------------------------------------------------------------------------
# Bounds and features
# ---------------------------------------------------------------------------------------------------------------

def parse_feature_bounds(text: str) -> list[tuple[float, float] | None]:
    """``"LOW:HIGH,LOW:HIGH,..."``, one entry per observation coordinate, an empty entry keeping the env's bounds
    (``",-3:3,,-3.5:3.5"``), as :func:`predict_agent_approximate`'s ``bounds``; McrlInputError naming the entry."""
    entries: list[tuple[float, float] | None] = []
    for k, entry in enumerate(str(text).split(",")):
        entry = entry.strip()
        if not entry:
            entries.append(None)
            continue
        low, colon, high = entry.partition(":")
        try:
            pair = (float(low), float(high))
        except ValueError:
            pair = None
        if not colon or pair is None or not (math.isfinite(pair[0]) and math.isfinite(pair[1]) and pair[0] < pair[1]):
            raise McrlInputError(f"--feature-bounds entry {k} ({entry!r}): expected LOW:HIGH with finite numbers "
                                 "LOW < HIGH, or nothing to keep the env's bounds")
        entries.append(pair)
    return entries


def space_bounds(env_id: str, options: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``[d]`` bounds of the env's (single) observation space, flattened; infinite where unbounded."""
    import gymnasium

    env = make_vector_env(env_id, 1, options)
    try:
        space = env.single_observation_space
    finally:
        env.close()
    if isinstance(space, gymnasium.spaces.Discrete):
        start = float(space.start)
        return np.array([start]), np.array([start + float(space.n)])
    low = np.asarray(space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(space.high, dtype=np.float64).reshape(-1)
    return np.where(low <= -UNBOUNDED, -np.inf, low), np.where(high >= UNBOUNDED, np.inf, high)


def observation_bounds(env_id: str, options: dict | None, bounds=None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(low, high, source)``: the features' bounds per coordinate, from ``bounds`` (a sequence of ``(low, high)``
    or None per coordinate, or a ``"LOW:HIGH,..."`` string) where given, else the env's; ``source[k]`` is
    ``"given"`` or ``"env"``. McrlInputError for a coordinate left unbounded, or bounds of another length."""
    low, high = space_bounds(env_id, options)
    d = len(low)
    source = ["env"] * d
    if bounds is not None:
        entries = parse_feature_bounds(bounds) if isinstance(bounds, str) else list(bounds)
        if len(entries) != d:
            raise McrlInputError(f"feature bounds give {len(entries)} coordinate(s); the observations of {env_id} "
                                 f"have {d}")
        for k, entry in enumerate(entries):
            if entry is None:
                continue
            try:
                lo, hi = (float(v) for v in entry)
            except (TypeError, ValueError):
                raise McrlInputError(f"feature bounds of coordinate {k}: expected (low, high), got {entry!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise McrlInputError(f"feature bounds of coordinate {k} must be finite with low < high, got "
                                     f"({lo}, {hi})")
            low[k], high[k], source[k] = lo, hi, "given"
    unbounded = np.flatnonzero(~(np.isfinite(low) & np.isfinite(high)))
    if unbounded.size:
        k = int(unbounded[0])
        entries = ",".join("LOW:HIGH" if j in set(unbounded.tolist()) else "" for j in range(d))
        raise McrlInputError(f"observation coordinate {k} of {env_id} is unbounded ({low[k]} to {high[k]}) and the "
                             f"features need bounds: give them with --feature-bounds {entries} (an empty entry "
                             "keeps the env's bounds; observations beyond them are clipped onto them)")
    return low, high, source


def agent_features(features, low: np.ndarray, high: np.ndarray, env_id: str):
    """The feature object: a spec parsed over the bounds, or a feature object over as many coordinates."""
    if isinstance(features, str):
        from mcrl.features._parse import parse_features

        return parse_features(features, low=low, high=high)
    if not hasattr(features, "sparse") or not hasattr(features, "n_features") or not hasattr(features, "low"):
        raise McrlInputError(f"features must be a spec string or a feature object, got {type(features).__name__}")
    if len(features.low) != len(low):
        raise McrlInputError(f"features {features.spec} are over {len(features.low)} coordinate(s); the "
                             f"observations of {env_id} have {len(low)}")
    return features


def feature_rows(features, obs: np.ndarray) -> np.ndarray:
    """The compiled features of observations: int64 ``[n, n_active]`` active indices (sparse kinds) or float64
    ``[n, n_features]`` values (dense kinds)."""
    return features.active_compiled(obs) if features.sparse else features.transform_compiled(obs)


def design_matrix(features, obs: np.ndarray):
    """``X``, ``[n, n_features]``: a scipy.sparse CSR matrix of 0/1 for a sparse kind (a feature listed twice, by
    hashing, counts twice), a dense float64 array for a dense one."""
    rows = feature_rows(features, obs)
    if not features.sparse:
        return rows
    from scipy import sparse

    n, k = rows.shape
    return sparse.csr_matrix((np.ones(n * k), rows.ravel(), np.arange(0, n * k + 1, k)),
                             shape=(n, features.n_features))


def episode_chunks(lengths: np.ndarray, width: int, sparse: bool) -> list[tuple[int, int]]:
    """``(first episode, end episode)`` ranges whose steps times ``width`` stay within ``DENSE_FLOATS`` (whole
    episodes; one episode per chunk at least); a single chunk for sparse features."""
    if sparse or len(lengths) == 0:
        return [(0, len(lengths))]
    limit = max(1, DENSE_FLOATS // max(width, 1))
    chunks, first, rows = [], 0, 0
    for i, length in enumerate(lengths.tolist()):
        if rows and rows + length > limit:
            chunks.append((first, i))
            first, rows = i, 0
        rows += length
    chunks.append((first, len(lengths)))
    return chunks


def clipped_steps(obs: np.ndarray, low: np.ndarray, high: np.ndarray) -> int:
    return int(((obs < low) | (obs > high)).any(axis=1).sum())


# ---------------------------------------------------------------------------------------------------------------
# One block of episodes, in this process or a worker
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class BlockJob:
    """A block's rollout and what to reduce it to (plain data for a worker): ``stage`` ``"steps"`` (the episodes
    with their observations), ``"sums"`` (least squares' first pass) or ``"scores"`` (its replay, at
    ``solution``)."""

    task: RolloutTask
    stage: str
    features: Any
    solution: dict | None = None


@dataclass(frozen=True, eq=False)
class BlockSums:
    """Least squares' first pass over a block: ``X'X`` (dense or scipy.sparse), ``X'G``, ``sum_e x(S_0^e)``,
    the steps clipped onto the bounds, and the episodes' returns, lengths and truncation flags."""

    xtx: Any
    xtg: np.ndarray
    x0: np.ndarray
    clipped: int
    returns: np.ndarray
    lengths: np.ndarray
    truncated: np.ndarray
    seconds: float


@dataclass(frozen=True, eq=False)
class BlockScores:
    """Least squares' replay of a block at the final ``w``: ``sum_e u_e u_e'`` over the solved features,
    ``sum_e phi_e^2`` (start value), ``sum_e (phi_e - psi_e)^2`` (its difference from plain Monte Carlo), and the
    returns and lengths (to check the replay)."""

    meat: np.ndarray
    start_square: float
    difference_square: float
    returns: np.ndarray
    lengths: np.ndarray
    seconds: float


def block_sums(episodes: AgentReturns, features, low: np.ndarray, high: np.ndarray) -> BlockSums:
    offsets = episodes.offsets
    sparse = features.sparse
    n_features = features.n_features
    xtg, x0 = np.zeros(n_features), np.zeros(n_features)
    xtx = None if sparse else np.zeros((n_features, n_features))
    for first, end in episode_chunks(episodes.lengths, n_features, sparse):
        lo, hi = offsets[first], offsets[end]
        x = design_matrix(features, episodes.observation_t[lo:hi])
        g = episodes.g_t[lo:hi]
        part = x.T @ x
        if sparse:
            xtx = part.tocsr() if xtx is None else xtx + part
        else:
            xtx += part
        xtg += np.asarray(x.T @ g).reshape(-1)
        x0 += np.asarray(x[offsets[first:end] - lo].sum(axis=0)).reshape(-1)
    return BlockSums(xtx, xtg, x0, clipped_steps(episodes.observation_t, low, high), episodes.returns,
                     episodes.lengths, episodes.truncated, episodes.seconds)


def block_scores(episodes: AgentReturns, features, solution: dict) -> BlockScores:
    from scipy import sparse as sp

    w, seen, c, theta = solution["w"], solution["seen"], solution["c"], solution["start_value"]
    mc_mean, k = solution["mc_start_value"], solution["n_episodes"]
    offsets = episodes.offsets
    meat = np.zeros((len(seen), len(seen)))
    start_square = difference_square = 0.0
    for first, end in episode_chunks(episodes.lengths, features.n_features, features.sparse):
        lo, hi = offsets[first], offsets[end]
        x = design_matrix(features, episodes.observation_t[lo:hi])
        fitted = np.asarray(x @ w).reshape(-1)
        residual = episodes.g_t[lo:hi] - fitted
        lengths = episodes.lengths[first:end]
        episode_of_row = sp.csr_matrix((np.ones(hi - lo), np.repeat(np.arange(end - first), lengths),
                                        np.arange(hi - lo + 1)), shape=(hi - lo, end - first)).T.tocsr()
        if features.sparse:
            weighted = x[:, seen].multiply(residual[:, None]).tocsr()
            scores = (episode_of_row @ weighted).toarray()
        else:
            scores = np.asarray(episode_of_row @ (x[:, seen] * residual[:, None]))
        meat += scores.T @ scores
        phi = (fitted[offsets[first:end] - lo] - theta) / k + scores @ c
        psi = (episodes.returns[first:end] - mc_mean) / k
        start_square += float(phi @ phi)
        difference_square += float((phi - psi) @ (phi - psi))
    return BlockScores(meat, start_square, difference_square, episodes.returns, episodes.lengths, episodes.seconds)


def reduced(stage: str, episodes: AgentReturns, features, solution: dict | None):
    if stage == "steps":
        return episodes
    if stage == "sums":
        return block_sums(episodes, features, features.low, features.high)
    return block_scores(episodes, features, solution)


def run_block_job(job: BlockJob):
    """A block in a worker (the executors' function: importable, top level)."""
    return reduced(job.stage, run_rollout_task(job.task), job.features, job.solution)


def blocks(stage: str, env_id: str, policy, features, sizes: list[int], seeds: list, *, gamma: float, n_envs: int,
           options: dict | None, executor, solution: dict | None = None,
           progress: Callable[[int], None] | None = None):
    """The blocks' reductions in block order, one block at a time in this process, or ``executor.workers``
    blocks at a time on the executor (memory: that many blocks' episodes); ``progress`` (if given) is called with
    the episodes of each block (or round of blocks) rolled out."""
    if executor is None:
        for size, block_seed in zip(sizes, seeds, strict=True):
            episodes = rollout_agent(env_id, policy, size, seed=block_seed, gamma=gamma, n_envs=n_envs,
                                     options=options, keep_observations=True)
            if progress is not None:
                progress(size)
            yield reduced(stage, episodes, features, solution)
        return
    from mcrl.policies._functions import is_function_spec

    if not is_function_spec(policy.name):
        raise McrlInputError(f"parallel rollouts load the {policy.name!r} function in each worker: give it as "
                             "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx, not as a Python object")
    jobs = [BlockJob(RolloutTask(env_id, absolute_spec(policy.name), size, block_seed, gamma, n_envs, options,
                                 keep_observations=True), stage, features, solution)
            for size, block_seed in zip(sizes, seeds, strict=True)]
    for group in executor_rounds(jobs, executor):
        done = executor.map(run_block_job, group, holds_gil=True)
        if progress is not None:
            progress(sum(job.task.size for job in group))
        yield from done


# ---------------------------------------------------------------------------------------------------------------
# The result
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class AgentApproximation:
    """A linear approximation ``v(s, w) = w . x(s)`` of a learned agent's values in a vector-observation env.

    Attributes:
        env_id, policy, algorithm, features (the spec), n_features: what was learned, with what.
        low, high: float64 ``[d]``, the features' bounds; bounds_source: ``"env"`` or ``"given"`` per coordinate.
        weights: float64 ``[n_features]``; weight_standard_error: least squares' clustered standard errors (NaN
            for features no step activated), else None.
        start_value: ``mean_e x(S_0^e) . w``; start_standard_error and start_interval: least squares' (delta
            method, clustered by episode), else NaN.
        mc_start_value, mc_standard_error, mc_interval: the plain Monte Carlo start value of the same episodes.
        difference, difference_standard_error: ``start_value - mc_start_value`` and its standard error.
        step_size, n, ridge, gamma, confidence_level: the settings (None where they do not apply).
        n_episodes, n_steps, n_truncated, clipped_steps: the data (steps with a coordinate outside the bounds).
        features_seen: features some step activated (least squares solves over them).
        returns: float64 ``[n_episodes]``, ``G_0`` of each episode; seconds: wall time (both passes).
        notes: what qualifies the estimate.
        feature_map: the feature object (``values(obs)`` uses it).
    """

    env_id: str
    policy: str
    algorithm: str
    features: str
    n_features: int
    low: np.ndarray
    high: np.ndarray
    bounds_source: tuple[str, ...]
    weights: np.ndarray
    weight_standard_error: np.ndarray | None
    start_value: float
    start_standard_error: float
    start_interval: tuple[float, float]
    mc_start_value: float
    mc_standard_error: float
    mc_interval: tuple[float, float]
    difference: float
    difference_standard_error: float
    step_size: float | None
    n: int | None
    ridge: float | None
    gamma: float
    confidence_level: float
    n_episodes: int
    n_steps: int
    n_truncated: int
    clipped_steps: int
    features_seen: int
    returns: np.ndarray
    seconds: float
    notes: tuple[str, ...]
    feature_map: Any = field(repr=False, default=None)

    def confidence_interval(self, confidence_level: float = DEFAULT_CONFIDENCE_LEVEL) -> tuple[float, float]:
        """The start value's Student t interval at ``confidence_level``: :attr:`start_interval` at its own level,
        else ``start_value -/+ t_{K-1} start_standard_error`` (least squares; NaN without a standard error)."""
        if check_confidence_level(confidence_level) == self.confidence_level:
            return self.start_interval
        return t_interval(self.start_value, self.start_standard_error, self.n_episodes, confidence_level)

    def values(self, observations) -> np.ndarray:
        """``v(s, w) = x(s) . w`` of observations float64 ``[n, d]``."""
        return np.asarray(self.feature_map.transform(observations)) @ self.weights

    def weight_intervals(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Student t intervals of the weights (``K - 1`` degrees of freedom), or None without standard errors."""
        if self.weight_standard_error is None:
            return None
        from mcrl._core.stats import t_quantile

        half = float(t_quantile(self.confidence_level, max(self.n_episodes - 1, 1))) * self.weight_standard_error
        return self.weights - half, self.weights + half

    def to_dict(self) -> dict:
        intervals = self.weight_intervals()
        return json_ready({
            "env": self.env_id, "policy": self.policy, "algorithm": self.algorithm, "features": self.features,
            "n_features": self.n_features, "features_seen": self.features_seen,
            "bounds": {"low": self.low, "high": self.high, "source": list(self.bounds_source)},
            "visit": "every-visit" if self.algorithm != "semi-gradient-td" else None, "n": self.n,
            "step_size": self.step_size, "ridge": self.ridge, "gamma": self.gamma,
            "start_value": {"value": self.start_value, "standard_error": self.start_standard_error,
                            "ci": list(self.start_interval), "confidence_level": self.confidence_level,
                            "definition": "mean over the episodes of x(S_0) . w"},
            "mc_start_value": {"value": self.mc_start_value, "standard_error": self.mc_standard_error,
                               "ci": list(self.mc_interval), "confidence_level": self.confidence_level},
            "difference": {"value": self.difference, "standard_error": self.difference_standard_error},
            "weights": self.weights, "weight_standard_error": self.weight_standard_error,
            "weight_ci": None if intervals is None else {"low": intervals[0], "high": intervals[1]},
            "n_episodes": self.n_episodes, "n_steps": self.n_steps, "n_truncated": self.n_truncated,
            "truncated_share": self.n_truncated / self.n_episodes, "clipped_steps": self.clipped_steps,
            "seconds": self.seconds, "steps_per_second": self.n_steps / self.seconds if self.seconds > 0 else None,
            "notes": list(self.notes),
        })


# ---------------------------------------------------------------------------------------------------------------
# The entry point
# ---------------------------------------------------------------------------------------------------------------

def predict_agent_approximate(env_id: str, policy, features, n_episodes: int, *, algorithm: str = "least-squares-mc",
                              step_size: float | None = None, n: int = 1, gamma: float = 1.0, ridge: float = 0.0,
                              initial_weights=None, standard_errors: bool = True, seed: int = 0,
                              confidence_level: float = DEFAULT_CONFIDENCE_LEVEL, bounds=None,
                              n_envs: int = DEFAULT_ENVS, options: dict | None = None,
                              executor=None, progress: Callable[[int], None] | None = None) -> AgentApproximation:
    """Roll out ``policy`` in the Gymnasium env ``env_id`` and learn ``v(s, w) = w . x(s)`` over ``features`` of
    its observations (module docstring: the algorithms, the bounds, the standard errors and the start value).

    Args:
        env_id, policy, n_episodes, seed, gamma, n_envs, options, executor: as for :func:`mcrl.evaluate_agent`
            (the same episodes for the same seed; on an executor the policy is given by its spec).
        features: a spec (``"tiles:8:4"``, ``"fourier:3"``, ...) parsed over the bounds, or a feature object over
            the observation's ``d`` coordinates.
        algorithm: ``"least-squares-mc"``, ``"gradient-mc"`` or ``"semi-gradient-td"``.
        step_size: ``alpha`` > 0 (gradient MC and TD); n: TD's steps; ridge: least squares' penalty (>= 0).
        initial_weights: ``[n_features]`` (gradient MC and TD; default zeros).
        standard_errors: least squares' clustered standard errors (a replay of the episodes); False skips them.
        confidence_level: of the intervals.
        bounds: the features' bounds where the env's are infinite or not wanted: a sequence of ``(low, high)`` or
            None per coordinate, or the string ``"LOW:HIGH,,LOW:HIGH"`` (:func:`parse_feature_bounds`).
        progress: called, if given, with the episodes of each block rolled out; least squares' replay rolls them
            out again, so with standard errors (and 2 episodes or more) the calls add up to ``2 n_episodes``.
    """
    from mcrl._core.compiled import start_numba
    from mcrl.policies._functions import ObservationFunction
    from mcrl.prediction._agents import time_limit_note

    if algorithm not in ALGORITHMS:
        raise McrlInputError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    n_episodes = check_positive_int(n_episodes, "episodes")
    gamma = check_gamma(gamma)
    confidence_level = check_confidence_level(confidence_level)
    least_squares = algorithm == "least-squares-mc"
    if least_squares:
        ridge = check_ridge(ridge)
        step_size = None
    else:
        if step_size is None:
            raise McrlInputError(f"{algorithm} needs a step size alpha (step_size, --step-size)")
        step_size = check_step_size(step_size)
        ridge = None
    n = check_positive_int(n, "n (TD steps)") if algorithm == "semi-gradient-td" else None
    policy = ObservationFunction.of_callable(policy, role="policy")
    low, high, source = observation_bounds(env_id, options, bounds)
    feature_map = agent_features(features, low, high, env_id)
    if not least_squares:
        w = initial_weights_of(initial_weights, feature_map.n_features)
    elif not feature_map.sparse and feature_map.n_features > MAX_SOLVED_FEATURES:
        raise McrlInputError(f"least squares solves a system of one equation per feature: {feature_map.spec} has "
                             f"{feature_map.n_features} over {len(low)} coordinates, more than "
                             f"{MAX_SOLVED_FEATURES}; use a lower order")
    start_numba()
    start = time.perf_counter()
    sizes = block_sizes(n_episodes)
    seeds = block_seeds(seed, len(sizes))
    run = dict(gamma=gamma, n_envs=n_envs, options=options, executor=executor, progress=progress)
    if least_squares:
        fit = least_squares_fit(env_id, policy, feature_map, sizes, seeds, ridge=ridge,
                                standard_errors=standard_errors, confidence_level=confidence_level, **run)
    else:
        fit = iterative_fit(env_id, policy, feature_map, sizes, seeds, algorithm=algorithm, w=w,
                            step_size=step_size, n=n or 1, **run)
    returns, lengths, truncated = fit["returns"], fit["lengths"], fit["truncated"]
    mc_low, mc_high, mc_se = t_interval_of_mean(returns, confidence_level)
    notes = []
    if not least_squares:
        named = {"gradient-mc": "gradient Monte Carlo", "semi-gradient-td": "semi-gradient TD" if (n or 1) == 1
                 else f"{n}-step semi-gradient TD"}.get(algorithm, algorithm)
        notes.append(f"{named} gives no standard errors: the start value is x(S_0) . w with the final w "
                     "(least squares gives intervals)")
    n_truncated = int(truncated.sum())
    if n_truncated:
        notes.append(time_limit_note(n_truncated, n_episodes)
                     + ("; TD does not bootstrap past the cut either" if algorithm == "semi-gradient-td" else ""))
    n_steps = int(lengths.sum())
    if fit["clipped"]:
        notes.append(f"{fit['clipped']} of {n_steps} steps had a coordinate outside the features' bounds and were "
                     "clipped onto them (widen --feature-bounds to resolve them)")
    if getattr(policy, "linear", None) is not None:
        notes.append("the linear-softmax policy ran through Gymnasium's vector API: the compiled twins keep no "
                     "observations")
    return AgentApproximation(
        env_id=env_id, policy=policy.name, algorithm=algorithm, features=feature_map.spec,
        n_features=feature_map.n_features, low=low, high=high, bounds_source=tuple(source), weights=fit["w"],
        weight_standard_error=fit.get("weight_se"), start_value=fit["start_value"],
        start_standard_error=fit.get("start_se", math.nan), start_interval=fit.get("start_ci", (math.nan, math.nan)),
        mc_start_value=float(returns.mean()), mc_standard_error=mc_se, mc_interval=(mc_low, mc_high),
        difference=fit["start_value"] - float(returns.mean()),
        difference_standard_error=fit.get("difference_se", math.nan), step_size=step_size, n=n, ridge=ridge,
        gamma=gamma, confidence_level=confidence_level, n_episodes=n_episodes, n_steps=n_steps,
        n_truncated=n_truncated, clipped_steps=fit["clipped"], features_seen=fit["seen"], returns=returns,
        seconds=time.perf_counter() - start, notes=tuple(notes), feature_map=feature_map)


def block_seeds(seed, n_blocks: int):
    """A function returning the blocks' seeds, fresh each call: ``SeedSequence(seed).spawn(n_blocks)``, as
    :func:`mcrl.evaluate_agent` spawns them (a rollout spawns from its block's SeedSequence, which changes its
    state, so a replay needs new objects with the same entropy)."""
    return lambda: as_seed_sequence(seed).spawn(n_blocks)


def iterative_fit(env_id: str, policy, features, sizes, seeds, *, algorithm: str, w: np.ndarray, step_size: float,
                  n: int, gamma: float, n_envs: int, options, executor, progress=None) -> dict:
    """Gradient MC or n-step semi-gradient TD over the blocks in order (the tabular kernel, step ``t`` its own
    row of features): the final weights and the start value ``mean x(S_0) . w``."""
    x0 = np.zeros(features.n_features)
    seen = np.zeros(features.n_features, bool)
    returns, lengths, truncated, clipped = [], [], [], 0
    for episodes in blocks("steps", env_id, policy, features, sizes, seeds(), gamma=gamma, n_envs=n_envs,
                           options=options, executor=executor, progress=progress):
        offsets = episodes.offsets
        for first, end in episode_chunks(episodes.lengths, features.n_features, features.sparse):
            lo, hi = offsets[first], offsets[end]
            rows = np.ascontiguousarray(feature_rows(features, episodes.observation_t[lo:hi]))
            starts = offsets[first:end] - lo
            if features.sparse:
                table = SparseRows(rows.astype(np.int64, copy=False))
                np.add.at(x0, rows[starts].ravel(), 1.0)
                seen[rows.ravel()] = True
            else:
                table = DenseRows(rows)
                x0 += rows[starts].sum(axis=0)
                seen |= (rows != 0).any(axis=0)
            if algorithm == "gradient-mc":
                learner = GradientMC(table, w, step_size, gamma, False, EMPTY_STAMP)
            else:
                learner = SemiGradientTD(table, w, step_size, gamma, np.int64(n))
            m = hi - lo
            learn_batch_kernel(np.arange(m, dtype=np.int64), np.ascontiguousarray(episodes.reward_t[lo:hi]),
                               (offsets[first:end + 1] - lo).astype(np.int64), learner, np.empty(m),
                               np.empty(m, np.bool_))
        clipped += clipped_steps(episodes.observation_t, features.low, features.high)
        returns.append(episodes.returns)
        lengths.append(episodes.lengths)
        truncated.append(episodes.truncated)
    returns = np.concatenate(returns)
    start_value = float(x0 @ w / len(returns))
    return {"w": w, "start_value": start_value, "returns": returns, "lengths": np.concatenate(lengths),
            "truncated": np.concatenate(truncated), "clipped": clipped, "seen": int(seen.sum())}


def least_squares_fit(env_id: str, policy, features, sizes, seeds, *, ridge: float, standard_errors: bool,
                      confidence_level: float, gamma: float, n_envs: int, options, executor, progress=None) -> dict:
    """Least-squares MC: the first pass sums ``X'X``, ``X'G`` and the start features; the solve; the replay sums
    the clustered scores at the final ``w`` (module docstring)."""
    xtx = None
    xtg = np.zeros(features.n_features)
    x0 = np.zeros(features.n_features)
    parts: list[BlockSums] = []
    clipped = 0
    for part in blocks("sums", env_id, policy, features, sizes, seeds(), gamma=gamma, n_envs=n_envs, options=options,
                       executor=executor, progress=progress):
        xtx = part.xtx if xtx is None else xtx + part.xtx
        xtg += part.xtg
        x0 += part.x0
        clipped += part.clipped
        parts.append(BlockSums(None, None, None, 0, part.returns, part.lengths, part.truncated, part.seconds))
    returns = np.concatenate([p.returns for p in parts])
    k = len(returns)
    diagonal = np.asarray(xtx.diagonal()).reshape(-1)
    seen = np.flatnonzero(diagonal > 0)
    if len(seen) > MAX_SOLVED_FEATURES:
        raise McrlInputError(f"least squares solves one equation per feature some step activated: {features.spec} "
                             f"activated {len(seen)}, more than {MAX_SOLVED_FEATURES}; use fewer tiles or tilings")
    if features.sparse:
        a = xtx.tocsc()[:, seen].tocsr()[seen, :].toarray()
    else:
        a = xtx[np.ix_(seen, seen)]
    a = a + ridge * np.eye(len(seen))
    a_pinv = np.linalg.pinv(a, hermitian=True)
    w = np.zeros(features.n_features)
    w[seen] = a_pinv @ xtg[seen]
    mu0 = x0 / k
    start_value = float(mu0 @ w)
    out = {"w": w, "start_value": start_value, "returns": returns,
           "lengths": np.concatenate([p.lengths for p in parts]),
           "truncated": np.concatenate([p.truncated for p in parts]), "clipped": clipped, "seen": len(seen)}
    if not standard_errors or k < 2:
        if standard_errors:
            out.update(weight_se=np.full(features.n_features, np.nan))
        return out
    solution = {"w": w, "seen": seen, "c": a_pinv @ mu0[seen], "start_value": start_value,
                "mc_start_value": float(returns.mean()), "n_episodes": k}
    meat = np.zeros((len(seen), len(seen)))
    start_square = difference_square = 0.0
    replay = blocks("scores", env_id, policy, features, sizes, seeds(), gamma=gamma, n_envs=n_envs, options=options,
                    executor=executor, solution=solution, progress=progress)
    for b, (first, again) in enumerate(zip(parts, replay, strict=True)):
        if not (np.array_equal(first.returns, again.returns) and np.array_equal(first.lengths, again.lengths)):
            raise McrlInputError(f"policy {policy.name} gave other episodes when block {b} was replayed with the same "
                                 "seed: least squares' standard errors replay the episodes, which needs a policy "
                                 "that is a deterministic function of its observations (probabilities, or "
                                 "actions, without randomness of its own); pass standard_errors=False "
                                 "(--no-standard-errors)")
        meat += again.meat
        start_square += again.start_square
        difference_square += again.difference_square
    correction = k / (k - 1)
    cov = correction * a_pinv @ meat @ a_pinv
    weight_se = np.full(features.n_features, np.nan)
    weight_se[seen] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    start_se = math.sqrt(correction * start_square)
    out.update(weight_se=weight_se, start_se=start_se,
               start_ci=t_interval(start_value, start_se, k, confidence_level),
               difference_se=math.sqrt(correction * difference_square))
    return out


# ---------------------------------------------------------------------------------------------------------------
# NumPy twin (the tests): least squares and its clustered standard errors straight from stored episodes
# ---------------------------------------------------------------------------------------------------------------

def least_squares_reference(x: np.ndarray, g: np.ndarray, offsets: np.ndarray, returns: np.ndarray,
                            ridge: float = 0.0) -> dict:
    """The weights, their clustered covariance, the start value, its standard error and its difference's, from
    the dense features ``x`` ``[n_steps, n_features]`` and returns ``g`` of stored episodes (rows
    ``offsets[e]:offsets[e + 1]``), all in memory: what :func:`least_squares_fit` computes in two passes."""
    k = len(offsets) - 1
    a = x.T @ x + ridge * np.eye(x.shape[1])
    a_pinv = np.linalg.pinv(a, hermitian=True)
    w = a_pinv @ (x.T @ g)
    x0 = x[offsets[:-1]]
    mu0 = x0.mean(axis=0)
    theta = float(mu0 @ w)
    scores = np.add.reduceat(x * (g - x @ w)[:, None], offsets[:-1], axis=0)  # u_e, every episode >= 1 step
    cov = k / (k - 1) * a_pinv @ (scores.T @ scores) @ a_pinv
    phi = (x0 @ w - theta) / k + scores @ (a_pinv @ mu0)
    psi = (returns - returns.mean()) / k
    return {"w": w, "cov": cov, "start_value": theta, "start_se": math.sqrt(k / (k - 1) * phi @ phi),
            "difference_se": math.sqrt(k / (k - 1) * (phi - psi) @ (phi - psi))}
