//! The task sets a step's batches draw from: a window of `pool` consecutive sets of an endless
//! sequence, sliding by one set every `steps_per_set` steps, filled by a background thread that
//! reads (or generates) the next set ahead of need, so memory holds about `pool` sets whatever
//! the size of the dataset.
//!
//! The sequence is the dataset's files, memory-mapped and shuffled anew in every pass over them,
//! or sets generated on the fly ([`crate::generated`]). Set `i` of either is a pure function of
//! the seed and `i`, so the data of every step, and a resumed run, are the same as in a straight
//! run. A dataset of at most `pool` files is held whole, in file order.

use std::{collections::VecDeque, ops::Range, path::PathBuf, sync::mpsc};

use matching_policy::engine::params::Rng;
use matching_sim::render::{Renderer, default_cameras};

use crate::{
    data::{DataError, TaskSet, check_task_set_file},
    generated::{self, GenerateConfig},
};

/// How many sets a step draws from and how fast that window moves on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetWindow {
    /// Task sets the batches of a step draw from.
    pub pool: usize,
    /// Steps after which the window's oldest set gives way to the next.
    pub steps_per_set: u64,
}

impl Default for SetWindow {
    fn default() -> Self {
        Self {
            pool: 32,
            steps_per_set: 20,
        }
    }
}

impl SetWindow {
    /// Checks the sizes.
    pub fn validate(&self) -> Result<(), DataError> {
        let bad = |reason: &str| Err(DataError::WindowSettings(reason.into()));
        if self.pool == 0 {
            return bad("the pool needs at least one set");
        }
        if self.steps_per_set == 0 {
            return bad("steps per set must be positive");
        }
        Ok(())
    }

    /// Whether a dataset of `count` files is held whole (in file order) rather than streamed.
    pub fn holds_whole(&self, count: usize) -> bool {
        count <= self.pool
    }

    /// The indices of the sequence's sets that step `step` draws from.
    pub fn at(&self, step: u64) -> Range<u64> {
        let first = step / self.steps_per_set;
        first..first + self.pool as u64
    }
}

/// Where the sequence's sets come from.
#[derive(Debug, Clone)]
pub enum SetSource {
    /// Task-set files (`matchingd dataset generate`), each pass over them in its own order.
    Files {
        /// The files.
        files: Vec<PathBuf>,
        /// Seed of the passes' orders.
        seed: u64,
    },
    /// Sets generated on the fly.
    Generated(GenerateConfig),
}

/// The file of set `index` of the sequence over `count` files: pass `index / count` visits every
/// file once, in an order drawn from `seed` and the pass.
pub fn file_of(index: u64, count: usize, seed: u64) -> usize {
    let pass = index / count as u64;
    let mut order: Vec<usize> = (0..count).collect();
    let mut rng = Rng::new(seed ^ pass.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    for i in (1..count).rev() {
        order.swap(i, rng.below(i + 1));
    }
    order[(index % count as u64) as usize]
}

/// Makes set `i` of the sequence.
type MakeSet = Box<dyn FnMut(u64) -> Result<TaskSet, DataError> + Send>;

/// The sets of the steps from a given one on: a background thread makes them in order, one ahead
/// of need, and the pool keeps the window of the current step.
pub struct Pool {
    window: SetWindow,
    /// The number of sets when the dataset is held whole (no more files than the pool).
    whole: Option<u64>,
    sets: VecDeque<TaskSet>,
    first: u64,
    made: mpsc::Receiver<Result<TaskSet, DataError>>,
}

impl Pool {
    /// A pool for the steps from `step` on. Every file is checked first (its task-set record
    /// only), so a bad one is named now rather than hours into a run; reading or generating the
    /// sets then starts in the background.
    pub fn starting_at(source: SetSource, window: SetWindow, step: u64) -> Result<Self, DataError> {
        window.validate()?;
        let (whole, mut make): (Option<u64>, MakeSet) = match source {
            SetSource::Files { files, seed } => {
                if files.is_empty() {
                    return Err(DataError::NoFiles);
                }
                for file in &files {
                    check_task_set_file(file)?;
                }
                let count = files.len();
                let whole = window.holds_whole(count).then_some(count as u64);
                let make = move |index: u64| {
                    let file = match whole {
                        Some(_) => index as usize,
                        None => file_of(index, count, seed),
                    };
                    TaskSet::read(&files[file])
                };
                (whole, Box::new(make))
            }
            SetSource::Generated(config) => {
                config.validate()?;
                let renderer = Renderer::new(default_cameras(config.width, config.height)?)?;
                let make = move |index| generated::build(&config, index, &renderer);
                (None, Box::new(make))
            }
        };
        let first = match whole {
            Some(_) => 0,
            None => window.at(step).start,
        };
        let (tx, made) = mpsc::sync_channel(1);
        std::thread::spawn(move || {
            for index in first..whole.unwrap_or(u64::MAX) {
                if tx.send(make(index)).is_err() {
                    return;
                }
            }
        });
        Ok(Self {
            window,
            whole,
            sets: VecDeque::new(),
            first,
            made,
        })
    }

    /// The sets step `step` draws from (steps in increasing order); waits for the ones not made
    /// yet.
    pub fn at(&mut self, step: u64) -> Result<&[TaskSet], DataError> {
        let window = match self.whole {
            Some(count) => 0..count,
            None => self.window.at(step),
        };
        while self.first < window.start {
            self.sets.pop_front();
            self.first += 1;
        }
        while self.first + (self.sets.len() as u64) < window.end {
            let set = self.made.recv().map_err(|_| DataError::ReaderStopped)??;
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
        let window = SetWindow {
            pool: 4,
            steps_per_set: 10,
        };
        assert_eq!(window.at(0), 0..4);
        assert_eq!(window.at(9), 0..4);
        assert_eq!(window.at(10), 1..5);
        assert_eq!(window.at(95), 9..13);
    }

    #[test]
    fn every_pass_visits_every_file_once_in_its_own_order() {
        let count = 7;
        let pass = |p: u64| -> Vec<usize> {
            (p * count as u64..(p + 1) * count as u64)
                .map(|i| file_of(i, count, 3))
                .collect()
        };
        for p in 0..3 {
            let mut files = pass(p);
            files.sort_unstable();
            assert_eq!(files, (0..count).collect::<Vec<_>>());
        }
        assert_ne!(pass(0), pass(1));
        assert_eq!(pass(1), pass(1));
        assert_ne!(
            pass(0),
            (0..count as u64)
                .map(|i| file_of(i, count, 4))
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn bad_sizes_are_refused_by_name() {
        for (window, word) in [
            (
                SetWindow {
                    pool: 0,
                    ..SetWindow::default()
                },
                "pool",
            ),
            (
                SetWindow {
                    steps_per_set: 0,
                    ..SetWindow::default()
                },
                "steps per set",
            ),
        ] {
            let e = window.validate().expect_err("refused").to_string();
            assert!(e.contains(word), "{e}");
        }
        assert!(matches!(
            Pool::starting_at(
                SetSource::Files {
                    files: Vec::new(),
                    seed: 0
                },
                SetWindow::default(),
                0
            ),
            Err(DataError::NoFiles)
        ));
    }
}
