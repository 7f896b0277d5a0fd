"""Choosing which logged steps to replay: the ``--episodes`` syntax and ragged-column slicing.

Selection syntax (``scps replay LOG --episodes SEL``): a comma-separated list of episode numbers
(the ``episode`` field of the log) and inclusive ranges ``A-B``, e.g. ``0,3,5-9``; spaces are
ignored and ``all`` selects every finished episode. Every selected episode must be in the log
and the selection must not be empty. The selected steps keep the log's order whatever the order
of the list.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from record.logs.schema import RAGGED_COLUMNS
from scps.errors import FieldError, ScpsError

Columns = dict[str, np.ndarray]
IndexArray = NDArray[np.intp]

_ITEM = re.compile(r"^(\d+)(?:-(\d+))?$")


#: the most episodes a selection may name (a log holds at most 1000: RunConfig.episodes), and
#: the largest episode number (episodes are numbered from 0)
MAX_SELECTED = 100_000
MAX_EPISODE_NUMBER = MAX_SELECTED - 1


def parse_episodes(text: str | None) -> tuple[int, ...] | None:
    """Parse an ``--episodes`` selection.

    Args:
        text: e.g. ``"0,3,5-9"``; None or ``"all"`` for every episode.

    Returns:
        The selected episode numbers, sorted and unique; None for every episode.

    Raises:
        ScpsError: bad syntax, a range A-B with A > B, an empty selection, more than
            :data:`MAX_SELECTED` episodes or a number above :data:`MAX_EPISODE_NUMBER`.
    """
    if text is None or text.strip().lower() == "all":
        return None
    chosen: set[int] = set()
    count = 0
    for item in text.replace(" ", "").split(","):
        if not item:
            continue
        match = _ITEM.match(item)
        if match is None:
            raise FieldError("episodes", f": cannot parse {item!r} in {text!r}; expected a "
                             "list like 0,3,5-9 (numbers and inclusive ranges A-B) or 'all'")
        first = int(match.group(1))
        last = int(match.group(2)) if match.group(2) is not None else first
        if last < first:
            raise FieldError("episodes", f": empty range {item!r} (start after end)")
        count += last - first + 1
        if count > MAX_SELECTED or last > MAX_EPISODE_NUMBER:
            raise FieldError("episodes", f": {text!r} selects more than {MAX_SELECTED} episodes "
                             f"or names an episode above {MAX_EPISODE_NUMBER}")
        chosen.update(range(first, last + 1))
    if not chosen:
        raise FieldError("episodes", f": the selection {text!r} selects no episode")
    return tuple(sorted(chosen))


def format_episodes(episodes: Iterable[int]) -> str:
    """Compact text of episode numbers, the inverse of :func:`parse_episodes` (``0-2,5``)."""
    runs: list[list[int]] = []
    for value in sorted({int(e) for e in episodes}):
        if runs and value == runs[-1][1] + 1:
            runs[-1][1] = value
        else:
            runs.append([value, value])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def take_steps(columns: Mapping[str, np.ndarray], rows: Sequence[int] | IndexArray) -> Columns:
    """Take the given step rows of log columns, ragged scene columns included.

    Args:
        columns: log step columns (layout of ``record.logs.logread.read_columns``): per-step arrays
            (T, ...) and the ragged ``scene_*`` vehicle arrays (sum(scene_count),).
        rows: (M,) step indices into the T steps, in any order, repeats allowed.

    Returns:
        Columns of the M steps in the order of ``rows``, ragged columns regathered to match.
    """
    rows = np.asarray(rows, dtype=np.intp)
    counts = np.asarray(columns["scene_count"], dtype=np.intp)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
    taken_counts = counts[rows]
    new_starts = np.cumsum(taken_counts) - taken_counts
    vehicles = np.arange(int(taken_counts.sum()), dtype=np.intp)
    vehicles += np.repeat(starts[rows] - new_starts, taken_counts)
    return {name: values[vehicles] if name in RAGGED_COLUMNS else values[rows]
            for name, values in columns.items()}


def select_episodes(columns: Mapping[str, np.ndarray],
                    episodes: tuple[int, ...] | None) -> Columns:
    """The steps of the selected episodes, in log order.

    Args:
        columns: log step columns of T steps.
        episodes: episode numbers to keep (from :func:`parse_episodes`), None for all.

    Returns:
        Columns of the selected steps.

    Raises:
        ScpsError: the log has no finished episode, or a selected episode is not in it.
    """
    logged = np.asarray(columns.get("episode", np.zeros(0, dtype=np.uint32)))
    if logged.size == 0:
        raise ScpsError("the log holds no finished episode")
    if episodes is None:
        return dict(columns)
    present = set(np.unique(logged).tolist())
    missing = [e for e in episodes if e not in present]
    if missing:
        raise FieldError("episodes", f": episode(s) {format_episodes(missing)} not in the log "
                         f"(it has {format_episodes(present)})")
    return take_steps(columns, np.flatnonzero(np.isin(logged, episodes)))
