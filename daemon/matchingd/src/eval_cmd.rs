//! `matchingd eval`: closed-loop evaluation at the paper's levels, every episode through the real
//! daemon (supervisor, sim, matcher, policy and planner processes over iceoryx2): an expert demo in
//! a fresh task set's reference layout, the episode in the level's perturbation of it, judged by
//! the task's success predicate within a timeout. Writes a markdown table (with each family's
//! failure classes), a JSON file with every episode and what the simulator traced of it
//! (`matching_sim::outcome`), and a bar chart; any episode replays from its index and can be
//! recorded as MCAP.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use anyhow::Context;
use matching_planner::Schedule;
use matching_plot::Bar;
use matching_sim::{
    outcome::{EpisodeOutcome, FailureClass},
    scenario::EpisodeLayout,
    split::Split,
};

use crate::{
    config::{Config, Matching, PolicyKind, SimClock},
    demo_cmd::{run_episode_with_demos, start_on_sim},
    episode_store,
};

/// The paper's evaluation levels (METHOD.md, "Evaluation levels").
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Level {
    /// Objects turned −30°..30° and shifted 3–5 cm.
    LayoutEasy,
    /// Objects turned 90°..150° and shifted 3–5 cm.
    LayoutHard,
    /// Held-out instances of seen categories, Layout-Easy poses.
    Shape,
    /// A held-out category (teapot), Layout-Easy poses.
    Category,
}

impl Level {
    fn layout(self) -> EpisodeLayout {
        match self {
            Level::LayoutHard => EpisodeLayout::LayoutHard,
            _ => EpisodeLayout::LayoutEasy,
        }
    }

    fn split(self) -> Split {
        match self {
            Level::Shape => Split::Shape,
            Level::Category => Split::Category,
            _ => Split::Train,
        }
    }
}

/// The evaluation's task seeds: a validation range for choosing checkpoints and settings, and a
/// test range that is only reported (README and `bench/RESULTS.md` figures come from it). Each
/// range holds a million seeds; episode `i` runs seed `first + i`. Training data never uses
/// them: `matchingd dataset generate` and `train --generate` derive each set's seed by hashing
/// (dataset seed, set index).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SeedRange {
    /// Seeds 1 000 000 .. 1 999 999: choose checkpoints and settings here (every earlier figure
    /// of the project was measured from 1 000 000 on).
    Validation,
    /// Seeds 7 000 000 .. 7 999 999: report only; never tune on them.
    Test,
}

impl SeedRange {
    /// The range's first seed.
    pub const fn first_seed(self) -> u64 {
        match self {
            SeedRange::Validation => 1_000_000,
            SeedRange::Test => 7_000_000,
        }
    }
}

/// A planner schedule from the command line.
fn parse_schedule(text: &str) -> Result<Schedule, String> {
    Schedule::parse(text).ok_or_else(|| format!("`{text}`: expected overlap, half or whole"))
}

/// The Wilson score interval of `successes` in `episodes` at 95 % confidence, as fractions.
pub fn wilson_interval(successes: usize, episodes: usize) -> (f64, f64) {
    if episodes == 0 {
        return (0.0, 1.0);
    }
    const Z: f64 = 1.959_963_984_540_054;
    let n = episodes as f64;
    let p = successes as f64 / n;
    let z2 = Z * Z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// What to evaluate (the `eval` command's arguments).
#[derive(Debug, Clone, clap::Args)]
pub struct EvalOptions {
    /// The policy: learned or retarget (default: the base config's `policy.kind`; learned when
    /// --checkpoint is given).
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// The learned policy's checkpoint (default: the base config's, else the one built in).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The level.
    #[arg(long, value_enum, default_value = "layout-easy")]
    pub level: Level,
    /// Episodes (task seeds `first`, `first + 1`, ... of the seed range).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// The seed range: validation (choose checkpoints and settings on it) or test (report only).
    #[arg(long, value_enum, default_value = "validation")]
    pub seeds: SeedRange,
    /// First task seed, instead of the seed range's first (recorded as such in results.json).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The simulator's clock: lockstep (simulated time that waits for the pipeline: outcomes
    /// independent of machine load, reproducible per seed) or realtime (as deployed: the
    /// pipeline keeps up or not).
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: SimClock,
    /// Planner schedule: overlap, half or whole (default: the base config's).
    #[arg(long, value_parser = parse_schedule)]
    pub planner: Option<Schedule>,
    /// Correspondences: gt, two-stage or naive (default: the base config's `matcher.matching`).
    #[arg(long, value_enum)]
    pub matching: Option<Matching>,
    /// The simulator's clouds without object and part labels, as a real camera's: with
    /// two-stage or naive matching the matcher segments and associates objects itself
    /// (`sim.scenario.labels = false`).
    #[arg(long)]
    pub no_labels: bool,
    /// Only this task family (all families by default).
    #[arg(long)]
    pub family: Option<String>,
    /// Seconds before an episode counts as failed.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
    /// A base config file (default: the embedded default).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the results go.
    #[arg(long, default_value = "out/eval")]
    pub out: PathBuf,
    /// Run only this episode again and record it as MCAP.
    #[arg(long)]
    pub replay: Option<usize>,
    /// Demonstrations per episode (1 or 2).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub demos: u8,
    /// Episodes run at a time, each through its own daemon; 0: one per 4 cores (at least 1),
    /// since an episode keeps about two cores busy in real time.
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Run the paper's ablation grid at this level instead: planner overlap / half / whole ×
    /// 1 / 2 demos × learned (--checkpoint or the built-in one) / retargeting policy, plus two-stage and naive
    /// matching (overlap, 1 demo) for each policy; one folder per cell and `grid.md` over all.
    /// Started again after an interruption, it reuses the cells already finished.
    #[arg(long)]
    pub grid: bool,
}

/// One episode's outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    /// Its index (replay with `--replay INDEX`).
    pub episode: usize,
    /// The task seed.
    pub task_seed: u64,
    /// The layout seed.
    pub layout_seed: u64,
    /// The task family.
    pub family: String,
    /// The objects' categories.
    pub objects: Vec<String>,
    /// Whether the success predicate held before the timeout.
    pub success: bool,
    /// Seconds from the episode's start to success (or the timeout); simulated seconds with
    /// the lockstep clock.
    pub seconds: f64,
    /// What the episode did, as the simulator traced it: objects grasped and moved, gripper
    /// changes, the second half's motion beside the expert's run, and the failure class
    /// (absent in results from before it was recorded, or when the simulator wrote none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<EpisodeOutcome>,
}

impl EpisodeResult {
    /// The failure class of a failed episode (none for a success, or without an outcome).
    pub fn failure(&self) -> Option<FailureClass> {
        let class = self.outcome.as_ref()?.class;
        (!self.success).then_some(class)
    }
}

/// How often each failure class occurs among `results`, `class ×n` joined by commas (`–` when
/// none failed or none has an outcome).
pub fn failure_counts<'a>(results: impl IntoIterator<Item = &'a EpisodeResult>) -> String {
    let mut counts: BTreeMap<FailureClass, usize> = BTreeMap::new();
    for class in results.into_iter().filter_map(EpisodeResult::failure) {
        *counts.entry(class).or_default() += 1;
    }
    if counts.is_empty() {
        return "–".into();
    }
    counts
        .iter()
        .map(|(class, n)| format!("{} ×{n}", class.name()))
        .collect::<Vec<_>>()
        .join(", ")
}

impl EvalOptions {
    /// The first task seed: `--seed`, else the seed range's first.
    pub fn first_seed(&self) -> u64 {
        self.seed.unwrap_or(self.seeds.first_seed())
    }
}

/// Per family: (successes, episodes, mean seconds of the successes).
pub fn summary(results: &[EpisodeResult]) -> BTreeMap<String, (usize, usize, f64)> {
    let mut rows: BTreeMap<String, (usize, usize, f64)> = BTreeMap::new();
    for r in results {
        let row = rows.entry(r.family.clone()).or_default();
        row.1 += 1;
        if r.success {
            row.0 += 1;
            row.2 += r.seconds;
        }
    }
    for row in rows.values_mut() {
        row.2 /= row.0.max(1) as f64;
    }
    rows
}

/// The markdown table of `results`.
pub fn table(level: Level, policy: &str, results: &[EpisodeResult]) -> String {
    let mut out = String::from(
        "| level | policy | family | success | 95 % interval | episodes | mean seconds to success | failures |\n|---|---|---|---|---|---|---|---|\n",
    );
    let level = serde_json::to_value(level)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default();
    let rows = summary(results);
    let (mut ok, mut all) = (0, 0);
    for (family, (s, n, secs)) in &rows {
        ok += s;
        all += n;
        out += &format!(
            "| {level} | {policy} | {family} | {:.0} % ({s}/{n}) | {} | {n} | {secs:.1} | {} |\n",
            100.0 * *s as f64 / *n as f64,
            interval(*s, *n),
            failure_counts(results.iter().filter(|r| &r.family == family))
        );
    }
    out += &format!(
        "| {level} | {policy} | all | {:.0} % ({ok}/{all}) | {} | {all} | | {} |\n",
        100.0 * ok as f64 / all.max(1) as f64,
        interval(ok, all),
        failure_counts(results)
    );
    out
}

/// The Wilson 95 % interval of `s` in `n` as percentages, `lo–hi %`.
fn interval(s: usize, n: usize) -> String {
    let (lo, hi) = wilson_interval(s, n);
    format!("{:.0}–{:.0} %", 100.0 * lo, 100.0 * hi)
}

/// The config of episode `i`.
pub(crate) fn episode_config(base: &Config, options: &EvalOptions, i: usize) -> Config {
    let mut c = base.clone();
    c.instance = format!("eval-{}-{i}", std::process::id());
    c.data_dir = options.out.join("episodes").join(format!("{i:04}"));
    c.sim.scenario.task_seed = options.first_seed() + i as u64;
    c.sim.scenario.layout_seed = options.first_seed() + i as u64;
    c.sim.clock = options.clock;
    c.sim.scenario.layout = options.level.layout();
    c.sim.scenario.split = options.level.split();
    c.sim.scenario.family.clone_from(&options.family);
    if let Some(kind) = options.policy {
        c.policy.kind = kind;
    }
    if options.checkpoint.is_some() {
        c.policy.kind = PolicyKind::Learned;
        c.policy.checkpoint.clone_from(&options.checkpoint);
    }
    if let Some(p) = options.planner {
        c.planner.schedule = p;
    }
    if let Some(m) = options.matching {
        c.matcher.matching = m;
    }
    if options.no_labels {
        c.sim.scenario.labels = false;
    }
    c
}

/// The cells of the ablation grid: planner × demos × policy on the options' correspondences
/// (`base_matching`, the base config's, when the options name none), then, for each policy with
/// the overlap planner and one demo, two-stage and naive matching.
fn grid_cells(options: &EvalOptions, base_matching: Matching) -> Vec<(String, EvalOptions)> {
    let mut cells = Vec::new();
    for policy in [PolicyKind::Learned, PolicyKind::Retarget] {
        let checkpoint = options
            .checkpoint
            .clone()
            .filter(|_| policy == PolicyKind::Learned);
        let cell = |planner: Schedule, demos: u8, matching: Option<Matching>| {
            let name = matching.unwrap_or(base_matching);
            let planner_name = planner.name();
            (
                format!("{policy}, {planner_name}, {demos} demo(s), {name} matching"),
                EvalOptions {
                    policy: Some(policy),
                    checkpoint: checkpoint.clone(),
                    planner: Some(planner),
                    demos,
                    grid: false,
                    out: options
                        .out
                        .join(format!("{policy}-{planner_name}-{demos}demo-{name}")),
                    matching,
                    ..options.clone()
                },
            )
        };
        for planner in Schedule::ALL {
            for demos in [1u8, 2] {
                cells.push(cell(planner, demos, options.matching));
            }
        }
        for real in [Matching::TwoStage, Matching::Naive] {
            if options.matching.unwrap_or(base_matching) != real {
                cells.push(cell(Schedule::Overlap, 1, Some(real)));
            }
        }
    }
    cells
}

/// The episodes of a cell that an earlier (interrupted) grid run finished: its `results.json`
/// when that has every episode of the same settings, so a grid started again resumes.
fn finished_cell(base: &Config, cell: &EvalOptions) -> Option<Vec<EpisodeResult>> {
    let text = std::fs::read_to_string(cell.out.join("results.json")).ok()?;
    let json: serde_json::Value = serde_json::from_str(&text).ok()?;
    let settings = run_settings(cell, base)
        .ok()?
        .iter()
        .all(|(key, value)| json.get(key) == Some(value));
    let episodes: Vec<EpisodeResult> =
        serde_json::from_value(json.get("episodes")?.clone()).ok()?;
    let complete = episodes.len() == cell.episodes
        && episodes
            .iter()
            .enumerate()
            .all(|(i, e)| e.episode == i && e.task_seed == cell.first_seed() + i as u64);
    (settings && complete).then_some(episodes)
}

/// Runs the ablation grid (see [`EvalOptions::grid`]): every cell's folder and `grid.md`.
pub fn run_grid(options: &EvalOptions) -> anyhow::Result<()> {
    let base = match &options.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let mut grid = String::new();
    for (label, cell) in grid_cells(options, base.matcher.matching) {
        let results = match finished_cell(&base, &cell) {
            Some(results) => {
                eprintln!(
                    "grid: {label}: reusing the finished cell in {}",
                    cell.out.display()
                );
                results
            }
            None => run(&cell)?,
        };
        let table = table(options.level, &label, &results);
        if grid.is_empty() {
            grid.push_str(
                table
                    .lines()
                    .take(2)
                    .collect::<Vec<_>>()
                    .join("\n")
                    .as_str(),
            );
            grid.push('\n');
        }
        if let Some(all) = table.lines().find(|l| l.contains("| all |")) {
            grid.push_str(all);
            grid.push('\n');
        }
    }
    let path = options.out.join("grid.md");
    std::fs::write(&path, &grid).with_context(|| format!("writing {}", path.display()))?;
    println!("{grid}\ngrid: {}", path.display());
    Ok(())
}

impl EvalOptions {
    /// The options with every default, as `matchingd eval` without arguments has them.
    pub fn defaults() -> anyhow::Result<Self> {
        use clap::{Args, FromArgMatches};
        let command = Self::augment_args(clap::Command::new("eval"));
        Ok(Self::from_arg_matches(
            &command.try_get_matches_from(["eval"])?,
        )?)
    }

    /// Episodes to run at a time (see [`EvalOptions::jobs`]).
    pub fn parallel_episodes(&self) -> usize {
        if self.jobs > 0 {
            return self.jobs;
        }
        std::thread::available_parallelism()
            .map(|n| n.get() / 4)
            .unwrap_or(1)
            .max(1)
    }
}

/// The id each evaluation episode runs under (each in a daemon of its own).
const EPISODE_ID: u64 = 1;

/// The outcome the sim role writes when episode `episode_id` has stopped, waited for a few
/// seconds (none, with a warning, when it does not come).
fn wait_for_outcome(config: &Config, episode_id: u64) -> Option<EpisodeOutcome> {
    let started = Instant::now();
    loop {
        if let Some(outcome) = episode_store::load_outcome(&config.data_dir, episode_id) {
            return Some(outcome);
        }
        if started.elapsed() > Duration::from_secs(5) {
            tracing::warn!(
                "eval: no outcome from the simulator in {}",
                config.data_dir.display()
            );
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs episode `i` through its own daemon (its own iceoryx2 instance and data folder).
fn run_one(base: &Config, options: &EvalOptions, i: usize) -> anyhow::Result<EpisodeResult> {
    let config = episode_config(base, options, i);
    config.validate()?;
    let scene = matching_sim::scenario::Scenario::new(&config.sim.scenario)?;
    let record = options
        .replay
        .map(|_| options.out.join(format!("episode-{i:04}.mcap")));
    let (daemon, mut client) = start_on_sim(&config, record.as_deref())?;
    let outcome = run_episode_with_demos(
        &mut client,
        &config,
        EPISODE_ID,
        Duration::from_secs(options.timeout_s),
        options.demos as usize,
    )?;
    let traced = wait_for_outcome(&config, EPISODE_ID);
    drop(daemon);
    Ok(EpisodeResult {
        episode: i,
        task_seed: config.sim.scenario.task_seed,
        layout_seed: config.sim.scenario.layout_seed,
        family: scene.spec.family.name().to_owned(),
        objects: scene
            .spec
            .objects
            .iter()
            .map(|o| o.category.name().to_owned())
            .collect(),
        success: outcome.success,
        seconds: outcome.seconds,
        outcome: traced,
    })
}

/// Runs the evaluation; returns every episode's result.
pub fn run(options: &EvalOptions) -> anyhow::Result<Vec<EpisodeResult>> {
    if options.grid {
        run_grid(options)?;
        return Ok(Vec::new());
    }
    let base = match &options.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("creating {}", options.out.display()))?;
    let first = episode_config(&base, options, 0);
    first.validate()?;
    let policy = first.policy.kind.to_string();
    let episodes: Vec<usize> = match options.replay {
        Some(i) => vec![i],
        None => (0..options.episodes).collect(),
    };
    let bar = crate::progress::bar(episodes.len() as u64, "episodes");
    let jobs = options.parallel_episodes().min(episodes.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::Mutex::new(Vec::with_capacity(episodes.len()));
    let worker = || -> anyhow::Result<()> {
        loop {
            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(&i) = episodes.get(k) else {
                return Ok(());
            };
            let result = run_one(&base, options, i)?;
            let mut done = done
                .lock()
                .map_err(|_| anyhow::anyhow!("a worker panicked"))?;
            done.push(result);
            let ok = done.iter().filter(|r| r.success).count();
            bar.set_message(format!("{ok}/{} succeeded, {jobs} at a time", done.len()));
            bar.inc(1);
        }
    };
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..jobs).map(|_| scope.spawn(worker)).collect();
        workers
            .into_iter()
            .map(|w| {
                w.join()
                    .map_err(|_| anyhow::anyhow!("an episode worker panicked"))?
            })
            .collect::<anyhow::Result<Vec<()>>>()
    })?;
    let mut results = done
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker panicked"))?;
    results.sort_by_key(|r| r.episode);
    bar.finish();
    write_outputs(options, &base, &policy, &results)?;
    Ok(results)
}

/// The settings an evaluation's outcome depends on (besides its seeds) as episode 0's `config`
/// resolves them — the learned policy's checkpoint by the SHA-256 of its content, not its path —
/// as results.json records them and a resumed grid compares them.
fn run_settings(
    options: &EvalOptions,
    base: &Config,
) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let config = episode_config(base, options, 0);
    let checkpoint_sha256 = if config.policy.is_learned() {
        Some(config.policy.checkpoint_sha256()?)
    } else {
        None
    };
    Ok([
        ("level", serde_json::json!(options.level)),
        ("timeout_s", serde_json::json!(options.timeout_s)),
        ("demos", serde_json::json!(options.demos)),
        ("family", serde_json::json!(config.sim.scenario.family)),
        ("policy_kind", serde_json::json!(config.policy.kind)),
        ("checkpoint_sha256", serde_json::json!(checkpoint_sha256)),
        (
            "denoising_steps",
            serde_json::json!(config.policy.denoising_steps),
        ),
        ("planner", serde_json::json!(config.planner.schedule)),
        ("matching", serde_json::json!(config.matcher.matching)),
        ("labels", serde_json::json!(config.sim.scenario.labels)),
        ("clock", serde_json::json!(config.sim.clock)),
        (
            "first_seed",
            serde_json::json!(config.sim.scenario.task_seed),
        ),
    ]
    .into_iter()
    .map(|(key, value)| (key.to_owned(), value))
    .collect())
}

/// The commit the binary was built from (`unknown` outside a git checkout).
pub const BUILD_COMMIT: &str = env!("MATCHINGD_COMMIT");

fn write_outputs(
    options: &EvalOptions,
    base: &Config,
    policy: &str,
    results: &[EpisodeResult],
) -> anyhow::Result<()> {
    let md = table(options.level, policy, results);
    let md_path = options.out.join("results.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    let json_path = options.out.join("results.json");
    let mut json = run_settings(options, base)?;
    let seeds = match options.seed {
        Some(_) => serde_json::json!("custom"),
        None => serde_json::json!(options.seeds),
    };
    json.insert("seeds".into(), seeds);
    json.insert("checkpoint".into(), serde_json::json!(options.checkpoint));
    json.insert("commit".into(), BUILD_COMMIT.into());
    let ok = results.iter().filter(|r| r.success).count();
    let (lo, hi) = wilson_interval(ok, results.len());
    json.insert(
        "success".into(),
        serde_json::json!({"successes": ok, "episodes": results.len(), "wilson95": [lo, hi]}),
    );
    json.insert("policy".into(), policy.into());
    json.insert("episodes".into(), serde_json::to_value(results)?);
    std::fs::write(&json_path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    bar_chart(&summary(results), &options.out.join("results.svg"))?;
    println!("{md}");
    println!("results: {} and {}", md_path.display(), json_path.display());
    Ok(())
}

/// One bar per family, in the table's order: the success rate above it, the family and its
/// successes / episodes under it.
fn family_bars(rows: &BTreeMap<String, (usize, usize, f64)>) -> Vec<Bar> {
    rows.iter()
        .map(|(family, (s, n, _))| {
            let rate = *s as f64 / (*n).max(1) as f64;
            Bar {
                fraction: rate,
                above: format!("{:.0}%", 100.0 * rate),
                below: vec![family.clone(), format!("({s}/{n})")],
            }
        })
        .collect()
}

/// The success rate per family as a bar chart (see [`family_bars`]).
fn bar_chart(rows: &BTreeMap<String, (usize, usize, f64)>, path: &Path) -> anyhow::Result<()> {
    matching_plot::bar_chart(&family_bars(rows))?
        .write(path)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        options: EvalOptions,
    }

    #[test]
    fn the_grid_varies_planner_demos_policy_and_matching_in_distinct_folders() {
        let options = Cli::parse_from(["eval", "--grid", "--checkpoint", "p.safetensors"]).options;
        let cells = grid_cells(&options, Matching::Gt);
        // (3 planners × 2 demo counts + two-stage + naive) × (learned, retarget).
        assert_eq!(cells.len(), 16);
        let folders: std::collections::BTreeSet<_> =
            cells.iter().map(|c| c.1.out.clone()).collect();
        assert_eq!(folders.len(), cells.len());
        let naive: Vec<_> = cells
            .iter()
            .filter(|c| c.1.matching == Some(Matching::Naive))
            .collect();
        assert_eq!(naive.len(), 2);
        assert!(
            naive
                .iter()
                .all(|c| c.1.planner == Some(Schedule::Overlap) && c.1.demos == 1)
        );
        assert!(cells.iter().all(|c| !c.1.grid));
        // Asked for two-stage, the main grid runs on it and only naive is added.
        let options = Cli::parse_from(["eval", "--grid", "--matching", "two-stage"]).options;
        let cells = grid_cells(&options, Matching::Gt);
        assert_eq!(cells.len(), 14);
        assert_eq!(cells[6].1.matching, Some(Matching::Naive));
        // Without --checkpoint the learned cells run the built-in checkpoint; without --matching
        // the cells are named after the base config's.
        let options = Cli::parse_from(["eval", "--grid"]).options;
        let cells = grid_cells(&options, Matching::TwoStage);
        assert_eq!(cells.len(), 14);
        assert!(cells[0].0.contains("two-stage matching"), "{}", cells[0].0);
        assert!(cells[0].1.out.ends_with("learned-overlap-1demo-two-stage"));
        assert!(cells[7].1.out.ends_with("retarget-overlap-1demo-two-stage"));
        assert!(cells.iter().all(|c| c.1.checkpoint.is_none()));
    }

    #[test]
    fn a_finished_grid_cell_is_reused_only_with_the_same_settings_and_every_episode() {
        let dir = tempfile::tempdir().unwrap();
        let mut cell = Cli::parse_from(["eval", "--episodes", "2", "--timeout-s", "30"]).options;
        cell.out = dir.path().to_path_buf();
        assert_eq!(
            finished_cell(&Config::default(), &cell),
            None,
            "nothing run yet"
        );
        let results: Vec<EpisodeResult> = (0..2)
            .map(|i| EpisodeResult {
                episode: i,
                task_seed: cell.first_seed() + i as u64,
                layout_seed: cell.first_seed() + i as u64,
                family: "push".into(),
                objects: vec!["block".into()],
                success: i == 0,
                seconds: 4.0,
                outcome: None,
            })
            .collect();
        write_outputs(&cell, &Config::default(), "retarget", &results).unwrap();
        assert_eq!(
            finished_cell(&Config::default(), &cell),
            Some(results.clone())
        );
        let longer = EvalOptions {
            timeout_s: 60,
            ..cell.clone()
        };
        assert_eq!(
            finished_cell(&Config::default(), &longer),
            None,
            "another timeout"
        );
        let more = EvalOptions {
            episodes: 3,
            ..cell.clone()
        };
        assert_eq!(
            finished_cell(&Config::default(), &more),
            None,
            "an episode missing"
        );
        write_outputs(&cell, &Config::default(), "retarget", &results[..1]).unwrap();
        assert_eq!(
            finished_cell(&Config::default(), &cell),
            None,
            "an interrupted cell"
        );
    }

    #[test]
    fn the_table_counts_each_family_s_failure_classes() {
        let episode = |family: &str, success: bool, class: FailureClass| EpisodeResult {
            episode: 0,
            task_seed: 0,
            layout_seed: 0,
            family: family.into(),
            objects: vec![],
            success,
            seconds: 4.0,
            outcome: Some(EpisodeOutcome {
                class,
                steps: 10,
                gripper_changes: 0,
                expert_gripper_changes: 2,
                grasped: vec![],
                expert_grasped: vec![0],
                moved: vec![],
                expert_moved: vec![0],
                late_path_m: 0.0,
                late_net_m: 0.0,
                late_hold_share: 0.0,
            }),
        };
        let results = [
            episode("push", false, FailureClass::Dithering),
            episode("push", false, FailureClass::Dithering),
            episode("push", true, FailureClass::Success),
            episode("hang", false, FailureClass::NoGrasp),
            // Without an outcome (results from before it was recorded): not counted.
            EpisodeResult {
                outcome: None,
                ..episode("hang", false, FailureClass::Stalled)
            },
        ];
        let md = table(Level::LayoutEasy, "learned", &results);
        let row = |family: &str| {
            md.lines()
                .find(|l| l.contains(&format!("| {family} |")))
                .unwrap()
                .to_owned()
        };
        assert!(row("push").ends_with("| dithering ×2 |"), "{md}");
        assert!(row("hang").ends_with("| no-grasp ×1 |"), "{md}");
        assert!(
            row("all").ends_with("| dithering ×2, no-grasp ×1 |"),
            "{md}"
        );
        assert_eq!(failure_counts(&results[2..3]), "–");
        // An old results.json (no outcome) still reads.
        let old = r#"{"episode":0,"task_seed":1,"layout_seed":1,"family":"push","objects":[],"success":true,"seconds":2.0}"#;
        assert_eq!(
            serde_json::from_str::<EpisodeResult>(old).unwrap().outcome,
            None
        );
    }

    #[test]
    fn wilson_intervals_match_known_values_and_stay_in_range() {
        // 8 of 10: 0.490–0.943 (Wilson 1927; the usual textbook example).
        let (lo, hi) = wilson_interval(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(0, 40);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.0876).abs() < 1e-3, "{hi}");
        let (lo, hi) = wilson_interval(40, 40);
        assert!((lo - 0.9124).abs() < 1e-3 && hi == 1.0, "{lo} {hi}");
        assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
        assert!(table(Level::Shape, "learned", &[]).contains("| 0–100 % |"));
    }

    #[test]
    fn seed_ranges_are_disjoint_and_an_explicit_seed_wins() {
        let options = Cli::parse_from(["eval", "--episodes", "40"]).options;
        assert_eq!(options.seeds, SeedRange::Validation);
        assert_eq!(options.clock, SimClock::Lockstep);
        let test = Cli::parse_from(["eval", "--seeds", "test"]).options;
        assert!(SeedRange::Validation.first_seed() + 1_000_000 <= test.first_seed());
        let custom = Cli::parse_from(["eval", "--seeds", "test", "--seed", "5"]).options;
        assert_eq!(custom.first_seed(), 5);
        assert_eq!(
            episode_config(&Config::default(), &test, 3)
                .sim
                .scenario
                .task_seed,
            7_000_003
        );
    }

    #[test]
    fn a_finished_cell_is_keyed_on_the_checkpoints_content_not_its_path() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (
            dir.path().join("a.safetensors"),
            dir.path().join("b.safetensors"),
        );
        std::fs::write(&a, matching_policy::checkpoint::EMBEDDED).unwrap();
        std::fs::copy(&a, &b).unwrap();
        let mut cell = Cli::parse_from(["eval", "--episodes", "1"]).options;
        cell.out = dir.path().join("cell");
        std::fs::create_dir_all(&cell.out).unwrap();
        cell.checkpoint = Some(a.clone());
        let results = vec![EpisodeResult {
            episode: 0,
            task_seed: cell.first_seed(),
            layout_seed: cell.first_seed(),
            family: "push".into(),
            objects: vec!["block".into()],
            success: true,
            seconds: 3.0,
            outcome: None,
        }];
        let base = Config::default();
        write_outputs(&cell, &base, "learned", &results).unwrap();
        // The same bytes elsewhere: the same checkpoint.
        let moved = EvalOptions {
            checkpoint: Some(b.clone()),
            ..cell.clone()
        };
        assert_eq!(finished_cell(&base, &moved), Some(results.clone()));
        // Other bytes at the same path: another checkpoint.
        std::fs::write(&a, b"not the same checkpoint").unwrap();
        assert_eq!(finished_cell(&base, &cell), None);
        // Another clock is another cell.
        let realtime = EvalOptions {
            clock: SimClock::Realtime,
            checkpoint: Some(b),
            ..cell.clone()
        };
        assert_eq!(finished_cell(&base, &realtime), None);
    }

    #[test]
    fn the_chart_has_a_bar_per_family_with_its_rate_and_counts() {
        let rows = BTreeMap::from([
            ("push".to_owned(), (0usize, 2usize, 0.0)),
            ("open-hinge".to_owned(), (3, 4, 4.8)),
        ]);
        let bars = family_bars(&rows);
        assert_eq!(bars.len(), 2);
        assert_eq!(bars[0].above, "75%");
        assert_eq!(bars[0].below, ["open-hinge", "(3/4)"]);
        assert!((bars[0].fraction - 0.75).abs() < 1e-9);
        assert_eq!((bars[1].above.as_str(), bars[1].fraction), ("0%", 0.0));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("chart.svg");
        bar_chart(&rows, &path).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.contains(&format!("width=\"{}\"", 20 + 2 * matching_plot::BAR_PITCH)));
        assert!(
            svg.contains("\nopen-hinge\n") && svg.contains("\n75%\n"),
            "{svg}"
        );
    }
}
