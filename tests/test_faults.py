"""Fault suite (issue #17): a full disk, SIGTERM and SIGINT in the middle of record and analyze.

Each case asserts that every file that existed before is intact and that every new file is
either complete or absent (a log being recorded stays a readable ``.partial``: its name says
it is unfinished). Concurrent writers and outputs that alias inputs: tests/test_outputs.py.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from record.logs.logfile import partial_path
from record.logs.logread import read_log
from scps.cli import main
from scps.errors import ScpsError

REPO = Path(__file__).resolve().parents[1]

#: runs ``scps`` with a file-size limit of argv[1] bytes (a full disk for every write past it)
LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from scps.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONDONTWRITEBYTECODE": "1"}


def _scps_limited(limit: int, *argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", LIMITED, str(limit), *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=600, env=_env())


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _assert_complete_or_absent(after: dict[str, bytes], before: dict[str, bytes],
                               complete: dict[str, bytes]) -> None:
    """Every file is as before, or (new or replaced) exactly the complete output."""
    for name, data in before.items():
        assert after.get(name) in (data, complete.get(name)), f"{name} damaged"
    for name, data in after.items():
        if name not in before:
            assert data == complete.get(name), f"{name}: new and not complete"
    assert not [n for n in after if Path(n).name.startswith(".")], "temporary file left"


ANALYZE_OUTPUTS = ["--json", "out/report.json", "--tables", "out/tables", "--resamples", "100"]


@pytest.fixture()
def analyze_case(recorded_log: Path, tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    """A folder with a log, earlier outputs (to be kept intact) and the complete outputs."""
    reference = tmp_path / "reference"
    reference.mkdir()
    shutil.copy(recorded_log, reference / "log.mcap")
    cwd = os.getcwd()
    os.chdir(reference)
    try:
        assert main(["analyze", "log.mcap", *ANALYZE_OUTPUTS]) == 0
    finally:
        os.chdir(cwd)
    complete = _files(reference)
    work = tmp_path / "work"
    (work / "out" / "tables").mkdir(parents=True)
    shutil.copy(recorded_log, work / "log.mcap")
    (work / "out" / "report.json").write_text('{"previous": true}\n')
    (work / "out" / "tables" / "table2.md").write_text("previous table\n")
    return work, complete


def test_full_disk_during_analyze(analyze_case: tuple[Path, dict[str, bytes]]) -> None:
    work, complete = analyze_case
    before = _files(work)
    result = _scps_limited(1500, "analyze", "log.mcap", *ANALYZE_OUTPUTS, cwd=work)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "File too large" in result.stderr, result.stderr
    _assert_complete_or_absent(_files(work), before, complete)
    assert (work / "out" / "report.json").read_bytes() == before["out/report.json"]


def test_full_disk_during_replay(recorded_log: Path, tmp_path: Path) -> None:
    shutil.copy(recorded_log, tmp_path / "log.mcap")
    (tmp_path / "replay.json").write_text("previous\n")
    before = _files(tmp_path)
    result = _scps_limited(2000, "replay", "log.mcap", "--json", "replay.json", cwd=tmp_path)
    assert result.returncode == 2 and "File too large" in result.stderr, result.stderr
    assert _files(tmp_path) == before


def test_full_disk_during_replay_save(recorded_log: Path, tmp_path: Path) -> None:
    """Rerun's file writer fails on a full disk: one error line (after Rerun's own log lines),
    exit 2, no .rrd (#24 item 12)."""
    shutil.copy(recorded_log, tmp_path / "log.mcap")
    before = _files(tmp_path)
    result = _scps_limited(2000, "replay", "log.mcap", "--save", "out.rrd", cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("scps replay: error: cannot write out.rrd") and "disk full" in last
    assert _files(tmp_path) == before


def test_full_disk_during_record(recorded_log: Path, tiny_model: Path, short_env: Path,
                                 tmp_path: Path) -> None:
    """The log stops where the disk filled: no final file, a ``.partial`` that reads as the
    torn prefix it is, and the files that were there before untouched."""
    (tmp_path / "keep.mcap").write_bytes(recorded_log.read_bytes())
    before = _files(tmp_path)
    limit = len(recorded_log.read_bytes()) * 2 // 3
    result = _scps_limited(limit, "record", "--model", str(tiny_model), "--env", str(short_env),
                           "--episodes", "3", "--workers", "1", "--no-progress", "--out",
                           "out.mcap", cwd=tmp_path)
    assert result.returncode == 2 and "File too large" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1
    assert not (tmp_path / "out.mcap").exists()
    contents = read_log(partial_path(tmp_path / "out.mcap"))
    assert contents.truncated and len(contents.episodes) < 3
    after = _files(tmp_path)
    assert {k: after[k] for k in before} == before


def _wait_for(predicate: object, timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _episodes_on_disk(path: Path) -> int:
    try:
        return len(read_log(path).episodes)
    except ScpsError:
        return 0


def test_sigterm_mid_record_exits_143_cleanly(tiny_model: Path, short_env: Path,
                                              recorded_log: Path, tmp_path: Path) -> None:
    """With two workers: one line, exit 143, no worker tracebacks or leaked semaphores, and
    the finished episodes in a readable ``.partial``."""
    (tmp_path / "keep.mcap").write_bytes(recorded_log.read_bytes())
    before = _files(tmp_path)
    out = tmp_path / "out.mcap"
    process = subprocess.Popen(
        [sys.executable, "-m", "scps.cli", "record", "--model", str(tiny_model), "--env",
         str(short_env), "--episodes", "400", "--workers", "2", "--no-progress", "--out",
         str(out)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=_env())
    try:
        _wait_for(lambda: _episodes_on_disk(partial_path(out)) >= 2
                  or process.poll() is not None)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 143, stderr
    assert stderr.strip().splitlines() == ["scps record: terminated"], stderr
    assert not out.exists()
    contents = read_log(partial_path(out))
    assert 2 <= len(contents.episodes) < 400
    assert contents.completeness_note() is not None
    after = _files(tmp_path)
    assert {k: after[k] for k in before} == before


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_mid_analyze_leaves_outputs_complete_or_absent(
        analyze_case: tuple[Path, dict[str, bytes]], signum: int, code: int) -> None:
    work, complete = analyze_case
    before = _files(work)
    process = subprocess.Popen(
        [sys.executable, "-m", "scps.cli", "analyze", "log.mcap", *ANALYZE_OUTPUTS],
        cwd=work, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        assert process.stdout is not None
        process.stdout.readline()  # the overview table is printed: the outputs come next
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode in (0, code), stderr
    if process.returncode == code:
        assert stderr.strip().splitlines()[-1].startswith("scps analyze: "), stderr
    assert "Traceback" not in stderr
    _assert_complete_or_absent(_files(work), before, complete)
