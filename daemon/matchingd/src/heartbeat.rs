//! Every role's heartbeat: a periodic `Heartbeat` with its counters.

use matching_client::{
    ClientError, monotonic_nanos,
    services::{Sender, Services},
};
use matching_ipc_schema::{Heartbeat, MessageHeader, services as names};

/// How often roles send a heartbeat.
pub const HEARTBEAT_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

/// A role's heartbeat sender and counters, and the process that started the role.
pub struct Heart {
    sender: Sender<Heartbeat>,
    beat: Heartbeat,
    parent: Option<rustix::process::Pid>,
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
            parent: rustix::process::getppid(),
        })
    }

    /// Counts one processed message.
    pub fn processed(&mut self) {
        self.beat.processed += 1;
    }

    /// Counts one message as processed (`true`) or dropped.
    pub fn count(&mut self, processed: bool) {
        if processed {
            self.processed();
        } else {
            self.dropped();
        }
    }

    /// Counts one dropped message.
    pub fn dropped(&mut self) {
        self.beat.dropped += 1;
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
        Ok(self.sender.send(self.beat)?)
    }
}
