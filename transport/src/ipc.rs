//! The iceoryx2 shared-memory transport (same host).
//!
//! # Services
//! A learner serving `NAME` opens (the chunk endpoint is a [`cogmap_shm::ipc`] endpoint; this
//! module adds the chunk layout, the acknowledgements and the weights):
//! - `NAME/chunks`: request-response, `[u8]` requests, `u64` responses, one server (the learner),
//!   one client per actor. A request is one chunk: the 48-byte header below and the payload, which
//!   the actor writes straight into the loaned shared memory. The learner copies the payload out
//!   once (into a recycled buffer of a [`BufferPool`]), pushes it into its [`ChunkQueue`] (waiting
//!   while the queue is full) and only then answers with an acknowledgement code. An actor keeps
//!   at most `window` requests unanswered (`max_active_requests_per_client`), so a full learner
//!   queue stops the actors (backpressure) and nothing is ever dropped. A chunk is published
//!   whole by `send` or not at all: an actor killed mid-write leaves nothing behind. Both copies
//!   (and the weights' below) go through a [`HandoffCopier`], which streams them past the caches
//!   when the host makes cached stores into lines the other core read slow.
//! - `NAME/chunks/wake-learner` and `NAME/chunks/wake-actors` (events): an actor notifies after a
//!   request, the learner after acknowledgements, so either side sleeps instead of polling (after a
//!   short spin: a wake-up costs 10-50 us on this kind of VM).
//! - `NAME/weights`: publish-subscribe of `[u8]` with safe overflow and a history of 1: only the
//!   newest weights matter (safe overflow silently replaces the sample a slow actor has not taken,
//!   which is right here and would lose chunks there), and an actor that connects late gets the
//!   current ones at once. A sample is a 16-byte header (magic "CMWT", reserved u32, version u64)
//!   and the weights.
//!
//! Why request-response for chunks: it gives acknowledgements, a per-actor window and the
//! connection state (a learner that went away shows as a server count of 0 after dead-node
//! cleanup) in one service; publish-subscribe without overflow would block the publisher on a full
//! subscriber buffer but acknowledges nothing.
//!
//! # Envelope header of a chunk request (all little-endian)
//! ```text
//!   0 u32 magic 0x4B434D43 ("CMCK")   4 u16 layout version (1)   6 u16 reserved (0)
//!   8 u64 actor id                   16 u64 incarnation
//!  24 u64 sequence number            32 u64 weight version
//!  40 u64 payload bytes (must equal the bytes that follow)
//! ```
//! Acknowledgement codes: 0 accepted, 1 malformed, 2 too large, 3 the learner is shutting down.

use std::collections::VecDeque;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cogmap_shm::ipc::{self as shm, Answer, ClientEnd, Every, Limits, Pending, ServerEnd, Svc, ice};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::pool::BufferPool;
use crate::queue::PushError;
use crate::{
    Bytes, ChunkQueue, ChunkSink, ChunkSource, DEFAULT_MAX_CHUNK_BYTES, ENVELOPE_HEADER_LEN, Envelope, EnvelopeHeader,
    Reconnect, TransportError, WeightPublisher, WeightSource, Weights,
};
use cogmap_shm::HandoffCopier;

/// Magic number of a chunk request ("CMCK" read as a little-endian u32).
pub const CHUNK_MAGIC: u32 = u32::from_le_bytes(*b"CMCK");
/// Magic number of a weights sample ("CMWT").
pub const WEIGHTS_MAGIC: u32 = u32::from_le_bytes(*b"CMWT");
/// Version of the chunk layout.
pub const LAYOUT_VERSION: u16 = 1;
/// Bytes of the header of a weights sample.
pub const WEIGHTS_HEADER_LEN: usize = 16;

/// Acknowledgement: the chunk is in the learner's queue.
pub const ACK_ACCEPTED: u64 = 0;
/// Refusal: the request does not follow the chunk layout.
pub const ACK_MALFORMED: u64 = 1;
/// Refusal: the payload exceeds the learner's limit.
pub const ACK_TOO_LARGE: u64 = 2;
/// Refusal: the learner is shutting down.
pub const ACK_CLOSED: u64 = 3;

/// Longest sleep before a waiting side rechecks its state.
const WAIT_SLICE: Duration = Duration::from_millis(20);
/// How often a waiting actor checks whether the learner still exists.
const LIVENESS_EVERY: Duration = Duration::from_millis(250);

/// The services behind one learner name: the chunk endpoint (the learner wakes on
/// `wake-learner`, the actors on `wake-actors`) and the weights.
struct Names {
    chunks: shm::Names,
    weights: ServiceName,
}

impl Names {
    fn new(name: &str) -> Result<Names, TransportError> {
        Ok(Names {
            chunks: shm::Names::new(name, &format!("{name}/chunks"), "wake-learner", "wake-actors")?,
            weights: shm::service_name(name, &format!("{name}/weights"))?,
        })
    }
}

/// Writes the envelope header into the first `ENVELOPE_HEADER_LEN` bytes of `out`.
fn write_header(out: &mut [MaybeUninit<u8>], h: &EnvelopeHeader) {
    let mut b = [0u8; ENVELOPE_HEADER_LEN];
    b[0..4].copy_from_slice(&CHUNK_MAGIC.to_le_bytes());
    b[4..6].copy_from_slice(&LAYOUT_VERSION.to_le_bytes());
    for (k, v) in [h.actor_id, h.incarnation, h.seq, h.weight_version, h.byte_len].into_iter().enumerate() {
        b[8 + 8 * k..16 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    out[..ENVELOPE_HEADER_LEN].write_copy_of_slice(&b);
}

/// Parses a chunk request: its header and payload, or the refusal code and why.
pub fn parse_envelope(request: &[u8], max_chunk_bytes: usize) -> Result<(EnvelopeHeader, &[u8]), (u64, String)> {
    let malformed = |m: String| (ACK_MALFORMED, m);
    if request.len() < ENVELOPE_HEADER_LEN {
        return Err(malformed(format!(
            "{} bytes cannot hold a {ENVELOPE_HEADER_LEN}-byte chunk header",
            request.len()
        )));
    }
    let u64_at = |off: usize| {
        let mut a = [0u8; 8];
        a.copy_from_slice(&request[off..off + 8]);
        u64::from_le_bytes(a)
    };
    let magic = u32::from_le_bytes([request[0], request[1], request[2], request[3]]);
    if magic != CHUNK_MAGIC {
        return Err(malformed(format!("bad magic {magic:#010x}")));
    }
    let version = u16::from_le_bytes([request[4], request[5]]);
    if version != LAYOUT_VERSION {
        return Err(malformed(format!("layout version {version}, expected {LAYOUT_VERSION}")));
    }
    let header = EnvelopeHeader {
        actor_id: u64_at(8),
        incarnation: u64_at(16),
        seq: u64_at(24),
        weight_version: u64_at(32),
        byte_len: u64_at(40),
    };
    let payload = &request[ENVELOPE_HEADER_LEN..];
    if header.byte_len != payload.len() as u64 {
        return Err(malformed(format!("header says {} payload bytes, {} follow", header.byte_len, payload.len())));
    }
    if payload.len() > max_chunk_bytes {
        return Err((ACK_TOO_LARGE, format!("{} bytes exceed the limit of {max_chunk_bytes}", payload.len())));
    }
    Ok((header, payload))
}

/// What an acknowledgement code means, for errors.
pub fn ack_reason(code: u64) -> &'static str {
    match code {
        ACK_ACCEPTED => "accepted",
        ACK_MALFORMED => "malformed chunk (header or length)",
        ACK_TOO_LARGE => "chunk larger than the learner's limit",
        ACK_CLOSED => "the learner is shutting down",
        _ => "unknown refusal code",
    }
}

// ---------------------------------------------------------------------------------------------
// Learner side: chunk server
// ---------------------------------------------------------------------------------------------

/// Limits and timings of the learner's iceoryx2 chunk intake.
#[derive(Clone, Debug, PartialEq)]
pub struct IpcServerConfig {
    /// Most actors connected at once.
    pub max_actors: usize,
    /// Most unacknowledged chunks per actor.
    pub window: usize,
    /// Largest chunk payload accepted.
    pub max_chunk_bytes: usize,
    /// How often vanished actors are cleaned up and counted.
    pub housekeeping: Duration,
    /// How long the intake thread spins for the next request before it sleeps.
    pub spin: Duration,
}

impl Default for IpcServerConfig {
    fn default() -> Self {
        IpcServerConfig {
            max_actors: 32,
            window: 4,
            max_chunk_bytes: DEFAULT_MAX_CHUNK_BYTES,
            housekeeping: Duration::from_millis(100),
            spin: Duration::from_micros(50),
        }
    }
}

/// The learner's iceoryx2 chunk intake: a thread that takes chunks from every actor on this host
/// into a [`ChunkQueue`]. Dropping it stops the thread (the actors see the learner go away).
pub struct IpcChunkServer {
    name: String,
    shutdown: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), TransportError>>>,
}

impl std::fmt::Debug for IpcChunkServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcChunkServer").field("name", &self.name).finish()
    }
}

impl IpcChunkServer {
    /// Serves `NAME/chunks` into `queue`; returns once the services are up. Fails if another
    /// learner serves the name.
    pub fn start(
        name: &str,
        queue: Arc<ChunkQueue>,
        config: IpcServerConfig,
    ) -> Result<IpcChunkServer, TransportError> {
        let names = Names::new(name)?;
        let shutdown = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let stop = shutdown.clone();
        let service = name.to_string();
        let thread = std::thread::Builder::new()
            .name("transport-ipc-intake".into())
            .spawn(move || serve(&service, &names, &queue, &config, &stop, ready_tx))
            .map_err(|e| TransportError::Iceoryx(format!("spawn the intake thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(IpcChunkServer { name: name.to_string(), shutdown, thread: Some(thread) }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => Err(TransportError::Iceoryx("the intake thread died while starting".into())),
            },
        }
    }

    /// The service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Stops the intake and returns its result.
    pub fn stop(mut self) -> Result<(), TransportError> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Result<(), TransportError> {
        self.shutdown.store(true, Ordering::Release);
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(TransportError::Iceoryx("the intake thread panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for IpcChunkServer {
    fn drop(&mut self) {
        if let Err(e) = self.stop_inner() {
            tracing::warn!("iceoryx2 chunk intake stopped with an error: {e}");
        }
    }
}

fn open_server(names: &Names, config: &IpcServerConfig) -> Result<ServerEnd<u64>, TransportError> {
    let limits = Limits { max_clients: config.max_actors, requests_per_client: config.window };
    Ok(ServerEnd::open(&names.chunks, limits, |port| port)?)
}

fn serve(
    name: &str,
    names: &Names,
    queue: &ChunkQueue,
    config: &IpcServerConfig,
    shutdown: &AtomicBool,
    ready: std::sync::mpsc::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let ports = match open_server(names, config) {
        Ok(p) => p,
        Err(e) => {
            // the error goes to `start`, which reports it
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let _ = ready.send(Ok(()));
    tracing::info!(service = name, "iceoryx2 chunk intake ready");
    // a buffer is in the queue, in the learner's hands or being filled; more than that are idle
    let pool = BufferPool::new(queue.queue_capacity() + config.window.max(1));
    let mut copier = HandoffCopier::new();
    let mut next_housekeeping = Instant::now();
    let mut housekeeping = |now: Instant| {
        if now >= next_housekeeping {
            queue.set_ipc_actors(ports.client_count());
            next_housekeeping = now + config.housekeeping;
        }
    };
    'outer: while !shutdown.load(Ordering::Acquire) {
        housekeeping(Instant::now());
        let active = match ports.server.receive() {
            Ok(Some(a)) => a,
            Ok(None) => {
                ports.wait(config.spin, || ports.server.has_requests().unwrap_or(false), WAIT_SLICE);
                continue;
            }
            Err(e) => {
                tracing::warn!("iceoryx2 receive failed: {e:?}");
                std::thread::sleep(WAIT_SLICE);
                continue;
            }
        };
        let code = match parse_envelope(active.payload(), config.max_chunk_bytes) {
            Ok((header, body)) => {
                let mut chunk = Envelope { header, payload: pool.copy_from_slice(body, &mut copier) };
                loop {
                    match queue.push_timeout(chunk, WAIT_SLICE) {
                        Ok(()) => break ACK_ACCEPTED,
                        Err(PushError::Closed(_)) => break ACK_CLOSED,
                        Err(PushError::Full(c)) => {
                            chunk = c;
                            if shutdown.load(Ordering::Acquire) {
                                let _ = active.send_copy(ACK_CLOSED);
                                break 'outer;
                            }
                            housekeeping(Instant::now());
                        }
                    }
                }
            }
            Err((code, why)) => {
                tracing::warn!(client = ?active.origin(), "refused a chunk: {why}");
                code
            }
        };
        if let Err(e) = active.send_copy(code) {
            tracing::debug!("acknowledgement not delivered (the actor went away?): {e:?}");
        }
        drop(active);
        ports.wake_clients();
    }
    queue.set_ipc_actors(0);
    tracing::info!(service = name, streamed = copier.streamed_share(), "iceoryx2 chunk intake stopped");
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Actor side: chunk sink
// ---------------------------------------------------------------------------------------------

/// Settings of an actor's iceoryx2 chunk sink.
#[derive(Clone, Debug, PartialEq)]
pub struct IpcSinkConfig {
    /// This actor's id.
    pub actor_id: u64,
    /// This actor's incarnation.
    pub incarnation: u64,
    /// Most unacknowledged chunks (capped by the learner's window).
    pub window: usize,
    /// Largest payload `send` accepts.
    pub max_chunk_bytes: usize,
    /// Initial size of the shared-memory segment per chunk (grows by powers of two).
    pub initial_chunk_bytes: usize,
    /// How a lost learner is looked for again.
    pub reconnect: Reconnect,
    /// How long a waiting `send` spins for an acknowledgement before it sleeps.
    pub spin: Duration,
}

impl Default for IpcSinkConfig {
    fn default() -> Self {
        IpcSinkConfig {
            actor_id: 0,
            incarnation: 0,
            window: 4,
            max_chunk_bytes: DEFAULT_MAX_CHUNK_BYTES,
            initial_chunk_bytes: 1 << 20,
            reconnect: Reconnect::default(),
            spin: Duration::from_micros(50),
        }
    }
}

struct SinkConn {
    pending: VecDeque<(u64, Instant, Pending<u64>)>,
    end: ClientEnd<u64>,
    liveness: Every,
}

/// An actor's [`ChunkSink`] over iceoryx2. Connects lazily and reconnects with backoff after the
/// learner went away.
pub struct IpcChunkSink {
    name: String,
    names: Names,
    config: IpcSinkConfig,
    conn: Option<SinkConn>,
    next_seq: u64,
    latencies: Option<Vec<Duration>>,
    copier: HandoffCopier,
}

impl std::fmt::Debug for IpcChunkSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcChunkSink").field("name", &self.name).field("next_seq", &self.next_seq).finish()
    }
}

impl IpcChunkSink {
    /// A sink for the learner serving `name`; connects on the first `send`.
    pub fn new(name: &str, config: IpcSinkConfig) -> Result<IpcChunkSink, TransportError> {
        Ok(IpcChunkSink {
            name: name.to_string(),
            names: Names::new(name)?,
            config,
            conn: None,
            next_seq: 0,
            latencies: None,
            copier: HandoffCopier::new(),
        })
    }

    /// A sink connected now; `NoPeer` when no learner serves `name`.
    pub fn connect(name: &str, config: IpcSinkConfig) -> Result<IpcChunkSink, TransportError> {
        let mut sink = IpcChunkSink::new(name, config)?;
        sink.conn = Some(sink.open()?);
        Ok(sink)
    }

    /// Whether the sink is connected now.
    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }

    /// The sequence number the next chunk gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Starts (or stops) recording the time from `send` to acknowledgement of every chunk.
    pub fn record_latencies(&mut self, on: bool) {
        self.latencies = on.then(Vec::new);
    }

    /// The send-to-acknowledgement times recorded since the last call.
    pub fn take_latencies(&mut self) -> Vec<Duration> {
        self.latencies.as_mut().map(std::mem::take).unwrap_or_default()
    }

    fn open(&self) -> Result<SinkConn, TransportError> {
        let initial = ENVELOPE_HEADER_LEN + self.config.initial_chunk_bytes.max(1);
        let end = ClientEnd::connect(&self.names.chunks, self.config.window, initial)?;
        Ok(SinkConn { pending: VecDeque::new(), end, liveness: Every::new(LIVENESS_EVERY) })
    }

    fn ensure_connected(&mut self) -> Result<(), TransportError> {
        if self.conn.is_none() {
            let conn =
                self.config.reconnect.retry_blocking(|| self.open(), |e| matches!(e, TransportError::NoPeer(_)))?;
            tracing::info!(service = self.name, "connected to the learner");
            self.conn = Some(conn);
        }
        Ok(())
    }

    /// Drops the connection after a failure and reports the chunks in flight as lost.
    fn disconnect(&mut self, extra_lost: usize) -> TransportError {
        let lost = self.conn.take().map_or(0, |c| c.pending.len()) + extra_lost;
        tracing::warn!(service = self.name, lost, "the learner went away");
        TransportError::Disconnected { addr: format!("ipc:{}", self.name), lost }
    }

    /// Takes every acknowledgement that arrived; with `block`, waits for at least the oldest.
    fn reap(&mut self, block: bool) -> Result<(), TransportError> {
        let spin = self.config.spin;
        let Some(conn) = self.conn.as_mut() else { return Ok(()) };
        let mut waited_for_one = !block;
        loop {
            let Some((seq, sent, pending)) = conn.pending.front() else { return Ok(()) };
            let (seq, sent) = (*seq, *sent);
            match ClientEnd::poll(pending) {
                Ok(Answer::Ready(response)) => {
                    let code = *response.payload();
                    drop(response);
                    conn.pending.pop_front();
                    if let Some(l) = self.latencies.as_mut() {
                        l.push(sent.elapsed());
                    }
                    waited_for_one = true;
                    if code != ACK_ACCEPTED {
                        return Err(TransportError::Refused { seq, reason: ack_reason(code).to_string() });
                    }
                    continue;
                }
                Ok(Answer::Waiting) => {}
                Ok(Answer::Gone) => return Err(self.disconnect(0)),
                Err(e) => {
                    tracing::warn!("iceoryx2 receive of an acknowledgement failed: {e}");
                    return Err(self.disconnect(0));
                }
            }
            if waited_for_one {
                return Ok(());
            }
            if conn.liveness.due(Instant::now()) && conn.end.server_gone() {
                return Err(self.disconnect(0));
            }
            let ready = || pending.has_response() || !pending.is_connected();
            if let Err(e) = conn.end.wait(spin, ready, WAIT_SLICE) {
                tracing::debug!("iceoryx2 listener wait failed: {e}");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
}

impl Drop for IpcChunkSink {
    fn drop(&mut self) {
        tracing::debug!(service = self.name, streamed = self.copier.streamed_share(), "iceoryx2 chunk sink closed");
    }
}

impl ChunkSink for IpcChunkSink {
    fn send(&mut self, weight_version: u64, payload: &[u8]) -> Result<u64, TransportError> {
        if payload.len() > self.config.max_chunk_bytes {
            return Err(TransportError::TooLarge { len: payload.len(), max: self.config.max_chunk_bytes });
        }
        self.ensure_connected()?;
        self.reap(false)?;
        while self.conn.as_ref().is_some_and(|c| c.pending.len() >= c.end.window()) {
            self.reap(true)?;
        }
        let seq = self.next_seq;
        let header = EnvelopeHeader {
            actor_id: self.config.actor_id,
            incarnation: self.config.incarnation,
            seq,
            weight_version,
            byte_len: payload.len() as u64,
        };
        let Some(conn) = self.conn.as_mut() else { return Err(self.disconnect(1)) };
        let mut request =
            conn.end.client.loan_slice_uninit(ENVELOPE_HEADER_LEN + payload.len()).map_err(ice("loan chunk memory"))?;
        let buf = request.payload_mut();
        write_header(buf, &header);
        self.copier.copy(&mut buf[ENVELOPE_HEADER_LEN..], payload);
        // SAFETY: the header and the payload above initialise every byte of the slice.
        let request = unsafe { request.assume_init() };
        let pending = match request.send() {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!("iceoryx2 send of a chunk failed: {e:?}");
                return Err(self.disconnect(1));
            }
        };
        if !conn.end.sent(&pending) {
            return Err(self.disconnect(1));
        }
        conn.pending.push_back((seq, Instant::now(), pending));
        self.next_seq += 1;
        Ok(seq)
    }

    fn flush(&mut self) -> Result<(), TransportError> {
        while self.conn.as_ref().is_some_and(|c| !c.pending.is_empty()) {
            self.reap(true)?;
        }
        Ok(())
    }

    fn in_flight(&self) -> usize {
        self.conn.as_ref().map_or(0, |c| c.pending.len())
    }
}

// ---------------------------------------------------------------------------------------------
// Weights
// ---------------------------------------------------------------------------------------------

/// Settings of the learner's iceoryx2 weight broadcast.
#[derive(Clone, Debug, PartialEq)]
pub struct IpcWeightConfig {
    /// Most actors subscribed at once.
    pub max_actors: usize,
    /// Initial sample size (the segment grows by powers of two for larger weights).
    pub initial_bytes: usize,
    /// How often new subscribers are connected (and given the current weights) between publishes.
    pub refresh: Duration,
}

impl Default for IpcWeightConfig {
    fn default() -> Self {
        IpcWeightConfig { max_actors: 32, initial_bytes: 4 << 20, refresh: Duration::from_millis(50) }
    }
}

fn open_weights(
    node: &Node<Svc>,
    name: &ServiceName,
    max_actors: usize,
) -> Result<PubSubFactory<Svc, [u8], ()>, TransportError> {
    Ok(node
        .service_builder(name)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .max_publishers(2)
        .max_subscribers(max_actors.max(1))
        .max_nodes(max_actors.max(1) + 3)
        .open_or_create()
        .map_err(ice("open the weights service"))?)
}

/// The learner's [`WeightPublisher`] over iceoryx2. A background thread connects subscribers that
/// join between publishes, so they get the current weights without waiting for the next ones.
pub struct IpcWeightPublisher {
    name: String,
    publisher: Arc<Mutex<Publisher<Svc, [u8], ()>>>,
    version: u64,
    copier: HandoffCopier,
    stop: Arc<AtomicBool>,
    refresher: Option<JoinHandle<()>>,
    _factory: PubSubFactory<Svc, [u8], ()>,
    _node: Node<Svc>,
}

impl std::fmt::Debug for IpcWeightPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcWeightPublisher").field("name", &self.name).field("version", &self.version).finish()
    }
}

impl IpcWeightPublisher {
    /// Publishes on `NAME/weights`, starting after version `version` (0 for a fresh learner).
    pub fn create(name: &str, version: u64, config: IpcWeightConfig) -> Result<IpcWeightPublisher, TransportError> {
        let names = Names::new(name)?;
        let node = shm::node()?;
        let factory = open_weights(&node, &names.weights, config.max_actors)?;
        let publisher = factory
            .publisher_builder()
            .max_loaned_samples(1)
            .initial_max_slice_len(WEIGHTS_HEADER_LEN + config.initial_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ice("create the weights publisher (does another learner serve this name?)"))?;
        let publisher = Arc::new(Mutex::new(publisher));
        let stop = Arc::new(AtomicBool::new(false));
        let (p, s, every) = (publisher.clone(), stop.clone(), config.refresh);
        let refresher = std::thread::Builder::new()
            .name("transport-ipc-weights".into())
            .spawn(move || {
                while !s.load(Ordering::Acquire) {
                    std::thread::sleep(every);
                    if let Ok(p) = p.lock()
                        && let Err(e) = p.update_connections()
                    {
                        tracing::debug!("iceoryx2 weights update_connections failed: {e:?}");
                    }
                }
            })
            .map_err(|e| TransportError::Iceoryx(format!("spawn the weights refresher: {e}")))?;
        Ok(IpcWeightPublisher {
            name: name.to_string(),
            publisher,
            version,
            copier: HandoffCopier::new(),
            stop,
            refresher: Some(refresher),
            _factory: factory,
            _node: node,
        })
    }
}

impl Drop for IpcWeightPublisher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.refresher.take() {
            let _ = t.join();
        }
    }
}

impl WeightPublisher for IpcWeightPublisher {
    fn publish(&mut self, version: u64, data: &[u8]) -> Result<(), TransportError> {
        if version <= self.version {
            return Err(TransportError::StaleVersion { version, current: self.version });
        }
        let publisher =
            self.publisher.lock().map_err(|_| TransportError::Iceoryx("weights publisher poisoned".into()))?;
        let mut sample =
            publisher.loan_slice_uninit(WEIGHTS_HEADER_LEN + data.len()).map_err(ice("loan weights memory"))?;
        let buf = sample.payload_mut();
        let mut head = [0u8; WEIGHTS_HEADER_LEN];
        head[0..4].copy_from_slice(&WEIGHTS_MAGIC.to_le_bytes());
        head[8..16].copy_from_slice(&version.to_le_bytes());
        buf[..WEIGHTS_HEADER_LEN].write_copy_of_slice(&head);
        self.copier.copy(&mut buf[WEIGHTS_HEADER_LEN..], data);
        // SAFETY: the header and the data above initialise every byte of the slice.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(ice("publish weights"))?;
        self.version = version;
        Ok(())
    }

    fn version(&self) -> u64 {
        self.version
    }
}

/// Splits a weights sample into its version and data.
pub fn parse_weights(sample: &[u8]) -> Result<(u64, &[u8]), TransportError> {
    if sample.len() < WEIGHTS_HEADER_LEN {
        return Err(TransportError::Malformed(format!("{} bytes cannot hold a weights header", sample.len())));
    }
    let magic = u32::from_le_bytes([sample[0], sample[1], sample[2], sample[3]]);
    if magic != WEIGHTS_MAGIC {
        return Err(TransportError::Malformed(format!("bad weights magic {magic:#010x}")));
    }
    let mut v = [0u8; 8];
    v.copy_from_slice(&sample[8..16]);
    Ok((u64::from_le_bytes(v), &sample[WEIGHTS_HEADER_LEN..]))
}

struct WeightConn {
    subscriber: Subscriber<Svc, [u8], ()>,
    _factory: PubSubFactory<Svc, [u8], ()>,
    _node: Node<Svc>,
}

/// An actor's [`WeightSource`] over iceoryx2. Opens the service lazily (with backoff, without
/// blocking) so an actor may start before its learner.
pub struct IpcWeightSource {
    name: String,
    names: Names,
    version: u64,
    conn: Option<WeightConn>,
    delays: Box<dyn Iterator<Item = Duration> + Send>,
    reconnect: Reconnect,
    next_attempt: Instant,
}

impl std::fmt::Debug for IpcWeightSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcWeightSource").field("name", &self.name).field("version", &self.version).finish()
    }
}

impl IpcWeightSource {
    /// A source for the weights of the learner serving `name`, holding `version` already.
    pub fn new(name: &str, version: u64, reconnect: Reconnect) -> Result<IpcWeightSource, TransportError> {
        let mut source = IpcWeightSource {
            name: name.to_string(),
            names: Names::new(name)?,
            version,
            conn: None,
            delays: Box::new(reconnect.delays()),
            reconnect,
            next_attempt: Instant::now(),
        };
        source.try_open();
        Ok(source)
    }

    /// Whether the weights service is open.
    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }

    fn try_open(&mut self) {
        let attempt = || -> Result<WeightConn, TransportError> {
            let node = shm::node()?;
            let factory =
                node.service_builder(&self.names.weights).publish_subscribe::<[u8]>().open().map_err(|e| match e {
                    PublishSubscribeOpenError::DoesNotExist => TransportError::NoPeer(format!("ipc:{}", self.name)),
                    other => TransportError::Iceoryx(format!("open the weights service: {other:?}")),
                })?;
            let subscriber = factory
                .subscriber_builder()
                .create()
                .map_err(ice("create the weights subscriber (too many actors?)"))?;
            Ok(WeightConn { subscriber, _factory: factory, _node: node })
        };
        match attempt() {
            Ok(c) => {
                self.conn = Some(c);
                self.delays = Box::new(self.reconnect.delays());
            }
            Err(e) => {
                let delay = self.delays.next().unwrap_or(self.reconnect.max_delay);
                tracing::debug!("weights service not open yet ({e}); next try in {delay:?}");
                self.next_attempt = Instant::now() + delay;
            }
        }
    }
}

impl WeightSource for IpcWeightSource {
    fn latest(&mut self) -> Result<Option<Weights>, TransportError> {
        if self.conn.is_none() && Instant::now() >= self.next_attempt {
            self.try_open();
        }
        let Some(conn) = self.conn.as_ref() else { return Ok(None) };
        let mut newest = None;
        loop {
            let sample = match conn.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("iceoryx2 weights receive failed: {e:?}; reopening");
                    self.conn = None;
                    break;
                }
            };
            match parse_weights(sample.payload()) {
                Ok((version, data)) if version > self.version => {
                    newest = Some(Weights { version, data: Bytes::copy_from_slice(data) });
                    self.version = version;
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("skipped a weights sample: {e}"),
            }
        }
        Ok(newest)
    }

    fn version(&self) -> u64 {
        self.version
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn encode(h: &EnvelopeHeader, payload: &[u8]) -> Vec<u8> {
        let mut buf = vec![MaybeUninit::new(0u8); ENVELOPE_HEADER_LEN + payload.len()];
        write_header(&mut buf, h);
        buf[ENVELOPE_HEADER_LEN..].write_copy_of_slice(payload);
        // SAFETY: every element was initialised by `vec!` above.
        buf.into_iter().map(|b| unsafe { b.assume_init() }).collect()
    }

    #[test]
    fn chunk_header_round_trips_and_refuses_bad_input() {
        let h = EnvelopeHeader { actor_id: 7, incarnation: 9, seq: 11, weight_version: 13, byte_len: 5 };
        let bytes = encode(&h, b"hello");
        assert_eq!(&bytes[..4], b"CMCK");
        let (back, payload) = parse_envelope(&bytes, 100).unwrap();
        assert_eq!(back, h);
        assert_eq!(payload, b"hello");
        for cut in 0..bytes.len() {
            assert_eq!(parse_envelope(&bytes[..cut], 100).unwrap_err().0, ACK_MALFORMED, "cut at {cut}");
        }
        let mut bad = bytes.clone();
        bad[0] ^= 1;
        assert_eq!(parse_envelope(&bad, 100).unwrap_err().0, ACK_MALFORMED);
        let mut bad = bytes.clone();
        bad[4] = 9;
        assert_eq!(parse_envelope(&bad, 100).unwrap_err().0, ACK_MALFORMED);
        assert_eq!(parse_envelope(&bytes, 4).unwrap_err().0, ACK_TOO_LARGE);
    }

    #[test]
    fn weights_header_round_trips() {
        let mut s = vec![0u8; WEIGHTS_HEADER_LEN];
        s[..4].copy_from_slice(b"CMWT");
        s[8..16].copy_from_slice(&42u64.to_le_bytes());
        s.extend_from_slice(b"abc");
        assert_eq!(parse_weights(&s).unwrap(), (42, &b"abc"[..]));
        assert!(parse_weights(&s[..10]).is_err());
        s[1] = 0;
        assert!(parse_weights(&s).is_err());
    }
}
