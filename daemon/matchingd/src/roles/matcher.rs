//! The matcher role: persists pushed demos before acknowledging them, keeps their L = 10 demo
//! frames, runs episode control, and turns every scene frame of an active episode into a keypoint
//! graph (correspondences from the simulator's ground truth until real matching lands).

use std::collections::BTreeMap;

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    DemoFrame, monotonic_nanos,
    services::{SLICE_ALLOCATION, Services, Svc, ipc},
};
use matching_correspond::{
    GraphConfig, GraphFrame, ObservedFrame, PreparedDemos, build_graph_prepared, demo_keyframes,
};
use matching_geometry::{gripper::GRIPPER_KEYPOINTS_IN_GRIPPER, pose::pose_to_array};
use matching_ipc_schema::{
    CloudPoint, DEMO_FRAMES, DEMO_LAST_FRAME, DemoAck, DemoFrameHeader, EpisodeAck, EpisodeControl,
    KeypointFrame, KeypointGraphHeader, MessageHeader, SCHEMA_VERSION, SceneFrameHeader, episode,
    role, services as names, status,
};

use crate::{
    config::Config,
    demo_store::{DemoWriter, list_demos, read_demo},
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::event_loop,
    scene::observe,
};

/// A demo reduced to its demo frames.
fn demo_frames(frames: &[DemoFrame]) -> anyhow::Result<Vec<ObservedFrame>> {
    let observed = frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            observe(
                &matching_client::scene_header(MessageHeader::new(i as u64, f.stamp_nanos), f),
                &f.points,
            )
            .map_err(|p| anyhow::anyhow!("demo frame {i}: {p}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let keep = demo_keyframes(&observed, DEMO_FRAMES)?;
    Ok(keep.into_iter().map(|k| observed[k].clone()).collect())
}

fn keypoint_frame(frame: &GraphFrame) -> KeypointFrame {
    let mut out = KeypointFrame {
        world_from_gripper: pose_to_array(&frame.world_from_gripper),
        gripper_closed: u32::from(frame.gripper_closed),
        scene_object: frame.node_object,
        gripper_nodes: GRIPPER_KEYPOINTS_IN_GRIPPER.map(|p| p.to_array()),
        ..KeypointFrame::default()
    };
    for (n, node) in frame.nodes.iter().enumerate() {
        if let Some(p) = node {
            out.scene_nodes[n] = p.to_array();
            out.scene_valid[n] = 1;
        }
        let group = &frame.groups[n];
        for (k, p) in group
            .iter()
            .enumerate()
            .take(matching_ipc_schema::GROUP_POINTS)
        {
            out.groups[n][k] = p.to_array();
        }
        out.group_len[n] = group.len().min(matching_ipc_schema::GROUP_POINTS) as u8;
    }
    out
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let demo_dir = config.data_dir.join("demos");
    let mut demos: BTreeMap<u64, Vec<ObservedFrame>> = BTreeMap::new();
    for (id, path) in list_demos(&demo_dir)? {
        match read_demo(&path).and_then(|f| demo_frames(&f)) {
            Ok(frames) => {
                demos.insert(id, frames);
            }
            Err(e) => tracing::error!("matcher: skipping demo {}: {e:#}", path.display()),
        }
    }
    tracing::info!(demos = demos.len(), dir = %demo_dir.display(), "matcher: demos loaded");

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
    let frames = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("scene frame subscriber")(&e))?;
    let (_, frame_listener) = services.event(names::SCENE_FRAME)?;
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
    let frame_guard = waitset
        .attach_notification(&frame_listener)
        .map_err(|e| ipc("attaching frames")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let mut uploads: BTreeMap<u64, DemoWriter> = BTreeMap::new();
    let mut pending: BTreeMap<u64, Vec<DemoFrame>> = BTreeMap::new();
    let mut active: Option<EpisodeControl> = None;
    // The active episode's demos, indexed once at its start.
    let mut prepared: Option<PreparedDemos> = None;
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
                        Ok(Some(frames)) => match demo_frames(&frames) {
                            Ok(kept) => {
                                ack.persisted = 1;
                                demos.insert(h.demo_id, kept);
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
                        },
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
                let known = control.demo_ids[..(control.demo_count as usize).min(2)]
                    .iter()
                    .all(|d| demos.contains_key(d));
                let code = match control.command {
                    _ if control.header.schema_version != SCHEMA_VERSION => status::BAD_SCHEMA,
                    episode::START if control.demo_count >= 1 && known => {
                        active = Some(control);
                        prepared = Some(PreparedDemos::new(
                            control.demo_ids[..control.demo_count as usize]
                                .iter()
                                .filter_map(|d| demos.get(d).cloned())
                                .collect(),
                        ));
                        status::OK
                    }
                    episode::START => status::UNKNOWN,
                    episode::STOP => {
                        active = None;
                        prepared = None;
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
            frame_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining frame events")(&e))?;
            while let Some(sample) = frames
                .receive()
                .map_err(|e| ipc("receiving a scene frame")(&e))?
            {
                let observed = match observe(sample.user_header(), sample.payload()) {
                    Ok(o) => o,
                    Err(problem) => {
                        heart.dropped();
                        tracing::warn!(
                            "matcher: scene frame {} dropped: {problem}",
                            sample.user_header().header.sequence
                        );
                        continue;
                    }
                };
                heart.processed();
                let (Some(control), Some(prepared)) = (active, &prepared) else {
                    continue;
                };
                let graph = match build_graph_prepared(prepared, &observed, &GraphConfig::default())
                {
                    Ok(g) => g,
                    Err(e) => {
                        tracing::debug!("matcher: no graph: {e}");
                        continue;
                    }
                };
                let all: Vec<&GraphFrame> = graph
                    .demos
                    .iter()
                    .flatten()
                    .chain(std::iter::once(&graph.current))
                    .collect();
                let mut out = graphs
                    .loan_slice_uninit(all.len())
                    .map_err(|e| ipc("loaning a keypoint graph")(&e))?;
                sequence += 1;
                *out.user_header_mut() = KeypointGraphHeader {
                    header: MessageHeader::new(sequence, observed.stamp_nanos),
                    episode_id: control.episode_id,
                    scene_sequence: sample.user_header().header.sequence,
                    demo_count: graph.demos.len() as u32,
                    frames_per_demo: graph.demos.first().map(|d| d.len() as u32).unwrap_or(0),
                };
                let out = out.write_from_fn(|i| keypoint_frame(all[i]));
                out.send()
                    .map_err(|e| ipc("sending a keypoint graph")(&e))?;
                graph_notifier
                    .notify()
                    .map_err(|e| ipc("notifying a keypoint graph")(&e))?;
            }
        }
        if id.has_event_from(&heart_guard) {
            heart.set(
                active.map(|a| a.episode_id).unwrap_or(0),
                demos.len() as u32,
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
