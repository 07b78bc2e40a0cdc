//! `ArmCommand` (planner → robot driver or sim): the gripper pose and gripper to hold, the IK
//! joint targets, why the arm holds, and the deadline after which it must not be executed, as
//! [`Command`] of an episode. The wire stamp is the capture time of the scene behind the chunk
//! being executed (the tick's own time before the first chunk).

use matching_geometry::pose::pose_to_array;
use matching_ipc_schema::{ArmCommand, MAX_JOINTS, MessageHeader, hold};
use matching_planner::controller::{Command, Hold};

use super::{Rejection, check_header, decode_joints, decode_pose};

/// The wire code of a hold reason.
pub fn hold_code(h: Hold) -> u32 {
    match h {
        Hold::Moving => hold::MOVING,
        Hold::NoChunk => hold::NO_CHUNK,
        Hold::StaleState => hold::STALE_STATE,
        Hold::Unreachable => hold::UNREACHABLE,
        Hold::UpstreamDown => hold::UPSTREAM_DOWN,
    }
}

/// The hold reason of a wire code.
pub fn hold_of(code: u32) -> Option<Hold> {
    Hold::ALL.into_iter().find(|h| hold_code(*h) == code)
}

/// The wire message of `command` in episode `episode_id`, sequence `sequence`, sent at
/// `now_nanos` (joint targets past [`MAX_JOINTS`] are cut).
pub fn encode(command: &Command, episode_id: u64, sequence: u64, now_nanos: u64) -> ArmCommand {
    let stamp = if command.capture_nanos > 0 {
        command.capture_nanos
    } else {
        now_nanos
    };
    let mut wire = ArmCommand {
        header: MessageHeader::new(sequence, stamp),
        episode_id,
        world_from_gripper: pose_to_array(&command.world_from_gripper),
        gripper_close: u32::from(command.gripper_closed),
        hold: hold_code(command.hold),
        deadline_nanos: command.deadline_nanos,
        joint_count: command.joints.len().min(MAX_JOINTS) as u32,
        ..ArmCommand::default()
    };
    for (slot, q) in wire.joint_targets.iter_mut().zip(&command.joints) {
        *slot = *q as f32;
    }
    wire
}

/// The episode and command `wire` carries, checked against the receiver's clock `now_nanos`
/// ([`check_header`]): a finite pose with a unit quaternion, finite joint targets within
/// [`MAX_JOINTS`], known gripper and hold codes. Its deadline is the receiver's to judge.
pub fn decode(wire: &ArmCommand, now_nanos: Option<u64>) -> Result<(u64, Command), Rejection> {
    check_header(&wire.header, now_nanos)?;
    let joints = decode_joints(
        wire.joint_count,
        &wire.joint_targets,
        "joint_count",
        "joint target",
    )?;
    if wire.gripper_close > 1 {
        return Err(Rejection::UnknownCode {
            field: "gripper_close",
            code: wire.gripper_close,
        });
    }
    let hold = hold_of(wire.hold).ok_or(Rejection::UnknownCode {
        field: "hold",
        code: wire.hold,
    })?;
    Ok((
        wire.episode_id,
        Command {
            world_from_gripper: decode_pose(&wire.world_from_gripper, "world_from_gripper")?,
            gripper_closed: wire.gripper_close == 1,
            joints,
            hold,
            deadline_nanos: wire.deadline_nanos,
            capture_nanos: wire.header.capture_stamp_nanos,
        },
    ))
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::Pose3;
    use matching_ipc_schema::SCHEMA_VERSION;
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{pose, same_pose};

    fn hold_strategy() -> impl Strategy<Value = Hold> {
        prop::sample::select(Hold::ALL.to_vec())
    }

    proptest! {
        #[test]
        fn a_command_round_trips(
            p in pose(),
            closed in any::<bool>(),
            joints in prop::collection::vec(-3.0f64..3.0, 0..=MAX_JOINTS),
            hold in hold_strategy(),
            capture in 1u64..1 << 62,
            deadline in any::<u64>(),
        ) {
            let sent = Command {
                world_from_gripper: p,
                gripper_closed: closed,
                joints,
                hold,
                deadline_nanos: deadline,
                capture_nanos: capture,
            };
            let (episode, back) = decode(&encode(&sent, 3, 9, capture), Some(capture)).unwrap();
            prop_assert_eq!(episode, 3);
            prop_assert!(same_pose(&back.world_from_gripper, &p));
            prop_assert_eq!((back.gripper_closed, back.hold), (closed, hold));
            prop_assert_eq!((back.deadline_nanos, back.capture_nanos), (deadline, capture));
            prop_assert_eq!(back.joints.len(), sent.joints.len());
            for (a, b) in back.joints.iter().zip(&sent.joints) {
                prop_assert!((a - b).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn each_rejection_reason() {
        let now = 2_000;
        let command = Command {
            world_from_gripper: Pose3::IDENTITY,
            gripper_closed: false,
            joints: vec![0.5; 6],
            hold: Hold::NoChunk,
            deadline_nanos: now + 10,
            capture_nanos: 0,
        };
        let good = encode(&command, 1, 1, now);
        assert_eq!(
            good.header.capture_stamp_nanos, now,
            "no chunk yet: the tick's time"
        );
        assert!(decode(&good, Some(now)).is_ok());
        let mut nan = good;
        nan.world_from_gripper[2] = f32::NAN;
        assert_eq!(
            decode(&nan, Some(now)),
            Err(Rejection::NonFinite("world_from_gripper"))
        );
        let mut quaternion = good;
        quaternion.world_from_gripper[6] = 3.0;
        assert_eq!(
            decode(&quaternion, Some(now)),
            Err(Rejection::NotNormalised("world_from_gripper"))
        );
        let mut joint = good;
        joint.joint_targets[5] = f32::NEG_INFINITY;
        assert_eq!(
            decode(&joint, Some(now)),
            Err(Rejection::NonFinite("joint target"))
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
        let mut hold = good;
        hold.hold = 17;
        assert_eq!(
            decode(&hold, Some(now)),
            Err(Rejection::UnknownCode {
                field: "hold",
                code: 17
            })
        );
        let mut gripper = good;
        gripper.gripper_close = 2;
        assert!(matches!(
            decode(&gripper, Some(now)),
            Err(Rejection::UnknownCode {
                field: "gripper_close",
                ..
            })
        ));
        let mut version = good;
        version.header.schema_version = SCHEMA_VERSION + 1;
        assert_eq!(
            decode(&version, Some(now)),
            Err(Rejection::UnknownVersion(SCHEMA_VERSION + 1))
        );
        let future = encode(&command, 1, 1, now + 3_600_000_000_000);
        assert!(matches!(
            decode(&future, Some(now)),
            Err(Rejection::FutureStamp { .. })
        ));
    }
}
