//! The iceoryx2 plumbing of every cogmap service on one host: the env-server's EnvService and the
//! actor-learner channels open their request-response services, ports and wake-ups here, and only
//! the records they exchange are their own.
//!
//! # One endpoint: a request-response service and two events
//! A service `NAME` (see [`Names`]) is
//! - `NAME`: request-response, `[u8]` requests (written straight into loaned shared memory) and a
//!   [`Reply`] type of response, exactly one server, at most [`Limits::max_clients`] clients with
//!   at most [`Limits::requests_per_client`] requests unanswered each. No fire-and-forget and no
//!   safe overflow: a request is answered or its client learns that the server went away.
//! - `NAME/<wake-server>` (event): a client notifies after a request, so an idle server sleeps.
//! - `NAME/<wake-clients>` (event): the server notifies after responses; every waiting client
//!   wakes, checks its own pending responses and sleeps again.
//!
//! Why request-response: in iceoryx2 0.10 it routes each response to the client that asked, and
//! its connection state tells either side when the other went away (a pending response that is no
//! longer connected, a client list without the client, a server count of 0 once the dead node of a
//! killed process is cleaned up). Publish-subscribe has none of that, and its safe overflow
//! silently drops samples for a slow subscriber, which is only right where the newest sample is all
//! that matters (the weights). It has no wake-up of its own, hence the events.
//!
//! # Waiting
//! A wake-up costs some 10-50 us on this kind of VM. A side that expects an answer within
//! microseconds first spins for a short while ([`spin_until`], yielding the core between checks),
//! then sleeps on its listener for at most a slice and rechecks its state. Dead-node cleanup is too
//! dear for every wait; a client runs it every so often ([`Every`]) to see a killed server.
//!
//! Every port is thread-safe (`ipc_threadsafe`), so ports and what holds them are `Send`. Nodes do
//! not install signal handlers: the processes handle their own signals.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::{Debug, Display};
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use iceoryx2::service::builder::request_response::{
    Builder as RrBuilder, RequestResponseOpenError, RequestResponseOpenOrCreateError,
};
use iceoryx2::service::port_factory::request_response::PortFactory as RrPortFactory;
use iceoryx2::service::port_factory::server::PortFactoryServer;

/// The iceoryx2 flavour of every port (thread-safe).
pub type Svc = ipc_threadsafe::Service;
/// A request-response service with `[u8]` requests and `Res` responses.
pub type RrFactory<Res> = RrPortFactory<Svc, [u8], (), Res, ()>;
/// A request in flight and the way to its response.
pub type Pending<Res> = PendingResponse<Svc, [u8], (), Res, ()>;
/// A server port's builder, for the settings of one response type (e.g. the initial slice length).
pub type ServerBuilder<'a, Res> = PortFactoryServer<'a, Svc, [u8], (), Res, ()>;

/// Why setting up or using shared memory failed.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// The name is not a valid iceoryx2 service name.
    #[error("invalid iceoryx2 service name {0:?}")]
    InvalidName(String),
    /// Nobody serves the service (never started, stopped, or its events are gone).
    #[error("nobody serves iceoryx2 service {0:?} on this host")]
    NoServer(String),
    /// iceoryx2 itself failed (creating a node, port or service, loaning, sending, waiting).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
}

/// Maps an iceoryx2 error into [`ShmError::Iceoryx`], saying what was being done.
pub fn ice<E: Debug>(what: impl Display) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx(format!("{what}: {e:?}"))
}

/// A node for this process's ports. Dead nodes are cleaned up first: the stale ports and services
/// of a crashed process would otherwise block a name or count as a live peer.
pub fn node() -> Result<Node<Svc>, ShmError> {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(ice("create a node"))?;
    node.try_cleanup_dead_nodes();
    Ok(node)
}

/// The iceoryx2 service name `full`; an invalid one is reported as the user's name `base`.
pub fn service_name(base: &str, full: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(full).map_err(|_| ShmError::InvalidName(base.to_string()))
}

/// A name that no other process and no other call in this one uses: `PREFIX-PID-N`. Parallel
/// tests (and benchmarks) on one host must not meet each other's services.
pub fn unique_name(prefix: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    format!("{prefix}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// The names of one endpoint: the request-response service and its two events.
#[derive(Debug)]
pub struct Names {
    /// The user's name, for errors.
    pub base: String,
    /// The request-response service.
    pub rr: ServiceName,
    /// The event clients notify the server with.
    pub wake_server: ServiceName,
    /// The event the server notifies the clients with.
    pub wake_clients: ServiceName,
}

impl Names {
    /// The request-response service `rr` and its events `rr/wake_server` and `rr/wake_clients`;
    /// `base` is the name the user gave (for errors).
    pub fn new(base: &str, rr: &str, wake_server: &str, wake_clients: &str) -> Result<Names, ShmError> {
        Ok(Names {
            base: base.to_string(),
            rr: service_name(base, rr)?,
            wake_server: service_name(base, &format!("{rr}/{wake_server}"))?,
            wake_clients: service_name(base, &format!("{rr}/{wake_clients}"))?,
        })
    }
}

/// The response payload of an endpoint: a fixed-size value or a byte slice. iceoryx2 builds the
/// two with different code, which this picks.
pub trait Reply: Debug + IceoryxSend + 'static {
    /// Opens the service, creating it if it does not exist.
    fn open_or_create(
        b: RrBuilder<[u8], (), Self, (), Svc>,
    ) -> Result<RrFactory<Self>, RequestResponseOpenOrCreateError>;
    /// Opens the existing service.
    fn open(b: RrBuilder<[u8], (), Self, (), Svc>) -> Result<RrFactory<Self>, RequestResponseOpenError>;
    /// Takes the response to `pending` if one arrived.
    fn receive(pending: &Pending<Self>) -> Result<Option<Response<Svc, Self, ()>>, ReceiveError>;
}

/// The two impls differ only in which inherent iceoryx2 methods they name.
macro_rules! impl_reply {
    ($($payload:ty),*) => {$(
        impl Reply for $payload {
            fn open_or_create(
                b: RrBuilder<[u8], (), Self, (), Svc>,
            ) -> Result<RrFactory<Self>, RequestResponseOpenOrCreateError> {
                b.open_or_create()
            }

            fn open(b: RrBuilder<[u8], (), Self, (), Svc>) -> Result<RrFactory<Self>, RequestResponseOpenError> {
                b.open()
            }

            fn receive(pending: &Pending<Self>) -> Result<Option<Response<Svc, Self, ()>>, ReceiveError> {
                pending.receive()
            }
        }
    )*};
}

impl_reply!(u64, [u8]);

/// The size of an endpoint, fixed by the server that creates it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Most clients connected at once.
    pub max_clients: usize,
    /// Most unanswered requests per client.
    pub requests_per_client: usize,
}

/// The server's end of an endpoint.
pub struct ServerEnd<Res: Reply + ?Sized> {
    /// Takes the requests and sends the responses.
    pub server: Server<Svc, [u8], (), Res, ()>,
    /// Woken by the clients' requests.
    listener: Listener<Svc>,
    /// Wakes the clients.
    notifier: Notifier<Svc>,
    rr: RrFactory<Res>,
    // the ports above hold the node's resources; dropped last
    node: Node<Svc>,
}

impl<Res: Reply + ?Sized> Debug for ServerEnd<Res> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerEnd").field("service", self.rr.name()).finish()
    }
}

impl<Res: Reply + ?Sized> ServerEnd<Res> {
    /// Opens (or creates) the endpoint `names` with `limits` and takes its one server port,
    /// configured further by `port` (response sizes). Fails if another process serves it.
    pub fn open(
        names: &Names,
        limits: Limits,
        port: impl FnOnce(ServerBuilder<'_, Res>) -> ServerBuilder<'_, Res>,
    ) -> Result<ServerEnd<Res>, ShmError> {
        let clients = limits.max_clients.max(1);
        // every client's node, the server's and one spare for a process being cleaned up
        let nodes = clients + 2;
        let node = node()?;
        let builder = node
            .service_builder(&names.rr)
            .request_response::<[u8], Res>()
            .max_servers(1)
            .max_clients(clients)
            .max_nodes(nodes)
            .max_active_requests_per_client(limits.requests_per_client.max(1))
            .max_loaned_requests(1)
            .max_response_buffer_size(1)
            .max_borrowed_responses_per_pending_response(1)
            .enable_fire_and_forget_requests(false)
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false);
        let rr = Res::open_or_create(builder).map_err(ice(format_args!("open the service {:?}", names.base)))?;
        let server = port(rr.server_builder().max_loaned_responses_per_request(1)).create().map_err(ice(
            format_args!("create the server port of {:?} (does another process serve it?)", names.base),
        ))?;
        let listener = node
            .service_builder(&names.wake_server)
            .event()
            .max_listeners(2)
            .max_notifiers(nodes)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ice("open the wake-server event"))?
            .listener_builder()
            .create()
            .map_err(ice("create the server's listener"))?;
        let notifier = node
            .service_builder(&names.wake_clients)
            .event()
            .max_listeners(nodes)
            .max_notifiers(2)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ice("open the wake-clients event"))?
            .notifier_builder()
            .create()
            .map_err(ice("create the server's notifier"))?;
        Ok(ServerEnd { server, listener, notifier, rr, node })
    }

    /// Wakes every waiting client (after responses).
    pub fn wake_clients(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::warn!("iceoryx2 notify failed: {e:?}");
        }
    }

    /// Waits for the next request: spins for up to `spin` until `ready`, then sleeps until a client
    /// notifies or `slice` passed.
    pub fn wait(&self, spin: Duration, ready: impl FnMut() -> bool, slice: Duration) {
        if !spin_until(spin, ready)
            && let Err(e) = self.listener.timed_wait(|_| {}, slice)
        {
            tracing::warn!("iceoryx2 listener wait failed: {e:?}");
            std::thread::sleep(slice);
        }
    }

    /// The clients connected now, once the ports of dead processes are cleaned up.
    pub fn connected_clients(&self) -> BTreeSet<UniqueClientId> {
        self.node.try_cleanup_dead_nodes();
        let mut live = BTreeSet::new();
        self.rr.dynamic_config().list_clients(|c| {
            live.insert(c.client_id);
            CallbackProgression::Continue
        });
        live
    }

    /// How many clients are connected now, once the ports of dead processes are cleaned up.
    pub fn client_count(&self) -> usize {
        self.node.try_cleanup_dead_nodes();
        self.rr.dynamic_config().number_of_clients()
    }
}

/// Per-client state of a server, kept while the client's port is connected.
#[derive(Debug)]
pub struct ClientSlots<T> {
    slots: BTreeMap<UniqueClientId, T>,
}

impl<T> Default for ClientSlots<T> {
    fn default() -> Self {
        ClientSlots { slots: BTreeMap::new() }
    }
}

impl<T> ClientSlots<T> {
    /// The state of `client`, made by `make` on its first request.
    pub fn get_or_insert_with(&mut self, client: UniqueClientId, make: impl FnOnce() -> T) -> &mut T {
        self.slots.entry(client).or_insert_with(make)
    }

    /// Hands the state of every client that left `server` (dropped its port, or its process died)
    /// to `gone` and forgets it.
    pub fn release_gone<Res: Reply + ?Sized>(&mut self, server: &ServerEnd<Res>, mut gone: impl FnMut(T)) {
        let live = server.connected_clients();
        let left: Vec<UniqueClientId> = self.slots.keys().filter(|c| !live.contains(c)).copied().collect();
        for client in left {
            if let Some(state) = self.slots.remove(&client) {
                gone(state);
            }
        }
    }

    /// The state of every client.
    pub fn values(&self) -> impl Iterator<Item = &T> {
        self.slots.values()
    }
}

/// The client's end of an endpoint.
pub struct ClientEnd<Res: Reply + ?Sized> {
    /// Sends the requests.
    pub client: Client<Svc, [u8], (), Res, ()>,
    /// Wakes the server.
    notifier: Notifier<Svc>,
    /// Woken by the server's responses.
    listener: Listener<Svc>,
    rr: RrFactory<Res>,
    window: usize,
    // the ports above hold the node's resources; dropped last
    node: Node<Svc>,
}

impl<Res: Reply + ?Sized> Debug for ClientEnd<Res> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientEnd").field("service", self.rr.name()).field("window", &self.window).finish()
    }
}

/// What a pending request has come to.
#[derive(Debug)]
pub enum Answer<R> {
    /// The response.
    Ready(R),
    /// No response yet; the server is still there.
    Waiting,
    /// The server went away (or dropped the request) without answering.
    Gone,
}

impl<Res: Reply + ?Sized> ClientEnd<Res> {
    /// Connects to the endpoint `names`: [`ShmError::NoServer`] when nobody serves it. The client
    /// keeps at most `window` requests unanswered (capped by the server's limit); requests start
    /// at `initial_request_bytes` and the segment grows by powers of two.
    pub fn connect(names: &Names, window: usize, initial_request_bytes: usize) -> Result<ClientEnd<Res>, ShmError> {
        let no_server = || ShmError::NoServer(names.base.clone());
        let node = node()?;
        let rr = Res::open(node.service_builder(&names.rr).request_response::<[u8], Res>()).map_err(|e| match e {
            RequestResponseOpenError::DoesNotExist => no_server(),
            other => ShmError::Iceoryx(format!("open the service {:?}: {other:?}", names.base)),
        })?;
        if rr.dynamic_config().number_of_servers() == 0 {
            return Err(no_server());
        }
        let window = window.clamp(1, rr.static_config().max_active_requests_per_client().max(1));
        let client = rr
            .client_builder()
            .max_active_requests(window)
            .initial_max_slice_len(initial_request_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ice("create the client port (too many clients?)"))?;
        let event = |name: &ServiceName| node.service_builder(name).event().open().map_err(|_| no_server());
        let listener = event(&names.wake_clients)?
            .listener_builder()
            .create()
            .map_err(ice("create the client's listener (too many clients?)"))?;
        let notifier = event(&names.wake_server)?
            .notifier_builder()
            .create()
            .map_err(ice("create the client's notifier (too many clients?)"))?;
        Ok(ClientEnd { client, notifier, listener, rr, window, node })
    }

    /// Most requests this client keeps unanswered.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Wakes the server after a request was sent; `false` when no server received the request
    /// (it went away).
    pub fn sent(&self, pending: &Pending<Res>) -> bool {
        if pending.number_of_server_connections() == 0 {
            return false;
        }
        if let Err(e) = self.notifier.notify() {
            tracing::debug!("iceoryx2 notify failed: {e:?}");
        }
        true
    }

    /// Takes the response to `pending` if it arrived.
    pub fn poll(pending: &Pending<Res>) -> Result<Answer<Response<Svc, Res, ()>>, ShmError> {
        if let Some(r) = Res::receive(pending).map_err(ice("receive a response"))? {
            return Ok(Answer::Ready(r));
        }
        if pending.is_connected() {
            return Ok(Answer::Waiting);
        }
        // answered and dropped in between, or the server dropped the request unanswered
        Ok(match Res::receive(pending).map_err(ice("receive a response"))? {
            Some(r) => Answer::Ready(r),
            None => Answer::Gone,
        })
    }

    /// Whether the server is gone, once the ports of dead processes are cleaned up (a killed
    /// server leaves its port behind until then).
    pub fn server_gone(&self) -> bool {
        self.node.try_cleanup_dead_nodes();
        self.rr.dynamic_config().number_of_servers() == 0
    }

    /// Waits for a response: spins for up to `spin` until `ready`, then sleeps until the server
    /// notifies or `slice` passed.
    pub fn wait(&self, spin: Duration, ready: impl FnMut() -> bool, slice: Duration) -> Result<(), ShmError> {
        if spin_until(spin, ready) {
            return Ok(());
        }
        self.listener.timed_wait(|_| {}, slice).map(|_| ()).map_err(ice("wait for a response"))
    }
}

/// Spins (yielding the core between checks) for up to `spin` until `ready`; whether it became
/// ready.
pub fn spin_until(spin: Duration, mut ready: impl FnMut() -> bool) -> bool {
    if ready() {
        return true;
    }
    let start = Instant::now();
    while start.elapsed() < spin {
        for _ in 0..64 {
            std::hint::spin_loop();
        }
        // with more busy threads than cores, a spinner must not keep the core the peer needs
        std::thread::yield_now();
        if ready() {
            return true;
        }
    }
    false
}

/// A check that is due once per period (e.g. dead-node cleanup while waiting).
#[derive(Clone, Copy, Debug)]
pub struct Every {
    period: Duration,
    next: Instant,
}

impl Every {
    /// First due one `period` from now.
    pub fn new(period: Duration) -> Every {
        Every { period, next: Instant::now() + period }
    }

    /// Whether the check is due at `now`; if so, the next one is a period later.
    pub fn due(&mut self, now: Instant) -> bool {
        if now < self.next {
            return false;
        }
        self.next = now + self.period;
        true
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_endpoint_layout() {
        let n = Names::new("x", "x/chunks", "wake-learner", "wake-actors").unwrap();
        assert_eq!(n.rr.as_str(), "x/chunks");
        assert_eq!(n.wake_server.as_str(), "x/chunks/wake-learner");
        assert_eq!(n.wake_clients.as_str(), "x/chunks/wake-actors");
        assert!(matches!(Names::new("", "", "a", "b"), Err(ShmError::InvalidName(_))));
    }

    #[test]
    fn unique_names_differ() {
        assert_ne!(unique_name("t"), unique_name("t"));
    }

    #[test]
    fn every_is_due_once_per_period() {
        let mut e = Every::new(Duration::from_secs(60));
        let now = Instant::now();
        assert!(!e.due(now));
        assert!(e.due(now + Duration::from_secs(61)));
        assert!(!e.due(now + Duration::from_secs(62)));
    }

    #[test]
    fn a_client_finds_no_server_and_a_server_serves_one_client() {
        let name = unique_name("cogmap-shm-test");
        let names = Names::new(&name, &name, "wake-server", "wake-clients").unwrap();
        assert!(matches!(ClientEnd::<u64>::connect(&names, 1, 16), Err(ShmError::NoServer(_))));
        let server = ServerEnd::<u64>::open(&names, Limits { max_clients: 2, requests_per_client: 2 }, |p| p).unwrap();
        assert!(ServerEnd::<u64>::open(&names, Limits { max_clients: 2, requests_per_client: 2 }, |p| p).is_err());
        let client = ClientEnd::<u64>::connect(&names, 8, 16).unwrap();
        assert_eq!(client.window(), 2);
        let mut slots = ClientSlots::default();
        let pending = client.client.loan_slice_uninit(3).unwrap().write_from_slice(b"abc").send().unwrap();
        assert!(client.sent(&pending));
        let active = loop {
            if let Some(a) = server.server.receive().unwrap() {
                break a;
            }
            server.wait(
                Duration::from_micros(50),
                || server.server.has_requests().unwrap_or(false),
                Duration::from_millis(20),
            );
        };
        assert_eq!(active.payload(), b"abc");
        *slots.get_or_insert_with(active.origin(), || 0u32) += 1;
        active.send_copy(7).unwrap();
        drop(active);
        server.wake_clients();
        let answer = loop {
            match ClientEnd::poll(&pending).unwrap() {
                Answer::Waiting => client.wait(Duration::ZERO, || false, Duration::from_millis(20)).unwrap(),
                other => break other,
            }
        };
        assert!(matches!(answer, Answer::Ready(r) if *r.payload() == 7));
        let mut released = Vec::new();
        slots.release_gone(&server, |n| released.push(n));
        assert!(released.is_empty());
        assert_eq!(server.client_count(), 1);
        drop(pending);
        drop(client);
        slots.release_gone(&server, |n| released.push(n));
        assert_eq!(released, [1]);
        assert_eq!(server.client_count(), 0);
    }

    #[test]
    fn a_pending_request_sees_the_server_go() {
        let name = unique_name("cogmap-shm-test");
        let names = Names::new(&name, &name, "wake-server", "wake-clients").unwrap();
        let server = ServerEnd::<[u8]>::open(&names, Limits { max_clients: 1, requests_per_client: 1 }, |p| {
            p.initial_max_slice_len(64)
        })
        .unwrap();
        let client = ClientEnd::<[u8]>::connect(&names, 1, 16).unwrap();
        let pending = client.client.loan_slice_uninit(1).unwrap().write_from_slice(b"x").send().unwrap();
        assert!(client.sent(&pending));
        assert!(matches!(ClientEnd::poll(&pending).unwrap(), Answer::Waiting));
        drop(server);
        assert!(matches!(ClientEnd::poll(&pending).unwrap(), Answer::Gone));
        assert!(client.server_gone());
    }
}
