//! `matchingd hand-eye`: the hand–eye check of a camera calibration. It reads the scene frames the
//! running daemon's camera source publishes (each with the robot driver's gripper pose) and, per
//! camera, counts the points it sees inside the gripper's box and those spilling around it
//! ([`matching_correspond::segment::gripper_sightings`]): a camera whose calibrated pose is right
//! sees the gripper where the robot state puts it.

use std::time::{Duration, Instant};

use anyhow::Context;
use matching_client::services::{Services, ipc};
use matching_correspond::segment::{GripperSighting, SegmentConfig, gripper_sightings};
use matching_geometry::pose::Vec3;
use matching_ipc_schema::{CloudPoint, SceneFrameHeader, services as names};

use crate::{codec::scene_frame, config::Config};

/// How far around the gripper's box a point still counts as the gripper seen, metres.
pub const MARGIN_M: f32 = 0.05;
/// A camera that sees fewer gripper points than this (over all frames) cannot be checked.
pub const MIN_POINTS: usize = 30;
/// The share of the gripper's points inside its box a camera must reach.
pub const MIN_INSIDE_SHARE: f32 = 0.8;

/// One camera's sightings summed over frames.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraCheck {
    /// Points inside the gripper's box.
    pub inside: usize,
    /// Points around it.
    pub around: usize,
    /// Sum of the points' positions in the gripper frame, metres.
    sum: Vec3,
}

impl CameraCheck {
    /// Adds one frame's sighting.
    pub fn add(&mut self, s: &GripperSighting) {
        let n = s.inside + s.around;
        self.inside += s.inside;
        self.around += s.around;
        if let Some(c) = s.centroid_in_gripper {
            self.sum += c * n as f32;
        }
    }

    /// The share inside the box.
    pub fn inside_share(&self) -> f32 {
        GripperSighting {
            inside: self.inside,
            around: self.around,
            centroid_in_gripper: None,
        }
        .inside_share()
    }

    /// Whether the camera passes: enough points seen, enough of them inside.
    pub fn passes(&self) -> bool {
        self.inside + self.around >= MIN_POINTS && self.inside_share() >= MIN_INSIDE_SHARE
    }

    /// The line that reports camera `index`.
    pub fn line(&self, index: usize) -> String {
        let seen = self.inside + self.around;
        if seen < MIN_POINTS {
            return format!(
                "camera {index}: {seen} points at the gripper (at least {MIN_POINTS} needed): is the gripper in its view?"
            );
        }
        let c = self.sum / seen as f32 * 1000.0;
        format!(
            "camera {index}: {:.0} % of {seen} gripper points inside its box (at least {:.0} %), their mean at ({:.0}, {:.0}, {:.0}) mm in the gripper frame: {}",
            self.inside_share() * 100.0,
            MIN_INSIDE_SHARE * 100.0,
            c.x,
            c.y,
            c.z,
            if self.passes() {
                "ok"
            } else {
                "off: recalibrate this camera"
            }
        )
    }
}

/// Adds one frame's sightings to `checks` (one per camera, grown as needed).
pub fn add_frame(
    checks: &mut Vec<CameraCheck>,
    frame: &matching_correspond::rgbd::RgbdFrame,
) -> anyhow::Result<()> {
    let sightings = gripper_sightings(frame, &SegmentConfig::default(), MARGIN_M)?;
    checks.resize(checks.len().max(sightings.len()), CameraCheck::default());
    for (check, s) in checks.iter_mut().zip(&sightings) {
        check.add(s);
    }
    Ok(())
}

/// Checks `frames` scene frames of `config`'s daemon (waiting at most `timeout`); prints a line
/// per camera and returns whether every camera passes.
pub fn run(config: &Config, frames: usize, timeout: Duration) -> anyhow::Result<bool> {
    let services = Services::new(&config.instance, "matchingd-hand-eye")?;
    let subscriber =
        services.slice_subscriber::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)?;
    let started = Instant::now();
    let mut checks = Vec::new();
    let mut seen = 0;
    while seen < frames {
        anyhow::ensure!(
            started.elapsed() < timeout,
            "{seen} of {frames} scene frames within {timeout:?}: is the daemon's camera source running, and the robot driver publishing its state?"
        );
        let Some(sample) = subscriber
            .receive()
            .map_err(|e| ipc("receiving scene frames")(&e))?
        else {
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        let frame = scene_frame::decode(sample.user_header(), sample.payload(), None)
            .map_err(|r| anyhow::anyhow!("a scene frame refused: {r}"))?
            .rgbd_frame()
            .context("the scene frame's views")?;
        add_frame(&mut checks, &frame)?;
        seen += 1;
    }
    for (i, check) in checks.iter().enumerate() {
        println!("{}", check.line(i));
    }
    Ok(checks.iter().all(CameraCheck::passes))
}

#[cfg(test)]
mod tests {
    use matching_correspond::rgbd::RgbdFrame;
    use matching_geometry::pose::Pose3;
    use matching_sim::scenario::{Scenario, ScenarioConfig, renderer};

    use super::*;
    use crate::scene::{record_demo, rgbd_frames};

    /// The first frame of the default scenario's expert demo, as a camera without labels sees
    /// it, with the gripper where the render has it.
    fn rendered() -> RgbdFrame {
        let config = ScenarioConfig::default();
        let demo = record_demo(
            &Scenario::new(&config).unwrap(),
            &renderer(&config).unwrap(),
            1_000,
            false,
        )
        .unwrap();
        rgbd_frames(&demo[..1]).unwrap().remove(0)
    }

    #[test]
    fn right_poses_pass_and_a_camera_moved_by_3_cm_fails() {
        let frame = rendered();
        let mut checks = Vec::new();
        add_frame(&mut checks, &frame).unwrap();
        for (i, c) in checks.iter().enumerate() {
            assert!(c.passes(), "{}", c.line(i));
        }
        let mut off = frame.clone();
        off.views[1].world_from_camera =
            Pose3::from_translation(Vec3::new(0.0, 0.03, 0.0)) * off.views[1].world_from_camera;
        let mut checks = Vec::new();
        add_frame(&mut checks, &off).unwrap();
        eprintln!("{}\n{}", checks[0].line(0), checks[1].line(1));
        assert!(checks[0].passes(), "{}", checks[0].line(0));
        assert!(!checks[1].passes(), "{}", checks[1].line(1));
        assert!(checks[1].line(1).contains("recalibrate"));
    }
}
