"""Configuration inputs of recording: environments, grid files, configuration validation."""

from __future__ import annotations

from pathlib import Path

import pytest

from record.runner.config import RunConfig, task_path
from record.runner.grid import load_grid
from record.sim.envs import IN_DISTRIBUTION, ZERO_SHOT, resolve_env
from scps.errors import FieldError, ScpsError


def test_named_environments_match_the_paper() -> None:
    name, config = resolve_env("in-distribution")
    assert name == "in-distribution"
    assert (config["lanes_count"], config["vehicles_count"], config["duration"]) == (4, 20, 30)
    assert (config["simulation_frequency"], config["policy_frequency"]) == (15, 1)
    assert config["right_lane_reward"] == 0.0 and config["high_speed_reward"] == 0.4
    assert (ZERO_SHOT["lanes_count"], ZERO_SHOT["vehicles_count"]) == (6, 50)
    config["lanes_count"] = 99
    assert IN_DISTRIBUTION["lanes_count"] == 4, "resolve_env must return a copy"


def test_env_file_overrides(tmp_path: Path) -> None:
    path = tmp_path / "wide.json"
    path.write_text('{"lanes_count": 5}')
    name, config = resolve_env(str(path))
    assert name == "wide" and config["lanes_count"] == 5 and config["vehicles_count"] == 20


@pytest.mark.parametrize(("text", "message"), [
    ("{bad", "not valid JSON"), ("[1, 2]", "JSON object")])
def test_bad_env_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "e.json"
    path.write_text(text)
    with pytest.raises(ScpsError, match=message):
        resolve_env(str(path))
    with pytest.raises(ScpsError, match="unknown environment"):
        resolve_env("moon")
    with pytest.raises(ScpsError, match="does not exist"):
        resolve_env(str(tmp_path / "missing.json"))


def test_grid_file(tmp_path: Path) -> None:
    path = tmp_path / "grid.toml"
    path.write_text('[defaults]\nprofile = "efficient"\n\n[[run]]\nmethod = "adaptive"\n'
                    'delta = 0.3\n\n[[run]]\nmethod = "fixed"\nfilter = false\n')
    grid = load_grid(path, RunConfig(episodes=7))
    assert [(c.method, c.profile, c.delta, c.filter, c.episodes) for c in grid] == [
        ("adaptive", "efficient", 0.3, True, 7), ("fixed", "efficient", 0.1, False, 7)]


@pytest.mark.parametrize(("text", "message"), [
    ('[[run]]\nmethd = "fixed"\n', "unknown key 'methd'"),
    ('[[run]]\ndelta = "big"\n', "delta must be a number"),
    ('[[run]]\nfilter = 1\n', "filter must be true or false"),
    ('[defaults]\nmethod = "fixed"\n', "no \\[\\[run\\]\\] entries"),
    ('[extra]\n[[run]]\n', "unknown table"),
])
def test_bad_grid_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "grid.toml"
    path.write_text(text)
    with pytest.raises(ScpsError, match=message):
        load_grid(path, RunConfig())


def test_slugs_and_layout(tmp_path: Path) -> None:
    config = RunConfig(method="fixed", beta=0.5, filter=False, profile="efficient")
    assert config.slug() == "in-distribution__fixed-nofilter__efficient__beta0.5"
    assert RunConfig().slug() == "in-distribution__adaptive__cautious__delta0.1"
    assert task_path(tmp_path, config, 3) == tmp_path / config.slug() / "exp3.mcap"


def test_folder_names_follow_the_profile_name_and_the_model_digest(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One rule for folders and analyze's labels: a profile file by its ``name`` (what the log's
    metadata records), any model but the shipped DQN by its digest."""
    from analyze.load import RunInfo, config_ids
    from record.logs.hashing import sha256_file
    from record.runner.config import DEFAULT_MODEL, model_suffix, shipped_model_sha256
    from record.runner.run import metadata_record
    from scps.profiles import load_profile

    mine = tmp_path / "mine.toml"
    mine.write_text((Path(__file__).parents[1] / "scps/data/profiles/cautious.toml").read_text()
                    .replace('name = "cautious"', 'name = "cautious-mine"'))
    assert load_profile(mine).name == "cautious-mine"
    policy = tmp_path / "folder_policy.py"
    policy.write_text("import numpy as np\n\ndef act(obs):\n    return np.zeros(5)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    other = tmp_path / "trained.zip"
    other.write_bytes(DEFAULT_MODEL.read_bytes() + b"another model")
    digest = sha256_file(other)
    assert model_suffix(shipped_model_sha256()) == "" and model_suffix(None) == ""
    assert model_suffix(digest) == f"__model{digest[:8]}"
    for config, model_sha256, expected in [
            (RunConfig(profile=str(mine)), shipped_model_sha256(),
             "in-distribution__adaptive__cautious-mine__delta0.1"),
            (RunConfig(model=other), digest, f"in-distribution__adaptive__cautious__delta0.1"
                                             f"__model{digest[:8]}"),
            (RunConfig(model=DEFAULT_MODEL), shipped_model_sha256(),
             "in-distribution__adaptive__cautious__delta0.1"),
            (RunConfig(policy="folder_policy:act"), sha256_file(policy),
             f"in-distribution__adaptive__cautious__delta0.1__model{sha256_file(policy)[:8]}")]:
        assert config.slug() == expected
        env_name, env_config = resolve_env(config.env)
        metadata = metadata_record(config, 0, model_sha256, profile=load_profile(config.profile),
                                   env_name=env_name, env_config=env_config, agent="DQN")
        info = RunInfo.from_metadata(tmp_path / "exp0.mcap", metadata)
        assert config_ids([info])[0].label() == expected
    missing = RunConfig(profile=str(tmp_path / "gone.toml"))
    assert missing.slug() == "in-distribution__adaptive__gone__delta0.1"  # refused later


@pytest.mark.parametrize(("changes", "message"), [
    ({"method": "magic"}, "method: unknown method 'magic'; choose one of unsupervised, "),
    ({"delta": -1.0}, "delta must be a finite number > 0, got -1.0"),
    ({"beta": 0.0}, "beta must be a finite number > 0, got 0.0"),
    ({"temperature": float("inf")}, "temperature must be a finite number > 0, got inf"),
    ({"episodes": 1001}, "episodes must be in 1..1000, got 1001")])
def test_config_validation_names_the_field(changes: dict[str, object], message: str) -> None:
    """The library names the field (the command line maps it to its flag, tests/test_cli.py)."""
    with pytest.raises(FieldError) as caught:
        RunConfig().with_(**changes).validate()
    assert str(caught.value).startswith(message)
    assert caught.value.field == next(iter(changes)) and "--" not in str(caught.value)


def test_summary_table_rates() -> None:
    """3600 steps of 1 s with 2 collisions and cost 720: 2/h, 7.20 x 10²/h."""
    from record.runner.config import Task
    from record.runner.run import TaskSummary, summary_table

    config = RunConfig()
    done = TaskSummary(Task(config, 0, Path("a.mcap")), episodes=120, steps=3600, collisions=2,
                       cost=720.0, speed_sum=3600 * 25.0)
    skipped = TaskSummary(Task(config.with_(method="fixed"), 0, Path("b.mcap")), skipped=True)
    lines = summary_table([done, skipped]).splitlines()
    assert lines[2].split()[1:] == ["120", "3600", "2.00", "7.20", "25.00"]
    from scps.units import COLLISION_RATE, COST_RATE, SPEED

    assert all(q.header in lines[0] for q in (COLLISION_RATE, COST_RATE, SPEED))  # as analyze
    assert "already recorded" in lines[3]
