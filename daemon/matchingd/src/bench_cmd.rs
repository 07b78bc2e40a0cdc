//! `matchingd bench pipeline`: per-stage and end-to-end latency with every process running, from
//! each message's capture time: scene frame → keypoint graph (matcher) → action chunk (policy) →
//! first arm command that uses it (planner), at several camera rates, with 1 and 3 cameras, with
//! the second core idle and loaded.

use std::{
    path::PathBuf,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use anyhow::Context;
use hdrhistogram::Histogram;
use matching_client::{
    Client, monotonic_nanos,
    services::{Services, ipc},
};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, CloudPoint, KeypointFrame, KeypointGraphHeader, SceneFrameHeader,
    services as names,
};

use crate::{
    config::Config,
    demo_cmd::start_on_sim,
    scene::{record_demo, sim_renderer, sim_scene},
};

/// Restarts the episode of the task's expert demo every 15 s, so the arm keeps moving through a
/// long benchmark (the baseline ends still after its demo).
pub(crate) struct EpisodeCycle {
    episode: u64,
    started: Option<Instant>,
}

impl EpisodeCycle {
    /// Records the expert demo of `config`'s task and pushes it as demo 1.
    pub(crate) fn new(client: &mut Client, config: &Config) -> anyhow::Result<Self> {
        let demo = record_demo(&sim_scene(&config.sim)?, &sim_renderer(&config.sim)?, 3)?;
        client.push_demo(1, &demo)?;
        Ok(Self {
            episode: 0,
            started: None,
        })
    }

    /// Starts the next episode when there is none yet or the current one is 15 s old; returns
    /// the episode running and whether it has just started.
    pub(crate) fn poll(&mut self, client: &mut Client) -> anyhow::Result<(u64, bool)> {
        let due = self
            .started
            .is_none_or(|t| t.elapsed() > Duration::from_secs(15));
        if due {
            self.episode += 1;
            client.start_episode(self.episode, &[1])?;
            self.started = Some(Instant::now());
        }
        Ok((self.episode, due))
    }
}

/// One cell of the grid.
#[derive(Debug, Clone, Copy)]
pub struct Case {
    /// Scene frames per second.
    pub camera_hz: f64,
    /// Cameras (1..=3).
    pub cameras: u32,
    /// Keep the other core busy.
    pub loaded: bool,
}

fn summary(h: &Histogram<u64>) -> serde_json::Value {
    let ms = |v: u64| v as f64 / 1e6;
    serde_json::json!({
        "n": h.len(),
        "p50_ms": ms(h.value_at_quantile(0.5)),
        "p99_ms": ms(h.value_at_quantile(0.99)),
        "p999_ms": ms(h.value_at_quantile(0.999)),
        "max_ms": ms(h.max()),
    })
}

/// Measures one case for `seconds` and returns its JSON.
pub fn measure(
    case: Case,
    seconds: u64,
    out: &std::path::Path,
) -> anyhow::Result<serde_json::Value> {
    let instance = format!(
        "bench-{}-{}-{}-{}",
        std::process::id(),
        case.camera_hz as u32,
        case.cameras,
        u8::from(case.loaded)
    );
    let mut config = Config {
        data_dir: out.join(&instance),
        instance,
        ..Config::default()
    };
    config.sim.camera_hz = case.camera_hz;
    config.sim.cameras = case.cameras;
    let (_daemon, mut client) = start_on_sim(&config, None)?;
    let services = Services::new(&config.instance, "bench-pipeline")?;
    let frames = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("frames")(&e))?;
    let graphs = services
        .pubsub_slice::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("graphs")(&e))?;
    let chunks = client.action_chunks()?;
    let commands = client.arm_commands()?;
    let mut episodes = EpisodeCycle::new(&mut client, &config)?;

    let stop = Arc::new(AtomicBool::new(false));
    let load = case.loaded.then(|| {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut x = 0u64;
            while !stop.load(Ordering::Relaxed) {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        })
    });
    let mut hist = [
        Histogram::<u64>::new(3)?,
        Histogram::new(3)?,
        Histogram::new(3)?,
        Histogram::new(3)?,
    ];
    let mut last_command_stamp = 0u64;
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(seconds) {
        episodes.poll(&mut client)?;
        let mut idle = true;
        while let Some(s) = frames.receive().map_err(|e| ipc("frame")(&e))? {
            hist[0].record(
                monotonic_nanos()
                    .saturating_sub(s.user_header().header.capture_stamp_nanos)
                    .max(1),
            )?;
            idle = false;
        }
        while let Some(s) = graphs.receive().map_err(|e| ipc("graph")(&e))? {
            hist[1].record(
                monotonic_nanos()
                    .saturating_sub(s.user_header().header.capture_stamp_nanos)
                    .max(1),
            )?;
            idle = false;
        }
        while let Some(s) = chunks.receive().map_err(|e| ipc("chunk")(&e))? {
            let c: &ActionChunk = s.payload();
            hist[2].record(
                monotonic_nanos()
                    .saturating_sub(c.header.capture_stamp_nanos)
                    .max(1),
            )?;
            idle = false;
        }
        while let Some(s) = commands.receive().map_err(|e| ipc("command")(&e))? {
            let c: &ArmCommand = s.payload();
            if c.hold == 0 && c.header.capture_stamp_nanos != last_command_stamp {
                last_command_stamp = c.header.capture_stamp_nanos;
                hist[3].record(
                    monotonic_nanos()
                        .saturating_sub(c.header.capture_stamp_nanos)
                        .max(1),
                )?;
            }
            idle = false;
        }
        if idle {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    stop.store(true, Ordering::Relaxed);
    if let Some(t) = load {
        let _ = t.join();
    }
    Ok(serde_json::json!({
        "camera_hz": case.camera_hz,
        "cameras": case.cameras,
        "second_core": if case.loaded { "loaded" } else { "idle" },
        "capture_to_scene_frame_received": summary(&hist[0]),
        "capture_to_keypoint_graph": summary(&hist[1]),
        "capture_to_action_chunk": summary(&hist[2]),
        "capture_to_first_arm_command": summary(&hist[3]),
    }))
}

/// Runs the grid and prints a table; writes the JSON to `out/pipeline.json`.
pub fn run(seconds: u64, out: PathBuf, quick: bool) -> anyhow::Result<()> {
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut cases = Vec::new();
    for camera_hz in if quick {
        vec![30.0]
    } else {
        vec![15.0, 30.0, 60.0]
    } {
        for cameras in [1, 3] {
            for loaded in [false, true] {
                cases.push(Case {
                    camera_hz,
                    cameras,
                    loaded,
                });
            }
        }
    }
    let mut results = Vec::new();
    println!(
        "| camera Hz | cameras | 2nd core | frame→graph p50/p99 ms | frame→chunk p50/p99 ms | frame→first command p50/p99 ms |"
    );
    println!("|---|---|---|---|---|---|");
    for case in cases {
        let r = measure(case, seconds, &out)?;
        let cell = |k: &str| {
            format!(
                "{:.1} / {:.1}",
                r[k]["p50_ms"].as_f64().unwrap_or(f64::NAN),
                r[k]["p99_ms"].as_f64().unwrap_or(f64::NAN)
            )
        };
        println!(
            "| {} | {} | {} | {} | {} | {} |",
            case.camera_hz,
            case.cameras,
            r["second_core"].as_str().unwrap_or(""),
            cell("capture_to_keypoint_graph"),
            cell("capture_to_action_chunk"),
            cell("capture_to_first_arm_command")
        );
        results.push(r);
    }
    let json = serde_json::json!({"benchmark": "pipeline", "seconds_per_case": seconds, "results": results});
    let file = out.join("pipeline.json");
    std::fs::write(&file, serde_json::to_string_pretty(&json)?)?;
    println!("wrote {}", file.display());
    Ok(())
}
