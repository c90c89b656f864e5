//! The channels between actors and the learner: trajectory chunks from actors to the learner,
//! versioned weights from the learner to the actors, over iceoryx2 shared memory (same host,
//! [`ipc`]) and tonic gRPC (any host, [`grpc`]).
//!
//! Payloads are opaque bytes here (`cogmap_rollout` encodes trajectories and weights). A chunk
//! travels as an [`Envelope`]: the encoded bytes and an [`EnvelopeHeader`] (actor id, incarnation,
//! sequence number, weight version, byte length), which is the transport's bookkeeping and not the
//! trajectory's own `cogmap_rollout::ChunkHeader`. Weights carry a monotonically increasing version.
//!
//! Each role sees a transport through one trait, so its logic is tested without a network:
//! - [`ChunkSink`] (actor): blocking `send`, a bounded window of unacknowledged chunks; a chunk is
//!   delivered whole or reported lost, never partially.
//! - [`ChunkSource`] (learner): the bounded [`ChunkQueue`] every transport feeds; a full queue
//!   stops acknowledging, so the actors' windows fill and their `send` waits (backpressure).
//! - [`WeightPublisher`] (learner) and [`WeightSource`] (actor): newest-wins broadcast; the actor
//!   side never blocks and never goes back to an older version.
//!
//! The actor-side types are blocking (the actor loop runs on a plain thread); the gRPC ones drive
//! their own small tokio runtime and must not be used from inside an async context.

pub mod bench;
pub mod grpc;
pub mod ipc;
pub mod pool;
mod queue;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub use pool::BufferPool;
pub use prost::bytes::Bytes;
pub use queue::ChunkQueue;

/// The two ways between an actor and a learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Transport {
    /// iceoryx2 shared memory (this host).
    Ipc,
    /// gRPC over TCP (any host).
    Grpc,
}

impl Transport {
    /// The transport's name in figures, configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Ipc => "ipc",
            Transport::Grpc => "grpc",
        }
    }
}

/// Bytes of the envelope header in the iceoryx2 wire layout (see [`ipc`]).
pub const ENVELOPE_HEADER_LEN: usize = 48;

/// Default largest chunk payload (64 MiB).
pub const DEFAULT_MAX_CHUNK_BYTES: usize = 64 << 20;

/// Who sent a chunk, in which order, and against which weights it was produced.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct EnvelopeHeader {
    /// The actor that produced the chunk.
    pub actor_id: u64,
    /// The actor's incarnation (a restarted actor gets a new one).
    pub incarnation: u64,
    /// Sequence number within this incarnation, from 0, one per `send`.
    pub seq: u64,
    /// Weight version of the behaviour policy.
    pub weight_version: u64,
    /// Bytes of the payload.
    pub byte_len: u64,
}

/// One encoded trajectory chunk as the learner receives it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Envelope {
    /// Origin and size.
    pub header: EnvelopeHeader,
    /// The encoded trajectory (opaque to this crate).
    pub payload: Bytes,
}

/// One set of weights.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Weights {
    /// Monotonically increasing version (0 is "none").
    pub version: u64,
    /// The encoded weights (opaque to this crate).
    pub data: Bytes,
}

/// Why a channel operation failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// No learner is serving the service or address (never started, or gone for longer than the
    /// reconnect budget).
    #[error("no learner at {0}")]
    NoPeer(String),
    /// The peer went away; `lost` chunks sent but not acknowledged may not have arrived. The next
    /// `send` reconnects.
    #[error("the learner at {addr} went away; {lost} unacknowledged chunk(s) may be lost")]
    Disconnected {
        /// The service name or address.
        addr: String,
        /// Chunks in flight when the connection was lost.
        lost: usize,
    },
    /// A chunk larger than the limit was not sent.
    #[error("a chunk of {len} bytes exceeds the limit of {max} bytes")]
    TooLarge {
        /// The chunk's payload length.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The learner refused a chunk (malformed or oversized); when returned from `send`, the chunk
    /// of that call was not sent either.
    #[error("the learner refused chunk {seq}: {reason}")]
    Refused {
        /// Sequence number of the refused chunk.
        seq: u64,
        /// What the learner said.
        reason: String,
    },
    /// Weights with a version not newer than the current one were not published.
    #[error("weight version {version} is not newer than the current version {current}")]
    StaleVersion {
        /// The version offered.
        version: u64,
        /// The newest version published so far.
        current: u64,
    },
    /// Bytes that do not follow the wire layout (a version mismatch or a bug).
    #[error("malformed message: {0}")]
    Malformed(String),
    /// The service name is not a valid iceoryx2 service name.
    #[error("invalid iceoryx2 service name {0:?}")]
    InvalidName(String),
    /// The local end was shut down.
    #[error("the channel is closed")]
    Closed,
    /// iceoryx2 itself failed.
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    /// The gRPC transport or runtime failed.
    #[error("gRPC: {0}")]
    Grpc(String),
}

impl From<cogmap_shm::ShmError> for TransportError {
    fn from(e: cogmap_shm::ShmError) -> Self {
        use cogmap_shm::ShmError;
        match e {
            ShmError::InvalidName(name) => TransportError::InvalidName(name),
            ShmError::NoServer(name) => TransportError::NoPeer(format!("ipc:{name}")),
            ShmError::Iceoryx(m) => TransportError::Iceoryx(m),
        }
    }
}

/// The actor's end of the chunk channel.
pub trait ChunkSink {
    /// Sends one chunk produced with weights `weight_version` and returns its sequence number.
    /// Blocks while the window of unacknowledged chunks is full (the learner's queue is full or the
    /// learner is slow), and reconnects first if the connection was lost. `Ok` means the chunk is
    /// in flight; its acknowledgement is awaited by later calls or by [`ChunkSink::flush`].
    fn send(&mut self, weight_version: u64, payload: &[u8]) -> Result<u64, TransportError>;

    /// `send` for a payload that is already `Bytes` (gRPC sends it without a copy).
    fn send_bytes(&mut self, weight_version: u64, payload: Bytes) -> Result<u64, TransportError> {
        self.send(weight_version, &payload)
    }

    /// Waits until every chunk sent so far is acknowledged.
    fn flush(&mut self) -> Result<(), TransportError>;

    /// Chunks sent and not yet acknowledged.
    fn in_flight(&self) -> usize;
}

/// The learner's end of the chunk channel: a bounded queue fed by any number of actors.
pub trait ChunkSource {
    /// The next chunk, waiting at most `timeout`; `Ok(None)` when none arrived in time,
    /// `Err(Closed)` once the queue is closed and empty.
    fn recv_timeout(&self, timeout: Duration) -> Result<Option<Envelope>, TransportError>;
    /// The next chunk if one is waiting.
    fn try_recv(&self) -> Option<Envelope>;
    /// Chunks waiting.
    fn queue_depth(&self) -> usize;
    /// Most chunks the queue holds before the actors are slowed down.
    fn queue_capacity(&self) -> usize;
    /// Actors connected now, over every transport.
    fn connected_actors(&self) -> usize;
}

/// The learner's end of the weight broadcast.
pub trait WeightPublisher {
    /// Publishes weights `version` (must be newer than every earlier one).
    fn publish(&mut self, version: u64, data: &[u8]) -> Result<(), TransportError>;
    /// The newest version published (0 before the first).
    fn version(&self) -> u64;
}

/// The actor's end of the weight broadcast.
pub trait WeightSource {
    /// The newest weights that arrived, if newer than [`WeightSource::version`]; never blocks.
    /// A transport that lost its connection tries to reconnect here (with backoff, without
    /// waiting).
    fn latest(&mut self) -> Result<Option<Weights>, TransportError>;
    /// The version of the newest weights handed out (or the starting version).
    fn version(&self) -> u64;
}

/// Reconnection schedule of the actor-side transports (exponential backoff, `backon`).
#[derive(Clone, Debug, PartialEq)]
pub struct Reconnect {
    /// First delay between attempts.
    pub min_delay: Duration,
    /// Longest delay between attempts.
    pub max_delay: Duration,
    /// How long a blocking `send` keeps trying before it gives up with `NoPeer`.
    pub give_up_after: Duration,
}

impl Default for Reconnect {
    fn default() -> Self {
        Reconnect {
            min_delay: Duration::from_millis(20),
            max_delay: Duration::from_secs(2),
            give_up_after: Duration::from_secs(60),
        }
    }
}

impl Reconnect {
    /// The delays between attempts.
    pub fn delays(&self) -> impl Iterator<Item = Duration> + use<> {
        use backon::BackoffBuilder;
        backon::ExponentialBuilder::default()
            .with_min_delay(self.min_delay)
            .with_max_delay(self.max_delay)
            .without_max_times()
            .build()
    }

    /// Runs `attempt` until it succeeds (`Ok(Some)`), fails with an error `retry` does not accept
    /// or a retryable one once `deadline` passed (that error), or `stop` is set (`Ok(None)`).
    /// Sleeps the backoff delays between attempts (never past `deadline`), waking early for
    /// `stop`. Every reconnection loop (the transports', the actor's env-servers') is this one.
    pub fn retry_until<T, E: std::fmt::Display>(
        &self,
        deadline: Option<Instant>,
        stop: Option<&AtomicBool>,
        mut attempt: impl FnMut() -> Result<T, E>,
        retry: impl Fn(&E) -> bool,
    ) -> Result<Option<T>, E> {
        let mut delays = self.delays();
        loop {
            if stop.is_some_and(|s| s.load(Ordering::Acquire)) {
                return Ok(None);
            }
            match attempt() {
                Ok(v) => return Ok(Some(v)),
                Err(e) if retry(&e) => {
                    let now = Instant::now();
                    if deadline.is_some_and(|d| now >= d) {
                        return Err(e);
                    }
                    let delay = delays.next().unwrap_or(self.max_delay);
                    let delay = deadline.map_or(delay, |d| delay.min(d - now));
                    tracing::debug!("retry in {delay:?}: {e}");
                    match stop {
                        Some(stop) => sleep_unless(stop, delay),
                        None => std::thread::sleep(delay),
                    }
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Runs `attempt` until it succeeds, fails with an error `retry` does not accept, or
    /// `give_up_after` passed (then the last error).
    pub fn retry_blocking<T>(
        &self,
        attempt: impl FnMut() -> Result<T, TransportError>,
        retry: impl Fn(&TransportError) -> bool,
    ) -> Result<T, TransportError> {
        let deadline = Instant::now() + self.give_up_after;
        // without a stop flag the loop ends only with a value or an error
        self.retry_until(Some(deadline), None, attempt, retry)?.ok_or(TransportError::Closed)
    }
}

/// Sleeps `total` in short steps, returning early once `stop` is set.
pub fn sleep_unless(stop: &AtomicBool, total: Duration) {
    let step = Duration::from_millis(20);
    let mut left = total;
    while !left.is_zero() && !stop.load(Ordering::Acquire) {
        let d = left.min(step);
        std::thread::sleep(d);
        left -= d;
    }
}

/// Percentile `p` (0..=100) of `sorted` (ascending), nearest rank; `None` when empty.
pub fn percentile(sorted: &[Duration], p: f64) -> Option<Duration> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}
