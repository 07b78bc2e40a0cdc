//! `matchingd`: the MatchingPolicy runtime and its tools.

mod dataset_cmd;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// The MatchingPolicy runtime: learn a manipulation task from one or two demonstrations and perform
/// it in a new scene.
#[derive(Debug, Parser)]
#[command(
    name = "matchingd",
    version,
    about,
    after_help = "Exit status: 0 done; 1 an error (printed on stderr); 2 a command-line error; \
                  3 no daemon answered (status); 4 the task did not succeed (demo)."
)]
struct Cli {
    /// More log output: -v debug (with each stage's time per message), -vv trace. RUST_LOG,
    /// when set, overrides both flags.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Less log output: -q warnings and errors, -qq errors only.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    quiet: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The embedded default end to end: daemon on the simulator, an expert demo, an episode in a
    /// new layout; prints whether the task succeeded.
    Demo {
        /// A config file (default: the embedded default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the demo, its recording and the config go.
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Give up on the episode after this many seconds.
        #[arg(long, default_value_t = 90)]
        timeout_s: u64,
    },
    /// Run the daemon: the supervisor and its roles.
    Run {
        /// The config file (default: /etc/matchingd/matchingd.toml when it exists, else the
        /// embedded default with its data under the user's state directory).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Record point clouds, images, calibrations, transforms and arm commands to this MCAP
        /// file (Foxglove's schemas).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Latency of the running pipeline (per stage, from capture time) over a grid of camera rates,
    /// camera counts and second-core load; prints a table and writes JSON.
    BenchPipeline {
        /// Seconds per grid cell.
        #[arg(long, default_value_t = 20)]
        seconds: u64,
        /// Where the JSON and the runs' data go.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
        /// Only 30 Hz (4 cells instead of 12).
        #[arg(long)]
        quick: bool,
    },
    /// Fault injection: episodes in which one role is killed (SIGKILL) or stopped (SIGSTOP) at
    /// a random moment, or the supervisor is killed and started again, beside the same episodes
    /// without a fault; prints restart times, outcomes, late commands, setpoint jumps and demos
    /// lost, and writes them as Markdown and JSON.
    BenchFaults(matchingd::fault_cmd::FaultOptions),
    /// The long run: one recording daemon runs episodes back to back (a new demo every few
    /// minutes) while the memory and open files of every process are sampled; prints their
    /// slopes after the warm-up, restarts, late commands and setpoint jumps, and writes
    /// Markdown and JSON.
    BenchSoak(matchingd::soak_cmd::SoakOptions),
    /// The arm-command stream at a high controller rate under the full pipeline (joint mode with
    /// the bundled arm): deadline misses, missed ticks and jitter; prints them and writes JSON.
    BenchStream {
        /// Controller rate, Hz.
        #[arg(long, default_value_t = 500.0)]
        hz: f64,
        /// How long, seconds.
        #[arg(long, default_value_t = 600)]
        seconds: u64,
        /// The planner's real-time priority (0: the normal scheduler).
        #[arg(long, default_value_t = 0)]
        realtime_priority: u8,
        /// Where the JSON and the run's data go.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
    },
    /// The RGB-D correspondence path on simulator renders: episode-start matching, the whole
    /// episode start and per-frame tracking, two-stage against naive; prints a table and writes
    /// JSON.
    BenchCorrespond {
        /// Tasks (task seeds of the embedded default) to run.
        #[arg(long, default_value_t = 5)]
        tasks: u64,
        /// Where the JSON goes.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
    },
    /// The running daemon's roles: pid, restarts, episode, messages processed and dropped (by
    /// reason), the age of each role's last heartbeat and of the last arm command. Exits 3 when
    /// no role answers.
    Status {
        /// The daemon's config file (default: as `run` chooses it).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// The hand–eye check of the camera calibration: on the running daemon's scene frames (the
    /// gripper in free space, in every camera's view), whether each camera sees the gripper
    /// where the robot state puts it. Exits 4 when a camera is off.
    HandEye {
        /// The daemon's config file (default: as `run` chooses it).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Scene frames to check.
        #[arg(long, default_value_t = 10)]
        frames: usize,
        /// Seconds to wait for them.
        #[arg(long, default_value_t = 20)]
        timeout_s: u64,
    },
    /// Prints the effective config (as `run` would read it) as TOML: every key under its doc
    /// line, with its default where the value differs.
    Config {
        /// The config file (default: as `run` chooses it).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Stops a daemon started with `matchingd run` (SIGTERM to its supervisor, whose pid is in
    /// the config's data-dir), and waits for it to end.
    Stop {
        /// The daemon's config file (default: as `run` chooses it).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seconds to wait for it to end.
        #[arg(long, default_value_t = 15)]
        timeout_s: u64,
    },
    /// Run one role (the supervisor starts these).
    Role {
        /// The role.
        #[arg(value_enum)]
        name: matchingd::config::Role,
        /// The config file.
        #[arg(long)]
        config: PathBuf,
    },
    /// Closed-loop evaluation at one of the paper's levels, every episode through the real
    /// daemon; writes results.md, results.json and results.svg.
    Eval(matchingd::eval_cmd::EvalOptions),
    /// MatchingEngine: generate and inspect synthetic datasets.
    Dataset {
        #[command(subcommand)]
        command: dataset_cmd::DatasetCommand,
    },
    /// Write the manual pages (roff: matchingd(1) and one per command, matchingd-run(1), …)
    /// into a folder; the package ships them from deploy/man.
    #[command(hide = true)]
    Man {
        /// The folder.
        #[arg(long, default_value = "deploy/man")]
        out: PathBuf,
    },
}

/// Writes the manual pages into `out`, from the command line's definition.
fn write_man_pages(out: &std::path::Path) -> anyhow::Result<()> {
    use anyhow::Context;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    clap_mangen::generate_to(<Cli as clap::CommandFactory>::command(), out)
        .with_context(|| format!("writing the manual pages into {}", out.display()))
}

/// How a command ended, as its exit status.
enum Outcome {
    /// Done (0).
    Done,
    /// The command ran but the task did not succeed (`demo`) or a camera failed the check
    /// (`hand-eye`), 4.
    TaskFailed,
    /// No daemon answered (`status`), 3.
    NotRunning,
}

/// The exit status of an error (bad config, I/O, a role that failed), printed on stderr. Clap
/// exits 2 on a command-line error.
const EXIT_ERROR: u8 = 1;

/// The config of a command given its `--config` ([`matchingd::config::Config::resolve`]).
fn config_of(
    explicit: Option<&std::path::Path>,
) -> anyhow::Result<(matchingd::config::Config, matchingd::config::ConfigSource)> {
    matchingd::config::Config::resolve(
        explicit,
        std::path::Path::new(matchingd::config::SYSTEM_CONFIG),
    )
}

/// `matchingd run`: the supervisor on the resolved config. The embedded default is written to
/// `<data-dir>/matchingd.toml` first, for the roles to read.
fn run_daemon(explicit: Option<PathBuf>, record: Option<PathBuf>) -> anyhow::Result<()> {
    let (config, source) = config_of(explicit.as_deref())?;
    let path = match source {
        matchingd::config::ConfigSource::File(path) => path,
        matchingd::config::ConfigSource::Embedded => {
            let path = matchingd::demo_cmd::write_in_data_dir(&config)?;
            tracing::info!(
                "no config file (no --config, no {}): the embedded default, data in {}",
                matchingd::config::SYSTEM_CONFIG,
                config.data_dir.display()
            );
            path
        }
    };
    matchingd::supervisor::run(&config, &path, record.as_deref())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    matchingd::logging::init(cli.verbose.min(8) as i8 - cli.quiet.min(8) as i8);
    // iceoryx2 warns on stderr that it runs on its default config; that is our intent.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let result = match cli.command {
        Command::Dataset { command } => dataset_cmd::run(command).map(|()| Outcome::Done),
        Command::Eval(options) => matchingd::eval_cmd::run(&options).map(|_| Outcome::Done),
        Command::BenchPipeline {
            seconds,
            out,
            quick,
        } => matchingd::bench_cmd::run(seconds, out, quick).map(|()| Outcome::Done),
        Command::BenchFaults(options) => matchingd::fault_cmd::run(&options).map(|_| Outcome::Done),
        Command::BenchSoak(options) => matchingd::soak_cmd::run(&options).map(|_| Outcome::Done),
        Command::BenchStream {
            hz,
            seconds,
            realtime_priority,
            out,
        } => matchingd::bench_stream::run(hz, realtime_priority, seconds, &out)
            .map(|()| Outcome::Done),
        Command::BenchCorrespond { tasks, out } => {
            matchingd::bench_correspond::run(tasks, &out).map(|()| Outcome::Done)
        }
        Command::Demo {
            config,
            out,
            timeout_s,
        } => matchingd::demo_cmd::run(config, out, std::time::Duration::from_secs(timeout_s)).map(
            |ok| {
                if ok {
                    Outcome::Done
                } else {
                    Outcome::TaskFailed
                }
            },
        ),
        Command::Run { config, record } => run_daemon(config, record).map(|()| Outcome::Done),
        Command::Status { config } => config_of(config.as_deref())
            .and_then(|(c, _)| matchingd::status_cmd::status(&c))
            .map(|up| {
                if up {
                    Outcome::Done
                } else {
                    Outcome::NotRunning
                }
            }),
        Command::HandEye {
            config,
            frames,
            timeout_s,
        } => config_of(config.as_deref())
            .and_then(|(c, _)| {
                matchingd::hand_eye_cmd::run(&c, frames, std::time::Duration::from_secs(timeout_s))
            })
            .map(|ok| {
                if ok {
                    Outcome::Done
                } else {
                    Outcome::TaskFailed
                }
            }),
        Command::Config { config } => config_of(config.as_deref()).and_then(|(c, source)| {
            println!("# matchingd config: {source}");
            print!("{}", matchingd::config_doc::annotated(&c)?);
            Ok(Outcome::Done)
        }),
        Command::Stop { config, timeout_s } => config_of(config.as_deref())
            .and_then(|(c, _)| {
                matchingd::status_cmd::stop(&c, std::time::Duration::from_secs(timeout_s))
            })
            .map(|()| Outcome::Done),
        Command::Man { out } => write_man_pages(&out).map(|()| Outcome::Done),
        Command::Role { name, config } => matchingd::config::Config::load(&config)
            .and_then(|c| matchingd::roles::run(name, &c))
            .map(|()| Outcome::Done),
    };
    match result {
        Ok(Outcome::Done) => std::process::ExitCode::SUCCESS,
        Ok(Outcome::NotRunning) => {
            eprintln!("the daemon is not running: no role answered");
            std::process::ExitCode::from(3)
        }
        Ok(Outcome::TaskFailed) => {
            eprintln!("the task did not succeed");
            std::process::ExitCode::from(4)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(EXIT_ERROR)
        }
    }
}

#[cfg(test)]
mod tests {
    /// The pages the package ships are the ones the command line gives (regenerate them with
    /// `matchingd man`, from the repository's root).
    #[test]
    fn the_shipped_manual_pages_are_current() {
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/man");
        let fresh = tempfile::tempdir().expect("tempdir");
        super::write_man_pages(fresh.path()).expect("render");
        let names = |dir: &std::path::Path| {
            let mut names: Vec<_> = std::fs::read_dir(dir)
                .expect("a folder of pages")
                .map(|e| e.expect("entry").file_name())
                .collect();
            names.sort();
            names
        };
        let stale =
            "deploy/man is stale: run `cargo run -p matchingd -- man` from the repository's root";
        assert_eq!(names(&shipped), names(fresh.path()), "{stale}");
        for name in names(fresh.path()) {
            let page = std::fs::read(fresh.path().join(&name)).expect("page");
            assert!(
                page == std::fs::read(shipped.join(&name)).expect("page"),
                "{stale}"
            );
        }
        let main = std::fs::read_to_string(fresh.path().join("matchingd.1")).expect("matchingd.1");
        assert!(
            main.contains(".TH matchingd 1") && main.contains("matchingd\\-run(1)"),
            "{main}"
        );
    }
}
