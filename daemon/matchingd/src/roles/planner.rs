//! The planner role: episode states, robot states and chunks through their codecs to the
//! [`PlannerStage`] (the controller of the running episode); every controller period it publishes
//! the stage's arm command, with its deadline and hold reason, and a chunk request when the
//! controller asks for one.
//!
//! Real time ([`super::planner_realtime`]): every controller period of the monotonic clock it
//! takes the newest robot state and the policy's answers and publishes one command. Lockstep
//! (`sim.clock`, [`super::planner_lockstep`]): it ticks on each robot state, at the state's
//! (simulated) stamp, and a tick that sends a chunk request holds its command until the policy
//! has answered, so the chunk arrives at the same simulated time whatever the machine's load.
//! This module sets the role up and holds what both loops share.

use std::time::Instant;

use anyhow::Context;
use matching_client::{
    monotonic_nanos,
    services::{Sender, Services},
};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, ChunkRequest, EpisodeControl, Heartbeat, RobotState, role,
    services as names,
};
use matching_planner::controller::Controller;

use crate::{
    codec::{
        chunk::{self, Chunk},
        robot_state,
    },
    config::{Config, Role, SimClock},
    episode_store,
    heartbeat::Heart,
    planner_stage::{PlannerStage, UpstreamWatch},
    roles::{MessageInbox, planner_lockstep, planner_realtime, waitset},
};

/// What the planner role receives on, in either loop.
pub(super) struct Inboxes {
    pub(super) episodes: MessageInbox<EpisodeControl>,
    pub(super) chunks: MessageInbox<ActionChunk>,
    pub(super) states: MessageInbox<RobotState>,
    beats: MessageInbox<Heartbeat>,
}

/// The planner role's stage, heart and senders, for the loop of either clock.
pub(super) struct Planner {
    pub(super) stage: PlannerStage,
    pub(super) heart: Heart,
    watch: UpstreamWatch,
    /// Stamps are checked against this process's clock, except in lockstep, where the
    /// simulator's stamps are the time.
    clock_check: bool,
    requests: Sender<ChunkRequest>,
    commands: Sender<ArmCommand>,
}

impl Planner {
    /// The upstream roles' heartbeats, then the episode states, to the stage.
    pub(super) fn take_episodes(&mut self, inboxes: &Inboxes) -> anyhow::Result<()> {
        inboxes.beats.drain(|s| {
            self.watch.heartbeat(s.payload(), Instant::now());
            Ok(())
        })?;
        self.stage.watch_upstream(&self.watch, Instant::now());
        let stage = &mut self.stage;
        inboxes
            .episodes
            .drain_episodes(&mut self.heart, |command| stage.episode_command(command))
    }

    /// The robot states to the stage; the newest one's stamp.
    pub(super) fn take_states(&mut self, inboxes: &Inboxes) -> anyhow::Result<Option<u64>> {
        let mut newest = None;
        let now = self.clock_check.then(monotonic_nanos);
        inboxes.states.drain(|s| {
            let decoded = robot_state::decode(s.payload(), now);
            if let Some(state) = self.heart.accept(names::ROBOT_STATE, decoded) {
                newest = newest.max(Some(state.stamp_nanos));
                self.stage.observe(&state);
            }
            Ok(())
        })?;
        Ok(newest)
    }

    /// Chunk `c` through its codec, received at `now_nanos`.
    pub(super) fn decode(&mut self, c: &ActionChunk, now_nanos: u64) -> Option<Chunk> {
        let _span = tracing::debug_span!(
            "chunk",
            request = c.request_sequence,
            capture_ns = c.header.capture_stamp_nanos
        )
        .entered();
        let decoded = chunk::decode(c, self.clock_check.then_some(now_nanos));
        self.heart.accept(names::ACTION_CHUNK, decoded)
    }

    /// Publishes a chunk request and an arm command, each when there is one.
    pub(super) fn publish(
        &mut self,
        request: Option<ChunkRequest>,
        command: Option<ArmCommand>,
    ) -> anyhow::Result<()> {
        if let Some(r) = request {
            self.heart.sent(self.requests.send(r))?;
        }
        if let Some(c) = command {
            self.heart.sent(self.commands.send(c))?;
            self.heart.processed();
        }
        Ok(())
    }

    /// The heartbeat: the running episode, whether the arm holds.
    pub(super) fn beat(&mut self) -> anyhow::Result<()> {
        let holding = u32::from(self.stage.holding());
        self.heart.set(self.stage.episode(), holding, 0);
        self.heart.beat()
    }
}

/// Runs the planner role until SIGTERM.
pub fn run(config: &Config) -> anyhow::Result<()> {
    let services = Services::new(&config.instance, "matchingd-planner")?;
    let inboxes = Inboxes {
        episodes: MessageInbox::<EpisodeControl>::open(&services, names::EPISODE_STATE, 4)?,
        chunks: MessageInbox::<ActionChunk>::open(&services, names::ACTION_CHUNK, 16)?,
        states: MessageInbox::<RobotState>::open(&services, names::ROBOT_STATE, 4)?,
        beats: MessageInbox::<Heartbeat>::open(&services, names::HEARTBEAT, 64)?,
    };
    let mut planner = Planner {
        stage: PlannerStage::new(
            Controller::new(config.controller_settings(), config.arm()?),
            // Restarted mid-episode: the running one.
            episode_store::load(&config.data_dir).map_or(0, |e| e.episode_id),
        ),
        heart: Heart::new(&services, role::PLANNER)?,
        watch: UpstreamWatch::of_roles(&config.supervisor.roles, Instant::now()),
        clock_check: config.sim.clock == SimClock::Realtime,
        requests: services.sender(names::CHUNK_REQUEST, 8)?,
        commands: services.sender(names::ARM_COMMAND, 64)?,
    };
    let waitset = waitset()?;
    match config.sim.clock {
        SimClock::Realtime => planner_realtime::run(&mut planner, &inboxes, &waitset, config),
        SimClock::Lockstep => {
            let wait = config.scheduling.of(Role::Planner).wait();
            planner_lockstep::run(&mut planner, &inboxes, &waitset, wait)
        }
    }
    .context("planner role")
}
