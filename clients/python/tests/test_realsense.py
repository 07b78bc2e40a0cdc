"""RealSense cameras without a camera: librealsense recordings of a rendered MatchingEngine scene,
made through librealsense's software device, play back through the RealSense source (the code
that serves live cameras) as the rendered clouds; the daemon's capture role runs that source and
drives the matcher, policy and planner to arm commands; a lost camera makes the planner hold;
ChArUco calibration recovers known camera poses."""

import glob
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrealsense2", reason="pip install 'matching-client[realsense]'")
pytest.importorskip("cv2", reason="pip install 'matching-client[realsense]'")

from matching_client import Client, Frame, wire  # noqa: E402
from matching_client import calibrate as cal  # noqa: E402
from matching_client.cloud import k_of_wire, matrix_from_pose7, pose7  # noqa: E402
from matching_client.daemon import Daemon, find_matchingd  # noqa: E402
from matching_client.demo_file import read_demo  # noqa: E402
from matching_client.realsense import (  # noqa: E402
    CameraCalibration,
    RealSenseCamera,
    RealSenseSource,
    SourceSettings,
    read_calibration,
    recording_path,
    write_calibration,
    write_recording,
)

# The matcher persists and prepares a demo of 50 three-camera frames on its event loop before it
# acknowledges the last frame: on a loaded 2-core machine with the debug build that can take
# longer than the default heartbeat timeout (3 s) and the client's 10 s (issue 23 item 4: that
# work off the event loop). These tests are about the camera path, so both are relaxed here.
PATIENT = {"supervisor": {"heartbeat-timeout-ms": 20_000}}
CLIENT_TIMEOUT_S = 60.0

DEPTH_UNITS_M = 1e-4
# Depth is stored in units of 0.1 mm: a played-back point lies within half a unit along its ray
# (at most ~0.06 mm at these cameras' ray angles); 1 mm leaves room for float32 arithmetic.
TOLERANCE_M = 1e-3


@pytest.fixture(scope="module")
def rendered_demo(tmp_path_factory: pytest.TempPathFactory) -> list[Frame]:
    """An expert demo of the embedded default task, rendered by the simulator (3 cameras)."""
    try:
        binary = find_matchingd()
    except FileNotFoundError as e:  # pragma: no cover - CI builds it first
        pytest.skip(str(e))
    out = tmp_path_factory.mktemp("demo")
    # The episode itself does not matter here: the demo is persisted before it starts.
    subprocess.run([str(binary), "-q", "demo", "--out", str(out), "--timeout-s", "1"], check=False,
                   capture_output=True, timeout=300)
    files = sorted(glob.glob(str(out / "**" / "demo-*.mcap"), recursive=True))
    assert files, f"matchingd demo wrote no demo under {out}"
    return read_demo(files[0])


def camera_images(frame: Frame, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera ``index``'s z-depth (metres, 0: no return), colour and organized points."""
    camera = frame.cameras[index]
    points = frame.points[camera.first_point: camera.first_point + camera.width * camera.height]
    m = matrix_from_pose7(list(camera.world_from_camera))
    in_camera = (points["position_in_world"] - m[:3, 3]) @ m[:3, :3]
    depth = np.where(points["valid"] == 1, in_camera[:, 2], 0.0).reshape(camera.height, camera.width)
    return depth, points["rgb"].reshape(camera.height, camera.width, 3), points


def record_scene(frame: Frame, folder: Path, repeats: int = 3) -> list[CameraCalibration]:
    """One recording per camera of ``frame`` (serials sim-0, sim-1, ...) and their calibration."""
    folder.mkdir(parents=True, exist_ok=True)
    cameras = []
    for i, camera in enumerate(frame.cameras):
        depth, rgb, _ = camera_images(frame, i)
        serial = f"sim-{i}"
        write_recording(recording_path(folder, serial), serial, k_of_wire(camera.k), [(depth, rgb)] * repeats,
                        DEPTH_UNITS_M)
        cameras.append(CameraCalibration(serial, np.array(list(camera.world_from_camera))))
    return cameras


class RobotDriver:
    """A robot driver publishing the gripper's state at 50 Hz from a thread."""

    def __init__(self, client: Client, world_from_gripper: np.ndarray, closed: bool) -> None:
        self.client, self.pose, self.closed = client, world_from_gripper, closed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.client.publish_robot_state(self.pose, self.closed)
            time.sleep(0.02)

    def __enter__(self) -> "RobotDriver":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def wait_for(what: str, timeout_s: float, step):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = step()
        if value is not None:
            return value
        time.sleep(0.01)
    raise AssertionError(f"no {what} within {timeout_s} s")


def test_a_recording_of_a_rendered_scene_plays_back_as_its_cloud(tmp_path: Path, rendered_demo: list[Frame]) -> None:
    scene = rendered_demo[0]
    cameras = record_scene(scene, tmp_path / "recordings")
    write_calibration(tmp_path / "cameras.toml", cameras)
    assert [c.serial for c in read_calibration(tmp_path / "cameras.toml")] == [c.serial for c in cameras]
    instance = f"rs-cloud-{time.monotonic_ns()}"
    source = RealSenseSource(Client(instance), read_calibration(tmp_path / "cameras.toml"),
                             SourceSettings(playback=tmp_path / "recordings"), log=lambda line: None)
    with RobotDriver(Client(instance), scene.world_from_gripper, scene.gripper_closed):
        frame = wait_for("frame from the playback", 10.0, source.step)
    for camera in source.cameras:
        camera.close()
    np.testing.assert_allclose(frame.world_from_gripper, scene.world_from_gripper, atol=1e-6)
    assert len(frame.cameras) == len(scene.cameras)
    for i, camera in enumerate(scene.cameras):
        played = frame.cameras[i]
        assert (played.width, played.height) == (camera.width, camera.height)
        np.testing.assert_allclose(list(played.k), list(camera.k), rtol=1e-6)
        _, rgb, rendered = camera_images(scene, i)
        got = frame.points[played.first_point: played.first_point + played.width * played.height]
        np.testing.assert_array_equal(got["valid"], rendered["valid"], err_msg=f"camera {i}: validity")
        valid = rendered["valid"] == 1
        assert valid.mean() > 0.3, f"camera {i} sees the scene"
        error = np.linalg.norm(got["position_in_world"][valid] - rendered["position_in_world"][valid], axis=1)
        print(f"camera {i}: {valid.sum()} points, the farthest {error.max() * 1e3:.3f} mm from the render")
        assert error.max() < TOLERANCE_M, f"camera {i}: a point {error.max() * 1e3:.3f} mm off"
        np.testing.assert_array_equal(got["rgb"].reshape(rgb.shape), rgb)
        assert (got["object_id"] == 0).all(), "a camera has no labels"


def test_depth_from_an_offset_imager_is_aligned_to_colour(tmp_path: Path) -> None:
    """A D4xx's depth imager sits beside its colour camera: the source re-projects depth into the
    colour camera (rs.align), so the cloud lies where the scene is."""
    height, width, k = 120, 160, (150.0, 150.0, 79.5, 59.5)
    baseline = np.array([0.05, 0.0, 0.0])  # the depth imager 5 cm right of the colour camera
    # A plane 0.8 m in front of the colour camera, tilted: z = 0.8 + 0.2 x (colour frame).
    v, u = np.mgrid[0:height, 0:width]
    rx, ry = (u - k[2]) / k[0], (v - k[3]) / k[1]
    # Depth seen by the depth imager: its ray from `baseline` meets the plane.
    z_depth = (0.8 + 0.2 * baseline[0]) / (1.0 - 0.2 * rx)
    rgb = np.zeros((height, width, 3), np.uint8)
    folder = tmp_path / "recordings"
    folder.mkdir()
    write_recording(recording_path(folder, "offset"), "offset", k, [(z_depth, rgb)] * 3, DEPTH_UNITS_M,
                    depth_in_colour_m=baseline)
    camera = RealSenseCamera(CameraCalibration("offset", np.array([0, 0, 0, 0, 0, 0, 1.0])), width, height, 30,
                             playback=recording_path(folder, "offset"))
    view, _ = camera.wait_view(10.0)
    seen = view.depth_m > 0
    assert seen.mean() > 0.8, f"{seen.mean():.2f} of the pixels have depth after alignment"
    x = (u - k[2]) / k[0] * view.depth_m
    plane_error = np.abs(view.depth_m - (0.8 + 0.2 * x))[seen]
    print(f"aligned: {seen.mean():.1%} of pixels with depth, 99th percentile {np.quantile(plane_error, 0.99) * 1e3:.2f} mm "
          f"off the plane (unaligned: median {np.median(np.abs(z_depth - (0.8 + 0.2 * rx * z_depth))) * 1e3:.1f} mm)")
    assert np.quantile(plane_error, 0.99) < 2e-3, f"99th percentile off the plane {np.quantile(plane_error, 0.99)}"
    # Without alignment the depth would be the imager's own: 4 mm to 2 cm off at this tilt and baseline.
    unaligned = np.abs(z_depth - (0.8 + 0.2 * rx * z_depth))
    assert np.median(unaligned) > 5 * np.median(plane_error)


def test_the_capture_role_plays_a_recording_through_the_daemon_to_arm_commands(
        tmp_path: Path, rendered_demo: list[Frame]) -> None:
    scene = rendered_demo[0]
    cameras = record_scene(scene, tmp_path / "recordings", repeats=10)
    write_calibration(tmp_path / "cameras.toml", cameras)
    sections = {
        "supervisor": {"roles": ["capture", "matcher", "policy", "planner"], **PATIENT["supervisor"]},
        "capture": {"source": "realsense"},
        "capture.realsense": {"calibration": str(tmp_path / "cameras.toml"), "python": sys.executable,
                              "playback": str(tmp_path / "recordings")},
        "matcher": {"matching": "two-stage"},
        "policy": {"kind": "retarget"},
    }
    daemon = Daemon(sections=sections, work_dir=tmp_path / "daemon")
    with daemon as client:
        with RobotDriver(client, scene.world_from_gripper, scene.gripper_closed):
            graphs, commands, chunks = client.keypoint_graphs(), client.arm_commands(), client.action_chunks()
            client.timeout_s = CLIENT_TIMEOUT_S
            client.push_demo(1, rendered_demo)
            client.start_episode(1, [1])
            header, _ = wait_for("keypoint graph", 60.0,
                                 lambda: next((g for g in graphs.receive() if g[0].node_count > 0), None))
            assert header.episode_id == 1
            chunk = wait_for("action chunk", 30.0,
                             lambda: next((c for c in chunks.receive() if c.count > 0), None))
            assert chunk.episode_id == 1
            moving = wait_for("moving arm command", 30.0,
                              lambda: next((c for c in commands.receive() if c.hold == wire.Hold.MOVING), None))
            assert moving.episode_id == 1
            beats = [b for b in client.status() if b.role == wire.Role.CAPTURE]
            assert beats and beats[-1].processed > 0 and beats[-1].flag == 0, "frames sent, no camera lost"
    assert "realsense: camera sim-0 streaming" in daemon.log()


def test_a_lost_camera_is_reported_the_planner_holds_and_the_source_reconnects(
        tmp_path: Path, rendered_demo: list[Frame]) -> None:
    scene = rendered_demo[0]
    cameras = record_scene(scene, tmp_path / "recordings", repeats=10)
    with Daemon(sections={"matcher": {"matching": "two-stage"}, "policy": {"kind": "retarget"}, **PATIENT},
                work_dir=tmp_path / "daemon") as client:
        lines: list[str] = []
        source = RealSenseSource(client, cameras, SourceSettings(playback=tmp_path / "recordings",
                                                                 reconnect_s=0.3),
                                 log=lines.append)
        stop = threading.Event()
        runner = threading.Thread(target=source.run, args=(stop.is_set,), daemon=True)
        try:
            with RobotDriver(client, scene.world_from_gripper, scene.gripper_closed):
                runner.start()
                commands = client.arm_commands()
                client.timeout_s = CLIENT_TIMEOUT_S
                client.push_demo(1, rendered_demo)
                client.start_episode(1, [1])
                wait_for("moving arm command", 60.0,
                         lambda: next((c for c in commands.receive() if c.hold == wire.Hold.MOVING), None))
                # Camera 1 stalls (its playback pauses) and is unplugged (its recording is gone, so
                # reopening it fails) until it is plugged in again below.
                recording = recording_path(tmp_path / "recordings", "sim-1")
                recording.rename(recording.with_suffix(".unplugged"))
                source.cameras[1].pipeline().get_active_profile().get_device().as_playback().pause()
                beat = wait_for("heartbeat with camera 1 lost", 5.0, lambda: next(
                    (b for b in client.status() if b.role == wire.Role.CAPTURE and b.flag & 0b10), None))
                assert beat.pid == source.beat.pid
                held = wait_for("upstream-down hold", 10.0, lambda: next(
                    (c for c in commands.receive() if c.hold == wire.Hold.UPSTREAM_DOWN), None))
                assert held.episode_id == 1
                # Plugged in again: the source reopens the camera, frames flow, the arm moves.
                recording.with_suffix(".unplugged").rename(recording)
                wait_for("camera 1 back", 10.0, lambda: next(
                    (b for b in client.status() if b.role == wire.Role.CAPTURE and b.flag == 0), None))
                wait_for("moving arm command again", 60.0,
                         lambda: next((c for c in commands.receive() if c.hold == wire.Hold.MOVING), None))
        finally:
            # The source's cameras closed before the interpreter exits (librealsense's threads).
            stop.set()
            runner.join(5.0)
    assert any("camera sim-1 lost" in line for line in lines), lines
    assert any("no recording at" in line for line in lines), "reopening failed while unplugged"


def test_calibration_recovers_the_poses_of_rendered_board_views(tmp_path: Path) -> None:
    board = cal.Board()
    k, size = (420.0, 420.0, 211.5, 119.5), (424, 240)
    world_from_board = [0.45, -0.10, 0.0, 1.0, 0.0, 0.0, 0.0]  # face up on the table
    rng = np.random.default_rng(3)
    centre_in_board = np.array([0.14, 0.10, 0.0])
    truths, folder = [], tmp_path / "recordings"
    folder.mkdir()
    for i in range(3):
        distance, azimuth, elevation = rng.uniform(0.45, 0.6), rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(45, 70))
        eye = centre_in_board + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                                     np.cos(elevation) * np.sin(azimuth), -np.sin(elevation)])
        forward = (centre_in_board - eye) / np.linalg.norm(centre_in_board - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        board_from_camera = np.eye(4)
        board_from_camera[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
        board_from_camera[:3, 3] = eye
        image = cal.render_board_view(board, k, size, np.linalg.inv(board_from_camera))
        serial = f"cam-{i}"
        write_recording(recording_path(folder, serial), serial, k, [(np.zeros(image.shape[:2]), image)] * 3)
        world = matrix_from_pose7(world_from_board) @ board_from_camera
        truths.append(pose7(world[:3, :3], world[:3, 3]))
    # The file lists the cameras with rough poses; the command solves and rewrites them.
    write_calibration(tmp_path / "cameras.toml",
                      [CameraCalibration(f"cam-{i}", np.array([0, 0, 1.0, 0, 0, 0, 1])) for i in range(3)])
    assert cal.main(["--calibration", str(tmp_path / "cameras.toml"), "--playback", str(folder),
                     "--width", "424", "--height", "240",
                     "--world-from-board", *map(str, world_from_board)]) == 0
    solved = read_calibration(tmp_path / "cameras.toml")
    for truth, camera in zip(truths, solved):
        moved_m, turned_deg = cal.pose_error(truth, camera.world_from_camera)
        print(f"{camera.serial}: {moved_m * 1e3:.2f} mm, {turned_deg:.3f}°, {camera.reprojection_error_px:.3f} px")
        assert moved_m < 0.01 and turned_deg < 1.0, f"{camera.serial}: {moved_m * 100:.2f} cm, {turned_deg:.2f}°"
        assert camera.reprojection_error_px is not None and camera.reprojection_error_px < 1.0


def test_bad_calibration_files_are_refused_naming_the_key(tmp_path: Path) -> None:
    path = tmp_path / "cameras.toml"
    for text, named in [
        ("", "[[camera]]"),
        ('[[camera]]\nserial = 5\nworld-from-camera = [0,0,0,0,0,0,1]\n', "serial"),
        ('[[camera]]\nserial = "a"\nworld-from-camera = [0,0,0,0,0,0,2]\n', "norm"),
        ('[[camera]]\nserial = "a"\nworld-from-camera = [0,0,0]\n', "world-from-camera"),
        ('[[camera]]\nserial = "a"\nworld-from-camera = [0,0,0,0,0,0,1]\nfocal = 3\n', "focal"),
        ('[[camera]]\nserial = "a"\nworld-from-camera = [0,0,0,0,0,0,1]\n' * 2, "twice"),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError, match=re.escape(named)):
            read_calibration(path)
