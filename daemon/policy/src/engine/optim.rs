//! AdamW with decoupled weight decay, global-norm gradient clipping and an exponential moving
//! average of the weights, over flat parameter buffers.

use super::ops::log_pass;

/// AdamW settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-2,
        }
    }
}

/// AdamW state: the moment estimates and the step count.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    /// Settings.
    pub config: AdamWConfig,
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
    /// Steps taken.
    pub step: u64,
    decay: Vec<bool>,
}

impl AdamW {
    /// Fresh state for `len` parameters; `decay` says which ones decay.
    pub fn new(config: AdamWConfig, decay: Vec<bool>) -> Self {
        let len = decay.len();
        Self {
            config,
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
            decay,
        }
    }

    /// One update of `params` with `grads` at learning rate `lr`.
    pub fn update(&mut self, params: &mut [f32], grads: &[f32], lr: f32) {
        // Parameters, gradients and both moments read; parameters and moments written.
        log_pass(|| (4 * params.len(), 3 * params.len()));
        self.step += 1;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powi(self.step.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step.min(i32::MAX as u64) as i32);
        for i in 0..params.len() {
            let g = grads[i];
            self.m[i] = c.beta1 * self.m[i] + (1.0 - c.beta1) * g;
            self.v[i] = c.beta2 * self.v[i] + (1.0 - c.beta2) * g * g;
            let mhat = self.m[i] / bc1;
            let vhat = self.v[i] / bc2;
            if self.decay[i] {
                params[i] -= lr * c.weight_decay * params[i];
            }
            params[i] -= lr * mhat / (vhat.sqrt() + c.eps);
        }
    }
}

/// Scales `grads` so their global L2 norm is at most `max_norm`; returns the norm before.
pub fn clip_global_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    log_pass(|| (grads.len(), grads.len()));
    let norm = grads.iter().map(|g| (g * g) as f64).sum::<f64>().sqrt() as f32;
    if norm > max_norm && norm > 0.0 {
        let s = max_norm / norm;
        grads.iter_mut().for_each(|g| *g *= s);
    }
    norm
}

/// `ema ← decay · ema + (1 − decay) · params`.
pub fn ema_update(ema: &mut [f32], params: &[f32], decay: f32) {
    for (e, p) in ema.iter_mut().zip(params) {
        *e = decay * *e + (1.0 - decay) * p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adamw_minimises_a_quadratic() {
        let mut p = vec![3.0f32, -2.0];
        let mut opt = AdamW::new(AdamWConfig::default(), vec![true, false]);
        for _ in 0..2000 {
            let g: Vec<f32> = p.iter().map(|x| 2.0 * x).collect();
            opt.update(&mut p, &g, 1e-2);
        }
        assert!(p.iter().all(|x| x.abs() < 1e-2), "{p:?}");
    }

    #[test]
    fn clipping_bounds_the_norm_and_keeps_the_direction() {
        let mut g = vec![3.0f32, 4.0];
        assert_eq!(clip_global_norm(&mut g, 1.0), 5.0);
        assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
        let mut small = vec![0.1f32];
        clip_global_norm(&mut small, 1.0);
        assert_eq!(small, vec![0.1]);
    }

    #[test]
    fn ema_moves_toward_the_weights() {
        let mut e = vec![0.0f32];
        ema_update(&mut e, &[1.0], 0.9);
        assert!((e[0] - 0.1).abs() < 1e-6);
    }
}
