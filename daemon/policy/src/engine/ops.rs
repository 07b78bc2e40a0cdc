//! The network's ops, each a forward and a backward over caller-owned buffers (row-major `[rows,
//! width]` matrices of `f32`): matmul on faer, layer norm, GELU, sparse (edge-list) attention with
//! an additive edge bias, positional encoding, grouped max-pool and a masked MSE.

use std::ops::Range;

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::{math, simd::multiversion};

/// Work below this many multiply-adds runs on the calling thread (waking a second thread costs
/// tens of microseconds).
const PARALLEL_MACS: usize = 1 << 22;
/// Attention over fewer queries than this runs on the calling thread.
const PARALLEL_ROWS: usize = 256;

/// Values below which a row-wise pass runs on the calling thread.
pub const PARALLEL_VALUES: usize = 1 << 16;
/// The most values of a reduction's accumulator that a split pass keeps on the stack.
const MAX_PARTIAL: usize = 512;

/// Runs `f(rows, a_rows, b_rows, acc)` over runs of `rows` rows: `a` and `b` are split with the
/// rows (`a.len() / rows` and `b.len() / rows` values per row; either may be empty) and each run
/// adds its part of a reduction to `acc` (may be empty). A pass of at least `PARALLEL_VALUES`
/// values (`rows · values_per_row`) is split in halves down to one run per rayon thread, each
/// later half reducing into its own zeroed partial that is then added in a fixed order (the
/// result does not depend on which thread ran what); a smaller one runs at once on this thread.
fn par_rows<A: Send, B: Send>(
    rows: usize,
    values_per_row: usize,
    a: &mut [A],
    b: &mut [B],
    acc: &mut [f32],
    f: &(impl Fn(Range<usize>, &mut [A], &mut [B], &mut [f32]) + Sync),
) {
    let threads = rayon::current_num_threads();
    let grain = if rows * values_per_row < PARALLEL_VALUES || threads < 2 || acc.len() > MAX_PARTIAL
    {
        rows.max(1)
    } else {
        rows.div_ceil(threads)
    };
    split_rows(0..rows, grain, a, b, acc, f);
}

fn split_rows<A: Send, B: Send>(
    range: Range<usize>,
    grain: usize,
    a: &mut [A],
    b: &mut [B],
    acc: &mut [f32],
    f: &(impl Fn(Range<usize>, &mut [A], &mut [B], &mut [f32]) + Sync),
) {
    let rows = range.len();
    if rows <= grain {
        f(range, a, b, acc);
        return;
    }
    let mid = rows / 2;
    let (a0, a1) = a.split_at_mut(a.len() / rows * mid);
    let (b0, b1) = b.split_at_mut(b.len() / rows * mid);
    let mut partial = [0.0f32; MAX_PARTIAL];
    let partial = &mut partial[..acc.len()];
    let split = range.start + mid;
    rayon::join(
        || split_rows(range.start..split, grain, a0, b0, acc, f),
        || split_rows(split..range.end, grain, a1, b1, partial, f),
    );
    for (a, p) in acc.iter_mut().zip(partial.iter()) {
        *a += p;
    }
}

fn par_for(macs: usize) -> Par {
    if macs >= PARALLEL_MACS && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// A row-major operand of a matmul, optionally transposed.
#[derive(Clone, Copy)]
pub struct Operand<'a> {
    /// The values, `rows × cols` row-major.
    pub data: &'a [f32],
    /// Rows as stored.
    pub rows: usize,
    /// Columns as stored.
    pub cols: usize,
    /// Use the transpose.
    pub transposed: bool,
}

impl<'a> Operand<'a> {
    /// `data` as a `rows × cols` matrix.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Self {
            data,
            rows,
            cols,
            transposed: false,
        }
    }

    /// Its transpose.
    pub fn t(self) -> Self {
        Self {
            transposed: !self.transposed,
            ..self
        }
    }

    fn view(&self) -> MatRef<'a, f32> {
        let m = MatRef::from_row_major_slice(self.data, self.rows, self.cols);
        if self.transposed { m.transpose() } else { m }
    }

    fn shape(&self) -> (usize, usize) {
        if self.transposed {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }
}

/// The shape of one matmul call, as [`log_work`] records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MatmulShape {
    /// Rows of the output.
    pub m: usize,
    /// Inner dimension.
    pub k: usize,
    /// Columns of the output.
    pub n: usize,
    /// The left operand is used transposed.
    pub a_transposed: bool,
    /// The right operand is used transposed.
    pub b_transposed: bool,
}

/// One memory pass of an op other than a matmul, as [`log_work`] records it: the `f32`-sized
/// values it must read and write, each tensor it touches counted once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPass {
    /// Values read.
    pub read: usize,
    /// Values written.
    pub written: usize,
}

/// The work of a computation: its matmuls and its other ops' memory passes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Work {
    /// The matmuls, in order.
    pub matmuls: Vec<MatmulShape>,
    /// The other ops' passes, in order.
    pub passes: Vec<MemoryPass>,
}

thread_local! {
    static WORK_LOG: std::cell::RefCell<Option<Work>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f` and returns the work that the ops it called on this thread did (for benchmarks: a
/// step's bound is its matmuls and memory passes replayed alone).
pub fn log_work<R>(f: impl FnOnce() -> R) -> (R, Work) {
    WORK_LOG.with_borrow_mut(|log| *log = Some(Work::default()));
    let result = f();
    let work = WORK_LOG.with_borrow_mut(Option::take).unwrap_or_default();
    (result, work)
}

/// Records a memory pass (`values()`: read, written) when [`log_work`] is logging on this
/// thread.
pub(crate) fn log_pass(values: impl FnOnce() -> (usize, usize)) {
    WORK_LOG.with_borrow_mut(|log| {
        if let Some(log) = log {
            let (read, written) = values();
            log.passes.push(MemoryPass { read, written });
        }
    });
}

/// `out (+)= a · b` with `out` row-major `[a.rows, b.cols]`; adds to `out` when `accumulate`.
pub fn matmul(out: &mut [f32], a: Operand<'_>, b: Operand<'_>, accumulate: bool) {
    let (m, k) = a.shape();
    let (k2, n) = b.shape();
    WORK_LOG.with_borrow_mut(|log| {
        if let Some(log) = log {
            log.matmuls.push(MatmulShape {
                m,
                k,
                n,
                a_transposed: a.transposed,
                b_transposed: b.transposed,
            });
        }
    });
    assert_eq!(k, k2, "matmul inner dimensions");
    assert_eq!(out.len(), m * n, "matmul output size");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out.fill(0.0);
        }
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(out, m, n);
    let accum = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(dst, accum, a.view(), b.view(), 1.0, par_for(m * n * k));
}

multiversion! {
    /// `y = x · w + b` for `x` `[rows, w_in]`, `w` `[w_in, w_out]`; `y = residual + x · w + b`
    /// when given a residual (`[rows, w_out]`).
    pub fn linear_forward(
        y: &mut [f32],
        x: &[f32],
        w: &[f32],
        b: &[f32],
        w_in: usize,
        residual: Option<&[f32]>,
    ) {
        let w_out = b.len();
        let rows = x.len() / w_in;
        log_pass(|| (residual.map_or(0, <[f32]>::len) + w_out, y.len()));
        par_rows::<f32, f32>(rows, w_out, y, &mut [], &mut [], &|r, y, _, _| {
            for (i, row) in r.zip(y.chunks_exact_mut(w_out)) {
                match residual {
                    Some(res) => {
                        let res = &res[i * w_out..(i + 1) * w_out];
                        for ((o, v), bias) in row.iter_mut().zip(res).zip(b) {
                            *o = v + bias;
                        }
                    }
                    None => row.copy_from_slice(b),
                }
            }
        });
        matmul(
            y,
            Operand::new(x, rows, w_in),
            Operand::new(w, w_in, w_out),
            true,
        );
    }
}

multiversion! {
    /// The backward of [`linear_forward`]: adds `xᵀ dy` to `dw` and the column sums of `dy` to `db`;
    /// writes `dy wᵀ` to `dx` when given (adds when `accumulate_dx`).
    pub fn linear_backward(
        dy: &[f32],
        x: &[f32],
        w: &[f32],
        w_in: usize,
        dw: &mut [f32],
        db: &mut [f32],
        dx: Option<(&mut [f32], bool)>,
    ) {
        let w_out = db.len();
        let rows = x.len() / w_in;
        log_pass(|| (dy.len(), w_out));
        matmul(
            dw,
            Operand::new(x, rows, w_in).t(),
            Operand::new(dy, rows, w_out),
            true,
        );
        par_rows::<f32, f32>(rows, w_out, &mut [], &mut [], db, &|r, _, _, db| {
            for row in dy[r.start * w_out..r.end * w_out].chunks_exact(w_out) {
                for (d, g) in db.iter_mut().zip(row) {
                    *d += g;
                }
            }
        });
        if let Some((dx, accumulate)) = dx {
            matmul(
                dx,
                Operand::new(dy, rows, w_out),
                Operand::new(w, w_in, w_out).t(),
                accumulate,
            );
        }
    }
}

/// Sets `v` to zeros (in parallel when large).
pub fn zero(v: &mut [f32]) {
    log_pass(|| (0, v.len()));
    par_rows::<f32, f32>(v.len(), 1, v, &mut [], &mut [], &|_, v, _, _| v.fill(0.0));
}

const LN_EPS: f32 = 1e-5;

multiversion! {
    /// Layer norm over each row of `x` (`[rows, gamma.len()]`); keeps the mean and 1/σ per row.
    pub fn layer_norm_forward(
        y: &mut [f32],
        stats: &mut [[f32; 2]],
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
    ) {
        let width = gamma.len();
        log_pass(|| (x.len(), y.len() + 2 * stats.len()));
        par_rows(stats.len(), width, y, stats, &mut [], &|r, y, stats, _| {
            let x = &x[r.start * width..r.end * width];
            for ((yr, xr), st) in y
                .chunks_exact_mut(width)
                .zip(x.chunks_exact(width))
                .zip(stats.iter_mut())
            {
                let mean = lanes(xr, |_, v| v) / width as f32;
                let var = lanes(xr, |_, v| (v - mean) * (v - mean)) / width as f32;
                let rstd = 1.0 / (var + LN_EPS).sqrt();
                for (((o, v), g), b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
                    *o = (v - mean) * rstd * g + b;
                }
                *st = [mean, rstd];
            }
        });
    }
}

multiversion! {
    /// The backward of [`layer_norm_forward`]: adds to `dgamma_beta` (`dγ` then `dβ`, `2 · width`)
    /// and to `dx`.
    pub fn layer_norm_backward(
        dx: &mut [f32],
        dgamma_beta: &mut [f32],
        dy: &[f32],
        x: &[f32],
        stats: &[[f32; 2]],
        gamma: &[f32],
    ) {
        let width = gamma.len();
        let n = width as f32;
        log_pass(|| (dy.len() + x.len() + 2 * stats.len() + dx.len(), dx.len()));
        par_rows::<f32, f32>(
            stats.len(),
            width,
            dx,
            &mut [],
            dgamma_beta,
            &|r, dx, _, acc| {
                let (dgamma, dbeta) = acc.split_at_mut(width);
                let (dy, x) = (
                    &dy[r.start * width..r.end * width],
                    &x[r.start * width..r.end * width],
                );
                for (((dxr, dyr), xr), st) in dx
                    .chunks_exact_mut(width)
                    .zip(dy.chunks_exact(width))
                    .zip(x.chunks_exact(width))
                    .zip(&stats[r])
                {
                    let [mean, rstd] = *st;
                    for c in 0..width {
                        let xhat = (xr[c] - mean) * rstd;
                        dgamma[c] += dyr[c] * xhat;
                        dbeta[c] += dyr[c];
                    }
                    let sum_g = lanes(dyr, |c, dy| dy * gamma[c]);
                    let sum_gx = lanes(dyr, |c, dy| dy * gamma[c] * (xr[c] - mean) * rstd);
                    for c in 0..width {
                        let xhat = (xr[c] - mean) * rstd;
                        let g = dyr[c] * gamma[c];
                        dxr[c] += rstd * (g - sum_g / n - xhat * sum_gx / n);
                    }
                }
            },
        );
    }
}

multiversion! {
    /// `y = GELU(x)`.
    pub fn gelu_forward(y: &mut [f32], x: &[f32]) {
        log_pass(|| (x.len(), y.len()));
        par_rows::<f32, f32>(x.len(), 1, y, &mut [], &mut [], &|r, y, _, _| {
            for (o, v) in y.iter_mut().zip(&x[r]) {
                *o = math::gelu(*v);
            }
        });
    }
}

multiversion! {
    /// The backward of [`gelu_forward`] in place: `d ← d · GELU'(x)`.
    pub fn gelu_backward(d: &mut [f32], x: &[f32]) {
        log_pass(|| (x.len() + d.len(), d.len()));
        par_rows::<f32, f32>(x.len(), 1, d, &mut [], &mut [], &|r, d, _, _| {
            for (g, v) in d.iter_mut().zip(&x[r]) {
                *g *= math::gelu_derivative(*v);
            }
        });
    }
}

/// The sum of eight partial sums, pairwise in a fixed order.
#[inline(always)]
fn sum_lanes(acc: [f32; 8]) -> f32 {
    let a4 = [
        acc[0] + acc[4],
        acc[1] + acc[5],
        acc[2] + acc[6],
        acc[3] + acc[7],
    ];
    (a4[0] + a4[2]) + (a4[1] + a4[3])
}

/// `Σ f(i, x[i])` with eight partial sums in a fixed order, so the compiler vectorises it.
#[inline(always)]
fn lanes(x: &[f32], f: impl Fn(usize, f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let whole = x.len() / 8 * 8;
    for (block, chunk) in x[..whole].chunks_exact(8).enumerate() {
        for (lane, (a, v)) in acc.iter_mut().zip(chunk).enumerate() {
            *a += f(block * 8 + lane, *v);
        }
    }
    let tail: f32 = (whole..x.len()).map(|i| f(i, x[i])).sum();
    sum_lanes(acc) + tail
}

/// `a · b` with eight partial sums, so the compiler vectorises it.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    sum_lanes(acc) + tail
}

/// `y += s · x`.
#[inline(always)]
fn axpy(y: &mut [f32], s: f32, x: &[f32]) {
    for (o, v) in y.iter_mut().zip(x) {
        *o += s * v;
    }
}

/// Marks an unused key slot.
pub const NO_KEY: u32 = u32::MAX;

/// The keys each query of one segment attends to: `slots` per query, `NO_KEY` where unused, and
/// the key-major index its backward scatters through.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Edges {
    /// Key slots per query.
    pub slots: usize,
    /// `keys[query · slots + s]`: the key's global row, or `NO_KEY`.
    pub keys: Vec<u32>,
    /// Per global key row `r`, its edges are `by_key[by_key_offsets[r]..by_key_offsets[r + 1]]`.
    pub by_key_offsets: Vec<u32>,
    /// Edge ids (`query · slots + s`) grouped by key row.
    pub by_key: Vec<u32>,
    /// Dense frames: queries come in frames of `slots` rows that attend to their own frame's
    /// rows, slot `s` to the frame's row `s` (or nothing). Such edges run a kernel that shares
    /// each frame's transposed keys among its queries.
    pub frames: bool,
    /// The global row of the first query (meaningful with `frames`).
    pub query_row0: usize,
}

impl Edges {
    /// Builds the key-major index over `total_rows` key rows, for queries whose first global row
    /// is `query_row0`, and detects dense frames.
    pub fn new(slots: usize, keys: Vec<u32>, total_rows: usize, query_row0: usize) -> Self {
        let mut edges = Self {
            keys,
            ..Self::default()
        };
        edges.index(slots, total_rows, query_row0);
        edges
    }

    /// Rebuilds the index after `keys` changed (reusing every buffer).
    pub fn index(&mut self, slots: usize, total_rows: usize, query_row0: usize) {
        self.slots = slots;
        self.query_row0 = query_row0;
        let counts = &mut self.by_key_offsets;
        counts.clear();
        counts.resize(total_rows + 1, 0);
        for &k in &self.keys {
            if k != NO_KEY {
                counts[k as usize + 1] += 1;
            }
        }
        for r in 0..total_rows {
            counts[r + 1] += counts[r];
        }
        self.by_key.clear();
        self.by_key.resize(counts[total_rows] as usize, 0);
        // Fill by key, advancing each key's cursor (kept in the offsets, restored after).
        for (e, &k) in self.keys.iter().enumerate() {
            if k != NO_KEY {
                let at = &mut counts[k as usize];
                self.by_key[*at as usize] = e as u32;
                *at += 1;
            }
        }
        for r in (1..=total_rows).rev() {
            counts[r] = counts[r - 1];
        }
        if let Some(first) = counts.first_mut() {
            *first = 0;
        }
        self.frames = (1..=MAX_FRAME_SLOTS).contains(&slots)
            && !self.keys.is_empty()
            && self.keys.len().is_multiple_of(slots * slots)
            && self.keys.iter().enumerate().all(|(e, &k)| {
                let (i, s) = (e / slots, e % slots);
                k == NO_KEY || k as usize == query_row0 + (i / slots) * slots + s
            });
    }

    /// Queries.
    pub fn queries(&self) -> usize {
        self.keys.len().checked_div(self.slots).unwrap_or(0)
    }

    /// Key rows with at least one edge.
    pub fn key_rows(&self) -> usize {
        self.by_key_offsets
            .windows(2)
            .filter(|w| w[1] > w[0])
            .count()
    }
}

/// The most slots a dense-frame kernel handles.
pub const MAX_FRAME_SLOTS: usize = 32;

thread_local! {
    static FRAME_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `rows` (`slots` rows of `width` from `src`) transposed into `dst` (`[width][slots]`).
fn transpose_into(dst: &mut Vec<f32>, src: &[f32], slots: usize, width: usize) {
    dst.clear();
    dst.resize(slots * width, 0.0);
    for j in 0..slots {
        for (c, v) in src[j * width..(j + 1) * width].iter().enumerate() {
            dst[c * slots + j] = *v;
        }
    }
}

/// `scores[j] = Σ_d a[d] · t[d][j]` over a head's columns of a transposed frame.
#[inline(always)]
fn frame_scores(
    scores: &mut [f32; MAX_FRAME_SLOTS],
    a: &[f32],
    t: &[f32],
    cols: std::ops::Range<usize>,
    slots: usize,
) {
    scores.fill(0.0);
    for (c, ad) in cols.zip(a) {
        let row = &t[c * slots..(c + 1) * slots];
        for (sc, kv) in scores.iter_mut().zip(row) {
            *sc += ad * kv;
        }
    }
}

/// The sum of a slot array, pairwise.
#[inline(always)]
fn sum_slots(x: &[f32; MAX_FRAME_SLOTS]) -> f32 {
    let mut half = [0.0f32; MAX_FRAME_SLOTS / 2];
    for (i, h) in half.iter_mut().enumerate() {
        *h = x[i] + x[i + MAX_FRAME_SLOTS / 2];
    }
    let mut quarter = [0.0f32; MAX_FRAME_SLOTS / 4];
    for (i, q) in quarter.iter_mut().enumerate() {
        *q = half[i] + half[i + MAX_FRAME_SLOTS / 4];
    }
    quarter.iter().sum()
}

/// The most heads an attention call may have.
pub const MAX_HEADS: usize = 16;

/// Shapes of one attention call.
#[derive(Debug, Clone, Copy)]
pub struct AttentionShape {
    /// Model width (all heads).
    pub width: usize,
    /// Heads.
    pub heads: usize,
    /// Bias columns (all layers' heads): the width of a row of the bias gradient.
    pub bias_stride: usize,
    /// This call's first bias column.
    pub bias_col: usize,
}

/// Attention of each query over its edge list: `p = softmax_e(q·k/√d + bias_e)` per head and
/// `out = Σ p v`. `k` and `v` hold every key row (global); `probs` gets `[queries · slots, heads]`.
/// The bias is column-major (`[bias column][queries · slots]`): head `h` reads column
/// `bias_col + h`, its slots of a query side by side, and a call reads only its own columns.
#[allow(clippy::too_many_arguments)]
pub fn attention_forward(
    out: &mut [f32],
    probs: &mut [f32],
    q: &[f32],
    k: &[f32],
    v: &[f32],
    edges: &Edges,
    bias: &[f32],
    shape: AttentionShape,
) {
    let AttentionShape {
        width,
        heads,
        bias_col,
        ..
    } = shape;
    let slots = edges.slots;
    let dh = width / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let edge_count = edges.keys.len();
    let head_bias = |h: usize| &bias[(bias_col + h) * edge_count..][..edge_count];
    // Queries, each key and value row once, the edges, their bias; outputs and probabilities.
    log_pass(|| {
        let read = q.len() + 2 * edges.key_rows() * width + edge_count * (1 + heads);
        (read, out.len() + probs.len())
    });
    // One query, slot-major: each key row is read once for all heads, the exponentials run
    // branch-free over the whole `[slots, heads]` row (an unused slot's score is −∞ and its
    // probability is set to 0 afterwards, so it never counts).
    let one = |i: usize, out_row: &mut [f32], p_row: &mut [f32]| {
        let qi = &q[i * width..(i + 1) * width];
        let keys = &edges.keys[i * slots..(i + 1) * slots];
        let mut max = [f32::NEG_INFINITY; MAX_HEADS];
        for (s, (&key, p)) in keys.iter().zip(p_row.chunks_exact_mut(heads)).enumerate() {
            if key == NO_KEY {
                p.fill(f32::NEG_INFINITY);
                continue;
            }
            let kr = &k[key as usize * width..(key as usize + 1) * width];
            for (h, (p, m)) in p.iter_mut().zip(&mut max).enumerate() {
                let cols = h * dh..(h + 1) * dh;
                *p = dot(&qi[cols.clone()], &kr[cols]) * scale + head_bias(h)[i * slots + s];
                *m = m.max(*p);
            }
        }
        // A head with no key at all gets zeros, not NaN.
        for m in &mut max[..heads] {
            if *m == f32::NEG_INFINITY {
                *m = 0.0;
            }
        }
        for p in p_row.chunks_exact_mut(heads) {
            for (p, m) in p.iter_mut().zip(&max) {
                *p = math::exp(*p - m);
            }
        }
        let mut sum = [0.0f32; MAX_HEADS];
        for (&key, p) in keys.iter().zip(p_row.chunks_exact_mut(heads)) {
            if key == NO_KEY {
                p.fill(0.0);
            } else {
                for (sum, p) in sum.iter_mut().zip(p.iter()) {
                    *sum += p;
                }
            }
        }
        let inv = sum.map(|s| if s > 0.0 { 1.0 / s } else { 0.0 });
        out_row.fill(0.0);
        for (&key, p) in keys.iter().zip(p_row.chunks_exact_mut(heads)) {
            if key == NO_KEY {
                continue;
            }
            let vr = &v[key as usize * width..(key as usize + 1) * width];
            for (h, (p, inv)) in p.iter_mut().zip(&inv).enumerate() {
                *p *= inv;
                if *p != 0.0 {
                    let cols = h * dh..(h + 1) * dh;
                    axpy(&mut out_row[cols.clone()], *p, &vr[cols]);
                }
            }
        }
    };
    let rows = edges.queries();
    if edges.frames {
        let frame = |f: usize, out_rows: &mut [f32], p_rows: &mut [f32]| {
            let base = edges.query_row0 + f * slots;
            FRAME_SCRATCH.with_borrow_mut(|kt| {
                transpose_into(kt, &k[base * width..(base + slots) * width], slots, width);
                let mut scores = [0.0f32; MAX_FRAME_SLOTS];
                for qi in 0..slots {
                    let i = f * slots + qi;
                    let out_row = &mut out_rows[qi * width..(qi + 1) * width];
                    let p_row = &mut p_rows[qi * slots * heads..(qi + 1) * slots * heads];
                    out_row.fill(0.0);
                    // 1 for a used slot, 0 for an unused one or past the frame.
                    let mut mask = [0.0f32; MAX_FRAME_SLOTS];
                    for (m, key) in mask.iter_mut().zip(&edges.keys[i * slots..(i + 1) * slots]) {
                        *m = if *key == NO_KEY { 0.0 } else { 1.0 };
                    }
                    for h in 0..heads {
                        let cols = h * dh..(h + 1) * dh;
                        let edge_bias = &head_bias(h)[i * slots..(i + 1) * slots];
                        frame_scores(
                            &mut scores,
                            &q[i * width..][cols.clone()],
                            kt,
                            cols.clone(),
                            slots,
                        );
                        let mut max = f32::NEG_INFINITY;
                        for s in 0..slots {
                            let logit = scores[s] * scale + edge_bias[s];
                            scores[s] = logit;
                            max = max.max(if mask[s] > 0.0 {
                                logit
                            } else {
                                f32::NEG_INFINITY
                            });
                        }
                        // Branch-free over the whole slot array, so it vectorises.
                        for (sc, m) in scores.iter_mut().zip(&mask) {
                            *sc = math::exp(*sc - max) * m;
                        }
                        let sum = sum_slots(&scores);
                        let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                        for s in 0..slots {
                            let p = scores[s] * inv;
                            p_row[s * heads + h] = p;
                            if p != 0.0 {
                                axpy(
                                    &mut out_row[cols.clone()],
                                    p,
                                    &v[(base + s) * width..][cols.clone()],
                                );
                            }
                        }
                    }
                }
            });
        };
        let chunk = slots * width;
        let pchunk = slots * slots * heads;
        if rows >= PARALLEL_ROWS {
            out.par_chunks_mut(chunk)
                .zip(probs.par_chunks_mut(pchunk))
                .enumerate()
                .for_each(|(f, (o, p))| frame(f, o, p));
        } else {
            for (f, (o, p)) in out
                .chunks_mut(chunk)
                .zip(probs.chunks_mut(pchunk))
                .enumerate()
            {
                frame(f, o, p);
            }
        }
    } else if rows >= PARALLEL_ROWS {
        out.par_chunks_mut(width)
            .zip(probs.par_chunks_mut(slots * heads))
            .enumerate()
            .for_each(|(i, (o, p))| one(i, o, p));
    } else {
        for (i, (o, p)) in out
            .chunks_mut(width)
            .zip(probs.chunks_mut(slots * heads))
            .enumerate()
        {
            one(i, o, p);
        }
    }
}

/// What an attention call's backward reads: its forward's inputs and probabilities, and the
/// gradient at its output.
#[derive(Debug, Clone, Copy)]
pub struct AttentionTape<'a> {
    /// Gradient at the output, `[queries, width]`.
    pub dout: &'a [f32],
    /// The forward's probabilities.
    pub probs: &'a [f32],
    /// Queries, `[queries, width]`.
    pub q: &'a [f32],
    /// Keys, every global row.
    pub k: &'a [f32],
    /// Values, every global row.
    pub v: &'a [f32],
    /// The edges.
    pub edges: &'a Edges,
    /// Width, heads and the bias columns of the forward call.
    pub shape: AttentionShape,
}

/// The backward of [`attention_forward`]: writes `dq` and the bias gradient per edge and head
/// into `dbias` (row-major, `[queries · slots, bias_stride]`, at this call's columns: a task
/// writes the rows of its own queries), adds to `dk` and `dv` (global rows).
pub fn attention_backward(
    dq: &mut [f32],
    dbias: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    tape: &AttentionTape<'_>,
) {
    // Output gradients, probabilities, queries, each key and value row and its gradients once,
    // the edges; query and bias gradients.
    log_pass(|| {
        let (width, heads) = (tape.shape.width, tape.shape.heads);
        let key_rows = tape.edges.key_rows() * width;
        let edge_count = tape.edges.keys.len();
        let read = tape.dout.len() + tape.probs.len() + tape.q.len() + 4 * key_rows + edge_count;
        (read, dq.len() + edge_count * heads + 2 * key_rows)
    });
    if tape.edges.frames {
        attention_backward_frames(dq, dbias, dk, dv, tape);
        return;
    }
    let AttentionTape {
        dout,
        probs,
        q,
        k,
        v,
        edges,
        shape:
            AttentionShape {
                width,
                heads,
                bias_stride,
                bias_col,
            },
    } = *tape;
    let slots = edges.slots;
    let dh = width / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let per_query = |i: usize, dq_row: &mut [f32], ds_row: &mut [f32]| {
        let go = &dout[i * width..(i + 1) * width];
        dq_row.fill(0.0);
        for h in 0..heads {
            let cols = h * dh..(h + 1) * dh;
            let mut weighted = 0.0;
            for s in 0..slots {
                let key = edges.keys[i * slots + s];
                let dp = if key == NO_KEY {
                    0.0
                } else {
                    dot(&go[cols.clone()], &v[key as usize * width..][cols.clone()])
                };
                ds_row[s * bias_stride + bias_col + h] = dp;
                weighted += dp * probs[(i * slots + s) * heads + h];
            }
            for s in 0..slots {
                let p = probs[(i * slots + s) * heads + h];
                let ds = p * (ds_row[s * bias_stride + bias_col + h] - weighted);
                ds_row[s * bias_stride + bias_col + h] = ds;
                let key = edges.keys[i * slots + s];
                if key != NO_KEY && ds != 0.0 {
                    axpy(
                        &mut dq_row[cols.clone()],
                        ds * scale,
                        &k[key as usize * width..][cols.clone()],
                    );
                }
            }
        }
    };
    let rows = edges.queries();
    if rows >= PARALLEL_ROWS {
        dq.par_chunks_mut(width)
            .zip(dbias.par_chunks_mut(slots * bias_stride))
            .enumerate()
            .for_each(|(i, (d, s))| per_query(i, d, s));
    } else {
        for (i, (d, s)) in dq
            .chunks_mut(width)
            .zip(dbias.chunks_mut(slots * bias_stride))
            .enumerate()
        {
            per_query(i, d, s);
        }
    }
    let dbias: &[f32] = dbias;
    let per_key = |r: usize, dk_row: &mut [f32], dv_row: &mut [f32]| {
        let range = edges.by_key_offsets[r] as usize..edges.by_key_offsets[r + 1] as usize;
        for &e in &edges.by_key[range] {
            let e = e as usize;
            let i = e / slots;
            let qi = &q[i * width..(i + 1) * width];
            let go = &dout[i * width..(i + 1) * width];
            for h in 0..heads {
                let cols = h * dh..(h + 1) * dh;
                axpy(
                    &mut dk_row[cols.clone()],
                    dbias[e * bias_stride + bias_col + h] * scale,
                    &qi[cols.clone()],
                );
                axpy(&mut dv_row[cols.clone()], probs[e * heads + h], &go[cols]);
            }
        }
    };
    if rows >= PARALLEL_ROWS {
        dk.par_chunks_mut(width)
            .zip(dv.par_chunks_mut(width))
            .enumerate()
            .for_each(|(r, (a, b))| per_key(r, a, b));
    } else {
        for (r, (a, b)) in dk.chunks_mut(width).zip(dv.chunks_mut(width)).enumerate() {
            if edges.by_key_offsets[r] != edges.by_key_offsets[r + 1] {
                per_key(r, a, b);
            }
        }
    }
}

/// [`attention_backward`] for dense frames: each frame's queries, keys and values are its own
/// rows, so a frame is one independent task.
fn attention_backward_frames(
    dq: &mut [f32],
    dbias: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    tape: &AttentionTape<'_>,
) {
    let (dout, probs, q, k, v) = (tape.dout, tape.probs, tape.q, tape.k, tape.v);
    let edges = tape.edges;
    let AttentionShape {
        width,
        heads,
        bias_stride,
        bias_col,
    } = tape.shape;
    let slots = edges.slots;
    let dh = width / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let rows = edges.queries();
    let row0 = edges.query_row0;
    let seg = row0 * width..(row0 + rows) * width;
    let frame =
        |f: usize, dq_f: &mut [f32], ds_f: &mut [f32], dk_f: &mut [f32], dv_f: &mut [f32]| {
            let base = row0 + f * slots;
            FRAME_SCRATCH.with_borrow_mut(|vt| {
                transpose_into(vt, &v[base * width..(base + slots) * width], slots, width);
                let mut dp = [0.0f32; MAX_FRAME_SLOTS];
                dq_f.fill(0.0);
                for qi in 0..slots {
                    let i = f * slots + qi;
                    let go = &dout[i * width..(i + 1) * width];
                    let qr = &q[i * width..(i + 1) * width];
                    for h in 0..heads {
                        let cols = h * dh..(h + 1) * dh;
                        frame_scores(&mut dp, &go[cols.clone()], vt, cols.clone(), slots);
                        let p_at = |s: usize| probs[(i * slots + s) * heads + h];
                        let weighted: f32 = (0..slots).map(|s| p_at(s) * dp[s]).sum();
                        for s in 0..slots {
                            let p = p_at(s);
                            let ds = p * (dp[s] - weighted);
                            ds_f[(qi * slots + s) * bias_stride + bias_col + h] = ds;
                            if p == 0.0 {
                                continue;
                            }
                            let key = &k[(base + s) * width..(base + s + 1) * width];
                            axpy(
                                &mut dq_f[qi * width..][cols.clone()],
                                ds * scale,
                                &key[cols.clone()],
                            );
                            axpy(
                                &mut dk_f[s * width..][cols.clone()],
                                ds * scale,
                                &qr[cols.clone()],
                            );
                            axpy(&mut dv_f[s * width..][cols.clone()], p, &go[cols.clone()]);
                        }
                    }
                }
            });
        };
    let (dk, dv) = (&mut dk[seg.clone()], &mut dv[seg]);
    let chunk = slots * width;
    let schunk = slots * slots * bias_stride;
    if rows >= PARALLEL_ROWS {
        dq.par_chunks_mut(chunk)
            .zip(dbias.par_chunks_mut(schunk))
            .zip(dk.par_chunks_mut(chunk).zip(dv.par_chunks_mut(chunk)))
            .enumerate()
            .for_each(|(f, ((a, b), (c, d)))| frame(f, a, b, c, d));
    } else {
        for (f, ((a, b), (c, d))) in dq
            .chunks_mut(chunk)
            .zip(dbias.chunks_mut(schunk))
            .zip(dk.chunks_mut(chunk).zip(dv.chunks_mut(chunk)))
            .enumerate()
        {
            frame(f, a, b, c, d);
        }
    }
}

/// Width of the positional encoding of a 3-vector with `frequencies` octaves.
pub const fn encoding_width(frequencies: usize) -> usize {
    3 + 6 * frequencies
}

/// Positional encoding (METHOD.md): `[x, sin(2^f π x_d), cos(2^f π x_d)]` for f in
/// `0..frequencies`, per axis d, written to `out` (`encoding_width(frequencies)` values). Each
/// octave comes from the one below by the double-angle formulas, re-anchored on an exact
/// sin/cos every fourth octave (absolute error below 1e-5).
pub fn positional_encoding(out: &mut [f32], x: [f32; 3], frequencies: usize) {
    encode_lane::<1>(out, &[(0, x)], frequencies);
}

/// [`positional_encoding`] of many vectors at once: `xs[i].1` is encoded into
/// `out[xs[i].0..][..encoding_width(frequencies)]`. Runs over lanes of 16 vectors, so the sines
/// and cosines vectorise; the values equal the one-at-a-time encoding's.
pub fn positional_encodings(out: &mut [f32], xs: &[(usize, [f32; 3])], frequencies: usize) {
    for lane in xs.chunks(16) {
        encode_lane::<16>(out, lane, frequencies);
    }
}

/// The positional encoding of up to `N` vectors side by side (`lane.len() ≤ N`; see
/// [`positional_encodings`]): every operation runs over the `N` lanes.
#[inline(always)]
fn encode_lane<const N: usize>(out: &mut [f32], lane: &[(usize, [f32; 3])], frequencies: usize) {
    for (d, row) in (0..3).map(|d| (d, 3 + 2 * frequencies * d)) {
        let mut x = [0.0f32; N];
        for (x, (at, v)) in x.iter_mut().zip(lane) {
            *x = v[d];
            out[at + d] = v[d];
        }
        let (mut s, mut c) = ([0.0f32; N], [1.0f32; N]);
        let mut a = std::f32::consts::PI;
        for f in 0..frequencies {
            if f % 4 == 0 {
                for i in 0..N {
                    (s[i], c[i]) = math::sin_cos(a * x[i]);
                }
            } else {
                for i in 0..N {
                    (s[i], c[i]) = (2.0 * s[i] * c[i], (c[i] - s[i]) * (c[i] + s[i]));
                }
            }
            for (i, (at, _)) in lane.iter().enumerate() {
                out[at + row + 2 * f] = s[i];
                out[at + row + 2 * f + 1] = c[i];
            }
            a *= 2.0;
        }
    }
}

/// The backward of [`positional_encoding`]: the gradient with respect to `x`.
pub fn positional_encoding_backward(dout: &[f32], x: [f32; 3], frequencies: usize) -> [f32; 3] {
    let mut encoded = vec![0.0; encoding_width(frequencies)];
    positional_encoding(&mut encoded, x, frequencies);
    let mut dx = [dout[0], dout[1], dout[2]];
    let mut o = 3;
    for d in dx.iter_mut() {
        let mut a = std::f32::consts::PI;
        for _ in 0..frequencies {
            let (s, c) = (encoded[o], encoded[o + 1]);
            *d += dout[o] * a * c - dout[o + 1] * a * s;
            o += 2;
            a *= 2.0;
        }
    }
    dx
}

multiversion! {
    /// Max over each group of rows: group `g` is rows `offsets[g]..offsets[g + 1]` of `x`
    /// (`[rows, width]`); an empty group gives zeros. Keeps the arg-max row per output value.
    pub fn max_pool_forward(
        out: &mut [f32],
        argmax: &mut [u32],
        x: &[f32],
        offsets: &[u32],
        width: usize,
    ) {
        let groups = offsets.len().saturating_sub(1);
        let per_group = x.len() / groups.max(1);
        log_pass(|| (x.len() + offsets.len(), out.len() + argmax.len()));
        par_rows(
            groups,
            per_group,
            out,
            argmax,
            &mut [],
            &|r, out, argmax, _| {
                for (g, (o, a)) in r.zip(
                    out.chunks_exact_mut(width)
                        .zip(argmax.chunks_exact_mut(width)),
                ) {
                    let (start, end) = (offsets[g] as usize, offsets[g + 1] as usize);
                    if start == end {
                        o.fill(0.0);
                        a.fill(NO_KEY);
                        continue;
                    }
                    o.copy_from_slice(&x[start * width..(start + 1) * width]);
                    a.fill(start as u32);
                    for r in start + 1..end {
                        for c in 0..width {
                            let value = x[r * width + c];
                            if value > o[c] {
                                o[c] = value;
                                a[c] = r as u32;
                            }
                        }
                    }
                }
            },
        );
    }
}

/// The backward of [`max_pool_forward`]: adds each output gradient to its arg-max row of `dx`.
pub fn max_pool_backward(dx: &mut [f32], dout: &[f32], argmax: &[u32], width: usize) {
    log_pass(|| (3 * dout.len(), dout.len()));
    for (i, (&d, &a)) in dout.iter().zip(argmax).enumerate() {
        if a != NO_KEY {
            dx[a as usize * width + i % width] += d;
        }
    }
}

/// Mean squared error over the rows with a non-zero weight: `Σ w (y − t)² / (Σ w · width)`,
/// and its gradient in `dy`.
pub fn mse(dy: &mut [f32], y: &[f32], target: &[f32], row_weight: &[f32], width: usize) -> f32 {
    let total: f32 = row_weight.iter().sum::<f32>() * width as f32;
    if total <= 0.0 {
        dy.fill(0.0);
        return 0.0;
    }
    let mut loss = 0.0f64;
    for (r, w) in row_weight.iter().enumerate() {
        for c in r * width..(r + 1) * width {
            let e = y[c] - target[c];
            loss += (w * e * e) as f64;
            dy[c] = 2.0 * w * e / total;
        }
    }
    (loss / total as f64) as f32
}

/// Runs `f` on one of rayon's worker threads. The parallel ops inside then split their work by
/// joins with the other workers, where from any other thread each op would send its job to the
/// pool and sleep until it is done (a wake-up and a hand-back per op). Training steps run so.
pub fn on_worker<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::params::Rng;

    fn random(rng: &mut Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.normal()).collect()
    }

    fn assert_near(what: &str, a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    /// The work log holds each matmul and each other op's memory pass, and only while logging.
    #[test]
    fn the_work_log_records_matmuls_and_memory_passes() {
        let (rows, w) = (5, 4);
        let x = vec![0.5f32; rows * w];
        let (gamma, beta) = (vec![1.0f32; w], vec![0.0f32; w]);
        let (mut y, mut stats) = (vec![0.0; rows * w], vec![[0.0; 2]; rows]);
        let wt = vec![0.1f32; w * w];
        let ((), work) = log_work(|| {
            layer_norm_forward(&mut y, &mut stats, &x, &gamma, &beta);
            linear_forward(&mut y, &x, &wt, &beta, w, None);
        });
        assert_eq!(
            work.passes,
            vec![
                MemoryPass {
                    read: rows * w,
                    written: rows * w + 2 * rows
                },
                MemoryPass {
                    read: w,
                    written: rows * w
                },
            ]
        );
        assert_eq!(work.matmuls.len(), 1);
        assert_eq!(
            (work.matmuls[0].m, work.matmuls[0].k, work.matmuls[0].n),
            (rows, w, w)
        );
        gelu_forward(&mut y, &x);
        let ((), empty) = log_work(|| ());
        assert_eq!(empty, Work::default());
    }

    /// Every instruction-set level computes the same values, bit for bit (wider vectors change
    /// how many lanes run at once, not the arithmetic).
    #[test]
    fn every_simd_level_gives_the_same_values() {
        use crate::engine::simd::{Level, with_level};
        let mut rng = Rng::new(4);
        let (rows, w) = (300, 24);
        let (x, gamma, beta, dy) = (
            random(&mut rng, rows * w),
            random(&mut rng, w),
            random(&mut rng, w),
            random(&mut rng, rows * w),
        );
        let (wt, b) = (random(&mut rng, w * w), random(&mut rng, w));
        let run = |level: Level| {
            with_level(level, || {
                let (mut y, mut stats) = (vec![0.0; rows * w], vec![[0.0; 2]; rows]);
                layer_norm_forward(&mut y, &mut stats, &x, &gamma, &beta);
                let (mut dx, mut dgb) = (vec![0.0; rows * w], vec![0.0; 2 * w]);
                layer_norm_backward(&mut dx, &mut dgb, &dy, &x, &stats, &gamma);
                let mut g = vec![0.0; rows * w];
                gelu_forward(&mut g, &x);
                let mut d = dy.clone();
                gelu_backward(&mut d, &x);
                let mut out = vec![0.0; rows * w];
                linear_forward(&mut out, &x, &wt, &b, w, Some(&dy));
                let (mut dw, mut db) = (vec![0.0; w * w], vec![0.0; w]);
                linear_backward(&dy, &x, &wt, w, &mut dw, &mut db, None);
                [y, dx, dgb, g, d, out, db]
            })
        };
        let base = run(Level::Base);
        for level in Level::ALL.into_iter().filter(|l| l.supported()) {
            assert_eq!(run(level), base, "{level:?}");
        }
    }

    /// Passes large enough to be split across threads give what the same op gives row by row
    /// (each row alone is far below the split size, so it runs on one thread).
    #[test]
    fn split_passes_give_what_row_by_row_passes_give() {
        let mut rng = Rng::new(9);
        let (rows, w) = (4096, 32);
        assert!(rows * w >= PARALLEL_VALUES);
        let (x, gamma, beta, dy) = (
            random(&mut rng, rows * w),
            random(&mut rng, w),
            random(&mut rng, w),
            random(&mut rng, rows * w),
        );
        on_worker(|| {
            // Layer norm, forward and backward.
            let (mut y, mut stats) = (vec![0.0; rows * w], vec![[0.0; 2]; rows]);
            layer_norm_forward(&mut y, &mut stats, &x, &gamma, &beta);
            let (mut dx, mut dgb) = (vec![0.0; rows * w], vec![0.0; 2 * w]);
            layer_norm_backward(&mut dx, &mut dgb, &dy, &x, &stats, &gamma);
            let (mut y1, mut dx1, mut dgb1) =
                (vec![0.0; rows * w], vec![0.0; rows * w], vec![0.0; 2 * w]);
            let mut stats1 = vec![[0.0; 2]; rows];
            for r in 0..rows {
                let row = r * w..(r + 1) * w;
                layer_norm_forward(
                    &mut y1[row.clone()],
                    &mut stats1[r..r + 1],
                    &x[row.clone()],
                    &gamma,
                    &beta,
                );
                layer_norm_backward(
                    &mut dx1[row.clone()],
                    &mut dgb1,
                    &dy[row.clone()],
                    &x[row],
                    &stats1[r..r + 1],
                    &gamma,
                );
            }
            assert_near("layer norm", &y, &y1);
            assert_near("layer norm dx", &dx, &dx1);
            assert_near("layer norm dγ dβ", &dgb, &dgb1);
            // A linear with a residual, and its bias gradient (a column sum over all rows).
            let (wt, b) = (random(&mut rng, w * w), random(&mut rng, w));
            let mut out = vec![0.0; rows * w];
            linear_forward(&mut out, &x, &wt, &b, w, Some(&dy));
            let (mut dw, mut db) = (vec![0.0; w * w], vec![0.0; w]);
            linear_backward(&dy, &x, &wt, w, &mut dw, &mut db, None);
            let (mut out1, mut db1) = (vec![0.0; rows * w], vec![0.0; w]);
            for r in 0..rows {
                let row = r * w..(r + 1) * w;
                linear_forward(
                    &mut out1[row.clone()],
                    &x[row.clone()],
                    &wt,
                    &b,
                    w,
                    Some(&dy[row.clone()]),
                );
                linear_backward(
                    &dy[row.clone()],
                    &x[row],
                    &wt,
                    w,
                    &mut vec![0.0; w * w],
                    &mut db1,
                    None,
                );
            }
            assert_near("linear", &out, &out1);
            assert_near("linear db", &db, &db1);
            // GELU and its backward, elementwise.
            let (mut g, mut d) = (vec![0.0; rows * w], dy.clone());
            gelu_forward(&mut g, &x);
            gelu_backward(&mut d, &x);
            for i in 0..rows * w {
                assert_eq!(g[i], math::gelu(x[i]));
                assert_eq!(d[i], dy[i] * math::gelu_derivative(x[i]));
            }
            // Max-pool over groups of 8 rows.
            let offsets: Vec<u32> = (0..=rows / 8).map(|g| (g * 8) as u32).collect();
            let (mut pooled, mut arg) = (vec![0.0; rows / 8 * w], vec![0; rows / 8 * w]);
            max_pool_forward(&mut pooled, &mut arg, &x, &offsets, w);
            for (i, (p, a)) in pooled.iter().zip(&arg).enumerate() {
                let (g, c) = (i / w, i % w);
                let best = (g * 8..g * 8 + 8)
                    .map(|r| x[r * w + c])
                    .fold(f32::MIN, f32::max);
                assert_eq!(*p, best);
                assert_eq!(x[*a as usize * w + c], best);
            }
            let mut z = x.clone();
            zero(&mut z);
            assert!(z.iter().all(|v| *v == 0.0));
        });
    }
}
