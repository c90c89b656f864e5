//! The gRPC side of the EnvService: a tonic service over the shared `EnvPool`, with the standard
//! health service and server reflection, and the conversions between proto messages and the
//! pool's types (used by the client as well).
//!
//! Environments created on a `Session` stream belong to it and are freed when the stream ends or
//! fails (the client went away). Environments created by the unary `CreateEnvs` live until closed
//! or until idle for longer than the lease; a background task reaps them.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use cogmap_proto::v1 as pb;
use cogmap_proto::v1::env_service_server::{EnvService, EnvServiceServer};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::pool::{DEFAULT_MAP_EXTENT, EnvPool, HouseSource, ObsSpec, Observation, PoolConfig, PoolError};
use cogmap_sim::category::{Category, class_name, num_classes};
use cogmap_sim::episode::{DistanceLaw, EpisodeConfig, GoalKind, Shaping, StartDistances, StartRule, TargetSet};
use cogmap_sim::nav::State;
use cogmap_sim::procgen::Split;

/// The gRPC service name the health service reports on.
pub const SERVICE_NAME: &str = "cogmap.v1.EnvService";

/// Settings of a gRPC env-server.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Limits of the pool the server is started with.
    pub pool: PoolConfig,
    /// How long an environment created by unary `CreateEnvs` may stay idle before it is freed.
    pub lease: Duration,
    /// Largest request message accepted; bigger ones are refused with a status.
    pub max_request_bytes: usize,
    /// Largest response message sent (observation batches are large).
    pub max_response_bytes: usize,
    /// The iceoryx2 service name advertised by `Info`, if IPC is on.
    pub ipc_service: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            pool: PoolConfig::default(),
            lease: Duration::from_secs(300),
            max_request_bytes: 4 << 20,
            max_response_bytes: 64 << 20,
            ipc_service: None,
        }
    }
}

/// Why the gRPC server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The HTTP/2 transport failed.
    #[error("gRPC transport error: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The reflection service could not be built from the descriptor set.
    #[error("gRPC reflection setup failed: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
}

/// The gRPC code of a pool error.
pub fn code_of(err: &PoolError) -> Code {
    match err {
        PoolError::NotFound(_) => Code::NotFound,
        PoolError::InvalidArgument(_) => Code::InvalidArgument,
        PoolError::ResourceExhausted(_) => Code::ResourceExhausted,
        PoolError::Env(_) => Code::Internal,
    }
}

/// The gRPC status of a pool error.
pub fn status_of(err: &PoolError) -> Status {
    Status::new(code_of(err), err.to_string())
}

/// The split named "train", "val" or "test".
pub fn parse_split(name: &str) -> Result<Split, PoolError> {
    match name {
        "train" => Ok(Split::Train),
        "val" => Ok(Split::Val),
        "test" => Ok(Split::Test),
        other => Err(PoolError::InvalidArgument(format!("unknown split {other:?} (expected train, val or test)"))),
    }
}

/// The wire name of a split.
pub fn split_name(split: Split) -> &'static str {
    match split {
        Split::Train => "train",
        Split::Val => "val",
        Split::Test => "test",
    }
}

/// The house source a `HouseSpec` asks for.
pub fn house_from_proto(spec: &pb::HouseSpec) -> Result<HouseSource, PoolError> {
    use pb::house_spec::Source;
    match &spec.source {
        Some(Source::SplitIndex(s)) => Ok(HouseSource::Split { split: parse_split(&s.split)?, index: s.index }),
        Some(Source::Seed(seed)) => Ok(HouseSource::Seed(*seed)),
        Some(Source::HouseJson(text)) => Ok(HouseSource::Json(text.clone())),
        None => Err(PoolError::InvalidArgument("a house spec names no house (split_index, seed or house_json)".into())),
    }
}

/// The `HouseSpec` of a house source.
pub fn house_to_proto(source: &HouseSource) -> pb::HouseSpec {
    use pb::house_spec::Source;
    let source = match source {
        HouseSource::Split { split, index } => {
            Source::SplitIndex(pb::SplitIndex { split: split_name(*split).to_string(), index: *index })
        }
        HouseSource::Seed(s) => Source::Seed(*s),
        HouseSource::Json(text) => Source::HouseJson(text.clone()),
    };
    pb::HouseSpec { source: Some(source) }
}

/// The observation spec of a request, with the proto defaults filled in (0 means default).
pub fn spec_from_proto(spec: Option<&pb::ObservationSpec>) -> ObsSpec {
    let d = ObsSpec::default();
    let Some(s) = spec else { return d };
    let or = |v: u32, def: usize| if v == 0 { def } else { v as usize };
    ObsSpec {
        width: or(s.width, d.width),
        height: or(s.height, d.height),
        rgb: s.rgb.unwrap_or(true),
        depth: s.depth,
        semantic: s.semantic,
        free_space_map: s.free_space_map,
        semantic_maps: s.semantic_maps,
        target_mask: s.target_mask,
        map_size: or(s.map_size, d.map_size),
        map_extent: if s.map_extent == 0.0 { DEFAULT_MAP_EXTENT } else { s.map_extent },
    }
}

/// The proto form of an observation spec.
pub fn spec_to_proto(spec: &ObsSpec) -> pb::ObservationSpec {
    let clamp = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    pb::ObservationSpec {
        width: clamp(spec.width),
        height: clamp(spec.height),
        rgb: Some(spec.rgb),
        depth: spec.depth,
        semantic: spec.semantic,
        free_space_map: spec.free_space_map,
        semantic_maps: spec.semantic_maps,
        target_mask: spec.target_mask,
        map_size: clamp(spec.map_size),
        map_extent: spec.map_extent,
    }
}

/// The episode config of a request, with the proto defaults filled in (0 or empty means default).
pub fn episode_from_proto(spec: Option<&pb::EpisodeSpec>) -> Result<EpisodeConfig, PoolError> {
    let mut config = EpisodeConfig::default();
    let Some(s) = spec else { return Ok(config) };
    if s.max_steps != 0 {
        config.max_steps = s.max_steps;
    }
    if s.min_distance != 0.0 {
        if !(s.min_distance.is_finite() && s.min_distance > 0.0) {
            return Err(PoolError::InvalidArgument(format!("min_distance {} must be positive", s.min_distance)));
        }
        config.min_distance = s.min_distance as u32;
    }
    if s.reward_scale != 0.0 {
        if !s.reward_scale.is_finite() {
            return Err(PoolError::InvalidArgument(format!("reward_scale {} must be finite", s.reward_scale)));
        }
        config.reward_scale = Some(s.reward_scale);
    }
    if !s.success_reward.is_finite() {
        return Err(PoolError::InvalidArgument(format!("success_reward {} must be finite", s.success_reward)));
    }
    config.success_reward = s.success_reward;
    if let Some(sh) = &s.shaping {
        if !(sh.distance.is_finite() && sh.step_penalty.is_finite()) {
            return Err(PoolError::InvalidArgument(format!(
                "shaping distance {} and step_penalty {} must be finite",
                sh.distance, sh.step_penalty
            )));
        }
        config.shaping = Some(Shaping { distance: sh.distance, step_penalty: sh.step_penalty });
    }
    if let Some(sd) = &s.start_distances {
        let law = match sd.law.as_str() {
            "geometric" => DistanceLaw::Geometric,
            "power_law" => DistanceLaw::PowerLaw,
            other => {
                return Err(PoolError::InvalidArgument(format!(
                    "start_distances law {other:?} (known: geometric, power_law)"
                )));
            }
        };
        let rule = StartDistances { law, parameter: sd.parameter, max_distance: sd.max_distance };
        rule.validate().map_err(PoolError::InvalidArgument)?;
        config.start = StartRule::ThesisCalibrated(rule);
    }
    config.goal = if s.objectnav_goal { GoalKind::ObjectNav } else { GoalKind::BestViews };
    let categories = |names: &[String]| -> Result<Vec<Category>, PoolError> {
        names
            .iter()
            .map(|n| {
                Category::from_name(n)
                    .ok_or_else(|| PoolError::InvalidArgument(format!("unknown target category {n:?}")))
            })
            .collect()
    };
    config.targets = match (s.targets.is_empty(), s.exclude_targets.is_empty()) {
        (true, true) => TargetSet::Any,
        (false, true) => TargetSet::Only(categories(&s.targets)?),
        (true, false) => TargetSet::Except(categories(&s.exclude_targets)?),
        (false, false) => {
            return Err(PoolError::InvalidArgument("give targets or exclude_targets, not both".into()));
        }
    };
    Ok(config)
}

/// The proto form of an episode config.
pub fn episode_to_proto(config: &EpisodeConfig) -> pb::EpisodeSpec {
    let names = |v: &[Category]| v.iter().map(|c| c.name().to_string()).collect();
    pb::EpisodeSpec {
        max_steps: config.max_steps,
        min_distance: config.min_distance as f32,
        reward_scale: config.reward_scale.unwrap_or(0.0),
        objectnav_goal: matches!(config.goal, GoalKind::ObjectNav),
        success_reward: config.success_reward,
        shaping: config.shaping.map(|s| pb::RewardShaping { distance: s.distance, step_penalty: s.step_penalty }),
        start_distances: match config.start {
            StartRule::Hard => None,
            StartRule::ThesisCalibrated(d) => Some(pb::StartDistances {
                law: match d.law {
                    DistanceLaw::Geometric => "geometric",
                    DistanceLaw::PowerLaw => "power_law",
                }
                .into(),
                parameter: d.parameter,
                max_distance: d.max_distance,
            }),
        },
        targets: match &config.targets {
            TargetSet::Only(v) => names(v),
            _ => Vec::new(),
        },
        exclude_targets: match &config.targets {
            TargetSet::Except(v) => names(v),
            _ => Vec::new(),
        },
    }
}

/// The proto form of an observation (depth as little-endian f32 bytes).
pub fn obs_to_proto(obs: Observation) -> pb::Observation {
    let mut depth = Vec::with_capacity(obs.depth.len() * 4);
    for d in &obs.depth {
        depth.extend_from_slice(&d.to_le_bytes());
    }
    pb::Observation {
        env_id: obs.env_id,
        episode: obs.episode,
        step: obs.step,
        reward: obs.reward,
        done: obs.done,
        success: obs.success,
        collision: obs.collision,
        target: obs.target.name().to_string(),
        target_class: u32::from(obs.target.class_id()),
        target_pixels: obs.target_pixels,
        min_steps: obs.min_steps,
        agent: Some(pb::AgentState { x: obs.agent.x, y: obs.agent.y, heading: u32::from(obs.agent.heading) }),
        width: obs.width,
        height: obs.height,
        rgb: obs.rgb,
        depth,
        semantic: obs.semantic,
        free_space_map: obs.free_space_map,
        semantic_maps: obs.semantic_maps,
        target_mask: obs.target_mask,
        map_size: obs.map_size,
        episode_min_steps: obs.episode_min_steps,
    }
}

/// The pool form of a proto observation; refuses one whose target class or depth bytes are malformed.
pub fn obs_from_proto(obs: pb::Observation) -> Result<Observation, String> {
    let class = u8::try_from(obs.target_class).ok().and_then(Category::from_class_id);
    let target = class
        .or_else(|| Category::from_name(&obs.target))
        .ok_or_else(|| format!("observation of env {} has an unknown target {:?}", obs.env_id, obs.target))?;
    if !obs.depth.len().is_multiple_of(4) {
        return Err(format!(
            "observation of env {} has {} depth bytes, not a multiple of 4",
            obs.env_id,
            obs.depth.len()
        ));
    }
    let depth = obs.depth.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let agent = obs.agent.unwrap_or_default();
    Ok(Observation {
        env_id: obs.env_id,
        episode: obs.episode,
        step: obs.step,
        reward: obs.reward,
        done: obs.done,
        success: obs.success,
        collision: obs.collision,
        target,
        target_pixels: obs.target_pixels,
        min_steps: obs.min_steps,
        episode_min_steps: obs.episode_min_steps,
        agent: State { x: agent.x, y: agent.y, heading: (agent.heading % 4) as u8 },
        width: obs.width,
        height: obs.height,
        rgb: obs.rgb,
        depth,
        semantic: obs.semantic,
        free_space_map: obs.free_space_map,
        semantic_maps: obs.semantic_maps,
        target_mask: obs.target_mask,
        map_size: obs.map_size,
    })
}

fn class_names() -> Vec<String> {
    (0..num_classes()).map(|c| class_name(c as u8).to_string()).collect()
}

/// Runs pool work on the blocking thread pool so the async runtime never stalls.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, PoolError> + Send + 'static) -> Result<T, Status> {
    match tokio::task::spawn_blocking(f).await {
        Ok(result) => result.map_err(|e| status_of(&e)),
        Err(e) => Err(Status::internal(format!("environment worker failed: {e}"))),
    }
}

/// Proto framing per observation and per response, on top of the payload bytes.
const OBSERVATION_OVERHEAD: usize = 256;
const RESPONSE_OVERHEAD: usize = 16 << 10;

/// Refuses a batch whose response would exceed the server's message limit, before anything moves.
fn check_response(payload: usize, n: usize, limit: usize) -> Result<(), PoolError> {
    let bytes = payload.saturating_add(n.saturating_mul(OBSERVATION_OVERHEAD)).saturating_add(RESPONSE_OVERHEAD);
    if bytes > limit {
        return Err(PoolError::ResourceExhausted(format!(
            "the observations of this batch of {n} environments take about {bytes} bytes, more than the server's \
             response limit of {limit} bytes; use smaller batches or views"
        )));
    }
    Ok(())
}

impl GrpcEnvService {
    async fn do_create(&self, owner: u64, req: pb::CreateEnvsRequest) -> Result<pb::CreateEnvsResponse, Status> {
        let houses =
            req.houses.iter().map(house_from_proto).collect::<Result<Vec<_>, _>>().map_err(|e| status_of(&e))?;
        let spec = spec_from_proto(req.observation.as_ref());
        let episode = episode_from_proto(req.episode.as_ref()).map_err(|e| status_of(&e))?;
        let n = houses.len();
        self.pool.validate_spec(&spec).map_err(|e| status_of(&e))?;
        check_response(spec.observation_bytes().saturating_mul(n), n, self.max_response_bytes)
            .map_err(|e| status_of(&e))?;
        let (pool, seed) = (self.pool.clone(), req.seed);
        let obs = blocking(move || pool.create(owner, houses, spec, episode, seed)).await?;
        Ok(pb::CreateEnvsResponse {
            env_ids: obs.iter().map(|o| o.env_id).collect(),
            observations: obs.into_iter().map(obs_to_proto).collect(),
            num_classes: num_classes() as u32,
            class_names: class_names(),
        })
    }

    async fn do_step(&self, req: pb::StepRequest) -> Result<pb::StepResponse, Status> {
        let (pool, limit) = (self.pool.clone(), self.max_response_bytes);
        let obs = blocking(move || {
            check_response(pool.observation_bytes(&req.env_ids), req.env_ids.len(), limit)?;
            pool.step(&req.env_ids, &req.actions)
        })
        .await?;
        Ok(pb::StepResponse { observations: obs.into_iter().map(obs_to_proto).collect() })
    }

    async fn do_reset(&self, req: pb::ResetRequest) -> Result<pb::ResetResponse, Status> {
        let (pool, limit) = (self.pool.clone(), self.max_response_bytes);
        let obs = blocking(move || {
            check_response(pool.observation_bytes(&req.env_ids), req.env_ids.len(), limit)?;
            pool.reset(&req.env_ids)
        })
        .await?;
        Ok(pb::ResetResponse { observations: obs.into_iter().map(obs_to_proto).collect() })
    }

    async fn do_close(&self, req: pb::CloseEnvsRequest) -> Result<pb::CloseEnvsResponse, Status> {
        let pool = self.pool.clone();
        let closed = blocking(move || Ok(pool.close(&req.env_ids))).await?;
        Ok(pb::CloseEnvsResponse { closed: closed as u32 })
    }

    async fn session_request(&self, owner: u64, req: pb::SessionRequest) -> pb::SessionResponse {
        use pb::session_request::Request as Rq;
        use pb::session_response::Response as Rs;
        let result = match req.request {
            Some(Rq::Create(r)) => self.do_create(owner, r).await.map(Rs::Created),
            Some(Rq::Step(r)) => self.do_step(r).await.map(Rs::Stepped),
            Some(Rq::Reset(r)) => self.do_reset(r).await.map(Rs::Reset),
            Some(Rq::Close(r)) => self.do_close(r).await.map(Rs::Closed),
            None => Err(Status::invalid_argument("a session request carries no request")),
        };
        let response = result.unwrap_or_else(|status| {
            Rs::Error(pb::SessionError { code: status.code() as i32, message: status.message().to_string() })
        });
        pb::SessionResponse { response: Some(response) }
    }
}

/// Frees a session's environments when the session task ends, however it ends.
struct OwnerGuard {
    pool: Arc<EnvPool>,
    owner: u64,
}

impl Drop for OwnerGuard {
    fn drop(&mut self) {
        let closed = self.pool.close_owner(self.owner);
        tracing::debug!(owner = self.owner, closed, "session ended");
    }
}

/// The tonic `EnvService` over a shared pool.
#[derive(Debug, Clone)]
pub struct GrpcEnvService {
    pool: Arc<EnvPool>,
    unary_owner: u64,
    ipc_service: String,
    max_response_bytes: usize,
    /// Set when the server shuts down, so that open sessions end and graceful shutdown completes.
    stop: Arc<watch::Sender<bool>>,
}

impl GrpcEnvService {
    /// A service over `pool` with the limits and IPC name of `config`; unary-created
    /// environments get an owner of their own.
    pub fn new(pool: Arc<EnvPool>, config: &ServerConfig) -> GrpcEnvService {
        let unary_owner = pool.new_owner();
        let stop = Arc::new(watch::Sender::new(false));
        GrpcEnvService {
            pool,
            unary_owner,
            ipc_service: config.ipc_service.clone().unwrap_or_default(),
            max_response_bytes: config.max_response_bytes,
            stop,
        }
    }

    /// Ends every open session (with UNAVAILABLE) and refuses new ones; used at shutdown, since
    /// a graceful shutdown waits for open streams.
    pub fn stop_sessions(&self) {
        self.stop.send_replace(true);
    }

    /// The owner id of environments created by unary `CreateEnvs` (the ones under lease).
    pub fn unary_owner(&self) -> u64 {
        self.unary_owner
    }
}

/// The response stream of a session.
pub type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl EnvService for GrpcEnvService {
    async fn info(&self, _request: Request<pb::InfoRequest>) -> Result<Response<pb::ServerInfo>, Status> {
        Ok(Response::new(pb::ServerInfo {
            max_envs: u32::try_from(self.pool.config().max_envs).unwrap_or(u32::MAX),
            active_envs: self.pool.active() as u32,
            num_classes: num_classes() as u32,
            class_names: class_names(),
            ipc_service: self.ipc_service.clone(),
            threads: rayon::current_num_threads() as u32,
            version: env!("CARGO_PKG_VERSION").to_string(),
        }))
    }

    type SessionStream = SessionStream;

    async fn session(
        &self,
        request: Request<Streaming<pb::SessionRequest>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let mut inbound = request.into_inner();
        let mut stop = self.stop.subscribe();
        if *stop.borrow() {
            return Err(Status::unavailable("the env-server is shutting down"));
        }
        let service = self.clone();
        let owner = service.pool.new_owner();
        let (tx, rx) = mpsc::channel::<Result<pb::SessionResponse, Status>>(4);
        tokio::spawn(async move {
            let _guard = OwnerGuard { pool: service.pool.clone(), owner };
            loop {
                let next = tokio::select! {
                    next = inbound.message() => Some(next),
                    () = tx.closed() => break,
                    _ = stop.wait_for(|&stopped| stopped) => None,
                };
                let Some(next) = next else {
                    let _ = tx.send(Err(Status::unavailable("the env-server is shutting down"))).await;
                    break;
                };
                match next {
                    Ok(Some(req)) => {
                        let response = service.session_request(owner, req).await;
                        if tx.send(Ok(response)).await.is_err() {
                            break;
                        }
                    }
                    Ok(None) => break,
                    Err(status) => {
                        tracing::debug!(owner, %status, "session stream failed");
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn create_envs(
        &self,
        request: Request<pb::CreateEnvsRequest>,
    ) -> Result<Response<pb::CreateEnvsResponse>, Status> {
        self.do_create(self.unary_owner, request.into_inner()).await.map(Response::new)
    }

    async fn step(&self, request: Request<pb::StepRequest>) -> Result<Response<pb::StepResponse>, Status> {
        self.do_step(request.into_inner()).await.map(Response::new)
    }

    async fn reset(&self, request: Request<pb::ResetRequest>) -> Result<Response<pb::ResetResponse>, Status> {
        self.do_reset(request.into_inner()).await.map(Response::new)
    }

    async fn close_envs(
        &self,
        request: Request<pb::CloseEnvsRequest>,
    ) -> Result<Response<pb::CloseEnvsResponse>, Status> {
        self.do_close(request.into_inner()).await.map(Response::new)
    }
}

/// Serves the EnvService (with health and reflection) on a bound listener until `shutdown`
/// resolves. Taking a listener lets callers bind port 0 and read the address first.
pub async fn serve_grpc(
    listener: tokio::net::TcpListener,
    pool: Arc<EnvPool>,
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServiceError> {
    let service = GrpcEnvService::new(pool.clone(), &config);
    let stopper = service.clone();
    let shutdown = async move {
        shutdown.await;
        stopper.stop_sessions();
    };
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<EnvServiceServer<GrpcEnvService>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(cogmap_proto::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(cogmap_proto::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let reaper = {
        let pool = pool.clone();
        let owner = service.unary_owner();
        let lease = config.lease;
        let period = (lease / 4).clamp(Duration::from_millis(100), Duration::from_secs(30));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let closed = pool.close_idle(owner, lease);
                if closed > 0 {
                    tracing::info!(closed, "freed environments idle past their lease");
                }
            }
        })
    };

    let env_service = EnvServiceServer::new(service)
        .max_decoding_message_size(config.max_request_bytes)
        .max_encoding_message_size(config.max_response_bytes);
    // `serve_with_incoming*` ignores the builder's TCP settings, so TCP_NODELAY is set here
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let result = tonic::transport::Server::builder()
        .initial_stream_window_size(Some(8 << 20))
        .initial_connection_window_size(Some(16 << 20))
        .add_service(health)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(env_service)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await;
    reaper.abort();
    result.map_err(ServiceError::from)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn episode_configs_survive_the_proto() {
        let configs = [
            EpisodeConfig::default(),
            EpisodeConfig {
                max_steps: 300,
                min_distance: 7,
                reward_scale: Some(0.5),
                success_reward: 2.5,
                goal: GoalKind::ObjectNav,
                targets: TargetSet::Except(vec![cogmap_sim::category::Category::Bed]),
                shaping: Some(Shaping { distance: 0.2, step_penalty: 0.01 }),
                start: StartRule::ThesisCalibrated(StartDistances::THESIS),
            },
            EpisodeConfig {
                start: StartRule::ThesisCalibrated(StartDistances {
                    law: DistanceLaw::PowerLaw,
                    parameter: 1.5,
                    max_distance: 12,
                }),
                ..EpisodeConfig::default()
            },
        ];
        let bad = pb::EpisodeSpec {
            start_distances: Some(pb::StartDistances { law: "uniform".into(), parameter: 1.0, max_distance: 3 }),
            ..Default::default()
        };
        assert!(episode_from_proto(Some(&bad)).unwrap_err().to_string().contains("uniform"));
        let bad = pb::EpisodeSpec {
            start_distances: Some(pb::StartDistances { law: "geometric".into(), parameter: 2.0, max_distance: 3 }),
            ..Default::default()
        };
        assert!(episode_from_proto(Some(&bad)).is_err());
        for c in configs {
            assert_eq!(episode_from_proto(Some(&episode_to_proto(&c))).unwrap(), c);
        }
    }
}
