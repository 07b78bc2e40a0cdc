//! Criterion micro-benchmarks of the hot path, each beside a baseline in the same run:
//!
//! - `scene_frame_4mb`: filling a 4 MB buffer (what any transport must do to produce a frame) vs
//!   loaning, filling, sending and receiving it through iceoryx2 in one process (the transport's
//!   own cost is the difference; no wake-up, see the `ipc-hop` binary for that).
//! - `rigid_fit`: the Horn fit of 6 gripper keypoints (one per action frame of a chunk) vs their
//!   centroid alone.
//! - `policy_chunk`: one diffusion-policy chunk (K = 8, N = 2 × L = 10, 4 DDIM steps, default
//!   network) with the demo segment cached and recomputed.
//! - `planner_tick`: one `Controller::tick` with and without IK vs the bare reference step.
//!
//! `cargo bench -p matching-bench --bench micro` (`-- --quick` for a shorter run; reports in
//! `target/criterion`).

// A benchmark's fixture that cannot be built is a bug to stop at.
#![allow(clippy::expect_used)]
// `criterion_group!` defines an undocumented public function.
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use matching_bench::{circle_chunk, full_graph, start_pose};
use matching_client::services::Services;
use matching_geometry::{
    fit::rigid_fit,
    gripper::GRIPPER_KEYPOINTS_IN_GRIPPER,
    pose::{Pose3, Quat, Vec3},
};
use matching_ipc_schema::MessageHeader;
use matching_planner::{
    ChunkStream, Limits, Schedule, Setpoint,
    controller::{Controller, ControllerSettings, RobotObservation},
    robot::Robot,
};
use matching_policy::{
    DiffusionPolicy, Policy,
    diffusion::SamplerConfig,
    engine::params::Rng,
    network::{NetConfig, Network},
};

const FRAME_BYTES: usize = 4 << 20;

fn scene_frame_4mb(c: &mut Criterion) {
    let mut group = c.benchmark_group("scene_frame_4mb");
    let mut fill = 0u8;
    let mut buffer = vec![0u8; FRAME_BYTES];
    group.bench_function("fill (baseline)", |b| {
        b.iter(|| {
            fill = fill.wrapping_add(1);
            buffer.fill(fill);
            black_box(&buffer);
        })
    });
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let endpoint = format!("criterion-{}", std::process::id());
    let services = Services::new(&endpoint, "criterion").expect("an iceoryx2 node");
    let service = services
        .pubsub_slice::<u8, MessageHeader>("frame", 2)
        .expect("the frame service");
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(FRAME_BYTES)
        .create()
        .expect("a publisher");
    let subscriber = service.subscriber_builder().create().expect("a subscriber");
    group.bench_function("iceoryx2 loan, fill, send, receive", |b| {
        b.iter(|| {
            fill = fill.wrapping_add(1);
            let sample = publisher.loan_slice_uninit(FRAME_BYTES).expect("a loan");
            sample.write_from_fn(|_| fill).send().expect("sent");
            let received = subscriber.receive().expect("received").expect("a sample");
            let payload = received.payload();
            black_box((payload[0], payload[FRAME_BYTES - 1]));
        })
    });
    group.finish();
}

fn rigid_fit_6(c: &mut Criterion) {
    let from: Vec<Vec3> = GRIPPER_KEYPOINTS_IN_GRIPPER.to_vec();
    let moved = Pose3::from_parts(Vec3::new(0.1, -0.2, 0.05), Quat::from_rotation_z(0.7));
    let to: Vec<Vec3> = from.iter().map(|p| moved * *p).collect();
    let mut group = c.benchmark_group("rigid_fit");
    group.bench_function("centroid (baseline)", |b| {
        b.iter(|| black_box(black_box(&to).iter().copied().sum::<Vec3>() / to.len() as f32))
    });
    group.bench_function("horn fit, 6 keypoints", |b| {
        b.iter(|| black_box(rigid_fit(black_box(&from), black_box(&to))))
    });
    group.finish();
}

fn policy_chunk(c: &mut Criterion) {
    let mut rng = Rng::new(1);
    let graph = full_graph(&mut rng, 2);
    let network = Network::new(NetConfig::default(), 1).expect("the default network");
    let mut policy = DiffusionPolicy::new(network, SamplerConfig::default());
    let mut group = c.benchmark_group("policy_chunk");
    group.sample_size(30);
    group.bench_function("demo cached", |b| {
        b.iter(|| black_box(policy.predict(&graph, &[]).expect("a chunk")))
    });
    group.bench_function("demo recomputed", |b| {
        b.iter(|| {
            policy.reset();
            black_box(policy.predict(&graph, &[]).expect("a chunk"))
        })
    });
    group.finish();
}

/// Ticks `controller` once at `t` periods of 2 ms, answering its requests with the circle.
fn tick_once(controller: &mut Controller, pose: &mut Pose3, t: &mut u64, index: &mut usize) {
    let now = *t * 2_000_000;
    *t += 1;
    controller.observe(&RobotObservation {
        world_from_gripper: *pose,
        gripper_closed: false,
        joints: Vec::new(),
        stamp_nanos: now,
    });
    let tick = controller.tick(now).expect("a tick after a robot state");
    if let Some(r) = tick.request {
        controller.offer_chunk(
            r.sequence,
            r.world_from_current,
            &circle_chunk(r.world_from_current, *index),
            now,
            now,
        );
        *index += 4;
    }
    *pose = tick.command.world_from_gripper;
}

fn planner_tick(c: &mut Criterion) {
    let mut group = c.benchmark_group("planner_tick");
    let start = Setpoint {
        world_from_gripper: start_pose(),
        gripper_closed: false,
    };
    let mut stream = ChunkStream::new(start, Limits::default(), 500.0);
    let mut index = 0;
    group.bench_function("reference step (baseline)", |b| {
        b.iter(|| {
            if stream.remaining_waypoints() <= 1 {
                let here = stream.setpoint().world_from_gripper;
                stream.load_chunk(here, false, &circle_chunk(here, index), Schedule::Overlap);
                index += 4;
            }
            black_box(stream.step(true));
        })
    });
    for (name, arm) in [
        ("controller, pose only", None),
        ("controller, ik on generic6", Some(Robot::generic6())),
    ] {
        let settings = ControllerSettings {
            controller_hz: 500.0,
            ..ControllerSettings::default()
        };
        let mut controller = Controller::new(settings, arm);
        let (mut pose, mut t, mut index) = (start_pose(), 0u64, 0usize);
        group.bench_function(name, |b| {
            b.iter(|| tick_once(&mut controller, &mut pose, &mut t, &mut index))
        });
    }
    group.finish();
}

criterion_group!(
    micro,
    scene_frame_4mb,
    rigid_fit_6,
    policy_chunk,
    planner_tick
);
criterion_main!(micro);
