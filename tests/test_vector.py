"""record.sim.vector: the batch simulator as a Gymnasium vector env, ``==`` SyncVectorEnv over
highway-env (observations, rewards, flags, infos) in both autoreset modes, autoreset included."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from record.sim.batchsim import UnsupportedConfigError
from record.sim.envs import IN_DISTRIBUTION
from record.sim.vector import BatchHighwayVectorEnv

#: short, dense episodes: 5 s, so autoresets come soon; 12 vehicles, so random actions crash
CONFIG = {**IN_DISTRIBUTION, "duration": 5, "vehicles_count": 12}
ENV = "record.sim.vector:scps/highway-fast-v0"


def assert_same_infos(ref: dict[str, Any], got: dict[str, Any], restarted: np.ndarray,
                      where: str) -> None:
    """``got`` equals ``ref`` key by key (values, dtypes, masks), except that highway-env's
    reset info has a random ``action`` (an unseeded ``action_space.sample()``) that ours lacks:
    there ``got``'s ``_action`` is False exactly at the restarted rows."""
    assert set(got) == set(ref) or (set(ref) - set(got) == {"action", "_action"}
                                    and ref["_action"].tolist() == restarted.tolist()), where
    for key, want in ref.items():
        if key not in got:
            continue
        have = got[key]
        if isinstance(want, dict):
            # final_info holds step infos only (no reset info, so no random action)
            inner = np.zeros_like(restarted) if key == "final_info" else restarted
            assert_same_infos(want, have, inner, f"{where}.{key}")
        elif key == "_action":
            assert have.tolist() == (want & ~restarted).tolist(), where
        elif key == "final_obs":
            assert [v is None for v in have] == [v is None for v in want], where
            for a, b in zip(have, want, strict=True):
                assert a is None or (a.dtype == b.dtype and np.array_equal(a, b)), where
        else:
            assert have.dtype == want.dtype and have.shape == want.shape, f"{where}.{key}"
            mask = ref.get(f"_{key}", np.ones(len(want), dtype=bool))
            if key == "action":
                mask = mask & ~restarted
            assert np.array_equal(have[mask], want[mask]), f"{where}.{key}: {have} vs {want}"


def run_both(mode: AutoresetMode, seeds: Any, steps: int, n: int = 3) -> dict[str, int]:
    """Step our vector env and SyncVectorEnv over highway-env with the same seeded random
    actions; assert every output equal; count the autoresets, crashes and truncations seen."""
    ref = gym.make_vec(ENV, num_envs=n, vectorization_mode="sync",
                       vector_kwargs={"autoreset_mode": mode}, config=CONFIG)
    ours = gym.make_vec(ENV, num_envs=n, config=CONFIG, autoreset_mode=mode)
    assert isinstance(ours.unwrapped, BatchHighwayVectorEnv)
    assert ours.metadata["autoreset_mode"] == ref.metadata["autoreset_mode"] == mode
    for name in ("observation_space", "single_observation_space", "action_space",
                 "single_action_space"):
        assert getattr(ours, name) == getattr(ref, name), name
    counts = {"restarts": 0, "crashes": 0, "truncations": 0}
    obs_r, info_r = ref.reset(seed=seeds)
    obs_o, info_o = ours.reset(seed=seeds)
    restarted = np.ones(n, dtype=bool)
    assert obs_o.dtype == obs_r.dtype and np.array_equal(obs_o, obs_r)
    assert_same_infos(info_r, info_o, restarted, "reset")
    ended = np.zeros(n, dtype=bool)
    rng = np.random.default_rng(0)
    for step in range(steps):
        actions = rng.integers(5, size=n)
        out_r, out_o = ref.step(actions), ours.step(actions)
        restarted = ended.copy() if mode == AutoresetMode.NEXT_STEP else out_r[2] | out_r[3]
        for name, want, have in zip(("obs", "reward", "terminated", "truncated"), out_r[:4],
                                    out_o[:4], strict=True):
            assert have.dtype == want.dtype and np.array_equal(have, want), f"step {step} {name}"
        assert_same_infos(out_r[4], out_o[4], restarted, f"step {step}")
        ended = out_r[2] | out_r[3]
        counts["restarts"] += int(restarted.sum())
        counts["crashes"] += int(out_r[2].sum())
        counts["truncations"] += int(out_r[3].sum())
    return counts


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_equals_sync_vector_env_over_highway_env(mode: AutoresetMode) -> None:
    counts = run_both(mode, seeds=11, steps=12)
    # the comparison covered autoresets after both kinds of episode end
    assert counts["restarts"] >= 2 and counts["crashes"] >= 1 and counts["truncations"] >= 1, counts


def test_seed_lists_reset_masks_and_continued_generators() -> None:
    """Seeds per environment, None continuing an environment's generator, and reset_mask."""
    ref = gym.make_vec(ENV, num_envs=3, vectorization_mode="sync", config=CONFIG)
    ours = gym.make_vec(ENV, num_envs=3, config=CONFIG)
    calls: list[dict[str, Any]] = [
        {"seed": [4, 9, 4]}, {"seed": [None, 7, None]},
        {"seed": None, "options": {"reset_mask": np.array([False, True, False])}},
        {"seed": [None, None, 5], "options": {"reset_mask": np.array([True, False, True])}},
    ]
    for call in calls:
        kwargs = {**call, "options": dict(call["options"])} if "options" in call else call
        obs_r, info_r = ref.reset(**kwargs)
        obs_o, info_o = ours.reset(**call)
        assert np.array_equal(obs_o, obs_r), call
        assert_same_infos(info_r, info_o, info_r["_action"], str(call))
        actions = np.array([3, 1, 0])
        for want, have in zip(ref.step(actions)[:4], ours.step(actions)[:4], strict=True):
            assert np.array_equal(have, want), call


def test_unsupported_configurations_are_refused_with_the_reason() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"config": {"observation": {"type": "GrayscaleObservation"}}},
         "observation must be the default Kinematics"),
        ({"config": {"controlled_vehicles": 2}}, "controlled_vehicles must be 1"),
        ({"autoreset_mode": AutoresetMode.DISABLED}, "autoreset_mode .* is not supported"),
        ({"render_mode": "rgb_array"}, "does not render"),
        ({"max_episode_steps": 10}, "not max_episode_steps"),
    ]
    for kwargs, reason in cases:
        with pytest.raises(UnsupportedConfigError, match=reason):
            gym.make_vec(ENV, num_envs=2, **kwargs)
    envs = BatchHighwayVectorEnv(2, config=CONFIG)
    with pytest.raises(gym.error.ResetNeeded, match="before calling env.reset"):
        envs.step(np.array([1, 1]))
    with pytest.raises(UnsupportedConfigError, match="does not render"):
        envs.render()
    with pytest.raises(UnsupportedConfigError, match=r"reset options \['config'\]"):
        envs.reset(seed=0, options={"config": {"lanes_count": 3}})
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must be \(2,\) integers in \[0, 5\)"):
        envs.step(np.array([0, 5]))
