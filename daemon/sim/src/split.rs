//! The dataset splits, defined in this one place: which categories and instances training may see,
//! and which are held out for the evaluation levels Shape (unseen instances of seen categories) and
//! Category (unseen categories).

use crate::{categories::Category, rng::SimRng};

/// Categories never seen in training (the Category level: e.g. demo lid-on-pot, test lid-on-teapot).
pub const HELD_OUT_CATEGORIES: [Category; 1] = [Category::Teapot];

/// One in this many instance ids of each training category is held out for the Shape level.
const HELD_OUT_INSTANCE_PERIOD: u64 = 10;

/// A split of the procedural world.
#[derive(
    schemars::JsonSchema,
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    /// Training: seen categories, seen instances.
    Train,
    /// Shape level: seen categories, held-out instances.
    Shape,
    /// Category level: at least one object of a held-out category.
    Category,
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "shape" => Ok(Split::Shape),
            "category" => Ok(Split::Category),
            other => Err(format!(
                "unknown split `{other}` (expected train, shape or category)"
            )),
        }
    }
}

/// Whether instance `instance_id` of a training category is held out for the Shape level.
pub fn instance_is_held_out(instance_id: u32) -> bool {
    crate::rng::derive_seed(u64::from(instance_id), 0x5EED).is_multiple_of(HELD_OUT_INSTANCE_PERIOD)
}

/// Whether `category` is held out for the Category level.
pub fn category_is_held_out(category: Category) -> bool {
    HELD_OUT_CATEGORIES.contains(&category)
}

impl Split {
    /// Whether an object of `category` may be chosen for a role in this split.
    pub fn allows_category(self, category: Category) -> bool {
        match self {
            Split::Train | Split::Shape => !category_is_held_out(category),
            Split::Category => true,
        }
    }

    /// Whether a single object belongs to this split.
    pub fn allows_object(self, category: Category, instance_id: u32) -> bool {
        match self {
            Split::Train => !category_is_held_out(category) && !instance_is_held_out(instance_id),
            Split::Shape => !category_is_held_out(category) && instance_is_held_out(instance_id),
            Split::Category => true,
        }
    }

    /// Whether a whole set of `(category, instance)` objects belongs to this split.
    pub fn admits(self, objects: &[(Category, u32)]) -> bool {
        let each = objects.iter().all(|&(c, i)| self.allows_object(c, i));
        match self {
            Split::Category => each && objects.iter().any(|&(c, _)| category_is_held_out(c)),
            _ => each,
        }
    }

    /// Draws an instance id of `category` that this split allows.
    pub fn sample_instance(self, category: Category, rng: &mut SimRng) -> u32 {
        loop {
            let id = (rng.next_u64() >> 33) as u32;
            if self.allows_object(category, id) {
                return id;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint() {
        for id in 0..2000u32 {
            for c in Category::ALL {
                let train = Split::Train.allows_object(c, id);
                let shape = Split::Shape.allows_object(c, id);
                assert!(!(train && shape));
                if category_is_held_out(c) {
                    assert!(!train && !shape);
                }
            }
        }
        let held = (0..2000u32).filter(|&i| instance_is_held_out(i)).count();
        assert!((150..250).contains(&held), "{held}");
    }
}
