//! The wgpu forward pass against the CPU engine on the same network and batch.

#![allow(clippy::expect_used, clippy::panic)]

use matching_policy::{
    engine::params::Rng,
    input::{Batch, Context},
    network::{EncoderConfig, NetConfig, Network, Workspace},
    synthetic::{self, GraphShape},
};
use matching_policy_gpu::{GpuError, GpuNetwork};

fn check(config: NetConfig, shape: GraphShape, samples: usize, seed: u64) {
    let mut rng = Rng::new(seed);
    let mut network = Network::new(config, seed).expect("config");
    // Non-trivial norms and biases.
    for v in network.params.values.iter_mut() {
        *v += 0.05 * rng.normal();
    }
    let gpu = match GpuNetwork::new(&network) {
        Ok(g) => g,
        Err(GpuError::NoAdapter) => {
            eprintln!("skipping the wgpu agreement test: {}", GpuError::NoAdapter);
            return;
        }
        Err(e) => panic!("{e}"),
    };
    eprintln!("wgpu adapter: {}", gpu.adapter_name());
    let graphs: Vec<_> = (0..samples)
        .map(|_| synthetic::graph(&mut rng, &shape))
        .collect();
    let contexts: Vec<Context<'_>> = graphs.iter().map(Context::from).collect();
    let k = 8;
    let mut batch = Batch::new(&config, &contexts, k);
    batch.set_actions(&synthetic::actions(&mut rng, samples * k));
    let cpu = network.forward(&mut Workspace::default(), &batch).to_vec();
    let on_gpu = gpu.forward(&batch).expect("gpu forward");
    assert_eq!(cpu.len(), on_gpu.len());
    let scale = cpu.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1e-3);
    let worst = cpu
        .iter()
        .zip(&on_gpu)
        .map(|(a, b)| (a - b).abs() / scale)
        .fold(0.0f32, f32::max);
    eprintln!(
        "largest difference: {worst:.2e} of the output scale ({} outputs)",
        cpu.len()
    );
    assert!(
        worst < 1e-4,
        "CPU and wgpu differ by {worst:.2e} of the output scale"
    );
}

#[test]
fn wgpu_forward_agrees_with_the_cpu_on_the_default_network() {
    let shape = GraphShape {
        demos: 2,
        frames: 10,
        group_points: 32,
        missing: 0.1,
    };
    check(NetConfig::default(), shape, 1, 1);
}

#[test]
fn wgpu_forward_agrees_with_the_cpu_on_a_ragged_batch() {
    let config = NetConfig {
        width: 32,
        heads: 2,
        blocks: 2,
        mlp_hidden: 48,
        encoder: EncoderConfig {
            frequencies: 6,
            hidden: 16,
            width: 16,
        },
        ..NetConfig::default()
    };
    let shape = GraphShape {
        demos: 1,
        frames: 5,
        group_points: 8,
        missing: 0.3,
    };
    check(config, shape, 3, 2);
}
