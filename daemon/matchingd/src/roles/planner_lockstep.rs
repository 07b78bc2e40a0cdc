//! The planner role's loop on the simulator's lockstep clock (`sim.clock = "lockstep"`, see
//! [`super::planner`]).

use std::time::Duration;

use iceoryx2::prelude::WaitSet;
use matching_client::{services::Svc, wait::Wait};

use crate::{
    planner_stage::LockstepPlanner,
    roles::{
        event_loop, heartbeat_timer,
        planner::{Inboxes, Planner},
    },
};

/// How long a lockstep tick waits for the policy's answer before its command goes out anyway.
const LOCKSTEP_CHUNK_WAIT: Duration = Duration::from_secs(2);

/// The loop: a tick on each robot state, its command held until the policy answered the tick's
/// chunk request (or [`LOCKSTEP_CHUNK_WAIT`] passed), until SIGTERM.
pub(super) fn run(
    planner: &mut Planner,
    inboxes: &Inboxes,
    waitset: &WaitSet<Svc>,
    wait: Wait,
) -> anyhow::Result<()> {
    let heart_guard = heartbeat_timer(waitset)?;
    // Both attached only to wake the loop: every wake-up drains them (below).
    let _state_guard = inboxes.states.attach(waitset)?;
    let _chunk_guard = inboxes.chunks.attach(waitset)?;
    let mut lockstep = LockstepPlanner::default();
    event_loop(waitset, wait, |id| {
        planner.take_episodes(inboxes)?;
        inboxes.chunks.drain(|s| {
            let c = s.payload();
            let decoded = planner.decode(c, 0);
            let command = lockstep.answer(&mut planner.stage, c.request_sequence, decoded.as_ref());
            planner.publish(None, command)
        })?;
        if !lockstep.waiting()
            && let Some(now) = planner.take_states(inboxes)?
            && let Some((request, command)) = lockstep.tick(&mut planner.stage, now)
        {
            planner.publish(request, command)?;
        }
        if id.has_event_from(&heart_guard) {
            if let Some((request, command)) = lockstep.give_up(LOCKSTEP_CHUNK_WAIT) {
                tracing::warn!(
                    request,
                    "planner: no answer from the policy; the command goes out without it"
                );
                planner.publish(None, Some(command))?;
            }
            planner.beat()?;
        }
        Ok(())
    })
}
