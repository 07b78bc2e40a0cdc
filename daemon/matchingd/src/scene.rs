//! The simulator's cameras on the wire: its cameras ([`SceneRenderer`]), a render or a recorded
//! MatchingEngine frame as scene-frame points ([`Snapshot`]), the
//! expert's demo as demo frames ([`record_demo`]), and recorded demo frames as the matcher
//! session reads them ([`matcher_demo`]), through the scene-frame codec.

use anyhow::Context;
use matching_client::DemoFrame;
use matching_correspond::{rgbd::RgbdFrame, session::MatcherDemo};
use matching_geometry::pose::pose_to_array;
use matching_ipc_schema::{
    CameraInfo, CloudPoint, DEMO_FRAMES, MessageHeader, NO_ANCHOR, SceneFrameHeader,
};
use matching_sim::{
    SimError,
    dataset::format::FrameRecord,
    ground_truth::{DEFAULT_R_VIS_M, ObjectGroundTruth, ground_truth},
    render::{Camera, DepthNoise, OBJECT_ID_OFFSET, RenderedView, Renderer},
    rng::SimRng,
    scenario::{Scenario, ScenarioConfig},
    world::World,
};

use crate::codec::scene_frame::{self, SceneFrame};

/// The visible anchors `(object id, anchor, observed position)` of each object's observed
/// positions and visibility flags, in object order.
fn visible_anchors<'p>(
    per_object: impl Iterator<Item = (impl Iterator<Item = [f32; 3]>, &'p [bool])>,
) -> Vec<(u8, u32, [f32; 3])> {
    per_object
        .enumerate()
        .flat_map(|(o, (observed, visible))| {
            observed
                .zip(visible)
                .enumerate()
                .filter(|(_, (_, v))| **v)
                .map(move |(a, (p, _))| (OBJECT_ID_OFFSET + o as u8, a as u32, p))
        })
        .collect()
}

/// The simulator's cameras of a scenario: its renderer and depth noise, with or without the
/// render's labels (`labels` of the scenario config).
pub struct SceneRenderer {
    renderer: Renderer,
    rng: SimRng,
    labels: bool,
}

impl SceneRenderer {
    /// The cameras of `scenario` (their noise seeded from its layout seed).
    pub fn new(scenario: &ScenarioConfig) -> Result<Self, SimError> {
        Ok(Self {
            renderer: matching_sim::scenario::renderer(scenario)?,
            rng: SimRng::new(scenario.layout_seed ^ 0x51),
            labels: scenario.labels,
        })
    }

    /// The cameras' view of `world`.
    pub fn render(&mut self, world: &World) -> Snapshot<'_> {
        Snapshot::render(world, &self.renderer, &mut self.rng).labelled(self.labels)
    }
}

/// One set of camera views with its ground truth, ready to be written point by point.
pub struct Snapshot<'a> {
    cameras: &'a [Camera],
    views: Vec<RenderedView>,
    /// Visible anchors: (object id, anchor, observed position).
    anchors: Vec<(u8, u32, [f32; 3])>,
    /// Whether the organized points carry the render's object and part labels.
    labels: bool,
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
            labels: true,
        }
    }

    /// A recorded MatchingEngine frame seen by `cameras` (the task set's), with its visible
    /// anchors.
    pub fn from_record(cameras: &'a [Camera], frame: &FrameRecord) -> Self {
        let anchors = visible_anchors(
            frame
                .anchors
                .iter()
                .map(|a| (a.observed_in_world.iter().copied(), &a.visible[..])),
        );
        let views = frame.views.iter().map(|v| v.view.clone()).collect();
        Self::from_views(cameras, views, anchors)
    }

    /// This snapshot with its organized points labelled by object and part (`true`, the
    /// default), or without labels, as a real camera's (`false`; the anchors keep theirs).
    pub fn labelled(self, labels: bool) -> Self {
        Self { labels, ..self }
    }

    /// Renders `world`.
    pub fn render(world: &World, renderer: &'a Renderer, rng: &mut SimRng) -> Self {
        let views = renderer.render(world, &DepthNoise::default(), rng);
        let truth: Vec<ObjectGroundTruth> =
            ground_truth(world, renderer.cameras(), &views, DEFAULT_R_VIS_M);
        let anchors = visible_anchors(truth.iter().map(|t| {
            (
                t.observed_in_world.iter().map(|p| p.to_array()),
                &t.visible[..],
            )
        }));
        Self {
            cameras: renderer.cameras(),
            views,
            anchors,
            labels: true,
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
                        object_id: if self.labels { view.object_id[i] } else { 0 },
                        part_id: if self.labels { view.part_id[i] } else { 0 },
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
/// step, [`Scenario::expert_demo`]) rendered by `renderer` as demo frames, their clouds with the
/// render's labels or without (`labels`, `sim.scenario.labels`).
pub fn record_demo(
    scenario: &Scenario,
    renderer: &Renderer,
    stride: usize,
    labels: bool,
) -> anyhow::Result<Vec<DemoFrame>> {
    let mut rng = SimRng::new(0);
    let frames = scenario
        .expert_demo(stride)
        .context("recording the expert's demo")?;
    Ok(frames
        .iter()
        .map(|frame| {
            let snapshot = Snapshot::render(&frame.world, renderer, &mut rng).labelled(labels);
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

/// Each demo frame's scene header (sequence: the frame's index).
pub(crate) fn demo_headers(frames: &[DemoFrame]) -> Vec<SceneFrameHeader> {
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| matching_client::scene_header(MessageHeader::new(i as u64, f.stamp_nanos), f))
        .collect()
}

/// A recorded demo as the matcher session keeps it: its L demo frames and, with `rgbd`, its
/// RGB-D recording. A frame the scene-frame codec refuses is named.
pub fn matcher_demo(frames: &[DemoFrame], rgbd: bool) -> anyhow::Result<MatcherDemo> {
    let headers = demo_headers(frames);
    let sources = decode_all(&headers, frames)?;
    Ok(MatcherDemo::new(&sources, DEMO_FRAMES, rgbd)?)
}

/// The RGB-D views of each recorded frame.
pub fn rgbd_frames(frames: &[DemoFrame]) -> anyhow::Result<Vec<RgbdFrame>> {
    let headers = demo_headers(frames);
    decode_all(&headers, frames)?
        .iter()
        .map(|f| Ok(f.rgbd_frame()?))
        .collect()
}

/// Each recorded frame decoded (no clock check: a recording's stamps are its own).
pub(crate) fn decode_all<'a>(
    headers: &'a [SceneFrameHeader],
    frames: &'a [DemoFrame],
) -> anyhow::Result<Vec<SceneFrame<'a>>> {
    headers
        .iter()
        .zip(frames)
        .enumerate()
        .map(|(i, (header, f))| {
            scene_frame::decode(header, &f.points, None).with_context(|| format!("demo frame {i}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn visible_anchors_are_named_by_object_and_index() {
        let first = [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let second = [[3.0, 0.0, 0.0], [4.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let anchors = visible_anchors(
            [
                (first.iter().copied(), &[false, true][..]),
                (second.iter().copied(), &[true, false, true][..]),
            ]
            .into_iter(),
        );
        let o = OBJECT_ID_OFFSET;
        assert_eq!(
            anchors,
            vec![
                (o, 1, [2.0, 0.0, 0.0]),
                (o + 1, 0, [3.0, 0.0, 0.0]),
                (o + 1, 2, [5.0, 0.0, 0.0])
            ]
        );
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
        let frame = scene_frame::decode(&header, &points, None)
            .unwrap()
            .rgbd_frame()
            .unwrap();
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
        // Without labels, as a real camera: the same geometry and colour, no object ids, and
        // the RGB-D views say so (the matcher clusters them); the anchors keep theirs.
        let anchors = vec![(OBJECT_ID_OFFSET, 0, [0.5, 0.0, 0.1])];
        let unlabelled =
            Snapshot::from_views(renderer.cameras(), views.clone(), anchors).labelled(false);
        let points: Vec<CloudPoint> = (0..unlabelled.cloud_points() + 1)
            .map(|i| unlabelled.point(i))
            .collect();
        assert!(
            points[..unlabelled.cloud_points()]
                .iter()
                .all(|p| p.object_id == 0 && p.part_id == 0)
        );
        assert_eq!(points.last().unwrap().object_id, OBJECT_ID_OFFSET);
        let frame = scene_frame::decode(&header, &points[..unlabelled.cloud_points()], None)
            .unwrap()
            .rgbd_frame()
            .unwrap();
        assert!(frame.views.iter().all(|v| v.labels.is_none()));
        assert_eq!(frame.views[0].rgb, views[0].rgb);
    }
}
