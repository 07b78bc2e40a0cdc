"""Depth-to-cloud conversion: unit checks, and a Meta-World render whose segmented object points
lie on the object's true surface."""

import numpy as np
import pytest

from matching_client import wire
from matching_client.cloud import (
    RgbdView,
    frame_from_views,
    organized_cloud,
    pinhole_from_fovy,
    pose7,
    quat_xyzw_from_matrix,
)


def test_a_flat_wall_back_projects_to_its_plane() -> None:
    k = pinhole_from_fovy(60.0, 32, 24)
    depth = np.full((24, 24 // 24 * 32), 2.0)
    depth[0, 0] = 0.0  # no return
    rotation = np.eye(3)
    cloud = organized_cloud(depth, k, rotation, np.array([1.0, 0.0, 0.0]))
    assert cloud.dtype == wire.CLOUD_POINT_DTYPE and len(cloud) == 24 * 32
    assert cloud["valid"][0] == 0 and cloud["valid"][1:].all()
    assert np.allclose(cloud["position_in_world"][1:, 2], 2.0)
    # The principal point's neighbourhood is on the optical axis.
    centre = cloud["position_in_world"][cloud["valid"] == 1].mean(axis=0)
    assert np.allclose(centre[:2], [1.0, 0.0], atol=0.01)


def test_views_make_one_frame_camera_after_camera() -> None:
    small = RgbdView(np.full((4, 6), 1.0), pinhole_from_fovy(50.0, 6, 4), np.eye(3), np.zeros(3))
    large = RgbdView(np.full((8, 10), 2.0), pinhole_from_fovy(50.0, 10, 8), np.eye(3), np.array([0.0, 0.0, 1.0]),
                     object_ids=np.full((8, 10), wire.OBJECT_ID_FIRST))
    anchors = np.zeros(3, wire.CLOUD_POINT_DTYPE)
    anchors["anchor"] = [0, 1, 2]
    frame = frame_from_views([small, large], [0.1, 0.2, 0.3, 0, 0, 0, 1], True, anchors)
    frame.check()
    assert [c.first_point for c in frame.cameras] == [0, 24]
    assert [(c.width, c.height) for c in frame.cameras] == [(6, 4), (10, 8)]
    assert len(frame.points) == 24 + 80 + 3 and frame.anchor_points == 3
    assert np.allclose(frame.points["position_in_world"][24:104, 2], 3.0)
    assert (frame.points["object_id"][24:104] == wire.OBJECT_ID_FIRST).all()
    with pytest.raises(ValueError, match="1 to 4 views"):
        frame_from_views([small] * 5, np.zeros(7), False)


def test_quaternion_round_trip() -> None:
    angle = 2.5
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    q = quat_xyzw_from_matrix(rotation)
    assert np.allclose(np.abs(q), [0, 0, np.sin(angle / 2), np.cos(angle / 2)])
    assert pose7(rotation, [1, 2, 3])[:3].tolist() == [1, 2, 3]


def test_bad_images_are_refused() -> None:
    k = pinhole_from_fovy(45.0, 4, 4)
    with pytest.raises(ValueError, match="rgb has shape"):
        organized_cloud(np.ones((4, 4)), k, np.eye(3), np.zeros(3), rgb=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="H×W"):
        organized_cloud(np.ones(16), k, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="fovy"):
        pinhole_from_fovy(0.0, 4, 4)


def _cylinder_surface_distance(p_in_geom: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    d = np.stack([np.hypot(p_in_geom[:, 0], p_in_geom[:, 1]) - radius, np.abs(p_in_geom[:, 2]) - half_height], 1)
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    inside = np.minimum(d.max(axis=1), 0.0)
    return np.abs(outside + inside)


@pytest.mark.parametrize("upright", [True, False])
def test_meta_world_object_points_lie_on_its_surface(upright: bool) -> None:
    pytest.importorskip("metaworld")
    import mujoco

    from matching_client.meta_world import MetaWorldScene, make_env

    env = make_env("pick-place-v3", 0)
    env.reset()
    scene = MetaWorldScene(env, width=256, height=256, upright=upright)
    try:
        # The corner cameras hang upside down; upright images have the world's up pointing up.
        for name in scene.cameras:
            rotation, _ = scene.world_from_camera(name)
            up_in_image_y = (rotation.T @ np.array([0.0, 0.0, 1.0]))[1]  # OpenCV: y points down
            assert (up_in_image_y < 0) == upright, name
        frame = scene.frame()
        m, d = env.model, env.data
        geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
        assert m.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CYLINDER
        radius, half_height = m.geom_size[geom][:2]
        cloud = frame.points[: len(frame.points) - frame.anchor_points]
        for i, camera in enumerate(frame.cameras):
            view = cloud[camera.first_point: camera.first_point + camera.width * camera.height]
            on_object = view[(view["valid"] == 1) & (view["object_id"] == wire.OBJECT_ID_FIRST)]
            assert len(on_object) >= 20, f"camera {scene.cameras[i]} sees {len(on_object)} object pixels"
            p_in_geom = (on_object["position_in_world"] - d.geom_xpos[geom]) @ d.geom_xmat[geom].reshape(3, 3)
            error = _cylinder_surface_distance(p_in_geom, radius, half_height)
            assert np.percentile(error, 95) < 0.002, f"camera {scene.cameras[i]}: worst {error.max()} m"
            assert np.median(error) < 0.001
        # Anchors: 128 on the puck, 128 on the goal marker (a sphere site), each on its surface.
        assert scene.object_names == ["obj", "goal"]
        anchors = frame.points[len(frame.points) - frame.anchor_points:]
        assert frame.anchor_points == 256
        puck = anchors[anchors["object_id"] == wire.OBJECT_ID_FIRST]
        assert len(puck) == 128 and puck["valid"].sum() > 10
        assert sorted(puck["anchor"]) == list(range(128))
        p_in_geom = (puck["position_in_world"] - d.geom_xpos[geom]) @ d.geom_xmat[geom].reshape(3, 3)
        assert _cylinder_surface_distance(p_in_geom, radius, half_height).max() < 1e-5
        goal = anchors[anchors["object_id"] == wire.OBJECT_ID_FIRST + 1]
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        distance = np.linalg.norm(goal["position_in_world"] - d.site_xpos[site], axis=1)
        assert len(goal) == 128 and np.allclose(distance, m.site_size[site][0], atol=1e-5)
        assert (cloud["object_id"] == wire.OBJECT_ID_FIRST + 1).sum() > 0, "the goal marker is not segmented"
    finally:
        scene.close()
