//! The kinematic world: objects on a table and a parallel gripper that follows commanded poses. A
//! grasped object follows the gripper rigidly; a grasped articulated link follows the gripper along
//! its joint; a closed, empty gripper pushes free objects out of its way and presses buttons; a
//! released object drops onto what is below it.

use std::sync::Arc;

use glamx::{Pose3, Vec3};
use matching_geometry::pose::twist_angle_about;
use parry3d::query::{PointQuery, ShapeCastOptions, cast_shapes};

use crate::{
    SimError,
    object::{FrameName, JointKind, Link, ObjectInstance},
};

/// A closing gripper grasps the part nearest to its tool centre point if it is this close, metres.
pub const GRASP_RADIUS_M: f32 = 0.03;
/// Radius of the closed fingertips when pushing, metres.
pub const FINGER_RADIUS_M: f32 = 0.01;

/// The pose and joint value of one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectState {
    /// `world_from_object`.
    pub world_from_object: Pose3,
    /// The joint value (0 for objects without a joint).
    pub joint_q: f32,
}

/// What the gripper holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Grasp {
    /// A free object, rigidly attached.
    Object {
        /// Index of the object.
        object: usize,
        /// `gripper_from_object` at the grasp.
        gripper_from_object: Pose3,
    },
    /// The moving link of an articulated object, following the gripper along the joint.
    Link {
        /// Index of the object.
        object: usize,
        /// The joint value at the grasp.
        q_at_grasp: f32,
        /// `object_from_gripper` at the grasp.
        object_from_gripper_at_grasp: Pose3,
    },
}

impl Grasp {
    /// The index of the grasped object.
    pub fn object(&self) -> usize {
        match self {
            Grasp::Object { object, .. } | Grasp::Link { object, .. } => *object,
        }
    }
}

/// The gripper's state: the robot state of the kinematic world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperState {
    /// `world_from_gripper` (tool centre point, approach axis z).
    pub world_from_gripper: Pose3,
    /// Whether the gripper is closed.
    pub closed: bool,
    /// What it holds.
    pub grasp: Option<Grasp>,
}

/// One command to the gripper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperCommand {
    /// Target `world_from_gripper`.
    pub world_from_gripper: Pose3,
    /// Whether the gripper should be closed.
    pub close: bool,
}

/// The kinematic world of one task set in one layout.
#[derive(Debug, Clone)]
pub struct World {
    /// The objects, in role order.
    pub objects: Vec<Arc<ObjectInstance>>,
    /// Their current states.
    pub state: Vec<ObjectState>,
    /// Their states when the world was made (success predicates compare against these).
    pub initial: Vec<ObjectState>,
    /// The gripper.
    pub gripper: GripperState,
    /// Number of steps taken.
    pub steps: u64,
}

/// The gripper's home pose: above the table near the robot, pointing down, open.
pub fn home_pose() -> Pose3 {
    matching_geometry::pose::top_down_gripper(Vec3::new(0.35, 0.0, 0.35), 0.0)
}

impl World {
    /// A world with `objects` at `state`, the gripper open at its home pose.
    pub fn new(
        objects: Vec<Arc<ObjectInstance>>,
        state: Vec<ObjectState>,
    ) -> Result<Self, SimError> {
        if objects.len() != state.len() {
            return Err(SimError::InvalidArgument {
                name: "state",
                value: state.len().to_string(),
                reason: format!("one state per object ({} objects)", objects.len()),
            });
        }
        Ok(Self {
            objects,
            initial: state.clone(),
            state,
            gripper: GripperState {
                world_from_gripper: home_pose(),
                closed: false,
                grasp: None,
            },
            steps: 0,
        })
    }

    /// `world_from_part` of part `part` of object `object` now.
    pub fn world_from_part(&self, object: usize, part: usize) -> Pose3 {
        let s = &self.state[object];
        s.world_from_object * self.objects[object].object_from_part(part, s.joint_q)
    }

    /// The world pose of interaction frame `name` of object `object` now.
    pub fn world_frame(&self, object: usize, name: FrameName) -> Option<Pose3> {
        let s = &self.state[object];
        self.objects[object]
            .frame(name, s.joint_q)
            .map(|f| s.world_from_object * f)
    }

    /// Moves the gripper to the command and applies its effects.
    pub fn step(&mut self, command: &GripperCommand) -> Result<(), SimError> {
        let was_closed = self.gripper.closed;
        self.gripper.world_from_gripper =
            matching_geometry::pose::normalized(command.world_from_gripper);
        self.gripper.closed = command.close;
        self.follow_grasp();
        if command.close && !was_closed {
            self.gripper.grasp = self.find_grasp();
        } else if !command.close
            && was_closed
            && let Some(Grasp::Object { object, .. }) = self.gripper.grasp.take()
        {
            self.settle(object)?;
        }
        if command.close && self.gripper.grasp.is_none() {
            self.apply_contacts();
        }
        self.steps += 1;
        Ok(())
    }

    fn follow_grasp(&mut self) {
        let world_from_gripper = self.gripper.world_from_gripper;
        match self.gripper.grasp {
            Some(Grasp::Object {
                object,
                gripper_from_object,
            }) => {
                self.state[object].world_from_object =
                    matching_geometry::pose::normalized(world_from_gripper * gripper_from_object);
            }
            Some(Grasp::Link {
                object,
                q_at_grasp,
                object_from_gripper_at_grasp,
            }) => {
                let Some(joint) = self.objects[object].joint else {
                    return;
                };
                let object_from_gripper =
                    self.state[object].world_from_object.inverse() * world_from_gripper;
                let q = match joint.kind {
                    JointKind::Revolute => {
                        let relative = object_from_gripper.rotation
                            * object_from_gripper_at_grasp.rotation.inverse();
                        q_at_grasp + twist_angle_about(relative, joint.axis)
                    }
                    JointKind::Prismatic => {
                        q_at_grasp
                            + (object_from_gripper.translation
                                - object_from_gripper_at_grasp.translation)
                                .dot(joint.axis)
                    }
                };
                self.state[object].joint_q = joint.clamp(q);
            }
            None => {}
        }
    }

    /// The part nearest to the tool centre point within [`GRASP_RADIUS_M`], as a grasp.
    fn find_grasp(&self) -> Option<Grasp> {
        let tcp = self.gripper.world_from_gripper.translation;
        let mut best: Option<(f32, usize, Link)> = None;
        for (i, object) in self.objects.iter().enumerate() {
            for (p, part) in object.parts.iter().enumerate() {
                let pose = self.world_from_part(i, p);
                let distance = part.mesh.distance_to_point(&pose, tcp, false);
                if distance < GRASP_RADIUS_M && best.is_none_or(|(d, _, _)| distance < d) {
                    best = Some((distance, i, part.link));
                }
            }
        }
        let (_, object, link) = best?;
        let world_from_object = self.state[object].world_from_object;
        match link {
            Link::Moving if self.objects[object].joint.is_some() => Some(Grasp::Link {
                object,
                q_at_grasp: self.state[object].joint_q,
                object_from_gripper_at_grasp: world_from_object.inverse()
                    * self.gripper.world_from_gripper,
            }),
            _ if self.objects[object].fixed_base => None,
            _ => Some(Grasp::Object {
                object,
                gripper_from_object: self.gripper.world_from_gripper.inverse() * world_from_object,
            }),
        }
    }

    /// A closed, empty gripper pushes free objects radially out of its way and presses pressable
    /// caps (prismatic links along −z) it is inside of.
    fn apply_contacts(&mut self) {
        let tcp = self.gripper.world_from_gripper.translation;
        for i in 0..self.objects.len() {
            let object = Arc::clone(&self.objects[i]);
            let state = self.state[i];
            let tcp_in_object = state.world_from_object.inverse() * tcp;
            if !object.fixed_base {
                let reach = object.contact_radius_m + FINGER_RADIUS_M;
                let offset = Vec3::new(-tcp_in_object.x, -tcp_in_object.y, 0.0);
                let distance = offset.length();
                if tcp_in_object.z < object.height_m
                    && tcp_in_object.z > -0.005
                    && distance < reach
                    && distance > 1e-6
                {
                    let push_in_object = offset / distance * (reach - distance);
                    let push = state.world_from_object.rotation * push_in_object;
                    self.state[i].world_from_object.translation += Vec3::new(push.x, push.y, 0.0);
                }
            }
            if let (Some(joint), Some(cap_radius), Some(top)) = (
                object.joint,
                object.opening_radius_m,
                object.frame(FrameName::PressTop, 0.0),
            ) {
                let horizontal = Vec3::new(
                    tcp_in_object.x - top.translation.x,
                    tcp_in_object.y - top.translation.y,
                    0.0,
                )
                .length();
                if joint.kind == JointKind::Prismatic && horizontal < cap_radius + 0.005 {
                    let pressed = top.translation.z - tcp_in_object.z;
                    if pressed > state.joint_q {
                        self.state[i].joint_q = joint.clamp(pressed);
                    }
                }
            }
        }
    }

    /// Drops a released object straight down onto the table or the parts below it.
    fn settle(&mut self, object: usize) -> Result<(), SimError> {
        const MAX_DROP_M: f32 = 1.0;
        let falling = Arc::clone(&self.objects[object]);
        let mut drop = MAX_DROP_M;
        let options = ShapeCastOptions::with_max_time_of_impact(MAX_DROP_M);
        for (p, part) in falling.parts.iter().enumerate() {
            let pose = self.world_from_part(object, p);
            for v in part.hull.points() {
                drop = drop.min((pose * *v).z.max(0.0));
            }
            for (other, other_object) in self.objects.iter().enumerate() {
                if other == object {
                    continue;
                }
                for (q, other_part) in other_object.parts.iter().enumerate() {
                    let other_pose = self.world_from_part(other, q);
                    let hit = cast_shapes(
                        &pose,
                        -Vec3::Z,
                        &part.hull,
                        &other_pose,
                        Vec3::ZERO,
                        &other_part.mesh,
                        options,
                    )
                    .map_err(|e| {
                        SimError::Unsupported(format!(
                            "dropping {} onto {}: {e:?}",
                            falling.category, other_object.category
                        ))
                    })?;
                    if let Some(hit) = hit {
                        drop = drop.min(hit.time_of_impact.max(0.0));
                    }
                }
            }
        }
        self.state[object].world_from_object.translation.z -= drop;
        Ok(())
    }
}
