//! How a hot role waits for its next message, and which cores it runs on.
//!
//! [`Wait::Block`] sleeps in the WaitSet until an event fires (no CPU while idle; every message
//! pays the scheduler's wake-up). [`Wait::Spin`] polls the WaitSet without sleeping (the
//! wake-up is gone; the role holds a core at 100 %: pin it to its own with [`pin_to_cpus`]).
//! [`Wait::SpinThenBlock`] polls for a while after each event, then sleeps: a stream at a steady
//! rate is caught spinning, an idle role costs nothing. The same [`Waiter`] runs the daemon's
//! roles and the `ipc-hop` benchmark's consumer.

use std::time::{Duration, Instant};

use iceoryx2::{
    prelude::{CallbackProgression, WaitSet, WaitSetAttachmentId},
    waitset::{WaitSetRunError, WaitSetRunResult},
};

use crate::services::Svc;

/// How long [`Wait::SpinThenBlock`] polls after an event unless configured otherwise (the
/// config's `scheduling.ROLE.spin-us` default).
pub const DEFAULT_SPIN: Duration = Duration::from_millis(1);

/// How to wait for the next event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Wait {
    /// Sleep until an event fires.
    #[default]
    Block,
    /// Poll without sleeping.
    Spin,
    /// Poll for `spin` after the last event, then sleep until the next.
    SpinThenBlock {
        /// How long to keep polling after an event.
        spin: Duration,
    },
}

/// Waits on a WaitSet as its [`Wait`] says.
#[derive(Debug, Clone)]
pub struct Waiter {
    wait: Wait,
    last_event: Instant,
}

impl Waiter {
    /// A waiter with strategy `wait`.
    pub fn new(wait: Wait) -> Self {
        Self {
            wait,
            last_event: Instant::now(),
        }
    }

    /// Whether the next round polls instead of sleeping.
    pub fn spinning(&self) -> bool {
        match self.wait {
            Wait::Block => false,
            Wait::Spin => true,
            Wait::SpinThenBlock { spin } => self.last_event.elapsed() < spin,
        }
    }

    /// One round: waits for `waitset`'s next events as the strategy says (a poll that returns at
    /// once when spinning) and hands each ready attachment to `handle`.
    pub fn wait_and_process_once(
        &mut self,
        waitset: &WaitSet<Svc>,
        mut handle: impl FnMut(WaitSetAttachmentId<Svc>) -> CallbackProgression,
    ) -> Result<WaitSetRunResult, WaitSetRunError> {
        let mut fired = false;
        let mut each = |id| {
            fired = true;
            handle(id)
        };
        let result = if self.spinning() {
            waitset.wait_and_process_once_with_timeout(&mut each, Duration::ZERO)
        } else {
            waitset.wait_and_process_once(&mut each)
        };
        if fired {
            self.last_event = Instant::now();
        } else {
            std::hint::spin_loop();
        }
        result
    }
}

/// Pins the calling thread (and the threads it starts afterwards) to `cpus`; an empty list
/// leaves it where it is.
pub fn pin_to_cpus(cpus: &[usize]) -> std::io::Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    let mut set = rustix::thread::CpuSet::new();
    for &cpu in cpus {
        if cpu >= rustix::thread::CpuSet::MAX_CPU {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("CPU {cpu} is past the largest CPU id a set holds"),
            ));
        }
        set.set(cpu);
    }
    rustix::thread::sched_setaffinity(None, &set).map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "pinning to CPUs {cpus:?}: {e} (this process may run on CPUs {:?})",
                pinned_cpus().unwrap_or_default()
            ),
        )
    })
}

/// The CPUs the calling thread may run on.
pub fn pinned_cpus() -> std::io::Result<Vec<usize>> {
    let set = rustix::thread::sched_getaffinity(None)?;
    Ok((0..rustix::thread::CpuSet::MAX_CPU)
        .filter(|&c| set.is_set(c))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spin_then_block_spins_only_after_an_event() {
        let mut waiter = Waiter::new(Wait::SpinThenBlock {
            spin: Duration::from_millis(50),
        });
        assert!(
            waiter.spinning(),
            "a new waiter counts its start as an event"
        );
        waiter.last_event = Instant::now() - Duration::from_millis(60);
        assert!(!waiter.spinning());
        assert!(Waiter::new(Wait::Spin).spinning());
        assert!(!Waiter::new(Wait::Block).spinning());
    }

    #[test]
    fn pinning_moves_the_thread_and_a_bad_cpu_is_refused() {
        std::thread::spawn(|| {
            let before = pinned_cpus().expect("affinity");
            pin_to_cpus(&[before[0]]).expect("pin");
            assert_eq!(pinned_cpus().expect("affinity"), vec![before[0]]);
            let err = pin_to_cpus(&[4000]).expect_err("no such CPU");
            assert!(err.to_string().contains("4000"), "{err}");
        })
        .join()
        .expect("thread");
    }
}
