//! `matchingd run --record FILE` and the live view (`[live-view]`): the daemon's traffic with
//! Foxglove's well-known schemas, to an MCAP file that opens in Foxglove as it is and to a
//! Foxglove WebSocket server, through one Foxglove context whose channels log to both sinks: per camera a `PointCloud` (world frame), a
//! `RawImage` (rgb8) and a `CameraCalibration`; `FrameTransforms` for the cameras and the gripper;
//! the ground-truth anchors as a `PointCloud`; arm command targets as `PosesInFrame`. Log times are
//! the messages' monotonic capture times.

use std::{
    path::PathBuf,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::Duration,
};

use anyhow::Context as _;
use foxglove::{
    Channel, Context,
    messages::{
        CameraCalibration, FrameTransform, FrameTransforms, PackedElementField, PointCloud, Pose,
        PosesInFrame, Quaternion, RawImage, Timestamp, Vector3, packed_element_field::NumericType,
    },
};
use iceoryx2::prelude::{CallbackProgression, SignalHandlingMode, WaitSetBuilder};
use matching_client::services::{Services, Svc, ipc};
use matching_ipc_schema::{
    ArmCommand, CloudPoint, NO_ANCHOR, RobotState, SceneFrameHeader, services as names,
};

fn stamp(nanos: u64) -> Timestamp {
    Timestamp::new(
        (nanos / 1_000_000_000) as u32,
        (nanos % 1_000_000_000) as u32,
    )
}

fn pose(p: &[f32; 7]) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: p[0].into(),
            y: p[1].into(),
            z: p[2].into(),
        }),
        orientation: Some(Quaternion {
            x: p[3].into(),
            y: p[4].into(),
            z: p[5].into(),
            w: p[6].into(),
        }),
    }
}

fn transform(nanos: u64, child: &str, p: &[f32; 7]) -> FrameTransform {
    let Pose {
        position,
        orientation,
    } = pose(p);
    FrameTransform {
        timestamp: Some(stamp(nanos)),
        parent_frame_id: "world".into(),
        child_frame_id: child.into(),
        translation: position,
        rotation: orientation,
    }
}

fn field(name: &str, offset: u32, kind: NumericType) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: kind as i32,
    }
}

/// A world-frame cloud of the valid points, xyz f32 and rgb u8 (16-byte stride).
fn cloud(nanos: u64, points: &[CloudPoint]) -> PointCloud {
    let mut data = Vec::with_capacity(points.len() * 16);
    for p in points.iter().filter(|p| p.valid == 1) {
        for v in p.position_in_world {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&p.rgb);
        data.push(255);
    }
    PointCloud {
        timestamp: Some(stamp(nanos)),
        frame_id: "world".into(),
        pose: Some(pose(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])),
        point_stride: 16,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("red", 12, NumericType::Uint8),
            field("green", 13, NumericType::Uint8),
            field("blue", 14, NumericType::Uint8),
            field("alpha", 15, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

struct Channels {
    clouds: Vec<Channel<PointCloud>>,
    images: Vec<Channel<RawImage>>,
    calibrations: Vec<Channel<CameraCalibration>>,
    anchors: Channel<PointCloud>,
    tf: Channel<FrameTransforms>,
    targets: Channel<PosesInFrame>,
}

fn record_frame(ch: &Channels, h: &SceneFrameHeader, points: &[CloudPoint]) {
    let t = h.header.capture_stamp_nanos;
    let cameras = &h.cameras[..(h.camera_count as usize)
        .min(h.cameras.len())
        .min(ch.clouds.len())];
    let mut transforms = vec![transform(t, "gripper", &h.world_from_gripper)];
    for (c, cam) in cameras.iter().enumerate() {
        // Crafted sizes must not overflow: a camera whose points are not there is skipped.
        let n = cam.width as usize * cam.height as usize;
        let Some(view) = (cam.first_point as usize)
            .checked_add(n)
            .and_then(|end| points.get(cam.first_point as usize..end))
        else {
            continue;
        };
        let name = format!("camera_{c}");
        ch.clouds[c].log_with_time(&cloud(t, view), t);
        ch.images[c].log_with_time(
            &RawImage {
                timestamp: Some(stamp(t)),
                frame_id: name.clone(),
                width: cam.width,
                height: cam.height,
                encoding: "rgb8".into(),
                step: cam.width.saturating_mul(3),
                data: view.iter().flat_map(|p| p.rgb).collect::<Vec<u8>>().into(),
            },
            t,
        );
        let [fx, fy, cx, cy] = cam.k.map(f64::from);
        ch.calibrations[c].log_with_time(
            &CameraCalibration {
                timestamp: Some(stamp(t)),
                frame_id: name.clone(),
                width: cam.width,
                height: cam.height,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            },
            t,
        );
        transforms.push(transform(t, &name, &cam.world_from_camera));
    }
    let anchors: Vec<CloudPoint> = points[points.len().saturating_sub(h.anchor_points as usize)..]
        .iter()
        .filter(|p| p.anchor != NO_ANCHOR)
        .copied()
        .collect();
    ch.anchors.log_with_time(&cloud(t, &anchors), t);
    ch.tf.log_with_time(&FrameTransforms { transforms }, t);
}

/// Where the traffic goes: a recording, the live view, or both.
#[derive(Debug, Clone, Default)]
pub struct Sinks {
    /// The MCAP file to write.
    pub file: Option<PathBuf>,
    /// The live view's address and port.
    pub live: Option<(String, u16)>,
}

impl Sinks {
    /// Whether anything is asked for.
    pub fn any(&self) -> bool {
        self.file.is_some() || self.live.is_some()
    }
}

/// Records until `stop` is set: writes `sinks.file` (through the Foxglove SDK's MCAP writer) and
/// serves the live view. `bound` is sent the live view's port once it listens.
pub fn record(
    instance: &str,
    sinks: &Sinks,
    stop: Arc<AtomicBool>,
    bound: Option<std::sync::mpsc::Sender<u16>>,
) -> anyhow::Result<()> {
    let context = Context::new();
    let writer = sinks
        .file
        .as_deref()
        .map(|path| {
            context
                .mcap_writer()
                .create_new_buffered_file(path)
                .with_context(|| format!("creating the recording {}", path.display()))
        })
        .transpose()?;
    let server = sinks
        .live
        .as_ref()
        .map(|(address, port)| {
            let server = foxglove::WebSocketServer::new()
                .name(format!("matchingd {instance}"))
                .context(&context)
                .bind(address.clone(), *port)
                .start_blocking()
                .with_context(|| format!("starting the live view on {address}:{port}"))?;
            tracing::info!(
                "live view on ws://{address}:{} (Foxglove: Open connection → Foxglove WebSocket)",
                server.port()
            );
            if let Some(bound) = &bound {
                let _ = bound.send(server.port());
            }
            anyhow::Ok(server)
        })
        .transpose()?;
    let channels = Channels {
        clouds: (0..matching_ipc_schema::MAX_CAMERAS)
            .map(|c| {
                context
                    .channel_builder(format!("/camera_{c}/points"))
                    .build()
            })
            .collect(),
        images: (0..matching_ipc_schema::MAX_CAMERAS)
            .map(|c| {
                context
                    .channel_builder(format!("/camera_{c}/image"))
                    .build()
            })
            .collect(),
        calibrations: (0..matching_ipc_schema::MAX_CAMERAS)
            .map(|c| {
                context
                    .channel_builder(format!("/camera_{c}/calibration"))
                    .build()
            })
            .collect(),
        anchors: context.channel_builder("/ground_truth/anchors").build(),
        tf: context.channel_builder("/tf").build(),
        targets: context.channel_builder("/arm_command/target").build(),
    };
    // Runs inside the supervisor, which handles SIGTERM/SIGINT itself.
    let services = Services::without_signal_handling(instance, "matchingd-recorder")?;
    let frames = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("recorder scene frames")(&e))?;
    let commands = services.subscriber::<ArmCommand>(names::ARM_COMMAND, 64)?;
    let states = services.subscriber::<RobotState>(names::ROBOT_STATE, 4)?;
    let (_, frame_listener) = services.event(names::SCENE_FRAME)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| ipc("recorder waitset")(&e))?;
    let frame_guard = waitset
        .attach_notification(&frame_listener)
        .map_err(|e| ipc("recorder frames")(&e))?;
    let tick = waitset
        .attach_interval(Duration::from_millis(50))
        .map_err(|e| ipc("recorder timer")(&e))?;
    let mut failure = None;
    while !stop.load(Ordering::Relaxed) {
        let result = waitset.wait_and_process_once(|id| {
            let step = || -> anyhow::Result<()> {
                if id.has_event_from(&frame_guard) {
                    frame_listener
                        .try_wait(|_| {})
                        .map_err(|e| ipc("recorder frame events")(&e))?;
                    while let Some(s) = frames
                        .receive()
                        .map_err(|e| ipc("recorder receiving frames")(&e))?
                    {
                        record_frame(&channels, s.user_header(), s.payload());
                    }
                }
                if id.has_event_from(&tick) {
                    while let Some(s) = commands
                        .receive()
                        .map_err(|e| ipc("recorder receiving commands")(&e))?
                    {
                        let c = s.payload();
                        channels.targets.log_with_time(
                            &PosesInFrame {
                                timestamp: Some(stamp(c.header.capture_stamp_nanos)),
                                frame_id: "world".into(),
                                poses: vec![pose(&c.world_from_gripper)],
                            },
                            c.header.capture_stamp_nanos,
                        );
                    }
                    while let Some(s) = states
                        .receive()
                        .map_err(|e| ipc("recorder receiving robot states")(&e))?
                    {
                        let t = s.payload().header.capture_stamp_nanos;
                        channels.tf.log_with_time(
                            &FrameTransforms {
                                transforms: vec![transform(
                                    t,
                                    "gripper",
                                    &s.payload().world_from_gripper,
                                )],
                            },
                            t,
                        );
                    }
                }
                Ok(())
            };
            match step() {
                Ok(()) => CallbackProgression::Continue,
                Err(e) => {
                    failure = Some(e);
                    CallbackProgression::Stop
                }
            }
        });
        if let Some(e) = failure.take() {
            return Err(e);
        }
        if crate::roles::should_stop(result)? {
            break;
        }
    }
    if let Some(server) = server {
        server.stop().wait_blocking();
    }
    if let (Some(writer), Some(path)) = (writer, &sinks.file) {
        writer
            .close()
            .map_err(|e| anyhow::anyhow!("closing the recording {}: {e}", path.display()))?;
    }
    Ok(())
}
