//! Virtual RGB-D cameras: organized depth, colour and per-pixel object and part ids, by ray casting
//! against each part's BVH (parry), with optional depth noise and dropout.

use glamx::{Pose3, Vec3};
use matching_geometry::camera::{PinholeIntrinsics, look_at};
use parry3d::{
    query::{Ray, RayCast},
    shape::TriMesh,
};

use crate::{SimError, rng::SimRng, world::World};

/// Pixel id of nothing hit.
pub const ID_NONE: u8 = 0;
/// Pixel id of the table.
pub const ID_TABLE: u8 = 1;
/// Pixel id of the gripper.
pub const ID_GRIPPER: u8 = 2;
/// Object `i` of the world has pixel id `OBJECT_ID_OFFSET + i`.
pub const OBJECT_ID_OFFSET: u8 = 3;

/// The table top (z = 0) spans this region of the world, metres.
const TABLE_X: (f32, f32) = (-0.1, 1.1);
const TABLE_Y: (f32, f32) = (-0.7, 0.7);
/// Farthest depth rendered, metres.
const MAX_DEPTH_M: f32 = 4.0;

/// A camera: name, intrinsics and `world_from_camera` (OpenCV axes).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Its name.
    pub name: String,
    /// Its intrinsics.
    pub intrinsics: PinholeIntrinsics,
    /// `world_from_camera`.
    pub world_from_camera: Pose3,
}

/// The embedded default: three cameras around the table looking at the workspace centre.
pub fn default_cameras(width: u32, height: u32) -> Result<Vec<Camera>, SimError> {
    let intrinsics = PinholeIntrinsics::from_vertical_fov(width, height, 55f32.to_radians())?;
    let target = Vec3::new(0.52, 0.0, 0.05);
    [
        ("front", Vec3::new(1.2, 0.0, 0.55)),
        ("left", Vec3::new(0.5, 0.72, 0.5)),
        ("right", Vec3::new(0.5, -0.72, 0.5)),
    ]
    .into_iter()
    .map(|(name, eye)| {
        Ok(Camera {
            name: name.to_string(),
            intrinsics,
            world_from_camera: look_at(eye, target, Vec3::Z)?,
        })
    })
    .collect()
}

/// Depth noise and dropout, off by default.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
pub struct DepthNoise {
    /// Standard deviation of additive Gaussian depth noise, metres.
    pub std_m: f32,
    /// Probability that a valid pixel is dropped (depth 0).
    pub dropout: f32,
}

/// One camera's organized image: row-major, `width × height` entries each.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    /// Depth along the optical axis, metres; 0 where nothing was seen.
    pub depth_m: Vec<f32>,
    /// Colour, sRGB.
    pub rgb: Vec<[u8; 3]>,
    /// Object id per pixel ([`ID_NONE`], [`ID_TABLE`], [`ID_GRIPPER`] or `OBJECT_ID_OFFSET + i`).
    pub object_id: Vec<u8>,
    /// Part index within the object per pixel (0 for table, gripper and nothing).
    pub part_id: Vec<u8>,
}

impl RenderedView {
    /// The world-frame point of pixel `index`, or `None` where there is no depth.
    pub fn point_in_world(&self, camera: &Camera, index: usize) -> Option<Vec3> {
        let d = self.depth_m[index];
        (d > 0.0).then(|| camera.world_from_camera * camera.intrinsics.deproject_pixel(index, d))
    }
}

/// What a pixel's ray hit: colour, object id, part id and the surface normal (world).
type Hit = ([u8; 3], u8, u8, Vec3);

struct Primitive<'a> {
    world_from_mesh: Pose3,
    mesh: &'a TriMesh,
    aabb_min: Vec3,
    aabb_max: Vec3,
    color: [u8; 3],
    object_id: u8,
    part_id: u8,
}

/// A renderer for a fixed set of cameras, with the gripper's meshes and the cameras' rays ready.
pub struct Renderer {
    cameras: Vec<Camera>,
    /// Per camera and pixel, the ray direction in the world frame (camera z scaled to 1).
    rays_in_world: Vec<Vec<Vec3>>,
    gripper_open: Vec<(Pose3, TriMesh)>,
    gripper_closed: Vec<(Pose3, TriMesh)>,
}

fn box_mesh(hx: f32, hy: f32, hz: f32) -> Result<TriMesh, SimError> {
    let (v, t) = crate::surface::Surface::Cuboid {
        half_extents: Vec3::new(hx, hy, hz),
    }
    .tessellate();
    TriMesh::new(v, t).map_err(|e| SimError::Mesh {
        category: "gripper".into(),
        part: "finger".into(),
        reason: format!("{e:?}"),
    })
}

/// The gripper as boxes in the gripper frame: a palm and two fingers ending at the tool centre point.
fn gripper_boxes(opening_m: f32) -> Result<Vec<(Pose3, TriMesh)>, SimError> {
    let half = 0.5 * opening_m + 0.006;
    Ok(vec![
        (
            Pose3::from_translation(Vec3::new(0.0, 0.0, -0.06)),
            box_mesh(0.02, half + 0.006, 0.01)?,
        ),
        (
            Pose3::from_translation(Vec3::new(0.0, half, -0.025)),
            box_mesh(0.01, 0.005, 0.025)?,
        ),
        (
            Pose3::from_translation(Vec3::new(0.0, -half, -0.025)),
            box_mesh(0.01, 0.005, 0.025)?,
        ),
        (
            Pose3::from_translation(Vec3::new(0.0, 0.0, -0.11)),
            box_mesh(0.015, 0.015, 0.04)?,
        ),
    ])
}

fn slab(origin: Vec3, inv_dir: Vec3, min: Vec3, max: Vec3) -> f32 {
    let t1 = (min - origin) * inv_dir;
    let t2 = (max - origin) * inv_dir;
    let t_near = t1.min(t2).max_element().max(0.0);
    let t_far = t1.max(t2).min_element();
    if t_near <= t_far {
        t_near
    } else {
        f32::INFINITY
    }
}

fn shade(color: [u8; 3], normal: Vec3, light: Vec3) -> [u8; 3] {
    let k = 0.35 + 0.65 * normal.dot(light).abs();
    color.map(|c| (c as f32 * k).min(255.0) as u8)
}

impl Renderer {
    /// A renderer for `cameras`.
    pub fn new(cameras: Vec<Camera>) -> Result<Self, SimError> {
        let rays_in_world = cameras
            .iter()
            .map(|c| {
                (0..c.intrinsics.pixel_count())
                    .map(|i| {
                        let (u, v) = c.intrinsics.pixel_centre(i);
                        c.world_from_camera.rotation * c.intrinsics.ray_in_camera(u, v)
                    })
                    .collect()
            })
            .collect();
        Ok(Self {
            cameras,
            rays_in_world,
            gripper_open: gripper_boxes(0.08)?,
            gripper_closed: gripper_boxes(0.01)?,
        })
    }

    /// The cameras.
    pub fn cameras(&self) -> &[Camera] {
        &self.cameras
    }

    fn primitives<'a>(&'a self, world: &'a World) -> Vec<Primitive<'a>> {
        let mut prims = Vec::new();
        let mut push = |world_from_mesh: Pose3, mesh: &'a TriMesh, color, object_id, part_id| {
            let aabb = mesh.aabb(&world_from_mesh);
            prims.push(Primitive {
                world_from_mesh,
                mesh,
                aabb_min: aabb.mins,
                aabb_max: aabb.maxs,
                color,
                object_id,
                part_id,
            });
        };
        for (i, object) in world.objects.iter().enumerate() {
            for (p, part) in object.parts.iter().enumerate() {
                push(
                    world.world_from_part(i, p),
                    &part.mesh,
                    part.color,
                    OBJECT_ID_OFFSET + i as u8,
                    p as u8,
                );
            }
        }
        let fingers = if world.gripper.closed {
            &self.gripper_closed
        } else {
            &self.gripper_open
        };
        for (gripper_from_box, mesh) in fingers {
            push(
                world.gripper.world_from_gripper * *gripper_from_box,
                mesh,
                [60, 60, 66],
                ID_GRIPPER,
                0,
            );
        }
        prims
    }

    /// Renders every camera's view of `world`; `rng` drives the noise.
    ///
    /// Each camera first intersects every pixel's ray with the table plane; then each part is ray
    /// cast only over the pixels its bounding box projects to, keeping the nearest hit.
    pub fn render(&self, world: &World, noise: &DepthNoise, rng: &mut SimRng) -> Vec<RenderedView> {
        let prims = self.primitives(world);
        let light = Vec3::new(0.3, 0.2, 1.0).normalize();
        self.cameras
            .iter()
            .zip(&self.rays_in_world)
            .map(|(camera, rays)| {
                let n = rays.len();
                let origin = camera.world_from_camera.translation;
                let mut best = vec![MAX_DEPTH_M; n];
                let mut hit: Vec<Option<Hit>> = vec![None; n];
                for (i, dir) in rays.iter().enumerate() {
                    if dir.z < 0.0 {
                        let t = -origin.z / dir.z;
                        let p = origin + dir * t;
                        if t < best[i]
                            && (TABLE_X.0..TABLE_X.1).contains(&p.x)
                            && (TABLE_Y.0..TABLE_Y.1).contains(&p.y)
                        {
                            best[i] = t;
                            let checker =
                                ((p.x / 0.05).floor() as i32 + (p.y / 0.05).floor() as i32) & 1;
                            let color = if checker == 0 {
                                [150, 130, 110]
                            } else {
                                [125, 108, 92]
                            };
                            hit[i] = Some((color, ID_TABLE, 0, Vec3::Z));
                        }
                    }
                }
                let k = &camera.intrinsics;
                for prim in &prims {
                    let Some((x0, y0, x1, y1)) = pixel_rect(camera, prim.aabb_min, prim.aabb_max)
                    else {
                        continue;
                    };
                    for y in y0..=y1 {
                        for x in x0..=x1 {
                            let i = y * k.width as usize + x;
                            let dir = rays[i];
                            if slab(origin, dir.recip(), prim.aabb_min, prim.aabb_max) >= best[i] {
                                continue;
                            }
                            let ray = Ray::new(origin, dir);
                            if let Some(x) = prim.mesh.cast_ray_and_get_normal(
                                &prim.world_from_mesh,
                                &ray,
                                best[i],
                                false,
                            ) {
                                best[i] = x.time_of_impact;
                                hit[i] = Some((prim.color, prim.object_id, prim.part_id, x.normal));
                            }
                        }
                    }
                }
                let mut view = RenderedView {
                    depth_m: vec![0.0; n],
                    rgb: vec![[0, 0, 0]; n],
                    object_id: vec![ID_NONE; n],
                    part_id: vec![0; n],
                };
                for i in 0..n {
                    let Some((color, object_id, part_id, normal)) = hit[i] else {
                        continue;
                    };
                    if noise.dropout > 0.0 && rng.chance(noise.dropout) {
                        continue;
                    }
                    let depth = if noise.std_m > 0.0 {
                        best[i] + noise.std_m * rng.normal()
                    } else {
                        best[i]
                    };
                    view.depth_m[i] = depth.max(1e-3);
                    view.rgb[i] = shade(color, normal, light);
                    view.object_id[i] = object_id;
                    view.part_id[i] = part_id;
                }
                view
            })
            .collect()
    }
}

/// The pixel rectangle (inclusive) a world box projects to in `camera`, or `None` when it is
/// outside the image. A box reaching behind the camera covers the whole image.
fn pixel_rect(camera: &Camera, min: Vec3, max: Vec3) -> Option<(usize, usize, usize, usize)> {
    let k = &camera.intrinsics;
    let camera_from_world = camera.world_from_camera.inverse();
    let (mut u0, mut v0, mut u1, mut v1) = (
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    );
    for c in 0..8 {
        let corner = Vec3::new(
            if c & 1 == 0 { min.x } else { max.x },
            if c & 2 == 0 { min.y } else { max.y },
            if c & 4 == 0 { min.z } else { max.z },
        );
        match k.project(camera_from_world * corner) {
            Some((u, v)) => {
                u0 = u0.min(u);
                v0 = v0.min(v);
                u1 = u1.max(u);
                v1 = v1.max(v);
            }
            None => {
                (u0, v0, u1, v1) = (0.0, 0.0, k.width as f32, k.height as f32);
                break;
            }
        }
    }
    let (w, h) = (k.width as f32, k.height as f32);
    if u1 < 0.0 || v1 < 0.0 || u0 >= w || v0 >= h {
        return None;
    }
    let clamp = |x: f32, hi: f32| x.floor().clamp(0.0, hi - 1.0) as usize;
    Some((clamp(u0, w), clamp(v0, h), clamp(u1, w), clamp(v1, h)))
}
