//! The network as a whole: its gradient against finite differences on a tiny config, the
//! context cache against a full recompute, and a shared demo set against a copy per sample.

#![allow(clippy::expect_used)]

use matching_graph::GraphFrame;
use matching_policy::{
    engine::params::Rng,
    input::{Batch, Context, Segment},
    network::{EncoderConfig, NetConfig, Network, Workspace},
    synthetic::{self, GraphShape},
};

fn tiny() -> NetConfig {
    NetConfig {
        width: 8,
        heads: 2,
        blocks: 2,
        mlp_hidden: 12,
        node_frequencies: 2,
        edge_frequencies: 1,
        encoder: EncoderConfig {
            frequencies: 1,
            hidden: 6,
            width: 4,
        },
    }
}

/// The fixtures' graph shape: `demos` demos of `frames` frames, small groups, a fifth of the
/// nodes missing.
fn shape(demos: usize, frames: usize) -> GraphShape {
    GraphShape {
        demos,
        frames,
        group_points: 4,
        missing: 0.2,
    }
}

/// A tiny network whose every parameter matters (non-trivial norms and biases).
fn perturbed_network(seed: u64, rng: &mut Rng) -> Network {
    let mut net = Network::new(tiny(), seed).expect("config");
    for v in net.params.values.iter_mut() {
        *v += 0.1 * rng.normal();
    }
    net
}

struct Fixture {
    demos: Vec<Vec<Vec<GraphFrame>>>,
    currents: Vec<GraphFrame>,
}

impl Fixture {
    fn new(rng: &mut Rng) -> Self {
        // Two samples: one with two demos of 3 frames, one with one demo of 2.
        let graphs = [
            synthetic::graph(rng, &shape(2, 3)),
            synthetic::graph(rng, &shape(1, 2)),
        ];
        Self {
            demos: graphs.iter().map(|g| g.demos.clone()).collect(),
            currents: graphs.iter().map(|g| g.current.clone()).collect(),
        }
    }

    fn batch(&self, config: &NetConfig, actions: usize) -> Batch {
        let contexts: Vec<Context<'_>> = self
            .demos
            .iter()
            .zip(&self.currents)
            .map(|(d, c)| Context {
                demos: d,
                current: c,
            })
            .collect();
        Batch::new(config, &contexts, actions)
    }
}

fn loss(net: &Network, batch: &Batch, weights: &[f32]) -> f64 {
    let mut ws = Workspace::default();
    let out = net.forward(&mut ws, batch);
    out.iter()
        .zip(weights)
        .map(|(o, w)| (*o as f64) * (*w as f64))
        .sum()
}

#[test]
fn network_gradient_matches_finite_differences() {
    let mut rng = Rng::new(11);
    let config = tiny();
    let mut net = perturbed_network(3, &mut rng);
    let fixture = Fixture::new(&mut rng);
    let k = 3;
    let mut batch = fixture.batch(&config, k);
    batch.set_actions(&synthetic::actions(&mut rng, 2 * k));
    assert!(batch.segments[0].spatial.frames && !batch.segments[2].spatial.frames);
    let mut ws = Workspace::default();
    let out_len = net.forward(&mut ws, &batch).len();
    let weights: Vec<f32> = (0..out_len).map(|_| rng.normal()).collect();
    let mut grads = vec![0.0; net.params.len()];
    net.forward(&mut ws, &batch);
    net.backward(&mut ws, &batch, &weights, &mut grads, true);

    // Every tensor: a few of its entries.
    let mut picked = Vec::new();
    for e in &net.params.entries {
        for _ in 0..3 {
            picked.push(e.range.start + rng.below(e.range.len()));
        }
    }
    let h = 2e-3f32;
    let (mut diff, mut norm) = (0.0f64, 0.0f64);
    let mut worst = (0.0f64, String::new());
    for &i in &picked {
        let keep = net.params.values[i];
        net.params.values[i] = keep + h;
        let up = loss(&net, &batch, &weights);
        net.params.values[i] = keep - h;
        let down = loss(&net, &batch, &weights);
        net.params.values[i] = keep;
        let numeric = (up - down) / (2.0 * h as f64);
        let analytic = grads[i] as f64;
        diff += (analytic - numeric).powi(2);
        norm += numeric.powi(2);
        let name = net
            .params
            .entries
            .iter()
            .find(|e| e.range.contains(&i))
            .map(|e| e.name.clone());
        let err = (analytic - numeric).abs() / numeric.abs().max(1e-2);
        if err > worst.0 {
            worst = (
                err,
                format!("{name:?}[{i}]: analytic {analytic:.5} numeric {numeric:.5}"),
            );
        }
    }
    let rel = (diff / norm).sqrt();
    assert!(
        rel < 1e-2,
        "gradient relative error {rel:.2e}; worst {}",
        worst.1
    );
    assert!(norm > 1e-4, "the checked gradients are all but zero");
}

#[test]
fn the_context_cache_gives_the_full_recompute() {
    let mut rng = Rng::new(12);
    let config = NetConfig::default();
    let net = Network::new(config, 5).expect("config");
    let fixture = Fixture::new(&mut rng);
    let k = 8;
    let mut batch = fixture.batch(&config, k);
    // Demo and current frames run the dense-frame kernel, actions the edge-list one.
    assert!(batch.segments[0].spatial.frames && batch.segments[1].spatial.frames);
    assert!(!batch.segments[0].identity.frames);
    let first = synthetic::actions(&mut rng, 2 * k);
    let second = synthetic::actions(&mut rng, 2 * k);

    // Context once, then two denoising steps on it.
    let mut cached = Workspace::default();
    batch.set_actions(&first);
    net.forward(&mut cached, &batch);
    batch.set_actions(&second);
    let stepped = net
        .forward_segment(&mut cached, &batch, Segment::Action)
        .to_vec();

    let mut fresh = Workspace::default();
    let full = net.forward(&mut fresh, &batch).to_vec();
    assert_eq!(stepped.len(), 2 * k * 6 * 7);
    assert_eq!(stepped, full);
    // And the actions do matter.
    batch.set_actions(&first);
    let other = net
        .forward_segment(&mut cached, &batch, Segment::Action)
        .to_vec();
    assert_ne!(other, full);
}

#[test]
fn a_network_of_another_size_takes_an_encoder_and_keeps_the_rest() {
    let source = Network::new(tiny(), 1).unwrap();
    let wider = NetConfig {
        width: 12,
        blocks: 1,
        ..tiny()
    };
    let mut target = Network::new(wider, 2).unwrap();
    let before = target.params.values.clone();
    target.copy_encoder(&source).unwrap();
    let (to, from) = (target.encoder_params(), source.encoder_params());
    assert_eq!(
        target.params.values[to.clone()],
        source.params.values[from.clone()]
    );
    assert_ne!(before[to.clone()], target.params.values[to.clone()]);
    assert_eq!(before[to.end..], target.params.values[to.end..]);
    // Another encoder does not fit.
    let other = Network::new(
        NetConfig {
            encoder: EncoderConfig {
                hidden: 7,
                ..tiny().encoder
            },
            ..tiny()
        },
        3,
    )
    .unwrap();
    let e = target.copy_encoder(&other).unwrap_err().to_string();
    assert!(e.contains("encoders differ"), "{e}");
}

#[test]
fn a_demo_set_shared_by_samples_gives_what_a_copy_for_each_gives() {
    let mut rng = Rng::new(13);
    let config = tiny();
    let net = perturbed_network(7, &mut rng);
    let fixture = Fixture::new(&mut rng);
    let extra = synthetic::frame(&mut rng, &shape(1, 1));
    // Samples 0 and 2 read demo set 0, sample 1 demo set 1.
    let currents = [&fixture.currents[0], &fixture.currents[1], &extra];
    let demos: Vec<&[Vec<GraphFrame>]> = fixture.demos.iter().map(|d| d.as_slice()).collect();
    let k = 3;
    let actions = synthetic::actions(&mut rng, 3 * k);
    let mut shared = Batch::with_shared_demos(&config, &demos, &[0, 1, 0], k);
    let mut copied = Batch::with_demos(&config, &[demos[0], demos[1], demos[0]], k);
    assert!(shared.segments[0].rows < copied.segments[0].rows);
    for batch in [&mut shared, &mut copied] {
        batch.set_current(&currents);
        batch.set_actions(&actions);
    }
    let mut ws = Workspace::default();
    let a = net.forward(&mut ws, &shared).to_vec();
    let weights: Vec<f32> = (0..a.len()).map(|_| rng.normal()).collect();
    let mut grads_shared = vec![0.0; net.params.len()];
    net.backward(&mut ws, &shared, &weights, &mut grads_shared, true);
    let mut ws = Workspace::default();
    let b = net.forward(&mut ws, &copied).to_vec();
    let mut grads_copied = vec![0.0; net.params.len()];
    net.backward(&mut ws, &copied, &weights, &mut grads_copied, true);
    let close = |x: &[f32], y: &[f32]| {
        let diff: f64 = x.iter().zip(y).map(|(p, q)| f64::from(p - q).powi(2)).sum();
        let norm: f64 = y.iter().map(|q| f64::from(*q).powi(2)).sum();
        (diff / norm).sqrt()
    };
    assert!(
        close(&a, &b) < 1e-5,
        "outputs differ: {:.2e}",
        close(&a, &b)
    );
    let g = close(&grads_shared, &grads_copied);
    assert!(g < 1e-4, "gradients differ: {g:.2e}");
    assert!(grads_copied.iter().any(|g| *g != 0.0));
}
