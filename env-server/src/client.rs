//! The client side of the EnvService: the `EnvClient` trait that callers (the actor, the tests,
//! `cogmap env-client`) are written against, and its gRPC implementation over one `Session`
//! stream. The iceoryx2 client implements the same trait.

use std::future::Future;
use std::time::{Duration, Instant};

use cogmap_proto::v1 as pb;
use cogmap_proto::v1::env_service_client::EnvServiceClient;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Streaming};

use crate::grpc::{episode_to_proto, house_to_proto, obs_from_proto, spec_to_proto};
use crate::pool::{HouseSource, ObsSpec, Observation, PoolError};
use cogmap_sim::episode::EpisodeConfig;

/// Server limits and the class list, as any transport reports them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceInfo {
    /// Most environments the server holds.
    pub max_envs: u32,
    /// Environments alive now.
    pub active_envs: u32,
    /// Number of semantic classes.
    pub num_classes: u32,
    /// Class names by class id.
    pub class_names: Vec<String>,
    /// The iceoryx2 service name, if the server offers IPC.
    pub ipc_service: Option<String>,
    /// Worker threads of the server.
    pub threads: u32,
    /// Server version.
    pub version: String,
}

impl From<pb::ServerInfo> for ServiceInfo {
    fn from(i: pb::ServerInfo) -> ServiceInfo {
        ServiceInfo {
            max_envs: i.max_envs,
            active_envs: i.active_envs,
            num_classes: i.num_classes,
            class_names: i.class_names,
            ipc_service: Some(i.ipc_service).filter(|s| !s.is_empty()),
            threads: i.threads,
            version: i.version,
        }
    }
}

/// Why a client request failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server could not be reached.
    #[error("cannot connect to the env-server at {addr}: {message}")]
    Connect {
        /// The address tried.
        addr: String,
        /// The cause.
        message: String,
    },
    /// The server refused the request (`code` uses the gRPC status codes on every transport).
    #[error("the env-server refused the request ({code:?}): {message}")]
    Status {
        /// NOT_FOUND, INVALID_ARGUMENT, RESOURCE_EXHAUSTED, ...
        code: Code,
        /// The server's explanation.
        message: String,
    },
    /// The connection or session ended.
    #[error("lost the env-server session: {0}")]
    Disconnected(String),
    /// The server answered with something the client cannot use.
    #[error("unexpected reply from the env-server: {0}")]
    Protocol(String),
}

impl ClientError {
    /// The status code of a refusal, if the server refused the request.
    pub fn code(&self) -> Option<Code> {
        match self {
            ClientError::Status { code, .. } => Some(*code),
            _ => None,
        }
    }
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        ClientError::Status { code: s.code(), message: s.message().to_string() }
    }
}

impl From<PoolError> for ClientError {
    fn from(e: PoolError) -> Self {
        ClientError::Status { code: crate::grpc::code_of(&e), message: e.to_string() }
    }
}

/// A connection to an env-server, whatever the transport. Environments created through a client
/// belong to it and are freed when it is dropped.
pub trait EnvClient: Send {
    /// Creates one environment per house; returns their first observations (ids in `env_id`).
    fn create(
        &mut self,
        houses: Vec<HouseSource>,
        spec: ObsSpec,
        episode: EpisodeConfig,
        seed: u64,
    ) -> impl Future<Output = Result<Vec<Observation>, ClientError>> + Send;

    /// Steps `ids[k]` with `actions[k]`; see `Observation` for what a finished episode returns.
    fn step(
        &mut self,
        ids: &[u64],
        actions: &[u32],
    ) -> impl Future<Output = Result<Vec<Observation>, ClientError>> + Send;

    /// Starts new episodes.
    fn reset(&mut self, ids: &[u64]) -> impl Future<Output = Result<Vec<Observation>, ClientError>> + Send;

    /// Closes environments; returns how many were closed.
    fn close(&mut self, ids: &[u64]) -> impl Future<Output = Result<usize, ClientError>> + Send;

    /// Server limits and counts.
    fn info(&mut self) -> impl Future<Output = Result<ServiceInfo, ClientError>> + Send;
}

/// Client-side message limits and timeouts.
#[derive(Clone, Debug)]
pub struct GrpcClientConfig {
    /// Largest response accepted (observation batches).
    pub max_response_bytes: usize,
    /// Largest request sent.
    pub max_request_bytes: usize,
    /// Time allowed to establish the connection.
    pub connect_timeout: Duration,
}

impl Default for GrpcClientConfig {
    fn default() -> Self {
        GrpcClientConfig {
            max_response_bytes: 256 << 20,
            max_request_bytes: 64 << 20,
            connect_timeout: Duration::from_secs(10),
        }
    }
}

/// The gRPC `EnvClient`: one `Session` stream, so the server frees this client's environments as
/// soon as it goes away.
#[derive(Debug)]
pub struct GrpcEnvClient {
    rpc: EnvServiceClient<Channel>,
    requests: mpsc::Sender<pb::SessionRequest>,
    responses: Streaming<pb::SessionResponse>,
    addr: String,
}

impl GrpcEnvClient {
    /// Connects to `addr` ("host:port" or a URI) and opens a session.
    pub async fn connect(addr: &str) -> Result<GrpcEnvClient, ClientError> {
        GrpcEnvClient::connect_with(addr, GrpcClientConfig::default()).await
    }

    /// Connects with explicit limits.
    pub async fn connect_with(addr: &str, config: GrpcClientConfig) -> Result<GrpcEnvClient, ClientError> {
        let uri = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
        let connect_err = |message: String| ClientError::Connect { addr: addr.to_string(), message };
        let channel = Endpoint::from_shared(uri)
            .map_err(|e| connect_err(format!("invalid address: {e}")))?
            .tcp_nodelay(true)
            .connect_timeout(config.connect_timeout)
            .initial_stream_window_size(Some(8 << 20))
            .initial_connection_window_size(Some(16 << 20))
            .connect()
            .await
            .map_err(|e| connect_err(format!("{e} ({})", source_chain(&e))))?;
        let mut rpc = EnvServiceClient::new(channel)
            .max_decoding_message_size(config.max_response_bytes)
            .max_encoding_message_size(config.max_request_bytes);
        let (requests, rx) = mpsc::channel(4);
        let responses = rpc
            .session(ReceiverStream::new(rx))
            .await
            .map_err(|s| connect_err(format!("session refused: {}", s.message())))?
            .into_inner();
        Ok(GrpcEnvClient { rpc, requests, responses, addr: addr.to_string() })
    }

    /// The address connected to.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    async fn call(
        &mut self,
        request: pb::session_request::Request,
    ) -> Result<pb::session_response::Response, ClientError> {
        self.requests
            .send(pb::SessionRequest { request: Some(request) })
            .await
            .map_err(|_| ClientError::Disconnected("the session's request stream is closed".into()))?;
        match self.responses.message().await {
            Ok(Some(pb::SessionResponse { response: Some(pb::session_response::Response::Error(e)) })) => {
                Err(ClientError::Status { code: Code::from_i32(e.code), message: e.message })
            }
            Ok(Some(pb::SessionResponse { response: Some(r) })) => Ok(r),
            Ok(Some(pb::SessionResponse { response: None })) => {
                Err(ClientError::Protocol("an empty session response".into()))
            }
            Ok(None) => Err(ClientError::Disconnected("the server ended the session".into())),
            Err(status) => Err(status.into()),
        }
    }
}

fn source_chain(e: &dyn std::error::Error) -> String {
    let mut parts = Vec::new();
    let mut cur = e.source();
    while let Some(s) = cur {
        parts.push(s.to_string());
        cur = s.source();
    }
    parts.join(": ")
}

fn observations(obs: Vec<pb::Observation>, expected: usize) -> Result<Vec<Observation>, ClientError> {
    if obs.len() != expected {
        return Err(ClientError::Protocol(format!("{} observations for {expected} environments", obs.len())));
    }
    obs.into_iter().map(|o| obs_from_proto(o).map_err(ClientError::Protocol)).collect()
}

fn unexpected(r: pb::session_response::Response) -> ClientError {
    ClientError::Protocol(format!("a session response of the wrong kind: {r:?}"))
}

impl EnvClient for GrpcEnvClient {
    async fn create(
        &mut self,
        houses: Vec<HouseSource>,
        spec: ObsSpec,
        episode: EpisodeConfig,
        seed: u64,
    ) -> Result<Vec<Observation>, ClientError> {
        let n = houses.len();
        let request = pb::CreateEnvsRequest {
            houses: houses.iter().map(house_to_proto).collect(),
            observation: Some(spec_to_proto(&spec)),
            episode: Some(episode_to_proto(&episode)),
            seed,
        };
        match self.call(pb::session_request::Request::Create(request)).await? {
            pb::session_response::Response::Created(r) => observations(r.observations, n),
            other => Err(unexpected(other)),
        }
    }

    async fn step(&mut self, ids: &[u64], actions: &[u32]) -> Result<Vec<Observation>, ClientError> {
        let request = pb::StepRequest { env_ids: ids.to_vec(), actions: actions.to_vec() };
        match self.call(pb::session_request::Request::Step(request)).await? {
            pb::session_response::Response::Stepped(r) => observations(r.observations, ids.len()),
            other => Err(unexpected(other)),
        }
    }

    async fn reset(&mut self, ids: &[u64]) -> Result<Vec<Observation>, ClientError> {
        let request = pb::ResetRequest { env_ids: ids.to_vec() };
        match self.call(pb::session_request::Request::Reset(request)).await? {
            pb::session_response::Response::Reset(r) => observations(r.observations, ids.len()),
            other => Err(unexpected(other)),
        }
    }

    async fn close(&mut self, ids: &[u64]) -> Result<usize, ClientError> {
        let request = pb::CloseEnvsRequest { env_ids: ids.to_vec() };
        match self.call(pb::session_request::Request::Close(request)).await? {
            pb::session_response::Response::Closed(r) => Ok(r.closed as usize),
            other => Err(unexpected(other)),
        }
    }

    async fn info(&mut self) -> Result<ServiceInfo, ClientError> {
        Ok(self.rpc.info(pb::InfoRequest {}).await?.into_inner().into())
    }
}

/// What [`drive_random`] measured (`cogmap env-client`'s JSON line).
#[derive(Debug, Clone, serde::Serialize)]
pub struct EnvClientSummary {
    /// Environments driven.
    pub envs: usize,
    /// Environment steps taken (batches x environments).
    pub steps: u64,
    /// Episodes that ended.
    pub episodes: u64,
    /// Episodes that ended at a goal.
    pub successes: u64,
    /// Reward per step.
    pub mean_reward: f64,
    /// Steps whose move was blocked.
    pub collisions: u64,
    /// Environment steps per second, round trips included.
    pub steps_per_sec: f64,
    /// Views received (4 per step).
    pub frames: u64,
    /// Wall-clock seconds of the stepping loop.
    pub elapsed: f64,
}

/// Creates one environment per house through `client`, steps them all `steps` times with
/// uniformly random actions drawn from `seed`, closes them and summarises what happened.
pub async fn drive_random<C: EnvClient>(
    client: &mut C,
    houses: Vec<HouseSource>,
    spec: ObsSpec,
    steps: u64,
    seed: u64,
) -> Result<EnvClientSummary, ClientError> {
    let envs = houses.len();
    let first = client.create(houses, spec, EpisodeConfig::default(), seed).await?;
    let ids: Vec<u64> = first.iter().map(|o| o.env_id).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut episodes, mut successes, mut collisions, mut reward) = (0u64, 0u64, 0u64, 0f64);
    let mut actions = vec![0u32; envs];
    let start = Instant::now();
    for _ in 0..steps {
        for a in actions.iter_mut() {
            *a = rng.random_range(0..6);
        }
        for obs in client.step(&ids, &actions).await? {
            episodes += u64::from(obs.done);
            successes += u64::from(obs.success);
            collisions += u64::from(obs.collision);
            reward += f64::from(obs.reward);
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    client.close(&ids).await?;
    let total = steps * envs as u64;
    Ok(EnvClientSummary {
        envs,
        steps: total,
        episodes,
        successes,
        mean_reward: if total > 0 { reward / total as f64 } else { 0.0 },
        collisions,
        steps_per_sec: if elapsed > 0.0 { total as f64 / elapsed } else { 0.0 },
        frames: total * 4,
        elapsed,
    })
}
