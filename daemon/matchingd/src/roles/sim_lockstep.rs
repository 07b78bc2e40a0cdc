//! The sim role on the lockstep clock (`sim.clock = "lockstep"`): the world runs on
//! [`LockstepClock`]'s simulated time, one controller period at a time — a frame when one is
//! due, then the matcher's answer to it, the robot state, the planner's command — so outcomes
//! depend on the seeds alone. The heartbeat's flag says whether the task's predicate has held at
//! some period of the episode, and its `detail` the simulated milliseconds until then (or until
//! now).

use std::time::Instant;

use iceoryx2::prelude::WaitSet;
use matching_client::{
    monotonic_nanos,
    services::{Svc, ipc},
};
use matching_ipc_schema::{KeypointFrame, KeypointGraphHeader, services as names};

use crate::{
    codec::episode,
    config::Role,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    lockstep::{LockstepClock, Phase, Publish},
    roles::{
        CameraPublisher, SliceInbox, event_loop,
        sim::{Sim, apply},
    },
    sim_stage::SimArm,
};

/// Publishes the robot state at the clock's time and waits for the planner (a state not sent
/// is tried again at the next wake-up).
fn publish_state(
    camera: &mut CameraPublisher,
    arm: &SimArm,
    clock: &mut LockstepClock,
    heart: &mut Heart,
) -> anyhow::Result<()> {
    let state = camera.state(arm.pose(), arm.closed(), arm.joints(), clock.now_nanos());
    if heart.sent(state)?.is_some() {
        clock.state_published();
    }
    Ok(())
}

/// The loop on the lockstep clock, until SIGTERM.
pub(super) fn run(sim: &mut Sim, waitset: &WaitSet<Svc>) -> anyhow::Result<()> {
    let config = sim.config;
    let graphs = SliceInbox::<KeypointFrame, KeypointGraphHeader>::open(
        &sim.services,
        names::KEYPOINT_GRAPH,
        2,
    )?;
    let graph_guard = graphs.attach(waitset)?;
    let command_guard = sim.commands.attach(waitset)?;
    let episode_guard = sim.episodes.attach(waitset)?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;
    let mut clock = LockstepClock::new(
        config.planner.controller_hz,
        config.sim.camera_hz,
        monotonic_nanos(),
    );
    event_loop(waitset, config.scheduling.of(Role::Sim).wait(), |id| {
        if id.has_event_from(&episode_guard) {
            sim.episodes.drain(|s| {
                match episode::decode(s.payload(), None) {
                    Ok(command) => match command.started() {
                        Some(id) => {
                            sim.arm.set_episode(id);
                            clock.start_episode();
                        }
                        None => {
                            clock.stop();
                            sim.arm.finish_episode(&config.data_dir);
                        }
                    },
                    Err(rejection) => sim.heart.reject(names::EPISODE_STATE, &rejection),
                }
                Ok(())
            })?;
        }
        if id.has_event_from(&graph_guard) {
            graphs.drain(|g| {
                if clock.graph_answered(g.user_header().scene_sequence) {
                    publish_state(&mut sim.camera, &sim.arm, &mut clock, &mut sim.heart)?;
                }
                Ok(())
            })?;
        }
        if id.has_event_from(&command_guard) {
            sim.commands.drain(|sample| {
                let command = sample.payload();
                if clock.phase() == Phase::AwaitCommand && command.episode_id == sim.arm.episode() {
                    apply(
                        &mut sim.arm,
                        command,
                        clock.now_nanos(),
                        false,
                        &mut sim.heart,
                    )?;
                    clock.period_done(sim.scene.spec.success(sim.arm.world()));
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
                        publish_state(&mut sim.camera, &sim.arm, &mut clock, &mut sim.heart)?
                    }
                    _ => clock.period_done(sim.scene.spec.success(sim.arm.world())),
                }
            }
            sim.heart.set(
                sim.arm.episode(),
                u32::from(clock.succeeded()),
                clock.episode_ms(),
            );
            sim.heart.beat()?;
        }
        match clock.begin_period() {
            Some(Publish::Frame) => {
                let snapshot = sim.frames.render(sim.arm.world());
                // A frame not sent is tried again at the next wake-up.
                let frame = sim.camera.frame(
                    &snapshot,
                    sim.arm.pose(),
                    sim.arm.closed(),
                    clock.now_nanos(),
                );
                if let Some(sequence) = sim.heart.sent(frame)? {
                    clock.frame_published(sequence);
                }
            }
            Some(Publish::State) => {
                publish_state(&mut sim.camera, &sim.arm, &mut clock, &mut sim.heart)?
            }
            None => {}
        }
        Ok(())
    })
}
