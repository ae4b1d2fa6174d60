"""Policies: tabular action probabilities, the tables the compiled kernels sample from, policy files
(JSON and Parquet, docs/policies.md), and functions of observations given as code or as ONNX models.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_tabular": (
        "TabularPolicy", "uniform_policy", "deterministic_policy", "greedy_policy", "epsilon_greedy_policy",
        "PROBABILITY_TOLERANCE",
    ),
    "_files": ("load_policy", "save_policy"),
    "_functions": ("load_function", "ObservationFunction"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
