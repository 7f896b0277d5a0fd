"""A replay as a Rerun recording that explains each decision at a glance.

Written in the style of Rerun's examples: :func:`log_replay` is the ``main()``-like entry that
calls one ``log_<thing>()`` function per entity, and :func:`replay_blueprint` declares the
default layout in code. Everything goes through ``send_columns``, whole columns at once.

The layout (left to right): the road to scale (:mod:`replay.road`) above the four distributions
on one 0-1 axis with the logged and the chosen action framed and the per-step table of
violations (:mod:`replay.decision`), the events and a state timeline (episode, branch, logged and
replayed action); on the right the time series, each on a fixed range, broken at every episode
boundary.

Timelines:

* ``step`` (sequence): the global index of a step among the *selected* steps, 0..N-1 in log
  order, so episodes follow each other on one axis (episode 3 of a ``--episodes 1,3`` replay
  starts right after the last step of episode 1). Events and tables name a step
  ``#<step> · episode E step S``.
* ``sim_time`` (duration): simulated time with the selected episodes laid end to end: each
  episode starts one policy period after the previous one's last step.

Entities besides ``/road`` and ``/decision`` (N selected steps):

====================================  ==============  ==========================================
path                                  archetype       content
====================================  ==============  ==========================================
/series/ttc/front                     Scalars         ego front TTC, s (NaN where infinite)
/series/ttc/<threshold>               Scalars         the profile's TTC thresholds, s
/series/speed                         Scalars         ego speed, m/s
/series/norm_cost/logged|replay       Scalars         norm cost phi of the logged action and of
                                                      the replay's choice (replay profile)
/series/norms/<Norm>                  Scalars         each norm's cost of the logged action
                                                      (replay profile), one series per norm of
                                                      the profile, custom norms by name
/series/expected_cost/logged|replay   Scalars         sum_a p(a) cost(a), replay profile's costs
/series/kl/logged|replay              Scalars         KL(final || filtered), nats
/series/kl/budget                     Scalars         the replay's delta (adaptive only)
/series/beta/logged|replay            Scalars         beta (NaN: not solved / not fixed)
/events                               TextLog         episode starts (EPISODE), crashes (ERROR),
                                                      changed decisions (INFO)
recording properties ``log``          AnyValues       the log's ``scps.run`` metadata
recording properties ``replay``       AnyValues       the replay settings and selection
====================================  ==============  ==========================================

Every series holds one extra NaN row at the first step of each episode but the first, logged
before that step's value: Rerun breaks a line at NaN, so no line joins two episodes.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from record.logs import palette
from replay import decision, road
from replay.reshape import Replay
from replay.selection import format_episodes
from replay.sinks import APP_ID, new_recording
from replay.summary import expected_cost
from scps.costs import ACTION_NAMES
from scps.shaping import Branch

__all__ = ["APP_ID", "application_id", "log_replay", "new_recording", "replay_blueprint",
           "blueprint_for"]

#: the TTC plot's fixed range, s (larger TTCs leave the plot instead of flattening it)
TTC_RANGE_S: tuple[float, float] = (0.0, 10.0)
#: speed ranges are rounded out to multiples of this, m/s
SPEED_STEP_MPS = 5.0


@dataclass(frozen=True)
class Timelines:
    """Index values of the N selected steps on both timelines.

    Attributes:
        step: (N,) global step index 0..N-1.
        sim_time_s: (N,) simulated time with episodes laid end to end, seconds.
    """

    step: NDArray[np.int64]
    sim_time_s: NDArray[np.float64]

    def columns(self, rows: NDArray[np.intp] | None = None) -> list[rr.TimeColumn]:
        """Both timelines as ``send_columns`` indexes, for all steps or the given rows."""
        step, sim_time = (self.step, self.sim_time_s) if rows is None \
            else (self.step[rows], self.sim_time_s[rows])
        return [rr.TimeColumn("step", sequence=step), rr.TimeColumn("sim_time", duration=sim_time)]


def policy_period_s(sim_time_s: np.ndarray, episode: np.ndarray) -> float:
    """The time between two policy steps: the median step-to-step increase within episodes,
    1 s if no episode has two steps."""
    same = episode[1:] == episode[:-1]
    steps = np.diff(sim_time_s)[same]
    steps = steps[steps > 0]
    return float(np.median(steps)) if steps.size else 1.0


def timelines(columns: Mapping[str, np.ndarray]) -> Timelines:
    """Both timelines of the selected steps (see the module docstring).

    Args:
        columns: log step columns of N steps in log order (``episode``, ``sim_time_s``).
    """
    episode, sim_time = columns["episode"], np.asarray(columns["sim_time_s"], dtype=np.float64)
    starts = np.flatnonzero(np.concatenate([[True], episode[1:] != episode[:-1]]))
    lengths = np.diff(np.append(starts, len(episode)))
    period = policy_period_s(sim_time, episode)
    durations = sim_time[starts + lengths - 1] - sim_time[starts] + period
    offsets = np.concatenate([[0.0], np.cumsum(durations)[:-1]]) - sim_time[starts]
    return Timelines(np.arange(len(episode), dtype=np.int64),
                     sim_time + np.repeat(offsets, lengths))


# ----------------------------------------------------------------------------- properties
def log_properties(rec: rr.RecordingStream, metadata: Mapping[str, str], replay: Replay,
                   log_path: Path) -> None:
    """The log's ``scps.run`` metadata and the replay settings as recording properties
    (strings; non-string settings JSON-encoded)."""
    rec.send_recording_name(f"replay of {log_path.name}")
    settings: dict[str, Any] = {
        **replay.settings.to_dict(),
        "episodes": format_episodes(replay.columns["episode"].tolist()),
        "steps": len(replay.base),
        "costs": "recomputed from the scenes" if replay.costs.recomputed else "as logged",
    }
    rec.send_property("log", rr.AnyValues(**_as_text({"path": str(log_path), **metadata})))
    rec.send_property("replay", rr.AnyValues(**_as_text(settings)))


def _as_text(values: Mapping[str, Any]) -> dict[str, Any]:
    """Every value as a string, JSON for non-strings (as in the log's metadata): Rerun gives a
    component name one type, and both properties share names such as ``delta``."""
    return {key: value if isinstance(value, str) else json.dumps(value)
            for key, value in values.items()}



def episode_starts(columns: Mapping[str, np.ndarray]) -> NDArray[np.intp]:
    """(E,) row of the first step of each selected episode (row 0 first)."""
    episode = np.asarray(columns["episode"])
    return np.flatnonzero(np.concatenate([[True], episode[1:] != episode[:-1]]))


def where(columns: Mapping[str, np.ndarray], row: int) -> str:
    """A step's name on the step timeline and in its episode: ``#41 · episode 2 step 21``."""
    return f"#{row} · episode {int(columns['episode'][row])} step {int(columns['step'][row])}"


def step_names(columns: Mapping[str, np.ndarray]) -> list[str]:
    """:func:`where` of every step, in one pass."""
    episodes = np.asarray(columns["episode"]).tolist()
    steps = np.asarray(columns["step"]).tolist()
    return [f"#{row} · episode {int(e)} step {int(s)}"
            for row, (e, s) in enumerate(zip(episodes, steps, strict=True))]


# ----------------------------------------------------------------------------- time series
def with_breaks(times: Timelines, starts: NDArray[np.intp],
                values: np.ndarray) -> tuple[list[rr.TimeColumn], np.ndarray]:
    """The series' time columns and values with a NaN row before the first step of each episode
    but the first (at the same time), so that Rerun breaks the line there."""
    values = np.asarray(values, dtype=np.float64)
    breaks = starts[1:]
    rows = np.sort(np.concatenate([np.arange(len(values)), breaks]), kind="stable")
    padded = values[rows]
    first = np.searchsorted(rows, breaks, side="left")  # the inserted row comes first
    padded[first] = np.nan
    return times.columns(rows), padded


def log_series(rec: rr.RecordingStream, times: Timelines, starts: NDArray[np.intp], path: str,
               values: np.ndarray, name: str, color: palette.Rgb) -> None:
    """One Scalars series at ``path`` (whole column at once, broken between episodes), styled by
    a static SeriesLines."""
    rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)
    indexes, padded = with_breaks(times, starts, values)
    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=padded))


def chosen_actions(replay: Replay) -> dict[str, NDArray[np.intp]]:
    """The logged action and the replay's arg-max of every step."""
    return {"logged": np.asarray(replay.columns["action"], dtype=np.intp),
            "replay": np.argmax(np.asarray(replay.result.probs), axis=1)}


def comparisons(replay: Replay) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """quantity -> (logged, replay) (N,) series: norm cost of the action, expected norm cost,
    KL and beta."""
    cost = np.asarray(replay.costs.cost)
    rows = np.arange(len(cost))
    chosen = chosen_actions(replay)
    return {
        "norm_cost": (cost[rows, chosen["logged"]], cost[rows, chosen["replay"]]),
        "expected_cost": (expected_cost(replay.columns["probs_shaped"], cost),
                          expected_cost(np.asarray(replay.result.probs), cost)),
        "kl": (np.asarray(replay.columns["kl"]), np.asarray(replay.result.kl)),
        "beta": (np.asarray(replay.columns["beta"]), np.asarray(replay.result.beta)),
    }


def log_comparisons(rec: rr.RecordingStream, times: Timelines, starts: NDArray[np.intp],
                    replay: Replay) -> None:
    """/series/{norm_cost,expected_cost,kl,beta}/{logged,replay} and /series/kl/budget."""
    for quantity, (logged, new) in comparisons(replay).items():
        log_series(rec, times, starts, f"/series/{quantity}/logged", logged,
                   f"{quantity} logged", palette.LOGGED)
        log_series(rec, times, starts, f"/series/{quantity}/replay", new, f"{quantity} replay",
                   palette.REPLAY)
    if replay.settings.method == "adaptive":
        log_series(rec, times, starts, "/series/kl/budget",
                   np.full(len(times.step), replay.settings.delta), "budget δ", palette.BUDGET)


def log_norms(rec: rr.RecordingStream, times: Timelines, starts: NDArray[np.intp],
              replay: Replay) -> None:
    """/series/norms/<Norm>: each norm's cost of the logged action (replay profile), one series
    per norm in the profile's order, custom norms by their own names."""
    rows = np.arange(len(times.step))
    action = np.asarray(replay.columns["action"], dtype=np.intp)
    for index, (name, values) in enumerate(replay.costs.norms.items()):
        log_series(rec, times, starts, f"/series/norms/{name}", values[rows, action], name,
                   palette.NORMS[index % len(palette.NORMS)])


def ttc_thresholds(replay: Replay) -> dict[str, float]:
    """The replay profile's TTC thresholds, s, by series name."""
    profile = replay.settings.profile
    return {"min_ttc_s": float(profile.min_ttc_s),
            "collision_ttc_s": float(profile.collision_ttc_s)}


def log_ego_state(rec: rr.RecordingStream, times: Timelines, starts: NDArray[np.intp],
                  replay: Replay) -> None:
    """/series/speed, /series/ttc/front (infinite TTC logged as NaN: a gap in the plot) and the
    profile's TTC thresholds."""
    columns = replay.columns
    ttc = np.asarray(columns["ttc_front"], dtype=np.float64)
    log_series(rec, times, starts, "/series/speed", columns["speed"], "speed (m/s)", palette.EGO)
    log_series(rec, times, starts, "/series/ttc/front", np.where(np.isfinite(ttc), ttc, np.nan),
               "front TTC (s)", palette.EGO)
    for name, value in ttc_thresholds(replay).items():
        log_series(rec, times, starts, f"/series/ttc/{name}", np.full(len(ttc), value),
                   f"{name} = {value:g}", palette.THRESHOLDS[name])


# ----------------------------------------------------------------------------- events
def event_rows(replay: Replay) -> tuple[NDArray[np.intp], list[str], list[str]]:
    """Episode starts, crashes and changed decisions, in step order.

    Returns:
        (E,) step rows, the texts and the levels (``EPISODE`` for an episode's first step,
        ``ERROR`` for a crash, ``INFO`` for a changed decision).
    """
    columns = replay.columns
    probs = np.asarray(replay.result.probs)
    action = np.asarray(columns["action"], dtype=np.intp)
    decision_ = np.argmax(probs, axis=1)
    branch = np.asarray(replay.result.branch)
    events: list[tuple[int, int, str, str]] = []
    for row in episode_starts(columns).tolist():
        events.append((row, 0, "EPISODE", f"{where(columns, row)}: episode "
                       f"{int(columns['episode'][row])} starts"))
    for row in np.flatnonzero(columns["crashed"]).tolist():
        events.append((row, 1, "ERROR", f"{where(columns, row)}: crashed after "
                       f"{ACTION_NAMES[action[row]]} at {columns['speed'][row]:.1f} m/s"))
    for row in np.flatnonzero(decision_ != action).tolist():
        old, new = action[row], decision_[row]
        events.append((row, 2, "INFO", f"{where(columns, row)}: decision "
                       f"{ACTION_NAMES[old]} -> {ACTION_NAMES[new]} (replay p {probs[row, old]:.2f}"
                       f" -> {probs[row, new]:.2f}, {Branch(int(branch[row])).name})"))
    events.sort()
    return (np.array([e[0] for e in events], dtype=np.intp), [e[3] for e in events],
            [e[2] for e in events])


def log_events(rec: rr.RecordingStream, times: Timelines, replay: Replay) -> None:
    """/events: a TextLog of episode starts, crashes and changed decisions."""
    rows, texts, levels = event_rows(replay)
    rec.send_columns("/events", indexes=times.columns(rows),
                     columns=rr.TextLog.columns(text=texts, level=levels))


# ----------------------------------------------------------------------------- blueprint
@dataclass(frozen=True)
class Ranges:
    """Fixed y ranges of the time series views (see :func:`series_ranges`)."""

    speed_mps: tuple[float, float]
    cost: tuple[float, float]
    kl: tuple[float, float]
    beta: tuple[float, float]


def _top(values: np.ndarray, floor: float) -> float:
    """A readable upper end: 10 % above the largest finite value, at least ``floor``."""
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    return max(floor, 1.1 * float(finite.max())) if finite.size else floor


def series_ranges(replay: Replay) -> Ranges:
    """The y ranges of the speed, cost, KL and beta views for a replay: speed rounded out to
    multiples of :data:`SPEED_STEP_MPS`, the others from 0 to a little above their maximum."""
    speed = np.asarray(replay.columns["speed"], dtype=np.float64)
    low = math.floor(float(speed.min()) / SPEED_STEP_MPS) * SPEED_STEP_MPS
    high = math.ceil(float(speed.max()) / SPEED_STEP_MPS) * SPEED_STEP_MPS
    series = comparisons(replay)
    cost = np.concatenate([*series["norm_cost"], *series["expected_cost"]])
    kl = np.concatenate([*series["kl"], [replay.settings.delta]])
    return Ranges(speed_mps=(low, max(high, low + SPEED_STEP_MPS)), cost=(0.0, _top(cost, 1.0)),
                  kl=(0.0, _top(kl, 0.1)), beta=(0.0, _top(np.concatenate(series["beta"]), 1.0)))


def _plot(name: str, origin: str, y_range: tuple[float, float]) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name, origin=origin, axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=False),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True))


def replay_blueprint(lanes_count: int, lane_width_m: float, ranges: Ranges) -> rrb.Blueprint:
    """Default layout (see the module docstring): road, distributions, table, events and states
    on the left; fixed-range time series on the right; side panels collapsed."""
    road_view = rrb.Spatial2DView(
        name="road (ego frame, to scale; vehicle labels: speed m/s)", origin="/road",
        visual_bounds=rrb.VisualBounds2D(
            x_range=(-road.ROAD_BEHIND_M, road.ROAD_AHEAD_M),
            y_range=(-2.0 * lane_width_m, (lanes_count + 1.2) * lane_width_m)))
    (x_range, y_range) = decision.CHART_BOUNDS
    chart = rrb.Spatial2DView(name="distributions (common 0-1 axis)", origin="/decision",
                              contents=["$origin/**", "- /decision/table"],
                              visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=y_range))
    table = rrb.TextDocumentView(name="this step", origin="/decision/table")
    events = rrb.TextLogView(name="events", origin="/events", columns=rrb.archetypes.TextLogColumns(
        text_log_columns=[rrb.encodings.TextLogColumn(kind, visible=kind != "EntityPath")
                          for kind in ("EntityPath", "LogLevel", "Body")]))
    states = rrb.StateTimelineView(name="episode · branch · logged · replay", origin="/states")
    lower = rrb.Horizontal(table, rrb.Vertical(states, events, row_shares=[1, 1]),
                           column_shares=[2, 1])
    left = rrb.Vertical(road_view, chart, lower, row_shares=[3, 3, 4])
    series = rrb.Vertical(
        _plot(f"front TTC (s, {TTC_RANGE_S[0]:g}-{TTC_RANGE_S[1]:g})", "/series/ttc",
              TTC_RANGE_S),
        _plot("speed (m/s)", "/series/speed", ranges.speed_mps),
        rrb.Horizontal(_plot("norm cost φ of the action", "/series/norm_cost", ranges.cost),
                       _plot("norms of the logged action", "/series/norms", (0.0, 1.05))),
        _plot("expected norm cost", "/series/expected_cost", ranges.cost),
        _plot("KL (nats)", "/series/kl", ranges.kl),
        _plot("beta", "/series/beta", ranges.beta),
    )
    return rrb.Blueprint(rrb.Horizontal(left, series, column_shares=[3, 2]),
                         collapse_panels=True)


def layout_parameters(replay: Replay) -> tuple[int, float, Ranges]:
    """What the layout depends on: the widest road's lane count and lane width among the
    replayed steps, and the series ranges."""
    lanes = int(np.max(replay.columns["scene_lanes_count"]))
    width = float(np.max(replay.columns["scene_lane_width_m"]))
    return lanes, width, series_ranges(replay)


def blueprint_for(replay: Replay) -> rrb.Blueprint:
    """:func:`replay_blueprint` sized for the widest road among the replayed steps."""
    return replay_blueprint(*layout_parameters(replay))


def application_id(layout: tuple[int, float, Ranges]) -> str:
    """The recording's application id: :data:`APP_ID` and a digest of its layout's parameters
    (:func:`layout_parameters`).

    A viewer keeps the first layout it was shown for an application id (its road bounds and
    axis ranges too) and shows it for every later recording of that id, so replays whose
    layouts differ must not share an id; replays with the same layout do, and a layout the user
    rearranged stays theirs.
    """
    digest = hashlib.sha256(repr(layout).encode()).hexdigest()[:8]
    return f"{APP_ID}_{digest}"


# ----------------------------------------------------------------------------- entry
@contextmanager
def _strict_logging() -> Iterator[None]:
    """Raise on bad data instead of Rerun's default warnings, for the duration."""
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        yield
    finally:
        rr.set_strict_mode(previous)


def log_road(rec: rr.RecordingStream, times: Timelines, replay: Replay) -> None:
    """Every /road entity (:mod:`replay.road`)."""
    columns, indexes = replay.columns, times.columns()
    index = road.scene_index(columns)
    road.log_lanes(rec, indexes, columns)
    road.log_legend(rec)
    road.log_scale(rec, int(np.max(columns["scene_lanes_count"])),
                   float(np.max(columns["scene_lane_width_m"])))
    road.log_vehicles(rec, indexes, columns, index)
    road.log_manoeuvres(rec, indexes, columns, index, replay.result)


def log_decision(rec: rr.RecordingStream, times: Timelines, replay: Replay) -> None:
    """Every /decision and /states entity (:mod:`replay.decision`)."""
    indexes = times.columns()
    decision.log_axis(rec)
    decision.log_bars(rec, indexes, replay)
    codes = decision.mark_codes(replay)  # shared by the labels and the tables
    decision.log_actions(rec, indexes, replay, codes)
    decision.log_table(rec, indexes, replay, step_names(replay.columns), codes)
    decision.log_states(rec, indexes, replay)


def log_replay(rec: rr.RecordingStream, replay: Replay, metadata: Mapping[str, str],
               log_path: Path) -> None:
    """Log everything of a replay to ``rec`` (the examples' ``main()`` body).

    Args:
        rec: an open recording stream (its sink already set).
        replay: the replay.
        metadata: the log's ``scps.run`` metadata.
        log_path: the log file (for the recording name and properties).
    """
    with _strict_logging():
        rec.set_log_tick_enabled(False)
        rec.set_log_time_enabled(False)
        times = timelines(replay.columns)
        starts = episode_starts(replay.columns)
        log_properties(rec, metadata, replay, log_path)
        log_road(rec, times, replay)
        log_decision(rec, times, replay)
        log_comparisons(rec, times, starts, replay)
        log_norms(rec, times, starts, replay)
        log_ego_state(rec, times, starts, replay)
        log_events(rec, times, replay)
