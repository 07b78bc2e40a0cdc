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
    planner_stage::{PlannerStage, UpstreamWatch},
    roles::{MessageInbox, event_loop},
};

/// Moves this process to the real-time FIFO scheduler at `priority` (0: leaves it alone); a
/// refusal is a warning, not an error (the stream still runs, with the normal scheduler's jitter).
#[allow(unsafe_code)] // sched_setscheduler(2) has no safe wrapper in rustix
fn set_realtime_priority(priority: u8) {
    if priority == 0 {
        return;
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` is a valid sched_param for the whole call; pid 0 is this process.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        tracing::info!(priority, "planner: real-time FIFO scheduling");
    } else {
        tracing::warn!(
            priority,
            "planner: real-time scheduling refused ({}): running with the normal scheduler; grant CAP_SYS_NICE or LimitRTPRIO={priority} in the systemd unit",
            std::io::Error::last_os_error()
        );
    }
}

/// How long an upstream role may be silent before the planner holds saying it is down (10
/// heartbeat periods).
const UPSTREAM_SILENCE: Duration = Duration::from_secs(1);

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
    set_realtime_priority(config.planner.realtime_priority);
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
    let upstream: Vec<(u32, &'static str)> = config
        .supervisor
        .roles
        .iter()
        .filter(|r| r.is_upstream_of_planner())
        .map(|r| (r.code(), r.name()))
        .collect();
    // A camera source outside the daemon (a client sending the capture role's heartbeats) is
    // watched for the cameras it reports lost.
    let external_camera: &[(u32, &'static str)] =
        if config.supervisor.roles.contains(&Role::Capture) {
            &[]
        } else {
            &[(role::CAPTURE, "capture")]
        };
    let mut watch =
        UpstreamWatch::new(&upstream, external_camera, UPSTREAM_SILENCE, Instant::now());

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
            let beat = s.payload();
            // The camera source's flag: its lost cameras.
            let input_lost = beat.role == role::CAPTURE && beat.flag != 0;
            watch.beat(beat.role, input_lost, Instant::now());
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
    let offer = |planner: &mut PlannerStage, heart: &mut Heart, c: &ActionChunk, now: u64| {
        let _span = tracing::debug_span!(
            "chunk",
            request = c.request_sequence,
            capture_ns = c.header.capture_stamp_nanos
        )
        .entered();
        match chunk::decode(c, clock_check.then_some(now)) {
            Ok(c) => planner.offer(&c, now),
            Err(rejection) => heart.reject(names::ACTION_CHUNK, &rejection),
        }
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
                        offer(&mut planner, &mut heart, s.payload(), now);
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
            // The command of a tick that asked for a chunk: (request, tick time, command, since).
            let mut held: Option<(u64, u64, ArmCommand, Instant)> = None;
            let mut last_now = 0u64;
            event_loop(&waitset, config.scheduling.of(Role::Planner).wait(), |id| {
                take_episodes(&mut planner, &mut heart)?;
                chunks.drain(|s| {
                    let c = s.payload();
                    match held {
                        Some((asked, at, command, _)) if c.request_sequence == asked => {
                            offer(&mut planner, &mut heart, c, at);
                            heart.sent(commands.send(command))?;
                            heart.processed();
                            held = None;
                        }
                        // Late (the held command went out without it): taken at the last tick.
                        _ => offer(&mut planner, &mut heart, c, last_now),
                    }
                    Ok(())
                })?;
                if held.is_none()
                    && let Some(now) = take_states(&mut planner, &mut heart)?
                    && let Some((request, command)) = planner.tick(now)
                {
                    last_now = now;
                    match request {
                        Some(r) => {
                            heart.sent(requests.send(r))?;
                            held = Some((r.header.sequence, now, command, Instant::now()));
                        }
                        None => {
                            heart.sent(commands.send(command))?;
                            heart.processed();
                        }
                    }
                }
                if id.has_event_from(&heart_guard) {
                    if let Some((asked, _, command, since)) = held
                        && since.elapsed() > LOCKSTEP_CHUNK_WAIT
                    {
                        tracing::warn!(
                            request = asked,
                            "planner: no answer from the policy; the command goes out without it"
                        );
                        heart.sent(commands.send(command))?;
                        held = None;
                    }
                    beat(&planner, &mut heart)?;
                }
                Ok(())
            })
        }
    }
    .context("planner role")
}
