//! The capture role: a camera source. With `capture.source = "file"` it replays a recorded
//! MatchingEngine MCAP file (one task set) as scene frames at its recorded rate, with the gripper
//! state of each frame and the file's ground-truth anchors, optionally looping; `"demo"` does
//! the same with a demo the matcher persisted. With `"recording"` it plays a `matchingd run --record` file back ([`crate::replay`]): its scene
//! frames, robot states and episode commands (sent to the matcher as a client would; the
//! demos they name must be in this daemon's `data-dir`), so a session recorded on the robot
//! runs again through the same matcher, policy and planner. Each plays at the recorded rate
//! or as fast as it can (`capture.pace`), then waits. With `"realsense"` the process becomes the
//! Python client's RealSense source (`matching_client.realsense`, pyrealsense2), which sends
//! this role's heartbeats itself.

use std::{ops::ControlFlow, os::unix::process::CommandExt, process::Command, time::Duration};

use anyhow::Context;
use iceoryx2::{
    prelude::{CallbackProgression, WaitSet},
    waitset::WaitSetGuard,
};
use matching_client::{
    Client, monotonic_nanos,
    services::{Services, Svc},
};
use matching_ipc_schema::role;
use matching_sim::dataset::TaskSetFile;

use crate::{
    config::{CapturePace, CaptureSource, Config, Role},
    demo_store::read_demo,
    heartbeat::Heart,
    replay::{Event, ReplayClock, read_recording},
    roles::{CameraPublisher, heartbeat_timer, should_stop, waitset},
    scene::Snapshot,
};

/// Runs the capture role until SIGTERM (or the end of the file when not looping).
pub fn run(config: &Config) -> anyhow::Result<()> {
    match config.capture.source {
        CaptureSource::File => replay_task_set(config),
        CaptureSource::Demo => replay_demo(config),
        CaptureSource::Recording => replay_recording(config),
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
struct Pacer<'w> {
    heart: Heart,
    waitset: &'w WaitSet<Svc>,
    heart_guard: WaitSetGuard<'w, 'static, Svc>,
}

impl Pacer<'_> {
    /// Beats until the monotonic clock reaches `due` (nanoseconds); `false` once the role is to
    /// stop (SIGTERM).
    fn wait_until(&mut self, due: u64) -> anyhow::Result<bool> {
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
    fn idle(&mut self) -> anyhow::Result<()> {
        while self.wait_until(u64::MAX)? {}
        Ok(())
    }
}

/// The file of `capture.file`.
fn capture_file(config: &Config) -> anyhow::Result<&std::path::Path> {
    config
        .capture
        .file
        .as_deref()
        .context("config: capture.file is needed by the capture role")
}

/// Replays `capture.file`, a MatchingEngine task set: one realisation's frames.
fn replay_task_set(config: &Config) -> anyhow::Result<()> {
    let path = capture_file(config)?;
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
    let stamps: Vec<u64> = frames.iter().map(|f| f.stamp_nanos).collect();
    play_frames(config, &stamps, |camera, i, stamp| {
        let frame = frames[i];
        let snapshot = Snapshot::from_record(&cameras, frame);
        camera.frame(&snapshot, frame.world_from_gripper, frame.closed, stamp)?;
        camera.state(frame.world_from_gripper, frame.closed, &[], stamp)?;
        Ok(())
    })
}

/// Replays `capture.file`, a demo as the matcher persists it (`data-dir/demos/demo-N.mcap`).
fn replay_demo(config: &Config) -> anyhow::Result<()> {
    let path = capture_file(config)?;
    let frames = read_demo(path)?;
    anyhow::ensure!(!frames.is_empty(), "{} holds no demo frame", path.display());
    tracing::info!(file = %path.display(), frames = frames.len(), "capture: replaying a demo");
    let stamps: Vec<u64> = frames.iter().map(|f| f.stamp_nanos).collect();
    play_frames(config, &stamps, |camera, i, stamp| {
        let frame = &frames[i];
        camera.recorded(frame, stamp)?;
        camera.state(frame.world_from_gripper, frame.gripper_closed, &[], stamp)?;
        Ok(())
    })
}

/// Plays `stamps.len()` frames: `publish(camera, i, now)` publishes frame `i` and the robot
/// state it shows, each as far after the first as its capture stamp (`stamps[i]`) says (or as
/// fast as it can), looping as `capture.loop` says, then waits.
fn play_frames(
    config: &Config,
    stamps: &[u64],
    mut publish: impl FnMut(&mut CameraPublisher, usize, u64) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let services = Services::new(&config.instance, "matchingd-capture")?;
    let mut camera = CameraPublisher::new(&services)?;
    let waitset = waitset()?;
    let mut pacer = Pacer {
        heart: Heart::new(&services, role::CAPTURE)?,
        waitset: &waitset,
        heart_guard: heartbeat_timer(&waitset)?,
    };
    let fastest = config.capture.pace == CapturePace::Fastest;
    loop {
        let started = monotonic_nanos();
        for (i, &at) in stamps.iter().enumerate() {
            let due = if fastest {
                0
            } else {
                started.saturating_add(at.saturating_sub(stamps[0]))
            };
            if !pacer.wait_until(due)? {
                return Ok(());
            }
            publish(&mut camera, i, monotonic_nanos())?;
            pacer.heart.processed();
        }
        if !config.capture.r#loop {
            tracing::info!("capture: end of file");
            return pacer.idle();
        }
    }
}

/// How long the capture role waits for the matcher to answer a replayed episode command.
const EPISODE_ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

/// Plays `capture.file`, a `matchingd run --record` file, back: each frame, state and episode
/// command as long after the recording's first as it happened at its source (`pace =
/// "recorded"`; [`ReplayClock`]); episode commands go to the matcher as a client's.
fn replay_recording(config: &Config) -> anyhow::Result<()> {
    let path = capture_file(config)?;
    tracing::info!(file = %path.display(), "capture: playing a recording back");
    let services = Services::new(&config.instance, "matchingd-capture")?;
    let mut camera = CameraPublisher::new(&services)?;
    let mut client = Client::connect(&config.instance)?.with_timeout(EPISODE_ANSWER_TIMEOUT);
    let waitset = waitset()?;
    let mut pacer = Pacer {
        heart: Heart::new(&services, role::CAPTURE)?,
        waitset: &waitset,
        heart_guard: heartbeat_timer(&waitset)?,
    };
    // The recording plays once: not before the roles it feeds are there to take it.
    let feeds: Vec<u32> = config
        .supervisor
        .roles
        .iter()
        .filter(|r| **r != Role::Capture)
        .map(|r| r.code())
        .collect();
    let mut seen = std::collections::BTreeSet::new();
    while !feeds.iter().all(|r| seen.contains(r)) {
        seen.extend(client.status()?.iter().map(|b| b.role));
        if !pacer.wait_until(monotonic_nanos() + 50_000_000)? {
            return Ok(());
        }
    }
    let mut clock = ReplayClock::new(
        monotonic_nanos(),
        config.capture.pace == CapturePace::Fastest,
    );
    let (mut frames, mut episodes) = (0u64, 0u64);
    // Why the playing ended early: the role is stopping (`Ok`), or publishing failed.
    let mut ended: Option<anyhow::Result<()>> = None;
    let mut play = |event: Event| -> anyhow::Result<bool> {
        if !pacer.wait_until(clock.due(event.source_time()))? {
            return Ok(false);
        }
        let stamp = |capture: u64| clock.stamp(capture, monotonic_nanos());
        match event {
            Event::Frame(frame) => {
                camera.recorded(&frame, stamp(frame.stamp_nanos))?;
                pacer.heart.processed();
                frames += 1;
            }
            Event::State(s) => camera.state(
                s.world_from_gripper,
                s.gripper_closed,
                &s.joints,
                stamp(s.capture_unix_nanos),
            )?,
            Event::Episode(e) => {
                let answer = if e.command == "start" {
                    client.start_episode(e.episode, &e.demos).map(|_| ())
                } else {
                    client.stop_episode(e.episode).map(|_| ())
                };
                match answer {
                    Ok(()) => episodes += 1,
                    // The replay goes on without the episode: its frames still flow.
                    Err(err) => tracing::warn!(
                        episode = e.episode,
                        demos = ?e.demos,
                        data_dir = %config.data_dir.display(),
                        "capture: the recording's episode {} was not taken ({err}); a start needs \
                         its demos in this daemon's data-dir (copy `demos/` from the recorded \
                         host's)",
                        e.command
                    ),
                }
            }
        }
        Ok(true)
    };
    let read = read_recording(path, |event| {
        Ok(match play(event) {
            Ok(true) => ControlFlow::Continue(()),
            Ok(false) => {
                ended = Some(Ok(()));
                ControlFlow::Break(())
            }
            Err(e) => {
                ended = Some(Err(e));
                ControlFlow::Break(())
            }
        })
    });
    if let Some(ended) = ended {
        return ended;
    }
    match read {
        Ok(()) => tracing::info!(frames, episodes, "capture: end of the recording"),
        // A damaged recording ends the replay, not the daemon.
        Err(e) => tracing::error!(frames, "capture: the replay stopped: {e:#}"),
    }
    pacer.idle()
}
