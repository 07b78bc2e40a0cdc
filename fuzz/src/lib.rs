//! Fuzzing on the stable toolchain. Each [`Target`] is a decoder that takes bytes from outside
//! the process — a wire message as a role receives it, the config file, a demo frame record, a
//! policy checkpoint — with seed inputs that decode. [`fuzz`] mutates the seeds (bit flips,
//! interesting bytes and floats, copied and removed runs, truncation), runs the decoder on each
//! input, and keeps every input that panicked. A decoder must refuse bad input with an error,
//! never panic (an allocation abort ends the fuzzer itself and is as visible).
//!
//! ```no_run
//! let target = matchingd_fuzz::targets().into_iter().find(|t| t.name == "chunk").unwrap();
//! let report = matchingd_fuzz::fuzz(&target, std::time::Duration::from_secs(5), 1);
//! assert!(report.crashes.is_empty());
//! ```

use std::{
    mem::offset_of,
    panic::{AssertUnwindSafe, catch_unwind},
    time::{Duration, Instant},
};

use bytemuck::AnyBitPattern;
use matching_client::{DemoFrame, monotonic_nanos};
use matching_geometry::pose::{Pose3, Vec3};
use matching_graph::{GraphFrame, Identity, KeypointGraph};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, CameraInfo, ChunkRequest, CloudPoint, DEMO_FRAMES, DemoFrameHeader,
    EpisodeControl, KeypointFrame, KeypointGraphHeader, MessageHeader, NO_ANCHOR, RobotState,
    SceneFrameHeader,
};
use matching_planner::controller::{Command, Hold, Request, RobotObservation};
use matching_policy::Action;
use matchingd::codec::{
    arm_command, chunk, chunk_request, demo, episode, keypoint_graph, robot_state, scene_frame,
};

/// One decoder under fuzzing.
pub struct Target {
    /// Its name (the command line's).
    pub name: &'static str,
    /// Inputs that decode: where mutation starts.
    pub seeds: fn() -> Vec<Vec<u8>>,
    /// Runs the decoder (and what a role does with its value) on one input; whether it accepted
    /// the input.
    pub run: fn(&[u8]) -> bool,
    /// Whether an input may change length (a fixed-size wire struct may not).
    pub variable_length: bool,
}

/// What a run found.
#[derive(Debug, Default)]
pub struct Report {
    /// Inputs tried.
    pub executions: u64,
    /// Inputs the decoder accepted (the rest it refused with an error).
    pub accepted: u64,
    /// Each input that panicked, with the panic's message.
    pub crashes: Vec<(Vec<u8>, String)>,
}

/// The deterministic generator of the policy crate (SplitMix64).
pub use matching_policy::engine::params::Rng;

/// A number below `n` from `rng` (0 for `n` = 0).
fn below(rng: &mut Rng, n: usize) -> usize {
    if n == 0 {
        0
    } else {
        (rng.next_u64() % n as u64) as usize
    }
}

/// 4-byte values that find edge cases: NaN, infinities, huge and tiny floats, counts at and past
/// the wire's capacities, all bits set.
const INTERESTING_WORDS: [u32; 12] = [
    0x7FC0_0000, // NaN
    0x7F80_0000, // +inf
    0xFF80_0000, // -inf
    0x7F7F_FFFF, // f32::MAX
    0x8000_0000, // -0.0
    0x3F80_0000, // 1.0
    0,
    1,
    2,
    16,
    0xFFFF_FFFF,
    0x7FFF_FFFF,
];

/// Applies 1 to 4 random mutations to `input` (its length kept unless `variable_length`).
pub fn mutate(input: &mut Vec<u8>, rng: &mut Rng, variable_length: bool) {
    for _ in 0..1 + below(rng, 4) {
        let len = input.len();
        match below(rng, if variable_length { 7 } else { 4 }) {
            0 if len > 0 => {
                let i = below(rng, len);
                input[i] ^= 1 << below(rng, 8);
            }
            1 if len > 0 => {
                let i = below(rng, len);
                input[i] = [0, 1, 0x7F, 0x80, 0xFF][below(rng, 5)];
            }
            2 if len >= 4 => {
                let i = below(rng, len / 4) * 4;
                let word = INTERESTING_WORDS[below(rng, INTERESTING_WORDS.len())];
                input[i..i + 4].copy_from_slice(&word.to_le_bytes());
            }
            3 if len >= 8 => {
                let n = 1 + below(rng, len.min(64) / 2);
                let from = below(rng, len - n);
                let to = below(rng, len - n);
                input.copy_within(from..from + n, to);
            }
            4 => input.truncate(below(rng, len + 1)),
            5 if len > 0 => {
                let n = 1 + below(rng, len.min(256));
                let at = below(rng, len - n + 1);
                input.drain(at..at + n);
            }
            6 if len > 0 => {
                let n = 1 + below(rng, len.min(256));
                let from = below(rng, len - n + 1);
                let run: Vec<u8> = input[from..from + n].to_vec();
                let at = below(rng, len + 1);
                input.splice(at..at, run);
            }
            _ => {}
        }
    }
}

/// Fuzzes `target` for `duration` from generator seed `seed`: every seed input first, then
/// mutations of them and of accepted inputs before.
pub fn fuzz(target: &Target, duration: Duration, seed: u64) -> Report {
    let rng = &mut Rng::new(seed);
    let seeds = (target.seeds)();
    let mut report = Report::default();
    let started = Instant::now();
    let mut pool = seeds.clone();
    let quiet = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut next = 0usize;
    while started.elapsed() < duration || next < seeds.len() {
        let input = if next < seeds.len() {
            seeds[next].clone()
        } else {
            // A seed a quarter of the time, so the pool never narrows to a few inputs.
            let mut input = if below(rng, 4) == 0 {
                seeds[below(rng, seeds.len())].clone()
            } else {
                pool[below(rng, pool.len())].clone()
            };
            mutate(&mut input, rng, target.variable_length);
            input
        };
        next += 1;
        report.executions += 1;
        let outcome = catch_unwind(AssertUnwindSafe(|| (target.run)(&input)));
        let accepted = matches!(outcome, Ok(true));
        report.accepted += u64::from(accepted);
        if let Err(panic) = outcome {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
                .unwrap_or_default();
            report.crashes.push((input.clone(), message));
        }
        // Keep some accepted mutants as new starting points (an input the decoder refuses
        // explores nothing further in it), the pool bounded.
        // (An empty input, which a config accepts, leads nowhere: mutation cannot grow it.)
        if accepted && !input.is_empty() && below(rng, 4) == 0 {
            if pool.len() < 256 {
                pool.push(input);
            } else {
                let i = below(rng, pool.len());
                pool[i] = input;
            }
        }
    }
    std::panic::set_hook(quiet);
    report
}

/// A wire struct's bytes.
fn bytes_of<T: bytemuck::NoUninit>(value: &T) -> Vec<u8> {
    bytemuck::bytes_of(value).to_vec()
}

/// A wire struct from the start of `bytes` (zero-filled when short).
fn read<T: AnyBitPattern>(bytes: &[u8]) -> T {
    let mut buffer = vec![0u8; size_of::<T>()];
    let n = bytes.len().min(buffer.len());
    buffer[..n].copy_from_slice(&bytes[..n]);
    bytemuck::pod_read_unaligned(&buffer)
}

/// A header `H` followed by elements `T`: the message of a slice service.
fn read_slice<H: AnyBitPattern, T: AnyBitPattern>(bytes: &[u8]) -> (H, Vec<T>) {
    let header = read::<H>(bytes);
    let rest = bytes.get(size_of::<H>()..).unwrap_or_default();
    let elements = rest
        .chunks_exact(size_of::<T>())
        .map(bytemuck::pod_read_unaligned)
        .collect();
    (header, elements)
}

/// A header's bytes followed by its elements'.
fn slice_bytes<T: bytemuck::NoUninit>(header: Vec<u8>, elements: &[T]) -> Vec<u8> {
    let mut out = header;
    out.extend_from_slice(bytemuck::cast_slice(elements));
    out
}

fn now() -> Option<u64> {
    Some(monotonic_nanos())
}

fn camera(width: u32, height: u32) -> CameraInfo {
    CameraInfo {
        width,
        height,
        k: [100.0, 100.0, width as f32 / 2.0, height as f32 / 2.0],
        world_from_camera: [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
        first_point: 0,
    }
}

fn cloud(n: usize, anchors: usize) -> Vec<CloudPoint> {
    (0..n + anchors)
        .map(|i| CloudPoint {
            position_in_world: [0.4 + i as f32 * 0.01, 0.0, 0.0],
            rgb: [10, 20, 30],
            valid: 1,
            object_id: 2,
            part_id: 0,
            reserved: [0; 2],
            anchor: if i >= n { i as u32 } else { NO_ANCHOR },
        })
        .collect()
}

fn scene_frame_seeds() -> Vec<Vec<u8>> {
    let points = cloud(6, 2);
    let header = scene_frame::encode_header(
        MessageHeader::new(1, monotonic_nanos()),
        &[camera(3, 2)],
        &Pose3::from_translation(Vec3::new(0.4, 0.0, 0.3)),
        false,
        2,
    );
    vec![slice_bytes(bytes_of(&header), &points)]
}

fn run_scene_frame(bytes: &[u8]) -> bool {
    let (header, points) = read_slice::<SceneFrameHeader, CloudPoint>(bytes);
    let Ok(frame) = scene_frame::decode(&header, &points, now()) else {
        return false;
    };
    frame.observe();
    let _ = frame.rgbd_frame();
    true
}

fn demo_frame_seeds() -> Vec<Vec<u8>> {
    let points = cloud(6, 2);
    let push = demo::DemoFramePush {
        demo_id: 1,
        frame_index: 0,
        last: true,
        frame: DemoFrame {
            stamp_nanos: 5,
            world_from_gripper: [0.4, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
            gripper_closed: false,
            cameras: vec![camera(3, 2)],
            points: points.clone(),
            anchor_points: 2,
        },
    };
    vec![slice_bytes(
        bytes_of(&demo::encode(&push, MessageHeader::new(1, 5))),
        &points,
    )]
}

fn run_demo_frame(bytes: &[u8]) -> bool {
    let (header, points) = read_slice::<DemoFrameHeader, CloudPoint>(bytes);
    demo::decode(&header, &points).is_ok()
}

fn keypoint_graph_seeds() -> Vec<Vec<u8>> {
    let frame = |i: usize| GraphFrame {
        world_from_gripper: Pose3::from_translation(Vec3::new(0.4, 0.0, 0.3 + i as f32 * 0.01)),
        gripper_closed: i.is_multiple_of(3),
        nodes: std::array::from_fn(|n| (n < 6).then(|| Vec3::new(n as f32 * 0.01, 0.0, -0.2))),
        node_object: std::array::from_fn(|n| 2 + (n % 2) as u8),
        groups: std::array::from_fn(|n| {
            if n < 6 {
                vec![Vec3::new(0.001, 0.0, 0.0); 4]
            } else {
                Vec::new()
            }
        }),
    };
    let graph = KeypointGraph {
        demos: vec![(0..DEMO_FRAMES).map(frame).collect()],
        current: frame(DEMO_FRAMES),
        identities: (0..6)
            .map(|n| Identity {
                object: 2 + (n % 2) as u8,
                anchor: n,
            })
            .collect(),
    };
    let header =
        keypoint_graph::encode_header(Some(&graph), 1, 1, MessageHeader::new(1, monotonic_nanos()));
    let frames: Vec<KeypointFrame> = keypoint_graph::frames_of(&graph)
        .into_iter()
        .map(keypoint_graph::encode_frame)
        .collect();
    vec![slice_bytes(graph_header_bytes(&header), &frames)]
}

/// The keypoint-graph header's bytes, field by field (it has padding, left zero).
fn graph_header_bytes(h: &KeypointGraphHeader) -> Vec<u8> {
    let mut out = vec![0u8; size_of::<KeypointGraphHeader>()];
    let mut put = |offset: usize, bytes: &[u8]| {
        out[offset..offset + bytes.len()].copy_from_slice(bytes);
    };
    put(
        offset_of!(KeypointGraphHeader, header),
        bytemuck::bytes_of(&h.header),
    );
    put(
        offset_of!(KeypointGraphHeader, episode_id),
        &h.episode_id.to_ne_bytes(),
    );
    put(
        offset_of!(KeypointGraphHeader, scene_sequence),
        &h.scene_sequence.to_ne_bytes(),
    );
    put(
        offset_of!(KeypointGraphHeader, demo_count),
        &h.demo_count.to_ne_bytes(),
    );
    put(
        offset_of!(KeypointGraphHeader, frames_per_demo),
        &h.frames_per_demo.to_ne_bytes(),
    );
    put(
        offset_of!(KeypointGraphHeader, node_count),
        &h.node_count.to_ne_bytes(),
    );
    put(
        offset_of!(KeypointGraphHeader, node_anchor),
        bytemuck::cast_slice(&h.node_anchor),
    );
    put(offset_of!(KeypointGraphHeader, node_object), &h.node_object);
    out
}

fn run_keypoint_graph(bytes: &[u8]) -> bool {
    let (header, frames) = read_slice::<KeypointGraphHeader, KeypointFrame>(bytes);
    keypoint_graph::decode(&header, &frames, now()).is_ok()
}

fn action(x: f32, closed: bool) -> Action {
    Action {
        current_from_action: Pose3::from_translation(Vec3::new(x, 0.0, 0.0)),
        gripper_closed: closed,
    }
}

fn chunk_seeds() -> Vec<Vec<u8>> {
    let c = chunk::Chunk {
        episode_id: 1,
        request_sequence: 2,
        world_from_current: Pose3::IDENTITY,
        actions: (0..8).map(|i| action(i as f32 * 0.01, i > 4)).collect(),
        capture_nanos: monotonic_nanos(),
    };
    vec![bytes_of(&chunk::encode(&c, 3))]
}

fn run_chunk(bytes: &[u8]) -> bool {
    chunk::decode(&read::<ActionChunk>(bytes), now()).is_ok()
}

fn chunk_request_seeds() -> Vec<Vec<u8>> {
    let request = Request {
        sequence: 4,
        world_from_current: Pose3::IDENTITY,
        seed: vec![(Pose3::IDENTITY, false); 3],
    };
    vec![bytes_of(&chunk_request::encode(
        &request,
        1,
        monotonic_nanos(),
    ))]
}

fn run_chunk_request(bytes: &[u8]) -> bool {
    chunk_request::decode(&read::<ChunkRequest>(bytes), now()).is_ok()
}

fn robot_state_seeds() -> Vec<Vec<u8>> {
    let state = RobotObservation {
        world_from_gripper: Pose3::IDENTITY,
        gripper_closed: true,
        joints: vec![0.1; 6],
        stamp_nanos: monotonic_nanos(),
    };
    vec![bytes_of(&robot_state::encode(&state, 1))]
}

fn run_robot_state(bytes: &[u8]) -> bool {
    robot_state::decode(&read::<RobotState>(bytes), now()).is_ok()
}

fn arm_command_seeds() -> Vec<Vec<u8>> {
    let command = Command {
        world_from_gripper: Pose3::IDENTITY,
        gripper_closed: false,
        joints: vec![0.2; 6],
        hold: Hold::Moving,
        deadline_nanos: u64::MAX,
        capture_nanos: monotonic_nanos(),
    };
    vec![bytes_of(&arm_command::encode(
        &command,
        1,
        1,
        monotonic_nanos(),
    ))]
}

fn run_arm_command(bytes: &[u8]) -> bool {
    arm_command::decode(&read::<ArmCommand>(bytes), now()).is_ok()
}

fn episode_seeds() -> Vec<Vec<u8>> {
    let header = MessageHeader::new(1, monotonic_nanos());
    [
        episode::EpisodeCommand::Start {
            episode_id: 3,
            demo_ids: vec![1, 2],
        },
        episode::EpisodeCommand::Stop { episode_id: 3 },
    ]
    .iter()
    .map(|c| bytes_of(&episode::encode(c, header)))
    .collect()
}

fn run_episode(bytes: &[u8]) -> bool {
    episode::decode(&read::<EpisodeControl>(bytes), now()).is_ok()
}

fn config_seeds() -> Vec<Vec<u8>> {
    vec![
        include_bytes!("../../deploy/matchingd.toml").to_vec(),
        b"[planner]\nschedule = \"whole\"\n[sim.scenario]\nlayout = \"layout-hard\"\n".to_vec(),
    ]
}

fn run_config(bytes: &[u8]) -> bool {
    matchingd::config::Config::parse(&String::from_utf8_lossy(bytes)).is_ok()
}

fn demo_record_seeds() -> Vec<Vec<u8>> {
    let frame = DemoFrame {
        stamp_nanos: 5,
        world_from_gripper: [0.4, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
        gripper_closed: true,
        cameras: vec![camera(3, 2)],
        points: cloud(6, 2),
        anchor_points: 2,
    };
    vec![matchingd::demo_store::encode(&frame)]
}

fn run_demo_record(bytes: &[u8]) -> bool {
    matchingd::demo_store::decode(bytes).is_ok()
}

/// A demo file as the matcher persists it: two frames of one 3 × 2 camera.
fn demo_file_seeds() -> Vec<Vec<u8>> {
    let frame = DemoFrame {
        stamp_nanos: monotonic_nanos(),
        world_from_gripper: [0.4, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
        gripper_closed: true,
        cameras: vec![camera(3, 2)],
        points: cloud(6, 2),
        anchor_points: 2,
    };
    let dir = std::env::temp_dir().join(format!("matchingd-fuzz-demo-{}", std::process::id()));
    let written = (|| {
        let mut writer = matchingd::demo_store::DemoWriter::create(&dir, 1)?;
        writer.append(&frame)?;
        writer.append(&frame)?;
        std::fs::read(writer.finish()?).map_err(anyhow::Error::from)
    })();
    let _ = std::fs::remove_dir_all(&dir);
    written.into_iter().collect()
}

fn run_demo_file(bytes: &[u8]) -> bool {
    matchingd::demo_store::demo_from_bytes(bytes).is_ok()
}

fn checkpoint_seeds() -> Vec<Vec<u8>> {
    vec![include_bytes!("../../models/default/policy.safetensors").to_vec()]
}

fn run_checkpoint(bytes: &[u8]) -> bool {
    matching_policy::checkpoint::from_bytes(bytes, "fuzz input").is_ok()
}

/// A tiny MatchingEngine task-set file (2 realisations of 3 frames, 3 cameras at 32 × 24), as
/// `matchingd dataset generate` writes it.
fn task_set_file() -> Result<Vec<u8>, String> {
    use matching_sim::{
        dataset::{DatasetConfig, generate_set},
        render::{Renderer, default_cameras},
    };
    let config = DatasetConfig {
        sets: 1,
        realisations: 2,
        frames_per_trajectory: 3,
        current_frames_per_trajectory: 1,
        width: 32,
        height: 24,
        ..DatasetConfig::default()
    };
    let path = std::env::temp_dir().join(format!("matchingd-fuzz-{}.mcap", std::process::id()));
    let written = default_cameras(config.width, config.height)
        .map_err(|e| e.to_string())
        .and_then(|cameras| Renderer::new(cameras).map_err(|e| e.to_string()))
        .and_then(|renderer| generate_set(&config, 0, &renderer, &path).map_err(|e| e.to_string()))
        .and_then(|()| std::fs::read(&path).map_err(|e| e.to_string()));
    let _ = std::fs::remove_file(&path);
    written
}

/// `seeds`, or none (and why, on stderr) when they could not be made.
fn seeds_or_none(target: &str, seeds: Result<Vec<Vec<u8>>, String>) -> Vec<Vec<u8>> {
    seeds.unwrap_or_else(|e| {
        eprintln!("{target}: no seed inputs: {e}");
        Vec::new()
    })
}

fn task_set_seeds() -> Vec<Vec<u8>> {
    seeds_or_none("task-set", task_set_file().map(|file| vec![file]))
}

/// A task-set file as training reads it: every record, then the task rebuilt from its ids.
fn run_task_set(bytes: &[u8]) -> bool {
    matching_sim::dataset::TaskSetFile::from_bytes(bytes, std::path::Path::new("fuzz input"))
        .and_then(|file| file.task_spec().map(|_| file))
        .is_ok()
}

fn sim_frame_seeds() -> Vec<Vec<u8>> {
    let frames = task_set_file().and_then(|bytes| {
        matching_sim::dataset::TaskSetFile::from_bytes(&bytes, std::path::Path::new("seed"))
            .map_err(|e| e.to_string())
    });
    seeds_or_none(
        "sim-frame",
        frames.map(|file| file.frames.iter().take(2).map(|f| f.encode()).collect()),
    )
}

/// One frame record of a task-set file (the binary layout inside its MCAP messages).
fn run_sim_frame(bytes: &[u8]) -> bool {
    matching_sim::dataset::format::FrameRecord::decode(bytes).is_ok()
}

fn urdf_seeds() -> Vec<Vec<u8>> {
    vec![matching_planner::robot::GENERIC6_URDF.as_bytes().to_vec()]
}

/// A URDF file as `planner.robot` loads it, then its chain's forward kinematics at rest and
/// the IK back to that pose.
fn run_urdf(bytes: &[u8]) -> bool {
    use matching_planner::robot::Robot;
    let Ok(text) = std::str::from_utf8(bytes) else {
        return false;
    };
    let Ok(robot) = Robot::from_urdf(text, "base_link", "tool0") else {
        return false;
    };
    let rest = robot.rest();
    robot
        .forward(&rest)
        .and_then(|pose| robot.inverse(&pose, &rest))
        .is_ok()
}

fn onnx_seeds() -> Vec<Vec<u8>> {
    vec![matching_descriptor_onnx::generated::patch_embedding(false)]
}

/// An ONNX file as `matcher.onnx-model` loads it: parsed, typed for a 16 × 16 input, optimised
/// and planned by tract, its output checked to be a patch grid.
fn run_onnx(bytes: &[u8]) -> bool {
    use matching_descriptor_onnx::{OnnxDescriptor, OnnxDescriptorConfig};
    let config = OnnxDescriptorConfig {
        input_size: (16, 16),
        ..OnnxDescriptorConfig::default()
    };
    OnnxDescriptor::from_bytes("fuzz input", bytes, config).is_ok()
}

/// Every target.
pub fn targets() -> Vec<Target> {
    let fixed = |name, seeds, run| Target {
        name,
        seeds,
        run,
        variable_length: false,
    };
    let variable = |name, seeds, run| Target {
        name,
        seeds,
        run,
        variable_length: true,
    };
    vec![
        variable(
            "scene-frame",
            scene_frame_seeds as fn() -> Vec<Vec<u8>>,
            run_scene_frame as fn(&[u8]) -> bool,
        ),
        variable("demo-frame", demo_frame_seeds, run_demo_frame),
        variable("keypoint-graph", keypoint_graph_seeds, run_keypoint_graph),
        fixed("chunk", chunk_seeds, run_chunk),
        fixed("chunk-request", chunk_request_seeds, run_chunk_request),
        fixed("robot-state", robot_state_seeds, run_robot_state),
        fixed("arm-command", arm_command_seeds, run_arm_command),
        fixed("episode", episode_seeds, run_episode),
        variable("config", config_seeds, run_config),
        variable("demo-record", demo_record_seeds, run_demo_record),
        variable("demo-file", demo_file_seeds, run_demo_file),
        variable("checkpoint", checkpoint_seeds, run_checkpoint),
        variable("task-set", task_set_seeds, run_task_set),
        variable("sim-frame", sim_frame_seeds, run_sim_frame),
        variable("urdf", urdf_seeds, run_urdf),
        variable("onnx", onnx_seeds, run_onnx),
    ]
}
