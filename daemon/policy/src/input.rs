//! The network's input: the tokens of a batch of samples in three segments (demo frames, current
//! frame, action frames), their features, their point groups and their edge lists.
//!
//! Every frame has 6 gripper nodes then 16 scene nodes, positions in that frame's gripper frame.
//! An action frame has only its 6 gripper nodes (the keypoints moved by the noisy action, in the
//! current gripper frame); its scene nodes are the current frame's, read through its spatial
//! edges.

use matching_correspond::{GraphFrame, SCENE_NODES};
use matching_geometry::{
    gripper::{GRIPPER_KEYPOINT_COUNT, GRIPPER_KEYPOINTS_IN_GRIPPER},
    pose::Vec3,
};

use crate::engine::ops::{Edges, NO_KEY, encoding_width, positional_encoding};
use crate::network::NetConfig;

/// Nodes per demo or current frame.
pub const FRAME_NODES: usize = GRIPPER_KEYPOINT_COUNT + SCENE_NODES;
/// Edge types (one-hot in each edge's features).
pub const EDGE_TYPES: usize = 8;
const EDGE_SPATIAL: usize = 0;
const EDGE_SELF: usize = 1;
const EDGE_DEMO_PREVIOUS: usize = 2;
const EDGE_DEMO_NEXT: usize = 3;
const EDGE_CURRENT_FROM_DEMO: usize = 4;
const EDGE_ACTION_FROM_CURRENT: usize = 5;
const EDGE_ACTION_FROM_ACTION: usize = 6;
const EDGE_ACTION_FROM_SCENE: usize = 7;
/// Octaves of the diffusion-level embedding.
const LEVEL_FREQUENCIES: usize = 8;

/// The three segments, in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Segment {
    /// Demo frames (read nothing later).
    Demo = 0,
    /// The current frame (reads the demos).
    Current = 1,
    /// The action frames (read the current frame and earlier actions).
    Action = 2,
}

impl Segment {
    /// All segments in order.
    pub const ALL: [Segment; 3] = [Segment::Demo, Segment::Current, Segment::Action];
}

/// Width of a token's feature row (everything but the local geometry feature):
/// position encoding, gripper state, node kind (7), segment (3), validity, action displacement
/// (3), diffusion level (16), time.
pub const fn token_feature_width(node_frequencies: usize) -> usize {
    encoding_width(node_frequencies) + 1 + 7 + 3 + 1 + 3 + 2 * LEVEL_FREQUENCIES + 1
}

/// One segment's tokens.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegmentInput {
    /// Its first global row.
    pub row_offset: usize,
    /// Its tokens.
    pub rows: usize,
    /// `[rows, token_feature_width]`.
    pub features: Vec<f32>,
    /// Encoded point positions of every token's group, `[points, point_feature_width]`.
    pub point_features: Vec<f32>,
    /// Token `r`'s points are rows `group_offsets[r]..group_offsets[r + 1]`.
    pub group_offsets: Vec<u32>,
    /// Spatial (within-frame) edges.
    pub spatial: Edges,
    /// `[queries · slots, edge_feature_width]`.
    pub spatial_features: Vec<f32>,
    /// Identity (across-frame) edges.
    pub identity: Edges,
    /// `[queries · slots, edge_feature_width]`.
    pub identity_features: Vec<f32>,
}

/// One action frame's gripper nodes as the network sees them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionNodes {
    /// The gripper keypoints moved by the (noisy) action, current gripper frame, metres.
    pub keypoints: [Vec3; GRIPPER_KEYPOINT_COUNT],
    /// The (noisy) gripper value, +1 closed, −1 open.
    pub gripper: f32,
    /// The diffusion level, t / T in [0, 1].
    pub level: f32,
}

/// One sample's context: its demos (each reduced to its demo frames) and the current frame.
#[derive(Debug, Clone, Copy)]
pub struct Context<'a> {
    /// `demos[d][t]`.
    pub demos: &'a [Vec<GraphFrame>],
    /// The current frame.
    pub current: &'a GraphFrame,
}

/// Per sample: where its current frame lies and its nodes, for its action edges.
#[derive(Debug, Clone, PartialEq)]
struct CurrentNodes {
    row: usize,
    positions: [Vec3; FRAME_NODES],
    valid: [bool; FRAME_NODES],
}

/// A batch of samples ready for the network.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Demo, current, action.
    pub segments: [SegmentInput; 3],
    /// Rows of all segments.
    pub total_rows: usize,
    /// Action frames per sample.
    pub actions_per_sample: usize,
    current: Vec<CurrentNodes>,
    config: NetConfig,
}

/// A frame's nodes: positions (gripper frame) and validity, gripper nodes first.
fn frame_nodes(frame: &GraphFrame) -> ([Vec3; FRAME_NODES], [bool; FRAME_NODES]) {
    let mut positions = [Vec3::ZERO; FRAME_NODES];
    let mut valid = [false; FRAME_NODES];
    for (i, k) in GRIPPER_KEYPOINTS_IN_GRIPPER.iter().enumerate() {
        positions[i] = *k;
        valid[i] = true;
    }
    for (n, node) in frame.nodes.iter().enumerate() {
        if let Some(p) = node {
            positions[GRIPPER_KEYPOINT_COUNT + n] = *p;
            valid[GRIPPER_KEYPOINT_COUNT + n] = true;
        }
    }
    (positions, valid)
}

fn sign(closed: bool) -> f32 {
    if closed { 1.0 } else { -1.0 }
}

/// What a token's feature row says.
struct Token {
    position: Vec3,
    gripper: f32,
    node: usize,
    segment: Segment,
    valid: bool,
    displacement: Vec3,
    level: f32,
    time: f32,
}

fn push_token(out: &mut Vec<f32>, frequencies: usize, t: &Token) {
    let start = out.len();
    out.resize(start + token_feature_width(frequencies), 0.0);
    let row = &mut out[start..];
    let pe = encoding_width(frequencies);
    positional_encoding(&mut row[..pe], t.position.to_array(), frequencies);
    row[pe] = t.gripper;
    row[pe + 1 + t.node.min(GRIPPER_KEYPOINT_COUNT)] = 1.0;
    row[pe + 8 + t.segment as usize] = 1.0;
    row[pe + 11] = if t.valid { 1.0 } else { 0.0 };
    row[pe + 12..pe + 15].copy_from_slice(&t.displacement.to_array());
    let mut a = std::f32::consts::FRAC_PI_2;
    for i in 0..LEVEL_FREQUENCIES {
        let (s, c) = crate::engine::math::sin_cos(a * t.level);
        row[pe + 15 + 2 * i] = s;
        row[pe + 16 + 2 * i] = c;
        a *= 2.0;
    }
    row[pe + 15 + 2 * LEVEL_FREQUENCIES] = t.time;
}

/// Edge lists under construction: slots per query, global-row keys tagged by segment.
struct EdgeBuilder {
    slots: usize,
    keys: Vec<(Segment, usize)>,
    features: Vec<f32>,
    frequencies: usize,
}

impl EdgeBuilder {
    fn new(slots: usize, frequencies: usize) -> Self {
        Self {
            slots,
            keys: Vec::new(),
            features: Vec::new(),
            frequencies,
        }
    }

    /// Adds one query's edges: (key segment, key row within it, displacement key − query, type).
    fn push_query(&mut self, edges: &[(Segment, usize, Vec3, usize)]) {
        debug_assert!(edges.len() <= self.slots);
        let width = encoding_width(self.frequencies) + EDGE_TYPES;
        for s in 0..self.slots {
            let start = self.features.len();
            self.features.resize(start + width, 0.0);
            match edges.get(s) {
                Some(&(segment, row, delta, kind)) => {
                    self.keys.push((segment, row));
                    let pe = encoding_width(self.frequencies);
                    positional_encoding(
                        &mut self.features[start..start + pe],
                        delta.to_array(),
                        self.frequencies,
                    );
                    self.features[start + pe + kind] = 1.0;
                }
                None => self.keys.push((Segment::Action, usize::MAX)),
            }
        }
    }

    fn finish(self, offsets: [usize; 3], total_rows: usize) -> (Edges, Vec<f32>) {
        let keys = self
            .keys
            .into_iter()
            .map(|(segment, row)| {
                if row == usize::MAX {
                    NO_KEY
                } else {
                    (offsets[segment as usize] + row) as u32
                }
            })
            .collect();
        (Edges::new(self.slots, keys, total_rows), self.features)
    }
}

impl Batch {
    /// The demo and current segments of `samples`, with room for `actions_per_sample` action
    /// frames each (set them with [`Batch::set_actions`]).
    pub fn new(config: &NetConfig, samples: &[Context<'_>], actions_per_sample: usize) -> Self {
        let nf = config.node_frequencies;
        let ef = config.edge_frequencies;
        let pf = config.encoder.frequencies;
        let pw = encoding_width(pf);
        let max_demo_frames = samples
            .iter()
            .map(|s| s.demos.iter().map(Vec::len).sum::<usize>())
            .max()
            .unwrap_or(0);
        let mut demo = SegmentInput::default();
        let mut current = SegmentInput::default();
        let mut demo_spatial = EdgeBuilder::new(FRAME_NODES, ef);
        let mut demo_identity = EdgeBuilder::new(3, ef);
        let mut current_spatial = EdgeBuilder::new(FRAME_NODES, ef);
        let mut current_identity = EdgeBuilder::new(1 + max_demo_frames, ef);
        demo.group_offsets.push(0);
        current.group_offsets.push(0);
        let mut current_nodes = Vec::with_capacity(samples.len());

        let push_groups = |seg: &mut SegmentInput, frame: &GraphFrame| {
            for node in 0..FRAME_NODES {
                if node >= GRIPPER_KEYPOINT_COUNT {
                    let n = node - GRIPPER_KEYPOINT_COUNT;
                    if frame.nodes[n].is_some() {
                        for p in &frame.groups[n] {
                            let start = seg.point_features.len();
                            seg.point_features.resize(start + pw, 0.0);
                            positional_encoding(&mut seg.point_features[start..], p.to_array(), pf);
                        }
                    }
                }
                let points = seg.point_features.len() / pw;
                seg.group_offsets.push(points as u32);
            }
        };
        let spatial_edges = |segment: Segment,
                             base: usize,
                             positions: &[Vec3; FRAME_NODES],
                             valid: &[bool; FRAME_NODES],
                             q: usize| {
            (0..FRAME_NODES)
                .filter(|&k| valid[k] || k == q)
                .map(|k| (segment, base + k, positions[k] - positions[q], EDGE_SPATIAL))
                .collect::<Vec<_>>()
        };

        for sample in samples {
            let frames: Vec<(usize, usize, &GraphFrame)> = sample
                .demos
                .iter()
                .enumerate()
                .flat_map(|(d, frames)| frames.iter().enumerate().map(move |(t, f)| (d, t, f)))
                .collect();
            let demo_base = demo.rows;
            let nodes: Vec<_> = frames.iter().map(|(_, _, f)| frame_nodes(f)).collect();
            for (fi, &(d, t, frame)) in frames.iter().enumerate() {
                let (positions, valid) = &nodes[fi];
                let base = demo_base + fi * FRAME_NODES;
                let len = sample.demos[d].len();
                push_groups(&mut demo, frame);
                for q in 0..FRAME_NODES {
                    push_token(
                        &mut demo.features,
                        nf,
                        &Token {
                            position: positions[q],
                            gripper: sign(frame.gripper_closed),
                            node: q,
                            segment: Segment::Demo,
                            valid: valid[q],
                            displacement: Vec3::ZERO,
                            level: 0.0,
                            time: if len > 1 {
                                t as f32 / (len - 1) as f32
                            } else {
                                0.0
                            },
                        },
                    );
                    demo_spatial.push_query(&spatial_edges(
                        Segment::Demo,
                        base,
                        positions,
                        valid,
                        q,
                    ));
                    let mut id = vec![(Segment::Demo, base + q, Vec3::ZERO, EDGE_SELF)];
                    for (other, kind) in [
                        (t.wrapping_sub(1), EDGE_DEMO_PREVIOUS),
                        (t + 1, EDGE_DEMO_NEXT),
                    ] {
                        if other < len && nodes[fi + other - t].1[q] {
                            let of = fi + other - t;
                            id.push((
                                Segment::Demo,
                                demo_base + of * FRAME_NODES + q,
                                nodes[of].0[q] - positions[q],
                                kind,
                            ));
                        }
                    }
                    demo_identity.push_query(&id);
                }
            }
            demo.rows += frames.len() * FRAME_NODES;

            let (positions, valid) = frame_nodes(sample.current);
            let base = current.rows;
            push_groups(&mut current, sample.current);
            for q in 0..FRAME_NODES {
                push_token(
                    &mut current.features,
                    nf,
                    &Token {
                        position: positions[q],
                        gripper: sign(sample.current.gripper_closed),
                        node: q,
                        segment: Segment::Current,
                        valid: valid[q],
                        displacement: Vec3::ZERO,
                        level: 0.0,
                        time: 0.0,
                    },
                );
                current_spatial.push_query(&spatial_edges(
                    Segment::Current,
                    base,
                    &positions,
                    &valid,
                    q,
                ));
                let mut id = vec![(Segment::Current, base + q, Vec3::ZERO, EDGE_SELF)];
                for (fi, (p, v)) in nodes.iter().enumerate() {
                    if v[q] {
                        id.push((
                            Segment::Demo,
                            demo_base + fi * FRAME_NODES + q,
                            p[q] - positions[q],
                            EDGE_CURRENT_FROM_DEMO,
                        ));
                    }
                }
                current_identity.push_query(&id);
            }
            current_nodes.push(CurrentNodes {
                row: base,
                positions,
                valid,
            });
            current.rows += FRAME_NODES;
        }
        let action_rows = samples.len() * actions_per_sample * GRIPPER_KEYPOINT_COUNT;
        let offsets = [0, demo.rows, demo.rows + current.rows];
        let total_rows = demo.rows + current.rows + action_rows;
        current.row_offset = offsets[1];
        (demo.spatial, demo.spatial_features) = demo_spatial.finish(offsets, total_rows);
        (demo.identity, demo.identity_features) = demo_identity.finish(offsets, total_rows);
        (current.spatial, current.spatial_features) = current_spatial.finish(offsets, total_rows);
        (current.identity, current.identity_features) =
            current_identity.finish(offsets, total_rows);
        let action = SegmentInput {
            row_offset: offsets[2],
            rows: action_rows,
            ..SegmentInput::default()
        };
        Self {
            segments: [demo, current, action],
            total_rows,
            actions_per_sample,
            current: current_nodes,
            config: *config,
        }
    }

    /// Samples in the batch.
    pub fn samples(&self) -> usize {
        self.current.len()
    }

    /// Sets the action segment: `actions[sample · actions_per_sample + k]`.
    pub fn set_actions(&mut self, actions: &[ActionNodes]) {
        let k_count = self.actions_per_sample;
        assert_eq!(actions.len(), self.samples() * k_count, "actions per batch");
        let nf = self.config.node_frequencies;
        let ef = self.config.edge_frequencies;
        let mut spatial = EdgeBuilder::new(FRAME_NODES, ef);
        let mut identity = EdgeBuilder::new(1 + k_count, ef);
        let seg = &mut self.segments[Segment::Action as usize];
        seg.features.clear();
        seg.point_features.clear();
        seg.group_offsets.clear();
        seg.group_offsets.resize(seg.rows + 1, 0);
        for (s, cur) in self.current.iter().enumerate() {
            let frames = &actions[s * k_count..(s + 1) * k_count];
            let sample_base = s * k_count * GRIPPER_KEYPOINT_COUNT;
            for (k, a) in frames.iter().enumerate() {
                let base = sample_base + k * GRIPPER_KEYPOINT_COUNT;
                for q in 0..GRIPPER_KEYPOINT_COUNT {
                    let p = a.keypoints[q];
                    push_token(
                        &mut seg.features,
                        nf,
                        &Token {
                            position: p,
                            gripper: a.gripper,
                            node: q,
                            segment: Segment::Action,
                            valid: true,
                            displacement: p - cur.positions[q],
                            level: a.level,
                            time: (k + 1) as f32 / k_count as f32,
                        },
                    );
                    let mut sp: Vec<_> = (0..GRIPPER_KEYPOINT_COUNT)
                        .map(|j| (Segment::Action, base + j, a.keypoints[j] - p, EDGE_SPATIAL))
                        .collect();
                    sp.extend(
                        (GRIPPER_KEYPOINT_COUNT..FRAME_NODES)
                            .filter(|&n| cur.valid[n])
                            .map(|n| {
                                (
                                    Segment::Current,
                                    cur.row + n,
                                    cur.positions[n] - p,
                                    EDGE_ACTION_FROM_SCENE,
                                )
                            }),
                    );
                    spatial.push_query(&sp);
                    let mut id = vec![
                        (Segment::Action, base + q, Vec3::ZERO, EDGE_SELF),
                        (
                            Segment::Current,
                            cur.row + q,
                            cur.positions[q] - p,
                            EDGE_ACTION_FROM_CURRENT,
                        ),
                    ];
                    id.extend((0..k).map(|j| {
                        (
                            Segment::Action,
                            sample_base + j * GRIPPER_KEYPOINT_COUNT + q,
                            frames[j].keypoints[q] - p,
                            EDGE_ACTION_FROM_ACTION,
                        )
                    }));
                    identity.push_query(&id);
                }
            }
        }
        let offsets = [0, self.segments[1].row_offset, self.segments[2].row_offset];
        let total = self.total_rows;
        let seg = &mut self.segments[Segment::Action as usize];
        (seg.spatial, seg.spatial_features) = spatial.finish(offsets, total);
        (seg.identity, seg.identity_features) = identity.finish(offsets, total);
    }
}
