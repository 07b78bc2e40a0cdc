//! The ONNX descriptor on small networks the crate writes (`generated`): a strided convolution (a
//! patch embedding, as in a ViT's first layer) and one whose output is not a patch grid.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use matching_correspond::{CorrespondError, descriptor::DenseDescriptor, rgbd::RgbdView};
use matching_descriptor_onnx::generated::{CHANNELS, patch_embedding};
use matching_descriptor_onnx::{OnnxDescriptor, OnnxDescriptorConfig};
use matching_geometry::{camera::PinholeIntrinsics, pose::Pose3};

/// Writes [`patch_embedding`] to `path`.
fn write_model(path: &Path, flatten: bool) {
    std::fs::write(path, patch_embedding(flatten)).unwrap();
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

/// Files on which tract panics (found by `matchingd-fuzz onnx`) are refused with the file named.
#[test]
fn files_that_make_tract_panic_are_refused_by_name() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/crashes");
    for name in ["missing-key.onnx", "divide-by-zero.onnx"] {
        let err = OnnxDescriptor::load(&dir.join(name), config()).unwrap_err();
        assert!(
            matches!(err, CorrespondError::Model { .. }),
            "{name}: {err}"
        );
        assert!(err.to_string().contains(name), "{err}");
        assert!(err.to_string().contains("tract failed"), "{err}");
    }
}
