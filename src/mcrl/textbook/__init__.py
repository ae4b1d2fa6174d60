"""Reproductions of the figures of Sutton & Barto (2nd ed.) chapter 5, each checked against the book's claims
(docs/reproductions.md).
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_reproductions": ("reproduce", "Reproduction", "Claim", "NAMES"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
