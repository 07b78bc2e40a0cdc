//! The daemon's roles, each a process: a thin adapter from iceoryx2 services to a library.

pub mod matcher;
pub mod planner;
pub mod policy;
pub mod sim;

use iceoryx2::waitset::{WaitSetRunError, WaitSetRunResult};

/// Whether a WaitSet run asks the role to stop (SIGINT or SIGTERM).
pub fn should_stop(result: Result<WaitSetRunResult, WaitSetRunError>) -> anyhow::Result<bool> {
    match result {
        Ok(
            WaitSetRunResult::Interrupt
            | WaitSetRunResult::TerminationRequest
            | WaitSetRunResult::StopRequest,
        ) => Ok(true),
        Ok(WaitSetRunResult::AllEventsHandled) => Ok(false),
        Err(e) => Err(anyhow::anyhow!("waitset: {e:?}")),
    }
}

/// Runs role `name`.
pub fn run(name: &str, config: &crate::config::Config) -> anyhow::Result<()> {
    match name {
        "sim" => sim::run(config),
        "matcher" => matcher::run(config),
        "policy" => policy::run(config),
        "planner" => planner::run(config),
        other => anyhow::bail!(
            "unknown role `{other}` (expected one of {:?})",
            crate::config::ROLES
        ),
    }
}
