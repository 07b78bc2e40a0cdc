//! Synthetic keypoint graphs and action nodes of a chosen shape (random positions), for
//! benchmarks and for tests that need the network's input shape but not a scene.

use matching_geometry::pose::{Pose3, Vec3};
use matching_graph::{GraphFrame, Identity, KeypointGraph, SCENE_NODES};

use crate::{engine::params::Rng, input::ActionNodes};

/// The shape of a synthetic graph.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphShape {
    /// Demonstrations.
    pub demos: usize,
    /// Frames per demonstration.
    pub frames: usize,
    /// Points per node group (at least one).
    pub group_points: usize,
    /// Share of scene nodes left without a match.
    pub missing: f32,
}

fn random_vec(rng: &mut Rng, scale: f32) -> Vec3 {
    Vec3::new(rng.normal(), rng.normal(), rng.normal()) * scale
}

/// A frame: nodes within ~15 cm of the gripper, groups within ~2 cm of their node.
pub fn frame(rng: &mut Rng, shape: &GraphShape) -> GraphFrame {
    GraphFrame {
        world_from_gripper: Pose3::IDENTITY,
        gripper_closed: rng.uniform() > 0.5,
        nodes: std::array::from_fn(|_| {
            (rng.uniform() >= shape.missing).then(|| random_vec(rng, 0.15))
        }),
        node_object: [1; SCENE_NODES],
        groups: std::array::from_fn(|_| {
            let n = 1 + rng.below(shape.group_points.max(1));
            (0..n).map(|_| random_vec(rng, 0.02)).collect()
        }),
    }
}

/// A graph of `shape`.
pub fn graph(rng: &mut Rng, shape: &GraphShape) -> KeypointGraph {
    KeypointGraph {
        demos: (0..shape.demos)
            .map(|_| (0..shape.frames).map(|_| frame(rng, shape)).collect())
            .collect(),
        current: frame(rng, shape),
        identities: (0..SCENE_NODES as u32)
            .map(|anchor| Identity { object: 1, anchor })
            .collect(),
    }
}

/// `count` action frames with keypoints within ~10 cm and random levels.
pub fn actions(rng: &mut Rng, count: usize) -> Vec<ActionNodes> {
    (0..count)
        .map(|_| ActionNodes {
            keypoints: std::array::from_fn(|_| random_vec(rng, 0.1)),
            gripper: rng.normal(),
            level: rng.uniform(),
        })
        .collect()
}
