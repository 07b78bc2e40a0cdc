//! The policy's stage, IPC-free: the policy of the config, the running episode, its newest
//! keypoint graph and the request waiting for an answer. The policy role (`roles::policy`)
//! hands it the decoded episode states, graphs and chunk requests, and publishes its chunks.

use anyhow::Context;
use matching_correspond::KeypointGraph;
use matching_policy::{
    Action, CpuForward, DiffusionPolicy, Policy, PolicyError, RetargetPolicy, SegmentForward,
    diffusion::SamplerConfig, network::Network,
};

use crate::{
    codec::{chunk::Chunk, chunk_request::EpisodeRequest, episode::EpisodeCommand},
    config::{Config, PolicyDevice},
    episode_store,
};

/// The policy of `config`: the diffusion policy of its checkpoint on `policy.device`, or the
/// retargeting baseline.
pub fn policy_of(config: &Config) -> anyhow::Result<Box<dyn Policy>> {
    Ok(if config.policy.is_learned() {
        let checkpoint = config
            .policy
            .load_checkpoint()
            .context("loading the policy checkpoint")?;
        let sampler = SamplerConfig {
            steps: config.policy.denoising_steps,
            seed: config.policy.seed,
        };
        let forward = match config.policy.device {
            PolicyDevice::Cpu => Box::new(CpuForward::new(checkpoint.network)),
            PolicyDevice::Gpu => forward_on_gpu(checkpoint.network),
        };
        Box::new(DiffusionPolicy::on(forward, sampler))
    } else {
        Box::new(RetargetPolicy::default())
    })
}

/// `network` on the first GPU wgpu finds; on the CPU, with the reason logged, without one.
#[cfg(feature = "gpu")]
fn forward_on_gpu(network: Network) -> Box<dyn SegmentForward> {
    match matching_policy_gpu::GpuForward::new(&network) {
        Ok(forward) => Box::new(forward),
        Err(e) => {
            tracing::warn!("policy.device = \"gpu\": {e}; the policy runs on the CPU");
            Box::new(CpuForward::new(network))
        }
    }
}

/// `network` on the CPU: this build has no GPU path (the reason is logged).
#[cfg(not(feature = "gpu"))]
fn forward_on_gpu(network: Network) -> Box<dyn SegmentForward> {
    tracing::warn!(
        "policy.device = \"gpu\": this matchingd was built without the `gpu` feature; the \
         policy runs on the CPU"
    );
    Box::new(CpuForward::new(network))
}

/// The chunk that answers `asked` on `graph`, captured at `capture_nanos`: the seed brought
/// into the graph's current frame, and the policy's actions.
pub fn answer(
    policy: &mut dyn Policy,
    asked: &EpisodeRequest,
    graph: &KeypointGraph,
    capture_nanos: u64,
) -> Result<Chunk, PolicyError> {
    let world_from_current = graph.current.world_from_gripper;
    let seed: Vec<Action> = asked
        .request
        .seed
        .iter()
        .map(|(pose, closed)| {
            Action {
                current_from_action: *pose,
                gripper_closed: *closed,
            }
            .reexpressed(asked.request.world_from_current, world_from_current)
        })
        .collect();
    Ok(Chunk {
        episode_id: asked.episode_id,
        request_sequence: asked.request.sequence,
        world_from_current,
        actions: policy.predict(graph, &seed)?,
        capture_nanos,
    })
}

/// An answer to `asked` without actions (lockstep: the planner goes on and asks again).
pub fn no_chunk(asked: &EpisodeRequest) -> Chunk {
    Chunk {
        episode_id: asked.episode_id,
        request_sequence: asked.request.sequence,
        world_from_current: asked.request.world_from_current,
        actions: Vec::new(),
        capture_nanos: asked.stamp_nanos,
    }
}

/// What the stage answers the waiting request with.
#[derive(Debug)]
pub enum Answer {
    /// Nothing to send (no request, or it waits for a graph).
    Nothing,
    /// A chunk to send.
    Chunk(Chunk),
    /// The policy refused the graph: the request is dropped (with "no chunk yet" to send in
    /// lockstep, where the planner waits for an answer).
    Refused(PolicyError, Option<Chunk>),
}

/// The policy, its episode, the newest graph of it and the request waiting for an answer.
pub struct PolicyStage {
    policy: Box<dyn Policy>,
    lockstep: bool,
    episode_id: u64,
    latest: Option<(KeypointGraph, u64)>,
    waiting: Option<EpisodeRequest>,
}

impl PolicyStage {
    /// The stage of `policy`; `lockstep`: every request gets an answer at once (see
    /// [`PolicyStage::answer`]); `episode_id`: the episode running now (0: none).
    pub fn new(policy: Box<dyn Policy>, lockstep: bool, episode_id: u64) -> Self {
        Self {
            policy,
            lockstep,
            episode_id,
            latest: None,
            waiting: None,
        }
    }

    /// The stage of `config`, in the episode a previous policy process left running.
    pub fn open(config: &Config) -> anyhow::Result<Self> {
        let lockstep = config.sim.clock == crate::config::SimClock::Lockstep;
        let running = episode_store::load(&config.data_dir).map_or(0, |e| e.episode_id);
        Ok(Self::new(policy_of(config)?, lockstep, running))
    }

    /// The policy's name.
    pub fn name(&self) -> &'static str {
        self.policy.name()
    }

    /// Where the policy runs ("cpu", or its device adapter's name).
    pub fn device(&self) -> String {
        self.policy.device()
    }

    /// The running episode (0: none).
    pub fn episode(&self) -> u64 {
        self.episode_id
    }

    /// Whether a graph of the running episode has arrived.
    pub fn has_graph(&self) -> bool {
        self.latest.is_some()
    }

    /// The sequence number of the request waiting for an answer.
    pub fn waiting(&self) -> Option<u64> {
        self.waiting.as_ref().map(|asked| asked.request.sequence)
    }

    /// The capture stamp of the newest graph.
    pub fn graph_capture_nanos(&self) -> Option<u64> {
        self.latest.as_ref().map(|(_, stamp)| *stamp)
    }

    /// An episode starts or stops: the policy, graph and request of the last one are dropped.
    pub fn episode_command(&mut self, command: &EpisodeCommand) {
        self.episode_id = command.started().unwrap_or(0);
        self.policy.reset();
        self.latest = None;
        self.waiting = None;
    }

    /// A graph of episode `episode_id` captured at `capture_nanos` (`None`: the matcher's "no
    /// graph for this frame"); one of another episode is ignored.
    pub fn graph(&mut self, episode_id: u64, graph: Option<KeypointGraph>, capture_nanos: u64) {
        if let Some(graph) = graph
            && episode_id == self.episode_id
        {
            self.latest = Some((graph, capture_nanos));
        }
    }

    /// A chunk request; false when it is not the running episode's (dropped). A restarted
    /// policy that missed the episode's start joins the episode its first request names.
    pub fn request(&mut self, asked: EpisodeRequest) -> bool {
        if self.episode_id == 0 && asked.episode_id != 0 {
            tracing::info!(
                episode = asked.episode_id,
                "policy: joining the running episode"
            );
            self.episode_id = asked.episode_id;
            self.policy.reset();
        }
        let ours = asked.episode_id == self.episode_id && self.episode_id != 0;
        if ours {
            self.waiting = Some(asked);
        }
        ours
    }

    /// The answer to the waiting request on the newest graph. Without a graph it keeps waiting
    /// (real time) or is answered "no chunk yet" (lockstep, where the planner waits).
    pub fn answer(&mut self) -> Answer {
        let Some(asked) = self.waiting.take() else {
            return Answer::Nothing;
        };
        match &self.latest {
            Some((graph, capture_nanos)) => {
                match answer(self.policy.as_mut(), &asked, graph, *capture_nanos) {
                    Ok(chunk) => Answer::Chunk(chunk),
                    Err(e) => Answer::Refused(e, self.lockstep.then(|| no_chunk(&asked))),
                }
            }
            None if self.lockstep => Answer::Chunk(no_chunk(&asked)),
            None => {
                self.waiting = Some(asked);
                Answer::Nothing
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::Pose3;
    use matching_planner::controller::Request;

    use super::*;

    fn asked(episode_id: u64, sequence: u64) -> EpisodeRequest {
        EpisodeRequest {
            episode_id,
            stamp_nanos: 9,
            request: Request {
                sequence,
                world_from_current: Pose3::IDENTITY,
                seed: Vec::new(),
            },
        }
    }

    fn stage(lockstep: bool, episode_id: u64) -> PolicyStage {
        PolicyStage::new(Box::new(RetargetPolicy::default()), lockstep, episode_id)
    }

    #[test]
    fn a_request_waits_for_a_graph_in_real_time_and_gets_no_chunk_in_lockstep() {
        let mut realtime = stage(false, 3);
        assert!(realtime.request(asked(3, 1)));
        assert!(matches!(realtime.answer(), Answer::Nothing));
        assert!(
            matches!(realtime.answer(), Answer::Nothing),
            "still waiting, not lost"
        );
        let mut lockstep = stage(true, 3);
        assert!(lockstep.request(asked(3, 1)));
        match lockstep.answer() {
            Answer::Chunk(c) => {
                assert!(c.actions.is_empty());
                assert_eq!(
                    (c.episode_id, c.request_sequence, c.capture_nanos),
                    (3, 1, 9)
                );
            }
            other => panic!("{other:?}"),
        }
        assert!(
            matches!(lockstep.answer(), Answer::Nothing),
            "answered once"
        );
    }

    #[test]
    fn another_episodes_requests_are_refused_and_a_restarted_policy_joins_the_running_one() {
        let mut s = stage(false, 3);
        assert!(!s.request(asked(4, 1)));
        s.episode_command(&EpisodeCommand::Stop { episode_id: 3 });
        assert_eq!(s.episode(), 0);
        assert!(s.request(asked(5, 2)), "joins episode 5");
        assert_eq!(s.episode(), 5);
        s.episode_command(&EpisodeCommand::Start {
            episode_id: 6,
            demo_ids: vec![1],
        });
        assert!(
            matches!(s.answer(), Answer::Nothing),
            "a new episode drops the old request"
        );
        s.graph(5, None, 1);
        assert!(!s.has_graph());
    }
}
