//! The wire types of matchingd: every message that crosses a process boundary, as `#[repr(C)]`
//! structs that iceoryx2 can place in shared memory, with versioned type names, the service names
//! and the capacities they are built for.
//!
//! ```
//! use matching_ipc_schema::{MessageHeader, RobotState, SCHEMA_VERSION};
//! let mut state = RobotState::default();
//! state.header = MessageHeader::new(7, 1_000);
//! assert_eq!(state.header.schema_version, SCHEMA_VERSION);
//! ```

#![deny(missing_docs)]

use iceoryx2::prelude::ZeroCopySend;

pub mod layout;

/// Version of the whole schema; a message with another version is dropped and counted.
pub const SCHEMA_VERSION: u32 = 1;
/// Most cameras in one scene frame.
pub const MAX_CAMERAS: usize = 4;
/// Most points in one scene frame (4 cameras at 640×480).
pub const MAX_SCENE_POINTS: usize = 4 * 640 * 480;
/// Most demonstrations in one keypoint graph (N).
pub const MAX_DEMOS: usize = 2;
/// Frames per demonstration (L).
pub const DEMO_FRAMES: usize = 10;
/// Frames of a keypoint graph: the demo frames, then the current frame.
pub const GRAPH_FRAMES: usize = MAX_DEMOS * DEMO_FRAMES + 1;
/// Scene nodes per frame.
pub const SCENE_NODES: usize = 16;
/// Gripper nodes per frame.
pub const GRIPPER_NODES: usize = 6;
/// Points in each scene node's local point group.
pub const GROUP_POINTS: usize = 32;
/// Actions per chunk (K).
pub const CHUNK_ACTIONS: usize = 8;
/// Most joints of an arm command or robot state.
pub const MAX_JOINTS: usize = 8;
/// "No anchor" in [`CloudPoint::anchor`].
pub const NO_ANCHOR: u32 = u32::MAX;

/// Opens every message: schema version, sequence number and capture time.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/MessageHeaderV1")]
pub struct MessageHeader {
    /// [`SCHEMA_VERSION`] of the sender.
    pub schema_version: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Per-publisher sequence number, starting at 0.
    pub sequence: u64,
    /// Monotonic time of the data's capture, nanoseconds (CLOCK_MONOTONIC).
    pub capture_stamp_nanos: u64,
}

impl MessageHeader {
    /// A header of the current schema version.
    pub fn new(sequence: u64, capture_stamp_nanos: u64) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            reserved: 0,
            sequence,
            capture_stamp_nanos,
        }
    }
}

/// One camera of a scene frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/CameraInfoV1")]
pub struct CameraInfo {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// `[fx, fy, cx, cy]`, pixels; pixel `(u, v)` spans `[u, u + 1) × [v, v + 1)`, its centre at
    /// `(u + 0.5, v + 0.5)` (OpenCV's and librealsense's principal point, with centres at
    /// integer coordinates, is `cx - 0.5, cy - 0.5` of this).
    pub k: [f32; 4],
    /// `world_from_camera` (OpenCV axes), `[x, y, z, qx, qy, qz, qw]`.
    pub world_from_camera: [f32; 7],
    /// Index of this camera's first point in the frame's point slice.
    pub first_point: u32,
}

/// One point of an organized cloud.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/CloudPointV1")]
pub struct CloudPoint {
    /// Position in the world frame, metres.
    pub position_in_world: [f32; 3],
    /// Colour, sRGB.
    pub rgb: [u8; 3],
    /// 1 when the pixel has a depth return.
    pub valid: u8,
    /// Object id from a segmenting source (the simulator: 0 none, 1 table, 2 gripper, 3 + i object i).
    pub object_id: u8,
    /// Part id within the object.
    pub part_id: u8,
    /// Reserved, zero.
    pub reserved: [u8; 2],
    /// Ground-truth anchor observed at this pixel ([`NO_ANCHOR`] from real cameras).
    pub anchor: u32,
}

/// Header of a scene frame; the points follow as the sample's slice.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/SceneFrameHeaderV1")]
pub struct SceneFrameHeader {
    /// Common header.
    pub header: MessageHeader,
    /// Number of cameras used.
    pub camera_count: u32,
    /// Gripper state at capture: 1 closed.
    pub gripper_closed: u32,
    /// The cameras.
    pub cameras: [CameraInfo; MAX_CAMERAS],
    /// `world_from_gripper` at capture.
    pub world_from_gripper: [f32; 7],
    /// Ground-truth anchor points after the cameras' points (simulator only): each carries its
    /// anchor id and object id, at its observed position.
    pub anchor_points: u32,
}

impl SceneFrameHeader {
    /// The header of a frame of `cameras` (the first [`MAX_CAMERAS`]; their points follow in that
    /// order), the gripper at `world_from_gripper` (`[x, y, z, qx, qy, qz, qw]`, world frame) and
    /// `gripper_closed`, and `anchor_points` ground-truth anchors after the cameras' points.
    pub fn new(
        header: MessageHeader,
        cameras: &[CameraInfo],
        world_from_gripper: [f32; 7],
        gripper_closed: bool,
        anchor_points: u32,
    ) -> Self {
        let n = cameras.len().min(MAX_CAMERAS);
        let mut wire = Self {
            header,
            camera_count: n as u32,
            gripper_closed: u32::from(gripper_closed),
            world_from_gripper,
            anchor_points,
            ..Self::default()
        };
        wire.cameras[..n].copy_from_slice(&cameras[..n]);
        wire
    }
}

/// The robot's state.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/RobotStateV1")]
pub struct RobotState {
    /// Common header.
    pub header: MessageHeader,
    /// `world_from_gripper` (tool centre point).
    pub world_from_gripper: [f32; 7],
    /// 1 closed, 0 open.
    pub gripper_closed: u32,
    /// Number of joints used.
    pub joint_count: u32,
    /// Joint positions, radians or metres.
    pub joints: [f32; MAX_JOINTS],
    /// Reserved, zero.
    pub reserved: u32,
}

/// One frame of a keypoint graph, in that frame's gripper frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/KeypointFrameV1")]
pub struct KeypointFrame {
    /// `world_from_gripper` of the frame.
    pub world_from_gripper: [f32; 7],
    /// 1 closed, 0 open.
    pub gripper_closed: u32,
    /// Scene node positions in the gripper frame, metres; node `i` is the same correspondence
    /// identity in every frame of the graph.
    pub scene_nodes: [[f32; 3]; SCENE_NODES],
    /// The object id each scene node lies on.
    pub scene_object: [u8; SCENE_NODES],
    /// 1 where node `i` has a match in this frame.
    pub scene_valid: [u8; SCENE_NODES],
    /// Gripper keypoints in the gripper frame.
    pub gripper_nodes: [[f32; 3]; GRIPPER_NODES],
    /// Each scene node's local point group, relative to the node, metres.
    pub groups: [[[f32; 3]; GROUP_POINTS]; SCENE_NODES],
    /// Points used in each group.
    pub group_len: [u8; SCENE_NODES],
}

/// Header of a keypoint graph; the frames follow as the sample's slice (demo 0's frames, demo 1's,
/// then the current frame).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::AnyBitPattern))]
#[repr(C)]
#[type_name("matchingd/KeypointGraphHeaderV2")]
pub struct KeypointGraphHeader {
    /// Common header (capture time of the current scene frame).
    pub header: MessageHeader,
    /// The episode.
    pub episode_id: u64,
    /// Sequence number of the scene frame this graph was built from.
    pub scene_sequence: u64,
    /// Number of demos (1 or 2).
    pub demo_count: u32,
    /// Frames per demo (L).
    pub frames_per_demo: u32,
    /// Scene nodes with an identity (at most [`SCENE_NODES`]; node `n` is node `n` of every
    /// frame).
    pub node_count: u32,
    /// Each node's identity: the anchor (or matched point) index on its object.
    pub node_anchor: [u32; SCENE_NODES],
    /// Each node's identity: the object it lies on (the source's segmentation id).
    pub node_object: [u8; SCENE_NODES],
}

/// One action: a gripper pose relative to the current gripper frame and a gripper command.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/ActionV1")]
pub struct Action {
    /// `current_from_action`, `[x, y, z, qx, qy, qz, qw]`.
    pub current_from_action: [f32; 7],
    /// Gripper: > 0 closed, ≤ 0 open.
    pub gripper: f32,
}

/// The planner asks the policy for the next chunk, seeded with the previous chunk's unexecuted half.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/ChunkRequestV1")]
pub struct ChunkRequest {
    /// Common header.
    pub header: MessageHeader,
    /// The episode.
    pub episode_id: u64,
    /// `world_from_gripper` the seed is expressed in (the current gripper pose).
    pub world_from_current: [f32; 7],
    /// Actions used in `seed`.
    pub seed_count: u32,
    /// The seed actions, relative to `world_from_current`.
    pub seed: [Action; CHUNK_ACTIONS],
}

/// The policy's answer: K actions relative to the gripper pose of the graph's current frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/ActionChunkV1")]
pub struct ActionChunk {
    /// Common header (capture time of the scene frame behind the chunk).
    pub header: MessageHeader,
    /// The episode.
    pub episode_id: u64,
    /// Sequence number of the request answered.
    pub request_sequence: u64,
    /// `world_from_gripper` of the frame the actions are relative to.
    pub world_from_current: [f32; 7],
    /// Actions used.
    pub count: u32,
    /// The actions.
    pub actions: [Action; CHUNK_ACTIONS],
}

/// A command to the arm, valid until its deadline.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/ArmCommandV1")]
pub struct ArmCommand {
    /// Common header (capture time of the scene frame behind it).
    pub header: MessageHeader,
    /// The episode.
    pub episode_id: u64,
    /// Target `world_from_gripper`.
    pub world_from_gripper: [f32; 7],
    /// 1 close, 0 open.
    pub gripper_close: u32,
    /// Joints used in `joint_targets` (0 for a Cartesian command).
    pub joint_count: u32,
    /// Joint targets from inverse kinematics.
    pub joint_targets: [f32; MAX_JOINTS],
    /// Why the arm holds the last safe pose: one of [`hold`] (`hold::MOVING` when it does not).
    pub hold: u32,
    /// The command must not be executed after this monotonic time, nanoseconds.
    pub deadline_nanos: u64,
}

/// Flag of [`DemoFrameHeader::flags`]: the last frame of a demo.
pub const DEMO_LAST_FRAME: u32 = 1;

/// One frame of a demo upload (request user header; the points follow as the request's slice).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/DemoFrameHeaderV1")]
pub struct DemoFrameHeader {
    /// Common header (capture time of the frame).
    pub header: MessageHeader,
    /// The demo, chosen by the client.
    pub demo_id: u64,
    /// Index of the frame in the demo.
    pub frame_index: u32,
    /// [`DEMO_LAST_FRAME`] on the last frame.
    pub flags: u32,
    /// The frame's scene as a scene-frame header (cameras, gripper).
    pub scene: SceneFrameHeader,
}

/// Status codes of acknowledgements.
pub mod status {
    /// Accepted.
    pub const OK: u32 = 0;
    /// The message's schema version is not ours.
    pub const BAD_SCHEMA: u32 = 1;
    /// The message is malformed (counts, sizes, non-finite values).
    pub const BAD_MESSAGE: u32 = 2;
    /// The demo could not be persisted.
    pub const STORAGE_FAILED: u32 = 3;
    /// Unknown demo or episode.
    pub const UNKNOWN: u32 = 4;
    /// Over a limit of the matcher's (frames in one demo, `matcher.max-demo-frames`): the upload
    /// is abandoned.
    pub const TOO_LARGE: u32 = 5;

    /// What status `code` means, in a few words.
    pub fn describe(code: u32) -> &'static str {
        match code {
            OK => "accepted",
            BAD_SCHEMA => "another schema version",
            BAD_MESSAGE => "a malformed message",
            STORAGE_FAILED => "the demo could not be stored (disk full or unwritable)",
            UNKNOWN => "an unknown demo or episode",
            TOO_LARGE => "over a limit of the matcher's (matcher.max-demo-frames)",
            _ => "an unknown status",
        }
    }
}

/// The matcher's answer to a demo frame; `persisted` is 1 once the whole demo is on disk (fsync).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/DemoAckV1")]
pub struct DemoAck {
    /// Common header.
    pub header: MessageHeader,
    /// The demo.
    pub demo_id: u64,
    /// The frame acknowledged.
    pub frame_index: u32,
    /// A [`status`] code.
    pub status: u32,
    /// 1 once the demo is persisted.
    pub persisted: u32,
    /// Frames received so far.
    pub frames_received: u32,
}

/// Values of [`ArmCommand::hold`].
pub mod hold {
    /// Executing a chunk (or coming to rest at its end).
    pub const MOVING: u32 = 0;
    /// At rest with no chunk to execute: before the first, or the next one is late.
    pub const NO_CHUNK: u32 = 1;
    /// The robot state is older than the planner's timeout.
    pub const STALE_STATE: u32 = 2;
    /// Inverse kinematics cannot reach the pose: the joints hold the last reachable target.
    pub const UNREACHABLE: u32 = 3;
    /// At rest with no chunk to execute while a role upstream (the camera source, the matcher
    /// or the policy) is down: its heartbeats stopped. Moving resumes once it is back.
    pub const UPSTREAM_DOWN: u32 = 4;
}

/// Episode commands.
pub mod episode {
    /// Start an episode with the given demos.
    pub const START: u32 = 1;
    /// Stop the episode: the planner holds the arm.
    pub const STOP: u32 = 2;
}

/// Starts or stops an episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/EpisodeControlV1")]
pub struct EpisodeControl {
    /// Common header.
    pub header: MessageHeader,
    /// An [`episode`] command.
    pub command: u32,
    /// Demos used.
    pub demo_count: u32,
    /// The episode.
    pub episode_id: u64,
    /// The demos to imitate.
    pub demo_ids: [u64; MAX_DEMOS],
}

/// The answer to an episode command.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::Pod, bytemuck::Zeroable))]
#[repr(C)]
#[type_name("matchingd/EpisodeAckV1")]
pub struct EpisodeAck {
    /// Common header.
    pub header: MessageHeader,
    /// The episode.
    pub episode_id: u64,
    /// A [`status`] code.
    pub status: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Roles of the daemon.
pub mod role {
    /// The simulator.
    pub const SIM: u32 = 1;
    /// The camera source.
    pub const CAPTURE: u32 = 2;
    /// The matcher.
    pub const MATCHER: u32 = 3;
    /// The policy.
    pub const POLICY: u32 = 4;
    /// The planner.
    pub const PLANNER: u32 = 5;
}

/// Why a role dropped a message: the index into [`Heartbeat::dropped_by_reason`].
pub mod drop_reason {
    /// Another schema version.
    pub const UNKNOWN_VERSION: usize = 0;
    /// A NaN or infinite value.
    pub const NON_FINITE: usize = 1;
    /// A quaternion that is not unit length.
    pub const NOT_NORMALISED: usize = 2;
    /// A count over its capacity.
    pub const OVER_CAPACITY: usize = 3;
    /// Counts that disagree.
    pub const COUNT_MISMATCH: usize = 4;
    /// An enumerated field with an unknown code.
    pub const UNKNOWN_CODE: usize = 5;
    /// Stamped in the future.
    pub const FUTURE_STAMP: usize = 6;
    /// Arrived past its deadline.
    pub const LATE: usize = 7;
    /// Valid, but the stage's library refused it (no chunk for a graph, a demo that does not
    /// load, a frame it cannot read).
    pub const REFUSED: usize = 8;
    /// Not for this role now (another episode's, an unknown command).
    pub const OTHER: usize = 9;
    /// Each reason's name, by index.
    pub const NAMES: [&str; super::DROP_REASONS] = [
        "unknown-version",
        "non-finite",
        "not-normalised",
        "over-capacity",
        "count-mismatch",
        "unknown-code",
        "future-stamp",
        "late",
        "refused",
        "other",
    ];
}

/// Reasons a drop is counted under ([`drop_reason`]).
pub const DROP_REASONS: usize = 10;

/// A role's periodic sign of life and its counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[cfg_attr(feature = "any-bit-pattern", derive(bytemuck::AnyBitPattern))]
#[repr(C)]
#[type_name("matchingd/HeartbeatV2")]
pub struct Heartbeat {
    /// Common header.
    pub header: MessageHeader,
    /// A [`role`].
    pub role: u32,
    /// The role's process id.
    pub pid: u32,
    /// Messages processed.
    pub processed: u64,
    /// Messages dropped (bad schema, NaN points, malformed, late; by reason below).
    pub dropped: u64,
    /// The episode the role works on (0 for none).
    pub episode_id: u64,
    /// Role-specific: the simulator's success predicate (1 met; with the lockstep clock: met
    /// at some period of the episode), the planner's hold flag, the camera source's lost
    /// cameras (bit `i` set while camera `i` delivers nothing; the planner holds while any is).
    pub flag: u32,
    /// Role-specific: with the lockstep clock, the simulator's simulated milliseconds from the
    /// episode's start to its success (or to now); zero otherwise.
    pub detail: u32,
    /// Times the supervisor restarted this role before this process.
    pub restarts: u32,
    /// `dropped`, by [`drop_reason`].
    pub dropped_by_reason: [u32; DROP_REASONS],
}

/// Service names under one daemon instance.
pub mod services {
    /// `matchingd/<instance>/<name>`.
    pub fn name(instance: &str, service: &str) -> String {
        format!("matchingd/{instance}/{service}")
    }
    /// Scene frames.
    pub const SCENE_FRAME: &str = "scene_frame";
    /// Robot state.
    pub const ROBOT_STATE: &str = "robot_state";
    /// Keypoint graphs.
    pub const KEYPOINT_GRAPH: &str = "keypoint_graph";
    /// Chunk requests.
    pub const CHUNK_REQUEST: &str = "chunk_request";
    /// Action chunks.
    pub const ACTION_CHUNK: &str = "action_chunk";
    /// Arm commands.
    pub const ARM_COMMAND: &str = "arm_command";
    /// Demo upload.
    pub const DEMO: &str = "demo";
    /// Episode control (request-response to the matcher).
    pub const EPISODE: &str = "episode";
    /// The active episode, broadcast by the matcher after each accepted command.
    pub const EPISODE_STATE: &str = "episode_state";
    /// Heartbeats.
    pub const HEARTBEAT: &str = "heartbeat";
}
