//! MatchingEngine: the procedural tabletop world of matchingd. Procedural objects with named parts,
//! joints and semantic surface anchors; object-centric task specifications with success predicates;
//! a scripted expert; a kinematic world; virtual RGB-D cameras; ground-truth correspondences; and
//! the MCAP dataset writer and reader.
//!
//! ```
//! use matching_sim::{expert, layout, rng::SimRng, split::Split, task::TaskSpec, world::World};
//! use matching_geometry::interpolate::Spacing;
//!
//! let mut rng = SimRng::new(3);
//! let spec = TaskSpec::sample(&mut rng, Split::Train).unwrap();
//! let start = layout::sample_layout(&spec, &layout::Workspace::default(), &mut rng).unwrap();
//! let plan = expert::plan(&spec, &start, Spacing::default()).unwrap();
//! let mut world = World::new(spec.objects.clone(), start).unwrap();
//! assert!(!spec.success(&world));
//! for command in &plan.commands {
//!     world.step(command).unwrap();
//! }
//! assert!(spec.success(&world));
//! ```

pub mod categories;
pub mod dataset;
pub mod error;
pub mod expert;
pub mod ground_truth;
pub mod inspect;
pub mod layout;
pub mod object;
pub mod outcome;
pub mod render;
pub mod rng;
pub mod scenario;
pub mod split;
pub mod surface;
pub mod task;
pub mod world;

pub use error::SimError;
