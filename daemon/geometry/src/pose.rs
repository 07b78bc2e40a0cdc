//! Rigid transforms (SE(3)) and the wire layout of a pose.

pub use glamx::{Pose3, Quat, Vec3};

/// A pose as seven floats `[x, y, z, qx, qy, qz, qw]` (metres, unit quaternion): the layout used on
/// the wire and in recorded files.
pub type PoseArray = [f32; 7];

/// `pose` with its rotation re-normalised: products of poses drift off unit quaternions, and a
/// pose's inverse assumes a unit one.
pub fn normalized(pose: Pose3) -> Pose3 {
    Pose3::from_parts(pose.translation, pose.rotation.normalize())
}

/// Converts a pose to the 7-float layout.
pub fn pose_to_array(pose: &Pose3) -> PoseArray {
    let t = pose.translation;
    let q = pose.rotation;
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

/// Converts the 7-float layout to a pose; the quaternion is re-normalised.
pub fn pose_from_array(a: &PoseArray) -> Pose3 {
    Pose3::from_parts(
        Vec3::new(a[0], a[1], a[2]),
        Quat::from_xyzw(a[3], a[4], a[5], a[6]).normalize(),
    )
}

/// A pose at `translation` rotated by `yaw_rad` about the world z axis.
pub fn yaw_pose(translation: Vec3, yaw_rad: f32) -> Pose3 {
    Pose3::from_parts(translation, Quat::from_rotation_z(yaw_rad))
}

/// The rotation of a gripper pointing straight down (its approach axis z along world −z), turned by
/// `yaw_rad` about the world z axis.
pub fn top_down_rotation(yaw_rad: f32) -> Quat {
    Quat::from_rotation_z(yaw_rad) * Quat::from_rotation_x(std::f32::consts::PI)
}

/// A top-down gripper pose at `tcp_in_world` (the tool centre point between the fingertips).
pub fn top_down_gripper(tcp_in_world: Vec3, yaw_rad: f32) -> Pose3 {
    Pose3::from_parts(tcp_in_world, top_down_rotation(yaw_rad))
}

/// The angle in radians of the rotation that takes `a` to `b`, in `[0, π]`.
pub fn rotation_angle_between(a: Quat, b: Quat) -> f32 {
    // 2·atan2(|v|, |w|) of the relative rotation: exact near 0, where 2·acos(|a·b|) loses
    // about 1e-3 rad to f32 rounding.
    let r = a.inverse() * b;
    2.0 * r.xyz().length().atan2(r.w.abs())
}

/// The signed rotation angle of `q` about the unit axis `axis` (swing–twist decomposition), in
/// `(−π, π]`.
pub fn twist_angle_about(q: Quat, axis: Vec3) -> f32 {
    let v = Vec3::new(q.x, q.y, q.z);
    let proj = axis * v.dot(axis);
    let twist = Quat::from_xyzw(proj.x, proj.y, proj.z, q.w);
    if twist.length_squared() < 1e-12 {
        return 0.0;
    }
    let twist = twist.normalize();
    let angle = 2.0 * twist.w.clamp(-1.0, 1.0).acos();
    let signed = if Vec3::new(twist.x, twist.y, twist.z).dot(axis) < 0.0 {
        -angle
    } else {
        angle
    };
    wrap_angle(signed)
}

/// Wraps an angle in radians into `(−π, π]`.
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = 2.0 * std::f32::consts::PI;
    let mut r = a % two_pi;
    if r <= -std::f32::consts::PI {
        r += two_pi;
    } else if r > std::f32::consts::PI {
        r -= two_pi;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn array_round_trip(x in -2.0f32..2.0, y in -2.0f32..2.0, z in -2.0f32..2.0,
                            ax in -1.0f32..1.0, ay in -1.0f32..1.0, az in 0.1f32..1.0, angle in -3.0f32..3.0) {
            let pose = Pose3::from_parts(Vec3::new(x, y, z), Quat::from_axis_angle(Vec3::new(ax, ay, az).normalize(), angle));
            let back = pose_from_array(&pose_to_array(&pose));
            prop_assert!((back.translation - pose.translation).length() < 1e-6);
            prop_assert!(rotation_angle_between(back.rotation, pose.rotation) < 1e-3);
        }

        #[test]
        fn twist_recovers_rotation_about_axis(angle in -3.1f32..3.1, swing in -0.5f32..0.5) {
            let q = Quat::from_rotation_z(angle);
            prop_assert!((twist_angle_about(q, Vec3::Z) - angle).abs() < 1e-3);
            let swung = Quat::from_rotation_x(swing) * Quat::from_rotation_z(angle);
            // A swing about a perpendicular axis leaves the twist near the original angle.
            prop_assert!(wrap_angle(twist_angle_about(swung, Vec3::Z) - angle).abs() < 0.2);
        }
    }

    #[test]
    fn top_down_points_approach_axis_down() {
        let pose = top_down_gripper(Vec3::new(0.1, 0.2, 0.3), 0.7);
        let approach = pose.rotation * Vec3::Z;
        assert!((approach - Vec3::new(0.0, 0.0, -1.0)).length() < 1e-6);
    }
}
