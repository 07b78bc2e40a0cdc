//! The policy role: episode states, keypoint graphs and chunk requests through their codecs to
//! the [`PolicyStage`], which keeps the running episode's newest graph and answers each request
//! on it; the chunks published.

use anyhow::Context;
use matching_client::{monotonic_nanos, services::Services};
use matching_ipc_schema::{
    ActionChunk, ChunkRequest, EpisodeControl, KeypointFrame, KeypointGraphHeader, drop_reason,
    role, services as names,
};

use crate::{
    codec::{chunk, chunk_request, keypoint_graph},
    config::{Config, Role, SimClock},
    heartbeat::Heart,
    policy_stage::{Answer, PolicyStage},
    roles::{MessageInbox, SliceInbox, event_loop, heartbeat_timer, waitset},
};

/// Runs the policy role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let mut stage = PolicyStage::open(config)?;
    tracing::info!(
        policy = stage.name(),
        device = stage.device(),
        "policy: ready"
    );
    let services = Services::new(&config.instance, "matchingd-policy")?;
    let graphs = SliceInbox::<KeypointFrame, KeypointGraphHeader>::open(
        &services,
        names::KEYPOINT_GRAPH,
        2,
    )?;
    let requests = MessageInbox::<ChunkRequest>::open(&services, names::CHUNK_REQUEST, 8)?;
    let episodes = MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?;
    let chunks = services.sender::<ActionChunk>(names::ACTION_CHUNK, 16)?;
    let mut heart = Heart::new(&services, role::POLICY)?;

    let waitset = waitset()?;
    // Attached only to wake the loop: every wake-up drains all three inboxes (below).
    let _graph_guard = graphs.attach(&waitset)?;
    let _request_guard = requests.attach(&waitset)?;
    let _episode_guard = episodes.attach(&waitset)?;
    let heart_guard = heartbeat_timer(&waitset)?;
    // In lockstep the simulator's stamps are the time: no clock of ours to compare them with.
    let clock = || (config.sim.clock == SimClock::Realtime).then(monotonic_nanos);
    let mut sequence = 0u64;
    event_loop(&waitset, config.scheduling.of(Role::Policy).wait(), |id| {
        // Every wake-up takes the episode states, graphs and requests that have arrived, in the
        // order they were sent (an episode, then its frames' graphs, then requests on them), so
        // a request is answered on the newest graph of its episode whichever event woke us.
        episodes.drain_episodes(&mut heart, |command| stage.episode_command(command))?;
        graphs.drain(|s| {
            let h = *s.user_header();
            let _span = tracing::debug_span!(
                "graph",
                sequence = h.header.sequence,
                capture_ns = h.header.capture_stamp_nanos
            )
            .entered();
            if let Some(graph) = heart.accept(
                names::KEYPOINT_GRAPH,
                keypoint_graph::decode(&h, s.payload(), clock()),
            ) {
                stage.graph(h.episode_id, graph, h.header.capture_stamp_nanos);
            }
            Ok(())
        })?;
        requests.drain(|s| {
            match chunk_request::decode(s.payload(), clock()) {
                Ok(asked) => {
                    if !stage.request(asked) {
                        heart.dropped(drop_reason::OTHER);
                    }
                }
                Err(rejection) => heart.reject(names::CHUNK_REQUEST, &rejection),
            }
            Ok(())
        })?;
        let _span =
            tracing::debug_span!("chunk", graph_capture_ns = stage.graph_capture_nanos()).entered();
        let answer = match stage.answer() {
            Answer::Nothing => None,
            Answer::Chunk(chunk) => Some(chunk),
            Answer::Refused(e, answer) => {
                // One bad graph never ends the role: dropped, counted, and the planner asks again.
                heart.refused(format_args!("policy: no chunk for this graph: {e}"));
                answer
            }
        };
        if let Some(answer) = answer {
            heart.sent(chunks.send(chunk::encode(&answer, sequence)))?;
            sequence += 1;
            heart.processed();
        }
        if id.has_event_from(&heart_guard) {
            heart.set(stage.episode(), u32::from(stage.has_graph()), 0);
            heart.beat()?;
        }
        Ok(())
    })
    .context("policy role")
}
