//! `matchingd bench-stream`: the arm-command stream at a high controller rate under the full
//! pipeline (sim in joint mode with the bundled arm, matcher, policy and planner processes, a new
//! episode every 15 s), for minutes. It reports deadline misses (commands the simulator received
//! past their deadline, and commands this process received past theirs), missed controller ticks,
//! the send-interval jitter, and how often the arm held waiting for a chunk.

use std::{
    path::Path,
    time::{Duration, Instant},
};

use anyhow::Context;
use hdrhistogram::Histogram;
use matching_client::monotonic_nanos;
use matching_ipc_schema::{ArmCommand, hold, role};

use crate::{
    bench_cmd::EpisodeCycle,
    config::{Config, Execute},
    demo_cmd::start_on_sim,
};

/// What the stream came to.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StreamReport {
    /// Controller rate, Hz.
    pub controller_hz: f64,
    /// The planner's real-time priority (0: the normal scheduler).
    pub realtime_priority: u8,
    /// Seconds measured.
    pub seconds: f64,
    /// Commands received.
    pub commands: u64,
    /// Commands the simulator dropped as past their deadline.
    pub sim_deadline_misses: u64,
    /// Commands this process received past their deadline.
    pub received_late: u64,
    /// Controller ticks missed (sequence gaps and send intervals over 1.5 periods).
    pub missed_ticks: u64,
    /// |send interval − period|, microseconds: p50, p99, p99.9, max.
    pub jitter_us: [f64; 4],
    /// Commands that held for lack of a chunk during an episode.
    pub starved: u64,
    /// Commands that held on an unreachable pose.
    pub unreachable: u64,
}

/// Runs the stream at `controller_hz` for `seconds` and returns its report (`out`: the daemon's
/// data).
pub fn measure(
    controller_hz: f64,
    realtime_priority: u8,
    seconds: u64,
    out: &Path,
) -> anyhow::Result<StreamReport> {
    let instance = format!("bench-stream-{}", std::process::id());
    let mut config = Config {
        data_dir: out.join(&instance),
        instance,
        ..Config::default()
    };
    config.planner.controller_hz = controller_hz;
    config.planner.realtime_priority = realtime_priority;
    config.planner.robot = Some("generic6".into());
    config.sim.execute = Execute::Joints;
    let (_daemon, mut client) = start_on_sim(&config, None)?;
    let commands = client.arm_commands()?;
    let mut episodes = EpisodeCycle::new(&mut client, &config)?;

    let period_nanos = (1e9 / controller_hz) as u64;
    let mut jitter = Histogram::<u64>::new(3)?;
    let mut report = StreamReport {
        controller_hz,
        realtime_priority,
        seconds: 0.0,
        commands: 0,
        sim_deadline_misses: 0,
        received_late: 0,
        missed_ticks: 0,
        jitter_us: [0.0; 4],
        starved: 0,
        unreachable: 0,
    };
    let mut last: Option<ArmCommand> = None;
    let started = Instant::now();
    let progress = crate::progress::bar(seconds, "s");
    while started.elapsed() < Duration::from_secs(seconds) {
        let (episode, new) = episodes.poll(&mut client)?;
        if new {
            last = None;
        }
        let mut idle = true;
        while let Some(s) = commands.receive().context("receiving arm commands")? {
            let c = *s.payload();
            idle = false;
            if c.episode_id != episode {
                continue;
            }
            report.commands += 1;
            report.received_late += u64::from(monotonic_nanos() > c.deadline_nanos);
            report.starved += u64::from(c.hold == hold::NO_CHUNK);
            report.unreachable += u64::from(c.hold == hold::UNREACHABLE);
            if let Some(p) = last {
                // Sent at deadline − life: the interval between sends.
                let interval = c.deadline_nanos.saturating_sub(p.deadline_nanos);
                let gap = c.header.sequence.saturating_sub(p.header.sequence);
                report.missed_ticks += gap.saturating_sub(1);
                if gap == 1 {
                    report.missed_ticks += u64::from(interval > period_nanos * 3 / 2);
                    jitter.record(interval.abs_diff(period_nanos).max(1))?;
                }
            }
            last = Some(c);
        }
        let second = started.elapsed().as_secs();
        if second > progress.position() {
            progress.set_position(second);
            progress.set_message(format!(
                "{} commands, {} missed ticks, jitter p99 {:.0} µs",
                report.commands,
                report.missed_ticks,
                jitter.value_at_quantile(0.99) as f64 / 1e3
            ));
        }
        if idle {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    progress.finish_and_clear();
    report.seconds = started.elapsed().as_secs_f64();
    report.jitter_us = [0.5, 0.99, 0.999, 1.0].map(|q| jitter.value_at_quantile(q) as f64 / 1e3);
    report.sim_deadline_misses = client
        .status()?
        .into_iter()
        .filter(|b| b.role == role::SIM)
        .map(|b| b.dropped)
        .max()
        .unwrap_or(0);
    Ok(report)
}

/// The `bench-stream` command: prints the report and writes `out/stream.json`.
pub fn run(
    controller_hz: f64,
    realtime_priority: u8,
    seconds: u64,
    out: &Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let r = measure(controller_hz, realtime_priority, seconds, out)?;
    println!(
        "{} Hz (real-time priority {}) for {:.0} s: {} commands; deadline misses: {} at the simulator, {} received late; {} missed ticks; jitter p50 / p99 / p99.9 / max {:.0} / {:.0} / {:.0} / {:.0} µs; {} starved, {} unreachable",
        r.controller_hz,
        r.realtime_priority,
        r.seconds,
        r.commands,
        r.sim_deadline_misses,
        r.received_late,
        r.missed_ticks,
        r.jitter_us[0],
        r.jitter_us[1],
        r.jitter_us[2],
        r.jitter_us[3],
        r.starved,
        r.unreachable
    );
    let file = out.join("stream.json");
    std::fs::write(&file, serde_json::to_string_pretty(&r)?)?;
    println!("wrote {}", file.display());
    Ok(())
}
