//! The network's input: the tokens of a batch of samples in three segments (demo frames, current
//! frame, action frames), their features, their point groups and their edge lists.
//!
//! Every frame has 6 gripper nodes then 16 scene nodes, positions in that frame's gripper frame.
//! An action frame has only its 6 gripper nodes (the keypoints moved by the noisy action, in the
//! current gripper frame); its scene nodes are the current frame's, read through its spatial
//! edges.

use matching_geometry::{
    gripper::{GRIPPER_KEYPOINT_COUNT, GRIPPER_KEYPOINTS_IN_GRIPPER},
    pose::Vec3,
};
use matching_graph::{GraphFrame, SCENE_NODES};

use crate::engine::ops::{
    Edges, NO_KEY, encoding_width, positional_encoding, positional_encodings,
};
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

impl<'a> From<&'a matching_graph::KeypointGraph> for Context<'a> {
    fn from(graph: &'a matching_graph::KeypointGraph) -> Self {
        Self {
            demos: &graph.demos,
            current: &graph.current,
        }
    }
}

/// Per demo set: where its frames lie and their nodes, for the current frames' edges.
#[derive(Debug, Clone, PartialEq)]
struct DemoNodes {
    /// First row of its demo frames within the demo segment.
    row: usize,
    /// Its demo frames' nodes.
    nodes: Vec<([Vec3; FRAME_NODES], [bool; FRAME_NODES])>,
}

/// Per sample: its demo set and its current frame, for the edges of later segments.
#[derive(Debug, Clone, PartialEq)]
struct SampleNodes {
    /// Index of its demo set.
    demo_set: usize,
    /// First row of its current frame within the current segment.
    current_row: usize,
    /// Its current frame's nodes (set by [`Batch::set_current`]).
    current_positions: [Vec3; FRAME_NODES],
    current_valid: [bool; FRAME_NODES],
}

/// A batch of samples ready for the network. Its segments are set in order, each once per
/// change: the demos (once per episode at inference), the current frames (once per chunk), the
/// actions (once per denoising step).
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Demo, current, action.
    pub segments: [SegmentInput; 3],
    /// Rows of all segments.
    pub total_rows: usize,
    /// Action frames per sample.
    pub actions_per_sample: usize,
    demo_sets: Vec<DemoNodes>,
    samples: Vec<SampleNodes>,
    config: NetConfig,
    /// The action segment's edge buffers, kept between rebuilds.
    action_keys: [EdgeBuffers; 2],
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

/// One edge under construction: (key segment, key row within it, displacement key − query, type).
type Edge = (Segment, usize, Vec3, usize);

/// The buffers an [`EdgeBuilder`] fills: keys as (segment, row within it), and the displacements
/// still to encode with where their features go.
#[derive(Debug, Clone, Default, PartialEq)]
struct EdgeBuffers {
    keys: Vec<(Segment, usize)>,
    pending: Vec<(usize, [f32; 3])>,
}

/// Edge lists under construction: slots per query, keys as (segment, row within it). Built in
/// buffers that the caller hands over and gets back, so a rebuild allocates nothing; the
/// displacements' positional encodings are computed together at the end.
struct EdgeBuilder {
    slots: usize,
    buffers: EdgeBuffers,
    features: Vec<f32>,
    frequencies: usize,
}

impl EdgeBuilder {
    fn new(slots: usize, frequencies: usize) -> Self {
        Self::reusing(slots, frequencies, EdgeBuffers::default(), Vec::new())
    }

    /// A builder writing into `buffers` and `features` (cleared).
    fn reusing(
        slots: usize,
        frequencies: usize,
        mut buffers: EdgeBuffers,
        mut features: Vec<f32>,
    ) -> Self {
        buffers.keys.clear();
        buffers.pending.clear();
        features.clear();
        Self {
            slots,
            buffers,
            features,
            frequencies,
        }
    }

    /// Adds one query's edges, packed into its first slots.
    fn push_query(&mut self, edges: impl IntoIterator<Item = Edge>) {
        self.push_query_placed(edges.into_iter().map(Some));
    }

    /// Adds one query's edges, slot by slot (`None`: the slot is unused); missing trailing slots
    /// are unused.
    fn push_query_placed(&mut self, edges: impl IntoIterator<Item = Option<Edge>>) {
        let width = encoding_width(self.frequencies) + EDGE_TYPES;
        let pe = encoding_width(self.frequencies);
        let start = self.features.len();
        self.features.resize(start + self.slots * width, 0.0);
        let mut edges = edges.into_iter();
        for s in 0..self.slots {
            match edges.next().flatten() {
                Some((segment, row, delta, kind)) => {
                    self.buffers.keys.push((segment, row));
                    let at = start + s * width;
                    self.buffers.pending.push((at, delta.to_array()));
                    self.features[at + pe + kind] = 1.0;
                }
                None => self.buffers.keys.push((Segment::Action, usize::MAX)),
            }
        }
        debug_assert!(edges.next().is_none(), "more edges than slots");
    }

    /// Writes the edges into `edges` and `features` (global rows from the segments' offsets);
    /// returns the buffers for reuse.
    fn finish_into(
        mut self,
        segment: Segment,
        offsets: [usize; 3],
        total_rows: usize,
        edges: &mut Edges,
        features: &mut Vec<f32>,
    ) -> EdgeBuffers {
        positional_encodings(&mut self.features, &self.buffers.pending, self.frequencies);
        edges.keys.clear();
        edges
            .keys
            .extend(self.buffers.keys.iter().map(|&(segment, row)| {
                if row == usize::MAX {
                    NO_KEY
                } else {
                    (offsets[segment as usize] + row) as u32
                }
            }));
        edges.index(self.slots, total_rows, offsets[segment as usize]);
        *features = self.features;
        self.buffers
    }
}

/// Appends the encoded points of `frame`'s groups to `seg`, one group per token.
fn push_groups(seg: &mut SegmentInput, frame: &GraphFrame, frequencies: usize) {
    let pw = encoding_width(frequencies);
    let mut pending = Vec::new();
    for node in 0..FRAME_NODES {
        if node >= GRIPPER_KEYPOINT_COUNT {
            let n = node - GRIPPER_KEYPOINT_COUNT;
            if frame.nodes[n].is_some() {
                for p in &frame.groups[n] {
                    let start = seg.point_features.len();
                    seg.point_features.resize(start + pw, 0.0);
                    pending.push((start, p.to_array()));
                }
            }
        }
        seg.group_offsets
            .push((seg.point_features.len() / pw) as u32);
    }
    positional_encodings(&mut seg.point_features, &pending, frequencies);
}

/// The spatial edges of query `q` of a frame whose tokens start at `base` of `segment`: slot `k`
/// is node `k` (a dense frame), unused where the node is missing (but never for `q` itself).
fn spatial_edges<'a>(
    segment: Segment,
    base: usize,
    positions: &'a [Vec3; FRAME_NODES],
    valid: &'a [bool; FRAME_NODES],
    q: usize,
) -> impl Iterator<Item = Option<Edge>> + 'a {
    (0..FRAME_NODES).map(move |k| {
        (valid[k] || k == q).then(|| (segment, base + k, positions[k] - positions[q], EDGE_SPATIAL))
    })
}

impl Batch {
    /// The segments of `samples`, with room for `actions_per_sample` action frames each (set them
    /// with [`Batch::set_actions`]).
    pub fn new(config: &NetConfig, samples: &[Context<'_>], actions_per_sample: usize) -> Self {
        let demos: Vec<&[Vec<GraphFrame>]> = samples.iter().map(|s| s.demos).collect();
        let mut batch = Self::with_demos(config, &demos, actions_per_sample);
        let currents: Vec<&GraphFrame> = samples.iter().map(|s| s.current).collect();
        batch.set_current(&currents);
        batch
    }

    /// The demo segment of samples with `demos[sample]`; set the current frames next.
    pub fn with_demos(
        config: &NetConfig,
        demos: &[&[Vec<GraphFrame>]],
        actions_per_sample: usize,
    ) -> Self {
        let one_each: Vec<usize> = (0..demos.len()).collect();
        Self::with_shared_demos(config, demos, &one_each, actions_per_sample)
    }

    /// The demo segment of `demo_of_sample.len()` samples where sample `s` reads the demo set
    /// `demos[demo_of_sample[s]]`: a demo set that several samples share is encoded once for
    /// all of them (the demo tokens never read a sample's own tokens). Set the current frames
    /// next.
    pub fn with_shared_demos(
        config: &NetConfig,
        demos: &[&[Vec<GraphFrame>]],
        demo_of_sample: &[usize],
        actions_per_sample: usize,
    ) -> Self {
        assert!(
            demo_of_sample.iter().all(|&d| d < demos.len()),
            "a sample's demo set out of range"
        );
        let nf = config.node_frequencies;
        let ef = config.edge_frequencies;
        let mut demo = SegmentInput::default();
        let mut spatial = EdgeBuilder::new(FRAME_NODES, ef);
        let mut identity = EdgeBuilder::new(3, ef);
        demo.group_offsets.push(0);
        let mut demo_sets = Vec::with_capacity(demos.len());
        for sample_demos in demos {
            let frames: Vec<(usize, usize, &GraphFrame)> = sample_demos
                .iter()
                .enumerate()
                .flat_map(|(d, frames)| frames.iter().enumerate().map(move |(t, f)| (d, t, f)))
                .collect();
            let demo_base = demo.rows;
            let nodes: Vec<_> = frames.iter().map(|(_, _, f)| frame_nodes(f)).collect();
            for (fi, &(d, t, frame)) in frames.iter().enumerate() {
                let (positions, valid) = &nodes[fi];
                let base = demo_base + fi * FRAME_NODES;
                let len = sample_demos[d].len();
                push_groups(&mut demo, frame, config.encoder.frequencies);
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
                    spatial.push_query_placed(spatial_edges(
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
                        let of = fi.wrapping_add(other).wrapping_sub(t);
                        if other < len && nodes[of].1[q] {
                            id.push((
                                Segment::Demo,
                                demo_base + of * FRAME_NODES + q,
                                nodes[of].0[q] - positions[q],
                                kind,
                            ));
                        }
                    }
                    identity.push_query(id);
                }
            }
            demo.rows += frames.len() * FRAME_NODES;
            demo_sets.push(DemoNodes {
                row: demo_base,
                nodes,
            });
        }
        let samples: Vec<SampleNodes> = demo_of_sample
            .iter()
            .enumerate()
            .map(|(i, &demo_set)| SampleNodes {
                demo_set,
                current_row: i * FRAME_NODES,
                current_positions: [Vec3::ZERO; FRAME_NODES],
                current_valid: [false; FRAME_NODES],
            })
            .collect();
        let current_rows = samples.len() * FRAME_NODES;
        let action_rows = samples.len() * actions_per_sample * GRIPPER_KEYPOINT_COUNT;
        let offsets = [0, demo.rows, demo.rows + current_rows];
        let total_rows = demo.rows + current_rows + action_rows;
        spatial.finish_into(
            Segment::Demo,
            offsets,
            total_rows,
            &mut demo.spatial,
            &mut demo.spatial_features,
        );
        identity.finish_into(
            Segment::Demo,
            offsets,
            total_rows,
            &mut demo.identity,
            &mut demo.identity_features,
        );
        let current = SegmentInput {
            row_offset: offsets[1],
            rows: current_rows,
            ..SegmentInput::default()
        };
        let action = SegmentInput {
            row_offset: offsets[2],
            rows: action_rows,
            ..SegmentInput::default()
        };
        Self {
            segments: [demo, current, action],
            total_rows,
            actions_per_sample,
            demo_sets,
            samples,
            config: *config,
            action_keys: Default::default(),
        }
    }

    fn offsets(&self) -> [usize; 3] {
        [0, self.segments[1].row_offset, self.segments[2].row_offset]
    }

    /// Sets the current segment: `currents[sample]`.
    pub fn set_current(&mut self, currents: &[&GraphFrame]) {
        assert_eq!(currents.len(), self.samples(), "current frames per batch");
        let (nf, ef) = (self.config.node_frequencies, self.config.edge_frequencies);
        let max_demo_frames = self
            .demo_sets
            .iter()
            .map(|d| d.nodes.len())
            .max()
            .unwrap_or(0);
        let mut spatial = EdgeBuilder::new(FRAME_NODES, ef);
        let mut identity = EdgeBuilder::new(1 + max_demo_frames, ef);
        let mut current = SegmentInput {
            row_offset: self.segments[1].row_offset,
            rows: self.segments[1].rows,
            ..SegmentInput::default()
        };
        current.group_offsets.push(0);
        for (sample, frame) in self.samples.iter_mut().zip(currents) {
            let (positions, valid) = frame_nodes(frame);
            let base = sample.current_row;
            push_groups(&mut current, frame, self.config.encoder.frequencies);
            for q in 0..FRAME_NODES {
                push_token(
                    &mut current.features,
                    nf,
                    &Token {
                        position: positions[q],
                        gripper: sign(frame.gripper_closed),
                        node: q,
                        segment: Segment::Current,
                        valid: valid[q],
                        displacement: Vec3::ZERO,
                        level: 0.0,
                        time: 0.0,
                    },
                );
                spatial.push_query_placed(spatial_edges(
                    Segment::Current,
                    base,
                    &positions,
                    &valid,
                    q,
                ));
                let mut id = vec![(Segment::Current, base + q, Vec3::ZERO, EDGE_SELF)];
                let demo_set = &self.demo_sets[sample.demo_set];
                for (fi, (p, v)) in demo_set.nodes.iter().enumerate() {
                    if v[q] {
                        id.push((
                            Segment::Demo,
                            demo_set.row + fi * FRAME_NODES + q,
                            p[q] - positions[q],
                            EDGE_CURRENT_FROM_DEMO,
                        ));
                    }
                }
                identity.push_query(id);
            }
            sample.current_positions = positions;
            sample.current_valid = valid;
        }
        let (offsets, total) = (self.offsets(), self.total_rows);
        spatial.finish_into(
            Segment::Current,
            offsets,
            total,
            &mut current.spatial,
            &mut current.spatial_features,
        );
        identity.finish_into(
            Segment::Current,
            offsets,
            total,
            &mut current.identity,
            &mut current.identity_features,
        );
        self.segments[1] = current;
    }

    /// Samples in the batch.
    pub fn samples(&self) -> usize {
        self.samples.len()
    }

    /// Sets the action segment: `actions[sample · actions_per_sample + k]`. Reuses the
    /// segment's buffers: after the first call, this allocates nothing.
    pub fn set_actions(&mut self, actions: &[ActionNodes]) {
        let k_count = self.actions_per_sample;
        assert_eq!(actions.len(), self.samples() * k_count, "actions per batch");
        let nf = self.config.node_frequencies;
        let ef = self.config.edge_frequencies;
        let (offsets, total) = (self.offsets(), self.total_rows);
        let seg = &mut self.segments[Segment::Action as usize];
        let [spatial_keys, identity_keys] = std::mem::take(&mut self.action_keys);
        let mut spatial = EdgeBuilder::reusing(
            FRAME_NODES,
            ef,
            spatial_keys,
            std::mem::take(&mut seg.spatial_features),
        );
        let mut identity = EdgeBuilder::reusing(
            1 + k_count,
            ef,
            identity_keys,
            std::mem::take(&mut seg.identity_features),
        );
        seg.features.clear();
        seg.point_features.clear();
        seg.group_offsets.clear();
        seg.group_offsets.resize(seg.rows + 1, 0);
        for (s, cur) in self.samples.iter().enumerate() {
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
                            displacement: p - cur.current_positions[q],
                            level: a.level,
                            time: (k + 1) as f32 / k_count as f32,
                        },
                    );
                    // Spatial: this frame's gripper nodes, then the current frame's scene nodes.
                    let own = (0..GRIPPER_KEYPOINT_COUNT)
                        .map(|j| (Segment::Action, base + j, a.keypoints[j] - p, EDGE_SPATIAL));
                    let scene = (GRIPPER_KEYPOINT_COUNT..FRAME_NODES)
                        .filter(|&n| cur.current_valid[n])
                        .map(|n| {
                            (
                                Segment::Current,
                                cur.current_row + n,
                                cur.current_positions[n] - p,
                                EDGE_ACTION_FROM_SCENE,
                            )
                        });
                    spatial.push_query(own.chain(scene));
                    // Identity: itself, the current gripper node, the same node earlier.
                    let fixed = [
                        (Segment::Action, base + q, Vec3::ZERO, EDGE_SELF),
                        (
                            Segment::Current,
                            cur.current_row + q,
                            cur.current_positions[q] - p,
                            EDGE_ACTION_FROM_CURRENT,
                        ),
                    ];
                    let earlier = (0..k).map(|j| {
                        (
                            Segment::Action,
                            sample_base + j * GRIPPER_KEYPOINT_COUNT + q,
                            frames[j].keypoints[q] - p,
                            EDGE_ACTION_FROM_ACTION,
                        )
                    });
                    identity.push_query(fixed.into_iter().chain(earlier));
                }
            }
        }
        let spatial_keys = spatial.finish_into(
            Segment::Action,
            offsets,
            total,
            &mut seg.spatial,
            &mut seg.spatial_features,
        );
        let identity_keys = identity.finish_into(
            Segment::Action,
            offsets,
            total,
            &mut seg.identity,
            &mut seg.identity_features,
        );
        self.action_keys = [spatial_keys, identity_keys];
    }
}
