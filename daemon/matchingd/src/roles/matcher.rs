//! The matcher role: persists pushed demos before acknowledging them, keeps their L = 10 demo
//! frames, runs episode control, and turns every scene frame of an active episode into a keypoint
//! graph. Correspondences come from the simulator's ground truth (`matching = "gt"`) or from
//! RGB-D alone (`two-stage`, `naive`): matched at the first frame of each episode, then tracked.

use std::collections::BTreeMap;

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    DemoFrame, monotonic_nanos,
    services::{SLICE_ALLOCATION, Services, Svc, ipc},
};
use matching_correspond::{
    CorrespondError, GraphConfig, GraphFrame, ObservedFrame, PreparedDemos, build_graph_prepared,
    demo_keyframes,
    real::{DemoRecording, RealConfig, RealCorrespondence, lucas_kanade_factory},
    rgbd::RgbdFrame,
    track::LucasKanadeConfig,
};
use matching_ipc_schema::{
    CloudPoint, DEMO_FRAMES, DEMO_LAST_FRAME, DemoAck, DemoFrameHeader, EpisodeAck, EpisodeControl,
    KeypointFrame, KeypointGraphHeader, MessageHeader, SCHEMA_VERSION, SceneFrameHeader, episode,
    role, services as names, status,
};

use crate::{
    codec::keypoint_graph,
    config::{Config, SimClock},
    demo_store::{DemoWriter, list_demos, read_demo},
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{SliceInbox, event_loop},
    scene::{FrameProblem, observe, rgbd_frame},
};

/// `read` applied to each frame of a demo as a scene frame.
fn each_frame<T>(
    frames: &[DemoFrame],
    read: impl Fn(&SceneFrameHeader, &[CloudPoint]) -> Result<T, FrameProblem>,
) -> anyhow::Result<Vec<T>> {
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            read(
                &matching_client::scene_header(MessageHeader::new(i as u64, f.stamp_nanos), f),
                &f.points,
            )
            .map_err(|p| anyhow::anyhow!("demo frame {i}: {p}"))
        })
        .collect()
}

/// A demo reduced to its demo frames, with their indices.
pub(crate) fn demo_frames(
    frames: &[DemoFrame],
) -> anyhow::Result<(Vec<ObservedFrame>, Vec<usize>)> {
    let observed = each_frame(frames, observe)?;
    let keep = demo_keyframes(&observed, DEMO_FRAMES)?;
    Ok((keep.iter().map(|k| observed[*k].clone()).collect(), keep))
}

/// The RGB-D recording of a demo, for real matching.
pub(crate) fn demo_recording(
    frames: &[DemoFrame],
    keyframes: Vec<usize>,
) -> anyhow::Result<DemoRecording> {
    Ok(DemoRecording {
        frames: each_frame(frames, rgbd_frame)?,
        keyframes,
    })
}

/// The matcher's demos: their demo frames (ground-truth identities) and, for real matching,
/// their RGB-D recordings.
#[derive(Default)]
struct Demos {
    keyframes: BTreeMap<u64, Vec<ObservedFrame>>,
    recordings: BTreeMap<u64, DemoRecording>,
}

impl Demos {
    fn insert(&mut self, id: u64, frames: &[DemoFrame], real: bool) -> anyhow::Result<()> {
        let (kept, indices) = demo_frames(frames)?;
        if real {
            self.recordings.insert(id, demo_recording(frames, indices)?);
        }
        self.keyframes.insert(id, kept);
        Ok(())
    }
}

/// RGB-D correspondences of the active episode.
struct RealEpisode {
    correspondence: RealCorrespondence,
    demos: Vec<DemoRecording>,
    /// Matching has run (on the episode's first usable frame).
    started: bool,
}

impl RealEpisode {
    /// The observation of `frame`: matching on the episode's first frame (the demos' frames
    /// come back in `prepared`), tracking after it.
    fn observe(
        &mut self,
        frame: &RgbdFrame,
        prepared: &mut Option<PreparedDemos>,
    ) -> Result<ObservedFrame, CorrespondError> {
        if self.started {
            return self.correspondence.observe(frame);
        }
        let began = std::time::Instant::now();
        let start = self.correspondence.start(&self.demos, frame)?;
        tracing::info!(
            matches = ?start.matches,
            millis = began.elapsed().as_millis() as u64,
            "matcher: episode matched"
        );
        *prepared = Some(PreparedDemos::new(start.demos));
        self.started = true;
        Ok(start.current)
    }
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let demo_dir = config.data_dir.join("demos");
    let lockstep = config.sim.clock == SimClock::Lockstep;
    // RGB-D matching's method and descriptor; `None` for ground-truth correspondences.
    let rgbd = config
        .matcher
        .method()
        .map(|m| anyhow::Ok((m, config.matcher.load_descriptor()?)))
        .transpose()
        .context("matcher descriptor")?;
    let mut demos = Demos::default();
    for (id, path) in list_demos(&demo_dir)? {
        if let Err(e) = read_demo(&path).and_then(|f| demos.insert(id, &f, rgbd.is_some())) {
            tracing::error!("matcher: skipping demo {}: {e:#}", path.display());
        }
    }
    tracing::info!(
        demos = demos.keyframes.len(),
        dir = %demo_dir.display(),
        matching = %config.matcher.matching,
        "matcher: demos loaded"
    );

    let services = Services::new(&config.instance, "matchingd-matcher")?;
    let demo_server = services
        .reqres_slice::<CloudPoint, DemoFrameHeader, DemoAck>(names::DEMO)?
        .server_builder()
        .create()
        .map_err(|e| ipc("demo server")(&e))?;
    let (_, demo_listener) = services.event(names::DEMO)?;
    let episode_server = services
        .reqres::<EpisodeControl, EpisodeAck>(names::EPISODE)?
        .server_builder()
        .create()
        .map_err(|e| ipc("episode server")(&e))?;
    let (_, episode_listener) = services.event(names::EPISODE)?;
    let episode_state = services.sender::<EpisodeControl>(names::EPISODE_STATE, 4)?;
    let frames =
        SliceInbox::<CloudPoint, SceneFrameHeader>::open(&services, names::SCENE_FRAME, 2)?;
    let graphs = services
        .pubsub_slice::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?
        .publisher_builder()
        .initial_max_slice_len(matching_ipc_schema::GRAPH_FRAMES)
        .allocation_strategy(SLICE_ALLOCATION)
        .create()
        .map_err(|e| ipc("keypoint graph publisher")(&e))?;
    let graph_notifier = services.notifier(names::KEYPOINT_GRAPH)?;
    let mut heart = Heart::new(&services, role::MATCHER)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let demo_guard = waitset
        .attach_notification(&demo_listener)
        .map_err(|e| ipc("attaching demos")(&e))?;
    let episode_guard = waitset
        .attach_notification(&episode_listener)
        .map_err(|e| ipc("attaching episodes")(&e))?;
    let frame_guard = frames.attach(&waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let mut uploads: BTreeMap<u64, DemoWriter> = BTreeMap::new();
    let mut pending: BTreeMap<u64, Vec<DemoFrame>> = BTreeMap::new();
    let mut active: Option<EpisodeControl> = None;
    // The active episode's demos, indexed once at its start.
    let mut prepared: Option<PreparedDemos> = None;
    // The active episode's RGB-D correspondences (real matching only).
    let mut real: Option<RealEpisode> = None;
    let mut sequence = 0u64;

    event_loop(&waitset, |id| {
        if id.has_event_from(&demo_guard) {
            demo_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining demo events")(&e))?;
            while let Some(request) = demo_server
                .receive()
                .map_err(|e| ipc("receiving a demo frame")(&e))?
            {
                let h = *request.user_header();
                let frame = DemoFrame {
                    stamp_nanos: h.scene.header.capture_stamp_nanos,
                    world_from_gripper: h.scene.world_from_gripper,
                    gripper_closed: h.scene.gripper_closed != 0,
                    cameras: h.scene.cameras
                        [..(h.scene.camera_count as usize).min(h.scene.cameras.len())]
                        .to_vec(),
                    points: request.payload().to_vec(),
                    anchor_points: h.scene.anchor_points,
                };
                let mut ack = DemoAck {
                    header: MessageHeader::new(h.header.sequence, monotonic_nanos()),
                    demo_id: h.demo_id,
                    frame_index: h.frame_index,
                    ..DemoAck::default()
                };
                ack.status = if h.header.schema_version != SCHEMA_VERSION {
                    status::BAD_SCHEMA
                } else if observe(&h.scene, &frame.points).is_err() {
                    status::BAD_MESSAGE
                } else {
                    match store_frame(&demo_dir, &mut uploads, &mut pending, h, frame) {
                        Ok(Some(frames)) => {
                            match demos.insert(h.demo_id, &frames, rgbd.is_some()) {
                                Ok(()) => {
                                    ack.persisted = 1;
                                    tracing::info!(
                                        demo = h.demo_id,
                                        frames = frames.len(),
                                        "matcher: demo persisted"
                                    );
                                    status::OK
                                }
                                Err(e) => {
                                    tracing::error!("matcher: demo {}: {e:#}", h.demo_id);
                                    status::BAD_MESSAGE
                                }
                            }
                        }
                        Ok(None) => status::OK,
                        Err(e) => {
                            tracing::error!("matcher: storing demo {}: {e:#}", h.demo_id);
                            status::STORAGE_FAILED
                        }
                    }
                };
                ack.frames_received = pending
                    .get(&h.demo_id)
                    .map(|p| p.len() as u32)
                    .unwrap_or(h.frame_index + 1);
                if ack.status != status::OK {
                    heart.dropped();
                }
                request
                    .loan_uninit()
                    .map_err(|e| ipc("loaning a demo ack")(&e))?
                    .write_payload(ack)
                    .send()
                    .map_err(|e| ipc("sending a demo ack")(&e))?;
            }
        }
        if id.has_event_from(&episode_guard) {
            episode_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining episode events")(&e))?;
            while let Some(request) = episode_server
                .receive()
                .map_err(|e| ipc("receiving an episode command")(&e))?
            {
                let control = *request.payload();
                let ids = &control.demo_ids[..(control.demo_count as usize).min(2)];
                let known = ids.iter().all(|d| demos.keyframes.contains_key(d));
                let code = match control.command {
                    _ if control.header.schema_version != SCHEMA_VERSION => status::BAD_SCHEMA,
                    episode::START if control.demo_count >= 1 && known => {
                        active = Some(control);
                        match &rgbd {
                            Some((method, descriptor)) => {
                                prepared = None;
                                real = Some(RealEpisode {
                                    correspondence: RealCorrespondence::new(
                                        RealConfig {
                                            method: *method,
                                            ..RealConfig::default()
                                        },
                                        descriptor.clone(),
                                        lucas_kanade_factory(LucasKanadeConfig::default()),
                                    ),
                                    demos: ids
                                        .iter()
                                        .filter_map(|d| demos.recordings.get(d).cloned())
                                        .collect(),
                                    started: false,
                                });
                            }
                            None => {
                                prepared = Some(PreparedDemos::new(
                                    ids.iter()
                                        .filter_map(|d| demos.keyframes.get(d).cloned())
                                        .collect(),
                                ));
                            }
                        }
                        status::OK
                    }
                    episode::START => status::UNKNOWN,
                    episode::STOP => {
                        active = None;
                        prepared = None;
                        real = None;
                        status::OK
                    }
                    _ => status::BAD_MESSAGE,
                };
                tracing::info!(
                    episode = control.episode_id,
                    command = control.command,
                    code,
                    "matcher: episode command"
                );
                let ack = EpisodeAck {
                    header: MessageHeader::new(control.header.sequence, monotonic_nanos()),
                    episode_id: control.episode_id,
                    status: code,
                    reserved: 0,
                };
                request
                    .loan_uninit()
                    .map_err(|e| ipc("loaning an episode ack")(&e))?
                    .write_payload(ack)
                    .send()
                    .map_err(|e| ipc("sending an episode ack")(&e))?;
                if code == status::OK {
                    let state = active.unwrap_or(EpisodeControl {
                        command: episode::STOP,
                        ..control
                    });
                    episode_state.send(state)?;
                }
            }
        }
        if id.has_event_from(&frame_guard) {
            frames.drain(|sample| {
                let header = sample.user_header();
                let observed = match &mut real {
                    None => observe(header, sample.payload()).map_err(|p| p.to_string()),
                    Some(episode) => rgbd_frame(header, sample.payload())
                        .map_err(|p| p.to_string())
                        .and_then(|frame| {
                            episode
                                .observe(&frame, &mut prepared)
                                .map_err(|e| format!("correspondences: {e}"))
                        }),
                };
                let graph = match observed {
                    Ok(observed) => {
                        heart.processed();
                        match (active, &prepared) {
                            (Some(control), Some(prepared)) => {
                                match build_graph_prepared(
                                    prepared,
                                    &observed,
                                    &GraphConfig::default(),
                                ) {
                                    Ok(g) => Some((control, observed.stamp_nanos, g)),
                                    Err(e) => {
                                        tracing::debug!("matcher: no graph: {e}");
                                        None
                                    }
                                }
                            }
                            _ => None,
                        }
                    }
                    Err(problem) => {
                        heart.dropped();
                        tracing::warn!(
                            "matcher: scene frame {} dropped: {problem}",
                            header.header.sequence
                        );
                        None
                    }
                };
                let all: Vec<&GraphFrame> = graph
                    .as_ref()
                    .map(|(_, _, g)| keypoint_graph::frames_of(g))
                    .unwrap_or_default();
                // In lockstep the simulator waits for an answer to every frame: a frame without
                // a graph gets an empty one.
                if all.is_empty() && !lockstep {
                    return Ok(());
                }
                let mut out = graphs
                    .loan_slice_uninit(all.len())
                    .map_err(|e| ipc("loaning a keypoint graph")(&e))?;
                sequence += 1;
                let (episode_id, stamp_nanos) = graph.as_ref().map_or(
                    (0, header.header.capture_stamp_nanos),
                    |(control, stamp_nanos, _)| (control.episode_id, *stamp_nanos),
                );
                *out.user_header_mut() = keypoint_graph::encode_header(
                    graph.as_ref().map(|(_, _, g)| g),
                    episode_id,
                    header.header.sequence,
                    MessageHeader::new(sequence, stamp_nanos),
                );
                let out = out.write_from_fn(|i| keypoint_graph::encode_frame(all[i]));
                out.send()
                    .map_err(|e| ipc("sending a keypoint graph")(&e))?;
                graph_notifier
                    .notify()
                    .map_err(|e| ipc("notifying a keypoint graph")(&e))?;
                Ok(())
            })?;
        }
        if id.has_event_from(&heart_guard) {
            heart.set(
                active.map(|a| a.episode_id).unwrap_or(0),
                demos.keyframes.len() as u32,
                0,
            );
            heart.beat()?;
        }
        Ok(())
    })
    .context("matcher role")
}

/// Appends a demo frame to its file; on the last frame, persists the file and returns the demo.
fn store_frame(
    dir: &std::path::Path,
    uploads: &mut BTreeMap<u64, DemoWriter>,
    pending: &mut BTreeMap<u64, Vec<DemoFrame>>,
    header: DemoFrameHeader,
    frame: DemoFrame,
) -> anyhow::Result<Option<Vec<DemoFrame>>> {
    if header.frame_index == 0 {
        uploads.remove(&header.demo_id);
        pending.remove(&header.demo_id);
        uploads.insert(header.demo_id, DemoWriter::create(dir, header.demo_id)?);
    }
    let writer = uploads.get_mut(&header.demo_id).with_context(|| {
        format!(
            "frame {} of demo {} before its frame 0",
            header.frame_index, header.demo_id
        )
    })?;
    writer.append(&frame)?;
    pending.entry(header.demo_id).or_default().push(frame);
    if header.flags & DEMO_LAST_FRAME == 0 {
        return Ok(None);
    }
    let writer = uploads
        .remove(&header.demo_id)
        .context("demo writer vanished")?;
    writer.finish()?;
    Ok(pending.remove(&header.demo_id))
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use matching_correspond::{
        Identity, dense_match::MatchingMethod, descriptor::BuiltinDescriptor,
    };
    use matching_geometry::pose::Vec3;
    use matching_ipc_schema::NO_ANCHOR;

    use super::*;
    use crate::scene::{SimScene, record_demo, sim_renderer, sim_scene};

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

    #[test]
    fn rgbd_matching_and_tracking_follow_the_ground_truth_anchors() {
        let config = Config::default();
        let scene = sim_scene(&config.sim).unwrap();
        let renderer = sim_renderer(&config.sim).unwrap();
        let demo = record_demo(&scene, &renderer, 3).unwrap();
        let live_scene = SimScene {
            spec: scene.spec.clone(),
            reference: scene.live.clone(),
            live: scene.live.clone(),
        };
        let live: Vec<DemoFrame> = record_demo(&live_scene, &renderer, 1)
            .unwrap()
            .into_iter()
            .collect();
        let (_, keyframes) = demo_frames(&demo).unwrap();
        let recording = demo_recording(&demo, keyframes.clone()).unwrap();
        let live_rgbd = demo_recording(&live, vec![0]).unwrap().frames;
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
    }
}
