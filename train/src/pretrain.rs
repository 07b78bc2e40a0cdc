//! Occupancy pre-training of the local geometry encoder (METHOD.md, "local geometry"): from a
//! group of 32 surface points around a centre (relative coordinates, as the policy's node groups
//! are), the encoder's feature and a small decoder predict whether query points within 3 cm lie on
//! the object's surface (within 5 mm of a part's mesh). The decoder is thrown away; the encoder's
//! weights go into the policy network, which then trains with them frozen.

use matching_geometry::pose::Vec3;
use matching_policy::{
    engine::{
        ops::{self, encoding_width, positional_encoding},
        optim::{AdamW, AdamWConfig, clip_global_norm},
        params::{Init, ParamSet, Rng},
    },
    network::{EncoderWorkspace, Network},
};
use matching_sim::{categories::Category, object::ObjectInstance, split::Split};
use parry3d::query::PointQuery;

/// Pre-training settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PretrainConfig {
    /// Optimiser steps.
    pub steps: u64,
    /// Groups per step.
    pub groups: usize,
    /// Points per group.
    pub group_points: usize,
    /// Query points per group.
    pub queries: usize,
    /// Queries lie within this distance of the centre, metres.
    pub radius_m: f32,
    /// A query within this distance of a mesh is on the surface, metres.
    pub surface_m: f32,
    /// Learning rate.
    pub lr: f32,
    /// Decoder hidden width.
    pub decoder_hidden: usize,
    /// Object instances drawn up front (training split).
    pub instances: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            steps: 2000,
            groups: 64,
            group_points: 32,
            queries: 16,
            radius_m: 0.03,
            surface_m: 0.005,
            lr: 1e-3,
            decoder_hidden: 64,
            instances: 60,
            seed: 0,
        }
    }
}

/// Objects of the training split with their anchors (object frame, joint at 0).
struct Shapes {
    objects: Vec<(std::sync::Arc<ObjectInstance>, Vec<Vec3>)>,
}

impl Shapes {
    fn new(count: usize, rng: &mut Rng) -> Result<Self, matching_sim::SimError> {
        let categories: Vec<Category> = Category::ALL
            .iter()
            .copied()
            .filter(|c| Split::Train.allows_category(*c))
            .collect();
        let mut objects = Vec::with_capacity(count);
        while objects.len() < count {
            let category = categories[rng.below(categories.len())];
            let id = rng.next_u64() as u32 % 100_000;
            if !Split::Train.allows_object(category, id) {
                continue;
            }
            let object = ObjectInstance::build(category, id)?;
            let anchors = object.anchors_in_object(0.0);
            objects.push((object, anchors));
        }
        Ok(Self { objects })
    }

    /// Whether `p` (object frame) lies within `eps` of a part's surface.
    fn on_surface(object: &ObjectInstance, p: Vec3, eps: f32) -> bool {
        (0..object.parts.len()).any(|i| {
            let pose = object.object_from_part(i, 0.0);
            object.parts[i].mesh.distance_to_point(&pose, p, false) < eps
        })
    }
}

/// One step's data: encoded group points, group offsets, decoder inputs (query encodings) and
/// labels.
struct OccupancyBatch {
    point_features: Vec<f32>,
    offsets: Vec<u32>,
    query_features: Vec<f32>,
    labels: Vec<f32>,
}

fn draw(
    shapes: &Shapes,
    config: &PretrainConfig,
    frequencies: usize,
    rng: &mut Rng,
) -> OccupancyBatch {
    let pw = encoding_width(frequencies);
    let mut b = OccupancyBatch {
        point_features: Vec::new(),
        offsets: vec![0],
        query_features: Vec::new(),
        labels: Vec::new(),
    };
    for _ in 0..config.groups {
        let (object, anchors) = &shapes.objects[rng.below(shapes.objects.len())];
        let centre = anchors[rng.below(anchors.len())];
        let mut near: Vec<(f32, Vec3)> = anchors
            .iter()
            .map(|a| ((*a - centre).length_squared(), *a - centre))
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, rel) in near.iter().take(config.group_points) {
            let at = b.point_features.len();
            b.point_features.resize(at + pw, 0.0);
            positional_encoding(&mut b.point_features[at..], rel.to_array(), frequencies);
        }
        b.offsets.push((b.point_features.len() / pw) as u32);
        for q in 0..config.queries {
            // Half near a group point (mostly on the surface), half anywhere in the ball.
            let rel = if q % 2 == 0 {
                let (_, p) = near[rng.below(config.group_points.min(near.len()))];
                p + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * (config.surface_m * 0.7)
            } else {
                loop {
                    let v =
                        Vec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 2.0 - Vec3::ONE;
                    if v.length() <= 1.0 {
                        break v * config.radius_m;
                    }
                }
            };
            let at = b.query_features.len();
            b.query_features.resize(at + pw, 0.0);
            positional_encoding(&mut b.query_features[at..], rel.to_array(), frequencies);
            let label = Shapes::on_surface(object, centre + rel, config.surface_m);
            b.labels.push(if label { 1.0 } else { 0.0 });
        }
    }
    b
}

/// The decoder: [feature, encoded query] → hidden → GELU → logit.
struct Decoder {
    params: ParamSet,
    w1: std::ops::Range<usize>,
    b1: std::ops::Range<usize>,
    w2: std::ops::Range<usize>,
    b2: std::ops::Range<usize>,
    input: usize,
    hidden: usize,
}

impl Decoder {
    fn new(feature: usize, query: usize, hidden: usize, rng: &mut Rng) -> Self {
        let mut params = ParamSet::default();
        let input = feature + query;
        let w1 = params.add(
            "w1",
            &[input, hidden],
            Init::Uniform {
                fan_in: input,
                gain: 1.0,
            },
            rng,
        );
        let b1 = params.add("b1", &[hidden], Init::Zeros, rng);
        let w2 = params.add(
            "w2",
            &[hidden, 1],
            Init::Uniform {
                fan_in: hidden,
                gain: 1.0,
            },
            rng,
        );
        let b2 = params.add("b2", &[1], Init::Zeros, rng);
        Self {
            params,
            w1,
            b1,
            w2,
            b2,
            input,
            hidden,
        }
    }
}

/// The binary cross-entropy of `logits` against `labels` (mean) and its gradient.
fn bce(d: &mut [f32], logits: &[f32], labels: &[f32]) -> f32 {
    let n = logits.len() as f32;
    let mut loss = 0.0f64;
    for ((g, z), y) in d.iter_mut().zip(logits).zip(labels) {
        let p = 1.0 / (1.0 + (-z).exp());
        loss += (z.max(0.0) - z * y + (1.0 + (-z.abs()).exp()).ln()) as f64;
        *g = (p - y) / n;
    }
    (loss / n as f64) as f32
}

/// Pre-trains `network`'s encoder in place; returns the loss of every step.
pub fn pretrain_encoder(
    network: &mut Network,
    config: &PretrainConfig,
    mut progress: impl FnMut(u64, f32),
) -> Result<Vec<f32>, matching_sim::SimError> {
    let mut rng = Rng::new(config.seed ^ 0x0CC0_FA11);
    let shapes = Shapes::new(config.instances, &mut rng)?;
    let frequencies = network.config.encoder.frequencies;
    let width = network.config.encoder.width;
    let qw = encoding_width(frequencies);
    let mut decoder = Decoder::new(width, qw, config.decoder_hidden, &mut rng);
    let range = network.encoder_params();
    let mut encoder_opt = AdamW::new(
        AdamWConfig::default(),
        network.params.decay_mask()[range.clone()].to_vec(),
    );
    let mut decoder_opt = AdamW::new(AdamWConfig::default(), decoder.params.decay_mask());
    let mut ws = EncoderWorkspace::default();
    let mut grads = vec![0.0; network.params.len()];
    let mut losses = Vec::with_capacity(config.steps as usize);
    for step in 0..config.steps {
        let batch = draw(&shapes, config, frequencies, &mut rng);
        let rows = batch.labels.len();
        let features = network
            .encode_groups(&mut ws, &batch.point_features, &batch.offsets)
            .to_vec();
        // Decoder input: each query's group feature beside its encoding.
        let (input, hidden) = (decoder.input, decoder.hidden);
        let mut x = vec![0.0; rows * input];
        for r in 0..rows {
            let g = r / config.queries;
            x[r * input..r * input + width].copy_from_slice(&features[g * width..(g + 1) * width]);
            x[r * input + width..(r + 1) * input]
                .copy_from_slice(&batch.query_features[r * qw..(r + 1) * qw]);
        }
        let p = &decoder.params.values;
        let mut h = vec![0.0; rows * hidden];
        ops::linear_forward(
            &mut h,
            &x,
            &p[decoder.w1.clone()],
            &p[decoder.b1.clone()],
            input,
            None,
        );
        let mut a = vec![0.0; rows * hidden];
        ops::gelu_forward(&mut a, &h);
        let mut z = vec![0.0; rows];
        ops::linear_forward(
            &mut z,
            &a,
            &p[decoder.w2.clone()],
            &p[decoder.b2.clone()],
            hidden,
            None,
        );
        let mut dz = vec![0.0; rows];
        let loss = bce(&mut dz, &z, &batch.labels);
        // Backward through the decoder into the features, then the encoder.
        let mut dgrads = vec![0.0; decoder.params.len()];
        let mut da = vec![0.0; rows * hidden];
        {
            let (dw1b1, dw2b2) = dgrads.split_at_mut(decoder.w2.start);
            let (dw2, db2) = dw2b2.split_at_mut(decoder.w2.len());
            ops::linear_backward(
                &dz,
                &a,
                &p[decoder.w2.clone()],
                hidden,
                dw2,
                db2,
                Some((&mut da, false)),
            );
            ops::gelu_backward(&mut da, &h);
            let (dw1, db1) = dw1b1.split_at_mut(decoder.w1.len());
            let mut dx = vec![0.0; rows * input];
            ops::linear_backward(
                &da,
                &x,
                &p[decoder.w1.clone()],
                input,
                dw1,
                db1,
                Some((&mut dx, false)),
            );
            let mut dfeatures = vec![0.0; features.len()];
            for r in 0..rows {
                let g = r / config.queries;
                for c in 0..width {
                    dfeatures[g * width + c] += dx[r * input + c];
                }
            }
            grads.fill(0.0);
            network.encode_groups_backward(&mut ws, &batch.point_features, &dfeatures, &mut grads);
        }
        let encoder_grads = &mut grads[range.clone()];
        clip_global_norm(encoder_grads, 1.0);
        clip_global_norm(&mut dgrads, 1.0);
        encoder_opt.update(
            &mut network.params.values[range.clone()],
            encoder_grads,
            config.lr,
        );
        decoder_opt.update(&mut decoder.params.values, &dgrads, config.lr);
        losses.push(loss);
        progress(step + 1, loss);
    }
    Ok(losses)
}
