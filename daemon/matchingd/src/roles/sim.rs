//! The sim role: the embedded default robot and cameras. It obeys arm commands (ignoring and
//! counting any past its deadline), publishes robot state and scene frames at the camera rate, and
//! reports the task's success predicate in its heartbeat flag.

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder};
use matching_client::{
    monotonic_nanos,
    services::{SLICE_ALLOCATION, Services, ipc},
};
use matching_geometry::pose::{pose_from_array, pose_to_array};
use matching_ipc_schema::{
    ArmCommand, CloudPoint, MessageHeader, RobotState, SceneFrameHeader, role, services as names,
};
use matching_sim::{
    rng::SimRng,
    world::{GripperCommand, World},
};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::should_stop,
    scene::{Snapshot, sim_renderer, sim_scene},
};

/// Runs the sim role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let scene = sim_scene(&config.sim)?;
    let renderer = sim_renderer(&config.sim)?;
    let mut world = World::new(scene.spec.objects.clone(), scene.live.clone())?;
    tracing::info!(family = %scene.spec.family, objects = scene.spec.objects.len(), "sim: task set ready");

    let services = Services::new(&config.instance, "matchingd-sim")?;
    let frames = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(SLICE_ALLOCATION)
        .create()
        .map_err(|e| ipc("scene frame publisher")(&e))?;
    let frame_notifier = services.notifier(names::SCENE_FRAME)?;
    let states = services
        .pubsub::<RobotState, ()>(names::ROBOT_STATE, 4)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc("robot state publisher")(&e))?;
    let state_notifier = services.notifier(names::ROBOT_STATE)?;
    let commands = services
        .pubsub::<ArmCommand, ()>(names::ARM_COMMAND, 64)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("arm command subscriber")(&e))?;
    let (_, command_listener) = services.event(names::ARM_COMMAND)?;
    let mut heart = Heart::new(&services, role::SIM)?;

    let waitset = WaitSetBuilder::new()
        .create::<matching_client::services::Svc>()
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
    let mut sequence = 0u64;
    let mut late = 0u64;
    let mut episode = 0u64;
    let mut failure: Option<anyhow::Error> = None;

    loop {
        let result = waitset.wait_and_process_once(|id| {
            let mut step = || -> anyhow::Result<()> {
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
                        if command.header.schema_version != matching_ipc_schema::SCHEMA_VERSION {
                            heart.dropped();
                            continue;
                        }
                        if monotonic_nanos() > command.deadline_nanos {
                            late += 1;
                            heart.dropped();
                            tracing::warn!(late, "sim: arm command past its deadline ignored");
                            continue;
                        }
                        episode = command.episode_id;
                        world.step(&GripperCommand {
                            world_from_gripper: pose_from_array(&command.world_from_gripper),
                            close: command.gripper_close != 0,
                        })?;
                        heart.processed();
                    }
                    publish_state = true;
                }
                if id.has_event_from(&camera_guard) {
                    publish_state = true;
                    let stamp = monotonic_nanos();
                    let snapshot = Snapshot::render(&world, &renderer, &mut rng);
                    let cameras = snapshot.cameras();
                    let total = snapshot.cloud_points() + snapshot.anchor_points();
                    let mut sample = frames
                        .loan_slice_uninit(total)
                        .map_err(|e| ipc("loaning a scene frame")(&e))?;
                    sequence += 1;
                    let header = sample.user_header_mut();
                    header.header = MessageHeader::new(sequence, stamp);
                    header.camera_count = cameras.len() as u32;
                    header.cameras[..cameras.len()].copy_from_slice(&cameras);
                    header.gripper_closed = u32::from(world.gripper.closed);
                    header.world_from_gripper = pose_to_array(&world.gripper.world_from_gripper);
                    header.anchor_points = snapshot.anchor_points() as u32;
                    let sample = sample.write_from_fn(|i| snapshot.point(i));
                    sample
                        .send()
                        .map_err(|e| ipc("sending a scene frame")(&e))?;
                    frame_notifier
                        .notify()
                        .map_err(|e| ipc("notifying a scene frame")(&e))?;
                }
                if publish_state {
                    sequence += 1;
                    let state = RobotState {
                        header: MessageHeader::new(sequence, monotonic_nanos()),
                        world_from_gripper: pose_to_array(&world.gripper.world_from_gripper),
                        gripper_closed: u32::from(world.gripper.closed),
                        ..RobotState::default()
                    };
                    states
                        .loan_uninit()
                        .map_err(|e| ipc("loaning a robot state")(&e))?
                        .write_payload(state)
                        .send()
                        .map_err(|e| ipc("sending a robot state")(&e))?;
                    state_notifier
                        .notify()
                        .map_err(|e| ipc("notifying robot state")(&e))?;
                }
                if id.has_event_from(&heart_guard) {
                    heart.set(episode, u32::from(scene.spec.success(&world)));
                    heart.beat()?;
                }
                Ok(())
            };
            match step() {
                Ok(()) => CallbackProgression::Continue,
                Err(e) => {
                    failure = Some(e);
                    CallbackProgression::Stop
                }
            }
        });
        if let Some(e) = failure.take() {
            return Err(e).context("sim role");
        }
        if should_stop(result)? {
            tracing::info!(late, "sim: stopping");
            return Ok(());
        }
    }
}
