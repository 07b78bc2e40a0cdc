//! The keypoint graph the matcher builds and the policy reads — its frames, node identities and
//! shape constants — in one place both depend on, so that the policy does not link the matcher.
//! Positions are metres; each frame's nodes and groups are in that frame's gripper frame.

use matching_geometry::pose::{Pose3, Vec3};

/// Scene nodes per frame.
pub const SCENE_NODES: usize = 16;
/// Points kept in a node's local group.
pub const GROUP_POINTS: usize = 32;

/// A correspondence identity: the same physical (or semantic) point in every frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Identity {
    /// The object's id in the source's segmentation.
    pub object: u8,
    /// The anchor (or matched point) index on that object.
    pub anchor: u32,
}

/// One frame of the graph, in its gripper frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphFrame {
    /// `world_from_gripper`.
    pub world_from_gripper: Pose3,
    /// Gripper closed.
    pub gripper_closed: bool,
    /// Node positions in the gripper frame (`None` where the node has no match in this frame).
    pub nodes: [Option<Vec3>; SCENE_NODES],
    /// The object each node lies on.
    pub node_object: [u8; SCENE_NODES],
    /// Each node's local group, relative to the node, gripper-frame axes.
    pub groups: [Vec<Vec3>; SCENE_NODES],
}

/// The keypoint graph of one observation: demo frames (per demo) and the current frame.
#[derive(Debug, Clone, PartialEq)]
pub struct KeypointGraph {
    /// `demos[d][t]`.
    pub demos: Vec<Vec<GraphFrame>>,
    /// The current frame.
    pub current: GraphFrame,
    /// The identity of each node.
    pub identities: Vec<Identity>,
}
