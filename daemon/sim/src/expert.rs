//! The scripted expert: object-centric waypoints (gripper poses in object or link frames, with
//! gripper states) for every task family, evaluated in a layout and interpolated at 1 cm / 3° into
//! a trajectory of gripper commands.

use glamx::{Pose3, Quat, Vec3};
use matching_geometry::interpolate::{Interpolation, Spacing, interpolate_path};

use crate::{
    SimError,
    object::FrameName,
    task::{TaskFamily, TaskSpec},
    world::{GripperCommand, ObjectState, home_pose},
};

/// Height of pre-grasp and retreat poses along the approach axis, metres.
const APPROACH_M: f32 = 0.1;
/// Lift height after a grasp, metres.
const LIFT_M: f32 = 0.12;
/// Height of the fingertips above the table while pushing, metres.
const PUSH_HEIGHT_M: f32 = 0.02;

/// The frame a waypoint is expressed in.
#[derive(
    Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum WaypointAnchor {
    /// The world frame.
    World,
    /// Object `0`'s frame in the layout the plan was made for.
    Object(usize),
    /// The moving link of object `0` at joint value `1`.
    Link(usize, f32),
}

/// One expert waypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// The frame its pose is in.
    pub anchor: WaypointAnchor,
    /// `anchor_from_gripper`.
    pub anchor_from_gripper: Pose3,
    /// Whether the gripper is closed at it.
    pub closed: bool,
    /// How the segment leading to it is interpolated.
    pub interpolation: Interpolation,
}

/// A planned expert trajectory in one layout.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The waypoints, in order.
    pub waypoints: Vec<Waypoint>,
    /// `world_from_gripper` of each waypoint in this layout.
    pub world_waypoints: Vec<Pose3>,
    /// The interpolated commands.
    pub commands: Vec<GripperCommand>,
    /// For each waypoint, the index of the command that reaches it.
    pub waypoint_steps: Vec<usize>,
}

struct Builder<'a> {
    spec: &'a TaskSpec,
    waypoints: Vec<Waypoint>,
}

impl Builder<'_> {
    fn frame(&self, object: usize, name: FrameName, q: f32) -> Result<Pose3, SimError> {
        self.spec.objects[object]
            .frame(name, q)
            .ok_or_else(|| SimError::InvalidTask {
                family: self.spec.family.to_string(),
                reason: format!(
                    "{} has no {name:?} frame",
                    self.spec.objects[object].category
                ),
            })
    }

    fn last_anchor(&self) -> WaypointAnchor {
        self.waypoints
            .last()
            .map(|w| w.anchor)
            .unwrap_or(WaypointAnchor::World)
    }

    /// Adds a waypoint; the segment into it is linear within one object's frames and the set's
    /// free-space interpolation between objects.
    fn go(&mut self, anchor: WaypointAnchor, pose: Pose3, closed: bool) {
        let same_object = match (self.last_anchor(), anchor) {
            (
                WaypointAnchor::Object(a) | WaypointAnchor::Link(a, _),
                WaypointAnchor::Object(b) | WaypointAnchor::Link(b, _),
            ) => a == b,
            _ => false,
        };
        let interpolation = if same_object {
            Interpolation::Linear
        } else {
            self.spec.params.free_space
        };
        self.waypoints.push(Waypoint {
            anchor,
            anchor_from_gripper: pose,
            closed,
            interpolation,
        });
    }

    /// Holds the pose of the last waypoint and switches the gripper.
    fn set_gripper(&mut self, closed: bool) {
        if let Some(last) = self.waypoints.last().copied() {
            self.waypoints.push(Waypoint {
                closed,
                interpolation: Interpolation::Linear,
                ..last
            });
        }
    }

    fn grasp(&mut self, anchor: WaypointAnchor, grasp: Pose3) {
        let open = false;
        self.go(anchor, grasp * back(APPROACH_M), open);
        self.go(anchor, grasp, open);
        self.set_gripper(true);
    }

    fn lift(&mut self, object: usize, grasp: Pose3, height: f32) {
        self.go(WaypointAnchor::Object(object), up(height) * grasp, true);
    }

    /// Carries a held object to `target_from_object` in `target`'s frame and lets go.
    fn place(&mut self, target: usize, target_from_object: Pose3, object_from_gripper: Pose3) {
        let at = target_from_object * object_from_gripper;
        let anchor = WaypointAnchor::Object(target);
        self.go(anchor, up(APPROACH_M) * at, true);
        self.go(anchor, at, true);
        self.set_gripper(false);
        self.go(anchor, at * back(APPROACH_M), false);
    }

    fn pick_place(&mut self, object: usize, target: usize) -> Result<(), SimError> {
        let grasp = self.frame(object, FrameName::Grasp, 0.0)?;
        self.grasp(WaypointAnchor::Object(object), grasp);
        self.lift(object, grasp, LIFT_M);
        let support = self.frame(target, FrameName::PlaceOn, 0.0)?;
        let placed = support
            * up(0.005)
            * Pose3::from_rotation(Quat::from_rotation_z(self.spec.params.place_yaw_rad));
        self.place(target, placed, grasp);
        Ok(())
    }

    /// Moves an articulated link from `q0` to `q1` holding `handle`, in `segments` waypoints.
    fn articulate(&mut self, object: usize, handle: Pose3, q0: f32, q1: f32, segments: usize) {
        self.grasp(WaypointAnchor::Link(object, q0), handle);
        for k in 1..=segments {
            let q = q0 + (q1 - q0) * k as f32 / segments as f32;
            self.go(WaypointAnchor::Link(object, q), handle, true);
            if let Some(w) = self.waypoints.last_mut() {
                w.interpolation = Interpolation::Cubic;
            }
        }
        self.set_gripper(false);
        self.go(
            WaypointAnchor::Link(object, q1),
            handle * back(APPROACH_M),
            false,
        );
    }

    fn build(&mut self) -> Result<(), SimError> {
        let spec = self.spec;
        let travel = spec.params.travel_m;
        let joint = |i: usize| spec.objects[i].joint;
        match spec.family {
            TaskFamily::GraspLift => {
                let grasp = self.frame(0, FrameName::Grasp, 0.0)?;
                self.grasp(WaypointAnchor::Object(0), grasp);
                self.lift(0, grasp, LIFT_M);
            }
            TaskFamily::PickPlace | TaskFamily::Stack => self.pick_place(0, 1)?,
            TaskFamily::Sort => {
                self.pick_place(0, 1)?;
                self.pick_place(2, 3)?;
            }
            TaskFamily::Cover => {
                let grasp = self.frame(0, FrameName::Grasp, 0.0)?;
                self.grasp(WaypointAnchor::Object(0), grasp);
                self.lift(0, grasp, LIFT_M);
                let opening = self.frame(1, FrameName::Opening, 0.0)?;
                self.place(1, opening * up(0.01), grasp);
            }
            TaskFamily::Insert => {
                let grasp = self.frame(0, FrameName::Grasp, 0.0)?;
                self.grasp(WaypointAnchor::Object(0), grasp);
                self.lift(0, grasp, LIFT_M);
                let opening = self.frame(1, FrameName::Opening, 0.0)?;
                let depth = opening.translation.z - 0.01;
                let inserted = opening * up(-(depth - 0.003));
                let anchor = WaypointAnchor::Object(1);
                self.go(anchor, up(0.04 + depth) * inserted * grasp, true);
                self.go(anchor, inserted * grasp, true);
                self.set_gripper(false);
                self.go(anchor, inserted * grasp * back(APPROACH_M), false);
            }
            TaskFamily::Hang => {
                let grasp = self.frame(0, FrameName::Grasp, 0.0)?;
                let handle_loop = self.frame(0, FrameName::HandleLoop, 0.0)?;
                let arm = self.frame(1, FrameName::HookArm, 0.0)?;
                self.grasp(WaypointAnchor::Object(0), grasp);
                let hook_height = arm.translation.z - handle_loop.translation.z;
                self.lift(0, grasp, hook_height + 0.06);
                // The loop's opening (mug y) along the arm (hook x).
                let turn =
                    Pose3::from_rotation(Quat::from_rotation_z(-std::f32::consts::FRAC_PI_2));
                let hung = |along: f32, lift: f32| {
                    Pose3::from_translation(arm.translation + Vec3::new(along, 0.0, lift))
                        * turn
                        * Pose3::from_translation(-handle_loop.translation)
                };
                let anchor = WaypointAnchor::Object(1);
                self.go(anchor, hung(0.1, 0.03) * grasp, true);
                self.go(anchor, hung(0.0, 0.005) * grasp, true);
                self.set_gripper(false);
                self.go(anchor, hung(0.0, 0.005) * grasp * back(APPROACH_M), false);
            }
            TaskFamily::Push => {
                let r = spec.objects[0].contact_radius_m + crate::world::FINGER_RADIUS_M;
                let pusher = |x: f32, z: f32| {
                    Pose3::from_parts(
                        Vec3::new(x, 0.0, z),
                        matching_geometry::pose::top_down_rotation(std::f32::consts::FRAC_PI_2),
                    )
                };
                let anchor = WaypointAnchor::Object(0);
                self.go(anchor, pusher(-r - 0.03, PUSH_HEIGHT_M + APPROACH_M), false);
                self.set_gripper(true);
                self.go(anchor, pusher(-r - 0.03, PUSH_HEIGHT_M), true);
                self.go(anchor, pusher(travel - r, PUSH_HEIGHT_M), true);
                self.go(anchor, pusher(travel - r, PUSH_HEIGHT_M + APPROACH_M), true);
            }
            TaskFamily::Pull => {
                let handle = self.frame(0, FrameName::Handle, 0.0)?;
                let direction =
                    Vec3::new(handle.translation.x, handle.translation.y, 0.0).normalize_or_zero();
                self.grasp(WaypointAnchor::Object(0), handle);
                let pulled = Pose3::from_translation(direction * travel) * handle;
                self.go(WaypointAnchor::Object(0), pulled, true);
                self.set_gripper(false);
                self.go(WaypointAnchor::Object(0), up(APPROACH_M) * pulled, false);
            }
            TaskFamily::OpenHinge | TaskFamily::OpenSlider | TaskFamily::RotateKnob => {
                let j = joint(0).ok_or_else(|| self.no_joint())?;
                let handle = self.frame(0, FrameName::Handle, 0.0)?;
                let q0 = spec.initial_joint_q[0];
                let q1 = if spec.family == TaskFamily::RotateKnob {
                    (crate::task::thresholds::KNOB_TURN_RAD * 1.6).min(j.upper)
                } else {
                    j.lower + 0.9 * (j.upper - j.lower)
                };
                let segments = if j.kind == crate::object::JointKind::Revolute {
                    6
                } else {
                    2
                };
                self.articulate(0, handle, q0, q1, segments);
            }
            TaskFamily::CloseHinge | TaskFamily::CloseSlider => {
                let j = joint(0).ok_or_else(|| self.no_joint())?;
                let handle = self.frame(0, FrameName::Handle, 0.0)?;
                let segments = if j.kind == crate::object::JointKind::Revolute {
                    6
                } else {
                    2
                };
                self.articulate(
                    0,
                    handle,
                    spec.initial_joint_q[0],
                    j.lower + 0.02 * (j.upper - j.lower),
                    segments,
                );
            }
            TaskFamily::Press => {
                let j = joint(0).ok_or_else(|| self.no_joint())?;
                let top = self.frame(0, FrameName::PressTop, 0.0)?;
                let presser = |z: f32| {
                    Pose3::from_parts(
                        top.translation + Vec3::new(0.0, 0.0, z),
                        matching_geometry::pose::top_down_rotation(0.0),
                    )
                };
                let anchor = WaypointAnchor::Object(0);
                self.go(anchor, presser(APPROACH_M), false);
                self.set_gripper(true);
                self.go(anchor, presser(-0.9 * j.upper), true);
                self.go(anchor, presser(APPROACH_M), true);
            }
        }
        Ok(())
    }

    fn no_joint(&self) -> SimError {
        SimError::InvalidTask {
            family: self.spec.family.to_string(),
            reason: format!("{} has no joint", self.spec.objects[0].category),
        }
    }
}

fn up(z: f32) -> Pose3 {
    Pose3::from_translation(Vec3::new(0.0, 0.0, z))
}

/// A pose `distance` back along the gripper's approach axis.
fn back(distance: f32) -> Pose3 {
    Pose3::from_translation(Vec3::new(0.0, 0.0, -distance))
}

/// The object-centric waypoints of `spec`'s task (independent of the layout).
pub fn waypoints(spec: &TaskSpec) -> Result<Vec<Waypoint>, SimError> {
    let mut builder = Builder {
        spec,
        waypoints: Vec::new(),
    };
    builder.build()?;
    Ok(builder.waypoints)
}

/// `world_from_gripper` of a waypoint in a layout.
pub fn waypoint_in_world(spec: &TaskSpec, layout: &[ObjectState], waypoint: &Waypoint) -> Pose3 {
    match waypoint.anchor {
        WaypointAnchor::World => waypoint.anchor_from_gripper,
        WaypointAnchor::Object(i) => layout[i].world_from_object * waypoint.anchor_from_gripper,
        WaypointAnchor::Link(i, q) => {
            layout[i].world_from_object
                * spec.objects[i].object_from_link(crate::object::Link::Moving, q)
                * waypoint.anchor_from_gripper
        }
    }
}

/// Plans the expert's trajectory for `spec` in `layout` (the objects' states at the start), from
/// the gripper's home pose, at `spacing`.
pub fn plan(spec: &TaskSpec, layout: &[ObjectState], spacing: Spacing) -> Result<Plan, SimError> {
    let waypoints = waypoints(spec)?;
    let world_waypoints: Vec<Pose3> = waypoints
        .iter()
        .map(|w| waypoint_in_world(spec, layout, w))
        .collect();
    let mut poses = vec![home_pose()];
    poses.extend_from_slice(&world_waypoints);
    let modes: Vec<Interpolation> = waypoints.iter().map(|w| w.interpolation).collect();
    let path = interpolate_path(&poses, &modes, spacing)?;
    let mut commands = Vec::with_capacity(path.len());
    let mut waypoint_steps = vec![0; waypoints.len()];
    for (step, (pose, index)) in path.iter().enumerate() {
        // `index` points into `poses` (0 = home, k = waypoint k − 1): intermediate poses of a
        // segment carry the index of its start, so the gripper keeps its state until it arrives.
        let close = index.checked_sub(1).is_some_and(|w| waypoints[w].closed);
        if let Some(w) = index.checked_sub(1)
            && waypoint_steps[w] == 0
        {
            waypoint_steps[w] = step;
        }
        commands.push(GripperCommand {
            world_from_gripper: *pose,
            close,
        });
    }
    Ok(Plan {
        waypoints,
        world_waypoints,
        commands,
        waypoint_steps,
    })
}
