"""``scps replay --save``: the .rrd read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import ChunkStore, RrdReader

from record.logfile import read_columns, read_log
from record.scenes import recost
from replay import viewer
from replay.reshape import logged_settings, override_settings, replay
from scps.cli import main
from scps.costs import ACTION_NAMES, NORM_NAMES
from scps.profiles import load_profile
from scps.shaping import shape

DELTA = 0.5
SERIES = ("beta/logged", "beta/replay", "kl/logged", "kl/replay", "expected_cost/logged",
          "expected_cost/replay", "speed", "ttc_front", *(f"norms/{n}" for n in NORM_NAMES))
ENTITIES = ("/road/lanes", "/road/vehicles", "/road/ego", "/probs/base", "/probs/filtered",
            "/probs/shaped", "/probs/replay", "/events", *(f"/series/{s}" for s in SERIES))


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


def scalars(store: ChunkStore, path: str) -> np.ndarray:
    """(N,) values of a Scalars entity."""
    return np.array([row[0] for row in entity(store, path)["Scalars:scalars"]], dtype=np.float64)


def bars(store: ChunkStore, path: str) -> np.ndarray:
    """(N, 5) values of a BarChart entity."""
    rows = entity(store, path)["BarChart:values"]
    return np.array([row[0]["buffer"] for row in rows], dtype=np.float64)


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
    assert [r.application_id for r in reader.recordings()] == [viewer.APP_ID]
    assert len(reader.blueprints()) == 1
    assert reader.store() is not None  # has a footer/manifest: the stream was closed properly


def test_entities_timelines_and_counts(store: ChunkStore, columns: dict[str, np.ndarray]) -> None:
    steps = len(columns["step"])
    temporal = {chunk.entity_path: chunk for chunk in store.stream() if not chunk.is_static}
    assert set(ENTITIES) - {"/events"} <= set(temporal)
    for path in set(ENTITIES) - {"/events"}:
        table = entity(store, path)
        assert table["step"] == list(range(steps)), path
        assert set(temporal[path].timeline_names) == {"step", "sim_time"}, path
    sim_time = [t.total_seconds() for t in entity(store, "/series/speed")["sim_time"]]
    expected_time = [float(t) + 4 * int(e) for t, e in zip(columns["sim_time_s"],
                                                           columns["episode"], strict=True)]
    assert sim_time == expected_time  # 4-step episodes at 1 Hz, laid end to end


def test_blueprint_shows_everything(saved: Path) -> None:
    found = views(saved)
    assert found["/road"][0] == "2D"
    assert {found[f"/probs/{name}"][0] for name in ("base", "filtered", "shaped", "replay")} \
        == {"BarChart"}
    for origin in ("beta", "kl", "expected_cost", "norms", "speed", "ttc_front"):
        assert found[f"/series/{origin}"][0] == "TimeSeries", origin
    assert found["/events"][0] == "TextLog"
    assert ACTION_NAMES[0] in found["/probs/replay"][1]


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
    np.testing.assert_array_equal(bars(store, "/probs/replay"), expected.probs)
    for name in ("base", "filtered", "shaped"):
        np.testing.assert_array_equal(bars(store, f"/probs/{name}"), columns[f"probs_{name}"])


def test_series_values(store: ChunkStore, columns: dict[str, np.ndarray], expected: Any) -> None:
    np.testing.assert_array_equal(scalars(store, "/series/beta/replay"), expected.beta)
    np.testing.assert_array_equal(scalars(store, "/series/beta/logged"), columns["beta"])
    np.testing.assert_array_equal(scalars(store, "/series/kl/replay"), expected.kl)
    np.testing.assert_array_equal(scalars(store, "/series/kl/logged"), columns["kl"])
    np.testing.assert_allclose(scalars(store, "/series/expected_cost/replay"),
                               (expected.probs * columns["cost"]).sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(scalars(store, "/series/expected_cost/logged"),
                               (columns["probs_shaped"] * columns["cost"]).sum(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(scalars(store, "/series/speed"), columns["speed"])
    ttc = columns["ttc_front"]
    np.testing.assert_array_equal(scalars(store, "/series/ttc_front"),
                                  np.where(np.isfinite(ttc), ttc, np.nan))
    rows = np.arange(len(ttc))
    for name in NORM_NAMES:
        np.testing.assert_array_equal(scalars(store, f"/series/norms/{name}"),
                                      columns[name][rows, columns["action"]], name)
    assert entity(store, "/series/beta/replay")["SeriesLines:names"][0] == ["beta replay"]


def test_road(store: ChunkStore, columns: dict[str, np.ndarray]) -> None:
    counts = columns["scene_count"].astype(int)
    ego_rows = np.cumsum(counts) - counts + columns["scene_ego"].astype(int)
    ego = entity(store, "/road/ego")
    centers = np.array([row[0] for row in ego["Boxes2D:centers"]])
    np.testing.assert_array_equal(centers[:, 0], 0.0)  # the frame follows the ego
    np.testing.assert_allclose(centers[:, 1], columns["scene_y_m"][ego_rows], rtol=1e-6)
    assert all(row == [[2.5, 1.0]] for row in ego["Boxes2D:half_sizes"])  # 5 m x 2 m
    speed, ttc = columns["scene_speed_mps"][ego_rows[0]], columns["ttc_front"][0]
    assert ego["Boxes2D:labels"][0] == [f"ego {speed:.1f} m/s, {viewer._ttc_text(ttc)}"]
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
    np.testing.assert_array_equal(bars(efficient, "/probs/replay"), reference.probs)
    np.testing.assert_allclose(scalars(efficient, "/series/expected_cost/logged"),
                               (columns["probs_shaped"] * costs.cost).sum(axis=1), rtol=1e-12)
    rows = np.arange(len(columns["step"]))
    for name in NORM_NAMES:
        np.testing.assert_array_equal(scalars(efficient, f"/series/norms/{name}"),
                                      costs.norms[name][rows, columns["action"]], name)
    assert properties(efficient, "replay")["costs"] == "recomputed from the scenes"


def test_events_list_changed_decisions(efficient: ChunkStore,
                                       columns: dict[str, np.ndarray]) -> None:
    costs = recost(columns, load_profile("efficient"))
    reference = shape(columns["probs_base"], cost=costs.cost, violation=costs.violation,
                      method="adaptive", delta=0.1)
    decision = np.argmax(reference.probs, axis=1)
    changed = np.flatnonzero(decision != columns["action"])
    assert changed.size  # the efficient profile changes decisions of this log
    events = entity(efficient, "/events")
    assert events["step"] == changed.tolist()
    assert all(level == ["INFO"] for level in events["TextLog:level"])
    first = int(changed[0])
    assert events["TextLog:text"][0][0].startswith(
        f"episode {columns['episode'][first]} step {columns['step'][first]}: decision "
        f"{ACTION_NAMES[columns['action'][first]]} -> {ACTION_NAMES[decision[first]]}")


def test_events_log_crashes(columns: dict[str, np.ndarray], recorded_log: Path,
                            tmp_path: Path) -> None:
    logged = logged_settings(read_log(recorded_log).metadata)
    crashed = dict(columns, crashed=np.isin(np.arange(len(columns["step"])), [3, 7]))
    result = replay(crashed, logged, override_settings(logged, delta=DELTA))
    out = tmp_path / "crash.rrd"
    with viewer.open_sink(viewer.Sink("save", str(out)), viewer.blueprint_for(result)) as rec:
        viewer.log_replay(rec, result, read_log(recorded_log).metadata, recorded_log)
    events = entity(load(out), "/events")
    errors = [(step, text[0]) for step, level, text in zip(
        events["step"], events["TextLog:level"], events["TextLog:text"], strict=True)
        if level == ["ERROR"]]
    assert [step for step, _ in errors] == [3, 7]
    assert errors[0][1].startswith(f"episode {columns['episode'][3]} step {columns['step'][3]}: "
                                   "crashed after ")
    ego = entity(load(out), "/road/ego")
    assert ego["Boxes2D:colors"][3] != ego["Boxes2D:colors"][2]  # the ego turns red


def test_unchanged_replay_reproduces_logged_bars(recorded_log: Path, tmp_path: Path,
                                                 columns: dict[str, np.ndarray]) -> None:
    out = tmp_path / "same.rrd"
    assert main(["replay", str(recorded_log), "--episodes", "1", "--save", str(out)]) == 0
    store = load(out)
    rows = columns["episode"] == 1
    np.testing.assert_array_equal(bars(store, "/probs/replay"), columns["probs_shaped"][rows])
    np.testing.assert_array_equal(bars(store, "/probs/replay"), bars(store, "/probs/shaped"))
    assert "/events" not in {chunk.entity_path for chunk in store.stream()}  # nothing changed


def test_failed_save_leaves_no_file(recorded_log: Path, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(viewer, "log_distributions", broken)
    out = tmp_path / "broken.rrd"
    with pytest.raises(RuntimeError, match="disk on fire"):
        main(["replay", str(recorded_log), "--save", str(out)])
    assert list(tmp_path.iterdir()) == []


def test_timelines_lay_episodes_end_to_end() -> None:
    cols = {"episode": np.array([4, 4, 4, 9, 9]), "sim_time_s": np.array([0, 2, 4, 0, 2.0])}
    times = viewer.timelines(cols)
    assert times.step.tolist() == [0, 1, 2, 3, 4]
    assert times.sim_time_s.tolist() == [0, 2, 4, 6, 8]


def test_grpc_urls() -> None:
    assert viewer.grpc_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert viewer.grpc_url("rerun+https://viewer.example:443/proxy").startswith("rerun+https")
    for bad in ("localhost", "http://x:1/proxy", "rerun+http://x:1/", ""):
        with pytest.raises(ValueError, match="not a viewer address"):
            viewer.grpc_url(bad)


def test_spawn_uses_the_blueprint(monkeypatch: pytest.MonkeyPatch) -> None:
    """--spawn calls RecordingStream.spawn with the default blueprint (no viewer started)."""
    calls: list[Any] = []

    monkeypatch.setattr(viewer.rr.RecordingStream, "spawn",
                        lambda self, **kwargs: calls.append(kwargs))
    blueprint = viewer.replay_blueprint(4, 4.0)
    with viewer.open_sink(viewer.Sink("spawn"), blueprint) as rec:
        rec.log("/events", viewer.rr.TextLog("hello"))
    assert calls == [{"default_blueprint": blueprint}]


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


def _rerun_binary() -> Path | None:
    """The Rerun CLI shipped with rerun-sdk (rerun_cli/rerun), else the one on PATH."""
    try:
        import rerun_cli

        shipped = Path(rerun_cli.__file__).parent / "rerun"
        if shipped.is_file():
            return shipped
    except ImportError:
        pass
    found = shutil.which("rerun")
    return Path(found) if found else None


@pytest.mark.skipif(_rerun_binary() is None, reason="no rerun CLI")
def test_connect_streams_to_a_running_viewer(recorded_log: Path, tmp_path: Path) -> None:
    """A headless ``rerun --port P --save FILE`` stands in for the viewer."""
    port, received = _free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([str(_rerun_binary()), "--port", str(port), "--save",
                               str(received)], stdout=subprocess.DEVNULL,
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
    assert len(entity(store, "/probs/replay")["step"]) == len(read_columns(recorded_log)[1]["step"])
