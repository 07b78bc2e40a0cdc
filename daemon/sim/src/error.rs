//! Errors of the simulator and the dataset engine.

use std::path::PathBuf;

/// What went wrong in MatchingEngine.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A geometric construction failed (intrinsics, interpolation).
    #[error(transparent)]
    Geometry(#[from] matching_geometry::GeometryError),
    /// A procedural mesh could not be built.
    #[error("mesh of part `{part}` of {category}: {reason}")]
    Mesh {
        /// Category of the object.
        category: String,
        /// Name of the part.
        part: String,
        /// Why the mesh was refused.
        reason: String,
    },
    /// No collision-free layout was found.
    #[error("no collision-free layout after {attempts} attempts ({what})")]
    NoFreeLayout {
        /// How many layouts were tried.
        attempts: usize,
        /// Which layout was asked for.
        what: String,
    },
    /// A task's roles do not fit the objects of the scene.
    #[error("task {family}: {reason}")]
    InvalidTask {
        /// The task family.
        family: String,
        /// What does not fit.
        reason: String,
    },
    /// A geometric query of parry is not supported for the shapes involved.
    #[error("unsupported geometric query: {0}")]
    Unsupported(String),
    /// An argument of a dataset command is out of range.
    #[error("invalid argument {name} = {value}: {reason}")]
    InvalidArgument {
        /// The argument's name, as the user typed it.
        name: &'static str,
        /// The value given.
        value: String,
        /// What a valid value looks like.
        reason: String,
    },
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An MCAP file could not be written or parsed.
    #[error("{path}: MCAP: {source}")]
    Mcap {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: mcap::McapError,
    },
    /// A recorded file does not follow the documented schemas.
    #[error("{path}: {reason}")]
    Format {
        /// The file involved.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A PNG could not be encoded.
    #[error("{path}: PNG: {source}")]
    Png {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: png::EncodingError,
    },
}

impl SimError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
