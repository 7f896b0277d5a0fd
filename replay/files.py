"""Output files that appear under their final name only once complete."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from scps.errors import ScpsError

PARTIAL_SUFFIX = ".partial"


def check_writable(path: Path) -> None:
    """Raise ScpsError unless ``path`` could be created: its directory exists, and it is not a
    directory itself."""
    if path.is_dir():
        raise ScpsError(f"{path}: is a directory, expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ScpsError(f"{path}: directory {parent} does not exist")


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """Yield a temporary name next to ``path``; rename it to ``path`` when the block succeeds.

    On an exception (or an interrupt) the temporary file is deleted and ``path`` is left as it
    was, so a half-written output never looks complete.

    Args:
        path: the final file name.

    Raises:
        ScpsError: the directory does not exist or ``path`` is a directory.
    """
    check_writable(path)
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    try:
        yield partial
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_output`)."""
    with atomic_output(path) as partial:
        partial.write_text(text, encoding="utf-8")
