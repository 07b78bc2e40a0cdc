//! `matchingd bench-faults`: the fault-injection benchmark. Each run is one episode on the
//! simulator through a daemon of its own, on the real-time clock as deployed. In a faulted run
//! one role is killed (SIGKILL) or stopped (SIGSTOP: the supervisor finds it silent after its
//! heartbeat timeout, kills and restarts it) at a uniformly random moment of the episode, or
//! the supervisor itself is killed — its roles must stop, and the daemon started again on the
//! same data dir must serve an episode on the demo acknowledged before. Faulted runs use the
//! task seeds of the runs without a fault, so the success rates compare.
//!
//! Per run: the restart time (the faulted process's end, seen in `/proc`, to the first
//! heartbeat of its successor; for the supervisor, to every role beating again), the outcome,
//! commands the simulator received past their deadline (its `late` drops), setpoint jumps (a
//! commanded velocity change between two controller periods above the planner's acceleration
//! limit, or a command after a gap away from the measured pose by more than a period of motion)
//! and demos lost (an acknowledged demo that no longer reads back).

use std::{
    collections::BTreeMap,
    path::PathBuf,
    time::{Duration, Instant},
};

use anyhow::Context;
use iceoryx2::port::subscriber::Subscriber;
use matching_client::{Client, services::Svc};
use matching_geometry::pose::{Vec3, pose_from_array};
use matching_ipc_schema::{ArmCommand, RobotState, drop_reason, role};

use crate::{
    config::{Config, PolicyKind, Role, SimClock},
    demo_cmd::{Daemon, push_demos, start_on_sim},
    demo_store::{demo_path, read_demo},
    eval_cmd::{EvalOptions, Level, SeedRange, episode_config, wilson_interval},
    status_cmd::running,
};

/// What a run faults.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum FaultTarget {
    /// The simulator role (its world is reset: the daemon ends the episode).
    Sim,
    /// The matcher role.
    Matcher,
    /// The policy role.
    Policy,
    /// The planner role.
    Planner,
    /// The supervisor (`matchingd run`) itself; only killed.
    Supervisor,
}

impl FaultTarget {
    /// The role, `None` for the supervisor.
    fn role(self) -> Option<Role> {
        match self {
            Self::Sim => Some(Role::Sim),
            Self::Matcher => Some(Role::Matcher),
            Self::Policy => Some(Role::Policy),
            Self::Planner => Some(Role::Planner),
            Self::Supervisor => None,
        }
    }

    fn name(self) -> &'static str {
        self.role().map_or("supervisor", Role::name)
    }
}

/// How a run faults its target.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum FaultSignal {
    /// SIGKILL.
    Kill,
    /// SIGSTOP, left stopped: the supervisor's heartbeat timeout finds it.
    Stop,
}

impl FaultSignal {
    fn signal(self) -> rustix::process::Signal {
        match self {
            Self::Kill => rustix::process::Signal::KILL,
            Self::Stop => rustix::process::Signal::STOP,
        }
    }
}

/// The `bench-faults` command's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct FaultOptions {
    /// What to fault, comma-separated: sim, matcher, policy, planner, supervisor.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "sim,matcher,policy,planner,supervisor"
    )]
    pub targets: Vec<FaultTarget>,
    /// Signals, comma-separated: kill (SIGKILL), stop (SIGSTOP, held past the heartbeat
    /// timeout). The supervisor is only killed.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "kill,stop")]
    pub signals: Vec<FaultSignal>,
    /// Episodes per target and signal, and without a fault (task seeds `first`, `first + 1`, …
    /// of the seed range). A faulted episode that succeeds before its fault comes is run
    /// again with the fault earlier (up to three attempts), so each fault counts its episodes.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// The level.
    #[arg(long, value_enum, default_value = "layout-easy")]
    pub level: Level,
    /// The seed range.
    #[arg(long, value_enum, default_value = "validation")]
    pub seeds: SeedRange,
    /// The policy (default: the base config's `policy.kind`).
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// Seconds an episode may take, wall time.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
    /// The fault comes at a uniformly random moment of the episode: between 10 % and 90 % of
    /// the time the same episode took to succeed without a fault, or, where it did not, from
    /// 0.5 s to this many seconds after the start.
    #[arg(long, default_value_t = 6.0)]
    pub window_s: f64,
    /// Seed of the fault moments.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A base config file (default: the embedded default).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the results go (`faults.md`, `faults.json`, and each run's data dir).
    #[arg(long, default_value = "out/faults")]
    pub out: PathBuf,
}

/// One run's outcome.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FaultRun {
    /// The faulted target and signal; `None` for a run without a fault.
    pub fault: Option<(FaultTarget, FaultSignal)>,
    /// The episode index (its task seed is the range's first plus it).
    pub episode: usize,
    /// The task seed.
    pub task_seed: u64,
    /// The attempt at this fault and episode: 0, then 1, … where the episode succeeded
    /// before the fault came and was run again with the fault earlier.
    #[serde(default)]
    pub attempt: usize,
    /// Seconds from the episode's start to the fault; `None` when the episode succeeded first
    /// (the run is then not counted as faulted).
    pub fault_after_s: Option<f64>,
    /// Seconds from the faulted process's end to its successor's first heartbeat (every role's
    /// for the supervisor); `None` when it did not come before the run ended.
    pub restart_s: Option<f64>,
    /// Whether the task succeeded (for the supervisor: the episode the daemon started again
    /// serves on the demo acknowledged before the kill).
    pub success: bool,
    /// Seconds from the episode's start to its success, or to the timeout.
    pub seconds: f64,
    /// Whether the daemon ended the episode itself (the matcher left it without a stop).
    pub ended_by_daemon: bool,
    /// Commands the simulator received past their deadline.
    pub late_commands: u64,
    /// Setpoint jumps (see the module's doc).
    pub setpoint_jumps: usize,
    /// The largest commanded acceleration, m/s².
    pub max_acceleration_m_s2: f32,
    /// Acknowledged demos that no longer read back after the fault.
    pub demos_lost: usize,
}

/// The id of every run's episode (one daemon per run); the episode the supervisor-kill run
/// starts on the daemon started again.
const EPISODE_ID: u64 = 1;
const EPISODE_AFTER_RESTART: u64 = 2;

/// Attempts at a faulted run whose episode keeps succeeding before its fault comes; each
/// attempt after the first draws its moment within the time the attempt before took.
const MAX_ATTEMPTS: usize = 3;

/// Runs the benchmark: the runs without a fault, then each target and signal; writes
/// `faults.md` and `faults.json` and prints the table.
pub fn run(options: &FaultOptions) -> anyhow::Result<Vec<FaultRun>> {
    let base = match &options.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let eval = EvalOptions {
        level: options.level,
        seeds: options.seeds,
        policy: options.policy,
        clock: SimClock::Realtime,
        out: options.out.clone(),
        ..EvalOptions::defaults()?
    };
    let mut faults: Vec<Option<(FaultTarget, FaultSignal)>> = vec![None];
    for &target in &options.targets {
        for &signal in &options.signals {
            if target != FaultTarget::Supervisor || signal == FaultSignal::Kill {
                faults.push(Some((target, signal)));
            }
        }
    }
    let mut moments = matching_sim::rng::SimRng::new(options.seed);
    let bar = crate::progress::bar((faults.len() * options.episodes) as u64, "runs");
    let mut runs = Vec::new();
    // Each run is appended to runs.jsonl as it ends; started again, the benchmark reuses the
    // runs recorded there (same options and seed: the same fault moments).
    std::fs::create_dir_all(&options.out)?;
    let journal_path = options.out.join("runs.jsonl");
    let recorded: Vec<FaultRun> = std::fs::read_to_string(&journal_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let mut journal = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&journal_path)
        .with_context(|| format!("opening {}", journal_path.display()))?;
    for fault in faults {
        for episode in 0..options.episodes {
            let unfaulted = runs
                .iter()
                .find(|r: &&FaultRun| r.fault.is_none() && r.episode == episode && r.success)
                .map(|r| r.seconds);
            let mut window =
                unfaulted.map_or((0.5, options.window_s.max(0.6)), |s| (0.1 * s, 0.9 * s));
            bar.inc(1);
            for attempt in 0..MAX_ATTEMPTS {
                let (lo, hi) = window;
                let after = Duration::from_secs_f64(f64::from(moments.range(lo as f32, hi as f32)));
                let run = match recorded
                    .iter()
                    .find(|r| r.fault == fault && r.episode == episode && r.attempt == attempt)
                {
                    Some(done) => done.clone(),
                    None => {
                        let mut config = episode_config(&base, &eval, episode);
                        config.instance = format!("faults-{}-{}", std::process::id(), runs.len());
                        config.data_dir =
                            options.out.join("runs").join(format!("{:04}", runs.len()));
                        config.validate()?;
                        let mut run = run_one(&config, episode, fault, after, options.timeout_s)
                            .with_context(|| format!("episode {episode} with fault {fault:?}"))?;
                        run.attempt = attempt;
                        bar.set_message(format!(
                            "{}: {}",
                            fault.map_or("no fault", |(t, _)| t.name()),
                            if run.success { "success" } else { "failure" }
                        ));
                        use std::io::Write;
                        writeln!(journal, "{}", serde_json::to_string(&run)?)?;
                        run
                    }
                };
                let again = fault.is_some() && run.fault_after_s.is_none();
                window = (0.1 * run.seconds, 0.9 * run.seconds);
                runs.push(run);
                if !again {
                    break;
                }
            }
        }
    }
    bar.finish();
    let md = table(&runs);
    std::fs::write(options.out.join("faults.md"), &md)?;
    std::fs::write(
        options.out.join("faults.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "commit": crate::eval_cmd::BUILD_COMMIT,
            "level": options.level,
            "seeds": options.seeds,
            "policy": options.policy.unwrap_or(base.policy.kind).to_string(),
            "timeout_s": options.timeout_s,
            "runs": runs,
        }))?,
    )?;
    println!("{md}\nresults: {}", options.out.join("faults.md").display());
    Ok(runs)
}

/// One run: a daemon on `config`, the expert demo pushed, the episode started and `fault`
/// injected `after` its start.
fn run_one(
    config: &Config,
    episode: usize,
    fault: Option<(FaultTarget, FaultSignal)>,
    after: Duration,
    timeout_s: u64,
) -> anyhow::Result<FaultRun> {
    let (mut daemon, mut client) = start_on_sim(config, None)?;
    let demo_ids = push_demos(&mut client, config, EPISODE_ID, 1)?;
    let mut watch = Watch::new(&client, config)?;
    client.start_episode(EPISODE_ID, &demo_ids)?;
    let started = Instant::now();
    let timeout = Duration::from_secs(timeout_s);
    let mut run = FaultRun {
        fault,
        episode,
        task_seed: config.sim.scenario.task_seed,
        attempt: 0,
        fault_after_s: None,
        restart_s: None,
        success: false,
        seconds: 0.0,
        ended_by_daemon: false,
        late_commands: 0,
        setpoint_jumps: 0,
        max_acceleration_m_s2: 0.0,
        demos_lost: 0,
    };
    let mut faulted: Option<Faulted> = None;
    let mut injected = false;
    let mut episode_id = EPISODE_ID;
    // Until success or the daemon ends the episode (a restarted simulator), and, once a role is
    // faulted, until its successor beats (a stopped role is only found after the heartbeat
    // timeout, perhaps after the task succeeded).
    let settled = |f: &Option<Faulted>| f.as_ref().is_none_or(|f| f.restart_s.is_some());
    while started.elapsed() < timeout
        && !((run.success || watch.ended_by_daemon) && settled(&faulted))
    {
        watch.poll(&client, episode_id)?;
        run.success = watch.success;
        if let Some(f) = &mut faulted {
            f.follow(&watch);
        }
        match fault {
            Some((target, signal)) if !injected && started.elapsed() >= after => {
                injected = true;
                run.fault_after_s = Some(started.elapsed().as_secs_f64());
                if let Some(role) = target.role() {
                    let pid = *watch
                        .pids
                        .get(&role.code())
                        .context("no heartbeat of the role")?;
                    signal_pid(pid, signal)?;
                    faulted = Some(Faulted::new(role.code(), pid));
                } else {
                    let roles: Vec<u32> = watch.pids.values().copied().collect();
                    let started_again = Instant::now();
                    (daemon, client) = kill_supervisor_and_start_again(daemon, &roles, config)?;
                    run.restart_s = Some(started_again.elapsed().as_secs_f64());
                    watch.reconnect(&client)?;
                    episode_id = EPISODE_AFTER_RESTART;
                    client.start_episode(episode_id, &demo_ids)?;
                }
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    run.seconds = started.elapsed().as_secs_f64();
    if let Some(f) = &faulted {
        run.restart_s = f.restart_s;
        f.release();
    }
    run.ended_by_daemon = watch.ended_by_daemon;
    run.late_commands = watch.late_commands();
    (run.setpoint_jumps, run.max_acceleration_m_s2) = watch.setpoint_jumps();
    run.demos_lost = demo_ids
        .iter()
        .filter(|id| read_demo(&demo_path(&config.data_dir.join("demos"), **id)).is_err())
        .count();
    let _ = client.stop_episode(episode_id);
    drop(daemon);
    Ok(run)
}

/// Kills the supervisor of `daemon` without stopping its roles (`roles`, their pids), waits
/// for them to stop, and starts the daemon again on the same config and data dir.
fn kill_supervisor_and_start_again(
    daemon: Daemon,
    roles: &[u32],
    config: &Config,
) -> anyhow::Result<(Daemon, Client)> {
    signal_pid(daemon.pid(), FaultSignal::Kill)?;
    wait_until(Duration::from_secs(10), || {
        roles.iter().all(|p| !running(*p))
    })
    .context("the roles outlived their killed supervisor")?;
    drop(daemon);
    start_on_sim(config, None)
}

/// Sends `signal` to process `pid`.
fn signal_pid(pid: u32, signal: FaultSignal) -> anyhow::Result<()> {
    let pid = i32::try_from(pid)
        .ok()
        .and_then(rustix::process::Pid::from_raw)
        .context("not a process id")?;
    rustix::process::kill_process(pid, signal.signal()).context("sending the fault's signal")
}

/// Waits up to `limit` for `done`.
fn wait_until(limit: Duration, mut done: impl FnMut() -> bool) -> anyhow::Result<()> {
    let started = Instant::now();
    while !done() {
        anyhow::ensure!(started.elapsed() < limit, "not within {limit:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// A faulted role: when its process ended and when a successor beat.
struct Faulted {
    role: u32,
    pid: u32,
    ended: Option<Instant>,
    restart_s: Option<f64>,
}

impl Faulted {
    fn new(role: u32, pid: u32) -> Self {
        Self {
            role,
            pid,
            ended: None,
            restart_s: None,
        }
    }

    fn follow(&mut self, watch: &Watch) {
        if self.restart_s.is_some() {
            return;
        }
        if self.ended.is_none() && !running(self.pid) {
            self.ended = Some(Instant::now());
        }
        if let (Some(ended), Some(&pid)) = (self.ended, watch.pids.get(&self.role))
            && pid != self.pid
        {
            self.restart_s = Some(ended.elapsed().as_secs_f64());
        }
    }

    /// A stopped process the supervisor did not end is killed, not left behind.
    fn release(&self) {
        if self.pid != 0 && running(self.pid) {
            let _ = signal_pid(self.pid, FaultSignal::Kill);
        }
    }
}

/// The check of commanded setpoints (see the module's doc).
struct SetpointCheck {
    /// The newest measured gripper position.
    measured: Option<Vec3>,
    /// The last two commands: sequence number and commanded position.
    recent: Vec<(u64, Vec3)>,
    jumps: usize,
    max_acceleration: f32,
    period_nanos: u64,
    max_acceleration_m_s2: f32,
    max_speed_m_s: f32,
}

impl SetpointCheck {
    fn new(config: &Config) -> Self {
        Self {
            measured: None,
            recent: Vec::with_capacity(3),
            jumps: 0,
            max_acceleration: 0.0,
            period_nanos: (1e9 / config.planner.controller_hz) as u64,
            max_acceleration_m_s2: config.planner.max_acceleration_m_s2,
            max_speed_m_s: config.planner.max_speed_m_s,
        }
    }

    /// One command, the planner's `sequence`-th, commanding `p`. The planner steps its
    /// setpoints by one controller period per command, whatever the jitter of its ticks, so
    /// the command is checked against the two before it at a period per sequence number; the
    /// first one, one after a gap of more than three, and one from a restarted planner
    /// (its sequence starts again) are checked against the measured pose instead.
    fn command(&mut self, sequence: u64, p: Vec3) {
        let period = self.period_nanos as f32 * 1e-9;
        let gap = self
            .recent
            .last()
            .is_none_or(|(last, _)| sequence <= *last || sequence - *last > 3);
        if gap {
            self.recent.clear();
            if let Some(m) = self.measured
                && (p - m).length() > self.max_speed_m_s * period * 2.0 + 2e-3
            {
                self.jumps += 1;
                tracing::warn!(
                    sequence,
                    commanded = ?p,
                    measured = ?m,
                    "setpoint jump: a command after a gap away from the measured pose"
                );
            }
        } else if let [(s0, p0), (s1, p1)] = self.recent[..] {
            let dt1 = (s1 - s0) as f32 * period;
            let dt2 = (sequence - s1) as f32 * period;
            let dv = ((p - p1) / dt2 - (p1 - p0) / dt1).length();
            let dt = 0.5 * (dt1 + dt2);
            self.max_acceleration = self.max_acceleration.max(dv / dt);
            if dv / dt > self.max_acceleration_m_s2 * 1.01 {
                tracing::debug!(
                    sequence,
                    positions = ?[p0, p1, p],
                    acceleration_m_s2 = dv / dt,
                    "commanded acceleration above the limit"
                );
            }
            // The planner's own bound (its controller's property test): a·dt + 2 mm/s.
            if dv > self.max_acceleration_m_s2 * dt + 2e-3 {
                self.jumps += 1;
                tracing::warn!(
                    sequence,
                    previous = ?[s0, s1],
                    positions = ?[p0, p1, p],
                    acceleration_m_s2 = dv / dt,
                    "setpoint jump: a velocity change above the acceleration limit"
                );
            }
            self.recent.remove(0);
        }
        self.recent.push((sequence, p));
    }

    /// Starts over: the next command (a new episode's first, after the simulator put the arm
    /// back) is checked against the measured pose, not against the commands before it.
    fn start_over(&mut self) {
        self.recent.clear();
    }
}

/// What a run watches: heartbeats, arm commands and robot states (also the soak benchmark's).
pub(crate) struct Watch {
    commands: Subscriber<Svc, ArmCommand, ()>,
    states: Subscriber<Svc, RobotState, ()>,
    /// The newest pid of each role.
    pub(crate) pids: BTreeMap<u32, u32>,
    /// The most restarts each role reported.
    pub(crate) restarts: BTreeMap<u32, u32>,
    /// The most `late` drops each simulator process reported.
    late_by_sim: BTreeMap<u32, u32>,
    /// The episode's success predicate held.
    pub(crate) success: bool,
    ended_by_daemon: bool,
    matcher_joined: bool,
    setpoints: SetpointCheck,
}

impl Watch {
    pub(crate) fn new(client: &Client, config: &Config) -> anyhow::Result<Self> {
        Ok(Self {
            commands: client.arm_commands()?,
            states: client.robot_states()?,
            pids: BTreeMap::new(),
            restarts: BTreeMap::new(),
            late_by_sim: BTreeMap::new(),
            success: false,
            ended_by_daemon: false,
            matcher_joined: false,
            setpoints: SetpointCheck::new(config),
        })
    }

    /// Commands the simulator processes received past their deadline.
    pub(crate) fn late_commands(&self) -> u64 {
        self.late_by_sim.values().map(|n| u64::from(*n)).sum()
    }

    /// Setpoint jumps so far and the largest commanded acceleration, m/s².
    pub(crate) fn setpoint_jumps(&self) -> (usize, f32) {
        (self.setpoints.jumps, self.setpoints.max_acceleration)
    }

    /// Subscribes again through `client` (a daemon started again), keeping the counts so far:
    /// late commands and setpoint jumps before the restart stay counted.
    pub(crate) fn reconnect(&mut self, client: &Client) -> anyhow::Result<()> {
        self.commands = client.arm_commands()?;
        self.states = client.robot_states()?;
        self.pids.clear();
        self.setpoints.measured = None;
        self.next_episode();
        Ok(())
    }

    /// Forgets the last episode's outcome and commands, for the next one.
    pub(crate) fn next_episode(&mut self) {
        self.setpoints.start_over();
        self.success = false;
        self.ended_by_daemon = false;
        self.matcher_joined = false;
    }

    /// Takes in what arrived since the last call, for episode `episode_id`.
    pub(crate) fn poll(&mut self, client: &Client, episode_id: u64) -> anyhow::Result<()> {
        for beat in client.status()? {
            self.pids.insert(beat.role, beat.pid);
            let restarts = self.restarts.entry(beat.role).or_default();
            *restarts = (*restarts).max(beat.restarts);
            match beat.role {
                role::SIM => {
                    let late = beat.dropped_by_reason[drop_reason::LATE];
                    let seen = self.late_by_sim.entry(beat.pid).or_default();
                    *seen = (*seen).max(late);
                    self.success |= beat.episode_id == episode_id && beat.flag == 1;
                }
                role::MATCHER if beat.episode_id == episode_id => self.matcher_joined = true,
                role::MATCHER if self.matcher_joined && beat.episode_id == 0 => {
                    self.ended_by_daemon = true;
                }
                _ => {}
            }
        }
        while let Some(state) = self.states.receive()? {
            self.setpoints.measured =
                Some(pose_from_array(&state.payload().world_from_gripper).translation);
        }
        while let Some(command) = self.commands.receive()? {
            let c = command.payload();
            if c.episode_id == episode_id {
                self.setpoints.command(
                    c.header.sequence,
                    pose_from_array(&c.world_from_gripper).translation,
                );
            }
        }
        Ok(())
    }
}

/// The benchmark's table: one row per fault (and one without), over the runs the fault came
/// in (not those that succeeded before it), with the figures the issue asks for.
fn table(runs: &[FaultRun]) -> String {
    let mut groups: BTreeMap<Option<(FaultTarget, FaultSignal)>, Vec<&FaultRun>> = BTreeMap::new();
    for r in runs
        .iter()
        .filter(|r| r.fault.is_none() || r.fault_after_s.is_some())
    {
        groups.entry(r.fault).or_default().push(r);
    }
    let baseline = groups.get(&None).map(|g| rate(g));
    let mut md = String::from(
        "| fault | runs | restart p50 / p99 / max (s) | succeeded | vs no fault | ended by the daemon | late commands | setpoint jumps | max accel (m/s²) | demos lost |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (fault, group) in &groups {
        let mut restarts: Vec<f64> = group.iter().filter_map(|r| r.restart_s).collect();
        restarts.sort_by(f64::total_cmp);
        // Nearest rank.
        let q = |p: f64| {
            let rank = ((restarts.len() as f64 * p).ceil() as usize).max(1);
            restarts
                .get(rank - 1)
                .map_or("–".to_owned(), |s| format!("{s:.2}"))
        };
        let n = group.len();
        let ok = group.iter().filter(|r| r.success).count();
        let (lo, hi) = wilson_interval(ok, n);
        let versus = match (fault, baseline) {
            (Some(_), Some(b)) if b > 0.0 => format!("{:.0} %", 100.0 * rate(group) / b),
            _ => "–".to_owned(),
        };
        let name = fault.map_or("none".to_owned(), |(t, s)| {
            format!("{} {}", t.name(), format!("{s:?}").to_lowercase())
        });
        md.push_str(&format!(
            "| {name} | {n} | {} / {} / {} ({} of {n}) | {ok}/{n} ({:.0}–{:.0} %) | {versus} | {} | {} | {} | {:.2} | {} |\n",
            q(0.5),
            q(0.99),
            q(1.0),
            restarts.len(),
            100.0 * lo,
            100.0 * hi,
            group.iter().filter(|r| r.ended_by_daemon).count(),
            group.iter().map(|r| r.late_commands).sum::<u64>(),
            group.iter().map(|r| r.setpoint_jumps).sum::<usize>(),
            group.iter().map(|r| r.max_acceleration_m_s2).fold(0.0, f32::max),
            group.iter().map(|r| r.demos_lost).sum::<usize>(),
        ));
    }
    let unfaulted = runs
        .iter()
        .filter(|r| r.fault.is_some() && r.fault_after_s.is_none())
        .count();
    if unfaulted > 0 {
        md.push_str(&format!(
            "\n{unfaulted} attempt(s) succeeded before their fault came and are not counted \
             (each was run again with its fault earlier, up to {MAX_ATTEMPTS} attempts).\n"
        ));
    }
    md
}

/// The share of `runs` that succeeded.
fn rate(runs: &[&FaultRun]) -> f64 {
    runs.iter().filter(|r| r.success).count() as f64 / runs.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default planner's check of commands 1, 2, … at positions `xs` (m) along x.
    fn run_check(xs: &[f32], measured: Option<Vec3>) -> SetpointCheck {
        let mut check = SetpointCheck::new(&Config::default());
        check.measured = measured;
        for (k, x) in xs.iter().enumerate() {
            check.command(k as u64 + 1, Vec3::new(*x, 0.0, 0.3));
        }
        check
    }

    #[test]
    fn setpoints_within_the_acceleration_limit_pass_and_a_jump_is_counted() {
        // 100 Hz, 2 m/s²: from rest, 1 m/s² for 20 periods, then cruising.
        let dt = 0.01f32;
        let mut xs = Vec::new();
        let (mut x, mut v) = (0.0f32, 0.0f32);
        for k in 0..40 {
            if k < 20 {
                v += 1.0 * dt;
            }
            x += v * dt;
            xs.push(x);
        }
        let smooth = run_check(&xs, Some(Vec3::new(0.0, 0.0, 0.3)));
        assert_eq!(smooth.jumps, 0);
        assert!(
            (0.9..1.1).contains(&smooth.max_acceleration),
            "{}",
            smooth.max_acceleration
        );
        // A setpoint 5 mm off the line: velocity changes of 0.5–1 m/s in each of the three
        // periods around it.
        xs[30] += 5e-3;
        assert_eq!(run_check(&xs, Some(Vec3::new(0.0, 0.0, 0.3))).jumps, 3);
    }

    #[test]
    fn a_command_after_a_gap_must_start_at_the_measured_pose() {
        let mut check = run_check(&[0.1, 0.1, 0.1], Some(Vec3::new(0.1, 0.0, 0.3)));
        assert_eq!(check.jumps, 0);
        // A restarted planner (its sequence starts again): 1 mm from the measured pose passes;
        // after a gap of five commands, 5 cm does not.
        check.measured = Some(Vec3::new(0.101, 0.0, 0.3));
        check.command(1, Vec3::new(0.1, 0.0, 0.3));
        assert_eq!(check.jumps, 0);
        check.command(6, Vec3::new(0.15, 0.0, 0.3));
        assert_eq!(check.jumps, 1);
    }

    #[test]
    fn a_new_episode_starts_at_the_measured_pose_not_where_the_last_one_ended() {
        // The last episode ended at x = 0.1; the simulator put the arm back at x = 0.4, and
        // the next episode's commands (their sequence numbers running on) start there.
        let next_episode = |start_over: bool| {
            let mut check = run_check(&[0.1, 0.1, 0.1], Some(Vec3::new(0.1, 0.0, 0.3)));
            if start_over {
                check.start_over();
            }
            check.measured = Some(Vec3::new(0.4, 0.0, 0.3));
            for sequence in 4..7 {
                check.command(sequence, Vec3::new(0.4, 0.0, 0.3));
            }
            check.jumps
        };
        assert_eq!(next_episode(true), 0);
        assert!(next_episode(false) > 0);
    }

    #[test]
    fn the_table_compares_each_fault_with_the_runs_without_one() {
        let run = |fault: Option<_>, success, restart_s| FaultRun {
            fault,
            episode: 0,
            task_seed: 1,
            attempt: 0,
            fault_after_s: fault.map(|_| 2.0),
            restart_s,
            success,
            seconds: 5.0,
            ended_by_daemon: false,
            late_commands: 0,
            setpoint_jumps: 0,
            max_acceleration_m_s2: 1.0,
            demos_lost: 0,
        };
        let kill = Some((FaultTarget::Policy, FaultSignal::Kill));
        let md = table(&[
            run(None, true, None),
            run(None, true, None),
            run(kill, true, Some(0.4)),
            run(kill, false, Some(0.6)),
            FaultRun {
                fault_after_s: None,
                ..run(kill, true, None)
            },
        ]);
        let row = md.lines().find(|l| l.starts_with("| policy kill")).unwrap();
        assert!(row.contains("| 1/2 ("), "{row}");
        assert!(row.contains("| 50 % |"), "{row}");
        assert!(row.contains("0.40 / 0.60 / 0.60 (2 of 2)"), "{row}");
        assert!(
            md.contains("1 attempt(s) succeeded before their fault came"),
            "{md}"
        );
    }
}
