"""A norm with memory, worked example: back to the rightmost lane within ``return_s`` after an
overtake.

The ego *is overtaking* while it drives left of the rightmost lane with a slower vehicle ahead
in the lane just right of it, within ``overtake_window_m`` (slower than the ego's current
speed; the neighbour rule of :func:`scps.costs.lane_neighbours`). State (one row per episode):
``since_overtake_s``, the time since the ego last was overtaking, measured at the decision; inf
when no overtake is pending (none yet, or the ego has returned to the rightmost lane since).

An action violates ``ReturnRightNorm`` when an overtake is pending, the ego is not overtaking
now, ``since_overtake_s + dt_s > return_s`` (the ego would still be left at the next decision
after the deadline) and the action does not head right (its next lane is neither right of the
ego's target lane nor the rightmost lane). Values are 0/1. After the executed action: inf if its
next lane is the rightmost lane (returned), ``dt_s`` if the ego was overtaking, else the time
grows by ``dt_s``.

Use it from a profile (``scps/examples/stateful.toml``)::

    [norms.custom.ReturnRightNorm]
    function = "scps.examples.return_right:return_right"
    params = { return_s = 10.0, overtake_window_m = 60.0 }
"""

from __future__ import annotations

import numpy as np

from scps.costs import ActionContext, lane_neighbours
from scps.scene import BoolArray, FloatArray, IntArray, SceneBatch
from scps.terms import State, StatefulTerm


def _rightmost(ctx: ActionContext) -> IntArray:
    return ctx.lanes_count[:, 0] - 1


def overtaking(scene: SceneBatch, ctx: ActionContext, overtake_window_m: float) -> BoolArray:
    """(N,) the ego drives left of the rightmost lane, passing a slower vehicle on its right."""
    rows = np.arange(len(scene))
    lane = scene.lane[rows, scene.ego]
    rightmost = _rightmost(ctx)
    near = lane_neighbours(scene, np.minimum(lane + 1, rightmost))
    slower = near.front_vx_mps < scene.speed_mps[rows, scene.ego]
    return (lane < rightmost) & (near.front_distance_m <= overtake_window_m) & slower


def initial(n_rows: int, /, *, return_s: float = 10.0, overtake_window_m: float = 60.0
            ) -> State:
    """No overtake pending: ``since_overtake_s`` = inf."""
    if not (return_s >= 0 and overtake_window_m >= 0):
        raise ValueError(f"return_s and overtake_window_m must be >= 0, got {return_s!r} and "
                         f"{overtake_window_m!r}")
    return {"since_overtake_s": np.full(n_rows, np.inf)}


def cost(state: State, scene: SceneBatch, ctx: ActionContext, dt_s: float, /, *,
         return_s: float = 10.0, overtake_window_m: float = 60.0) -> FloatArray:
    """(N, 5) 0/1: 1 where the action stays left past the deadline after an overtake."""
    since = state["since_overtake_s"]
    pending = np.isfinite(since) & ~overtaking(scene, ctx, overtake_window_m)
    late = pending & (since + dt_s > return_s)
    target = scene.target_lane[np.arange(len(scene)), scene.ego]
    heads_right = (ctx.next_lane > target[:, None]) | (ctx.next_lane == _rightmost(ctx)[:, None])
    return (late[:, None] & ~heads_right).astype(np.float64)


def update(state: State, scene: SceneBatch, ctx: ActionContext, action: IntArray,
           dt_s: float, /, *, return_s: float = 10.0, overtake_window_m: float = 60.0
           ) -> State:
    """inf once back in the rightmost lane, ``dt_s`` after overtaking, else + ``dt_s``."""
    returned = ctx.next_lane[np.arange(len(action)), action] == _rightmost(ctx)
    passing = overtaking(scene, ctx, overtake_window_m)
    since = np.where(passing, dt_s, state["since_overtake_s"] + dt_s)
    return {"since_overtake_s": np.where(returned, np.inf, since)}


return_right = StatefulTerm(initial=initial, cost=cost, update=update)
