//! The trainer of the diffusion policy: samples from MatchingEngine task sets (`data`, read from
//! files or `generated` on the fly, streamed through a window of `sets`), the diffusion objective
//! and optimiser loop on the policy engine (`trainer`), and the run folder with its log and loss
//! curve (`run`).

pub mod action_eval;
pub mod data;
pub mod descriptor;
pub mod descriptor_eval;
pub mod generated;
pub mod pretrain;
pub mod run;
pub mod sets;
pub mod trainer;
