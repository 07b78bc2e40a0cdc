//! The matchingd daemon: configuration, the supervisor, the roles (sim, matcher, policy, planner)
//! that wire the libraries to iceoryx2 services, the demo store and the `demo` command.

pub mod bench_cmd;
pub mod bench_correspond;
pub mod bench_stream;
pub mod codec;
pub mod config;
pub mod config_doc;
pub mod demo_cmd;
pub mod demo_store;
pub mod episode_store;
pub mod eval_cmd;
pub mod fault_cmd;
pub mod hand_eye_cmd;
pub mod heartbeat;
pub mod lockstep;
pub mod logging;
pub mod matcher_stage;
pub mod planner_stage;
pub mod policy_stage;
pub mod progress;
pub mod recorder;
pub mod replay;
pub mod roles;
pub mod scene;
pub mod scene_messages;
pub mod sim_stage;
pub mod soak_cmd;
pub mod status_cmd;
pub mod supervisor;
