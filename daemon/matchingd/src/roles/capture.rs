//! The capture role: a camera source. With `capture.source = "file"` it replays a recorded
//! MatchingEngine MCAP file (one task set) as scene frames at its recorded rate, with the
//! gripper state of each frame and the file's ground-truth anchors, optionally looping; `"demo"`
//! does the same with a demo the matcher persisted (both `capture_files.rs`). With
//! `"recording"` it plays a `matchingd run --record` file back (`capture_recording.rs`,
//! [`crate::replay`]): its scene frames, robot states and episode commands (sent to the matcher
//! as a client would; the demos they name must be in this daemon's `data-dir`), so a session
//! recorded on the robot runs again through the same matcher, policy and planner. Each plays at
//! the recorded rate or as fast as it can (`capture.pace`), then waits (`Pacer`). With
//! `"realsense"` the process becomes the Python client's RealSense source
//! (`matching_client.realsense`, pyrealsense2), which sends this role's heartbeats itself.

use std::{os::unix::process::CommandExt, process::Command, time::Duration};

use anyhow::Context;
use iceoryx2::{
    prelude::{CallbackProgression, WaitSet},
    waitset::WaitSetGuard,
};
use matching_client::{
    monotonic_nanos,
    services::{Services, Svc},
};
use matching_ipc_schema::role;

use crate::{
    config::{CaptureSource, Config},
    heartbeat::Heart,
    roles::{capture_files, capture_recording, heartbeat_timer, should_stop},
};

/// Runs the capture role until SIGTERM (or the end of the file when not looping).
pub fn run(config: &Config) -> anyhow::Result<()> {
    match config.capture.source {
        CaptureSource::File => capture_files::replay_task_set(config),
        CaptureSource::Demo => capture_files::replay_demo(config),
        CaptureSource::Recording => capture_recording::replay_recording(config),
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

/// The capture role's heart and the wait between the messages it plays.
pub(super) struct Pacer<'w> {
    /// The role's heart.
    pub heart: Heart,
    waitset: &'w WaitSet<Svc>,
    heart_guard: WaitSetGuard<'w, 'static, Svc>,
}

impl<'w> Pacer<'w> {
    /// The capture role's heart on `services`, its beats timed on `waitset`.
    pub fn new(services: &Services, waitset: &'w WaitSet<Svc>) -> anyhow::Result<Self> {
        Ok(Self {
            heart: Heart::new(services, role::CAPTURE)?,
            waitset,
            heart_guard: heartbeat_timer(waitset)?,
        })
    }

    /// Beats until the monotonic clock reaches `due` (nanoseconds); `false` once the role is to
    /// stop (SIGTERM).
    pub fn wait_until(&mut self, due: u64) -> anyhow::Result<bool> {
        loop {
            let mut failure = None;
            let result = self.waitset.wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&self.heart_guard)
                        && let Err(e) = self.heart.beat()
                    {
                        failure = Some(e);
                        return CallbackProgression::Stop;
                    }
                    CallbackProgression::Continue
                },
                Duration::from_nanos(due.saturating_sub(monotonic_nanos())),
            );
            if let Some(e) = failure {
                return Err(e).context("capture role");
            }
            if should_stop(result)? {
                return Ok(false);
            }
            if monotonic_nanos() >= due {
                return Ok(true);
            }
        }
    }

    /// Beats until the role is to stop: what a source does after its file's end.
    pub fn idle(&mut self) -> anyhow::Result<()> {
        while self.wait_until(u64::MAX)? {}
        Ok(())
    }
}
