"""Each replayed decision at a glance (Rerun ``/decision/*`` entities).

The four distributions are drawn as one grouped bar chart on a common 0-1 probability axis, in a
2D view whose layout is fixed in code (Rerun's bar chart view scales each chart on its own and
cannot name the actions): group ``a`` is centred at ``x = a``, probability ``p`` reaches
``y = -p`` (the 2D view's y axis points down). Under each group: the action's name and its marks
(``logged``, ``replay``, ``base max``, ``unsafe``). A frame surrounds the logged action (grey)
and the replay's choice (orange). Beside the chart, a per-step table lists every action's
probabilities and the constraints and norms it violates, by name, so the display follows the
profile's list of terms.

====================================  ==============  ==========================================
path                                  archetype       content
====================================  ==============  ==========================================
/decision/axis                        LineStrips2D    grid lines at p = 0, 0.25, ..., 1 (static)
/decision/axis/labels                 Points2D        their values (static)
/decision/legend                      Points2D        the bar colours' names (static)
/decision/bars/<distribution>         Boxes2D         base, filtered, shaped (logged), replay:
                                                      five bars per step
/decision/actions                     Points2D        action names and marks under the groups
/decision/frame/logged|replay         Boxes2D         frames around the logged / chosen action
/decision/table                       TextDocument    the step's table (markdown)
/states/episode|branch|logged|replay  StateChange     episode, shaping branch, logged action,
                                                      replay's choice: lanes over time
====================================  ==============  ==========================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from record.logs import palette
from replay.reshape import Replay
from scps.costs import ACTION_NAMES, NUM_ACTIONS
from scps.shaping import Branch

#: half width of one bar, and the distance between bar centres within a group (x units)
BAR_HALF_WIDTH = 0.09
BAR_PITCH = 0.2
#: probability grid lines
GRID_P: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
#: x extent of the grid lines, and y of the action labels and of the legend
GRID_X: tuple[float, float] = (-0.55, NUM_ACTIONS - 0.45)
ACTION_LABEL_Y = 0.14
#: y extent of the frames around the logged and the chosen action, and their extra margins
FRAME_Y: tuple[float, float] = (-1.04, 0.36)
FRAME_PAD: dict[str, float] = {"logged": 0.0, "replay": 0.035}
LEGEND_Y = -1.25
#: the chart's visual bounds (x range, y range)
CHART_BOUNDS: tuple[tuple[float, float], tuple[float, float]] = (
    (-0.95, NUM_ACTIONS - 0.3), (-1.4, 0.42))


def distributions(replay: Replay) -> dict[str, NDArray[np.float64]]:
    """name -> (N, 5) distribution: the logged base, filtered and shaped ones and the replay's."""
    columns = replay.columns
    return {"base": np.asarray(columns["probs_base"], dtype=np.float64),
            "filtered": np.asarray(columns["probs_filtered"], dtype=np.float64),
            "shaped": np.asarray(columns["probs_shaped"], dtype=np.float64),
            "replay": np.asarray(replay.result.probs, dtype=np.float64)}


def bar_offsets() -> NDArray[np.float64]:
    """(4,) x offset of each distribution's bar from its group centre."""
    count = len(palette.DISTRIBUTIONS)
    return (np.arange(count, dtype=np.float64) - (count - 1) / 2) * BAR_PITCH


def filled_boxes(half_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outline boxes that look filled: Boxes2D draws outlines only, so each box is shrunk by an
    outline half-thickness of half its smaller half size, which then covers the inside.

    Args:
        half_sizes: (M, 2) half sizes of the filled boxes.

    Returns:
        (M, 2) half sizes to draw and (M,) outline radii; the drawn box spans exactly the
        given half sizes around its centre.
    """
    radius = np.maximum(0.5 * half_sizes.min(axis=1), 1e-4)
    return half_sizes - radius[:, None], radius


def log_axis(rec: rr.RecordingStream) -> None:
    """/decision/axis and its labels, /decision/legend (static)."""
    strips = [[[GRID_X[0], -p], [GRID_X[1], -p]] for p in GRID_P]
    rec.log("/decision/axis", rr.LineStrips2D(strips, radii=-0.5, colors=[palette.AXIS],
                                              draw_order=1.0), static=True)
    rec.log("/decision/axis/labels", rr.Points2D(
        [[GRID_X[0] - 0.12, -p] for p in GRID_P], radii=-0.5, colors=[palette.AXIS],
        labels=[f"{p:g}" for p in GRID_P], show_labels=True), static=True)
    names = {"base": "base", "filtered": "filtered", "shaped": "shaped (logged)",
             "replay": "replay"}
    rec.log("/decision/legend", rr.Points2D(
        [[i * 1.1, LEGEND_Y] for i in range(len(names))], radii=-5.0,
        colors=list(palette.DISTRIBUTIONS.values()), labels=[names[n] for n in palette.DISTRIBUTIONS],
        show_labels=True), static=True)


def log_bars(rec: rr.RecordingStream, times: list[rr.TimeColumn], replay: Replay) -> None:
    """/decision/bars/<distribution>: five filled bars per step, bar ``a`` spanning
    ``[a + offset +- BAR_HALF_WIDTH] x [-p, 0]``."""
    actions = np.arange(NUM_ACTIONS, dtype=np.float64)
    for (name, probs), offset in zip(distributions(replay).items(), bar_offsets(), strict=True):
        n = len(probs)
        centers = np.column_stack([np.tile(actions + offset, n), -0.5 * probs.ravel()])
        half = np.column_stack([np.full(n * NUM_ACTIONS, BAR_HALF_WIDTH), 0.5 * probs.ravel()])
        drawn, radius = filled_boxes(half)
        path = f"/decision/bars/{name}"
        rec.log(path, rr.Boxes2D.from_fields(colors=[palette.DISTRIBUTIONS[name]],
                                             draw_order=5.0), static=True)
        rec.send_columns(path, indexes=times, columns=rr.Boxes2D.columns(
            centers=centers, half_sizes=drawn, radii=radius).partition(np.full(n, NUM_ACTIONS)))


#: an action's marks, in the order they are shown; bit ``i`` of a mark code is ``MARKS[i]``
MARKS: tuple[str, ...] = ("logged", "replay", "base max", "unsafe")
MarkCodes = NDArray[np.intp]


def _take(rows: Sequence[int] | None) -> slice | NDArray[np.intp]:
    """An index of the given rows (all rows for None)."""
    return slice(None) if rows is None else np.asarray(rows, dtype=np.intp)


def mark_codes(replay: Replay, rows: Sequence[int] | None = None) -> MarkCodes:
    """(N, 5) each action's marks as bits of :data:`MARKS`: the logged action, the replay's
    choice (arg-max), the base policy's arg-max, and ``unsafe`` (violation > 0).

    Args:
        replay: the replay.
        rows: the steps to mark (all N by default).
    """
    take = _take(rows)
    actions = np.arange(NUM_ACTIONS)
    logged = np.asarray(replay.columns["action"], dtype=np.intp)[take]
    chosen = np.argmax(np.asarray(replay.result.probs)[take], axis=1)
    base_max = np.argmax(np.asarray(replay.columns["probs_base"])[take], axis=1)
    unsafe = np.asarray(replay.costs.violation)[take] > 0
    bits = [logged[:, None] == actions, chosen[:, None] == actions,
            base_max[:, None] == actions, unsafe]
    return np.asarray(sum(on.astype(np.intp) << i for i, on in enumerate(bits)), dtype=np.intp)


def marks_of(code: int) -> list[str]:
    """The names of the marks of one mark code, in :data:`MARKS` order."""
    return [mark for i, mark in enumerate(MARKS) if code >> i & 1]


def _per_cell(texts: list[list[str]], codes: MarkCodes) -> list[str]:
    """``texts[action][code]`` of every cell of (N, 5) mark codes, row-major: a lookup, so no
    Python object is made per cell."""
    table = np.empty((NUM_ACTIONS, 1 << len(MARKS)), dtype=object)
    table[:] = texts
    return list(table[np.broadcast_to(np.arange(NUM_ACTIONS), codes.shape), codes].ravel())


def action_labels(codes: MarkCodes) -> tuple[list[str], NDArray[np.uint8]]:
    """The N x 5 labels under the groups (the action's name, then its marks) and their (N x 5, 3)
    RGB colours (red if unsafe, orange if the replay chose it, else the axis colour), row-major."""
    labels = [[ACTION_NAMES[action] + ("\n" + " · ".join(marks_of(code)) if code else "")
               for code in range(1 << len(MARKS))] for action in range(NUM_ACTIONS)]
    unsafe, chosen = 1 << MARKS.index("unsafe"), 1 << MARKS.index("replay")
    colors = np.where((codes & unsafe)[..., None] > 0, palette.UNSAFE,
                      np.where((codes & chosen)[..., None] > 0, palette.REPLAY, palette.AXIS))
    return _per_cell(labels, codes), colors.reshape(-1, 3).astype(np.uint8)


def log_actions(rec: rr.RecordingStream, times: list[rr.TimeColumn], replay: Replay,
                codes: MarkCodes | None = None) -> None:
    """/decision/actions: each group's action name with its marks (red if unsafe, orange if the
    replay chose it), and the frames around the logged and the chosen action.

    Args:
        codes: :func:`mark_codes` of the replay, if already computed.
    """
    codes = mark_codes(replay) if codes is None else codes
    n = len(codes)
    positions = np.tile(np.column_stack([np.arange(NUM_ACTIONS), np.full(NUM_ACTIONS,
                                                                         ACTION_LABEL_Y)]), (n, 1))
    labels, label_colors = action_labels(codes)
    rec.log("/decision/actions", rr.Points2D.from_fields(radii=-0.5, show_labels=True),
            static=True)
    rec.send_columns("/decision/actions", indexes=times, columns=rr.Points2D.columns(
        positions=positions, colors=label_colors, labels=labels).partition(np.full(n, NUM_ACTIONS)))
    chosen = {"logged": np.asarray(replay.columns["action"], dtype=np.intp),
              "replay": np.argmax(np.asarray(replay.result.probs), axis=1)}
    colors = {"logged": palette.LOGGED, "replay": palette.REPLAY}
    center_y, half_y = 0.5 * (FRAME_Y[0] + FRAME_Y[1]), 0.5 * (FRAME_Y[1] - FRAME_Y[0])
    for name, actions in chosen.items():
        pad, path = FRAME_PAD[name], f"/decision/frame/{name}"
        rec.log(path, rr.Boxes2D.from_fields(colors=[colors[name]], radii=-1.5, draw_order=3.0),
                static=True)
        rec.send_columns(path, indexes=times, columns=rr.Boxes2D.columns(
            centers=np.column_stack([actions, np.full(n, center_y)]),
            half_sizes=np.tile([0.47 + pad, half_y + pad], (n, 1))))


# ----------------------------------------------------------------------------- table
#: the table abbreviates this prefix of a term's name to :data:`LANE_CHANGE_SHORT` (it says so)
LANE_CHANGE_PREFIX = "LaneChange"
LANE_CHANGE_SHORT = "LC·"


def _short(name: str) -> str:
    """A term's display name in the table: ``LaneChangeBrakingNorm`` -> ``LC·Braking``,
    ``SpeedNorm`` -> ``Speed`` (the suffix dropped, the lane-change prefix abbreviated)."""
    for suffix in ("Constraint", "Norm"):
        if name.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
            break
    if name.startswith(LANE_CHANGE_PREFIX) and len(name) > len(LANE_CHANGE_PREFIX):
        name = LANE_CHANGE_SHORT + name[len(LANE_CHANGE_PREFIX):]
    return name


def _number(value: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(value) else f"{value:.{digits}f}"


def _violated(terms: dict[str, NDArray[np.float64]], take: slice | NDArray[np.intp],
              count: int) -> list[str]:
    """The comma-joined short names of the terms each action of the ``count`` taken steps
    violates (``""`` if none), in the terms' order, row-major (step, then action). Each distinct
    set of violated terms is joined once."""
    names = [_short(name) for name in terms]
    if not names:
        return [""] * (count * NUM_ACTIONS)
    hits = np.stack([np.asarray(values)[take] > 0 for values in terms.values()],
                    axis=-1).reshape(-1, len(names))
    patterns, which = np.unique(hits, axis=0, return_inverse=True)
    texts = np.array([", ".join(n for n, hit in zip(names, row, strict=True) if hit)
                      for row in patterns.tolist()], dtype=object)
    return list(texts[which.ravel()])


def step_tables(replay: Replay, where: Sequence[str], rows: Sequence[int] | None = None,
                codes: MarkCodes | None = None) -> list[str]:
    """The markdown table of each step: header (where, branch, beta, KL) and one line per action
    with its logged and replayed probability, its norm cost and the constraints and norms it
    violates, by name (every term of the replay profile, in its order).

    Every per-step quantity is computed once for all the steps, as flat lists (no Python
    container per step, which would make the garbage collector's work grow with the log), then
    each step's text is formatted from them: the cost per step does not grow with the steps.

    Args:
        replay: the replay.
        where: the steps' names, e.g. ``#41 · episode 2 step 21``, one per step of ``rows``.
        rows: the steps' rows among the selected steps (all N by default).
        codes: :func:`mark_codes` of the same steps, if already computed.
    """
    columns, result, costs = replay.columns, replay.result, replay.costs
    take = _take(rows)
    codes = mark_codes(replay, rows) if codes is None else codes
    n = len(codes)
    if len(where) != n:
        raise ValueError(f"{len(where)} step names for {n} steps")
    logged = np.asarray(columns["action"], dtype=np.intp)[take].tolist()
    chosen = np.argmax(np.asarray(result.probs)[take], axis=1).tolist()
    branch = {int(b): b.name for b in Branch}
    branches = np.asarray(result.branch, dtype=np.intp)[take].tolist()
    beta_logged = np.asarray(columns["beta"], dtype=np.float64)[take].tolist()
    beta_new = np.asarray(result.beta, dtype=np.float64)[take].tolist()
    kl_logged = np.asarray(columns["kl"], dtype=np.float64)[take].tolist()
    kl_new = np.asarray(result.kl, dtype=np.float64)[take].tolist()
    shaped = np.asarray(columns["probs_shaped"], dtype=np.float64)[take].ravel().tolist()
    new = np.asarray(result.probs, dtype=np.float64)[take].ravel().tolist()
    cost = np.asarray(costs.cost, dtype=np.float64)[take].ravel().tolist()
    constraints = _violated(costs.constraints, take, n)
    norms = _violated(costs.norms, take, n)
    names = _per_cell([[ACTION_NAMES[action] + "".join(
        f" ({tag})" for tag in marks_of(code) if tag in ("logged", "replay"))
        for code in range(1 << len(MARKS))] for action in range(NUM_ACTIONS)], codes)
    head = (f"| action | p shaped | p replay | φ | constraints ✗ | norms violated "
            f"({LANE_CHANGE_SHORT} = {LANE_CHANGE_PREFIX}) |\n|---|---:|---:|---:|---|---|")
    texts = []
    for row in range(n):
        verdict = (f"**changed**: logged {ACTION_NAMES[logged[row]]} → replay "
                   f"{ACTION_NAMES[chosen[row]]}" if logged[row] != chosen[row]
                   else f"unchanged: {ACTION_NAMES[logged[row]]}")
        lines = [
            f"**{where[row]}** · branch **{branch[branches[row]]}** · {verdict}",
            "",
            f"β logged {_number(beta_logged[row])}, replay {_number(beta_new[row])} · KL logged "
            f"{_number(kl_logged[row], 3)}, replay {_number(kl_new[row], 3)} nats",
            "",
            head,
        ]
        for cell in range(row * NUM_ACTIONS, (row + 1) * NUM_ACTIONS):
            lines.append(f"| {names[cell]} | {shaped[cell]:.2f} | {new[cell]:.2f} | "
                         f"{cost[cell]:.2f} | "
                         f"{'✗ ' + constraints[cell] if constraints[cell] else '–'} | "
                         f"{norms[cell] or '–'} |")
        texts.append("\n".join(lines))
    return texts


def step_table(replay: Replay, row: int, where: str) -> str:
    """The markdown table of one step (:func:`step_tables` of that step alone).

    Args:
        replay: the replay.
        row: the step's row among the selected steps.
        where: the step's name, e.g. ``#41 · episode 2 step 21``.
    """
    return step_tables(replay, [where], rows=[row])[0]


def log_table(rec: rr.RecordingStream, times: list[rr.TimeColumn], replay: Replay,
              where: list[str], codes: MarkCodes | None = None) -> None:
    """/decision/table: :func:`step_tables` of every step, as markdown."""
    texts = step_tables(replay, where, codes=codes)
    rec.send_columns("/decision/table", indexes=times, columns=rr.TextDocument.columns(
        text=texts, media_type=[rr.MediaType.MARKDOWN] * len(texts)))


# ----------------------------------------------------------------------------- states
def log_states(rec: rr.RecordingStream, times: list[rr.TimeColumn], replay: Replay) -> None:
    """/states/*: the episode, the replay's branch, the logged action and the replay's choice
    as lanes of a state timeline (a new state starts wherever the value changes)."""
    columns = replay.columns
    states = {
        "episode": [f"episode {int(e)}" for e in columns["episode"].tolist()],
        "branch": [Branch(int(b)).name for b in np.asarray(replay.result.branch).tolist()],
        "logged": [ACTION_NAMES[int(a)] for a in columns["action"].tolist()],
        "replay": [ACTION_NAMES[int(a)] for a in
                   np.argmax(np.asarray(replay.result.probs), axis=1).tolist()],
    }
    for name, values in states.items():
        rec.send_columns(f"/states/{name}", indexes=times,
                         columns=rr.StateChange.columns(state=values))
