"""Environment overrides (``--env FILE.json``, #24 item 11): checked by name like profiles, and
every accepted value runs in both simulators (or the batch simulator refuses it in one line,
and ``--sim auto`` runs highway-env)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from record.sim.batchsim import BatchHighway, unsupported_reason
from record.sim.envs import (
    ENV_ID,
    ENV_KEYS,
    IN_DISTRIBUTION,
    VEHICLE_TYPES,
    EnvSpecError,
    check_env_config,
    make_env,
)


def test_the_valid_keys_are_highway_envs() -> None:
    from highway_env.envs.highway_env import HighwayEnvFast

    assert sorted(ENV_KEYS) == sorted(HighwayEnvFast.default_config())


def test_an_unknown_key_is_refused_with_the_valid_ones() -> None:
    with pytest.raises(EnvSpecError) as caught:
        check_env_config({**IN_DISTRIBUTION, "lanes_cont": 3}, source="typo.json")
    message = str(caught.value)
    assert message.startswith("typo.json: unknown key 'lanes_cont'; the valid keys are action, ")
    assert all(key in message for key in ENV_KEYS)


#: accepted edge values: each must run in highway-env, and in the batch simulator unless it
#: names the reason it does not reproduce them
ACCEPTED: list[dict[str, Any]] = [
    {"vehicles_count": 1}, {"lanes_count": 1, "vehicles_count": 3}, {"initial_lane_id": 3},
    {"initial_lane_id": None}, {"controlled_vehicles": 1}, {"vehicles_density": 100},
    {"vehicles_density": 0.001}, {"ego_spacing": 0.001}, {"ego_spacing": 100},
    {"duration": 0.001}, {"simulation_frequency": 100, "policy_frequency": 100},
    {"reward_speed_range": [-1, 1e6]}, {"normalize_reward": False}, {"offroad_terminal": True},
    {"lane_change_reward": -2.5}, {"show_trajectories": True},
    {"observation": {"type": "Kinematics", "vehicles_count": 7, "absolute": True}},
    {"observation": {"type": "Kinematics", "features": ["presence", "x", "y"],
                     "features_range": {"x": [-50, 50]}, "order": "shuffled"}},
    *({"other_vehicles_type": name} for name in VEHICLE_TYPES),
]


@pytest.mark.parametrize("overrides", ACCEPTED, ids=str)
def test_accepted_values_run_in_both_simulators(overrides: dict[str, Any]) -> None:
    config = {**IN_DISTRIBUTION, "duration": 3, **overrides}
    check_env_config(config, source="accepted")
    env = make_env(config)
    obs, _ = env.reset(seed=1)
    for _ in range(2):
        obs, *_ = env.step(1)
    assert np.isfinite(obs).all()
    env.close()
    reason = unsupported_reason(ENV_ID, config)
    if reason is not None:  # --sim batch refuses it in one line; --sim auto runs highway-env
        assert isinstance(reason, str) and "\n" not in reason
        return
    sim = BatchHighway(config, 2, env_id=ENV_ID)
    sim.reset([1, 2])
    for _ in range(2):
        out = sim.step(np.array([1, 3]))
    assert np.isfinite(out[0]).all()


@pytest.mark.parametrize(("overrides", "message"), [
    ({"vehicles_count": 0}, "'vehicles_count' must be in [1, 500]"),
    ({"controlled_vehicles": 0}, "'controlled_vehicles' must be in [1, 1]"),
    ({"controlled_vehicles": 2}, "'controlled_vehicles' must be in [1, 1]"),
    ({"vehicles_density": "x"}, "'vehicles_density' must be a finite number"),
    ({"ego_spacing": 0}, "'ego_spacing' must be in"),
    ({"initial_lane_id": 4}, "'initial_lane_id' must be null or a lane in 0..3"),
    ({"initial_lane_id": True}, "'initial_lane_id' must be null or a lane"),
    ({"other_vehicles_type": "os.system"}, "'other_vehicles_type' must be one of"),
    ({"observation": {"type": "GrayscaleObservation"}}, "must be a Kinematics observation"),
    ({"observation": "Kinematics"}, "must be a Kinematics observation"),
    ({"observation": {"type": "Kinematics", "vehicles_count": 0}}, "option 'vehicles_count'"),
    ({"observation": {"type": "Kinematics", "features": ["speed"]}}, "option 'features'"),
    ({"action": {"type": "DiscreteMetaAction", "target_speeds": [1]}}, "'action' must be"),
    ({"normalize_reward": "yes"}, "'normalize_reward' must be true or false"),
    ({"manual_control": True}, "'manual_control' must be false"),
    ({"centering_position": [0.3]}, "'centering_position' must be [x, y]"),
    ({"offscreen_rendering": 1}, "'offscreen_rendering' must be null, true or false"),
    ({"lane_change_reward": float("nan")}, "'lane_change_reward' must be a finite number"),
])
def test_values_a_simulator_cannot_run_are_refused(overrides: dict[str, Any],
                                                   message: str) -> None:
    with pytest.raises(EnvSpecError) as caught:
        check_env_config({**IN_DISTRIBUTION, **overrides}, source="bad.json")
    assert str(caught.value).startswith("bad.json: ") and message in str(caught.value)
