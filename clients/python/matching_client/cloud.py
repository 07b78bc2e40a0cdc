"""Organized point clouds from RGB-D images: pinhole intrinsics, camera poses (OpenCV axes) and the
back-projection of a depth image into world-frame ``CloudPoint`` arrays."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import wire
from .client import Frame


def pinhole_from_fovy(fovy_deg: float, width: int, height: int) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` in pixels of a camera with vertical field of view ``fovy_deg`` and
    square pixels (MuJoCo's camera model); pixel ``(u, v)`` has its centre at ``(u, v)``."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy {fovy_deg}° is not in (0°, 180°)")
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2.0)
    return float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0


def quat_xyzw_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion ``[qx, qy, qz, qw]`` of a rotation matrix."""
    m = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    trace = np.trace(m)
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        v = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        v = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        v = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        v = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(v)
    return q / np.linalg.norm(q)


def pose7(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` of a rotation matrix and a translation."""
    return np.concatenate([np.asarray(translation, dtype=np.float64).reshape(3), quat_xyzw_from_matrix(rotation)])


def matrix_from_pose7(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """The 4×4 matrix of ``[x, y, z, qx, qy, qz, qw]`` (the quaternion normalised)."""
    q = np.asarray(pose[3:], dtype=np.float64)
    x, y, z, w = q / np.linalg.norm(q)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = np.asarray(pose[:3], dtype=np.float64)
    return m


def wire_k(k: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """``CameraInfo.k`` of intrinsics ``k`` in this module's convention (OpenCV's and
    librealsense's: pixel ``(u, v)`` has its centre at ``(u, v)``). The wire's pixel ``(u, v)``
    spans ``[u, u + 1)``, its centre at ``u + 0.5``: the principal point moves by half a pixel."""
    fx, fy, cx, cy = (float(v) for v in k)
    return fx, fy, cx + 0.5, cy + 0.5


def k_of_wire(k: Sequence[float]) -> tuple[float, float, float, float]:
    """The intrinsics in this module's convention of a ``CameraInfo.k`` (the inverse of
    ``wire_k``)."""
    fx, fy, cx, cy = (float(v) for v in k)
    return fx, fy, cx - 0.5, cy - 0.5


def camera_info(width: int, height: int, k: tuple[float, float, float, float],
                world_from_camera: np.ndarray, first_point: int) -> wire.CameraInfo:
    """A ``CameraInfo``; ``k`` is ``(fx, fy, cx, cy)`` with pixel centres at integer coordinates
    (as ``organized_cloud`` takes it; ``wire_k`` converts), ``world_from_camera`` is
    ``[x, y, z, qx, qy, qz, qw]`` (OpenCV axes)."""
    return wire.CameraInfo(width, height, (wire.F32 * 4)(*wire_k(k)),
                           wire.Pose(*[float(v) for v in world_from_camera]), first_point)


def organized_cloud(
    depth_m: np.ndarray,
    k: tuple[float, float, float, float],
    world_rotation_camera: np.ndarray,
    world_translation_camera: np.ndarray,
    rgb: np.ndarray | None = None,
    object_ids: np.ndarray | None = None,
    max_depth_m: float = 10.0,
) -> np.ndarray:
    """The organized world-frame cloud of one depth image, row-major, as ``CLOUD_POINT_DTYPE``.

    ``depth_m`` is the z-depth in metres along the optical axis (OpenCV: x right, y down, z
    forward), ``world_rotation_camera`` / ``world_translation_camera`` the camera's pose in the
    world. Pixels without a return (not finite, ≤ 0 or beyond ``max_depth_m``) are invalid with a
    zero position. ``object_ids`` (per pixel) become ``CloudPoint.object_id``."""
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an H×W image, got shape {depth.shape}")
    height, width = depth.shape
    for name, image, channels in (("rgb", rgb, 3), ("object_ids", object_ids, None)):
        if image is not None:
            expected = (height, width, channels) if channels else (height, width)
            if np.shape(image) != expected:
                raise ValueError(f"{name} has shape {np.shape(image)}, expected {expected}")
    fx, fy, cx, cy = k
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be positive, got fx={fx} fy={fy}")
    v, u = np.mgrid[0:height, 0:width]
    valid = np.isfinite(depth) & (depth > 0.0) & (depth <= max_depth_m)
    z = np.where(valid, depth, 0.0)
    p_camera = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1).reshape(-1, 3)
    rotation = np.asarray(world_rotation_camera, dtype=np.float64).reshape(3, 3)
    p_world = p_camera @ rotation.T + np.asarray(world_translation_camera, dtype=np.float64).reshape(1, 3)
    flat_valid = valid.reshape(-1)
    p_world[~flat_valid] = 0.0
    points = np.zeros(height * width, wire.CLOUD_POINT_DTYPE)
    points["position_in_world"] = p_world
    points["valid"] = flat_valid
    points["anchor"] = wire.NO_ANCHOR
    if rgb is not None:
        points["rgb"] = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if object_ids is not None:
        points["object_id"] = np.asarray(object_ids, dtype=np.uint8).reshape(-1)
    return points


@dataclass
class RgbdView:
    """One camera's images and calibration at one instant (OpenCV camera axes)."""

    depth_m: np.ndarray
    """H×W z-depth, metres (0 or non-finite: no return)."""
    k: tuple[float, float, float, float]
    """``(fx, fy, cx, cy)``, pixels."""
    world_rotation_camera: np.ndarray
    world_translation_camera: np.ndarray
    rgb: np.ndarray | None = None
    """H×W×3 sRGB, optional."""
    object_ids: np.ndarray | None = None
    """H×W segmentation (``CloudPoint.object_id``), optional."""


def frame_from_views(views: Sequence[RgbdView], world_from_gripper: Sequence[float] | np.ndarray,
                     gripper_closed: bool, anchors: np.ndarray | None = None) -> Frame:
    """A scene (or demo) frame from up to ``wire.MAX_CAMERAS`` RGB-D views: their organized
    clouds camera after camera, with ``CameraInfo`` for each, then ``anchors`` (a
    ``CLOUD_POINT_DTYPE`` array of ground-truth anchor points, if any)."""
    if not 1 <= len(views) <= wire.MAX_CAMERAS:
        raise ValueError(f"a frame takes 1 to {wire.MAX_CAMERAS} views, got {len(views)}")
    clouds, cameras = [], []
    first = 0
    for v in views:
        height, width = np.shape(v.depth_m)
        clouds.append(organized_cloud(v.depth_m, v.k, v.world_rotation_camera, v.world_translation_camera,
                                      v.rgb, v.object_ids))
        cameras.append(camera_info(width, height, v.k, pose7(v.world_rotation_camera, v.world_translation_camera),
                                   first))
        first += width * height
    extra = anchors if anchors is not None else np.zeros(0, wire.CLOUD_POINT_DTYPE)
    return Frame(np.asarray(world_from_gripper, dtype=np.float64), gripper_closed, cameras,
                 np.concatenate([*clouds, extra]), len(extra))
