//! The policy network's inputs, outputs and gradients in one safetensors file, for the PyTorch
//! side-by-side (`bench/pytorch`): every tensor of a [`Batch`]'s segments is named
//! `{batch}.{segment}.{field}` (segments `demo`, `current`, `action`; fields `features`,
//! `point_features`, `group_offsets`, `spatial_keys`, `spatial_features`, `identity_keys`,
//! `identity_features`), key lists as `I64` `[queries, slots]` with −1 for no key, and each
//! segment's first global row in the metadata (`{batch}.{segment}.row_offset`).

use std::{collections::HashMap, path::Path};

use anyhow::Context as _;
use matching_policy::{
    engine::ops::{Edges, NO_KEY},
    input::{Batch, Segment},
    network::NetConfig,
};
use safetensors::{Dtype, tensor::TensorView};

/// The segments' names in the file, in [`Segment::ALL`]'s order.
pub const SEGMENT_NAMES: [&str; 3] = ["demo", "current", "action"];

/// Tensors and metadata on their way to one safetensors file.
#[derive(Debug, Default)]
pub struct Tensors {
    entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
}

impl Tensors {
    /// Adds an `F32` tensor of `shape` (row-major `values`).
    pub fn f32(&mut self, name: &str, shape: &[usize], values: &[f32]) {
        assert_eq!(
            shape.iter().product::<usize>(),
            values.len(),
            "{name}: shape"
        );
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entries
            .push((name.into(), Dtype::F32, shape.to_vec(), bytes));
    }

    /// Adds an `I64` tensor of `shape`.
    pub fn i64(&mut self, name: &str, shape: &[usize], values: impl IntoIterator<Item = i64>) {
        let bytes: Vec<u8> = values.into_iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(
            shape.iter().product::<usize>() * 8,
            bytes.len(),
            "{name}: shape"
        );
        self.entries
            .push((name.into(), Dtype::I64, shape.to_vec(), bytes));
    }

    /// Adds a metadata entry.
    pub fn meta(&mut self, key: &str, value: impl ToString) {
        self.metadata.insert(key.into(), value.to_string());
    }

    /// Adds every segment of `batch` (built for a network of `config`) under `name`.
    pub fn batch(&mut self, name: &str, batch: &Batch, config: &NetConfig) {
        self.meta(&format!("{name}.total_rows"), batch.total_rows);
        self.meta(&format!("{name}.samples"), batch.samples());
        for (segment, seg_name) in Segment::ALL.into_iter().zip(SEGMENT_NAMES) {
            let seg = &batch.segments[segment as usize];
            let prefix = format!("{name}.{seg_name}");
            self.meta(&format!("{prefix}.row_offset"), seg.row_offset);
            let features = seg.features.len() / seg.rows.max(1);
            self.f32(
                &format!("{prefix}.features"),
                &[seg.rows, features],
                &seg.features,
            );
            let pw = config.point_feature_width();
            self.f32(
                &format!("{prefix}.point_features"),
                &[seg.point_features.len() / pw, pw],
                &seg.point_features,
            );
            self.i64(
                &format!("{prefix}.group_offsets"),
                &[seg.group_offsets.len()],
                seg.group_offsets.iter().map(|&o| i64::from(o)),
            );
            let ew = config.edge_feature_width();
            for (kind, edges, features) in [
                ("spatial", &seg.spatial, &seg.spatial_features),
                ("identity", &seg.identity, &seg.identity_features),
            ] {
                self.keys(&format!("{prefix}.{kind}_keys"), edges);
                self.f32(
                    &format!("{prefix}.{kind}_features"),
                    &[features.len() / ew, ew],
                    features,
                );
            }
        }
    }

    fn keys(&mut self, name: &str, edges: &Edges) {
        let slots = edges.slots.max(1);
        self.i64(
            name,
            &[edges.keys.len() / slots, edges.slots],
            edges
                .keys
                .iter()
                .map(|&k| if k == NO_KEY { -1 } else { i64::from(k) }),
        );
    }

    /// Writes the file.
    pub fn write(self, path: &Path) -> anyhow::Result<()> {
        let views = self
            .entries
            .iter()
            .map(|(name, dtype, shape, bytes)| {
                TensorView::new(*dtype, shape.clone(), bytes)
                    .map(|v| (name.clone(), v))
                    .with_context(|| format!("tensor {name}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let buffer = safetensors::serialize(views, Some(self.metadata))?;
        std::fs::write(path, buffer).with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_policy::{engine::params::Rng, network::Network};
    use safetensors::SafeTensors;

    /// Every key list read back points at a row before the segment's end, or is −1; every
    /// segment's tensors agree on its rows.
    #[test]
    fn a_batch_reads_back_with_consistent_shapes_and_keys_in_range() {
        let config = NetConfig::default();
        let net = Network::new(config, 1).unwrap();
        let mut rng = Rng::new(3);
        let graphs: Vec<_> = (0..4)
            .map(|i| crate::full_graph(&mut rng, 1 + i % 2))
            .collect();
        let batch = crate::training_batch(&net.config, &graphs, 2, &mut rng);
        let mut tensors = Tensors::default();
        tensors.batch("train", &batch, &config);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("batch.safetensors");
        tensors.write(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let (_, metadata) = SafeTensors::read_metadata(&bytes).unwrap();
        let metadata = metadata.metadata().clone().unwrap();
        for (segment, name) in Segment::ALL.into_iter().zip(SEGMENT_NAMES) {
            let seg = &batch.segments[segment as usize];
            let prefix = format!("train.{name}");
            assert_eq!(
                metadata[&format!("{prefix}.row_offset")],
                seg.row_offset.to_string()
            );
            let features = file.tensor(&format!("{prefix}.features")).unwrap();
            assert_eq!(features.shape()[0], seg.rows);
            let offsets = file.tensor(&format!("{prefix}.group_offsets")).unwrap();
            assert_eq!(offsets.shape(), [seg.rows + 1]);
            for kind in ["spatial", "identity"] {
                let keys = file.tensor(&format!("{prefix}.{kind}_keys")).unwrap();
                assert_eq!(
                    keys.shape()[0],
                    seg.rows,
                    "{prefix}.{kind}: a key row per query"
                );
                let end = (seg.row_offset + seg.rows) as i64;
                let keys: Vec<i64> = keys
                    .data()
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                assert!(keys.iter().all(|&k| k == -1 || (0..end).contains(&k)));
                assert!(keys.iter().any(|&k| k >= 0));
                let edge_features = file.tensor(&format!("{prefix}.{kind}_features")).unwrap();
                assert_eq!(edge_features.shape()[0], keys.len());
            }
        }
    }
}
