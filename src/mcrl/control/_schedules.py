"""Exploration schedules ``epsilon_k`` for epsilon-soft control, ``k`` = 0, 1, ... the episode number.

    constant:     epsilon_k = epsilon
    inverse:      epsilon_k = epsilon / (1 + k / scale)              ("1/k"; GLIE: sum_k epsilon_k diverges, -> 0)
    exponential:  epsilon_k = max(floor, epsilon * exp(-k / scale))  (GLIE only in the limit floor -> 0)

GLIE (greedy in the limit with infinite exploration; Singh et al. 2000) needs every pair tried infinitely often
and the policy greedy in the limit: ``inverse`` satisfies both, ``constant`` never becomes greedy, and
``exponential`` with a floor keeps exploring at the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from mcrl._core.errors import McrlInputError

SCHEDULES = ("constant", "inverse", "exponential")


@dataclass(frozen=True)
class EpsilonSchedule:
    """How the exploration rate of an epsilon-soft policy changes with the episode number.

    McrlInputError unless ``kind`` is one of :data:`SCHEDULES`, ``epsilon`` and ``floor`` are in [0, 1], ``scale``
    is positive and, for ``exponential``, ``floor <= epsilon`` (a higher floor would hold epsilon at the floor).
    """

    kind: str = "constant"
    epsilon: float = 0.1
    scale: float = 1.0
    floor: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise McrlInputError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.kind!r}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise McrlInputError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if not 0.0 <= self.floor <= 1.0:
            raise McrlInputError(f"epsilon floor must be in [0, 1], got {self.floor}")
        if not 0.0 < self.scale < math.inf:  # an infinite scale is the constant schedule under another name
            raise McrlInputError(f"schedule scale must be positive and finite, got {self.scale}")
        if self.kind == "exponential" and self.floor > self.epsilon:
            raise McrlInputError(f"epsilon floor {self.floor} is above the starting epsilon {self.epsilon}: the "
                                 "exponential schedule would stay at the floor from the first episode; give a floor "
                                 "<= epsilon")

    @property
    def code(self) -> int:
        return SCHEDULES.index(self.kind)

    def __call__(self, k: int) -> float:
        """``epsilon_k`` (the twin of :func:`epsilon_at`)."""
        if self.kind == "constant":
            return self.epsilon
        if self.kind == "inverse":
            return self.epsilon / (1.0 + k / self.scale)
        return max(self.floor, self.epsilon * math.exp(-k / self.scale))

    def as_kernel_args(self) -> tuple[int, float, float, float]:
        return self.code, float(self.epsilon), float(self.scale), float(self.floor)


@nb.njit(cache=True, inline="always")
def epsilon_at(kind, epsilon, scale, floor, k):
    """``epsilon_k`` of the schedule ``kind`` (0 constant, 1 inverse, 2 exponential)."""
    if kind == 0:
        return epsilon
    if kind == 1:
        return epsilon / (1.0 + k / scale)
    return max(floor, epsilon * np.exp(-k / scale))


def check_soft_schedule(method: str, schedule: EpsilonSchedule) -> EpsilonSchedule:
    """``schedule``; McrlInputError when ``method`` needs a soft policy and ``schedule`` starts at epsilon 0
    (on-policy control learns an epsilon-soft policy, off-policy control needs a soft behaviour policy), or when it
    is not an EpsilonSchedule."""
    if not isinstance(schedule, EpsilonSchedule):
        raise McrlInputError(f"schedule must be an EpsilonSchedule (mcrl.EpsilonSchedule('inverse', 1.0, scale=1000), "
                             f"...), got {type(schedule).__name__} {schedule!r}")
    if method == "on-policy" and schedule(0) <= 0.0:
        raise McrlInputError(f"on-policy control learns an epsilon-soft policy: epsilon must be > 0, got "
                             f"{schedule.epsilon} (with 0 the policy is greedy and stops exploring); use exploring "
                             "starts (method es) for greedy control, or a positive epsilon")
    if method == "off-policy" and schedule(0) <= 0.0:
        raise McrlInputError("off-policy control needs a soft behaviour policy: epsilon must be > 0")
    return schedule
