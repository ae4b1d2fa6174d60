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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_EXPORTS = {
    # data and loading
    "OffPolicyBatch": "mcrl.ope._data",
    "load_for_evaluation": "mcrl.ope._loading",
    "iter_evaluation_chunks": "mcrl.ope._loading",
    "LoadedLogs": "mcrl.ope._loading",
    "Skipped": "mcrl.ope._loading",
    # estimators
    "ESTIMATORS": "mcrl.ope._estimators",
    "estimate": "mcrl.ope._estimators",
    "episode_contributions": "mcrl.ope._estimators",
    "fit_q_model": "mcrl.ope._estimators",
    "ClippingReport": "mcrl.ope._estimators",
    "expected_per_decision": "mcrl.ope._expected",
    "ExpectedPerDecision": "mcrl.ope._expected",
    # intervals and comparisons
    "CI_METHODS": "mcrl.ope._intervals",
    "evaluate_estimators": "mcrl.ope._intervals",
    "compare_targets": "mcrl.ope._intervals",
    "Estimate": "mcrl.ope._intervals",
    "Comparison": "mcrl.ope._intervals",
    # diagnostics and reports
    "diagnose": "mcrl.ope._diagnostics",
    "Diagnostics": "mcrl.ope._diagnostics",
    "DiagnosticThresholds": "mcrl.ope._diagnostics",
    "write_report": "mcrl.ope._report",
    "episode_log_weights": "mcrl.ope._report",
    # logs larger than memory
    "evaluate_log": "mcrl.ope._streaming",
    "evaluate_stream": "mcrl.ope._streaming",
    "stream_statistics": "mcrl.ope._streaming",
    "LogEvaluation": "mcrl.ope._streaming",
    "StreamStatistics": "mcrl.ope._streaming",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mcrl.ope' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:  # pragma: no cover
    from mcrl.ope._data import OffPolicyBatch  # noqa: F401
    from mcrl.ope._diagnostics import Diagnostics, DiagnosticThresholds, diagnose  # noqa: F401
    from mcrl.ope._estimators import (  # noqa: F401
        ESTIMATORS,
        ClippingReport,
        episode_contributions,
        estimate,
        fit_q_model,
    )
    from mcrl.ope._expected import ExpectedPerDecision, expected_per_decision  # noqa: F401
    from mcrl.ope._intervals import CI_METHODS, Comparison, Estimate, compare_targets, evaluate_estimators  # noqa: F401
    from mcrl.ope._loading import LoadedLogs, Skipped, iter_evaluation_chunks, load_for_evaluation  # noqa: F401
    from mcrl.ope._report import episode_log_weights, write_report  # noqa: F401
    from mcrl.ope._streaming import (  # noqa: F401
        LogEvaluation,
        StreamStatistics,
        evaluate_log,
        evaluate_stream,
        stream_statistics,
    )
