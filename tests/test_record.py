"""Recording: the log holds every field, offline equals online, determinism, bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from log_reference import iter_steps
from mcap.reader import NonSeekingReader

from record.logs import schema
from record.logs.logfile import LogError
from record.logs.logread import read_columns, read_log
from record.logs.schema import ACTION_FIELDS, SCALAR_FIELDS
from record.logs.verify import verify_log
from record.runner.config import RunConfig, Task, episode_seed, task_path
from record.runner.grid import paper_grid
from record.runner.run import run_tasks
from scps.errors import ScpsError
from scps.shaping import shape
from scps.supervisor import softmax

REQUIRED_STEP_FIELDS = (
    "episode", "step", "is_first", "is_last", "is_terminal", "observation", "q_values",
    "probs_base", "probs_filtered", "probs_shaped", "beta", "kl", "branch", "action", "reward",
    "speed", "crashed", "violation", "cost", "ttc_front", "scene", *schema.CONSTRAINT_FIELDS,
    *schema.NORM_FIELDS,
)
REQUIRED_EPISODE_FIELDS = ("episode", "seed", "length", "crashed", "truncated", "return", "cost")
RUN_KEYS = ("schema_version", "method", "filter", "delta", "beta", "profile_toml", "env_config",
            "model_path", "model_sha256", "base_seed", "experiment", "temperature",
            "action_selection", "package_versions", "git_commit")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the ``scps`` command in a subprocess."""
    return subprocess.run([sys.executable, "-m", "scps.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_schema_has_every_required_field() -> None:
    step_fields = {f.name for f in schema.Step.DESCRIPTOR.fields}
    episode_fields = {f.name for f in schema.Episode.DESCRIPTOR.fields}
    assert set(REQUIRED_STEP_FIELDS) <= step_fields
    assert set(REQUIRED_EPISODE_FIELDS) <= episode_fields


def test_log_metadata_and_episodes(recorded_log: Path) -> None:
    contents = read_log(recorded_log)
    assert set(RUN_KEYS) <= set(contents.metadata)
    assert contents.metadata["schema_version"] == str(schema.SCHEMA_VERSION)
    assert "speed_limit_mps" in contents.metadata["profile_toml"]
    assert [e.episode for e in contents.episodes] == [0, 1, 2]
    assert [e.seed for e in contents.episodes] == [episode_seed(239, 0, e) for e in range(3)]
    assert not contents.truncated and contents.incomplete_episodes == 0


def test_columns_equal_step_messages(recorded_log: Path) -> None:
    """The fast columnar copy equals the step messages decoded one by one."""
    _, columns = read_columns(recorded_log)
    steps = list(iter_steps(recorded_log))
    assert len(steps) == len(columns["step"])
    for name in SCALAR_FIELDS:
        np.testing.assert_array_equal([getattr(s, name) for s in steps], columns[name], name)
    for name in ACTION_FIELDS:
        logged = np.array([list(getattr(s, name)) for s in steps]).reshape(columns[name].shape)
        np.testing.assert_array_equal(logged, columns[name], name)
    obs = np.array([list(s.observation.values) for s in steps], dtype=np.float32)
    np.testing.assert_array_equal(obs.reshape(columns["observation"].shape), columns["observation"])
    assert list(steps[0].observation.shape) == list(columns["observation"].shape[1:])
    xs = np.concatenate([list(s.scene.x_m) for s in steps])
    np.testing.assert_array_equal(xs, columns["scene_x_m"])


def test_step_conventions(recorded_log: Path) -> None:
    _, c = read_columns(recorded_log)
    for episode in np.unique(c["episode"]):
        rows = c["episode"] == episode
        assert c["is_first"][rows].tolist() == [True] + [False] * (rows.sum() - 1)
        assert c["is_last"][rows].tolist() == [False] * (rows.sum() - 1) + [True]
        np.testing.assert_array_equal(c["step"][rows], np.arange(rows.sum()))
    np.testing.assert_array_equal(c["is_terminal"], c["is_last"] & c["crashed"])
    np.testing.assert_allclose(c["probs_base"], softmax(c["q_values"], 1.0), atol=1e-15)
    np.testing.assert_array_equal(c["action"], np.argmax(c["probs_shaped"], axis=1))
    out = shape(c["probs_base"], cost=c["cost"], violation=c["violation"], method="adaptive")
    np.testing.assert_allclose(c["probs_shaped"], out.probs, atol=1e-12)
    assert (c["kl"] <= 0.1 + 1e-9).all()


def test_log_time_is_monotonic_sim_time(recorded_log: Path) -> None:
    with recorded_log.open("rb") as handle:
        times = [m.log_time for _, _, m in NonSeekingReader(handle).iter_messages()]
    assert times == sorted(times)
    _, c = read_columns(recorded_log)
    assert times[-1] == (len(c["step"]) - 1) * 1_000_000_000


def test_offline_equals_online(recorded_log: Path) -> None:
    report = verify_log(recorded_log)
    assert report.ok, report.mismatches
    assert report.steps > 0
    result = run_cli("verify", str(recorded_log))
    assert result.returncode == 0 and "OK" in result.stdout


def test_verify_reports_a_tampered_log(recorded_log: Path, tmp_path: Path) -> None:
    """A log whose costs were edited must fail verification (the check can fail)."""
    from record.logs.logfile import LogWriter
    from record.logs.logread import episode_records

    contents = read_log(recorded_log)
    tampered = tmp_path / "tampered.mcap"
    with LogWriter(tampered, contents.metadata) as log:
        for record in episode_records(recorded_log):
            record.columns["SpeedNorm"][0, 3] = 1.0 - record.columns["SpeedNorm"][0, 3]
            log.write_episode(record)
        log.mark_complete()
    report = verify_log(tampered)
    assert report.mismatches.get("SpeedNorm") == len(contents.episodes)
    assert run_cli("verify", str(tampered)).returncode == 1


def test_unsupervised_is_the_greedy_dqn(tiny_model: Path, short_env: Path, tmp_path: Path) -> None:
    from record.agents.policy import load_policy

    path = tmp_path / "u.mcap"
    run_tasks([Task(RunConfig(env=str(short_env), model=tiny_model, episodes=2,
                              method="unsupervised"), 0, path)], progress=False)
    _, c = read_columns(path)
    policy = load_policy(tiny_model)
    np.testing.assert_array_equal(c["action"], np.argmax(c["q_values"], axis=1))
    # batched float32 matmuls round differently from the per-step ones
    np.testing.assert_allclose(policy.q_values(c["observation"]), c["q_values"], atol=1e-5)
    assert np.isnan(c["beta"]).all()


def _step_payloads(path: Path) -> list[bytes]:
    with path.open("rb") as handle:
        return [m.data for _, ch, m in NonSeekingReader(handle).iter_messages()
                if ch.topic == schema.STEP_TOPIC]


@pytest.mark.slow  # starts worker processes
def test_determinism_whatever_the_workers(tiny_model: Path, short_env: Path,
                                          tmp_path: Path) -> None:
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=3, method="fixed")
    tasks = {w: [Task(config, k, tmp_path / f"w{w}" / f"exp{k}.mcap") for k in range(2)]
             for w in (1, 2)}
    run_tasks(tasks[1], workers=1, progress=False)
    run_tasks(tasks[2], workers=2, progress=False)
    for k in range(2):
        assert _step_payloads(tasks[1][k].path) == _step_payloads(tasks[2][k].path)
    assert _step_payloads(tasks[1][0].path) != _step_payloads(tasks[1][1].path)


def test_sampling_is_seeded(tiny_model: Path, short_env: Path, tmp_path: Path) -> None:
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=2, sample=True)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    run_tasks([Task(config, 0, a)], progress=False)
    run_tasks([Task(config, 0, b)], progress=False)
    assert _step_payloads(a) == _step_payloads(b)
    assert read_log(a).metadata["action_selection"] == "sample"


def test_resume_skips_finished_files(tiny_model: Path, short_env: Path, tmp_path: Path) -> None:
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=1)
    task = Task(config, 0, task_path(tmp_path, config, 0))
    first = run_tasks([task], progress=False)
    mtime = task.path.stat().st_mtime_ns
    second = run_tasks([task], progress=False)
    assert not first[0].skipped and second[0].skipped
    assert task.path.stat().st_mtime_ns == mtime


def finished_episodes(partial: Path) -> int:
    """Episodes finished so far in a log being written: 0 before the file exists and before the
    writer has written the MCAP magic (under load a poll can land in between)."""
    if not partial.exists():
        return 0
    try:
        return len(read_log(partial).episodes)
    except LogError:
        if partial.stat().st_size < 8:
            return 0
        raise


def test_kill_minus_nine_leaves_readable_finished_episodes(tiny_model: Path, short_env: Path,
                                                           tmp_path: Path) -> None:
    import time

    out = tmp_path / "killed.mcap"
    partial = out.with_name(out.name + ".partial")
    proc = subprocess.Popen([sys.executable, "-m", "scps.cli", "record", "--env", str(short_env),
                             "--model", str(tiny_model), "--episodes", "200", "--workers", "1",
                             "--out", str(out), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if finished_episodes(partial) >= 2:
                break
            time.sleep(0.2)
        time.sleep(0.37)  # land somewhere inside an episode
    finally:
        proc.kill()
        proc.wait()
    assert not out.exists(), "a killed recording must not look complete"
    contents = read_log(partial)
    assert contents.truncated
    assert len(contents.episodes) >= 2
    _, columns = read_columns(partial)
    assert sorted(set(columns["episode"].tolist())) == list(range(len(contents.episodes)))
    with partial.open("rb") as handle:  # the plain mcap library reads it too, up to the tear
        episodes = 0
        try:
            for _, channel, _ in NonSeekingReader(handle).iter_messages(log_time_order=False):
                episodes += channel.topic == schema.EPISODE_TOPIC
        except Exception:  # noqa: BLE001 - the torn tail
            pass
    assert episodes == len(contents.episodes)
    # a second run replaces the partial file with a complete log
    result = run_cli("record", "--env", str(short_env), "--model", str(tiny_model),
                     "--episodes", "2", "--workers", "1", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert len(read_log(out).episodes) == 2 and not partial.exists()


@pytest.mark.parametrize(("args", "message"), [
    (("--model", "missing.zip"), "does not exist"),
    (("--env", "nowhere"), "unknown environment"),
    (("--profile", "reckless"), "reckless"),
    (("--delta", "0"), "--delta must be"),
    (("--delta", "nan"), "--delta must be"),
    (("--method", "magic"), "unknown method"),
    (("--episodes", "0"), "--episodes"),
    (("--workers", "0"), "--workers"),
])
def test_bad_input_is_one_clear_line(args: tuple[str, ...], message: str, tiny_model: Path,
                                     short_env: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    base = ["--model", str(tiny_model), "--env", str(short_env), "--episodes", "1"]
    result = run_cli("record", *base, *args, "--out", str(out), "--no-progress")
    assert result.returncode != 0
    assert message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir()), "no output may be left behind"


def test_corrupt_model_and_foreign_output(tiny_model: Path, short_env: Path,
                                          tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes(b"PK\x03\x04 definitely not a zip")
    result = run_cli("record", "--model", str(corrupt), "--env", str(short_env), "--out",
                     str(tmp_path / "a.mcap"))
    assert result.returncode != 0 and "not a Stable-Baselines3 zip" in result.stderr
    foreign = tmp_path / "b.mcap"
    foreign.write_bytes(b"someone else's data")
    result = run_cli("record", "--model", str(tiny_model), "--env", str(short_env), "--out",
                     str(foreign), "--episodes", "1")
    assert result.returncode != 0 and "refusing to overwrite" in result.stderr
    assert foreign.read_bytes() == b"someone else's data"
    assert "Traceback" not in result.stderr


def test_safe_loader_matches_sb3(tiny_model: Path) -> None:
    import torch
    from stable_baselines3 import DQN

    from record.agents.policy import load_policy

    obs = np.random.default_rng(0).normal(size=(16, 5, 5)).astype(np.float32)
    ours = load_policy(tiny_model).q_values(obs)
    theirs = DQN.load(tiny_model, device="cpu").q_net(torch.as_tensor(obs)).detach().numpy()
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)


def test_episode_seed_scheme() -> None:
    assert episode_seed(239, 0, 0) == 2_390_000
    assert episode_seed(239, 4, 99) == 2_394_099


def test_paper_grid() -> None:
    grid = paper_grid(RunConfig(profile="efficient", delta=5.0, episodes=7))
    assert sum(c.profile == "efficient" for c in grid) == 4  # only Table 2's shaping methods
    assert all(c.episodes == 7 for c in grid)
    assert grid[0].method == "unsupervised" and grid[0].env == "in-distribution"
    slugs = [c.slug() for c in grid]
    assert len(slugs) == len(set(slugs)) == 30
    sweep = sorted(c.delta for c in grid if c.env == "in-distribution" and c.method == "adaptive"
                   and c.profile == "cautious" and c.filter)
    assert sweep == [0.01, 0.0316, 0.1, 0.3162, 1.0, 3.162, 10.0]
    assert sum(not c.filter for c in grid) == 8
    assert sum(c.env == "zero-shot" and c.filter for c in grid) == 6


def test_rerun_mcap_loader_decodes_the_fields(recorded_log: Path) -> None:
    """The file opens unchanged in Rerun's MCAP loader with the step fields decoded."""
    import rerun.chunk as rc

    store = rc.McapReader(str(recorded_log)).stream().collect()
    table = store.reader("message_log_time", contents=schema.STEP_TOPIC).to_arrow_table()
    column = f"{schema.STEP_TOPIC}:{schema.PACKAGE}.Step:message"
    _, columns = read_columns(recorded_log)
    assert table.num_rows == len(columns["step"])
    decoded = table.column(column).type.value_type
    names = {decoded.field(i).name for i in range(decoded.num_fields)}
    assert set(REQUIRED_STEP_FIELDS) <= names
    first = table.column(column)[0].as_py()[0]
    assert first["probs_shaped"] == columns["probs_shaped"][0].tolist()


def test_plain_mcap_protobuf_decoder(recorded_log: Path) -> None:
    """Any protobuf-aware MCAP reader decodes the file from its embedded schema alone."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    _, columns = read_columns(recorded_log)
    with recorded_log.open("rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        actions = [m.action for _, _, _, m in reader.iter_decoded_messages(
            topics=[schema.STEP_TOPIC])]
    assert actions == columns["action"].tolist()


def test_resume_recognises_the_same_model_under_another_path(tiny_model: Path, short_env: Path,
                                                             tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "elsewhere" / "model.zip"
    copy.parent.mkdir()
    shutil.copy(tiny_model, copy)
    path = tmp_path / "log.mcap"
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=1)
    run_tasks([Task(config, 0, path)], progress=False)
    assert run_tasks([Task(config.with_(model=copy), 0, path)], progress=False)[0].skipped
    with pytest.raises(ScpsError, match="another configuration"):
        run_tasks([Task(config.with_(method="fixed"), 0, path)], progress=False)


def test_verify_says_when_a_log_is_truncated(recorded_log: Path, tmp_path: Path) -> None:
    data = recorded_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    finished = len(read_log(cut).episodes)
    assert 0 < finished < 3
    result = run_cli("verify", str(cut))
    assert result.returncode == 0
    assert f"truncated log with {finished} finished episode(s) of 3 planned" in result.stdout


def test_readers_accept_the_first_layout(recorded_log: Path, tmp_path: Path) -> None:
    """Logs of the first layout keep the ragged scene columns in the Episode message."""
    from log_reference import read_columns_plain
    from synthetic_logs import raw_episodes, write_raw_log

    from record.logs.logfile import encode_column
    from record.logs.logread import SUMMARY_FIELDS, episode_records

    old_layout = []
    for (steps, _, _), record in zip(raw_episodes(recorded_log), episode_records(recorded_log),
                                     strict=True):
        episode = schema.Episode(
            **{f: record.summary[f] for f in SUMMARY_FIELDS},
            columns=[encode_column(n, v) for n, v in record.columns.items()])
        old_layout.append((steps, None, episode.SerializeToString()))
    old = tmp_path / "old.mcap"
    write_raw_log(old, read_log(recorded_log).metadata, old_layout, split=False)
    _, expected = read_columns(recorded_log)
    for reader in (read_columns, read_columns_plain):
        _, got = reader(old)
        assert set(got) == set(expected)
        for name, values in expected.items():
            np.testing.assert_array_equal(got[name], values, name)
    assert verify_log(old).ok
