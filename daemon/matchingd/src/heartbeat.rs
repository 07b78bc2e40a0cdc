//! Every role's heartbeat: a periodic `Heartbeat` with its counters.

use matching_client::{
    ClientError, monotonic_nanos,
    services::{Sender, Services},
};
use matching_ipc_schema::{Heartbeat, MessageHeader, services as names};

/// How often roles send a heartbeat.
pub const HEARTBEAT_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

/// A role's heartbeat sender and counters.
pub struct Heart {
    sender: Sender<Heartbeat>,
    beat: Heartbeat,
}

impl Heart {
    /// A heart for `role` (a `matching_ipc_schema::role` code).
    pub fn new(services: &Services, role: u32) -> Result<Self, ClientError> {
        Ok(Self {
            sender: services.sender(names::HEARTBEAT, 64)?,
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
        self.sender.send(self.beat)
    }
}
