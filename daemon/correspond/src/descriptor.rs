//! Dense descriptors behind [`DenseDescriptor`], L2-normalised per pixel inside a mask, and the
//! built-in one: a small MLP over local RGB-D features of each pixel, trained by `train-descriptor`
//! (crate `matching-train`) on the simulator's cross-instance anchors and shipped in
//! `models/descriptor/builtin.safetensors`.

use std::{collections::HashMap, path::Path};

use matching_geometry::pose::Vec3;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{CorrespondError, rgbd::RgbdView};

/// Descriptors of a mask's pixels: `data[k * dim..(k + 1) * dim]` belongs to `pixels[k]`
/// (ascending pixel indices), each of unit length.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskDescriptors {
    /// Descriptor length.
    pub dim: usize,
    /// The described pixels (those of the mask with depth), ascending.
    pub pixels: Vec<u32>,
    /// `pixels.len() × dim` values.
    pub data: Vec<f32>,
}

impl MaskDescriptors {
    /// The descriptor of the `k`-th described pixel.
    pub fn row(&self, k: usize) -> &[f32] {
        &self.data[k * self.dim..(k + 1) * self.dim]
    }

    /// The descriptor of pixel `pixel`, if described.
    pub fn at(&self, pixel: u32) -> Option<&[f32]> {
        self.pixels.binary_search(&pixel).ok().map(|k| self.row(k))
    }

    /// The mean descriptor, L2-normalised (the view's pooled descriptor).
    pub fn pooled(&self) -> Vec<f32> {
        let mut mean = vec![0.0; self.dim];
        for k in 0..self.pixels.len() {
            mean.iter_mut().zip(self.row(k)).for_each(|(m, v)| *m += v);
        }
        normalise(&mut mean);
        mean
    }
}

/// Scales `v` to unit length (leaves a zero vector alone).
pub fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 1e-12 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// A dense descriptor: one unit vector per mask pixel.
pub trait DenseDescriptor: Send + Sync {
    /// Its name, for logs and reports.
    fn name(&self) -> &str;
    /// Descriptor length.
    fn dim(&self) -> usize;
    /// The descriptors of `mask`'s pixels with depth in `view`.
    fn describe(&self, view: &RgbdView, mask: &[u32]) -> Result<MaskDescriptors, CorrespondError>;
}

/// Local features per pixel fed to the built-in network.
pub const FEATURE_DIM: usize = 16;

/// Radius of the window the mean normal is taken over, pixels.
const NORMAL_WINDOW_PX: i32 = 3;
/// Radius of the window the mask-boundary share is taken over, pixels.
const BOUNDARY_WINDOW_PX: i32 = 2;

/// The built-in network's input for each pixel of `mask` with depth (returned with them):
/// position relative to the mask's centroid scaled by its RMS radius (camera axes, 3), the normal
/// (camera axes, 3), the mean normal over a 7×7 window (3), the height above the object's lowest
/// point and the distance from its vertical axis, each as a share of its extent (world, 2), the
/// share of the 5×5 window outside the mask (1), the largest colour step to a 4-neighbour in the
/// mask (1), and the colour (3).
pub fn pixel_features(view: &RgbdView, mask: &[u32]) -> (Vec<u32>, Vec<[f32; FEATURE_DIM]>) {
    let (w, h) = (view.width() as i32, view.height() as i32);
    let pixels = view.pixels_with_depth(mask);
    if pixels.is_empty() {
        return (pixels, Vec::new());
    }
    let mut in_mask = vec![false; view.depth_m.len()];
    for &i in &pixels {
        in_mask[i as usize] = true;
    }
    let inside =
        |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h && in_mask[(y * w + x) as usize];
    let point = |x: i32, y: i32| view.point_in_camera((y * w + x) as usize);
    let points: Vec<Vec3> = pixels
        .iter()
        .filter_map(|&i| view.point_in_camera(i as usize))
        .collect();
    let n = points.len() as f32;
    let centroid = points.iter().copied().sum::<Vec3>() / n;
    let radius = (points
        .iter()
        .map(|p| (*p - centroid).length_squared())
        .sum::<f32>()
        / n)
        .sqrt()
        .max(1e-3);
    let world: Vec<Vec3> = points.iter().map(|p| view.world_from_camera * *p).collect();
    let (z_min, z_max) = world.iter().fold((f32::MAX, f32::MIN), |(lo, hi), p| {
        (lo.min(p.z), hi.max(p.z))
    });
    let axis = world.iter().copied().sum::<Vec3>() / n;
    let radial = |p: Vec3| ((p.x - axis.x).powi(2) + (p.y - axis.y).powi(2)).sqrt();
    let r_max = world.iter().map(|p| radial(*p)).fold(1e-3f32, f32::max);

    // Per pixel of the view; zero where the mask has no normal.
    let mut normals = vec![Vec3::ZERO; view.depth_m.len()];
    for &i in &pixels {
        let (x, y) = (i as i32 % w, i as i32 / w);
        let pick = |dx: i32, dy: i32| {
            if inside(x + dx, y + dy) {
                point(x + dx, y + dy)
            } else {
                point(x, y)
            }
        };
        let (Some(l), Some(r), Some(u), Some(d)) =
            (pick(-1, 0), pick(1, 0), pick(0, -1), pick(0, 1))
        else {
            continue;
        };
        let mut normal = (r - l).cross(d - u).normalize_or_zero();
        if point(x, y).is_some_and(|p| normal.dot(p) > 0.0) {
            normal = -normal;
        }
        normals[i as usize] = normal;
    }
    let features = pixels
        .iter()
        .zip(points.iter().zip(&world))
        .map(|(&i, (p, pw))| {
            let (x, y) = (i as i32 % w, i as i32 / w);
            let mut mean_normal = Vec3::ZERO;
            for dy in -NORMAL_WINDOW_PX..=NORMAL_WINDOW_PX {
                for dx in -NORMAL_WINDOW_PX..=NORMAL_WINDOW_PX {
                    if inside(x + dx, y + dy) {
                        mean_normal += normals[((y + dy) * w + x + dx) as usize];
                    }
                }
            }
            let mean_normal = mean_normal.normalize_or_zero();
            let window = (2 * BOUNDARY_WINDOW_PX + 1).pow(2) as f32;
            let mut outside = 0.0;
            for dy in -BOUNDARY_WINDOW_PX..=BOUNDARY_WINDOW_PX {
                for dx in -BOUNDARY_WINDOW_PX..=BOUNDARY_WINDOW_PX {
                    if !inside(x + dx, y + dy) {
                        outside += 1.0;
                    }
                }
            }
            let rgb = view.rgb[i as usize];
            let colour_step = [(-1, 0), (1, 0), (0, -1), (0, 1)]
                .iter()
                .filter(|(dx, dy)| inside(x + dx, y + dy))
                .map(|(dx, dy)| {
                    let o = view.rgb[((y + dy) * w + x + dx) as usize];
                    (0..3)
                        .map(|c| (f32::from(rgb[c]) - f32::from(o[c])).abs())
                        .sum::<f32>()
                        / (3.0 * 255.0)
                })
                .fold(0.0f32, f32::max);
            let rel = (*p - centroid) / radius;
            let normal = normals[i as usize];
            [
                rel.x,
                rel.y,
                rel.z,
                normal.x,
                normal.y,
                normal.z,
                mean_normal.x,
                mean_normal.y,
                mean_normal.z,
                (pw.z - z_min) / (z_max - z_min).max(1e-3),
                radial(*pw) / r_max,
                outside / window,
                colour_step,
                f32::from(rgb[0]) / 255.0,
                f32::from(rgb[1]) / 255.0,
                f32::from(rgb[2]) / 255.0,
            ]
        })
        .collect();
    (pixels, features)
}

/// One dense layer, `y = x · w + b` with `w` `[inputs, outputs]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// `inputs × outputs` weights.
    pub weight: Vec<f32>,
    /// `outputs` biases.
    pub bias: Vec<f32>,
}

/// A multilayer perceptron: dense layers with ReLU between them (none after the last).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Dense>,
}

/// `format` metadata of a built-in descriptor checkpoint.
pub const DESCRIPTOR_FORMAT: &str = "matchingd-descriptor";
/// The `features` metadata this build computes ([`pixel_features`]).
pub const FEATURES_VERSION: &str = "local-rgbd-v1";

impl Mlp {
    /// The outputs of `rows` inputs (`rows × inputs` values), `rows × outputs` values.
    pub fn forward(&self, input: &[f32]) -> Vec<f32> {
        let mut x = input.to_vec();
        for (l, layer) in self.layers.iter().enumerate() {
            let rows = x.len() / layer.inputs;
            let mut y = Vec::with_capacity(rows * layer.outputs);
            for row in x.chunks_exact(layer.inputs) {
                let mut out = layer.bias.clone();
                for (xi, wrow) in row.iter().zip(layer.weight.chunks_exact(layer.outputs)) {
                    out.iter_mut().zip(wrow).for_each(|(o, w)| *o += xi * w);
                }
                if l + 1 < self.layers.len() {
                    out.iter_mut().for_each(|o| *o = o.max(0.0));
                }
                y.extend_from_slice(&out);
            }
            x = y;
        }
        x
    }

    /// The network of a safetensors checkpoint: tensors `layer{k}.weight` `[inputs, outputs]` and
    /// `layer{k}.bias` `[outputs]`, the first taking [`FEATURE_DIM`] inputs; `name` is used in
    /// errors.
    pub fn from_safetensors(bytes: &[u8], name: &str) -> Result<Self, CorrespondError> {
        let model_error = |reason: String| CorrespondError::Model {
            path: name.to_string(),
            reason,
        };
        let (_, meta) =
            SafeTensors::read_metadata(bytes).map_err(|e| model_error(e.to_string()))?;
        let info = meta.metadata().clone().unwrap_or_default();
        if info.get("format").map(String::as_str) != Some(DESCRIPTOR_FORMAT) {
            return Err(model_error(format!(
                "not a built-in descriptor checkpoint (format {:?}, expected {DESCRIPTOR_FORMAT:?})",
                info.get("format")
            )));
        }
        if info.get("features").map(String::as_str) != Some(FEATURES_VERSION) {
            return Err(model_error(format!(
                "trained on features {:?}, this build computes {FEATURES_VERSION:?}",
                info.get("features")
            )));
        }
        let tensors = SafeTensors::deserialize(bytes).map_err(|e| model_error(e.to_string()))?;
        let read = |key: &str| -> Result<(Vec<usize>, Vec<f32>), CorrespondError> {
            let t = tensors
                .tensor(key)
                .map_err(|_| model_error(format!("tensor {key} is missing")))?;
            if t.dtype() != Dtype::F32 {
                return Err(model_error(format!(
                    "tensor {key} is {:?}, expected F32",
                    t.dtype()
                )));
            }
            let values = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Ok((t.shape().to_vec(), values))
        };
        let mut layers = Vec::new();
        let mut inputs = FEATURE_DIM;
        while tensors
            .tensor(&format!("layer{}.weight", layers.len()))
            .is_ok()
        {
            let k = layers.len();
            let (shape, weight) = read(&format!("layer{k}.weight"))?;
            let (bias_shape, bias) = read(&format!("layer{k}.bias"))?;
            if shape.len() != 2 || shape[0] != inputs || bias_shape != [shape[1]] {
                return Err(CorrespondError::ModelShape {
                    path: name.to_string(),
                    tensor: format!("layer{k}"),
                    expected: format!("weight [{inputs}, n] and bias [n]"),
                    found: format!("weight {shape:?} and bias {bias_shape:?}"),
                });
            }
            inputs = shape[1];
            layers.push(Dense {
                inputs: shape[0],
                outputs: shape[1],
                weight,
                bias,
            });
        }
        if layers.is_empty() {
            return Err(model_error("no tensor layer0.weight".into()));
        }
        Ok(Self { layers })
    }

    /// The checkpoint bytes of this network with `info` beside the reserved metadata.
    pub fn to_safetensors(
        &self,
        info: &HashMap<String, String>,
    ) -> Result<Vec<u8>, CorrespondError> {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .layers
            .iter()
            .enumerate()
            .flat_map(|(k, l)| {
                [
                    (
                        format!("layer{k}.weight"),
                        vec![l.inputs, l.outputs],
                        &l.weight,
                    ),
                    (format!("layer{k}.bias"), vec![l.outputs], &l.bias),
                ]
            })
            .map(|(key, shape, values)| {
                (
                    key,
                    shape,
                    values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                )
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(key, shape, data)| {
                TensorView::new(Dtype::F32, shape.clone(), data)
                    .map(|v| (key.clone(), v))
                    .map_err(|e| CorrespondError::Model {
                        path: key.clone(),
                        reason: e.to_string(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut metadata = info.clone();
        metadata.insert("format".into(), DESCRIPTOR_FORMAT.into());
        metadata.insert("features".into(), FEATURES_VERSION.into());
        safetensors::serialize(views, Some(metadata)).map_err(|e| CorrespondError::Model {
            path: "<memory>".into(),
            reason: e.to_string(),
        })
    }
}

/// The built-in descriptor: [`pixel_features`] through a small [`Mlp`], L2-normalised.
#[derive(Debug, Clone, PartialEq)]
pub struct BuiltinDescriptor {
    mlp: Mlp,
}

/// The checkpoint shipped in the repository (`models/descriptor/builtin.safetensors`).
const EMBEDDED: &[u8] = include_bytes!("../../../models/descriptor/builtin.safetensors");

impl BuiltinDescriptor {
    /// The descriptor of `mlp`.
    pub fn new(mlp: Mlp) -> Self {
        Self { mlp }
    }

    /// The checkpoint shipped with this build.
    pub fn embedded() -> Result<Self, CorrespondError> {
        Mlp::from_safetensors(EMBEDDED, "models/descriptor/builtin.safetensors (embedded)")
            .map(Self::new)
    }

    /// A checkpoint written by `train-descriptor`.
    pub fn load(path: &Path) -> Result<Self, CorrespondError> {
        let bytes = std::fs::read(path).map_err(|e| CorrespondError::Model {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Mlp::from_safetensors(&bytes, &path.display().to_string()).map(Self::new)
    }

    /// The network.
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }
}

impl DenseDescriptor for BuiltinDescriptor {
    fn name(&self) -> &str {
        "built-in"
    }

    fn dim(&self) -> usize {
        self.mlp.layers.last().map(|l| l.outputs).unwrap_or(0)
    }

    fn describe(&self, view: &RgbdView, mask: &[u32]) -> Result<MaskDescriptors, CorrespondError> {
        let (pixels, features) = pixel_features(view, mask);
        if pixels.is_empty() {
            return Err(CorrespondError::BadView {
                reason: format!("a mask of {} pixels, none with depth", mask.len()),
            });
        }
        let mut data = self.mlp.forward(features.as_flattened());
        let dim = self.dim();
        data.chunks_exact_mut(dim).for_each(normalise);
        Ok(MaskDescriptors { dim, pixels, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_geometry::{camera::PinholeIntrinsics, pose::Pose3};

    fn tiny_mlp() -> Mlp {
        Mlp {
            layers: vec![
                Dense {
                    inputs: FEATURE_DIM,
                    outputs: 4,
                    weight: (0..FEATURE_DIM * 4)
                        .map(|i| (i as f32 * 0.37).sin())
                        .collect(),
                    bias: vec![2.0; 4],
                },
                Dense {
                    inputs: 4,
                    outputs: 3,
                    weight: (0..12).map(|i| (i as f32 * 0.91).cos()).collect(),
                    bias: vec![0.0; 3],
                },
            ],
        }
    }

    fn plane_view() -> RgbdView {
        let k = PinholeIntrinsics::from_vertical_fov(16, 12, 1.0).unwrap();
        let rgb = (0..192).map(|i| [(i * 7 % 256) as u8, 40, 90]).collect();
        RgbdView::new(k, Pose3::IDENTITY, vec![1.0; 192], rgb, None).unwrap()
    }

    #[test]
    fn checkpoints_round_trip_and_wrong_ones_are_named() {
        let mlp = tiny_mlp();
        let bytes = mlp.to_safetensors(&HashMap::new()).unwrap();
        assert_eq!(Mlp::from_safetensors(&bytes, "t").unwrap(), mlp);
        let mut wrong = mlp.clone();
        wrong.layers[0].inputs = 5;
        wrong.layers[0].weight.truncate(20);
        let err = Mlp::from_safetensors(&wrong.to_safetensors(&HashMap::new()).unwrap(), "w.st")
            .unwrap_err();
        assert!(
            err.to_string().contains("w.st") && err.to_string().contains("[5, 4]"),
            "{err}"
        );
        let err = Mlp::from_safetensors(b"not a model", "junk.st").unwrap_err();
        assert!(err.to_string().contains("junk.st"), "{err}");
        let err = BuiltinDescriptor::load(Path::new("/nonexistent/d.safetensors")).unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent/d.safetensors"),
            "{err}"
        );
    }

    #[test]
    fn descriptors_are_unit_length_and_only_where_there_is_depth() {
        let mut view = plane_view();
        view.depth_m[20] = 0.0;
        let d = BuiltinDescriptor::new(tiny_mlp());
        let mask: Vec<u32> = (16..64).collect();
        let out = d.describe(&view, &mask).unwrap();
        assert_eq!(out.pixels.len(), 47);
        assert!(out.at(20).is_none());
        for k in 0..out.pixels.len() {
            let n: f32 = out.row(k).iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-4);
        }
        let err = d.describe(&view, &[20]).unwrap_err();
        assert!(err.to_string().contains("none with depth"), "{err}");
    }

    #[test]
    fn the_embedded_checkpoint_loads() {
        let d = BuiltinDescriptor::embedded().unwrap();
        assert!(d.dim() >= 8);
    }
}
