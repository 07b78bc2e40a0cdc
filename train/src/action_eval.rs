//! Offline action error of a policy checkpoint: on samples drawn from task sets it has not trained
//! on (no augmentation), how far each of its K predicted actions lands from the expert's, beside
//! the error of holding still. Cheaper than a closed-loop evaluation and tells a policy that has
//! learned little (its error near holding still's) from one whose trouble is closed-loop.

use matching_geometry::pose::rotation_angle_between;
use matching_policy::{CHUNK_ACTIONS, Policy, PolicyError, engine::params::Rng};

use crate::data::{SampleConfig, TaskSet, sample};

/// Mean errors per action index over the scored samples.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ActionErrors {
    /// Samples scored.
    pub samples: usize,
    /// Mean translation error of action k, metres.
    pub translation_m: [f64; CHUNK_ACTIONS],
    /// Mean rotation error of action k, radians.
    pub rotation_rad: [f64; CHUNK_ACTIONS],
    /// Share of actions whose gripper state is the expert's.
    pub gripper_agreement: f64,
    /// Mean translation of the expert's action k (the error of holding still), metres.
    pub hold_translation_m: [f64; CHUNK_ACTIONS],
    /// Mean rotation of the expert's action k (the error of holding still), radians.
    pub hold_rotation_rad: [f64; CHUNK_ACTIONS],
    /// Share of actions whose gripper state is the current one (holding still's agreement).
    pub hold_gripper_agreement: f64,
}

/// Scores `policy` on `samples` samples of `sets` (one demo or two, as training draws them; no
/// augmentation), deterministic for `seed`.
pub fn score_actions(
    policy: &mut dyn Policy,
    sets: &[TaskSet],
    samples: usize,
    seed: u64,
) -> Result<ActionErrors, PolicyError> {
    let config = SampleConfig {
        gripper_flip: 0.0,
        perturbation: 0.0,
        correspondence_dropout: 0.0,
        position_noise_m: 0.0,
        ..SampleConfig::default()
    };
    let mut rng = Rng::new(seed);
    let k = CHUNK_ACTIONS;
    let mut e = ActionErrors {
        samples: 0,
        translation_m: [0.0; CHUNK_ACTIONS],
        rotation_rad: [0.0; CHUNK_ACTIONS],
        gripper_agreement: 0.0,
        hold_translation_m: [0.0; CHUNK_ACTIONS],
        hold_rotation_rad: [0.0; CHUNK_ACTIONS],
        hold_gripper_agreement: 0.0,
    };
    let mut attempts = 0;
    while e.samples < samples && attempts < 20 * samples.max(1) && !sets.is_empty() {
        attempts += 1;
        let Some(s) = sample(&sets[rng.below(sets.len())], &config, &mut rng) else {
            continue;
        };
        if s.actions.len() < k {
            continue;
        }
        policy.reset();
        let predicted = policy.predict(&s.graph(), &[])?;
        let closed_now = s.current.gripper_closed;
        for (i, (p, truth)) in predicted.iter().zip(&s.actions).take(k).enumerate() {
            let (pt, tt) = (p.current_from_action, truth.current_from_action);
            e.translation_m[i] += f64::from((pt.translation - tt.translation).length());
            e.rotation_rad[i] += f64::from(rotation_angle_between(pt.rotation, tt.rotation));
            e.gripper_agreement += f64::from(u8::from(p.gripper_closed == truth.gripper_closed));
            e.hold_translation_m[i] += f64::from(tt.translation.length());
            e.hold_rotation_rad[i] += f64::from(rotation_angle_between(
                tt.rotation,
                matching_geometry::pose::Quat::IDENTITY,
            ));
            e.hold_gripper_agreement += f64::from(u8::from(closed_now == truth.gripper_closed));
        }
        e.samples += 1;
    }
    let n = e.samples.max(1) as f64;
    for v in e
        .translation_m
        .iter_mut()
        .chain(&mut e.rotation_rad)
        .chain(&mut e.hold_translation_m)
        .chain(&mut e.hold_rotation_rad)
    {
        *v /= n;
    }
    e.gripper_agreement /= n * k as f64;
    e.hold_gripper_agreement /= n * k as f64;
    Ok(e)
}
