"""Seeded fuzzing of the log reader (issue #17): random cuts and bit flips of a real log.

Never a traceback: every outcome is a result or a :class:`scps.errors.ScpsError`. A complete
file with one flipped bit is either refused or gives exactly the intact file's episodes; a cut
file gives a prefix of the intact file's episodes (or is refused when it ends before its
metadata).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from record.logs.logread import RawLog, read_log
from scps.errors import ScpsError

CASES = 300


def _episodes(contents: RawLog) -> list[bytes]:
    return [e.SerializeToString() for e in contents.episodes]


def _read(path: Path) -> RawLog | None:
    """The log, or None when it is refused with a clean error; its columns are built too."""
    try:
        contents = read_log(path)
        contents.columns()
    except ScpsError:
        return None
    return contents


@pytest.fixture(scope="module")
def intact(recorded_log: Path) -> tuple[bytes, RawLog]:
    return recorded_log.read_bytes(), read_log(recorded_log)


def test_bit_flips_are_refused_or_harmless(intact: tuple[bytes, RawLog], tmp_path: Path) -> None:
    data, reference = intact
    rng = np.random.default_rng(17)
    path = tmp_path / "flipped.mcap"
    refused = 0
    for bit in rng.choice(len(data) * 8, size=CASES, replace=False):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << int(bit % 8)
        path.write_bytes(bytes(flipped))
        contents = _read(path)
        if contents is None:
            refused += 1
            continue
        assert not contents.truncated, f"bit {bit}: a complete file read as torn"
        assert contents.metadata == reference.metadata, f"bit {bit}"
        assert _episodes(contents) == _episodes(reference), f"bit {bit}: other episodes"
    assert refused > CASES * 0.9  # nearly every byte is under a CRC


def test_cuts_give_a_prefix_of_the_episodes(intact: tuple[bytes, RawLog], tmp_path: Path) -> None:
    data, reference = intact
    episodes = _episodes(reference)
    rng = np.random.default_rng(18)
    path = tmp_path / "cut.mcap"
    ends = [*rng.integers(0, len(data), size=CASES), len(data) - 1, len(data) - 8, 0, 8]
    readable = 0
    for end in ends:
        path.write_bytes(data[:end])
        contents = _read(path)
        if contents is None:
            continue
        readable += 1
        assert contents.truncated, f"cut at {end}: not reported as truncated"
        got = _episodes(contents)
        assert got == episodes[:len(got)], f"cut at {end}: not a prefix"
    assert readable > CASES // 2
