//! Object-centric task specifications: the task family, the objects that fill its roles, its
//! parameters, and a success predicate evaluated on the world state.

use std::sync::Arc;

use glamx::Vec3;
use matching_geometry::interpolate::Interpolation;

use crate::{
    SimError,
    categories::Category,
    object::{FrameName, ObjectInstance},
    rng::SimRng,
    split::Split,
    world::World,
};

/// The task families of MatchingEngine.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum TaskFamily {
    /// Grasp an object and lift it.
    GraspLift,
    /// Put an object on or into a target.
    PickPlace,
    /// Put a lid over a container's opening.
    Cover,
    /// Push an object along the table with the closed gripper.
    Push,
    /// Drag an object along the table by its handle.
    Pull,
    /// Open a hinge (box lid, door, lever switch).
    OpenHinge,
    /// Close a hinge (box lid, door).
    CloseHinge,
    /// Pull a drawer open.
    OpenSlider,
    /// Push a drawer closed.
    CloseSlider,
    /// Insert a peg into a hole.
    Insert,
    /// Turn a knob.
    RotateKnob,
    /// Press a button.
    Press,
    /// Stack a block on another.
    Stack,
    /// Hang a mug on a hook by its handle.
    Hang,
    /// Put two objects on their two targets.
    Sort,
}

impl TaskFamily {
    /// Every family.
    pub const ALL: [TaskFamily; 15] = [
        TaskFamily::GraspLift,
        TaskFamily::PickPlace,
        TaskFamily::Cover,
        TaskFamily::Push,
        TaskFamily::Pull,
        TaskFamily::OpenHinge,
        TaskFamily::CloseHinge,
        TaskFamily::OpenSlider,
        TaskFamily::CloseSlider,
        TaskFamily::Insert,
        TaskFamily::RotateKnob,
        TaskFamily::Press,
        TaskFamily::Stack,
        TaskFamily::Hang,
        TaskFamily::Sort,
    ];

    /// Sampling weight: half of the sets are grasp, pick-and-place or open/close (METHOD.md).
    fn weight(self) -> f32 {
        match self {
            TaskFamily::GraspLift | TaskFamily::PickPlace => 3.0,
            TaskFamily::OpenHinge | TaskFamily::OpenSlider => 2.0,
            TaskFamily::CloseHinge | TaskFamily::CloseSlider | TaskFamily::Cover => 1.5,
            _ => 1.0,
        }
    }

    /// The categories that may fill each role, in role order.
    pub fn roles(self) -> &'static [&'static [Category]] {
        use Category as C;
        const SMALL: &[Category] = &[C::Block, C::Bottle, C::Peg];
        const TARGETS: &[Category] = &[C::Plate, C::Bowl];
        match self {
            TaskFamily::GraspLift => &[&[C::Block, C::Bottle, C::Peg, C::Mug, C::Lid]],
            TaskFamily::PickPlace => &[SMALL, TARGETS],
            TaskFamily::Cover => &[&[C::Lid], &[C::Pot, C::Teapot]],
            TaskFamily::Push => &[&[C::Block, C::Bowl]],
            TaskFamily::Pull => &[&[C::Mug, C::Pot]],
            TaskFamily::OpenHinge => &[&[C::HingedBox, C::Door, C::Switch]],
            TaskFamily::CloseHinge => &[&[C::HingedBox, C::Door]],
            TaskFamily::OpenSlider | TaskFamily::CloseSlider => &[&[C::Drawer]],
            TaskFamily::Insert => &[&[C::Peg], &[C::HoleBlock]],
            TaskFamily::RotateKnob => &[&[C::Knob]],
            TaskFamily::Press => &[&[C::Button]],
            TaskFamily::Stack => &[&[C::Block], &[C::Block]],
            TaskFamily::Hang => &[&[C::Mug], &[C::Hook]],
            TaskFamily::Sort => &[SMALL, TARGETS, SMALL, TARGETS],
        }
    }

    /// The family's name.
    pub fn name(self) -> &'static str {
        match self {
            TaskFamily::GraspLift => "grasp-lift",
            TaskFamily::PickPlace => "pick-place",
            TaskFamily::Cover => "cover",
            TaskFamily::Push => "push",
            TaskFamily::Pull => "pull",
            TaskFamily::OpenHinge => "open-hinge",
            TaskFamily::CloseHinge => "close-hinge",
            TaskFamily::OpenSlider => "open-slider",
            TaskFamily::CloseSlider => "close-slider",
            TaskFamily::Insert => "insert",
            TaskFamily::RotateKnob => "rotate-knob",
            TaskFamily::Press => "press",
            TaskFamily::Stack => "stack",
            TaskFamily::Hang => "hang",
            TaskFamily::Sort => "sort",
        }
    }
}

impl std::fmt::Display for TaskFamily {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Thresholds of the success predicates.
pub mod thresholds {
    /// GraspLift: the object is this much above where it started, metres.
    pub const LIFT_M: f32 = 0.08;
    /// Push / Pull: the object's footprint centre is this close to the goal, metres.
    pub const GOAL_RADIUS_M: f32 = 0.03;
    /// Cover: the lid covers at least this share of the opening.
    pub const COVER_FRACTION: f32 = 0.6;
    /// Open: the joint has travelled at least this share of its range.
    pub const OPEN_FRACTION: f32 = 0.7;
    /// Close: the joint is within this share of its range from its lower limit.
    pub const CLOSED_FRACTION: f32 = 0.1;
    /// RotateKnob: the knob has turned at least this far, radians (60°).
    pub const KNOB_TURN_RAD: f32 = std::f32::consts::FRAC_PI_3;
    /// Insert: the peg's axis is this close to the hole's axis, metres.
    pub const INSERT_AXIS_M: f32 = 0.006;
    /// Insert: the peg's bottom is below the hole's rim by this share of the hole's depth.
    pub const INSERT_DEPTH_FRACTION: f32 = 0.5;
    /// Hang: the handle loop's centre is this close to the hook arm's axis, metres.
    pub const HANG_AXIS_M: f32 = 0.015;
    /// Hang: the mug's bottom is at least this far above the table, metres.
    pub const HANG_CLEARANCE_M: f32 = 0.03;
    /// Stack: the top block's centre is this close to the bottom block's in the table plane, metres.
    pub const STACK_XY_M: f32 = 0.015;
    /// Placement: the object's bottom is at most this far above the target's support, metres.
    pub const PLACE_HEIGHT_M: f32 = 0.03;
}

/// Parameters a set draws once; every realisation of the set shares them.
#[derive(
    Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
pub struct TaskParams {
    /// Push and pull distance, metres.
    pub travel_m: f32,
    /// Yaw of a placed object relative to its target, radians.
    pub place_yaw_rad: f32,
    /// How free-space segments (between objects) are interpolated.
    #[serde(with = "interpolation_name")]
    #[schemars(with = "String")]
    pub free_space: Interpolation,
}

mod interpolation_name {
    use matching_geometry::interpolate::Interpolation;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(i: &Interpolation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(match i {
            Interpolation::Linear => "linear",
            Interpolation::Cubic => "cubic",
            Interpolation::Spherical => "spherical",
        })
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Interpolation, D::Error> {
        match String::deserialize(d)?.as_str() {
            "linear" => Ok(Interpolation::Linear),
            "cubic" => Ok(Interpolation::Cubic),
            "spherical" => Ok(Interpolation::Spherical),
            other => Err(serde::de::Error::custom(format!(
                "unknown interpolation `{other}`"
            ))),
        }
    }
}

/// One task set's specification: family, the objects in role order, parameters and the joint
/// values the objects start at.
#[derive(Debug, Clone)]
pub struct TaskSpec {
    /// The family.
    pub family: TaskFamily,
    /// The objects, in the family's role order.
    pub objects: Vec<Arc<ObjectInstance>>,
    /// The set's parameters.
    pub params: TaskParams,
    /// Initial joint value of each object.
    pub initial_joint_q: Vec<f32>,
}

impl TaskSpec {
    /// A task of `family` on `objects` (role order), checking that each object fits its role.
    pub fn new(
        family: TaskFamily,
        objects: Vec<Arc<ObjectInstance>>,
        params: TaskParams,
    ) -> Result<Self, SimError> {
        let roles = family.roles();
        if roles.len() != objects.len() {
            return Err(SimError::InvalidTask {
                family: family.to_string(),
                reason: format!("needs {} objects, got {}", roles.len(), objects.len()),
            });
        }
        for (i, (role, object)) in roles.iter().zip(&objects).enumerate() {
            if !role.contains(&object.category) {
                return Err(SimError::InvalidTask {
                    family: family.to_string(),
                    reason: format!("role {i} takes {role:?}, not {}", object.category),
                });
            }
        }
        let initial_joint_q = objects
            .iter()
            .map(|o| match (family, o.joint) {
                (TaskFamily::CloseHinge | TaskFamily::CloseSlider, Some(j)) => {
                    j.lower + 0.9 * (j.upper - j.lower)
                }
                (_, Some(j)) => j.lower,
                _ => 0.0,
            })
            .collect();
        Ok(Self {
            family,
            objects,
            params,
            initial_joint_q,
        })
    }

    /// Draws a task set from `rng` whose objects all belong to `split`.
    pub fn sample(rng: &mut SimRng, split: Split) -> Result<Self, SimError> {
        let families: Vec<TaskFamily> = TaskFamily::ALL
            .into_iter()
            .filter(|f| match split {
                Split::Category => f
                    .roles()
                    .iter()
                    .any(|r| r.iter().any(|&c| crate::split::category_is_held_out(c))),
                _ => f
                    .roles()
                    .iter()
                    .all(|r| r.iter().any(|&c| split.allows_category(c))),
            })
            .collect();
        let total: f32 = families.iter().map(|f| f.weight()).sum();
        let mut pick = rng.unit() * total;
        let mut family = families[0];
        for f in &families {
            pick -= f.weight();
            if pick < 0.0 {
                family = *f;
                break;
            }
        }
        let mut objects = Vec::new();
        let mut held_out_placed = false;
        for role in family.roles() {
            let mut allowed: Vec<Category> = role
                .iter()
                .copied()
                .filter(|&c| split.allows_category(c))
                .collect();
            if split == Split::Category && !held_out_placed {
                let held: Vec<Category> = allowed
                    .iter()
                    .copied()
                    .filter(|&c| crate::split::category_is_held_out(c))
                    .collect();
                if !held.is_empty() {
                    allowed = held;
                    held_out_placed = true;
                }
            }
            let category = *rng.pick(&allowed).ok_or_else(|| SimError::InvalidTask {
                family: family.to_string(),
                reason: format!("no category of {role:?} is in split {split:?}"),
            })?;
            let instance = split.sample_instance(category, rng);
            objects.push(ObjectInstance::build(category, instance)?);
        }
        let params = TaskParams {
            travel_m: rng.range(0.1, 0.14),
            place_yaw_rad: rng.range(-std::f32::consts::PI, std::f32::consts::PI),
            free_space: *rng
                .pick(&[
                    Interpolation::Linear,
                    Interpolation::Cubic,
                    Interpolation::Spherical,
                ])
                .unwrap_or(&Interpolation::Linear),
        };
        let spec = Self::new(family, objects, params)?;
        let members: Vec<(Category, u32)> = spec
            .objects
            .iter()
            .map(|o| (o.category, o.instance_id))
            .collect();
        if !split.admits(&members) {
            return Err(SimError::InvalidTask {
                family: family.to_string(),
                reason: format!("objects {members:?} are not all in split {split:?}"),
            });
        }
        Ok(spec)
    }

    /// Whether the task is achieved in `world` (whose objects are this spec's, in role order).
    pub fn success(&self, world: &World) -> bool {
        use thresholds::*;
        let pos = |i: usize| world.state[i].world_from_object.translation;
        let released = |i: usize| world.gripper.grasp.is_none_or(|g| g.object() != i);
        let joint_fraction = |i: usize| {
            self.objects[i]
                .joint
                .map(|j| (world.state[i].joint_q - j.lower) / (j.upper - j.lower).max(1e-6))
                .unwrap_or(0.0)
        };
        let goal_along = |i: usize, frame: Option<Vec3>| {
            let start = world.initial[i].world_from_object;
            let dir_in_object = frame
                .map(|h| Vec3::new(h.x, h.y, 0.0).normalize_or_zero())
                .unwrap_or(Vec3::X);
            start.translation + start.rotation * dir_in_object * self.params.travel_m
        };
        let xy_distance = |a: Vec3, b: Vec3| Vec3::new(a.x - b.x, a.y - b.y, 0.0).length();
        let placed_on = |i: usize, target: usize| {
            let t = &self.objects[target];
            let Some(support) = world.world_frame(target, FrameName::PlaceOn) else {
                return false;
            };
            let radius = match t.category {
                Category::Block => STACK_XY_M,
                _ => 0.8 * t.opening_radius_m.unwrap_or(t.contact_radius_m),
            };
            let p = pos(i);
            released(i)
                && xy_distance(p, support.translation) < radius
                && p.z > support.translation.z - 0.01
                && p.z < support.translation.z + PLACE_HEIGHT_M
        };
        match self.family {
            TaskFamily::GraspLift => {
                pos(0).z - world.initial[0].world_from_object.translation.z >= LIFT_M
            }
            TaskFamily::PickPlace | TaskFamily::Stack => placed_on(0, 1),
            TaskFamily::Sort => placed_on(0, 1) && placed_on(2, 3),
            TaskFamily::Cover => {
                let (Some(opening), Some(radius)) = (
                    world.world_frame(1, FrameName::Opening),
                    self.objects[1].opening_radius_m,
                ) else {
                    return false;
                };
                let lid = pos(0);
                let coverage = disc_overlap_fraction(
                    self.objects[0].contact_radius_m,
                    radius,
                    xy_distance(lid, opening.translation),
                );
                released(0)
                    && coverage >= COVER_FRACTION
                    && (lid.z - opening.translation.z).abs() < 0.02
            }
            TaskFamily::Push => xy_distance(pos(0), goal_along(0, None)) < GOAL_RADIUS_M,
            TaskFamily::Pull => {
                let handle = self.objects[0]
                    .frame(FrameName::Handle, 0.0)
                    .map(|f| f.translation);
                released(0) && xy_distance(pos(0), goal_along(0, handle)) < GOAL_RADIUS_M
            }
            TaskFamily::OpenHinge | TaskFamily::OpenSlider => joint_fraction(0) >= OPEN_FRACTION,
            TaskFamily::CloseHinge | TaskFamily::CloseSlider => {
                joint_fraction(0) <= CLOSED_FRACTION
            }
            TaskFamily::RotateKnob => world.state[0].joint_q >= KNOB_TURN_RAD,
            TaskFamily::Press => joint_fraction(0) >= OPEN_FRACTION,
            TaskFamily::Insert => {
                let Some(opening) = world.world_frame(1, FrameName::Opening) else {
                    return false;
                };
                let depth =
                    opening.translation.z - world.state[1].world_from_object.translation.z - 0.01;
                let peg = pos(0);
                released(0)
                    && xy_distance(peg, opening.translation) < INSERT_AXIS_M
                    && peg.z < opening.translation.z - INSERT_DEPTH_FRACTION * depth
            }
            TaskFamily::Hang => {
                let (Some(arm), Some(handle_loop)) = (
                    world.world_frame(1, FrameName::HookArm),
                    world.world_frame(0, FrameName::HandleLoop),
                ) else {
                    return false;
                };
                let axis = arm.rotation * Vec3::X;
                let offset = handle_loop.translation - arm.translation;
                let perpendicular = (offset - axis * offset.dot(axis)).length();
                released(0) && perpendicular < HANG_AXIS_M && pos(0).z > HANG_CLEARANCE_M
            }
        }
    }
}

/// The share of a disc of radius `covered` covered by a disc of radius `cover` whose centre is `d`
/// away (the lens area over the covered disc's area).
pub fn disc_overlap_fraction(cover: f32, covered: f32, d: f32) -> f32 {
    let (r1, r2) = (cover, covered);
    if d >= r1 + r2 {
        return 0.0;
    }
    if d <= (r1 - r2).abs() {
        return if r1 >= r2 { 1.0 } else { (r1 * r1) / (r2 * r2) };
    }
    let a1 = r1
        * r1
        * ((d * d + r1 * r1 - r2 * r2) / (2.0 * d * r1))
            .clamp(-1.0, 1.0)
            .acos();
    let a2 = r2
        * r2
        * ((d * d + r2 * r2 - r1 * r1) / (2.0 * d * r2))
            .clamp(-1.0, 1.0)
            .acos();
    let a3 = 0.5
        * ((-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2))
            .max(0.0)
            .sqrt();
    (a1 + a2 - a3) / (std::f32::consts::PI * r2 * r2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disc_overlap_limits() {
        assert_eq!(disc_overlap_fraction(0.1, 0.05, 0.0), 1.0);
        assert_eq!(disc_overlap_fraction(0.1, 0.05, 0.2), 0.0);
        let half = disc_overlap_fraction(0.05, 0.05, 0.05);
        assert!(half > 0.3 && half < 0.45, "{half}");
    }
}
