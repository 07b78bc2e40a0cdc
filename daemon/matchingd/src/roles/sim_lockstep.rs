//! The sim role on the lockstep clock (`sim.clock = "lockstep"`): the world runs on
//! [`LockstepClock`]'s simulated time, one controller period at a time — a frame when one is
//! due, then the matcher's answer to it, the robot state, the planner's command — so outcomes
//! depend on the seeds alone. The heartbeat's flag says whether the task's predicate has held at
//! some period of the episode, and its `detail` the simulated milliseconds until then (or until
//! now).

use std::time::Instant;

use iceoryx2::prelude::WaitSet;
use matching_client::{monotonic_nanos, services::Svc};
use matching_ipc_schema::{KeypointFrame, KeypointGraphHeader, services as names};

use crate::{
    config::Role,
    lockstep::{LockstepClock, Phase, Publish},
    roles::{
        SliceInbox, event_loop, heartbeat_timer,
        sim::{Inboxes, Sim, apply},
    },
};

/// Publishes the arm's state at the clock's time; the clock learns when it went out (a state
/// not sent is tried again at the next wake-up).
fn publish_state(sim: &mut Sim, clock: &mut LockstepClock) -> anyhow::Result<()> {
    if sim.publish_state(clock.now_nanos())? {
        clock.state_published();
    }
    Ok(())
}

/// The loop on the lockstep clock, until SIGTERM.
pub(super) fn run(sim: &mut Sim, inboxes: &Inboxes, waitset: &WaitSet<Svc>) -> anyhow::Result<()> {
    let config = sim.config;
    let graphs = SliceInbox::<KeypointFrame, KeypointGraphHeader>::open(
        &inboxes.services,
        names::KEYPOINT_GRAPH,
        2,
    )?;
    let graph_guard = graphs.attach(waitset)?;
    let command_guard = inboxes.commands.attach(waitset)?;
    let episode_guard = inboxes.episodes.attach(waitset)?;
    let heart_guard = heartbeat_timer(waitset)?;
    let mut clock = LockstepClock::new(
        config.planner.controller_hz,
        config.sim.camera_hz,
        monotonic_nanos(),
    );
    event_loop(waitset, config.scheduling.of(Role::Sim).wait(), |id| {
        if id.has_event_from(&episode_guard) {
            let arm = &mut sim.arm;
            inboxes.episodes.drain_episodes(&mut sim.heart, |command| {
                match command.started() {
                    Some(_) => clock.start_episode(),
                    None => clock.stop(),
                }
                arm.episode_command(command, &config.data_dir);
            })?;
        }
        if id.has_event_from(&graph_guard) {
            graphs.drain(|g| {
                if clock.graph_answered(g.user_header().scene_sequence) {
                    publish_state(sim, &mut clock)?;
                }
                Ok(())
            })?;
        }
        if id.has_event_from(&command_guard) {
            inboxes.commands.drain(|sample| {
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
                    Phase::AwaitGraph { .. } => publish_state(sim, &mut clock)?,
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
                // A frame not sent is tried again at the next wake-up.
                if let Some(sequence) = sim.publish_frame(|| clock.now_nanos())? {
                    clock.frame_published(sequence);
                }
            }
            Some(Publish::State) => publish_state(sim, &mut clock)?,
            None => {}
        }
        Ok(())
    })
}
