"""The exceptions users see: a single line that names what is wrong and where."""


class McrlInputError(ValueError):
    """Bad input from a user: an option, a file, a column, a policy or an environment.

    The message is one line that names the thing at fault (option, column, row, episode, state). The CLI prints it
    as ``error: <message>`` and exits with status 2, without a traceback.
    """


class WorkersLost(RuntimeError):
    """The worker processes of a parallel run died in every attempt at a task (killed, out of memory): not bad
    input, and not a bug of the task. The CLI prints it as ``error: <message>`` and exits with status 1."""


def first_line(error: BaseException) -> str:
    """The first non-blank line of an exception's message, or "" if it has none."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else ""


def error_first_line(error: BaseException) -> str:
    """The first line of an exception's message (its type's name if empty), for a one-line error."""
    return first_line(error) or type(error).__name__
