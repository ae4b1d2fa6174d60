"""``python -m mcrl``: the same as the ``mcrl`` command."""

from mcrl.cli import main

main()
