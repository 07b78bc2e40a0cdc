"""A Meta-World adapter: RGB-D scene frames from three of the scene's cameras, ground-truth
correspondences from the object geoms, demos from the shipped scripted experts, and ArmCommands
mapped to Meta-World's 4-d action (``pip install 'matching-client[metaworld]'``; renders with
``MUJOCO_GL=egl``, which needs Debian's ``libegl1`` and ``libgl1-mesa-dri``).

Segmentation follows the daemon's simulator: object id 0 background (and the arm), 1 the table,
2 the gripper, 3 + i the i-th object: the bodies under the world other than the table, the robot
and the mocap, then the task's goal marker (site ``goal``) where the task renders one.
"""

from __future__ import annotations

import functools
import os
import sys
from dataclasses import dataclass
from typing import Any, Sequence

# MuJoCo picks its GL back end when it is first imported.
_GL_CHOSEN_BEFORE_US = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from . import wire  # noqa: E402
from .client import Frame  # noqa: E402
from .cloud import RgbdView, frame_from_views, pinhole_from_fovy  # noqa: E402

DEFAULT_CAMERAS = ("corner", "corner2", "corner3")
"""The three scene cameras frames are rendered from."""
ACTION_SCALE_M = 0.01
"""Meta-World's hand moves ``action[:3] * 0.01`` m per step."""

_TABLE_BODIES = ("tablelink", "RetainingWall")
_ROBOT_ROOT = "base"
_GRIPPER_BODY = "hand"
_NOT_OBJECTS = (*_TABLE_BODIES, _ROBOT_ROOT, "mocap")
GOAL_SITE = "goal"
"""The site of a task's goal marker: an object of its own where the task renders it."""
# OpenCV camera axes (x right, y down, z forward) from MuJoCo's (x right, y up, looking along -z).
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])


@functools.lru_cache(maxsize=1)
def ml45() -> Any:
    """Meta-World's ML45 benchmark (seed 0), built once per process (it takes seconds)."""
    import metaworld

    return metaworld.ML45(seed=0)


def make_env(task: str, variant: int, benchmark: Any = None) -> Any:
    """The ML45 train environment ``task`` (e.g. ``pick-place-v3``) on its ``variant``-th train
    task (object and goal positions), fully observable so the scripted expert can run."""
    benchmark = benchmark or ml45()
    if task not in benchmark.train_classes:
        known = ", ".join(sorted(benchmark.train_classes))
        held_out = task in benchmark.test_classes
        raise ValueError(f"{task} is {'a held-out ML45 test task' if held_out else 'not an ML45 train task'}; "
                         f"train tasks: {known}")
    env = benchmark.train_classes[task]()
    set_variant(env, task, variant, benchmark)
    return env


def set_variant(env: Any, task: str, variant: int, benchmark: Any = None) -> None:
    """Puts ``env`` (an ML45 train environment of ``task``) on its ``variant``-th train task, fully
    observable; the next ``reset`` places the objects and the goal of that variant."""
    tasks = [t for t in (benchmark or ml45()).train_tasks if t.env_name == task]
    env.set_task(tasks[variant % len(tasks)])
    env._partially_observable = False  # set_task resets it; the experts read the goal


def expert(task: str) -> Any:
    """Meta-World's scripted expert for ``task``."""
    from metaworld.policies import ENV_POLICY_MAP

    policy: Any = ENV_POLICY_MAP[task]
    return policy()


def workspace(env: Any, margin_m: float = 0.05) -> tuple[list[float], list[float]]:
    """The box (min, max, world frame, metres) the planner keeps the gripper in for ``env``: the
    hand's mocap box, grown by ``margin_m`` for the offset between the hand and the tool centre
    point (Meta-World clamps the hand to its box itself)."""
    low = np.asarray(env.mocap_low, dtype=np.float64) - margin_m
    high = np.asarray(env.mocap_high, dtype=np.float64) + margin_m
    return [float(v) for v in low], [float(v) for v in high]


def action_from_command(command: wire.ArmCommand, tcp_in_world: np.ndarray) -> np.ndarray:
    """Meta-World's action for an ArmCommand: the translation to the command's gripper position in
    units of 1 cm, clipped to [-1, 1], and the gripper (+1 close, -1 open). Orientation is fixed in
    Meta-World and is ignored."""
    delta = np.asarray(command.world_from_gripper[:3], dtype=np.float64) - np.asarray(tcp_in_world)
    action = np.empty(4)
    action[:3] = np.clip(delta / ACTION_SCALE_M, -1.0, 1.0)
    action[3] = 1.0 if command.gripper_close else -1.0
    return action


@dataclass
class _Surface:
    """Anchor points fixed on one geom or site, in its own frame."""

    kind: mujoco.mjtObj
    index: int
    points: np.ndarray


def _mesh_triangles(model: mujoco.MjModel, mesh: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts = model.mesh_vert[model.mesh_vertadr[mesh]: model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
    faces = model.mesh_face[model.mesh_faceadr[mesh]: model.mesh_faceadr[mesh] + model.mesh_facenum[mesh]]
    return verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]


def _surface_area(model: mujoco.MjModel, kind: int, size: np.ndarray, mesh: int) -> float:
    """The surface area of a MuJoCo shape (``mjtGeom``) of ``size``, m²."""
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        a, b, c = _mesh_triangles(model, mesh)
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(4 * np.pi * size[0] ** 2)
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:  # Knud Thomsen's approximation
        x, y, z = size**1.6
        return float(4 * np.pi * ((x * y + x * z + y * z) / 3) ** (1 / 1.6))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        x, y, z = size
        return float(8 * (x * y + y * z + x * z))
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return float(4 * np.pi * size[0] * size[1] + 2 * np.pi * size[0] ** 2)
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(4 * np.pi * size[0] * size[1] + 4 * np.pi * size[0] ** 2)
    raise ValueError(f"no surface area for geom type {kind}")


def _sample_surface(model: mujoco.MjModel, kind: int, size: np.ndarray, mesh: int, count: int,
                    rng: np.random.Generator) -> np.ndarray:
    """``count`` points uniformly on a MuJoCo shape's surface, in its frame."""
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        a, b, c = _mesh_triangles(model, mesh)
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        face = rng.choice(len(a), count, p=area / area.sum())
        r1, r2 = rng.random(count), rng.random(count)
        s = np.sqrt(r1)
        return (1 - s)[:, None] * a[face] + (s * (1 - r2))[:, None] * b[face] + (s * r2)[:, None] * c[face]
    if kind in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        d = rng.normal(size=(count, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d * (size if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID else np.full(3, size[0]))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
        face = rng.choice(6, count, p=areas / areas.sum())
        p = rng.uniform(-1.0, 1.0, size=(count, 3)) * size
        axis = face // 2
        p[np.arange(count), axis] = np.where(face % 2 == 0, -1.0, 1.0) * size[axis]
        return p
    if kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        radius, half = size[0], size[1]
        side = 4 * np.pi * radius * half
        ends = np.pi * radius**2 * (1 if kind == mujoco.mjtGeom.mjGEOM_CYLINDER else 2)
        end = rng.random(count) >= side / (side + 2 * ends)
        angle = rng.uniform(0, 2 * np.pi, count)
        sign = np.where(rng.random(count) < 0.5, -1.0, 1.0)
        p = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-half, half, count)], 1)
        if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            r = radius * np.sqrt(rng.random(count))
            cap = np.stack([r * np.cos(angle), r * np.sin(angle), sign * half], 1)
        else:
            d = rng.normal(size=(count, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            d[:, 2] = np.abs(d[:, 2]) * sign
            cap = d * radius + np.stack([np.zeros(count), np.zeros(count), sign * half], 1)
        p[end] = cap[end]
        return p
    raise ValueError(f"no surface sampler for geom type {kind}")


class MetaWorldScene:
    """Scene frames of a Meta-World environment for matchingd.

    Renders RGB, depth and segmentation from ``cameras`` at ``width``×``height`` (shadows off),
    back-projects them into organized world-frame clouds and, with ``anchors_per_object`` > 0,
    appends ground-truth anchor points: fixed points on each object's visual geoms (the same ids in
    every frame and episode of the task), placed by the geom's current pose and valid where some
    camera sees them (within ``visibility_tolerance_m`` of its depth). With ``upright``, a camera
    mounted upside down (Meta-World's corner cameras: the world's up points down in their raw
    images) has its images turned by 180° and its frame turned about the optical axis to match, so
    images look the right way up (descriptor networks are not rotation invariant); the cloud is the
    same either way."""

    def __init__(self, env: Any, cameras: Sequence[str] = DEFAULT_CAMERAS, width: int = 128, height: int = 128,
                 anchors_per_object: int = 128, visibility_tolerance_m: float = 0.01, seed: int = 0,
                 rgb: bool = True, upright: bool = True) -> None:
        self.env = env
        self.model: mujoco.MjModel = env.model
        self.data: mujoco.MjData = env.data
        self.cameras = list(cameras)
        self.width, self.height = width, height
        self.rgb = rgb
        self.visibility_tolerance_m = visibility_tolerance_m
        m = self.model
        if len(self.cameras) > wire.MAX_CAMERAS:
            raise ValueError(f"{len(self.cameras)} cameras (at most {wire.MAX_CAMERAS})")
        for name in self.cameras:
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
                known = [m.camera(i).name for i in range(m.ncam)]
                raise ValueError(f"no camera {name!r} in the scene (it has {known})")
        mujoco.mj_forward(m, self.data)
        self._turned = {name: upright and self._upside_down(name) for name in self.cameras}
        m.vis.quality.shadowsize = 512
        m.vis.quality.offsamples = 0
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        try:
            self._renderer = mujoco.Renderer(m, height, width)
        except mujoco.FatalError as e:
            hint = (" mujoco was imported (perhaps by metaworld) before matching_client.meta_world set "
                    "MUJOCO_GL=egl: set MUJOCO_GL=egl in the environment, or import this module first."
                    if _GL_CHOSEN_BEFORE_US else
                    " Headless rendering needs EGL: sudo apt-get install libegl1 libgl1-mesa-dri.")
            raise RuntimeError(f"cannot render Meta-World offscreen ({e}).{hint}") from None
        self.object_bodies = [b for b in range(1, m.nbody)
                              if m.body_parentid[b] == 0 and m.body(b).name not in _NOT_OBJECTS]
        goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, GOAL_SITE)
        self.goal_site = goal if goal >= 0 and m.site_rgba[goal, 3] > 0 and m.site_group[goal] <= 2 else None
        self.object_names = [m.body(b).name for b in self.object_bodies] + (
            [GOAL_SITE] if self.goal_site is not None else [])
        """The objects in object-id order (id 3 + i)."""
        self.geom_object_id = np.array([self._body_object_id(m.geom_bodyid[g]) for g in range(m.ngeom)], np.uint8)
        self.site_object_id = np.array([self._body_object_id(m.site_bodyid[i]) for i in range(m.nsite)], np.uint8)
        if self.goal_site is not None:
            self.site_object_id[self.goal_site] = wire.OBJECT_ID_FIRST + len(self.object_bodies)
        rng = np.random.default_rng(seed)
        self._anchors: list[list[_Surface]] = []
        if anchors_per_object > 0:
            self._anchors = [self._spread(self._body_shapes(root), anchors_per_object, rng)
                             for root in self.object_bodies]
            if self.goal_site is not None:
                self._anchors.append(self._spread([(mujoco.mjtObj.mjOBJ_SITE, self.goal_site)],
                                                  anchors_per_object, rng))

    # --- segmentation and anchors -------------------------------------------------------------
    def _body_object_id(self, body: int) -> int:
        m = self.model
        root = m.body_rootid[body]
        if m.body(root).name in _TABLE_BODIES:
            return wire.OBJECT_ID_TABLE
        b = body
        while b > 0:
            if m.body(b).name == _GRIPPER_BODY:
                return wire.OBJECT_ID_GRIPPER
            b = m.body_parentid[b]
        if root in self.object_bodies:
            return wire.OBJECT_ID_FIRST + self.object_bodies.index(root)
        return wire.OBJECT_ID_NONE

    def _body_shapes(self, root: int) -> list[tuple[mujoco.mjtObj, int]]:
        """The rendered geoms of the bodies under ``root``."""
        m = self.model
        return [(mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)
                if m.body_rootid[m.geom_bodyid[g]] == root and m.geom_group[g] <= 2 and m.geom_rgba[g, 3] > 0]

    def _shape(self, kind: mujoco.mjtObj, index: int) -> tuple[int, np.ndarray, int]:
        m = self.model
        if kind == mujoco.mjtObj.mjOBJ_GEOM:
            return int(m.geom_type[index]), m.geom_size[index], int(m.geom_dataid[index])
        return int(m.site_type[index]), m.site_size[index], -1

    def _spread(self, shapes: list[tuple[mujoco.mjtObj, int]], count: int,
                rng: np.random.Generator) -> list[_Surface]:
        """``count`` anchors over ``shapes``, by surface area."""
        if not shapes:
            return []
        areas = np.array([_surface_area(self.model, *self._shape(k, i)) for k, i in shapes])
        share = rng.multinomial(count, areas / areas.sum())
        return [_Surface(k, i, _sample_surface(self.model, *self._shape(k, i), n, rng))
                for (k, i), n in zip(shapes, share) if n > 0]

    # --- frames ---------------------------------------------------------------------------
    def tcp_in_world(self) -> np.ndarray:
        """The tool centre point, world frame, metres."""
        return np.asarray(self.env.tcp_center, dtype=np.float64)

    def world_from_gripper(self) -> np.ndarray:
        """``[x, y, z, qx, qy, qz, qw]`` of the gripper: the tool centre point with the hand's
        orientation."""
        hand = self.data.body(_GRIPPER_BODY)
        w, x, y, z = hand.xquat
        return np.concatenate([self.tcp_in_world(), [x, y, z, w]])

    def gripper_closed(self) -> bool:
        """Whether the fingers are closed (the last action's gripper command was to close)."""
        return bool(self.data.ctrl[0] > 0.0) if self.model.nu else False

    def _upside_down(self, name: str) -> bool:
        rotation = self.data.camera(name).xmat.reshape(3, 3) @ _CV_FROM_MJ
        return bool((rotation.T @ np.array([0.0, 0.0, 1.0]))[1] > 0.0)  # world up points image-down

    def world_from_camera(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(rotation, translation)`` of camera ``name`` in the world, OpenCV axes (turned about
        the optical axis for an upside-down camera with ``upright``)."""
        cam = self.data.camera(name)
        rotation = cam.xmat.reshape(3, 3) @ _CV_FROM_MJ
        if self._turned[name]:
            rotation = rotation @ np.diag([-1.0, -1.0, 1.0])
        return rotation, cam.xpos.copy()

    def intrinsics(self, name: str) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` of camera ``name`` at this scene's image size."""
        return pinhole_from_fovy(float(self.model.camera(name).fovy[0]), self.width, self.height)

    def render(self, name: str) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """``(rgb, depth_m, object_ids)`` of camera ``name``."""
        r = self._renderer
        rgb = None
        if self.rgb:
            r.update_scene(self.data, camera=name)
            rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=name)
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=name)
        seg = r.render()
        r.disable_segmentation_rendering()
        index, kind = seg[..., 0], seg[..., 1]
        ids = np.full(index.shape, wire.OBJECT_ID_NONE, np.uint8)
        geom = kind == int(mujoco.mjtObj.mjOBJ_GEOM)
        site = kind == int(mujoco.mjtObj.mjOBJ_SITE)
        ids[geom] = self.geom_object_id[index[geom]]
        ids[site] = self.site_object_id[index[site]]
        far = self.model.stat.extent * self.model.vis.map.zfar
        depth[depth >= 0.99 * far] = 0.0
        if self._turned[name]:  # 180° about the principal point, which is the image centre
            rgb = None if rgb is None else np.ascontiguousarray(rgb[::-1, ::-1])
            depth, ids = np.ascontiguousarray(depth[::-1, ::-1]), np.ascontiguousarray(ids[::-1, ::-1])
        return rgb, depth, ids

    def anchors_in_world(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(positions (n, 3), object ids (n,), anchor ids (n,))`` of every anchor now."""
        positions, objects, anchor_ids = [], [], []
        for i, surfaces in enumerate(self._anchors):
            next_id = 0
            for s in surfaces:
                shape = self.data.geom(s.index) if s.kind == mujoco.mjtObj.mjOBJ_GEOM else self.data.site(s.index)
                positions.append(s.points @ shape.xmat.reshape(3, 3).T + shape.xpos)
                objects.append(np.full(len(s.points), wire.OBJECT_ID_FIRST + i))
                anchor_ids.append(np.arange(next_id, next_id + len(s.points)))
                next_id += len(s.points)
        if not positions:
            return np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.uint32)
        return np.concatenate(positions), np.concatenate(objects).astype(np.uint8), np.concatenate(anchor_ids)

    def frame(self) -> Frame:
        """The current scene frame: every camera's organized cloud, then the anchor points."""
        mujoco.mj_forward(self.model, self.data)
        views = []
        for name in self.cameras:
            rgb, depth, ids = self.render(name)
            rotation, translation = self.world_from_camera(name)
            views.append(RgbdView(depth, self.intrinsics(name), rotation, translation, rgb, ids))
        positions, objects, anchor_ids = self.anchors_in_world()
        anchors = np.zeros(len(positions), wire.CLOUD_POINT_DTYPE)
        anchors["position_in_world"] = positions
        anchors["object_id"] = objects
        anchors["anchor"] = anchor_ids
        anchors["valid"] = self._visible(positions, views)
        return frame_from_views(views, self.world_from_gripper(), self.gripper_closed(), anchors)

    def _visible(self, positions: np.ndarray, views: list[RgbdView]) -> np.ndarray:
        seen = np.zeros(len(positions), bool)
        for view in views:
            depth, (fx, fy, cx, cy) = view.depth_m, view.k
            p = (positions - view.world_translation_camera) @ view.world_rotation_camera  # camera frame
            z = p[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.rint(p[:, 0] / z * fx + cx)
                v = np.rint(p[:, 1] / z * fy + cy)
            inside = (z > 0) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
            ui, vi = u[inside].astype(int), v[inside].astype(int)
            near = np.abs(depth[vi, ui] - z[inside]) < self.visibility_tolerance_m
            seen[np.flatnonzero(inside)[near]] = True
        return seen

    def close(self) -> None:
        """Frees the renderer's GL context."""
        self._renderer.close()
