"""A norm with memory, worked example: no tailgating for more than ``max_s`` in a row.

Tailgating is the built-in ``TailgatingNorm``'s condition (the action keeps the lane, is not
SLOWER, and the gap to the front neighbour is below ``following_distance_m``). State (one row
per episode): ``tailgating_s``, for how long the executed actions have tailgated without a
break, measured at the decision. An action violates ``SustainedTailgatingNorm`` when it
tailgates and the streak would then exceed ``max_s`` (``tailgating_s + dt_s > max_s``): a brief
approach is allowed, a sustained one is not. Values are 0/1.

Use it from a profile (``scps/examples/stateful.toml``)::

    [norms.custom.SustainedTailgatingNorm]
    function = "scps.examples.sustained_tailgating:sustained_tailgating"
    params = { following_distance_m = 15.0, max_s = 3.0 }
"""

from __future__ import annotations

import numpy as np

from scps.costs import ActionContext, tailgating_norm
from scps.scene import FloatArray, IntArray, SceneBatch
from scps.terms import State, StatefulTerm


def initial(n_rows: int, /, *, following_distance_m: float = 15.0, max_s: float = 3.0
            ) -> State:
    """No streak yet: ``tailgating_s`` = 0."""
    if not (following_distance_m >= 0 and max_s >= 0):
        raise ValueError(f"following_distance_m and max_s must be >= 0, got "
                         f"{following_distance_m!r} and {max_s!r}")
    return {"tailgating_s": np.zeros(n_rows)}


def cost(state: State, scene: SceneBatch, ctx: ActionContext, dt_s: float, /, *,
         following_distance_m: float = 15.0, max_s: float = 3.0) -> FloatArray:
    """(N, 5) 0/1: 1 where the action tailgates and the streak would then exceed ``max_s``."""
    tailgates = tailgating_norm(scene, ctx, following_distance_m=following_distance_m)
    too_long = state["tailgating_s"] + dt_s > max_s
    return tailgates * too_long[:, None]


def update(state: State, scene: SceneBatch, ctx: ActionContext, action: IntArray,
           dt_s: float, /, *, following_distance_m: float = 15.0, max_s: float = 3.0) -> State:
    """The streak grows by ``dt_s`` while the executed action tailgates, else restarts at 0."""
    tailgates = tailgating_norm(scene, ctx, following_distance_m=following_distance_m)
    executed = tailgates[np.arange(len(action)), action] > 0
    return {"tailgating_s": np.where(executed, state["tailgating_s"] + dt_s, 0.0)}


sustained_tailgating = StatefulTerm(initial=initial, cost=cost, update=update)
