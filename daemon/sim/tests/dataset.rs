//! The dataset: byte-identical for a seed and shard, readable back, split-safe, and clear about
//! bad arguments.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use matching_sim::{
    SimError,
    dataset::{
        DatasetConfig, Shard, TaskSetFile, build_set, format::FrameRecord, generate, set_file_name,
    },
    render::{Renderer, default_cameras},
    split::Split,
};

fn small(seed: u64) -> DatasetConfig {
    DatasetConfig {
        sets: 3,
        seed,
        realisations: 2,
        frames_per_trajectory: 4,
        current_frames_per_trajectory: 3,
        width: 40,
        height: 30,
        ..DatasetConfig::default()
    }
}

#[test]
fn same_seed_gives_byte_identical_files_and_shards_partition_the_sets() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    generate(&small(42), a.path(), 2, &|_, _| {}).unwrap();
    generate(&small(42), b.path(), 1, &|_, _| {}).unwrap();
    for s in 0..3 {
        let name = set_file_name(s);
        let fa = std::fs::read(a.path().join(&name)).unwrap();
        let fb = std::fs::read(b.path().join(&name)).unwrap();
        assert!(fa == fb, "{name} differs between runs");
    }
    // Shard 1/2 writes exactly set 1, identical to the unsharded run's.
    let c = tempfile::tempdir().unwrap();
    let shard = DatasetConfig {
        shard: Shard { index: 1, count: 2 },
        ..small(42)
    };
    let summary = generate(&shard, c.path(), 1, &|_, _| {}).unwrap();
    assert_eq!(summary.files, vec![c.path().join(set_file_name(1))]);
    assert_eq!(
        std::fs::read(c.path().join(set_file_name(1))).unwrap(),
        std::fs::read(a.path().join(set_file_name(1))).unwrap()
    );
    // Another seed gives another dataset.
    let d = tempfile::tempdir().unwrap();
    generate(&small(43), d.path(), 1, &|_, _| {}).unwrap();
    assert_ne!(
        std::fs::read(d.path().join(set_file_name(0))).unwrap(),
        std::fs::read(a.path().join(set_file_name(0))).unwrap()
    );
}

#[test]
fn files_read_back_with_valid_demos_and_consistent_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    generate(&small(7), dir.path(), 2, &|_, _| {}).unwrap();
    for s in 0..3 {
        let file = TaskSetFile::read(&dir.path().join(set_file_name(s))).unwrap();
        assert_eq!(file.trajectories.len(), 2);
        assert_eq!(file.frames.len(), 2 * (4 + 3));
        let spec = file.task_spec().unwrap();
        for t in &file.trajectories {
            assert!(t.success_at_end && !t.success_at_start);
            assert_eq!(t.keyframes.len(), 4);
            // The current frames: distinct steps, no keyframe, before the last step.
            assert_eq!(t.current_steps.len(), 3);
            assert!(t.current_steps.windows(2).all(|w| w[0] < w[1]));
            assert!(t.current_steps.iter().all(|s| !t.keyframes.contains(s)));
            assert!(
                t.current_steps
                    .iter()
                    .all(|&s| (s as usize) < t.steps.len() - 1)
            );
            // Every rendered step once, in step order.
            let mut rendered: Vec<u32> = t
                .keyframes
                .iter()
                .chain(&t.current_steps)
                .copied()
                .collect();
            rendered.sort_unstable();
            let frames: Vec<u32> = file
                .frames
                .iter()
                .filter(|f| f.realisation == t.realisation)
                .map(|f| f.step)
                .collect();
            assert_eq!(frames, rendered);
        }
        for f in &file.frames {
            assert_eq!(f.views.len(), 3);
            assert_eq!(f.anchors.len(), spec.objects.len());
            for a in &f.anchors {
                assert_eq!(a.anchor_in_world.len(), 2048);
            }
        }
    }
    // A truncated file is refused with its path in the message.
    let path = dir.path().join(set_file_name(0));
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = TaskSetFile::read(&path).unwrap_err();
    assert!(err.to_string().contains("set-0000000.mcap"), "{err}");
}

#[test]
fn the_keyframes_do_not_depend_on_the_number_of_current_frames() {
    let renderer = Renderer::new(default_cameras(40, 30).unwrap()).unwrap();
    let with = build_set(&small(3), 1, &renderer).unwrap();
    let without = build_set(
        &DatasetConfig {
            current_frames_per_trajectory: 0,
            ..small(3)
        },
        1,
        &renderer,
    )
    .unwrap();
    assert!(
        without
            .trajectories
            .iter()
            .all(|t| t.current_steps.is_empty())
    );
    let keyframes = |file: &TaskSetFile| -> Vec<FrameRecord> {
        file.frames
            .iter()
            .filter(|f| {
                file.trajectories[f.realisation as usize]
                    .keyframes
                    .contains(&f.step)
            })
            .cloned()
            .collect()
    };
    assert_eq!(keyframes(&with), without.frames);
    assert!(with.frames.len() > without.frames.len());
}

#[test]
fn training_data_never_holds_held_out_objects() {
    let dir = tempfile::tempdir().unwrap();
    let config = DatasetConfig {
        sets: 12,
        realisations: 1,
        frames_per_trajectory: 1,
        width: 16,
        height: 12,
        ..DatasetConfig::default()
    };
    generate(&config, dir.path(), 2, &|_, _| {}).unwrap();
    for s in 0..12 {
        let file = TaskSetFile::read(&dir.path().join(set_file_name(s))).unwrap();
        for o in &file.set.objects {
            assert!(
                Split::Train.allows_object(o.category, o.instance_id),
                "{:?} #{}",
                o.category,
                o.instance_id
            );
            assert!(!matching_sim::split::category_is_held_out(o.category));
        }
    }
    // The category split always contains a held-out category.
    let cat = tempfile::tempdir().unwrap();
    generate(
        &DatasetConfig {
            split: Split::Category,
            sets: 3,
            ..config
        },
        cat.path(),
        1,
        &|_, _| {},
    )
    .unwrap();
    for s in 0..3 {
        let file = TaskSetFile::read(&cat.path().join(set_file_name(s))).unwrap();
        assert!(
            file.set
                .objects
                .iter()
                .any(|o| matching_sim::split::category_is_held_out(o.category))
        );
    }
}

#[test]
fn bad_arguments_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let err = generate(
        &DatasetConfig {
            sets: 0,
            ..small(1)
        },
        dir.path(),
        1,
        &|_, _| {},
    )
    .unwrap_err();
    assert!(
        matches!(err, SimError::InvalidArgument { name: "--sets", .. }),
        "{err}"
    );
    for bad in ["3", "2/2", "1/0", "a/b", "-1/3"] {
        let err = Shard::parse(bad).unwrap_err();
        assert!(
            err.to_string().contains("--shard") && err.to_string().contains(bad),
            "{err}"
        );
    }
    assert_eq!(Shard::parse("2/5").unwrap(), Shard { index: 2, count: 5 });
    // A file where the output folder should be.
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"x").unwrap();
    let err = generate(&small(1), &file, 1, &|_, _| {}).unwrap_err();
    assert!(err.to_string().contains("not-a-dir"), "{err}");
}

#[test]
fn any_turn_layouts_cover_both_layout_levels() {
    use matching_sim::{dataset::RealisationLayouts, layout::LayoutPerturbation};
    let any = LayoutPerturbation::ANY_TURN;
    assert_eq!(
        RealisationLayouts::named("any-turn"),
        Some(RealisationLayouts::Perturb(any))
    );
    for level in [
        LayoutPerturbation::LAYOUT_EASY,
        LayoutPerturbation::LAYOUT_HARD,
    ] {
        assert!(any.rotation_rad.0 <= level.rotation_rad.0);
        assert!(any.rotation_rad.1 >= level.rotation_rad.1);
        assert_eq!(any.shift_m, level.shift_m);
    }
    assert!(RealisationLayouts::NAMES.contains("any-turn"));
    assert_eq!(RealisationLayouts::named("any"), None);
}

#[test]
fn the_json_records_carry_their_real_schemas() {
    let dir = tempfile::tempdir().unwrap();
    generate(
        &DatasetConfig {
            sets: 1,
            ..small(5)
        },
        dir.path(),
        1,
        &|_, _| {},
    )
    .unwrap();
    let bytes = std::fs::read(dir.path().join(set_file_name(0))).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let schema_of = |topic: &str| -> serde_json::Value {
        let channel = summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .unwrap();
        let schema = channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        serde_json::from_slice(&schema.data).unwrap()
    };
    // Every field of each record is described, nested types included (no placeholder).
    let set = schema_of(matching_sim::dataset::format::SET_TOPIC);
    for field in [
        "format_version",
        "family",
        "objects",
        "cameras",
        "depth_noise",
        "split",
    ] {
        assert!(set["properties"][field].is_object(), "{field}: {set}");
    }
    assert!(
        set.to_string().contains("hinged-box"),
        "the categories are named"
    );
    let trajectory = schema_of(matching_sim::dataset::format::TRAJECTORY_TOPIC);
    for field in [
        "realisation",
        "waypoints",
        "steps",
        "keyframes",
        "success_at_end",
    ] {
        assert!(
            trajectory["properties"][field].is_object(),
            "{field}: {trajectory}"
        );
    }
}
