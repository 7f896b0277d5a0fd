"""``scps train --resume``: nothing unpickled, verified checkpoints, honest provenance (#24 items
2, 5 and 15)."""

from __future__ import annotations

import csv
import json
import os
import pickle
from pathlib import Path

import pytest

import record.agents.train as train_module
from record.agents import checkpoint
from record.agents.train import TrainConfig, train
from scps.errors import FieldError


def _config(out: Path, env: Path, **changes: object) -> TrainConfig:
    base = {"out": out, "timesteps": 40, "seed": 3, "env": str(env), "checkpoint_every": 30,
            "learning_starts": 20}
    return TrainConfig(**{**base, **changes})  # type: ignore[arg-type]


class _Bomb:
    """A pickle that, unpickled, writes a file (as a hostile replay_buffer.pkl would)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (Path.write_text, (str(self.marker), "ran"))


@pytest.fixture()
def trained(tmp_path: Path, short_env: Path) -> Path:
    out = tmp_path / "run"
    train(_config(out, short_env))
    return out


def test_resume_never_unpickles_an_old_style_checkpoint(tmp_path: Path, short_env: Path) -> None:
    out = tmp_path / "old"
    (out / "checkpoints").mkdir(parents=True)
    marker = tmp_path / "ran.txt"
    (out / "checkpoints" / "replay_buffer.pkl").write_bytes(pickle.dumps(_Bomb(marker)))
    (out / "checkpoints" / "latest.zip").write_bytes(b"PK")
    with pytest.raises(FieldError, match="pickle, which --resume never loads"):
        train(_config(out, short_env, resume=True, timesteps=60))
    assert not marker.exists()
    assert not (out / "train_config.json").exists()


def test_a_checkpoint_file_changed_after_saving_is_refused(trained: Path, short_env: Path) -> None:
    pointer = json.loads((trained / "checkpoints" / checkpoint.POINTER).read_text())
    buffer = trained / "checkpoints" / pointer["files"]["replay_buffer"]["name"]
    data = bytearray(buffer.read_bytes())
    data[-100] ^= 1
    buffer.write_bytes(bytes(data))
    config_before = (trained / "train_config.json").read_bytes()
    with pytest.raises(FieldError, match="is not the file this run saved"):
        train(_config(trained, short_env, resume=True, timesteps=60))
    assert (trained / "train_config.json").read_bytes() == config_before


def test_resume_with_another_seed_or_env_is_refused(trained: Path, short_env: Path,
                                                    tmp_path: Path) -> None:
    config_before = (trained / "train_config.json").read_bytes()
    with pytest.raises(FieldError, match=r"of another run \(seed 3 \(now 4\)\)"):
        train(_config(trained, short_env, resume=True, timesteps=60, seed=4))
    other_env = tmp_path / "other.json"
    other_env.write_text(json.dumps({**json.loads(short_env.read_text()), "lanes_count": 2}))
    with pytest.raises(FieldError, match="of another run"):
        train(_config(trained, other_env, resume=True, timesteps=60))
    assert (trained / "train_config.json").read_bytes() == config_before


def test_resume_restores_the_counters_and_the_buffer(trained: Path, short_env: Path) -> None:
    """The restored model equals the checkpointed one: weights, buffer arrays and counters."""
    import numpy as np
    from stable_baselines3 import DQN

    pointer = json.loads((trained / "checkpoints" / checkpoint.POINTER).read_text())
    config = _config(trained, short_env)
    env = train_module._make_vec_env(config)
    model = train_module._new_model(config, env)
    step = checkpoint.restore(model, trained / "checkpoints", train_module.run_identity(config))
    assert step == pointer["counters"]["num_timesteps"] == 30
    for name, value in pointer["counters"].items():
        assert getattr(model, name) == value
    saved = DQN.load(trained / "checkpoints" / pointer["files"]["model"]["name"], device="cpu")
    for key, tensor in saved.policy.state_dict().items():
        assert np.array_equal(tensor.numpy(), model.policy.state_dict()[key].numpy()), key
    with np.load(trained / "checkpoints" / pointer["files"]["replay_buffer"]["name"]) as data:
        assert np.array_equal(data["observations"], model.replay_buffer.observations)
        # SB3 calls the callback before storing the step's transition: 29 stored at step 30
        assert model.replay_buffer.pos == int(data["pos_full"][0]) == 29
    env.close()


def test_planted_symlinks_at_work_file_names_are_not_written_through(tmp_path: Path,
                                                                     short_env: Path) -> None:
    out = tmp_path / "sl"
    (out / "checkpoints").mkdir(parents=True)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for name in ("latest.tmp.zip", "replay_buffer.tmp.pkl", "model-30.zip",
                 "replay_buffer-30.npz"):
        (out / "checkpoints" / name).symlink_to(victim)
    train(_config(out, short_env))
    assert victim.read_text() == "precious"
    for name in ("train_log.csv", "model.zip", "train_config.json"):
        (out / name).unlink()
        (out / name).symlink_to(victim)
    train(_config(out, short_env, resume=True, timesteps=60))
    assert victim.read_text() == "precious"
    planted = {"latest.tmp.zip", "replay_buffer.tmp.pkl"}  # names no longer used: left alone
    assert [p.name for p in out.rglob("*") if p.is_symlink() and p.name not in planted] == []


def test_torn_last_csv_row_does_not_survive_resume(trained: Path, short_env: Path) -> None:
    log = trained / "train_log.csv"
    rows = log.read_text().splitlines(keepends=True)
    log.write_text("".join(rows[:2]) + "29,2,-1.5")  # a row cut by a kill, at a timestep <= 30
    train(_config(trained, short_env, resume=True, timesteps=60))
    parsed = list(csv.DictReader(log.open()))
    assert [int(r["episode"]) for r in parsed] == list(range(1, len(parsed) + 1))
    assert all(r["return"] and r["length"] and r["crashed"] for r in parsed)
    assert "29,2,-1.5" not in log.read_text()


def test_a_killed_force_leaves_no_old_model_beside_the_new_config(
        trained: Path, short_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def killed(*_: object, **__: object) -> None:
        raise KeyboardInterrupt  # as a kill right after the configuration is written

    monkeypatch.setattr(train_module, "_make_vec_env", killed)
    with pytest.raises(KeyboardInterrupt):
        train(_config(trained, short_env, force=True, seed=9))
    assert json.loads((trained / "train_config.json").read_text())["seed"] == 9
    assert not (trained / "model.zip").exists()
    assert checkpoint.existing(trained / "checkpoints") is None
    assert not (trained / "train_log.csv").exists()


def test_checkpoint_pointer_names_only_its_own_folder(trained: Path, short_env: Path) -> None:
    path = trained / "checkpoints" / checkpoint.POINTER
    pointer = json.loads(path.read_text())
    pointer["files"]["model"]["name"] = "../model.zip"
    path.write_text(json.dumps(pointer))
    with pytest.raises(FieldError, match="not a file of the checkpoint folder"):
        train(_config(trained, short_env, resume=True, timesteps=60))
    assert os.path.exists(trained / "model.zip")
