"""Monte Carlo prediction: first- and every-visit estimates of ``v_pi`` and ``q_pi`` with their standard errors, and
the start value of a learned agent (a policy given as code or ONNX) in any Gymnasium env."""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_tabular": ("predict", "predict_policy", "PredictionResult"),
    "_agents": ("evaluate_agent", "AgentEvaluation", "audit_critic", "CriticAudit"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
