//! The capture role's file sources (`roles::capture`): a MatchingEngine task set
//! (`capture.source = "file"`, one realisation) or a demo the matcher persisted (`"demo"`),
//! each frame published with the robot state it shows at its recorded spacing (or as fast as
//! possible), looping as `capture.loop` says.

use anyhow::Context;
use matching_client::{monotonic_nanos, services::Services};
use matching_sim::dataset::TaskSetFile;

use crate::{
    config::{CapturePace, Config},
    demo_store::read_demo,
    replay::ReplayClock,
    roles::{CameraPublisher, capture::Pacer, waitset},
    scene::Snapshot,
};

/// The file of `capture.file`.
pub(super) fn capture_file(config: &Config) -> anyhow::Result<&std::path::Path> {
    config
        .capture
        .file
        .as_deref()
        .context("config: capture.file is needed by the capture role")
}

/// Replays `capture.file`, a MatchingEngine task set: one realisation's frames.
pub(super) fn replay_task_set(config: &Config) -> anyhow::Result<()> {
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
pub(super) fn replay_demo(config: &Config) -> anyhow::Result<()> {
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
    let mut pacer = Pacer::new(&services, &waitset)?;
    let fastest = config.capture.pace == CapturePace::Fastest;
    loop {
        let mut clock = ReplayClock::new(monotonic_nanos(), fastest);
        for (i, &at) in stamps.iter().enumerate() {
            if !pacer.wait_until(clock.due(at))? {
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
