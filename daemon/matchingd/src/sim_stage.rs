//! The simulated arm, IPC-free: the scenario's world and how it executes decoded arm commands —
//! their gripper pose, or in joint mode their joint targets through the arm's forward
//! kinematics — and the running episode's trace ([`EpisodeTrace`]), whose outcome it gives when
//! the episode ends. An ended episode's world is put back as it was at the start (the
//! operator's reset between trials), so the next episode finds its task undone. The sim role
//! (`roles::sim`) decodes the commands, hands them over and publishes the world's frames and
//! robot states.

use matching_geometry::pose::pose_to_array;
use matching_ipc_schema::drop_reason;

use crate::codec::episode::EpisodeCommand;
use matching_planner::{
    controller::{Command, Hold},
    robot::{Robot, RobotError},
};
use matching_sim::{
    SimError,
    outcome::{EpisodeOutcome, EpisodeTrace},
    task::TaskSpec,
    world::{GripperCommand, World},
};

/// What became of one command.
#[derive(Debug)]
pub enum Applied {
    /// The world stepped to it.
    Moved,
    /// It arrived past its deadline: ignored.
    Late,
    /// Joint mode, and its joint targets have no pose (too few, or outside the arm's model).
    Unusable(RobotError),
    /// A command of the episode that just ended (still in flight when it stopped): ignored, so
    /// it cannot disturb the world that was reset for the next one.
    Ended,
}

impl Applied {
    /// The heartbeat's drop reason of a command that did not move the arm.
    pub fn drop_reason(&self) -> Option<usize> {
        match self {
            Applied::Moved => None,
            Applied::Late => Some(drop_reason::LATE),
            Applied::Unusable(_) => Some(drop_reason::REFUSED),
            Applied::Ended => Some(drop_reason::OTHER),
        }
    }
}

/// The simulated arm: the world and how it executes commands.
pub struct SimArm {
    spec: TaskSpec,
    world: World,
    /// The world as the scenario set it up: each episode starts from it.
    initial: World,
    /// The episode that ended last (its late commands are ignored), until another starts.
    ended: Option<u64>,
    /// The running episode's trace (none before the first episode or after one ended).
    trace: Option<EpisodeTrace>,
    /// The running episode's outcome when the task succeeded (its trace stops there).
    succeeded: Option<EpisodeOutcome>,
    /// Joint mode: the arm executes the joint targets; its pose is their forward kinematics.
    arm: Option<Robot>,
    joints: Vec<f32>,
    late: u64,
    episode: u64,
}

impl SimArm {
    /// The arm in `world` of task `spec`; `arm`: joint mode, with that arm's kinematics.
    pub fn new(spec: TaskSpec, world: World, arm: Option<Robot>) -> Self {
        Self {
            spec,
            initial: world.clone(),
            world,
            ended: None,
            trace: None,
            succeeded: None,
            arm,
            joints: Vec::new(),
            late: 0,
            episode: 0,
        }
    }

    /// Applies `command` of episode `episode_id` at time `now_nanos` (its deadline's clock).
    pub fn apply(
        &mut self,
        episode_id: u64,
        command: &Command,
        now_nanos: u64,
    ) -> Result<Applied, SimError> {
        if self.ended == Some(episode_id) {
            return Ok(Applied::Ended);
        }
        if now_nanos > command.deadline_nanos {
            self.late += 1;
            tracing::warn!(
                late = self.late,
                "sim: arm command past its deadline ignored"
            );
            return Ok(Applied::Late);
        }
        let world_from_gripper = match &self.arm {
            None => command.world_from_gripper,
            Some(arm) => match arm.forward_pose(&command.joints) {
                Ok(pose) => {
                    self.joints = command.joints.iter().map(|q| *q as f32).collect();
                    pose
                }
                Err(e) => {
                    tracing::warn!("sim: a command without usable joint targets ignored: {e}");
                    return Ok(Applied::Unusable(e));
                }
            },
        };
        if episode_id != self.episode {
            self.set_episode(episode_id);
        }
        self.world.step(&GripperCommand {
            world_from_gripper,
            close: command.gripper_closed,
        })?;
        if self.succeeded.is_none()
            && let Some(trace) = &mut self.trace
        {
            trace.observe(&self.world, command.hold != Hold::Moving);
            // The episode has done its task: what it did up to here is its outcome.
            if self.spec.success(&self.world) {
                self.succeeded = Some(trace.outcome(&self.spec, &self.world));
            }
        }
        Ok(Applied::Moved)
    }

    /// The world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The gripper's pose, wire layout.
    pub fn pose(&self) -> [f32; 7] {
        pose_to_array(&self.world.gripper.world_from_gripper)
    }

    /// Whether the gripper is closed.
    pub fn closed(&self) -> bool {
        self.world.gripper.closed
    }

    /// The joints of the last executed joint targets (empty in pose mode).
    pub fn joints(&self) -> &[f32] {
        &self.joints
    }

    /// Commands ignored for arriving past their deadline.
    pub fn late(&self) -> u64 {
        self.late
    }

    /// The episode of the last executed command (or the one set by [`SimArm::set_episode`]).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Sets the running episode (from the episode state, or a command of another episode) and
    /// starts its trace from the world as it is; the episode already traced is left as it is.
    pub fn set_episode(&mut self, episode_id: u64) {
        if episode_id == self.episode && self.trace.is_some() {
            return;
        }
        self.episode = episode_id;
        self.ended = None;
        self.succeeded = None;
        self.trace = EpisodeTrace::new(&self.spec, &self.world.state)
            .inspect_err(|e| {
                tracing::warn!("sim: episode {episode_id} runs without an outcome trace: {e}")
            })
            .ok();
    }

    /// An episode started (set as the running one, [`Self::set_episode`]) or stopped (ended,
    /// its outcome written under `data_dir`, [`Self::finish_episode`]).
    pub fn episode_command(&mut self, command: &EpisodeCommand, data_dir: &std::path::Path) {
        match command.started() {
            Some(id) => self.set_episode(id),
            None => self.finish_episode(data_dir),
        }
    }

    /// Ends the running episode: its outcome — what it did until its task succeeded, or until
    /// now (none when no episode was traced) — and the world reset for the next one.
    pub fn end_episode(&mut self) -> Option<(u64, EpisodeOutcome)> {
        let trace = self.trace.take()?;
        let outcome = self
            .succeeded
            .take()
            .unwrap_or_else(|| trace.outcome(&self.spec, &self.world));
        self.world = self.initial.clone();
        self.joints.clear();
        self.ended = Some(self.episode);
        Some((self.episode, outcome))
    }

    /// Ends the running episode's trace ([`Self::end_episode`]) and writes its outcome under
    /// `data_dir` (`episode_store::outcome_path`), where `matchingd eval` reads it.
    pub fn finish_episode(&mut self, data_dir: &std::path::Path) {
        let Some((episode_id, outcome)) = self.end_episode() else {
            return;
        };
        tracing::info!(
            episode = episode_id,
            class = outcome.class.name(),
            gripper_changes = outcome.gripper_changes,
            late_path_m = outcome.late_path_m,
            late_net_m = outcome.late_net_m,
            "sim: episode ended"
        );
        if let Err(e) = crate::episode_store::persist_outcome(data_dir, episode_id, &outcome) {
            tracing::error!(
                episode = episode_id,
                "sim: its outcome is not written: {e:#}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::{Pose3, Vec3};
    use matching_planner::controller::Hold;
    use matching_sim::scenario::{Scenario, ScenarioConfig};

    use super::*;

    fn command(deadline_nanos: u64, joints: Vec<f64>) -> Command {
        Command {
            world_from_gripper: Pose3::from_translation(Vec3::new(0.45, 0.05, 0.3)),
            gripper_closed: true,
            joints,
            hold: Hold::Moving,
            deadline_nanos,
            capture_nanos: 0,
        }
    }

    #[test]
    fn a_command_moves_the_gripper_unless_it_is_late_or_its_joints_have_no_pose() {
        let scene = Scenario::new(&ScenarioConfig::default()).unwrap();
        let world = scene.live_world().unwrap();
        let mut sim = SimArm::new(scene.spec.clone(), world.clone(), None);
        assert!(matches!(
            sim.apply(3, &command(10, vec![]), 20),
            Ok(Applied::Late)
        ));
        assert_eq!((sim.late(), sim.episode()), (1, 0));
        assert!(matches!(
            sim.apply(3, &command(30, vec![]), 20),
            Ok(Applied::Moved)
        ));
        assert_eq!(sim.episode(), 3);
        assert!(sim.closed());
        assert!((sim.pose()[0] - 0.45).abs() < 1e-3, "{:?}", sim.pose());

        let arm = crate::config::Config {
            planner: crate::config::PlannerConfig {
                robot: Some("generic6".into()),
                ..Default::default()
            },
            ..Default::default()
        }
        .arm()
        .unwrap();
        let mut joints = SimArm::new(scene.spec.clone(), world, arm);
        assert!(matches!(
            joints.apply(1, &command(30, vec![0.1]), 20),
            Ok(Applied::Unusable(_))
        ));
        assert!(matches!(
            joints.apply(1, &command(30, vec![0.0, -0.5, 0.8, 0.0, 0.6, 0.0]), 20),
            Ok(Applied::Moved)
        ));
        assert_eq!(joints.joints().len(), 6);
    }

    #[test]
    fn an_episode_is_traced_from_its_first_command_to_its_end() {
        let scene = Scenario::new(&ScenarioConfig::default()).unwrap();
        let mut sim = SimArm::new(scene.spec.clone(), scene.live_world().unwrap(), None);
        assert!(sim.end_episode().is_none(), "no episode yet");
        for _ in 0..3 {
            sim.apply(5, &command(30, vec![]), 20).unwrap();
        }
        let (id, outcome) = sim.end_episode().unwrap();
        assert_eq!((id, outcome.steps), (5, 3));
        assert_eq!(outcome.late_hold_share, 0.0);
        assert!(outcome.expert_gripper_changes > 0);
        // The world is as it was before the episode, and the episode's late commands leave it so.
        let start = scene.live_world().unwrap();
        assert_eq!(
            sim.world().gripper.world_from_gripper,
            start.gripper.world_from_gripper
        );
        assert_eq!(sim.closed(), start.gripper.closed);
        assert!(matches!(
            sim.apply(5, &command(30, vec![]), 20),
            Ok(Applied::Ended)
        ));
        assert_eq!(
            sim.world().gripper.world_from_gripper,
            start.gripper.world_from_gripper
        );
        assert!(sim.end_episode().is_none(), "ended once");
        // A command of another episode starts a trace of its own.
        sim.apply(6, &command(30, vec![]), 20).unwrap();
        assert_eq!(sim.end_episode().map(|(id, o)| (id, o.steps)), Some((6, 1)));
    }
}
