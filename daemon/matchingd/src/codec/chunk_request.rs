//! `ChunkRequest` (planner → policy): the planner asks for a chunk, seeded with the unexecuted
//! actions of its current chunk (overlap schedule) relative to the gripper pose when it asked.

use matching_geometry::pose::pose_to_array;
use matching_ipc_schema::{CHUNK_ACTIONS, ChunkRequest, MessageHeader};
use matching_planner::controller::Request;
use matching_policy::Action;

use super::{
    Rejection, check_count, check_header,
    chunk::{decode_action, encode_action},
    decode_pose,
};

/// A chunk request as the policy reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRequest {
    /// The episode it belongs to.
    pub episode_id: u64,
    /// When the planner asked, nanoseconds (its clock).
    pub stamp_nanos: u64,
    /// The request: its number, the frame of the seed and the seed.
    pub request: Request,
}

/// The wire message of `request` in episode `episode_id`, sent at `now_nanos` (seed actions
/// past [`CHUNK_ACTIONS`] are cut).
pub fn encode(request: &Request, episode_id: u64, now_nanos: u64) -> ChunkRequest {
    let mut wire = ChunkRequest {
        header: MessageHeader::new(request.sequence, now_nanos),
        episode_id,
        world_from_current: pose_to_array(&request.world_from_current),
        seed_count: request.seed.len().min(CHUNK_ACTIONS) as u32,
        ..ChunkRequest::default()
    };
    for (slot, (pose, closed)) in wire.seed.iter_mut().zip(&request.seed) {
        *slot = encode_action(&Action {
            current_from_action: *pose,
            gripper_closed: *closed,
        });
    }
    wire
}

/// The request `wire` carries, checked against the receiver's clock `now_nanos` (see
/// [`check_header`]).
pub fn decode(wire: &ChunkRequest, now_nanos: Option<u64>) -> Result<EpisodeRequest, Rejection> {
    check_header(&wire.header, now_nanos)?;
    let n = check_count(wire.seed_count, CHUNK_ACTIONS, "seed_count")?;
    Ok(EpisodeRequest {
        episode_id: wire.episode_id,
        stamp_nanos: wire.header.capture_stamp_nanos,
        request: Request {
            sequence: wire.header.sequence,
            world_from_current: decode_pose(&wire.world_from_current, "world_from_current")?,
            seed: wire.seed[..n]
                .iter()
                .map(|a| decode_action(a).map(|a| (a.current_from_action, a.gripper_closed)))
                .collect::<Result<_, _>>()?,
        },
    })
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::Pose3;
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{action, pose, same_pose};

    proptest! {
        #[test]
        fn a_request_round_trips(
            frame in pose(),
            seed in prop::collection::vec(action(), 0..=CHUNK_ACTIONS),
            episode in any::<u64>(),
            sequence in any::<u64>(),
            stamp in 0u64..1 << 62,
        ) {
            let sent = Request {
                sequence,
                world_from_current: frame,
                seed: seed.iter().map(|a| (a.current_from_action, a.gripper_closed)).collect(),
            };
            let back = decode(&encode(&sent, episode, stamp), Some(stamp)).unwrap();
            prop_assert_eq!(back.episode_id, episode);
            prop_assert_eq!(back.stamp_nanos, stamp);
            prop_assert_eq!(back.request.sequence, sequence);
            prop_assert!(same_pose(&back.request.world_from_current, &frame));
            prop_assert_eq!(back.request.seed.len(), sent.seed.len());
            for (a, b) in back.request.seed.iter().zip(&sent.seed) {
                prop_assert!(same_pose(&a.0, &b.0));
                prop_assert_eq!(a.1, b.1);
            }
        }
    }

    #[test]
    fn each_rejection_reason() {
        let now = 9_000_000_000;
        let sent = Request {
            sequence: 4,
            world_from_current: Pose3::IDENTITY,
            seed: vec![(Pose3::IDENTITY, true); CHUNK_ACTIONS],
        };
        let good = encode(&sent, 2, now);
        assert_eq!(
            decode(&good, Some(now)).map(|r| r.request),
            Ok(sent.clone())
        );
        let mut nan = good;
        nan.seed[5].current_from_action[0] = f32::INFINITY;
        assert_eq!(
            decode(&nan, Some(now)),
            Err(Rejection::NonFinite("current_from_action"))
        );
        let mut frame = good;
        frame.world_from_current[3] = 0.5;
        assert_eq!(
            decode(&frame, Some(now)),
            Err(Rejection::NotNormalised("world_from_current"))
        );
        let mut many = good;
        many.seed_count = u32::MAX;
        assert!(matches!(
            decode(&many, Some(now)),
            Err(Rejection::OverCapacity {
                field: "seed_count",
                ..
            })
        ));
        let mut version = good;
        version.header.schema_version = 0;
        assert_eq!(
            decode(&version, Some(now)),
            Err(Rejection::UnknownVersion(0))
        );
        let future = encode(&sent, 2, now + 1_000_000_000);
        assert!(matches!(
            decode(&future, Some(now)),
            Err(Rejection::FutureStamp { .. })
        ));
    }
}
