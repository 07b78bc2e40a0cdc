//! `matchingd bench-pipeline`: per-stage and end-to-end latency with every process running, from
//! each message's capture time: scene frame → keypoint graph (matcher) → action chunk (policy) →
//! first arm command that uses it (planner), at several camera rates, with 1 and 3 cameras, with
//! the second core idle and loaded; a latency CDF plot per case.
//!
//! The policy answers the planner's requests from the newest graph, so "frame → chunk" includes
//! the time that graph waited for a request (up to a camera period) and "frame → first command"
//! the overlap schedule's wait for the previous chunk's executed half. "Without the request wait"
//! is the chain's processing alone: the matcher's capture → graph plus the policy's request →
//! chunk, for the graph each chunk was predicted from.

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
    ActionChunk, ArmCommand, ChunkRequest, CloudPoint, KeypointFrame, KeypointGraphHeader,
    SceneFrameHeader, services as names,
};

use crate::{config::Config, demo_cmd::start_on_sim, scene::record_demo};

/// Restarts the episode of the task's expert demo every 15 s, so the arm keeps moving through a
/// long benchmark (the baseline ends still after its demo).
pub(crate) struct EpisodeCycle {
    episode: u64,
    started: Option<Instant>,
}

impl EpisodeCycle {
    /// Records the expert demo of `config`'s task and pushes it as demo 1.
    pub(crate) fn new(client: &mut Client, config: &Config) -> anyhow::Result<Self> {
        let demo = record_demo(
            &matching_sim::scenario::Scenario::new(&config.sim.scenario)?,
            &matching_sim::scenario::renderer(&config.sim.scenario)?,
            3,
            config.sim.scenario.labels,
        )?;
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

/// Measures one case for `seconds` and returns its JSON; `progress` counts its seconds.
pub fn measure(
    case: Case,
    seconds: u64,
    out: &std::path::Path,
    progress: &indicatif::ProgressBar,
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
    config.sim.scenario.cameras = case.cameras;
    let (_daemon, mut client) = start_on_sim(&config, None)?;
    let services = Services::new(&config.instance, "bench-pipeline")?;
    let frames =
        services.slice_subscriber::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?;
    let graphs = services
        .slice_subscriber::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)?;
    let requests = services.subscriber::<ChunkRequest>(names::CHUNK_REQUEST, 8)?;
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
    let mut hist = STAGES
        .iter()
        .map(|_| Histogram::<u64>::new(3))
        .collect::<Result<Vec<_>, _>>()?;
    let since = |stamp: u64| monotonic_nanos().saturating_sub(stamp).max(1);
    // When each recent graph (by capture time) and each recent request (by sequence) arrived.
    let mut graph_ready = std::collections::VecDeque::<(u64, u64)>::new();
    let mut requested = std::collections::VecDeque::<(u64, u64)>::new();
    let remember = |log: &mut std::collections::VecDeque<(u64, u64)>, key: u64, at: u64| {
        if log.len() == 256 {
            log.pop_front();
        }
        log.push_back((key, at));
    };
    let find = |log: &std::collections::VecDeque<(u64, u64)>, key: u64| {
        log.iter().rev().find(|(k, _)| *k == key).map(|(_, at)| *at)
    };
    let mut last_command_stamp = 0u64;
    let started = Instant::now();
    let first_second = progress.position();
    while started.elapsed() < Duration::from_secs(seconds) {
        progress.set_position(first_second + started.elapsed().as_secs());
        episodes.poll(&mut client)?;
        let mut idle = true;
        while let Some(s) = frames.receive().map_err(|e| ipc("frame")(&e))? {
            hist[0].record(since(s.user_header().header.capture_stamp_nanos))?;
            idle = false;
        }
        while let Some(s) = graphs.receive().map_err(|e| ipc("graph")(&e))? {
            let stamp = s.user_header().header.capture_stamp_nanos;
            hist[1].record(since(stamp))?;
            remember(&mut graph_ready, stamp, monotonic_nanos());
            idle = false;
        }
        while let Some(s) = requests.receive().map_err(|e| ipc("request")(&e))? {
            let h = s.payload().header;
            remember(&mut requested, h.sequence, h.capture_stamp_nanos);
            idle = false;
        }
        while let Some(s) = chunks.receive().map_err(|e| ipc("chunk")(&e))? {
            let c: &ActionChunk = s.payload();
            let now = monotonic_nanos();
            hist[2].record(since(c.header.capture_stamp_nanos))?;
            if let (Some(ready), Some(asked)) = (
                find(&graph_ready, c.header.capture_stamp_nanos),
                find(&requested, c.request_sequence),
            ) {
                // The matcher's part up to the graph, then the policy's answer from the request.
                let matcher = ready.saturating_sub(c.header.capture_stamp_nanos);
                hist[3].record((matcher + now.saturating_sub(asked)).max(1))?;
            }
            idle = false;
        }
        while let Some(s) = commands.receive().map_err(|e| ipc("command")(&e))? {
            let c: &ArmCommand = s.payload();
            if c.hold == 0 && c.header.capture_stamp_nanos != last_command_stamp {
                last_command_stamp = c.header.capture_stamp_nanos;
                hist[4].record(since(c.header.capture_stamp_nanos))?;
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
    let name = format!(
        "pipeline-{}hz-{}cam-{}",
        case.camera_hz as u32,
        case.cameras,
        if case.loaded { "loaded" } else { "idle" }
    );
    cdf_chart(&name, &hist)
        .draw(560, 320)?
        .write(&out.join(format!("{name}.svg")))
        .with_context(|| format!("writing {name}.svg in {}", out.display()))?;
    let mut result = serde_json::json!({
        "camera_hz": case.camera_hz,
        "cameras": case.cameras,
        "second_core": if case.loaded { "loaded" } else { "idle" },
        "plot": format!("{name}.svg"),
    });
    for ((key, _), h) in STAGES.iter().zip(&hist) {
        result[*key] = summary(h);
    }
    Ok(result)
}

/// The stages measured, with their labels in the plots: JSON key, label.
const STAGES: [(&str, &str); 5] = [
    ("capture_to_scene_frame_received", "frame"),
    ("capture_to_keypoint_graph", "graph"),
    ("capture_to_action_chunk", "chunk"),
    (
        "capture_to_action_chunk_without_request_wait",
        "chunk, no wait",
    ),
    ("capture_to_first_arm_command", "first command"),
];

/// The latency CDFs of every stage of one case (ms, log scale).
fn cdf_chart(name: &str, hist: &[Histogram<u64>]) -> matching_plot::LineChart {
    use matching_plot::{LineChart, PALETTE, Series, cdf};
    let series = STAGES
        .iter()
        .zip(hist)
        .zip(PALETTE)
        .map(|(((_, label), h), colour)| Series::new(label, colour, cdf(h, 1e6)))
        .collect();
    LineChart::latency_cdf(name, "latency from capture (ms)", series)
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
        "| camera Hz | cameras | 2nd core | frame→graph p50/p99 ms | frame→chunk p50/p99 ms | frame→chunk without the request wait p50/p99 ms | frame→first command p50/p99 ms |"
    );
    println!("|---|---|---|---|---|---|---|");
    let progress = crate::progress::bar(cases.len() as u64 * seconds, "s");
    for (done, case) in cases.into_iter().enumerate() {
        progress.set_message(format!(
            "{} Hz, {} cameras, 2nd core {}",
            case.camera_hz,
            case.cameras,
            if case.loaded { "loaded" } else { "idle" }
        ));
        let r = measure(case, seconds, &out, &progress)?;
        progress.set_position((done as u64 + 1) * seconds);
        let cell = |k: &str| {
            format!(
                "{:.1} / {:.1}",
                r[k]["p50_ms"].as_f64().unwrap_or(f64::NAN),
                r[k]["p99_ms"].as_f64().unwrap_or(f64::NAN)
            )
        };
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            case.camera_hz,
            case.cameras,
            r["second_core"].as_str().unwrap_or(""),
            cell("capture_to_keypoint_graph"),
            cell("capture_to_action_chunk"),
            cell("capture_to_action_chunk_without_request_wait"),
            cell("capture_to_first_arm_command")
        );
        results.push(r);
    }
    progress.finish_and_clear();
    let json = serde_json::json!({"benchmark": "pipeline", "seconds_per_case": seconds, "results": results});
    let file = out.join("pipeline.json");
    std::fs::write(&file, serde_json::to_string_pretty(&json)?)?;
    println!("wrote {}", file.display());
    Ok(())
}
