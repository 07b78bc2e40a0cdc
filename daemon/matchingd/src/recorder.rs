//! `matchingd run --record FILE` and the live view (`[live-view]`): the daemon's traffic with
//! Foxglove's well-known schemas, to an MCAP file that opens in Foxglove as it is and to a
//! Foxglove WebSocket server, through one Foxglove context whose channels log to both sinks.
//! Log times are wall-clock (Unix) times of logging, never going backwards; each message's own
//! timestamp is its capture stamp moved onto the wall clock. The recording's metadata record
//! `matchingd` holds the version, the instance and the config (seeds included); one record per
//! episode, `episode-<id>`, its outcome as the simulator traced it (failure class, and the whole
//! `matching_sim::outcome::EpisodeOutcome` as JSON), written as the recording closes after the
//! roles have stopped. Channels: per camera an organized `PointCloud` (world frame, with the
//! source's labels: [`crate::scene_messages`]), a `RawImage` (rgb8) and a `CameraCalibration`;
//! `FrameTransforms` for the cameras and the gripper; the ground-truth anchors as a
//! `PointCloud` (the same layout); each scene frame's gripper and camera count (`/scene_frame`,
//! after its clouds); arm command targets as `PosesInFrame`; the current keypoint graph's
//! scene nodes (coloured by object) and gripper nodes (white) as a `PointCloud`; the policy's
//! chunk as `PosesInFrame` in the world frame; the commanded gripper, joint targets and hold
//! reason, the measured gripper pose, gripper and joints, and the episode commands the matcher
//! accepted (`/episode`), as JSON with their schemas. That is enough to play a recording back
//! through the pipeline ([`crate::replay`]). The camera transforms are logged when a camera
//! first appears or moves (and again at the start of each part), the gripper's with each robot
//! state. A long recording goes on in parts (`recording.split-seconds`; [`part_path`]), each
//! closed with the outcomes of the episodes that ended while it was open.

use std::{
    cell::{Cell, RefCell},
    collections::{BTreeMap, BTreeSet},
    fs::File,
    io::BufWriter,
    path::{Path, PathBuf},
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use anyhow::Context as _;
use foxglove::{
    Channel, Context, McapWriterHandle,
    messages::{CameraCalibration, FrameTransforms, PointCloud, PosesInFrame, RawImage, Timestamp},
};
use iceoryx2::{
    prelude::{CallbackProgression, SignalHandlingMode, WaitSetBuilder},
    waitset::WaitSetRunResult,
};
use matching_client::services::{Services, Svc, ipc};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, CloudPoint, EpisodeControl, GRIPPER_NODES, KeypointFrame,
    KeypointGraphHeader, MAX_JOINTS, RobotState, SCENE_NODES, SceneFrameHeader, episode,
    services as names,
};
use matching_plot::PALETTE;
use serde::{Deserialize, Serialize};

use crate::{
    config::Config,
    scene_messages::{
        ANCHORS_TOPIC, CapturedFrame, SCENE_FRAME_TOPIC, TF_TOPIC, WallClock, camera_topic,
        coloured_cloud, frame_messages, pose, stamp, transform, unix_nanos,
    },
};

/// The recording's clock: capture stamps (monotonic) moved onto the wall clock, and log times
/// (the wall clock when a message is logged) that never go backwards, per channel and overall.
struct Clock {
    /// Monotonic stamps on the wall clock.
    wall: WallClock,
    /// The last log time handed out.
    last_log: Cell<u64>,
}

impl Clock {
    fn new() -> Self {
        Self {
            wall: WallClock::now(),
            last_log: Cell::new(unix_nanos()),
        }
    }

    /// Monotonic `nanos` as Unix nanoseconds.
    fn unix(&self, nanos: u64) -> u64 {
        self.wall.unix(nanos)
    }

    /// Monotonic `nanos` as a Unix timestamp.
    fn wall(&self, nanos: u64) -> Timestamp {
        stamp(self.unix(nanos))
    }

    /// The log time of a message logged now.
    fn log_time(&self) -> u64 {
        let now = unix_nanos().max(self.last_log.get());
        self.last_log.set(now);
        now
    }
}

/// `/arm_command`: what the planner commands besides the pose (`/arm_command/target`).
#[derive(Serialize, schemars::JsonSchema)]
pub struct CommandedArm {
    /// The episode the command belongs to.
    pub episode: u64,
    /// The gripper is commanded closed.
    pub gripper_close: bool,
    /// Why the arm holds (`moving` when it does not: see `matchingd status`).
    pub hold: String,
    /// The IK joint targets (empty without an arm configured), rad or m.
    pub joint_targets: Vec<f32>,
    /// After this Unix time the command must not be executed, nanoseconds.
    pub deadline_unix_nanos: u64,
}

/// `/robot_state`: what the arm measures (the gripper pose is also in `/tf`, as `gripper`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct MeasuredArm {
    /// When it was measured, Unix nanoseconds.
    pub capture_unix_nanos: u64,
    /// `world_from_gripper`, `[x, y, z, qx, qy, qz, qw]`, metres.
    pub world_from_gripper: [f32; 7],
    /// The gripper is closed.
    pub gripper_closed: bool,
    /// The joint positions (empty when the driver sends none), rad or m.
    pub joints: Vec<f32>,
}

/// `/episode`: an episode command the matcher accepted (its episode state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct EpisodeEvent {
    /// When the client sent it, Unix nanoseconds.
    pub sent_unix_nanos: u64,
    /// The episode.
    pub episode: u64,
    /// `start` or `stop`.
    pub command: String,
    /// The demos it imitates (a start), empty for a stop.
    pub demos: Vec<u64>,
}

struct Channels {
    clock: Clock,
    clouds: Vec<Channel<PointCloud>>,
    images: Vec<Channel<RawImage>>,
    calibrations: Vec<Channel<CameraCalibration>>,
    /// The last camera poses logged to `/tf`, by camera.
    camera_poses: RefCell<Vec<Option<[f32; 7]>>>,
    anchors: Channel<PointCloud>,
    tf: Channel<FrameTransforms>,
    targets: Channel<PosesInFrame>,
    commanded: Channel<CommandedArm>,
    measured: Channel<MeasuredArm>,
    frames: Channel<CapturedFrame>,
    episodes: Channel<EpisodeEvent>,
    graph: Channel<PointCloud>,
    chunk: Channel<PosesInFrame>,
}

/// One channel per camera, `/camera_N/<what>`.
fn per_camera<T: foxglove::Encode>(context: &Arc<Context>, what: &str) -> Vec<Channel<T>> {
    (0..matching_ipc_schema::MAX_CAMERAS)
        .map(|c| context.channel_builder(camera_topic(c, what)).build())
        .collect()
}

impl Channels {
    fn new(context: &Arc<Context>) -> Self {
        Self {
            clock: Clock::new(),
            clouds: per_camera(context, "points"),
            images: per_camera(context, "image"),
            calibrations: per_camera(context, "calibration"),
            camera_poses: RefCell::new(vec![None; matching_ipc_schema::MAX_CAMERAS]),
            anchors: context.channel_builder(ANCHORS_TOPIC).build(),
            tf: context.channel_builder(TF_TOPIC).build(),
            targets: context.channel_builder("/arm_command/target").build(),
            commanded: context.channel_builder("/arm_command").build(),
            measured: context.channel_builder("/robot_state").build(),
            frames: context.channel_builder(SCENE_FRAME_TOPIC).build(),
            episodes: context.channel_builder("/episode").build(),
            graph: context.channel_builder("/keypoint_graph/nodes").build(),
            chunk: context.channel_builder("/action_chunk/poses").build(),
        }
    }

    fn frame(&self, h: &SceneFrameHeader, points: &[CloudPoint]) {
        let count = (h.camera_count as usize).min(h.cameras.len());
        let m = frame_messages(
            self.clock.unix(h.header.capture_stamp_nanos),
            &h.cameras[..count],
            points,
            h.anchor_points as usize,
            (h.world_from_gripper, h.gripper_closed != 0),
            &mut self.camera_poses.borrow_mut(),
        );
        for (c, (calibration, image, cloud)) in m.cameras.iter().enumerate() {
            self.calibrations[c].log_with_time(calibration, self.clock.log_time());
            self.images[c].log_with_time(image, self.clock.log_time());
            self.clouds[c].log_with_time(cloud, self.clock.log_time());
        }
        // The cameras' poses before the frame's end (`/scene_frame`), for a reader to place
        // them.
        if let Some(moved) = &m.moved {
            self.tf.log_with_time(moved, self.clock.log_time());
        }
        self.anchors
            .log_with_time(&m.anchors, self.clock.log_time());
        self.frames.log_with_time(&m.frame, self.clock.log_time());
    }

    /// An episode command the matcher accepted.
    fn episode(&self, control: &EpisodeControl) {
        let command = match control.command {
            episode::START => "start",
            episode::STOP => "stop",
            _ => return,
        };
        let demos = (control.demo_count as usize).min(control.demo_ids.len());
        self.episodes.log_with_time(
            &EpisodeEvent {
                sent_unix_nanos: self.clock.unix(control.header.capture_stamp_nanos),
                episode: control.episode_id,
                command: command.to_owned(),
                demos: if command == "start" {
                    control.demo_ids[..demos].to_vec()
                } else {
                    Vec::new()
                },
            },
            self.clock.log_time(),
        );
    }

    fn command(&self, c: &ArmCommand) {
        let t = self.clock.wall(c.header.capture_stamp_nanos);
        self.targets.log_with_time(
            &PosesInFrame {
                timestamp: Some(t),
                frame_id: "world".into(),
                poses: vec![pose(&c.world_from_gripper)],
            },
            self.clock.log_time(),
        );
        self.commanded.log_with_time(
            &CommandedArm {
                episode: c.episode_id,
                gripper_close: c.gripper_close != 0,
                hold: crate::status_cmd::hold_name(c.hold).to_owned(),
                joint_targets: c.joint_targets[..(c.joint_count as usize).min(MAX_JOINTS)].to_vec(),
                deadline_unix_nanos: self.clock.unix(c.deadline_nanos),
            },
            self.clock.log_time(),
        );
    }

    fn state(&self, s: &RobotState) {
        let t = self.clock.wall(s.header.capture_stamp_nanos);
        self.tf.log_with_time(
            &FrameTransforms {
                transforms: vec![transform(t, "gripper", &s.world_from_gripper)],
            },
            self.clock.log_time(),
        );
        self.measured.log_with_time(
            &MeasuredArm {
                capture_unix_nanos: self.clock.unix(s.header.capture_stamp_nanos),
                world_from_gripper: s.world_from_gripper,
                gripper_closed: s.gripper_closed != 0,
                joints: s.joints[..(s.joint_count as usize).min(MAX_JOINTS)].to_vec(),
            },
            self.clock.log_time(),
        );
    }

    /// The current frame of a keypoint graph (its slice's last frame).
    fn graph(&self, h: &KeypointGraphHeader, frames: &[KeypointFrame]) {
        let Some(current) = frames.last() else {
            return;
        };
        let t = self.clock.wall(h.header.capture_stamp_nanos);
        let scene = (0..SCENE_NODES)
            .filter(|&i| current.scene_valid[i] != 0)
            .map(|i| {
                // Objects told apart by the charts' palette (by object index, cycling).
                let colour = PALETTE[current.scene_object[i] as usize % PALETTE.len()];
                (current.scene_nodes[i], colour)
            });
        let gripper = (0..GRIPPER_NODES).map(|i| (current.gripper_nodes[i], [255, 255, 255]));
        self.graph.log_with_time(
            &coloured_cloud(t, scene.chain(gripper)),
            self.clock.log_time(),
        );
    }

    /// A chunk's actions as world-frame poses (a chunk that does not decode is not shown).
    fn chunk(&self, wire: &ActionChunk) {
        let Ok(chunk) = crate::codec::chunk::decode(wire, None) else {
            return;
        };
        let poses = chunk
            .actions
            .iter()
            .map(|a| {
                pose(&matching_geometry::pose::pose_to_array(
                    &(chunk.world_from_current * a.current_from_action),
                ))
            })
            .collect();
        self.chunk.log_with_time(
            &PosesInFrame {
                timestamp: Some(self.clock.wall(wire.header.capture_stamp_nanos)),
                frame_id: "world".into(),
                poses,
            },
            self.clock.log_time(),
        );
    }
}

/// Where the traffic goes: a recording, the live view, or both.
#[derive(Debug, Clone, Default)]
pub struct Sinks {
    /// The MCAP file to write.
    pub file: Option<PathBuf>,
    /// The live view's address and port.
    pub live: Option<(String, u16)>,
}

impl Sinks {
    /// Whether anything is asked for.
    pub fn any(&self) -> bool {
        self.file.is_some() || self.live.is_some()
    }
}

/// The recording's `matchingd` metadata: version, instance and the config as TOML.
pub fn metadata(config: &Config) -> anyhow::Result<BTreeMap<String, String>> {
    Ok(BTreeMap::from([
        ("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ("instance".to_owned(), config.instance.clone()),
        ("config".to_owned(), crate::demo_cmd::toml_of(config)?),
    ]))
}

/// One metadata record per episode outcome the simulator wrote under `data_dir`
/// (`episode_store::outcomes`): named `episode-<id>`, with the failure class and the whole
/// outcome as JSON.
pub fn outcome_metadata(
    data_dir: &Path,
) -> anyhow::Result<Vec<(String, BTreeMap<String, String>)>> {
    crate::episode_store::outcomes(data_dir)?
        .into_iter()
        .map(|(id, outcome)| {
            Ok((
                format!("episode-{id}"),
                BTreeMap::from([
                    ("class".to_owned(), outcome.class.name().to_owned()),
                    ("outcome".to_owned(), serde_json::to_string(&outcome)?),
                ]),
            ))
        })
        .collect()
}

/// Records until `stop` is set: writes `sinks.file` (through the Foxglove SDK's MCAP writer) and
/// serves the live view.
pub fn record(config: &Config, sinks: &Sinks, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let instance = &config.instance;
    let context = Context::new();
    let mut recording = sinks
        .file
        .as_deref()
        .map(|path| Recording::start(config, &context, path))
        .transpose()?;
    let server = sinks
        .live
        .as_ref()
        .map(|(address, port)| {
            let server = foxglove::WebSocketServer::new()
                .name(format!("matchingd {instance}"))
                .context(&context)
                .bind(address.clone(), *port)
                .start_blocking()
                .with_context(|| format!("starting the live view on {address}:{port}"))?;
            tracing::info!(
                "live view on ws://{address}:{} (Foxglove: Open connection → Foxglove WebSocket)",
                server.port()
            );
            anyhow::Ok(server)
        })
        .transpose()?;
    let channels = Channels::new(&context);
    // Runs inside the supervisor, which handles SIGTERM/SIGINT itself.
    let services = Services::without_signal_handling(instance, "matchingd-recorder")?;
    let frames =
        services.slice_subscriber::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?;
    let commands = services.subscriber::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let states = services.subscriber::<RobotState>(names::ROBOT_STATE, 4)?;
    let graphs = services
        .slice_subscriber::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?;
    let chunks = services.subscriber::<ActionChunk>(names::ACTION_CHUNK, 16)?;
    let episodes = services.subscriber::<EpisodeControl>(names::EPISODE_STATE, 4)?;
    let (_, frame_listener) = services.event(names::SCENE_FRAME)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| ipc("recorder waitset")(&e))?;
    let frame_guard = waitset
        .attach_notification(&frame_listener)
        .map_err(|e| ipc("recorder frames")(&e))?;
    let tick = waitset
        .attach_interval(Duration::from_millis(50))
        .map_err(|e| ipc("recorder timer")(&e))?;
    let mut failure = None;
    while !stop.load(Ordering::Relaxed) {
        let result = waitset.wait_and_process_once(|id| {
            let mut step = || -> anyhow::Result<()> {
                // Before the frames: a replay starts the episode where the matcher did.
                while let Some(s) = episodes
                    .receive()
                    .map_err(|e| ipc("recorder receiving episode states")(&e))?
                {
                    channels.episode(s.payload());
                }
                if id.has_event_from(&frame_guard) {
                    frame_listener
                        .try_wait(|_| {})
                        .map_err(|e| ipc("recorder frame events")(&e))?;
                    while let Some(s) = frames
                        .receive()
                        .map_err(|e| ipc("recorder receiving frames")(&e))?
                    {
                        channels.frame(s.user_header(), s.payload());
                    }
                }
                if id.has_event_from(&tick) {
                    if let Some(recording) = &mut recording
                        && recording.due()
                    {
                        recording.next_part(&context)?;
                        channels.camera_poses.borrow_mut().fill(None);
                    }
                    while let Some(s) = commands
                        .receive()
                        .map_err(|e| ipc("recorder receiving commands")(&e))?
                    {
                        channels.command(s.payload());
                    }
                    while let Some(s) = states
                        .receive()
                        .map_err(|e| ipc("recorder receiving robot states")(&e))?
                    {
                        channels.state(s.payload());
                    }
                    while let Some(s) = graphs
                        .receive()
                        .map_err(|e| ipc("recorder receiving keypoint graphs")(&e))?
                    {
                        channels.graph(s.user_header(), s.payload());
                    }
                    while let Some(s) = chunks
                        .receive()
                        .map_err(|e| ipc("recorder receiving chunks")(&e))?
                    {
                        channels.chunk(s.payload());
                    }
                }
                Ok(())
            };
            match step() {
                Ok(()) => CallbackProgression::Continue,
                Err(e) => {
                    failure = Some(e);
                    CallbackProgression::Stop
                }
            }
        });
        if let Some(e) = failure.take() {
            return Err(e);
        }
        match result {
            Ok(WaitSetRunResult::StopRequest) => break,
            // SIGTERM and SIGINT reach the supervisor's `stop` flag (signal-hook), not this
            // WaitSet: an interrupted wait goes round to that flag.
            Ok(_) => {}
            Err(e) => anyhow::bail!("recorder waitset: {e:?}"),
        }
    }
    if let Some(server) = server {
        server.stop().wait_blocking();
    }
    if let Some(recording) = recording {
        recording.close()?;
    }
    Ok(())
}

/// The file of part `part` of the recording `file`: `file` itself for the first, then
/// `STEM-1.EXT`, `STEM-2.EXT`, … beside it.
pub fn part_path(file: &Path, part: usize) -> PathBuf {
    if part == 0 {
        return file.to_path_buf();
    }
    let stem = file.file_stem().unwrap_or_default().to_string_lossy();
    let name = match file.extension() {
        Some(ext) => format!("{stem}-{part}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{part}"),
    };
    file.with_file_name(name)
}

/// The files in `file`'s folder that are later parts of the recording `file` ([`part_path`] of
/// a part ≥ 1), in the parts' order.
fn existing_later_parts(file: &Path) -> Vec<PathBuf> {
    let folder = match file.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => parent,
        _ => Path::new("."),
    };
    let Ok(entries) = std::fs::read_dir(folder) else {
        return Vec::new();
    };
    let stem = format!(
        "{}-",
        file.file_stem().unwrap_or_default().to_string_lossy()
    );
    let mut found: Vec<(usize, PathBuf)> = entries
        .flatten()
        .filter_map(|entry| {
            let name = entry.file_name().to_string_lossy().into_owned();
            let number = name.strip_prefix(&stem)?.split('.').next()?;
            let part = number.parse::<usize>().ok().filter(|&part| part >= 1)?;
            let path = part_path(file, part);
            (path.file_name() == Some(entry.file_name().as_os_str())).then_some((part, path))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, path)| path).collect()
}

/// The MCAP recording, written in parts.
struct Recording {
    file: PathBuf,
    part: usize,
    /// The open part's writer (`None` once closed).
    writer: Option<McapWriterHandle<BufWriter<File>>>,
    opened: Instant,
    /// A part's length; `None`: one part.
    split: Option<Duration>,
    metadata: BTreeMap<String, String>,
    data_dir: PathBuf,
    /// The outcome records already written (each goes into the part that was open when its
    /// episode ended).
    outcomes_written: BTreeSet<String>,
}

impl Recording {
    /// Creates the first part, `file`.
    fn start(config: &Config, context: &Arc<Context>, file: &Path) -> anyhow::Result<Self> {
        let seconds = config.recording.split_seconds;
        // Refused here rather than when the part is due, which would stop the running daemon.
        let later = if seconds > 0 {
            existing_later_parts(file)
        } else {
            Vec::new()
        };
        if let Some(first) = later.first() {
            anyhow::bail!(
                "the recording {} would go on in {}, which exists already ({} such part files): \
                 move them away or record to another file",
                file.display(),
                first.display(),
                later.len()
            );
        }
        let metadata = metadata(config)?;
        Ok(Self {
            writer: Some(Self::open(context, file, &metadata)?),
            file: file.to_path_buf(),
            part: 0,
            opened: Instant::now(),
            split: (seconds > 0).then(|| Duration::from_secs(seconds)),
            metadata,
            data_dir: config.data_dir.clone(),
            outcomes_written: BTreeSet::new(),
        })
    }

    fn open(
        context: &Arc<Context>,
        path: &Path,
        metadata: &BTreeMap<String, String>,
    ) -> anyhow::Result<McapWriterHandle<BufWriter<File>>> {
        let writer = context
            .mcap_writer()
            .create_new_buffered_file(path)
            .with_context(|| format!("creating the recording {}", path.display()))?;
        writer
            .write_metadata("matchingd", metadata.clone())
            .map_err(|e| anyhow::anyhow!("writing {}'s metadata: {e}", path.display()))?;
        Ok(writer)
    }

    /// Whether the open part has run its length.
    fn due(&self) -> bool {
        self.split
            .is_some_and(|split| self.opened.elapsed() >= split)
    }

    /// Closes the open part and opens the next.
    fn next_part(&mut self, context: &Arc<Context>) -> anyhow::Result<()> {
        let next = part_path(&self.file, self.part + 1);
        let writer = Self::open(context, &next, &self.metadata)?;
        if let Some(done) = self.writer.replace(writer) {
            self.finish(done)?;
        }
        self.part += 1;
        self.opened = Instant::now();
        tracing::info!(file = %next.display(), part = self.part, "recorder: a new part");
        Ok(())
    }

    /// Writes the outcomes not yet written into `writer`'s part, and closes it.
    fn finish(&mut self, writer: McapWriterHandle<BufWriter<File>>) -> anyhow::Result<()> {
        let path = part_path(&self.file, self.part);
        for (name, record) in outcome_metadata(&self.data_dir)? {
            if self.outcomes_written.insert(name.clone()) {
                writer
                    .write_metadata(&name, record)
                    .map_err(|e| anyhow::anyhow!("writing {}'s {name}: {e}", path.display()))?;
            }
        }
        writer
            .close()
            .map_err(|e| anyhow::anyhow!("closing the recording {}: {e}", path.display()))?;
        Ok(())
    }

    /// Closes the last part.
    fn close(mut self) -> anyhow::Result<()> {
        match self.writer.take() {
            Some(writer) => self.finish(writer),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_part_is_the_file_itself_and_later_parts_are_numbered_beside_it() {
        let file = Path::new("/data/run.mcap");
        assert_eq!(part_path(file, 0), file);
        assert_eq!(part_path(file, 1), Path::new("/data/run-1.mcap"));
        assert_eq!(part_path(file, 12), Path::new("/data/run-12.mcap"));
        assert_eq!(part_path(Path::new("rec"), 2), Path::new("rec-2"));
    }

    #[test]
    fn only_files_named_as_later_parts_of_the_recording_are_found() {
        #![allow(clippy::unwrap_used)]
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "run.mcap",
            "run-2.mcap",
            "run-10.mcap",
            "run-02.mcap",
            "run-0.mcap",
            "run-x.mcap",
            "run-3.txt",
            "other-1.mcap",
        ] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        let file = dir.path().join("run.mcap");
        assert_eq!(
            existing_later_parts(&file),
            [
                dir.path().join("run-2.mcap"),
                dir.path().join("run-10.mcap")
            ]
        );
        assert!(existing_later_parts(&dir.path().join("fresh.mcap")).is_empty());
    }

    #[test]
    fn a_recording_that_would_go_on_in_an_existing_part_is_refused_at_its_start() {
        #![allow(clippy::unwrap_used)]
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("run-3.mcap"), b"an earlier run").unwrap();
        let file = dir.path().join("run.mcap");
        let refused = Recording::start(&Config::default(), &Context::new(), &file)
            .err()
            .unwrap()
            .to_string();
        assert!(
            refused.contains("run-3.mcap") && refused.contains("exists already"),
            "{refused}"
        );
        assert!(!file.exists());
        assert_eq!(
            std::fs::read(dir.path().join("run-3.mcap")).unwrap(),
            b"an earlier run"
        );
        // One part only: nothing later can be overwritten.
        let one_part = Config {
            recording: crate::config::RecordingConfig { split_seconds: 0 },
            data_dir: dir.path().join("data"),
            ..Config::default()
        };
        Recording::start(&one_part, &Context::new(), &file)
            .unwrap()
            .close()
            .unwrap();
        assert!(file.exists());
    }
}
