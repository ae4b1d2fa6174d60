"""Exact answers by dynamic programming on a tabular model: a policy's values, the optimal policy, the expected
visits. The ground truth Monte Carlo is tested against (docs/exact.md).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_solvers": ("evaluate_policy", "solve_optimal", "ExactSolution", "expected_visits"),
    "_approximate": ("value_projection", "td_fixed_point"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
