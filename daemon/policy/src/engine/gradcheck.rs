//! Every op's backward against central finite differences of an independent f64 reference.

use super::ops::*;
use super::params::Rng;

/// Central differences of `f` at `x`.
fn numeric_grad(f: &dyn Fn(&[f64]) -> f64, x: &[f64]) -> Vec<f64> {
    let h = 1e-6;
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let keep = x[i];
            x[i] = keep + h;
            let up = f(&x);
            x[i] = keep - h;
            let down = f(&x);
            x[i] = keep;
            (up - down) / (2.0 * h)
        })
        .collect()
}

/// ‖a − b‖ / ‖b‖.
fn relative_error(analytic: &[f32], numeric: &[f64]) -> f64 {
    let diff: f64 = analytic
        .iter()
        .zip(numeric)
        .map(|(a, b)| (*a as f64 - b).powi(2))
        .sum();
    let norm: f64 = numeric.iter().map(|b| b * b).sum();
    (diff / norm.max(1e-30)).sqrt()
}

fn assert_close(what: &str, analytic: &[f32], numeric: &[f64]) {
    let e = relative_error(analytic, numeric);
    assert!(e < 1e-3, "{what}: relative error {e:.2e}");
}

fn random(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal()).collect()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|x| *x as f64).collect()
}

fn dot(a: &[f64], r: &[f32]) -> f64 {
    a.iter().zip(r).map(|(a, r)| a * *r as f64).sum()
}

fn linear_ref(x: &[f64], w: &[f64], b: &[f64], w_in: usize) -> Vec<f64> {
    let w_out = b.len();
    let rows = x.len() / w_in;
    let mut y = vec![0.0; rows * w_out];
    for r in 0..rows {
        for o in 0..w_out {
            y[r * w_out + o] = b[o]
                + (0..w_in)
                    .map(|i| x[r * w_in + i] * w[i * w_out + o])
                    .sum::<f64>();
        }
    }
    y
}

#[test]
fn linear_backward_matches_finite_differences() {
    let mut rng = Rng::new(1);
    let (rows, w_in, w_out) = (5, 7, 3);
    let (x, w, b) = (
        random(&mut rng, rows * w_in),
        random(&mut rng, w_in * w_out),
        random(&mut rng, w_out),
    );
    let r = random(&mut rng, rows * w_out);
    let mut y = vec![0.0; rows * w_out];
    linear_forward(&mut y, &x, &w, &b, w_in, None);
    let reference = linear_ref(&f64s(&x), &f64s(&w), &f64s(&b), w_in);
    assert_close("forward", &y, &reference);
    let residual = random(&mut rng, rows * w_out);
    linear_forward(&mut y, &x, &w, &b, w_in, Some(&residual));
    let with_residual: Vec<f64> = reference
        .iter()
        .zip(&residual)
        .map(|(a, r)| a + *r as f64)
        .collect();
    assert_close("forward with a residual", &y, &with_residual);
    let (mut dw, mut db, mut dx) = (vec![0.0; w.len()], vec![0.0; b.len()], vec![0.0; x.len()]);
    linear_backward(&r, &x, &w, w_in, &mut dw, &mut db, Some((&mut dx, false)));
    let (xd, wd, bd) = (f64s(&x), f64s(&w), f64s(&b));
    assert_close(
        "dx",
        &dx,
        &numeric_grad(&|v| dot(&linear_ref(v, &wd, &bd, w_in), &r), &xd),
    );
    assert_close(
        "dw",
        &dw,
        &numeric_grad(&|v| dot(&linear_ref(&xd, v, &bd, w_in), &r), &wd),
    );
    assert_close(
        "db",
        &db,
        &numeric_grad(&|v| dot(&linear_ref(&xd, &wd, v, w_in), &r), &bd),
    );
}

fn layer_norm_ref(x: &[f64], g: &[f64], b: &[f64]) -> Vec<f64> {
    let w = g.len();
    x.chunks(w)
        .flat_map(|row| {
            let mean = row.iter().sum::<f64>() / w as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / w as f64;
            let rstd = 1.0 / (var + 1e-5).sqrt();
            row.iter()
                .enumerate()
                .map(move |(c, v)| (v - mean) * rstd * g[c] + b[c])
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn layer_norm_backward_matches_finite_differences() {
    let mut rng = Rng::new(2);
    let (rows, w) = (4, 9);
    let (x, g, b) = (
        random(&mut rng, rows * w),
        random(&mut rng, w),
        random(&mut rng, w),
    );
    let r = random(&mut rng, rows * w);
    let mut y = vec![0.0; rows * w];
    let mut stats = vec![[0.0; 2]; rows];
    layer_norm_forward(&mut y, &mut stats, &x, &g, &b);
    assert_close(
        "forward",
        &y,
        &layer_norm_ref(&f64s(&x), &f64s(&g), &f64s(&b)),
    );
    let (mut dx, mut dgb) = (vec![0.0; x.len()], vec![0.0; 2 * w]);
    layer_norm_backward(&mut dx, &mut dgb, &r, &x, &stats, &g);
    let (dg, db) = dgb.split_at(w);
    let (xd, gd, bd) = (f64s(&x), f64s(&g), f64s(&b));
    assert_close(
        "dx",
        &dx,
        &numeric_grad(&|v| dot(&layer_norm_ref(v, &gd, &bd), &r), &xd),
    );
    assert_close(
        "dgamma",
        dg,
        &numeric_grad(&|v| dot(&layer_norm_ref(&xd, v, &bd), &r), &gd),
    );
    assert_close(
        "dbeta",
        db,
        &numeric_grad(&|v| dot(&layer_norm_ref(&xd, &gd, v), &r), &bd),
    );
}

#[test]
fn gelu_backward_matches_finite_differences() {
    let mut rng = Rng::new(3);
    let x = random(&mut rng, 64)
        .iter()
        .map(|v| v * 3.0)
        .collect::<Vec<_>>();
    let r = random(&mut rng, 64);
    let gelu_ref = |v: &[f64]| -> Vec<f64> {
        v.iter()
            .map(|x| {
                0.5 * x * (1.0 + (0.797_884_560_802_865_4 * (x + 0.044_715 * x * x * x)).tanh())
            })
            .collect()
    };
    let mut y = vec![0.0; 64];
    gelu_forward(&mut y, &x);
    assert_close("forward", &y, &gelu_ref(&f64s(&x)));
    let mut d = r.clone();
    gelu_backward(&mut d, &x);
    assert_close(
        "dx",
        &d,
        &numeric_grad(&|v| dot(&gelu_ref(v), &r), &f64s(&x)),
    );
}

#[allow(clippy::too_many_arguments)]
fn attention_ref(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    bias: &[f64],
    edges: &Edges,
    width: usize,
    heads: usize,
    col: usize,
) -> Vec<f64> {
    let dh = width / heads;
    let mut out = vec![0.0; edges.queries() * width];
    for i in 0..edges.queries() {
        for h in 0..heads {
            let valid: Vec<(usize, usize)> = (0..edges.slots)
                .filter_map(|s| {
                    let key = edges.keys[i * edges.slots + s];
                    (key != NO_KEY).then_some((s, key as usize))
                })
                .collect();
            let scores: Vec<f64> = valid
                .iter()
                .map(|&(s, key)| {
                    (0..dh)
                        .map(|d| q[i * width + h * dh + d] * k[key * width + h * dh + d])
                        .sum::<f64>()
                        / (dh as f64).sqrt()
                        + bias[(col + h) * edges.keys.len() + i * edges.slots + s]
                })
                .collect();
            let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = scores.iter().map(|s| (s - max).exp()).sum();
            for (&(_, key), s) in valid.iter().zip(&scores) {
                let p = (s - max).exp() / sum;
                for d in 0..dh {
                    out[i * width + h * dh + d] += p * v[key * width + h * dh + d];
                }
            }
        }
    }
    out
}

/// Checks both attention passes on `edges` (queries are the last rows of `total` key rows).
fn check_attention(edges: &Edges, total: usize, seed: u64) {
    let mut rng = Rng::new(seed);
    let (width, heads, slots) = (8, 2, edges.slots);
    let queries = edges.queries();
    let (stride, col) = (5, 2);
    let q = random(&mut rng, queries * width);
    let k = random(&mut rng, total * width);
    let v = random(&mut rng, total * width);
    let bias = random(&mut rng, queries * slots * stride);
    let r = random(&mut rng, queries * width);
    let shape = AttentionShape {
        width,
        heads,
        bias_stride: stride,
        bias_col: col,
    };
    let mut out = vec![0.0; queries * width];
    let mut probs = vec![0.0; queries * slots * heads];
    attention_forward(&mut out, &mut probs, &q, &k, &v, edges, &bias, shape);
    let (qd, kd, vd, bd) = (f64s(&q), f64s(&k), f64s(&v), f64s(&bias));
    let reference = |q: &[f64], k: &[f64], v: &[f64], b: &[f64]| {
        attention_ref(q, k, v, b, edges, width, heads, col)
    };
    let run = |q: &[f64], k: &[f64], v: &[f64], b: &[f64]| dot(&reference(q, k, v, b), &r);
    assert_close("forward", &out, &reference(&qd, &kd, &vd, &bd));
    let mut dq = vec![0.0; q.len()];
    let mut dbias = vec![0.0; bias.len()];
    let (mut dk, mut dv) = (vec![0.0; k.len()], vec![0.0; v.len()]);
    let tape = AttentionTape {
        dout: &r,
        probs: &probs,
        q: &q,
        k: &k,
        v: &v,
        edges,
        shape,
    };
    attention_backward(&mut dq, &mut dbias, &mut dk, &mut dv, &tape);
    assert_close("dq", &dq, &numeric_grad(&|x| run(x, &kd, &vd, &bd), &qd));
    assert_close("dk", &dk, &numeric_grad(&|x| run(&qd, x, &vd, &bd), &kd));
    assert_close("dv", &dv, &numeric_grad(&|x| run(&qd, &kd, x, &bd), &vd));
    // The bias gradient per edge and head lands in the bias columns this call reads (the
    // numeric gradient of the others is zero, and they are left at zero).
    // The forward's bias is column-major, its gradient row-major.
    let numeric_bias = numeric_grad(&|x| run(&qd, &kd, &vd, x), &bd);
    let edge_count = queries * slots;
    let row_major: Vec<f64> = (0..edge_count * stride)
        .map(|i| numeric_bias[(i % stride) * edge_count + i / stride])
        .collect();
    assert_close("dbias", &dbias, &row_major);
}

#[test]
fn attention_backward_matches_finite_differences() {
    // Edge lists: 3 queries (rows 4..7 of 7) over arbitrary keys, some slots unused.
    let keys: Vec<u32> = vec![0, 1, 4, NO_KEY, 2, 5, NO_KEY, NO_KEY, 3, 6, 0, 5];
    let edges = Edges::new(4, keys, 7, 4);
    assert!(!edges.frames);
    check_attention(&edges, 7, 4);
}

#[test]
fn dense_frame_attention_backward_matches_finite_differences() {
    // Two frames of 3 rows (rows 2..8 of 8), each attending to its own rows; node 1 of the
    // second frame is missing (only it attends to itself).
    let f = |base: u32, missing: Option<u32>| -> Vec<u32> {
        (0..3)
            .flat_map(|q| {
                (0..3).map(move |s| {
                    if Some(s) == missing && s != q {
                        NO_KEY
                    } else {
                        base + s
                    }
                })
            })
            .collect()
    };
    let keys = [f(2, None), f(5, Some(1))].concat();
    let edges = Edges::new(3, keys, 8, 2);
    assert!(edges.frames);
    check_attention(&edges, 8, 5);
}

#[test]
fn attention_over_queries_sharing_keys_matches_finite_differences() {
    // 7 queries (rows 5..12 of 12) of 4 slots in two runs of shared keys, as action gripper nodes
    // over their frame's and the current frame's nodes: some slots unused by some queries, slot
    // 3 by the whole first run (so one head may see no key at all).
    let run = |shared: [u32; 4], queries: usize, unused: usize| -> Vec<u32> {
        (0..queries)
            .flat_map(|q| {
                shared.into_iter().enumerate().map(move |(s, k)| {
                    if (q + s) % unused == 0 && s != q % 4 {
                        NO_KEY
                    } else {
                        k
                    }
                })
            })
            .collect()
    };
    let keys = [run([0, 1, 5, NO_KEY], 3, 2), run([2, 3, 4, 11], 4, 3)].concat();
    let edges = Edges::new(4, keys, 12, 5);
    assert!(!edges.frames);
    check_attention(&edges, 12, 6);
}

#[test]
fn positional_encoding_backward_matches_finite_differences() {
    let x = [0.031f32, -0.12, 0.27];
    let mut rng = Rng::new(5);
    let freqs = 6;
    let r = random(&mut rng, encoding_width(freqs));
    let reference = |x: &[f64]| -> Vec<f64> {
        let mut out = x.to_vec();
        for xd in x {
            for f in 0..freqs {
                let a = std::f64::consts::PI * 2f64.powi(f as i32) * xd;
                out.push(a.sin());
                out.push(a.cos());
            }
        }
        out
    };
    let mut out = vec![0.0; encoding_width(freqs)];
    positional_encoding(&mut out, x, freqs);
    assert_close("forward", &out, &reference(&f64s(&x)));
    let dx = positional_encoding_backward(&r, x, freqs);
    assert_close(
        "dx",
        &dx,
        &numeric_grad(&|v| dot(&reference(v), &r), &f64s(&x)),
    );
}

#[test]
fn encodings_in_lanes_equal_the_one_at_a_time_encoding() {
    let mut rng = Rng::new(9);
    for freqs in [0, 1, 6, 10] {
        let w = encoding_width(freqs);
        // 37 vectors: two full lanes and a partial one; rows spaced apart with gaps between.
        let xs: Vec<(usize, [f32; 3])> = (0..37)
            .map(|i| {
                (
                    i * (w + 2) + 1,
                    [rng.normal(), rng.normal(), 3.0 * rng.normal()],
                )
            })
            .collect();
        let mut batched = vec![-7.0f32; 37 * (w + 2) + 1];
        let mut single = batched.clone();
        positional_encodings(&mut batched, &xs, freqs);
        for &(at, x) in &xs {
            positional_encoding(&mut single[at..at + w], x, freqs);
        }
        assert_eq!(batched, single, "{freqs} frequencies");
    }
}

#[test]
fn max_pool_backward_matches_finite_differences() {
    let mut rng = Rng::new(6);
    let width = 5;
    let offsets = [0u32, 3, 3, 7];
    let x = random(&mut rng, 7 * width);
    let r = random(&mut rng, 3 * width);
    let reference = |x: &[f64]| -> Vec<f64> {
        (0..3)
            .flat_map(|g| {
                (0..width).map(move |c| {
                    let (s, e) = (offsets[g] as usize, offsets[g + 1] as usize);
                    if s == e {
                        0.0
                    } else {
                        (s..e)
                            .map(|r| x[r * width + c])
                            .fold(f64::NEG_INFINITY, f64::max)
                    }
                })
            })
            .collect()
    };
    let mut out = vec![0.0; 3 * width];
    let mut arg = vec![0u32; 3 * width];
    max_pool_forward(&mut out, &mut arg, &x, &offsets, width);
    assert_close("forward", &out, &reference(&f64s(&x)));
    let mut dx = vec![0.0; x.len()];
    max_pool_backward(&mut dx, &r, &arg, width);
    assert_close(
        "dx",
        &dx,
        &numeric_grad(&|v| dot(&reference(v), &r), &f64s(&x)),
    );
}

#[test]
fn mse_gradient_matches_finite_differences() {
    let mut rng = Rng::new(7);
    let (y, t) = (random(&mut rng, 12), random(&mut rng, 12));
    let weights = [1.0f32, 0.0, 2.0];
    let mut dy = vec![0.0; 12];
    let loss = mse(&mut dy, &y, &t, &weights, 4);
    let reference = |y: &[f64]| -> f64 {
        let mut sum = 0.0;
        for (r, w) in weights.iter().enumerate() {
            for c in r * 4..(r + 1) * 4 {
                sum += *w as f64 * (y[c] - t[c] as f64).powi(2);
            }
        }
        sum / (3.0 * 4.0)
    };
    assert!((loss as f64 - reference(&f64s(&y))).abs() < 1e-5);
    assert_close("dy", &dy, &numeric_grad(&reference, &f64s(&y)));
}
