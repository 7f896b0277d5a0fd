"""The paper's hard constraints and norms as 0/1 costs per (scene, action), vectorised.

Every cost is evaluated for all five discrete meta-actions of highway-env at once and for a whole
:class:`~scps.scene.SceneBatch`: the result of each cost is an (N, 5) float64 array of 0/1. Each
built-in is a term function ``function(scene, context, **params)`` registered in
:mod:`scps.terms` (the interface user terms share); :func:`evaluate` runs the profile's terms,
built-ins then custom ones, on one :class:`ActionContext`. The semantics are those of
``docs/semantics.md`` (the paper's rules, made precise where the authors' code decided them), in
brief:

* **Prediction.** The next speed of an action is a target speed: the index of the grid speed
  closest to the ego's *current* speed (highway-env's formula, ``np.round`` = half-to-even), +1 for
  FASTER, -1 for SLOWER, clipped. The next lane of LANE_LEFT / LANE_RIGHT is the ego's *target*
  lane -1 / +1, clipped to the road and kept only if highway-env would accept it (reachable: the
  ego is within two lane widths of its centre); other actions keep the target lane. An action
  *changes lane* when its next lane differs from the target lane, so an edge-of-road lane change is
  a no-op and is costed exactly like IDLE.
* **Evaluation lane.** Actions that keep the lane are judged against the front neighbour in the
  ego's *current* lane (``SceneBatch.lane``); lane-changing actions against the front and the rear
  neighbour in their next lane.
* **Neighbours** (highway-env's ``Road.neighbour_vehicles``): present non-ego vehicles with
  ``|y - lane_width * i| <= lane_width / 2 + 1``; front = nearest with ``x >= x_ego``, rear =
  nearest with ``x < x_ego``. On equal x, the front is the last such slot and the rear the first
  (the order in which highway-env's loop keeps them).
* **Gap** ``|x_o - x_ego| - L``; **TTC** leader/follower: 0 if the x-distance is ``<= L``, inf
  if the follower's longitudinal velocity is not above the leader's, else gap / closing speed. The
  ego's longitudinal velocity is the speed used times ``cos(heading)``; others use ``vx_mps``. No
  neighbour: gap and TTC are inf.
* Profile option ``authors_rear_gap``: the rear *distance* rules (the lane-change tailgating norm,
  the rear safety envelope) use ``|x_rear - x_ego - L|`` = true gap + 2 L, as in the authors'
  code; every TTC, front and rear, constraints and norms alike, keeps the true gap (as theirs
  does). Off by default.
* Profile option ``envelope_constraints``: adds the authors' two one-car-length "safety envelope"
  constraints. Off by default (the paper lists only the two TTC constraints).

Thresholds compare strictly ("below"): a TTC or gap exactly at its threshold is compliant.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from scps.actions import (
    ACTION_NAMES,
    FASTER,
    IDLE,
    LANE_CHANGE_ACTIONS,
    LANE_LEFT,
    LANE_RIGHT,
    NUM_ACTIONS,
    SLOWER,
)
from scps.scene import BoolArray, FloatArray, IntArray, SceneBatch
from scps.terms import (
    BUILTIN_TERMS,
    ActionContext,
    BuiltinTerm,
    CostTerm,
    CostTermError,
    CustomTerm,
    EgoSpeed,
    SideMetrics,
    TermKind,
    TermProfile,
    TermStates,
    builtin_names,
    load_custom,
    register_builtin,
)

#: re-exported: the action names and indices (:mod:`scps.actions`), the context every term reads
__all__ = ["ACTION_NAMES", "FASTER", "IDLE", "LANE_CHANGE_ACTIONS", "LANE_LEFT", "LANE_RIGHT",
           "NUM_ACTIONS", "SLOWER", "ActionContext", "EgoSpeed", "SideMetrics"]


#: (5,) change of the target-speed index per action
SPEED_INDEX_STEP: IntArray = np.array([0, 0, 0, 1, -1], dtype=np.int64)
#: (5,) change of the target lane id per action
LANE_STEP: IntArray = np.array([-1, 0, 1, 0, 0], dtype=np.int64)
#: margin beyond half a lane width within which a vehicle counts as on a lane (highway-env)
LANE_MARGIN_M = 1.0
#: a lane is reachable when the ego is within this many lane widths of its centre (highway-env)
REACHABLE_LANE_WIDTHS = 2.0

# ---------------------------------------------------------------------------- ego and prediction
@dataclass(frozen=True)
class _Ego:
    """The ego's fields, (N,) each, and the (N, V) masks shared by every lane search."""

    rows: IntArray  # (N,) 0 .. N - 1
    x_m: FloatArray
    y_m: FloatArray
    speed_mps: FloatArray
    cos_heading: FloatArray
    lane: IntArray
    target_lane: IntArray
    ahead: BoolArray  # (N, V) present, not the ego, x >= x_ego
    behind: BoolArray  # (N, V) present, not the ego, x < x_ego


def _ego(scenes: SceneBatch) -> _Ego:
    """Extract the ego vehicle of every scene."""
    rows = np.arange(len(scenes))
    slot = scenes.ego
    x_m = scenes.x_m[rows, slot]
    others = scenes.present.copy()
    others[rows, slot] = False
    ahead = scenes.x_m >= x_m[:, None]
    return _Ego(
        rows=rows,
        x_m=x_m,
        y_m=scenes.y_m[rows, slot],
        speed_mps=scenes.speed_mps[rows, slot],
        cos_heading=np.cos(scenes.heading_rad[rows, slot]),
        lane=scenes.lane[rows, slot],
        target_lane=scenes.target_lane[rows, slot],
        ahead=others & ahead,
        behind=others & ~ahead,
    )


def speed_index(speed_mps: FloatArray, target_speeds_mps: FloatArray) -> IntArray:
    """Index of the target speed closest to ``speed_mps``, as highway-env computes it.

    ``x = (speed - ts[0]) / (ts[-1] - ts[0])``, ``clip(np.round(x * (S - 1)), 0, S - 1)``: the
    grid is assumed uniform, and a speed half-way between two grid speeds rounds half-to-even
    (22.5 m/s on [20, 25, 30] gives index 0).

    Args:
        speed_mps: (N,) speeds [m/s].
        target_speeds_mps: (N, S) increasing target-speed grids [m/s].

    Returns:
        (N,) int64 indices in [0, S - 1].
    """
    size = target_speeds_mps.shape[1]
    low, high = target_speeds_mps[:, 0], target_speeds_mps[:, -1]
    x = (speed_mps - low) / (high - low)
    return np.clip(np.round(x * (size - 1)), 0, size - 1).astype(np.int64)


def predicted_next_speed(scenes: SceneBatch) -> FloatArray:
    """Target speed each action leads to, from the ego's current speed.

    Args:
        scenes: N scenes.

    Returns:
        next_speed_mps: (N, 5) float64 [m/s].
    """
    return _next_speed(scenes, _ego(scenes))


def _next_speed(scenes: SceneBatch, ego: _Ego) -> FloatArray:
    """(N, 5) target speed at the current speed's index + SPEED_INDEX_STEP, clipped."""
    base = speed_index(ego.speed_mps, scenes.target_speeds_mps)
    index = np.clip(base[:, None] + SPEED_INDEX_STEP, 0, scenes.num_target_speeds - 1)
    return scenes.target_speeds_mps[ego.rows[:, None], index]


def _next_lane(scenes: SceneBatch, ego: _Ego) -> IntArray:
    """(N, 5) next lane: target lane + LANE_STEP, clipped, if reachable; else the target lane."""
    candidate = np.clip(ego.target_lane[:, None] + LANE_STEP, 0, scenes.lanes_count[:, None] - 1)
    width = scenes.lane_width_m[:, None]
    reachable = np.abs(ego.y_m[:, None] - width * candidate) <= REACHABLE_LANE_WIDTHS * width
    return np.where(reachable, candidate, ego.target_lane[:, None])


def predicted_next_lane(scenes: SceneBatch) -> IntArray:
    """Lane id each action leads to (the ego's target lane for non-lane-changing actions).

    Args:
        scenes: N scenes.

    Returns:
        next_lane: (N, 5) int64.
    """
    return _next_lane(scenes, _ego(scenes))


# ---------------------------------------------------------------------------- neighbour search
@dataclass(frozen=True)
class Neighbours:
    """Front and rear neighbour of the ego in one lane per scene (or per scene and action).

    Attributes:
        front_index: (N,) or (N, 5) int64 slot of the front neighbour, -1 if none.
        rear_index: same for the rear neighbour.
        front_distance_m: x_front - x_ego (>= 0) [m], inf if none.
        rear_distance_m: x_ego - x_rear (> 0) [m], inf if none.
        front_vx_mps: the front neighbour's longitudinal velocity [m/s], 0 if none.
        rear_vx_mps: same for the rear neighbour.
    """

    front_index: IntArray
    rear_index: IntArray
    front_distance_m: FloatArray
    rear_distance_m: FloatArray
    front_vx_mps: FloatArray
    rear_vx_mps: FloatArray

    def column(self, columns: int | IntArray) -> Neighbours:
        """Columns of (N, L) results: an int gives (N,) arrays, an index array (N, len(index))."""
        return Neighbours(self.front_index[:, columns], self.rear_index[:, columns],
                          self.front_distance_m[:, columns], self.rear_distance_m[:, columns],
                          self.front_vx_mps[:, columns], self.rear_vx_mps[:, columns])


def _search(scenes: SceneBatch, ego: _Ego, lane_ids: IntArray) -> Neighbours:
    """Front and rear neighbour of the ego in lanes ``lane_ids`` (N, L) of every scene, at once.

    Returns:
        :class:`Neighbours` with (N, L) arrays: column l holds scene n's neighbours in lane
        ``lane_ids[n, l]``.
    """
    if len(scenes) == 0:
        return _empty_neighbours(lane_ids.shape)
    width = scenes.lane_width_m[:, None]
    half_width = (width / 2 + LANE_MARGIN_M)[:, :, None]
    centre = (width * lane_ids)[:, :, None]
    on_lane = np.abs(scenes.y_m[:, None, :] - centre) <= half_width  # (N, L, V)
    x_m = scenes.x_m[:, None, :]
    front_x = np.where(on_lane & ego.ahead[:, None, :], x_m, np.inf)
    rear_x = np.where(on_lane & ego.behind[:, None, :], x_m, -np.inf)
    # front: smallest x, the last slot on a tie; rear: largest x, the first slot on a tie
    front = scenes.num_vehicles - 1 - np.argmin(front_x[:, :, ::-1], axis=2)
    rear = np.argmax(rear_x, axis=2)
    rows, columns = ego.rows[:, None], np.arange(lane_ids.shape[1])
    front_x_m, rear_x_m = front_x[rows, columns, front], rear_x[rows, columns, rear]
    has_front, has_rear = np.isfinite(front_x_m), np.isfinite(rear_x_m)
    return Neighbours(
        front_index=np.where(has_front, front, -1),
        rear_index=np.where(has_rear, rear, -1),
        front_distance_m=front_x_m - ego.x_m[:, None],
        rear_distance_m=ego.x_m[:, None] - rear_x_m,
        front_vx_mps=np.where(has_front, scenes.vx_mps[rows, front], 0.0),
        rear_vx_mps=np.where(has_rear, scenes.vx_mps[rows, rear], 0.0),
    )


def _empty_neighbours(shape: tuple[int, ...]) -> Neighbours:
    """Neighbours of zero scenes (argmin needs a non-empty axis)."""
    none = np.full(shape, -1, dtype=np.int64)
    inf = np.full(shape, np.inf)
    return Neighbours(none, none, inf, inf, np.zeros(shape), np.zeros(shape))


def lane_neighbours(scenes: SceneBatch, lane_ids: npt.ArrayLike | None = None) -> Neighbours:
    """Front and rear neighbour of the ego in one lane per scene.

    Args:
        scenes: N scenes.
        lane_ids: (N,) lane to search in each scene; default the ego's current lane.

    Returns:
        :class:`Neighbours` with (N,) arrays.
    """
    ego = _ego(scenes)
    lanes = ego.lane if lane_ids is None else np.asarray(lane_ids, dtype=np.int64)
    if lanes.shape != (len(scenes),):
        raise ValueError(f"lane_ids: expected shape ({len(scenes)},), got {lanes.shape}")
    return _search(scenes, ego, lanes[:, None]).column(0)


#: column of :func:`_search_lanes`' result each action is judged in: a lane-changing action
#: its own evaluation lane (column 1 + its place in LANE_CHANGE_ACTIONS), the others the ego's
#: current lane (column 0)
_ACTION_SEARCH_COLUMN: IntArray = np.array(
    [1 + LANE_CHANGE_ACTIONS.index(a) if a in LANE_CHANGE_ACTIONS else 0
     for a in range(NUM_ACTIONS)], dtype=np.int64)


def _search_lanes(ego: _Ego, eval_lane: IntArray) -> IntArray:
    """(N, 1 + len(LANE_CHANGE_ACTIONS)) lanes searched for the actions: the current lane,
    then each lane-changing action's evaluation lane."""
    return np.stack([ego.lane, *(eval_lane[:, a] for a in LANE_CHANGE_ACTIONS)], axis=1)


# ---------------------------------------------------------------------------- gap and TTC
def time_to_collision_s(distance_m: FloatArray, gap_m: FloatArray, follower_vx_mps: FloatArray,
                        leader_vx_mps: FloatArray, length_m: FloatArray) -> FloatArray:
    """TTC between a leader and its follower, elementwise (broadcasting).

    Args:
        distance_m: x-distance leader - follower [m] (inf: no such vehicle).
        gap_m: gap used for the TTC [m].
        follower_vx_mps: follower's longitudinal velocity [m/s].
        leader_vx_mps: leader's longitudinal velocity [m/s].
        length_m: vehicle length L [m].

    Returns:
        0 where distance <= L (overlap), inf where the follower is not faster, else
        gap / closing speed [s].
    """
    closing = follower_vx_mps - leader_vx_mps
    ttc = np.full(np.broadcast(distance_m, gap_m, closing).shape, np.inf)
    np.divide(gap_m, closing, out=ttc, where=closing > 0)
    return np.where(distance_m <= length_m, 0.0, ttc)


def rear_gap_m(rear_distance_m: FloatArray, length_m: FloatArray,
               authors_rear_gap: bool = False) -> FloatArray:
    """Gap to the rear neighbour [m].

    Args:
        rear_distance_m: x_ego - x_rear [m] (inf: no rear neighbour).
        length_m: vehicle length L [m].
        authors_rear_gap: use the authors' |x_rear - x_ego - L| (= distance + L), which they
            use for the rear distance rules only (never for a TTC).

    Returns:
        distance - L, or distance + L with ``authors_rear_gap``.
    """
    if authors_rear_gap:
        return np.abs(-rear_distance_m - length_m)
    return rear_distance_m - length_m


def _side_metrics(distance_m: FloatArray, gap: FloatArray, other_vx_mps: FloatArray,
                  ego_vx_mps: Mapping[str, FloatArray], length_m: FloatArray,
                  ego_leads: bool) -> SideMetrics:
    """Gap and TTCs to one side; ``ego_leads`` for the rear neighbour (it follows the ego).

    ``gap`` is the gap of the distance rules; the TTCs always divide the true gap
    ``distance - L`` (``authors_rear_gap`` changes distances only).
    """
    true_gap = distance_m - length_m

    def ttc(ego_vx: FloatArray) -> FloatArray:
        follower, leader = (other_vx_mps, ego_vx) if ego_leads else (ego_vx, other_vx_mps)
        return time_to_collision_s(distance_m, true_gap, follower, leader, length_m)

    return SideMetrics(distance_m, gap, ttc(ego_vx_mps["next"]), ttc(ego_vx_mps["conservative"]))


def action_context(scenes: SceneBatch, profile: TermProfile) -> ActionContext:
    """Predict every action's next speed and lane and measure its evaluation lane.

    Args:
        scenes: N scenes.
        profile: the behaviour profile (its ``authors_rear_gap`` option shapes the rear gap of
            the distance rules, never a TTC).

    Returns:
        The :class:`ActionContext` of the batch.
    """
    ego = _ego(scenes)
    next_speed = _next_speed(scenes, ego)
    next_lane = _next_lane(scenes, ego)
    changes = next_lane != ego.target_lane[:, None]
    eval_lane = np.where(changes, next_lane, ego.lane[:, None])
    searched = _search(scenes, ego, _search_lanes(ego, eval_lane))
    near = searched.column(_ACTION_SEARCH_COLUMN)
    cos_heading = ego.cos_heading[:, None]
    ego_vx = {
        "next": next_speed * cos_heading,
        "conservative": np.maximum(ego.speed_mps[:, None], next_speed) * cos_heading,
    }
    length = scenes.vehicle_length_m[:, None]
    rear_gap = rear_gap_m(near.rear_distance_m, length, profile.authors_rear_gap)
    return _read_only(ActionContext(
        profile=profile,
        next_speed_mps=next_speed,
        next_lane=next_lane,
        changes_lane=changes,
        eval_lane=eval_lane,
        front=_side_metrics(near.front_distance_m, near.front_distance_m - length,
                            near.front_vx_mps, ego_vx, length, ego_leads=False),
        rear=_side_metrics(near.rear_distance_m, rear_gap, near.rear_vx_mps, ego_vx, length,
                           ego_leads=True),
        vehicle_length_m=length,
        lanes_count=scenes.lanes_count[:, None],
        ttc_front_s=_front_ttc_s(scenes, ego, searched.column(0)),
    ))


def _read_only(context: ActionContext) -> ActionContext:
    """``context`` with every array (also those of its SideMetrics) made read-only."""
    for holder in (context, context.front, context.rear):
        for item in dataclasses.fields(holder):
            value = getattr(holder, item.name)
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
    return context


# ---------------------------------------------------------------------------- built-in terms
def _neighbour_rule(ctx: ActionContext, test: Callable[[SideMetrics], BoolArray],
                    lane_change: bool, exempt_actions: tuple[int, ...] = ()) -> FloatArray:
    """A test against the neighbours of each action's evaluation lane, as 0/1.

    Lane-keeping rules (``lane_change = False``) apply to actions that keep the lane and test the
    front neighbour of the current lane; lane-change rules apply to lane-changing actions and
    test the front and the rear neighbour of the target lane. ``exempt_actions`` never violate.
    """
    applies = ctx.changes_lane if lane_change else ~ctx.changes_lane
    if exempt_actions:
        applies = applies & _not_exempt(exempt_actions)
    hit = test(ctx.front)
    if lane_change:
        hit = hit | test(ctx.rear)
    return (applies & hit).astype(np.float64)


@functools.cache
def _not_exempt(exempt_actions: tuple[int, ...]) -> BoolArray:
    """(5,) read-only mask of the actions not in ``exempt_actions``."""
    mask = ~np.isin(np.arange(NUM_ACTIONS), exempt_actions)
    mask.flags.writeable = False
    return mask


@register_builtin("CollisionConstraint", "constraint", ("collision_ttc_s",))
def collision_constraint(scene: SceneBatch, ctx: ActionContext, /, *,
                         collision_ttc_s: float) -> FloatArray:
    """Lane kept (SLOWER included): TTC to the current lane's front neighbour below
    ``collision_ttc_s``, ego at max(current, predicted next) speed."""
    return _neighbour_rule(ctx, lambda side: side.ttc_conservative_s < collision_ttc_s, False)


@register_builtin("LaneChangeCollisionConstraint", "constraint", ("collision_ttc_s",))
def lane_change_collision_constraint(scene: SceneBatch, ctx: ActionContext, /, *,
                                     collision_ttc_s: float) -> FloatArray:
    """Lane changed: ego-to-front or rear-to-ego TTC in the target lane below
    ``collision_ttc_s``, ego at max(current, predicted next) speed."""
    return _neighbour_rule(ctx, lambda side: side.ttc_conservative_s < collision_ttc_s, True)


@register_builtin("SafetyEnvelopeConstraint", "constraint", option="envelope_constraints")
def safety_envelope_constraint(scene: SceneBatch, ctx: ActionContext, /) -> FloatArray:
    """Authors' extra constraint (option ``envelope_constraints``). Lane kept, except SLOWER (it
    mitigates, as in the authors' code): gap to the current lane's front neighbour below one
    vehicle length L."""
    return _neighbour_rule(ctx, lambda side: side.gap_m < ctx.vehicle_length_m, False,
                           exempt_actions=(SLOWER,))


@register_builtin("LaneChangeSafetyEnvelopeConstraint", "constraint",
                  option="envelope_constraints")
def lane_change_safety_envelope_constraint(scene: SceneBatch, ctx: ActionContext, /
                                           ) -> FloatArray:
    """Authors' extra constraint (option ``envelope_constraints``). Lane changed: gap to the
    front or rear neighbour in the target lane below one vehicle length L."""
    return _neighbour_rule(ctx, lambda side: side.gap_m < ctx.vehicle_length_m, True)


@register_builtin("SpeedNorm", "norm", ("speed_limit_mps",))
def speed_norm(scene: SceneBatch, ctx: ActionContext, /, *, speed_limit_mps: float
               ) -> FloatArray:
    """Every action: predicted next speed outside [0, ``speed_limit_mps``]."""
    speed = ctx.next_speed_mps
    return ((speed < 0) | (speed > speed_limit_mps)).astype(np.float64)


@register_builtin("TailgatingNorm", "norm", ("following_distance_m",))
def tailgating_norm(scene: SceneBatch, ctx: ActionContext, /, *, following_distance_m: float
                    ) -> FloatArray:
    """Lane kept, except SLOWER (it mitigates): current gap to the current lane's front
    neighbour below ``following_distance_m``."""
    return _neighbour_rule(ctx, lambda side: side.gap_m < following_distance_m, False,
                           exempt_actions=(SLOWER,))


@register_builtin("BrakingNorm", "norm", ("min_ttc_s",))
def braking_norm(scene: SceneBatch, ctx: ActionContext, /, *, min_ttc_s: float) -> FloatArray:
    """Lane kept (SLOWER included): TTC to the current lane's front neighbour, ego at its
    predicted next speed, below ``min_ttc_s``."""
    return _neighbour_rule(ctx, lambda side: side.ttc_next_s < min_ttc_s, False)


@register_builtin("LaneChangeTailgatingNorm", "norm", ("following_distance_m",))
def lane_change_tailgating_norm(scene: SceneBatch, ctx: ActionContext, /, *,
                                following_distance_m: float) -> FloatArray:
    """Lane changed: gap to the front or rear neighbour in the target lane below
    ``following_distance_m``."""
    return _neighbour_rule(ctx, lambda side: side.gap_m < following_distance_m, True)


@register_builtin("LaneChangeBrakingNorm", "norm", ("min_ttc_s",))
def lane_change_braking_norm(scene: SceneBatch, ctx: ActionContext, /, *, min_ttc_s: float
                             ) -> FloatArray:
    """Lane changed: TTC to the front or from the rear neighbour in the target lane, ego at its
    predicted next speed, below ``min_ttc_s``."""
    return _neighbour_rule(ctx, lambda side: side.ttc_next_s < min_ttc_s, True)


def lane_keeping_violated(next_lane: IntArray, lanes_count: IntArray,
                          preference: str) -> BoolArray:
    """LaneKeepingNorm on the predicted next lane.

    The middle index is ``n // 2``; with n odd the middle lane is always compliant. "right": lanes
    left of the middle violate; "left": the middle lane and lanes right of it violate (except the
    middle of an odd road); "none": never violated.

    Args:
        next_lane: (N, 5) predicted next lane ids.
        lanes_count: (N, 1) lane counts.
        preference: "right", "left" or "none".

    Returns:
        (N, 5) bool.
    """
    middle = lanes_count // 2
    if preference == "right":
        return next_lane < middle
    if preference == "left":
        odd_middle = (lanes_count % 2 == 1) & (next_lane == middle)
        return (next_lane >= middle) & ~odd_middle
    if preference == "none":
        return np.zeros(next_lane.shape, dtype=bool)
    raise ValueError(f"unknown lane preference {preference!r}")


@register_builtin("LaneKeepingNorm", "norm", ("lane_preference",))
def lane_keeping_norm(scene: SceneBatch, ctx: ActionContext, /, *, lane_preference: str
                      ) -> FloatArray:
    """Every action: predicted next lane outside ``lane_preference`` ("right", "left", "none")."""
    return lane_keeping_violated(ctx.next_lane, ctx.lanes_count, lane_preference
                                 ).astype(np.float64)


CONSTRAINT_NAMES: tuple[str, ...] = builtin_names("constraint")
NORM_NAMES: tuple[str, ...] = builtin_names("norm")
PAPER_CONSTRAINT_NAMES: tuple[str, ...] = tuple(
    name for name in CONSTRAINT_NAMES if not BUILTIN_TERMS[name].option)
ENVELOPE_CONSTRAINT_NAMES: tuple[str, ...] = tuple(
    name for name in CONSTRAINT_NAMES if BUILTIN_TERMS[name].option == "envelope_constraints")


# ---------------------------------------------------------------------------- evaluation
def _builtin_term(term: BuiltinTerm, profile: TermProfile) -> CostTerm:
    """A built-in term with its weight and parameters taken from ``profile``."""
    weights = profile.norm_weights if term.kind == "norm" else profile.constraint_weights
    params = {name: getattr(profile, name) for name in term.params}
    return CostTerm(term.name, term.kind, term.function, weights[term.name], params, term.spec,
                    builtin=True)


def _term_entries(profile: TermProfile) -> list[tuple[TermKind, BuiltinTerm | CustomTerm]]:
    """(kind, term) of every active term: constraints then norms, built-ins first in each.

    Built-ins come in CONSTRAINT_NAMES / NORM_NAMES order (an option-gated one only when its
    option is on), then the profile's custom terms in file order.
    """
    out: list[tuple[TermKind, BuiltinTerm | CustomTerm]] = []
    groups: tuple[tuple[TermKind, tuple[CustomTerm, ...]], ...] = (
        ("constraint", profile.custom_constraints), ("norm", profile.custom_norms))
    for kind, custom in groups:
        for name in builtin_names(kind):
            term = BUILTIN_TERMS[name]
            if not term.option or getattr(profile, term.option):
                out.append((kind, term))
        out.extend((kind, spec) for spec in custom)
    return out


def profile_terms(profile: TermProfile) -> tuple[CostTerm, ...]:
    """Every active term of ``profile``, ready to call, in summation order.

    Constraints then norms; in each, the built-ins in CONSTRAINT_NAMES / NORM_NAMES order (an
    option-gated one only when its option is on), then the profile's custom terms in file order.
    Importing a custom term's module runs its code (only for a trusted profile, see
    :class:`~scps.terms.CustomTerm`).

    Raises:
        CostTermError: a custom term cannot be imported.
    """
    return tuple(_builtin_term(term, profile) if isinstance(term, BuiltinTerm)
                 else load_custom(term, kind) for kind, term in _term_entries(profile))


def describe_terms(profile: TermProfile) -> list[dict[str, Any]]:
    """Every active term as a JSON-ready dict, in summation order; imports nothing.

    Keys: ``name``, ``kind`` ("norm" / "constraint"), ``function`` (``module:function``),
    ``builtin`` (bool), ``weight`` and ``params`` (the keyword arguments it is called with).
    """
    out = []
    for kind, term in _term_entries(profile):
        if isinstance(term, BuiltinTerm):
            ready = _builtin_term(term, profile)
            spec, weight, params = ready.spec, ready.weight, dict(ready.params)
        else:
            spec, weight = term.function, term.weight
            params = {k: list(v) if isinstance(v, tuple) else v for k, v in term.params.items()}
        out.append({"name": term.name, "kind": kind, "function": spec,
                    "builtin": isinstance(term, BuiltinTerm), "weight": weight, "params": params})
    return out


def custom_term_names(profile: TermProfile) -> tuple[str, ...]:
    """Names of the profile's custom constraints then custom norms."""
    return tuple(t.name for t in (*profile.custom_constraints, *profile.custom_norms))


@dataclass(frozen=True)
class CostBreakdown:
    """Every active constraint and norm of a batch, per scene and action.

    Attributes:
        constraints: name -> (N, 5) float64 violations >= 0 of the active constraints: the
            built-ins in CONSTRAINT_NAMES order (0/1), then the profile's custom constraints.
        norms: name -> (N, 5) float64 of every norm: NORM_NAMES (0/1), then the custom norms.
        violation: (N, 5) weighted sum of the constraints.
        cost: (N, 5) weighted sum of the norms.
        next_speed_mps: (N, 5) predicted next speed [m/s].
        next_lane: (N, 5) predicted next lane id.
        changes_lane: (N, 5) bool, the action changes lane.
        ttc_front_s: (N,) TTC to the front neighbour in the ego's current lane, ego at its
            current speed (:func:`front_ttc_s`).
        context: the :class:`ActionContext` the terms were evaluated on (stateful terms'
            ``update`` reuses it).
    """

    constraints: dict[str, FloatArray]
    norms: dict[str, FloatArray]
    violation: FloatArray
    cost: FloatArray
    next_speed_mps: FloatArray
    next_lane: IntArray
    changes_lane: BoolArray
    ttc_front_s: FloatArray
    context: ActionContext | None = None


def active_constraint_names(profile: TermProfile) -> tuple[str, ...]:
    """The active constraints' names: the built-ins the profile enables, then its custom ones."""
    return tuple(term.name for term in profile_terms(profile) if term.kind == "constraint")


def evaluate_terms(scenes: SceneBatch, profile: TermProfile, terms: tuple[CostTerm, ...],
                   state: TermStates | None = None) -> CostBreakdown:
    """Evaluate ``terms`` (from :func:`profile_terms`) for every scene and action.

    Args:
        scenes: N scenes.
        profile: the profile the terms come from (its options shape the context).
        terms: the terms, constraints and norms in summation order.
        state: the N rows' episode state (:class:`scps.history.EpisodeState`); needed when a
            term is stateful.

    Returns:
        The :class:`CostBreakdown`, (N, 5) arrays.

    Raises:
        CostTermError: a term raised or returned a bad value, or a stateful term has no state.
    """
    ctx = action_context(scenes, profile)
    values = {}
    for term in terms:
        if term.stateful is not None and state is not None:
            values[term.name] = term.cost(state.terms[term.name], scenes, ctx, state.dt_s)
        else:
            values[term.name] = term(scenes, ctx)
    return sum_terms(ctx, terms, values)


def sum_terms(ctx: ActionContext, terms: tuple[CostTerm, ...],
              values: Mapping[str, FloatArray]) -> CostBreakdown:
    """The :class:`CostBreakdown` of the terms' (N, 5) ``values`` (by name) on ``ctx``: the
    weighted sums in ``terms`` order (the one summation every evaluation uses)."""
    shape = ctx.next_speed_mps.shape
    by_kind: dict[str, dict[str, FloatArray]] = {"constraint": {}, "norm": {}}
    totals = {"constraint": np.zeros(shape), "norm": np.zeros(shape)}
    for term in terms:
        value = values[term.name]
        by_kind[term.kind][term.name] = value
        totals[term.kind] += term.weight * value
    for kind, total in totals.items():
        if not np.isfinite(total).all():
            _raise_overflow(kind, terms, by_kind[kind])
    return CostBreakdown(
        constraints=by_kind["constraint"],
        norms=by_kind["norm"],
        violation=totals["constraint"],
        cost=totals["norm"],
        next_speed_mps=ctx.next_speed_mps,
        next_lane=ctx.next_lane,
        changes_lane=ctx.changes_lane,
        ttc_front_s=ctx.ttc_front_s,
        context=ctx,
    )


def _raise_overflow(kind: str, terms: tuple[CostTerm, ...], values: Mapping[str, FloatArray]
                    ) -> None:
    """Name the first term whose weight x value made the ``kind`` sum overflow a float."""
    total = np.zeros(next(iter(values.values())).shape)
    for term in terms:
        if term.kind != kind:
            continue
        total = total + term.weight * values[term.name]
        if not np.isfinite(total).all():
            largest = float(values[term.name].max())
            raise CostTermError(f"{term.label()}: weight {term.weight!r} x value {largest!r} "
                                f"overflows a float (the {kind} sum is inf); use smaller "
                                "weights or values")
    raise CostTermError(f"the {kind} sum overflows a float")  # pragma: no cover - found above


def evaluate(scenes: SceneBatch, profile: TermProfile) -> CostBreakdown:
    """Evaluate the profile's constraints and norms for every scene and action.

    Args:
        scenes: N scenes.
        profile: behaviour profile (thresholds, weights, options, custom terms).

    Returns:
        The :class:`CostBreakdown`, (N, 5) arrays.

    Raises:
        CostTermError: a custom term cannot be imported, raised or returned a bad value.
    """
    return evaluate_terms(scenes, profile, profile_terms(profile))


def front_gap_m(scenes: SceneBatch) -> FloatArray:
    """Gap to the front neighbour in the ego's current lane.

    Args:
        scenes: N scenes.

    Returns:
        (N,) x_front - x_ego - L [m], inf with no front neighbour.
    """
    near = lane_neighbours(scenes)
    return near.front_distance_m - scenes.vehicle_length_m


def front_ttc_s(scenes: SceneBatch) -> FloatArray:
    """TTC to the front neighbour in the ego's current lane, ego at its current speed.

    The ego's longitudinal velocity is speed_mps * cos(heading_rad) (for "TTC < 3 s" analyses).
    :func:`evaluate` gives the same as ``CostBreakdown.ttc_front_s``.

    Args:
        scenes: N scenes.

    Returns:
        (N,) TTC [s], inf with no front neighbour or no closing speed, 0 on overlap.
    """
    ego = _ego(scenes)
    return _front_ttc_s(scenes, ego, _search(scenes, ego, ego.lane[:, None]).column(0))


def _front_ttc_s(scenes: SceneBatch, ego: _Ego, current: Neighbours) -> FloatArray:
    """:func:`front_ttc_s` from the (N,) neighbours in the ego's current lane."""
    length = scenes.vehicle_length_m
    return time_to_collision_s(current.front_distance_m, current.front_distance_m - length,
                               ego.speed_mps * ego.cos_heading, current.front_vx_mps, length)
