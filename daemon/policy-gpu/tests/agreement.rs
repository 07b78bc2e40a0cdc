//! The wgpu forward pass against the CPU engine on the same network and batch.

#![allow(clippy::expect_used, clippy::panic)]

use matching_policy::{
    engine::params::Rng,
    input::{Batch, Context},
    network::{EncoderConfig, NetConfig, Network, Workspace},
    synthetic::{self, GraphShape},
};
use matching_policy_gpu::{GpuError, GpuNetwork};

/// The device's `T`, or `None` (the skip said) where this machine has no adapter.
fn on_device<T>(made: Result<T, GpuError>, test: &str) -> Option<T> {
    match made {
        Ok(t) => Some(t),
        Err(GpuError::NoAdapter) => {
            eprintln!("skipping {test}: {}", GpuError::NoAdapter);
            None
        }
        Err(e) => panic!("{e}"),
    }
}

fn check(config: NetConfig, shape: GraphShape, samples: usize, seed: u64) {
    let mut rng = Rng::new(seed);
    let mut network = Network::new(config, seed).expect("config");
    // Non-trivial norms and biases.
    for v in network.params.values.iter_mut() {
        *v += 0.05 * rng.normal();
    }
    let Some(gpu) = on_device(GpuNetwork::new(&network), "the wgpu agreement test") else {
        return;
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

/// The diffusion policy's chunks on the device match the CPU's over an episode: the demo segment
/// cached on the device, the current segment rerun per chunk, the action segment per step.
#[test]
fn the_policy_on_the_device_gives_the_cpu_chunks_across_an_episode() {
    use matching_policy::{
        DiffusionPolicy, Policy, diffusion::SamplerConfig, synthetic::GraphShape,
    };
    use matching_policy_gpu::GpuForward;
    let network = Network::new(NetConfig::default(), 3).expect("config");
    let Some(forward) = on_device(GpuForward::new(&network), "the wgpu policy test") else {
        return;
    };
    let sampler = SamplerConfig { steps: 4, seed: 5 };
    let mut on_gpu = DiffusionPolicy::on(Box::new(forward), sampler);
    let mut on_cpu = DiffusionPolicy::new(network, sampler);
    let mut rng = Rng::new(4);
    let shape = GraphShape {
        demos: 2,
        frames: 10,
        group_points: 32,
        missing: 0.1,
    };
    let mut graph = synthetic::graph(&mut rng, &shape);
    for chunk in 0..3 {
        // The scene moves between chunks; the demos stay (cached on both).
        let next = synthetic::graph(&mut rng, &shape);
        graph.current = next.current;
        let cpu = on_cpu.predict(&graph, &[]).expect("cpu chunk");
        let gpu = on_gpu.predict(&graph, &[]).expect("gpu chunk");
        assert!(on_gpu.demo_cached(&graph));
        for (a, b) in cpu.iter().zip(&gpu) {
            let (ta, tb) = (a.current_from_action, b.current_from_action);
            let moved = (ta.translation - tb.translation).length();
            assert!(moved < 1e-4, "chunk {chunk}: {moved} m apart");
            assert_eq!(a.gripper_closed, b.gripper_closed, "chunk {chunk}");
        }
    }
}

/// A context segment the action segment reads must run first: the device says which.
#[test]
fn a_segment_before_its_context_is_refused() {
    use matching_policy::input::Segment;
    use matching_policy_gpu::GpuWorkspace;
    let network = Network::new(NetConfig::default(), 3).expect("config");
    let Some(gpu) = on_device(GpuNetwork::new(&network), "the segment order test") else {
        return;
    };
    let mut rng = Rng::new(2);
    let shape = GraphShape {
        demos: 1,
        frames: 4,
        group_points: 8,
        missing: 0.0,
    };
    let g = synthetic::graph(&mut rng, &shape);
    let batch = Batch::new(&network.config, &[Context::from(&g)], 8);
    let mut workspace = GpuWorkspace::default();
    let err = gpu
        .forward_segment(&mut workspace, &batch, Segment::Current)
        .expect_err("no demo segment yet");
    assert!(err.to_string().contains("demo segment"), "{err}");
    gpu.forward_segment(&mut workspace, &batch, Segment::Demo)
        .expect("demo");
    let err = gpu
        .forward_segment(&mut workspace, &batch, Segment::Action)
        .expect_err("no current segment yet");
    assert!(err.to_string().contains("Current"), "{err}");
}
