//! The capture role playing a `matchingd run --record` file back (`capture.source =
//! "recording"`, `roles::capture`): the recording's scene frames, robot states and episode
//! commands ([`crate::replay`]), each at its source time ([`ReplayClock`]), once the roles it
//! feeds report.

use std::{ops::ControlFlow, time::Duration};

use matching_client::{Client, monotonic_nanos, services::Services};

use crate::{
    config::{CapturePace, Config, Role},
    replay::{Event, ReplayClock, read_recording},
    roles::{CameraPublisher, capture::Pacer, capture_files::capture_file, waitset},
};

/// How long the capture role waits for the matcher to answer a replayed episode command.
const EPISODE_ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

/// Plays `capture.file`, a `matchingd run --record` file, back: each frame, state and episode
/// command as long after the recording's first as it happened at its source (`pace =
/// "recorded"`; [`ReplayClock`]); episode commands go to the matcher as a client's.
pub(super) fn replay_recording(config: &Config) -> anyhow::Result<()> {
    let path = capture_file(config)?;
    tracing::info!(file = %path.display(), "capture: playing a recording back");
    let services = Services::new(&config.instance, "matchingd-capture")?;
    let mut camera = CameraPublisher::new(&services)?;
    let mut client = Client::connect(&config.instance)?.with_timeout(EPISODE_ANSWER_TIMEOUT);
    let waitset = waitset()?;
    let mut pacer = Pacer::new(&services, &waitset)?;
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
