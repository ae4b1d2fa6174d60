"""Reproductions of the figures of Sutton & Barto (2nd ed.) chapters 5 and 9, each checked against the published
result.

``mcrl reproduce NAME`` runs one of them (see docs/reproductions.md):

* ``fig5.1``: first-visit MC prediction of the stick-on-20 policy on Blackjack after 10,000 and 500,000 episodes
  (Example 5.1), against the exact values of :func:`mcrl.evaluate_policy`;
* ``fig5.2``: Monte Carlo ES on Blackjack (Example 5.3), its greedy policy and ``V = max_a Q`` compared state by
  state with :func:`mcrl.solve_optimal` over the 200 states of the figure;
* ``fig5.3``: ordinary and weighted importance sampling of the single Blackjack state of Example 5.4, mean squared
  error over 1..10,000 episodes averaged over 100 runs;
* ``fig5.4``: ordinary importance sampling on the one-state MDP of Example 5.5 (infinite variance) over 10 runs,
  against weighted importance sampling, which is exactly 1 after the first episode with a nonzero weight;
* ``racetrack``: off-policy MC control on both tracks of Exercise 5.12, the greedy policy's noise-free trajectory
  from every start cell against the exact optimal episode lengths, and the learning curve;
* ``fig9.1``: gradient MC with state aggregation on the 1000-state random walk (Example 9.1), against the true
  values, their ``mu``-weighted projection and ``mu``;
* ``fig9.2``: semi-gradient TD(0) with the same aggregation against the TD fixed point and MC's projection, and
  n-step semi-gradient TD's RMS error over the first 10 episodes against ``n`` and ``alpha`` (100 runs);
* ``fig9.5``: gradient MC with Fourier against polynomial bases of orders 5, 10, 20 (``sqrt(VE)`` over 5000
  episodes, 30 runs);
* ``fig9.10``: gradient MC with 50 offset tilings against a single tiling (30 runs).

The chapter 9 learning curves read the weights of :func:`mcrl.predict_approximate`'s learner at checkpoints
(:func:`weights_at`: one run of the resumable kernel, not one run per checkpoint).

Each ``reproduce_*`` function runs the experiment, writes its PNG figure and a JSON file of its numbers into
``out_dir``, and returns a :class:`Reproduction`: the numbers, and :class:`Claim` s, each a published statement with
what this run measured and whether it holds.

The importance-sampling curves (Figures 5.3 and 5.4) come from :func:`running_is_kernel`, which plays episodes of a
behaviour policy on a compiled environment with the draws of :func:`mcrl.simulate` and keeps only the running sums
``sum_i rho_i G_i`` and ``sum_i rho_i`` (eq. 5.5 and 5.6), so 10^7 episodes need no episode storage;
:func:`running_is_reference` computes the same numbers from a simulated :class:`~mcrl.EpisodeBatch`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

from mcrl._core.checks import check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.files import made_folder
from mcrl._core.jsonable import json_ready
from mcrl._core.rng import SeedLike, Stream, spawn_streams
from mcrl._core.threads import run_blocks
from mcrl.envs._base import Environment
from mcrl.envs._blackjack import HIT, STICK
from mcrl.envs._kernel_api import env_observe, env_reset, env_step
from mcrl.policies._sampling import inverse_cdf_action, policy_tables
from mcrl.policies._tabular import TabularPolicy, deterministic_policy, uniform_policy

NAMES = ("fig5.1", "fig5.2", "fig5.3", "fig5.4", "racetrack", "fig9.1", "fig9.2", "fig9.5", "fig9.10")

BOOK_FIG5_3_VALUE = -0.27726
"""Example 5.4's value of the state (player 13 with a usable ace, dealer 2) under the stick-on-20 policy, as the book
gives it (from 100 million episodes)."""

OIS, WIS, N_CONSISTENT = 0, 1, 2
"""Columns of :func:`running_is_kernel`'s output: ordinary IS, weighted IS, episodes with a nonzero weight so far."""


@dataclass(frozen=True)
class Claim:
    """One published statement, what this run measured, and whether the measurement agrees with it."""

    statement: str
    published: str
    measured: str
    holds: bool

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Reproduction:
    """The outcome of one reproduction.

    Attributes:
        name: ``"fig5.1"`` ... ``"racetrack"``.
        title: what the textbook figure shows.
        numbers: the measured numbers (JSON-ready).
        claims: the published results and how this run compares.
        figures: the PNG files written.
        data: the JSON file of :meth:`to_dict` written beside it.
        settings: the budget and seed.
        seconds: wall time.
    """

    name: str
    title: str
    numbers: dict[str, Any]
    claims: tuple[Claim, ...]
    figures: tuple[Path, ...]
    data: Path
    settings: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def all_hold(self) -> bool:
        return all(claim.holds for claim in self.claims)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (NumPy scalars and arrays converted)."""
        document = {"name": self.name, "title": self.title, "settings": self.settings, "numbers": self.numbers,
                    "claims": [claim.to_dict() for claim in self.claims], "all_claims_hold": self.all_hold,
                    "figures": [str(p) for p in self.figures], "data": str(self.data),
                    "seconds": round(self.seconds, 3)}
        return json_ready(document)


# ------------------------------------------------------------------------------------------------------------------
# Running importance-sampling estimates (Figures 5.3 and 5.4)
# ------------------------------------------------------------------------------------------------------------------

@nb.njit(cache=True, nogil=True)
def running_is_kernel(params, cum_b, deterministic_b, log_ratio, n_episodes, max_steps, gamma, checkpoints,
                      env_gen, policy_gen, out):
    """Ordinary and weighted importance-sampling estimates of ``v_pi(S_0)`` after each checkpoint.

    Plays ``n_episodes`` episodes of the behaviour policy ``b`` (rows of ``cum_b``; ``deterministic_b[obs] >= 0``
    for one-hot rows), drawing exactly as :func:`mcrl.envs._rollouts.simulate_kernel` does. Episode ``i`` has the weight
    ``rho_i = exp(sum_t log_ratio[S_t, A_t])`` (``log_ratio = log pi - log b``, ``[n_obs, n_actions]``, ``-inf``
    where ``pi`` never acts) and the return ``G_i = sum_t gamma^t R_{t+1}``. After ``n = checkpoints[k]`` episodes
    (increasing, 1-based):

        out[k, 0] = sum_{i<=n} rho_i G_i / n                  (ordinary IS, eq. 5.5)
        out[k, 1] = sum_{i<=n} rho_i G_i / sum_{i<=n} rho_i    (weighted IS, eq. 5.6; 0 while the sum is 0)
        out[k, 2] = #{i <= n : rho_i > 0}

    ``out`` is float64 ``[len(checkpoints), 3]``. An episode still running after ``max_steps`` is cut there.
    """
    sum_wg = 0.0
    sum_w = 0.0
    n_consistent = 0
    k = 0
    for i in range(n_episodes):
        s = env_reset(params, env_gen)
        t = 0
        log_rho = 0.0
        g = 0.0
        discount = 1.0
        while True:
            obs = env_observe(params, s)
            a = deterministic_b[obs]
            if a < 0:
                a = inverse_cdf_action(cum_b, obs, policy_gen.random())
            s, r, done = env_step(params, s, a, env_gen)
            log_rho += log_ratio[obs, a]
            g += discount * r
            discount *= gamma
            t += 1
            if done or t == max_steps:
                break
        w = np.exp(log_rho)
        sum_wg += w * g
        sum_w += w
        if w > 0.0:
            n_consistent += 1
        while k < len(checkpoints) and checkpoints[k] == i + 1:
            out[k, OIS] = sum_wg / (i + 1)
            out[k, WIS] = sum_wg / sum_w if sum_w > 0.0 else 0.0
            out[k, N_CONSISTENT] = n_consistent
            k += 1


def log_ratio_table(target: TabularPolicy, behaviour: TabularPolicy) -> np.ndarray:
    """float64 ``[n_obs, n_actions]``: ``log pi(a | s) - log b(a | s)``; ``-inf`` where ``pi`` is 0, 0 where ``b``
    is 0 (such actions are never drawn)."""
    drawn = behaviour.probs > 0
    with np.errstate(divide="ignore"):
        log_pi = np.log(target.probs)
    return np.where(drawn, log_pi - np.log(np.where(drawn, behaviour.probs, 1.0)), 0.0)


def running_is_reference(batch, target: TabularPolicy, gamma: float, checkpoints: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`running_is_kernel` computed from the episodes ``batch`` (an :class:`~mcrl.EpisodeBatch`
    of the behaviour policy); returns the same ``[len(checkpoints), 3]`` table."""
    from mcrl.episodes._returns import discounted_returns_reference

    starts = batch.offsets[:-1]
    with np.errstate(divide="ignore"):
        log_rho_t = np.log(target.probs[batch.state, batch.action]) - batch.behavior_logp
    w = np.exp(np.add.reduceat(log_rho_t, starts))
    g = discounted_returns_reference(batch.reward, batch.offsets, gamma)[starts]
    sum_wg, sum_w = np.cumsum(w * g), np.cumsum(w)
    n = np.asarray(checkpoints, np.int64)
    out = np.empty((len(n), 3))
    out[:, OIS] = sum_wg[n - 1] / n
    with np.errstate(invalid="ignore", divide="ignore"):
        out[:, WIS] = np.where(sum_w[n - 1] > 0, sum_wg[n - 1] / sum_w[n - 1], 0.0)
    out[:, N_CONSISTENT] = np.cumsum(w > 0)[n - 1]
    return out


def running_is_estimates(env: Environment, target: TabularPolicy, behaviour: TabularPolicy, n_episodes: int,
                         checkpoints: np.ndarray, streams: list[Stream], *, gamma: float = 1.0,
                         max_steps: int | None = None, threads: int | None = None) -> np.ndarray:
    """float64 ``[len(streams), len(checkpoints), 3]``: one independent run of :func:`running_is_kernel` per
    stream (runs in parallel; the result does not depend on ``threads``)."""
    cum_b, deterministic_b = policy_tables(behaviour)
    ratio = log_ratio_table(target, behaviour)
    checkpoints = np.ascontiguousarray(checkpoints, np.int64)
    limit = env.max_steps if max_steps is None else int(max_steps)

    def run(stream: Stream) -> np.ndarray:
        out = np.zeros((len(checkpoints), 3))
        running_is_kernel(env.kernel_params, cum_b, deterministic_b, ratio, int(n_episodes), limit, float(gamma),
                          checkpoints, stream.env, stream.policy, out)
        return out

    return np.stack(run_blocks(run, list(streams), threads))


def log_checkpoints(n_episodes: int, per_decade: int = 60) -> np.ndarray:
    """int64, increasing: 1..n_episodes spaced evenly on a log scale (every integer up to ``per_decade``), ending
    at ``n_episodes``."""
    n_points = int(np.ceil(np.log10(max(n_episodes, 1)) * per_decade)) + 1
    points = np.unique(np.round(np.logspace(0, np.log10(n_episodes), n_points)).astype(np.int64))
    return np.unique(np.concatenate([points, np.arange(1, min(per_decade, n_episodes) + 1), [n_episodes]]))


# ------------------------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------------------------



def finished(name: str, title: str, numbers: dict, claims: list[Claim], figures: tuple[Path, ...], out: Path,
             settings: dict, started: float) -> Reproduction:
    """The :class:`Reproduction`, after writing its JSON file ``<name>.json`` into ``out``."""
    data = out / f"{name.replace('.', '_')}.json"
    result = Reproduction(name, title, numbers, tuple(claims), tuple(figures), data, settings,
                          time.perf_counter() - started)
    data.write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def rounded(x: float, digits: int = 6) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), digits)


# ------------------------------------------------------------------------------------------------------------------
# Figure 5.1: first-visit prediction of the stick-on-20 policy
# ------------------------------------------------------------------------------------------------------------------

FIG5_1_EPISODES = (10_000, 500_000)
Z_FAMILY = 4.6
"""Two-sided Bonferroni bound for ~200 states at family level 0.001: an estimate may miss by this many SE."""


def fig5_1_budgets(episodes: int) -> tuple[int, int]:
    """Figure 5.1's two budgets for ``--episodes N``: N and the book's 1 : 50 below it (10,000 for 500,000),
    at least 1 episode (N alone gave the small budget N too below 10,000, and the JSON kept one of the two)."""
    return min(FIG5_1_EPISODES[0], max(1, episodes * FIG5_1_EPISODES[0] // FIG5_1_EPISODES[1])), episodes


def figure_states(env: Environment) -> np.ndarray:
    """int64 ``[200]``: the observations of Figures 5.1 and 5.2 (player 12..21 x dealer A..10 x usable ace 0/1),
    whose indices are also the model states of the exploring starts (no natural among them)."""
    return np.asarray(env.model.observation_index[env.model.es_states], np.int64)


def value_errors(estimate: np.ndarray, se: np.ndarray, exact: np.ndarray, states: np.ndarray) -> dict[str, Any]:
    """RMS and max ``|estimate - exact|`` over ``states``, how many of those with a standard error lie beyond
    ``Z_FAMILY`` of them, and how many have none (``no_spread``: unvisited, or every return equal, where no
    multiple of a zero standard error can say whether the estimate is close)."""
    error = estimate[states] - exact[states]
    se_states = np.nan_to_num(se[states], nan=0.0)
    spread = se_states > 0
    beyond = spread & (np.abs(error) > Z_FAMILY * se_states)
    return {"states": int(len(states)), "rms_error": rounded(np.sqrt(np.mean(error ** 2))),
            "max_abs_error": rounded(np.abs(error).max()), "beyond_4.6_se": int(beyond.sum()),
            "no_spread": int((~spread).sum())}


def reproduce_fig5_1(out_dir, *, episodes: tuple[int, int] = FIG5_1_EPISODES, seed: SeedLike = 0) -> Reproduction:
    """Figure 5.1: first-visit MC estimates of ``v_pi`` for the stick-on-20 policy (Example 5.1), after
    ``episodes[0]`` and ``episodes[1]`` episodes, against the exact values, over the 200 states of the figure."""
    from mcrl.envs._blackjack import blackjack_threshold_policy
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import evaluate_policy
    from mcrl.plots._textbook import fig5_1_figure
    from mcrl.prediction._tabular import predict_policy

    started = time.perf_counter()
    small, large = (check_positive_int(n, "episodes") for n in episodes)
    out = made_folder(out_dir)
    env = make("Blackjack-v1")
    pi = blackjack_threshold_policy(20)
    exact = evaluate_policy(env.model, pi).v  # on observations: (21, d, 1) averages in the naturals, as MC does
    states = figure_states(env)
    usable = env.state_space.components(states)[2] == 1
    estimates, numbers = {}, {"exact_values": "mcrl.evaluate_policy on the exact Blackjack model"}
    for n, child in zip((small, large), np.random.SeedSequence(seed).spawn(2), strict=True):
        result = predict_policy(env, pi, n, seed=child)
        values, se = np.nan_to_num(result.values, nan=0.0), result.standard_error
        estimates[n] = values
        numbers[f"{n}_episodes"] = {
            "usable_ace": value_errors(values, se, exact, states[usable]),
            "no_usable_ace": value_errors(values, se, exact, states[~usable]),
            "all": value_errors(values, se, exact, states),
        }
    first, last = numbers[f"{small}_episodes"], numbers[f"{large}_episodes"]
    sums = env.state_space.components(states)[0]
    high = estimates[large][states[sums >= 20]].min()
    low = estimates[large][states[sums < 20]].max()
    claims = [
        Claim("After many episodes the estimates match the true values of the policy",
              f"after {large:,} episodes the surfaces are close to the true values",
              f"{last['all']['beyond_4.6_se']} of 200 states beyond 4.6 standard errors of the exact value"
              + (f" ({last['all']['no_spread']} without a standard error to judge by)" if last["all"]["no_spread"]
                 else "") + f"; max |error| {last['all']['max_abs_error']:.4f}, RMS {last['all']['rms_error']:.4f}",
              last["all"]["beyond_4.6_se"] == 0 and last["all"]["no_spread"] == 0),
        Claim("Usable-ace states are rarer, so their early estimates are noisier",
              f"after {small:,} episodes the usable-ace surfaces are the rougher ones",
              f"RMS error usable ace {first['usable_ace']['rms_error']:.4f} vs no usable ace "
              f"{first['no_usable_ace']['rms_error']:.4f}",
              first["usable_ace"]["rms_error"] > first["no_usable_ace"]["rms_error"]),
        Claim("Sticking only on 20 or 21 pays only there: the values jump up at player sums 20 and 21",
              "surfaces high at 20-21, low below",
              f"lowest estimate at 20-21: {high:+.3f}; highest at 12-19: {low:+.3f}", bool(high > low)),
    ]
    figure = fig5_1_figure(estimates[small], estimates[large], small, large, out / "fig5_1.png")
    return finished("fig5.1", "Figure 5.1: values of the stick-on-20 policy by first-visit MC prediction", numbers,
                    claims, (figure,), out, {"episodes": [small, large], "seed": seed}, started)


# ------------------------------------------------------------------------------------------------------------------
# Figure 5.2: Monte Carlo ES
# ------------------------------------------------------------------------------------------------------------------

FIG5_2_EPISODES = 5_000_000
NEAR_TIE = 0.05
"""A learned action that is not optimal is excused when the two actions' exact values differ by less than this."""
V_TOLERANCE = 0.05
"""Largest accepted ``|max_a Q(s, a) - v*(s)|`` over the 200 states at the default budget."""
NOTCH = (18, 1, 1)
"""Soft 18 (usable ace) against a dealer's ace: the notch of Figure 5.2's usable-ace policy."""

def book_fig5_2_action(player: int, dealer: int, usable_ace: bool) -> int:
    """The action of the optimal policy Figure 5.2 prints (``STICK`` or ``HIT``; the dealer's ace is 1): with a
    usable ace stick from 19, and on 18 except against A, 9 and 10; without one stick from 17, from 13 against a
    dealer's 2-6 and on 12 against 4-6."""
    if usable_ace:
        return STICK if player >= 19 or (player == 18 and dealer not in (1, 9, 10)) else HIT
    if player >= 17:
        return STICK
    if player >= 13:
        return STICK if 2 <= dealer <= 6 else HIT
    return STICK if player == 12 and 4 <= dealer <= 6 else HIT


def reproduce_fig5_2(out_dir, *, episodes: int = FIG5_2_EPISODES, seed: SeedLike = 0) -> Reproduction:
    """Figure 5.2: the policy and state values Monte Carlo ES finds on Blackjack (Example 5.3), compared state by
    state with the exact optimum of :func:`mcrl.solve_optimal` over the 200 exploring-start states."""
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import solve_optimal
    from mcrl.plots._textbook import fig5_2_figure
    from mcrl.runs._learners import mc_exploring_starts

    started = time.perf_counter()
    episodes = check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    env = make("Blackjack-v1")
    optimal = solve_optimal(env.model)
    result = mc_exploring_starts(env, episodes, seed=seed)
    states = figure_states(env)
    learned = result.policy.greedy_actions()[states]
    agrees = optimal.optimal_actions[states, learned]
    gap = np.abs(optimal.q_model[states, 0] - optimal.q_model[states, 1])
    tried = result.visits[states] > 0  # max over the actions tried; NaN for a state no episode visited
    v_learned = np.where(tried.any(axis=1), np.where(tried, result.q[states], -np.inf).max(axis=1), np.nan)
    v_error = np.abs(v_learned - optimal.v_model[states])
    player, dealer, ace = env.state_space.components(states)
    usable = ace == 1
    book = np.array([book_fig5_2_action(int(p), int(d), bool(u)) for p, d, u in zip(player, dealer, ace, strict=True)])
    book_is_optimal = optimal.optimal_actions[states, book]
    notch = env.state_space.index(NOTCH)
    names = env.action_names
    notch_exact = [names[a] for a in np.flatnonzero(optimal.optimal_actions[notch])]
    notch_learned = names[int(result.policy.greedy_actions()[notch])]
    misses = [{"state": env.state_space.to_json(int(s)), "learned": names[int(a)], "exact_gap": rounded(g)}
              for s, a, g in zip(states[~agrees], learned[~agrees], gap[~agrees], strict=True)]
    numbers = {
        "states_agreeing": int(agrees.sum()), "states_compared": int(len(states)),
        "agreeing_usable_ace": int(agrees[usable].sum()), "agreeing_no_usable_ace": int(agrees[~usable].sum()),
        "disagreements": misses,
        "max_abs_v_error": rounded(np.nanmax(v_error)), "rms_v_error": rounded(np.sqrt(np.nanmean(v_error ** 2))),
        "notch": {"state": list(NOTCH), "exact_optimal": notch_exact, "learned": notch_learned},
        "book_policy_optimal_states": int(book_is_optimal.sum()),
        "episodes_per_second": rounded(result.episodes_per_second, 0),
    }
    claims = [
        Claim("The optimal policy of Figure 5.2", "the policy printed in Figure 5.2 (200 states)",
              f"the book's action is optimal by mcrl's exact solver in {int(book_is_optimal.sum())} of 200 states",
              bool(book_is_optimal.all())),
        Claim("Monte Carlo ES finds the optimal policy", "the policy of Figure 5.2 is optimal",
              f"{int(agrees.sum())} of 200 states take an optimal action; the others are near-ties "
              f"(largest exact gap {max([m['exact_gap'] for m in misses], default=0.0):.4f})",
              bool(agrees.sum() >= 195 and (gap[~agrees] < NEAR_TIE).all())),
        Claim("Usable ace: hit a soft 18 against the dealer's ace (the notch)",
              "usable-ace policy: STICK from 18 except against A, 9, 10",
              f"exact optimal: {', '.join(notch_exact)}; learned: {notch_learned}",
              notch_exact == [names[HIT]] and notch_learned == names[HIT]),
        Claim("max_a Q of the learned Q is the optimal value v_*",
              "v_* surfaces of Figure 5.2",
              f"max |V - V*| over the 200 states {np.nanmax(v_error):.4f} (RMS "
              f"{np.sqrt(np.nanmean(v_error ** 2)):.4f})", bool(np.nanmax(v_error) < V_TOLERANCE)),
    ]
    figure = fig5_2_figure(env, result, optimal, out / "fig5_2.png")
    return finished("fig5.2", "Figure 5.2: the optimal policy and state values found by Monte Carlo ES", numbers,
                    claims, (figure,), out, {"episodes": episodes, "seed": seed}, started)


# ------------------------------------------------------------------------------------------------------------------
# Figure 5.3: ordinary vs weighted importance sampling on one Blackjack state
# ------------------------------------------------------------------------------------------------------------------

FIG5_3_STATE = (13, 2, 1)
"""Example 5.4: player sum 13 with a usable ace, dealer showing a deuce."""
FIG5_3_EPISODES, FIG5_3_RUNS = 10_000, 100


def example_5_4_environment() -> Environment:
    """Blackjack whose every episode starts in Example 5.4's state (player 13 with a usable ace, dealer 2).

    It is the exact Blackjack model with the start distribution on that one state, simulated by the compiled
    tabular kernel; its exact start value is the true value of the state.
    """
    from mcrl.envs._blackjack import model_state
    from mcrl.envs._registry import make

    blackjack = make("Blackjack-v1")
    start = np.zeros(blackjack.model.n_states)
    start[model_state(*FIG5_3_STATE)] = 1.0
    model = dataclasses.replace(blackjack.model, initial_probs=start)
    return dataclasses.replace(blackjack, options={**blackjack.options, "start": list(FIG5_3_STATE)},
                               kernel_params=model.kernel_params(), model=model, gymnasium_factory=None)


def check_fig5_3_runs(runs: int) -> int:
    """``runs``; McrlInputError below 2: Figure 5.3's unbiasedness claim compares the mean over the runs with its
    standard error across them, which one run does not have."""
    if runs < 2:
        raise McrlInputError(f"--runs {runs}: fig5.3 needs at least 2 runs (its unbiasedness claim compares the "
                             "mean over the runs with its standard error across them)")
    return runs


def reproduce_fig5_3(out_dir, *, runs: int = FIG5_3_RUNS, episodes: int = FIG5_3_EPISODES,
                     seed: SeedLike = 0) -> Reproduction:
    """Figure 5.3: mean squared error of ordinary and weighted importance sampling of Example 5.4's state, target
    stick-on-20, behaviour uniform random, over 1..``episodes`` episodes averaged over ``runs`` independent runs
    (at least 2, :func:`check_fig5_3_runs`)."""
    from mcrl.envs._blackjack import blackjack_threshold_policy
    from mcrl.exact._solvers import evaluate_policy
    from mcrl.plots._textbook import fig5_3_figure

    started = time.perf_counter()
    runs, episodes = check_fig5_3_runs(check_positive_int(runs, "runs")), check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    env = example_5_4_environment()
    target, behaviour = blackjack_threshold_policy(20), uniform_policy(env.state_space, env.n_actions)
    v_true = evaluate_policy(env.model, target).start_value
    n = np.arange(1, episodes + 1)
    estimates = running_is_estimates(env, target, behaviour, episodes, n, spawn_streams(seed, runs))
    squared = (estimates[:, :, :2] - v_true) ** 2
    mse_ois, mse_wis = squared[:, :, OIS].mean(axis=0), squared[:, :, WIS].mean(axis=0)
    early = min(10, episodes)
    final_ois, final_wis = estimates[:, -1, OIS], estimates[:, -1, WIS]
    se_final = final_ois.std(ddof=1) / np.sqrt(runs)
    se_final_wis = final_wis.std(ddof=1) / np.sqrt(runs)
    marks = [m for m in (1, 10, 100, 1000, 10_000, 100_000) if m <= episodes]
    numbers = {
        "true_value": rounded(v_true), "book_true_value": BOOK_FIG5_3_VALUE,
        "mse": {str(m): {"ordinary": rounded(mse_ois[m - 1]), "weighted": rounded(mse_wis[m - 1])} for m in marks},
        "ordinary_mean_at_end": rounded(final_ois.mean()), "ordinary_mean_se": rounded(se_final),
        "weighted_mean_at_end": rounded(final_wis.mean()), "weighted_mean_se": rounded(se_final_wis),
    }
    claims = [
        Claim("The true value of the state", f"{BOOK_FIG5_3_VALUE} (book, from 100 million episodes)",
              f"{v_true:.5f} (mcrl's exact solver)", abs(v_true - BOOK_FIG5_3_VALUE) < 1e-3),
        Claim("Weighted importance sampling has much lower error early on",
              "weighted IS error lower at the start of Figure 5.3",
              f"MSE after {early} episodes: weighted {mse_wis[early - 1]:.3f}, ordinary {mse_ois[early - 1]:.3f}",
              bool(mse_wis[early - 1] < mse_ois[early - 1])),
        Claim("The error of both goes to zero as episodes accumulate", "both curves decline towards 0",
              f"MSE after {episodes:,} episodes: weighted {mse_wis[-1]:.4f}, ordinary {mse_ois[-1]:.4f} (a tenth of "
              f"the MSE at {early} needed)",
              bool(mse_wis[-1] < mse_wis[early - 1] / 10 and mse_ois[-1] < mse_ois[early - 1] / 10)),
        Claim("Ordinary importance sampling is unbiased", "unbiased (section 5.5)",
              f"mean over {runs} runs after {episodes:,} episodes {final_ois.mean():+.4f} +- {se_final:.4f} (SE) vs "
              f"{v_true:+.4f}", bool(abs(final_ois.mean() - v_true) < 3 * se_final)),
        Claim("Weighted importance sampling converges to the true value (its bias falls to zero)",
              "biased, but the bias converges asymptotically to zero (section 5.5)",
              f"mean over {runs} runs after {episodes:,} episodes {final_wis.mean():+.4f} +- {se_final_wis:.4f} (SE) "
              f"vs {v_true:+.4f}", bool(abs(final_wis.mean() - v_true) < 3 * se_final_wis)),
    ]
    figure = fig5_3_figure(n, mse_ois, mse_wis, runs, out / "fig5_3.png")
    return finished("fig5.3", "Figure 5.3: ordinary vs weighted importance sampling on one Blackjack state",
                    numbers, claims, (figure,), out, {"runs": runs, "episodes": episodes, "seed": seed}, started)


# ------------------------------------------------------------------------------------------------------------------
# Figure 5.4: infinite variance of ordinary importance sampling
# ------------------------------------------------------------------------------------------------------------------

FIG5_4_EPISODES, FIG5_4_RUNS = 10_000_000, 10
FAR_FROM_ONE = 0.05
"""Ordinary IS 'has not converged' when some run ends further than this from the true value 1."""
MILLIONS = 1_000_000
"""The book's statement is about millions of episodes: a smaller budget cannot show it (the claim does not hold)."""


def in_all_runs(runs: int, holds: bool) -> str:
    """``"in all N runs"`` / ``"in not all N runs"``, or for one run ``"in the 1 run"`` / ``"not in the 1 run"``."""
    if runs == 1:
        return "in the 1 run" if holds else "not in the 1 run"
    return f"in {'all' if holds else 'not all'} {runs} runs"


def where_runs_end(final: np.ndarray) -> str:
    """``"the N runs lie in [lo, hi]"``, or for one run ``"the 1 run ends at x"``."""
    if len(final) == 1:
        return f"the 1 run ends at {final[0]:.3f}"
    return f"the {len(final)} runs lie in [{final.min():.3f}, {final.max():.3f}]"


def reproduce_fig5_4(out_dir, *, runs: int = FIG5_4_RUNS, episodes: int = FIG5_4_EPISODES,
                     seed: SeedLike = 0) -> Reproduction:
    """Figure 5.4: ordinary importance-sampling estimates of ``v_pi(s) = 1`` on Example 5.5 (target always left,
    behaviour uniform) over ``runs`` runs of ``episodes`` episodes, and the weighted estimates beside them."""
    from mcrl.envs._infinite_variance import LEFT
    from mcrl.envs._registry import make
    from mcrl.plots._textbook import fig5_4_figure

    started = time.perf_counter()
    runs, episodes = check_positive_int(runs, "runs"), check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    env = make("mcrl/InfiniteVariance-v0")
    target = deterministic_policy(env.state_space, np.array([LEFT]), env.n_actions, "always left")
    behaviour = uniform_policy(env.state_space, env.n_actions)
    checkpoints = log_checkpoints(episodes)
    estimates = running_is_estimates(env, target, behaviour, episodes, checkpoints, spawn_streams(seed, runs))
    ois, wis, consistent = estimates[:, :, OIS], estimates[:, :, WIS], estimates[:, :, N_CONSISTENT] > 0
    wis_exact = bool(np.all(wis[consistent] == 1.0))
    first = [int(checkpoints[np.argmax(row)]) if row.any() else None for row in consistent]
    final = ois[:, -1]
    worst = float(np.abs(final - 1.0).max())
    decades = [m for m in 10 ** np.arange(1, 10) if m <= episodes]
    numbers = {
        "true_value": 1.0,
        "ordinary_by_episodes": {str(m): [rounded(x, 4) for x in ois[:, np.searchsorted(checkpoints, m)]]
                                 for m in decades},
        "ordinary_at_end": [rounded(x, 4) for x in final],
        "max_abs_error_at_end": rounded(worst, 4),
        "weighted_exactly_one_after_first_consistent_episode": wis_exact,
        "first_consistent_episode_by_run": first,
    }
    claims = [
        Claim("Weighted importance sampling is exactly 1 from the first episode that ends with left",
              "weighted IS gives exactly 1 once an episode consistent with the target has been seen",
              f"weighted estimate == 1.0 at every checkpoint after the first consistent episode "
              f"{in_all_runs(runs, wis_exact)}", wis_exact),
        Claim("Ordinary importance sampling fails to converge to 1 within the budget",
              "the ordinary IS estimates are still erratic and away from 1 after millions of episodes",
              f"after {episodes:,} episodes {where_runs_end(final)}, up to {worst:.3f} from 1"
              + ("" if episodes >= MILLIONS else f" (not shown: the statement is about millions of episodes, the "
                                                  f"budget is {episodes:,})"),
              worst > FAR_FROM_ONE and episodes >= MILLIONS),
    ]
    figure = fig5_4_figure(checkpoints, ois, wis, out / "fig5_4.png")
    return finished("fig5.4", "Figure 5.4: ordinary importance sampling on Example 5.5 (infinite variance)",
                    numbers, claims, (figure,), out, {"runs": runs, "episodes": episodes, "seed": seed}, started)


# ------------------------------------------------------------------------------------------------------------------
# Exercise 5.12: the racetrack
# ------------------------------------------------------------------------------------------------------------------

RACETRACK_EPISODES = 3_000_000
RACETRACK_STEP_LIMIT = 300
"""Off-policy episodes are cut (truncated) after this many steps. A greedy policy that stands still on a start
cell never ends an episode, and its standing action is updated only by a greedy tail that does; with the limit, an
episode that stands until it is cut gives the standing action returns near -300 and frees it. Measured
(docs/reproductions.md): the library's runs at epsilon 0.05 finished everywhere with or without it; a sequential
implementation at epsilon 0.02 without it missed 1 to 6 of the 23 starts of track b at 1M episodes, none with it."""
RACETRACK_EPSILON = 0.05
"""The off-policy behaviour: epsilon-greedy in the current ``Q``. Every greedy step multiplies the importance weight
by ``1 / (1 - epsilon + epsilon / 9)``, 1.05 at 0.05 against 1.10 at 0.1, so the weights of a tail of 10-30 steps
stay within a factor of a few of each other; 0.05 gave the shortest laps of 0.02, 0.05 and 0.1
(docs/reproductions.md)."""
RACETRACK_REFERENCE_EPSILON = 0.1


LAP_LIMIT = 1000


def greedy_lap(env: Environment, actions: np.ndarray, cell: tuple[int, int]) -> int | None:
    """Steps the deterministic policy ``actions`` (``[n_obs]``) takes from ``cell`` to the finish with the noise
    off, or None when it is still driving after ``LAP_LIMIT`` steps. A crash restarts the car on a start cell drawn
    from a fixed seed, as in the environment (optimal policies crash on purpose from some start cells)."""
    from mcrl.envs._racetrack import racetrack_trajectory, track_grid

    path = racetrack_trajectory(env, actions, cell, max_steps=LAP_LIMIT, restart_seed=0)
    return len(path) - 1 if track_grid(env.options["track"])[path[-1]] == "F" else None


def start_values(env: Environment, probs: np.ndarray) -> list[float | None]:
    """The exact expected return (minus the expected steps, noise on) of the policy ``probs`` from each start
    cell; Nones when the policy may never finish."""
    from mcrl.envs._racetrack import start_cells, track_grid
    from mcrl.exact._solvers import evaluate_policy

    try:
        v = evaluate_policy(env.model, probs).v
    except McrlInputError:
        return [None] * len(start_cells(track_grid(env.options["track"])))
    return [rounded(v[env.state_space.index((r, c, 0, 0))], 3)
            for r, c in start_cells(track_grid(env.options["track"]))]


def standing_starts(env: Environment, actions: np.ndarray) -> list[list[int]]:
    """The start cells where the deterministic policy ``actions`` keeps the car standing: its action in
    ``(row, col, 0, 0)`` leaves the velocity at ``(0, 0)``, which only the start line allows, so it never leaves."""
    from mcrl.envs._racetrack import INCREMENTS, next_velocity, start_cells, track_grid

    standing = []
    for r, c in start_cells(track_grid(env.options["track"])):
        d_row, d_col = INCREMENTS[actions[env.state_space.index((r, c, 0, 0))]]
        if tuple(int(v) for v in next_velocity(0, 0, d_row, d_col, True)) == (0, 0):
            standing.append([r, c])
    return standing


def track_summary(env: Environment, result, optimal) -> dict[str, Any]:
    """Per start cell: the noise-free lap of the learned greedy policy and of the exact optimal one, and both
    policies' exact expected returns with the noise on; the start cells where the learned policy stands still."""
    from mcrl.envs._racetrack import start_cells, track_grid

    cells = start_cells(track_grid(env.options["track"]))
    learned = result.policy.greedy_actions()
    best = optimal.policy.argmax(axis=1)
    laps = [greedy_lap(env, learned, cell) for cell in cells]
    return {"start_cells": [list(c) for c in cells], "learned_laps": laps,
            "optimal_laps": [greedy_lap(env, best, cell) for cell in cells],
            "starts_finishing": sum(lap is not None for lap in laps), "n_starts": len(cells),
            "standing_starts": standing_starts(env, learned),
            "learned_expected_return": start_values(env, result.policy.probs),
            "optimal_expected_return": start_values(env, optimal.policy),
            "optimal_start_value": rounded(optimal.start_value, 3), "n_truncated": result.n_truncated,
            "seconds": rounded(result.seconds, 2)}


def reproduce_racetrack(out_dir, *, episodes: int = RACETRACK_EPISODES, seed: SeedLike = 0,
                        tracks: tuple[str, ...] = ("a", "b")) -> Reproduction:
    """Exercise 5.12: off-policy MC control (weighted importance sampling, epsilon-greedy behaviour in the current
    ``Q`` with epsilon :data:`RACETRACK_EPSILON`, greedy target, episodes cut at :data:`RACETRACK_STEP_LIMIT`
    steps) on both tracks of Figure 5.5, ``episodes`` per track; the greedy policy's noise-free laps from every
    start cell against the exact optimal policy of :func:`mcrl.solve_optimal`.

    On-policy first-visit MC control (epsilon 0.1) with the same budget runs beside it as a reference. The JSON
    lists the start cells where a learned policy stands still (``standing_starts``: standing costs exactly one step
    more than the best move, ``q*(s, stand) = v*(s) - 1``, and is the way off-policy control used to fail here;
    docs/reproductions.md has the measurements).
    """
    from mcrl.control._schedules import EpsilonSchedule
    from mcrl.envs._racetrack import make_racetrack
    from mcrl.exact._solvers import solve_optimal
    from mcrl.plots._textbook import racetrack_learning_figure, racetrack_trajectories_figure
    from mcrl.runs._learners import mc_off_policy, mc_on_policy

    started = time.perf_counter()
    episodes = check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    behaviour = EpsilonSchedule("constant", RACETRACK_EPSILON)
    reference_schedule = EpsilonSchedule("constant", RACETRACK_REFERENCE_EPSILON)
    numbers: dict[str, Any] = {}
    figures, off_results, on_results, optimal_values, claims = [], {}, {}, {}, []
    for track, child in zip(tracks, np.random.SeedSequence(seed).spawn(len(tracks)), strict=True):
        env = make_racetrack(track)
        optimal = solve_optimal(env.model)
        off_seed, on_seed = child.spawn(2)
        off = mc_off_policy(env, episodes, schedule=behaviour, seed=off_seed, max_steps=RACETRACK_STEP_LIMIT)
        on = mc_on_policy(env, episodes, schedule=reference_schedule, seed=on_seed)
        numbers[f"track_{track}"] = {"off_policy": track_summary(env, off, optimal),
                                     "on_policy_reference": track_summary(env, on, optimal)}
        off_results[track], on_results[track], optimal_values[track] = off, on, optimal.start_value
        for name, result, key in (("off-policy", off, "off_policy"), ("on-policy", on, "on_policy_reference")):
            summary = numbers[f"track_{track}"][key]
            title = (f"Exercise 5.12, track {track}: {name} MC control, {episodes:,} episodes\n"
                     f"{summary['starts_finishing']} of {summary['n_starts']} starts finish when a crash restarts")
            figures.append(racetrack_trajectories_figure(
                env, result.policy, title, out / f"racetrack_{track}_{name.replace('-', '_')}.png"))
        claims.append(racetrack_claim(track, episodes, numbers[f"track_{track}"]))
    figures.append(racetrack_learning_figure(
        off_results, on_results, optimal_values, out / "racetrack_learning.png",
        f"off-policy epsilon = {RACETRACK_EPSILON}, on-policy epsilon = {RACETRACK_REFERENCE_EPSILON}"))
    return finished("racetrack", "Exercise 5.12: off-policy MC control on the racetracks of Figure 5.5", numbers,
                    claims, tuple(figures), out,
                    {"episodes": episodes, "epsilon": RACETRACK_EPSILON, "n_streams": off.settings["n_streams"],
                     "round_size": off.settings["round_size"], "max_steps": RACETRACK_STEP_LIMIT,
                     "reference_epsilon": RACETRACK_REFERENCE_EPSILON, "seed": seed, "tracks": list(tracks)},
                    started)


RACETRACK_EXTRA_STEPS = 1.0
"""Exercise 5.12's claim: the learned laps are on average less than this many steps longer than the optimal ones."""


def racetrack_claim(track: str, episodes: int, summaries: dict[str, Any]) -> Claim:
    """Exercise 5.12's claim for one track: off-policy control's greedy policy finishes from every start cell, its
    noise-free laps on average less than :data:`RACETRACK_EXTRA_STEPS` longer than the exact optimal policy's."""
    off, on = summaries["off_policy"], summaries["on_policy_reference"]
    finishes = off["starts_finishing"] == off["n_starts"]
    extra = float(np.mean(np.subtract(off["learned_laps"], off["optimal_laps"]))) if finishes else math.inf
    measured = (f"{off['starts_finishing']} of {off['n_starts']} start cells finish, laps {off['learned_laps']} vs "
                f"optimal {off['optimal_laps']} after {episodes:,} episodes"
                + (f" ({extra:+.2f} steps per lap)" if finishes else ""))
    if off["starts_finishing"] < off["n_starts"]:
        measured += (f"; the greedy policy stands still on {len(off['standing_starts'])} start cell(s) "
                     f"{off['standing_starts']} (on-policy MC control with the same budget: "
                     f"{on['starts_finishing']} of {on['n_starts']}, laps {on['learned_laps']})")
    return Claim(f"Track {track}: off-policy MC control finds a policy that finishes from every start, under "
                 f"{RACETRACK_EXTRA_STEPS:g} step per lap slower than the optimum on average (noise off)",
                 "Exercise 5.12 asks for the optimal policy by off-policy MC control", measured,
                 finishes and extra < RACETRACK_EXTRA_STEPS)


# ------------------------------------------------------------------------------------------------------------------
# Chapter 9: linear function approximation on the 1000-state random walk (Figures 9.1, 9.2, 9.5, 9.10)
# ------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class WalkTruth:
    """The 1000-state walk (Example 9.1) with the uniform policy, its true values ``v`` and on-policy distribution
    ``mu`` (eq. 9.2-9.3, normalised expected visits), all from mcrl's dynamic programming on the exact model."""

    env: Environment
    policy: TabularPolicy
    v: np.ndarray
    mu: np.ndarray

    def features(self, spec: str) -> np.ndarray:
        """float64 ``[1000, n_features]``: the dense features ``x(s)`` of ``spec`` over the walk's states."""
        from mcrl.features import dense_feature_table, parse_features
        from mcrl.features._tables import table_bounds

        low, high = table_bounds(self.env.state_space)
        return dense_feature_table(parse_features(spec, low=low, high=high), self.env.state_space)

    def projection(self, spec: str) -> np.ndarray:
        """float64 ``[1000]``: the ``mu``-weighted projection of ``v`` onto ``spec``'s features (the minimiser of
        VE, where gradient MC converges): :func:`mcrl.exact.value_projection`'s weights, computed from ``mu`` and
        ``v`` held here instead of solving the model again for every basis (a test checks they agree)."""
        from mcrl.exact._approximate import weighted_least_squares

        x = self.features(spec)
        return x @ weighted_least_squares(x, self.v, self.mu)

    def root_ve(self, values: np.ndarray) -> np.ndarray:
        """``sqrt(VE)`` (eq. 9.1, weighted by ``mu``) of ``values`` ``[..., 1000]``, one per row."""
        return np.sqrt(np.sum(self.mu * (values - self.v) ** 2, axis=-1))

    def rms_error(self, values: np.ndarray) -> np.ndarray:
        """The unweighted RMS error over the 1000 states of ``values`` ``[..., 1000]`` (Figure 9.2, right)."""
        return np.sqrt(np.mean((values - self.v) ** 2, axis=-1))


def walk_truth() -> WalkTruth:
    from mcrl.envs._registry import make
    from mcrl.exact._solvers import evaluate_policy, expected_visits

    env = make("mcrl/RandomWalk1000-v0")
    policy = uniform_policy(env.state_space, env.n_actions)
    visits = np.bincount(env.model.observation_index, weights=expected_visits(env.model, policy, 1.0),
                         minlength=env.state_space.n)
    return WalkTruth(env, policy, evaluate_policy(env.model, policy).v, visits / visits.sum())


def weights_at(env: Environment, policy: TabularPolicy, features, checkpoints, *, step_size: float,
               algorithm: str = "gradient-mc", n: int = 1, seed: SeedLike = 0) -> np.ndarray:
    """float64 ``[len(checkpoints), n_features]``: the weights of ``algorithm`` (``"gradient-mc"``, every-visit,
    or ``"semi-gradient-td"`` with ``n`` steps) after each of the increasing episode counts ``checkpoints``.

    The learner of :func:`mcrl.predict_approximate` runs once on its one stream of ``seed`` and is read at each
    checkpoint (the resumable kernel carries on from where it stopped), so row ``k`` equals
    ``predict_approximate(env, policy, features, checkpoints[k], algorithm=..., step_size=..., n=..., seed=seed)
    .weights`` exactly.
    """
    from mcrl._core.buffers import new_progress, run_growing
    from mcrl.prediction._approximate import FIRST_BUFFER, check_options, learn_env_kernel, new_learner

    checkpoints = np.asarray(checkpoints, np.int64)
    if checkpoints.ndim != 1 or len(checkpoints) == 0 or checkpoints[0] < 1 or np.any(np.diff(checkpoints) <= 0):
        raise McrlInputError("checkpoints must be increasing positive episode counts")
    options = check_options(algorithm, features, env.state_space, step_size, "every-visit", n, 1.0, 0.0, False)
    learner = new_learner(algorithm, options, env.state_space, None)
    (stream,) = spawn_streams(seed, 1)
    cum_policy, deterministic_action = policy_tables(policy)
    progress = new_progress()
    buffers = [np.zeros(FIRST_BUFFER, np.int64), np.zeros(FIRST_BUFFER), np.zeros(FIRST_BUFFER),
               np.zeros(FIRST_BUFFER, np.bool_)]
    out = np.empty((len(checkpoints), len(learner.w)))
    for k, count in enumerate(checkpoints):
        buffers = run_growing(
            lambda b, count=int(count): learn_env_kernel(env.kernel_params, cum_policy, deterministic_action, count,
                                                         env.max_steps, stream.env, stream.policy, learner, *b,
                                                         progress), buffers, env.max_steps)
        out[k] = learner.w
    return out


def curve_checkpoints(episodes: int, points: int) -> np.ndarray:
    """int64: ``points`` episode counts (fewer when ``episodes`` is small) evenly spaced up to ``episodes``."""
    return np.unique(np.linspace(episodes / points, episodes, points).round().astype(np.int64).clip(1))


def mean_and_se(per_run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean over runs (axis 0) and its standard error across them (NaN for one run, which has none: null in
    the JSON, :func:`rounded`)."""
    runs = len(per_run)
    se = per_run.std(axis=0, ddof=1) / np.sqrt(runs) if runs > 1 else np.full(per_run.shape[1:], np.nan)
    return per_run.mean(axis=0), se


# ------------------------------------------------------------------------------------------------------------------
# Figure 9.1: gradient Monte Carlo with state aggregation on the 1000-state random walk
# ------------------------------------------------------------------------------------------------------------------

FIG9_1_EPISODES = 100_000
FIG9_1_STEP_SIZE = 2e-5
FIG9_1_GROUPS = 100
PROJECTION_TOLERANCE = 0.05
"""The largest distance from the projection (or, for TD, its fixed point), at any state, that still counts as
'converged to it'."""


def reproduce_fig9_1(out_dir, *, episodes: int = FIG9_1_EPISODES, seed: SeedLike = 0) -> Reproduction:
    """Figure 9.1: gradient Monte Carlo (``alpha = 2e-5``) with state aggregation (10 groups of 100 states) on the
    1000-state random walk (Example 9.1) over ``episodes`` episodes, against the true values and their
    ``mu``-weighted projection onto the aggregation (the minimiser of VE, eq. 9.1, where gradient MC converges), with
    the on-policy distribution ``mu``."""
    from mcrl.plots._textbook import fig9_1_figure
    from mcrl.prediction._approximate import predict_approximate

    started = time.perf_counter()
    episodes = check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    truth = walk_truth()
    env, policy, v_true, mu = truth.env, truth.policy, truth.v, truth.mu
    spec = f"aggregate:{FIG9_1_GROUPS}"
    result = predict_approximate(env, policy, spec, episodes, algorithm="gradient-mc", step_size=FIG9_1_STEP_SIZE,
                                 seed=seed)
    projection = truth.projection(spec)
    distance = float(np.abs(result.values - projection).max())
    ve = float(np.sum(mu * (result.values - v_true) ** 2))
    ve_projection = float(np.sum(mu * (projection - v_true) ** 2))
    start = int(np.argmax(mu))
    numbers = {
        "max_abs_from_projection": rounded(distance), "value_error": rounded(ve),
        "value_error_of_projection": rounded(ve_projection), "mu_peak_state": start,
        "mu_at_the_ends": [rounded(mu[0]), rounded(mu[-1])], "mu_peak": rounded(mu[start]),
        "group_values": [rounded(v, 4) for v in result.values[::FIG9_1_GROUPS]],
        "steps_per_second": rounded(result.n_steps / result.seconds if result.seconds else float("nan"), 0),
    }
    claims = [
        Claim("Gradient Monte Carlo converges to the mu-weighted least-squares approximation of v_pi (linear case: "
              "the global minimum of VE, section 9.3)",
              "the staircase of Figure 9.1 is the best approximation the aggregation allows under mu",
              f"max |v(s, w) - projection(s)| = {distance:.4f} over the 1000 states (tolerance "
              f"{PROJECTION_TOLERANCE})", distance < PROJECTION_TOLERANCE),
        Claim("Its VE is close to the smallest the features allow",
              "VE is minimised by the projection (eq. 9.1)",
              f"VE {ve:.5f} against the projection's {ve_projection:.5f}", ve < 1.25 * ve_projection),
        Claim("The on-policy distribution peaks at the start state and is smallest at the ends (Figure 9.1's mu)",
              "episodes start in the centre, state 500; the ends are rarely visited",
              f"the exact mu of the model (a check of the solver the other claims rest on, not of this run) peaks "
              f"at state index {start} (the book's {start + 1}) with {mu[start]:.5f}; ends {mu[0]:.2e} and "
              f"{mu[-1]:.2e}", abs(start - 499) <= 1 and max(mu[0], mu[-1]) < 0.1 * mu[start]),
    ]
    figure = fig9_1_figure(v_true, result.values, projection, mu, episodes, out / "fig9_1.png")
    return finished("fig9.1", "Figure 9.1: gradient Monte Carlo with state aggregation on the 1000-state random walk",
                    numbers, claims, (figure,), out, {"episodes": episodes, "seed": seed,
                                                      "step_size": FIG9_1_STEP_SIZE, "features": spec}, started)


# ------------------------------------------------------------------------------------------------------------------
# Figure 9.2: semi-gradient TD with state aggregation, and n-step TD against n and alpha
# ------------------------------------------------------------------------------------------------------------------

FIG9_2_EPISODES = 100_000
FIG9_2_STEP_SIZE = 2e-4
"""TD(0)'s step size in the left panel. The book gives none for it; this is ten times Figure 9.1's (TD's updates
vary less than MC's), and TD(0) lands within 0.02 of its fixed point at every state with it (docs/reproductions.md)."""
FIG9_2_RUNS = 100
FIG9_2_FIRST_EPISODES = 10
"""The right panel's error is averaged over the first 10 episodes of each run (as in Figure 7.2)."""
FIG9_2_GROUP_SIZE = 50
"""The right panel's aggregation: 20 groups of 50 states, 'quantitatively close to the 19 states' of Figure 7.2."""
FIG9_2_NS = tuple(2 ** k for k in range(10))
FIG9_2_ALPHAS = (0.0, 0.025, 0.05) + tuple(round(0.1 * k, 1) for k in range(1, 11))
"""The book's axis runs from alpha 0 (every curve starts at the zero weights' error) to 1; 0.025 and 0.05 hold the
minima of the largest n, which lie below 0.1."""
FIG9_2_PUBLISHED_BEST = (4, (0.25, 0.31))
"""Figure 9.2 (right), read off the book's figure: n = 4 does best, its lowest RMS error between about 0.25 and
0.3 (at alpha near 0.4)."""


def n_step_errors(truth: WalkTruth, seed: SeedLike, ns=FIG9_2_NS, alphas=FIG9_2_ALPHAS,
                  episodes: int = FIG9_2_FIRST_EPISODES, group_size: int = FIG9_2_GROUP_SIZE) -> np.ndarray:
    """float64 ``[len(ns), len(alphas)]``: for one run, n-step semi-gradient TD with aggregation by
    ``group_size``, the unweighted RMS error over the 1000 states after each of the first ``episodes`` episodes,
    averaged over them. Every ``(n, alpha)`` learns from the same episodes (the same ``seed``): common random
    numbers, so the comparison of ``n`` and ``alpha`` is not blurred by different episodes."""
    spec = f"aggregate:{group_size}"
    x = truth.features(spec)
    checkpoints = np.arange(1, episodes + 1)
    out = np.empty((len(ns), len(alphas)))
    for i, n in enumerate(ns):
        for j, alpha in enumerate(alphas):
            if alpha == 0:  # nothing is learned: the zero weights' error after every episode
                out[i, j] = float(truth.rms_error(np.zeros_like(truth.v)))
                continue
            w = weights_at(truth.env, truth.policy, spec, checkpoints, step_size=alpha, algorithm="semi-gradient-td",
                           n=n, seed=seed)
            out[i, j] = truth.rms_error(w @ x.T).mean()
    return out


def reproduce_fig9_2(out_dir, *, runs: int = FIG9_2_RUNS, episodes: int = FIG9_2_EPISODES,
                     seed: SeedLike = 0) -> Reproduction:
    """Figure 9.2. Left: semi-gradient TD(0) (``alpha = 2e-4``) with Figure 9.1's aggregation (10 groups of 100)
    over ``episodes`` episodes, against the true values, the TD fixed point (eq. 9.12) and the projection where
    Monte Carlo converges. Right: n-step semi-gradient TD with 20 groups of 50 states, the RMS error over the 1000
    states averaged over the first 10 episodes and ``runs`` runs, for ``n = 1, 2, 4, ..., 512`` and
    ``alpha = 0, 0.025, 0.05, 0.1, 0.2, ..., 1``. The left panel's TD(0) is compared with a gradient MC run of
    Figure 9.1 on the same episodes' budget (not with the projection, which no run can beat)."""
    from mcrl.exact._approximate import td_fixed_point
    from mcrl.plots._textbook import fig9_2_figure

    started = time.perf_counter()
    runs, episodes = check_positive_int(runs, "runs"), check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    truth = walk_truth()
    left_seed, right_seed, mc_seed = np.random.SeedSequence(seed).spawn(3)
    spec = f"aggregate:{FIG9_1_GROUPS}"
    x = truth.features(spec)
    (w_td,) = weights_at(truth.env, truth.policy, spec, [episodes], step_size=FIG9_2_STEP_SIZE,
                         algorithm="semi-gradient-td", seed=left_seed)
    v_td, fixed = x @ w_td, x @ td_fixed_point(truth.env.model, truth.policy, x)
    (w_mc,) = weights_at(truth.env, truth.policy, spec, [episodes], step_size=FIG9_1_STEP_SIZE, seed=mc_seed)
    projection = truth.projection(spec)
    ve_td, ve_fixed, ve_mc, ve_projection = (float(truth.root_ve(v) ** 2) for v in (v_td, fixed, x @ w_mc,
                                                                                     projection))
    from_fixed = float(np.abs(v_td - fixed).max())
    from_projection = float(np.abs(v_td - projection).max())
    per_run = np.stack(run_blocks(lambda child: n_step_errors(truth, child), right_seed.spawn(runs)))
    errors, errors_se = mean_and_se(per_run)
    best_i, best_j = np.unravel_index(np.argmin(errors), errors.shape)
    best_n, best_alpha = FIG9_2_NS[best_i], FIG9_2_ALPHAS[best_j]
    best_alphas = [FIG9_2_ALPHAS[j] for j in np.argmin(errors, axis=1)]
    numbers = {
        "left": {"value_error_td": rounded(ve_td), "value_error_td_fixed_point": rounded(ve_fixed),
                 "value_error_gradient_mc": rounded(ve_mc), "value_error_projection": rounded(ve_projection),
                 "max_abs_from_td_fixed_point": rounded(from_fixed),
                 "max_abs_from_projection": rounded(from_projection),
                 "group_values": [rounded(v, 4) for v in v_td[::FIG9_1_GROUPS]]},
        "right": {"n": list(FIG9_2_NS), "alpha": list(FIG9_2_ALPHAS),
                  "rms_error": [[rounded(e, 4) for e in row] for row in errors],
                  "rms_error_se": [[rounded(e, 4) for e in row] for row in errors_se],
                  "best": {"n": best_n, "alpha": best_alpha, "rms_error": rounded(errors[best_i, best_j], 4)},
                  "best_alpha_per_n": dict(zip(map(str, FIG9_2_NS), best_alphas, strict=True)),
                  "best_error_per_n": dict(zip(map(str, FIG9_2_NS), (rounded(e, 4) for e in errors.min(axis=1)),
                                               strict=True))},
    }
    claims = fig9_2_claims(ve_td, ve_mc, from_fixed, from_projection, best_n, best_alpha, errors[best_i, best_j],
                           best_alphas)
    figure = fig9_2_figure(truth.v, v_td, fixed, projection, episodes, np.asarray(FIG9_2_ALPHAS),
                           np.asarray(FIG9_2_NS), errors, runs, out / "fig9_2.png")
    return finished("fig9.2", "Figure 9.2: semi-gradient TD with state aggregation on the 1000-state random walk",
                    numbers, claims, (figure,), out,
                    {"runs": runs, "episodes": episodes, "seed": seed, "step_size": FIG9_2_STEP_SIZE,
                     "features": spec, "right_features": f"aggregate:{FIG9_2_GROUP_SIZE}",
                     "right_episodes": FIG9_2_FIRST_EPISODES}, started)


def fig9_2_claims(ve_td: float, ve_mc: float, from_fixed: float, from_projection: float, best_n: int,
                  best_alpha: float, best_error: float, best_alphas: list[float]) -> list[Claim]:
    """The claims of Figure 9.2 from its measured numbers (separate so that a test can feed numbers that fail):
    ``ve_mc`` is a gradient MC run's VE on the same features and budget, ``best_alphas`` the best alpha of each n
    (alpha 0 left out: it learns nothing)."""
    published_n, (low, high) = FIG9_2_PUBLISHED_BEST
    near = {published_n // 2, published_n, 2 * published_n}  # the book's n, or one power of 2 either side
    return [
        Claim("Semi-gradient TD(0)'s asymptotic values are farther from the true values than Monte Carlo's "
              "(Example 9.2)",
              "the near-asymptotic TD approximation of Figure 9.2 (left) is farther from v_pi than Figure 9.1's MC one",
              f"VE {ve_td:.5f} (TD(0)) against {ve_mc:.5f} (gradient MC, the same features and episodes): "
              f"{ve_td / ve_mc:.1f} times; TD(0) {from_fixed:.4f} from its fixed point (asymptotic below "
              f"{PROJECTION_TOLERANCE})", ve_td > ve_mc and from_fixed < PROJECTION_TOLERANCE),
        Claim("Semi-gradient TD(0) converges to the TD fixed point (eq. 9.12), not to the minimum of VE",
              "linear semi-gradient TD(0) converges to w_TD (section 9.4)",
              f"max |v(s, w) - v(s, w_TD)| = {from_fixed:.4f} (tolerance {PROJECTION_TOLERANCE}); from the "
              f"projection {from_projection:.4f}", from_fixed < PROJECTION_TOLERANCE and from_fixed < from_projection),
        Claim("An intermediate n does best, as with the tabular 19-state walk (Figure 7.2)",
              f"n = {published_n} does best, its lowest RMS error about {low:g}-{high:g} (read off the figure)",
              f"lowest RMS error {best_error:.4f} at n = {best_n}, alpha = {best_alpha} (accepted: n in "
              f"{sorted(near)}, error in [{low:g}, {high:g}])",
              best_n in near and low <= best_error <= high),
        Claim("The larger n, the smaller the best alpha (the minima move left, as in Figure 7.2)",
              "the curves for larger n have their minimum at smaller alpha",
              "best alpha for n = " + ", ".join(f"{n}: {a}" for n, a in zip(FIG9_2_NS, best_alphas, strict=True)),
              all(b <= a for a, b in itertools.pairwise(best_alphas)) and best_alphas[0] > best_alphas[-1]),
    ]


# ------------------------------------------------------------------------------------------------------------------
# Figures 9.5 and 9.10: learning curves of gradient MC with different features
# ------------------------------------------------------------------------------------------------------------------

CURVE_POINTS = 100
"""Checkpoints per learning curve (evenly spaced; the curve also starts at episode 0, all weights 0)."""


def root_ve_curves(truth: WalkTruth, bases: dict[str, tuple[str, float]], episodes: int, runs: int, seed: SeedLike
                   ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(episode counts [points + 1], {label: sqrt(VE) per run [runs, points + 1]})`` of gradient MC (every
    visit) with the features and step size ``bases[label] = (spec, alpha)``, from episode 0 (all weights 0). Run
    ``r`` is the ``r``-th child of ``seed`` for every basis: all bases learn from the same episodes."""
    checkpoints = curve_checkpoints(episodes, CURVE_POINTS)
    tables = {label: truth.features(spec) for label, (spec, _) in bases.items()}
    at_zero = truth.root_ve(np.zeros_like(truth.v))

    def run(child) -> dict[str, np.ndarray]:
        curves = {}
        for label, (spec, alpha) in bases.items():
            w = weights_at(truth.env, truth.policy, spec, checkpoints, step_size=alpha, seed=child)
            curves[label] = np.concatenate([[at_zero], truth.root_ve(w @ tables[label].T)])
        return curves

    per_run = run_blocks(run, np.random.SeedSequence(seed).spawn(runs))
    return (np.concatenate([[0], checkpoints]),
            {label: np.stack([curves[label] for curves in per_run]) for label in bases})


def curve_numbers(truth: WalkTruth, bases: dict[str, tuple[str, float]], episodes_axis: np.ndarray,
                  curves: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per basis: the settings, the final sqrt(VE) (mean and standard error over runs), the mean over the curve,
    the projection's sqrt(VE) (the best the features allow), and the mean curve."""
    numbers = {"episodes": [int(e) for e in episodes_axis]}
    for label, (spec, alpha) in bases.items():
        mean, se = mean_and_se(curves[label])
        numbers[label] = {"features": spec, "step_size": alpha, "final_root_ve": rounded(mean[-1]),
                          "final_root_ve_se": rounded(se[-1]), "mean_root_ve_over_curve": rounded(mean.mean()),
                          "projection_root_ve": rounded(float(truth.root_ve(truth.projection(spec)))),
                          "curve": [rounded(v, 5) for v in mean]}
    return numbers


FIG9_5_EPISODES, FIG9_5_RUNS = 5000, 30
FIG9_5_ORDERS = (5, 10, 20)
FIG9_5_STEP_SIZES = {"polynomial": 1e-4, "fourier": 5e-5}
"""The book's step sizes, 'optimized for each case' (section 9.5.2)."""


def fig9_5_bases() -> dict[str, tuple[str, float]]:
    return {f"{kind} order {order}": (f"{kind}:{order}", alpha) for kind, alpha in FIG9_5_STEP_SIZES.items()
            for order in FIG9_5_ORDERS}


def reproduce_fig9_5(out_dir, *, runs: int = FIG9_5_RUNS, episodes: int = FIG9_5_EPISODES,
                     seed: SeedLike = 0) -> Reproduction:
    """Figure 9.5: gradient Monte Carlo with the Fourier cosine basis (``alpha = 5e-5``) against the polynomial
    basis (``alpha = 1e-4``) of orders 5, 10 and 20, on the 1000-state walk with the state scaled to [0, 1];
    ``sqrt(VE)`` (``mu``-weighted) over ``episodes`` episodes averaged over ``runs`` runs."""
    return curves_reproduction("fig9.5", "Figure 9.5: Fourier and polynomial bases on the 1000-state random walk",
                               "Figure 9.5: Fourier against polynomial bases, gradient MC, 1000-state random walk",
                               fig9_5_bases(), fig9_5_claims, out_dir, runs=runs, episodes=episodes, seed=seed)


def curves_reproduction(name: str, title: str, figure_title: str, bases: dict[str, tuple[str, float]],
                        claims_of: Callable[[dict[str, Any]], list[Claim]], out_dir, *, runs: int, episodes: int,
                        seed: SeedLike) -> Reproduction:
    """A figure of gradient MC's learning curves, one per basis (``bases[label] = (spec, alpha)``): the curves of
    :func:`root_ve_curves`, their numbers, the claims ``claims_of(numbers)`` and the figure ``fig9_X.png``."""
    from mcrl.plots._textbook import root_ve_figure

    started = time.perf_counter()
    runs, episodes = check_positive_int(runs, "runs"), check_positive_int(episodes, "episodes")
    out = made_folder(out_dir)
    truth = walk_truth()
    axis, curves = root_ve_curves(truth, bases, episodes, runs, seed)
    numbers = curve_numbers(truth, bases, axis, curves)
    figure = root_ve_figure(axis, {label: c.mean(axis=0) for label, c in curves.items()}, runs, figure_title,
                            out / f"{name.replace('.', '_')}.png")
    return finished(name, title, numbers, claims_of(numbers), (figure,), out,
                    {"runs": runs, "episodes": episodes, "seed": seed,
                     "bases": {label: {"features": spec, "step_size": alpha}
                               for label, (spec, alpha) in bases.items()}}, started)


def fig9_5_claims(numbers: dict[str, Any]) -> list[Claim]:
    """Figure 9.5's claims from the numbers of :func:`curve_numbers`."""
    final = {label: numbers[label]["final_root_ve"] for label in fig9_5_bases()}
    best = {label: numbers[label]["projection_root_ve"] for label in fig9_5_bases()}
    pairs = [(order, f"fourier order {order}", f"polynomial order {order}") for order in FIG9_5_ORDERS]
    return [
        Claim("The Fourier basis learns better than the polynomial basis of the same order",
              "in Figure 9.5 the Fourier curves of orders 5, 10 and 20 end below the polynomial ones",
              "sqrt(VE) after the last episode, Fourier against polynomial: "
              + "; ".join(f"order {o}: {final[f]:.4f} vs {final[p]:.4f}" for o, f, p in pairs),
              all(final[f] < final[p] for _, f, p in pairs)),
        Claim("Polynomials are not recommended for online learning: what holds them back is learning, not what "
              "they can represent",
              "'In general, we do not recommend using polynomials for online learning' (section 9.5.2)",
              "sqrt(VE) of the best fit (projection), polynomial against Fourier: "
              + "; ".join(f"order {o}: {best[p]:.4f} vs {best[f]:.4f}" for o, f, p in pairs)
              + "; gradient MC's polynomial curves end at "
              + ", ".join(f"{final[p] / best[p]:.0f}x" for _, _, p in pairs) + " their best fit's",
              all(best[p] <= best[f] and final[p] > final[f] for _, f, p in pairs)),
    ]


FIG9_10_EPISODES, FIG9_10_RUNS = 5000, 30
FIG9_10_TILINGS, FIG9_10_TILE_WIDTH = 50, 200
FIG9_10_STEP_SIZE = 1e-4
"""The single tiling's step size; the 50 tilings take ``1e-4 / 50``, so 'the initial learning rate in the two
cases was the same' (section 9.5.4)."""


def fig9_10_bases() -> dict[str, tuple[str, float]]:
    tiles = 1000 // FIG9_10_TILE_WIDTH  # tiles:50:5 over [0, 1000): tiles 200 states wide, offset by 4 states
    return {f"tile coding ({FIG9_10_TILINGS} tilings)": (f"tiles:{FIG9_10_TILINGS}:{tiles}",
                                                         FIG9_10_STEP_SIZE / FIG9_10_TILINGS),
            "state aggregation (one tiling)": (f"aggregate:{FIG9_10_TILE_WIDTH}", FIG9_10_STEP_SIZE)}


def reproduce_fig9_10(out_dir, *, runs: int = FIG9_10_RUNS, episodes: int = FIG9_10_EPISODES,
                      seed: SeedLike = 0) -> Reproduction:
    """Figure 9.10: gradient Monte Carlo with 50 tilings of tiles 200 states wide, offset by 4 states
    (``alpha = 1e-4 / 50``), against a single tiling, i.e. state aggregation by 200 (``alpha = 1e-4``), on the
    1000-state walk; ``sqrt(VE)`` over ``episodes`` episodes averaged over ``runs`` runs."""
    return curves_reproduction("fig9.10",
                               "Figure 9.10: tile coding against a single tiling on the 1000-state random walk",
                               "Figure 9.10: 50 tilings against one tiling, gradient MC, 1000-state random walk",
                               fig9_10_bases(), fig9_10_claims, out_dir, runs=runs, episodes=episodes, seed=seed)


def fig9_10_claims(numbers: dict[str, Any]) -> list[Claim]:
    """Figure 9.10's claims from the numbers of :func:`curve_numbers`."""
    tiles, single = (numbers[label] for label in fig9_10_bases())
    floor = single["projection_root_ve"]
    return [
        Claim("Multiple tilings learn faster and reach a lower error than a single tiling",
              "in Figure 9.10 the 50-tiling curve lies below the single tiling's and ends lower",
              f"sqrt(VE) averaged over the curve {tiles['mean_root_ve_over_curve']:.4f} (50 tilings) vs "
              f"{single['mean_root_ve_over_curve']:.4f} (one tiling); after the last episode "
              f"{tiles['final_root_ve']:.4f} vs {single['final_root_ve']:.4f}",
              tiles["mean_root_ve_over_curve"] < single["mean_root_ve_over_curve"]
              and tiles["final_root_ve"] < single["final_root_ve"]),
        Claim("A single tiling is state aggregation, whose error cannot fall below the best its 5 groups allow; the "
              "offset tilings generalise at a finer resolution and pass that floor",
              "the single tiling's curve flattens while the 50 tilings keep improving (sections 9.5.3-9.5.4)",
              f"floor: sqrt(VE) {floor:.4f} (the projection onto 5 groups of 200); one tiling ends at "
              f"{single['final_root_ve']:.4f} ({single['final_root_ve'] / floor - 1:+.0%} above it), 50 tilings at "
              f"{tiles['final_root_ve']:.4f}", tiles["final_root_ve"] < floor),
    ]


# ------------------------------------------------------------------------------------------------------------------
# By name
# ------------------------------------------------------------------------------------------------------------------

REPRODUCERS: dict[str, Callable[..., Reproduction]] = {
    "fig5.1": reproduce_fig5_1, "fig5.2": reproduce_fig5_2, "fig5.3": reproduce_fig5_3,
    "fig5.4": reproduce_fig5_4, "racetrack": reproduce_racetrack, "fig9.1": reproduce_fig9_1,
    "fig9.2": reproduce_fig9_2, "fig9.5": reproduce_fig9_5, "fig9.10": reproduce_fig9_10,
}
WITH_RUNS = ("fig5.3", "fig5.4", "fig9.2", "fig9.5", "fig9.10")


def check_reproduce_options(name: str, runs: int | None, episodes: int | None) -> None:
    """McrlInputError for an unknown ``name`` or options it cannot take, before any reproduction runs (with
    ``"all"``, ``runs`` goes to those of :data:`WITH_RUNS`)."""
    if name != "all" and name not in REPRODUCERS:
        raise McrlInputError(f"unknown reproduction {name!r}; choose one of {', '.join(NAMES)} or all")
    if runs is not None and name not in (*WITH_RUNS, "all"):
        raise McrlInputError(f"--runs applies to {', '.join(WITH_RUNS[:-1])} and {WITH_RUNS[-1]}, not {name}")
    if runs is not None and name in ("fig5.3", "all"):
        check_fig5_3_runs(check_positive_int(runs, "runs"))
    if episodes is not None:
        check_positive_int(episodes, "episodes")


def reproduce(name: str, out_dir, *, runs: int | None = None, episodes: int | None = None,
              seed: SeedLike = 0) -> list[Reproduction]:
    """Run the reproduction ``name`` (one of :data:`NAMES`, or ``"all"``) into ``out_dir``.

    ``runs`` (independent runs) applies to fig5.3 (at least 2), fig5.4, fig9.2 (its right panel), fig9.5 and
    fig9.10 (with one run, their standard errors across runs are NaN, null in the JSON);
    ``episodes`` replaces the episode budget (fig5.1: the larger of its two budgets; fig5.3, fig5.4, fig9.5,
    fig9.10: per run; racetrack: per track and method; fig9.2: TD(0)'s episodes in the left panel, the right panel
    keeps its first 10 episodes).
    """
    check_reproduce_options(name, runs, episodes)
    results = []
    for each in NAMES if name == "all" else (name,):
        options: dict[str, Any] = {"seed": seed}
        if runs is not None and each in WITH_RUNS:
            options["runs"] = runs
        if episodes is not None:
            options["episodes"] = fig5_1_budgets(episodes) if each == "fig5.1" else episodes
        results.append(REPRODUCERS[each](out_dir, **options))
    return results
