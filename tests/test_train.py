"""``scps train``: outputs, resume, determinism (tiny runs on a short environment)."""

from __future__ import annotations

import csv
import zipfile
from pathlib import Path

import pytest

from record.agents.train import TrainConfig, train
from scps.errors import FieldError


def _weights(model: Path) -> bytes:
    with zipfile.ZipFile(model) as archive:
        return archive.read("policy.pth")


def _config(out: Path, env: Path, **changes: object) -> TrainConfig:
    base = {"out": out, "timesteps": 60, "seed": 3, "env": str(env), "checkpoint_every": 30,
            "learning_starts": 20}
    return TrainConfig(**{**base, **changes})  # type: ignore[arg-type]


def test_train_writes_model_log_and_curve(tmp_path: Path, short_env: Path) -> None:
    model = train(_config(tmp_path / "a", short_env))
    out = tmp_path / "a"
    assert model == out / "model.zip" and model.exists()
    assert (out / "learning_curve.png").stat().st_size > 0
    assert (out / "checkpoints" / "latest.json").exists()
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert rows and all(int(r["length"]) >= 1 for r in rows)
    assert int(rows[-1]["timestep"]) <= 60
    assert sum(int(r["length"]) for r in rows) <= 60


@pytest.mark.slow  # trains twice
def test_seeded_training_is_deterministic(tmp_path: Path, short_env: Path) -> None:
    a = train(_config(tmp_path / "a", short_env))
    b = train(_config(tmp_path / "b", short_env))
    assert _weights(a) == _weights(b)
    c = train(_config(tmp_path / "c", short_env, seed=4))
    assert _weights(a) != _weights(c)


def test_resume_continues_from_the_checkpoint(tmp_path: Path, short_env: Path) -> None:
    from stable_baselines3 import DQN

    out = tmp_path / "r"
    train(_config(out, short_env, timesteps=40))
    resumed = train(_config(out, short_env, timesteps=80, resume=True))
    assert DQN.load(resumed, device="cpu").num_timesteps == 80
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    timesteps = [int(r["timestep"]) for r in rows]
    assert timesteps == sorted(timesteps) and timesteps[-1] <= 80
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))


def test_bad_options(tmp_path: Path, short_env: Path) -> None:
    with pytest.raises(FieldError, match="^timesteps must be > 0, got 0$"):
        train(_config(tmp_path, short_env, timesteps=0))


@pytest.mark.slow  # trains twice
def test_training_identical_whatever_the_simulator(tmp_path: Path, short_env: Path) -> None:
    """--sim batch trains exactly as highway-env: same episodes, same weights."""
    runs = {sim: train(_config(tmp_path / sim, short_env), sim=sim)
            for sim in ("highway-env", "batch")}
    logs = {sim: (path.parent / "train_log.csv").read_text() for sim, path in runs.items()}
    assert logs["batch"] == logs["highway-env"] and logs["batch"].count("\n") > 2
    assert _weights(runs["batch"]) == _weights(runs["highway-env"])


def test_an_occupied_output_is_refused_unless_resume_or_force(tmp_path: Path,
                                                               short_env: Path) -> None:
    out = tmp_path / "shipped"
    out.mkdir()
    (out / "model.zip").write_bytes(b"a model that took an hour")
    for changes in ({}, {"resume": True}):
        with pytest.raises(FieldError, match="^out: ") as caught:
            train(_config(out, short_env, **changes))
        assert caught.value.field == "out" and "force trains anew" in str(caught.value)
    assert "resume continues its run" in str(
        pytest.raises(FieldError, train, _config(out, short_env)).value)
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / "latest.zip").write_bytes(b"an unfinished run")
    (out / "model.zip").unlink()
    with pytest.raises(FieldError, match="latest.zip exists"):
        train(_config(out, short_env))
    assert sorted(p.name for p in out.rglob("*")) == ["checkpoints", "latest.zip"]  # untouched
    (out / "model.zip").write_bytes(b"old")
    model = train(_config(out, short_env, force=True))
    assert model.read_bytes() != b"old" and zipfile.is_zipfile(model)


def test_command_names_the_flags_and_says_how_long_training_takes(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from record.agents.train import FULL_TRAINING_TIME
    from scps.cli import main

    (tmp_path / "model.zip").write_bytes(b"old")
    assert main(["train", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == (f"scps train: error: --out: {tmp_path / 'model.zip'} exists; --resume continues "
                   "its run from the checkpoint, --force trains anew over it\n")
    assert (tmp_path / "model.zip").read_bytes() == b"old"
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert " ".join(FULL_TRAINING_TIME.split()) in " ".join(capsys.readouterr().out.split())


def test_a_second_run_into_the_same_output_fails_at_once(tmp_path: Path, short_env: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """While a run trains into --out it holds the directory's lock: a second run fails naming
    --out; a lock file left by a killed run (no process holds it) is no obstacle."""
    import record.agents.train as train_module

    out = tmp_path / "busy"
    seen: list[str] = []

    def training(config: TrainConfig, sim: str) -> Path:
        assert (out / train_module.LOCK_NAME).exists()
        with pytest.raises(FieldError, match="another training run is writing to") as caught:
            train(_config(out, short_env))
        seen.append(caught.value.field)
        return out / "model.zip"

    monkeypatch.setattr(train_module, "_train", training)
    train(_config(out, short_env))
    assert seen == ["out"] and not (out / train_module.LOCK_NAME).exists()
    (out / train_module.LOCK_NAME).write_bytes(b"")  # as a run killed by SIGKILL leaves it
    monkeypatch.setattr(train_module, "_train", lambda config, sim: seen.append("trained"))
    train(_config(out, short_env))
    assert seen == ["out", "trained"] and not (out / train_module.LOCK_NAME).exists()


def test_resume_under_other_numerics_is_refused(tmp_path: Path, short_env: Path) -> None:
    """train_config.json records the numeric fingerprint; --resume under another one would mix
    two kinds of numerics in one run, so it is refused in one line."""
    import json

    from scps.errors import ScpsError

    out = tmp_path / "r"
    train(_config(out, short_env, timesteps=40))
    config = json.loads((out / "train_config.json").read_text())
    assert config["numerics"]["numpy"] and config["numerics"]["portable"] in ("true", "false")
    config["numerics"]["numpy"] = "0.0.1"
    (out / "train_config.json").write_text(json.dumps(config))
    with pytest.raises(ScpsError, match="trained under other numerics .*numpy '0.0.1' vs"):
        train(_config(out, short_env, timesteps=80, resume=True))
