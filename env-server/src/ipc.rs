//! The iceoryx2 shared-memory transport of the EnvService, for clients on the same host.
//!
//! # Services
//! A server started with `serve_ipc(NAME, ..)` opens three iceoryx2 services, one
//! [`cogmap_shm::ipc`] endpoint (this module adds the requests, the response layout and the
//! sessions):
//! - `NAME`: request-response, `[u8]` requests and `[u8]` responses, exactly one server. A request
//!   is one op byte and a protobuf message: op 1 a `cogmap.v1.SessionRequest` (create / step /
//!   reset / close: small control messages), op 2 a `cogmap.v1.InfoRequest`. Responses use the
//!   little-endian layout below, written by the server straight into the loaned shared-memory
//!   response, so a batch of observations is never copied into an intermediate buffer on the
//!   server and is parsed in place on the client (`IpcEnvClient::step_with` borrows the sample;
//!   `step_into` copies into reused buffers; `step_blocking` and the `EnvClient` impl allocate).
//!   The response segment starts at `IpcServerConfig::initial_response_bytes` per sample and grows
//!   by powers of two; a reply larger than `max_response_bytes` becomes a ResourceExhausted error.
//! - `NAME/wake-server` (event): a client notifies after sending a request, so the idle server
//!   sleeps in `Listener::timed_wait` instead of polling.
//! - `NAME/wake-clients` (event): the server notifies after every response; a waiting client
//!   sleeps on it (every client wakes, checks its own pending response and sleeps again).
//!
//! Request-response (see [`cogmap_shm::ipc`] for why) tells the server when a client went away,
//! which freeing a vanished client's environments needs. A wake-up costs some 10-50 us against the
//! milliseconds a batch of 16 environments takes to render, so the server sleeps between requests
//! instead of polling (which would burn a core the renderer needs).
//!
//! # Sessions and cleanup
//! Every client port is one session: on its first request the server takes a fresh owner id from
//! the pool (`EnvPool::new_owner`) and creates that client's environments for it. The server frees
//! an owner's environments when the client port leaves the service's client list (the client was
//! dropped, or its process died and iceoryx2's dead-node cleanup, run by the server on every
//! housekeeping tick, removed it), and closes environments idle for longer than the lease.
//!
//! # Response layout (version 1, all integers and floats little-endian)
//! ```text
//! response header, 16 bytes
//!   0  u32  magic 0x50494D43 ("CMIP")
//!   4  u16  layout version (1)
//!   6  u8   kind: 1 observations, 2 closed, 3 error, 4 info
//!   7  u8   code: 0 ok, 1 not found, 2 invalid argument, 3 resource exhausted, 4 internal
//!   8  u32  count: observations (kind 1), environments closed (kind 2), message bytes (kind 3),
//!           protobuf bytes (kind 4)
//!   12 u32  reserved (0)
//! kind 3: `count` bytes of UTF-8 error message follow.
//! kind 4: `count` bytes of a protobuf `cogmap.v1.ServerInfo` follow.
//! kind 1: `count` records follow, each a 96-byte record header and then its payloads:
//!   0  u64  env_id            8  u64  episode
//!   16 u32  step              20 f32  reward
//!   24 u32  flags (bit 0 done, bit 1 success, bit 2 collision)
//!   28 u32  target class id   32 u32  target_pixels
//!   36 u32  min_steps         40 u32  episode_min_steps
//!   44 i32  agent x           48 i32  agent y          52 u32 agent heading
//!   56 u32  width             60 u32  height           64 u32 map_size
//!   68 u32  rgb bytes         72 u32  depth bytes (4 per f32 value)
//!   76 u32  semantic bytes    80 u32  free_space_map bytes
//!   84 u32  semantic_maps bytes                        88 u32 target_mask bytes
//!   92 u32  reserved (0)
//!   then rgb, depth (f32 LE), semantic, free_space_map, semantic_maps, target_mask, back to back.
//! ```

use std::mem::MaybeUninit;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cogmap_proto::v1 as pb;
use cogmap_shm::ipc::{self as shm, Answer, ClientEnd, ClientSlots, Every, Limits, ServerEnd, ShmError, Svc, ice};
use cogmap_shm::{HandoffCopier, Parts};
use iceoryx2::prelude::AllocationStrategy;
use iceoryx2::response::Response;
use prost::Message;

use crate::client::{ClientError, EnvClient, ServiceInfo};
use crate::grpc::{
    episode_from_proto, episode_to_proto, house_from_proto, house_to_proto, spec_from_proto, spec_to_proto,
};
use crate::pool::{EnvPool, HouseSource, ObsSpec, Observation, PoolError};
use cogmap_sim::category::{Category, class_name, num_classes};
use cogmap_sim::episode::EpisodeConfig;
use cogmap_sim::nav::State;

/// Magic number at the start of every response ("CMIP" read as a little-endian u32).
pub const MAGIC: u32 = u32::from_le_bytes(*b"CMIP");
/// Version of the response layout.
pub const LAYOUT_VERSION: u16 = 1;
/// Bytes of the response header.
pub const RESPONSE_HEADER_LEN: usize = 16;
/// Bytes of the header of one observation record.
pub const RECORD_HEADER_LEN: usize = 96;

const KIND_OBSERVATIONS: u8 = 1;
const KIND_CLOSED: u8 = 2;
const KIND_ERROR: u8 = 3;
const KIND_INFO: u8 = 4;

const OP_SESSION: u8 = 1;
const OP_INFO: u8 = 2;

const FLAG_DONE: u32 = 1;
const FLAG_SUCCESS: u32 = 2;
const FLAG_COLLISION: u32 = 4;

/// How long a blocked client or an idle server sleeps at most before it rechecks its state.
const WAIT_SLICE: Duration = Duration::from_millis(50);
/// How often a waiting client checks whether the server still exists.
const LIVENESS_EVERY: Duration = Duration::from_secs(1);

/// The status of an IPC response, mirroring the gRPC status codes the service uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorCode {
    /// An unknown environment id.
    NotFound,
    /// A malformed request (bad action, length mismatch, bad house, ...).
    InvalidArgument,
    /// A server limit was hit (too many environments, a response too large for shared memory).
    ResourceExhausted,
    /// The server failed on a valid request.
    Internal,
}

impl ErrorCode {
    fn to_wire(self) -> u8 {
        match self {
            ErrorCode::NotFound => 1,
            ErrorCode::InvalidArgument => 2,
            ErrorCode::ResourceExhausted => 3,
            ErrorCode::Internal => 4,
        }
    }

    fn from_wire(v: u8) -> Option<ErrorCode> {
        match v {
            1 => Some(ErrorCode::NotFound),
            2 => Some(ErrorCode::InvalidArgument),
            3 => Some(ErrorCode::ResourceExhausted),
            4 => Some(ErrorCode::Internal),
            _ => None,
        }
    }

    /// The code a pool error is answered with.
    pub fn of(err: &PoolError) -> ErrorCode {
        match err {
            PoolError::NotFound(_) => ErrorCode::NotFound,
            PoolError::InvalidArgument(_) => ErrorCode::InvalidArgument,
            PoolError::ResourceExhausted(_) => ErrorCode::ResourceExhausted,
            PoolError::Env(_) => ErrorCode::Internal,
        }
    }
}

/// Why an IPC call failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// No server is serving this service name (never started, or it stopped).
    #[error("no cogmap env-server is serving iceoryx2 service {0:?} on this host")]
    NoServer(String),
    /// The service name is not a valid iceoryx2 service name.
    #[error("invalid iceoryx2 service name {0:?}")]
    InvalidName(String),
    /// The server answered with an error status.
    #[error("{code:?}: {message}")]
    Remote {
        /// The status.
        code: ErrorCode,
        /// What went wrong.
        message: String,
    },
    /// The server went away before it answered.
    #[error("the env-server of iceoryx2 service {0:?} went away before it answered")]
    ServerGone(String),
    /// No answer within the client's timeout.
    #[error("no answer from the env-server within {0:?}")]
    Timeout(Duration),
    /// A response did not follow the layout (a version mismatch or a bug).
    #[error("malformed IPC response: {0}")]
    Protocol(String),
    /// iceoryx2 itself failed (creating a node, port or service, loaning or sending memory).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
}

impl From<ShmError> for IpcError {
    fn from(e: ShmError) -> Self {
        match e {
            ShmError::InvalidName(name) => IpcError::InvalidName(name),
            ShmError::NoServer(name) => IpcError::NoServer(name),
            ShmError::Iceoryx(m) => IpcError::Iceoryx(m),
        }
    }
}

/// The iceoryx2 endpoint behind one EnvService name: `NAME`, `NAME/wake-server`,
/// `NAME/wake-clients`.
fn names(name: &str) -> Result<shm::Names, IpcError> {
    Ok(shm::Names::new(name, name, "wake-server", "wake-clients")?)
}

// ---------------------------------------------------------------------------------------------
// Layout: encoding into (uninitialised) shared memory
// ---------------------------------------------------------------------------------------------

/// What the server answers one request with, before it is written into shared memory.
#[derive(Debug)]
enum Reply {
    Observations(Vec<Observation>),
    /// Observations of freshly created environments (encoded like `Observations`).
    Created(Vec<Observation>),
    Closed(usize),
    Error(ErrorCode, String),
    Info(Vec<u8>),
}

fn record_len(obs: &Observation) -> usize {
    RECORD_HEADER_LEN
        + obs.rgb.len()
        + obs.depth.len() * 4
        + obs.semantic.len()
        + obs.free_space_map.len()
        + obs.semantic_maps.len()
        + obs.target_mask.len()
}

impl Reply {
    /// Bytes of the encoded reply.
    fn encoded_len(&self) -> usize {
        RESPONSE_HEADER_LEN
            + match self {
                Reply::Observations(obs) | Reply::Created(obs) => obs.iter().map(record_len).sum(),
                Reply::Closed(_) => 0,
                Reply::Error(_, message) => message.len(),
                Reply::Info(bytes) => bytes.len(),
            }
    }

    /// Checks that every count and payload length fits its u32 field.
    fn check_fields(&self) -> Result<(), String> {
        let fits = |n: usize, what: &str| {
            u32::try_from(n).map(|_| ()).map_err(|_| format!("{what} of {n} does not fit the IPC layout"))
        };
        match self {
            Reply::Observations(obs) | Reply::Created(obs) => {
                fits(obs.len(), "a batch")?;
                for o in obs {
                    fits(o.rgb.len(), "rgb bytes")?;
                    fits(o.depth.len().saturating_mul(4), "depth bytes")?;
                    fits(o.semantic.len(), "semantic bytes")?;
                    fits(o.free_space_map.len(), "free-space map bytes")?;
                    fits(o.semantic_maps.len(), "semantic map bytes")?;
                    fits(o.target_mask.len(), "target mask bytes")?;
                }
                Ok(())
            }
            Reply::Closed(n) => fits(*n, "a closed count"),
            Reply::Error(_, m) => fits(m.len(), "an error message"),
            Reply::Info(b) => fits(b.len(), "a server info"),
        }
    }

    /// Writes the reply into `out`, which must be exactly `encoded_len()` bytes long; every byte
    /// of `out` is initialised afterwards.
    fn encode(&self, out: &mut [MaybeUninit<u8>], copier: &mut HandoffCopier) {
        let total = out.len();
        let mut w = Writer { out, pos: 0, parts: copier.parts(total) };
        let (kind, code, count) = match self {
            Reply::Observations(obs) | Reply::Created(obs) => (KIND_OBSERVATIONS, 0, obs.len()),
            Reply::Closed(n) => (KIND_CLOSED, 0, *n),
            Reply::Error(code, message) => (KIND_ERROR, code.to_wire(), message.len()),
            Reply::Info(bytes) => (KIND_INFO, 0, bytes.len()),
        };
        w.u32(MAGIC);
        w.bytes(&LAYOUT_VERSION.to_le_bytes());
        w.bytes(&[kind, code]);
        w.u32(count as u32);
        w.u32(0);
        match self {
            Reply::Observations(obs) | Reply::Created(obs) => obs.iter().for_each(|o| encode_record(&mut w, o)),
            Reply::Closed(_) => {}
            Reply::Error(_, message) => w.bytes(message.as_bytes()),
            Reply::Info(bytes) => w.bytes(bytes),
        }
        w.finish();
    }
}

fn encode_record(w: &mut Writer<'_, '_>, o: &Observation) {
    let flags = (if o.done { FLAG_DONE } else { 0 })
        | (if o.success { FLAG_SUCCESS } else { 0 })
        | (if o.collision { FLAG_COLLISION } else { 0 });
    w.u64(o.env_id);
    w.u64(o.episode);
    w.u32(o.step);
    w.bytes(&o.reward.to_le_bytes());
    w.u32(flags);
    w.u32(u32::from(o.target.class_id()));
    w.u32(o.target_pixels);
    w.u32(o.min_steps);
    w.u32(o.episode_min_steps);
    w.bytes(&o.agent.x.to_le_bytes());
    w.bytes(&o.agent.y.to_le_bytes());
    w.u32(u32::from(o.agent.heading));
    w.u32(o.width);
    w.u32(o.height);
    w.u32(o.map_size);
    w.u32(o.rgb.len() as u32);
    w.u32((o.depth.len() * 4) as u32);
    w.u32(o.semantic.len() as u32);
    w.u32(o.free_space_map.len() as u32);
    w.u32(o.semantic_maps.len() as u32);
    w.u32(o.target_mask.len() as u32);
    w.u32(0);
    w.bytes(&o.rgb);
    w.f32s(&o.depth);
    w.bytes(&o.semantic);
    w.bytes(&o.free_space_map);
    w.bytes(&o.semantic_maps);
    w.bytes(&o.target_mask);
}

/// Sequential writer into uninitialised memory; the response is one hand-off copy in parts.
struct Writer<'a, 'c> {
    out: &'a mut [MaybeUninit<u8>],
    pos: usize,
    parts: Parts<'c>,
}

impl Writer<'_, '_> {
    fn bytes(&mut self, b: &[u8]) {
        let end = self.pos + b.len();
        self.parts.copy(&mut self.out[self.pos..end], b);
        self.pos = end;
    }

    fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    fn f32s(&mut self, values: &[f32]) {
        #[cfg(target_endian = "little")]
        {
            // SAFETY: f32 has no padding and every byte of it is initialised; u8 needs no alignment.
            let bytes = unsafe { std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), size_of_val(values)) };
            self.bytes(bytes);
        }
        #[cfg(not(target_endian = "little"))]
        {
            let end = self.pos + values.len() * 4;
            for (dst, v) in self.out[self.pos..end].chunks_exact_mut(4).zip(values) {
                dst.write_copy_of_slice(&v.to_le_bytes());
            }
            self.pos = end;
        }
    }

    /// Zero-fills whatever is left (nothing, when the length was computed right), so that the
    /// whole buffer is initialised whatever happens.
    fn finish(self) {
        debug_assert_eq!(self.pos, self.out.len(), "IPC response length mismatch");
        for b in &mut self.out[self.pos..] {
            b.write(0);
        }
        self.parts.finish();
    }
}

// ---------------------------------------------------------------------------------------------
// Layout: decoding (borrowing from the shared-memory response)
// ---------------------------------------------------------------------------------------------

/// One observation read in place from a shared-memory response (the payloads borrow the sample).
#[derive(Clone, Debug, PartialEq)]
pub struct ObservationView<'a> {
    /// The environment.
    pub env_id: u64,
    /// Episode counter of the environment.
    pub episode: u64,
    /// Steps taken in this episode.
    pub step: u32,
    /// Reward of the step.
    pub reward: f32,
    /// The step ended the episode.
    pub done: bool,
    /// The step reached a goal.
    pub success: bool,
    /// The step's move was blocked.
    pub collision: bool,
    /// The episode's target category.
    pub target: Category,
    /// Target pixels in the front view.
    pub target_pixels: u32,
    /// Oracle distance from this state to the nearest goal state.
    pub min_steps: u32,
    /// Oracle distance from this episode's start.
    pub episode_min_steps: u32,
    /// The agent's state.
    pub agent: State,
    /// View width.
    pub width: u32,
    /// View height.
    pub height: u32,
    /// Cells per side of the maps.
    pub map_size: u32,
    /// RGB of the 4 views.
    pub rgb: &'a [u8],
    /// Depth of the 4 views as little-endian f32 bytes (not aligned; see `depth()`).
    pub depth_le: &'a [u8],
    /// Class ids of the 4 views.
    pub semantic: &'a [u8],
    /// Free-space map.
    pub free_space_map: &'a [u8],
    /// Semantic maps at the 3 scales.
    pub semantic_maps: &'a [u8],
    /// Front-view target mask.
    pub target_mask: &'a [u8],
}

impl ObservationView<'_> {
    /// The depth values in metres.
    pub fn depth(&self) -> impl ExactSizeIterator<Item = f32> + '_ {
        self.depth_le.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// Overwrites `out` with this observation, reusing its buffers (no allocation once they are
    /// large enough).
    pub fn copy_into(&self, out: &mut Observation) {
        fn refill(dst: &mut Vec<u8>, src: &[u8]) {
            dst.clear();
            dst.extend_from_slice(src);
        }
        out.env_id = self.env_id;
        out.episode = self.episode;
        out.step = self.step;
        out.reward = self.reward;
        out.done = self.done;
        out.success = self.success;
        out.collision = self.collision;
        out.target = self.target;
        out.target_pixels = self.target_pixels;
        out.min_steps = self.min_steps;
        out.episode_min_steps = self.episode_min_steps;
        out.agent = self.agent;
        out.width = self.width;
        out.height = self.height;
        out.map_size = self.map_size;
        refill(&mut out.rgb, self.rgb);
        out.depth.clear();
        out.depth.extend(self.depth());
        refill(&mut out.semantic, self.semantic);
        refill(&mut out.free_space_map, self.free_space_map);
        refill(&mut out.semantic_maps, self.semantic_maps);
        refill(&mut out.target_mask, self.target_mask);
    }

    /// An owned copy.
    pub fn to_observation(&self) -> Observation {
        Observation {
            env_id: self.env_id,
            episode: self.episode,
            step: self.step,
            reward: self.reward,
            done: self.done,
            success: self.success,
            collision: self.collision,
            target: self.target,
            target_pixels: self.target_pixels,
            min_steps: self.min_steps,
            episode_min_steps: self.episode_min_steps,
            agent: self.agent,
            width: self.width,
            height: self.height,
            rgb: self.rgb.to_vec(),
            depth: self.depth().collect(),
            semantic: self.semantic.to_vec(),
            free_space_map: self.free_space_map.to_vec(),
            semantic_maps: self.semantic_maps.to_vec(),
            target_mask: self.target_mask.to_vec(),
            map_size: self.map_size,
        }
    }
}

/// A decoded response.
#[derive(Debug)]
enum Decoded<'a> {
    Observations(Vec<ObservationView<'a>>),
    Closed(u32),
    Error(ErrorCode, String),
    Info(&'a [u8]),
}

/// Bounds-checked sequential reader.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], IpcError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len()).ok_or_else(|| {
            IpcError::Protocol(format!(
                "needs {n} bytes at offset {} but the response has {}",
                self.pos,
                self.buf.len()
            ))
        })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], IpcError> {
        let mut a = [0; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, IpcError> {
        Ok(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Result<u16, IpcError> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    fn u32(&mut self) -> Result<u32, IpcError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn i32(&mut self) -> Result<i32, IpcError> {
        Ok(i32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64, IpcError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn f32(&mut self) -> Result<f32, IpcError> {
        Ok(f32::from_le_bytes(self.array()?))
    }
}

fn decode(buf: &[u8]) -> Result<Decoded<'_>, IpcError> {
    let mut r = Reader { buf, pos: 0 };
    let magic = r.u32()?;
    if magic != MAGIC {
        return Err(IpcError::Protocol(format!("bad magic {magic:#010x}")));
    }
    let version = r.u16()?;
    if version != LAYOUT_VERSION {
        return Err(IpcError::Protocol(format!("layout version {version}, expected {LAYOUT_VERSION}")));
    }
    let kind = r.u8()?;
    let code = r.u8()?;
    let count = r.u32()?;
    let _reserved = r.u32()?;
    let decoded = match kind {
        KIND_OBSERVATIONS => {
            // every record needs at least its header, so `count` cannot make us allocate much
            let max = (buf.len() - RESPONSE_HEADER_LEN) / RECORD_HEADER_LEN;
            if count as usize > max {
                return Err(IpcError::Protocol(format!("{count} records cannot fit {} bytes", buf.len())));
            }
            let views = (0..count).map(|_| decode_record(&mut r)).collect::<Result<Vec<_>, _>>()?;
            Decoded::Observations(views)
        }
        KIND_CLOSED => Decoded::Closed(count),
        KIND_ERROR => {
            let code =
                ErrorCode::from_wire(code).ok_or_else(|| IpcError::Protocol(format!("unknown error code {code}")))?;
            let message = String::from_utf8_lossy(r.take(count as usize)?).into_owned();
            Decoded::Error(code, message)
        }
        KIND_INFO => Decoded::Info(r.take(count as usize)?),
        other => return Err(IpcError::Protocol(format!("unknown response kind {other}"))),
    };
    if r.pos != buf.len() {
        return Err(IpcError::Protocol(format!("{} trailing bytes", buf.len() - r.pos)));
    }
    Ok(decoded)
}

fn decode_record<'a>(r: &mut Reader<'a>) -> Result<ObservationView<'a>, IpcError> {
    let env_id = r.u64()?;
    let episode = r.u64()?;
    let step = r.u32()?;
    let reward = r.f32()?;
    let flags = r.u32()?;
    let class = r.u32()?;
    let target = u8::try_from(class)
        .ok()
        .and_then(Category::from_class_id)
        .ok_or_else(|| IpcError::Protocol(format!("env {env_id}: unknown target class {class}")))?;
    let target_pixels = r.u32()?;
    let min_steps = r.u32()?;
    let episode_min_steps = r.u32()?;
    let x = r.i32()?;
    let y = r.i32()?;
    let heading = r.u32()?;
    if heading >= 4 {
        return Err(IpcError::Protocol(format!("env {env_id}: heading {heading} out of range")));
    }
    let width = r.u32()?;
    let height = r.u32()?;
    let map_size = r.u32()?;
    let mut lens = [0usize; 6];
    for l in &mut lens {
        *l = r.u32()? as usize;
    }
    let _reserved = r.u32()?;
    if lens[1] % 4 != 0 {
        return Err(IpcError::Protocol(format!("env {env_id}: {} depth bytes, not a multiple of 4", lens[1])));
    }
    Ok(ObservationView {
        env_id,
        episode,
        step,
        reward,
        done: flags & FLAG_DONE != 0,
        success: flags & FLAG_SUCCESS != 0,
        collision: flags & FLAG_COLLISION != 0,
        target,
        target_pixels,
        min_steps,
        episode_min_steps,
        agent: State { x, y, heading: heading as u8 },
        width,
        height,
        map_size,
        rgb: r.take(lens[0])?,
        depth_le: r.take(lens[1])?,
        semantic: r.take(lens[2])?,
        free_space_map: r.take(lens[3])?,
        semantic_maps: r.take(lens[4])?,
        target_mask: r.take(lens[5])?,
    })
}

// ---------------------------------------------------------------------------------------------
// Server
// ---------------------------------------------------------------------------------------------

/// Limits and timings of an IPC server.
#[derive(Clone, Debug, PartialEq)]
pub struct IpcServerConfig {
    /// Most clients connected at once.
    pub max_clients: usize,
    /// Environments not stepped, reset or created for this long are closed.
    pub lease: Duration,
    /// Largest response in bytes; a batch that would need more is refused with ResourceExhausted.
    pub max_response_bytes: usize,
    /// Initial size hint of a response sample (the segment grows by powers of two beyond it).
    pub initial_response_bytes: usize,
    /// How often the server looks for vanished clients and expired leases.
    pub housekeeping: Duration,
}

impl Default for IpcServerConfig {
    fn default() -> Self {
        IpcServerConfig {
            max_clients: 16,
            lease: Duration::from_secs(600),
            max_response_bytes: 512 << 20,
            // 16 environments of 4 views at 64x64 with RGB, depth and semantics
            initial_response_bytes: RESPONSE_HEADER_LEN + 16 * (RECORD_HEADER_LEN + 4 * 64 * 64 * 8),
            housekeeping: Duration::from_millis(250),
        }
    }
}

/// Serves `pool` over iceoryx2 under `service_name` until `shutdown` is set (run it on a
/// dedicated thread); see the module docs for the protocol. Returns an error only when the
/// services cannot be set up (e.g. another server already serves the name).
pub fn serve_ipc(service_name: &str, pool: Arc<EnvPool>, shutdown: Arc<AtomicBool>) -> Result<(), IpcError> {
    serve_ipc_with(service_name, pool, shutdown, &IpcServerConfig::default())
}

/// `serve_ipc` with explicit limits.
pub fn serve_ipc_with(
    service_name: &str,
    pool: Arc<EnvPool>,
    shutdown: Arc<AtomicBool>,
    config: &IpcServerConfig,
) -> Result<(), IpcError> {
    let names = names(service_name)?;
    let limits = Limits { max_clients: config.max_clients, requests_per_client: 1 };
    let initial = config.initial_response_bytes.max(RESPONSE_HEADER_LEN + 1024);
    let ports = ServerEnd::<[u8]>::open(&names, limits, |port| {
        port.initial_max_slice_len(initial).allocation_strategy(AllocationStrategy::PowerOfTwo)
    })?;
    tracing::info!(service = service_name, "iceoryx2 env service ready");

    let mut state = ServerState {
        pool,
        owners: ClientSlots::default(),
        config: config.clone(),
        service_name: service_name.to_string(),
        copier: HandoffCopier::new(),
    };
    let mut next_housekeeping = Instant::now() + config.housekeeping;
    while !shutdown.load(Ordering::Acquire) {
        let served = state.serve_pending(&ports);
        if Instant::now() >= next_housekeeping {
            state.housekeeping(&ports);
            next_housekeeping = Instant::now() + config.housekeeping;
        }
        if served == 0 {
            let wait = config.housekeeping.clamp(Duration::from_millis(1), WAIT_SLICE);
            ports.wait(Duration::ZERO, || ports.server.has_requests().unwrap_or(false), wait);
        }
    }
    // the environments of IPC sessions are unreachable without the server
    for owner in state.owners.values() {
        state.pool.close_owner(*owner);
    }
    tracing::info!(service = service_name, "iceoryx2 env service stopped");
    Ok(())
}

struct ServerState {
    pool: Arc<EnvPool>,
    /// The pool owner of each client port seen.
    owners: ClientSlots<u64>,
    config: IpcServerConfig,
    service_name: String,
    /// Writes the responses (observation batches are megabytes into memory the client read last).
    copier: HandoffCopier,
}

impl ServerState {
    /// Answers every request waiting now; returns how many.
    fn serve_pending(&mut self, ports: &ServerEnd<[u8]>) -> usize {
        let mut served = 0;
        loop {
            let active = match ports.server.receive() {
                Ok(Some(active)) => active,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("iceoryx2 receive failed: {e:?}");
                    break;
                }
            };
            served += 1;
            let pool = &self.pool;
            let owner = *self.owners.get_or_insert_with(active.origin(), || pool.new_owner());
            // a bug in the simulator must not take the server down with it
            let reply = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                handle(&self.pool, &self.service_name, owner, active.payload())
            }))
            .unwrap_or_else(|panic| {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                tracing::error!("the environment server panicked on a request: {what}");
                Reply::Error(ErrorCode::Internal, format!("the server failed on this request: {what}"))
            });
            // environments whose creation the client never learns of would only wait for the lease
            let created: Vec<u64> = match &reply {
                Reply::Created(obs) => obs.iter().map(|o| o.env_id).collect(),
                _ => Vec::new(),
            };
            let delivered = send_reply(&active, reply, self.config.max_response_bytes, &mut self.copier)
                .unwrap_or_else(|e| {
                    tracing::warn!("iceoryx2 response to a client failed: {e}");
                    false
                });
            if !delivered && !created.is_empty() {
                self.pool.close(&created);
            }
            drop(active);
            ports.wake_clients();
        }
        served
    }

    /// Frees the environments of clients that went away and of expired leases.
    fn housekeeping(&mut self, ports: &ServerEnd<[u8]>) {
        let pool = &self.pool;
        self.owners.release_gone(ports, |owner| {
            let closed = pool.close_owner(owner);
            tracing::info!(owner, closed, "iceoryx2 client went away; its environments are closed");
        });
        for owner in self.owners.values() {
            let closed = pool.close_idle(*owner, self.config.lease);
            if closed > 0 {
                tracing::info!(owner, closed, "closed environments whose lease expired");
            }
        }
    }
}

/// Decodes and runs one request.
fn handle(pool: &EnvPool, service_name: &str, owner: u64, payload: &[u8]) -> Reply {
    match payload.split_first() {
        Some((&OP_SESSION, body)) => handle_session(pool, owner, body),
        Some((&OP_INFO, _)) => Reply::Info(server_info(pool, service_name).encode_to_vec()),
        Some((op, _)) => Reply::Error(ErrorCode::InvalidArgument, format!("unknown request op {op}")),
        None => Reply::Error(ErrorCode::InvalidArgument, "empty request".into()),
    }
}

fn server_info(pool: &EnvPool, service_name: &str) -> pb::ServerInfo {
    pb::ServerInfo {
        max_envs: u32::try_from(pool.config().max_envs).unwrap_or(u32::MAX),
        active_envs: u32::try_from(pool.active()).unwrap_or(u32::MAX),
        num_classes: num_classes() as u32,
        class_names: (0..num_classes()).map(|c| class_name(c as u8).to_string()).collect(),
        ipc_service: service_name.to_string(),
        threads: rayon::current_num_threads() as u32,
        version: env!("CARGO_PKG_VERSION").to_string(),
    }
}

fn handle_session(pool: &EnvPool, owner: u64, body: &[u8]) -> Reply {
    use pb::session_request::Request;
    let request = match pb::SessionRequest::decode(body) {
        Ok(pb::SessionRequest { request: Some(r) }) => r,
        Ok(_) => return Reply::Error(ErrorCode::InvalidArgument, "empty session request".into()),
        Err(e) => return Reply::Error(ErrorCode::InvalidArgument, format!("undecodable session request: {e}")),
    };
    let result = match request {
        Request::Create(c) => create(pool, owner, &c).map(Reply::Created),
        Request::Step(s) => pool.step(&s.env_ids, &s.actions).map(Reply::Observations),
        Request::Reset(r) => pool.reset(&r.env_ids).map(Reply::Observations),
        Request::Close(c) => Ok(Reply::Closed(pool.close(&c.env_ids))),
    };
    result.unwrap_or_else(|e| Reply::Error(ErrorCode::of(&e), e.to_string()))
}

fn create(pool: &EnvPool, owner: u64, req: &pb::CreateEnvsRequest) -> Result<Vec<Observation>, PoolError> {
    let houses = req.houses.iter().map(house_from_proto).collect::<Result<Vec<_>, _>>()?;
    let spec = spec_from_proto(req.observation.as_ref());
    let episode = episode_from_proto(req.episode.as_ref())?;
    pool.create(owner, houses, spec, episode, req.seed)
}

/// Writes `reply` straight into a loaned response sample and sends it. A reply too large for
/// the limit, or one the shared memory cannot hold, goes out as an error response instead.
/// Returns whether `reply` itself (not an error in its place) was sent.
fn send_reply(
    active: &iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>,
    reply: Reply,
    max_bytes: usize,
    copier: &mut HandoffCopier,
) -> Result<bool, String> {
    let len = reply.encoded_len();
    let reply = match reply.check_fields() {
        Err(e) => Reply::Error(ErrorCode::ResourceExhausted, e),
        Ok(()) if len > max_bytes => Reply::Error(
            ErrorCode::ResourceExhausted,
            format!("a response of {len} bytes exceeds the IPC limit of {max_bytes} bytes; use smaller batches"),
        ),
        Ok(()) => reply,
    };
    let is_error = matches!(reply, Reply::Error(..));
    match write_and_send(active, &reply, copier) {
        Ok(()) => Ok(!is_error),
        Err(e) if !is_error => {
            let fallback = Reply::Error(
                ErrorCode::ResourceExhausted,
                format!("unable to deliver a response of {len} bytes through shared memory: {e}"),
            );
            write_and_send(active, &fallback, copier).map(|()| false)
        }
        Err(e) => Err(e),
    }
}

fn write_and_send(
    active: &iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>,
    reply: &Reply,
    copier: &mut HandoffCopier,
) -> Result<(), String> {
    let len = reply.encoded_len();
    let mut sample = active.loan_slice_uninit(len).map_err(|e| format!("loan of {len} bytes: {e:?}"))?;
    reply.encode(sample.payload_mut(), copier);
    // SAFETY: `Reply::encode` initialises every byte of the slice (`Writer::finish`).
    let sample = unsafe { sample.assume_init() };
    sample.send().map_err(|e| format!("send: {e:?}"))
}

// ---------------------------------------------------------------------------------------------
// Client
// ---------------------------------------------------------------------------------------------

/// Options of an IPC client.
#[derive(Clone, Debug, PartialEq)]
pub struct IpcClientOptions {
    /// Longest wait for one answer (creating many houses takes a while).
    pub timeout: Duration,
}

impl Default for IpcClientOptions {
    fn default() -> Self {
        IpcClientOptions { timeout: Duration::from_secs(300) }
    }
}

/// A blocking EnvService client over iceoryx2 shared memory (same host only). One request at a
/// time; `Send`, so it can be moved to a worker thread. Dropping it ends its session: the server
/// closes the environments it created.
pub struct IpcEnvClient {
    name: String,
    options: IpcClientOptions,
    end: ClientEnd<[u8]>,
    buf: Vec<u8>,
}

impl std::fmt::Debug for IpcEnvClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcEnvClient").field("service", &self.name).finish()
    }
}

impl IpcEnvClient {
    /// Connects to the server serving `service_name`; `IpcError::NoServer` when there is none.
    pub fn connect(service_name: &str) -> Result<IpcEnvClient, IpcError> {
        IpcEnvClient::connect_with(service_name, IpcClientOptions::default())
    }

    /// `connect` with explicit options.
    pub fn connect_with(service_name: &str, options: IpcClientOptions) -> Result<IpcEnvClient, IpcError> {
        let end = ClientEnd::connect(&names(service_name)?, 1, 4096)?;
        Ok(IpcEnvClient { name: service_name.to_string(), options, end, buf: Vec::new() })
    }

    /// The service name this client is connected to.
    pub fn service_name(&self) -> &str {
        &self.name
    }

    /// Creates one environment per house and returns their first observations (blocking).
    pub fn create_blocking(
        &mut self,
        houses: &[HouseSource],
        spec: &ObsSpec,
        episode: &EpisodeConfig,
        seed: u64,
    ) -> Result<Vec<Observation>, IpcError> {
        let request = pb::CreateEnvsRequest {
            houses: houses.iter().map(house_to_proto).collect(),
            observation: Some(spec_to_proto(spec)),
            episode: Some(episode_to_proto(episode)),
            seed,
        };
        self.create_proto_blocking(request)
    }

    /// `create_blocking` with the request in its wire form.
    pub fn create_proto_blocking(&mut self, request: pb::CreateEnvsRequest) -> Result<Vec<Observation>, IpcError> {
        let n = request.houses.len();
        let obs = self.observations(pb::session_request::Request::Create(request))?;
        expect_count(obs, n)
    }

    /// Steps `ids[k]` with `actions[k]` and returns the observations in request order (blocking).
    pub fn step_blocking(&mut self, ids: &[u64], actions: &[u32]) -> Result<Vec<Observation>, IpcError> {
        let obs = self.step_with(ids, actions, |views| views.iter().map(ObservationView::to_observation).collect())?;
        expect_count(obs, ids.len())
    }

    /// Steps like `step_blocking`, but overwrites `out` (resized to the batch) reusing its
    /// buffers: the cheapest way to get owned observations every step.
    pub fn step_into(&mut self, ids: &[u64], actions: &[u32], out: &mut Vec<Observation>) -> Result<(), IpcError> {
        self.step_with(ids, actions, |views| {
            out.truncate(views.len());
            for (k, view) in views.iter().enumerate() {
                match out.get_mut(k) {
                    Some(slot) => view.copy_into(slot),
                    None => out.push(view.to_observation()),
                }
            }
        })?;
        if out.len() == ids.len() {
            Ok(())
        } else {
            Err(IpcError::Protocol(format!("{} observations for {} environments", out.len(), ids.len())))
        }
    }

    /// Steps like `step_blocking`, but hands `f` the observations read in place from shared
    /// memory (no copy of the payloads) and returns what `f` returns.
    pub fn step_with<R>(
        &mut self,
        ids: &[u64],
        actions: &[u32],
        f: impl FnOnce(&[ObservationView<'_>]) -> R,
    ) -> Result<R, IpcError> {
        let request = pb::StepRequest { env_ids: ids.to_vec(), actions: actions.to_vec() };
        self.views_with(pb::session_request::Request::Step(request), f)
    }

    /// Starts a new episode in each environment and returns the first observations (blocking).
    pub fn reset_blocking(&mut self, ids: &[u64]) -> Result<Vec<Observation>, IpcError> {
        let obs = self.observations(pb::session_request::Request::Reset(pb::ResetRequest { env_ids: ids.to_vec() }))?;
        expect_count(obs, ids.len())
    }

    /// Closes environments (unknown ids are skipped); returns how many were closed (blocking).
    pub fn close_blocking(&mut self, ids: &[u64]) -> Result<usize, IpcError> {
        let request = pb::session_request::Request::Close(pb::CloseEnvsRequest { env_ids: ids.to_vec() });
        let response = self.call(OP_SESSION, |buf| pb::SessionRequest { request: Some(request) }.encode(buf))?;
        match decode(response.payload())? {
            Decoded::Closed(n) => Ok(n as usize),
            Decoded::Error(code, message) => Err(IpcError::Remote { code, message }),
            _ => Err(IpcError::Protocol("not a close count in answer to a close".into())),
        }
    }

    /// Server limits and counts (blocking).
    pub fn info_blocking(&mut self) -> Result<pb::ServerInfo, IpcError> {
        let response = self.call(OP_INFO, |buf| pb::InfoRequest {}.encode(buf))?;
        match decode(response.payload())? {
            Decoded::Info(bytes) => {
                pb::ServerInfo::decode(bytes).map_err(|e| IpcError::Protocol(format!("server info: {e}")))
            }
            Decoded::Error(code, message) => Err(IpcError::Remote { code, message }),
            _ => Err(IpcError::Protocol("not a server info in answer to an info request".into())),
        }
    }

    fn observations(&mut self, request: pb::session_request::Request) -> Result<Vec<Observation>, IpcError> {
        self.views_with(request, |views| views.iter().map(ObservationView::to_observation).collect())
    }

    fn views_with<R>(
        &mut self,
        request: pb::session_request::Request,
        f: impl FnOnce(&[ObservationView<'_>]) -> R,
    ) -> Result<R, IpcError> {
        let response = self.call(OP_SESSION, |buf| pb::SessionRequest { request: Some(request) }.encode(buf))?;
        match decode(response.payload())? {
            Decoded::Observations(views) => Ok(f(&views)),
            Decoded::Error(code, message) => Err(IpcError::Remote { code, message }),
            _ => Err(IpcError::Protocol("no observations in answer to a batch request".into())),
        }
    }

    /// Sends one request and blocks until its response arrives, the server goes away or the
    /// timeout passes.
    fn call(
        &mut self,
        op: u8,
        body: impl FnOnce(&mut Vec<u8>) -> Result<(), prost::EncodeError>,
    ) -> Result<Response<Svc, [u8], ()>, IpcError> {
        self.buf.clear();
        self.buf.push(op);
        body(&mut self.buf).map_err(|e| IpcError::Protocol(format!("encode request: {e}")))?;
        let sample = self.end.client.loan_slice_uninit(self.buf.len()).map_err(ice("loan request memory"))?;
        let pending = sample.write_from_slice(&self.buf).send().map_err(ice("send the request"))?;
        if !self.end.sent(&pending) {
            return Err(IpcError::ServerGone(self.name.clone()));
        }
        let start = Instant::now();
        let mut liveness = Every::new(LIVENESS_EVERY);
        loop {
            match ClientEnd::poll(&pending)? {
                Answer::Ready(response) => return Ok(response),
                Answer::Gone => return Err(IpcError::ServerGone(self.name.clone())),
                Answer::Waiting => {}
            }
            let now = Instant::now();
            let elapsed = now - start;
            if elapsed >= self.options.timeout {
                return Err(IpcError::Timeout(self.options.timeout));
            }
            if liveness.due(now) && self.end.server_gone() {
                return Err(IpcError::ServerGone(self.name.clone()));
            }
            let wait = (self.options.timeout - elapsed).min(WAIT_SLICE);
            self.end.wait(Duration::ZERO, || false, wait)?;
        }
    }
}

fn expect_count(obs: Vec<Observation>, expected: usize) -> Result<Vec<Observation>, IpcError> {
    if obs.len() == expected {
        Ok(obs)
    } else {
        Err(IpcError::Protocol(format!("{} observations for {expected} environments", obs.len())))
    }
}

impl From<IpcError> for ClientError {
    fn from(e: IpcError) -> Self {
        use tonic::Code;
        let text = e.to_string();
        match e {
            IpcError::NoServer(name) | IpcError::InvalidName(name) => {
                ClientError::Connect { addr: format!("ipc:{name}"), message: text }
            }
            IpcError::Remote { code, message } => {
                let code = match code {
                    ErrorCode::NotFound => Code::NotFound,
                    ErrorCode::InvalidArgument => Code::InvalidArgument,
                    ErrorCode::ResourceExhausted => Code::ResourceExhausted,
                    ErrorCode::Internal => Code::Internal,
                };
                ClientError::Status { code, message }
            }
            IpcError::Timeout(t) => {
                ClientError::Status { code: Code::DeadlineExceeded, message: format!("no answer within {t:?}") }
            }
            IpcError::ServerGone(_) | IpcError::Iceoryx(_) => ClientError::Disconnected(text),
            IpcError::Protocol(m) => ClientError::Protocol(m),
        }
    }
}

/// Runs a blocking client call from async code: on a multi-threaded tokio runtime the worker
/// hands its other tasks away first (`block_in_place`); elsewhere the call simply blocks.
fn run_blocking<T>(f: impl FnOnce() -> T) -> T {
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => tokio::task::block_in_place(f),
        _ => f(),
    }
}

impl EnvClient for IpcEnvClient {
    async fn create(
        &mut self,
        houses: Vec<HouseSource>,
        spec: ObsSpec,
        episode: EpisodeConfig,
        seed: u64,
    ) -> Result<Vec<Observation>, ClientError> {
        Ok(run_blocking(|| self.create_blocking(&houses, &spec, &episode, seed))?)
    }

    async fn step(&mut self, ids: &[u64], actions: &[u32]) -> Result<Vec<Observation>, ClientError> {
        Ok(run_blocking(|| self.step_blocking(ids, actions))?)
    }

    async fn reset(&mut self, ids: &[u64]) -> Result<Vec<Observation>, ClientError> {
        Ok(run_blocking(|| self.reset_blocking(ids))?)
    }

    async fn close(&mut self, ids: &[u64]) -> Result<usize, ClientError> {
        Ok(run_blocking(|| self.close_blocking(ids))?)
    }

    async fn info(&mut self) -> Result<ServiceInfo, ClientError> {
        Ok(run_blocking(|| self.info_blocking())?.into())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn sample_obs(env_id: u64, views: bool) -> Observation {
        let n = if views { 4 * 8 * 6 } else { 0 };
        Observation {
            env_id,
            episode: 7 + env_id,
            step: 3,
            reward: 0.125,
            done: env_id.is_multiple_of(2),
            success: env_id.is_multiple_of(3),
            collision: true,
            target: Category::ALL[(env_id as usize) % Category::ALL.len()],
            target_pixels: 11,
            min_steps: 12,
            episode_min_steps: 13,
            agent: State { x: -4, y: 9, heading: 3 },
            width: 8,
            height: 6,
            rgb: (0..n * 3).map(|i| (i * 7 % 251) as u8).collect(),
            depth: (0..n).map(|i| i as f32 * 0.01 - 1.5).collect(),
            semantic: (0..n).map(|i| (i % 40) as u8).collect(),
            free_space_map: vec![1, 0, 1, 1],
            semantic_maps: (0..24).map(|i| (i % 2) as u8).collect(),
            target_mask: if views { (0..48).map(|i| (i % 5 == 0) as u8).collect() } else { Vec::new() },
            map_size: 2,
        }
    }

    /// Encodes into a buffer pre-filled with a marker, so a byte the encoder skips would show.
    fn encode_to_vec(reply: &Reply) -> Vec<u8> {
        let len = reply.encoded_len();
        let mut out = vec![MaybeUninit::new(0xAAu8); len];
        reply.encode(&mut out, &mut HandoffCopier::new());
        // SAFETY: every element was initialised by `vec!` above.
        out.into_iter().map(|b| unsafe { b.assume_init() }).collect()
    }

    #[test]
    fn observations_round_trip() {
        let obs = vec![sample_obs(1, true), sample_obs(2, false), sample_obs(3, true)];
        let reply = Reply::Observations(obs.clone());
        let bytes = encode_to_vec(&reply);
        assert_eq!(bytes.len(), reply.encoded_len());
        assert_eq!(&bytes[..4], b"CMIP");
        let Decoded::Observations(views) = decode(&bytes).unwrap() else { panic!("not observations") };
        let back: Vec<Observation> = views.iter().map(ObservationView::to_observation).collect();
        assert_eq!(back, obs);
        assert_eq!(views[0].depth().len(), obs[0].depth.len());
    }

    #[test]
    fn closed_and_error_round_trip() {
        let bytes = encode_to_vec(&Reply::Closed(5));
        assert!(matches!(decode(&bytes).unwrap(), Decoded::Closed(5)));
        for code in [ErrorCode::NotFound, ErrorCode::InvalidArgument, ErrorCode::ResourceExhausted, ErrorCode::Internal]
        {
            let bytes = encode_to_vec(&Reply::Error(code, "nope: ünïcode".into()));
            match decode(&bytes).unwrap() {
                Decoded::Error(c, m) => {
                    assert_eq!(c, code);
                    assert_eq!(m, "nope: ünïcode");
                }
                other => panic!("expected an error, got {other:?}"),
            }
        }
    }

    #[test]
    fn layout_offsets_are_as_documented() {
        let mut o = sample_obs(0x0102_0304_0506_0708, false);
        (o.done, o.success, o.collision) = (true, false, true);
        let bytes = encode_to_vec(&Reply::Observations(vec![o.clone()]));
        let rec = &bytes[RESPONSE_HEADER_LEN..];
        let u32_at = |off: usize| u32::from_le_bytes(rec[off..off + 4].try_into().unwrap());
        assert_eq!(u64::from_le_bytes(rec[0..8].try_into().unwrap()), o.env_id);
        assert_eq!(u32_at(8 + 8), o.step);
        assert_eq!(f32::from_le_bytes(rec[20..24].try_into().unwrap()), o.reward);
        assert_eq!(u32_at(24), FLAG_DONE | FLAG_COLLISION);
        assert_eq!(u32_at(28), u32::from(o.target.class_id()));
        assert_eq!(i32::from_le_bytes(rec[44..48].try_into().unwrap()), -4);
        assert_eq!(u32_at(52), 3);
        assert_eq!(u32_at(80), 4);
        assert_eq!(rec.len(), RECORD_HEADER_LEN + 4 + 24);
        assert_eq!(&rec[RECORD_HEADER_LEN..RECORD_HEADER_LEN + 4], &[1, 0, 1, 1]);
    }

    #[test]
    fn malformed_responses_are_refused() {
        let good = encode_to_vec(&Reply::Observations(vec![sample_obs(1, true)]));
        // every truncation fails cleanly
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).is_err(), "truncated at {cut} decoded");
        }
        let mut extra = good.clone();
        extra.push(0);
        assert!(decode(&extra).is_err());
        let mut bad_magic = good.clone();
        bad_magic[0] ^= 1;
        assert!(decode(&bad_magic).is_err());
        let mut huge_count = good.clone();
        huge_count[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode(&huge_count).is_err());
        let mut bad_class = good;
        bad_class[RESPONSE_HEADER_LEN + 28..RESPONSE_HEADER_LEN + 32].copy_from_slice(&999u32.to_le_bytes());
        assert!(decode(&bad_class).is_err());
    }

    #[test]
    fn pool_errors_map_to_codes() {
        assert_eq!(ErrorCode::of(&PoolError::NotFound(3)), ErrorCode::NotFound);
        assert_eq!(ErrorCode::of(&PoolError::InvalidArgument("x".into())), ErrorCode::InvalidArgument);
        assert_eq!(ErrorCode::of(&PoolError::ResourceExhausted("x".into())), ErrorCode::ResourceExhausted);
    }

    #[test]
    fn client_is_send() {
        fn is_send<T: Send>() {}
        is_send::<IpcEnvClient>();
    }
}
