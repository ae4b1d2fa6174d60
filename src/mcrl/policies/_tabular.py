"""Tabular stochastic policies: a probability for every action in every state.

Importance sampling needs ``pi(a | s)`` for the actions that were taken, so every policy in mcrl is a table of
probabilities, even a greedy one (a row with a single 1). States the policy says nothing about are marked
undefined; acting in them, or asking their probabilities, is an error rather than a silent default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace

__all__ = ["PROBABILITY_TOLERANCE", "TabularPolicy", "deterministic_policy", "distribution_problem",
           "distribution_rows", "epsilon_greedy_policy", "greedy_policy", "row_text", "uniform_policy"]

PROBABILITY_TOLERANCE = 1e-6
"""How far a row of action probabilities may be from summing to 1."""


def distribution_rows(probs: np.ndarray) -> np.ndarray:
    """bool ``[n]``: which rows of ``probs`` (``[n, k]``) are distributions: finite, in [0, 1], summing to 1 within
    :data:`PROBABILITY_TOLERANCE`."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(probs).all(axis=1) & (probs >= 0).all(axis=1) & (probs <= 1).all(axis=1)
                & (np.abs(probs.sum(axis=1) - 1.0) <= PROBABILITY_TOLERANCE))


def row_text(values: np.ndarray) -> str:
    """``[0.7, 0.7]``: a row of numbers for a message, its first 8 values."""
    return "[" + ", ".join(f"{value:.6g}" for value in values[:8]) + (", ..." if len(values) > 8 else "") + "]"


def distribution_problem(row: np.ndarray) -> str | None:
    """Why ``row`` (float ``[k]``) is not a distribution, None if it is: ``the probabilities [0.7, 0.7] sum to 1.4,
    not 1 (within 1e-06)``, ``... are not finite`` or ``... are not all in [0, 1]``. Every check of action
    probabilities words its message with this, after the row's name and a colon."""
    row = np.asarray(row, dtype=np.float64)
    values = f"the probabilities {row_text(row)}"
    if not np.isfinite(row).all():
        return f"{values} are not finite"
    if not ((row >= 0) & (row <= 1)).all():
        return f"{values} are not all in [0, 1]"
    total = float(row.sum())
    if abs(total - 1.0) > PROBABILITY_TOLERANCE:
        return f"{values} sum to {total:.10g}, not 1 (within {PROBABILITY_TOLERANCE})"
    return None


ROW_SUM_ROUNDING = 1e-12
"""A row of probabilities whose sum is this close to 1 differs from 1 by rounding alone and is not rescaled:
dividing by such a sum is not idempotent (it moved 49 % of an epsilon-greedy policy's entries by an ulp each time a
policy was rebuilt from its own ``probs``, so a saved policy did not load back bit for bit)."""


@dataclass(frozen=True, eq=False)
class TabularPolicy:
    """``probs[s, a] = pi(a | s)`` over a finite state space.

    Attributes:
        probs: float64 ``[n_states, n_actions]``; every defined row is non-negative and sums to 1: within
            :data:`ROW_SUM_ROUNDING` it is kept as given (so a policy saved and loaded is the same bits), beyond
            (up to the 1e-6 a distribution is allowed) it is divided by its sum.
        defined: bool ``[n_states]``; False for states the policy does not cover (their rows are uniform).
        state_space: the observation space the rows are indexed by.
        name: a label for output (``"stick20"``, a file name, ``"greedy"``).
    """

    probs: np.ndarray
    defined: np.ndarray
    state_space: StateSpace
    name: str = "policy"

    def __post_init__(self) -> None:
        probs = np.ascontiguousarray(self.probs, dtype=np.float64)
        defined = np.ascontiguousarray(self.defined, dtype=np.bool_)
        if probs.ndim != 2 or probs.shape[0] != self.state_space.n or probs.shape[1] < 1:
            raise McrlInputError(f"policy {self.name}: probabilities must have shape [{self.state_space.n}, n_actions]")
        if defined.shape != (self.state_space.n,):
            raise McrlInputError(f"policy {self.name}: 'defined' must have one entry per state")
        bad = np.flatnonzero(defined & ~distribution_rows(probs))
        if bad.size:
            s = int(bad[0])
            raise McrlInputError(
                f"policy {self.name}: state {self.state_space.to_json(s)}: {distribution_problem(probs[s])}"
            )
        sums = probs.sum(axis=1)
        rescale = defined & (np.abs(sums - 1.0) > ROW_SUM_ROUNDING)
        probs = np.where(rescale[:, None], probs / np.where(rescale, sums, 1.0)[:, None], probs)
        probs = np.where(defined[:, None], probs, 1.0 / probs.shape[1])
        object.__setattr__(self, "probs", probs)
        object.__setattr__(self, "defined", defined)

    @property
    def n_actions(self) -> int:
        return self.probs.shape[1]

    @property
    def is_deterministic(self) -> bool:
        return bool((self.probs[self.defined].max(axis=1) == 1.0).all())

    def greedy_actions(self) -> np.ndarray:
        """int64 ``[n_states]``: the most probable action of each state (lowest index on ties)."""
        return np.argmax(self.probs, axis=1).astype(np.int64)

    def log_prob(self, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``log pi(a_t | s_t)`` for arrays of flat states and actions (``-inf`` where the probability is 0)."""
        with np.errstate(divide="ignore"):
            return np.log(self.probs[state, action])

    def cumulative(self) -> np.ndarray:
        """float64 ``[n_states, n_actions]``: row-wise cumulative probabilities for inverse-CDF sampling, 1.0 from
        each row's last action of positive probability on (a sum rounded to 0.9999999999999999 before a trailing
        action of probability 0 let ``u`` near 1 draw it)."""
        cum = np.cumsum(self.probs, axis=1)
        last_positive = self.probs.shape[1] - 1 - np.argmax(self.probs[:, ::-1] > 0.0, axis=1)
        cum[np.arange(self.probs.shape[1])[None, :] >= last_positive[:, None]] = 1.0
        return cum

    def require_defined(self, states: np.ndarray, where: str = "") -> None:
        """Raise McrlInputError naming the first state in ``states`` this policy does not define."""
        undefined = np.flatnonzero(~self.defined[np.asarray(states, dtype=np.int64)])
        if undefined.size:
            s = int(np.asarray(states)[undefined[0]])
            raise McrlInputError(f"policy {self.name} does not define state {self.state_space.to_json(s)}{where}")


def uniform_policy(state_space: StateSpace, n_actions: int) -> TabularPolicy:
    """``pi(a | s) = 1 / n_actions`` everywhere.

    Args:
        state_space: the :class:`~mcrl.StateSpace` of the policy.
        n_actions: the number of actions, an integer >= 1.
    """
    from mcrl._core.checks import check_positive_int

    n_actions = check_positive_int(n_actions, "n_actions")
    n = state_space.n
    return TabularPolicy(np.full((n, n_actions), 1.0 / n_actions), np.ones(n, bool), state_space, "uniform")


def deterministic_policy(state_space: StateSpace, actions: np.ndarray, n_actions: int, name: str = "deterministic",
                         defined: np.ndarray | None = None) -> TabularPolicy:
    """The policy that takes ``actions[s]`` in state ``s`` with probability 1.

    Args:
        state_space: the :class:`~mcrl.StateSpace` of the policy.
        actions: integer ``[state_space.n]``, each in ``[0, n_actions - 1]``; McrlInputError otherwise.
        n_actions: the number of actions, an integer >= 1.
        name: the policy's name (also in messages).
        defined: bool ``[state_space.n]``, True for the states the policy covers, or None for all of them.
    """
    from mcrl._core.checks import check_positive_int

    n_actions = check_positive_int(n_actions, "n_actions")
    actions = np.asarray(actions)
    if actions.shape != (state_space.n,) or not np.issubdtype(actions.dtype, np.integer) \
            or ((actions < 0) | (actions >= n_actions)).any():
        raise McrlInputError(f"policy {name}: actions must be {state_space.n} integers in [0, {n_actions - 1}], one "
                             "per state")
    actions = actions.astype(np.int64)
    probs = np.zeros((state_space.n, n_actions))
    probs[np.arange(state_space.n), actions] = 1.0
    defined = np.ones(state_space.n, bool) if defined is None else defined
    return TabularPolicy(probs, defined, state_space, name)


def greedy_policy(q: np.ndarray, state_space: StateSpace, name: str = "greedy") -> TabularPolicy:
    """The greedy policy of an action-value table ``q[s, a]``: in each state the best action with a value (NaN:
    never tried, or a state the solver did not reach), ties and states without any value going to the lowest
    action; McrlInputError for a table with no value at all.

    Args:
        q: float ``[state_space.n, n_actions]`` with ``n_actions >= 1``, NaN where there is no value; McrlInputError
            for another shape.
        state_space: the :class:`~mcrl.StateSpace` of ``q``'s rows.
        name: the policy's name (also in messages).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] != state_space.n or q.shape[1] < 1:
        raise McrlInputError(f"policy {name}: q must have shape [{state_space.n}, n_actions], got {q.shape}")
    valued = ~np.isnan(q)
    if not valued.any():
        raise McrlInputError(f"policy {name}: q holds no value (every entry is NaN)")
    return deterministic_policy(state_space, np.argmax(np.where(valued, q, -np.inf), axis=1), q.shape[1], name)


def epsilon_greedy_policy(q: np.ndarray, epsilon: float, state_space: StateSpace, name: str = "epsilon-greedy"
                          ) -> TabularPolicy:
    """``pi(a | s) = epsilon / |A| + (1 - epsilon) [a = argmax_b q(s, b)]`` (Sutton & Barto eq. 5.2's soft policy).

    Args:
        q: float ``[state_space.n, n_actions]``, NaN where there is no value; checked as for :func:`greedy_policy`.
        epsilon: the exploration probability, in ``[0, 1]``; McrlInputError otherwise.
        state_space: the :class:`~mcrl.StateSpace` of ``q``'s rows.
        name: the policy's name (also in messages).
    """
    if isinstance(epsilon, bool) or not isinstance(epsilon, int | float | np.integer | np.floating) \
            or not 0.0 <= epsilon <= 1.0:
        raise McrlInputError(f"epsilon must be in [0, 1], got {epsilon!r}")
    greedy = greedy_policy(q, state_space, name)  # q's checks, and the argmax of the actions tried
    n_actions = greedy.n_actions
    return TabularPolicy(epsilon / n_actions + (1.0 - epsilon) * greedy.probs, np.ones(state_space.n, bool),
                         state_space, name)
