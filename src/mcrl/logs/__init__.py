"""Episode logs on disk: mcrl's Parquet format (docs/log-format.md), the CSV and JSON Lines readers, the row and
episode checks every reader applies, and the quarantine file of the episodes set aside.
"""

from mcrl._core.lazy import exports_by_module, lazy_exports

_EXPORTS = exports_by_module(__name__, {
    "_parquet": ("open_log", "read_episodes", "write_episodes", "write_observation_log"),
})
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
