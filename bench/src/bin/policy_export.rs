//! The Rust half of the PyTorch side-by-side (`bench/pytorch/compare.py` runs it): the default
//! checkpoint's network on a chunk's batch (N = 2 demos × L = 10 frames, K = 8) and on a training
//! batch (32 samples, 4 per demo set, as `policy-engine` measures), written with the network's
//! outputs and the training batch's parameter gradients to `OUT/batches.safetensors`
//! ([`matching_bench::export`]), the checkpoint beside it (`OUT/policy.safetensors`); and, timed
//! on this machine's rayon threads, the same work the Python side times:
//! - `chunk_passes`: a warm chunk's network passes (the current segment once, the action segment
//!   once per DDIM step, the demo segment cached), each chunk on a rayon worker as the daemon
//!   runs it;
//! - `chunk`: the whole warm chunk (`DiffusionPolicy::predict`: the passes, each step's action
//!   inputs, the rigid fits and DDIM's update), for reference;
//! - `training_step`: forward, backward (encoder frozen), global-norm clipping and AdamW.
//!
//! Prints the timings as JSON.
//!
//! `cargo run --release -p matching-bench --bin policy-export -- --out DIR [--quick]`

use std::{path::PathBuf, time::Instant};

use matching_bench::{
    chunk_batch, export::Tensors, full_graph, training_batch, training_output_gradient,
};
use matching_correspond::KeypointGraph;
use matching_policy::{
    DiffusionPolicy, Policy,
    checkpoint::{self, EMBEDDED},
    diffusion::SamplerConfig,
    engine::{
        ops,
        optim::{AdamW, AdamWConfig, clip_global_norm},
        params::Rng,
    },
    input::Segment,
    network::{OUTPUT_WIDTH, Workspace},
};

/// Writes the policy network's batches for the PyTorch comparison and times the same passes.
#[derive(clap::Parser)]
struct Args {
    /// Where to write `batches.safetensors` and `policy.safetensors` (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Fewer chunks and steps.
    #[arg(long)]
    quick: bool,
}

/// Milliseconds at quantile `q` of `times_s` (seconds).
fn percentile_ms(times_s: &mut [f64], q: f64) -> f64 {
    times_s.sort_by(f64::total_cmp);
    let i = ((times_s.len() - 1) as f64 * q).round() as usize;
    times_s[i] * 1e3
}

/// `runs` timings of `run` (in seconds) after `warmup` untimed runs; the first error ends it.
fn timings(
    warmup: usize,
    runs: usize,
    mut run: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Vec<f64>> {
    for _ in 0..warmup {
        run()?;
    }
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            run()?;
            Ok(t.elapsed().as_secs_f64())
        })
        .collect()
}

fn summary(mut times_s: Vec<f64>) -> serde_json::Value {
    serde_json::json!({
        "runs": times_s.len(),
        "p50_ms": percentile_ms(&mut times_s, 0.5),
        "p99_ms": percentile_ms(&mut times_s, 0.99),
    })
}

fn main() -> anyhow::Result<()> {
    let args: Args = clap::Parser::parse();
    std::fs::create_dir_all(&args.out)?;
    let net = checkpoint::embedded()?.network;
    let config = net.config;
    std::fs::write(args.out.join("policy.safetensors"), EMBEDDED)?;
    let steps = SamplerConfig::default().steps;
    let (chunks, train_steps) = if args.quick { (50, 5) } else { (500, 30) };
    let mut rng = Rng::new(1);
    let mut tensors = Tensors::default();

    // A chunk's batch: noisy actions at the first DDIM level.
    let graph = full_graph(&mut rng, 2);
    let noise = std::array::from_fn(|_| std::array::from_fn(|_| rng.normal()));
    let chunk = chunk_batch(&config, &graph, &noise);
    let mut ws = Workspace::default();
    let output = net.forward(&mut ws, &chunk).to_vec();
    tensors.batch("chunk", &chunk, &config);
    tensors.f32(
        "chunk.output",
        &[output.len() / OUTPUT_WIDTH, OUTPUT_WIDTH],
        &output,
    );
    tensors.meta("chunk.ddim_steps", steps);

    // A training batch, its outputs and its gradients (before clipping).
    let graphs: Vec<KeypointGraph> = (0..32).map(|i| full_graph(&mut rng, 1 + i % 2)).collect();
    let train = training_batch(&config, &graphs, 4, &mut rng);
    let d_out = training_output_gradient(&train);
    let mut train_ws = Workspace::default();
    let mut grads = vec![0.0f32; net.params.len()];
    let output = net.forward(&mut train_ws, &train).to_vec();
    net.backward(&mut train_ws, &train, &d_out, &mut grads, false);
    tensors.batch("train", &train, &config);
    tensors.f32(
        "train.output",
        &[output.len() / OUTPUT_WIDTH, OUTPUT_WIDTH],
        &output,
    );
    tensors.meta("train.output_gradient", d_out[0]);
    for e in &net.params.entries {
        tensors.f32(
            &format!("train.grad.{}", e.name),
            &e.shape,
            &grads[e.range.clone()],
        );
    }
    tensors.write(&args.out.join("batches.safetensors"))?;

    // The warm chunk's passes: the demo segment once, then per chunk the current and the action
    // segment `steps` times, each chunk on a rayon worker.
    net.forward_segment(&mut ws, &chunk, Segment::Demo);
    let chunk_passes = timings(10, chunks, || {
        ops::on_worker(|| {
            net.forward_segment(&mut ws, &chunk, Segment::Current);
            for _ in 0..steps {
                net.forward_segment(&mut ws, &chunk, Segment::Action);
            }
        });
        Ok(())
    })?;
    let mut policy = DiffusionPolicy::new(net.clone(), SamplerConfig::default());
    let whole_chunk = timings(10, chunks, || {
        policy.predict(&graph, &[])?;
        Ok(())
    })?;

    // The training step, as `policy-engine` runs it.
    let mut train_net = net.clone();
    let mut opt = AdamW::new(AdamWConfig::default(), train_net.params.decay_mask());
    let step = ops::on_worker(|| {
        timings(2, train_steps, || {
            grads.fill(0.0);
            train_net.forward(&mut train_ws, &train);
            train_net.backward(&mut train_ws, &train, &d_out, &mut grads, false);
            clip_global_norm(&mut grads, 1.0);
            opt.update(&mut train_net.params.values, &grads, 1e-5);
            Ok(())
        })
    })?;
    let mut step_s = step.clone();
    let samples_per_s = train.samples() as f64 / (percentile_ms(&mut step_s, 0.5) / 1e3);

    let report = serde_json::json!({
        "engine": "matching-policy",
        "threads": rayon::current_num_threads(),
        "network": config,
        "parameters": net.params.len(),
        "chunk_passes": summary(chunk_passes),
        "chunk": summary(whole_chunk),
        "training_step": summary(step),
        "training_batch": train.samples(),
        "training_samples_per_s_at_p50": samples_per_s,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
