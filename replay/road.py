"""The road of a replay, to scale, in a frame that follows the ego (Rerun ``/road/*`` entities).

x is metres ahead of the ego, y the world lateral coordinate (lane ``i`` centred at
``y = i * lane_width``, lane 0 on top as in highway-env). The road is drawn on the view's own
background, with mid-grey lane lines and colours from :mod:`record.logs.palette`, so that the marks
and the labels (which the viewer puts on a box of the theme's background) read the same in the
viewer's light and dark themes.

====================================  ==============  ==========================================
path                                  archetype       content
====================================  ==============  ==========================================
/road/lanes                           LineStrips2D    lane markings (edges thick, dividers thin)
/road/scale                           LineStrips2D    a metre scale below the road (static)
/road/scale/labels                    Points2D        its labels, every 20 m (static)
/road/vehicles                        Boxes2D         other vehicles, outlined, label speed m/s
/road/partner                         Boxes2D         a magenta frame around the front vehicle the
                                                      ego's TTC refers to
/road/partner/label                   Points2D        its speed, the TTC and the gap, under it
/road/ego                             Boxes2D         the ego, filled (green, red on a crash),
                                                      label its speed m/s
/road/manoeuvre/logged|replay         Arrows2D        the logged and the replayed action
/road/legend                          Points2D        names of the marks above (static)
====================================  ==============  ==========================================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from record.logs import palette
from record.sim.scenes import scenes_from_columns
from scps.costs import lane_neighbours
from scps.shaping import ShapeResult

#: highway-env's Vehicle.WIDTH (the log stores only the length)
VEHICLE_WIDTH_M = 2.0
#: extent of the drawn road around the ego, metres behind / ahead
ROAD_BEHIND_M = 30.0
ROAD_AHEAD_M = 90.0
#: the scale's tick spacing and label spacing, metres
TICK_M = 10.0
LABEL_M = 20.0
#: half thickness of the road's edge lines and of the lane dividers, metres
EDGE_RADIUS_M = 0.3
DIVIDER_RADIUS_M = 0.12
#: the partner's label sits this far under its frame, metres (where a box's own label goes),
#: and never closer to the drawn road's far end than about half its width, so it stays whole
PARTNER_LABEL_OFFSET_M = 1.3
PARTNER_LABEL_HALF_M = 14.0


#: (ahead m, lanes to the right) of each action's arrow, in ACTION_NAMES order
MANOEUVRE_ARROWS: tuple[tuple[float, int], ...] = ((16.0, -1), (16.0, 0), (16.0, 1), (28.0, 0),
                                                   (7.0, 0))


@dataclass(frozen=True)
class SceneIndex:
    """Where each step's vehicles sit in the ragged scene columns.

    Attributes:
        counts: (N,) vehicles per step.
        ego: (M,) bool, the entry is the step's ego (M = sum(counts)).
        ego_rows: (N,) index of each step's ego entry.
        step_of: (M,) step of each entry.
        partner_rows: (N,) index of the entry of each step's front neighbour in the ego's lane
            (the vehicle ``ttc_front`` refers to), -1 if there is none.
    """

    counts: NDArray[np.intp]
    ego: NDArray[np.bool_]
    ego_rows: NDArray[np.intp]
    step_of: NDArray[np.intp]
    partner_rows: NDArray[np.intp]


def scene_index(columns: Mapping[str, np.ndarray]) -> SceneIndex:
    """The :class:`SceneIndex` of N logged steps (``scene_*`` columns)."""
    counts = np.asarray(columns["scene_count"], dtype=np.intp)
    starts = np.cumsum(counts) - counts
    ego_rows = starts + np.asarray(columns["scene_ego"], dtype=np.intp)
    ego = np.zeros(int(counts.sum()), dtype=bool)
    ego[ego_rows] = True
    front = np.asarray(lane_neighbours(scenes_from_columns(columns)).front_index, dtype=np.intp)
    partner = np.where(front >= 0, starts + front, -1)
    return SceneIndex(counts, ego, ego_rows, np.repeat(np.arange(len(counts)), counts), partner)


def ttc_text(ttc_s: float) -> str:
    """``TTC 3.1 s`` (``TTC inf`` with no closing speed)."""
    return f"TTC {ttc_s:.1f} s" if np.isfinite(ttc_s) else "TTC inf"


def _half_sizes(columns: Mapping[str, np.ndarray], steps: NDArray[np.intp]) -> np.ndarray:
    """(len(steps), 2) half length and half width of the vehicles of the given steps."""
    half_length = 0.5 * np.asarray(columns["scene_vehicle_length_m"], dtype=np.float64)[steps]
    return np.column_stack([half_length, np.full(len(steps), 0.5 * VEHICLE_WIDTH_M)])


def _centers(columns: Mapping[str, np.ndarray], index: SceneIndex) -> np.ndarray:
    """(M, 2) vehicle centres in the ego frame."""
    x, y = np.asarray(columns["scene_x_m"]), np.asarray(columns["scene_y_m"])
    return np.column_stack([x - x[index.ego_rows][index.step_of], y])


def lane_markings(lanes_count: int, lane_width_m: float) -> tuple[np.ndarray, list[palette.Rgb],
                                                                    list[float]]:
    """The lane lines of one road in the ego frame.

    Returns:
        (lanes_count + 1, 2, 2) strips (two points each, at y = (i - 0.5) * width), their
        colours and their radii, metres (edges thicker than dividers).
    """
    ys = (np.arange(lanes_count + 1) - 0.5) * lane_width_m
    strips = np.stack([np.column_stack([[-ROAD_BEHIND_M, ROAD_AHEAD_M], [y, y]]) for y in ys])
    edge = [i in (0, lanes_count) for i in range(lanes_count + 1)]
    colors = [palette.ROAD_EDGE if e else palette.ROAD_DIVIDER for e in edge]
    return strips, colors, [EDGE_RADIUS_M if e else DIVIDER_RADIUS_M for e in edge]


def log_lanes(rec: rr.RecordingStream, times: list[rr.TimeColumn],
              columns: Mapping[str, np.ndarray]) -> None:
    """/road/lanes: one strip per lane line at every step (the road may differ per step). Each
    distinct road's markings are made once and repeated, as one array of strips."""
    lanes = np.asarray(columns["scene_lanes_count"], dtype=np.intp)
    widths = np.asarray(columns["scene_lane_width_m"], dtype=np.float64)
    roads, which = np.unique(np.column_stack([lanes, widths]), axis=0, return_inverse=True)
    markings = [lane_markings(int(n), float(w)) for n, w in roads.tolist()]
    road_of = which.ravel().tolist()
    strips = (np.concatenate([markings[r][0] for r in road_of]) if road_of
              else np.zeros((0, 2, 2))).astype(np.float32)  # Rerun stores float32
    colors = [color for r in road_of for color in markings[r][1]]
    radii = [radius for r in road_of for radius in markings[r][2]]
    rec.log("/road/lanes", rr.LineStrips2D.from_fields(draw_order=2.0), static=True)
    rec.send_columns("/road/lanes", indexes=times, columns=rr.LineStrips2D.columns(
        strips=strips, colors=colors, radii=radii).partition(lanes + 1))


def log_scale(rec: rr.RecordingStream, lanes_count: int, lane_width_m: float) -> None:
    """/road/scale: a baseline with a tick every 10 m and a label every 20 m, below the widest
    road (static)."""
    y = (lanes_count - 0.5) * lane_width_m + 1.5
    ticks = np.arange(-ROAD_BEHIND_M, ROAD_AHEAD_M + TICK_M / 2, TICK_M)
    tall = np.isclose(np.mod(ticks, LABEL_M), 0.0)
    strips = [[[-ROAD_BEHIND_M, y], [ROAD_AHEAD_M, y]]] + [
        [[t, y], [t, y + (1.2 if big else 0.6)]] for t, big in zip(ticks, tall, strict=True)]
    rec.log("/road/scale", rr.LineStrips2D(strips, radii=-1.0, colors=[palette.SCALE]),
            static=True)
    labelled = ticks[tall]
    rec.log("/road/scale/labels", rr.Points2D(
        np.column_stack([labelled, np.full(len(labelled), y + 2.4)]), radii=-0.5,
        colors=[palette.SCALE], labels=[f"{t:+.0f} m" if t else "0 m (ego)" for t in labelled],
        show_labels=True), static=True)


def log_vehicles(rec: rr.RecordingStream, times: list[rr.TimeColumn],
                 columns: Mapping[str, np.ndarray], index: SceneIndex) -> None:
    """/road/vehicles, /road/partner and /road/ego."""
    centers = _centers(columns, index)
    speed = np.asarray(columns["scene_speed_mps"])
    others = ~index.ego
    # the partner's speed goes into its own label (log_partner), in the same place
    labelled = others.copy()
    labelled[index.partner_rows[index.partner_rows >= 0]] = False
    rec.log("/road/vehicles", rr.Boxes2D.from_fields(colors=[palette.OTHER], radii=0.15,
                                                      draw_order=10.0), static=True)
    rec.send_columns("/road/vehicles", indexes=times, columns=rr.Boxes2D.columns(
        centers=centers[others], half_sizes=_half_sizes(columns, index.step_of[others]),
        labels=[f"{v:.1f}" if shown else "" for v, shown in zip(
            speed[others].tolist(), labelled[others].tolist(), strict=True)],
    ).partition(index.counts - 1))
    log_partner(rec, times, columns, index, centers)
    rows = np.arange(len(index.counts))
    half = _half_sizes(columns, rows)
    fill = 0.25 * VEHICLE_WIDTH_M  # outline half-thickness: half of the half width fills the box
    rec.log("/road/ego", rr.Boxes2D.from_fields(radii=fill, draw_order=20.0), static=True)
    rec.send_columns("/road/ego", indexes=times, columns=rr.Boxes2D.columns(
        centers=centers[index.ego_rows], half_sizes=half - fill,
        colors=np.where(np.asarray(columns["crashed"])[:, None], palette.CRASH, palette.EGO),
        labels=[f"{v:.1f}" for v in speed[index.ego_rows].tolist()],
    ))


def log_partner(rec: rr.RecordingStream, times: list[rr.TimeColumn],
                columns: Mapping[str, np.ndarray], index: SceneIndex,
                centers: np.ndarray) -> None:
    """/road/partner: a frame around the ego's front neighbour and, under it where the other
    vehicles show their speed, its speed, the ego's TTC and the gap (nothing at steps without
    one)."""
    has = index.partner_rows >= 0
    rows = index.partner_rows[has]
    length = np.asarray(columns["scene_vehicle_length_m"], dtype=np.float64)[has]
    gap = centers[rows, 0] - length
    ttc = np.asarray(columns["ttc_front"], dtype=np.float64)[has]
    counts = has.astype(np.intp)
    rec.log("/road/partner", rr.Boxes2D.from_fields(colors=[palette.PARTNER], radii=0.35,
                                                     draw_order=15.0), static=True)
    rec.send_columns("/road/partner", indexes=times, columns=rr.Boxes2D.columns(
        centers=centers[rows], half_sizes=_half_sizes(columns, np.flatnonzero(has)) + 0.6,
    ).partition(counts))
    rec.log("/road/partner/label", rr.Points2D.from_fields(
        colors=[palette.PARTNER], radii=-0.5, show_labels=True, draw_order=40.0), static=True)
    rec.send_columns("/road/partner/label", indexes=times, columns=rr.Points2D.columns(
        positions=np.column_stack([
            np.minimum(centers[rows, 0], ROAD_AHEAD_M - PARTNER_LABEL_HALF_M),
            centers[rows, 1] + 0.5 * VEHICLE_WIDTH_M + PARTNER_LABEL_OFFSET_M]),
        labels=[f"{v:.1f} · {ttc_text(t)} · gap {g:.1f} m" for v, t, g in zip(
            np.asarray(columns["scene_speed_mps"])[rows].tolist(), ttc.tolist(), gap.tolist(),
            strict=True)],
    ).partition(counts))


def log_legend(rec: rr.RecordingStream) -> None:
    """/road/legend: what the ego colour, the magenta frame and the two arrows mean (static),
    above the road."""
    names = {"ego (red: crashed)": palette.EGO, "TTC partner": palette.PARTNER,
             "logged action": palette.LOGGED, "replay's action": palette.REPLAY}
    x = -0.5 * ROAD_BEHIND_M + 27.0 * np.arange(len(names))
    rec.log("/road/legend", rr.Points2D(
        np.column_stack([x, np.full(len(names), -5.0)]), radii=-5.0, colors=list(names.values()),
        labels=list(names), show_labels=True), static=True)


def manoeuvre_vectors(actions: NDArray[np.intp], lane_width_m: np.ndarray) -> np.ndarray:
    """(N, 2) arrow vectors of the given actions (see :data:`MANOEUVRE_ARROWS`)."""
    table = np.asarray(MANOEUVRE_ARROWS, dtype=np.float64)[actions]
    return np.column_stack([table[:, 0], table[:, 1] * lane_width_m])


def log_manoeuvres(rec: rr.RecordingStream, times: list[rr.TimeColumn],
                   columns: Mapping[str, np.ndarray], index: SceneIndex,
                   result: ShapeResult) -> None:
    """/road/manoeuvre/logged and /replay: arrows from the ego's front, the logged action just
    above the ego's centre line and the replay's arg-max just below."""
    y_ego = np.asarray(columns["scene_y_m"], dtype=np.float64)[index.ego_rows]
    front = 0.5 * np.asarray(columns["scene_vehicle_length_m"], dtype=np.float64)
    width = np.asarray(columns["scene_lane_width_m"], dtype=np.float64)
    chosen = {"logged": np.asarray(columns["action"], dtype=np.intp),
              "replay": np.argmax(np.asarray(result.probs), axis=1)}
    for (name, actions), offset, color in zip(chosen.items(), (-0.45, 0.45),
                                              (palette.LOGGED, palette.REPLAY), strict=True):
        path = f"/road/manoeuvre/{name}"
        rec.log(path, rr.Arrows2D.from_fields(colors=[color], radii=0.3, draw_order=30.0),
                static=True)
        rec.send_columns(path, indexes=times, columns=rr.Arrows2D.columns(
            origins=np.column_stack([front, y_ego + offset]),
            vectors=manoeuvre_vectors(actions, width)))
