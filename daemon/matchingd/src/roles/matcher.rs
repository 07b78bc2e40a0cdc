//! The matcher role: demo frames and episode commands off their request-response services to
//! the [`MatcherStage`], their acknowledgements back; every scene frame through the scene-frame
//! codec to the stage, its keypoint graph published. Correspondences come from the simulator's
//! ground truth (`matching = "gt"`) or from RGB-D alone (`two-stage`, `naive`).

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    ClientError, monotonic_nanos,
    services::{Services, SliceSender, Svc, ipc},
};
use matching_correspond::KeypointGraph;
use matching_ipc_schema::{
    CloudPoint, DemoAck, DemoFrameHeader, EpisodeAck, EpisodeControl, GRAPH_FRAMES, KeypointFrame,
    KeypointGraphHeader, MessageHeader, SceneFrameHeader, drop_reason, role, services as names,
    status,
};

use crate::{
    codec::{demo, episode, keypoint_graph, scene_frame},
    config::{Config, Role, SimClock},
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    matcher_stage::MatcherStage,
    roles::{MessageServer, SliceInbox, SliceServer, event_loop},
};

/// The answer to scene frame `scene`, graph number `sequence`: `graph` (of `episode_id`,
/// stamped with its capture time), or an empty graph ("none for this frame") stamped with the
/// frame's.
fn publish_graph(
    graphs: &SliceSender<KeypointFrame, KeypointGraphHeader>,
    graph: Option<(&KeypointGraph, u64)>,
    episode_id: u64,
    scene: &MessageHeader,
    sequence: u64,
) -> Result<(), ClientError> {
    let frames = graph
        .map(|(g, _)| keypoint_graph::frames_of(g))
        .unwrap_or_default();
    let header = keypoint_graph::encode_header(
        graph.map(|(g, _)| g),
        if graph.is_some() { episode_id } else { 0 },
        scene.sequence,
        MessageHeader::new(
            sequence,
            graph.map_or(scene.capture_stamp_nanos, |(_, stamp)| stamp),
        ),
    );
    graphs.send(frames.len(), header, |i| {
        keypoint_graph::encode_frame(frames[i])
    })
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    // In lockstep the simulator waits for an answer to every frame: a frame without a graph
    // gets an empty one, and stamps are simulated time (not compared with this clock).
    let lockstep = config.sim.clock == SimClock::Lockstep;
    let mut stage = MatcherStage::open(config)?;
    let slow_step_limit = config.matcher.slow_step_limit();

    let services = Services::new(&config.instance, "matchingd-matcher")?;
    let demo_server =
        SliceServer::<CloudPoint, DemoFrameHeader, DemoAck>::open(&services, names::DEMO)?;
    let episode_server =
        MessageServer::<EpisodeControl, EpisodeAck>::open(&services, names::EPISODE)?;
    let episode_state = services.sender::<EpisodeControl>(names::EPISODE_STATE, 4)?;
    let frames =
        SliceInbox::<CloudPoint, SceneFrameHeader>::open(&services, names::SCENE_FRAME, 2)?;
    let graphs = services.slice_sender(names::KEYPOINT_GRAPH, 2, GRAPH_FRAMES)?;
    let mut sequence = 0u64;
    let mut heart = Heart::new(&services, role::MATCHER)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let demo_guard = demo_server.attach(&waitset)?;
    let episode_guard = episode_server.attach(&waitset)?;
    let frame_guard = frames.attach(&waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    event_loop(&waitset, config.scheduling.of(Role::Matcher).wait(), |id| {
        if id.has_event_from(&demo_guard) {
            demo_server.serve(|h, points| {
                let push = demo::decode(h, points);
                let decoded = match &push {
                    Ok(_) => true,
                    Err(rejection) => {
                        heart.reject(names::DEMO, rejection);
                        false
                    }
                };
                // The last frame persists and prepares the demo: seconds for a long
                // multi-camera one, with the heart kept beating.
                let last = push.as_ref().is_ok_and(|p| p.last);
                let answer = heart.step(last, "preparing a demo", slow_step_limit, || {
                    stage.demo_frame(push)
                })?;
                // A frame the codec refused is counted once, under its reason, above.
                if decoded && answer.status != status::OK {
                    heart.dropped(drop_reason::REFUSED);
                }
                Ok(DemoAck {
                    header: MessageHeader::new(h.header.sequence, monotonic_nanos()),
                    demo_id: h.demo_id,
                    frame_index: h.frame_index,
                    frames_received: answer.frames_received,
                    status: answer.status,
                    persisted: u32::from(answer.persisted),
                })
            })?;
        }
        if id.has_event_from(&episode_guard) {
            episode_server.serve(|control| {
                let command = episode::decode(control, (!lockstep).then(monotonic_nanos));
                if let Err(rejection) = &command {
                    heart.reject(names::EPISODE, rejection);
                }
                let code = stage.episode_command(&command);
                tracing::info!(
                    episode = control.episode_id,
                    ?command,
                    code,
                    "matcher: episode command"
                );
                // Announced before it is acknowledged: the client's next step finds it running.
                if let (status::OK, Ok(command)) = (code, &command) {
                    episode_state.send(episode::encode(command, control.header))?;
                }
                Ok(EpisodeAck {
                    header: MessageHeader::new(control.header.sequence, monotonic_nanos()),
                    episode_id: control.episode_id,
                    status: code,
                    reserved: 0,
                })
            })?;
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
                let graph = match scene_frame::decode(
                    header,
                    sample.payload(),
                    (!lockstep).then(monotonic_nanos),
                ) {
                    Err(rejection) => {
                        heart.reject(names::SCENE_FRAME, &rejection);
                        None
                    }
                    Ok(frame) => match heart.step(
                        stage.matches_next_frame(),
                        "matching the episode's first frame",
                        slow_step_limit,
                        || stage.graph(&frame),
                    )? {
                        Ok(graph) => {
                            heart.processed();
                            graph
                        }
                        Err(e) => {
                            heart.dropped(drop_reason::REFUSED);
                            tracing::warn!(
                                "matcher: scene frame {} dropped: {e:#}",
                                header.header.sequence
                            );
                            None
                        }
                    },
                };
                if graph.is_some() || lockstep {
                    sequence += 1;
                    heart.sent(publish_graph(
                        &graphs,
                        graph.as_ref().map(|(g, s)| (g.as_ref(), *s)),
                        stage.episode().unwrap_or(0),
                        &header.header,
                        sequence,
                    ))?;
                }
                Ok(())
            })?;
        }
        if id.has_event_from(&heart_guard) {
            stage.expire_uploads(std::time::Instant::now());
            heart.set(stage.episode().unwrap_or(0), stage.demo_count() as u32, 0);
            heart.beat()?;
        }
        Ok(())
    })
    .context("matcher role")
}
