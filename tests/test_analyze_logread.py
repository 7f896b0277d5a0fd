"""The fast log reader: same content as the reference readers, torn tails, corruption, foreign files."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest
from log_reference import read_columns_plain, read_log_plain
from synthetic_logs import episode_record, run_metadata, write_log

from record.logs.logfile import LogError
from record.logs.logread import RawLog, read_log


def _compare(path: Path) -> RawLog:
    """Assert read_log equals read_log_plain / read_columns_plain on ``path``; return the raw log."""
    contents, columns = read_columns_plain(path)
    raw = read_log(path)
    ours = raw.columns()
    assert raw.metadata == contents.metadata
    assert raw.truncated == contents.truncated
    assert raw.incomplete_steps == contents.incomplete_steps
    assert [e.SerializeToString() for e in raw.episodes] == \
        [e.SerializeToString() for e in contents.episodes]
    assert set(ours) == set(columns)
    for name, values in columns.items():
        assert ours[name].dtype == values.dtype and ours[name].shape == values.shape, name
        np.testing.assert_array_equal(ours[name], values, name)
    return raw


@pytest.fixture(scope="module")
def handmade(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete hand-made log of 4 episodes (3, 5, 2 and 4 steps)."""
    path = tmp_path_factory.mktemp("logread") / "handmade.mcap"
    records = [episode_record(e, ["IDLE"] * n, front_gap_m=12.0 if e % 2 else np.inf)
               for e, n in enumerate((3, 5, 2, 4))]
    return write_log(path, run_metadata(episodes=4), records)


def test_reader_equals_the_reference(recorded_log: Path, handmade: Path) -> None:
    for path in (recorded_log, handmade):
        raw = _compare(path)
        assert not raw.truncated and raw.incomplete_episodes == 0


def test_selected_columns_and_summaries(handmade: Path) -> None:
    raw = read_log(handmade)
    columns = raw.columns(["speed", "SafetyEnvelopeConstraint", "scene_x_m", "nonexistent"])
    assert set(columns) == {"speed", "SafetyEnvelopeConstraint", "scene_x_m"}
    assert columns["speed"].shape == (14,)
    assert columns["SafetyEnvelopeConstraint"].shape == (14, 0)
    assert columns["scene_x_m"].shape == (3 + 2 * 5 + 2 + 2 * 4,)  # ego + front on odd episodes
    summaries = raw.summaries()
    assert summaries["length"].tolist() == [3, 5, 2, 4]
    assert summaries["episode"].tolist() == [0, 1, 2, 3]
    assert raw.steps == 14


def test_every_cut_reads_a_prefix_or_fails_cleanly(handmade: Path, tmp_path: Path) -> None:
    """A file cut at any byte gives a prefix of the episodes (torn) or, before its metadata
    record is complete, a clean LogError."""
    data = handmade.read_bytes()
    full = read_log(handmade)
    cut = tmp_path / "cut.mcap"
    seen, failed, read = [], [], []
    for size in range(0, len(data), 37):
        cut.write_bytes(data[:size])
        try:
            raw = read_log(cut)
        except LogError as err:
            assert "not a readable MCAP file" in str(err), err
            failed.append(size)
            continue
        assert raw.truncated
        n = len(raw.episodes)
        seen.append(n)
        read.append(size)
        assert [e.SerializeToString() for e in raw.episodes] == \
            [e.SerializeToString() for e in full.episodes[:n]]
        assert raw.incomplete_episodes == int(n < 4)
    assert failed and max(failed) < min(read)  # fails only while the metadata is incomplete
    assert seen == sorted(seen) and set(seen) == {0, 1, 2, 3, 4}


def test_cut_files_agree_with_the_reference(recorded_log: Path, tmp_path: Path) -> None:
    """Where the reference reader reads a cut file, both readers agree."""
    data = recorded_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    compared = 0
    for size in np.linspace(len(data) // 4, len(data) - 1, 25).astype(int):
        cut.write_bytes(data[:size])
        try:
            reference = read_log_plain(cut)
        except Exception:  # noqa: BLE001 - read_log_plain fails on some cuts (see the report)
            continue
        raw = read_log(cut)
        assert len(raw.episodes) == len(reference.episodes)
        assert raw.truncated and reference.truncated
        compared += 1
    assert compared >= 10


def test_partial_log_with_footer(tmp_path: Path) -> None:
    """An exception inside LogWriter leaves a finished .partial file: not torn, 1 of 3 done."""
    path = write_log(tmp_path / "p.mcap", run_metadata(episodes=3),
                     [episode_record(0, ["IDLE", "IDLE"])], complete=False)
    assert path.name == "p.mcap.partial"
    raw = _compare(path)
    assert not raw.truncated and len(raw.episodes) == 1 and raw.incomplete_episodes == 0


def test_bit_flip_is_corruption_not_truncation(handmade: Path, tmp_path: Path) -> None:
    data = bytearray(handmade.read_bytes())
    middle = len(data) // 2
    data[middle] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match=r"flipped\.mcap: corrupt log"):
        read_log(bad)


def test_foreign_files(tmp_path: Path) -> None:
    from mcap.writer import Writer

    text = tmp_path / "notes.mcap"
    text.write_bytes(b"definitely not mcap")
    with pytest.raises(LogError, match="not a readable MCAP file"):
        read_log(text)
    with pytest.raises(LogError, match="no such log file"):
        read_log(tmp_path / "missing.mcap")
    other = tmp_path / "other.mcap"
    with other.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema_id = writer.register_schema("pose", "jsonschema", b"{}")
        channel = writer.register_channel("/pose", "json", schema_id)
        writer.add_message(channel, 0, json.dumps({"x": 1}).encode(), 0)
        writer.finish()
    with pytest.raises(LogError, match="not an SCPS log"):
        read_log(other)


def test_wrong_schema_version(tmp_path: Path) -> None:
    path = write_log(tmp_path / "v99.mcap", {**run_metadata(), "schema_version": "99"},
                     [episode_record(0, ["IDLE"])])
    with pytest.raises(LogError, match="unsupported SCPS log schema version '99'"):
        read_log(path)


def test_raw_copies_and_split_chunks(handmade: Path, tmp_path: Path) -> None:
    """A raw copy under new metadata reads the same; so does a layout with each episode's steps
    and summary in separate chunks (whose step chunks the reader never decompresses)."""
    from synthetic_logs import raw_episodes, write_raw_log

    episodes = raw_episodes(handmade)
    assert [len(steps) for steps, _, _ in episodes] == [3, 5, 2, 4]
    metadata = {**read_log(handmade).metadata, "experiment": "7"}
    for split in (False, True):
        copy = tmp_path / f"copy-{split}.mcap"
        write_raw_log(copy, metadata, episodes, split=split)
        raw = _compare(copy)
        assert raw.metadata["experiment"] == "7" and len(raw.episodes) == 4
        data = copy.read_bytes()
        torn = tmp_path / f"torn-{split}.mcap"
        footer = len(data) - 8 - (1 + 8 + 20)  # Footer record, then the closing magic
        summary_start = int.from_bytes(data[footer + 9:footer + 17], "little")
        torn.write_bytes(data[: summary_start * 2 // 3])  # inside the data section
        half = read_log(torn)
        assert half.truncated and 0 < len(half.episodes) < 4
        reference = read_log_plain(torn)
        assert len(half.episodes) == len(reference.episodes)
        assert half.incomplete_steps == reference.incomplete_steps


def _chunk_middles(data: bytes) -> list[int]:
    """Byte offsets in the middle of each top-level chunk record of an MCAP file."""
    import struct

    from record.logs.logread import MAGIC

    offsets, offset = [], len(MAGIC)
    while offset + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if opcode == 0x06:
            offsets.append(offset + 9 + length // 2)
        offset += 9 + length
    return offsets


def test_data_crc_catches_damage_in_skipped_step_chunks(recorded_log: Path, tmp_path: Path) -> None:
    """A flipped byte in a step chunk, which the reader skips undecompressed, is caught by the
    data-section CRC (hashed on the helper thread, or in the caller's when the footer is not
    where the thread expects it)."""
    from record.logs import logread

    data = recorded_log.read_bytes()
    assert logread._predicted_data_end(data) is not None
    bad = tmp_path / "bad.mcap"
    caught = 0
    for middle in _chunk_middles(data):
        damaged = bytearray(data)
        damaged[middle] ^= 0x01
        bad.write_bytes(bytes(damaged))
        try:
            read_log(bad, check_data_crc=False)
        except LogError:
            continue  # a chunk the reader decompresses: its own CRC or decoding fails
        with pytest.raises(LogError, match="data section CRC mismatch"):
            read_log(bad)
        crc = logread._DataCrc(bytes(damaged))
        assert crc._end is not None
        assert crc.of(crc._end - 1) == zlib.crc32(bytes(damaged)[:crc._end - 1])  # fallback
        caught += 1
    assert caught >= 2  # the fixture's 3 episodes have at least 2 skipped step chunks
