"""scps.outputs: atomic writes, outputs that alias inputs, exclusive claims (issue #17, 1-3)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from record.logs.logfile import LogWriter, partial_path
from record.logs.logread import episode_records, read_log
from scps.cli import main
from scps.errors import ScpsError
from scps.outputs import (
    atomic_output,
    check_unclaimed,
    claim_exclusive,
    is_temporary,
    refuse_inputs,
    write_text,
)


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def test_atomic_output_replaces_only_when_complete(tmp_path: Path) -> None:
    target = tmp_path / "report.json"
    target.write_text("previous")
    with pytest.raises(RuntimeError), atomic_output(target) as temporary:
        temporary.write_text("half")
        raise RuntimeError("disk full")
    assert target.read_text() == "previous"
    assert _leftovers(tmp_path) == []
    write_text(target, "new")
    assert target.read_text() == "new"
    assert _leftovers(tmp_path) == []



@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_get_the_mode_of_a_plainly_created_file(tmp_path: Path, umask: int,
                                                         mode: int) -> None:
    """0o666 less the umask, as ``open(path, "w")`` would give (mkstemp's temporary is 0o600),
    for a file written in place and for one its writer replaced (as Rerun's save does)."""
    previous = os.umask(umask)
    try:
        write_text(tmp_path / "table.md", "| a |\n")
        with atomic_output(tmp_path / "look.rrd") as partial:
            partial.unlink()
            partial.write_bytes(b"recording")
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
    finally:
        os.umask(previous)
    assert (plain.stat().st_mode & 0o777) == mode
    for name in ("table.md", "look.rrd"):
        assert ((tmp_path / name).stat().st_mode & 0o777) == mode, name

def test_interrupt_inside_atomic_output_leaves_previous(tmp_path: Path) -> None:
    target = tmp_path / "fig.png"
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt), atomic_output(target) as temporary:
        temporary.write_bytes(b"")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []


def test_temporary_names_are_unique_and_keep_the_suffix(tmp_path: Path) -> None:
    target = tmp_path / "fig.png"
    with atomic_output(target) as first, atomic_output(target) as second:
        assert first != second
        assert first.suffix == second.suffix == ".png"
        assert is_temporary(first.name) and is_temporary(second.name)
        assert not is_temporary("fig.png") and not is_temporary(".hidden.mcap")
        first.write_bytes(b"1")
        second.write_bytes(b"2")
    assert target.read_bytes() == b"1"  # the last to finish wins, whole


def test_outputs_resolving_to_inputs_are_refused(tmp_path: Path) -> None:
    log = tmp_path / "a.mcap"
    log.write_bytes(b"x")
    link = tmp_path / "link.mcap"
    link.symlink_to(log)
    hard = tmp_path / "hard.mcap"
    os.link(log, hard)
    for out in (log, link, hard, tmp_path / "sub" / ".." / "a.mcap"):
        with pytest.raises(ScpsError, match="is the input"):
            refuse_inputs([out], [log])
    with pytest.raises(ScpsError, match="same file"):
        refuse_inputs([tmp_path / "o.json", tmp_path / "o.json"], [])
    refuse_inputs([tmp_path / "other.json", None], [log, None])


def test_existing_mcap_is_never_replaced_by_another_output(recorded_log: Path,
                                                           tmp_path: Path) -> None:
    log = tmp_path / "log.mcap"
    shutil.copy(recorded_log, log)
    before = log.read_bytes()
    with pytest.raises(ScpsError, match="existing MCAP log"):
        write_text(log, "{}")
    assert log.read_bytes() == before


def test_exclusive_claim(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap.partial"
    check_unclaimed(path)  # missing: unclaimed
    with claim_exclusive(path) as held:
        held.write(b"data")
        held.flush()
        with pytest.raises(ScpsError, match="being written by another process"):
            claim_exclusive(path)
        with pytest.raises(ScpsError, match="being written by another process"):
            check_unclaimed(path)
    check_unclaimed(path)
    with claim_exclusive(path) as again:  # a finished (or killed) writer's file: claimable
        assert again.read() == b"data"


def test_second_recorder_of_one_output_fails_at_once(recorded_log: Path, tmp_path: Path,
                                                     tiny_model: Path, short_env: Path) -> None:
    """While one writer records X.mcap, ``scps record --out X.mcap`` fails with one line and
    leaves the first writer's log intact."""
    records = episode_records(recorded_log)
    metadata = read_log(recorded_log).metadata
    out = tmp_path / "x.mcap"
    with LogWriter(out, metadata) as log:
        log.write_episode(records[0])
        result = subprocess.run(
            [sys.executable, "-m", "scps.cli", "record", "--out", str(out), "--episodes", "3",
             "--model", str(tiny_model), "--env", str(short_env), "--workers", "1",
             "--no-progress"], capture_output=True, text=True, timeout=300, cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
        for record in records[1:]:
            log.write_episode(record)
        log.mark_complete()
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "being written by another process" in result.stderr
    assert "Traceback" not in result.stderr
    contents = read_log(out)
    assert not contents.truncated
    assert [e.SerializeToString() for e in contents.episodes] == \
        [e.SerializeToString() for e in read_log(recorded_log).episodes]
    assert not partial_path(out).exists()


def test_writer_refuses_an_existing_final_file(recorded_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    shutil.copy(recorded_log, out)
    before = out.read_bytes()
    with pytest.raises(ScpsError, match="exists"), LogWriter(out, {}):
        pass
    assert out.read_bytes() == before


def test_log_followed_by_other_bytes_is_corrupt(recorded_log: Path, tmp_path: Path) -> None:
    """Two writers' bytes concatenated: the footer is not the end, so the file is refused."""
    glued = tmp_path / "glued.mcap"
    glued.write_bytes(recorded_log.read_bytes() * 2)
    with pytest.raises(ScpsError, match="after the footer at byte"):
        read_log(glued)


@pytest.mark.parametrize("argv", [
    ["replay", "{log}", "--save", "{log}"],
    ["replay", "{log}", "--json", "{log}"],
    ["replay", "{link}", "--json", "{log}"],
    ["replay", "{log}", "--json", "{link}"],
    ["analyze", "{log}", "--json", "{log}"],
    ["analyze", "{dir}", "--json", "{link}"],
    ["analyze", "{log}", "--json", "{other}"],
    ["replay", "{log}", "--json", "{other}"],
])
def test_commands_refuse_to_overwrite_a_log(argv: list[str], recorded_log: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    log = logs / "a.mcap"
    shutil.copy(recorded_log, log)
    link = tmp_path / "link.mcap"
    link.symlink_to(log)
    other = tmp_path / "other.mcap"
    shutil.copy(recorded_log, other)
    before = {p: p.read_bytes() for p in (log, other)}
    names = {"log": log, "link": link, "dir": logs, "other": other}
    assert main([a.format(**names) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("is the input" in err or "existing MCAP log" in err), err
    assert {p: p.read_bytes() for p in before} == before
    assert _leftovers(tmp_path) == [] and _leftovers(logs) == []
