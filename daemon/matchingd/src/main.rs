//! `matchingd`: the MatchingPolicy runtime and its tools.

mod dataset_cmd;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// The MatchingPolicy runtime: learn a manipulation task from one or two demonstrations and perform
/// it in a new scene.
#[derive(Debug, Parser)]
#[command(name = "matchingd", version, about)]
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
        /// The config file.
        #[arg(long)]
        config: PathBuf,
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
    /// reason), the age of each role's last heartbeat and of the last arm command. Exits 1 when
    /// no role answers.
    Status {
        /// The daemon's config file (default: the embedded default's instance).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Stops a daemon started with `matchingd run` (SIGTERM to its supervisor, whose pid is in
    /// the config's data-dir), and waits for it to end.
    Stop {
        /// The daemon's config file.
        #[arg(long)]
        config: PathBuf,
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
    /// daemon; writes results.md, results.json and results.png.
    Eval(matchingd::eval_cmd::EvalOptions),
    /// MatchingEngine: generate and inspect synthetic datasets.
    Dataset {
        #[command(subcommand)]
        command: dataset_cmd::DatasetCommand,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    matchingd::logging::init(cli.verbose.min(8) as i8 - cli.quiet.min(8) as i8);
    // iceoryx2 warns on stderr that it runs on its default config; that is our intent.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let result = match cli.command {
        Command::Dataset { command } => dataset_cmd::run(command),
        Command::Eval(options) => matchingd::eval_cmd::run(&options).map(|_| ()),
        Command::BenchPipeline {
            seconds,
            out,
            quick,
        } => matchingd::bench_cmd::run(seconds, out, quick),
        Command::BenchStream {
            hz,
            seconds,
            realtime_priority,
            out,
        } => matchingd::bench_stream::run(hz, realtime_priority, seconds, &out),
        Command::BenchCorrespond { tasks, out } => matchingd::bench_correspond::run(tasks, &out),
        Command::Demo {
            config,
            out,
            timeout_s,
        } => matchingd::demo_cmd::run(config, out, std::time::Duration::from_secs(timeout_s))
            .and_then(|ok| {
                if ok {
                    Ok(())
                } else {
                    Err(anyhow::anyhow!("the task did not succeed"))
                }
            }),
        Command::Run { config, record } => matchingd::config::Config::load(&config)
            .and_then(|c| matchingd::supervisor::run(&c, &config, record.as_deref())),
        Command::Status { config } => config
            .map_or_else(
                || Ok(matchingd::config::Config::default()),
                |p| matchingd::config::Config::load(&p),
            )
            .and_then(|c| matchingd::status_cmd::status(&c))
            .and_then(|up| {
                if up {
                    Ok(())
                } else {
                    Err(anyhow::anyhow!("the daemon is not running"))
                }
            }),
        Command::Stop { config, timeout_s } => {
            matchingd::config::Config::load(&config).and_then(|c| {
                matchingd::status_cmd::stop(&c, std::time::Duration::from_secs(timeout_s))
            })
        }
        Command::Role { name, config } => {
            matchingd::config::Config::load(&config).and_then(|c| matchingd::roles::run(name, &c))
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
