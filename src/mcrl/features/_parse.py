"""The feature spec strings (``aggregate:100``, ``tiles:50:5``, ...) and the features they name."""

from __future__ import annotations

import math
import re

from mcrl._core.errors import McrlInputError
from mcrl.features._bases import FourierBasis, PolynomialBasis
from mcrl.features._grid import OneHot, StateAggregation
from mcrl.features._tiles import TileCoding

Features = StateAggregation | OneHot | PolynomialBasis | FourierBasis | TileCoding
"""Any feature kind."""

FEATURE_FORMS = ("aggregate:SIZE", "polynomial:ORDER", "fourier:ORDER", "tiles:TILINGS:TILES_PER_DIM[:HASH_SIZE]",
                 "onehot")
"""The forms of a feature spec, as error messages and help list them."""


def parse_features(spec: str, *, low, high) -> Features:
    """The features a spec names, over observations within ``low`` and ``high`` (arrays ``[d]``; a table's bounds
    are ``(first index, last index + 1)``, see :func:`mcrl.features.table_bounds`).

    Forms: ``aggregate:SIZE`` (:class:`StateAggregation`, SIZE > 0 a number), ``polynomial:ORDER``
    (:class:`PolynomialBasis`), ``fourier:ORDER`` (:class:`FourierBasis`), ``tiles:TILINGS:TILES_PER_DIM`` or
    ``tiles:TILINGS:TILES_PER_DIM:HASH_SIZE`` (:class:`TileCoding`), ``onehot`` (:class:`OneHot`, the table).

    Args:
        spec: one of the forms above (case and surrounding spaces ignored).
        low: float ``[d]``, the observations' lower bounds.
        high: float ``[d]``, the observations' upper bounds.

    Raises:
        McrlInputError: one line naming the spec and the valid forms, or the bad bound.
    """
    if not isinstance(spec, str):
        raise bad_spec(spec, "it is not a string")
    kind, *fields = spec.strip().lower().split(":")
    if kind in ("onehot", "one-hot", "table"):
        if fields:
            raise bad_spec(spec, "onehot takes no parameters")
        return OneHot(low, high)
    if kind == "aggregate":
        (size,) = expect_fields(spec, fields, 1)
        return StateAggregation(low, high, positive_number(spec, size, "SIZE"))
    if kind in ("polynomial", "fourier"):
        (order,) = expect_fields(spec, fields, 1)
        cls = PolynomialBasis if kind == "polynomial" else FourierBasis
        return cls(low, high, integer(spec, order, "ORDER", 0))
    if kind == "tiles":
        if len(fields) not in (2, 3):
            raise bad_spec(spec, f"tiles takes 2 or 3 parameters, got {len(fields)}")
        tilings = integer(spec, fields[0], "TILINGS", 1)
        tiles = integer(spec, fields[1], "TILES_PER_DIM", 1)
        hash_size = integer(spec, fields[2], "HASH_SIZE", 1) if len(fields) == 3 else 0
        return TileCoding(low, high, tilings, tiles, hash_size)
    raise bad_spec(spec, f"unknown kind {kind!r}")


def bad_spec(spec, reason: str) -> McrlInputError:
    return McrlInputError(f"feature spec {spec!r}: {reason}; valid forms: {', '.join(FEATURE_FORMS)}")


def expect_fields(spec: str, fields: list[str], n: int) -> list[str]:
    if len(fields) != n:
        raise bad_spec(spec, f"{spec.split(':')[0]} takes {n} parameter{'s' if n > 1 else ''}, got {len(fields)}")
    return fields


INTEGER = re.compile(r"[0-9]+")
"""A spec's integer: plain ASCII digits (``int`` would also take ``+8``, ``1_0`` and other scripts' digits)."""
NUMBER = re.compile(r"([0-9]+\.?[0-9]*|\.[0-9]+)(e[+-]?[0-9]+)?")
"""A spec's number: ASCII decimal digits with an optional point and exponent (``100``, ``0.5``, ``1e-3``)."""


def integer(spec: str, text: str, name: str, low: int) -> int:
    if not INTEGER.fullmatch(text):
        raise bad_spec(spec, f"{name} must be an integer >= {low}, got {text!r}")
    value = int(text)
    if value < low:
        raise bad_spec(spec, f"{name} must be an integer >= {low}, got {value}")
    return value


def positive_number(spec: str, text: str, name: str) -> float:
    if not NUMBER.fullmatch(text):
        raise bad_spec(spec, f"{name} must be a number > 0, got {text!r}")
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise bad_spec(spec, f"{name} must be a number > 0, got {text!r}")
    return value
