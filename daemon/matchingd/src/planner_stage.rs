//! The planner's stage, IPC-free: the [`Controller`] of the running episode fed with decoded
//! robot states and chunks; each tick gives the arm command (and chunk request) to publish. The
//! planner role (`roles::planner`) receives, calls it and publishes.

use std::time::{Duration, Instant};

use matching_ipc_schema::{ArmCommand, ChunkRequest, Heartbeat, role};
use matching_planner::controller::{Controller, Hold, RobotObservation};

use crate::{
    codec::{arm_command, chunk::Chunk, chunk_request, episode::EpisodeCommand},
    config::Role,
};

/// Logs what the episode's handovers and holds came to.
fn report(controller: &Controller, episode_id: u64) {
    let h = controller.handovers();
    let c = controller.counters();
    tracing::info!(
        episode = episode_id,
        handovers = h.margins_s.len(),
        late = h.late,
        retried = h.retried,
        margin_min_ms = h.margin_quantile_s(0.0).map(|m| m * 1e3),
        margin_p50_ms = h.margin_quantile_s(0.5).map(|m| m * 1e3),
        ik_failures = c.ik_failures,
        branch_jumps = c.branch_jumps,
        clamped = c.clamped,
        stale_ticks = c.stale,
        "planner: episode summary (margin: plan left when the next chunk arrived)"
    );
}

/// How long an upstream role may be silent before the planner holds saying it is down (10
/// heartbeat periods).
pub const UPSTREAM_SILENCE: Duration = Duration::from_secs(1);

/// The roles upstream of the planner (camera source, matcher, policy), when each last beat and
/// whether its last heartbeat said its input is lost (the camera source's lost cameras): a role
/// silent for longer than the threshold (or never heard from since the watch began), or one
/// whose input is lost, is down.
#[derive(Debug, Clone)]
pub struct UpstreamWatch {
    roles: Vec<Watched>,
    since: Instant,
    threshold: Duration,
}

#[derive(Debug, Clone)]
struct Watched {
    code: u32,
    name: &'static str,
    last: Option<Instant>,
    input_lost: bool,
    /// Whether its silence makes it down (a role the supervisor runs), or only a lost input
    /// (a camera source outside the daemon).
    silence_counts: bool,
}

impl UpstreamWatch {
    /// Watches `roles` (code and name) from `now`, down after `threshold` of silence, and
    /// `inputs_only` only for the lost input their heartbeats report.
    pub fn new(
        roles: &[(u32, &'static str)],
        inputs_only: &[(u32, &'static str)],
        threshold: Duration,
        now: Instant,
    ) -> Self {
        let watched = |silence_counts: bool| {
            move |&(code, name): &(u32, &'static str)| Watched {
                code,
                name,
                last: None,
                input_lost: false,
                silence_counts,
            }
        };
        Self {
            roles: roles
                .iter()
                .map(watched(true))
                .chain(inputs_only.iter().map(watched(false)))
                .collect(),
            since: now,
            threshold,
        }
    }

    /// The watch of a daemon running `roles` from `now`: the supervised camera source, matcher
    /// and policy, down after [`UPSTREAM_SILENCE`]; without a supervised camera source, one
    /// outside the daemon (a client sending the capture role's heartbeats) for its lost cameras.
    pub fn of_roles(roles: &[Role], now: Instant) -> Self {
        let upstream: Vec<(u32, &'static str)> = roles
            .iter()
            .filter(|r| r.is_upstream_of_planner())
            .map(|r| (r.code(), r.name()))
            .collect();
        let external_camera: &[(u32, &'static str)] = if roles.contains(&Role::Capture) {
            &[]
        } else {
            &[(role::CAPTURE, "capture")]
        };
        Self::new(&upstream, external_camera, UPSTREAM_SILENCE, now)
    }

    /// A role's heartbeat received at `now` (the camera source's flag: its lost cameras).
    pub fn heartbeat(&mut self, beat: &Heartbeat, now: Instant) {
        self.beat(beat.role, beat.role == role::CAPTURE && beat.flag != 0, now);
    }

    /// A heartbeat of `role` at `now`, saying whether its input is lost.
    pub fn beat(&mut self, role: u32, input_lost: bool, now: Instant) {
        for w in self.roles.iter_mut().filter(|w| w.code == role) {
            w.last = Some(now);
            w.input_lost = input_lost;
        }
    }

    /// The first watched role that is down at `now`.
    pub fn down(&self, now: Instant) -> Option<&'static str> {
        self.roles
            .iter()
            .find(|w| {
                w.input_lost
                    || w.silence_counts
                        && now.saturating_duration_since(w.last.unwrap_or(self.since))
                            > self.threshold
            })
            .map(|w| w.name)
    }

    /// The first watched role whose last heartbeat said its input is lost.
    pub fn input_lost(&self) -> Option<&'static str> {
        self.roles.iter().find(|w| w.input_lost).map(|w| w.name)
    }
}

/// The planner's episode and controller.
pub struct PlannerStage {
    controller: Controller,
    episode_id: u64,
    sequence: u64,
    holding: bool,
    ik_failures: u64,
    upstream_down: Option<&'static str>,
    input_lost: Option<&'static str>,
    refused_blind: u64,
}

impl PlannerStage {
    /// The stage of `controller` in episode `episode_id` (0: none; a restarted planner's first
    /// command of a running episode starts from the arm's measured state, as at any start).
    pub fn new(controller: Controller, episode_id: u64) -> Self {
        Self {
            controller,
            episode_id,
            sequence: 0,
            holding: true,
            ik_failures: 0,
            upstream_down: None,
            input_lost: None,
            refused_blind: 0,
        }
    }

    /// Which role upstream is down (`None`: all up). While one is, a command that holds for
    /// want of a chunk says [`Hold::UpstreamDown`] instead.
    pub fn set_upstream_down(&mut self, role: Option<&'static str>) {
        if role != self.upstream_down {
            match role {
                Some(name) => tracing::warn!(role = name, "planner: upstream role down"),
                None => tracing::info!("planner: every upstream role is up again"),
            }
        }
        self.upstream_down = role;
    }

    /// Which role upstream has lost its input (`None`: none has): the camera source with a
    /// camera lost. While one has, chunks are refused (they were predicted on a scene no longer
    /// seen), so the arm comes to rest at the end of the chunk it executes and holds.
    pub fn set_input_lost(&mut self, role: Option<&'static str>) {
        if role != self.input_lost {
            match role {
                Some(name) => tracing::warn!(
                    role = name,
                    "planner: upstream input lost; chunks refused, the arm holds"
                ),
                None => tracing::info!(
                    refused = self.refused_blind,
                    "planner: upstream input back; chunks taken again"
                ),
            }
        }
        self.input_lost = role;
    }

    /// What `watch` says of the upstream roles at `now`: one down
    /// ([`Self::set_upstream_down`]), one that lost its input ([`Self::set_input_lost`]).
    pub fn watch_upstream(&mut self, watch: &UpstreamWatch, now: Instant) {
        self.set_upstream_down(watch.down(now));
        self.set_input_lost(watch.input_lost());
    }

    /// The running episode (0: none).
    pub fn episode(&self) -> u64 {
        self.episode_id
    }

    /// Whether the last command held the arm.
    pub fn holding(&self) -> bool {
        self.holding
    }

    /// An episode starts or stops: the last one's summary is logged and the controller reset.
    pub fn episode_command(&mut self, command: &EpisodeCommand) {
        if self.episode_id != 0 {
            report(&self.controller, self.episode_id);
        }
        self.episode_id = command.started().unwrap_or(0);
        self.controller.reset();
        self.ik_failures = 0;
        tracing::info!(episode = self.episode_id, "planner: episode changed");
    }

    /// A robot state (the newest wins).
    pub fn observe(&mut self, state: &RobotObservation) {
        self.controller.observe(state);
    }

    /// Offers chunk `c` (received at `now`) to the controller, unless it is another episode's.
    /// A chunk that answers no outstanding request (late, or for a request sent again) is never
    /// executed.
    pub fn offer(&mut self, c: &Chunk, now: u64) {
        if c.episode_id != self.episode_id || self.episode_id == 0 {
            return;
        }
        if self.input_lost.is_some() {
            self.refused_blind += 1;
            return;
        }
        let actions: Vec<_> = c
            .actions
            .iter()
            .map(|a| (a.current_from_action, a.gripper_closed))
            .collect();
        self.controller.offer_chunk(
            c.request_sequence,
            c.world_from_current,
            &actions,
            c.capture_nanos,
            now,
        );
    }

    /// One controller period at `now`: the chunk request to send (if one is due) and the arm
    /// command; nothing between episodes or before the first robot state.
    pub fn tick(&mut self, now: u64) -> Option<(Option<ChunkRequest>, ArmCommand)> {
        if self.episode_id == 0 {
            return None;
        }
        let _span =
            tracing::debug_span!("command", sequence = self.sequence + 1, now_ns = now).entered();
        let tick = self.controller.tick(now)?;
        let request = tick
            .request
            .as_ref()
            .map(|r| chunk_request::encode(r, self.episode_id, now));
        let mut command = tick.command;
        if command.hold == Hold::NoChunk && self.upstream_down.is_some() {
            command.hold = Hold::UpstreamDown;
        }
        let c = &command;
        self.holding = c.hold != Hold::Moving;
        if self.controller.counters().ik_failures > self.ik_failures {
            self.ik_failures = self.controller.counters().ik_failures;
            if self.ik_failures.is_power_of_two() {
                tracing::warn!(
                    failures = self.ik_failures,
                    target = ?c.world_from_gripper,
                    "planner: holding the last reachable pose: {}",
                    self.controller.last_ik_failure().map(ToString::to_string).unwrap_or_default()
                );
            }
        }
        self.sequence += 1;
        Some((
            request,
            arm_command::encode(c, self.episode_id, self.sequence, now),
        ))
    }
}

/// The planner on the lockstep clock: it ticks on each robot state at the state's (simulated)
/// stamp, and a tick that asks for a chunk holds its command until the policy has answered that
/// request, so the chunk arrives at the same simulated time whatever the machine's load.
#[derive(Debug, Default)]
pub struct LockstepPlanner {
    held: Option<HeldCommand>,
    last_tick_nanos: u64,
}

/// A tick's command held for the answer to its chunk request.
#[derive(Debug)]
struct HeldCommand {
    request: u64,
    tick_nanos: u64,
    command: ArmCommand,
    since: Instant,
}

impl LockstepPlanner {
    /// Whether a command waits for the policy's answer (no tick until it is sent).
    pub fn waiting(&self) -> bool {
        self.held.is_some()
    }

    /// The tick of a robot state stamped `now`: the chunk request to send and the command to send
    /// now (none when it is held for the answer to that request).
    pub fn tick(
        &mut self,
        stage: &mut PlannerStage,
        now: u64,
    ) -> Option<(Option<ChunkRequest>, Option<ArmCommand>)> {
        let (request, command) = stage.tick(now)?;
        self.last_tick_nanos = now;
        Some(match request {
            Some(r) => {
                self.held = Some(HeldCommand {
                    request: r.header.sequence,
                    tick_nanos: now,
                    command,
                    since: Instant::now(),
                });
                (Some(r), None)
            }
            None => (None, Some(command)),
        })
    }

    /// The policy's answer to request `request` (`chunk`: `None` when its codec rejected it).
    /// The answer to the held request is offered at its tick's time and releases the held command
    /// (returned, to send now); any other (late: the command went out without it) is offered at
    /// the last tick.
    pub fn answer(
        &mut self,
        stage: &mut PlannerStage,
        request: u64,
        chunk: Option<&Chunk>,
    ) -> Option<ArmCommand> {
        let held = self.held.take_if(|h| h.request == request);
        let at = held.as_ref().map_or(self.last_tick_nanos, |h| h.tick_nanos);
        if let Some(c) = chunk {
            stage.offer(c, at);
        }
        held.map(|h| h.command)
    }

    /// The held command and its request, when no answer has come within `wait`: to send without
    /// the chunk.
    pub fn give_up(&mut self, wait: Duration) -> Option<(u64, ArmCommand)> {
        self.held
            .take_if(|h| h.since.elapsed() > wait)
            .map(|h| (h.request, h.command))
    }
}

#[cfg(test)]
mod tests {
    use matching_geometry::pose::{Pose3, Vec3};
    use matching_ipc_schema::hold;

    use super::*;
    use crate::config::Config;

    fn stage() -> PlannerStage {
        let config = Config::default();
        PlannerStage::new(
            Controller::new(config.controller_settings(), config.arm().unwrap()),
            0,
        )
    }

    fn state(stamp_nanos: u64) -> RobotObservation {
        RobotObservation {
            world_from_gripper: Pose3::from_translation(Vec3::new(0.4, 0.0, 0.3)),
            gripper_closed: false,
            joints: Vec::new(),
            stamp_nanos,
        }
    }

    #[test]
    fn no_command_between_episodes_and_a_held_one_asking_for_a_chunk_at_the_start() {
        let mut s = stage();
        s.observe(&state(1_000));
        assert!(s.tick(1_000).is_none(), "no episode");
        s.episode_command(&EpisodeCommand::Start {
            episode_id: 4,
            demo_ids: vec![1],
        });
        s.observe(&state(2_000));
        let (request, command) = s.tick(2_000).unwrap();
        let request = request.expect("the first tick asks for a chunk");
        assert_eq!((request.episode_id, command.episode_id), (4, 4));
        assert_eq!(command.hold, hold::NO_CHUNK);
        assert!(s.holding());
        // Another episode's chunk is never offered.
        s.offer(
            &Chunk {
                episode_id: 5,
                request_sequence: request.header.sequence,
                world_from_current: Pose3::IDENTITY,
                actions: Vec::new(),
                capture_nanos: 2_000,
            },
            2_100,
        );
        let (_, command) = s.tick(12_000_000).unwrap();
        assert_eq!(command.hold, hold::NO_CHUNK);
        s.set_upstream_down(Some("policy"));
        let (_, command) = s.tick(14_000_000).unwrap();
        assert_eq!(command.hold, hold::UPSTREAM_DOWN, "holding, and saying why");
        s.set_upstream_down(None);
        let (_, command) = s.tick(15_000_000).unwrap();
        assert_eq!(command.hold, hold::NO_CHUNK);
        s.episode_command(&EpisodeCommand::Stop { episode_id: 4 });
        assert!(s.tick(16_000_000).is_none());
    }

    #[test]
    fn chunks_are_refused_while_the_camera_source_has_lost_its_input() {
        let mut s = stage();
        s.episode_command(&EpisodeCommand::Start {
            episode_id: 4,
            demo_ids: vec![1],
        });
        s.observe(&state(2_000));
        let (request, _) = s.tick(2_000).unwrap();
        let request = request.unwrap();
        let away = Pose3::from_translation(Vec3::new(0.05, 0.0, 0.0));
        let chunk = Chunk {
            episode_id: 4,
            request_sequence: request.header.sequence,
            world_from_current: Pose3::from_translation(Vec3::new(0.4, 0.0, 0.3)),
            actions: (0..8)
                .map(|_| matching_policy::Action {
                    current_from_action: away,
                    gripper_closed: false,
                })
                .collect(),
            capture_nanos: 2_000,
        };
        s.set_input_lost(Some("capture"));
        s.set_upstream_down(Some("capture"));
        s.offer(&chunk, 3_000);
        s.observe(&state(12_000_000));
        let (_, command) = s.tick(12_000_000).unwrap();
        assert_eq!(
            command.hold,
            hold::UPSTREAM_DOWN,
            "the blind chunk is not executed"
        );
        // The camera back: the same answer is taken and the arm moves.
        s.set_input_lost(None);
        s.set_upstream_down(None);
        s.offer(&chunk, 12_500_000);
        s.observe(&state(22_000_000));
        let (_, command) = s.tick(22_000_000).unwrap();
        assert_eq!(command.hold, hold::MOVING);
    }

    #[test]
    fn in_lockstep_a_tick_asking_for_a_chunk_holds_its_command_until_the_answer() {
        let mut s = stage();
        let mut lockstep = LockstepPlanner::default();
        s.episode_command(&EpisodeCommand::Start {
            episode_id: 4,
            demo_ids: vec![1],
        });
        s.observe(&state(2_000));
        let (request, command) = lockstep.tick(&mut s, 2_000).unwrap();
        let request = request.expect("the first tick asks for a chunk");
        assert!(command.is_none() && lockstep.waiting());
        // Another request's answer does not release it; the held request's does.
        assert!(
            lockstep
                .answer(&mut s, request.header.sequence + 1, None)
                .is_none()
        );
        assert!(lockstep.waiting());
        let held = lockstep
            .answer(&mut s, request.header.sequence, None)
            .expect("the held command, released by the (rejected) answer");
        assert_eq!(held.hold, hold::NO_CHUNK);
        assert!(!lockstep.waiting());
        // Without an answer the command goes out after the wait.
        s.observe(&state(3_000_000_000));
        let (request, _) = lockstep.tick(&mut s, 3_000_000_000).unwrap();
        let asked = request.expect("asks again").header.sequence;
        assert!(lockstep.give_up(Duration::from_secs(60)).is_none());
        let (request, _) = lockstep.give_up(Duration::ZERO).unwrap();
        assert_eq!(request, asked);
        assert!(!lockstep.waiting());
    }

    #[test]
    fn a_role_is_down_when_its_heartbeats_stop_or_never_come() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut watch = UpstreamWatch::new(
            &[(1, "matcher"), (2, "policy")],
            &[(7, "camera")],
            ms(500),
            t0,
        );
        assert_eq!(watch.down(t0 + ms(100)), None, "within the start's grace");
        watch.beat(1, false, t0 + ms(400));
        assert_eq!(watch.down(t0 + ms(600)), Some("policy"), "never heard from");
        watch.beat(2, false, t0 + ms(600));
        assert_eq!(watch.down(t0 + ms(800)), None);
        assert_eq!(watch.down(t0 + ms(1_000)), Some("matcher"), "silent 600 ms");
        watch.beat(9, false, t0 + ms(1_000));
        assert_eq!(watch.down(t0 + ms(1_000)), Some("matcher"), "not watched");
        watch.beat(1, true, t0 + ms(1_100));
        assert_eq!(watch.input_lost(), Some("matcher"));
        assert_eq!(
            watch.down(t0 + ms(1_100)),
            Some("matcher"),
            "beating, its input lost"
        );
        watch.beat(1, false, t0 + ms(1_200));
        watch.beat(2, false, t0 + ms(1_200));
        assert_eq!(
            (watch.down(t0 + ms(1_200)), watch.input_lost()),
            (None, None)
        );
        // A camera source outside the daemon: never down for silence, only for its lost input.
        watch.beat(7, true, t0 + ms(1_300));
        assert_eq!(watch.down(t0 + ms(1_300)), Some("camera"));
        watch.beat(7, false, t0 + ms(1_400));
        watch.beat(1, false, t0 + ms(1_900));
        watch.beat(2, false, t0 + ms(1_900));
        assert_eq!(
            watch.down(t0 + ms(2_000)),
            None,
            "the camera's silence is not counted"
        );
    }
}
