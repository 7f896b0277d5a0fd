"""A view of the road in each log, in a schema that Rerun and Foxglove draw on their own.

Besides the SCPS messages, a log holds two topics of ``foxglove.PointCloud`` messages
(Foxglove's published protobuf schema, package ``foxglove-schemas-protobuf``), so that
``rerun run.mcap`` and Foxglove's 3D panel show the road and the vehicles over time without
``scps replay``; SCPS readers ignore them:

* ``/scps/view/road``: once per episode, at its first step: the lane lines as points every
  :data:`ROAD_SAMPLE_M` metres from :data:`BEHIND_M` behind the ego to :data:`AHEAD_M` ahead
  (edges darker than dividers).
* ``/scps/view/vehicles``: once per step, at the step's log time: one point per vehicle within
  that stretch, at its centre, in the scene's vehicle order (the ego green, red on a crash step;
  the others blue).

Frame ``ego`` follows the ego along the road, as ``scps replay``'s road does: x is metres ahead
of the ego's centre (highway-env's world x minus the ego's), y is highway-env's world y mirrored
(``y_view = -y``, lane index growing to the right) so that the frame is right-handed with z up
and lane 0 lies on the left. The viewers' cameras fit what they are shown, so a view that keeps
to the 120 m around the ego opens on that stretch (in the road's world frame, Rerun's 3D view
opened over a kilometre of road with the vehicles lost in it). Each point is ``x, y, z``
float32 and ``red, green, blue, alpha`` uint8 (16 bytes); the colours are the replay's
(:mod:`record.logs.palette`), which stand out on both a dark and a white background.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from record.logs import palette

ROAD_TOPIC = "/scps/view/road"
VEHICLES_TOPIC = "/scps/view/vehicles"
TOPICS = (ROAD_TOPIC, VEHICLES_TOPIC)
SCHEMA_NAME = "foxglove.PointCloud"
FRAME_ID = "ego"
#: distance between two drawn points of a lane line, metres
ROAD_SAMPLE_M = 2.0
#: the drawn stretch of road, metres behind and ahead of the ego's centre
BEHIND_M = 30.0
AHEAD_M = 90.0

Rgba = tuple[int, int, int, int]
EGO_RGBA: Rgba = (*palette.EGO, 255)
CRASH_RGBA: Rgba = (*palette.CRASH, 255)
OTHER_RGBA: Rgba = (*palette.OTHER, 255)
EDGE_RGBA: Rgba = (*palette.ROAD_EDGE, 255)
DIVIDER_RGBA: Rgba = (*palette.ROAD_DIVIDER, 255)

#: the packed point: (name, numpy type, PackedElementField type), in memory order
_LAYOUT = (("x", "<f4", PackedElementField.FLOAT32), ("y", "<f4", PackedElementField.FLOAT32),
           ("z", "<f4", PackedElementField.FLOAT32), ("red", "u1", PackedElementField.UINT8),
           ("green", "u1", PackedElementField.UINT8), ("blue", "u1", PackedElementField.UINT8),
           ("alpha", "u1", PackedElementField.UINT8))
_POINT = np.dtype([(name, kind) for name, kind, _ in _LAYOUT])
_FIELDS = [PackedElementField(name=name, type=kind,
                              offset=sum(np.dtype(k).itemsize for _, k, _ in _LAYOUT[:i]))
           for i, (name, _, kind) in enumerate(_LAYOUT)]


def file_descriptor_set() -> bytes:
    """The MCAP schema data of ``foxglove.PointCloud`` (its file and every dependency)."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(file: object) -> None:
        for dependency in file.dependencies:  # type: ignore[attr-defined]
            if dependency.name not in seen:
                seen.add(dependency.name)
                add(dependency)
        file.CopyToProto(fds.file.add())  # type: ignore[attr-defined]

    add(PointCloud.DESCRIPTOR.file)
    return fds.SerializeToString()


def _points(x_m: np.ndarray, y_m: np.ndarray, rgba: np.ndarray) -> np.ndarray:
    """(P,) packed points at (x, y), y mirrored, with colours ``rgba`` ((P, 4) uint8)."""
    points = np.zeros(len(x_m), dtype=_POINT)
    points["x"], points["y"] = x_m, -np.asarray(y_m)
    for channel, name in enumerate(("red", "green", "blue", "alpha")):
        points[name] = rgba[:, channel]
    return points


def point_cloud(x_m: np.ndarray, y_m: np.ndarray, rgba: np.ndarray, time_ns: int) -> PointCloud:
    """A PointCloud of points at (x, y) with colours ``rgba`` ((P, 4) uint8), y mirrored (the
    plain form of :func:`encode_cloud`)."""
    message = PointCloud(frame_id=FRAME_ID, point_stride=_POINT.itemsize, fields=_FIELDS,
                         data=_points(x_m, y_m, rgba).tobytes())
    message.timestamp.FromNanoseconds(time_ns)
    message.pose.orientation.w = 1.0
    return message


def _constant_part() -> bytes:
    message = PointCloud(frame_id=FRAME_ID, point_stride=_POINT.itemsize, fields=_FIELDS)
    message.pose.orientation.w = 1.0
    return message.SerializeToString()


_CONSTANT = _constant_part()


def encode_cloud(data: bytes, time_ns: int) -> bytes:
    """The serialized PointCloud of packed points ``data`` at ``time_ns``, byte for byte what
    ``point_cloud(...).SerializeToString()`` gives: the fields that never change (frame, pose,
    stride, field layout) are serialized once, between the timestamp (field 1) and the data
    (field 6), in field order."""
    stamp = PointCloud()
    stamp.timestamp.FromNanoseconds(time_ns)
    return stamp.SerializeToString() + _CONSTANT + PointCloud(data=data).SerializeToString()


def road_points(lanes_count: int, lane_width_m: float) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """(x, y, rgba) of the lane lines in the ego frame, sampled every :data:`ROAD_SAMPLE_M`
    from ``-BEHIND_M`` to ``AHEAD_M``."""
    xs = np.arange(-BEHIND_M, AHEAD_M + ROAD_SAMPLE_M / 2, ROAD_SAMPLE_M)
    lines = np.arange(lanes_count + 1)
    x = np.tile(xs, len(lines))
    y = np.repeat((lines - 0.5) * lane_width_m, len(xs))
    edge = np.repeat((lines == 0) | (lines == lanes_count), len(xs))
    rgba = np.where(edge[:, None], EDGE_RGBA, DIVIDER_RGBA).astype(np.uint8)
    return x, y, rgba


def vehicle_points(columns: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The vehicles of every step in the ego frame.

    Returns:
        (M,) packed points of the vehicles within the drawn stretch, steps one after the other,
        and (T + 1,) the byte offset of each step's points in their bytes.
    """
    counts = np.asarray(columns["scene_count"], dtype=np.int64)
    x, y = np.asarray(columns["scene_x_m"]), np.asarray(columns["scene_y_m"])
    starts = np.concatenate([[0], np.cumsum(counts)])
    ego_rows = starts[:-1] + np.asarray(columns["scene_ego"], dtype=np.int64)
    step_of = np.repeat(np.arange(len(counts)), counts)
    ahead = x - x[ego_rows][step_of]
    rgba = np.tile(np.array(OTHER_RGBA, dtype=np.uint8), (len(x), 1))
    rgba[ego_rows] = np.where(np.asarray(columns["crashed"], dtype=bool)[:, None], CRASH_RGBA,
                              EGO_RGBA)
    shown = (ahead >= -BEHIND_M) & (ahead <= AHEAD_M)
    per_step = np.bincount(step_of[shown], minlength=len(counts))
    offsets = np.concatenate([[0], np.cumsum(per_step)]) * _POINT.itemsize
    return _points(ahead[shown], y[shown], rgba[shown]), offsets


def episode_messages(columns: Mapping[str, np.ndarray],
                     times_ns: list[int]) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time, serialized PointCloud) of one episode's view: its road, then one
    vehicles message per step.

    Args:
        columns: the episode's step columns (``scene_*`` ragged, ``crashed``).
        times_ns: (T,) each step's log time.
    """
    road = road_points(int(np.max(columns["scene_lanes_count"])),
                       float(np.max(columns["scene_lane_width_m"])))
    yield ROAD_TOPIC, times_ns[0], encode_cloud(_points(*road).tobytes(), times_ns[0])
    points, offsets = vehicle_points(columns)
    data = points.tobytes()
    for t, time_ns in enumerate(times_ns):
        yield VEHICLES_TOPIC, time_ns, encode_cloud(data[offsets[t]:offsets[t + 1]], time_ns)
