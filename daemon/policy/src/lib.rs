//! Policies: from a keypoint graph to the next K gripper actions.
//!
//! [`DiffusionPolicy`] is the paper's correspondence-aware graph diffusion policy: the network in
//! [`network`] over the tokens of [`input`], on the engine in [`engine`], sampled by DDIM
//! ([`diffusion`]) and loaded from a [`checkpoint`]. [`RetargetPolicy`] is the
//! correspondence-retargeting baseline that needs no training.
//!
//! ```
//! use matching_policy::{Policy, RetargetPolicy};
//! let policy = RetargetPolicy::default();
//! assert_eq!(policy.name(), "retarget");
//! ```

pub mod checkpoint;
pub mod diffusion;
mod diffusion_policy;
pub mod engine;
pub mod input;
pub mod network;
pub mod synthetic;

pub use diffusion_policy::{CpuForward, DiffusionPolicy, SegmentForward};

use matching_geometry::{
    fit::rigid_fit,
    pose::{Pose3, Quat, Vec3, normalized, rotation_angle_between},
};
use matching_graph::{GraphFrame, KeypointGraph, SCENE_NODES};

/// Actions per chunk (K).
pub const CHUNK_ACTIONS: usize = 8;

/// One action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    /// `current_from_action`: the target gripper pose relative to the current gripper pose.
    pub current_from_action: Pose3,
    /// Gripper closed at the target.
    pub gripper_closed: bool,
}

impl Action {
    /// This action, relative to gripper pose `world_from_reference`, re-expressed relative to
    /// `world_from_current` (a seed sent in the planner's frame, brought into the graph's
    /// current frame).
    pub fn reexpressed(&self, world_from_reference: Pose3, world_from_current: Pose3) -> Action {
        Action {
            current_from_action: world_from_current.inverse()
                * world_from_reference
                * self.current_from_action,
            gripper_closed: self.gripper_closed,
        }
    }
}

/// What a policy could not do.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PolicyError {
    /// The graph has no demonstration frames.
    #[error("the keypoint graph has no demonstration frames")]
    NoDemo,
    /// The network's output for an action gave no rigid fit (degenerate keypoints).
    #[error("the network's output for action {0} gives no rigid fit of the gripper keypoints")]
    NoFit(usize),
    /// The device the network runs on failed (`SegmentForward`).
    #[error("the policy network's device: {0}")]
    Device(String),
}

/// A policy: K actions for a keypoint graph, given the previous chunk's unexecuted actions.
pub trait Policy: Send {
    /// Its name, as the configuration spells it.
    fn name(&self) -> &'static str;
    /// Where it runs: "cpu", or the name of the device adapter its network runs on.
    fn device(&self) -> String {
        "cpu".to_owned()
    }
    /// Predicts the next actions for `graph`; `seed` holds the previous chunk's unexecuted actions
    /// re-expressed in the graph's current frame (the overlap seed).
    fn predict(
        &mut self,
        graph: &KeypointGraph,
        seed: &[Action],
    ) -> Result<Vec<Action>, PolicyError>;
    /// Forgets episode state (a new episode starts).
    fn reset(&mut self);
}

/// Tolerances of the baseline's progress tracking.
const REACHED_M: f32 = 0.02;
const REACHED_RAD: f32 = 0.2;
/// A gripper this close to the segment from demo frame t to t + 1, beyond t, has passed frame t
/// (a planner's smoothing and an arm's lag cut corners, so it may never come within
/// [`REACHED_M`] of t itself), metres.
const PASSED_M: f32 = 0.03;
/// An object has moved between two demo frames when its nodes moved this far on average, metres.
const MOVED_M: f32 = 0.01;

/// The correspondence-retargeting baseline. The retargeted trajectory is fitted on the first graph
/// of an episode (every object still where it started) and kept for the episode.
#[derive(Debug, Clone, Default)]
pub struct RetargetPolicy {
    /// The retargeted demo frames of this episode.
    targets: Option<Vec<(Pose3, bool)>>,
    /// The next demo frame to reach, once known.
    next_frame: Option<usize>,
}

fn node_world(frame: &GraphFrame, n: usize) -> Option<Vec3> {
    frame.nodes[n].map(|p| frame.world_from_gripper * p)
}

/// The mean displacement (world) of `object`'s nodes between demo frames `a` and `b`, over the
/// nodes valid in both.
fn displacement(demo: &[GraphFrame], object: u8, a: usize, b: usize) -> Option<f32> {
    let moves: Vec<f32> = (0..SCENE_NODES)
        .filter(|&n| demo[a].node_object[n] == object)
        .filter_map(|n| Some((node_world(&demo[a], n)? - node_world(&demo[b], n)?).length()))
        .collect();
    (!moves.is_empty()).then(|| moves.iter().sum::<f32>() / moves.len() as f32)
}

/// Whether `object` moves anywhere in demo frames `a..=b`.
fn moves_between(demo: &[GraphFrame], object: u8, a: usize, b: usize) -> bool {
    (a..=b).any(|f| displacement(demo, object, a, f).is_some_and(|d| d > MOVED_M))
}

/// The objects of the graph's nodes, sorted.
fn objects_of(frame: &GraphFrame) -> Vec<u8> {
    let mut objects = frame.node_object.to_vec();
    objects.sort_unstable();
    objects.dedup();
    objects
}

/// The object demo frame `t` is anchored to. A frame where the gripper changes belongs to the
/// segment before it. A segment ends at the next gripper change (or the
/// last frame). While the gripper carries or pushes an object through the segment, the segment is
/// anchored to the nearest object that never moves (the target), or to the moved object itself
/// when there is none (a lift). Otherwise it is anchored to the nearest object not relocated
/// before `t`, or else to the nearest that never moves.
fn anchor_object(demo: &[GraphFrame], t: usize) -> Option<u8> {
    // A frame where the gripper changes ends the segment before it (the grasp happens where the
    // approach led, the release where the carry led).
    if t > 0 && demo[t].gripper_closed != demo[t - 1].gripper_closed {
        return anchor_object(demo, t - 1);
    }
    let last = demo.len() - 1;
    let event = (t + 1..demo.len())
        .find(|&i| demo[i].gripper_closed != demo[i - 1].gripper_closed)
        .unwrap_or(last);
    let frame = &demo[event];
    let nearest = |keep: &dyn Fn(u8) -> bool| {
        (0..SCENE_NODES)
            .filter(|&n| keep(frame.node_object[n]))
            .filter_map(|n| frame.nodes[n].map(|p| (frame.node_object[n], p.length())))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(o, _)| o)
    };
    let never_moves = |o: u8| !moves_between(demo, o, 0, last);
    let objects = objects_of(frame);
    let moved_in_segment: Vec<u8> = objects
        .iter()
        .copied()
        .filter(|&o| moves_between(demo, o, t, event))
        .collect();
    if demo[t].gripper_closed && !moved_in_segment.is_empty() {
        return nearest(&never_moves).or_else(|| moved_in_segment.first().copied());
    }
    nearest(&|o| !moves_between(demo, o, 0, t))
        .or_else(|| nearest(&never_moves))
        .or_else(|| nearest(&|_| true))
}

/// The rigid motion of `object` from its demo frame-0 nodes to its nodes in `current`, from the
/// nodes valid in both; a translation (their mean displacement) when the object has only one or
/// two such nodes (a small marker's rotation is not observable); all objects' nodes when it has
/// none.
fn fit_object(first: &GraphFrame, current: &GraphFrame, object: Option<u8>) -> Pose3 {
    let pairs = |only: Option<u8>| -> (Vec<Vec3>, Vec<Vec3>) {
        (0..SCENE_NODES)
            .filter(|&n| only.is_none_or(|o| first.node_object[n] == o))
            .filter_map(|n| Some((node_world(first, n)?, node_world(current, n)?)))
            .unzip()
    };
    let (from, to) = pairs(object);
    if (1..3).contains(&from.len()) {
        let shift = to.iter().zip(&from).map(|(t, f)| *t - *f).sum::<Vec3>() / from.len() as f32;
        return Pose3::from_parts(shift, Quat::IDENTITY);
    }
    rigid_fit(&from, &to)
        .or_else(|| {
            let (from, to) = pairs(None);
            rigid_fit(&from, &to)
        })
        .unwrap_or(Pose3::IDENTITY)
}

impl RetargetPolicy {
    /// The demo's gripper poses moved into the current scene, with their gripper states: each
    /// frame moves with the fit of its anchor object from demo frame 0 to `current`.
    fn retargeted(demo: &[GraphFrame], current: &GraphFrame) -> Vec<(Pose3, bool)> {
        (0..demo.len())
            .map(|t| {
                let fit = fit_object(&demo[0], current, anchor_object(demo, t));
                (
                    normalized(fit * demo[t].world_from_gripper),
                    demo[t].gripper_closed,
                )
            })
            .collect()
    }

    /// The demo whose first frame fits the current frame best (lowest residual).
    fn best_demo(graph: &KeypointGraph) -> Option<&[GraphFrame]> {
        graph
            .demos
            .iter()
            .filter(|d| !d.is_empty())
            .map(|d| {
                let fit = fit_object(&d[0], &graph.current, None);
                let residual: f32 = (0..SCENE_NODES)
                    .filter_map(|n| {
                        Some(
                            (fit * node_world(&d[0], n)? - node_world(&graph.current, n)?).length(),
                        )
                    })
                    .sum();
                (d, residual)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(d, _)| d.as_slice())
    }
}

/// Whether the gripper at `now` (closed: `closed`) has reached target `t`: within [`REACHED_M`]
/// and [`REACHED_RAD`] of it with its gripper state, or passed it: on the way to target `t + 1`
/// (within [`PASSED_M`] of the segment between them, beyond `t`), in the gripper state of both
/// and oriented between the two as far along. A gripper change is never passed, only reached.
fn reached_or_passed(targets: &[(Pose3, bool)], t: usize, now: &Pose3, closed: bool) -> bool {
    let (pose, target_closed) = targets[t];
    if closed != target_closed {
        return false;
    }
    if (pose.translation - now.translation).length() < REACHED_M
        && rotation_angle_between(pose.rotation, now.rotation) < REACHED_RAD
    {
        return true;
    }
    let Some(&(after, after_closed)) = targets.get(t + 1) else {
        return false;
    };
    let segment = after.translation - pose.translation;
    let length_sq = segment.length_squared();
    if after_closed != closed || length_sq < 1e-8 {
        return false;
    }
    let along = (now.translation - pose.translation).dot(segment) / length_sq;
    let nearest = pose.translation + segment * along.clamp(0.0, 1.0);
    // Turning from t's orientation toward t + 1's on the way.
    let on_the_way = pose.rotation.slerp(after.rotation, along.clamp(0.0, 1.0));
    along > 0.0
        && (now.translation - nearest).length() < PASSED_M
        && rotation_angle_between(on_the_way, now.rotation) < REACHED_RAD
}

impl Policy for RetargetPolicy {
    fn name(&self) -> &'static str {
        "retarget"
    }

    fn predict(
        &mut self,
        graph: &KeypointGraph,
        _seed: &[Action],
    ) -> Result<Vec<Action>, PolicyError> {
        let targets = match &self.targets {
            Some(t) => t.clone(),
            None => {
                let demo = Self::best_demo(graph).ok_or(PolicyError::NoDemo)?;
                let t = Self::retargeted(demo, &graph.current);
                self.targets = Some(t.clone());
                t
            }
        };
        if targets.is_empty() {
            return Err(PolicyError::NoDemo);
        }
        let now = graph.current.world_from_gripper;
        let start = self.next_frame.unwrap_or(0).min(targets.len() - 1);
        // The furthest demo frame at or after the expected one that the gripper is at or past.
        let mut next = start;
        for t in start..targets.len() {
            if reached_or_passed(&targets, t, &now, graph.current.gripper_closed) {
                next = t + 1;
            }
        }
        let next = next.min(targets.len() - 1);
        self.next_frame = Some(next);
        let current_from_world = now.inverse();
        Ok((0..CHUNK_ACTIONS)
            .map(|k| {
                let (pose, closed) = targets[(next + k).min(targets.len() - 1)];
                Action {
                    current_from_action: normalized(current_from_world * pose),
                    gripper_closed: closed,
                }
            })
            .collect())
    }

    fn reset(&mut self) {
        self.targets = None;
        self.next_frame = None;
    }
}

#[cfg(test)]
mod tests {
    use std::f32::consts::FRAC_PI_2;

    use super::*;

    fn at(x: f32, y: f32, closed: bool) -> (Pose3, bool) {
        (
            Pose3::from_parts(Vec3::new(x, y, 0.3), Quat::IDENTITY),
            closed,
        )
    }

    #[test]
    fn a_gripper_cutting_the_corner_has_passed_the_keyframe() {
        // An L-shaped path: the gripper rounds the corner at (0.1, 0) 2.5 cm inside it.
        let targets = [
            at(0.0, 0.0, false),
            at(0.1, 0.0, false),
            at(0.1, 0.1, false),
        ];
        let now = at(0.08, 0.025, false).0;
        // 3.2 cm from the corner itself: not "reached" ...
        assert!((targets[1].0.translation - now.translation).length() >= REACHED_M);
        // ... but on the way to the next frame, beyond the corner.
        assert!(reached_or_passed(&targets, 1, &now, false));
        // Behind the corner (not yet towards the next frame) it has not passed it.
        let before = at(0.05, 0.0, false).0;
        assert!(!reached_or_passed(&targets, 1, &before, false));
        // Far from the segment it has not passed it.
        let astray = at(0.2, 0.05, false).0;
        assert!(!reached_or_passed(&targets, 1, &astray, false));
    }

    #[test]
    fn an_object_with_one_or_two_nodes_moves_by_translation() {
        let frame = |nodes: &[(usize, Vec3, u8)]| {
            let mut f = GraphFrame {
                world_from_gripper: Pose3::IDENTITY,
                gripper_closed: false,
                nodes: [None; SCENE_NODES],
                node_object: [3; SCENE_NODES],
                groups: Default::default(),
            };
            for &(n, p, o) in nodes {
                f.nodes[n] = Some(p);
                f.node_object[n] = o;
            }
            f
        };
        // A marker (object 4) with one node shifted 10 cm; three nodes of object 3 turned 90°.
        let first = frame(&[
            (0, Vec3::new(0.5, 0.0, 0.0), 4),
            (1, Vec3::new(0.1, 0.0, 0.0), 3),
            (2, Vec3::new(0.0, 0.1, 0.0), 3),
            (3, Vec3::new(0.0, 0.0, 0.1), 3),
        ]);
        let current = frame(&[
            (0, Vec3::new(0.6, 0.0, 0.0), 4),
            (1, Vec3::new(0.0, 0.1, 0.0), 3),
            (2, Vec3::new(-0.1, 0.0, 0.0), 3),
            (3, Vec3::new(0.0, 0.0, 0.1), 3),
        ]);
        let marker = fit_object(&first, &current, Some(4));
        assert!((marker.translation - Vec3::new(0.1, 0.0, 0.0)).length() < 1e-6);
        assert!(rotation_angle_between(marker.rotation, Quat::IDENTITY) < 1e-6);
        let turned = fit_object(&first, &current, Some(3));
        assert!((rotation_angle_between(turned.rotation, Quat::IDENTITY) - FRAC_PI_2).abs() < 1e-4);
    }

    #[test]
    fn a_gripper_change_must_be_reached() {
        let targets = [at(0.0, 0.0, false), at(0.1, 0.0, true), at(0.1, 0.1, true)];
        // Past the grasp frame but still open: the grasp has not happened.
        let now = at(0.1, 0.025, false).0;
        assert!(!reached_or_passed(&targets, 1, &now, false));
        assert!(reached_or_passed(&targets, 1, &now, true));
        // The frame before a gripper change is not passed on the way (states differ).
        let towards = at(0.05, 0.01, false).0;
        assert!(!reached_or_passed(&targets, 0, &towards, false));
    }
}
