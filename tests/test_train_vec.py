"""``scps train --n-envs N`` on the batch VecEnv: the default is still the paper's DQN with one
environment, bit-identical to training before the VecEnv (one BatchHighwayEnv in a DummyVecEnv,
which tests/test_train.py already equates with highway-env); N batched environments train as N
highway-env subprocesses do."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from test_train import _config, _weights  # the same small training runs

from record.agents import train as train_module
from record.agents.train import DQN_HYPERPARAMETERS, TrainConfig, train


def _before_the_vecenv(config: TrainConfig, sim: str = "auto") -> Any:
    """The training environment as it was built before the batch VecEnv existed."""
    from functools import partial

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    from record.sim.batchsim import BatchHighwayEnv
    from record.sim.envs import ENV_ID, resolve_env

    factory = partial(BatchHighwayEnv, resolve_env(config.env)[1], env_id=ENV_ID)
    return make_vec_env(factory, n_envs=config.n_envs, seed=config.seed, vec_env_cls=DummyVecEnv)


def test_the_default_is_the_papers_dqn_with_one_environment() -> None:
    config = TrainConfig()
    assert config.n_envs == 1 and config.timesteps == 100_000
    assert DQN_HYPERPARAMETERS == {  # the paper's Table 4
        "learning_rate": 5e-4, "buffer_size": 15_000, "learning_starts": 200, "batch_size": 32,
        "gamma": 0.8, "train_freq": 1, "gradient_steps": 1, "target_update_interval": 50}


def test_one_batched_environment_trains_bit_identically_to_before(
        tmp_path: Path, short_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from stable_baselines3.common.vec_env import VecMonitor

    from record.sim.vecenv import BatchHighwayVecEnv

    built: list[Any] = []
    make = train_module._make_vec_env

    def recording(config: TrainConfig, sim: str = "auto") -> Any:
        built.append(make(config, sim))
        return built[-1]

    monkeypatch.setattr(train_module, "_make_vec_env", recording)
    now = train(_config(tmp_path / "now", short_env))
    assert isinstance(built[0], VecMonitor) and isinstance(built[0].venv, BatchHighwayVecEnv)
    monkeypatch.setattr(train_module, "_make_vec_env", _before_the_vecenv)
    before = train(_config(tmp_path / "before", short_env))
    assert _weights(now) == _weights(before)
    assert (now.parent / "train_log.csv").read_text() == \
        (before.parent / "train_log.csv").read_text()


@pytest.mark.slow  # trains twice
def test_n_batched_environments_train_as_n_highway_env_environments(
        tmp_path: Path, short_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Against highway-env in a DummyVecEnv: the same episodes, returns and weights. Against
    SubprocVecEnv (what --sim highway-env uses for N > 1) the same weights: its returns differ
    in the last digit only because SubprocVecEnv hands the rewards on as float64 where
    DummyVecEnv (and ours) buffer them as float32; the replay buffer stores float32 either way."""
    import stable_baselines3.common.vec_env as vec_env

    subproc = train(_config(tmp_path / "subproc", short_env, n_envs=2), sim="highway-env")
    monkeypatch.setattr(vec_env, "SubprocVecEnv", vec_env.DummyVecEnv)
    runs = {sim: train(_config(tmp_path / sim, short_env, n_envs=2), sim=sim)
            for sim in ("batch", "highway-env")}
    logs = {sim: (path.parent / "train_log.csv").read_text() for sim, path in runs.items()}
    assert logs["batch"] == logs["highway-env"] and logs["batch"].count("\n") > 4
    assert _weights(runs["batch"]) == _weights(runs["highway-env"]) == _weights(subproc)


def test_scps_train_n_envs_runs_the_batch_vecenv(tmp_path: Path, short_env: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from stable_baselines3 import DQN

    from record.sim import vecenv
    from scps.cli import main

    sizes: list[int] = []
    real = vecenv.BatchHighwayVecEnv.__init__

    def spy(self: Any, num_envs: int = 1, **kwargs: Any) -> None:
        sizes.append(num_envs)
        real(self, num_envs, **kwargs)

    monkeypatch.setattr(vecenv.BatchHighwayVecEnv, "__init__", spy)
    out = tmp_path / "four"
    assert main(["train", "--out", str(out), "--env", str(short_env), "--n-envs", "4",
                 "--timesteps", "48", "--learning-starts", "16", "--checkpoint-every", "24"]) == 0
    assert sizes == [4]
    model = DQN.load(out / "model.zip", device="cpu")
    assert model.num_timesteps == 48 and model.n_envs == 4 and model.gradient_steps == 4
