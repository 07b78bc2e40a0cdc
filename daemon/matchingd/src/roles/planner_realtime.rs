//! The planner role's loop on the monotonic clock (`sim.clock = "realtime"`, see
//! [`super::planner`]).

use std::time::Duration;

use iceoryx2::prelude::WaitSet;
use matching_client::{monotonic_nanos, services::Svc};

use crate::{
    config::{Config, Role},
    roles::{
        event_loop, heartbeat_timer,
        planner::{Inboxes, Planner},
        timer,
    },
};

/// The loop: every controller period the newest robot state and the policy's chunks to the
/// stage, then its command (and chunk request) published, until SIGTERM.
pub(super) fn run(
    planner: &mut Planner,
    inboxes: &Inboxes,
    waitset: &WaitSet<Svc>,
    config: &Config,
) -> anyhow::Result<()> {
    let heart_guard = heartbeat_timer(waitset)?;
    let period = Duration::from_secs_f64(1.0 / config.planner.controller_hz);
    let tick_guard = timer(waitset, period, "controller timer")?;
    event_loop(waitset, config.scheduling.of(Role::Planner).wait(), |id| {
        if id.has_event_from(&tick_guard) {
            planner.take_episodes(inboxes)?;
            planner.take_states(inboxes)?;
            let now = monotonic_nanos();
            inboxes.chunks.drain(|s| {
                if let Some(c) = planner.decode(s.payload(), now) {
                    planner.stage.offer(&c, now);
                }
                Ok(())
            })?;
            if let Some((request, command)) = planner.stage.tick(now) {
                planner.publish(request, Some(command))?;
            }
        }
        if id.has_event_from(&heart_guard) {
            planner.beat()?;
        }
        Ok(())
    })
}
