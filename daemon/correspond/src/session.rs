//! The matcher's session, independent of IPC: the demos it knows, the active episode, and each
//! scene frame turned into a keypoint graph. Correspondences come with the observations (the
//! simulator's ground truth) or from RGB-D alone: matched at the episode's first frame, tracked
//! after it.
//!
//! ```
//! use matching_correspond::{
//!     Identity, ObservedFrame, ObservedPoint,
//!     rgbd::RgbdFrame,
//!     session::{Correspondences, FrameGraph, MatcherDemo, MatcherSession, SceneSource},
//! };
//! use matching_geometry::pose::{Pose3, Vec3};
//!
//! /// A scene source that only has ground-truth observations.
//! struct Observed(ObservedFrame);
//! impl SceneSource for Observed {
//!     type Error = &'static str;
//!     fn observed(&self) -> Result<ObservedFrame, Self::Error> {
//!         Ok(self.0.clone())
//!     }
//!     fn rgbd(&self) -> Result<RgbdFrame, Self::Error> {
//!         Err("no images")
//!     }
//! }
//! let frame = |x: f32, z: f32| {
//!     Observed(ObservedFrame {
//!         world_from_gripper: Pose3::from_translation(Vec3::new(x, 0.0, z)),
//!         gripper_closed: false,
//!         stamp_nanos: 0,
//!         points: (0..40)
//!             .map(|i| ObservedPoint {
//!                 p_in_world: Vec3::new(i as f32 * 0.01, 0.0, 0.0),
//!                 identity: Some(Identity { object: 3, anchor: i }),
//!             })
//!             .collect(),
//!     })
//! };
//! let demo: Vec<Observed> = (0..30).map(|t| frame(t as f32 * 0.01, 0.3)).collect();
//! let mut session = MatcherSession::new(Correspondences::GroundTruth, Default::default());
//! session.add_demo(7, MatcherDemo::new(&demo, 10, false).unwrap());
//! session.start_episode(1, &[7]).unwrap();
//! let FrameGraph::Graph { graph, .. } = session.graph(&frame(0.0, 0.2)).unwrap() else {
//!     panic!("no graph")
//! };
//! assert_eq!(graph.demos[0].len(), 10);
//! ```

use std::{collections::BTreeMap, sync::Arc, time::Instant};

use crate::{
    CorrespondError, GraphConfig, KeypointGraph, ObservedFrame, PreparedDemos,
    build_graph_prepared, demo_keyframes,
    descriptor::DenseDescriptor,
    real::{DemoRecording, RealConfig, RealCorrespondence, TrackerFactory},
    rgbd::RgbdFrame,
};

/// A scene frame as the session reads it: the observation with ground-truth identities, or the
/// RGB-D images, whichever the correspondences need.
pub trait SceneSource {
    /// Why a frame cannot be read.
    type Error: std::fmt::Display;
    /// The observation, with identities where the source has them.
    fn observed(&self) -> Result<ObservedFrame, Self::Error>;
    /// The RGB-D views.
    fn rgbd(&self) -> Result<RgbdFrame, Self::Error>;
}

/// Where correspondences come from.
#[derive(Clone)]
pub enum Correspondences {
    /// With the observations (the simulator's ground-truth identities).
    GroundTruth,
    /// From RGB-D alone: matched at each episode's first frame, then tracked.
    Rgbd {
        /// Matching method, query counts, segmentation.
        config: RealConfig,
        /// The dense descriptor.
        descriptor: Arc<dyn DenseDescriptor>,
        /// One point tracker per camera stream.
        trackers: TrackerFactory,
    },
}

/// A demonstration as the session keeps it.
#[derive(Debug, Clone)]
pub struct MatcherDemo {
    /// Its L demo frames, observed.
    pub keyframes: Vec<ObservedFrame>,
    /// Its RGB-D recording, for RGB-D correspondences.
    pub recording: Option<DemoRecording>,
}

/// Why a frame gave no graph.
#[derive(Debug, thiserror::Error)]
pub enum FrameError<E: std::fmt::Display> {
    /// Frame `index` of a demo (0 for a scene frame) cannot be read.
    #[error("frame {index}: {error}")]
    Unreadable {
        /// The frame's index.
        index: usize,
        /// Why.
        error: E,
    },
    /// Keyframe selection, matching or tracking failed.
    #[error("correspondences: {0}")]
    Correspondence(#[from] CorrespondError),
}

/// Why an episode cannot start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpisodeError {
    /// The episode names no demo.
    #[error("an episode names at least one demo")]
    NoDemo,
    /// A demo the session does not have.
    #[error("demo {0} is not known")]
    UnknownDemo(u64),
    /// RGB-D correspondences with a demo stored without its images.
    #[error("demo {0} has no RGB-D recording")]
    NoRecording(u64),
}

/// What a scene frame gave.
#[derive(Debug)]
pub enum FrameGraph {
    /// No episode is active (the frame is not read).
    NoEpisode,
    /// The frame shares too little with the demos for a graph.
    NoGraph(CorrespondError),
    /// The frame's keypoint graph.
    Graph {
        /// The graph (boxed: it is large beside the other outcomes).
        graph: Box<KeypointGraph>,
        /// The frame's capture stamp, nanoseconds.
        stamp_nanos: u64,
    },
}

impl MatcherDemo {
    /// A demo from its recorded frames, in order: reduced to `demo_frames` demo frames (METHOD.md:
    /// L = 10), and, with `rgbd`, kept as an RGB-D recording too.
    pub fn new<S: SceneSource>(
        frames: &[S],
        demo_frames: usize,
        rgbd: bool,
    ) -> Result<Self, FrameError<S::Error>> {
        let observed = read_each(frames, S::observed)?;
        let keep = demo_keyframes(&observed, demo_frames)?;
        let recording = rgbd
            .then(|| {
                Ok::<_, FrameError<S::Error>>(DemoRecording {
                    frames: read_each(frames, S::rgbd)?,
                    keyframes: keep.clone(),
                })
            })
            .transpose()?;
        Ok(Self {
            keyframes: keep.iter().map(|k| observed[*k].clone()).collect(),
            recording,
        })
    }
}

/// `read` applied to each of `frames`, the first failure naming its frame's index.
fn read_each<S: SceneSource, T>(
    frames: &[S],
    read: impl Fn(&S) -> Result<T, S::Error>,
) -> Result<Vec<T>, FrameError<S::Error>> {
    frames
        .iter()
        .enumerate()
        .map(|(index, f)| read(f).map_err(|error| FrameError::Unreadable { index, error }))
        .collect()
}

/// The active episode's correspondence state.
enum EpisodeState {
    /// Ground truth: the demos indexed once.
    GroundTruth(PreparedDemos),
    /// RGB-D: the demos' recordings until the first frame is matched, then the demos observed
    /// with the matched identities.
    Rgbd {
        correspondence: RealCorrespondence,
        demos: Vec<DemoRecording>,
        prepared: Option<PreparedDemos>,
    },
}

/// The active episode.
struct Episode {
    id: u64,
    state: EpisodeState,
}

/// The matcher's demos and its active episode.
pub struct MatcherSession {
    correspondences: Correspondences,
    graph: GraphConfig,
    demos: BTreeMap<u64, MatcherDemo>,
    episode: Option<Episode>,
}

impl MatcherSession {
    /// A session without demos or episode.
    pub fn new(correspondences: Correspondences, graph: GraphConfig) -> Self {
        Self {
            correspondences,
            graph,
            demos: BTreeMap::new(),
            episode: None,
        }
    }

    /// Whether demos must keep their RGB-D recordings ([`MatcherDemo::new`]'s `rgbd`).
    pub fn wants_recordings(&self) -> bool {
        matches!(self.correspondences, Correspondences::Rgbd { .. })
    }

    /// Adds (or replaces) demo `id`.
    pub fn add_demo(&mut self, id: u64, demo: MatcherDemo) {
        self.demos.insert(id, demo);
    }

    /// Lets demo `id` go (an active episode keeps its own copy of what it uses); whether the
    /// session had it.
    pub fn remove_demo(&mut self, id: u64) -> bool {
        self.demos.remove(&id).is_some()
    }

    /// Whether the session has demo `id`.
    pub fn has_demo(&self, id: u64) -> bool {
        self.demos.contains_key(&id)
    }

    /// The number of demos.
    pub fn demo_count(&self) -> usize {
        self.demos.len()
    }

    /// The active episode's id.
    pub fn episode(&self) -> Option<u64> {
        self.episode.as_ref().map(|e| e.id)
    }

    /// Starts episode `id` on `demo_ids`, ending any active one; on an error the active episode
    /// is left as it was.
    pub fn start_episode(&mut self, id: u64, demo_ids: &[u64]) -> Result<(), EpisodeError> {
        if demo_ids.is_empty() {
            return Err(EpisodeError::NoDemo);
        }
        let demos = demo_ids
            .iter()
            .map(|d| self.demos.get(d).ok_or(EpisodeError::UnknownDemo(*d)))
            .collect::<Result<Vec<_>, _>>()?;
        let state = match &self.correspondences {
            Correspondences::GroundTruth => EpisodeState::GroundTruth(PreparedDemos::new(
                demos.iter().map(|d| d.keyframes.clone()).collect(),
            )),
            Correspondences::Rgbd {
                config,
                descriptor,
                trackers,
            } => EpisodeState::Rgbd {
                correspondence: RealCorrespondence::new(
                    *config,
                    descriptor.clone(),
                    trackers.clone(),
                ),
                demos: demo_ids
                    .iter()
                    .zip(&demos)
                    .map(|(id, d)| d.recording.clone().ok_or(EpisodeError::NoRecording(*id)))
                    .collect::<Result<_, _>>()?,
                prepared: None,
            },
        };
        self.episode = Some(Episode { id, state });
        Ok(())
    }

    /// Whether the next scene frame is matched against the demos (RGB-D correspondences, no
    /// frame of the episode matched yet): the slow step, seconds on a slow descriptor.
    pub fn matches_next_frame(&self) -> bool {
        matches!(
            self.episode.as_ref().map(|e| &e.state),
            Some(EpisodeState::Rgbd { prepared: None, .. })
        )
    }

    /// Ends the active episode, if any.
    pub fn stop_episode(&mut self) {
        self.episode = None;
    }

    /// The keypoint graph of scene frame `frame` in the active episode. Under RGB-D
    /// correspondences the episode's first frame that matches starts tracking; a frame that
    /// fails matching leaves the next one to try again.
    pub fn graph<S: SceneSource>(&mut self, frame: &S) -> Result<FrameGraph, FrameError<S::Error>> {
        let unreadable = |error| FrameError::Unreadable { index: 0, error };
        let Some(episode) = &mut self.episode else {
            return Ok(FrameGraph::NoEpisode);
        };
        let (prepared, current) = match &mut episode.state {
            EpisodeState::GroundTruth(prepared) => {
                (&*prepared, frame.observed().map_err(unreadable)?)
            }
            EpisodeState::Rgbd {
                correspondence,
                demos,
                prepared,
            } => {
                let rgbd = frame.rgbd().map_err(unreadable)?;
                match prepared {
                    Some(prepared) => (&*prepared, correspondence.observe(&rgbd)?),
                    None => {
                        let began = Instant::now();
                        let start = correspondence.start(demos, &rgbd)?;
                        tracing::info!(
                            episode = episode.id,
                            matches = ?start.matches,
                            millis = began.elapsed().as_millis() as u64,
                            "matcher: episode matched"
                        );
                        demos.clear();
                        (
                            &*prepared.insert(PreparedDemos::new(start.demos)),
                            start.current,
                        )
                    }
                }
            }
        };
        Ok(
            match build_graph_prepared(prepared, &current, &self.graph) {
                Ok(graph) => FrameGraph::Graph {
                    graph: Box::new(graph),
                    stamp_nanos: current.stamp_nanos,
                },
                Err(e) => FrameGraph::NoGraph(e),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::{Pose3, Vec3};

    use super::*;
    use crate::{Identity, ObservedPoint, SCENE_NODES};

    /// Demo frames per demo (METHOD.md: L = 10).
    const DEMO_FRAMES: usize = 10;

    /// A ground-truth-only source; `None` stands for an unreadable frame.
    struct Source(Option<ObservedFrame>);

    impl SceneSource for Source {
        type Error = &'static str;
        fn observed(&self) -> Result<ObservedFrame, Self::Error> {
            self.0.clone().ok_or("unreadable")
        }
        fn rgbd(&self) -> Result<RgbdFrame, Self::Error> {
            Err("no images")
        }
    }

    /// A frame with the gripper at `gripper` and anchors `anchors` of object 3 on a line,
    /// shifted by `shift` along x.
    fn frame(gripper: Vec3, anchors: std::ops::Range<u32>, shift: f32) -> Source {
        Source(Some(ObservedFrame {
            world_from_gripper: Pose3::from_translation(gripper),
            gripper_closed: gripper.x > 0.15,
            stamp_nanos: 42,
            points: anchors
                .map(|i| ObservedPoint {
                    p_in_world: Vec3::new(i as f32 * 0.01 + shift, 0.0, 0.0),
                    identity: Some(Identity {
                        object: 3,
                        anchor: i,
                    }),
                })
                .collect(),
        }))
    }

    fn demo(anchors: std::ops::Range<u32>) -> MatcherDemo {
        let frames: Vec<Source> = (0..30)
            .map(|t| frame(Vec3::new(t as f32 * 0.01, 0.0, 0.3), anchors.clone(), 0.0))
            .collect();
        MatcherDemo::new(&frames, DEMO_FRAMES, false).unwrap()
    }

    fn session() -> MatcherSession {
        let mut session = MatcherSession::new(Correspondences::GroundTruth, GraphConfig::default());
        session.add_demo(1, demo(0..40));
        session.add_demo(2, demo(0..40));
        session
    }

    #[test]
    fn a_demo_is_reduced_to_its_demo_frames() {
        let d = demo(0..40);
        assert_eq!(d.keyframes.len(), DEMO_FRAMES);
        assert!(d.recording.is_none());
        let unreadable = [frame(Vec3::ZERO, 0..4, 0.0), Source(None)];
        assert!(matches!(
            MatcherDemo::new(&unreadable, DEMO_FRAMES, false),
            Err(FrameError::Unreadable { index: 1, .. })
        ));
    }

    #[test]
    fn frames_give_graphs_only_inside_an_episode() {
        let mut session = session();
        let now = frame(Vec3::new(0.0, 0.0, 0.2), 0..40, 0.1);
        assert!(matches!(session.graph(&now), Ok(FrameGraph::NoEpisode)));
        session.start_episode(5, &[1, 2]).unwrap();
        assert_eq!(session.episode(), Some(5));
        assert!(
            !session.matches_next_frame(),
            "ground truth needs no matching"
        );
        let Ok(FrameGraph::Graph { graph, stamp_nanos }) = session.graph(&now) else {
            panic!("no graph in the episode");
        };
        assert_eq!(stamp_nanos, 42);
        assert_eq!(graph.demos.len(), 2);
        assert!(graph.current.nodes.iter().all(|n| n.is_some()));
        assert_eq!(graph.identities.len(), SCENE_NODES);
        session.stop_episode();
        assert_eq!(session.episode(), None);
        assert!(matches!(session.graph(&now), Ok(FrameGraph::NoEpisode)));
    }

    #[test]
    fn an_episode_on_unknown_or_no_demos_does_not_start_nor_end_the_active_one() {
        let mut session = session();
        session.start_episode(5, &[1]).unwrap();
        assert_eq!(
            session.start_episode(6, &[1, 9]),
            Err(EpisodeError::UnknownDemo(9))
        );
        assert_eq!(session.start_episode(6, &[]), Err(EpisodeError::NoDemo));
        assert_eq!(session.episode(), Some(5));
    }

    #[test]
    fn a_frame_without_shared_points_gives_no_graph_and_an_unreadable_one_an_error() {
        let mut session = session();
        session.start_episode(5, &[1]).unwrap();
        let elsewhere = frame(Vec3::ZERO, 100..140, 0.0);
        assert!(matches!(
            session.graph(&elsewhere),
            Ok(FrameGraph::NoGraph(
                CorrespondError::NoCorrespondence { .. }
            ))
        ));
        assert!(matches!(
            session.graph(&Source(None)),
            Err(FrameError::Unreadable { index: 0, .. })
        ));
    }

    #[test]
    fn rgbd_correspondences_need_the_demos_recordings() {
        let mut session = MatcherSession::new(
            Correspondences::Rgbd {
                config: RealConfig::default(),
                descriptor: Arc::new(crate::descriptor::BuiltinDescriptor::embedded().unwrap()),
                trackers: crate::real::lucas_kanade_factory(Default::default()),
            },
            GraphConfig::default(),
        );
        assert!(session.wants_recordings());
        session.add_demo(1, demo(0..40));
        assert_eq!(
            session.start_episode(5, &[1]),
            Err(EpisodeError::NoRecording(1))
        );
        assert_eq!(session.episode(), None);
    }
}
