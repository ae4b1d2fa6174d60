"""The one exception type users see: a single line that names what is wrong and where."""


class McrlInputError(ValueError):
    """Bad input from a user: an option, a file, a column, a policy or an environment.

    The message is one line that names the thing at fault (option, column, row, episode, state). The CLI prints it
    as ``error: <message>`` and exits with status 2, without a traceback.
    """
