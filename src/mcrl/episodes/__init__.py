"""Episodes: the columnar batch every estimator reads, and the returns and first visits of its steps."""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_batch": ("EpisodeBatch", "concatenate"),
    "_returns": ("discounted_returns", "first_visit_mask"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
