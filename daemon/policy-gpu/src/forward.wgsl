// The policy network's forward ops on wgpu. Every op reads its sizes and offsets from one
// uniform slot (dynamic offset); activations live in one arena, weights in one parameter
// buffer, indices (edge keys, group offsets) in one u32 buffer.

struct Op {
    m: u32, k: u32, n: u32, a: u32,
    b: u32, c: u32, bias: u32, flags: u32,
    e0: u32, e1: u32, e2: u32, e3: u32,
    e4: u32, e5: u32, e6: u32, e7: u32,
}

const NONE: u32 = 0xffffffffu;
const ACCUMULATE: u32 = 1u;
const MAX_SLOTS: u32 = 32u;

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read_write> arena: array<f32>;
@group(0) @binding(2) var<storage, read> index: array<u32>;
@group(0) @binding(3) var<uniform> op: Op;

var<workgroup> tile_a: array<array<f32, 16>, 16>;
var<workgroup> tile_b: array<array<f32, 16>, 16>;

// C[m, n] (+)= A[m, k] (arena, offset a) · B[k, n] (params, offset b) (+ bias[n], params).
@compute @workgroup_size(16, 16)
fn matmul(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let row = wid.y * 16u + lid.y;
    let col = wid.x * 16u + lid.x;
    var sum = 0.0;
    for (var t = 0u; t < op.k; t += 16u) {
        let ak = t + lid.x;
        var av = 0.0;
        if (row < op.m && ak < op.k) { av = arena[op.a + row * op.k + ak]; }
        tile_a[lid.y][lid.x] = av;
        let bk = t + lid.y;
        var bv = 0.0;
        if (bk < op.k && col < op.n) { bv = params[op.b + bk * op.n + col]; }
        tile_b[lid.y][lid.x] = bv;
        workgroupBarrier();
        for (var i = 0u; i < 16u; i++) {
            sum += tile_a[lid.y][i] * tile_b[i][lid.x];
        }
        workgroupBarrier();
    }
    if (row < op.m && col < op.n) {
        let o = op.c + row * op.n + col;
        var v = sum;
        if (op.bias != NONE) { v += params[op.bias + col]; }
        if ((op.flags & ACCUMULATE) != 0u) { v += arena[o]; }
        arena[o] = v;
    }
}

// Layer norm of m rows of width k: arena[c..] = LN(arena[a..]) · params[b..] + params[bias..].
@compute @workgroup_size(64)
fn layer_norm(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x;
    if (row >= op.m) { return; }
    let x = op.a + row * op.k;
    var mean = 0.0;
    for (var i = 0u; i < op.k; i++) { mean += arena[x + i]; }
    mean /= f32(op.k);
    var variance = 0.0;
    for (var i = 0u; i < op.k; i++) { let d = arena[x + i] - mean; variance += d * d; }
    variance /= f32(op.k);
    let rstd = 1.0 / sqrt(variance + 1e-5);
    let y = op.c + row * op.k;
    for (var i = 0u; i < op.k; i++) {
        arena[y + i] = (arena[x + i] - mean) * rstd * params[op.b + i] + params[op.bias + i];
    }
}

// arena[c + i] = GELU(arena[a + i]) (tanh form) for i < m.
@compute @workgroup_size(256)
fn gelu(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    if (i >= op.m) { return; }
    let x = arena[op.a + i];
    arena[op.c + i] = 0.5 * x * (1.0 + tanh(0.7978846 * (x + 0.044715 * x * x * x)));
}

// arena[c + i] = arena[a + i] for i < m.
@compute @workgroup_size(256)
fn copy(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    if (i >= op.m) { return; }
    arena[op.c + i] = arena[op.a + i];
}

// Edge-list attention, one invocation per (query, head): m queries, k slots, n width,
// e0 heads; q at a, keys at b, values at c (global rows), key slots in index at e1, bias rows
// at e2 (stride e3, first column e4), output at e5.
@compute @workgroup_size(64)
fn attention(@builtin(global_invocation_id) gid: vec3<u32>) {
    let heads = op.e0;
    let item = gid.x;
    if (item >= op.m * heads) { return; }
    let i = item / heads;
    let h = item % heads;
    let width = op.n;
    let dh = width / heads;
    let scale = 1.0 / sqrt(f32(dh));
    var scores: array<f32, 32>;
    var best = -3.0e38;
    var any = false;
    for (var s = 0u; s < op.k; s++) {
        let key = index[op.e1 + i * op.k + s];
        if (key == NONE) { continue; }
        var dot = 0.0;
        for (var d = 0u; d < dh; d++) {
            dot += arena[op.a + i * width + h * dh + d] * arena[op.b + key * width + h * dh + d];
        }
        let score = dot * scale + arena[op.e2 + (i * op.k + s) * op.e3 + op.e4 + h];
        scores[s] = score;
        best = max(best, score);
        any = true;
    }
    let out = op.e5 + i * width + h * dh;
    for (var d = 0u; d < dh; d++) { arena[out + d] = 0.0; }
    if (!any) { return; }
    var sum = 0.0;
    for (var s = 0u; s < op.k; s++) {
        let key = index[op.e1 + i * op.k + s];
        if (key == NONE) { continue; }
        let e = exp(scores[s] - best);
        scores[s] = e;
        sum += e;
    }
    for (var s = 0u; s < op.k; s++) {
        let key = index[op.e1 + i * op.k + s];
        if (key == NONE) { continue; }
        let p = scores[s] / sum;
        for (var d = 0u; d < dh; d++) {
            arena[out + d] += p * arena[op.c + key * width + h * dh + d];
        }
    }
}

// Max over groups: m groups of width k; rows at a, group offsets (m + 1) in index at b,
// output at c (zeros for an empty group).
@compute @workgroup_size(64)
fn max_pool(@builtin(global_invocation_id) gid: vec3<u32>) {
    let item = gid.x;
    if (item >= op.m * op.k) { return; }
    let g = item / op.k;
    let d = item % op.k;
    let start = index[op.b + g];
    let end = index[op.b + g + 1u];
    var best = 0.0;
    if (end > start) {
        best = arena[op.a + start * op.k + d];
        for (var r = start + 1u; r < end; r++) {
            best = max(best, arena[op.a + r * op.k + d]);
        }
    }
    arena[op.c + item] = best;
}
