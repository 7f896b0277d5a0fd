"""The protobuf schema of SCPS logs, built at run time (no protoc needed).

The schema is the contract between recording and everything downstream; it is documented
field by field in ``docs/log-format.md``. :data:`SCHEMA_VERSION` is written in every file's
``scps.run`` metadata and checked by the reader: bump it whenever a field changes meaning or
disappears (adding a field is backwards compatible and does not need a bump).
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from scps.costs import CONSTRAINT_NAMES, NORM_NAMES

SCHEMA_VERSION = 1
PACKAGE = "scps.log.v1"
STEP_TOPIC = "/scps/step"
EPISODE_TOPIC = "/scps/episode"
SCENE_TOPIC = "/scps/episode_scene"
RUN_METADATA = "scps.run"

#: per-action constraint and norm cost fields of a Step, named as the classes of scps.costs
CONSTRAINT_FIELDS: tuple[str, ...] = CONSTRAINT_NAMES
NORM_FIELDS: tuple[str, ...] = NORM_NAMES
BRANCH_NAMES = ("UNSUPERVISED", "FILTERED", "UNIFORM_COST", "PROJECTION", "SOLVED", "FIXED", "NAIVE")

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

# (name, type, repeated); a type that is not a scalar is a message or enum of this package
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "Tensor": [("values", "float", True), ("shape", "uint32", True)],
    "Scene": [
        ("x_m", "double", True),
        ("y_m", "double", True),
        ("vx_mps", "double", True),
        ("speed_mps", "double", True),
        ("heading_rad", "double", True),
        ("lane", "int32", True),
        ("target_lane", "int32", True),
        ("ego", "uint32", False),
        ("target_speeds_mps", "double", True),
        ("lanes_count", "uint32", False),
        ("lane_width_m", "double", False),
        ("vehicle_length_m", "double", False),
    ],
    "Step": [
        ("episode", "uint32", False),
        ("step", "uint32", False),
        ("is_first", "bool", False),
        ("is_last", "bool", False),
        ("is_terminal", "bool", False),
        ("sim_time_s", "double", False),
        ("observation", "Tensor", False),
        ("q_values", "double", True),
        ("probs_base", "double", True),
        ("probs_filtered", "double", True),
        ("probs_shaped", "double", True),
        ("beta", "double", False),
        ("kl", "double", False),
        ("branch", "Branch", False),
        ("action", "uint32", False),
        ("reward", "double", False),
        ("speed", "double", False),
        ("crashed", "bool", False),
        ("violation", "double", True),
        ("cost", "double", True),
        *[(name, "double", True) for name in CONSTRAINT_FIELDS + NORM_FIELDS],
        ("ttc_front", "double", False),
        ("scene", "Scene", False),
        ("seed", "uint64", False),
        ("truncated", "bool", False),
        ("ego_lane", "int32", False),
    ],
    "Column": [
        ("name", "string", False),
        ("dtype", "string", False),
        ("shape", "uint32", True),
        ("data", "bytes", False),
    ],
    "Episode": [
        ("episode", "uint32", False),
        ("seed", "uint64", False),
        ("length", "uint32", False),
        ("crashed", "bool", False),
        ("truncated", "bool", False),
        ("return", "double", False),
        ("cost", "double", False),
        ("violations", "uint32", False),
        ("mean_speed", "double", False),
        ("columns", "Column", True),
    ],
    "SceneColumns": [
        ("episode", "uint32", False),
        ("columns", "Column", True),
    ],
}


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name="scps_log_v1.proto", package=PACKAGE,
                                             syntax="proto3")
    enum = fdp.enum_type.add(name="Branch")
    for number, name in enumerate(BRANCH_NAMES):
        enum.value.add(name=f"BRANCH_{name}", number=number)
    for message_name, fields in _MESSAGES.items():
        message = fdp.message_type.add(name=message_name)
        for number, (name, type_name, repeated) in enumerate(fields, start=1):
            field = message.field.add(name=name, number=number, json_name=name)
            field.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if type_name in _SCALARS:
                field.type = _SCALARS[type_name]
            else:
                field.type = _F.TYPE_ENUM if type_name == "Branch" else _F.TYPE_MESSAGE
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
