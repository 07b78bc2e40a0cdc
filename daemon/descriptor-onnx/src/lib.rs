//! A [`DenseDescriptor`] from a user-supplied ONNX feature network (a DINOv2 or RADIO export),
//! run on the CPU by tract (pure Rust). The network takes `[1, 3, H, W]` normalised RGB and gives
//! `[1, C, h, w]` patch features; each view's crop around the mask is resized to `H × W`, and
//! every mask pixel's feature is the bilinear interpolation of the patch grid at its place,
//! L2-normalised. See the README for an export recipe.

use std::path::Path;

use matching_correspond::{
    CorrespondError,
    descriptor::{DenseDescriptor, MaskDescriptors, normalise},
    rgbd::RgbdView,
};
use tract_onnx::prelude::*;

/// How images are fed to the network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnnxDescriptorConfig {
    /// Network input width and height, pixels (DINOv2 ViT-S/14: multiples of 14, e.g. 224).
    pub input_size: (usize, usize),
    /// Per-channel mean subtracted from RGB in [0, 1] (ImageNet's by default).
    pub mean: [f32; 3],
    /// Per-channel standard deviation RGB is divided by.
    pub std: [f32; 3],
    /// The crop around a mask's bounding box grows by this share of its size on each side.
    pub crop_margin: f32,
}

impl Default for OnnxDescriptorConfig {
    fn default() -> Self {
        Self {
            input_size: (224, 224),
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            crop_margin: 0.15,
        }
    }
}

/// An ONNX feature network as a dense descriptor.
pub struct OnnxDescriptor {
    name: String,
    config: OnnxDescriptorConfig,
    model: std::sync::Arc<TypedRunnableModel>,
    dim: usize,
    grid: (usize, usize),
}

impl std::fmt::Debug for OnnxDescriptor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxDescriptor")
            .field("name", &self.name)
            .field("dim", &self.dim)
            .field("grid", &self.grid)
            .finish()
    }
}

impl OnnxDescriptor {
    /// Loads and optimises the network at `path` for `config.input_size`; checks that its
    /// output is `[1, C, h, w]`. Errors name the file and what is wrong with it.
    pub fn load(path: &Path, config: OnnxDescriptorConfig) -> Result<Self, CorrespondError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| CorrespondError::Model {
            path: name.clone(),
            reason: if path.is_file() {
                format!("cannot read it: {e}")
            } else {
                "no such file".into()
            },
        })?;
        Self::from_bytes(&name, &bytes, config)
    }

    /// [`OnnxDescriptor::load`] on the bytes of an ONNX file; `name` names it in errors.
    pub fn from_bytes(
        name: &str,
        bytes: &[u8],
        config: OnnxDescriptorConfig,
    ) -> Result<Self, CorrespondError> {
        // tract panics on some malformed files (a missing map key, a division by zero; found by
        // the `onnx` fuzz target): a panic is this file's error, not the matcher's end.
        std::panic::catch_unwind(|| Self::build(name, bytes, config)).unwrap_or_else(|panic| {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(CorrespondError::Model {
                path: name.to_owned(),
                reason: format!("not a readable ONNX model: tract failed on it ({what})"),
            })
        })
    }

    fn build(
        name: &str,
        bytes: &[u8],
        config: OnnxDescriptorConfig,
    ) -> Result<Self, CorrespondError> {
        let name = name.to_owned();
        let model_error = |reason: String| CorrespondError::Model {
            path: name.clone(),
            reason,
        };
        let (w, h) = config.input_size;
        let input_shape = [1, 3, h, w];
        let model = tract_onnx::onnx()
            .model_for_read(&mut std::io::Cursor::new(bytes))
            .map_err(|e| model_error(format!("not a readable ONNX model: {e}")))?
            .with_input_fact(0, f32::fact(input_shape).into())
            .and_then(|m| m.into_optimized())
            .map_err(|e| CorrespondError::ModelShape {
                path: name.clone(),
                tensor: "input 0".into(),
                expected: format!("{input_shape:?} f32 (configured input size)"),
                found: format!("a network that does not take it: {e}"),
            })?;
        let output = model
            .output_fact(0)
            .map_err(|e| model_error(format!("no output: {e}")))?;
        let shape: Vec<Option<usize>> = output
            .shape
            .iter()
            .map(|d| d.to_i64().ok().and_then(|v| usize::try_from(v).ok()))
            .collect();
        let dims = match shape.as_slice() {
            [Some(1), Some(c), Some(gh), Some(gw)] if *c > 0 && *gh > 0 && *gw > 0 => {
                (*c, (*gw, *gh))
            }
            _ => {
                return Err(CorrespondError::ModelShape {
                    path: name,
                    tensor: "output 0".into(),
                    expected: "[1, C, h, w] patch features".into(),
                    found: format!("{:?}", output.shape),
                });
            }
        };
        let model = model
            .into_runnable()
            .map_err(|e| model_error(format!("cannot plan the network: {e}")))?;
        Ok(Self {
            name,
            config,
            model,
            dim: dims.0,
            grid: dims.1,
        })
    }

    /// The patch grid `(w, h)` of one input.
    pub fn grid(&self) -> (usize, usize) {
        self.grid
    }
}

/// The square crop `(x0, y0, side)` around `pixels`, grown by `margin` of its size.
fn crop(view: &RgbdView, pixels: &[u32], margin: f32) -> (f32, f32, f32) {
    let w = view.width() as u32;
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for p in pixels {
        let (x, y) = (p % w, p / w);
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x + 1);
        y1 = y1.max(y + 1);
    }
    let side = ((x1 - x0).max(y1 - y0) as f32 * (1.0 + 2.0 * margin)).max(4.0);
    let (cx, cy) = (0.5 * (x0 + x1) as f32, 0.5 * (y0 + y1) as f32);
    (cx - 0.5 * side, cy - 0.5 * side, side)
}

impl DenseDescriptor for OnnxDescriptor {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn describe(&self, view: &RgbdView, mask: &[u32]) -> Result<MaskDescriptors, CorrespondError> {
        let pixels = view.pixels_with_depth(mask);
        if pixels.is_empty() {
            return Err(CorrespondError::BadView {
                reason: format!("a mask of {} pixels, none with depth", mask.len()),
            });
        }
        let (x0, y0, side) = crop(view, &pixels, self.config.crop_margin);
        let (iw, ih) = self.config.input_size;
        let (vw, vh) = (view.width(), view.height());
        let c = &self.config;
        let input = tract_ndarray::Array4::from_shape_fn((1, 3, ih, iw), |(_, ch, y, x)| {
            let u = x0 + (x as f32 + 0.5) / iw as f32 * side;
            let v = y0 + (y as f32 + 0.5) / ih as f32 * side;
            let (px, py) = (
                (u.max(0.0) as usize).min(vw - 1),
                (v.max(0.0) as usize).min(vh - 1),
            );
            let value = f32::from(view.rgb[py * vw + px][ch]) / 255.0;
            (value - c.mean[ch]) / c.std[ch]
        });
        let outputs = self
            .model
            .run(tvec!(Tensor::from(input).into()))
            .map_err(|e| CorrespondError::Model {
                path: self.name.clone(),
                reason: format!("inference failed: {e}"),
            })?;
        let features =
            outputs[0]
                .to_plain_array_view::<f32>()
                .map_err(|e| CorrespondError::Model {
                    path: self.name.clone(),
                    reason: format!("output is not f32: {e}"),
                })?;
        let (gw, gh) = self.grid;
        let at = |ch: usize, gx: usize, gy: usize| features[[0, ch, gy, gx]];
        let mut data = Vec::with_capacity(pixels.len() * self.dim);
        for &p in &pixels {
            let (u, v) = view.intrinsics.pixel_centre(p as usize);
            // Patch-grid coordinates, patch centres at integer + 0.5.
            let gx = ((u - x0) / side * gw as f32 - 0.5).clamp(0.0, (gw - 1) as f32);
            let gy = ((v - y0) / side * gh as f32 - 0.5).clamp(0.0, (gh - 1) as f32);
            let (ax, ay) = (gx as usize, gy as usize);
            let (bx, by) = ((ax + 1).min(gw - 1), (ay + 1).min(gh - 1));
            let (fx, fy) = (gx - ax as f32, gy - ay as f32);
            let start = data.len();
            for ch in 0..self.dim {
                data.push(
                    (at(ch, ax, ay) * (1.0 - fx) + at(ch, bx, ay) * fx) * (1.0 - fy)
                        + (at(ch, ax, by) * (1.0 - fx) + at(ch, bx, by) * fx) * fy,
                );
            }
            normalise(&mut data[start..]);
        }
        Ok(MaskDescriptors {
            dim: self.dim,
            pixels,
            data,
        })
    }
}

/// Small ONNX networks this crate writes itself, for tests, examples and fuzzing seeds (no model
/// can be downloaded here).
pub mod generated {
    use prost::Message;
    use tract_onnx::pb::{
        AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
        TypeProto, ValueInfoProto, attribute_proto::AttributeType, type_proto,
    };

    /// The patch size of [`patch_embedding`], pixels.
    pub const PATCH: i64 = 4;
    /// The feature channels of [`patch_embedding`].
    pub const CHANNELS: i64 = 8;

    fn value(name: &str) -> ValueInfoProto {
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto {
                value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                    elem_type: 1,
                    shape: None,
                })),
                ..TypeProto::default()
            }),
            ..ValueInfoProto::default()
        }
    }

    fn ints(name: &str, values: &[i64]) -> AttributeProto {
        AttributeProto {
            name: name.into(),
            r#type: AttributeType::Ints as i32,
            ints: values.to_vec(),
            ..AttributeProto::default()
        }
    }

    fn tensor(name: &str, dims: &[i64], values: Vec<f32>) -> TensorProto {
        TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: 1,
            float_data: values,
            ..TensorProto::default()
        }
    }

    /// The bytes of a patch-embedding network (as a ViT's first layer): Conv 3 → [`CHANNELS`],
    /// kernel and stride [`PATCH`], fixed weights; with `flatten`, its output is flattened to
    /// rank 2 (not a patch grid, which [`crate::OnnxDescriptor`] refuses).
    pub fn patch_embedding(flatten: bool) -> Vec<u8> {
        let weights = (0..CHANNELS * 3 * PATCH * PATCH)
            .map(|i| ((i * 37 % 17) as f32 - 8.0) / 8.0)
            .collect();
        let mut node = vec![NodeProto {
            input: vec!["image".into(), "w".into(), "b".into()],
            output: vec!["patches".into()],
            op_type: "Conv".into(),
            attribute: vec![
                ints("kernel_shape", &[PATCH, PATCH]),
                ints("strides", &[PATCH, PATCH]),
            ],
            ..NodeProto::default()
        }];
        let mut output = "patches";
        if flatten {
            node.push(NodeProto {
                input: vec!["patches".into()],
                output: vec!["flat".into()],
                op_type: "Flatten".into(),
                ..NodeProto::default()
            });
            output = "flat";
        }
        ModelProto {
            ir_version: 7,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: 13,
            }],
            graph: Some(GraphProto {
                name: "patch-embedding".into(),
                node,
                initializer: vec![
                    tensor("w", &[CHANNELS, 3, PATCH, PATCH], weights),
                    tensor("b", &[CHANNELS], vec![0.1; CHANNELS as usize]),
                ],
                input: vec![value("image")],
                output: vec![value(output)],
                ..GraphProto::default()
            }),
            ..ModelProto::default()
        }
        .encode_to_vec()
    }
}
