"""Every figure mcrl draws, as PNG files through matplotlib's object API (never pyplot's global state), and the HTML
report of an off-policy evaluation.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_results": ("write_prediction_figures", "write_control_figures"),
    "_convergence": ("write_diagnostic_figures",),
    "_adaptive": ("plot_optimal_action_fraction",),
    "_report": ("write_report",),
    "_agents": ("write_audit_figures",),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
