"""Features of observations for linear function approximation (Sutton & Barto section 9.5): state aggregation,
one-hot tables, polynomial and Fourier bases, and tile coding, each a frozen dataclass with NumPy methods and
compiled kernels beside them, and the parser of their spec strings (``aggregate:100``, ``tiles:50:5``, ...).

Dense kinds give ``transform(obs) -> [n, n_features]``; sparse kinds (every active feature has value 1) give
``active(obs) -> int64 [n, n_active]`` (and ``transform`` as the dense 0/1 matrix). Observations are float64
``[n, d]`` inside given bounds ``low``, ``high`` (``[d]``); a table state ``i`` is the unit cell ``[i, i + 1)``, so a
table's bounds are ``(first index, last index + 1)`` (:func:`table_bounds`).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_grid": ("StateAggregation", "OneHot"),
    "_bases": ("PolynomialBasis", "FourierBasis"),
    "_tiles": ("TileCoding",),
    "_parse": ("parse_features", "FEATURE_FORMS", "Features"),
    "_tables": ("table_bounds", "table_observations", "feature_table", "dense_feature_table"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
