"""``scps export minari``: a log round-trips through Minari field by field, exactly; the final
observations equal highway-env's re-run of each episode; recover_environment gives the logged
environment; refusals name the problem."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

minari = pytest.importorskip("minari")

from record.logs.logread import logged_terms, read_columns  # noqa: E402
from scps.cli import main  # noqa: E402
from scps.shaping import shape  # noqa: E402


@pytest.fixture(autouse=True)
def _datasets_here(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _highway_env_final_observation(config: dict, seed: int, actions: np.ndarray) -> np.ndarray:
    """The observation after replaying ``actions`` in highway-env itself (independent of the
    batch simulator the export re-simulates with)."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    env = gym.make("highway-fast-v0", config=config)
    env.reset(seed=seed)
    for action in actions:
        obs, *_ = env.step(int(action))
    env.close()
    return np.asarray(obs)


@pytest.mark.parametrize("data_format", ["arrow", "hdf5"])
def test_a_log_round_trips_through_minari_exactly(recorded_log: Path, data_format: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    if data_format == "hdf5":
        pytest.importorskip("h5py")
    assert main(["export", "minari", str(recorded_log), "--dataset-id", "scps/test/rt-v0",
                 "--data-format", data_format]) == 0
    assert "3 episodes" in capsys.readouterr().out
    dataset = minari.load_dataset("scps/test/rt-v0")
    raw, columns = read_columns(recorded_log)
    config = json.loads(raw.metadata["env_config"])
    terms = [t["name"] for t in logged_terms(raw.metadata)]
    ends = np.cumsum([e.length for e in raw.episodes])
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) == len(raw.episodes) == 3
    for logged, episode, end in zip(raw.episodes, episodes, ends, strict=True):
        rows = slice(int(end - logged.length), int(end))
        t = logged.length

        def column(name: str, rows: slice = rows) -> np.ndarray:
            return columns[name][rows]

        assert episode.observations.shape == (t + 1, 5, 5) and episode.observations.dtype == np.float32
        assert np.array_equal(episode.observations[:t], column("observation"))
        assert np.array_equal(episode.observations[t], _highway_env_final_observation(
            config, int(logged.seed), column("action")))
        assert np.array_equal(episode.actions, column("action"))
        assert np.array_equal(episode.rewards, column("reward"))
        assert np.array_equal(episode.terminations, column("is_terminal"))
        assert np.array_equal(episode.truncations, column("truncated"))
        infos = episode.infos
        assert set(infos) == {"q_values", "probs_base", "probs_filtered", "probs_shaped",
                              "violation", "cost", "beta", "kl", "branch", "action_mask",
                              "has_decision", *(f"cost_{name}" for name in terms)}
        for name in ("q_values", "probs_base", "probs_filtered", "probs_shaped", "violation",
                     "cost", "beta", "kl", "branch"):
            assert np.array_equal(infos[name][:t], column(name)), name
            assert np.isnan(infos[name][t]).all() if name != "branch" else infos[name][t] == -1
        assert sorted(k for k in infos if k.startswith("cost_")) == \
            sorted(f"cost_{name}" for name in terms) and len(terms) >= 8
        for name in terms:
            assert np.array_equal(infos[f"cost_{name}"][:t], column(name)), name
            assert np.isnan(infos[f"cost_{name}"][t]).all()
        mask = shape(np.full((t, 5), 0.2), cost=column("cost"), violation=column("violation"),
                     method="filter", filter=True).permissible
        assert np.array_equal(infos["action_mask"], np.concatenate([mask, np.zeros((1, 5), bool)]))
        assert (~infos["action_mask"][:t]).any() or (column("violation") == 0).all()
        assert infos["has_decision"].tolist() == [True] * t + [False]
        assert dataset.episode_indices is not None
    assert sum(len(e) for e in episodes) == len(columns["action"]) == dataset.total_steps
    env = dataset.recover_environment()
    assert env.spec.id == "highway-fast-v0" and env.unwrapped.config["vehicles_count"] == \
        config["vehicles_count"] and env.unwrapped.config["duration"] == config["duration"]
    first = raw.episodes[0]
    obs, _ = env.reset(seed=int(first.seed))
    assert np.array_equal(obs, columns["observation"][0])
    env.close()


def test_refusals_name_the_problem(recorded_log: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", "minari", str(recorded_log), "--dataset-id", "scps/test/once-v0"]) == 0
    capsys.readouterr()
    assert main(["export", "minari", str(recorded_log), "--dataset-id", "scps/test/once-v0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("scps export: error: Minari refused dataset 'scps/test/once-v0': ") \
        and "already exists" in err and err.count("\n") == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["export", "minari", str(empty), "--dataset-id", "scps/test/none-v0"]) == 2
    assert capsys.readouterr().err.startswith("scps export: error: ")


def test_an_episode_that_does_not_resimulate_to_its_log_is_refused(recorded_log: Path) -> None:
    import dataclasses

    from record.logs.to_minari import ExportError, final_observations, read_episodes

    env_id, config, episodes = read_episodes([recorded_log])
    assert len(final_observations(env_id, config, episodes)) == 3
    columns = dict(episodes[1].columns)
    columns["reward"] = columns["reward"].copy()
    columns["reward"][2] += 1e-12
    episodes[1] = dataclasses.replace(episodes[1], columns=columns)
    with pytest.raises(ExportError, match=r"episode 1 \(seed \d+\) step 2: the re-simulated reward "
                       "differs from the logged one"):
        final_observations(env_id, config, episodes)


def test_the_docs_offline_training_example_runs(recorded_log: Path) -> None:
    """docs/minari.md's 10-line behaviour-cloning example, on an export of the test log."""
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "minari.md").read_text(encoding="utf-8")
    code = re.search(r"## Train an offline agent.*?```python\n(.*?)```", doc, re.S)
    assert code is not None and len(code.group(1).strip().splitlines()) == 10
    assert main(["export", "minari", str(recorded_log), "--dataset-id",
                 "scps/highway/cautious-v0"]) == 0
    scope: dict[str, object] = {}
    exec(compile(code.group(1), "docs/minari.md", "exec"), scope)  # noqa: S102
    assert scope["reward"] is not None and isinstance(scope["terminated"], bool)


def test_an_agent_without_q_values_exports_nan_q_values(tiny_ppo: Path, short_env: Path,
                                                        tmp_path: Path) -> None:
    from record.runner.config import RunConfig, Task
    from record.runner.run import record_task

    log = tmp_path / "ppo.mcap"
    record_task(Task(RunConfig(env=str(short_env), model=tiny_ppo, episodes=2), 0, log))
    assert main(["export", "minari", str(log), "--dataset-id", "scps/test/ppo-v0"]) == 0
    _, columns = read_columns(log)
    episodes = list(minari.load_dataset("scps/test/ppo-v0").iterate_episodes())
    assert columns["q_values"].shape[1] == 0 and len(episodes) == 2
    probs = np.concatenate([e.infos["probs_base"][:-1] for e in episodes])
    assert np.array_equal(probs, columns["probs_base"])
    assert all(np.isnan(e.infos["q_values"]).all() and e.infos["q_values"].shape == (len(e) + 1, 5)
               for e in episodes)


def test_several_logs_make_one_dataset_of_one_environment(recorded_log: Path, tiny_model: Path,
                                                          short_env: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from record.runner.config import RunConfig, Task
    from record.runner.run import record_task

    same_env, other_env = tmp_path / "same.mcap", tmp_path / "other.mcap"
    record_task(Task(RunConfig(env=str(short_env), model=tiny_model, episodes=2), 1, same_env))
    other = tmp_path / "six_lanes.json"
    other.write_text(json.dumps({**json.loads(short_env.read_text()), "lanes_count": 6}))
    record_task(Task(RunConfig(env=str(other), model=tiny_model, episodes=1), 0, other_env))
    assert main(["export", "minari", str(recorded_log), str(same_env),
                 "--dataset-id", "scps/test/two-v0"]) == 0
    dataset = minari.load_dataset("scps/test/two-v0")
    _, first = read_columns(recorded_log)
    _, second = read_columns(same_env)
    actions = np.concatenate([e.actions for e in dataset.iterate_episodes()])
    assert dataset.total_episodes == 5
    assert np.array_equal(actions, np.concatenate([first["action"], second["action"]]))
    capsys.readouterr()
    assert main(["export", "minari", str(recorded_log), str(other_env),
                 "--dataset-id", "scps/test/mixed-v0"]) == 2
    err = capsys.readouterr().err
    assert "a Minari dataset has one environment" in err and err.count("\n") == 1
    assert "scps/test/mixed-v0" not in minari.list_local_datasets()


def test_a_dataset_that_fails_while_written_is_removed(recorded_log: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from minari.dataset._storages.arrow_storage import ArrowStorage
    from minari.storage import get_dataset_path

    from record.logs.to_minari import export_minari

    def disk_full(self: object, episodes: object) -> None:
        raise OSError("No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(ArrowStorage, "update_episodes", disk_full)
        with pytest.raises(OSError, match="No space left"):
            export_minari([recorded_log], "scps/test/full-v0")
    assert not Path(get_dataset_path("scps/test/full-v0")).exists()
    assert export_minari([recorded_log], "scps/test/full-v0").total_episodes == 3
