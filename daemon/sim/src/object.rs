//! Object instances: parts with parametric surfaces and meshes, an optional joint, named
//! interaction frames and the W canonical surface anchors.
//!
//! The object frame has its origin at the centre of the object's footprint on the table, z up and
//! +x the object's front (where a drawer, door or handle faces).

use std::sync::Arc;

use glamx::{Pose3, Quat, Vec3};
use parry3d::shape::{ConvexPolyhedron, TriMesh};

use crate::{SimError, categories::Category, rng::SimRng, surface::Surface};

/// Number of canonical surface anchors per object (METHOD.md, W).
pub const ANCHORS_PER_OBJECT: usize = 2048;

/// Which rigid link of an object a part belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Link {
    /// The object's base (the whole object when it has no joint).
    Base,
    /// The link moved by the object's joint.
    Moving,
}

/// The kind of an object's single joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about `axis` through `origin`; `q` in radians.
    Revolute,
    /// Translation along `axis`; `q` in metres.
    Prismatic,
}

/// A joint between the base and the moving link, in the object frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Joint {
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// A point on the axis, object frame (metres).
    pub origin: Vec3,
    /// The unit axis, object frame.
    pub axis: Vec3,
    /// Lower limit of `q`.
    pub lower: f32,
    /// Upper limit of `q`.
    pub upper: f32,
}

impl Joint {
    /// `object_from_link_rest` moved by joint value `q`: the transform that takes the moving link
    /// from its rest pose (q = 0) to its pose at `q`.
    pub fn motion(&self, q: f32) -> Pose3 {
        match self.kind {
            JointKind::Revolute => {
                let r = Quat::from_axis_angle(self.axis, q);
                Pose3::from_parts(self.origin - r * self.origin, r)
            }
            JointKind::Prismatic => Pose3::from_translation(self.axis * q),
        }
    }

    /// `q` clamped to the limits.
    pub fn clamp(&self, q: f32) -> f32 {
        q.clamp(self.lower, self.upper)
    }
}

/// Names of the interaction frames a category provides (grasp and contact frames on parts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameName {
    /// The default grasp: a gripper pose (tool centre point, approach axis z) that holds the object.
    Grasp,
    /// A grasp on the handle (mug, pot, drawer, door, box lid tab, switch lever, knob).
    Handle,
    /// The centre of a handle's loop; the loop's opening faces along the frame's y axis.
    HandleLoop,
    /// Where an object placed on this one has its footprint centre (z up).
    PlaceOn,
    /// The centre of the opening (rim plane, z up) of a container or a hole.
    Opening,
    /// A point on the hook's arm, the arm along x.
    HookArm,
    /// The top of a pressable cap, z up.
    PressTop,
}

/// A named frame on one link of an object, given at the joint's rest value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InteractionFrame {
    /// Its name.
    pub name: FrameName,
    /// The link it moves with.
    pub link: Link,
    /// `object_from_frame` at rest (q = 0 for the moving link).
    pub object_from_frame: Pose3,
}

/// One rigid part: its surface, mesh, convex hull and where it sits on its link.
#[derive(Debug, Clone)]
pub struct Part {
    /// Part name, fixed per category (`body`, `handle`, `lid`, ...).
    pub name: &'static str,
    /// The link it moves with.
    pub link: Link,
    /// `object_from_part` at rest.
    pub object_from_part: Pose3,
    /// The parametric surface in the part frame.
    pub surface: Surface,
    /// Base colour, sRGB.
    pub color: [u8; 3],
    /// Share of the object's anchors placed on this part (category constant).
    pub anchor_weight: f32,
    /// The tessellated surface with its BVH, part frame.
    pub mesh: TriMesh,
    /// The convex hull of the mesh, part frame (collision checks).
    pub hull: ConvexPolyhedron,
}

/// A canonical surface anchor: a semantic point `(part, u, v)`, the same on every instance of a
/// category, and where it lies on this instance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    /// Index of the part in the category's part list.
    pub part: u16,
    /// First surface parameter.
    pub u: f32,
    /// Second surface parameter.
    pub v: f32,
    /// The point in the part frame on this instance.
    pub p_in_part: Vec3,
}

/// One procedural object instance.
#[derive(Debug, Clone)]
pub struct ObjectInstance {
    /// Its category.
    pub category: Category,
    /// Its instance id (the seed that made it, unique within the category).
    pub instance_id: u32,
    /// Its parts, in the category's fixed order.
    pub parts: Vec<Part>,
    /// The joint between base and moving link, if it has one.
    pub joint: Option<Joint>,
    /// Its interaction frames.
    pub frames: Vec<InteractionFrame>,
    /// The W canonical anchors.
    pub anchors: Vec<Anchor>,
    /// Radius in the table plane within which a pushing gripper touches it, metres.
    pub contact_radius_m: f32,
    /// Height of its top above the table at rest, metres.
    pub height_m: f32,
    /// Radius of its opening (containers, holes), metres.
    pub opening_radius_m: Option<f32>,
    /// Whether the base is fixed to the table (cabinets, doors, stands) rather than free to move.
    pub fixed_base: bool,
}

/// What a category builder specifies for one part.
pub(crate) struct PartSpec {
    pub name: &'static str,
    pub link: Link,
    pub object_from_part: Pose3,
    pub surface: Surface,
    pub color: [u8; 3],
    pub anchor_weight: f32,
}

/// Everything a category builder decides for one instance.
pub(crate) struct ObjectSpec {
    pub parts: Vec<PartSpec>,
    pub joint: Option<Joint>,
    pub frames: Vec<InteractionFrame>,
    pub contact_radius_m: f32,
    pub height_m: f32,
    pub opening_radius_m: Option<f32>,
    pub fixed_base: bool,
}

/// Halton radical inverse of `i` in `base`.
fn radical_inverse(mut i: u32, base: u32) -> f32 {
    let mut f = 1.0f32;
    let mut r = 0.0f32;
    while i > 0 {
        f /= base as f32;
        r += f * (i % base) as f32;
        i /= base;
    }
    r
}

/// The semantic anchor parameters of a category: `(part, u, v)` for each of the W anchors. They
/// depend only on the category's part weights, never on an instance.
pub fn anchor_parameters(weights: &[f32]) -> Vec<(u16, f32, f32)> {
    let total: f32 = weights.iter().sum::<f32>().max(1e-9);
    let mut counts: Vec<usize> = weights
        .iter()
        .map(|w| ((w / total) * ANCHORS_PER_OBJECT as f32).floor() as usize)
        .collect();
    let mut assigned: usize = counts.iter().sum();
    let mut k = 0;
    while assigned < ANCHORS_PER_OBJECT && !counts.is_empty() {
        let slot = k % counts.len();
        counts[slot] += 1;
        assigned += 1;
        k += 1;
    }
    let mut params = Vec::with_capacity(ANCHORS_PER_OBJECT);
    for (part, &n) in counts.iter().enumerate() {
        for i in 0..n as u32 {
            params.push((
                part as u16,
                radical_inverse(i + 1, 2),
                radical_inverse(i + 1, 3),
            ));
        }
    }
    params
}

impl ObjectInstance {
    pub(crate) fn from_spec(
        category: Category,
        instance_id: u32,
        spec: ObjectSpec,
    ) -> Result<Self, SimError> {
        let mut parts = Vec::with_capacity(spec.parts.len());
        for p in spec.parts {
            let (vertices, triangles) = p.surface.tessellate();
            let mesh_error = |reason: String| SimError::Mesh {
                category: category.name().to_string(),
                part: p.name.to_string(),
                reason,
            };
            let hull = ConvexPolyhedron::from_convex_hull(&vertices)
                .ok_or_else(|| mesh_error("convex hull failed".into()))?;
            let mesh =
                TriMesh::new(vertices, triangles).map_err(|e| mesh_error(format!("{e:?}")))?;
            parts.push(Part {
                name: p.name,
                link: p.link,
                object_from_part: p.object_from_part,
                surface: p.surface,
                color: p.color,
                anchor_weight: p.anchor_weight,
                mesh,
                hull,
            });
        }
        let weights: Vec<f32> = parts.iter().map(|p| p.anchor_weight).collect();
        let anchors = anchor_parameters(&weights)
            .into_iter()
            .map(|(part, u, v)| Anchor {
                part,
                u,
                v,
                p_in_part: parts[part as usize].surface.point(u, v),
            })
            .collect();
        Ok(Self {
            category,
            instance_id,
            parts,
            joint: spec.joint,
            frames: spec.frames,
            anchors,
            contact_radius_m: spec.contact_radius_m,
            height_m: spec.height_m,
            opening_radius_m: spec.opening_radius_m,
            fixed_base: spec.fixed_base,
        })
    }

    /// Builds instance `instance_id` of `category` (deterministic).
    pub fn build(category: Category, instance_id: u32) -> Result<Arc<Self>, SimError> {
        let mut rng = SimRng::new(crate::rng::derive_seed(
            u64::from(instance_id),
            category as u64,
        ));
        let spec = crate::categories::build_spec(category, &mut rng);
        Ok(Arc::new(Self::from_spec(category, instance_id, spec)?))
    }

    /// `object_from_link` for `link` at joint value `q`.
    pub fn object_from_link(&self, link: Link, q: f32) -> Pose3 {
        match (link, &self.joint) {
            (Link::Moving, Some(j)) => j.motion(q),
            _ => Pose3::IDENTITY,
        }
    }

    /// `object_from_part` of part `index` at joint value `q`.
    pub fn object_from_part(&self, index: usize, q: f32) -> Pose3 {
        let part = &self.parts[index];
        self.object_from_link(part.link, q) * part.object_from_part
    }

    /// The interaction frame `name` at joint value `q`, object frame.
    pub fn frame(&self, name: FrameName, q: f32) -> Option<Pose3> {
        self.frames
            .iter()
            .find(|f| f.name == name)
            .map(|f| self.object_from_link(f.link, q) * f.object_from_frame)
    }

    /// The link the interaction frame `name` is on.
    pub fn frame_link(&self, name: FrameName) -> Option<Link> {
        self.frames.iter().find(|f| f.name == name).map(|f| f.link)
    }

    /// The anchors' positions in the object frame at joint value `q`.
    pub fn anchors_in_object(&self, q: f32) -> Vec<Vec3> {
        let part_poses: Vec<Pose3> = (0..self.parts.len())
            .map(|i| self.object_from_part(i, q))
            .collect();
        self.anchors
            .iter()
            .map(|a| part_poses[a.part as usize] * a.p_in_part)
            .collect()
    }
}
