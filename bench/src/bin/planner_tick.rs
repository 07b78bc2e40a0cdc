//! The planner's hot path: one `Controller::tick` (with chunks answered as they are asked for),
//! without an arm and with IK on the bundled 6-DoF arm, against the bare reference step
//! (`ChunkStream::step`) in the same run; p50 / p99 / max in microseconds, and the p99 as a share
//! of a 500 Hz period.
//!
//! `cargo run --release -p matching-bench --bin planner-tick [-- TICKS]`

use std::time::Instant;

use anyhow::Context;
use hdrhistogram::Histogram;
use matching_bench::{circle_chunk, start_pose};
use matching_planner::{
    ChunkStream, Limits, Schedule, Setpoint,
    controller::{Controller, ControllerSettings, RobotObservation},
    robot::Robot,
};

const PERIOD_NANOS: u64 = 2_000_000;

fn summary(name: &str, h: &Histogram<u64>) -> serde_json::Value {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    serde_json::json!({
        "case": name,
        "ticks": h.len(),
        "p50_us": us(0.5),
        "p99_us": us(0.99),
        "max_us": h.max() as f64 / 1e3,
        "p99_share_of_500hz_period": us(0.99) * 1e3 / PERIOD_NANOS as f64,
    })
}

/// Ticks a controller for `ticks` periods, the robot reaching every command; returns the
/// histogram of tick times, nanoseconds.
fn run_controller(arm: Option<Robot>, ticks: u64) -> anyhow::Result<Histogram<u64>> {
    let settings = ControllerSettings {
        controller_hz: 1e9 / PERIOD_NANOS as f64,
        ..ControllerSettings::default()
    };
    let mut c = Controller::new(settings, arm);
    let mut pose = start_pose();
    let mut index = 0;
    let mut h = Histogram::<u64>::new(3)?;
    for t in 0..ticks {
        let now = t * PERIOD_NANOS;
        c.observe(&RobotObservation {
            world_from_gripper: pose,
            gripper_closed: false,
            joints: Vec::new(),
            stamp_nanos: now,
        });
        let started = Instant::now();
        let tick = c.tick(now).context("a tick after a robot state")?;
        h.record((started.elapsed().as_nanos() as u64).max(1))?;
        if let Some(r) = tick.request {
            let chunk = circle_chunk(r.world_from_current, index);
            index += 4;
            c.offer_chunk(r.sequence, r.world_from_current, &chunk, now, now);
        }
        pose = tick.command.world_from_gripper;
    }
    Ok(h)
}

/// The planner's tick against the bare reference step, p50 / p99 / max.
#[derive(clap::Parser)]
struct Args {
    /// Ticks measured per variant.
    #[arg(default_value_t = 200_000)]
    ticks: u64,
}

fn main() -> anyhow::Result<()> {
    let Args { ticks } = clap::Parser::parse();

    // Baseline: the bare reference stream through the same circle.
    let start = Setpoint {
        world_from_gripper: start_pose(),
        gripper_closed: false,
    };
    let mut stream = ChunkStream::new(start, Limits::default(), 500.0);
    let mut base = Histogram::<u64>::new(3)?;
    let mut index = 0;
    for _ in 0..ticks {
        if stream.remaining_waypoints() <= 1 {
            let here = stream.setpoint().world_from_gripper;
            stream.load_chunk(here, false, &circle_chunk(here, index), Schedule::Overlap);
            index += 4;
        }
        let started = Instant::now();
        std::hint::black_box(stream.step(true));
        base.record((started.elapsed().as_nanos() as u64).max(1))?;
    }
    let pose_only = run_controller(None, ticks)?;
    let with_ik = run_controller(Some(Robot::generic6()), ticks)?;
    let ratio = |h: &Histogram<u64>| {
        h.value_at_quantile(0.5) as f64 / base.value_at_quantile(0.5).max(1) as f64
    };
    let json = serde_json::json!({
        "benchmark": "planner-tick",
        "period_us": PERIOD_NANOS as f64 / 1e3,
        "results": [
            summary("reference step (baseline)", &base),
            summary("controller tick, pose only", &pose_only),
            summary("controller tick, IK on generic6", &with_ik),
        ],
        "p50_ratio_to_baseline": {
            "pose_only": ratio(&pose_only),
            "with_ik": ratio(&with_ik),
        },
    });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(())
}
