//! Training of the built-in dense descriptor (`matching_correspond::descriptor`): pairs of
//! instances of one category rendered from similar viewing directions, the simulator's semantic
//! anchors giving the corresponding pixels, and a symmetric InfoNCE loss over the anchors of each
//! pair (the other anchors of the pair are the negatives).

use std::sync::Arc;

use matching_correspond::{
    descriptor::{Dense, FEATURE_DIM, Mlp, normalise, pixel_features},
    rgbd::RgbdView,
};
use matching_geometry::pose::{Pose3, Quat, Vec3};
use matching_policy::engine::{
    ops::{linear_backward, linear_forward},
    optim::{AdamW, AdamWConfig, clip_global_norm},
    params::Rng,
};
use matching_sim::{
    categories::Category,
    ground_truth::{DEFAULT_R_VIS_M, ground_truth, unpack_pixel},
    object::ObjectInstance,
    render::{Camera, DepthNoise, OBJECT_ID_OFFSET, RenderedView, Renderer, default_cameras},
    rng::SimRng,
    split::Split,
    world::{ObjectState, World},
};
use rayon::prelude::*;

/// Descriptor training settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorTrainConfig {
    /// Optimiser steps.
    pub steps: u64,
    /// Instance pairs per step.
    pub pairs: usize,
    /// Anchors per pair.
    pub anchors: usize,
    /// Hidden widths of the MLP.
    pub hidden: Vec<usize>,
    /// Descriptor length.
    pub dim: usize,
    /// Peak learning rate.
    pub lr: f32,
    /// InfoNCE temperature.
    pub temperature: f32,
    /// Largest yaw difference between the two instances of a pair, radians (the residual the
    /// view alignment leaves).
    pub max_yaw_difference_rad: f32,
    /// Share of pairs that are the same instance.
    pub same_instance_share: f32,
    /// Weight of the view-alignment term (the pooled descriptor of a view must pick the
    /// aligned view of the other instance over the same instance turned by 90°, 180°, 270°).
    pub view_weight: f32,
    /// Image size of the cameras.
    pub image: (u32, u32),
    /// Seed of initialisation and sampling.
    pub seed: u64,
}

impl Default for DescriptorTrainConfig {
    fn default() -> Self {
        Self {
            steps: 1500,
            pairs: 4,
            anchors: 96,
            hidden: vec![96, 96],
            dim: 32,
            lr: 2e-3,
            temperature: 0.1,
            max_yaw_difference_rad: 60f32.to_radians(),
            same_instance_share: 0.25,
            view_weight: 0.5,
            image: (160, 120),
            seed: 0,
        }
    }
}

/// Negatives closer than this to the positive anchor (on the first instance) are left out:
/// they are the same point to within the render's resolution, metres.
const NEGATIVE_EXCLUSION_M: f32 = 0.015;

/// The simulator's view as an RGB-D view with its labels.
pub fn rgbd_of(camera: &Camera, view: &RenderedView) -> RgbdView {
    RgbdView {
        intrinsics: camera.intrinsics,
        world_from_camera: camera.world_from_camera,
        depth_m: view.depth_m.clone(),
        rgb: view.rgb.clone(),
        labels: Some(view.object_id.clone()),
    }
}

/// One instance placed alone on the table and rendered from one camera: its features at the
/// pixels of its visible anchors.
struct Rendered {
    /// Anchor index → (feature row, world position).
    anchors: Vec<(usize, [f32; FEATURE_DIM], Vec3)>,
    /// Up to [`POOLED_PIXELS`] of the mask's feature rows, spread over it (for the pooled
    /// descriptor).
    pooled: Vec<[f32; FEATURE_DIM]>,
}

/// Mask pixels the pooled descriptor of a training view is taken over.
const POOLED_PIXELS: usize = 384;
/// Extra yaws the second instance is rendered at for the view-alignment term: the pooled
/// descriptor of the first view must pick the aligned one among them.
const MISALIGNED_YAWS_DEG: [f32; 3] = [90.0, 180.0, 270.0];

fn render_instance(
    object: Arc<ObjectInstance>,
    yaw: f32,
    shift: Vec3,
    joint_share: f32,
    renderer: &Renderer,
    rng: &mut SimRng,
) -> anyhow::Result<Rendered> {
    let joint_q = object
        .joint
        .as_ref()
        .map(|j| j.lower + joint_share * (j.upper - j.lower))
        .unwrap_or(0.0);
    let state = ObjectState {
        world_from_object: Pose3::from_parts(
            Vec3::new(0.52, 0.0, 0.0) + shift,
            Quat::from_rotation_z(yaw),
        ),
        joint_q,
    };
    let world = World::new(vec![object], vec![state])?;
    let views = renderer.render(&world, &DepthNoise::default(), rng);
    let truth = ground_truth(&world, renderer.cameras(), &views, DEFAULT_R_VIS_M);
    let camera = &renderer.cameras()[0];
    let view = rgbd_of(camera, &views[0]);
    let mask: Vec<u32> = (0..view.depth_m.len() as u32)
        .filter(|&i| views[0].object_id[i as usize] == OBJECT_ID_OFFSET)
        .collect();
    let (pixels, features) = pixel_features(&view, &mask);
    let gt = &truth[0];
    let anchors = (0..gt.visible.len())
        .filter(|&a| gt.visible[a])
        .filter_map(|a| {
            let (_, pixel) = unpack_pixel(gt.observed_pixel[a]);
            let k = pixels.binary_search(&(pixel as u32)).ok()?;
            Some((a, features[k], gt.anchor_in_world[a]))
        })
        .collect();
    let stride = features.len().div_ceil(POOLED_PIXELS).max(1);
    let pooled = features.iter().step_by(stride).copied().collect();
    Ok(Rendered { anchors, pooled })
}

/// A training pair: features of corresponding anchors on two instances, and which negatives to
/// leave out.
struct Pair {
    first: Vec<[f32; FEATURE_DIM]>,
    second: Vec<[f32; FEATURE_DIM]>,
    /// Pooling rows of the first view, of the aligned second view, then of the second instance
    /// turned by each of [`MISALIGNED_YAWS_DEG`].
    views: Vec<Vec<[f32; FEATURE_DIM]>>,
    /// `excluded[i * n + j]`: anchor j is too close to anchor i to be its negative.
    excluded: Vec<bool>,
}

fn sample_pair(
    config: &DescriptorTrainConfig,
    renderers: &[Renderer],
    seed: u64,
) -> anyhow::Result<Option<Pair>> {
    let mut rng = SimRng::new(seed);
    let categories: Vec<Category> = Category::ALL
        .into_iter()
        .filter(|c| Split::Train.allows_category(*c))
        .collect();
    let category = categories[rng.below(categories.len())];
    let a = Split::Train.sample_instance(category, &mut rng);
    let b = if rng.unit() < config.same_instance_share {
        a
    } else {
        Split::Train.sample_instance(category, &mut rng)
    };
    let renderer = &renderers[rng.below(renderers.len())];
    let yaw = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
    let d_yaw = rng.range(
        -config.max_yaw_difference_rad,
        config.max_yaw_difference_rad,
    );
    let shift = |rng: &mut SimRng| Vec3::new(rng.range(-0.06, 0.06), rng.range(-0.06, 0.06), 0.0);
    let (s1, s2) = (shift(&mut rng), shift(&mut rng));
    let (q1, q2) = (rng.unit(), rng.unit());
    // A few procedural instances fail to build (their convex hull degenerates): draw again.
    let (Ok(object_a), Ok(object_b)) = (
        ObjectInstance::build(category, a),
        ObjectInstance::build(category, b),
    ) else {
        return Ok(None);
    };
    let first = render_instance(object_a, yaw, s1, q1, renderer, &mut rng)?;
    let second = render_instance(object_b.clone(), yaw + d_yaw, s2, q2, renderer, &mut rng)?;
    let mut views = vec![first.pooled.clone(), second.pooled.clone()];
    for turn in MISALIGNED_YAWS_DEG {
        let turned = yaw + d_yaw + turn.to_radians();
        views.push(render_instance(object_b.clone(), turned, s2, q2, renderer, &mut rng)?.pooled);
    }
    if views.iter().any(Vec::is_empty) {
        return Ok(None);
    }
    let mut common: Vec<(usize, usize)> = Vec::new();
    let mut j = 0;
    for (i, (anchor, _, _)) in first.anchors.iter().enumerate() {
        while j < second.anchors.len() && second.anchors[j].0 < *anchor {
            j += 1;
        }
        if j < second.anchors.len() && second.anchors[j].0 == *anchor {
            common.push((i, j));
        }
    }
    if common.len() < 8 {
        return Ok(None);
    }
    let stride = common.len().div_ceil(config.anchors).max(1);
    let offset = rng.below(stride);
    let chosen: Vec<(usize, usize)> = common
        .into_iter()
        .skip(offset)
        .step_by(stride)
        .take(config.anchors)
        .collect();
    let n = chosen.len();
    let mut excluded = vec![false; n * n];
    for (x, (i, _)) in chosen.iter().enumerate() {
        for (y, (k, _)) in chosen.iter().enumerate() {
            excluded[x * n + y] = x != y
                && (first.anchors[*i].2 - first.anchors[*k].2).length() < NEGATIVE_EXCLUSION_M;
        }
    }
    Ok(Some(Pair {
        first: chosen.iter().map(|(i, _)| first.anchors[*i].1).collect(),
        second: chosen.iter().map(|(_, j)| second.anchors[*j].1).collect(),
        views,
        excluded,
    }))
}

/// The MLP's parameters as one flat vector, with each layer's weight and bias ranges.
#[derive(Clone)]
struct FlatMlp {
    widths: Vec<usize>,
    params: Vec<f32>,
}

impl FlatMlp {
    fn new(widths: Vec<usize>, rng: &mut Rng) -> Self {
        let mut params = Vec::new();
        for w in widths.windows(2) {
            let scale = (2.0 / w[0] as f32).sqrt();
            params.extend((0..w[0] * w[1]).map(|_| rng.normal() * scale));
            params.extend(std::iter::repeat_n(0.0, w[1]));
        }
        Self { widths, params }
    }

    /// `(weight offset, bias offset)` of each layer.
    fn offsets(&self) -> Vec<(usize, usize)> {
        let mut at = 0;
        self.widths
            .windows(2)
            .map(|w| {
                let o = (at, at + w[0] * w[1]);
                at += w[0] * w[1] + w[1];
                o
            })
            .collect()
    }

    fn to_mlp(&self) -> Mlp {
        Mlp {
            layers: self
                .widths
                .windows(2)
                .zip(self.offsets())
                .map(|(w, (wo, bo))| Dense {
                    inputs: w[0],
                    outputs: w[1],
                    weight: self.params[wo..bo].to_vec(),
                    bias: self.params[bo..bo + w[1]].to_vec(),
                })
                .collect(),
        }
    }

    /// Forward over `x` (`rows × widths[0]`), keeping every layer's input for the backward.
    fn forward(&self, x: &[f32]) -> Vec<Vec<f32>> {
        let mut activations = vec![x.to_vec()];
        let layers = self.widths.len() - 1;
        for (l, (w, (wo, bo))) in self.widths.windows(2).zip(self.offsets()).enumerate() {
            let input = &activations[l];
            let rows = input.len() / w[0];
            let mut y = vec![0.0; rows * w[1]];
            linear_forward(
                &mut y,
                input,
                &self.params[wo..bo],
                &self.params[bo..bo + w[1]],
                w[0],
                None,
            );
            if l + 1 < layers {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            activations.push(y);
        }
        activations
    }

    /// Gradient of the parameters given the output gradient `dy`.
    fn backward(&self, activations: &[Vec<f32>], mut dy: Vec<f32>) -> Vec<f32> {
        let mut grads = vec![0.0; self.params.len()];
        let offsets = self.offsets();
        for l in (0..self.widths.len() - 1).rev() {
            let (wo, bo) = offsets[l];
            let (w_in, w_out) = (self.widths[l], self.widths[l + 1]);
            let x = &activations[l];
            let (dw, db) = grads[wo..bo + w_out].split_at_mut(bo - wo);
            let mut dx = vec![0.0; x.len()];
            linear_backward(
                &dy,
                x,
                &self.params[wo..bo],
                w_in,
                dw,
                db,
                Some((&mut dx, false)),
            );
            if l > 0 {
                // The input of layer l is the ReLU output of layer l - 1.
                dx.iter_mut().zip(x).for_each(|(d, a)| {
                    if *a <= 0.0 {
                        *d = 0.0;
                    }
                });
            }
            dy = dx;
        }
        grads
    }
}

/// Symmetric InfoNCE of unit descriptors `a`, `b` (`n × dim` each, row i of both the same
/// anchor): the loss, top-1 accuracy a→b and the gradients of the unit descriptors.
fn info_nce(
    a: &[f32],
    b: &[f32],
    n: usize,
    dim: usize,
    temperature: f32,
    excluded: &[bool],
) -> (f32, f32, Vec<f32>, Vec<f32>) {
    let mut logits = vec![0.0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            logits[i * n + j] = if excluded[i * n + j] {
                f32::NEG_INFINITY
            } else {
                a[i * dim..(i + 1) * dim]
                    .iter()
                    .zip(&b[j * dim..(j + 1) * dim])
                    .map(|(x, y)| x * y)
                    .sum::<f32>()
                    / temperature
            };
        }
    }
    let softmax = |values: Vec<f32>| {
        let max = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = values.iter().map(|v| (v - max).exp()).collect();
        let s: f32 = e.iter().sum();
        e.into_iter().map(|v| v / s).collect::<Vec<f32>>()
    };
    let mut dlogits = vec![0.0f32; n * n];
    let (mut loss, mut correct) = (0.0, 0.0);
    for i in 0..n {
        let row: Vec<f32> = (0..n).map(|j| logits[i * n + j]).collect();
        let best = (0..n)
            .max_by(|x, y| row[*x].total_cmp(&row[*y]))
            .unwrap_or(0);
        correct += f32::from(u8::from(best == i));
        let p = softmax(row);
        loss -= p[i].max(1e-12).ln();
        for j in 0..n {
            dlogits[i * n + j] += (p[j] - f32::from(u8::from(i == j))) / (2 * n) as f32;
        }
        let col: Vec<f32> = (0..n).map(|j| logits[j * n + i]).collect();
        let p = softmax(col);
        loss -= p[i].max(1e-12).ln();
        for j in 0..n {
            dlogits[j * n + i] += (p[j] - f32::from(u8::from(i == j))) / (2 * n) as f32;
        }
    }
    let mut da = vec![0.0; n * dim];
    let mut db = vec![0.0; n * dim];
    for i in 0..n {
        for j in 0..n {
            let g = dlogits[i * n + j] / temperature;
            if g == 0.0 {
                continue;
            }
            for k in 0..dim {
                da[i * dim + k] += g * b[j * dim + k];
                db[j * dim + k] += g * a[i * dim + k];
            }
        }
    }
    (loss / (2 * n) as f32, correct / n as f32, da, db)
}

/// Unit rows of `y` and the backward of that normalisation.
fn normalise_rows(y: &[f32], dim: usize) -> Vec<f32> {
    let mut z = y.to_vec();
    z.chunks_exact_mut(dim).for_each(normalise);
    z
}

fn normalise_backward(y: &[f32], z: &[f32], dz: &[f32], dim: usize) -> Vec<f32> {
    let mut dy = vec![0.0; y.len()];
    for ((dyr, (yr, zr)), dzr) in dy
        .chunks_exact_mut(dim)
        .zip(y.chunks_exact(dim).zip(z.chunks_exact(dim)))
        .zip(dz.chunks_exact(dim))
    {
        let norm = yr.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        let proj: f32 = zr.iter().zip(dzr).map(|(a, b)| a * b).sum();
        for k in 0..dim {
            dyr[k] = (dzr[k] - zr[k] * proj) / norm;
        }
    }
    dy
}

/// One view's forward pass for its pooled descriptor: the layer inputs, the raw outputs, their
/// unit rows and the mean of those.
type PooledPass = (Vec<Vec<f32>>, Vec<f32>, Vec<f32>, Vec<f32>);

/// The view-alignment term of one pair: pooled descriptors (mean of unit descriptors,
/// normalised) of `views[0]` against `views[1..]`, cross-entropy towards `views[1]` (the aligned
/// one); returns the loss and the parameter gradient.
fn view_alignment_loss(
    net: &FlatMlp,
    views: &[Vec<[f32; FEATURE_DIM]>],
    dim: usize,
    temperature: f32,
) -> (f32, Vec<f32>) {
    let passes: Vec<PooledPass> = views
        .iter()
        .map(|rows| {
            let activations = net.forward(rows.as_flattened());
            let y = activations[activations.len() - 1].clone();
            let z = normalise_rows(&y, dim);
            let mut mean = vec![0.0; dim];
            for row in z.chunks_exact(dim) {
                mean.iter_mut()
                    .zip(row)
                    .for_each(|(m, v)| *m += v / rows.len() as f32);
            }
            (activations, y, z, mean)
        })
        .collect();
    let pooled: Vec<Vec<f32>> = passes.iter().map(|p| normalise_rows(&p.3, dim)).collect();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let logits: Vec<f32> = pooled[1..]
        .iter()
        .map(|p| dot(&pooled[0], p) / temperature)
        .collect();
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = logits.iter().map(|l| (l - max).exp()).collect();
    let sum: f32 = e.iter().sum();
    let probs: Vec<f32> = e.iter().map(|v| v / sum).collect();
    let loss = -probs[0].max(1e-12).ln();
    // d loss / d pooled.
    let mut dpooled = vec![vec![0.0f32; dim]; views.len()];
    for (k, p) in probs.iter().enumerate() {
        let g = (p - f32::from(u8::from(k == 0))) / temperature;
        for d in 0..dim {
            dpooled[0][d] += g * pooled[k + 1][d];
            dpooled[k + 1][d] += g * pooled[0][d];
        }
    }
    let mut grads = vec![0.0; net.params.len()];
    for ((activations, y, z, mean), dp) in passes.iter().zip(dpooled) {
        let dmean = normalise_backward(mean, &normalise_rows(mean, dim), &dp, dim);
        let rows = z.len() / dim;
        let dz: Vec<f32> = (0..rows)
            .flat_map(|_| dmean.iter().map(move |v| v / rows as f32))
            .collect();
        let dy = normalise_backward(y, z, &dz, dim);
        for (a, b) in grads.iter_mut().zip(net.backward(activations, dy)) {
            *a += b;
        }
    }
    (loss, grads)
}

/// One step's figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DescriptorStep {
    /// Step index (from 1).
    pub step: u64,
    /// InfoNCE loss.
    pub loss: f32,
    /// Share of anchors whose nearest descriptor on the other instance is their own.
    pub top1: f32,
    /// The view-alignment term: cross-entropy of picking the aligned view by pooled
    /// descriptors.
    pub view_loss: f32,
}

/// Trains the built-in descriptor; `progress` sees every step. Returns the network and the
/// steps' figures.
pub fn train_descriptor(
    config: &DescriptorTrainConfig,
    mut progress: impl FnMut(&DescriptorStep),
) -> anyhow::Result<(Mlp, Vec<DescriptorStep>)> {
    anyhow::ensure!(
        config.pairs > 0 && config.anchors >= 8,
        "need pairs ≥ 1 and anchors ≥ 8"
    );
    let renderers = default_cameras(config.image.0, config.image.1)?
        .into_iter()
        .map(|c| Renderer::new(vec![c]))
        .collect::<Result<Vec<_>, _>>()?;
    let mut widths = vec![FEATURE_DIM];
    widths.extend(&config.hidden);
    widths.push(config.dim);
    let mut rng = Rng::new(config.seed);
    let mut net = FlatMlp::new(widths, &mut rng);
    let mut optimiser = AdamW::new(
        AdamWConfig {
            weight_decay: 1e-4,
            ..AdamWConfig::default()
        },
        vec![true; net.params.len()],
    );
    let dim = config.dim;
    let mut log = Vec::with_capacity(config.steps as usize);
    let mut draw = 0u64;
    for step in 1..=config.steps {
        let mut pairs: Vec<Pair> = Vec::with_capacity(config.pairs);
        while pairs.len() < config.pairs {
            let seeds: Vec<u64> = (0..config.pairs - pairs.len())
                .map(|_| {
                    draw += 1;
                    matching_sim::rng::derive_seed(config.seed, draw)
                })
                .collect();
            let drawn = seeds
                .par_iter()
                .map(|s| sample_pair(config, &renderers, *s))
                .collect::<anyhow::Result<Vec<_>>>()?;
            pairs.extend(drawn.into_iter().flatten());
        }
        let mut grads = vec![0.0; net.params.len()];
        let (mut loss, mut top1, mut view_loss) = (0.0, 0.0, 0.0);
        for pair in &pairs {
            let n = pair.first.len();
            let x: Vec<f32> = pair
                .first
                .iter()
                .chain(&pair.second)
                .flatten()
                .copied()
                .collect();
            let activations = net.forward(&x);
            let y = &activations[activations.len() - 1];
            let z = normalise_rows(y, dim);
            let (l, acc, da, db) = info_nce(
                &z[..n * dim],
                &z[n * dim..],
                n,
                dim,
                config.temperature,
                &pair.excluded,
            );
            loss += l / pairs.len() as f32;
            top1 += acc / pairs.len() as f32;
            let dz: Vec<f32> = da.into_iter().chain(db).collect();
            let dy = normalise_backward(y, &z, &dz, dim);
            let g = net.backward(&activations, dy);
            grads
                .iter_mut()
                .zip(g)
                .for_each(|(a, b)| *a += b / pairs.len() as f32);
            let (l, g) = view_alignment_loss(&net, &pair.views, dim, config.temperature);
            view_loss += l / pairs.len() as f32;
            grads
                .iter_mut()
                .zip(g)
                .for_each(|(a, b)| *a += config.view_weight * b / pairs.len() as f32);
        }
        clip_global_norm(&mut grads, 1.0);
        let progress_share = step as f32 / config.steps as f32;
        let lr = config.lr * 0.5 * (1.0 + (std::f32::consts::PI * progress_share).cos());
        optimiser.update(&mut net.params, &grads, lr.max(config.lr * 0.02));
        let figures = DescriptorStep {
            step,
            loss,
            top1,
            view_loss,
        };
        progress(&figures);
        log.push(figures);
    }
    Ok((net.to_mlp(), log))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flat_mlp_backward_matches_finite_differences() {
        let mut rng = Rng::new(3);
        let net = FlatMlp::new(vec![FEATURE_DIM, 5, 4], &mut rng);
        let x: Vec<f32> = (0..2 * FEATURE_DIM)
            .map(|i| (i as f32 * 0.3).sin())
            .collect();
        let loss = |net: &FlatMlp| -> f32 {
            let a = net.forward(&x);
            let z = normalise_rows(&a[2], 4);
            z.iter()
                .enumerate()
                .map(|(i, v)| v * (i as f32 * 0.7).cos())
                .sum()
        };
        let a = net.forward(&x);
        let z = normalise_rows(&a[2], 4);
        let dz: Vec<f32> = (0..z.len()).map(|i| (i as f32 * 0.7).cos()).collect();
        let grads = net.backward(&a, normalise_backward(&a[2], &z, &dz, 4));
        assert_gradient(&net, &grads, &[0, 7, 40, net.params.len() - 1], loss);
    }

    /// Asserts that `grads[k]` matches the central difference of `loss` in parameter `k`, for
    /// each `k` of `params`.
    fn assert_gradient(
        net: &FlatMlp,
        grads: &[f32],
        params: &[usize],
        loss: impl Fn(&FlatMlp) -> f32,
    ) {
        for &k in params {
            let shifted = |delta: f32| {
                let mut n = net.clone();
                n.params[k] += delta;
                loss(&n)
            };
            let numeric = (shifted(1e-3) - shifted(-1e-3)) / 2e-3;
            assert!(
                (numeric - grads[k]).abs() < 2e-2,
                "param {k}: {numeric} vs {}",
                grads[k]
            );
        }
    }

    #[test]
    fn the_view_alignment_gradient_matches_finite_differences() {
        let mut rng = Rng::new(5);
        let net = FlatMlp::new(vec![FEATURE_DIM, 6, 4], &mut rng);
        let views: Vec<Vec<[f32; FEATURE_DIM]>> = (0..4)
            .map(|v| {
                (0..3)
                    .map(|r| std::array::from_fn(|k| ((v * 31 + r * 7 + k) as f32 * 0.41).sin()))
                    .collect()
            })
            .collect();
        let (_, grads) = view_alignment_loss(&net, &views, 4, 0.2);
        assert_gradient(&net, &grads, &[0, 9, 60, net.params.len() - 2], |n| {
            view_alignment_loss(n, &views, 4, 0.2).0
        });
    }

    #[test]
    fn a_few_steps_lower_the_contrastive_loss() {
        let config = DescriptorTrainConfig {
            steps: 30,
            pairs: 2,
            anchors: 32,
            hidden: vec![32],
            dim: 16,
            image: (96, 72),
            ..DescriptorTrainConfig::default()
        };
        let (mlp, log) = train_descriptor(&config, |_| {}).unwrap();
        let first: f32 = log[..5].iter().map(|s| s.loss).sum::<f32>() / 5.0;
        let last: f32 = log[25..].iter().map(|s| s.loss).sum::<f32>() / 5.0;
        assert!(last < first, "loss {first} → {last}");
        assert_eq!(mlp.layers.len(), 2);
        assert_eq!(mlp.layers[1].outputs, 16);
    }
}
