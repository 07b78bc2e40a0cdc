//! The trainer end to end on a tiny generated dataset: it learns (overfits a handful of samples),
//! resumes bit-identically, and refuses bad inputs clearly.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use matching_policy::network::{EncoderConfig, NetConfig};
use matching_sim::dataset::{DatasetConfig, generate};
use matching_train::{
    data::{self, TaskSet},
    generated::GenerateConfig,
    run::{RunOptions, run},
    sets::{Pool, SetSource, SetWindow, file_of},
    trainer::{TrainConfig, TrainError, Trainer, batch_samples},
};

fn tiny_dataset(dir: &Path) -> Vec<TaskSet> {
    tiny_files(dir, 2);
    data::read_dir(dir).unwrap()
}

/// `sets` tiny task-set files in `dir`, sorted.
fn tiny_files(dir: &Path, sets: u64) -> Vec<PathBuf> {
    let config = DatasetConfig {
        sets,
        realisations: 3,
        frames_per_trajectory: 6,
        width: 64,
        height: 48,
        ..DatasetConfig::default()
    };
    generate(&config, dir, 2, &|_, _| {}).unwrap();
    data::task_set_files(dir).unwrap()
}

fn tiny_config() -> TrainConfig {
    let mut config = TrainConfig {
        network: NetConfig {
            width: 32,
            heads: 2,
            blocks: 2,
            mlp_hidden: 48,
            node_frequencies: 6,
            edge_frequencies: 3,
            encoder: EncoderConfig {
                frequencies: 4,
                hidden: 16,
                width: 16,
            },
        },
        batch: 4,
        steps: 300,
        lr: 3e-3,
        warmup: 20,
        ..TrainConfig::default()
    };
    config.samples.perturbation = 0.0;
    config.samples.gripper_flip = 0.0;
    config
}

#[test]
fn training_overfits_a_handful_of_samples() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let config = TrainConfig {
        steps: 500,
        ..tiny_config()
    };
    // The same four samples every step (fresh diffusion noise each time): the loss must fall
    // tenfold.
    let samples = batch_samples(&sets, &config, 0, 0).unwrap();
    let mut trainer = Trainer::new(config).unwrap();
    let mean = |t: &mut Trainer| (0..5).map(|_| t.train_step(&samples).loss).sum::<f32>() / 5.0;
    let first = mean(&mut trainer);
    while trainer.step < config.steps {
        trainer.train_step(&samples);
    }
    let late = mean(&mut trainer);
    assert!(
        late < first / 10.0,
        "loss {first:.4} → {late:.4}: not a tenfold drop"
    );
}

#[test]
fn a_batch_prepared_on_another_thread_gives_the_same_step() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let config = tiny_config();
    let samples = batch_samples(&sets, &config, 0, 0).unwrap();
    let mut inline = Trainer::new(config).unwrap();
    let mut ahead = inline.clone();
    for step in 0..3 {
        let on_thread = std::thread::scope(|s| {
            s.spawn(|| Trainer::prepare_step(&config, step, &samples))
                .join()
                .unwrap()
        });
        let (a, b) = (
            inline.train_step(&samples),
            ahead.train_prepared(&on_thread),
        );
        assert_eq!(a, b, "step {step}");
    }
    assert_eq!(inline.network.params.values, ahead.network.params.values);
    assert_eq!(inline.ema, ahead.ema);
}

/// The run's validation batch is built once: scoring it again, or a batch built again from the
/// same samples, gives the same loss until the EMA weights change.
#[test]
fn a_validation_batch_scores_alike_until_the_weights_change() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let config = tiny_config();
    let samples = batch_samples(&sets, &config, 0, 0).unwrap();
    let mut trainer = Trainer::new(config).unwrap();
    let batch = trainer.validation_batch(&samples);
    let first = trainer.validation_loss(&batch);
    assert_eq!(trainer.validation_loss(&batch), first);
    let rebuilt = trainer.validation_batch(&samples);
    assert_eq!(trainer.validation_loss(&rebuilt), first);
    trainer.train_step(&samples);
    assert_ne!(trainer.validation_loss(&batch), first);
}

#[test]
fn the_rotation_weight_scales_the_rotation_part_of_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let config = tiny_config();
    let samples = batch_samples(&sets, &config, 0, 0).unwrap();
    // Same initial weights and noise: only the loss's weighting differs.
    let loss = |w: f32| {
        let mut trainer = Trainer::new(TrainConfig {
            rotation_weight: w,
            ..config
        })
        .unwrap();
        let batch = trainer.validation_batch(&samples);
        trainer.validation_loss(&batch)
    };
    let (plain, none, heavy) = (loss(1.0), loss(0.0), loss(4.0));
    assert!(none < plain && plain < heavy, "{none} {plain} {heavy}");
    // MSE over 7 columns, 3 of them rotation: w = 4 adds three times what w = 0 removes.
    assert!(
        ((heavy - plain) - 3.0 * (plain - none)).abs() < 1e-4 * heavy,
        "{none} {plain} {heavy}"
    );
}

#[test]
fn a_resumed_run_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let files = data::task_set_files(&dir.path().join("data")).unwrap();
    let config = TrainConfig {
        steps: 10,
        ..tiny_config()
    };
    let options = |name: &str, resume, every| RunOptions {
        dir: dir.path().join(name),
        log_every: 5,
        checkpoint_every: every,
        resume,
        progress: false,
    };
    run(config, None, files.clone(), &[], &options("a", false, 10)).unwrap();
    let a = Trainer::resume(&dir.path().join("a/state.safetensors"), config).unwrap();
    // Run b stops after 5 steps (its state on disk), then resumes to 10.
    let mut partial = Trainer::new(config).unwrap();
    for step in 0..5 {
        partial.train_step(&batch_samples(&sets, &config, step, 0).unwrap());
    }
    std::fs::create_dir_all(dir.path().join("b")).unwrap();
    partial
        .save_state(&dir.path().join("b/state.safetensors"))
        .unwrap();
    run(config, None, files.clone(), &[], &options("b", true, 5)).unwrap();
    let resumed = Trainer::resume(&dir.path().join("b/state.safetensors"), config).unwrap();
    assert_eq!(resumed.step, 10);
    assert_eq!(resumed.network.params.values, a.network.params.values);
    assert_eq!(resumed.ema, a.ema);
    assert_eq!(resumed.optimizer, a.optimizer);
    for file in ["policy.safetensors", "loss.svg", "log.csv", "config.json"] {
        assert!(dir.path().join("b").join(file).exists(), "{file}");
    }
    // The chart is drawn again from the log; a folder without a log is refused, naming it.
    std::fs::remove_file(dir.path().join("b/loss.svg")).unwrap();
    let lines = matching_train::run::redraw_loss_chart(&dir.path().join("b")).unwrap();
    assert!(lines > 0 && dir.path().join("b/loss.svg").exists());
    let none = matching_train::run::redraw_loss_chart(dir.path()).unwrap_err();
    assert!(none.to_string().contains("log.csv"), "{none}");
    // A state from a run of another config is refused, naming what differs.
    let other = TrainConfig {
        steps: 20,
        ..config
    };
    let refused = run(other, None, files, &[], &options("b", true, 5)).unwrap_err();
    assert!(format!("{refused:#}").contains("steps"), "{refused:#}");
}

#[test]
fn a_run_on_generated_sets_meets_new_sets_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let generate = GenerateConfig {
        seed: 5,
        realisations: 2,
        width: 64,
        height: 48,
        ..GenerateConfig::default()
    };
    let config = TrainConfig {
        steps: 8,
        generate: Some(generate),
        window: SetWindow {
            pool: 2,
            steps_per_set: 3,
        },
        ..tiny_config()
    };
    // The pool slides: step 3 no longer draws from set 0 and meets set 2.
    let mut pool = Pool::starting_at(SetSource::Generated(generate), config.window, 0).unwrap();
    let names = |sets: &[TaskSet]| -> Vec<String> {
        sets.iter().map(|s| s.path.display().to_string()).collect()
    };
    assert_eq!(
        names(pool.at(0).unwrap()),
        ["generated set 0", "generated set 1"]
    );
    let mut partial = Trainer::new(config).unwrap();
    for step in 0..4 {
        partial.train_step(&batch_samples(pool.at(step).unwrap(), &config, step, 0).unwrap());
    }
    assert_eq!(
        names(pool.at(3).unwrap()),
        ["generated set 1", "generated set 2"]
    );
    let options = |name: &str, resume| RunOptions {
        dir: dir.path().join(name),
        log_every: 4,
        checkpoint_every: 8,
        resume,
        progress: false,
    };
    let validation = matching_train::generated::validation_sets(&generate, 1).unwrap();
    let run_generated = |name: &str, resume| {
        run(
            config,
            None,
            Vec::new(),
            &validation,
            &options(name, resume),
        )
        .unwrap()
    };
    run_generated("a", false);
    // Run b stopped after 4 steps (its state on disk) and resumes: its pool starts at step 4.
    std::fs::create_dir_all(dir.path().join("b")).unwrap();
    partial
        .save_state(&dir.path().join("b/state.safetensors"))
        .unwrap();
    run_generated("b", true);
    let a = Trainer::resume(&dir.path().join("a/state.safetensors"), config).unwrap();
    let b = Trainer::resume(&dir.path().join("b/state.safetensors"), config).unwrap();
    assert_eq!(b.step, 8);
    assert_eq!(b.network.params.values, a.network.params.values);
    assert_eq!(b.ema, a.ema);
    // Resuming on files (or another pool) is refused: the data source is part of the config.
    let on_files = TrainConfig {
        generate: None,
        ..config
    };
    let files = tiny_files(&dir.path().join("data"), 2);
    let refused = run(on_files, None, files, &[], &options("b", true)).unwrap_err();
    assert!(format!("{refused:#}").contains("generate"), "{refused:#}");
}

#[test]
fn a_dataset_larger_than_the_pool_is_streamed_through_a_sliding_window() {
    let dir = tempfile::tempdir().unwrap();
    let files = tiny_files(&dir.path().join("data"), 3);
    let window = SetWindow {
        pool: 2,
        steps_per_set: 2,
    };
    let source = SetSource::Files {
        files: files.clone(),
        seed: 9,
    };
    let names =
        |sets: &[TaskSet]| -> Vec<PathBuf> { sets.iter().map(|s| s.path.clone()).collect() };
    // Step s draws from sets s / 2 and s / 2 + 1 of the sequence, each pass over the three
    // files in its own order; a pool started later (a resumed run) sees the same windows.
    let mut straight = Pool::starting_at(source.clone(), window, 0).unwrap();
    let mut late = Pool::starting_at(source, window, 7).unwrap();
    for step in 0..12 {
        let first = step / 2;
        let expected = vec![
            files[file_of(first, 3, 9)].clone(),
            files[file_of(first + 1, 3, 9)].clone(),
        ];
        assert_eq!(names(straight.at(step).unwrap()), expected, "step {step}");
        if step >= 7 {
            assert_eq!(names(late.at(step).unwrap()), expected, "step {step}");
        }
    }
    // A bad file among good ones is named when the pool starts, not when it is reached.
    let broken = dir.path().join("data/zz-broken.mcap");
    std::fs::write(&broken, b"not mcap").unwrap();
    let mut with_broken = files;
    with_broken.push(broken);
    let refused = Pool::starting_at(
        SetSource::Files {
            files: with_broken,
            seed: 9,
        },
        window,
        0,
    )
    .err()
    .expect("refused")
    .to_string();
    assert!(refused.contains("zz-broken.mcap"), "{refused}");
}

/// A test double that always holds still (every action the current pose).
struct HoldStill;

impl matching_policy::Policy for HoldStill {
    fn name(&self) -> &'static str {
        "hold-still"
    }

    fn predict(
        &mut self,
        graph: &matching_correspond::KeypointGraph,
        _seed: &[matching_policy::Action],
    ) -> Result<Vec<matching_policy::Action>, matching_policy::PolicyError> {
        Ok(vec![
            matching_policy::Action {
                current_from_action: matching_geometry::pose::Pose3::IDENTITY,
                gripper_closed: graph.current.gripper_closed,
            };
            matching_policy::CHUNK_ACTIONS
        ])
    }

    fn reset(&mut self) {}
}

#[test]
fn current_states_are_drawn_at_any_time_of_a_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(dir.path());
    let set = &sets[0];
    let current_frames = DatasetConfig::default().current_frames_per_trajectory as usize;
    for r in &set.realisations {
        assert_eq!(r.frames.len(), 6, "the keyframes are the demo frames");
        assert_eq!(r.current_frames.len(), current_frames);
    }
    let steps =
        |pick: fn(&data::Realisation) -> &Vec<(u32, matching_correspond::ObservedFrame)>| {
            set.realisations
                .iter()
                .flat_map(|r| pick(r).iter().map(|(s, _)| *s))
                .collect::<std::collections::BTreeSet<u32>>()
        };
    let (keyframes, extra) = (steps(|r| &r.frames), steps(|r| &r.current_frames));
    let config = data::SampleConfig::default();
    let mut rng = matching_policy::engine::params::Rng::new(5);
    let drawn: Vec<u32> = (0..300)
        .filter_map(|_| data::sample(set, &config, &mut rng))
        .map(|s| s.current_step)
        .collect();
    assert!(drawn.len() > 250);
    assert!(
        drawn
            .iter()
            .all(|s| keyframes.contains(s) || extra.contains(s))
    );
    let between = drawn.iter().filter(|s| !keyframes.contains(s)).count();
    assert!(
        between > drawn.len() / 4,
        "only {between} of {} current states lie between keyframes",
        drawn.len()
    );
}

#[test]
fn a_group_of_samples_shares_one_context_and_draws_its_own_current_states() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(dir.path());
    let config = data::SampleConfig::default();
    let mut rng = matching_policy::engine::params::Rng::new(9);
    let group = (0..20)
        .map(|_| data::sample_group(&sets[0], &config, 4, &mut rng))
        .find(|g| !g.is_empty())
        .unwrap();
    assert_eq!(group.len(), 4);
    assert!(
        group
            .iter()
            .all(|s| std::sync::Arc::ptr_eq(&s.context, &group[0].context))
    );
    let demo_frames: usize = group[0].context.demos.iter().map(Vec::len).sum();
    assert!(demo_frames >= 6, "one or two demos of 6 keyframes");
    let distinct: std::collections::BTreeSet<String> = group
        .iter()
        .map(|s| format!("{:?}", s.current.world_from_gripper))
        .collect();
    assert!(distinct.len() > 1, "the current states differ");
    for s in &group {
        assert!(
            s.current.nodes.iter().any(Option::is_some),
            "a current state shows the nodes"
        );
        assert_eq!(s.actions.len(), matching_policy::CHUNK_ACTIONS);
    }
}

#[test]
fn the_action_error_of_holding_still_is_the_holding_still_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let sets = tiny_dataset(&dir.path().join("data"));
    let e = matching_train::action_eval::score_actions(&mut HoldStill, &sets, 20, 3).unwrap();
    assert_eq!(e.samples, 20);
    for k in 0..e.translation_m.len() {
        assert!(
            (e.translation_m[k] - e.hold_translation_m[k]).abs() < 1e-9,
            "action {k}"
        );
        assert!(
            (e.rotation_rad[k] - e.hold_rotation_rad[k]).abs() < 1e-5,
            "action {k}"
        );
    }
    assert_eq!(e.gripper_agreement, e.hold_gripper_agreement);
    // The expert moves: later actions are farther from the current pose.
    assert!(e.hold_translation_m[7] > e.hold_translation_m[0]);
}

#[test]
fn bad_inputs_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let empty = data::read_dir(dir.path()).unwrap_err().to_string();
    assert!(
        empty.contains("no MatchingEngine task-set files"),
        "{empty}"
    );
    let missing = data::read_dir(&dir.path().join("nope"))
        .unwrap_err()
        .to_string();
    assert!(missing.contains("nope"), "{missing}");
    std::fs::write(dir.path().join("broken.mcap"), b"not mcap").unwrap();
    let broken = data::read_dir(dir.path()).unwrap_err().to_string();
    assert!(broken.contains("broken.mcap"), "{broken}");
    let not_state = Trainer::resume(&dir.path().join("broken.mcap"), tiny_config())
        .unwrap_err()
        .to_string();
    assert!(not_state.contains("broken.mcap"), "{not_state}");
    // A full disk is named as such (Linux's /dev/full answers every write with ENOSPC).
    let full = Path::new("/dev/full");
    if full.exists() {
        let e = TrainError::io(full, std::fs::write(full, b"x").unwrap_err()).to_string();
        assert!(e.contains("/dev/full") && e.contains("disk is full"), "{e}");
    }
    let other = TrainError::io(full, std::io::ErrorKind::PermissionDenied.into()).to_string();
    assert!(!other.contains("disk is full"), "{other}");
    // No data at all.
    let none = run(
        tiny_config(),
        None,
        Vec::new(),
        &[],
        &RunOptions {
            dir: dir.path().join("run"),
            log_every: 1,
            checkpoint_every: 1,
            resume: false,
            progress: false,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(none.contains("0 task sets"), "{none}");
}

#[test]
fn occupancy_pretraining_teaches_the_encoder_surface_shape() {
    use matching_train::pretrain::{PretrainConfig, pretrain_encoder};
    let mut network = matching_policy::network::Network::new(tiny_config().network, 3).unwrap();
    let before = network.params.values.clone();
    let config = PretrainConfig {
        steps: 300,
        groups: 16,
        instances: 6,
        lr: 3e-3,
        ..PretrainConfig::default()
    };
    let losses = pretrain_encoder(&mut network, &config, |_, _| {}).unwrap();
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    let (first, last) = (mean(&losses[..20]), mean(&losses[losses.len() - 20..]));
    assert!(last < 0.85 * first, "occupancy loss {first:.3} → {last:.3}");
    // Only the encoder's weights moved.
    let encoder = network.encoder_params();
    assert_ne!(
        network.params.values[encoder.clone()],
        before[encoder.clone()]
    );
    assert_eq!(network.params.values[encoder.end..], before[encoder.end..]);
}
