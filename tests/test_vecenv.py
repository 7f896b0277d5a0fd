"""record.sim.vecenv: the batch simulator as an SB3 VecEnv, equal to DummyVecEnv over highway-env
(seeding, autoreset, terminal_observation, TimeLimit.truncated, reset_infos) and giving
SupervisedEnv's action masks through env_method, as MaskablePPO asks for them."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from record.runner.wrappers import SupervisedEnv
from record.sim.batchsim import UnsupportedConfigError
from record.sim.envs import IN_DISTRIBUTION
from record.sim.vecenv import BatchHighwayVecEnv
from scps import Supervisor

CONFIG = {**IN_DISTRIBUTION, "duration": 5, "vehicles_count": 12}


def same(a: Any, b: Any) -> bool:
    """Equal values of the same structure (arrays with ``==`` and the same dtype)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and set(a) == set(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, bool | np.bool_) or isinstance(b, bool | np.bool_):
        return type(a) is type(b) and a == b
    return bool(a == b)  # numbers: highway-env's Python floats and our numpy float64s


def without(info: dict[str, Any], *keys: str) -> dict[str, Any]:
    return {k: v for k, v in info.items() if k not in keys}


def test_equals_dummy_vec_env_over_highway_env_with_the_supervisors_masks() -> None:
    import highway_env  # noqa: F401
    from stable_baselines3.common.vec_env import DummyVecEnv

    supervisor = Supervisor("cautious")
    n = 3
    ref = DummyVecEnv([lambda: SupervisedEnv(gym.make("highway-fast-v0", config=CONFIG), supervisor)
                       for _ in range(n)])
    ours = BatchHighwayVecEnv(n, config=CONFIG, supervisor=supervisor)
    assert ours.observation_space == ref.observation_space
    assert ours.action_space == ref.action_space
    assert ref.seed(21) == ours.seed(21) == [21, 22, 23]
    obs_r, obs_o = np.asarray(ref.reset()), ours.reset()
    assert obs_o.dtype == obs_r.dtype and np.array_equal(obs_o, obs_r)
    rng = np.random.default_rng(1)
    seen = {"dones": 0, "truncated": 0, "crashed": 0, "masked": 0}
    for step in range(14):
        masks_r, masks_o = ref.env_method("action_masks"), ours.env_method("action_masks")
        assert [m.tolist() for m in masks_o] == [m.tolist() for m in masks_r], step
        seen["masked"] += int(sum((~m).sum() for m in masks_r))
        for i in range(n):  # reset infos: all but highway-env's random reset action
            assert same(without(ref.reset_infos[i], "action", "scps"), ours.reset_infos[i]), step
        actions = rng.integers(5, size=n)
        out_r, out_o = ref.step(actions), ours.step(actions)
        for k, name in enumerate(("obs", "rewards", "dones")):
            want, have = np.asarray(out_r[k]), np.asarray(out_o[k])
            assert have.dtype == want.dtype and np.array_equal(have, want), f"step {step} {name}"
        for info_r, info_o in zip(out_r[3], out_o[3], strict=True):
            assert same(without(info_r, "scps"), info_o), f"step {step}: {info_r} vs {info_o}"
            seen["truncated"] += int(info_r["TimeLimit.truncated"])
            seen["crashed"] += int(info_r["crashed"])
        seen["dones"] += int(out_r[2].sum())
    # autoresets after a crash and after the time limit, and masks that forbid something
    assert seen["truncated"] >= 1 and seen["crashed"] >= 1 and seen["masked"] >= 1, seen


def test_maskable_ppo_trains_on_it_with_the_masks() -> None:
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported

    env = BatchHighwayVecEnv(4, config=CONFIG, supervisor=Supervisor("cautious"))
    assert is_masking_supported(env)  # before any reset, as MaskablePPO may ask
    env.seed(0)
    env.reset()
    assert np.array_equal(get_action_masks(env), env.action_masks())
    model = MaskablePPO("MlpPolicy", env, n_steps=8, batch_size=16, n_epochs=1, seed=0,
                        device="cpu", policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64
    assert not is_masking_supported(BatchHighwayVecEnv(2, config=CONFIG))


def test_refusals_name_the_reason() -> None:
    with pytest.raises(UnsupportedConfigError, match="action must be the default DiscreteMetaAction"):
        BatchHighwayVecEnv(2, config={"action": {"type": "ContinuousAction"}})
    from gymnasium.error import ResetNeeded

    env = BatchHighwayVecEnv(2, config=CONFIG)
    with pytest.raises(ResetNeeded, match="before calling reset"):
        env.step(np.array([1, 1]))
    with pytest.raises(ResetNeeded, match="before calling reset"):
        BatchHighwayVecEnv(2, config=CONFIG, supervisor=Supervisor("cautious")).action_masks()
    with pytest.raises(AttributeError, match="without a supervisor"):
        env.env_method("action_masks")
    with pytest.raises(AttributeError, match="no method 'render'"):
        env.env_method("render")
    with pytest.raises(AttributeError, match="cannot set"):
        env.set_attr("config", {})
    with pytest.raises(UnsupportedConfigError, match="does not render"):
        env.get_images()
    env.set_options({"config": {"lanes_count": 2}})
    with pytest.raises(UnsupportedConfigError, match="reset options are not supported"):
        env.reset()
    env.set_options(None)
    env.reset()
    with pytest.raises(ValueError, match=r"actions must be 2 integers in \[0, 5\)"):
        env.step(np.array([0, 7]))


def test_stateful_norms_keep_each_episodes_state_as_supervised_env_does() -> None:
    """With norms that remember (scps/examples/stateful.toml), every environment's episode state
    equals SupervisedEnv's after every step, autoresets included, and so do the masks."""
    import highway_env  # noqa: F401
    from stable_baselines3.common.vec_env import DummyVecEnv

    from scps.resources import shipped_path

    supervisor = Supervisor(shipped_path("scps", "examples", "stateful.toml"))
    assert supervisor.stateful_names
    n = 2
    ref = DummyVecEnv([lambda: SupervisedEnv(gym.make("highway-fast-v0", config=CONFIG), supervisor)
                       for _ in range(n)])
    ours = BatchHighwayVecEnv(n, config=CONFIG, supervisor=supervisor)
    ref.seed(5)
    ours.seed(5)
    ref.reset()
    ours.reset()
    rng = np.random.default_rng(2)
    dones = 0
    for step in range(8):
        states = [s.columns() for s in ref.get_attr("state")]
        for name, values in ours.state.columns().items():
            for i in range(n):
                assert np.array_equal(values[i], states[i][name][0]), (step, name, i)
        assert np.array_equal(np.stack(ref.env_method("action_masks")), ours.action_masks())
        actions = rng.integers(5, size=n)
        dones += int(np.asarray(ref.step(actions)[2]).sum())
        ours.step(actions)
    assert dones >= 1 and len(states[0]) >= 3
