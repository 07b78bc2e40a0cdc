//! Correspondences from RGB-D alone (METHOD.md, "Real-world correspondences"): at episode start,
//! segment, describe and match each demo's first frame to the scene per object; then track the
//! matched points through each demo (offline) and through the scene (online, frame by frame),
//! and lift every visible tracked point with depth to the world, giving the same
//! [`ObservedFrame`]s the ground-truth path gives.

use std::sync::Arc;

use matching_geometry::pose::Vec3;

use crate::{
    CorrespondError, Identity, ObservedFrame, ObservedPoint,
    dense_match::{
        FrameDescriptors, MatchingMethod, ViewPixel, associate_objects, describe_frame,
        match_naive, match_two_stage, sample_queries,
    },
    descriptor::DenseDescriptor,
    rgbd::{RgbdFrame, RgbdView},
    segment::{NOT_OBJECT, SegmentConfig, Segmentation, segment},
    track::{LucasKanadeConfig, LucasKanadeTracker, PointTracker, Track},
};

/// Query points per object and view (METHOD.md: 512).
pub const POINTS_PER_OBJECT_VIEW: usize = 512;

/// Settings of the RGB-D correspondence path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealConfig {
    /// Two-stage or naive matching.
    pub method: MatchingMethod,
    /// Query points per object and view.
    pub points_per_object_view: usize,
    /// Segmentation settings (for sources without labels).
    pub segment: SegmentConfig,
    /// Every `object_point_stride`-th other object pixel joins the observation (for the nodes'
    /// local groups).
    pub object_point_stride: usize,
}

impl Default for RealConfig {
    fn default() -> Self {
        Self {
            method: MatchingMethod::TwoStage,
            points_per_object_view: POINTS_PER_OBJECT_VIEW,
            segment: SegmentConfig::default(),
            object_point_stride: 2,
        }
    }
}

/// A recorded demonstration as RGB-D frames, with the indices of its demo frames.
#[derive(Debug, Clone)]
pub struct DemoRecording {
    /// Every recorded frame, in order (tracking runs through all of them).
    pub frames: Vec<RgbdFrame>,
    /// The demo frames (indices into `frames`, ascending, the first being 0).
    pub keyframes: Vec<usize>,
}

/// Makes one tracker per camera stream.
pub type TrackerFactory = Arc<dyn Fn() -> Box<dyn PointTracker> + Send + Sync>;

/// The built-in Lucas-Kanade tracker's factory.
pub fn lucas_kanade_factory(config: LucasKanadeConfig) -> TrackerFactory {
    Arc::new(move || Box::new(LucasKanadeTracker::new(config)))
}

/// One tracked stream: a camera's tracker and the identity of each of its points.
struct Stream {
    view: usize,
    tracker: Box<dyn PointTracker>,
    identities: Vec<Identity>,
}

impl Stream {
    /// Starts a tracker from `trackers` on `points` (image point and identity) in `frame`'s
    /// view `view`; returns it with the points' tracks there (the points themselves, visible).
    fn start(
        trackers: &TrackerFactory,
        frame: &RgbdFrame,
        view: usize,
        points: &[([f32; 2], Identity)],
    ) -> (Self, Vec<Track>) {
        let uv: Vec<[f32; 2]> = points.iter().map(|p| p.0).collect();
        let mut tracker = trackers();
        tracker.start(&frame.views[view], &uv);
        let tracks = uv
            .into_iter()
            .map(|uv| Track { uv, visible: true })
            .collect();
        let identities = points.iter().map(|p| p.1).collect();
        (
            Self {
                view,
                tracker,
                identities,
            },
            tracks,
        )
    }
}

/// The correspondence state of one episode.
pub struct RealCorrespondence {
    config: RealConfig,
    descriptor: Arc<dyn DenseDescriptor>,
    trackers: TrackerFactory,
    scene: Vec<Stream>,
}

/// The start of an episode: each demo's demo frames and the scene's first frame, observed with
/// the matched identities.
#[derive(Debug, Clone)]
pub struct EpisodeStart {
    /// `demos[d][k]`: the k-th demo frame of demo d.
    pub demos: Vec<Vec<ObservedFrame>>,
    /// The scene frame matching ran on.
    pub current: ObservedFrame,
    /// Matched points per demo.
    pub matches: Vec<usize>,
}

/// The pixel centre of `pixel` in `view`.
fn centre(view: &RgbdView, pixel: u32) -> [f32; 2] {
    let (u, v) = view.intrinsics.pixel_centre(pixel as usize);
    [u, v]
}

/// Lifts a tracked point: visible, with depth, on an object.
fn lift(view: &RgbdView, labels: &[u8], track: &Track) -> Option<Vec3> {
    if !track.visible {
        return None;
    }
    let i = view.pixel_at(track.uv[0], track.uv[1])?;
    if labels[i] == NOT_OBJECT {
        return None;
    }
    view.point_in_world(i)
}

/// The observation of `frame`: the lifted points of each stream's `tracks` (`tracks[k]` those
/// of `streams[k]`) and every `object_point_stride`-th other object pixel.
fn observation(
    frame: &RgbdFrame,
    segmentation: &Segmentation,
    streams: &[Stream],
    tracks: &[Vec<Track>],
    object_point_stride: usize,
) -> ObservedFrame {
    let mut points = Vec::new();
    for (stream, tracks) in streams.iter().zip(tracks) {
        let v = &frame.views[stream.view];
        for (t, id) in tracks.iter().zip(&stream.identities) {
            if let Some(p) = lift(v, &segmentation.labels[stream.view], t) {
                points.push(ObservedPoint {
                    p_in_world: p,
                    identity: Some(*id),
                });
            }
        }
    }
    for (v, view) in frame.views.iter().enumerate() {
        let labels = &segmentation.labels[v];
        points.extend(
            (0..labels.len())
                .filter(|&i| labels[i] != NOT_OBJECT)
                .step_by(object_point_stride.max(1))
                .filter_map(|i| view.point_in_world(i))
                .map(|p| ObservedPoint {
                    p_in_world: p,
                    identity: None,
                }),
        );
    }
    ObservedFrame {
        world_from_gripper: frame.world_from_gripper,
        gripper_closed: frame.gripper_closed,
        stamp_nanos: frame.stamp_nanos,
        points,
    }
}

impl RealCorrespondence {
    /// A correspondence path with `descriptor` and trackers from `trackers`.
    pub fn new(
        config: RealConfig,
        descriptor: Arc<dyn DenseDescriptor>,
        trackers: TrackerFactory,
    ) -> Self {
        Self {
            config,
            descriptor,
            trackers,
            scene: Vec::new(),
        }
    }

    /// Matches each demo's first frame to `scene`, tracks the matches through the demos and
    /// starts tracking the scene.
    pub fn start(
        &mut self,
        demos: &[DemoRecording],
        scene: &RgbdFrame,
    ) -> Result<EpisodeStart, CorrespondError> {
        if demos.is_empty()
            || demos
                .iter()
                .any(|d| d.frames.is_empty() || d.keyframes.is_empty())
        {
            return Err(CorrespondError::NoDemo);
        }
        let scene_seg = segment(scene, &self.config.segment)?;
        let scene_desc = describe_frame(self.descriptor.as_ref(), scene, &scene_seg)?;
        // Queries: per scene object, up to N pixels per view; identity = (object, query index).
        let queries: Vec<(u8, Vec<ViewPixel>)> = scene_desc
            .objects
            .iter()
            .map(|(o, d)| {
                (
                    *o,
                    sample_queries(scene, d, self.config.points_per_object_view),
                )
            })
            .collect();
        let mut matched_any: Vec<Vec<bool>> =
            queries.iter().map(|(_, q)| vec![false; q.len()]).collect();
        let mut observed_demos = Vec::with_capacity(demos.len());
        let mut match_counts = Vec::with_capacity(demos.len());
        for demo in demos {
            let first = &demo.frames[0];
            let demo_seg = segment(first, &self.config.segment)?;
            let demo_desc = describe_frame(self.descriptor.as_ref(), first, &demo_seg)?;
            let pairs = associate_objects(
                &demo_desc,
                demo_seg.from_source,
                &scene_desc,
                scene_seg.from_source,
            );
            // Per demo view: (demo pixel, identity) of every matched query.
            let mut per_view: Vec<Vec<([f32; 2], Identity)>> = vec![Vec::new(); first.views.len()];
            let mut count = 0;
            for (q_slot, (object, object_queries)) in queries.iter().enumerate() {
                let Some(&(_, demo_object)) = pairs.iter().find(|(s, _)| s == object) else {
                    continue;
                };
                let matches = self.match_object(
                    scene,
                    &scene_desc,
                    *object,
                    first,
                    &demo_desc,
                    demo_object,
                    object_queries,
                );
                for (k, m) in matches.into_iter().enumerate() {
                    let Some((to, _)) = m else { continue };
                    matched_any[q_slot][k] = true;
                    count += 1;
                    per_view[to.view].push((
                        centre(&first.views[to.view], to.pixel),
                        Identity {
                            object: *object,
                            anchor: k as u32,
                        },
                    ));
                }
            }
            match_counts.push(count);
            observed_demos.push(self.track_demo(demo, &per_view)?);
        }
        if match_counts.iter().all(|c| *c == 0) {
            return Err(CorrespondError::NoCorrespondence {
                current_points: queries.iter().map(|(_, q)| q.len()).sum(),
            });
        }
        // Scene streams: per view, the queries some demo matched.
        let (streams, first_tracks): (Vec<Stream>, Vec<Vec<Track>>) = (0..scene.views.len())
            .map(|view| {
                let mut points = Vec::new();
                for (q_slot, (object, object_queries)) in queries.iter().enumerate() {
                    for (k, q) in object_queries.iter().enumerate() {
                        if q.view == view && matched_any[q_slot][k] {
                            points.push((
                                centre(&scene.views[view], q.pixel),
                                Identity {
                                    object: *object,
                                    anchor: k as u32,
                                },
                            ));
                        }
                    }
                }
                Stream::start(&self.trackers, scene, view, &points)
            })
            .unzip();
        let current = observation(
            scene,
            &scene_seg,
            &streams,
            &first_tracks,
            self.config.object_point_stride,
        );
        self.scene = streams;
        Ok(EpisodeStart {
            demos: observed_demos,
            current,
            matches: match_counts,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn match_object(
        &self,
        scene: &RgbdFrame,
        scene_desc: &FrameDescriptors,
        object: u8,
        demo: &RgbdFrame,
        demo_desc: &FrameDescriptors,
        demo_object: u8,
        queries: &[ViewPixel],
    ) -> Vec<Option<(ViewPixel, f32)>> {
        let (Some(s), Some(d)) = (
            scene_desc.objects.get(&object),
            demo_desc.objects.get(&demo_object),
        ) else {
            return vec![None; queries.len()];
        };
        match self.config.method {
            MatchingMethod::TwoStage => match_two_stage(s, d, queries),
            MatchingMethod::Naive => match_naive(scene, s, demo, d, queries),
        }
    }

    /// Tracks each demo view's matched points through the demo; observes its demo frames.
    fn track_demo(
        &self,
        demo: &DemoRecording,
        per_view: &[Vec<([f32; 2], Identity)>],
    ) -> Result<Vec<ObservedFrame>, CorrespondError> {
        let (mut streams, mut tracks): (Vec<Stream>, Vec<Vec<Track>>) = per_view
            .iter()
            .enumerate()
            .map(|(v, points)| Stream::start(&self.trackers, &demo.frames[0], v, points))
            .unzip();
        let mut observed = Vec::with_capacity(demo.keyframes.len());
        for (t, frame) in demo.frames.iter().enumerate() {
            if frame.views.len() != per_view.len() {
                return Err(CorrespondError::BadView {
                    reason: format!(
                        "demo frame {t} has {} views, its first frame {}",
                        frame.views.len(),
                        per_view.len()
                    ),
                });
            }
            if t > 0 {
                for (stream, tracks) in streams.iter_mut().zip(&mut tracks) {
                    *tracks = stream.tracker.step(&frame.views[stream.view]);
                }
            }
            if demo.keyframes.contains(&t) {
                let seg = segment(frame, &self.config.segment)?;
                observed.push(observation(
                    frame,
                    &seg,
                    &streams,
                    &tracks,
                    self.config.object_point_stride,
                ));
            }
        }
        Ok(observed)
    }

    /// Tracks the episode's points into the next scene frame and observes it.
    pub fn observe(&mut self, scene: &RgbdFrame) -> Result<ObservedFrame, CorrespondError> {
        if self.scene.is_empty() {
            return Err(CorrespondError::NoDemo);
        }
        if scene.views.len() != self.scene.len() {
            return Err(CorrespondError::BadView {
                reason: format!(
                    "{} views, the episode started with {}",
                    scene.views.len(),
                    self.scene.len()
                ),
            });
        }
        let seg = segment(scene, &self.config.segment)?;
        let tracks: Vec<Vec<Track>> = self
            .scene
            .iter_mut()
            .map(|s| s.tracker.step(&scene.views[s.view]))
            .collect();
        Ok(observation(
            scene,
            &seg,
            &self.scene,
            &tracks,
            self.config.object_point_stride,
        ))
    }
}
