"""Checks of the arguments many parts of mcrl take: one rule and one message each.

Each returns the value in its canonical type, or raises :class:`~mcrl.McrlInputError` with one line naming the
argument (``name``) and the value given.
"""

from __future__ import annotations

import math

import numpy as np

from mcrl._core.errors import McrlInputError

MAX_COUNT = 10 ** 15
"""The largest count an option takes (episodes, steps, checkpoints, the n of n-step TD): beyond any machine's
memory or patience, and far inside int64, so sums of them never overflow in a kernel."""


def is_int(value) -> bool:
    """Whether ``value`` is a Python integer (a bool is not one here: ``true`` in JSON is not a count)."""
    return isinstance(value, int) and not isinstance(value, bool)


def check_positive_int(value, name: str) -> int:
    """``value`` as an int; McrlInputError unless it is an integer >= 1 (a bool is not an integer here)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise McrlInputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_optional_positive_int(value, name: str) -> int | None:
    """None, or ``value`` as an int (:func:`check_positive_int`): threads, workers and other counts with a default."""
    return None if value is None else check_positive_int(value, name)


def check_keyword_options(options: dict, function, what: str) -> dict:
    """``options``; McrlInputError naming the first that ``function`` takes by no keyword (``what`` names the
    function in the message), before a run that would fail on it in a worker."""
    import inspect

    parameters = inspect.signature(function).parameters
    keywords = [name for name, p in parameters.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    unknown = [name for name in options if name not in keywords]
    if unknown:
        raise McrlInputError(f"{what} takes no option {unknown[0]!r}; its options: {', '.join(keywords)}")
    return options


def check_gamma(gamma) -> float:
    """The discount as a float; McrlInputError unless it is a number in [0, 1]."""
    if isinstance(gamma, bool) or not isinstance(gamma, int | float | np.integer | np.floating) \
            or not 0.0 <= gamma <= 1.0:
        raise McrlInputError(f"gamma must be in [0, 1], got {gamma!r}")
    return float(gamma)


def check_threshold(value, name: str) -> float:
    """``log(value)`` of a clipping threshold (``clip``, ``truncate``; ``inf`` for None, no threshold);
    McrlInputError unless it is a finite number > 0."""
    if value is None:
        return math.inf
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not (value > 0 and math.isfinite(value)):
        raise McrlInputError(f"{name} must be a number > 0 and finite, got {value!r}")
    return math.log(float(value))
