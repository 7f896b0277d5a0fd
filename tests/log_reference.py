"""Reference readers of SCPS logs for the tests: slow, plain, built on the mcap library alone.

:func:`read_log_plain` and :func:`read_columns_plain` read what :func:`record.logs.logread.read_log`
and :func:`record.logs.logread.read_columns` read, through ``mcap.stream_reader`` record objects
instead of the fast reader's own record walk; :func:`iter_steps` decodes the ``/scps/step``
messages one by one, the human-readable copy that the columns are compared against.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from record.logs import schema
from record.logs.logfile import LogError
from record.logs.logread import RawLog, _check_version


def _records(path: Path) -> Iterator[Any]:
    """Yield the file's records through the plain mcap StreamReader."""
    with path.open("rb") as handle:
        reader = StreamReader(handle, validate_crcs=True)
        yield from reader.records


def _metadata(path: Path, meta: Metadata | None) -> dict[str, str]:
    if meta is None:
        raise LogError(f"{path}: not an SCPS log (no '{schema.RUN_METADATA}' metadata record)")
    return _check_version(path, dict(meta.metadata))


def _scan(path: Path, *, want_steps: bool) -> Iterator[tuple[str, Any]]:
    """Yield ("meta", dict) first, then ("step" | "scene" | "episode", bytes), then ("end", torn)."""
    channels: dict[int, str] = {}
    meta_sent = False
    torn = False
    try:
        for record in _records(path):
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Metadata) and record.name == schema.RUN_METADATA:
                meta_sent = True
                yield "meta", _metadata(path, record)
            elif isinstance(record, Message):
                if not meta_sent:
                    yield "meta", _metadata(path, None)
                topic = channels.get(record.channel_id)
                if topic == schema.EPISODE_TOPIC:
                    yield "episode", record.data
                elif topic == schema.SCENE_TOPIC:
                    yield "scene", record.data
                elif want_steps and topic == schema.STEP_TOPIC:
                    yield "step", record.data
                elif topic == schema.STEP_TOPIC:
                    yield "step", b""
    except LogError:
        raise
    except Exception as err:  # noqa: BLE001 - whatever the mcap library raises on a bad tail
        if not meta_sent:
            raise LogError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") \
                from None
        torn = True
    if not meta_sent:
        yield "meta", _metadata(path, None)
    yield "end", torn


def read_log_plain(path: str | Path) -> RawLog:
    """Read a log with the plain mcap library (slow; the reference for ``read_log``).

    Lenient: any unreadable tail after the metadata counts as truncation (it cannot tell a torn
    tail from corruption; ``read_log`` can).

    Raises:
        LogError: missing file, not MCAP, not an SCPS log, unsupported schema version.
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    metadata: dict[str, str] = {}
    episodes: list[Any] = []
    scenes: list[Any] = []
    scene: Any = None
    pending = 0
    torn = False
    for kind, payload in _scan(path, want_steps=False):
        if kind == "meta":
            metadata = payload
        elif kind == "step":
            pending += 1
        elif kind == "scene":
            scene = schema.SceneColumns.FromString(payload)
        elif kind == "episode":
            episodes.append(schema.Episode.FromString(payload))
            scenes.append(scene if scene is not None and scene.episode == episodes[-1].episode
                          else None)
            pending, scene = 0, None
        else:
            torn = payload
    return RawLog(path, metadata, episodes, pending, torn, scenes)


def read_columns_plain(path: str | Path) -> tuple[RawLog, dict[str, np.ndarray]]:
    """``read_columns`` through :func:`read_log_plain`, concatenating with plain numpy."""
    contents = read_log_plain(path)
    per_episode = [{name: np.asarray(values) for name, values in columns.items()}
                   for columns in contents.episode_columns()]
    if not per_episode:
        return contents, {}
    return contents, {name: np.concatenate([c[name] for c in per_episode])
                      for name in per_episode[0]}


def iter_steps(path: str | Path) -> Iterator[Any]:
    """Decode every ``/scps/step`` message of a log, one by one, in file order.

    Steps of an unfinished episode at a torn tail are included; check ``is_last`` / the episode
    messages to tell them apart.
    """
    for kind, payload in _scan(Path(path), want_steps=True):
        if kind == "step":
            yield schema.Step.FromString(payload)
