//! `matchingd bench-correspond`: the RGB-D correspondence path on simulator renders of the
//! embedded default's cameras: episode-start matching (segmentation, descriptors, view alignment
//! and dense matching against the demo's first frame), the whole episode start (with tracking
//! through the demo), and per-frame tracking with lifting; two-stage against the naive baseline
//! in the same run.

use std::{path::Path, sync::Arc, time::Instant};

use anyhow::Context;
use hdrhistogram::Histogram;
use matching_correspond::{
    dense_match::MatchingMethod,
    descriptor::BuiltinDescriptor,
    real::{DemoRecording, RealConfig, RealCorrespondence, lucas_kanade_factory},
    track::LucasKanadeConfig,
};

use crate::{
    config::Config,
    scene::{matcher_demo, record_demo, rgbd_frames},
};

/// One task's demo and live stream as RGB-D recordings.
struct Episode {
    demo: DemoRecording,
    live: DemoRecording,
}

fn episode(config: &Config) -> anyhow::Result<Episode> {
    let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario)?;
    let renderer = matching_sim::scenario::renderer(&config.sim.scenario)?;
    let demo = record_demo(&scene, &renderer, 3, config.sim.scenario.labels)?;
    let live_scene = scene.in_live_layout();
    let live = record_demo(&live_scene, &renderer, 1, config.sim.scenario.labels)?;
    Ok(Episode {
        demo: matcher_demo(&demo, true)?
            .recording
            .context("a demo kept for RGB-D matching has its recording")?,
        live: DemoRecording {
            frames: rgbd_frames(&live)?,
            keyframes: vec![0],
        },
    })
}

/// Nanoseconds as milliseconds.
fn millis(nanos: u64) -> f64 {
    nanos as f64 / 1e6
}

/// Runs the benchmark over `tasks` task seeds of the default config; prints a table and writes
/// `correspond.json` under `out`.
pub fn run(tasks: u64, out: &Path) -> anyhow::Result<()> {
    let descriptor = Arc::new(BuiltinDescriptor::embedded()?);
    let mut episodes = Vec::new();
    for t in 0..tasks {
        let mut config = Config::default();
        config.sim.scenario.task_seed += t;
        eprintln!("recording task seed {} …", config.sim.scenario.task_seed);
        episodes.push(episode(&config)?);
    }
    let mut rows = Vec::new();
    for method in [MatchingMethod::TwoStage, MatchingMethod::Naive] {
        let mut matching = Histogram::<u64>::new(3)?;
        let mut start = Histogram::<u64>::new(3)?;
        let mut tracking = Histogram::<u64>::new(3)?;
        for e in &episodes {
            let path = || {
                RealCorrespondence::new(
                    RealConfig {
                        method,
                        ..RealConfig::default()
                    },
                    descriptor.clone(),
                    lucas_kanade_factory(LucasKanadeConfig::default()),
                )
            };
            let first_only = DemoRecording {
                frames: vec![e.demo.frames[0].clone()],
                keyframes: vec![0],
            };
            let began = Instant::now();
            path().start(&[first_only], &e.live.frames[0])?;
            matching.record(began.elapsed().as_nanos() as u64)?;
            let mut real = path();
            let began = Instant::now();
            real.start(std::slice::from_ref(&e.demo), &e.live.frames[0])?;
            start.record(began.elapsed().as_nanos() as u64)?;
            for frame in &e.live.frames[1..] {
                let began = Instant::now();
                real.observe(frame)?;
                tracking.record(began.elapsed().as_nanos() as u64)?;
            }
        }
        rows.push(serde_json::json!({
            "method": format!("{method:?}"),
            "episodes": episodes.len(),
            "matching_ms_p50": millis(matching.value_at_quantile(0.5)),
            "matching_ms_max": millis(matching.max()),
            "episode_start_ms_p50": millis(start.value_at_quantile(0.5)),
            "episode_start_ms_max": millis(start.max()),
            "tracking_frames": tracking.len(),
            "tracking_ms_p50": millis(tracking.value_at_quantile(0.5)),
            "tracking_ms_p99": millis(tracking.value_at_quantile(0.99)),
            "tracking_ms_max": millis(tracking.max()),
        }));
    }
    println!(
        "| method | matching p50 / max (ms) | episode start p50 / max (ms) | tracking p50 / p99 / max (ms, frames) |"
    );
    println!("|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.0} / {:.0} | {:.0} / {:.0} | {:.2} / {:.2} / {:.2} ({}) |",
            r["method"].as_str().unwrap_or_default(),
            r["matching_ms_p50"].as_f64().unwrap_or_default(),
            r["matching_ms_max"].as_f64().unwrap_or_default(),
            r["episode_start_ms_p50"].as_f64().unwrap_or_default(),
            r["episode_start_ms_max"].as_f64().unwrap_or_default(),
            r["tracking_ms_p50"].as_f64().unwrap_or_default(),
            r["tracking_ms_p99"].as_f64().unwrap_or_default(),
            r["tracking_ms_max"].as_f64().unwrap_or_default(),
            r["tracking_frames"],
        );
    }
    let two = rows[0]["matching_ms_p50"].as_f64().unwrap_or_default();
    let naive = rows[1]["matching_ms_p50"].as_f64().unwrap_or_default();
    println!(
        "two-stage matching takes {:.2}× the naive baseline's time",
        two / naive.max(1e-9)
    );
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("correspond.json");
    std::fs::write(&path, serde_json::to_string_pretty(&rows)?)
        .with_context(|| format!("writing {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}
