//! The policy role: keeps the latest keypoint graph of the active episode and answers each chunk
//! request with K actions from the configured policy: the diffusion policy on the configured
//! checkpoint, or the retargeting baseline without one.

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::services::{Services, Svc, ipc};
use matching_correspond::{GraphFrame, Identity, KeypointGraph, SCENE_NODES};
use matching_geometry::pose::{pose_from_array, pose_to_array};
use matching_ipc_schema::{
    Action as WireAction, ActionChunk, CHUNK_ACTIONS, ChunkRequest, EpisodeControl, KeypointFrame,
    KeypointGraphHeader, MessageHeader, SCHEMA_VERSION, episode, role, services as names,
};
use matching_policy::{Action, DiffusionPolicy, Policy, RetargetPolicy, diffusion::SamplerConfig};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::event_loop,
};

fn graph_frame(f: &KeypointFrame) -> GraphFrame {
    GraphFrame {
        world_from_gripper: pose_from_array(&f.world_from_gripper),
        gripper_closed: f.gripper_closed != 0,
        nodes: std::array::from_fn(|n| (f.scene_valid[n] != 0).then(|| f.scene_nodes[n].into())),
        node_object: f.scene_object,
        groups: std::array::from_fn(|n| {
            f.groups[n][..(f.group_len[n] as usize).min(matching_ipc_schema::GROUP_POINTS)]
                .iter()
                .map(|p| (*p).into())
                .collect()
        }),
    }
}

/// The library graph of a wire graph, or `None` when its counts do not fit its frames.
fn graph(header: &KeypointGraphHeader, frames: &[KeypointFrame]) -> Option<KeypointGraph> {
    let (n, l) = (header.demo_count as usize, header.frames_per_demo as usize);
    if n == 0 || n > matching_ipc_schema::MAX_DEMOS || n * l + 1 != frames.len() {
        return None;
    }
    Some(KeypointGraph {
        demos: (0..n)
            .map(|d| frames[d * l..(d + 1) * l].iter().map(graph_frame).collect())
            .collect(),
        current: graph_frame(&frames[n * l]),
        identities: (0..SCENE_NODES as u32)
            .map(|anchor| Identity { object: 0, anchor })
            .collect(),
    })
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
    let graphs = services
        .pubsub_slice::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("keypoint graph subscriber")(&e))?;
    let (_, graph_listener) = services.event(names::KEYPOINT_GRAPH)?;
    let requests = services.subscriber::<ChunkRequest>(names::CHUNK_REQUEST, 8)?;
    let (_, request_listener) = services.event(names::CHUNK_REQUEST)?;
    let episodes = services.subscriber::<EpisodeControl>(names::EPISODE_STATE, 4)?;
    let (_, episode_listener) = services.event(names::EPISODE_STATE)?;
    let chunks = services.sender::<ActionChunk>(names::ACTION_CHUNK, 16)?;
    let mut heart = Heart::new(&services, role::POLICY)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let graph_guard = waitset
        .attach_notification(&graph_listener)
        .map_err(|e| ipc("attaching graphs")(&e))?;
    let request_guard = waitset
        .attach_notification(&request_listener)
        .map_err(|e| ipc("attaching requests")(&e))?;
    let episode_guard = waitset
        .attach_notification(&episode_listener)
        .map_err(|e| ipc("attaching episodes")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let mut latest: Option<(KeypointGraphHeader, KeypointGraph)> = None;
    let mut waiting: Option<ChunkRequest> = None;
    let mut episode_id = 0u64;
    let mut sequence = 0u64;
    event_loop(&waitset, |id| {
        if id.has_event_from(&episode_guard) {
            episode_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining episode events")(&e))?;
            while let Some(s) = episodes
                .receive()
                .map_err(|e| ipc("receiving the episode state")(&e))?
            {
                let e = *s.payload();
                episode_id = if e.command == episode::START {
                    e.episode_id
                } else {
                    0
                };
                policy.reset();
                latest = None;
                waiting = None;
            }
        }
        if id.has_event_from(&graph_guard) {
            graph_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining graph events")(&e))?;
            while let Some(s) = graphs.receive().map_err(|e| ipc("receiving a graph")(&e))? {
                let header = *s.user_header();
                match graph(&header, s.payload()) {
                    Some(g)
                        if header.header.schema_version == SCHEMA_VERSION
                            && header.episode_id == episode_id =>
                    {
                        latest = Some((header, g))
                    }
                    Some(_) => {}
                    None => heart.dropped(),
                }
            }
        }
        if id.has_event_from(&request_guard) {
            request_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining request events")(&e))?;
            while let Some(s) = requests
                .receive()
                .map_err(|e| ipc("receiving a request")(&e))?
            {
                let r = *s.payload();
                // A restarted policy missed the episode broadcast: the planner's requests say it.
                if episode_id == 0 && r.episode_id != 0 && r.header.schema_version == SCHEMA_VERSION
                {
                    tracing::info!(
                        episode = r.episode_id,
                        "policy: joining the running episode"
                    );
                    episode_id = r.episode_id;
                    policy.reset();
                }
                if r.header.schema_version == SCHEMA_VERSION
                    && r.episode_id == episode_id
                    && episode_id != 0
                {
                    waiting = Some(r);
                } else {
                    heart.dropped();
                }
            }
        }
        if let (Some(request), Some((header, graph))) = (waiting, &latest) {
            let world_from_current = graph.current.world_from_gripper;
            let request_frame = pose_from_array(&request.world_from_current);
            let seed: Vec<Action> = request.seed
                [..(request.seed_count as usize).min(CHUNK_ACTIONS)]
                .iter()
                .map(|a| Action {
                    current_from_action: world_from_current.inverse()
                        * request_frame
                        * pose_from_array(&a.current_from_action),
                    gripper_closed: a.gripper > 0.0,
                })
                .collect();
            let actions = policy.predict(graph, &seed)?;
            let mut chunk = ActionChunk {
                header: MessageHeader::new(sequence, header.header.capture_stamp_nanos),
                episode_id,
                request_sequence: request.header.sequence,
                world_from_current: pose_to_array(&world_from_current),
                count: actions.len().min(CHUNK_ACTIONS) as u32,
                ..ActionChunk::default()
            };
            for (slot, a) in chunk.actions.iter_mut().zip(&actions) {
                *slot = WireAction {
                    current_from_action: pose_to_array(&a.current_from_action),
                    gripper: if a.gripper_closed { 1.0 } else { -1.0 },
                };
            }
            sequence += 1;
            chunks.send(chunk)?;
            heart.processed();
            waiting = None;
        }
        if id.has_event_from(&heart_guard) {
            heart.set(episode_id, u32::from(latest.is_some()));
            heart.beat()?;
        }
        Ok(())
    })
    .context("policy role")
}
