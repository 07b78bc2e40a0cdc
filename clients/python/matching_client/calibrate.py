"""Camera extrinsics from a printed ChArUco target (OpenCV's aruco module, the ``realsense`` extra).

Put the board flat in the robot's workspace at a pose you know in the world (robot base) frame
(``world_from_board``: the board's origin is the outer corner of its first square, x along its
rows, y along its columns, z out of the printed face's back, as OpenCV defines it), make sure
every camera sees it, and run::

    matching-calibrate --calibration cameras.toml --board 7x5 --square-m 0.04 --marker-m 0.03 \\
        --world-from-board 0.45 -0.10 0.0 1 0 0 0

Each camera of the file (by serial number; the file lists them, with any pose) gets the pose
solved from its colour image (``cv2.solvePnP`` on the board's inner corners, with the camera's
own intrinsics), written back with its RMS reprojection error in pixels. ``--playback DIR`` solves
on recordings ``DIR/<serial>.db3`` instead of the live cameras.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .cloud import matrix_from_pose7, pose7
from .realsense import (
    CameraCalibration,
    CameraLost,
    RealSenseCamera,
    read_calibration,
    recording_path,
    write_calibration,
)


def _cv2() -> Any:
    try:
        import cv2  # type: ignore[import-not-found]
    except ImportError as e:  # pragma: no cover - the extra is installed in the tests
        raise ImportError(f"calibration needs OpenCV ({e}): pip install 'matching-client[realsense]'") from None
    return cv2


@dataclass(frozen=True)
class Board:
    """A ChArUco board: ``squares`` (columns, rows), square and marker sides in metres, and the
    ArUco dictionary (an OpenCV name such as ``DICT_5X5_100``)."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def opencv(self) -> Any:
        """The ``cv2.aruco.CharucoBoard``."""
        aruco = _cv2().aruco
        if not hasattr(aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100, DICT_4X4_50)")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"the marker side ({self.marker_m} m) must be below the square's ({self.square_m} m)")
        return aruco.CharucoBoard(self.squares, self.square_m, self.marker_m,
                                  aruco.getPredefinedDictionary(getattr(aruco, self.dictionary)))

    def image(self, pixels_per_square: int = 100) -> np.ndarray:
        """The board as a greyscale image to print (white margin of half a square)."""
        cols, rows = self.squares
        margin = pixels_per_square // 2
        size = (cols * pixels_per_square + 2 * margin, rows * pixels_per_square + 2 * margin)
        return self.opencv().generateImage(size, marginSize=margin)


@dataclass(frozen=True)
class BoardPose:
    """What one image gives: ``camera_from_board`` as a rotation and translation, the RMS
    reprojection error of the board's corners (pixels) and how many corners were seen."""

    rotation: np.ndarray
    translation: np.ndarray
    rms_px: float
    corners: int


def board_pose(image: np.ndarray, k: tuple[float, float, float, float], board: Board,
               distortion: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0), min_corners: int = 6) -> BoardPose:
    """Detects ``board`` in ``image`` (RGB or grey) seen by a camera with intrinsics ``k``;
    raises ``ValueError`` when fewer than ``min_corners`` corners are found."""
    cv2 = _cv2()
    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    target = board.opencv()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(target).detectBoard(grey)
    found = 0 if ids is None else len(ids)
    if found < min_corners:
        raise ValueError(f"the board's corners: {found} found, at least {min_corners} needed "
                         "(is the whole board in view, lit evenly, and printed at the given size?)")
    object_points, image_points = target.matchImagePoints(corners, ids)
    fx, fy, cx, cy = k
    camera = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.asarray(distortion, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(object_points, image_points, camera, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ValueError("solvePnP found no pose for the board's corners")
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, camera, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - image_points.reshape(-1, 2)) ** 2, axis=1))))
    rotation, _ = cv2.Rodrigues(rvec)
    return BoardPose(rotation, tvec.reshape(3), rms, found)


def world_from_camera(world_from_board: Sequence[float], seen: BoardPose) -> np.ndarray:
    """The camera's pose ``[x y z qx qy qz qw]`` from the board's pose in the world and the
    camera's view of it."""
    camera_from_board = np.eye(4)
    camera_from_board[:3, :3] = seen.rotation
    camera_from_board[:3, 3] = seen.translation
    m = matrix_from_pose7(world_from_board) @ np.linalg.inv(camera_from_board)
    return pose7(m[:3, :3], m[:3, 3])


def pose_error(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Distance (metres) and rotation angle (degrees) between two poses ``[x y z qx qy qz qw]``."""
    qa, qb = np.asarray(a[3:], dtype=np.float64), np.asarray(b[3:], dtype=np.float64)
    dot = abs(float(np.dot(qa / np.linalg.norm(qa), qb / np.linalg.norm(qb))))
    return (float(np.linalg.norm(np.asarray(a[:3]) - np.asarray(b[:3]))),
            float(np.degrees(2.0 * np.arccos(min(1.0, dot)))))


def render_board_view(board: Board, k: tuple[float, float, float, float], size: tuple[int, int],
                      camera_from_board: np.ndarray, background: int = 128) -> np.ndarray:
    """The RGB image a pinhole camera (``k``, ``size`` = (width, height)) sees of the printed
    board at ``camera_from_board`` (4×4): the board's picture mapped by the plane's homography.
    For tests and for checking a setup before printing."""
    cv2 = _cv2()
    pixels_per_square = 200
    picture = board.image(pixels_per_square)
    margin = pixels_per_square // 2
    metres_per_pixel = board.square_m / pixels_per_square
    # Board picture pixel (u, v) → board-plane point (x, y, 0) metres.
    picture_to_board = np.array([[metres_per_pixel, 0.0, -margin * metres_per_pixel],
                                 [0.0, metres_per_pixel, -margin * metres_per_pixel],
                                 [0.0, 0.0, 1.0]])
    fx, fy, cx, cy = k
    camera = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    r, t = camera_from_board[:3, :3], camera_from_board[:3, 3]
    homography = camera @ np.column_stack([r[:, 0], r[:, 1], t]) @ picture_to_board
    grey = cv2.warpPerspective(picture, homography, size, flags=cv2.INTER_AREA,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    return np.repeat(grey[:, :, None], 3, axis=2)


def calibrate(cameras: Sequence[CameraCalibration], board: Board, world_from_board: Sequence[float],
              width: int, height: int, fps: int, playback: Path | None = None,
              timeout_s: float = 10.0) -> list[CameraCalibration]:
    """Each camera's pose from its newest colour image of the board (live, or played back)."""
    solved = []
    for c in cameras:
        camera = RealSenseCamera(c, width, height, fps, recording_path(playback, c.serial) if playback else None)
        try:
            view, _ = camera.wait_view(timeout_s)
        except CameraLost as e:
            raise ValueError(str(e)) from None
        assert view.rgb is not None
        try:
            seen = board_pose(view.rgb, view.k, board)
        except ValueError as e:
            raise ValueError(f"camera {c.serial}: {e}") from None
        solved.append(CameraCalibration(c.serial, world_from_camera(world_from_board, seen), seen.rms_px))
    return solved


def main(argv: Sequence[str] | None = None) -> int:
    """``matching-calibrate``: solves the poses of a calibration file's cameras and writes them."""
    parser = argparse.ArgumentParser(prog="matching-calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--calibration", required=True,
                        help="the calibration file: its cameras are solved and it is rewritten")
    parser.add_argument("--board", default="7x5", help="squares, columns x rows (default 7x5)")
    parser.add_argument("--square-m", type=float, default=Board.square_m)
    parser.add_argument("--marker-m", type=float, default=Board.marker_m)
    parser.add_argument("--dictionary", default=Board.dictionary)
    parser.add_argument("--world-from-board", type=float, nargs=7, required=True,
                        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                        help="the board's pose in the world frame, metres and a unit quaternion")
    parser.add_argument("--width", type=int, default=424)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--playback", help="solve on recordings <serial>.db3 in this folder")
    parser.add_argument("--print-board", metavar="PNG", help="write the board's image to print, and stop")
    args = parser.parse_args(argv)
    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
        board = Board((cols, rows), args.square_m, args.marker_m, args.dictionary)
        if args.print_board:
            _cv2().imwrite(args.print_board, board.image())
            print(f"wrote {args.print_board}: print it so that a square measures {args.square_m * 100:g} cm")
            return 0
        cameras = read_calibration(args.calibration)
        solved = calibrate(cameras, board, args.world_from_board, args.width, args.height, args.fps,
                           Path(args.playback) if args.playback else None)
    except (ValueError, ImportError) as e:
        print(f"matching-calibrate: {e}", file=sys.stderr)
        return 1
    for before, after in zip(cameras, solved):
        moved_m, turned_deg = pose_error(before.world_from_camera, after.world_from_camera)
        print(f"camera {after.serial}: world_from_camera {np.round(after.world_from_camera, 4).tolist()}, "
              f"reprojection error {after.reprojection_error_px:.3f} px "
              f"(moved {moved_m * 100:.1f} cm, turned {turned_deg:.1f}° from the file's pose)")
    write_calibration(args.calibration, solved)
    print(f"wrote {args.calibration}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
