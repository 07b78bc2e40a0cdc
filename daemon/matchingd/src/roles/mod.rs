//! The daemon's roles, each a process: a thin adapter from iceoryx2 services to a library.

pub mod capture;
pub mod capture_files;
pub mod capture_recording;
pub mod matcher;
pub mod planner;
pub mod planner_lockstep;
pub mod planner_realtime;
pub mod policy;
pub mod sim;
pub mod sim_lockstep;
pub mod sim_realtime;

use core::fmt::Debug;

use anyhow::Context;
use iceoryx2::{
    port::{listener::Listener, subscriber::Subscriber},
    prelude::{CallbackProgression, WaitSet, WaitSetAttachmentId, WaitSetBuilder, ZeroCopySend},
    sample::Sample,
    waitset::{WaitSetGuard, WaitSetRunError, WaitSetRunResult},
};
use matching_client::{
    ClientError,
    services::{Sender, Services, SliceSender, Svc, ipc, loan_error, send_error},
    wait::{Wait, Waiter, pin_to_cpus},
};
use matching_ipc_schema::{
    CloudPoint, EpisodeControl, MessageHeader, RobotState, SceneFrameHeader, services as names,
};

use matching_geometry::pose::pose_from_array;
use matching_planner::controller::RobotObservation;

use crate::{
    codec::{
        episode::{self, EpisodeCommand},
        robot_state, scene_frame,
    },
    config::Role,
    heartbeat::Heart,
    scene::Snapshot,
};

/// Publishes scene frames (written point by point into loaned samples) and robot states: the
/// camera side of the sim and capture roles.
pub struct CameraPublisher {
    frames: SliceSender<CloudPoint, SceneFrameHeader>,
    states: Sender<RobotState>,
    sequence: u64,
}

impl CameraPublisher {
    /// Opens the scene-frame and robot-state services.
    pub fn new(services: &Services) -> Result<Self, ClientError> {
        Ok(Self {
            frames: services.slice_sender(names::SCENE_FRAME, 2, 4096)?,
            states: services.sender(names::ROBOT_STATE, 4)?,
            sequence: 0,
        })
    }

    /// Publishes `snapshot` as one scene frame captured at `stamp_nanos`; returns its header's
    /// sequence number.
    pub fn frame(
        &mut self,
        snapshot: &Snapshot,
        world_from_gripper: [f32; 7],
        gripper_closed: bool,
        stamp_nanos: u64,
    ) -> Result<u64, ClientError> {
        let total = snapshot.cloud_points() + snapshot.anchor_points();
        self.send_frame(
            &snapshot.cameras(),
            world_from_gripper,
            gripper_closed,
            (total, snapshot.anchor_points()),
            stamp_nanos,
            |i| snapshot.point(i),
        )
    }

    /// Publishes a recorded frame (its points as they are) as captured at `stamp_nanos`;
    /// returns its header's sequence number.
    pub fn recorded(
        &mut self,
        frame: &matching_client::DemoFrame,
        stamp_nanos: u64,
    ) -> Result<u64, ClientError> {
        self.send_frame(
            &frame.cameras,
            frame.world_from_gripper,
            frame.gripper_closed,
            (frame.points.len(), frame.anchor_points as usize),
            stamp_nanos,
            |i| frame.points[i],
        )
    }

    /// One scene frame: `cameras`, the gripper, (all points, of which anchors) written by
    /// `point`.
    fn send_frame(
        &mut self,
        cameras: &[matching_ipc_schema::CameraInfo],
        world_from_gripper: [f32; 7],
        gripper_closed: bool,
        (points, anchors): (usize, usize),
        stamp_nanos: u64,
        point: impl FnMut(usize) -> CloudPoint,
    ) -> Result<u64, ClientError> {
        self.sequence += 1;
        let header = scene_frame::encode_header(
            MessageHeader::new(self.sequence, stamp_nanos),
            cameras,
            &pose_from_array(&world_from_gripper),
            gripper_closed,
            anchors,
        );
        self.frames.send(points, header, point)?;
        Ok(self.sequence)
    }

    /// Publishes the robot's state (`joints`: measured joint positions, empty when unknown).
    pub fn state(
        &mut self,
        world_from_gripper: [f32; 7],
        gripper_closed: bool,
        joints: &[f32],
        stamp_nanos: u64,
    ) -> Result<(), ClientError> {
        self.sequence += 1;
        let state = robot_state::encode(
            &RobotObservation {
                world_from_gripper: pose_from_array(&world_from_gripper),
                gripper_closed,
                joints: joints.iter().map(|q| f64::from(*q)).collect(),
                stamp_nanos,
            },
            self.sequence,
        );
        self.states.send(state)
    }
}

/// A role's typed inbox: a service's receiving port `S` (a subscriber, or a request-response
/// server) and the listener of its paired event, so a role attaches one thing to its WaitSet
/// and drains (or serves) one thing when it fires.
pub struct Inbox<S> {
    port: S,
    listener: Listener<Svc>,
    receiving: String,
}

/// The inbox of a fixed-size message service.
pub type MessageInbox<T> = Inbox<Subscriber<Svc, T, ()>>;
/// The inbox of a slice service (payload `[T]`, header `H`).
pub type SliceInbox<T, H> = Inbox<Subscriber<Svc, [T], H>>;

impl<S> Inbox<S> {
    fn new(port: S, services: &Services, service: &str) -> Result<Self, ClientError> {
        Ok(Self {
            port,
            listener: services.event(service)?.1,
            receiving: format!("receiving on `{service}`"),
        })
    }

    /// Attaches the inbox's event to `waitset`.
    pub fn attach<'w>(
        &'w self,
        waitset: &'w WaitSet<Svc>,
    ) -> Result<WaitSetGuard<'w, 'w, Svc>, ClientError> {
        waitset
            .attach_notification(&self.listener)
            .map_err(|e| ipc("attaching an inbox")(&e))
    }

    fn clear_events(&self) -> Result<(), ClientError> {
        self.listener
            .try_wait(|_| {})
            .map(|_| ())
            .map_err(|e| ipc(&self.receiving)(&e))
    }
}

/// Drains an inbox: clears its event, then hands every message that has arrived to `each`,
/// oldest first (one body for both kinds of subscriber, whose `receive`s are distinct).
macro_rules! drain_inbox {
    ($inbox:expr, $each:expr) => {{
        $inbox.clear_events()?;
        while let Some(sample) = $inbox
            .port
            .receive()
            .map_err(|e| ipc(&$inbox.receiving)(&e))?
        {
            $each(&sample)?;
        }
        Ok(())
    }};
}

impl<T: Debug + ZeroCopySend + 'static> MessageInbox<T> {
    /// The inbox of fixed-size service `service`, keeping `buffer` messages.
    pub fn open(services: &Services, service: &str, buffer: usize) -> Result<Self, ClientError> {
        Self::new(
            services.subscriber::<T>(service, buffer)?,
            services,
            service,
        )
    }

    /// Hands every message that has arrived to `each`, oldest first (and clears the event).
    pub fn drain(
        &self,
        mut each: impl FnMut(&Sample<Svc, T, ()>) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        drain_inbox!(self, each)
    }
}

impl MessageInbox<EpisodeControl> {
    /// Hands every episode state that has arrived, through its codec, to `take`, oldest first;
    /// one the codec refuses is counted in `heart`.
    pub fn drain_episodes(
        &self,
        heart: &mut Heart,
        mut take: impl FnMut(&EpisodeCommand),
    ) -> anyhow::Result<()> {
        self.drain(|s| {
            let decoded = episode::decode(s.payload(), None);
            if let Some(command) = heart.accept(names::EPISODE_STATE, decoded) {
                take(&command);
            }
            Ok(())
        })
    }
}

impl<T: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static> SliceInbox<T, H> {
    /// The inbox of slice service `service`, keeping `buffer` messages.
    pub fn open(services: &Services, service: &str, buffer: usize) -> Result<Self, ClientError> {
        Self::new(
            services.slice_subscriber::<T, H>(service, buffer)?,
            services,
            service,
        )
    }

    /// Hands every message that has arrived to `each`, oldest first (and clears the event).
    pub fn drain(
        &self,
        mut each: impl FnMut(&Sample<Svc, [T], H>) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        drain_inbox!(self, each)
    }
}

/// The inbox of a server of fixed-size requests `Req` answered with `Res` (the matcher's
/// episode control).
pub type MessageServer<Req, Res> = Inbox<iceoryx2::port::server::Server<Svc, Req, (), Res, ()>>;
/// The inbox of a server of slice requests (payload `[Req]`, header `H`) answered with `Res`
/// (the matcher's demo upload).
pub type SliceServer<Req, H, Res> = Inbox<iceoryx2::port::server::Server<Svc, [Req], H, Res, ()>>;

/// Serves a server: clears its event, then answers every request that has arrived, oldest
/// first, with what `answer` gives for its header and payload (one body for both kinds of
/// server, whose `receive`s are distinct).
macro_rules! serve_requests {
    ($server:expr, $answer:expr) => {{
        $server.clear_events()?;
        while let Some(request) = $server
            .port
            .receive()
            .map_err(|e| ipc(&$server.receiving)(&e))?
        {
            let response = $answer(request.user_header(), request.payload())?;
            request
                .loan_uninit()
                .map_err(|e| loan_error(&$server.receiving)(e))?
                .write_payload(response)
                .send()
                .map_err(|e| send_error(&$server.receiving)(e))?;
        }
        Ok(())
    }};
}

impl<Req: Debug + ZeroCopySend + 'static, Res: Debug + ZeroCopySend + 'static>
    MessageServer<Req, Res>
{
    /// The server of fixed-size request-response service `service`.
    pub fn open(services: &Services, service: &str) -> Result<Self, ClientError> {
        let server = services
            .reqres::<Req, Res>(service)?
            .server_builder()
            .create()
            .map_err(|e| ipc("creating a server")(&e))?;
        Self::new(server, services, service)
    }

    /// Answers every request that has arrived with `answer` (and clears the event).
    pub fn serve(&self, mut answer: impl FnMut(&Req) -> anyhow::Result<Res>) -> anyhow::Result<()> {
        serve_requests!(self, |_: &(), request: &Req| answer(request))
    }
}

impl<
    Req: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + 'static,
    Res: Debug + ZeroCopySend + 'static,
> SliceServer<Req, H, Res>
{
    /// The server of slice request-response service `service`.
    pub fn open(services: &Services, service: &str) -> Result<Self, ClientError> {
        let server = services
            .reqres_slice::<Req, H, Res>(service)?
            .server_builder()
            .create()
            .map_err(|e| ipc("creating a server")(&e))?;
        Self::new(server, services, service)
    }

    /// Answers every request that has arrived with `answer` of its header and payload (and
    /// clears the event).
    pub fn serve(
        &self,
        mut answer: impl FnMut(&H, &[Req]) -> anyhow::Result<Res>,
    ) -> anyhow::Result<()> {
        serve_requests!(self, |h: &H, payload: &[Req]| answer(h, payload))
    }
}

/// Whether a WaitSet run asks the role to stop (SIGINT or SIGTERM). iceoryx2 reports every
/// interrupted wait as [`WaitSetRunResult::Interrupt`], also one that no signal for the role
/// interrupted: a process stopped and continued (SIGSTOP or a job-control stop, then SIGCONT;
/// a debugger or profiler attaching) sees its `epoll_wait` fail with `EINTR`. Such a wait goes
/// on; only SIGINT or SIGTERM stop the role.
pub fn should_stop(result: Result<WaitSetRunResult, WaitSetRunError>) -> anyhow::Result<bool> {
    match result {
        Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::StopRequest) => Ok(true),
        Ok(WaitSetRunResult::Interrupt) => {
            Ok(iceoryx2_bb_posix::signal::SignalHandler::termination_requested())
        }
        Ok(WaitSetRunResult::AllEventsHandled) => Ok(false),
        Err(e) => Err(anyhow::anyhow!("waitset: {e:?}")),
    }
}

/// A role's WaitSet.
pub fn waitset() -> Result<WaitSet<Svc>, ClientError> {
    WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| ipc("waitset")(&e))
}

/// Attaches to `waitset` a timer that fires every `period` (`what` names it in errors).
pub fn timer<'w>(
    waitset: &'w WaitSet<Svc>,
    period: std::time::Duration,
    what: &str,
) -> Result<WaitSetGuard<'w, 'static, Svc>, ClientError> {
    waitset.attach_interval(period).map_err(|e| ipc(what)(&e))
}

/// Attaches to `waitset` the timer of the role's heartbeats.
pub fn heartbeat_timer(
    waitset: &WaitSet<Svc>,
) -> Result<WaitSetGuard<'_, 'static, Svc>, ClientError> {
    timer(
        waitset,
        crate::heartbeat::HEARTBEAT_PERIOD,
        "heartbeat timer",
    )
}

/// Runs a role's event loop: waits on `waitset` as `wait` says (`[scheduling.ROLE]`) and hands
/// every ready attachment to `handle` until SIGTERM or SIGINT (returns `Ok`) or until `handle`
/// fails (returns its error).
pub fn event_loop(
    waitset: &WaitSet<Svc>,
    wait: Wait,
    mut handle: impl FnMut(WaitSetAttachmentId<Svc>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let mut waiter = Waiter::new(wait);
    loop {
        let mut failure = None;
        let result = waiter.wait_and_process_once(waitset, |id| match handle(id) {
            Ok(()) => CallbackProgression::Continue,
            Err(e) => {
                failure = Some(e);
                CallbackProgression::Stop
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        if should_stop(result)? {
            return Ok(());
        }
    }
}

/// Moves this process to the real-time FIFO scheduler at `priority` (0: leaves it alone); a
/// refusal is a warning, not an error (the stream still runs, with the normal scheduler's jitter).
#[allow(unsafe_code)] // sched_setscheduler(2) has no safe wrapper in rustix
fn set_realtime_priority(priority: u8) {
    if priority == 0 {
        return;
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` is a valid sched_param for the whole call; pid 0 is this process.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        tracing::info!(priority, "planner: real-time FIFO scheduling");
    } else {
        tracing::warn!(
            priority,
            "planner: real-time scheduling refused ({}): running with the normal scheduler; grant CAP_SYS_NICE or LimitRTPRIO={priority} in the systemd unit",
            std::io::Error::last_os_error()
        );
    }
}

/// Runs role `role`, on the CPUs `[scheduling.ROLE]` names (the planner at
/// `planner.realtime-priority`).
pub fn run(role: Role, config: &crate::config::Config) -> anyhow::Result<()> {
    let scheduling = config.scheduling.of(role);
    pin_to_cpus(&scheduling.cpus).with_context(|| format!("config: scheduling.{role}.cpus"))?;
    if role == Role::Planner {
        set_realtime_priority(config.planner.realtime_priority);
    }
    tracing::info!(
        role = %role,
        wait = %scheduling.wait,
        cpus = ?scheduling.cpus,
        "{role}: scheduling"
    );
    match role {
        Role::Sim => sim::run(config),
        Role::Capture => capture::run(config),
        Role::Matcher => matcher::run(config),
        Role::Policy => policy::run(config),
        Role::Planner => planner::run(config),
    }
}
