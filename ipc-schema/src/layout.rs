//! A machine-readable description of the wire types (size, alignment, iceoryx2 type name and each
//! field's offset and size), of the schema's constants, of its enumerated codes (status, hold,
//! episode command, role) and of the drop reasons' names, for mirrors in other languages: the
//! Python client's ctypes structs are checked against `ipc-schema/wire-layout.json`, which
//! `cargo run -p matching-ipc-schema --example wire-layout` writes from this module.

use core::mem::{align_of, offset_of, size_of, size_of_val};

use iceoryx2::prelude::ZeroCopySend;

use crate::*;

/// One field of a wire type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldLayout {
    /// The Rust field name.
    pub name: &'static str,
    /// Byte offset from the start of the struct.
    pub offset: usize,
    /// Size in bytes.
    pub size: usize,
}

/// One wire type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeLayout {
    /// The Rust type name.
    pub name: &'static str,
    /// The iceoryx2 type name (`matchingd/NameV1`) that services are matched by.
    pub type_name: &'static str,
    /// Size in bytes.
    pub size: usize,
    /// Alignment in bytes.
    pub align: usize,
    /// The fields in declaration order.
    pub fields: Vec<FieldLayout>,
}

macro_rules! describe {
    ($t:ident { $($field:ident),* $(,)? }) => {{
        let value = $t::default();
        TypeLayout {
            name: stringify!($t),
            // SAFETY: `type_name` returns the `&'static str` given in `#[type_name]`; it is
            // unsafe to implement, not to call.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() },
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$(FieldLayout {
                name: stringify!($field),
                offset: offset_of!($t, $field),
                size: size_of_val(&value.$field),
            }),*],
        }
    }};
}

/// Every wire type, in the order of `lib.rs`.
#[allow(unsafe_code)]
pub fn wire_layouts() -> Vec<TypeLayout> {
    vec![
        describe!(MessageHeader {
            schema_version,
            reserved,
            sequence,
            capture_stamp_nanos
        }),
        describe!(CameraInfo {
            width,
            height,
            k,
            world_from_camera,
            first_point
        }),
        describe!(CloudPoint {
            position_in_world,
            rgb,
            valid,
            object_id,
            part_id,
            reserved,
            anchor
        }),
        describe!(SceneFrameHeader {
            header,
            camera_count,
            gripper_closed,
            cameras,
            world_from_gripper,
            anchor_points
        }),
        describe!(RobotState {
            header,
            world_from_gripper,
            gripper_closed,
            joint_count,
            joints,
            reserved
        }),
        describe!(KeypointFrame {
            world_from_gripper,
            gripper_closed,
            scene_nodes,
            scene_object,
            scene_valid,
            gripper_nodes,
            groups,
            group_len
        }),
        describe!(KeypointGraphHeader {
            header,
            episode_id,
            scene_sequence,
            demo_count,
            frames_per_demo,
            node_count,
            node_anchor,
            node_object
        }),
        describe!(Action {
            current_from_action,
            gripper
        }),
        describe!(ChunkRequest {
            header,
            episode_id,
            world_from_current,
            seed_count,
            seed
        }),
        describe!(ActionChunk {
            header,
            episode_id,
            request_sequence,
            world_from_current,
            count,
            actions
        }),
        describe!(ArmCommand {
            header,
            episode_id,
            world_from_gripper,
            gripper_close,
            joint_count,
            joint_targets,
            hold,
            deadline_nanos
        }),
        describe!(DemoFrameHeader {
            header,
            demo_id,
            frame_index,
            flags,
            scene
        }),
        describe!(DemoAck {
            header,
            demo_id,
            frame_index,
            status,
            persisted,
            frames_received
        }),
        describe!(EpisodeControl {
            header,
            command,
            demo_count,
            episode_id,
            demo_ids
        }),
        describe!(EpisodeAck {
            header,
            episode_id,
            status,
            reserved
        }),
        describe!(Heartbeat {
            header,
            role,
            pid,
            processed,
            dropped,
            episode_id,
            flag,
            detail,
            restarts,
            dropped_by_reason
        }),
    ]
}

/// The schema's numeric constants by name.
pub fn constants() -> Vec<(&'static str, u64)> {
    vec![
        ("SCHEMA_VERSION", u64::from(SCHEMA_VERSION)),
        ("MAX_CAMERAS", MAX_CAMERAS as u64),
        ("MAX_SCENE_POINTS", MAX_SCENE_POINTS as u64),
        ("MAX_DEMOS", MAX_DEMOS as u64),
        ("DEMO_FRAMES", DEMO_FRAMES as u64),
        ("GRAPH_FRAMES", GRAPH_FRAMES as u64),
        ("SCENE_NODES", SCENE_NODES as u64),
        ("GRIPPER_NODES", GRIPPER_NODES as u64),
        ("GROUP_POINTS", GROUP_POINTS as u64),
        ("CHUNK_ACTIONS", CHUNK_ACTIONS as u64),
        ("MAX_JOINTS", MAX_JOINTS as u64),
        ("NO_ANCHOR", u64::from(NO_ANCHOR)),
        ("DEMO_LAST_FRAME", u64::from(DEMO_LAST_FRAME)),
        ("DROP_REASONS", DROP_REASONS as u64),
    ]
}

/// The schema's enumerated codes: each set by the name its mirrors give it (the Python client's
/// class), with each code's name and value.
pub fn code_sets() -> Vec<(&'static str, Vec<(&'static str, u32)>)> {
    vec![
        (
            "Status",
            vec![
                ("OK", status::OK),
                ("BAD_SCHEMA", status::BAD_SCHEMA),
                ("BAD_MESSAGE", status::BAD_MESSAGE),
                ("STORAGE_FAILED", status::STORAGE_FAILED),
                ("UNKNOWN", status::UNKNOWN),
                ("TOO_LARGE", status::TOO_LARGE),
            ],
        ),
        (
            "Hold",
            vec![
                ("MOVING", hold::MOVING),
                ("NO_CHUNK", hold::NO_CHUNK),
                ("STALE_STATE", hold::STALE_STATE),
                ("UNREACHABLE", hold::UNREACHABLE),
                ("UPSTREAM_DOWN", hold::UPSTREAM_DOWN),
            ],
        ),
        (
            "EpisodeCommand",
            vec![("START", episode::START), ("STOP", episode::STOP)],
        ),
        (
            "Role",
            vec![
                ("SIM", role::SIM),
                ("CAPTURE", role::CAPTURE),
                ("MATCHER", role::MATCHER),
                ("POLICY", role::POLICY),
                ("PLANNER", role::PLANNER),
            ],
        ),
    ]
}

/// `entries` as the lines of a JSON object's members, `indent` spaces in.
fn json_members(entries: &[(String, String)], indent: usize) -> String {
    let pad = " ".repeat(indent);
    entries
        .iter()
        .enumerate()
        .map(|(i, (name, value))| {
            let comma = if i + 1 < entries.len() { "," } else { "" };
            format!("{pad}\"{name}\": {value}{comma}\n")
        })
        .collect()
}

/// The layouts, constants, codes and drop-reason names as pretty-printed JSON
/// (`wire-layout.json`).
pub fn wire_layout_json() -> String {
    let mut out = String::from("{\n  \"constants\": {\n");
    let constants: Vec<(String, String)> = constants()
        .into_iter()
        .map(|(name, value)| (name.to_owned(), value.to_string()))
        .collect();
    out += &json_members(&constants, 4);
    out += "  },\n  \"codes\": {\n";
    let sets: Vec<(String, String)> = code_sets()
        .into_iter()
        .map(|(set, codes)| {
            let codes: Vec<(String, String)> = codes
                .into_iter()
                .map(|(name, value)| (name.to_owned(), value.to_string()))
                .collect();
            (
                set.to_owned(),
                format!("{{\n{}    }}", json_members(&codes, 6)),
            )
        })
        .collect();
    out += &json_members(&sets, 4);
    let names: Vec<String> = drop_reason::NAMES
        .iter()
        .map(|n| format!("\"{n}\""))
        .collect();
    out += &format!(
        "  }},\n  \"drop_reason_names\": [{}],\n  \"types\": [\n",
        names.join(", ")
    );
    let layouts = wire_layouts();
    for (i, t) in layouts.iter().enumerate() {
        out += &format!(
            "    {{\n      \"name\": \"{}\",\n      \"type_name\": \"{}\",\n      \"size\": {},\n      \"align\": {},\n      \"fields\": [\n",
            t.name, t.type_name, t.size, t.align
        );
        for (j, f) in t.fields.iter().enumerate() {
            let comma = if j + 1 < t.fields.len() { "," } else { "" };
            out += &format!(
                "        {{ \"name\": \"{}\", \"offset\": {}, \"size\": {} }}{comma}\n",
                f.name, f.offset, f.size
            );
        }
        let comma = if i + 1 < layouts.len() { "," } else { "" };
        out += &format!("      ]\n    }}{comma}\n");
    }
    out += "  ]\n}\n";
    out
}
