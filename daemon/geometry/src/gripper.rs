//! The parallel gripper's keypoints: six fixed points in the gripper frame that stand for the gripper
//! in every frame of the policy (METHOD.md, "gripper nodes per frame").
//!
//! The gripper frame has its origin at the tool centre point between the fingertips, z along the
//! approach direction (out of the fingers) and y along the finger opening.

use crate::pose::{Pose3, Vec3};

/// Number of gripper keypoints.
pub const GRIPPER_KEYPOINT_COUNT: usize = 6;

/// The gripper keypoints in the gripper frame, in metres (Instant Policy's values).
pub const GRIPPER_KEYPOINTS_IN_GRIPPER: [Vec3; GRIPPER_KEYPOINT_COUNT] = [
    Vec3::new(0.0, 0.0, 0.0),
    Vec3::new(0.0, 0.0, -0.12),
    Vec3::new(0.0, 0.12, 0.0),
    Vec3::new(0.0, -0.12, 0.0),
    Vec3::new(0.0, 0.12, 0.12),
    Vec3::new(0.0, -0.12, 0.12),
];

/// The gripper keypoints expressed in the frame `frame_from_gripper` maps into.
pub fn gripper_keypoints_in(frame_from_gripper: &Pose3) -> [Vec3; GRIPPER_KEYPOINT_COUNT] {
    GRIPPER_KEYPOINTS_IN_GRIPPER.map(|p| *frame_from_gripper * p)
}
