"""Runs: the control learners' entry points, run folders (configuration, metrics, checkpoints that resume bit for
bit, TensorBoard events, docs/run-records.md) and multi-seed runs on an executor (docs/scaling.md).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_learners": ("learn", "mc_exploring_starts", "mc_on_policy", "mc_off_policy"),
    "_records": ("resume_control", "write_run_figures"),
    "_diagnose": ("run_diagnostics",),
    "_checkpoints": ("CheckpointError",),
    "_multiseed": ("run_seeds", "predict_seeds", "control_seeds", "evaluate_seeds", "MultiSeedResult"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
