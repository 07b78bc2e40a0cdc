//! `SceneFrame` (camera source → matcher; also the scene of each pushed demo frame): the
//! organized clouds of up to `MAX_CAMERAS` cameras, camera after camera, then the visible
//! ground-truth anchor points (simulator only), all in the world frame. Decoded, it is a
//! [`SceneFrame`] the matcher session reads as observations or as RGB-D views.

use matching_correspond::{
    CorrespondError, Identity, ObservedFrame, ObservedPoint,
    rgbd::{RgbdFrame, RgbdView},
    session::SceneSource,
};
use matching_geometry::{
    camera::PinholeIntrinsics,
    pose::{Pose3, Vec3, pose_to_array},
};
use matching_ipc_schema::{
    CameraInfo, CloudPoint, MAX_CAMERAS, MAX_SCENE_POINTS, MessageHeader, NO_ANCHOR,
    SceneFrameHeader,
};
use matching_sim::render::OBJECT_ID_OFFSET;

use super::{Rejection, check_count, check_header, decode_pose};

/// The header of a frame of `cameras` (each one's `first_point` indexing the frame's points),
/// taken with the gripper at `world_from_gripper`, with `anchor_points` anchor points after the
/// cameras' points (cameras past `MAX_CAMERAS` are cut).
pub fn encode_header(
    header: MessageHeader,
    cameras: &[CameraInfo],
    world_from_gripper: &Pose3,
    gripper_closed: bool,
    anchor_points: usize,
) -> SceneFrameHeader {
    SceneFrameHeader::new(
        header,
        cameras,
        pose_to_array(world_from_gripper),
        gripper_closed,
        anchor_points as u32,
    )
}

/// A checked scene frame: its header and points as they lie in the sample.
#[derive(Debug, Clone, Copy)]
pub struct SceneFrame<'a> {
    header: &'a SceneFrameHeader,
    points: &'a [CloudPoint],
    world_from_gripper: Pose3,
    /// The first `camera_count` cameras' poses, world frame.
    world_from_cameras: [Pose3; MAX_CAMERAS],
}

/// Checks a scene frame against the receiver's clock `now_nanos` ([`check_header`]): every
/// camera's pose and intrinsics finite (poses with unit quaternions) and its points within the
/// frame's organized points, the anchors within the frame, every valid point finite, the
/// gripper state and point validity flags 0 or 1.
pub fn decode<'a>(
    header: &'a SceneFrameHeader,
    points: &'a [CloudPoint],
    now_nanos: Option<u64>,
) -> Result<SceneFrame<'a>, Rejection> {
    check_header(&header.header, now_nanos)?;
    if points.len() > MAX_SCENE_POINTS {
        return Err(Rejection::OverCapacity {
            field: "points",
            count: points.len() as u32,
            capacity: MAX_SCENE_POINTS,
        });
    }
    let cameras = check_count(header.camera_count, MAX_CAMERAS, "camera_count")?;
    let anchors = check_count(header.anchor_points, points.len(), "anchor_points")?;
    let organized = points.len() - anchors;
    if header.gripper_closed > 1 {
        return Err(Rejection::UnknownCode {
            field: "gripper_closed",
            code: header.gripper_closed,
        });
    }
    let world_from_gripper = decode_pose(&header.world_from_gripper, "world_from_gripper")?;
    let mut world_from_cameras = [Pose3::IDENTITY; MAX_CAMERAS];
    for (camera, world_from_camera) in header.cameras[..cameras]
        .iter()
        .zip(&mut world_from_cameras)
    {
        *world_from_camera = decode_pose(&camera.world_from_camera, "world_from_camera")?;
        if camera.k.iter().any(|v| !v.is_finite()) {
            return Err(Rejection::NonFinite("camera intrinsics"));
        }
        let end = camera.first_point as usize + camera.width as usize * camera.height as usize;
        if end > organized {
            return Err(Rejection::CountMismatch {
                field: "camera points",
                count: end,
                expected: organized,
            });
        }
    }
    for p in points {
        if p.valid > 1 {
            return Err(Rejection::UnknownCode {
                field: "valid",
                code: u32::from(p.valid),
            });
        }
        if p.valid == 1 && !p.position_in_world.iter().all(|v| v.is_finite()) {
            return Err(Rejection::NonFinite("point"));
        }
    }
    Ok(SceneFrame {
        header,
        points,
        world_from_gripper,
        world_from_cameras,
    })
}

impl<'a> SceneFrame<'a> {
    /// Its header.
    pub fn header(&self) -> &'a SceneFrameHeader {
        self.header
    }

    /// The gripper's pose at capture, world frame.
    pub fn world_from_gripper(&self) -> Pose3 {
        self.world_from_gripper
    }

    fn organized(&self) -> &'a [CloudPoint] {
        &self.points[..self.points.len() - self.header.anchor_points as usize]
    }

    fn anchors(&self) -> &'a [CloudPoint] {
        &self.points[self.points.len() - self.header.anchor_points as usize..]
    }

    /// The observation: every valid object point (without identity), then every visible
    /// anchor point with its identity (object, anchor).
    pub fn observe(&self) -> ObservedFrame {
        let organized = self.organized();
        let mut observed = Vec::with_capacity(organized.len() / 8 + self.anchors().len());
        observed.extend(
            organized
                .iter()
                .filter(|p| p.valid == 1 && p.object_id >= OBJECT_ID_OFFSET)
                .map(|p| ObservedPoint {
                    p_in_world: p.position_in_world.into(),
                    identity: None,
                }),
        );
        observed.extend(
            self.anchors()
                .iter()
                .filter(|p| p.valid == 1 && p.anchor != NO_ANCHOR)
                .map(|p| ObservedPoint {
                    p_in_world: p.position_in_world.into(),
                    identity: Some(Identity {
                        object: p.object_id,
                        anchor: p.anchor,
                    }),
                }),
        );
        ObservedFrame {
            world_from_gripper: self.world_from_gripper,
            gripper_closed: self.header.gripper_closed != 0,
            stamp_nanos: self.header.header.capture_stamp_nanos,
            points: observed,
        }
    }

    /// The RGB-D views: depth along each camera's optical axis, colour, and the source's object
    /// labels when it has any (a source without segmentation leaves `object_id` 0 on every
    /// valid point). A camera model the RGB-D library refuses (an empty image, a focal length
    /// that is not positive) is its error.
    pub fn rgbd_frame(&self) -> Result<RgbdFrame, CorrespondError> {
        let organized = self.organized();
        let views = self.header.cameras[..self.header.camera_count as usize]
            .iter()
            .zip(&self.world_from_cameras)
            .map(|(info, world_from_camera)| {
                let first = info.first_point as usize;
                let camera_points =
                    &organized[first..first + info.width as usize * info.height as usize];
                let world_from_camera = *world_from_camera;
                let camera_from_world = world_from_camera.inverse();
                let depth_m = camera_points
                    .iter()
                    .map(|p| {
                        if p.valid == 1 {
                            (camera_from_world * Vec3::from(p.position_in_world))
                                .z
                                .max(0.0)
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let labelled = camera_points
                    .iter()
                    .any(|p| p.valid == 1 && p.object_id != 0);
                RgbdView::new(
                    PinholeIntrinsics::from_k(info.width, info.height, info.k),
                    world_from_camera,
                    depth_m,
                    camera_points.iter().map(|p| p.rgb).collect(),
                    labelled.then(|| camera_points.iter().map(|p| p.object_id).collect()),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(RgbdFrame {
            world_from_gripper: self.world_from_gripper,
            gripper_closed: self.header.gripper_closed != 0,
            stamp_nanos: self.header.header.capture_stamp_nanos,
            views,
        })
    }
}

impl SceneSource for SceneFrame<'_> {
    type Error = CorrespondError;

    fn observed(&self) -> Result<ObservedFrame, CorrespondError> {
        Ok(self.observe())
    }

    fn rgbd(&self) -> Result<RgbdFrame, CorrespondError> {
        self.rgbd_frame()
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::pose_from_array;
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{pose, same_pose};

    /// A camera of `width × height` looking down at the table from 1 m, first point `first`.
    fn camera(width: u32, height: u32, first: u32) -> CameraInfo {
        CameraInfo {
            width,
            height,
            k: [100.0, 100.0, width as f32 / 2.0, height as f32 / 2.0],
            world_from_camera: [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            first_point: first,
        }
    }

    fn point(x: f32, object_id: u8, anchor: u32) -> CloudPoint {
        CloudPoint {
            position_in_world: [x, 0.1, 0.0],
            rgb: [1, 2, 3],
            valid: 1,
            object_id,
            part_id: 0,
            reserved: [0; 2],
            anchor,
        }
    }

    /// One 2×2 camera of object points and `anchors` anchor points.
    fn frame(anchors: usize) -> (SceneFrameHeader, Vec<CloudPoint>) {
        let mut points = vec![point(0.5, OBJECT_ID_OFFSET, NO_ANCHOR); 4];
        points[3].valid = 0;
        points.extend((0..anchors).map(|a| point(0.3, OBJECT_ID_OFFSET + 1, a as u32)));
        let header = encode_header(
            MessageHeader::new(1, 5),
            &[camera(2, 2, 0)],
            &pose_from_array(&[0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0]),
            true,
            anchors,
        );
        (header, points)
    }

    proptest! {
        #[test]
        fn a_frame_round_trips(
            gripper in pose(),
            closed in any::<bool>(),
            sizes in prop::collection::vec((1u32..4, 1u32..4), 0..=MAX_CAMERAS),
            anchors in 0usize..5,
            stamp in 0u64..1 << 62,
        ) {
            let mut cameras = Vec::new();
            let mut first = 0;
            for (w, h) in sizes {
                cameras.push(camera(w, h, first));
                first += w * h;
            }
            let mut points: Vec<CloudPoint> =
                (0..first).map(|i| point(i as f32 * 0.01, OBJECT_ID_OFFSET, NO_ANCHOR)).collect();
            points.extend((0..anchors).map(|a| point(0.2, OBJECT_ID_OFFSET + 1, a as u32)));
            let header = encode_header(MessageHeader::new(3, stamp), &cameras, &gripper, closed, anchors);
            let frame = decode(&header, &points, Some(stamp)).unwrap();
            prop_assert!(same_pose(&frame.world_from_gripper(), &gripper));
            let observed = frame.observe();
            prop_assert_eq!(observed.gripper_closed, closed);
            prop_assert_eq!(observed.stamp_nanos, stamp);
            prop_assert_eq!(observed.points.len(), points.len());
            prop_assert_eq!(
                observed.points.iter().filter(|p| p.identity.is_some()).count(),
                anchors
            );
            let rgbd = frame.rgbd_frame().unwrap();
            prop_assert_eq!(rgbd.views.len(), cameras.len());
            for view in &rgbd.views {
                // Every point lies 1 m below the camera.
                prop_assert!(view.depth_m.iter().all(|d| (d - 1.0).abs() < 1e-5));
            }
        }
    }

    #[test]
    fn observes_points_and_identities() {
        let (header, points) = frame(1);
        let o = decode(&header, &points, None).unwrap().observe();
        assert_eq!(o.points.len(), 4, "3 valid object points, 1 anchor");
        assert_eq!(
            o.points[3].identity,
            Some(Identity {
                object: OBJECT_ID_OFFSET + 1,
                anchor: 0
            })
        );
        assert!(o.gripper_closed);
        assert_eq!(o.stamp_nanos, 5);
    }

    #[test]
    fn each_rejection_reason() {
        let now = 5;
        let decoded = |(h, p): &(SceneFrameHeader, Vec<CloudPoint>)| decode(h, p, Some(now)).err();
        assert_eq!(decoded(&frame(2)), None);
        let mut f = frame(1);
        f.1[0].position_in_world[1] = f32::NAN;
        assert_eq!(decoded(&f), Some(Rejection::NonFinite("point")));
        let mut f = frame(1);
        f.1[3].position_in_world[1] = f32::NAN;
        assert_eq!(decoded(&f), None, "an invalid point's position is not read");
        let mut f = frame(1);
        f.0.world_from_gripper[2] = f32::INFINITY;
        assert_eq!(
            decoded(&f),
            Some(Rejection::NonFinite("world_from_gripper"))
        );
        let mut f = frame(1);
        f.0.cameras[0].world_from_camera[6] = 0.5;
        assert_eq!(
            decoded(&f),
            Some(Rejection::NotNormalised("world_from_camera"))
        );
        let mut f = frame(1);
        f.0.cameras[0].k[0] = f32::NAN;
        assert_eq!(decoded(&f), Some(Rejection::NonFinite("camera intrinsics")));
        let mut f = frame(1);
        f.0.header.schema_version = 99;
        assert_eq!(decoded(&f), Some(Rejection::UnknownVersion(99)));
        let mut f = frame(1);
        f.0.header.capture_stamp_nanos = now + 3_600_000_000_000;
        assert!(matches!(decoded(&f), Some(Rejection::FutureStamp { .. })));
        let mut f = frame(1);
        f.0.camera_count = MAX_CAMERAS as u32 + 1;
        assert!(matches!(
            decoded(&f),
            Some(Rejection::OverCapacity {
                field: "camera_count",
                ..
            })
        ));
        let mut f = frame(1);
        f.0.anchor_points = 9;
        assert!(matches!(
            decoded(&f),
            Some(Rejection::OverCapacity {
                field: "anchor_points",
                ..
            })
        ));
        let mut f = frame(1);
        f.0.cameras[0].first_point = 1;
        assert_eq!(
            decoded(&f),
            Some(Rejection::CountMismatch {
                field: "camera points",
                count: 5,
                expected: 4
            })
        );
        let mut f = frame(1);
        f.0.gripper_closed = 2;
        assert!(matches!(
            decoded(&f),
            Some(Rejection::UnknownCode {
                field: "gripper_closed",
                code: 2
            })
        ));
        let mut f = frame(1);
        f.1[1].valid = 7;
        assert!(matches!(
            decoded(&f),
            Some(Rejection::UnknownCode {
                field: "valid",
                code: 7
            })
        ));
        let mut f = frame(1);
        f.0.cameras[0].k[0] = -1.0;
        let frame = decode(&f.0, &f.1, Some(now)).unwrap();
        assert!(
            frame.rgbd_frame().is_err(),
            "a camera model the RGB-D library refuses is its error"
        );
    }
}
