"""Off-policy evaluation of logged episodes: estimators in log space, intervals, diagnostics and reports.

The public API is re-exported here and loaded on first use (numba kernels, scipy and pyarrow are imported only when a
name that needs them is used)::

    from mcrl.ope import load_for_evaluation, evaluate_estimators, diagnose

    loaded = load_for_evaluation("logs.parquet", target_policy)
    estimates = evaluate_estimators(loaded.data, ("wis", "wdr"), ci="bootstrap-bca")
    diagnostics = diagnose(loaded.data)

    result = evaluate_log("big.parquet", target_policy, ("wis", "wdr"))  # any size, t intervals, flat memory

See docs/ope-cli.md for the command line (``mcrl evaluate``) and docs/ope-scale.md for streaming.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_data": ("OffPolicyBatch",),
    "_loading": ("load_for_evaluation", "iter_evaluation_chunks", "LoadedLogs"),
    "mcrl.logs._quarantine": ("Skipped",),
    "_names": ("ESTIMATORS", "CI_METHODS"),
    "_estimators": ("estimate", "episode_contributions", "fit_q_model", "ClippingReport", "episode_log_weights"),
    "_expected": ("expected_per_decision", "ExpectedPerDecision"),
    "_intervals": ("evaluate_estimators", "compare_targets", "Estimate", "Comparison"),
    "_diagnostics": ("diagnose", "Diagnostics", "DiagnosticThresholds"),
    "_streaming": ("evaluate_log", "evaluate_stream", "stream_statistics", "LogEvaluation"),
    "_evaluation": ("Evaluation",),
    "_stream_statistics": ("StreamStatistics",),
    "_partitioned": ("evaluate_partitioned", "PartitionedEvaluation"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
