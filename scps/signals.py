"""SIGINT and SIGTERM as exceptions, held back while a file's bytes are half-written.

The ``scps`` command turns SIGTERM into :class:`Terminated` (a ``KeyboardInterrupt``) so every
output is cleaned up as on Ctrl-C. Python runs a signal handler between any two bytecodes, so an
exception raised there can land inside a writer's bookkeeping (an MCAP chunk written but its
index not yet): code that must not be cut (:class:`record.logs.logfile.LogWriter`) runs inside
:func:`deferred`, and a signal arriving there is raised when the block ends.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like SIGINT's KeyboardInterrupt so that every output is cleaned up."""


_depth = 0
_pending: int | None = None


def _raise_for(signum: int) -> None:
    if signum == signal.SIGTERM:
        raise Terminated
    raise KeyboardInterrupt


def handler(signum: int, frame: FrameType | None) -> None:
    """The handler the command installs for SIGINT and SIGTERM."""
    global _pending
    if _depth:
        _pending = signum
        return
    _raise_for(signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Hold a SIGINT/SIGTERM that arrives inside the block; raise it when the block ends."""
    global _depth, _pending
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if not _depth and _pending is not None:
            signum, _pending = _pending, None
            _raise_for(signum)
