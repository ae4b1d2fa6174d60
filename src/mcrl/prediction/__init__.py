"""Monte Carlo prediction: first- and every-visit estimates of ``v_pi`` and ``q_pi`` with their standard errors."""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_tabular": ("predict", "predict_policy", "PredictionResult"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
