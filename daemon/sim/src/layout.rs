//! Layouts: where the objects of a task set stand on the table. Fresh random layouts for new
//! realisations, and perturbations of a reference layout for the evaluation levels
//! (Layout-Easy: ±30°, 3–5 cm; Layout-Hard: 90–150°, 3–5 cm). Colliding layouts are rejected.

use glamx::{Pose3, Quat, Vec3};
use parry3d::query::distance;

use crate::{SimError, rng::SimRng, task::TaskSpec, world::ObjectState};

/// Smallest gap between the convex hulls of two objects in a layout, metres.
pub const LAYOUT_CLEARANCE_M: f32 = 0.015;
/// Layouts tried before giving up.
const MAX_ATTEMPTS: usize = 500;

/// The region of the table objects are placed in, metres in the world (robot base) frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Workspace {
    /// Smallest x of an object's origin.
    pub x_min: f32,
    /// Largest x.
    pub x_max: f32,
    /// Smallest y.
    pub y_min: f32,
    /// Largest y.
    pub y_max: f32,
}

impl Default for Workspace {
    fn default() -> Self {
        Self {
            x_min: 0.35,
            x_max: 0.7,
            y_min: -0.28,
            y_max: 0.28,
        }
    }
}

/// A perturbation of a reference layout: each object turns about its vertical axis by an angle of
/// magnitude in `rotation_rad` (random sign) and shifts by a distance in `shift_m` (random direction).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LayoutPerturbation {
    /// Range of the rotation's magnitude, radians.
    pub rotation_rad: (f32, f32),
    /// Range of the shift, metres.
    pub shift_m: (f32, f32),
}

impl LayoutPerturbation {
    /// Layout-Easy: rotated −30°..30°, shifted 3–5 cm.
    pub const LAYOUT_EASY: Self = Self {
        rotation_rad: (0.0, 30.0 * std::f32::consts::PI / 180.0),
        shift_m: (0.03, 0.05),
    };
    /// Layout-Hard: rotated 90°..150° (either way), shifted 3–5 cm.
    pub const LAYOUT_HARD: Self = Self {
        rotation_rad: (
            90.0 * std::f32::consts::PI / 180.0,
            150.0 * std::f32::consts::PI / 180.0,
        ),
        shift_m: (0.03, 0.05),
    };
    /// Every turn the evaluation levels use, 0°..150° (either way), shifted 3–5 cm: Layout-Easy's
    /// and Layout-Hard's ranges and the turns between them, for training data that covers both.
    pub const ANY_TURN: Self = Self {
        rotation_rad: (0.0, 150.0 * std::f32::consts::PI / 180.0),
        shift_m: (0.03, 0.05),
    };
}

/// Whether the objects of `spec` collide (closer than [`LAYOUT_CLEARANCE_M`]) in `layout`.
pub fn layout_collides(spec: &TaskSpec, layout: &[ObjectState]) -> Result<bool, SimError> {
    for a in 0..spec.objects.len() {
        for b in a + 1..spec.objects.len() {
            for (pa, part_a) in spec.objects[a].parts.iter().enumerate() {
                let pose_a = layout[a].world_from_object
                    * spec.objects[a].object_from_part(pa, layout[a].joint_q);
                for (pb, part_b) in spec.objects[b].parts.iter().enumerate() {
                    let pose_b = layout[b].world_from_object
                        * spec.objects[b].object_from_part(pb, layout[b].joint_q);
                    let d = distance(&pose_a, &part_a.hull, &pose_b, &part_b.hull)
                        .map_err(|e| SimError::Unsupported(format!("hull distance: {e:?}")))?;
                    if d.distance < LAYOUT_CLEARANCE_M {
                        return Ok(true);
                    }
                }
            }
        }
    }
    Ok(false)
}

/// The base yaw of an object: articulated and fixed objects face the robot (their +x towards the
/// robot at the origin) within ±60°; free objects take any yaw.
fn sample_yaw(spec: &TaskSpec, index: usize, rng: &mut SimRng) -> f32 {
    if spec.objects[index].fixed_base {
        std::f32::consts::PI + rng.range(-1.0, 1.0) * std::f32::consts::FRAC_PI_3
    } else {
        rng.range(-std::f32::consts::PI, std::f32::consts::PI)
    }
}

/// A fresh collision-free layout of `spec`'s objects in `workspace`.
pub fn sample_layout(
    spec: &TaskSpec,
    workspace: &Workspace,
    rng: &mut SimRng,
) -> Result<Vec<ObjectState>, SimError> {
    for _ in 0..MAX_ATTEMPTS {
        let layout: Vec<ObjectState> = (0..spec.objects.len())
            .map(|i| ObjectState {
                world_from_object: Pose3::from_parts(
                    Vec3::new(
                        rng.range(workspace.x_min, workspace.x_max),
                        rng.range(workspace.y_min, workspace.y_max),
                        0.0,
                    ),
                    Quat::from_rotation_z(sample_yaw(spec, i, rng)),
                ),
                joint_q: spec.initial_joint_q[i],
            })
            .collect();
        if !layout_collides(spec, &layout)? {
            return Ok(layout);
        }
    }
    Err(SimError::NoFreeLayout {
        attempts: MAX_ATTEMPTS,
        what: format!("{} with {} objects", spec.family, spec.objects.len()),
    })
}

/// `reference` with every object turned and shifted by `perturbation`; collision-free.
pub fn perturb_layout(
    spec: &TaskSpec,
    reference: &[ObjectState],
    perturbation: &LayoutPerturbation,
    rng: &mut SimRng,
) -> Result<Vec<ObjectState>, SimError> {
    for _ in 0..MAX_ATTEMPTS {
        let layout: Vec<ObjectState> = reference
            .iter()
            .map(|s| {
                let angle = rng.sign()
                    * rng.range(perturbation.rotation_rad.0, perturbation.rotation_rad.1);
                let heading = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
                let shift = rng.range(perturbation.shift_m.0, perturbation.shift_m.1);
                let p = s.world_from_object;
                ObjectState {
                    world_from_object: Pose3::from_parts(
                        p.translation + Vec3::new(heading.cos(), heading.sin(), 0.0) * shift,
                        Quat::from_rotation_z(angle) * p.rotation,
                    ),
                    joint_q: s.joint_q,
                }
            })
            .collect();
        if !layout_collides(spec, &layout)? {
            return Ok(layout);
        }
    }
    Err(SimError::NoFreeLayout {
        attempts: MAX_ATTEMPTS,
        what: format!("perturbation {perturbation:?} of a {} layout", spec.family),
    })
}
