//! `matchingd demo`: the embedded default end to end. Starts the daemon on the simulator, records
//! an expert demo of a bundled task, moves the objects (Layout-Easy), runs the episode closed loop
//! through the daemon's processes and reports whether the task succeeded.

use std::{
    path::{Path, PathBuf},
    process::{Child, Command},
    time::{Duration, Instant},
};

use anyhow::{Context, bail};
use matching_client::Client;
use matching_ipc_schema::role;

use crate::{
    config::{Config, SimClock},
    scene::record_demo,
};

/// A running daemon, stopped (SIGTERM) when dropped.
pub struct Daemon {
    child: Child,
}

impl Daemon {
    /// Starts `matchingd run --config <path> [--record <file>]` from the binary at `exe`.
    pub fn start(exe: &Path, config_path: &Path, record: Option<&Path>) -> anyhow::Result<Self> {
        let mut command = Command::new(exe);
        command.args(["run", "--config"]).arg(config_path);
        if let Some(file) = record {
            command.arg("--record").arg(file);
        }
        let child = command.spawn().context("starting matchingd run")?;
        Ok(Self { child })
    }

    /// The supervisor's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(pid) = rustix::process::Pid::from_raw(self.child.id() as i32) {
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
        }
        let until = Instant::now() + Duration::from_secs(8);
        while Instant::now() < until {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits until every role in `roles` has sent a heartbeat.
pub fn wait_for_roles(client: &Client, roles: &[u32], timeout: Duration) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut seen = std::collections::BTreeSet::new();
    while started.elapsed() < timeout {
        for beat in client.status()? {
            seen.insert(beat.role);
        }
        if roles.iter().all(|r| seen.contains(r)) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bail!(
        "roles {:?} did not all report within {timeout:?} (seen {seen:?})",
        roles
    )
}

/// What an episode came to.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    /// The simulator's success predicate held.
    pub success: bool,
    /// Seconds until success (or the timeout).
    pub seconds: f64,
}

/// Pushes the expert demo of `config`'s task, runs episode `episode_id` and waits for the
/// simulator's success predicate (its heartbeat flag) or `timeout`.
pub fn run_episode(
    client: &mut Client,
    config: &Config,
    episode_id: u64,
    timeout: Duration,
) -> anyhow::Result<EpisodeOutcome> {
    run_episode_with_demos(client, config, episode_id, timeout, 1)
}

/// [`run_episode`] with `demos` expert demos: the first in the task's reference layout, the
/// others in other layouts of the same task set.
pub fn run_episode_with_demos(
    client: &mut Client,
    config: &Config,
    episode_id: u64,
    timeout: Duration,
    demos: usize,
) -> anyhow::Result<EpisodeOutcome> {
    let demo_ids = push_demos(client, config, episode_id, demos)?;
    run_episode_on(client, config, episode_id, &demo_ids, timeout)
}

/// Starts episode `episode_id` on the pushed demos `demo_ids`, waits for the simulator's
/// success predicate or `timeout` (simulated time with the lockstep clock) and stops it.
pub fn run_episode_on(
    client: &mut Client,
    config: &Config,
    episode_id: u64,
    demo_ids: &[u64],
    timeout: Duration,
) -> anyhow::Result<EpisodeOutcome> {
    client.start_episode(episode_id, demo_ids)?;
    let outcome = match config.sim.clock {
        SimClock::Realtime => wait_realtime(client, episode_id, timeout),
        SimClock::Lockstep => wait_lockstep(client, episode_id, timeout),
    };
    client.stop_episode(episode_id)?;
    outcome
}

/// Records and pushes `demos` expert demos of `config`'s task for episode `episode_id` (see
/// [`run_episode_with_demos`]); their ids, each acknowledged as persisted.
pub fn push_demos(
    client: &mut Client,
    config: &Config,
    episode_id: u64,
    demos: usize,
) -> anyhow::Result<Vec<u64>> {
    let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario)?;
    let renderer = matching_sim::scenario::renderer(&config.sim.scenario)?;
    let mut demo_ids = Vec::with_capacity(demos);
    for d in 0..demos.max(1) {
        let frames = record_demo(
            &scene.with_demo_layout(d as u64)?,
            &renderer,
            3,
            config.sim.scenario.labels,
        )?;
        // The first demo has the episode's id; further ones above 2³².
        let demo_id = episode_id + ((d as u64) << 32);
        let ack = client.push_demo(demo_id, &frames)?;
        tracing::info!(
            demo = demo_id,
            frames = ack.frames_received,
            "demo persisted"
        );
        demo_ids.push(demo_id);
    }
    Ok(demo_ids)
}

/// Waits for the simulator's success flag or `timeout` of the monotonic clock.
fn wait_realtime(
    client: &Client,
    episode_id: u64,
    timeout: Duration,
) -> anyhow::Result<EpisodeOutcome> {
    let started = Instant::now();
    let mut success = false;
    while started.elapsed() < timeout && !success {
        success = client
            .status()?
            .iter()
            .any(|b| b.role == role::SIM && b.flag == 1 && b.episode_id == episode_id);
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(EpisodeOutcome {
        success,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Waits until the lockstep simulator reports success within `timeout` of simulated time, or
/// that much simulated time has passed without it (the outcome and its time are the
/// simulator's, whatever the machine's load). Fails when simulated time stops advancing.
fn wait_lockstep(
    client: &Client,
    episode_id: u64,
    timeout: Duration,
) -> anyhow::Result<EpisodeOutcome> {
    let limit_ms = timeout.as_millis().min(u128::from(u32::MAX)) as u32;
    let mut progress = (0u32, Instant::now());
    loop {
        for b in client.status()? {
            if b.role != role::SIM || b.episode_id != episode_id {
                continue;
            }
            if b.flag == 1 && b.detail <= limit_ms {
                return Ok(EpisodeOutcome {
                    success: true,
                    seconds: f64::from(b.detail) * 1e-3,
                });
            }
            if b.detail >= limit_ms {
                return Ok(EpisodeOutcome {
                    success: false,
                    seconds: timeout.as_secs_f64(),
                });
            }
            if b.detail > progress.0 {
                progress = (b.detail, Instant::now());
            }
        }
        if progress.1.elapsed() > LOCKSTEP_STANDSTILL {
            bail!(
                "episode {episode_id}: the lockstep simulator's clock stood still at {} ms for {LOCKSTEP_STANDSTILL:?} (a role not answering)",
                progress.0
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// How long a lockstep episode's simulated clock may stand still before the episode is given
/// up on as an error (the simulator itself moves on after `lockstep::STALL_AFTER` without an
/// answer, so this only fires when it is gone).
const LOCKSTEP_STANDSTILL: Duration = Duration::from_secs(60);

/// Writes `config` to `<data-dir>/matchingd.toml` (created when missing), for the roles to
/// read; that file's path.
pub fn write_in_data_dir(config: &Config) -> anyhow::Result<std::path::PathBuf> {
    let dir = &config.data_dir;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let written = dir.join("matchingd.toml");
    std::fs::write(&written, toml_of(config)?)
        .with_context(|| format!("writing {}", written.display()))?;
    Ok(written)
}

/// Writes `config` to `<data-dir>/matchingd.toml`, starts this binary's `run` on it and waits
/// until the four simulator roles report.
pub fn start_on_sim(config: &Config, record: Option<&Path>) -> anyhow::Result<(Daemon, Client)> {
    let written = write_in_data_dir(config)?;
    let daemon = Daemon::start(&std::env::current_exe()?, &written, record)?;
    let client = Client::connect(&config.instance)?;
    wait_for_roles(
        &client,
        &[role::SIM, role::MATCHER, role::POLICY, role::PLANNER],
        Duration::from_secs(60),
    )?;
    Ok((daemon, client))
}

/// The `demo` command.
pub fn run(config_path: Option<PathBuf>, out: PathBuf, timeout: Duration) -> anyhow::Result<bool> {
    let mut config = match &config_path {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    config.instance = format!("demo-{}", std::process::id());
    config.data_dir = out.clone();
    let recording = out.join("episode.mcap");
    // A re-run replaces the previous run's recording in its own output folder (the recorder
    // refuses to overwrite a file).
    match std::fs::remove_file(&recording) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| {
                format!("removing the previous recording {}", recording.display())
            });
        }
        _ => {}
    }
    let (daemon, mut client) = start_on_sim(&config, Some(&recording))?;
    let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario)?;
    println!(
        "task: {} with {} (demo in the reference layout, episode in {})",
        scene.spec.family,
        scene
            .spec
            .objects
            .iter()
            .map(|o| o.category.name())
            .collect::<Vec<_>>()
            .join(" and "),
        config.sim.scenario.layout
    );
    let outcome = run_episode(&mut client, &config, 1, timeout)?;
    drop(daemon);
    println!(
        "episode 1: {} after {:.1} s",
        if outcome.success {
            "SUCCESS"
        } else {
            "FAILED (timeout)"
        },
        outcome.seconds
    );
    println!(
        "demo (as pushed, opens in Foxglove): {}",
        crate::demo_store::demo_path(&out.join("demos"), 1).display()
    );
    println!("recording (open in Foxglove): {}", recording.display());
    Ok(outcome.success)
}

/// The config spelling of a split.
/// The TOML text of a config (what [`Config::parse`] reads back).
pub fn toml_of(config: &Config) -> anyhow::Result<String> {
    toml::to_string(config).map_err(|e| anyhow::anyhow!("writing the config as TOML: {e}"))
}
