//! Reading a `matchingd run --record` file back: every part of it in order ([`part_path`]), as
//! the events the capture role plays (`capture.source = "recording"`): scene frames rebuilt
//! from their organized clouds, calibrations and camera poses, robot states, and the episode
//! commands the matcher accepted, each at its log time. The recording's layout is the
//! recorder's ([`crate::recorder`]): a frame's clouds, calibrations, camera poses and anchors
//! come before its `/scene_frame` record, which closes it.

use std::{ops::ControlFlow, path::Path};

use anyhow::{Context as _, bail, ensure};
use foxglove::{
    Decode,
    messages::{
        CameraCalibration, FrameTransforms, PointCloud, Timestamp,
        packed_element_field::NumericType,
    },
};
use matching_client::DemoFrame;
use matching_ipc_schema::{CameraInfo, CloudPoint, MAX_CAMERAS, NO_ANCHOR};
use matching_sim::dataset::mcap_read::BoundedMessages;

use crate::{
    recorder::{EpisodeEvent, MeasuredArm, part_path},
    scene_messages::{ANCHORS_TOPIC, CapturedFrame, SCENE_FRAME_TOPIC, TF_TOPIC},
};

/// One thing the recording holds for a replay.
#[derive(Debug, Clone)]
pub enum Event {
    /// A scene frame; its `stamp_nanos` is its capture time, Unix nanoseconds.
    Frame(DemoFrame),
    /// A robot state.
    State(MeasuredArm),
    /// An episode command the matcher accepted.
    Episode(EpisodeEvent),
}

impl Event {
    /// When it happened at its source, Unix nanoseconds: a frame's or state's capture, an
    /// episode command's sending (not when the recorder logged it, which lags under load).
    pub fn source_time(&self) -> u64 {
        match self {
            Event::Frame(frame) => frame.stamp_nanos,
            Event::State(state) => state.capture_unix_nanos,
            Event::Episode(episode) => episode.sent_unix_nanos,
        }
    }
}

/// The replay's clock: where each recorded event falls on the replaying host's monotonic
/// clock. At the recorded pace an event is due as long after the replay's start as it happened
/// after the recording's first event, at its source ([`Event::source_time`]), and is stamped
/// with that time: a frame is published as its camera published it, its spacing kept to the
/// nanosecond. As fast as possible, everything is due at once and stamped when published.
#[derive(Debug, Clone, Copy)]
pub struct ReplayClock {
    /// The replay's start, monotonic nanoseconds.
    started: u64,
    /// The recording's first source time, Unix nanoseconds (set by the first [`Self::due`]).
    first: Option<u64>,
    /// `capture.pace = "fastest"`.
    fastest: bool,
}

impl ReplayClock {
    /// A replay starting at `started` (monotonic nanoseconds).
    pub fn new(started: u64, fastest: bool) -> Self {
        Self {
            started,
            first: None,
            fastest,
        }
    }

    /// When an event of source time `at` (Unix nanoseconds) is due, monotonic nanoseconds.
    pub fn due(&mut self, at: u64) -> u64 {
        let first = *self.first.get_or_insert(at);
        if self.fastest {
            0
        } else {
            self.monotonic(at, first)
        }
    }

    /// The stamp of an event of source time `at`, published at `now` (monotonic nanoseconds).
    pub fn stamp(&self, at: u64, now: u64) -> u64 {
        match self.first {
            Some(first) if !self.fastest => self.monotonic(at, first),
            _ => now,
        }
    }

    fn monotonic(&self, unix: u64, first: u64) -> u64 {
        (i128::from(self.started) + i128::from(unix) - i128::from(first)).max(0) as u64
    }
}

/// What a camera's recorded messages say of it so far.
#[derive(Debug, Clone, Default)]
struct CameraTrack {
    /// Width, height, `[fx, fy, cx, cy]` of its latest calibration.
    calibration: Option<(u32, u32, [f32; 4])>,
    /// Its latest `world_from_camera` in `/tf`.
    pose: Option<[f32; 7]>,
    /// Its latest cloud: capture time (Unix nanoseconds) and points.
    cloud: Option<(u64, Vec<CloudPoint>)>,
}

/// Rebuilds scene frames, robot states and episode commands from a recording's (or a
/// demo's) messages, taken in their order.
#[derive(Debug)]
pub struct FrameAssembler {
    cameras: Vec<CameraTrack>,
    /// The latest anchors cloud: capture time and points.
    anchors: Option<(u64, Vec<CloudPoint>)>,
}

impl Default for FrameAssembler {
    fn default() -> Self {
        Self {
            cameras: vec![CameraTrack::default(); MAX_CAMERAS],
            anchors: None,
        }
    }
}

/// Calls `on` with each event of the recording `file` (its later parts included), in the order
/// they were logged, until `on` breaks or the recording ends. A message that
/// does not decode, or a frame whose parts are missing, ends the reading with an error naming
/// the part, the topic and the log time.
pub fn read_recording(
    file: &Path,
    mut on: impl FnMut(Event) -> anyhow::Result<ControlFlow<()>>,
) -> anyhow::Result<()> {
    let mut assembler = FrameAssembler::default();
    for part in 0.. {
        let path = part_path(file, part);
        if part > 0 && !path.exists() {
            return Ok(());
        }
        let opened = std::fs::File::open(&path)
            .with_context(|| format!("opening the recording {}", path.display()))?;
        // SAFETY: the map is read only; a recording is not written while it is replayed (a
        // file truncated meanwhile would fault the reader, as with any mapped file).
        #[allow(unsafe_code)]
        let bytes = unsafe { memmap2::Mmap::map(&opened) }
            .with_context(|| format!("mapping the recording {}", path.display()))?;
        for message in BoundedMessages::new(&bytes) {
            let message = message.with_context(|| format!("reading {}", path.display()))?;
            let event = assembler
                .message(&message.topic, &message.data)
                .with_context(|| {
                    format!(
                        "{}: {} logged at {} ns",
                        path.display(),
                        message.topic,
                        message.log_time
                    )
                })?;
            if let Some(event) = event
                && on(event)?.is_break()
            {
                return Ok(());
            }
        }
    }
    Ok(())
}

impl FrameAssembler {
    /// Takes in one message (`topic`, its bytes); the event it completes, if any. A message of
    /// a topic it does not read is ignored.
    pub fn message(&mut self, topic: &str, data: &[u8]) -> anyhow::Result<Option<Event>> {
        if let Some((camera, what)) = camera_topic(topic) {
            let track = &mut self.cameras[camera];
            match what {
                "calibration" => {
                    let c = CameraCalibration::decode(data)?;
                    ensure!(c.k.len() == 9, "a calibration's k has {} values", c.k.len());
                    let k = [c.k[0], c.k[4], c.k[2], c.k[5]].map(|v| v as f32);
                    track.calibration = Some((c.width, c.height, k));
                }
                "points" => {
                    let cloud = PointCloud::decode(data)?;
                    track.cloud = Some((nanos(cloud.timestamp), decode_points(&cloud)?));
                }
                _ => {}
            }
            return Ok(None);
        }
        match topic {
            TF_TOPIC => {
                for t in FrameTransforms::decode(data)?.transforms {
                    let Some(camera) = t
                        .child_frame_id
                        .strip_prefix("camera_")
                        .and_then(|c| c.parse::<usize>().ok())
                        .filter(|&c| c < MAX_CAMERAS)
                    else {
                        continue;
                    };
                    let (Some(p), Some(q)) = (t.translation, t.rotation) else {
                        bail!("camera_{camera}'s transform has no translation or rotation");
                    };
                    self.cameras[camera].pose =
                        Some([p.x, p.y, p.z, q.x, q.y, q.z, q.w].map(|v| v as f32));
                }
                Ok(None)
            }
            ANCHORS_TOPIC => {
                let cloud = PointCloud::decode(data)?;
                self.anchors = Some((nanos(cloud.timestamp), decode_points(&cloud)?));
                Ok(None)
            }
            SCENE_FRAME_TOPIC => Ok(Some(Event::Frame(
                self.frame(&serde_json::from_slice(data)?)?,
            ))),
            "/robot_state" => Ok(Some(Event::State(serde_json::from_slice(data)?))),
            "/episode" => Ok(Some(Event::Episode(serde_json::from_slice(data)?))),
            _ => Ok(None),
        }
    }

    /// The frame that `record` closes, from the clouds, calibrations and poses before it.
    fn frame(&mut self, record: &CapturedFrame) -> anyhow::Result<DemoFrame> {
        let at = record.capture_unix_nanos;
        let count = record.cameras as usize;
        ensure!(
            count <= MAX_CAMERAS,
            "{count} cameras (at most {MAX_CAMERAS})"
        );
        let mut cameras = Vec::with_capacity(count);
        let mut points = Vec::new();
        for (c, track) in self.cameras[..count].iter_mut().enumerate() {
            let (width, height, k) = track
                .calibration
                .with_context(|| format!("camera_{c} has no calibration before the frame"))?;
            let world_from_camera = track
                .pose
                .with_context(|| format!("camera_{c} has no transform in /tf before the frame"))?;
            let cloud = match track.cloud.take() {
                Some((stamp, cloud)) if stamp == at => cloud,
                _ => bail!("camera_{c} has no cloud captured with the frame ({at} ns)"),
            };
            ensure!(
                cloud.len() == width as usize * height as usize,
                "camera_{c}'s cloud has {} points where its {width}×{height} image has {} \
                 (a recording from before the clouds were organized cannot be replayed)",
                cloud.len(),
                width as usize * height as usize
            );
            cameras.push(CameraInfo {
                width,
                height,
                k,
                world_from_camera,
                first_point: points.len() as u32,
            });
            points.extend(cloud);
        }
        let anchors = match self.anchors.take() {
            Some((stamp, anchors)) if stamp == at => anchors,
            _ => Vec::new(),
        };
        let anchor_points = anchors.len() as u32;
        points.extend(anchors);
        Ok(DemoFrame {
            stamp_nanos: at,
            world_from_gripper: record.world_from_gripper,
            gripper_closed: record.gripper_closed,
            cameras,
            points,
            anchor_points,
        })
    }
}

/// `/camera_N/<what>` as (N, what).
fn camera_topic(topic: &str) -> Option<(usize, &str)> {
    let (camera, what) = topic.strip_prefix("/camera_")?.split_once('/')?;
    let camera = camera.parse::<usize>().ok().filter(|&c| c < MAX_CAMERAS)?;
    Some((camera, what))
}

fn nanos(stamp: Option<Timestamp>) -> u64 {
    stamp.map_or(0, |t| {
        u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec())
    })
}

/// The points of a cloud in the recorder's labelled layout
/// ([`crate::scene_messages::LABELLED_POINT_STRIDE`]), read by its declared fields: `x`, `y`, `z`
/// (f32; a non-finite one marks a pixel without depth), `red`, `green`, `blue` (u8) and, where
/// present, `object_id`, `part_id` (u8) and `anchor` (u32; absent: no anchor).
pub fn decode_points(cloud: &PointCloud) -> anyhow::Result<Vec<CloudPoint>> {
    let stride = cloud.point_stride as usize;
    let field = |name: &str, kind: NumericType, size: usize| -> anyhow::Result<Option<usize>> {
        let Some(f) = cloud.fields.iter().find(|f| f.name == name) else {
            return Ok(None);
        };
        ensure!(
            f.r#type == kind as i32,
            "field {name} is of type {}, not {kind:?}",
            f.r#type
        );
        let offset = f.offset as usize;
        ensure!(
            offset + size <= stride,
            "field {name} at byte {offset} does not fit a point of {stride} bytes"
        );
        Ok(Some(offset))
    };
    let needed = |name: &str, kind: NumericType, size: usize| {
        field(name, kind, size)?.with_context(|| format!("the cloud has no field {name}"))
    };
    let xyz = [
        needed("x", NumericType::Float32, 4)?,
        needed("y", NumericType::Float32, 4)?,
        needed("z", NumericType::Float32, 4)?,
    ];
    let rgb = [
        needed("red", NumericType::Uint8, 1)?,
        needed("green", NumericType::Uint8, 1)?,
        needed("blue", NumericType::Uint8, 1)?,
    ];
    let object = field("object_id", NumericType::Uint8, 1)?;
    let part = field("part_id", NumericType::Uint8, 1)?;
    let anchor = field("anchor", NumericType::Uint32, 4)?;
    ensure!(
        stride > 0 && cloud.data.len().is_multiple_of(stride),
        "{} bytes of points are not whole points of {stride} bytes",
        cloud.data.len()
    );
    let f32_at = |p: &[u8], o: usize| f32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    Ok(cloud
        .data
        .chunks_exact(stride)
        .map(|p| {
            let position = xyz.map(|o| f32_at(p, o));
            let valid = position.iter().all(|v| v.is_finite());
            CloudPoint {
                position_in_world: if valid { position } else { [0.0; 3] },
                rgb: rgb.map(|o| p[o]),
                valid: u8::from(valid),
                object_id: object.map_or(0, |o| p[o]),
                part_id: part.map_or(0, |o| p[o]),
                reserved: [0; 2],
                anchor: anchor.map_or(NO_ANCHOR, |o| {
                    u32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]])
                }),
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::scene_messages::labelled_cloud;

    fn point(i: u8, valid: bool) -> CloudPoint {
        CloudPoint {
            position_in_world: [f32::from(i) * 0.01, -0.5, 0.25],
            rgb: [i, 2 * i, 3],
            valid: u8::from(valid),
            object_id: i % 4,
            part_id: i % 3,
            reserved: [0; 2],
            anchor: if i.is_multiple_of(2) {
                u32::from(i)
            } else {
                NO_ANCHOR
            },
        }
    }

    #[test]
    fn the_replay_keeps_the_sources_spacing_or_plays_at_once() {
        let mut clock = ReplayClock::new(1_000, false);
        // Events at 5 000 and 5 400 (Unix) at their source.
        assert_eq!(clock.due(5_000), 1_000);
        assert_eq!(clock.due(5_400), 1_400);
        // Stamped with their source time on this clock, however late they go out.
        assert_eq!(clock.stamp(5_400, 1_900), 1_400);
        // Before the first event nothing maps yet: stamped when published.
        let mut early = ReplayClock::new(10, false);
        assert_eq!(early.stamp(0, 99), 99);
        // An event further back than the replay's start goes to 0, not round.
        early.due(5_000);
        assert_eq!(early.stamp(100, 99), 0);
        let mut fastest = ReplayClock::new(1_000, true);
        assert_eq!(fastest.due(5_000), 0);
        assert_eq!(fastest.due(9_000), 0);
        assert_eq!(fastest.stamp(5_100, 7_777), 7_777);
    }

    #[test]
    fn the_labelled_layout_reads_back_point_for_point_with_the_holes_in_place() {
        let points: Vec<CloudPoint> = (0..12).map(|i| point(i, i % 5 != 3)).collect();
        let cloud = labelled_cloud(Timestamp::new(1, 2), points.iter());
        let mut bytes = Vec::new();
        foxglove::Encode::encode(&cloud, &mut bytes).unwrap();
        let back = decode_points(&PointCloud::decode(&bytes[..]).unwrap()).unwrap();
        assert_eq!(back.len(), points.len());
        for (a, b) in points.iter().zip(&back) {
            if a.valid == 1 {
                assert_eq!(a, b);
            } else {
                // A hole keeps its place, colour and labels; it has no position.
                assert_eq!(b.valid, 0);
                assert_eq!(
                    (b.rgb, b.object_id, b.anchor),
                    (a.rgb, a.object_id, a.anchor)
                );
            }
        }
    }

    #[test]
    fn a_cloud_without_positions_or_with_a_field_outside_its_points_is_refused() {
        let mut cloud = labelled_cloud(Timestamp::new(0, 0), [point(1, true)].iter());
        cloud.fields.retain(|f| f.name != "z");
        let refused = decode_points(&cloud).unwrap_err().to_string();
        assert!(refused.contains("no field z"), "{refused}");
        let mut cloud = labelled_cloud(Timestamp::new(0, 0), [point(1, true)].iter());
        cloud.point_stride = 16;
        let refused = decode_points(&cloud).unwrap_err().to_string();
        assert!(refused.contains("does not fit"), "{refused}");
    }

    #[test]
    fn a_frame_is_rebuilt_from_its_cameras_messages_and_refused_without_them() {
        let mut assembler = FrameAssembler::default();
        let at = 5_000_000_123u64;
        let record = CapturedFrame {
            capture_unix_nanos: at,
            cameras: 1,
            world_from_gripper: [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0],
            gripper_closed: true,
        };
        // No calibration yet.
        let refused = assembler.frame(&record).unwrap_err().to_string();
        assert!(refused.contains("camera_0 has no calibration"), "{refused}");
        let track = &mut assembler.cameras[0];
        track.calibration = Some((2, 2, [100.0, 100.0, 1.0, 1.0]));
        track.pose = Some([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        track.cloud = Some((at, (0..4).map(|i| point(i, true)).collect()));
        assembler.anchors = Some((at, vec![point(8, true)]));
        let frame = assembler.frame(&record).unwrap();
        assert_eq!(frame.stamp_nanos, at);
        assert!(frame.gripper_closed);
        assert_eq!(frame.cameras.len(), 1);
        assert_eq!(
            (frame.cameras[0].width, frame.cameras[0].first_point),
            (2, 0)
        );
        assert_eq!((frame.points.len(), frame.anchor_points), (5, 1));
        // The cloud was used up: the next frame needs its own.
        let refused = assembler.frame(&record).unwrap_err().to_string();
        assert!(
            refused.contains("no cloud captured with the frame"),
            "{refused}"
        );
        // A cloud of another size than its image.
        assembler.cameras[0].cloud = Some((at, vec![point(0, true)]));
        let refused = assembler.frame(&record).unwrap_err().to_string();
        assert!(refused.contains("cannot be replayed"), "{refused}");
    }
}
