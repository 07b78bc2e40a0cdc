//! Benchmarks of matchingd: the harness binaries (`src/bin`) and the criterion micro-benchmarks
//! (`benches/micro.rs`) share the workloads defined here.

use matching_correspond::{GROUP_POINTS, GraphFrame, KeypointGraph};
use matching_geometry::pose::{Pose3, Quat, Vec3};
use matching_policy::{
    diffusion::{self, TRAIN_STEPS},
    engine::params::Rng,
    input::{Batch, Context, Segment},
    network::{NetConfig, OUTPUT_WIDTH},
    synthetic::{self, GraphShape},
};

pub mod export;

/// A keypoint graph of the policy's full size: `demos` demos × 10 frames, 16 valid scene nodes
/// per frame, full point groups.
pub fn full_graph(rng: &mut Rng, demos: usize) -> KeypointGraph {
    synthetic::graph(
        rng,
        &GraphShape {
            demos,
            frames: 10,
            group_points: GROUP_POINTS,
            missing: 0.0,
        },
    )
}

/// The training benchmarks' batch: one sample per graph, `per_context` consecutive samples sharing
/// the first one's demo set (as the trainer batches them), 8 noisy actions per sample at random
/// diffusion levels.
pub fn training_batch(
    config: &NetConfig,
    graphs: &[KeypointGraph],
    per_context: usize,
    rng: &mut Rng,
) -> Batch {
    let batch_size = graphs.len();
    let demos: Vec<&[Vec<GraphFrame>]> = graphs
        .iter()
        .step_by(per_context)
        .map(|g| g.demos.as_slice())
        .collect();
    let demo_of_sample: Vec<usize> = (0..batch_size).map(|i| i / per_context).collect();
    let mut batch = Batch::with_shared_demos(config, &demos, &demo_of_sample, 8);
    let currents: Vec<&GraphFrame> = graphs.iter().map(|g| &g.current).collect();
    batch.set_current(&currents);
    let nodes: Vec<_> = (0..batch_size * 8)
        .map(|i| {
            let x: [f32; 7] = std::array::from_fn(|_| rng.normal());
            diffusion::action_nodes(&x, i % 8, rng.below(TRAIN_STEPS))
        })
        .collect();
    batch.set_actions(&nodes);
    batch
}

/// One chunk's batch of `graph` (K = 8) at the first DDIM level (t = 99), action `k` the
/// normalised (noisy) action `noise[k]`.
pub fn chunk_batch(config: &NetConfig, graph: &KeypointGraph, noise: &[[f32; 7]; 8]) -> Batch {
    let context = Context {
        demos: &graph.demos,
        current: &graph.current,
    };
    let mut batch = Batch::new(config, &[context], 8);
    let actions: Vec<_> = (0..8)
        .map(|k| diffusion::action_nodes(&noise[k], k, 99))
        .collect();
    batch.set_actions(&actions);
    batch
}

/// The gradient the training benchmarks feed back at the network's outputs (1e-3 everywhere):
/// the loss's own cost is not what they measure.
pub fn training_output_gradient(batch: &Batch) -> Vec<f32> {
    vec![1e-3; batch.segments[Segment::Action as usize].rows * OUTPUT_WIDTH]
}

/// A chunk of 8 actions going round a 0.15 m circle at 1 cm per action from action `index` on,
/// relative to `frame` (the planner benchmarks' policy).
pub fn circle_chunk(frame: Pose3, index: usize) -> Vec<(Pose3, bool)> {
    let centre = Vec3::new(0.45, 0.0, 0.25);
    (1..=8)
        .map(|k| {
            let angle = (index + k) as f32 * 0.01 / 0.15;
            let at = centre + Vec3::new(angle.cos(), angle.sin(), 0.0) * 0.15;
            let world = Pose3::from_parts(at, Quat::from_rotation_x(std::f32::consts::PI));
            (frame.inverse() * world, false)
        })
        .collect()
}

/// The gripper pose the planner benchmarks start from: above the circle's rim, pointing down.
pub fn start_pose() -> Pose3 {
    Pose3::from_parts(
        Vec3::new(0.6, 0.0, 0.25),
        Quat::from_rotation_x(std::f32::consts::PI),
    )
}
