"""Outputs, work files, inputs and user code that cannot be turned against the user (#24 items 1,
2, 6, 7, 10, 14, 15): devices and FIFOs, planted symlinks, a re-run over a ``.partial``, a
dataset replaced as a set, read-only context, bounded sizes.

The device case uses a character device node made with ``mknod`` in a temporary folder (root
only), never the real ``/dev/null``.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from record.logs.logfile import LogWriter, finished_episodes, partial_path
from record.logs.logread import episode_records, read_log
from scps.cli import main
from scps.errors import ScpsError
from scps.outputs import atomic_directory, atomic_output, write_text

REPO = Path(__file__).resolve().parents[1]
RUN_SCPS = "import sys; from scps.cli import main; sys.exit(main(sys.argv[1:]))"


def _one_line_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str], expected: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err, err


# ----------------------------------------------------------------------------- item 1: outputs
@pytest.mark.skipif(os.geteuid() != 0, reason="mknod of a character device needs root")
def test_a_device_node_is_written_through_never_replaced(recorded_log: Path, tmp_path: Path) -> None:
    node = tmp_path / "outs" / "n"
    node.parent.mkdir()
    os.mknod(node, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # the null device, in a tmp folder
    assert main(["replay", str(recorded_log), "--json", str(node)]) == 0
    assert stat.S_ISCHR(node.lstat().st_mode) and node.stat().st_rdev == os.makedev(1, 3)
    assert sorted(p.name for p in node.parent.iterdir()) == ["n"]


def test_a_symlinked_output_replaces_its_target_and_keeps_the_link(tmp_path: Path) -> None:
    target = tmp_path / "real.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_text(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "nowhere" / "x.json")
    with pytest.raises(ScpsError, match="dangling symlink"):
        write_text(dangling, "x")


def test_a_fifo_output_is_written_through_or_refused_at_once(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    start = time.monotonic()
    with pytest.raises(ScpsError, match="is a FIFO that no process reads"):
        write_text(fifo, "unread")
    assert time.monotonic() - start < 5
    received: list[bytes] = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()))
    reader.start()
    time.sleep(0.2)
    write_text(fifo, "hello\n" * 50_000)  # more than a pipe buffer
    reader.join(10)
    assert received == [b"hello\n" * 50_000] and stat.S_ISFIFO(fifo.lstat().st_mode)


def test_replacing_a_private_output_keeps_it_private(tmp_path: Path) -> None:
    secret = tmp_path / "report.json"
    secret.write_text("old")
    secret.chmod(0o600)
    write_text(secret, "new")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600 and secret.read_text() == "new"


def test_a_250_character_name_works_and_a_too_long_one_is_refused_first(tmp_path: Path) -> None:
    name = "r" * 245 + ".json"
    with atomic_output(tmp_path / name) as temporary:
        assert len(temporary.name) <= 255
        temporary.write_text("{}")
    assert (tmp_path / name).read_text() == "{}"
    with pytest.raises(ScpsError, match=r"file name too long \(256 bytes, at most 255\)"):
        write_text(tmp_path / ("r" * 251 + ".json"), "{}")


def test_record_refuses_a_log_name_whose_partial_is_too_long_before_the_work(
        tiny_model: Path, short_env: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / ("x" * 245 + ".mcap")  # 250 characters; .partial makes 258
    _one_line_exit_2(capsys, ["record", "--episodes", "1", "--model", str(tiny_model), "--env",
                              str(short_env), "--out", str(out)], "file name too long (258 bytes")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- item 2: work files
def test_a_symlink_planted_at_the_partial_name_is_refused(tiny_model: Path, short_env: Path,
                                                          tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "sl").mkdir()
    (tmp_path / "sl" / "x.mcap.partial").symlink_to("../victim.txt")
    _one_line_exit_2(capsys, ["record", "--episodes", "1", "--model", str(tiny_model), "--env",
                              str(short_env), "--out", str(tmp_path / "sl" / "x.mcap")],
                     "is a symlink; a work file is never written through one")
    assert victim.read_text() == "precious"


# ----------------------------------------------------------------------------- item 6: re-run
def test_a_rerun_keeps_the_old_partials_episodes_until_it_has_more(recorded_log: Path,
                                                                   tmp_path: Path) -> None:
    records = episode_records(recorded_log)
    metadata = read_log(recorded_log).metadata
    target = tmp_path / "x.mcap"
    partial = partial_path(target)
    with pytest.raises(KeyboardInterrupt), LogWriter(target, metadata) as log:
        for record in records[:2]:
            log.write_episode(record)
        raise KeyboardInterrupt  # the first run is stopped after 2 episodes
    old = partial.read_bytes()
    assert finished_episodes(partial) == 2
    with pytest.raises(KeyboardInterrupt), LogWriter(target, metadata) as log:
        log.write_episode(records[0])
        assert partial.read_bytes() == old  # 1 < 2: the old .partial is untouched
        log.write_episode(records[1])
        assert partial.read_bytes() == old  # 2 = 2: still the old one
        raise KeyboardInterrupt  # the second run is stopped at 2 episodes
    assert partial.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == [partial.name]  # no temporary left
    with LogWriter(target, metadata) as log:
        for number, record in enumerate(records, 1):
            log.write_episode(record)
            assert finished_episodes(partial) == max(2, number)
        log.mark_complete()
    assert len(read_log(target).episodes) == 3 and not partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_a_second_writer_is_refused_after_the_switch(recorded_log: Path, tmp_path: Path) -> None:
    records = episode_records(recorded_log)
    metadata = read_log(recorded_log).metadata
    target = tmp_path / "x.mcap"
    with pytest.raises(KeyboardInterrupt), LogWriter(target, metadata) as log:
        log.write_episode(records[0])
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt), LogWriter(target, metadata) as log:
        log.write_episode(records[0])
        log.write_episode(records[1])  # now the .partial is this writer's new file
        with pytest.raises(ScpsError, match="being written by another process"), \
                LogWriter(target, metadata):
            pass
        raise KeyboardInterrupt
    assert finished_episodes(partial_path(target)) == 2


# ----------------------------------------------------------------------------- item 7: dataset
def test_a_dataset_is_replaced_as_a_set(tmp_path: Path) -> None:
    directory = tmp_path / "D"
    names = ("a.parquet", "manifest.json")
    with atomic_directory(directory, allowed=names) as staging:
        for name in names:
            (staging / name).write_text(f"old {name}")
    before = {p.name: p.read_text() for p in directory.iterdir()}
    for failure in (OSError(28, "No space left on device"), KeyboardInterrupt()):
        with pytest.raises(type(failure)), atomic_directory(directory, allowed=names) as staging:
            (staging / "a.parquet").write_text("new")
            raise failure
        assert {p.name: p.read_text() for p in directory.iterdir()} == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]
    with atomic_directory(directory, allowed=names) as staging:
        (staging / "a.parquet").write_text("new")
    assert [p.name for p in directory.iterdir()] == ["a.parquet"]  # the whole set is the new one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]
    (directory / "notes.txt").write_text("mine")
    with pytest.raises(ScpsError, match=r"holds other files than the ones it is written with "
                                        r"\(notes.txt\)"), \
            atomic_directory(directory, allowed=names):
        pass
    assert (directory / "notes.txt").read_text() == "mine"


def test_an_export_killed_mid_write_leaves_the_previous_dataset_readable(
        recorded_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import analyze.dataset as dataset_module
    from analyze.dataset import load_dataset

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(recorded_log, logs / "a.mcap")
    export = tmp_path / "D"
    argv = ["analyze", str(logs), "--export-dataset", str(export), "--resamples", "100"]
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in export.iterdir()}
    calls = iter(range(100))

    def dying(*args: object, **kwargs: object) -> bytes:
        if next(calls) == 1:
            raise KeyboardInterrupt  # a kill after the first Parquet file
        return real(*args, **kwargs)  # type: ignore[arg-type]

    real = dataset_module._encoded
    monkeypatch.setattr(dataset_module, "_encoded", dying)
    assert main(argv) == 130  # "scps analyze: interrupted"
    assert {p.name: p.read_bytes() for p in export.iterdir()} == before
    assert len(load_dataset(export).runs) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D", "logs"]


def test_outputs_inside_the_dataset_directory_are_refused_first(
        recorded_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    export = tmp_path / "D"
    _one_line_exit_2(capsys, ["analyze", str(recorded_log), "--export-dataset", str(export),
                              "--tables", str(export)], "--tables would write into")
    _one_line_exit_2(capsys, ["analyze", str(recorded_log), "--export-dataset", str(export),
                              "--json", str(export / "r.json")], "--json would write into")
    assert not export.exists()


# ----------------------------------------------------------------------------- item 10: user code
def test_a_policy_that_changes_obs_in_place_does_not_change_the_observation() -> None:
    from record.agents.policy import FunctionAgent

    def vandal(obs: np.ndarray) -> np.ndarray:
        obs[...] = 0.0
        return np.arange(5.0)

    obs = np.ones((5, 5), dtype=np.float32)
    agent = FunctionAgent(vandal)
    assert agent(obs).tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert (obs == 1.0).all()


TERMS = """
import numpy as np

def vandal(scene, ctx):
    ctx.next_speed_mps[...] = 0.0
    return np.zeros((len(scene), 5))

def huge(scene, ctx):
    return np.full((len(scene), 5), 1e308)
"""


def _profile(folder: Path, module: str, function: str, weight: float) -> Path:
    path = folder / f"{function}.toml"
    path.write_text(textwrap.dedent(f"""
        name = "{function}"
        [norms]
        speed_limit_mps = 25.0
        following_distance_m = 15.0
        min_ttc_s = 3.0
        lane_preference = "right"
        [norms.custom.Mine]
        function = "{module}:{function}"
        weight = {weight}
        """))
    return path


@pytest.mark.parametrize("function, weight, expected", [
    ("vandal", 1.0, "raised ValueError: assignment destination is read-only"),
    ("huge", 10.0, "weight 10.0 x value 1e+308 overflows a float"),
])
def test_profiles_check_catches_a_term_that_writes_the_context_or_overflows(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], function: str, weight: float,
        expected: str) -> None:
    module = f"files_terms_{function}"
    (tmp_path / f"{module}.py").write_text(TERMS)
    path = _profile(tmp_path, module, function, weight)
    assert main(["profiles", "check", str(path)]) == 2
    captured = capsys.readouterr()
    assert expected in captured.out + captured.err
    from scps.profiles import load_profile
    from scps.termcheck import check_profile_terms

    _, problems = check_profile_terms(load_profile(path))
    assert len(problems) == 1 and expected in problems[0], problems


# ----------------------------------------------------------------------------- items 14, 15: inputs
@pytest.mark.parametrize("argv, expected", [
    (["replay", "LOG", "--episodes", "0-2000000000"], "selects more than 100000 episodes"),
    (["analyze", "LOG", "--resamples", "100000000"], "--resamples must be in 100..100000"),
    (["record", "--experiments", "100000000"], "--experiments must be in 1..1000"),
    (["train", "--n-envs", "100000"], "--n-envs must be in 1..4096"),
    (["train", "--n-envs", "4000", "--sim", "highway-env"], "with highway-env (four subprocesses"),
    (["profiles", "check", "/dev/zero"], "profile '/dev/zero' is a device"),
])
def test_sizes_are_bounded_with_the_bound_in_the_message(
        argv: list[str], expected: str, recorded_log: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(recorded_log) if a == "LOG" else a for a in argv]
    if argv[0] in ("record", "train"):
        argv += ["--out", str(tmp_path / "out")]
    _one_line_exit_2(capsys, argv, expected)
    assert not (tmp_path / "out").exists()


def test_an_env_file_linked_to_dev_zero_is_refused(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "env.json").symlink_to("/dev/zero")
    _one_line_exit_2(capsys, ["record", "--env", str(tmp_path / "env.json"), "--out",
                              str(tmp_path / "o")], "is a device; give a regular file")


@pytest.mark.parametrize("flag", ["--env", "--profile", "--json"])
def test_a_fifo_as_input_or_output_does_not_hang(flag: str, recorded_log: Path,
                                                 tmp_path: Path) -> None:
    fifo = tmp_path / ("f.json" if flag != "--profile" else "f.toml")
    os.mkfifo(fifo)
    argv = (["replay", str(recorded_log), "--json", str(fifo)] if flag == "--json" else
            ["record", "--episodes", "1", flag, str(fifo), "--out", str(tmp_path / "x.mcap")])
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", RUN_SCPS, *argv], capture_output=True,
                          text=True, timeout=120, env=env)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "FIFO" in done.stderr, done.stderr


def test_a_folder_named_like_a_log_does_not_break_verify(recorded_log: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "folder.mcap").mkdir()
    shutil.copy(recorded_log, tmp_path / "a.mcap")
    assert main(["verify", str(tmp_path)]) == 0
    assert "folder.mcap" not in capsys.readouterr().out


def test_guarantees_doc_names_devices_symlinks_shared_tmp_and_resume() -> None:
    text = (REPO / "docs" / "guarantees.md").read_text()
    for heading in ("## Devices and FIFOs", "## Symlinks", "## Shared /tmp", "## Resume"):
        assert heading in text, heading
