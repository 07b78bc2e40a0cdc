//! The controller-facing side of the planner, free of IPC: one [`Controller::tick`] per controller
//! period turns the chunks the policy answers with and the robot's state into one arm command
//! (pose, IK joint targets, gripper, deadline), and says when to ask for the next chunk.
//!
//! - The reference ([`ChunkStream`]) runs through the executed waypoints; the commanded pose
//!   ([`CartesianFollower`]) follows it within the speed and acceleration limits and inside the
//!   workspace box (braking before its faces); with an arm, IK (seeded by the last commanded joints) and the
//!   [`JointLimiter`] turn it into joint targets within the joints' limits.
//! - Hold, with the reason in the command: no chunk to execute ([`Hold::NoChunk`]), robot state
//!   older than the timeout ([`Hold::StaleState`]: the reference stops, the follower brakes onto
//!   it), or a pose IK cannot reach ([`Hold::Unreachable`]: the joints stay at the last reachable
//!   target, and the command's pose is that target's).
//! - Handover: the next chunk is requested once the plan left is no longer than the recent chunk
//!   latency plus a lead (the time to reach full speed and two periods), so it normally arrives before the
//!   reference needs it; [`Controller::handovers`] reports each chunk's margin.
//!
//! ```
//! use matching_geometry::pose::{Pose3, Vec3};
//! use matching_planner::controller::{Controller, ControllerSettings, Hold, RobotObservation};
//! let mut c = Controller::new(ControllerSettings::default(), None);
//! let state = RobotObservation { world_from_gripper: Pose3::IDENTITY, gripper_closed: false, joints: vec![], stamp_nanos: 0 };
//! assert!(c.tick(0).is_none(), "no command before the first robot state");
//! c.observe(&state);
//! let tick = c.tick(1_000_000).expect("a command once the state is known");
//! assert_eq!(tick.command.hold, Hold::NoChunk);
//! let request = tick.request.expect("the first chunk is asked for at once");
//! let actions: Vec<(Pose3, bool)> = (1..=8).map(|k| (Pose3::from_translation(Vec3::X * 0.01 * k as f32), false)).collect();
//! assert!(c.offer_chunk(request.sequence, Pose3::IDENTITY, &actions, 0, 2_000_000));
//! assert_eq!(c.tick(11_000_000).map(|t| t.command.hold), Some(Hold::Moving));
//! ```

use std::collections::VecDeque;

use matching_geometry::pose::{Pose3, Vec3};

use crate::{
    ChunkStream, Limits, Schedule, Setpoint,
    follower::CartesianFollower,
    joint_limits::JointLimiter,
    robot::{Robot, RobotError, isometry_of},
};

/// Why a command holds (or that it does not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hold {
    /// Executing a chunk (or coming to rest at its end).
    Moving,
    /// At rest with no chunk to execute: before the first, or the next one is late.
    NoChunk,
    /// The robot state is older than the timeout.
    StaleState,
    /// IK cannot reach the pose: the joints hold the last reachable target.
    Unreachable,
    /// At rest with no chunk to execute while a stage upstream is down (set by the daemon's
    /// planner in place of [`Hold::NoChunk`]; the controller itself never gives it).
    UpstreamDown,
}

impl Hold {
    /// Every hold reason.
    pub const ALL: [Hold; 5] = [
        Hold::Moving,
        Hold::NoChunk,
        Hold::StaleState,
        Hold::Unreachable,
        Hold::UpstreamDown,
    ];
}

/// An axis-aligned box in the world frame that commanded positions stay inside, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Smallest x, y, z.
    pub min: Vec3,
    /// Largest x, y, z.
    pub max: Vec3,
}

impl Workspace {
    /// `p` moved to the nearest point of the box, and whether it had to move.
    pub fn clamp(&self, p: Vec3) -> (Vec3, bool) {
        let c = p.clamp(self.min, self.max);
        (c, c != p)
    }
}

impl Default for Workspace {
    /// The simulator's table, from its surface up to 1 m above it.
    fn default() -> Self {
        Self {
            min: Vec3::new(-0.1, -0.7, 0.0),
            max: Vec3::new(1.1, 0.7, 1.0),
        }
    }
}

/// Everything the controller is configured with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerSettings {
    /// Which part of each chunk runs.
    pub schedule: Schedule,
    /// Cartesian speed and acceleration limits.
    pub limits: Limits,
    /// Commands per second.
    pub controller_hz: f64,
    /// Each command's life, nanoseconds.
    pub command_deadline_nanos: u64,
    /// A chunk request unanswered this long is sent again, nanoseconds.
    pub chunk_timeout_nanos: u64,
    /// Requests are at least this far apart, nanoseconds (when the task is done, every chunk is
    /// empty and would otherwise be asked for again at the controller rate).
    pub min_request_interval_nanos: u64,
    /// Robot state older than this holds the arm, nanoseconds.
    pub state_timeout_nanos: u64,
    /// The box commanded positions stay inside.
    pub workspace: Workspace,
    /// Every joint's acceleration limit (with an arm), rad/s² or m/s².
    pub joint_acceleration: f64,
}

impl Default for ControllerSettings {
    fn default() -> Self {
        Self {
            schedule: Schedule::Overlap,
            limits: Limits::default(),
            controller_hz: 100.0,
            command_deadline_nanos: 50_000_000,
            chunk_timeout_nanos: 2_000_000_000,
            min_request_interval_nanos: 50_000_000,
            state_timeout_nanos: 250_000_000,
            workspace: Workspace::default(),
            joint_acceleration: 8.0,
        }
    }
}

/// The robot's measured state.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotObservation {
    /// Measured `world_from_gripper`.
    pub world_from_gripper: Pose3,
    /// The gripper is closed.
    pub gripper_closed: bool,
    /// Measured joint positions (empty when the robot reports none).
    pub joints: Vec<f64>,
    /// Capture time, monotonic nanoseconds.
    pub stamp_nanos: u64,
}

/// One arm command.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    /// Target `world_from_gripper`, inside the workspace (on [`Hold::Unreachable`], the pose of
    /// the last reachable joint target, which the joints brake onto).
    pub world_from_gripper: Pose3,
    /// Close the gripper.
    pub gripper_closed: bool,
    /// Joint targets (empty without an arm).
    pub joints: Vec<f64>,
    /// Why the arm holds, or [`Hold::Moving`].
    pub hold: Hold,
    /// Not to be executed after this monotonic time, nanoseconds.
    pub deadline_nanos: u64,
    /// Capture time of the scene behind the chunk being executed, monotonic nanoseconds (0
    /// before the first chunk).
    pub capture_nanos: u64,
}

/// A chunk to ask the policy for.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The request's number: only the answer carrying it is executed.
    pub sequence: u64,
    /// The frame the seed is expressed in (the reference's pose now).
    pub world_from_current: Pose3,
    /// The unexecuted actions of the current chunk (overlap schedule), relative to
    /// `world_from_current`.
    pub seed: Vec<(Pose3, bool)>,
}

/// What one tick produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// The command to send now.
    pub command: Command,
    /// A chunk request to send now.
    pub request: Option<Request>,
}

/// Chunk handovers of the episode: margins are the full-speed seconds of plan left when a chunk
/// arrived (negative: how long the arm had been waiting for it).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Handovers {
    /// Every chunk's margin, seconds, in arrival order.
    pub margins_s: Vec<f32>,
    /// Chunks that arrived after the plan had run out.
    pub late: u64,
    /// Chunk requests sent again after the timeout.
    pub retried: u64,
}

impl Handovers {
    /// The `q`-quantile (0..=1, nearest rank) of the margins, seconds; `None` before the first
    /// handover.
    pub fn margin_quantile_s(&self, q: f32) -> Option<f32> {
        let mut margins = self.margins_s.clone();
        margins.sort_by(f32::total_cmp);
        margins
            .get(((margins.len() as f32 - 1.0) * q.clamp(0.0, 1.0)).round() as usize)
            .copied()
    }
}

/// Counters of the episode.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counters {
    /// Poses IK could not reach.
    pub ik_failures: u64,
    /// Waypoints moved into the workspace box.
    pub clamped: u64,
    /// Ticks held on a stale robot state.
    pub stale: u64,
    /// IK solutions refused for lying on another branch (a joint more than
    /// [`MAX_JOINT_JUMP_RAD`] from the commanded joints); counted in `ik_failures` too.
    pub branch_jumps: u64,
}

/// The most an IK solution may differ from the commanded joints in any joint, rad (or m).
pub const MAX_JOINT_JUMP_RAD: f64 = 0.5;

/// A chunk taken and not yet handed over.
#[derive(Debug, Clone)]
struct PendingChunk {
    /// The gripper pose it was predicted from.
    world_from_predicted: Pose3,
    /// The gripper state when it was asked for.
    closed_when_asked: bool,
    /// Its actions relative to `world_from_predicted`, inside the workspace.
    actions: Vec<(Pose3, bool)>,
    /// Capture time of the scene it was predicted from, monotonic nanoseconds.
    capture_nanos: u64,
}

/// The planner's state for one episode (see the module's documentation).
#[derive(Debug, Clone)]
pub struct Controller {
    settings: ControllerSettings,
    arm: Option<Robot>,
    state: Option<RobotObservation>,
    stream: Option<ChunkStream>,
    follower: Option<CartesianFollower>,
    limiter: Option<JointLimiter>,
    /// The last joint target IK reached.
    reachable: Option<Vec<f64>>,
    /// The next chunk, waiting for the handover.
    pending: Option<PendingChunk>,
    /// Chunks handed over to the reference this episode.
    loaded: u64,
    /// Capture time behind the chunk being executed (0 before the first).
    executing_capture_nanos: u64,
    /// Whether the last chunk handed over had any motion left to do.
    last_chunk_moved: bool,
    /// When the last request was sent.
    last_request_nanos: Option<u64>,
    /// The request waiting for its answer: (sequence, sent at, gripper closed then).
    outstanding: Option<(u64, u64, bool)>,
    sequence: u64,
    /// Recent request → chunk round trips, nanoseconds.
    latencies: VecDeque<u64>,
    /// When the plan ran out with a chunk still to come.
    dry_since: Option<u64>,
    handovers: Handovers,
    counters: Counters,
    last_ik_failure: Option<RobotError>,
    /// The previous joint target and the one before (for their velocity and acceleration).
    last_target: Option<Vec<f64>>,
    target_before: Option<Vec<f64>>,
    /// The fraction of the Cartesian speed limits the joints allow now.
    pace: f32,
}

impl Controller {
    /// A controller with `arm` for joint targets (or poses only).
    pub fn new(settings: ControllerSettings, arm: Option<Robot>) -> Self {
        Self {
            settings,
            arm,
            state: None,
            stream: None,
            follower: None,
            limiter: None,
            reachable: None,
            pending: None,
            loaded: 0,
            executing_capture_nanos: 0,
            last_chunk_moved: false,
            last_request_nanos: None,
            outstanding: None,
            sequence: 0,
            latencies: VecDeque::new(),
            dry_since: None,
            handovers: Handovers::default(),
            counters: Counters::default(),
            last_ik_failure: None,
            last_target: None,
            target_before: None,
            pace: 1.0,
        }
    }

    /// Forgets the episode (plan, chunks, counters); the next tick starts from the robot's state.
    pub fn reset(&mut self) {
        *self = Self {
            sequence: self.sequence,
            latencies: std::mem::take(&mut self.latencies),
            ..Self::new(self.settings, self.arm.take())
        };
    }

    /// The episode's handovers.
    pub fn handovers(&self) -> &Handovers {
        &self.handovers
    }

    /// The episode's counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Why IK last failed (for the log).
    pub fn last_ik_failure(&self) -> Option<&RobotError> {
        self.last_ik_failure.as_ref()
    }

    /// Takes a robot state (the newest wins).
    pub fn observe(&mut self, state: &RobotObservation) {
        if self
            .state
            .as_ref()
            .is_none_or(|s| s.stamp_nanos <= state.stamp_nanos)
        {
            self.state = Some(state.clone());
        }
    }

    /// Offers the policy's answer to request `sequence`: `actions` relative to
    /// `world_from_current`, predicted from the scene captured at `capture_nanos`. Only the answer
    /// to the outstanding request is taken (true); any other (late, duplicate, another
    /// episode's) is refused.
    pub fn offer_chunk(
        &mut self,
        sequence: u64,
        world_from_current: Pose3,
        actions: &[(Pose3, bool)],
        capture_nanos: u64,
        now_nanos: u64,
    ) -> bool {
        let Some((expected, sent, closed_when_asked)) = self.outstanding else {
            return false;
        };
        if expected != sequence || actions.is_empty() {
            return false;
        }
        self.outstanding = None;
        if self.latencies.len() == 8 {
            self.latencies.pop_front();
        }
        self.latencies.push_back(now_nanos.saturating_sub(sent));
        // The first chunk of an episode is not a handover, nor one after a chunk with no motion.
        if self.loaded > 0 && self.last_chunk_moved {
            let margin = match (self.dry_since, &self.stream) {
                (Some(since), _) => {
                    self.handovers.late += 1;
                    -(now_nanos.saturating_sub(since) as f64 * 1e-9) as f32
                }
                (None, Some(stream)) => stream.remaining_s(),
                (None, None) => 0.0,
            };
            self.handovers.margins_s.push(margin);
        }
        self.dry_since = None;
        let ws = self.settings.workspace;
        let current_from_world = world_from_current.inverse();
        let inside: Vec<(Pose3, bool)> = actions
            .iter()
            .map(|(p, g)| {
                let mut in_world = world_from_current * *p;
                let (t, moved) = ws.clamp(in_world.translation);
                self.counters.clamped += u64::from(moved);
                in_world.translation = t;
                (current_from_world * in_world, *g)
            })
            .collect();
        self.pending = Some(PendingChunk {
            world_from_predicted: world_from_current,
            closed_when_asked,
            actions: inside,
            capture_nanos,
        });
        true
    }

    /// The round trip the next request should expect: the slowest of the recent ones (100 ms
    /// before any).
    fn expected_latency_s(&self) -> f32 {
        self.latencies
            .iter()
            .max()
            .map_or(0.1, |n| *n as f32 * 1e-9)
    }

    /// One controller period at `now_nanos`: the command to send, and a chunk request when one is
    /// due; nothing before the first robot state (there is no pose to hold).
    pub fn tick(&mut self, now_nanos: u64) -> Option<Tick> {
        let dt = (1.0 / self.settings.controller_hz) as f32;
        let fresh = self.state.as_ref().is_some_and(|s| {
            now_nanos.saturating_sub(s.stamp_nanos) <= self.settings.state_timeout_nanos
        });
        let state = self.state.clone()?;
        let limits = self.settings.limits;
        let expected_latency_s = self.expected_latency_s();
        let start = Setpoint {
            world_from_gripper: state.world_from_gripper,
            gripper_closed: state.gripper_closed,
        };
        let stream = self.stream.get_or_insert_with(|| {
            ChunkStream::new(start, limits, self.settings.controller_hz as f32)
        });
        let follower = self.follower.get_or_insert_with(|| {
            let ws = self.settings.workspace;
            CartesianFollower::new(state.world_from_gripper, limits).within(ws.min, ws.max)
        });

        // Hand over to a waiting chunk while the reference approaches its last waypoint.
        if stream.remaining_waypoints() <= 1
            && let Some(chunk) = self.pending.take()
        {
            stream.load_chunk(
                chunk.world_from_predicted,
                chunk.closed_when_asked,
                &chunk.actions,
                self.settings.schedule,
            );
            self.loaded += 1;
            self.executing_capture_nanos = chunk.capture_nanos;
            self.last_chunk_moved = stream.remaining_s() > 1e-3;
        }
        let mut hold = if fresh {
            Hold::Moving
        } else {
            Hold::StaleState
        };
        if fresh {
            let settled = follower.settled_on(&stream.setpoint().world_from_gripper);
            stream.step(settled);
        } else {
            self.counters.stale += 1;
        }
        let reference = stream.setpoint();
        let mut pose = follower.step(&reference.world_from_gripper, dt);
        if stream.is_idle() && hold == Hold::Moving {
            if self.dry_since.is_none() && self.pending.is_none() && self.loaded > 0 {
                self.dry_since = Some(now_nanos);
            }
            // Holding once the last motion has come to rest.
            if follower.settled_on(&reference.world_from_gripper) {
                hold = Hold::NoChunk;
            }
        }

        // The request: when the plan left no longer covers the expected latency plus a lead.
        let mut request = None;
        let stale_request = self.outstanding.is_some_and(|(_, at, _)| {
            now_nanos.saturating_sub(at) > self.settings.chunk_timeout_nanos
        });
        let lead = limits.ramp_s() + 2.0 * dt;
        let spaced = self.last_request_nanos.is_none_or(|at| {
            now_nanos.saturating_sub(at) >= self.settings.min_request_interval_nanos
        });
        if fresh
            && spaced
            && self.pending.is_none()
            && (self.outstanding.is_none() || stale_request)
            && stream.remaining_s() <= expected_latency_s + lead
        {
            if stale_request {
                self.handovers.retried += 1;
            }
            self.sequence += 1;
            let here = reference.world_from_gripper;
            request = Some(Request {
                sequence: self.sequence,
                world_from_current: here,
                seed: stream.seed_in(here),
            });
            self.outstanding = Some((self.sequence, now_nanos, reference.gripper_closed));
            self.last_request_nanos = Some(now_nanos);
        }

        let mut joints = Vec::new();
        if let Some(arm) = self.arm.take() {
            let (q, reached) = self.joint_targets(&arm, &pose, &state, dt);
            // While IK fails, the pose commanded is where the held joints put the gripper, and
            // the follower stops there (it tries the reference again from there).
            if !reached {
                hold = Hold::Unreachable;
                if let Some(at) = self
                    .reachable
                    .as_ref()
                    .and_then(|t| arm.forward_pose(t).ok())
                {
                    pose = at;
                    if let Some(f) = &mut self.follower {
                        f.halt_at(at);
                    }
                }
            }
            joints = q;
            self.arm = Some(arm);
        }
        Some(Tick {
            command: Command {
                world_from_gripper: pose,
                gripper_closed: reference.gripper_closed,
                joints,
                hold,
                deadline_nanos: now_nanos + self.settings.command_deadline_nanos,
                capture_nanos: self.executing_capture_nanos,
            },
            request,
        })
    }

    /// IK of `pose` seeded by the last commanded joints (or the robot's, or anywhere), through
    /// the joint limiter; false when IK failed and the joints hold the last reachable target.
    fn joint_targets(
        &mut self,
        arm: &Robot,
        pose: &Pose3,
        state: &RobotObservation,
        dt: f32,
    ) -> (Vec<f64>, bool) {
        let seed = self
            .limiter
            .as_ref()
            .map(|l| l.positions().to_vec())
            .or_else(|| (state.joints.len() == arm.joints.len()).then(|| state.joints.clone()));
        let solved: Result<Vec<f64>, RobotError> = match &seed {
            Some(seed) => arm.inverse_pose(pose, seed),
            None => arm.inverse_anywhere(&isometry_of(pose), 64),
        };
        // A solution far from the joints now is another IK branch: getting there would sweep
        // the arm through the workspace, so it counts as unreachable from here. (Near a
        // singularity, where a small motion needs fast joints, the pace below slows the pose.)
        let solved = solved.and_then(|q| {
            let Some(seed) = &seed else { return Ok(q) };
            let (joint, by_rad) = q
                .iter()
                .zip(seed)
                .map(|(a, b)| (a - b).abs())
                .enumerate()
                .fold(
                    (0, 0.0),
                    |best, (i, d)| if d > best.1 { (i, d) } else { best },
                );
            if by_rad > MAX_JOINT_JUMP_RAD {
                self.counters.branch_jumps += 1;
                Err(RobotError::BranchJump { joint, by_rad })
            } else {
                Ok(q)
            }
        });
        let (target, reached) = match solved {
            Ok(q) => {
                self.reachable = Some(q.clone());
                (q, true)
            }
            Err(e) => {
                self.counters.ik_failures += 1;
                self.last_ik_failure = Some(e);
                let held = self
                    .reachable
                    .clone()
                    .or(seed)
                    .unwrap_or_else(|| arm.rest());
                (held, false)
            }
        };
        let start = if state.joints.len() == arm.joints.len() {
            &state.joints
        } else {
            &target
        };
        let limiter = self
            .limiter
            .get_or_insert_with(|| JointLimiter::new(arm, self.settings.joint_acceleration, start));
        // Where the pose asks the joints for more than half their speed or acceleration limits
        // (near a singularity), or they fall two steps behind, the pose slows down to their
        // pace, so that the joints follow its path instead of overshooting it; the pace
        // recovers over half a second.
        let dt64 = f64::from(dt);
        let a = self.settings.joint_acceleration;
        let mut over = 0.0f64;
        for (i, j) in arm.joints.iter().enumerate() {
            let step = j.velocity * dt64;
            over = over.max((target[i] - limiter.positions()[i]).abs() / (2.0 * step));
            if let Some(p) = &self.last_target {
                over = over.max((target[i] - p[i]).abs() / (0.5 * step));
                if let Some(pp) = &self.target_before {
                    let acceleration = (target[i] - 2.0 * p[i] + pp[i]).abs() / (dt64 * dt64);
                    over = over.max(acceleration / (0.5 * a));
                }
            }
        }
        let over = over as f32;
        self.pace = if over > 1.0 {
            self.pace / over
        } else {
            (self.pace + 2.0 * dt).min(1.0)
        };
        if let Some(f) = &mut self.follower {
            f.slow_to(self.pace);
        }
        self.target_before = self.last_target.replace(target.clone());
        (limiter.step(&target, f64::from(dt)).to_vec(), reached)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn margin_quantiles_take_the_nearest_rank() {
        let none = Handovers::default();
        assert_eq!(none.margin_quantile_s(0.5), None);
        let h = Handovers {
            margins_s: vec![0.3, -0.1, 0.2, 0.1],
            ..Handovers::default()
        };
        assert_eq!(h.margin_quantile_s(0.0), Some(-0.1));
        assert_eq!(h.margin_quantile_s(0.5), Some(0.2));
        assert_eq!(h.margin_quantile_s(1.0), Some(0.3));
    }

    use super::*;
    use matching_geometry::pose::Quat;
    use proptest::prelude::*;

    const PERIOD: u64 = 10_000_000;

    fn observation(pose: Pose3, stamp_nanos: u64) -> RobotObservation {
        RobotObservation {
            world_from_gripper: pose,
            gripper_closed: false,
            joints: Vec::new(),
            stamp_nanos,
        }
    }

    /// A test double of the policy: answers each request `latency` ticks later with `chunk`'s
    /// actions for it.
    struct Policy<F: FnMut(&Request) -> Vec<(Pose3, bool)>> {
        latency: u64,
        queue: VecDeque<(u64, Request)>,
        chunk: F,
    }

    impl<F: FnMut(&Request) -> Vec<(Pose3, bool)>> Policy<F> {
        fn new(latency: u64, chunk: F) -> Self {
            Self {
                latency,
                queue: VecDeque::new(),
                chunk,
            }
        }

        fn take(&mut self, tick: u64, request: Option<Request>) {
            if let Some(r) = request {
                self.queue.push_back((tick + self.latency, r));
            }
        }

        fn answer(&mut self, tick: u64, c: &mut Controller) {
            while self.queue.front().is_some_and(|(due, _)| *due <= tick) {
                let (_, r) = self.queue.pop_front().unwrap_or_else(|| unreachable!());
                let actions = (self.chunk)(&r);
                c.offer_chunk(r.sequence, r.world_from_current, &actions, 0, tick * PERIOD);
            }
        }
    }

    /// Runs `ticks` periods with the robot reporting each command's pose as reached; returns the
    /// commands.
    fn run<F: FnMut(&Request) -> Vec<(Pose3, bool)>>(
        c: &mut Controller,
        policy: &mut Policy<F>,
        start: Pose3,
        ticks: u64,
    ) -> Vec<(Command, bool)> {
        let mut pose = start;
        let mut out = Vec::new();
        for t in 0..ticks {
            c.observe(&observation(pose, t * PERIOD));
            policy.answer(t, c);
            let loaded = c.loaded;
            let tick = c
                .tick(t * PERIOD)
                .unwrap_or_else(|| unreachable!("a state was observed"));
            policy.take(t, tick.request);
            pose = tick.command.world_from_gripper;
            out.push((tick.command, c.loaded != loaded));
        }
        out
    }

    /// A policy double that goes round a circle of 0.15 m radius, 1 cm per action, each chunk
    /// starting where the previous chunk's executed half ended.
    fn circle() -> impl FnMut(&Request) -> Vec<(Pose3, bool)> {
        let mut index = 0usize;
        move |r: &Request| {
            let centre = start_pose().translation - Vec3::new(0.15, 0.0, 0.0);
            let actions = (1..=8)
                .map(|k| {
                    let angle = (index + k) as f32 * 0.01 / 0.15;
                    let at = centre + Vec3::new(angle.cos(), angle.sin(), 0.0) * 0.15;
                    let world = Pose3::from_parts(at, start_pose().rotation);
                    (r.world_from_current.inverse() * world, false)
                })
                .collect();
            index += 4;
            actions
        }
    }

    fn steady(k: usize) -> Vec<(Pose3, bool)> {
        (1..=k)
            .map(|i| {
                (
                    Pose3::from_translation(Vec3::new(0.01 * i as f32, 0.0, 0.0)),
                    false,
                )
            })
            .collect()
    }

    fn start_pose() -> Pose3 {
        Pose3::from_parts(
            Vec3::new(0.4, 0.0, 0.3),
            Quat::from_rotation_x(std::f32::consts::PI),
        )
    }

    /// A policy double that answers each request with the next of `chunks` (translations and
    /// yaws relative to the request's pose, gripper states), round and round.
    fn cycled(
        chunks: Vec<Vec<([f32; 3], f32, bool)>>,
    ) -> impl FnMut(&Request) -> Vec<(Pose3, bool)> {
        let mut next = chunks.into_iter().cycle();
        move |_: &Request| {
            let chunk = next.next().unwrap_or_default();
            chunk
                .iter()
                .map(|(t, yaw, g)| {
                    (
                        Pose3::from_parts(Vec3::from_array(*t), Quat::from_rotation_z(*yaw)),
                        *g,
                    )
                })
                .collect()
        }
    }

    /// Every command moves no faster than the speed limits and changes its velocity by no more
    /// than the acceleration limits allow (each within the planner's bound: a·dt + 2 mm/s);
    /// returns the handovers seen.
    fn check_continuity(commands: &[(Command, bool)], l: Limits) -> Result<usize, TestCaseError> {
        let dt = 0.01f32;
        let mut handovers = 0;
        for w in commands.windows(3) {
            let [(a, _), (b, _), (d, handover)] = w else {
                unreachable!()
            };
            let v0 = (b.world_from_gripper.translation - a.world_from_gripper.translation) / dt;
            let v1 = (d.world_from_gripper.translation - b.world_from_gripper.translation) / dt;
            prop_assert!(
                v1.length() <= l.max_speed_m_s + 1e-3,
                "speed {}",
                v1.length()
            );
            prop_assert!(
                (v1 - v0).length() <= l.max_acceleration_m_s2 * dt + 2e-3,
                "acceleration {} (handover {handover}) {a:?} {b:?} {d:?}",
                (v1 - v0).length() / dt
            );
            let w0 = (b.world_from_gripper.rotation * a.world_from_gripper.rotation.inverse())
                .to_scaled_axis()
                / dt;
            let w1 = (d.world_from_gripper.rotation * b.world_from_gripper.rotation.inverse())
                .to_scaled_axis()
                / dt;
            prop_assert!(w1.length() <= l.max_rotation_rad_s + 1e-2);
            prop_assert!((w1 - w0).length() <= l.max_angular_acceleration_rad_s2 * dt + 2e-2);
            handovers += usize::from(*handover);
        }
        Ok(handovers)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Random chunks inside the workspace, answered after random latencies: every command
        /// moves no faster than the speed limits and changes its velocity by no more than the
        /// acceleration limits allow, at chunk handovers as everywhere else.
        #[test]
        fn commands_are_continuous_in_position_and_velocity(
            chunks in proptest::collection::vec(
                proptest::collection::vec((proptest::array::uniform3(-0.08f32..0.08), -0.6f32..0.6, any::<bool>()), 8),
                6,
            ),
            latency in 0u64..40,
        ) {
            // A box the chunks never reach: its faces are tested below.
            let settings = ControllerSettings {
                workspace: Workspace { min: Vec3::splat(-10.0), max: Vec3::splat(10.0) },
                ..ControllerSettings::default()
            };
            let mut c = Controller::new(settings, None);
            let mut policy = Policy::new(latency, cycled(chunks));
            let commands = run(&mut c, &mut policy, start_pose(), 1500);
            let handovers = check_continuity(&commands, settings.limits)?;
            prop_assert!(handovers >= 3, "only {handovers} handovers");
        }

        /// Random chunks that reach past the workspace's faces: braking before a face and
        /// following the reference along it share the acceleration limit.
        #[test]
        fn commands_stay_continuous_along_the_workspace_faces(
            chunks in proptest::collection::vec(
                proptest::collection::vec((proptest::array::uniform3(-0.6f32..0.6), -0.6f32..0.6, any::<bool>()), 8),
                6,
            ),
            latency in 0u64..40,
        ) {
            let settings = ControllerSettings::default();
            let mut c = Controller::new(settings, None);
            let mut policy = Policy::new(latency, cycled(chunks));
            let commands = run(&mut c, &mut policy, start_pose(), 1500);
            prop_assume!(c.counters().clamped > 0, "no waypoint reached past a face");
            check_continuity(&commands, settings.limits)?;
        }

        /// Random chunks anywhere (inside and far outside the arm's reach and the workspace): the
        /// commanded positions stay in the box and the joint targets within every joint limit;
        /// the joint targets' own pose leaves the box only by the limiter's braking distance when
        /// IK fails mid-motion and the joints brake onto the last reachable target within their
        /// acceleration limits (about 1 cm at the default limits; 1.01 cm in the saved regression
        /// case, so the bound asserted is 1.5 cm).
        #[test]
        fn limits_are_never_exceeded_under_random_chunks(
            chunks in proptest::collection::vec(
                proptest::collection::vec((proptest::array::uniform3(-0.6f32..0.6), -3.0f32..3.0), 8),
                4,
            ),
        ) {
            let settings = ControllerSettings::default();
            let arm = Robot::generic6();
            let mut c = Controller::new(settings, Some(arm.clone()));
            let mut next = chunks.into_iter().cycle();
            let mut policy = Policy::new(
                3,
                |_: &Request| {
                    let chunk = next.next().unwrap_or_default();
                    chunk.iter().map(|(t, yaw)| (Pose3::from_parts(Vec3::from_array(*t), Quat::from_rotation_y(*yaw)), false)).collect()
                },
            );
            let commands = run(&mut c, &mut policy, start_pose(), 400);
            let ws = settings.workspace;
            let dt = 0.01;
            let mut previous_v = [0.0; 6];
            let mut previous_q: Option<Vec<f64>> = None;
            for (command, _) in &commands {
                let p = command.world_from_gripper.translation;
                prop_assert!(p.cmpge(ws.min).all() && p.cmple(ws.max).all(), "{p} outside the workspace");
                prop_assert_eq!(command.joints.len(), 6);
                let at = arm.forward_pose(&command.joints).map_err(|e| TestCaseError::fail(e.to_string()))?.translation;
                let margin = Vec3::splat(1.5e-2);
                prop_assert!(at.cmpge(ws.min - margin).all() && at.cmple(ws.max + margin).all(), "joints at {at}, outside the workspace: {command:?} counters {:?}", c.counters());
                for (i, j) in arm.joints.iter().enumerate() {
                    let q = command.joints[i];
                    prop_assert!(q >= j.lower - 1e-9 && q <= j.upper + 1e-9, "position of {}", j.name);
                    if let Some(prev) = &previous_q {
                        let v = (q - prev[i]) / dt;
                        prop_assert!(v.abs() <= j.velocity + 1e-6, "velocity of {}", j.name);
                        prop_assert!((v - previous_v[i]).abs() <= settings.joint_acceleration * dt + 1e-6, "acceleration of {}", j.name);
                        previous_v[i] = v;
                    }
                }
                previous_q = Some(command.joints.clone());
            }
        }
    }

    #[test]
    fn a_steady_policy_is_followed_without_a_late_handover() {
        let mut c = Controller::new(ControllerSettings::default(), None);
        let mut policy = Policy::new(5, circle());
        let commands = run(&mut c, &mut policy, start_pose(), 1000);
        let h = c.handovers();
        assert!(h.margins_s.len() > 10, "{h:?}");
        assert_eq!(h.late, 0, "{h:?}");
        assert!(h.margins_s.iter().all(|m| *m > 0.0), "{h:?}");
        // Moving the whole time after the start: 10 s at up to 0.25 m/s.
        let travelled: f32 = commands
            .windows(2)
            .map(|w| {
                (w[1].0.world_from_gripper.translation - w[0].0.world_from_gripper.translation)
                    .length()
            })
            .sum();
        assert!(travelled > 1.5, "travelled {travelled} m");
        assert!(commands[100..].iter().all(|(c, _)| c.hold == Hold::Moving));
    }

    #[test]
    fn a_slow_policy_makes_late_handovers_and_the_arm_holds_meanwhile() {
        let mut c = Controller::new(ControllerSettings::default(), None);
        let mut policy = Policy::new(60, circle());
        let commands = run(&mut c, &mut policy, start_pose(), 1000);
        let h = c.handovers();
        assert!(h.late > 0 && h.margins_s.iter().any(|m| *m < 0.0), "{h:?}");
        let held: Vec<&Command> = commands
            .iter()
            .map(|(c, _)| c)
            .filter(|c| c.hold == Hold::NoChunk)
            .collect();
        assert!(!held.is_empty());
    }

    #[test]
    fn without_an_answer_the_arm_holds_and_no_unasked_chunk_runs() {
        let mut c = Controller::new(ControllerSettings::default(), None);
        let mut answered = 0;
        let mut policy = Policy::new(2, |_: &Request| {
            answered += 1;
            if answered == 1 { steady(8) } else { Vec::new() }
        });
        let commands = run(&mut c, &mut policy, start_pose(), 400);
        let last = &commands[399].0;
        assert_eq!(last.hold, Hold::NoChunk);
        let rest = commands[300..]
            .iter()
            .all(|(c, _)| c.world_from_gripper == last.world_from_gripper);
        assert!(rest, "the arm moved while no chunk was there");
        // A chunk for a request never sent, or the answer to an old one, is refused.
        assert!(!c.offer_chunk(999, Pose3::IDENTITY, &steady(8), 0, 4_000_000_000));
        // The unanswered request is sent again after the timeout.
        for t in 400..700 {
            c.observe(&observation(last.world_from_gripper, t * PERIOD));
            c.tick(t * PERIOD);
        }
        assert!(c.handovers().retried >= 1);
    }

    #[test]
    fn a_stale_robot_state_stops_the_arm_and_a_fresh_one_resumes() {
        let settings = ControllerSettings::default();
        let mut c = Controller::new(settings, None);
        c.observe(&observation(start_pose(), 0));
        let first = c
            .tick(0)
            .and_then(|t| t.request)
            .unwrap_or_else(|| unreachable!());
        assert!(c.offer_chunk(
            first.sequence,
            first.world_from_current,
            &steady(8),
            0,
            PERIOD
        ));
        let mut last = None;
        for t in 1..400u64 {
            // The robot stops reporting after 0.5 s.
            if t < 50 {
                c.observe(&observation(start_pose(), t * PERIOD));
            }
            let tick = c.tick(t * PERIOD).unwrap_or_else(|| unreachable!());
            if t > 80 {
                assert_eq!(tick.command.hold, Hold::StaleState, "tick {t}");
                assert!(tick.request.is_none());
            }
            last = Some(tick.command);
        }
        let held = last.unwrap_or_else(|| unreachable!()).world_from_gripper;
        let again = c.tick(400 * PERIOD).unwrap_or_else(|| unreachable!());
        assert_eq!(
            again.command.world_from_gripper, held,
            "the arm moved on a stale state"
        );
        c.observe(&observation(held, 401 * PERIOD));
        let resumed = c.tick(401 * PERIOD).unwrap_or_else(|| unreachable!());
        assert_ne!(resumed.command.hold, Hold::StaleState);
        assert!(c.counters().stale > 300);
    }

    #[test]
    fn an_unreachable_pose_holds_the_last_reachable_joints() {
        let arm = Robot::generic6();
        let mut c = Controller::new(ControllerSettings::default(), Some(arm.clone()));
        let start = start_pose();
        // Outside the box, and where it is clamped to, (1.1, 0.7, 1.0), past the arm's reach.
        let mut policy = Policy::new(1, |r: &Request| {
            let far = Pose3::from_parts(Vec3::new(1.3, 0.9, 1.2), start.rotation);
            let relative = r.world_from_current.inverse() * far;
            vec![(relative, false); 8]
        });
        let commands = run(&mut c, &mut policy, start, 800);
        let held: Vec<&Command> = commands
            .iter()
            .map(|(c, _)| c)
            .filter(|c| c.hold == Hold::Unreachable)
            .collect();
        assert!(!held.is_empty());
        let last = held[held.len() - 1];
        let reached = arm
            .forward_pose(&last.joints)
            .unwrap_or_else(|e| panic!("{e}"));
        assert!((reached.translation - last.world_from_gripper.translation).length() < 1e-3);
        assert!(c.counters().ik_failures > 0 && c.counters().clamped > 0);
    }
}
