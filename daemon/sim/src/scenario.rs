//! A simulated scenario: the task set of a seed, the layout its demo is recorded in, the layout
//! its episode starts in, the cameras that watch it, and the expert's demo in it — everything the
//! daemon's simulated robot and `matchingd demo` / `eval` set up, as one typed config
//! ([`ScenarioConfig`], the `[sim.scenario]` table of `matchingd`'s config).
//!
//! ```
//! use matching_sim::scenario::{Scenario, ScenarioConfig};
//!
//! let config = ScenarioConfig::default();
//! let scenario = Scenario::new(&config).unwrap();
//! assert_eq!(scenario.spec.family.name(), "pick-place");
//! let demo = scenario.expert_demo(10).unwrap();
//! assert!(demo.len() >= 2 && demo.last().unwrap().world.gripper.closed == demo.last().unwrap().gripper_closed);
//! ```

use matching_geometry::pose::{Pose3, pose_from_array};
use serde::{Deserialize, Serialize};

use crate::{
    SimError,
    dataset::{execute_realisation, world_at_step},
    layout::{LayoutPerturbation, Workspace, perturb_layout, sample_layout},
    render::{Renderer, default_cameras},
    rng::SimRng,
    split::Split,
    task::TaskSpec,
    world::{ObjectState, World},
};

/// How many seeds from `task-seed` on are tried for a task of the asked family.
const FAMILY_SEARCH: u64 = 10_000;

/// The episode's layout relative to the demo's (`sim.scenario.layout`).
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Hash)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeLayout {
    /// The demo's own layout.
    Reference,
    /// Objects moved and turned a little (METHOD.md's Layout-Easy).
    LayoutEasy,
    /// Objects moved and turned round (Layout-Hard).
    LayoutHard,
}

impl EpisodeLayout {
    /// Every layout, in the order the config documents them.
    pub const ALL: [EpisodeLayout; 3] = [
        EpisodeLayout::Reference,
        EpisodeLayout::LayoutEasy,
        EpisodeLayout::LayoutHard,
    ];

    /// Its name as the config spells it.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeLayout::Reference => "reference",
            EpisodeLayout::LayoutEasy => "layout-easy",
            EpisodeLayout::LayoutHard => "layout-hard",
        }
    }
}

impl std::fmt::Display for EpisodeLayout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a scenario is made of: which task set, which layouts, which cameras.
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct ScenarioConfig {
    /// Seed of the task set.
    pub task_seed: u64,
    /// The split the task set's objects come from: `train`, `shape` (held-out instances) or
    /// `category` (a held-out category).
    pub split: Split,
    /// Only accept a task of this family (the first seed from `task-seed` on that draws it, seeds
    /// whose task cannot be built passed over);
    /// `any` (written for `None`) takes the task of `task-seed` whatever its family.
    #[serde(with = "any_family")]
    #[cfg_attr(feature = "schema", schemars(with = "String"))]
    pub family: Option<String>,
    /// Seed of the reference layout (where the demo is recorded) and of the episode's
    /// perturbation of it.
    pub layout_seed: u64,
    /// The episode's layout: `reference`, `layout-easy` or `layout-hard`.
    pub layout: EpisodeLayout,
    /// Cameras used, of the 3 around the table (front, left, right).
    pub cameras: u32,
    /// Image width of each camera, pixels.
    pub width: u32,
    /// Image height of each camera, pixels.
    pub height: u32,
    /// The cameras' clouds carry the simulator's per-pixel object and part labels. `false`:
    /// none, as a real camera gives (the RGB-D matcher then segments the table plane, the
    /// gripper and the objects, and associates demo and scene objects by their descriptors).
    pub labels: bool,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            task_seed: 1,
            split: Split::Train,
            family: Some("pick-place".into()),
            layout_seed: 1,
            layout: EpisodeLayout::LayoutEasy,
            cameras: 3,
            width: 160,
            height: 120,
            labels: true,
        }
    }
}

/// `family` in TOML: a family's name, or `any` for none (a missing key means the default).
mod any_family {
    use serde::{Deserialize, Deserializer, Serializer};

    const ANY: &str = "any";

    pub fn serialize<S: Serializer>(family: &Option<String>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(family.as_deref().unwrap_or(ANY))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
        let name = String::deserialize(d)?;
        Ok((name != ANY).then_some(name))
    }
}

/// Why a scenario could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// No task of the asked family among the seeds searched.
    #[error("no task of family `{family}` among task seeds {first_seed}..{}", first_seed + FAMILY_SEARCH)]
    NoTaskOfFamily {
        /// The family asked for.
        family: String,
        /// The first seed tried.
        first_seed: u64,
    },
    /// The expert's demo does not end in success.
    #[error("the expert's demo of task seed {task_seed} does not succeed")]
    ExpertFailed {
        /// The scenario's task seed.
        task_seed: u64,
    },
    /// Building the task, a layout, the cameras or the expert's run failed.
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// A scenario: the task set, where its demo is recorded and where its episode starts.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The task set.
    pub spec: TaskSpec,
    /// The layout the demo is recorded in.
    pub reference: Vec<ObjectState>,
    /// The layout the episode starts in.
    pub live: Vec<ObjectState>,
    task_seed: u64,
    layout_seed: u64,
}

/// One recorded frame of the expert's demo: the world at one of its steps.
#[derive(Debug, Clone)]
pub struct ExpertFrame {
    /// The step's index in the expert's run (its stamp is `step × STEP_NANOS`).
    pub step: usize,
    /// The world at that step (objects, gripper pose and state).
    pub world: World,
    /// The gripper's pose, world frame.
    pub world_from_gripper: Pose3,
    /// Whether the gripper is closed.
    pub gripper_closed: bool,
}

impl Scenario {
    /// Builds the task set, reference and episode layouts of `config` (deterministic).
    pub fn new(config: &ScenarioConfig) -> Result<Self, ScenarioError> {
        let mut seed = config.task_seed;
        let spec = loop {
            let sampled = TaskSpec::sample(&mut SimRng::new(seed), config.split);
            match (&config.family, sampled) {
                (None, sampled) => break sampled?,
                (Some(family), Ok(spec)) if spec.family.name() == family => break spec,
                // Searching for a family: a seed whose task cannot be built is passed over.
                (Some(_), _) => {}
            }
            seed += 1;
            if seed >= config.task_seed + FAMILY_SEARCH {
                return Err(ScenarioError::NoTaskOfFamily {
                    family: config.family.clone().unwrap_or_default(),
                    first_seed: config.task_seed,
                });
            }
        };
        let mut rng = SimRng::new(config.layout_seed);
        let reference = sample_layout(&spec, &Workspace::default(), &mut rng)?;
        let perturbation = match config.layout {
            EpisodeLayout::LayoutEasy => Some(&LayoutPerturbation::LAYOUT_EASY),
            EpisodeLayout::LayoutHard => Some(&LayoutPerturbation::LAYOUT_HARD),
            EpisodeLayout::Reference => None,
        };
        let live = match perturbation {
            Some(p) => perturb_layout(&spec, &reference, p, &mut rng)?,
            None => reference.clone(),
        };
        Ok(Self {
            spec,
            reference,
            live,
            task_seed: config.task_seed,
            layout_seed: config.layout_seed,
        })
    }

    /// The same task set with the demo recorded in another layout: the `index`-th extra demo
    /// (index 0 is the scenario itself), drawn from the layout seed and `index`.
    pub fn with_demo_layout(&self, index: u64) -> Result<Self, ScenarioError> {
        if index == 0 {
            return Ok(self.clone());
        }
        let mut rng = SimRng::new(self.layout_seed ^ (0xDE30_0000 + index));
        Ok(Self {
            reference: sample_layout(&self.spec, &Workspace::default(), &mut rng)?,
            ..self.clone()
        })
    }

    /// The same task set with the demo recorded in the episode's layout (a demo of the live
    /// scene, as the matcher's accuracy checks use).
    pub fn in_live_layout(&self) -> Self {
        Self {
            reference: self.live.clone(),
            ..self.clone()
        }
    }

    /// The world at the episode's start.
    pub fn live_world(&self) -> Result<World, SimError> {
        World::new(self.spec.objects.clone(), self.live.clone())
    }

    /// The expert's demo in the reference layout: every `stride`-th step, every gripper change
    /// and the last step. Refused when the expert does not succeed.
    pub fn expert_demo(&self, stride: usize) -> Result<Vec<ExpertFrame>, ScenarioError> {
        let realisation = execute_realisation(&self.spec, &self.reference, 0, 10)?;
        if !realisation.record.success_at_end {
            return Err(ScenarioError::ExpertFailed {
                task_seed: self.task_seed,
            });
        }
        let steps = &realisation.record.steps;
        let mut frames = Vec::new();
        for (k, step) in steps.iter().enumerate() {
            let change = k > 0 && steps[k - 1].closed != step.closed;
            if k % stride.max(1) != 0 && !change && k + 1 != steps.len() {
                continue;
            }
            frames.push(ExpertFrame {
                step: k,
                world: world_at_step(&self.spec, step)?,
                world_from_gripper: pose_from_array(&step.world_from_gripper),
                gripper_closed: step.closed,
            });
        }
        Ok(frames)
    }
}

/// The scenario's cameras: the first `config.cameras` of the 3 around the table.
pub fn renderer(config: &ScenarioConfig) -> Result<Renderer, SimError> {
    let mut cameras = default_cameras(config.width, config.height)?;
    cameras.truncate(config.cameras as usize);
    Renderer::new(cameras)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scenario_is_a_pure_function_of_its_config() {
        let config = ScenarioConfig {
            layout: EpisodeLayout::LayoutHard,
            ..ScenarioConfig::default()
        };
        let a = Scenario::new(&config).unwrap();
        let b = Scenario::new(&config).unwrap();
        assert_eq!(a.live, b.live);
        assert_eq!(a.reference, b.reference);
        assert_ne!(a.live, a.reference, "layout-hard moves the objects");
        let same = Scenario::new(&ScenarioConfig {
            layout: EpisodeLayout::Reference,
            ..config.clone()
        })
        .unwrap();
        assert_eq!(same.live, same.reference);
        let other = a.with_demo_layout(1).unwrap();
        assert_eq!(
            other.live, a.live,
            "another demo layout keeps the episode's"
        );
        assert_ne!(other.reference, a.reference);
        assert_eq!(a.with_demo_layout(0).unwrap().reference, a.reference);
    }

    #[test]
    fn the_family_is_searched_and_an_unknown_one_is_named() {
        for family in ["push", "open-slider"] {
            let config = ScenarioConfig {
                family: Some(family.into()),
                ..ScenarioConfig::default()
            };
            assert_eq!(Scenario::new(&config).unwrap().spec.family.name(), family);
        }
        let err = Scenario::new(&ScenarioConfig {
            family: Some("juggling".into()),
            ..ScenarioConfig::default()
        })
        .unwrap_err();
        assert!(err.to_string().contains("`juggling`"), "{err}");
    }

    #[test]
    fn the_expert_demo_keeps_every_gripper_change_and_the_last_step() {
        let scenario = Scenario::new(&ScenarioConfig::default()).unwrap();
        let frames = scenario.expert_demo(1_000).unwrap();
        assert_eq!(frames[0].step, 0);
        let changes = frames
            .windows(2)
            .filter(|w| w[0].gripper_closed != w[1].gripper_closed)
            .count();
        assert!(changes >= 2, "pick-place closes and opens: {changes}");
        let last = frames.last().unwrap();
        assert!(scenario.spec.success(&last.world));
        assert_eq!(
            renderer(&ScenarioConfig {
                cameras: 2,
                ..ScenarioConfig::default()
            })
            .unwrap()
            .cameras()
            .len(),
            2
        );
    }

    #[test]
    fn the_config_reads_its_names_and_refuses_others() {
        let config: ScenarioConfig =
            serde_json::from_str(r#"{"layout": "layout-hard", "family": "any", "split": "shape"}"#)
                .unwrap();
        assert_eq!(config.layout, EpisodeLayout::LayoutHard);
        assert_eq!(config.family, None);
        assert_eq!(config.split, Split::Shape);
        let err = serde_json::from_str::<ScenarioConfig>(r#"{"layout": "sideways"}"#).unwrap_err();
        assert!(err.to_string().contains("layout-easy"), "{err}");
        for layout in EpisodeLayout::ALL {
            let json = serde_json::to_string(&layout).unwrap();
            assert_eq!(json, format!("\"{layout}\""));
        }
    }
}
