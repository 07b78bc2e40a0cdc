//! Checkpoints: the network's tensors in safetensors, with the network config, the format name
//! and version, and free-form training information in its metadata.

use std::{collections::HashMap, path::Path};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::network::{NetConfig, Network};

/// The `format` metadata value.
pub const FORMAT: &str = "matchingd-policy";
/// The `format-version` this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// Why a checkpoint cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing the file.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Not a safetensors file (or truncated).
    #[error(
        "checkpoint {path} is not a readable safetensors file (truncated or corrupt?): {reason}"
    )]
    Format {
        /// The file.
        path: String,
        /// What the parser said.
        reason: String,
    },
    /// Safetensors, but not ours or not this version.
    #[error("checkpoint {path}: {reason}")]
    Metadata {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The tensors do not match the network the config describes.
    #[error("checkpoint {path} does not match its network config: {reason}")]
    Mismatch {
        /// The file.
        path: String,
        /// What differs.
        reason: String,
    },
}

/// A loaded checkpoint: the network and the training information stored beside it.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The network with its weights.
    pub network: Network,
    /// Free-form metadata (training step, data, loss), without the reserved keys.
    pub info: HashMap<String, String>,
}

const KEY_FORMAT: &str = "format";
const KEY_VERSION: &str = "format-version";
const KEY_NETWORK: &str = "network";

/// Writes `network` with `info` to `path` (through a temporary file and a rename, so a crash never
/// leaves half a checkpoint behind).
pub fn save(
    path: &Path,
    network: &Network,
    info: &HashMap<String, String>,
) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut metadata = info.clone();
    metadata.insert(KEY_FORMAT.into(), FORMAT.into());
    metadata.insert(KEY_VERSION.into(), FORMAT_VERSION.to_string());
    metadata.insert(
        KEY_NETWORK.into(),
        serde_json::to_string(&network.config).map_err(|e| io(std::io::Error::other(e)))?,
    );
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = network
        .params
        .entries
        .iter()
        .map(|e| {
            let data = network.params.values[e.range.clone()]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            (e.name.clone(), data, e.shape.clone())
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(name, data, shape)| {
            TensorView::new(Dtype::F32, shape.clone(), data)
                .map(|v| (name.clone(), v))
                .map_err(|e| io(std::io::Error::other(e)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let buffer =
        safetensors::serialize(views, Some(metadata)).map_err(|e| io(std::io::Error::other(e)))?;
    let tmp = path.with_extension("safetensors.partial");
    std::fs::write(&tmp, buffer).map_err(io)?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a checkpoint, checking its format, version, config and every tensor's name and shape.
pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let p = path.display().to_string();
    let buffer = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: p.clone(),
        source,
    })?;
    from_bytes(&buffer, &p)
}

/// The default checkpoint shipped in the repository (`models/default/policy.safetensors`), built
/// into every binary: its file's bytes.
pub const EMBEDDED: &[u8] = include_bytes!("../../../models/default/policy.safetensors");

/// The default checkpoint built into this binary (`models/default/policy.safetensors`).
pub fn embedded() -> Result<Checkpoint, CheckpointError> {
    from_bytes(EMBEDDED, "models/default/policy.safetensors (embedded)")
}

/// [`load`] from bytes; `name` names the source in errors.
pub fn from_bytes(buffer: &[u8], name: &str) -> Result<Checkpoint, CheckpointError> {
    let meta_err = |reason: String| CheckpointError::Metadata {
        path: name.to_owned(),
        reason,
    };
    let mismatch = |reason: String| CheckpointError::Mismatch {
        path: name.to_owned(),
        reason,
    };
    let (_, header) = SafeTensors::read_metadata(buffer).map_err(|e| CheckpointError::Format {
        path: name.to_owned(),
        reason: e.to_string(),
    })?;
    let tensors = SafeTensors::deserialize(buffer).map_err(|e| CheckpointError::Format {
        path: name.to_owned(),
        reason: e.to_string(),
    })?;
    let mut info = header.metadata().clone().unwrap_or_default();
    match info.remove(KEY_FORMAT).as_deref() {
        Some(FORMAT) => {}
        Some(other) => return Err(meta_err(format!("format is {other:?}, not {FORMAT:?}"))),
        None => {
            return Err(meta_err(format!(
                "no {KEY_FORMAT:?} metadata: not a matchingd policy checkpoint"
            )));
        }
    }
    let version = info.remove(KEY_VERSION).unwrap_or_default();
    if version != FORMAT_VERSION.to_string() {
        return Err(meta_err(format!(
            "format version {version:?}; this build reads version {FORMAT_VERSION}"
        )));
    }
    let config_json = info
        .remove(KEY_NETWORK)
        .ok_or_else(|| meta_err(format!("no {KEY_NETWORK:?} metadata (the network config)")))?;
    let config: NetConfig = serde_json::from_str(&config_json)
        .map_err(|e| meta_err(format!("network config {config_json:?}: {e}")))?;
    config.validate().map_err(|e| meta_err(e.to_string()))?;
    // Sizes are checked against the file before the network is built: a header that asks for
    // more parameters than the file holds is refused, not allocated (and aborted on).
    let floats = buffer.len() / 4;
    let c = &config;
    let product = |factors: &[usize]| factors.iter().try_fold(1usize, |n, f| n.checked_mul(*f));
    for (what, needs) in [
        ("width² × blocks", product(&[c.width, c.width, c.blocks])),
        (
            "width × mlp-hidden × blocks",
            product(&[c.width, c.mlp_hidden, c.blocks]),
        ),
        (
            "encoder.width × width",
            product(&[c.encoder.width, c.width]),
        ),
        (
            "encoder.hidden × encoder.width",
            product(&[c.encoder.hidden, c.encoder.width]),
        ),
    ] {
        if needs.is_none_or(|n| n > floats) {
            return Err(mismatch(format!(
                "its config needs at least {what} parameters, more than the file's {floats} values"
            )));
        }
    }
    let mut network = Network::new(config, 0).map_err(|e| meta_err(e.to_string()))?;
    let expected = network.params.entries.len();
    if tensors.len() != expected {
        let names: std::collections::HashSet<&str> = network
            .params
            .entries
            .iter()
            .map(|e| e.name.as_str())
            .collect();
        let extra: Vec<String> = tensors
            .names()
            .into_iter()
            .filter(|n| !names.contains(n))
            .map(str::to_owned)
            .collect();
        return Err(mismatch(format!(
            "{} tensors, the config needs {expected}{}",
            tensors.len(),
            if extra.is_empty() {
                String::new()
            } else {
                format!(" (unexpected: {})", extra.join(", "))
            }
        )));
    }
    for e in network.params.entries.clone() {
        let t = tensors
            .tensor(&e.name)
            .map_err(|_| mismatch(format!("tensor {} is missing", e.name)))?;
        if t.dtype() != Dtype::F32 {
            return Err(mismatch(format!(
                "tensor {} is {:?}, not F32",
                e.name,
                t.dtype()
            )));
        }
        if t.shape() != e.shape.as_slice() {
            return Err(mismatch(format!(
                "tensor {} has shape {:?}, the config gives {:?}",
                e.name,
                t.shape(),
                e.shape
            )));
        }
        for (v, b) in network.params.values[e.range.clone()]
            .iter_mut()
            .zip(t.data().chunks_exact(4))
        {
            *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        if network.params.values[e.range.clone()]
            .iter()
            .any(|v| !v.is_finite())
        {
            return Err(mismatch(format!(
                "tensor {} holds non-finite values",
                e.name
            )));
        }
    }
    Ok(Checkpoint { network, info })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::EncoderConfig;

    fn small() -> NetConfig {
        NetConfig {
            width: 16,
            heads: 2,
            blocks: 1,
            mlp_hidden: 16,
            node_frequencies: 2,
            edge_frequencies: 2,
            encoder: EncoderConfig {
                frequencies: 2,
                hidden: 8,
                width: 8,
            },
        }
    }

    #[test]
    fn a_checkpoint_round_trips() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.safetensors");
        let net = Network::new(small(), 42).expect("net");
        let info = HashMap::from([("step".to_owned(), "1200".to_owned())]);
        save(&path, &net, &info).expect("save");
        let back = load(&path).expect("load");
        assert_eq!(back.network.config, net.config);
        assert_eq!(back.network.params, net.params);
        assert_eq!(back.info, info);
    }

    #[test]
    fn bad_checkpoints_are_refused_with_a_clear_error() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.safetensors");
        let net = Network::new(small(), 1).expect("net");
        save(&path, &net, &HashMap::new()).expect("save");
        let good = std::fs::read(&path).expect("read");

        let missing = load(&dir.path().join("nope.safetensors")).unwrap_err();
        assert!(
            missing.to_string().contains("nope.safetensors"),
            "{missing}"
        );

        let truncated = from_bytes(&good[..good.len() / 2], "t").unwrap_err();
        assert!(
            matches!(truncated, CheckpointError::Format { .. }),
            "{truncated}"
        );
        assert!(truncated.to_string().contains("truncated"), "{truncated}");

        let garbage = from_bytes(b"not a checkpoint at all", "g").unwrap_err();
        assert!(
            matches!(garbage, CheckpointError::Format { .. }),
            "{garbage}"
        );

        // A safetensors file that is not ours.
        let data = [0u8; 8];
        let foreign = safetensors::serialize(
            [(
                "w",
                TensorView::new(Dtype::F32, vec![2], &data).expect("view"),
            )],
            None,
        )
        .expect("serialize");
        let err = from_bytes(&foreign, "f").unwrap_err();
        assert!(
            err.to_string()
                .contains("not a matchingd policy checkpoint"),
            "{err}"
        );

        // Ours, but the config says another size than the tensors have.
        let mut bigger = small();
        bigger.width = 32;
        let other = Network::new(bigger, 1).expect("net");
        let mut views = Vec::new();
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = net
            .params
            .entries
            .iter()
            .map(|e| {
                (
                    e.name.clone(),
                    net.params.values[e.range.clone()]
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                    e.shape.clone(),
                )
            })
            .collect();
        for (n, d, s) in &bytes {
            views.push((
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), d).expect("view"),
            ));
        }
        let meta = HashMap::from([
            (KEY_FORMAT.to_owned(), FORMAT.to_owned()),
            (KEY_VERSION.to_owned(), FORMAT_VERSION.to_string()),
            (
                KEY_NETWORK.to_owned(),
                serde_json::to_string(&other.config).expect("json"),
            ),
        ]);
        let mismatched = safetensors::serialize(views.clone(), Some(meta.clone())).expect("ser");
        let err = from_bytes(&mismatched, "m").unwrap_err();
        assert!(matches!(err, CheckpointError::Mismatch { .. }), "{err}");
        assert!(err.to_string().contains("shape"), "{err}");

        // A config far larger than its file is refused before anything is allocated.
        let mut huge = meta.clone();
        let mut wide = small();
        wide.width = 1 << 40;
        wide.heads = 1;
        huge.insert(
            KEY_NETWORK.to_owned(),
            serde_json::to_string(&wide).expect("json"),
        );
        let err = from_bytes(
            &safetensors::serialize(views.clone(), Some(huge)).expect("ser"),
            "h",
        )
        .unwrap_err();
        assert!(
            matches!(err, CheckpointError::Mismatch { .. }) && err.to_string().contains("width²"),
            "{err}"
        );

        // A newer format version.
        let mut newer = meta;
        newer.insert(KEY_VERSION.to_owned(), "2".to_owned());
        newer.insert(
            KEY_NETWORK.to_owned(),
            serde_json::to_string(&net.config).expect("json"),
        );
        let err = from_bytes(
            &safetensors::serialize(views, Some(newer)).expect("ser"),
            "v",
        )
        .unwrap_err();
        assert!(err.to_string().contains("version \"2\""), "{err}");
    }

    #[test]
    fn the_embedded_default_checkpoint_loads_as_the_default_network() {
        let checkpoint = embedded().expect("the shipped checkpoint");
        assert_eq!(checkpoint.network.config, NetConfig::default());
    }
}
