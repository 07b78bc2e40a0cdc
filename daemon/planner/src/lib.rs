//! Overlapping-chunk planning: which actions of a chunk run, and setpoints at the controller rate;
//! the arm model and its inverse kinematics in [`robot`].
//!
//! ```
//! use matching_geometry::pose::{Pose3, Vec3};
//! use matching_planner::{ChunkStream, Limits, Schedule, Setpoint};
//! let start = Setpoint { world_from_gripper: Pose3::IDENTITY, gripper_closed: false };
//! let mut stream = ChunkStream::new(start, Limits::default(), 100.0);
//! let actions: Vec<(Pose3, bool)> = (1..=8).map(|k| (Pose3::from_translation(Vec3::X * 0.01 * k as f32), false)).collect();
//! stream.load_chunk(Pose3::IDENTITY, false, &actions, Schedule::Overlap);
//! assert_eq!(stream.remaining_waypoints(), 4);
//! assert_eq!(stream.seed_in(Pose3::IDENTITY).len(), 4);
//! ```

pub mod controller;
pub mod follower;
pub mod joint_limits;
pub mod robot;

use std::collections::VecDeque;

use matching_geometry::pose::{Pose3, Vec3, normalized, rotation_angle_between};

/// Which part of a chunk is executed (spelt `overlap`, `half`, `whole` in a config).
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    /// Execute K/2, seed the next chunk with the other K/2 (the paper's planner).
    Overlap,
    /// Execute K/2, drop the rest.
    Half,
    /// Execute all K.
    Whole,
}

impl Schedule {
    /// Every schedule.
    pub const ALL: [Schedule; 3] = [Schedule::Overlap, Schedule::Half, Schedule::Whole];

    /// Parses `overlap`, `half` or `whole`.
    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == text)
    }

    /// Its name in a config: `overlap`, `half` or `whole`.
    pub fn name(self) -> &'static str {
        match self {
            Schedule::Overlap => "overlap",
            Schedule::Half => "half",
            Schedule::Whole => "whole",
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

/// Speed and acceleration limits of the Cartesian stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest translation speed, m/s.
    pub max_speed_m_s: f32,
    /// Largest rotation speed, rad/s.
    pub max_rotation_rad_s: f32,
    /// Largest translational acceleration, m/s².
    pub max_acceleration_m_s2: f32,
    /// Largest angular acceleration, rad/s².
    pub max_angular_acceleration_rad_s2: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_speed_m_s: 0.25,
            max_rotation_rad_s: 1.5,
            max_acceleration_m_s2: 2.0,
            max_angular_acceleration_rad_s2: 12.0,
        }
    }
}

impl Limits {
    /// Seconds to reach full speed from rest (the slower of translation and rotation).
    fn ramp_s(&self) -> f32 {
        (self.max_speed_m_s / self.max_acceleration_m_s2.max(1e-6))
            .max(self.max_rotation_rad_s / self.max_angular_acceleration_rad_s2.max(1e-6))
    }

    /// Seconds from `from` to `to` at full speed (translation and rotation arrive together).
    fn full_speed_s(&self, from: &Pose3, to: &Pose3) -> f32 {
        ((to.translation - from.translation).length() / self.max_speed_m_s)
            .max(rotation_angle_between(from.rotation, to.rotation) / self.max_rotation_rad_s)
    }
}

/// The fastest speed toward a point `distance` away from which one can still stop on it in steps
/// of `dt` seconds at deceleration `a` (any unit of length, its speed and acceleration).
pub(crate) fn braking_speed(distance: f64, a: f64, dt: f64) -> f64 {
    let d = distance.max(0.0);
    // v·dt + v²/(2a) ≤ d: the step taken now, then braking.
    let half = a * dt;
    (-half + (half * half + 2.0 * a * d).sqrt()).max(0.0)
}

/// Distance from `p` to the segment `a`–`b`, metres.
fn distance_to_segment(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (a + ab * t - p).length()
}

/// One setpoint of the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Target `world_from_gripper`.
    pub world_from_gripper: Pose3,
    /// Gripper closed.
    pub gripper_closed: bool,
}

/// The reference trajectory through a chunk's executed waypoints at the controller rate: straight
/// lines in translation and slerp in rotation between waypoints, translation and rotation
/// arriving together, the speed ramped under the acceleration limits. The stream comes to rest
/// exactly on the last waypoint and on every waypoint where the gripper changes, and waits there
/// until the follower has settled ([`ChunkStream::step`]) before the gripper changes.
#[derive(Debug, Clone)]
pub struct ChunkStream {
    setpoint: Setpoint,
    limits: Limits,
    period_s: f32,
    /// Speed as a fraction of full speed, in [0, 1].
    speed: f32,
    waypoints: VecDeque<(Pose3, bool)>,
    seed: Vec<(Pose3, bool)>,
    /// The gripper state that takes effect once the follower has settled on the stop it waits at.
    gripper_change: Option<bool>,
}

impl ChunkStream {
    /// A stream holding `start`, at `controller_hz`.
    pub fn new(start: Setpoint, limits: Limits, controller_hz: f32) -> Self {
        Self {
            setpoint: start,
            limits,
            period_s: 1.0 / controller_hz.max(1.0),
            speed: 0.0,
            waypoints: VecDeque::new(),
            seed: Vec::new(),
            gripper_change: None,
        }
    }

    /// The last setpoint emitted (the pose held when there is nothing to do).
    pub fn setpoint(&self) -> Setpoint {
        self.setpoint
    }

    /// Hands over to chunk `actions` (relative to `world_from_current`, the gripper pose the
    /// chunk was predicted from, when the gripper was `closed_when_predicted`) under `schedule`.
    /// The waypoint being approached is kept (so the motion goes on without a stop), and the
    /// chunk's executed waypoints replace any after it from where the reference has got to since
    /// the prediction: leading actions in the gripper state of the prediction are dropped when
    /// the gripper has changed since (they lead up to that change), then the actions before the
    /// chunk's path segment nearest the setpoint (a chunk predicted from an earlier pose would
    /// otherwise send the arm back), never past a gripper change still to come.
    pub fn load_chunk(
        &mut self,
        world_from_current: Pose3,
        closed_when_predicted: bool,
        actions: &[(Pose3, bool)],
        schedule: Schedule,
    ) {
        let in_world: Vec<(Pose3, bool)> = actions
            .iter()
            .map(|(p, g)| (normalized(world_from_current * *p), *g))
            .collect();
        let n = schedule.executed(in_world.len());
        let closed = self.gripper_change.unwrap_or(self.setpoint.gripper_closed);
        let mut origin = world_from_current;
        let mut done = 0;
        if closed != closed_when_predicted {
            while done + 1 < n && in_world[done].1 == closed_when_predicted {
                origin = in_world[done].0;
                done += 1;
            }
        }
        let first = done + self.progress_along(origin, &in_world[done..n]);
        self.waypoints.truncate(1);
        self.waypoints.extend(in_world[first..n].iter().copied());
        self.seed = if schedule == Schedule::Overlap {
            in_world[n..].to_vec()
        } else {
            Vec::new()
        };
    }

    /// The index of the first of `actions` (a path from `origin`) still ahead of the setpoint:
    /// the end of the path segment nearest to it (the later on a tie), limited to the first
    /// gripper change and to the last action.
    fn progress_along(&self, origin: Pose3, actions: &[(Pose3, bool)]) -> usize {
        let here = self.setpoint.world_from_gripper.translation;
        let closed = self.gripper_change.unwrap_or(self.setpoint.gripper_closed);
        let mut best = (f32::INFINITY, 0);
        let mut from = origin.translation;
        for (i, (to, g)) in actions.iter().enumerate() {
            if *g != closed {
                return best.1.min(i);
            }
            let distance = distance_to_segment(here, from, to.translation);
            if distance <= best.0 {
                best = (distance, i);
            }
            from = to.translation;
        }
        best.1.min(actions.len().saturating_sub(1))
    }

    /// Waypoints still to reach.
    pub fn remaining_waypoints(&self) -> usize {
        self.waypoints.len()
    }

    /// Whether the plan is done: no waypoint left and no gripper change waiting.
    pub fn is_idle(&self) -> bool {
        self.waypoints.is_empty() && self.gripper_change.is_none()
    }

    /// Seconds left to the last waypoint at full speed (a lower bound on the time the plan lasts).
    pub fn remaining_s(&self) -> f32 {
        let mut from = self.setpoint.world_from_gripper;
        let mut total = 0.0;
        for (to, _) in &self.waypoints {
            total += self.limits.full_speed_s(&from, to);
            from = *to;
        }
        total
    }

    /// The unexecuted actions of the current chunk, relative to `world_from_current`.
    pub fn seed_in(&self, world_from_current: Pose3) -> Vec<(Pose3, bool)> {
        let current_from_world = world_from_current.inverse();
        self.seed
            .iter()
            .map(|(p, g)| (normalized(current_from_world * *p), *g))
            .collect()
    }

    /// Drops the plan and stops where it is (the stream holds its last setpoint).
    pub fn clear(&mut self) {
        self.waypoints.clear();
        self.seed.clear();
        self.speed = 0.0;
        self.gripper_change = None;
    }

    /// Whether waypoint `i` is one the stream stops on: the last, or one where the gripper changes.
    fn stops_at(&self, i: usize) -> bool {
        let before = if i == 0 {
            self.setpoint.gripper_closed
        } else {
            self.waypoints[i - 1].1
        };
        i + 1 == self.waypoints.len() || self.waypoints[i].1 != before
    }

    /// Full-speed seconds from the setpoint to the next stop.
    fn to_next_stop_s(&self) -> f32 {
        let mut from = self.setpoint.world_from_gripper;
        let mut total = 0.0;
        for (i, (to, _)) in self.waypoints.iter().enumerate() {
            total += self.limits.full_speed_s(&from, to);
            if self.stops_at(i) {
                break;
            }
            from = *to;
        }
        total
    }

    /// Advances one controller period and returns the new setpoint (the held one when no waypoint
    /// is left). `settled`: the follower of this reference has arrived where it is, so a gripper
    /// change waiting at this stop may happen.
    pub fn step(&mut self, settled: bool) -> Setpoint {
        if let Some(closed) = self.gripper_change {
            if !settled {
                return self.setpoint;
            }
            // The gripper changes at rest; the motion goes on from the next period.
            self.setpoint.gripper_closed = closed;
            self.gripper_change = None;
            return self.setpoint;
        }
        if self.waypoints.is_empty() {
            self.speed = 0.0;
            return self.setpoint;
        }
        let dt = self.period_s;
        let ramp = self.limits.ramp_s().max(dt);
        let cap = braking_speed(
            f64::from(self.to_next_stop_s()),
            1.0 / f64::from(ramp),
            f64::from(dt),
        ) as f32;
        self.speed = cap
            .min(1.0)
            .clamp(self.speed - dt / ramp, self.speed + dt / ramp)
            .max(0.0);
        // Full-speed seconds to cover in this period; a waypoint reached leaves the rest for the
        // next segment, except on a stop.
        let mut budget = self.speed * dt;
        while let Some(&(target, closed)) = self.waypoints.front() {
            let from = self.setpoint.world_from_gripper;
            let needed = self.limits.full_speed_s(&from, &target);
            let stop = self.stops_at(0);
            // A waypoint within a microsecond at full speed counts as reached (rounding would
            // otherwise have the braking speed approach it forever).
            if needed > budget + 1e-6 {
                let fraction = budget / needed.max(1e-12);
                self.setpoint.world_from_gripper = Pose3::from_parts(
                    from.translation.lerp(target.translation, fraction),
                    from.rotation.slerp(target.rotation, fraction).normalize(),
                );
                break;
            }
            budget -= needed;
            self.setpoint.world_from_gripper = target;
            self.waypoints.pop_front();
            if closed != self.setpoint.gripper_closed {
                self.gripper_change = Some(closed);
            }
            if stop {
                self.speed = 0.0;
                break;
            }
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
        /// The reference keeps to the speed limits, passes every waypoint in order, and rests
        /// exactly on the last one and on each where the gripper changes, changing the gripper
        /// only there.
        #[test]
        fn the_reference_keeps_its_limits_and_stops_on_gripper_changes(
            xs in proptest::collection::vec(-0.3f32..0.3, 8),
            turn in -2.0f32..2.0,
            close_at in 0usize..8,
        ) {
            let start = Setpoint { world_from_gripper: Pose3::IDENTITY, gripper_closed: false };
            let limits = Limits::default();
            let mut stream = ChunkStream::new(start, limits, 100.0);
            let actions: Vec<(Pose3, bool)> = xs.iter().enumerate().map(|(k, x)| {
                (Pose3::from_parts(Vec3::new(*x, 0.1 * k as f32, 0.0), Quat::from_rotation_z(turn * k as f32 / 8.0)), k >= close_at)
            }).collect();
            stream.load_chunk(Pose3::IDENTITY, false, &actions, Schedule::Whole);
            let mut previous = start;
            let mut passed = 0;
            for _ in 0..100_000 {
                if stream.is_idle() && passed == 8 { break; }
                let before = stream.remaining_waypoints();
                let s = stream.step(true);
                let moved = (s.world_from_gripper.translation - previous.world_from_gripper.translation).length();
                prop_assert!(moved <= limits.max_speed_m_s * 0.01 + 1e-5);
                prop_assert!(rotation_angle_between(s.world_from_gripper.rotation, previous.world_from_gripper.rotation) <= limits.max_rotation_rad_s * 0.01 + 1e-3);
                if s.gripper_closed != previous.gripper_closed {
                    // Only at rest on the waypoint where it changes.
                    prop_assert_eq!(s.world_from_gripper, previous.world_from_gripper);
                    let (at, _) = actions[close_at];
                    prop_assert!((s.world_from_gripper.translation - at.translation).length() < 1e-5);
                }
                let popped = before - stream.remaining_waypoints();
                for (k, (at, _)) in actions.iter().enumerate().skip(passed).take(popped) {
                    if k == 7 || (k == close_at && k > 0) {
                        prop_assert!((s.world_from_gripper.translation - at.translation).length() < 1e-5, "stop {k} missed");
                        prop_assert!(rotation_angle_between(s.world_from_gripper.rotation, at.rotation) < 1e-3);
                    }
                }
                passed += popped;
                previous = s;
            }
            prop_assert_eq!(passed, 8);
            prop_assert!(stream.setpoint().gripper_closed);
        }
    }

    #[test]
    fn schedules_split_the_chunk() {
        let actions: Vec<(Pose3, bool)> = (1..=8)
            .map(|k| (Pose3::from_translation(Vec3::X * k as f32), false))
            .collect();
        let start = Setpoint {
            world_from_gripper: Pose3::IDENTITY,
            gripper_closed: false,
        };
        let mut s = ChunkStream::new(start, Limits::default(), 100.0);
        s.load_chunk(Pose3::IDENTITY, false, &actions, Schedule::Half);
        assert_eq!(
            (s.remaining_waypoints(), s.seed_in(Pose3::IDENTITY).len()),
            (4, 0)
        );
        // A handover keeps the waypoint being approached.
        s.load_chunk(Pose3::IDENTITY, false, &actions, Schedule::Whole);
        assert_eq!(
            (s.remaining_waypoints(), s.seed_in(Pose3::IDENTITY).len()),
            (9, 0)
        );
        s.clear();
        let frame = Pose3::from_translation(Vec3::new(0.0, 1.0, 0.0));
        s.load_chunk(frame, false, &actions, Schedule::Overlap);
        let seed = s.seed_in(frame);
        assert_eq!(seed.len(), 4);
        assert!((seed[0].0.translation - Vec3::X * 5.0).length() < 1e-6);
        assert_eq!(Schedule::parse("overlap"), Some(Schedule::Overlap));
        assert_eq!(Schedule::parse("bogus"), None);
    }
}
