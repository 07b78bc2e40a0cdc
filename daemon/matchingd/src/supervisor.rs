//! `matchingd run`: cleans stale iceoryx2 resources, runs every role as its own process, restarts a
//! role that dies or stops sending heartbeats (with exponential backoff), tells systemd READY and
//! WATCHDOG, and stops everything on SIGTERM or SIGINT.

use std::{
    collections::BTreeMap,
    path::Path,
    process::{Child, Command},
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use anyhow::Context;
use iceoryx2::{
    node::{Node, NodeState},
    prelude::CallbackProgression,
};
use matching_client::services::{Services, Svc, ipc};
use matching_ipc_schema::{Heartbeat, services as names};

use crate::config::{Config, Role};

/// Removes the iceoryx2 resources of dead nodes (a crashed earlier run); returns how many.
pub fn clean_stale_nodes() -> usize {
    let mut removed = 0;
    let config = iceoryx2::config::Config::global_config();
    let _ = Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            removed += 1;
        }
        CallbackProgression::Continue
    });
    removed
}

/// Where Linux keeps POSIX shared memory (`shm_open`'s objects) as files.
const SHM_DIR: &str = "/dev/shm";

/// How old an unsized segment must be to count as abandoned: far longer than a live creator
/// takes between `shm_open` and `ftruncate`, and shorter than the restart backoff.
const UNSIZED_SEGMENT_MIN_AGE: Duration = Duration::from_millis(100);

/// Removes the iceoryx2 segments under [`SHM_DIR`] that their creator never sized; returns how
/// many. A process killed between iceoryx2's `shm_open` and `ftruncate` leaves one, and iceoryx2
/// 0.10, cleaning up that process's dead node as root, retries opening the empty segment
/// forever: every later node's creation and drop would hang (the daemon at its start, a
/// restarted role before its first beat).
fn remove_abandoned_segments() -> usize {
    let prefix = iceoryx2::config::Config::global_config().global.prefix;
    remove_unsized_segments(
        Path::new(SHM_DIR),
        &prefix.to_string(),
        UNSIZED_SEGMENT_MIN_AGE,
    )
}

/// Removes the empty files in `shm_dir` whose names start with `prefix` and that were last
/// modified at least `min_age` ago; returns how many.
fn remove_unsized_segments(shm_dir: &Path, prefix: &str, min_age: Duration) -> usize {
    let Ok(entries) = std::fs::read_dir(shm_dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Ok(meta) = entry.metadata() else {
            continue;
        };
        let abandoned = meta.is_file()
            && meta.len() == 0
            && name.to_string_lossy().starts_with(prefix)
            && meta
                .modified()
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age >= min_age);
        if abandoned && std::fs::remove_file(entry.path()).is_ok() {
            tracing::warn!(segment = %name.to_string_lossy(), "supervisor: removed an iceoryx2 segment its creator never sized (it died creating it)");
            removed += 1;
        }
    }
    removed
}

struct Managed {
    name: Role,
    child: Option<Child>,
    started: Instant,
    last_beat: Option<Instant>,
    /// Consecutive restarts (the backoff's exponent; reset after a healthy run).
    restarts: u32,
    /// Restarts since the daemon started (what the role's heartbeat reports).
    total_restarts: u32,
    restart_at: Option<Instant>,
}

fn spawn(name: Role, config_path: &Path, restarts: u32) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("locating the matchingd binary")?;
    Command::new(exe)
        .args(["role", &name.to_string(), "--config"])
        .arg(config_path)
        .env("RUST_LOG", crate::logging::filter())
        .env(crate::heartbeat::RESTARTS_ENV, restarts.to_string())
        .spawn()
        .with_context(|| format!("starting role {name}"))
}

fn terminate(child: &mut Child) {
    if let Some(pid) = rustix::process::Pid::from_raw(child.id() as i32) {
        let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
    }
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        if matches!(child.try_wait(), Ok(Some(_))) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Runs the supervisor until SIGTERM or SIGINT; with `record`, also records the traffic there.
pub fn run(config: &Config, config_path: &Path, record: Option<&Path>) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))
        .context("installing the SIGTERM handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))
        .context("installing the SIGINT handler")?;
    remove_abandoned_segments();
    let stale = clean_stale_nodes();
    if stale > 0 {
        tracing::info!(
            stale,
            "supervisor: removed resources of dead iceoryx2 nodes"
        );
    }
    std::fs::create_dir_all(&config.data_dir)
        .with_context(|| format!("creating data-dir {}", config.data_dir.display()))?;
    // A daemon starting afresh runs no episode (only roles restarted under it rejoin one).
    crate::episode_store::clear(&config.data_dir)?;
    let pid_file = crate::status_cmd::pid_path(&config.data_dir);
    std::fs::write(&pid_file, format!("{}\n", std::process::id()))
        .with_context(|| format!("writing {}", pid_file.display()))?;
    // The supervisor handles SIGTERM/SIGINT itself (signal-hook above): its node must not
    // replace those handlers.
    let services = Services::without_signal_handling(&config.instance, "matchingd-supervisor")?;
    let beats = services.subscriber::<Heartbeat>(names::HEARTBEAT, 64)?;
    let sinks = crate::recorder::Sinks {
        file: record.map(Path::to_path_buf),
        live: config
            .live_view
            .enabled
            .then(|| (config.live_view.address.clone(), config.live_view.port)),
    };
    // The recorder stops after the roles (below), so the recording holds their last messages and
    // the outcomes the simulator writes as it stops.
    let recorder_stop = Arc::new(AtomicBool::new(false));
    let recorder = sinks.any().then(|| {
        let (recorded, stop) = (config.clone(), Arc::clone(&recorder_stop));
        if let Some(file) = &sinks.file {
            tracing::info!(file = %file.display(), "supervisor: recording");
        }
        std::thread::spawn(move || crate::recorder::record(&recorded, &sinks, stop))
    });
    let mut roles: BTreeMap<u32, Managed> = BTreeMap::new();
    for &name in &config.supervisor.roles {
        roles.insert(
            name.code(),
            Managed {
                name,
                child: Some(spawn(name, config_path, 0)?),
                started: Instant::now(),
                last_beat: None,
                restarts: 0,
                total_restarts: 0,
                restart_at: None,
            },
        );
    }
    tracing::info!(instance = %config.instance, roles = ?config.supervisor.roles, "supervisor: roles started");
    let timeout = Duration::from_millis(config.supervisor.heartbeat_timeout_ms);
    let startup_grace = Duration::from_secs(30);
    let mut ready = false;
    let mut watchdog = sd_notify::watchdog_enabled().map(|d| d / 2);
    let mut last_watchdog = Instant::now();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        // A recording that was asked for and failed stops the daemon (with the recorder's error
        // below) rather than leaving it running unrecorded.
        if recorder.as_ref().is_some_and(|r| r.is_finished()) {
            tracing::error!("supervisor: the recorder stopped; stopping the daemon");
            break;
        }
        while let Some(sample) = beats
            .receive()
            .map_err(|e| ipc("receiving heartbeats")(&e))?
        {
            let beat = *sample.payload();
            if let Some(m) = roles.get_mut(&beat.role)
                && m.child.as_ref().is_some_and(|c| c.id() == beat.pid)
            {
                m.last_beat = Some(Instant::now());
            }
        }
        let now = Instant::now();
        for m in roles.values_mut() {
            if let Some(child) = &mut m.child {
                let exited = child.try_wait().ok().flatten();
                let silent = match m.last_beat {
                    Some(t) => now - t > timeout,
                    None => now - m.started > startup_grace,
                };
                if exited.is_some() || silent {
                    tracing::error!(role = %m.name, ?exited, silent, "supervisor: role died, restarting");
                    if exited.is_none() {
                        terminate(child);
                    }
                    m.child = None;
                    let backoff = config
                        .supervisor
                        .restart_backoff_ms
                        .saturating_mul(1 << m.restarts.min(10))
                        .min(config.supervisor.max_restart_backoff_ms);
                    m.restart_at = Some(now + Duration::from_millis(backoff));
                    m.restarts += 1;
                    m.total_restarts += 1;
                } else if m.last_beat.is_some_and(|t| now - t < timeout / 4)
                    && now - m.started > Duration::from_secs(10)
                {
                    m.restarts = 0;
                }
            } else if m.restart_at.is_some_and(|t| now >= t) {
                // The role may have died creating a service: its successor's node would hang
                // cleaning up after it.
                remove_abandoned_segments();
                match spawn(m.name, config_path, m.total_restarts) {
                    Ok(child) => {
                        tracing::info!(role = %m.name, restarts = m.restarts, "supervisor: role restarted");
                        m.child = Some(child);
                        m.started = now;
                        m.last_beat = None;
                        m.restart_at = None;
                    }
                    Err(e) => {
                        tracing::error!("supervisor: {e:#}");
                        m.restart_at = Some(
                            now + Duration::from_millis(config.supervisor.max_restart_backoff_ms),
                        );
                    }
                }
            }
        }
        if !ready && roles.values().all(|m| m.last_beat.is_some()) {
            ready = true;
            tracing::info!("supervisor: all roles up");
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        }
        if let Some(period) = watchdog
            && ready
            && last_watchdog.elapsed() >= period
        {
            if sd_notify::notify(&[sd_notify::NotifyState::Watchdog]).is_err() {
                watchdog = None;
            }
            last_watchdog = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    tracing::info!("supervisor: stopping roles");
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    for m in roles.values_mut() {
        if let Some(child) = &mut m.child {
            terminate(child);
        }
    }
    std::fs::remove_file(&pid_file).ok();
    recorder_stop.store(true, Ordering::Relaxed);
    if let Some(recorder) = recorder {
        match recorder.join() {
            Ok(result) => result.context("recording")?,
            Err(_) => anyhow::bail!("the recorder thread panicked"),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::time::{Duration, SystemTime};

    use super::remove_unsized_segments;

    #[test]
    fn only_old_empty_segments_of_the_prefix_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let old = SystemTime::now() - Duration::from_secs(5);
        let make = |name: &str, len: u64, modified: SystemTime| {
            let file = std::fs::File::create(dir.path().join(name)).unwrap();
            file.set_len(len).unwrap();
            file.set_modified(modified).unwrap();
        };
        make("iox2_a.dynamic", 0, old);
        make("iox2_b.dynamic", 0, SystemTime::now());
        make("iox2_c.dynamic", 4096, old);
        make("other_d.dynamic", 0, old);
        let removed = remove_unsized_segments(dir.path(), "iox2_", Duration::from_secs(1));
        assert_eq!(removed, 1);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            ["iox2_b.dynamic", "iox2_c.dynamic", "other_d.dynamic"]
        );
    }
}
