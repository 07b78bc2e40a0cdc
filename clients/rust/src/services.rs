//! The daemon's iceoryx2 services, opened with one set of quality-of-service settings.

use core::fmt::Debug;

use iceoryx2::{
    node::Node,
    port::{
        LoanError, SendError, listener::Listener, notifier::Notifier, publisher::Publisher,
        subscriber::Subscriber,
    },
    prelude::{AllocationStrategy, NodeBuilder, SignalHandlingMode, ZeroCopySend},
    service::{ipc, port_factory},
};
use matching_ipc_schema::services::name;

use crate::{ClientError, IpcFailure};

/// The iceoryx2 service flavour matchingd uses (inter-process, shared memory).
pub type Svc = ipc::Service;

/// A publish-subscribe port factory.
pub type PubSub<T, H = ()> = port_factory::publish_subscribe::PortFactory<Svc, T, H>;
/// A request-response port factory.
pub type ReqRes<Req, ReqH, Res> =
    port_factory::request_response::PortFactory<Svc, Req, ReqH, Res, ()>;

fn ipc_error(what: String) -> impl FnOnce(&dyn Debug) -> ClientError {
    move |e| ClientError::Ipc {
        what,
        failure: IpcFailure::Setup,
        detail: format!("{e:?}"),
    }
}

/// Why this process cannot create an iceoryx2 node where iceoryx2's directory says so: it
/// belongs to another user and only its owner may use it (iceoryx2 0.10 creates its files
/// and shared memory owner-only, with no group setting), so the daemon's services are that
/// user's. `None` where the directory gives no such reason.
fn another_users_services() -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let root = iceoryx2::config::Config::global_config()
        .global
        .root_path()
        .to_string();
    let meta = std::fs::metadata(&root).ok()?;
    let me = rustix::process::geteuid().as_raw();
    (me != 0 && meta.uid() != me && meta.mode() & 0o007 == 0).then(|| {
        format!(
            "{root} belongs to uid {} (mode {:o}) and this process runs as uid {me}: the \
             daemon's services are its user's only; run this client as that user \
             (`sudo -u <user> …`, or `User=` in the client's unit), see deploy/README.md, \
             \"Clients of another user\"",
            meta.uid(),
            meta.mode() & 0o7777,
        )
    })
}

/// The quality of service of every publish-subscribe service.
macro_rules! pubsub_qos {
    ($builder:expr, $buffer:expr) => {
        $builder
            .max_publishers(4)
            .max_subscribers(16)
            .max_nodes(32)
            .history_size(0)
            .subscriber_max_buffer_size($buffer)
            .enable_safe_overflow(true)
    };
}

/// The quality of service of every request-response service.
macro_rules! reqres_qos {
    ($builder:expr) => {
        $builder
            .max_clients(8)
            .max_servers(2)
            .max_nodes(32)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(4)
            .enable_safe_overflow_for_requests(false)
    };
}

/// Opens the services of daemon instance `instance` on one node.
pub struct Services {
    node: Node<Svc>,
    instance: String,
}

impl Services {
    /// A node named `node_name` for instance `instance`; SIGINT and SIGTERM are turned into
    /// termination requests that the node's WaitSets report.
    pub fn new(instance: &str, node_name: &str) -> Result<Self, ClientError> {
        Self::with_signal_handling(
            instance,
            node_name,
            SignalHandlingMode::HandleTerminationRequests,
        )
    }

    /// A node that leaves SIGINT and SIGTERM alone, for a process that handles them itself.
    pub fn without_signal_handling(instance: &str, node_name: &str) -> Result<Self, ClientError> {
        Self::with_signal_handling(instance, node_name, SignalHandlingMode::Disabled)
    }

    fn with_signal_handling(
        instance: &str,
        node_name: &str,
        mode: SignalHandlingMode,
    ) -> Result<Self, ClientError> {
        let node = NodeBuilder::new()
            .name(
                &node_name
                    .try_into()
                    .map_err(|e| ipc_error(format!("node name `{node_name}`"))(&e))?,
            )
            .signal_handling_mode(mode)
            .create::<Svc>()
            .map_err(|e| {
                let what = match another_users_services() {
                    Some(why) => format!("creating the iceoryx2 node ({why})"),
                    None => "creating the iceoryx2 node".into(),
                };
                ipc_error(what)(&e)
            })?;
        Ok(Self {
            node,
            instance: instance.to_string(),
        })
    }

    /// The node.
    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// The instance name.
    pub fn instance(&self) -> &str {
        &self.instance
    }

    fn service_name(
        &self,
        service: &str,
    ) -> Result<iceoryx2::service::service_name::ServiceName, ClientError> {
        let full = name(&self.instance, service);
        full.as_str()
            .try_into()
            .map_err(|e| ipc_error(format!("service name `{full}`"))(&e))
    }

    /// A publish-subscribe service of payload `T` with user header `H`; `buffer` samples are
    /// kept per subscriber (the oldest is overwritten when full).
    pub fn pubsub<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
        &self,
        service: &str,
        buffer: usize,
    ) -> Result<PubSub<T, H>, ClientError> {
        pubsub_qos!(
            self.node
                .service_builder(&self.service_name(service)?)
                .publish_subscribe::<T>()
                .user_header::<H>(),
            buffer
        )
        .open_or_create()
        .map_err(|e| ipc_error(format!("opening service `{service}`"))(&e))
    }

    /// A publish-subscribe service of slices of `T` with user header `H`.
    pub fn pubsub_slice<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
        &self,
        service: &str,
        buffer: usize,
    ) -> Result<PubSub<[T], H>, ClientError> {
        pubsub_qos!(
            self.node
                .service_builder(&self.service_name(service)?)
                .publish_subscribe::<[T]>()
                .user_header::<H>(),
            buffer
        )
        .open_or_create()
        .map_err(|e| ipc_error(format!("opening service `{service}`"))(&e))
    }

    /// A request-response service with fixed-size requests.
    pub fn reqres<Req: Debug + ZeroCopySend, Res: Debug + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<ReqRes<Req, (), Res>, ClientError> {
        reqres_qos!(
            self.node
                .service_builder(&self.service_name(service)?)
                .request_response::<Req, Res>()
        )
        .open_or_create()
        .map_err(|e| ipc_error(format!("opening service `{service}`"))(&e))
    }

    /// A request-response service whose requests are slices of `Req` with user header `ReqH`.
    pub fn reqres_slice<
        Req: Debug + ZeroCopySend,
        ReqH: Debug + ZeroCopySend,
        Res: Debug + ZeroCopySend,
    >(
        &self,
        service: &str,
    ) -> Result<ReqRes<[Req], ReqH, Res>, ClientError> {
        reqres_qos!(
            self.node
                .service_builder(&self.service_name(service)?)
                .request_response::<[Req], Res>()
                .request_user_header::<ReqH>()
        )
        .open_or_create()
        .map_err(|e| ipc_error(format!("opening service `{service}`"))(&e))
    }

    /// The event service paired with `service`: a notifier and a listener.
    pub fn event(&self, service: &str) -> Result<(Notifier<Svc>, Listener<Svc>), ClientError> {
        let event = self
            .node
            .service_builder(&self.service_name(service)?)
            .event()
            .max_notifiers(16)
            .max_listeners(16)
            .max_nodes(32)
            .open_or_create()
            .map_err(|e| ipc_error(format!("opening event `{service}`"))(&e))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| ipc_error(format!("notifier of `{service}`"))(&e))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ipc_error(format!("listener of `{service}`"))(&e))?;
        Ok((notifier, listener))
    }

    /// A subscriber to the fixed-size publish-subscribe service `service`.
    pub fn subscriber<T: Debug + ZeroCopySend>(
        &self,
        service: &str,
        buffer: usize,
    ) -> Result<Subscriber<Svc, T, ()>, ClientError> {
        self.pubsub::<T, ()>(service, buffer)?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_error(format!("subscriber of `{service}`"))(&e))
    }

    /// A subscriber of the slice service `service` (payload `[T]`, header `H`), keeping `buffer`
    /// messages.
    pub fn slice_subscriber<T: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
        &self,
        service: &str,
        buffer: usize,
    ) -> Result<Subscriber<Svc, [T], H>, ClientError> {
        self.pubsub_slice::<T, H>(service, buffer)?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_error(format!("subscriber of `{service}`"))(&e))
    }

    /// A publisher on the fixed-size service `service` with the notifier of its paired event.
    pub fn sender<T: Debug + ZeroCopySend + 'static>(
        &self,
        service: &str,
        buffer: usize,
    ) -> Result<Sender<T>, ClientError> {
        Ok(Sender {
            publisher: self
                .pubsub::<T, ()>(service, buffer)?
                .publisher_builder()
                .create()
                .map_err(|e| ipc_error(format!("publisher of `{service}`"))(&e))?,
            notifier: self.notifier(service)?,
            service: service.to_string(),
        })
    }

    /// A slice publisher on service `service` (keeping `buffer` samples, first sized for
    /// `initial_len` elements and grown as needed) with the notifier of its paired event.
    pub fn slice_sender<T: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static>(
        &self,
        service: &str,
        buffer: usize,
        initial_len: usize,
    ) -> Result<SliceSender<T, H>, ClientError> {
        Ok(SliceSender {
            publisher: self
                .pubsub_slice::<T, H>(service, buffer)?
                .publisher_builder()
                .initial_max_slice_len(initial_len)
                .allocation_strategy(SLICE_ALLOCATION)
                .create()
                .map_err(|e| ipc_error(format!("publisher of `{service}`"))(&e))?,
            notifier: self.notifier(service)?,
            service: service.to_string(),
        })
    }

    /// The notifier of the event service paired with `service`.
    pub fn notifier(&self, service: &str) -> Result<Notifier<Svc>, ClientError> {
        Ok(self.event(service)?.0)
    }
}

/// A publisher with the notifier of its paired event: every send wakes the subscribers' WaitSets.
pub struct Sender<T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<Svc, T, ()>,
    notifier: Notifier<Svc>,
    service: String,
}

impl<T: Debug + ZeroCopySend + 'static> Sender<T> {
    /// Writes `value` into a loaned sample, sends it and notifies.
    pub fn send(&self, value: T) -> Result<(), ClientError> {
        let what = |step: &str| format!("{step} on `{}`", self.service);
        self.publisher
            .loan_uninit()
            .map_err(|e| loan_error(&what("loaning a sample"))(e))?
            .write_payload(value)
            .send()
            .map_err(|e| send_error(&what("sending"))(e))?;
        notify(&self.notifier, &self.service)
    }
}

/// A slice publisher (payload `[T]`, header `H`) with the notifier of its paired event.
pub struct SliceSender<T: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<Svc, [T], H>,
    notifier: Notifier<Svc>,
    service: String,
}

impl<T: Debug + ZeroCopySend + 'static, H: Debug + Default + ZeroCopySend + 'static>
    SliceSender<T, H>
{
    /// Loans `len` elements, writes `header` and element `i` as `element(i)`, sends and
    /// notifies.
    pub fn send(
        &self,
        len: usize,
        header: H,
        element: impl FnMut(usize) -> T,
    ) -> Result<(), ClientError> {
        let what = |step: &str| format!("{step} on `{}`", self.service);
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| loan_error(&what("loaning a sample"))(e))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_fn(element)
            .send()
            .map_err(|e| send_error(&what("sending"))(e))?;
        notify(&self.notifier, &self.service)
    }
}

/// Wakes the subscribers of `service` after a send.
fn notify(notifier: &Notifier<Svc>, service: &str) -> Result<(), ClientError> {
    notifier
        .notify()
        .map(|_| ())
        .map_err(|e| ipc_error(format!("notifying on `{service}`"))(&e))
}

/// Allocation strategy of slice publishers: start small, grow by powers of two.
pub const SLICE_ALLOCATION: AllocationStrategy = AllocationStrategy::PowerOfTwo;

/// Maps an iceoryx2 error of setting up (a node, service, port or attachment) into a
/// [`ClientError`] naming what was attempted ([`IpcFailure::Setup`]).
pub fn ipc(what: &str) -> impl FnOnce(&dyn Debug) -> ClientError + '_ {
    move |e| ipc_error(what.to_string())(e)
}

/// The kind of a failed loan.
pub fn loan_failure(e: &LoanError) -> IpcFailure {
    match e {
        LoanError::OutOfMemory | LoanError::ExceedsMaxLoans => IpcFailure::PoolExhausted,
        LoanError::ExceedsMaxLoanSize => IpcFailure::TooLarge,
        LoanError::InternalFailure => IpcFailure::Setup,
    }
}

/// The kind of a failed send.
pub fn send_failure(e: &SendError) -> IpcFailure {
    match e {
        SendError::LoanError(loan) => loan_failure(loan),
        SendError::UnableToDeliver => IpcFailure::Undelivered,
        SendError::ConnectionBrokenSinceSenderNoLongerExists
        | SendError::ConnectionCorrupted
        | SendError::ConnectionError(_) => IpcFailure::Disconnected,
        SendError::InternalError => IpcFailure::Setup,
    }
}

/// Maps a failed loan into a [`ClientError`] naming what was attempted, with its kind.
pub fn loan_error(what: &str) -> impl FnOnce(LoanError) -> ClientError + '_ {
    move |e| ClientError::Ipc {
        what: what.to_string(),
        failure: loan_failure(&e),
        detail: format!("{e:?}"),
    }
}

/// Maps a failed send into a [`ClientError`] naming what was attempted, with its kind.
pub fn send_error(what: &str) -> impl FnOnce(SendError) -> ClientError + '_ {
    move |e| ClientError::Ipc {
        what: what.to_string(),
        failure: send_failure(&e),
        detail: format!("{e:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_loan_pool_is_transient_and_a_lost_connection_is_not() {
        let instance = format!("loan-test-{}", std::process::id());
        let services = Services::new(&instance, "loan-test").unwrap();
        let publisher = services
            .pubsub::<u64, ()>("pool", 2)
            .unwrap()
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .unwrap();
        let held = publisher.loan_uninit().unwrap();
        let refused = publisher
            .loan_uninit()
            .map(|_| ())
            .map_err(loan_error("loaning a second sample"))
            .unwrap_err();
        assert!(refused.is_transient(), "{refused}");
        assert!(refused.to_string().contains("loaning a second sample"));
        drop(held);
        assert!(publisher.loan_uninit().is_ok(), "the pool frees again");

        assert!(!send_failure(&SendError::ConnectionCorrupted).is_transient());
        assert_eq!(
            send_failure(&SendError::LoanError(LoanError::ExceedsMaxLoanSize)),
            IpcFailure::TooLarge
        );
        assert!(send_failure(&SendError::UnableToDeliver).is_transient());
        let setup = ipc("opening a service")(&"no such service");
        assert!(!setup.is_transient());
    }
}
