"""The Ray backend: same payloads as the local backend, chunking, a killed worker, a killed driver.

One local Ray instance (2 CPUs, 127.0.0.1, no dashboard) serves the module and is shut down at its
end; the driver-kill test starts its own in a subprocess, which it kills and then cleans up after.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader

from record.runner.config import RunConfig, Task, task_path
from record.runner.ray_backend import chunk_size
from record.runner.run import run_tasks

pytestmark = pytest.mark.slow  # the Ray backend: most tests here start a Ray instance

ray = pytest.importorskip("ray", reason="the Ray backend's tests need ray (pip install -e '.[ray]')")

WORKER_TITLE = b"ray::simulate_unit"


def payloads(path: Path) -> list[tuple[str, bytes]]:
    """Every message of a log as (topic, payload), in file order."""
    with path.open("rb") as handle:
        return [(c.topic, m.data) for _, c, m in NonSeekingReader(handle).iter_messages(
            log_time_order=False)]


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
             logging_level="WARNING")
    yield
    ray.shutdown()


def _tasks(root: Path, model: Path, env: Path, episodes: int = 3) -> list[Task]:
    config = RunConfig(env=str(env), model=model, episodes=episodes)
    return [Task(c, k, task_path(root, c, k)) for c in (config, config.with_(method="fixed"))
            for k in range(2)]


def test_highway_env_units_are_about_four_per_cpu() -> None:
    assert chunk_size(15000, 64) == 59 and chunk_size(3, 8) == 1


@pytest.mark.parametrize("sim", ["batch", "highway-env"])
def test_ray_logs_hold_the_local_payloads(local_ray: None, tmp_path: Path, tiny_model: Path,
                                          short_env: Path, sim: str) -> None:
    """The batch simulator and highway-env on Ray: the local backend's logs, byte for byte."""
    local = _tasks(tmp_path / "local", tiny_model, short_env)
    remote = _tasks(tmp_path / "ray", tiny_model, short_env)
    run_tasks(local, workers=1, progress=False)
    run_tasks(remote, workers=2, progress=False, backend="ray", sim=sim)
    for a, b in zip(local, remote, strict=True):
        assert payloads(a.path) == payloads(b.path)
        assert a.path.read_bytes() == b.path.read_bytes()


def _kill_first_worker(killed: list[int], stop: threading.Event) -> None:
    """SIGKILL the first process running a chunk, once it has run for 0.3 s (mid-task)."""
    while not stop.is_set() and not killed:
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if cmdline.startswith(WORKER_TITLE):
                time.sleep(0.3)
                os.kill(int(pid), signal.SIGKILL)
                killed.append(int(pid))
                return
        time.sleep(0.05)


def test_a_killed_worker_loses_and_duplicates_nothing(local_ray: None, tmp_path: Path,
                                                      tiny_model: Path, short_env: Path) -> None:
    clean = _tasks(tmp_path / "clean", tiny_model, short_env, episodes=4)[:1]
    faulty = _tasks(tmp_path / "faulty", tiny_model, short_env, episodes=4)[:1]
    run_tasks(clean, workers=1, progress=False)
    killed: list[int] = []
    stop = threading.Event()
    killer = threading.Thread(target=_kill_first_worker, args=(killed, stop), daemon=True)
    killer.start()
    try:
        run_tasks(faulty, workers=2, progress=False, backend="ray")
    finally:
        stop.set()
        killer.join(10)
    assert killed, "no Ray worker was seen running a chunk"
    assert payloads(faulty[0].path) == payloads(clean[0].path)


def test_a_bad_ray_address_is_one_line(tmp_path: Path, tiny_model: Path, short_env: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "scps.cli", "record", "--env", str(short_env), "--model",
         str(tiny_model), "--episodes", "1", "--backend", "ray", "--ray-address", "127.0.0.1:9",
         "--out", str(tmp_path / "x.mcap"), "--no-progress"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "Ray" in result.stderr.strip().splitlines()[-1]
    assert not list(tmp_path.glob("x.mcap*"))


def _record_cmd(out: Path, model: Path, env: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "scps.cli", "record", "--env", str(env), "--model", str(model),
            "--episodes", "2", "--experiments", "3", "--out", str(out), "--no-progress", *extra]


def _kill_session_leftovers(session: int) -> None:
    """SIGKILL whatever is left of the driver's session (Ray's processes), for 30 s at most."""
    deadline = time.monotonic() + 30
    while (left := _session_processes(session)) and time.monotonic() < deadline:
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)


def _session_processes(session: int) -> list[int]:
    """Processes still alive in session ``session`` (what a killed driver left running)."""
    alive = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[3]) == session and fields[0] != "Z":
            alive.append(int(pid))
    return alive


def test_a_killed_driver_resumes_to_the_same_logs(tmp_path: Path, tiny_model: Path,
                                                  short_env: Path) -> None:
    out, clean = tmp_path / "grid", tmp_path / "clean"
    subprocess.run(_record_cmd(clean, tiny_model, short_env, "--workers", "1"), check=True,
                   capture_output=True, timeout=300, cwd=tmp_path)
    driver = subprocess.Popen(_record_cmd(out, tiny_model, short_env, "--backend", "ray",
                                          "--workers", "2"),
                              cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    first = sorted(clean.rglob("*.mcap"))[0].relative_to(clean)
    try:
        deadline = time.monotonic() + 240
        while not (out / first).exists() and driver.poll() is None:
            assert time.monotonic() < deadline, "the first log never appeared"
            time.sleep(0.1)
    finally:
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait(30)
        _kill_session_leftovers(driver.pid)
    assert len(list(out.rglob("*.mcap"))) < 6, "the driver finished before it was killed"
    before = (out / first).read_bytes()
    subprocess.run(_record_cmd(out, tiny_model, short_env, "--workers", "2"), check=True,
                   capture_output=True, timeout=300, cwd=tmp_path)
    assert (out / first).read_bytes() == before
    for log in sorted(clean.rglob("*.mcap")):
        assert payloads(out / log.relative_to(clean)) == payloads(log)


def test_without_ray_the_backend_says_how_to_install_it(tmp_path: Path, tiny_model: Path,
                                                        short_env: Path) -> None:
    (tmp_path / "ray.py").write_text("raise ImportError('no ray here')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    result = subprocess.run(_record_cmd(tmp_path / "out", tiny_model, short_env, "--backend",
                                        "ray"), capture_output=True, text=True, timeout=120,
                            cwd=tmp_path, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "scps record: error: the Ray backend needs Ray: pip install 'scps[ray]' "
        "(in a checkout: pip install -e \".[ray]\")"]
    assert not (tmp_path / "out").exists()


def test_a_listener_that_never_answers_fails_in_seconds(tmp_path: Path, tiny_model: Path,
                                                        short_env: Path) -> None:
    """A TCP listener on 127.0.0.1 that accepts nothing and says nothing: one line within
    seconds (the progress bar on: no stray bar before the error), no output."""
    import socket

    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        port = listener.getsockname()[1]
        start = time.monotonic()
        result = subprocess.run(
            [sys.executable, "-m", "scps.cli", "record", "--env", str(short_env), "--model",
             str(tiny_model), "--episodes", "1", "--backend", "ray", "--ray-address",
             f"127.0.0.1:{port}", "--out", str(tmp_path / "x.mcap")],
            capture_output=True, text=True, timeout=120, cwd=tmp_path)
        elapsed_s = time.monotonic() - start
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        f"scps record: error: the Ray cluster at '127.0.0.1:{port}' does not answer: a "
        "connection opens but nothing comes back within 5 s"], result.stderr
    assert elapsed_s < 100
    assert not list(tmp_path.glob("x.mcap*"))


def test_sigterm_of_a_ray_run_exits_143_with_one_line(tmp_path: Path, tiny_model: Path,
                                                      short_env: Path) -> None:
    """SIGTERM mid-run (a local Ray instance the driver started): exit 143, one line, no Ray
    stack dump, the finished episodes in a readable .partial, nothing of Ray left running."""
    from record.logs.logfile import partial_path
    from record.logs.logread import read_log

    out = tmp_path / "t.mcap"
    driver = subprocess.Popen(
        [sys.executable, "-m", "scps.cli", "record", "--env", str(short_env), "--model",
         str(tiny_model), "--episodes", "400", "--sim", "highway-env", "--backend", "ray",
         "--workers", "2", "--out", str(out), "--no-progress"],
        cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True)
    try:
        deadline = time.monotonic() + 240
        while driver.poll() is None and time.monotonic() < deadline:
            if partial_path(out).exists() and len(read_log(partial_path(out)).episodes) >= 2:
                break
            time.sleep(0.1)
        driver.send_signal(signal.SIGTERM)
        _, stderr = driver.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):  # none left: the driver stopped them
            os.killpg(driver.pid, signal.SIGKILL)
        driver.wait(30)
        _kill_session_leftovers(driver.pid)
    assert driver.returncode == 143, stderr
    assert stderr.strip().splitlines() == ["scps record: terminated"], stderr
    assert not out.exists() and len(read_log(partial_path(out)).episodes) >= 2
