//! Every task family: the expert's trajectory succeeds at its end and not at its start, in many
//! layouts and instances; retargeting keeps each keyframe's object-relative gripper pose.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use matching_geometry::interpolate::Spacing;
use matching_sim::{
    categories::Category,
    expert::{self, WaypointAnchor},
    layout::{LayoutPerturbation, Workspace, perturb_layout, sample_layout},
    object::ObjectInstance,
    rng::SimRng,
    task::{TaskFamily, TaskParams, TaskSpec},
    world::World,
};

fn spec_for(family: TaskFamily, rng: &mut SimRng) -> TaskSpec {
    let objects = family
        .roles()
        .iter()
        .map(|role| {
            let category: Category = *rng.pick(role).unwrap();
            ObjectInstance::build(category, rng.below(100_000) as u32).unwrap()
        })
        .collect();
    let params = TaskParams {
        travel_m: rng.range(0.1, 0.14),
        place_yaw_rad: rng.range(-3.0, 3.0),
        free_space: *rng
            .pick(&[
                matching_geometry::interpolate::Interpolation::Linear,
                matching_geometry::interpolate::Interpolation::Cubic,
                matching_geometry::interpolate::Interpolation::Spherical,
            ])
            .unwrap(),
    };
    TaskSpec::new(family, objects, params).unwrap()
}

#[test]
fn expert_succeeds_at_end_and_not_at_start_for_every_family() {
    let mut rng = SimRng::new(11);
    let mut failures = Vec::new();
    for family in TaskFamily::ALL {
        for trial in 0..6 {
            let spec = spec_for(family, &mut rng);
            let start = sample_layout(&spec, &Workspace::default(), &mut rng).unwrap();
            let plan = expert::plan(&spec, &start, Spacing::default()).unwrap();
            let mut world = World::new(spec.objects.clone(), start).unwrap();
            if spec.success(&world) {
                failures.push(format!("{family} trial {trial}: success at start"));
            }
            for command in &plan.commands {
                world.step(command).unwrap();
            }
            if !spec.success(&world) {
                let cats: Vec<_> = spec.objects.iter().map(|o| o.category.name()).collect();
                failures.push(format!(
                    "{family} trial {trial} {cats:?}: no success at end; state {:?}",
                    world.state
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn retargeting_keeps_object_relative_keyframe_poses() {
    let mut rng = SimRng::new(5);
    for family in TaskFamily::ALL {
        let spec = spec_for(family, &mut rng);
        let reference = sample_layout(&spec, &Workspace::default(), &mut rng).unwrap();
        for preset in [
            LayoutPerturbation::LAYOUT_EASY,
            LayoutPerturbation::LAYOUT_HARD,
        ] {
            let moved = perturb_layout(&spec, &reference, &preset, &mut rng).unwrap();
            let plan_a = expert::plan(&spec, &reference, Spacing::default()).unwrap();
            let plan_b = expert::plan(&spec, &moved, Spacing::default()).unwrap();
            // Execute the retargeted plan and read the gripper pose at each keyframe (waypoint).
            let mut world = World::new(spec.objects.clone(), moved.clone()).unwrap();
            let mut executed = Vec::new();
            for command in &plan_b.commands {
                world.step(command).unwrap();
                executed.push(world.gripper.world_from_gripper);
            }
            for (k, w) in plan_b.waypoints.iter().enumerate() {
                let (i, q) = match w.anchor {
                    WaypointAnchor::Object(i) => (i, None),
                    WaypointAnchor::Link(i, q) => (i, Some(q)),
                    WaypointAnchor::World => continue,
                };
                let link = |layout: &[matching_sim::world::ObjectState]| {
                    let base = layout[i].world_from_object;
                    match q {
                        Some(q) => {
                            base * spec.objects[i]
                                .object_from_link(matching_sim::object::Link::Moving, q)
                        }
                        None => base,
                    }
                };
                let rel_a = link(&reference).inverse() * plan_a.world_waypoints[k];
                let rel_b = link(&moved).inverse() * executed[plan_b.waypoint_steps[k]];
                assert!(
                    (rel_a.translation - rel_b.translation).length() < 1e-4,
                    "{family} waypoint {k}"
                );
                assert!(
                    rel_a.rotation.dot(rel_b.rotation).abs() > 1.0 - 1e-5,
                    "{family} waypoint {k}"
                );
            }
        }
    }
}
