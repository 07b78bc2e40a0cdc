//! `matching-train`: trains the diffusion policy on MatchingEngine task sets.

use std::{path::PathBuf, sync::Arc};

use anyhow::Context;
use clap::{Parser, Subcommand};
use matching_train::{
    data,
    pretrain::{PretrainConfig, pretrain_encoder},
    run::{RunOptions, run},
    trainer::TrainConfig,
};

#[derive(Parser)]
#[command(version, about = "Trains the MatchingPolicy diffusion policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Trains (or resumes) a run on task-set files.
    Train {
        /// Folder of training task sets (`matchingd dataset generate --out DIR`).
        #[arg(long)]
        data: PathBuf,
        /// Folder of validation task sets.
        #[arg(long)]
        validation: Option<PathBuf>,
        /// The run folder (config, log, checkpoints, loss curve).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in `--out` from its last state.
        #[arg(long)]
        resume: bool,
        /// Optimiser steps of the whole run.
        #[arg(long, default_value_t = 20_000)]
        steps: u64,
        /// Samples per step.
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 3e-4)]
        lr: f32,
        /// Token width of the network.
        #[arg(long, default_value_t = 64)]
        width: usize,
        /// Blocks of the network.
        #[arg(long, default_value_t = 4)]
        blocks: usize,
        /// Train the local geometry encoder too (it is frozen by default).
        #[arg(long)]
        train_encoder: bool,
        /// Seed of initialisation and sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Steps between log lines and validation.
        #[arg(long, default_value_t = 50)]
        log_every: u64,
        /// Steps between checkpoints.
        #[arg(long, default_value_t = 200)]
        checkpoint_every: u64,
        /// Start from this checkpoint's weights (e.g. `pretrain-encoder`'s output); its network
        /// config wins over --width and --blocks.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Occupancy pre-training of the local geometry encoder on simulator meshes; writes a policy
    /// checkpoint whose encoder is trained (the rest freshly initialised) for `train --init`.
    PretrainEncoder {
        /// The checkpoint to write.
        #[arg(long)]
        out: PathBuf,
        /// Optimiser steps.
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        /// Token width of the network the encoder belongs to.
        #[arg(long, default_value_t = 64)]
        width: usize,
        /// Blocks of that network.
        #[arg(long, default_value_t = 4)]
        blocks: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Train {
            data: data_dir,
            validation,
            out,
            resume,
            steps,
            batch,
            lr,
            width,
            blocks,
            train_encoder,
            seed,
            log_every,
            checkpoint_every,
            init,
        } => {
            let mut config = TrainConfig {
                steps,
                batch,
                lr,
                train_encoder,
                seed,
                ..TrainConfig::default()
            };
            config.network.width = width;
            config.network.blocks = blocks;
            let init = match &init {
                Some(path) => {
                    let network = matching_policy::checkpoint::load(path)?.network;
                    config.network = network.config;
                    Some(network)
                }
                None => None,
            };
            config.network.validate()?;
            eprintln!("reading task sets from {}", data_dir.display());
            let train = data::read_dir(&data_dir)?;
            let validation = match &validation {
                Some(v) => data::read_dir(v)?,
                None => Vec::new(),
            };
            eprintln!(
                "{} training and {} validation task sets; run folder {}",
                train.len(),
                validation.len(),
                out.display()
            );
            let options = RunOptions {
                dir: out.clone(),
                log_every: log_every.max(1),
                checkpoint_every: checkpoint_every.max(1),
                resume,
                progress: true,
            };
            let log = run(config, init, Arc::new(train), &validation, &options)
                .with_context(|| format!("training run {}", out.display()))?;
            if let Some(last) = log.last() {
                eprintln!(
                    "step {}: loss {:.4}{}; policy: {}",
                    last.step,
                    last.loss,
                    last.validation
                        .map(|v| format!(", validation {v:.4}"))
                        .unwrap_or_default(),
                    out.join("policy.safetensors").display()
                );
            }
            Ok(())
        }
        Command::PretrainEncoder {
            out,
            steps,
            width,
            blocks,
            seed,
        } => {
            let mut network_config = matching_policy::network::NetConfig {
                width,
                blocks,
                ..Default::default()
            };
            network_config.validate()?;
            network_config.encoder = matching_policy::network::NetConfig::default().encoder;
            let mut network = matching_policy::network::Network::new(network_config, seed)?;
            let config = PretrainConfig {
                steps,
                seed,
                ..PretrainConfig::default()
            };
            let bar = indicatif::ProgressBar::new(steps);
            let losses = pretrain_encoder(&mut network, &config, |step, loss| {
                bar.set_position(step);
                if step % 20 == 0 {
                    bar.set_message(format!("occupancy loss {loss:.4}"));
                }
            })?;
            bar.finish();
            let tail = &losses[losses.len().saturating_sub(50)..];
            let mean = tail.iter().sum::<f32>() / tail.len().max(1) as f32;
            let info = std::collections::HashMap::from([
                ("pretrain-steps".to_owned(), steps.to_string()),
                ("pretrain-occupancy-loss".to_owned(), mean.to_string()),
            ]);
            matching_policy::checkpoint::save(&out, &network, &info)?;
            eprintln!(
                "occupancy loss {mean:.4} (last 50 steps); encoder: {}",
                out.display()
            );
            Ok(())
        }
    }
}
