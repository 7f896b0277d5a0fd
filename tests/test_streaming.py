"""Streamed, crash-safe recording: each episode reaches its log as soon as it and every earlier
one of that log are done, whatever the executor; a killed driver keeps every written episode and
a re-run completes the log; a dead worker stops the run with one line instead of a hang."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from record.logs.logfile import LogError, partial_path
from record.logs.logread import read_log
from record.runner.config import RunConfig, Task
from record.runner.executors import WorkerLostError
from record.runner.run import run_tasks
from record.runner.work import plan_units

DEADLINE_S = 240


def _episodes(path: Path) -> int:
    """Finished episodes in a log being written (0 before its first bytes)."""
    try:
        return len(read_log(path).episodes) if path.exists() else 0
    except LogError:
        return 0


def _wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _record(short_env: Path, model: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "scps.cli", "record", "--env", str(short_env), "--model",
            str(model), "--out", str(out), "--no-progress", *extra]


def test_units_expand_back_to_the_jobs(short_env: Path) -> None:
    tasks = [Task(RunConfig(env=str(short_env), episodes=7), k, Path(f"{k}.mcap")) for k in range(3)]
    jobs = [(t, e) for t in tasks for e in range(7)]
    for sim, slots, single in (("batch", 2, 1), ("batch", 5, 1), ("highway-env", 2, 3)):
        units = plan_units(jobs, sim, slots=slots, single_size=single)
        assert [(t, e) for u in units for _, t, e in u.jobs] == jobs
        assert [p for u in units for p, _, _ in u.jobs] == list(range(len(jobs)))
        assert all(u.batched == (sim == "batch") for u in units)
    assert len(plan_units(jobs, "batch", slots=2, single_size=1)) == 2
    assert max(len(u.jobs) for u in plan_units(jobs, "highway-env", slots=2, single_size=3)) == 3


def test_kill_minus_nine_keeps_every_streamed_episode(tiny_model: Path, short_env: Path,
                                                      tmp_path: Path) -> None:
    """Batch simulator, two workers: SIGKILL of ``scps record`` as soon as its log holds its
    first episodes keeps every one of them, the workers leave quietly, and a re-run completes
    the log to the bytes of an uninterrupted run."""
    args = ("--sim", "batch", "--workers", "2", "--episodes", "300", "--method", "fixed")
    out = tmp_path / "killed.mcap"
    process = subprocess.Popen(_record(short_env, tiny_model, out, *args),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: _episodes(partial_path(out)) >= 1 or process.poll() is not None,
                  "the first episodes")
        seen = _episodes(partial_path(out))
        process.kill()
        _, stderr = process.communicate(timeout=DEADLINE_S)  # EOF once the workers are gone too
    finally:
        process.kill()
    assert not out.exists(), "the run finished before the kill: give it more episodes"
    kept = read_log(partial_path(out))
    assert seen >= 1 and len(kept.episodes) >= seen
    assert [int(e.episode) for e in kept.episodes] == list(range(len(kept.episodes)))
    assert "Traceback" not in stderr and "Error" not in stderr, stderr
    rerun = subprocess.run(_record(short_env, tiny_model, out, *args), capture_output=True,
                           text=True, timeout=DEADLINE_S)
    assert rerun.returncode == 0, rerun.stderr
    whole = tmp_path / "whole.mcap"
    subprocess.run(_record(short_env, tiny_model, whole, "--sim", "batch", "--workers", "1",
                           *args[4:]),
                   check=True, capture_output=True, timeout=DEADLINE_S)
    assert out.read_bytes() == whole.read_bytes()


def test_a_killed_pool_worker_is_one_line_and_keeps_the_episodes(tiny_model: Path,
                                                                  short_env: Path,
                                                                  tmp_path: Path) -> None:
    """highway-env, two workers: SIGKILL of one worker mid-run (as the OOM killer does) stops
    the run at once with one line naming it; every episode written stays in the .partial."""
    out = tmp_path / "lost.mcap"
    process = subprocess.Popen(_record(short_env, tiny_model, out, "--sim", "highway-env",
                                       "--workers", "2", "--episodes", "400"),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: _episodes(partial_path(out)) >= 2 or process.poll() is not None,
                  "two episodes")
        workers = _children(process.pid)
        assert len(workers) == 2, workers
        seen = _episodes(partial_path(out))
        os.kill(workers[0], signal.SIGKILL)
        _, stderr = process.communicate(timeout=DEADLINE_S)
    finally:
        process.kill()
    assert process.returncode == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert f"(pid {workers[0]}) was killed by SIGKILL while simulating episode" in lines[0]
    assert not out.exists() and len(read_log(partial_path(out)).episodes) >= seen


def exit_on_second_call(obs: object) -> list[float]:
    """A policy that kills its process on its second call (``os._exit``): the driver calls it
    once (its check), each worker dies at its second step, whichever episodes it gets."""
    exit_on_second_call.calls += 1  # type: ignore[attr-defined]
    if exit_on_second_call.calls == 2:  # type: ignore[attr-defined]
        os._exit(3)
    return [0.0, 1.0, 0.0, 0.0, 0.0]


exit_on_second_call.calls = 0  # type: ignore[attr-defined]


@pytest.mark.slow  # starts worker processes
def test_a_policy_calling_os_exit_in_a_worker_fails_the_run(short_env: Path,
                                                           tmp_path: Path) -> None:
    config = RunConfig(env=str(short_env), episodes=6, policy=f"{__name__}:exit_on_second_call")
    task = Task(config, 0, tmp_path / "exit.mcap")
    with pytest.raises(WorkerLostError, match=r"worker process \d of 2 \(pid \d+\) exited with "
                       r"code 3 while simulating episode \d of "):
        run_tasks([task], workers=2, progress=False, sim="highway-env")
    assert not task.path.exists()  # no episode finished: no log was started either
    assert _episodes(partial_path(task.path)) == 0
