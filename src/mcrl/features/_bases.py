"""Polynomial and Fourier cosine bases over observations scaled onto the unit box (Sutton & Barto 9.5.1-9.5.2).

With ``s = clip((x - low) / (high - low), 0, 1)`` (``[d]``) and every integer vector ``c`` in ``{0, ..., n}^d``
(``(n + 1)^d`` of them, ``n`` the order), the features are

    polynomial (eq. 9.17):   x_c(s) = prod_j s_j^{c_j}
    Fourier cosine (9.18):   x_c(s) = cos(pi c . s)

The vectors ``c`` are listed in lexicographic order, the first coordinate slowest (``c = (0, ..., 0)`` first, the
constant feature 1). Both are dense: ``transform(obs) -> float64 [n, (order + 1)^d]``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import ClassVar

import numba as nb
import numpy as np

from mcrl._core.errors import McrlInputError
from mcrl.features._base import check_count, checked_bounds, checked_observations, scaled_reference

MAX_DENSE_FEATURES = 100_000
"""The most features a dense basis may have (``(order + 1)^d``): each row of a batch is that wide."""


def coefficient_vectors(order: int, n_dims: int) -> np.ndarray:
    """int64 ``[(order + 1)^d, d]``: every ``c`` in ``{0..order}^d``, lexicographic, the first coordinate slowest."""
    return np.array(list(itertools.product(range(order + 1), repeat=n_dims)), dtype=np.int64).reshape(-1, n_dims)


@nb.njit(cache=True, inline="always")
def scaled_row(x, low, high, out):
    """``out[k] = clip((x_k - low_k) / (high_k - low_k), 0, 1)`` for one observation."""
    for k in range(len(x)):
        s = (x[k] - low[k]) / (high[k] - low[k])
        out[k] = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)


@nb.njit(cache=True, nogil=True)
def polynomial_kernel(obs, low, high, coefficients):
    """float64 ``[n, m]``: ``prod_j s_j^{c_ij}`` for each row of ``obs`` (``[n, d]``) and each row ``c_i`` of
    ``coefficients`` (int64 ``[m, d]``)."""
    n, d = obs.shape
    out = np.empty((n, coefficients.shape[0]), np.float64)
    s = np.empty(d, np.float64)
    for r in range(n):
        scaled_row(obs[r], low, high, s)
        for i in range(coefficients.shape[0]):
            value = 1.0
            for j in range(d):
                for _ in range(coefficients[i, j]):
                    value *= s[j]
            out[r, i] = value
    return out


def polynomial_reference(obs: np.ndarray, low: np.ndarray, high: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`polynomial_kernel`."""
    s = scaled_reference(obs, low, high)
    return np.prod(s[:, None, :] ** coefficients[None, :, :], axis=2)


@nb.njit(cache=True, nogil=True)
def fourier_kernel(obs, low, high, coefficients):
    """float64 ``[n, m]``: ``cos(pi c_i . s)`` for each row of ``obs`` (``[n, d]``) and each row ``c_i`` of
    ``coefficients`` (int64 ``[m, d]``)."""
    n, d = obs.shape
    out = np.empty((n, coefficients.shape[0]), np.float64)
    s = np.empty(d, np.float64)
    for r in range(n):
        scaled_row(obs[r], low, high, s)
        for i in range(coefficients.shape[0]):
            dot = 0.0
            for j in range(d):
                dot += coefficients[i, j] * s[j]
            out[r, i] = np.cos(np.pi * dot)
    return out


def fourier_reference(obs: np.ndarray, low: np.ndarray, high: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """NumPy twin of :func:`fourier_kernel`."""
    return np.cos(np.pi * (scaled_reference(obs, low, high) @ coefficients.T.astype(np.float64)))


def checked_order(order, kind: str) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise McrlInputError(f"{kind}: ORDER must be an integer >= 0, got {order!r}")
    return int(order)


class DenseBasis:
    """What the polynomial and Fourier bases share: bounds scaled onto ``[0, 1]``, an order, the coefficient vectors
    ``c`` of every feature, and one function of ``(s, c)`` in NumPy (``_reference``) and compiled (``_kernel``)."""

    sparse: ClassVar[bool] = False
    kind: ClassVar[str] = ""

    def __post_init__(self) -> None:
        init_basis(self)

    @property
    def spec(self) -> str:
        return f"{self.kind}:{self.order}"

    def transform(self, obs) -> np.ndarray:
        """float64 ``[n, n_features]`` (NumPy)."""
        x = checked_observations(obs, len(self.low), self.spec)
        return self._reference(x, self.low, self.high, self.coefficients)

    def transform_compiled(self, obs) -> np.ndarray:
        """:meth:`transform` by the compiled kernel."""
        x = checked_observations(obs, len(self.low), self.spec)
        return self._kernel(x, self.low, self.high, self.coefficients)


@dataclass(frozen=True, eq=False)
class PolynomialBasis(DenseBasis):
    """The polynomial basis ``polynomial:ORDER`` (Sutton & Barto 9.5.1, eq. 9.17): ``(order + 1)^d`` dense features
    ``prod_j s_j^{c_j}`` of the scaled observation.

    Attributes:
        low, high: float64 ``[d]``, the bounds scaled onto ``[0, 1]``.
        order: the largest exponent of each coordinate.
        coefficients: int64 ``[n_features, d]``, the exponent vectors ``c`` (module docstring for the order).
        n_features: ``(order + 1)^d``.
    """

    low: np.ndarray
    high: np.ndarray
    order: int
    coefficients: np.ndarray = field(init=False)
    n_features: int = field(init=False)
    kind: ClassVar[str] = "polynomial"
    _reference: ClassVar = staticmethod(polynomial_reference)
    _kernel: ClassVar = staticmethod(polynomial_kernel)


@dataclass(frozen=True, eq=False)
class FourierBasis(DenseBasis):
    """The Fourier cosine basis ``fourier:ORDER`` (Sutton & Barto 9.5.2, eq. 9.18): ``(order + 1)^d`` dense
    features ``cos(pi c . s)`` of the scaled observation.

    Attributes:
        low, high: float64 ``[d]``, the bounds scaled onto ``[0, 1]``.
        order: the largest frequency of each coordinate.
        coefficients: int64 ``[n_features, d]``, the frequency vectors ``c``.
        n_features: ``(order + 1)^d``.
    """

    low: np.ndarray
    high: np.ndarray
    order: int
    coefficients: np.ndarray = field(init=False)
    n_features: int = field(init=False)
    kind: ClassVar[str] = "fourier"
    _reference: ClassVar = staticmethod(fourier_reference)
    _kernel: ClassVar = staticmethod(fourier_kernel)


def init_basis(basis: PolynomialBasis | FourierBasis) -> None:
    """Check and fill in the fields of a polynomial or Fourier basis."""
    low, high = checked_bounds(basis.low, basis.high, basis.kind)
    order = checked_order(basis.order, basis.kind)
    n_features = (order + 1) ** len(low)
    if n_features > MAX_DENSE_FEATURES:
        raise McrlInputError(f"{basis.kind}:{order} over {len(low)} coordinates has {n_features} features, more than "
                             f"{MAX_DENSE_FEATURES}; use a lower ORDER or tiles")
    object.__setattr__(basis, "low", low)
    object.__setattr__(basis, "high", high)
    object.__setattr__(basis, "order", order)
    object.__setattr__(basis, "coefficients", coefficient_vectors(order, len(low)))
    object.__setattr__(basis, "n_features", check_count(n_features, basis.kind, "use a lower ORDER"))
