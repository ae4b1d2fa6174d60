"""``mcrl reproduce NAME``: run a reproduction of :mod:`mcrl.textbook._reproductions` and print how it compares with
the book.

The command in :mod:`mcrl.cli` only parses its options and calls :func:`run_reproduce`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from mcrl.cli._console import emit_json, rich_console, say_on_stderr, spinner
from mcrl.cli._options import MAX_COUNT, JsonFlag, Seed

if TYPE_CHECKING:
    from rich.console import Console

def run_reproduce(name: str, out_dir: Path, runs: int | None, episodes: int | None, seed: int,
                  json_output: bool, strict: bool = False) -> None:
    """Run ``name`` (or ``all``), write the figures and JSON files, print the comparison (or one JSON document);
    with ``strict``, exit status 1 when a claim does not hold."""
    from mcrl.textbook._reproductions import NAMES, WITH_RUNS, check_reproduce_options, reproduce

    check_reproduce_options(name, runs, episodes)
    names = NAMES if name == "all" else (name,)
    results = []
    for k, each in enumerate(names, start=1):
        with spinner(f"reproducing {each}" + (f" ({k} of {len(names)})" if len(names) > 1 else "")):
            results.extend(reproduce(each, out_dir, runs=runs if each in WITH_RUNS else None, episodes=episodes,
                                     seed=seed))
    if json_output:
        emit_json({"reproductions": [r.to_dict() for r in results],
                   "all_claims_hold": all(r.all_hold for r in results)})
    else:
        console = rich_console()
        for result in results:
            print_reproduction(console, result)
    if strict and not all(r.all_hold for r in results):
        failed = [r.name for r in results if not r.all_hold]
        say_on_stderr(f"a claim does not hold in {', '.join(failed)} (--strict)")
        raise SystemExit(1)


def print_reproduction(console: Console, result) -> None:
    from rich.table import Table

    from mcrl.cli._console import say

    console.rule(f"{result.name}: {result.title}")
    table = Table("claim", "published", "measured", "agrees", show_lines=True)
    for claim in result.claims:
        table.add_row(claim.statement, claim.published, claim.measured,
                      "[green]yes[/]" if claim.holds else "[red]no[/]")
    console.print(table)
    for path in (*result.figures, result.data):
        say(console, f"wrote {path}")
    say(console, f"({result.seconds:.1f} s)")


def reproduce(
    name: Annotated[str, typer.Argument(
        metavar="NAME", help="fig5.1, fig5.2, fig5.3, fig5.4, racetrack, fig9.1, fig9.2, fig9.5, fig9.10 or all.")],
    out_dir: Annotated[Path, typer.Option("--out", metavar="DIR", help="Folder for the PNG and JSON files.")]
    = Path("mcrl-reproductions"),
    runs: Annotated[int | None, typer.Option(
        min=1, max=MAX_COUNT, help="Independent runs of fig5.3 (default 100, at least 2), fig5.4 (default 10), "
                                   "fig9.2's right panel (default 100), fig9.5 and fig9.10 (default 30).")] = None,
    episodes: Annotated[int | None, typer.Option(
        min=1, max=MAX_COUNT, help="Episode budget (per run; racetrack: per track; fig9.2: TD(0)'s, left panel).")]
    = None,
    seed: Seed = 0,
    json_output: JsonFlag = False,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Exit with status 1 when a claim does not hold (for CI); by default the status is 0 "
                         "and the table or JSON says which claims hold.")] = False,
) -> None:
    """Reproduce a figure of Sutton & Barto chapter 5 or 9 and compare it with the published result."""
    from mcrl.cli._reproduce import run_reproduce

    run_reproduce(name, out_dir, runs, episodes, seed, json_output, strict)
