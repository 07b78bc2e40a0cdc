//! The learned policy: the graph network and the DDIM sampler behind the [`Policy`] trait, with
//! the demo segment cached across the chunks of an episode and the current segment across the
//! denoising steps of a chunk. The network runs wherever its [`SegmentForward`] runs it: the CPU
//! engine ([`CpuForward`]) or a device (`matching_policy_gpu::GpuForward`).

use std::path::Path;

use matching_graph::{GraphFrame, KeypointGraph};

use crate::{
    Action, CHUNK_ACTIONS, Policy, PolicyError,
    checkpoint::{self, CheckpointError},
    diffusion::{self, ActionVector, SamplerConfig, Schedule},
    engine::ops,
    input::{Batch, Segment},
    network::{Network, OUTPUT_WIDTH, Workspace},
};

/// Where the network's forward pass runs, one segment at a time on the values the earlier
/// segments left (as [`Network::forward_segment`] orders them: demo, then current, then action).
pub trait SegmentForward: Send {
    /// The network it runs.
    fn network(&self) -> &Network;
    /// Where it runs, for logs ("cpu", or the adapter's name).
    fn device(&self) -> String;
    /// Runs `segment` of `batch`; returns the action segment's outputs, `[action rows, 7]`
    /// (empty for the context segments).
    fn forward_segment(&mut self, batch: &Batch, segment: Segment) -> Result<&[f32], PolicyError>;
}

/// The network on this machine's CPU engine, with its workspace.
#[derive(Debug, Clone)]
pub struct CpuForward {
    network: Network,
    workspace: Workspace,
}

impl CpuForward {
    /// `network` on the CPU.
    pub fn new(network: Network) -> Self {
        Self {
            network,
            workspace: Workspace::default(),
        }
    }
}

impl SegmentForward for CpuForward {
    fn network(&self) -> &Network {
        &self.network
    }

    fn device(&self) -> String {
        "cpu".to_owned()
    }

    fn forward_segment(&mut self, batch: &Batch, segment: Segment) -> Result<&[f32], PolicyError> {
        Ok(self
            .network
            .forward_segment(&mut self.workspace, batch, segment))
    }
}

/// The correspondence-aware diffusion policy.
pub struct DiffusionPolicy {
    forward: Box<dyn SegmentForward>,
    schedule: Schedule,
    sampler: SamplerConfig,
    /// The demos whose segment the batch and the workspace hold, and that batch.
    cached: Option<(Vec<Vec<GraphFrame>>, Batch)>,
    /// Chunks predicted this episode (varies the sampler's noise from chunk to chunk).
    chunks: u64,
}

impl DiffusionPolicy {
    /// A policy on `network`, run on the CPU.
    pub fn new(network: Network, sampler: SamplerConfig) -> Self {
        Self::on(Box::new(CpuForward::new(network)), sampler)
    }

    /// A policy on the network `forward` runs.
    pub fn on(forward: Box<dyn SegmentForward>, sampler: SamplerConfig) -> Self {
        Self {
            forward,
            schedule: Schedule::default(),
            sampler,
            cached: None,
            chunks: 0,
        }
    }

    /// A policy on the checkpoint at `path`.
    pub fn from_checkpoint(path: &Path, sampler: SamplerConfig) -> Result<Self, CheckpointError> {
        Ok(Self::new(checkpoint::load(path)?.network, sampler))
    }

    /// The network.
    pub fn network(&self) -> &Network {
        self.forward.network()
    }

    /// Whether the next chunk for `graph` reuses the cached demo segment.
    pub fn demo_cached(&self, graph: &KeypointGraph) -> bool {
        self.cached
            .as_ref()
            .is_some_and(|(demos, _)| *demos == graph.demos)
    }

    /// Runs the demo segment of `graph` and caches it (with its demos, to recognise them).
    fn encode_demos(&mut self, graph: &KeypointGraph) -> Result<(), PolicyError> {
        self.cached = None;
        let batch = Batch::with_demos(
            &self.forward.network().config,
            &[&graph.demos],
            CHUNK_ACTIONS,
        );
        self.forward.forward_segment(&batch, Segment::Demo)?;
        self.cached = Some((graph.demos.clone(), batch));
        Ok(())
    }

    /// One chunk on the cached demo segment, on the calling thread.
    fn denoise_chunk(
        &mut self,
        graph: &KeypointGraph,
        seed: &[Action],
    ) -> Result<Vec<Action>, PolicyError> {
        let Some((_, batch)) = self.cached.as_mut() else {
            return Err(PolicyError::NoDemo);
        };
        batch.set_current(&[&graph.current]);
        self.forward.forward_segment(batch, Segment::Current)?;
        let seed: Vec<ActionVector> = seed
            .iter()
            .take(CHUNK_ACTIONS)
            .enumerate()
            .map(|(k, a)| diffusion::normalize(a, k))
            .collect();
        let sampler = SamplerConfig {
            seed: self.sampler.seed.wrapping_add(self.chunks),
            ..self.sampler
        };
        self.chunks += 1;
        let forward = &mut self.forward;
        let mut failed = None;
        let x0 = diffusion::sample(&self.schedule, sampler, CHUNK_ACTIONS, &seed, |x, t| {
            let nodes: Vec<_> = x
                .iter()
                .enumerate()
                .map(|(k, a)| diffusion::action_nodes(a, k, t))
                .collect();
            batch.set_actions(&nodes);
            let out = match forward.forward_segment(batch, Segment::Action) {
                Ok(out) => out,
                Err(e) => {
                    failed.get_or_insert(e);
                    return x.to_vec();
                }
            };
            let per_action = out.len() / CHUNK_ACTIONS;
            x.iter()
                .enumerate()
                .map(|(k, a)| {
                    let flow = &out[k * per_action..(k + 1) * per_action];
                    diffusion::denoised(a, flow, k).unwrap_or_else(|| {
                        failed.get_or_insert(PolicyError::NoFit(k));
                        *a
                    })
                })
                .collect()
        });
        debug_assert_eq!(OUTPUT_WIDTH, 7);
        if let Some(e) = failed {
            return Err(e);
        }
        Ok(x0
            .iter()
            .enumerate()
            .map(|(k, x)| diffusion::denormalize(x, k))
            .collect())
    }
}

impl Policy for DiffusionPolicy {
    fn name(&self) -> &'static str {
        "diffusion"
    }

    fn device(&self) -> String {
        self.forward.device()
    }

    /// A chunk that recomputes the demo segment runs on a rayon worker ([`ops::on_worker`]): its
    /// parallel ops then split by joins instead of each sending its job to the pool from the
    /// caller's thread (a cold chunk's p50 on 2 cores fell by a quarter, `bench/RESULTS.md`). A
    /// chunk on cached demos has no op large enough to split, so it stays on the caller's thread.
    fn predict(
        &mut self,
        graph: &KeypointGraph,
        seed: &[Action],
    ) -> Result<Vec<Action>, PolicyError> {
        if graph.demos.iter().all(Vec::is_empty) {
            return Err(PolicyError::NoDemo);
        }
        if self.demo_cached(graph) {
            self.denoise_chunk(graph, seed)
        } else {
            ops::on_worker(|| {
                self.encode_demos(graph)?;
                self.denoise_chunk(graph, seed)
            })
        }
    }

    fn reset(&mut self) {
        self.cached = None;
        self.chunks = 0;
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::{Pose3, Vec3};
    use matching_graph::{Identity, SCENE_NODES};

    use super::*;
    use crate::network::{EncoderConfig, NetConfig};

    fn graph() -> KeypointGraph {
        let frame = |shift: f32, closed: bool| GraphFrame {
            world_from_gripper: Pose3::IDENTITY,
            gripper_closed: closed,
            nodes: std::array::from_fn(|n| Some(Vec3::new(n as f32 * 0.01 + shift, 0.05, 0.1))),
            node_object: [1; SCENE_NODES],
            groups: std::array::from_fn(|_| vec![Vec3::new(0.01, 0.0, 0.0)]),
        };
        KeypointGraph {
            demos: vec![(0..4).map(|t| frame(t as f32 * 0.01, t > 1)).collect()],
            current: frame(0.02, false),
            identities: (0..SCENE_NODES as u32)
                .map(|anchor| Identity { object: 1, anchor })
                .collect(),
        }
    }

    fn policy(seed: u64) -> DiffusionPolicy {
        let config = NetConfig {
            width: 16,
            heads: 2,
            blocks: 2,
            mlp_hidden: 16,
            encoder: EncoderConfig {
                frequencies: 4,
                hidden: 8,
                width: 8,
            },
            ..NetConfig::default()
        };
        let network = Network::new(config, 4).expect("net");
        DiffusionPolicy::new(network, SamplerConfig { steps: 4, seed })
    }

    #[test]
    fn chunks_are_deterministic_per_seed_and_episode() {
        let g = graph();
        let mut a = policy(1);
        let first = a.predict(&g, &[]).expect("chunk");
        assert_eq!(first.len(), CHUNK_ACTIONS);
        assert!(a.demo_cached(&g));
        let second = a.predict(&g, &[]).expect("chunk");
        assert_ne!(first, second, "each chunk draws fresh noise");
        a.reset();
        assert!(!a.demo_cached(&g));
        assert_eq!(a.predict(&g, &[]).expect("chunk"), first);
        let mut b = policy(2);
        assert_ne!(b.predict(&g, &[]).expect("chunk"), first);
    }

    #[test]
    fn an_empty_demo_is_an_error() {
        let mut g = graph();
        g.demos = vec![Vec::new()];
        assert_eq!(policy(0).predict(&g, &[]), Err(PolicyError::NoDemo));
    }
}
