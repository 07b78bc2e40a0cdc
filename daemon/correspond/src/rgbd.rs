//! Organized RGB-D views (one camera's depth, colour and optional source labels per pixel) and
//! frames of them (all cameras at one capture, with the gripper's state).

use matching_geometry::{
    camera::PinholeIntrinsics,
    pose::{Pose3, Vec3},
};

use crate::CorrespondError;

/// Source label of the first object: labels below it are nothing, the table and the gripper
/// (the scene-frame convention the simulator writes in `CloudPoint::object_id`).
pub const FIRST_OBJECT_LABEL: u8 = 3;

/// One camera's organized image, row-major, `width × height` entries each.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdView {
    /// The camera's intrinsics.
    pub intrinsics: PinholeIntrinsics,
    /// `world_from_camera` (OpenCV axes).
    pub world_from_camera: Pose3,
    /// Depth along the optical axis, metres; 0 where there is none.
    pub depth_m: Vec<f32>,
    /// Colour, sRGB.
    pub rgb: Vec<[u8; 3]>,
    /// Per-pixel object labels from the source (objects from [`FIRST_OBJECT_LABEL`] on), or
    /// `None` when the source does not segment (then [`crate::segment`] clusters the cloud).
    pub labels: Option<Vec<u8>>,
}

impl RgbdView {
    /// A view, checked: every per-pixel vector has `width × height` entries and depths are finite
    /// and non-negative.
    pub fn new(
        intrinsics: PinholeIntrinsics,
        world_from_camera: Pose3,
        depth_m: Vec<f32>,
        rgb: Vec<[u8; 3]>,
        labels: Option<Vec<u8>>,
    ) -> Result<Self, CorrespondError> {
        intrinsics.validate()?;
        let n = intrinsics.pixel_count();
        let bad = |what: &str, len: usize| CorrespondError::BadView {
            reason: format!(
                "{what} has {len} entries for a {}x{} image",
                intrinsics.width, intrinsics.height
            ),
        };
        if depth_m.len() != n {
            return Err(bad("depth", depth_m.len()));
        }
        if rgb.len() != n {
            return Err(bad("colour", rgb.len()));
        }
        if let Some(l) = &labels
            && l.len() != n
        {
            return Err(bad("labels", l.len()));
        }
        if let Some(d) = depth_m.iter().find(|d| !d.is_finite() || **d < 0.0) {
            return Err(CorrespondError::BadView {
                reason: format!("depth {d} is negative or not finite"),
            });
        }
        Ok(Self {
            intrinsics,
            world_from_camera,
            depth_m,
            rgb,
            labels,
        })
    }

    /// Image width, pixels.
    pub fn width(&self) -> usize {
        self.intrinsics.width as usize
    }

    /// Image height, pixels.
    pub fn height(&self) -> usize {
        self.intrinsics.height as usize
    }

    /// Number of pixels with depth.
    pub fn depth_pixels(&self) -> usize {
        self.depth_m.iter().filter(|d| **d > 0.0).count()
    }

    /// The pixels of `mask` that have depth, ascending and without repeats.
    pub fn pixels_with_depth(&self, mask: &[u32]) -> Vec<u32> {
        let mut pixels: Vec<u32> = mask
            .iter()
            .copied()
            .filter(|&i| self.depth_m.get(i as usize).is_some_and(|d| *d > 0.0))
            .collect();
        pixels.sort_unstable();
        pixels.dedup();
        pixels
    }

    /// The camera-frame point of pixel `index`, or `None` without depth.
    pub fn point_in_camera(&self, index: usize) -> Option<Vec3> {
        let d = *self.depth_m.get(index)?;
        (d > 0.0).then(|| self.intrinsics.deproject_pixel(index, d))
    }

    /// The world-frame point of pixel `index`, or `None` without depth.
    pub fn point_in_world(&self, index: usize) -> Option<Vec3> {
        self.point_in_camera(index)
            .map(|p| self.world_from_camera * p)
    }

    /// The pixel index containing image point `(u, v)`, or `None` outside the image.
    pub fn pixel_at(&self, u: f32, v: f32) -> Option<usize> {
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        let (x, y) = (u as usize, v as usize);
        (x < self.width() && y < self.height()).then(|| y * self.width() + x)
    }

    /// Grey levels in [0, 1] (Rec. 601 luma), row-major.
    pub fn grey(&self) -> Vec<f32> {
        self.rgb
            .iter()
            .map(|[r, g, b]| {
                (0.299 * f32::from(*r) + 0.587 * f32::from(*g) + 0.114 * f32::from(*b)) / 255.0
            })
            .collect()
    }
}

/// All cameras at one capture, with the gripper's state.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    /// `world_from_gripper` at capture.
    pub world_from_gripper: Pose3,
    /// Gripper closed at capture.
    pub gripper_closed: bool,
    /// Capture time, nanoseconds.
    pub stamp_nanos: u64,
    /// One view per camera, in the same camera order in every frame.
    pub views: Vec<RgbdView>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> PinholeIntrinsics {
        PinholeIntrinsics::from_vertical_fov(4, 3, 1.0).unwrap()
    }

    #[test]
    fn mis_sized_or_non_finite_views_are_refused_with_what_was_wrong() {
        let err =
            RgbdView::new(k(), Pose3::IDENTITY, vec![1.0; 11], vec![[0; 3]; 12], None).unwrap_err();
        assert!(
            err.to_string().contains("depth has 11 entries for a 4x3"),
            "{err}"
        );
        let mut depth = vec![1.0; 12];
        depth[3] = f32::NAN;
        let err = RgbdView::new(k(), Pose3::IDENTITY, depth, vec![[0; 3]; 12], None).unwrap_err();
        assert!(err.to_string().contains("NaN"), "{err}");
    }

    #[test]
    fn pixels_deproject_through_the_camera_pose() {
        let mut depth = vec![0.0; 12];
        depth[5] = 2.0;
        let pose = Pose3::from_translation(Vec3::new(0.0, 0.0, 1.0));
        let view = RgbdView::new(k(), pose, depth, vec![[0; 3]; 12], None).unwrap();
        assert_eq!(view.depth_pixels(), 1);
        assert!(view.point_in_world(4).is_none());
        let p = view.point_in_world(5).unwrap();
        assert!((p.z - 3.0).abs() < 1e-6);
        assert_eq!(view.pixel_at(1.5, 1.2), Some(5));
        assert_eq!(view.pixel_at(4.0, 0.0), None);
    }
}
