//! The policy engine on this machine's CPU: one chunk of the diffusion policy (K = 8, N = 2 demos
//! × L = 10 frames, 4 DDIM steps, default network) with the demo segment recomputed (cold: a new
//! episode or node selection) and cached (warm: the next chunk of an episode), p50 / p99, its
//! FLOP count and the ratio to the machine's matmul peak measured in the same run; and training
//! throughput (forward + backward + clipping + AdamW, batch 32; each sample with its own demos,
//! and 4 samples per demo set as the trainer batches them; the step on a rayon worker as the
//! trainer runs it) beside two bounds of the same work: its matmuls replayed alone (matmul-only),
//! and its matmuls plus its other ops' memory passes replayed alone (each pass reading and
//! writing the values its op must, every tensor once). Both replays reuse one set of buffers,
//! so they run from cache where the step streams from memory: the bounds are optimistic. A
//! step at the baseline vector width (`engine::simd`) is measured beside the best one.
//!
//! `cargo run --release -p matching-bench --bin policy-engine [-- --quick] [--width W] [--blocks B]
//! [--device gpu]` (another network size than the default, to weigh a size's latency against its
//! learning; `--device gpu`: the same chunks on the first wgpu adapter, beside the CPU's)

use std::time::Instant;

use hdrhistogram::Histogram;
use matching_bench::{chunk_batch, full_graph, training_batch, training_output_gradient};
use matching_correspond::KeypointGraph;
use matching_policy::{
    DiffusionPolicy, Policy,
    diffusion::SamplerConfig,
    engine::{
        ops::{self, MatmulShape, MemoryPass, Operand},
        optim::{AdamW, AdamWConfig, clip_global_norm},
        params::Rng,
        simd::{self, Level},
    },
    input::Segment,
    network::{NetConfig, Network, Workspace},
};

/// GFLOP/s of faer on a large square matmul (the machine's matmul peak).
fn matmul_peak() -> f64 {
    let n = 768;
    let a = vec![1.0f32; n * n];
    let b = vec![0.5f32; n * n];
    let mut c = vec![0.0f32; n * n];
    ops::matmul(
        &mut c,
        Operand::new(&a, n, n),
        Operand::new(&b, n, n),
        false,
    );
    let reps = 10;
    let t = Instant::now();
    for _ in 0..reps {
        ops::matmul(
            &mut c,
            Operand::new(&a, n, n),
            Operand::new(&b, n, n),
            false,
        );
    }
    2.0 * (n * n * n * reps) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// Seconds per call of `run` (after one call to warm up), over 5 calls.
fn seconds_per_run(mut run: impl FnMut()) -> f64 {
    run();
    let reps = 5;
    let t = Instant::now();
    for _ in 0..reps {
        run();
    }
    t.elapsed().as_secs_f64() / reps as f64
}

/// Seconds to run `shapes` alone, on buffers of their sizes (one set, reused).
fn replay(shapes: &[MatmulShape]) -> f64 {
    let max = |f: fn(&MatmulShape) -> usize| shapes.iter().map(f).max().unwrap_or(0);
    let mut a = vec![0.1f32; max(|s| s.m * s.k)];
    let mut b = vec![0.2f32; max(|s| s.k * s.n)];
    let mut c = vec![0.0f32; max(|s| s.m * s.n)];
    let run = || {
        for s in shapes {
            let (a, b) = (&mut a[..s.m * s.k], &mut b[..s.k * s.n]);
            let a = if s.a_transposed {
                Operand::new(a, s.k, s.m).t()
            } else {
                Operand::new(a, s.m, s.k)
            };
            let b = if s.b_transposed {
                Operand::new(b, s.n, s.k).t()
            } else {
                Operand::new(b, s.k, s.n)
            };
            ops::matmul(&mut c[..s.m * s.n], a, b, true);
        }
    };
    seconds_per_run(run)
}

/// Seconds to run `passes` alone: each reads its values (a sum) and writes its values, split
/// across rayon's threads from the same size as the ops split theirs, on one pair of buffers.
fn replay_passes(passes: &[MemoryPass]) -> f64 {
    use rayon::prelude::*;
    let max = passes
        .iter()
        .map(|p| p.read.max(p.written))
        .max()
        .unwrap_or(0);
    let src = vec![0.5f32; max];
    let mut dst = vec![0.0f32; max];
    let threads = rayon::current_num_threads();
    let run = || {
        let mut total = 0.0f32;
        for p in passes {
            let chunk = |n: usize| {
                if n >= ops::PARALLEL_VALUES {
                    n.div_ceil(threads).max(1)
                } else {
                    n.max(1)
                }
            };
            total += src[..p.read]
                .par_chunks(chunk(p.read))
                .map(|c| {
                    let mut acc = [0.0f32; 8];
                    for block in c.chunks(8) {
                        for (a, v) in acc.iter_mut().zip(block) {
                            *a += v;
                        }
                    }
                    acc.iter().sum::<f32>()
                })
                .sum::<f32>();
            dst[..p.written]
                .par_chunks_mut(chunk(p.written))
                .for_each(|c| c.fill(total));
        }
        std::hint::black_box(&dst);
    };
    seconds_per_run(run)
}

fn percentile_ms(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e6
}

/// One training step on `graphs` (batch = their number, `per_context` samples sharing each demo
/// set), the engine's own loops at `level` at most: its time, and the time of its matmuls
/// replayed alone.
fn training_step(
    net: &Network,
    graphs: &[KeypointGraph],
    per_context: usize,
    level: Level,
    reps: usize,
    rng: &mut Rng,
) -> serde_json::Value {
    let batch_size = graphs.len();
    let batch = training_batch(&net.config, graphs, per_context, rng);
    let mut train_net = net.clone();
    let mut ws = Workspace::default();
    let mut grads = vec![0.0f32; net.params.len()];
    let mut opt = AdamW::new(AdamWConfig::default(), train_net.params.decay_mask());
    let d_out = training_output_gradient(&batch);
    let mut step = |net: &mut Network, ws: &mut Workspace, grads: &mut Vec<f32>| {
        grads.fill(0.0);
        net.forward(ws, &batch);
        net.backward(ws, &batch, &d_out, grads, false);
        clip_global_norm(grads, 1.0);
        opt.update(&mut net.params.values, grads, 1e-5);
    };
    // Both on a rayon worker, as the trainer runs its steps.
    let (step_s, work) = ops::on_worker(|| {
        simd::with_level(level, || {
            step(&mut train_net, &mut ws, &mut grads);
            let ((), work) = ops::log_work(|| step(&mut train_net, &mut ws, &mut grads));
            let t = Instant::now();
            for _ in 0..reps {
                step(&mut train_net, &mut ws, &mut grads);
            }
            (t.elapsed().as_secs_f64() / reps as f64, work)
        })
    });
    let shapes = &work.matmuls;
    let matmul_s = ops::on_worker(|| replay(shapes));
    let passes_s = ops::on_worker(|| replay_passes(&work.passes));
    let pass_values: usize = work.passes.iter().map(|p| p.read + p.written).sum();
    let matmul_flop: usize = shapes.iter().map(|s| 2 * s.m * s.k * s.n).sum();
    serde_json::json!({
        "batch": batch_size,
        "samples_per_demo_set": per_context,
        "elementwise_simd": format!("{:?}", level.min(simd::level())),
        "step_ms": step_s * 1e3,
        "samples_per_s": batch_size as f64 / step_s,
        "matmul_only_ms": matmul_s * 1e3,
        "matmul_bound_samples_per_s": batch_size as f64 / matmul_s,
        "share_of_matmul_bound": matmul_s / step_s,
        "memory_passes_only_ms": passes_s * 1e3,
        "memory_pass_mb_per_step": pass_values as f64 * 4.0 / 1e6,
        "matmul_and_pass_bound_samples_per_s": batch_size as f64 / (matmul_s + passes_s),
        "share_of_matmul_and_pass_bound": (matmul_s + passes_s) / step_s,
        "matmul_gflop_per_step": matmul_flop as f64 / 1e9,
        "matmul_calls_per_step": shapes.len(),
    })
}

/// The policy engine's chunk and training step on this CPU, beside its bounds.
#[derive(clap::Parser)]
struct Args {
    /// Fewer chunks and steps (a quick look, wider intervals).
    #[arg(long)]
    quick: bool,
    /// The network's width (default: the default network's).
    #[arg(long)]
    width: Option<usize>,
    /// The network's transformer blocks (default: the default network's).
    #[arg(long)]
    blocks: Option<usize>,
    /// Where the chunk runs: `cpu`, or `gpu` (the first wgpu adapter, beside the CPU's chunk in
    /// the same run; training stays on the CPU).
    #[arg(long, value_enum, default_value_t = Device::Cpu)]
    device: Device,
}

/// Where the chunk runs (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Device {
    /// The CPU engine.
    Cpu,
    /// The first wgpu adapter (`matching_policy_gpu`).
    Gpu,
}

/// Chunk latencies of `policy` on `graph`: cold (every chunk a new episode) and warm (the chunks
/// of one episode, one after another), `chunks` of each after 5 to warm up.
fn chunk_latencies(
    policy: &mut DiffusionPolicy,
    graph: &KeypointGraph,
    chunks: usize,
) -> anyhow::Result<[Histogram<u64>; 2]> {
    let mut cold = Histogram::<u64>::new(3)?;
    let mut warm = Histogram::<u64>::new(3)?;
    for (histogram, reset) in [(&mut cold, true), (&mut warm, false)] {
        for i in 0..chunks + 5 {
            if reset {
                policy.reset();
            }
            let t = Instant::now();
            policy.predict(graph, &[])?;
            if i >= 5 {
                histogram.record(t.elapsed().as_nanos() as u64)?;
            }
        }
    }
    Ok([cold, warm])
}

fn main() -> anyhow::Result<()> {
    let args: Args = clap::Parser::parse();
    let quick = args.quick;
    let mut config = NetConfig::default();
    config.width = args.width.unwrap_or(config.width);
    config.blocks = args.blocks.unwrap_or(config.blocks);
    config.validate()?;
    let threads = rayon::current_num_threads();
    let peak = matmul_peak();
    let mut rng = Rng::new(1);
    let net = Network::new(config, 1)?;
    let params = net.params.len();

    // One chunk, cold and warm.
    let g = full_graph(&mut rng, 2);
    let mut policy = DiffusionPolicy::new(net.clone(), SamplerConfig::default());
    let chunks = if quick { 30 } else { 300 };
    let [cold, warm] = chunk_latencies(&mut policy, &g, chunks)?;
    // The same chunks on the device, beside the CPU's.
    let on_device = match args.device {
        Device::Cpu => serde_json::Value::Null,
        Device::Gpu => {
            let forward = matching_policy_gpu::GpuForward::new(&net)?;
            let mut policy = DiffusionPolicy::on(Box::new(forward), SamplerConfig::default());
            let [gpu_cold, gpu_warm] = chunk_latencies(&mut policy, &g, chunks)?;
            let p50 = |h: &Histogram<u64>| percentile_ms(h, 0.5);
            serde_json::json!({
                "adapter": policy.device(),
                "cold_demo_recomputed": {
                    "p50_ms": p50(&gpu_cold), "p99_ms": percentile_ms(&gpu_cold, 0.99),
                    "cpu_over_gpu_at_p50": p50(&cold) / p50(&gpu_cold),
                },
                "warm_demo_cached": {
                    "p50_ms": p50(&gpu_warm), "p99_ms": percentile_ms(&gpu_warm, 0.99),
                    "cpu_over_gpu_at_p50": p50(&warm) / p50(&gpu_warm),
                },
            })
        }
    };
    // FLOPs of a chunk: demo (cold only) + current + 4 × action segment.
    let batch = chunk_batch(&config, &g, &[[0.0; 7]; 8]);
    let steps = SamplerConfig::default().steps;
    let demo_flop = 2 * net.forward_macs(&batch, &[Segment::Demo]);
    let current_flop = 2 * net.forward_macs(&batch, &[Segment::Current]);
    let action_flop = 2 * net.forward_macs(&batch, &[Segment::Action]);
    let warm_flop = current_flop + steps * action_flop;
    let cold_flop = demo_flop + warm_flop;
    let gflops = |flop: usize, ms: f64| flop as f64 / (ms / 1e3) / 1e9;

    // Training: batch 32 (demos 1 or 2), forward + backward + clip + AdamW; each sample with its
    // own demos, and as the trainer batches them, 4 samples per shared demo set.
    let batch_size = 32;
    let graphs: Vec<KeypointGraph> = (0..batch_size)
        .map(|i| full_graph(&mut rng, 1 + i % 2))
        .collect();
    let reps = if quick { 3 } else { 10 };
    // The engine's loops at this CPU's best vector width, and (4 per set) at the baseline's.
    let training: Vec<serde_json::Value> =
        [(1, Level::Avx512), (4, Level::Avx512), (4, Level::Base)]
            .into_iter()
            .map(|(per_context, level)| {
                training_step(&net, &graphs, per_context, level, reps, &mut rng)
            })
            .collect();

    let report = serde_json::json!({
        "machine": { "threads": threads, "matmul_peak_gflops": peak },
        "network": { "config": config, "parameters": params },
        "chunk": {
            "shape": "K=8, N=2 demos x L=10 frames, 16 scene + 6 gripper nodes, 32-point groups, 4 DDIM steps",
            "chunks": chunks,
            "cold_demo_recomputed": {
                "p50_ms": percentile_ms(&cold, 0.5), "p99_ms": percentile_ms(&cold, 0.99),
                "mflop": cold_flop as f64 / 1e6,
                "gflops_at_p50": gflops(cold_flop, percentile_ms(&cold, 0.5)),
                "share_of_peak_at_p50": gflops(cold_flop, percentile_ms(&cold, 0.5)) / peak,
            },
            "warm_demo_cached": {
                "p50_ms": percentile_ms(&warm, 0.5), "p99_ms": percentile_ms(&warm, 0.99),
                "mflop": warm_flop as f64 / 1e6,
                "gflops_at_p50": gflops(warm_flop, percentile_ms(&warm, 0.5)),
                "share_of_peak_at_p50": gflops(warm_flop, percentile_ms(&warm, 0.5)) / peak,
            },
        },
        "chunk_on_gpu": on_device,
        "training": training,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
