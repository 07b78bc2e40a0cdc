//! Pins the size and alignment of every wire type: a change here is a schema change.

use matching_ipc_schema::*;

macro_rules! pin {
    ($t:ty, $size:expr, $align:expr) => {
        assert_eq!(
            std::mem::size_of::<$t>(),
            $size,
            "size of {}",
            stringify!($t)
        );
        assert_eq!(
            std::mem::align_of::<$t>(),
            $align,
            "alignment of {}",
            stringify!($t)
        );
    };
}

#[test]
fn sizes_and_alignments_are_pinned() {
    pin!(MessageHeader, 24, 8);
    pin!(CameraInfo, 56, 4);
    pin!(CloudPoint, 24, 4);
    pin!(SceneFrameHeader, 288, 8);
    pin!(RobotState, 96, 8);
    pin!(KeypointFrame, 6488, 4);
    pin!(KeypointGraphHeader, 136, 8);
    pin!(Action, 32, 4);
    pin!(ChunkRequest, 320, 8);
    pin!(ActionChunk, 328, 8);
    pin!(ArmCommand, 112, 8);
    pin!(DemoFrameHeader, 328, 8);
    pin!(DemoAck, 48, 8);
    pin!(EpisodeControl, 56, 8);
    pin!(EpisodeAck, 40, 8);
    pin!(Heartbeat, 112, 8);
}

#[test]
#[allow(unsafe_code)]
fn type_names_are_versioned() {
    use iceoryx2::prelude::ZeroCopySend;
    // SAFETY: `type_name` only returns the `&'static str` given in `#[type_name]`; it is unsafe
    // to implement (the name must identify the layout), not to call.
    let names = [
        unsafe { <SceneFrameHeader as ZeroCopySend>::type_name() },
        unsafe { <CloudPoint as ZeroCopySend>::type_name() },
        unsafe { <ArmCommand as ZeroCopySend>::type_name() },
    ];
    assert_eq!(
        names,
        [
            "matchingd/SceneFrameHeaderV1",
            "matchingd/CloudPointV1",
            "matchingd/ArmCommandV1"
        ]
    );
}

#[test]
fn every_code_set_has_distinct_names_and_values() {
    for (set, codes) in matching_ipc_schema::layout::code_sets() {
        let names: std::collections::BTreeSet<_> = codes.iter().map(|(n, _)| n).collect();
        let values: std::collections::BTreeSet<_> = codes.iter().map(|(_, v)| v).collect();
        assert_eq!(names.len(), codes.len(), "{set}: a name twice");
        assert_eq!(values.len(), codes.len(), "{set}: a value twice");
    }
}

#[test]
fn the_committed_wire_layout_is_current() {
    let committed = include_str!("../wire-layout.json");
    assert!(
        committed == matching_ipc_schema::layout::wire_layout_json(),
        "ipc-schema/wire-layout.json is stale: run `cargo run -p matching-ipc-schema --example wire-layout > ipc-schema/wire-layout.json`"
    );
}

#[test]
fn every_field_is_described() {
    // A field left out of `layout::wire_layouts` would leave a gap wider than padding.
    for t in matching_ipc_schema::layout::wire_layouts() {
        let mut end = 0;
        for f in &t.fields {
            assert!(f.offset >= end, "{}.{} overlaps", t.name, f.name);
            assert!(f.offset - end < 8, "{}: gap before {}", t.name, f.name);
            end = f.offset + f.size;
        }
        assert!(t.size - end < 8, "{}: gap at the end", t.name);
    }
}
