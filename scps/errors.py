"""The one exception type the command line turns into a clean error message."""


class ScpsError(ValueError):
    """Bad input from the user: a file, option or value that cannot be used.

    The ``scps`` command prints its message on one line and exits non-zero; library callers
    can catch it as a ``ValueError``.
    """
