"""The episode batch: every estimator in mcrl reads episodes in this one columnar form.

Episodes are stored back to back. ``offsets`` has one entry per episode plus one; episode ``i`` is the steps
``offsets[i]:offsets[i + 1]``. Step ``t`` of an episode holds the state ``S_t`` it was in, the action ``A_t`` taken,
the reward ``R_{t+1}`` that followed, the behaviour policy's log-probability ``log b(A_t | S_t)``, and whether the
episode ended there by reaching a terminal state (``terminated``) or by being cut off (``truncated``, e.g. at the
step limit). Both flags are False on every step but the last.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace


def checked_offsets(offsets, n_steps: int) -> np.ndarray:
    """int64 ``offsets``: episode ``i`` is rows ``offsets[i]:offsets[i+1]``; McrlInputError unless they run from 0
    to ``n_steps`` without decreasing."""
    offsets = np.ascontiguousarray(offsets, np.int64)
    if offsets.ndim != 1 or len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != n_steps \
            or (np.diff(offsets) < 0).any():
        raise McrlInputError(f"offsets must run from 0 to the {n_steps} steps without decreasing, got "
                             f"{offsets[:4].tolist()}{' ...' if len(offsets) > 4 else ''}")
    return offsets

@dataclass(frozen=True, eq=False)
class EpisodeBatch:
    """A batch of variable-length episodes over a finite state space.

    Attributes:
        offsets: int64 ``[n_episodes + 1]``, starting at 0 and non-decreasing; each episode has >= 1 step.
        state: int64 ``[n_steps]`` flat state index (see :class:`~mcrl.StateSpace`).
        action: int64 ``[n_steps]`` in ``[0, n_actions)``.
        reward: float64 ``[n_steps]``, the reward after each action.
        terminated: bool ``[n_steps]``.
        truncated: bool ``[n_steps]``.
        behavior_logp: float64 ``[n_steps]``, ``log b(A_t | S_t)`` (``<= 0``; NaN where unknown).
        state_space: how flat state indices map to observations.
        n_actions: the number of actions.
        episode_id: int64 ``[n_episodes]``, the id of each episode (``0..n-1`` unless loaded from a log).
    """

    offsets: np.ndarray
    state: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    behavior_logp: np.ndarray
    state_space: StateSpace
    n_actions: int
    episode_id: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        coerce = {
            "offsets": np.int64, "state": np.int64, "action": np.int64, "reward": np.float64,
            "terminated": np.bool_, "truncated": np.bool_, "behavior_logp": np.float64,
        }
        for name, dtype in coerce.items():
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        if self.episode_id is None:
            object.__setattr__(self, "episode_id", np.arange(len(self.offsets) - 1, dtype=np.int64))
        else:
            object.__setattr__(self, "episode_id", np.ascontiguousarray(self.episode_id, dtype=np.int64))
        self._check()

    @classmethod
    def trusted(cls, offsets: np.ndarray, state: np.ndarray, action: np.ndarray, reward: np.ndarray,
                terminated: np.ndarray, truncated: np.ndarray, behavior_logp: np.ndarray, state_space: StateSpace,
                n_actions: int, episode_id: np.ndarray) -> EpisodeBatch:
        """A batch of arrays that already have the dtypes of the attributes, are contiguous and were checked (by
        the log reader's compiled scan, ``mcrl.logs._checks.scan_rows``): no copy and no check."""
        batch = object.__new__(cls)
        for name, value in (("offsets", offsets), ("state", state), ("action", action), ("reward", reward),
                            ("terminated", terminated), ("truncated", truncated), ("behavior_logp", behavior_logp),
                            ("state_space", state_space), ("n_actions", n_actions), ("episode_id", episode_id)):
            object.__setattr__(batch, name, value)
        return batch

    def _check(self) -> None:
        n_steps = len(self.state)
        checked_offsets(self.offsets, n_steps)
        lengths = np.diff(self.offsets)
        if (lengths < 1).any():
            raise McrlInputError(f"episode {int(self.episode_id[np.argmax(lengths < 1)])} has no steps")
        for name in ("action", "reward", "terminated", "truncated", "behavior_logp"):
            if len(getattr(self, name)) != n_steps:
                raise McrlInputError(f"column {name!r} has {len(getattr(self, name))} rows, expected {n_steps}")
        if len(self.episode_id) != self.n_episodes:
            raise McrlInputError("episode_id needs one entry per episode")
        if n_steps and (self.state.min() < 0 or self.state.max() >= self.state_space.n):
            raise McrlInputError("state index outside the state space")
        if n_steps and (self.action.min() < 0 or self.action.max() >= self.n_actions):
            raise McrlInputError(f"action outside [0, {self.n_actions - 1}]")

    @property
    def n_episodes(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_steps(self) -> int:
        return len(self.state)

    @property
    def lengths(self) -> np.ndarray:
        """int64 ``[n_episodes]``: the number of steps of each episode."""
        return np.diff(self.offsets)

    @property
    def step_episode(self) -> np.ndarray:
        """int64 ``[n_steps]``: the episode (position in the batch) each step belongs to."""
        return np.repeat(np.arange(self.n_episodes, dtype=np.int64), self.lengths)

    @property
    def t(self) -> np.ndarray:
        """int64 ``[n_steps]``: the time step of each row within its episode (0, 1, ...)."""
        return np.arange(self.n_steps, dtype=np.int64) - np.repeat(self.offsets[:-1], self.lengths)

    @functools.cached_property
    def n_truncated(self) -> int:
        """How many episodes were cut off (by a step limit or a Gymnasium TimeLimit) rather than terminated."""
        return int(self.truncated[self.offsets[1:] - 1].sum()) if self.n_episodes else 0

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """The columns of episode ``i`` (for inspection and tests)."""
        lo, hi = self.offsets[i], self.offsets[i + 1]
        return {
            name: getattr(self, name)[lo:hi]
            for name in ("state", "action", "reward", "terminated", "truncated", "behavior_logp")
        }

    def select(self, episodes: np.ndarray) -> EpisodeBatch:
        """A new batch holding the given episodes (positions in this batch), in that order."""
        episodes = np.asarray(episodes, dtype=np.int64)
        lengths = self.lengths[episodes]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        rows = np.repeat(self.offsets[episodes] - offsets[:-1], lengths) + np.arange(offsets[-1])
        return EpisodeBatch(
            offsets, self.state[rows], self.action[rows], self.reward[rows], self.terminated[rows],
            self.truncated[rows], self.behavior_logp[rows], self.state_space, self.n_actions,
            self.episode_id[episodes],
        )


def concatenate(batches: list[EpisodeBatch]) -> EpisodeBatch:
    """One batch holding the episodes of ``batches`` in order; episode ids are renumbered 0..n-1.

    Args:
        batches: a non-empty list of :class:`EpisodeBatch` over one state space and number of actions;
            McrlInputError for an empty list or batches over different spaces.
    """
    if not batches:
        raise McrlInputError("no episode batches to concatenate")
    first = batches[0]
    for batch in batches[1:]:
        if batch.state_space != first.state_space or batch.n_actions != first.n_actions:
            raise McrlInputError("episode batches over different state or action spaces cannot be concatenated")
    lengths = np.concatenate([b.lengths for b in batches])
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

    def column(name: str) -> np.ndarray:
        return np.concatenate([getattr(b, name) for b in batches])

    return EpisodeBatch(
        offsets, column("state"), column("action"), column("reward"), column("terminated"),
        column("truncated"), column("behavior_logp"), first.state_space, first.n_actions,
    )
