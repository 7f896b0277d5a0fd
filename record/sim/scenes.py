"""Scenes between the simulator, the log and the core.

A log stores each step's scene *ragged*: the vehicles of all steps concatenated (``scene_x_m``
etc.) with ``scene_count`` vehicles per step. :func:`scenes_from_columns` turns that into the
core's padded :class:`scps.scene.SceneBatch`. The recorder builds the live scene through the same
function, so costs recomputed from a log are computed from exactly the arrays the supervisor saw.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from record.logs import schema
from scps.costs import ACTION_NAMES
from scps.errors import ScpsError
from scps.scene import SceneBatch


def _padded_index(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, slot) of every ragged entry in an (N, max(counts)) padded array."""
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rows = np.repeat(np.arange(len(counts)), counts)
    slots = np.arange(int(counts.sum())) - np.repeat(offsets, counts)
    return rows, slots


def _core_dtype(column_dtype: str) -> type:
    """The SceneBatch dtype of a scene column: int64 for integers, float64 otherwise."""
    return np.int64 if np.dtype(column_dtype).kind in "iu" else np.float64


def scenes_from_columns(columns: Mapping[str, np.ndarray]) -> SceneBatch:
    """Padded scenes from ragged log columns.

    Args:
        columns: the scene columns of N steps (``record.logs.schema.SCENE_COLUMNS``):
            ``scene_count`` (N,), the ragged per-vehicle ``scene_<f>`` (sum(scene_count),), the
            per-step ones (N,) and ``scene_target_speeds_mps`` (N, S).

    Returns:
        A SceneBatch of N scenes padded to max(scene_count) vehicles.
    """
    counts = np.asarray(columns[schema.SCENE_COUNT], dtype=np.int64)
    n_steps, width = len(counts), int(counts.max()) if len(counts) else 0
    rows, slots = _padded_index(counts)
    fields: dict[str, np.ndarray] = {}
    for f in schema.fields_of(schema.Kind.VEHICLE):
        out: np.ndarray = np.zeros((n_steps, width), dtype=_core_dtype(f.dtype))
        out[rows, slots] = columns[f"{schema.SCENE_PREFIX}{f.name}"]
        fields[f.name] = out
    for f in schema.fields_of(schema.Kind.SCENE_STEP, schema.Kind.SCENE_ROW):
        fields[f.name] = np.asarray(columns[f"{schema.SCENE_PREFIX}{f.name}"],
                                    dtype=_core_dtype(f.dtype))
    present = np.zeros((n_steps, width), dtype=bool)
    present[rows, slots] = True
    return SceneBatch(**fields, present=present)


class UnsupportedEnvError(ScpsError):
    """An environment whose road or actions the scene model cannot describe."""


def env_name(env: Any) -> str:
    """The environment's registered id (``highway-fast-v0``), else its class name."""
    spec = getattr(env, "spec", None) or getattr(getattr(env, "unwrapped", None), "spec", None)
    return str(spec.id) if spec is not None and spec.id else type(getattr(env, "unwrapped", env)).__name__


def _straight_road_problem(base: Any) -> str | None:
    """Why the road of ``base`` is not highway-env's straight multi-lane road, or None."""
    network = getattr(getattr(base, "road", None), "network", None)
    if network is None:
        return "it has no highway-env road (reset it first?)"
    edges = [(start, end) for start, ends in network.graph.items() for end in ends]
    if len(edges) != 1:
        return f"its road has {len(edges)} segments (a straight highway has one)"
    lanes = network.graph[edges[0][0]][edges[0][1]]
    if len(lanes) != base.config.get("lanes_count"):
        return f"its road has {len(lanes)} lanes but lanes_count is {base.config.get('lanes_count')}"
    for index, lane in enumerate(lanes):
        start, end = np.asarray(lane.start, dtype=float), np.asarray(lane.end, dtype=float)
        width = float(lane.width_at(0.0))
        straight = type(lane).__name__ == "StraightLane" and start[1] == end[1] and end[0] > start[0]
        if not straight or start[1] != index * width:
            return f"lane {index} is not a straight lane along +x at y = {index} * lane width"
    return None


def check_scene_env(env: Any) -> None:
    """Refuse environments whose scenes :func:`scene_from_env` cannot describe exactly.

    Supported: highway-env's straight-road highway family (``highway-v0``, ``highway-fast-v0``,
    any lanes / vehicles / density / frequency config) with the five discrete meta-actions.

    Raises:
        UnsupportedEnvError: naming the environment and what does not fit (merge, roundabout,
            intersection, curved lanes, other action sets).
    """
    base = getattr(env, "unwrapped", env)
    problem = _straight_road_problem(base)
    actions = getattr(getattr(base, "action_type", None), "actions", None)
    if problem is None and (not isinstance(actions, dict)
                            or tuple(actions.get(i) for i in range(len(actions))) != ACTION_NAMES):
        problem = (f"its actions are {actions!r}, not the discrete meta-actions "
                   f"{', '.join(ACTION_NAMES)}")
    if problem is None and getattr(base, "vehicle", None) is None:
        problem = "it has no ego vehicle (reset it first)"
    if problem is not None:
        raise UnsupportedEnvError(
            f"environment {env_name(env)!r} is not supported: {problem}; SCPS scenes describe "
            "highway-env's straight-road highway family (highway-v0, highway-fast-v0)")


def scene_from_env(env: Any) -> SceneBatch:
    """The current state of a live highway-env environment as a one-state scene.

    Args:
        env: a (wrapped) environment of the straight-road highway family, after ``reset``.

    Returns:
        A :class:`scps.scene.SceneBatch` with N = 1: every vehicle on the road, the ego's slot,
        its target-speed grid and the road's lane count and width.

    Raises:
        UnsupportedEnvError: another road type or action set (:func:`check_scene_env`).
    """
    check_scene_env(env)
    return scenes_from_columns(live_scene_columns(env))


def live_scene_columns(env: Any) -> dict[str, np.ndarray]:
    """One step's ragged scene columns read off a live highway-env environment.

    Args:
        env: a (wrapped) highway-env environment after ``reset``.

    Returns:
        The scene columns of :func:`scenes_from_columns` for N = 1.
    """
    base = env.unwrapped
    ego = base.vehicle
    vehicles = base.road.vehicles
    lane_width_m = float(base.road.network.get_lane(ego.lane_index).width_at(0.0))
    per_vehicle = np.array(
        [(v.position[0], v.position[1], v.velocity[0], v.speed, v.heading) for v in vehicles],
        dtype=np.float64,
    )
    columns: dict[str, np.ndarray] = {
        "scene_count": np.array([len(vehicles)], dtype=np.uint32),
        "scene_lane": np.array([v.lane_index[2] for v in vehicles], dtype=np.int32),
        "scene_target_lane": np.array([getattr(v, "target_lane_index", v.lane_index)[2]
                                       for v in vehicles], dtype=np.int32),
        "scene_ego": np.array([vehicles.index(ego)], dtype=np.uint32),
        "scene_lanes_count": np.array([base.config["lanes_count"]], dtype=np.uint32),
        "scene_lane_width_m": np.array([lane_width_m]),
        "scene_vehicle_length_m": np.array([float(ego.LENGTH)]),
        "scene_target_speeds_mps": np.asarray(ego.target_speeds, dtype=np.float64)[None],
    }
    for index, name in enumerate(("x_m", "y_m", "vx_mps", "speed_mps", "heading_rad")):
        columns[f"scene_{name}"] = per_vehicle[:, index].copy()
    return columns


def batch_scene_columns(sim: Any, row: int) -> dict[str, np.ndarray]:
    """:func:`live_scene_columns` of row ``row`` of a :class:`record.sim.batchsim.BatchHighway`.

    The same arrays (values, dtypes, vehicle order) as highway-env's scene in the same state:
    vehicles in slot order (ego first), ``vx`` = speed * cos(heading) as ``Vehicle.velocity``.
    """
    heading, speed = sim.heading[row], sim.speed[row]
    per_vehicle = np.stack([sim.x[row], sim.y[row], speed * np.cos(heading), speed, heading], axis=1)
    columns: dict[str, np.ndarray] = {
        "scene_count": np.array([sim.n_vehicles], dtype=np.uint32),
        "scene_lane": sim.lane[row].astype(np.int32),
        "scene_target_lane": sim.target_lane[row].astype(np.int32),
        "scene_ego": np.array([0], dtype=np.uint32),
        "scene_lanes_count": np.array([sim.config["lanes_count"]], dtype=np.uint32),
        "scene_lane_width_m": np.array([sim.lane_width_m]),
        "scene_vehicle_length_m": np.array([sim.vehicle_length_m]),
        "scene_target_speeds_mps": np.asarray(sim.target_speeds, dtype=np.float64)[None],
    }
    for index, name in enumerate(("x_m", "y_m", "vx_mps", "speed_mps", "heading_rad")):
        columns[f"scene_{name}"] = per_vehicle[:, index].copy()
    return columns


def recost(columns: Mapping[str, np.ndarray], profile: Any, dt_s: float | None = None) -> Any:
    """Constraint and norm costs of every logged step under ``profile``, from the logged scenes.

    Stateful terms re-run the logged history (:func:`history`); ``dt_s`` is then needed.

    Args:
        columns: log step columns (see :func:`scenes_from_columns`; with stateful terms also
            ``step`` and ``action``), whole episodes in logged order.
        profile: a :class:`scps.profiles.Profile`.
        dt_s: the log's policy period [s] (``record.logs.metadata.RunMetadata.dt_s``).

    Returns:
        A :class:`scps.costs.CostBreakdown` with (N, 5) arrays.
    """
    from scps.costs import evaluate_terms, profile_terms

    terms = profile_terms(profile)
    if any(term.stateful is not None for term in terms):
        return history(columns, profile, dt_s).costs
    return evaluate_terms(scenes_from_columns(columns), profile, terms)


def history(columns: Mapping[str, np.ndarray], profile: Any, dt_s: float | None) -> Any:
    """Every logged step's costs and stateful terms' states under ``profile``, re-running the
    logged history: each episode from its first step (``step`` = 0), with the logged executed
    actions, in logged order (:func:`scps.history.evaluate_history`).

    Returns:
        A :class:`scps.history.History`.

    Raises:
        ScpsError: no ``dt_s``, or the steps are not whole episodes in logged order.
    """
    from scps.costs import profile_terms
    from scps.history import evaluate_history

    if dt_s is None:
        raise ScpsError("re-costing stateful terms needs the log's policy period (dt_s)")
    step = np.asarray(columns["step"], dtype=np.int64)
    starts = step == 0
    follows = np.concatenate([[False], step[1:] == step[:-1] + 1])
    if len(step) and not (starts | follows).all():
        bad = int(np.argmin(starts | follows))
        raise ScpsError(f"stateful terms need whole episodes in logged order; row {bad} is step "
                        f"{int(step[bad])} after step {int(step[bad - 1]) if bad else '-'}")
    return evaluate_history(scenes_from_columns(columns), profile, profile_terms(profile),
                            starts=starts, actions=np.asarray(columns["action"]), dt_s=dt_s)


def ego_lanes(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """The ego's current lane id per step, (N,) int32, from ragged scene columns."""
    counts = np.asarray(columns["scene_count"], dtype=np.int64)
    first_vehicle = np.cumsum(counts) - counts
    ego = np.asarray(columns["scene_ego"], dtype=np.int64)
    return np.asarray(columns["scene_lane"])[first_vehicle + ego].astype(np.int32)
