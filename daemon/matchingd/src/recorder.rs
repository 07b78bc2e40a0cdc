//! `matchingd run --record FILE` and the live view (`[live-view]`): the daemon's traffic with
//! Foxglove's well-known schemas, to an MCAP file that opens in Foxglove as it is and to a
//! Foxglove WebSocket server, through one Foxglove context whose channels log to both sinks.
//! Log times are wall-clock (Unix) times of logging, never going backwards; each message's own
//! timestamp is its capture stamp moved onto the wall clock. The recording's metadata record
//! `matchingd` holds the version, the instance and the config (seeds included); one record per
//! episode, `episode-<id>`, its outcome as the simulator traced it (failure class, and the whole
//! `matching_sim::outcome::EpisodeOutcome` as JSON), written as the recording closes after the
//! roles have stopped. Channels: per camera an organized `PointCloud` (world frame, with the
//! source's labels: [`LABELLED_POINT_STRIDE`]), a `RawImage` (rgb8) and a `CameraCalibration`;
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
    messages::{
        CameraCalibration, FrameTransform, FrameTransforms, PackedElementField, PointCloud, Pose,
        PosesInFrame, Quaternion, RawImage, Timestamp, Vector3, packed_element_field::NumericType,
    },
};
use iceoryx2::prelude::{CallbackProgression, SignalHandlingMode, WaitSetBuilder};
use matching_client::services::{Services, Svc, ipc};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, CloudPoint, EpisodeControl, GRIPPER_NODES, KeypointFrame,
    KeypointGraphHeader, MAX_JOINTS, NO_ANCHOR, RobotState, SCENE_NODES, SceneFrameHeader, episode,
    services as names,
};
use matching_plot::PALETTE;
use serde::{Deserialize, Serialize};

use crate::config::Config;

/// The recording's clock: capture stamps (monotonic) moved onto the wall clock, and log times
/// (the wall clock when a message is logged) that never go backwards, per channel and overall.
struct Clock {
    /// Unix time minus monotonic time when the recorder started, nanoseconds.
    wall_minus_monotonic: i128,
    /// The last log time handed out.
    last_log: Cell<u64>,
}

impl Clock {
    fn new() -> Self {
        let wall = unix_nanos();
        Self {
            wall_minus_monotonic: i128::from(wall) - i128::from(matching_client::monotonic_nanos()),
            last_log: Cell::new(wall),
        }
    }

    /// Monotonic `nanos` as Unix nanoseconds.
    fn unix(&self, nanos: u64) -> u64 {
        (i128::from(nanos) + self.wall_minus_monotonic).clamp(0, i128::from(u64::MAX)) as u64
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

/// The wall clock, Unix nanoseconds.
fn unix_nanos() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn stamp(nanos: u64) -> Timestamp {
    Timestamp::new(
        (nanos / 1_000_000_000) as u32,
        (nanos % 1_000_000_000) as u32,
    )
}

fn pose(p: &[f32; 7]) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: p[0].into(),
            y: p[1].into(),
            z: p[2].into(),
        }),
        orientation: Some(Quaternion {
            x: p[3].into(),
            y: p[4].into(),
            z: p[5].into(),
            w: p[6].into(),
        }),
    }
}

fn transform(time: Timestamp, child: &str, p: &[f32; 7]) -> FrameTransform {
    let Pose {
        position,
        orientation,
    } = pose(p);
    FrameTransform {
        timestamp: Some(time),
        parent_frame_id: "world".into(),
        child_frame_id: child.into(),
        translation: position,
        rotation: orientation,
    }
}

fn field(name: &str, offset: u32, kind: NumericType) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: kind as i32,
    }
}

/// The layout of the recording's camera and anchor clouds, 24 bytes a point: the world-frame
/// position (`x`, `y`, `z`, f32; NaN where a pixel has no depth return, so a camera's cloud stays
/// organized, row after row), the colour (`red`, `green`, `blue`, `alpha`, u8), the source's
/// object and part labels (`object_id`, `part_id`, u8) and the ground-truth anchor (`anchor`,
/// u32, [`NO_ANCHOR`] for none). [`crate::replay`] reads it back.
pub const LABELLED_POINT_STRIDE: u32 = 24;

/// `x`, `y`, `z` (f32) and `red`, `green`, `blue`, `alpha` (u8): a point's first 16 bytes in
/// both layouts.
fn xyz_rgba_fields() -> Vec<PackedElementField> {
    vec![
        field("x", 0, NumericType::Float32),
        field("y", 4, NumericType::Float32),
        field("z", 8, NumericType::Float32),
        field("red", 12, NumericType::Uint8),
        field("green", 13, NumericType::Uint8),
        field("blue", 14, NumericType::Uint8),
        field("alpha", 15, NumericType::Uint8),
    ]
}

/// A world-frame cloud of `data`, points of `stride` bytes laid out as `fields`.
fn world_cloud(
    time: Timestamp,
    stride: u32,
    fields: Vec<PackedElementField>,
    data: Vec<u8>,
) -> PointCloud {
    PointCloud {
        timestamp: Some(time),
        frame_id: "world".into(),
        pose: Some(pose(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])),
        point_stride: stride,
        fields,
        data: data.into(),
    }
}

/// A world-frame cloud of `points` in the labelled layout ([`LABELLED_POINT_STRIDE`]).
pub fn labelled_cloud<'p>(
    time: Timestamp,
    points: impl Iterator<Item = &'p CloudPoint>,
) -> PointCloud {
    let mut data = Vec::new();
    for p in points {
        for v in p.position_in_world {
            let v = if p.valid == 1 { v } else { f32::NAN };
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&p.rgb);
        data.extend_from_slice(&[255, p.object_id, p.part_id, 0, 0]);
        data.extend_from_slice(&p.anchor.to_le_bytes());
    }
    let mut fields = xyz_rgba_fields();
    fields.extend([
        field("object_id", 16, NumericType::Uint8),
        field("part_id", 17, NumericType::Uint8),
        field("anchor", 20, NumericType::Uint32),
    ]);
    world_cloud(time, LABELLED_POINT_STRIDE, fields, data)
}

/// A world-frame cloud of `points` (position, colour), xyz f32 and rgba u8 (16-byte stride).
fn coloured_cloud(
    time: Timestamp,
    points: impl Iterator<Item = ([f32; 3], [u8; 3])>,
) -> PointCloud {
    let mut data = Vec::new();
    for (position, rgb) in points {
        for v in position {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&rgb);
        data.push(255);
    }
    world_cloud(time, 16, xyz_rgba_fields(), data)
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

/// `/scene_frame`: a scene frame besides its clouds, logged after them, so it closes the
/// frame: its clouds (`/camera_N/points`, organized) and anchors (`/ground_truth/anchors`)
/// carry its capture time as their timestamp; the cameras' intrinsics are in
/// `/camera_N/calibration` and their poses in `/tf`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CapturedFrame {
    /// When it was captured, Unix nanoseconds.
    pub capture_unix_nanos: u64,
    /// Its cameras (`camera_0` …).
    pub cameras: u32,
    /// `world_from_gripper` at capture, `[x, y, z, qx, qy, qz, qw]`, metres.
    pub world_from_gripper: [f32; 7],
    /// The gripper was closed at capture.
    pub gripper_closed: bool,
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
        .map(|c| {
            context
                .channel_builder(format!("/camera_{c}/{what}"))
                .build()
        })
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
            anchors: context.channel_builder("/ground_truth/anchors").build(),
            tf: context.channel_builder("/tf").build(),
            targets: context.channel_builder("/arm_command/target").build(),
            commanded: context.channel_builder("/arm_command").build(),
            measured: context.channel_builder("/robot_state").build(),
            frames: context.channel_builder("/scene_frame").build(),
            episodes: context.channel_builder("/episode").build(),
            graph: context.channel_builder("/keypoint_graph/nodes").build(),
            chunk: context.channel_builder("/action_chunk/poses").build(),
        }
    }

    fn frame(&self, h: &SceneFrameHeader, points: &[CloudPoint]) {
        let capture = self.clock.unix(h.header.capture_stamp_nanos);
        let t = stamp(capture);
        let cameras = &h.cameras[..(h.camera_count as usize)
            .min(h.cameras.len())
            .min(self.clouds.len())];
        let mut moved = Vec::new();
        let mut logged = 0;
        for (c, cam) in cameras.iter().enumerate() {
            // Crafted sizes must not overflow: a camera whose points are not there is skipped.
            let n = cam.width as usize * cam.height as usize;
            let Some(view) = (cam.first_point as usize)
                .checked_add(n)
                .and_then(|end| points.get(cam.first_point as usize..end))
            else {
                break;
            };
            logged += 1;
            let name = format!("camera_{c}");
            let mut poses = self.camera_poses.borrow_mut();
            if poses[c] != Some(cam.world_from_camera) {
                poses[c] = Some(cam.world_from_camera);
                moved.push(transform(t, &name, &cam.world_from_camera));
            }
            let [fx, fy, cx, cy] = cam.k.map(f64::from);
            self.calibrations[c].log_with_time(
                &CameraCalibration {
                    timestamp: Some(t),
                    frame_id: name.clone(),
                    width: cam.width,
                    height: cam.height,
                    distortion_model: "plumb_bob".into(),
                    d: vec![0.0; 5],
                    k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                    r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                },
                self.clock.log_time(),
            );
            self.images[c].log_with_time(
                &RawImage {
                    timestamp: Some(t),
                    frame_id: name,
                    width: cam.width,
                    height: cam.height,
                    encoding: "rgb8".into(),
                    step: cam.width.saturating_mul(3),
                    data: view.iter().flat_map(|p| p.rgb).collect::<Vec<u8>>().into(),
                },
                self.clock.log_time(),
            );
            self.clouds[c].log_with_time(&labelled_cloud(t, view.iter()), self.clock.log_time());
        }
        // The cameras' poses before the frame's end (`/scene_frame`), for a reader to place
        // them.
        if !moved.is_empty() {
            self.tf.log_with_time(
                &FrameTransforms { transforms: moved },
                self.clock.log_time(),
            );
        }
        let anchors = points[points.len().saturating_sub(h.anchor_points as usize)..]
            .iter()
            .filter(|p| p.anchor != NO_ANCHOR);
        self.anchors
            .log_with_time(&labelled_cloud(t, anchors), self.clock.log_time());
        self.frames.log_with_time(
            &CapturedFrame {
                capture_unix_nanos: capture,
                cameras: logged,
                world_from_gripper: h.world_from_gripper,
                gripper_closed: h.gripper_closed != 0,
            },
            self.clock.log_time(),
        );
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
        if crate::roles::should_stop(result)? {
            break;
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
