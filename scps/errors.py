"""The one exception type the command line turns into a clean error message."""

import os
from collections.abc import Callable, Mapping
from typing import TypeVar

T = TypeVar("T")

#: the largest text file (profile, environment, grid, manifest) a command reads, in bytes: far
#: above any real one, so a path such as /dev/zero or a huge file is refused, not read to the end
MAX_USER_FILE_BYTES = 16 * 1024 * 1024


class ScpsError(ValueError):
    """Bad input from the user: a file, option or value that cannot be used.

    The ``scps`` command prints its message on one line and exits non-zero; library callers
    can catch it as a ``ValueError``.
    """


class FieldError(ScpsError):
    """A bad value of one named field: a configuration dataclass's field or a function's argument.

    Library code names the field (``FieldError("episodes", "must be in 1..1000, got 0")`` reads
    "episodes must be in 1..1000, got 0"); the ``scps`` command reports the same problem under
    the flag that set the field ("--episodes must be ...", :meth:`for_name`).

    A problem that refers to other fields writes them ``{name}`` and lists them in ``refs``;
    they are named like the field itself.

    Attributes:
        field: the field or argument name.
        problem: the rest of the message (starting with ":" or a word).
        refs: other fields the problem names as ``{name}``.
    """

    def __init__(self, field: str, problem: str, refs: tuple[str, ...] = ()) -> None:
        self.field = field
        self.problem = problem
        self.refs = refs
        super().__init__(self.renamed({}))

    def renamed(self, names: Mapping[str, str]) -> str:
        """The message with every field called ``names.get(field, field)`` (e.g. its flag)."""
        problem = self.problem
        for ref in self.refs:
            problem = problem.replace("{" + ref + "}", names.get(ref, ref))
        name = names.get(self.field, self.field)
        return f"{name}{'' if problem.startswith(':') else ' '}{problem}"


def read_user_file(path: str | os.PathLike[str], what: str, parse: Callable[[str], T],
                   syntax: str) -> T:
    """Read and parse a user-supplied text file, turning every failure into one ScpsError.

    Args:
        path: the file.
        what: what the file is, for the message (e.g. "grid file").
        parse: text -> value; may raise ValueError (json and tomllib decode errors are).
        syntax: the expected syntax, for the message (e.g. "TOML").

    Raises:
        ScpsError: "<what> '<path>' does not exist" / "cannot be read" / "is not valid <syntax>".
    """
    try:
        text = read_small_file(path, what).decode("utf-8")
    except FileNotFoundError:
        raise ScpsError(f"{what} {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ScpsError(f"{what} {str(path)!r} cannot be read: {err}") from None
    try:
        return parse(text)
    except ValueError as err:
        raise ScpsError(f"{what} {str(path)!r} is not valid {syntax}: {err}") from None
    except RecursionError:
        raise ScpsError(f"{what} {str(path)!r} is nested too deeply") from None


def read_small_file(path: str | os.PathLike[str], what: str,
                    max_bytes: int = MAX_USER_FILE_BYTES) -> bytes:
    """The bytes of a user-supplied regular file of at most ``max_bytes`` bytes.

    Opened without blocking, so a FIFO (or a device) never hangs the command: anything that is
    not a regular file is refused, and so is a file larger than ``max_bytes`` (checked before
    reading it, and again while reading, in case it grows).

    Raises:
        FileNotFoundError: no such file.
        ScpsError: not a regular file, or larger than ``max_bytes``.
        OSError: it cannot be read.
    """
    import stat

    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(info.st_mode) else
                    "a device" if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode) else
                    "not a regular file")
            raise ScpsError(f"{what} {str(path)!r} is {kind}; give a regular file")
        os.set_blocking(fd, True)
        data = handle.read(max_bytes + 1) if info.st_size <= max_bytes else b""
        if info.st_size > max_bytes or len(data) > max_bytes:
            raise ScpsError(f"{what} {str(path)!r} is larger than {max_bytes} bytes, the most a "
                            f"{what} may have")
    return data
