"""Variance reduction for Monte Carlo prediction and policy comparison, each with its measured reduction factor
(docs/variance-reduction.md).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_prediction": ("predict_variance_reduced", "VarianceReducedPrediction"),
    "_crn": ("compare_policies", "PolicyComparison"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
