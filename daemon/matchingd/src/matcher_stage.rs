//! The matcher's stage, IPC-free: its [`MatcherSession`] with the demos persisted under the
//! data dir (at most `matcher.loaded-demos` of them held in memory, the least recently used let
//! go and read from disk again when an episode names it), the demo-upload protocol (a demo is
//! persisted before its last frame is acknowledged), episode commands (recorded in the data dir
//! so a restarted matcher rejoins the episode), and scene frame → keypoint graph. The matcher
//! role (`roles::matcher`) hands it the decoded messages and publishes what it answers.

use std::path::{Path, PathBuf};

use anyhow::Context;
use matching_correspond::{
    GraphConfig, KeypointGraph,
    session::{EpisodeError, FrameGraph, MatcherSession},
};
use matching_ipc_schema::status;

use crate::{
    codec::{
        Rejection,
        demo::{DemoAnswer, DemoFramePush},
        episode::EpisodeCommand,
        scene_frame::SceneFrame,
    },
    config::Config,
    demo_store::{DemoUploads, UploadError, demo_path, list_demos, read_demo, remove_partials},
    episode_store::{self, ActiveEpisode},
    scene::matcher_demo,
};

/// Hands the memory an upload freed back to the system: a demo's frames are held whole until it
/// is persisted (~70 MB for 50 frames of three cameras), and glibc keeps most of such a peak
/// in the process after it is freed (heaptrack of a soak: the live heap flat between uploads,
/// the resident set growing by each one). `malloc_trim` releases the free pages of every arena.
fn return_freed_memory() {
    #[cfg(target_env = "gnu")]
    {
        let started = std::time::Instant::now();
        // SAFETY: malloc_trim(3) only returns free heap memory; it takes no pointers.
        #[allow(unsafe_code)]
        let released = unsafe { libc::malloc_trim(0) } == 1;
        tracing::debug!(
            released,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "matcher: freed memory handed back"
        );
    }
}

/// The matcher's session and the state of its uploads.
pub struct MatcherStage {
    session: MatcherSession,
    uploads: DemoUploads,
    demo_dir: PathBuf,
    data_dir: PathBuf,
    /// The demos the session holds, least recently used first.
    held: Vec<u64>,
    /// How many it may hold (`matcher.loaded-demos`).
    hold_limit: usize,
}

impl MatcherStage {
    /// The stage of `config`: unfinished uploads of an earlier run removed, the most recently
    /// written `matcher.loaded-demos` of the persisted demos loaded (one that does not load is
    /// skipped with an error), and `rejoining`, the episode a previous matcher left running
    /// (`episode_store::load`), rejoined.
    pub fn open(config: &Config, rejoining: Option<&ActiveEpisode>) -> anyhow::Result<Self> {
        let demo_dir = config.data_dir.join("demos");
        let orphans = remove_partials(&demo_dir);
        if orphans > 0 {
            tracing::warn!(
                orphans,
                "matcher: removed unfinished demo uploads of an earlier run"
            );
        }
        let session = MatcherSession::new(
            config
                .matcher
                .correspondences()
                .context("matcher descriptor")?,
            GraphConfig::default(),
        );
        // The most recently written demos first into memory; the others are read when needed.
        let mut persisted = list_demos(&demo_dir)?;
        persisted.sort_by_key(|(id, path)| (modified(path), *id));
        let skip = persisted.len().saturating_sub(config.matcher.loaded_demos);
        let mut stage = Self {
            session,
            uploads: DemoUploads::new(config.matcher.upload_limits()),
            demo_dir,
            data_dir: config.data_dir.clone(),
            held: Vec::new(),
            hold_limit: config.matcher.loaded_demos,
        };
        for (id, path) in &persisted[skip..] {
            match stage.read(path) {
                Ok(demo) => stage.hold(*id, demo, &[]),
                Err(e) => tracing::error!("matcher: skipping demo {}: {e:#}", path.display()),
            }
        }
        tracing::info!(
            demos = persisted.len(),
            held = stage.held.len(),
            dir = %stage.demo_dir.display(),
            matching = %config.matcher.matching,
            "matcher: demos loaded"
        );
        // Restarted mid-episode: the episode goes on, matched again on its next frame.
        if let Some(active) = rejoining {
            match stage.start(active.episode_id, &active.demo_ids) {
                Ok(()) => tracing::info!(
                    episode = active.episode_id,
                    "matcher: rejoining the running episode"
                ),
                Err(e) => {
                    tracing::error!("matcher: cannot rejoin episode {}: {e}", active.episode_id)
                }
            }
        }
        Ok(stage)
    }

    /// Reads and prepares the persisted demo at `path`.
    fn read(&self, path: &Path) -> anyhow::Result<matching_correspond::session::MatcherDemo> {
        read_demo(path).and_then(|f| matcher_demo(&f, self.session.wants_recordings()))
    }

    /// Holds demo `id` as the most recently used, letting the least recently used others go
    /// beyond the limit (never one of `keep`).
    fn hold(&mut self, id: u64, demo: matching_correspond::session::MatcherDemo, keep: &[u64]) {
        self.session.add_demo(id, demo);
        self.used(id);
        while self.held.len() > self.hold_limit {
            let Some(at) = self.held.iter().position(|h| !keep.contains(h) && *h != id) else {
                break;
            };
            let gone = self.held.remove(at);
            self.session.remove_demo(gone);
            tracing::debug!(
                demo = gone,
                "matcher: demo let go from memory (still persisted)"
            );
        }
    }

    /// Marks demo `id` (held) as the most recently used.
    fn used(&mut self, id: u64) {
        self.held.retain(|h| *h != id);
        self.held.push(id);
    }

    /// Whether starting `command`'s episode reads demos from disk (held no longer): a slow step.
    pub fn reads_demos(&self, command: &Result<EpisodeCommand, Rejection>) -> bool {
        matches!(command, Ok(EpisodeCommand::Start { demo_ids, .. })
            if demo_ids.iter().any(|d| !self.session.has_demo(*d)
                && demo_path(&self.demo_dir, *d).is_file()))
    }

    /// Starts episode `episode_id` on `demo_ids`, reading first those no longer held.
    fn start(&mut self, episode_id: u64, demo_ids: &[u64]) -> Result<(), EpisodeError> {
        let mut read = false;
        for &id in demo_ids {
            if self.session.has_demo(id) {
                self.used(id);
                continue;
            }
            let path = demo_path(&self.demo_dir, id);
            if !path.is_file() {
                continue;
            }
            read = true;
            match self.read(&path) {
                Ok(demo) => {
                    tracing::info!(demo = id, "matcher: demo read from disk again");
                    self.hold(id, demo, demo_ids);
                }
                Err(e) => tracing::error!("matcher: demo {}: {e:#}", path.display()),
            }
        }
        if read {
            return_freed_memory();
        }
        self.session.start_episode(episode_id, demo_ids)
    }

    /// The running episode.
    pub fn episode(&self) -> Option<u64> {
        self.session.episode()
    }

    /// Whether the next scene frame is matched against the demos (the slow step of RGB-D
    /// correspondences, see [`MatcherSession::matches_next_frame`]).
    pub fn matches_next_frame(&self) -> bool {
        self.session.matches_next_frame()
    }

    /// Demos the session holds.
    pub fn demo_count(&self) -> usize {
        self.session.demo_count()
    }

    /// Drops uploads that stalled (see [`DemoUploads::expire`]).
    pub fn expire_uploads(&mut self, now: std::time::Instant) {
        self.uploads.expire(now);
    }

    /// Takes one pushed demo frame (`Err`: the codec refused it); on the demo's last frame
    /// persists the demo and adds it to the session.
    pub fn demo_frame(&mut self, push: Result<DemoFramePush, Rejection>) -> DemoAnswer {
        let push = match push {
            Ok(push) => push,
            Err(rejection) => {
                return DemoAnswer {
                    status: match rejection {
                        Rejection::UnknownVersion(_) => status::BAD_SCHEMA,
                        _ => status::BAD_MESSAGE,
                    },
                    persisted: false,
                    frames_received: 0,
                };
            }
        };
        let (demo_id, index) = (push.demo_id, push.frame_index);
        let stored = self
            .uploads
            .append(&self.demo_dir, demo_id, index, push.last, push.frame);
        let answer = |status, persisted| DemoAnswer {
            status,
            persisted,
            frames_received: self
                .uploads
                .received(demo_id)
                .map_or(index.saturating_add(1), |n| n as u32),
        };
        let frames = match stored {
            Ok(None) => return answer(status::OK, false),
            Ok(Some(frames)) => frames,
            Err(e @ UploadError::TooManyFrames { .. }) => {
                tracing::error!("matcher: {e}");
                return answer(status::TOO_LARGE, false);
            }
            Err(e @ UploadError::NotStarted { .. }) => {
                tracing::warn!("matcher: {e}");
                return answer(status::BAD_MESSAGE, false);
            }
            Err(e) => {
                tracing::error!("matcher: storing demo {demo_id}: {e:#}");
                return answer(status::STORAGE_FAILED, false);
            }
        };
        let prepared = matcher_demo(&frames, self.session.wants_recordings());
        let count = frames.len();
        drop(frames);
        let reply = match prepared {
            Ok(demo) => {
                let persisted = answer(status::OK, true);
                self.hold(demo_id, demo, &[]);
                tracing::info!(demo = demo_id, frames = count, "matcher: demo persisted");
                persisted
            }
            Err(e) => {
                tracing::error!("matcher: demo {demo_id}: {e:#}");
                answer(status::BAD_MESSAGE, false)
            }
        };
        return_freed_memory();
        reply
    }

    /// Applies an episode command (`Err`: the codec refused it) and records the active episode
    /// for a restarted matcher; returns the acknowledgement's status.
    pub fn episode_command(&mut self, command: &Result<EpisodeCommand, Rejection>) -> u32 {
        match command {
            Err(Rejection::UnknownVersion(_)) => status::BAD_SCHEMA,
            Err(_) => status::BAD_MESSAGE,
            Ok(EpisodeCommand::Start {
                episode_id,
                demo_ids,
            }) => match self.start(*episode_id, demo_ids) {
                Ok(()) => {
                    let active = ActiveEpisode {
                        episode_id: *episode_id,
                        demo_ids: demo_ids.clone(),
                    };
                    if let Err(e) = episode_store::persist(&self.data_dir, &active) {
                        tracing::error!(
                            "matcher: episode {episode_id} runs, but a restarted role cannot rejoin it: {e:#}"
                        );
                    }
                    status::OK
                }
                Err(e @ (EpisodeError::NoDemo | EpisodeError::UnknownDemo(_))) => {
                    tracing::warn!("matcher: episode {episode_id} not started: {e}");
                    status::UNKNOWN
                }
                Err(e @ EpisodeError::NoRecording(_)) => {
                    tracing::error!("matcher: episode {episode_id} not started: {e}");
                    status::BAD_MESSAGE
                }
            },
            Ok(EpisodeCommand::Stop { .. }) => {
                self.session.stop_episode();
                if let Err(e) = episode_store::clear(&self.data_dir) {
                    tracing::error!("matcher: {e:#}");
                }
                status::OK
            }
        }
    }

    /// The keypoint graph of a checked scene frame and its stamp, or `Ok(None)` when there is
    /// none for it (no episode, or the frame shares too little with the demos); `Err` when the
    /// matching library refuses the frame.
    pub fn graph(
        &mut self,
        frame: &SceneFrame,
    ) -> anyhow::Result<Option<(Box<KeypointGraph>, u64)>> {
        match self.session.graph(frame)? {
            FrameGraph::Graph { graph, stamp_nanos } => Ok(Some((graph, stamp_nanos))),
            FrameGraph::NoEpisode => Ok(None),
            FrameGraph::NoGraph(e) => {
                tracing::debug!("matcher: no graph: {e}");
                Ok(None)
            }
        }
    }
}

/// When the file at `path` was last written (the epoch when unknown).
fn modified(path: &Path) -> std::time::SystemTime {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .unwrap_or(std::time::UNIX_EPOCH)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use matching_correspond::{
        Identity, ObservedFrame,
        dense_match::MatchingMethod,
        descriptor::BuiltinDescriptor,
        real::{RealConfig, RealCorrespondence, lucas_kanade_factory},
        track::LucasKanadeConfig,
    };
    use matching_geometry::pose::Vec3;
    use matching_ipc_schema::NO_ANCHOR;

    use matching_client::DemoFrame;

    use super::*;
    use crate::scene::{matcher_demo, record_demo, rgbd_frames};

    /// The ground-truth anchors a frame carries: (object, anchor) → observed position.
    fn anchors(frame: &DemoFrame) -> HashMap<(u8, u32), Vec3> {
        frame.points[frame.points.len() - frame.anchor_points as usize..]
            .iter()
            .filter(|p| p.valid == 1 && p.anchor != NO_ANCHOR)
            .map(|p| ((p.object_id, p.anchor), Vec3::from(p.position_in_world)))
            .collect()
    }

    /// The ground-truth anchor nearest each identified point of `observed` (within 1 cm).
    fn nearest_anchor(
        observed: &ObservedFrame,
        truth: &HashMap<(u8, u32), Vec3>,
    ) -> HashMap<Identity, (u8, u32)> {
        observed
            .points
            .iter()
            .filter_map(|p| {
                let id = p.identity?;
                let (key, d) = truth
                    .iter()
                    .map(|(k, q)| (*k, (*q - p.p_in_world).length()))
                    .min_by(|a, b| a.1.total_cmp(&b.1))?;
                (d < 0.01).then_some((id, key))
            })
            .collect()
    }

    /// Share of `observed`'s identified points within 2 cm of the ground-truth anchor their
    /// identity stands for (`stands_for`), among those whose anchor `truth` sees.
    fn share_right(
        observed: &ObservedFrame,
        stands_for: &HashMap<Identity, (u8, u32)>,
        truth: &HashMap<(u8, u32), Vec3>,
    ) -> (f32, usize) {
        let (mut right, mut scored) = (0usize, 0usize);
        for p in &observed.points {
            let Some(anchor) = p.identity.and_then(|id| stands_for.get(&id)) else {
                continue;
            };
            let Some(q) = truth.get(anchor) else { continue };
            scored += 1;
            right += usize::from((*q - p.p_in_world).length() < 0.02);
        }
        (right as f32 / scored.max(1) as f32, scored)
    }

    /// Pushes `frames` as demo `id`; the answer to its last frame.
    fn push(stage: &mut MatcherStage, id: u64, frames: &[DemoFrame]) -> DemoAnswer {
        let mut answer = None;
        for (i, frame) in frames.iter().enumerate() {
            answer = Some(stage.demo_frame(Ok(DemoFramePush {
                demo_id: id,
                frame_index: i as u32,
                last: i + 1 == frames.len(),
                frame: frame.clone(),
            })));
        }
        answer.unwrap()
    }

    #[test]
    fn demos_beyond_the_limit_leave_memory_and_are_read_again_when_an_episode_names_them() {
        let dir = tempfile::tempdir().unwrap();
        let config = Config {
            data_dir: dir.path().to_path_buf(),
            matcher: crate::config::MatcherConfig {
                loaded_demos: 2,
                ..Default::default()
            },
            ..Config::default()
        };
        let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario).unwrap();
        let renderer = matching_sim::scenario::renderer(&config.sim.scenario).unwrap();
        let frames = record_demo(&scene, &renderer, 12, true).unwrap();
        let mut stage = MatcherStage::open(&config, None).unwrap();
        for id in 1..=3 {
            assert!(push(&mut stage, id, &frames).persisted);
        }
        // Three persisted, two held: demo 1, the least recently used, was let go.
        assert_eq!(stage.demo_count(), 2);
        let start = |episode_id, demo_ids: Vec<u64>| {
            Ok(EpisodeCommand::Start {
                episode_id,
                demo_ids,
            })
        };
        assert!(stage.reads_demos(&start(5, vec![1])));
        assert!(!stage.reads_demos(&start(5, vec![2, 3])));
        assert!(
            !stage.reads_demos(&start(5, vec![4])),
            "not persisted: nothing to read"
        );
        assert_eq!(stage.episode_command(&start(5, vec![1, 3])), status::OK);
        assert_eq!(stage.episode(), Some(5));
        // Demo 1 read again, demo 2 (now the least recently used, not in the episode) let go.
        assert_eq!(stage.demo_count(), 2);
        assert!(stage.reads_demos(&start(6, vec![2])));
        assert!(!stage.reads_demos(&start(6, vec![1, 3])));
        // An unknown demo is refused as before.
        assert_eq!(stage.episode_command(&start(7, vec![9])), status::UNKNOWN);
        // A restarted matcher holds the two most recently written ones.
        drop(stage);
        std::thread::sleep(std::time::Duration::from_millis(20));
        let newest = crate::demo_store::demo_path(&dir.path().join("demos"), 1);
        std::fs::File::options()
            .append(true)
            .open(&newest)
            .unwrap()
            .set_modified(std::time::SystemTime::now())
            .unwrap();
        let stage = MatcherStage::open(&config, None).unwrap();
        assert_eq!(stage.demo_count(), 2);
        assert!(!stage.reads_demos(&start(8, vec![1, 3])));
        assert!(stage.reads_demos(&start(8, vec![2])));
    }

    #[test]
    fn rgbd_matching_and_tracking_follow_the_ground_truth_anchors() {
        let config = Config::default();
        let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario).unwrap();
        let renderer = matching_sim::scenario::renderer(&config.sim.scenario).unwrap();
        let demo = record_demo(&scene, &renderer, 3, true).unwrap();
        let live_scene = scene.in_live_layout();
        let live: Vec<DemoFrame> = record_demo(&live_scene, &renderer, 1, true)
            .unwrap()
            .into_iter()
            .collect();
        let recording = matcher_demo(&demo, true).unwrap().recording.unwrap();
        let keyframes = recording.keyframes.clone();
        let live_rgbd = rgbd_frames(&live).unwrap();
        let mut real = RealCorrespondence::new(
            RealConfig {
                method: MatchingMethod::TwoStage,
                ..RealConfig::default()
            },
            std::sync::Arc::new(BuiltinDescriptor::embedded().unwrap()),
            lucas_kanade_factory(LucasKanadeConfig::default()),
        );
        let start = real.start(&[recording], &live_rgbd[0]).unwrap();
        assert!(start.matches[0] > 200, "matches {:?}", start.matches);
        // Each identity stands for the anchor nearest its scene point at the start.
        let stands_for = nearest_anchor(&start.current, &anchors(&live[0]));
        assert!(
            stands_for.len() > 100,
            "{} identities near anchors",
            stands_for.len()
        );
        // Inter-scene: the demo's first frame against the scene.
        let (matched, scored) = share_right(&start.demos[0][0], &stands_for, &anchors(&demo[0]));
        eprintln!("episode start: {matched:.3} of {scored} matches within 2 cm");
        assert!(scored > 100 && matched > 0.4, "{matched} of {scored}");
        // Intra-scene, demo side: each tracked point against the demo anchor it started on.
        let demo_stands_for = nearest_anchor(&start.demos[0][0], &anchors(&demo[0]));
        for (k, observed) in start.demos[0].iter().enumerate().skip(1) {
            let (share, scored) =
                share_right(observed, &demo_stands_for, &anchors(&demo[keyframes[k]]));
            eprintln!(
                "demo frame {k} (recorded frame {}): {share:.3} of {scored} tracked points within 2 cm",
                keyframes[k]
            );
            assert!(
                scored < 100 || share > 0.75,
                "demo frame {k}: {share} of {scored}"
            );
        }
        // Intra-scene, scene side: tracked through the live frames.
        let mut last = start.current;
        for frame in &live_rgbd[1..] {
            last = real.observe(frame).unwrap();
        }
        let (tracked, scored) = share_right(&last, &stands_for, &anchors(&live[live.len() - 1]));
        eprintln!(
            "after {} live frames: {tracked:.3} of {scored} tracked points within 2 cm",
            live.len() - 1
        );
        assert!(scored > 100 && tracked > 0.7, "{tracked} of {scored}");

        // The session: the episode's first frame is the slow step (matched), later ones tracked.
        let mut session = MatcherSession::new(
            matching_correspond::session::Correspondences::Rgbd {
                config: RealConfig {
                    method: MatchingMethod::TwoStage,
                    ..RealConfig::default()
                },
                descriptor: std::sync::Arc::new(BuiltinDescriptor::embedded().unwrap()),
                trackers: lucas_kanade_factory(LucasKanadeConfig::default()),
            },
            GraphConfig::default(),
        );
        session.add_demo(1, matcher_demo(&demo, true).unwrap());
        assert!(!session.matches_next_frame(), "no episode yet");
        session.start_episode(2, &[1]).unwrap();
        let headers = crate::scene::demo_headers(&live);
        let live_frames = crate::scene::decode_all(&headers, &live).unwrap();
        for (i, frame) in live_frames.iter().take(2).enumerate() {
            assert_eq!(session.matches_next_frame(), i == 0, "frame {i}");
            assert!(matches!(session.graph(frame), Ok(FrameGraph::Graph { .. })));
        }
        session.stop_episode();
        assert!(!session.matches_next_frame());
    }
}
