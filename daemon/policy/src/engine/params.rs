//! Named parameter tensors in one flat buffer, so the optimiser, clipping, EMA and checkpoints see
//! one slice.

use std::ops::Range;

/// One named tensor of a [`ParamSet`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamEntry {
    /// Its name, as in the checkpoint.
    pub name: String,
    /// Its shape (row-major).
    pub shape: Vec<usize>,
    /// Where it lies in the flat buffer.
    pub range: Range<usize>,
    /// Whether weight decay applies (matrices yes; biases and norms no).
    pub decay: bool,
}

/// How a tensor is initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
    /// Uniform in ±`1/√fan_in`·`gain`.
    Uniform {
        /// Inputs per output.
        fan_in: usize,
        /// Scale.
        gain: f32,
    },
}

/// A layout of named tensors and their values.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ParamSet {
    /// The tensors in order.
    pub entries: Vec<ParamEntry>,
    /// All values.
    pub values: Vec<f32>,
}

/// A small deterministic generator (SplitMix64) for initialisation and sampling.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    /// Uniform in `0..n`.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 32) as usize * n) >> 32
    }
}

impl ParamSet {
    /// Adds a tensor and returns its range.
    pub fn add(&mut self, name: &str, shape: &[usize], init: Init, rng: &mut Rng) -> Range<usize> {
        let len: usize = shape.iter().product();
        let start = self.values.len();
        match init {
            Init::Zeros => self.values.resize(start + len, 0.0),
            Init::Ones => self.values.resize(start + len, 1.0),
            Init::Uniform { fan_in, gain } => {
                let bound = gain / (fan_in.max(1) as f32).sqrt();
                self.values
                    .extend((0..len).map(|_| (rng.uniform() * 2.0 - 1.0) * bound));
            }
        }
        let range = start..start + len;
        self.entries.push(ParamEntry {
            name: name.to_owned(),
            shape: shape.to_vec(),
            range: range.clone(),
            decay: shape.len() > 1,
        });
        range
    }

    /// Number of scalars.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// A weight-decay mask over the flat buffer.
    pub fn decay_mask(&self) -> Vec<bool> {
        let mut mask = vec![false; self.len()];
        for e in &self.entries {
            mask[e.range.clone()].fill(e.decay);
        }
        mask
    }
}
