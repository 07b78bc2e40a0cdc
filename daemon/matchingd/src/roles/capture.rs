//! The capture role: a camera source. It replays a recorded MatchingEngine MCAP file (one task
//! set) as scene frames at its recorded rate, with the gripper state of each frame and the file's
//! ground-truth anchors, optionally looping. RealSense cameras come later behind a cargo feature.

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder};
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::role;
use matching_sim::{dataset::TaskSetFile, render::OBJECT_ID_OFFSET};

use crate::{
    config::Config,
    heartbeat::{HEARTBEAT_PERIOD, Heart},
    roles::{CameraPublisher, should_stop},
    scene::Snapshot,
};

/// Runs the capture role until SIGTERM (or the end of the file when not looping).
pub fn run(config: &Config) -> anyhow::Result<()> {
    let path = config
        .capture
        .file
        .as_ref()
        .context("config: capture.file is needed by the capture role")?;
    let file = TaskSetFile::read(path)?;
    let cameras = file.cameras();
    let frames: Vec<_> = file
        .frames
        .iter()
        .filter(|f| f.realisation == config.capture.realisation)
        .collect();
    anyhow::ensure!(
        !frames.is_empty(),
        "config: capture.realisation = {}: {} has {} realisations",
        config.capture.realisation,
        path.display(),
        file.trajectories.len()
    );
    tracing::info!(file = %path.display(), frames = frames.len(), "capture: replaying");

    let services = Services::new(&config.instance, "matchingd-capture")?;
    let mut camera = CameraPublisher::new(&services)?;
    let mut heart = Heart::new(&services, role::CAPTURE)?;
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))?;
    let heart_guard = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .map_err(|e| ipc("heartbeat timer")(&e))?;

    let mut index = 0usize;
    let mut started = monotonic_nanos();
    let mut failure: Option<anyhow::Error> = None;
    loop {
        let frame = frames[index];
        let due = started.saturating_add(frame.stamp_nanos.saturating_sub(frames[0].stamp_nanos));
        let now = monotonic_nanos();
        let result = waitset.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&heart_guard)
                    && let Err(e) = heart.beat()
                {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
                CallbackProgression::Continue
            },
            Duration::from_nanos(due.saturating_sub(now)),
        );
        if let Some(e) = failure.take() {
            return Err(e).context("capture role");
        }
        if should_stop(result)? {
            return Ok(());
        }
        if monotonic_nanos() < due {
            continue;
        }
        let views = frame.views.iter().map(|v| v.view.clone()).collect();
        let anchors = frame
            .anchors
            .iter()
            .enumerate()
            .flat_map(|(o, a)| {
                a.visible
                    .iter()
                    .zip(&a.observed_in_world)
                    .enumerate()
                    .filter(|(_, (v, _))| **v)
                    .map(move |(k, (_, p))| (OBJECT_ID_OFFSET + o as u8, k as u32, *p))
            })
            .collect();
        let snapshot = Snapshot::from_views(&cameras, views, anchors);
        let stamp = monotonic_nanos();
        camera.frame(&snapshot, frame.world_from_gripper, frame.closed, stamp)?;
        camera.state(frame.world_from_gripper, frame.closed, &[], stamp)?;
        heart.processed();
        index += 1;
        if index == frames.len() {
            if !config.capture.r#loop {
                tracing::info!("capture: end of file");
                return Ok(());
            }
            index = 0;
            started = monotonic_nanos();
        }
    }
}
