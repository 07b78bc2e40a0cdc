//! Errors of the geometry crate.

/// What went wrong in a geometric construction.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// Camera intrinsics that cannot describe a camera.
    #[error("invalid camera intrinsics: {0}")]
    InvalidIntrinsics(String),
    /// A path needs at least one waypoint.
    #[error("a path needs at least one waypoint")]
    EmptyPath,
    /// The interpolation spacing must be positive and finite.
    #[error(
        "interpolation spacing must be positive and finite, got {translation_m} m / {rotation_rad} rad"
    )]
    InvalidSpacing {
        /// The requested translation spacing in metres.
        translation_m: f32,
        /// The requested rotation spacing in radians.
        rotation_rad: f32,
    },
    /// A keyframe selection was asked for zero frames or was given inconsistent inputs.
    #[error("keyframe selection: {0}")]
    InvalidKeyframeRequest(String),
}
