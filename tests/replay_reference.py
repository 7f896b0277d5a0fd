"""The per-step decision text of ``scps replay`` as it was first written, kept as the reference
of the batched path in :mod:`replay.decision`.

Each step's text is computed from scratch for that step alone, with scalar indexing and no
shared precomputation (the first version rebuilt every step's marks for each step, which made
``scps replay --save`` quadratic in the log's length). The tests check that the batched
:func:`replay.decision.step_tables` and :func:`replay.decision.action_labels` give exactly these
strings and colours.
"""

from __future__ import annotations

import math

import numpy as np

from record.logs import palette
from replay.decision import LANE_CHANGE_PREFIX, LANE_CHANGE_SHORT, _short
from replay.reshape import Replay
from scps.costs import ACTION_NAMES, NUM_ACTIONS
from scps.shaping import Branch


def reference_marks(replay: Replay, row: int) -> list[list[str]]:
    """The marks of every action of one step: ``logged``, ``replay``, ``base max``, ``unsafe``."""
    logged = int(replay.columns["action"][row])
    chosen = int(np.argmax(np.asarray(replay.result.probs)[row]))
    base_max = int(np.argmax(np.asarray(replay.columns["probs_base"])[row]))
    unsafe = np.asarray(replay.costs.violation)[row] > 0
    return [[mark for mark, on in (("logged", logged == a), ("replay", chosen == a),
                                   ("base max", base_max == a), ("unsafe", bool(unsafe[a])))
             if on] for a in range(NUM_ACTIONS)]


def reference_labels(replay: Replay, row: int) -> list[str]:
    """The five action labels of one step under the bar chart (name, then the marks)."""
    return [ACTION_NAMES[action] + ("\n" + " · ".join(tags) if tags else "")
            for action, tags in enumerate(reference_marks(replay, row))]


def reference_colors(replay: Replay, row: int) -> list[palette.Rgb]:
    """The colours of the five labels: red if unsafe, orange if the replay chose it, else the
    axis colour."""
    return [palette.UNSAFE if "unsafe" in tags else palette.REPLAY if "replay" in tags
            else palette.AXIS for tags in reference_marks(replay, row)]


def _number(value: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(value) else f"{value:.{digits}f}"


def reference_table(replay: Replay, row: int, where: str) -> str:
    """The markdown table of one step, computed from scratch for that step."""
    columns, result, costs = replay.columns, replay.result, replay.costs
    logged = int(columns["action"][row])
    chosen = int(np.argmax(result.probs[row]))
    branch = Branch(int(np.asarray(result.branch)[row])).name
    verdict = ("**changed**: logged " f"{ACTION_NAMES[logged]} → replay {ACTION_NAMES[chosen]}"
               if logged != chosen else f"unchanged: {ACTION_NAMES[logged]}")
    lines = [
        f"**{where}** · branch **{branch}** · {verdict}",
        "",
        f"β logged {_number(float(columns['beta'][row]))}, replay "
        f"{_number(float(np.asarray(result.beta)[row]))} · KL logged "
        f"{_number(float(columns['kl'][row]), 3)}, replay "
        f"{_number(float(np.asarray(result.kl)[row]), 3)} nats",
        "",
        f"| action | p shaped | p replay | φ | constraints ✗ | norms violated "
        f"({LANE_CHANGE_SHORT} = {LANE_CHANGE_PREFIX}) |",
        "|---|---:|---:|---:|---|---|",
    ]
    shaped = np.asarray(columns["probs_shaped"], dtype=np.float64)
    new = np.asarray(result.probs, dtype=np.float64)
    for action, tags in enumerate(reference_marks(replay, row)):
        constraints = [_short(name) for name, values in costs.constraints.items()
                       if values[row, action] > 0]
        norms = [_short(name) for name, values in costs.norms.items() if values[row, action] > 0]
        name = ACTION_NAMES[action] + "".join(
            f" ({tag})" for tag in tags if tag in ("logged", "replay"))
        lines.append(f"| {name} | {shaped[row, action]:.2f} | "
                     f"{new[row, action]:.2f} | {costs.cost[row, action]:.2f} | "
                     f"{'✗ ' + ', '.join(constraints) if constraints else '–'} | "
                     f"{', '.join(norms) or '–'} |")
    return "\n".join(lines)
