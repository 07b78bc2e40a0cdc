//! The records of a MatchingEngine MCAP file (one file per task set). Their layout is documented in
//! the crate README; `FORMAT_VERSION` changes whenever it does.

use glamx::Vec3;
use matching_geometry::pose::PoseArray;

use crate::{
    categories::Category,
    expert::WaypointAnchor,
    render::{DepthNoise, RenderedView},
    split::Split,
    task::{TaskFamily, TaskParams},
};

/// Version of the file layout.
pub const FORMAT_VERSION: u32 = 1;
/// Topic of the one task-set record (JSON).
pub const SET_TOPIC: &str = "/matching/set";
/// Topic of the trajectory records, one per realisation (JSON).
pub const TRAJECTORY_TOPIC: &str = "/matching/trajectory";
/// Topic of the rendered frames (binary, [`FRAME_ENCODING`]).
pub const FRAME_TOPIC: &str = "/matching/frame";
/// Schema name of the task-set record.
pub const SET_SCHEMA: &str = "matchingd.sim.TaskSetV1";
/// Schema name of a trajectory record.
pub const TRAJECTORY_SCHEMA: &str = "matchingd.sim.TrajectoryV1";
/// Schema name of a frame record.
pub const FRAME_SCHEMA: &str = "matchingd.sim.FrameV1";
/// Message encoding of frame records.
pub const FRAME_ENCODING: &str = "x-matchingd-frame-v1";
/// First four bytes of a frame record.
pub const FRAME_MAGIC: [u8; 4] = *b"MSF1";
/// Simulated time per trajectory step, nanoseconds (30 Hz).
pub const STEP_NANOS: u64 = 33_333_333;
/// Realisation `r` starts at `r * REALISATION_NANOS` on the file's clock.
pub const REALISATION_NANOS: u64 = 100_000_000_000;

/// One anchor's semantic identity and its point on this instance.
#[derive(
    Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
pub struct AnchorRecord {
    /// Part index.
    pub part: u16,
    /// Surface parameter u.
    pub u: f32,
    /// Surface parameter v.
    pub v: f32,
    /// The point in the part frame, metres.
    pub p_in_part: [f32; 3],
}

/// An object's joint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct JointRecord {
    /// `revolute` or `prismatic`.
    pub kind: String,
    /// A point on the axis, object frame.
    pub origin: [f32; 3],
    /// The unit axis, object frame.
    pub axis: [f32; 3],
    /// Lower limit.
    pub lower: f32,
    /// Upper limit.
    pub upper: f32,
}

/// One object of the set.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct ObjectRecord {
    /// Category.
    pub category: Category,
    /// Category id (the `Category` discriminant).
    pub category_id: u8,
    /// Instance id.
    pub instance_id: u32,
    /// Part names, in part-index order.
    pub parts: Vec<String>,
    /// The joint, if any.
    pub joint: Option<JointRecord>,
    /// The joint value every realisation starts at.
    pub initial_joint_q: f32,
    /// The W anchors.
    pub anchors: Vec<AnchorRecord>,
}

/// One camera.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct CameraRecord {
    /// Name.
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `[fx, fy, cx, cy]`, pixels.
    pub k: [f32; 4],
    /// `world_from_camera` (OpenCV axes), `[x, y, z, qx, qy, qz, qw]`.
    pub world_from_camera: PoseArray,
}

/// The task-set record: what the set is and how it was made.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct TaskSetRecord {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Index of the set in its dataset.
    pub set_index: u64,
    /// The dataset seed.
    pub dataset_seed: u64,
    /// The split the set belongs to.
    pub split: Split,
    /// The task family.
    pub family: TaskFamily,
    /// The set's parameters.
    pub params: TaskParams,
    /// The objects, in role order.
    pub objects: Vec<ObjectRecord>,
    /// The cameras.
    pub cameras: Vec<CameraRecord>,
    /// Visibility radius r_vis, metres.
    pub r_vis_m: f32,
    /// Depth noise of the renders.
    pub depth_noise: DepthNoise,
    /// Number of realisations (trajectories).
    pub realisations: u32,
    /// Rendered frames per trajectory.
    pub frames_per_trajectory: u32,
    /// Frames rendered besides the keyframes per trajectory (0 in files from before they were).
    #[serde(default)]
    pub current_frames_per_trajectory: u32,
}

/// One expert waypoint of a realisation.
#[derive(
    Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
pub struct WaypointRecord {
    /// The frame the pose is in.
    pub anchor: WaypointAnchor,
    /// `anchor_from_gripper`.
    pub anchor_from_gripper: PoseArray,
    /// `world_from_gripper` in this realisation.
    pub world_from_gripper: PoseArray,
    /// Gripper closed.
    pub closed: bool,
    /// The step that reaches it.
    pub step: u32,
}

/// The state of the world after one step.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct StepRecord {
    /// `world_from_gripper`.
    pub world_from_gripper: PoseArray,
    /// Gripper closed.
    pub closed: bool,
    /// Index of the grasped object.
    pub grasped: Option<u32>,
    /// Per object: `world_from_object` and the joint value, `[x, y, z, qx, qy, qz, qw, q]`.
    pub objects: Vec<[f32; 8]>,
}

/// One realisation: its layout, waypoints, every step and which steps were rendered.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct TrajectoryRecord {
    /// Realisation index.
    pub realisation: u32,
    /// The state before the first step (per object `[pose7, q]`).
    pub layout: Vec<[f32; 8]>,
    /// The expert's waypoints.
    pub waypoints: Vec<WaypointRecord>,
    /// The world after each step.
    pub steps: Vec<StepRecord>,
    /// The rendered steps (the L demo frames).
    pub keyframes: Vec<u32>,
    /// The steps rendered besides the keyframes (current states for training), sorted; empty in
    /// files from before they were.
    #[serde(default)]
    pub current_steps: Vec<u32>,
    /// The success predicate before the first step (false for a valid demo).
    pub success_at_start: bool,
    /// The success predicate after the last step (true for a valid demo).
    pub success_at_end: bool,
}

/// One camera's image in a frame record.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewRecord {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The organized image.
    pub view: RenderedView,
}

/// One object's ground truth in a frame record.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorFrameRecord {
    /// Anchor positions, world.
    pub anchor_in_world: Vec<[f32; 3]>,
    /// Nearest observed points, world.
    pub observed_in_world: Vec<[f32; 3]>,
    /// `camera << 24 | pixel` of each observed point.
    pub observed_pixel: Vec<u32>,
    /// Visibility flags.
    pub visible: Vec<bool>,
}

/// A rendered frame with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// Realisation index.
    pub realisation: u32,
    /// Step index in the trajectory.
    pub step: u32,
    /// Monotonic stamp, nanoseconds.
    pub stamp_nanos: u64,
    /// `world_from_gripper`.
    pub world_from_gripper: PoseArray,
    /// Gripper closed.
    pub closed: bool,
    /// Per object `[pose7, q]`.
    pub objects: Vec<[f32; 8]>,
    /// Per camera.
    pub views: Vec<ViewRecord>,
    /// Per object.
    pub anchors: Vec<AnchorFrameRecord>,
}

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32s(&mut self, v: impl IntoIterator<Item = f32>) {
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "frame record truncated: wanted {n} bytes at offset {} of {}",
                    self.at,
                    self.data.len()
                )
            })?;
        let s = &self.data[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.bytes(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.bytes(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, String> {
        let b = self.bytes(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, String> {
        let b = self.bytes(n.checked_mul(4).ok_or("length overflow")?)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    fn count(&mut self, limit: usize, what: &str) -> Result<usize, String> {
        let n = self.u32()? as usize;
        if n > limit {
            return Err(format!("{what} count {n} exceeds {limit}"));
        }
        Ok(n)
    }
}

fn triples(v: Vec<f32>) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn array<const N: usize>(v: Vec<f32>) -> [f32; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v[..N]);
    a
}

impl FrameRecord {
    /// Encodes the record (layout in the crate README).
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer(Vec::new());
        w.0.extend_from_slice(&FRAME_MAGIC);
        w.u32(self.realisation);
        w.u32(self.step);
        w.u64(self.stamp_nanos);
        w.f32s(self.world_from_gripper);
        w.u8(u8::from(self.closed));
        w.u32(self.objects.len() as u32);
        for o in &self.objects {
            w.f32s(*o);
        }
        w.u32(self.views.len() as u32);
        for v in &self.views {
            w.u32(v.width);
            w.u32(v.height);
            w.f32s(v.view.depth_m.iter().copied());
            w.0.extend(v.view.rgb.iter().flatten());
            w.0.extend_from_slice(&v.view.object_id);
            w.0.extend_from_slice(&v.view.part_id);
        }
        w.u32(self.anchors.len() as u32);
        for a in &self.anchors {
            w.u32(a.anchor_in_world.len() as u32);
            w.f32s(a.anchor_in_world.iter().flatten().copied());
            w.f32s(a.observed_in_world.iter().flatten().copied());
            for p in &a.observed_pixel {
                w.u32(*p);
            }
            w.0.extend(a.visible.iter().map(|v| u8::from(*v)));
        }
        w.0
    }

    /// Decodes a record; a wrong magic, a truncated buffer or absurd counts are errors.
    pub fn decode(data: &[u8]) -> Result<Self, String> {
        let mut r = Reader { data, at: 0 };
        if r.bytes(4)? != FRAME_MAGIC {
            return Err("not a matchingd frame record (bad magic)".into());
        }
        let realisation = r.u32()?;
        let step = r.u32()?;
        let stamp_nanos = r.u64()?;
        let world_from_gripper = array(r.f32s(7)?);
        let closed = r.u8()? != 0;
        let n_objects = r.count(255, "object")?;
        let objects = (0..n_objects)
            .map(|_| r.f32s(8).map(array))
            .collect::<Result<Vec<_>, _>>()?;
        let n_views = r.count(64, "camera")?;
        let mut views = Vec::with_capacity(n_views);
        for _ in 0..n_views {
            let width = r.u32()?;
            let height = r.u32()?;
            let n = (width as usize)
                .checked_mul(height as usize)
                .filter(|&n| n <= 1 << 24)
                .ok_or("image too large")?;
            let depth_m = r.f32s(n)?;
            let rgb = r
                .bytes(3 * n)?
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            let object_id = r.bytes(n)?.to_vec();
            let part_id = r.bytes(n)?.to_vec();
            views.push(ViewRecord {
                width,
                height,
                view: RenderedView {
                    depth_m,
                    rgb,
                    object_id,
                    part_id,
                },
            });
        }
        let n_anchor_sets = r.count(255, "anchor set")?;
        let mut anchors = Vec::with_capacity(n_anchor_sets);
        for _ in 0..n_anchor_sets {
            let n = r.count(1 << 20, "anchor")?;
            anchors.push(AnchorFrameRecord {
                anchor_in_world: triples(r.f32s(3 * n)?),
                observed_in_world: triples(r.f32s(3 * n)?),
                observed_pixel: (0..n).map(|_| r.u32()).collect::<Result<_, _>>()?,
                visible: r.bytes(n)?.iter().map(|b| *b != 0).collect(),
            });
        }
        if r.at != data.len() {
            return Err(format!(
                "{} trailing bytes after the frame record",
                data.len() - r.at
            ));
        }
        Ok(Self {
            realisation,
            step,
            stamp_nanos,
            world_from_gripper,
            closed,
            objects,
            views,
            anchors,
        })
    }
}

/// `[pose7, q]` of an object state.
pub fn object_state_array(s: &crate::world::ObjectState) -> [f32; 8] {
    let p = matching_geometry::pose::pose_to_array(&s.world_from_object);
    [p[0], p[1], p[2], p[3], p[4], p[5], p[6], s.joint_q]
}

/// The world-frame positions of a 3-float array list.
pub fn to_vec3(points: &[[f32; 3]]) -> Vec<Vec3> {
    points.iter().map(|p| Vec3::from_array(*p)).collect()
}
