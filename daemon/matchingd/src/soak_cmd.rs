//! `matchingd bench-soak`: the long run. One daemon on the simulator, on the real-time clock
//! and recording (`run --record`), runs episodes back to back for the given time, a new demo
//! pushed every few minutes; the resident memory and open file descriptors of the supervisor
//! and of every role are sampled about once a minute. Reported per process: the first and last
//! sample after the warm-up and the least-squares slope over them; for the run: restarts,
//! commands the simulator received past their deadline, setpoint jumps, episodes and their
//! successes. The goal: flat after the warm-up, no restarts, no late commands.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use anyhow::Context;
use matching_ipc_schema::role;

use crate::{
    config::{Config, PolicyKind, SimClock},
    demo_cmd::{push_demos, start_on_sim},
    fault_cmd::Watch,
};

/// The `bench-soak` command's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct SoakOptions {
    /// Minutes to run (the long run: 60).
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// A new demo every this many minutes (the first before the first episode).
    #[arg(long, default_value_t = 3.0)]
    pub demo_every_min: f64,
    /// Seconds an episode may take before it is stopped and the next one started.
    #[arg(long, default_value_t = 40)]
    pub timeout_s: u64,
    /// Seconds between samples of memory and file descriptors.
    #[arg(long, default_value_t = 60.0)]
    pub sample_every_s: f64,
    /// Minutes of warm-up left out of the slopes.
    #[arg(long, default_value_t = 2.0)]
    pub warmup_min: f64,
    /// The policy (default: the base config's `policy.kind`).
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// A base config file (default: the embedded default).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the results, the daemon's data dir and its recording go.
    #[arg(long, default_value = "out/soak")]
    pub out: PathBuf,
}

/// One sample of one process.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Sample {
    /// Minutes since the start.
    pub minute: f64,
    /// Resident memory, KiB.
    pub rss_kib: u64,
    /// Open file descriptors.
    pub fds: u64,
}

/// The figures of one process over the run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Trend {
    /// The process: `supervisor` or a role's name.
    pub process: String,
    /// Every sample, in order.
    pub samples: Vec<Sample>,
    /// Least-squares slope of the resident memory after the warm-up, KiB per minute.
    pub rss_kib_per_min: f64,
    /// Least-squares slope of the open file descriptors after the warm-up, per minute.
    pub fds_per_min: f64,
}

/// Resident memory (KiB) and open file descriptors of process `pid`, from `/proc`.
fn sample_process(pid: u32, minute: f64) -> anyhow::Result<Sample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("reading /proc/{pid}/status"))?;
    let rss_kib = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmRSS in /proc/PID/status")?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .with_context(|| format!("listing /proc/{pid}/fd"))?
        .count() as u64;
    Ok(Sample {
        minute,
        rss_kib,
        fds,
    })
}

/// The least-squares slope of `y` over `x` (0 with fewer than two distinct `x`).
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (sxy, sxx) = points.iter().fold((0.0, 0.0), |(a, b), (x, y)| {
        (a + (x - mx) * (y - my), b + (x - mx) * (x - mx))
    });
    if sxx > 0.0 { sxy / sxx } else { 0.0 }
}

/// `samples`' trend after `warmup_min`.
fn trend(process: &str, samples: Vec<Sample>, warmup_min: f64) -> Trend {
    let after: Vec<&Sample> = samples.iter().filter(|s| s.minute >= warmup_min).collect();
    let of = |f: fn(&Sample) -> u64| {
        slope(
            &after
                .iter()
                .map(|s| (s.minute, f(s) as f64))
                .collect::<Vec<_>>(),
        )
    };
    Trend {
        process: process.to_owned(),
        rss_kib_per_min: of(|s| s.rss_kib),
        fds_per_min: of(|s| s.fds),
        samples,
    }
}

/// What the run came to.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SoakReport {
    /// Minutes run.
    pub minutes: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes whose task succeeded.
    pub successes: usize,
    /// Demos pushed.
    pub demos: usize,
    /// Restarts of each role.
    pub restarts: BTreeMap<String, u32>,
    /// Commands the simulator received past their deadline.
    pub late_commands: u64,
    /// Setpoint jumps (see `fault_cmd`).
    pub setpoint_jumps: usize,
    /// The recording's size at the end, all its parts together, bytes.
    pub recording_bytes: u64,
    /// The recording's parts (`recording.split-seconds`).
    pub recording_parts: usize,
    /// Each process's samples and slopes.
    pub trends: Vec<Trend>,
}

/// The role names by heartbeat code, and the supervisor's pseudo-code.
const PROCESSES: [(u32, &str); 5] = [
    (u32::MAX, "supervisor"),
    (role::SIM, "sim"),
    (role::MATCHER, "matcher"),
    (role::POLICY, "policy"),
    (role::PLANNER, "planner"),
];

/// Runs the soak; writes `soak.md` and `soak.json` under `options.out` and prints the table.
pub fn run(options: &SoakOptions) -> anyhow::Result<SoakReport> {
    let mut config = match &options.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    config.instance = format!("soak-{}", std::process::id());
    config.data_dir = options.out.join("data");
    config.sim.clock = SimClock::Realtime;
    if let Some(kind) = options.policy {
        config.policy.kind = kind;
    }
    config.validate()?;
    std::fs::create_dir_all(&options.out)?;
    let recording = options.out.join("soak.mcap");
    let (daemon, mut client) = start_on_sim(&config, Some(&recording))?;
    let mut watch = Watch::new(&client, &config)?;
    let started = Instant::now();
    let minutes = |t: Instant| t.duration_since(started).as_secs_f64() / 60.0;
    let length = Duration::from_secs_f64(options.minutes * 60.0);
    let bar = crate::progress::bar(length.as_secs(), "seconds");
    let mut samples: BTreeMap<u32, Vec<Sample>> = BTreeMap::new();
    let mut next_sample = started;
    let mut next_demo = started;
    let (mut demo_ids, mut demos) = (Vec::new(), 0usize);
    let (mut episodes, mut successes) = (0usize, 0usize);
    while started.elapsed() < length {
        if Instant::now() >= next_demo {
            demos += 1;
            demo_ids = push_demos(&mut client, &config, demos as u64, 1)?;
            next_demo += Duration::from_secs_f64(options.demo_every_min * 60.0);
        }
        episodes += 1;
        let episode_id = episodes as u64;
        watch.next_episode();
        client.start_episode(episode_id, &demo_ids)?;
        let episode_started = Instant::now();
        while episode_started.elapsed() < Duration::from_secs(options.timeout_s) && !watch.success {
            watch.poll(&client, episode_id)?;
            if Instant::now() >= next_sample {
                sample_all(&watch, daemon.pid(), minutes(Instant::now()), &mut samples);
                next_sample += Duration::from_secs_f64(options.sample_every_s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        successes += usize::from(watch.success);
        client.stop_episode(episode_id)?;
        bar.set_position(started.elapsed().as_secs().min(length.as_secs()));
        bar.set_message(format!("{successes}/{episodes} episodes succeeded"));
    }
    sample_all(&watch, daemon.pid(), minutes(Instant::now()), &mut samples);
    bar.finish();
    // The size of each part of the recording.
    let parts: Vec<u64> = (0..)
        .map_while(|part| std::fs::metadata(crate::recorder::part_path(&recording, part)).ok())
        .map(|m| m.len())
        .collect();
    let report = SoakReport {
        minutes: minutes(Instant::now()),
        episodes,
        successes,
        demos,
        restarts: PROCESSES[1..]
            .iter()
            .map(|(code, name)| {
                (
                    (*name).to_owned(),
                    watch.restarts.get(code).copied().unwrap_or(0),
                )
            })
            .collect(),
        late_commands: watch.late_commands(),
        setpoint_jumps: watch.setpoint_jumps().0,
        recording_bytes: parts.iter().sum(),
        recording_parts: parts.len(),
        trends: PROCESSES
            .iter()
            .map(|(code, name)| {
                trend(
                    name,
                    samples.remove(code).unwrap_or_default(),
                    options.warmup_min,
                )
            })
            .collect(),
    };
    drop(daemon);
    write_report(&report, &options.out)?;
    Ok(report)
}

/// Samples the supervisor (`supervisor`, its pid) and every role `watch` knows of.
fn sample_all(
    watch: &Watch,
    supervisor: u32,
    minute: f64,
    samples: &mut BTreeMap<u32, Vec<Sample>>,
) {
    let pids =
        std::iter::once((u32::MAX, supervisor)).chain(watch.pids.iter().map(|(r, p)| (*r, *p)));
    for (code, pid) in pids {
        // A role restarted between its last heartbeat and now is sampled at its next minute.
        if let Ok(sample) = sample_process(pid, minute) {
            samples.entry(code).or_default().push(sample);
        }
    }
}

/// The report as a table.
fn table(report: &SoakReport) -> String {
    let mut md = format!(
        "{:.1} minutes: {}/{} episodes succeeded, {} demos pushed, restarts {:?}, {} late commands, {} setpoint jumps, recording {:.0} MB in {} parts\n\n| process | RSS first / last (MiB) | RSS slope (KiB/min) | fds first / last | fds slope (/min) | samples |\n|---|---|---|---|---|---|\n",
        report.minutes,
        report.successes,
        report.episodes,
        report.demos,
        report.restarts,
        report.late_commands,
        report.setpoint_jumps,
        report.recording_bytes as f64 / 1e6,
        report.recording_parts
    );
    for t in &report.trends {
        let (first, last) = (t.samples.first(), t.samples.last());
        let mib = |s: Option<&Sample>| {
            s.map_or("–".to_owned(), |s| {
                format!("{:.1}", s.rss_kib as f64 / 1024.0)
            })
        };
        let fds = |s: Option<&Sample>| s.map_or("–".to_owned(), |s| s.fds.to_string());
        md.push_str(&format!(
            "| {} | {} / {} | {:+.1} | {} / {} | {:+.2} | {} |\n",
            t.process,
            mib(first),
            mib(last),
            t.rss_kib_per_min,
            fds(first),
            fds(last),
            t.fds_per_min,
            t.samples.len()
        ));
    }
    md
}

fn write_report(report: &SoakReport, out: &Path) -> anyhow::Result<()> {
    let md = table(report);
    std::fs::write(out.join("soak.md"), &md)?;
    let mut json = serde_json::to_value(report)?;
    json["commit"] = crate::eval_cmd::BUILD_COMMIT.into();
    std::fs::write(out.join("soak.json"), serde_json::to_string_pretty(&json)?)?;
    println!("{md}\nresults: {}", out.join("soak.md").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_slope_is_least_squares_and_zero_when_flat() {
        assert_eq!(slope(&[(0.0, 5.0), (1.0, 5.0), (2.0, 5.0)]), 0.0);
        assert!((slope(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]) - 2.0).abs() < 1e-12);
        // One outlier moves it by its share, not to it.
        let s = slope(&[(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 6.0)]);
        assert!((s - 1.8).abs() < 1e-12, "{s}");
        assert_eq!(slope(&[(1.0, 2.0)]), 0.0);
    }

    #[test]
    fn this_process_is_sampled_and_the_warm_up_is_left_out_of_the_trend() {
        let now = sample_process(std::process::id(), 0.0).unwrap();
        assert!(now.rss_kib > 100 && now.fds >= 3, "{now:?}");
        let samples = [
            (0.0, 100),
            (1.0, 900),
            (2.0, 1000),
            (3.0, 1000),
            (4.0, 1000),
        ]
        .map(|(minute, rss_kib)| Sample {
            minute,
            rss_kib,
            fds: 10,
        })
        .to_vec();
        let t = trend("matcher", samples, 2.0);
        assert_eq!(t.rss_kib_per_min, 0.0, "the warm-up's growth is left out");
        assert_eq!(t.fds_per_min, 0.0);
        assert_eq!(t.samples.len(), 5);
    }
}
