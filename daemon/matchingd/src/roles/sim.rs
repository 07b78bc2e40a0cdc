//! The sim role: the embedded default robot and cameras. It obeys arm commands (ignoring and
//! counting any past its deadline) — their gripper pose, or with `sim.execute = "joints"` their
//! joint targets through the arm's forward kinematics — publishes robot state (with the joints in
//! joint mode) and scene frames, and reports the task's success predicate in its heartbeat flag.
//! When an episode stops it writes what the episode did (`sim_stage::SimArm::end_episode`) to
//! the data folder.
//!
//! With `sim.clock = "realtime"` frames go out at `sim.camera-hz` of the monotonic clock and
//! commands are applied as they arrive (this module). With `"lockstep"` the world runs on
//! simulated time, one controller period at a time, waiting for the pipeline's answers
//! ([`super::sim_lockstep`]).

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::{WaitSet, WaitSetBuilder};
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::{ArmCommand, EpisodeControl, drop_reason, role, services as names};
use matching_sim::{render::Renderer, rng::SimRng, scenario::Scenario, world::World};

use crate::{
    codec::{arm_command, episode},
    config::{Config, Execute, Role, SimClock},
    episode_store,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{CameraPublisher, MessageInbox, event_loop, sim_lockstep},
    scene::Snapshot,
    sim_stage::{Applied, SimArm},
};

/// The sim role's parts, for the loop of either clock.
pub(super) struct Sim<'c> {
    pub(super) config: &'c Config,
    pub(super) scene: Scenario,
    pub(super) arm: SimArm,
    pub(super) frames: Frames,
    pub(super) camera: CameraPublisher,
    pub(super) commands: MessageInbox<ArmCommand>,
    pub(super) episodes: MessageInbox<EpisodeControl>,
    pub(super) heart: Heart,
    pub(super) services: Services,
}

/// The renderer of the role's scene frames.
pub(super) struct Frames {
    renderer: Renderer,
    rng: SimRng,
    labels: bool,
}

impl Frames {
    /// The cameras' view of `world`.
    pub(super) fn render(&mut self, world: &World) -> Snapshot<'_> {
        Snapshot::render(world, &self.renderer, &mut self.rng).labelled(self.labels)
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
    let (episode_id, command) = match arm_command::decode(wire, check_clock.then_some(now_nanos)) {
        Ok(decoded) => decoded,
        Err(rejection) => {
            heart.reject(names::ARM_COMMAND, &rejection);
            return Ok(false);
        }
    };
    match sim.apply(episode_id, &command, now_nanos)? {
        Applied::Moved => {
            heart.processed();
            return Ok(true);
        }
        Applied::Late => {
            heart.dropped(drop_reason::LATE);
            tracing::warn!(
                late = sim.late(),
                "sim: arm command past its deadline ignored"
            );
        }
        Applied::Unusable(e) => {
            heart.dropped(drop_reason::REFUSED);
            tracing::warn!("sim: a command without usable joint targets ignored: {e}");
        }
    }
    Ok(false)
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
        frames: Frames {
            renderer: matching_sim::scenario::renderer(&config.sim.scenario)?,
            rng: SimRng::new(config.sim.scenario.layout_seed ^ 0x51),
            labels: config.sim.scenario.labels,
        },
        scene,
        arm,
        camera: CameraPublisher::new(&services)?,
        commands: MessageInbox::<ArmCommand>::open(&services, names::ARM_COMMAND, 64)?,
        episodes: MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?,
        heart: Heart::new(&services, role::SIM)?,
        services,
    };
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let result = match config.sim.clock {
        SimClock::Realtime => run_realtime(&mut sim, &waitset),
        SimClock::Lockstep => sim_lockstep::run(&mut sim, &waitset),
    };
    // An episode still running when the daemon stops: what it did so far.
    sim.arm.finish_episode(&config.data_dir);
    tracing::info!(late = sim.arm.late(), "sim: stopping");
    result.context("sim role")
}

/// The loop on the monotonic clock: frames at `sim.camera-hz`, commands applied as they come,
/// a robot state after each.
fn run_realtime(sim: &mut Sim, waitset: &WaitSet<Svc>) -> anyhow::Result<()> {
    let config = sim.config;
    let command_guard = sim.commands.attach(waitset)?;
    let episode_guard = sim.episodes.attach(waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;
    let camera_guard = waitset
        .attach_interval(Duration::from_secs_f64(1.0 / config.sim.camera_hz))
        .map_err(|e| ipc("camera timer")(&e))?;
    event_loop(waitset, config.scheduling.of(Role::Sim).wait(), |id| {
        if id.has_event_from(&episode_guard) {
            sim.episodes.drain(|s| {
                match episode::decode(s.payload(), None) {
                    // Its first command starts the trace (`SimArm::apply`).
                    Ok(command) if command.started().is_some() => {}
                    Ok(_) => sim.arm.finish_episode(&config.data_dir),
                    Err(rejection) => sim.heart.reject(names::EPISODE_STATE, &rejection),
                }
                Ok(())
            })?;
        }
        let mut publish_state = false;
        if id.has_event_from(&command_guard) {
            sim.commands.drain(|sample| {
                apply(
                    &mut sim.arm,
                    sample.payload(),
                    monotonic_nanos(),
                    true,
                    &mut sim.heart,
                )?;
                Ok(())
            })?;
            publish_state = true;
        }
        if id.has_event_from(&camera_guard) {
            let snapshot = sim.frames.render(sim.arm.world());
            sim.heart.sent(sim.camera.frame(
                &snapshot,
                sim.arm.pose(),
                sim.arm.closed(),
                monotonic_nanos(),
            ))?;
            publish_state = true;
        }
        if publish_state {
            let state = sim.camera.state(
                sim.arm.pose(),
                sim.arm.closed(),
                sim.arm.joints(),
                monotonic_nanos(),
            );
            sim.heart.sent(state)?;
        }
        if id.has_event_from(&heart_guard) {
            sim.heart.set(
                sim.arm.episode(),
                u32::from(sim.scene.spec.success(sim.arm.world())),
                0,
            );
            sim.heart.beat()?;
        }
        Ok(())
    })
}
