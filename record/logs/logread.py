"""Finding SCPS MCAP logs (:func:`find_logs`) and reading them fast and strictly (:func:`read_log`).

:func:`read_log` reads the ``scps.run`` metadata and the finished episodes' ``Episode`` (and
``SceneColumns``) messages, whose typed ``Column`` records hold every step, walking the MCAP
records itself over one ``bytes`` buffer instead of going through ``mcap.stream_reader`` record
objects, which is what makes loading fast (chunks holding only step messages are skipped
without decompression, by their message indexes). :func:`read_columns` adds the step columns
concatenated over the episodes, :func:`episode_records` the episodes as they were written.
``tests/log_reference.py``, built on the mcap library alone, is the reference the tests compare
it with.

It separates the two ways a file can end early, which the plain reader reports alike:

* **torn tail** (a writer killed, or still running): the file stops at or inside its last
  record, or has no footer. Every complete record before the tear is used;
  :attr:`RawLog.truncated` is True.
* **corruption**: a record that is complete but wrong (chunk CRC, data-section CRC,
  summary CRC, undecodable compression or protobuf, malformed records inside a chunk, episode
  columns of the wrong size, bytes after the footer). A file that ends with the closing magic
  is complete by definition (a tear only shortens a file), so in it a record that overruns the
  end, or records that never reach the footer, are corruption too. That raises
  :class:`record.logs.logfile.LogError` naming the file and the byte offset: a corrupt file never
  yields a silent partial result.

Missing files, files that are not MCAP, MCAP files without the ``scps.run`` metadata record, and
SCPS logs of another schema version raise ``LogError``. Channels, schemas and messages of topics
this reader does not know are skipped (forward compatibility: a later version may add a topic,
as this one added the road view, without older readers refusing its logs).
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from collections.abc import Collection, Iterable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from record.logs import schema, view
from record.logs.logfile import PARTIAL_SUFFIX, EpisodeRecord, LogError, decode_column
from record.sim.scenes import ego_lanes
from scps.errors import ScpsError
from scps.outputs import is_temporary
from scps.pools import thread_pool

MAGIC = b"\x89MCAP0\r\n"
_FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_MESSAGE_INDEX, _METADATA, _DATA_END = 0x07, 0x0C, 0x0F
_TOPICS = (schema.STEP_TOPIC, schema.SCENE_TOPIC, schema.EPISODE_TOPIC)
_RECORD = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, crc
_MESSAGE_HEAD = 22  # channel id u16, sequence u32, log time u64, publish time u64
_ENTRY = struct.Struct("<QQ")  # a MessageIndex entry: log time, offset in the chunk
_FOOTER_SIZE = _RECORD.size + 20  # summary start u64, summary offset start u64, summary crc u32
_DATA_END_SIZE = _RECORD.size + 4  # data-section crc u32
#: Episode summary fields -> dtype, and the ragged step columns (their rows are vehicles, the
#: sum of ``scene_count``, not steps): both from the field table
SUMMARY_FIELDS = schema.SUMMARY_FIELDS
RAGGED_COLUMNS = schema.RAGGED_COLUMNS


class _TornError(Exception):
    """The buffer ends inside the record at byte ``offset``."""

    def __init__(self, offset: int) -> None:
        super().__init__(offset)
        self.offset = offset


class _CorruptError(Exception):
    """A complete record with wrong content."""


@dataclass
class RawLog:
    """One log file as read by :func:`read_log`.

    Attributes:
        path: the file.
        metadata: the ``scps.run`` record (str -> str).
        episodes: the finished episodes' decoded ``Episode`` messages, in file order.
        incomplete_steps: step messages after the last finished episode.
        truncated: the file has no (valid) footer: its writer was killed or is still running.
        scenes: each finished episode's SceneColumns message (None: not read; an entry is None
            where the episode has none).
    """

    path: Path
    metadata: dict[str, str]
    episodes: list[Any]
    incomplete_steps: int
    truncated: bool
    scenes: list[Any] | None = None

    def scene_messages(self) -> list[Any]:
        """The SceneColumns message of each finished episode (None where not read or absent:
        logs written before the scene columns had a message of their own keep them in the
        Episode message)."""
        if self.scenes is None:
            return [None] * len(self.episodes)
        return self.scenes

    @property
    def incomplete_episodes(self) -> int:
        """Started but unfinished episodes left out (0 or 1).

        1 when step messages follow the last finished episode, or when the file is truncated
        before all planned episodes (metadata ``episodes``) were written: a recorder keeps the
        episode it is simulating in memory until it ends, so a killed one loses exactly one.
        """
        torn_early = self.truncated and len(self.episodes) < self.planned_episodes
        return int(self.incomplete_steps > 0 or torn_early)

    @property
    def planned_episodes(self) -> int:
        """Episodes its recorder planned (metadata ``episodes``; 0 if the metadata is not
        usable: every command that uses it parses it and reports why)."""
        from record.logs import metadata as run_metadata

        try:
            return run_metadata.parse(self.metadata, self.path).config.episodes
        except LogError:
            return 0

    def completeness_note(self) -> str | None:
        """The one notice every command prints for a log that is not complete (None if it is)."""
        return completeness_note(self.path, len(self.episodes), self.planned_episodes,
                                 truncated=self.truncated, incomplete=self.incomplete_episodes)

    @property
    def steps(self) -> int:
        """Steps of the finished episodes."""
        return int(sum(e.length for e in self.episodes))

    def summaries(self) -> dict[str, np.ndarray]:
        """The episodes' summary fields (SUMMARY_FIELDS), each an (E,) array."""
        return {name: np.fromiter((getattr(e, name) for e in self.episodes), dtype=dtype,
                                  count=len(self.episodes))
                for name, dtype in SUMMARY_FIELDS.items()}

    def episode_columns(self) -> list[dict[str, np.ndarray]]:
        """Each finished episode's step columns, name -> read-only array (``EpisodeRecord``
        layout)."""
        return [{column.name: decode_column(column) for column in part.columns}
                for part in self._parts()]

    def columns(self, names: Collection[str] | None = None) -> dict[str, np.ndarray]:
        """Step columns of all finished episodes, concatenated (the layout of ``read_columns``).

        A column that logs of earlier writers lack is derived from theirs
        (:func:`upgrade_columns`), so readers never test for it.

        Args:
            names: columns to return (default all). Names the log lacks are left out.

        Returns:
            name -> (N, ...) array over the N steps (ragged scene columns: over the vehicles).

        Raises:
            LogError: a column whose size disagrees with the episode's length.
        """
        wanted = None if names is None else set(names)
        sources = set() if wanted is None else {
            source for name, (needs, _) in DERIVED_COLUMNS.items() if name in wanted
            for source in needs}
        read = None if wanted is None else wanted | sources
        return upgrade_columns(_concatenate_columns(self.path, self._parts(), read), wanted)

    def _parts(self) -> list[_Parts]:
        """Each finished episode's Column messages: its Episode's, then its SceneColumns'."""
        return [_Parts([*e.columns, *(scene.columns if scene is not None else ())], e.length)
                for e, scene in zip(self.episodes, self.scene_messages(), strict=True)]


#: step columns of the current layout that earlier writers did not log: name -> (the columns
#: it is derived from, the derivation); every column reader gets them through upgrade_columns
DERIVED_COLUMNS: dict[str, tuple[tuple[str, ...], Any]] = {
    "ego_lane": (("scene_count", "scene_ego", "scene_lane"), ego_lanes),
}


def upgrade_columns(columns: dict[str, np.ndarray], names: Collection[str] | None = None
                    ) -> dict[str, np.ndarray]:
    """``columns`` in the current layout: each :data:`DERIVED_COLUMNS` entry the log lacks is
    derived (where its sources were read), then only ``names`` are kept (default all)."""
    for name, (needs, derive) in DERIVED_COLUMNS.items():
        if name not in columns and (names is None or name in names) \
                and all(source in columns for source in needs):
            columns[name] = derive(columns)
    if names is None:
        return columns
    return {name: values for name, values in columns.items() if name in names}


def completeness_note(path: Path, finished: int, planned: int, *, truncated: bool,
                      incomplete: int) -> str | None:
    """The notice for a log that is truncated, or holds fewer finished episodes than planned
    (None for a complete log): the same words in analyze, verify and replay."""
    if not (truncated or incomplete or finished < planned):
        return None
    state = "truncated log" if truncated else "log"
    return (f"{path}: {state} with {finished} finished episode(s) of {planned} planned; "
            f"{incomplete} incomplete episode(s) left out")


@dataclass
class _Parts:
    """One episode's Column messages, from its Episode and SceneColumns messages."""

    columns: Sequence[Any]
    length: int


def _string(buf: bytes, offset: int, end: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buf, offset)
    stop = offset + 4 + size
    if stop > end:
        raise _CorruptError("string overruns its record")
    return buf[offset + 4:stop].decode("utf-8"), stop


def _string_map(buf: bytes, offset: int, end: int) -> dict[str, str]:
    (size,) = _U32.unpack_from(buf, offset)
    offset, stop = offset + 4, offset + 4 + size
    if stop > end:
        raise _CorruptError("map overruns its record")
    out: dict[str, str] = {}
    while offset < stop:
        key, offset = _string(buf, offset, stop)
        out[key], offset = _string(buf, offset, stop)
    return out


_LOCAL = threading.local()


def _zstd() -> Any:
    """This thread's zstd decompressor (they are not thread-safe)."""
    decompressor = getattr(_LOCAL, "zstd", None)
    if decompressor is None:
        import zstandard

        decompressor = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return decompressor


def _decompress(compression: str, data: bytes | memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        return bytes(_zstd().decompress(data, max_output_size=size))
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    raise _CorruptError(f"unsupported chunk compression {compression!r}")


class _Scanner:
    """State of one pass over a file's records."""

    def __init__(self, path: Path, want_scenes: bool = True) -> None:
        self.path = path
        self.want_scenes = want_scenes
        self.channels: dict[int, str] = {}
        self.metadata: dict[str, str] | None = None
        self.payloads: list[bytes] = []
        self.scene_payloads: list[bytes] = []
        self.pending = 0

    def need_metadata(self) -> None:
        if self.metadata is None:
            raise LogError(f"{self.path}: not an SCPS log (no '{schema.RUN_METADATA}' "
                           "metadata record)")

    def record(self, opcode: int, buf: bytes, body: int, end: int) -> None:
        """Handle one record found at top level or inside a chunk."""
        if opcode == _MESSAGE:
            self.need_metadata()
            (channel,) = _U16.unpack_from(buf, body)
            topic = self.channels.get(channel)
            if topic == schema.STEP_TOPIC:
                self.pending += 1
            elif topic == schema.EPISODE_TOPIC:
                self.payloads.append(buf[body + _MESSAGE_HEAD:end])
                self.pending = 0
            elif topic == schema.SCENE_TOPIC and self.want_scenes:
                self.scene_payloads.append(buf[body + _MESSAGE_HEAD:end])
        elif opcode == _CHANNEL:
            (channel,) = _U16.unpack_from(buf, body)
            self.channels[channel], _ = _string(buf, body + 4, end)
        # no check of Schema records: the messages of topics this reader does not know are skipped
        elif opcode == _METADATA:
            name, offset = _string(buf, body, end)
            if name == schema.RUN_METADATA:
                self.metadata = _check_version(self.path, _string_map(buf, offset, end))

    def chunk(self, buf: bytes, body: int, end: int,
              index: dict[int, tuple[int, int]] | None = None) -> None:
        """Decompress one chunk and handle the records inside.

        Args:
            buf: the file.
            body, end: the chunk record's content.
            index: channel id -> (start, count) of its (log time, offset) entries in ``buf``,
                from the MessageIndex records that follow the chunk; when it covers only known
                step / episode channels, the episode messages are read at their offsets and the
                step messages just counted. A chunk
                of step messages only (a writer that flushes the steps and the episode summary
                into separate chunks) is counted without being decompressed or CRC-checked.
        """
        if index and self.metadata is not None and all(
                self.channels.get(c) == schema.STEP_TOPIC for c in index):
            self.pending += sum(count for _, count in index.values())
            return  # only step messages: counted from the index, never decompressed
        if index and self.metadata is not None and all(
                self.channels.get(c) in view.TOPICS for c in index):
            return  # only the road view (record.logs.view), which readers ignore: never decompressed
        if index and self.metadata is not None and not self.want_scenes and all(
                self.channels.get(c) == schema.SCENE_TOPIC for c in index):
            return  # only scene columns, not wanted: never decompressed
        _, _, size, crc = _CHUNK_HEAD.unpack_from(buf, body)
        compression, offset = _string(buf, body + _CHUNK_HEAD.size, end)
        (length,) = struct.unpack_from("<Q", buf, offset)
        if offset + 8 + length > end:
            raise _CorruptError("chunk data overruns the chunk record")
        data = _decompress(compression, memoryview(buf)[offset + 8:offset + 8 + length], size)
        if len(data) != size or (crc and zlib.crc32(data) != crc):
            raise _CorruptError("chunk CRC or size mismatch")
        if index and self.metadata is not None and all(
                self.channels.get(c) in _TOPICS for c in index):
            self._indexed(data, buf, index)
        else:
            self._walk(data)

    def _indexed(self, data: bytes, buf: bytes, index: dict[int, tuple[int, int]]) -> None:
        offsets: dict[str, list[int]] = {schema.EPISODE_TOPIC: [], schema.SCENE_TOPIC: []}
        for channel, (start, count) in index.items():
            topic = self.channels[channel]
            if topic in offsets:
                offsets[topic] += [o for _, o in _ENTRY.iter_unpack(buf[start:start + 16 * count])]
        targets = {schema.EPISODE_TOPIC: self.payloads,
                   schema.SCENE_TOPIC: self.scene_payloads if self.want_scenes else None}
        for topic, starts in offsets.items():
            for start in sorted(starts):
                payload = _indexed_payload(data, start)
                destination = targets[topic]
                if destination is not None:
                    destination.append(payload)
        episodes = offsets[schema.EPISODE_TOPIC]
        steps = [(start, count) for channel, (start, count) in index.items()
                 if self.channels[channel] == schema.STEP_TOPIC]
        if not episodes:
            self.pending += sum(count for _, count in steps)
            return
        last = max(episodes)
        self.pending = sum(int(np.count_nonzero(
            np.frombuffer(buf, dtype="<u8", count=2 * count, offset=start)[1::2] > last))
            for start, count in steps)

    def _walk(self, data: bytes) -> None:
        step_channels = {c for c, topic in self.channels.items() if topic == schema.STEP_TOPIC}
        inner, stop = 0, len(data)
        while inner < stop:
            if inner + _RECORD.size > stop:
                raise _CorruptError("record header overruns its chunk")
            opcode, record_length = _RECORD.unpack_from(data, inner)
            body_start = inner + _RECORD.size
            inner = body_start + record_length
            if inner > stop:
                raise _CorruptError("record overruns its chunk")
            if (opcode == _MESSAGE and self.metadata is not None
                    and _U16.unpack_from(data, body_start)[0] in step_channels):
                self.pending += 1  # the hot path: a step message, counted and skipped
            else:
                self.record(opcode, data, body_start, inner)
                if opcode == _CHANNEL:
                    step_channels = {c for c, topic in self.channels.items()
                                     if topic == schema.STEP_TOPIC}


def _indexed_payload(data: bytes, start: int) -> bytes:
    """The payload of the message record at ``start`` of a decompressed chunk."""
    if start + _RECORD.size + 2 > len(data):
        raise _CorruptError("message index points outside its chunk")
    opcode, record_length = _RECORD.unpack_from(data, start)
    stop = start + _RECORD.size + record_length
    if opcode != _MESSAGE or stop > len(data):
        raise _CorruptError("message index points at no message")
    return data[start + _RECORD.size + _MESSAGE_HEAD:stop]


def _check_version(path: Path, metadata: dict[str, str]) -> dict[str, str]:
    version = metadata.get("schema_version", "")
    if version != str(schema.SCHEMA_VERSION):
        raise LogError(f"{path}: unsupported SCPS log schema version {version!r} "
                       f"(this reader supports {schema.SCHEMA_VERSION})")
    return metadata


def _message_index(buf: bytes, body: int, end: int) -> tuple[int, tuple[int, int]]:
    """(channel id, (start, count)) of a MessageIndex record's (log time, offset) entries."""
    (channel,) = _U16.unpack_from(buf, body)
    (size,) = _U32.unpack_from(buf, body + 2)
    if size % 16 or body + 6 + size > end:
        raise _CorruptError("malformed message index")
    return channel, (body + 6, size // 16)


class _DataCrc:
    """The data-section CRC of a file, hashed on a helper thread while the records are read.

    zlib releases the GIL while it hashes, so on a multi-core machine the hashing of the (large,
    otherwise skipped) step chunks overlaps the decompression and decoding of the episodes. The
    data section's end is predicted from the footer; :meth:`of` hashes in the caller's thread
    whenever the prediction does not hold (a torn or unusual file).
    """

    def __init__(self, buf: bytes) -> None:
        self._buf = buf
        self._end = _predicted_data_end(buf)
        self._future: Future[int] | None = None
        if self._end is not None:
            self._future = thread_pool("scps-crc", 1).submit(zlib.crc32,
                                                             memoryview(buf)[:self._end])

    def of(self, end: int) -> int:
        """CRC32 of ``buf[:end]``, the data section ending at byte ``end``."""
        if self._future is not None and end == self._end:
            return self._future.result()
        return zlib.crc32(memoryview(self._buf)[:end])


def _predicted_data_end(buf: bytes) -> int | None:
    """Offset of the DataEnd record as the footer places it (just before the summary section,
    or before the footer when there is none); None if the file does not end as expected."""
    footer = len(buf) - len(MAGIC) - _FOOTER_SIZE
    if footer < len(MAGIC) or buf[footer] != _FOOTER or buf[-len(MAGIC):] != MAGIC:
        return None
    (summary_start,) = struct.unpack_from("<Q", buf, footer + _RECORD.size)
    data_end = (summary_start or footer) - _DATA_END_SIZE
    if data_end < len(MAGIC) or _RECORD.unpack_from(buf, data_end) != (_DATA_END, 4):
        return None
    return data_end


def _scan(buf: bytes, scanner: _Scanner, data_crc: _DataCrc | None) -> bool:
    """Walk the top-level records; return True if the file is torn (no valid footer).

    A chunk is handled once the MessageIndex records after it have been read (or when the next
    other record, the end of the file or a tear shows that they are missing). ``data_crc``
    checks the data-section CRC at the DataEnd record (None: not checked).
    """
    offset, size = len(MAGIC), len(buf)
    chunk: tuple[int, int] | None = None
    index: dict[int, tuple[int, int]] = {}

    def flush(use_index: bool) -> None:
        nonlocal chunk
        if chunk is not None:
            body, end = chunk
            chunk = None
            try:
                scanner.chunk(buf, body, end, index if use_index else None)
            except LogError:
                raise
            except Exception as err:  # noqa: BLE001 - decompressors raise their own types
                detail = err if isinstance(err, _CorruptError) else f"{type(err).__name__}: {err}"
                raise _CorruptError(f"{detail} in the chunk at byte {body - _RECORD.size}") \
                    from None

    while True:
        try:
            if offset == size:
                flush(use_index=False)
                return True
            opcode, length = _RECORD.unpack_from(buf, offset) if offset + _RECORD.size <= size \
                else (0, size)
            body, end = offset + _RECORD.size, offset + _RECORD.size + length
            if end > size:
                flush(use_index=False)
                raise _TornError(offset)
            if opcode == _MESSAGE_INDEX and chunk is not None:
                channel, entries = _message_index(buf, body, end)
                index[channel] = entries
                offset = end
                continue
            flush(use_index=True)
            if opcode == _CHUNK:
                chunk, index = (body, end), {}
            elif opcode == _DATA_END:
                (crc,) = _U32.unpack_from(buf, body)
                if data_crc is not None and crc and data_crc.of(offset) != crc:
                    raise _CorruptError("data section CRC mismatch")
            elif opcode == _FOOTER:
                return _footer(buf, offset, body, end)
            else:
                scanner.record(opcode, buf, body, end)
            offset = end
        except (_CorruptError, struct.error, UnicodeDecodeError) as err:
            if isinstance(err, _CorruptError) and " at byte " in str(err):
                raise
            detail = err if isinstance(err, _CorruptError) else f"{type(err).__name__}: {err}"
            raise _CorruptError(f"{detail} in the record at byte {offset}") from None


def _footer(buf: bytes, offset: int, body: int, end: int) -> bool:
    """Check the footer record at ``offset``; True if the file is torn inside its final magic.

    A footer followed by anything but (a prefix of) the closing magic, or whose summary CRC
    does not match, is corruption: a tear only ever shortens a file.
    """
    trailing = buf[end:]
    if trailing != MAGIC:
        if len(trailing) < len(MAGIC) and MAGIC.startswith(trailing):
            return True
        raise _CorruptError(f"{len(trailing)} byte(s) after the footer at byte {offset}, "
                            "where only the closing magic belongs")
    if end - body < 20:
        raise _CorruptError(f"malformed footer at byte {offset}")
    summary_start, _, summary_crc = struct.unpack_from("<QQI", buf, body)
    start = summary_start or offset
    if summary_crc and (start > offset or zlib.crc32(buf[start:body + 16]) != summary_crc):
        raise _CorruptError(f"summary section CRC mismatch (footer at byte {offset})")
    return False


def _ends_complete(buf: bytes) -> bool:
    """Whether the file ends with the closing magic, as only a finished writer leaves it."""
    return len(buf) >= 2 * len(MAGIC) and buf.endswith(MAGIC)


def read_log(path: str | Path, *, check_data_crc: bool = True, scenes: bool = True) -> RawLog:
    """Read one SCPS log: metadata, finished episodes, what was left out.

    Args:
        path: an ``.mcap`` (or ``.mcap.partial``) file written by ``record.logs.logfile.LogWriter``.
        check_data_crc: verify the data-section CRC of a complete file (it covers every byte,
            the step chunks that are otherwise skipped and the metadata record included).
            Chunk CRCs of every chunk that is read are always verified. The data section is
            hashed on a helper thread while the records are read (:class:`_DataCrc`).
        scenes: read the SceneColumns messages (the ragged per-vehicle scene columns); without
            them their chunks are skipped undecompressed and ``columns()`` lacks those columns
            (older logs keep them in the Episode message and always have them).

    Returns:
        The :class:`RawLog`.

    Raises:
        LogError: missing file, not MCAP, not an SCPS log, unsupported schema version, or
            corrupt content (see the module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file" + (
            " (a dangling symlink or a symlink loop)" if path.is_symlink() else ""))
    try:
        buf = path.read_bytes()
    except OSError as err:
        raise LogError(f"{path}: cannot be read ({err.strerror or err})") from None
    if buf[:len(MAGIC)] != MAGIC:
        raise LogError(f"{path}: not a readable MCAP file (no MCAP magic)")
    scanner = _Scanner(path, want_scenes=scenes)
    complete = _ends_complete(buf)
    try:
        truncated = _scan(buf, scanner, _DataCrc(buf) if check_data_crc else None)
    except _TornError as err:
        if complete:  # a finished file: a record that overruns it is corrupt, not torn
            raise LogError(f"{path}: corrupt log (the record at byte {err.offset} overruns the "
                           "end of the file, which ends with a footer)") from None
        truncated = True
    except (_CorruptError, struct.error, UnicodeDecodeError, ValueError) as err:
        if isinstance(err, LogError):
            raise
        detail = err if isinstance(err, _CorruptError) else f"{type(err).__name__}: {err}"
        raise LogError(f"{path}: corrupt log ({detail})") from None
    except Exception as err:  # noqa: BLE001 - decompressors raise their own error types
        raise LogError(f"{path}: corrupt log ({type(err).__name__}: {err})") from None
    if truncated and complete:
        raise LogError(f"{path}: corrupt log (it ends with the closing magic, but its records "
                       "do not lead to a footer)")
    if scanner.metadata is None:
        if truncated:
            raise LogError(f"{path}: not a readable MCAP file (it ends before its "
                           f"'{schema.RUN_METADATA}' metadata record)")
        scanner.need_metadata()
    assert scanner.metadata is not None
    episodes = _decode_episodes(path, scanner.payloads)
    scene_messages = _align_scenes(path, episodes, scanner.scene_payloads) if scenes else None
    return RawLog(path, scanner.metadata, episodes, scanner.pending, truncated, scene_messages)


def _align_scenes(path: Path, episodes: list[Any], payloads: list[bytes]) -> list[Any]:
    """Each finished episode's SceneColumns message (None if it has none)."""
    by_episode: dict[int, Any] = {}
    for number, payload in enumerate(payloads):
        try:
            message = schema.SceneColumns.FromString(payload)
        except Exception as err:  # noqa: BLE001 - protobuf's DecodeError
            raise LogError(f"{path}: corrupt log (scene message {number}: {err})") from None
        by_episode[message.episode] = message
    return [by_episode.get(e.episode) for e in episodes]


def _decode_episodes(path: Path, payloads: Iterable[bytes]) -> list[Any]:
    episodes = []
    for number, payload in enumerate(payloads):
        try:
            episodes.append(schema.Episode.FromString(payload))
        except Exception as err:  # noqa: BLE001 - protobuf's DecodeError
            raise LogError(f"{path}: corrupt log (episode message {number}: {err})") from None
    return episodes


def _concatenate_columns(path: Path, episodes: list[_Parts],
                         names: Collection[str] | None) -> dict[str, np.ndarray]:
    if not episodes:
        return {}
    first = episodes[0].columns
    targets = [(j, c.name, c.dtype) for j, c in enumerate(first)
               if names is None or c.name in names]
    tails = {c.name: tuple(c.shape[1:]) for c in first}
    parts: dict[str, list[bytes]] = {name: [] for _, name, _ in targets}
    try:
        for episode in episodes:
            columns = episode.columns
            for j, name, dtype in targets:
                column = columns[j]
                if column.name != name or column.dtype != dtype:
                    raise IndexError(name)
                parts[name].append(column.data)
        out = {name: _join(b"".join(parts[name]), dtype, tails[name])
               for _, name, dtype in targets}
    except (IndexError, ValueError):  # episodes laid out differently: the general path
        out = _concatenate_by_name(episodes, {name for _, name, _ in targets})
    _check_rows(path, out, int(sum(e.length for e in episodes)))
    return out


def _join(data: bytes, dtype: str, tail: tuple[int, ...]) -> np.ndarray:
    """One column's concatenated bytes as an (N, *tail) array."""
    if 0 in tail:
        return np.zeros((0, *tail), dtype=dtype)
    return np.frombuffer(data, dtype=np.dtype(dtype)).reshape((-1, *tail))


def _concatenate_by_name(episodes: list[_Parts], names: set[str]) -> dict[str, np.ndarray]:
    """Columns matched by name in every episode, cast to a common dtype by numpy."""
    pieces: dict[str, list[np.ndarray]] = {}
    for episode in episodes:
        for column in episode.columns:
            if column.name in names:
                pieces.setdefault(column.name, []).append(
                    decode_column(column))
    return {name: np.concatenate(arrays) for name, arrays in pieces.items()}


def _check_rows(path: Path, columns: dict[str, np.ndarray], steps: int) -> None:
    """Every column must have one row per step (ragged scene columns: per vehicle)."""
    counts = columns.get(schema.SCENE_COUNT)
    vehicles = int(counts.sum()) if counts is not None else None
    for name, values in columns.items():
        if 0 in values.shape[1:]:
            columns[name] = np.zeros((steps, *values.shape[1:]), dtype=values.dtype)
            continue
        rows = vehicles if name in RAGGED_COLUMNS else steps
        if rows is not None and len(values) != rows:
            raise LogError(f"{path}: corrupt log (column {name!r} has {len(values)} rows, "
                           f"expected {rows})")


def _resolved(path: Path) -> Path:
    """``path`` with symlinks resolved; a symlink loop stays as given (it reads as missing)."""
    try:
        return path.resolve()
    except (OSError, RuntimeError):  # RuntimeError: a symlink loop (Python < 3.13)
        return Path(os.path.abspath(path))


def read_columns(path: str | Path) -> tuple[RawLog, dict[str, np.ndarray]]:
    """A log's contents and all finished episodes' step columns, concatenated over steps.

    Returns:
        The :class:`RawLog` and a dict of arrays with the layout of
        :class:`record.logs.logfile.EpisodeRecord` columns (scene fields ragged, with
        ``scene_count``).

    Raises:
        LogError: as :func:`read_log`.
    """
    contents = read_log(path)
    return contents, contents.columns()


def episode_records(path: str | Path) -> list[EpisodeRecord]:
    """Every finished episode of a log as the EpisodeRecord it was written from."""
    contents = read_log(path)
    return [EpisodeRecord({name: np.array(values) for name, values in columns.items()},
                          {f: getattr(e, f) for f in SUMMARY_FIELDS})
            for e, columns in zip(contents.episodes, contents.episode_columns(), strict=True)]


def logged_terms(metadata: Mapping[str, str], source: str | Path = "the log"
                 ) -> list[dict[str, Any]]:
    """Every term a log was recorded with: name, kind, function, builtin, weight, params.

    From the ``terms`` metadata, checked against its profile (:func:`record.logs.metadata.parse`;
    a log written before that key existed gets the list derived from its ``profile_toml``, by
    :func:`record.logs.metadata.upgrade`). Imports nothing.

    Raises:
        LogError: the metadata is missing, malformed or contradicts itself.
    """
    from record.logs import metadata as run_metadata

    return run_metadata.parse(metadata, source).terms


def find_logs(paths: Sequence[str | Path]) -> list[Path]:
    """The log files named by ``paths``: files as given, directories searched recursively.

    A ``X.mcap.partial`` next to a complete ``X.mcap`` is left out (the complete one wins).

    Raises:
        ScpsError: no paths, a path that does not exist, or no logs found.
    """
    if not paths:
        raise ScpsError("no log paths given")
    found: dict[Path, Path] = {}
    for item in map(Path, paths):
        if item.is_dir():
            candidates = sorted(p for p in [*item.rglob("*.mcap"),
                                            *item.rglob(f"*.mcap{PARTIAL_SUFFIX}")]
                                if not is_temporary(p.name) and not p.is_dir())
        elif item.exists() or item.is_symlink():  # a broken symlink fails (or is skipped) later
            candidates = [item]
        else:
            raise ScpsError(f"{item}: no such file or directory")
        for candidate in candidates:
            found.setdefault(_resolved(candidate), candidate)
    logs = [path for key, path in sorted(found.items())
            if not (key.name.endswith(PARTIAL_SUFFIX)
                    and key.with_name(key.name[:-len(PARTIAL_SUFFIX)]) in found)]
    if not logs:
        raise ScpsError(f"no SCPS logs (*.mcap, *.mcap{PARTIAL_SUFFIX}) found under "
                        + ", ".join(map(str, paths)))
    return logs
