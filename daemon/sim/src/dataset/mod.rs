//! MatchingDataset: task sets generated from a seed, each written as one MCAP file with its
//! task-set record, one trajectory record per realisation and the rendered frames with ground
//! truth. Deterministic for a seed and shard; shards split the set indices `i mod n`.

pub mod format;
pub mod mcap_read;

use std::{
    collections::BTreeMap,
    fs::File,
    io::{BufWriter, Write},
    path::{Path, PathBuf},
    sync::atomic::{AtomicU64, Ordering},
};

use matching_geometry::{
    interpolate::Spacing,
    keyframes::select_keyframes,
    pose::{pose_from_array, pose_to_array},
};

use crate::{
    SimError, expert,
    ground_truth::{DEFAULT_R_VIS_M, ground_truth},
    layout::{LayoutPerturbation, Workspace, perturb_layout, sample_layout},
    render::{Camera, DepthNoise, Renderer, default_cameras},
    rng::{SimRng, derive_seed},
    split::Split,
    task::TaskSpec,
    world::{ObjectState, World},
};
use format::*;

/// Which shard of the set indices to generate: sets `s` with `s % count == index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard's index, `0..count`.
    pub index: u64,
    /// Number of shards.
    pub count: u64,
}

impl Shard {
    /// The whole dataset.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/n`.
    pub fn parse(text: &str) -> Result<Self, SimError> {
        let bad = |reason: &str| SimError::InvalidArgument {
            name: "--shard",
            value: text.to_string(),
            reason: reason.to_string(),
        };
        let (i, n) = text
            .split_once('/')
            .ok_or_else(|| bad("expected i/n, e.g. 0/4"))?;
        let index: u64 = i
            .trim()
            .parse()
            .map_err(|_| bad("i is not a non-negative integer"))?;
        let count: u64 = n
            .trim()
            .parse()
            .map_err(|_| bad("n is not a positive integer"))?;
        if count == 0 {
            return Err(bad("n must be at least 1"));
        }
        if index >= count {
            return Err(bad("i must be smaller than n"));
        }
        Ok(Self { index, count })
    }
}

/// How realisations after the first choose their layout.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum RealisationLayouts {
    /// Every realisation draws a fresh layout.
    Random,
    /// Realisations perturb the first one's layout.
    Perturb(LayoutPerturbation),
}

impl RealisationLayouts {
    /// The names [`RealisationLayouts::named`] knows, for error messages.
    pub const NAMES: &'static str = "random, layout-easy, layout-hard or any-turn";

    /// The layouts named `random`, `layout-easy`, `layout-hard` or `any-turn` (as the command lines spell
    /// them).
    pub fn named(name: &str) -> Option<Self> {
        match name {
            "random" => Some(Self::Random),
            "layout-easy" => Some(Self::Perturb(LayoutPerturbation::LAYOUT_EASY)),
            "layout-hard" => Some(Self::Perturb(LayoutPerturbation::LAYOUT_HARD)),
            "any-turn" => Some(Self::Perturb(LayoutPerturbation::ANY_TURN)),
            _ => None,
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// Number of task sets in the whole dataset (all shards).
    pub sets: u64,
    /// The dataset seed.
    pub seed: u64,
    /// Which shard this run writes.
    pub shard: Shard,
    /// The split the sets are drawn from.
    pub split: Split,
    /// Realisations (trajectories) per set.
    pub realisations: u32,
    /// Rendered frames per trajectory (the L demo frames).
    pub frames_per_trajectory: u32,
    /// Frames rendered besides the keyframes, at distinct random steps of each trajectory: the
    /// current states a trainer draws at any time of a trajectory, not only at demo keyframes.
    pub current_frames_per_trajectory: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Visibility radius r_vis, metres.
    pub r_vis_m: f32,
    /// Depth noise.
    pub depth_noise: DepthNoise,
    /// Layouts of realisations after the first.
    pub layouts: RealisationLayouts,
    /// Where objects are placed.
    pub workspace: Workspace,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            sets: 10,
            seed: 0,
            shard: Shard::ALL,
            split: Split::Train,
            realisations: 10,
            frames_per_trajectory: 10,
            current_frames_per_trajectory: 10,
            width: 160,
            height: 120,
            r_vis_m: DEFAULT_R_VIS_M,
            depth_noise: DepthNoise::default(),
            layouts: RealisationLayouts::Random,
            workspace: Workspace::default(),
        }
    }
}

impl DatasetConfig {
    /// Checks the ranges of every field, naming the bad one.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |name: &'static str, value: String, reason: &str| {
            Err(SimError::InvalidArgument {
                name,
                value,
                reason: reason.to_string(),
            })
        };
        if self.sets == 0 {
            return bad("--sets", "0".into(), "generate at least one set");
        }
        if self.realisations == 0 {
            return bad(
                "--realisations",
                "0".into(),
                "at least one realisation per set",
            );
        }
        if self.frames_per_trajectory == 0 {
            return bad(
                "--frames",
                "0".into(),
                "at least one rendered frame per trajectory",
            );
        }
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return bad(
                "--width/--height",
                format!("{}x{}", self.width, self.height),
                "1..=4096 pixels each",
            );
        }
        if !(self.r_vis_m > 0.0 && self.r_vis_m < 0.1) {
            return bad("r_vis_m", self.r_vis_m.to_string(), "between 0 and 0.1 m");
        }
        if self.shard.count == 0 || self.shard.index >= self.shard.count {
            return bad(
                "--shard",
                format!("{}/{}", self.shard.index, self.shard.count),
                "i/n with i < n",
            );
        }
        Ok(())
    }

    /// The set indices this shard writes.
    pub fn set_indices(&self) -> impl Iterator<Item = u64> + '_ {
        (self.shard.index..self.sets).step_by(self.shard.count as usize)
    }
}

/// The file name of set `index`.
pub fn set_file_name(index: u64) -> String {
    format!("set-{index:07}.mcap")
}

/// Attempts to find a layout in which the expert succeeds.
const MAX_REALISATION_ATTEMPTS: usize = 20;

/// One executed realisation before rendering.
pub struct Realisation {
    /// The trajectory record (every step, keyframes, predicates).
    pub record: TrajectoryRecord,
}

/// Runs the expert of `spec` in `layout` and records every step.
pub fn execute_realisation(
    spec: &TaskSpec,
    layout: &[ObjectState],
    realisation: u32,
    frames: usize,
) -> Result<Realisation, SimError> {
    let plan = expert::plan(spec, layout, Spacing::default())?;
    let mut world = World::new(spec.objects.clone(), layout.to_vec())?;
    let success_at_start = spec.success(&world);
    let mut steps = Vec::with_capacity(plan.commands.len());
    for command in &plan.commands {
        world.step(command)?;
        steps.push(StepRecord {
            world_from_gripper: pose_to_array(&world.gripper.world_from_gripper),
            closed: world.gripper.closed,
            grasped: world.gripper.grasp.map(|g| g.object() as u32),
            objects: world.state.iter().map(object_state_array).collect(),
        });
    }
    let positions: Vec<_> = steps
        .iter()
        .map(|s| pose_from_array(&s.world_from_gripper).translation)
        .collect();
    let closed: Vec<bool> = steps.iter().map(|s| s.closed).collect();
    let keyframes = select_keyframes(&positions, &closed, frames)?
        .into_iter()
        .map(|k| k as u32)
        .collect();
    let waypoints = plan
        .waypoints
        .iter()
        .zip(&plan.world_waypoints)
        .zip(&plan.waypoint_steps)
        .map(|((w, world_pose), step)| WaypointRecord {
            anchor: w.anchor,
            anchor_from_gripper: pose_to_array(&w.anchor_from_gripper),
            world_from_gripper: pose_to_array(world_pose),
            closed: w.closed,
            step: *step as u32,
        })
        .collect();
    Ok(Realisation {
        record: TrajectoryRecord {
            realisation,
            layout: layout.iter().map(object_state_array).collect(),
            waypoints,
            steps,
            keyframes,
            current_steps: Vec::new(),
            success_at_start,
            success_at_end: spec.success(&world),
        },
    })
}

/// Restores the world of a recorded step.
pub fn world_at_step(spec: &TaskSpec, step: &StepRecord) -> Result<World, SimError> {
    let state = step
        .objects
        .iter()
        .map(|o| ObjectState {
            world_from_object: pose_from_array(&[o[0], o[1], o[2], o[3], o[4], o[5], o[6]]),
            joint_q: o[7],
        })
        .collect();
    let mut world = World::new(spec.objects.clone(), state)?;
    world.gripper.world_from_gripper = pose_from_array(&step.world_from_gripper);
    world.gripper.closed = step.closed;
    Ok(world)
}

/// The JSON schema of record type `T`, as written into each task-set file beside its channel.
fn json_schema<T: schemars::JsonSchema>() -> Vec<u8> {
    serde_json::to_vec(&schemars::schema_for!(T)).unwrap_or_default()
}

fn camera_record(c: &Camera) -> CameraRecord {
    let k = &c.intrinsics;
    CameraRecord {
        name: c.name.clone(),
        width: k.width,
        height: k.height,
        k: [k.fx, k.fy, k.cx, k.cy],
        world_from_camera: pose_to_array(&c.world_from_camera),
    }
}

fn set_record(
    config: &DatasetConfig,
    set_index: u64,
    spec: &TaskSpec,
    cameras: &[Camera],
) -> TaskSetRecord {
    TaskSetRecord {
        format_version: FORMAT_VERSION,
        set_index,
        dataset_seed: config.seed,
        split: config.split,
        family: spec.family,
        params: spec.params,
        objects: spec
            .objects
            .iter()
            .zip(&spec.initial_joint_q)
            .map(|(o, q)| ObjectRecord {
                category: o.category,
                category_id: o.category as u8,
                instance_id: o.instance_id,
                parts: o.parts.iter().map(|p| p.name.to_string()).collect(),
                joint: o.joint.map(|j| JointRecord {
                    kind: match j.kind {
                        crate::object::JointKind::Revolute => "revolute".into(),
                        crate::object::JointKind::Prismatic => "prismatic".into(),
                    },
                    origin: j.origin.to_array(),
                    axis: j.axis.to_array(),
                    lower: j.lower,
                    upper: j.upper,
                }),
                initial_joint_q: *q,
                anchors: o
                    .anchors
                    .iter()
                    .map(|a| AnchorRecord {
                        part: a.part,
                        u: a.u,
                        v: a.v,
                        p_in_part: a.p_in_part.to_array(),
                    })
                    .collect(),
            })
            .collect(),
        cameras: cameras.iter().map(camera_record).collect(),
        r_vis_m: config.r_vis_m,
        depth_noise: config.depth_noise,
        realisations: config.realisations,
        frames_per_trajectory: config.frames_per_trajectory,
        current_frames_per_trajectory: config.current_frames_per_trajectory,
    }
}

/// Streams one task set into an MCAP file.
struct SetWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    trajectory_channel: u16,
    frame_channel: u16,
    sequence: u32,
}

impl SetWriter {
    fn create(path: &Path, record: &TaskSetRecord) -> Result<Self, SimError> {
        let mcap_err = |source| SimError::Mcap {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(|e| SimError::io(path, e))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .profile("matchingd")
            .library("matching-sim");
        let mut writer = options.create(BufWriter::new(file)).map_err(mcap_err)?;
        let no_meta = BTreeMap::new();
        let set_schema = writer
            .add_schema(SET_SCHEMA, "jsonschema", &json_schema::<TaskSetRecord>())
            .map_err(mcap_err)?;
        let trajectory_schema = writer
            .add_schema(
                TRAJECTORY_SCHEMA,
                "jsonschema",
                &json_schema::<TrajectoryRecord>(),
            )
            .map_err(mcap_err)?;
        let frame_schema = writer
            .add_schema(
                FRAME_SCHEMA,
                FRAME_ENCODING,
                b"little-endian layout documented in daemon/sim/README.md",
            )
            .map_err(mcap_err)?;
        let set_channel = writer
            .add_channel(set_schema, SET_TOPIC, "json", &no_meta)
            .map_err(mcap_err)?;
        let trajectory_channel = writer
            .add_channel(trajectory_schema, TRAJECTORY_TOPIC, "json", &no_meta)
            .map_err(mcap_err)?;
        let frame_channel = writer
            .add_channel(frame_schema, FRAME_TOPIC, FRAME_ENCODING, &no_meta)
            .map_err(mcap_err)?;
        let mut this = Self {
            path: path.to_path_buf(),
            writer,
            trajectory_channel,
            frame_channel,
            sequence: 0,
        };
        let json = serde_json::to_vec(record).map_err(|e| this.format_error(e.to_string()))?;
        this.write(set_channel, 0, &json)?;
        Ok(this)
    }

    fn format_error(&self, reason: String) -> SimError {
        SimError::Format {
            path: self.path.clone(),
            reason,
        }
    }

    fn write(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), SimError> {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.sequence += 1;
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|source| SimError::Mcap {
                path: self.path.clone(),
                source,
            })
    }

    fn trajectory(&mut self, record: &TrajectoryRecord) -> Result<(), SimError> {
        let json = serde_json::to_vec(record).map_err(|e| self.format_error(e.to_string()))?;
        self.write(
            self.trajectory_channel,
            u64::from(record.realisation) * REALISATION_NANOS,
            &json,
        )
    }

    fn frame(&mut self, record: &FrameRecord) -> Result<(), SimError> {
        self.write(self.frame_channel, record.stamp_nanos, &record.encode())
    }

    fn finish(mut self) -> Result<(), SimError> {
        let path = self.path.clone();
        self.writer.finish().map_err(|source| SimError::Mcap {
            path: path.clone(),
            source,
        })?;
        let file = self
            .writer
            .into_inner()
            .into_inner()
            .map_err(|e| SimError::io(&path, e.into_error()))?;
        file.sync_all().map_err(|e| SimError::io(&path, e))
    }
}

/// Generates set `set_index` of `config` and writes it to `path` (through a temporary file, so a
/// partial file never carries the final name).
pub fn generate_set(
    config: &DatasetConfig,
    set_index: u64,
    renderer: &Renderer,
    path: &Path,
) -> Result<(), SimError> {
    let set = build_set(config, set_index, renderer)?;
    let partial = path.with_extension("mcap.partial");
    let mut writer = SetWriter::create(&partial, &set.set)?;
    for trajectory in &set.trajectories {
        writer.trajectory(trajectory)?;
        for frame in set
            .frames
            .iter()
            .filter(|f| f.realisation == trajectory.realisation)
        {
            writer.frame(frame)?;
        }
    }
    writer.finish()?;
    std::fs::rename(&partial, path).map_err(|e| SimError::io(path, e))
}

/// Salt of the current frames' seeds.
const CURRENT_FRAMES_SALT: u64 = 0xC0_22E7_F2A3;

/// `count` distinct steps of `record` that are not keyframes, before its last step, sorted
/// (fewer where the trajectory has fewer).
fn current_steps(record: &TrajectoryRecord, count: usize, rng: &mut SimRng) -> Vec<u32> {
    let last = record.steps.len().saturating_sub(1) as u32;
    let mut candidates: Vec<u32> = (0..last)
        .filter(|s| !record.keyframes.contains(s))
        .collect();
    let mut chosen = Vec::with_capacity(count.min(candidates.len()));
    while chosen.len() < count && !candidates.is_empty() {
        let i = rng.below(candidates.len());
        chosen.push(candidates.swap_remove(i));
    }
    chosen.sort_unstable();
    chosen
}

/// Renders step `k` of `record` with its ground truth.
fn render_frame(
    spec: &TaskSpec,
    record: &TrajectoryRecord,
    k: u32,
    renderer: &Renderer,
    config: &DatasetConfig,
    rng: &mut SimRng,
) -> Result<FrameRecord, SimError> {
    let realisation = record.realisation;
    let step = &record.steps[k as usize];
    let world = world_at_step(spec, step)?;
    let views = renderer.render(&world, &config.depth_noise, rng);
    let gt = ground_truth(&world, renderer.cameras(), &views, config.r_vis_m);
    Ok(FrameRecord {
        realisation,
        step: k,
        stamp_nanos: u64::from(realisation) * REALISATION_NANOS + u64::from(k) * STEP_NANOS,
        world_from_gripper: step.world_from_gripper,
        closed: step.closed,
        objects: step.objects.clone(),
        views: views
            .into_iter()
            .map(|view| ViewRecord {
                width: config.width,
                height: config.height,
                view,
            })
            .collect(),
        anchors: gt
            .into_iter()
            .map(|g| AnchorFrameRecord {
                anchor_in_world: g.anchor_in_world.iter().map(|p| p.to_array()).collect(),
                observed_in_world: g.observed_in_world.iter().map(|p| p.to_array()).collect(),
                observed_pixel: g.observed_pixel,
                visible: g.visible,
            })
            .collect(),
    })
}

/// Generates set `set_index` of `config` in memory, as [`generate_set`] writes it (the trainer's
/// on-the-fly data).
pub fn build_set(
    config: &DatasetConfig,
    set_index: u64,
    renderer: &Renderer,
) -> Result<TaskSetFile, SimError> {
    let mut rng = SimRng::new(derive_seed(config.seed, set_index));
    let spec = TaskSpec::sample(&mut rng, config.split)?;
    let set = set_record(config, set_index, &spec, renderer.cameras());
    let (mut trajectories, mut frames) = (Vec::new(), Vec::new());
    let mut reference: Option<Vec<ObjectState>> = None;
    for realisation in 0..config.realisations {
        let mut attempt = 0;
        let executed = loop {
            attempt += 1;
            let layout = match (&reference, config.layouts) {
                (Some(first), RealisationLayouts::Perturb(p)) => {
                    perturb_layout(&spec, first, &p, &mut rng)?
                }
                _ => sample_layout(&spec, &config.workspace, &mut rng)?,
            };
            let executed = execute_realisation(
                &spec,
                &layout,
                realisation,
                config.frames_per_trajectory as usize,
            )?;
            if executed.record.success_at_end && !executed.record.success_at_start {
                reference.get_or_insert(layout);
                break executed;
            }
            if attempt >= MAX_REALISATION_ATTEMPTS {
                return Err(SimError::InvalidTask {
                    family: spec.family.to_string(),
                    reason: format!("the expert failed in {attempt} layouts of set {set_index}"),
                });
            }
        };
        let mut record = executed.record;
        // The current frames draw from their own generator, so the keyframes (and every other
        // draw) are the same whatever their number.
        let mut current_rng = SimRng::new(derive_seed(
            config.seed ^ CURRENT_FRAMES_SALT,
            set_index * u64::from(config.realisations) + u64::from(realisation),
        ));
        record.current_steps = current_steps(
            &record,
            config.current_frames_per_trajectory as usize,
            &mut current_rng,
        );
        // In step order; each frame draws from the generator of its kind.
        let mut rendered: Vec<(u32, bool)> = (record.keyframes.iter().map(|&k| (k, true)))
            .chain(record.current_steps.iter().map(|&k| (k, false)))
            .collect();
        rendered.sort_unstable();
        for (k, keyframe) in rendered {
            let rng = if keyframe { &mut rng } else { &mut current_rng };
            frames.push(render_frame(&spec, &record, k, renderer, config, rng)?);
        }
        trajectories.push(record);
    }
    Ok(TaskSetFile {
        set,
        trajectories,
        frames,
    })
}

/// What a generation run wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateSummary {
    /// The files written, in set order.
    pub files: Vec<PathBuf>,
}

/// Generates this shard of the dataset into `out` with `threads` workers, calling `progress(done,
/// total)` after each set.
pub fn generate(
    config: &DatasetConfig,
    out: &Path,
    threads: usize,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<GenerateSummary, SimError> {
    config.validate()?;
    std::fs::create_dir_all(out).map_err(|e| SimError::io(out, e))?;
    // Fail before any work if the folder is not writable.
    let probe = out.join(".matchingd-write-test");
    File::create(&probe)
        .and_then(|mut f| f.write_all(b"ok"))
        .map_err(|e| SimError::io(out, e))?;
    std::fs::remove_file(&probe).map_err(|e| SimError::io(&probe, e))?;

    let renderer = Renderer::new(default_cameras(config.width, config.height)?)?;
    let indices: Vec<u64> = config.set_indices().collect();
    let total = indices.len() as u64;
    let next = AtomicU64::new(0);
    let done = AtomicU64::new(0);
    let first_error = std::sync::Mutex::new(None::<SimError>);
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed) as usize;
                    let Some(&set) = indices.get(i) else { break };
                    if first_error.lock().map(|e| e.is_some()).unwrap_or(true) {
                        break;
                    }
                    if let Err(e) =
                        generate_set(config, set, &renderer, &out.join(set_file_name(set)))
                    {
                        if let Ok(mut slot) = first_error.lock() {
                            slot.get_or_insert(e);
                        }
                        break;
                    }
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    Ok(GenerateSummary {
        files: indices
            .iter()
            .map(|&s| out.join(set_file_name(s)))
            .collect(),
    })
}

const NO_SET_RECORD: &str = "no task-set record: not a MatchingEngine file";

/// A task-set record of this format version, from its message's JSON.
fn parse_set_record(json: &[u8], path: &Path) -> Result<TaskSetRecord, SimError> {
    let format = |reason: String| SimError::Format {
        path: path.to_path_buf(),
        reason,
    };
    let record: TaskSetRecord =
        serde_json::from_slice(json).map_err(|e| format(format!("task-set record: {e}")))?;
    if record.format_version != FORMAT_VERSION {
        return Err(format(format!(
            "format version {} (this build reads {FORMAT_VERSION})",
            record.format_version
        )));
    }
    Ok(record)
}

/// A task-set file read back.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSetFile {
    /// The task-set record.
    pub set: TaskSetRecord,
    /// One trajectory per realisation, in order.
    pub trajectories: Vec<TrajectoryRecord>,
    /// The rendered frames, in file order.
    pub frames: Vec<FrameRecord>,
}

impl TaskSetFile {
    /// Reads and checks a task-set file.
    pub fn read(path: &Path) -> Result<Self, SimError> {
        let bytes = std::fs::read(path).map_err(|e| SimError::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses and checks a task-set file's bytes (read, or memory-mapped), named `path` in
    /// errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, SimError> {
        let format = |reason: String| SimError::Format {
            path: path.to_path_buf(),
            reason,
        };
        let mut set = None;
        let mut trajectories = Vec::new();
        let mut frames = Vec::new();
        for message in mcap_read::BoundedMessages::new(bytes) {
            let message = message.map_err(|source| SimError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
            match message.topic.as_str() {
                SET_TOPIC => set = Some(parse_set_record(&message.data, path)?),
                TRAJECTORY_TOPIC => trajectories.push(
                    serde_json::from_slice(&message.data)
                        .map_err(|e| format(format!("trajectory record: {e}")))?,
                ),
                FRAME_TOPIC => frames.push(FrameRecord::decode(&message.data).map_err(format)?),
                other => return Err(format(format!("unexpected topic `{other}`"))),
            }
        }
        let set = set.ok_or_else(|| format(NO_SET_RECORD.into()))?;
        Ok(Self {
            set,
            trajectories,
            frames,
        })
    }

    /// Only the task-set record of a file's bytes (the first message; nothing else is decoded):
    /// the quick check that a file is a MatchingEngine task set of this format version.
    pub fn record_from_bytes(bytes: &[u8], path: &Path) -> Result<TaskSetRecord, SimError> {
        let first = mcap_read::BoundedMessages::new(bytes).next().transpose();
        match first.map_err(|source| SimError::Mcap {
            path: path.to_path_buf(),
            source,
        })? {
            Some(message) if message.topic == SET_TOPIC => parse_set_record(&message.data, path),
            _ => Err(SimError::Format {
                path: path.to_path_buf(),
                reason: NO_SET_RECORD.into(),
            }),
        }
    }

    /// Rebuilds the set's task specification (the objects are procedural, so ids suffice).
    pub fn task_spec(&self) -> Result<TaskSpec, SimError> {
        let objects = self
            .set
            .objects
            .iter()
            .map(|o| crate::object::ObjectInstance::build(o.category, o.instance_id))
            .collect::<Result<Vec<_>, _>>()?;
        TaskSpec::new(self.set.family, objects, self.set.params)
    }

    /// The cameras of the set.
    pub fn cameras(&self) -> Vec<Camera> {
        self.set
            .cameras
            .iter()
            .map(|c| Camera {
                name: c.name.clone(),
                intrinsics: matching_geometry::camera::PinholeIntrinsics::from_k(
                    c.width, c.height, c.k,
                ),
                world_from_camera: pose_from_array(&c.world_from_camera),
            })
            .collect()
    }
}
