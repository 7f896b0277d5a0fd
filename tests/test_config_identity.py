"""A configuration's identity is what it simulates and costs (#24 item 8): ``analyze`` never
pools runs of different environment configurations or profiles under one name."""

from __future__ import annotations

import json
from pathlib import Path

from synthetic_logs import episode_record, run_metadata, write_log

from analyze.analysis import analyse
from analyze.load import load
from record.logs import metadata
from record.sim.envs import IN_DISTRIBUTION
from scps.profiles import load_profile, profile_to_toml

CAUTIOUS_35 = profile_to_toml(load_profile("cautious")).replace("speed_limit_mps = 25.0",
                                                                 "speed_limit_mps = 35.0")


def _log(path: Path, *, experiment: int, env: str = "in-distribution",
         env_config: dict[str, object] | None = None, profile: str = "cautious") -> Path:
    records = [episode_record(0, ["IDLE", "FASTER", "IDLE"], front_gap_m=15.0,
                              profile=load_profile(profile))]
    return write_log(path, run_metadata(method="adaptive", env=env, env_config=env_config,
                                        profile=profile, experiment=experiment), records)


def test_other_contents_under_shipped_names_are_other_configurations(tmp_path: Path) -> None:
    """As in the issue: an env file named in-distribution.json with 3 lanes and 50 vehicles, and
    a copy of cautious.toml with another speed limit, beside the real ones."""
    (tmp_path / "x").mkdir()
    env_file = tmp_path / "x" / "in-distribution.json"
    other_env = {**IN_DISTRIBUTION, "lanes_count": 3, "vehicles_count": 50}
    env_file.write_text(json.dumps(other_env))
    profile_file = tmp_path / "x" / "cautious.toml"
    profile_file.write_text(CAUTIOUS_35)
    logs = [_log(tmp_path / "a.mcap", experiment=0),
            _log(tmp_path / "b.mcap", experiment=1, env=str(env_file), env_config=other_env),
            _log(tmp_path / "c.mcap", experiment=1, profile=str(profile_file))]
    env_sha = metadata.content_sha256(metadata.ENV_CONFIG.encode(other_env))[:8]
    profile_sha = metadata.content_sha256(CAUTIOUS_35)[:8]
    dataset = load(logs)
    runs = dataset.runs.set_index("path")
    assert runs.at[str(logs[0]), "config"] == "in-distribution__adaptive__cautious__delta0.1"
    assert runs.at[str(logs[1]), "config"] == \
        f"in-distribution@{env_sha}__adaptive__cautious__delta0.1"
    assert runs.at[str(logs[2]), "config"] == \
        f"in-distribution__adaptive__cautious@{profile_sha}__delta0.1"
    assert runs.at[str(logs[1]), "env"] == f"in-distribution@{env_sha}"
    assert runs.at[str(logs[2]), "profile"] == f"cautious@{profile_sha}"
    assert dataset.profiles[f"cautious@{profile_sha}"].speed_limit_mps == 35.0
    assert dataset.profiles["cautious"].speed_limit_mps == 25.0
    configs = analyse(dataset).configs
    assert len(configs) == 3 and set(configs["experiments"]) == {1}


def test_one_content_per_name_keeps_the_name(tmp_path: Path) -> None:
    """A name of the user's own (not a named environment) keeps it while every run of that name
    has the same content; two contents under it are both told apart."""
    road = {**IN_DISTRIBUTION, "lanes_count": 2}
    wide = {**IN_DISTRIBUTION, "lanes_count": 5}
    same = [_log(tmp_path / f"s{k}.mcap", experiment=k, env="road", env_config=road)
            for k in range(2)]
    assert set(load(same).runs["env"]) == {"road"}
    other = _log(tmp_path / "o.mcap", experiment=0, env="road", env_config=wide)
    envs = set(load([*same, other]).runs["env"])
    assert envs == {f"road@{metadata.content_sha256(metadata.ENV_CONFIG.encode(c))[:8]}"
                    for c in (road, wide)}
