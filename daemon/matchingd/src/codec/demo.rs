//! Demo upload (client → matcher, request/response): one pushed demo frame, its scene as a
//! scene frame ([`super::scene_frame`]) with the demo's id, the frame's index and whether it is
//! the demo's last; and the matcher's acknowledgement of each frame.

use matching_client::{DemoFrame, scene_header};
use matching_ipc_schema::{CloudPoint, DEMO_LAST_FRAME, DemoAck, DemoFrameHeader, MessageHeader};

use super::{Rejection, check_header, scene_frame};

/// One frame of a demo upload.
#[derive(Debug, Clone)]
pub struct DemoFramePush {
    /// The demo, chosen by the client.
    pub demo_id: u64,
    /// The frame's index in the demo.
    pub frame_index: u32,
    /// Whether it is the demo's last frame.
    pub last: bool,
    /// The frame.
    pub frame: DemoFrame,
}

/// What the matcher answers to one pushed demo frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoAnswer {
    /// The acknowledgement's `status` code.
    pub status: u32,
    /// Whether the demo is now persisted (its last frame, stored and loaded).
    pub persisted: bool,
    /// Frames of the demo received so far.
    pub frames_received: u32,
}

/// The acknowledgement of the demo frame of `pushed`: `answer`, sent at `now_nanos`.
pub fn encode_ack(pushed: &DemoFrameHeader, answer: &DemoAnswer, now_nanos: u64) -> DemoAck {
    DemoAck {
        header: MessageHeader::new(pushed.header.sequence, now_nanos),
        demo_id: pushed.demo_id,
        frame_index: pushed.frame_index,
        frames_received: answer.frames_received,
        status: answer.status,
        persisted: u32::from(answer.persisted),
    }
}

/// The wire header of `push` (its points: `push.frame.points`), with the client's `header`.
pub fn encode(push: &DemoFramePush, header: MessageHeader) -> DemoFrameHeader {
    DemoFrameHeader {
        header,
        demo_id: push.demo_id,
        frame_index: push.frame_index,
        flags: if push.last { DEMO_LAST_FRAME } else { 0 },
        scene: scene_header(header, &push.frame),
    }
}

/// The demo frame of `header` and `points`: the header's schema version and flags known, its
/// scene a valid scene frame (a demo's stamps are its own clock's: not compared with ours).
pub fn decode(header: &DemoFrameHeader, points: &[CloudPoint]) -> Result<DemoFramePush, Rejection> {
    check_header(&header.header, None)?;
    if header.flags & !DEMO_LAST_FRAME != 0 {
        return Err(Rejection::UnknownCode {
            field: "flags",
            code: header.flags,
        });
    }
    let scene = scene_frame::decode(&header.scene, points, None)?;
    let h = scene.header();
    Ok(DemoFramePush {
        demo_id: header.demo_id,
        frame_index: header.frame_index,
        last: header.flags & DEMO_LAST_FRAME != 0,
        frame: DemoFrame {
            stamp_nanos: h.header.capture_stamp_nanos,
            world_from_gripper: h.world_from_gripper,
            gripper_closed: h.gripper_closed != 0,
            cameras: h.cameras[..h.camera_count as usize].to_vec(),
            points: points.to_vec(),
            anchor_points: h.anchor_points,
        },
    })
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::pose_to_array;
    use matching_ipc_schema::{CameraInfo, NO_ANCHOR, SCHEMA_VERSION};
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::pose;

    fn push(points: usize, anchors: u32, last: bool) -> DemoFramePush {
        DemoFramePush {
            demo_id: 42,
            frame_index: 3,
            last,
            frame: DemoFrame {
                stamp_nanos: 77,
                world_from_gripper: [0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
                gripper_closed: true,
                cameras: vec![CameraInfo {
                    width: 1,
                    height: points as u32 - anchors,
                    k: [100.0, 100.0, 0.5, 0.5],
                    world_from_camera: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    first_point: 0,
                }],
                points: (0..points)
                    .map(|i| CloudPoint {
                        position_in_world: [i as f32, 0.0, 0.0],
                        valid: 1,
                        anchor: if i + anchors as usize >= points {
                            i as u32
                        } else {
                            NO_ANCHOR
                        },
                        ..CloudPoint::default()
                    })
                    .collect(),
                anchor_points: anchors,
            },
        }
    }

    proptest! {
        #[test]
        fn a_demo_frame_round_trips(
            gripper in pose(),
            points in 1usize..20,
            anchors in 0u32..4,
            last in any::<bool>(),
            closed in any::<bool>(),
        ) {
            let mut sent = push(points + anchors as usize, anchors, last);
            sent.frame.world_from_gripper = pose_to_array(&gripper);
            sent.frame.gripper_closed = closed;
            let header = encode(&sent, MessageHeader::new(9, sent.frame.stamp_nanos));
            let back = decode(&header, &sent.frame.points).unwrap();
            prop_assert_eq!((back.demo_id, back.frame_index, back.last), (42, 3, last));
            prop_assert_eq!(back.frame.world_from_gripper, sent.frame.world_from_gripper);
            prop_assert_eq!(back.frame.gripper_closed, closed);
            prop_assert_eq!(back.frame.cameras, sent.frame.cameras);
            prop_assert_eq!(back.frame.points.len(), sent.frame.points.len());
            prop_assert_eq!(back.frame.anchor_points, anchors);
            prop_assert_eq!(back.frame.stamp_nanos, 77);
        }
    }

    #[test]
    fn the_ack_answers_its_frame() {
        let pushed = encode(&push(5, 1, true), MessageHeader::new(8, 77));
        let answer = DemoAnswer {
            status: 0,
            persisted: true,
            frames_received: 6,
        };
        let ack = encode_ack(&pushed, &answer, 90);
        assert_eq!(
            (ack.header.sequence, ack.header.capture_stamp_nanos),
            (8, 90)
        );
        assert_eq!(
            (ack.demo_id, ack.frame_index),
            (pushed.demo_id, pushed.frame_index)
        );
        assert_eq!((ack.status, ack.persisted, ack.frames_received), (0, 1, 6));
    }

    #[test]
    fn each_rejection_reason() {
        let sent = push(5, 1, true);
        let good = encode(&sent, MessageHeader::new(1, 77));
        let points = &sent.frame.points;
        assert!(decode(&good, points).is_ok());
        let mut version = good;
        version.header.schema_version = SCHEMA_VERSION + 1;
        assert_eq!(
            decode(&version, points).unwrap_err(),
            Rejection::UnknownVersion(SCHEMA_VERSION + 1)
        );
        let mut flags = good;
        flags.flags = 6;
        assert_eq!(
            decode(&flags, points).unwrap_err(),
            Rejection::UnknownCode {
                field: "flags",
                code: 6
            }
        );
        let mut nan = points.clone();
        nan[0].position_in_world[0] = f32::NAN;
        assert_eq!(
            decode(&good, &nan).unwrap_err(),
            Rejection::NonFinite("point")
        );
        let mut pose = good;
        pose.scene.world_from_gripper = [0.0; 7];
        assert_eq!(
            decode(&pose, points).unwrap_err(),
            Rejection::NotNormalised("world_from_gripper")
        );
        let mut anchors = good;
        anchors.scene.anchor_points = 6;
        assert!(matches!(
            decode(&anchors, points).unwrap_err(),
            Rejection::OverCapacity {
                field: "anchor_points",
                ..
            }
        ));
        // A demo recorded an hour ago, or stamped by another clock, is not from the future.
        let old = encode(&sent, MessageHeader::new(1, u64::MAX / 2));
        assert!(decode(&old, points).is_ok());
    }
}
