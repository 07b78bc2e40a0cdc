//! The training loop: the diffusion objective on the policy engine, AdamW with warm-up and cosine
//! decay, gradient clipping, an EMA of the weights, validation, and checkpoints that resume
//! bit-identically.

use std::{collections::HashMap, path::Path, sync::Arc};

use matching_correspond::GraphFrame;

use matching_policy::{
    CHUNK_ACTIONS, checkpoint,
    diffusion::{self, Schedule, TRAIN_STEPS},
    engine::{
        ops,
        optim::{AdamW, AdamWConfig, clip_global_norm, ema_update},
        params::Rng,
    },
    input::Batch,
    network::{NetConfig, Network, OUTPUT_WIDTH, Workspace},
};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{
    data::{Sample, SampleConfig, SampleContext, TaskSet, sample_group},
    generated::GenerateConfig,
    sets::SetWindow,
};

/// The output columns of the rotation-induced flow ∇p_R (after ∇p_t, before ∇a).
const ROTATION_FLOW: std::ops::Range<usize> = 3..6;

/// The trainer's settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The network.
    pub network: NetConfig,
    /// Samples per step.
    pub batch: usize,
    /// Optimiser steps in the run.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f32,
    /// Linear warm-up steps.
    pub warmup: u64,
    /// AdamW settings.
    pub adamw: AdamWConfig,
    /// Global gradient-norm bound.
    pub clip: f32,
    /// EMA decay of the weights.
    pub ema: f32,
    /// Whether the local geometry encoder trains (it is frozen after pre-training).
    pub train_encoder: bool,
    /// Sampling and augmentation.
    pub samples: SampleConfig,
    /// Seed of initialisation and sampling.
    pub seed: u64,
    /// Task sets generated on the fly instead of read from files.
    #[serde(default)]
    pub generate: Option<GenerateConfig>,
    /// The window of task sets a step draws from (of the files or of the generated sets).
    #[serde(default)]
    pub window: SetWindow,
    /// Weight of the rotation-induced flow ∇p_R in the loss (1: the plain MSE over all 7
    /// outputs).
    #[serde(default = "unit_weight")]
    pub rotation_weight: f32,
}

fn unit_weight() -> f32 {
    1.0
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            network: NetConfig::default(),
            batch: 32,
            steps: 20_000,
            lr: 3e-4,
            warmup: 500,
            adamw: AdamWConfig::default(),
            clip: 1.0,
            ema: 0.999,
            train_encoder: false,
            samples: SampleConfig::default(),
            seed: 0,
            generate: None,
            window: SetWindow::default(),
            rotation_weight: 1.0,
        }
    }
}

impl TrainConfig {
    /// The learning rate at `step`: linear warm-up, then cosine decay to a tenth.
    pub fn lr_at(&self, step: u64) -> f32 {
        if step < self.warmup {
            return self.lr * (step + 1) as f32 / self.warmup as f32;
        }
        let span = self.steps.saturating_sub(self.warmup).max(1) as f32;
        let t = ((step - self.warmup) as f32 / span).min(1.0);
        self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f32::consts::PI * t).cos()))
    }
}

/// What went wrong in training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// No samples could be drawn.
    #[error("no training sample could be drawn from {0} task sets (no correspondences?)")]
    NoSamples(usize),
    /// A run state that does not fit this run.
    #[error("resume state {path}: {reason}")]
    State {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// Writing a checkpoint or state.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Writing a file failed because its disk (or quota) is full.
    #[error(
        "{path}: the disk is full (or the quota spent); free some space or give the run another folder (--out), then continue it with --resume"
    )]
    DiskFull {
        /// The file.
        path: String,
    },
    /// Training data generated on the fly.
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
}

impl TrainError {
    /// The error of an I/O failure on `path`: [`TrainError::DiskFull`] when the disk or quota is
    /// full, [`TrainError::Io`] otherwise.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        match source.kind() {
            std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => Self::DiskFull {
                path: path.display().to_string(),
            },
            _ => Self::Io {
                path: path.display().to_string(),
                source,
            },
        }
    }
}

/// The samples of step `step` (a pure function of the seed and the step, so a resumed run sees
/// the same data).
pub fn batch_samples(
    sets: &[TaskSet],
    config: &TrainConfig,
    step: u64,
    salt: u64,
) -> Result<Vec<Sample>, TrainError> {
    let mut rng = Rng::new(config.seed ^ salt ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut out = Vec::with_capacity(config.batch);
    let mut failures = 0;
    let group = config.samples.currents_per_context.max(1);
    while out.len() < config.batch {
        let set = &sets[rng.below(sets.len())];
        let samples = sample_group(
            set,
            &config.samples,
            group.min(config.batch - out.len()),
            &mut rng,
        );
        if samples.is_empty() {
            failures += 1;
            if failures > 20 * config.batch {
                return Err(TrainError::NoSamples(sets.len()));
            }
        }
        out.extend(samples);
    }
    Ok(out)
}

/// The noise of step `step` of a run seeded `seed` (`salt` tells streams apart).
fn noise_rng(seed: u64, step: u64, salt: u64) -> Rng {
    Rng::new(seed ^ 0xD1FF_0000 ^ salt ^ step.wrapping_mul(0xA24B_AED4_963E_E407))
}

/// √ of the rotation columns' loss weight: outputs and targets are scaled by it (and the
/// gradient back by it), a column-weighted MSE.
fn rotation_root(config: &TrainConfig) -> f32 {
    config.rotation_weight.max(0.0).sqrt()
}

/// Scales the rotation columns of `rows` (`[rows, 7]`) by `root`.
fn weight_rotation_columns(rows: &mut [f32], root: f32) {
    for row in rows.chunks_exact_mut(OUTPUT_WIDTH) {
        row[ROTATION_FLOW].iter_mut().for_each(|x| *x *= root);
    }
}

/// A step's input: the batch of its samples (each distinct context once), their actions noised
/// to a drawn level as action nodes, and the flow targets (rotation columns weighted).
#[derive(Debug, Clone)]
pub struct PreparedBatch {
    batch: Batch,
    targets: Vec<f32>,
    step: u64,
}

impl PreparedBatch {
    fn new(config: &TrainConfig, samples: &[Sample], rng: &mut Rng, step: u64) -> Self {
        let mut contexts: Vec<&Arc<SampleContext>> = Vec::new();
        let demo_of_sample: Vec<usize> = samples
            .iter()
            .map(|s| {
                contexts
                    .iter()
                    .position(|c| Arc::ptr_eq(c, &s.context))
                    .unwrap_or_else(|| {
                        contexts.push(&s.context);
                        contexts.len() - 1
                    })
            })
            .collect();
        let demos: Vec<&[Vec<GraphFrame>]> = contexts.iter().map(|c| c.demos.as_slice()).collect();
        let mut batch =
            Batch::with_shared_demos(&config.network, &demos, &demo_of_sample, CHUNK_ACTIONS);
        let currents: Vec<&GraphFrame> = samples.iter().map(|s| &s.current).collect();
        batch.set_current(&currents);
        let schedule = Schedule::default();
        let mut nodes = Vec::with_capacity(samples.len() * CHUNK_ACTIONS);
        let mut targets = Vec::with_capacity(samples.len() * CHUNK_ACTIONS * 6 * OUTPUT_WIDTH);
        for s in samples {
            let t = rng.below(TRAIN_STEPS);
            for (k, a) in s.actions.iter().enumerate() {
                let x0 = diffusion::normalize(a, k);
                let eps: [f32; 7] = std::array::from_fn(|_| rng.normal());
                let xt = schedule.noised(&x0, &eps, t);
                nodes.push(diffusion::action_nodes(&xt, k, t));
                targets.extend(diffusion::flow_target(&xt, &x0, k).iter().flatten());
            }
        }
        batch.set_actions(&nodes);
        let root = rotation_root(config);
        if root != 1.0 {
            weight_rotation_columns(&mut targets, root);
        }
        Self {
            batch,
            targets,
            step,
        }
    }
}

/// The trainer's state: weights, EMA, optimiser and step.
#[derive(Debug, Clone)]
pub struct Trainer {
    /// The run's settings.
    pub config: TrainConfig,
    /// The network being trained.
    pub network: Network,
    /// The EMA of its weights (what the daemon runs).
    pub ema: Vec<f32>,
    /// AdamW state.
    pub optimizer: AdamW,
    /// Steps taken.
    pub step: u64,
    workspace: Workspace,
    grads: Vec<f32>,
}

/// A step's loss and gradient norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// The diffusion MSE.
    pub loss: f32,
    /// The gradient norm before clipping.
    pub grad_norm: f32,
    /// The learning rate used.
    pub lr: f32,
}

impl Trainer {
    /// A fresh run.
    pub fn new(config: TrainConfig) -> Result<Self, matching_policy::network::ConfigError> {
        let network = Network::new(config.network, config.seed)?;
        Ok(Self::from_network(config, network))
    }

    /// A run starting from `network`'s weights (e.g. a pre-trained encoder).
    pub fn from_network(config: TrainConfig, network: Network) -> Self {
        let optimizer = AdamW::new(config.adamw, network.params.decay_mask());
        Self {
            ema: network.params.values.clone(),
            grads: vec![0.0; network.params.len()],
            optimizer,
            network,
            step: 0,
            workspace: Workspace::default(),
            config,
        }
    }

    /// The diffusion loss of `prepared`; fills the gradient when `backward`.
    fn loss(&mut self, prepared: &PreparedBatch, backward: bool) -> f32 {
        let batch = &prepared.batch;
        let mut out = self.network.forward(&mut self.workspace, batch).to_vec();
        let rows = out.len() / OUTPUT_WIDTH;
        let root = rotation_root(&self.config);
        if root != 1.0 {
            weight_rotation_columns(&mut out, root);
        }
        let mut d_out = vec![0.0; out.len()];
        let loss = ops::mse(
            &mut d_out,
            &out,
            &prepared.targets,
            &vec![1.0; rows],
            OUTPUT_WIDTH,
        );
        if root != 1.0 {
            weight_rotation_columns(&mut d_out, root);
        }
        if backward {
            self.grads.fill(0.0);
            self.network.backward(
                &mut self.workspace,
                batch,
                &d_out,
                &mut self.grads,
                self.config.train_encoder,
            );
        }
        loss
    }

    /// The input of step `step` on `samples`, built without the trainer (so that a data thread
    /// can build the next step's while this one runs): [`Trainer::train_prepared`] on it is
    /// [`Trainer::train_step`] on `samples`.
    pub fn prepare_step(config: &TrainConfig, step: u64, samples: &[Sample]) -> PreparedBatch {
        let mut rng = noise_rng(config.seed, step, 0);
        PreparedBatch::new(config, samples, &mut rng, step)
    }

    /// One optimiser step on `samples`.
    pub fn train_step(&mut self, samples: &[Sample]) -> StepReport {
        let prepared = Self::prepare_step(&self.config, self.step, samples);
        self.train_prepared(&prepared)
    }

    /// One optimiser step on `prepared`, the input [`Trainer::prepare_step`] built for this
    /// step.
    pub fn train_prepared(&mut self, prepared: &PreparedBatch) -> StepReport {
        debug_assert_eq!(
            prepared.step, self.step,
            "a batch prepared for another step"
        );
        let loss = ops::on_worker(|| self.loss(prepared, true));
        if !self.config.train_encoder {
            let frozen = self.network.encoder_params();
            self.grads[frozen].fill(0.0);
        }
        let grad_norm = clip_global_norm(&mut self.grads, self.config.clip);
        let lr = self.config.lr_at(self.step);
        self.optimizer
            .update(&mut self.network.params.values, &self.grads, lr);
        if !self.config.train_encoder {
            // Decoupled decay must not move frozen weights either.
            let frozen = self.network.encoder_params();
            let ema = self.ema[frozen.clone()].to_vec();
            self.network.params.values[frozen].copy_from_slice(&ema);
        }
        ema_update(&mut self.ema, &self.network.params.values, self.config.ema);
        self.step += 1;
        StepReport {
            loss,
            grad_norm,
            lr,
        }
    }

    /// The validation batch of `samples`: their noise fixed by the run's seed, so the losses of
    /// one batch at different steps form a comparable curve. Built once per run and scored at
    /// every log line ([`Trainer::validation_loss`]).
    pub fn validation_batch(&self, samples: &[Sample]) -> PreparedBatch {
        let mut rng = noise_rng(self.config.seed, 0, 0x7A11);
        PreparedBatch::new(&self.config, samples, &mut rng, self.step)
    }

    /// The loss of `batch` (see [`Trainer::validation_batch`]) under the EMA weights, without
    /// training.
    pub fn validation_loss(&mut self, batch: &PreparedBatch) -> f32 {
        let live = std::mem::replace(&mut self.network.params.values, self.ema.clone());
        let loss = ops::on_worker(|| self.loss(batch, false));
        self.network.params.values = live;
        loss
    }

    /// The EMA network, as the daemon loads it.
    pub fn ema_network(&self) -> Network {
        let mut n = self.network.clone();
        n.params.values.clone_from(&self.ema);
        n
    }

    /// Writes the EMA weights as a policy checkpoint with `info`.
    pub fn save_policy(
        &self,
        path: &Path,
        info: &HashMap<String, String>,
    ) -> Result<(), TrainError> {
        let mut info = info.clone();
        info.insert("train-step".into(), self.step.to_string());
        Ok(checkpoint::save(path, &self.ema_network(), &info)?)
    }

    /// Writes the whole state (weights, EMA, moments, step, config) for resuming.
    pub fn save_state(&self, path: &Path) -> Result<(), TrainError> {
        let io = |source| TrainError::io(path, source);
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let buffers = [
            ("params", bytes(&self.network.params.values)),
            ("ema", bytes(&self.ema)),
            ("adam.m", bytes(&self.optimizer.m)),
            ("adam.v", bytes(&self.optimizer.v)),
        ];
        let len = self.network.params.len();
        let views = buffers
            .iter()
            .map(|(name, data)| {
                TensorView::new(Dtype::F32, vec![len], data)
                    .map(|v| (*name, v))
                    .map_err(|e| io(std::io::Error::other(e)))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let config =
            serde_json::to_string(&self.config).map_err(|e| io(std::io::Error::other(e)))?;
        let meta = HashMap::from([
            ("format".to_owned(), "matchingd-train-state".to_owned()),
            ("step".to_owned(), self.step.to_string()),
            ("adam-step".to_owned(), self.optimizer.step.to_string()),
            ("config".to_owned(), config),
        ]);
        let data =
            safetensors::serialize(views, Some(meta)).map_err(|e| io(std::io::Error::other(e)))?;
        let tmp = path.with_extension("partial");
        std::fs::write(&tmp, data).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Resumes from a state written by [`Trainer::save_state`]; refuses a state of another config.
    pub fn resume(path: &Path, config: TrainConfig) -> Result<Self, TrainError> {
        let p = path.display().to_string();
        let bad = |reason: String| TrainError::State {
            path: p.clone(),
            reason,
        };
        let data = std::fs::read(path).map_err(|source| TrainError::io(path, source))?;
        let (_, header) = SafeTensors::read_metadata(&data).map_err(|e| bad(e.to_string()))?;
        let tensors = SafeTensors::deserialize(&data).map_err(|e| bad(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some("matchingd-train-state") {
            return Err(bad("not a matchingd training state".into()));
        }
        let saved: TrainConfig =
            serde_json::from_str(meta.get("config").map_or("", String::as_str))
                .map_err(|e| bad(format!("its config: {e}")))?;
        if saved != config {
            return Err(bad(format!(
                "it was written by a run with another config; this run's differs in: {}",
                differences(&saved, &config)
            )));
        }
        let mut trainer = Self::new(config).map_err(|e| bad(e.to_string()))?;
        let read = |name: &str, into: &mut Vec<f32>| -> Result<(), TrainError> {
            let t = tensors
                .tensor(name)
                .map_err(|_| bad(format!("no tensor {name}")))?;
            if t.shape() != [into.len()] {
                return Err(bad(format!("tensor {name} has shape {:?}", t.shape())));
            }
            for (v, b) in into.iter_mut().zip(t.data().chunks_exact(4)) {
                *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            Ok(())
        };
        read("params", &mut trainer.network.params.values)?;
        read("ema", &mut trainer.ema)?;
        read("adam.m", &mut trainer.optimizer.m)?;
        read("adam.v", &mut trainer.optimizer.v)?;
        let number = |key: &str| -> Result<u64, TrainError> {
            meta.get(key)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| bad(format!("no {key}")))
        };
        trainer.step = number("step")?;
        trainer.optimizer.step = number("adam-step")?;
        Ok(trainer)
    }
}

/// The top-level config fields in which `a` and `b` differ.
fn differences(a: &TrainConfig, b: &TrainConfig) -> String {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return "?".into();
    };
    let keys: Vec<String> = a
        .iter()
        .filter(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k} (saved {v}, now {})",
                b.get(k).map_or("-".into(), |x| x.to_string())
            )
        })
        .collect();
    keys.join(", ")
}
