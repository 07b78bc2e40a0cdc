//! Benchmarks of matchingd: the harness binaries (`src/bin`) and the criterion micro-benchmarks
//! (`benches/micro.rs`) share the workloads defined here.

use matching_correspond::{GROUP_POINTS, KeypointGraph};
use matching_geometry::pose::{Pose3, Quat, Vec3};
use matching_policy::{
    engine::params::Rng,
    synthetic::{self, GraphShape},
};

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
