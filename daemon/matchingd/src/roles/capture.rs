//! The capture role: a camera source. With `capture.source = "file"` it replays a recorded
//! MatchingEngine MCAP file (one task set) as scene frames at its recorded rate, with the gripper
//! state of each frame and the file's ground-truth anchors, optionally looping. With
//! `"realsense"` the process becomes the Python client's RealSense source
//! (`matching_client.realsense`, pyrealsense2), which sends this role's heartbeats itself.

use std::{os::unix::process::CommandExt, process::Command, time::Duration};

use anyhow::Context;
use iceoryx2::prelude::CallbackProgression;
use matching_client::{monotonic_nanos, services::Services};
use matching_ipc_schema::role;
use matching_sim::dataset::TaskSetFile;

use crate::{
    config::{CaptureSource, Config},
    heartbeat::Heart,
    roles::{CameraPublisher, heartbeat_timer, should_stop, waitset},
    scene::Snapshot,
};

/// Runs the capture role until SIGTERM (or the end of the file when not looping).
pub fn run(config: &Config) -> anyhow::Result<()> {
    match config.capture.source {
        CaptureSource::File => replay(config),
        CaptureSource::Realsense => Err(realsense_source(config).exec()).with_context(|| {
            format!(
                "starting the RealSense source with {} (capture.realsense.python: an interpreter with `pip install 'matching-client[realsense]'`)",
                config.capture.realsense.python.display()
            )
        }),
    }
}

/// The command of the Python client's RealSense source for `config`. The role's process is
/// replaced by it (`exec`: the same pid, which the supervisor's heartbeat check and signals
/// address; `MATCHINGD_RESTARTS` inherited).
pub fn realsense_source(config: &Config) -> Command {
    let r = &config.capture.realsense;
    let mut command = Command::new(&r.python);
    command
        .args(["-m", "matching_client.realsense", "run", "--instance"])
        .arg(&config.instance)
        .arg("--calibration")
        .arg(r.calibration.as_deref().unwrap_or(std::path::Path::new("")))
        .args(["--rate-hz", &r.rate_hz.to_string()])
        .args([
            "--width",
            &r.width.to_string(),
            "--height",
            &r.height.to_string(),
        ])
        .args(["--fps", &r.fps.to_string()])
        .args(["--stall-timeout-ms", &r.stall_timeout_ms.to_string()])
        .args(["--reconnect-ms", &r.reconnect_ms.to_string()])
        .args([
            "--state-timeout-ms",
            &config.planner.state_timeout_ms.to_string(),
        ]);
    if let Some(dir) = &r.playback {
        command.arg("--playback").arg(dir);
    }
    if let Some(dir) = &r.record {
        command.arg("--record").arg(dir);
    }
    command
}

/// Replays `capture.file`.
fn replay(config: &Config) -> anyhow::Result<()> {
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
    let waitset = waitset()?;
    let heart_guard = heartbeat_timer(&waitset)?;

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
        let snapshot = Snapshot::from_record(&cameras, frame);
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
