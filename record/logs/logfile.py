"""Writing SCPS MCAP logs (:class:`LogWriter`); :mod:`record.logs.logread` reads them.

One file holds one (configuration, experiment): the ``scps.run`` metadata record, then per
finished episode its ``/scps/step`` messages (one per policy step), its ``/scps/episode_scene``
message and its ``/scps/episode`` message, each flushed as a zstd chunk of its own. A writer
killed at any moment therefore leaves a file whose finished episodes are intact; the reader
reports the torn tail as incomplete.

The episode and scene messages repeat the episode's steps as typed columns (``Column`` records
holding little-endian arrays, :func:`encode_column`): the reader loads a whole log from those
alone, which is what makes analysis fast. Which fields there are, and how each is laid out as a
column, is the field table of :mod:`record.logs.schema`.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from record.logs import schema, view
from scps import signals
from scps.errors import ScpsError
from scps.outputs import (
    check_name_fits,
    claim_exclusive,
    is_temporary,
    name_max,
    new_file_mode,
    temporary_affixes,
)

PARTIAL_SUFFIX = ".partial"
_CHUNK_SIZE = 64 * 1024 * 1024  # bytes; never reached by one episode: chunks end at flush()

def partial_path(path: Path) -> Path:
    """The name a log has while it is being written: ``<path>.partial``."""
    return path.with_name(path.name + PARTIAL_SUFFIX)


class LogError(ScpsError):
    """A file that is not a readable SCPS log of a supported schema version."""


# ----------------------------------------------------------------------------------- columns
def encode_column(name: str, values: np.ndarray) -> Any:
    """One ``Column`` message holding ``values`` as little-endian bytes."""
    arr = np.ascontiguousarray(values)
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    arr = arr.astype(dtype, copy=False)
    return schema.Column(name=name, dtype=arr.dtype.str, shape=list(arr.shape), data=arr.tobytes())


def decode_column(column: Any) -> np.ndarray:
    """The array of a ``Column`` message (read-only view on its bytes)."""
    return np.frombuffer(column.data, dtype=np.dtype(column.dtype)).reshape(tuple(column.shape))


# ----------------------------------------------------------------------------------- writing
@dataclass
class EpisodeRecord:
    """Everything logged for one finished episode, as arrays over its T steps.

    Attributes:
        columns: step columns: every column of ``record.logs.schema.COLUMNS``, laid out as its
            field's :class:`record.logs.schema.Kind` says (scalars (T,), per-action (T, K),
            ``observation`` (T, *obs_shape), ragged per-vehicle scene columns
            (sum(scene_count),)). Their order is the order they are written in.
        summary: the Episode message's summary fields (``record.logs.schema.SUMMARY_FIELDS``).
    """

    columns: dict[str, np.ndarray]
    summary: dict[str, Any] = field(default_factory=dict)


def _check_columns(columns: Mapping[str, np.ndarray]) -> None:
    missing = [name for name in schema.COLUMNS if name not in columns]
    if missing:
        raise ValueError(f"episode record lacks the step column(s) {', '.join(missing)}")


def _step_messages(columns: Mapping[str, np.ndarray]) -> Iterator[Any]:
    """The Step messages of an episode's columns, built field by field from the table (each
    column turned into Python values once per episode, then indexed per step)."""
    counts = columns[schema.SCENE_COUNT]
    offsets = np.concatenate([[0], np.cumsum(counts.astype(np.int64))]).tolist()
    step_fields = schema.fields_of(schema.Kind.STEP, schema.Kind.ACTION, schema.Kind.OBSERVATION,
                                   schema.Kind.SCENE)
    scene_fields = schema.fields_of(schema.Kind.VEHICLE, schema.Kind.SCENE_STEP,
                                    schema.Kind.SCENE_ROW)
    values_of: dict[str, list[Any]] = {}
    shapes: dict[str, list[int]] = {}
    for f in step_fields:
        if f.kind is schema.Kind.OBSERVATION:
            column = columns[f.name]
            values_of[f.name] = column.reshape(len(column), -1).tolist()
            shapes[f.name] = list(column.shape[1:])
        elif f.kind is not schema.Kind.SCENE:
            values_of[f.name] = columns[f.name].tolist()
    scene_of = {f.name: columns[f"{schema.SCENE_PREFIX}{f.name}"].tolist() for f in scene_fields}
    vehicle = {f.name for f in scene_fields if f.kind is schema.Kind.VEHICLE}
    for t in range(len(counts)):
        values: dict[str, Any] = {}
        for f in step_fields:
            if f.kind is schema.Kind.SCENE:
                lo, hi = offsets[t], offsets[t + 1]
                values[f.name] = schema.Scene(**{
                    name: (column[lo:hi] if name in vehicle else column[t])
                    for name, column in scene_of.items()})
            elif f.kind is schema.Kind.OBSERVATION:
                values[f.name] = schema.Tensor(values=values_of[f.name][t], shape=shapes[f.name])
            else:
                values[f.name] = values_of[f.name][t]
        yield schema.Step(**values)


class LogWriter:
    """Context manager writing one SCPS log; the file gets its final name only when complete.

    Example::

        with LogWriter(path, run_metadata) as log:
            for record in episodes:
                log.write_episode(record)
            log.mark_complete()

    While open, the data goes to ``<path>.partial``, held under an exclusive lock
    (:func:`scps.outputs.claim_exclusive`): a second writer of the same output fails at once.
    ``mark_complete()`` plus a clean exit renames it to ``path``. An exception inside the block
    finishes the partial file (so it stays readable) and leaves it under the ``.partial`` name.
    A writer never replaces an existing ``path``: it refuses to start (or to rename) if one
    exists.

    A ``.partial`` left by an earlier, stopped run keeps its finished episodes until this run
    has more: the new episodes go to a hidden temporary file beside it (locked, created with
    ``O_EXCL``) that replaces the old ``.partial`` in one rename once it holds more finished
    episodes than the old one (or when the log is complete). Stopped before that, the new file
    is deleted and the old ``.partial`` stays as it was. A run stopped by an error or a signal
    before its first episode leaves no ``.partial``. A symlink or a non-regular file at the
    ``.partial`` name is refused (never written through).

    Raises:
        ScpsError: on entry, ``path`` exists or another process writes its ``.partial``.
    """

    def __init__(self, path: Path, run_metadata: Mapping[str, str], *, dt_s: float = 1.0,
                 view: bool = True) -> None:
        self.path = Path(path)
        self._view = view
        self.partial = partial_path(self.path)
        check_name_fits(self.partial)
        self._metadata = {"schema_version": str(schema.SCHEMA_VERSION), **run_metadata}
        self._dt_ns = round(dt_s * 1e9)
        self._time_ns = 0
        self._complete = False

    def __enter__(self) -> LogWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._claim = claim_exclusive(self.partial)
        if self.path.exists():
            self._claim.close()
            raise ScpsError(f"output {self.path} exists (written meanwhile by another "
                            "process?); refusing to overwrite it")
        self._written = 0
        self._kept = finished_episodes(self.partial)
        _remove_stale_temporaries(self.partial)
        self._temporary: Path | None = None
        if self._kept:
            self._temporary, self._stream = _locked_temporary(self.partial)
        else:
            self._claim.truncate(0)
            self._stream = self._claim
        self._writer = Writer(self._stream, chunk_size=_CHUNK_SIZE,
                              compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="scps", library=f"scps-log v{schema.SCHEMA_VERSION}")
        self._channels = {}
        for topic, message in ((schema.STEP_TOPIC, "Step"), (schema.SCENE_TOPIC, "SceneColumns"),
                               (schema.EPISODE_TOPIC, "Episode")):
            schema_id = self._writer.register_schema(
                name=f"{schema.PACKAGE}.{message}", encoding="protobuf",
                data=schema.file_descriptor_set(message))
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id)
        if self._view:  # the road view (record.logs.view), registered after the SCPS channels
            view_schema = self._writer.register_schema(
                name=view.SCHEMA_NAME, encoding="protobuf", data=view.file_descriptor_set())
            for topic in view.TOPICS:
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding="protobuf", schema_id=view_schema)
        self._writer.add_metadata(schema.RUN_METADATA, dict(self._metadata))
        self._writer.flush()
        self._stream.flush()
        return self

    def write_episode(self, record: EpisodeRecord) -> None:
        """Append one finished episode and flush it to disk, as four chunks.

        First the step messages, then the road view (:mod:`record.logs.view`, unless disabled), then
        a ``SceneColumns`` message (the ragged per-vehicle scene columns), then the ``Episode``
        message (summary and every other step column), which marks the episode complete. Fast
        readers skip the step and view chunks without decompressing them, and the scene chunks
        unless they need scenes; an episode whose episode message is missing (a kill in between)
        reads as incomplete.
        """
        _check_columns(record.columns)
        with signals.deferred():  # a signal mid-episode would leave a chunk without its index
            self._write_episode(record)
            self._written += 1
            if self._temporary is not None and self._written > self._kept:
                self._take_partial_name()

    def _take_partial_name(self) -> None:
        """Rename the temporary file over the old ``.partial`` (which had fewer episodes)."""
        assert self._temporary is not None
        os.replace(self._temporary, self.partial)
        self._temporary = None
        self._claim.close()
        self._claim = self._stream

    def _write_episode(self, record: EpisodeRecord) -> None:
        last_ns = self._time_ns
        for sequence, message in enumerate(_step_messages(record.columns)):
            last_ns = self._time_ns + sequence * self._dt_ns
            self._writer.add_message(self._channels[schema.STEP_TOPIC], log_time=last_ns,
                                     data=message.SerializeToString(), publish_time=last_ns,
                                     sequence=sequence)
        self._writer.flush()
        if self._view:
            times = [self._time_ns + t * self._dt_ns for t in range(len(record.columns["step"]))]
            for topic, time_ns, data in view.episode_messages(record.columns, times):
                self._writer.add_message(self._channels[topic], log_time=time_ns, data=data,
                                         publish_time=time_ns)
            self._writer.flush()
        number = int(record.summary["episode"])
        scene = schema.SceneColumns(episode=number, columns=[
            encode_column(name, values) for name, values in record.columns.items()
            if name in schema.RAGGED_COLUMNS])
        self._add(schema.SCENE_TOPIC, scene, last_ns, number)
        self._writer.flush()
        episode = schema.Episode(**record.summary, columns=[
            encode_column(name, values) for name, values in record.columns.items()
            if name not in schema.RAGGED_COLUMNS])
        self._add(schema.EPISODE_TOPIC, episode, last_ns, number)
        self._time_ns = last_ns + self._dt_ns
        self._writer.flush()
        self._stream.flush()

    def _add(self, topic: str, message: Any, time_ns: int, sequence: int) -> None:
        self._writer.add_message(self._channels[topic], log_time=time_ns,
                                 data=message.SerializeToString(), publish_time=time_ns,
                                 sequence=sequence)

    def mark_complete(self) -> None:
        """Declare every planned episode written; the file is renamed on exit."""
        self._complete = True

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        with signals.deferred():
            self._finish(exc_type)

    def _finish(self, exc_type: type[BaseException] | None) -> None:
        try:
            self._writer.finish()
            self._stream.flush()
            if exc_type is None and self._complete:
                os.fsync(self._stream.fileno())
                if self._temporary is not None:
                    self._take_partial_name()
                if self.path.exists():
                    raise ScpsError(f"output {self.path} appeared while recording; the new log "
                                    f"is kept as {self.partial}")
                self.partial.replace(self.path)
        finally:
            if self._temporary is not None:  # fewer episodes than the old .partial: keep that
                self._temporary.unlink(missing_ok=True)
            elif exc_type is not None and self._written == 0 and not self._complete:
                self.partial.unlink(missing_ok=True)  # stopped before any episode: no file
            self._stream.close()
            self._claim.close()


def finished_episodes(partial: Path) -> int:
    """How many finished episodes a (``.partial``) log holds; 0 if it is empty or unreadable."""
    from record.logs.logread import read_log

    try:
        if partial.stat().st_size == 0:
            return 0
        return len(read_log(partial, check_data_crc=False, scenes=False).episodes)
    except (OSError, ScpsError):
        return 0


def _temporary_names(partial: Path) -> tuple[str, str]:
    """(prefix, suffix) of the temporary files a writer of ``partial`` makes."""
    return temporary_affixes(partial.name, name_max(partial.parent))


def _locked_temporary(partial: Path) -> tuple[Path, BinaryIO]:
    """A new hidden file beside ``partial`` (``O_EXCL``), opened and exclusively locked."""
    import fcntl
    import tempfile

    prefix, suffix = _temporary_names(partial)
    fd, name = tempfile.mkstemp(dir=partial.parent, prefix=prefix, suffix=suffix)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.fchmod(fd, new_file_mode())
    return Path(name), os.fdopen(fd, "r+b")


def _remove_stale_temporaries(partial: Path) -> None:
    """Delete the temporary files of writers of ``partial`` that were killed (the caller holds
    ``partial``'s lock, so no writer of it is running)."""
    prefix, suffix = _temporary_names(partial)
    for candidate in partial.parent.glob(f"{glob.escape(prefix)}*{suffix}"):
        if is_temporary(candidate.name) and len(candidate.name) == len(prefix) + 8 + len(suffix):
            candidate.unlink(missing_ok=True)
