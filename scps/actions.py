"""highway-env's five discrete meta-actions: their indices and names, in action order.

The bottom of the core: every (N, 5) array of :mod:`scps` has one column per action in this
order. :mod:`scps.costs` re-exports these names.
"""

from __future__ import annotations

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4
ACTION_NAMES: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
NUM_ACTIONS = len(ACTION_NAMES)
LANE_CHANGE_ACTIONS: tuple[int, ...] = (LANE_LEFT, LANE_RIGHT)
