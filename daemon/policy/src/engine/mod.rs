//! The engine: the few ops the policy network needs, each with its backward, on faer matmuls and
//! vectorised elementwise code; the optimiser; parameter storage.

pub mod math;
pub mod ops;
pub mod optim;
pub mod params;
pub mod simd;

#[cfg(test)]
mod gradcheck;
