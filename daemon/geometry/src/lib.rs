//! Geometry shared by every stage of matchingd: poses, cameras, gripper keypoints, pose
//! interpolation and demo keyframe selection.
//!
//! Frames are named in the code as `a_from_b` (a pose that maps points in frame `b` into frame `a`);
//! units are metres and radians.
//!
//! ```
//! use matching_geometry::{gripper::gripper_keypoints_in, pose::{top_down_gripper, Vec3}};
//! let world_from_gripper = top_down_gripper(Vec3::new(0.5, 0.0, 0.2), 0.0);
//! let keypoints = gripper_keypoints_in(&world_from_gripper);
//! assert!((keypoints[0] - Vec3::new(0.5, 0.0, 0.2)).length() < 1e-6);
//! ```

pub mod camera;
pub mod error;
pub mod fit;
pub mod gripper;
pub mod interpolate;
pub mod keyframes;
pub mod pose;

pub use error::GeometryError;
