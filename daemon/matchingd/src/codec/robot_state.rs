//! `RobotState` (robot driver or sim → planner): the arm's measured gripper pose, gripper and
//! joints, as [`RobotObservation`].

use matching_geometry::pose::pose_to_array;
use matching_ipc_schema::{MAX_JOINTS, MessageHeader, RobotState};
use matching_planner::controller::RobotObservation;

use super::{Rejection, check_header, decode_joints, decode_pose};

/// The wire message of `state`, sequence number `sequence` (joints past [`MAX_JOINTS`] are
/// cut).
pub fn encode(state: &RobotObservation, sequence: u64) -> RobotState {
    let mut wire = RobotState {
        header: MessageHeader::new(sequence, state.stamp_nanos),
        world_from_gripper: pose_to_array(&state.world_from_gripper),
        gripper_closed: u32::from(state.gripper_closed),
        joint_count: state.joints.len().min(MAX_JOINTS) as u32,
        ..RobotState::default()
    };
    for (slot, q) in wire.joints.iter_mut().zip(&state.joints) {
        *slot = *q as f32;
    }
    wire
}

/// The observation `wire` carries, checked against the receiver's clock `now_nanos` (see
/// [`check_header`]).
pub fn decode(wire: &RobotState, now_nanos: Option<u64>) -> Result<RobotObservation, Rejection> {
    check_header(&wire.header, now_nanos)?;
    let joints = decode_joints(
        wire.joint_count,
        &wire.joints,
        "joint_count",
        "joint position",
    )?;
    Ok(RobotObservation {
        world_from_gripper: decode_pose(&wire.world_from_gripper, "world_from_gripper")?,
        gripper_closed: wire.gripper_closed != 0,
        joints,
        stamp_nanos: wire.header.capture_stamp_nanos,
    })
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{pose, same_pose};

    fn state(stamp_nanos: u64) -> RobotObservation {
        RobotObservation {
            world_from_gripper: matching_geometry::pose::Pose3::IDENTITY,
            gripper_closed: true,
            joints: vec![0.1, -0.2],
            stamp_nanos,
        }
    }

    proptest! {
        #[test]
        fn a_state_round_trips(
            p in pose(),
            closed in any::<bool>(),
            joints in prop::collection::vec(-3.0f64..3.0, 0..=MAX_JOINTS),
            stamp in 0u64..1 << 62,
        ) {
            let sent = RobotObservation { world_from_gripper: p, gripper_closed: closed, joints, stamp_nanos: stamp };
            let back = decode(&encode(&sent, 7), Some(stamp)).unwrap();
            prop_assert!(same_pose(&back.world_from_gripper, &p));
            prop_assert_eq!(back.gripper_closed, closed);
            prop_assert_eq!(back.stamp_nanos, stamp);
            prop_assert_eq!(back.joints.len(), sent.joints.len());
            for (a, b) in back.joints.iter().zip(&sent.joints) {
                prop_assert!((a - b).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn each_rejection_reason() {
        let now = 5_000_000_000;
        let good = encode(&state(now), 1);
        assert!(decode(&good, Some(now)).is_ok());
        let mut nan_pose = good;
        nan_pose.world_from_gripper[0] = f32::NAN;
        assert_eq!(
            decode(&nan_pose, Some(now)),
            Err(Rejection::NonFinite("world_from_gripper"))
        );
        let mut nan_joint = good;
        nan_joint.joints[1] = f32::INFINITY;
        assert_eq!(
            decode(&nan_joint, Some(now)),
            Err(Rejection::NonFinite("joint position"))
        );
        let mut many = good;
        many.joint_count = MAX_JOINTS as u32 + 1;
        assert!(matches!(
            decode(&many, Some(now)),
            Err(Rejection::OverCapacity {
                field: "joint_count",
                ..
            })
        ));
        let future = encode(&state(now + 3_600_000_000_000), 1);
        assert!(matches!(
            decode(&future, Some(now)),
            Err(Rejection::FutureStamp { .. })
        ));
        let mut version = good;
        version.header.schema_version = 0;
        assert_eq!(
            decode(&version, Some(now)),
            Err(Rejection::UnknownVersion(0))
        );
    }
}
