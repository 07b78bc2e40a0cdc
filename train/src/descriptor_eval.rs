//! Scores dense matching against the simulator's ground truth: a demo scene and a test scene of
//! one object (the same instance, or another instance of its category, from the held-out
//! instances), the test object moved as a paper level moves it; every demo anchor seen in both is
//! matched demo → scene, and a match is right when it lands within 2 cm of that anchor in the
//! scene.

use std::sync::Arc;

use matching_correspond::{
    dense_match::{MatchingMethod, ViewPixel, describe_frame, match_naive, match_two_stage},
    descriptor::DenseDescriptor,
    rgbd::{FIRST_OBJECT_LABEL, RgbdFrame, RgbdView},
    segment::{SegmentConfig, segment},
};
use matching_geometry::pose::{Pose3, Quat, Vec3};
use matching_sim::{
    categories::Category,
    ground_truth::{DEFAULT_R_VIS_M, ObjectGroundTruth, ground_truth, unpack_pixel},
    object::ObjectInstance,
    render::{DepthNoise, Renderer, default_cameras},
    rng::SimRng,
    split::Split,
    world::{ObjectState, World},
};

use crate::descriptor::rgbd_of;

/// A match is right within this distance of the true point, metres.
pub const MATCH_TOLERANCE_M: f32 = 0.02;

/// How the test object differs from the demo's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Rotated −30°..30°, shifted 3–5 cm.
    LayoutEasy,
    /// Rotated 90°..150° (either way), shifted 3–5 cm.
    LayoutHard,
}

impl Level {
    fn yaw_change(self, rng: &mut SimRng) -> f32 {
        match self {
            Level::LayoutEasy => rng.range(-30.0, 30.0).to_radians(),
            Level::LayoutHard => {
                let a = rng.range(90.0, 150.0).to_radians();
                if rng.unit() < 0.5 { a } else { -a }
            }
        }
    }
}

/// One scoring run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchEvalConfig {
    /// Scene pairs.
    pub trials: usize,
    /// The level.
    pub level: Level,
    /// Whether the test object is another instance.
    pub cross_instance: bool,
    /// Image size of the 3 cameras.
    pub image: (u32, u32),
    /// Seed of the scenes.
    pub seed: u64,
    /// The views carry the simulator's object labels (`false`: the frames are segmented by
    /// table plane and clustering, as a real camera's).
    pub labels: bool,
}

/// Matches scored.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MatchScore {
    /// Matches made (of anchors seen in both scenes).
    pub matched: usize,
    /// Matches within [`MATCH_TOLERANCE_M`] of the true point.
    pub right: usize,
}

impl MatchScore {
    /// Share of matches that are right.
    pub fn share(&self) -> f32 {
        self.right as f32 / self.matched.max(1) as f32
    }
}

/// One rendered scene of a single object: its frame and ground truth.
struct Scene {
    frame: RgbdFrame,
    truth: ObjectGroundTruth,
}

fn render_scene(
    renderer: &Renderer,
    object: Arc<ObjectInstance>,
    pose: Pose3,
    labels: bool,
    rng: &mut SimRng,
) -> anyhow::Result<Scene> {
    let joint_q = object.joint.as_ref().map(|j| j.lower).unwrap_or(0.0);
    let world = World::new(
        vec![object],
        vec![ObjectState {
            world_from_object: pose,
            joint_q,
        }],
    )?;
    let views = renderer.render(&world, &DepthNoise::default(), rng);
    let mut truth = ground_truth(&world, renderer.cameras(), &views, DEFAULT_R_VIS_M);
    let frame = RgbdFrame {
        world_from_gripper: world.gripper.world_from_gripper,
        gripper_closed: false,
        stamp_nanos: 0,
        views: renderer
            .cameras()
            .iter()
            .zip(&views)
            .map(|(c, v)| RgbdView {
                labels: labels.then(|| v.object_id.clone()),
                ..rgbd_of(c, v)
            })
            .collect(),
    };
    Ok(Scene {
        frame,
        truth: truth.remove(0),
    })
}

/// Scores `method` with `descriptor` over `config.trials` scene pairs.
pub fn score_matching(
    descriptor: &dyn DenseDescriptor,
    method: MatchingMethod,
    config: &MatchEvalConfig,
) -> anyhow::Result<MatchScore> {
    let renderer = Renderer::new(default_cameras(config.image.0, config.image.1)?)?;
    let categories: Vec<Category> = Category::ALL
        .into_iter()
        .filter(|c| Split::Shape.allows_category(*c))
        .collect();
    let mut rng = SimRng::new(config.seed);
    let mut score = MatchScore::default();
    for _ in 0..config.trials {
        let category = categories[rng.below(categories.len())];
        let a = Split::Shape.sample_instance(category, &mut rng);
        let mut b = a;
        while config.cross_instance && b == a {
            b = Split::Shape.sample_instance(category, &mut rng);
        }
        let yaw = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
        let at = Vec3::new(0.52 + rng.range(-0.03, 0.03), rng.range(-0.05, 0.05), 0.0);
        let heading = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
        let shift = Vec3::new(heading.cos(), heading.sin(), 0.0) * rng.range(0.03, 0.05);
        // A few procedural instances fail to build (their convex hull degenerates): skip them.
        let (Ok(object_a), Ok(object_b)) = (
            ObjectInstance::build(category, a),
            ObjectInstance::build(category, b),
        ) else {
            continue;
        };
        let demo = render_scene(
            &renderer,
            object_a,
            Pose3::from_parts(at, Quat::from_rotation_z(yaw)),
            config.labels,
            &mut rng,
        )?;
        let test = render_scene(
            &renderer,
            object_b,
            Pose3::from_parts(
                at + shift,
                Quat::from_rotation_z(yaw + config.level.yaw_change(&mut rng)),
            ),
            config.labels,
            &mut rng,
        )?;
        score = add(score, score_pair(descriptor, method, &demo, &test)?);
    }
    Ok(score)
}

fn add(a: MatchScore, b: MatchScore) -> MatchScore {
    MatchScore {
        matched: a.matched + b.matched,
        right: a.right + b.right,
    }
}

fn score_pair(
    descriptor: &dyn DenseDescriptor,
    method: MatchingMethod,
    demo: &Scene,
    test: &Scene,
) -> anyhow::Result<MatchScore> {
    let segmentation = SegmentConfig::default();
    let demo_desc = describe_frame(
        descriptor,
        &demo.frame,
        &segment(&demo.frame, &segmentation)?,
    )?;
    let test_desc = describe_frame(
        descriptor,
        &test.frame,
        &segment(&test.frame, &segmentation)?,
    )?;
    let (Some(from), Some(to)) = (
        demo_desc.objects.get(&FIRST_OBJECT_LABEL),
        test_desc.objects.get(&FIRST_OBJECT_LABEL),
    ) else {
        return Ok(MatchScore::default());
    };
    let anchors: Vec<usize> = (0..demo.truth.visible.len())
        .filter(|&a| demo.truth.visible[a] && test.truth.visible[a])
        .collect();
    let queries: Vec<ViewPixel> = anchors
        .iter()
        .map(|&a| {
            let (view, pixel) = unpack_pixel(demo.truth.observed_pixel[a]);
            ViewPixel {
                view,
                pixel: pixel as u32,
            }
        })
        .collect();
    let matches = match method {
        MatchingMethod::TwoStage => match_two_stage(from, to, &queries),
        MatchingMethod::Naive => match_naive(&demo.frame, from, &test.frame, to, &queries),
    };
    let mut score = MatchScore::default();
    for (a, m) in anchors.iter().zip(matches) {
        let Some((to, _)) = m else { continue };
        let Some(p) = test.frame.views[to.view].point_in_world(to.pixel as usize) else {
            continue;
        };
        score.matched += 1;
        if (p - test.truth.anchor_in_world[*a]).length() < MATCH_TOLERANCE_M {
            score.right += 1;
        }
    }
    Ok(score)
}

#[cfg(test)]
mod tests {
    use matching_correspond::descriptor::BuiltinDescriptor;

    use super::*;

    fn pooled(method: MatchingMethod, level: Level) -> MatchScore {
        let descriptor = BuiltinDescriptor::embedded().unwrap();
        [false, true]
            .into_iter()
            .map(|cross_instance| {
                let config = MatchEvalConfig {
                    trials: 12,
                    level,
                    cross_instance,
                    image: (160, 120),
                    seed: 7,
                    labels: true,
                };
                score_matching(&descriptor, method, &config).unwrap()
            })
            .fold(MatchScore::default(), add)
    }

    #[test]
    fn two_stage_beats_naive_on_layout_hard_and_matches_most_points_on_layout_easy() {
        let hard_two = pooled(MatchingMethod::TwoStage, Level::LayoutHard);
        let hard_naive = pooled(MatchingMethod::Naive, Level::LayoutHard);
        let easy_two = pooled(MatchingMethod::TwoStage, Level::LayoutEasy);
        eprintln!(
            "within 2 cm: Layout-Hard two-stage {:.3} naive {:.3}; Layout-Easy two-stage {:.3}",
            hard_two.share(),
            hard_naive.share(),
            easy_two.share()
        );
        assert!(hard_two.matched > 1000 && hard_naive.matched > 1000);
        assert!(
            hard_two.share() > hard_naive.share(),
            "{hard_two:?} vs {hard_naive:?}"
        );
        assert!(easy_two.share() > 0.6, "{easy_two:?}");
    }
}
