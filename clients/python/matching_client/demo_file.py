"""Demo files: the MCAP format the daemon persists demos in (``demo-<id>.mcap``, topic
``/demo/frame``, encoding ``x-matchingd-demo-frame-v1``, see ``daemon/matchingd/src/demo_store.rs``),
read and written with the ``mcap`` package (``pip install 'matching-client[mcap]'``).
"""

from __future__ import annotations

import os
import struct
from typing import Sequence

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


def read_demo(path: str | os.PathLike[str]) -> list[Frame]:
    """The frames of a demo MCAP file, in order."""
    from mcap.reader import make_reader

    frames = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=[TOPIC]):
            if channel.message_encoding != ENCODING:
                raise ValueError(f"{path}: channel {TOPIC} has encoding {channel.message_encoding}, expected {ENCODING}")
            try:
                frames.append(decode_frame(message.data))
            except ValueError as e:
                raise ValueError(f"{path}: frame {len(frames)}: {e}") from None
    if not frames:
        raise ValueError(f"{path}: no {TOPIC} messages (is it a matchingd demo file?)")
    return frames


def write_demo(path: str | os.PathLike[str], frames: Sequence[Frame]) -> None:
    """Writes frames as a demo MCAP file the daemon and ``read_demo`` read."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="matchingd", library="matching-client-py")
        schema = writer.register_schema(SCHEMA, ENCODING, b"little-endian, see daemon/matchingd/src/demo_store.rs")
        channel = writer.register_channel(TOPIC, ENCODING, schema)
        for i, frame in enumerate(frames):
            writer.add_message(channel, frame.stamp_nanos, encode_frame(frame), frame.stamp_nanos, sequence=i)
        writer.finish()
