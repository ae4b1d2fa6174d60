"""The ``mcrl`` command line: the only part of mcrl that prints, draws to the terminal or reads CLI options.

Each command is a module of its own; they parse options, call the library, and render what it returns.
"""

from mcrl.cli._app import app, main

__all__ = ["app", "main"]
