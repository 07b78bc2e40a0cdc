//! Overlapping-chunk planning: which actions of a chunk run, and setpoints at the controller rate;
//! the arm model and its inverse kinematics in [`robot`].
//!
//! ```
//! use matching_geometry::pose::{Pose3, Vec3};
//! use matching_planner::{ChunkStream, Limits, Schedule, Setpoint};
//! let start = Setpoint { world_from_gripper: Pose3::IDENTITY, gripper_closed: false };
//! let mut stream = ChunkStream::new(start, Limits::default(), 100.0);
//! let actions: Vec<(Pose3, bool)> = (1..=8).map(|k| (Pose3::from_translation(Vec3::X * 0.01 * k as f32), false)).collect();
//! stream.load_chunk(Pose3::IDENTITY, &actions, Schedule::Overlap);
//! assert_eq!(stream.remaining_waypoints(), 4);
//! assert_eq!(stream.seed_in(Pose3::IDENTITY).len(), 4);
//! ```

pub mod joint_limits;
pub mod robot;

use std::collections::VecDeque;

use matching_geometry::pose::{Pose3, normalized, rotation_angle_between};

/// Which part of a chunk is executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schedule {
    /// Execute K/2, seed the next chunk with the other K/2 (the paper's planner).
    Overlap,
    /// Execute K/2, drop the rest.
    Half,
    /// Execute all K.
    Whole,
}

impl Schedule {
    /// Parses `overlap`, `half` or `whole`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "overlap" => Some(Schedule::Overlap),
            "half" => Some(Schedule::Half),
            "whole" => Some(Schedule::Whole),
            _ => None,
        }
    }

    /// How many of `k` actions run.
    pub fn executed(self, k: usize) -> usize {
        match self {
            Schedule::Overlap | Schedule::Half => k.div_ceil(2),
            Schedule::Whole => k,
        }
    }
}

/// Speed limits of the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest translation speed, m/s.
    pub max_speed_m_s: f32,
    /// Largest rotation speed, rad/s.
    pub max_rotation_rad_s: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_speed_m_s: 0.25,
            max_rotation_rad_s: 1.5,
        }
    }
}

/// One setpoint of the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Target `world_from_gripper`.
    pub world_from_gripper: Pose3,
    /// Gripper closed.
    pub gripper_closed: bool,
}

/// Setpoints at the controller rate through a chunk's executed waypoints.
#[derive(Debug, Clone)]
pub struct ChunkStream {
    setpoint: Setpoint,
    limits: Limits,
    period_s: f32,
    waypoints: VecDeque<(Pose3, bool)>,
    seed: Vec<(Pose3, bool)>,
}

impl ChunkStream {
    /// A stream holding `start`, at `controller_hz`.
    pub fn new(start: Setpoint, limits: Limits, controller_hz: f32) -> Self {
        Self {
            setpoint: start,
            limits,
            period_s: 1.0 / controller_hz.max(1.0),
            waypoints: VecDeque::new(),
            seed: Vec::new(),
        }
    }

    /// The last setpoint emitted (the pose held when there is nothing to do).
    pub fn setpoint(&self) -> Setpoint {
        self.setpoint
    }

    /// Replaces the plan with chunk `actions` (relative to `world_from_current`) under `schedule`.
    pub fn load_chunk(
        &mut self,
        world_from_current: Pose3,
        actions: &[(Pose3, bool)],
        schedule: Schedule,
    ) {
        let in_world: Vec<(Pose3, bool)> = actions
            .iter()
            .map(|(p, g)| (normalized(world_from_current * *p), *g))
            .collect();
        let n = schedule.executed(in_world.len());
        self.waypoints = in_world[..n].iter().copied().collect();
        self.seed = if schedule == Schedule::Overlap {
            in_world[n..].to_vec()
        } else {
            Vec::new()
        };
    }

    /// Waypoints still to reach.
    pub fn remaining_waypoints(&self) -> usize {
        self.waypoints.len()
    }

    /// The unexecuted actions of the current chunk, relative to `world_from_current`.
    pub fn seed_in(&self, world_from_current: Pose3) -> Vec<(Pose3, bool)> {
        let current_from_world = world_from_current.inverse();
        self.seed
            .iter()
            .map(|(p, g)| (normalized(current_from_world * *p), *g))
            .collect()
    }

    /// Drops the plan; the stream holds its last setpoint.
    pub fn clear(&mut self) {
        self.waypoints.clear();
        self.seed.clear();
    }

    /// Advances one controller period toward the next waypoint and returns the new setpoint (the
    /// held one when no waypoint is left).
    pub fn step(&mut self) -> Setpoint {
        let Some(&(target, closed)) = self.waypoints.front() else {
            return self.setpoint;
        };
        let from = self.setpoint.world_from_gripper;
        let distance = (target.translation - from.translation).length();
        let angle = rotation_angle_between(from.rotation, target.rotation);
        let max_step = self.limits.max_speed_m_s * self.period_s;
        let max_turn = self.limits.max_rotation_rad_s * self.period_s;
        let fraction = (max_step / distance.max(1e-9))
            .min(max_turn / angle.max(1e-9))
            .min(1.0);
        if fraction >= 1.0 {
            self.setpoint = Setpoint {
                world_from_gripper: target,
                gripper_closed: closed,
            };
            self.waypoints.pop_front();
        } else {
            self.setpoint.world_from_gripper = Pose3::from_parts(
                from.translation.lerp(target.translation, fraction),
                from.rotation.slerp(target.rotation, fraction).normalize(),
            );
        }
        self.setpoint
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_geometry::pose::{Quat, Vec3};
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn steps_respect_limits_and_reach_every_waypoint(xs in proptest::collection::vec(-0.3f32..0.3, 8), turn in -2.0f32..2.0) {
            let start = Setpoint { world_from_gripper: Pose3::IDENTITY, gripper_closed: false };
            let limits = Limits::default();
            let mut stream = ChunkStream::new(start, limits, 100.0);
            let actions: Vec<(Pose3, bool)> = xs.iter().enumerate().map(|(k, x)| {
                (Pose3::from_parts(Vec3::new(*x, 0.1 * k as f32, 0.0), Quat::from_rotation_z(turn * k as f32 / 8.0)), k >= 4)
            }).collect();
            stream.load_chunk(Pose3::IDENTITY, &actions, Schedule::Whole);
            let mut previous = start;
            let mut reached = 0;
            for _ in 0..100_000 {
                if stream.remaining_waypoints() == 0 { break; }
                let before = stream.remaining_waypoints();
                let s = stream.step();
                let moved = (s.world_from_gripper.translation - previous.world_from_gripper.translation).length();
                prop_assert!(moved <= limits.max_speed_m_s * 0.01 + 1e-5);
                prop_assert!(rotation_angle_between(s.world_from_gripper.rotation, previous.world_from_gripper.rotation) <= limits.max_rotation_rad_s * 0.01 + 1e-3);
                if stream.remaining_waypoints() < before {
                    let target = actions[reached].0;
                    prop_assert!((s.world_from_gripper.translation - target.translation).length() < 1e-6);
                    prop_assert!(rotation_angle_between(s.world_from_gripper.rotation, target.rotation) < 1e-3);
                    prop_assert_eq!(s.gripper_closed, actions[reached].1);
                    reached += 1;
                }
                previous = s;
            }
            prop_assert_eq!(reached, 8);
        }
    }

    #[test]
    fn schedules_split_the_chunk() {
        let actions: Vec<(Pose3, bool)> = (0..8)
            .map(|k| (Pose3::from_translation(Vec3::X * k as f32), false))
            .collect();
        let start = Setpoint {
            world_from_gripper: Pose3::IDENTITY,
            gripper_closed: false,
        };
        let mut s = ChunkStream::new(start, Limits::default(), 100.0);
        s.load_chunk(Pose3::IDENTITY, &actions, Schedule::Half);
        assert_eq!(
            (s.remaining_waypoints(), s.seed_in(Pose3::IDENTITY).len()),
            (4, 0)
        );
        s.load_chunk(Pose3::IDENTITY, &actions, Schedule::Whole);
        assert_eq!(
            (s.remaining_waypoints(), s.seed_in(Pose3::IDENTITY).len()),
            (8, 0)
        );
        let frame = Pose3::from_translation(Vec3::new(0.0, 1.0, 0.0));
        s.load_chunk(frame, &actions, Schedule::Overlap);
        let seed = s.seed_in(frame);
        assert_eq!(seed.len(), 4);
        assert!((seed[0].0.translation - Vec3::X * 4.0).length() < 1e-6);
        assert_eq!(Schedule::parse("overlap"), Some(Schedule::Overlap));
        assert_eq!(Schedule::parse("bogus"), None);
    }
}
