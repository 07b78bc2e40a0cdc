//! `matching-train`: trains the diffusion policy on MatchingEngine task sets.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use matching_correspond::{
    dense_match::MatchingMethod,
    descriptor::{BuiltinDescriptor, DenseDescriptor},
};
use matching_descriptor_onnx::{OnnxDescriptor, OnnxDescriptorConfig};
use matching_policy::network::{NetConfig, Network};
use matching_sim::dataset::RealisationLayouts;
use matching_train::{
    action_eval::score_actions,
    data,
    descriptor::{DescriptorTrainConfig, train_descriptor},
    descriptor_eval::{Level, MatchEvalConfig, score_matching},
    generated::{self, GenerateConfig},
    pretrain::{PretrainConfig, pretrain_encoder},
    run::{RunOptions, run},
    sets::SetWindow,
    trainer::TrainConfig,
};

/// Validation sets generated for a run on generated data without `--validation`.
const VALIDATION_SETS: usize = 8;

#[derive(Parser)]
#[command(version, about = "Trains the MatchingPolicy diffusion policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Trains (or resumes) a run on task-set files or on task sets generated on the fly.
    Train {
        /// Folder of training task sets (`matchingd dataset generate --out DIR`).
        #[arg(
            long,
            required_unless_present = "generate",
            conflicts_with = "generate"
        )]
        data: Option<PathBuf>,
        /// Generate the task sets on the fly instead (a background thread), so a long run never
        /// meets the same set twice in the same way and needs no dataset on disk.
        #[arg(long)]
        generate: bool,
        /// Task sets the batches of a step draw from (a dataset of no more files is held
        /// whole; a larger one is streamed through a window of this many sets).
        #[arg(long, default_value_t = 32)]
        pool: usize,
        /// Steps after which the oldest set of the window gives way to the next.
        #[arg(long, default_value_t = 20)]
        steps_per_set: u64,
        /// With --generate: the generated dataset's seed.
        #[arg(long, default_value_t = 0)]
        generate_seed: u64,
        /// With --generate: how a set's realisations after the first are laid out, as
        /// `matchingd dataset generate --layouts`: random, layout-easy, layout-hard or any-turn.
        #[arg(long, default_value = "layout-easy")]
        generate_layouts: String,
        /// With --generate: frames rendered per trajectory besides its keyframes, at random
        /// steps (the current states a sample draws from, with the keyframes).
        #[arg(long, default_value_t = GenerateConfig::default().current_frames)]
        generate_current_frames: u32,
        /// Folder of validation task sets (with --generate and without this: 8 sets generated
        /// from another seed).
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
        /// Token width of the network (default 64, or --init's).
        #[arg(long)]
        width: Option<usize>,
        /// Blocks of the network (default 4, or --init's).
        #[arg(long)]
        blocks: Option<usize>,
        /// Train the local geometry encoder too (it is frozen by default).
        #[arg(long)]
        train_encoder: bool,
        /// Weight of the rotation-induced flow ∇p_R in the loss.
        #[arg(long, default_value_t = 1.0)]
        rotation_weight: f32,
        /// Seed of initialisation and sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Steps between log lines and validation.
        #[arg(long, default_value_t = 50)]
        log_every: u64,
        /// Steps between checkpoints.
        #[arg(long, default_value_t = 200)]
        checkpoint_every: u64,
        /// Start from this checkpoint's weights (e.g. `pretrain-encoder`'s output); with a
        /// --width or --blocks other than its own, only its local geometry encoder is taken into
        /// a fresh network of that size.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Offline action error of a policy checkpoint on task sets it did not train on (no
    /// augmentation): per predicted action, the distance to the expert's and the error of
    /// holding still, and the gripper agreement.
    EvalActions {
        /// The policy checkpoint.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Folder of task sets to score on (default: sets generated as `train --generate`'s
        /// validation sets, from `--generate-seed`).
        #[arg(long)]
        data: Option<PathBuf>,
        /// The generated sets' seed (as `train --generate-seed`), without --data.
        #[arg(long, default_value_t = 0)]
        generate_seed: u64,
        /// Generated sets, without --data.
        #[arg(long, default_value_t = 8)]
        sets: usize,
        /// Samples scored.
        #[arg(long, default_value_t = 200)]
        samples: usize,
        /// DDIM steps per chunk (the daemon's `policy.denoising-steps`).
        #[arg(long, default_value_t = 4)]
        steps: usize,
        /// Seed of the samples.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Scores dense matching against simulator ground truth on held-out instances: the share of
    /// demo→scene anchor matches within 2 cm, per level, same/cross instance and method.
    EvalDescriptor {
        /// A built-in descriptor checkpoint (default: the embedded one).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Also score this ONNX feature network (`[1, 3, 224, 224]` → `[1, C, h, w]`).
        #[arg(long)]
        onnx: Option<PathBuf>,
        /// Scene pairs per cell.
        #[arg(long, default_value_t = 20)]
        trials: usize,
        /// Seed of the scenes.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Draws a run's `loss.svg` again from its `log.csv`.
    PlotLoss {
        /// The run's folder (`train --out`).
        run: PathBuf,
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
    /// Trains the built-in dense descriptor on simulator renders of instance pairs (contrastive
    /// over their corresponding semantic anchors); writes its checkpoint (ship it as
    /// `models/descriptor/builtin.safetensors`).
    TrainDescriptor {
        /// The checkpoint to write.
        #[arg(long)]
        out: PathBuf,
        /// Optimiser steps.
        #[arg(long, default_value_t = 1500)]
        steps: u64,
        /// Instance pairs per step.
        #[arg(long, default_value_t = 4)]
        pairs: usize,
        /// Descriptor length.
        #[arg(long, default_value_t = 32)]
        dim: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 2e-3)]
        lr: f32,
        /// Largest yaw difference between the two instances of a pair, degrees.
        #[arg(long, default_value_t = 60.0)]
        max_yaw_deg: f32,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Train {
            data: data_dir,
            generate,
            pool,
            steps_per_set,
            generate_seed,
            generate_layouts,
            generate_current_frames,
            validation,
            out,
            resume,
            steps,
            batch,
            lr,
            width,
            blocks,
            train_encoder,
            rotation_weight,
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
                rotation_weight,
                seed,
                window: SetWindow {
                    pool,
                    steps_per_set,
                },
                generate: generate.then_some(GenerateConfig {
                    seed: generate_seed,
                    layouts: RealisationLayouts::named(&generate_layouts).ok_or_else(|| {
                        anyhow::anyhow!(
                            "invalid argument --generate-layouts = {generate_layouts}: expected {}",
                            RealisationLayouts::NAMES
                        )
                    })?,
                    current_frames: generate_current_frames,
                    ..GenerateConfig::default()
                }),
                ..TrainConfig::default()
            };
            let init = match &init {
                Some(path) => {
                    let loaded = matching_policy::checkpoint::load(path)?.network;
                    config.network = NetConfig {
                        width: width.unwrap_or(loaded.config.width),
                        blocks: blocks.unwrap_or(loaded.config.blocks),
                        ..loaded.config
                    };
                    if config.network == loaded.config {
                        Some(loaded)
                    } else {
                        let mut network = Network::new(config.network, seed)?;
                        network.copy_encoder(&loaded).with_context(|| {
                            format!("--init {}: taking its encoder", path.display())
                        })?;
                        eprintln!(
                            "--init {}: its encoder, in a fresh network of width {} and {} blocks",
                            path.display(),
                            config.network.width,
                            config.network.blocks
                        );
                        Some(network)
                    }
                }
                None => {
                    config.network.width = width.unwrap_or(config.network.width);
                    config.network.blocks = blocks.unwrap_or(config.network.blocks);
                    None
                }
            };
            config.network.validate()?;
            config.window.validate()?;
            let window = config.window;
            let train = match (&data_dir, config.generate) {
                (Some(dir), _) => {
                    let files = data::task_set_files(dir)?;
                    eprintln!(
                        "training on {} task-set files in {}{}",
                        files.len(),
                        dir.display(),
                        if window.holds_whole(files.len()) {
                            String::new()
                        } else {
                            format!(
                                ", streamed through a window of {} (a new one every {} steps)",
                                window.pool, window.steps_per_set
                            )
                        }
                    );
                    files
                }
                (None, Some(g)) => {
                    g.validate()?;
                    eprintln!(
                        "generating task sets on the fly: a pool of {} from seed {}, a new one every {} steps (the first pool takes a while)",
                        window.pool, g.seed, window.steps_per_set
                    );
                    Vec::new()
                }
                (None, None) => anyhow::bail!("give --data DIR or --generate"),
            };
            let validation = match (&validation, config.generate) {
                (Some(v), _) => data::read_dir(v)?,
                (None, Some(g)) => {
                    eprintln!("generating {VALIDATION_SETS} validation sets");
                    generated::validation_sets(&g, VALIDATION_SETS)?
                }
                (None, None) => Vec::new(),
            };
            eprintln!(
                "{} validation task sets; run folder {}",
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
            let log = run(config, init, train, &validation, &options)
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
        Command::TrainDescriptor {
            out,
            steps,
            pairs,
            dim,
            lr,
            max_yaw_deg,
            seed,
        } => {
            let config = DescriptorTrainConfig {
                steps,
                pairs,
                dim,
                lr,
                max_yaw_difference_rad: max_yaw_deg.to_radians(),
                seed,
                ..DescriptorTrainConfig::default()
            };
            let bar = indicatif::ProgressBar::new(steps);
            let (mlp, log) = train_descriptor(&config, |s| {
                bar.set_position(s.step);
                bar.set_message(format!(
                    "InfoNCE {:.3}, top-1 {:.2}, view {:.3}",
                    s.loss, s.top1, s.view_loss
                ));
            })?;
            bar.finish();
            let tail = &log[log.len().saturating_sub(100)..];
            let n = tail.len().max(1) as f32;
            let loss = tail.iter().map(|s| s.loss).sum::<f32>() / n;
            let top1 = tail.iter().map(|s| s.top1).sum::<f32>() / n;
            let view = tail.iter().map(|s| s.view_loss).sum::<f32>() / n;
            let info = std::collections::HashMap::from([
                ("steps".to_owned(), steps.to_string()),
                ("pairs-per-step".to_owned(), pairs.to_string()),
                ("seed".to_owned(), seed.to_string()),
                ("max-yaw-deg".to_owned(), max_yaw_deg.to_string()),
                ("info-nce".to_owned(), format!("{loss:.4}")),
                ("top1".to_owned(), format!("{top1:.3}")),
                ("view-alignment-loss".to_owned(), format!("{view:.4}")),
            ]);
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            std::fs::write(&out, mlp.to_safetensors(&info)?)
                .with_context(|| format!("writing {}", out.display()))?;
            eprintln!(
                "InfoNCE {loss:.4}, in-pair top-1 {top1:.3}, view alignment {view:.4} (last 100 steps); descriptor: {}",
                out.display()
            );
            Ok(())
        }
        Command::EvalActions {
            checkpoint,
            data: data_dir,
            generate_seed,
            sets,
            samples,
            steps,
            seed,
        } => {
            let mut policy = matching_policy::DiffusionPolicy::from_checkpoint(
                &checkpoint,
                matching_policy::diffusion::SamplerConfig {
                    steps: steps.clamp(1, matching_policy::diffusion::TRAIN_STEPS),
                    ..Default::default()
                },
            )?;
            let task_sets = match &data_dir {
                Some(dir) => data::read_dir(dir)?,
                None => {
                    let g = GenerateConfig {
                        seed: generate_seed,
                        ..GenerateConfig::default()
                    };
                    eprintln!(
                        "generating {sets} sets (train --generate's validation sets of seed {generate_seed})"
                    );
                    generated::validation_sets(&g, sets)?
                }
            };
            let e = score_actions(&mut policy, &task_sets, samples, seed)?;
            println!(
                "{} samples of {} task sets; gripper agreement {:.3} (holding: {:.3})",
                e.samples,
                task_sets.len(),
                e.gripper_agreement,
                e.hold_gripper_agreement
            );
            println!(
                "| action | translation error cm | holding still cm | rotation error deg | holding still deg |"
            );
            println!("|---|---|---|---|---|");
            for k in 0..e.translation_m.len() {
                println!(
                    "| {} | {:.2} | {:.2} | {:.1} | {:.1} |",
                    k + 1,
                    100.0 * e.translation_m[k],
                    100.0 * e.hold_translation_m[k],
                    e.rotation_rad[k].to_degrees(),
                    e.hold_rotation_rad[k].to_degrees()
                );
            }
            Ok(())
        }
        Command::EvalDescriptor {
            model,
            onnx,
            trials,
            seed,
        } => {
            let mut descriptors: Vec<Box<dyn DenseDescriptor>> = vec![Box::new(match &model {
                Some(path) => BuiltinDescriptor::load(path)?,
                None => BuiltinDescriptor::embedded()?,
            })];
            if let Some(path) = &onnx {
                descriptors.push(Box::new(OnnxDescriptor::load(
                    path,
                    OnnxDescriptorConfig::default(),
                )?));
            }
            println!("| descriptor | segmentation | level | pair | two-stage | naive |");
            println!("|---|---|---|---|---|---|");
            for descriptor in &descriptors {
                for labels in [true, false] {
                    for level in [Level::LayoutEasy, Level::LayoutHard] {
                        for cross_instance in [false, true] {
                            let config = MatchEvalConfig {
                                trials,
                                level,
                                cross_instance,
                                image: (160, 120),
                                seed,
                                labels,
                            };
                            let [two, naive] = [MatchingMethod::TwoStage, MatchingMethod::Naive]
                                .map(|m| score_matching(descriptor.as_ref(), m, &config));
                            let (two, naive) = (two?, naive?);
                            println!(
                                "| {} | {} | {level:?} | {} | {:.3} ({} matches) | {:.3} ({} matches) |",
                                descriptor.name(),
                                if labels {
                                    "simulator labels"
                                } else {
                                    "plane + clusters"
                                },
                                if cross_instance {
                                    "cross-instance"
                                } else {
                                    "same instance"
                                },
                                two.share(),
                                two.matched,
                                naive.share(),
                                naive.matched
                            );
                        }
                    }
                }
            }
            Ok(())
        }
        Command::PlotLoss { run } => {
            let lines = matching_train::run::redraw_loss_chart(&run)?;
            println!(
                "{}: {lines} log lines drawn",
                run.join("loss.svg").display()
            );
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
