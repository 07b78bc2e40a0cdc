//! The planner role: wires [`matching_planner::controller::Controller`] to IPC. Every controller
//! period it takes the newest robot state and the policy's answers, and publishes one arm command
//! with its deadline and hold reason, and a chunk request when the controller asks for one.

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_geometry::pose::{pose_from_array, pose_to_array};
use matching_ipc_schema::{
    Action as WireAction, ActionChunk, ArmCommand, CHUNK_ACTIONS, ChunkRequest, EpisodeControl,
    MessageHeader, RobotState, SCHEMA_VERSION, episode, hold, role, services as names,
};
use matching_planner::controller::{Command, Controller, Hold, Request, RobotObservation};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::event_loop,
};

/// The wire code of a hold reason.
fn hold_code(h: Hold) -> u32 {
    match h {
        Hold::Moving => hold::MOVING,
        Hold::NoChunk => hold::NO_CHUNK,
        Hold::StaleState => hold::STALE_STATE,
        Hold::Unreachable => hold::UNREACHABLE,
    }
}

fn observation(s: &RobotState) -> RobotObservation {
    let n = (s.joint_count as usize).min(s.joints.len());
    RobotObservation {
        world_from_gripper: pose_from_array(&s.world_from_gripper),
        gripper_closed: s.gripper_closed != 0,
        joints: s.joints[..n].iter().map(|v| f64::from(*v)).collect(),
        stamp_nanos: s.header.capture_stamp_nanos,
    }
}

fn request_message(r: &Request, episode_id: u64, now: u64) -> ChunkRequest {
    let mut request = ChunkRequest {
        header: MessageHeader::new(r.sequence, now),
        episode_id,
        world_from_current: pose_to_array(&r.world_from_current),
        seed_count: r.seed.len().min(CHUNK_ACTIONS) as u32,
        ..ChunkRequest::default()
    };
    for (slot, (p, g)) in request.seed.iter_mut().zip(&r.seed) {
        *slot = WireAction {
            current_from_action: pose_to_array(p),
            gripper: if *g { 1.0 } else { -1.0 },
        };
    }
    request
}

fn command_message(c: &Command, episode_id: u64, sequence: u64, now: u64) -> ArmCommand {
    let mut command = ArmCommand {
        // Stamped with the capture time of the scene behind the chunk (latency is measured from it).
        header: MessageHeader::new(
            sequence,
            if c.capture_nanos > 0 {
                c.capture_nanos
            } else {
                now
            },
        ),
        episode_id,
        world_from_gripper: pose_to_array(&c.world_from_gripper),
        gripper_close: u32::from(c.gripper_closed),
        hold: hold_code(c.hold),
        deadline_nanos: c.deadline_nanos,
        joint_count: c.joints.len().min(matching_ipc_schema::MAX_JOINTS) as u32,
        ..ArmCommand::default()
    };
    for (slot, v) in command.joint_targets.iter_mut().zip(&c.joints) {
        *slot = *v as f32;
    }
    command
}

/// Logs what the episode's handovers and holds came to.
fn report(controller: &Controller, episode_id: u64) {
    let h = controller.handovers();
    let mut margins = h.margins_s.clone();
    margins.sort_by(f32::total_cmp);
    let at = |q: f32| {
        margins
            .get(((margins.len() as f32 - 1.0) * q).round() as usize)
            .copied()
    };
    let c = controller.counters();
    tracing::info!(
        episode = episode_id,
        handovers = margins.len(),
        late = h.late,
        retried = h.retried,
        margin_min_ms = at(0.0).map(|m| m * 1e3),
        margin_p50_ms = at(0.5).map(|m| m * 1e3),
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

/// Runs the planner role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    set_realtime_priority(config.planner.realtime_priority);
    let period = Duration::from_secs_f64(1.0 / config.planner.controller_hz);
    let mut controller = Controller::new(config.controller_settings(), config.arm()?);

    let services = Services::new(&config.instance, "matchingd-planner")?;
    let episodes = services.subscriber::<EpisodeControl>(names::EPISODE_STATE, 4)?;
    let chunks = services.subscriber::<ActionChunk>(names::ACTION_CHUNK, 16)?;
    let states = services.subscriber::<RobotState>(names::ROBOT_STATE, 4)?;
    let requests = services.sender::<ChunkRequest>(names::CHUNK_REQUEST, 8)?;
    let commands = services.sender::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let mut heart = Heart::new(&services, role::PLANNER)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let tick_guard = waitset
        .attach_interval(period)
        .map_err(|e| ipc("controller timer")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let mut episode_id = 0u64;
    let mut sequence = 0u64;
    let mut holding = true;
    let mut ik_failures = 0u64;
    event_loop(&waitset, |id| {
        if id.has_event_from(&tick_guard) {
            while let Some(s) = episodes
                .receive()
                .map_err(|e| ipc("receiving the episode state")(&e))?
            {
                let e = *s.payload();
                if episode_id != 0 {
                    report(&controller, episode_id);
                }
                episode_id = if e.command == episode::START {
                    e.episode_id
                } else {
                    0
                };
                controller.reset();
                ik_failures = 0;
                tracing::info!(episode = episode_id, "planner: episode changed");
            }
            while let Some(s) = states
                .receive()
                .map_err(|e| ipc("receiving robot state")(&e))?
            {
                if s.payload().header.schema_version == SCHEMA_VERSION {
                    controller.observe(&observation(s.payload()));
                } else {
                    heart.dropped();
                }
            }
            let now = monotonic_nanos();
            while let Some(s) = chunks.receive().map_err(|e| ipc("receiving a chunk")(&e))? {
                let c = s.payload();
                if c.episode_id != episode_id || episode_id == 0 {
                    continue;
                }
                let actions: Vec<_> = c.actions[..(c.count as usize).min(CHUNK_ACTIONS)]
                    .iter()
                    .map(|a| (pose_from_array(&a.current_from_action), a.gripper > 0.0))
                    .collect();
                // A chunk that answers no outstanding request (late, or for a request sent
                // again) is never executed.
                controller.offer_chunk(
                    c.request_sequence,
                    pose_from_array(&c.world_from_current),
                    &actions,
                    c.header.capture_stamp_nanos,
                    now,
                );
            }
            if episode_id == 0 {
                return Ok(());
            }
            // Before the first robot state there is no pose to command.
            let Some(tick) = controller.tick(now) else {
                return Ok(());
            };
            if let Some(r) = &tick.request {
                requests.send(request_message(r, episode_id, now))?;
            }
            let c = &tick.command;
            holding = c.hold != Hold::Moving;
            if controller.counters().ik_failures > ik_failures {
                ik_failures = controller.counters().ik_failures;
                if ik_failures.is_power_of_two() {
                    tracing::warn!(
                        failures = ik_failures,
                        target = ?c.world_from_gripper,
                        "planner: holding the last reachable pose: {}",
                        controller.last_ik_failure().map(ToString::to_string).unwrap_or_default()
                    );
                }
            }
            sequence += 1;
            commands.send(command_message(c, episode_id, sequence, now))?;
            heart.processed();
        }
        if id.has_event_from(&heart_guard) {
            heart.set(episode_id, u32::from(holding));
            heart.beat()?;
        }
        Ok(())
    })
    .context("planner role")
}
