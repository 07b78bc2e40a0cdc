//! The matcher role: demo frames and episode commands off their request-response services to
//! the [`MatcherStage`], their acknowledgements back; every scene frame through the scene-frame
//! codec to the stage, its keypoint graph published. Correspondences come from the simulator's
//! ground truth (`matching = "gt"`) or from RGB-D alone (`two-stage`, `naive`).

use anyhow::Context;
use matching_client::{
    ClientError, monotonic_nanos,
    services::{Services, SliceSender},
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
    heartbeat::Heart,
    matcher_stage::MatcherStage,
    roles::{MessageServer, SliceInbox, SliceServer, event_loop, heartbeat_timer, waitset},
};

/// Publishes the answer to scene frame `scene` ([`keypoint_graph::encode_answer`]).
fn publish_graph(
    graphs: &SliceSender<KeypointFrame, KeypointGraphHeader>,
    graph: Option<(&KeypointGraph, u64)>,
    episode_id: u64,
    scene: &MessageHeader,
    sequence: u64,
) -> Result<(), ClientError> {
    let (header, frames) = keypoint_graph::encode_answer(graph, episode_id, scene, sequence);
    graphs.send(frames.len(), header, |i| {
        keypoint_graph::encode_frame(frames[i])
    })
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    // In lockstep the simulator waits for an answer to every frame: a frame without a graph
    // gets an empty one, and stamps are simulated time (not compared with this clock).
    let lockstep = config.sim.clock == SimClock::Lockstep;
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
    // Many persisted demos take a while to load: the heart beats meanwhile, in the running
    // episode a restarted matcher is rejoining (not "none": the episode has not ended).
    let rejoining = crate::episode_store::load(&config.data_dir);
    heart.set(rejoining.as_ref().map_or(0, |a| a.episode_id), 0, 0);
    let mut stage = heart.step(true, "loading the demos", slow_step_limit, || {
        MatcherStage::open(config, rejoining.as_ref())
    })??;

    let waitset = waitset()?;
    let demo_guard = demo_server.attach(&waitset)?;
    let episode_guard = episode_server.attach(&waitset)?;
    let frame_guard = frames.attach(&waitset)?;
    let heart_guard = heartbeat_timer(&waitset)?;

    event_loop(&waitset, config.scheduling.of(Role::Matcher).wait(), |id| {
        if id.has_event_from(&demo_guard) {
            demo_server.serve(|h, points| {
                let push = demo::decode(h, points);
                if let Err(rejection) = &push {
                    heart.reject(names::DEMO, rejection);
                }
                let decoded = push.is_ok();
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
                Ok(demo::encode_ack(h, &answer, monotonic_nanos()))
            })?;
        }
        if id.has_event_from(&episode_guard) {
            episode_server.serve(|control| {
                let command = episode::decode(control, (!lockstep).then(monotonic_nanos));
                if let Err(rejection) = &command {
                    heart.reject(names::EPISODE, rejection);
                }
                // Demos let go from memory are read from disk again, with the heart beating.
                let reads = stage.reads_demos(&command);
                let code = heart.step(reads, "reading demos", slow_step_limit, || {
                    stage.episode_command(&command)
                })?;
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
                Ok(episode::encode_ack(control, code, monotonic_nanos()))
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
                let decoded = scene_frame::decode(
                    header,
                    sample.payload(),
                    (!lockstep).then(monotonic_nanos),
                );
                let graph = match heart.accept(names::SCENE_FRAME, decoded) {
                    None => None,
                    Some(frame) => {
                        let slow = stage.matches_next_frame();
                        let what = "matching the episode's first frame";
                        match heart.step(slow, what, slow_step_limit, || stage.graph(&frame))? {
                            Ok(graph) => {
                                heart.processed();
                                graph
                            }
                            Err(e) => {
                                let sequence = header.header.sequence;
                                heart.refused(format_args!("scene frame {sequence}: {e:#}"));
                                None
                            }
                        }
                    }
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
                // A backlog of slow frames must not outlast the supervisor's heartbeat timeout.
                heart.beat_if_due()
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
