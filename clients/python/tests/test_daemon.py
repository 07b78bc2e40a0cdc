"""A Python process pushes a demo to a running daemon, starts an episode, streams scene frames and
robot state, and receives arm commands; the daemon refuses bad requests with clear statuses."""

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from matching_client import Frame, Refused, wire
from matching_client.cloud import camera_info
from matching_client.daemon import Daemon, find_matchingd
from matching_client.demo_file import SCENE_FRAME_SCHEMA, read_demo, write_demo

try:
    find_matchingd()
except FileNotFoundError as e:  # pragma: no cover - CI builds it first
    pytest.skip(str(e), allow_module_level=True)

DOWN = [1.0, 0.0, 0.0, 0.0]  # gripper z axis pointing down: a rotation of π about x


def box_frame(box_centre: np.ndarray, gripper: np.ndarray, closed: bool) -> Frame:
    """A frame of one 6 cm box: a 1-camera 8×8 cloud of its top and 96 anchors on its faces."""
    rng = np.random.default_rng(7)  # the same anchors (ids) in every frame
    face_points = rng.uniform(-0.03, 0.03, size=(96, 3))
    axis = np.arange(96) % 3
    face_points[np.arange(96), axis] = np.where(np.arange(96) % 2 == 0, -0.03, 0.03)
    cloud = np.zeros(64, wire.CLOUD_POINT_DTYPE)
    u, v = np.meshgrid(np.linspace(-0.03, 0.03, 8), np.linspace(-0.03, 0.03, 8))
    cloud["position_in_world"] = np.stack([u.ravel(), v.ravel(), np.full(64, 0.03)], 1) + box_centre
    cloud["valid"] = 1
    cloud["object_id"] = wire.OBJECT_ID_FIRST
    cloud["anchor"] = wire.NO_ANCHOR
    anchors = np.zeros(96, wire.CLOUD_POINT_DTYPE)
    anchors["position_in_world"] = face_points + box_centre
    anchors["valid"] = 1
    anchors["object_id"] = wire.OBJECT_ID_FIRST
    anchors["anchor"] = np.arange(96)
    camera = camera_info(8, 8, (8.0, 8.0, 3.5, 3.5), [box_centre[0], box_centre[1], 0.8, *DOWN], 0)
    return Frame(np.array([*gripper, *DOWN]), closed, [camera], np.concatenate([cloud, anchors]), 96)


def approach_demo(box_centre: np.ndarray) -> list[Frame]:
    """The gripper descends onto the box from 25 cm above it, closes, and lifts it."""
    frames = []
    for i in range(16):
        height = 0.25 - 0.2 * min(i, 10) / 10
        closed = i >= 11
        lifted = box_centre + [0, 0, 0.1 * max(0, i - 12) / 3]
        frames.append(box_frame(lifted, box_centre + [0, 0, height + 0.1 * max(0, i - 12) / 3], closed))
        frames[-1].stamp_nanos = i * 100_000_000 + 1
    return frames


def test_push_a_demo_and_receive_arm_commands(tmp_path) -> None:
    demo = approach_demo(np.array([0.5, 0.0, 0.03]))
    # The demo survives a round trip through the daemon's MCAP format (Foxglove's schemas), its
    # stamps moved onto the wall clock with their spacing kept.
    write_demo(tmp_path / "demo.mcap", demo)
    from_file = read_demo(tmp_path / "demo.mcap")
    assert len(from_file) == len(demo)
    assert np.array_equal(from_file[5].points, demo[5].points)
    assert from_file[5].anchor_points == demo[5].anchor_points
    assert np.allclose(from_file[5].cameras[0].world_from_camera, demo[5].cameras[0].world_from_camera)

    def spacing(frames: list[Frame]) -> list[int]:
        return [f.stamp_nanos - frames[0].stamp_nanos for f in frames]

    assert spacing(from_file) == spacing(demo)
    # The retargeting baseline: the assertions below are about where retargeting moves the gripper.
    with Daemon(work_dir=tmp_path / "daemon", sections={"policy": {"kind": "retarget"}}) as client:
        ack = client.push_demo_file(41, tmp_path / "demo.mcap")
        assert ack.persisted == 1 and ack.frames_received == len(demo)
        # The daemon's persisted file reads back in Python as what was pushed.
        persisted = read_demo(tmp_path / "daemon" / "data" / "demos" / "demo-0000000041.mcap")
        assert spacing(persisted) == spacing(demo)
        # Its JSON record has the schema this client writes: one description for both.
        with open(tmp_path / "daemon" / "data" / "demos" / "demo-0000000041.mcap", "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert json.loads(schemas["/scene_frame"].data) == SCENE_FRAME_SCHEMA
        assert schemas["/camera_0/points"].name == "foxglove.PointCloud"
        assert np.array_equal(persisted[-1].points, demo[-1].points)
        assert persisted[-1].gripper_closed and persisted[-1].anchor_points == 96
        commands, chunks, graphs = client.arm_commands(), client.action_chunks(), client.keypoint_graphs()
        client.start_episode(7, [41])
        box = np.array([0.45, 0.1, 0.03])  # moved
        gripper = box + [0.0, 0.0, 0.25]
        moving = []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and len(moving) < 5:
            client.publish_robot_state([*gripper, *DOWN], False)
            client.publish_scene_frame(box_frame(box, gripper, False))
            time.sleep(0.05)
            moving += [c for c in commands.receive() if c.episode_id == 7 and not c.hold]
        assert len(moving) >= 5, "no arm commands for the episode within 30 s"
        chunk = next(c for c in chunks.receive() if c.episode_id == 7)
        assert chunk.count == wire.CHUNK_ACTIONS
        header, frames = graphs.receive()[-1]
        assert header.episode_id == 7 and header.demo_count == 1
        assert len(frames) == header.frames_per_demo + 1  # the demo's keyframes, then the current one
        current = frames[-1]
        assert sum(current.scene_valid) == wire.SCENE_NODES and set(current.scene_object) == {wire.OBJECT_ID_FIRST}
        # Node identities travel in the header: one per node, on the object the frames name.
        assert header.node_count == wire.SCENE_NODES
        assert list(header.node_object) == list(current.scene_object)
        assert abs(current.world_from_gripper[2] - gripper[2]) < 1e-6
        target = np.array(moving[-1].world_from_gripper[:3])
        assert np.all(np.isfinite(target))
        # The retargeted motion heads down towards the moved box, not the demo's box.
        assert target[2] < gripper[2]
        assert np.linalg.norm(target[:2] - box[:2]) < np.linalg.norm(target[:2] - [0.5, 0.0])
        assert moving[-1].deadline_nanos > moving[-1].header.capture_stamp_nanos
        # Every role is still beating after the episode (waits for each one's next heartbeat; the
        # heartbeats since the last drain may not yet include all three).
        client.wait_for_roles((wire.Role.MATCHER, wire.Role.POLICY, wire.Role.PLANNER), timeout_s=5.0)
        client.stop_episode(7)


def test_bad_requests_get_named_errors(tmp_path) -> None:
    with Daemon(work_dir=tmp_path / "daemon") as client:
        with pytest.raises(Refused, match="unknown"):
            client.start_episode(1, [12345])
        bad = box_frame(np.array([0.5, 0.0, 0.03]), np.array([0.5, 0.0, 0.3]), False)
        bad.points["position_in_world"][3] = np.nan
        with pytest.raises(Refused, match="frame 0 of demo 2.*bad message"):
            client.push_demo(2, [bad])
        with pytest.raises(ValueError, match="1 or 2 demos"):
            client.start_episode(1, [])
        with pytest.raises(ValueError, match="anchor points"):
            client.push_demo(3, [Frame(np.zeros(7), False, [], np.zeros(1, wire.CLOUD_POINT_DTYPE), 5)])
        # The daemon is still up and answers.
        assert client.push_demo(4, approach_demo(np.array([0.5, 0.0, 0.03]))).persisted == 1
