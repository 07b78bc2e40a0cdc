//! The daemon's TOML configuration: unknown keys are refused, values are checked at start-up and an
//! error names the key and the bad value.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::ValueEnum;
use matching_sim::scenario::ScenarioConfig;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// The config file `matchingd run`, `status`, `stop` and `config` read when given no `--config`
/// and it exists (the package installs it).
pub const SYSTEM_CONFIG: &str = "/etc/matchingd/matchingd.toml";

/// Where a command's config came from ([`Config::resolve`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConfigSource {
    /// A file: `--config`'s, or [`SYSTEM_CONFIG`].
    File(PathBuf),
    /// The embedded default ([`Config::embedded`]).
    Embedded,
}

impl std::fmt::Display for ConfigSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::File(path) => write!(f, "{}", path.display()),
            Self::Embedded => f.write_str("the embedded default"),
        }
    }
}

/// matchingd's directory under the user's state directory (XDG): `$XDG_STATE_HOME/matchingd`
/// when that is an absolute path, else `$HOME/.local/state/matchingd`.
pub fn user_state_dir(
    xdg_state_home: Option<std::ffi::OsString>,
    home: Option<std::ffi::OsString>,
) -> anyhow::Result<PathBuf> {
    match (xdg_state_home.map(PathBuf::from), home.map(PathBuf::from)) {
        (Some(xdg), _) if xdg.is_absolute() => Ok(xdg.join("matchingd")),
        (_, Some(home)) if home.is_absolute() => Ok(home.join(".local/state/matchingd")),
        _ => bail!(
            "no state directory for the embedded default's data: neither XDG_STATE_HOME nor HOME \
             is an absolute path (set one, or pass --config with a data-dir)"
        ),
    }
}

/// The whole configuration.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct Config {
    /// Prefix of every iceoryx2 service (`matchingd/<instance>/...`): one per daemon on a host.
    pub instance: String,
    /// Where demos are persisted.
    pub data_dir: PathBuf,
    /// Supervisor settings.
    pub supervisor: SupervisorConfig,
    /// The simulator (the embedded default robot and cameras).
    pub sim: SimConfig,
    /// The capture role (a camera source replaying a recording).
    pub capture: CaptureConfig,
    /// The matcher.
    pub matcher: MatcherConfig,
    /// The policy.
    pub policy: PolicyConfig,
    /// The planner.
    pub planner: PlannerConfig,
    /// The live view (`[live-view]`).
    pub live_view: LiveViewConfig,
    /// The recording of `matchingd run --record FILE` (`[recording]`).
    pub recording: RecordingConfig,
    /// How each role waits for its messages and which CPUs it runs on (`[scheduling.ROLE]`).
    pub scheduling: SchedulingConfig,
}

/// How each role waits for its messages and which CPUs it runs on.
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct SchedulingConfig {
    /// The simulator.
    pub sim: RoleScheduling,
    /// The capture role.
    pub capture: RoleScheduling,
    /// The matcher.
    pub matcher: RoleScheduling,
    /// The policy.
    pub policy: RoleScheduling,
    /// The planner.
    pub planner: RoleScheduling,
}

impl SchedulingConfig {
    /// The settings of `role`.
    pub fn of(&self, role: Role) -> &RoleScheduling {
        match role {
            Role::Sim => &self.sim,
            Role::Capture => &self.capture,
            Role::Matcher => &self.matcher,
            Role::Policy => &self.policy,
            Role::Planner => &self.planner,
        }
    }
}

/// How a role waits for its next message (`scheduling.ROLE.wait`).
#[derive(
    Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, ValueEnum, JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum WaitKind {
    /// Sleep until a message arrives: no CPU while idle; each message pays the wake-up.
    #[default]
    Block,
    /// Poll without sleeping: no wake-up latency, one core at 100 % (pin the role with `cpus`).
    Spin,
    /// Poll for `spin-us` after each message, then sleep.
    SpinThenBlock,
}

/// One role's scheduling.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct RoleScheduling {
    /// `block`, `spin` or `spin-then-block` (see `bench/RESULTS.md`, "IPC hop", for what each
    /// costs and gains).
    pub wait: WaitKind,
    /// How long `spin-then-block` polls after a message, microseconds.
    pub spin_us: u64,
    /// The CPUs the role's process runs on (`sched_setaffinity`); empty: any.
    pub cpus: Vec<usize>,
}

impl Default for RoleScheduling {
    fn default() -> Self {
        Self {
            wait: WaitKind::Block,
            spin_us: matching_client::wait::DEFAULT_SPIN.as_micros() as u64,
            cpus: Vec::new(),
        }
    }
}

impl RoleScheduling {
    /// The waiting strategy.
    pub fn wait(&self) -> matching_client::wait::Wait {
        use matching_client::wait::Wait;
        match self.wait {
            WaitKind::Block => Wait::Block,
            WaitKind::Spin => Wait::Spin,
            WaitKind::SpinThenBlock => Wait::SpinThenBlock {
                spin: std::time::Duration::from_micros(self.spin_us),
            },
        }
    }
}

/// The live view: a Foxglove WebSocket server showing the recording's channels (clouds, images,
/// calibrations, transforms, anchors, arm command targets) while the daemon runs; open it in
/// Foxglove with "Open connection" → "Foxglove WebSocket" → `ws://ADDRESS:PORT`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct LiveViewConfig {
    /// Serve the live view.
    pub enabled: bool,
    /// The address the server listens on: localhost unless set (the stream is not
    /// authenticated; reach it from another machine through an SSH tunnel).
    pub address: String,
    /// Its TCP port (Foxglove's default 8765).
    pub port: u16,
}

impl Default for LiveViewConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            address: "127.0.0.1".into(),
            port: 8765,
        }
    }
}

/// The recording of `matchingd run --record FILE`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct RecordingConfig {
    /// Close the recording and go on in a new part after this many seconds: `FILE`, then
    /// `STEM-1.EXT`, `STEM-2.EXT`, … beside it, each a complete MCAP file with the metadata and
    /// the camera transforms. The writer keeps a part's index in memory until it closes it, so
    /// parts keep a long run's memory flat. 0: one file however long the run.
    pub split_seconds: u64,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self { split_seconds: 600 }
    }
}

/// Supervisor settings.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct SupervisorConfig {
    /// The roles to run, each as its own process.
    pub roles: Vec<Role>,
    /// A role whose last heartbeat is older than this is restarted, milliseconds.
    pub heartbeat_timeout_ms: u64,
    /// First restart delay, milliseconds; doubles per consecutive restart.
    pub restart_backoff_ms: u64,
    /// Largest restart delay, milliseconds.
    pub max_restart_backoff_ms: u64,
}

/// The simulator.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct SimConfig {
    /// The simulated scenario: task set, layouts and cameras (`[sim.scenario]`).
    pub scenario: ScenarioConfig,
    /// What the simulated arm executes: `pose` (each command's gripper pose) or `joints` (its
    /// IK joint targets, through forward kinematics of `planner.robot`).
    pub execute: Execute,
    /// Scene frames per second.
    pub camera_hz: f64,
    /// How the simulated world's time runs: `realtime` (it follows the monotonic clock and the
    /// pipeline keeps up or not, as on a robot) or `lockstep` (a simulated clock that advances one
    /// controller period at a time and waits for the pipeline: outcomes do not depend on machine
    /// load and a seed reproduces exactly).
    pub clock: SimClock,
}

/// A choice's name as the config and the command line spell it.
fn choice_name<T: ValueEnum>(choice: &T, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
    match choice.to_possible_value() {
        Some(value) => f.write_str(value.get_name()),
        None => Ok(()),
    }
}

/// Each choice displays as it is spelt in the config.
macro_rules! display_as_spelt {
    ($($choice:ty),*) => {$(
        impl std::fmt::Display for $choice {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                choice_name(self, f)
            }
        }
    )*};
}

display_as_spelt!(Role, Execute, SimClock, Matching, PolicyKind, WaitKind);

/// A role the supervisor runs as its own process (`supervisor.roles`).
#[derive(
    Debug,
    Clone,
    Copy,
    Deserialize,
    Serialize,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    ValueEnum,
    JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// The embedded simulated robot and cameras.
    Sim,
    /// A camera source replaying a MatchingEngine task set.
    Capture,
    /// Demos, episodes, frame → keypoint graph.
    Matcher,
    /// Request → chunk.
    Policy,
    /// Chunks → arm commands.
    Planner,
}

impl Role {
    /// The code its heartbeats carry (`matching_ipc_schema::role`).
    pub fn code(self) -> u32 {
        use matching_ipc_schema::role;
        match self {
            Role::Sim => role::SIM,
            Role::Capture => role::CAPTURE,
            Role::Matcher => role::MATCHER,
            Role::Policy => role::POLICY,
            Role::Planner => role::PLANNER,
        }
    }

    /// Its name as the config spells it.
    pub fn name(self) -> &'static str {
        match self {
            Role::Sim => "sim",
            Role::Capture => "capture",
            Role::Matcher => "matcher",
            Role::Policy => "policy",
            Role::Planner => "planner",
        }
    }

    /// Whether the planner's chunks depend on it (a camera source, the matcher, the policy).
    pub fn is_upstream_of_planner(self) -> bool {
        self != Role::Planner
    }

    /// The role whose heartbeats carry `code`.
    pub fn from_code(code: u32) -> Option<Role> {
        Role::value_variants()
            .iter()
            .copied()
            .find(|r| r.code() == code)
    }
}

/// What the simulated arm executes (`sim.execute`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, ValueEnum, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Execute {
    /// Each command's gripper pose.
    Pose,
    /// Each command's IK joint targets, through forward kinematics of `planner.robot`.
    Joints,
}

/// Where the matcher's correspondences come from (`matcher.matching`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, ValueEnum, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Matching {
    /// The simulator's ground-truth anchors.
    Gt,
    /// RGB-D only: view alignment and dense matching, then tracking.
    TwoStage,
    /// RGB-D only, the ablation: descriptors fused and matched in 3D, then tracking.
    Naive,
}

/// Which policy answers chunk requests (`policy.kind`).
#[derive(
    Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, ValueEnum, JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// The diffusion policy on `policy.checkpoint`.
    #[default]
    Learned,
    /// The retargeting baseline: the demo's gripper poses moved with each object.
    Retarget,
}

/// Where the learned policy's network runs (`policy.device`).
#[derive(
    Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, ValueEnum, JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyDevice {
    /// This machine's CPU engine.
    #[default]
    Cpu,
    /// The first GPU wgpu finds (Vulkan, Metal or DX12), the demo segment cached on it; the CPU,
    /// with a logged reason, when there is none or this build lacks the `gpu` feature.
    Gpu,
}

/// How the simulator's time runs (`sim.clock`).
#[derive(
    Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, ValueEnum, JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum SimClock {
    /// The monotonic clock: frames at `sim.camera-hz`, commands applied as they arrive, every
    /// role on its own timers. The figure that counts for deployment.
    #[default]
    Realtime,
    /// A simulated clock: each controller period the simulator renders a frame when one is due
    /// and waits for the matcher's answer to it, publishes the robot state and waits for the
    /// planner's command (which itself waits for the policy's chunk when it asked for one); the
    /// clock stands still between episodes. Every stamp on the wire is simulated time.
    Lockstep,
}

/// What the capture role reads (`capture.source`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum CaptureSource {
    /// A MatchingEngine task-set MCAP file (`capture.file`), replayed at its recorded rate.
    #[default]
    File,
    /// A demo as the matcher persists it (`capture.file`: `data-dir/demos/demo-N.mcap`),
    /// replayed at its recorded rate.
    Demo,
    /// A `matchingd run --record` file (`capture.file`, its later parts after it): its scene
    /// frames, robot states and episode commands played back through the pipeline.
    Recording,
    /// RealSense cameras (`[capture.realsense]`), through the Python client's source.
    Realsense,
}

/// How fast the capture role plays a file (`capture.pace`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum CapturePace {
    /// At the rate it was recorded, each message as long after the first as when recorded.
    #[default]
    Recorded,
    /// As fast as the role can publish (a slow matcher sees the newest frames).
    Fastest,
}

/// The capture role.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct CaptureConfig {
    /// The camera source: `file` (a MatchingEngine task set), `demo` (a persisted demo),
    /// `recording` (a `matchingd run --record` file) or `realsense` (RealSense cameras, or
    /// librealsense recordings of them).
    pub source: CaptureSource,
    /// The MatchingEngine task-set MCAP file (`source = "file"`), the demo (`"demo"`) or the
    /// `run --record` file (`"recording"`; its first part) to play as the camera source.
    pub file: Option<PathBuf>,
    /// Which of a task set's realisations to replay.
    pub realisation: u32,
    /// Start a task set or demo again at its end (a recording plays once, then the role
    /// waits).
    pub r#loop: bool,
    /// `recorded` (the file's own rate) or `fastest`.
    pub pace: CapturePace,
    /// RealSense cameras (`source = "realsense"`).
    pub realsense: RealSenseConfig,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            source: CaptureSource::File,
            file: None,
            realisation: 0,
            r#loop: true,
            pace: CapturePace::Recorded,
            realsense: RealSenseConfig::default(),
        }
    }
}

/// RealSense cameras as the camera source: the capture role runs the Python client's
/// `matching_client.realsense` (pyrealsense2) in its place.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct RealSenseConfig {
    /// The calibration file (TOML, one `[[camera]]` per camera: `serial`, `world-from-camera`
    /// = [x y z qx qy qz qw]; `matching-calibrate` writes it). Its cameras, in its order, are
    /// the scene frames' cameras (1 to 4).
    pub calibration: Option<PathBuf>,
    /// The Python interpreter with the client's `realsense` extra installed
    /// (`pip install 'matching-client[realsense]'`).
    pub python: PathBuf,
    /// Scene frames per second.
    pub rate_hz: f64,
    /// Image width of each camera's depth and colour streams, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The streams' frame rate on the camera.
    pub fps: u32,
    /// A camera that delivers nothing this long is lost (heartbeat flag; the planner holds).
    pub stall_timeout_ms: u64,
    /// How often a lost camera is reopened.
    pub reconnect_ms: u64,
    /// Play the librealsense recordings `<playback>/<serial>.db3` instead of live cameras.
    pub playback: Option<PathBuf>,
    /// Write a librealsense recording `<record>/<serial>.db3` of each live camera.
    pub record: Option<PathBuf>,
}

impl Default for RealSenseConfig {
    fn default() -> Self {
        Self {
            calibration: None,
            python: PathBuf::from("python3"),
            rate_hz: 10.0,
            width: 424,
            height: 240,
            fps: 30,
            stall_timeout_ms: 1000,
            reconnect_ms: 1000,
            playback: None,
            record: None,
        }
    }
}

/// The matcher.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct MatcherConfig {
    /// Where correspondences come from: `gt` (the simulator's ground-truth anchors),
    /// `two-stage` (RGB-D only: view alignment and dense matching, then tracking) or `naive`
    /// (the ablation: descriptors fused in 3D, matched in 3D, then tracking).
    pub matching: Matching,
    /// The built-in descriptor's checkpoint for `two-stage` and `naive` (from `matching-train
    /// train-descriptor`); the one shipped in the build when unset.
    pub descriptor: Option<PathBuf>,
    /// A user-supplied ONNX feature network (DINOv2 / RADIO export, `[1, 3, H, W]` →
    /// `[1, C, h, w]`) to use instead of the built-in descriptor.
    pub onnx_model: Option<PathBuf>,
    /// The ONNX network's input width and height, pixels.
    pub onnx_input_size: [usize; 2],
    /// Demos uploading at once; a further one abandons the one that has waited longest. Each
    /// upload holds its frames' clouds in memory until it is persisted.
    pub max_uploads: usize,
    /// Demos held in memory, prepared for an episode (each about 1.5 MiB with ground-truth
    /// correspondences, more with RGB-D's recordings); the least recently used one beyond it
    /// is let go, and read from its file again when an episode names it. Every demo stays
    /// persisted.
    pub loaded_demos: usize,
    /// Frames in one demo (a demo frame of 3 cameras at 160×120 holds about 1.4 MB of points);
    /// a frame past it is refused (`status::TOO_LARGE`) and the upload abandoned.
    pub max_demo_frames: usize,
    /// An upload without a new frame for this long is abandoned, seconds.
    pub upload_timeout_s: f64,
    /// The longest a demo's preparation or an episode's first RGB-D matching may take, seconds:
    /// the role keeps its heartbeats while one runs, so a slow descriptor is not taken for a hung
    /// role; past it the beats stop and the supervisor restarts the matcher.
    pub slow_step_limit_s: f64,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        let limits = crate::demo_store::UploadLimits::default();
        Self {
            matching: Matching::Gt,
            descriptor: None,
            onnx_model: None,
            onnx_input_size: [224, 224],
            max_uploads: limits.max_uploads,
            loaded_demos: 32,
            max_demo_frames: limits.max_frames,
            upload_timeout_s: limits.timeout.as_secs_f64(),
            slow_step_limit_s: 60.0,
        }
    }
}

impl MatcherConfig {
    /// The limits on demo uploads.
    pub fn upload_limits(&self) -> crate::demo_store::UploadLimits {
        crate::demo_store::UploadLimits {
            max_uploads: self.max_uploads,
            max_frames: self.max_demo_frames,
            timeout: std::time::Duration::from_secs_f64(self.upload_timeout_s),
        }
    }

    /// The matching method of a real-matching setting, `None` for `gt`.
    pub fn method(&self) -> Option<matching_correspond::dense_match::MatchingMethod> {
        use matching_correspond::dense_match::MatchingMethod;
        match self.matching {
            Matching::TwoStage => Some(MatchingMethod::TwoStage),
            Matching::Naive => Some(MatchingMethod::Naive),
            Matching::Gt => None,
        }
    }

    /// How long a slow step may keep the matcher's heartbeats going (`slow-step-limit-s`).
    pub fn slow_step_limit(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(self.slow_step_limit_s)
    }

    /// Where the matcher session's correspondences come from: ground truth, or RGB-D with the
    /// configured method and descriptor and the built-in Lucas-Kanade tracker.
    pub fn correspondences(
        &self,
    ) -> Result<matching_correspond::session::Correspondences, matching_correspond::CorrespondError>
    {
        use matching_correspond::{
            real::{RealConfig, lucas_kanade_factory},
            session::Correspondences,
        };
        Ok(match self.method() {
            None => Correspondences::GroundTruth,
            Some(method) => Correspondences::Rgbd {
                config: RealConfig {
                    method,
                    ..RealConfig::default()
                },
                descriptor: self.load_descriptor()?,
                trackers: lucas_kanade_factory(Default::default()),
            },
        })
    }

    /// The configured descriptor: the ONNX network when one is set, else the built-in one.
    pub fn load_descriptor(
        &self,
    ) -> Result<
        std::sync::Arc<dyn matching_correspond::descriptor::DenseDescriptor>,
        matching_correspond::CorrespondError,
    > {
        use matching_correspond::descriptor::BuiltinDescriptor;
        use matching_descriptor_onnx::{OnnxDescriptor, OnnxDescriptorConfig};
        Ok(match (&self.onnx_model, &self.descriptor) {
            (Some(onnx), _) => std::sync::Arc::new(OnnxDescriptor::load(
                onnx,
                OnnxDescriptorConfig {
                    input_size: (self.onnx_input_size[0], self.onnx_input_size[1]),
                    ..OnnxDescriptorConfig::default()
                },
            )?),
            (None, Some(path)) => std::sync::Arc::new(BuiltinDescriptor::load(path)?),
            (None, None) => std::sync::Arc::new(BuiltinDescriptor::embedded()?),
        })
    }
}

impl PolicyConfig {
    /// Whether the learned (diffusion) policy runs.
    pub fn is_learned(&self) -> bool {
        self.kind == PolicyKind::Learned
    }

    /// The learned policy's network: `checkpoint`'s, else the one built in.
    pub fn load_checkpoint(
        &self,
    ) -> Result<matching_policy::checkpoint::Checkpoint, matching_policy::checkpoint::CheckpointError>
    {
        match &self.checkpoint {
            Some(path) => matching_policy::checkpoint::load(path),
            None => matching_policy::checkpoint::embedded(),
        }
    }

    /// The SHA-256 (hex) of the learned policy's checkpoint file, or of the built-in one's: what
    /// identifies a checkpoint in evaluation results, wherever the file lies.
    pub fn checkpoint_sha256(&self) -> anyhow::Result<String> {
        use sha2::Digest;
        let digest = match &self.checkpoint {
            Some(path) => sha2::Sha256::digest(
                std::fs::read(path)
                    .with_context(|| format!("reading checkpoint {}", path.display()))?,
            ),
            None => sha2::Sha256::digest(matching_policy::checkpoint::EMBEDDED),
        };
        Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
    }
}

/// The policy.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct PolicyConfig {
    /// Which policy answers chunk requests: `learned` (the diffusion policy on `checkpoint`) or
    /// `retarget` (the retargeting baseline: the demo's gripper poses moved with each object).
    pub kind: PolicyKind,
    /// The learned policy's checkpoint (safetensors, see `matching_policy::checkpoint`); the one
    /// shipped in the build (`models/default/policy.safetensors`) when unset.
    pub checkpoint: Option<PathBuf>,
    /// Where the learned policy's network runs: `cpu`, or `gpu` (wgpu; falls back to the CPU,
    /// with a logged reason, when no adapter is found).
    pub device: PolicyDevice,
    /// DDIM steps per chunk (METHOD.md: 4).
    pub denoising_steps: usize,
    /// Seed of the sampler's noise (each chunk of an episode adds its index).
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            kind: PolicyKind::default(),
            checkpoint: None,
            device: PolicyDevice::default(),
            denoising_steps: 4,
            seed: 0,
        }
    }
}

/// The planner.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, JsonSchema)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct PlannerConfig {
    /// `overlap`, `half` or `whole`.
    pub schedule: matching_planner::Schedule,
    /// Arm commands per second.
    pub controller_hz: f64,
    /// Largest gripper speed, m/s.
    pub max_speed_m_s: f32,
    /// Largest gripper rotation speed, rad/s.
    pub max_rotation_rad_s: f32,
    /// Largest gripper acceleration, m/s².
    pub max_acceleration_m_s2: f32,
    /// Largest gripper angular acceleration, rad/s².
    pub max_angular_acceleration_rad_s2: f32,
    /// Smallest x, y, z the gripper is commanded to, world frame, metres.
    pub workspace_min: [f32; 3],
    /// Largest x, y, z.
    pub workspace_max: [f32; 3],
    /// Robot state older than this holds the arm, milliseconds.
    pub state_timeout_ms: u64,
    /// Each arm command expires this long after it is sent, milliseconds.
    pub command_deadline_ms: u64,
    /// A chunk request unanswered this long is sent again, milliseconds.
    pub chunk_timeout_ms: u64,
    /// Chunk requests are at least this far apart, milliseconds.
    pub min_request_interval_ms: u64,
    /// The arm, for joint targets by IK: `generic6` (the bundled 6-DoF arm) or a URDF file;
    /// without one, commands carry only the gripper pose.
    pub robot: Option<String>,
    /// The URDF link the chain starts at (the world frame).
    pub base_link: String,
    /// The URDF link at the gripper's tool centre point.
    pub tool_link: String,
    /// Every joint's acceleration limit, rad/s² (or m/s²), with an arm configured.
    pub max_joint_acceleration: f64,
    /// Real-time (SCHED_FIFO) priority of the planner process, 1–99, or 0 for the normal
    /// scheduler; needs CAP_SYS_NICE or an RLIMIT_RTPRIO (systemd: `LimitRTPRIO=`), and falls back
    /// to the normal scheduler with a warning without them.
    pub realtime_priority: u8,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            instance: "default".into(),
            data_dir: PathBuf::from("out/matchingd"),
            supervisor: SupervisorConfig::default(),
            sim: SimConfig::default(),
            capture: CaptureConfig::default(),
            matcher: MatcherConfig::default(),
            policy: PolicyConfig::default(),
            planner: PlannerConfig::default(),
            live_view: LiveViewConfig::default(),
            recording: RecordingConfig::default(),
            scheduling: SchedulingConfig::default(),
        }
    }
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            roles: vec![Role::Sim, Role::Matcher, Role::Policy, Role::Planner],
            heartbeat_timeout_ms: 3000,
            restart_backoff_ms: 200,
            max_restart_backoff_ms: 5000,
        }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            scenario: ScenarioConfig::default(),
            execute: Execute::Pose,
            camera_hz: 10.0,
            clock: SimClock::Realtime,
        }
    }
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            schedule: matching_planner::Schedule::Overlap,
            controller_hz: 100.0,
            max_speed_m_s: 0.25,
            max_rotation_rad_s: 1.5,
            max_acceleration_m_s2: 2.0,
            max_angular_acceleration_rad_s2: 12.0,
            workspace_min: [-0.1, -0.7, 0.0],
            workspace_max: [1.1, 0.7, 1.0],
            state_timeout_ms: 250,
            command_deadline_ms: 50,
            chunk_timeout_ms: 1500,
            min_request_interval_ms: 50,
            robot: None,
            base_link: "base_link".into(),
            tool_link: "tool0".into(),
            max_joint_acceleration: 10.0,
            realtime_priority: 0,
        }
    }
}

fn check(ok: bool, key: &str, value: impl std::fmt::Display, expected: &str) -> anyhow::Result<()> {
    if ok {
        Ok(())
    } else {
        bail!("config: {key} = {value}: {expected}")
    }
}

impl Config {
    /// The `[capture.realsense]` keys, when the capture role reads RealSense cameras.
    fn check_realsense(&self) -> anyhow::Result<()> {
        let r = &self.capture.realsense;
        let shown = |p: &Option<PathBuf>| {
            format!(
                "{:?}",
                p.as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            )
        };
        check(
            r.calibration.as_ref().is_some_and(|f| f.is_file()),
            "capture.realsense.calibration",
            shown(&r.calibration),
            "an existing camera calibration file (clients/python/README.md: RealSense cameras)",
        )?;
        check(
            r.playback.as_ref().is_none_or(|d| d.is_dir()),
            "capture.realsense.playback",
            shown(&r.playback),
            "an existing folder of <serial>.db3 recordings",
        )?;
        check(
            r.playback.is_none() || r.record.is_none(),
            "capture.realsense.record",
            shown(&r.record),
            "unset while capture.realsense.playback is set",
        )?;
        check(
            r.rate_hz > 0.0 && r.rate_hz <= 90.0,
            "capture.realsense.rate-hz",
            r.rate_hz,
            "in (0, 90]",
        )?;
        check(
            (16..=1280).contains(&r.width) && (16..=800).contains(&r.height),
            "capture.realsense.width",
            format!("{}x{}", r.width, r.height),
            "a stream size of the camera, such as 424x240 or 640x480",
        )?;
        check(
            u64::from(r.width) * u64::from(r.height) * 4
                <= matching_ipc_schema::MAX_SCENE_POINTS as u64,
            "capture.realsense.width",
            format!("{}x{}", r.width, r.height),
            "at most 640x480 (four cameras must fit a scene frame)",
        )?;
        check(
            (1..=90).contains(&r.fps),
            "capture.realsense.fps",
            r.fps,
            "a frame rate of the camera, such as 15 or 30",
        )?;
        check(
            r.stall_timeout_ms >= 100 && r.reconnect_ms >= 100,
            "capture.realsense.stall-timeout-ms",
            format!("{} (reconnect-ms {})", r.stall_timeout_ms, r.reconnect_ms),
            "at least 100, and reconnect-ms too",
        )
    }

    /// Each role's `spin-us` in range and its `cpus` among the CPUs this process may run on.
    fn check_scheduling(&self) -> anyhow::Result<()> {
        let allowed = matching_client::wait::pinned_cpus().unwrap_or_default();
        for &role in Role::value_variants() {
            let s = self.scheduling.of(role);
            check(
                s.spin_us <= 1_000_000,
                &format!("scheduling.{role}.spin-us"),
                s.spin_us,
                "at most 1000000 (one second)",
            )?;
            check(
                allowed.is_empty() || s.cpus.iter().all(|c| allowed.contains(c)),
                &format!("scheduling.{role}.cpus"),
                format!("{:?}", s.cpus),
                &format!("CPUs this process may run on: {allowed:?}"),
            )?;
        }
        Ok(())
    }

    /// Reads and validates a config file.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("config {}", path.display()))
    }

    /// Parses and validates config text.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let config: Config = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
        config.validate()?;
        Ok(config)
    }

    /// The embedded default as a command runs it without a config file: [`Config::default`] with
    /// `data-dir` under the user's state directory ([`user_state_dir`]).
    pub fn embedded() -> anyhow::Result<Self> {
        Ok(Self {
            data_dir: user_state_dir(std::env::var_os("XDG_STATE_HOME"), std::env::var_os("HOME"))?,
            ..Self::default()
        })
    }

    /// The config of a command given `explicit` (its `--config`): that file; else `system` (the
    /// package's [`SYSTEM_CONFIG`]) when it exists; else [`Config::embedded`].
    pub fn resolve(explicit: Option<&Path>, system: &Path) -> anyhow::Result<(Self, ConfigSource)> {
        match explicit {
            Some(path) => Ok((Self::load(path)?, ConfigSource::File(path.to_owned()))),
            None if system.exists() => Ok((Self::load(system)?, ConfigSource::File(system.into()))),
            None => Ok((Self::embedded()?, ConfigSource::Embedded)),
        }
    }

    /// The arm of `planner.robot`, when set.
    pub fn arm(
        &self,
    ) -> Result<Option<matching_planner::robot::Robot>, matching_planner::robot::RobotError> {
        use matching_planner::robot::{GENERIC6_URDF, Robot};
        let p = &self.planner;
        match p.robot.as_deref() {
            None => Ok(None),
            Some("generic6") => {
                Robot::from_urdf(GENERIC6_URDF, &p.base_link, &p.tool_link).map(Some)
            }
            Some(path) => {
                Robot::from_urdf_file(Path::new(path), &p.base_link, &p.tool_link).map(Some)
            }
        }
    }

    /// Checks every value, naming the first bad key.
    pub fn validate(&self) -> anyhow::Result<()> {
        let instance_ok = !self.instance.is_empty()
            && self
                .instance
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        check(
            instance_ok,
            "instance",
            format!("{:?}", self.instance),
            "letters, digits, - and _ only",
        )?;
        let address = &self.live_view.address;
        check(
            !address.is_empty() && !address.contains(['/', ' ', ':'])
                || address.parse::<std::net::IpAddr>().is_ok(),
            "live-view.address",
            format!("{address:?}"),
            "a host name or an IP address",
        )?;
        self.check_scheduling()?;
        let roles = &self.supervisor.roles;
        let distinct: std::collections::BTreeSet<&Role> = roles.iter().collect();
        check(
            !roles.is_empty() && distinct.len() == roles.len(),
            "supervisor.roles",
            format!("{roles:?}"),
            "one or more of sim, capture, matcher, policy, planner, each at most once",
        )?;
        let has = |r: Role| roles.contains(&r);
        check(
            !(has(Role::Sim) && has(Role::Capture)),
            "supervisor.roles",
            format!("{:?}", self.supervisor.roles),
            "sim or capture, not both (both are camera sources)",
        )?;
        check(
            self.sim.clock == SimClock::Realtime || has(Role::Sim),
            "sim.clock",
            "\"lockstep\"",
            "realtime unless the sim role runs (only the simulator can hold the clock)",
        )?;
        if has(Role::Capture) && self.capture.source == CaptureSource::Realsense {
            self.check_realsense()?;
        } else if has(Role::Capture) {
            let file = self
                .capture
                .file
                .as_ref()
                .map(|f| f.display().to_string())
                .unwrap_or_default();
            check(
                self.capture.file.as_ref().is_some_and(|f| f.is_file()),
                "capture.file",
                format!("{file:?}"),
                match self.capture.source {
                    CaptureSource::Recording => "an existing `matchingd run --record` MCAP file",
                    CaptureSource::Demo => {
                        "an existing persisted demo (data-dir/demos/demo-N.mcap)"
                    }
                    _ => "an existing MatchingEngine MCAP file",
                },
            )?;
        }
        check(
            self.supervisor.heartbeat_timeout_ms >= 200,
            "supervisor.heartbeat-timeout-ms",
            self.supervisor.heartbeat_timeout_ms,
            "at least 200",
        )?;
        check(
            self.supervisor.restart_backoff_ms >= 10,
            "supervisor.restart-backoff-ms",
            self.supervisor.restart_backoff_ms,
            "at least 10",
        )?;
        if let Some(f) = &self.sim.scenario.family {
            let known = matching_sim::task::TaskFamily::ALL
                .iter()
                .any(|x| x.name() == f);
            check(
                known,
                "sim.scenario.family",
                format!("{f:?}"),
                "any, or a task family such as pick-place, grasp-lift, open-slider",
            )?;
        }
        check(
            self.sim.execute == Execute::Pose || self.planner.robot.is_some(),
            "sim.execute",
            format!("{:?}", self.sim.execute.to_string()),
            "pose, or joints with planner.robot set",
        )?;
        check(
            (1.0..=60.0).contains(&self.sim.camera_hz),
            "sim.camera-hz",
            self.sim.camera_hz,
            "within 1..=60",
        )?;
        check(
            (1..=3).contains(&self.sim.scenario.cameras),
            "sim.scenario.cameras",
            self.sim.scenario.cameras,
            "1, 2 or 3",
        )?;
        check(
            (8..=1280).contains(&self.sim.scenario.width),
            "sim.scenario.width",
            self.sim.scenario.width,
            "within 8..=1280",
        )?;
        check(
            (6..=960).contains(&self.sim.scenario.height),
            "sim.scenario.height",
            self.sim.scenario.height,
            "within 6..=960",
        )?;
        check(
            (1..=64).contains(&self.matcher.max_uploads),
            "matcher.max-uploads",
            self.matcher.max_uploads,
            "within 1..=64",
        )?;
        check(
            (matching_ipc_schema::MAX_DEMOS..=100_000).contains(&self.matcher.loaded_demos),
            "matcher.loaded-demos",
            self.matcher.loaded_demos,
            "within 2..=100000 (an episode's demos are held at once)",
        )?;
        check(
            (1..=100_000).contains(&self.matcher.max_demo_frames),
            "matcher.max-demo-frames",
            self.matcher.max_demo_frames,
            "within 1..=100000",
        )?;
        check(
            (1.0..=86_400.0).contains(&self.matcher.upload_timeout_s),
            "matcher.upload-timeout-s",
            self.matcher.upload_timeout_s,
            "within 1..=86400 seconds",
        )?;
        check(
            (1.0..=3600.0).contains(&self.matcher.slow_step_limit_s),
            "matcher.slow-step-limit-s",
            self.matcher.slow_step_limit_s,
            "within 1..=3600 seconds",
        )?;
        if self.matcher.method().is_some()
            && let Err(e) = self.matcher.load_descriptor()
        {
            bail!("config: matcher descriptor (matcher.descriptor or matcher.onnx-model): {e}");
        }
        check(
            (1..=matching_policy::diffusion::TRAIN_STEPS).contains(&self.policy.denoising_steps),
            "policy.denoising-steps",
            self.policy.denoising_steps,
            "within 1..=100",
        )?;
        check(
            self.planner.max_joint_acceleration > 0.0
                && self.planner.max_joint_acceleration <= 1000.0,
            "planner.max-joint-acceleration",
            self.planner.max_joint_acceleration,
            "within (0, 1000] rad/s²",
        )?;
        if self.planner.robot.is_some()
            && let Err(e) = self.arm()
        {
            bail!(
                "config: planner.robot = {:?}: {e}",
                self.planner.robot.as_deref().unwrap_or_default()
            );
        }
        if let Some(c) = &self.policy.checkpoint {
            if !self.policy.is_learned() {
                bail!(
                    "config: policy.checkpoint = {:?} is set but policy.kind = {:?} does not use \
                     it (set policy.kind = \"learned\")",
                    c.display(),
                    self.policy.kind.to_string()
                );
            }
            if let Err(e) = matching_policy::checkpoint::load(c) {
                bail!("config: policy.checkpoint = {:?}: {e}", c.display());
            }
        }
        check(
            (10.0..=1000.0).contains(&self.planner.controller_hz),
            "planner.controller-hz",
            self.planner.controller_hz,
            "within 10..=1000",
        )?;
        check(
            self.planner.max_speed_m_s > 0.0 && self.planner.max_speed_m_s <= 2.0,
            "planner.max-speed-m-s",
            self.planner.max_speed_m_s,
            "within (0, 2]",
        )?;
        check(
            self.planner.max_rotation_rad_s > 0.0 && self.planner.max_rotation_rad_s <= 10.0,
            "planner.max-rotation-rad-s",
            self.planner.max_rotation_rad_s,
            "within (0, 10]",
        )?;
        check(
            self.planner.max_acceleration_m_s2 > 0.0 && self.planner.max_acceleration_m_s2 <= 50.0,
            "planner.max-acceleration-m-s2",
            self.planner.max_acceleration_m_s2,
            "within (0, 50]",
        )?;
        check(
            self.planner.max_angular_acceleration_rad_s2 > 0.0
                && self.planner.max_angular_acceleration_rad_s2 <= 200.0,
            "planner.max-angular-acceleration-rad-s2",
            self.planner.max_angular_acceleration_rad_s2,
            "within (0, 200]",
        )?;
        let (lo, hi) = (self.planner.workspace_min, self.planner.workspace_max);
        check(
            lo.iter()
                .zip(&hi)
                .all(|(a, b)| a.is_finite() && b.is_finite() && a < b),
            "planner.workspace-min / planner.workspace-max",
            format!("{lo:?} / {hi:?}"),
            "finite, each minimum below its maximum",
        )?;
        check(
            self.planner.state_timeout_ms >= 10,
            "planner.state-timeout-ms",
            self.planner.state_timeout_ms,
            "at least 10",
        )?;
        check(
            self.planner.command_deadline_ms >= 1,
            "planner.command-deadline-ms",
            self.planner.command_deadline_ms,
            "at least 1",
        )?;
        check(
            self.planner.realtime_priority <= 99,
            "planner.realtime-priority",
            self.planner.realtime_priority,
            "0 (off) or 1..=99",
        )?;
        check(
            self.planner.min_request_interval_ms < self.planner.chunk_timeout_ms,
            "planner.min-request-interval-ms",
            self.planner.min_request_interval_ms,
            "below planner.chunk-timeout-ms",
        )?;
        check(
            self.planner.chunk_timeout_ms >= 50,
            "planner.chunk-timeout-ms",
            self.planner.chunk_timeout_ms,
            "at least 50",
        )?;
        Ok(())
    }

    /// The planner's controller settings.
    pub fn controller_settings(&self) -> matching_planner::controller::ControllerSettings {
        use matching_geometry::pose::Vec3;
        let p = &self.planner;
        matching_planner::controller::ControllerSettings {
            schedule: self.planner.schedule,
            limits: matching_planner::Limits {
                max_speed_m_s: p.max_speed_m_s,
                max_rotation_rad_s: p.max_rotation_rad_s,
                max_acceleration_m_s2: p.max_acceleration_m_s2,
                max_angular_acceleration_rad_s2: p.max_angular_acceleration_rad_s2,
            },
            controller_hz: p.controller_hz,
            command_deadline_nanos: p.command_deadline_ms * 1_000_000,
            chunk_timeout_nanos: p.chunk_timeout_ms * 1_000_000,
            min_request_interval_nanos: p.min_request_interval_ms * 1_000_000,
            state_timeout_nanos: p.state_timeout_ms * 1_000_000,
            workspace: matching_planner::controller::Workspace {
                min: Vec3::from_array(p.workspace_min),
                max: Vec3::from_array(p.workspace_max),
            },
            joint_acceleration: p.max_joint_acceleration,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_config_reads_back_the_same() {
        let mut config = Config::default();
        config.sim.execute = Execute::Joints;
        config.sim.scenario.family = None;
        config.planner.robot = Some("generic6".into());
        config.planner.workspace_min = [0.1, -0.5, 0.02];
        config.policy.denoising_steps = 6;
        config.capture.r#loop = false;
        let text = crate::demo_cmd::toml_of(&config).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            Config::parse(&text).unwrap_or_else(|e| panic!("{e}\n{text}")),
            config
        );
    }

    #[test]
    fn without_a_config_file_the_system_one_is_read_when_it_exists_else_the_embedded_default() {
        let dir = tempfile::tempdir().unwrap();
        let system = dir.path().join("matchingd.toml");
        let (config, source) = Config::resolve(None, &system).unwrap();
        assert_eq!(source, ConfigSource::Embedded);
        assert_eq!(config.instance, Config::default().instance);
        assert!(config.data_dir.ends_with("matchingd") && config.data_dir.is_absolute());
        std::fs::write(&system, "instance = \"robot\"\n").unwrap();
        let (config, source) = Config::resolve(None, &system).unwrap();
        assert_eq!(
            (config.instance.as_str(), source),
            ("robot", ConfigSource::File(system.clone()))
        );
        let explicit = dir.path().join("other.toml");
        std::fs::write(&explicit, "instance = \"bench\"\n").unwrap();
        let (config, _) = Config::resolve(Some(&explicit), &system).unwrap();
        assert_eq!(config.instance, "bench");
        std::fs::write(&system, "instance = 3\n").unwrap();
        let bad = Config::resolve(None, &system).unwrap_err();
        assert!(format!("{bad:#}").contains("matchingd.toml"), "{bad:#}");
    }

    #[test]
    fn the_state_directory_follows_xdg() {
        let dir = |xdg: Option<&str>, home: Option<&str>| {
            user_state_dir(xdg.map(Into::into), home.map(Into::into))
        };
        assert_eq!(
            dir(Some("/s"), Some("/h")).unwrap(),
            PathBuf::from("/s/matchingd")
        );
        assert_eq!(
            dir(Some("relative"), Some("/h")).unwrap(),
            PathBuf::from("/h/.local/state/matchingd")
        );
        assert_eq!(
            dir(None, Some("/h")).unwrap(),
            PathBuf::from("/h/.local/state/matchingd")
        );
        let none = dir(None, None).unwrap_err().to_string();
        assert!(none.contains("HOME") && none.contains("--config"), "{none}");
    }

    #[test]
    fn the_example_config_in_deploy_shows_the_defaults() {
        let example = Config::parse(include_str!("../../../deploy/matchingd.toml"))
            .unwrap_or_else(|e| panic!("deploy/matchingd.toml: {e}"));
        assert_eq!(
            Config {
                data_dir: Config::default().data_dir,
                ..example
            },
            Config::default()
        );
    }

    #[test]
    fn errors_name_the_key_and_value() {
        let unknown = Config::parse("instance = \"a\"\nbogus-key = 3\n")
            .unwrap_err()
            .to_string();
        assert!(unknown.contains("bogus-key"), "{unknown}");
        let nested = Config::parse("[planner]\ncontroller-hz = 5.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            nested.contains("planner.controller-hz") && nested.contains('5'),
            "{nested}"
        );
        for (text, key) in [
            (
                "[planner]\nrealtime-priority = 120\n",
                "planner.realtime-priority",
            ),
            (
                "[planner]\nworkspace-min = [0.0, 0.0, 2.0]\n",
                "planner.workspace-min",
            ),
            (
                "[live-view]\naddress = \"ws://host\"\n",
                "live-view.address",
            ),
            (
                "[planner]\nstate-timeout-ms = 1\n",
                "planner.state-timeout-ms",
            ),
            ("[sim]\nexecute = \"joints\"\n", "sim.execute"),
            ("[matcher]\nmax-uploads = 0\n", "matcher.max-uploads"),
            (
                "[matcher]\nupload-timeout-s = -1.0\n",
                "matcher.upload-timeout-s",
            ),
            (
                "[sim.scenario]\nfamily = \"juggling\"\n",
                "sim.scenario.family",
            ),
        ] {
            let e = Config::parse(text).unwrap_err().to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
        // A choice outside its values: the error names the key, the value and every allowed one.
        for (text, allowed) in [
            (
                "[planner]\nschedule = \"sometimes\"\n",
                "`overlap`, `half`, `whole`",
            ),
            (
                "[matcher]\nmatching = \"magic\"\n",
                "`gt`, `two-stage`, `naive`",
            ),
            (
                "[sim.scenario]\nlayout = \"sideways\"\n",
                "`reference`, `layout-easy`, `layout-hard`",
            ),
            ("[sim]\nexecute = \"dance\"\n", "`pose` or `joints`"),
            (
                "[supervisor]\nroles = [\"sim\", \"camera\"]\n",
                "`sim`, `capture`, `matcher`, `policy`, `planner`",
            ),
        ] {
            let e = Config::parse(text).unwrap_err().to_string();
            let line = text.lines().nth(1).unwrap();
            assert!(e.contains(line) && e.contains(allowed), "{text}: {e}");
        }
        for roles in ["[]", "[\"sim\", \"matcher\", \"sim\"]"] {
            let e = Config::parse(&format!("[supervisor]\nroles = {roles}\n"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("supervisor.roles") && e.contains("at most once"),
                "{roles}: {e}"
            );
        }
        let typed = Config::parse("[sim]\ncamera-hz = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(typed.contains("camera-hz"), "{typed}");
        let both = Config::parse("[supervisor]\nroles = [\"sim\", \"capture\"]\n")
            .unwrap_err()
            .to_string();
        assert!(both.contains("supervisor.roles"), "{both}");
        let file = Config::parse(
            "[supervisor]\nroles = [\"capture\"]\n[capture]\nfile = \"/nonexistent.mcap\"\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            file.contains("capture.file") && file.contains("/nonexistent.mcap"),
            "{file}"
        );
        assert_eq!(Config::parse("").unwrap(), Config::default());
        let robot = Config::parse("[planner]\nrobot = \"/nonexistent/arm.urdf\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            robot.contains("planner.robot") && robot.contains("/nonexistent/arm.urdf"),
            "{robot}"
        );
        let link = Config::parse("[planner]\nrobot = \"generic6\"\ntool-link = \"hand\"\n")
            .unwrap_err()
            .to_string();
        assert!(link.contains("hand"), "{link}");
        let steps = Config::parse("[policy]\ndenoising-steps = 0\n")
            .unwrap_err()
            .to_string();
        assert!(steps.contains("policy.denoising-steps"), "{steps}");
    }

    #[test]
    fn a_bad_checkpoint_is_refused_at_load_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("policy.safetensors");
        std::fs::write(&path, b"half a file").unwrap();
        let text = format!(
            "[policy]\nkind = \"learned\"\ncheckpoint = {:?}\n",
            path.display().to_string()
        );
        let err = Config::parse(&text).unwrap_err().to_string();
        assert!(
            err.contains("policy.checkpoint")
                && err.contains("policy.safetensors")
                && err.contains("truncated or corrupt"),
            "{err}"
        );
        let missing = Config::parse(
            "[policy]\nkind = \"learned\"\ncheckpoint = \"/nonexistent.safetensors\"\n",
        )
        .unwrap_err()
        .to_string();
        assert!(missing.contains("/nonexistent.safetensors"), "{missing}");
    }

    #[test]
    fn the_policy_kind_is_checked_and_a_checkpoint_needs_the_learned_policy() {
        let kind = Config::parse("[policy]\nkind = \"neural\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            kind.contains("kind")
                && kind.contains("neural")
                && kind.contains("`learned` or `retarget`"),
            "{kind}"
        );
        let unused =
            Config::parse("[policy]\nkind = \"retarget\"\ncheckpoint = \"/any.safetensors\"\n")
                .unwrap_err()
                .to_string();
        assert!(
            unused.contains("policy.checkpoint") && unused.contains("learned"),
            "{unused}"
        );
        let learned = Config::parse("[policy]\nkind = \"learned\"\n").unwrap();
        assert!(learned.policy.is_learned());
        assert_eq!(
            learned,
            Config::default(),
            "the learned policy on the built-in checkpoint is the default"
        );
        let shipped = learned
            .policy
            .load_checkpoint()
            .expect("the embedded checkpoint");
        assert_eq!(
            shipped.network.config,
            matching_policy::network::NetConfig::default()
        );
    }

    #[test]
    fn scheduling_is_read_per_role_and_checked() {
        let config = Config::parse(
            "[scheduling.policy]\nwait = \"spin-then-block\"\nspin-us = 200\ncpus = [0]\n",
        )
        .unwrap();
        assert_eq!(
            config.scheduling.of(Role::Policy).wait(),
            matching_client::wait::Wait::SpinThenBlock {
                spin: std::time::Duration::from_micros(200)
            }
        );
        assert_eq!(
            config.scheduling.of(Role::Planner).wait(),
            matching_client::wait::Wait::Block
        );
        let cpu = Config::parse("[scheduling.matcher]\ncpus = [999]\n")
            .unwrap_err()
            .to_string();
        assert!(
            cpu.contains("scheduling.matcher.cpus") && cpu.contains("999"),
            "{cpu}"
        );
        let spin = Config::parse("[scheduling.planner]\nspin-us = 5000000\n")
            .unwrap_err()
            .to_string();
        assert!(spin.contains("scheduling.planner.spin-us"), "{spin}");
        let kind = Config::parse("[scheduling.planner]\nwait = \"poll\"\n")
            .unwrap_err()
            .to_string();
        assert!(kind.contains("poll"), "{kind}");
    }
}
