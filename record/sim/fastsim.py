"""Bit-exact speed-ups of highway-env's hottest simulation routines, installed by monkeypatching.

Most of a highway-env step is spent in ``Road.neighbour_vehicles``, which IDM/MOBIL calls several
times per vehicle and simulation frame and which projects every other vehicle on a lane one at a
time; then in ``RoadNetwork.get_closest_lane_index`` (after every vehicle update), in the
all-pairs collision loop of ``Road.step`` and in ``np.clip``'s Python wrapper on scalars.
:func:`install` replaces these by versions that give the same results with less overhead (nothing
is patched on import: the ``scps record`` and ``scps train`` commands install them for their run,
library callers opt in with ``with patched(): ...``, which restores the previous state after):

* ``Road.act`` / ``Road.neighbour_vehicles``: while the vehicles decide (a ``Road.act`` in which
  every vehicle's ``act`` is one of highway-env's, which move nothing) the objects' positions are
  stacked once, each lane's on-lane objects are projected once with numpy and sorted, and every
  query is a bisection. Outside ``Road.act`` the same is done for the single query.
* ``RoadNetwork.get_closest_lane_index``: the lane distances are computed for all lanes at once.
* ``Road.step``: ``RoadObject.handle_collisions`` returns at once unless one of the two objects
  checks collisions, so only such pairs are visited (in the original order).
* ``ControlledVehicle.steering_control``, ``IDMVehicle.act`` and ``IDMVehicle.acceleration``: the
  same operations with the clip ufunc called directly on float scalars (which is what
  ``np.clip`` ends up calling, through several Python layers).

Exactness. ``StraightLane.local_coordinates`` projects with ``np.dot``, whose BLAS kernel may
fuse multiply-adds, so a re-implementation is not bit-identical for an arbitrary lane. The fast
paths are therefore only taken on :class:`StraightLane` lanes whose unit vectors have components
in {-1, 0, 1} (all lanes of ``RoadNetwork.straight_road_network`` with angle 0, hence of
highway-v0 / highway-fast-v0): there each projection is one exact product plus a signed zero,
equal to ``np.dot``'s result up to the sign of a zero, and the patched code only uses those
coordinates in comparisons, absolute values and sums or differences whose result does not depend
on that sign. All other arithmetic is the original elementwise float64 operations in the
original order, and ties are broken as in the original loops. Lane geometry is assumed not to be
mutated in place once a lane is in a network. Anything else falls back to the original method.
"""

from __future__ import annotations

import weakref
from bisect import bisect_left, bisect_right
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle, LinearVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

try:  # the ufunc behind np.clip (numpy >= 2; numpy 1.x keeps it in numpy.core)
    from numpy._core import umath as _umath
except ImportError:  # pragma: no cover
    from numpy.core import umath as _umath  # type: ignore[no-redef]
_clip_ufunc: Any = getattr(_umath, "clip")  # noqa: B009  (not in numpy's type stubs)

_ORIGINALS: dict[tuple[type, str], Callable[..., Any]] = {}

_STATIC_ACTS: tuple[Callable[..., Any], ...] = (
    Vehicle.act,
    ControlledVehicle.act,
    MDPVehicle.act,
    IDMVehicle.act,
    LinearVehicle.act,
)
"""``act`` implementations that move no object (highway-env's vehicles'; the patched one is added)."""


def _original(cls: type, name: str) -> Callable[..., Any]:
    """The unpatched ``cls.name``."""
    return _ORIGINALS[(cls, name)]


def _clip(x: Any, low: Any, high: Any) -> Any:
    """``np.clip`` for a scalar: the clip ufunc directly for floats (what ``np.clip`` calls)."""
    if type(x) is float or type(x) is np.float64:
        return _clip_ufunc(x, low, high)
    return np.clip(x, low, high)


def _axis_aligned(lane: Any) -> bool:
    """Whether ``lane`` is a StraightLane whose projections are exact single products.

    Args:
        lane: a lane of the road network.

    Returns:
        True for a :class:`StraightLane` (not a subclass) whose direction and lateral direction
        components are all -1, 0 or 1.
    """
    if type(lane) is not StraightLane:
        return False
    d0, d1 = lane.direction
    n0, n1 = lane.direction_lateral
    return all(x in (0.0, 1.0, -1.0) for x in (d0, d1, n0, n1))


class _Frame:
    """The road's objects at one instant and their coordinates on lanes (computed on demand).

    Args:
        road: the road.
    """

    def __init__(self, road: Road) -> None:
        self.road = road
        self.objects = [o for o in road.vehicles + road.objects if not isinstance(o, Landmark)]
        self.rows = {id(o): i for i, o in enumerate(self.objects)}
        self.unique = len(self.rows) == len(self.objects)
        self.positions = np.array([o.position for o in self.objects], dtype=np.float64).reshape(-1, 2)
        self._lanes: dict[int, tuple[Any, list[float], list[int]]] = {}

    def on_lane(self, lane: StraightLane) -> tuple[list[float], list[int]]:
        """Objects on ``lane`` (``AbstractLane.on_lane`` with a 1 m margin), by longitudinal coordinate.

        Args:
            lane: an axis-aligned straight lane.

        Returns:
            The ascending longitudinal coordinates and the matching object rows (ascending rows
            among equal coordinates).
        """
        found = self._lanes.get(id(lane))
        if found is None or found[0] is not lane:
            delta = self.positions - lane.start
            d0, d1 = lane.direction
            n0, n1 = lane.direction_lateral
            s = delta[:, 0] * d0 + delta[:, 1] * d1
            lateral = delta[:, 0] * n0 + delta[:, 1] * n1
            margin = lane.VEHICLE_LENGTH  # StraightLane.width_at is the constant width
            on = (np.abs(lateral) <= lane.width / 2 + 1) & (-margin <= s) & (s < lane.length + margin)
            rows = np.flatnonzero(on)
            order = np.argsort(s[rows], kind="stable")
            found = (lane, s[rows][order].tolist(), rows[order].tolist())
            self._lanes[id(lane)] = found
        return found[1], found[2]


_frame: _Frame | None = None
"""The frame of the ``Road.act`` in progress, if any."""


def _neighbour_vehicles(road: Road, vehicle: Any, lane_index: LaneIndex | None = None) -> tuple[Any, Any]:
    """``Road.neighbour_vehicles`` by bisection in the lane's sorted coordinates.

    Args:
        road: the road.
        vehicle: the vehicle whose neighbours are searched.
        lane_index: the lane to search (default: the vehicle's lane).

    Returns:
        (front vehicle or None, rear vehicle or None), exactly as the original method: the
        nearest object with coordinate >= the vehicle's (the last one listed among ties) and the
        nearest one with a smaller coordinate (the first one listed among ties).
    """
    index = lane_index or vehicle.lane_index
    if not index:
        return None, None
    lane = road.network.get_lane(index)
    connected = road.neighbour_vehicles_connected_lanes and (
        index[1] in road.network.graph or any(index[0] in to for to in road.network.graph.values())
    )
    if connected or not _axis_aligned(lane):
        return _original(Road, "neighbour_vehicles")(road, vehicle, index)
    frame = _frame if _frame is not None and _frame.road is road else _Frame(road)
    if not frame.unique:  # an object listed twice: keep the original's skip-by-identity semantics
        return _original(Road, "neighbour_vehicles")(road, vehicle, index)
    s = lane.local_coordinates(vehicle.position)[0]
    if s != s:  # NaN: no comparison holds
        return None, None
    keys, rows = frame.on_lane(lane)
    own = frame.rows.get(id(vehicle), -1)
    split = bisect_left(keys, s)  # keys[split:] >= s > keys[:split]
    front = rear = None
    i = split
    while i < len(keys) and rows[i] == own:
        i += 1
    if i < len(keys):
        last = bisect_right(keys, keys[i], i) - 1
        front = frame.objects[rows[last] if rows[last] != own else rows[last - 1]]
    i = split - 1
    while i >= 0 and rows[i] == own:
        i -= 1
    if i >= 0:
        first = bisect_left(keys, keys[i], 0, i)
        rear = frame.objects[rows[first] if rows[first] != own else rows[first + 1]]
    return front, rear


def _road_act(road: Road) -> None:
    """``Road.act`` sharing one :class:`_Frame` among the vehicles' ``neighbour_vehicles`` calls.

    Args:
        road: the road whose vehicles decide their actions.
    """
    global _frame
    if _frame is not None or not all(type(v).act in _STATIC_ACTS for v in road.vehicles):
        _original(Road, "act")(road)
        return
    _frame = _Frame(road)
    try:
        _original(Road, "act")(road)
    finally:
        _frame = None


def _road_step(road: Road, dt: float) -> None:
    """``Road.step`` visiting only the object pairs whose collisions are checked.

    Args:
        road: the road.
        dt: the timestep [s].
    """
    if any(
        type(o).handle_collisions is not RoadObject.handle_collisions for o in road.vehicles + road.objects
    ):
        _original(Road, "step")(road, dt)
        return
    for vehicle in road.vehicles:
        vehicle.step(dt)
    for i, vehicle in enumerate(road.vehicles):
        others = road.vehicles[i + 1 :] + road.objects
        if not vehicle.check_collisions:  # handle_collisions returns at once for the others
            others = [o for o in others if o.check_collisions]
        for other in others:
            vehicle.handle_collisions(other, dt)


_lane_tables: weakref.WeakKeyDictionary[RoadNetwork, tuple[list[Any], list[LaneIndex], np.ndarray]]
_lane_tables = weakref.WeakKeyDictionary()


def _lane_table(network: RoadNetwork) -> tuple[list[LaneIndex], np.ndarray] | None:
    """The network's lane indexes and an (8, n_lanes) geometry table, None unless all axis-aligned.

    Args:
        network: the road network.

    Returns:
        The lane indexes in graph order and rows start x, start y, direction x, direction y,
        lateral x, lateral y, length, heading; None if a lane is not an axis-aligned StraightLane.
    """
    lanes = [lane for to_dict in network.graph.values() for ls in to_dict.values() for lane in ls]
    cached = _lane_tables.get(network)
    if cached is not None and cached[0] == lanes:  # lanes compare by identity
        return cached[1], cached[2]
    if not lanes or not all(map(_axis_aligned, lanes)):
        return None
    indexes = [
        (f, t, i) for f, to_dict in network.graph.items() for t, ls in to_dict.items() for i in range(len(ls))
    ]
    table = np.array(
        [[*ln.start, *ln.direction, *ln.direction_lateral, ln.length, ln.heading] for ln in lanes],
        dtype=np.float64,
    ).T.copy()
    _lane_tables[network] = (lanes, indexes, table)
    return indexes, table


def _get_closest_lane_index(
    network: RoadNetwork, position: np.ndarray, heading: float | None = None
) -> LaneIndex:
    """``RoadNetwork.get_closest_lane_index`` with all ``distance_with_heading`` at once.

    Args:
        network: the road network.
        position: a world position [m].
        heading: a heading angle [rad], or None to ignore headings.

    Returns:
        The index of the closest lane (the first one among equally close lanes).
    """
    found = _lane_table(network)
    if found is None:
        return _original(RoadNetwork, "get_closest_lane_index")(network, position, heading)
    indexes, (x0, y0, dx, dy, lx, ly, length, lane_heading) = found
    delta_x, delta_y = position[0] - x0, position[1] - y0
    s = delta_x * dx + delta_y * dy
    r = delta_x * lx + delta_y * ly
    distances = np.abs(r) + np.maximum(s - length, 0) + np.maximum(0 - s, 0)
    if heading is not None:
        distances = distances + 1.0 * np.abs(utils.wrap_to_pi(heading - lane_heading))
    return indexes[int(np.argmin(distances))]


def _steering_control(self: ControlledVehicle, target_lane_index: LaneIndex) -> float:
    """``ControlledVehicle.steering_control`` (same operations, faster scalar clips)."""
    target_lane = self.road.network.get_lane(target_lane_index)
    lane_coords = target_lane.local_coordinates(self.position)
    lane_future_heading = target_lane.heading_at(lane_coords[0] + self.speed * self.TAU_PURSUIT)
    lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
    heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
    heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
    slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    return float(_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


def _idm_acceleration(
    self: IDMVehicle, ego_vehicle: Any, front_vehicle: Any = None, rear_vehicle: Any = None
) -> Any:
    """``IDMVehicle.acceleration`` (same operations, faster scalar clip)."""
    if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
        return 0
    target_speed = getattr(ego_vehicle, "target_speed", 0)
    if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
        target_speed = _clip(target_speed, 0, ego_vehicle.lane.speed_limit)
    ratio = max(ego_vehicle.speed, 0) / abs(utils.not_zero(target_speed))
    acceleration = self.COMFORT_ACC_MAX * (1 - np.power(ratio, self.DELTA))
    if front_vehicle:
        gap = ego_vehicle.lane_distance_to(front_vehicle)
        acceleration -= self.COMFORT_ACC_MAX * np.power(
            self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(gap), 2
        )
    return acceleration


def _idm_act(self: IDMVehicle, action: dict | str | None = None) -> None:
    """``IDMVehicle.act`` (same calls and operations, faster scalar clips)."""
    if self.crashed:
        return
    command: dict[str, Any] = {}
    self.follow_road()
    if self.enable_lane_change:
        self.change_lane_policy()
    steering = self.steering_control(self.target_lane_index)
    command["steering"] = _clip(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
    front, rear = self.road.neighbour_vehicles(self, self.lane_index)
    acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
    if self.lane_index != self.target_lane_index:  # changing lane: also mind the target lane
        front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
        target = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        acceleration = min(acceleration, target)
    command["acceleration"] = _clip(acceleration, -self.ACC_MAX, self.ACC_MAX)
    Vehicle.act(self, command)


_PATCHES: dict[tuple[type, str], Callable[..., Any]] = {
    (Road, "neighbour_vehicles"): _neighbour_vehicles,
    (Road, "act"): _road_act,
    (Road, "step"): _road_step,
    (RoadNetwork, "get_closest_lane_index"): _get_closest_lane_index,
    (ControlledVehicle, "steering_control"): _steering_control,
    (IDMVehicle, "act"): _idm_act,
    (IDMVehicle, "acceleration"): _idm_acceleration,
}
_STATIC_ACTS += (_idm_act,)


def install() -> None:
    """Monkeypatch highway-env with the fast, bit-exact implementations (idempotent)."""
    for (cls, name), func in _PATCHES.items():
        if (cls, name) not in _ORIGINALS:
            _ORIGINALS[(cls, name)] = cls.__dict__[name]
            setattr(cls, name, func)


def uninstall() -> None:
    """Restore the original highway-env implementations (no-op when not installed)."""
    for (cls, name), func in _ORIGINALS.items():
        setattr(cls, name, func)
    _ORIGINALS.clear()


def installed() -> bool:
    """Whether the fast implementations are currently installed."""
    return bool(_ORIGINALS)


def highway_env_own() -> bool:
    """Whether every method :func:`install` replaces is highway-env's own right now (False while
    installed, or while anything else has replaced one of them)."""
    return all(getattr(cls.__dict__[name], "__module__", "").startswith("highway_env.")
               for cls, name in _PATCHES)


@contextmanager
def patched(enabled: bool = True) -> Iterator[None]:
    """Run a block with the fast implementations installed (or, ``enabled=False``, removed).

    The state before the block is restored when it ends, however it ends. The patches replace
    methods of highway-env's classes, so inside the block they apply to the whole process.

    Args:
        enabled: install (True) or remove (False) the patches for the block.
    """
    before = installed()
    (install if enabled else uninstall)()
    try:
        yield
    finally:
        (install if before else uninstall)()
