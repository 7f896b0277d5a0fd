"""The file layout of a results dataset directory (:mod:`analyze.dataset`), without heavy imports.

``scps analyze`` decides with :func:`find_dataset` whether its paths name logs or a dataset
before it imports pandas and pyarrow, so that bad paths fail fast.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from scps.errors import ScpsError

MANIFEST = "manifest.json"
STEPS_FILE, EPISODES_FILE, RUNS_FILE = "steps.parquet", "episodes.parquet", "runs.parquet"
DATA_FILES = (STEPS_FILE, EPISODES_FILE, RUNS_FILE)


def is_dataset(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a ``manifest.json`` file or a directory holding a dataset file."""
    path = Path(path)
    if path.is_file():
        return path.name == MANIFEST
    return path.is_dir() and any((path / name).exists() for name in (MANIFEST, *DATA_FILES))


def find_dataset(paths: Sequence[str | os.PathLike[str]]) -> Path | None:
    """The results dataset directory named by ``paths``, or None when they name logs.

    Raises:
        ScpsError: a dataset given together with other paths.
    """
    marked = [Path(p) for p in paths if is_dataset(p)]
    if not marked:
        return None
    if len(paths) > 1:
        raise ScpsError(f"{marked[0]} is a results dataset: analyse it on its own, not together "
                        "with other paths")
    return marked[0].parent if marked[0].is_file() else marked[0]
