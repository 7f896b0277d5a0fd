"""The SCPS log schema: one declarative field table, and the protobuf messages built from it.

:data:`FIELDS` lists every field of the three messages that carry the log's data (``Step``,
its nested ``Scene`` and ``Episode``) in protobuf field-number order, each with the
:class:`Kind` that says where it lives and how it is laid out as a numpy column over an
episode's T steps. Everything else is derived from it: the protobuf messages (built at run time,
no protoc needed), the writer's step messages and its split of the columns between the
``SceneColumns`` and ``Episode`` messages (:mod:`record.logs.logfile`), the readers' row checks and
summary arrays (:mod:`record.logs.logread`), the scene columns (:mod:`record.sim.scenes`), analyze's step
and episode frames and replay's ragged slicing. ``tests/test_schema.py`` ties them together.

To add a field, append a :class:`LogField` at the end of its message's block (field numbers are
positions within a message: inserting one would renumber the fields after it and break every
log written before); ``docs/log-format.md`` documents each field and must name the new one.

The schema is the contract between recording and everything downstream. :data:`SCHEMA_VERSION`
is written in every file's ``scps.run`` metadata and checked by the reader: bump it whenever a
field changes meaning or disappears (adding a field is backwards compatible and does not need a
bump).
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from scps.costs import CONSTRAINT_NAMES, NORM_NAMES
from scps.shaping import Branch

SCHEMA_VERSION = 1
PACKAGE = "scps.log.v1"
STEP_TOPIC = "/scps/step"
EPISODE_TOPIC = "/scps/episode"
SCENE_TOPIC = "/scps/episode_scene"
RUN_METADATA = "scps.run"

#: per-action constraint and norm cost fields of a Step, named as the classes of scps.costs
CONSTRAINT_FIELDS: tuple[str, ...] = CONSTRAINT_NAMES
NORM_FIELDS: tuple[str, ...] = NORM_NAMES
#: the values of the Branch enum (``BRANCH_<name>`` = code), those of :class:`scps.Branch`
BRANCH_NAMES: tuple[str, ...] = tuple(branch.name for branch in Branch)
#: prefix of the columns of Scene fields
SCENE_PREFIX = "scene_"
#: the column giving each step's number of vehicles (the lengths of the ragged columns)
SCENE_COUNT = "scene_count"
SCENE_COUNT_DTYPE = "<u4"


class Kind(enum.Enum):
    """Where a field lives and how it is laid out as a column over an episode's T steps."""

    STEP = "step"
    """A Step scalar; column ``<name>`` (T,)."""
    ACTION = "action"
    """A Step repeated double, one per action; column ``<name>`` (T, K), (T, 0) when the run did
    not evaluate it (a constraint the profile does not enable)."""
    OBSERVATION = "observation"
    """The Step's ``Tensor``; column ``<name>`` (T, *shape) float32."""
    SCENE = "scene"
    """The Step's nested ``Scene`` message; its fields are the SCENE_* and VEHICLE kinds."""
    VEHICLE = "vehicle"
    """A Scene repeated field, one entry per vehicle; *ragged* column ``scene_<name>``
    (sum(scene_count),), stored in the episode's SceneColumns message."""
    SCENE_STEP = "scene_step"
    """A Scene scalar; column ``scene_<name>`` (T,)."""
    SCENE_ROW = "scene_row"
    """A Scene repeated field of the same length S at every step; column ``scene_<name>`` (T, S)."""
    SUMMARY = "summary"
    """An Episode scalar summarising the episode; an (E,) array over a log's episodes."""
    COLUMNS = "columns"
    """The Episode's ``Column`` list (every column but the ragged ones)."""


_MESSAGE_OF = {Kind.STEP: "Step", Kind.ACTION: "Step", Kind.OBSERVATION: "Step",
               Kind.SCENE: "Step", Kind.VEHICLE: "Scene", Kind.SCENE_STEP: "Scene",
               Kind.SCENE_ROW: "Scene", Kind.SUMMARY: "Episode", Kind.COLUMNS: "Episode"}
_REPEATED = frozenset({Kind.ACTION, Kind.VEHICLE, Kind.SCENE_ROW, Kind.COLUMNS})
_COLUMN_KINDS = frozenset({Kind.STEP, Kind.ACTION, Kind.OBSERVATION, Kind.VEHICLE,
                           Kind.SCENE_STEP, Kind.SCENE_ROW})


@dataclass(frozen=True)
class LogField:
    """One field of the log.

    Attributes:
        name: the protobuf field name.
        proto: a protobuf scalar type (``double``, ``uint32``...) or a message / enum of the
            package (``Tensor``, ``Scene``, ``Branch``, ``Column``).
        kind: where it lives and its column layout.
        dtype: numpy dtype (little-endian) of its column or summary array; "" for containers.
        frame: the column of ``analyze.load``'s step frame holding a STEP field ("" = the same
            name, None = not in the frame).
    """

    name: str
    proto: str
    kind: Kind
    dtype: str = ""
    frame: str | None = ""

    @property
    def message(self) -> str:
        """The message holding the field: ``Step``, ``Scene`` or ``Episode``."""
        return _MESSAGE_OF[self.kind]

    @property
    def repeated(self) -> bool:
        return self.kind in _REPEATED

    @property
    def column(self) -> str | None:
        """The name of its step column (None: the field has no column of its own)."""
        if self.kind not in _COLUMN_KINDS:
            return None
        return SCENE_PREFIX + self.name if self.message == "Scene" else self.name


def _step(name: str, proto: str, dtype: str, frame: str | None = "") -> LogField:
    return LogField(name, proto, Kind.STEP, dtype, frame)


def _action(name: str) -> LogField:
    return LogField(name, "double", Kind.ACTION, "<f8")


#: every data field of the log, in field-number order within each message (append only)
FIELDS: tuple[LogField, ...] = (
    # ---- Step: one decision
    _step("episode", "uint32", "<u4"),
    _step("step", "uint32", "<u4"),
    _step("is_first", "bool", "|b1"),
    _step("is_last", "bool", "|b1"),
    _step("is_terminal", "bool", "|b1"),
    _step("sim_time_s", "double", "<f8"),
    LogField("observation", "Tensor", Kind.OBSERVATION, "<f4"),
    _action("q_values"),
    _action("probs_base"),
    _action("probs_filtered"),
    _action("probs_shaped"),
    _step("beta", "double", "<f8", frame="beta_solved"),
    _step("kl", "double", "<f8"),
    _step("branch", "Branch", "<i1"),
    _step("action", "uint32", "<u4"),
    _step("reward", "double", "<f8"),
    _step("speed", "double", "<f8"),
    _step("crashed", "bool", "|b1"),
    _action("violation"),
    _action("cost"),
    *(_action(name) for name in CONSTRAINT_FIELDS + NORM_FIELDS),
    _step("ttc_front", "double", "<f8"),
    LogField("scene", "Scene", Kind.SCENE),
    _step("seed", "uint64", "<u8"),
    _step("truncated", "bool", "|b1"),
    _step("ego_lane", "int32", "<i4", frame=None),
    # ---- Scene: every vehicle of the road at the decision
    LogField("x_m", "double", Kind.VEHICLE, "<f8"),
    LogField("y_m", "double", Kind.VEHICLE, "<f8"),
    LogField("vx_mps", "double", Kind.VEHICLE, "<f8"),
    LogField("speed_mps", "double", Kind.VEHICLE, "<f8"),
    LogField("heading_rad", "double", Kind.VEHICLE, "<f8"),
    LogField("lane", "int32", Kind.VEHICLE, "<i4"),
    LogField("target_lane", "int32", Kind.VEHICLE, "<i4"),
    LogField("ego", "uint32", Kind.SCENE_STEP, "<u4"),
    LogField("target_speeds_mps", "double", Kind.SCENE_ROW, "<f8"),
    LogField("lanes_count", "uint32", Kind.SCENE_STEP, "<u4"),
    LogField("lane_width_m", "double", Kind.SCENE_STEP, "<f8"),
    LogField("vehicle_length_m", "double", Kind.SCENE_STEP, "<f8"),
    # ---- Episode: one finished episode
    LogField("episode", "uint32", Kind.SUMMARY, "<u4"),
    LogField("seed", "uint64", Kind.SUMMARY, "<u8"),
    LogField("length", "uint32", Kind.SUMMARY, "<u4"),
    LogField("crashed", "bool", Kind.SUMMARY, "|b1"),
    LogField("truncated", "bool", Kind.SUMMARY, "|b1"),
    LogField("return", "double", Kind.SUMMARY, "<f8"),
    LogField("cost", "double", Kind.SUMMARY, "<f8"),
    LogField("violations", "uint32", Kind.SUMMARY, "<u4"),
    LogField("mean_speed", "double", Kind.SUMMARY, "<f8"),
    LogField("columns", "Column", Kind.COLUMNS),
)


@functools.cache
def fields_of(*kinds: Kind) -> tuple[LogField, ...]:
    """The fields of the given kinds, in table order (cached: the writer asks per message)."""
    return tuple(f for f in FIELDS if f.kind in kinds)


# ------------------------------------------------------------------- derived column names
#: STEP fields -> column dtype
SCALAR_FIELDS: dict[str, str] = {f.name: f.dtype for f in fields_of(Kind.STEP)}
#: per-action fields of Step, (T, K) float64 columns
ACTION_FIELDS: tuple[str, ...] = tuple(f.name for f in fields_of(Kind.ACTION))
#: Episode summary fields -> dtype of their (E,) arrays
SUMMARY_FIELDS: dict[str, str] = {f.name: f.dtype for f in fields_of(Kind.SUMMARY)}
#: ragged per-vehicle columns (``scene_<f>``, sum(scene_count) rows) -> dtype; they are stored
#: in the episode's SceneColumns message, every other column in its Episode message
RAGGED_COLUMNS: dict[str, str] = {f.column: f.dtype for f in fields_of(Kind.VEHICLE)
                                  if f.column is not None}
#: every scene column (ragged, per step, per step rows, and ``scene_count``) -> dtype
SCENE_COLUMNS: dict[str, str] = {
    SCENE_COUNT: SCENE_COUNT_DTYPE,
    **{f.column: f.dtype for f in fields_of(Kind.VEHICLE, Kind.SCENE_STEP, Kind.SCENE_ROW)
       if f.column is not None}}
#: every step column of an episode, in table order (``scene_count`` first among the scene ones)
COLUMNS: dict[str, str] = {
    **{f.column: f.dtype for f in fields_of(Kind.STEP, Kind.ACTION, Kind.OBSERVATION)
       if f.column is not None},
    **SCENE_COLUMNS}


# ------------------------------------------------------------------- protobuf messages
_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "uint32": _F.TYPE_UINT32,
    "int32": _F.TYPE_INT32,
    "uint64": _F.TYPE_UINT64,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}
_ENUMS = {"Branch": BRANCH_NAMES}


def _table_message(message: str) -> list[tuple[str, str, bool]]:
    return [(f.name, f.proto, f.repeated) for f in FIELDS if f.message == message]


# (name, type, repeated), in message order: containers, then the table's messages
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "Tensor": [("values", "float", True), ("shape", "uint32", True)],
    "Scene": _table_message("Scene"),
    "Step": _table_message("Step"),
    "Column": [
        ("name", "string", False),
        ("dtype", "string", False),
        ("shape", "uint32", True),
        ("data", "bytes", False),
    ],
    "Episode": _table_message("Episode"),
    "SceneColumns": [
        ("episode", "uint32", False),
        ("columns", "Column", True),
    ],
}


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name="scps_log_v1.proto", package=PACKAGE,
                                             syntax="proto3")
    for enum_name, values in _ENUMS.items():
        enum_type = fdp.enum_type.add(name=enum_name)
        for number, name in enumerate(values):
            enum_type.value.add(name=f"{enum_name.upper()}_{name}", number=number)
    for message_name, fields in _MESSAGES.items():
        message = fdp.message_type.add(name=message_name)
        for number, (name, type_name, repeated) in enumerate(fields, start=1):
            field = message.field.add(name=name, number=number, json_name=name)
            field.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if type_name in _SCALARS:
                field.type = _SCALARS[type_name]
            else:
                field.type = _F.TYPE_ENUM if type_name in _ENUMS else _F.TYPE_MESSAGE
                field.type_name = f".{PACKAGE}.{type_name}"
    return fdp


def _build_classes() -> dict[str, Any]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name in _MESSAGES
    }


MESSAGE_CLASSES = _build_classes()
Step = MESSAGE_CLASSES["Step"]
Scene = MESSAGE_CLASSES["Scene"]
Tensor = MESSAGE_CLASSES["Tensor"]
Episode = MESSAGE_CLASSES["Episode"]
Column = MESSAGE_CLASSES["Column"]
SceneColumns = MESSAGE_CLASSES["SceneColumns"]


def file_descriptor_set(message_name: str) -> bytes:
    """Serialized FileDescriptorSet holding the schema, as embedded in MCAP schema records.

    Args:
        message_name: unused except for validation; every message lives in one file.
    """
    if message_name not in _MESSAGES:
        raise KeyError(message_name)
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(_file_descriptor())
    return fds.SerializeToString()
