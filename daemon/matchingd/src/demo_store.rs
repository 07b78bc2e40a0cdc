//! The matcher's demo store: one MCAP file per demo, written frame by frame as frames arrive,
//! finished and fsynced (file and folder) before the last frame is acknowledged, and read back at
//! start-up so no acknowledged demo is ever lost.
//!
//! A demo is written as a recording's scene frames are ([`crate::scene_messages`]): Foxglove's
//! well-known schemas (per camera `/camera_N/calibration`, `/camera_N/image`, an organized
//! `/camera_N/points`; `/tf`; `/ground_truth/anchors`; the `/scene_frame` record closing each
//! frame), log times on the wall clock, so the file opens in Foxglove as it is, and the capture
//! role can play it. A frame's capture stamp is kept on the wall clock (its monotonic stamp
//! moved by the writer's offset).
//!
//! Demos persisted before that (format 1) still load: topic `/demo/frame`, schema
//! `matchingd/DemoFrameV1`, encoding `x-matchingd-demo-frame-v1`, little-endian `stamp_nanos
//! u64, world_from_gripper f32×7, gripper_closed u8, camera_count u32, per camera (width u32,
//! height u32, k f32×4, world_from_camera f32×7, first_point u32), anchor_points u32, point_count
//! u32, per point (position f32×3, rgb u8×3, valid u8, object_id u8, part_id u8, anchor u32)`
//! ([`decode`]; [`encode`] writes it for the tests and the fuzzer's seeds).

use std::{
    collections::BTreeMap,
    fs::File,
    io::BufWriter,
    path::{Path, PathBuf},
    time::Instant,
};

use anyhow::{Context, bail};
use matching_client::DemoFrame;
use matching_ipc_schema::{CameraInfo, CloudPoint};

use crate::{
    replay::{Event, FrameAssembler},
    scene_messages::{
        ANCHORS_TOPIC, SCENE_FRAME_TOPIC, TF_TOPIC, WallClock, camera_topic, frame_messages,
    },
};

const TOPIC: &str = "/demo/frame";
#[cfg(test)]
const SCHEMA: &str = "matchingd/DemoFrameV1";
#[cfg(test)]
const ENCODING: &str = "x-matchingd-demo-frame-v1";

/// Encodes one demo frame in format 1 (the files of older daemons).
pub fn encode(frame: &DemoFrame) -> Vec<u8> {
    let mut out = Vec::with_capacity(64 + frame.points.len() * 24);
    let f32s = |out: &mut Vec<u8>, v: &[f32]| {
        v.iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()))
    };
    out.extend_from_slice(&frame.stamp_nanos.to_le_bytes());
    f32s(&mut out, &frame.world_from_gripper);
    out.push(u8::from(frame.gripper_closed));
    out.extend_from_slice(&(frame.cameras.len() as u32).to_le_bytes());
    for c in &frame.cameras {
        out.extend_from_slice(&c.width.to_le_bytes());
        out.extend_from_slice(&c.height.to_le_bytes());
        f32s(&mut out, &c.k);
        f32s(&mut out, &c.world_from_camera);
        out.extend_from_slice(&c.first_point.to_le_bytes());
    }
    out.extend_from_slice(&frame.anchor_points.to_le_bytes());
    out.extend_from_slice(&(frame.points.len() as u32).to_le_bytes());
    for p in &frame.points {
        f32s(&mut out, &p.position_in_world);
        out.extend_from_slice(&p.rgb);
        out.extend_from_slice(&[p.valid, p.object_id, p.part_id]);
        out.extend_from_slice(&p.anchor.to_le_bytes());
    }
    out
}

struct Cursor<'a>(&'a [u8]);

impl Cursor<'_> {
    fn take<const N: usize>(&mut self) -> anyhow::Result<[u8; N]> {
        if self.0.len() < N {
            bail!("demo frame record truncated");
        }
        let mut a = [0u8; N];
        a.copy_from_slice(&self.0[..N]);
        self.0 = &self.0[N..];
        Ok(a)
    }
    fn u32(&mut self) -> anyhow::Result<u32> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn f32s<const N: usize>(&mut self) -> anyhow::Result<[f32; N]> {
        let mut a = [0.0; N];
        for x in &mut a {
            *x = f32::from_le_bytes(self.take()?);
        }
        Ok(a)
    }
}

/// Decodes one demo frame.
pub fn decode(bytes: &[u8]) -> anyhow::Result<DemoFrame> {
    let mut c = Cursor(bytes);
    let stamp_nanos = u64::from_le_bytes(c.take()?);
    let world_from_gripper = c.f32s::<7>()?;
    let gripper_closed = c.take::<1>()?[0] != 0;
    let cameras = (0..c.u32()?.min(64))
        .map(|_| {
            Ok(CameraInfo {
                width: c.u32()?,
                height: c.u32()?,
                k: c.f32s()?,
                world_from_camera: c.f32s()?,
                first_point: c.u32()?,
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let anchor_points = c.u32()?;
    let count = c.u32()? as usize;
    if count > c.0.len() / 22 + 1 {
        bail!(
            "demo frame record claims {count} points in {} bytes",
            c.0.len()
        );
    }
    let mut points = Vec::with_capacity(count);
    for _ in 0..count {
        let position_in_world = c.f32s()?;
        let rgb = c.take::<3>()?;
        let [valid, object_id, part_id] = c.take::<3>()?;
        let anchor = c.u32()?;
        points.push(CloudPoint {
            position_in_world,
            rgb,
            valid,
            object_id,
            part_id,
            reserved: [0; 2],
            anchor,
        });
    }
    Ok(DemoFrame {
        stamp_nanos,
        world_from_gripper,
        gripper_closed,
        cameras,
        points,
        anchor_points,
    })
}

/// A demo being received.
pub struct DemoWriter {
    partial: PathBuf,
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    /// Channel ids by topic, schema ids by name.
    channels: BTreeMap<String, u16>,
    schemas: BTreeMap<String, u16>,
    /// Each camera's pose as last written to `/tf`.
    camera_poses: Vec<Option<[f32; 7]>>,
    /// The frames' monotonic stamps on the wall clock (its offset when the demo started).
    wall: WallClock,
    /// The last log time written (log times never go backwards).
    last_log: u64,
    messages: u32,
}

/// The file of demo `demo_id` under `dir`.
pub fn demo_path(dir: &Path, demo_id: u64) -> PathBuf {
    dir.join(format!("demo-{demo_id:010}.mcap"))
}

impl DemoWriter {
    /// Starts demo `demo_id` in `dir` (its partial file removed again when that fails: a full
    /// disk leaves nothing behind).
    pub fn create(dir: &Path, demo_id: u64) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the demo folder {}", dir.display()))?;
        let path = demo_path(dir, demo_id);
        let partial = path.with_extension("mcap.partial");
        Self::start(path, partial.clone()).inspect_err(|_| remove_partial(&partial))
    }

    fn start(path: PathBuf, partial: PathBuf) -> anyhow::Result<Self> {
        let file =
            File::create(&partial).with_context(|| format!("creating {}", partial.display()))?;
        // Single-threaded zstd: the multithreaded default (a worker per physical core) costs
        // each upload ~50 MB of contexts and job buffers and new worker threads, whose freed
        // memory stayed in the matcher's resident set (heaptrack: flat live heap, growing RSS).
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .profile("matchingd")
            .create(BufWriter::new(file))
            .with_context(|| format!("starting {}", partial.display()))?;
        Ok(Self {
            partial,
            path,
            writer,
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            camera_poses: vec![None; matching_ipc_schema::MAX_CAMERAS],
            wall: WallClock::now(),
            last_log: 0,
            messages: 0,
        })
    }

    /// Writes `message` on `topic` (its channel and schema added on first use).
    fn write<T: foxglove::Encode>(
        &mut self,
        topic: &str,
        message: &T,
        log_time: u64,
    ) -> anyhow::Result<()> {
        let channel = match self.channels.get(topic) {
            Some(&channel) => channel,
            None => {
                let schema = match T::get_schema() {
                    Some(s) => match self.schemas.get(&s.name) {
                        Some(&id) => id,
                        None => {
                            let id = self.writer.add_schema(&s.name, &s.encoding, &s.data)?;
                            self.schemas.insert(s.name, id);
                            id
                        }
                    },
                    None => 0,
                };
                let channel = self.writer.add_channel(
                    schema,
                    topic,
                    &T::get_message_encoding(),
                    &BTreeMap::new(),
                )?;
                self.channels.insert(topic.to_owned(), channel);
                channel
            }
        };
        let mut data = Vec::with_capacity(message.encoded_len().unwrap_or(4096));
        message
            .encode(&mut data)
            .map_err(|e| anyhow::anyhow!("encoding {topic}: {e}"))?;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.messages,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, &data)
            .with_context(|| format!("writing {}", self.partial.display()))?;
        self.messages += 1;
        Ok(())
    }

    /// Appends a frame.
    pub fn append(&mut self, frame: &DemoFrame) -> anyhow::Result<()> {
        let capture = self.wall.unix(frame.stamp_nanos);
        let log = capture.max(self.last_log);
        self.last_log = log;
        let m = frame_messages(
            capture,
            &frame.cameras,
            &frame.points,
            frame.anchor_points as usize,
            (frame.world_from_gripper, frame.gripper_closed),
            &mut self.camera_poses,
        );
        anyhow::ensure!(
            m.cameras.len() == frame.cameras.len(),
            "a demo frame's camera {} has fewer points than its image",
            m.cameras.len()
        );
        for (c, (calibration, image, cloud)) in m.cameras.iter().enumerate() {
            self.write(&camera_topic(c, "calibration"), calibration, log)?;
            self.write(&camera_topic(c, "image"), image, log)?;
            self.write(&camera_topic(c, "points"), cloud, log)?;
        }
        if let Some(moved) = &m.moved {
            self.write(TF_TOPIC, moved, log)?;
        }
        self.write(ANCHORS_TOPIC, &m.anchors, log)?;
        self.write(SCENE_FRAME_TOPIC, &m.frame, log)
    }

    /// Gives the demo up: closes and removes its partial file.
    pub fn abandon(self) {
        drop(self.writer);
        remove_partial(&self.partial);
    }

    /// Finishes the file, fsyncs it, renames it to its final name and fsyncs the folder; on a
    /// failure (a full disk) the partial file is removed.
    pub fn finish(self) -> anyhow::Result<PathBuf> {
        let partial = self.partial.clone();
        self.complete().inspect_err(|_| remove_partial(&partial))
    }

    fn complete(mut self) -> anyhow::Result<PathBuf> {
        self.writer
            .finish()
            .with_context(|| format!("finishing {}", self.partial.display()))?;
        let file = self
            .writer
            .into_inner()
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("flushing {}", self.partial.display()))?;
        file.sync_all()
            .with_context(|| format!("fsync {}", self.partial.display()))?;
        std::fs::rename(&self.partial, &self.path)
            .with_context(|| format!("renaming to {}", self.path.display()))?;
        if let Some(dir) = self.path.parent() {
            File::open(dir)
                .and_then(|d| d.sync_all())
                .with_context(|| format!("fsync {}", dir.display()))?;
        }
        Ok(self.path)
    }
}

/// The limits on demos being uploaded (`[matcher]` `max-uploads`, `max-demo-frames`,
/// `upload-timeout-s`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UploadLimits {
    /// Demos uploading at once; a further one abandons the one that has waited longest.
    pub max_uploads: usize,
    /// Frames in one demo; a frame past it abandons the upload.
    pub max_frames: usize,
    /// An upload without a new frame for this long is abandoned.
    pub timeout: std::time::Duration,
}

impl Default for UploadLimits {
    fn default() -> Self {
        Self {
            max_uploads: 4,
            max_frames: 1_000,
            timeout: std::time::Duration::from_secs(60),
        }
    }
}

/// Why a demo frame was not stored.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    /// The demo has more frames than [`UploadLimits::max_frames`]: its upload is abandoned.
    #[error(
        "demo {demo_id} has more than {max_frames} frames (matcher.max-demo-frames): upload abandoned"
    )]
    TooManyFrames {
        /// The demo.
        demo_id: u64,
        /// The limit.
        max_frames: usize,
    },
    /// A frame other than 0 of a demo that is not uploading.
    #[error("frame {index} of demo {demo_id} before its frame 0")]
    NotStarted {
        /// The demo.
        demo_id: u64,
        /// The frame.
        index: u32,
    },
    /// The demo's file could not be written.
    #[error(transparent)]
    Storage(#[from] anyhow::Error),
}

/// One demo being uploaded: its file, its frames so far, when its last frame came.
struct Upload {
    writer: DemoWriter,
    frames: Vec<DemoFrame>,
    last_frame: Instant,
}

/// Demos being uploaded, each one's file written frame by frame beside its frames so far,
/// within [`UploadLimits`]: an upload is abandoned (its partial file removed) when it passes
/// the frame limit or its timeout, so a client that gives up mid-demo, or sends without end,
/// costs neither memory nor disk beyond the limits.
#[derive(Default)]
pub struct DemoUploads {
    uploads: BTreeMap<u64, Upload>,
    limits: UploadLimits,
}

impl DemoUploads {
    /// No uploads yet, within `limits`.
    pub fn new(limits: UploadLimits) -> Self {
        Self {
            uploads: BTreeMap::new(),
            limits,
        }
    }

    /// Appends frame `index` of demo `demo_id` to its file under `dir` (frame 0 starts the demo
    /// over); on its `last` frame, persists the file and returns the whole demo.
    pub fn append(
        &mut self,
        dir: &Path,
        demo_id: u64,
        index: u32,
        last: bool,
        frame: DemoFrame,
    ) -> Result<Option<Vec<DemoFrame>>, UploadError> {
        if index == 0 {
            self.abandon(demo_id);
            while self.uploads.len() >= self.limits.max_uploads.max(1) {
                let Some(oldest) = self
                    .uploads
                    .iter()
                    .min_by_key(|(_, u)| u.last_frame)
                    .map(|(id, _)| *id)
                else {
                    break;
                };
                tracing::warn!(
                    demo = oldest,
                    max_uploads = self.limits.max_uploads,
                    "matcher: abandoning an unfinished demo upload (matcher.max-uploads at once)"
                );
                self.abandon(oldest);
            }
            self.uploads.insert(
                demo_id,
                Upload {
                    writer: DemoWriter::create(dir, demo_id)?,
                    frames: Vec::new(),
                    last_frame: Instant::now(),
                },
            );
        }
        let max_frames = self.limits.max_frames;
        let upload = self
            .uploads
            .get_mut(&demo_id)
            .ok_or(UploadError::NotStarted { demo_id, index })?;
        if upload.frames.len() >= max_frames {
            self.abandon(demo_id);
            return Err(UploadError::TooManyFrames {
                demo_id,
                max_frames,
            });
        }
        if let Err(e) = upload.writer.append(&frame) {
            // A frame that cannot be written ends the upload: its file and frames are dropped.
            self.abandon(demo_id);
            return Err(e.into());
        }
        upload.frames.push(frame);
        upload.last_frame = Instant::now();
        if !last {
            return Ok(None);
        }
        let upload = self
            .uploads
            .remove(&demo_id)
            .context("demo writer vanished")?;
        upload.writer.finish()?;
        Ok(Some(upload.frames))
    }

    /// Frames of demo `demo_id` received so far, while it is uploading.
    pub fn received(&self, demo_id: u64) -> Option<usize> {
        self.uploads.get(&demo_id).map(|u| u.frames.len())
    }

    /// Abandons every upload whose last frame came more than the timeout before `now`; returns
    /// how many.
    pub fn expire(&mut self, now: Instant) -> usize {
        let stale: Vec<u64> = self
            .uploads
            .iter()
            .filter(|(_, u)| now.saturating_duration_since(u.last_frame) > self.limits.timeout)
            .map(|(id, _)| *id)
            .collect();
        for id in &stale {
            tracing::warn!(demo = id, "matcher: abandoning a demo upload that stopped");
            self.abandon(*id);
        }
        stale.len()
    }

    /// Drops upload `demo_id` and its partial file.
    fn abandon(&mut self, demo_id: u64) {
        if let Some(upload) = self.uploads.remove(&demo_id) {
            upload.writer.abandon();
        }
    }
}

/// Removes an unfinished demo's file, logging why it could not.
fn remove_partial(partial: &Path) {
    if let Err(e) = std::fs::remove_file(partial)
        && e.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!("removing {}: {e}", partial.display());
    }
}

/// Removes the partial files of uploads a previous process left unfinished under `dir`; returns
/// how many.
pub fn remove_partials(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_str().is_some_and(|n| n.ends_with(".mcap.partial")))
        .filter(|p| std::fs::remove_file(p).is_ok())
        .count()
}

/// Reads a persisted demo (either format).
pub fn read_demo(path: &Path) -> anyhow::Result<Vec<DemoFrame>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    demo_from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))
}

/// The frames of a demo file's bytes (either format).
pub fn demo_from_bytes(bytes: &[u8]) -> anyhow::Result<Vec<DemoFrame>> {
    let mut frames = Vec::new();
    let mut scene = FrameAssembler::default();
    for message in matching_sim::dataset::mcap_read::BoundedMessages::new(bytes) {
        let message = message?;
        let what = || format!("{} (frame {})", message.topic, frames.len());
        if message.topic == TOPIC {
            frames.push(decode(&message.data).with_context(what)?);
        } else if let Some(Event::Frame(frame)) = scene
            .message(&message.topic, &message.data)
            .with_context(what)?
        {
            frames.push(frame);
        }
    }
    Ok(frames)
}

/// The persisted demos under `dir`, by id.
pub fn list_demos(dir: &Path) -> anyhow::Result<Vec<(u64, PathBuf)>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut demos = Vec::new();
    for entry in entries {
        let path = entry?.path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        if let Some(id) = name
            .strip_prefix("demo-")
            .and_then(|n| n.strip_suffix(".mcap"))
            .and_then(|n| n.parse().ok())
        {
            demos.push((id, path));
        }
    }
    demos.sort();
    Ok(demos)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_through_a_persisted_file() {
        let dir = tempfile::tempdir().unwrap();
        let frame = DemoFrame {
            stamp_nanos: 42,
            world_from_gripper: [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0],
            gripper_closed: true,
            cameras: vec![CameraInfo {
                width: 2,
                height: 1,
                k: [1.0, 2.0, 3.0, 4.0],
                world_from_camera: [0.0; 7],
                first_point: 0,
            }],
            points: vec![
                CloudPoint {
                    position_in_world: [1.0, 2.0, 3.0],
                    valid: 1,
                    object_id: 3,
                    anchor: 9,
                    ..CloudPoint::default()
                };
                3
            ],
            anchor_points: 1,
        };
        let mut writer = DemoWriter::create(dir.path(), 5).unwrap();
        writer.append(&frame).unwrap();
        writer.append(&frame).unwrap();
        assert!(
            list_demos(dir.path()).unwrap().is_empty(),
            "a partial demo is not listed"
        );
        let path = writer.finish().unwrap();
        assert_eq!(list_demos(dir.path()).unwrap(), vec![(5, path.clone())]);
        let back = read_demo(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].points, frame.points);
        assert_eq!(back[0].world_from_gripper, frame.world_from_gripper);
        assert_eq!(back[0].cameras[0].k, frame.cameras[0].k);
        assert_eq!(back[0].anchor_points, 1);
        // It opens in Foxglove: its channels are Foxglove's well-known schemas (and JSON).
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let schemas: BTreeMap<String, String> = summary
            .channels
            .values()
            .map(|c| {
                let schema = c.schema.as_ref().map_or("", |s| s.name.as_str());
                (c.topic.clone(), schema.to_owned())
            })
            .collect();
        assert_eq!(schemas["/camera_0/points"], "foxglove.PointCloud");
        assert_eq!(schemas["/camera_0/image"], "foxglove.RawImage");
        assert_eq!(
            schemas["/camera_0/calibration"],
            "foxglove.CameraCalibration"
        );
        assert_eq!(schemas["/tf"], "foxglove.FrameTransforms");
        assert!(!schemas.contains_key(TOPIC));
        assert!(decode(&encode(&frame)[..10]).is_err());
    }

    #[test]
    fn a_demo_persisted_in_format_1_still_loads() {
        let dir = tempfile::tempdir().unwrap();
        let frame = DemoFrame {
            stamp_nanos: 7,
            world_from_gripper: [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0],
            gripper_closed: false,
            cameras: vec![CameraInfo {
                width: 1,
                height: 2,
                k: [1.0, 2.0, 3.0, 4.0],
                world_from_camera: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                first_point: 0,
            }],
            points: vec![CloudPoint::default(); 2],
            anchor_points: 0,
        };
        let path = demo_path(dir.path(), 3);
        let mut writer = mcap::WriteOptions::new()
            .create(BufWriter::new(File::create(&path).unwrap()))
            .unwrap();
        let schema = writer.add_schema(SCHEMA, ENCODING, b"").unwrap();
        let channel = writer
            .add_channel(schema, TOPIC, ENCODING, &BTreeMap::new())
            .unwrap();
        for sequence in 0..2 {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence,
                log_time: 7,
                publish_time: 7,
            };
            writer
                .write_to_known_channel(&header, &encode(&frame))
                .unwrap();
        }
        writer.finish().unwrap();
        drop(writer);
        let back = read_demo(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].stamp_nanos, 7);
        assert_eq!(back[1].points, frame.points);
    }

    #[test]
    fn unfinished_uploads_are_capped_timed_out_and_their_files_removed() {
        let dir = tempfile::tempdir().unwrap();
        let frame = DemoFrame {
            stamp_nanos: 1,
            world_from_gripper: [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
            gripper_closed: false,
            cameras: Vec::new(),
            points: Vec::new(),
            anchor_points: 0,
        };
        let partials = || {
            std::fs::read_dir(dir.path())
                .unwrap()
                .filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .path()
                        .to_string_lossy()
                        .ends_with(".partial")
                })
                .count()
        };
        let limits = UploadLimits {
            max_frames: 3,
            ..UploadLimits::default()
        };
        let mut uploads = DemoUploads::new(limits);
        for id in 0..limits.max_uploads as u64 + 1 {
            assert!(
                uploads
                    .append(dir.path(), id, 0, false, frame.clone())
                    .unwrap()
                    .is_none()
            );
        }
        // The first, which waited longest, gave way to the last.
        assert_eq!(uploads.received(0), None);
        assert_eq!(partials(), limits.max_uploads);
        assert!(
            uploads
                .append(dir.path(), 0, 1, true, frame.clone())
                .is_err()
        );
        // A finished demo is persisted; stopped ones expire with their files.
        let done = uploads
            .append(dir.path(), 4, 1, true, frame.clone())
            .unwrap();
        assert_eq!(done.map(|f| f.len()), Some(2));
        assert_eq!(uploads.expire(Instant::now()), 0);
        let later = Instant::now() + limits.timeout + std::time::Duration::from_secs(1);
        assert_eq!(uploads.expire(later), limits.max_uploads - 1);
        assert_eq!(partials(), 0);
        assert_eq!(list_demos(dir.path()).unwrap().len(), 1);
        // A demo past the frame limit is refused and its upload abandoned.
        for index in 0..3 {
            assert!(
                uploads
                    .append(dir.path(), 7, index, false, frame.clone())
                    .unwrap()
                    .is_none()
            );
        }
        let refused = uploads
            .append(dir.path(), 7, 3, false, frame.clone())
            .unwrap_err();
        assert!(
            matches!(
                refused,
                UploadError::TooManyFrames {
                    demo_id: 7,
                    max_frames: 3
                }
            ),
            "{refused}"
        );
        assert!(refused.to_string().contains("matcher.max-demo-frames"));
        assert_eq!((uploads.received(7), partials()), (None, 0));
        // Orphans of an earlier process are removed at start.
        std::fs::write(dir.path().join("demo-0000000009.mcap.partial"), b"half").unwrap();
        assert_eq!(remove_partials(dir.path()), 1);
        assert_eq!(partials(), 0);
    }
}
