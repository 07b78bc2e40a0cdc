//! `matchingd-fuzz [TARGET...] [--seconds N]`: fuzzes each target (all by default) for N seconds
//! and prints what it tried and found; an input that panicked is written to `--crashes` and the
//! exit status is 1.

use std::{path::PathBuf, process::ExitCode, time::Duration};

use clap::Parser;

/// Fuzz the decoders of outside input.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    /// Targets to fuzz (all when none): scene-frame, demo-frame, keypoint-graph, chunk,
    /// chunk-request, robot-state, arm-command, episode, config, demo-record, checkpoint.
    targets: Vec<String>,
    /// Seconds per target.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// The mutation generator's seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where crashing inputs are written.
    #[arg(long, default_value = "fuzz/crashes")]
    crashes: PathBuf,
}

fn main() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    let all = matchingd_fuzz::targets();
    for name in &args.targets {
        anyhow::ensure!(
            all.iter().any(|t| t.name == name),
            "no target `{name}`; the targets: {}",
            all.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
        );
    }
    println!("| target | executions | per second | accepted | crashes |\n|---|---|---|---|---|");
    let mut crashed = false;
    for target in all
        .iter()
        .filter(|t| args.targets.is_empty() || args.targets.iter().any(|n| n == t.name))
    {
        let report = matchingd_fuzz::fuzz(target, Duration::from_secs_f64(args.seconds), args.seed);
        println!(
            "| {} | {} | {:.0} | {:.1} % | {} |",
            target.name,
            report.executions,
            report.executions as f64 / args.seconds.max(1e-3),
            100.0 * report.accepted as f64 / report.executions.max(1) as f64,
            report.crashes.len()
        );
        for (i, (input, message)) in report.crashes.iter().enumerate() {
            crashed = true;
            std::fs::create_dir_all(&args.crashes)?;
            let path = args.crashes.join(format!("{}-{i}.bin", target.name));
            std::fs::write(&path, input)?;
            eprintln!(
                "{}: panicked: {message} (input: {})",
                target.name,
                path.display()
            );
        }
    }
    Ok(if crashed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
