//! The gRPC transport (any host): `cogmap.v1.LearnerService` (proto in
//! `proto/proto/cogmap/v1/learner.proto`).
//!
//! - `PushChunks` (bidirectional): chunks in, one `ChunkAck` out per chunk accepted into the
//!   learner's [`ChunkQueue`]. The server pushes a chunk into the queue (waiting while it is full)
//!   before it acknowledges it; the actor keeps at most `window` chunks unacknowledged, so a full
//!   queue stops the actor (backpressure) and memory stays bounded on both sides. A malformed chunk
//!   ends the stream with `INVALID_ARGUMENT`, an oversized one with `OUT_OF_RANGE`.
//! - `SubscribeWeights` (server stream): the newest weights newer than the actor's version, then
//!   every newer version as published (a slow actor skips intermediate versions).
//! - `Info`: the learner's limits, queue depth and connected actors.
//!
//! Payloads are `bytes::Bytes` on both ends, so the receive side slices them out of tonic's
//! buffer instead of copying. Message limits are raised above tonic's 4 MiB default on both sides.

use std::collections::VecDeque;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use cogmap_proto::v1 as pb;
use cogmap_proto::v1::learner_service_client::LearnerServiceClient;
use cogmap_proto::v1::learner_service_server::{LearnerService, LearnerServiceServer};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Response, Status, Streaming};

use crate::{
    Bytes, ChunkQueue, ChunkSink, ChunkSource, DEFAULT_MAX_CHUNK_BYTES, Envelope, EnvelopeHeader, Reconnect,
    TransportError, WeightPublisher, WeightSource, Weights,
};

/// Room for the fields around a payload in a message limit.
const MESSAGE_OVERHEAD: usize = 4096;
/// Default largest weights message (256 MiB).
pub const DEFAULT_MAX_WEIGHT_BYTES: usize = 256 << 20;

/// Settings of the learner's gRPC service.
#[derive(Clone, Debug, PartialEq)]
pub struct GrpcServerConfig {
    /// Largest chunk payload accepted.
    pub max_chunk_bytes: usize,
    /// Most unacknowledged chunks an actor may keep in flight (advertised by `Info`).
    pub window: u32,
    /// Largest weights sent.
    pub max_weight_bytes: usize,
}

impl Default for GrpcServerConfig {
    fn default() -> Self {
        GrpcServerConfig {
            max_chunk_bytes: DEFAULT_MAX_CHUNK_BYTES,
            window: 4,
            max_weight_bytes: DEFAULT_MAX_WEIGHT_BYTES,
        }
    }
}

/// The learner's [`WeightPublisher`] for gRPC subscribers (a watch channel the `SubscribeWeights`
/// streams follow). Cheap to publish: the bytes are shared by every stream.
#[derive(Debug)]
pub struct GrpcWeightPublisher {
    tx: watch::Sender<Option<Weights>>,
    version: u64,
}

impl GrpcWeightPublisher {
    /// A publisher starting after version `version`.
    pub fn new(version: u64) -> GrpcWeightPublisher {
        GrpcWeightPublisher { tx: watch::channel(None).0, version }
    }

    /// The feed a server started with [`serve_grpc`] streams these weights from.
    pub fn feed(&self) -> WeightFeed {
        WeightFeed(self.tx.subscribe())
    }

    /// Publishes weights already held as `Bytes` (no copy).
    pub fn publish_bytes(&mut self, version: u64, data: Bytes) -> Result<(), TransportError> {
        if version <= self.version {
            return Err(TransportError::StaleVersion { version, current: self.version });
        }
        self.tx.send_replace(Some(Weights { version, data }));
        self.version = version;
        Ok(())
    }
}

impl WeightPublisher for GrpcWeightPublisher {
    fn publish(&mut self, version: u64, data: &[u8]) -> Result<(), TransportError> {
        self.publish_bytes(version, Bytes::copy_from_slice(data))
    }

    fn version(&self) -> u64 {
        self.version
    }
}

/// The learner's weights as a gRPC server follows them (from [`GrpcWeightPublisher::feed`]).
#[derive(Clone, Debug)]
pub struct WeightFeed(watch::Receiver<Option<Weights>>);

struct LearnerGrpc {
    queue: Arc<ChunkQueue>,
    weights: watch::Receiver<Option<Weights>>,
    config: GrpcServerConfig,
    shutdown: watch::Receiver<bool>,
}

/// Resolves once the server's shutdown flag is set (or its sender is gone).
async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|&s| s).await;
}

/// Counts an open chunk stream as a connected actor while it lives.
struct ActorGuard(Arc<ChunkQueue>);

impl Drop for ActorGuard {
    fn drop(&mut self) {
        self.0.grpc_actor_left();
    }
}

/// Checks one chunk message against the stream's actor and the limits.
fn validate(msg: pb::ChunkMessage, max_chunk_bytes: usize, actor: &mut Option<(u64, u64)>) -> Result<Envelope, Status> {
    if msg.payload.len() > max_chunk_bytes {
        return Err(Status::out_of_range(format!(
            "chunk {} has {} bytes, more than the learner's limit of {max_chunk_bytes}",
            msg.seq,
            msg.payload.len()
        )));
    }
    if msg.byte_len != msg.payload.len() as u64 {
        return Err(Status::invalid_argument(format!(
            "chunk {}: byte_len says {} but the payload has {} bytes",
            msg.seq,
            msg.byte_len,
            msg.payload.len()
        )));
    }
    let who = (msg.actor_id, msg.incarnation);
    match actor {
        None => *actor = Some(who),
        Some(a) if *a != who => {
            return Err(Status::invalid_argument(format!(
                "chunk {} is from actor {}/{} on a stream of actor {}/{}",
                msg.seq, who.0, who.1, a.0, a.1
            )));
        }
        Some(_) => {}
    }
    Ok(Envelope {
        header: EnvelopeHeader {
            actor_id: msg.actor_id,
            incarnation: msg.incarnation,
            seq: msg.seq,
            weight_version: msg.weight_version,
            byte_len: msg.byte_len,
        },
        payload: msg.payload,
    })
}

#[tonic::async_trait]
impl LearnerService for LearnerGrpc {
    async fn info(&self, _request: Request<pb::LearnerInfoRequest>) -> Result<Response<pb::LearnerInfo>, Status> {
        let clamp = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        Ok(Response::new(pb::LearnerInfo {
            max_chunk_bytes: self.config.max_chunk_bytes as u64,
            window: self.config.window,
            queue_depth: clamp(self.queue.queue_depth()),
            queue_capacity: clamp(self.queue.queue_capacity()),
            connected_actors: clamp(self.queue.connected_actors()),
            weight_version: self.weights.borrow().as_ref().map_or(0, |w| w.version),
        }))
    }

    type PushChunksStream = ReceiverStream<Result<pb::ChunkAck, Status>>;

    async fn push_chunks(
        &self,
        request: Request<Streaming<pb::ChunkMessage>>,
    ) -> Result<Response<Self::PushChunksStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(self.config.window.max(1) as usize + 1);
        let queue = self.queue.clone();
        let max = self.config.max_chunk_bytes;
        let mut shutdown = self.shutdown.clone();
        queue.grpc_actor_joined();
        let guard = ActorGuard(queue.clone());
        tokio::spawn(async move {
            let _guard = guard;
            let mut actor = None;
            loop {
                let msg = tokio::select! {
                    m = inbound.message() => m,
                    _ = stopped(&mut shutdown) => {
                        let _ = tx.send(Err(Status::unavailable("the learner is shutting down"))).await;
                        break;
                    }
                };
                let msg = match msg {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(status) => {
                        tracing::debug!(?actor, "chunk stream ended: {status}");
                        break;
                    }
                };
                let chunk = match validate(msg, max, &mut actor) {
                    Ok(c) => c,
                    Err(status) => {
                        tracing::warn!(?actor, "refused a chunk: {}", status.message());
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let seq = chunk.header.seq;
                let pushed = tokio::select! {
                    r = queue.push(chunk) => r.is_ok(),
                    _ = stopped(&mut shutdown) => false,
                };
                if !pushed {
                    let _ = tx.send(Err(Status::unavailable("the learner is shutting down"))).await;
                    break;
                }
                if tx.send(Ok(pb::ChunkAck { seq })).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type SubscribeWeightsStream = ReceiverStream<Result<pb::WeightsMessage, Status>>;

    async fn subscribe_weights(
        &self,
        request: Request<pb::SubscribeWeightsRequest>,
    ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let req = request.into_inner();
        let mut have = req.have_version;
        let mut weights = self.weights.clone();
        let mut shutdown = self.shutdown.clone();
        let max = self.config.max_weight_bytes;
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let newest = weights.borrow_and_update().clone();
                if let Some(w) = newest.filter(|w| w.version > have) {
                    have = w.version;
                    let msg = if w.data.len() > max {
                        Err(Status::resource_exhausted(format!(
                            "weights of {} bytes exceed the server's limit of {max}",
                            w.data.len()
                        )))
                    } else {
                        Ok(pb::WeightsMessage { version: w.version, data: w.data })
                    };
                    if tx.send(msg).await.is_err() {
                        break;
                    }
                }
                tokio::select! {
                    r = weights.changed() => if r.is_err() { break },
                    _ = stopped(&mut shutdown) => break,
                }
            }
            tracing::debug!(actor = req.actor_id, "weights stream ended");
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// Serves `cogmap.v1.LearnerService` on `listener` until `shutdown` resolves: chunks go into
/// `queue`, weights from the publisher `weights` was taken from. Open streams end when
/// `shutdown` resolves.
pub async fn serve_grpc(
    listener: tokio::net::TcpListener,
    queue: Arc<ChunkQueue>,
    weights: WeightFeed,
    config: GrpcServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), TransportError> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let service = LearnerGrpc { queue, weights: weights.0, config: config.clone(), shutdown: stop_rx };
    let service = LearnerServiceServer::new(service)
        .max_decoding_message_size(config.max_chunk_bytes.saturating_add(MESSAGE_OVERHEAD))
        .max_encoding_message_size(config.max_weight_bytes.saturating_add(MESSAGE_OVERHEAD));
    let shutdown = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    // `serve_with_incoming*` ignores the builder's TCP settings, so TCP_NODELAY is set on the
    // incoming stream: without it Nagle holds each small acknowledgement back until the peer's
    // delayed ACK (~40 ms), which stalls the actor's window.
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        .initial_stream_window_size(Some(32 << 20))
        .initial_connection_window_size(Some(64 << 20))
        .max_frame_size(Some(1 << 20))
        .add_service(service)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| TransportError::Grpc(format!("server: {e}")))
}

// ---------------------------------------------------------------------------------------------
// Actor side
// ---------------------------------------------------------------------------------------------

/// Settings of an actor's gRPC chunk sink.
#[derive(Clone, Debug, PartialEq)]
pub struct GrpcSinkConfig {
    /// This actor's id.
    pub actor_id: u64,
    /// This actor's incarnation.
    pub incarnation: u64,
    /// Most unacknowledged chunks (capped by the learner's advertised window).
    pub window: usize,
    /// Largest payload `send` accepts (capped by the learner's advertised limit).
    pub max_chunk_bytes: usize,
    /// Time allowed to establish a connection.
    pub connect_timeout: Duration,
    /// How a lost learner is looked for again.
    pub reconnect: Reconnect,
}

impl Default for GrpcSinkConfig {
    fn default() -> Self {
        GrpcSinkConfig {
            actor_id: 0,
            incarnation: 0,
            window: 4,
            max_chunk_bytes: DEFAULT_MAX_CHUNK_BYTES,
            connect_timeout: Duration::from_secs(5),
            reconnect: Reconnect::default(),
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, TransportError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("transport-grpc")
        .enable_all()
        .build()
        .map_err(|e| TransportError::Grpc(format!("start the runtime: {e}")))
}

async fn channel(addr: &str, connect_timeout: Duration) -> Result<Channel, TransportError> {
    let uri = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
    Endpoint::from_shared(uri)
        .map_err(|e| TransportError::Grpc(format!("invalid address {addr:?}: {e}")))?
        .connect_timeout(connect_timeout)
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(32 << 20))
        .initial_connection_window_size(Some(64 << 20))
        .max_frame_size(Some(1 << 20))
        .connect()
        .await
        .map_err(|e| TransportError::NoPeer(format!("{addr}: {e}")))
}

#[derive(Default)]
struct AckState {
    acked: VecDeque<u64>,
    /// How the ack stream ended: cleanly (`Ok`) or with a status.
    end: Option<Result<(), Status>>,
}

#[derive(Default)]
struct Acks {
    state: Mutex<AckState>,
    cv: Condvar,
}

struct GrpcConn {
    tx: mpsc::Sender<pb::ChunkMessage>,
    acks: Arc<Acks>,
    pending: VecDeque<(u64, Instant)>,
    window: usize,
    max_chunk_bytes: usize,
    reader: tokio::task::JoinHandle<()>,
}

impl Drop for GrpcConn {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// An actor's [`ChunkSink`] over gRPC. It drives a private one-thread tokio runtime; use it from
/// a plain thread, not from async code.
pub struct GrpcChunkSink {
    addr: String,
    config: GrpcSinkConfig,
    conn: Option<GrpcConn>,
    next_seq: u64,
    latencies: Option<Vec<Duration>>,
    rt: tokio::runtime::Runtime,
}

impl std::fmt::Debug for GrpcChunkSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcChunkSink").field("addr", &self.addr).field("next_seq", &self.next_seq).finish()
    }
}

impl GrpcChunkSink {
    /// A sink for the learner at `addr` (`host:port` or `http://host:port`); connects on the
    /// first `send`.
    pub fn new(addr: &str, config: GrpcSinkConfig) -> Result<GrpcChunkSink, TransportError> {
        Ok(GrpcChunkSink { addr: addr.to_string(), config, conn: None, next_seq: 0, latencies: None, rt: runtime()? })
    }

    /// A sink connected now; `NoPeer` when nothing answers at `addr`.
    pub fn connect(addr: &str, config: GrpcSinkConfig) -> Result<GrpcChunkSink, TransportError> {
        let mut sink = GrpcChunkSink::new(addr, config)?;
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

    fn open(&self) -> Result<GrpcConn, TransportError> {
        let addr = self.addr.clone();
        let config = self.config.clone();
        self.rt.block_on(async move {
            let channel = channel(&addr, config.connect_timeout).await?;
            let mut client = LearnerServiceClient::new(channel)
                .max_encoding_message_size(config.max_chunk_bytes.saturating_add(MESSAGE_OVERHEAD))
                .max_decoding_message_size(1 << 20);
            let info = client.info(pb::LearnerInfoRequest {}).await.map_err(|s| match s.code() {
                Code::Unavailable => TransportError::NoPeer(format!("{addr}: {}", s.message())),
                _ => TransportError::Grpc(format!("Info: {s}")),
            })?;
            let info = info.into_inner();
            let window = config.window.clamp(1, (info.window as usize).max(1));
            let max_chunk_bytes =
                config.max_chunk_bytes.min(usize::try_from(info.max_chunk_bytes).unwrap_or(usize::MAX));
            let (tx, rx) = mpsc::channel(window);
            let response = client.push_chunks(ReceiverStream::new(rx)).await.map_err(|s| match s.code() {
                Code::Unavailable => TransportError::NoPeer(format!("{addr}: {}", s.message())),
                _ => TransportError::Grpc(format!("PushChunks: {s}")),
            })?;
            let mut acks_in = response.into_inner();
            let acks = Arc::new(Acks::default());
            let shared = acks.clone();
            let reader = tokio::spawn(async move {
                let end = loop {
                    match acks_in.message().await {
                        Ok(Some(ack)) => {
                            if let Ok(mut s) = shared.state.lock() {
                                s.acked.push_back(ack.seq);
                            }
                            shared.cv.notify_all();
                        }
                        Ok(None) => break Ok(()),
                        Err(status) => break Err(status),
                    }
                };
                if let Ok(mut s) = shared.state.lock() {
                    s.end = Some(end);
                }
                shared.cv.notify_all();
            });
            Ok(GrpcConn { tx, acks, pending: VecDeque::new(), window, max_chunk_bytes, reader })
        })
    }

    fn ensure_connected(&mut self) -> Result<(), TransportError> {
        if self.conn.is_none() {
            let conn =
                self.config.reconnect.retry_blocking(|| self.open(), |e| matches!(e, TransportError::NoPeer(_)))?;
            tracing::info!(addr = self.addr, "connected to the learner");
            self.conn = Some(conn);
        }
        Ok(())
    }

    fn disconnect(&mut self, extra_lost: usize) -> TransportError {
        let lost = self.conn.take().map_or(0, |c| c.pending.len()) + extra_lost;
        tracing::warn!(addr = self.addr, lost, "the learner went away");
        TransportError::Disconnected { addr: self.addr.clone(), lost }
    }

    /// Takes the acknowledgements that arrived and waits while more than `max_pending` chunks are
    /// unacknowledged.
    fn reap(&mut self, max_pending: usize) -> Result<(), TransportError> {
        let Some(conn) = self.conn.as_mut() else { return Ok(()) };
        let acks = conn.acks.clone();
        let mut state = acks.state.lock().map_err(|_| TransportError::Grpc("ack state poisoned".into()))?;
        loop {
            while let Some(seq) = state.acked.pop_front() {
                if let Some(pos) = conn.pending.iter().position(|(s, _)| *s == seq) {
                    let (_, sent) = conn.pending.remove(pos).unwrap_or((seq, Instant::now()));
                    if let Some(l) = self.latencies.as_mut() {
                        l.push(sent.elapsed());
                    }
                }
            }
            if let Some(end) = state.end.take() {
                drop(state);
                let refused = conn.pending.front().map(|(s, _)| *s);
                return Err(match end {
                    Err(s)
                        if matches!(s.code(), Code::InvalidArgument | Code::OutOfRange | Code::ResourceExhausted) =>
                    {
                        let seq = refused.unwrap_or(0);
                        self.conn = None;
                        TransportError::Refused { seq, reason: format!("{:?}: {}", s.code(), s.message()) }
                    }
                    _ => self.disconnect(0),
                });
            }
            if conn.pending.len() <= max_pending {
                return Ok(());
            }
            state = acks
                .cv
                .wait_timeout(state, Duration::from_millis(100))
                .map_err(|_| TransportError::Grpc("ack state poisoned".into()))?
                .0;
        }
    }

    fn send_message(&mut self, weight_version: u64, payload: Bytes) -> Result<u64, TransportError> {
        if payload.len() > self.config.max_chunk_bytes {
            return Err(TransportError::TooLarge { len: payload.len(), max: self.config.max_chunk_bytes });
        }
        self.ensure_connected()?;
        let (window, max) = self.conn.as_ref().map_or((1, 0), |c| (c.window, c.max_chunk_bytes));
        if payload.len() > max {
            return Err(TransportError::TooLarge { len: payload.len(), max });
        }
        self.reap(window - 1)?;
        let seq = self.next_seq;
        let msg = pb::ChunkMessage {
            actor_id: self.config.actor_id,
            incarnation: self.config.incarnation,
            seq,
            weight_version,
            byte_len: payload.len() as u64,
            payload,
        };
        let Some(conn) = self.conn.as_mut() else { return Err(self.disconnect(1)) };
        if conn.tx.blocking_send(msg).is_err() {
            return Err(self.disconnect(1));
        }
        conn.pending.push_back((seq, Instant::now()));
        self.next_seq += 1;
        Ok(seq)
    }
}

impl ChunkSink for GrpcChunkSink {
    fn send(&mut self, weight_version: u64, payload: &[u8]) -> Result<u64, TransportError> {
        if payload.len() > self.config.max_chunk_bytes {
            return Err(TransportError::TooLarge { len: payload.len(), max: self.config.max_chunk_bytes });
        }
        self.send_message(weight_version, Bytes::copy_from_slice(payload))
    }

    fn send_bytes(&mut self, weight_version: u64, payload: Bytes) -> Result<u64, TransportError> {
        self.send_message(weight_version, payload)
    }

    fn flush(&mut self) -> Result<(), TransportError> {
        self.reap(0)
    }

    fn in_flight(&self) -> usize {
        self.conn.as_ref().map_or(0, |c| c.pending.len())
    }
}

/// An actor's [`WeightSource`] over gRPC: a background task keeps a `SubscribeWeights` stream
/// open (reconnecting with backoff) and holds the newest weights for `latest`.
pub struct GrpcWeightSource {
    version: u64,
    newest: Arc<Mutex<Option<Weights>>>,
    connected: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<()>,
    _rt: tokio::runtime::Runtime,
}

impl std::fmt::Debug for GrpcWeightSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcWeightSource").field("version", &self.version).finish()
    }
}

impl GrpcWeightSource {
    /// Follows the weights of the learner at `addr`, holding `version` already. `max_weight_bytes`
    /// bounds the weights message accepted.
    pub fn new(
        addr: &str,
        actor_id: u64,
        version: u64,
        reconnect: Reconnect,
        max_weight_bytes: usize,
    ) -> Result<GrpcWeightSource, TransportError> {
        let rt = runtime()?;
        let newest = Arc::new(Mutex::new(None::<Weights>));
        let connected = Arc::new(AtomicBool::new(false));
        let (addr, slot, live) = (addr.to_string(), newest.clone(), connected.clone());
        let task = rt.spawn(async move {
            let mut have = version;
            let mut delays = reconnect.delays();
            loop {
                match subscribe(&addr, actor_id, have, max_weight_bytes).await {
                    Ok(mut stream) => {
                        live.store(true, Ordering::Release);
                        delays = reconnect.delays();
                        loop {
                            match stream.message().await {
                                Ok(Some(w)) if w.version > have => {
                                    have = w.version;
                                    if let Ok(mut s) = slot.lock() {
                                        *s = Some(Weights { version: w.version, data: w.data });
                                    }
                                }
                                Ok(Some(_)) => {}
                                Ok(None) => break,
                                Err(s) => {
                                    tracing::debug!("weights stream from {addr} failed: {s}");
                                    break;
                                }
                            }
                        }
                        live.store(false, Ordering::Release);
                    }
                    Err(e) => tracing::debug!("weights subscription to {addr} failed: {e}"),
                }
                tokio::time::sleep(delays.next().unwrap_or(reconnect.max_delay)).await;
            }
        });
        Ok(GrpcWeightSource { version, newest, connected, task, _rt: rt })
    }

    /// Whether the weights stream is open now.
    pub fn is_connected(&self) -> bool {
        self.connected.load(Ordering::Acquire)
    }
}

async fn subscribe(
    addr: &str,
    actor_id: u64,
    have_version: u64,
    max_weight_bytes: usize,
) -> Result<Streaming<pb::WeightsMessage>, TransportError> {
    let channel = channel(addr, Duration::from_secs(5)).await?;
    let mut client =
        LearnerServiceClient::new(channel).max_decoding_message_size(max_weight_bytes.saturating_add(MESSAGE_OVERHEAD));
    let response = client
        .subscribe_weights(pb::SubscribeWeightsRequest { have_version, actor_id })
        .await
        .map_err(|s| TransportError::Grpc(format!("SubscribeWeights: {s}")))?;
    Ok(response.into_inner())
}

impl Drop for GrpcWeightSource {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl WeightSource for GrpcWeightSource {
    fn latest(&mut self) -> Result<Option<Weights>, TransportError> {
        let mut slot = self.newest.lock().map_err(|_| TransportError::Grpc("weights slot poisoned".into()))?;
        match slot.take() {
            Some(w) if w.version > self.version => {
                self.version = w.version;
                Ok(Some(w))
            }
            _ => Ok(None),
        }
    }

    fn version(&self) -> u64 {
        self.version
    }
}
