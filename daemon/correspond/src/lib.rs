//! The matcher's logic: demo keyframes, keypoint selection by correspondence, local point groups and
//! keypoint-graph assembly, independent of IPC. Correspondences come with the observation (the
//! simulator's ground truth) or from RGB-D alone: [`segment`], [`descriptor`], [`dense_match`]
//! (two-stage and naive), [`track`] and [`real`], which ties them into one episode. [`session`]
//! is the matcher's state: its demos, the active episode, and frame → graph.
//!
//! ```
//! use matching_correspond::{GraphConfig, Identity, ObservedFrame, ObservedPoint, build_graph};
//! use matching_geometry::pose::{Pose3, Vec3};
//! let frame = |shift: f32| ObservedFrame {
//!     world_from_gripper: Pose3::IDENTITY,
//!     gripper_closed: false,
//!     stamp_nanos: 0,
//!     points: (0..40)
//!         .map(|i| ObservedPoint {
//!             p_in_world: Vec3::new(i as f32 * 0.01 + shift, 0.0, 0.0),
//!             identity: Some(Identity { object: 3, anchor: i }),
//!         })
//!         .collect(),
//! };
//! let graph = build_graph(&[vec![frame(0.0)]], &frame(0.1), &GraphConfig::default()).unwrap();
//! assert_eq!(graph.current.nodes.iter().filter(|n| n.is_some()).count(), 16);
//! ```

use std::collections::HashMap;

pub mod dense_match;
pub mod descriptor;
pub mod real;
pub mod rgbd;
pub mod segment;
pub mod session;
pub mod track;

use matching_geometry::{
    fit::farthest_point_sampling,
    keyframes::select_keyframes,
    pose::{Pose3, Vec3},
};
pub use matching_graph::{GROUP_POINTS, GraphFrame, Identity, KeypointGraph, SCENE_NODES};

/// What went wrong building a graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CorrespondError {
    /// No demonstration, or a demonstration without frames.
    #[error("a graph needs at least one demonstration with frames")]
    NoDemo,
    /// No point of the current frame has a match in most demo frames.
    #[error(
        "no correspondence between the demonstrations and the current frame ({current_points} identified points now)"
    )]
    NoCorrespondence {
        /// Identified points in the current frame.
        current_points: usize,
    },
    /// Keyframe selection failed, or a camera is invalid.
    #[error(transparent)]
    Geometry(#[from] matching_geometry::GeometryError),
    /// An RGB-D view or frame that cannot be used.
    #[error("bad RGB-D view: {reason}")]
    BadView {
        /// What is wrong.
        reason: String,
    },
    /// A view without a single pixel with depth.
    #[error("view {view} has no pixel with depth (is the depth stream running?)")]
    NoDepth {
        /// The view (camera) index.
        view: usize,
    },
    /// An object no view sees with depth.
    #[error("object {object} has an empty mask in every view")]
    EmptyMask {
        /// Its label.
        object: u8,
    },
    /// Segmentation found no table plane or no object.
    #[error("segmentation failed: {reason}")]
    Segmentation {
        /// What is wrong.
        reason: String,
    },
    /// A model file that cannot be read or is not one of ours.
    #[error("model {path}: {reason}")]
    Model {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A model whose tensors or outputs have the wrong shape.
    #[error("model {path}: {tensor} should be {expected}, found {found}")]
    ModelShape {
        /// The file.
        path: String,
        /// The tensor or output.
        tensor: String,
        /// The expected shape.
        expected: String,
        /// The shape found.
        found: String,
    },
}

/// One valid point of an observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservedPoint {
    /// Its position, world frame.
    pub p_in_world: Vec3,
    /// Its correspondence identity, when known.
    pub identity: Option<Identity>,
}

/// One observation: the gripper and the valid object points.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservedFrame {
    /// `world_from_gripper` at capture.
    pub world_from_gripper: Pose3,
    /// Gripper closed at capture.
    pub gripper_closed: bool,
    /// Capture time, nanoseconds.
    pub stamp_nanos: u64,
    /// The object points (table, gripper and background removed).
    pub points: Vec<ObservedPoint>,
}

/// Graph assembly settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphConfig {
    /// A point is a candidate when it is matched in at least this share of the demo frames.
    pub min_demo_share: f32,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            min_demo_share: 0.5,
        }
    }
}

/// The `count` demo frames of a dense demonstration (indices into `frames`).
pub fn demo_keyframes(
    frames: &[ObservedFrame],
    count: usize,
) -> Result<Vec<usize>, CorrespondError> {
    let positions: Vec<Vec3> = frames
        .iter()
        .map(|f| f.world_from_gripper.translation)
        .collect();
    let closed: Vec<bool> = frames.iter().map(|f| f.gripper_closed).collect();
    Ok(select_keyframes(&positions, &closed, count)?)
}

fn lookup(frame: &ObservedFrame) -> std::collections::BTreeMap<Identity, Vec3> {
    frame
        .points
        .iter()
        .filter_map(|p| p.identity.map(|id| (id, p.p_in_world)))
        .collect()
}

fn hash_lookup(frame: &ObservedFrame) -> HashMap<Identity, Vec3> {
    frame
        .points
        .iter()
        .filter_map(|p| p.identity.map(|id| (id, p.p_in_world)))
        .collect()
}

fn graph_frame(
    frame: &ObservedFrame,
    index: &HashMap<Identity, Vec3>,
    identities: &[Identity],
) -> GraphFrame {
    let gripper_from_world = frame.world_from_gripper.inverse();
    let mut nodes = [None; SCENE_NODES];
    let mut node_object = [0u8; SCENE_NODES];
    let mut world_nodes = [(0usize, Vec3::ZERO); SCENE_NODES];
    let mut present = 0;
    for (n, id) in identities.iter().enumerate() {
        node_object[n] = id.object;
        if let Some(p) = index.get(id) {
            nodes[n] = Some(gripper_from_world * *p);
            world_nodes[present] = (n, *p);
            present += 1;
        }
    }
    let world_nodes = &world_nodes[..present];
    // Each point's nearest node (the first of equals; the nodes' own points belong to none),
    // then every stride-th member of each node in the points' order, at most GROUP_POINTS.
    let nearest: Vec<Option<(usize, Vec3)>> = frame
        .points
        .iter()
        .map(|point| {
            if point.identity.is_some_and(|id| identities.contains(&id)) {
                return None;
            }
            let mut best: Option<((usize, Vec3), f32)> = None;
            for node in world_nodes {
                let d = (node.1 - point.p_in_world).length_squared();
                if best.is_none_or(|(_, b)| d < b) {
                    best = Some((*node, d));
                }
            }
            best.map(|(node, _)| node)
        })
        .collect();
    let mut members = [0usize; SCENE_NODES];
    for (n, _) in nearest.iter().flatten() {
        members[*n] += 1;
    }
    let stride = members.map(|m| m.div_ceil(GROUP_POINTS).max(1));
    let mut seen = [0usize; SCENE_NODES];
    let mut groups: [Vec<Vec3>; SCENE_NODES] =
        std::array::from_fn(|n| Vec::with_capacity(members[n].min(GROUP_POINTS)));
    for (point, nearest) in frame.points.iter().zip(&nearest) {
        let Some((n, node)) = *nearest else {
            continue;
        };
        if seen[n].is_multiple_of(stride[n]) && groups[n].len() < GROUP_POINTS {
            groups[n].push(gripper_from_world.rotation * (point.p_in_world - node));
        }
        seen[n] += 1;
    }
    GraphFrame {
        world_from_gripper: frame.world_from_gripper,
        gripper_closed: frame.gripper_closed,
        nodes,
        node_object,
        groups,
    }
}

/// The graph frame of another observation on the nodes of an existing graph (`identities`, as
/// [`KeypointGraph::identities`]): nodes it does not see are missing. The trainer's way to put
/// several current states on one context's nodes.
pub fn graph_frame_on(frame: &ObservedFrame, identities: &[Identity]) -> GraphFrame {
    graph_frame(frame, &hash_lookup(frame), identities)
}

/// Demonstrations prepared once per episode: their frames with an identity index per frame, so
/// each new observation only indexes itself.
#[derive(Debug, Clone)]
pub struct PreparedDemos {
    demos: Vec<Vec<ObservedFrame>>,
    index: Vec<Vec<HashMap<Identity, Vec3>>>,
}

impl PreparedDemos {
    /// Indexes the demos' frames (each demo already reduced to its L demo frames).
    pub fn new(demos: Vec<Vec<ObservedFrame>>) -> Self {
        let index = demos
            .iter()
            .map(|d| d.iter().map(hash_lookup).collect())
            .collect();
        Self { demos, index }
    }

    /// Number of demo frames in all demos.
    pub fn frame_count(&self) -> usize {
        self.demos.iter().map(Vec::len).sum()
    }
}

/// Builds the keypoint graph of `current` against the demos' frames (each already reduced to its
/// L demo frames).
pub fn build_graph(
    demos: &[Vec<ObservedFrame>],
    current: &ObservedFrame,
    config: &GraphConfig,
) -> Result<KeypointGraph, CorrespondError> {
    build_graph_prepared(&PreparedDemos::new(demos.to_vec()), current, config)
}

/// [`build_graph`] against demos prepared once.
pub fn build_graph_prepared(
    prepared: &PreparedDemos,
    current: &ObservedFrame,
    config: &GraphConfig,
) -> Result<KeypointGraph, CorrespondError> {
    let demo_frames = prepared.frame_count();
    if demo_frames == 0 {
        return Err(CorrespondError::NoDemo);
    }
    let demo_index: Vec<&HashMap<Identity, Vec3>> = prepared.index.iter().flatten().collect();
    let now = lookup(current);
    let needed = (config.min_demo_share * demo_frames as f32).ceil().max(1.0) as usize;
    let candidates: Vec<(Identity, Vec3)> = now
        .iter()
        .filter(|(id, _)| demo_index.iter().filter(|d| d.contains_key(id)).count() >= needed)
        .map(|(id, p)| (*id, *p))
        .collect();
    if candidates.is_empty() {
        return Err(CorrespondError::NoCorrespondence {
            current_points: now.len(),
        });
    }
    let positions: Vec<Vec3> = candidates.iter().map(|c| c.1).collect();
    let identities: Vec<Identity> = farthest_point_sampling(&positions, SCENE_NODES, 0)
        .into_iter()
        .map(|i| candidates[i].0)
        .collect();
    let now_index: HashMap<Identity, Vec3> = now.into_iter().collect();
    Ok(KeypointGraph {
        demos: prepared
            .demos
            .iter()
            .zip(&prepared.index)
            .map(|(d, index)| {
                d.iter()
                    .zip(index)
                    .map(|(f, i)| graph_frame(f, i, &identities))
                    .collect()
            })
            .collect(),
        current: graph_frame(current, &now_index, &identities),
        identities,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(points: &[(u32, Vec3)], gripper: Pose3) -> ObservedFrame {
        ObservedFrame {
            world_from_gripper: gripper,
            gripper_closed: false,
            stamp_nanos: 0,
            points: points
                .iter()
                .map(|(a, p)| ObservedPoint {
                    p_in_world: *p,
                    identity: Some(Identity {
                        object: 3,
                        anchor: *a,
                    }),
                })
                .collect(),
        }
    }

    #[test]
    fn nodes_share_identity_across_frames_and_live_in_gripper_frames() {
        let pts: Vec<(u32, Vec3)> = (0..64)
            .map(|i| {
                (
                    i,
                    Vec3::new((i % 8) as f32 * 0.01, (i / 8) as f32 * 0.01, 0.0),
                )
            })
            .collect();
        let moved: Vec<(u32, Vec3)> = pts
            .iter()
            .map(|(a, p)| (*a, *p + Vec3::new(0.2, 0.0, 0.0)))
            .collect();
        let gripper = Pose3::from_translation(Vec3::new(0.0, 0.0, 0.3));
        let demo = vec![frame(&pts, gripper), frame(&pts, gripper)];
        let graph = build_graph(&[demo], &frame(&moved, gripper), &GraphConfig::default()).unwrap();
        for n in 0..SCENE_NODES {
            let demo_node = graph.demos[0][0].nodes[n].unwrap();
            let now_node = graph.current.nodes[n].unwrap();
            assert!((now_node - demo_node - Vec3::new(0.2, 0.0, 0.0)).length() < 1e-5);
            assert!(
                (demo_node.z + 0.3).abs() < 1e-5,
                "gripper frame: {demo_node}"
            );
        }
        let grouped: usize = graph.current.groups.iter().map(|g| g.len()).sum();
        assert_eq!(grouped, 64 - 16);
    }

    #[test]
    fn identities_missing_from_most_demo_frames_are_not_candidates() {
        let a: Vec<(u32, Vec3)> = (0..4).map(|i| (i, Vec3::new(i as f32, 0.0, 0.0))).collect();
        let b: Vec<(u32, Vec3)> = (10..14)
            .map(|i| (i, Vec3::new(i as f32, 0.0, 0.0)))
            .collect();
        let demo = vec![
            frame(&b, Pose3::IDENTITY),
            frame(&b, Pose3::IDENTITY),
            frame(&a, Pose3::IDENTITY),
        ];
        let err = build_graph(
            &[demo],
            &frame(&a, Pose3::IDENTITY),
            &GraphConfig::default(),
        )
        .unwrap_err();
        assert_eq!(err, CorrespondError::NoCorrespondence { current_points: 4 });
        assert_eq!(
            build_graph(&[], &frame(&a, Pose3::IDENTITY), &GraphConfig::default()).unwrap_err(),
            CorrespondError::NoDemo
        );
    }
}
