"""ctypes mirrors of matchingd's wire types (``ipc-schema/src/lib.rs``).

Each class has the same fields, sizes, offsets and iceoryx2 type name as its Rust original; the
test ``tests/test_wire.py`` checks them against ``ipc-schema/wire-layout.json``, which the Rust
crate writes and keeps current. Poses are ``[x, y, z, qx, qy, qz, qw]`` in metres.
"""

from __future__ import annotations

import ctypes

import numpy as np

SCHEMA_VERSION = 1
"""Version of the whole schema; a message with another version is dropped and counted."""
MAX_CAMERAS = 4
"""Most cameras in one scene frame."""
MAX_SCENE_POINTS = 4 * 640 * 480
"""Most points in one scene frame."""
MAX_DEMOS = 2
"""Most demonstrations in one keypoint graph."""
DEMO_FRAMES = 10
"""Frames per demonstration in a keypoint graph."""
GRAPH_FRAMES = MAX_DEMOS * DEMO_FRAMES + 1
"""Frames of a keypoint graph: the demo frames, then the current frame."""
SCENE_NODES = 16
"""Scene nodes per frame."""
GRIPPER_NODES = 6
"""Gripper nodes per frame."""
GROUP_POINTS = 32
"""Points in each scene node's local group."""
CHUNK_ACTIONS = 8
"""Actions per chunk."""
MAX_JOINTS = 8
"""Most joints of an arm command or robot state."""
NO_ANCHOR = 0xFFFF_FFFF
"""``CloudPoint.anchor`` of a point without a ground-truth anchor."""
DEMO_LAST_FRAME = 1
"""``DemoFrameHeader.flags`` of a demo's last frame."""
DROP_REASONS = 10
"""Reasons a drop is counted under (``Heartbeat.dropped_by_reason``)."""
DROP_REASON_NAMES = (
    "unknown-version",
    "non-finite",
    "not-normalised",
    "over-capacity",
    "count-mismatch",
    "unknown-code",
    "future-stamp",
    "late",
    "refused",
    "other",
)
"""Each drop reason's name, by index (``drop_reason::NAMES`` in ipc-schema)."""

OBJECT_ID_NONE = 0
"""``CloudPoint.object_id`` of background pixels."""
OBJECT_ID_TABLE = 1
"""``CloudPoint.object_id`` of the table."""
OBJECT_ID_GRIPPER = 2
"""``CloudPoint.object_id`` of the gripper."""
OBJECT_ID_FIRST = 3
"""``CloudPoint.object_id`` of the first manipulated object (object i is 3 + i)."""

F32 = ctypes.c_float
U8 = ctypes.c_uint8
U32 = ctypes.c_uint32
U64 = ctypes.c_uint64
Pose = F32 * 7


class _Wire(ctypes.Structure):
    """A wire type: its iceoryx2 type name is ``matchingd/<Name>V1``."""

    _type_name = ""

    @classmethod
    def type_name(cls) -> str:
        """The iceoryx2 type name that services are matched by."""
        return cls._type_name

    def __repr__(self) -> str:
        fields = ", ".join(f"{name}={_plain(getattr(self, name))!r}" for name, *_ in self._fields_)
        return f"{type(self).__name__}({fields})"


def _plain(value: object) -> object:
    if isinstance(value, ctypes.Array):
        return [_plain(v) for v in value]
    return value


class MessageHeader(_Wire):
    """Opens every message: schema version, sequence number and monotonic capture time (ns)."""

    _type_name = "matchingd/MessageHeaderV1"
    _fields_ = [
        ("schema_version", U32),
        ("reserved", U32),
        ("sequence", U64),
        ("capture_stamp_nanos", U64),
    ]


class CameraInfo(_Wire):
    """One camera of a scene frame: size, ``k = [fx, fy, cx, cy]``, ``world_from_camera``
    (OpenCV axes) and the index of its first point."""

    _type_name = "matchingd/CameraInfoV1"
    _fields_ = [
        ("width", U32),
        ("height", U32),
        ("k", F32 * 4),
        ("world_from_camera", Pose),
        ("first_point", U32),
    ]


class CloudPoint(_Wire):
    """One point of an organized cloud (world frame, metres)."""

    _type_name = "matchingd/CloudPointV1"
    _fields_ = [
        ("position_in_world", F32 * 3),
        ("rgb", U8 * 3),
        ("valid", U8),
        ("object_id", U8),
        ("part_id", U8),
        ("reserved", U8 * 2),
        ("anchor", U32),
    ]


class SceneFrameHeader(_Wire):
    """Header of a scene frame; the points follow as the sample's slice."""

    _type_name = "matchingd/SceneFrameHeaderV1"
    _fields_ = [
        ("header", MessageHeader),
        ("camera_count", U32),
        ("gripper_closed", U32),
        ("cameras", CameraInfo * MAX_CAMERAS),
        ("world_from_gripper", Pose),
        ("anchor_points", U32),
    ]


class RobotState(_Wire):
    """The robot's state: gripper pose, gripper, joints."""

    _type_name = "matchingd/RobotStateV1"
    _fields_ = [
        ("header", MessageHeader),
        ("world_from_gripper", Pose),
        ("gripper_closed", U32),
        ("joint_count", U32),
        ("joints", F32 * MAX_JOINTS),
        ("reserved", U32),
    ]


class KeypointFrame(_Wire):
    """One frame of a keypoint graph, in that frame's gripper frame."""

    _type_name = "matchingd/KeypointFrameV1"
    _fields_ = [
        ("world_from_gripper", Pose),
        ("gripper_closed", U32),
        ("scene_nodes", (F32 * 3) * SCENE_NODES),
        ("scene_object", U8 * SCENE_NODES),
        ("scene_valid", U8 * SCENE_NODES),
        ("gripper_nodes", (F32 * 3) * GRIPPER_NODES),
        ("groups", ((F32 * 3) * GROUP_POINTS) * SCENE_NODES),
        ("group_len", U8 * SCENE_NODES),
    ]


class KeypointGraphHeader(_Wire):
    """Header of a keypoint graph; the frames follow as the sample's slice."""

    _type_name = "matchingd/KeypointGraphHeaderV2"
    _fields_ = [
        ("header", MessageHeader),
        ("episode_id", U64),
        ("scene_sequence", U64),
        ("demo_count", U32),
        ("frames_per_demo", U32),
        ("node_count", U32),
        ("node_anchor", U32 * SCENE_NODES),
        ("node_object", U8 * SCENE_NODES),
    ]


class Action(_Wire):
    """One action: ``current_from_action`` and a gripper command (> 0 closed)."""

    _type_name = "matchingd/ActionV1"
    _fields_ = [("current_from_action", Pose), ("gripper", F32)]


class ChunkRequest(_Wire):
    """The planner's request for the next chunk, seeded with the unexecuted actions."""

    _type_name = "matchingd/ChunkRequestV1"
    _fields_ = [
        ("header", MessageHeader),
        ("episode_id", U64),
        ("world_from_current", Pose),
        ("seed_count", U32),
        ("seed", Action * CHUNK_ACTIONS),
    ]


class ActionChunk(_Wire):
    """The policy's K actions relative to ``world_from_current``."""

    _type_name = "matchingd/ActionChunkV1"
    _fields_ = [
        ("header", MessageHeader),
        ("episode_id", U64),
        ("request_sequence", U64),
        ("world_from_current", Pose),
        ("count", U32),
        ("actions", Action * CHUNK_ACTIONS),
    ]


class ArmCommand(_Wire):
    """A command to the arm, valid until ``deadline_nanos`` (monotonic)."""

    _type_name = "matchingd/ArmCommandV1"
    _fields_ = [
        ("header", MessageHeader),
        ("episode_id", U64),
        ("world_from_gripper", Pose),
        ("gripper_close", U32),
        ("joint_count", U32),
        ("joint_targets", F32 * MAX_JOINTS),
        ("hold", U32),
        ("deadline_nanos", U64),
    ]


class DemoFrameHeader(_Wire):
    """One frame of a demo upload (request user header; the points follow as its slice)."""

    _type_name = "matchingd/DemoFrameHeaderV1"
    _fields_ = [
        ("header", MessageHeader),
        ("demo_id", U64),
        ("frame_index", U32),
        ("flags", U32),
        ("scene", SceneFrameHeader),
    ]


class DemoAck(_Wire):
    """The matcher's answer to a demo frame; ``persisted`` is 1 once the demo is on disk."""

    _type_name = "matchingd/DemoAckV1"
    _fields_ = [
        ("header", MessageHeader),
        ("demo_id", U64),
        ("frame_index", U32),
        ("status", U32),
        ("persisted", U32),
        ("frames_received", U32),
    ]


class EpisodeControl(_Wire):
    """Starts or stops an episode."""

    _type_name = "matchingd/EpisodeControlV1"
    _fields_ = [
        ("header", MessageHeader),
        ("command", U32),
        ("demo_count", U32),
        ("episode_id", U64),
        ("demo_ids", U64 * MAX_DEMOS),
    ]


class EpisodeAck(_Wire):
    """The answer to an episode command."""

    _type_name = "matchingd/EpisodeAckV1"
    _fields_ = [
        ("header", MessageHeader),
        ("episode_id", U64),
        ("status", U32),
        ("reserved", U32),
    ]


class Heartbeat(_Wire):
    """A role's periodic sign of life and its counters."""

    _type_name = "matchingd/HeartbeatV2"
    _fields_ = [
        ("header", MessageHeader),
        ("role", U32),
        ("pid", U32),
        ("processed", U64),
        ("dropped", U64),
        ("episode_id", U64),
        ("flag", U32),
        ("detail", U32),
        ("restarts", U32),
        ("dropped_by_reason", U32 * DROP_REASONS),
    ]


WIRE_TYPES: tuple[type[_Wire], ...] = (
    MessageHeader,
    CameraInfo,
    CloudPoint,
    SceneFrameHeader,
    RobotState,
    KeypointFrame,
    KeypointGraphHeader,
    Action,
    ChunkRequest,
    ActionChunk,
    ArmCommand,
    DemoFrameHeader,
    DemoAck,
    EpisodeControl,
    EpisodeAck,
    Heartbeat,
)
"""Every wire type, in the order of ``ipc-schema/src/lib.rs``."""

CLOUD_POINT_DTYPE = np.dtype(
    {
        "names": ["position_in_world", "rgb", "valid", "object_id", "part_id", "reserved", "anchor"],
        "formats": [("<f4", 3), ("u1", 3), "u1", "u1", "u1", ("u1", 2), "<u4"],
        "offsets": [0, 12, 15, 16, 17, 18, 20],
        "itemsize": 24,
    }
)
"""numpy dtype of ``CloudPoint``: an array of it can be copied into a sample as it is."""


class Status:
    """Status codes of acknowledgements."""

    OK = 0
    BAD_SCHEMA = 1
    BAD_MESSAGE = 2
    STORAGE_FAILED = 3
    UNKNOWN = 4
    TOO_LARGE = 5  # over a limit of the matcher's (matcher.max-demo-frames)

    NAMES = {
        0: "ok",
        1: "bad schema",
        2: "bad message",
        3: "storage failed",
        4: "unknown",
        5: "too large",
    }


class Hold:
    """Values of ``ArmCommand.hold``: why the arm holds (``MOVING`` when it does not)."""

    MOVING = 0  # executing a chunk, or coming to rest at its end
    NO_CHUNK = 1  # at rest, nothing to execute
    STALE_STATE = 2
    UNREACHABLE = 3
    UPSTREAM_DOWN = 4  # at rest, nothing to execute, and the camera, matcher or policy is down

    NAMES = {
        0: "moving",
        1: "no chunk",
        2: "stale robot state",
        3: "unreachable",
        4: "upstream down",
    }


class EpisodeCommand:
    """Episode commands."""

    START = 1
    STOP = 2


class Role:
    """Roles of the daemon (``Heartbeat.role``)."""

    SIM = 1
    CAPTURE = 2
    MATCHER = 3
    POLICY = 4
    PLANNER = 5

    NAMES = {1: "sim", 2: "capture", 3: "matcher", 4: "policy", 5: "planner"}


class Services:
    """Service names under ``matchingd/<instance>/``."""

    SCENE_FRAME = "scene_frame"
    ROBOT_STATE = "robot_state"
    KEYPOINT_GRAPH = "keypoint_graph"
    CHUNK_REQUEST = "chunk_request"
    ACTION_CHUNK = "action_chunk"
    ARM_COMMAND = "arm_command"
    DEMO = "demo"
    EPISODE = "episode"
    EPISODE_STATE = "episode_state"
    HEARTBEAT = "heartbeat"

    @staticmethod
    def name(instance: str, service: str) -> str:
        """``matchingd/<instance>/<service>``."""
        return f"matchingd/{instance}/{service}"
