//! Scenes on the wire: the simulator's renders as scene-frame points, and scene frames (or demo
//! frames) back into observations for the matcher, with the checks that drop bad frames.

use anyhow::Context;
use matching_client::DemoFrame;
use matching_correspond::{
    Identity, ObservedFrame, ObservedPoint,
    rgbd::{RgbdFrame, RgbdView},
    session::{FrameError, MatcherDemo, SceneSource},
};
use matching_geometry::{
    camera::PinholeIntrinsics,
    pose::{Vec3, pose_from_array, pose_to_array},
};
use matching_ipc_schema::{
    CameraInfo, CloudPoint, DEMO_FRAMES, MessageHeader, NO_ANCHOR, SCHEMA_VERSION, SceneFrameHeader,
};
use matching_sim::{
    ground_truth::{DEFAULT_R_VIS_M, ObjectGroundTruth, ground_truth},
    render::{Camera, DepthNoise, OBJECT_ID_OFFSET, RenderedView, Renderer},
    rng::SimRng,
    scenario::Scenario,
    world::World,
};

/// One set of camera views with its ground truth, ready to be written point by point.
pub struct Snapshot<'a> {
    cameras: &'a [Camera],
    views: Vec<RenderedView>,
    /// Visible anchors: (object id, anchor, observed position).
    anchors: Vec<(u8, u32, [f32; 3])>,
}

impl<'a> Snapshot<'a> {
    /// Views of `cameras` with the visible anchors `(object id, anchor, observed position)`.
    pub fn from_views(
        cameras: &'a [Camera],
        views: Vec<RenderedView>,
        anchors: Vec<(u8, u32, [f32; 3])>,
    ) -> Self {
        Self {
            cameras,
            views,
            anchors,
        }
    }

    /// Renders `world`.
    pub fn render(world: &World, renderer: &'a Renderer, rng: &mut SimRng) -> Self {
        let views = renderer.render(world, &DepthNoise::default(), rng);
        let truth: Vec<ObjectGroundTruth> =
            ground_truth(world, renderer.cameras(), &views, DEFAULT_R_VIS_M);
        let anchors = truth
            .iter()
            .enumerate()
            .flat_map(|(o, t)| {
                t.observed_in_world
                    .iter()
                    .zip(&t.visible)
                    .enumerate()
                    .filter(|(_, (_, v))| **v)
                    .map(move |(a, (p, _))| (OBJECT_ID_OFFSET + o as u8, a as u32, p.to_array()))
            })
            .collect();
        Self {
            cameras: renderer.cameras(),
            views,
            anchors,
        }
    }

    /// The cameras, with each one's first point.
    pub fn cameras(&self) -> Vec<CameraInfo> {
        let mut first = 0u32;
        self.cameras
            .iter()
            .map(|c| {
                let k = &c.intrinsics;
                let info = CameraInfo {
                    width: k.width,
                    height: k.height,
                    k: [k.fx, k.fy, k.cx, k.cy],
                    world_from_camera: pose_to_array(&c.world_from_camera),
                    first_point: first,
                };
                first += k.width * k.height;
                info
            })
            .collect()
    }

    /// Number of organized points (all cameras).
    pub fn cloud_points(&self) -> usize {
        self.views.iter().map(|v| v.depth_m.len()).sum()
    }

    /// Number of ground-truth anchor points.
    pub fn anchor_points(&self) -> usize {
        self.anchors.len()
    }

    /// Point `i` of the frame: organized points camera after camera, then anchor points.
    pub fn point(&self, mut i: usize) -> CloudPoint {
        for (camera, view) in self.cameras.iter().zip(&self.views) {
            if i < view.depth_m.len() {
                return match view.point_in_world(camera, i) {
                    Some(p) => CloudPoint {
                        position_in_world: p.to_array(),
                        rgb: view.rgb[i],
                        valid: 1,
                        object_id: view.object_id[i],
                        part_id: view.part_id[i],
                        reserved: [0; 2],
                        anchor: NO_ANCHOR,
                    },
                    None => CloudPoint {
                        anchor: NO_ANCHOR,
                        ..CloudPoint::default()
                    },
                };
            }
            i -= view.depth_m.len();
        }
        let (object_id, anchor, p) = self
            .anchors
            .get(i)
            .copied()
            .unwrap_or((0, NO_ANCHOR, [0.0; 3]));
        CloudPoint {
            position_in_world: p,
            rgb: [0, 255, 0],
            valid: u8::from(anchor != NO_ANCHOR),
            object_id,
            part_id: 0,
            reserved: [0; 2],
            anchor,
        }
    }
}

/// The expert's demo of `scenario` (every `stride`-th step, every gripper change and the last
/// step, [`Scenario::expert_demo`]) rendered by `renderer` as demo frames.
pub fn record_demo(
    scenario: &Scenario,
    renderer: &Renderer,
    stride: usize,
) -> anyhow::Result<Vec<DemoFrame>> {
    let mut rng = SimRng::new(0);
    let frames = scenario
        .expert_demo(stride)
        .context("recording the expert's demo")?;
    Ok(frames
        .iter()
        .map(|frame| {
            let snapshot = Snapshot::render(&frame.world, renderer, &mut rng);
            DemoFrame {
                stamp_nanos: frame.step as u64 * matching_sim::dataset::format::STEP_NANOS,
                world_from_gripper: pose_to_array(&frame.world_from_gripper),
                gripper_closed: frame.gripper_closed,
                cameras: snapshot.cameras(),
                points: (0..snapshot.cloud_points() + snapshot.anchor_points())
                    .map(|i| snapshot.point(i))
                    .collect(),
                anchor_points: snapshot.anchor_points() as u32,
            }
        })
        .collect())
}

/// Refuses frames of another schema version, with non-finite values or inconsistent counts.
fn check_frame(header: &SceneFrameHeader, points: &[CloudPoint]) -> Result<(), FrameProblem> {
    if header.header.schema_version != SCHEMA_VERSION {
        return Err(FrameProblem::Schema(header.header.schema_version));
    }
    if !header.world_from_gripper.iter().all(|v| v.is_finite()) {
        return Err(FrameProblem::NonFinite);
    }
    let anchors = header.anchor_points as usize;
    if anchors > points.len() || header.camera_count as usize > header.cameras.len() {
        return Err(FrameProblem::Malformed(format!(
            "{anchors} anchor points and {} cameras in a frame of {} points",
            header.camera_count,
            points.len()
        )));
    }
    if points
        .iter()
        .any(|p| p.valid == 1 && !p.position_in_world.iter().all(|v| v.is_finite()))
    {
        return Err(FrameProblem::NonFinite);
    }
    Ok(())
}

/// The RGB-D views of a scene frame (its organized points, camera after camera): depth along
/// each camera's optical axis, colour, and the source's object labels when it has any (a source
/// without segmentation leaves `object_id` 0 on every valid point). Frames `observe` refuses,
/// and cameras whose points do not fit the frame, are refused.
pub fn rgbd_frame(
    header: &SceneFrameHeader,
    points: &[CloudPoint],
) -> Result<RgbdFrame, FrameProblem> {
    check_frame(header, points)?;
    let cloud = &points[..points.len() - header.anchor_points as usize];
    let views = header.cameras[..header.camera_count as usize]
        .iter()
        .enumerate()
        .map(|(c, info)| {
            let n = info.width as usize * info.height as usize;
            let first = info.first_point as usize;
            let camera_points = cloud.get(first..first + n).ok_or_else(|| {
                FrameProblem::Malformed(format!(
                    "camera {c} ({}x{} from point {first}) overruns the {} organized points",
                    info.width,
                    info.height,
                    cloud.len()
                ))
            })?;
            let world_from_camera = pose_from_array(&info.world_from_camera);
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
            let intrinsics = PinholeIntrinsics::from_k(info.width, info.height, info.k);
            RgbdView::new(
                intrinsics,
                world_from_camera,
                depth_m,
                camera_points.iter().map(|p| p.rgb).collect(),
                labelled.then(|| camera_points.iter().map(|p| p.object_id).collect()),
            )
            .map_err(|e| FrameProblem::Malformed(format!("camera {c}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(RgbdFrame {
        world_from_gripper: pose_from_array(&header.world_from_gripper),
        gripper_closed: header.gripper_closed != 0,
        stamp_nanos: header.header.capture_stamp_nanos,
        views,
    })
}

/// Why a frame was dropped.
#[derive(Debug, PartialEq, Eq)]
pub enum FrameProblem {
    /// Another schema version.
    Schema(u32),
    /// A valid point or the gripper pose is not finite.
    NonFinite,
    /// Counts that do not fit the points.
    Malformed(String),
}

impl std::fmt::Display for FrameProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameProblem::Schema(v) => write!(f, "schema version {v}, expected {SCHEMA_VERSION}"),
            FrameProblem::NonFinite => write!(f, "a point or the gripper pose is NaN or infinite"),
            FrameProblem::Malformed(why) => write!(f, "malformed: {why}"),
        }
    }
}

impl std::error::Error for FrameProblem {}

/// The observation of a scene frame: its object points and identified anchor points. Frames of
/// another schema version, with non-finite values or inconsistent counts are refused.
pub fn observe(
    header: &SceneFrameHeader,
    points: &[CloudPoint],
) -> Result<ObservedFrame, FrameProblem> {
    check_frame(header, points)?;
    let anchors = header.anchor_points as usize;
    let cloud = &points[..points.len() - anchors];
    let mut observed = Vec::with_capacity(cloud.len() / 8 + anchors);
    for p in cloud {
        if p.valid == 1 && p.object_id >= OBJECT_ID_OFFSET {
            observed.push(ObservedPoint {
                p_in_world: p.position_in_world.into(),
                identity: None,
            });
        }
    }
    for p in &points[points.len() - anchors..] {
        if p.valid == 1 && p.anchor != NO_ANCHOR {
            observed.push(ObservedPoint {
                p_in_world: p.position_in_world.into(),
                identity: Some(Identity {
                    object: p.object_id,
                    anchor: p.anchor,
                }),
            });
        }
    }
    Ok(ObservedFrame {
        world_from_gripper: pose_from_array(&header.world_from_gripper),
        gripper_closed: header.gripper_closed != 0,
        stamp_nanos: header.header.capture_stamp_nanos,
        points: observed,
    })
}

/// A scene frame (on the wire, or a stored demo frame) as the matcher session reads it.
pub struct WireFrame<'a> {
    /// Its header.
    pub header: &'a SceneFrameHeader,
    /// Its points: organized clouds camera after camera, then the anchor points.
    pub points: &'a [CloudPoint],
}

impl SceneSource for WireFrame<'_> {
    type Error = FrameProblem;

    fn observed(&self) -> Result<ObservedFrame, FrameProblem> {
        observe(self.header, self.points)
    }

    fn rgbd(&self) -> Result<RgbdFrame, FrameProblem> {
        rgbd_frame(self.header, self.points)
    }
}

/// Each demo frame's scene header (sequence: the frame's index).
fn demo_headers(frames: &[DemoFrame]) -> Vec<SceneFrameHeader> {
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| matching_client::scene_header(MessageHeader::new(i as u64, f.stamp_nanos), f))
        .collect()
}

/// A recorded demo as the matcher session keeps it: its L demo frames and, with `rgbd`, its
/// RGB-D recording.
pub fn matcher_demo(
    frames: &[DemoFrame],
    rgbd: bool,
) -> Result<MatcherDemo, FrameError<FrameProblem>> {
    let headers = demo_headers(frames);
    let sources: Vec<WireFrame> = headers
        .iter()
        .zip(frames)
        .map(|(header, f)| WireFrame {
            header,
            points: &f.points,
        })
        .collect();
    MatcherDemo::new(&sources, DEMO_FRAMES, rgbd)
}

/// The RGB-D views of each recorded frame.
pub fn rgbd_frames(frames: &[DemoFrame]) -> Result<Vec<RgbdFrame>, FrameProblem> {
    demo_headers(frames)
        .iter()
        .zip(frames)
        .map(|(header, f)| rgbd_frame(header, &f.points))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> (SceneFrameHeader, Vec<CloudPoint>) {
        let header = SceneFrameHeader {
            header: MessageHeader::new(1, 5),
            world_from_gripper: [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
            anchor_points: 1,
            ..SceneFrameHeader::default()
        };
        let cloud = CloudPoint {
            position_in_world: [0.5, 0.0, 0.0],
            valid: 1,
            object_id: OBJECT_ID_OFFSET,
            anchor: NO_ANCHOR,
            ..CloudPoint::default()
        };
        let anchor = CloudPoint { anchor: 7, ..cloud };
        (header, vec![cloud, cloud, anchor])
    }

    #[test]
    fn observes_points_and_identities() {
        let (header, points) = frame();
        let o = observe(&header, &points).unwrap();
        assert_eq!(o.points.len(), 3);
        assert_eq!(
            o.points[2].identity,
            Some(Identity {
                object: OBJECT_ID_OFFSET,
                anchor: 7
            })
        );
        assert_eq!(o.stamp_nanos, 5);
    }

    #[test]
    fn drops_nan_points_wrong_schema_and_bad_counts() {
        let (header, mut points) = frame();
        points[0].position_in_world[1] = f32::NAN;
        assert_eq!(
            observe(&header, &points).unwrap_err(),
            FrameProblem::NonFinite
        );
        let (mut header, points) = frame();
        header.header.schema_version = 99;
        assert_eq!(
            observe(&header, &points).unwrap_err(),
            FrameProblem::Schema(99)
        );
        let (mut header, points) = frame();
        header.anchor_points = 9;
        assert!(matches!(
            observe(&header, &points).unwrap_err(),
            FrameProblem::Malformed(_)
        ));
    }

    #[test]
    fn rgbd_views_of_a_rendered_frame_carry_its_depth_colour_and_labels() {
        let config = matching_sim::scenario::ScenarioConfig::default();
        let scene = Scenario::new(&config).unwrap();
        let renderer = matching_sim::scenario::renderer(&config).unwrap();
        let world = World::new(scene.spec.objects.clone(), scene.live.clone()).unwrap();
        let views = renderer.render(&world, &DepthNoise::default(), &mut SimRng::new(0));
        let snapshot = Snapshot::from_views(renderer.cameras(), views.clone(), Vec::new());
        let mut header = SceneFrameHeader {
            header: MessageHeader::new(1, 5),
            camera_count: 3,
            world_from_gripper: pose_to_array(&world.gripper.world_from_gripper),
            ..SceneFrameHeader::default()
        };
        header.cameras[..3].copy_from_slice(&snapshot.cameras());
        let points: Vec<CloudPoint> = (0..snapshot.cloud_points())
            .map(|i| snapshot.point(i))
            .collect();
        let frame = rgbd_frame(&header, &points).unwrap();
        assert_eq!(frame.views.len(), 3);
        for (rgbd, rendered) in frame.views.iter().zip(&views) {
            for (a, b) in rgbd.depth_m.iter().zip(&rendered.depth_m) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
            assert_eq!(rgbd.rgb, rendered.rgb);
            let labels = rgbd.labels.as_ref().unwrap();
            for (i, l) in labels.iter().enumerate() {
                if rendered.depth_m[i] > 0.0 {
                    assert_eq!(*l, rendered.object_id[i]);
                }
            }
        }
        header.cameras[2].first_point += 10;
        assert!(matches!(
            rgbd_frame(&header, &points).unwrap_err(),
            FrameProblem::Malformed(why) if why.contains("camera 2")
        ));
    }
}
