//! MatchingEngine throughput: trajectories per second on one core, each with 10 rendered frames
//! from 3 cameras at 160×120, written to MCAP with ground truth. Reports the whole pipeline and,
//! as the same-run baseline, its parts (expert + kinematics, rendering, ground truth).
//!
//! `cargo run --release -p matching-bench --bin sim-throughput -- [SETS]`

use std::time::Instant;

use matching_sim::{
    dataset::{DatasetConfig, execute_realisation, generate_set, set_file_name, world_at_step},
    ground_truth::ground_truth,
    layout::sample_layout,
    render::{DepthNoise, Renderer, default_cameras},
    rng::{SimRng, derive_seed},
    task::TaskSpec,
};

/// MatchingEngine throughput on one core, with its parts as the baseline.
#[derive(clap::Parser)]
struct Args {
    /// Task sets to generate (each one trajectory).
    #[arg(default_value_t = 8)]
    sets: u64,
}

fn main() -> anyhow::Result<()> {
    let Args { sets } = clap::Parser::parse();
    let config = DatasetConfig {
        sets,
        seed: 2026,
        ..DatasetConfig::default()
    };
    let renderer = Renderer::new(default_cameras(config.width, config.height)?)?;
    let dir = std::env::temp_dir().join(format!("matchingd-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;

    // The whole pipeline on one thread.
    let started = Instant::now();
    let mut per_set = Vec::new();
    for s in 0..sets {
        let t = Instant::now();
        generate_set(&config, s, &renderer, &dir.join(set_file_name(s)))?;
        per_set.push(t.elapsed().as_secs_f64());
    }
    let total = started.elapsed().as_secs_f64();
    let trajectories = sets as f64 * f64::from(config.realisations);
    let bytes: u64 = (0..sets)
        .map(|s| {
            std::fs::metadata(dir.join(set_file_name(s)))
                .map(|m| m.len())
                .unwrap_or(0)
        })
        .sum();
    std::fs::remove_dir_all(&dir)?;

    // Its parts, on the same sets.
    let (mut t_expert, mut t_render, mut t_gt, mut frames) = (0.0, 0.0, 0.0, 0u64);
    for s in 0..sets {
        let mut rng = SimRng::new(derive_seed(config.seed, s));
        let spec = TaskSpec::sample(&mut rng, config.split)?;
        for r in 0..config.realisations {
            let layout = sample_layout(&spec, &config.workspace, &mut rng)?;
            let t = Instant::now();
            let executed =
                execute_realisation(&spec, &layout, r, config.frames_per_trajectory as usize)?;
            t_expert += t.elapsed().as_secs_f64();
            for &k in &executed.record.keyframes {
                let world = world_at_step(&spec, &executed.record.steps[k as usize])?;
                let t = Instant::now();
                let views = renderer.render(&world, &DepthNoise::default(), &mut rng);
                t_render += t.elapsed().as_secs_f64();
                let t = Instant::now();
                let gt = ground_truth(&world, renderer.cameras(), &views, config.r_vis_m);
                t_gt += t.elapsed().as_secs_f64();
                std::hint::black_box(gt);
                frames += 1;
            }
        }
    }
    per_set.sort_by(f64::total_cmp);
    let report = serde_json::json!({
        "benchmark": "sim-throughput",
        "sets": sets,
        "trajectories": trajectories,
        "frames_per_trajectory": config.frames_per_trajectory,
        "cameras": 3,
        "image": format!("{}x{}", config.width, config.height),
        "threads": 1,
        "trajectories_per_second_per_core": trajectories / total,
        "set_seconds_p50": per_set[per_set.len() / 2],
        "set_seconds_max": per_set.last().copied().unwrap_or(0.0),
        "mcap_bytes_per_trajectory": bytes as f64 / trajectories,
        "parts_ms_per_trajectory": {
            "expert_and_kinematics": 1e3 * t_expert / trajectories,
            "render_3_cameras": 1e3 * t_render / trajectories,
            "ground_truth": 1e3 * t_gt / trajectories,
        },
        "render_ms_per_frame": 1e3 * t_render / frames as f64,
        "share_of_pipeline_in_render": t_render / total,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
