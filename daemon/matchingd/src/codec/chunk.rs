//! `ActionChunk` (policy → planner): K actions relative to the gripper pose of the graph's
//! current frame, and the wire form of one action (also the seed of a `ChunkRequest`), with the
//! gripper convention: [`GRIPPER_CLOSED`] or [`GRIPPER_OPEN`] on the wire, closed when positive.

use matching_geometry::pose::{Pose3, pose_to_array};
use matching_ipc_schema::{Action as WireAction, ActionChunk, CHUNK_ACTIONS, MessageHeader};
use matching_policy::Action;

use super::{Rejection, check_count, check_header, decode_pose};

/// The wire value of a closed gripper.
pub const GRIPPER_CLOSED: f32 = 1.0;
/// The wire value of an open gripper.
pub const GRIPPER_OPEN: f32 = -1.0;

/// A policy's answer to one chunk request.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// The episode.
    pub episode_id: u64,
    /// The request answered.
    pub request_sequence: u64,
    /// `world_from_gripper` of the frame the actions are relative to.
    pub world_from_current: Pose3,
    /// The actions, `current_from_action` each (none: "no chunk yet", in lockstep).
    pub actions: Vec<Action>,
    /// Capture time of the scene behind the chunk, nanoseconds.
    pub capture_nanos: u64,
}

/// The wire form of `action`.
pub fn encode_action(action: &Action) -> WireAction {
    WireAction {
        current_from_action: pose_to_array(&action.current_from_action),
        gripper: if action.gripper_closed {
            GRIPPER_CLOSED
        } else {
            GRIPPER_OPEN
        },
    }
}

/// Whether wire gripper value `gripper` commands a closed gripper (positive: closed).
pub fn gripper_closed(gripper: f32) -> bool {
    gripper > 0.0
}

/// The action `wire` carries, refused when a value is not finite or its quaternion not unit.
pub fn decode_action(wire: &WireAction) -> Result<Action, Rejection> {
    if !wire.gripper.is_finite() {
        return Err(Rejection::NonFinite("gripper command"));
    }
    Ok(Action {
        current_from_action: decode_pose(&wire.current_from_action, "current_from_action")?,
        gripper_closed: gripper_closed(wire.gripper),
    })
}

/// The wire message of `chunk`, sequence number `sequence` (actions past [`CHUNK_ACTIONS`] are
/// cut).
pub fn encode(chunk: &Chunk, sequence: u64) -> ActionChunk {
    let mut wire = ActionChunk {
        header: MessageHeader::new(sequence, chunk.capture_nanos),
        episode_id: chunk.episode_id,
        request_sequence: chunk.request_sequence,
        world_from_current: pose_to_array(&chunk.world_from_current),
        count: chunk.actions.len().min(CHUNK_ACTIONS) as u32,
        ..ActionChunk::default()
    };
    for (slot, a) in wire.actions.iter_mut().zip(&chunk.actions) {
        *slot = encode_action(a);
    }
    wire
}

/// The chunk `wire` carries, checked against the receiver's clock `now_nanos` (see
/// [`check_header`]).
pub fn decode(wire: &ActionChunk, now_nanos: Option<u64>) -> Result<Chunk, Rejection> {
    check_header(&wire.header, now_nanos)?;
    let n = check_count(wire.count, CHUNK_ACTIONS, "count")?;
    Ok(Chunk {
        episode_id: wire.episode_id,
        request_sequence: wire.request_sequence,
        world_from_current: decode_pose(&wire.world_from_current, "world_from_current")?,
        actions: wire.actions[..n]
            .iter()
            .map(decode_action)
            .collect::<Result<_, _>>()?,
        capture_nanos: wire.header.capture_stamp_nanos,
    })
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{action, pose, same_pose};

    proptest! {
        #[test]
        fn a_chunk_round_trips(
            frame in pose(),
            actions in prop::collection::vec(action(), 0..=CHUNK_ACTIONS),
            episode in any::<u64>(),
            request in any::<u64>(),
            stamp in 0u64..1 << 62,
        ) {
            let sent = Chunk { episode_id: episode, request_sequence: request, world_from_current: frame, actions, capture_nanos: stamp };
            let back = decode(&encode(&sent, 3), Some(stamp)).unwrap();
            prop_assert_eq!(back.episode_id, episode);
            prop_assert_eq!(back.request_sequence, request);
            prop_assert_eq!(back.capture_nanos, stamp);
            prop_assert!(same_pose(&back.world_from_current, &frame));
            prop_assert_eq!(back.actions.len(), sent.actions.len());
            for (a, b) in back.actions.iter().zip(&sent.actions) {
                prop_assert!(same_pose(&a.current_from_action, &b.current_from_action));
                prop_assert_eq!(a.gripper_closed, b.gripper_closed);
            }
        }
    }

    #[test]
    fn each_rejection_reason() {
        let now = 9_000_000_000;
        let sent = Chunk {
            episode_id: 1,
            request_sequence: 2,
            world_from_current: Pose3::IDENTITY,
            actions: vec![
                Action {
                    current_from_action: Pose3::IDENTITY,
                    gripper_closed: true,
                };
                CHUNK_ACTIONS
            ],
            capture_nanos: now,
        };
        let good = encode(&sent, 1);
        assert_eq!(decode(&good, Some(now)), Ok(sent.clone()));
        let mut nan = good;
        nan.actions[3].current_from_action[2] = f32::NAN;
        assert_eq!(
            decode(&nan, Some(now)),
            Err(Rejection::NonFinite("current_from_action"))
        );
        let mut gripper = good;
        gripper.actions[0].gripper = f32::NAN;
        assert_eq!(
            decode(&gripper, Some(now)),
            Err(Rejection::NonFinite("gripper command"))
        );
        let mut frame = good;
        frame.world_from_current[6] = 0.0;
        assert_eq!(
            decode(&frame, Some(now)),
            Err(Rejection::NotNormalised("world_from_current"))
        );
        let mut many = good;
        many.count = CHUNK_ACTIONS as u32 + 1;
        assert!(matches!(
            decode(&many, Some(now)),
            Err(Rejection::OverCapacity { field: "count", .. })
        ));
        let mut version = good;
        version.header.schema_version = 7;
        assert_eq!(
            decode(&version, Some(now)),
            Err(Rejection::UnknownVersion(7))
        );
        let future = encode(
            &Chunk {
                capture_nanos: now + 10_000_000_000,
                ..sent
            },
            1,
        );
        assert!(matches!(
            decode(&future, Some(now)),
            Err(Rejection::FutureStamp { .. })
        ));
    }
}
