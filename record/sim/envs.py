"""The paper's highway-env environments, as plain configuration dictionaries.

The in-distribution environment is ``highway-fast-v0`` with the overrides of docs/semantics.md,
"Environments" (4 lanes, 20 vehicles, 30 s, 15 Hz simulation, 1 Hz policy, collision reward -1, high-speed
reward 0.4 over [20, 30] m/s, no right-lane reward). The zero-shot environment is the same road
with 6 lanes and 50 vehicles. Any other environment is a JSON file of overrides applied on top of
the in-distribution configuration.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from scps.errors import ScpsError, read_user_file

ENV_ID = "highway-fast-v0"

IN_DISTRIBUTION: dict[str, Any] = {
    "lanes_count": 4,
    "vehicles_count": 20,
    "duration": 30,  # s
    "simulation_frequency": 15,  # Hz
    "policy_frequency": 1,  # Hz: one policy step = 1 s of driving
    "collision_reward": -1.0,
    "high_speed_reward": 0.4,
    "right_lane_reward": 0.0,
    "reward_speed_range": [20, 30],  # m/s
}

ZERO_SHOT: dict[str, Any] = {**IN_DISTRIBUTION, "lanes_count": 6, "vehicles_count": 50}

#: the names of the paper's two environments (``--env``, and how ``scps analyze`` finds them)
IN_DISTRIBUTION_NAME, ZERO_SHOT_NAME = "in-distribution", "zero-shot"
NAMED_ENVS: dict[str, dict[str, Any]] = {IN_DISTRIBUTION_NAME: IN_DISTRIBUTION,
                                         ZERO_SHOT_NAME: ZERO_SHOT}


class EnvSpecError(ScpsError):
    """An environment name or override file that cannot be used."""


def resolve_env(spec: str) -> tuple[str, dict[str, Any]]:
    """Turn ``--env`` into a (name, highway-env config) pair.

    Args:
        spec: ``"in-distribution"``, ``"zero-shot"`` or the path of a JSON object of
            highway-env config overrides (applied on top of the in-distribution config).

    Returns:
        The environment's short name and its full override dictionary.

    Raises:
        EnvSpecError: unknown name, missing or malformed file.
    """
    if spec in NAMED_ENVS:
        return spec, copy.deepcopy(NAMED_ENVS[spec])
    path = Path(spec)
    if not path.suffix == ".json":
        raise EnvSpecError(
            f"unknown environment {spec!r}: use one of {sorted(NAMED_ENVS)} or a .json file"
        )
    overrides = read_user_file(path, "environment file", json.loads, "JSON")
    if not isinstance(overrides, dict):
        raise EnvSpecError(f"environment file {spec!r} must hold a JSON object of overrides")
    config = {**copy.deepcopy(IN_DISTRIBUTION), **overrides}
    check_env_config(config, source=f"environment file {spec!r}")
    return path.stem, config


#: the highway-env keys the recorder depends on: key -> (kind, minimum, maximum)
CHECKED_KEYS: dict[str, tuple[str, float, float]] = {
    "lanes_count": ("int", 1, 20),
    "vehicles_count": ("int", 1, 500),  # other vehicles (0: the batch simulator needs traffic)
    "duration": ("number", 1e-3, 3600),  # s; 1 h of simulated driving at most
    "simulation_frequency": ("int", 1, 1000),  # Hz
    "policy_frequency": ("int", 1, 100),  # Hz, and at most simulation_frequency
    "collision_reward": ("number", -1e6, 1e6),
    "high_speed_reward": ("number", -1e6, 1e6),
    "right_lane_reward": ("number", -1e6, 1e6),
    "lane_change_reward": ("number", -1e6, 1e6),
    "controlled_vehicles": ("int", 1, 1),  # the recorder drives one ego
    "ego_spacing": ("number", 1e-3, 100),
    "vehicles_density": ("number", 1e-3, 100),
    "scaling": ("number", 1e-3, 1e3),
    "screen_width": ("int", 1, 10000),
    "screen_height": ("int", 1, 10000),
}
#: boolean keys, and the value a key must have where only one works
BOOLEAN_KEYS = ("show_trajectories", "render_agent", "real_time_rendering",
                "neighbour_vehicles_connected_lanes", "normalize_reward", "offroad_terminal")
#: the traffic models of highway-env's ``other_vehicles_type`` (the batch simulator: IDMVehicle)
VEHICLE_TYPES = tuple(f"highway_env.vehicle.behavior.{name}" for name in
                      ("IDMVehicle", "LinearVehicle", "AggressiveVehicle", "DefensiveVehicle"))
#: the features of highway-env's Kinematics observation
_KINEMATICS_FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h",
                                        "long_off", "lat_off", "ang_off")
#: the options of the Kinematics observation: option -> check of its value
_KINEMATICS_OPTIONS: dict[str, Any] = {
    "type": lambda v: v == "Kinematics",
    "vehicles_count": lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 100,
    "features": lambda v: isinstance(v, list) and 1 <= len(v) <= 20 and all(
        f in _KINEMATICS_FEATURES for f in v),
    "absolute": lambda v: isinstance(v, bool), "normalize": lambda v: isinstance(v, bool),
    "clip": lambda v: isinstance(v, bool), "see_behind": lambda v: isinstance(v, bool),
    "observe_intentions": lambda v: isinstance(v, bool),
    "include_obstacles": lambda v: isinstance(v, bool),
    "order": lambda v: v in ("sorted", "shuffled"),
    "features_range": lambda v: isinstance(v, dict) and all(
        k in _KINEMATICS_FEATURES and isinstance(r, list) and len(r) == 2
        and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in r) and r[0] < r[1] for k, r in v.items()),
}
#: every key of highway-env's ``highway-fast-v0`` configuration (tests/test_envs.py checks this
#: list against highway-env's own ``default_config()``, which is not imported here)
ENV_KEYS = ("observation", "action", "simulation_frequency", "policy_frequency",
            "other_vehicles_type", "screen_width", "screen_height", "centering_position",
            "scaling", "show_trajectories", "render_agent", "offscreen_rendering",
            "manual_control", "real_time_rendering", "neighbour_vehicles_connected_lanes",
            "lanes_count", "vehicles_count", "controlled_vehicles", "initial_lane_id",
            "duration", "ego_spacing", "vehicles_density", "collision_reward",
            "right_lane_reward", "high_speed_reward", "lane_change_reward",
            "reward_speed_range", "normalize_reward", "offroad_terminal")
#: nesting depth allowed in an override value (highway-env's own configs nest 2-3 levels)
MAX_DEPTH = 16


def check_env_config(config: dict[str, Any], *, source: str = "environment",
                     full: bool = True) -> None:
    """Validate a highway-env configuration so that both simulators run it or refuse it.

    Every key must be one of :data:`ENV_KEYS`. Every key of :data:`CHECKED_KEYS` must have its
    type (an integer, or a finite number; a boolean or a string is neither) and lie in its range;
    ``policy_frequency`` must not exceed ``simulation_frequency``; ``reward_speed_range`` is
    two finite numbers, low < high; the :data:`BOOLEAN_KEYS` are booleans;
    ``initial_lane_id`` is null or a lane; ``other_vehicles_type`` one of
    :data:`VEHICLE_TYPES`; the observation is a Kinematics one (what the recorder logs and its
    agents take) with valid options; the action is ``{"type": "DiscreteMetaAction"}``;
    ``manual_control`` is off; no value nests deeper than :data:`MAX_DEPTH`. The batch
    simulator reproduces a subset of these (``record.sim.batchsim.unsupported_reason``):
    ``--sim auto`` runs the others in highway-env, ``--sim batch`` refuses them in one line.

    Args:
        config: the configuration.
        source: what it is, for the message.
        full: every check; False checks only what a reader of a log's ``env_config`` depends
            on (the numbers of :data:`CHECKED_KEYS` and the nesting), as a live env's full
            configuration may hold any other value (``record.runner.wrappers.LogRecorder``).

    Raises:
        EnvSpecError: one message naming ``source``, the key and the bad value.
    """
    if full:
        unknown = sorted(k for k in config if k not in ENV_KEYS)
        if unknown:
            raise EnvSpecError(f"{source}: unknown key {unknown[0]!r}; the valid keys are "
                               f"{', '.join(sorted(ENV_KEYS))}")
    for key, nested in config.items():
        if _depth(nested) > MAX_DEPTH:
            raise EnvSpecError(f"{source}: key {key!r} nests deeper than {MAX_DEPTH} levels")
    for key, (kind, low, high) in CHECKED_KEYS.items():
        if key not in config:
            continue
        value: Any = config[key]
        wanted = "an integer" if kind == "int" else "a finite number"
        ok_type = isinstance(value, int) if kind == "int" else isinstance(value, int | float)
        if isinstance(value, bool) or not ok_type or not math.isfinite(value):
            raise EnvSpecError(f"{source}: key {key!r} must be {wanted}, got {value!r:.80}")
        if not low <= value <= high:
            raise EnvSpecError(f"{source}: key {key!r} must be in [{low:g}, {high:g}], "
                               f"got {value!r}")
    if config.get("policy_frequency", 1) > config.get("simulation_frequency", 15):
        raise EnvSpecError(f"{source}: key 'policy_frequency' ({config['policy_frequency']}) "
                           f"must not exceed 'simulation_frequency' "
                           f"({config.get('simulation_frequency', 15)})")
    speeds = config.get("reward_speed_range", [20, 30])
    if not (isinstance(speeds, list) and len(speeds) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in speeds) and speeds[0] < speeds[1]):
        raise EnvSpecError(f"{source}: key 'reward_speed_range' must be [low, high] with "
                           f"finite low < high, got {speeds!r:.80}")
    if full:
        _check_other_keys(config, source)


def _check_other_keys(config: dict[str, Any], source: str) -> None:
    """The keys that are not numbers in a range (see :func:`check_env_config`)."""
    def bad(key: str, wanted: str) -> EnvSpecError:
        return EnvSpecError(f"{source}: key {key!r} must be {wanted}, got {config[key]!r:.80}")

    for key in BOOLEAN_KEYS:
        if key in config and not isinstance(config[key], bool):
            raise bad(key, "true or false")
    if config.get("manual_control", False) is not False:
        raise bad("manual_control", "false (the recorder drives the ego)")
    if not isinstance(config.get("offscreen_rendering"), bool | None):
        raise bad("offscreen_rendering", "null, true or false")
    lane = config.get("initial_lane_id")
    lanes = config.get("lanes_count", IN_DISTRIBUTION["lanes_count"])
    if lane is not None and not (isinstance(lane, int) and not isinstance(lane, bool)
                                 and 0 <= lane < lanes):
        raise bad("initial_lane_id", f"null or a lane in 0..{lanes - 1}")
    if config.get("other_vehicles_type", VEHICLE_TYPES[0]) not in VEHICLE_TYPES:
        raise bad("other_vehicles_type", f"one of {', '.join(VEHICLE_TYPES)}")
    centering = config.get("centering_position", [0.3, 0.5])
    if not (isinstance(centering, list) and len(centering) == 2 and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in centering)):
        raise bad("centering_position", "[x, y], two finite numbers")
    if config.get("action", {"type": "DiscreteMetaAction"}) != {"type": "DiscreteMetaAction"}:
        raise bad("action", '{"type": "DiscreteMetaAction"} (the five meta-actions)')
    observation = config.get("observation", {"type": "Kinematics"})
    if not isinstance(observation, dict) or observation.get("type") != "Kinematics":
        raise bad("observation", 'a Kinematics observation, {"type": "Kinematics", ...}')
    for option, value in observation.items():
        check = _KINEMATICS_OPTIONS.get(option)
        if check is None:
            raise EnvSpecError(f"{source}: key 'observation' has unknown option {option!r}; "
                               f"the valid ones are {', '.join(sorted(_KINEMATICS_OPTIONS))}")
        if not check(value):
            raise EnvSpecError(f"{source}: key 'observation' option {option!r} cannot be "
                               f"{value!r:.80}")


def _depth(value: Any, limit: int = MAX_DEPTH + 1) -> int:
    """Nesting depth of JSON lists / objects, counted up to ``limit``."""
    if limit <= 0 or not isinstance(value, dict | list):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_depth(v, limit - 1) for v in items), default=0)


def fast_sim_enabled() -> bool:
    """Whether the ``scps record`` / ``scps train`` commands install :mod:`record.sim.fastsim` for
    their run: yes unless the environment variable ``SCPS_FASTSIM`` is ``0``."""
    return os.environ.get("SCPS_FASTSIM", "1").strip() != "0"


def fast_sim_installed() -> bool:
    """Whether :mod:`record.sim.fastsim`'s patches are installed in this process (imports nothing:
    they cannot be unless that module was imported)."""
    module = sys.modules.get("record.sim.fastsim")
    return module is not None and bool(module.installed())


def make_env(config: dict[str, Any], *, render: bool = False) -> Any:
    """Create the highway-env environment (imports gymnasium and highway-env lazily).

    It leaves highway-env as it finds it: the bit-exact simulation speed-ups are the caller's
    choice, ``with record.sim.fastsim.patched(): ...`` (results are identical either way).

    Args:
        config: highway-env config overrides, e.g. from :func:`resolve_env`.
        render: create it with ``render_mode="rgb_array"``.

    Returns:
        A gymnasium environment.
    """
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    return gym.make(ENV_ID, config=copy.deepcopy(config), render_mode="rgb_array" if render else None)
