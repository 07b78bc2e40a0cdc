//! The retargeting baseline closes the loop in the kinematic simulator, in process: demo frames and
//! live renders → ground-truth correspondences → keypoint graph → chunk → setpoints → world.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use matching_correspond::{GraphConfig, Identity, ObservedFrame, ObservedPoint, build_graph};
use matching_planner::{
    Schedule,
    controller::{Controller, ControllerSettings, RobotObservation},
};
use matching_policy::{Action, Policy, RetargetPolicy};
use matching_sim::{
    categories::Category,
    dataset::{execute_realisation, world_at_step},
    ground_truth::{DEFAULT_R_VIS_M, ground_truth},
    layout::{LayoutPerturbation, Workspace, perturb_layout, sample_layout},
    object::ObjectInstance,
    render::{DepthNoise, OBJECT_ID_OFFSET, Renderer, default_cameras},
    rng::SimRng,
    task::{TaskFamily, TaskParams, TaskSpec},
    world::{GripperCommand, World},
};

fn observe(world: &World, renderer: &Renderer, rng: &mut SimRng) -> ObservedFrame {
    let views = renderer.render(world, &DepthNoise::default(), rng);
    let truth = ground_truth(world, renderer.cameras(), &views, DEFAULT_R_VIS_M);
    let mut points = Vec::new();
    for (camera, view) in renderer.cameras().iter().zip(&views) {
        for i in 0..view.depth_m.len() {
            if view.object_id[i] < OBJECT_ID_OFFSET {
                continue;
            }
            if let Some(p) = view.point_in_world(camera, i) {
                points.push(ObservedPoint {
                    p_in_world: p,
                    identity: None,
                });
            }
        }
    }
    for (o, t) in truth.iter().enumerate() {
        for (anchor, (p, visible)) in t.observed_in_world.iter().zip(&t.visible).enumerate() {
            if *visible {
                points.push(ObservedPoint {
                    p_in_world: *p,
                    identity: Some(Identity {
                        object: OBJECT_ID_OFFSET + o as u8,
                        anchor: anchor as u32,
                    }),
                });
            }
        }
    }
    ObservedFrame {
        world_from_gripper: world.gripper.world_from_gripper,
        gripper_closed: world.gripper.closed,
        stamp_nanos: world.steps,
        points,
    }
}

fn run(family: TaskFamily, categories: &[Category], seed: u64, schedule: Schedule) -> bool {
    let mut rng = SimRng::new(seed);
    let objects = categories
        .iter()
        .map(|c| ObjectInstance::build(*c, 1000 + seed as u32).unwrap())
        .collect();
    let params = TaskParams {
        travel_m: 0.12,
        place_yaw_rad: 0.3,
        free_space: matching_geometry::interpolate::Interpolation::Linear,
    };
    let spec = TaskSpec::new(family, objects, params).unwrap();
    let renderer = Renderer::new(default_cameras(160, 120).unwrap()).unwrap();
    let reference = sample_layout(&spec, &Workspace::default(), &mut rng).unwrap();
    let demo = execute_realisation(&spec, &reference, 0, 10).unwrap();
    assert!(demo.record.success_at_end);
    let demo_frames: Vec<ObservedFrame> = demo
        .record
        .keyframes
        .iter()
        .map(|&k| {
            observe(
                &world_at_step(&spec, &demo.record.steps[k as usize]).unwrap(),
                &renderer,
                &mut rng,
            )
        })
        .collect();

    let live = perturb_layout(
        &spec,
        &reference,
        &LayoutPerturbation::LAYOUT_EASY,
        &mut rng,
    )
    .unwrap();
    let mut world = World::new(spec.objects.clone(), live).unwrap();
    let mut policy = RetargetPolicy::default();
    // The planner role's controller, answered at once by the policy on the newest render.
    let mut controller = Controller::new(
        ControllerSettings {
            schedule,
            ..ControllerSettings::default()
        },
        None,
    );
    const PERIOD_NANOS: u64 = 10_000_000;
    for tick in 0..6000u64 {
        let now_nanos = tick * PERIOD_NANOS;
        controller.observe(&RobotObservation {
            world_from_gripper: world.gripper.world_from_gripper,
            gripper_closed: world.gripper.closed,
            joints: Vec::new(),
            stamp_nanos: now_nanos,
        });
        let t = controller.tick(now_nanos).unwrap();
        if let Some(request) = t.request {
            let now = observe(&world, &renderer, &mut rng);
            // Without a correspondence (everything occluded) the request stays unanswered and
            // the arm holds; it is asked again after the timeout.
            if let Ok(graph) = build_graph(
                std::slice::from_ref(&demo_frames),
                &now,
                &GraphConfig::default(),
            ) {
                let current_from_request =
                    now.world_from_gripper.inverse() * request.world_from_current;
                let seed: Vec<Action> = request
                    .seed
                    .iter()
                    .map(|(p, g)| Action {
                        current_from_action: current_from_request * *p,
                        gripper_closed: *g,
                    })
                    .collect();
                let actions = policy.predict(&graph, &seed).unwrap();
                let relative: Vec<_> = actions
                    .iter()
                    .map(|a| (a.current_from_action, a.gripper_closed))
                    .collect();
                assert!(controller.offer_chunk(
                    request.sequence,
                    now.world_from_gripper,
                    &relative,
                    now_nanos,
                    now_nanos
                ));
            }
        }
        let c = t.command;
        assert!(c.world_from_gripper.is_finite(), "command {c:?}");
        world
            .step(&GripperCommand {
                world_from_gripper: c.world_from_gripper,
                close: c.gripper_closed,
            })
            .unwrap();
        if spec.success(&world) {
            return true;
        }
    }
    eprintln!(
        "{family} seed {seed}: no success; gripper {:?} objects {:?}",
        world.gripper.world_from_gripper.translation,
        world
            .state
            .iter()
            .map(|s| s.world_from_object.translation)
            .collect::<Vec<_>>()
    );
    false
}

#[test]
fn retarget_baseline_performs_tasks_in_new_layouts() {
    let cases: [(TaskFamily, &[Category]); 6] = [
        (TaskFamily::PickPlace, &[Category::Block, Category::Plate]),
        (TaskFamily::GraspLift, &[Category::Bottle]),
        (TaskFamily::Cover, &[Category::Lid, Category::Pot]),
        (TaskFamily::Stack, &[Category::Block, Category::Block]),
        (TaskFamily::OpenSlider, &[Category::Drawer]),
        (TaskFamily::Push, &[Category::Block]),
    ];
    let mut outcomes = Vec::new();
    for (family, categories) in cases {
        for seed in 0..3 {
            for schedule in [Schedule::Overlap, Schedule::Whole] {
                outcomes.push((
                    family,
                    seed,
                    schedule,
                    run(family, categories, seed, schedule),
                ));
            }
        }
    }
    let successes = outcomes.iter().filter(|o| o.3).count();
    eprintln!(
        "retarget baseline: {successes} of {} episodes; failures {:?}",
        outcomes.len(),
        outcomes.iter().filter(|o| !o.3).collect::<Vec<_>>()
    );
    assert!(
        successes * 10 >= outcomes.len() * 8,
        "{successes} of {} episodes succeeded",
        outcomes.len()
    );
}
