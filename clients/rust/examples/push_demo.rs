//! Pushes a one-frame demo with a synthetic point cloud to a running daemon and starts an episode
//! with it: `cargo run -p matching-client --example push_demo -- [INSTANCE]`. Real demos come from a
//! robot's cameras and gripper (or from `matchingd demo`, which records them in the simulator).

use matching_client::{Client, DemoFrame, monotonic_nanos};
use matching_ipc_schema::{CameraInfo, CloudPoint, NO_ANCHOR};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = std::env::args().nth(1).unwrap_or_else(|| "default".into());
    let mut client = Client::connect(&instance)?;
    let (width, height) = (8u32, 6u32);
    let points = (0..width * height)
        .map(|i| CloudPoint {
            position_in_world: [
                0.5 + 0.01 * (i % width) as f32,
                0.01 * (i / width) as f32,
                0.02,
            ],
            rgb: [200, 40, 40],
            valid: 1,
            object_id: 3,
            anchor: NO_ANCHOR,
            ..CloudPoint::default()
        })
        .collect();
    let frame = DemoFrame {
        stamp_nanos: monotonic_nanos(),
        world_from_gripper: [0.35, 0.0, 0.35, 1.0, 0.0, 0.0, 0.0],
        gripper_closed: false,
        cameras: vec![CameraInfo {
            width,
            height,
            k: [10.0, 10.0, 4.0, 3.0],
            world_from_camera: [1.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0],
            first_point: 0,
        }],
        points,
        anchor_points: 0,
    };
    let ack = client.push_demo(1, &[frame])?;
    println!("demo 1 persisted: {} frames", ack.frames_received);
    Ok(())
}
