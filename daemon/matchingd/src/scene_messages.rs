//! A scene frame as the Foxglove messages of a recording (`run --record`) and of a persisted
//! demo: per camera a `CameraCalibration`, a `RawImage` (rgb8) and an organized `PointCloud` in
//! the labelled layout ([`LABELLED_POINT_STRIDE`]); `/tf` for the cameras that appeared or
//! moved; the ground-truth anchors; and the `/scene_frame` record that closes the frame. The
//! same messages are read back by [`crate::replay`]. Foxglove's schemas are the one
//! description: the Rust `foxglove` crate and the Python client's `foxglove-schemas-protobuf`
//! are both generated from them.

use foxglove::messages::{
    CameraCalibration, FrameTransform, FrameTransforms, PackedElementField, PointCloud, Pose,
    Quaternion, RawImage, Timestamp, Vector3, packed_element_field::NumericType,
};
use matching_ipc_schema::{CameraInfo, CloudPoint, NO_ANCHOR};
use serde::{Deserialize, Serialize};

/// The `/tf` topic: camera and gripper transforms.
pub const TF_TOPIC: &str = "/tf";
/// The ground-truth anchors' topic.
pub const ANCHORS_TOPIC: &str = "/ground_truth/anchors";
/// The topic of the records that close scene frames.
pub const SCENE_FRAME_TOPIC: &str = "/scene_frame";

/// Camera `c`'s topic for `what` (`points`, `image`, `calibration`): `/camera_N/what`.
pub fn camera_topic(c: usize, what: &str) -> String {
    format!("/camera_{c}/{what}")
}

/// The wall clock now, Unix nanoseconds.
pub fn unix_nanos() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Monotonic stamps moved onto the wall clock by the offset between the two clocks when it was
/// made: the capture times a recording and a persisted demo carry.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    /// Unix time minus monotonic time when it was made, nanoseconds.
    wall_minus_monotonic: i128,
}

impl WallClock {
    /// The offset between the two clocks now.
    pub fn now() -> Self {
        Self {
            wall_minus_monotonic: i128::from(unix_nanos())
                - i128::from(matching_client::monotonic_nanos()),
        }
    }

    /// Monotonic `nanos` as Unix nanoseconds.
    pub fn unix(&self, nanos: u64) -> u64 {
        (i128::from(nanos) + self.wall_minus_monotonic).clamp(0, i128::from(u64::MAX)) as u64
    }
}

/// Unix nanoseconds as a Foxglove timestamp.
pub fn stamp(nanos: u64) -> Timestamp {
    Timestamp::new(
        (nanos / 1_000_000_000) as u32,
        (nanos % 1_000_000_000) as u32,
    )
}

/// `[x, y, z, qx, qy, qz, qw]` as a Foxglove pose.
pub fn pose(p: &[f32; 7]) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: p[0].into(),
            y: p[1].into(),
            z: p[2].into(),
        }),
        orientation: Some(Quaternion {
            x: p[3].into(),
            y: p[4].into(),
            z: p[5].into(),
            w: p[6].into(),
        }),
    }
}

/// `world_from_child` `p` as the `/tf` transform of frame `child` at `time`.
pub fn transform(time: Timestamp, child: &str, p: &[f32; 7]) -> FrameTransform {
    let Pose {
        position,
        orientation,
    } = pose(p);
    FrameTransform {
        timestamp: Some(time),
        parent_frame_id: "world".into(),
        child_frame_id: child.into(),
        translation: position,
        rotation: orientation,
    }
}

fn field(name: &str, offset: u32, kind: NumericType) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: kind as i32,
    }
}

/// The layout of the recording's camera and anchor clouds, 24 bytes a point: the world-frame
/// position (`x`, `y`, `z`, f32; NaN where a pixel has no depth return, so a camera's cloud stays
/// organized, row after row), the colour (`red`, `green`, `blue`, `alpha`, u8), the source's
/// object and part labels (`object_id`, `part_id`, u8) and the ground-truth anchor (`anchor`,
/// u32, [`NO_ANCHOR`] for none). [`crate::replay`] reads it back.
pub const LABELLED_POINT_STRIDE: u32 = 24;

/// `x`, `y`, `z` (f32) and `red`, `green`, `blue`, `alpha` (u8): a point's first 16 bytes in
/// both layouts.
fn xyz_rgba_fields() -> Vec<PackedElementField> {
    vec![
        field("x", 0, NumericType::Float32),
        field("y", 4, NumericType::Float32),
        field("z", 8, NumericType::Float32),
        field("red", 12, NumericType::Uint8),
        field("green", 13, NumericType::Uint8),
        field("blue", 14, NumericType::Uint8),
        field("alpha", 15, NumericType::Uint8),
    ]
}

/// A world-frame cloud of `data`, points of `stride` bytes laid out as `fields`.
fn world_cloud(
    time: Timestamp,
    stride: u32,
    fields: Vec<PackedElementField>,
    data: Vec<u8>,
) -> PointCloud {
    PointCloud {
        timestamp: Some(time),
        frame_id: "world".into(),
        pose: Some(pose(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])),
        point_stride: stride,
        fields,
        data: data.into(),
    }
}

/// A world-frame cloud of `points` in the labelled layout ([`LABELLED_POINT_STRIDE`]).
pub fn labelled_cloud<'p>(
    time: Timestamp,
    points: impl Iterator<Item = &'p CloudPoint>,
) -> PointCloud {
    let mut data = Vec::new();
    for p in points {
        for v in p.position_in_world {
            let v = if p.valid == 1 { v } else { f32::NAN };
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&p.rgb);
        data.extend_from_slice(&[255, p.object_id, p.part_id, 0, 0]);
        data.extend_from_slice(&p.anchor.to_le_bytes());
    }
    let mut fields = xyz_rgba_fields();
    fields.extend([
        field("object_id", 16, NumericType::Uint8),
        field("part_id", 17, NumericType::Uint8),
        field("anchor", 20, NumericType::Uint32),
    ]);
    world_cloud(time, LABELLED_POINT_STRIDE, fields, data)
}

/// A world-frame cloud of `points` (position, colour), xyz f32 and rgba u8 (16-byte stride).
pub fn coloured_cloud(
    time: Timestamp,
    points: impl Iterator<Item = ([f32; 3], [u8; 3])>,
) -> PointCloud {
    let mut data = Vec::new();
    for (position, rgb) in points {
        for v in position {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&rgb);
        data.push(255);
    }
    world_cloud(time, 16, xyz_rgba_fields(), data)
}

/// `/scene_frame`: a scene frame besides its clouds, logged after them, so it closes the
/// frame: its clouds (`/camera_N/points`, organized) and anchors (`/ground_truth/anchors`)
/// carry its capture time as their timestamp; the cameras' intrinsics are in
/// `/camera_N/calibration` and their poses in `/tf`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CapturedFrame {
    /// When it was captured, Unix nanoseconds.
    pub capture_unix_nanos: u64,
    /// Its cameras (`camera_0` …).
    pub cameras: u32,
    /// `world_from_gripper` at capture, `[x, y, z, qx, qy, qz, qw]`, metres.
    pub world_from_gripper: [f32; 7],
    /// The gripper was closed at capture.
    pub gripper_closed: bool,
}

/// A scene frame's messages, in the order they are logged.
#[derive(Debug, Clone)]
pub struct FrameMessages {
    /// Per camera (`camera_N`): its calibration, image and organized cloud.
    pub cameras: Vec<(CameraCalibration, RawImage, PointCloud)>,
    /// The cameras that appeared or moved (`/tf`); `None` when none did.
    pub moved: Option<FrameTransforms>,
    /// The ground-truth anchors (`/ground_truth/anchors`), possibly none.
    pub anchors: PointCloud,
    /// The record that closes the frame (`/scene_frame`).
    pub frame: CapturedFrame,
}

/// The messages of a scene frame captured at `capture_unix` (Unix nanoseconds): `cameras`
/// (each indexing `points` from its `first_point`), the last `anchor_points` of `points` the
/// ground-truth anchors, the gripper at `world_from_gripper` and `gripper_closed`. `poses`
/// holds each camera's pose as last logged: a camera whose pose differs goes into `/tf` (and
/// `poses`). A camera whose points are not all there ends the frame's cameras (a crafted size).
pub fn frame_messages(
    capture_unix: u64,
    cameras: &[CameraInfo],
    points: &[CloudPoint],
    anchor_points: usize,
    (world_from_gripper, gripper_closed): ([f32; 7], bool),
    poses: &mut [Option<[f32; 7]>],
) -> FrameMessages {
    let t = stamp(capture_unix);
    let mut views = Vec::new();
    let mut moved = Vec::new();
    for (c, cam) in cameras.iter().enumerate().take(poses.len()) {
        let n = cam.width as usize * cam.height as usize;
        let Some(view) = (cam.first_point as usize)
            .checked_add(n)
            .and_then(|end| points.get(cam.first_point as usize..end))
        else {
            break;
        };
        let name = format!("camera_{c}");
        if poses[c] != Some(cam.world_from_camera) {
            poses[c] = Some(cam.world_from_camera);
            moved.push(transform(t, &name, &cam.world_from_camera));
        }
        let [fx, fy, cx, cy] = cam.k.map(f64::from);
        let calibration = CameraCalibration {
            timestamp: Some(t),
            frame_id: name.clone(),
            width: cam.width,
            height: cam.height,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        };
        let image = RawImage {
            timestamp: Some(t),
            frame_id: name,
            width: cam.width,
            height: cam.height,
            encoding: "rgb8".into(),
            step: cam.width.saturating_mul(3),
            data: view.iter().flat_map(|p| p.rgb).collect::<Vec<u8>>().into(),
        };
        views.push((calibration, image, labelled_cloud(t, view.iter())));
    }
    let anchors = points[points.len().saturating_sub(anchor_points)..]
        .iter()
        .filter(|p| p.anchor != NO_ANCHOR);
    FrameMessages {
        frame: CapturedFrame {
            capture_unix_nanos: capture_unix,
            cameras: views.len() as u32,
            world_from_gripper,
            gripper_closed,
        },
        cameras: views,
        moved: (!moved.is_empty()).then_some(FrameTransforms { transforms: moved }),
        anchors: labelled_cloud(t, anchors),
    }
}
