"""The Python client of matchingd: push demonstrations, control episodes, publish robot state and
scene frames, receive arm commands and action chunks, read status, over the daemon's iceoryx2
services (the same services and quality-of-service settings as the Rust client).
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, Iterable, Sequence, TypeVar

import iceoryx2 as iox2
import numpy as np

from . import wire
from .wire import CLOUD_POINT_DTYPE, Services, Status

DEFAULT_TIMEOUT_S = 10.0
"""How long requests wait for the daemon by default, seconds."""


class ClientError(Exception):
    """Something went wrong talking to the daemon."""


class DaemonTimeout(ClientError):
    """The daemon did not answer in time."""


class Refused(ClientError):
    """The daemon refused a request; ``status`` is a ``wire.Status`` code."""

    def __init__(self, what: str, status: int) -> None:
        super().__init__(f"the daemon refused {what}: status {status} ({Status.NAMES.get(status, '?')})")
        self.status = status


def monotonic_nanos() -> int:
    """Nanoseconds of CLOCK_MONOTONIC, the time base of every message."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


@dataclass
class Frame:
    """One observation: the scene (organized clouds of every camera, then any ground-truth anchor
    points) and the gripper at one instant. A demo is a list of frames; a scene frame is one."""

    world_from_gripper: np.ndarray
    """``[x, y, z, qx, qy, qz, qw]``, metres."""
    gripper_closed: bool
    cameras: list[wire.CameraInfo]
    """The cameras; ``first_point`` indexes ``points``."""
    points: np.ndarray
    """``CLOUD_POINT_DTYPE`` array: the cameras' organized points, camera after camera, then the
    anchor points."""
    anchor_points: int = 0
    """Ground-truth anchor points at the end of ``points``."""
    stamp_nanos: int = field(default_factory=monotonic_nanos)
    """Capture time, monotonic nanoseconds."""

    def check(self) -> None:
        """Raises ``ValueError`` naming what is wrong with the frame."""
        if self.points.dtype != CLOUD_POINT_DTYPE:
            raise ValueError(f"points have dtype {self.points.dtype}, expected wire.CLOUD_POINT_DTYPE")
        if len(self.cameras) > wire.MAX_CAMERAS:
            raise ValueError(f"{len(self.cameras)} cameras (at most {wire.MAX_CAMERAS})")
        if not 0 <= self.anchor_points <= len(self.points):
            raise ValueError(f"{self.anchor_points} anchor points in a frame of {len(self.points)} points")
        if len(self.points) > wire.MAX_SCENE_POINTS:
            raise ValueError(f"{len(self.points)} points (at most {wire.MAX_SCENE_POINTS})")
        pose = np.asarray(self.world_from_gripper, dtype=np.float64)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"world_from_gripper must be 7 finite numbers, got {pose}")
        for i, camera in enumerate(self.cameras):
            end = camera.first_point + camera.width * camera.height
            if end > len(self.points) - self.anchor_points:
                raise ValueError(f"camera {i} ({camera.width}x{camera.height} from point "
                                 f"{camera.first_point}) runs past the cloud of {len(self.points) - self.anchor_points} points")

    def scene_header(self, header: wire.MessageHeader) -> wire.SceneFrameHeader:
        """The frame's ``SceneFrameHeader``."""
        scene = wire.SceneFrameHeader()
        scene.header = header
        scene.camera_count = len(self.cameras)
        scene.gripper_closed = int(bool(self.gripper_closed))
        for i, camera in enumerate(self.cameras):
            scene.cameras[i] = camera
        scene.world_from_gripper[:] = [float(v) for v in self.world_from_gripper]
        scene.anchor_points = self.anchor_points
        return scene


T = TypeVar("T")
W = TypeVar("W", bound=ctypes.Structure)


def fixed_size(payload: type[W]) -> Callable[[Any], W]:
    """Decodes a sample of a fixed-size service into a copy of its ``payload``."""
    return lambda sample: payload.from_buffer_copy(sample.payload().contents)


def keypoint_graph(sample: Any) -> tuple[wire.KeypointGraphHeader, list[wire.KeypointFrame]]:
    """Decodes a keypoint-graph sample into copies of its header and frames (each demo's frames,
    then the current frame)."""
    header = wire.KeypointGraphHeader.from_buffer_copy(sample.user_header().contents)
    # iceoryx2 0.10's Python Slice.len() counts bytes for wide element types: the element count
    # comes from the sample header.
    count = sample.header.number_of_elements
    size = ctypes.sizeof(wire.KeypointFrame)
    raw = ctypes.string_at(sample.payload_ptr, count * size)
    return header, [wire.KeypointFrame.from_buffer_copy(raw, i * size) for i in range(count)]


class Subscription(Generic[T]):
    """A subscriber to one of the daemon's services; ``receive`` returns decoded copies."""

    def __init__(self, subscriber: Any, decode: Callable[[Any], T]) -> None:
        self._subscriber = subscriber
        self._decode = decode

    def receive(self) -> list[T]:
        """Every message received since the last call, oldest first (copies)."""
        out: list[T] = []
        while True:
            sample = self._subscriber.receive()
            if sample is None:
                return out
            out.append(self._decode(sample))
            sample.delete()

    def latest(self) -> T | None:
        """The newest message received since the last call, or None."""
        messages = self.receive()
        return messages[-1] if messages else None

    def wait(self, timeout_s: float, what: str = "a message") -> T:
        """The next message, waiting at most ``timeout_s`` seconds."""
        deadline = time.monotonic() + timeout_s
        while True:
            messages = self.receive()
            if messages:
                return messages[0]
            if time.monotonic() > deadline:
                raise DaemonTimeout(f"no {what} within {timeout_s} s (is `matchingd run` running for this instance?)")
            time.sleep(0.001)


class Client:
    """A connection to one daemon instance (the ``instance`` key of its config).

    >>> client = Client("default")                       # doctest: +SKIP
    >>> client.push_demo(1, frames)                      # doctest: +SKIP
    >>> client.start_episode(1, [1])                     # doctest: +SKIP
    >>> commands = client.arm_commands()                 # doctest: +SKIP
    >>> commands.wait(1.0)                               # doctest: +SKIP
    """

    def __init__(self, instance: str = "default", timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        self.instance = instance
        self.timeout_s = timeout_s
        self._sequence = 0
        self._node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"matching-client-py-{os.getpid()}"))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        demo = self._reqres(Services.DEMO, iox2.Slice[wire.CloudPoint], wire.DemoAck, wire.DemoFrameHeader)
        self._demo = (
            demo.client_builder()
            .initial_max_slice_len(1)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self._demo_notifier = self._notifier(Services.DEMO)
        self._episode = self._reqres(Services.EPISODE, wire.EpisodeControl, wire.EpisodeAck).client_builder().create()
        self._episode_notifier = self._notifier(Services.EPISODE)
        self._robot_state = self._pubsub(Services.ROBOT_STATE, wire.RobotState, 4).publisher_builder().create()
        self._robot_state_notifier = self._notifier(Services.ROBOT_STATE)
        self._scene: Any = None
        self._scene_notifier: Any = None
        self._heartbeat_publisher: Any = None
        self._heartbeat_notifier: Any = None
        self._heartbeat = Subscription(
            self._pubsub(Services.HEARTBEAT, wire.Heartbeat, 64).subscriber_builder().create(),
            fixed_size(wire.Heartbeat),
        )

    # --- services, with the QoS of clients/rust/src/services.rs -----------------------------
    def _service_name(self, service: str) -> iox2.ServiceName:
        return iox2.ServiceName.new(Services.name(self.instance, service))

    def _pubsub(self, service: str, payload: Any, buffer: int, header: Any = None) -> Any:
        builder = self._node.service_builder(self._service_name(service)).publish_subscribe(payload)
        if header is not None:
            builder = builder.user_header(header)
        try:
            return (
                builder.max_publishers(4)
                .max_subscribers(16)
                .max_nodes(32)
                .history_size(0)
                .subscriber_max_buffer_size(buffer)
                .enable_safe_overflow(True)
                .open_or_create()
            )
        except Exception as e:  # iceoryx2 raises its own exception types
            raise ClientError(f"opening service `{service}`: {e!r}") from e

    def _reqres(self, service: str, request: Any, response: Any, header: Any = None) -> Any:
        builder = self._node.service_builder(self._service_name(service)).request_response(request, response)
        if header is not None:
            builder = builder.request_header(header)
        try:
            return (
                builder.max_clients(8)
                .max_servers(2)
                .max_nodes(32)
                .max_active_requests_per_client(4)
                .max_response_buffer_size(4)
                .enable_safe_overflow_for_requests(False)
                .open_or_create()
            )
        except Exception as e:
            raise ClientError(f"opening service `{service}`: {e!r}") from e

    def _notifier(self, service: str) -> iox2.Notifier:
        try:
            event = (
                self._node.service_builder(self._service_name(service))
                .event()
                .max_notifiers(16)
                .max_listeners(16)
                .max_nodes(32)
                .open_or_create()
            )
            return event.notifier_builder().create()
        except Exception as e:
            raise ClientError(f"opening event `{service}`: {e!r}") from e

    def _next_header(self, stamp_nanos: int) -> wire.MessageHeader:
        self._sequence += 1
        return wire.MessageHeader(wire.SCHEMA_VERSION, 0, self._sequence, stamp_nanos)

    def _wait_response(self, pending: iox2.PendingResponse, response: type[W], role: str) -> W:
        deadline = time.monotonic() + self.timeout_s
        while True:
            answer = pending.receive()
            if answer is not None:
                value = response.from_buffer_copy(answer.payload().contents)
                answer.delete()
                return value
            if time.monotonic() > deadline:
                raise DaemonTimeout(
                    f"no answer from the daemon's {role} within {self.timeout_s} s "
                    "(is `matchingd run` running for this instance?)"
                )
            time.sleep(0.0002)

    # --- demos and episodes -----------------------------------------------------------------
    def push_demo(self, demo_id: int, frames: Sequence[Frame]) -> wire.DemoAck:
        """Uploads demo ``demo_id`` frame by frame; returns once the matcher has acknowledged that
        the whole demo is persisted (fsync). Raises ``Refused`` naming the frame it refused."""
        if not frames:
            raise ValueError("a demo needs at least one frame")
        for index, frame in enumerate(frames):
            try:
                frame.check()
            except ValueError as e:
                raise ValueError(f"frame {index} of demo {demo_id}: {e}") from None
        ack = wire.DemoAck()
        for index, frame in enumerate(frames):
            points = np.ascontiguousarray(frame.points)
            request = self._demo.loan_slice_uninit(len(points))
            header = self._next_header(frame.stamp_nanos)
            user = request.user_header().contents
            user.header = header
            user.demo_id = demo_id
            user.frame_index = index
            user.flags = wire.DEMO_LAST_FRAME if index + 1 == len(frames) else 0
            user.scene = frame.scene_header(header)
            ctypes.memmove(request.payload_ptr, points.ctypes.data, points.nbytes)
            pending = request.assume_init().send()
            self._demo_notifier.notify()
            ack = self._wait_response(pending, wire.DemoAck, "matcher")
            if ack.status != Status.OK:
                raise Refused(f"frame {index} of demo {demo_id}", ack.status)
        if ack.persisted != 1:
            raise Refused(f"demo {demo_id}: the last frame was acknowledged without persisting it",
                          Status.STORAGE_FAILED)
        return ack

    def push_demo_file(self, demo_id: int, path: str | os.PathLike[str]) -> wire.DemoAck:
        """Uploads a demo recorded as MCAP (``matchingd demo``'s ``demo-*.mcap``, see
        ``matching_client.demo_file``)."""
        from .demo_file import read_demo

        return self.push_demo(demo_id, read_demo(path))

    def _episode_request(self, control: wire.EpisodeControl) -> wire.EpisodeAck:
        pending = self._episode.send_copy(control)
        self._episode_notifier.notify()
        ack = self._wait_response(pending, wire.EpisodeAck, "matcher")
        if ack.status != Status.OK:
            raise Refused(f"episode command {control.command} for episode {control.episode_id}", ack.status)
        return ack

    def start_episode(self, episode_id: int, demo_ids: Iterable[int]) -> wire.EpisodeAck:
        """Starts episode ``episode_id`` imitating 1 or 2 persisted demos."""
        demos = list(demo_ids)
        if not 1 <= len(demos) <= wire.MAX_DEMOS:
            raise ValueError(f"an episode takes 1 or 2 demos, got {len(demos)}")
        control = wire.EpisodeControl()
        control.header = self._next_header(monotonic_nanos())
        control.command = wire.EpisodeCommand.START
        control.demo_count = len(demos)
        control.episode_id = episode_id
        for i, d in enumerate(demos):
            control.demo_ids[i] = d
        return self._episode_request(control)

    def stop_episode(self, episode_id: int) -> wire.EpisodeAck:
        """Stops episode ``episode_id``: the planner holds the arm."""
        control = wire.EpisodeControl()
        control.header = self._next_header(monotonic_nanos())
        control.command = wire.EpisodeCommand.STOP
        control.episode_id = episode_id
        return self._episode_request(control)

    # --- streams ------------------------------------------------------------------------------
    def publish_robot_state(self, world_from_gripper: Sequence[float] | np.ndarray, gripper_closed: bool,
                            joints: Sequence[float] = ()) -> None:
        """Publishes the robot's state (for a robot driver or a simulator outside the daemon)."""
        if len(joints) > wire.MAX_JOINTS:
            raise ValueError(f"{len(joints)} joints (at most {wire.MAX_JOINTS})")
        pose = [float(v) for v in world_from_gripper]
        if len(pose) != 7 or not all(np.isfinite(pose)):
            raise ValueError(f"world_from_gripper must be 7 finite numbers, got {pose}")
        state = wire.RobotState()
        state.header = self._next_header(monotonic_nanos())
        state.world_from_gripper[:] = pose
        state.gripper_closed = int(bool(gripper_closed))
        state.joint_count = len(joints)
        for i, q in enumerate(joints):
            state.joints[i] = q
        self._robot_state.send_copy(state)
        self._robot_state_notifier.notify()

    def publish_scene_frame(self, frame: Frame) -> None:
        """Publishes a scene frame (for a camera source outside the daemon: run the daemon without
        its `sim` and `capture` roles)."""
        frame.check()
        if self._scene is None:
            self._scene = (
                self._pubsub(Services.SCENE_FRAME, iox2.Slice[wire.CloudPoint], 2, wire.SceneFrameHeader)
                .publisher_builder()
                .initial_max_slice_len(1)
                .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
                .create()
            )
            self._scene_notifier = self._notifier(Services.SCENE_FRAME)
        points = np.ascontiguousarray(frame.points)
        sample = self._scene.loan_slice_uninit(len(points))
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(frame.scene_header(self._next_header(frame.stamp_nanos))),
                       ctypes.sizeof(wire.SceneFrameHeader))
        ctypes.memmove(sample.payload_ptr, points.ctypes.data, points.nbytes)
        sample.assume_init().send()
        self._scene_notifier.notify()

    def publish_heartbeat(self, beat: wire.Heartbeat) -> None:
        """Publishes a role's heartbeat (for a role that runs in Python, such as the RealSense
        camera source); its header is filled in here."""
        if self._heartbeat_publisher is None:
            self._heartbeat_publisher = (
                self._pubsub(Services.HEARTBEAT, wire.Heartbeat, 64).publisher_builder().create()
            )
            self._heartbeat_notifier = self._notifier(Services.HEARTBEAT)
        beat.header = self._next_header(monotonic_nanos())
        self._heartbeat_publisher.send_copy(beat)
        self._heartbeat_notifier.notify()

    def robot_states(self) -> Subscription[wire.RobotState]:
        """A subscription to the robot states the robot driver publishes."""
        return Subscription(self._pubsub(Services.ROBOT_STATE, wire.RobotState, 4).subscriber_builder().create(),
                            fixed_size(wire.RobotState))

    def arm_commands(self) -> Subscription[wire.ArmCommand]:
        """A subscription to the planner's arm commands."""
        return Subscription(self._pubsub(Services.ARM_COMMAND, wire.ArmCommand, 64).subscriber_builder().create(),
                            fixed_size(wire.ArmCommand))

    def action_chunks(self) -> Subscription[wire.ActionChunk]:
        """A subscription to the policy's action chunks."""
        return Subscription(self._pubsub(Services.ACTION_CHUNK, wire.ActionChunk, 16).subscriber_builder().create(),
                            fixed_size(wire.ActionChunk))

    def keypoint_graphs(self) -> Subscription[tuple[wire.KeypointGraphHeader, list[wire.KeypointFrame]]]:
        """A subscription to the matcher's keypoint graphs (for inspection and visualisation)."""
        return Subscription(
            self._pubsub(Services.KEYPOINT_GRAPH, iox2.Slice[wire.KeypointFrame], 2, wire.KeypointGraphHeader)
            .subscriber_builder()
            .create(),
            keypoint_graph,
        )

    def status(self) -> list[wire.Heartbeat]:
        """The heartbeats received since the last call (every role sends one about every 100 ms)."""
        return self._heartbeat.receive()

    def wait_for_roles(self, roles: Iterable[int], timeout_s: float = 30.0) -> None:
        """Waits until every role in ``roles`` (``wire.Role`` values) has sent a heartbeat."""
        missing = set(roles)
        deadline = time.monotonic() + timeout_s
        while missing:
            missing -= {beat.role for beat in self.status()}
            if time.monotonic() > deadline:
                names = ", ".join(wire.Role.NAMES.get(r, str(r)) for r in sorted(missing))
                raise DaemonTimeout(f"no heartbeat from {names} within {timeout_s} s")
            time.sleep(0.02)
