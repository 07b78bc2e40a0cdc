//! `KeypointGraph` (matcher → policy): the header, then the frames as the sample's slice (demo
//! 0's L frames, demo 1's, then the current frame). An empty graph (no frames, no demos) is the
//! matcher's "no graph for this scene frame", which the lockstep simulator waits for.

use matching_correspond::{GraphFrame, Identity, KeypointGraph, SCENE_NODES};
use matching_geometry::{
    gripper::GRIPPER_KEYPOINTS_IN_GRIPPER,
    pose::{Vec3, pose_to_array},
};
use matching_ipc_schema::{
    DEMO_FRAMES, GROUP_POINTS, KeypointFrame, KeypointGraphHeader, MAX_DEMOS, MessageHeader,
};

use super::{Rejection, check_count, check_header, decode_pose};

// The wire's capacities are the graph's shape (`matching-graph` defines it; the wire cannot
// depend on it without taking its math crates along).
const _: () = assert!(
    matching_ipc_schema::SCENE_NODES == SCENE_NODES
        && GROUP_POINTS == matching_correspond::GROUP_POINTS
);

/// The wire form of one frame.
pub fn encode_frame(frame: &GraphFrame) -> KeypointFrame {
    let mut out = KeypointFrame {
        world_from_gripper: pose_to_array(&frame.world_from_gripper),
        gripper_closed: u32::from(frame.gripper_closed),
        scene_object: frame.node_object,
        gripper_nodes: GRIPPER_KEYPOINTS_IN_GRIPPER.map(|p| p.to_array()),
        ..KeypointFrame::default()
    };
    for (n, node) in frame.nodes.iter().enumerate() {
        if let Some(p) = node {
            out.scene_nodes[n] = p.to_array();
            out.scene_valid[n] = 1;
        }
        let group = &frame.groups[n];
        for (k, p) in group.iter().enumerate().take(GROUP_POINTS) {
            out.groups[n][k] = p.to_array();
        }
        out.group_len[n] = group.len().min(GROUP_POINTS) as u8;
    }
    out
}

/// `graph`'s frames in wire order (each demo's, then the current frame).
pub fn frames_of(graph: &KeypointGraph) -> Vec<&GraphFrame> {
    graph
        .demos
        .iter()
        .flatten()
        .chain(std::iter::once(&graph.current))
        .collect()
}

/// The matcher's answer to scene frame `scene`, graph number `sequence`: the header and frames
/// of `graph` (of `episode_id`, stamped with its capture time), or of an empty graph ("none for
/// this frame", of no episode) stamped with the frame's.
pub fn encode_answer<'g>(
    graph: Option<(&'g KeypointGraph, u64)>,
    episode_id: u64,
    scene: &MessageHeader,
    sequence: u64,
) -> (KeypointGraphHeader, Vec<&'g GraphFrame>) {
    let frames = graph.map(|(g, _)| frames_of(g)).unwrap_or_default();
    let header = encode_header(
        graph.map(|(g, _)| g),
        if graph.is_some() { episode_id } else { 0 },
        scene.sequence,
        MessageHeader::new(
            sequence,
            graph.map_or(scene.capture_stamp_nanos, |(_, stamp)| stamp),
        ),
    );
    (header, frames)
}

/// The header of `graph` (`None`: the empty "no graph" answer to scene frame `scene_sequence`).
pub fn encode_header(
    graph: Option<&KeypointGraph>,
    episode_id: u64,
    scene_sequence: u64,
    header: MessageHeader,
) -> KeypointGraphHeader {
    let identities = graph.map_or(&[][..], |g| {
        &g.identities[..g.identities.len().min(SCENE_NODES)]
    });
    let mut wire = KeypointGraphHeader {
        header,
        episode_id,
        scene_sequence,
        demo_count: graph.map_or(0, |g| g.demos.len() as u32),
        frames_per_demo: graph
            .and_then(|g| g.demos.first())
            .map_or(0, |d| d.len() as u32),
        node_count: identities.len() as u32,
        node_anchor: [0; SCENE_NODES],
        node_object: [0; SCENE_NODES],
    };
    for (n, id) in identities.iter().enumerate() {
        wire.node_anchor[n] = id.anchor;
        wire.node_object[n] = id.object;
    }
    wire
}

fn decode_frame(f: &KeypointFrame) -> Result<GraphFrame, Rejection> {
    if f.gripper_closed > 1 {
        return Err(Rejection::UnknownCode {
            field: "gripper_closed",
            code: f.gripper_closed,
        });
    }
    let mut nodes = [None; SCENE_NODES];
    for (n, slot) in nodes.iter_mut().enumerate() {
        match f.scene_valid[n] {
            0 => {}
            1 if f.scene_nodes[n].iter().all(|v| v.is_finite()) => {
                *slot = Some(Vec3::from(f.scene_nodes[n]));
            }
            1 => return Err(Rejection::NonFinite("scene node")),
            code => {
                return Err(Rejection::UnknownCode {
                    field: "scene_valid",
                    code: u32::from(code),
                });
            }
        }
    }
    let mut groups: [Vec<Vec3>; SCENE_NODES] = Default::default();
    for (n, group) in groups.iter_mut().enumerate() {
        let len = check_count(u32::from(f.group_len[n]), GROUP_POINTS, "group_len")?;
        let points = &f.groups[n][..len];
        if points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Rejection::NonFinite("group point"));
        }
        *group = points.iter().map(|p| Vec3::from(*p)).collect();
    }
    Ok(GraphFrame {
        world_from_gripper: decode_pose(&f.world_from_gripper, "world_from_gripper")?,
        gripper_closed: f.gripper_closed == 1,
        nodes,
        node_object: f.scene_object,
        groups,
    })
}

/// The graph `header` and `frames` carry (`None`: the empty "no graph" answer), checked
/// against the receiver's clock `now_nanos` (see [`check_header`]).
pub fn decode(
    header: &KeypointGraphHeader,
    frames: &[KeypointFrame],
    now_nanos: Option<u64>,
) -> Result<Option<KeypointGraph>, Rejection> {
    check_header(&header.header, now_nanos)?;
    if header.demo_count == 0 && frames.is_empty() {
        return Ok(None);
    }
    let n = check_count(header.demo_count, MAX_DEMOS, "demo_count")?;
    let nodes = check_count(header.node_count, SCENE_NODES, "node_count")?;
    let l = check_count(header.frames_per_demo, DEMO_FRAMES, "frames_per_demo")?;
    if n == 0 || l == 0 || frames.len() != n * l + 1 {
        return Err(Rejection::CountMismatch {
            field: "frames",
            count: frames.len(),
            expected: n * l + 1,
        });
    }
    let decoded = frames
        .iter()
        .map(decode_frame)
        .collect::<Result<Vec<_>, _>>()?;
    let mut decoded = decoded.into_iter();
    let demos = (0..n).map(|_| decoded.by_ref().take(l).collect()).collect();
    let current = decoded.next().ok_or(Rejection::CountMismatch {
        field: "frames",
        count: frames.len(),
        expected: n * l + 1,
    })?;
    Ok(Some(KeypointGraph {
        demos,
        current,
        identities: (0..nodes)
            .map(|n| Identity {
                object: header.node_object[n],
                anchor: header.node_anchor[n],
            })
            .collect(),
    }))
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::codec::strategies::{pose, same_pose};

    fn vec3() -> impl Strategy<Value = Vec3> {
        prop::array::uniform3(-0.5f32..0.5).prop_map(Vec3::from)
    }

    fn frame() -> impl Strategy<Value = GraphFrame> {
        (
            pose(),
            any::<bool>(),
            prop::collection::vec(prop::option::of(vec3()), SCENE_NODES),
            prop::collection::vec(prop::collection::vec(vec3(), 0..=GROUP_POINTS), SCENE_NODES),
            any::<[u8; SCENE_NODES]>(),
        )
            .prop_map(|(p, closed, nodes, groups, objects)| GraphFrame {
                world_from_gripper: p,
                gripper_closed: closed,
                nodes: std::array::from_fn(|n| nodes[n]),
                node_object: objects,
                groups: std::array::from_fn(|n| groups[n].clone()),
            })
    }

    fn graph() -> impl Strategy<Value = KeypointGraph> {
        (1..=MAX_DEMOS, 1..=DEMO_FRAMES).prop_flat_map(|(n, l)| {
            (
                prop::collection::vec(frame(), n * l + 1),
                prop::collection::vec(any::<(u8, u32)>(), 0..=SCENE_NODES),
            )
                .prop_map(move |(mut frames, identities)| {
                    let current = frames.pop().unwrap_or_else(|| unreachable!());
                    KeypointGraph {
                        demos: frames.chunks(l).map(<[GraphFrame]>::to_vec).collect(),
                        current,
                        identities: identities
                            .into_iter()
                            .map(|(object, anchor)| Identity { object, anchor })
                            .collect(),
                    }
                })
        })
    }

    /// The matcher's answer of `graph` captured at `stamp` (episode 4, scene frame 9).
    fn wire(graph: &KeypointGraph, stamp: u64) -> (KeypointGraphHeader, Vec<KeypointFrame>) {
        let scene = MessageHeader::new(9, stamp.saturating_sub(1));
        let (header, frames) = encode_answer(Some((graph, stamp)), 4, &scene, 1);
        assert_eq!(
            (
                header.episode_id,
                header.scene_sequence,
                header.header.capture_stamp_nanos
            ),
            (4, 9, stamp)
        );
        (header, frames.into_iter().map(encode_frame).collect())
    }

    fn same_frame(a: &GraphFrame, b: &GraphFrame) -> bool {
        same_pose(&a.world_from_gripper, &b.world_from_gripper)
            && a.gripper_closed == b.gripper_closed
            && a.nodes == b.nodes
            && a.node_object == b.node_object
            && a.groups == b.groups
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn a_graph_round_trips(sent in graph(), stamp in 0u64..1 << 62) {
            let (header, frames) = wire(&sent, stamp);
            let back = decode(&header, &frames, Some(stamp)).unwrap().unwrap();
            prop_assert_eq!(back.demos.len(), sent.demos.len());
            prop_assert_eq!(&back.identities, &sent.identities);
            for (a, b) in frames_of(&back).into_iter().zip(frames_of(&sent)) {
                prop_assert!(same_frame(a, b));
            }
        }
    }

    #[test]
    fn the_empty_graph_means_no_graph() {
        // The answer to a frame without a graph: of no episode, stamped with the frame's time.
        let (header, frames) = encode_answer(None, 4, &MessageHeader::new(9, 5), 1);
        assert_eq!((header.episode_id, header.scene_sequence), (0, 9));
        assert_eq!(header.header.capture_stamp_nanos, 5);
        assert!(frames.is_empty());
        assert_eq!(decode(&header, &[], Some(5)), Ok(None));
    }

    #[test]
    fn each_rejection_reason() {
        use proptest::strategy::ValueTree;
        let mut runner = proptest::test_runner::TestRunner::deterministic();
        let sent = graph().new_tree(&mut runner).unwrap().current();
        let (header, frames) = wire(&sent, 100);
        assert!(decode(&header, &frames, Some(100)).is_ok());
        let reject = |h: &KeypointGraphHeader, f: &[KeypointFrame]| decode(h, f, Some(100)).err();
        let mut nan = frames.clone();
        nan[0].scene_nodes[3] = [f32::NAN, 0.0, 0.0];
        nan[0].scene_valid[3] = 1;
        assert_eq!(
            reject(&header, &nan),
            Some(Rejection::NonFinite("scene node"))
        );
        let mut code = frames.clone();
        code[0].scene_valid[2] = 7;
        assert!(matches!(
            reject(&header, &code),
            Some(Rejection::UnknownCode {
                field: "scene_valid",
                code: 7
            })
        ));
        let mut group = frames.clone();
        group[0].group_len[0] = GROUP_POINTS as u8 + 1;
        assert!(matches!(
            reject(&header, &group),
            Some(Rejection::OverCapacity {
                field: "group_len",
                ..
            })
        ));
        let nodes = KeypointGraphHeader {
            node_count: SCENE_NODES as u32 + 1,
            ..header
        };
        assert!(matches!(
            reject(&nodes, &frames),
            Some(Rejection::OverCapacity {
                field: "node_count",
                ..
            })
        ));
        let demos = KeypointGraphHeader {
            demo_count: MAX_DEMOS as u32 + 1,
            ..header
        };
        assert!(matches!(
            reject(&demos, &frames),
            Some(Rejection::OverCapacity {
                field: "demo_count",
                ..
            })
        ));
        assert!(matches!(
            reject(&header, &frames[1..]),
            Some(Rejection::CountMismatch {
                field: "frames",
                ..
            })
        ));
        let version = KeypointGraphHeader {
            header: MessageHeader {
                schema_version: 0,
                ..header.header
            },
            ..header
        };
        assert_eq!(
            reject(&version, &frames),
            Some(Rejection::UnknownVersion(0))
        );
        let future = KeypointGraphHeader {
            header: MessageHeader::new(1, 100 + 10_000_000_000),
            ..header
        };
        assert!(matches!(
            reject(&future, &frames),
            Some(Rejection::FutureStamp { .. })
        ));
    }
}
