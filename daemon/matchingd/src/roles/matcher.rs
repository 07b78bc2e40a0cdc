//! The matcher role: persists pushed demos before acknowledging them, hands them and the
//! episode commands to its [`MatcherSession`], and publishes the session's keypoint graph of
//! every scene frame. Correspondences come from the simulator's ground truth (`matching = "gt"`)
//! or from RGB-D alone (`two-stage`, `naive`).

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    DemoFrame, monotonic_nanos,
    services::{SLICE_ALLOCATION, Services, Svc, ipc},
};
use matching_correspond::{
    GraphConfig,
    session::{EpisodeError, FrameGraph, MatcherSession},
};
use matching_ipc_schema::{
    CloudPoint, DEMO_LAST_FRAME, DemoAck, DemoFrameHeader, EpisodeAck, EpisodeControl,
    KeypointFrame, KeypointGraphHeader, MAX_DEMOS, MessageHeader, SCHEMA_VERSION, SceneFrameHeader,
    drop_reason, episode, role, services as names, status,
};

use crate::{
    codec::keypoint_graph,
    config::{Config, SimClock},
    demo_store::{DemoUploads, list_demos, read_demo, remove_partials},
    episode_store::{self, ActiveEpisode},
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{SliceInbox, event_loop},
    scene::{WireFrame, matcher_demo, observe},
};

/// The matcher session with the persisted demos under `demo_dir` (a demo that does not load
/// is skipped with an error).
fn load_session(config: &Config, demo_dir: &std::path::Path) -> anyhow::Result<MatcherSession> {
    let mut session = MatcherSession::new(
        config
            .matcher
            .correspondences()
            .context("matcher descriptor")?,
        GraphConfig::default(),
    );
    for (id, path) in list_demos(demo_dir)? {
        let demo = read_demo(&path).and_then(|f| Ok(matcher_demo(&f, session.wants_recordings())?));
        match demo {
            Ok(demo) => session.add_demo(id, demo),
            Err(e) => tracing::error!("matcher: skipping demo {}: {e:#}", path.display()),
        }
    }
    tracing::info!(
        demos = session.demo_count(),
        dir = %demo_dir.display(),
        matching = %config.matcher.matching,
        "matcher: demos loaded"
    );
    Ok(session)
}

/// A demo frame off the wire.
fn demo_frame(h: &DemoFrameHeader, points: &[CloudPoint]) -> DemoFrame {
    DemoFrame {
        stamp_nanos: h.scene.header.capture_stamp_nanos,
        world_from_gripper: h.scene.world_from_gripper,
        gripper_closed: h.scene.gripper_closed != 0,
        cameras: h.scene.cameras[..(h.scene.camera_count as usize).min(h.scene.cameras.len())]
            .to_vec(),
        points: points.to_vec(),
        anchor_points: h.scene.anchor_points,
    }
}

/// Stores one pushed demo frame; on the demo's last frame, persists it and adds it to the
/// session. Returns the acknowledgement's status and whether the demo was persisted.
fn receive_demo_frame(
    dir: &std::path::Path,
    uploads: &mut DemoUploads,
    session: &mut MatcherSession,
    h: &DemoFrameHeader,
    points: &[CloudPoint],
) -> (u32, bool) {
    if h.header.schema_version != SCHEMA_VERSION {
        return (status::BAD_SCHEMA, false);
    }
    if observe(&h.scene, points).is_err() {
        return (status::BAD_MESSAGE, false);
    }
    let last = h.flags & DEMO_LAST_FRAME != 0;
    let frames = match uploads.append(dir, h.demo_id, h.frame_index, last, demo_frame(h, points)) {
        Ok(None) => return (status::OK, false),
        Ok(Some(frames)) => frames,
        Err(e) => {
            tracing::error!("matcher: storing demo {}: {e:#}", h.demo_id);
            return (status::STORAGE_FAILED, false);
        }
    };
    match matcher_demo(&frames, session.wants_recordings()) {
        Ok(demo) => {
            session.add_demo(h.demo_id, demo);
            tracing::info!(
                demo = h.demo_id,
                frames = frames.len(),
                "matcher: demo persisted"
            );
            (status::OK, true)
        }
        Err(e) => {
            tracing::error!("matcher: demo {}: {e}", h.demo_id);
            (status::BAD_MESSAGE, false)
        }
    }
}

/// Applies an episode command to the session and records the active episode under `data_dir`
/// (for a restarted role to rejoin it); returns the acknowledgement's status.
fn episode_command(
    session: &mut MatcherSession,
    data_dir: &std::path::Path,
    control: &EpisodeControl,
) -> u32 {
    if control.header.schema_version != SCHEMA_VERSION {
        return status::BAD_SCHEMA;
    }
    match control.command {
        episode::START => {
            let ids = &control.demo_ids[..(control.demo_count as usize).min(MAX_DEMOS)];
            match session.start_episode(control.episode_id, ids) {
                Ok(()) => {
                    let active = ActiveEpisode {
                        episode_id: control.episode_id,
                        demo_ids: ids.to_vec(),
                    };
                    if let Err(e) = episode_store::persist(data_dir, &active) {
                        tracing::error!(
                            "matcher: episode {} runs, but a restarted role cannot rejoin it: {e:#}",
                            control.episode_id
                        );
                    }
                    status::OK
                }
                Err(e @ (EpisodeError::NoDemo | EpisodeError::UnknownDemo(_))) => {
                    tracing::warn!("matcher: episode {} not started: {e}", control.episode_id);
                    status::UNKNOWN
                }
                Err(e @ EpisodeError::NoRecording(_)) => {
                    tracing::error!("matcher: episode {} not started: {e}", control.episode_id);
                    status::BAD_MESSAGE
                }
            }
        }
        episode::STOP => {
            session.stop_episode();
            if let Err(e) = episode_store::clear(data_dir) {
                tracing::error!("matcher: {e:#}");
            }
            status::OK
        }
        _ => status::BAD_MESSAGE,
    }
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let demo_dir = config.data_dir.join("demos");
    // In lockstep the simulator waits for an answer to every frame: a frame without a graph
    // gets an empty one.
    let answer_every_frame = config.sim.clock == SimClock::Lockstep;
    let orphans = remove_partials(&demo_dir);
    if orphans > 0 {
        tracing::warn!(
            orphans,
            "matcher: removed unfinished demo uploads of an earlier run"
        );
    }
    let mut session = load_session(config, &demo_dir)?;
    // Restarted mid-episode: the episode goes on, matched again on its next frame.
    if let Some(active) = episode_store::load(&config.data_dir) {
        match session.start_episode(active.episode_id, &active.demo_ids) {
            Ok(()) => tracing::info!(
                episode = active.episode_id,
                "matcher: rejoining the running episode"
            ),
            Err(e) => tracing::error!("matcher: cannot rejoin episode {}: {e}", active.episode_id),
        }
    }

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

    let mut uploads = DemoUploads::default();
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
                let (code, persisted) = receive_demo_frame(
                    &demo_dir,
                    &mut uploads,
                    &mut session,
                    &h,
                    request.payload(),
                );
                if code != status::OK {
                    heart.dropped(drop_reason::REFUSED);
                }
                let ack = DemoAck {
                    header: MessageHeader::new(h.header.sequence, monotonic_nanos()),
                    demo_id: h.demo_id,
                    frame_index: h.frame_index,
                    frames_received: uploads
                        .received(h.demo_id)
                        .map_or(h.frame_index.saturating_add(1), |n| n as u32),
                    status: code,
                    persisted: u32::from(persisted),
                };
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
                let code = episode_command(&mut session, &config.data_dir, &control);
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
                    episode_state.send(control)?;
                }
            }
        }
        if id.has_event_from(&frame_guard) {
            frames.drain(|sample| {
                let header = sample.user_header();
                let _span = tracing::debug_span!(
                    "frame",
                    sequence = header.header.sequence,
                    capture_ns = header.header.capture_stamp_nanos
                )
                .entered();
                let frame = WireFrame {
                    header,
                    points: sample.payload(),
                };
                let graph = match session.graph(&frame) {
                    Ok(FrameGraph::Graph { graph, stamp_nanos }) => {
                        heart.processed();
                        Some((graph, stamp_nanos))
                    }
                    Ok(FrameGraph::NoEpisode) => {
                        heart.processed();
                        None
                    }
                    Ok(FrameGraph::NoGraph(e)) => {
                        heart.processed();
                        tracing::debug!("matcher: no graph: {e}");
                        None
                    }
                    Err(e) => {
                        heart.dropped(drop_reason::REFUSED);
                        tracing::warn!(
                            "matcher: scene frame {} dropped: {e}",
                            header.header.sequence
                        );
                        None
                    }
                };
                if graph.is_none() && !answer_every_frame {
                    return Ok(());
                }
                let all = graph
                    .as_ref()
                    .map(|(g, _)| keypoint_graph::frames_of(g))
                    .unwrap_or_default();
                let mut out = graphs
                    .loan_slice_uninit(all.len())
                    .map_err(|e| ipc("loaning a keypoint graph")(&e))?;
                sequence += 1;
                let stamp_nanos = graph
                    .as_ref()
                    .map_or(header.header.capture_stamp_nanos, |(_, stamp)| *stamp);
                *out.user_header_mut() = keypoint_graph::encode_header(
                    graph.as_ref().map(|(g, _)| g.as_ref()),
                    session.episode().filter(|_| graph.is_some()).unwrap_or(0),
                    header.header.sequence,
                    MessageHeader::new(sequence, stamp_nanos),
                );
                out.write_from_fn(|i| keypoint_graph::encode_frame(all[i]))
                    .send()
                    .map_err(|e| ipc("sending a keypoint graph")(&e))?;
                graph_notifier
                    .notify()
                    .map_err(|e| ipc("notifying a keypoint graph")(&e))?;
                Ok(())
            })?;
        }
        if id.has_event_from(&heart_guard) {
            uploads.expire(std::time::Instant::now());
            heart.set(
                session.episode().unwrap_or(0),
                session.demo_count() as u32,
                0,
            );
            heart.beat()?;
        }
        Ok(())
    })
    .context("matcher role")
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

    use super::*;
    use crate::scene::{record_demo, rgbd_frames};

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
        let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario).unwrap();
        let renderer = matching_sim::scenario::renderer(&config.sim.scenario).unwrap();
        let demo = record_demo(&scene, &renderer, 3).unwrap();
        let live_scene = scene.in_live_layout();
        let live: Vec<DemoFrame> = record_demo(&live_scene, &renderer, 1)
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
    }
}
