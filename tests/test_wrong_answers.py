"""Inputs that used to give a wrong answer without an error (issue #17 items 4-7, #14 items 4-5)."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path
from typing import Any

import pytest

from record.logs.logfile import LogWriter
from record.logs.logread import MAGIC, read_log
from record.runner.config import RunConfig, Task
from record.runner.run import run_tasks
from scps.cli import main
from scps.errors import ScpsError

_RECORD = struct.Struct("<BQ")
_MESSAGE_INDEX, _CHUNK = 0x07, 0x06


def records(buf: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record of an MCAP file."""
    out, offset = [], len(MAGIC)
    while offset + _RECORD.size <= len(buf) - len(MAGIC):
        opcode, length = _RECORD.unpack_from(buf, offset)
        out.append((offset, opcode, length))
        offset += _RECORD.size + length
    return out


def _patched(source: Path, target: Path, offset: int, value: int) -> Path:
    data = bytearray(source.read_bytes())
    struct.pack_into("<Q", data, offset, value)
    target.write_bytes(bytes(data))
    return target


def test_corrupt_record_length_in_a_complete_log_is_an_error(recorded_log: Path,
                                                             tmp_path: Path) -> None:
    """A bit flipped in a MessageIndex length (footer intact) used to read as a torn tail
    with fewer episodes; a file that ends with its footer is complete, so it is corruption."""
    buf = recorded_log.read_bytes()
    found = [(o, length) for o, op, length in records(buf) if op == _MESSAGE_INDEX]
    offset, length = found[1]
    bad = _patched(recorded_log, tmp_path / "bad.mcap", offset + 1, length ^ (1 << 40))
    with pytest.raises(ScpsError, match=rf"bad.mcap: corrupt log .*byte {offset}"):
        read_log(bad)
    assert main(["verify", str(bad)]) == 2
    assert main(["analyze", str(bad)]) == 2


def test_huge_chunk_length_is_corruption_not_an_empty_log(recorded_log: Path,
                                                          tmp_path: Path) -> None:
    buf = recorded_log.read_bytes()
    offset = next(o for o, op, _ in records(buf) if op == _CHUNK)
    bad = _patched(recorded_log, tmp_path / "bad.mcap", offset + 1, 2 ** 63)
    with pytest.raises(ScpsError, match=rf"corrupt log .*byte {offset}"):
        read_log(bad)


def test_a_cut_file_is_still_a_torn_tail(recorded_log: Path, tmp_path: Path) -> None:
    data = recorded_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    for end in (len(data) - 1, len(data) - len(MAGIC), len(data) * 2 // 3):
        cut.write_bytes(data[:end])
        contents = read_log(cut)
        assert contents.truncated


def test_verify_with_no_finished_episode_fails(recorded_log: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    with LogWriter(empty, read_log(recorded_log).metadata) as log:
        log.mark_complete()
    assert main(["verify", str(empty)]) == 1
    out = capsys.readouterr().out
    assert "no finished episode to verify" in out and "OK" not in out


def test_verify_accepts_folders(recorded_log: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a" / "b").mkdir(parents=True)
    shutil.copy(recorded_log, tmp_path / "a" / "b" / "exp0.mcap")
    shutil.copy(recorded_log, tmp_path / "a" / "exp1.mcap")
    assert main(["verify", str(tmp_path / "a")]) == 0
    assert capsys.readouterr().out.count(": OK (3 episodes") == 2
    assert main(["verify", str(tmp_path / "nothing")]) == 2


def test_same_truncation_notice_in_analyze_verify_and_replay(
        recorded_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = recorded_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    finished = len(read_log(cut).episodes)
    notice = f"{cut}: truncated log with {finished} finished episode(s) of 3 planned; " \
             "1 incomplete episode(s) left out"
    for argv in (["verify", str(cut)], ["replay", str(cut)],
                 ["analyze", str(cut), "--resamples", "100"]):
        assert main(argv) == 0
        captured = capsys.readouterr()
        assert notice in captured.out + captured.err, argv


def test_rerecording_names_the_fields_that_differ(tiny_model: Path, short_env: Path,
                                                  recorded_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    shutil.copy(recorded_log, out)
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=3)
    assert run_tasks([Task(config, 0, out)], progress=False)[0].skipped
    with pytest.raises(ScpsError, match=r"episodes 3 \(wanted 5\); method 'adaptive' "
                                        r"\(wanted 'fixed'\)\)"):
        run_tasks([Task(config.with_(episodes=5, method="fixed"), 0, out)], progress=False)
    with pytest.raises(ScpsError, match=r"experiment 0 \(wanted 1\)"):
        run_tasks([Task(config, 1, out)], progress=False)


BIG_WEIGHTS = """name = "big"
[norms]
speed_limit_mps = 25.0
following_distance_m = 15.0
min_ttc_s = 3.0
lane_preference = "right"
[norms.weights]
SpeedNorm = 1e308
TailgatingNorm = 1e308
"""


def test_weights_whose_costs_overflow_are_refused(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Each weight is finite, but an action violating both norms would cost inf."""
    from scps.profiles import Profile

    big = tmp_path / "big.toml"
    big.write_text(BIG_WEIGHTS)
    assert main(["profiles", "check", str(big)]) == 2
    err = capsys.readouterr().err
    assert "norms.weights" in err and "weights too large" in err and err.count("\n") == 1
    assert main(["profiles", "check", str(big).replace("big", "nope")]) == 2
    capsys.readouterr()
    kwargs: dict[str, Any] = {"name": "x", "speed_limit_mps": 1, "following_distance_m": 1, "min_ttc_s": 1,
              "lane_preference": "none"}
    with pytest.raises(ScpsError, match="norm_weights"):
        Profile(**kwargs, norm_weights={"SpeedNorm": 1.7e308, "BrakingNorm": 1e307})
    with pytest.raises(ScpsError, match="constraint_weights"):
        Profile(**kwargs, constraint_weights={"CollisionConstraint": 1e308,
                                              "LaneChangeCollisionConstraint": 1e308})
    Profile(**kwargs, norm_weights={"SpeedNorm": 1e307, "BrakingNorm": 1e307})
