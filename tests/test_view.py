"""The road view topics (record.logs.view): Foxglove PointClouds that readers ignore."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from log_reference import iter_steps, read_columns_plain
from mcap.reader import make_reader

from record.logs import schema, view
from record.logs.logfile import LogWriter
from record.logs.logread import episode_records, read_columns, read_log

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"
SCPS_TOPICS = (schema.STEP_TOPIC, schema.SCENE_TOPIC, schema.EPISODE_TOPIC)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[bool, Path]:
    """The fixture's episodes written again, with and without the view."""
    records = episode_records(FIXTURE)
    metadata = {k: v for k, v in read_log(FIXTURE).metadata.items() if k != "schema_version"}
    out = {}
    for with_view in (False, True):
        path = tmp_path_factory.mktemp("view") / f"view_{with_view}.mcap"
        with LogWriter(path, metadata, view=with_view) as log:
            for record in records:
                log.write_episode(record)
            log.mark_complete()
        out[with_view] = path
    return out


def messages(path: Path) -> list[tuple[str, str, int, bytes]]:
    """(topic, schema name, log time, data) of every message, in file order."""
    with path.open("rb") as handle:
        return [(channel.topic, sch.name if sch else "", message.log_time, message.data)
                for sch, channel, message in make_reader(handle).iter_messages(
                    log_time_order=False)]


def decode(data: bytes) -> tuple[PointCloud, np.ndarray]:
    cloud = PointCloud.FromString(data)
    layout = {f.name: f.offset for f in cloud.fields}
    dtype = np.dtype({"names": list(layout), "offsets": list(layout.values()),
                      "formats": ["<f4"] * 3 + ["u1"] * 4, "itemsize": cloud.point_stride})
    return cloud, np.frombuffer(cloud.data, dtype=dtype)


def test_without_the_view_the_fixture_is_rewritten_byte_for_byte(logs: dict[bool, Path]) -> None:
    assert logs[False].read_bytes() == FIXTURE.read_bytes()


def test_scps_messages_are_unchanged_by_the_view(logs: dict[bool, Path]) -> None:
    plain = [m for m in messages(logs[False])]
    viewed = [m for m in messages(logs[True]) if m[0] in SCPS_TOPICS]
    assert viewed == plain
    extra = {(topic, name) for topic, name, _, _ in messages(logs[True]) if topic not in SCPS_TOPICS}
    assert extra == {(view.ROAD_TOPIC, "foxglove.PointCloud"),
                     (view.VEHICLES_TOPIC, "foxglove.PointCloud")}


def test_readers_ignore_the_view(logs: dict[bool, Path]) -> None:
    expected = read_columns(logs[False])[1]
    for columns in (read_columns(logs[True])[1], read_columns_plain(logs[True])[1]):
        assert columns.keys() == expected.keys()
        for name, values in expected.items():
            np.testing.assert_array_equal(columns[name], values, err_msg=name)
    assert len(list(iter_steps(logs[True]))) == len(expected["step"])
    contents = read_log(logs[True])
    assert not contents.truncated and contents.incomplete_steps == 0



def with_unknown_topics(source: Path, out: Path) -> Path:
    """``source`` copied record by record (mcap library) with two topics no SCPS version knows
    interleaved: a protobuf one of a schema this reader has never seen, after every message,
    and a JSON one without a schema."""
    from mcap.writer import Writer

    with source.open("rb") as handle, out.open("wb") as stream:
        reader = make_reader(handle)
        writer = Writer(stream)
        writer.start(profile="", library="test")
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        future = writer.register_schema("future.Thing", "protobuf", b"\x0a\x00")
        future_channel = writer.register_channel("/future/thing", "protobuf", future)
        notes = writer.register_channel("/future/notes", "json", 0)
        ids: dict[int, int] = {}
        for sch, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                schema_id = writer.register_schema(sch.name, sch.encoding, sch.data) if sch else 0
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                          schema_id, channel.metadata)
            writer.add_message(ids[channel.id], message.log_time, message.data,
                               message.publish_time)
            writer.add_message(future_channel, message.log_time, b"\x08\x01", message.log_time)
            writer.add_message(notes, message.log_time, b'{"note": 1}', message.log_time)
        writer.finish()
    return out


def test_readers_skip_topics_they_do_not_know(logs: dict[bool, Path], tmp_path: Path) -> None:
    """Forward compatibility: a log with topics of a later version (unknown schemas, another
    encoding) reads exactly as without them, with both readers."""
    extended = with_unknown_topics(logs[True], tmp_path / "future.mcap")
    assert {"/future/thing", "/future/notes"} <= {m[0] for m in messages(extended)}
    expected = read_columns(logs[False])[1]
    for columns in (read_columns(extended)[1], read_columns_plain(extended)[1]):
        assert columns.keys() == expected.keys()
        for name, values in expected.items():
            np.testing.assert_array_equal(columns[name], values, err_msg=name)
    contents = read_log(extended)
    assert not contents.truncated and contents.incomplete_steps == 0
    assert contents.metadata == read_log(logs[False]).metadata

def test_vehicle_points_are_the_scene_around_the_ego(logs: dict[bool, Path]) -> None:
    """Each step's points are the scene's vehicles within [-BEHIND_M, AHEAD_M] of the ego, in
    scene order, at x minus the ego's x and mirrored y (checked vehicle by vehicle)."""
    _, columns = read_columns(FIXTURE)
    step_times = [t for topic, _, t, _ in messages(logs[True]) if topic == schema.STEP_TOPIC]
    clouds = [(t, data) for topic, _, t, data in messages(logs[True])
              if topic == view.VEHICLES_TOPIC]
    assert [t for t, _ in clouds] == step_times
    offsets = np.concatenate([[0], np.cumsum(columns["scene_count"].astype(np.int64))])
    dropped = 0
    for row, (time_ns, data) in enumerate(clouds):
        cloud, points = decode(data)
        assert cloud.frame_id == "ego" and cloud.timestamp.ToNanoseconds() == time_ns
        xs = columns["scene_x_m"][offsets[row]:offsets[row + 1]].tolist()
        ys = columns["scene_y_m"][offsets[row]:offsets[row + 1]].tolist()
        ego = int(columns["scene_ego"][row])
        expected = []
        for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
            ahead = x - xs[ego]
            if -30.0 <= ahead <= 90.0:
                color = ((view.CRASH_RGBA if columns["crashed"][row] else view.EGO_RGBA)
                         if k == ego else view.OTHER_RGBA)
                expected.append((np.float32(ahead), np.float32(-y), *color))
        dropped += len(xs) - len(expected)
        got = [(p["x"], p["y"], p["red"], p["green"], p["blue"], p["alpha"]) for p in points]
        assert got == expected, row
        np.testing.assert_array_equal(points["z"], 0.0)
    assert dropped > 0  # the fixture has vehicles outside the drawn stretch


def test_road_points_are_the_lane_lines_around_the_ego(logs: dict[bool, Path]) -> None:
    _, columns = read_columns(FIXTURE)
    roads = [data for topic, _, _, data in messages(logs[True]) if topic == view.ROAD_TOPIC]
    assert len(roads) == len(np.unique(columns["episode"]))
    lanes, width = int(columns["scene_lanes_count"][0]), float(columns["scene_lane_width_m"][0])
    cloud, points = decode(roads[0])
    assert cloud.frame_id == "ego"
    assert sorted(set(np.round(-points["y"], 4).tolist())) == \
        [(i - 0.5) * width for i in range(lanes + 1)]
    assert (points["x"].min(), points["x"].max()) == (-30.0, 90.0)
    assert len(points) == (lanes + 1) * 61  # every 2 m


def test_view_colours_read_on_dark_and_white_backgrounds() -> None:
    from record.logs.palette import MIN_CONTRAST, worst_contrast

    for rgba in (view.EGO_RGBA, view.CRASH_RGBA, view.OTHER_RGBA, view.EDGE_RGBA,
                 view.DIVIDER_RGBA):
        assert worst_contrast(rgba[:3]) >= MIN_CONTRAST, rgba


def test_encoded_cloud_is_the_plain_serialization() -> None:
    x, y = np.array([1.0, 2.5]), np.array([0.0, 4.0])
    rgba = np.array([view.EGO_RGBA, view.OTHER_RGBA], dtype=np.uint8)
    plain = view.point_cloud(x, y, rgba, 1_500_000_000).SerializeToString()
    packed = view._points(x, y, rgba).tobytes()
    assert view.encode_cloud(packed, 1_500_000_000) == plain


def test_rerun_reads_the_view_as_points(logs: dict[bool, Path]) -> None:
    """Rerun's own MCAP loader turns both topics into Points3D with colours."""
    reader_cls = pytest.importorskip("rerun.chunk").McapReader
    found: dict[str, set[str]] = {}
    for chunk in reader_cls(logs[True]).stream():
        found.setdefault(chunk.entity_path, set()).update(
            chunk.to_record_batch().schema.names)
    for topic in view.TOPICS:
        assert {"Points3D:positions", "Points3D:colors"} <= found[topic], topic
