"""``scps replay --save``: the .rrd read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import ChunkStore, RrdReader

from record.logs import palette
from record.logs.logread import read_columns, read_log
from record.sim.scenes import recost
from replay import decision, headless, road, sinks, viewer
from replay.reshape import logged_settings, override_settings, replay
from scps.cli import main
from scps.costs import ACTION_NAMES, NORM_NAMES
from scps.profiles import load_profile
from scps.shaping import Branch, shape

DELTA = 0.5
SERIES = ("beta/logged", "beta/replay", "kl/logged", "kl/replay", "kl/budget",
          "expected_cost/logged", "expected_cost/replay", "norm_cost/logged", "norm_cost/replay",
          "speed", "ttc/front", "ttc/min_ttc_s", "ttc/collision_ttc_s",
          *(f"norms/{name}" for name in NORM_NAMES))
ENTITIES = ("/road/lanes", "/road/vehicles", "/road/ego", "/road/partner",
            "/road/partner/label", "/road/manoeuvre/logged", "/road/manoeuvre/replay",
            *(f"/decision/bars/{name}" for name in palette.DISTRIBUTIONS),
            "/decision/actions", "/decision/frame/logged", "/decision/frame/replay",
            "/decision/table", "/states/episode", "/states/branch", "/states/logged",
            "/states/replay", "/events", *(f"/series/{s}" for s in SERIES))
DISTRIBUTIONS = tuple(palette.DISTRIBUTIONS)


# ----------------------------------------------------------------------------- helpers
def load(path: Path) -> ChunkStore:
    """The recording store of an .rrd file."""
    return RrdReader(path).stream().collect()


def entity(store: ChunkStore, path: str) -> dict[str, list[Any]]:
    """An entity's temporal rows on the ``step`` timeline, sorted by step, columns by component
    (``Archetype:field``), static components included."""
    table = store.reader(index="step", contents=path).to_arrow_table().sort_by("step")
    return {name.split(":", 1)[1] if ":" in name else name: table.column(name).to_pylist()
            for name in table.column_names}


def chunk_rows(store: ChunkStore, path: str, component: str) -> tuple[list[int], list[Any]]:
    """The steps and values of one temporal component of an entity, every row in row order (read
    from the chunks: a dataframe query keeps one row per step, hiding rows that share a step)."""
    steps: list[int] = []
    values: list[Any] = []
    for chunk in store.stream():
        if chunk.entity_path == path and not chunk.is_static:
            batch = chunk.to_record_batch()
            steps += batch.column("step").to_pylist()
            values += batch.column(component).to_pylist()
    order = np.argsort(steps, kind="stable")
    return [steps[i] for i in order], [values[i] for i in order]


def series(store: ChunkStore, path: str) -> tuple[list[int], np.ndarray]:
    """The steps and values of a Scalars entity, including the NaN rows that break its line at
    episode boundaries."""
    steps, values = chunk_rows(store, path, "Scalars:scalars")
    return steps, np.array([row[0] for row in values], dtype=np.float64)


def scalars(store: ChunkStore, path: str) -> np.ndarray:
    """(N,) values of a Scalars entity, one per step (the break rows dropped: a break is the
    first of two rows at one step)."""
    steps, values = series(store, path)
    keep = np.append(np.diff(steps) != 0, True)
    return values[keep]


def bars(store: ChunkStore, name: str) -> np.ndarray:
    """(N, 5) bar heights of one distribution of /decision/bars, read back from the drawn
    boxes (half size + outline radius, x2)."""
    table = entity(store, f"/decision/bars/{name}")
    half = np.array(table["Boxes2D:half_sizes"], dtype=np.float64)
    radius = np.array(table["Boxes2D:radii"], dtype=np.float64)
    return 2.0 * (half[:, :, 1] + radius)


def properties(store: ChunkStore, name: str) -> dict[str, str]:
    """A recording property's components (all strings)."""
    for chunk in store.stream():
        if chunk.entity_path == f"/__properties/{name}":
            batch = chunk.to_record_batch().to_pydict()
            return {key: value[0][0] for key, value in batch.items() if not key.startswith("rerun.")}
    raise KeyError(name)


def views(path: Path) -> dict[str, tuple[str, str]]:
    """Blueprint views: origin -> (view class, display name)."""
    reader = RrdReader(path)
    found = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch().to_pydict()
        if "ViewBlueprint:class_identifier" in batch:
            found[batch["ViewBlueprint:space_origin"][0][0]] = (
                batch["ViewBlueprint:class_identifier"][0][0],
                batch["ViewBlueprint:display_name"][0][0])
    return found


@pytest.fixture(scope="module")
def columns(recorded_log: Path) -> dict[str, np.ndarray]:
    return read_columns(recorded_log)[1]


@pytest.fixture(scope="module")
def saved(recorded_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``scps replay LOG --delta 0.5 --save replay.rrd``."""
    out = tmp_path_factory.mktemp("rrd") / "replay.rrd"
    assert main(["replay", str(recorded_log), "--delta", str(DELTA), "--save", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def store(saved: Path) -> ChunkStore:
    return load(saved)


@pytest.fixture(scope="module")
def expected(columns: dict[str, np.ndarray]) -> Any:
    """``scps.shape`` on the logged inputs at the replay's budget."""
    return shape(columns["probs_base"], cost=columns["cost"], violation=columns["violation"],
                 method="adaptive", delta=DELTA)


# ----------------------------------------------------------------------------- structure
def test_file_is_complete(saved: Path) -> None:
    assert not saved.with_name(saved.name + ".partial").exists()
    reader = RrdReader(saved)
    [recording] = reader.recordings()
    assert recording.application_id.startswith(viewer.APP_ID + "_")
    assert len(reader.blueprints()) == 1
    assert reader.store() is not None  # has a footer/manifest: the stream was closed properly


def test_entities_timelines_and_counts(store: ChunkStore, columns: dict[str, np.ndarray]) -> None:
    steps = len(columns["step"])
    temporal = {chunk.entity_path: chunk for chunk in store.stream() if not chunk.is_static}
    assert set(ENTITIES) <= set(temporal)
    for path in set(ENTITIES) - {"/events", "/road/partner", "/road/partner/label"}:
        table = entity(store, path)
        assert table["step"] == list(range(steps)), path
        if path.startswith("/series/"):  # one break row at each later episode's first step
            assert series(store, path)[0] == sorted([*range(steps), 4, 8]), path
        assert set(temporal[path].timeline_names) == {"step", "sim_time"}, path
    sim_time = [t.total_seconds() for t in entity(store, "/road/ego")["sim_time"]]
    expected_time = [float(t) + 4 * int(e) for t, e in zip(columns["sim_time_s"],
                                                           columns["episode"], strict=True)]
    assert sim_time == expected_time  # 4-step episodes at 1 Hz, laid end to end


def test_series_break_between_episodes(store: ChunkStore) -> None:
    steps, values = series(store, "/series/speed")
    for start in (4, 8):  # the first of the two rows at an episode's first step is NaN
        first = steps.index(start)
        assert np.isnan(values[first]) and np.isfinite(values[first + 1])
    assert np.isfinite(values[: steps.index(4)]).all()


def test_with_breaks_puts_one_nan_before_each_later_episode() -> None:
    times = viewer.Timelines(np.arange(5, dtype=np.int64), np.arange(5, dtype=np.float64))
    indexes, padded = viewer.with_breaks(times, np.array([0, 2, 3]), np.arange(5.0) + 10)
    step = indexes[0].as_arrow_array().to_pylist()
    assert step == [0, 1, 2, 2, 3, 3, 4]
    np.testing.assert_array_equal(padded, [10, 11, np.nan, 12, np.nan, 13, 14])


def test_blueprint_shows_everything(saved: Path) -> None:
    found = views(saved)
    assert found["/road"][0] == "2D"
    assert found["/decision"][0] == "2D"
    assert found["/decision/table"][0] == "TextDocument"
    assert found["/states"][0] == "StateTimeline"
    for origin in ("ttc", "speed", "norm_cost", "norms", "expected_cost", "kl", "beta"):
        assert found[f"/series/{origin}"][0] == "TimeSeries", origin
    assert found["/events"][0] == "TextLog"
    assert "0-10" in found["/series/ttc"][1]


def test_properties_hold_the_run_configuration(store: ChunkStore, recorded_log: Path) -> None:
    log = properties(store, "log")
    assert {k: log[k] for k in read_log(recorded_log).metadata} == read_log(recorded_log).metadata
    assert log["path"] == str(recorded_log)
    settings = properties(store, "replay")
    assert json.loads(settings["delta"]) == DELTA
    assert settings["method"] == "adaptive" and settings["profile"] == "cautious"
    assert settings["episodes"] == "0-2" and settings["costs"] == "as logged"


# ----------------------------------------------------------------------------- values
def test_bars_equal_shape_on_the_logged_inputs(store: ChunkStore, columns: dict[str, np.ndarray],
                                               expected: Any) -> None:
    np.testing.assert_allclose(bars(store, "replay"), expected.probs, atol=1e-6)
    for name in ("base", "filtered", "shaped"):
        np.testing.assert_allclose(bars(store, name), columns[f"probs_{name}"], atol=1e-6)


def test_bars_sit_on_the_axis_in_groups(store: ChunkStore, columns: dict[str, np.ndarray]) -> None:
    """Bar a of distribution d is centred at x = a + offset_d and spans y in [-p, 0]."""
    for name, offset in zip(DISTRIBUTIONS, decision.bar_offsets(), strict=True):
        centers = np.array(entity(store, f"/decision/bars/{name}")["Boxes2D:centers"])
        np.testing.assert_allclose(centers[:, :, 0], np.arange(5) + offset + 0 * centers[:, :, 0],
                                   atol=1e-6)
        heights = bars(store, name)
        np.testing.assert_allclose(centers[:, :, 1], -0.5 * heights, atol=1e-6)


def test_filled_boxes_span_the_requested_box() -> None:
    half = np.array([[0.09, 0.3], [0.09, 0.0], [2.5, 1.0]])
    drawn, radius = decision.filled_boxes(half)
    np.testing.assert_allclose(drawn + radius[:, None], half, atol=1e-12)
    assert (radius >= 0.5 * drawn.min(axis=1)).all()  # the outline covers the inside


def test_marks_and_frames(store: ChunkStore, columns: dict[str, np.ndarray], expected: Any) -> None:
    chosen = np.argmax(expected.probs, axis=1)
    labels = entity(store, "/decision/actions")["Points2D:labels"]
    for row, step_labels in enumerate(labels):
        assert [label.split("\n")[0] for label in step_labels] == list(ACTION_NAMES)
        assert "logged" in step_labels[columns["action"][row]]
        assert "replay" in step_labels[chosen[row]]
        assert "base max" in step_labels[int(np.argmax(columns["probs_base"][row]))]
        for action in range(5):
            assert ("unsafe" in step_labels[action]) == (columns["violation"][row, action] > 0)
    for name, actions in (("logged", columns["action"]), ("replay", chosen)):
        centers = np.array(entity(store, f"/decision/frame/{name}")["Boxes2D:centers"])
        np.testing.assert_array_equal(centers[:, 0, 0], actions)


def test_table_names_are_short_and_say_how() -> None:
    assert decision._short("LaneChangeBrakingNorm") == "LC·Braking"
    assert decision._short("LaneChangeCollisionConstraint") == "LC·Collision"
    assert decision._short("SpeedNorm") == "Speed"
    assert decision._short("LaneChange") == "LaneChange"
    assert decision._short("Norm") == "Norm"


def test_table_names_every_violated_term(store: ChunkStore, columns: dict[str, np.ndarray],
                                         recorded_log: Path) -> None:
    texts = [row[0] for row in entity(store, "/decision/table")["TextDocument:text"]]
    profile = load_profile("cautious")
    names = [*(n for n in columns if n.endswith("Constraint") and columns[n].shape[1]),
             *NORM_NAMES]
    for row, text in enumerate(texts):
        assert text.startswith(f"**#{row} · episode {columns['episode'][row]} step "
                               f"{columns['step'][row]}** · branch **")
        lines = [line for line in text.splitlines() if line.startswith("| ") and
                 line.split(" | ")[0][2:].split(" ")[0] in ACTION_NAMES]
        assert len(lines) == 5
        for action, line in enumerate(lines):
            cells = [cell.strip() for cell in line.strip("|").split("|")]
            shown = set(cells[4].lstrip("✗ ").split(", ")) | set(cells[5].split(", "))
            violated = {decision._short(n) for n in names if columns[n][row, action] > 0}
            assert violated == shown - {"–"}, (row, action)
            assert float(cells[3]) == pytest.approx(columns["cost"][row, action], abs=0.005)
    assert profile.name == "cautious"


def test_step_table_follows_the_list_of_terms(recorded_log: Path,
                                              columns: dict[str, np.ndarray]) -> None:
    """A term the table has never heard of appears by its own name: the table is driven by the
    profile's terms, not a fixed list."""
    logged = logged_settings(read_log(recorded_log).metadata)
    result = replay(columns, logged, override_settings(logged, delta=DELTA))
    norms = {**result.costs.norms, "CustomGapNorm": np.ones_like(result.costs.cost)}
    custom = dataclasses.replace(result, costs=dataclasses.replace(result.costs, norms=norms))
    assert "CustomGap" in decision.step_table(custom, 0, "#0")
    assert "CustomGap" not in decision.step_table(result, 0, "#0")


def test_series_values(store: ChunkStore, columns: dict[str, np.ndarray], expected: Any) -> None:
    np.testing.assert_array_equal(scalars(store, "/series/beta/replay"), expected.beta)
    np.testing.assert_array_equal(scalars(store, "/series/beta/logged"), columns["beta"])
    np.testing.assert_array_equal(scalars(store, "/series/kl/replay"), expected.kl)
    np.testing.assert_array_equal(scalars(store, "/series/kl/logged"), columns["kl"])
    np.testing.assert_array_equal(scalars(store, "/series/kl/budget"), DELTA)
    np.testing.assert_allclose(scalars(store, "/series/expected_cost/replay"),
                               (expected.probs * columns["cost"]).sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(scalars(store, "/series/expected_cost/logged"),
                               (columns["probs_shaped"] * columns["cost"]).sum(axis=1), rtol=1e-12)
    rows = np.arange(len(columns["step"]))
    np.testing.assert_array_equal(scalars(store, "/series/norm_cost/logged"),
                                  columns["cost"][rows, columns["action"]])
    np.testing.assert_array_equal(scalars(store, "/series/norm_cost/replay"),
                                  columns["cost"][rows, np.argmax(expected.probs, axis=1)])
    np.testing.assert_array_equal(scalars(store, "/series/speed"), columns["speed"])
    for name in NORM_NAMES:
        np.testing.assert_array_equal(scalars(store, f"/series/norms/{name}"),
                                      columns[name][rows, columns["action"]], name)
    ttc = columns["ttc_front"]
    np.testing.assert_array_equal(scalars(store, "/series/ttc/front"),
                                  np.where(np.isfinite(ttc), ttc, np.nan))
    profile = load_profile("cautious")
    np.testing.assert_array_equal(scalars(store, "/series/ttc/min_ttc_s"), profile.min_ttc_s)
    assert entity(store, "/series/beta/replay")["SeriesLines:names"][0] == ["beta replay"]


def test_series_ranges_are_readable(recorded_log: Path, columns: dict[str, np.ndarray]) -> None:
    logged = logged_settings(read_log(recorded_log).metadata)
    result = replay(columns, logged, override_settings(logged, delta=DELTA))
    ranges = viewer.series_ranges(result)
    low, high = ranges.speed_mps
    assert low % 5 == 0 and high % 5 == 0 and high - low >= 5
    assert low <= columns["speed"].min() and columns["speed"].max() <= high
    assert ranges.kl[1] >= DELTA and ranges.cost[0] == 0.0 and ranges.beta[1] > 0


def test_road(store: ChunkStore, columns: dict[str, np.ndarray]) -> None:
    counts = columns["scene_count"].astype(int)
    ego_rows = np.cumsum(counts) - counts + columns["scene_ego"].astype(int)
    ego = entity(store, "/road/ego")
    centers = np.array([row[0] for row in ego["Boxes2D:centers"]])
    np.testing.assert_array_equal(centers[:, 0], 0.0)  # the frame follows the ego
    np.testing.assert_allclose(centers[:, 1], columns["scene_y_m"][ego_rows], rtol=1e-6)
    half = np.array([row[0] for row in ego["Boxes2D:half_sizes"]])
    np.testing.assert_allclose(half + ego["Boxes2D:radii"][0][0], [[2.5, 1.0]] * len(half))
    speed = columns["scene_speed_mps"][ego_rows[0]]
    assert ego["Boxes2D:labels"][0] == [f"{speed:.1f}"]
    others = entity(store, "/road/vehicles")
    assert [len(row) for row in others["Boxes2D:centers"]] == (counts - 1).tolist()
    first = np.array(others["Boxes2D:centers"][0])
    keep = np.arange(counts[0]) != columns["scene_ego"][0]
    x0 = columns["scene_x_m"][: counts[0]]
    np.testing.assert_allclose(first[:, 0], (x0 - x0[~keep])[keep], rtol=1e-6, atol=1e-4)
    lanes = entity(store, "/road/lanes")
    lane_count = int(columns["scene_lanes_count"][0])
    assert len(lanes["LineStrips2D:strips"][0]) == lane_count + 1
    ys = sorted(strip[0][1] for strip in lanes["LineStrips2D:strips"][0])
    assert ys == [(i - 0.5) * 4.0 for i in range(lane_count + 1)]


def test_partner_is_the_vehicle_the_ttc_refers_to(columns: dict[str, np.ndarray]) -> None:
    """The TTC recomputed by hand from the framed vehicle and the ego is the logged front TTC,
    and the framed vehicle is ahead of the ego; no partner where the logged TTC is infinite
    for want of a front vehicle."""
    index = road.scene_index(columns)
    x, vx = columns["scene_x_m"], columns["scene_vx_mps"]
    for row, partner in enumerate(index.partner_rows.tolist()):
        ego = index.ego_rows[row]
        if partner < 0:
            assert columns["ttc_front"][row] == np.inf
            continue
        distance = x[partner] - x[ego]
        length = columns["scene_vehicle_length_m"][row]
        closing = columns["scene_speed_mps"][ego] * np.cos(columns["scene_heading_rad"][ego]) \
            - vx[partner]
        ttc = 0.0 if distance <= length else (distance - length) / closing if closing > 0 \
            else np.inf
        assert distance >= 0 and index.step_of[partner] == row
        assert columns["ttc_front"][row] == pytest.approx(ttc, rel=1e-9), row
    assert (index.partner_rows >= 0).any()


def test_manoeuvre_arrows(store: ChunkStore, columns: dict[str, np.ndarray],
                          expected: Any) -> None:
    for name, actions in (("logged", columns["action"]),
                          ("replay", np.argmax(expected.probs, axis=1))):
        vectors = np.array([row[0] for row in entity(store, f"/road/manoeuvre/{name}")
                            ["Arrows2D:vectors"]])
        np.testing.assert_allclose(vectors, road.manoeuvre_vectors(actions, np.full(len(actions),
                                                                                     4.0)))
    left, idle, right = road.manoeuvre_vectors(np.array([0, 1, 2]), np.full(3, 4.0))
    assert left[1] < 0 == idle[1] < right[1]  # lane 0 on top: left is up (-y)


@pytest.fixture(scope="module")
def efficient(recorded_log: Path, tmp_path_factory: pytest.TempPathFactory) -> ChunkStore:
    """``scps replay LOG --profile efficient --save efficient.rrd``."""
    out = tmp_path_factory.mktemp("rrd") / "efficient.rrd"
    assert main(["replay", str(recorded_log), "--profile", "efficient", "--save", str(out)]) == 0
    return load(out)


def test_other_profile_uses_recomputed_costs(efficient: ChunkStore,
                                             columns: dict[str, np.ndarray]) -> None:
    costs = recost(columns, load_profile("efficient"))
    reference = shape(columns["probs_base"], cost=costs.cost, violation=costs.violation,
                      method="adaptive", delta=0.1)
    np.testing.assert_allclose(bars(efficient, "replay"), reference.probs, atol=1e-6)
    np.testing.assert_allclose(scalars(efficient, "/series/expected_cost/logged"),
                               (columns["probs_shaped"] * costs.cost).sum(axis=1), rtol=1e-12)
    rows = np.arange(len(columns["step"]))
    np.testing.assert_array_equal(scalars(efficient, "/series/norm_cost/logged"),
                                  costs.cost[rows, columns["action"]])
    assert properties(efficient, "replay")["costs"] == "recomputed from the scenes"


def events_at(store: ChunkStore, level: str) -> list[tuple[int, str]]:
    """(step, text) of the /events rows of one level."""
    steps, levels = chunk_rows(store, "/events", "TextLog:level")
    texts = chunk_rows(store, "/events", "TextLog:text")[1]
    return [(step, text[0]) for step, lv, text in zip(steps, levels, texts, strict=True)
            if lv == [level]]


def test_events_list_changed_decisions(efficient: ChunkStore,
                                       columns: dict[str, np.ndarray]) -> None:
    costs = recost(columns, load_profile("efficient"))
    reference = shape(columns["probs_base"], cost=costs.cost, violation=costs.violation,
                      method="adaptive", delta=0.1)
    decision_ = np.argmax(reference.probs, axis=1)
    changed = np.flatnonzero(decision_ != columns["action"])
    assert changed.size  # the efficient profile changes decisions of this log
    infos = events_at(efficient, "INFO")
    assert [step for step, _ in infos] == changed.tolist()
    first = int(changed[0])
    assert infos[0][1].startswith(
        f"#{first} · episode {columns['episode'][first]} step {columns['step'][first]}: decision "
        f"{ACTION_NAMES[columns['action'][first]]} -> {ACTION_NAMES[decision_[first]]}")
    assert [step for step, _ in events_at(efficient, "EPISODE")] == [0, 4, 8]
    branch = [row[0] for row in entity(efficient, "/states/branch")["StateChange:state"]]
    assert branch == [Branch(int(b)).name for b in np.asarray(reference.branch).tolist()]


def test_events_log_crashes(columns: dict[str, np.ndarray], recorded_log: Path,
                            tmp_path: Path) -> None:
    logged = logged_settings(read_log(recorded_log).metadata)
    crashed = dict(columns, crashed=np.isin(np.arange(len(columns["step"])), [3, 7]))
    result = replay(crashed, logged, override_settings(logged, delta=DELTA))
    out = tmp_path / "crash.rrd"
    sinks.save(out, viewer.blueprint_for(result), lambda rec: viewer.log_replay(
        rec, result, read_log(recorded_log).metadata, recorded_log))
    errors = events_at(load(out), "ERROR")
    assert [step for step, _ in errors] == [3, 7]
    assert errors[0][1].startswith(f"#3 · episode {columns['episode'][3]} step "
                                   f"{columns['step'][3]}: crashed after ")
    ego = entity(load(out), "/road/ego")
    assert ego["Boxes2D:colors"][3] != ego["Boxes2D:colors"][2]  # the ego turns red


def test_unchanged_replay_reproduces_logged_bars(recorded_log: Path, tmp_path: Path,
                                                 columns: dict[str, np.ndarray]) -> None:
    out = tmp_path / "same.rrd"
    assert main(["replay", str(recorded_log), "--episodes", "1", "--save", str(out)]) == 0
    store = load(out)
    rows = columns["episode"] == 1
    np.testing.assert_allclose(bars(store, "replay"), columns["probs_shaped"][rows], atol=1e-6)
    np.testing.assert_array_equal(bars(store, "replay"), bars(store, "shaped"))
    assert chunk_rows(store, "/events", "TextLog:level") == ([0], [["EPISODE"]])  # no change


def test_failed_save_leaves_no_file(recorded_log: Path, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    """An unexpected error while saving is reported as a bug (exit 70) and leaves no file."""
    def broken(*args: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(viewer, "log_decision", broken)
    out = tmp_path / "broken.rrd"
    assert main(["replay", str(recorded_log), "--save", str(out)]) == 70
    assert "internal error (a bug in scps, please report it): RuntimeError: disk on fire" \
        in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv("SCPS_DEBUG", "1")
    with pytest.raises(RuntimeError, match="disk on fire"):
        main(["replay", str(recorded_log), "--save", str(out)])
    assert list(tmp_path.iterdir()) == []


def test_timelines_lay_episodes_end_to_end() -> None:
    cols = {"episode": np.array([4, 4, 4, 9, 9]), "sim_time_s": np.array([0, 2, 4, 0, 2.0])}
    times = viewer.timelines(cols)
    assert times.step.tolist() == [0, 1, 2, 3, 4]
    assert times.sim_time_s.tolist() == [0, 2, 4, 6, 8]


# ----------------------------------------------------------------------------- sinks
def test_grpc_urls() -> None:
    assert sinks.grpc_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert sinks.grpc_url("rerun+https://viewer.example:443/proxy").startswith("rerun+https")
    for bad in ("localhost", "http://x:1/proxy", "rerun+http://x:1/", ""):
        with pytest.raises(ValueError, match="not a viewer address"):
            sinks.grpc_url(bad)
    assert sinks.host_port("rerun+http://10.0.0.2:9877/proxy") == ("10.0.0.2", 9877)
    assert sinks.host_port("rerun://viewer.example/proxy") == ("viewer.example", 443)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_for_port(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on port {port}")


def _one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("scps replay: error: "), err
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


def test_connect_to_nothing_fails_at_once(recorded_log: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    port = _free_port()
    start = time.monotonic()
    assert main(["replay", str(recorded_log), "--connect", f"127.0.0.1:{port}"]) == 2
    assert time.monotonic() - start < 30
    _one_error_line(capsys, f"no Rerun viewer answers at 127.0.0.1:{port}")


@pytest.mark.slow  # waits out a connection timeout
def test_connect_to_a_silent_server_is_refused(recorded_log: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Something accepts TCP connections but never answers: refused within the probe's wait."""
    monkeypatch.setattr(sinks, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(8)
        port = server.getsockname()[1]
        start = time.monotonic()
        assert main(["replay", str(recorded_log), "--connect", f"127.0.0.1:{port}"]) == 2
        assert time.monotonic() - start < 30
    _one_error_line(capsys, f"127.0.0.1:{port} is not a Rerun viewer", "no gRPC answer")


_STALLING_SERVER = """
import socket, sys, threading, time
server = socket.socket()
server.bind(("127.0.0.1", 0))
server.listen(8)
print(server.getsockname()[1], flush=True)
def stall(conn):
    conn.recv(65536)
    conn.sendall(bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))  # an HTTP/2 SETTINGS frame, then silence
    time.sleep(120)
while True:
    threading.Thread(target=stall, args=(server.accept()[0],), daemon=True).start()
"""


def test_connect_to_a_stalling_server_ends_in_time(recorded_log: Path, tmp_path: Path) -> None:
    """A server that answers the probe, then never reads: the send gives up after
    SEND_TIMEOUT_S (2 s here) with one line and exit code 2, and the process ends."""
    server = subprocess.Popen([sys.executable, "-c", _STALLING_SERVER], stdout=subprocess.PIPE,
                              text=True)
    try:
        port = int(server.stdout.readline()) if server.stdout else 0
        code = ("import sys; import replay.sinks as s; s.SEND_TIMEOUT_S = 2.0; "
                "from scps.cli import main; sys.exit(main(sys.argv[1:]))")
        start = time.monotonic()
        done = subprocess.run([sys.executable, "-c", code, "replay", str(recorded_log),
                               "--connect", f"127.0.0.1:{port}"], capture_output=True,
                              text=True, timeout=60, cwd=tmp_path)
        assert time.monotonic() - start < 60
    finally:
        server.kill()
        server.wait()
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"scps replay: error: could not send the recording to rerun+http://127.0.0.1:{port}"
        "/proxy: no answer within 2 s"], done.stderr


@pytest.fixture
def no_viewer_running(monkeypatch: pytest.MonkeyPatch) -> int:
    """--spawn looks for a viewer on a free port (nothing there), not on Rerun's default."""
    port = _free_port()
    monkeypatch.setattr(sinks, "VIEWER_PORT", port)
    return port


@pytest.mark.usefixtures("no_viewer_running")
def test_spawn_without_display(recorded_log: Path, capsys: pytest.CaptureFixture[str],
                               monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sinks.sys, "platform", "linux")
    started: list[Any] = []
    monkeypatch.setattr(sinks.subprocess, "Popen", lambda *a, **k: started.append(a))
    assert main(["replay", str(recorded_log), "--spawn"]) == 2
    _one_error_line(capsys, "--spawn: no display", "--serve-web")
    assert started == []  # refused before starting anything


@pytest.mark.usefixtures("no_viewer_running")
def test_spawn_without_viewer_binary(recorded_log: Path, capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(sinks, "viewer_binary", lambda: None)
    assert main(["replay", str(recorded_log), "--spawn"]) == 2
    _one_error_line(capsys, "viewer binary was not found")


@pytest.mark.skipif(sinks.viewer_binary() is None, reason="no rerun CLI")
@pytest.mark.usefixtures("no_viewer_running")
def test_spawn_reports_a_viewer_that_exits(recorded_log: Path, capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """The real viewer with a display that does not exist exits at once; its reason is quoted."""
    monkeypatch.setenv("DISPLAY", ":97")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    start = time.monotonic()
    assert main(["replay", str(recorded_log), "--spawn"]) == 2
    assert time.monotonic() - start < sinks.START_TIMEOUT_S + 10
    line = _one_error_line(capsys, "--spawn: the Rerun viewer exited")
    assert "Error" in line or "X server" in line, line


def test_spawn_streams_with_the_blueprint(monkeypatch: pytest.MonkeyPatch,
                                          no_viewer_running: int) -> None:
    """--spawn starts the viewer bound to 127.0.0.1 and streams to it with the default blueprint
    (process start and streaming replaced by recorders)."""
    started: list[list[str]] = []
    streamed: list[tuple[str, Any]] = []

    def start(what: str, args: list[str], port: int, *, detach: bool) -> Any:
        started.append([what, *args, str(port), str(detach)])
        return sinks.Started(None, open(os.devnull))  # type: ignore[arg-type]

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(sinks, "start_rerun", start)
    monkeypatch.setattr(sinks, "stream", lambda url, blueprint, log, timeout_s, app_id:
                        streamed.append((url, blueprint)))
    blueprint = viewer.replay_blueprint(4, 4.0, viewer.Ranges((20, 30), (0, 1), (0, 1), (0, 1)))
    sinks.send_recording(sinks.Sink("spawn"), blueprint, lambda rec: None)
    port = str(no_viewer_running)
    assert started == [["spawn", "--port", port, "--bind", "127.0.0.1", "--expect-data-soon",
                        port, "True"]]
    assert streamed == [(f"rerun+http://127.0.0.1:{port}/proxy", blueprint)]


@pytest.mark.parametrize("argv, needle", [
    (["--web-port", "9091"], "--web-port only apply to --serve-web"),
    (["--serve-web", "--web-port", "0"], "--web-port must be a port number"),
    (["--serve-web", "--grpc-port", "70000"], "--grpc-port must be a port number"),
])
def test_web_options_are_checked(recorded_log: Path, capsys: pytest.CaptureFixture[str],
                                 argv: list[str], needle: str) -> None:
    assert main(["replay", str(recorded_log), *argv]) == 2
    _one_error_line(capsys, needle)


def test_serve_web_refuses_a_busy_port(recorded_log: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        assert main(["replay", str(recorded_log), "--serve-web", "--web-port", str(port),
                     "--grpc-port", str(_free_port())]) == 2
    _one_error_line(capsys, f"port {port} is already in use", "--web-port")


def _listening_addresses(port: int) -> set[str]:
    """The local IPv4 addresses listening on ``port`` (from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:
            found.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]))
    return found


def _serving(recorded_log: Path, web: int, grpc: int) -> tuple[subprocess.Popen[str], str]:
    """``scps replay --serve-web`` started, once it has printed its 'serving' line (60 s at
    most); the process and that line."""
    process = subprocess.Popen(
        [sys.executable, "-m", "scps.cli", "replay", str(recorded_log), "--serve-web",
         "--web-port", str(web), "--grpc-port", str(grpc)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    line = ""
    try:
        while "serving the Rerun web viewer" not in line:
            assert time.monotonic() < deadline and process.poll() is None, process.stderr
            line = process.stdout.readline() if process.stdout else ""
    except BaseException:
        process.kill()
        process.wait(timeout=30)
        raise
    return process, line


def _stop(process: subprocess.Popen[str]) -> int:
    process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise


@pytest.mark.skipif(sinks.viewer_binary() is None, reason="no rerun CLI")
@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs /proc/net/tcp")
def test_serve_web(recorded_log: Path) -> None:
    """``scps replay --serve-web``: the web viewer answers over HTTP, both servers listen on
    127.0.0.1 only, and Ctrl-C stops them with exit code 0."""
    web, grpc = _free_port(), _free_port()
    process, line = _serving(recorded_log, web, grpc)
    try:
        assert f"http://127.0.0.1:{web}/?url=" in line and f"%3A{grpc}%2Fproxy" in line
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as response:
            assert response.status == 200
        assert _listening_addresses(web) == {"127.0.0.1"}
        assert _listening_addresses(grpc) == {"127.0.0.1"}
    finally:
        code = _stop(process)
    assert code == 0
    assert _listening_addresses(web) == set() and _listening_addresses(grpc) == set()


@pytest.mark.skipif(sinks.viewer_binary() is None, reason="no rerun CLI")
@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs /proc/net/tcp")
def test_serve_web_server_ends_when_replay_is_killed(recorded_log: Path) -> None:
    """SIGKILL of ``scps replay --serve-web`` (no handler runs) still ends its viewer server:
    both ports stop listening within a bounded time."""
    web, grpc = _free_port(), _free_port()
    process, _ = _serving(recorded_log, web, grpc)
    try:
        assert _listening_addresses(grpc) == {"127.0.0.1"}
    finally:
        process.kill()
        process.wait(timeout=30)
    deadline = time.monotonic() + 30
    while _listening_addresses(web) or _listening_addresses(grpc):
        assert time.monotonic() < deadline, "the viewer server outlived the killed replay"
        time.sleep(0.2)


@pytest.mark.skipif(sinks.viewer_binary() is None, reason="no rerun CLI")
def test_connect_streams_to_a_running_viewer(recorded_log: Path, tmp_path: Path) -> None:
    """A headless ``rerun --port P --save FILE`` stands in for the viewer."""
    port, received = _free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([str(sinks.viewer_binary()), "--port", str(port), "--bind",
                               "127.0.0.1", "--save", str(received)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        _wait_for_port(port)
        assert main(["replay", str(recorded_log), "--connect", f"127.0.0.1:{port}"]) == 0
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    with pytest.warns(Warning, match="no footer"):
        store = load(received)
    assert len(entity(store, "/road/ego")["step"]) == len(read_columns(recorded_log)[1]["step"])


# ----------------------------------------------------------------------------- headless viewer
@pytest.fixture(scope="module")
def viewer_port() -> int:
    """The headless viewer's port on 127.0.0.1."""
    return _free_port()


@pytest.fixture(scope="module")
def headless_viewer(viewer_port: int) -> Any:
    """Rerun's viewer without a window (software Vulkan where there is no GPU), or a skip
    naming why it cannot start here."""
    reason = headless.unavailable()
    if reason is not None:
        pytest.skip(f"headless Rerun viewer cannot start: {reason}")
    try:
        with headless.headless_viewer(viewer_port) as client:
            yield client
    except RuntimeError as err:  # the viewer binary failed to start (e.g. a broken driver)
        pytest.skip(f"headless Rerun viewer cannot start: {err}")


def test_viewer_draws_every_view_without_error(headless_viewer: Any, saved: Path,
                                               tmp_path: Path) -> None:
    """The recording opens in the real viewer with its blueprint; no view reports an error, and
    a screenshot of a step is written."""
    found = headless.open_recording(headless_viewer, saved)
    origins = {view.origin for view in found}
    assert {"/road", "/decision", "/decision/table", "/states", "/events",
            *(f"/series/{s}" for s in ("ttc", "speed", "norm_cost", "expected_cost", "kl",
                                       "beta"))} <= origins
    assert [(view.name, view.reports) for view in found if view.reports] == []
    out = tmp_path / "step.png"
    headless.screenshot(headless_viewer, 5, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [(view.name, view.reports) for view in headless.views(headless_viewer)
            if view.reports] == []


def background_rgb(png: bytes) -> tuple[int, int, int]:
    """The most frequent colour of a screenshot (a view's background)."""
    from io import BytesIO

    from PIL import Image

    pixels = np.asarray(Image.open(BytesIO(png)).convert("RGB")).reshape(-1, 3)
    colors, counts = np.unique(pixels, axis=0, return_counts=True)
    r, g, b = (int(c) for c in colors[np.argmax(counts)])
    return r, g, b


@pytest.mark.parametrize("theme", ["light", "dark"])
def test_viewer_draws_in_both_themes_on_the_palette_backgrounds(
        headless_viewer: Any, viewer_port: int, saved: Path, theme: str) -> None:
    """Switched to each theme through the viewer's own settings page, the recording's views
    report no error, and the road and plot views are drawn on the background the palette's
    contrast check assumes (record.logs.palette.THEME_BACKGROUNDS)."""
    found = headless.open_recording(headless_viewer, saved)
    headless.set_theme(headless_viewer, viewer_port, theme)
    headless_viewer.set_time("step", sequence=5, play_state="paused")
    time.sleep(headless.SETTLE_WAIT_S)
    assert [(view.name, view.reports) for view in headless.views(headless_viewer)
            if view.reports] == []
    by_origin = {view.origin: view for view in found}
    for origin in ("/road", "/series/speed"):
        png = headless_viewer.take_screenshot(view_id=by_origin[origin].view_id)
        assert background_rgb(png) == palette.THEME_BACKGROUNDS[theme], origin


def file_ranges(path: Path) -> dict[str, Any]:
    """The saved blueprint's fixed ranges: ``/view/<id>/ScalarAxis`` or ``.../VisualBounds2D``
    -> the range."""
    reader = RrdReader(path)
    found: dict[str, Any] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch().to_pydict()
        for key in ("ScalarAxis:range", "VisualBounds2D:range"):
            if key in batch:
                found[chunk.entity_path] = batch[key][0][0]
    return found


def shown_ranges(client: Any) -> dict[str, Any]:
    """The same ranges of the layout the viewer shows for its active recording."""
    layout = client.get_blueprint().blueprint
    return {path: value[kind]["range"] for path, value in layout.items()
            for kind in ("ScalarAxis", "VisualBounds2D") if path.endswith("/" + kind)}


def test_a_second_replay_with_another_layout_gets_its_own(headless_viewer: Any, saved: Path,
                                                          tmp_path: Path) -> None:
    """A viewer shows the layout it first saw for an application id; a replay whose layout
    differs (here: another log and KL budget, so other series ranges) has another id, and the
    viewer shows each recording with its own ranges."""
    other = tmp_path / "other.rrd"
    fixture = Path(__file__).parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"
    assert main(["replay", str(fixture), "--delta", "2.0", "--save", str(other)]) == 0
    ids = [RrdReader(p).recordings()[0].application_id for p in (saved, other)]
    assert ids[0] != ids[1]
    assert file_ranges(saved) != file_ranges(other)
    for path in (saved, other):
        headless.open_recording(headless_viewer, path)
        shown, stored = shown_ranges(headless_viewer), file_ranges(path)
        assert shown.keys() == stored.keys()
        for key, expected in stored.items():
            got = shown[key]
            if isinstance(expected, dict):
                expected, got = [expected["x_range"], expected["y_range"]], \
                    [got["x_range"], got["y_range"]]
            np.testing.assert_allclose(np.array(got, dtype=float),
                                       np.array(expected, dtype=float), rtol=1e-6, err_msg=key)


def test_partner_label_sits_under_its_frame_and_inside_the_view(store: ChunkStore) -> None:
    """Under the frame, where a vehicle's own speed label goes, but never so close to the drawn
    road's end that the text is cut off."""
    frames = entity(store, "/road/partner")
    labels = entity(store, "/road/partner/label")
    assert frames["step"] == labels["step"]
    far_end = road.ROAD_AHEAD_M - road.PARTNER_LABEL_HALF_M
    assert any(box and box[0][0] > far_end for box in frames["Boxes2D:centers"])  # clamped too
    for box, point in zip(frames["Boxes2D:centers"], labels["Points2D:positions"], strict=True):
        if not box:
            assert not point
            continue
        (x, y), (label_x, label_y) = box[0], point[0]
        assert label_x == pytest.approx(min(x, far_end))
        assert label_y == pytest.approx(y + 0.5 * road.VEHICLE_WIDTH_M + road.PARTNER_LABEL_OFFSET_M)


# ----------------------------------------------------------------------------- fast path
@pytest.mark.parametrize("overrides", [{"delta": DELTA}, {"profile": "efficient", "delta": 2.0}])
def test_batched_tables_and_labels_equal_the_per_step_reference(
        recorded_log: Path, columns: dict[str, np.ndarray], overrides: dict[str, Any]) -> None:
    """The tables and labels made for all steps at once equal the ones made from scratch for
    each step alone (tests/replay_reference.py), including the step names."""
    from replay_reference import reference_colors, reference_labels, reference_marks, reference_table

    logged = logged_settings(read_log(recorded_log).metadata)
    result = replay(columns, logged, override_settings(logged, **overrides))
    n = len(columns["step"])
    names = viewer.step_names(columns)
    assert names == [viewer.where(columns, row) for row in range(n)]
    tables = decision.step_tables(result, names)
    assert tables == [reference_table(result, row, names[row]) for row in range(n)]
    assert any("✗" in text for text in tables) and any("| IDLE (logged" in t for t in tables)
    codes = decision.mark_codes(result)
    assert [[decision.marks_of(c) for c in row] for row in codes.tolist()] == \
        [reference_marks(result, row) for row in range(n)]
    labels, colors = decision.action_labels(codes)
    assert labels == [label for row in range(n) for label in reference_labels(result, row)]
    assert [tuple(c) for c in colors.tolist()] == \
        [color for row in range(n) for color in reference_colors(result, row)]
    some = [n - 1, 0, n // 2]
    assert decision.step_tables(result, [names[r] for r in some], rows=some) == \
        [tables[r] for r in some]
    assert decision.step_table(result, 3, names[3]) == tables[3]


def test_saved_tables_and_labels_equal_the_per_step_reference(
        store: ChunkStore, recorded_log: Path, columns: dict[str, np.ndarray]) -> None:
    """What ``--save`` wrote is the per-step reference's text, step by step."""
    from replay_reference import reference_labels, reference_table

    logged = logged_settings(read_log(recorded_log).metadata)
    result = replay(columns, logged, override_settings(logged, delta=DELTA))
    texts = [row[0] for row in entity(store, "/decision/table")["TextDocument:text"]]
    labels = entity(store, "/decision/actions")["Points2D:labels"]
    assert len(texts) == len(labels) == len(columns["step"])
    for row, (text, step_labels) in enumerate(zip(texts, labels, strict=True)):
        assert text == reference_table(result, row, viewer.where(columns, row))
        assert step_labels == reference_labels(result, row)
