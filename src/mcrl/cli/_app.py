"""The ``mcrl`` program: the commands, each from a module of its own, and the one way errors end a command.

Each command makes its environment with :func:`mcrl.envs._registry.make` and calls the library; what is
printed is built in :mod:`mcrl.cli._render`. ``--json`` prints exactly one JSON document on stdout; progress,
warnings and errors go to stderr. Bad input (:class:`~mcrl.McrlInputError`, or a usage error) prints one line
``error: ...`` on stderr and exits with status 2. Heavy modules (numba kernels, scipy, pyarrow, matplotlib,
gymnasium) are imported inside the commands, so ``mcrl --help`` starts fast. See docs/cli.md.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import shlex
import signal
import sys
import warnings
from collections.abc import Callable

import typer

from mcrl._core.errors import McrlInputError, WorkersLost
from mcrl._core.invocation import invoked_as
from mcrl.cli._agents import audit
from mcrl.cli._compare import compare
from mcrl.cli._console import INPUT_ERROR_STATUS, INTERRUPTED_STATUS, fail, show_warnings, user_prints_on_stderr
from mcrl.cli._control import control
from mcrl.cli._demo import demo
from mcrl.cli._diagnose import diagnose_command
from mcrl.cli._envs import envs
from mcrl.cli._evaluate import evaluate
from mcrl.cli._exact import exact_command
from mcrl.cli._options import FOLDERS_MADE, remove_empty_folders_made
from mcrl.cli._predict import predict
from mcrl.cli._reproduce import reproduce
from mcrl.cli._simulate import simulate

app = typer.Typer(
    name="mcrl",
    help="Monte Carlo reinforcement learning: Sutton & Barto chapters 5 and 9, off-policy evaluation of logged "
         "episodes, and the Monte Carlo values and critic audits of learned agents.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def print_version(given: bool) -> None:
    if given:
        from mcrl._core.version import __version__

        sys.stdout.write(f"mcrl {__version__}\n")
        raise typer.Exit()


@app.callback()
def program(version: bool = typer.Option(False, "--version", is_eager=True, callback=print_version,
                                         help="Print mcrl's version and exit.")) -> None:
    """The options of ``mcrl`` itself (the program's help is the Typer app's)."""


def with_user_prints_on_stderr(name: str, command: Callable) -> Callable:
    """``command`` running inside :func:`user_prints_on_stderr` (after its options are parsed: ``--help`` still
    prints on stdout), ended by :func:`interrupted` on Ctrl-C."""

    @functools.wraps(command)
    def run_command(*args, **kwargs):
        try:
            with user_prints_on_stderr():
                return command(*args, **kwargs)
        except KeyboardInterrupt as stop:
            interrupted(name, kwargs, terminated=isinstance(stop, Terminated))

    return run_command


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a job scheduler's stop), which ends a command as Ctrl-C does."""


def raise_terminated(signum, frame) -> None:
    raise Terminated


TERMINATED_STATUS = 128 + signal.SIGTERM


def interrupted(name: str, options: dict, *, terminated: bool = False) -> None:
    """The end of a command stopped by Ctrl-C (SIGINT, status 130) or SIGTERM (143): one line on stderr and the
    status at once, without waiting for the compiled kernels' worker threads to finish their blocks (the
    interpreter's exit would join them, and a second Ctrl-C there printed a traceback). Nothing is lost by not
    waiting: run records and checkpoints are written atomically, so a run folder keeps its last checkpoint. The
    worker processes of the command's pools are stopped and a Ray instance it started is shut down first (left
    running, the workers outlived the command, holding its stderr open)."""
    run_dir = options.get("resume") or options.get("run_dir")
    hint = f"; resume it with mcrl control --resume {run_dir}" if name == "control" and run_dir is not None else ""
    sys.stderr.write(f"{'terminated' if terminated else 'interrupted'}{hint}\n")
    sys.stderr.flush()
    sys.stdout.flush()
    if "mcrl._core.executors" in sys.modules:
        sys.modules["mcrl._core.executors"].terminate_process_pools()
    if "ray" in sys.modules:
        sys.modules["ray"].shutdown()
    os._exit(TERMINATED_STATUS if terminated else INTERRUPTED_STATUS)


def one_line_summary(command: Callable) -> str:
    """The first paragraph of a command's docstring on one line: the list of commands in ``mcrl --help`` (typer's
    rich mode keeps a docstring's line breaks there)."""
    return " ".join(inspect.cleandoc(command.__doc__ or "").split("\n\n")[0].split())


for name, command in (("control", control), ("predict", predict), ("compare", compare), ("exact", exact_command),
                      ("simulate", simulate), ("evaluate", evaluate), ("demo", demo), ("reproduce", reproduce),
                      ("envs", envs), ("diagnose", diagnose_command), ("audit", audit)):
    app.command(name, short_help=one_line_summary(command))(with_user_prints_on_stderr(name, command))


# --------------------------------------------------------------------------------------------------- entry


def run(argv: list[str] | None) -> int:
    """Run one command; its exit status, or SystemExit(2) after the ``error:`` line for bad input."""
    command = typer.main.get_command(app)
    FOLDERS_MADE.clear()
    try:
        refuse_empty_arguments(argv or [])
        refuse_repeated_options(command, argv or [])
        status = command.main(args=argv, prog_name="mcrl", standalone_mode=False)
    except McrlInputError as error:
        refuse(str(error))
    except typer.TyperException as error:  # click's usage errors (typer vendors click)
        if type(error).__name__ == "NoArgsIsHelpError":  # `mcrl` alone, or a group without its command
            sys.stdout.write(error.ctx.get_help() + "\n")
            raise SystemExit(INPUT_ERROR_STATUS) from None
        refuse(usage_message(error.format_message()))
    except typer.Abort:
        sys.stderr.write("aborted\n")
        raise SystemExit(INTERRUPTED_STATUS) from None
    except OSError as error:  # a file the command reads or writes: a folder where a file is wanted, no permission
        if error.filename is None:
            raise
        names = " -> ".join(str(name) for name in (error.filename, error.filename2) if name is not None)
        refuse(f"{names}: {error.strerror or error}")
    except WorkersLost as error:  # not bad input: the machine lost the worker processes
        remove_empty_folders_made()
        sys.stderr.write(f"error: {error}\n")
        raise SystemExit(1) from None
    except MemoryError as error:  # options that ask for more than the machine holds (episodes, seeds, ...)
        reason = str(error) or "an allocation failed"
        error.__traceback__ = None  # its frames hold what was allocated: free it before the message is made
        refuse(f"out of memory: {reason}; ask for less (fewer episodes, seeds or resamples) or use a machine with "
               "more memory")
    return status if isinstance(status, int) else 0


PYDANTIC_WORDING = {
    "Value error, ": "",
    "Input should be a valid integer, unable to parse string as an integer":
        "expected an integer written in full (1000000, not 1e6 or 1.5)",
    "Input should be a valid number, unable to parse string as a number": "expected a number",
}
"""What typer's parameter coercion (pydantic) says, and what the ``error:`` line says instead."""


def usage_message(message: str) -> str:
    """A usage error's message without pydantic's wording (:data:`PYDANTIC_WORDING`)."""
    for wording, plain in PYDANTIC_WORDING.items():
        message = message.replace(wording, plain)
    return message


def refuse_empty_arguments(argv: list[str]) -> None:
    """McrlInputError for an empty argument: no option or argument of mcrl takes one, and a path given as ``''``
    would be read as the current folder (``evaluate ''`` read the folder ``.`` as a log)."""
    for i, arg in enumerate(argv):
        if arg == "":
            option = argv[i - 1] if i > 0 and argv[i - 1].startswith("-") else None
            raise McrlInputError(f"{option} is empty: give it a value" if option else
                                 f"the argument after {argv[i - 1]!r} is empty: give a value" if i else
                                 "the command is empty: give one (mcrl --help lists them)")


def refuse_repeated_options(group, argv: list[str]) -> None:
    """McrlInputError for an option that takes one value given twice, under one name or two (``simulate
    --behavior stick20 --policy uniform``; ``--stream --no-stream``): click keeps the last one silently."""
    command = group.commands.get(argv[0]) if argv and hasattr(group, "commands") else None
    if command is None:
        return
    single = {name: param for param in command.params  # typer's options (its own click's, so no isinstance)
              if param.param_type_name == "option" and not param.multiple and not param.count
              for name in (*param.opts, *param.secondary_opts)}
    given: dict[str, str] = {}
    args = iter(argv[1:])
    for arg in args:
        if arg == "--":
            return
        name, has_value = arg.split("=", 1)[0], "=" in arg
        param = single.get(name)
        if param is None:
            continue
        if param.name in given:
            first = given[param.name]
            raise McrlInputError(f"{first} and {name} are one option, given twice: give it once" if first != name
                                 else f"{name} is given twice: give it once")
        given[param.name] = name
        if not param.is_flag and not has_value:
            next(args, None)  # its value, which may look like an option


def refuse(message: str) -> None:
    """The ``error:`` line and status 2, after removing the folders the options made for a command that did not
    run."""
    remove_empty_folders_made()
    fail(message)


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` in the main thread while a command runs (the handler is put back after)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> None:
    """The ``mcrl`` program: bad input exits with status 2 and one ``error:`` line; bugs keep their traceback.

    Python warnings raised by the libraries (Gymnasium's deprecation notices, ...) are held back and printed
    as ``warning:`` lines at the end, except after bad input, whose output is the ``error:`` line alone.
    """
    args = sys.argv[1:] if argv is None else [str(a) for a in argv]
    with warnings.catch_warnings(record=True) as caught, invoked_as(shlex.join(["mcrl", *args])), \
            sigterm_as_interrupt():
        try:
            status = run(args)
        except SystemExit as exit_request:
            if exit_request.code != INPUT_ERROR_STATUS:
                show_warnings(caught)
            raise
        except BaseException:
            show_warnings(caught)
            raise
    show_warnings(caught)
    raise SystemExit(status)


