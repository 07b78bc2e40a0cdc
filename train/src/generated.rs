//! Training data generated on the fly, as Instant Policy does: MatchingEngine task sets built in
//! memory on a background thread while the trainer runs ([`crate::sets::Pool`]), so a long run
//! keeps meeting new tasks and needs no dataset on disk. Generated set `i` is the dataset
//! generator's set `i` (from the training split only), a pure function of the seed and `i`.

use std::path::PathBuf;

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
    /// Realisations (expert trajectories) per set.
    pub realisations: u32,
    /// How a set's realisations after the first are laid out.
    pub layouts: RealisationLayouts,
    /// Frames rendered besides the keyframes per trajectory, at random steps: the current
    /// states (0 in run configs from before they existed, whose sets had none).
    #[serde(default)]
    pub current_frames: u32,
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
            realisations: dataset.realisations,
            layouts: RealisationLayouts::Perturb(LayoutPerturbation::LAYOUT_EASY),
            current_frames: dataset.current_frames_per_trajectory,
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
        if self.realisations < 2 {
            return Err(DataError::GenerateSettings(
                "a set needs two realisations (a demo and a current state)".into(),
            ));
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
            current_frames_per_trajectory: self.current_frames,
            width: self.width,
            height: self.height,
            ..DatasetConfig::default()
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_of_one_realisation_is_refused_by_name() {
        let config = GenerateConfig {
            realisations: 1,
            ..GenerateConfig::default()
        };
        let e = config.validate().expect_err("refused").to_string();
        assert!(e.contains("two realisations"), "{e}");
    }
}
