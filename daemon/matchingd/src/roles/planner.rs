//! The planner role: episode states, robot states and chunks through their codecs to the
//! [`PlannerStage`] (the controller of the running episode); every controller period it publishes
//! the stage's arm command, with its deadline and hold reason, and a chunk request when the
//! controller asks for one.

use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, ChunkRequest, EpisodeControl, Heartbeat, RobotState, role,
    services as names,
};
use matching_planner::controller::Controller;

use crate::{
    codec::{chunk, episode, robot_state},
    config::{Config, Role, SimClock},
    episode_store,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    planner_stage::{LockstepPlanner, PlannerStage, UpstreamWatch},
    roles::{MessageInbox, event_loop},
};

/// How long a lockstep tick waits for the policy's answer before its command goes out anyway.
const LOCKSTEP_CHUNK_WAIT: Duration = Duration::from_secs(2);

/// Runs the planner role until SIGTERM.
///
/// Real time: every controller period of the monotonic clock it takes the newest robot state
/// and the policy's answers and publishes one command. Lockstep (`sim.clock`): it ticks on each
/// robot state, at the state's (simulated) stamp, and a tick that sends a chunk request holds
/// its command until the policy has answered, so the chunk arrives at the same simulated time
/// whatever the machine's load.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let period = Duration::from_secs_f64(1.0 / config.planner.controller_hz);
    // Stamps are checked against this process's clock, except in lockstep, where the
    // simulator's stamps are the time.
    let clock_check = config.sim.clock == SimClock::Realtime;
    let mut planner = PlannerStage::new(
        Controller::new(config.controller_settings(), config.arm()?),
        // Restarted mid-episode: the running one.
        episode_store::load(&config.data_dir).map_or(0, |e| e.episode_id),
    );

    let services = Services::new(&config.instance, "matchingd-planner")?;
    let episodes = MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?;
    let chunks = MessageInbox::<ActionChunk>::open(&services, names::ACTION_CHUNK, 16)?;
    let states = MessageInbox::<RobotState>::open(&services, names::ROBOT_STATE, 4)?;
    let requests = services.sender::<ChunkRequest>(names::CHUNK_REQUEST, 8)?;
    let commands = services.sender::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let beats = MessageInbox::<Heartbeat>::open(&services, names::HEARTBEAT, 64)?;
    let mut heart = Heart::new(&services, role::PLANNER)?;
    let mut watch = UpstreamWatch::of_roles(&config.supervisor.roles, Instant::now());

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    // Receiving: each message through its codec to the stage, a rejected one counted. Episode
    // states first, with the upstream roles' heartbeats.
    let mut take_episodes = |planner: &mut PlannerStage, heart: &mut Heart| {
        beats.drain(|s| {
            watch.heartbeat(s.payload(), Instant::now());
            Ok(())
        })?;
        planner.set_upstream_down(watch.down(Instant::now()));
        planner.set_input_lost(watch.input_lost());
        episodes.drain(|s| {
            match episode::decode(s.payload(), None) {
                Ok(command) => planner.episode_command(&command),
                Err(rejection) => heart.reject(names::EPISODE_STATE, &rejection),
            }
            Ok(())
        })
    };
    // The newest state's stamp.
    let take_states = |planner: &mut PlannerStage, heart: &mut Heart| {
        let mut newest = None;
        let now = clock_check.then(monotonic_nanos);
        states.drain(|s| {
            match robot_state::decode(s.payload(), now) {
                Ok(state) => {
                    newest = newest.max(Some(state.stamp_nanos));
                    planner.observe(&state);
                }
                Err(rejection) => heart.reject(names::ROBOT_STATE, &rejection),
            }
            Ok(())
        })?;
        anyhow::Ok(newest)
    };
    let decode = |heart: &mut Heart, c: &ActionChunk, now: u64| {
        let _span = tracing::debug_span!(
            "chunk",
            request = c.request_sequence,
            capture_ns = c.header.capture_stamp_nanos
        )
        .entered();
        chunk::decode(c, clock_check.then_some(now))
            .map_err(|rejection| heart.reject(names::ACTION_CHUNK, &rejection))
            .ok()
    };
    let beat = |planner: &PlannerStage, heart: &mut Heart| {
        heart.set(planner.episode(), u32::from(planner.holding()), 0);
        heart.beat()
    };

    match config.sim.clock {
        SimClock::Realtime => {
            let tick_guard = waitset
                .attach_interval(period)
                .map_err(|e| ipc("controller timer")(&e))?;
            event_loop(&waitset, config.scheduling.of(Role::Planner).wait(), |id| {
                if id.has_event_from(&tick_guard) {
                    take_episodes(&mut planner, &mut heart)?;
                    take_states(&mut planner, &mut heart)?;
                    let now = monotonic_nanos();
                    chunks.drain(|s| {
                        if let Some(c) = decode(&mut heart, s.payload(), now) {
                            planner.offer(&c, now);
                        }
                        Ok(())
                    })?;
                    if let Some((request, command)) = planner.tick(now) {
                        if let Some(r) = request {
                            heart.sent(requests.send(r))?;
                        }
                        heart.sent(commands.send(command))?;
                        heart.processed();
                    }
                }
                if id.has_event_from(&heart_guard) {
                    beat(&planner, &mut heart)?;
                }
                Ok(())
            })
        }
        SimClock::Lockstep => {
            // Both attached only to wake the loop: every wake-up drains them (below).
            let _state_guard = states.attach(&waitset)?;
            let _chunk_guard = chunks.attach(&waitset)?;
            let mut lockstep = LockstepPlanner::default();
            event_loop(&waitset, config.scheduling.of(Role::Planner).wait(), |id| {
                take_episodes(&mut planner, &mut heart)?;
                chunks.drain(|s| {
                    let c = s.payload();
                    let decoded = decode(&mut heart, c, 0);
                    if let Some(command) =
                        lockstep.answer(&mut planner, c.request_sequence, decoded.as_ref())
                    {
                        heart.sent(commands.send(command))?;
                        heart.processed();
                    }
                    Ok(())
                })?;
                if !lockstep.waiting()
                    && let Some(now) = take_states(&mut planner, &mut heart)?
                    && let Some((request, command)) = lockstep.tick(&mut planner, now)
                {
                    if let Some(r) = request {
                        heart.sent(requests.send(r))?;
                    }
                    if let Some(c) = command {
                        heart.sent(commands.send(c))?;
                        heart.processed();
                    }
                }
                if id.has_event_from(&heart_guard) {
                    if let Some((request, command)) = lockstep.give_up(LOCKSTEP_CHUNK_WAIT) {
                        tracing::warn!(
                            request,
                            "planner: no answer from the policy; the command goes out without it"
                        );
                        heart.sent(commands.send(command))?;
                    }
                    beat(&planner, &mut heart)?;
                }
                Ok(())
            })
        }
    }
    .context("planner role")
}
