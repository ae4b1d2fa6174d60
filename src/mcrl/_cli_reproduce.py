"""``mcrl reproduce NAME``: run a reproduction of :mod:`mcrl._reproduce` and print how it compares with the book.

The command in :mod:`mcrl.cli` only parses its options and calls :func:`run_reproduce`.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table


def run_reproduce(name: str, out_dir: Path, runs: int | None, episodes: int | None, seed: int,
                  json_output: bool) -> None:
    """Run ``name`` (or ``all``), write the figures and JSON files, print the comparison (or one JSON document)."""
    from mcrl import cli
    from mcrl._reproduce import NAMES, reproduce

    names = NAMES if name == "all" else (name,)
    results = []
    for each in names:
        with cli.spinner(f"reproducing {each}"):
            results.extend(reproduce(each, out_dir, runs=runs, episodes=episodes, seed=seed))
    if json_output:
        cli.emit_json({"reproductions": [r.to_dict() for r in results],
                       "all_claims_hold": all(r.all_hold for r in results)})
        return
    console = Console()
    for result in results:
        print_reproduction(console, result)


def print_reproduction(console: Console, result) -> None:
    from mcrl.cli import say

    console.rule(f"{result.name}: {result.title}")
    table = Table("claim", "published", "measured", "agrees", show_lines=True)
    for claim in result.claims:
        table.add_row(claim.statement, claim.published, claim.measured,
                      "[green]yes[/]" if claim.holds else "[red]no[/]")
    console.print(table)
    for path in (*result.figures, result.data):
        say(console, f"wrote {path}")
    say(console, f"({result.seconds:.1f} s)")
