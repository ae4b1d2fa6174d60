"""``python -m mcrl.cli``: the same as the ``mcrl`` command."""

from mcrl.cli import main

main()
