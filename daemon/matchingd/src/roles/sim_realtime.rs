//! The sim role's loop on the monotonic clock (`sim.clock = "realtime"`, see [`super::sim`]).

use std::time::Duration;

use iceoryx2::prelude::WaitSet;
use matching_client::{monotonic_nanos, services::Svc};

use crate::{
    config::Role,
    roles::{
        event_loop, heartbeat_timer,
        sim::{Inboxes, Sim, apply},
        timer,
    },
};

/// The loop on the monotonic clock: frames at `sim.camera-hz`, commands applied as they come,
/// a robot state after each.
pub(super) fn run(sim: &mut Sim, inboxes: &Inboxes, waitset: &WaitSet<Svc>) -> anyhow::Result<()> {
    let config = sim.config;
    let command_guard = inboxes.commands.attach(waitset)?;
    let episode_guard = inboxes.episodes.attach(waitset)?;
    let heart_guard = heartbeat_timer(waitset)?;
    let camera_guard = timer(
        waitset,
        Duration::from_secs_f64(1.0 / config.sim.camera_hz),
        "camera timer",
    )?;
    event_loop(waitset, config.scheduling.of(Role::Sim).wait(), |id| {
        if id.has_event_from(&episode_guard) {
            let arm = &mut sim.arm;
            inboxes.episodes.drain_episodes(&mut sim.heart, |command| {
                arm.episode_command(command, &config.data_dir)
            })?;
        }
        let mut publish_state = false;
        if id.has_event_from(&command_guard) {
            inboxes.commands.drain(|sample| {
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
            sim.publish_frame(monotonic_nanos)?;
            publish_state = true;
        }
        if publish_state {
            sim.publish_state(monotonic_nanos())?;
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
