//! Ground-truth correspondences: each object's W anchors in the world, the nearest observed point of
//! the rendered clouds (searched within r_vis, in the image window the anchor projects to), and whether the anchor is visible (nearest point on the same object, closer
//! than r_vis).

use glamx::{Pose3, Vec3};

use crate::{
    render::{Camera, OBJECT_ID_OFFSET, RenderedView},
    world::World,
};

/// Default visibility radius r_vis, metres (about one pixel's footprint at 160×120 and 1 m).
pub const DEFAULT_R_VIS_M: f32 = 0.01;

/// "No observed point" in [`ObjectGroundTruth::observed_pixel`].
pub const NO_OBSERVATION: u32 = u32::MAX;

/// The ground truth of one object in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectGroundTruth {
    /// Each anchor's world position, metres.
    pub anchor_in_world: Vec<Vec3>,
    /// The nearest observed point to each anchor (world), or the anchor itself when none is near.
    pub observed_in_world: Vec<Vec3>,
    /// `camera << 24 | pixel` of the observed point, or [`NO_OBSERVATION`].
    pub observed_pixel: Vec<u32>,
    /// Whether each anchor is visible.
    pub visible: Vec<bool>,
}

/// Packs a camera index and a pixel index into one `u32`.
pub fn pack_pixel(camera: usize, pixel: usize) -> u32 {
    ((camera as u32) << 24) | (pixel as u32 & 0x00FF_FFFF)
}

/// Unpacks [`pack_pixel`].
pub fn unpack_pixel(packed: u32) -> (usize, usize) {
    ((packed >> 24) as usize, (packed & 0x00FF_FFFF) as usize)
}

/// Observed points are searched within this many times r_vis of an anchor.
const SEARCH_RADIUS_FACTOR: f32 = 1.0;
/// Largest image window searched around an anchor's projection, pixels (radius).
const MAX_WINDOW_PX: i32 = 6;

/// The nearest observed point to `p` among the pixels of every view around `p`'s projection:
/// any point within the search radius projects into that window. Distances are measured in each
/// camera's frame (rigid, so equal to world distances). Ties go to the lower packed pixel so the
/// result does not depend on the order of the search.
fn nearest_observed(
    p: Vec3,
    cameras: &[(Pose3, &Camera)],
    views: &[RenderedView],
    search_radius_m: f32,
) -> Option<(f32, Vec3, u32, u8)> {
    let mut best: Option<(f32, usize, usize, Vec3)> = None;
    for (c, (camera_from_world, camera)) in cameras.iter().enumerate() {
        let k = &camera.intrinsics;
        let p_in_camera = *camera_from_world * p;
        let Some((u, v)) = k.project(p_in_camera) else {
            continue;
        };
        let window =
            ((search_radius_m * k.fx.max(k.fy) / p_in_camera.z).ceil() as i32).min(MAX_WINDOW_PX);
        let (cu, cv) = (u.floor() as i32, v.floor() as i32);
        let depth = &views[c].depth_m;
        let (inv_fx, inv_fy) = (1.0 / k.fx, 1.0 / k.fy);
        for y in (cv - window).max(0)..=(cv + window).min(k.height as i32 - 1) {
            let ray_y = (y as f32 + 0.5 - k.cy) * inv_fy;
            for x in (cu - window).max(0)..=(cu + window).min(k.width as i32 - 1) {
                let i = y as usize * k.width as usize + x as usize;
                let d = depth[i];
                if d <= 0.0 {
                    continue;
                }
                let q = Vec3::new((x as f32 + 0.5 - k.cx) * inv_fx * d, ray_y * d, d);
                let d = (q - p_in_camera).length_squared();
                let better = best.is_none_or(|(bd, bc, bi, _)| {
                    d < bd || (d == bd && pack_pixel(c, i) < pack_pixel(bc, bi))
                });
                if better {
                    best = Some((d, c, i, q));
                }
            }
        }
    }
    best.map(|(d, c, i, q_in_camera)| {
        (
            d.sqrt(),
            cameras[c].1.world_from_camera * q_in_camera,
            pack_pixel(c, i),
            views[c].object_id[i],
        )
    })
}

/// The ground truth of every object of `world` given the rendered `views` of `cameras`.
pub fn ground_truth(
    world: &World,
    cameras: &[Camera],
    views: &[RenderedView],
    r_vis_m: f32,
) -> Vec<ObjectGroundTruth> {
    let cameras: Vec<(Pose3, &Camera)> = cameras
        .iter()
        .map(|c| (c.world_from_camera.inverse(), c))
        .collect();
    let search_radius_m = SEARCH_RADIUS_FACTOR * r_vis_m;
    world
        .objects
        .iter()
        .enumerate()
        .map(|(o, object)| {
            let state = &world.state[o];
            let anchors: Vec<Vec3> = object
                .anchors_in_object(state.joint_q)
                .into_iter()
                .map(|p| state.world_from_object * p)
                .collect();
            let own_id = OBJECT_ID_OFFSET + o as u8;
            let mut gt = ObjectGroundTruth {
                observed_in_world: anchors.clone(),
                observed_pixel: vec![NO_OBSERVATION; anchors.len()],
                visible: vec![false; anchors.len()],
                anchor_in_world: anchors,
            };
            for (a, p) in gt.anchor_in_world.iter().enumerate() {
                if let Some((d, q, pixel, id)) =
                    nearest_observed(*p, &cameras, views, search_radius_m)
                {
                    gt.observed_in_world[a] = q;
                    gt.observed_pixel[a] = pixel;
                    gt.visible[a] = d < r_vis_m && id == own_id;
                }
            }
            gt
        })
        .collect()
}
