"""Exact values of finite MDPs by dynamic programming: the ground truth Monte Carlo estimates are checked against.

Everything here works on a :class:`~mcrl.envs.TabularMDP` with sparse matrices (Sutton & Barto ch. 3-4):

* :func:`evaluate_policy` solves the Bellman expectation equations ``(I - gamma P_pi) v = r_pi`` (eq. 4.4) of a
  policy over observations, and gives ``q = r + gamma P v`` (eq. 3.13 written as a matrix product);
* :func:`expected_visits` solves the transposed system ``(I - gamma P_pi)^T eta = mu`` for the expected number of
  visits of each state per episode (the ``eta`` of Sutton & Barto eq. 9.2);
* :func:`solve_optimal` runs policy iteration (section 4.3) for ``v*``, ``q*`` and a greedy optimal policy.

With ``gamma = 1`` (the textbook's episodic default) values exist only where the policy ends the episode with
probability 1 ("proper" policies, Bertsekas & Tsitsiklis 1996 ch. 2). Shapes: ``S`` model states, ``A`` actions,
``O`` observations. See docs/exact.md for the equations, the ``gamma = 1`` caveat and observation aliasing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from mcrl._core.checks import check_gamma, check_positive_int
from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.envs._tabular import TabularMDP
from mcrl.policies._tabular import TabularPolicy, distribution_problem, distribution_rows

OPTIMAL_ACTION_TOLERANCE = 1e-9
"""An action is optimal when its ``q*`` is within this of the best action's (absolute)."""

MAX_POLICY_ITERATIONS = 1000
"""Policy iteration stops after at most this many improvements (it needs far fewer on any textbook task)."""


@dataclass(frozen=True, eq=False)
class ExactSolution:
    """Exact values of one policy (or of the optimal policy) of a :class:`~mcrl.envs.TabularMDP`.

    Attributes:
        v_model: float64 ``[S]``, ``v(s)`` of every model state; NaN where it is undefined (with ``gamma = 1``,
            states from which the policy may never end the episode; for :func:`solve_optimal`, also states that
            no policy reaches from the start distribution or exploring starts).
        q_model: float64 ``[S, A]``, ``q(s, a) = r(s, a) + gamma sum_s' p(s' | s, a) v(s')``; NaN where an
            outcome of ``(s, a)`` leads to a state whose value is undefined.
        v: float64 ``[O]``, ``v`` on observations: the average of ``v_model`` over the model states sharing an
            observation, weighted by ``visits_model``; where those visits are all zero, the plain average of the
            finite values of its model states; NaN if there are none.
        q: float64 ``[O, A]``, ``q_model`` averaged over observations the same way.
        policy: float64 ``[O, A]``, the policy's action probabilities on observations.
        start_value: the expected return from the start distribution, ``sum_s mu(s) v(s)``.
        gamma: the discount factor.
        visits_model: float64 ``[S]``, the expected number of visits of each model state per episode from the
            start distribution (undiscounted when the policy ends every episode from there, else discounted by
            ``gamma``; see :func:`expected_visits`).
        optimal_actions: bool ``[O, A]`` from :func:`solve_optimal`: the actions whose ``q*`` is within
            ``OPTIMAL_ACTION_TOLERANCE`` of the best one in every reachable model state of the observation
            (all False for observations no policy reaches); None for :func:`evaluate_policy`.
    """

    v_model: np.ndarray
    q_model: np.ndarray
    v: np.ndarray
    q: np.ndarray
    policy: np.ndarray
    start_value: float
    gamma: float
    visits_model: np.ndarray
    optimal_actions: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class PairDynamics:
    """The model per state-action pair, pairs indexed ``s * A + a``.

    Attributes:
        reward: float64 ``[S * A]``, the expected immediate reward ``r(s, a) = sum p r``.
        transition: csr ``[S * A, S]``, ``p(s' | s, a)`` summed over the outcomes that do not end the episode.
        end: float64 ``[S * A]``, the probability that the episode ends on this step.
    """

    n_states: int
    n_actions: int
    reward: np.ndarray
    transition: sp.csr_matrix
    end: np.ndarray


@dataclass(frozen=True, eq=False)
class MarkovChain:
    """The state-to-state chain of a fixed policy: ``P_pi`` (csr ``[S, S]``), ``r_pi`` and ``end_pi`` (``[S]``)."""

    transition: sp.csr_matrix
    reward: np.ndarray
    end: np.ndarray


def pair_dynamics(model: TabularMDP) -> PairDynamics:
    """The expected reward, non-terminal transition matrix and end probability of every pair."""
    n_pairs = model.n_states * model.n_actions
    pair = np.repeat(np.arange(n_pairs), np.diff(model.offsets))
    live = (model.prob > 0) & ~model.terminated
    transition = sp.csr_matrix(
        (model.prob[live], (pair[live], model.next_state[live])), shape=(n_pairs, model.n_states)
    )
    reward = np.bincount(pair, weights=model.prob * model.reward, minlength=n_pairs)
    end = np.bincount(pair, weights=model.prob * model.terminated, minlength=n_pairs)
    return PairDynamics(model.n_states, model.n_actions, reward, transition, end)


def action_mixer(weights: np.ndarray) -> sp.csr_matrix:
    """csr ``[S, S * A]`` with ``M[s, s * A + a] = weights[s, a]``, so ``M @ pair_quantity`` averages over actions."""
    n_states, n_actions = weights.shape
    flat = weights.ravel()
    pairs = np.flatnonzero(flat)
    return sp.csr_matrix((flat[pairs], (pairs // n_actions, pairs)), shape=(n_states, n_states * n_actions))


def policy_chain(dynamics: PairDynamics, pi_model: np.ndarray) -> MarkovChain:
    """``P_pi = sum_a pi(a|s) p(.|s,a)``, ``r_pi`` and ``end_pi`` of a policy over model states ``[S, A]``."""
    mixer = action_mixer(pi_model)
    return MarkovChain((mixer @ dynamics.transition).tocsr(), mixer @ dynamics.reward, mixer @ dynamics.end)


def edge_pattern(matrix: sp.spmatrix) -> sp.csr_matrix:
    """The 0/1 csr matrix of the positive entries of ``matrix`` (its graph)."""
    pattern = sp.csr_matrix(matrix, copy=True)
    pattern.sum_duplicates()
    pattern.data = (pattern.data > 0).astype(np.float64)
    pattern.eliminate_zeros()
    return pattern


def with_hub(adjacency: sp.csr_matrix, hub_edges: np.ndarray) -> sp.csr_matrix:
    """The graph plus one extra node (index ``S``) with an edge to each state where ``hub_edges`` is True."""
    n = adjacency.shape[0]
    targets = np.flatnonzero(hub_edges)
    hub = sp.csr_matrix((np.ones(targets.size), (np.zeros(targets.size, np.int64), targets)), shape=(1, n + 1))
    return sp.vstack([sp.hstack([adjacency, sp.csr_matrix((n, 1))]), hub]).tocsr()


def reachable(adjacency: sp.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """bool ``[S]``: the states reachable in zero or more steps from a source along the edges ``s -> s'``."""
    n = adjacency.shape[0]
    order = csgraph.breadth_first_order(with_hub(adjacency, sources), n, directed=True, return_predecessors=False)
    seen = np.zeros(n + 1, bool)
    seen[order] = True
    return seen[:n]


def surely_ending(chain: MarkovChain) -> np.ndarray:
    """bool ``[S]``: the states from which the chain ends the episode with probability 1.

    In a finite chain these are the states from which every reachable state can still reach an ending step: the
    complement of the states that can reach a state from which the end is unreachable.
    """
    backward = edge_pattern(chain.transition).T.tocsr()
    can_end = reachable(backward, chain.end > 0)
    return ~reachable(backward, ~can_end)


def start_states(model: TabularMDP) -> np.ndarray:
    """bool ``[S]``: the states episodes start in (positive start probability, or an exploring-starts state)."""
    starts = model.initial_probs > 0
    starts[model.es_states] = True
    return starts


def checked_policy(model: TabularMDP, probs) -> tuple[np.ndarray, StateSpace | None]:
    """The policy's ``[O, A]`` probabilities (rows renormalised) and its state space if it is a TabularPolicy."""
    state_space = probs.state_space if isinstance(probs, TabularPolicy) else None
    table = np.asarray(probs.probs if isinstance(probs, TabularPolicy) else probs, dtype=np.float64)
    if table.shape != (model.n_observations, model.n_actions):
        raise McrlInputError(
            f"policy probabilities have shape {table.shape}, expected [{model.n_observations}, {model.n_actions}]"
            " (observations x actions)"
        )
    bad = np.flatnonzero(~distribution_rows(table))
    if bad.size:
        o = int(bad[0])
        raise McrlInputError(f"policy row of observation {o}: {distribution_problem(table[o])}")
    return table / table.sum(axis=1)[:, None], state_space


def describe_state(model: TabularMDP, s: int, state_space: StateSpace | None = None) -> str:
    """``"state 7"`` or, when model states are finer than observations, ``"model state 7 (observation 3)"``."""
    o = int(model.observation_index[s])
    shown = state_space.to_json(o) if state_space is not None else o
    if model.n_states == model.n_observations and np.array_equal(model.observation_index, np.arange(model.n_states)):
        return f"state {shown}"
    return f"model state {s} (observation {shown})"


def require_proper(model: TabularMDP, chain: MarkovChain, ending: np.ndarray, sources: np.ndarray,
                   state_space: StateSpace | None, where: str) -> None:
    """Raise McrlInputError naming a source state from which the policy may never end the episode.

    Checking the sources suffices: a source that can reach a state which may never end may itself never end.
    """
    bad = np.flatnonzero(sources & ~ending)
    if not bad.size:
        return
    s = int(bad[0])
    pattern = edge_pattern(chain.transition)
    can_end = reachable(pattern.T.tocsr(), chain.end > 0)
    order = csgraph.breadth_first_order(pattern, s, directed=True, return_predecessors=False)
    stuck = int(order[np.flatnonzero(~can_end[order])[0]])
    trap = "it never ends"
    if stuck != s:
        trap = f"it can reach {describe_state(model, stuck, state_space)}, which never ends"
    raise McrlInputError(
        f"with gamma = 1 the policy must end every episode, but from {describe_state(model, s, state_space)}"
        f" ({where}) {trap}; use gamma < 1 or a policy that ends episodes"
    )


@dataclass(frozen=True, eq=False)
class ChainSystem:
    """``I - gamma P_pi`` on a set of states closed under the chain's successors, factorised once by sparse LU
    (values solve it, visits solve its transpose).

    Attributes:
        states: int64 indices of the states in the system.
        lu: the SuperLU factorisation, or None if the matrix is exactly singular or empty.
    """

    states: np.ndarray
    lu: object | None


def chain_system(chain: MarkovChain, gamma: float, states: np.ndarray) -> ChainSystem:
    """The factorised ``I - gamma P_pi`` restricted to the states where ``states`` (bool ``[S]``) is True."""
    idx = np.flatnonzero(states)
    if not idx.size:
        return ChainSystem(idx, None)
    matrix = sp.identity(idx.size, format="csc") - gamma * chain.transition[idx][:, idx]
    try:
        return ChainSystem(idx, splu(sp.csc_matrix(matrix)))
    except RuntimeError:  # SuperLU: "Factor is exactly singular"
        return ChainSystem(idx, None)


def solved(model: TabularMDP, system: ChainSystem, rhs: np.ndarray, transpose: bool, fill: float) -> np.ndarray:
    """float64 ``[S]``: the solution on the system's states (``fill`` elsewhere); McrlInputError if singular."""
    out = np.full(model.n_states, fill)
    if not system.states.size:
        return out
    if system.lu is not None:
        out[system.states] = system.lu.solve(np.ascontiguousarray(rhs[system.states]), trans="T" if transpose else "N")
    bad = system.states[~np.isfinite(out[system.states])] if system.lu is not None else system.states
    if bad.size:
        raise McrlInputError(
            f"the Bellman equations are singular at {describe_state(model, int(bad[0]))}: the policy (nearly) never"
            " ends the episode there; use gamma < 1"
        )
    return out


def chain_values(model: TabularMDP, chain: MarkovChain, system: ChainSystem) -> np.ndarray:
    """float64 ``[S]``: ``v`` solving ``(I - gamma P_pi) v = r_pi`` on the system's states, NaN elsewhere
    (Sutton & Barto eq. 4.4)."""
    return solved(model, system, chain.reward, transpose=False, fill=np.nan)


def chain_visits(model: TabularMDP, system: ChainSystem) -> np.ndarray:
    """float64 ``[S]``: ``eta`` solving ``(I - gamma P_pi)^T eta = mu`` on the system's states, 0 elsewhere.

    ``eta(s) = sum_t gamma^t Pr(S_t = s)``, the (discounted) expected number of visits per episode.
    """
    return solved(model, system, model.initial_probs, transpose=True, fill=0.0)


def action_values(dynamics: PairDynamics, v_model: np.ndarray, gamma: float) -> np.ndarray:
    """float64 ``[S, A]``: ``q(s, a) = r(s, a) + gamma sum_s' p(s' | s, a) v(s')`` (terminal outcomes add reward
    only); NaN where an outcome leads to a state of undefined value."""
    q = dynamics.reward + gamma * (dynamics.transition @ np.nan_to_num(v_model, nan=0.0))
    touches_undefined = dynamics.transition @ np.isnan(v_model).astype(np.float64) > 0
    q[touches_undefined] = np.nan
    return q.reshape(dynamics.n_states, dynamics.n_actions)


def weighting_visits(model: TabularMDP, chain: MarkovChain, gamma: float, ending: np.ndarray,
                     system: ChainSystem) -> np.ndarray:
    """The visits that weight model states sharing an observation: undiscounted when the policy ends every
    episode from the start distribution (what every-visit MC averages over), else discounted by ``gamma < 1``.

    ``system`` is the chain's factorised ``I - gamma P_pi`` (on ``ending`` if ``gamma = 1``, else on all states),
    reused when it is the one needed.
    """
    started = reachable(edge_pattern(chain.transition), model.initial_probs > 0)
    if (ending | ~started).all() and gamma < 1.0:
        system = chain_system(chain, 1.0, ending)
    return chain_visits(model, system)


def observation_average(model: TabularMDP, values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``values`` (``[S]`` or ``[S, A]``) averaged onto observations (``[O]`` or ``[O, A]``).

    ``x(o) = sum_{s in o} w(s) x(s) / sum_{s in o} w(s)`` where the weights are positive; where they are all
    zero, the plain mean of the finite values of the observation's model states; NaN if there are none.
    """
    columns = values.reshape(model.n_states, -1)
    obs, n_obs = model.observation_index, model.n_observations
    weighted = weights > 0
    total = np.bincount(obs[weighted], weights=weights[weighted], minlength=n_obs)
    out = np.full((n_obs, columns.shape[1]), np.nan)
    for a in range(columns.shape[1]):
        x = columns[:, a]
        finite = np.isfinite(x)
        weighted_sum = np.bincount(obs[weighted], weights=weights[weighted] * x[weighted], minlength=n_obs)
        plain_sum = np.bincount(obs[finite], weights=x[finite], minlength=n_obs)
        plain_count = np.bincount(obs[finite], minlength=n_obs)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, a] = np.where(total > 0, weighted_sum / total, plain_sum / plain_count)
    return out.reshape((n_obs,) + values.shape[1:])


def evaluate_policy(model: TabularMDP, probs, gamma: float = 1.0, *,
                    exploring_starts: bool = True) -> ExactSolution:
    """Exact ``v_pi`` and ``q_pi`` of a policy over observations (Sutton & Barto eq. 4.4, solved directly).

    Args:
        model: the MDP.
        probs: float ``[O, A]`` action probabilities per observation, or a :class:`~mcrl.TabularPolicy`; model
            state ``s`` acts with ``probs[observation_index[s]]``.
        gamma: discount factor in ``[0, 1]``.
        exploring_starts: whether episodes may also start in the exploring-starts states (as Monte Carlo ES's
            do), or only from the start distribution (on- and off-policy control, a policy's start value).

    With ``gamma = 1`` the policy must end the episode with probability 1 from every state reachable under it
    from the start distribution (or an exploring-starts state); otherwise McrlInputError names such a state.
    Unreachable states from which it never ends get NaN values.
    """
    gamma = check_gamma(gamma)
    pi_obs, state_space = checked_policy(model, probs)
    pi_model = pi_obs[model.observation_index]
    dynamics = pair_dynamics(model)
    chain = policy_chain(dynamics, pi_model)
    starts = start_states(model) if exploring_starts else model.initial_probs > 0
    if isinstance(probs, TabularPolicy):
        relevant = reachable(edge_pattern(chain.transition), starts)
        probs.require_defined(np.unique(model.observation_index[relevant]), " (reachable under it)")
    ending = surely_ending(chain)
    if gamma == 1.0:
        require_proper(model, chain, ending, starts, state_space,
                       "a start or exploring-starts state" if exploring_starts else "a start state")
    system = chain_system(chain, gamma, ending if gamma == 1.0 else np.ones(model.n_states, bool))
    v_model = chain_values(model, chain, system)
    q_model = action_values(dynamics, v_model, gamma)
    visits = weighting_visits(model, chain, gamma, ending, system)
    return solution(model, v_model, q_model, pi_obs, gamma, visits)


def time_limited_start_values(model: TabularMDP, probs, horizon: int, gamma: float = 1.0) -> tuple[float, float]:
    """``(best, policy's)``: start values when every episode is cut after ``horizon`` steps (Gymnasium's
    TimeLimit), by ``horizon`` steps of backward induction: ``v_k = max_a [r + gamma P v_{k-1}]``, ``v_0 = 0``, for
    the best (a policy that may depend on the step: no stationary policy does better), and ``v_k = r_pi + gamma
    P_pi v_{k-1}`` for ``probs`` (as :func:`evaluate_policy` takes it). Without the limit a slow policy that
    never fails is as good as a fast one when ``gamma = 1``; within it, it is cut first (FrozenLake8x8: 1.0
    against 0.913 for the best within 200 steps)."""
    gamma = check_gamma(gamma)
    horizon = check_positive_int(horizon, "horizon")
    pi_obs, _ = checked_policy(model, probs)
    dynamics = pair_dynamics(model)
    chain = policy_chain(dynamics, pi_obs[model.observation_index])
    best, policy = np.zeros(model.n_states), np.zeros(model.n_states)
    for _ in range(horizon):
        best = (dynamics.reward + gamma * (dynamics.transition @ best)).reshape(model.n_states, -1).max(axis=1)
        policy = chain.reward + gamma * (chain.transition @ policy)
    started = model.initial_probs > 0
    weights = model.initial_probs[started]
    return float(weights @ best[started]), float(weights @ policy[started])


def expected_visits(model: TabularMDP, probs, gamma: float = 1.0) -> np.ndarray:
    """float64 ``[S]``: ``eta(s) = sum_t gamma^t Pr(S_t = s)``, expected visits per episode from the start
    distribution, solving ``eta = mu + gamma P_pi^T eta`` (Sutton & Barto eq. 9.2 with discounting).

    With ``gamma = 1`` the policy must end every episode started from the start distribution (McrlInputError
    names a state otherwise); states it never reaches get 0.

    Args:
        model: the MDP.
        probs: float ``[O, A]`` action probabilities per observation, or a :class:`~mcrl.TabularPolicy`, as for
            :func:`evaluate_policy`; McrlInputError for another shape or rows that are not distributions.
        gamma: discount factor in ``[0, 1]``.
    """
    gamma = check_gamma(gamma)
    pi_obs, state_space = checked_policy(model, probs)
    chain = policy_chain(pair_dynamics(model), pi_obs[model.observation_index])
    if gamma < 1.0:
        return chain_visits(model, chain_system(chain, gamma, np.ones(model.n_states, bool)))
    ending = surely_ending(chain)
    require_proper(model, chain, ending, model.initial_probs > 0, state_space, "a start state")
    return chain_visits(model, chain_system(chain, 1.0, ending))


def solution(model: TabularMDP, v_model: np.ndarray, q_model: np.ndarray, pi_obs: np.ndarray, gamma: float,
             visits: np.ndarray, optimal_actions: np.ndarray | None = None) -> ExactSolution:
    """Assemble an :class:`ExactSolution`, averaging onto observations with ``visits`` as weights."""
    started = model.initial_probs > 0
    start_value = float(model.initial_probs[started] @ v_model[started])
    return ExactSolution(v_model, q_model, observation_average(model, v_model, visits),
                         observation_average(model, q_model, visits), pi_obs, start_value, gamma, visits,
                         optimal_actions)


def steps_to_end(model: TabularMDP, dynamics: PairDynamics, allowed: np.ndarray) -> np.ndarray:
    """float64 ``[S]``: the fewest steps in which the episode can end using only ``allowed`` pairs (bool
    ``[S, A]``), ``inf`` if it cannot (breadth-first search backwards from the end)."""
    mixer = action_mixer(allowed.astype(np.float64))
    forward = edge_pattern(mixer @ edge_pattern(dynamics.transition))
    ends_now = mixer @ (dynamics.end > 0).astype(np.float64) > 0
    graph = with_hub(forward.T.tocsr(), ends_now)
    n = model.n_states
    return csgraph.shortest_path(graph, directed=True, unweighted=True, indices=n)[:n]


def progress_actions(model: TabularMDP, distance: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """int64 ``[S]``: the lowest allowed action that may end the episode or move closer to its end
    (``distance`` from :func:`steps_to_end`); 0 where there is none. Such a policy ends every episode from
    every state of finite distance: each step has a chance of getting one step closer."""
    live = (model.prob > 0) & ~model.terminated
    next_distance = np.full(len(model.prob), np.inf)
    next_distance[live] = distance[model.next_state[live]]
    next_distance[(model.prob > 0) & model.terminated] = 0.0
    nearest = np.minimum.reduceat(next_distance, model.offsets[:-1]).reshape(model.n_states, model.n_actions)
    progress = allowed & (nearest < distance[:, None])
    return np.argmax(progress, axis=1).astype(np.int64)


def deterministic_chain(dynamics: PairDynamics, actions: np.ndarray) -> MarkovChain:
    """The chain of the policy that takes ``actions[s]`` (int ``[S]``) in model state ``s``."""
    pairs = np.arange(dynamics.n_states) * dynamics.n_actions + actions
    return MarkovChain(dynamics.transition[pairs], dynamics.reward[pairs], dynamics.end[pairs])


def policy_iteration(model: TabularMDP, dynamics: PairDynamics, actions: np.ndarray, gamma: float, tol: float,
                     relevant: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(v*, q*, actions*)`` on the ``relevant`` states (closed under every action's successors) by policy
    iteration from a deterministic policy that ends every episode (Sutton & Barto section 4.3).

    A state's action changes only when another action is better by more than ``tol * max(1, |q|)``. With
    ``gamma = 1`` this never picks a policy that fails to end an episode unless returns are unbounded (a cycle
    of positive mean reward that can be repeated forever), which raises McrlInputError.
    """
    for _ in range(MAX_POLICY_ITERATIONS):
        chain = deterministic_chain(dynamics, actions)
        if gamma == 1.0:
            bad = np.flatnonzero(relevant & ~surely_ending(chain))
            if bad.size:
                raise McrlInputError(
                    f"with gamma = 1 returns are unbounded: from {describe_state(model, int(bad[0]))} a cycle of"
                    " positive reward can be repeated forever; use gamma < 1"
                )
        v = chain_values(model, chain, chain_system(chain, gamma, relevant))
        q = action_values(dynamics, v, gamma)
        rows = np.flatnonzero(relevant)
        current = q[rows, actions[rows]]
        better = q[rows].max(axis=1) > current + tol * np.maximum(1.0, np.abs(current))
        if not better.any():
            return v, q, actions
        actions = actions.copy()
        actions[rows[better]] = np.argmax(q[rows[better]], axis=1)
    raise RuntimeError(f"policy iteration did not converge in {MAX_POLICY_ITERATIONS} improvements")


def shared_optimal_actions(model: TabularMDP, optimal_model: np.ndarray, relevant: np.ndarray) -> np.ndarray:
    """bool ``[O, A]``: the actions optimal in every relevant model state of each observation (all False for
    observations without one). Raises McrlInputError if aliased model states have no optimal action in common."""
    obs = model.observation_index[relevant]
    not_optimal = np.zeros((model.n_observations, model.n_actions), np.int64)
    np.add.at(not_optimal, obs, (~optimal_model[relevant]).astype(np.int64))
    has_state = np.bincount(obs, minlength=model.n_observations) > 0
    shared = (not_optimal == 0) & has_state[:, None]
    conflict = np.flatnonzero(has_state & ~shared.any(axis=1))
    if conflict.size:
        o = int(conflict[0])
        states = np.flatnonzero(relevant & (model.observation_index == o))[:4].tolist()
        raise McrlInputError(
            f"observation {o} is shared by model states {states} that have no optimal action in common: the best"
            " policy over observations is a partially observable problem dynamic programming does not solve"
        )
    return shared


def proper_greedy_actions(model: TabularMDP, dynamics: PairDynamics, optimal_obs: np.ndarray,
                          relevant: np.ndarray, gamma: float) -> np.ndarray:
    """int64 ``[O]``: the lowest optimal action per observation, changed where needed so that (with ``gamma = 1``)
    the policy ends every episode.

    With ``gamma = 1`` ties can hide zero-reward loops (bumping into a wall when every action is worth the same):
    where the lowest optimal actions never end the episode, the lowest optimal action that gets closer to the end
    is taken instead. Each such state keeps a chance of progress, and the others keep a policy that ends, so the
    result ends every episode and, taking only optimal actions, has value ``v*``.
    """
    actions = np.argmax(optimal_obs, axis=1).astype(np.int64)
    if gamma < 1.0:
        return actions
    looping = relevant & ~surely_ending(deterministic_chain(dynamics, actions[model.observation_index]))
    if not looping.any():
        return actions
    allowed = optimal_obs[model.observation_index] & relevant[:, None]
    progress = progress_actions(model, steps_to_end(model, dynamics, allowed), allowed)
    looping_obs, first = np.unique(model.observation_index[looping], return_index=True)
    actions[looping_obs] = progress[np.flatnonzero(looping)[first]]
    still = np.flatnonzero(relevant & ~surely_ending(deterministic_chain(dynamics, actions[model.observation_index])))
    if still.size:
        raise McrlInputError(
            f"no optimal policy over observations ends every episode from {describe_state(model, int(still[0]))}:"
            " aliased model states need different actions; use gamma < 1"
        )
    return actions


def solve_optimal(model: TabularMDP, gamma: float = 1.0, tol: float = 1e-12) -> ExactSolution:
    """Optimal ``v*``, ``q*`` and a greedy optimal policy by policy iteration (Sutton & Barto section 4.3).

    Only model states some policy reaches from the start distribution or an exploring-starts state are solved
    (the rest are NaN). With ``gamma = 1``, iteration starts from a policy that ends every episode (the lowest
    action that gets closer to the end) and only strict improvements are taken, so every policy it visits ends
    every episode; McrlInputError if some reachable state can never end, or if returns are unbounded.

    The returned policy takes, in each observation, the lowest action in ``optimal_actions`` (actions within
    ``OPTIMAL_ACTION_TOLERANCE`` of the best in every reachable model state of the observation), except where,
    with ``gamma = 1``, that would loop forever (see :func:`proper_greedy_actions`). With aliased observations,
    ``v*`` and ``q*`` are the optimum of the fully observed MDP; McrlInputError if no single action is optimal for
    all model states of an observation.

    Args:
        model: the MDP.
        gamma: discount factor in ``[0, 1]``.
        tol: a state's action changes only for an action better by more than ``tol * max(1, |q|)``; a finite number
            >= 0 (McrlInputError otherwise).
    """
    gamma = check_gamma(gamma)
    if not np.isfinite(tol) or tol < 0:
        raise McrlInputError(f"tol must be a non-negative number, got {tol}")
    dynamics = pair_dynamics(model)
    relevant = model.reachable(start_states(model))
    actions = np.zeros(model.n_states, np.int64)
    if gamma == 1.0:
        allowed = np.ones((model.n_states, model.n_actions), bool)
        distance = steps_to_end(model, dynamics, allowed)
        doomed = np.flatnonzero(relevant & np.isinf(distance))
        if doomed.size:
            raise McrlInputError(
                "with gamma = 1 episodes must end, but no policy ends them from"
                f" {describe_state(model, int(doomed[0]))}; use gamma < 1"
            )
        actions = progress_actions(model, distance, allowed)
    v_star, q_star, actions = policy_iteration(model, dynamics, actions, gamma, tol, relevant)
    optimal_model = q_star >= q_star.max(axis=1, keepdims=True) - OPTIMAL_ACTION_TOLERANCE
    optimal_model[np.arange(model.n_states), actions] = True
    optimal_model &= relevant[:, None]
    optimal_obs = shared_optimal_actions(model, optimal_model, relevant)
    greedy = proper_greedy_actions(model, dynamics, optimal_obs, relevant, gamma)
    pi_obs = np.zeros((model.n_observations, model.n_actions))
    pi_obs[np.arange(model.n_observations), greedy] = 1.0
    chain = deterministic_chain(dynamics, greedy[model.observation_index])
    ending = surely_ending(chain)
    visits = weighting_visits(model, chain, gamma, ending,
                              chain_system(chain, gamma, ending if gamma == 1.0 else np.ones(model.n_states, bool)))
    return solution(model, v_star, q_star, pi_obs, gamma, visits, optimal_obs)
