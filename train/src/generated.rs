//! Training data generated on the fly, as Instant Policy does: MatchingEngine task sets built in
//! memory on a background thread while the trainer runs, so a long run keeps meeting new tasks
//! and needs no dataset on disk.
//!
//! The batches of step `s` draw from a pool of `pool` consecutive generated sets, starting at set
//! `s / steps_per_set`: every `steps_per_set` steps the oldest set gives way to a new one. Set `i`
//! is a pure function of the seed and `i` (the dataset generator's set `i`, from the training
//! split only), so the data of every step, and a resumed run, are the same as in a straight run.

use std::{collections::VecDeque, ops::Range, path::PathBuf, sync::mpsc};

use matching_sim::{
    dataset::{DatasetConfig, RealisationLayouts, build_set},
    layout::LayoutPerturbation,
    render::{Renderer, default_cameras},
    split::Split,
};

use crate::data::{DataError, TaskSet};

/// Settings of generated training data.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateConfig {
    /// Seed of the generated dataset.
    pub seed: u64,
    /// Task sets the batches of a step draw from.
    pub pool: usize,
    /// Steps after which the pool's oldest set gives way to a new one.
    pub steps_per_set: u64,
    /// Realisations (expert trajectories) per set.
    pub realisations: u32,
    /// How a set's realisations after the first are laid out.
    pub layouts: RealisationLayouts,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Default for GenerateConfig {
    fn default() -> Self {
        let dataset = DatasetConfig::default();
        Self {
            seed: 0,
            pool: 32,
            steps_per_set: 20,
            realisations: dataset.realisations,
            layouts: RealisationLayouts::Perturb(LayoutPerturbation::LAYOUT_EASY),
            width: dataset.width,
            height: dataset.height,
        }
    }
}

/// Attempts at a set whose task cannot be built or whose expert fails (each with another seed).
const ATTEMPTS: u64 = 8;

impl GenerateConfig {
    /// Checks the sizes.
    pub fn validate(&self) -> Result<(), DataError> {
        let bad = |reason: &str| Err(DataError::GenerateSettings(reason.into()));
        if self.pool == 0 {
            return bad("the pool needs at least one set");
        }
        if self.steps_per_set == 0 {
            return bad("steps per set must be positive");
        }
        if self.realisations < 2 {
            return bad("a set needs two realisations (a demo and a current state)");
        }
        self.dataset().validate().map_err(DataError::Sim)
    }

    /// The dataset the sets come from (the training split only: held-out sets never appear).
    pub fn dataset(&self) -> DatasetConfig {
        DatasetConfig {
            seed: self.seed,
            split: Split::Train,
            realisations: self.realisations,
            layouts: self.layouts,
            width: self.width,
            height: self.height,
            ..DatasetConfig::default()
        }
    }

    /// The generated sets that step `step` draws from.
    pub fn window(&self, step: u64) -> Range<u64> {
        let first = step / self.steps_per_set;
        first..first + self.pool as u64
    }
}

/// Builds generated set `index`: the dataset's set `index`, or, where its task cannot be built or
/// its expert fails, the next of a few other seeds for the same index.
pub fn build(
    config: &GenerateConfig,
    index: u64,
    renderer: &Renderer,
) -> Result<TaskSet, DataError> {
    let dataset = config.dataset();
    let mut last = String::new();
    for attempt in 0..ATTEMPTS {
        let set_index = index | (attempt << 48);
        match build_set(&dataset, set_index, renderer) {
            Ok(file) => {
                return TaskSet::from_file(file, &PathBuf::from(format!("generated set {index}")));
            }
            Err(e) => last = e.to_string(),
        }
    }
    Err(DataError::Generate {
        index,
        reason: format!("no attempt of {ATTEMPTS} made a usable set; the last: {last}"),
    })
}

/// `count` sets for validation: generated like the training sets but from another seed, so none
/// of them is ever trained on.
pub fn validation_sets(config: &GenerateConfig, count: usize) -> Result<Vec<TaskSet>, DataError> {
    config.validate()?;
    let renderer = Renderer::new(default_cameras(config.width, config.height)?)?;
    let held_out = GenerateConfig {
        seed: config.seed ^ VALIDATION_SEED,
        ..*config
    };
    (0..count as u64)
        .map(|i| build(&held_out, i, &renderer))
        .collect()
}

/// Mixed into the seed of the validation sets.
const VALIDATION_SEED: u64 = 0x7A11_DA7E_5E75_0001;

/// The sets of the steps from a given one on: a background thread builds them in order, one ahead
/// of need, and the pool keeps the window of the current step.
pub struct Pool {
    config: GenerateConfig,
    sets: VecDeque<TaskSet>,
    first: u64,
    built: mpsc::Receiver<Result<TaskSet, DataError>>,
}

impl Pool {
    /// A pool for the steps from `step` on (building starts at once, in the background).
    pub fn starting_at(config: GenerateConfig, step: u64) -> Result<Self, DataError> {
        config.validate()?;
        let renderer = Renderer::new(default_cameras(config.width, config.height)?)?;
        let first = config.window(step).start;
        let (tx, built) = mpsc::sync_channel(1);
        std::thread::spawn(move || {
            for index in first.. {
                if tx.send(build(&config, index, &renderer)).is_err() {
                    return;
                }
            }
        });
        Ok(Self {
            config,
            sets: VecDeque::new(),
            first,
            built,
        })
    }

    /// The sets step `step` draws from (steps in increasing order); waits for the ones not built
    /// yet.
    pub fn at(&mut self, step: u64) -> Result<&[TaskSet], DataError> {
        let window = self.config.window(step);
        while self.first < window.start {
            self.sets.pop_front();
            self.first += 1;
        }
        while self.first + (self.sets.len() as u64) < window.end {
            let set = self.built.recv().map_err(|_| DataError::Generate {
                index: self.first + self.sets.len() as u64,
                reason: "the generator thread stopped".into(),
            })??;
            self.sets.push_back(set);
        }
        Ok(self.sets.make_contiguous())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_slides_by_one_set_every_steps_per_set() {
        let config = GenerateConfig {
            pool: 4,
            steps_per_set: 10,
            ..GenerateConfig::default()
        };
        assert_eq!(config.window(0), 0..4);
        assert_eq!(config.window(9), 0..4);
        assert_eq!(config.window(10), 1..5);
        assert_eq!(config.window(95), 9..13);
    }

    #[test]
    fn bad_sizes_are_refused_by_name() {
        for (config, word) in [
            (
                GenerateConfig {
                    pool: 0,
                    ..GenerateConfig::default()
                },
                "pool",
            ),
            (
                GenerateConfig {
                    steps_per_set: 0,
                    ..GenerateConfig::default()
                },
                "steps per set",
            ),
            (
                GenerateConfig {
                    realisations: 1,
                    ..GenerateConfig::default()
                },
                "two realisations",
            ),
        ] {
            let e = config.validate().expect_err("refused").to_string();
            assert!(e.contains(word), "{e}");
        }
    }
}
