//! A training run in a folder: `config.json`, `log.csv` (step, loss, validation loss, learning
//! rate, samples/s), `state.safetensors` (to resume), `policy.safetensors` (the EMA weights the
//! daemon loads) and `loss.svg` (the curves).

use std::{
    collections::HashMap,
    io::Write,
    path::{Path, PathBuf},
    sync::mpsc,
    time::Instant,
};

use matching_plot::{Axis, LineChart, PALETTE, Series};

use crate::{
    data::{DataError, Sample, TaskSet},
    sets::{Pool, SetSource},
    trainer::{PreparedBatch, TrainConfig, TrainError, Trainer, batch_samples},
};

/// Where and how often a run writes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run folder.
    pub dir: PathBuf,
    /// Steps between validation losses and log lines.
    pub log_every: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Continue from `state.safetensors` in `dir`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
}

/// A log line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogLine {
    /// Steps done.
    pub step: u64,
    /// Mean training loss since the previous line.
    pub loss: f32,
    /// Validation loss (EMA weights), when there is validation data.
    pub validation: Option<f32>,
    /// Learning rate.
    pub lr: f32,
    /// Training samples per second since the previous line.
    pub samples_per_s: f32,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::io(path, source)
}

/// Runs (or resumes) training to `config.steps`, from `init`'s weights when given (a fresh
/// initialisation otherwise), on the task-set files `train` or, with `config.generate` (and no
/// files), on sets generated while it runs; returns the log.
pub fn run(
    config: TrainConfig,
    init: Option<matching_policy::network::Network>,
    train: Vec<PathBuf>,
    validation: &[TaskSet],
    options: &RunOptions,
) -> Result<Vec<LogLine>, TrainError> {
    let source = match config.generate {
        None if train.is_empty() => return Err(TrainError::NoSamples(0)),
        None => SetSource::Files {
            files: train,
            seed: config.seed,
        },
        Some(generate) if train.is_empty() => SetSource::Generated(generate),
        Some(_) => {
            return Err(DataError::GenerateSettings(
                "a run trains on generated sets or on files, not both".into(),
            )
            .into());
        }
    };
    let dir = &options.dir;
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let state_path = dir.join("state.safetensors");
    let config_path = dir.join("config.json");
    let log_path = dir.join("log.csv");
    let mut trainer = if options.resume && state_path.exists() {
        Trainer::resume(&state_path, config)?
    } else if let Some(network) = init {
        Trainer::from_network(config, network)
    } else {
        Trainer::new(config).map_err(|e| TrainError::State {
            path: config_path.display().to_string(),
            reason: e.to_string(),
        })?
    };
    let json = serde_json::to_string_pretty(&config)
        .map_err(|e| io_err(&config_path)(std::io::Error::other(e)))?;
    std::fs::write(&config_path, json).map_err(io_err(&config_path))?;
    let mut log = read_log(&log_path, trainer.step);
    let mut log_file = std::fs::File::create(&log_path).map_err(io_err(&log_path))?;
    writeln!(log_file, "step,loss,validation_loss,lr,samples_per_s").map_err(io_err(&log_path))?;
    for l in &log {
        write_line(&mut log_file, l).map_err(io_err(&log_path))?;
    }
    let validation_samples: Vec<Sample> = if validation.is_empty() {
        Vec::new()
    } else {
        batch_samples(validation, &config, 0, 0x5A11_DA7E)?
    };
    // One batch for the whole run: the same samples and noise at every log line.
    let validation_batch =
        (!validation_samples.is_empty()).then(|| trainer.validation_batch(&validation_samples));

    // Batches are drawn and built (the graph batch, its encodings and edges, the noised actions
    // and their targets) on a second thread, in step order, while the step before runs, from
    // the window of sets that a third reads (or generates) ahead of need.
    let (tx, rx) = mpsc::sync_channel::<Result<PreparedBatch, TrainError>>(2);
    let first = trainer.step;
    let producer = std::thread::spawn(move || {
        let mut pool = match Pool::starting_at(source, config.window, first) {
            Ok(pool) => pool,
            Err(e) => {
                let _ = tx.send(Err(e.into()));
                return;
            }
        };
        for step in first..config.steps {
            let batch = pool
                .at(step)
                .map_err(TrainError::from)
                .and_then(|sets| batch_samples(sets, &config, step, 0))
                .map(|samples| Trainer::prepare_step(&config, step, &samples));
            if tx.send(batch).is_err() {
                return;
            }
        }
    });
    let bar = options.progress.then(|| {
        let bar = indicatif::ProgressBar::new(config.steps);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} steps, {msg} (eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(first);
        bar
    });
    let (mut loss_sum, mut loss_n) = (0.0f64, 0u64);
    let mut since = Instant::now();
    while trainer.step < config.steps {
        let prepared = rx.recv().map_err(|_| DataError::ReaderStopped)??;
        let report = trainer.train_prepared(&prepared);
        loss_sum += report.loss as f64;
        loss_n += 1;
        let step = trainer.step;
        if step % options.log_every == 0 || step == config.steps {
            let elapsed = since.elapsed().as_secs_f32().max(1e-6);
            let line = LogLine {
                step,
                loss: (loss_sum / loss_n as f64) as f32,
                validation: validation_batch
                    .as_ref()
                    .map(|batch| trainer.validation_loss(batch)),
                lr: report.lr,
                samples_per_s: (loss_n as usize * config.batch) as f32 / elapsed,
            };
            write_line(&mut log_file, &line).map_err(io_err(&log_path))?;
            if let Some(bar) = &bar {
                bar.set_message(format!(
                    "loss {:.4}{}, {:.0} samples/s",
                    line.loss,
                    line.validation
                        .map(|v| format!(", val {v:.4}"))
                        .unwrap_or_default(),
                    line.samples_per_s
                ));
            }
            log.push(line);
            (loss_sum, loss_n) = (0.0, 0);
            since = Instant::now();
        }
        if step % options.checkpoint_every == 0 || step == config.steps {
            checkpoint(&trainer, dir, &log)?;
        }
        if let Some(bar) = &bar {
            bar.set_position(step);
        }
    }
    drop(rx);
    let _ = producer.join();
    if let Some(bar) = bar {
        bar.finish();
    }
    Ok(log)
}

fn checkpoint(trainer: &Trainer, dir: &Path, log: &[LogLine]) -> Result<(), TrainError> {
    trainer.save_state(&dir.join("state.safetensors"))?;
    let last = log.last();
    let info = HashMap::from([
        (
            "train-loss".to_owned(),
            last.map_or(String::new(), |l| l.loss.to_string()),
        ),
        (
            "validation-loss".to_owned(),
            last.and_then(|l| l.validation)
                .map_or(String::new(), |v| v.to_string()),
        ),
    ]);
    trainer.save_policy(&dir.join("policy.safetensors"), &info)?;
    loss_chart(log, &dir.join("loss.svg"))
}

fn write_line(f: &mut std::fs::File, l: &LogLine) -> std::io::Result<()> {
    writeln!(
        f,
        "{},{},{},{},{}",
        l.step,
        l.loss,
        l.validation.map(|v| v.to_string()).unwrap_or_default(),
        l.lr,
        l.samples_per_s
    )
}

/// Draws `run_dir/loss.svg` again from `run_dir/log.csv` (a run's curves, e.g. after the chart
/// changed); returns the log lines drawn.
pub fn redraw_loss_chart(run_dir: &Path) -> Result<usize, TrainError> {
    let path = run_dir.join("log.csv");
    let log = read_log(&path, u64::MAX);
    if log.is_empty() {
        return Err(TrainError::io(
            &path,
            std::io::Error::new(std::io::ErrorKind::InvalidData, "no log lines to draw"),
        ));
    }
    loss_chart(&log, &run_dir.join("loss.svg"))?;
    Ok(log.len())
}

/// The log lines of an earlier run up to `step` (a resumed run continues its log).
fn read_log(path: &Path, step: u64) -> Vec<LogLine> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            Some(LogLine {
                step: f.first()?.parse().ok()?,
                loss: f.get(1)?.parse().ok()?,
                validation: f.get(2).and_then(|v| v.parse().ok()),
                lr: f.get(3)?.parse().ok()?,
                samples_per_s: f.get(4)?.parse().ok()?,
            })
        })
        .filter(|l| l.step <= step)
        .collect()
}

/// Draws the training (blue) and validation (red) loss on a log scale against the step (SVG).
pub fn loss_chart(log: &[LogLine], path: &Path) -> Result<(), TrainError> {
    let chart = LineChart {
        title: "training loss".into(),
        x: Axis::linear("step"),
        y: Axis::log("loss (mse)"),
        series: vec![
            Series::new(
                "training",
                PALETTE[0],
                log.iter()
                    .map(|l| (l.step as f64, f64::from(l.loss)))
                    .collect(),
            ),
            Series::new(
                "validation (ema)",
                PALETTE[1],
                log.iter()
                    .filter_map(|l| Some((l.step as f64, f64::from(l.validation?))))
                    .collect(),
            ),
        ],
    };
    chart
        .draw(640, 360)
        .map_err(|e| TrainError::io(path, std::io::Error::other(e)))?
        .write(path)
        .map_err(io_err(path))
}
