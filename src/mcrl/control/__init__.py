"""Monte Carlo control: the compiled learners (exploring starts, on-policy GLIE, off-policy weighted importance
sampling), the rounds they run in, the adaptive learner for drifting environments, and exploration schedules.

The entry points that may record a run (``mc_exploring_starts``, ``mc_on_policy``, ``mc_off_policy``) are in
:mod:`mcrl.runs`.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_tabular": ("ControlResult", "METHODS"),
    "_schedules": ("EpsilonSchedule",),
    "_rounds": ("ControlConfig", "RunState", "RoundMetrics", "control_config", "continue_control", "control_result"),
    "_adaptive": ("run_adaptive_control", "AdaptiveControlResult", "drift_experiment"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
