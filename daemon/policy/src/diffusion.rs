//! Diffusion over the action frames: the squared-cosine schedule, the normalised action space,
//! the 7-d flow target per gripper node, x̂₀ from the flow (least-squares rigid fit), and the DDIM sampler
//! with overlap seeding.
//!
//! An action k (0-based; j = k + 1) lives in a normalised 7-vector `[t / (1 cm·j), r / (3°·j), g]`
//! with `t` its translation, `r` its rotation vector (both `current_from_action`) and `g` = +1
//! closed, −1 open (METHOD.md, "noise scale").

use matching_geometry::{
    fit::rigid_fit,
    gripper::{GRIPPER_KEYPOINT_COUNT, GRIPPER_KEYPOINTS_IN_GRIPPER},
    pose::{Pose3, Quat, Vec3, normalized},
};

use crate::{Action, engine::params::Rng, input::ActionNodes, network::OUTPUT_WIDTH};

/// Training diffusion steps.
pub const TRAIN_STEPS: usize = 100;
/// Translation scale of action step 1, metres.
pub const TRANSLATION_SCALE_M: f32 = 0.01;
/// Rotation scale of action step 1, radians (3°).
pub const ROTATION_SCALE_RAD: f32 = 3.0 * std::f32::consts::PI / 180.0;

/// A normalised action.
pub type ActionVector = [f32; 7];

/// The squared-cosine noise schedule (Nichol & Dhariwal), `TRAIN_STEPS` steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    alpha_bar: Vec<f32>,
}

impl Default for Schedule {
    fn default() -> Self {
        let s = 0.008f64;
        let f = |t: f64| {
            (((t / TRAIN_STEPS as f64 + s) / (1.0 + s)) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut alpha_bar = Vec::with_capacity(TRAIN_STEPS);
        let mut product = 1.0f64;
        for t in 0..TRAIN_STEPS {
            let beta = (1.0 - f(t as f64 + 1.0) / f(t as f64)).min(0.999);
            product *= 1.0 - beta;
            alpha_bar.push(product as f32);
        }
        Self { alpha_bar }
    }
}

impl Schedule {
    /// ᾱ at step `t` (0-based; ᾱ = 1 before step 0).
    pub fn alpha_bar(&self, t: Option<usize>) -> f32 {
        t.map_or(1.0, |t| self.alpha_bar[t.min(TRAIN_STEPS - 1)])
    }

    /// `x_t = √ᾱ x₀ + √(1−ᾱ) ε`.
    pub fn noised(&self, x0: &ActionVector, eps: &ActionVector, t: usize) -> ActionVector {
        let a = self.alpha_bar(Some(t));
        std::array::from_fn(|i| a.sqrt() * x0[i] + (1.0 - a).sqrt() * eps[i])
    }
}

fn scales(k: usize) -> (f32, f32) {
    let j = (k + 1) as f32;
    (TRANSLATION_SCALE_M * j, ROTATION_SCALE_RAD * j)
}

/// Action `k` of a chunk as a normalised vector.
pub fn normalize(action: &Action, k: usize) -> ActionVector {
    let (st, sr) = scales(k);
    let t = action.current_from_action.translation / st;
    let r = action.current_from_action.rotation.to_scaled_axis() / sr;
    [
        t.x,
        t.y,
        t.z,
        r.x,
        r.y,
        r.z,
        if action.gripper_closed { 1.0 } else { -1.0 },
    ]
}

/// The pose of a normalised action `k` (`current_from_action`).
pub fn pose_of(x: &ActionVector, k: usize) -> Pose3 {
    let (st, sr) = scales(k);
    let r = Vec3::new(x[3], x[4], x[5]) * sr;
    Pose3::from_parts(Vec3::new(x[0], x[1], x[2]) * st, Quat::from_scaled_axis(r))
}

/// The action a normalised vector stands for; the gripper by sign.
pub fn denormalize(x: &ActionVector, k: usize) -> Action {
    Action {
        current_from_action: normalized(pose_of(x, k)),
        gripper_closed: x[6] > 0.0,
    }
}

/// What the network sees of a (noisy) normalised action `k` at level `t`.
pub fn action_nodes(x: &ActionVector, k: usize, t: usize) -> ActionNodes {
    let pose = pose_of(x, k);
    ActionNodes {
        keypoints: GRIPPER_KEYPOINTS_IN_GRIPPER.map(|p| pose * p),
        gripper: x[6],
        level: t as f32 / (TRAIN_STEPS - 1) as f32,
    }
}

/// The 7-d target of each gripper node of action `k`: the flow from `noisy` to `clean`, split
/// into its translation-induced part ∇p_t, its rotation-induced part ∇p_R (both over the
/// step's translation scale) and the gripper residual ∇a.
pub fn flow_target(
    noisy: &ActionVector,
    clean: &ActionVector,
    k: usize,
) -> [[f32; OUTPUT_WIDTH]; GRIPPER_KEYPOINT_COUNT] {
    let (st, _) = scales(k);
    let (tn, tc) = (pose_of(noisy, k), pose_of(clean, k));
    let relative = tc.rotation * tn.rotation.inverse();
    let dt = (tc.translation - tn.translation) / st;
    GRIPPER_KEYPOINTS_IN_GRIPPER.map(|g| {
        let arm = tn * g - tn.translation;
        let dr = (relative * arm - arm) / st;
        [dt.x, dt.y, dt.z, dr.x, dr.y, dr.z, clean[6] - noisy[6]]
    })
}

/// x̂₀ of action `k` from the network's flow at its gripper nodes: node positions
/// `x̃ + ∇p_R + mean ∇p_t`, then the least-squares rigid fit from the gripper keypoints; the
/// gripper `ã + ∇a` (mean over nodes). `None` when the fit is degenerate.
pub fn denoised(noisy: &ActionVector, flow: &[f32], k: usize) -> Option<ActionVector> {
    let (st, sr) = scales(k);
    let pose = pose_of(noisy, k);
    let rows: Vec<&[f32]> = flow.chunks_exact(OUTPUT_WIDTH).collect();
    let n = rows.len() as f32;
    let mean_t = rows
        .iter()
        .map(|r| Vec3::new(r[0], r[1], r[2]))
        .sum::<Vec3>()
        / n
        * st;
    let targets: Vec<Vec3> = GRIPPER_KEYPOINTS_IN_GRIPPER
        .iter()
        .zip(&rows)
        .map(|(g, r)| pose * *g + Vec3::new(r[3], r[4], r[5]) * st + mean_t)
        .collect();
    let fit = rigid_fit(&GRIPPER_KEYPOINTS_IN_GRIPPER, &targets)?;
    let t = fit.translation / st;
    let r = fit.rotation.to_scaled_axis() / sr;
    let g = noisy[6] + rows.iter().map(|r| r[6]).sum::<f32>() / n;
    Some([t.x, t.y, t.z, r.x, r.y, r.z, g])
}

/// DDIM settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SamplerConfig {
    /// Denoising steps (METHOD.md: 4).
    pub steps: usize,
    /// Seed of the initial noise.
    pub seed: u64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self { steps: 4, seed: 0 }
    }
}

/// The training steps DDIM visits, highest first (trailing spacing: the first is T − 1).
pub fn timesteps(steps: usize) -> Vec<usize> {
    let steps = steps.clamp(1, TRAIN_STEPS);
    (0..steps)
        .map(|i| TRAIN_STEPS - 1 - (i * TRAIN_STEPS) / steps)
        .collect()
}

/// Deterministic DDIM (η = 0) over `count` actions. `denoise(x_t, t)` returns x̂₀ of every
/// action. The first `seed.len()` actions are the overlap seed: at every step they are held at
/// the seed noised to that step's level, and only the final step's x̂₀ replaces them.
pub fn sample(
    schedule: &Schedule,
    config: SamplerConfig,
    count: usize,
    seed: &[ActionVector],
    mut denoise: impl FnMut(&[ActionVector], usize) -> Vec<ActionVector>,
) -> Vec<ActionVector> {
    let mut rng = Rng::new(config.seed);
    let mut normal = || -> ActionVector { std::array::from_fn(|_| rng.normal()) };
    let seeded = seed.len().min(count);
    let seed_noise: Vec<ActionVector> = (0..seeded).map(|_| normal()).collect();
    let mut x: Vec<ActionVector> = (0..count).map(|_| normal()).collect();
    let steps = timesteps(config.steps);
    let mut x0 = x.clone();
    for (i, &t) in steps.iter().enumerate() {
        for s in 0..seeded {
            x[s] = schedule.noised(&seed[s], &seed_noise[s], t);
        }
        x0 = denoise(&x, t);
        let Some(&next) = steps.get(i + 1) else {
            break;
        };
        let (a, a_next) = (schedule.alpha_bar(Some(t)), schedule.alpha_bar(Some(next)));
        for (xi, x0i) in x.iter_mut().zip(&x0) {
            for d in 0..7 {
                let eps = (xi[d] - a.sqrt() * x0i[d]) / (1.0 - a).sqrt();
                xi[d] = a_next.sqrt() * x0i[d] + (1.0 - a_next).sqrt() * eps;
            }
        }
    }
    x0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::params::Rng;
    use proptest::prelude::*;

    fn random_action(rng: &mut Rng) -> ActionVector {
        let mut v: ActionVector = std::array::from_fn(|_| rng.uniform() * 2.0 - 1.0);
        v[6] = if rng.uniform() > 0.5 { 1.0 } else { -1.0 };
        v
    }

    #[test]
    fn schedule_runs_from_clean_to_noise() {
        let s = Schedule::default();
        assert!(s.alpha_bar(Some(0)) > 0.99);
        assert!(s.alpha_bar(Some(TRAIN_STEPS - 1)) < 1e-3);
        assert!((1..TRAIN_STEPS).all(|t| s.alpha_bar(Some(t)) < s.alpha_bar(Some(t - 1))));
        assert_eq!(timesteps(4), vec![99, 74, 49, 24]);
    }

    #[test]
    fn normalisation_round_trips() {
        let mut rng = Rng::new(3);
        for k in 0..8 {
            let x = random_action(&mut rng);
            let back = normalize(&denormalize(&x, k), k);
            for d in 0..7 {
                let want = if d == 6 { x[6].signum() } else { x[d] };
                assert!((back[d] - want).abs() < 1e-4, "{k} {d}: {x:?} → {back:?}");
            }
        }
    }

    proptest! {
        /// The exact flow target gives back the clean action through x̂₀ (rigid fit from
        /// noise-free keypoints recovers the SE(3)).
        #[test]
        fn the_true_flow_recovers_the_clean_action(seed in 0u64..10_000, k in 0usize..8) {
            let mut rng = Rng::new(seed);
            let clean = random_action(&mut rng);
            let noisy: ActionVector = std::array::from_fn(|_| rng.normal() * 1.5);
            let flow: Vec<f32> = flow_target(&noisy, &clean, k).concat();
            let x0 = denoised(&noisy, &flow, k).expect("fit");
            for d in 0..7 {
                prop_assert!((x0[d] - clean[d]).abs() < 2e-3, "{d}: {x0:?} vs {clean:?}");
            }
        }
    }

    #[test]
    fn sampling_is_deterministic_for_a_seed() {
        let schedule = Schedule::default();
        let mut rng = Rng::new(9);
        let target: Vec<ActionVector> = (0..8).map(|_| random_action(&mut rng)).collect();
        // A denoiser that pulls halfway to a target from wherever it starts.
        let run = |seed| {
            sample(
                &schedule,
                SamplerConfig { steps: 4, seed },
                8,
                &[],
                |x, _| {
                    x.iter()
                        .zip(&target)
                        .map(|(a, b)| std::array::from_fn(|d| 0.5 * (a[d] + b[d])))
                        .collect()
                },
            )
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }

    #[test]
    fn overlap_seeding_holds_the_seed_until_the_last_step() {
        let schedule = Schedule::default();
        let mut rng = Rng::new(5);
        let seed: Vec<ActionVector> = (0..4).map(|_| random_action(&mut rng)).collect();
        let mut seen: Vec<(usize, Vec<ActionVector>)> = Vec::new();
        let config = SamplerConfig { steps: 4, seed: 7 };
        let out = sample(&schedule, config, 8, &seed, |x, t| {
            seen.push((t, x.to_vec()));
            x.iter().map(|a| a.map(|v| v + 0.25)).collect()
        });
        assert_eq!(seen.len(), 4);
        // The seeded half is exactly the seed noised to each step's level, with one fixed noise.
        let mut noise_rng = Rng::new(7);
        let seed_noise: Vec<ActionVector> = (0..4)
            .map(|_| std::array::from_fn(|_| noise_rng.normal()))
            .collect();
        for (t, x) in &seen {
            for s in 0..4 {
                assert_eq!(
                    x[s],
                    schedule.noised(&seed[s], &seed_noise[s], *t),
                    "step {t}"
                );
            }
        }
        // Only the final step moved them: the output is that step's x̂₀.
        let last = &seen[3].1;
        for s in 0..8 {
            assert_eq!(out[s], last[s].map(|v| v + 0.25));
        }
        // The free half went through every step (its inputs differ from step to step).
        assert_ne!(seen[0].1[6], seen[1].1[6]);
    }
}
