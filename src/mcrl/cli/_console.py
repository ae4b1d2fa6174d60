"""What every command shares to talk to the user: plain lines, warnings (printed when the command ends), the one
JSON document, progress bars and spinners on stderr (only on a terminal), and the ``error:`` line of bad input.

rich is imported only when something is drawn with it (tables, a progress bar or spinner on a terminal): a command
with ``--json`` and its output in a file or a pipe never loads it.
"""

from __future__ import annotations

import functools
import re
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcrl._core.errors import McrlInputError
from mcrl._core.version import __version__
from mcrl.cli import _render as out

if TYPE_CHECKING:
    from rich.console import Console

INPUT_ERROR_STATUS = 2
INTERRUPTED_STATUS = 130


COMMAND_STDOUT: list = []
"""The stdout of the running command (:func:`user_prints_on_stderr`), innermost last."""


def command_stdout():
    """Where a command's own output goes: the stdout it was started with."""
    return COMMAND_STDOUT[-1] if COMMAND_STDOUT else sys.stdout


@contextmanager
def user_prints_on_stderr() -> Iterator[None]:
    """Send ``sys.stdout`` to stderr while a command runs, so that what the user's code prints (a target, a policy, a
    critic, at import or when called) never mixes with the command's tables or its JSON document, which go to
    :func:`command_stdout`."""
    from contextlib import redirect_stdout

    COMMAND_STDOUT.append(sys.stdout)
    try:
        with redirect_stdout(sys.stderr):
            yield
    finally:
        COMMAND_STDOUT.pop()


def rich_console(*, stderr: bool = False) -> Console:
    """A rich console on stdout (or stderr) for a command's tables."""
    from rich.console import Console

    return Console(stderr=True) if stderr else Console(file=command_stdout())


@functools.cache
def stderr_console() -> Console:
    """The console of the progress bars and spinners (created once, on first use)."""
    return rich_console(stderr=True)


def say(console: Console, text: str) -> None:
    """Print a line of plain text (no markup, no highlighting, no wrapping)."""
    console.print(text, markup=False, highlight=False, soft_wrap=True)


def say_on_stderr(text: str) -> None:
    """A plain line on stderr (what :func:`say` prints), without loading rich."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


class CliWarning(UserWarning):
    """A note for the user; :func:`main` prints it as a ``warning:`` line on stderr when the command ends."""


class CliNote(CliWarning):
    """What a result says of itself (how it was computed, what it leaves out); printed as a ``note:`` line."""


def warn(message: str) -> None:
    warnings.warn(message, CliWarning, stacklevel=2)


def note(message: str) -> None:
    """A ``note:`` line on stderr when the command ends (beside the ``warning:`` lines, in order)."""
    warnings.warn(message, CliNote, stacklevel=2)


RAISE_THE_LIMIT = ("raise --max-steps; a Gymnasium env's own TimeLimit caps it, raised by --env-option "
                   "max_episode_steps=N")
"""How to let episodes run longer: the step limit is the smaller of ``--max-steps`` and a Gymnasium env's own."""
CUT_BESIDE_EXACT = ("their returns are partial, while the exact values assume episodes run to the end (to compare, "
                    f"{RAISE_THE_LIMIT})")
"""What episodes cut at the step limit mean for a run compared with exact values (:func:`warn_if_cut`'s default)."""


def warn_if_cut(n_truncated: int, n_episodes: int, consequence: str = CUT_BESIDE_EXACT) -> None:
    """The one warning of a run some of whose episodes were cut at the step limit, saying what it means for the
    run (``consequence``; by default, for a run compared with exact values); nothing when none were cut."""
    if n_truncated:
        warn(f"{n_truncated:,} of {n_episodes:,} episodes were cut at the step limit: {consequence}")


def warn_if_truncated(n_truncated: int, n_episodes: int, compared: bool) -> None:
    """The warning of a run some of whose episodes were cut at ``--max-steps``: :func:`warn_if_cut`'s when the
    values were compared with the exact ones, else a note that their returns are partial."""
    if compared:
        warn_if_cut(n_truncated, n_episodes)
    else:
        warn_if_cut(n_truncated, n_episodes, f"their returns are partial ({RAISE_THE_LIMIT})")


def emit_json(document: dict[str, Any]) -> None:
    """Print the command's one JSON document on stdout, with the ``mcrl_version`` that computed it."""
    stdout = command_stdout()
    stdout.write(out.json_text({**document, "mcrl_version": __version__}) + "\n")
    stdout.flush()


@contextmanager
def episode_progress(description: str, total: int) -> Iterator[Callable[[int], None] | None]:
    """A rich progress bar on stderr (only on a terminal); yields the callback taking episodes just done."""
    if not sys.stderr.isatty() or not stderr_console().is_terminal:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=stderr_console(), transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n: progress.advance(task, n)


@contextmanager
def spinner(description: str) -> Iterator[None]:
    """A spinner on stderr (only on a terminal) for work without a progress callback."""
    if not sys.stderr.isatty() or not stderr_console().is_terminal:
        yield
        return
    with stderr_console().status(description):
        yield


def exact_or_warning(compute: Callable[[], Any], what: str):
    """``compute()``, or None with a warning when the exact model cannot answer (e.g. an improper policy)."""
    try:
        return compute()
    except McrlInputError as error:
        warn(f"no exact {what}: {error}")
        return None


def require_visited_defined(policy, visits) -> None:
    """McrlInputError naming a state the episodes visited but the policy does not define."""
    policy.require_defined(out.updated_states(visits), " (the simulated episodes visited it)")


def write_figures(kind: str, env, result, directory: Path, exact) -> list[Path]:
    from mcrl.plots import _results as _plots

    directory.mkdir(parents=True, exist_ok=True)
    writer = _plots.write_control_figures if kind == "control" else _plots.write_prediction_figures
    return [Path(p) for p in writer(env, result, directory, exact=exact)]


def print_figures(console: Console, paths: list[Path]) -> None:
    for path in paths:
        say(console, f"wrote {path}")


def print_rows(console: Console, table_and_left_out: tuple[Any, int]) -> None:
    table, left_out = table_and_left_out
    console.print(table)
    if left_out:
        say(console, f"... {left_out} more rows; use --json for all of them")


def rate_text(n_episodes: int, seconds: float) -> str:
    rate = f"{n_episodes / seconds:,.0f}" if seconds > 0 else "inf"
    return f"{n_episodes:,} episodes in {seconds:.2f} s ({rate} episodes/s)"


def one_line(text: str) -> str:
    """``text`` on one line: its lines joined by spaces, terminal colour codes removed."""
    plain = re.sub(r"\x1b\[[0-9;]*m", "", str(text))
    return " ".join(part.strip() for part in plain.splitlines() if part.strip())


def fail(message: str) -> None:
    """Print ``error: <message>`` as one line on stderr and exit with status 2."""
    sys.stderr.write(f"error: {one_line(message)}\n")
    sys.stderr.flush()
    raise SystemExit(INPUT_ERROR_STATUS)


def show_warnings(caught: list[warnings.WarningMessage]) -> None:
    for message in caught:
        kind = "note" if issubclass(message.category, CliNote) else "warning"
        say_on_stderr(f"{kind}: {one_line(str(message.message))}")
