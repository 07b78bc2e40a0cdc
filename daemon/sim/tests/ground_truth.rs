//! Anchors move exactly with their objects; occluded anchors are invisible and visible ones are
//! observed within r_vis; the renderer's depth matches the geometry.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use glamx::{Pose3, Quat, Vec3};
use matching_geometry::camera::{PinholeIntrinsics, look_at};
use matching_sim::{
    categories::Category,
    ground_truth::{DEFAULT_R_VIS_M, ground_truth, unpack_pixel},
    object::{Link, ObjectInstance},
    render::{Camera, DepthNoise, OBJECT_ID_OFFSET, Renderer},
    rng::SimRng,
    world::{ObjectState, World},
};

fn camera(eye: Vec3, target: Vec3) -> Camera {
    Camera {
        name: "test".into(),
        intrinsics: PinholeIntrinsics::from_vertical_fov(160, 120, 50f32.to_radians()).unwrap(),
        world_from_camera: look_at(eye, target, Vec3::Z).unwrap(),
    }
}

fn at(x: f32, y: f32, yaw: f32) -> ObjectState {
    ObjectState {
        world_from_object: Pose3::from_parts(Vec3::new(x, y, 0.0), Quat::from_rotation_z(yaw)),
        joint_q: 0.0,
    }
}

#[test]
fn anchors_follow_rigid_and_articulated_motion_exactly() {
    let mug = ObjectInstance::build(Category::Mug, 3).unwrap();
    let a = Pose3::from_parts(Vec3::new(0.5, 0.1, 0.0), Quat::from_rotation_z(0.3));
    let b = Pose3::from_parts(
        Vec3::new(0.2, -0.3, 0.1),
        Quat::from_rotation_z(-2.0) * Quat::from_rotation_x(0.4),
    );
    let at_a: Vec<Vec3> = mug.anchors_in_object(0.0).iter().map(|p| a * *p).collect();
    let at_b: Vec<Vec3> = mug.anchors_in_object(0.0).iter().map(|p| b * *p).collect();
    for (pa, pb) in at_a.iter().zip(&at_b) {
        assert!(((b * a.inverse()) * *pa - *pb).length() < 1e-5);
    }
    let door = ObjectInstance::build(Category::Door, 9).unwrap();
    let joint = door.joint.unwrap();
    let q = 0.8;
    let closed = door.anchors_in_object(0.0);
    let open = door.anchors_in_object(q);
    for (anchor, (c, o)) in door.anchors.iter().zip(closed.iter().zip(&open)) {
        let expected = match door.parts[anchor.part as usize].link {
            Link::Base => *c,
            Link::Moving => joint.motion(q) * *c,
        };
        assert!((expected - *o).length() < 1e-5);
        // Points on the moving link keep their distance to the hinge axis.
        if door.parts[anchor.part as usize].link == Link::Moving {
            let radial = |p: Vec3| {
                let d = p - joint.origin;
                (d - joint.axis * d.dot(joint.axis)).length()
            };
            assert!((radial(*c) - radial(*o)).abs() < 1e-5);
        }
    }
}

#[test]
fn occluded_anchors_are_invisible_and_visible_ones_are_observed_within_r_vis() {
    let block = ObjectInstance::build(Category::Block, 4).unwrap();
    let door = ObjectInstance::build(Category::Door, 5).unwrap();
    let cam = camera(Vec3::new(1.1, 0.0, 0.12), Vec3::new(0.5, 0.0, 0.03));
    let renderer = Renderer::new(vec![cam.clone()]).unwrap();
    let mut rng = SimRng::new(0);

    // Unoccluded: a good share of the block's anchors are visible, each observed on the block
    // within r_vis.
    let world = World::new(vec![block.clone()], vec![at(0.5, 0.0, 0.4)]).unwrap();
    let views = renderer.render(&world, &DepthNoise::default(), &mut rng);
    let gt = &ground_truth(&world, renderer.cameras(), &views, DEFAULT_R_VIS_M)[0];
    let visible = gt.visible.iter().filter(|v| **v).count();
    assert!(visible > 300, "only {visible} visible");
    for a in 0..gt.visible.len() {
        if gt.visible[a] {
            assert!((gt.observed_in_world[a] - gt.anchor_in_world[a]).length() < DEFAULT_R_VIS_M);
            let (c, pixel) = unpack_pixel(gt.observed_pixel[a]);
            assert_eq!(views[c].object_id[pixel], OBJECT_ID_OFFSET);
        }
        // Anchors on the face turned away from the camera are not visible.
    }
    let back_facing = gt
        .anchor_in_world
        .iter()
        .zip(&gt.visible)
        .filter(|(p, v)| **v && p.x < 0.5 - 0.035)
        .count();
    assert_eq!(back_facing, 0);

    // A door panel between the camera and the block hides every anchor.
    let world = World::new(
        vec![block, door],
        vec![at(0.5, 0.0, 0.4), at(0.8, 0.0, 0.0)],
    )
    .unwrap();
    let views = renderer.render(&world, &DepthNoise::default(), &mut rng);
    let gt = &ground_truth(&world, renderer.cameras(), &views, DEFAULT_R_VIS_M)[0];
    assert_eq!(gt.visible.iter().filter(|v| **v).count(), 0);
}

#[test]
fn rendered_depth_matches_the_geometry() {
    let block = ObjectInstance::build(Category::Block, 8).unwrap();
    let world = World::new(vec![block.clone()], vec![at(0.5, 0.0, 0.0)]).unwrap();
    let height = block.height_m;
    let hx = match &block.parts[0].surface {
        matching_sim::surface::Surface::Cuboid { half_extents } => half_extents.x,
        _ => unreachable!(),
    };
    // Looking straight along −x at the block's middle.
    let cam = camera(
        Vec3::new(1.0, 0.0, 0.5 * height),
        Vec3::new(0.5, 0.0, 0.5 * height),
    );
    let renderer = Renderer::new(vec![cam.clone()]).unwrap();
    let views = renderer.render(&world, &DepthNoise::default(), &mut SimRng::new(1));
    let centre = 60 * 160 + 80;
    let expected = 1.0 - (0.5 + hx);
    let depth = views[0].depth_m[centre];
    // The pixel centre is half a pixel off the axis: the face is flat, so depth is exact.
    assert!(
        (depth - expected).abs() < 1e-4,
        "depth {depth} expected {expected}"
    );
    assert_eq!(views[0].object_id[centre], OBJECT_ID_OFFSET);
    let p = views[0].point_in_world(&cam, centre).unwrap();
    assert!((p.x - (0.5 + hx)).abs() < 1e-4);

    // Dropout removes pixels; noise perturbs depth.
    let noisy = renderer.render(
        &world,
        &matching_sim::render::DepthNoise {
            std_m: 0.002,
            dropout: 0.5,
        },
        &mut SimRng::new(1),
    );
    let valid =
        |v: &matching_sim::render::RenderedView| v.depth_m.iter().filter(|d| **d > 0.0).count();
    let (clean, dropped) = (valid(&views[0]), valid(&noisy[0]));
    assert!(
        dropped < clean * 6 / 10 && dropped > clean * 4 / 10,
        "{dropped} of {clean}"
    );
}
