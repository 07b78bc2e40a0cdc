//! Ground-truth correspondences: each object's W anchors in the world, the nearest observed point of
//! the rendered clouds, and whether the anchor is visible (nearest point on the same object, closer
//! than r_vis).

use std::collections::HashMap;

use glamx::Vec3;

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

struct CloudIndex {
    cell_m: f32,
    cells: HashMap<(i32, i32, i32), Vec<(Vec3, u32, u8)>>,
}

impl CloudIndex {
    fn key(&self, p: Vec3) -> (i32, i32, i32) {
        let k = p / self.cell_m;
        (k.x.floor() as i32, k.y.floor() as i32, k.z.floor() as i32)
    }

    fn nearest(&self, p: Vec3) -> Option<(f32, Vec3, u32, u8)> {
        let (x, y, z) = self.key(p);
        let mut best: Option<(f32, Vec3, u32, u8)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(points) = self.cells.get(&(x + dx, y + dy, z + dz)) else {
                        continue;
                    };
                    for &(q, pixel, id) in points {
                        let d = (q - p).length_squared();
                        // Ties go to the lower packed pixel so the result does not depend on order.
                        if best.is_none_or(|(bd, _, bp, _)| d < bd || (d == bd && pixel < bp)) {
                            best = Some((d, q, pixel, id));
                        }
                    }
                }
            }
        }
        best.map(|(d, q, pixel, id)| (d.sqrt(), q, pixel, id))
    }
}

/// The ground truth of every object of `world` given the rendered `views` of `cameras`.
pub fn ground_truth(
    world: &World,
    cameras: &[Camera],
    views: &[RenderedView],
    r_vis_m: f32,
) -> Vec<ObjectGroundTruth> {
    let mut index = CloudIndex {
        cell_m: (2.0 * r_vis_m).max(0.005),
        cells: HashMap::new(),
    };
    for (c, (camera, view)) in cameras.iter().zip(views).enumerate() {
        for i in 0..view.depth_m.len() {
            if let Some(p) = view.point_in_world(camera, i) {
                let key = index.key(p);
                index
                    .cells
                    .entry(key)
                    .or_default()
                    .push((p, pack_pixel(c, i), view.object_id[i]));
            }
        }
    }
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
                if let Some((d, q, pixel, id)) = index.nearest(*p) {
                    gt.observed_in_world[a] = q;
                    gt.observed_pixel[a] = pixel;
                    gt.visible[a] = d < r_vis_m && id == own_id;
                }
            }
            gt
        })
        .collect()
}
