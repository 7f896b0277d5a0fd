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

NAMED_ENVS: dict[str, dict[str, Any]] = {"in-distribution": IN_DISTRIBUTION, "zero-shot": ZERO_SHOT}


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
    "vehicles_count": ("int", 0, 500),
    "duration": ("number", 1e-3, 3600),  # s; 1 h of simulated driving at most
    "simulation_frequency": ("int", 1, 1000),  # Hz
    "policy_frequency": ("int", 1, 100),  # Hz, and at most simulation_frequency
    "collision_reward": ("number", -1e6, 1e6),
    "high_speed_reward": ("number", -1e6, 1e6),
    "right_lane_reward": ("number", -1e6, 1e6),
}
#: nesting depth allowed in an override value (highway-env's own configs nest 2-3 levels)
MAX_DEPTH = 16


def check_env_config(config: dict[str, Any], *, source: str = "environment") -> None:
    """Validate the keys of a highway-env configuration that the recorder depends on.

    Every key of :data:`CHECKED_KEYS` must have its type (an integer, or a finite number; a
    boolean or a string is neither) and lie in its range; ``policy_frequency`` must not exceed
    ``simulation_frequency``; ``reward_speed_range`` is two finite numbers, low < high; no value
    nests deeper than :data:`MAX_DEPTH`. Other keys go to highway-env as given.

    Raises:
        EnvSpecError: one message naming ``source``, the key and the bad value.
    """
    for key, (kind, low, high) in CHECKED_KEYS.items():
        if key not in config:
            continue
        value: Any = config[key]
        wanted = "an integer" if kind == "int" else "a finite number"
        ok_type = isinstance(value, int) if kind == "int" else isinstance(value, int | float)
        if isinstance(value, bool) or not ok_type or not math.isfinite(value):
            raise EnvSpecError(f"{source}: key {key!r} must be {wanted}, got {value!r}")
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
                           f"finite low < high, got {speeds!r}")
    for key, value in config.items():
        if _depth(value) > MAX_DEPTH:
            raise EnvSpecError(f"{source}: key {key!r} nests deeper than {MAX_DEPTH} levels")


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
