//! What an episode did, for failure analysis: an [`EpisodeTrace`] watches the world after every
//! executed command and, at the episode's end, tells what happened beside the expert's run of the
//! same task in the same layout — which objects were grasped and moved, how often the gripper
//! changed, how the gripper moved in the episode's second half, how long the arm held — and
//! classifies a failure ([`FailureClass`]).
//!
//! ```
//! use matching_sim::{expert, layout, outcome::{EpisodeTrace, FailureClass}, rng::SimRng, split::Split, task::TaskSpec, world::World};
//! use matching_geometry::interpolate::Spacing;
//!
//! let mut rng = SimRng::new(3);
//! let spec = TaskSpec::sample(&mut rng, Split::Train).unwrap();
//! let start = layout::sample_layout(&spec, &layout::Workspace::default(), &mut rng).unwrap();
//! let mut world = World::new(spec.objects.clone(), start.clone()).unwrap();
//! let mut trace = EpisodeTrace::new(&spec, &start).unwrap();
//! for command in &expert::plan(&spec, &start, Spacing::default()).unwrap().commands {
//!     world.step(command).unwrap();
//!     trace.observe(&world, false);
//! }
//! assert_eq!(trace.outcome(&spec, &world).class, FailureClass::Success);
//! ```

use glamx::Vec3;
use matching_geometry::interpolate::Spacing;

use crate::{
    SimError, expert,
    task::TaskSpec,
    world::{ObjectState, World},
};

/// An object counts as moved once it is this far from where it started, metres.
pub const MOVED_M: f32 = 0.01;
/// … or its joint has travelled this share of its range.
pub const MOVED_JOINT_FRACTION: f32 = 0.05;
/// More gripper changes than the expert's by this many: the gripper flickers.
pub const FLICKER_EXTRA_CHANGES: usize = 4;
/// The second half's gripper path is dithering when at least this long, metres …
pub const DITHER_PATH_M: f32 = 0.3;
/// … and its net displacement at most this share of it.
pub const DITHER_NET_SHARE: f32 = 0.1;
/// The second half's gripper path is a stall when shorter than this, metres.
pub const STALL_PATH_M: f32 = 0.05;
/// The arm held (planner hold) for at least this share of the second half's commands.
pub const HOLD_SHARE: f32 = 0.5;

/// Why an episode failed, the first that applies in this order.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum FailureClass {
    /// The task's predicate holds at the end.
    Success,
    /// No object was grasped or moved.
    NeverTouched,
    /// Objects were grasped or moved, none of those the expert grasps or moves.
    WrongObject,
    /// The arm held (the planner's hold) for most of the second half.
    PlannerHold,
    /// The gripper changed far more often than the expert's ([`FLICKER_EXTRA_CHANGES`]).
    GripperFlicker,
    /// The gripper moved back and forth in place through the second half.
    Dithering,
    /// The gripper stood nearly still through the second half.
    Stalled,
    /// The expert grasps an object; the episode grasped none.
    NoGrasp,
    /// The expert's objects were handled, but they did not end where the task wants them.
    Misplaced,
}

impl FailureClass {
    /// Its name, as in results files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Success => "success",
            Self::NeverTouched => "never-touched",
            Self::WrongObject => "wrong-object",
            Self::PlannerHold => "planner-hold",
            Self::GripperFlicker => "gripper-flicker",
            Self::Dithering => "dithering",
            Self::Stalled => "stalled",
            Self::NoGrasp => "no-grasp",
            Self::Misplaced => "misplaced",
        }
    }
}

/// What one episode did, beside the expert.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeOutcome {
    /// The failure class ([`FailureClass::Success`] when the predicate holds at the end).
    pub class: FailureClass,
    /// Commands executed.
    pub steps: usize,
    /// Gripper changes (open → closed or back).
    pub gripper_changes: usize,
    /// The expert's gripper changes for the same task and layout.
    pub expert_gripper_changes: usize,
    /// Objects grasped, by index in the task's role order, in the order first grasped.
    pub grasped: Vec<usize>,
    /// Objects the expert grasps.
    pub expert_grasped: Vec<usize>,
    /// Objects moved ([`MOVED_M`], [`MOVED_JOINT_FRACTION`]).
    pub moved: Vec<usize>,
    /// Objects the expert moves.
    pub expert_moved: Vec<usize>,
    /// The gripper's path through the second half of the commands, metres.
    pub late_path_m: f32,
    /// The gripper's net displacement over the second half, metres.
    pub late_net_m: f32,
    /// Share of the second half's commands that held the arm.
    pub late_hold_share: f32,
}

/// Watches an episode (see the module's doc).
#[derive(Debug, Clone)]
pub struct EpisodeTrace {
    start: Vec<ObjectState>,
    expert: Handled,
    /// Objects the expert's run moves.
    expert_moved: Vec<usize>,
    positions: Vec<Vec3>,
    held: Vec<bool>,
    handled: Handled,
}

/// Objects grasped and gripper changes of a run, observed world by world.
#[derive(Debug, Clone, Default, PartialEq)]
struct Handled {
    grasped: Vec<usize>,
    gripper_changes: usize,
    /// The gripper's state at the last observation (none before the first).
    closed: Option<bool>,
}

impl Handled {
    fn observe(&mut self, world: &World) {
        let closed = world.gripper.closed;
        if self.closed.is_some_and(|c| c != closed) {
            self.gripper_changes += 1;
        }
        self.closed = Some(closed);
        if let Some(g) = world.gripper.grasp
            && !self.grasped.contains(&g.object())
        {
            self.grasped.push(g.object());
        }
    }
}

/// The objects of `world` moved from `start`, by index.
fn moved(world: &World, start: &[ObjectState]) -> Vec<usize> {
    (0..world.state.len().min(start.len()))
        .filter(|&i| {
            let (now, then) = (&world.state[i], &start[i]);
            let shifted = (now.world_from_object.translation - then.world_from_object.translation)
                .length()
                >= MOVED_M;
            let turned = world.objects[i].joint.is_some_and(|j| {
                (now.joint_q - then.joint_q).abs() >= MOVED_JOINT_FRACTION * (j.upper - j.lower)
            });
            shifted || turned
        })
        .collect()
}

impl EpisodeTrace {
    /// A trace of `spec` from layout `start`; runs the expert there once to compare with.
    pub fn new(spec: &TaskSpec, start: &[ObjectState]) -> Result<Self, SimError> {
        let plan = expert::plan(spec, start, Spacing::default())?;
        let mut world = World::new(spec.objects.clone(), start.to_vec())?;
        // Changes counted from the gripper's state before the expert's first command.
        let mut expert = Handled {
            closed: Some(world.gripper.closed),
            ..Handled::default()
        };
        for command in &plan.commands {
            world.step(command)?;
            expert.observe(&world);
        }
        Ok(Self {
            start: start.to_vec(),
            expert_moved: moved(&world, start),
            expert,
            positions: Vec::new(),
            held: Vec::new(),
            handled: Handled::default(),
        })
    }

    /// Records `world` after a command; `held`: the command held the arm (a planner hold).
    pub fn observe(&mut self, world: &World, held: bool) {
        self.handled.observe(world);
        self.positions
            .push(world.gripper.world_from_gripper.translation);
        self.held.push(held);
    }

    /// What the episode did, ending in `world`.
    pub fn outcome(&self, spec: &TaskSpec, world: &World) -> EpisodeOutcome {
        let half = self.positions.len() / 2;
        let late = &self.positions[half..];
        let late_path_m: f32 = late.windows(2).map(|w| (w[1] - w[0]).length()).sum();
        let late_net_m = match (late.first(), late.last()) {
            (Some(a), Some(b)) => (*b - *a).length(),
            _ => 0.0,
        };
        let late_held = &self.held[half..];
        let late_hold_share = if late_held.is_empty() {
            0.0
        } else {
            late_held.iter().filter(|&&h| h).count() as f32 / late_held.len() as f32
        };
        let mut outcome = EpisodeOutcome {
            class: FailureClass::Misplaced,
            steps: self.positions.len(),
            gripper_changes: self.handled.gripper_changes,
            expert_gripper_changes: self.expert.gripper_changes,
            grasped: self.handled.grasped.clone(),
            expert_grasped: self.expert.grasped.clone(),
            moved: moved(world, &self.start),
            expert_moved: self.expert_moved.clone(),
            late_path_m,
            late_net_m,
            late_hold_share,
        };
        outcome.class = classify(&outcome, spec.success(world));
        outcome
    }
}

/// The failure class of `o` (see [`FailureClass`] for the order).
pub fn classify(o: &EpisodeOutcome, success: bool) -> FailureClass {
    let touched: Vec<usize> = o.grasped.iter().chain(&o.moved).copied().collect();
    let expert: Vec<usize> = o
        .expert_grasped
        .iter()
        .chain(&o.expert_moved)
        .copied()
        .collect();
    if success {
        FailureClass::Success
    } else if touched.is_empty() {
        FailureClass::NeverTouched
    } else if !touched.iter().any(|i| expert.contains(i)) {
        FailureClass::WrongObject
    } else if o.late_hold_share >= HOLD_SHARE {
        FailureClass::PlannerHold
    } else if o.gripper_changes > o.expert_gripper_changes + FLICKER_EXTRA_CHANGES {
        FailureClass::GripperFlicker
    } else if o.late_path_m >= DITHER_PATH_M && o.late_net_m <= DITHER_NET_SHARE * o.late_path_m {
        FailureClass::Dithering
    } else if o.late_path_m < STALL_PATH_M {
        FailureClass::Stalled
    } else if !o.expert_grasped.is_empty() && o.grasped.is_empty() {
        FailureClass::NoGrasp
    } else {
        FailureClass::Misplaced
    }
}

#[cfg(test)]
mod tests {
    use glamx::Pose3;

    use super::*;
    use crate::{layout, rng::SimRng, split::Split, world::GripperCommand};

    fn task(seed: u64) -> (TaskSpec, Vec<ObjectState>) {
        let mut rng = SimRng::new(seed);
        let spec = TaskSpec::sample(&mut rng, Split::Train).unwrap();
        let start = layout::sample_layout(&spec, &layout::Workspace::default(), &mut rng).unwrap();
        (spec, start)
    }

    fn run(
        spec: &TaskSpec,
        start: &[ObjectState],
        commands: &[GripperCommand],
        held: bool,
    ) -> EpisodeOutcome {
        let mut world = World::new(spec.objects.clone(), start.to_vec()).unwrap();
        let mut trace = EpisodeTrace::new(spec, start).unwrap();
        for c in commands {
            world.step(c).unwrap();
            trace.observe(&world, held);
        }
        trace.outcome(spec, &world)
    }

    fn at(x: f32, close: bool) -> GripperCommand {
        GripperCommand {
            world_from_gripper: Pose3::from_translation(Vec3::new(x, 0.4, 0.4)),
            close,
        }
    }

    #[test]
    fn the_expert_succeeds_and_a_gripper_away_from_everything_touches_nothing() {
        for seed in 0..10 {
            let (spec, start) = task(seed);
            let plan = expert::plan(&spec, &start, Spacing::default()).unwrap();
            let expert = run(&spec, &start, &plan.commands, false);
            assert_eq!(
                expert.class,
                FailureClass::Success,
                "{seed} {}",
                spec.family
            );
            assert_eq!(expert.gripper_changes, expert.expert_gripper_changes);
            assert_eq!(expert.grasped, expert.expert_grasped);
            assert!(
                !expert.expert_moved.is_empty(),
                "{seed}: the expert moves something"
            );

            // High above the table, far from every object.
            let still: Vec<_> = (0..200).map(|_| at(0.1, false)).collect();
            let o = run(&spec, &start, &still, false);
            assert_eq!(o.class, FailureClass::NeverTouched, "{seed}");
            assert!(o.grasped.is_empty() && o.moved.is_empty());
        }
    }

    /// The classes after "never touched", told apart on outcomes that differ in one figure.
    #[test]
    fn failures_are_classified_by_hold_gripper_changes_and_late_motion() {
        let base = EpisodeOutcome {
            class: FailureClass::Misplaced,
            steps: 100,
            gripper_changes: 2,
            expert_gripper_changes: 2,
            grasped: vec![0],
            expert_grasped: vec![0],
            moved: vec![0],
            expert_moved: vec![0],
            late_path_m: 0.2,
            late_net_m: 0.1,
            late_hold_share: 0.0,
        };
        let with = |f: &dyn Fn(&mut EpisodeOutcome)| {
            let mut o = base.clone();
            f(&mut o);
            classify(&o, false)
        };
        assert_eq!(classify(&base, true), FailureClass::Success);
        assert_eq!(with(&|_| {}), FailureClass::Misplaced);
        assert_eq!(
            with(&|o| {
                o.grasped = vec![1];
                o.moved = vec![1];
            }),
            FailureClass::WrongObject
        );
        assert_eq!(
            with(&|o| o.late_hold_share = 0.6),
            FailureClass::PlannerHold
        );
        assert_eq!(
            with(&|o| o.gripper_changes = 7),
            FailureClass::GripperFlicker
        );
        assert_eq!(with(&|o| o.gripper_changes = 6), FailureClass::Misplaced);
        assert_eq!(
            with(&|o| {
                o.late_path_m = 2.0;
                o.late_net_m = 0.02;
            }),
            FailureClass::Dithering
        );
        assert_eq!(with(&|o| o.late_path_m = 0.01), FailureClass::Stalled);
        assert_eq!(with(&|o| o.grasped.clear()), FailureClass::NoGrasp);
    }

    /// A trace counts changes and holds as they came, and measures the second half only.
    #[test]
    fn a_back_and_forth_with_a_flickering_gripper_is_measured_as_such() {
        let (spec, start) = task(4);
        let mut commands: Vec<_> = (0..100)
            .map(|i| at(0.1 + 0.001 * i as f32, false))
            .collect();
        commands.extend((0..100).map(|i| at(if i % 2 == 0 { 0.2 } else { 0.25 }, i % 20 < 10)));
        let o = run(&spec, &start, &commands, true);
        assert_eq!(o.steps, 200);
        assert_eq!(o.gripper_changes, 10);
        assert!((o.late_path_m - 99.0 * 0.05).abs() < 1e-3, "{o:?}");
        assert!(o.late_net_m < 0.06);
        assert_eq!(o.late_hold_share, 1.0);
    }
}
