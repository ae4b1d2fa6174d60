"""The ``mcrl`` command line: the only part of mcrl that prints, draws to the terminal or reads CLI options.

Each command is a module of its own; they parse options, call the library, and render what it returns.
"""

from mcrl._core.memory import keep_freed_memory, unmark_numpy_hugepages
from mcrl._core.threads import single_threaded_blas

unmark_numpy_hugepages()  # before the commands' modules import NumPy, which reads the switch once
single_threaded_blas()  # likewise: NumPy's BLAS reads its thread count when it loads
keep_freed_memory()

from mcrl.cli._app import app, main  # noqa: E402

__all__ = ["app", "main"]
