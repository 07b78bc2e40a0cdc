//! The sim role: the embedded default robot and cameras. It obeys arm commands (ignoring and
//! counting any past its deadline) — their gripper pose, or with `sim.execute = "joints"` their
//! joint targets through the arm's forward kinematics — publishes robot state (with the joints in
//! joint mode) and scene frames, and reports the task's success predicate in its heartbeat flag.
//! When an episode stops it writes what the episode did (`sim_stage::SimArm::end_episode`) to
//! the data folder and resets the world for the next episode.
//!
//! With `sim.clock = "realtime"` frames go out at `sim.camera-hz` of the monotonic clock and
//! commands are applied as they arrive ([`super::sim_realtime`]). With `"lockstep"` the world
//! runs on simulated time, one controller period at a time, waiting for the pipeline's answers
//! ([`super::sim_lockstep`]). This module sets the role up and holds what both loops share.

use std::time::Duration;

use anyhow::Context;
use matching_client::services::Services;
use matching_ipc_schema::{ArmCommand, EpisodeControl, role, services as names};
use matching_sim::scenario::Scenario;

use crate::{
    codec::arm_command,
    config::{Config, Execute, SimClock},
    episode_store,
    heartbeat::Heart,
    roles::{CameraPublisher, MessageInbox, sim_lockstep, sim_realtime, waitset},
    scene::SceneRenderer,
    sim_stage::{Applied, SimArm},
};

/// The sim role's parts, for the loop of either clock.
pub(super) struct Sim<'c> {
    pub(super) config: &'c Config,
    pub(super) scene: Scenario,
    pub(super) arm: SimArm,
    pub(super) frames: SceneRenderer,
    pub(super) camera: CameraPublisher,
    pub(super) heart: Heart,
}

/// What the sim role receives on, in either loop.
pub(super) struct Inboxes {
    pub(super) commands: MessageInbox<ArmCommand>,
    pub(super) episodes: MessageInbox<EpisodeControl>,
    pub(super) services: Services,
}

impl Sim<'_> {
    /// Renders the world and publishes it as a scene frame stamped `stamp_nanos()`, read once
    /// the render is done (the frame's capture, where frame → graph latency starts): its
    /// sequence number, or `None` when it was not sent (counted in the heart).
    pub(super) fn publish_frame(
        &mut self,
        stamp_nanos: impl FnOnce() -> u64,
    ) -> anyhow::Result<Option<u64>> {
        let snapshot = self.frames.render(self.arm.world());
        let (pose, closed) = (self.arm.pose(), self.arm.closed());
        let sent = self.camera.frame(&snapshot, pose, closed, stamp_nanos());
        Ok(self.heart.sent(sent)?)
    }

    /// Publishes the arm's state stamped `stamp_nanos`: whether it was sent.
    pub(super) fn publish_state(&mut self, stamp_nanos: u64) -> anyhow::Result<bool> {
        let a = &self.arm;
        let sent = self
            .camera
            .state(a.pose(), a.closed(), a.joints(), stamp_nanos);
        Ok(self.heart.sent(sent)?.is_some())
    }
}

/// Decodes `wire` (its stamp checked against `now_nanos` when `check_clock`) and applies it
/// at `now_nanos`: false when the codec refuses it or the arm ignores it (each counted in
/// `heart`).
pub(super) fn apply(
    sim: &mut SimArm,
    wire: &ArmCommand,
    now_nanos: u64,
    check_clock: bool,
    heart: &mut Heart,
) -> anyhow::Result<bool> {
    let decoded = arm_command::decode(wire, check_clock.then_some(now_nanos));
    let Some((episode_id, command)) = heart.accept(names::ARM_COMMAND, decoded) else {
        return Ok(false);
    };
    let applied = sim.apply(episode_id, &command, now_nanos)?;
    match applied.drop_reason() {
        None => heart.processed(),
        Some(reason) => heart.dropped(reason),
    }
    Ok(matches!(applied, Applied::Moved))
}

/// A simulator restarted during an episode has reset its world: the episode cannot go on, so it
/// is stopped through the matcher (as a client would stop it), which clears it for every role;
/// the planner holds and the client sees the episode end (the matcher's and planner's heartbeats
/// leave it) rather than a task that never moves again.
fn end_interrupted_episode(config: &Config) {
    let Some(active) = episode_store::load(&config.data_dir) else {
        return;
    };
    tracing::error!(
        episode = active.episode_id,
        "sim: restarted during episode {}: its world was reset, so the episode is stopped",
        active.episode_id
    );
    let stopped = matching_client::Client::connect(&config.instance).and_then(|client| {
        client
            .with_timeout(Duration::from_secs(5))
            .stop_episode(active.episode_id)
    });
    if let Err(e) = stopped {
        tracing::error!(
            episode = active.episode_id,
            "sim: could not stop the interrupted episode: {e}"
        );
    }
}

/// Runs the sim role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let scene = Scenario::new(&config.sim.scenario)?;
    let arm = match config.sim.execute {
        Execute::Joints => config.arm()?,
        Execute::Pose => None,
    };
    let arm = SimArm::new(scene.spec.clone(), scene.live_world()?, arm);
    tracing::info!(family = %scene.spec.family, objects = scene.spec.objects.len(), clock = ?config.sim.clock, "sim: task set ready");
    end_interrupted_episode(config);

    let services = Services::new(&config.instance, "matchingd-sim")?;
    let mut sim = Sim {
        config,
        frames: SceneRenderer::new(&config.sim.scenario)?,
        scene,
        arm,
        camera: CameraPublisher::new(&services)?,
        heart: Heart::new(&services, role::SIM)?,
    };
    let inboxes = Inboxes {
        commands: MessageInbox::<ArmCommand>::open(&services, names::ARM_COMMAND, 64)?,
        episodes: MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?,
        services,
    };
    let waitset = waitset()?;
    let result = match config.sim.clock {
        SimClock::Realtime => sim_realtime::run(&mut sim, &inboxes, &waitset),
        SimClock::Lockstep => sim_lockstep::run(&mut sim, &inboxes, &waitset),
    };
    // An episode still running when the daemon stops: what it did so far.
    sim.arm.finish_episode(&config.data_dir);
    tracing::info!(late = sim.arm.late(), "sim: stopping");
    result.context("sim role")
}
