//! `matchingd dataset`: generate a MatchingEngine dataset and look at its files.

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use matching_sim::{
    dataset::{DatasetConfig, RealisationLayouts, Shard, TaskSetFile, generate},
    inspect,
    render::DepthNoise,
    split::Split,
};

/// The `dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Generate task sets, one MCAP file each, deterministic for a seed and shard.
    Generate {
        /// Number of task sets in the whole dataset (all shards together).
        #[arg(long)]
        sets: u64,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Dataset seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write only shard i of n (sets whose index is i mod n), e.g. `0/4`.
        #[arg(long, default_value = "0/1")]
        shard: String,
        /// Split to draw objects from: train, shape (held-out instances) or category (held-out
        /// categories).
        #[arg(long, default_value = "train")]
        split: Split,
        /// Realisations (trajectories) per set.
        #[arg(long, default_value_t = 10)]
        realisations: u32,
        /// Rendered frames per trajectory (the L demo keyframes).
        #[arg(long, default_value_t = 10)]
        frames: u32,
        /// Frames rendered besides the keyframes, at random steps of each trajectory (the
        /// current states training draws).
        #[arg(long, default_value_t = 10)]
        current_frames: u32,
        /// Image width of each of the 3 cameras, pixels.
        #[arg(long, default_value_t = 160)]
        width: u32,
        /// Image height, pixels.
        #[arg(long, default_value_t = 120)]
        height: u32,
        /// Layouts of realisations after the first: random, layout-easy, layout-hard or any-turn.
        #[arg(long, default_value = "random")]
        layouts: String,
        /// Standard deviation of depth noise, metres.
        #[arg(long, default_value_t = 0.0)]
        depth_noise: f32,
        /// Probability of dropping a depth pixel.
        #[arg(long, default_value_t = 0.0)]
        dropout: f32,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Print a summary of a task-set file and optionally draw one trajectory as a PNG.
    Inspect {
        /// The MCAP file of one task set.
        file: PathBuf,
        /// Write a PNG of a trajectory here.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Which realisation to draw.
        #[arg(long, default_value_t = 0)]
        realisation: u32,
        /// Which of its rendered frames to show the cloud of.
        #[arg(long, default_value_t = 0)]
        frame: usize,
        /// Resolution of the PNG as a multiple of the first camera's.
        #[arg(long, default_value_t = 4)]
        scale: u32,
    },
}

fn parse_layouts(text: &str) -> anyhow::Result<RealisationLayouts> {
    RealisationLayouts::named(text).ok_or_else(|| {
        anyhow::anyhow!(
            "invalid argument --layouts = {text}: expected {}",
            RealisationLayouts::NAMES
        )
    })
}

/// Runs a `dataset` subcommand.
pub fn run(command: DatasetCommand) -> anyhow::Result<()> {
    match command {
        DatasetCommand::Generate {
            sets,
            out,
            seed,
            shard,
            split,
            realisations,
            frames,
            current_frames,
            width,
            height,
            layouts,
            depth_noise,
            dropout,
            threads,
        } => {
            if !(0.0..=1.0).contains(&dropout) {
                anyhow::bail!("invalid argument --dropout = {dropout}: a probability in [0, 1]");
            }
            if !(0.0..0.1).contains(&depth_noise) {
                anyhow::bail!("invalid argument --depth-noise = {depth_noise}: metres in [0, 0.1)");
            }
            let config = DatasetConfig {
                sets,
                seed,
                shard: Shard::parse(&shard)?,
                split,
                realisations,
                frames_per_trajectory: frames,
                current_frames_per_trajectory: current_frames,
                width,
                height,
                depth_noise: DepthNoise {
                    std_m: depth_noise,
                    dropout,
                },
                layouts: parse_layouts(&layouts)?,
                ..DatasetConfig::default()
            };
            config.validate()?;
            let threads = threads.unwrap_or_else(|| {
                std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1)
            });
            let total = config.set_indices().count() as u64;
            let bar = matchingd::progress::bar(total, "sets");
            let started = std::time::Instant::now();
            let summary = generate(&config, &out, threads, &|done, _| bar.set_position(done))?;
            bar.finish();
            let seconds = started.elapsed().as_secs_f64();
            let trajectories = summary.files.len() as f64 * f64::from(realisations);
            println!(
                "wrote {} task sets ({} trajectories) to {} in {seconds:.1} s ({:.1} trajectories/s)",
                summary.files.len(),
                trajectories,
                out.display(),
                trajectories / seconds.max(1e-9)
            );
            Ok(())
        }
        DatasetCommand::Inspect {
            file,
            png,
            realisation,
            frame,
            scale,
        } => {
            let set = TaskSetFile::read(&file)?;
            print!("{}", inspect::summary(&set));
            if let Some(png) = png {
                inspect::trajectory_png(&set, realisation, frame, scale, &png)
                    .with_context(|| format!("drawing {}", png.display()))?;
                println!("wrote {}", png.display());
            }
            Ok(())
        }
    }
}
