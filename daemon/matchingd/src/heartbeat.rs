//! Every role's heartbeat: a periodic `Heartbeat` with its counters, its drops by reason and the
//! times the supervisor restarted it.

use std::time::{Duration, Instant};

use matching_client::{
    ClientError, monotonic_nanos,
    services::{Sender, Services},
};
use matching_ipc_schema::{DROP_REASONS, Heartbeat, MessageHeader, drop_reason, services as names};

use crate::codec::Rejection;

/// How often roles send a heartbeat.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);

/// The environment variable in which the supervisor tells a role how often it restarted it.
pub const RESTARTS_ENV: &str = "MATCHINGD_RESTARTS";

/// Drops counted by reason ([`drop_reason`]), each reason logged at most once a second.
#[derive(Debug, Default)]
pub struct DropCounts {
    counts: [u32; DROP_REASONS],
    logged: [Option<Instant>; DROP_REASONS],
}

impl DropCounts {
    /// Counts one drop of `reason` (an unknown reason counts as `OTHER`) at `now`; whether to
    /// log it (true at most once a second per reason).
    pub fn count(&mut self, reason: usize, now: Instant) -> bool {
        let reason = if reason < DROP_REASONS {
            reason
        } else {
            drop_reason::OTHER
        };
        self.counts[reason] = self.counts[reason].saturating_add(1);
        let log = self.logged[reason]
            .is_none_or(|at| now.saturating_duration_since(at) >= Duration::from_secs(1));
        if log {
            self.logged[reason] = Some(now);
        }
        log
    }

    /// Drops of each reason so far.
    pub fn by_reason(&self) -> [u32; DROP_REASONS] {
        self.counts
    }
}

/// A role's heartbeat sender and counters, and the process that started the role.
pub struct Heart {
    sender: Sender<Heartbeat>,
    beat: Heartbeat,
    drops: DropCounts,
    parent: Option<rustix::process::Pid>,
    /// When the last beat was sent.
    last_beat: Instant,
}

impl Heart {
    /// A heart for `role` (a `matching_ipc_schema::role` code).
    pub fn new(services: &Services, role: u32) -> Result<Self, ClientError> {
        Ok(Self {
            sender: services.sender(names::HEARTBEAT, 64)?,
            beat: Heartbeat {
                role,
                pid: std::process::id(),
                restarts: std::env::var(RESTARTS_ENV)
                    .ok()
                    .and_then(|r| r.parse().ok())
                    .unwrap_or(0),
                ..Heartbeat::default()
            },
            drops: DropCounts::default(),
            parent: rustix::process::getppid(),
            last_beat: Instant::now(),
        })
    }

    /// Counts one processed message.
    pub fn processed(&mut self) {
        self.beat.processed += 1;
    }

    /// Counts one message as processed (`true`) or dropped for `reason`.
    pub fn count(&mut self, processed: bool, reason: usize) {
        if processed {
            self.processed();
        } else {
            self.dropped(reason);
        }
    }

    /// Counts one message dropped for `reason` (a [`drop_reason`]); the caller says why in
    /// its log.
    pub fn dropped(&mut self, reason: usize) {
        self.beat.dropped += 1;
        self.drops.count(reason, Instant::now());
    }

    /// Counts a valid message that the stage's library refused (a frame it cannot read, a graph
    /// it has no chunk for), logging `why` unless a refusal was logged in the last second.
    pub fn refused(&mut self, why: impl std::fmt::Display) {
        self.beat.dropped += 1;
        if self.drops.count(drop_reason::REFUSED, Instant::now()) {
            tracing::warn!(
                total = self.drops.by_reason()[drop_reason::REFUSED],
                "refused a message: {why}"
            );
        }
    }

    /// Counts a message of `service` that failed decoding, logging it unless its reason was
    /// logged in the last second (never once per frame).
    pub fn reject(&mut self, service: &str, rejection: &Rejection) {
        self.beat.dropped += 1;
        if self.drops.count(rejection.code(), Instant::now()) {
            tracing::warn!(
                service,
                reason = rejection.reason(),
                total = self.drops.by_reason()[rejection.code()],
                "dropped a message: {rejection}"
            );
        }
    }

    /// A decoded message: its value, or `None` when the codec refused it (counted and logged
    /// by [`Self::reject`] under `service`).
    pub fn accept<T>(&mut self, service: &str, decoded: Result<T, Rejection>) -> Option<T> {
        decoded
            .map_err(|rejection| self.reject(service, &rejection))
            .ok()
    }

    /// A data-path send's outcome: a transient failure ([`ClientError::is_transient`]: a full
    /// loan pool, a receiver's full buffer) loses only this message — counted as dropped
    /// (`OTHER`), logged at most once a second — and gives `Ok(None)`; any other failure is
    /// returned, to end the role.
    pub fn sent<T>(&mut self, result: Result<T, ClientError>) -> Result<Option<T>, ClientError> {
        match result {
            Ok(value) => Ok(Some(value)),
            Err(e) if e.is_transient() => {
                self.beat.dropped += 1;
                if self.drops.count(drop_reason::OTHER, Instant::now()) {
                    tracing::warn!("a message not sent, the role goes on: {e}");
                }
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Sets the episode and the role's flag and detail (see `Heartbeat`).
    pub fn set(&mut self, episode_id: u64, flag: u32, detail: u32) {
        self.beat.episode_id = episode_id;
        self.beat.flag = flag;
        self.beat.detail = detail;
    }

    /// Sends a heartbeat now; fails once the process that started the role (the supervisor)
    /// is gone, so a role never outlives a supervisor that died without stopping it.
    pub fn beat(&mut self) -> anyhow::Result<()> {
        if let Some(parent) = self.parent
            && rustix::process::getppid() != Some(parent)
        {
            anyhow::bail!(
                "the supervisor (pid {}) is gone: stopping",
                parent.as_raw_nonzero()
            );
        }
        self.beat.header = MessageHeader::new(self.beat.header.sequence + 1, monotonic_nanos());
        self.beat.dropped_by_reason = self.drops.by_reason();
        self.sender.send(self.beat)?;
        self.last_beat = Instant::now();
        Ok(())
    }

    /// Beats when the last beat is [`HEARTBEAT_PERIOD`] old or older: for a role working
    /// through a backlog of messages before its heartbeat timer's event comes round, so the
    /// supervisor never finds it silent while it works.
    pub fn beat_if_due(&mut self) -> anyhow::Result<()> {
        if self.last_beat.elapsed() >= HEARTBEAT_PERIOD {
            self.beat()?;
        }
        Ok(())
    }

    /// Runs one step of the role's work, `what`: here when it is quick; when `slow` (it may
    /// outlast the supervisor's heartbeat timeout: a demo's preparation, an episode's first
    /// matching on a slow descriptor) on a scoped thread while this thread keeps beating. The
    /// beats stop once `limit` has passed, so a step that hangs is still found by the
    /// supervisor and the role restarted. The iceoryx2 ports stay on this thread; `work` may
    /// borrow anything that is `Send`.
    pub fn step<T: Send>(
        &mut self,
        slow: bool,
        what: &str,
        limit: Duration,
        work: impl FnOnce() -> T + Send,
    ) -> anyhow::Result<T> {
        if !slow {
            return Ok(work());
        }
        let started = Instant::now();
        let caller = std::thread::current();
        std::thread::scope(|scope| {
            let worker = scope.spawn(move || {
                let value = work();
                caller.unpark();
                value
            });
            let mut over_limit = false;
            while !worker.is_finished() {
                std::thread::park_timeout(HEARTBEAT_PERIOD);
                if worker.is_finished() {
                    break;
                }
                if started.elapsed() < limit {
                    self.beat()?;
                } else if !over_limit {
                    over_limit = true;
                    tracing::error!(
                        limit_s = limit.as_secs_f64(),
                        "{what} runs past its limit: heartbeats stop, the supervisor restarts the role"
                    );
                }
            }
            let value = worker
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            tracing::debug!(millis = started.elapsed().as_millis() as u64, "{what} done");
            Ok(value)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A subscriber to the heartbeats.
    type Beats =
        iceoryx2::port::subscriber::Subscriber<matching_client::services::Svc, Heartbeat, ()>;

    /// Heartbeats of `subscriber` received so far.
    fn beats(subscriber: &Beats) -> usize {
        std::iter::from_fn(|| subscriber.receive().unwrap()).count()
    }

    /// A heart on an instance of its own (`name`) and a subscriber to its beats; the services
    /// come back too, to be kept open while they are used.
    fn listened_heart(name: &str) -> (Services, Beats, Heart) {
        let instance = format!("{name}-{}", std::process::id());
        let services = Services::new(&instance, name).unwrap();
        let subscriber = services
            .subscriber::<Heartbeat>(names::HEARTBEAT, 64)
            .unwrap();
        let heart = Heart::new(&services, 3).unwrap();
        (services, subscriber, heart)
    }

    #[test]
    fn a_slow_step_keeps_the_heart_beating_until_its_limit() {
        let (_services, subscriber, mut heart) = listened_heart("beat-test");
        let mut borrowed = vec![1u32, 2, 3];

        // 0.6 s of work, 6 heartbeat periods: beats all along, and the work's borrow and
        // value come through.
        let sum = heart
            .step(true, "a slow step", Duration::from_secs(10), || {
                std::thread::sleep(Duration::from_millis(600));
                borrowed.push(4);
                borrowed.iter().sum::<u32>()
            })
            .unwrap();
        assert_eq!(sum, 10);
        let kept = beats(&subscriber);
        assert!((3..=7).contains(&kept), "{kept} beats in 0.6 s");

        // Past its limit the step runs on, but the beats stop (a hung step is still found).
        heart
            .step(true, "a hung step", Duration::from_millis(150), || {
                std::thread::sleep(Duration::from_millis(600))
            })
            .unwrap();
        let limited = beats(&subscriber);
        assert!(
            limited <= 2,
            "{limited} beats in 0.6 s with a limit of 0.15 s"
        );

        // A quick step wakes the caller when it ends, not at the next heartbeat period.
        let started = Instant::now();
        heart
            .step(true, "a quick step", Duration::from_secs(1), || ())
            .unwrap();
        assert!(started.elapsed() < HEARTBEAT_PERIOD * 3 / 4);
    }

    #[test]
    fn a_beat_is_due_a_heartbeat_period_after_the_last() {
        let (_services, subscriber, mut heart) = listened_heart("beat-due-test");
        heart.beat().unwrap();
        heart.beat_if_due().unwrap();
        assert_eq!(beats(&subscriber), 1, "a beat just sent is not due again");
        std::thread::sleep(HEARTBEAT_PERIOD);
        heart.beat_if_due().unwrap();
        heart.beat_if_due().unwrap();
        assert_eq!(beats(&subscriber), 1, "one beat a period old is due, once");
    }

    #[test]
    fn accepted_rejected_and_refused_messages_are_counted_under_their_reasons() {
        let instance = format!("beat-count-test-{}", std::process::id());
        let services = Services::new(&instance, "beat-count-test").unwrap();
        let mut heart = Heart::new(&services, 3).unwrap();
        assert_eq!(heart.accept("svc", Ok::<_, Rejection>(5)), Some(5));
        assert_eq!(
            heart.accept("svc", Err::<u32, _>(Rejection::NonFinite("pose"))),
            None
        );
        heart.refused("no chunk for this graph");
        heart.refused("no chunk for that graph");
        assert_eq!(heart.beat.dropped, 3);
        let by_reason = heart.drops.by_reason();
        assert_eq!(by_reason[drop_reason::NON_FINITE], 1);
        assert_eq!(by_reason[drop_reason::REFUSED], 2);
    }

    #[test]
    fn drops_are_counted_per_reason_and_each_reason_logged_once_a_second() {
        let mut drops = DropCounts::default();
        let t0 = Instant::now();
        assert!(drops.count(drop_reason::NON_FINITE, t0));
        assert!(!drops.count(drop_reason::NON_FINITE, t0 + Duration::from_millis(500)));
        assert!(drops.count(drop_reason::FUTURE_STAMP, t0 + Duration::from_millis(500)));
        assert!(drops.count(drop_reason::NON_FINITE, t0 + Duration::from_millis(1500)));
        assert!(drops.count(99, t0));
        let counts = drops.by_reason();
        assert_eq!(counts[drop_reason::NON_FINITE], 3);
        assert_eq!(counts[drop_reason::FUTURE_STAMP], 1);
        assert_eq!(counts[drop_reason::OTHER], 1);
        assert_eq!(counts.iter().sum::<u32>(), 5);
    }
}
