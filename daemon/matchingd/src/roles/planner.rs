//! The planner role: requests chunks on the overlap schedule, streams setpoints at the controller
//! rate with a deadline on every arm command, and holds the last pose whenever no chunk is there.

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
    MessageHeader, RobotState, SCHEMA_VERSION, episode, role, services as names,
};
use matching_planner::{
    ChunkStream, Limits, Setpoint, joint_limits::JointLimiter, robot::isometry_of,
};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::event_loop,
};

/// Runs the planner role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let schedule = config.schedule();
    let limits = Limits {
        max_speed_m_s: config.planner.max_speed_m_s,
        max_rotation_rad_s: config.planner.max_rotation_rad_s,
    };
    let period = Duration::from_secs_f64(1.0 / config.planner.controller_hz);
    let deadline_nanos = config.planner.command_deadline_ms * 1_000_000;
    let chunk_timeout_nanos = config.planner.chunk_timeout_ms * 1_000_000;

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
    let mut robot: Option<RobotState> = None;
    let mut stream: Option<ChunkStream> = None;
    let mut pending: Option<ActionChunk> = None;
    // Capture time of the scene frame behind the chunk being executed (0 before the first).
    let mut chunk_capture_nanos = 0u64;
    let mut outstanding: Option<(u64, u64)> = None; // (request sequence, sent at)
    let mut sequence = 0u64;
    let mut holding = true;
    // Joint targets by IK when an arm is configured: the previous solution seeds the next one;
    // a pose IK cannot reach is not sent: the joints hold the last reachable target instead.
    let arm = config.arm()?;
    let mut joints: Option<Vec<f64>> = None;
    let mut limiter: Option<JointLimiter> = None;
    let mut ik_failures = 0u64;
    event_loop(&waitset, |id| {
        if id.has_event_from(&tick_guard) {
            while let Some(s) = episodes
                .receive()
                .map_err(|e| ipc("receiving the episode state")(&e))?
            {
                let e = *s.payload();
                episode_id = if e.command == episode::START {
                    e.episode_id
                } else {
                    0
                };
                stream = None;
                pending = None;
                chunk_capture_nanos = 0;
                outstanding = None;
                tracing::info!(episode = episode_id, "planner: episode changed");
            }
            while let Some(s) = states
                .receive()
                .map_err(|e| ipc("receiving robot state")(&e))?
            {
                if s.payload().header.schema_version == SCHEMA_VERSION {
                    robot = Some(*s.payload());
                }
            }
            while let Some(s) = chunks.receive().map_err(|e| ipc("receiving a chunk")(&e))? {
                let c = *s.payload();
                if c.episode_id == episode_id
                    && outstanding.is_some_and(|(seq, _)| seq == c.request_sequence)
                {
                    pending = Some(c);
                    outstanding = None;
                }
            }
            let now = monotonic_nanos();
            if episode_id == 0 {
                return Ok(());
            }
            let Some(state) = robot else { return Ok(()) };
            let stream = stream.get_or_insert_with(|| {
                ChunkStream::new(
                    Setpoint {
                        world_from_gripper: pose_from_array(&state.world_from_gripper),
                        gripper_closed: state.gripper_closed != 0,
                    },
                    limits,
                    config.planner.controller_hz as f32,
                )
            });
            if stream.remaining_waypoints() == 0
                && let Some(chunk) = pending.take()
            {
                let actions: Vec<_> = chunk.actions[..(chunk.count as usize).min(CHUNK_ACTIONS)]
                    .iter()
                    .map(|a| (pose_from_array(&a.current_from_action), a.gripper > 0.0))
                    .collect();
                chunk_capture_nanos = chunk.header.capture_stamp_nanos;
                stream.load_chunk(
                    pose_from_array(&chunk.world_from_current),
                    &actions,
                    schedule,
                );
            }
            let stale =
                outstanding.is_some_and(|(_, at)| now.saturating_sub(at) > chunk_timeout_nanos);
            if stream.remaining_waypoints() <= 1
                && pending.is_none()
                && (outstanding.is_none() || stale)
            {
                if stale {
                    tracing::warn!("planner: chunk request unanswered, asking again");
                }
                let here = stream.setpoint().world_from_gripper;
                let seed = stream.seed_in(here);
                sequence += 1;
                let mut request = ChunkRequest {
                    header: MessageHeader::new(sequence, now),
                    episode_id,
                    world_from_current: pose_to_array(&here),
                    seed_count: seed.len().min(CHUNK_ACTIONS) as u32,
                    ..ChunkRequest::default()
                };
                for (slot, (p, g)) in request.seed.iter_mut().zip(&seed) {
                    *slot = WireAction {
                        current_from_action: pose_to_array(p),
                        gripper: if *g { 1.0 } else { -1.0 },
                    };
                }
                requests.send(request)?;
                outstanding = Some((sequence, now));
            }
            holding = stream.remaining_waypoints() == 0;
            let setpoint = stream.step();
            sequence += 1;
            let behind = if chunk_capture_nanos > 0 {
                chunk_capture_nanos
            } else {
                now
            };
            let mut command = ArmCommand {
                header: MessageHeader::new(sequence, behind),
                episode_id,
                world_from_gripper: pose_to_array(&setpoint.world_from_gripper),
                gripper_close: u32::from(setpoint.gripper_closed),
                hold: u32::from(holding),
                deadline_nanos: now + deadline_nanos,
                ..ArmCommand::default()
            };
            if let Some(arm) = &arm {
                let seed = joints.clone().or_else(|| {
                    robot
                        .filter(|r| r.joint_count as usize == arm.joints.len())
                        .map(|r| {
                            r.joints[..arm.joints.len()]
                                .iter()
                                .map(|v| f64::from(*v))
                                .collect()
                        })
                });
                let solved = match &seed {
                    Some(seed) => arm.inverse_pose(&setpoint.world_from_gripper, seed),
                    None => arm.inverse_anywhere(&isometry_of(&setpoint.world_from_gripper), 64),
                };
                let seed = seed.unwrap_or_else(|| arm.rest());
                let target = match solved {
                    Ok(q) => {
                        joints = Some(q.clone());
                        q
                    }
                    Err(e) => {
                        ik_failures += 1;
                        if ik_failures.is_power_of_two() {
                            tracing::warn!(
                                failures = ik_failures,
                                target = ?setpoint.world_from_gripper,
                                "planner: holding the last reachable pose: {e}"
                            );
                        }
                        command.hold = 1;
                        seed
                    }
                };
                // Joint velocity, acceleration and position limits on the joint targets (the
                // pose stays the planner's setpoint, which the limited joints follow one step
                // behind).
                let limiter = limiter.get_or_insert_with(|| {
                    JointLimiter::new(arm, config.planner.max_joint_acceleration, &target)
                });
                let q = limiter.step(&target, period.as_secs_f64());
                command.joint_count = q.len() as u32;
                for (slot, v) in command.joint_targets.iter_mut().zip(q) {
                    *slot = *v as f32;
                }
            }
            commands.send(command)?;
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
