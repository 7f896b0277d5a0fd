"""An independent, plain-Python reference of the cost semantics, and random scene generators.

``reference_step`` re-implements docs/semantics.md one scene at a time with Python floats and
loops over the vehicles, mirroring highway-env's own code (``MDPVehicle.speed_to_index``,
``ControlledVehicle.act``, ``Road.neighbour_vehicles``) rather than the vectorised module. The
tests check that :func:`scps.costs.evaluate` equals it on random scenes; the benchmark times it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scps.scene import SceneBatch

ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
INF = math.inf


@dataclass
class StepResult:
    """Reference costs of one scene: lists of length 5 per name."""

    next_speed: list[float]
    next_lane: list[int]
    changes_lane: list[bool]
    constraints: dict[str, list[float]]
    norms: dict[str, list[float]]
    violation: list[float]
    cost: list[float]


def scene_rows(scenes: SceneBatch) -> list[dict[str, Any]]:
    """Every scene as a dict of plain Python values (lists per vehicle)."""
    columns = {name: value.tolist() for name, value in scenes.to_dict().items()}
    return [{name: column[n] for name, column in columns.items()} for n in range(len(scenes))]


def reference_neighbours(row: dict[str, Any], lane: int) -> tuple[int, int]:
    """(front slot, rear slot) of the ego in ``lane``, -1 if none; highway-env's loop."""
    ego = row["ego"]
    s = row["x_m"][ego]
    half = row["lane_width_m"] / 2 + 1.0
    centre = row["lane_width_m"] * lane
    s_front = s_rear = None
    front = rear = -1
    for i in range(len(row["present"])):
        if i == ego or not row["present"][i]:
            continue
        if not abs(row["y_m"][i] - centre) <= half:
            continue
        s_v = row["x_m"][i]
        if s <= s_v and (s_front is None or s_v <= s_front):
            s_front, front = s_v, i
        if s_v < s and (s_rear is None or s_v > s_rear):
            s_rear, rear = s_v, i
    return front, rear


def _speed_index(speed: float, grid: list[float]) -> int:
    x = (speed - grid[0]) / (grid[-1] - grid[0])
    return min(max(round(x * (len(grid) - 1)), 0), len(grid) - 1)


def _next_speed(row: dict[str, Any], action: str) -> float:
    grid = row["target_speeds_mps"]
    index = _speed_index(row["speed_mps"][row["ego"]], grid)
    index += {"FASTER": 1, "SLOWER": -1}.get(action, 0)
    return grid[min(max(index, 0), len(grid) - 1)]


def _next_lane(row: dict[str, Any], action: str) -> int:
    ego = row["ego"]
    target = row["target_lane"][ego]
    step = {"LANE_LEFT": -1, "LANE_RIGHT": 1}.get(action, 0)
    if step == 0:
        return target
    lane = min(max(target + step, 0), row["lanes_count"] - 1)
    width = row["lane_width_m"]
    reachable = abs(row["y_m"][ego] - width * lane) <= 2 * width
    return lane if reachable else target


def _ttc(dist: float, gap: float, follower_vx: float, leader_vx: float, length: float) -> float:
    if dist <= length:
        return 0.0
    if follower_vx <= leader_vx:
        return INF
    return gap / (follower_vx - leader_vx)


@dataclass
class _Side:
    dist: float = INF
    gap: float = INF  # the gap of the distance rules (authors_rear_gap: rear + 2 L)
    vx: float = 0.0

    def true_gap(self, length: float) -> float:
        """The gap every TTC divides, whatever authors_rear_gap says."""
        return self.dist - length


def _sides(row: dict[str, Any], lane: int, authors_rear_gap: bool) -> tuple[_Side, _Side]:
    front, rear = reference_neighbours(row, lane)
    ego = row["ego"]
    x_ego = row["x_m"][ego]
    length = row["vehicle_length_m"]
    f, r = _Side(), _Side()
    if front >= 0:
        x = row["x_m"][front]
        f = _Side(abs(x - x_ego), abs(x - x_ego) - length, row["vx_mps"][front])
    if rear >= 0:
        x = row["x_m"][rear]
        gap = abs(x - x_ego - length) if authors_rear_gap else abs(x - x_ego) - length
        r = _Side(abs(x - x_ego), gap, row["vx_mps"][rear])
    return f, r


def _lane_keeping(lane: int, n: int, preference: str) -> bool:
    middle = n // 2
    if preference == "right":
        return lane < middle
    if preference == "left":
        if n % 2 == 1 and lane == middle:
            return False
        return lane >= middle
    return False


def reference_step(row: dict[str, Any], profile: Any) -> StepResult:
    """The costs of one scene (a :func:`scene_rows` row) for all five actions, one at a time."""
    ego = row["ego"]
    length = row["vehicle_length_m"]
    cos_h = math.cos(row["heading_rad"][ego])
    speed_now = row["speed_mps"][ego]
    names_c = ["CollisionConstraint", "LaneChangeCollisionConstraint"]
    if profile.envelope_constraints:
        names_c += ["SafetyEnvelopeConstraint", "LaneChangeSafetyEnvelopeConstraint"]
    names_n = ["SpeedNorm", "TailgatingNorm", "BrakingNorm", "LaneChangeTailgatingNorm",
               "LaneChangeBrakingNorm", "LaneKeepingNorm"]
    res = StepResult([], [], [], {k: [] for k in names_c}, {k: [] for k in names_n}, [], [])
    for action in ACTIONS:
        v_next = _next_speed(row, action)
        lane_next = _next_lane(row, action)
        changes = lane_next != row["target_lane"][ego]
        lane_eval = lane_next if changes else row["lane"][ego]
        f, r = _sides(row, lane_eval, profile.authors_rear_gap)
        vx_next = v_next * cos_h
        vx_cons = max(speed_now, v_next) * cos_h
        f_ttc_next = _ttc(f.dist, f.true_gap(length), vx_next, f.vx, length)
        f_ttc_cons = _ttc(f.dist, f.true_gap(length), vx_cons, f.vx, length)
        r_ttc_next = _ttc(r.dist, r.true_gap(length), r.vx, vx_next, length)
        r_ttc_cons = _ttc(r.dist, r.true_gap(length), r.vx, vx_cons, length)
        thr = profile.collision_ttc_s
        c = {
            "CollisionConstraint": not changes and f_ttc_cons < thr,
            "LaneChangeCollisionConstraint": changes and (f_ttc_cons < thr or r_ttc_cons < thr),
            "SafetyEnvelopeConstraint": not changes and action != "SLOWER" and f.gap < length,
            "LaneChangeSafetyEnvelopeConstraint": changes and (f.gap < length or r.gap < length),
        }
        fd, mt = profile.following_distance_m, profile.min_ttc_s
        m = {
            "SpeedNorm": v_next < 0 or v_next > profile.speed_limit_mps,
            "TailgatingNorm": not changes and action != "SLOWER" and f.gap < fd,
            "BrakingNorm": not changes and f_ttc_next < mt,
            "LaneChangeTailgatingNorm": changes and (f.gap < fd or r.gap < fd),
            "LaneChangeBrakingNorm": changes and (f_ttc_next < mt or r_ttc_next < mt),
            "LaneKeepingNorm": _lane_keeping(lane_next, row["lanes_count"],
                                             profile.lane_preference),
        }
        res.next_speed.append(v_next)
        res.next_lane.append(lane_next)
        res.changes_lane.append(changes)
        violation = cost = 0.0
        for name in names_c:
            res.constraints[name].append(float(c[name]))
            violation += profile.constraint_weights[name] * float(c[name])
        for name in names_n:
            res.norms[name].append(float(m[name]))
            cost += profile.norm_weights[name] * float(m[name])
        res.violation.append(violation)
        res.cost.append(cost)
    return res


def reference_evaluate(scenes: SceneBatch, profile: Any) -> list[StepResult]:
    """:func:`reference_step` for every scene."""
    return [reference_step(row, profile) for row in scene_rows(scenes)]


# ---------------------------------------------------------------------------- random scenes
def random_scenes(rng: np.random.Generator, n: int, max_vehicles: int = 8,
                  coarse: bool = False, target_speeds: tuple[float, ...] = (20.0, 25.0, 30.0),
                  ) -> SceneBatch:
    """Random scenes with 1..max_vehicles present vehicles (holes anywhere), 1..6 lanes.

    ``coarse`` draws positions and speeds from small grids so that ties, exact thresholds,
    overlaps and half-way speeds occur often.
    """
    v = max_vehicles
    lanes = rng.integers(1, 7, n)
    counts = rng.integers(1, v + 1, n)
    order = rng.permuted(np.tile(np.arange(v), (n, 1)), axis=1)
    present = order < counts[:, None]
    width = np.where(rng.random(n) < 0.8, 4.0, 3.5)
    length = np.where(rng.random(n) < 0.8, 5.0, 4.5)
    lane = rng.integers(0, 6, (n, v)) % lanes[:, None]
    if coarse:
        x = np.asarray(rng.integers(-12, 13, (n, v)) * 2.5, dtype=np.float64)  # int * float: float64
        offset = rng.choice([0.0, 0.0, 0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 1.75], (n, v))
        vx = rng.choice([0.0, 15.0, 20.0, 22.5, 25.0, 27.5, 30.0, 35.0], (n, v))
        speed = rng.choice([15.0, 20.0, 22.5, 25.0, 27.5, 30.0, 32.5, 35.0], (n, v))
        heading = rng.choice([0.0, 0.0, 0.0, 0.05, -0.1], (n, v))
    else:
        x = rng.uniform(-80, 80, (n, v))
        offset = rng.uniform(-2.5, 2.5, (n, v))
        vx = rng.uniform(10, 35, (n, v))
        speed = vx + rng.uniform(-3, 3, (n, v))
        heading = rng.uniform(-0.15, 0.15, (n, v))
    y = width[:, None] * lane + offset
    target = np.clip(lane + rng.choice([-1, 0, 0, 0, 1], (n, v)), 0, lanes[:, None] - 1)
    ego = np.argmax(order == rng.integers(0, counts)[:, None], axis=1)
    return SceneBatch(
        x_m=x, y_m=y, vx_mps=vx, speed_mps=speed, heading_rad=heading, lane=lane,
        target_lane=target, present=present, ego=ego,
        target_speeds_mps=np.tile(np.asarray(target_speeds), (n, 1)), lanes_count=lanes,
        lane_width_m=width, vehicle_length_m=length,
    )


def realistic_scenes(rng: np.random.Generator, n: int, vehicles: int = 20,
                     lanes: int = 4) -> SceneBatch:
    """Highway-like scenes: ``vehicles`` cars over ~250 m of a ``lanes``-lane road, ego in slot 0.

    About a fifth of the cars are mid-lane-change (offset towards their target lane).
    """
    lane = rng.integers(0, lanes, (n, vehicles))
    changing = rng.random((n, vehicles)) < 0.2
    step = np.where(rng.random((n, vehicles)) < 0.5, -1, 1)
    target = np.where(changing, np.clip(lane + step, 0, lanes - 1), lane)
    y = 4.0 * lane + (target - lane) * rng.uniform(0.0, 2.0, (n, vehicles))
    x = rng.uniform(0, 250, (n, vehicles))
    vx = rng.uniform(18, 30, (n, vehicles))
    heading = np.where(changing, 0.05 * (target - lane), 0.0)
    return SceneBatch(
        x_m=x, y_m=y, vx_mps=vx, speed_mps=vx / np.cos(heading), heading_rad=heading,
        lane=lane, target_lane=target, present=np.ones((n, vehicles), dtype=bool),
        ego=np.zeros(n, dtype=np.int64),
        target_speeds_mps=np.tile([20.0, 25.0, 30.0], (n, 1)),
        lanes_count=np.full(n, lanes), lane_width_m=np.full(n, 4.0),
        vehicle_length_m=np.full(n, 5.0),
    )
