"""A batched, structure-of-arrays re-implementation of highway-env's straight-road highway.

:class:`BatchHighway` steps B independent ``highway-fast-v0`` / ``highway-v0`` environments at once
(IDM/MOBIL traffic, the ``MDPVehicle`` ego with ``DiscreteMetaAction``, the default Kinematics
observation, the reward and termination) and reproduces highway-env 1.12.1 bit for bit: every
vehicle's position, heading, speed, lane, target lane and crashed flag, the observation, reward,
terminated and truncated are ``==`` to highway-env's after every frame (``tests/test_batchsim.py``
compares them; :func:`supported` names what is covered).

State is one (B, V) float64 / int64 / bool array per vehicle attribute, slot 0 the ego and slots
1..V-1 the IDM vehicles in ``road.vehicles`` order. A frame is computed as highway-env computes it:

* every vehicle decides from the positions at the start of the frame (``Road.act`` moves
  nothing), so the neighbour searches, IDM accelerations and MOBIL tests are evaluated for all
  vehicles at once;
* the only order dependence inside ``Road.act`` is ``IDMVehicle.change_lane_policy``'s abort
  test, which reads the target lanes of the vehicles before it in the list as they were just
  updated; it runs as a loop over vehicle slots, each iteration one numpy operation over B;
* collisions are tested pairwise in ``Road.step``'s order; the pairs that pass highway-env's
  own spherical pre-check (computed vectorised with the same operations) are resolved by
  highway-env's polygon routine itself, in order.

Exactness rests on facts checked by ``tests/test_batchsim.py`` on the running machine: numpy's
vectorised ``sin``, ``cos``, ``tan``, ``arctan``, ``arcsin``, ``power``, ``sqrt``, ``remainder``
and ``clip`` equal its scalar calls bit for bit, and ``np.dot`` / ``np.linalg.norm`` of two
2-vectors equal the plain ``a0*b0 + a1*b1`` (no fused multiply-add). Every formula is highway-env's
with the same operations in the same order; lane coordinates on the axis-aligned straight lanes
of ``straight_road_network`` are the exact products ``x`` and ``y - 4 k`` (up to the sign of a
zero where only comparisons, absolute values or sums follow). MOBIL's politeness term is
``0.0 * (finite)``, which cannot change the comparison it feeds, so it is not computed.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

# highway-env's constants, read from its classes (one source of truth)
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from scps.errors import FieldError, ScpsError

ENV_IDS = ("highway-fast-v0", "highway-v0")
"""Environments whose configurations :class:`BatchHighway` can simulate."""

_LANE_LENGTH = 10000.0  # straight_road_network's default length [m]
_SPEED_LIMIT = 30.0  # HighwayEnv._create_road's speed limit [m/s]
_WIDTH = float(StraightLane.DEFAULT_WIDTH)
_VLEN = float(AbstractLane.VEHICLE_LENGTH)
_DIAGONAL = float(np.sqrt(Vehicle.LENGTH**2 + Vehicle.WIDTH**2))

_OBS_DEFAULT = {"type": "Kinematics"}
_ACTION_DEFAULT = {"type": "DiscreteMetaAction"}
_IDM_PATH = "highway_env.vehicle.behavior.IDMVehicle"


class UnsupportedConfigError(ScpsError):
    """A configuration that :class:`BatchHighway` does not reproduce exactly."""


def full_config(env_id: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """highway-env's complete configuration of ``env_id`` with ``overrides`` (as ``configure``)."""
    from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast

    classes = {"highway-fast-v0": HighwayEnvFast, "highway-v0": HighwayEnv}
    if env_id not in classes:
        raise UnsupportedConfigError(f"environment {env_id!r} is not one of {list(ENV_IDS)}")
    config = classes[env_id].default_config()
    config.update(copy.deepcopy(overrides))
    return config


def unsupported_reason(env_id: str, overrides: dict[str, Any]) -> str | None:
    """Why ``env_id`` with ``overrides`` cannot be batch-simulated exactly, or None if it can."""
    try:
        config = full_config(env_id, overrides)
    except UnsupportedConfigError as err:
        return str(err)
    checks = [
        (config["observation"] == _OBS_DEFAULT, "observation must be the default Kinematics"),
        (config["action"] == _ACTION_DEFAULT, "action must be the default DiscreteMetaAction"),
        (config["other_vehicles_type"] == _IDM_PATH, "other_vehicles_type must be IDMVehicle"),
        (config["controlled_vehicles"] == 1, "controlled_vehicles must be 1"),
        (not config["manual_control"], "manual_control must be off"),
        (not config["show_trajectories"], "show_trajectories must be off"),
        (isinstance(config["lanes_count"], int) and config["lanes_count"] >= 1,
         "lanes_count must be a positive integer"),
        (isinstance(config["vehicles_count"], int) and config["vehicles_count"] >= 0,
         "vehicles_count must be a non-negative integer"),
        (config["initial_lane_id"] is None
         or (isinstance(config["initial_lane_id"], int)
             and 0 <= config["initial_lane_id"] < config["lanes_count"]),
         "initial_lane_id must be None or a lane"),
        (config["simulation_frequency"] // config["policy_frequency"] >= 1,
         "simulation_frequency must be at least policy_frequency"),
    ]
    for ok, reason in checks:
        if not ok:
            return reason
    return None


try:  # the ufunc behind np.clip (numpy >= 2; numpy 1.x keeps it in numpy.core)
    from numpy._core import umath as _umath
except ImportError:  # pragma: no cover
    from numpy.core import umath as _umath  # type: ignore[no-redef]
_clip: Any = getattr(_umath, "clip")  # noqa: B009  (what np.clip calls, without its Python layers)


def _not_zero(x: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """``utils.not_zero`` elementwise."""
    return np.where(np.abs(x) > eps, x, np.where(x >= 0, eps, -eps))


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """``utils.wrap_to_pi`` elementwise (same operations)."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def _py_min(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Python's ``min(a, b)`` elementwise (``a`` unless ``b < a``)."""
    return np.where(b < a, b, a)


def _py_max(a: np.ndarray, b: Any) -> np.ndarray:
    """Python's ``max(a, b)`` elementwise (``a`` unless ``b > a``)."""
    return np.where(b > a, b, a)


@dataclass
class _Kin:
    """Per-frame derived kinematics, (B, V) each."""

    cos: np.ndarray
    sin: np.ndarray
    vx: np.ndarray
    vy: np.ndarray


def _idm_acceleration(delta: np.ndarray, e_speed: np.ndarray, e_target: np.ndarray,
                      e_x: np.ndarray, e_vx: np.ndarray, e_vy: np.ndarray, e_cos: np.ndarray,
                      e_sin: np.ndarray, has_front: np.ndarray, f_x: np.ndarray, f_vx: np.ndarray,
                      f_vy: np.ndarray) -> np.ndarray:
    """``IDMVehicle.acceleration(ego, front)`` evaluated with the deciding vehicle's ``delta``.

    All arguments broadcast together; ``has_front`` False means ``front_vehicle=None``.
    """
    target = _clip(e_target, 0, _SPEED_LIMIT)
    ratio = _py_max(e_speed, 0.0) / np.abs(_not_zero(target))
    free = IDMVehicle.COMFORT_ACC_MAX * (1 - np.power(ratio, delta))
    d = f_x - e_x
    dv = (e_vx - f_vx) * e_cos + (e_vy - f_vy) * e_sin
    ab = -IDMVehicle.COMFORT_ACC_MAX * IDMVehicle.COMFORT_ACC_MIN
    gap = (IDMVehicle.DISTANCE_WANTED + e_speed * IDMVehicle.TIME_WANTED
           + e_speed * dv / (2 * np.sqrt(ab)))
    interaction = IDMVehicle.COMFORT_ACC_MAX * np.power(gap / _not_zero(d), 2)
    return np.where(has_front, free - interaction, free)


def _rectangle(x: np.ndarray, y: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """``RoadObject.polygon`` of (P,) vehicles: (P, 5, 2), the first corner repeated."""
    half_l, half_w = Vehicle.LENGTH / 2, Vehicle.WIDTH / 2
    corners = ((-half_l, -half_w), (-half_l, +half_w), (+half_l, +half_w), (+half_l, -half_w))
    points = np.empty((len(x), 5, 2))
    for k, (px, py) in enumerate(corners):  # (rotation @ points).T + position
        points[:, k, 0] = (cos * px + (-sin) * py) + x
        points[:, k, 1] = (sin * px + cos * py) + y
    points[:, 4] = points[:, 0]
    return points


def _interval_distance(min_a: np.ndarray, max_a: np.ndarray, min_b: np.ndarray,
                       max_b: np.ndarray) -> np.ndarray:
    """``utils.interval_distance`` elementwise."""
    return np.where(min_a < min_b, min_b - max_a, min_a - max_b)


def _project(polygon: np.ndarray, n0: np.ndarray, n1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``utils.project_polygon``: min and max of ``p.dot(normal)`` over a (P, 5, 2) polygon."""
    projected = polygon[:, :, 0] * n0[:, None] + polygon[:, :, 1] * n1[:, None]
    return projected.min(axis=1), projected.max(axis=1)


def polygons_intersecting(box_a: tuple[np.ndarray, ...], box_b: tuple[np.ndarray, ...]
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``utils.are_polygons_intersecting`` of P vehicle pairs at once (the same operations).

    Args:
        box_a: (x, y, cos heading, sin heading, displacement x, displacement y) of the first
            vehicles, (P,) each; ``box_b`` the same of the second ones.

    Returns:
        intersecting (P,), will_intersect (P,) and the translation (P, 2) (zero unless
        will_intersect).
    """
    a = _rectangle(*box_a[:4])
    b = _rectangle(*box_b[:4])
    da = np.stack(box_a[4:], axis=1)
    db = np.stack(box_b[4:], axis=1)
    n = len(a)
    intersecting = np.ones(n, dtype=bool)
    will_intersect = np.ones(n, dtype=bool)
    min_distance = np.full(n, np.inf)
    axis = np.zeros((n, 2))
    center = ((((a[:, 0] + a[:, 1]) + a[:, 2]) + a[:, 3]) / 4
              - (((b[:, 0] + b[:, 1]) + b[:, 2]) + b[:, 3]) / 4)
    relative = da - db
    for polygon in (a, b):
        for k in range(4):
            p1, p2 = polygon[:, k], polygon[:, k + 1]
            n0 = -p2[:, 1] + p1[:, 1]
            n1 = p2[:, 0] - p1[:, 0]
            norm = np.sqrt(n0 * n0 + n1 * n1)
            n0, n1 = n0 / norm, n1 / norm
            min_a, max_a = _project(a, n0, n1)
            min_b, max_b = _project(b, n0, n1)
            intersecting &= ~(_interval_distance(min_a, max_a, min_b, max_b) > 0)
            projection = n0 * relative[:, 0] + n1 * relative[:, 1]
            min_a = np.where(projection < 0, min_a + projection, min_a)
            max_a = np.where(projection < 0, max_a, max_a + projection)
            distance = _interval_distance(min_a, max_a, min_b, max_b)
            will_intersect &= ~(distance > 0)
            closer = np.abs(distance) < min_distance
            min_distance = np.where(closer, np.abs(distance), min_distance)
            sign = center[:, 0] * n0 + center[:, 1] * n1 > 0
            new_axis = np.stack([np.where(sign, n0, -n0), np.where(sign, n1, -n1)], axis=1)
            axis = np.where(closer[:, None], new_axis, axis)
    translation = np.where(will_intersect[:, None], min_distance[:, None] * axis, 0.0)
    return intersecting, will_intersect, translation


class BatchHighway:
    """B highway environments stepped together, bit-exact with highway-env.

    Args:
        overrides: highway-env config overrides (as given to ``gym.make(..., config=...)``).
        batch: number of environments B.
        env_id: ``"highway-fast-v0"`` (only the ego checks collisions) or ``"highway-v0"``.

    Raises:
        UnsupportedConfigError: the configuration is outside what this simulator reproduces.
    """

    def __init__(self, overrides: dict[str, Any], batch: int, *, env_id: str = "highway-fast-v0"):
        reason = unsupported_reason(env_id, overrides)
        if reason is not None:
            raise UnsupportedConfigError(reason)
        if batch < 1:
            raise FieldError("batch", f"must be >= 1, got {batch}")
        self.config = full_config(env_id, overrides)
        self.env_id = env_id
        self.batch = batch
        self.lanes = int(self.config["lanes_count"])
        self.n_vehicles = 1 + int(self.config["vehicles_count"])
        self.frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        self.dt = 1 / self.config["simulation_frequency"]
        self.target_speeds = np.asarray(MDPVehicle.DEFAULT_TARGET_SPEEDS, dtype=np.float64)
        self.lane_width_m = _WIDTH
        self.vehicle_length_m = float(Vehicle.LENGTH)
        self.actions = dict(DiscreteMetaAction.ACTIONS_ALL)
        self.check_collisions = np.ones(self.n_vehicles, dtype=bool)
        if env_id == "highway-fast-v0":
            self.check_collisions[1:] = False
        shape = (batch, self.n_vehicles)
        self.x = np.zeros(shape)
        self.y = np.zeros(shape)
        self.heading = np.zeros(shape)
        self.speed = np.zeros(shape)
        self.lane = np.zeros(shape, dtype=np.int64)
        self.target_lane = np.zeros(shape, dtype=np.int64)
        self.target_speed = np.zeros(shape)
        self.delta = np.full(shape, IDMVehicle.DELTA)
        self.timer = np.zeros(shape)
        self.crashed = np.zeros(shape, dtype=bool)
        self.impact = np.zeros((*shape, 2))
        self.has_impact = np.zeros(shape, dtype=bool)
        self.steering = np.zeros(shape)
        self.acceleration = np.zeros(shape)
        self.speed_index = np.zeros(batch, dtype=np.int64)
        self.time = np.zeros(batch)
        self.steps = np.zeros(batch, dtype=np.int64)
        self._slots = np.arange(self.n_vehicles)
        self._row_base = (np.arange(batch) * self.n_vehicles)[:, None]

    # ------------------------------------------------------------------ reset
    def reset(self, seeds: list[int], envs: np.ndarray | list[int] | None = None) -> np.ndarray:
        """Reset environments as ``env.reset(seed=...)`` does.

        Args:
            seeds: one seed per reset environment.
            envs: the environments to reset (default all B, then ``len(seeds) == B``).

        Returns:
            The (B, 5, 5) float32 observations of all environments.
        """
        from gymnasium.utils import seeding

        rows = list(range(self.batch)) if envs is None else [int(e) for e in envs]
        if len(rows) != len(seeds):
            raise FieldError("seeds", f": {len(seeds)} seeds for {len(rows)} environments")
        for row, seed in zip(rows, seeds, strict=True):
            self.reset_row(row, seeding.np_random(int(seed))[0])
        return self.observe()

    def reset_row(self, b: int, rng: np.random.Generator) -> None:
        """``HighwayEnv._reset`` of environment ``b`` drawing from ``rng`` (the env's ``np_random``:
        the same draws in the same order; a reset without a seed continues the generator)."""
        cfg = self.config
        lanes = self.lanes
        xs: list[float] = []
        lane_ids: list[int] = []
        speeds: list[float] = []
        deltas: list[float] = []
        for slot in range(self.n_vehicles):
            rng.choice(["0"])  # Vehicle.create_random's _from and _to draws
            rng.choice(["1"])
            if slot == 0 and cfg["initial_lane_id"] is not None:
                lane_id = int(cfg["initial_lane_id"])
            else:
                lane_id = int(rng.choice(lanes))
            if slot == 0:
                speed: Any = 25.0
                spacing = cfg["ego_spacing"]
            else:
                speed = rng.uniform(0.7 * 30, 0.8 * 30)
                spacing = 1 / cfg["vehicles_density"]
            default_spacing = 12 + 1.0 * speed
            offset = spacing * default_spacing * np.exp(-5 / 40 * lanes)
            x0 = np.max(xs) if xs else 3 * offset
            x0 += offset * rng.uniform(0.9, 1.1)
            xs.append(float(x0))
            lane_ids.append(lane_id)
            speeds.append(speed)
            if slot > 0:
                deltas.append(rng.uniform(low=IDMVehicle.DELTA_RANGE[0], high=IDMVehicle.DELTA_RANGE[1]))
        x = np.array(xs)
        # StraightLane.position(x0, 0) = start + x0 * direction + 0 * lateral
        y = np.array(lane_ids, dtype=np.float64) * _WIDTH + x * 0.0 + 0 * 1.0
        x = 0.0 + x * 1.0 + 0 * -0.0
        self.x[b], self.y[b] = x, y
        self.heading[b] = 0.0
        self.speed[b] = speeds
        lane = self._closest_lane(self.x[b:b + 1], self.y[b:b + 1], self.heading[b:b + 1])[0]
        self.lane[b] = lane
        self.target_lane[b] = lane
        self.target_speed[b] = speeds
        ego_index = self._speed_to_index(np.float64(25.0))
        self.speed_index[b] = ego_index
        self.target_speed[b, 0] = self.target_speeds[ego_index]
        self.delta[b, 0] = IDMVehicle.DELTA
        self.delta[b, 1:] = deltas
        position_sum = x + y  # np.sum of the 2-vector position
        self.timer[b] = (position_sum * np.pi) % IDMVehicle.LANE_CHANGE_DELAY
        self.timer[b, 0] = 0.0
        self.crashed[b] = False
        self.impact[b] = 0.0
        self.has_impact[b] = False
        self.steering[b] = 0.0
        self.acceleration[b] = 0.0
        self.time[b] = 0
        self.steps[b] = 0

    def _speed_to_index(self, speed: Any) -> Any:
        """``MDPVehicle.speed_to_index`` (elementwise)."""
        ts = self.target_speeds
        x = (speed - ts[0]) / (ts[-1] - ts[0])
        return np.clip(np.round(x * (ts.size - 1)), 0, ts.size - 1).astype(np.int64)

    # ------------------------------------------------------------------ geometry
    def _closest_lane(self, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """``RoadNetwork.get_closest_lane_index`` for (B', V) positions: the lane ids (B', V)."""
        k = np.arange(self.lanes, dtype=np.float64) * _WIDTH
        r = (x[..., None] * -0.0) + (y[..., None] - k)
        s = x[..., None]
        angle = np.abs(_wrap_to_pi(heading - 0.0))[..., None]
        distances = np.abs(r) + _py_max(s - _LANE_LENGTH, 0) + _py_max(0 - s, 0) + 1.0 * angle
        return np.argmin(distances, axis=-1)

    def _on_lane(self) -> np.ndarray:
        """(B, V, L): ``lane.on_lane(position, margin=1)`` of every vehicle on every lane."""
        k = np.arange(self.lanes, dtype=np.float64) * _WIDTH
        lateral = np.abs((self.x[..., None] * -0.0) + (self.y[..., None] - k))
        s = self.x[..., None]
        return (lateral <= _WIDTH / 2 + 1) & (s >= -_VLEN) & (s < _LANE_LENGTH + _VLEN)

    def _neighbours(self, on_lane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``Road.neighbour_vehicles`` of every vehicle on every lane.

        The vehicles of each environment are sorted by (x ascending, slot descending); the front
        vehicle of ``i`` on lane k is then the first on-lane vehicle other than ``i`` from the
        first position with x >= x_i (the largest slot among equal x, as the original loop's
        ``<=`` keeps the last one), and the rear vehicle the last on-lane one before it (the
        smallest slot among equal x, as ``>`` keeps the first).

        Args:
            on_lane: (B, V, L) from :meth:`_on_lane`.

        Returns:
            front, rear: (B, V, L) slots, -1 for none.
        """
        b, v = self.x.shape
        rows = np.arange(b)[:, None]
        positions = np.arange(v)
        order = np.lexsort((np.broadcast_to(-positions, (b, v)), self.x), axis=-1)
        xs = self.x[rows, order]
        pos = np.empty_like(order)
        pos[rows, order] = positions
        new_group = np.ones((b, v), dtype=bool)
        new_group[:, 1:] = xs[:, 1:] != xs[:, :-1]
        group_start = np.maximum.accumulate(np.where(new_group, positions, 0), axis=1)
        start = group_start[rows, pos]
        on_sorted = on_lane[rows, order]
        index = positions[None, :, None]
        nxt = np.full((b, v + 1, self.lanes), v, dtype=np.int64)
        nxt[:, :v] = np.minimum.accumulate(np.where(on_sorted, index, v)[:, ::-1], axis=1)[:, ::-1]
        prv = np.full((b, v + 1, self.lanes), -1, dtype=np.int64)
        prv[:, 1:] = np.maximum.accumulate(np.where(on_sorted, index, -1), axis=1)
        lanes = np.arange(self.lanes)
        row_base = (np.arange(b) * (v + 1))[:, None, None]
        flat_nxt = nxt.reshape(-1)
        first = flat_nxt[(row_base + start[..., None]) * self.lanes + lanes]
        after_self = flat_nxt[(row_base + pos[..., None] + 1) * self.lanes + lanes]
        first = np.where(first == pos[..., None], after_self, first)
        order_ext = np.concatenate([order, np.full((b, 1), -1, dtype=order.dtype)], axis=1)
        front = order_ext.reshape(-1)[row_base + first]
        last = prv.reshape(-1)[(row_base + start[..., None]) * self.lanes + lanes]
        rear = np.where(last >= 0, order_ext.reshape(-1)[row_base + last], -1)
        return front, rear

    def _steering_control(self, target_lane: np.ndarray, kin: _Kin) -> np.ndarray:
        """``ControlledVehicle.steering_control`` for every vehicle (B, V) towards ``target_lane``."""
        cv = ControlledVehicle
        lateral = (self.x * -0.0) + (self.y - target_lane * _WIDTH)
        lateral_speed_command = -cv.KP_LATERAL * lateral
        heading_command = np.arcsin(_clip(lateral_speed_command / _not_zero(self.speed), -1, 1))
        heading_ref = 0.0 + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = cv.KP_HEADING * _wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(
            cv.LENGTH / 2 / _not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return _clip(steering_angle, -cv.MAX_STEERING_ANGLE, cv.MAX_STEERING_ANGLE)

    # ------------------------------------------------------------------ ego action
    def _ego_action(self, actions: np.ndarray, envs: np.ndarray) -> None:
        """``DiscreteMetaAction.act`` -> ``MDPVehicle.act`` for the ego of environments ``envs``."""
        for b in np.flatnonzero(envs):
            label = self.actions[int(actions[b])]
            if label in ("FASTER", "SLOWER"):
                index = int(self._speed_to_index(self.speed[b, 0])) + (1 if label == "FASTER" else -1)
                index = int(np.clip(index, 0, self.target_speeds.size - 1))
                self.speed_index[b] = index
                self.target_speed[b, 0] = self.target_speeds[index]
            elif label in ("LANE_LEFT", "LANE_RIGHT"):
                step = -1 if label == "LANE_LEFT" else 1
                new = int(np.clip(self.target_lane[b, 0] + step, 0, self.lanes - 1))
                lateral = abs((self.x[b, 0] * -0.0) + (self.y[b, 0] - new * _WIDTH))
                if lateral <= 2 * _WIDTH and 0 <= self.x[b, 0] < _LANE_LENGTH + _VLEN:
                    self.target_lane[b, 0] = new

    # ------------------------------------------------------------------ one frame
    def _act(self) -> None:
        """``Road.act``: every vehicle's steering and acceleration from the frame's positions."""
        kin = _Kin(np.cos(self.heading), np.sin(self.heading), None, None)  # type: ignore[arg-type]
        kin.vx = self.speed * kin.cos
        kin.vy = self.speed * kin.sin
        front, rear = self._neighbours(self._on_lane())
        lane, start_target = self.lane, self.target_lane.copy()
        idm = self._slots[None, :] > 0
        active = idm & ~self.crashed

        row_base = self._row_base
        lane_base = (row_base + self._slots) * self.lanes
        front_flat, rear_flat = front.reshape(-1), rear.reshape(-1)

        def gather(values: np.ndarray, slots: np.ndarray) -> np.ndarray:
            """values[b, slots[b, i]] (any value where a slot is -1)."""
            return values.reshape(-1)[row_base + slots]

        def front_on(k: np.ndarray) -> np.ndarray:
            return front_flat[lane_base + np.clip(k, 0, self.lanes - 1)]

        def acc_self(front_slots: np.ndarray) -> np.ndarray:
            """acceleration(ego=self, front) of every vehicle."""
            return _idm_acceleration(
                self.delta, self.speed, self.target_speed, self.x, kin.vx, kin.vy, kin.cos, kin.sin,
                front_slots >= 0, gather(self.x, front_slots), gather(kin.vx, front_slots),
                gather(kin.vy, front_slots))

        a_own = acc_self(front_on(lane))
        # --- MOBIL, for the vehicles that are not changing lane and whose timer has run out
        changing = lane != start_target
        mobil = active & ~changing & (self.timer > IDMVehicle.LANE_CHANGE_DELAY)
        mobil_target = lane.copy()
        for step in (-1, 1):
            side = lane + step
            valid = mobil & (side >= 0) & (side < self.lanes)
            lateral = np.abs((self.x * -0.0) + (self.y - side * _WIDTH))
            valid &= (lateral <= 2 * _WIDTH) & (self.x >= 0) & (self.x < _LANE_LENGTH + _VLEN)
            valid &= ~(np.abs(self.speed) < 1)
            new_front = front_on(side)
            new_rear = rear_flat[lane_base + np.clip(side, 0, self.lanes - 1)]
            # acceleration(ego=new_following, front=self), with self's delta
            pred = _idm_acceleration(
                self.delta, gather(self.speed, new_rear), gather(self.target_speed, new_rear),
                gather(self.x, new_rear), gather(kin.vx, new_rear), gather(kin.vy, new_rear),
                gather(kin.cos, new_rear), gather(kin.sin, new_rear), np.ones_like(mobil),
                self.x, kin.vx, kin.vy)
            pred = np.where(new_rear >= 0, pred, 0)
            safe = ~(pred < -IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED)
            jerk = acc_self(new_front) - a_own
            gain = ~(jerk < IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN)
            mobil_target = np.where(valid & safe & gain, side, mobil_target)
        self.timer = np.where(mobil, 0, self.timer)
        # --- the ordered part: abort tests read the targets just updated before them
        target = self.target_lane
        aborting = active & changing
        done_upto: Any = 0
        for i in np.flatnonzero(aborting.any(axis=0)):
            apply = slice(done_upto, i)
            target[:, apply] = np.where(mobil[:, apply], mobil_target[:, apply], target[:, apply])
            done_upto = i
            t_i = target[:, i:i + 1]
            d = self.x - self.x[:, i:i + 1]
            dv = (kin.vx[:, i:i + 1] - kin.vx) * kin.cos[:, i:i + 1] + \
                 (kin.vy[:, i:i + 1] - kin.vy) * kin.sin[:, i:i + 1]
            ab = -IDMVehicle.COMFORT_ACC_MAX * IDMVehicle.COMFORT_ACC_MIN
            s_i = self.speed[:, i:i + 1]
            d_star = IDMVehicle.DISTANCE_WANTED + s_i * IDMVehicle.TIME_WANTED + s_i * dv / (2 * np.sqrt(ab))
            blocked = (self._slots != i) & (lane != t_i) & (target == t_i) & (d > 0) & (d < d_star)
            abort = aborting[:, i] & blocked.any(axis=1)
            target[:, i] = np.where(abort, lane[:, i], target[:, i])
        rest = slice(done_upto, None)
        target[:, rest] = np.where(mobil[:, rest], mobil_target[:, rest], target[:, rest])
        # --- steering and IDM acceleration with the final targets
        steering = self._steering_control(target, kin)
        a_target = acc_self(front_on(target))
        acc = np.where(lane != target, _py_min(a_own, a_target), a_own)
        acc = _clip(acc, -IDMVehicle.ACC_MAX, IDMVehicle.ACC_MAX)
        ego_acc = ControlledVehicle.KP_A * (self.target_speed[:, 0] - self.speed[:, 0])
        acc[:, 0] = ego_acc
        self.steering = np.where(active | ~idm, steering, self.steering)
        self.acceleration = np.where(active | ~idm, acc, self.acceleration)

    def _step_dynamics(self) -> None:
        """``Road.step``'s ``vehicle.step(dt)`` for every vehicle."""
        dt = self.dt
        idm = self._slots[None, :] > 0
        self.timer = np.where(idm, self.timer + dt, self.timer)
        steering = np.where(self.crashed, 0.0, self.steering)
        acc = np.where(self.crashed, -1.0 * self.speed, self.acceleration)
        acc = np.where(self.speed > Vehicle.MAX_SPEED, _py_min(acc, 1.0 * (Vehicle.MAX_SPEED - self.speed)),
                       np.where(self.speed < Vehicle.MIN_SPEED,
                                _py_max(acc, 1.0 * (Vehicle.MIN_SPEED - self.speed)), acc))
        beta = np.arctan(1 / 2 * np.tan(steering))
        self.x = self.x + self.speed * np.cos(self.heading + beta) * dt
        self.y = self.y + self.speed * np.sin(self.heading + beta) * dt
        self.x = np.where(self.has_impact, self.x + self.impact[..., 0], self.x)
        self.y = np.where(self.has_impact, self.y + self.impact[..., 1], self.y)
        self.crashed = self.crashed | self.has_impact
        self.has_impact = np.zeros_like(self.has_impact)
        self.heading = self.heading + self.speed * np.sin(beta) / (Vehicle.LENGTH / 2) * dt
        self.speed = self.speed + acc * dt
        self.lane = self._closest_lane(self.x, self.y, self.heading)

    def _collisions(self) -> None:
        """``Road.step``'s pairwise ``handle_collisions`` loop, in its order."""
        v = self.n_vehicles
        if not self.check_collisions[1:].any():  # only the ego checks: pairs (0, j)
            first = np.zeros(v - 1, dtype=np.int64)
            second = np.arange(1, v)
        else:
            checked = np.triu(np.ones((v, v), dtype=bool), 1) & \
                (self.check_collisions[:, None] | self.check_collisions[None, :])
            first, second = np.nonzero(checked)
        dx = self.x[:, second] - self.x[:, first]
        dy = self.y[:, second] - self.y[:, first]
        reach = (_DIAGONAL + _DIAGONAL) / 2 + self.speed[:, first] * self.dt
        near = ~(np.sqrt(dx * dx + dy * dy) > reach)  # RoadObject._is_colliding's pre-check
        envs, pairs = np.nonzero(near)  # in (environment, i, j) order
        if not len(envs):
            return
        i, j = first[pairs], second[pairs]
        intersecting, will_intersect, transition = polygons_intersecting(
            *(self._box(envs, k) for k in (i, j)))
        for n in np.flatnonzero(will_intersect | intersecting):
            b, vi, vj = envs[n], i[n], j[n]
            if will_intersect[n]:
                self.impact[b, vi] = transition[n] / 2
                self.impact[b, vj] = -transition[n] / 2
                self.has_impact[b, vi] = self.has_impact[b, vj] = True
            if intersecting[n]:
                self.crashed[b, vi] = self.crashed[b, vj] = True

    def _box(self, envs: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, ...]:
        """(x, y, heading, speed * dt along the heading) of the given (environment, slot) pairs."""
        heading = self.heading[envs, slots]
        speed = self.speed[envs, slots]
        return (self.x[envs, slots], self.y[envs, slots], np.cos(heading), np.sin(heading),
                speed * np.cos(heading) * self.dt, speed * np.sin(heading) * self.dt)

    def frame(self, actions: np.ndarray | None = None) -> None:
        """One simulation frame of every environment (``AbstractEnv._simulate``'s loop body)."""
        if actions is not None:
            self._ego_action(actions, self.steps % self.frames == 0)
        self._act()
        self._step_dynamics()
        self._collisions()
        self.steps += 1

    # ------------------------------------------------------------------ policy step
    def step(self, actions: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                             np.ndarray, dict[str, np.ndarray]]:
        """``env.step(action)`` in every environment.

        Args:
            actions: (B,) DiscreteMetaAction indexes.

        Returns:
            obs (B, 5, 5) float32, reward (B,), terminated (B,), truncated (B,) and an info dict
            with ``speed`` and ``crashed`` (B,) of the ego.
        """
        actions = np.asarray(actions, dtype=np.int64).reshape(self.batch)
        self.time = self.time + 1 / self.config["policy_frequency"]
        for _ in range(self.frames):
            self.frame(actions)
        obs = self.observe()
        reward = self.reward()
        terminated = self.crashed[:, 0] | (bool(self.config["offroad_terminal"]) & ~self.on_road())
        truncated = self.time >= self.config["duration"]
        return obs, reward, terminated, truncated, {"speed": self.speed[:, 0].copy(),
                                                     "crashed": self.crashed[:, 0].copy()}

    # ------------------------------------------------------------------ outputs
    def on_road(self) -> np.ndarray:
        """(B,) ``ego.on_road``: on its current lane with no margin."""
        x, y = self.x[:, 0], self.y[:, 0]
        lateral = np.abs((x * -0.0) + (y - self.lane[:, 0] * _WIDTH))
        return (lateral <= _WIDTH / 2 + 0) & (x >= -_VLEN) & (x < _LANE_LENGTH + _VLEN)

    def reward_terms(self) -> dict[str, np.ndarray]:
        """(B,) each: ``HighwayEnv._rewards`` of the ego (``info["rewards"]``), in its order."""
        forward_speed = self.speed[:, 0] * np.cos(self.heading[:, 0])
        low, high = self.config["reward_speed_range"]
        scaled_speed = 0 + (forward_speed - low) * (1 - 0) / (high - low)
        return {
            "collision_reward": self.crashed[:, 0].astype(np.float64),
            "right_lane_reward": self.target_lane[:, 0] / max(self.lanes - 1, 1),
            "high_speed_reward": np.clip(scaled_speed, 0, 1),
            "on_road_reward": self.on_road().astype(np.float64),
        }

    def reward(self) -> np.ndarray:
        """(B,) ``HighwayEnv._reward`` of the ego."""
        cfg = self.config
        rewards = self.reward_terms()
        reward: Any = 0
        for name, value in rewards.items():
            reward = reward + cfg.get(name, 0) * value
        if cfg["normalize_reward"]:
            low_r = cfg["collision_reward"]
            high_r = cfg["high_speed_reward"] + cfg["right_lane_reward"]
            reward = 0 + (reward - low_r) * (1 - 0) / (high_r - low_r)
        return np.asarray(reward * rewards["on_road_reward"], dtype=np.float64)

    def observe(self) -> np.ndarray:
        """(B, 5, 5) float32: the default ``KinematicObservation`` of the ego."""
        count = 5
        cos, sin = np.cos(self.heading), np.sin(self.heading)
        vx, vy = self.speed * cos, self.speed * sin
        dx = self.x - self.x[:, :1]
        dy = self.y - self.y[:, :1]
        distance = np.sqrt(dx * dx + dy * dy)
        close = (distance < AbstractEnv.PERCEPTION_DISTANCE) & (self._slots > 0) & \
            (dx > -2 * Vehicle.LENGTH)
        key = np.where(close, np.abs(dx), np.inf)
        order = np.argsort(key, axis=1, kind="stable")[:, :count - 1]
        seen = 1 + order.shape[1]  # fewer rows than count when the road holds few vehicles
        present = np.take_along_axis(close, order, axis=1)
        rows = np.zeros((self.batch, count, 5))
        rows[:, 0] = np.stack([np.ones(self.batch), self.x[:, 0], self.y[:, 0], vx[:, 0], vy[:, 0]], 1)
        for column, values in enumerate((dx, dy, vx - vx[:, :1], vy - vy[:, :1]), start=1):
            rows[:, 1:seen, column] = np.take_along_axis(values, order, axis=1)
        rows[:, 1:seen, 0] = 1
        lane_y = _WIDTH * self.lanes
        ranges = {1: (-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED),
                  2: (-AbstractLane.DEFAULT_WIDTH * self.lanes, lane_y),
                  3: (-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED),
                  4: (-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED)}
        for column, (lo, hi) in ranges.items():
            rows[..., column] = np.clip(-1 + (rows[..., column] - lo) * (1 - -1) / (hi - lo), -1, 1)
        rows[:, 1:seen][~present] = 0.0
        rows[:, seen:] = 0.0  # highway-env pads the missing rows with zeros after normalising
        return rows.astype(np.float32)


class BatchHighwayEnv(gym.Env):
    """One :class:`BatchHighway` environment behind the Gymnasium API, for Stable-Baselines3.

    It behaves as ``gym.make(env_id, config=overrides)`` does for an agent: the same spaces,
    observations, rewards, terminated / truncated flags and ``info["speed"]`` /
    ``info["crashed"]``; ``reset(seed=None)`` continues the previous generator, as highway-env's
    does. (highway-env's reset also draws a throw-away action from a fresh action space for its
    info dict; that draw touches no generator the agent sees and is not reproduced.)

    Args:
        overrides: highway-env config overrides.
        env_id: ``"highway-fast-v0"`` or ``"highway-v0"``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, overrides: dict[str, Any], *, env_id: str = "highway-fast-v0") -> None:
        from gymnasium import spaces
        from gymnasium.utils import seeding

        self.sim = BatchHighway(overrides, 1, env_id=env_id)
        self.observation_space = spaces.Box(shape=(5, 5), low=-np.inf, high=np.inf,
                                            dtype=np.float32)
        self.action_space = spaces.Discrete(len(self.sim.actions))
        self.render_mode = None
        self.np_random = seeding.np_random(None)[0]
        self.sim.reset_row(0, self.np_random)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """``env.reset``: a new episode (from ``seed`` if given, else continuing the generator)."""
        from gymnasium.utils import seeding

        if options:
            raise UnsupportedConfigError("BatchHighwayEnv.reset takes no options")
        if seed is not None:
            self.np_random = seeding.np_random(seed)[0]
        self.sim.reset_row(0, self.np_random)
        return self.sim.observe()[0], self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """``env.step(action)``."""
        obs, reward, terminated, truncated, _ = self.sim.step([int(action)])
        return obs[0], reward[0], bool(terminated[0]), bool(truncated[0]), self._info(action)

    def _info(self, action: Any = None) -> dict[str, Any]:
        return {"speed": self.sim.speed[0, 0], "crashed": bool(self.sim.crashed[0, 0]),
                "action": action}

    def close(self) -> None:
        """Nothing to release."""

    def render(self) -> None:
        """Not supported (use highway-env for rendering)."""
        raise UnsupportedConfigError("BatchHighwayEnv does not render; render a highway-env "
                                     "environment (record.sim.envs.make_env)")
