"""Policies: tabular action probabilities, the tables the compiled kernels sample from, policy files
(JSON and Parquet, docs/policies.md), and functions of observations given as code, as ONNX models or as
linear-softmax policy files.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_tabular": (
        "TabularPolicy", "uniform_policy", "deterministic_policy", "greedy_policy", "epsilon_greedy_policy",
        "PROBABILITY_TOLERANCE",
    ),
    "_files": ("load_policy", "save_policy"),
    "_functions": ("load_function", "ObservationFunction", "load_linear_softmax", "is_linear_softmax_file"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
