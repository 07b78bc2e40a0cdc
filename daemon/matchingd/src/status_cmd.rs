//! `matchingd status` and `matchingd stop`: a running daemon's roles from their heartbeats, and
//! a clean stop of a daemon started in the foreground (its supervisor's pid file).

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use anyhow::Context;
use matching_client::{Client, monotonic_nanos};
use matching_ipc_schema::{DROP_REASONS, Heartbeat, drop_reason, hold};

use crate::config::{Config, Role};

/// How long `status` listens: several heartbeat periods.
pub const LISTEN: Duration = Duration::from_millis(1500);

/// The supervisor's pid file under `data_dir`.
pub fn pid_path(data_dir: &Path) -> PathBuf {
    data_dir.join("matchingd.pid")
}

/// A hold code's name.
pub fn hold_name(code: u32) -> &'static str {
    match code {
        hold::MOVING => "moving",
        hold::NO_CHUNK => "no-chunk",
        hold::STALE_STATE => "stale-state",
        hold::UNREACHABLE => "unreachable",
        hold::UPSTREAM_DOWN => "upstream-down",
        _ => "unknown",
    }
}

/// The drops of `beat` by reason, as `reason=count` for each reason counted.
pub fn drops_by_reason(beat: &Heartbeat) -> String {
    (0..DROP_REASONS)
        .filter(|r| beat.dropped_by_reason[*r] > 0)
        .map(|r| format!("{}={}", drop_reason::NAMES[r], beat.dropped_by_reason[r]))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The status table of the newest heartbeat of each role, `now_nanos` on the monotonic clock.
pub fn table(beats: &BTreeMap<u32, Heartbeat>, now_nanos: u64) -> String {
    let mut out = format!(
        "{:<8} {:>8} {:>8} {:>10} {:>10} {:>8} {:>12}  drops by reason\n",
        "role", "pid", "restarts", "episode", "processed", "dropped", "last beat"
    );
    for beat in beats.values() {
        let age_ms = now_nanos.saturating_sub(beat.header.capture_stamp_nanos) / 1_000_000;
        out += &format!(
            "{:<8} {:>8} {:>8} {:>10} {:>10} {:>8} {:>9} ms  {}\n",
            Role::from_code(beat.role).map_or_else(|| "unknown".to_owned(), |r| r.to_string()),
            beat.pid,
            beat.restarts,
            beat.episode_id,
            beat.processed,
            beat.dropped,
            age_ms,
            drops_by_reason(beat)
        );
    }
    out
}

/// The camera source's lost cameras (its heartbeat's flag: bit `i` for camera `i`), as a line,
/// when it has lost any.
pub fn lost_cameras(beats: &BTreeMap<u32, Heartbeat>) -> Option<String> {
    let flag = beats.get(&matching_ipc_schema::role::CAPTURE)?.flag;
    (flag != 0).then(|| {
        let lost: Vec<String> = (0..32)
            .filter(|i| flag & (1 << i) != 0)
            .map(|i| i.to_string())
            .collect();
        format!(
            "capture: camera(s) {} of the calibration lost (reconnecting; the planner holds)",
            lost.join(", ")
        )
    })
}

/// Prints the status of the daemon of `config`'s instance; whether any role answered.
pub fn status(config: &Config) -> anyhow::Result<bool> {
    let client = Client::connect(&config.instance).context("connecting to the daemon")?;
    let commands = client.arm_commands()?;
    let started = Instant::now();
    let mut beats: BTreeMap<u32, Heartbeat> = BTreeMap::new();
    let mut last_command = None;
    while started.elapsed() < LISTEN {
        for beat in client.status()? {
            beats.insert(beat.role, beat);
        }
        while let Some(c) = commands.receive()? {
            last_command = Some((Instant::now(), c.payload().hold));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if beats.is_empty() {
        println!(
            "no role of instance `{}` answered within {:.1} s: is the daemon running (matchingd run)?",
            config.instance,
            LISTEN.as_secs_f64()
        );
        return Ok(false);
    }
    print!("{}", table(&beats, monotonic_nanos()));
    if let Some(line) = lost_cameras(&beats) {
        println!("{line}");
    }
    match last_command {
        Some((at, code)) => println!(
            "last arm command {} ms ago ({})",
            at.elapsed().as_millis(),
            hold_name(code)
        ),
        None => println!("no arm command in the last {:.1} s", LISTEN.as_secs_f64()),
    }
    Ok(true)
}

/// Whether process `pid` runs: it exists and is not a zombie waiting for its parent.
pub fn running(pid: u32) -> bool {
    let alive = i32::try_from(pid)
        .ok()
        .and_then(rustix::process::Pid::from_raw)
        .is_some_and(|p| rustix::process::test_kill_process(p).is_ok());
    if !alive {
        return false;
    }
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"));
    // `pid (comm) state ...`: the state follows the last parenthesis.
    stat.ok()
        .and_then(|s| {
            s.rsplit_once(')')
                .and_then(|(_, rest)| rest.trim_start().chars().next())
        })
        .is_none_or(|state| state != 'Z' && state != 'X')
}

/// Stops the daemon whose supervisor wrote its pid under `config.data_dir`: SIGTERM, then waits
/// up to `wait` for it to end.
pub fn stop(config: &Config, wait: Duration) -> anyhow::Result<()> {
    let path = pid_path(&config.data_dir);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "no pid file {}: is a daemon with this config running?",
            path.display()
        )
    })?;
    let raw: u32 = text
        .trim()
        .parse()
        .with_context(|| format!("{} holds {text:?}, not a pid", path.display()))?;
    let pid = i32::try_from(raw)
        .ok()
        .and_then(rustix::process::Pid::from_raw)
        .with_context(|| format!("{} holds pid {raw}", path.display()))?;
    if !running(raw) {
        std::fs::remove_file(&path).ok();
        anyhow::bail!("the daemon (pid {raw}) is not running; removed its stale pid file");
    }
    rustix::process::kill_process(pid, rustix::process::Signal::TERM)
        .with_context(|| format!("signalling the daemon (pid {raw})"))?;
    let started = Instant::now();
    while started.elapsed() < wait {
        if !running(raw) {
            println!("stopped the daemon (pid {raw})");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    anyhow::bail!(
        "the daemon (pid {raw}) is still running {:.0} s after SIGTERM",
        wait.as_secs_f64()
    )
}

#[cfg(test)]
mod tests {
    use matching_ipc_schema::role;

    use super::*;

    #[test]
    fn the_table_names_roles_and_their_drops_by_reason() {
        let mut beat = Heartbeat {
            role: role::PLANNER,
            pid: 42,
            restarts: 2,
            episode_id: 7,
            processed: 100,
            dropped: 4,
            ..Heartbeat::default()
        };
        beat.header.capture_stamp_nanos = 1_000_000_000;
        beat.dropped_by_reason[drop_reason::NON_FINITE] = 3;
        beat.dropped_by_reason[drop_reason::FUTURE_STAMP] = 1;
        let text = table(&BTreeMap::from([(beat.role, beat)]), 1_250_000_000);
        let row = text.lines().nth(1).unwrap();
        assert!(row.starts_with("planner"), "{text}");
        assert!(row.contains("250 ms"), "{text}");
        assert!(row.ends_with("non-finite=3 future-stamp=1"), "{text}");
    }

    #[test]
    fn the_camera_sources_lost_cameras_are_named() {
        let mut beat = Heartbeat {
            role: role::CAPTURE,
            ..Heartbeat::default()
        };
        assert_eq!(lost_cameras(&BTreeMap::from([(beat.role, beat)])), None);
        beat.flag = 0b101;
        let line = lost_cameras(&BTreeMap::from([(beat.role, beat)])).unwrap();
        assert!(line.contains("camera(s) 0, 2 "), "{line}");
    }
}
