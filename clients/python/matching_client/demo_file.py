"""Demo files: the MCAP format the daemon persists demos in (``demo-<id>.mcap``), read and
written with the ``mcap`` package and Foxglove's protobuf schemas (``pip install
'matching-client[mcap]'``).

A demo is written as the daemon writes a recording's scene frames
(``daemon/matchingd/src/scene_messages.rs``): Foxglove's well-known schemas, so it opens in
Foxglove — per camera ``/camera_N/calibration`` (``CameraCalibration``), ``/camera_N/image``
(``RawImage``, rgb8) and ``/camera_N/points`` (``PointCloud``: organized, world frame, fields
``x y z red green blue alpha object_id part_id anchor``, NaN without depth), ``/tf``
(``FrameTransforms``) when a camera appears or moves, ``/ground_truth/anchors`` (``PointCloud``)
and the JSON ``/scene_frame`` record closing each frame. The protobuf codecs are generated from
Foxglove's schemas for both languages (``foxglove`` in Rust, ``foxglove-schemas-protobuf`` here);
the JSON record's schema is the daemon's, checked by the tests. Demos of the older format 1
(topic ``/demo/frame``, encoding ``x-matchingd-demo-frame-v1``) are still read.
"""

from __future__ import annotations

import json
import os
import struct
import time
from typing import Any, Sequence

import numpy as np

from . import wire
from .client import Frame

TOPIC = "/demo/frame"
SCHEMA = "matchingd/DemoFrameV1"
ENCODING = "x-matchingd-demo-frame-v1"

_PACKED_POINT = np.dtype(
    [("position_in_world", "<f4", 3), ("rgb", "u1", 3), ("valid", "u1"), ("object_id", "u1"),
     ("part_id", "u1"), ("anchor", "<u4")]
)
_POINT_FIELDS = ("position_in_world", "rgb", "valid", "object_id", "part_id", "anchor")
_CAMERA = struct.Struct("<II4f7fI")


def decode_frame(data: bytes) -> Frame:
    """Decodes one ``x-matchingd-demo-frame-v1`` record; raises ``ValueError`` when truncated."""
    try:
        offset = 0
        (stamp,) = struct.unpack_from("<Q", data, offset)
        offset += 8
        pose = np.array(struct.unpack_from("<7f", data, offset), dtype=np.float32)
        offset += 28
        closed = data[offset] != 0
        offset += 1
        (camera_count,) = struct.unpack_from("<I", data, offset)
        offset += 4
        if camera_count > 64:
            raise ValueError(f"{camera_count} cameras")
        cameras = []
        for _ in range(camera_count):
            v = _CAMERA.unpack_from(data, offset)
            offset += _CAMERA.size
            cameras.append(wire.CameraInfo(v[0], v[1], (wire.F32 * 4)(*v[2:6]), wire.Pose(*v[6:13]), v[13]))
        anchor_points, count = struct.unpack_from("<II", data, offset)
        offset += 8
    except struct.error as e:
        raise ValueError(f"demo frame record truncated: {e}") from None
    if len(data) - offset != count * _PACKED_POINT.itemsize:
        raise ValueError(f"demo frame record claims {count} points in {len(data) - offset} bytes")
    packed = np.frombuffer(data, _PACKED_POINT, count, offset)
    points = np.zeros(count, wire.CLOUD_POINT_DTYPE)
    for name in _POINT_FIELDS:
        points[name] = packed[name]
    return Frame(pose, closed, cameras, points, anchor_points, stamp)


def encode_frame(frame: Frame) -> bytes:
    """Encodes one frame as an ``x-matchingd-demo-frame-v1`` record."""
    out = [struct.pack("<Q", frame.stamp_nanos), struct.pack("<7f", *[float(v) for v in frame.world_from_gripper]),
           bytes([int(bool(frame.gripper_closed))]), struct.pack("<I", len(frame.cameras))]
    for c in frame.cameras:
        out.append(_CAMERA.pack(c.width, c.height, *c.k, *c.world_from_camera, c.first_point))
    out.append(struct.pack("<II", frame.anchor_points, len(frame.points)))
    packed = np.zeros(len(frame.points), _PACKED_POINT)
    for name in _POINT_FIELDS:
        packed[name] = frame.points[name]
    out.append(packed.tobytes())
    return b"".join(out)


TF_TOPIC = "/tf"
ANCHORS_TOPIC = "/ground_truth/anchors"
SCENE_FRAME_TOPIC = "/scene_frame"
MAX_CAMERAS = 4

_LABELLED_NAMES = ["x", "y", "z", "red", "green", "blue", "alpha", "object_id", "part_id", "anchor"]
_LABELLED_OFFSETS = [0, 4, 8, 12, 13, 14, 15, 16, 17, 20]
LABELLED_POINT = np.dtype(
    {
        "names": _LABELLED_NAMES,
        "formats": ["<f4", "<f4", "<f4", "u1", "u1", "u1", "u1", "u1", "u1", "<u4"],
        "offsets": _LABELLED_OFFSETS,
        "itemsize": 24,
    }
)
"""A point of the labelled layout the daemon writes (``LABELLED_POINT_STRIDE``, 24 bytes)."""

SCENE_FRAME_SCHEMA: dict[str, Any] = {
    "$schema": "http://json-schema.org/draft-07/schema#",
    "title": "CapturedFrame",
    "description": "`/scene_frame`: a scene frame besides its clouds, logged after them, so it closes the\n"
    "frame: its clouds (`/camera_N/points`, organized) and anchors (`/ground_truth/anchors`)\n"
    "carry its capture time as their timestamp; the cameras' intrinsics are in\n"
    "`/camera_N/calibration` and their poses in `/tf`.",
    "type": "object",
    "properties": {
        "capture_unix_nanos": {"description": "When it was captured, Unix nanoseconds.", "type": "integer",
                               "format": "uint64", "minimum": 0},
        "cameras": {"description": "Its cameras (`camera_0` …).", "type": "integer", "format": "uint32",
                    "minimum": 0},
        "world_from_gripper": {"description": "`world_from_gripper` at capture, `[x, y, z, qx, qy, qz, qw]`, metres.",
                               "type": "array", "items": {"type": "number", "format": "float"},
                               "minItems": 7, "maxItems": 7},
        "gripper_closed": {"description": "The gripper was closed at capture.", "type": "boolean"},
    },
    "required": ["capture_unix_nanos", "cameras", "world_from_gripper", "gripper_closed"],
}
"""The JSON schema of ``/scene_frame`` records: the daemon's own (``CapturedFrame``), which the
tests compare with the one in a demo the daemon wrote."""


def _nanos(stamp: Any) -> int:
    return int(stamp.ToNanoseconds())


def decode_points(cloud: Any) -> np.ndarray:
    """The points of a ``foxglove.PointCloud`` in the labelled layout as a ``CLOUD_POINT_DTYPE``
    array, read by its declared fields (``object_id``, ``part_id``, ``anchor`` optional); a
    non-finite position marks a pixel without depth. Raises ``ValueError`` naming what is wrong."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField

    u8, u32, f32 = PackedElementField.UINT8, PackedElementField.UINT32, PackedElementField.FLOAT32
    kinds = {"x": (f32, "<f4"), "y": (f32, "<f4"), "z": (f32, "<f4"), "red": (u8, "u1"), "green": (u8, "u1"),
             "blue": (u8, "u1"), "object_id": (u8, "u1"), "part_id": (u8, "u1"), "anchor": (u32, "<u4")}
    stride = cloud.point_stride
    names, formats, offsets = [], [], []
    for f in cloud.fields:
        if f.name not in kinds:
            continue
        kind, fmt = kinds[f.name]
        if f.type != kind:
            raise ValueError(f"field {f.name} is of type {f.type}, not {kind}")
        if f.offset + np.dtype(fmt).itemsize > stride:
            raise ValueError(f"field {f.name} at byte {f.offset} does not fit a point of {stride} bytes")
        names.append(f.name)
        formats.append(fmt)
        offsets.append(f.offset)
    for needed in ("x", "y", "z", "red", "green", "blue"):
        if needed not in names:
            raise ValueError(f"the cloud has no field {needed}")
    if stride <= 0 or len(cloud.data) % stride:
        raise ValueError(f"{len(cloud.data)} bytes of points are not whole points of {stride} bytes")
    raw = np.frombuffer(cloud.data, np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                              "itemsize": stride}))
    points = np.zeros(len(raw), wire.CLOUD_POINT_DTYPE)
    xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1)
    valid = np.isfinite(xyz).all(axis=1)
    points["position_in_world"] = np.where(valid[:, None], xyz, 0.0)
    points["rgb"] = np.stack([raw["red"], raw["green"], raw["blue"]], axis=1)
    points["valid"] = valid
    points["object_id"] = raw["object_id"] if "object_id" in names else 0
    points["part_id"] = raw["part_id"] if "part_id" in names else 0
    points["anchor"] = raw["anchor"] if "anchor" in names else wire.NO_ANCHOR
    return points


class _Assembler:
    """Rebuilds frames from a demo's (or a recording's) messages, taken in order."""

    def __init__(self) -> None:
        self.calibrations: dict[int, tuple[int, int, tuple[float, float, float, float]]] = {}
        self.poses: dict[int, tuple[float, ...]] = {}
        self.clouds: dict[int, tuple[int, np.ndarray]] = {}
        self.anchors: tuple[int, np.ndarray] | None = None

    def message(self, topic: str, data: bytes) -> Frame | None:
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

        if topic.startswith("/camera_") and "/" in topic[1:]:
            camera_name, what = topic[len("/camera_"):].split("/", 1)
            camera = int(camera_name)
            if what == "calibration":
                c = CameraCalibration.FromString(data)
                if len(c.K) != 9:
                    raise ValueError(f"a calibration's K has {len(c.K)} values")
                self.calibrations[camera] = (c.width, c.height, (c.K[0], c.K[4], c.K[2], c.K[5]))
            elif what == "points":
                cloud = PointCloud.FromString(data)
                self.clouds[camera] = (_nanos(cloud.timestamp), decode_points(cloud))
            return None
        if topic == TF_TOPIC:
            for t in FrameTransforms.FromString(data).transforms:
                if t.child_frame_id.startswith("camera_"):
                    p, q = t.translation, t.rotation
                    self.poses[int(t.child_frame_id[len("camera_"):])] = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
            return None
        if topic == ANCHORS_TOPIC:
            cloud = PointCloud.FromString(data)
            self.anchors = (_nanos(cloud.timestamp), decode_points(cloud))
            return None
        if topic == SCENE_FRAME_TOPIC:
            return self.frame(json.loads(data))
        return None

    def frame(self, record: dict[str, Any]) -> Frame:
        at = int(record["capture_unix_nanos"])
        cameras, clouds = [], []
        first = 0
        for c in range(int(record["cameras"])):
            if c not in self.calibrations or c not in self.poses:
                raise ValueError(f"camera_{c} has no calibration or no transform before the frame")
            stamp, cloud = self.clouds.pop(c, (None, None))
            if stamp != at or cloud is None:
                raise ValueError(f"camera_{c} has no cloud captured with the frame ({at} ns)")
            width, height, k = self.calibrations[c]
            if len(cloud) != width * height:
                raise ValueError(f"camera_{c}'s cloud has {len(cloud)} points where its {width}x{height} image has "
                                 f"{width * height}")
            cameras.append(wire.CameraInfo(width, height, (wire.F32 * 4)(*k), wire.Pose(*self.poses[c]), first))
            clouds.append(cloud)
            first += len(cloud)
        anchors = np.zeros(0, wire.CLOUD_POINT_DTYPE)
        if self.anchors is not None and self.anchors[0] == at:
            anchors = self.anchors[1]
        self.anchors = None
        points = np.concatenate(clouds + [anchors]) if clouds else anchors
        return Frame(np.array(record["world_from_gripper"], dtype=np.float32), bool(record["gripper_closed"]),
                     cameras, points, len(anchors), at)


def read_demo(path: str | os.PathLike[str]) -> list[Frame]:
    """The frames of a demo MCAP file (either format), in order."""
    from mcap.reader import make_reader

    frames = []
    assembler = _Assembler()
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            try:
                if channel.topic == TOPIC:
                    if channel.message_encoding != ENCODING:
                        raise ValueError(f"encoding {channel.message_encoding}, expected {ENCODING}")
                    frames.append(decode_frame(message.data))
                else:
                    frame = assembler.message(channel.topic, message.data)
                    if frame is not None:
                        frames.append(frame)
            except (ValueError, KeyError) as e:
                raise ValueError(f"{path}: {channel.topic}, frame {len(frames)}: {e}") from None
    if not frames:
        raise ValueError(f"{path}: no demo frames (is it a matchingd demo file?)")
    return frames


def _descriptor_set(message_class: Any) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf message class (its file and imports)."""
    from google.protobuf import descriptor_pb2

    files = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(file: Any) -> None:
        if file.name in seen:
            return
        for dependency in file.dependencies:
            add(dependency)
        seen.add(file.name)
        proto = descriptor_pb2.FileDescriptorProto()
        file.CopyToProto(proto)
        files.file.append(proto)

    add(message_class.DESCRIPTOR.file)
    return files.SerializeToString()


def labelled_cloud(stamp_unix: int, points: np.ndarray) -> Any:
    """A ``foxglove.PointCloud`` (world frame) of ``CLOUD_POINT_DTYPE`` points in the labelled
    layout, NaN where a point is not valid."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    packed = np.zeros(len(points), LABELLED_POINT)
    valid = points["valid"] == 1
    for axis, name in enumerate("xyz"):
        packed[name] = np.where(valid, points["position_in_world"][:, axis], np.nan)
    for channel, name in enumerate(("red", "green", "blue")):
        packed[name] = points["rgb"][:, channel]
    packed["alpha"] = 255
    packed["object_id"] = points["object_id"]
    packed["part_id"] = points["part_id"]
    packed["anchor"] = points["anchor"]
    cloud = PointCloud(frame_id="world", point_stride=LABELLED_POINT.itemsize, data=packed.tobytes())
    cloud.timestamp.FromNanoseconds(stamp_unix)
    cloud.pose.orientation.w = 1.0
    for name, offset in zip(_LABELLED_NAMES, _LABELLED_OFFSETS):
        kind = PackedElementField.FLOAT32 if name in "xyz" else PackedElementField.UINT8
        cloud.fields.add(name=name, offset=offset, type=PackedElementField.UINT32 if name == "anchor" else kind)
    return cloud


def write_demo(path: str | os.PathLike[str], frames: Sequence[Frame]) -> None:
    """Writes frames as a demo MCAP file the daemon, Foxglove and ``read_demo`` read; each
    frame's monotonic stamp is moved onto the wall clock."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.writer import CompressionType, Writer

    wall_minus_monotonic = time.time_ns() - time.monotonic_ns()
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="matchingd", library="matching-client-py")
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}

        def channel(topic: str, message_class: Any | None) -> int:
            if topic not in channels:
                if message_class is None:
                    name, encoding, data = "CapturedFrame", "jsonschema", json.dumps(SCENE_FRAME_SCHEMA).encode()
                    message_encoding = "json"
                else:
                    name, encoding = message_class.DESCRIPTOR.full_name, "protobuf"
                    data, message_encoding = _descriptor_set(message_class), "protobuf"
                if name not in schemas:
                    schemas[name] = writer.register_schema(name, encoding, data)
                channels[topic] = writer.register_channel(topic, message_encoding, schemas[name])
            return channels[topic]

        poses: dict[int, tuple[float, ...]] = {}
        sequence = 0
        last_log = 0
        for frame in frames:
            at = max(0, frame.stamp_nanos + wall_minus_monotonic)
            log = max(at, last_log)
            last_log = log
            messages: list[tuple[str, Any | None, bytes]] = []
            moved = FrameTransforms()
            for c, cam in enumerate(frame.cameras):
                name = f"camera_{c}"
                view = frame.points[cam.first_point:cam.first_point + cam.width * cam.height]
                fx, fy, cx, cy = (float(v) for v in cam.k)
                calibration = CameraCalibration(frame_id=name, width=cam.width, height=cam.height,
                                                distortion_model="plumb_bob", D=[0.0] * 5,
                                                K=[fx, 0, cx, 0, fy, cy, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                                                P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])
                calibration.timestamp.FromNanoseconds(at)
                image = RawImage(frame_id=name, width=cam.width, height=cam.height, encoding="rgb8",
                                 step=cam.width * 3, data=np.ascontiguousarray(view["rgb"]).tobytes())
                image.timestamp.FromNanoseconds(at)
                messages += [(f"/{name}/calibration", CameraCalibration, calibration.SerializeToString()),
                             (f"/{name}/image", RawImage, image.SerializeToString()),
                             (f"/{name}/points", PointCloud, labelled_cloud(at, view).SerializeToString())]
                pose = tuple(float(v) for v in cam.world_from_camera)
                if poses.get(c) != pose:
                    poses[c] = pose
                    t = moved.transforms.add(parent_frame_id="world", child_frame_id=name)
                    t.timestamp.FromNanoseconds(at)
                    (t.translation.x, t.translation.y, t.translation.z) = pose[:3]
                    (t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w) = pose[3:]
            if moved.transforms:
                messages.append((TF_TOPIC, FrameTransforms, moved.SerializeToString()))
            anchors = frame.points[len(frame.points) - frame.anchor_points:]
            anchors = anchors[anchors["anchor"] != wire.NO_ANCHOR]
            messages.append((ANCHORS_TOPIC, PointCloud, labelled_cloud(at, anchors).SerializeToString()))
            record = {"capture_unix_nanos": at, "cameras": len(frame.cameras),
                      "world_from_gripper": [float(v) for v in frame.world_from_gripper],
                      "gripper_closed": bool(frame.gripper_closed)}
            messages.append((SCENE_FRAME_TOPIC, None, json.dumps(record).encode()))
            for topic, message_class, data in messages:
                writer.add_message(channel(topic, message_class), log, data, log, sequence=sequence)
                sequence += 1
        writer.finish()
