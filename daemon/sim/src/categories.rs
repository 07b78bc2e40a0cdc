//! The procedural object families: 17 categories, each a parametric assembly of surfaces of
//! revolution, boxes and swept tubes (no booleans), with its joint and interaction frames.

use glamx::{Mat3, Pose3, Quat, Vec3};
use matching_geometry::pose::top_down_rotation;

use crate::{
    object::{FrameName, InteractionFrame, Joint, JointKind, Link, ObjectSpec, PartSpec},
    rng::SimRng,
    surface::Surface,
};

/// An object category. The discriminant is the category id written to datasets.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
#[repr(u8)]
pub enum Category {
    /// A rectangular block.
    Block = 0,
    /// A flat plate.
    Plate = 1,
    /// A bowl.
    Bowl = 2,
    /// A mug with a handle.
    Mug = 3,
    /// A bottle with a neck.
    Bottle = 4,
    /// A pot with two side handles (open top).
    Pot = 5,
    /// A round lid with a knob.
    Lid = 6,
    /// A teapot: body, spout and handle (open top).
    Teapot = 7,
    /// A box with a hinged lid.
    HingedBox = 8,
    /// A cabinet with a sliding drawer.
    Drawer = 9,
    /// A door on a vertical hinge with a handle.
    Door = 10,
    /// A push button.
    Button = 11,
    /// A lever switch.
    Switch = 12,
    /// A rotary knob.
    Knob = 13,
    /// A cylindrical peg.
    Peg = 14,
    /// A block with a square hole.
    HoleBlock = 15,
    /// A stand with a hook arm.
    Hook = 16,
}

impl Category {
    /// Every category, in id order.
    pub const ALL: [Category; 17] = [
        Category::Block,
        Category::Plate,
        Category::Bowl,
        Category::Mug,
        Category::Bottle,
        Category::Pot,
        Category::Lid,
        Category::Teapot,
        Category::HingedBox,
        Category::Drawer,
        Category::Door,
        Category::Button,
        Category::Switch,
        Category::Knob,
        Category::Peg,
        Category::HoleBlock,
        Category::Hook,
    ];

    /// The category's name.
    pub fn name(self) -> &'static str {
        match self {
            Category::Block => "block",
            Category::Plate => "plate",
            Category::Bowl => "bowl",
            Category::Mug => "mug",
            Category::Bottle => "bottle",
            Category::Pot => "pot",
            Category::Lid => "lid",
            Category::Teapot => "teapot",
            Category::HingedBox => "hinged-box",
            Category::Drawer => "drawer",
            Category::Door => "door",
            Category::Button => "button",
            Category::Switch => "switch",
            Category::Knob => "knob",
            Category::Peg => "peg",
            Category::HoleBlock => "hole-block",
            Category::Hook => "hook",
        }
    }

    /// The category with id `id`.
    pub fn from_id(id: u8) -> Option<Category> {
        Category::ALL.get(id as usize).copied()
    }
}

impl std::fmt::Display for Category {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn color(rng: &mut SimRng) -> [u8; 3] {
    let hue = rng.unit() * 6.0;
    let (s, v) = (rng.range(0.45, 0.9), rng.range(0.55, 0.95));
    let c = v * s;
    let x = c * (1.0 - ((hue % 2.0) - 1.0).abs());
    let (r, g, b) = match hue as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|ch| ((ch + m) * 255.0) as u8)
}

fn at(x: f32, y: f32, z: f32) -> Pose3 {
    Pose3::from_translation(Vec3::new(x, y, z))
}

fn part(
    name: &'static str,
    link: Link,
    pose: Pose3,
    surface: Surface,
    color: [u8; 3],
    weight: f32,
) -> PartSpec {
    PartSpec {
        name,
        link,
        object_from_part: pose,
        surface,
        color,
        anchor_weight: weight,
    }
}

fn cuboid(hx: f32, hy: f32, hz: f32) -> Surface {
    Surface::Cuboid {
        half_extents: Vec3::new(hx, hy, hz),
    }
}

fn revolution(profile: &[[f32; 2]]) -> Surface {
    Surface::Revolution {
        profile: profile.to_vec(),
    }
}

fn tube(path: &[[f32; 3]], radius: f32, plane_normal: Vec3) -> Surface {
    Surface::Tube {
        path: path.iter().map(|p| Vec3::from_array(*p)).collect(),
        radius,
        plane_normal,
    }
}

fn frame(name: FrameName, link: Link, object_from_frame: Pose3) -> InteractionFrame {
    InteractionFrame {
        name,
        link,
        object_from_frame,
    }
}

/// A top-down grasp at `p` with the fingers closing along `Rz(yaw) · (−y)`.
fn top_down(p: Vec3, yaw: f32) -> Pose3 {
    Pose3::from_parts(p, top_down_rotation(yaw))
}

/// A horizontal grasp approaching along −x (from the object's front), fingers closing along
/// `finger_axis` (unit, perpendicular to x).
fn from_front(p: Vec3, finger_axis: Vec3) -> Pose3 {
    let z = -Vec3::X;
    let y = finger_axis;
    let x = y.cross(z);
    Pose3::from_parts(p, Quat::from_mat3(&Mat3::from_cols(x, y, z)))
}

fn up(p: Vec3) -> Pose3 {
    Pose3::from_translation(p)
}

/// The parameters a category's builder draws for one instance.
pub(crate) fn build_spec(category: Category, rng: &mut SimRng) -> ObjectSpec {
    let c1 = color(rng);
    let c2 = color(rng);
    let base = |parts, frames, contact, height| ObjectSpec {
        parts,
        joint: None,
        frames,
        contact_radius_m: contact,
        height_m: height,
        opening_radius_m: None,
        fixed_base: false,
    };
    match category {
        Category::Block => {
            let (hx, hy, hz) = (
                rng.range(0.018, 0.03),
                rng.range(0.018, 0.03),
                rng.range(0.018, 0.035),
            );
            base(
                vec![part(
                    "body",
                    Link::Base,
                    at(0.0, 0.0, hz),
                    cuboid(hx, hy, hz),
                    c1,
                    1.0,
                )],
                vec![
                    frame(
                        FrameName::Grasp,
                        Link::Base,
                        top_down(Vec3::new(0.0, 0.0, (2.0 * hz - 0.015).max(hz)), 0.0),
                    ),
                    frame(
                        FrameName::PlaceOn,
                        Link::Base,
                        up(Vec3::new(0.0, 0.0, 2.0 * hz)),
                    ),
                ],
                hx.max(hy),
                2.0 * hz,
            )
        }
        Category::Plate => {
            let r = rng.range(0.07, 0.1);
            let mut spec = base(
                vec![part(
                    "plate",
                    Link::Base,
                    Pose3::IDENTITY,
                    revolution(&[[0.0, 0.0], [0.75 * r, 0.0], [r, 0.018]]),
                    c1,
                    1.0,
                )],
                vec![frame(
                    FrameName::PlaceOn,
                    Link::Base,
                    up(Vec3::new(0.0, 0.0, 0.002)),
                )],
                r,
                0.018,
            );
            spec.opening_radius_m = Some(0.75 * r);
            spec
        }
        Category::Bowl => {
            let (r, h) = (rng.range(0.065, 0.09), rng.range(0.045, 0.07));
            let mut spec = base(
                vec![part(
                    "bowl",
                    Link::Base,
                    Pose3::IDENTITY,
                    revolution(&[[0.0, 0.0], [0.5 * r, 0.0], [0.9 * r, 0.6 * h], [r, h]]),
                    c1,
                    1.0,
                )],
                vec![
                    frame(
                        FrameName::PlaceOn,
                        Link::Base,
                        up(Vec3::new(0.0, 0.0, 0.002)),
                    ),
                    frame(FrameName::Opening, Link::Base, up(Vec3::new(0.0, 0.0, h))),
                ],
                r,
                h,
            );
            spec.opening_radius_m = Some(r);
            spec
        }
        Category::Mug => {
            let (r, h, d) = (
                rng.range(0.03, 0.04),
                rng.range(0.075, 0.1),
                rng.range(0.025, 0.035),
            );
            let handle = tube(
                &[
                    [r - 0.003, 0.0, 0.78 * h],
                    [r + 0.6 * d, 0.0, 0.8 * h],
                    [r + d, 0.0, 0.6 * h],
                    [r + d, 0.0, 0.4 * h],
                    [r + 0.6 * d, 0.0, 0.2 * h],
                    [r - 0.003, 0.0, 0.22 * h],
                ],
                0.006,
                Vec3::Y,
            );
            base(
                vec![
                    part(
                        "body",
                        Link::Base,
                        Pose3::IDENTITY,
                        revolution(&[[0.0, 0.0], [r, 0.0], [r, h]]),
                        c1,
                        0.8,
                    ),
                    part("handle", Link::Base, Pose3::IDENTITY, handle, c2, 0.2),
                ],
                vec![
                    frame(
                        FrameName::Grasp,
                        Link::Base,
                        top_down(Vec3::new(-r, 0.0, h - 0.015), std::f32::consts::FRAC_PI_2),
                    ),
                    frame(
                        FrameName::Handle,
                        Link::Base,
                        top_down(Vec3::new(r + d, 0.0, 0.55 * h), 0.0),
                    ),
                    frame(
                        FrameName::HandleLoop,
                        Link::Base,
                        up(Vec3::new(r + 0.5 * d, 0.0, 0.5 * h)),
                    ),
                ],
                r,
                h,
            )
        }
        Category::Bottle => {
            let (r, hb, rn) = (
                rng.range(0.025, 0.035),
                rng.range(0.09, 0.13),
                rng.range(0.012, 0.016),
            );
            let top = hb + 0.055;
            base(
                vec![part(
                    "body",
                    Link::Base,
                    Pose3::IDENTITY,
                    revolution(&[
                        [0.0, 0.0],
                        [r, 0.0],
                        [r, hb],
                        [rn, hb + 0.025],
                        [rn, top],
                        [0.0, top],
                    ]),
                    c1,
                    1.0,
                )],
                vec![frame(
                    FrameName::Grasp,
                    Link::Base,
                    top_down(Vec3::new(0.0, 0.0, hb + 0.04), 0.0),
                )],
                r,
                top,
            )
        }
        Category::Pot => {
            let (r, h) = (rng.range(0.055, 0.07), rng.range(0.06, 0.09));
            let loop_at = |s: f32| {
                tube(
                    &[
                        [0.0, s * (r - 0.002), 0.85 * h],
                        [0.0, s * (r + 0.02), 0.85 * h],
                        [0.0, s * (r + 0.025), 0.75 * h],
                        [0.0, s * (r + 0.02), 0.65 * h],
                        [0.0, s * (r - 0.002), 0.65 * h],
                    ],
                    0.005,
                    Vec3::X,
                )
            };
            let mut spec = base(
                vec![
                    part(
                        "body",
                        Link::Base,
                        Pose3::IDENTITY,
                        revolution(&[[0.0, 0.0], [r, 0.0], [r, h], [r + 0.004, h]]),
                        c1,
                        0.8,
                    ),
                    part(
                        "handle-left",
                        Link::Base,
                        Pose3::IDENTITY,
                        loop_at(1.0),
                        c2,
                        0.1,
                    ),
                    part(
                        "handle-right",
                        Link::Base,
                        Pose3::IDENTITY,
                        loop_at(-1.0),
                        c2,
                        0.1,
                    ),
                ],
                vec![
                    frame(FrameName::Opening, Link::Base, up(Vec3::new(0.0, 0.0, h))),
                    frame(
                        FrameName::PlaceOn,
                        Link::Base,
                        up(Vec3::new(0.0, 0.0, 0.002)),
                    ),
                    frame(
                        FrameName::Handle,
                        Link::Base,
                        top_down(
                            Vec3::new(0.0, r + 0.024, 0.75 * h),
                            std::f32::consts::FRAC_PI_2,
                        ),
                    ),
                ],
                r,
                h,
            );
            spec.opening_radius_m = Some(r);
            spec
        }
        Category::Lid => {
            let (r, rk, hk) = (
                rng.range(0.075, 0.09),
                rng.range(0.01, 0.014),
                rng.range(0.02, 0.03),
            );
            let t = 0.008;
            base(
                vec![
                    part(
                        "lid",
                        Link::Base,
                        Pose3::IDENTITY,
                        revolution(&[[0.0, 0.0], [r, 0.0], [r, t], [0.0, t + 0.006]]),
                        c1,
                        0.8,
                    ),
                    part(
                        "knob",
                        Link::Base,
                        at(0.0, 0.0, t + 0.004),
                        revolution(&[[0.0, 0.0], [rk, 0.0], [rk, hk], [0.0, hk]]),
                        c2,
                        0.2,
                    ),
                ],
                vec![frame(
                    FrameName::Grasp,
                    Link::Base,
                    top_down(Vec3::new(0.0, 0.0, t + 0.004 + hk - 0.008), 0.0),
                )],
                r,
                t + 0.004 + hk,
            )
        }
        Category::Teapot => {
            let (r, h) = (rng.range(0.055, 0.07), rng.range(0.08, 0.11));
            let ro = rng.range(0.6, 0.7) * r;
            let mut spec = base(
                vec![
                    part(
                        "body",
                        Link::Base,
                        Pose3::IDENTITY,
                        revolution(&[
                            [0.0, 0.0],
                            [0.75 * r, 0.0],
                            [r, 0.35 * h],
                            [0.95 * r, 0.7 * h],
                            [ro, h],
                            [ro, h + 0.005],
                        ]),
                        c1,
                        0.7,
                    ),
                    part(
                        "spout",
                        Link::Base,
                        Pose3::IDENTITY,
                        tube(
                            &[
                                [0.85 * r, 0.0, 0.3 * h],
                                [r + 0.03, 0.0, 0.55 * h],
                                [r + 0.05, 0.0, 0.85 * h],
                            ],
                            0.008,
                            Vec3::Y,
                        ),
                        c1,
                        0.15,
                    ),
                    part(
                        "handle",
                        Link::Base,
                        Pose3::IDENTITY,
                        tube(
                            &[
                                [-0.93 * r, 0.0, 0.75 * h],
                                [-r - 0.03, 0.0, 0.7 * h],
                                [-r - 0.035, 0.0, 0.45 * h],
                                [-0.93 * r, 0.0, 0.3 * h],
                            ],
                            0.006,
                            Vec3::Y,
                        ),
                        c2,
                        0.15,
                    ),
                ],
                vec![
                    frame(
                        FrameName::Opening,
                        Link::Base,
                        up(Vec3::new(0.0, 0.0, h + 0.005)),
                    ),
                    frame(
                        FrameName::Handle,
                        Link::Base,
                        top_down(Vec3::new(-r - 0.034, 0.0, 0.55 * h), 0.0),
                    ),
                ],
                r,
                h + 0.005,
            );
            spec.opening_radius_m = Some(ro);
            spec
        }
        Category::HingedBox => {
            let (hx, hy, hz) = (
                rng.range(0.05, 0.07),
                rng.range(0.06, 0.09),
                rng.range(0.03, 0.05),
            );
            let top = 2.0 * hz;
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, hz),
                        cuboid(hx, hy, hz),
                        c1,
                        0.6,
                    ),
                    part(
                        "lid",
                        Link::Moving,
                        at(0.0, 0.0, top + 0.005),
                        cuboid(hx, hy, 0.005),
                        c2,
                        0.35,
                    ),
                    part(
                        "tab",
                        Link::Moving,
                        at(hx + 0.01, 0.0, top + 0.005),
                        cuboid(0.01, 0.015, 0.004),
                        c2,
                        0.05,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Revolute,
                    origin: Vec3::new(-hx, 0.0, top),
                    axis: -Vec3::Y,
                    lower: 0.0,
                    upper: 110f32.to_radians(),
                }),
                frames: vec![frame(
                    FrameName::Handle,
                    Link::Moving,
                    from_front(Vec3::new(hx + 0.012, 0.0, top + 0.005), Vec3::Z),
                )],
                contact_radius_m: hx.max(hy),
                height_m: top + 0.01,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
        Category::Drawer => {
            let (hx, hy, hz) = (
                rng.range(0.08, 0.1),
                rng.range(0.1, 0.14),
                rng.range(0.06, 0.09),
            );
            let front = hx + 0.006;
            ObjectSpec {
                parts: vec![
                    part(
                        "housing",
                        Link::Base,
                        at(0.0, 0.0, hz),
                        cuboid(hx, hy, hz),
                        c1,
                        0.5,
                    ),
                    part(
                        "front",
                        Link::Moving,
                        at(front, 0.0, hz),
                        cuboid(0.006, hy - 0.01, 0.6 * hz),
                        c2,
                        0.2,
                    ),
                    part(
                        "box",
                        Link::Moving,
                        at(0.0, 0.0, hz),
                        cuboid(0.9 * hx, hy - 0.015, 0.55 * hz),
                        c2,
                        0.2,
                    ),
                    part(
                        "handle",
                        Link::Moving,
                        Pose3::IDENTITY,
                        tube(
                            &[
                                [front, -0.04, hz],
                                [front + 0.029, -0.04, hz],
                                [front + 0.029, 0.04, hz],
                                [front, 0.04, hz],
                            ],
                            0.005,
                            Vec3::Z,
                        ),
                        c1,
                        0.1,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Prismatic,
                    origin: Vec3::ZERO,
                    axis: Vec3::X,
                    lower: 0.0,
                    upper: 1.4 * hx,
                }),
                frames: vec![frame(
                    FrameName::Handle,
                    Link::Moving,
                    from_front(Vec3::new(front + 0.029, 0.0, hz), Vec3::Z),
                )],
                contact_radius_m: hx.max(hy),
                height_m: 2.0 * hz,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
        Category::Door => {
            let (w, h) = (rng.range(0.16, 0.22), rng.range(0.18, 0.25));
            let hw = 0.5 * w;
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(-0.03, 0.0, 0.005),
                        cuboid(0.06, hw + 0.03, 0.005),
                        c1,
                        0.15,
                    ),
                    part(
                        "post",
                        Link::Base,
                        at(0.0, -hw - 0.015, 0.5 * h + 0.01),
                        cuboid(0.012, 0.012, 0.5 * h),
                        c1,
                        0.1,
                    ),
                    part(
                        "panel",
                        Link::Moving,
                        at(0.0, 0.0, 0.5 * h + 0.01),
                        cuboid(0.008, hw, 0.5 * h),
                        c2,
                        0.65,
                    ),
                    part(
                        "handle",
                        Link::Moving,
                        Pose3::IDENTITY,
                        tube(
                            &[
                                [0.008, hw - 0.03, 0.45 * h],
                                [0.035, hw - 0.03, 0.45 * h],
                                [0.035, hw - 0.03, 0.65 * h],
                                [0.008, hw - 0.03, 0.65 * h],
                            ],
                            0.005,
                            Vec3::Y,
                        ),
                        c1,
                        0.1,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Revolute,
                    origin: Vec3::new(0.0, -hw, 0.0),
                    axis: -Vec3::Z,
                    lower: 0.0,
                    upper: 100f32.to_radians(),
                }),
                frames: vec![frame(
                    FrameName::Handle,
                    Link::Moving,
                    from_front(Vec3::new(0.035, hw - 0.03, 0.55 * h), Vec3::Y),
                )],
                contact_radius_m: hw,
                height_m: h + 0.01,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
        Category::Button => {
            let rc = rng.range(0.012, 0.018);
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, 0.015),
                        cuboid(0.04, 0.04, 0.015),
                        c1,
                        0.7,
                    ),
                    part(
                        "cap",
                        Link::Moving,
                        at(0.0, 0.0, 0.03),
                        revolution(&[[0.0, 0.0], [rc, 0.0], [rc, 0.02], [0.0, 0.02]]),
                        c2,
                        0.3,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Prismatic,
                    origin: Vec3::ZERO,
                    axis: -Vec3::Z,
                    lower: 0.0,
                    upper: 0.012,
                }),
                frames: vec![frame(
                    FrameName::PressTop,
                    Link::Moving,
                    up(Vec3::new(0.0, 0.0, 0.05)),
                )],
                contact_radius_m: 0.04,
                height_m: 0.05,
                opening_radius_m: Some(rc),
                fixed_base: true,
            }
        }
        Category::Switch => {
            let length = rng.range(0.05, 0.07);
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, 0.012),
                        cuboid(0.035, 0.03, 0.012),
                        c1,
                        0.6,
                    ),
                    part(
                        "lever",
                        Link::Moving,
                        Pose3::IDENTITY,
                        tube(
                            &[[0.0, 0.0, 0.024], [0.0, 0.0, 0.024 + length]],
                            0.006,
                            Vec3::Y,
                        ),
                        c2,
                        0.4,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Revolute,
                    origin: Vec3::new(0.0, 0.0, 0.024),
                    axis: Vec3::Y,
                    lower: -0.6,
                    upper: 0.6,
                }),
                frames: vec![frame(
                    FrameName::Handle,
                    Link::Moving,
                    top_down(Vec3::new(0.0, 0.0, 0.024 + length - 0.008), 0.0),
                )],
                contact_radius_m: 0.035,
                height_m: 0.024 + length,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
        Category::Knob => {
            let (rk, hk) = (rng.range(0.015, 0.022), rng.range(0.02, 0.03));
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, 0.01),
                        cuboid(0.04, 0.04, 0.01),
                        c1,
                        0.5,
                    ),
                    part(
                        "knob",
                        Link::Moving,
                        at(0.0, 0.0, 0.02),
                        revolution(&[
                            [0.0, 0.0],
                            [rk, 0.0],
                            [rk, hk],
                            [0.7 * rk, hk + 0.005],
                            [0.0, hk + 0.005],
                        ]),
                        c2,
                        0.4,
                    ),
                    part(
                        "pointer",
                        Link::Moving,
                        at(0.5 * rk, 0.0, 0.02 + hk + 0.007),
                        cuboid(0.5 * rk, 0.004, 0.003),
                        c1,
                        0.1,
                    ),
                ],
                joint: Some(Joint {
                    kind: JointKind::Revolute,
                    origin: Vec3::ZERO,
                    axis: Vec3::Z,
                    lower: 0.0,
                    upper: std::f32::consts::PI,
                }),
                frames: vec![frame(
                    FrameName::Handle,
                    Link::Moving,
                    top_down(Vec3::new(0.0, 0.0, 0.02 + hk), 0.0),
                )],
                contact_radius_m: 0.04,
                height_m: 0.03 + hk,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
        Category::Peg => {
            let (r, h) = (rng.range(0.012, 0.016), rng.range(0.08, 0.11));
            base(
                vec![part(
                    "body",
                    Link::Base,
                    Pose3::IDENTITY,
                    revolution(&[[0.0, 0.0], [r, 0.0], [r, h], [0.0, h]]),
                    c1,
                    1.0,
                )],
                vec![frame(
                    FrameName::Grasp,
                    Link::Base,
                    top_down(Vec3::new(0.0, 0.0, h - 0.015), 0.0),
                )],
                r,
                h,
            )
        }
        Category::HoleBlock => {
            let (a, t, hh) = (0.022, rng.range(0.015, 0.02), rng.range(0.04, 0.06));
            let zc = 0.5 * hh + 0.01;
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, 0.005),
                        cuboid(a + t, a + t, 0.005),
                        c1,
                        0.2,
                    ),
                    part(
                        "wall-front",
                        Link::Base,
                        at(a + 0.5 * t, 0.0, zc),
                        cuboid(0.5 * t, a + t, 0.5 * hh),
                        c1,
                        0.2,
                    ),
                    part(
                        "wall-back",
                        Link::Base,
                        at(-a - 0.5 * t, 0.0, zc),
                        cuboid(0.5 * t, a + t, 0.5 * hh),
                        c1,
                        0.2,
                    ),
                    part(
                        "wall-left",
                        Link::Base,
                        at(0.0, a + 0.5 * t, zc),
                        cuboid(a, 0.5 * t, 0.5 * hh),
                        c2,
                        0.2,
                    ),
                    part(
                        "wall-right",
                        Link::Base,
                        at(0.0, -a - 0.5 * t, zc),
                        cuboid(a, 0.5 * t, 0.5 * hh),
                        c2,
                        0.2,
                    ),
                ],
                joint: None,
                frames: vec![frame(
                    FrameName::Opening,
                    Link::Base,
                    up(Vec3::new(0.0, 0.0, hh + 0.01)),
                )],
                contact_radius_m: a + t,
                height_m: hh + 0.01,
                opening_radius_m: Some(a),
                fixed_base: true,
            }
        }
        Category::Hook => {
            let (h, arm) = (rng.range(0.16, 0.22), rng.range(0.08, 0.11));
            ObjectSpec {
                parts: vec![
                    part(
                        "base",
                        Link::Base,
                        at(0.0, 0.0, 0.006),
                        cuboid(0.05, 0.05, 0.006),
                        c1,
                        0.25,
                    ),
                    part(
                        "post",
                        Link::Base,
                        at(-0.03, 0.0, 0.012),
                        revolution(&[
                            [0.0, 0.0],
                            [0.008, 0.0],
                            [0.008, h - 0.012],
                            [0.0, h - 0.012],
                        ]),
                        c1,
                        0.35,
                    ),
                    part(
                        "arm",
                        Link::Base,
                        Pose3::IDENTITY,
                        tube(
                            &[
                                [-0.03, 0.0, h],
                                [-0.03 + arm, 0.0, h],
                                [-0.03 + arm, 0.0, h + 0.02],
                            ],
                            0.006,
                            Vec3::Y,
                        ),
                        c2,
                        0.4,
                    ),
                ],
                joint: None,
                frames: vec![frame(
                    FrameName::HookArm,
                    Link::Base,
                    up(Vec3::new(-0.03 + 0.55 * arm, 0.0, h)),
                )],
                contact_radius_m: 0.05,
                height_m: h + 0.02,
                opening_radius_m: None,
                fixed_base: true,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::object::{ANCHORS_PER_OBJECT, ObjectInstance};

    #[test]
    fn every_category_builds_distinct_instances_with_full_anchor_sets() {
        for category in Category::ALL {
            let a = ObjectInstance::build(category, 1).unwrap();
            let b = ObjectInstance::build(category, 2).unwrap();
            assert_eq!(a.anchors.len(), ANCHORS_PER_OBJECT, "{category}");
            assert_eq!(a.parts.len(), b.parts.len());
            // Same semantic identity on both instances, different geometry.
            assert!(
                a.anchors
                    .iter()
                    .zip(&b.anchors)
                    .all(|(x, y)| x.part == y.part && x.u == y.u && x.v == y.v)
            );
            assert!(
                a.anchors
                    .iter()
                    .zip(&b.anchors)
                    .any(|(x, y)| (x.p_in_part - y.p_in_part).length() > 1e-3),
                "{category}"
            );
            assert_eq!(Category::from_id(category as u8), Some(category));
        }
    }
}
