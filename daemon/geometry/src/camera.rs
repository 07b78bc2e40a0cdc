//! Pinhole cameras in the OpenCV convention: x right, y down, z forward (the optical axis).

use crate::{
    GeometryError,
    pose::{Pose3, Quat, Vec3},
};

/// Pinhole intrinsics of an image of `width` × `height` pixels; focal lengths and principal point
/// in pixels. Pixel `(u, v)` is the column and row of the pixel's centre at `u + 0.5, v + 0.5`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeIntrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, in pixels.
    pub fx: f32,
    /// Focal length along y, in pixels.
    pub fy: f32,
    /// Principal point x, in pixels.
    pub cx: f32,
    /// Principal point y, in pixels.
    pub cy: f32,
}

impl PinholeIntrinsics {
    /// Square-pixel intrinsics with the principal point at the image centre and the given vertical
    /// field of view.
    pub fn from_vertical_fov(
        width: u32,
        height: u32,
        fov_y_rad: f32,
    ) -> Result<Self, GeometryError> {
        if !(fov_y_rad > 0.0 && fov_y_rad < std::f32::consts::PI) {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "vertical field of view {fov_y_rad} rad is not in (0, π)"
            )));
        }
        let f = 0.5 * height as f32 / (0.5 * fov_y_rad).tan();
        let k = Self {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        };
        k.validate()?;
        Ok(k)
    }

    /// Intrinsics from `k = [fx, fy, cx, cy]` (the wire and dataset layout).
    pub fn from_k(width: u32, height: u32, k: [f32; 4]) -> Self {
        Self {
            width,
            height,
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
        }
    }

    /// Checks that the image is non-empty and the focal lengths positive and finite.
    pub fn validate(&self) -> Result<(), GeometryError> {
        if self.width == 0 || self.height == 0 {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "image size {}x{} is empty",
                self.width, self.height
            )));
        }
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "focal lengths fx={} fy={} must be positive and finite (cx={}, cy={})",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        Ok(())
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The ray through image point `(u, v)` in the camera frame, scaled so that its z is 1: a point
    /// at depth `d` along it is `d * ray`.
    pub fn ray_in_camera(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// The camera-frame point at image point `(u, v)` and depth `depth_m` (its z).
    pub fn deproject(&self, u: f32, v: f32, depth_m: f32) -> Vec3 {
        self.ray_in_camera(u, v) * depth_m
    }

    /// The camera-frame point seen at the centre of pixel `index` (row-major) at depth `depth_m`.
    pub fn deproject_pixel(&self, index: usize, depth_m: f32) -> Vec3 {
        let (u, v) = self.pixel_centre(index);
        self.deproject(u, v, depth_m)
    }

    /// The image point of the centre of pixel `index` (row-major).
    pub fn pixel_centre(&self, index: usize) -> (f32, f32) {
        let w = self.width as usize;
        ((index % w) as f32 + 0.5, (index / w) as f32 + 0.5)
    }

    /// The image point of a camera-frame point, or `None` behind the camera.
    pub fn project(&self, p_in_camera: Vec3) -> Option<(f32, f32)> {
        if p_in_camera.z <= 1e-6 {
            return None;
        }
        Some((
            self.fx * p_in_camera.x / p_in_camera.z + self.cx,
            self.fy * p_in_camera.y / p_in_camera.z + self.cy,
        ))
    }
}

/// The `world_from_camera` pose of a camera at `eye` looking at `target`, with image "up" as close as
/// possible to `up` (OpenCV axes: z forward, y down).
pub fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Result<Pose3, GeometryError> {
    let z = (target - eye).normalize_or_zero();
    let x = (-up).cross(z).normalize_or_zero();
    if z == Vec3::ZERO || x == Vec3::ZERO {
        return Err(GeometryError::InvalidIntrinsics(format!(
            "look_at: eye {eye} and target {target} coincide or the view is parallel to up {up}"
        )));
    }
    let y = z.cross(x);
    let rotation = Quat::from_mat3(&glamx::Mat3::from_cols(x, y, z));
    Ok(Pose3::from_parts(eye, rotation))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn project_inverts_deproject(u in 0.0f32..160.0, v in 0.0f32..120.0, d in 0.1f32..3.0) {
            let k = PinholeIntrinsics::from_vertical_fov(160, 120, 1.0).unwrap();
            let (pu, pv) = k.project(k.deproject(u, v, d)).unwrap();
            prop_assert!((pu - u).abs() < 1e-3 && (pv - v).abs() < 1e-3);
        }
    }

    #[test]
    fn look_at_points_optical_axis_at_target() {
        let eye = Vec3::new(1.0, 0.5, 0.8);
        let target = Vec3::new(0.4, 0.0, 0.0);
        let world_from_camera = look_at(eye, target, Vec3::Z).unwrap();
        let forward = world_from_camera.rotation * Vec3::Z;
        assert!((forward - (target - eye).normalize()).length() < 1e-5);
        // Image down (camera +y) points downward in the world.
        assert!((world_from_camera.rotation * Vec3::Y).z < 0.0);
    }

    #[test]
    fn bad_intrinsics_are_named() {
        let err = PinholeIntrinsics::from_vertical_fov(0, 120, 1.0).unwrap_err();
        assert!(err.to_string().contains("0x120"));
        assert!(PinholeIntrinsics::from_vertical_fov(10, 10, 4.0).is_err());
    }
}
