//! The planner role: wires [`matching_planner::controller::Controller`] to IPC. Every controller
//! period it takes the newest robot state and the policy's answers, and publishes one arm command
//! with its deadline and hold reason, and a chunk request when the controller asks for one.

use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, ChunkRequest, EpisodeControl, RobotState, role, services as names,
};
use matching_planner::controller::{Controller, Hold};

use crate::{
    codec::{arm_command, chunk, chunk_request, episode, robot_state},
    config::{Config, SimClock},
    episode_store,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{MessageInbox, event_loop},
};

/// Logs what the episode's handovers and holds came to.
fn report(controller: &Controller, episode_id: u64) {
    let h = controller.handovers();
    let c = controller.counters();
    tracing::info!(
        episode = episode_id,
        handovers = h.margins_s.len(),
        late = h.late,
        retried = h.retried,
        margin_min_ms = h.margin_quantile_s(0.0).map(|m| m * 1e3),
        margin_p50_ms = h.margin_quantile_s(0.5).map(|m| m * 1e3),
        ik_failures = c.ik_failures,
        branch_jumps = c.branch_jumps,
        clamped = c.clamped,
        stale_ticks = c.stale,
        "planner: episode summary (margin: plan left when the next chunk arrived)"
    );
}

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

/// The planner's episode and controller, fed from the services.
struct PlannerState {
    controller: Controller,
    /// Whether stamps are checked against this process's clock (not in lockstep, where the
    /// simulator's stamps are the time).
    clock_check: bool,
    episode_id: u64,
    sequence: u64,
    holding: bool,
    ik_failures: u64,
}

impl PlannerState {
    /// Takes the episode states that have arrived (a new episode resets the controller).
    fn take_episodes(
        &mut self,
        episodes: &MessageInbox<EpisodeControl>,
        heart: &mut Heart,
    ) -> anyhow::Result<()> {
        episodes.drain(|s| {
            let command = match episode::decode(s.payload(), None) {
                Ok(command) => command,
                Err(rejection) => {
                    heart.reject(names::EPISODE_STATE, &rejection);
                    return Ok(());
                }
            };
            if self.episode_id != 0 {
                report(&self.controller, self.episode_id);
            }
            self.episode_id = command.started().unwrap_or(0);
            self.controller.reset();
            self.ik_failures = 0;
            tracing::info!(episode = self.episode_id, "planner: episode changed");
            Ok(())
        })
    }

    /// Takes the robot states that have arrived; returns the newest one's stamp.
    fn take_states(
        &mut self,
        states: &MessageInbox<RobotState>,
        heart: &mut Heart,
    ) -> anyhow::Result<Option<u64>> {
        let mut newest = None;
        let now = self.clock_check.then(monotonic_nanos);
        states.drain(|s| {
            match robot_state::decode(s.payload(), now) {
                Ok(state) => {
                    newest = newest.max(Some(state.stamp_nanos));
                    self.controller.observe(&state);
                }
                Err(rejection) => {
                    heart.reject(names::ROBOT_STATE, &rejection);
                }
            }
            Ok(())
        })?;
        Ok(newest)
    }

    /// Offers chunk `c` (received at `now`) to the controller, unless it is another episode's.
    fn offer(&mut self, c: &ActionChunk, now: u64, heart: &mut Heart) {
        if c.episode_id != self.episode_id || self.episode_id == 0 {
            return;
        }
        let _span = tracing::debug_span!(
            "chunk",
            request = c.request_sequence,
            capture_ns = c.header.capture_stamp_nanos
        )
        .entered();
        let c = match chunk::decode(c, self.clock_check.then_some(now)) {
            Ok(c) => c,
            Err(rejection) => {
                heart.reject(names::ACTION_CHUNK, &rejection);
                return;
            }
        };
        let actions: Vec<_> = c
            .actions
            .iter()
            .map(|a| (a.current_from_action, a.gripper_closed))
            .collect();
        // A chunk that answers no outstanding request (late, or for a request sent again) is
        // never executed.
        self.controller.offer_chunk(
            c.request_sequence,
            c.world_from_current,
            &actions,
            c.capture_nanos,
            now,
        );
    }

    /// One controller period at `now`: the chunk request to send (if one is due) and the arm
    /// command; nothing between episodes or before the first robot state.
    fn tick(&mut self, now: u64) -> Option<(Option<ChunkRequest>, ArmCommand)> {
        if self.episode_id == 0 {
            return None;
        }
        let _span =
            tracing::debug_span!("command", sequence = self.sequence + 1, now_ns = now).entered();
        let tick = self.controller.tick(now)?;
        let request = tick
            .request
            .as_ref()
            .map(|r| chunk_request::encode(r, self.episode_id, now));
        let c = &tick.command;
        self.holding = c.hold != Hold::Moving;
        if self.controller.counters().ik_failures > self.ik_failures {
            self.ik_failures = self.controller.counters().ik_failures;
            if self.ik_failures.is_power_of_two() {
                tracing::warn!(
                    failures = self.ik_failures,
                    target = ?c.world_from_gripper,
                    "planner: holding the last reachable pose: {}",
                    self.controller.last_ik_failure().map(ToString::to_string).unwrap_or_default()
                );
            }
        }
        self.sequence += 1;
        Some((
            request,
            arm_command::encode(c, self.episode_id, self.sequence, now),
        ))
    }
}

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
    let mut planner = PlannerState {
        controller: Controller::new(config.controller_settings(), config.arm()?),
        clock_check: config.sim.clock == SimClock::Realtime,
        // Restarted mid-episode: the running one (its first command starts from the arm's
        // measured state, as at any episode's start).
        episode_id: episode_store::load(&config.data_dir).map_or(0, |e| e.episode_id),
        sequence: 0,
        holding: true,
        ik_failures: 0,
    };

    let services = Services::new(&config.instance, "matchingd-planner")?;
    let episodes = MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?;
    let chunks = MessageInbox::<ActionChunk>::open(&services, names::ACTION_CHUNK, 16)?;
    let states = MessageInbox::<RobotState>::open(&services, names::ROBOT_STATE, 4)?;
    let requests = services.sender::<ChunkRequest>(names::CHUNK_REQUEST, 8)?;
    let commands = services.sender::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let mut heart = Heart::new(&services, role::PLANNER)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;
    let beat = |planner: &PlannerState, heart: &mut Heart| {
        heart.set(planner.episode_id, u32::from(planner.holding), 0);
        heart.beat()
    };

    match config.sim.clock {
        SimClock::Realtime => {
            let tick_guard = waitset
                .attach_interval(period)
                .map_err(|e| ipc("controller timer")(&e))?;
            event_loop(&waitset, |id| {
                if id.has_event_from(&tick_guard) {
                    planner.take_episodes(&episodes, &mut heart)?;
                    planner.take_states(&states, &mut heart)?;
                    let now = monotonic_nanos();
                    chunks.drain(|s| {
                        planner.offer(s.payload(), now, &mut heart);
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
            event_loop(&waitset, |id| {
                planner.take_episodes(&episodes, &mut heart)?;
                chunks.drain(|s| {
                    let c = s.payload();
                    match held {
                        Some((asked, at, command, _)) if c.request_sequence == asked => {
                            planner.offer(c, at, &mut heart);
                            heart.sent(commands.send(command))?;
                            heart.processed();
                            held = None;
                        }
                        // Late (the held command went out without it): taken at the last tick.
                        _ => planner.offer(c, last_now, &mut heart),
                    }
                    Ok(())
                })?;
                if held.is_none()
                    && let Some(now) = planner.take_states(&states, &mut heart)?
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
