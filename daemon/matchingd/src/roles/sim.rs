//! The sim role: the embedded default robot and cameras. It obeys arm commands (ignoring and
//! counting any past its deadline) — their gripper pose, or with `sim.execute = "joints"` their
//! joint targets through the arm's forward kinematics — publishes robot state (with the joints in
//! joint mode) and scene frames, and reports the task's success predicate in its heartbeat flag.
//! When an episode stops it writes what the episode did (`sim_stage::SimArm::end_episode`) to
//! the data folder.
//!
//! With `sim.clock = "realtime"` frames go out at `sim.camera-hz` of the monotonic clock and
//! commands are applied as they arrive. With `"lockstep"` the world runs on
//! [`LockstepClock`]'s simulated time, one controller period at a time, waiting for the
//! pipeline's answers; the heartbeat's flag then says whether the predicate has held at some
//! period of the episode, and its `detail` the simulated milliseconds until then (or until now).

use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::{
    ArmCommand, EpisodeControl, KeypointFrame, KeypointGraphHeader, drop_reason, role,
    services as names,
};
use matching_sim::{rng::SimRng, world::World};

use crate::{
    codec::{arm_command, episode},
    config::{Config, Execute, Role, SimClock},
    episode_store,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    lockstep::{LockstepClock, Phase, Publish},
    roles::{CameraPublisher, MessageInbox, SliceInbox, event_loop},
    scene::Snapshot,
    sim_stage::{Applied, SimArm},
};

/// Decodes `wire` (its stamp checked against `now_nanos` when `check_clock`) and applies it
/// at `now_nanos`: false when the codec refuses it or the arm ignores it (each counted in
/// `heart`).
fn apply(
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

/// Publishes the robot state at the lockstep clock's time and waits for the planner (a state
/// not sent is tried again at the next wake-up).
fn publish_state(
    camera: &mut CameraPublisher,
    sim: &SimArm,
    clock: &mut LockstepClock,
    heart: &mut Heart,
) -> anyhow::Result<()> {
    let closed = sim.closed();
    let state = camera.state(sim.pose(), closed, sim.joints(), clock.now_nanos());
    if heart.sent(state)?.is_some() {
        clock.state_published();
    }
    Ok(())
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

/// Ends the running episode's trace and writes its outcome to the data folder
/// (`episode_store::outcome_path`), where `matchingd eval` reads it.
fn end_episode(sim: &mut SimArm, config: &Config) {
    let Some((episode_id, outcome)) = sim.end_episode() else {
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
    if let Err(e) = episode_store::persist_outcome(&config.data_dir, episode_id, &outcome) {
        tracing::error!(
            episode = episode_id,
            "sim: its outcome is not written: {e:#}"
        );
    }
}

/// Runs the sim role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario)?;
    let renderer = matching_sim::scenario::renderer(&config.sim.scenario)?;
    let arm = match config.sim.execute {
        Execute::Joints => config.arm()?,
        Execute::Pose => None,
    };
    let mut sim = SimArm::new(scene.spec.clone(), scene.live_world()?, arm);
    tracing::info!(family = %scene.spec.family, objects = scene.spec.objects.len(), clock = ?config.sim.clock, "sim: task set ready");
    end_interrupted_episode(config);

    let services = Services::new(&config.instance, "matchingd-sim")?;
    let mut camera = CameraPublisher::new(&services)?;
    let commands = MessageInbox::<ArmCommand>::open(&services, names::ARM_COMMAND, 64)?;
    let mut heart = Heart::new(&services, role::SIM)?;
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let episodes = MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?;
    let command_guard = commands.attach(&waitset)?;
    let episode_guard = episodes.attach(&waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;
    let mut rng = SimRng::new(config.sim.scenario.layout_seed ^ 0x51);
    let labels = config.sim.scenario.labels;
    let mut render = |world: &World| Snapshot::render(world, &renderer, &mut rng).labelled(labels);

    let result = match config.sim.clock {
        SimClock::Realtime => {
            let camera_guard = waitset
                .attach_interval(Duration::from_secs_f64(1.0 / config.sim.camera_hz))
                .map_err(|e| ipc("camera timer")(&e))?;
            event_loop(&waitset, config.scheduling.of(Role::Sim).wait(), |id| {
                if id.has_event_from(&episode_guard) {
                    episodes.drain(|s| {
                        match episode::decode(s.payload(), None) {
                            // Its first command starts the trace (`SimArm::apply`).
                            Ok(command) if command.started().is_some() => {}
                            Ok(_) => end_episode(&mut sim, config),
                            Err(rejection) => heart.reject(names::EPISODE_STATE, &rejection),
                        }
                        Ok(())
                    })?;
                }
                let mut publish_state = false;
                if id.has_event_from(&command_guard) {
                    commands.drain(|sample| {
                        apply(
                            &mut sim,
                            sample.payload(),
                            monotonic_nanos(),
                            true,
                            &mut heart,
                        )?;
                        Ok(())
                    })?;
                    publish_state = true;
                }
                if id.has_event_from(&camera_guard) {
                    let snapshot = render(sim.world());
                    let closed = sim.closed();
                    heart.sent(camera.frame(&snapshot, sim.pose(), closed, monotonic_nanos()))?;
                    publish_state = true;
                }
                if publish_state {
                    let closed = sim.closed();
                    heart.sent(camera.state(
                        sim.pose(),
                        closed,
                        sim.joints(),
                        monotonic_nanos(),
                    ))?;
                }
                if id.has_event_from(&heart_guard) {
                    heart.set(sim.episode(), u32::from(scene.spec.success(sim.world())), 0);
                    heart.beat()?;
                }
                Ok(())
            })
        }
        SimClock::Lockstep => {
            let graphs = SliceInbox::<KeypointFrame, KeypointGraphHeader>::open(
                &services,
                names::KEYPOINT_GRAPH,
                2,
            )?;
            let graph_guard = graphs.attach(&waitset)?;
            let mut clock = LockstepClock::new(
                config.planner.controller_hz,
                config.sim.camera_hz,
                monotonic_nanos(),
            );
            event_loop(&waitset, config.scheduling.of(Role::Sim).wait(), |id| {
                if id.has_event_from(&episode_guard) {
                    episodes.drain(|s| {
                        match episode::decode(s.payload(), None) {
                            Ok(command) => match command.started() {
                                Some(id) => {
                                    sim.set_episode(id);
                                    clock.start_episode();
                                }
                                None => {
                                    clock.stop();
                                    end_episode(&mut sim, config);
                                }
                            },
                            Err(rejection) => heart.reject(names::EPISODE_STATE, &rejection),
                        }
                        Ok(())
                    })?;
                }
                if id.has_event_from(&graph_guard) {
                    graphs.drain(|g| {
                        if clock.graph_answered(g.user_header().scene_sequence) {
                            publish_state(&mut camera, &sim, &mut clock, &mut heart)?;
                        }
                        Ok(())
                    })?;
                }
                if id.has_event_from(&command_guard) {
                    commands.drain(|sample| {
                        let command = sample.payload();
                        if clock.phase() == Phase::AwaitCommand
                            && command.episode_id == sim.episode()
                        {
                            apply(&mut sim, command, clock.now_nanos(), false, &mut heart)?;
                            clock.period_done(scene.spec.success(sim.world()));
                        }
                        Ok(())
                    })?;
                }
                if id.has_event_from(&heart_guard) {
                    if clock.stalled(Instant::now()) {
                        tracing::warn!(
                            phase = ?clock.phase(),
                            stalls = clock.stalls(),
                            "sim: lockstep answer missing; the period goes on without it"
                        );
                        match clock.phase() {
                            Phase::AwaitGraph { .. } => {
                                publish_state(&mut camera, &sim, &mut clock, &mut heart)?
                            }
                            _ => clock.period_done(scene.spec.success(sim.world())),
                        }
                    }
                    heart.set(
                        sim.episode(),
                        u32::from(clock.succeeded()),
                        clock.episode_ms(),
                    );
                    heart.beat()?;
                }
                match clock.begin_period() {
                    Some(Publish::Frame) => {
                        let snapshot = render(sim.world());
                        let closed = sim.closed();
                        // A frame not sent is tried again at the next wake-up.
                        let frame = camera.frame(&snapshot, sim.pose(), closed, clock.now_nanos());
                        if let Some(sequence) = heart.sent(frame)? {
                            clock.frame_published(sequence);
                        }
                    }
                    Some(Publish::State) => {
                        publish_state(&mut camera, &sim, &mut clock, &mut heart)?
                    }
                    None => {}
                }
                Ok(())
            })
        }
    };
    // An episode still running when the daemon stops: what it did so far.
    end_episode(&mut sim, config);
    tracing::info!(late = sim.late(), "sim: stopping");
    result.context("sim role")
}
