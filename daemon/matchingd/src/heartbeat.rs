//! Every role's heartbeat: a periodic `Heartbeat` with its counters.

use iceoryx2::port::{notifier::Notifier, publisher::Publisher};
use matching_client::{
    ClientError, monotonic_nanos,
    services::{Services, Svc, ipc},
};
use matching_ipc_schema::{Heartbeat, MessageHeader, services as names};

/// How often roles send a heartbeat.
pub const HEARTBEAT_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

/// A role's heartbeat sender and counters.
pub struct Heart {
    publisher: Publisher<Svc, Heartbeat, ()>,
    notifier: Notifier<Svc>,
    beat: Heartbeat,
}

impl Heart {
    /// A heart for `role` (a `matching_ipc_schema::role` code).
    pub fn new(services: &Services, role: u32) -> Result<Self, ClientError> {
        let publisher = services
            .pubsub::<Heartbeat, ()>(names::HEARTBEAT, 64)?
            .publisher_builder()
            .create()
            .map_err(|e| ipc("heartbeat publisher")(&e))?;
        Ok(Self {
            publisher,
            notifier: services.notifier(names::HEARTBEAT)?,
            beat: Heartbeat {
                role,
                pid: std::process::id(),
                ..Heartbeat::default()
            },
        })
    }

    /// Counts one processed message.
    pub fn processed(&mut self) {
        self.beat.processed += 1;
    }

    /// Counts one dropped message.
    pub fn dropped(&mut self) {
        self.beat.dropped += 1;
    }

    /// Sets the episode and the role's flag.
    pub fn set(&mut self, episode_id: u64, flag: u32) {
        self.beat.episode_id = episode_id;
        self.beat.flag = flag;
    }

    /// Sends a heartbeat now.
    pub fn beat(&mut self) -> Result<(), ClientError> {
        self.beat.header = MessageHeader::new(self.beat.header.sequence + 1, monotonic_nanos());
        self.publisher
            .loan_uninit()
            .map_err(|e| ipc("loaning a heartbeat")(&e))?
            .write_payload(self.beat)
            .send()
            .map_err(|e| ipc("sending a heartbeat")(&e))?;
        self.notifier
            .notify()
            .map_err(|e| ipc("notifying a heartbeat")(&e))?;
        Ok(())
    }
}
