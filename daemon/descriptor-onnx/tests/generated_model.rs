//! The ONNX descriptor on small networks this test writes: a strided convolution (a patch
//! embedding, as in a ViT's first layer) and one whose output is not a patch grid.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use matching_correspond::{CorrespondError, descriptor::DenseDescriptor, rgbd::RgbdView};
use matching_descriptor_onnx::{OnnxDescriptor, OnnxDescriptorConfig};
use matching_geometry::{camera::PinholeIntrinsics, pose::Pose3};
use prost::Message;
use tract_onnx::pb::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TypeProto,
    ValueInfoProto, attribute_proto::AttributeType, type_proto,
};

const PATCH: i64 = 4;
const CHANNELS: i64 = 8;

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

/// A patch-embedding network: Conv 3→8, kernel and stride 4; with `flatten`, its output is
/// flattened to rank 2 (not a patch grid).
fn write_model(path: &Path, flatten: bool) {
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
    let model = ModelProto {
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
    };
    std::fs::write(path, model.encode_to_vec()).unwrap();
}

fn config() -> OnnxDescriptorConfig {
    OnnxDescriptorConfig {
        input_size: (32, 32),
        ..OnnxDescriptorConfig::default()
    }
}

/// A 40×30 view: left half red, right half blue, depth everywhere.
fn two_colour_view() -> RgbdView {
    let k = PinholeIntrinsics::from_vertical_fov(40, 30, 1.0).unwrap();
    let rgb = (0..k.pixel_count())
        .map(|i| {
            if i % 40 < 20 {
                [220, 30, 30]
            } else {
                [30, 30, 220]
            }
        })
        .collect();
    RgbdView::new(k, Pose3::IDENTITY, vec![1.0; k.pixel_count()], rgb, None).unwrap()
}

#[test]
fn a_patch_network_gives_unit_descriptors_that_follow_the_image() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("patches.onnx");
    write_model(&path, false);
    let descriptor = OnnxDescriptor::load(&path, config()).unwrap();
    assert_eq!(descriptor.dim(), CHANNELS as usize);
    assert_eq!(descriptor.grid(), (8, 8));
    let view = two_colour_view();
    let mask: Vec<u32> = (0..view.depth_m.len() as u32).collect();
    let out = descriptor.describe(&view, &mask).unwrap();
    assert_eq!(out.pixels.len(), mask.len());
    for k in 0..out.pixels.len() {
        let n: f32 = out.row(k).iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-4);
    }
    let dot = |a: u32, b: u32| -> f32 {
        let (a, b) = (out.at(a).unwrap(), out.at(b).unwrap());
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    };
    // Two red pixels far from the boundary agree; a red and a blue one do not.
    let (red_a, red_b, blue) = (15 * 40 + 3, 25 * 40 + 5, 15 * 40 + 36);
    assert!(dot(red_a, red_b) > 0.99, "{}", dot(red_a, red_b));
    assert!(
        dot(red_a, blue) < dot(red_a, red_b) - 0.05,
        "{}",
        dot(red_a, blue)
    );
}

#[test]
fn missing_files_foreign_bytes_and_wrong_output_shapes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("dinov2.onnx");
    let err = OnnxDescriptor::load(&missing, config()).unwrap_err();
    assert!(matches!(err, CorrespondError::Model { .. }));
    assert!(err.to_string().contains("dinov2.onnx"), "{err}");

    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"definitely not protobuf \xff\xff\xff").unwrap();
    let err = OnnxDescriptor::load(&junk, config()).unwrap_err();
    assert!(err.to_string().contains("junk.onnx"), "{err}");

    let flat = dir.path().join("flat.onnx");
    write_model(&flat, true);
    let err = OnnxDescriptor::load(&flat, config()).unwrap_err();
    assert!(matches!(err, CorrespondError::ModelShape { .. }), "{err}");
    assert!(err.to_string().contains("[1, C, h, w]"), "{err}");

    let patches = dir.path().join("patches.onnx");
    write_model(&patches, false);
    let descriptor = OnnxDescriptor::load(&patches, config()).unwrap();
    let view = two_colour_view();
    let mut no_depth = view.clone();
    no_depth.depth_m.iter_mut().for_each(|d| *d = 0.0);
    let err = descriptor.describe(&no_depth, &[1, 2, 3]).unwrap_err();
    assert!(err.to_string().contains("none with depth"), "{err}");
}
