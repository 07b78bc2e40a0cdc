//! The Rust client of matchingd: push demonstrations, control episodes, stream robot state and
//! receive arm commands, over the daemon's iceoryx2 services.
//!
//! ```no_run
//! use matching_client::Client;
//! let client = Client::connect("default").unwrap();
//! for heartbeat in client.status().unwrap() {
//!     println!("role {} pid {} processed {}", heartbeat.role, heartbeat.pid, heartbeat.processed);
//! }
//! ```

#![deny(missing_docs)]

pub mod services;
pub mod wait;

use std::time::{Duration, Instant};

use iceoryx2::port::{client::Client as RequestClient, subscriber::Subscriber};
use matching_ipc_schema::{
    ActionChunk, ArmCommand, CameraInfo, CloudPoint, DEMO_LAST_FRAME, DemoAck, DemoFrameHeader,
    EpisodeAck, EpisodeControl, Heartbeat, MAX_CAMERAS, MessageHeader, RobotState,
    SceneFrameHeader, episode, services as names, status,
};
use services::{SLICE_ALLOCATION, Services, Svc, ipc, loan_error};

/// What went wrong talking to the daemon.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An iceoryx2 operation failed.
    #[error("{what}: {detail}")]
    Ipc {
        /// What was attempted.
        what: String,
        /// What kind of failure: whether the port can go on.
        failure: IpcFailure,
        /// iceoryx2's error.
        detail: String,
    },
    /// The daemon did not answer in time.
    #[error(
        "no answer from the daemon's {role} within {waited:?} (is `matchingd run` running for this instance?)"
    )]
    Timeout {
        /// The role that should have answered.
        role: &'static str,
        /// How long we waited.
        waited: Duration,
    },
    /// The daemon refused the request.
    #[error("the daemon refused {what}: {} (status {status})", status::describe(*status))]
    Refused {
        /// What was refused.
        what: String,
        /// A `matching_ipc_schema::status` code.
        status: u32,
    },
    /// The request itself is invalid.
    #[error("invalid request: {0}")]
    Invalid(String),
}

/// What kind of failure an iceoryx2 operation had: whether only this message is lost and the
/// port goes on ([`IpcFailure::is_transient`]), or the port or its service is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IpcFailure {
    /// Every sample the port may loan is in use (receivers hold them, or the port has loaned its
    /// maximum): this message cannot be written; the next one may.
    PoolExhausted,
    /// Not every receiver could take the message (its buffer is full and it keeps what it has):
    /// the others got it.
    Undelivered,
    /// The message is larger than the port can ever loan.
    TooLarge,
    /// The counterpart port or the connection is gone, or the shared memory is corrupted.
    Disconnected,
    /// Creating, opening or attaching a node, service or port failed, or iceoryx2 failed
    /// internally.
    Setup,
}

impl IpcFailure {
    /// Whether only the message at hand is lost: a role drops it, counts it and goes on.
    pub fn is_transient(self) -> bool {
        matches!(self, IpcFailure::PoolExhausted | IpcFailure::Undelivered)
    }
}

impl ClientError {
    /// Whether only the message at hand was lost (see [`IpcFailure::is_transient`]).
    pub fn is_transient(&self) -> bool {
        matches!(self, ClientError::Ipc { failure, .. } if failure.is_transient())
    }
}

/// Nanoseconds of the monotonic clock (CLOCK_MONOTONIC), the time base of every message.
pub fn monotonic_nanos() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// One frame of a demonstration: the scene and the gripper at one instant.
#[derive(Debug, Clone, Default)]
pub struct DemoFrame {
    /// Capture time, monotonic nanoseconds.
    pub stamp_nanos: u64,
    /// `world_from_gripper`, `[x, y, z, qx, qy, qz, qw]`.
    pub world_from_gripper: [f32; 7],
    /// Gripper closed.
    pub gripper_closed: bool,
    /// The cameras (`first_point` indexes `points`).
    pub cameras: Vec<CameraInfo>,
    /// All cameras' organized points, camera after camera, then any ground-truth anchor points.
    pub points: Vec<CloudPoint>,
    /// Ground-truth anchor points at the end of `points`.
    pub anchor_points: u32,
}

/// How long requests wait for the daemon by default.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A connection to one daemon instance.
pub struct Client {
    services: Services,
    demo: RequestClient<Svc, [CloudPoint], DemoFrameHeader, DemoAck, ()>,
    demo_notifier: iceoryx2::port::notifier::Notifier<Svc>,
    episode: RequestClient<Svc, EpisodeControl, (), EpisodeAck, ()>,
    episode_notifier: iceoryx2::port::notifier::Notifier<Svc>,
    robot_state: services::Sender<RobotState>,
    heartbeat: Subscriber<Svc, Heartbeat, ()>,
    sequence: u64,
    timeout: Duration,
}

impl Client {
    /// Connects to daemon instance `instance` (the `instance` key of its config).
    pub fn connect(instance: &str) -> Result<Self, ClientError> {
        let services = Services::new(instance, &format!("matching-client-{}", std::process::id()))?;
        let demo = services
            .reqres_slice::<CloudPoint, DemoFrameHeader, DemoAck>(names::DEMO)?
            .client_builder()
            .initial_max_slice_len(1)
            .allocation_strategy(SLICE_ALLOCATION)
            .create()
            .map_err(|e| ipc("demo client")(&e))?;
        let episode = services
            .reqres::<EpisodeControl, EpisodeAck>(names::EPISODE)?
            .client_builder()
            .create()
            .map_err(|e| ipc("episode client")(&e))?;
        let robot_state = services.sender(names::ROBOT_STATE, 4)?;
        let heartbeat = services.subscriber(names::HEARTBEAT, 64)?;
        Ok(Self {
            demo_notifier: services.notifier(names::DEMO)?,
            episode_notifier: services.notifier(names::EPISODE)?,
            services,
            demo,
            episode,
            robot_state,
            heartbeat,
            sequence: 0,
            timeout: DEFAULT_TIMEOUT,
        })
    }

    /// Sets how long requests wait for the daemon.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    fn next_header(&mut self, stamp: u64) -> MessageHeader {
        self.sequence += 1;
        MessageHeader::new(self.sequence, stamp)
    }

    /// Uploads demo `demo_id` frame by frame and returns once the matcher has acknowledged that the
    /// whole demo is persisted.
    pub fn push_demo(
        &mut self,
        demo_id: u64,
        frames: &[DemoFrame],
    ) -> Result<DemoAck, ClientError> {
        if frames.is_empty() {
            return Err(ClientError::Invalid(
                "a demo needs at least one frame".into(),
            ));
        }
        let mut last = DemoAck::default();
        for (index, frame) in frames.iter().enumerate() {
            if frame.cameras.len() > MAX_CAMERAS {
                return Err(ClientError::Invalid(format!(
                    "frame {index} has {} cameras (at most {MAX_CAMERAS})",
                    frame.cameras.len()
                )));
            }
            let mut request = self
                .demo
                .loan_slice_uninit(frame.points.len())
                .map_err(loan_error("loaning a demo frame"))?;
            let header = self.next_header(frame.stamp_nanos);
            let user = request.user_header_mut();
            user.header = header;
            user.demo_id = demo_id;
            user.frame_index = index as u32;
            user.flags = if index + 1 == frames.len() {
                DEMO_LAST_FRAME
            } else {
                0
            };
            user.scene = scene_header(header, frame);
            let request = request.write_from_fn(|i| frame.points[i]);
            let pending = request
                .send()
                .map_err(|e| ipc("sending a demo frame")(&e))?;
            self.demo_notifier
                .notify()
                .map_err(|e| ipc("notifying the matcher")(&e))?;
            let started = Instant::now();
            last = loop {
                if let Some(response) = pending
                    .receive()
                    .map_err(|e| ipc("receiving a demo ack")(&e))?
                {
                    break *response.payload();
                }
                if started.elapsed() > self.timeout {
                    return Err(ClientError::Timeout {
                        role: "matcher",
                        waited: self.timeout,
                    });
                }
                std::thread::sleep(Duration::from_micros(200));
            };
            if last.status != status::OK {
                return Err(ClientError::Refused {
                    what: format!("frame {index} of demo {demo_id}"),
                    status: last.status,
                });
            }
        }
        if last.persisted != 1 {
            return Err(ClientError::Refused {
                what: format!(
                    "demo {demo_id}: the last frame was acknowledged without persisting it"
                ),
                status: status::STORAGE_FAILED,
            });
        }
        Ok(last)
    }

    fn episode_request(&mut self, control: EpisodeControl) -> Result<EpisodeAck, ClientError> {
        let pending = self
            .episode
            .send_copy(control)
            .map_err(|e| ipc("sending an episode command")(&e))?;
        self.episode_notifier
            .notify()
            .map_err(|e| ipc("notifying the matcher")(&e))?;
        let started = Instant::now();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| ipc("receiving an episode ack")(&e))?
            {
                let ack = *response.payload();
                if ack.status != status::OK {
                    return Err(ClientError::Refused {
                        what: format!(
                            "episode command {} for episode {}",
                            control.command, control.episode_id
                        ),
                        status: ack.status,
                    });
                }
                return Ok(ack);
            }
            if started.elapsed() > self.timeout {
                return Err(ClientError::Timeout {
                    role: "matcher",
                    waited: self.timeout,
                });
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }

    /// Starts episode `episode_id` imitating `demo_ids` (1 or 2 persisted demos).
    pub fn start_episode(
        &mut self,
        episode_id: u64,
        demo_ids: &[u64],
    ) -> Result<EpisodeAck, ClientError> {
        if demo_ids.is_empty() || demo_ids.len() > matching_ipc_schema::MAX_DEMOS {
            return Err(ClientError::Invalid(format!(
                "an episode takes 1 or 2 demos, got {}",
                demo_ids.len()
            )));
        }
        let mut control = EpisodeControl {
            header: self.next_header(monotonic_nanos()),
            command: episode::START,
            demo_count: demo_ids.len() as u32,
            episode_id,
            ..EpisodeControl::default()
        };
        control.demo_ids[..demo_ids.len()].copy_from_slice(demo_ids);
        self.episode_request(control)
    }

    /// Stops episode `episode_id`: the planner holds the arm.
    pub fn stop_episode(&mut self, episode_id: u64) -> Result<EpisodeAck, ClientError> {
        let control = EpisodeControl {
            header: self.next_header(monotonic_nanos()),
            command: episode::STOP,
            episode_id,
            ..EpisodeControl::default()
        };
        self.episode_request(control)
    }

    /// Publishes the robot's state (for a robot driver; the simulator publishes its own).
    pub fn publish_robot_state(
        &mut self,
        world_from_gripper: [f32; 7],
        gripper_closed: bool,
        joints: &[f32],
    ) -> Result<(), ClientError> {
        if joints.len() > matching_ipc_schema::MAX_JOINTS {
            return Err(ClientError::Invalid(format!(
                "{} joints (at most {})",
                joints.len(),
                matching_ipc_schema::MAX_JOINTS
            )));
        }
        let mut state = RobotState {
            header: self.next_header(monotonic_nanos()),
            world_from_gripper,
            gripper_closed: u32::from(gripper_closed),
            joint_count: joints.len() as u32,
            ..RobotState::default()
        };
        state.joints[..joints.len()].copy_from_slice(joints);
        self.robot_state.send(state)
    }

    /// A subscriber to the planner's arm commands.
    pub fn arm_commands(&self) -> Result<Subscriber<Svc, ArmCommand, ()>, ClientError> {
        self.services.subscriber(names::ARM_COMMAND, 64)
    }

    /// A subscriber to the robot states (the simulator's, or a robot driver's), keeping the newest
    /// four.
    pub fn robot_states(&self) -> Result<Subscriber<Svc, RobotState, ()>, ClientError> {
        self.services.subscriber(names::ROBOT_STATE, 4)
    }

    /// A subscriber to the policy's action chunks.
    pub fn action_chunks(&self) -> Result<Subscriber<Svc, ActionChunk, ()>, ClientError> {
        self.services.subscriber(names::ACTION_CHUNK, 16)
    }

    /// The heartbeats received since the last call (every role sends one about every 100 ms).
    pub fn status(&self) -> Result<Vec<Heartbeat>, ClientError> {
        let mut beats = Vec::new();
        while let Some(sample) = self
            .heartbeat
            .receive()
            .map_err(|e| ipc("receiving heartbeats")(&e))?
        {
            beats.push(*sample.payload());
        }
        Ok(beats)
    }
}

/// The scene-frame header of a demo frame.
pub fn scene_header(header: MessageHeader, frame: &DemoFrame) -> SceneFrameHeader {
    SceneFrameHeader::new(
        header,
        &frame.cameras,
        frame.world_from_gripper,
        frame.gripper_closed,
        frame.anchor_points,
    )
}
