"""Convergence diagnostics of Monte Carlo runs: Geweke, batch means, effective sample size, coverage, episode
lengths (docs/convergence.md).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_convergence": (
        "geweke_z", "batch_means_standard_error", "effective_sample_size", "monte_carlo_standard_error",
        "return_variance_over_time", "return_variance_trend", "variance_from_moments", "ReturnVarianceTrend",
        "state_action_coverage", "episode_length_summary", "convergence_report", "control_diagnostics",
        "prediction_diagnostics", "ConvergenceReport",
    ),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
