//! `matchingd`: the MatchingPolicy runtime and its tools.

mod dataset_cmd;

use clap::{Parser, Subcommand};

/// The MatchingPolicy runtime: learn a manipulation task from one or two demonstrations and perform
/// it in a new scene.
#[derive(Debug, Parser)]
#[command(name = "matchingd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// MatchingEngine: generate and inspect synthetic datasets.
    Dataset {
        #[command(subcommand)]
        command: dataset_cmd::DatasetCommand,
    },
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dataset { command } => dataset_cmd::run(command),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
