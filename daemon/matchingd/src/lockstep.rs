//! The simulator's lockstep clock (`sim.clock = "lockstep"`): simulated time that advances one
//! controller period at a time, and only once the pipeline has answered what the simulator
//! published in that period, so an episode's outcome depends on its seeds alone, never on how
//! loaded the machine is.
//!
//! One period at simulated time `t`: when a camera frame is due (the episode's first period, then
//! every `controller_hz / camera_hz` periods) the simulator publishes it and waits for the
//! matcher's answer to it (a keypoint graph, or an empty graph when it has none); it then
//! publishes the robot state stamped `t` and waits for the planner's command (the planner, in
//! lockstep, answers each state with one command and first waits for the policy's chunk when it
//! asked for one). Applying the command ends the period. The clock stands still between episodes.
//!
//! This type holds only the bookkeeping (what to publish next, what is awaited, the episode's
//! elapsed and success times); the sim role does the publishing.

use std::time::{Duration, Instant};

/// How long the simulator waits for an answer before it moves on without one (counted and
/// logged as a stall: a role restarting, or a message lost). A stall makes that period's timing
/// depend on the machine again, so an evaluation reports the count.
pub const STALL_AFTER: Duration = Duration::from_secs(5);

/// What the clock waits for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Between episodes: time stands still.
    Paused,
    /// The period is ready to begin.
    Ready,
    /// Scene frame `scene_sequence` is out: waiting for the matcher's answer to it.
    AwaitGraph {
        /// The frame's header sequence number.
        scene_sequence: u64,
    },
    /// The robot state is out: waiting for the planner's command.
    AwaitCommand,
}

/// What the simulator publishes next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Publish {
    /// A camera frame, then (once the matcher answered) the robot state.
    Frame,
    /// The robot state.
    State,
}

/// The lockstep clock (see the module doc).
#[derive(Debug, Clone)]
pub struct LockstepClock {
    origin_nanos: u64,
    period_nanos: u64,
    periods_per_frame: u64,
    tick: u64,
    episode_start_tick: u64,
    success_tick: Option<u64>,
    phase: Phase,
    phase_since: Instant,
    stalls: u64,
}

impl LockstepClock {
    /// A paused clock for a controller at `controller_hz` and cameras at `camera_hz`; simulated
    /// time starts at `origin_nanos`.
    pub fn new(controller_hz: f64, camera_hz: f64, origin_nanos: u64) -> Self {
        Self {
            origin_nanos,
            period_nanos: (1e9 / controller_hz.max(1.0)).round() as u64,
            periods_per_frame: (controller_hz / camera_hz.max(1e-3)).round().max(1.0) as u64,
            tick: 0,
            episode_start_tick: 0,
            success_tick: None,
            phase: Phase::Paused,
            phase_since: Instant::now(),
            stalls: 0,
        }
    }

    /// Simulated time now, nanoseconds (every stamp the simulator publishes).
    pub fn now_nanos(&self) -> u64 {
        self.origin_nanos + self.tick * self.period_nanos
    }

    /// What the clock waits for.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Starts an episode: time runs again from where it stood (stamps never go back).
    pub fn start_episode(&mut self) {
        self.episode_start_tick = self.tick;
        self.success_tick = None;
        self.enter(Phase::Ready);
    }

    /// Ends the episode: time stands still.
    pub fn stop(&mut self) {
        self.enter(Phase::Paused);
    }

    /// What to publish to begin the period, when it is ready to begin (`None` otherwise).
    pub fn begin_period(&self) -> Option<Publish> {
        (self.phase == Phase::Ready).then(|| {
            if (self.tick - self.episode_start_tick).is_multiple_of(self.periods_per_frame) {
                Publish::Frame
            } else {
                Publish::State
            }
        })
    }

    /// Scene frame `scene_sequence` was published.
    pub fn frame_published(&mut self, scene_sequence: u64) {
        self.enter(Phase::AwaitGraph { scene_sequence });
    }

    /// The matcher answered scene frame `scene_sequence`: true when that is the awaited frame
    /// (or a later one), so the robot state goes out now.
    pub fn graph_answered(&mut self, scene_sequence: u64) -> bool {
        matches!(self.phase, Phase::AwaitGraph { scene_sequence: s } if scene_sequence >= s)
    }

    /// The robot state was published.
    pub fn state_published(&mut self) {
        self.enter(Phase::AwaitCommand);
    }

    /// The period's command was applied (or given up on); `success`: the task's predicate holds
    /// in the world after it. Time advances one period.
    pub fn period_done(&mut self, success: bool) {
        self.tick += 1;
        if success && self.success_tick.is_none() {
            self.success_tick = Some(self.tick);
        }
        if self.phase != Phase::Paused {
            self.enter(Phase::Ready);
        }
    }

    /// Whether the awaited answer is later than [`STALL_AFTER`] at wall time `now`; counts the
    /// stall when it is (the caller then moves on without the answer).
    pub fn stalled(&mut self, now: Instant) -> bool {
        let waiting = matches!(self.phase, Phase::AwaitGraph { .. } | Phase::AwaitCommand);
        let stalled = waiting && now.duration_since(self.phase_since) > STALL_AFTER;
        self.stalls += u64::from(stalled);
        stalled
    }

    /// Answers given up on so far.
    pub fn stalls(&self) -> u64 {
        self.stalls
    }

    /// Simulated milliseconds from the episode's start to now, or to the first period after
    /// which the task's predicate held.
    pub fn episode_ms(&self) -> u32 {
        let ticks = self.success_tick.unwrap_or(self.tick) - self.episode_start_tick;
        (ticks * self.period_nanos / 1_000_000).min(u64::from(u32::MAX)) as u32
    }

    /// Whether the task's predicate has held after some period of this episode.
    pub fn succeeded(&self) -> bool {
        self.success_tick.is_some()
    }

    fn enter(&mut self, phase: Phase) {
        self.phase = phase;
        self.phase_since = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_period_renders_when_a_frame_is_due_and_waits_for_each_answer() {
        // 100 Hz controller, 10 Hz cameras: a frame every 10 periods from the episode's start.
        let mut clock = LockstepClock::new(100.0, 10.0, 1_000);
        assert_eq!(clock.begin_period(), None, "paused before an episode");
        clock.start_episode();
        let mut frames = Vec::new();
        for period in 0..25u64 {
            assert_eq!(clock.now_nanos(), 1_000 + period * 10_000_000);
            match clock.begin_period() {
                Some(Publish::Frame) => {
                    frames.push(period);
                    clock.frame_published(100 + period);
                    assert_eq!(clock.begin_period(), None, "waiting for the matcher");
                    assert!(
                        !clock.graph_answered(99 + period),
                        "an older frame's answer"
                    );
                    assert!(clock.graph_answered(100 + period));
                }
                Some(Publish::State) => {}
                None => unreachable!("a ready period"),
            }
            clock.state_published();
            assert_eq!(clock.phase(), Phase::AwaitCommand);
            assert!(!clock.graph_answered(1_000), "not waiting for a graph");
            clock.period_done(period == 17);
        }
        assert_eq!(frames, [0, 10, 20]);
        // Success after period 17 (the 18th): 180 ms of simulated time, kept once latched.
        assert!(clock.succeeded());
        assert_eq!(clock.episode_ms(), 180);
    }

    #[test]
    fn time_stands_still_between_episodes_and_never_goes_back() {
        let mut clock = LockstepClock::new(100.0, 10.0, 0);
        clock.start_episode();
        for _ in 0..3 {
            clock.state_published();
            clock.period_done(false);
        }
        assert_eq!(clock.episode_ms(), 30);
        clock.stop();
        let stopped_at = clock.now_nanos();
        assert_eq!(clock.begin_period(), None);
        clock.start_episode();
        assert_eq!(
            clock.now_nanos(),
            stopped_at,
            "the next episode goes on from there"
        );
        assert_eq!(clock.episode_ms(), 0);
        assert!(!clock.succeeded());
        assert_eq!(
            clock.begin_period(),
            Some(Publish::Frame),
            "an episode begins with a frame"
        );
    }

    #[test]
    fn only_an_awaited_answer_can_stall() {
        let mut clock = LockstepClock::new(100.0, 30.0, 0);
        let later = Instant::now() + STALL_AFTER + Duration::from_millis(1);
        assert!(!clock.stalled(later), "paused");
        clock.start_episode();
        assert!(!clock.stalled(later), "ready: nothing awaited");
        clock.state_published();
        assert!(clock.stalled(later));
        assert!(!clock.stalled(Instant::now()), "not yet late");
        assert_eq!(clock.stalls(), 1);
    }
}
