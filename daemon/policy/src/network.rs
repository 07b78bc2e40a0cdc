//! The correspondence-aware graph network: tokens of three segments (demo frames, the current
//! frame, action frames), blocks of spatial attention (within a frame, relative displacement as
//! edge bias), identity attention (along a correspondence identity across frames) and an MLP.
//!
//! Information flows demo → current → action, never back: a segment's queries only read keys of
//! its own or earlier segments. So the demo segment is encoded once per episode (while the node
//! selection holds), the current segment once per chunk, and only the action segment is re-run at
//! each denoising step — with the exact same result as a full recompute.

use std::ops::Range;

use crate::engine::{
    ops::{self, AttentionShape, AttentionTape, Edges, Operand, encoding_width},
    params::{Init, ParamSet, Rng},
};
use crate::input::{Batch, EDGE_TYPES, Segment, SegmentInput, token_feature_width};

/// Outputs per action gripper node: `[∇p_t (3), ∇p_R (3), ∇a (1)]`.
pub const OUTPUT_WIDTH: usize = 7;

/// The local geometry encoder (a PointNet over each scene node's point group).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Octaves of the positional encoding of a point's relative position.
    pub frequencies: usize,
    /// Hidden width of the per-point MLP.
    pub hidden: usize,
    /// Width of the pooled feature.
    pub width: usize,
}

/// The network's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Token width.
    pub width: usize,
    /// Attention heads (divides `width`).
    pub heads: usize,
    /// Blocks (spatial attention, identity attention, MLP).
    pub blocks: usize,
    /// MLP hidden width.
    pub mlp_hidden: usize,
    /// Octaves of the positional encoding of node positions.
    pub node_frequencies: usize,
    /// Octaves of the positional encoding of edge displacements.
    pub edge_frequencies: usize,
    /// The local geometry encoder.
    pub encoder: EncoderConfig,
}

/// Width 64, 4 heads, 4 blocks: of widths 32, 48, 64 and 96 trained for the same 11 minutes on
/// 2 cores, 64 reached the lowest validation loss, at a chunk p50 of 3.3 ms (`bench/RESULTS.md`,
/// "Network size by learning and latency").
impl Default for NetConfig {
    fn default() -> Self {
        Self {
            width: 64,
            heads: 4,
            blocks: 4,
            mlp_hidden: 128,
            node_frequencies: 10,
            edge_frequencies: 6,
            encoder: EncoderConfig {
                frequencies: 10,
                hidden: 32,
                width: 32,
            },
        }
    }
}

/// What is wrong with a network configuration.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("network config: {0}")]
pub struct ConfigError(pub String);

impl NetConfig {
    /// Checks the sizes.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("width", self.width),
            ("heads", self.heads),
            ("blocks", self.blocks),
            ("mlp-hidden", self.mlp_hidden),
            ("encoder.hidden", self.encoder.hidden),
            ("encoder.width", self.encoder.width),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(ConfigError(format!("{name} must be positive")));
            }
        }
        if self.heads > ops::MAX_HEADS {
            return Err(ConfigError(format!(
                "heads = {} is above {}",
                self.heads,
                ops::MAX_HEADS
            )));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(ConfigError(format!(
                "heads ({}) must divide width ({})",
                self.heads, self.width
            )));
        }
        for (name, v) in [
            ("node-frequencies", self.node_frequencies),
            ("edge-frequencies", self.edge_frequencies),
            ("encoder.frequencies", self.encoder.frequencies),
        ] {
            if v > 16 {
                return Err(ConfigError(format!("{name} = {v} is above 16")));
            }
        }
        Ok(())
    }

    /// Width of an edge's feature row.
    pub fn edge_feature_width(&self) -> usize {
        encoding_width(self.edge_frequencies) + EDGE_TYPES
    }

    /// Width of a point's encoded relative position.
    pub fn point_feature_width(&self) -> usize {
        encoding_width(self.encoder.frequencies)
    }
}

#[derive(Debug, Clone)]
struct Linear {
    w: Range<usize>,
    b: Range<usize>,
    fan_in: usize,
}

#[derive(Debug, Clone)]
struct Norm {
    gamma: Range<usize>,
    beta: Range<usize>,
}

#[derive(Debug, Clone)]
struct AttentionParams {
    norm: Norm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
}

#[derive(Debug, Clone)]
struct BlockParams {
    spatial: AttentionParams,
    identity: AttentionParams,
    mlp_norm: Norm,
    up: Linear,
    down: Linear,
}

#[derive(Debug, Clone)]
struct Layout {
    enc_in: Linear,
    enc_out: Linear,
    embed_features: Linear,
    embed_geometry: Range<usize>,
    spatial_bias: Range<usize>,
    identity_bias: Range<usize>,
    blocks: Vec<BlockParams>,
    head_norm: Norm,
    head: Linear,
}

fn linear(p: &mut ParamSet, rng: &mut Rng, name: &str, fan_in: usize, fan_out: usize) -> Linear {
    let w = p.add(
        &format!("{name}.weight"),
        &[fan_in, fan_out],
        Init::Uniform { fan_in, gain: 1.0 },
        rng,
    );
    let b = p.add(&format!("{name}.bias"), &[fan_out], Init::Zeros, rng);
    Linear { w, b, fan_in }
}

fn norm(p: &mut ParamSet, rng: &mut Rng, name: &str, width: usize) -> Norm {
    Norm {
        gamma: p.add(&format!("{name}.gamma"), &[width], Init::Ones, rng),
        beta: p.add(&format!("{name}.beta"), &[width], Init::Zeros, rng),
    }
}

fn attention(p: &mut ParamSet, rng: &mut Rng, name: &str, width: usize) -> AttentionParams {
    AttentionParams {
        norm: norm(p, rng, &format!("{name}.norm"), width),
        q: linear(p, rng, &format!("{name}.q"), width, width),
        k: linear(p, rng, &format!("{name}.k"), width, width),
        v: linear(p, rng, &format!("{name}.v"), width, width),
        o: linear(p, rng, &format!("{name}.o"), width, width),
    }
}

impl Layout {
    fn build(c: &NetConfig, p: &mut ParamSet, rng: &mut Rng) -> Self {
        let enc_in = linear(
            p,
            rng,
            "encoder.in",
            c.point_feature_width(),
            c.encoder.hidden,
        );
        let enc_out = linear(p, rng, "encoder.out", c.encoder.hidden, c.encoder.width);
        let features = token_feature_width(c.node_frequencies);
        let embed_features = linear(p, rng, "embed.features", features, c.width);
        let embed_geometry = p.add(
            "embed.geometry.weight",
            &[c.encoder.width, c.width],
            Init::Uniform {
                fan_in: c.encoder.width,
                gain: 1.0,
            },
            rng,
        );
        let bias_init = Init::Uniform {
            fan_in: c.edge_feature_width(),
            gain: 0.5,
        };
        let bias_shape = [c.edge_feature_width(), c.blocks * c.heads];
        let spatial_bias = p.add("edges.spatial.weight", &bias_shape, bias_init, rng);
        let identity_bias = p.add("edges.identity.weight", &bias_shape, bias_init, rng);
        let blocks = (0..c.blocks)
            .map(|l| BlockParams {
                spatial: attention(p, rng, &format!("blocks.{l}.spatial"), c.width),
                identity: attention(p, rng, &format!("blocks.{l}.identity"), c.width),
                mlp_norm: norm(p, rng, &format!("blocks.{l}.mlp.norm"), c.width),
                up: linear(p, rng, &format!("blocks.{l}.mlp.up"), c.width, c.mlp_hidden),
                down: linear(
                    p,
                    rng,
                    &format!("blocks.{l}.mlp.down"),
                    c.mlp_hidden,
                    c.width,
                ),
            })
            .collect();
        let head_norm = norm(p, rng, "head.norm", c.width);
        let head = linear(p, rng, "head.out", c.width, OUTPUT_WIDTH);
        Self {
            enc_in,
            enc_out,
            embed_features,
            embed_geometry,
            spatial_bias,
            identity_bias,
            blocks,
            head_norm,
            head,
        }
    }
}

/// The network: its configuration and parameters.
#[derive(Debug, Clone)]
pub struct Network {
    /// Its size.
    pub config: NetConfig,
    /// Its parameters.
    pub params: ParamSet,
    layout: Layout,
}

/// Activations of one attention sub-layer of one segment.
#[derive(Debug, Clone, Default)]
struct AttentionActs {
    normed: Vec<f32>,
    stats: Vec<[f32; 2]>,
    q: Vec<f32>,
    probs: Vec<f32>,
    mixed: Vec<f32>,
}

/// Activations of one block of one segment.
#[derive(Debug, Clone, Default)]
struct BlockActs {
    input: Vec<f32>,
    spatial: AttentionActs,
    after_spatial: Vec<f32>,
    identity: AttentionActs,
    after_identity: Vec<f32>,
    mlp_normed: Vec<f32>,
    mlp_stats: Vec<[f32; 2]>,
    hidden: Vec<f32>,
    activated: Vec<f32>,
}

/// Buffers of the local geometry encoder's forward and backward passes.
#[derive(Debug, Clone, Default)]
pub struct EncoderWorkspace {
    hidden: Vec<f32>,
    activated: Vec<f32>,
    points: Vec<f32>,
    geometry: Vec<f32>,
    argmax: Vec<u32>,
    dpoints: Vec<f32>,
    dhidden: Vec<f32>,
}

/// Activations of one segment.
#[derive(Debug, Clone, Default)]
struct SegmentActs {
    encoder: EncoderWorkspace,
    spatial_bias: Vec<f32>,
    identity_bias: Vec<f32>,
    blocks: Vec<BlockActs>,
    final_x: Vec<f32>,
    output: Vec<f32>,
    head_normed: Vec<f32>,
    head_stats: Vec<[f32; 2]>,
}

/// Keys and values of every row, per block and attention: what later segments read.
#[derive(Debug, Clone, Default)]
struct KeyValues {
    spatial_k: Vec<f32>,
    spatial_v: Vec<f32>,
    identity_k: Vec<f32>,
    identity_v: Vec<f32>,
}

/// Reusable buffers of forward and backward passes: after the first pass at a batch shape, a pass
/// allocates nothing. It also is the context cache: segments already run keep their keys and
/// values for the segments after them.
#[derive(Debug, Clone, Default)]
pub struct Workspace {
    segments: [SegmentActs; 3],
    kv: Vec<KeyValues>,
    dkv: Vec<KeyValues>,
    grad: GradScratch,
}

#[derive(Debug, Clone, Default)]
struct GradScratch {
    dx: Vec<f32>,
    dmix: Vec<f32>,
    dnormed: Vec<f32>,
    dq: Vec<f32>,
    dhidden: Vec<f32>,
    dbias: [Vec<f32>; 2],
    dgeometry: Vec<f32>,
}

/// Sizes `v` to `len` zeros (an accumulator).
fn fit(v: &mut Vec<f32>, len: usize) {
    fit_overwritten(v, len);
    ops::zero(v);
}

/// Sizes `v` to `len`, keeping stale values: for buffers that the next op overwrites entirely
/// (saves a memory pass).
fn fit_overwritten(v: &mut Vec<f32>, len: usize) {
    if v.len() != len {
        v.resize(len, 0.0);
    }
}

fn fit_stats(v: &mut Vec<[f32; 2]>, len: usize) {
    v.clear();
    v.resize(len, [0.0; 2]);
}

/// Gradient slices of a linear's weight and bias (adjacent in the flat buffer).
fn linear_grads<'g>(grads: &'g mut [f32], lin: &Linear) -> (&'g mut [f32], &'g mut [f32]) {
    grads[lin.w.start..lin.b.end].split_at_mut(lin.w.len())
}

/// Gradient of a norm's scale then shift (adjacent in the flat buffer).
fn norm_grads<'g>(grads: &'g mut [f32], n: &Norm) -> &'g mut [f32] {
    &mut grads[n.gamma.start..n.beta.end]
}

/// One attention sub-layer's inputs and places.
struct AttentionCall<'a> {
    params: &'a AttentionParams,
    edges: &'a Edges,
    bias: &'a [f32],
    shape: AttentionShape,
    row0: usize,
    queries: bool,
}

impl Network {
    /// A freshly initialised network.
    pub fn new(config: NetConfig, seed: u64) -> Result<Self, ConfigError> {
        config.validate()?;
        let mut params = ParamSet::default();
        let mut rng = Rng::new(seed);
        let layout = Layout::build(&config, &mut params, &mut rng);
        Ok(Self {
            config,
            params,
            layout,
        })
    }

    /// The parameter layout a config gives (names and shapes), for checking checkpoints.
    pub fn layout_of(config: NetConfig) -> Result<ParamSet, ConfigError> {
        Ok(Self::new(config, 0)?.params)
    }

    /// The local geometry encoder's parameters in the flat buffer (the first tensors).
    pub fn encoder_params(&self) -> Range<usize> {
        self.layout.enc_in.w.start..self.layout.enc_out.b.end
    }

    /// Takes `from`'s local geometry encoder (its pre-trained weights, say) into this network
    /// of possibly another size; the encoders' configs must agree.
    pub fn copy_encoder(&mut self, from: &Network) -> Result<(), ConfigError> {
        if self.config.encoder != from.config.encoder {
            return Err(ConfigError(format!(
                "the encoders differ: {:?} here, {:?} in the source",
                self.config.encoder, from.config.encoder
            )));
        }
        let (to, from_range) = (self.encoder_params(), from.encoder_params());
        debug_assert_eq!(
            to.len(),
            from_range.len(),
            "same encoder config, same layout"
        );
        self.params.values[to].copy_from_slice(&from.params.values[from_range]);
        Ok(())
    }

    fn p(&self, r: &Range<usize>) -> &[f32] {
        &self.params.values[r.clone()]
    }

    /// `y = (residual +) x · lin.w + lin.b`.
    fn linear(&self, y: &mut [f32], x: &[f32], lin: &Linear, residual: Option<&[f32]>) {
        ops::linear_forward(y, x, self.p(&lin.w), self.p(&lin.b), lin.fan_in, residual);
    }

    /// `y = LN(x)` with `n`'s scale and shift, sizing `y` and `stats` to `x`'s rows.
    fn norm(&self, y: &mut Vec<f32>, stats: &mut Vec<[f32; 2]>, x: &[f32], n: &Norm) {
        fit_overwritten(y, x.len());
        fit_stats(stats, x.len() / n.gamma.len());
        ops::layer_norm_forward(y, stats, x, self.p(&n.gamma), self.p(&n.beta));
    }

    /// Multiply-adds of one forward pass over `segments` of `batch` (matmuls, edge biases and
    /// attention), for FLOP accounting.
    pub fn forward_macs(&self, batch: &Batch, segments: &[Segment]) -> usize {
        let c = &self.config;
        let (w, f) = (c.width, c.mlp_hidden);
        segments
            .iter()
            .map(|&s| {
                let seg = &batch.segments[s as usize];
                let rows = seg.rows;
                let points = seg.group_offsets.last().copied().unwrap_or(0) as usize;
                let enc = points
                    * (c.point_feature_width() * c.encoder.hidden
                        + c.encoder.hidden * c.encoder.width);
                let embed = rows * (token_feature_width(c.node_frequencies) + c.encoder.width) * w;
                let edge_slots = seg.spatial.keys.len() + seg.identity.keys.len();
                let edges = edge_slots * c.edge_feature_width() * c.blocks * c.heads;
                let attn = edge_slots * 2 * w;
                let block = rows * (8 * w * w + 2 * w * f);
                enc + embed + edges + c.blocks * (block + attn) + rows * w * OUTPUT_WIDTH
            })
            .sum()
    }

    /// Runs every segment of `batch`; returns the outputs of the action gripper nodes
    /// (`[action rows, 7]`).
    pub fn forward<'w>(&self, ws: &'w mut Workspace, batch: &Batch) -> &'w [f32] {
        for s in Segment::ALL {
            self.forward_segment(ws, batch, s);
        }
        &ws.segments[Segment::Action as usize].output
    }

    fn attention_forward(
        &self,
        call: &AttentionCall<'_>,
        x: &[f32],
        a: &mut AttentionActs,
        kv: (&mut [f32], &mut [f32]),
        out: &mut Vec<f32>,
    ) {
        let w = self.config.width;
        let rows = x.len() / w;
        let p = call.params;
        self.norm(&mut a.normed, &mut a.stats, x, &p.norm);
        let (k_all, v_all) = kv;
        let seg_rows = call.row0 * w..(call.row0 + rows) * w;
        for (dst, lin) in [(&mut *k_all, &p.k), (&mut *v_all, &p.v)] {
            self.linear(&mut dst[seg_rows.clone()], &a.normed, lin, None);
        }
        if !call.queries {
            return;
        }
        fit_overwritten(&mut a.q, rows * w);
        self.linear(&mut a.q, &a.normed, &p.q, None);
        fit_overwritten(&mut a.probs, call.edges.keys.len() * call.shape.heads);
        fit_overwritten(&mut a.mixed, rows * w);
        ops::attention_forward(
            &mut a.mixed,
            &mut a.probs,
            &a.q,
            k_all,
            v_all,
            call.edges,
            call.bias,
            call.shape,
        );
        fit_overwritten(out, rows * w);
        self.linear(out, &a.mixed, &p.o, Some(x));
    }

    /// Runs one segment of `batch`, reading the keys and values that the segments before it left
    /// in `ws` (run those first, in order). Returns its output rows (`[rows, 7]` for the action
    /// segment, empty for the others).
    pub fn forward_segment<'w>(
        &self,
        ws: &'w mut Workspace,
        batch: &Batch,
        segment: Segment,
    ) -> &'w [f32] {
        let c = &self.config;
        let (w, heads) = (c.width, c.heads);
        let total = batch.total_rows;
        if ws.kv.len() != c.blocks {
            ws.kv = vec![KeyValues::default(); c.blocks];
        }
        for kv in &mut ws.kv {
            for buf in [
                &mut kv.spatial_k,
                &mut kv.spatial_v,
                &mut kv.identity_k,
                &mut kv.identity_v,
            ] {
                if buf.len() != total * w {
                    buf.resize(total * w, 0.0);
                }
            }
        }
        let seg = &batch.segments[segment as usize];
        let acts = &mut ws.segments[segment as usize];
        let rows = seg.rows;
        let is_action = segment == Segment::Action;
        let lay = &self.layout;

        // Local geometry: a PointNet over each node's group, max-pooled.
        self.encode_groups(&mut acts.encoder, &seg.point_features, &seg.group_offsets);

        // Edge biases of every block at once.
        let bias_cols = c.blocks * heads;
        let ew = c.edge_feature_width();
        for (bias, feats, wr) in [
            (
                &mut acts.spatial_bias,
                &seg.spatial_features,
                &lay.spatial_bias,
            ),
            (
                &mut acts.identity_bias,
                &seg.identity_features,
                &lay.identity_bias,
            ),
        ] {
            // Column-major (`[bias column][edge]`): each attention call reads its heads' columns.
            let edges = feats.len() / ew;
            fit_overwritten(bias, edges * bias_cols);
            ops::matmul(
                bias,
                Operand::new(self.p(wr), ew, bias_cols).t(),
                Operand::new(feats, edges, ew).t(),
                false,
            );
        }

        // Token embedding.
        if acts.blocks.len() != c.blocks {
            acts.blocks = vec![BlockActs::default(); c.blocks];
        }
        {
            let x = &mut acts.blocks[0].input;
            fit_overwritten(x, rows * w);
            self.linear(x, &seg.features, &lay.embed_features, None);
            ops::matmul(
                x,
                Operand::new(&acts.encoder.geometry, rows, c.encoder.width),
                Operand::new(self.p(&lay.embed_geometry), c.encoder.width, w),
                true,
            );
        }

        for l in 0..c.blocks {
            let bp = &lay.blocks[l];
            let last = l + 1 == c.blocks;
            let (done, tail) = acts.blocks.split_at_mut(l + 1);
            let b = &mut done[l];
            let kv = &mut ws.kv[l];
            let shape = AttentionShape {
                width: w,
                heads,
                bias_stride: bias_cols,
                bias_col: l * heads,
            };
            let spatial = AttentionCall {
                params: &bp.spatial,
                edges: &seg.spatial,
                bias: &acts.spatial_bias,
                shape,
                row0: seg.row_offset,
                queries: true,
            };
            self.attention_forward(
                &spatial,
                &b.input,
                &mut b.spatial,
                (&mut kv.spatial_k, &mut kv.spatial_v),
                &mut b.after_spatial,
            );
            // In the last block a context segment only leaves its identity keys and values.
            let identity = AttentionCall {
                params: &bp.identity,
                edges: &seg.identity,
                bias: &acts.identity_bias,
                shape,
                row0: seg.row_offset,
                queries: !last || is_action,
            };
            self.attention_forward(
                &identity,
                &b.after_spatial,
                &mut b.identity,
                (&mut kv.identity_k, &mut kv.identity_v),
                &mut b.after_identity,
            );
            if !identity.queries {
                break;
            }
            let f = c.mlp_hidden;
            self.norm(
                &mut b.mlp_normed,
                &mut b.mlp_stats,
                &b.after_identity,
                &bp.mlp_norm,
            );
            fit_overwritten(&mut b.hidden, rows * f);
            fit_overwritten(&mut b.activated, rows * f);
            self.linear(&mut b.hidden, &b.mlp_normed, &bp.up, None);
            ops::gelu_forward(&mut b.activated, &b.hidden);
            let out = if last {
                &mut acts.final_x
            } else {
                &mut tail[0].input
            };
            fit_overwritten(out, rows * w);
            self.linear(out, &b.activated, &bp.down, Some(&b.after_identity));
        }

        if !is_action {
            acts.output.clear();
            return &acts.output;
        }
        self.norm(
            &mut acts.head_normed,
            &mut acts.head_stats,
            &acts.final_x,
            &lay.head_norm,
        );
        fit_overwritten(&mut acts.output, rows * OUTPUT_WIDTH);
        self.linear(&mut acts.output, &acts.head_normed, &lay.head, None);
        &acts.output
    }

    /// The backward of one attention sub-layer: `dx` holds the gradient at its output and gets the
    /// gradient at its input.
    #[allow(clippy::too_many_arguments)]
    fn attention_backward(
        &self,
        call: &AttentionCall<'_>,
        x: &[f32],
        a: &AttentionActs,
        kv: (&[f32], &[f32]),
        dkv: (&mut [f32], &mut [f32]),
        dx: &mut [f32],
        dbias: &mut [f32],
        scratch: &mut GradScratch,
        grads: &mut [f32],
    ) {
        let w = self.config.width;
        let rows = x.len() / w;
        let p = call.params;
        let (dk_all, dv_all) = dkv;
        // The first projection's backward writes the gradient at the normed input, the others add.
        fit_overwritten(&mut scratch.dnormed, rows * w);
        if call.queries {
            fit_overwritten(&mut scratch.dmix, rows * w);
            let (dw, db) = linear_grads(grads, &p.o);
            ops::linear_backward(
                dx,
                &a.mixed,
                self.p(&p.o.w),
                w,
                dw,
                db,
                Some((&mut scratch.dmix, false)),
            );
            fit_overwritten(&mut scratch.dq, rows * w);
            ops::attention_backward(
                &mut scratch.dq,
                dbias,
                dk_all,
                dv_all,
                &AttentionTape {
                    dout: &scratch.dmix,
                    probs: &a.probs,
                    q: &a.q,
                    k: kv.0,
                    v: kv.1,
                    edges: call.edges,
                    shape: call.shape,
                },
            );
            let (dw, db) = linear_grads(grads, &p.q);
            ops::linear_backward(
                &scratch.dq,
                &a.normed,
                self.p(&p.q.w),
                w,
                dw,
                db,
                Some((&mut scratch.dnormed, false)),
            );
        }
        let seg_rows = call.row0 * w..(call.row0 + rows) * w;
        for (i, (d_all, lin)) in [(&*dk_all, &p.k), (&*dv_all, &p.v)].into_iter().enumerate() {
            let (dw, db) = linear_grads(grads, lin);
            ops::linear_backward(
                &d_all[seg_rows.clone()],
                &a.normed,
                self.p(&lin.w),
                w,
                dw,
                db,
                Some((&mut scratch.dnormed, call.queries || i > 0)),
            );
        }
        let dgamma_beta = norm_grads(grads, &p.norm);
        ops::layer_norm_backward(
            dx,
            dgamma_beta,
            &scratch.dnormed,
            x,
            &a.stats,
            self.p(&p.norm.gamma),
        );
    }

    /// The backward of [`Network::forward`] (run just before on `ws` and `batch`): adds the
    /// gradient of the loss to `grads` (laid out as the parameters), given `d_output`, its
    /// gradient at the action outputs. The local geometry encoder gets gradients only when
    /// `train_encoder` (it is pre-trained and frozen otherwise).
    pub fn backward(
        &self,
        ws: &mut Workspace,
        batch: &Batch,
        d_output: &[f32],
        grads: &mut [f32],
        train_encoder: bool,
    ) {
        let c = self.config;
        let (w, heads, f) = (c.width, c.heads, c.mlp_hidden);
        let total = batch.total_rows;
        assert_eq!(grads.len(), self.params.len(), "gradient buffer size");
        if ws.dkv.len() != c.blocks {
            ws.dkv = vec![KeyValues::default(); c.blocks];
        }
        for kv in &mut ws.dkv {
            for buf in [
                &mut kv.spatial_k,
                &mut kv.spatial_v,
                &mut kv.identity_k,
                &mut kv.identity_v,
            ] {
                fit(buf, total * w);
            }
        }
        let lay = &self.layout;
        let bias_cols = c.blocks * heads;
        for segment in Segment::ALL.into_iter().rev() {
            let seg = &batch.segments[segment as usize];
            let acts = &mut ws.segments[segment as usize];
            let scratch = &mut ws.grad;
            let rows = seg.rows;
            let is_action = segment == Segment::Action;
            fit(&mut scratch.dx, rows * w);
            let mut dx = std::mem::take(&mut scratch.dx);
            if is_action {
                fit_overwritten(&mut scratch.dnormed, rows * w);
                let (dw, db) = linear_grads(grads, &lay.head);
                ops::linear_backward(
                    d_output,
                    &acts.head_normed,
                    self.p(&lay.head.w),
                    w,
                    dw,
                    db,
                    Some((&mut scratch.dnormed, false)),
                );
                let dgamma_beta = norm_grads(grads, &lay.head_norm);
                ops::layer_norm_backward(
                    &mut dx,
                    dgamma_beta,
                    &scratch.dnormed,
                    &acts.final_x,
                    &acts.head_stats,
                    self.p(&lay.head_norm.gamma),
                );
            }
            // Every attention call with queries writes its bias columns of every edge; only a
            // context segment's last identity call has none, so only its columns start at zero.
            let mut dbias = std::mem::take(&mut scratch.dbias);
            for (i, (d, feats)) in dbias
                .iter_mut()
                .zip([&seg.spatial_features, &seg.identity_features])
                .enumerate()
            {
                let len = feats.len() / c.edge_feature_width() * bias_cols;
                if i == 1 && !is_action {
                    fit(d, len);
                } else {
                    fit_overwritten(d, len);
                }
            }
            for l in (0..c.blocks).rev() {
                let bp = &lay.blocks[l];
                let b = &acts.blocks[l];
                let last = l + 1 == c.blocks;
                let queries = !last || is_action;
                if queries {
                    // MLP: out = after_identity + GELU(LN(after_identity) W_up) W_down.
                    fit_overwritten(&mut scratch.dhidden, rows * f);
                    let (dw, db) = linear_grads(grads, &bp.down);
                    ops::linear_backward(
                        &dx,
                        &b.activated,
                        self.p(&bp.down.w),
                        f,
                        dw,
                        db,
                        Some((&mut scratch.dhidden, false)),
                    );
                    ops::gelu_backward(&mut scratch.dhidden, &b.hidden);
                    fit_overwritten(&mut scratch.dnormed, rows * w);
                    let (dw, db) = linear_grads(grads, &bp.up);
                    ops::linear_backward(
                        &scratch.dhidden,
                        &b.mlp_normed,
                        self.p(&bp.up.w),
                        w,
                        dw,
                        db,
                        Some((&mut scratch.dnormed, false)),
                    );
                    let dgamma_beta = norm_grads(grads, &bp.mlp_norm);
                    ops::layer_norm_backward(
                        &mut dx,
                        dgamma_beta,
                        &scratch.dnormed,
                        &b.after_identity,
                        &b.mlp_stats,
                        self.p(&bp.mlp_norm.gamma),
                    );
                }
                let shape = AttentionShape {
                    width: w,
                    heads,
                    bias_stride: bias_cols,
                    bias_col: l * heads,
                };
                let kv = &ws.kv[l];
                let dkv = &mut ws.dkv[l];
                let identity = AttentionCall {
                    params: &bp.identity,
                    edges: &seg.identity,
                    bias: &acts.identity_bias,
                    shape,
                    row0: seg.row_offset,
                    queries,
                };
                self.attention_backward(
                    &identity,
                    &b.after_spatial,
                    &b.identity,
                    (&kv.identity_k, &kv.identity_v),
                    (&mut dkv.identity_k, &mut dkv.identity_v),
                    &mut dx,
                    &mut dbias[1],
                    scratch,
                    grads,
                );
                let spatial = AttentionCall {
                    params: &bp.spatial,
                    edges: &seg.spatial,
                    bias: &acts.spatial_bias,
                    shape,
                    row0: seg.row_offset,
                    queries: true,
                };
                self.attention_backward(
                    &spatial,
                    &b.input,
                    &b.spatial,
                    (&kv.spatial_k, &kv.spatial_v),
                    (&mut dkv.spatial_k, &mut dkv.spatial_v),
                    &mut dx,
                    &mut dbias[0],
                    scratch,
                    grads,
                );
            }
            // Edge-bias weights.
            let ew = c.edge_feature_width();
            for (d, feats, wr) in [
                (&dbias[0], &seg.spatial_features, &lay.spatial_bias),
                (&dbias[1], &seg.identity_features, &lay.identity_bias),
            ] {
                let edges = feats.len() / ew;
                ops::matmul(
                    &mut grads[wr.clone()],
                    Operand::new(feats, edges, ew).t(),
                    Operand::new(d, edges, bias_cols),
                    true,
                );
            }
            // Embedding.
            let (dw, db) = linear_grads(grads, &lay.embed_features);
            ops::linear_backward(
                &dx,
                &seg.features,
                self.p(&lay.embed_features.w),
                lay.embed_features.fan_in,
                dw,
                db,
                None,
            );
            ops::matmul(
                &mut grads[lay.embed_geometry.clone()],
                Operand::new(&acts.encoder.geometry, rows, c.encoder.width).t(),
                Operand::new(&dx, rows, w),
                true,
            );
            if train_encoder {
                self.encoder_backward(acts, seg, &dx, scratch, grads);
            }
            scratch.dx = dx;
            scratch.dbias = dbias;
        }
    }

    fn encoder_backward(
        &self,
        acts: &mut SegmentActs,
        seg: &SegmentInput,
        dx: &[f32],
        scratch: &mut GradScratch,
        grads: &mut [f32],
    ) {
        let c = &self.config;
        fit_overwritten(&mut scratch.dgeometry, seg.rows * c.encoder.width);
        ops::matmul(
            &mut scratch.dgeometry,
            Operand::new(dx, seg.rows, c.width),
            Operand::new(
                self.p(&self.layout.embed_geometry),
                c.encoder.width,
                c.width,
            )
            .t(),
            false,
        );
        self.encode_groups_backward(
            &mut acts.encoder,
            &seg.point_features,
            &scratch.dgeometry,
            grads,
        );
    }

    /// The local geometry encoder over point groups: `point_features` (`[points,
    /// point_feature_width]`, encoded relative positions), group `g` being rows
    /// `group_offsets[g]..group_offsets[g + 1]`; returns `[groups, encoder.width]` (zeros for an
    /// empty group).
    pub fn encode_groups<'w>(
        &self,
        ws: &'w mut EncoderWorkspace,
        point_features: &[f32],
        group_offsets: &[u32],
    ) -> &'w [f32] {
        let c = &self.config.encoder;
        let lay = &self.layout;
        let points = group_offsets.last().copied().unwrap_or(0) as usize;
        let groups = group_offsets.len().saturating_sub(1);
        fit_overwritten(&mut ws.hidden, points * c.hidden);
        fit_overwritten(&mut ws.activated, points * c.hidden);
        fit_overwritten(&mut ws.points, points * c.width);
        fit_overwritten(&mut ws.geometry, groups * c.width);
        ws.argmax.clear();
        ws.argmax.resize(groups * c.width, 0);
        let (first, second) = (&lay.enc_in, &lay.enc_out);
        self.linear(&mut ws.hidden, point_features, first, None);
        ops::gelu_forward(&mut ws.activated, &ws.hidden);
        self.linear(&mut ws.points, &ws.activated, second, None);
        ops::max_pool_forward(
            &mut ws.geometry,
            &mut ws.argmax,
            &ws.points,
            group_offsets,
            c.width,
        );
        &ws.geometry
    }

    /// The backward of [`Network::encode_groups`] (run just before on `ws`): adds the encoder's
    /// gradients to `grads`, given `dgeometry`, the gradient at its output.
    pub fn encode_groups_backward(
        &self,
        ws: &mut EncoderWorkspace,
        point_features: &[f32],
        dgeometry: &[f32],
        grads: &mut [f32],
    ) {
        let c = &self.config.encoder;
        let lay = &self.layout;
        let points = ws.points.len() / c.width;
        fit(&mut ws.dpoints, points * c.width);
        ops::max_pool_backward(&mut ws.dpoints, dgeometry, &ws.argmax, c.width);
        fit_overwritten(&mut ws.dhidden, points * c.hidden);
        let (dw, db) = linear_grads(grads, &lay.enc_out);
        ops::linear_backward(
            &ws.dpoints,
            &ws.activated,
            self.p(&lay.enc_out.w),
            c.hidden,
            dw,
            db,
            Some((&mut ws.dhidden, false)),
        );
        ops::gelu_backward(&mut ws.dhidden, &ws.hidden);
        let (dw, db) = linear_grads(grads, &lay.enc_in);
        ops::linear_backward(
            &ws.dhidden,
            point_features,
            self.p(&lay.enc_in.w),
            lay.enc_in.fan_in,
            dw,
            db,
            None,
        );
    }
}
