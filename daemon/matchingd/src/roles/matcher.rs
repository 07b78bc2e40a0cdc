//! The matcher role: demo frames and episode commands off their request-response services to
//! the [`MatcherStage`], their acknowledgements back; every scene frame through the scene-frame
//! codec to the stage, its keypoint graph published. Correspondences come from the simulator's
//! ground truth (`matching = "gt"`) or from RGB-D alone (`two-stage`, `naive`).

use anyhow::Context;
use iceoryx2::{port::publisher::Publisher, prelude::WaitSetBuilder};
use matching_client::{
    ClientError, monotonic_nanos,
    services::{SLICE_ALLOCATION, Services, Svc, ipc, loan_error, send_error},
};
use matching_correspond::KeypointGraph;
use matching_ipc_schema::{
    CloudPoint, DemoAck, DemoFrameHeader, EpisodeAck, EpisodeControl, GRAPH_FRAMES, KeypointFrame,
    KeypointGraphHeader, MessageHeader, SceneFrameHeader, drop_reason, role, services as names,
    status,
};

use crate::{
    codec::{demo, episode, keypoint_graph, scene_frame},
    config::{Config, SimClock},
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    matcher_stage::MatcherStage,
    roles::{SliceInbox, event_loop},
};

/// Publishes keypoint graphs, numbered in order.
struct GraphPublisher {
    publisher: Publisher<Svc, [KeypointFrame], KeypointGraphHeader>,
    notifier: iceoryx2::port::notifier::Notifier<Svc>,
    sequence: u64,
}

impl GraphPublisher {
    fn open(services: &Services) -> anyhow::Result<Self> {
        Ok(Self {
            publisher: services
                .pubsub_slice::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?
                .publisher_builder()
                .initial_max_slice_len(GRAPH_FRAMES)
                .allocation_strategy(SLICE_ALLOCATION)
                .create()
                .map_err(|e| ipc("keypoint graph publisher")(&e))?,
            notifier: services.notifier(names::KEYPOINT_GRAPH)?,
            sequence: 0,
        })
    }

    /// Publishes the answer to scene frame `scene`: `graph` (of `episode_id`, stamped with its
    /// capture time), or an empty graph ("none for this frame") stamped with the frame's.
    fn publish(
        &mut self,
        graph: Option<(&KeypointGraph, u64)>,
        episode_id: u64,
        scene: &MessageHeader,
    ) -> Result<(), ClientError> {
        let frames = graph
            .map(|(g, _)| keypoint_graph::frames_of(g))
            .unwrap_or_default();
        let mut sample = self
            .publisher
            .loan_slice_uninit(frames.len())
            .map_err(loan_error("loaning a keypoint graph"))?;
        self.sequence += 1;
        let stamp = graph.map_or(scene.capture_stamp_nanos, |(_, stamp)| stamp);
        *sample.user_header_mut() = keypoint_graph::encode_header(
            graph.map(|(g, _)| g),
            if graph.is_some() { episode_id } else { 0 },
            scene.sequence,
            MessageHeader::new(self.sequence, stamp),
        );
        sample
            .write_from_fn(|i| keypoint_graph::encode_frame(frames[i]))
            .send()
            .map_err(send_error("sending a keypoint graph"))?;
        self.notifier
            .notify()
            .map_err(|e| ipc("notifying a keypoint graph")(&e))?;
        Ok(())
    }
}

/// Runs the matcher role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    // In lockstep the simulator waits for an answer to every frame: a frame without a graph
    // gets an empty one, and stamps are simulated time (not compared with this clock).
    let lockstep = config.sim.clock == SimClock::Lockstep;
    let mut stage = MatcherStage::open(config)?;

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
    let mut graphs = GraphPublisher::open(&services)?;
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
                let push = demo::decode(&h, request.payload());
                if let Err(rejection) = &push {
                    heart.reject(names::DEMO, rejection);
                }
                let answer = stage.demo_frame(push);
                if answer.status != status::OK {
                    heart.dropped(drop_reason::REFUSED);
                }
                let ack = DemoAck {
                    header: MessageHeader::new(h.header.sequence, monotonic_nanos()),
                    demo_id: h.demo_id,
                    frame_index: h.frame_index,
                    frames_received: answer.frames_received,
                    status: answer.status,
                    persisted: u32::from(answer.persisted),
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
                let command = episode::decode(&control, (!lockstep).then(monotonic_nanos));
                if let Err(rejection) = &command {
                    heart.reject(names::EPISODE, rejection);
                }
                let code = stage.episode_command(&command);
                tracing::info!(episode = control.episode_id, command = ?command, code, "matcher: episode command");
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
                if let (status::OK, Ok(command)) = (code, command) {
                    episode_state.send(episode::encode(&command, control.header))?;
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
                let graph = match scene_frame::decode(
                    header,
                    sample.payload(),
                    (!lockstep).then(monotonic_nanos),
                ) {
                    Err(rejection) => {
                        heart.reject(names::SCENE_FRAME, &rejection);
                        None
                    }
                    Ok(frame) => match stage.graph(&frame) {
                        Ok(graph) => {
                            heart.processed();
                            graph
                        }
                        Err(e) => {
                            heart.dropped(drop_reason::REFUSED);
                            tracing::warn!("matcher: scene frame {} dropped: {e:#}", header.header.sequence);
                            None
                        }
                    },
                };
                if graph.is_some() || lockstep {
                    let episode_id = stage.episode().unwrap_or(0);
                    heart.sent(graphs.publish(graph.as_ref().map(|(g, s)| (g.as_ref(), *s)), episode_id, &header.header))?;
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
