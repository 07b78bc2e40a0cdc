//! Looking at a task-set file: a text summary and a PNG of one trajectory (the fused point cloud of
//! one frame seen from a camera, the visible anchors, the gripper path and its keypoints).

use std::{fmt::Write as _, path::Path};

use glamx::Vec3;
use matching_geometry::{gripper::gripper_keypoints_in, pose::pose_from_array};

use crate::{SimError, dataset::TaskSetFile, render::Camera};

/// A human-readable summary of a task-set file.
pub fn summary(file: &TaskSetFile) -> String {
    let s = &file.set;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "task set {} (seed {}, split {:?}): {}",
        s.set_index, s.dataset_seed, s.split, s.family
    );
    for (i, o) in s.objects.iter().enumerate() {
        let joint = o
            .joint
            .as_ref()
            .map(|j| format!(", {} joint [{:.2}, {:.2}]", j.kind, j.lower, j.upper))
            .unwrap_or_default();
        let _ = writeln!(
            out,
            "  object {i}: {} #{} ({} parts: {}{joint}), {} anchors",
            o.category,
            o.instance_id,
            o.parts.len(),
            o.parts.join(", "),
            o.anchors.len()
        );
    }
    let cams: Vec<String> = s
        .cameras
        .iter()
        .map(|c| format!("{} {}x{}", c.name, c.width, c.height))
        .collect();
    let _ = writeln!(out, "  cameras: {}", cams.join(", "));
    for t in &file.trajectories {
        let frames: Vec<_> = file
            .frames
            .iter()
            .filter(|f| f.realisation == t.realisation)
            .collect();
        let (mut visible, mut total) = (0usize, 0usize);
        for f in &frames {
            for a in &f.anchors {
                visible += a.visible.iter().filter(|v| **v).count();
                total += a.visible.len();
            }
        }
        let _ = writeln!(
            out,
            "  realisation {}: {} steps, {} waypoints, {} frames, anchors visible {:.1} %, success start/end {}/{}",
            t.realisation,
            t.steps.len(),
            t.waypoints.len(),
            frames.len(),
            100.0 * visible as f64 / total.max(1) as f64,
            t.success_at_start,
            t.success_at_end
        );
    }
    out
}

struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    depth: Vec<f32>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![32; (width * height * 3) as usize],
            depth: vec![f32::INFINITY; (width * height) as usize],
        }
    }

    fn dot(&mut self, x: f32, y: f32, depth: f32, radius: i32, color: [u8; 3], depth_test: bool) {
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                let (px, py) = (x as i32 + dx, y as i32 + dy);
                if px < 0 || py < 0 || px >= self.width as i32 || py >= self.height as i32 {
                    continue;
                }
                let i = (py as u32 * self.width + px as u32) as usize;
                if depth_test && depth > self.depth[i] {
                    continue;
                }
                self.depth[i] = depth;
                self.rgb[3 * i..3 * i + 3].copy_from_slice(&color);
            }
        }
    }

    fn write_png(&self, path: &Path) -> Result<(), SimError> {
        let file = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let png_err = |source| SimError::Png {
            path: path.to_path_buf(),
            source,
        };
        let mut writer = encoder.write_header().map_err(png_err)?;
        writer.write_image_data(&self.rgb).map_err(png_err)?;
        writer.finish().map_err(png_err)
    }
}

/// Writes a PNG of realisation `realisation` seen from the set's first camera at `scale` times its
/// resolution: the fused cloud of its rendered frame `frame` (all cameras), that frame's visible
/// anchors (green), the gripper's path (red, magenta where closed) and its keypoints at every
/// rendered frame (yellow).
pub fn trajectory_png(
    file: &TaskSetFile,
    realisation: u32,
    frame: usize,
    scale: u32,
    path: &Path,
) -> Result<(), SimError> {
    let cameras = file.cameras();
    let bad = |reason: String| SimError::InvalidArgument {
        name: "--realisation",
        value: realisation.to_string(),
        reason,
    };
    let trajectory = file
        .trajectories
        .iter()
        .find(|t| t.realisation == realisation)
        .ok_or_else(|| {
            bad(format!(
                "the file has {} realisations",
                file.trajectories.len()
            ))
        })?;
    let frames: Vec<_> = file
        .frames
        .iter()
        .filter(|f| f.realisation == realisation)
        .collect();
    let view_camera = cameras
        .first()
        .ok_or_else(|| bad("the file has no camera".into()))?;
    let mut k = view_camera.intrinsics;
    let scale = scale.clamp(1, 8);
    (k.width, k.height, k.fx, k.fy, k.cx, k.cy) = (
        k.width * scale,
        k.height * scale,
        k.fx * scale as f32,
        k.fy * scale as f32,
        k.cx * scale as f32,
        k.cy * scale as f32,
    );
    let eye = Camera {
        intrinsics: k,
        ..view_camera.clone()
    };
    let mut canvas = Canvas::new(k.width, k.height);
    let project = |p: Vec3| {
        let c = eye.world_from_camera.inverse() * p;
        eye.intrinsics.project(c).map(|(u, v)| (u, v, c.z))
    };
    let shown = frames.get(frame).ok_or_else(|| SimError::InvalidArgument {
        name: "--frame",
        value: frame.to_string(),
        reason: format!(
            "realisation {realisation} has {} rendered frames",
            frames.len()
        ),
    })?;
    {
        let frame = shown;
        for (camera, view) in cameras.iter().zip(&frame.views) {
            for i in 0..view.view.depth_m.len() {
                if let Some((u, v, d)) = view.view.point_in_world(camera, i).and_then(project) {
                    canvas.dot(u, v, d, (scale as i32 - 1) / 2 + 1, view.view.rgb[i], true);
                }
            }
        }
        for anchors in &frame.anchors {
            for (p, visible) in anchors.anchor_in_world.iter().zip(&anchors.visible) {
                if let Some((u, v, d)) = visible.then(|| project(Vec3::from_array(*p))).flatten() {
                    canvas.dot(u, v, d - 0.002, 0, [40, 230, 60], true);
                }
            }
        }
    }
    for step in &trajectory.steps {
        let pose = pose_from_array(&step.world_from_gripper);
        if let Some((u, v, _)) = project(pose.translation) {
            let color = if step.closed {
                [255, 60, 200]
            } else {
                [255, 40, 40]
            };
            canvas.dot(u, v, 0.0, 1, color, false);
        }
    }
    for frame in &frames {
        for p in gripper_keypoints_in(&pose_from_array(&frame.world_from_gripper)) {
            if let Some((u, v, _)) = project(p) {
                canvas.dot(u, v, 0.0, 2, [255, 220, 0], false);
            }
        }
    }
    canvas.write_png(path)
}
