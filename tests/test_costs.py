"""Constraints and norms on hand-built scenes, and against the plain-Python reference.

Hand-built scenes: the ego is slot 0 at x = 0 with heading 0 unless stated; every expected row is
written per action in the order [LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER]. Lane i's centre
is at y = 4 i; L = 5 m.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from costs_reference import (
    random_scenes,
    reference_evaluate,
    reference_neighbours,
    scene_rows,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scps import costs
from scps.costs import (
    ACTION_NAMES,
    CONSTRAINT_NAMES,
    FASTER,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    NORM_NAMES,
    SLOWER,
    evaluate,
    front_gap_m,
    front_ttc_s,
    lane_neighbours,
    predicted_next_lane,
    predicted_next_speed,
    speed_index,
)
from scps.profiles import Profile, load_profile
from scps.scene import SceneBatch, make_scene, stack_scenes

CAUTIOUS = load_profile("cautious")
EFFICIENT = load_profile("efficient")
ZERO = [0, 0, 0, 0, 0]


def scene(*others: tuple[float, float, float], ego_speed: float = 25.0, ego_y: float = 4.0,
          ego_lane: int | None = None, ego_target: int | None = None, ego_heading: float = 0.0,
          lanes: int = 4, **kwargs: Any) -> SceneBatch:
    """The ego (slot 0, x = 0) plus vehicles given as (x_m, y_m, vx_mps)."""
    xs = [0.0] + [o[0] for o in others]
    ys = [ego_y] + [o[1] for o in others]
    vxs = [ego_speed * math.cos(ego_heading)] + [o[2] for o in others]
    lane = [round(y / 4.0) for y in ys]
    lane = [min(max(i, 0), lanes - 1) for i in lane]
    if ego_lane is not None:
        lane[0] = ego_lane
    target = list(lane)
    if ego_target is not None:
        target[0] = ego_target
    speeds = [ego_speed] + [o[2] for o in others]
    headings = [ego_heading] + [0.0] * len(others)
    return make_scene(xs, ys, vxs, speed_mps=speeds, heading_rad=headings, lane=lane,
                      target_lane=target, lanes_count=lanes, **kwargs)


def row(values: np.ndarray) -> list[float]:
    """First scene's (5,) costs as a plain list."""
    return values[0].tolist()


def profile(base: Profile = CAUTIOUS, **changes: Any) -> Profile:
    return dataclasses.replace(base, **changes)


# ---------------------------------------------------------------------------- prediction
def test_action_constants() -> None:
    assert (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) == (0, 1, 2, 3, 4)
    assert ACTION_NAMES == ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
    assert len(CONSTRAINT_NAMES) == 4 and len(NORM_NAMES) == 6


@pytest.mark.parametrize(("speed", "expected"), [
    (22.5, [20, 20, 20, 25, 20]),  # x * 2 = 0.5 -> index 0 (half-to-even)
    (27.5, [30, 30, 30, 30, 25]),  # 1.5 -> index 2 (half-to-even)
    (22.51, [25, 25, 25, 30, 20]),
    (25.0, [25, 25, 25, 30, 20]),
    (12.0, [20, 20, 20, 25, 20]),  # below the grid: clipped to index 0
    (40.0, [30, 30, 30, 30, 25]),  # above the grid: clipped to index 2
])
def test_next_speed_rounding(speed: float, expected: list[float]) -> None:
    assert row(predicted_next_speed(scene(ego_speed=speed))) == expected


def test_next_speed_five_speed_grid_and_index() -> None:
    grid = (10.0, 15.0, 20.0, 25.0, 30.0)
    assert row(predicted_next_speed(scene(ego_speed=17.5, target_speeds_mps=grid))) == \
        [20, 20, 20, 25, 15]  # x * 4 = 1.5 -> 2
    speeds = np.array([22.5, 27.5, 17.5])
    grid3 = np.tile([20.0, 25.0, 30.0], (3, 1))
    assert speed_index(speeds, grid3).tolist() == [0, 2, 0]


@pytest.mark.parametrize(("lanes", "ego_y", "target", "next_lane"), [
    (4, 0.0, 0, [0, 0, 1, 0, 0]),   # leftmost lane: LANE_LEFT is a no-op
    (4, 12.0, 3, [2, 3, 3, 3, 3]),  # rightmost lane: LANE_RIGHT is a no-op
    (1, 0.0, 0, [0, 0, 0, 0, 0]),   # one lane: both are no-ops
    (4, 6.0, 2, [1, 2, 3, 2, 2]),   # ego mid-lane-change from 1 to 2: relative to the target
])
def test_next_lane(lanes: int, ego_y: float, target: int, next_lane: list[int]) -> None:
    scenes = scene(ego_y=ego_y, ego_lane=round(ego_y / 4) if lanes > 1 else 0, ego_target=target,
                   lanes=lanes)
    assert row(predicted_next_lane(scenes)) == next_lane
    changes = [lane != target for lane in next_lane]
    assert evaluate(scenes, CAUTIOUS).changes_lane[0].tolist() == changes


def test_next_lane_unreachable_is_no_op() -> None:
    # target lane 2 but the ego still at y = -0.5: lane 3 (y = 12) is 12.5 m > 2 lane widths away
    scenes = scene(ego_y=-0.5, ego_lane=0, ego_target=2)
    assert row(predicted_next_lane(scenes)) == [1, 2, 2, 2, 2]


# ---------------------------------------------------------------------------- neighbours
def test_neighbours_in_two_lanes_when_mid_lane_change() -> None:
    # slot 1 at y = 6 is 2 m from lanes 1 and 2 (within 4 / 2 + 1 = 3 m of both)
    scenes = scene((10.0, 6.0, 20.0), (-10.0, 8.0, 20.0), (30.0, 3.0, 20.0), (40.0, 3.01, 20.0))
    assert [int(i) for i in lane_neighbours(scenes, [1]).front_index] == [1]
    assert lane_neighbours(scenes, [2]).front_index.tolist() == [1]
    assert lane_neighbours(scenes, [2]).rear_index.tolist() == [2]
    # y = 3.0 is on lanes 0 and 1; y = 3.01 only on lane 1
    assert lane_neighbours(scenes, [0]).front_index.tolist() == [3]
    assert lane_neighbours(scenes, [0]).rear_index.tolist() == [-1]
    assert lane_neighbours(scenes, [3]).front_index.tolist() == [-1]


def test_neighbour_at_the_ego_x_is_in_front_and_ties_follow_highway_env() -> None:
    scenes = scene((0.0, 4.0, 20.0), (0.0, 4.0, 21.0), (-3.0, 4.0, 20.0), (-3.0, 4.0, 22.0))
    near = lane_neighbours(scenes)
    assert near.front_index.tolist() == [2]  # same x: the last slot wins (s_v <= s_front)
    assert near.rear_index.tolist() == [3]   # same x: the first slot wins (s_v > s_rear)
    assert near.front_distance_m.tolist() == [0.0]
    assert near.rear_distance_m.tolist() == [3.0]


def test_no_neighbour_gives_infinite_gap_and_ttc() -> None:
    scenes = scene((50.0, 12.0, 0.0))  # only a car in another lane
    assert front_gap_m(scenes).tolist() == [math.inf]
    assert front_ttc_s(scenes).tolist() == [math.inf]
    result = evaluate(scenes, profile(envelope_constraints=True))
    assert all(row(v) == ZERO for v in result.constraints.values())
    for name in ("TailgatingNorm", "BrakingNorm", "LaneChangeTailgatingNorm",
                 "LaneChangeBrakingNorm"):
        assert row(result.norms[name]) == ZERO


def test_front_ttc_and_gap_use_current_speed_and_current_lane() -> None:
    # current speed 27 -> predicted 25 for IDLE, but front_ttc uses 27: gap 10 / (27 - 22) = 2 s
    scenes = scene((15.0, 4.0, 22.0), (8.0, 8.0, 0.0), ego_speed=27.0)
    assert front_gap_m(scenes).tolist() == [10.0]
    assert front_ttc_s(scenes).tolist() == [2.0]
    heading = math.pi / 3  # longitudinal velocity 27 * cos = 13.5 < 22: never closing
    assert front_ttc_s(scene((15.0, 4.0, 22.0), ego_speed=27.0, ego_heading=heading)).tolist() \
        == [math.inf]


def test_overlap_gives_zero_ttc() -> None:
    scenes = scene((4.0, 4.0, 40.0))  # 4 m ahead <= L, and faster than the ego
    assert front_ttc_s(scenes).tolist() == [0.0]
    assert front_gap_m(scenes).tolist() == [-1.0]
    assert row(evaluate(scenes, CAUTIOUS).constraints["CollisionConstraint"]) == [0, 1, 0, 1, 1]


# ---------------------------------------------------------------------------- constraints
def test_collision_constraint_threshold_and_conservative_speed() -> None:
    # gap 15, front 10 m/s; conservative speed: 25 except FASTER (30): TTC 1.0 (not < 1), 0.75
    result = evaluate(scene((20.0, 4.0, 10.0)), CAUTIOUS)
    assert row(result.constraints["CollisionConstraint"]) == [0, 0, 0, 1, 0]
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == ZERO
    assert set(result.constraints) == {"CollisionConstraint", "LaneChangeCollisionConstraint"}


def test_collision_constraint_includes_slower() -> None:
    # front 5 m/s, gap 15: closing >= 20 for every speed kept (SLOWER keeps 25 conservatively)
    result = evaluate(scene((20.0, 4.0, 5.0)), CAUTIOUS)
    assert row(result.constraints["CollisionConstraint"]) == [0, 1, 0, 1, 1]
    # current 27 m/s (index 1): SLOWER predicts 20 m/s (TTC 15 / 9 = 1.7 s) but the conservative
    # speed max(27, 20) = 27 closes at 16 m/s: 0.94 s < 1
    result = evaluate(scene((20.0, 4.0, 11.0), ego_speed=27.0), CAUTIOUS)
    assert row(result.next_speed_mps) == [25, 25, 25, 30, 20]
    assert row(result.constraints["CollisionConstraint"]) == [0, 1, 0, 1, 1]


def test_lane_change_collision_front_and_rear() -> None:
    others = (
        (-8.0, 8.0, 30.0),  # lane 2 rear: gap 3, closing 5 -> 0.6 s
        (6.0, 0.0, 25.0),   # lane 0 front: gap 1, not closing -> inf
    )
    result = evaluate(scene(*others), profile(envelope_constraints=True))
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == [0, 0, 1, 0, 0]
    assert row(result.constraints["CollisionConstraint"]) == ZERO
    assert row(result.constraints["LaneChangeSafetyEnvelopeConstraint"]) == [1, 0, 1, 0, 0]
    assert row(result.constraints["SafetyEnvelopeConstraint"]) == ZERO
    assert row(result.norms["LaneChangeTailgatingNorm"]) == [1, 0, 1, 0, 0]
    assert row(result.norms["LaneChangeBrakingNorm"]) == [0, 0, 1, 0, 0]
    assert row(result.violation) == [1, 0, 2, 0, 0]


def test_lane_change_into_an_overlapping_car() -> None:
    # lane 2: a slower car alongside (3 m ahead) -> TTC 0; lane 0: a slower car 4 m behind
    result = evaluate(scene((3.0, 8.0, 10.0), (-4.0, 0.0, 10.0)), CAUTIOUS)
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == [1, 0, 1, 0, 0]


def test_envelope_constraints_are_optional() -> None:
    scenes = scene((8.0, 4.0, 30.0))  # gap 3 < L, front faster (no TTC problem)
    assert "SafetyEnvelopeConstraint" not in evaluate(scenes, CAUTIOUS).constraints
    result = evaluate(scenes, profile(envelope_constraints=True))
    assert list(result.constraints) == list(CONSTRAINT_NAMES)
    assert row(result.constraints["SafetyEnvelopeConstraint"]) == [0, 1, 0, 1, 0]
    assert row(result.constraints["CollisionConstraint"]) == ZERO
    assert row(result.violation) == [0, 1, 0, 1, 0]


def test_envelope_constraint_leaves_slower_permissible() -> None:
    # a leader 8 m ahead in the ego's lane (gap 8 - L = 3 m, within one car length L = 5 m), as
    # fast as the ego (no TTC problem); lanes 0 and 2 empty. The authors' envelope flags IDLE and
    # FASTER only: SLOWER and both lane changes keep zero violation, so the filter keeps SLOWER.
    result = evaluate(scene((8.0, 4.0, 25.0)), profile(envelope_constraints=True))
    assert row(result.constraints["SafetyEnvelopeConstraint"]) == [0, 1, 0, 1, 0]
    assert row(result.constraints["LaneChangeSafetyEnvelopeConstraint"]) == ZERO
    assert [v == 0 for v in row(result.violation)] == [True, False, True, False, True]


# ---------------------------------------------------------------------------- norms
@pytest.mark.parametrize(("base", "speed", "expected"), [
    (CAUTIOUS, 25.0, [0, 0, 0, 1, 0]),   # FASTER -> 30 > 25
    (EFFICIENT, 25.0, ZERO),
    (CAUTIOUS, 30.0, [1, 1, 1, 1, 0]),   # only SLOWER brings 30 down to 25
    (EFFICIENT, 30.0, ZERO),
])
def test_speed_norm(base: Profile, speed: float, expected: list[int]) -> None:
    assert row(evaluate(scene(ego_speed=speed), base).norms["SpeedNorm"]) == expected


def test_speed_norm_below_zero() -> None:
    scenes = scene(ego_speed=-5.0, target_speeds_mps=(-5.0, 0.0, 5.0))
    assert row(evaluate(scenes, CAUTIOUS).norms["SpeedNorm"]) == [1, 1, 1, 0, 1]


@pytest.mark.parametrize(("base", "gap", "expected"), [
    (CAUTIOUS, 12.0, [0, 1, 0, 1, 0]),   # 12 < 15; SLOWER never, lane changes never
    (CAUTIOUS, 15.0, ZERO),              # exactly the following distance: compliant
    (EFFICIENT, 12.0, ZERO),
    (EFFICIENT, 9.5, [0, 1, 0, 1, 0]),
])
def test_tailgating_norm(base: Profile, gap: float, expected: list[int]) -> None:
    result = evaluate(scene((gap + 5.0, 4.0, 25.0)), base)
    assert row(result.norms["TailgatingNorm"]) == expected
    assert row(result.norms["LaneChangeTailgatingNorm"]) == ZERO


@pytest.mark.parametrize(("base", "expected"), [
    (CAUTIOUS, [0, 0, 0, 1, 0]),    # predicted 25: 15 / 5 = 3.0 (not < 3); FASTER 30: 1.5
    (EFFICIENT, [0, 0, 0, 1, 0]),   # 1.5 < 2
])
def test_braking_norm_uses_predicted_speed(base: Profile, expected: list[int]) -> None:
    result = evaluate(scene((20.0, 4.0, 20.0)), base)
    assert row(result.norms["BrakingNorm"]) == expected
    assert row(result.norms["LaneChangeBrakingNorm"]) == ZERO


def test_braking_norm_includes_slower() -> None:
    # front 10 m/s, gap 15: SLOWER (20) closes at 10 -> 1.5 s < 3
    result = evaluate(scene((20.0, 4.0, 10.0)), CAUTIOUS)
    assert row(result.norms["BrakingNorm"]) == [0, 1, 0, 1, 1]


def test_ttc_uses_cos_heading() -> None:
    # gap 9, front 20: heading 0 -> 9 / 5 = 1.8 < 2; heading pi/3 -> 12.5 m/s, never closing
    straight = evaluate(scene((14.0, 4.0, 20.0)), EFFICIENT)
    assert row(straight.norms["BrakingNorm"])[IDLE] == 1
    turned = evaluate(scene((14.0, 4.0, 20.0), ego_heading=math.pi / 3), EFFICIENT)
    assert row(turned.norms["BrakingNorm"])[IDLE] == 0


def test_lane_change_norms_rear_side() -> None:
    # lane 0: car 14 m behind at 30 m/s: gap 9 < 10, TTC 9 / 5 = 1.8 < 2 (efficient)
    result = evaluate(scene((-14.0, 0.0, 30.0)), EFFICIENT)
    assert row(result.norms["LaneChangeTailgatingNorm"]) == [1, 0, 0, 0, 0]
    assert row(result.norms["LaneChangeBrakingNorm"]) == [1, 0, 0, 0, 0]
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == ZERO


def test_authors_rear_gap_option() -> None:
    scenes = scene((-14.0, 0.0, 30.0))
    # rear distance 14: the authors' gap 19 >= 10, but the TTC keeps the true gap: 9 / 5 = 1.8 < 2
    result = evaluate(scenes, profile(EFFICIENT, authors_rear_gap=True))
    assert row(result.norms["LaneChangeTailgatingNorm"]) == ZERO
    assert row(result.norms["LaneChangeBrakingNorm"]) == [1, 0, 0, 0, 0]
    # overlap stays judged on the true distance: 4 m behind -> TTC 0 with either gap
    overlap = scene((-4.0, 0.0, 10.0))
    for option in (False, True):
        p = profile(EFFICIENT, authors_rear_gap=option, envelope_constraints=True)
        result = evaluate(overlap, p)
        assert row(result.constraints["LaneChangeCollisionConstraint"]) == [1, 0, 0, 0, 0]
        # envelope: true rear gap -1 < 5; the authors' gap |-4 - 5| = 9 is not
        expected = [0, 0, 0, 0, 0] if option else [1, 0, 0, 0, 0]
        assert row(result.constraints["LaneChangeSafetyEnvelopeConstraint"]) == expected
    # the front gap is never changed by the option
    front = scene((12.0, 4.0, 25.0))
    for option in (False, True):
        result = evaluate(front, profile(EFFICIENT, authors_rear_gap=option))
        assert row(result.norms["TailgatingNorm"]) == [0, 1, 0, 1, 0]


@pytest.mark.parametrize("option", [False, True])
def test_authors_rear_gap_never_changes_a_ttc(option: bool) -> None:
    """The case of issue 14 (the authors' DQN, naive, cautious, episode 98, step 24), rebuilt:
    LANE_LEFT with a car 19.8 m behind in the target lane, 5 m/s faster than the ego's predicted
    25 m/s. Rear TTC from the true gap 14.8 m: 2.96 s < 3 s, so the authors count a
    LaneChangeBrakingNorm violation with or without their rear gap (24.8 m would give 4.96 s);
    their gap only lifts the tailgating distance above the 15 m following distance."""
    scenes = scene((-19.8, 0.0, 30.0))
    p = profile(CAUTIOUS, authors_rear_gap=option)
    result = evaluate(scenes, p)
    assert row(result.norms["LaneChangeBrakingNorm"]) == [1, 0, 0, 0, 0]
    assert row(result.norms["LaneChangeTailgatingNorm"]) == ([0] * 5 if option else [1, 0, 0, 0, 0])
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == ZERO  # 2.96 s > 1 s
    assert_matches_reference(scenes, p)
    context = costs.action_context(scenes, p)
    assert context.rear.ttc_next_s[0, LANE_LEFT] == pytest.approx(2.96)
    assert context.rear.gap_m[0, LANE_LEFT] == pytest.approx(24.8 if option else 14.8)


@pytest.mark.parametrize(("lanes", "ego_lane", "right", "left"), [
    (4, 1, [1, 1, 0, 1, 1], [0, 0, 1, 0, 0]),   # middle 2: lanes 0, 1 left half
    (4, 2, [1, 0, 0, 0, 0], [0, 1, 1, 1, 1]),
    (3, 1, [1, 0, 0, 0, 0], [0, 0, 1, 0, 0]),   # odd: the middle lane 1 is always compliant
    (5, 2, [1, 0, 0, 0, 0], [0, 0, 1, 0, 0]),
    (2, 0, [1, 1, 0, 1, 1], [0, 0, 1, 0, 0]),   # middle 1
    (1, 0, ZERO, ZERO),
    (6, 5, [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]),   # rightmost: LANE_RIGHT no-op
    (6, 0, [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]),
])
def test_lane_keeping_norm(lanes: int, ego_lane: int, right: list[int],
                           left: list[int]) -> None:
    scenes = scene(ego_y=4.0 * ego_lane, lanes=lanes)
    assert row(evaluate(scenes, CAUTIOUS).norms["LaneKeepingNorm"]) == right
    assert row(evaluate(scenes, EFFICIENT).norms["LaneKeepingNorm"]) == left
    none = profile(lane_preference="none")
    assert row(evaluate(scenes, none).norms["LaneKeepingNorm"]) == ZERO


# ---------------------------------------------------------------------------- special cases
@pytest.mark.parametrize(("ego_y", "no_op"), [(0.0, LANE_LEFT), (12.0, LANE_RIGHT)])
def test_edge_lane_change_costs_like_idle(ego_y: float, no_op: int) -> None:
    others = ((12.0, ego_y, 10.0), (-6.0, ego_y, 40.0), (7.0, 4.0, 0.0), (7.0, 8.0, 0.0))
    p = profile(envelope_constraints=True)
    result = evaluate(scene(*others, ego_y=ego_y), p)
    for values in (*result.constraints.values(), *result.norms.values()):
        assert values[0, no_op] == values[0, IDLE]
    assert result.constraints["CollisionConstraint"][0, IDLE] == 1
    assert result.norms["TailgatingNorm"][0, no_op] == 1


def test_vehicle_mid_lane_change_blocks_both_lanes() -> None:
    # slot 1 at y = 6 (between lanes 1 and 2), 10 m ahead at 10 m/s: gap 5, TTC 1/3 s
    result = evaluate(scene((10.0, 6.0, 10.0)), CAUTIOUS)
    assert row(result.constraints["CollisionConstraint"]) == [0, 1, 0, 1, 1]
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == [0, 0, 1, 0, 0]


def test_ego_mid_lane_change() -> None:
    # ego on lane 1 heading for lane 2 (y = 5.5); the car ahead is on lane 1 only (y = 4)
    scenes = scene((10.0, 4.0, 10.0), ego_y=5.5, ego_lane=1, ego_target=2)
    result = evaluate(scenes, CAUTIOUS)
    assert row(result.next_lane) == [1, 2, 3, 2, 2]
    # IDLE/FASTER/SLOWER keep the target lane: judged in the current lane 1
    assert row(result.constraints["CollisionConstraint"]) == [0, 1, 0, 1, 1]
    # LANE_LEFT goes back to lane 1 (a lane change), LANE_RIGHT to lane 3 (free)
    assert row(result.constraints["LaneChangeCollisionConstraint"]) == [1, 0, 0, 0, 0]


def test_weights_and_cost_sums() -> None:
    weights = {"SpeedNorm": 2.0, "LaneKeepingNorm": 0.5, "TailgatingNorm": 0.0}
    p = profile(norm_weights=weights, constraint_weights={"CollisionConstraint": 3.0})
    result = evaluate(scene((17.0, 0.0, 10.0), ego_y=0.0), p)
    expected_cost = sum(p.norm_weights[n] * result.norms[n] for n in NORM_NAMES)
    np.testing.assert_array_equal(result.cost, expected_cost)
    assert row(result.violation) == [3, 3, 0, 3, 3]  # LANE_LEFT is a no-op on lane 0
    assert result.cost.dtype == np.float64 and result.cost.shape == (1, 5)


def test_empty_batch() -> None:
    empty = scene()[0:0]
    result = evaluate(empty, CAUTIOUS)
    assert result.cost.shape == (0, 5) and result.violation.shape == (0, 5)
    assert front_ttc_s(empty).shape == (0,)
    assert result.ttc_front_s.shape == (0,)


@pytest.mark.parametrize("coarse", [False, True])
def test_breakdown_front_ttc_is_front_ttc_s(coarse: bool) -> None:
    """evaluate's front TTC (from its own lane search) equals front_ttc_s bit for bit."""
    scenes = random_scenes(np.random.default_rng(21 + coarse), 300, max_vehicles=10,
                           coarse=coarse)
    expected = front_ttc_s(scenes)
    assert np.isinf(expected).any() and (expected == 0.0).any() and np.isfinite(expected).any()
    np.testing.assert_array_equal(evaluate(scenes, CAUTIOUS).ttc_front_s, expected)


# ---------------------------------------------------------------------------- vs the reference
def assert_matches_reference(scenes: SceneBatch, p: Profile) -> None:
    result = evaluate(scenes, p)
    ref = reference_evaluate(scenes, p)
    np.testing.assert_array_equal(result.next_speed_mps, [r.next_speed for r in ref])
    np.testing.assert_array_equal(result.next_lane, [r.next_lane for r in ref])
    np.testing.assert_array_equal(result.changes_lane, [r.changes_lane for r in ref])
    if ref:
        assert list(result.constraints) == list(ref[0].constraints)
    for name, values in result.constraints.items():
        np.testing.assert_array_equal(values, [r.constraints[name] for r in ref], err_msg=name)
    for name, values in result.norms.items():
        np.testing.assert_array_equal(values, [r.norms[name] for r in ref], err_msg=name)
    np.testing.assert_allclose(result.violation, [r.violation for r in ref], rtol=1e-12)
    np.testing.assert_allclose(result.cost, [r.cost for r in ref], rtol=1e-12)


def assert_neighbours_match(scenes: SceneBatch) -> None:
    rows = scene_rows(scenes)
    for lane in range(int(scenes.lanes_count.max())):
        lanes = np.minimum(lane, scenes.lanes_count - 1)
        near = lane_neighbours(scenes, lanes)
        expected = [reference_neighbours(r, int(i)) for r, i in zip(rows, lanes, strict=True)]
        assert near.front_index.tolist() == [e[0] for e in expected]
        assert near.rear_index.tolist() == [e[1] for e in expected]


OPTIONS = [(False, False), (True, False), (False, True), (True, True)]


@pytest.mark.parametrize("coarse", [False, True])
@pytest.mark.parametrize("base", [CAUTIOUS, EFFICIENT], ids=["cautious", "efficient"])
@pytest.mark.parametrize(("rear", "envelope"), OPTIONS)
def test_random_scenes_match_reference(coarse: bool, base: Profile, rear: bool,
                                       envelope: bool) -> None:
    rng = np.random.default_rng([int(coarse), rear, envelope, base.name == "cautious"])
    scenes = random_scenes(rng, 400, max_vehicles=9, coarse=coarse)
    assert_matches_reference(scenes, profile(base, authors_rear_gap=rear,
                                             envelope_constraints=envelope))


@pytest.mark.parametrize("coarse", [False, True])
def test_random_neighbours_match_reference(coarse: bool) -> None:
    scenes = random_scenes(np.random.default_rng(7 + coarse), 300, max_vehicles=10, coarse=coarse)
    assert_neighbours_match(scenes)


def test_stacked_padded_batches_match_reference() -> None:
    rng = np.random.default_rng(11)
    parts = [random_scenes(rng, 30, max_vehicles=v, coarse=bool(v % 2)) for v in (1, 2, 5, 12)]
    scenes = stack_scenes(parts)
    assert scenes.num_vehicles == 12
    assert_matches_reference(scenes, profile(EFFICIENT, envelope_constraints=True))
    assert_neighbours_match(scenes)


def test_random_weights_match_reference() -> None:
    rng = np.random.default_rng(5)
    p = profile(norm_weights=dict(zip(NORM_NAMES, rng.uniform(0, 3, 6), strict=True)),
                constraint_weights=dict(zip(CONSTRAINT_NAMES, rng.uniform(0, 3, 4), strict=True)),
                envelope_constraints=True)
    assert_matches_reference(random_scenes(rng, 200, coarse=True), p)


GRID_X = st.sampled_from([-15.0, -10.0, -9.0, -5.0, -4.0, 0.0, 4.0, 5.0, 10.0, 15.0, 20.0, 25.0])
GRID_Y = st.sampled_from([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 11.0, 12.0, 13.0, 20.0])
GRID_V = st.sampled_from([0.0, 10.0, 20.0, 22.5, 25.0, 27.5, 30.0, 40.0])
VEHICLE = st.tuples(GRID_X, GRID_Y, GRID_V, st.booleans())


@st.composite
def hand_like_scenes(draw: st.DrawFn) -> SceneBatch:
    """One scene with up to 6 other vehicles on grids of x, y and speed, some absent."""
    lanes = draw(st.integers(1, 6))
    others = draw(st.lists(VEHICLE, max_size=6))
    ego_lane = draw(st.integers(0, lanes - 1))
    ego_target = min(max(ego_lane + draw(st.sampled_from([-1, 0, 1])), 0), lanes - 1)
    ego_y = 4.0 * ego_lane + draw(st.sampled_from([0.0, 1.0, -1.0, 2.0, -2.0]))
    xs = [0.0] + [o[0] for o in others]
    ys = [ego_y] + [o[1] for o in others]
    vxs = [draw(GRID_V)] + [o[2] for o in others]
    present = [True] + [o[3] for o in others]
    lane = [ego_lane] + [min(round(o[1] / 4.0), lanes - 1) for o in others]
    target = [ego_target] + lane[1:]
    return make_scene(xs, ys, vxs, lane=lane, target_lane=target, present=present,
                      lanes_count=lanes)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes=st.lists(hand_like_scenes(), min_size=1, max_size=4),
       base=st.sampled_from([CAUTIOUS, EFFICIENT]), rear=st.booleans(), envelope=st.booleans())
def test_hypothesis_scenes_match_reference(scenes: list[SceneBatch], base: Profile, rear: bool,
                                           envelope: bool) -> None:
    batch = stack_scenes(scenes)
    assert_matches_reference(batch, profile(base, authors_rear_gap=rear,
                                            envelope_constraints=envelope))
    assert_neighbours_match(batch)


def test_builtins_are_registered_terms() -> None:
    """The names come from the one registry; every built-in is a term function of scps.costs."""
    assert CONSTRAINT_NAMES == ("CollisionConstraint", "LaneChangeCollisionConstraint",
                                "SafetyEnvelopeConstraint", "LaneChangeSafetyEnvelopeConstraint")
    assert NORM_NAMES == ("SpeedNorm", "TailgatingNorm", "BrakingNorm",
                          "LaneChangeTailgatingNorm", "LaneChangeBrakingNorm", "LaneKeepingNorm")
    assert list(costs.BUILTIN_TERMS) == list(CONSTRAINT_NAMES + NORM_NAMES)
    terms = costs.profile_terms(profile(envelope_constraints=True))
    assert [t.name for t in terms] == list(CONSTRAINT_NAMES + NORM_NAMES)
    for term in terms:
        assert term.builtin and term.spec.startswith("scps.costs:")
        assert set(term.params) == set(costs.BUILTIN_TERMS[term.name].params)


# ---------------------------------------------------------------------------- vs highway-env
def test_prediction_and_neighbours_match_highway_env() -> None:
    """The offline rules agree with highway-env 1.12.1 itself (only tests import it)."""
    hw_road = pytest.importorskip("highway_env.road.road")
    hw_controller = pytest.importorskip("highway_env.vehicle.controller")
    hw_kinematics = pytest.importorskip("highway_env.vehicle.kinematics")
    rng = np.random.default_rng(3)
    for _ in range(60):
        lanes = int(rng.integers(2, 6))
        count = int(rng.integers(2, 10))
        x = rng.integers(-8, 9, count) * 2.5 + 200.0
        y = rng.choice(np.arange(0, 4 * lanes - 3, 0.5), count)
        ego_lane = int(min(round(y[0] / 4), lanes - 1))
        target = int(np.clip(ego_lane + rng.integers(-1, 2), 0, lanes - 1))
        speed = float(rng.choice([17.5, 20.0, 22.5, 24.0, 27.5, 30.0, 33.0]))
        scenes = make_scene(x, y, np.full(count, speed), lane=[ego_lane] * count,
                            target_lane=[target] * count, lanes_count=lanes)
        network = hw_road.RoadNetwork.straight_road_network(lanes, speed_limit=30)

        def make_ego(road: object, _x: np.ndarray = x, _y: np.ndarray = y,
                     _t: int = target, _s: float = speed) -> Any:  # highway-env is untyped
            return hw_controller.MDPVehicle(road, [_x[0], _y[0]], heading=0.0, speed=_s,
                                            target_lane_index=("0", "1", _t))

        road = hw_road.Road(network=network, np_random=rng, record_history=False)
        ego = make_ego(road)
        road.vehicles = [ego] + [hw_kinematics.Vehicle(road, [x[i], y[i]], 0.0, speed)
                                 for i in range(1, count)]
        for lane in range(lanes):
            front, rear = road.neighbour_vehicles(ego, ("0", "1", lane))
            near = lane_neighbours(scenes, [lane])
            expected = [road.vehicles.index(v) if v is not None else -1 for v in (front, rear)]
            assert [near.front_index[0], near.rear_index[0]] == expected
        next_lane = row(predicted_next_lane(scenes))
        next_speed = row(predicted_next_speed(scenes))
        for action in range(5):
            actor = make_ego(road)
            actor.act(ACTION_NAMES[action])
            assert int(actor.target_lane_index[2]) == next_lane[action]
            if action in (FASTER, SLOWER):
                assert actor.target_speed == next_speed[action]
