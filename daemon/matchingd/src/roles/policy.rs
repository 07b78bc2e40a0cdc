//! The policy role: keeps the latest keypoint graph of the active episode and answers each chunk
//! request with K actions from the configured policy: the diffusion policy on the configured
//! checkpoint, or the retargeting baseline without one.

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_correspond::KeypointGraph;
use matching_ipc_schema::{
    ActionChunk, ChunkRequest, EpisodeControl, KeypointFrame, KeypointGraphHeader, drop_reason,
    role, services as names,
};
use matching_policy::{Action, DiffusionPolicy, Policy, RetargetPolicy, diffusion::SamplerConfig};

use crate::{
    codec::{
        chunk::{self, Chunk},
        chunk_request::{self, EpisodeRequest},
        episode, keypoint_graph,
    },
    config::{Config, SimClock},
    episode_store,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{MessageInbox, SliceInbox, event_loop},
};

/// The chunk that answers `asked` on `graph`, captured at `capture_nanos`: the seed brought
/// into the graph's current frame, and the policy's actions.
fn answer(
    policy: &mut dyn Policy,
    asked: &EpisodeRequest,
    graph: &KeypointGraph,
    capture_nanos: u64,
) -> Result<Chunk, matching_policy::PolicyError> {
    let world_from_current = graph.current.world_from_gripper;
    let seed: Vec<Action> = asked
        .request
        .seed
        .iter()
        .map(|(pose, closed)| {
            Action {
                current_from_action: *pose,
                gripper_closed: *closed,
            }
            .reexpressed(asked.request.world_from_current, world_from_current)
        })
        .collect();
    Ok(Chunk {
        episode_id: asked.episode_id,
        request_sequence: asked.request.sequence,
        world_from_current,
        actions: policy.predict(graph, &seed)?,
        capture_nanos,
    })
}

/// An answer to `asked` without actions (lockstep: the planner goes on and asks again).
fn no_chunk(asked: &EpisodeRequest) -> Chunk {
    Chunk {
        episode_id: asked.episode_id,
        request_sequence: asked.request.sequence,
        world_from_current: asked.request.world_from_current,
        actions: Vec::new(),
        capture_nanos: asked.stamp_nanos,
    }
}

/// Runs the policy role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let mut policy: Box<dyn Policy> = if config.policy.is_learned() {
        let checkpoint = config
            .policy
            .load_checkpoint()
            .context("loading the policy checkpoint")?;
        Box::new(DiffusionPolicy::new(
            checkpoint.network,
            SamplerConfig {
                steps: config.policy.denoising_steps,
                seed: config.policy.seed,
            },
        ))
    } else {
        Box::new(RetargetPolicy::default())
    };
    tracing::info!(policy = policy.name(), "policy: ready");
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

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    // Attached only to wake the loop: every wake-up drains all three inboxes (below).
    let _graph_guard = graphs.attach(&waitset)?;
    let _request_guard = requests.attach(&waitset)?;
    let _episode_guard = episodes.attach(&waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let lockstep = config.sim.clock == SimClock::Lockstep;
    // In lockstep the simulator's stamps are the time: no clock of ours to compare them with.
    let clock_check = !lockstep;
    let mut latest: Option<(KeypointGraphHeader, KeypointGraph)> = None;
    let mut waiting: Option<EpisodeRequest> = None;
    // Restarted mid-episode: the running one (else its requests say it, below).
    let mut episode_id = episode_store::load(&config.data_dir).map_or(0, |e| e.episode_id);
    let mut sequence = 0u64;
    event_loop(&waitset, |id| {
        // Every wake-up takes the episode states, graphs and requests that have arrived, in the
        // order they were sent (an episode, then its frames' graphs, then requests on them), so
        // a request is answered on the newest graph of its episode whichever event woke us.
        episodes.drain(|s| {
            match episode::decode(s.payload(), None) {
                Ok(command) => episode_id = command.started().unwrap_or(0),
                Err(rejection) => {
                    heart.reject(names::EPISODE_STATE, &rejection);
                    return Ok(());
                }
            }
            policy.reset();
            latest = None;
            waiting = None;
            Ok(())
        })?;
        graphs.drain(|s| {
            let header = *s.user_header();
            let _span = tracing::debug_span!(
                "graph",
                sequence = header.header.sequence,
                capture_ns = header.header.capture_stamp_nanos
            )
            .entered();
            match keypoint_graph::decode(&header, s.payload(), clock_check.then(monotonic_nanos)) {
                // The matcher's "no graph for this frame" (lockstep), or another episode's.
                Ok(None) => {}
                Ok(Some(_)) if header.episode_id != episode_id => {}
                Ok(Some(g)) => latest = Some((header, g)),
                Err(rejection) => {
                    heart.reject(names::KEYPOINT_GRAPH, &rejection);
                }
            }
            Ok(())
        })?;
        requests.drain(|s| {
            let asked = match chunk_request::decode(s.payload(), clock_check.then(monotonic_nanos))
            {
                Ok(asked) => asked,
                Err(rejection) => {
                    heart.reject(names::CHUNK_REQUEST, &rejection);
                    return Ok(());
                }
            };
            // A restarted policy missed the episode broadcast: the planner's requests say it.
            if episode_id == 0 && asked.episode_id != 0 {
                tracing::info!(
                    episode = asked.episode_id,
                    "policy: joining the running episode"
                );
                episode_id = asked.episode_id;
                policy.reset();
            }
            if asked.episode_id == episode_id && episode_id != 0 {
                waiting = Some(asked);
            } else {
                heart.dropped(drop_reason::OTHER);
            }
            Ok(())
        })?;
        if let Some(request) = waiting.take() {
            let _span = tracing::debug_span!(
                "chunk",
                request = request.request.sequence,
                graph_capture_ns = latest.as_ref().map(|(h, _)| h.header.capture_stamp_nanos)
            )
            .entered();
            let answer = match &latest {
                Some((header, graph)) => {
                    match answer(
                        policy.as_mut(),
                        &request,
                        graph,
                        header.header.capture_stamp_nanos,
                    ) {
                        Ok(chunk) => Some(chunk),
                        Err(e) => {
                            // One bad graph never ends the role: dropped, counted, and the
                            // planner asks again.
                            heart.dropped(drop_reason::REFUSED);
                            tracing::warn!(
                                request = request.request.sequence,
                                "policy: no chunk for this graph: {e}"
                            );
                            lockstep.then(|| no_chunk(&request))
                        }
                    }
                }
                // In lockstep the planner waits for an answer: "no chunk yet" (it asks again).
                None if lockstep => Some(no_chunk(&request)),
                None => {
                    waiting = Some(request);
                    None
                }
            };
            if let Some(answer) = answer {
                heart.sent(chunks.send(chunk::encode(&answer, sequence)))?;
                sequence += 1;
                heart.processed();
            }
        }
        if id.has_event_from(&heart_guard) {
            heart.set(episode_id, u32::from(latest.is_some()), 0);
            heart.beat()?;
        }
        Ok(())
    })
    .context("policy role")
}
