//! Training samples from MatchingEngine task sets: demos reduced to their rendered frames, a
//! current state from another realisation at a random time, its next K actions, keypoint graphs
//! built by the same `matching_correspond::build_graph` the matcher runs, and the augmentations
//! of METHOD.md. Several samples can share one context (their demos), which the network then
//! encodes once for all of them.

use std::{
    path::{Path, PathBuf},
    sync::Arc,
};

use matching_correspond::{
    GraphConfig, GraphFrame, Identity, KeypointGraph, ObservedFrame, ObservedPoint, PreparedDemos,
    build_graph_prepared, graph_frame_on,
};
use matching_geometry::pose::{Pose3, Quat, Vec3, normalized, pose_from_array};
use matching_policy::{Action, CHUNK_ACTIONS, engine::params::Rng};
use matching_sim::{
    dataset::{TaskSetFile, format::FrameRecord},
    render::{Camera, OBJECT_ID_OFFSET},
};

/// What went wrong reading training data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The folder does not exist or cannot be listed.
    #[error("training data {path}: {source}")]
    Io {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// No task-set file in the folder.
    #[error(
        "training data {0}: no MatchingEngine task-set files (*.mcap); make some with `matchingd dataset generate --out {0}`"
    )]
    Empty(PathBuf),
    /// A file that does not read.
    #[error(transparent)]
    Sim(#[from] matching_sim::SimError),
    /// A set with fewer than two usable realisations (a demo and a current state).
    #[error("task set {0}: fewer than two realisations with rendered frames")]
    TooFewRealisations(PathBuf),
    /// Settings of generated training data that cannot work.
    #[error("generated training data (--generate): {0}")]
    GenerateSettings(String),
    /// A window of training sets that cannot work.
    #[error("training set window (--pool, --steps-per-set): {0}")]
    WindowSettings(String),
    /// A run given no task-set files.
    #[error("no training task-set files were given")]
    NoFiles,
    /// A thread that reads or generates the training sets stopped.
    #[error("the thread reading or generating the training sets stopped")]
    ReaderStopped,
    /// Training data generated on the fly could not be made.
    #[error("generated training set {index}: {reason}")]
    Generate {
        /// The generated set.
        index: u64,
        /// What went wrong.
        reason: String,
    },
}

/// Unidentified points kept per frame (for the local groups); identified points are all kept.
const MAX_PLAIN_POINTS: usize = 1024;

/// One realisation: its rendered frames as observations and every step's gripper state.
#[derive(Debug, Clone)]
pub struct Realisation {
    /// The rendered keyframes (the L demo frames), with the step each was rendered at.
    pub frames: Vec<(u32, ObservedFrame)>,
    /// The frames rendered besides the keyframes, at random steps: current states only.
    pub current_frames: Vec<(u32, ObservedFrame)>,
    /// `world_from_gripper` and gripper state after each step.
    pub steps: Vec<(Pose3, bool)>,
}

/// A task set ready for sampling.
#[derive(Debug, Clone)]
pub struct TaskSet {
    /// The file it came from.
    pub path: PathBuf,
    /// Its realisations.
    pub realisations: Vec<Realisation>,
}

/// The observation of a rendered frame, as the daemon's matcher sees it: every object pixel
/// without identity, and every visible anchor with its identity (object id, anchor index).
pub fn observe_record(record: &FrameRecord, cameras: &[Camera]) -> ObservedFrame {
    let mut plain = Vec::new();
    for (camera, view) in cameras.iter().zip(&record.views) {
        for (i, id) in view.view.object_id.iter().enumerate() {
            if *id >= OBJECT_ID_OFFSET
                && let Some(p) = view.view.point_in_world(camera, i)
            {
                plain.push(ObservedPoint {
                    p_in_world: p,
                    identity: None,
                });
            }
        }
    }
    let stride = plain.len().div_ceil(MAX_PLAIN_POINTS).max(1);
    let mut points: Vec<ObservedPoint> = plain.into_iter().step_by(stride).collect();
    for (o, anchors) in record.anchors.iter().enumerate() {
        for (a, (p, visible)) in anchors
            .observed_in_world
            .iter()
            .zip(&anchors.visible)
            .enumerate()
        {
            if *visible {
                points.push(ObservedPoint {
                    p_in_world: Vec3::from_array(*p),
                    identity: Some(Identity {
                        object: OBJECT_ID_OFFSET + o as u8,
                        anchor: a as u32,
                    }),
                });
            }
        }
    }
    ObservedFrame {
        world_from_gripper: pose_from_array(&record.world_from_gripper),
        gripper_closed: record.closed,
        stamp_nanos: record.stamp_nanos,
        points,
    }
}

/// A file's bytes, memory-mapped: pages are read as the MCAP stream reaches them, never copied
/// whole.
fn map_file(path: &Path) -> Result<memmap2::Mmap, DataError> {
    let io = |source| DataError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    // SAFETY: the map is read only and lives while one set is decoded. Task-set files are
    // written under a temporary name and renamed when complete, never changed in place, so
    // nothing truncates the file under the map.
    #[allow(unsafe_code)]
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
    Ok(map)
}

/// Checks that a file is a MatchingEngine task set of this format version, decoding its
/// task-set record only.
pub fn check_task_set_file(path: &Path) -> Result<(), DataError> {
    TaskSetFile::record_from_bytes(&map_file(path)?, path)?;
    Ok(())
}

impl TaskSet {
    /// Reads a task-set file (memory-mapped).
    pub fn read(path: &Path) -> Result<Self, DataError> {
        let file = TaskSetFile::from_bytes(&map_file(path)?, path)?;
        Self::from_file(file, path)
    }

    /// The task set of a file's contents (read, or generated in memory), named `path` in errors.
    pub fn from_file(file: TaskSetFile, path: &Path) -> Result<Self, DataError> {
        let cameras = file.cameras();
        let mut realisations: Vec<Realisation> = file
            .trajectories
            .iter()
            .map(|t| Realisation {
                frames: Vec::new(),
                current_frames: Vec::new(),
                steps: t
                    .steps
                    .iter()
                    .map(|s| (pose_from_array(&s.world_from_gripper), s.closed))
                    .collect(),
            })
            .collect();
        for record in &file.frames {
            let realisation = record.realisation as usize;
            if let (Some(r), Some(t)) = (
                realisations.get_mut(realisation),
                file.trajectories.get(realisation),
            ) {
                let frame = (record.step, observe_record(record, &cameras));
                if t.current_steps.contains(&record.step) {
                    r.current_frames.push(frame);
                } else {
                    r.frames.push(frame);
                }
            }
        }
        realisations.retain(|r| r.frames.len() >= 2 && !r.steps.is_empty());
        if realisations.len() < 2 {
            return Err(DataError::TooFewRealisations(path.to_path_buf()));
        }
        Ok(Self {
            path: path.to_path_buf(),
            realisations,
        })
    }
}

/// Every task-set file of a folder, sorted.
pub fn task_set_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let io = |source| DataError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(DataError::Empty(dir.to_path_buf()));
    }
    Ok(files)
}

/// Reads every task set of a folder.
pub fn read_dir(dir: &Path) -> Result<Vec<TaskSet>, DataError> {
    task_set_files(dir)?
        .iter()
        .map(|p| TaskSet::read(p))
        .collect()
}

/// Sampling and augmentation settings (METHOD.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleConfig {
    /// Most demos per sample (drawn from 1 to this).
    pub max_demos: usize,
    /// Share of samples whose current gripper state is flipped.
    pub gripper_flip: f32,
    /// Share of samples whose current pose is perturbed (the actions then recover).
    pub perturbation: f32,
    /// Largest perturbation, metres and radians.
    pub perturbation_m: f32,
    /// Largest perturbation rotation, radians.
    pub perturbation_rad: f32,
    /// Share of the current frame's correspondences dropped.
    pub correspondence_dropout: f32,
    /// Standard deviation of the noise on observed positions, metres.
    pub position_noise_m: f32,
    /// Samples of a batch that share one context (their demos, encoded once for all of them),
    /// each with its own current state (1 in run configs from before contexts were shared).
    #[serde(default = "one")]
    pub currents_per_context: usize,
}

fn one() -> usize {
    1
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            max_demos: 2,
            gripper_flip: 0.1,
            perturbation: 0.3,
            perturbation_m: 0.03,
            perturbation_rad: 0.2,
            correspondence_dropout: 0.1,
            position_noise_m: 0.002,
            currents_per_context: 4,
        }
    }
}

/// The part of a sample that several samples can share: demos on one set of nodes.
#[derive(Debug, Clone)]
pub struct SampleContext {
    /// `demos[d][t]`, the demo frames on the context's nodes.
    pub demos: Vec<Vec<GraphFrame>>,
    /// The identity of each node.
    pub identities: Vec<Identity>,
}

/// One training sample: the graph the policy sees and the K actions it should output.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Its demos (shared with the other samples of its group, see [`sample_group`]).
    pub context: Arc<SampleContext>,
    /// The current frame on the context's nodes.
    pub current: GraphFrame,
    /// The next K actions relative to the current gripper pose.
    pub actions: Vec<Action>,
    /// The current state's step in its realisation.
    pub current_step: u32,
}

impl Sample {
    /// The keypoint graph of the sample, as the matcher would hand it to the policy.
    pub fn graph(&self) -> KeypointGraph {
        KeypointGraph {
            demos: self.context.demos.clone(),
            current: self.current.clone(),
            identities: self.context.identities.clone(),
        }
    }
}

fn random_unit(rng: &mut Rng) -> Vec3 {
    loop {
        let v = Vec3::new(rng.normal(), rng.normal(), rng.normal());
        if v.length() > 1e-3 {
            return v.normalize();
        }
    }
}

/// A current state drawn from `realisation`, augmented, with its next K actions.
struct CurrentState {
    observed: ObservedFrame,
    actions: Vec<Action>,
    step: u32,
}

fn current_state(realisation: &Realisation, config: &SampleConfig, rng: &mut Rng) -> CurrentState {
    // Any rendered frame before the last keyframe (the extra frames lie at random times of the
    // trajectory, the keyframes at its demo frames).
    let last = realisation.frames.len() - 1;
    let pick = rng.below(last + realisation.current_frames.len());
    let (step, frame) = if pick < last {
        &realisation.frames[pick]
    } else {
        &realisation.current_frames[pick - last]
    };
    let mut current = frame.clone();
    // Correspondence dropout and position noise on the current observation.
    current.points.retain_mut(|p| {
        if p.identity.is_some() && rng.uniform() < config.correspondence_dropout {
            return false;
        }
        p.p_in_world +=
            Vec3::new(rng.normal(), rng.normal(), rng.normal()) * config.position_noise_m;
        true
    });
    let steps = &realisation.steps;
    let target = |k: usize| steps[(*step as usize + 1 + k).min(steps.len() - 1)];
    let mut world_from_current = current.world_from_gripper;
    if rng.uniform() < config.perturbation {
        let offset = random_unit(rng) * config.perturbation_m * rng.uniform();
        let turn = Quat::from_axis_angle(random_unit(rng), config.perturbation_rad * rng.uniform());
        world_from_current = normalized(Pose3::from_parts(
            world_from_current.translation + offset,
            turn * world_from_current.rotation,
        ));
        current.world_from_gripper = world_from_current;
    }
    if rng.uniform() < config.gripper_flip {
        current.gripper_closed = !current.gripper_closed;
    }
    let current_from_world = world_from_current.inverse();
    let actions = (0..CHUNK_ACTIONS)
        .map(|k| {
            let (pose, closed) = target(k);
            Action {
                current_from_action: normalized(current_from_world * pose),
                gripper_closed: closed,
            }
        })
        .collect();
    CurrentState {
        observed: current,
        actions,
        step: *step,
    }
}

/// `count` samples from `set` that share their demos (one context): N demos drawn from the set's
/// realisations, then each sample's current state from another realisation at a random time,
/// augmented on its own. The nodes are chosen (as the matcher chooses them) on the first current
/// state; the others show those nodes where they see them, as later frames of an episode do.
/// Empty when the first draw yields no correspondence.
pub fn sample_group(
    set: &TaskSet,
    config: &SampleConfig,
    count: usize,
    rng: &mut Rng,
) -> Vec<Sample> {
    let realisations = set.realisations.len();
    let demos = 1 + rng.below(config.max_demos.clamp(1, realisations - 1));
    let mut others: Vec<usize> = (0..realisations).collect();
    let demo_frames: Vec<Vec<ObservedFrame>> = (0..demos)
        .map(|_| {
            let r = others.swap_remove(rng.below(others.len()));
            set.realisations[r]
                .frames
                .iter()
                .map(|(_, f)| f.clone())
                .collect()
        })
        .collect();
    let currents: Vec<CurrentState> = (0..count)
        .map(|_| {
            current_state(
                &set.realisations[others[rng.below(others.len())]],
                config,
                rng,
            )
        })
        .collect();
    let Some(first) = currents.first() else {
        return Vec::new();
    };
    let prepared = PreparedDemos::new(demo_frames);
    let Ok(graph) = build_graph_prepared(&prepared, &first.observed, &GraphConfig::default())
    else {
        return Vec::new();
    };
    let context = Arc::new(SampleContext {
        demos: graph.demos,
        identities: graph.identities,
    });
    let mut first_frame = Some(graph.current);
    currents
        .into_iter()
        .map(|c| Sample {
            current: first_frame
                .take()
                .unwrap_or_else(|| graph_frame_on(&c.observed, &context.identities)),
            context: Arc::clone(&context),
            actions: c.actions,
            current_step: c.step,
        })
        .collect()
}

/// One sample from `set` (a group of one, [`sample_group`]); `None` when the draw yields no
/// correspondence.
pub fn sample(set: &TaskSet, config: &SampleConfig, rng: &mut Rng) -> Option<Sample> {
    sample_group(set, config, 1, rng).pop()
}
