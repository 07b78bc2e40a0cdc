"""RealSense cameras as the daemon's camera source (``pyrealsense2``, the ``realsense`` extra).

Each camera streams depth (z16) and colour (rgb8) at the same size; depth is aligned to colour
by librealsense (``rs.align``), back-projected with the colour stream's intrinsics and placed in
the world by the camera's ``world_from_camera`` from a calibration file (OpenCV camera axes,
metres). Every ``1 / rate_hz`` seconds the newest view of every camera becomes one scene frame,
with the newest robot state the robot driver published (the gripper pose of the frame), sent to
the matcher through the client. The cameras are not hardware-synchronised: a frame holds each
camera's newest image.

A camera that delivers nothing for ``stall_timeout_s`` (unplugged, a stalled stream) is lost:
the source says so in its heartbeat (``flag``: bit ``i`` set while camera ``i`` of the
calibration is lost; the planner holds its arm while any is), publishes no frame, and reopens the
camera every ``reconnect_s`` until it streams again.

The same code plays back librealsense recordings (``<dir>/<serial>.db3``, one per camera) instead
of live cameras, and writes them (``record``). ``write_recording`` makes such a file from depth
and colour arrays through librealsense's software device (rendered scenes, for tests).

``python -m matching_client.realsense run ...`` is what the daemon's capture role runs with
``capture.source = "realsense"``; ``... list`` prints the serial numbers of connected cameras.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import wire
from .client import Client, Frame, monotonic_nanos
from .cloud import RgbdView, frame_from_views, matrix_from_pose7

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the client supports 3.10, whose standard library has no TOML reader
    import tomli as tomllib

RECORDING_SUFFIX = ".db3"
"""The extension librealsense 2.59 wants for its recordings."""


def _rs() -> Any:
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError as e:  # pragma: no cover - the extra is installed in the tests
        raise ImportError(
            f"RealSense cameras need pyrealsense2 ({e}): pip install 'matching-client[realsense]', "
            "and on Debian: sudo apt-get install libusb-1.0-0"
        ) from None
    return rs


# --- calibration files ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraCalibration:
    """One camera's serial number and pose in the world (OpenCV axes: x right, y down, z forward)."""

    serial: str
    world_from_camera: np.ndarray
    """``[x, y, z, qx, qy, qz, qw]``, metres."""
    reprojection_error_px: float | None = None
    """RMS reprojection error of the calibration that estimated the pose, pixels (if any)."""

    def rotation(self) -> np.ndarray:
        """The 3×3 rotation ``world_R_camera``."""
        return matrix_from_pose7(self.world_from_camera)[:3, :3]

    def translation(self) -> np.ndarray:
        """The camera's position in the world, metres."""
        return np.asarray(self.world_from_camera[:3], dtype=np.float64)


def read_calibration(path: str | os.PathLike[str]) -> list[CameraCalibration]:
    """The cameras of a calibration file, in file order (camera ``i`` of the scene frames).

    The file is TOML, one ``[[camera]]`` table per camera::

        [[camera]]
        serial = "135122250123"
        world-from-camera = [0.9, -0.4, 0.6, 0.82, 0.35, -0.18, -0.42]  # x y z qx qy qz qw
        reprojection-error-px = 0.31   # optional, written by matching-calibrate

    Raises ``ValueError`` naming the file, the camera and the key that is wrong."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"calibration {path}: {e}") from None
    tables = data.get("camera")
    if not isinstance(tables, list) or not 1 <= len(tables) <= wire.MAX_CAMERAS:
        raise ValueError(f"calibration {path}: needs 1 to {wire.MAX_CAMERAS} [[camera]] tables")
    cameras = []
    for i, table in enumerate(tables):
        where = f"calibration {path}, camera {i}"
        unknown = set(table) - {"serial", "world-from-camera", "reprojection-error-px"}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
        serial = table.get("serial")
        if not isinstance(serial, str) or not serial:
            raise ValueError(f"{where}: `serial` must be the camera's serial number as a string")
        pose = np.asarray(table.get("world-from-camera", []), dtype=np.float64)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"{where}: `world-from-camera` must be 7 finite numbers [x y z qx qy qz qw]")
        norm = float(np.linalg.norm(pose[3:]))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"{where}: the quaternion of `world-from-camera` has norm {norm:.4f}, not 1")
        pose[3:] /= norm
        error = table.get("reprojection-error-px")
        cameras.append(CameraCalibration(serial, pose, None if error is None else float(error)))
    serials = [c.serial for c in cameras]
    if len(set(serials)) != len(serials):
        raise ValueError(f"calibration {path}: a serial number appears twice ({serials})")
    return cameras


def write_calibration(path: str | os.PathLike[str], cameras: Sequence[CameraCalibration]) -> None:
    """Writes ``cameras`` as a calibration file (atomically: a reader sees the old or the new)."""
    lines = ["# matchingd camera calibration: world_from_camera per camera (OpenCV axes, metres).", ""]
    for c in cameras:
        lines += ["[[camera]]", f'serial = "{c.serial}"',
                  "world-from-camera = [" + ", ".join(f"{float(v):.7f}" for v in c.world_from_camera) + "]"]
        if c.reprojection_error_px is not None:
            lines.append(f"reprojection-error-px = {c.reprojection_error_px:.4f}")
        lines.append("")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)


# --- recordings through librealsense's software device ---------------------------------------------
def write_recording(path: str | os.PathLike[str], serial: str, k: tuple[float, float, float, float],
                    frames: Sequence[tuple[np.ndarray, np.ndarray]], depth_units_m: float = 1e-4,
                    fps: int = 30, depth_in_colour_m: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
    """Writes a librealsense recording of one camera with serial ``serial``: each of ``frames`` is
    ``(depth_m, rgb)`` (H×W z-depth in metres, 0 for no return; H×W×3 sRGB), both streams with
    the pinhole intrinsics ``k = (fx, fy, cx, cy)`` and depth in units of ``depth_units_m``.
    The depth imager sits at ``depth_in_colour_m`` in the colour camera's frame (the default: one
    optical frame; a D4xx's baseline is a few centimetres along x), with the same orientation;
    ``depth_m`` is then the depth imager's image."""
    rs = _rs()
    path = Path(path)
    if path.suffix != RECORDING_SUFFIX:
        raise ValueError(f"recording {path}: librealsense wants the {RECORDING_SUFFIX} extension")
    if not frames:
        raise ValueError("a recording needs at least one frame")
    height, width = np.shape(frames[0][0])
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = width, height
    intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy = (float(v) for v in k)
    intrinsics.model = rs.distortion.none
    intrinsics.coeffs = [0.0] * 5
    device = rs.software_device()
    device.register_info(rs.camera_info.serial_number, serial)
    device.register_info(rs.camera_info.name, "matchingd software camera")
    depth_sensor, colour_sensor = device.add_sensor("Depth"), device.add_sensor("Color")

    def stream(kind: Any, uid: int, bpp: int, fmt: Any) -> Any:
        s = rs.video_stream()
        s.type, s.index, s.uid = kind, 0, uid
        s.width, s.height, s.fps, s.bpp, s.fmt = width, height, fps, bpp, fmt
        s.intrinsics = intrinsics
        return s

    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16))
    colour_profile = colour_sensor.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.rgb8))
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
    colour_from_depth = rs.extrinsics()
    colour_from_depth.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    colour_from_depth.translation = [float(v) for v in depth_in_colour_m]
    depth_profile.register_extrinsics_to(colour_profile, colour_from_depth)
    recorder = rs.recorder(str(path), device)
    depth_sensor.open(depth_profile)
    colour_sensor.open(colour_profile)
    queue = rs.frame_queue(len(frames) * 2 + 2)
    depth_sensor.start(queue)
    colour_sensor.start(queue)
    for index, (depth_m, rgb) in enumerate(frames):
        if np.shape(depth_m) != (height, width) or np.shape(rgb) != (height, width, 3):
            raise ValueError(f"frame {index}: depth {np.shape(depth_m)} and colour {np.shape(rgb)} "
                             f"are not {height}×{width} and {height}×{width}×3")
        depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0)
        z16 = np.clip(np.rint(depth / depth_units_m), 0, 65535).astype(np.uint16)
        for sensor, profile, pixels, bpp in ((depth_sensor, depth_profile, z16, 2),
                                             (colour_sensor, colour_profile,
                                              np.ascontiguousarray(rgb, dtype=np.uint8), 3)):
            frame = rs.software_video_frame()
            frame.pixels = pixels.tobytes()
            frame.bpp, frame.stride = bpp, width * bpp
            frame.timestamp = index * 1000.0 / fps
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = index
            frame.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                frame.depth_units = depth_units_m
            sensor.on_video_frame(frame)
    time.sleep(0.1)  # the recorder writes from its own thread
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()
    del recorder


def recording_path(folder: str | os.PathLike[str], serial: str) -> Path:
    """Where camera ``serial``'s recording lies in a recording folder."""
    return Path(folder) / f"{serial}{RECORDING_SUFFIX}"


def connected_serials() -> list[str]:
    """The serial numbers of the RealSense cameras connected now."""
    rs = _rs()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


# --- one camera ----------------------------------------------------------------------------------
class CameraLost(Exception):
    """A camera could not be opened or stopped streaming."""


class RealSenseCamera:
    """One camera of the calibration, live by its serial number or played back from a recording;
    ``newest()`` gives its newest view (depth aligned to colour) in the world frame."""

    def __init__(self, calibration: CameraCalibration, width: int, height: int, fps: int,
                 playback: Path | None = None, record: Path | None = None) -> None:
        self.calibration = calibration
        self.width, self.height, self.fps = width, height, fps
        self.playback, self.record = playback, record
        self._pipeline: Any = None
        self._align: Any = None
        self.last_frame_at: float | None = None
        """``time.monotonic()`` of the last frame received."""

    def open(self) -> None:
        """Starts streaming; raises ``CameraLost`` saying why it cannot."""
        rs = _rs()
        config = rs.config()
        serial = self.calibration.serial
        if self.playback is not None:
            if not self.playback.is_file():
                raise CameraLost(f"camera {serial}: no recording at {self.playback}")
            config.enable_device_from_file(str(self.playback), repeat_playback=True)
        else:
            config.enable_device(serial)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
            if self.record is not None:
                config.enable_record_to_file(str(self.record))
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise CameraLost(f"camera {serial}: {e}") from None
        found = profile.get_device().get_info(rs.camera_info.serial_number)
        if found != serial:
            pipeline.stop()
            raise CameraLost(f"camera {serial}: the recording {self.playback} is of camera {found}")
        self._pipeline, self._align = pipeline, rs.align(rs.stream.color) if _needs_alignment(profile) else None
        self.last_frame_at = time.monotonic()

    def close(self) -> None:
        """Stops streaming (a no-op when it is not)."""
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass
        self._pipeline = None

    @property
    def is_open(self) -> bool:
        """Whether the camera is streaming (or trying to)."""
        return self._pipeline is not None

    def pipeline(self) -> Any:
        """The librealsense pipeline (``None`` while closed)."""
        return self._pipeline

    def newest(self) -> tuple[RgbdView, int] | None:
        """The newest frame received since the last call, as a view and its capture stamp
        (monotonic nanoseconds), or None."""
        if self._pipeline is None:
            return None
        newest = None
        while True:
            frames = self._pipeline.poll_for_frames()
            if not frames:
                break
            # A frameset the syncer delivers with one stream only (at start, or when one stream
            # lags) is passed over.
            if frames.get_depth_frame() and frames.get_color_frame():
                newest = frames
        if newest is None:
            return None
        arrived = monotonic_nanos()
        self.last_frame_at = time.monotonic()
        aligned = self._align.process(newest) if self._align is not None else newest
        depth, colour = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not colour:
            return None
        i = colour.profile.as_video_stream_profile().intrinsics
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(depth.get_units())
        rgb = np.asanyarray(colour.get_data()).copy()
        view = RgbdView(depth_m, (i.fx, i.fy, i.ppx, i.ppy), self.calibration.rotation(),
                        self.calibration.translation(), rgb)
        return view, arrived - _age_nanos(colour)


    def wait_view(self, timeout_s: float, stall_s: float = 1.0) -> tuple[RgbdView, int]:
        """The first view within ``timeout_s``, the camera opened (and reopened after ``stall_s``
        without a frame: librealsense's playback of a short recording sometimes stops after a
        frame or two) and closed again; raises ``CameraLost`` when none comes."""
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if not self.is_open or time.monotonic() - (self.last_frame_at or 0.0) > stall_s:
                    self.close()
                    self.open()
                got = self.newest()
                if got is not None:
                    return got
                time.sleep(0.01)
        finally:
            self.close()
        raise CameraLost(f"camera {self.calibration.serial}: no image within {timeout_s} s")


def _needs_alignment(profile: Any) -> bool:
    """Whether depth must be re-projected into the colour camera: it has other intrinsics or sits
    elsewhere (a D4xx's depth and colour imagers). When both share one optical frame the
    alignment is the identity, and ``rs.align``'s pixel-footprint splatting would only add holes
    and one-pixel shifts at depth edges."""
    rs = _rs()
    depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
    colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
    a, b = depth.get_intrinsics(), colour.get_intrinsics()
    same_camera = (a.width, a.height) == (b.width, b.height) and np.allclose(
        [a.fx, a.fy, a.ppx, a.ppy, *a.coeffs], [b.fx, b.fy, b.ppx, b.ppy, *b.coeffs], atol=1e-6)
    e = depth.get_extrinsics_to(colour)
    same_place = np.allclose(e.rotation, np.eye(3).ravel(), atol=1e-9) and np.allclose(e.translation, 0.0, atol=1e-9)
    return not (same_camera and same_place)


def _age_nanos(frame: Any) -> int:
    """How long ago a frame was captured, where its timestamp is on the host's clock (0 else, and
    for recordings)."""
    rs = _rs()
    if frame.get_frame_timestamp_domain() not in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
        return 0
    age_ms = time.time() * 1e3 - frame.get_timestamp()
    return int(min(max(age_ms, 0.0), 1e3) * 1e6)


# --- the camera source ---------------------------------------------------------------------------
@dataclass
class SourceSettings:
    """How the source runs (the ``[capture.realsense]`` keys of the daemon's config)."""

    rate_hz: float = 10.0
    """Scene frames per second."""
    width: int = 424
    height: int = 240
    fps: int = 30
    """Each stream's size and rate on the camera."""
    stall_timeout_s: float = 1.0
    """A camera silent this long is lost."""
    reconnect_s: float = 1.0
    """How often a lost camera is reopened."""
    state_timeout_s: float = 0.25
    """A robot state older than this is not put in a frame (no frame goes out without one)."""
    playback: Path | None = None
    """Play ``<playback>/<serial>.db3`` instead of the live cameras."""
    record: Path | None = None
    """Write ``<record>/<serial>.db3`` of each live camera."""


class RealSenseSource:
    """The cameras of a calibration as the daemon's camera source: scene frames with the robot
    state beside them, and the capture role's heartbeat (``flag``: the lost cameras)."""

    def __init__(self, client: Client, cameras: Sequence[CameraCalibration], settings: SourceSettings,
                 log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True)) -> None:
        if settings.record is not None and settings.playback is not None:
            raise ValueError("record and playback exclude each other")
        if not settings.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {settings.rate_hz}")
        self.client, self.settings, self.log = client, settings, log
        if settings.record is not None:
            settings.record.mkdir(parents=True, exist_ok=True)
        self.cameras = [
            RealSenseCamera(c, settings.width, settings.height, settings.fps,
                            recording_path(settings.playback, c.serial) if settings.playback else None,
                            recording_path(settings.record, c.serial) if settings.record else None)
            for c in cameras
        ]
        self._views: list[tuple[RgbdView, int] | None] = [None] * len(self.cameras)
        self._reopen_at = [0.0] * len(self.cameras)
        self._states = client.robot_states()
        self._state: wire.RobotState | None = None
        self.beat = wire.Heartbeat()
        self.beat.role = wire.Role.CAPTURE
        self.beat.pid = os.getpid()
        self.beat.restarts = int(os.environ.get("MATCHINGD_RESTARTS", "0") or 0)
        self.frames_without_state = 0

    def lost_mask(self) -> int:
        """Bit ``i`` set while camera ``i`` is lost."""
        return sum(1 << i for i, c in enumerate(self.cameras) if not c.is_open)

    def _service_cameras(self, now: float) -> None:
        for i, camera in enumerate(self.cameras):
            serial = camera.calibration.serial
            if not camera.is_open:
                if now >= self._reopen_at[i]:
                    self._reopen_at[i] = now + self.settings.reconnect_s
                    try:
                        camera.open()
                        self.log(f"realsense: camera {serial} streaming")
                    except CameraLost as e:
                        self.log(f"realsense: {e}; retrying every {self.settings.reconnect_s} s")
                continue
            got = camera.newest()
            if got is not None:
                self._views[i] = got
            elif camera.last_frame_at is not None and now - camera.last_frame_at > self.settings.stall_timeout_s:
                self.log(f"realsense: camera {serial} lost (no frame for {self.settings.stall_timeout_s} s); reopening")
                camera.close()
                self._views[i] = None
                self._reopen_at[i] = now + self.settings.reconnect_s

    def step(self) -> Frame | None:
        """One period: services the cameras, and publishes a frame when every camera streams and
        a fresh robot state is known; returns the frame it published."""
        self._service_cameras(time.monotonic())
        newest = self._states.latest()
        if newest is not None:
            self._state = newest
        if self.lost_mask() or any(v is None for v in self._views):
            return None
        state = self._state
        if state is None or monotonic_nanos() - state.header.capture_stamp_nanos > self.settings.state_timeout_s * 1e9:
            self.frames_without_state += 1
            if self.frames_without_state in (1, 10, 100) or self.frames_without_state % 1000 == 0:
                self.log(f"realsense: no robot state within {self.settings.state_timeout_s} s "
                         f"({self.frames_without_state} frames held back): is the robot driver publishing?")
            return None
        captured = [v for v in self._views if v is not None]
        frame = frame_from_views([view for view, _ in captured], list(state.world_from_gripper),
                                 bool(state.gripper_closed))
        # The oldest camera's capture time: what the frame's age is measured from.
        frame.stamp_nanos = min(stamp for _, stamp in captured)
        self.client.publish_scene_frame(frame)
        self.beat.processed += 1
        return frame

    def heartbeat(self) -> None:
        """Sends the heartbeat: frames sent, and the lost cameras in ``flag``."""
        self.beat.flag = self.lost_mask()
        self.client.publish_heartbeat(self.beat)

    def run(self, should_stop: Callable[[], bool]) -> None:
        """Runs until ``should_stop()``: frames at ``rate_hz``, heartbeats every 100 ms."""
        period = 1.0 / self.settings.rate_hz
        next_frame = next_beat = time.monotonic()
        try:
            while not should_stop():
                now = time.monotonic()
                if now >= next_beat:
                    self.heartbeat()
                    next_beat = now + 0.1
                if now >= next_frame:
                    self.step()
                    next_frame = max(next_frame + period, now)
                time.sleep(max(0.0, min(next_frame, next_beat) - time.monotonic()))
        finally:
            for camera in self.cameras:
                camera.close()


# --- the command line ----------------------------------------------------------------------------
def _settings(args: argparse.Namespace) -> SourceSettings:
    return SourceSettings(args.rate_hz, args.width, args.height, args.fps, args.stall_timeout_ms / 1e3,
                          args.reconnect_ms / 1e3, args.state_timeout_ms / 1e3,
                          Path(args.playback) if args.playback else None, Path(args.record) if args.record else None)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m matching_client.realsense {run,list}``."""
    parser = argparse.ArgumentParser(prog="matching-realsense", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="print the serial numbers of the connected cameras")
    run = sub.add_parser("run", help="publish scene frames of the cameras of a calibration file")
    run.add_argument("--instance", default="default", help="the daemon's instance")
    run.add_argument("--calibration", required=True, help="the calibration file (TOML)")
    defaults = SourceSettings()
    run.add_argument("--rate-hz", type=float, default=defaults.rate_hz)
    run.add_argument("--width", type=int, default=defaults.width)
    run.add_argument("--height", type=int, default=defaults.height)
    run.add_argument("--fps", type=int, default=defaults.fps)
    run.add_argument("--stall-timeout-ms", type=float, default=defaults.stall_timeout_s * 1e3)
    run.add_argument("--reconnect-ms", type=float, default=defaults.reconnect_s * 1e3)
    run.add_argument("--state-timeout-ms", type=float, default=defaults.state_timeout_s * 1e3)
    run.add_argument("--playback", help="a folder of recordings <serial>.db3 to play instead of the cameras")
    run.add_argument("--record", help="a folder to write <serial>.db3 recordings of the live cameras into")
    args = parser.parse_args(argv)
    if args.command == "list":
        for serial in connected_serials():
            print(serial)
        return 0
    try:
        _rs()
        cameras = read_calibration(args.calibration)
        client = Client(args.instance)
        source = RealSenseSource(client, cameras, _settings(args))
    except (ValueError, ImportError) as e:
        print(f"matching-realsense: {e}", file=sys.stderr)
        return 1
    stop = {"now": False}
    import signal

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.update(now=True))
    parent = os.getppid()
    source.log(f"realsense: {len(cameras)} camera(s) {[c.serial for c in cameras]}"
               + (f", playing {args.playback}" if args.playback else "")
               + (f", recording to {args.record}" if args.record else ""))
    # Ends with the process that started it (the supervisor), like the daemon's other roles.
    source.run(lambda: stop["now"] or os.getppid() != parent)
    return 0


if __name__ == "__main__":
    sys.exit(main())
