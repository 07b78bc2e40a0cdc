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
    pin!(KeypointGraphHeader, 48, 8);
    pin!(Action, 32, 4);
    pin!(ChunkRequest, 320, 8);
    pin!(ActionChunk, 328, 8);
    pin!(ArmCommand, 112, 8);
    pin!(DemoFrameHeader, 328, 8);
    pin!(DemoAck, 48, 8);
    pin!(EpisodeControl, 56, 8);
    pin!(EpisodeAck, 40, 8);
    pin!(Heartbeat, 64, 8);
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
