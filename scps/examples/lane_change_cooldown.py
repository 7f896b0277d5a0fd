"""A norm with memory, worked example: no lane change within ``cooldown_s`` of the previous one.

State (one row per episode): ``since_change_s``, the time since the ego last commanded a lane
change, measured at the decision (inf before the first one). An action violates
``LaneChangeCooldownNorm`` when it changes lane (``context.changes_lane``) while
``since_change_s < cooldown_s``; values are 0/1. After the executed action the time advances by
the policy period, from 0 if that action changed lane.

Use it from a profile (``scps/examples/stateful.toml``)::

    [norms.custom.LaneChangeCooldownNorm]
    function = "scps.examples.lane_change_cooldown:lane_change_cooldown"
    params = { cooldown_s = 2.0 }
"""

from __future__ import annotations

import numpy as np

from scps.costs import ActionContext
from scps.scene import FloatArray, IntArray, SceneBatch
from scps.terms import State, StatefulTerm


def _check(cooldown_s: float) -> None:
    if not cooldown_s >= 0:
        raise ValueError(f"cooldown_s must be >= 0, got {cooldown_s!r}")


def initial(n_rows: int, /, *, cooldown_s: float = 2.0) -> State:
    """No lane change yet: ``since_change_s`` = inf."""
    _check(cooldown_s)
    return {"since_change_s": np.full(n_rows, np.inf)}


def cost(state: State, scene: SceneBatch, ctx: ActionContext, dt_s: float, /, *,
         cooldown_s: float = 2.0) -> FloatArray:
    """(N, 5) 0/1: 1 where the action changes lane less than ``cooldown_s`` after the last."""
    recent = state["since_change_s"] < cooldown_s
    return (ctx.changes_lane & recent[:, None]).astype(np.float64)


def update(state: State, scene: SceneBatch, ctx: ActionContext, action: IntArray,
           dt_s: float, /, *, cooldown_s: float = 2.0) -> State:
    """The time since the last lane change at the next decision."""
    changed = ctx.changes_lane[np.arange(len(action)), action]
    return {"since_change_s": np.where(changed, 0.0, state["since_change_s"]) + dt_s}


lane_change_cooldown = StatefulTerm(initial=initial, cost=cost, update=update)
