//! The sim role: the embedded default robot and cameras. It obeys arm commands (ignoring and
//! counting any past its deadline) — their gripper pose, or with `sim.execute = "joints"` their
//! joint targets through the arm's forward kinematics — publishes robot state (with the joints in
//! joint mode) and scene frames at the camera rate, and reports the task's success predicate in
//! its heartbeat flag.

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::WaitSetBuilder;
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_geometry::pose::{pose_from_array, pose_to_array};
use matching_ipc_schema::{ArmCommand, SCHEMA_VERSION, role, services as names};
use matching_sim::{
    rng::SimRng,
    world::{GripperCommand, World},
};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{CameraPublisher, event_loop},
    scene::{Snapshot, sim_renderer, sim_scene},
};

/// Runs the sim role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let scene = sim_scene(&config.sim)?;
    let renderer = sim_renderer(&config.sim)?;
    let mut world = World::new(scene.spec.objects.clone(), scene.live.clone())?;
    tracing::info!(family = %scene.spec.family, objects = scene.spec.objects.len(), "sim: task set ready");

    let services = Services::new(&config.instance, "matchingd-sim")?;
    let mut camera = CameraPublisher::new(&services)?;
    let commands = services.subscriber::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let (_, command_listener) = services.event(names::ARM_COMMAND)?;
    let mut heart = Heart::new(&services, role::SIM)?;

    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let command_guard = waitset
        .attach_notification(&command_listener)
        .map_err(|e| ipc("attaching commands")(&e))?;
    let camera_guard = waitset
        .attach_interval(Duration::from_secs_f64(1.0 / config.sim.camera_hz))
        .map_err(|e| ipc("camera timer")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;
    let mut rng = SimRng::new(config.sim.layout_seed ^ 0x51);
    let mut late = 0u64;
    let mut episode = 0u64;
    // Joint mode: the arm executes the joint targets; its pose is their forward kinematics.
    let arm = if config.sim.execute == "joints" {
        config.arm()?
    } else {
        None
    };
    let mut joints: Vec<f32> = Vec::new();

    let result = event_loop(&waitset, |id| {
        let mut publish_state = false;
        if id.has_event_from(&command_guard) {
            command_listener
                .try_wait(|_| {})
                .map_err(|e| ipc("draining command events")(&e))?;
            while let Some(sample) = commands
                .receive()
                .map_err(|e| ipc("receiving commands")(&e))?
            {
                let command = *sample.payload();
                if command.header.schema_version != SCHEMA_VERSION {
                    heart.dropped();
                    continue;
                }
                if monotonic_nanos() > command.deadline_nanos {
                    late += 1;
                    heart.dropped();
                    tracing::warn!(late, "sim: arm command past its deadline ignored");
                    continue;
                }
                let world_from_gripper = match &arm {
                    None => pose_from_array(&command.world_from_gripper),
                    Some(arm) => {
                        let n = command.joint_count as usize;
                        let q: Vec<f64> = command.joint_targets
                            [..n.min(command.joint_targets.len())]
                            .iter()
                            .map(|v| f64::from(*v))
                            .collect();
                        match arm.forward_pose(&q) {
                            Ok(pose) => {
                                joints = command.joint_targets[..q.len()].to_vec();
                                pose
                            }
                            Err(e) => {
                                heart.dropped();
                                tracing::warn!(
                                    "sim: a command without usable joint targets ignored: {e}"
                                );
                                continue;
                            }
                        }
                    }
                };
                episode = command.episode_id;
                world.step(&GripperCommand {
                    world_from_gripper,
                    close: command.gripper_close != 0,
                })?;
                heart.processed();
            }
            publish_state = true;
        }
        let pose = pose_to_array(&world.gripper.world_from_gripper);
        if id.has_event_from(&camera_guard) {
            let stamp = monotonic_nanos();
            let snapshot = Snapshot::render(&world, &renderer, &mut rng);
            camera.frame(&snapshot, pose, world.gripper.closed, stamp)?;
            publish_state = true;
        }
        if publish_state {
            camera.state(pose, world.gripper.closed, &joints, monotonic_nanos())?;
        }
        if id.has_event_from(&heart_guard) {
            heart.set(episode, u32::from(scene.spec.success(&world)));
            heart.beat()?;
        }
        Ok(())
    })
    .context("sim role");
    tracing::info!(late, "sim: stopping");
    result
}
