"""The field table (``record.logs.schema.FIELDS``) against everything derived from it.

The protobuf messages, the writer, the readers, the scene columns, analyze's frames, replay's
slicing and the docs all follow the one table; these tests tie each of them to it, and to the
logs written before: the shipped fixture (recorded by an earlier version) must keep every field
number and type, and rewriting its episodes must give its exact bytes.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from log_reference import iter_steps
from mcap.reader import make_reader

from record.logs import schema
from record.logs.logfile import EpisodeRecord, LogWriter
from record.logs.logread import episode_records, read_columns, read_log
from record.logs.schema import COLUMNS, FIELDS, RAGGED_COLUMNS, SCENE_COLUMNS, Kind, fields_of
from scps.shaping import Branch

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURE = REPO_ROOT / "tests" / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"
DOCS = REPO_ROOT / "docs" / "log-format.md"


def _embedded_descriptor(path: Path) -> descriptor_pb2.FileDescriptorProto:
    """The schema file embedded in a log's Step schema record."""
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    data = next(s.data for s in summary.schemas.values() if s.name == f"{schema.PACKAGE}.Step")
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    (file,) = fds.file
    return file


def _built_descriptor() -> descriptor_pb2.FileDescriptorProto:
    (file,) = descriptor_pb2.FileDescriptorSet.FromString(
        schema.file_descriptor_set("Step")).file
    return file


def test_messages_hold_the_table_fields_in_order() -> None:
    built = {m.name: m for m in _built_descriptor().message_type}
    for message in ("Step", "Scene", "Episode"):
        table = [f for f in FIELDS if f.message == message]
        fields = list(built[message].field)
        assert [f.name for f in fields] == [f.name for f in table]
        assert [f.number for f in fields] == list(range(1, len(table) + 1))
        for field, entry in zip(fields, table, strict=True):
            repeated = field.label == descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
            assert repeated == entry.repeated, entry.name
            assert field.type_name.endswith(f".{entry.proto}") or field.type_name == "", entry


def test_table_names_are_unique_per_message_and_column() -> None:
    for message in ("Step", "Scene", "Episode"):
        names = [f.name for f in FIELDS if f.message == message]
        assert len(names) == len(set(names)), message
    columns = [f.column for f in FIELDS if f.column is not None] + [schema.SCENE_COUNT]
    assert len(columns) == len(set(columns)) == len(COLUMNS)


def test_every_field_of_an_old_log_keeps_its_number_and_type() -> None:
    """Append-only: the fixture's embedded schema is a prefix of today's, message by message."""
    old, new = _embedded_descriptor(FIXTURE), _built_descriptor()
    new_messages = {m.name: m for m in new.message_type}
    for message in old.message_type:
        current = list(new_messages[message.name].field)
        assert list(message.field) == current[:len(message.field)], message.name
    new_enums = {e.name: e for e in new.enum_type}
    for enum in old.enum_type:
        assert list(enum.value) == list(new_enums[enum.name].value)[:len(enum.value)]


def test_branch_enum_is_scps_branch() -> None:
    (enum,) = [e for e in _built_descriptor().enum_type if e.name == "Branch"]
    assert [(v.name, v.number) for v in enum.value] == [
        (f"BRANCH_{b.name}", int(b)) for b in Branch]


def test_rewriting_an_old_log_gives_its_bytes(tmp_path: Path) -> None:
    """The writer's messages and chunks are those of the writer that recorded the fixture (which
    predates the road view; tests/test_view.py checks the view leaves the SCPS messages as
    they are)."""
    metadata = {k: v for k, v in read_log(FIXTURE).metadata.items() if k != "schema_version"}
    out = tmp_path / "rewritten.mcap"
    with LogWriter(out, metadata, view=False) as log:
        for record in episode_records(FIXTURE):
            log.write_episode(record)
        log.mark_complete()
    assert out.read_bytes() == FIXTURE.read_bytes()


@pytest.mark.parametrize("log", ["fixture", "recorded"])
def test_logs_hold_exactly_the_table_columns(log: str, request: pytest.FixtureRequest) -> None:
    """The recorder (and the recorder that wrote the fixture) writes every table column with
    its dtype; the ragged ones have one row per vehicle and live in SceneColumns."""
    path = FIXTURE if log == "fixture" else request.getfixturevalue("recorded_log")
    contents, columns = read_columns(path)
    assert set(columns) == set(COLUMNS)
    for name, dtype in COLUMNS.items():
        assert columns[name].dtype == np.dtype(dtype), name
    vehicles, steps = int(columns[schema.SCENE_COUNT].sum()), len(columns["step"])
    assert vehicles != steps
    for name, values in columns.items():
        assert len(values) == (vehicles if name in RAGGED_COLUMNS else steps), name
    for episode, scene in zip(contents.episodes, contents.scene_messages(), strict=True):
        assert {c.name for c in scene.columns} == set(RAGGED_COLUMNS)
        assert not {c.name for c in episode.columns} & set(RAGGED_COLUMNS)
    summaries = contents.summaries()
    assert list(summaries) == [f.name for f in fields_of(Kind.SUMMARY)]
    np.testing.assert_array_equal(summaries["length"],
                                  [e.length for e in contents.episodes])


def test_step_messages_equal_the_columns_field_by_field() -> None:
    """Every table field of every decoded Step message equals its row of the columns."""
    _, columns = read_columns(FIXTURE)
    steps = list(iter_steps(FIXTURE))
    counts = columns[schema.SCENE_COUNT].astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    for t, step in enumerate(steps):
        for f in fields_of(Kind.STEP, Kind.ACTION):
            np.testing.assert_array_equal(np.asarray(getattr(step, f.name)),
                                          columns[f.name][t], f.name)
        np.testing.assert_array_equal(np.asarray(step.observation.values, dtype=np.float32),
                                      columns["observation"][t].ravel())
        for f in fields_of(Kind.VEHICLE, Kind.SCENE_STEP, Kind.SCENE_ROW):
            column = columns[f"{schema.SCENE_PREFIX}{f.name}"]
            expected = column[offsets[t]:offsets[t + 1]] if f.kind is Kind.VEHICLE else column[t]
            np.testing.assert_array_equal(np.asarray(getattr(step.scene, f.name)), expected,
                                          f.name)
    assert len(steps) == len(columns["step"])


def test_writer_refuses_a_record_without_a_table_column(tmp_path: Path) -> None:
    record = episode_records(FIXTURE)[0]
    columns = {k: v for k, v in record.columns.items() if k != "scene_heading_rad"}
    with LogWriter(tmp_path / "x.mcap", {}) as log, \
            pytest.raises(ValueError, match="scene_heading_rad"):
        log.write_episode(EpisodeRecord(columns, record.summary))


def test_live_scene_columns_are_the_table_scene_columns() -> None:
    from record.sim.envs import make_env, resolve_env
    from record.sim.scenes import live_scene_columns

    env = make_env(resolve_env("in-distribution")[1])
    try:
        env.reset(seed=0)
        live = live_scene_columns(env)
    finally:
        env.close()
    assert {k: v.dtype for k, v in live.items()} == {
        k: np.dtype(d) for k, d in SCENE_COLUMNS.items()}


def test_analyze_frames_and_replay_follow_the_table() -> None:
    from analyze.load import STEP_SCALARS, load
    from replay.selection import take_steps

    dataset = load([FIXTURE], per_action=True)
    step_fields = [f for f in fields_of(Kind.STEP) if f.frame is not None]
    assert list(STEP_SCALARS) == [f.name for f in step_fields]
    for f in step_fields:
        assert dataset.steps[f.frame or f.name].dtype == np.dtype(f.dtype), f.name
    for name in schema.ACTION_FIELDS:
        assert f"{name}_FASTER" in dataset.steps
    assert set(schema.SUMMARY_FIELDS) <= set(dataset.episodes.columns)
    _, columns = read_columns(FIXTURE)
    last = len(columns["step"]) - 1
    taken = take_steps(columns, [last])
    assert len(taken["scene_x_m"]) == columns[schema.SCENE_COUNT][last]
    np.testing.assert_array_equal(taken["scene_x_m"],
                                  columns["scene_x_m"][-int(columns[schema.SCENE_COUNT][last]):])


def test_docs_name_every_field() -> None:
    documented = set(re.findall(r"`([A-Za-z_]+)`", DOCS.read_text()))
    missing = [f.name for f in FIELDS if f.name not in documented]
    missing += [c for c in COLUMNS if c not in documented and c.startswith(schema.SCENE_PREFIX)]
    assert not missing, f"docs/log-format.md does not name {missing}"
